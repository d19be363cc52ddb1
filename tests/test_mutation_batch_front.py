"""Faults in the batch front's bookkeeping the other batch tests let through (mutation).

On the planar quadrotors of :mod:`_hidden_systems` (list backend, every acados):

- ``set_iterate`` after a preparation: the next RTI ``solve()`` prepares again at the new
  iterate (a feedback on the QP of the old iterate would step from the wrong
  linearization); it equals a controller that only had the new iterate. ``u_0`` of the
  guess is set too.
- ``reset(i)`` clears instance ``i``'s status and its preparation: ``feedback()`` after a
  ``reset()`` of all instances is refused; after ``reset(0)`` the next ``solve()`` of
  instance 0 starts from the zero iterate, as a fresh controller's.
- ``set_all(0, "lbx", ...)`` checks the width ``nx`` before acados.
"""

from __future__ import annotations

import numpy as np
import pytest

from _hidden_systems import QN
from l4acados.errors import ShapeError
from test_hidden_batch import give, make

TOL = 1e-10
N_BATCH = 2


def guess(seed):
    rng = np.random.default_rng(seed)
    return (0.05 * rng.standard_normal((N_BATCH, QN + 1, 6)),
            1.0 + 0.05 * rng.standard_normal((N_BATCH, QN, 2)))


def plan(batch):
    X, U = batch.get_solution()
    return X.copy(), U.copy()


def test_set_iterate_after_a_preparation_prepares_again():
    batch, _, _ = make("SQP_RTI", N_BATCH, "list")
    ref, _, _ = make("SQP_RTI", N_BATCH, "list")
    for b in (batch, ref):
        X0 = give(b, [], 0)
        b.set_all(0, "lbx", X0)
        b.set_all(0, "ubx", X0)
    XA, UA = guess(1)
    XB, UB = guess(2)
    batch.set_iterate(XA, UA)
    batch.preparation()
    batch.set_iterate(XB, UB)
    for i in range(N_BATCH):
        np.testing.assert_array_equal(batch.get(i, 0, "u"), UB[i, 0])
        np.testing.assert_array_equal(batch.get(i, 3, "u"), UB[i, 3])
    ref.set_iterate(XB, UB)
    batch.solve()
    ref.solve()
    for a, b in zip(plan(batch), plan(ref), strict=True):
        np.testing.assert_allclose(a, b, atol=TOL, rtol=0)


def test_reset_clears_the_preparation_and_the_status():
    batch, _, model = make("SQP_RTI", N_BATCH, "list")
    X0 = give(batch, [], 0)
    batch.set_all(0, "lbx", X0)
    batch.set_all(0, "ubx", X0)
    batch.preparation()
    batch.reset()
    with pytest.raises(RuntimeError, match="before preparation"):
        batch.feedback()
    # instance 1 fails (a NaN residual at its far-out guess), then reset(1): status 0
    Xg, Ug = guess(3)
    Xg[1, :, 0] = 6.0
    batch.set_iterate(Xg, Ug)
    model.nan_if = lambda Z: Z[:, 0] > 5.0
    batch.solve(raise_on_failure=False)
    np.testing.assert_array_equal(batch.status, [0, 1])
    batch.reset(1)
    np.testing.assert_array_equal(batch.status, [0, 0])
    # reset(0) after a preparation: instance 0 starts from zero, as a fresh controller
    ref, _, _ = make("SQP_RTI", N_BATCH, "list")
    Xz, Uz = np.zeros((N_BATCH, QN + 1, 6)), np.zeros((N_BATCH, QN, 2))
    batch.set_iterate(Xz + 0.1, Uz + 1.0)
    batch.preparation()
    batch.reset(0)
    ref.set_iterate(Xz, Uz)
    for b in (batch, ref):
        give(b, [], 0)
        b.set_all(0, "lbx", X0)
        b.set_all(0, "ubx", X0)
    batch.solve()
    ref.solve()
    np.testing.assert_allclose(plan(batch)[0][0], plan(ref)[0][0], atol=TOL, rtol=0)
    np.testing.assert_allclose(plan(batch)[1][0], plan(ref)[1][0], atol=TOL, rtol=0)


def test_set_all_checks_the_initial_state_bound_width():
    batch, _, _ = make("SQP_RTI", N_BATCH, "list")
    with pytest.raises(ShapeError, match=r"lbx at stage 0: expected shape \(n_batch, 6\)"):
        batch.set_all(0, "lbx", np.zeros((N_BATCH, 5)))
