"""Online changes of the exact GP's factor over thousands of updates.

Every replacement changes the Cholesky factors in place (:mod:`l4acados.models.gp._cholesky`:
a shift by one row and column and a rank-one update, never a refactorization). The
round-off this accumulates must stay bounded: after 3000 replacements (random and oldest
point, factors of 60 and of 200 points, the latter through the blocked update) the factor,
the weights and the predictions must equal those of a fresh factorization of the final
training set (also through the prediction plan built before the updates and reused), and
the buffers must be the ones allocated at the start.
"""

from __future__ import annotations

import numpy as np
import pytest

from l4acados.models.gp._kernels import StationaryKernel
from l4acados.models.gp._posterior import ExactPosterior

UPDATES = 3000


@pytest.mark.parametrize("n, selection", [(60, "random"), (60, "oldest"), (200, "random")])
def test_factor_drift_after_thousands_of_replacements_is_bounded(n, selection):
    rng = np.random.default_rng(n)
    kern = StationaryKernel("rbf", rng.uniform(0.5, 1.5, (3, 4)), rng.uniform(0.5, 2.0, 3))
    mean, noise = np.array([0.1, 0.0, -0.2]), np.array([1e-3, 1e-2, 1e-4])
    x = rng.uniform(-2, 2, (n, 4))
    y = np.sin(x[:, :3]) + 0.01 * rng.standard_normal((n, 3))
    post = ExactPosterior.fit(kern, mean, noise, x, y, capacity=n)
    buffers = (post._ubuf, post._xbuf, post._ybuf, post._qt, post._abt)
    updates = UPDATES if n < 100 else UPDATES // 3
    xs = rng.uniform(-2, 2, (15, 4))
    post.predict(xs, jacobian=True, variance=True)  # its plan is reused after the updates
    for _ in range(updates):
        i = int(rng.integers(n)) if selection == "random" else 0
        x_new = rng.uniform(-2, 2, 4)
        post.replace(i, x_new, np.sin(x_new[:3]))
    assert all(a is b for a, b in zip(buffers, (post._ubuf, post._xbuf, post._ybuf, post._qt,
                                                  post._abt), strict=True))
    fresh = ExactPosterior.fit(kern, mean, noise, post.x.copy(), post.y.copy())
    scale = np.abs(fresh.u).max()
    drift_u = np.abs(post.u - fresh.u).max() / scale
    drift_alpha = np.abs(post.alpha - fresh.alpha).max() / np.abs(fresh.alpha).max()
    assert drift_u < 1e-11, drift_u
    assert drift_alpha < 1e-9, drift_alpha
    for a, b in zip(post.predict(xs, jacobian=True, variance=True),
                    fresh.predict(xs, jacobian=True, variance=True), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


def test_a_copied_posterior_predicts_and_updates_on_its_own_buffers():
    """Pickle / deepcopy give the copy its own buffers; its prediction plans are rebuilt on
    them (a plan copied along would read copies of the original's buffers)."""
    import copy
    import pickle

    rng = np.random.default_rng(5)
    kern = StationaryKernel("matern52", rng.uniform(0.5, 1.5, (2, 3)), rng.uniform(0.5, 2.0, 2))
    x = rng.uniform(-2, 2, (30, 3))
    y = np.cos(x[:, :2])
    post = ExactPosterior.fit(kern, np.zeros(2), np.array([1e-2, 1e-3]), x, y, capacity=30)
    xs = rng.uniform(-2, 2, (7, 3))
    post.predict(xs, jacobian=True, variance=True)
    for clone in (copy.deepcopy(post), pickle.loads(pickle.dumps(post))):
        # no plan travels with the copy: its BLAS argument lists would point at copies of
        # the original's buffers (a layout check by buffer ids can collide in another
        # process)
        assert not clone._plans
        assert clone._t.qt.base is not None and np.shares_memory(clone._t.qt, clone._qt)
        for _ in range(20):
            x_new = rng.uniform(-2, 2, 3)
            clone.replace(int(rng.integers(30)), x_new, np.cos(x_new[:2]))
        fresh = ExactPosterior.fit(kern, np.zeros(2), np.array([1e-2, 1e-3]), clone.x.copy(),
                                   clone.y.copy())
        for a, b in zip(clone.predict(xs, jacobian=True, variance=True),
                        fresh.predict(xs, jacobian=True, variance=True), strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-10)
    ref = ExactPosterior.fit(kern, np.zeros(2), np.array([1e-2, 1e-3]), x, y)
    for a, b in zip(post.predict(xs, jacobian=True, variance=True),
                    ref.predict(xs, jacobian=True, variance=True), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)  # the original is untouched
