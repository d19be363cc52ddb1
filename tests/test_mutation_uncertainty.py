"""Faults in the tightening that the other uncertainty tests let through (found by mutation).

- A learned model's predictive variance a little below zero (a GP's round-off) makes the
  total under the root negative where nothing else adds to it: both backends must clamp it
  to zero (``max(·, 0)``), the C update included, so that the back-off is zero and the two
  backends agree at 1e-10. A variance clearly below zero (a model's bug) is refused.
- A learned ``h`` row that ``idx_lh_t`` lists although its lower bound is infinite keeps
  its place and still gains the variance (module docstring of
  :mod:`l4acados.uncertainty.tightening`).
- ``P0``/``W`` with a small negative eigenvalue (not round-off) are refused.
- A nominal bound set at run time reaches the QP (C backend: the update is configured
  again); each output of a two-output learned row adds its own variance;
  ``set_backoff_scaling`` keeps the fields it does not name.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from l4acados import ZeroOrderGPMPC, acados_template
from l4acados.errors import PropagationError, ZoroDescriptionError
from l4acados.learned import LearnedConstraint
from l4acados.models import CallableResidualModel
from l4acados.uncertainty import gamma_from_probability, tightening_layout
from l4acados.uncertainty.tightening import LearnedRows, check_matrix, noise_matrix
from test_uncertainty_custom_update import (
    B_D,
    NU,
    NX,
    TIGHTENED,
    N,
    independent_reference,
    random_ocp,
    random_settings,
)
from test_zogpmpc_learned_constraint import (
    ND,
    NZ,
    PROB,
    dyn_model,
    ell_a,
    ell_a_jac,
    ell_b,
    ell_b_jac,
    g,
    g_jac,
    ocp_,
    set_iterate,
)
from test_zogpmpc_learned_constraint import terms as learned_terms
from test_zogpmpc_qp_bounds import build as build_random
from test_zogpmpc_qp_bounds import nominal_vectors, qp_bounds_in_nlp_terms

#: the learned variance of row 1 of h: round-off below zero, with nothing else in the total
NEG = -1e-12


def negative_var(z, neg=NEG):
    return np.full((z.shape[0], 1, 1), neg)


def _mpc_with_negative_variance(cache_dir, neg):
    ma = CallableResidualModel(ell_a, ell_a_jac, covariance=lambda z: negative_var(z, neg),
                               input_dim=NZ, output_dim=1)
    t = learned_terms()
    t[0] = LearnedConstraint(ma, rows=[1], tighten=True)
    no_cov = CallableResidualModel(g, g_jac, covariance=lambda z: np.zeros((z.shape[0], ND, ND)),
                                   input_dim=NZ, output_dim=ND)
    # the same OCP and layout as test_zogpmpc_learned_constraint: its solver, cached; Σ_k = 0
    # (P0 = W = 0, Σ^d = 0), so row 1's total is the learned variance alone
    mpc = ZeroOrderGPMPC(ocp_("zo_learned_con"), B_D, no_cov, terms=t, probability=PROB,
                         cache_dir=cache_dir)
    mpc.set_initial_covariance(np.zeros((NX, NX)))
    mpc.set_process_noise(np.zeros((NX, NX)))
    mpc.set_feedback_gain(0.2 * np.ones((NU, NX)))
    return mpc


def test_a_negative_total_variance_gives_a_zero_backoff_in_both_backends(cache_dir):
    mpc = _mpc_with_negative_variance(cache_dir, NEG)
    got = {}
    for backend in ("c", "numpy"):
        mpc.backend = backend
        set_iterate(mpc.set, np.random.default_rng(4))
        mpc.preparation()
        got[backend] = mpc.get_backoffs()
    mpc.backend = "c"
    lay = mpc.tightening
    for key in ("lh", "uh"):
        j = lay.field(key).idx.index(1)  # the column of h row 1
        for b in got.values():
            assert np.all(b[key][1:N, j] == 0.0), (key, b[key][1:N, j])
            assert np.all(np.isfinite(b[key][1:N]))
        # the other learned row (positive variance) is not zero
        j2 = lay.field(key).idx.index(2)
        assert np.all(got["c"][key][1:N, j2] > 0.0)
    for key in got["c"]:
        np.testing.assert_allclose(got["c"][key], got["numpy"][key], rtol=0, atol=1e-10,
                                   err_msg=key)


def test_a_clearly_negative_learned_variance_is_refused(cache_dir):
    mpc = _mpc_with_negative_variance(cache_dir, -5.0)
    for backend in ("c", "numpy"):
        mpc.backend = backend
        set_iterate(mpc.set, np.random.default_rng(4))
        with pytest.raises(PropagationError, match=r"the model's variance -5 < 0"):
            mpc.preparation()


def h_ocp():
    at = acados_template()
    ocp = at.AcadosOcp()
    ocp.model.name = "layout_learned"
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    ocp.model.x, ocp.model.u = x, u
    ocp.model.con_h_expr = ca.vertcat(x[0] * u, x[1])
    ocp.dims.N = 4
    c = ocp.constraints
    c.lh, c.uh = np.array([-1e10, -1.0]), np.array([1.0, 1e10])
    return ocp


def test_a_listed_learned_row_with_an_infinite_side_gains_the_variance():
    learned = [LearnedRows(terminal=False, rows=(0, 1), outputs=(1, 0), stages=(0, 1, 2, 3),
                           m=2)]
    lay = tightening_layout(h_ocp(), {"idx_lh_t": [0]}, nd=0, learned=learned)
    lh, uh = lay.field("lh"), lay.field("uh")
    # lh: row 0 listed (infinite side, kept, with its variance), row 1 finite: appended
    assert lh.idx == (0, 1) and lh.var_src == ((0, 1), (0, 0)) and lh.learned
    # uh: only row 0 has a finite upper bound; row 1 (infinite, not listed) stays out
    assert uh.idx == (0,) and uh.var_src == ((0, 1),)
    assert lay.n_var == 3 * (2 + 1)


@pytest.mark.parametrize("eig", [-1e-6, -1e-3])
def test_a_slightly_indefinite_covariance_is_refused(eig):
    M = np.diag([1.0, eig])
    with pytest.raises(ZoroDescriptionError, match="positive semi-definite"):
        check_matrix(M, (2, 2), "P0_mat", psd=True)
    with pytest.raises(ZoroDescriptionError, match="positive semi-definite"):
        noise_matrix(M, None, 2)


def test_round_off_below_zero_is_accepted():
    M = np.diag([1.0, -1e-13])
    np.testing.assert_array_equal(check_matrix(M, (2, 2), "P0_mat", psd=True), M)
    np.testing.assert_array_equal(noise_matrix(M, None, 2), M)



# ------------------------------------------------------------------ nominal bounds at run time
@pytest.fixture(scope="module")
def zo_random(cache_dir):
    return build_random(cache_dir)  # the solver of test_zogpmpc_qp_bounds, cached


def random_start(mpc, seed):
    """Random settings (applied) and a random iterate; returns the settings and
    ``step()``: that iterate set again, then a preparation."""
    rng = np.random.default_rng(seed)
    st = random_settings(rng, with_K=True)
    mpc.set_initial_covariance(st["P0"])
    mpc.set_process_noise(st["W"], st["G"])
    mpc.set_feedback_gain(st["K"])
    mpc.set_backoff_scaling(probability=st["p"])
    X0, U0 = 0.5 * rng.standard_normal((N + 1, NX)), 0.5 * rng.standard_normal((N, NU))

    def step():
        for k in range(N + 1):
            mpc.set(k, "x", X0[k])
        for k in range(N):
            mpc.set(k, "u", U0[k])
        mpc.preparation()

    return st, step


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_a_new_nominal_bound_reaches_the_qp(zo_random, backend):
    """``constraints_set`` of a tightened field after the update was configured (input
    bound at stage 2: that field starts at stage 0; terminal state bound): the QP holds
    the new nominal bound ∓ β, read back from acados' QP after the solve (the PyPI acados
    shows the QP's bound vectors of the step before between the two phases), and the new
    input bound, made active, holds in the QP's solution."""
    mpc = zo_random
    mpc.backend = backend
    st, step = random_start(mpc, 40 + (backend == "c"))
    nominal = nominal_vectors(random_ocp())
    step()  # configured (and tightened) with the OCP's nominal bounds
    mpc.feedback(raise_on_failure=False)
    new_ubu = np.array([-2.0, -2.5])  # active: the inputs of the iterate are ~N(0, 0.25)
    new_lbx_e = nominal["lbx_e"] + np.array([0.3, 0.6])
    mpc.constraints_set(2, "ubu", new_ubu)
    mpc.constraints_set(N, "lbx", new_lbx_e)
    try:
        step()
        X, U = mpc.get_solution()
        _, beta = independent_reference(mpc, st)
        mpc.feedback(raise_on_failure=False)
        got = qp_bounds_in_nlp_terms(mpc.solver, X, U)
        _, U_qp = mpc.get_solution()
    finally:
        mpc.constraints_set(2, "ubu", nominal["ubu"])
        mpc.constraints_set(N, "lbx", nominal["lbx_e"])
        mpc.backend = "c"
    want_ubu = np.tile(nominal["ubu"], (N, 1))
    want_ubu[2] = new_ubu
    want_ubu[:, TIGHTENED["ubu"]] -= np.array([beta["ubu"][k] for k in range(N)])
    np.testing.assert_allclose(got["ubu"], want_ubu, rtol=0, atol=1e-10)
    want_lbx_e = new_lbx_e.copy()
    want_lbx_e[TIGHTENED["lbx_e"]] += beta["lbx_e"]
    np.testing.assert_allclose(got["lbx_e"], want_lbx_e, rtol=0, atol=1e-10)
    np.testing.assert_allclose(U_qp[2], want_ubu[2], rtol=0, atol=1e-8)


