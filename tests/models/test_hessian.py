"""Hessians of the residual models (``evaluate(..., hessian=True)``) against independent
references: analytic second derivatives (callables, finite differences), per-row
``torch.autograd.functional.hessian`` (PyTorch, JAX through the same function written in
torch), and for the GP both GPyTorch's own autograd through its posterior mean and
finite differences of the model's analytic Jacobian. Every model: with a feature
selector, batched == looped, shapes and the "only when asked" contract."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from l4acados.errors import ResidualShapeError, UnsupportedGPModelError
from l4acados.models import CallableResidualModel, FeatureSelector, FiniteDifferenceResidualModel
from l4acados.models._hessian import chain_hessian

torch = pytest.importorskip("torch")


# --- an analytic residual (N, 3) -> (N, 2) with its exact derivatives ---------------------------


def _g(z):
    return np.stack([np.sin(z[:, 0]) * z[:, 1] + z[:, 2] ** 3,
                     np.exp(0.3 * z[:, 1] * z[:, 2]) + np.cos(z[:, 0])], axis=1)


def _g_jac(z):
    j = np.zeros((z.shape[0], 2, 3))
    e = np.exp(0.3 * z[:, 1] * z[:, 2])
    j[:, 0, 0] = np.cos(z[:, 0]) * z[:, 1]
    j[:, 0, 1] = np.sin(z[:, 0])
    j[:, 0, 2] = 3 * z[:, 2] ** 2
    j[:, 1, 0] = -np.sin(z[:, 0])
    j[:, 1, 1] = 0.3 * z[:, 2] * e
    j[:, 1, 2] = 0.3 * z[:, 1] * e
    return j


def _g_hess(z):
    h = np.zeros((z.shape[0], 2, 3, 3))
    e = np.exp(0.3 * z[:, 1] * z[:, 2])
    h[:, 0, 0, 0] = -np.sin(z[:, 0]) * z[:, 1]
    h[:, 0, 0, 1] = h[:, 0, 1, 0] = np.cos(z[:, 0])
    h[:, 0, 2, 2] = 6 * z[:, 2]
    h[:, 1, 0, 0] = -np.cos(z[:, 0])
    h[:, 1, 1, 1] = 0.09 * z[:, 2] ** 2 * e
    h[:, 1, 2, 2] = 0.09 * z[:, 1] ** 2 * e
    h[:, 1, 1, 2] = h[:, 1, 2, 1] = 0.3 * e + 0.09 * z[:, 1] * z[:, 2] * e
    return h


def _g_torch(f):
    """The same residual in torch, one row ``(3,) -> (2,)``."""
    return torch.stack([torch.sin(f[0]) * f[1] + f[2] ** 3,
                        torch.exp(0.3 * f[1] * f[2]) + torch.cos(f[0])])


Z = np.random.default_rng(3).uniform(-1.5, 1.5, (7, 3))


def _check_batched_equals_looped(model, z, atol=1e-12):
    ev = model.evaluate(z, hessian=True)
    for k in range(z.shape[0]):
        one = model.evaluate(z[k:k + 1], hessian=True)
        np.testing.assert_allclose(one.hessian[0], ev.hessian[k], rtol=0, atol=atol)
    return ev


def test_callable_user_hessian_exact_and_only_when_asked():
    calls = []

    def hess(z):
        calls.append(z.shape)
        return _g_hess(z)

    m = CallableResidualModel(_g, _g_jac, hessian=hess, input_dim=3)
    assert m.evaluate(Z).hessian is None and not calls  # not asked: not computed
    ev = _check_batched_equals_looped(m, Z)
    np.testing.assert_array_equal(ev.hessian, _g_hess(Z))
    np.testing.assert_array_equal(ev.jacobian, _g_jac(Z))


def test_callable_without_hessian_raises_and_bad_shape_is_named():
    with pytest.raises(NotImplementedError, match="hessian=..."):
        CallableResidualModel(_g, _g_jac).evaluate(Z, hessian=True)
    bad = CallableResidualModel(_g, _g_jac, hessian=lambda z: _g_hess(z)[:, :, :2])
    with pytest.raises(ResidualShapeError, match=r"hessian expected shape \(7, 2, 3, 3\)"):
        bad.evaluate(Z, hessian=True)
    with pytest.raises(TypeError, match="hessian must be callable"):
        CallableResidualModel(_g, hessian=3)


def test_finite_difference_hessian_matches_analytic():
    m = FiniteDifferenceResidualModel(_g, input_dim=3)
    ev = _check_batched_equals_looped(m, Z, atol=1e-7)
    np.testing.assert_allclose(ev.hessian, _g_hess(Z), rtol=0, atol=1e-6)
    np.testing.assert_allclose(ev.jacobian, _g_jac(Z), rtol=0, atol=1e-8)
    np.testing.assert_allclose(ev.value, _g(Z), rtol=0, atol=0)
    assert m.evaluate(Z).hessian is None
    with pytest.raises(ValueError, match="hessian_step"):
        FiniteDifferenceResidualModel(_g, hessian_step=0.0)


@pytest.mark.parametrize("kind", ["indices", "matrix"])
def test_chain_hessian_through_selector(kind):
    rng = np.random.default_rng(0)
    sel = (FeatureSelector.from_indices([4, 0, 2], 5) if kind == "indices"
           else FeatureSelector.from_matrix(rng.standard_normal((3, 5))))
    hf = rng.standard_normal((4, 2, 3, 3))
    got = chain_hessian(sel, hf)
    s = sel.matrix
    for k in range(4):
        for i in range(2):
            np.testing.assert_allclose(got[k, i], s.T @ hf[k, i] @ s, atol=1e-13)


# --- PyTorch -----------------------------------------------------------------------------------


class _Analytic(torch.nn.Module):
    def forward(self, f):
        return torch.stack([torch.sin(f[:, 0]) * f[:, 1] + f[:, 2] ** 3,
                            torch.exp(0.3 * f[:, 1] * f[:, 2]) + torch.cos(f[:, 0])], dim=1)


def _mlp(nf=3, ng=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(nf, 16), torch.nn.Tanh(), torch.nn.Linear(16, 16),
                              torch.nn.Softplus(), torch.nn.Linear(16, ng)).double()
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float64))
    return net


def _torch_reference(net, sel, z):
    """Per row and output, ``torch.autograd.functional.hessian`` of ``z -> net(S z)``."""
    s = torch.from_numpy(sel.matrix.copy()) if sel is not None else torch.eye(z.shape[1],
                                                                        dtype=torch.float64)
    out = []
    for row in z:
        zt = torch.from_numpy(row.copy())
        ng = net(zt[None] @ s.T).shape[1]
        out.append([torch.autograd.functional.hessian(
            lambda x, i=i: net((s @ x)[None])[0, i], zt).numpy() for i in range(ng)])
    return np.array(out)


@pytest.mark.parametrize("compile_mode", ["auto", "eager"])
@pytest.mark.parametrize("with_selector", [False, True])
def test_pytorch_hessian_vs_autograd(compile_mode, with_selector):
    from l4acados.models import PyTorchResidualModel

    net = _mlp()
    sel = FeatureSelector.from_indices([3, 0, 1], 4) if with_selector else None
    nz = 4 if with_selector else 3
    m = PyTorchResidualModel(net, feature_selector=sel, compile=compile_mode,
                             input_dim=None if with_selector else 3)
    z = np.random.default_rng(1).standard_normal((6, nz))
    ev = _check_batched_equals_looped(m, z, atol=1e-11)
    np.testing.assert_allclose(ev.hessian, _torch_reference(net, sel, z), rtol=0, atol=1e-10)
    plain = m.evaluate(z)
    np.testing.assert_allclose(ev.jacobian, plain.jacobian, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ev.value, plain.value, rtol=0, atol=1e-12)
    if compile_mode == "auto":
        assert m.hessian_fallback_reason is None
        assert ("hessian", z.shape[0]) in m._graphs  # the traced Hessian served the call


def test_pytorch_hessian_analytic_module_and_parameter_update():
    from l4acados.models import PyTorchResidualModel

    m = PyTorchResidualModel(_Analytic(), input_dim=3, dtype=torch.float64)
    np.testing.assert_allclose(m.evaluate(Z, hessian=True).hessian, _g_hess(Z), atol=1e-12)
    net = _mlp()
    m = PyTorchResidualModel(net)
    z = Z[:3]
    m.evaluate(z, hessian=True)
    with torch.no_grad():  # in-place change: the traced graph must see it
        net[0].weight.mul_(0.5)
    np.testing.assert_allclose(m.evaluate(z, hessian=True).hessian,
                               _torch_reference(net, None, z), atol=1e-10)


def test_pytorch_untraceable_hessian_falls_back_with_reason(caplog):
    from l4acados.models import PyTorchResidualModel

    class Branchy(torch.nn.Module):
        def forward(self, f):
            if float(f.detach().sum()) > 1e9:  # data-dependent Python control flow
                return f
            return torch.sin(f[:, :2]) * f[:, 2:3]

    m = PyTorchResidualModel(Branchy(), input_dim=3, dtype=torch.float64)
    with caplog.at_level(logging.WARNING):
        ev = m.evaluate(Z, hessian=True)
    assert m.hessian_fallback_reason
    ref = np.zeros((7, 2, 3, 3))
    for i in range(2):
        ref[:, i, i, i] = -np.sin(Z[:, i]) * Z[:, 2]
        ref[:, i, i, 2] = ref[:, i, 2, i] = np.cos(Z[:, i])
    np.testing.assert_allclose(ev.hessian, ref, atol=1e-12)


# --- JAX ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("with_selector", [False, True])
def test_jax_hessian_vs_analytic(with_selector):
    jnp = pytest.importorskip("jax.numpy")
    from l4acados.models import JAXResidualModel

    def fun(f):
        return jnp.stack([jnp.sin(f[0]) * f[1] + f[2] ** 3,
                          jnp.exp(0.3 * f[1] * f[2]) + jnp.cos(f[0])])

    sel = FeatureSelector.from_indices([2, 0, 3], 4) if with_selector else None
    m = JAXResidualModel(fun, feature_selector=sel, input_dim=None if with_selector else 3)
    z = np.random.default_rng(2).standard_normal((5, 4 if with_selector else 3))
    ev = _check_batched_equals_looped(m, z)
    f = sel.select(z) if sel is not None else z
    np.testing.assert_allclose(ev.hessian, chain_hessian(sel, _g_hess(f)), atol=1e-12)
    np.testing.assert_allclose(ev.jacobian, m.evaluate(z).jacobian, atol=1e-13)
    if sel is not None:  # the chain rule is not the identity here
        assert np.abs(ev.hessian[:, :, 1, :]).max() == 0.0


# --- GPyTorch ----------------------------------------------------------------------------------

def _factories():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).with_name("_gp_factories.py")
    spec = importlib.util.spec_from_file_location("l4acados_tests_gp_factories_h", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _gpytorch_autograd_hessian(gp_model, lik, layout, feats, ng, h=None):
    """Hessian ``(N, ng, nf, nf)`` of GPyTorch's own posterior mean: double autograd, or
    (``h`` given: Matérn kernels, whose ``cdist`` has no second derivative in torch)
    central differences of GPyTorch's autograd gradient."""
    import gpytorch

    models = list(gp_model.models) if layout == "list" else [gp_model]

    def mean_j(x, j):
        xb = x[None]
        if layout == "list":
            return models[j](xb).mean[0]
        if layout == "batch":
            return gp_model(xb).mean[j, 0]
        if layout == "single":
            return gp_model(xb).mean[0]
        return gp_model(xb).mean[0, j]

    def grad_j(x, j):
        xt = torch.from_numpy(x.copy()).requires_grad_(True)
        return torch.autograd.grad(mean_j(xt, j), xt)[0].numpy()

    nf = feats.shape[1]
    out = np.zeros((feats.shape[0], ng, nf, nf))
    with gpytorch.settings.fast_pred_var(False), gpytorch.settings.max_cholesky_size(10**9):
        for k, row in enumerate(feats):
            for j in range(ng):
                if h is None:
                    out[k, j] = torch.autograd.functional.hessian(
                        lambda x, j=j: mean_j(x, j), torch.from_numpy(row.copy())).numpy()
                    continue
                for q in range(nf):
                    e = np.zeros(nf)
                    e[q] = h
                    out[k, j, :, q] = (grad_j(row + e, j) - grad_j(row - e, j)) / (2 * h)
    return out


