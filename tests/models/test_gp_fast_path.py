"""The GP fast path's batched computations against the straightforward maths, and the
``threads`` option of :class:`~l4acados.models.gpytorch.GPyTorchResidualModel`.

The batched path (:meth:`ExactPosterior.predict`, :meth:`SoRPosterior.predict`, kernel
from one augmented GEMM, mean and Jacobian from one more, variance from the cached
inverse factor) must agree with the reference (:meth:`predict_reference`: squared
distances, one triangular solve per output) to 1e-10, also after online edits, where the
inverse factor is carried along instead of recomputed.
"""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from l4acados.models.gp import _cholesky as chol
from l4acados.models.gp._kernels import StationaryKernel
from l4acados.models.gp._posterior import ExactPosterior, SoRPosterior
from l4acados.models.gp._predict import Plan
from l4acados.models.gp._threads import ThreadLimit

TOL = 1e-10
FAMILIES = ["rbf", "matern12", "matern32", "matern52"]


def _kernel(family: str, ng: int, nf: int, active: bool, seed: int = 0) -> StationaryKernel:
    rng = np.random.default_rng(seed)
    dims = np.array([0, 2, 3]) if active else None
    d = 3 if active else nf
    return StationaryKernel(family, rng.uniform(0.6, 1.8, (ng, d)), rng.uniform(0.5, 1.5, ng),
                            dims)


def _data(n: int, nf: int, ng: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2, 2, (n, nf))
    return x, np.sin(x[:, :1] + np.arange(ng)) + 0.05 * rng.standard_normal((n, ng))


def _assert_same(fast, ref) -> None:
    """``fast``: stage-major prediction; ``ref``: output-major, as the two methods return."""
    mean, grad, var = fast
    mu, g, v = ref
    np.testing.assert_allclose(mean, mu.T, rtol=0, atol=TOL)
    np.testing.assert_allclose(grad, g.transpose(1, 0, 2), rtol=0, atol=TOL)
    np.testing.assert_allclose(var, v.T, rtol=0, atol=TOL)
    assert mean.flags.c_contiguous and grad.flags.c_contiguous


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("active", [False, True])
def test_cross_terms_match_the_squared_distance_kernel(family, active):
    kern = _kernel(family, 3, 5, active)
    x, _ = _data(60, 5, 3)
    xs = np.random.default_rng(2).uniform(-2.5, 2.5, (17, 5))
    xs[3] = x[7]  # a training input: r = 0 (the clamp; Matérn 1/2's zero gradient there)
    alpha = np.random.default_rng(3).standard_normal((3, 60))
    k, k_alpha, grad = kern.cross_terms(xs, kern.training_terms(x, alpha), gradient=True)
    k_ref, grad_ref = kern.cross(xs, x, alpha, gradient=True)
    np.testing.assert_allclose(k, k_ref, rtol=0, atol=TOL)
    np.testing.assert_allclose(k_alpha, np.einsum("gNn,gn->gN", k_ref, alpha), rtol=0, atol=TOL)
    np.testing.assert_allclose(grad, grad_ref, rtol=0, atol=TOL)
    k2, k_alpha2, none = kern.cross_terms(xs, kern.training_terms(x, alpha), gradient=False)
    assert none is None
    np.testing.assert_allclose(k2, k_ref, rtol=0, atol=TOL)
    np.testing.assert_allclose(k_alpha2, k_alpha, rtol=0, atol=TOL)


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("active", [False, True])
def test_exact_batched_prediction_matches_reference(family, active):
    kern = _kernel(family, 3, 5, active)
    x, y = _data(80, 5, 3)
    post = ExactPosterior.fit(kern, np.array([0.1, -0.2, 0.0]), np.array([1e-2, 3e-2, 1e-3]),
                              x, y)
    k = kern.gram(x) + np.array([1e-2, 3e-2, 1e-3])[:, None, None] * np.eye(80)
    np.testing.assert_allclose(post.u.transpose(0, 2, 1) @ post.u, k, atol=1e-12)
    xs = np.random.default_rng(4).uniform(-2, 2, (30, 5))
    _assert_same(post.predict(xs, jacobian=True, variance=True),
                 post.predict_reference(xs, jacobian=True, variance=True))
    mean, grad, var = post.predict(xs, jacobian=False, variance=False)
    assert grad is None and var is None
    np.testing.assert_allclose(mean, post.predict_reference(xs, jacobian=False,
                                                            variance=False)[0].T, atol=TOL)