# ------------------------------------------------------------------ a two-output learned row
PROB_TWO = {k: PROB[k] for k in ("lh", "uh", "lh_e")}  # no learned terminal row here


def cov_two(z):
    """Both outputs' variances differ from the off-diagonal entries."""
    c = np.zeros((z.shape[0], 2, 2))
    c[:, 0, 0] = 0.02 + 0.01 * z[:, 2] ** 2
    c[:, 1, 1] = 0.05 + 0.01 * np.tanh(z[:, 4])
    c[:, 0, 1] = c[:, 1, 0] = 0.004
    return c


@pytest.fixture(scope="module")
def zo_two(cache_dir):
    mb = CallableResidualModel(ell_b, ell_b_jac, covariance=cov_two, input_dim=NZ,
                               output_dim=2)
    return ZeroOrderGPMPC(ocp_("zo_learned_two"), B_D, dyn_model(), cache_dir=cache_dir,
                          terms=[LearnedConstraint(mb, lower=[-3.0, -3.0], upper=[3.0, 2.0],
                                                   tighten=True)],
                          probability=PROB_TWO)


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_each_output_of_a_learned_model_adds_its_own_variance(zo_two, backend):
    """A two-output model with both rows tightened: row ``j`` adds ``Σ_ℓ[j, j]`` (not an
    off-diagonal entry). Checked as ``(β/γ)² − (C + D K) Σ (C + D K)ᵀ`` with ``C, D`` from
    acados' QP and ``Σ`` from the controller (both tested elsewhere)."""
    mpc = zo_two
    mpc.backend = backend
    K = 0.2 * np.ones((NU, NX))
    mpc.set_feedback_gain(K)
    set_iterate(mpc.set, np.random.default_rng(8))
    mpc.preparation()
    X, U = mpc.get_solution()
    Sigma, beta = mpc.get_covariances(), mpc.get_backoffs()
    mpc.feedback(raise_on_failure=False)
    mpc.backend = "c"
    lay = mpc.tightening
    Z = np.hstack([X[:N], U])
    checked = 0
    for key in ("lh", "uh"):
        f = lay.field(key)
        gam = gamma_from_probability(PROB_TWO[key])
        for out, row in enumerate((2, 3)):
            j = f.idx.index(row)
            for k in range(1, N):
                C = mpc.solver.get_from_qp_in(k, "C")[row]
                D = mpc.solver.get_from_qp_in(k, "D")[row]
                c = C + D @ K
                s2 = (beta[key][k, j] / gam) ** 2 - c @ Sigma[k] @ c
                np.testing.assert_allclose(s2, cov_two(Z[k:k + 1])[0, out, out], rtol=1e-8,
                                           atol=1e-12, err_msg=f"{key} row {row} stage {k}")
                checked += 1
    assert checked == 2 * 2 * (N - 1)


def test_set_backoff_scaling_keeps_the_fields_it_does_not_name(zo_random):
    """``set_backoff_scaling(probability={"ubx": p})`` changes γ of ``ubx`` only, and a call
    naming nothing changes nothing (the back-offs of the same iterate show it)."""
    mpc = zo_random
    st, step = random_start(mpc, 50)

    def backoffs():
        step()
        b = mpc.get_backoffs()
        mpc.feedback(raise_on_failure=False)
        return b

    b1 = backoffs()
    mpc.set_backoff_scaling(probability={"ubx": 0.9})
    b2 = backoffs()
    mpc.set_backoff_scaling()
    b3 = backoffs()
    scale = gamma_from_probability(0.9) / gamma_from_probability(st["p"]["ubx"])
    np.testing.assert_allclose(b2["ubx"][1:N], b1["ubx"][1:N] * scale, rtol=1e-12)
    for key in TIGHTENED:
        if key != "ubx":
            np.testing.assert_allclose(b2[key], b1[key], rtol=1e-12, err_msg=key)
        np.testing.assert_allclose(b3[key], b2[key], rtol=1e-12, err_msg=key)
