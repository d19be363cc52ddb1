"""Learned terms through the controllers' ``terms=[...]`` (issue 18 on the engine of 17).

The problems of ``test_learned_terms`` (learned NONLINEAR_LS path/initial/terminal rows,
CONVEX_OVER_NONLINEAR, EXTERNAL, hard and soft ``h``) through ``ResidualLearningMPC`` and
``BatchResidualLearningMPC`` against plain acados with the same functions in CasADi:
closed loop of a few steps, SQP at tol 1e-10 (same status and iteration count) and SQP-RTI;
X, U to 1e-8, multipliers pi, lam to 1e-8 relative to their size; both linearizations.
"""

from __future__ import annotations

import numpy as np
import pytest

from _learned_problems import NX
from l4acados import BatchResidualLearningMPC, ResidualLearningMPC
from l4acados.build import build_ocp_solver
from l4acados.examples.pendulum.model import cartpole_rk4
from test_learned_terms import N, PAR, PROBLEMS, X0S, assert_same_iterate, reference_ocp

STEPS = 3
DT = 1.0 / N
CASES = ([(name, typ, "embedded") for name in PROBLEMS for typ in ("SQP", "SQP_RTI")]
         + [(name, typ, "external") for name in ("nls", "soft_h") for typ in ("SQP",
                                                                             "SQP_RTI")])


@pytest.fixture(scope="module")
def references():
    built = {}

    def get(name, typ):
        if (name, typ) not in built:
            built[(name, typ)] = reference_ocp(name, typ)
        return build_ocp_solver(built[(name, typ)], use_cython=False)[0]  # a fresh solver

    return get


def front_iterate(get, N_):
    X = np.array([get(k, "x") for k in range(N_ + 1)])
    U = np.array([get(k, "u") for k in range(N_)])
    pi = np.concatenate([get(k, "pi") for k in range(N_)])
    lam = np.concatenate([get(k, "lam") for k in range(N_ + 1)])
    return X, U, pi, lam


def ref_iterate(ref):
    return front_iterate(ref.get, N)


def start(solver_set, x0):
    for k in range(N + 1):
        solver_set(k, "x", x0)
    for k in range(N):
        solver_set(k, "u", np.zeros(1))


@pytest.mark.parametrize("name,typ,mode", CASES)
def test_front_equals_plain_acados(references, name, typ, mode):
    make, terms, _ = PROBLEMS[name]
    mpc = ResidualLearningMPC(make(typ), terms=terms(), linearization=mode, use_cython=False)
    ref = references(name, typ)
    if typ == "SQP":
        for f in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
            ref.options_set(f, 1e-10)
            mpc.options_set(f, 1e-10)
    x = X0S[0].copy()
    start(mpc.set, x)
    start(ref.set, x)
    for _ in range(STEPS):
        u = mpc.solve_for_x0(x, raise_on_failure=False)
        ref.set(0, "lbx", x)
        ref.set(0, "ubx", x)
        st = ref.solve()
        stats = mpc.get_stats()
        assert int(stats["status"]) == st
        if typ == "SQP":
            assert st == 0
            assert int(stats["sqp_iter"]) == int(np.ravel(ref.get_stats("sqp_iter"))[0])
        assert_same_iterate(front_iterate(mpc.get, N), ref_iterate(ref))
        np.testing.assert_allclose(u, ref.get(0, "u"), atol=1e-8, rtol=0)
        x = cartpole_rk4(x, ref.get(0, "u"), DT, PAR)


def test_batched_front_equals_plain_acados(references):
    """Two instances from two initial states, one batched call per model and iteration."""
    name, typ = "hard_h", "SQP"
    make, terms, _ = PROBLEMS[name]
    ts = terms()
    calls = []
    for t in ts:
        orig = t.model._evaluate

        def counted(z, *, jacobian, covariance, _orig=orig):
            calls.append(z.shape[0])
            return _orig(z, jacobian=jacobian, covariance=covariance)

        t.model._evaluate = counted
    mpc = BatchResidualLearningMPC(make(typ), 2, terms=ts, use_cython=False)
    for f in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
        mpc.options_set(f, 1e-10)
    refs = [references(name, typ) for _ in X0S]
    for i, (ref, x0) in enumerate(zip(refs, X0S, strict=True)):
        ref_set = ref.set
        start(ref_set, x0)
        start(lambda k, f, v, i=i: mpc.set(i, k, f, v), x0)
        for f in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
            ref.options_set(f, 1e-10)
    X0 = np.stack(X0S)
    U0 = mpc.solve_for_x0(X0, raise_on_failure=False)
    stats = mpc.get_stats()
    for i, ref in enumerate(refs):
        ref.set(0, "lbx", X0[i])
        ref.set(0, "ubx", X0[i])
        assert ref.solve() == 0
        assert int(np.ravel(stats["sqp_iter"])[i]) == int(np.ravel(ref.get_stats("sqp_iter"))[0])
        assert_same_iterate(front_iterate(lambda k, f, i=i: mpc.get(i, k, f), N),
                            ref_iterate(ref))
        np.testing.assert_allclose(U0[i], ref.get(0, "u"), atol=1e-8, rtol=0)
    # three terms with three models: three calls per evaluation, rows of both instances
    assert calls and len(calls) % 3 == 0
    assert sorted(set(calls)) == sorted({2 * len(t.stages) for t in ts})
    assert X0.shape[1] == NX
