"""Subset-of-regressors GP residual model: dense reference, inducing-point placement."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
gpytorch = pytest.importorskip("gpytorch")

import _gp_factories as F  # noqa: E402  (sibling module; pytest puts tests/models on sys.path)

from l4acados.models.features import FeatureSelector  # noqa: E402
from l4acados.models.gp._posterior import trajectory_points  # noqa: E402
from l4acados.models.gpytorch import (  # noqa: E402
    GPyTorchResidualModel,
    SubsetOfRegressors,
    UnsupportedGPModelError,
)


def _reference_parts(model, lik, z_ind, jitter):
    """For the dense references below, from GPyTorch's own modules: ``gram(a, b)`` (the
    kernel matrices per output), the prior means, the task noises (``task_noises + noise``)
    the outputscales, and ``K_zz`` with ``jitter · outputscale`` on its diagonal."""

    def gram(a, b):
        with torch.no_grad():
            return model.covar_module(torch.from_numpy(a), torch.from_numpy(b)).to_dense().numpy()

    with torch.no_grad():
        mean = model.mean_module.constant.numpy().reshape(-1)
        noise = (lik.task_noises + lik.noise).numpy().reshape(-1)
        scale = model.covar_module.outputscale.numpy().reshape(-1)
    kzz = gram(z_ind, z_ind) + jitter * scale[:, None, None] * np.eye(z_ind.shape[0])
    return gram, mean, noise, scale, kzz


def _dense_sor(model, lik, data, z_ind, xs, jitter):
    """Rasmussen & Williams (8.26)/(8.27) with explicit inverses, output by output, from
    GPyTorch's own kernel, mean and likelihood modules (batch-independent multitask GP;
    the task noise of a ``MultitaskGaussianLikelihood`` is ``task_noises + noise``) and the
    training data ``(x, y)`` the model holds; nothing of l4acados' kernel code.
    ``K_zz`` gets ``jitter · outputscale`` on its diagonal, as the approximation defines."""
    x, y = data

    gram, mean, noise, scale, kzz = _reference_parts(model, lik, z_ind, jitter)
    kzx, ksz = gram(z_ind, x), gram(xs, z_ind)
    means, variances = [], []
    for j in range(mean.shape[0]):
        a = noise[j] * kzz[j] + kzx[j] @ kzx[j].T
        means.append(mean[j] + ksz[j] @ np.linalg.solve(a, kzx[j] @ (y[:, j] - mean[j])))
        variances.append(noise[j] * np.einsum("nm,mn->n", ksz[j],
                                              np.linalg.solve(a, ksz[j].T)))
    return np.stack(means, 1), np.stack(variances, 1)


@pytest.mark.parametrize("kernel", ["rbf", "matern32"])
def test_sor_matches_dense_reference(kernel):
    model, lik = F.make_gp("multitask", kernel, n=40)
    gp = GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors(num_inducing=7))
    rng = np.random.default_rng(0)
    traj = np.cumsum(0.3 * rng.standard_normal((12, 3)), axis=0)
    ev = gp.evaluate(traj, covariance=True)
    np.testing.assert_allclose(gp.inducing_points, trajectory_points(traj, 7), atol=0)
    xs = rng.uniform(-2, 2, (5, 3))
    ev = gp.evaluate(xs, covariance=True)
    x = model.train_inputs[0].numpy()
    y = model.train_targets.numpy()
    mean, var = _dense_sor(model, lik, (x, y), gp.inducing_points, xs, 1e-8)
    np.testing.assert_allclose(ev.value, mean, atol=1e-8)
    np.testing.assert_allclose(np.diagonal(ev.covariance, axis1=1, axis2=2), var, atol=1e-8)
    h = 1e-6
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        fd = (gp.evaluate(xs + e).value - gp.evaluate(xs - e).value) / (2 * h)
        np.testing.assert_allclose(ev.jacobian[:, :, j], fd, rtol=1e-6, atol=1e-6)


def test_sor_with_training_inputs_as_inducing_points_has_the_exact_mean():
    model, lik = F.make_gp("batch", "matern52", n=9)
    exact = GPyTorchResidualModel(model, lik)
    gp = GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors(9, jitter=0.0))
    x_train, _ = exact.training_data
    gp.redistribute_inducing_points(x_train, space="features")
    np.testing.assert_allclose(gp.inducing_points, x_train)
    xs = np.random.default_rng(1).uniform(-2, 2, (4, 3))
    np.testing.assert_allclose(gp.evaluate(xs).value, exact.evaluate(xs).value, atol=1e-8)


def test_inducing_points_follow_the_previous_trajectory():
    model, lik = F.make_gp("multitask", "rbf", n=30)
    sel = FeatureSelector([0, 2, 4], nz=5)
    gp = GPyTorchResidualModel(model, lik, feature_selector=sel,
                               approximation=SubsetOfRegressors())
    rng = np.random.default_rng(2)
    z1, z2 = rng.standard_normal((20, 5)), rng.standard_normal((20, 5))
    gp.evaluate(z1)
    first = gp.inducing_points
    assert first.shape == (10, 3)
    np.testing.assert_allclose(first, trajectory_points(sel.select(z1), 10))
    gp.evaluate(z2)  # SQP iterations within a sampling time: the points stay
    np.testing.assert_array_equal(gp.inducing_points, first)
    gp.on_new_sampling_time()  # now along the last trajectory (z2)
    np.testing.assert_allclose(gp.inducing_points, trajectory_points(sel.select(z2), 10))
    gp.redistribute_inducing_points(z1)  # width nz: read as z
    np.testing.assert_allclose(gp.inducing_points, first)
    still = GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors(
        redistribute=False))
    still.evaluate(z1[:, :3])
    kept = still.inducing_points
    still.evaluate(z2[:, :3])
    still.on_new_sampling_time()
    np.testing.assert_array_equal(still.inducing_points, kept)


def test_trajectory_points():
    f = np.arange(10.0)[:, None] * np.array([[1.0, -1.0]])
    np.testing.assert_allclose(trajectory_points(f, 4), f[[0, 3, 6, 9]])
    np.testing.assert_allclose(trajectory_points(f[:3], 5)[:, 0], [0, 0.5, 1, 1.5, 2])
    np.testing.assert_allclose(trajectory_points(f[:1], 3), np.zeros((3, 2)))


def test_sor_errors():
    model, lik = F.make_gp("multitask", "periodic")
    with pytest.raises(UnsupportedGPModelError, match="SubsetOfRegressors"):
        GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors()).evaluate(
            np.zeros((2, 3)))
    with pytest.raises(UnsupportedGPModelError, match="fast path"):
        GPyTorchResidualModel(model, lik, path="generic", approximation=SubsetOfRegressors())
    with pytest.raises(ValueError, match="num_inducing"):
        SubsetOfRegressors(num_inducing=0)
    exact = GPyTorchResidualModel(*F.make_gp("multitask", "rbf"))
    with pytest.raises(UnsupportedGPModelError, match="approximation"):
        exact.redistribute_inducing_points(np.zeros((3, 3)))
    exact.on_new_sampling_time()  # no-op for the exact GP


def test_sor_with_online_data():
    from l4acados.models.gpytorch import OnlineLearningStrategy

    model, lik = F.make_gp("multitask", "rbf", n=15)
    gp = GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors(5),
                               data_strategy=OnlineLearningStrategy(16, seed=0))
    rng = np.random.default_rng(3)
    xs = rng.uniform(-2, 2, (4, 3))
    gp.evaluate(xs)
    for x in rng.uniform(-2, 2, (3, 3)):
        gp.process(x, F.target_function(x[None], 2)[0])
    assert gp.training_data[0].shape == (16, 3)
    ev = gp.evaluate(xs, covariance=True)
    # the data after the online updates, as the model reports them; kernel from GPyTorch
    mean, var = _dense_sor(model, lik, gp.training_data, gp.inducing_points, xs, 1e-8)
    np.testing.assert_allclose(ev.value, mean, atol=1e-8)
    np.testing.assert_allclose(np.diagonal(ev.covariance, axis1=1, axis2=2), var, atol=1e-8)


# --- the DTC predictive variance (SubsetOfRegressors(variance="dtc")) ---------------------------


def _dense_dtc(model, lik, data, z_ind, xs, jitter):
    """DTC (Quiñonero-Candela & Rasmussen 2005): the SoR mean and the variance
    ``k** - Q** + sigma_n^2 k*Z A^{-1} kZ*``, ``Q** = k*Z K_zz^{-1} kZ*``, with explicit
    solves from GPyTorch's modules (``K_zz`` with ``jitter · outputscale`` on its diagonal)."""
    mean, var_sor = _dense_sor(model, lik, data, z_ind, xs, jitter)
    gram, _, _, scale, kzz = _reference_parts(model, lik, z_ind, jitter)
    ksz = gram(xs, z_ind)
    with torch.no_grad():
        kss = model.covar_module(torch.from_numpy(xs), diag=True).numpy()  # (ng, N)
    q = np.stack([np.einsum("nm,mn->n", ksz[j], np.linalg.solve(kzz[j], ksz[j].T))
                  for j in range(scale.shape[0])], 1)
    return mean, kss.T - q + var_sor, var_sor


