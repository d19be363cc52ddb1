"""GPyTorchResidualModel, exact GP: agreement with GPyTorch, fast == generic, caching.

All models are float64 with hand-set hyperparameters (see ``_gp_factories.py``); GPyTorch
predictions are taken with exact Cholesky settings.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
gpytorch = pytest.importorskip("gpytorch")

import _gp_factories as F  # noqa: E402  (sibling module; pytest puts tests/models on sys.path)

from l4acados.errors import NonFiniteError, ResidualShapeError  # noqa: E402
from l4acados.models.features import FeatureSelector  # noqa: E402
from l4acados.models.gpytorch import (  # noqa: E402
    GPyTorchResidualModel,
    UnsupportedGPModelError,
)

TOL = 1e-8

CASES = [
    ("multitask", "rbf", {}),
    ("multitask", "matern12", {}),
    ("multitask", "matern32", {}),
    ("multitask", "matern52", {}),
    ("batch", "matern52", {}),
    ("batch", "rbf", {"batched_inputs": True}),
    ("single", "matern32", {"ard": False}),
    ("list", "rbf", {"scale": False}),
    ("pylist", "matern12", {"mean": "zero"}),
    ("multitask", "rbf", {"active_dims": [0, 2]}),
]
IDS = [f"{a}-{b}-{'-'.join(c) or 'default'}" for a, b, c in CASES]


def _points(n=6, nf=3, seed=3):
    return np.random.default_rng(seed).uniform(-2.2, 2.2, (n, nf))


@pytest.fixture(params=CASES, ids=IDS, scope="module")
def case(request):
    layout, kernel, kw = request.param
    return F.make_gp(layout, kernel, **kw)


def test_fast_matches_gpytorch_posterior(case):
    """Mean and latent variance == ``model(x)``; with noise == ``likelihood(model(x))``."""
    model, lik = case
    x = _points()
    for noise in (False, True):
        gp = GPyTorchResidualModel(model, lik, path="fast", include_likelihood_noise=noise)
        ev = gp.evaluate(x, jacobian=False, covariance=True)
        assert gp.path == "fast"
        mean, var = F.gpytorch_predict(model, lik, x, include_noise=noise)
        np.testing.assert_allclose(ev.value, mean, rtol=0, atol=TOL)
        np.testing.assert_allclose(np.diagonal(ev.covariance, axis1=1, axis2=2), var, rtol=0,
                                   atol=TOL)
        off = ev.covariance - np.einsum("nij,ij->nij", ev.covariance, np.eye(var.shape[1]))
        assert np.all(off == 0.0)


def test_fast_equals_generic(case):
    model, lik = case
    x = _points(seed=4)
    fast = GPyTorchResidualModel(model, lik, path="fast").evaluate(x, covariance=True)
    generic_model = GPyTorchResidualModel(model, lik, path="generic")
    generic = generic_model.evaluate(x, covariance=True)
    assert generic_model.path == "generic"
    np.testing.assert_allclose(fast.value, generic.value, rtol=0, atol=TOL)
    np.testing.assert_allclose(fast.jacobian, generic.jacobian, rtol=0, atol=TOL)
    np.testing.assert_allclose(fast.covariance, generic.covariance, rtol=0, atol=TOL)


def _central_differences(gp, z, h=1e-6):
    nz = z.shape[1]
    out = np.zeros((z.shape[0], gp.output_dim, nz))
    for j in range(nz):
        e = np.zeros(nz)
        e[j] = h
        out[:, :, j] = (gp.evaluate(z + e, jacobian=False).value
                        - gp.evaluate(z - e, jacobian=False).value) / (2 * h)
    return out


@pytest.mark.parametrize("kernel", ["rbf", "matern12", "matern32", "matern52"])
def test_mean_jacobian_matches_finite_differences(kernel):
    model, lik = F.make_gp("multitask", kernel)
    gp = GPyTorchResidualModel(model, lik)
    z = _points(seed=7)
    np.testing.assert_allclose(gp.evaluate(z).jacobian, _central_differences(gp, z),
                               rtol=1e-6, atol=1e-6)


def test_feature_selector_chain_rule():
    s = np.array([[1.0, 0.0, 0.5, 0.0], [0.0, -1.0, 0.0, 2.0], [0.3, 0.0, 0.0, 1.0]])
    model, lik = F.make_gp("multitask", "matern52")
    on_features = GPyTorchResidualModel(model, lik)
    gp = GPyTorchResidualModel(model, lik, feature_selector=FeatureSelector(s))
    assert gp.input_dim == 4
    z = np.random.default_rng(2).uniform(-1, 1, (5, 4))
    ev = gp.evaluate(z, covariance=True)
    ref = on_features.evaluate(z @ s.T, covariance=True)
    np.testing.assert_allclose(ev.value, ref.value, atol=1e-14)
    np.testing.assert_allclose(ev.jacobian, ref.jacobian @ s, atol=1e-13)
    np.testing.assert_allclose(ev.covariance, ref.covariance, atol=1e-14)
    np.testing.assert_allclose(ev.jacobian, _central_differences(gp, z), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("kernel", ["periodic", "rbf+linear"])
def test_unsupported_kernels_use_the_generic_path(kernel):
    model, lik = F.make_gp("multitask", kernel)
    gp = GPyTorchResidualModel(model, lik)
    x = _points()
    ev = gp.evaluate(x, covariance=True)
    assert gp.path == "generic"
    mean, var = F.gpytorch_predict(model, lik, x)
    np.testing.assert_allclose(ev.value, mean, atol=TOL)
    np.testing.assert_allclose(np.diagonal(ev.covariance, axis1=1, axis2=2), var, atol=TOL)
    # (the contract suite checks the generic path's Jacobian against finite differences)
    fast = GPyTorchResidualModel(model, lik, path="fast")
    for _ in range(2):  # raised again on a second call
        with pytest.raises(UnsupportedGPModelError, match="path='fast'"):
            fast.evaluate(x)


def test_a_forward_that_warps_inputs_is_detected():
    model, lik = F.make_gp("single", "rbf")
    plain_forward = type(model).forward

    class Warped(type(model)):
        def forward(self, x):
            return plain_forward(self, 2.0 * x)

    model.__class__ = Warped
    gp = GPyTorchResidualModel(model, lik)
    x = _points()
    ev = gp.evaluate(x, covariance=True)
    assert gp.path == "generic"
    mean, _ = F.gpytorch_predict(model, lik, x)
    np.testing.assert_allclose(ev.value, mean, atol=TOL)


def test_list_with_different_training_inputs_is_generic():
    m0, _ = F.make_gp("single", "rbf", seed=0)
    m1, _ = F.make_gp("single", "rbf", seed=1, n=20)
    gp = GPyTorchResidualModel([m0, m1])
    x = _points()
    ev = gp.evaluate(x, covariance=True)
    assert gp.path == "generic" and ev.value.shape == (6, 2)
    np.testing.assert_allclose(ev.value[:, :1], F.gpytorch_predict(m0, None, x)[0], atol=TOL)
    np.testing.assert_allclose(ev.value[:, 1:], F.gpytorch_predict(m1, None, x)[0], atol=TOL)
    with pytest.raises(UnsupportedGPModelError, match="other training inputs"):
        GPyTorchResidualModel([m0, m1], path="fast").evaluate(x)


def test_trained_model_and_cache_invalidation():
    model, lik = F.make_gp("batch", "rbf", n=15)
    gp = GPyTorchResidualModel(model, lik)
    x = _points()
    gp.evaluate(x, covariance=True)
    factor = gp._exact
    gp.evaluate(x, covariance=True)
    assert gp._exact is factor  # reused while nothing changes

    # a few Adam steps in train mode (in-place parameter updates)
    model.train()
    lik.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
    opt = torch.optim.Adam(model.parameters(), lr=0.05)
    for _ in range(2):
        opt.zero_grad()
        loss = -mll(model(*model.train_inputs), model.train_targets).sum()
        loss.backward()
        opt.step()
    ev = gp.evaluate(x, covariance=True)
    assert gp._exact is not factor
    mean, var = F.gpytorch_predict(model, lik, x)
    np.testing.assert_allclose(ev.value, mean, atol=TOL)
    np.testing.assert_allclose(np.diagonal(ev.covariance, axis1=1, axis2=2), var, atol=TOL)

    # a .data write (does not bump the version counter) and set_train_data
    model.covar_module.base_kernel.raw_lengthscale.data += 0.3
    np.testing.assert_allclose(gp.evaluate(x).value, F.gpytorch_predict(model, lik, x)[0],
                               atol=TOL)
    xn, yn = F.training_data(12, 3, 2, seed=9)
    model.set_train_data(torch.from_numpy(xn), torch.from_numpy(yn.T.copy()), strict=False)
    np.testing.assert_allclose(gp.evaluate(x).value, F.gpytorch_predict(model, lik, x)[0],
                               atol=TOL)
    assert gp.training_data[0].shape == (12, 3)


def test_generic_path_sees_changes_too():
    model, lik = F.make_gp("batch", "matern32")
    gp = GPyTorchResidualModel(model, lik, path="generic")
    x = _points()
    gp.evaluate(x)
    model.covar_module.outputscale = torch.tensor([2.0, 0.3], dtype=torch.float64)
    np.testing.assert_allclose(gp.evaluate(x).value, F.gpytorch_predict(model, lik, x)[0],
                               atol=TOL)


@pytest.mark.parametrize("path", ["fast", "generic"])
def test_without_training_data_gives_the_prior(path):
    model, lik = F.make_gp("multitask", "rbf", n=0)
    gp = GPyTorchResidualModel(model, lik, path=path)
    x = _points()
    ev = gp.evaluate(x, covariance=True)
    assert gp.path == path
    np.testing.assert_allclose(ev.value, np.broadcast_to(
        model.mean_module.constant.detach().numpy(), (6, 2)), atol=1e-12)
    np.testing.assert_allclose(np.diagonal(ev.covariance, axis1=1, axis2=2), np.broadcast_to(
        model.covar_module.outputscale.detach().numpy(), (6, 2)), atol=1e-12)
    np.testing.assert_allclose(ev.jacobian, 0.0, atol=1e-12)


def test_float32_model():
    model, lik = F.make_gp("multitask", "rbf")
    model.float()
    lik.float()
    gp = GPyTorchResidualModel(model, lik)
    x = _points()
    ev = gp.evaluate(x, covariance=True)
    assert gp.path == "fast" and ev.value.dtype == np.float64
    mean, _ = F.gpytorch_predict(model.double(), lik.double(), x)
    np.testing.assert_allclose(ev.value, mean, atol=1e-4)


def test_bad_inputs():
    model, lik = F.make_gp("multitask", "rbf")
    gp = GPyTorchResidualModel(model, lik)
    with pytest.raises(ResidualShapeError, match=r"expected shape \(N, 3\), got \(2, 4\)"):
        gp.evaluate(np.zeros((2, 4)))
    z = np.zeros((2, 3))
    z[1, 2] = np.nan
    with pytest.raises(NonFiniteError, match="finite"):
        gp.evaluate(z)
    with pytest.raises(ValueError, match="path"):
        GPyTorchResidualModel(model, lik, path="exact")
    with pytest.raises(TypeError, match="ExactGP"):
        GPyTorchResidualModel(torch.nn.Linear(2, 2))
    with pytest.raises(TypeError, match="feature_selector"):
        GPyTorchResidualModel(model, lik, feature_selector=[0, 1])
    sel = GPyTorchResidualModel(model, lik, feature_selector=FeatureSelector([0, 1], nz=3))
    with pytest.raises(ResidualShapeError, match="expected 3 GP input features, got 2"):
        sel.evaluate(np.zeros((2, 3)))


def test_fast_path_results_are_checked_in_one_pass_and_non_finite_ones_rejected():
    """The fast path hands out value, Jacobian and covariance as C-contiguous float64 views
    of one buffer and checks that buffer's finiteness in one pass (instead of the base
    class' per-array checks); a NaN training target (a NaN weight) must still be refused."""
    from l4acados.errors import NonFiniteError

    model, lik = F.make_gp("multitask", "rbf", n=20)
    gp = GPyTorchResidualModel(model, lik, path="fast")
    z = np.random.default_rng(0).uniform(-1, 1, (4, 3))
    ev = gp.evaluate(z, covariance=True)
    assert ev.value.shape == (4, 2) and ev.jacobian.shape == (4, 2, 3) and \
        ev.covariance.shape == (4, 2, 2)
    for a in (ev.value, ev.jacobian, ev.covariance):
        assert a.dtype == np.float64 and a.flags.c_contiguous and np.all(np.isfinite(a))
    assert gp.evaluate(z, jacobian=False).jacobian is None
    y = model.train_targets.clone()
    y[3, 0] = float("nan")
    model.set_train_data(model.train_inputs[0], y, strict=False)
    with pytest.raises(NonFiniteError, match="value"):
        gp.evaluate(z, covariance=True)


