"""Adversarial GP checks (issue #21's hidden checks): the residual model against GPyTorch's
own posterior and against textbook equations, where earlier tests did not look.

- Matérn 1/2 at and near a kernel point (a training or an inducing input): the kernel
  ``e^{-r}`` is not smooth in ``r^2``, so the GEMM's squared distance (a few ulp of
  ``|x|^2`` off) moved ``r`` by ~1e-8 there: value and variance 1e-8 off GPyTorch at a
  training point, the Jacobian wrong by up to its own size within 1e-12 of one. Now ``r``
  comes from the differences there (``_native`` ``near_r``, ``Plan._near_matern12``).
- FITC's :math:`\\Lambda = \\max(k - Q, 0) + \\sigma^2` where ``k - Q`` rounds below zero.
- A compact sweep over kernels, means, likelihoods, layouts and feature selections.

Tolerances: 1e-12 relative where the maths is the same and well conditioned, 1e-9 on the
sweep (GPyTorch's own Cholesky against ours), stated per test otherwise.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
gpytorch = pytest.importorskip("gpytorch")

import _gp_factories as F  # noqa: E402

from l4acados.models.features import FeatureSelector  # noqa: E402
from l4acados.models.gp import _native  # noqa: E402
from l4acados.models.gp._kernels import StationaryKernel  # noqa: E402
from l4acados.models.gp._posterior import SoRPosterior, fitc_diagonal  # noqa: E402
from l4acados.models.gp._predict import InputMap  # noqa: E402
from l4acados.models.gpytorch import (  # noqa: E402
    GPyTorchResidualModel,
    OnlineLearningStrategy,
    SubsetOfRegressors,
)


def _rel(a, b):
    return float(np.max(np.abs(a - b))) / max(1.0, float(np.max(np.abs(b))))


def _matern12_direct(model, lik, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and mean Jacobian of the multitask Matérn 1/2 GP from the differences
    themselves (no squared-distance expansion): the textbook maths, (N, ng), (N, ng, nf)."""
    x = model.train_inputs[0].numpy()
    y = model.train_targets.numpy()
    ls = model.covar_module.base_kernel.lengthscale.detach().numpy().reshape(y.shape[1], -1)
    s2 = model.covar_module.outputscale.detach().numpy()
    mean = model.mean_module.constant.detach().numpy().reshape(-1)
    noise = (lik.noise + lik.task_noises).detach().numpy()
    mu, jac = np.empty((z.shape[0], y.shape[1])), np.empty((z.shape[0], y.shape[1], x.shape[1]))
    for j in range(y.shape[1]):
        dx = (x[:, None] - x[None]) / ls[j]
        k = s2[j] * np.exp(-np.sqrt((dx ** 2).sum(-1))) + noise[j] * np.eye(x.shape[0])
        alpha = np.linalg.solve(k, y[:, j] - mean[j])
        dz = (z[:, None] - x[None]) / ls[j]  # (N, n, d)
        r = np.sqrt((dz ** 2).sum(-1))
        ks = s2[j] * np.exp(-r)
        with np.errstate(divide="ignore", invalid="ignore"):
            phi = np.where(r > 0, -ks / r, 0.0)  # zero at r = 0, as GPyTorch's clamp
        mu[:, j] = mean[j] + ks @ alpha
        jac[:, j] = np.einsum("ni,nid,i->nd", phi, dz / ls[j], alpha)
    return mu, jac