@pytest.mark.parametrize("layout,kernel,ard", [
    ("multitask", "rbf", True), ("batch", "matern52", True), ("single", "matern32", True),
    ("list", "matern12", False), ("multitask", "matern32", False)])
def test_gp_mean_hessian_vs_gpytorch_autograd(layout, kernel, ard):
    from l4acados.models.gpytorch import GPyTorchResidualModel

    f = _factories()
    gp_model, lik = f.make_gp(layout, kernel, n=25, nf=3, ard=ard)
    sel = FeatureSelector.from_indices([1, 3, 0], 4)
    m = GPyTorchResidualModel(gp_model, lik, feature_selector=sel, path="fast")
    z = np.random.default_rng(4).uniform(-1.5, 1.5, (5, 4))
    ev = _check_batched_equals_looped(m, z, atol=1e-10)
    ng = ev.value.shape[1]
    fd = None if kernel == "rbf" else 1e-5
    ref = _gpytorch_autograd_hessian(gp_model, lik, layout, sel.select(z), ng, h=fd)
    scale = np.abs(ref).max()
    tol = 1e-8 if fd is None else 1e-6
    np.testing.assert_allclose(ev.hessian, chain_hessian(sel, ref), rtol=0, atol=tol * scale)
    assert m.evaluate(z).hessian is None