def test_exact_without_data_is_the_prior():
    kern = _kernel("rbf", 2, 3, False)
    post = ExactPosterior.fit(kern, np.array([0.5, -1.0]), np.array([0.1, 0.1]),
                              np.zeros((0, 3)), np.zeros((0, 2)))
    xs = np.ones((4, 3))
    _assert_same(post.predict(xs, jacobian=True, variance=True),
                 post.predict_reference(xs, jacobian=True, variance=True))


@pytest.mark.parametrize("family", ["rbf", "matern52"])
def test_predictions_through_online_edits(family):
    """``append`` / ``replace`` / ``remove`` change the factor in place (within the
    buffer's capacity: no new buffers) and give the reference maths of a refit; an append
    beyond the capacity grows the buffers."""
    kern = _kernel(family, 2, 4, False)
    x, y = _data(40, 4, 2)
    mean, noise = np.array([0.0, 0.3]), np.array([2e-2, 5e-2])
    post = ExactPosterior.fit(kern, mean, noise, x[:30], y[:30], capacity=34)
    buffers = post._ubuf, post._xbuf, post._ybuf
    xs = np.random.default_rng(5).uniform(-2, 2, (12, 4))
    for i in range(30, 34):
        post.append(x[i], y[i])
    assert all(a is b for a, b in zip((post._ubuf, post._xbuf, post._ybuf), buffers,
                                      strict=True))  # in place
    ref = ExactPosterior.fit(kern, mean, noise, post.x, post.y)
    np.testing.assert_allclose(post.u, ref.u, atol=TOL)
    _assert_same(post.predict(xs, jacobian=True, variance=True),
                 ref.predict_reference(xs, jacobian=True, variance=True))
    for i in range(34, 40):
        post.replace((7 * i) % post.n, x[i] + 0.1, y[i] - 0.05)
        post.append(x[i], y[i])
        if i % 3 == 0:
            post.remove(i % post.n)
    assert post.capacity >= post.n > 34  # grown past the first capacity
    ref = ExactPosterior.fit(kern, mean, noise, post.x, post.y)
    np.testing.assert_allclose(post.u, ref.u, atol=TOL)
    np.testing.assert_allclose(post.alpha, ref.alpha, atol=1e-9)
    _assert_same(post.predict(xs, jacobian=True, variance=True),
                 ref.predict_reference(xs, jacobian=True, variance=True))
    with pytest.raises(IndexError, match="expected an index"):
        post.remove(post.n)


def test_cholesky_edits_carry_many_right_hand_sides_like_one():
    """``w: (B, n, c)`` is carried column by column exactly as ``c`` separate ``(B, n)``."""
    rng = np.random.default_rng(7)
    a = rng.standard_normal((2, 21, 21))
    k = a @ a.transpose(0, 2, 1) / 21 + 0.1 * np.eye(21)
    u = np.ascontiguousarray(np.linalg.cholesky(k[:, :20, :20]).transpose(0, 2, 1))
    w = rng.standard_normal((2, 20, 3))
    r_new = rng.standard_normal((2, 3))
    grown, w3 = chol.cholesky_append(u, k[:, 20, :20], k[:, 20, 20], w=w, r_new=r_new)
    _, w1 = chol.cholesky_delete(u, 5, w=w)
    f = u.copy()
    wr = chol.cholesky_replace_(f, 5, np.delete(k[:, 20, :20], 5, axis=1), k[:, 20, 20], w=w,
                                r_new=r_new)
    for c in range(3):
        _, one = chol.cholesky_append(u, k[:, 20, :20], k[:, 20, 20], w=w[:, :, c],
                                      r_new=r_new[:, c])
        np.testing.assert_allclose(w3[:, :, c], one, atol=1e-13)
        np.testing.assert_allclose(w1[:, :, c], chol.cholesky_delete(u, 5, w=w[:, :, c])[1],
                                   atol=1e-13)
        g = u.copy()
        one = chol.cholesky_replace_(g, 5, np.delete(k[:, 20, :20], 5, axis=1), k[:, 20, 20],
                                     w=w[:, :, c], r_new=r_new[:, c])
        np.testing.assert_allclose(wr[:, :, c], one, atol=1e-13)
        np.testing.assert_allclose(f, g, atol=1e-13)
    assert grown.shape == (2, 21, 21)


