r"""GP residual of the race car: data, hyperparameters, and the residual models of Table I.

The GP learns the error of the nominal model's discrete-time velocity prediction
(paper, Sec. IV-B): with :math:`B_d^\top = [0_{3\times3}\; I_3\; 0_{3\times3}]`

.. math:: y_k = B_d^{+}\big(x_{k+1} - f(x_k, u_k)\big) \in \mathbb{R}^3
   \quad\text{(Eq. 2)},\qquad
   g(z) = \mu(S z),\quad S z = (v_x, v_y, \omega, T, \delta),

with :math:`f` the controller's nominal discretized model (RK4, the MPC's steps) and
:math:`x_{k+1}` the measured (noisy) successor. Three independent GPs (a batch-independent
multitask ``ExactGP``, a constant prior mean :math:`m_j` per output (``constant_mean``;
zero: an empty GP is the nominal model), ARD squared-exponential kernels with output
scales :math:`s_j`, one noise level :math:`\sigma_{n,j}^2` per output) are fitted in GPyTorch
by maximising the exact marginal likelihood. The prior of the ``D = 0`` row,
:func:`moment_prior`, keeps :math:`m_j` and :math:`s_j + \sigma_{n,j}^2` at the residual's
mean and second moment about it, so that its one-step prediction is calibrated
(:mod:`.simulate`, "The prior").

Shapes: transitions ``X (n, 9)``, ``U (n, 3)``, ``X_next (n, 9)``; features ``(n, 5)``;
targets ``(n, 3)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from l4acados.examples.race_car.model import VELOCITY_STATES, CarParameters, rk4_function
from l4acados.models.features import FeatureSelector

__all__ = ["B_D", "FEATURE_INDICES", "GPHyperparameters", "OUTPUT_NAMES", "feature_selector",
           "fit_gp",
           "make_gp", "moment_prior", "one_step_prediction", "residual_model", "transition_targets"]

#: (nx, ng) = (9, 3): the residual acts on (v_x, v_y, ω)
B_D = np.zeros((9, 3))
B_D[list(VELOCITY_STATES), [0, 1, 2]] = 1.0
#: names of the GP outputs (the rows of B_d)
OUTPUT_NAMES = ("v_x", "v_y", "omega")
#: GP input features (v_x, v_y, ω, T, δ) as indices into z = [x (9), u (3)]
FEATURE_INDICES = (3, 4, 5, 6, 7)


def feature_selector() -> FeatureSelector:
    return FeatureSelector.from_indices(list(FEATURE_INDICES), nz=12)


def transition_targets(X: np.ndarray, U: np.ndarray, X_next: np.ndarray,
                       params: CarParameters, dt: float, num_steps: int) -> np.ndarray:
    """Residual targets ``(n, 3)`` of Eq. (2) w.r.t. the nominal model ``params``."""
    F = rk4_function(dt, num_steps, params, name="car_nominal").map(len(X))
    Fx = np.asarray(F(X.T, U.T, np.repeat(params.vector()[:, None], len(X), axis=1))).T
    return (X_next - Fx) @ np.linalg.pinv(B_D).T


@dataclass
class GPHyperparameters:
    """Fitted hyperparameters of the three GPs (per output ``j``)."""

    lengthscale: np.ndarray  #: (3, 5)
    outputscale: np.ndarray  #: (3,)
    noise: np.ndarray  #: (3,)
    mean: np.ndarray | None = None  #: (3,) constant prior mean m; None: zero mean

    def as_dict(self) -> dict[str, list]:
        out = {"lengthscale": self.lengthscale.tolist(),
               "outputscale": self.outputscale.tolist(), "noise": self.noise.tolist()}
        if self.mean is not None:
            out["mean"] = self.mean.tolist()
        return out


def _gp_class():
    import gpytorch
    import torch

    class BatchIndependentGP(gpytorch.models.ExactGP):
        """``ng`` independent GPs with their own hyperparameters, one multitask output."""

        def __init__(self, x, y, likelihood, ng: int, nf: int, constant_mean: bool = True):
            super().__init__(x, y, likelihood)
            batch = torch.Size([ng])
            self.mean_module = (gpytorch.means.ConstantMean(batch_shape=batch) if constant_mean
                                else gpytorch.means.ZeroMean(batch_shape=batch))
            self.covar_module = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(batch_shape=batch, ard_num_dims=nf),
                batch_shape=batch)

        def forward(self, x):
            mvn = gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                            self.covar_module(x))
            return gpytorch.distributions.MultitaskMultivariateNormal.from_batch_mvn(mvn)

    return BatchIndependentGP


def _likelihood(ng: int):
    import gpytorch

    # the velocity noise is ~1e-4 (m/s)^2 per step: below GPyTorch's default noise bound
    return gpytorch.likelihoods.MultitaskGaussianLikelihood(
        num_tasks=ng, rank=0, has_global_noise=False,
        noise_constraint=gpytorch.constraints.GreaterThan(1e-8))


def make_gp(features: np.ndarray | None, targets: np.ndarray | None,
            hyper: GPHyperparameters):
    """``(gp_model, likelihood)`` in float64 with ``hyper``; ``features=None``: no data
    (the prior, :math:`D = 0`)."""
    import torch

    ng, nf = hyper.lengthscale.shape
    lik = _likelihood(ng)
    x = None if features is None else torch.as_tensor(features, dtype=torch.float64)
    y = None if targets is None else torch.as_tensor(targets, dtype=torch.float64)
    model = _gp_class()(x, y, lik, ng, nf, constant_mean=hyper.mean is not None).double()
    lik.double()
    if hyper.mean is not None:
        model.mean_module.constant.data = torch.as_tensor(
            hyper.mean, dtype=torch.float64).reshape(model.mean_module.constant.shape)
    model.covar_module.base_kernel.lengthscale = torch.as_tensor(
        hyper.lengthscale[:, None, :], dtype=torch.float64)
    model.covar_module.outputscale = torch.as_tensor(hyper.outputscale, dtype=torch.float64)
    lik.task_noises = torch.as_tensor(hyper.noise, dtype=torch.float64)
    model.eval()
    lik.eval()
    return model, lik


def fit_gp(features: np.ndarray, targets: np.ndarray, *, iterations: int = 150,
           lr: float = 0.05, max_points: int = 500, seed: int = 0,
           constant_mean: bool = True, noise: np.ndarray | None = None
           ) -> GPHyperparameters:
    """Maximise the exact marginal likelihood (Adam) on at most ``max_points`` random
    transitions; returns the hyperparameters. ``constant_mean``: fit a constant prior
    mean per output with the others (module docstring), else a zero mean. ``noise (3,)``:
    the likelihood noise, fixed (not fitted); ``None``: fitted."""
    import gpytorch
    import torch

    rng = np.random.default_rng(seed)
    n = len(features)
    idx = rng.choice(n, size=min(n, max_points), replace=False)
    x = torch.as_tensor(features[idx], dtype=torch.float64)
    y = torch.as_tensor(targets[idx], dtype=torch.float64)
    ng, nf = y.shape[1], x.shape[1]
    lik = _likelihood(ng).double()
    model = _gp_class()(x, y, lik, ng, nf, constant_mean=constant_mean).double()
    if constant_mean:
        model.mean_module.constant.data = torch.as_tensor(
            targets[idx].mean(axis=0), dtype=torch.float64).reshape(
            model.mean_module.constant.shape)
    std_x = np.maximum(features[idx].std(axis=0), 1e-3)
    var_y = np.maximum(targets[idx].var(axis=0), 1e-8)
    model.covar_module.base_kernel.lengthscale = torch.as_tensor(
        np.tile(std_x, (ng, 1))[:, None, :], dtype=torch.float64)
    model.covar_module.outputscale = torch.as_tensor(var_y, dtype=torch.float64)
    lik.task_noises = torch.as_tensor(0.1 * var_y if noise is None else noise,
                                      dtype=torch.float64)
    if noise is not None:
        lik.raw_task_noises.requires_grad_(False)
    model.train()
    lik.train()
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
    # GPyTorch switches to CG with random probe vectors beyond 800 points: seed them, in a
    # forked generator so the caller's torch random state is left as it was
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for _ in range(iterations):
            opt.zero_grad()
            loss = -mll(model(x), y)
            loss.backward()
            opt.step()
    model.eval()
    return GPHyperparameters(
        lengthscale=model.covar_module.base_kernel.lengthscale.detach().numpy()[:, 0, :].copy(),
        outputscale=model.covar_module.outputscale.detach().numpy().copy(),
        noise=lik.task_noises.detach().numpy().copy(),
        mean=model.mean_module.constant.detach().numpy().reshape(ng).copy()
        if constant_mean else None)


def moment_prior(hyper: GPHyperparameters, targets: np.ndarray) -> GPHyperparameters:
    r"""The prior (``D = 0``) matched to the first two moments of the residual ``targets
    (n, 3)``: a GP without data predicts :math:`y_j \sim \mathcal N(m_j, s_j + \sigma_{n,j}^2)`
    everywhere, so with

    .. math:: m_j = \bar y_j,\qquad s_j = \overline{(y_j - m_j)^2} - \sigma_{n,j}^2

    (zero-mean ``hyper``: :math:`m_j = 0`, :math:`s_j = \overline{y_j^2} - \sigma_{n,j}^2`)
    its predictive distribution has the residual's mean and second moment. Lengthscales
    and noise are ``hyper``'s (without data the lengthscales do not enter the prediction).
    :math:`s_j` is kept at least 1 % of the second moment."""
    y = np.asarray(targets, dtype=float)
    mean = y.mean(axis=0) if hyper.mean is not None else np.zeros(y.shape[1])
    second = np.mean((y - mean) ** 2, axis=0)
    scale = np.maximum(second - hyper.noise, 0.01 * second)
    return GPHyperparameters(lengthscale=hyper.lengthscale.copy(), outputscale=scale,
                             noise=hyper.noise.copy(),
                             mean=None if hyper.mean is None else mean)


def residual_model(hyper: GPHyperparameters, features: np.ndarray | None = None,
                   targets: np.ndarray | None = None, *, inducing: int | None = None,
                   online: int | None = None, seed: int = 0, threads: int | None = 1,
                   inducing_variance: Literal["fitc", "dtc", "sor"] = "fitc"):
    """The ``GPyTorchResidualModel`` of a Table I row: exact GP on ``(features, targets)``
    (``None``: no data), with ``inducing`` subset-of-regressors points (predictive
    variance ``inducing_variance``: :class:`~l4acados.models.gpytorch.SubsetOfRegressors`),
    or an online GP adding every new transition and replacing random points beyond
    ``online``.
    ``threads``: BLAS threads inside every model call (1: the paper's CPU-T1)."""
    from l4acados.models.gpytorch import (
        GPyTorchResidualModel,
        OnlineLearningStrategy,
        SubsetOfRegressors,
    )

    model, lik = make_gp(features, targets, hyper)
    kw = {}
    if inducing is not None:
        kw["approximation"] = SubsetOfRegressors(num_inducing=int(inducing),
                                                 variance=inducing_variance)
    if online is not None:
        kw["data_strategy"] = OnlineLearningStrategy(int(online), "random", seed=seed)
    # the GPyTorch model is changed only through l4acados (the online row's process): no
    # test for changes made behind its back at every call (bit for bit the same answers)
    return GPyTorchResidualModel(model, lik, feature_selector=feature_selector(),
                                 threads=threads, watch_changes=False, **kw)


def one_step_prediction(model, z: np.ndarray, twin=None) -> tuple[np.ndarray, np.ndarray]:
    """The residual model's prediction of ``y`` at ``z (n, 12)``: latent mean ``(n, 3)``
    and variance ``(n, 3)`` (add the process noise for the variance of ``y``).

    An exact GP is evaluated as it is (no side effects). A subset-of-regressors model
    moves its inducing points along the *last evaluated* trajectory, so it is not
    evaluated itself: ``twin``, the same model built once more on the same data, gets
    its inducing points (placing ``M`` points along ``M`` points returns them) and
    predicts instead.
    """
    z = np.atleast_2d(np.asarray(z, dtype=float))
    inducing = model.inducing_points
    if inducing is not None:
        if twin is None:
            raise ValueError("one_step_prediction: a subset-of-regressors model needs a "
                             "twin (the same residual_model(..., inducing=M) once more)")
        twin.redistribute_inducing_points(inducing, space="features")
        model = twin
    ev = model.evaluate(z, jacobian=False, covariance=True)
    return ev.value.copy(), np.diagonal(ev.covariance, axis1=1, axis2=2).copy()