@pytest.mark.parametrize("kernel", ["rbf", "matern52", "matern32", "matern12"])
def test_gp_mean_hessian_vs_fd_of_analytic_jacobian(kernel):
    """Exact and subset-of-regressors GPs; the inducing points are placed away from the
    queries (Matérn 1/2 and 3/2 are not smooth on a centre)."""
    from l4acados.models.gpytorch import GPyTorchResidualModel, SubsetOfRegressors

    f = _factories()
    rng = np.random.default_rng(5)
    z = rng.uniform(-1.5, 1.5, (4, 3))
    for approx in (None, SubsetOfRegressors(num_inducing=8)):
        gp_model, lik = f.make_gp("multitask", kernel, n=30, nf=3)
        m = GPyTorchResidualModel(gp_model, lik, approximation=approx)
        if approx is not None:
            m.redistribute_inducing_points(rng.uniform(-1.5, 1.5, (12, 3)))
        ev = _check_batched_equals_looped(m, z, atol=1e-10)
        h = 1e-5
        ref = np.zeros_like(ev.hessian)
        for q in range(3):
            e = np.zeros(3)
            e[q] = h
            ref[:, :, :, q] = (m.evaluate(z + e).jacobian - m.evaluate(z - e).jacobian) / (2 * h)
        np.testing.assert_allclose(ev.hessian, ref, rtol=0, atol=1e-7)


