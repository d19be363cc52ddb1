"""Batching on a system the other batch tests do not use (issue 17's checks).

:class:`BatchResidualLearningMPC` of ``n_batch`` 1, 3 and 7 planar quadrotors
(:mod:`_hidden_systems`: nx 6, nu 2, N 40, stage parameter, slacked and terminal nonlinear
constraints), list backend and acados' batch solver where it exists: every instance, given
its own initial state, wind parameters, thrust bound and reference, follows its own
:class:`ResidualLearningMPC` to 1e-10 (iterates, statuses, SQP iterations, residual
histories) over a closed loop, SQP and SQP-RTI; one instance whose residual is NaN and one
whose QP is infeasible fail alone, with their statuses, and the others go on unchanged.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from _hidden_systems import (
    Q_B,
    QN,
    TMAX,
    VYMAX,
    CasadiResidual,
    quad_g,
    quad_ocp,
    quad_true_step,
    solve_single_and_compare,
)
from l4acados import BatchResidualLearningMPC, ResidualLearningMPC, _compat
from l4acados.errors import BatchSolverError, NonFiniteError, ShapeError

TOL = 1e-10
BACKENDS = ["list"] + (["batch"] if _compat.has_batch_solver() else [])
TYPES = ("SQP", "SQP_RTI")


def data(n: int, step: int):
    """Per instance: X0 (n, 6), wind P (n, N+1, 1), upper thrust bound (n,), reference."""
    i = np.arange(n)[:, None]
    X0 = np.zeros((n, 6))
    X0[:, 0] = -0.1 * np.arange(n) + 0.05 * step
    X0[:, 3] = 0.05 * np.arange(n)
    k = np.arange(QN + 1)[None, :]
    P = (0.3 * np.sin(0.25 * k + 0.7 * step + 0.9 * i))[:, :, None]
    ubu = TMAX - 0.04 * np.arange(n)
    yref = np.zeros((n, 8))
    yref[:, 0] = 1.5 - 0.1 * np.arange(n)
    yref[:, 1] = 0.5
    yref[:, 6:] = 1.0
    return X0, P, ubu, yref


def make(typ, n, backend, mode="embedded"):
    kw = {"use_cython": False} if mode == "external" else {}
    model = CasadiResidual(quad_g, 8)
    with warnings.catch_warnings():  # (acados 0.6 deprecated the solver's acados_ocp)
        warnings.simplefilter("error", DeprecationWarning)
        batch = BatchResidualLearningMPC(quad_ocp(typ, "hq"), n, Q_B, model,
                                         linearization=mode, backend=backend, **kw)
    singles = [ResidualLearningMPC(quad_ocp(typ, "hq"), Q_B, CasadiResidual(quad_g, 8),
                                   linearization=mode, **kw) for _ in range(n)]
    for k in range(QN):
        batch.set_all(k, "u", np.ones((n, 2)))
        for s in singles:
            s.set(k, "u", np.ones(2))
    return batch, singles, model


def give(batch, singles, step, only=None):
    """The same data to the batch and to each single controller."""
    n = batch.n_batch
    X0, P, ubu, yref = data(n, step)
    batch.set_params(P)
    for k in range(QN):
        batch.set_all(k, "ubu", np.repeat(ubu[:, None], 2, axis=1))
        batch.set_all(k, "yref", yref)
    for i, s in enumerate(singles):
        if only is not None and i not in only:
            continue
        for k in range(QN + 1):
            s.set(k, "p", P[i, k])
        for k in range(QN):
            s.constraints_set(k, "ubu", np.full(2, ubu[i]))
            s.cost_set(k, "yref", yref[i])
    return X0


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n", [1, 3, 7])
@pytest.mark.parametrize("typ", TYPES)
def test_instances_follow_their_single_controllers(typ, n, backend):
    batch, singles, model = make(typ, n, backend)
    assert batch.backend == backend
    X0 = give(batch, singles, 0)
    for step in range(2):
        if step:
            give(batch, singles, step)
        model.calls.clear()
        U0 = batch.solve_for_x0(X0)
        assert model.calls[0] == (n * QN, 8)  # one call on every instance's stages
        X, U = batch.get_solution()
        stats = batch.get_stats()
        np.testing.assert_array_equal(batch.status, 0)
        for i, s in enumerate(singles):
            solve_single_and_compare(s, X0[i], X[i], U[i], U0[i], TOL)
            if typ == "SQP":
                ss = s.get_stats()
                assert stats["sqp_iter_per_instance"][i] == ss["sqp_iter"]
                hist = np.array([r[i] for r in stats["residuals"]])
                hist = hist[np.all(np.isfinite(hist), axis=1)]
                np.testing.assert_allclose(hist, ss["residuals"], atol=TOL, rtol=1e-8)
        X0 = np.array([quad_true_step(X0[i], U0[i], data(n, step)[1][i, 0, 0])
                       for i in range(n)])
    if n > 1:  # the instances really differ
        assert np.abs(U[0] - U[-1]).max() > 1e-2


def test_external_linearization_instances():
    """External mode (integrators per stage) with three instances, SQP-RTI, list backend."""
    batch, singles, _ = make("SQP_RTI", 3, "list", mode="external")
    for step in range(2):
        X0 = give(batch, singles, step)
        U0 = batch.solve_for_x0(X0)
        X, _ = batch.get_solution()
        for i, s in enumerate(singles):
            np.testing.assert_allclose(U0[i], s.solve_for_x0(X0[i]), atol=TOL, rtol=0)
            np.testing.assert_allclose(X[i], s.get_solution()[0], atol=TOL, rtol=0)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("typ", TYPES)
def test_failures_are_isolated(typ, backend):
    """Instance 1's residual is NaN (its guess is far out), instance 2's QP infeasible
    (contradictory C/D rows at stage 5): statuses (0, 1, 4); instance 0 equals its single
    controller; ``raise_on_failure`` names the two after solving all."""
    batch, singles, model = make(typ, 3, backend)
    X0 = give(batch, singles, 0, only=[0])
    Xg = np.zeros((3, QN + 1, 6))
    Xg[1, :, 0] = 6.0
    batch.set_iterate(Xg, np.ones((3, QN, 2)))
    model.nan_if = lambda Z: Z[:, 0] > 5.0
    batch.constraints_set(2, 5, "lg", np.array([0.5, -VYMAX]))
    batch.constraints_set(2, 5, "ug", np.array([-0.5, VYMAX]))
    with pytest.raises(BatchSolverError) as err:
        batch.solve_for_x0(X0)
    assert list(err.value.failed) == [1, 2]
    assert "instance 1" in str(err.value) and "instance 2" in str(err.value)
    np.testing.assert_array_equal(err.value.result.status, [0, 1, 4])
    np.testing.assert_array_equal(batch.status, [0, 1, 4])
    singles[0].solve_for_x0(X0[0])
    X, U = batch.get_solution()
    np.testing.assert_allclose(X[0], singles[0].get_solution()[0], atol=TOL, rtol=0)
    np.testing.assert_allclose(U[0], singles[0].get_solution()[1], atol=TOL, rtol=0)
    if typ == "SQP":
        assert batch.get_stats()["sqp_iter_per_instance"][0] == \
            singles[0].get_stats()["sqp_iter"]
    # the next sampling time: the failures stay isolated, instance 0 goes on
    res = batch.solve(raise_on_failure=False)
    np.testing.assert_array_equal(res.status, [0, 1, 4])
    singles[0].solve()
    np.testing.assert_allclose(batch.get_solution()[0][0], singles[0].get_solution()[0],
                               atol=TOL, rtol=0)


def test_bad_batch_input():
    batch, _, _ = make("SQP_RTI", 3, "list")
    with pytest.raises(ShapeError, match=r"X0: expected shape \(n_batch, 6\) = \(3, 6\)"):
        batch.solve_for_x0(np.zeros((3, 5)))
    with pytest.raises(NonFiniteError, match=r"rows \[1\]"):
        X0 = np.zeros((3, 6))
        X0[1, 2] = np.inf
        batch.solve_for_x0(X0)
    with pytest.raises(ShapeError, match=r"P: expected shape \(n_batch, N\+1, np\) = "
                                         r"\(3, 41, 1\)"):
        batch.set_params(np.zeros((3, 41, 2)))
    with pytest.raises(ShapeError, match=r"p at stage 0: expected shape \(n_batch, 1\)"):
        batch.set_all(0, "p", np.zeros((3, 2)))
    with pytest.raises(IndexError, match="n_batch = 3"):
        batch.set(3, 0, "ubu", np.ones(2))
    assert batch.get_stats()["sqp_iter"] == 0
