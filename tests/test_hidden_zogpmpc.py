"""Zero-order GP-MPC on a system the other zoGPMPC tests do not use (issue 17's checks).

The planar quadrotor of :mod:`_hidden_systems` (nx 6, nu 2, N 40) with a GP-like residual:
the analytic mean ``g(z)`` and a full, ``z``-dependent ``2 x 2`` covariance ``Σ^d(z)``,
feedback ``K (2, 6)``, process noise, and every kind of tightened constraint: input bounds
(both sides), a state bound, both polytopic ``C x + D u`` rows, the slacked nonlinear tilt
constraint (both sides) and the terminal nonlinear constraint. Checked:

- covariances and back-offs of :class:`ZeroOrderGPMPC` (C and numpy backends) against the
  numpy reference :mod:`l4acados.uncertainty.propagate` fed with Jacobians computed here
  from the true dynamics in CasADi (``A_k, B_k`` of ``RK4(f) + B g`` at the iterate, the
  constraint rows ``C_j + D_j K``), not read from the solver;
- the QP obeys the bounds tightened in between (on the PyPI acados too);
- :class:`BatchZeroOrderGPMPC` instance ``i`` (own ``P0``, initial state, thrust bound)
  equals its own :class:`ZeroOrderGPMPC` to 1e-10 (list backend, acados' batch solver),
  also while another instance fails (NaN from the GP: status 1), C and numpy backends.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from _hidden_systems import (
    Q_B,
    QDT,
    QN,
    TMAX,
    CasadiResidual,
    quad_g,
    quad_ocp,
    quad_ode,
    quad_true_step,
    solve_single_and_compare,
)
from l4acados import BatchZeroOrderGPMPC, ZeroOrderGPMPC, _compat, acados_template
from l4acados.errors import ShapeError
from l4acados.transform import erk_step
from l4acados.uncertainty import (
    ZoroDescriptionError,
    constraint_backoffs,
    gamma_from_probability,
    propagate_covariances,
)

TOL = 1e-10
P_SAT = 0.9
BACKENDS = ["list"] + (["batch"] if _compat.has_batch_solver() else [])
W = np.diag([1e-6, 1e-6, 4e-6, 1e-5, 1e-5, 2e-5])


def cov(Z):
    """A full, z-dependent 2 x 2 predictive covariance (L Lᵀ), ``(rows, 2, 2)``."""
    L = np.zeros((Z.shape[0], 2, 2))
    L[:, 0, 0] = 0.01 * (1.0 + Z[:, 3] ** 2)
    L[:, 1, 0] = 0.004 * np.sin(Z[:, 2])
    L[:, 1, 1] = 0.008 * (1.0 + 0.5 * Z[:, 6])
    return L @ L.transpose(0, 2, 1)


def gp():
    return CasadiResidual(quad_g, 8, cov=cov)


def zo_ocp(typ="SQP_RTI"):
    ocp = quad_ocp(typ, "hq_zo")
    z = acados_template().ZoroDescription()
    z.W_mat = W
    z.P0_mat = 1e-5 * np.eye(6)
    z.fdbk_K_mat = K_FB
    z.idx_lbu_t, z.idx_ubu_t = [0, 1], [0, 1]
    z.idx_lbx_t, z.idx_ubx_t = [0], [0]
    z.idx_lg_t, z.idx_ug_t = [0, 1], [1]
    z.idx_lh_t, z.idx_uh_t = [0], [0]
    z.idx_uh_e_t = [0]
    ocp.zoro_description = z
    return ocp


def start(mpc):
    for k in range(QN):
        mpc.set(k, "u", np.ones(2))


# ------------------------------------------------------------- the independent reference
_x, _u, _p = ca.SX.sym("x", 6), ca.SX.sym("u", 2), ca.SX.sym("p", 1)
_F = (erk_step(ca.Function("f", [_x, _u, _p], [quad_ode(_x, _u, _p)]), _x, _u, _p, QDT, 4, 1)
      + ca.mtimes(ca.DM(Q_B), quad_g(ca.vertcat(_x, _u))))
_AB = ca.Function("AB", [_x, _u, _p], [ca.jacobian(_F, _x), ca.jacobian(_F, _u)])
_h = ca.sin(_x[2]) + 0.02 * _x[5]
_HX = ca.Function("hx", [_x], [ca.jacobian(_h, _x)])
_HE = ca.Function("he", [_x], [ca.jacobian(_x[0] + 0.2 * _x[1] ** 2, _x)])


def _lqr_gain() -> np.ndarray:
    """``K (2, 6)`` of the LQR at hover (``u = û + K (x − x̂)``: ``A + B K`` stable)."""
    A, B = (np.asarray(M) for M in _AB(np.zeros(6), np.ones(2), 0.0))
    Q, R, P = np.diag([10.0, 10.0, 1.0, 1.0, 1.0, 0.1]), np.eye(2), np.eye(6)
    for _ in range(500):
        K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A + B @ K)
    return K


K_FB = _lqr_gain()


def reference(X, U, P, P0):
    """Σ_0..Σ_N and the back-offs per field at the iterate ``X, U`` (stage parameters P)."""
    A = np.array([np.asarray(_AB(X[k], U[k], P[k])[0]) for k in range(QN)])
    B = np.array([np.asarray(_AB(X[k], U[k], P[k])[1]) for k in range(QN)])
    Sd = cov(np.hstack([X[:QN], U]))
    S = propagate_covariances(A, B, K_FB, Sd, Q_B, W, None, P0)
    g = gamma_from_probability(P_SAT)
    e = np.eye(8)
    Cg = np.zeros((2, 6))
    Cg[1, 3] = 1.0
    Dg = np.array([[1.0, -1.0], [0.0, 0.0]])
    path = range(1, QN)
    beta = {"u": constraint_backoffs(S[:QN], np.zeros((QN, 2, 6)), np.eye(2)[None], K_FB, g),
            "x": constraint_backoffs(S[1:QN], e[None, 4:5, :6], None, None, g),
            "g": constraint_backoffs(S[1:QN], Cg[None], Dg[None], K_FB, g),
            "h": np.array([constraint_backoffs(S[k], np.asarray(_HX(X[k])), None, None, g)
                           for k in path]),
            "h_e": constraint_backoffs(S[QN], np.asarray(_HE(X[QN])), None, None, g)}
    return S, beta


def check_against_reference(mpc, X, U, P, P0):
    S_ref, b = reference(X, U, P, P0)
    S = mpc.get_covariances()
    scale = np.abs(S_ref).max()
    np.testing.assert_allclose(S, S_ref, atol=1e-12 * scale, rtol=1e-9)
    got = mpc.get_backoffs()
    for key in ("lbu", "ubu"):
        np.testing.assert_allclose(got[key][:QN], b["u"], rtol=1e-9, atol=0)
    for key in ("lbx", "ubx"):
        np.testing.assert_allclose(got[key][1:QN], b["x"], rtol=1e-9, atol=0)
    np.testing.assert_allclose(got["lg"][1:QN], b["g"], rtol=1e-9, atol=0)
    np.testing.assert_allclose(got["ug"][1:QN], b["g"][:, 1:], rtol=1e-9, atol=0)
    for key in ("lh", "uh"):
        np.testing.assert_allclose(got[key][1:QN], b["h"], rtol=1e-9, atol=0)
    np.testing.assert_allclose(got["uh_e"], b["h_e"], rtol=1e-9, atol=0)
    assert np.isnan(got["ubx"][0]).all() and np.isnan(got["lg"][0]).all()


@pytest.fixture(scope="module")
def zo():
    return ZeroOrderGPMPC(zo_ocp(), Q_B, gp(), probability=P_SAT)


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_propagation_and_tightening_equal_the_reference(zo, backend):
    """Three RTI steps with a changing wind: at each preparation the covariances and every
    field's back-offs equal the reference computed from the true dynamics."""
    mpc = zo
    mpc.backend = backend
    mpc.solver.reset()
    start(mpc)
    P0 = np.diag([1e-4, 2e-4, 1e-4, 5e-4, 5e-4, 1e-3])
    mpc.set_initial_covariance(P0)
    mpc.set_process_noise(W)
    x = np.zeros(6)
    for step in range(3):
        P = (0.3 * np.sin(0.25 * np.arange(QN + 1) + 0.7 * step))[:, None]
        for k in range(QN + 1):
            mpc.set(k, "p", P[k])
        mpc.set(0, "lbx", x)
        mpc.set(0, "ubx", x)
        mpc.preparation()
        X, U = mpc.get_solution()
        check_against_reference(mpc, X, U, P, P0)
        mpc.feedback()
        # the QP obeyed the bounds tightened in between (bounds: the step satisfies them)
        Xn, Un = mpc.get_solution()
        tight = mpc.get_tightened_bounds()
        assert np.all(Un <= tight["ubu"][:QN] + 1e-8) and np.all(Un >= tight["lbu"][:QN] - 1e-8)
        assert np.all(Xn[1:QN, 4] <= tight["ubx"][1:QN, 0] + 1e-8)
        assert np.any(np.isclose(Un, tight["ubu"][:QN], atol=1e-7)
                      | np.isclose(Un, tight["lbu"][:QN], atol=1e-7))  # and one is active
        x = quad_true_step(x, Un[0], P[0, 0])
    mpc.backend = "c"


