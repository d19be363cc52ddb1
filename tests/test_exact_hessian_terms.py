"""hessian_approx="EXACT" with learned cost and constraint terms is exactly acados (issue 19).

The problems of ``_exact_problems`` (learned NONLINEAR_LS rows on the path, initial and
terminal stages; an EXTERNAL path cost and a terminal value MLP with the user's custom
Hessians; hard and soft ``h`` on path and terminal stages, initial-stage ``h`` where acados
has ``con_h_expr_0``; analytic functions and tanh MLPs) through
``ResidualLearningMPC(terms=...)`` against plain acados with the same functions in CasADi,
both ``hessian_approx="EXACT"``: SQP at tol 1e-10 (the same status and iteration count each
closed-loop step) and SQP-RTI; X, U to 1e-8, pi, lam to 1e-8 relative to their size;
input, state and h bounds active. ``exact_hess_cost`` / ``exact_hess_constr = 0`` act as in
acados (and no Hessian is computed), one batched case, ``regularize_method``, the external
linearization with ``exact_hess_dyn = 0``, a corrupted Hessian (halved) that the
comparison catches, and CONVEX_OVER_NONLINEAR (no Hessian: acados' is Gauss-Newton).
"""

from __future__ import annotations

import numpy as np
import pytest

from _exact_problems import (
    PROBLEMS,
    START,
    X0,
    CasadiModel,
    N,
    external_terms,
    nominal_ocp,
    plant_step,
    reference_ocp,
)
from l4acados import BatchResidualLearningMPC, ResidualLearningMPC
from l4acados.build import build_ocp_solver
from l4acados.errors import UnsupportedOcpError

TOL = 1e-8
STEPS = 3
#: CONVEX_OVER_NONLINEAR with EXACT: acados' Python interface takes it only with
#: exact_hess_cost = 0, which acados' C code then refuses and ends the process ("field
#: exact_hess not available in ocp_nlp_cost_conl_opts_set", PyPI acados and v0.6.0 alike):
#: no plain acados to compare with; test_conl_adds_no_hessian checks the term alone
NAMES = [n for n in PROBLEMS if n != "conl"]


def iterate(get):
    X = np.array([get(k, "x") for k in range(N + 1)])
    U = np.array([get(k, "u") for k in range(N)])
    pi = np.concatenate([get(k, "pi") for k in range(N)])
    lam = np.concatenate([get(k, "lam") for k in range(N + 1)])
    return X, U, pi, lam


def assert_same_iterate(a, b, what=""):
    for got, want, name in zip(a, b, ("X", "U", "pi", "lam"), strict=True):
        scale = 1.0 if name in ("X", "U") else max(1.0, float(np.abs(want).max()))
        np.testing.assert_allclose(got, want, atol=TOL * scale, rtol=0,
                                   err_msg=f"{name} {what}")


def _tol(s, tol=1e-10):
    for f in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
        s.options_set(f, tol)


def closed_loop(mpc, ref, typ, steps=STEPS, x0=X0):
    """``steps`` closed-loop solves side by side; the iteration counts of acados' SQP."""
    x, iters, active = np.array(x0, dtype=float), [], 0
    for step in range(steps):
        u = mpc.solve_for_x0(x, raise_on_failure=False)
        ref.set(0, "lbx", x)
        ref.set(0, "ubx", x)
        st = ref.solve()
        stats = mpc.get_stats()
        assert int(stats["status"]) == st, f"step {step}"
        if typ == "SQP":
            assert st == 0, f"step {step}"
            n_ref = int(np.ravel(ref.get_stats("sqp_iter"))[0])
            assert int(stats["sqp_iter"]) == n_ref, f"step {step}"
            iters.append(n_ref)
        b = iterate(ref.get)
        assert_same_iterate(iterate(mpc.get), b, f"step {step}")
        np.testing.assert_allclose(u, ref.get(0, "u"), atol=TOL, rtol=0)
        active += int(np.sum(np.abs(b[3]) > 1e-6))
        x = plant_step(x, ref.get(0, "u"))
    assert active > 0
    return iters


def _hessian_calls(terms):
    return sum(t.model.hessian_calls for t in terms if isinstance(t.model, CasadiModel))


