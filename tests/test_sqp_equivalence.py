"""SQP mode iterates as acados' own SQP, at any tolerance (issue 11).

Plain ``AcadosOcpSolver`` against ``ResidualLearningMPC`` on cart-pole OCPs whose constraints
are active: input and state bounds with a nonlinear path constraint; soft constraints with L1
and L2 slack costs, a NONLINEAR_LS cost on stage parameters and a non-uniform time grid; IRK
in external mode; DISCRETE dynamics with a non-zero residual model. SQP at ``tol`` 1e-6, 1e-8,
1e-10 and SQP-RTI: the same status and iteration count at every closed-loop step, X and U
equal to 1e-8, and (from a cold start) our statistics equal to acados' (QP status and
iterations per SQP iteration, residuals per iterate).

Every solver is built once (module fixture); each test takes fresh solvers from the build
cache, so tests do not share iterates or options. The plain acados references are built
with acados' ctypes interface (the same C solver as with Cython, about a fifth of the build
time); ours with the default (Cython), as users build it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import pytest

from _analytic_residual import A_, B_, B_RES, C_, g_jac, g_numpy
from _pair import solve_both
from l4acados import ResidualLearningMPC
from l4acados.build import build_ocp_solver
from l4acados.errors import SolverError
from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp, cartpole_rk4
from l4acados.models import CallableResidualModel
from l4acados.transform import erk_step

PAR = CartPoleParameters()
N = 20
ATOL = 1e-8
STEPS = 3
TOLS = (1e-6, 1e-8, 1e-10)
X0 = np.array([0.0, 0.5, 0.0, 0.0])
FMAX = 12.0
VMAX = 3.5
TIP = 1.5
SOFT_STEPS = np.linspace(0.6, 1.4, N) / np.linspace(0.6, 1.4, N).sum()  # sums to tf = 1


# ----------------------------------------------------------------------- the OCPs
def bounds_ocp(typ: str):
    """Input bounds, a state bound on v and a nonlinear tip constraint, all active."""
    ocp = cartpole_ocp(PAR, nlp_solver_type=typ, fmax=FMAX, name="sqpeq_bounds")
    ocp.constraints.idxbx = np.array([2])
    ocp.constraints.lbx = np.array([-VMAX])
    ocp.constraints.ubx = np.array([VMAX])
    for h in ("lh", "lh_e"):
        setattr(ocp.constraints, h, np.array([-TIP]))
    for h in ("uh", "uh_e"):
        setattr(ocp.constraints, h, np.array([TIP]))
    ocp.solver_options.nlp_solver_max_iter = 200
    return ocp


def soft_ocp(typ: str):
    """Soft tip constraint and soft v bound (L1 and L2 slack costs), NONLINEAR_LS on a stage
    parameter (cart reference), non-uniform time steps."""
    ocp = cartpole_ocp(PAR, nlp_solver_type=typ, fmax=FMAX, name="sqpeq_soft",
                       cost="NONLINEAR_LS")
    m = ocp.model
    pref = ca.SX.sym("p_ref", 1)
    m.p = pref
    ocp.parameter_values = np.zeros(1)
    m.cost_y_expr = ca.vertcat(m.x[0] - pref, m.x[1:], m.u)
    m.cost_y_expr_e = ca.vertcat(m.x[0] - pref, m.x[1:])
    c = ocp.constraints
    c.lh, c.uh = np.array([-0.4]), np.array([0.4])
    c.idxsh = np.array([0])
    c.idxbx = np.array([2])
    c.lbx, c.ubx = np.array([-1.0]), np.array([1.0])
    c.idxsbx = np.array([0])
    ocp.cost.zl = np.array([10.0, 5.0])
    ocp.cost.zu = np.array([10.0, 5.0])
    ocp.cost.Zl = np.array([100.0, 50.0])
    ocp.cost.Zu = np.array([100.0, 50.0])
    so = ocp.solver_options
    so.time_steps = SOFT_STEPS
    so.tf = 1.0
    so.nlp_solver_max_iter = 200
    return ocp


def irk_ocp(typ: str):
    ocp = cartpole_ocp(PAR, nlp_solver_type=typ, fmax=FMAX, name="sqpeq_irk", integrator="IRK")
    ocp.solver_options.sim_method_newton_iter = 8
    ocp.solver_options.nlp_solver_max_iter = 200
    return ocp


# an analytic residual on (v, ω), as in test_equivalence




def _discrete(ocp, with_residual: bool):
    m = ocp.model
    p0 = ca.SX.sym("p", 0)
    fc = ca.Function("fc", [m.x, m.u, p0], [m.f_expl_expr])
    F = erk_step(fc, m.x, m.u, p0, 1.0 / N, 4, 1)
    if with_residual:
        x, u = m.x, m.u
        g = ca.vertcat(A_ * x[3] * ca.sin(x[1]), B_ * x[2] + C_ * u[0] * ca.cos(x[1]))
        F = F + ca.mtimes(ca.DM(B_RES), g)
    m.disc_dyn_expr = F
    m.f_expl_expr = m.f_impl_expr = m.xdot = None
    ocp.solver_options.integrator_type = "DISCRETE"
    ocp.solver_options.nlp_solver_max_iter = 200
    return ocp


def discrete_nominal_ocp(typ: str):
    return _discrete(cartpole_ocp(PAR, nlp_solver_type=typ, fmax=FMAX, name="sqpeq_disc"), False)


def discrete_reference_ocp(typ: str):
    return _discrete(cartpole_ocp(PAR, nlp_solver_type=typ, fmax=FMAX, name="sqpeq_dref"), True)


def true_step_residual(x, u):
    z = np.concatenate([x, u])[None]
    return cartpole_rk4(x, u, 1.0 / N, PAR) + B_RES @ g_numpy(z)[0]


@dataclass(frozen=True)
class Case:
    name: str
    reference: Any  # typ -> plain acados OCP
    ours: Any  # typ -> OCP handed to ResidualLearningMPC
    kwargs: Any  # () -> ResidualLearningMPC keyword arguments
    true_step: Any
    stage_p: bool = False


def _nominal_step(x, u):
    return cartpole_rk4(x, u, 1.0 / N, PAR)


CASES = {
    "bounds": Case("bounds", bounds_ocp, bounds_ocp, lambda: {}, _nominal_step),
    "soft": Case("soft", soft_ocp, soft_ocp, lambda: {}, None, stage_p=True),
    "irk": Case("irk", irk_ocp, irk_ocp, lambda: {"linearization": "external"}, _nominal_step),
    "discrete": Case("discrete", discrete_reference_ocp, discrete_nominal_ocp,
                     lambda: {"B": B_RES, "residual_model": CallableResidualModel(
                         g_numpy, g_jac, input_dim=5, output_dim=2)}, true_step_residual),
}


@pytest.fixture(scope="module")
def solvers():
    """Build every solver once; each call of the returned factory gives fresh solvers."""
    for case in CASES.values():
        for typ in ("SQP", "SQP_RTI"):
            build_ocp_solver(case.reference(typ), use_cython=False)
        ResidualLearningMPC(case.ours("SQP"), **case.kwargs())

    def make(name: str, typ: str):
        case = CASES[name]
        ref = build_ocp_solver(case.reference(typ), use_cython=False)[0]
        mpc = ResidualLearningMPC(case.ours(typ), **case.kwargs())
        if case.stage_p:
            for k in range(N + 1):
                p = np.array([0.3 * np.sin(0.4 * k)])
                ref.set(k, "p", p)
                mpc.set(k, "p", p)
        return ref, mpc

    return make


def _set_tol(solver, tol: float) -> None:
    for f in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
        solver.options_set(f, tol)


def _reference_solution(ref):
    X = np.array([ref.get(k, "x") for k in range(N + 1)])
    U = np.array([ref.get(k, "u") for k in range(N)]).reshape(N, -1)
    return X, U


def _simulate(x, u, case):
    if case.true_step is not None:
        return case.true_step(x, u)
    return cartpole_rk4(x, u, float(SOFT_STEPS[0]), PAR)


def closed_loop(ref, mpc, case, typ):
    x = X0.copy()
    iters, U_first = [], None
    for step in range(STEPS):
        status_ref, status = solve_both(ref, mpc, x)
        stats = mpc.get_stats()
        assert status == status_ref
        X, U = mpc.get_solution()
        Xr, Ur = _reference_solution(ref)
        np.testing.assert_allclose(X, Xr, atol=ATOL, rtol=0)
        np.testing.assert_allclose(U, Ur, atol=ATOL, rtol=0)
        if typ == "SQP":
            assert stats["sqp_iter"] == ref.get_stats("sqp_iter")
        elif step == 0:  # the QP of the RTI iteration, as acados' RTI statistics give it
            S = ref.get_stats("statistics")
            assert stats["sqp_iter"] == 1
            assert (stats["qp_status"][0], stats["qp_iter"][0]) == (S[1, -1], S[2, -1])
        if typ == "SQP" and step == 0:
            # from the same cold start the QPs agree to round-off: the same QP iterations and
            # statuses, the same residuals. (Later steps start at a converged iterate, where
            # round-off of the two dynamics codes, ~1e-15, can cost HPIPM one iteration more.)
            S = ref.get_stats("statistics")
            np.testing.assert_array_equal(stats["qp_iter"], S[6, 1:])
            np.testing.assert_array_equal(stats["qp_status"], S[5, 1:])
            ours = stats["statistics"]
            assert ours.shape == S.shape
            n_eval = stats["residuals"].shape[0]
            np.testing.assert_allclose(ours[1:5, :n_eval], S[1:5, :n_eval], rtol=1e-6,
                                       atol=1e-9)
        iters.append(stats["sqp_iter"])
        U_first = Ur if U_first is None else U_first
        x = _simulate(x, Ur[0], case)
    return iters, U_first


@pytest.mark.parametrize("tol", TOLS)
@pytest.mark.parametrize("name", list(CASES))
def test_sqp_equals_acados_sqp(solvers, name, tol):
    ref, mpc = solvers(name, "SQP")
    _set_tol(ref, tol)
    _set_tol(mpc, tol)
    iters, U_first = closed_loop(ref, mpc, CASES[name], "SQP")
    assert all(i >= 2 for i in iters)
    assert np.isclose(np.abs(U_first).max(), FMAX, atol=1e-6)  # the input bound is active


@pytest.mark.parametrize("name", list(CASES))
def test_sqp_rti_equals_acados_sqp_rti(solvers, name):
    ref, mpc = solvers(name, "SQP_RTI")
    closed_loop(ref, mpc, CASES[name], "SQP_RTI")


def test_active_state_and_path_constraints():
    """The 'bounds' OCP is a fair test: the v bound and the tip constraint are active."""
    ref = build_ocp_solver(bounds_ocp("SQP"), use_cython=False)[0]
    ref.set(0, "lbx", X0)
    ref.set(0, "ubx", X0)
    assert ref.solve() == 0
    X, _ = _reference_solution(ref)
    assert np.isclose(np.abs(X[1:N, 2]).max(), VMAX, atol=1e-6)
    tip = X[:, 0] + PAR.pole_length * np.sin(X[:, 1])
    assert np.isclose(np.abs(tip).max(), TIP, atol=1e-6)


def test_maxiter_as_acados(solvers):
    """An unreachable tolerance: both stop after nlp_solver_max_iter QPs with status 2,
    without a residual test of the last iterate."""
    ref, mpc = solvers("bounds", "SQP")
    _set_tol(ref, 1e-15)
    _set_tol(mpc, 1e-15)
    # max_iter of the reference is fixed at build time (200); ours follows options_set
    mpc.options_set("max_iter", 200)
    for s in (ref, mpc):
        s.set(0, "lbx", X0)
        s.set(0, "ubx", X0)
    assert ref.solve() == 2
    assert mpc.solve(raise_on_failure=False) == 2
    stats = mpc.get_stats()
    assert stats["sqp_iter"] == ref.get_stats("sqp_iter") == 200
    assert stats["residuals"].shape == (200, 4)  # iterates 0..199, the 200th not evaluated
    assert np.isnan(stats["statistics"][1:5, -1]).all()
    X, U = mpc.get_solution()
    Xr, Ur = _reference_solution(ref)
    np.testing.assert_allclose(X, Xr, atol=ATOL, rtol=0)
    np.testing.assert_allclose(U, Ur, atol=ATOL, rtol=0)


def test_qp_failure_status_as_acados(solvers):
    """An infeasible initial state: both report QP failure (4) in the same iteration."""
    ref, mpc = solvers("bounds", "SQP")
    x0 = np.array([1.2, 0.9, 0.0, 0.0])  # the tip constraint cannot hold at stage 0
    for s in (ref, mpc):
        s.set(0, "lbx", x0)
        s.set(0, "ubx", x0)
    status_ref = ref.solve()
    assert status_ref == 4
    assert mpc.solve(raise_on_failure=False) == status_ref
    stats = mpc.get_stats()
    assert stats["sqp_iter"] == ref.get_stats("sqp_iter")
    assert stats["qp_status"][-1] == ref.get_stats("statistics")[5, -1] != 0


def test_rti_feedback_reports_the_qp_failure_as_acados(solvers):
    """SQP_RTI on the infeasible initial state: ``feedback()`` raises :class:`SolverError`
    with acados' status, or returns it with ``raise_on_failure=False``."""
    ref, mpc = solvers("bounds", "SQP_RTI")
    x0 = np.array([1.2, 0.9, 0.0, 0.0])
    for s in (ref, mpc):
        s.set(0, "lbx", x0)
        s.set(0, "ubx", x0)
    status_ref = ref.solve()
    assert status_ref == 4
    mpc.preparation()
    with pytest.raises(SolverError, match="feedback returned status 4") as err:
        mpc.feedback()
    assert err.value.status == status_ref
    mpc.preparation()
    assert mpc.feedback(raise_on_failure=False) == status_ref
    assert mpc.get_stats()["status"] == status_ref