def test_c_and_numpy_backends_agree(zo):
    """The same RTI closed loop with either backend: plans, covariances, back-offs."""
    runs = {}
    for backend in ("c", "numpy"):
        zo.backend = backend
        zo.solver.reset()
        start(zo)
        zo.set_initial_covariance(1e-5 * np.eye(6))
        x, us = np.zeros(6), []
        for _ in range(3):
            u = zo.solve_for_x0(x)
            us.append(u)
            x = quad_true_step(x, u)
        runs[backend] = (np.array(us), zo.get_covariances(), zo.get_backoffs())
    zo.backend = "c"
    np.testing.assert_allclose(runs["c"][0], runs["numpy"][0], atol=TOL, rtol=0)
    np.testing.assert_allclose(runs["c"][1], runs["numpy"][1], atol=1e-14, rtol=1e-10)
    for key, v in runs["c"][2].items():
        np.testing.assert_allclose(v, runs["numpy"][2][key], atol=1e-14, rtol=1e-10)


# ---------------------------------------------------------------------------- the batch
@pytest.mark.parametrize("backend", BACKENDS)
def test_batch_instances_equal_single_zero_order_gpmpc(backend):
    n = 3
    batch = BatchZeroOrderGPMPC(zo_ocp(), n, Q_B, gp(), probability=P_SAT, backend=backend)
    singles = [ZeroOrderGPMPC(zo_ocp(), Q_B, gp(), probability=P_SAT) for _ in range(n)]
    X0 = np.zeros((n, 6))
    X0[:, 0] = [0.0, -0.1, 0.1]
    for i, s in enumerate(singles):
        start(s)
        P0 = (i + 1) * np.diag([1e-4, 1e-4, 1e-4, 3e-4, 3e-4, 5e-4])
        s.set_initial_covariance(P0)
        batch.set_initial_covariance(i, P0)
        ub = np.full(2, TMAX - 0.05 * i)  # instance i's own (nominal) thrust bound
        for k in range(QN):
            s.constraints_set(k, "ubu", ub)
            batch.set(i, k, "ubu", ub)
            batch.set(i, k, "u", np.ones(2))
    for _ in range(3):
        U0 = batch.solve_for_x0(X0)
        X, U = batch.get_solution()
        for i, s in enumerate(singles):
            solve_single_and_compare(s, X0[i], X[i], U[i], U0[i], TOL)
            np.testing.assert_allclose(batch.get_covariances(i), s.get_covariances(),
                                       atol=1e-16, rtol=1e-12)
            for key, v in s.get_backoffs().items():
                np.testing.assert_allclose(batch.get_backoffs(i)[key], v, atol=1e-16,
                                           rtol=1e-12)
        X0 = np.array([quad_true_step(X0[i], U0[i]) for i in range(n)])
    b0, b2 = batch.get_backoffs(0)["ubu"], batch.get_backoffs(2)["ubu"]
    assert not np.allclose(b0[:QN], b2[:QN])  # the instances' own P0 show