@pytest.mark.parametrize("kernel", ["rbf", "matern32"])
def test_dtc_variance_matches_closed_form(kernel):
    model, lik = F.make_gp("multitask", kernel, n=40)
    sor = GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors(num_inducing=7))
    dtc = GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors(
        num_inducing=7, variance="dtc"))
    rng = np.random.default_rng(0)
    traj = np.cumsum(0.3 * rng.standard_normal((12, 3)), axis=0)
    sor.evaluate(traj)
    dtc.evaluate(traj)
    np.testing.assert_array_equal(dtc.inducing_points, sor.inducing_points)
    # between, near and far (10 lengthscales and more) from the inducing points
    xs = np.concatenate([rng.uniform(-2, 2, (5, 3)), dtc.inducing_points[:2] + 1e-3,
                         np.full((1, 3), 25.0)])
    ev, ev_sor = dtc.evaluate(xs, covariance=True), sor.evaluate(xs, covariance=True)
    x, y = model.train_inputs[0].numpy(), model.train_targets.numpy()
    mean, var, var_sor = _dense_dtc(model, lik, (x, y), dtc.inducing_points, xs, 1e-8)
    got = np.diagonal(ev.covariance, axis1=1, axis2=2)
    np.testing.assert_allclose(ev.value, mean, atol=1e-8)
    np.testing.assert_allclose(got, var, atol=1e-8)
    np.testing.assert_allclose(np.diagonal(ev_sor.covariance, axis1=1, axis2=2), var_sor,
                               atol=1e-8)
    # the same mean and mean Jacobian as SoR; the covariance stays diagonal
    np.testing.assert_array_equal(ev.value, ev_sor.value)
    np.testing.assert_array_equal(ev.jacobian, ev_sor.jacobian)
    off = ev.covariance - np.einsum("nij,ij->nij", ev.covariance, np.eye(2))
    assert np.all(off == 0.0)
    # far away the DTC variance is the prior's, SoR's vanishes
    scale = model.covar_module.outputscale.detach().numpy().reshape(-1)
    np.testing.assert_allclose(got[-1], scale, rtol=1e-10)
    assert np.all(np.diagonal(ev_sor.covariance, axis1=1, axis2=2)[-1] <= 1e-9)  # min_variance
    # never below SoR's, never above the prior's
    assert np.all(got >= var_sor - 1e-12) and np.all(got <= scale + 1e-12)
    # the reference maths of the posterior object agree with the fast path
    _, _, var_ref = dtc._sor.predict_reference(xs, jacobian=False, variance=True)
    np.testing.assert_allclose(var_ref.T, got, atol=1e-10)
    # covariance with the likelihood noise: latent + task noise
    noisy = GPyTorchResidualModel(model, lik, include_likelihood_noise=True,
                                  approximation=SubsetOfRegressors(7, variance="dtc"))
    noisy.redistribute_inducing_points(dtc.inducing_points, space="features")
    with torch.no_grad():
        noise = (lik.task_noises + lik.noise).numpy().reshape(-1)
    np.testing.assert_allclose(np.diagonal(noisy.evaluate(xs, covariance=True).covariance,
                                           axis1=1, axis2=2), var + noise, atol=1e-8)


