"""Faults in the SQP loop's rules that the equivalence tests let through (found by mutation).

- The convergence test is strict, as acados' (``res < tol``): an iterate whose residual
  *equals* the tolerance is not converged. The loop's iterates do not depend on the NLP
  tolerance when the QP tolerances are held fixed, so a solve with ``tol`` set to the
  residuals of a converged iterate must take one more iteration.
- ``solver_options`` that only acados' ``SQP`` has are refused for ``SQP`` and accepted for
  ``SQP_RTI`` (whose acados solver ignores them too).
- The step length of ``solver_options`` reaches the loop's settings under the name this
  acados has.
- A NaN residual at an iterate stops the solve with status 1 (NAN_DETECTED), as acados'
  SQP; it must not end as converged (status 0) or at MAXITER.
- The statistics table's rows of iteration numbers, QP statuses, QP iterations and step
  lengths equal acados' (only its residual rows were compared).
- ``max_iter = 0`` is valid: no QP, status 2 (MAXITER), the iterate untouched.
"""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

from l4acados import ResidualLearningMPC, acados_template
from l4acados.build import build_ocp_solver
from l4acados.controllers._sqp_options import TOL_NAMES, check_loop_options, sqp_options
from l4acados.errors import SolverError, UnsupportedOcpError
from test_sqp_equivalence import X0, bounds_ocp

TOL = 1e-8


@pytest.fixture(scope="module")
def mpc_sqp():
    return ResidualLearningMPC(bounds_ocp("SQP"))  # the build of test_sqp_equivalence


def zero_iterate(s, N):
    """Zero states, inputs and multipliers of the cart-pole solver ``s``."""
    for k in range(N + 1):
        s.set(k, "x", np.zeros(4))
        s.set(k, "lam", np.zeros_like(s.get(k, "lam")))
    for k in range(N):
        s.set(k, "u", np.zeros(1))
        s.set(k, "pi", np.zeros(4))


def cold_solve(mpc, tol, qp_tol=TOL, max_iter=200):
    """From a zero iterate (multipliers too) at ``X0``: residuals per iterate, sqp_iter,
    status."""
    zero_iterate(mpc, mpc.N)
    for name, t in zip(TOL_NAMES, np.broadcast_to(tol, (4,)), strict=True):
        mpc.options_set(f"tol_{name}", float(t))
        mpc.options_set(f"qp_tol_{name}", qp_tol)  # the QPs do not follow tol
    mpc.options_set("max_iter", max_iter)
    mpc.set(0, "lbx", X0)
    mpc.set(0, "ubx", X0)
    status = mpc.solve(raise_on_failure=False)
    st = mpc.get_stats()
    return st["residuals"].copy(), int(st["sqp_iter"]), status


def test_a_residual_equal_to_the_tolerance_is_not_converged(mpc_sqp):
    R, m, status = cold_solve(mpc_sqp, TOL)
    assert status == 0 and m >= 2 and R.shape[0] == m + 1
    last = R[m]
    assert np.all(last < TOL) and not np.all(R[m - 1] < TOL)
    # tol = the converged iterate's residuals (zero entries: TOL; any earlier iterate has
    # some residual >= TOL > that entry of `last`, so none of them converges either)
    tol = np.where(last > 0.0, last, TOL)
    # at most one QP more: strict, iterate m is not converged, so the solve runs into
    # max_iter (status 2); with res <= tol it would stop at iterate m with status 0
    R2, m2, status2 = cold_solve(mpc_sqp, tol, max_iter=m + 1)
    # the same iterates (the first residual row may differ in the last bit: acados' slacks
    # of the previous solve; the cold-started QPs do not see them)
    np.testing.assert_array_equal(R2[1:m + 1], R[1:])
    assert (status2, m2) == (2, m + 1), \
        "an iterate with res == tol was taken as converged (expected res < tol)"


def test_max_iter_zero_solves_no_qp(mpc_sqp):
    cold_solve(mpc_sqp, TOL)
    X, U = mpc_sqp.get_solution()
    mpc_sqp.options_set("max_iter", 0)
    try:
        assert mpc_sqp.solve(raise_on_failure=False) == 2
        st = mpc_sqp.get_stats()
        assert st["sqp_iter"] == 0 and st["residuals"].shape == (0, 4)
        X2, U2 = mpc_sqp.get_solution()
        np.testing.assert_array_equal(X2, X)
        np.testing.assert_array_equal(U2, U)
    finally:
        mpc_sqp.options_set("max_iter", 200)


@pytest.mark.parametrize(("name", "value"), [("nlp_solver_tol_min_step_norm", 1e-12),
                                           ("store_iterates", True),
                                           ("nlp_solver_warm_start_first_qp", True)])