@pytest.mark.parametrize("family", ["rbf", "matern32"])
def test_sor_batched_prediction_matches_reference(family):
    kern = _kernel(family, 3, 5, family == "matern32")
    x, y = _data(50, 5, 3)
    z = x[::5] + 0.01
    post = SoRPosterior.fit(kern, np.array([0.0, 0.1, -0.1]), np.array([1e-2, 2e-2, 5e-3]),
                            x, y, z)
    xs = np.random.default_rng(6).uniform(-2, 2, (30, 5))
    _assert_same(post.predict(xs, jacobian=True, variance=True),
                 post.predict_reference(xs, jacobian=True, variance=True))
    # a refit that reuses the training inputs' kernel terms (K_ZX by one GEMM) is the same
    again = SoRPosterior.fit(kern, post.mean, post.noise, x, y, z,
                             x_terms=kern.training_terms(x, np.zeros((3, 50))))
    for a, b in zip(again.predict(xs, jacobian=True, variance=True),
                    post.predict(xs, jacobian=True, variance=True), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=TOL)


# --- threads -----------------------------------------------------------------------------------


def _blas_threads() -> list[int]:
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_thread_limit_validates_and_restores():
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="threads: expected None or a positive integer"):
            ThreadLimit(bad)
    with threadpool_limits(2, user_api="blas"):
        before = _blas_threads()
        with ThreadLimit(1):
            assert _blas_threads() == [1] * len(before)
        assert _blas_threads() == before
        with ThreadLimit(None):
            assert _blas_threads() == before
        limit = ThreadLimit(1)
        with limit:
            with limit:  # nested (e.g. a data strategy that evaluates the model)
                assert _blas_threads() == [1] * len(before)
            assert _blas_threads() == [1] * len(before)
        assert _blas_threads() == before


def test_thread_limit_copies_after_use():
    """A limit that has run (its controllers hold the libraries' ctypes handles) can be
    deep-copied and pickled (a model with ``threads=`` inside an engine's copies); the
    copy limits again."""
    import copy
    import pickle

    limit = ThreadLimit(1)
    with limit:
        pass
    assert limit._libs is not None
    for twin in (copy.deepcopy(limit), pickle.loads(pickle.dumps(limit))):
        assert twin.n == 1 and twin._depth == 0
        with threadpool_limits(2, user_api="blas"):
            before = _blas_threads()
            with twin:
                assert _blas_threads() == [1] * len(before)
            assert _blas_threads() == before


@pytest.mark.parametrize("path", ["fast", "generic"])
def test_threads_option_is_applied_inside_the_model_call(path, monkeypatch):
    torch = pytest.importorskip("torch")
    pytest.importorskip("gpytorch")
    import _gp_factories as F

    from l4acados.models.gp._structure import GPyTorchGP
    from l4acados.models.gpytorch import GPyTorchResidualModel

    seen: list[tuple[list[int], int]] = []
    target = (Plan, "run") if path == "fast" else (GPyTorchGP, "posterior")
    original = getattr(*target)

    def spy(self, *args, **kwargs):
        seen.append((_blas_threads(), torch.get_num_threads()))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(*target, spy)
    model, lik = F.make_gp("multitask", "rbf", n=12)
    z = np.random.default_rng(0).uniform(-1, 1, (4, 3))
    torch_before = torch.get_num_threads()
    with threadpool_limits(2, user_api="blas"):
        outside = _blas_threads()
        gp = GPyTorchResidualModel(model, lik, path=path, threads=1)
        assert gp.threads == 1
        ev = gp.evaluate(z, covariance=True)
        assert seen and seen[-1][0] == [1] * len(outside)
        if path == "generic":
            assert seen[-1][1] == 1
        assert _blas_threads() == outside and torch.get_num_threads() == torch_before
        free = GPyTorchResidualModel(model, lik, path=path)
        np.testing.assert_allclose(free.evaluate(z, covariance=True).value, ev.value,
                                   atol=1e-12)
        assert seen[-1][0] == outside  # threads=None: the process' setting inside


