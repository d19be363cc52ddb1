"""ZeroOrderGPMPC on a linear double integrator with a constant GP covariance.

x⁺ = A x + B u + B_d (g + noise), g ≡ 0 with Σ^d ≡ s², process noise W, feedback K:
- propagated Σ_k equals the closed form AKᵏ P0 AKᵏᵀ + Σ_{i<k} AKⁱ Q AKⁱᵀ (C and numpy);
- bounds set by the custom update between rti_phase 1 and 2 are those of the QP's solution;
- zero uncertainty reproduces the nominal ResidualLearningMPC;
- growing uncertainty moves the plan away from the tightened bound;
- "fixed" vs "zero-order", SQP vs SQP-RTI, numpy vs C backends, nominal-bound updates.
One cython build (shared by all variants) and one ctypes build of the nominal reference.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from l4acados import ResidualLearningMPC, ZeroOrderGPMPC, acados_template
from l4acados.controllers.zero_order_gpmpc import PropagationError
from l4acados.errors import ShapeError
from l4acados.models import CallableResidualModel
from l4acados.uncertainty import ZoroDescriptionError, gamma_from_probability

DT, N = 0.1, 10
A_LIN = np.array([[1.0, DT], [0.0, 1.0]])
B_LIN = np.array([[DT**2 / 2], [DT]])
B_D = np.array([[0.0], [1.0]])
K_FB = np.array([[-2.0, -1.5]])
UB = 0.8
P_SAT = 0.95


def linear_ocp(nlp_solver_type="SQP", *, zoro=True, name="zo_dblint"):
    at = acados_template()
    ocp = at.AcadosOcp()
    m = at.AcadosModel()
    m.name = name
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    m.x, m.u = x, u
    m.disc_dyn_expr = ca.mtimes(ca.DM(A_LIN), x) + ca.mtimes(ca.DM(B_LIN), u)
    ocp.model = m
    ocp.dims.N = N
    ocp.cost.cost_type = ocp.cost.cost_type_e = "LINEAR_LS"
    ocp.cost.W = np.diag([10.0, 0.1, 0.01])
    ocp.cost.W_e = np.diag([10.0, 0.1])
    ocp.cost.Vx = np.vstack([np.eye(2), np.zeros((1, 2))])
    ocp.cost.Vu = np.vstack([np.zeros((2, 1)), np.eye(1)])
    ocp.cost.Vx_e = np.eye(2)
    ocp.cost.yref = np.array([1.0, 0.0, 0.0])  # beyond the bound UB: the bound is active
    ocp.cost.yref_e = np.array([1.0, 0.0])
    c = ocp.constraints
    c.idxbu, c.lbu, c.ubu = np.array([0]), np.array([-5.0]), np.array([5.0])
    c.idxbx, c.lbx, c.ubx = np.array([0]), np.array([-10.0]), np.array([UB])
    c.idxbx_e, c.lbx_e, c.ubx_e = np.array([0]), np.array([-10.0]), np.array([UB])
    c.x0 = np.zeros(2)
    so = ocp.solver_options
    so.tf = N * DT
    so.integrator_type = "DISCRETE"
    so.nlp_solver_type = nlp_solver_type
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.hessian_approx = "GAUSS_NEWTON"
    so.nlp_solver_max_iter = 50
    so.tol = 1e-8
    if zoro:
        z = at.ZoroDescription()
        z.W_mat = 1e-4 * np.eye(2)
        z.P0_mat = np.zeros((2, 2))
        z.fdbk_K_mat = K_FB
        z.idx_ubx_t, z.idx_ubx_e_t = [0], [0]
        z.idx_lbu_t, z.idx_ubu_t = [0], [0]
        ocp.zoro_description = z
    return ocp


class ConstantCovariance:
    """g ≡ 0 with Σ^d ≡ s2 (mutable), counting covariance requests."""

    def __init__(self, s2=4e-3):
        self.s2 = s2
        self.calls = 0
        self.model = CallableResidualModel(
            lambda z: np.zeros((z.shape[0], 1)), lambda z: np.zeros((z.shape[0], 1, 3)),
            covariance=self._cov, input_dim=3, output_dim=1)

    def _cov(self, z):
        self.calls += 1
        return np.full((z.shape[0], 1, 1), self.s2)


def closed_form(P0, W, s2, K, k):
    AK = A_LIN + B_LIN @ K
    Q = W + s2 * B_D @ B_D.T
    Ak = np.linalg.matrix_power(AK, k)
    S = Ak @ P0 @ Ak.T
    for i in range(k):
        Ai = np.linalg.matrix_power(AK, i)
        S = S + Ai @ Q @ Ai.T
    return S


@pytest.fixture(scope="module")
def residual():
    return ConstantCovariance()


@pytest.fixture(scope="module")
def zo(residual, cache_dir):
    return ZeroOrderGPMPC(linear_ocp(), B_D, residual.model, probability=P_SAT,
                          cache_dir=cache_dir)


def fresh(mpc):
    for k in range(N + 1):
        mpc.set(k, "x", np.zeros(2))
    for k in range(N):
        mpc.set(k, "u", np.zeros(1))


def test_covariances_match_closed_form(zo, residual):
    rng = np.random.default_rng(1)
    L = rng.standard_normal((2, 2))
    P0 = 1e-3 * L @ L.T
    zo.set_initial_covariance(P0)
    zo.set_process_noise(2e-4 * np.eye(2))
    for backend in ("c", "numpy"):
        zo.backend = backend
        fresh(zo)
        zo.solve_for_x0(np.zeros(2))
        S = zo.get_covariances()
        assert S.shape == (N + 1, 2, 2)
        for k in range(N + 1):
            np.testing.assert_allclose(S[k], closed_form(P0, 2e-4 * np.eye(2), residual.s2,
                                                         K_FB, k), rtol=0, atol=1e-13)
        beta = zo.get_backoffs()
        gamma = gamma_from_probability(P_SAT)
        np.testing.assert_allclose(beta["ubx"][1:N, 0], gamma * np.sqrt(S[1:N, 0, 0]),
                                   rtol=1e-12)
        assert np.isnan(beta["ubx"][0, 0]) and np.isnan(beta["ubx"][N, 0])
        KSK = np.einsum("ij,kjl,ml->kim", K_FB, S[:N], K_FB)[:, 0, 0]
        np.testing.assert_allclose(beta["ubu"][:N, 0], gamma * np.sqrt(KSK), rtol=1e-12)
        np.testing.assert_allclose(beta["ubx_e"], gamma * np.sqrt(S[N, 0, 0]), rtol=1e-12)
    zo.backend = "c"
    zo.set_initial_covariance(np.zeros((2, 2)))
    zo.set_process_noise(1e-4 * np.eye(2))


def test_bounds_set_between_phases_shape_the_qp(zo):
    """The tightened bounds written after rti_phase 1 are the ones the QP of phase 2 obeys."""
    fresh(zo)
    zo.solve_for_x0(np.zeros(2))
    X, U = zo.get_solution()
    tight = zo.get_tightened_bounds()
    ub = tight["ubx"][1:N, 0]
    assert np.all(ub < UB)
    assert np.all(X[1:N, 0] <= ub + 1e-8)
    assert np.any(np.abs(X[1:N, 0] - ub) < 1e-7), "the tightened bound should be active"
    assert X[N, 0] <= tight["ubx_e"][0] + 1e-8
    assert np.all(np.abs(U[:, 0]) <= tight["ubu"][:N, 0] + 1e-8)


def test_zero_uncertainty_equals_nominal_mpc(residual, cache_dir):
    """Fresh solvers on both sides: the same QPs from the same (zero) initial state."""
    nominal = ResidualLearningMPC(linear_ocp(zoro=False, name="zo_dblint_nom"), B_D,
                                  residual.model, use_cython=False, cache_dir=cache_dir)
    ocp = linear_ocp()
    ocp.zoro_description.W_mat = np.zeros((2, 2))
    zo = ZeroOrderGPMPC(ocp, B_D, residual.model, probability=P_SAT, cache_dir=cache_dir)
    residual.s2 = 0.0
    try:
        x = np.zeros(2)
        for _ in range(3):
            u = zo.solve_for_x0(x)
            u_ref = nominal.solve_for_x0(x)
            Xz, Uz = zo.get_solution()
            Xn, Un = nominal.get_solution()
            np.testing.assert_allclose(Xz, Xn, rtol=0, atol=1e-10)
            np.testing.assert_allclose(Uz, Un, rtol=0, atol=1e-10)
            np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-10)
            assert np.all(zo.get_covariances() == 0.0)
            assert all(np.all(np.nan_to_num(b) == 0.0) for b in zo.get_backoffs().values())
            x = A_LIN @ x + B_LIN @ u_ref
        assert np.isclose(Xz[1:, 0].max(), UB, atol=1e-7)  # the nominal plan rides the bound
    finally:
        residual.s2 = 4e-3


def test_plan_moves_away_from_bound_as_uncertainty_grows(zo):
    gaps = []
    for scale in (0.0, 1.0, 4.0, 16.0):
        zo.set_process_noise(scale * 1e-4 * np.eye(2))
        fresh(zo)
        zo.solve_for_x0(np.zeros(2))
        X, _ = zo.get_solution()
        gaps.append(UB - X[1:, 0].max())
        sig = zo.get_covariances()[1:, 0, 0]
        assert np.all(np.diff(sig) > 0)
    zo.set_process_noise(1e-4 * np.eye(2))
    assert gaps[0] > 0  # the GP covariance alone already tightens
    assert np.all(np.diff(gaps) > 1e-4), gaps


def test_fixed_and_zero_order_variants(residual, cache_dir):
    """Σ does not depend on the iterate here, so both variants give the same plan; the
    fixed one propagates (and asks the model for Σ^d) once per solve."""
    plans, updates, cov_calls = {}, {}, {}
    for variant in ("zero-order", "fixed"):
        mpc = ZeroOrderGPMPC(linear_ocp(), B_D, residual.model, probability=P_SAT,
                             covariance_update=variant, cache_dir=cache_dir)
        n0, c0 = mpc.covariance_updates, residual.calls
        mpc.solve_for_x0(np.array([0.1, 0.0]))
        it = mpc.get_stats()["sqp_iter"]
        assert it >= 1
        updates[variant] = (mpc.covariance_updates - n0, it)
        cov_calls[variant] = residual.calls - c0
        plans[variant] = mpc.get_solution()
    assert updates["fixed"][0] == 1 and cov_calls["fixed"] == 1
    assert updates["zero-order"][0] == updates["zero-order"][1] + 1  # every preparation
    assert cov_calls["zero-order"] == updates["zero-order"][0]
    for a, b in zip(plans["zero-order"], plans["fixed"], strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)


def test_rti_closed_loop_c_equals_numpy(residual, cache_dir):
    runs = {}
    for backend in ("c", "numpy"):
        mpc = ZeroOrderGPMPC(linear_ocp("SQP_RTI"), B_D, residual.model,
                             probability={"ubx": P_SAT, "ubx_e": 0.99}, backoff_scaling_gamma=1.0,
                             backend=backend, cache_dir=cache_dir)
        x, xs = np.zeros(2), []
        for _ in range(6):
            mpc.preparation()
            u = mpc.solve_for_x0(x)
            x = A_LIN @ x + B_LIN @ u
            xs.append(x)
        runs[backend] = (np.array(xs), mpc.get_covariances(), mpc.get_backoffs())
        # linear-quadratic: one RTI iteration solves the QP with the bounds set in between
        X, _ = mpc.get_solution()
        ub = mpc.get_tightened_bounds()["ubx"][1:N, 0]
        assert np.all(X[1:N, 0] <= ub + 1e-8) and np.any(np.abs(X[1:N, 0] - ub) < 1e-7)
    np.testing.assert_allclose(runs["c"][0], runs["numpy"][0], atol=1e-10)
    np.testing.assert_allclose(runs["c"][1], runs["numpy"][1], atol=1e-12)
    for key in runs["c"][2]:
        np.testing.assert_allclose(runs["c"][2][key], runs["numpy"][2][key], atol=1e-12)
    beta, S = runs["c"][2], runs["c"][1]
    np.testing.assert_allclose(beta["ubx_e"] / np.sqrt(S[N, 0, 0]), gamma_from_probability(0.99),
                               rtol=1e-12)
    KSK = np.einsum("ij,kjl,ml->kim", K_FB, S[:N], K_FB)[:, 0, 0]
    np.testing.assert_allclose(beta["lbu"][:N, 0], np.sqrt(KSK), rtol=1e-12)  # common γ = 1


def test_nominal_bound_update_is_tightened(zo):
    zo.constraints_set(3, "ubx", np.array([0.5]))
    try:
        fresh(zo)
        zo.solve_for_x0(np.zeros(2))
        X, _ = zo.get_solution()
        tight = zo.get_tightened_bounds()["ubx"]
        beta = zo.get_backoffs()["ubx"]
        np.testing.assert_allclose(tight[3, 0], 0.5 - beta[3, 0])
        np.testing.assert_allclose(tight[4, 0], UB - beta[4, 0])
        assert X[3, 0] <= tight[3, 0] + 1e-8
        with pytest.raises(ShapeError, match="expected shape"):
            zo.constraints_set(3, "ubx", np.array([0.5, 0.1]))
    finally:
        zo.constraints_set(3, "ubx", np.array([UB]))


def test_results_before_first_update(residual, cache_dir):
    mpc = ZeroOrderGPMPC(linear_ocp(), B_D, residual.model, cache_dir=cache_dir)
    with pytest.raises(PropagationError, match="no covariance propagation"):
        mpc.get_covariances()
    assert mpc.N == N and mpc.nx == 2 and mpc.ng == 1 and mpc.B.shape == (2, 1)
    assert mpc.tightening.field("ubx").stages == tuple(range(1, N))


# ------------------------------------------------------------- validation (no build)
@pytest.mark.parametrize("mutate, error, match", [
    (lambda o: setattr(o, "zoro_description", None), ZoroDescriptionError, "zoro_description"),
    (lambda o: setattr(o.zoro_description, "idx_ubx_t", [1]), ZoroDescriptionError,
     r"indices in \[0, 1\)"),
    (lambda o: setattr(o.zoro_description, "idx_ubx_t", [0, 0]), ZoroDescriptionError,
     "unique"),
    (lambda o: setattr(o.zoro_description, "idx_uh_t", [0]), ZoroDescriptionError,
     "no uh constraints"),
    (lambda o: setattr(o.zoro_description, "W_mat", np.diag([1.0, -1.0])),
     ZoroDescriptionError, "positive semi-definite"),
    (lambda o: setattr(o.zoro_description, "W_mat", np.eye(3)), ShapeError,
     r"expected shape \(2, 2\)"),
    (lambda o: setattr(o.zoro_description, "W_mat", None), ZoroDescriptionError, "W_mat"),
    (lambda o: setattr(o.zoro_description, "P0_mat", np.array([[1.0, 2.0], [0.0, 1.0]])),
     ZoroDescriptionError, "symmetric"),
    (lambda o: setattr(o.zoro_description, "fdbk_K_mat", np.zeros((2, 2))), ShapeError,
     r"fdbk_K_mat: expected shape \(1, 2\)"),
    (lambda o: setattr(o.zoro_description, "unc_jac_G_mat", np.zeros((2, 3))), ShapeError,
     "unc_jac_G_mat"),
])
def test_description_validation(mutate, error, match):
    ocp = linear_ocp()
    mutate(ocp)
    with pytest.raises(error, match=match):
        ZeroOrderGPMPC(ocp, B_D, ConstantCovariance().model)


@pytest.mark.parametrize("kwargs, error, match", [
    ({"probability": 1.2}, ValueError, r"in \(0, 1\)"),
    ({"probability": {"ubz": 0.9}}, ZoroDescriptionError, "expected keys"),
    ({"probability": {"lbx": 0.9}}, ZoroDescriptionError, "idx_lbx_t of the ZoroDescription"),
    ({"probability": {"ubx": [0.9, 0.8]}}, ShapeError, "one per entry"),
    ({"probability": 0.9, "backoff_scaling_gamma": 2.0}, ZoroDescriptionError, "not both"),
    ({"backoff_scaling_gamma": float("nan")}, ZoroDescriptionError, "finite"),
    ({"covariance_update": "first-order"}, ValueError, "zero-order"),
    ({"backend": "cuda"}, ValueError, "'c' or 'numpy'"),
])
def test_option_validation(kwargs, error, match):
    with pytest.raises(error, match=match):
        ZeroOrderGPMPC(linear_ocp(), B_D, ConstantCovariance().model, **kwargs)


def test_argument_validation():
    with pytest.raises(ShapeError, match=r"B: expected shape \(2, nd\)"):
        ZeroOrderGPMPC(linear_ocp(), np.ones((3, 1)), ConstantCovariance().model)
    with pytest.raises(TypeError, match="AcadosOcp"):
        ZeroOrderGPMPC("ocp", B_D, ConstantCovariance().model)
    with pytest.raises(ValueError, match="B given without"):
        ZeroOrderGPMPC(linear_ocp(), B_D, None)
    mean_only = CallableResidualModel(lambda z: np.zeros((z.shape[0], 1)), input_dim=3,
                                      output_dim=1)
    with pytest.raises(PropagationError, match="gives no predictive covariance.*"
                                               "use_residual_covariance=False"):
        ZeroOrderGPMPC(linear_ocp(), B_D, mean_only)  # (before: at the first solve)
    with pytest.raises(TypeError, match="use_residual_covariance: expected a bool, got 'no'"):
        ZeroOrderGPMPC(linear_ocp(), B_D, ConstantCovariance().model,
                       use_residual_covariance="no")
    with pytest.raises(ZoroDescriptionError, match="backoff_scaling_gamma: expected a number"):
        ZeroOrderGPMPC(linear_ocp(), B_D, ConstantCovariance().model,
                       backoff_scaling_gamma=True)


def test_bool_gamma_is_refused(zo):
    """γ = True is not 1."""
    with pytest.raises(ZoroDescriptionError, match="backoff_scaling_gamma: expected a finite"):
        zo.set_backoff_scaling(True)