@pytest.mark.parametrize("version", ["compiled", "assembly", "numpy"])
def test_matern12_at_and_near_training_points(version, monkeypatch):
    """At a training point (r = 0) and 1e-7 / 1e-4 away from one: value and variance equal
    GPyTorch's to 1e-12 (they were 1e-8 off), the Jacobian equals the textbook one from
    the differences to 1e-9 (it was off by up to its size at 1e-12, 5e-4 at 1e-7).
    ``compiled``: the whole prediction in C; ``assembly``: without scipy's BLAS entry
    points (numpy kernel, compiled assembly); ``numpy``: ``L4ACADOS_GP_NATIVE=0``."""
    if version == "numpy":
        monkeypatch.setenv("L4ACADOS_GP_NATIVE", "0")
    elif _native.library() is None:
        pytest.skip("no C compiler: only the numpy version")
    elif version == "assembly":
        monkeypatch.setitem(_native._state, "blas", None)
    model, lik = F.make_gp("multitask", "matern12", n=12, ng=2)
    x = model.train_inputs[0].numpy()
    z = np.concatenate([x[:3], x[3:5] + 1e-7, x[5:7] - 1e-4, [[0.3, -0.2, 0.1]]])
    mu_ref, var_ref = F.gpytorch_predict(model, lik, z)
    mu_direct, jac_direct = _matern12_direct(model, lik, z)
    np.testing.assert_allclose(mu_direct, mu_ref, rtol=0, atol=1e-12)  # (the reference)
    gp = GPyTorchResidualModel(model, lik, path="fast")
    for _call in ("first", "quick"):
        ev = gp.evaluate(z, covariance=True)
        plan = gp._exact._plans[z.shape[0]]
        assert gp.path == "fast" and (plan.fused is not None) == (version == "compiled")
        assert (plan.asm is not False) == (version != "numpy")
        assert _rel(ev.value, mu_ref) < 1e-12
        assert _rel(np.diagonal(ev.covariance, axis1=1, axis2=2), var_ref) < 1e-12
        assert _rel(ev.jacobian, jac_direct) < 1e-9
    # at a training point itself that point's term is zero, as in GPyTorch's value pass
    # (its distance is clamped; its autograd pass is itself ~1e-8 off there)
    np.testing.assert_allclose(ev.jacobian[:3], jac_direct[:3], rtol=0, atol=1e-12)


def test_matern12_sor_at_the_inducing_points():
    """The inducing points are placed on the first trajectory, so that trajectory's stages
    sit on them (r = 0): SoR's value, variance and Jacobian equal the textbook's (torch,
    the kernel from the differences) to 1e-12 / 1e-12 / 1e-10."""
    model, lik = F.make_gp("multitask", "matern12", n=25, ng=2)
    sel = FeatureSelector.from_indices([4, 0, 2], nz=5)
    gp = GPyTorchResidualModel(model, lik, feature_selector=sel,
                               approximation=SubsetOfRegressors(num_inducing=5))
    z = np.random.default_rng(2).uniform(-2, 2, (5, 5))
    ev = gp.evaluate(z, covariance=True)
    zi, (x, y), cf = gp.inducing_points, gp.training_data, gp._cf
    feats = torch.tensor(sel.select(z), requires_grad=True)
    for j in range(2):
        ls = torch.from_numpy(cf.kernel.lengthscale[j])
        s2 = float(cf.kernel.outputscale[j])

        def k(a, b, ls=ls, s2=s2):
            d = (a[:, None, :] - b[None, :, :]) / ls
            return s2 * torch.exp(-torch.sqrt((d ** 2).sum(-1).clamp_min(1e-300)))

        zt, xt = torch.from_numpy(zi), torch.from_numpy(x)
        kzz = k(zt, zt) + SubsetOfRegressors().jitter * s2 * torch.eye(5)
        kzx, ksz = k(zt, xt), k(feats, zt)
        a = cf.noise[j] * kzz + kzx @ kzx.T
        mu = cf.mean[j] + ksz @ torch.linalg.solve(a, kzx @ torch.from_numpy(y[:, j] - cf.mean[j]))
        var = cf.noise[j] * torch.einsum("nm,mk,nk->n", ksz, torch.linalg.inv(a), ksz)
        jac = torch.autograd.grad(mu.sum(), feats)[0].numpy()
        assert _rel(ev.value[:, j], mu.detach().numpy()) < 1e-12
        assert _rel(ev.covariance[:, j, j], var.detach().numpy()) < 1e-12
        assert _rel(ev.jacobian[:, j][:, [4, 0, 2]], jac) < 1e-10
        assert np.all(ev.jacobian[:, j][:, [1, 3]] == 0.0)


# --- FITC's clamp ---------------------------------------------------------------------------


def _fitc_problem(seed: int = 1):
    """A noise far below rounding (1e-20) and training points on the inducing points: there
    ``k - Q`` rounds to -2e-16, so only the clamp keeps ``Lambda`` positive."""
    rng = np.random.default_rng(seed)
    ng, d, m = 2, 2, 5
    kern = StationaryKernel("rbf", rng.uniform(0.7, 1.2, (ng, d)), np.array([1.0, 2.0]))
    z0, z1 = rng.uniform(-1, 1, (m, d)), rng.uniform(-1, 1, (m, d))
    x = np.concatenate([z1, rng.uniform(-2, 2, (20, d))])
    return kern, np.full(ng, 1e-20), x, np.sin(x[:, :ng]), z0, z1