@pytest.mark.parametrize("warm", [1, 2])
@pytest.mark.parametrize("name", ["bounds", "soft"])
def test_qp_warm_start_as_acados(solvers, name, warm):
    """qp_warm_start set at run time: acados cold-starts the first QP of each solve and
    warm-starts the later ones; so does the loop."""
    ref, mpc = solvers(name, "SQP")
    for s in (ref, mpc):
        _set_tol(s, 1e-10)
        s.options_set("qp_warm_start", warm)
    closed_loop(ref, mpc, CASES[name], "SQP")


def test_qp_tolerances_set_separately_as_acados(solvers):
    """qp_tol_X after tol_X: the QP gets its own tolerance, as in acados."""
    ref, mpc = solvers("bounds", "SQP")
    for s in (ref, mpc):
        _set_tol(s, 1e-10)
        s.options_set("qp_tol_stat", 1e-11)
        s.options_set("qp_tol_comp", 1e-12)
    closed_loop(ref, mpc, CASES["bounds"], "SQP")


def test_options_from_solver_options_as_acados():
    """The issue's case, everything from solver_options: tol 1e-10, a QP tolerance of its
    own and warm-started QPs, on input bounds with an active nonlinear path constraint."""
    def ocp():
        o = bounds_ocp("SQP")
        o.model.name = "sqpeq_opts"
        so = o.solver_options
        so.tol = 1e-10
        so.qp_solver_tol_ineq = 1e-11
        so.qp_solver_warm_start = 1
        return o

    ref = build_ocp_solver(ocp(), use_cython=False)[0]
    mpc = ResidualLearningMPC(ocp())
    iters, _ = closed_loop(ref, mpc, CASES["bounds"], "SQP")
    assert all(i < 200 for i in iters)  # converged, as acados


