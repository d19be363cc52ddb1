"""The tightened bounds as acados' QP sees them, for every tightened field and both backends.

:meth:`ZeroOrderGPMPC.get_tightened_bounds` rebuilds the bounds in Python from nominal ± β;
here nothing of the controller's own bookkeeping is trusted. The bounds are read from the
QP that acados solved (``solver.get_from_qp_in``: ``lbx ubx lbu ubu lg ug``, the QP of
acados is in the step :math:`\\Delta w`, so its bounds are the NLP bounds minus the
constraint values at the iterate; ``lg, ug`` hold the linear rows ``C x + D u`` first, then
the nonlinear ``h(x, u)``), the constraint values at the iterate are added back, and the
result is compared to 1e-10 with

.. math:: \\text{lower} + \\beta_j,\\qquad \\text{upper} - \\beta_j,

:math:`\\beta_j` from :func:`~l4acados.uncertainty.propagate_covariances` and
:func:`~l4acados.uncertainty.constraint_backoffs` along CasADi Jacobians of the same
iterate (the independent reference of ``test_uncertainty_custom_update``); entries that are
not tightened must hold the nominal bound. Fields: ``lbx ubx lbu ubu lg ug lh uh`` and the
terminal ``_e`` ones (the problem of ``test_uncertainty_custom_update`` tightens all).

That these checks catch a wrong C template is shown by building solvers from deliberately
broken templates (sign of the back-off flipped; back-off written into the neighbouring
bound entry) with :func:`~l4acados.uncertainty.custom_update.template_override`.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from l4acados import ZeroOrderGPMPC
from l4acados.models import CallableResidualModel
from l4acados.uncertainty.custom_update import packaged_template, template_override
from test_uncertainty_custom_update import (
    B_D,
    C_LIN,
    C_LIN_E,
    D_LIN,
    ND,
    NU,
    NX,
    TIGHTENED,
    N,
    g,
    g_cov,
    g_jac,
    h_path,
    h_terminal,
    independent_reference,
    random_ocp,
    random_settings,
)

TOL = 1e-10

_x, _u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
H_PATH = ca.Function("h", [_x, _u], [h_path(_x, _u)])
H_TERMINAL = ca.Function("he", [_x], [h_terminal(_x)])


def build(cache_dir, name="zo_random"):
    model = CallableResidualModel(g, g_jac, covariance=g_cov, input_dim=NX + NU,
                                  output_dim=ND)
    ocp = random_ocp()
    ocp.model.name = name
    return ZeroOrderGPMPC(ocp, B_D, model, cache_dir=cache_dir)


@pytest.fixture(scope="module")
def mpc(cache_dir):
    return build(cache_dir)


def nominal_vectors(ocp):
    c = ocp.constraints
    return {key: np.atleast_1d(np.asarray(getattr(c, key), dtype=float))
            for key in TIGHTENED}


def expected_bounds(nominal, beta):
    """Full bound vectors per field: nominal ± β on the tightened entries, by stage."""
    out = {}
    for key, idx in TIGHTENED.items():
        lower = key.startswith("l")
        sign = 1.0 if lower else -1.0
        if key.endswith("_e"):
            v = nominal[key].copy()
            v[idx] += sign * beta[key]
            out[key] = v
            continue
        rows = np.tile(nominal[key], (N + 1, 1))
        stages = range(N) if key in ("lbu", "ubu") else range(1, N)
        for k in stages:
            rows[k, idx] += sign * beta[key][k]
        out[key] = rows
    return out


def qp_bounds_in_nlp_terms(solver, X, U):
    """The QP's bounds plus the constraint values at the iterate ``X, U``, per field."""
    get = solver.get_from_qp_in
    out = {key: [] for key in TIGHTENED if not key.endswith("_e")}
    ng = C_LIN.shape[0]
    for k in range(N):
        x, u = X[k], U[k]
        for side in ("l", "u"):
            out[f"{side}bu"].append(get(k, f"{side}bu").ravel() + u)
            out[f"{side}bx"].append(get(k, f"{side}bx").ravel() + (x if k > 0 else np.nan))
            gh = get(k, f"{side}g").ravel()
            out[f"{side}g"].append(gh[:ng] + C_LIN @ x + D_LIN @ u)
            # acados v0.6.0 has no h at stage 0 unless con_h_expr_0 is given
            h = np.asarray(H_PATH(x, u)).ravel()
            out[f"{side}h"].append(gh[ng:] + h if gh.size > ng else np.full(h.size, np.nan))
    out = {key: np.array(v) for key, v in out.items()}
    xN = X[N]
    for side in ("l", "u"):
        out[f"{side}bx_e"] = get(N, f"{side}bx").ravel() + xN[[0, 2]]
        gh = get(N, f"{side}g").ravel()
        out[f"{side}g_e"] = gh[:1] + C_LIN_E @ xN
        out[f"{side}h_e"] = gh[1:] + np.asarray(H_TERMINAL(xN)).ravel()
    return out