@pytest.mark.parametrize("m", [20, 100, 300])  # one pass (m <= 64), blocks of 32 and 16
def test_rank_one_update_matches_refactorization(m):
    rng = np.random.default_rng(m)
    a = rng.standard_normal((2, m, m))
    k = a @ a.transpose(0, 2, 1) / m + 0.1 * np.eye(m)
    u = np.ascontiguousarray(np.linalg.cholesky(k).transpose(0, 2, 1))
    x = rng.standard_normal((2, m))
    chol.cholesky_update_(u, x)
    ref = np.linalg.cholesky(k + np.einsum("bi,bj->bij", x, x)).transpose(0, 2, 1)
    np.testing.assert_allclose(u, ref, atol=1e-11)


def test_assigned_modules_and_parameters_are_seen_without_a_walk_per_call():
    """The parameter list is cached between calls; assigning a new kernel module or a new
    parameter tensor is seen (registration hooks), and so is a deleted-and-reset one."""
    torch = pytest.importorskip("torch")
    gpytorch = pytest.importorskip("gpytorch")
    import _gp_factories as F

    from l4acados.models.gpytorch import GPyTorchResidualModel

    model, lik = F.make_gp("batch", "rbf", n=15)
    gp = GPyTorchResidualModel(model, lik)
    x = np.random.default_rng(1).uniform(-1, 1, (6, 3))
    gp.evaluate(x)
    walked = gp._gp._walked
    gp.evaluate(x)
    assert gp._gp._walked is walked  # no walk while nothing was registered
    new = gpytorch.kernels.RBFKernel(batch_shape=torch.Size([2]), ard_num_dims=3).double()
    new.lengthscale = torch.full((2, 1, 3), 0.7, dtype=torch.float64)
    model.covar_module.base_kernel = new  # a new submodule with new parameters
    np.testing.assert_allclose(gp.evaluate(x).value, F.gpytorch_predict(model, lik, x)[0],
                               atol=1e-10)
    raw = torch.nn.Parameter(torch.full((2, 1, 3), 0.2, dtype=torch.float64))
    new.raw_lengthscale = raw  # a new parameter tensor in place of the old one
    np.testing.assert_allclose(gp.evaluate(x).value, F.gpytorch_predict(model, lik, x)[0],
                               atol=1e-10)


def _assert_runs_agree(a: Plan, b: Plan, z: np.ndarray, min_variance: float,
                       noise: np.ndarray, *, rtol: float) -> None:
    """``a.run`` and ``b.run`` give the same arrays (shapes, C order, values to ``rtol``)
    with and without Jacobian, variance and ``noise``."""
    for jacobian in (True, False):
        for variance in (True, False):
            for nse in (None, noise):
                kw = dict(jacobian=jacobian, variance=variance, min_variance=min_variance,
                          noise=nse)
                for x, y in zip(a.run(z, **kw), b.run(z, **kw), strict=True):
                    if y is None:
                        assert x is None
                        continue
                    assert x.shape == y.shape and x.flags.c_contiguous
                    np.testing.assert_allclose(x, y, rtol=rtol, atol=1e-15)


@pytest.mark.parametrize("family", ["rbf", "matern12", "matern32", "matern52"])
@pytest.mark.parametrize("kind", ["cols", "index", "matrix"])
def test_compiled_assembly_equals_numpy_assembly(family, kind):
    """The prediction's elementwise work after its BLAS calls (value, Jacobian, clamped
    variance plus noise) compiled (:mod:`l4acados.models.gp._native`) and in numpy give
    the same arrays, for every kernel family and input map (the matrix map always runs
    in numpy), with and without Jacobian, variance and noise."""
    from l4acados.models.gp import _native
    from l4acados.models.gp._predict import InputMap

    if _native.library() is None:
        pytest.skip("no C compiler: only the numpy version exists here")
    rng = np.random.default_rng(3)
    kern = StationaryKernel(family, rng.uniform(0.5, 1.5, (3, 4)), rng.uniform(0.5, 2.0, 3))
    x = rng.uniform(-2, 2, (40, 4))
    post = ExactPosterior.fit(kern, np.array([0.1, -0.3, 0.0]), np.array([1e-3, 1e-2, 1e-1]),
                              x, np.sin(x[:, :3]))
    nz = 7
    imap = {"cols": InputMap.compose(nz, np.eye(nz)[2:6], np.arange(2, 6), None),
            "index": InputMap.compose(nz, np.eye(nz)[[5, 0, 3, 1]], np.array([5, 0, 3, 1]),
                                      None),
            "matrix": InputMap.compose(nz, rng.standard_normal((4, nz)), None, None)}[kind]
    assert getattr(imap, kind) is not None
    z = rng.uniform(-2, 2, (11, nz))
    compiled = Plan.build(post._terms(), imap, 11)
    plain = Plan.build(post._terms(), imap, 11)
    plain.asm = False  # the numpy assembly
    compiled.run(z, jacobian=True, variance=True, min_variance=0.0)  # sets it up
    assert (compiled.asm is not False) == (kind != "matrix")
    free = plain.run(z, jacobian=False, variance=True, min_variance=0.0)[2]
    mv = float(np.median(np.diagonal(free, axis1=1, axis2=2)))  # a clamp that binds
    _assert_runs_agree(compiled, plain, z, mv, post.noise, rtol=1e-14)
    cov = compiled.run(z, jacobian=False, variance=True, min_variance=mv)[2]
    assert np.min(np.diagonal(cov, axis1=1, axis2=2)) >= mv  # the clamp binds here
    assert np.any(np.diagonal(cov, axis1=1, axis2=2) == mv)