def test_sqp_only_options_are_refused_for_sqp_only(name, value):
    so = SimpleNamespace(**{name: value})  # the check reads the options by name
    check_loop_options(so, "SQP_RTI")  # acados' SQP_RTI ignores it: accepted
    with pytest.raises(UnsupportedOcpError, match=name):
        check_loop_options(so, "SQP")


def test_the_step_length_reaches_the_settings():
    so = acados_template().AcadosOcp().solver_options
    name = ("globalization_fixed_step_length" if hasattr(so, "globalization_fixed_step_length")
            else "nlp_solver_step_length")
    setattr(so, name, 0.7)
    assert sqp_options(so).step_length == 0.7


def test_qp_warm_start_switched_off_again_as_acados(mpc_sqp):
    """qp_warm_start 2 (hot) for a solve, then 0: from then on every QP is cold-started again, as
    in acados (the setting the QP solver still holds from the warm solve must not stay)."""
    ref = build_ocp_solver(bounds_ocp("SQP"), use_cython=False)[0]
    mpc = mpc_sqp
    mpc.options_set("max_iter", 200)
    for warm in (2, 0):
        for s in (ref, mpc):
            for name in TOL_NAMES:
                s.options_set(f"tol_{name}", 1e-10)
            s.options_set("qp_warm_start", warm)
            zero_iterate(s, mpc.N)
            s.set(0, "lbx", X0)
            s.set(0, "ubx", X0)
        assert ref.solve() == 0 and mpc.solve(raise_on_failure=False) == 0
        S = ref.get_stats("statistics")
        np.testing.assert_array_equal(mpc.get_stats()["qp_iter"], S[6, 1:], err_msg=f"{warm}")


def nan_ocp():
    """x⁺ has sqrt(x_0 + 1): NaN at an iterate with x_0 < -1."""
    ocp = acados_template().AcadosOcp()
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    ocp.model.name = "mut_nan_sqrt"
    ocp.model.x, ocp.model.u = x, u
    ocp.model.disc_dyn_expr = ca.vertcat(x[0] + 0.1 * x[1],
                                         x[1] + 0.1 * (u[0] + ca.sqrt(x[0] + 1.0)))
    ocp.dims.N = 5
    c = ocp.cost
    c.cost_type = c.cost_type_e = "LINEAR_LS"
    c.W, c.W_e = np.eye(3), np.eye(2)
    c.Vx, c.Vu = np.vstack([np.eye(2), np.zeros((1, 2))]), np.array([[0.0], [0.0], [1.0]])
    c.Vx_e, c.yref, c.yref_e = np.eye(2), np.zeros(3), np.zeros(2)
    ocp.constraints.x0 = np.zeros(2)
    so = ocp.solver_options
    so.tf, so.integrator_type, so.nlp_solver_type = 0.5, "DISCRETE", "SQP"
    so.qp_solver, so.hessian_approx = "PARTIAL_CONDENSING_HPIPM", "GAUSS_NEWTON"
    return ocp


def test_a_nan_residual_gives_status_1_as_acados(cache_dir):
    ref = build_ocp_solver(nan_ocp(), use_cython=False, cache_dir=cache_dir)[0]
    mpc = ResidualLearningMPC(nan_ocp(), cache_dir=cache_dir)
    for s in (ref, mpc):
        for k in range(6):
            s.set(k, "x", np.array([-3.0, 0.0]))
    status_ref = ref.solve()
    assert status_ref == 1
    assert mpc.solve(raise_on_failure=False) == status_ref
    assert np.isnan(mpc.get_stats()["residuals"][0]).any()
    for k in range(6):
        mpc.set(k, "x", np.array([-3.0, 0.0]))
    with pytest.raises(SolverError) as err:
        mpc.solve()
    assert err.value.status == 1


def test_the_statistics_table_equals_acados(mpc_sqp):
    """``get_stats()["statistics"]`` row by row as acados' ``get_stats("statistics")``:
    iteration numbers, QP statuses and iterations, step lengths (the residual rows are
    compared in test_sqp_equivalence)."""
    ref = build_ocp_solver(bounds_ocp("SQP"), use_cython=False)[0]
    mpc = mpc_sqp
    mpc.options_set("max_iter", 200)
    for s in (ref, mpc):
        for name in TOL_NAMES:
            s.options_set(f"tol_{name}", 1e-8)
            s.options_set(f"qp_tol_{name}", 1e-8)
        s.options_set("qp_warm_start", 0)
        zero_iterate(s, mpc.N)
        s.set(0, "lbx", X0)
        s.set(0, "ubx", X0)
    assert ref.solve() == 0 and mpc.solve(raise_on_failure=False) == 0
    S, ours = ref.get_stats("statistics"), mpc.get_stats()["statistics"]
    assert ours.shape == S.shape and S.shape[1] >= 3
    for row in (0, 5, 6, 7):
        np.testing.assert_array_equal(ours[row], S[row], err_msg=f"row {row}")