def test_fitc_diagonal_clamps_a_negative_k_minus_q():
    kern, noise, x, _, _, z1 = _fitc_problem()
    lz = np.linalg.cholesky(kern.gram(z1))
    v = np.linalg.solve(lz, kern.gram(z1, x))
    assert np.min(kern.outputscale[:, None] - (v ** 2).sum(1)) < 0  # the case it is for
    lam = fitc_diagonal(kern, v, noise)
    assert np.all(lam >= noise[:, None])


def test_fitc_refit_where_k_minus_q_rounds_below_zero():
    """The compiled refit (``l4a_sor_refit``) gives finite factors and the new fit's
    prediction (to 1e-8: the system is as ill-conditioned as a noise of 1e-20 makes it)."""
    if _native.library() is None:
        pytest.skip("no C compiler: SoR refits are new fits here")
    kern, noise, x, y, z0, z1 = _fitc_problem()
    ref = SoRPosterior.fit(kern, np.zeros(2), noise, x, y, z1, variance="fitc", jitter=0.0)
    post = SoRPosterior.fit(kern, np.zeros(2), noise, x, y, z0, variance="fitc", jitter=0.0)
    assert post.refit(z1) is True
    assert np.all(np.isfinite(post.alpha)) and np.all(np.isfinite(post.lb))
    xs = np.random.default_rng(3).uniform(-1, 1, (5, 2))
    imap = InputMap.compose(2, None, None, None)
    got = post.evaluate(xs, imap, jacobian=True, covariance=True)
    want = ref.evaluate(xs, imap, jacobian=True, covariance=True)
    for a, b in zip(got, want, strict=True):
        assert np.all(np.isfinite(a)) and _rel(a, b) < 1e-8


# --- the sweep ------------------------------------------------------------------------------


def _reference(model, lik, z, sel, noise):
    """GPyTorch's mean, variance and autograd Jacobian with respect to z: (N, ng),
    (N, ng), (N, ng, nz)."""
    mu, var = F.gpytorch_predict(model, lik, sel.select(z), include_noise=noise)
    models = model if isinstance(model, list) else (
        list(model.models) if isinstance(model, gpytorch.models.IndependentModelList)
        else [model])
    zt = torch.tensor(z, requires_grad=True)
    smat = torch.from_numpy(sel.matrix.copy())
    jacs = []
    with gpytorch.settings.fast_pred_var(False), gpytorch.settings.max_cholesky_size(10**6):
        for m in models:
            f = (zt @ smat.T).to(next(m.parameters()).dtype)
            if m.train_inputs[0].dim() == 3:
                f = f.expand(m.train_inputs[0].shape[0], *f.shape)
            out = m(f).mean
            out = out[:, None] if out.dim() == 1 else out if isinstance(
                m(f), gpytorch.distributions.MultitaskMultivariateNormal) else out.T
            jacs += [torch.autograd.grad(out[:, j].sum(), zt, retain_graph=True)[0]
                     for j in range(out.shape[1])]
    return mu, var, torch.stack(jacs, 1).numpy()


SWEEP = [  # (layout, kernel, make_gp options, selector (indices, nz), expected path)
    ("multitask", "matern12", {"ard": False}, ([6, 1, 3], 7), "fast"),
    ("batch", "matern32", {"scale": False}, ([2, 0, 1], 3), "fast"),
    ("batch", "rbf", {"batched_inputs": True, "mean": "zero"}, ([4, 0, 2], 5), "fast"),
    ("list", "matern52", {}, ([1, 3, 0], 4), "fast"),
    ("single", "rbf", {"ard": False, "scale": False}, ([2, 0, 1], 4), "fast"),
    ("multitask", "rbf", {"active_dims": [2, 0]}, ([5, 1, 3], 6), "fast"),
    ("multitask", "matern12", {"active_dims": [1, 2], "ng": 4}, ([0, 4, 2], 5), "fast"),
    ("multitask", "periodic", {}, ([3, 0, 1], 4), "generic"),
    ("batch", "rbf+linear", {}, ([1, 2, 0], 3), "generic"),
]


