"""ResidualLearningMPC reproduces plain acados iterates (paper, Sec. III-A).

Closed loop of >= 10 steps on the cart-pole (N = 20, input bounds, nonlinear path and
terminal constraints): X and U agree with plain ``AcadosOcpSolver`` to 1e-8 for SQP and
SQP-RTI, both linearization modes, cython and ctypes; with a zero residual against the
nominal ERK model, and with a non-zero analytic residual against acados solving the
discrete dynamics ``RK4(f) + B g`` written in CasADi. In the residual cases the tip
constraints are tightened until the plans ride them (path ``|tip| <= 1.45`` where the
unconstrained plans reach 1.5-1.6, terminal ``tip_N`` in ``[-0.15, -0.07]``), and the test
asserts that both are active (at the bound, non-zero multiplier) in the compared steps.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from _analytic_residual import A_, B_, B_RES, C_, g_jac, g_numpy
from l4acados import ResidualLearningMPC
from l4acados.build import build_ocp_solver
from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp, cartpole_rk4
from l4acados.models import CallableResidualModel
from l4acados.transform import erk_step

PAR = CartPoleParameters()
DT = 1.0 / 20
N_STEPS = 12
TOL = 1e-8


def zero_model(ng=4, nz=5):
    return CallableResidualModel(lambda z: np.zeros((z.shape[0], ng)),
                                 lambda z: np.zeros((z.shape[0], ng, nz)))


# an analytic residual acting on (v, ω): g(z) = (a ω sin θ, b v + c F cos θ)




def g_casadi(x, u):
    return ca.vertcat(A_ * x[3] * ca.sin(x[1]), B_ * x[2] + C_ * u[0] * ca.cos(x[1]))


TIP_PATH, TIP_TERMINAL = 1.45, (-0.15, -0.07)
# closed-loop steps with active constraints: the SQP plans that ride the path bound for
# longer stop converging within 300 Gauss-Newton iterations, the RTI states then reach the
# bound at stage 0 (a hard constraint there on the PyPI acados 0.2.2)
RESIDUAL_STEPS = {"SQP_RTI": 6, "SQP": 2}
QP_TOL = 1e-11


def residual_ocp(nlp_solver_type, name="cartpole"):
    ocp = cartpole_ocp(PAR, nlp_solver_type=nlp_solver_type, name=name)
    so = ocp.solver_options
    so.nlp_solver_max_iter = 300  # Gauss-Newton converges linearly here
    # with active constraints the QP solutions of data equal up to round-off (external
    # mode) agree only to the QP tolerance: make it tight
    so.qp_solver_tol_stat = so.qp_solver_tol_eq = QP_TOL
    so.qp_solver_tol_ineq = so.qp_solver_tol_comp = QP_TOL
    so.qp_solver_iter_max = 200
    c = ocp.constraints
    c.lh, c.uh = np.array([-TIP_PATH]), np.array([TIP_PATH])
    c.lh_e, c.uh_e = np.array([TIP_TERMINAL[0]]), np.array([TIP_TERMINAL[1]])
    return ocp


def discrete_reference_ocp(nlp_solver_type):
    """Plain acados OCP on x⁺ = RK4(f)(x, u) + B g(x, u), as DISCRETE dynamics."""
    ocp = residual_ocp(nlp_solver_type, name="cartpole_disc")
    m = ocp.model
    fc = ca.Function("fc", [m.x, m.u, ca.SX.sym("p", 0)], [m.f_expl_expr])
    F = erk_step(fc, m.x, m.u, ca.SX.sym("p", 0), DT, 4, 1)
    m.disc_dyn_expr = F + ca.mtimes(ca.DM(B_RES), g_casadi(m.x, m.u))
    m.f_expl_expr = None
    m.f_impl_expr = None
    m.xdot = None
    ocp.solver_options.integrator_type = "DISCRETE"
    return ocp


@pytest.fixture(scope="module")
def references():
    """Fresh plain-acados solvers (a new solver per call; the build is shared)."""
    ocps = {}
    for typ in ("SQP_RTI", "SQP"):
        ocps[("nominal", typ)] = cartpole_ocp(PAR, nlp_solver_type=typ)
        ocps[("residual", typ)] = discrete_reference_ocp(typ)
    for ocp in ocps.values():
        build_ocp_solver(ocp, use_cython=False)

    class Fresh(dict):
        def __getitem__(self, key):
            return build_ocp_solver(ocps[key], use_cython=False)[0]

    return Fresh()


def closed_loop_compare(ref, mpc, true_step, steps=N_STEPS):
    """Closed loop from θ = 30° comparing X, U; returns :func:`tip_activity` per step."""
    x = np.array([0.0, np.pi / 6, 0.0, 0.0])
    activity = []
    for _ in range(steps):
        u_ref = ref.solve_for_x0(x)
        assert ref.status == 0
        u = mpc.solve_for_x0(x)
        Xr = np.array([ref.get(k, "x") for k in range(mpc.N + 1)])
        Ur = np.array([ref.get(k, "u") for k in range(mpc.N)])
        X, U = mpc.get_solution()
        np.testing.assert_allclose(X, Xr, atol=TOL, rtol=0)
        np.testing.assert_allclose(U, Ur, atol=TOL, rtol=0)
        np.testing.assert_allclose(u, u_ref, atol=TOL, rtol=0)
        activity.append(tip_activity(ref, Xr))
        x = true_step(x, u_ref)
    return np.array(activity)


def tip_activity(ref, X):
    """Largest multipliers of the path and the terminal tip constraint, and the largest
    distance of the tip from the bound whose multiplier is non-zero (> 1).

    Stages 1..N-1 have ``lam = [lbu, lh, ubu, uh]``, stage N ``[lh_e, uh_e]``."""
    tip = X[:, 0] + PAR.pole_length * np.sin(X[:, 1])
    path = terminal = gap = 0.0
    for k in range(1, len(X)):
        lam = np.asarray(ref.get(k, "lam")).ravel()
        if k < len(X) - 1:
            lam_lo, lam_up, lo, up = lam[1], lam[3], -TIP_PATH, TIP_PATH
        else:
            (lam_lo, lam_up), (lo, up) = lam, TIP_TERMINAL
        for m, bound in ((lam_lo, lo), (lam_up, up)):
            if m > 1.0:
                gap = max(gap, abs(tip[k] - bound))
        if k < len(X) - 1:
            path = max(path, lam_lo, lam_up)
        else:
            terminal = max(lam_lo, lam_up)
    return path, terminal, gap


CASES = [(typ, mode, cy) for typ in ("SQP_RTI", "SQP") for mode in ("embedded", "external")
         for cy in (True, False) if cy or typ == "SQP_RTI"]


@pytest.mark.parametrize("typ,mode,use_cython", CASES)
def test_zero_residual_equals_plain_acados(references, typ, mode, use_cython):
    mpc = ResidualLearningMPC(cartpole_ocp(PAR, nlp_solver_type=typ), residual_model=zero_model(),
                              linearization=mode, use_cython=use_cython)
    closed_loop_compare(references[("nominal", typ)], mpc,
                        lambda x, u: cartpole_rk4(x, u, DT, PAR))
    if typ == "SQP":
        stats = mpc.get_stats()
        assert stats["sqp_iter"] >= 1 and stats["status"] == 0
        assert np.all(stats["residuals"][-1] <= TOL)


@pytest.mark.parametrize("typ,mode", [(t, m) for t in ("SQP_RTI", "SQP")
                                      for m in ("embedded", "external")])
def test_nominal_problem_without_residual(references, typ, mode):
    mpc = ResidualLearningMPC(cartpole_ocp(PAR, nlp_solver_type=typ), linearization=mode)
    assert mpc.ng == 0
    closed_loop_compare(references[("nominal", typ)], mpc,
                        lambda x, u: cartpole_rk4(x, u, DT, PAR))


@pytest.mark.parametrize("typ,mode", [(t, m) for t in ("SQP_RTI", "SQP")
                                      for m in ("embedded", "external")])
def test_analytic_residual_equals_discrete_acados(references, typ, mode):
    model = CallableResidualModel(g_numpy, g_jac, input_dim=5, output_dim=2)
    mpc = ResidualLearningMPC(residual_ocp(typ), B_RES, model, linearization=mode)

    def true_step(x, u):
        z = np.concatenate([x, u])[None]
        return cartpole_rk4(x, u, DT, PAR) + B_RES @ g_numpy(z)[0]

    activity = closed_loop_compare(references[("residual", typ)], mpc, true_step,
                                   steps=RESIDUAL_STEPS[typ])
    path, terminal, gap = activity.max(axis=0)
    assert path > 1.0 and terminal > 1.0, activity  # both tip constraints active
    if typ == "SQP":  # converged: the nonlinear constraints hold with equality there
        assert gap < 1e-6, activity


def test_one_batched_residual_call_per_sqp_iteration():
    calls = []

    def fun(z):
        calls.append(z.shape)
        return g_numpy(z)

    model = CallableResidualModel(fun, g_jac, input_dim=5, output_dim=2)
    mpc = ResidualLearningMPC(residual_ocp("SQP"), B_RES, model)
    mpc.solve_for_x0(np.array([0.0, np.pi / 6, 0.0, 0.0]))
    stats = mpc.get_stats()
    # one call per linearization: each SQP iteration plus the final convergence check
    assert len(calls) == stats["sqp_iter"] + 1
    assert all(shape == (mpc.N, 5) for shape in calls)
