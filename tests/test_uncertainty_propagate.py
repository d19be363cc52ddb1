"""The numpy reference of the covariance recursion and the back-offs (no acados build)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from l4acados import acados_template
from l4acados.errors import ShapeError
from l4acados.uncertainty import (
    ZoroDescriptionError,
    constraint_backoffs,
    gamma_from_probability,
    process_noise_covariance,
    propagate_covariances,
    tightening_layout,
)
from l4acados.uncertainty.propagate import update_numpy
from l4acados.uncertainty.tightening import CMD_UPDATE, zoro_tightening


def random_problem(rng, N=7, nx=4, nu=2, nd=3, nw=2):
    L = rng.standard_normal((N, nd, nd))
    Lw = rng.standard_normal((nw, nw))
    Lp = rng.standard_normal((nx, nx))
    return dict(A=rng.standard_normal((N, nx, nx)) / 2, B=rng.standard_normal((N, nx, nu)),
                K=rng.standard_normal((nu, nx)) / 3, Sigma_d=L @ L.transpose(0, 2, 1),
                B_d=rng.standard_normal((nx, nd)), W=Lw @ Lw.T, G=rng.standard_normal((nx, nw)),
                P0=Lp @ Lp.T)


def test_propagation_matches_the_transition_matrix_sum():
    """Σ_k = Φ(k,0) P0 Φ(k,0)ᵀ + Σ_i Φ(k,i+1) Q_i Φ(k,i+1)ᵀ, Φ(k,j) = AK_{k-1}···AK_j."""
    rng = np.random.default_rng(3)
    p = random_problem(rng)
    S = propagate_covariances(**p)
    N, nx = p["A"].shape[:2]
    AK = p["A"] + p["B"] @ p["K"]
    Q = p["B_d"] @ p["Sigma_d"] @ p["B_d"].T + p["G"] @ p["W"] @ p["G"].T
    for k in range(N + 1):
        def phi(j, k=k):
            M = np.eye(nx)
            for i in range(j, k):
                M = AK[i] @ M
            return M
        ref = phi(0) @ p["P0"] @ phi(0).T
        for i in range(k):
            ref = ref + phi(i + 1) @ Q[i] @ phi(i + 1).T
        np.testing.assert_allclose(S[k], ref, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(S[k], S[k].T, atol=1e-10)
        assert np.min(np.linalg.eigvalsh(S[k])) > -1e-10


def test_optional_terms():
    rng = np.random.default_rng(4)
    p = random_problem(rng)
    S_noK = propagate_covariances(p["A"], p["B"], None, p["Sigma_d"], p["B_d"], p["W"],
                                  p["G"], p["P0"])
    S_zeroK = propagate_covariances(p["A"], p["B"], np.zeros_like(p["K"]), p["Sigma_d"],
                                    p["B_d"], p["W"], p["G"], p["P0"])
    np.testing.assert_allclose(S_noK, S_zeroK)
    nx = p["A"].shape[1]
    S = propagate_covariances(p["A"], p["B"], None, None, None, None, None, np.zeros((nx, nx)))
    assert np.all(S == 0.0)
    np.testing.assert_allclose(process_noise_covariance(p["W"][:1, :1] * 0 + 2.0), [[2.0]])


def test_backoffs():
    rng = np.random.default_rng(5)
    p = random_problem(rng)
    S = propagate_covariances(**p)
    nx, nu = p["B"].shape[1:]
    # state bounds: unit rows
    E = np.eye(nx)[[0, 2]]
    beta = constraint_backoffs(S, np.broadcast_to(E, (S.shape[0], 2, nx)), gamma=1.5)
    np.testing.assert_allclose(beta, 1.5 * np.sqrt(S[:, [0, 2], [0, 2]]))
    # input bounds: C = 0, D = unit rows -> sqrt((K S Kᵀ)_ii)
    D = np.eye(nu)[None]
    beta_u = constraint_backoffs(S, np.zeros((1, nu, nx)), D, p["K"], gamma=np.array([1.0, 2.0]))
    KSK = p["K"][None] @ S @ p["K"].T[None]
    np.testing.assert_allclose(beta_u, np.sqrt(np.diagonal(KSK, axis1=1, axis2=2)) * [1.0, 2.0])
    # a general row equals the explicit formula
    C, Dg = rng.standard_normal((3, nx)), rng.standard_normal((3, nu))
    CK = C + Dg @ p["K"]
    ref = np.sqrt(np.einsum("ij,jk,ik->i", CK, S[4], CK))
    np.testing.assert_allclose(constraint_backoffs(S[4], C, Dg, p["K"]), ref)
    # round-off below zero gives zero, not NaN
    assert constraint_backoffs(-1e-18 * np.eye(2), np.eye(2))[0] == 0.0


def test_gamma_from_probability():
    assert gamma_from_probability(0.5) == 0.0
    np.testing.assert_allclose(gamma_from_probability(0.975), 1.959963984540054)
    np.testing.assert_allclose(gamma_from_probability([0.8413447460685429, 0.5]), [1.0, 0.0])
    for bad in (0.0, 1.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"in \(0, 1\)"):
            gamma_from_probability(bad)


def test_shape_errors():
    rng = np.random.default_rng(6)
    p = random_problem(rng)
    with pytest.raises(ShapeError, match="A: expected shape"):
        propagate_covariances(**{**p, "A": p["A"][:, :, :2]})
    with pytest.raises(ShapeError, match="B: expected shape"):
        propagate_covariances(**{**p, "B": p["B"][:2]})
    with pytest.raises(ShapeError, match="P0: expected shape"):
        propagate_covariances(**{**p, "P0": np.eye(2)})
    with pytest.raises(ShapeError, match="K: expected shape"):
        propagate_covariances(**{**p, "K": p["K"].T})
    with pytest.raises(ShapeError, match="Sigma_d: expected shape"):
        propagate_covariances(**{**p, "Sigma_d": p["Sigma_d"][:, :2, :2]})
    with pytest.raises(ShapeError, match="G: expected shape"):
        process_noise_covariance(np.eye(2), np.eye(3))


def ocp_with_bounds():
    at = acados_template()
    ocp = at.AcadosOcp()
    ocp.model.name = "layout_only"
    ocp.model.x, ocp.model.u = ca.SX.sym("x", 3), ca.SX.sym("u", 1)
    ocp.dims.N = 5
    c = ocp.constraints
    c.idxbx, c.lbx, c.ubx = np.array([2, 0]), -np.ones(2), np.ones(2)
    c.idxbu, c.lbu, c.ubu = np.array([0]), -np.ones(1), np.ones(1)
    c.idxbx_e, c.lbx_e, c.ubx_e = np.array([1]), -np.ones(1), np.ones(1)
    return ocp


def test_layout_maps_indices_to_rows_and_stages():
    desc = {"idx_ubx_t": [1], "idx_lbx_t": [0, 1], "idx_lbu_t": [0], "idx_ubx_e_t": [0],
            "W_mat": np.eye(3)}
    lay = tightening_layout(ocp_with_bounds(), desc, nd=2)
    assert [f.key for f in lay.fields] == ["lbu", "lbx", "ubx", "ubx_e"]
    ubx, lbx, lbu, ubx_e = (lay.field(k) for k in ("ubx", "lbx", "lbu", "ubx_e"))
    assert ubx.rows == (0,) and lbx.rows == (2, 0) and ubx_e.rows == (1,)
    assert ubx.stages == (1, 2, 3, 4) and lbu.stages == (0, 1, 2, 3, 4) and ubx_e.stages == (5,)
    assert not ubx.lower and lbx.lower
    assert lay.n_gamma == 1 + 2 + 1 + 1
    assert lay.n_beta == 5 * 1 + 4 * 2 + 4 * 1 + 1
    assert lay.n_nominal == 5 * 1 + 4 * 2 + 4 * 2 + 1
    assert lay.key_at(5, "ubx") == "ubx_e" and lay.key_at(0, "lbx") is None
    assert lay.key_at(0, "lbu") == "lbu" and lay.key_at(3, "ubu") is None
    assert lay.update_len == 2 + 9 + 5 * 4 + lay.n_beta
    assert lay.tag() == tightening_layout(ocp_with_bounds(), desc, nd=2).tag()
    assert lay.tag() != tightening_layout(ocp_with_bounds(), {**desc, "idx_ubx_t": [0]},
                                          nd=2).tag()


def test_layout_validation():
    with pytest.raises(ZoroDescriptionError, match="list of integers"):
        tightening_layout(ocp_with_bounds(), {"idx_ubx_t": [0.5]}, nd=0)
    with pytest.raises(ZoroDescriptionError, match=r"\[0, 1\)"):
        tightening_layout(ocp_with_bounds(), {"idx_ubx_e_t": [1]}, nd=0)


class _FakeQP:
    """A solver seen by ``update_numpy``: ``get_from_qp_in`` from given per-stage matrices,
    ``constraints_set`` recorded."""

    def __init__(self, mats):
        self.mats, self.written = mats, {}

    def get_from_qp_in(self, k, name):
        return self.mats[name][k]

    def constraints_set(self, k, field_, value):
        self.written[(k, field_)] = np.array(value)


def test_update_numpy_runs_the_update_command_on_its_array():
    """The numpy twin of the compiled update: Σ as propagate_covariances, every β as
    constraint_backoffs of its row (state, input, linear constraint, terminal) written into
    the update array, the moved bounds into the solver, the status cleared."""
    rng = np.random.default_rng(11)
    ocp = ocp_with_bounds()
    c = ocp.constraints
    c.C, c.D = rng.standard_normal((1, 3)), rng.standard_normal((1, 1))
    c.lg, c.ug = -np.ones(1), np.ones(1)
    K = rng.standard_normal((1, 3)) / 3
    desc = {"idx_ubx_t": [1], "idx_lbu_t": [0], "idx_ug_t": [0], "idx_ubx_e_t": [0],
            "W_mat": 0.1 * np.eye(3), "P0_mat": 0.01 * np.eye(3), "fdbk_K_mat": K}
    B_d = rng.standard_normal((3, 2))
    lay, st = zoro_tightening(ocp, desc, B_d, probability=0.9)
    N = lay.N
    L = rng.standard_normal((N, 2, 2))
    Sd = L @ L.transpose(0, 2, 1)
    mats = {"A": rng.standard_normal((N, 3, 3)) / 2, "B": rng.standard_normal((N, 3, 1)),
            "C": rng.standard_normal((N + 1, 1, 3)), "D": rng.standard_normal((N, 1, 1))}
    data = np.zeros(lay.update_len)
    data[0], data[1] = CMD_UPDATE, 1.0
    data[lay.upd_P0:lay.upd_Sd] = st.P0.ravel()
    data[lay.upd_Sd:lay.upd_var] = Sd.ravel()
    qp = _FakeQP(mats)
    Sigma = update_numpy(lay, st, qp, data)
    ref = propagate_covariances(mats["A"], mats["B"], K, Sd, B_d, st.W, None, st.P0)
    np.testing.assert_array_equal(Sigma, ref)
    gamma = gamma_from_probability(0.9)
    CK = mats["C"][:N] + mats["D"] @ K
    rows = {"ubx": (range(1, N), lambda k: Sigma[k, 0, 0]),  # idxbx[1] = 0
            "lbu": (range(N), lambda k: (K @ Sigma[k] @ K.T)[0, 0]),
            "ug": (range(1, N), lambda k: (CK[k] @ Sigma[k] @ CK[k].T)[0, 0]),
            "ubx_e": (range(N, N + 1), lambda k: Sigma[k, 1, 1])}  # idxbx_e[0] = 1
    for key, (stages, var) in rows.items():
        f = lay.field(key)
        beta = gamma * np.sqrt([var(k) for k in stages])
        np.testing.assert_allclose(lay.beta(data, f)[:, 0], beta, rtol=1e-12, atol=0)
        nominal = st.nominal[key][0]
        for s, k in enumerate(stages):
            moved = nominal.copy()
            moved[list(f.idx)] += (1.0 if f.lower else -1.0) * beta[s]
            np.testing.assert_allclose(qp.written[(k, f.field)], moved, rtol=1e-15, atol=1e-15)
    # ubx and ug at 1..N-1, lbu at 0..N-1, ubx (as ubx_e) at N
    assert len(qp.written) == 3 * N - 1 and data[1] == 0.0