@pytest.mark.parametrize("case", SWEEP, ids=[f"{c[0]}-{c[1]}-{i}" for i, c in enumerate(SWEEP)])
def test_sweep_agrees_with_gpytorch(case):
    """Both calls (the first and the quick one), latent and noisy variance, selectors in
    permuted order with unused inputs: 1e-9 relative on value, variance and Jacobian."""
    layout, kernel, kw, (idx, nz), path = case
    model, lik = F.make_gp(layout, kernel, n=15, **kw)
    sel = FeatureSelector.from_indices(idx, nz=nz)
    z = np.random.default_rng(4).uniform(-2.5, 2.5, (4, nz))
    for noise in (False, True):
        mu, var, jac = _reference(model, lik, z, sel, noise)
        gp = GPyTorchResidualModel(model, lik, feature_selector=sel,
                                   include_likelihood_noise=noise)
        for _call in ("first", "quick"):
            ev = gp.evaluate(z, covariance=True)
            assert gp.path == path
            assert _rel(ev.value, mu) < 1e-9
            assert _rel(np.diagonal(ev.covariance, axis1=1, axis2=2), var) < 1e-9
            assert _rel(ev.jacobian, jac) < 1e-9


def test_online_from_more_points_than_max_equals_a_fresh_model():
    """``OnlineLearningStrategy(10, "newest")`` on a model with 25 points (it shrinks first),
    40 updates through a selector: a fresh GPyTorch model on the final data predicts the
    same (1e-9)."""
    model, lik = F.make_gp("batch", "matern52", n=25)
    sel = FeatureSelector.from_indices([4, 0, 2], nz=5)
    gp = GPyTorchResidualModel(model, lik, feature_selector=sel,
                               data_strategy=OnlineLearningStrategy(10, "newest"))
    rng = np.random.default_rng(5)
    z = rng.uniform(-2, 2, (3, 5))
    for i in range(40):
        zi = rng.uniform(-2, 2, 5)
        gp.process(zi, F.target_function(sel.select(zi[None]), 2)[0])
        if i % 9 == 0:
            gp.evaluate(z, covariance=True)
    x, y = gp.training_data
    assert x.shape == (10, 3)
    fresh, flik = F.make_gp("batch", "matern52", n=25)  # the same hyperparameters
    fresh.set_train_data(torch.from_numpy(x), torch.from_numpy(y.T.copy()), strict=False)
    mu, var, jac = _reference(fresh, flik, z, sel, False)
    ev = gp.evaluate(z, covariance=True)
    assert _rel(ev.value, mu) < 1e-9
    assert _rel(np.diagonal(ev.covariance, axis1=1, axis2=2), var) < 1e-9
    assert _rel(ev.jacobian, jac) < 1e-9


# --- outputs coupled by the likelihood or the kernel (the generic path) ---------------------


def _coupled_model(kind: str):
    """Three outputs coupled by a rank-1 task noise (``"rank1"``, a from_batch_mvn model)
    or by a multitask kernel (``"lcm"``, interleaved ``MultitaskMultivariateNormal``)."""
    rng = np.random.default_rng(6)
    x = torch.from_numpy(rng.uniform(-2, 2, (15, 3)))
    y = torch.from_numpy(np.sin(x.numpy() @ rng.standard_normal((3, 3))))
    lik = gpytorch.likelihoods.MultitaskGaussianLikelihood(num_tasks=3, rank=1).double()
    lik.task_noise_covar_factor.data = torch.tensor([[0.1], [0.05], [-0.08]],
                                                    dtype=torch.float64)
    if kind == "rank1":
        model, _ = F.make_gp("multitask", "rbf", n=15, ng=3)
        model.likelihood = lik
        model.set_train_data(x, y, strict=False)
    else:
        class LCM(gpytorch.models.ExactGP):
            def __init__(self):
                super().__init__(x, y, lik)
                self.mean_module = gpytorch.means.MultitaskMean(
                    gpytorch.means.ConstantMean(), num_tasks=3)
                self.covar_module = gpytorch.kernels.MultitaskKernel(
                    gpytorch.kernels.RBFKernel(), num_tasks=3, rank=1)

            def forward(self, x):
                return gpytorch.distributions.MultitaskMultivariateNormal(
                    self.mean_module(x), self.covar_module(x))

        model = LCM().double()
    model.eval()
    lik.eval()
    return model, lik