@pytest.mark.parametrize("typ", ["SQP", "SQP_RTI"])
@pytest.mark.parametrize("name", NAMES)
def test_exact_terms_equal_plain_acados(name, typ):
    ref = build_ocp_solver(reference_ocp(name, typ), use_cython=False)[0]
    terms = PROBLEMS[name][1]()
    mpc = ResidualLearningMPC(nominal_ocp(name, typ), terms=terms, use_cython=False)
    if typ == "SQP":
        _tol(ref)
        _tol(mpc)
    iters = closed_loop(mpc, ref, typ, x0=START.get(name, X0))
    if typ == "SQP":
        assert all(i >= 2 for i in iters)
    assert _hessian_calls(terms) > 0 and all(t.needs_hessian() for t in terms)
    if name == "soft_h":  # the soft rows are violated (slacks at work)
        assert max(np.abs(ref.get(k, "su")).max() for k in range(1, N + 1)) > 1e-3
    if name == "initial_h":  # the initial constraint holds F_0 above what it would be
        assert np.abs(ref.get(0, "lam")).max() > 1e-3


@pytest.mark.parametrize("name,flag", [("nls", "exact_hess_cost"),
                                       ("hard_h", "exact_hess_constr")])
def test_flag_off_as_acados_and_no_hessian(name, flag):
    """``exact_hess_cost`` / ``exact_hess_constr = 0``: acados drops that curvature, so do
    the terms: no block, no Hessian asked for (the MLP terms' models are not counted)."""
    ref = build_ocp_solver(reference_ocp(name, "SQP_RTI", tag="_off", **{flag: 0}),
                           use_cython=False)[0]
    terms = PROBLEMS[name][1]()
    mpc = ResidualLearningMPC(nominal_ocp(name, "SQP_RTI", tag="_off", **{flag: 0}), terms=terms,
                              use_cython=False)
    closed_loop(mpc, ref, "SQP_RTI", x0=START.get(name, X0))
    assert _hessian_calls(terms) == 0
    assert not any(t.needs_hessian() for t in terms)


def test_gauss_newton_layout_unchanged():
    """Without EXACT no ``H`` block and no Hessian request: the parameter layout is the
    Gauss-Newton one."""
    sizes = {}
    for ha in ("GAUSS_NEWTON", "EXACT"):
        terms = PROBLEMS["nls"][1]()
        mpc = ResidualLearningMPC(nominal_ocp("nls", "SQP_RTI", tag=ha, hessian_approx=ha),
                                  terms=terms, use_cython=False)
        sizes[ha] = mpc.stage_layout.np_total
        mpc.solve_for_x0(X0, raise_on_failure=False)
        assert (_hessian_calls(terms) > 0) == (ha == "EXACT")
        assert all(t.exact == (ha == "EXACT") for t in terms)
    # three terms: 2 rows of d = 3, 1 row of d = 3, 2 rows of d = 2 on the terminal stage
    assert sizes["EXACT"] - sizes["GAUSS_NEWTON"] == 2 * 9 + 1 * 9 + 2 * 4


def test_regularization_passes_through():
    ref = build_ocp_solver(reference_ocp("nls", "SQP", tag="_mirror", regularize="MIRROR"),
                           use_cython=False)[0]
    mpc = ResidualLearningMPC(nominal_ocp("nls", "SQP", tag="_mirror", regularize="MIRROR"),
                              terms=PROBLEMS["nls"][1](), use_cython=False)
    _tol(ref)
    _tol(mpc)
    closed_loop(mpc, ref, "SQP", steps=2)


def test_batched_exact_terms_equal_plain_acados():
    """Two instances from two initial states, one batched model call per iteration."""
    name = "hard_h"
    x0s = [START[name], np.array([-1.0, 0.3])]
    mpc = BatchResidualLearningMPC(nominal_ocp(name, "SQP"), 2, terms=PROBLEMS[name][1](),
                                   use_cython=False)
    _tol(mpc)
    U0 = mpc.solve_for_x0(np.stack(x0s), raise_on_failure=False)
    stats = mpc.get_stats()
    ref_ocp = reference_ocp(name, "SQP")
    for i, x0 in enumerate(x0s):
        ref = build_ocp_solver(ref_ocp, use_cython=False)[0]  # a fresh one: zero start
        _tol(ref)
        ref.set(0, "lbx", x0)
        ref.set(0, "ubx", x0)
        assert ref.solve() == 0
        assert int(stats["sqp_iter_per_instance"][i]) == int(np.ravel(ref.get_stats("sqp_iter"))[0])
        assert_same_iterate(iterate(lambda k, f, i=i: mpc.get(i, k, f)), iterate(ref.get),
                            f"instance {i}")
        np.testing.assert_allclose(U0[i], ref.get(0, "u"), atol=TOL, rtol=0)