def test_fast_path_without_a_compiler_equals_the_compiled_one(case, monkeypatch):
    """``L4ACADOS_GP_NATIVE=0`` (what runs without a C compiler: numpy assembly and point
    changes) gives what the compiled path gives, through a feature selector picking the
    GP inputs out of order."""
    from l4acados.models.gp import _native

    model, lik = case

    sel = FeatureSelector.from_indices([4, 0, 2], nz=5)
    z = np.random.default_rng(8).uniform(-2, 2, (7, 5))
    out = {}
    for version in ("compiled", "numpy"):
        if version == "numpy":
            monkeypatch.setenv("L4ACADOS_GP_NATIVE", "0")
        for noise in (False, True):
            gp = GPyTorchResidualModel(model, lik, path="fast", feature_selector=sel,
                                       include_likelihood_noise=noise)
            ev = gp.evaluate(z, covariance=True)
            assert gp.path == "fast"
            if gp._exact is not None and gp._exact.n:
                plan = gp._exact.plan(gp._imap, z.shape[0])
                assert (plan.asm is False) == (version == "numpy" or
                                               _native.library() is None)
            out[version, noise] = ev
        monkeypatch.delenv("L4ACADOS_GP_NATIVE", raising=False)
    for noise in (False, True):
        a, b = out["compiled", noise], out["numpy", noise]
        for x, y in ((a.value, b.value), (a.jacobian, b.jacobian),
                     (a.covariance, b.covariance)):
            np.testing.assert_allclose(x, y, rtol=1e-13, atol=1e-14)
