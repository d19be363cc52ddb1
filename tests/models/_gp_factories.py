"""Small float64 GPyTorch models for the GP tests, and their entries in the contract suite.

``GP_FACTORIES`` is picked up by ``conftest.py`` (loaded by path). The builders are shared
with ``test_gpytorch*.py``, which load this file by path too. Hyperparameters are set by
hand from a numpy RNG (no training loop, no global torch RNG), so everything is
deterministic and fast.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest


def load_this_module():
    """This file as a module, for test files (they do not import conftest)."""
    path = Path(__file__)
    spec = importlib.util.spec_from_file_location("l4acados_tests_gp_factories", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def target_function(x: np.ndarray, ng: int) -> np.ndarray:
    """Smooth ``(n, nf) -> (n, ng)`` to learn."""
    cols = [np.sin(x[:, 0] + j) * np.cos(0.5 * x[:, -1]) + 0.3 * j * x[:, min(j, x.shape[1] - 1)]
            for j in range(ng)]
    return np.stack(cols, axis=1)


def training_data(n: int, nf: int, ng: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2.0, 2.0, (n, nf))
    return x, target_function(x, ng) + 0.05 * rng.standard_normal((n, ng))


def _base_kernel(kernel: str, batch, d: int, ard: bool, active_dims=None):
    import gpytorch

    kw = {"batch_shape": batch, "ard_num_dims": d if ard else None}
    if active_dims is not None:
        kw["active_dims"] = active_dims
    if kernel == "rbf":
        return gpytorch.kernels.RBFKernel(**kw)
    if kernel.startswith("matern"):
        return gpytorch.kernels.MaternKernel(nu={"matern12": 0.5, "matern32": 1.5,
                                                 "matern52": 2.5}[kernel], **kw)
    if kernel == "periodic":
        return gpytorch.kernels.PeriodicKernel(batch_shape=batch)
    if kernel == "rbf+linear":
        return (gpytorch.kernels.RBFKernel(**kw)
                + gpytorch.kernels.LinearKernel(batch_shape=batch))
    raise ValueError(kernel)


def make_gp(layout: str = "multitask", kernel: str = "rbf", *, n: int = 30, nf: int = 3,
            ng: int = 2, seed: int = 0, ard: bool = True, scale: bool = True,
            mean: str = "constant", active_dims=None, batched_inputs: bool = False):
    """``(gp_model, likelihood)`` of ``ng`` independent GPs with hand-set hyperparameters.

    ``layout``: ``multitask`` (batch-independent multitask ExactGP +
    MultitaskGaussianLikelihood), ``batch`` (batched GaussianLikelihood), ``single``
    (``ng = 1``), ``list`` (IndependentModelList), ``pylist`` (a python list of ExactGP).
    ``n = 0`` builds GPs without training data.
    """
    torch = pytest.importorskip("torch")
    gpytorch = pytest.importorskip("gpytorch")
    rng = np.random.default_rng(seed + 100)
    if layout == "single":
        ng = 1
    x_np, y_np = training_data(n, nf, ng, seed)
    x = torch.from_numpy(x_np) if n else None
    y = torch.from_numpy(y_np) if n else None
    d = nf if active_dims is None else len(active_dims)

    def mean_module(batch):
        if mean == "zero":
            return gpytorch.means.ZeroMean(batch_shape=batch)
        return gpytorch.means.ConstantMean(batch_shape=batch)

    def covar_module(batch):
        base = _base_kernel(kernel, batch, d, ard, active_dims)
        return gpytorch.kernels.ScaleKernel(base, batch_shape=batch) if scale else base

    class Multitask(gpytorch.models.ExactGP):
        def __init__(self, x, y, lik):
            super().__init__(x, y, lik)
            self.mean_module = mean_module(torch.Size([ng]))
            self.covar_module = covar_module(torch.Size([ng]))

        def forward(self, x):
            mvn = gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                            self.covar_module(x))
            return gpytorch.distributions.MultitaskMultivariateNormal.from_batch_mvn(mvn)

    class Batched(gpytorch.models.ExactGP):
        def __init__(self, x, y, lik, batch):
            super().__init__(x, y, lik)
            self.mean_module = mean_module(batch)
            self.covar_module = covar_module(batch)

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                             self.covar_module(x))

    if layout == "multitask":
        lik = gpytorch.likelihoods.MultitaskGaussianLikelihood(num_tasks=ng)
        model = Multitask(x, y, lik)
    elif layout == "batch":
        lik = gpytorch.likelihoods.GaussianLikelihood(batch_shape=torch.Size([ng]))
        xb = x.expand(ng, *x.shape) if (batched_inputs and x is not None) else x
        model = Batched(xb, None if y is None else y.T.contiguous(), lik, torch.Size([ng]))
    elif layout == "single":
        lik = gpytorch.likelihoods.GaussianLikelihood()
        model = Batched(x, None if y is None else y[:, 0].contiguous(), lik, torch.Size())
    elif layout in ("list", "pylist"):
        models = []
        for j in range(ng):
            lj = gpytorch.likelihoods.GaussianLikelihood()
            models.append(Batched(x, None if y is None else y[:, j].contiguous(), lj,
                                  torch.Size()))
        model = (gpytorch.models.IndependentModelList(*models) if layout == "list"
                 else models)
        lik = (gpytorch.likelihoods.LikelihoodList(*[m.likelihood for m in models])
               if layout == "list" else None)
    else:
        raise ValueError(layout)
    model = [m.double() for m in model] if isinstance(model, list) else model.double()
    if lik is not None:
        lik.double()
    set_hyperparameters(model, lik, rng, ng, d)
    for m in (model if isinstance(model, list) else [model]):
        m.eval()
    if lik is not None:
        lik.eval()
    return model, lik


def set_hyperparameters(model, lik, rng: np.random.Generator, ng: int, d: int) -> None:
    """Lengthscales in [0.8, 1.6], output scales in [0.5, 1.5], noise ~1e-2, means ~0.1."""
    import gpytorch
    import torch

    modules = model if isinstance(model, list) else [model]
    for mod in modules:
        for sub in mod.modules():
            if isinstance(sub, gpytorch.kernels.ScaleKernel):
                shape = sub.outputscale.shape
                sub.outputscale = torch.from_numpy(rng.uniform(0.5, 1.5, shape))
            if hasattr(sub, "has_lengthscale") and sub.has_lengthscale:
                shape = sub.lengthscale.shape
                sub.lengthscale = torch.from_numpy(rng.uniform(0.8, 1.6, shape))
            if isinstance(sub, gpytorch.kernels.PeriodicKernel):
                sub.period_length = torch.full(sub.period_length.shape, 2.5, dtype=torch.float64)
            if isinstance(sub, gpytorch.means.ConstantMean):
                shape = sub.constant.shape
                sub.constant.data = torch.from_numpy(rng.uniform(-0.2, 0.2, shape))
            if isinstance(sub, gpytorch.likelihoods.MultitaskGaussianLikelihood):
                sub.noise = torch.tensor([0.004], dtype=torch.float64)
                sub.task_noises = torch.from_numpy(rng.uniform(0.005, 0.02, ng))
            elif isinstance(sub, gpytorch.likelihoods.GaussianLikelihood):
                shape = sub.noise.shape
                sub.noise = torch.from_numpy(rng.uniform(0.005, 0.02, shape))


# --- contract-suite entries ---------------------------------------------------------------------


def _factory(layout, kernel, *, selector=None, nz=3, nf=3, **kw):
    def factory():
        from l4acados.models.features import FeatureSelector
        from l4acados.models.gpytorch import GPyTorchResidualModel

        ng = 1 if layout == "single" else 2
        model, lik = make_gp(layout, kernel, nf=nf, ng=ng, **{k: v for k, v in kw.items()
                                                               if k in ("n", "ard", "scale")})
        sel = None if selector is None else FeatureSelector(selector, nz=nz)
        opts = {k: v for k, v in kw.items() if k in ("path", "approximation", "data_strategy")}
        gp = GPyTorchResidualModel(model, lik, feature_selector=sel, **opts)
        return gp, nz, ng, True

    return factory


def _sor_factory():
    from l4acados.models.gpytorch import SubsetOfRegressors

    return _factory("multitask", "matern52", approximation=SubsetOfRegressors(num_inducing=6))()


def _online_factory():
    from l4acados.models.gpytorch import OnlineLearningStrategy

    def build():
        gp, nz, ng, cov = _factory("batch", "rbf", n=12,
                                   data_strategy=OnlineLearningStrategy(10, seed=0))()
        rng = np.random.default_rng(5)
        for _ in range(4):
            z = rng.uniform(-1, 1, nz)
            gp.process(z, target_function(z[None], ng)[0])
        return gp, nz, ng, cov

    return build()


GP_FACTORIES = [
    ("gpytorch-multitask-rbf-fast", _factory("multitask", "rbf", path="fast")),
    ("gpytorch-batch-matern52-generic", _factory("batch", "matern52", path="generic")),
    ("gpytorch-list-matern32-indices", _factory("list", "matern32", selector=[3, 0, 1], nz=4)),
    ("gpytorch-single-rbf-iso", _factory("single", "rbf", ard=False, scale=False)),
    ("gpytorch-periodic-auto", _factory("multitask", "periodic")),
    ("gpytorch-sor-matern52", _sor_factory),
    ("gpytorch-online-rbf", _online_factory),
]


def gpytorch_predict(model, lik, x: np.ndarray, *, include_noise: bool = False
                     ) -> tuple[np.ndarray, np.ndarray]:
    """GPyTorch's own exact posterior mean and variance ``(N, ng)`` (``likelihood(model(x))``
    with ``include_noise``), under exact Cholesky settings."""
    import gpytorch
    import torch

    models = model if isinstance(model, list) else (
        list(model.models) if isinstance(model, gpytorch.models.IndependentModelList)
        else [model])
    liks = ([m.likelihood for m in models] if lik is None else
            list(lik.likelihoods) if isinstance(lik, gpytorch.likelihoods.LikelihoodList)
            else [lik])
    means, variances = [], []
    with (torch.no_grad(), gpytorch.settings.fast_pred_var(False),
          gpytorch.settings.skip_posterior_variances(False),
          gpytorch.settings.max_cholesky_size(10**6)):
        for m, lk in zip(models, liks, strict=True):
            m.eval()
            lk.eval()
            xt = torch.from_numpy(x)
            if m.train_inputs is not None and m.train_inputs[0].dim() == 3:
                xt = xt.expand(m.train_inputs[0].shape[0], *xt.shape)
            out = m(xt)
            dist = lk(out) if include_noise else out
            mu, var = out.mean, dist.variance
            if mu.dim() == 1:
                mu, var = mu[:, None], var[:, None]
            elif not isinstance(out, gpytorch.distributions.MultitaskMultivariateNormal):
                mu, var = mu.T, var.T
            means.append(mu.numpy())
            variances.append(var.numpy())
    return np.concatenate(means, axis=1), np.concatenate(variances, axis=1)
