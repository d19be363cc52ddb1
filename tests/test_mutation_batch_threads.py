"""acados' batch solver over two OpenMP threads gives the numbers of one thread.

``BatchResidualLearningMPC(..., backend="batch", num_threads=2)`` on the planar quadrotors
of :mod:`_hidden_systems` (4 instances with their own initial states, wind parameters,
thrust bounds and references; SQP and SQP-RTI, two closed-loop steps): iterates, statuses,
SQP iterations and residual histories equal those of ``num_threads=1`` to 1e-10; so do
those of an instance that fails (a NaN residual) among the others, and a change of
``num_threads`` at run time. Only where acados has ``AcadosOcpBatchSolver`` (built from
source, >= 0.5); the PyPI build has none.
"""

from __future__ import annotations

import numpy as np
import pytest

from _hidden_systems import Q_B, QN, CasadiResidual, quad_g, quad_ocp, quad_true_step
from l4acados import BatchResidualLearningMPC, _compat
from test_hidden_batch import data, give

TOL = 1e-10
N_BATCH = 4

pytestmark = pytest.mark.skipif(
    not _compat.has_batch_solver(),
    reason="this acados has no AcadosOcpBatchSolver (backend='batch', num_threads): the "
           "PyPI build; acados >= 0.5 built from source has it")


def make(typ, num_threads):
    model = CasadiResidual(quad_g, 8)
    batch = BatchResidualLearningMPC(quad_ocp(typ, "hq"), N_BATCH, Q_B, model,
                                     backend="batch", num_threads=num_threads)
    assert batch.backend == "batch" and batch.num_threads == num_threads
    assert_threads(batch, num_threads)
    for k in range(QN):
        batch.set_all(k, "u", np.ones((N_BATCH, 2)))
    return batch, model


def assert_threads(batch, num_threads):
    """acados' batch solver itself runs ``num_threads`` threads."""
    assert batch._be.batch_solver.num_threads_in_batch_solve == num_threads


def closed_loop(batch, steps=2):
    """Per step: X, U, status, SQP iterations per instance, residual history."""
    out = []
    X0 = give(batch, [], 0)
    for step in range(steps):
        if step:
            give(batch, [], step)
        U0 = batch.solve_for_x0(X0)
        X, U = batch.get_solution()
        st = batch.get_stats()
        out.append((X.copy(), U.copy(), batch.status.copy(),
                    np.array(st["sqp_iter_per_instance"]),
                    np.array([r.copy() for r in st["residuals"]])))
        X0 = np.array([quad_true_step(X0[i], U0[i], data(N_BATCH, step)[1][i, 0, 0])
                       for i in range(N_BATCH)])
    return out


def assert_same(a, b):
    for step, (ra, rb) in enumerate(zip(a, b, strict=True)):
        Xa, Ua, sa, ia, Ra = ra
        Xb, Ub, sb, ib, Rb = rb
        np.testing.assert_array_equal(sa, sb, err_msg=f"status, step {step}")
        np.testing.assert_array_equal(ia, ib, err_msg=f"SQP iterations, step {step}")
        np.testing.assert_allclose(Xa, Xb, atol=TOL, rtol=0, err_msg=f"X, step {step}")
        np.testing.assert_allclose(Ua, Ub, atol=TOL, rtol=0, err_msg=f"U, step {step}")
        assert Ra.shape == Rb.shape
        fin = np.isfinite(Ra)
        np.testing.assert_array_equal(fin, np.isfinite(Rb))
        np.testing.assert_allclose(Ra[fin], Rb[fin], atol=TOL, rtol=1e-8,
                                   err_msg=f"residuals, step {step}")


@pytest.mark.parametrize("typ", ["SQP", "SQP_RTI"])
def test_two_threads_equal_one(typ):
    one, _ = make(typ, 1)
    two, _ = make(typ, 2)
    a, b = closed_loop(one), closed_loop(two)
    assert_same(a, b)
    for *_, status, _, _ in b:
        np.testing.assert_array_equal(status, 0)
    assert np.abs(b[0][1][0] - b[0][1][-1]).max() > 1e-2  # the instances really differ


def test_a_failing_instance_among_threads():
    """Instance 1 starts far out, where its residual is NaN: status 1 with two threads as
    with one; the others unchanged."""
    runs = []
    for threads in (1, 2):
        batch, model = make("SQP", threads)
        X0 = give(batch, [], 0)
        Xg = np.zeros((N_BATCH, QN + 1, 6))
        Xg[1, :, 0] = 6.0
        batch.set_iterate(Xg, np.ones((N_BATCH, QN, 2)))
        model.nan_if = lambda Z: Z[:, 0] > 5.0
        batch.solve_for_x0(X0, raise_on_failure=False)
        X, U = batch.get_solution()
        runs.append((batch.status.copy(), X[[0, 2, 3]], U[[0, 2, 3]]))
    np.testing.assert_array_equal(runs[0][0], [0, 1, 0, 0])
    np.testing.assert_array_equal(runs[1][0], runs[0][0])
    np.testing.assert_allclose(runs[1][1], runs[0][1], atol=TOL, rtol=0)
    np.testing.assert_allclose(runs[1][2], runs[0][2], atol=TOL, rtol=0)


def test_num_threads_changed_at_run_time():
    """One controller, two solves with one thread, then ``num_threads = 2``: the same
    numbers as a controller that stays at one thread (the same data, step by step)."""
    batch, _ = make("SQP", 1)
    ref, _ = make("SQP", 1)
    assert_same(closed_loop(batch, steps=1), closed_loop(ref, steps=1))
    batch.num_threads = 2
    assert batch.num_threads == 2
    assert_threads(batch, 2)
    assert_same(closed_loop(batch, steps=2), closed_loop(ref, steps=2))