@pytest.mark.parametrize("uncertainty_backend", ["c", "numpy"])
def test_batch_failure_is_isolated(uncertainty_backend):
    """Instance 1's GP returns NaN (its guess is far out): it fails alone (status 1) and the
    propagation and tightening of the others equal their single controllers'."""
    n, model = 3, gp()
    batch = BatchZeroOrderGPMPC(zo_ocp(), n, Q_B, model, probability=P_SAT, backend="list",
                                uncertainty_backend=uncertainty_backend)
    singles = [ZeroOrderGPMPC(zo_ocp(), Q_B, gp(), probability=P_SAT,
                              backend=uncertainty_backend) for _ in range(n)]
    for s in singles:
        start(s)
    Xg = np.zeros((n, QN + 1, 6))
    Xg[1, :, 0] = 6.0
    batch.set_iterate(Xg, np.ones((n, QN, 2)))
    model.nan_if = lambda Z: Z[:, 0] > 5.0
    X0 = np.zeros((n, 6))
    X0[2, 0] = 0.1
    for _ in range(2):
        U0 = batch.solve_for_x0(X0, raise_on_failure=False)
        np.testing.assert_array_equal(batch.status, [0, 1, 0])
        X, U = batch.get_solution()
        for i in (0, 2):
            solve_single_and_compare(singles[i], X0[i], X[i], U[i], U0[i], TOL)
            np.testing.assert_allclose(batch.get_covariances(i), singles[i].get_covariances(),
                                       atol=1e-16, rtol=1e-12)


def test_bad_zoro_input():
    ocp = zo_ocp()
    ocp.zoro_description.fdbk_K_mat = np.zeros((6, 2))
    with pytest.raises(ShapeError, match=r"fdbk_K_mat: expected shape \(2, 6\)"):
        ZeroOrderGPMPC(ocp, Q_B, gp())
    ocp = zo_ocp()
    ocp.zoro_description.idx_ubx_t = [1]  # one state bound only
    with pytest.raises(ZoroDescriptionError, match=r"indices in \[0, 1\)"):
        ZeroOrderGPMPC(ocp, Q_B, gp())
    ocp = zo_ocp()
    ocp.zoro_description.idx_ug_e_t = [0]  # no terminal polytopic rows
    with pytest.raises(ZoroDescriptionError):
        ZeroOrderGPMPC(ocp, Q_B, gp())
    with pytest.raises(ShapeError, match=r"B: expected shape \(6, nd\)"):
        ZeroOrderGPMPC(zo_ocp(), np.ones((5, 2)), gp())
    with pytest.raises(ValueError, match=r"in \(0, 1\)"):
        ZeroOrderGPMPC(zo_ocp(), Q_B, gp(), probability=1.0)
