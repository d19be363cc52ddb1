"""The external linearization on a non-uniform time grid equals plain acados.

``linearization="external"`` takes the nominal model's ``F(x_k, u_k)`` and its Jacobian
outside acados, per stage with that stage's time step: one acados integrator per distinct
step (``nominal_sensitivities="integrator"``) or one CasADi function mapped over all rows
of all instances (``"casadi"``). A cart-pole on two step sizes (0.04 s, then 0.06 s) with
its tip constraint and input bounds active: SQP-RTI closed-loop steps of
``ResidualLearningMPC`` and of plain acados give the same iterates (1e-10), and two
instances of ``BatchResidualLearningMPC`` (the mapped call over both, instance-major) each
follow their own plain acados. Caught when the wrong stage's integrator or time step is
used (both were not caught by any test before: every other external-mode test runs on a
uniform grid).
"""

from __future__ import annotations

import numpy as np
import pytest

from _pair import solve_both
from l4acados import BatchResidualLearningMPC, ResidualLearningMPC
from l4acados.build import build_ocp_solver
from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp

PAR = CartPoleParameters()
N = 10
GRID = np.r_[np.full(N // 2, 0.04), np.full(N - N // 2, 0.06)]  # tf = 0.5 s
FMAX = 12.0
TIP = 1.2
ATOL = 1e-10
X0S = (np.array([0.0, 0.6, 0.0, 0.0]), np.array([0.3, -0.4, 0.5, 0.0]))
STEPS = 3


def grid_ocp(name: str):
    ocp = cartpole_ocp(PAR, N=N, tf=float(GRID.sum()), fmax=FMAX, nlp_solver_type="SQP_RTI",
                       name=name)
    for h in ("lh", "lh_e"):
        setattr(ocp.constraints, h, np.array([-TIP]))
    for h in ("uh", "uh_e"):
        setattr(ocp.constraints, h, np.array([TIP]))
    ocp.solver_options.time_steps = GRID
    return ocp


def iterate(get):
    X = np.array([get(k, "x") for k in range(N + 1)])
    U = np.array([get(k, "u") for k in range(N)]).reshape(N, -1)
    return X, U


@pytest.fixture(scope="module")
def reference():
    """A factory of fresh plain acados solvers of the grid OCP (built once)."""
    build_ocp_solver(grid_ocp("extgrid_ref"), use_cython=False)
    return lambda: build_ocp_solver(grid_ocp("extgrid_ref"), use_cython=False)[0]


@pytest.mark.parametrize("how", ["integrator", "casadi"])
def test_rti_iterates_equal_plain_acados(reference, how):
    ref = reference()
    mpc = ResidualLearningMPC(grid_ocp("extgrid"), linearization="external",
                              nominal_sensitivities=how, use_cython=False)
    assert len(mpc.integrators) == (2 if how == "integrator" else 0)  # one per step size
    x, active = X0S[0].copy(), 0
    for step in range(STEPS):
        status_ref, status = solve_both(ref, mpc, x)
        assert status == status_ref == 0, f"step {step}"
        want = iterate(ref.get)
        for got, w, what in zip(iterate(mpc.get), want, ("X", "U"), strict=True):
            np.testing.assert_allclose(got, w, atol=ATOL, rtol=0, err_msg=f"{what} step {step}")
        lam = np.concatenate([ref.get(k, "lam") for k in range(N + 1)])
        active += int(np.sum(np.abs(lam) > 1e-6))
        x = want[0][1]
    assert active > 0  # constraints active at the solutions compared


def test_batch_rows_take_their_stage_steps(reference):
    """Two instances, one mapped CasADi call over both (row ``i·N + k`` at step ``k``)."""
    mpc = BatchResidualLearningMPC(grid_ocp("extgrid"), 2, linearization="external",
                                   nominal_sensitivities="casadi", use_cython=False,
                                   backend="list")
    refs = [reference() for _ in X0S]
    X = np.stack(X0S)
    for step in range(STEPS):
        mpc.solve_for_x0(X)
        for i, ref in enumerate(refs):
            ref.set(0, "lbx", X[i])
            ref.set(0, "ubx", X[i])
            assert ref.solve() == 0
            got = iterate(lambda k, f, i=i: mpc.get(i, k, f))
            for g, w, what in zip(got, iterate(ref.get), ("X", "U"), strict=True):
                np.testing.assert_allclose(g, w, atol=ATOL, rtol=0,
                                           err_msg=f"{what} instance {i} step {step}")
        X = np.stack([ref.get(1, "x") for ref in refs])