def test_sor_and_dtc_match_gpytorch_inducing_point_kernel():
    """GPyTorch's ``InducingPointKernel`` without its diagonal correction
    (``sgpr_diagonal_correction(False)``; with it, the training covariance is FITC's) is the
    degenerate kernel ``Q = k(., Z) K_ZZ^{-1} k(Z, .)``: its ``ExactGP`` predicts the SoR
    mean and variance. The DTC variance is that plus ``k** - Q**``, both from GPyTorch
    (the base kernel and the inducing-point kernel's prior diagonal)."""
    model, lik = F.make_gp("single", "rbf", n=50)
    gps = {v: GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors(
        num_inducing=8, variance=v, jitter=0.0)) for v in ("sor", "dtc")}
    rng = np.random.default_rng(4)
    traj = np.cumsum(0.4 * rng.standard_normal((15, 3)), axis=0)
    for gp in gps.values():
        gp.redistribute_inducing_points(traj, space="features")
    z_ind = gps["dtc"].inducing_points

    sgpr, lik2 = _sgpr_like(model, lik, z_ind, gpytorch.kernels.RBFKernel(ard_num_dims=3))
    xs = np.concatenate([rng.uniform(-2, 2, (6, 3)), z_ind[:2] + 0.05])
    xt = torch.from_numpy(xs)
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False), \
            gpytorch.settings.max_cholesky_size(10**6), \
            gpytorch.settings.sgpr_diagonal_correction(False):
        out = sgpr(xt)
        mu, var_sor = out.mean.numpy(), out.variance.numpy()
        kss = sgpr.base(xt, diag=True).numpy()
        qss = sgpr.covar_module(xt, diag=True).numpy()
    ev = {v: gp.evaluate(xs, covariance=True) for v, gp in gps.items()}
    for v in gps:
        np.testing.assert_allclose(ev[v].value[:, 0], mu, atol=1e-6)
    np.testing.assert_allclose(ev["sor"].covariance[:, 0, 0], var_sor, atol=1e-6)
    np.testing.assert_allclose(ev["dtc"].covariance[:, 0, 0], var_sor + kss - qss, atol=1e-6)
    assert np.all((kss - qss)[:6] > 0.1)  # away from the inducing points: a real difference


