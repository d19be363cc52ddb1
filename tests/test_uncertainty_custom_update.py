"""The compiled (BLASFEO) propagation and tightening agree with the numpy reference.

A random nonlinear problem (nx = 3, nu = 2, N = 6) with every kind of tightened
constraint: state and input bounds, linear constraints ``C x + D u``, nonlinear
input-dependent ``h(x, u)`` and the terminal versions; a residual with a state-dependent
covariance. At random iterates and random settings (``P0``, ``Σ_w``, ``G``, ``K`` or no
``K``, per-constraint probabilities; all changeable without rebuilding) the C backend, the
numpy backend and an independent numpy computation from CasADi Jacobians agree to 1e-10.
One cython build.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from l4acados import ZeroOrderGPMPC, acados_template
from l4acados.models import CallableResidualModel
from l4acados.uncertainty import (
    constraint_backoffs,
    gamma_from_probability,
    process_noise_covariance,
    propagate_covariances,
)
from l4acados.uncertainty.custom_update import render_custom_update

NX, NU, ND, N, DT = 3, 2, 2, 6, 0.1
RNG = np.random.default_rng(12)
B_D = RNG.standard_normal((NX, ND))
C_LIN = RNG.standard_normal((2, NX))
D_LIN = RNG.standard_normal((2, NU))
C_LIN_E = RNG.standard_normal((1, NX))
M0 = 0.05 * RNG.standard_normal((ND, ND))

TIGHTENED = {"lbx": [0, 2], "ubx": [1], "lbu": [1], "ubu": [0, 1], "lg": [0], "ug": [0, 1],
             "lh": [1], "uh": [0, 1], "lbx_e": [0], "ubx_e": [0, 1], "lg_e": [0],
             "ug_e": [0], "lh_e": [0], "uh_e": [0]}


def dynamics(x, u):
    return ca.vertcat(x[0] + DT * x[1],
                      x[1] + DT * (-ca.sin(x[0]) + u[0] + 0.1 * x[2]),
                      x[2] + DT * (-0.5 * x[2] + u[1] + 0.2 * x[0] * x[1]))


def h_path(x, u):
    return ca.vertcat(x[0] ** 2 + 0.5 * u[0] ** 2, ca.sin(x[1]) + x[2] * u[1])


def h_terminal(x):
    return x[0] * x[2] + x[1] ** 2


def g(z):
    return np.stack([0.1 * np.sin(z[:, 0] + z[:, 4]), 0.05 * z[:, 1] * z[:, 2]], axis=1)


def g_jac(z):
    J = np.zeros((z.shape[0], ND, NX + NU))
    c = 0.1 * np.cos(z[:, 0] + z[:, 4])
    J[:, 0, 0], J[:, 0, 4] = c, c
    J[:, 1, 1], J[:, 1, 2] = 0.05 * z[:, 2], 0.05 * z[:, 1]
    return J


def g_cov(z):
    L = M0[None] + 0.02 * np.einsum("ni,jk->njk", np.tanh(z[:, :2]), np.ones((ND, ND)))
    L[:, 1, 0] += 0.03 * z[:, 3]
    return L @ L.transpose(0, 2, 1) + 1e-3 * np.eye(ND)[None]


def random_ocp():
    at = acados_template()
    ocp = at.AcadosOcp()
    m = at.AcadosModel()
    m.name = "zo_random"
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    m.x, m.u = x, u
    m.disc_dyn_expr = dynamics(x, u)
    m.con_h_expr = h_path(x, u)
    m.con_h_expr_e = h_terminal(x)
    ocp.model = m
    ocp.dims.N = N
    ocp.cost.cost_type = ocp.cost.cost_type_e = "LINEAR_LS"
    ocp.cost.W = 0.1 * np.eye(NX + NU)
    ocp.cost.W_e = 0.1 * np.eye(NX)
    ocp.cost.Vx = np.vstack([np.eye(NX), np.zeros((NU, NX))])
    ocp.cost.Vu = np.vstack([np.zeros((NX, NU)), np.eye(NU)])
    ocp.cost.Vx_e = np.eye(NX)
    ocp.cost.yref = np.zeros(NX + NU)
    ocp.cost.yref_e = np.zeros(NX)
    c = ocp.constraints
    c.idxbx, c.lbx, c.ubx = np.arange(3), -5.0 * np.ones(3), 5.0 * np.ones(3)
    c.idxbu, c.lbu, c.ubu = np.arange(2), -4.0 * np.ones(2), 4.0 * np.ones(2)
    c.C, c.D, c.lg, c.ug = C_LIN, D_LIN, -10.0 * np.ones(2), 10.0 * np.ones(2)
    c.lh, c.uh = -10.0 * np.ones(2), 10.0 * np.ones(2)
    c.idxbx_e, c.lbx_e, c.ubx_e = np.array([0, 2]), -5.0 * np.ones(2), 5.0 * np.ones(2)
    c.C_e, c.lg_e, c.ug_e = C_LIN_E, -10.0 * np.ones(1), 10.0 * np.ones(1)
    c.lh_e, c.uh_e = -10.0 * np.ones(1), 10.0 * np.ones(1)
    c.x0 = np.zeros(NX)
    so = ocp.solver_options
    so.tf = N * DT
    so.integrator_type = "DISCRETE"
    so.nlp_solver_type = "SQP_RTI"
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.hessian_approx = "GAUSS_NEWTON"
    z = at.ZoroDescription()
    z.W_mat = 1e-3 * np.eye(NX)
    for key, idx in TIGHTENED.items():
        setattr(z, f"idx_{key}_t", idx)
    ocp.zoro_description = z
    return ocp


@pytest.fixture(scope="module")
def mpc(cache_dir):
    model = CallableResidualModel(g, g_jac, covariance=g_cov, input_dim=NX + NU,
                                  output_dim=ND)
    return ZeroOrderGPMPC(random_ocp(), B_D, model, cache_dir=cache_dir)


def independent_reference(mpc, settings):
    """Σ_k and β_j from CasADi Jacobians at the iterate (not from acados' QP)."""
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    jac_f = ca.Function("jf", [x, u], [ca.jacobian(dynamics(x, u), x),
                                       ca.jacobian(dynamics(x, u), u)])
    jac_h = ca.Function("jh", [x, u], [ca.jacobian(h_path(x, u), x),
                                       ca.jacobian(h_path(x, u), u)])
    jac_he = ca.Function("jhe", [x], [ca.jacobian(h_terminal(x), x)])
    X, U = mpc.get_solution()
    Z = np.hstack([X[:N], U])
    J = g_jac(Z)
    A = np.empty((N, NX, NX))
    B = np.empty((N, NX, NU))
    for k in range(N):
        fx, fu = jac_f(X[k], U[k])
        A[k] = np.asarray(fx) + B_D @ J[k, :, :NX]
        B[k] = np.asarray(fu) + B_D @ J[k, :, NX:]
    W = process_noise_covariance(settings["W"], settings["G"])
    K = settings["K"]
    Sigma = propagate_covariances(A, B, K, g_cov(Z), B_D, W, None, settings["P0"])
    beta = {}
    Kz = np.zeros((NU, NX)) if K is None else K
    for key, idx in TIGHTENED.items():
        gam = gamma_from_probability(settings["p"][key])
        if key.endswith("_e"):
            if key in ("lbx_e", "ubx_e"):
                C = np.eye(NX)[[0, 2]][idx]
            elif key in ("lg_e", "ug_e"):
                C = C_LIN_E[idx]
            else:
                C = np.asarray(jac_he(X[N])).reshape(1, NX)[idx]
            beta[key] = constraint_backoffs(Sigma[N], C, None, None, gam)
            continue
        stages = range(N) if key in ("lbu", "ubu") else range(1, N)
        rows = []
        for k in stages:
            if key in ("lbu", "ubu"):
                C, D = np.zeros((len(idx), NX)), np.eye(NU)[idx]
            elif key in ("lbx", "ubx"):
                C, D = np.eye(NX)[idx], np.zeros((len(idx), NU))
            elif key in ("lg", "ug"):
                C, D = C_LIN[idx], D_LIN[idx]
            else:
                hx, hu = jac_h(X[k], U[k])
                C, D = np.asarray(hx)[idx], np.asarray(hu)[idx]
            rows.append(constraint_backoffs(Sigma[k], C, D, Kz, gam))
        full = np.full((N + 1, len(idx)), np.nan)
        full[list(stages)] = rows
        beta[key] = full
    return Sigma, beta


def random_settings(rng, with_K):
    L = rng.standard_normal((NX, NX))
    Gm = rng.standard_normal((NX, 2))
    Lw = rng.standard_normal((2, 2))
    return {"P0": 1e-3 * L @ L.T, "W": 1e-3 * Lw @ Lw.T, "G": Gm,
            "K": 0.3 * rng.standard_normal((NU, NX)) if with_K else None,
            "p": {key: rng.uniform(0.6, 0.99, size=len(idx)) for key, idx in TIGHTENED.items()}}


@pytest.mark.parametrize("with_K", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_c_numpy_and_independent_reference_agree(mpc, seed, with_K):
    rng = np.random.default_rng(100 * seed + with_K)
    st = random_settings(rng, with_K)
    mpc.set_initial_covariance(st["P0"])
    mpc.set_process_noise(st["W"], st["G"])
    mpc.set_feedback_gain(st["K"])
    mpc.set_backoff_scaling(probability=st["p"])
    for k in range(N + 1):
        mpc.set(k, "x", 0.5 * rng.standard_normal(NX))
    for k in range(N):
        mpc.set(k, "u", 0.5 * rng.standard_normal(NU))

    results = {}
    for backend in ("c", "numpy"):
        mpc.backend = backend
        mpc.preparation()  # the iterate is unchanged between the two: same QP matrices
        results[backend] = (mpc.get_covariances(), mpc.get_backoffs(),
                            mpc.get_tightened_bounds())
    mpc.backend = "c"
    Sigma_ref, beta_ref = independent_reference(mpc, st)

    S_c, b_c, t_c = results["c"]
    S_n, b_n, t_n = results["numpy"]
    assert S_c.shape == (N + 1, NX, NX)
    np.testing.assert_allclose(S_c, S_n, rtol=0, atol=1e-10)
    np.testing.assert_allclose(S_c, Sigma_ref, rtol=0, atol=1e-10)
    assert set(b_c) == set(TIGHTENED)
    for key in TIGHTENED:
        np.testing.assert_allclose(b_c[key], b_n[key], rtol=0, atol=1e-10, err_msg=key)
        np.testing.assert_allclose(b_c[key], beta_ref[key], rtol=0, atol=1e-10, err_msg=key)
        np.testing.assert_allclose(t_c[key], t_n[key], rtol=0, atol=1e-10, err_msg=key)
        assert np.all(np.nan_to_num(b_c[key]) >= 0.0)
    assert np.nanmin(b_c["uh"]) > 0.0  # input-dependent h: tightened even where K = 0
    if not with_K:
        assert np.all(np.nan_to_num(b_c["lbu"]) == 0.0)  # input bounds need K to move
    status = mpc.feedback(raise_on_failure=False)
    assert status == 0


def test_rendered_sources_do_not_depend_on_the_model_name():
    from l4acados.uncertainty.tightening import tightening_layout

    ocp = random_ocp()
    lay = tightening_layout(ocp, ocp.zoro_description, ND)
    a = render_custom_update(lay)
    ocp.model.name = "another_name"
    b = render_custom_update(tightening_layout(ocp, ocp.zoro_description, ND))
    assert a == b
    text = "".join(a.values())
    assert "zo_random" not in text and "{{" not in text and "{%" not in text
    assert f"l4a_zogpmpc_{lay.tag()}_update" in text
