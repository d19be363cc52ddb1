"""The subset-of-regressors refit in place (``SoRPosterior.refit``, compiled
``_native.l4a_sor_refit``): moving the inducing points at a sampling time must give what a
new fit gives (``SoRPosterior.fit``, numpy and LAPACK; itself checked against dense
references and GPyTorch in ``test_gpytorch_inducing.py``), keep the posterior's plans,
and leave every case it does not cover to a new fit."""

from __future__ import annotations

import numpy as np
import pytest

from l4acados.models.gp import _native
from l4acados.models.gp._kernels import StationaryKernel
from l4acados.models.gp._posterior import SoRPosterior
from l4acados.models.gp._predict import InputMap

VARIANCES = ["sor", "dtc", "fitc"]


def _lib_or_skip():
    if _native.library() is None:
        pytest.skip("no C compiler: SoR refits are new fits here")


def _problem(seed: int = 1, ng: int = 3, d: int = 4, n: int = 80, m: int = 7,
             family: str = "rbf", active_dims=None):
    rng = np.random.default_rng(seed)
    kern = StationaryKernel(family, rng.uniform(0.5, 1.5, (ng, d)), rng.uniform(0.5, 2.0, ng),
                            active_dims=active_dims)
    mean, noise = rng.uniform(-0.5, 0.5, ng), np.geomspace(1e-3, 1e-1, ng)
    x = rng.uniform(-2, 2, (n, d if active_dims is None else 6))
    y = np.sin(x[:, :ng]) + 0.1 * x[:, -ng:] ** 2
    zs = [rng.uniform(-2, 2, (m, x.shape[1])) for _ in range(4)]
    return kern, mean, noise, x, y, zs


@pytest.mark.parametrize("variance", VARIANCES)
def test_refit_equals_a_new_fit_and_keeps_the_plans(variance):
    _lib_or_skip()
    kern, mean, noise, x, y, zs = _problem()
    post = SoRPosterior.fit(kern, mean, noise, x, y, zs[0], variance=variance,
                            min_variance=1e-9)
    imap = InputMap.compose(4, None, None, None)
    xs = np.random.default_rng(7).uniform(-2, 2, (9, 4))
    post.evaluate(xs, imap, jacobian=True, covariance=True)
    plan = post._plans[9]
    for z in zs[1:]:  # several moves: each from the last refit's buffers
        assert post.refit(z) is True
        assert post.z is z
        ref = SoRPosterior.fit(kern, mean, noise, x, y, z, variance=variance,
                               min_variance=1e-9)
        for name in ("lz", "lb", "r", "alpha"):
            np.testing.assert_allclose(getattr(post, name), getattr(ref, name),
                                       rtol=1e-12, atol=1e-13, err_msg=name)
        for name in ("qt", "abt", "u", "u2", "centre"):
            a, b = getattr(post._terms(), name), getattr(ref._terms(), name)
            if b is None:
                assert a is None
            else:
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13, err_msg=name)
        got = post.evaluate(xs, imap, jacobian=True, covariance=True)
        assert post._plans[9] is plan  # the new terms on the same buffers: no rebuild
        want = ref.evaluate(xs, imap, jacobian=True, covariance=True)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("case", ["matern", "active_dims", "other_m", "no_data"])
def test_refit_leaves_what_it_does_not_cover_to_a_new_fit(case):
    """``False`` and nothing changed: a Matérn kernel, active dimensions, another number
    of inducing points, a posterior without training data."""
    _lib_or_skip()
    kw = {"matern": {"family": "matern52"}, "active_dims": {"active_dims": np.arange(4)}
          }.get(case, {})
    kern, mean, noise, x, y, zs = _problem(**kw)
    if case == "no_data":
        x, y = x[:0], y[:0]
    post = SoRPosterior.fit(kern, mean, noise, x, y, zs[0], variance="fitc")
    before = (post.z, post.r.copy(), post.alpha.copy(), post._terms())
    z = zs[1][:5] if case == "other_m" else zs[1]
    assert post.refit(z) is False
    assert post.z is before[0] and post._terms() is before[3]
    np.testing.assert_array_equal(post.r, before[1])
    np.testing.assert_array_equal(post.alpha, before[2])


def test_refit_raises_as_the_fit_on_coinciding_inducing_points():
    """With zero jitter two equal inducing points make K_ZZ singular: LinAlgError, as the
    fit's Cholesky raises it."""
    _lib_or_skip()
    kern, mean, noise, x, y, zs = _problem()
    post = SoRPosterior.fit(kern, mean, noise, x, y, zs[0], jitter=0.0)
    z = zs[1].copy()
    z[3] = z[2]
    with pytest.raises(np.linalg.LinAlgError):
        SoRPosterior.fit(kern, mean, noise, x, y, z, jitter=0.0)
    with pytest.raises(np.linalg.LinAlgError, match="positive definite K_ZZ"):
        post.refit(z)


def test_refit_survives_a_copy():
    """A deep copy has its own buffers: its refit writes there, not into the original's."""
    import copy

    _lib_or_skip()
    kern, mean, noise, x, y, zs = _problem()
    post = SoRPosterior.fit(kern, mean, noise, x, y, zs[0], variance="dtc")
    assert post.refit(zs[1])
    twin = copy.deepcopy(post)
    r_before = post.r.copy()
    assert twin.refit(zs[2])
    np.testing.assert_array_equal(post.r, r_before)
    ref = SoRPosterior.fit(kern, mean, noise, x, y, zs[2], variance="dtc")
    np.testing.assert_allclose(twin.r, ref.r, rtol=1e-12)


@pytest.mark.parametrize("variance", VARIANCES)
def test_model_moves_its_inducing_points_in_place(variance):
    """``GPyTorchResidualModel`` with ``SubsetOfRegressors``: at each new sampling time the
    same posterior object is refitted in place, and every prediction equals that of a new
    model whose first fit puts its inducing points at the same place."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("gpytorch")
    import _gp_factories as F

    from l4acados.models.gpytorch import GPyTorchResidualModel, SubsetOfRegressors

    _lib_or_skip()
    model, lik = F.make_gp("multitask", "rbf", n=40)
    gp = GPyTorchResidualModel(model, lik,
                               approximation=SubsetOfRegressors(6, variance=variance))
    rng = np.random.default_rng(4)
    zs = [rng.uniform(-2, 2, (8, 3)) for _ in range(4)]
    gp.evaluate(zs[0])
    post = gp._sor
    for z_prev, z in zip(zs, zs[1:], strict=False):
        gp.evaluate(z_prev, covariance=True)
        gp.on_new_sampling_time()  # the inducing points move along z_prev
        got = gp.evaluate(z, covariance=True)
        assert gp._sor is post
        fresh = GPyTorchResidualModel(model, lik,
                                      approximation=SubsetOfRegressors(6, variance=variance))
        fresh.redistribute_inducing_points(z_prev)
        assert fresh._sor is not post
        np.testing.assert_array_equal(fresh.inducing_points, gp.inducing_points)
        want = fresh.evaluate(z, covariance=True)
        for a, b in ((got.value, want.value), (got.jacobian, want.jacobian),
                     (got.covariance, want.covariance)):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
    with torch.no_grad():  # a hyperparameter change: a new fit, not a refit
        model.covar_module.outputscale = model.covar_module.outputscale * 1.5
    gp.evaluate(zs[0])
    assert gp._sor is not post
