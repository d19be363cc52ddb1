"""A command for tests/test_cli.py whose solve really fails (an infeasible QP in acados)."""

from __future__ import annotations

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from l4acados import ResidualLearningMPC
    from l4acados.examples.pendulum.model import cartpole_ocp

    mpc = ResidualLearningMPC(cartpole_ocp(nlp_solver_type="SQP_RTI"))
    # the pole tip at 3 m violates the hard constraint |tip| <= 2 at stage 0
    mpc.solve_for_x0(np.array([3.0, 0.0, 0.0, 0.0]))
    return 0