@pytest.mark.parametrize("kind", ["rank1", "lcm"])
def test_coupled_outputs_give_gpytorch_full_output_covariance(kind):
    """The covariance of the outputs at each stage is GPyTorch's ``ng x ng`` block,
    off-diagonal entries included (it was the diagonal only: 0.002-0.01 dropped)."""
    model, lik = _coupled_model(kind)
    z = np.random.default_rng(1).uniform(-2, 2, (4, 3))
    for noise in (False, True):
        gp = GPyTorchResidualModel(model, lik, include_likelihood_noise=noise)
        ev = gp.evaluate(z, covariance=True)
        assert gp.path == "generic"
        with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
            out = model(torch.from_numpy(z))
            cov = (lik(out) if noise else out).covariance_matrix.numpy()
        blocks = np.stack([cov[3 * i:3 * i + 3, 3 * i:3 * i + 3] for i in range(4)])
        assert np.max(np.abs(blocks - np.einsum("nii->ni", blocks)[:, :, None] * np.eye(3))) \
            > 1e-3  # the case it is for
        np.testing.assert_allclose(ev.covariance, blocks, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ev.value, out.mean.numpy(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("interleaved", [True, False])
def test_task_blocks_of_both_multitask_layouts(interleaved):
    from l4acados.models.gp._structure import _task_blocks

    n, g = 4, 3
    a = torch.from_numpy(np.random.default_rng(2).standard_normal((n * g, n * g)))
    cov = a @ a.T + torch.eye(n * g, dtype=torch.float64)
    dist = gpytorch.distributions.MultitaskMultivariateNormal(
        torch.zeros(n, g, dtype=torch.float64), cov, interleaved=interleaved)
    c = cov.numpy()
    want = np.stack([c[i * g:(i + 1) * g, i * g:(i + 1) * g] if interleaved
                     else c[i::n, i::n] for i in range(n)])
    np.testing.assert_array_equal(_task_blocks(dist).numpy(), want)


# --- the closed form's probe at small output scales -----------------------------------------


def _scaled_forward_model(outputscale: float, factor: float, dtype=torch.float64):
    """A batch GP whose forward multiplies the prior covariance by ``factor`` (not the
    closed form unless ``factor == 1``), with a small output scale."""
    model, lik = F.make_gp("batch", "rbf", n=10, ng=2)
    model.covar_module.outputscale = torch.full((2,), outputscale, dtype=torch.float64)
    cls = type(model)

    class Scaled(cls):
        def forward(self, x):
            mvn = super().forward(x)
            return gpytorch.distributions.MultivariateNormal(
                mvn.mean, mvn.lazy_covariance_matrix * factor)

    model.__class__ = Scaled
    return model.to(dtype), lik.to(dtype)


def test_probe_sees_a_changed_forward_at_a_small_output_scale():
    """With an output scale of 1e-6 a forward that scales the prior covariance by 1.0001
    passed the probe (an absolute floor of 1e-9 in its tolerance) and the fast path was
    1e-4 off GPyTorch's variance: now the generic path, equal to GPyTorch."""
    model, lik = _scaled_forward_model(1e-6, 1.0001)
    z = np.random.default_rng(1).uniform(-2, 2, (4, 3))
    gp = GPyTorchResidualModel(model, lik)
    ev = gp.evaluate(z, covariance=True)
    assert gp.path == "generic"
    mu, var = F.gpytorch_predict(model, lik, z)
    assert _rel(ev.value, mu) < 1e-12
    assert _rel(np.diagonal(ev.covariance, axis1=1, axis2=2), var) < 1e-12


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_probe_keeps_the_fast_path_for_tiny_output_scales(dtype):
    """A plain model with an output scale of 1e-8 (below float32's min_variance, which
    clamps GPyTorch's ``.variance``: the noise is read from the covariances' diagonals)
    stays on the fast path."""
    model, lik = _scaled_forward_model(1e-8, 1.0, dtype)
    lik.noise = torch.full_like(lik.noise, 3e-4)  # (min_variance 1e-6 is not small to it)
    gp = GPyTorchResidualModel(model, lik)
    gp.evaluate(np.zeros((2, 3)), covariance=True)
    assert gp.path == "fast"
