"""Online changes of the exact GP's factor over thousands of updates.

Every replacement changes the Cholesky factors in place, never refactorizing: compiled
(:mod:`l4acados.models.gp._native`: Givens rotations fused with the shift by one row and
column) or, without a C compiler, numpy (:mod:`l4acados.models.gp._cholesky`: a shift and
a blocked rank-one update). The round-off this accumulates must stay bounded: after 3000
replacements (random and oldest point, factors of 60 and of 200 points) the factor, the
weights and the predictions must equal those of a fresh factorization of the final
training set (also through the prediction plan built before the updates and reused), and
the buffers must be the ones allocated at the start. Both versions are run (the numpy one
with ``L4ACADOS_GP_NATIVE=0``); measured drifts are about 1e-14 (factor), 1e-12
(weights), 1e-14 (predictions), so the bounds below leave a margin of 50 to 100.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from l4acados.models.gp import _native
from l4acados.models.gp._kernels import StationaryKernel
from l4acados.models.gp._posterior import ExactPosterior

UPDATES = 3000


@pytest.fixture(params=["compiled", "numpy"])
def version(request, monkeypatch):
    """Which version of the point changes the posteriors built in the test use."""
    if request.param == "numpy":
        monkeypatch.setenv("L4ACADOS_GP_NATIVE", "0")
        assert _native.library() is None
    else:
        monkeypatch.delenv("L4ACADOS_GP_NATIVE", raising=False)
        if _native.library() is None:
            assert shutil.which("cc") is None and shutil.which("gcc") is None, \
                "a C compiler exists but the compiled GP updates were not built"
            pytest.skip("no C compiler: only the numpy version exists here")
    return request.param


@pytest.mark.parametrize("n, selection", [(60, "random"), (60, "oldest"), (200, "random")])
def test_factor_drift_after_thousands_of_replacements_is_bounded(n, selection, version):
    rng = np.random.default_rng(n)
    kern = StationaryKernel("rbf", rng.uniform(0.5, 1.5, (3, 4)), rng.uniform(0.5, 2.0, 3))
    mean, noise = np.array([0.1, 0.0, -0.2]), np.array([1e-3, 1e-2, 1e-4])
    x = rng.uniform(-2, 2, (n, 4))
    y = np.sin(x[:, :3]) + 0.01 * rng.standard_normal((n, 3))
    post = ExactPosterior.fit(kern, mean, noise, x, y, capacity=n)
    assert (post._native() is not None) == (version == "compiled")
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
    assert drift_u < 1e-12, drift_u
    assert drift_alpha < 1e-10, drift_alpha
    for a, b in zip(post.predict(xs, jacobian=True, variance=True),
                    fresh.predict(xs, jacobian=True, variance=True), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("family", ["rbf", "matern52"])
def test_compiled_and_numpy_changes_agree_with_a_fresh_factorization(family, monkeypatch):
    """Appends, removals (first, middle, last point) and replacements in a random order:
    the compiled and the numpy version give the factor, the carried ``w``, the weights and
    the prediction terms of a fresh factorization of the same training set."""
    if _native.library() is None:
        pytest.skip("no C compiler: only the numpy version exists here")
    rng = np.random.default_rng(7)
    kern = StationaryKernel(family, rng.uniform(0.5, 1.5, (2, 3)), rng.uniform(0.5, 2.0, 2))
    mean, noise = np.array([0.3, -0.1]), np.array([1e-3, 1e-2])
    x = rng.uniform(-2, 2, (25, 3))
    y = np.cos(x[:, :2])
    compiled = ExactPosterior.fit(kern, mean, noise, x, y, capacity=40)
    assert compiled._native() is not None  # kept by the posterior from now on
    monkeypatch.setenv("L4ACADOS_GP_NATIVE", "0")
    plain = ExactPosterior.fit(kern, mean, noise, x, y, capacity=40)
    ops = ["replace"] * 30 + ["append"] * 10 + ["remove"] * 10
    rng.shuffle(ops)
    for op in ops:
        n = compiled.n
        i = int(rng.choice([0, n - 1, int(rng.integers(n))]))
        x_new = rng.uniform(-2, 2, 3)
        for post in (compiled, plain):
            if op == "append":
                post.append(x_new, np.cos(x_new[:2]))
            elif op == "remove":
                post.remove(i)
            else:
                post.replace(i, x_new, np.cos(x_new[:2]))
        fresh = ExactPosterior.fit(kern, mean, noise, compiled.x.copy(), compiled.y.copy())
        np.testing.assert_array_equal(compiled.x, plain.x)
        for post in (compiled, plain):
            np.testing.assert_allclose(post.u, fresh.u, rtol=0, atol=1e-12)
            np.testing.assert_allclose(post.w, fresh.w, rtol=0, atol=1e-11)
            np.testing.assert_allclose(post.alpha, fresh.alpha, rtol=0, atol=1e-10)
            np.testing.assert_allclose(post._t.qt, fresh._t.qt, rtol=0, atol=1e-12)
            np.testing.assert_allclose(post._t.abt, fresh._t.abt, rtol=0, atol=1e-10)
            np.testing.assert_allclose(post._t.centre, fresh._t.centre, rtol=0, atol=1e-14)
    assert compiled._native() is not None and plain._native() is None
    assert compiled._ubuf is compiled._native().ub  # no reallocation within the capacity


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


def test_a_failed_build_falls_back_to_numpy_and_says_so(monkeypatch, caplog, tmp_path):
    """A compiler that fails (here ``false``): :func:`_native.library` returns ``None`` and
    logs why, posteriors built then use the numpy version; nothing lands in the cwd."""
    import logging

    false = shutil.which("false")
    if false is None:
        pytest.skip("no `false` executable to stand in for a failing compiler")
    monkeypatch.setattr(_native, "_state", {})
    monkeypatch.setenv("CC", false)
    monkeypatch.setenv("L4ACADOS_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("L4ACADOS_GP_NATIVE", raising=False)
    with caplog.at_level(logging.WARNING, logger="l4acados.models.gp._native"):
        assert _native.library() is None
    assert any("compiling the C version failed" in r.getMessage() for r in caplog.records)
    rng = np.random.default_rng(2)
    kern = StationaryKernel("rbf", rng.uniform(0.5, 1.5, (2, 3)), rng.uniform(0.5, 2.0, 2))
    x = rng.uniform(-2, 2, (12, 3))
    post = ExactPosterior.fit(kern, np.zeros(2), np.array([1e-2, 1e-3]), x, np.cos(x[:, :2]))
    assert post._native() is None
    post.replace(3, np.zeros(3), np.ones(2))
    fresh = ExactPosterior.fit(kern, np.zeros(2), np.array([1e-2, 1e-3]), post.x.copy(),
                               post.y.copy())
    np.testing.assert_allclose(post.u, fresh.u, rtol=0, atol=1e-12)


def test_compiled_append_fills_up_like_a_fresh_factorization_and_fails_cleanly():
    """The compiled append (RBF, within the buffers: ``Scratch.append_point``) from 2 points
    to its capacity matches a fresh factorization at every size; a duplicated input with
    zero noise raises and leaves the posterior as it was (the check precedes the move)."""
    if _native.library() is None:
        pytest.skip("no C compiler: only the numpy version exists here")
    rng = np.random.default_rng(11)
    kern = StationaryKernel("rbf", rng.uniform(0.5, 1.5, (3, 4)), rng.uniform(0.5, 2.0, 3))
    mean, noise = np.array([0.2, 0.0, -0.1]), np.array([1e-3, 1e-2, 1e-4])
    x = rng.uniform(-2, 2, (2, 4))
    post = ExactPosterior.fit(kern, mean, noise, x, np.sin(x[:, :3]), capacity=60)
    calls = []
    sc = post._native()
    original = sc.append_point
    sc.append_point = lambda *a, **k: calls.append(1) or original(*a, **k)
    xs = rng.uniform(-2, 2, (7, 4))
    post.predict(xs, jacobian=True, variance=True)
    while post.n < 60:
        x_new = rng.uniform(-2, 2, 4)
        post.append(x_new, np.sin(x_new[:3]))
        if post.n % 9 == 0 or post.n == 60:
            fresh = ExactPosterior.fit(kern, mean, noise, post.x.copy(), post.y.copy())
            np.testing.assert_allclose(post.u, fresh.u, rtol=0, atol=1e-12)
            np.testing.assert_allclose(post.w, fresh.w, rtol=0, atol=1e-11)
            np.testing.assert_allclose(post.alpha, fresh.alpha, rtol=0, atol=1e-9)
            for a, b in zip(post.predict(xs, jacobian=True, variance=True),
                            fresh.predict(xs, jacobian=True, variance=True), strict=True):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-11)
    assert len(calls) == 58 and post._ubuf is sc.ub  # compiled, no reallocation

    zero = ExactPosterior.fit(kern, mean, np.zeros(3), x, np.sin(x[:, :3]), capacity=10)
    assert zero._native() is not None
    before = (zero.n, zero.u.copy(), zero.w.copy(), zero.alpha.copy(), zero.x.copy())
    with pytest.raises(np.linalg.LinAlgError, match="append"):
        zero.append(x[1], np.sin(x[1, :3]))  # the same input again, no noise
    assert zero.n == before[0]
    for a, b in zip((zero.u, zero.w, zero.alpha, zero.x), before[1:], strict=True):
        np.testing.assert_array_equal(a, b)