def test_eval_residual_at_max_iter_as_acados(solvers):
    """acados 0.6: with eval_residual_at_max_iter the iterate after the last QP is tested
    too, so a solve converging in exactly max_iter QPs ends with status 0, not 2."""
    if not hasattr(bounds_ocp("SQP").solver_options, "eval_residual_at_max_iter"):
        pytest.skip("this acados has no solver_options.eval_residual_at_max_iter")
    ref, _ = solvers("bounds", "SQP")
    _set_tol(ref, 1e-10)
    ref.set(0, "lbx", X0)
    ref.set(0, "ubx", X0)
    assert ref.solve() == 0
    k = ref.get_stats("sqp_iter")

    def ocp(flag):
        o = bounds_ocp("SQP")
        o.model.name = f"sqpeq_evalmax{int(flag)}"
        o.solver_options.tol = 1e-10
        o.solver_options.nlp_solver_max_iter = k
        o.solver_options.eval_residual_at_max_iter = flag
        return o

    for flag, expected in ((True, 0), (False, 2)):
        ref = build_ocp_solver(ocp(flag), use_cython=False)[0]
        mpc = ResidualLearningMPC(ocp(flag))
        for s in (ref, mpc):
            s.set(0, "lbx", X0)
            s.set(0, "ubx", X0)
        assert ref.solve() == expected
        assert mpc.solve(raise_on_failure=False) == expected
        assert mpc.get_stats()["sqp_iter"] == ref.get_stats("sqp_iter") == k
        np.testing.assert_allclose(mpc.get_solution()[0], _reference_solution(ref)[0],
                                   atol=ATOL, rtol=0)