# --- the whole RBF prediction in one compiled call ---------------------------------------------


def _fused_or_skip():
    from l4acados.models.gp import _native

    if _native.library() is None or _native.blas_pointers() is None:
        pytest.skip("no C compiler or no scipy BLAS entry points: only the numpy version")
    return _native


@pytest.fixture(params=["avx2", "portable"])
def exp_loop(request):
    """``l4a_vexp`` on one of its two loops (``l4a_vexp_select``): the AVX2 + FMA one
    (skipped where the build or the CPU has none) or the portable one; the choice by the
    CPU restored afterwards."""
    native = _fused_or_skip()
    lib = native.library()
    lib.l4a_vexp_select(1 if request.param == "avx2" else 0)
    taken = lib.l4a_vexp_select(-1)
    lib.l4a_vexp_select(taken)
    try:
        if request.param == "avx2" and taken != 1:
            pytest.skip("no AVX2 + FMA loop on this build or CPU")
        yield native
    finally:
        lib.l4a_vexp_select(-1)


def test_compiled_exp_matches_numpy_to_two_ulp(exp_loop):
    """The prediction's vectorized ``exp`` (``_native.l4a_vexp``, each of its loops)
    against numpy's: at most 2 ulp over the whole normal range, exactly 0 below -708, NaN
    kept, -inf to 0, +inf above 709, in every lane of a vector and in the tail."""
    native = exp_loop
    rng = np.random.default_rng(11)
    x = np.concatenate([np.linspace(-707.9, 709.0, 400_001), rng.uniform(-40, 3, 200_000),
                        -rng.exponential(1e-3, 1000), [0.0, -0.0, 1.0, -1.0]])
    e = x.copy()
    native.library().l4a_vexp(native.address(e), e.size)
    ref = np.exp(x)
    assert np.max(np.abs(e - ref) / ref) <= 2.0 * np.finfo(float).eps
    for shift in range(5):  # each special value in each lane, and in the scalar tail
        special = np.roll(np.repeat([np.nan, -np.inf, -708.5, -1e5, 709.5, np.inf], 4),
                          shift)[: 24 - shift]
        want = np.where(np.isnan(special), np.nan,
                        np.where(special > 709, np.inf, 0.0))
        native.library().l4a_vexp(native.address(special), special.size)
        np.testing.assert_array_equal(special, want)
    for m in range(1, 9):  # short arrays: the tail alone, one vector and a tail
        e = np.linspace(-3.0, 2.0, m)
        native.library().l4a_vexp(native.address(e), m)
        np.testing.assert_allclose(e, np.exp(np.linspace(-3.0, 2.0, m)), rtol=3e-16)