def test_dtc_with_online_data_and_moved_inducing_points():
    from l4acados.models.gpytorch import OnlineLearningStrategy

    model, lik = F.make_gp("multitask", "matern52", n=15)
    gp = GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors(5, variance="dtc"),
                               data_strategy=OnlineLearningStrategy(16, seed=0))
    rng = np.random.default_rng(3)
    xs = rng.uniform(-2, 2, (4, 3))
    gp.evaluate(xs)
    for x in rng.uniform(-2, 2, (3, 3)):
        gp.process(x, F.target_function(x[None], 2)[0])
    gp.evaluate(xs + 0.5)
    gp.on_new_sampling_time()  # inducing points along xs + 0.5 now
    ev = gp.evaluate(xs, covariance=True)
    mean, var, _ = _dense_dtc(model, lik, gp.training_data, gp.inducing_points, xs, 1e-8)
    np.testing.assert_allclose(ev.value, mean, atol=1e-8)
    np.testing.assert_allclose(np.diagonal(ev.covariance, axis1=1, axis2=2), var, atol=1e-8)


@pytest.mark.parametrize("bad", ["FITC", "dtc ", None, 1])
def test_sor_variance_option_is_validated(bad):
    with pytest.raises(ValueError, match=r"variance: expected 'sor', 'dtc' or 'fitc'"):
        SubsetOfRegressors(variance=bad)


def _dense_fitc(model, lik, data, z_ind, xs, jitter):
    """FITC (Snelson & Ghahramani 2006) with explicit solves, from GPyTorch's modules:
    ``Lambda = diag(K_XX - Q_XX) + sigma_n^2``, ``S = K_zz + K_zX Lambda^{-1} K_Xz``,
    mean ``m + k*z S^{-1} K_zX Lambda^{-1} (y - m)``, variance ``k** - Q** + k*z S^{-1} kz*``."""
    x, y = data

    gram, mean, noise, scale, kzz = _reference_parts(model, lik, z_ind, jitter)
    kzx, ksz, kxx = gram(z_ind, x), gram(xs, z_ind), gram(x, x)
    means, variances = [], []
    for j in range(mean.shape[0]):
        qxx = kzx[j].T @ np.linalg.solve(kzz[j], kzx[j])
        lam = np.diag(kxx[j] - qxx) + noise[j]
        s_mat = kzz[j] + (kzx[j] / lam) @ kzx[j].T
        means.append(mean[j] + ksz[j] @ np.linalg.solve(s_mat, kzx[j] @ ((y[:, j] - mean[j])
                                                                         / lam)))
        q = np.einsum("nm,mn->n", ksz[j], np.linalg.solve(kzz[j], ksz[j].T))
        variances.append(scale[j] - q + np.einsum("nm,mn->n", ksz[j],
                                                  np.linalg.solve(s_mat, ksz[j].T)))
    return np.stack(means, 1), np.stack(variances, 1)