def qp_bound_errors(mpc, rng, rounds=1):
    """Random settings and iterate; ``rounds`` times: set that iterate, preparation, feedback.
    Returns the largest |QP bound − (nominal ± β)| per field after the last round."""
    st = random_settings(rng, with_K=True)
    mpc.set_initial_covariance(st["P0"])
    mpc.set_process_noise(st["W"], st["G"])
    mpc.set_feedback_gain(st["K"])
    mpc.set_backoff_scaling(probability=st["p"])
    X0 = 0.5 * rng.standard_normal((N + 1, NX))
    U0 = 0.5 * rng.standard_normal((N, NU))
    for _ in range(rounds):
        for k in range(N + 1):
            mpc.set(k, "x", X0[k])
        for k in range(N):
            mpc.set(k, "u", U0[k])
        mpc.preparation()
        X, U = mpc.get_solution()
        np.testing.assert_array_equal(X, X0)  # the preparation does not move the iterate
        _, beta = independent_reference(mpc, st)
        mpc.feedback(raise_on_failure=False)
    expected = expected_bounds(nominal_vectors(random_ocp()), beta)
    got = qp_bounds_in_nlp_terms(mpc.solver, X, U)
    errors = {}
    for key in TIGHTENED:
        e, g_ = expected[key], got[key]
        if not key.endswith("_e"):
            e = e[:N]
            if key in ("lbx", "ubx", "lh", "uh"):
                # stage 0: x bounds hold the initial state; h is absent on acados v0.6.0
                e, g_ = e[1:], g_[1:]
        assert g_.shape == e.shape, (key, g_.shape, e.shape)
        errors[key] = float(np.max(np.abs(g_ - e)))
    for key in TIGHTENED:  # the back-offs are not trivially zero anywhere
        assert np.nanmax(beta[key]) > 1e-4, key
    return errors


def assert_small(errors):
    bad = {k: v for k, v in errors.items() if not v <= TOL}
    assert not bad, f"QP bounds differ from nominal ± beta: {bad}"


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_qp_holds_the_tightened_bounds_of_its_own_iterate(mpc, backend):
    """One preparation after new settings at a new iterate: the QP solved right after it
    uses the bounds tightened at that iterate."""
    mpc.backend = backend
    errors = qp_bound_errors(mpc, np.random.default_rng(7 + (backend == "c")))
    mpc.backend = "c"
    # the PyPI acados (0.2.2.post92) fills the QP's bound vectors in the preparation phase
    # (v0.6.0: in the feedback phase): there the hook moves the QP's bounds itself ("c")
    # or prepares again ("numpy"), so the QP of this iteration has this iteration's bounds
    assert_small(errors)


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_qp_bounds_at_a_repeated_iterate(mpc, backend):
    """The same iterate and settings twice: the second QP holds the tightening of its own
    iterate too (a shift of the QP's bounds applied twice would show here)."""
    mpc.backend = backend
    errors = qp_bound_errors(mpc, np.random.default_rng(3 + (backend == "c")), rounds=2)
    mpc.backend = "c"
    assert_small(errors)


SIGN = '{{ "+=" if f.lower else "-=" }}'
BROKEN = {
    # lower bounds lowered, upper bounds raised: loosened instead of tightened
    "sign": (SIGN, '{{ "-=" if f.lower else "+=" }}'),
    # the back-off of entry idx[j] written into entry idx[j] + 1
    "index": (f"mem->bound[idx[j]] {SIGN} b;",
              f"mem->bound[(idx[j] + 1) % {{{{ f.size }}}}] {SIGN} b;"),
}


@pytest.mark.parametrize("fault", sorted(BROKEN))
def test_a_broken_template_fails_these_checks(cache_dir, fault):
    old, new = BROKEN[fault]
    text = packaged_template("zogpmpc.in.c")
    assert text.count(old) == 1
    with template_override("zogpmpc.in.c", text.replace(old, new)):
        broken = build(cache_dir, name=f"zo_broken_{fault}")
    errors = qp_bound_errors(broken, np.random.default_rng(3 + 1), rounds=2)
    # the controller's own back-offs are still right: only the QP shows the fault
    shown = {k for k, v in errors.items() if v > 1e-4}
    if fault == "sign":
        assert shown == set(TIGHTENED), errors
    else:  # fields whose bound vector has more than one entry
        assert shown == {"lbx", "ubx", "lbu", "ubu", "lg", "ug", "lh", "uh", "lbx_e",
                         "ubx_e"}, errors
    with pytest.raises(AssertionError, match="QP bounds differ"):
        assert_small(errors)