def test_the_two_exp_loops_agree_to_two_ulp():
    """The AVX2 + FMA loop differs from the portable one only in the rounding of its
    fused operations (the same reduction, table and polynomial)."""
    native = _fused_or_skip()
    lib = native.library()
    x = np.random.default_rng(4).uniform(-700.0, 700.0, 100_003)
    out = []
    try:
        for kind in (0, 1):
            lib.l4a_vexp_select(kind)
            if kind == 1 and lib.l4a_vexp_select(1) != 1:
                pytest.skip("no AVX2 + FMA loop on this build or CPU")
            e = x.copy()
            lib.l4a_vexp(native.address(e), e.size)
            out.append(e)
    finally:
        lib.l4a_vexp_select(-1)
    assert np.max(np.abs(out[0] - out[1]) / out[0]) <= 2.0 * np.finfo(float).eps


@pytest.mark.parametrize("family", ["rbf", "matern12", "matern32", "matern52"])
@pytest.mark.parametrize("kind", ["cols", "index"])
@pytest.mark.parametrize("variance", ["exact", "sor", "dtc", "fitc"])
def test_fused_prediction_equals_the_numpy_prediction(kind, variance, family):
    """The whole prediction in one compiled call (inputs, BLAS through scipy's entry
    points, the kernel (RBF: ``exp``; Matérn: ``sqrt``, ``exp`` and its polynomial, with
    its gradient factor), mean, Jacobian, variance with the optional second solve) gives
    what the numpy prediction gives, for every kernel, the exact and the inducing-point
    posteriors, index and column maps, with and without Jacobian, variance and noise."""
    _fused_or_skip()
    from l4acados.models.gp._predict import InputMap

    rng = np.random.default_rng(5)
    kern = StationaryKernel(family, rng.uniform(0.5, 1.5, (3, 4)), rng.uniform(0.5, 2.0, 3))
    x = rng.uniform(-2, 2, (60, 4))
    mean, noise = np.array([0.1, -0.3, 0.0]), np.array([1e-3, 1e-2, 1e-1])
    if variance == "exact":
        post = ExactPosterior.fit(kern, mean, noise, x, np.sin(x[:, :3]))
    else:
        post = SoRPosterior.fit(kern, mean, noise, x, np.sin(x[:, :3]), x[::6] + 0.01,
                                variance=variance)
    nz = 7
    imap = {"cols": InputMap.compose(nz, np.eye(nz)[2:6], np.arange(2, 6), None),
            "index": InputMap.compose(nz, np.eye(nz)[[5, 0, 3, 1]], np.array([5, 0, 3, 1]),
                                      None)}[kind]
    z = rng.uniform(-2, 2, (13, nz))
    fused = Plan.build(post._terms(), imap, 13)
    plain = Plan.build(post._terms(), imap, 13)
    plain.asm = False  # the numpy prediction
    fused.run(z, jacobian=True, variance=True, min_variance=0.0)
    assert fused.fused is not None and fused.fused_args
    _assert_runs_agree(fused, plain, z, 1e-9, post.noise, rtol=1e-13)
    # a non-contiguous input is taken too
    zf = np.asfortranarray(z)
    for a, b in zip(fused.run(zf, jacobian=True, variance=True, min_variance=0.0),
                    plain.run(z, jacobian=True, variance=True, min_variance=0.0), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)


def test_without_blas_entry_points_the_blas_calls_stay_in_python(monkeypatch):
    """No BLAS entry points (an unusual scipy build): no fused call, the BLAS calls run
    through ``scipy.linalg.blas`` and the compiled assembly; the same results."""
    native = _fused_or_skip()
    from l4acados.models.gp._predict import InputMap

    rng = np.random.default_rng(2)
    kern = StationaryKernel("rbf", rng.uniform(0.5, 1.5, (2, 3)), rng.uniform(0.5, 2.0, 2))
    x = rng.uniform(-2, 2, (30, 3))
    post = ExactPosterior.fit(kern, np.zeros(2), np.array([1e-2, 1e-3]), x, np.sin(x[:, :2]))
    imap = InputMap.compose(5, np.eye(5)[[4, 1, 2]], np.array([4, 1, 2]), None)
    z = rng.uniform(-2, 2, (9, 5))
    fused = Plan.build(post._terms(), imap, 9)
    ref = fused.run(z, jacobian=True, variance=True, min_variance=0.0)
    assert fused.fused is not None
    monkeypatch.setitem(native._state, "blas", None)
    plain = Plan.build(post._terms(), imap, 9)
    out = plain.run(z, jacobian=True, variance=True, min_variance=0.0)
    assert plain.fused is None and plain.asm is not False
    for a, b in zip(out, ref, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