@pytest.mark.parametrize("kernel", ["rbf", "matern52"])
def test_fitc_matches_closed_form_with_its_mean_jacobian_and_hessian(kernel):
    model, lik = F.make_gp("multitask", kernel, n=40)
    gp = GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors(
        num_inducing=6, variance="fitc"))
    rng = np.random.default_rng(7)
    gp.redistribute_inducing_points(np.cumsum(0.5 * rng.standard_normal((9, 3)), axis=0),
                                    space="features")
    xs = rng.uniform(-2, 2, (6, 3))
    ev = gp.evaluate(xs, covariance=True, hessian=True)
    x, y = model.train_inputs[0].numpy(), model.train_targets.numpy()
    mean, var = _dense_fitc(model, lik, (x, y), gp.inducing_points, xs, 1e-8)
    np.testing.assert_allclose(ev.value, mean, atol=1e-8)
    np.testing.assert_allclose(np.diagonal(ev.covariance, axis1=1, axis2=2), var, atol=1e-8)
    _, _, var_ref = gp._sor.predict_reference(xs, jacobian=False, variance=True)
    np.testing.assert_allclose(var_ref.T, var, atol=1e-8)
    # the FITC mean is not SoR's: the mean Jacobian and Hessian must be FITC's own
    sor = GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors(6))
    sor.redistribute_inducing_points(gp.inducing_points, space="features")
    assert np.max(np.abs(sor.evaluate(xs).value - ev.value)) > 1e-3
    h = 1e-5
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        fd = (gp.evaluate(xs + e).value - gp.evaluate(xs - e).value) / (2 * h)
        np.testing.assert_allclose(ev.jacobian[:, :, i], fd, rtol=1e-6, atol=1e-7)
        fd2 = (gp.evaluate(xs + e).jacobian - gp.evaluate(xs - e).jacobian) / (2 * h)
        np.testing.assert_allclose(ev.hessian[:, :, :, i], fd2, rtol=1e-5, atol=1e-6)


def test_fitc_matches_gpytorch_inducing_point_kernel_with_diagonal_correction():
    """GPyTorch's ``InducingPointKernel`` in eval mode with its (default) diagonal
    correction: training covariance ``Q_XX + diag(K_XX - Q_XX)``, prior variance ``k**`` at
    the test points, i.e. FITC's predictive mean and variance."""
    model, lik = F.make_gp("single", "matern32", n=50)
    gp = GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors(
        num_inducing=8, variance="fitc", jitter=0.0))
    rng = np.random.default_rng(5)
    gp.redistribute_inducing_points(np.cumsum(0.4 * rng.standard_normal((15, 3)), axis=0),
                                    space="features")
    z_ind = gp.inducing_points

    sgpr, lik2 = _sgpr_like(model, lik, z_ind,
                            gpytorch.kernels.MaternKernel(nu=1.5, ard_num_dims=3))
    xs = rng.uniform(-2, 2, (7, 3))
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False), \
            gpytorch.settings.max_cholesky_size(10**6), \
            gpytorch.settings.sgpr_diagonal_correction(True):
        out = sgpr(torch.from_numpy(xs))
        mu, var = out.mean.numpy(), out.variance.numpy()
    ev = gp.evaluate(xs, covariance=True)
    np.testing.assert_allclose(ev.value[:, 0], mu, atol=1e-6)
    np.testing.assert_allclose(ev.covariance[:, 0, 0], var, atol=1e-6)


def _sgpr_like(model, lik, z_ind, kernel):
    """GPyTorch's own inducing-point model (``InducingPointKernel`` on ``ScaleKernel(kernel)``)
    with the hyperparameters of the exact GP ``model`` / ``lik``, in eval mode (double)."""

    class SGPR(gpytorch.models.ExactGP):
        def __init__(self, x, y, likelihood):
            super().__init__(x, y, likelihood)
            self.mean_module = gpytorch.means.ConstantMean()
            self.base = gpytorch.kernels.ScaleKernel(kernel)
            self.covar_module = gpytorch.kernels.InducingPointKernel(
                self.base, inducing_points=torch.from_numpy(z_ind), likelihood=likelihood)

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                             self.covar_module(x))

    lik2 = gpytorch.likelihoods.GaussianLikelihood().double()
    sgpr = SGPR(model.train_inputs[0], model.train_targets, lik2).double()
    with torch.no_grad():
        lik2.noise = lik.noise.clone()
        sgpr.mean_module.constant.copy_(model.mean_module.constant)
        sgpr.base.outputscale = model.covar_module.outputscale.clone()
        sgpr.base.base_kernel.lengthscale = model.covar_module.base_kernel.lengthscale.clone()
    sgpr.eval()
    lik2.eval()
    return sgpr, lik2
