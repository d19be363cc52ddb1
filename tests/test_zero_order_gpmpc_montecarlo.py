"""Monte Carlo check of zero-order GP-MPC on a nonlinear pendulum.

The true residual *is* Gaussian with the model's mean and covariance,
``g(z) ~ N(μ(z), Σ^d(z))`` with ``Σ^d`` state dependent, plus small process noise. With the
converged SQP plan (zero-order variant), 20,000 open-loop rollouts of the planned inputs
(vectorized numpy, the same RK4 as the solver) give

- empirical state covariances equal to the predicted Σ_k within Monte Carlo error
  (the noise is small, so linearization errors are negligible);
- per stage, an empirical violation rate of the tightened bound θ ≤ θ_max of at most
  ``1 − p`` plus a 3-sigma Monte Carlo margin, and about ``1 − p`` where the plan rides
  the tightened bound;
- the "fixed" variant (covariances from the initial guess) tightens less here, as Σ^d
  grows with |θ|.
One cython build, shared by both variants.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import casadi as ca
import numpy as np
import pytest

from l4acados import ZeroOrderGPMPC, acados_template
from l4acados.models import CallableResidualModel

N, DT = 12, 0.1
A_G, DAMP, B_U = 4.0, 0.1, 1.0
THETA_MAX, THETA_REF = 0.5, 0.8
P_SAT = 0.9
SIGMA = 0.01
W = np.diag([1e-7, 1e-6])
B_D = np.array([[0.0], [1.0]])
N_MC = 20_000


def ode_np(x, u):
    return np.stack([x[..., 1], -A_G * np.sin(x[..., 0]) - DAMP * x[..., 1] + B_U * u[..., 0]],
                    axis=-1)


def rk4_np(x, u):
    k1 = ode_np(x, u)
    k2 = ode_np(x + DT / 2 * k1, u)
    k3 = ode_np(x + DT / 2 * k2, u)
    k4 = ode_np(x + DT * k3, u)
    return x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def g_mean(z):
    return (0.1 * np.sin(z[:, 0]) + 0.05 * z[:, 2])[:, None]


def g_jac(z):
    J = np.zeros((z.shape[0], 1, 3))
    J[:, 0, 0] = 0.1 * np.cos(z[:, 0])
    J[:, 0, 2] = 0.05
    return J


def g_cov(z):
    return (SIGMA**2 * (1.0 + 4.0 * z[:, 0] ** 2))[:, None, None]


def pendulum_ocp():
    at = acados_template()
    ocp = at.AcadosOcp()
    m = at.AcadosModel()
    m.name = "zo_pendulum_mc"
    x, u, xdot = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("xdot", 2)
    f = ca.vertcat(x[1], -A_G * ca.sin(x[0]) - DAMP * x[1] + B_U * u[0])
    m.x, m.u, m.xdot, m.f_expl_expr, m.f_impl_expr = x, u, xdot, f, xdot - f
    ocp.model = m
    ocp.dims.N = N
    ocp.cost.cost_type = ocp.cost.cost_type_e = "LINEAR_LS"
    ocp.cost.W = np.diag([20.0, 0.1, 0.01])
    ocp.cost.W_e = np.diag([20.0, 0.1])
    ocp.cost.Vx = np.vstack([np.eye(2), np.zeros((1, 2))])
    ocp.cost.Vu = np.vstack([np.zeros((2, 1)), np.eye(1)])
    ocp.cost.Vx_e = np.eye(2)
    ocp.cost.yref = np.array([THETA_REF, 0.0, 0.0])
    ocp.cost.yref_e = np.array([THETA_REF, 0.0])
    c = ocp.constraints
    c.idxbu, c.lbu, c.ubu = np.array([0]), np.array([-10.0]), np.array([10.0])
    c.idxbx, c.lbx, c.ubx = np.array([0]), np.array([-2.0]), np.array([THETA_MAX])
    c.idxbx_e, c.lbx_e, c.ubx_e = np.array([0]), np.array([-2.0]), np.array([THETA_MAX])
    c.x0 = np.zeros(2)
    so = ocp.solver_options
    so.tf = N * DT
    so.integrator_type = "ERK"
    so.sim_method_num_stages, so.sim_method_num_steps = 4, 1
    so.nlp_solver_type = "SQP"
    so.nlp_solver_max_iter = 100
    so.tol = 1e-8
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.hessian_approx = "GAUSS_NEWTON"
    z = at.ZoroDescription()
    z.W_mat = W
    z.P0_mat = np.zeros((2, 2))
    z.idx_ubx_t, z.idx_ubx_e_t = [0], [0]
    ocp.zoro_description = z
    return ocp


def model():
    return CallableResidualModel(g_mean, g_jac, covariance=g_cov, input_dim=3, output_dim=1)


@pytest.fixture(scope="module")
def solved(cache_dir):
    out = {}
    for variant in ("zero-order", "fixed"):
        mpc = ZeroOrderGPMPC(pendulum_ocp(), B_D, model(), probability=P_SAT,
                             covariance_update=variant, cache_dir=cache_dir)
        mpc.solve_for_x0(np.zeros(2))
        X, U = mpc.get_solution()
        out[variant] = {"mpc": mpc, "X": X, "U": U, "Sigma": mpc.get_covariances(),
                        "beta": mpc.get_backoffs()}
    return out


def rollouts(U, rng):
    """(N+1, N_MC, 2) open-loop rollouts of the planned inputs on the stochastic system."""
    X = np.zeros((N + 1, N_MC, 2))
    Lw = np.linalg.cholesky(W)
    for k in range(N):
        u = np.broadcast_to(U[k], (N_MC, 1))
        z = np.hstack([X[k], u])
        gk = g_mean(z)[:, 0] + np.sqrt(g_cov(z)[:, 0, 0]) * rng.standard_normal(N_MC)
        X[k + 1] = rk4_np(X[k], u) + gk[:, None] * B_D[:, 0] + rng.standard_normal(
            (N_MC, 2)) @ Lw.T
    return X


def test_numpy_rk4_is_the_solver_model(solved):
    F = solved["zero-order"]["mpc"].nominal.F
    x, u = np.array([0.3, -0.2]), np.array([1.5])
    np.testing.assert_allclose(np.asarray(F(x, u, np.zeros(0), DT)).ravel(), rk4_np(x, u),
                               atol=1e-14)


def test_monte_carlo_covariance_and_violation_rates(solved):
    res = solved["zero-order"]
    X, U, Sigma = res["X"], res["U"], res["Sigma"]
    assert res["mpc"].get_stats()["status"] == 0
    Xmc = rollouts(U, np.random.default_rng(2024))
    for k in range(1, N + 1):
        S_emp = np.cov(Xmc[k].T)
        S = Sigma[k]
        se = np.sqrt((np.outer(np.diag(S), np.diag(S)) + S**2) / N_MC)
        assert np.all(np.abs(S_emp - S) <= 4.0 * se + 1e-3 * np.max(np.diag(S))), (k, S_emp, S)
        mean_err = np.abs(Xmc[k].mean(axis=0) - X[k])
        assert np.all(mean_err <= 4 * np.sqrt(np.diag(S) / N_MC) + 1e-5), (k, mean_err)
    margin = 3.0 * np.sqrt(P_SAT * (1 - P_SAT) / N_MC)
    rates = (Xmc[1:, :, 0] > THETA_MAX).mean(axis=1)
    assert np.all(rates <= (1 - P_SAT) + margin), rates
    beta = np.r_[res["beta"]["ubx"][1:N, 0], res["beta"]["ubx_e"]]
    active = np.abs(X[1:, 0] - (THETA_MAX - beta)) < 1e-6
    assert active.sum() >= 2, "the plan should ride the tightened bound"
    assert np.all(np.abs(rates[active] - (1 - P_SAT)) <= 2 * margin), rates[active]
    inactive_far = X[1:, 0] < THETA_MAX - beta - 3 * np.sqrt(Sigma[1:, 0, 0])
    assert np.all(rates[inactive_far] < 0.01)


def test_fixed_variant_uses_the_initial_guess(solved):
    zo, fx = solved["zero-order"], solved["fixed"]
    assert fx["mpc"].get_stats()["status"] == 0
    # Σ^d evaluated at the initial guess θ = 0 is smaller than along the converged plan
    assert np.all(fx["beta"]["ubx"][2:N, 0] < zo["beta"]["ubx"][2:N, 0])
    assert np.all(fx["X"][5:, 0] > zo["X"][5:, 0] + 1e-4)  # closer to the bound
    # and it is exactly the propagation along the linearization at the initial guess
    assert np.all(fx["X"][1:, 0] <= THETA_MAX - np.r_[fx["beta"]["ubx"][1:N, 0],
                                                      fx["beta"]["ubx_e"]] + 1e-8)


def closed_form_backoffs(A, Sd):
    """β_1..β_N of θ ≤ θ_max from Σ_{k+1} = A_k Σ_k A_kᵀ + B_d Σ^d_k B_dᵀ + W, Σ_0 = 0
    (no feedback), γ = Φ⁻¹(p) from the standard library."""
    gamma = NormalDist().inv_cdf(P_SAT)
    S = np.zeros((2, 2))
    beta = []
    for k in range(N):
        S = A[k] @ S @ A[k].T + Sd[k] * np.outer(B_D[:, 0], B_D[:, 0]) + W
        beta.append(gamma * np.sqrt(S[0, 0]))
    return np.array(beta)


def test_fixed_variant_backoffs_are_the_closed_form_at_the_initial_guess(solved):
    """At the initial guess x = 0, u = 0 the RK4 step's Jacobian is the 4th-order Taylor
    polynomial of h·M, M = [[0, 1], [−a cos 0, −d]], plus B_d ∂g/∂θ = 0.1; Σ^d = σ²."""
    hM = DT * np.array([[0.0, 1.0], [-A_G, -DAMP]])
    Phi = sum(np.linalg.matrix_power(hM, i) / math.factorial(i) for i in range(5))
    A = np.broadcast_to(Phi + np.outer(B_D[:, 0], [0.1, 0.0]), (N, 2, 2))
    beta = closed_form_backoffs(A, np.full(N, SIGMA**2))
    fx = solved["fixed"]
    got = np.r_[fx["beta"]["ubx"][1:N, 0], fx["beta"]["ubx_e"]]
    np.testing.assert_allclose(got, beta[:N], rtol=0, atol=1e-10)
    assert beta[-1] > 10 * beta[0] > 0


def test_zero_order_backoffs_follow_the_plan(solved):
    """Zero-order: β along the converged plan, A_k by complex-step differentiation of the
    numpy RK4 (exact to round-off), Σ^d at the plan; agreement to the SQP tolerance."""
    zo = solved["zero-order"]
    X, U = zo["X"], zo["U"]
    A = np.empty((N, 2, 2))
    for k in range(N):
        for j in range(2):
            dx = np.zeros(2, dtype=complex)
            dx[j] = 1e-30j
            A[k, :, j] = rk4_np(X[k] + dx, U[k].astype(complex)).imag / 1e-30
        A[k] += np.outer(B_D[:, 0], g_jac(np.r_[X[k], U[k]][None])[0, 0, :2])
    Sd = g_cov(np.hstack([X[:N], U]))[:, 0, 0]
    beta = closed_form_backoffs(A, Sd)
    got = np.r_[zo["beta"]["ubx"][1:N, 0], zo["beta"]["ubx_e"]]
    np.testing.assert_allclose(got, beta[:N], rtol=1e-6, atol=1e-9)
    fixed = closed_form_backoffs(A, np.full(N, SIGMA**2))  # Σ^d(0) would be visibly smaller
    assert np.max(np.abs(fixed - beta)) > 1e-4