def test_gp_active_dims_and_refit_after_data_change():
    from l4acados.models.gpytorch import GPyTorchResidualModel

    f = _factories()
    gp_model, lik = f.make_gp("batch", "rbf", n=20, nf=3, active_dims=[0, 2])
    m = GPyTorchResidualModel(gp_model, lik)
    z = np.random.default_rng(6).uniform(-1, 1, (3, 3))
    ev = m.evaluate(z, hessian=True)
    assert np.abs(ev.hessian[:, :, 1, :]).max() == 0.0
    ref = _gpytorch_autograd_hessian(gp_model, lik, "batch", z, 2)
    np.testing.assert_allclose(ev.hessian, ref, atol=1e-8 * np.abs(ref).max())
    x, y = m.training_data
    gp_model.set_train_data(torch.from_numpy(x[:12].copy()),
                            torch.from_numpy(y[:12].T.copy()), strict=False)
    ev2 = m.evaluate(z, hessian=True)
    ref2 = _gpytorch_autograd_hessian(gp_model, lik, "batch", z, 2)
    np.testing.assert_allclose(ev2.hessian, ref2, atol=1e-8 * np.abs(ref2).max())
    assert not np.allclose(ev.hessian, ev2.hessian)


def test_gp_generic_path_hessian_is_a_typed_error():
    from l4acados.models.gpytorch import GPyTorchResidualModel

    gp_model, lik = _factories().make_gp("multitask", "rbf", n=10)
    m = GPyTorchResidualModel(gp_model, lik, path="generic")
    with pytest.raises(UnsupportedGPModelError, match="fast"):
        m.evaluate(np.zeros((2, 3)), hessian=True)
