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
from test_learned_terms import PAR, PROBLEMS, X0S, N, assert_same_iterate, reference_ocp

STEPS = 3
#: SQP tolerances: 1e-10, but the soft problem's residuals stall at ~1e-10 (acados' own
#: statistics show them at 1.5e-10 .. 4e-10 for many iterations), where the stopping test
#: is decided by rounding: 1e-8 there
SQP_TOL = {name: 1e-10 for name in PROBLEMS} | {"soft_h": 1e-8}
#: closed-loop steps; the soft problem's later SQP solves converge so slowly (> 100
#: iterations, rate near 1) that the iteration count at which the residual crosses the
#: tolerance moves with rounding: its SQP case checks the first solve (32 iterations)
STEPS_OF = {("soft_h", "SQP"): 1}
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
            ref.options_set(f, SQP_TOL[name])
            mpc.options_set(f, SQP_TOL[name])
    x = X0S[0].copy()
    start(mpc.set, x)
    start(ref.set, x)
    for _ in range(STEPS_OF.get((name, typ), STEPS)):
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
    calls: dict[int, list[int]] = {}
    for j, t in enumerate(ts):
        orig = t.model.evaluate
        calls[j] = []

        def counted(z, *, _orig=orig, _j=j, **kw):
            calls[_j].append(z.shape[0])
            return _orig(z, **kw)

        t.model.evaluate = counted  # the engine's calls (a model's own are not counted)
    mpc = BatchResidualLearningMPC(make(typ), 2, terms=ts, use_cython=False)
    # 1e-9: at 1e-10 the stationarity residual of X0S[1]'s last iterations (multipliers of
    # O(5e3) times iterate differences of 1e-13) decides the count by rounding: 25 vs 24
    tol = 1e-9
    for f in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
        mpc.options_set(f, tol)
    refs = [references(name, typ) for _ in X0S]
    for i, (ref, x0) in enumerate(zip(refs, X0S, strict=True)):
        ref_set = ref.set
        start(ref_set, x0)
        start(lambda k, f, v, i=i: mpc.set(i, k, f, v), x0)
        for f in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
            ref.options_set(f, tol)
    X0 = np.stack(X0S)
    U0 = mpc.solve_for_x0(X0, raise_on_failure=False)
    stats = mpc.get_stats()
    for i, ref in enumerate(refs):
        ref.set(0, "lbx", X0[i])
        ref.set(0, "ubx", X0[i])
        assert ref.solve() == 0
        assert int(stats["sqp_iter_per_instance"][i]) == int(np.ravel(ref.get_stats("sqp_iter"))[0])
        assert_same_iterate(front_iterate(lambda k, f, i=i: mpc.get(i, k, f), N),
                            ref_iterate(ref))
        np.testing.assert_allclose(U0[i], ref.get(0, "u"), atol=1e-8, rtol=0)
    # three terms with three models: each called once per evaluation, on the rows of all
    # active instances (both until one has converged)
    counts = {len(c) for c in calls.values()}
    assert len(counts) == 1 and counts.pop() >= 2
    for j, t in enumerate(ts):
        S = len(t.stages)
        assert calls[j][0] == 2 * S and all(r in (S, 2 * S) for r in calls[j])
    assert X0.shape[1] == NX
