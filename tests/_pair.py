"""One closed-loop step of a plain acados solver and of our controller side by side (the
equivalence tests: ``test_sqp_equivalence``, ``test_exact_hessian``)."""

from __future__ import annotations

from typing import Any

import numpy as np


def solve_both(ref: Any, mpc: Any, x: np.ndarray) -> tuple[int, int]:
    """Pin the initial state of both to ``x`` (``lbx = ubx = x`` at stage 0), solve acados'
    ``ref`` then ``mpc`` (not raising on a failure); returns their statuses."""
    for s in (ref, mpc):
        s.set(0, "lbx", x)
        s.set(0, "ubx", x)
    return ref.solve(), mpc.solve(raise_on_failure=False)