def test_external_linearization_with_dynamics_curvature_off():
    """External linearization: covered with ``exact_hess_dyn = 0`` (the terms keep their
    curvature); with the dynamics' curvature asked for, refused naming what is missing."""
    name = "nls"
    ocp = nominal_ocp(name, "SQP", tag="_ext")
    ocp.solver_options.exact_hess_dyn = 0
    mpc = ResidualLearningMPC(ocp, terms=PROBLEMS[name][1](), linearization="external",
                              use_cython=False)
    ref_ocp = reference_ocp(name, "SQP", tag="_nodyn")
    ref_ocp.solver_options.exact_hess_dyn = 0
    ref = build_ocp_solver(ref_ocp, use_cython=False)[0]
    _tol(ref)
    _tol(mpc)
    closed_loop(mpc, ref, "SQP", steps=2)
    with pytest.raises(UnsupportedOcpError, match="exact_hess_dyn = 0"):
        ResidualLearningMPC(nominal_ocp(name, "SQP", tag="_ext2"), terms=PROBLEMS[name][1](),
                            linearization="external", use_cython=False)


@pytest.mark.parametrize("name", ["nls", "external", "hard_h"] + (
    ["initial_h"] if "initial_h" in PROBLEMS else []))
def test_corrupted_curvature_is_caught(name):
    """The analytic term's Hessian halved: the iterates leave acados' (the problems are
    not blind to the learned curvature)."""
    ref = build_ocp_solver(reference_ocp(name, "SQP_RTI"), use_cython=False)[0]
    mpc = ResidualLearningMPC(nominal_ocp(name, "SQP_RTI"), terms=PROBLEMS[name][1](0.5),
                              use_cython=False)
    diff = 0.0
    x = np.array(START.get(name, X0))
    for _ in range(4):
        mpc.solve_for_x0(x, raise_on_failure=False)
        ref.set(0, "lbx", x)
        ref.set(0, "ubx", x)
        ref.solve()
        a, b = iterate(mpc.get), iterate(ref.get)
        diff = max(diff, max(float(np.abs(p - q).max()) for p, q in zip(a, b, strict=True)))
    assert diff > 1e-5


def test_skew_part_of_a_model_hessian_is_dropped():
    """A model Hessian that is not symmetric (e.g. from finite differences): the Taylor
    term ``½ Δzᵀ Ĥ Δz`` has the curvature of its symmetric part, and so must the user's
    custom Hessian the term adds to (EXTERNAL cost): the iterates stay acados'."""
    ref = build_ocp_solver(reference_ocp("external", "SQP_RTI"), use_cython=False)[0]
    terms = external_terms(skew=0.7)
    mpc = ResidualLearningMPC(nominal_ocp("external", "SQP_RTI"), terms=terms,
                              use_cython=False)
    closed_loop(mpc, ref, "SQP_RTI", x0=START.get("external", X0))
    assert _hessian_calls(terms) > 0


def test_conl_adds_no_hessian():
    """CONVEX_OVER_NONLINEAR: acados' Hessian is the generalized Gauss-Newton one whatever
    ``hessian_approx``: the term adds no block and asks for no Hessian (transformed alone:
    acados cannot run this OCP with EXACT, see ``NAMES``)."""
    import copy

    from l4acados.terms import ParameterBuilder

    ocp = nominal_ocp("conl", "SQP")
    (term,) = PROBLEMS["conl"][1]()
    new = copy.deepcopy(ocp)
    builder = ParameterBuilder(new.model.x, 0)
    term.transform(new, builder)
    assert not term.exact and not term.needs_hessian()
    assert builder.layout().np_total == term.m + term.m * term.d + term.d


def test_conl_with_exact_is_refused_before_acados():
    """CONVEX_OVER_NONLINEAR + EXACT ends acados' process (see ``NAMES``): the controller
    refuses it with a typed error naming the cost type, before anything is built."""
    with pytest.raises(UnsupportedOcpError, match="CONVEX_OVER_NONLINEAR.*EXACT"):
        ResidualLearningMPC(nominal_ocp("conl", "SQP"), terms=PROBLEMS["conl"][1](),
                            use_cython=False)
