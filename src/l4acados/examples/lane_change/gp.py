r"""The GP residual of the lane change: ``ng = 4`` independent exact GPs on six features.

Data ``(Z (D, nz), Y (D, 4))`` come from :func:`.closed_loop.gp_training_data`. "Basic
data preprocessing" (paper): features and targets are standardized,

.. math::
   f = S z,\quad S = \operatorname{diag}(1/s_f)\,E,\qquad
   y = B_d\, \operatorname{diag}(s_y)\, \tilde g(f),

with :math:`E` (6 × 13) selecting :math:`(v, β, ω, δ, δ_{des}, a_x)` out of ``z = [x, u]``,
:math:`s_f` the feature standard deviations and :math:`s_y` the target standard
deviations of the data. The GPs :math:`\tilde g_j` (constant mean, ARD squared-exponential
kernel with output scale, Gaussian likelihood, one per residual state) see unit-scale
inputs and outputs; the stationary kernel makes subtracting the feature means unnecessary,
and the output scaling lives in the residual map ``B = B_d diag(s_y)`` handed to the
controller (the predictive covariance is mapped by the same ``B``). Hyperparameters by
maximizing the exact marginal likelihood (Adam), by default with a hyperprior on the
lengthscales tied to the data's extent (``lengthscale_prior``, :data:`LENGTHSCALE_PRIORS`):

.. math::
   \ell_{j,i} \sim \operatorname{Gamma}\big(a, b / r_i\big),\qquad
   r_i = \max_d f_{d,i} - \min_d f_{d,i},\qquad (a, b) = (3, 6),

i.e. :math:`\ell_{j,i}/r_i \sim \operatorname{Gamma}(3, 6)` (mode a third, mean half of the
training inputs' range :math:`r_i` in input ``i``; BoTorch's former ``SingleTaskGP`` default
for inputs normalized to the unit cube), maximized as
:math:`\log p(y \mid θ) + \sum_{j,i} \log p(\ell_{j,i})` (MAP). Why (issue 22, numbers in
:mod:`.simulate`): on data of one noise-free closed-loop run the marginal likelihood alone
is degenerate, :math:`σ_n^2 \to 0` and :math:`\ell, σ_f^2 \to \infty` together (a
near-polynomial interpolant), so the GP extrapolates confidently where the zoGPMPC loop
leaves the data. ``"range-bound"``: the hard bound :math:`\ell_{j,i} \le r_i` instead (the
alternative measured against it); ``None``: marginal likelihood alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from l4acados.examples.lane_change.model import (
    NU,
    NX,
    VehicleParameters,
    gp_input_indices,
    residual_matrix,
    vehicle_step_function,
)

__all__ = ["LENGTHSCALE_GAMMA", "LENGTHSCALE_PRIORS", "MIN_NOISE", "FittedResidualGP",
           "fit_residual_gp", "input_range", "lengthscale_log_prior",
           "linear_explained_variance", "spectral_radius"]

#: the default lower bound of the standardized likelihood noise: a numerical guard below
#: the maximum-likelihood noise of every output (see :mod:`.simulate`)
MIN_NOISE = 1e-9

#: ``(a, b)`` of the lengthscale hyperprior ``ℓ / r ~ Gamma(a, b)`` (rate ``b``; module
#: docstring)
LENGTHSCALE_GAMMA = (3.0, 6.0)
#: the choices of ``fit_residual_gp(lengthscale_prior=...)`` (module docstring)
LENGTHSCALE_PRIORS = ("range-gamma", "range-bound", None)


def input_range(F: np.ndarray) -> np.ndarray:
    """Per input: ``max - min`` of ``F (D, nf)`` over the data (1 where the input is
    constant): the span ``r`` the lengthscale prior is scaled by."""
    F = np.asarray(F, dtype=float)
    r = F.max(axis=0) - F.min(axis=0)
    return np.where(r > 1e-12, r, 1.0)


def lengthscale_log_prior(lengthscale, span, gamma: tuple[float, float] = LENGTHSCALE_GAMMA):
    r"""``Σ log p(ℓ)`` of lengthscales ``(..., nf)`` under
    :math:`\ell_i \sim \operatorname{Gamma}(a, b / r_i)` (shape ``a``, rate ``b / r_i``),
    ``span`` :math:`r` ``(nf,)``; torch tensors in, a scalar tensor out (differentiable)."""
    import torch

    a, b = gamma
    rate = b / torch.as_tensor(span, dtype=lengthscale.dtype)
    return torch.distributions.Gamma(torch.as_tensor(a, dtype=lengthscale.dtype),
                                     rate).log_prob(lengthscale).sum()


@dataclass
class FittedResidualGP:
    """A trained GP residual, ready for the controller."""

    model: object  #: l4acados GPyTorchResidualModel
    B: np.ndarray  #: (nx, 4) residual map B_d diag(s_y)
    feature_scale: np.ndarray  #: s_f (6,)
    target_scale: np.ndarray  #: s_y (4,)
    train_seconds: float
    final_loss: float
    hyperparameters: dict[str, list]
    #: r (nf,): the training inputs' range per GP input (standardized units), the span of
    #: the lengthscale prior
    input_range: np.ndarray | None = None

    def process_noise(self) -> np.ndarray:
        r"""The learned noise as the controller's process noise, ``Σ_w`` (nx, nx).

        The paper's Eq. (3): the GP's measurements are :math:`y = g + v`,
        :math:`v \sim \mathcal N(0, B_d^\dagger Σ_w B_d^{\dagger\top})`; the fitted
        likelihood noise :math:`σ^2_{n,j}` (standardized) is that :math:`v` in the targets'
        units, :math:`s_{y,j}^2 σ^2_{n,j}`, so :math:`Σ_w = B_d\,\operatorname{diag}(s_y^2
        \odot σ_n^2)\,B_d^\top` (zero outside the residual states ``(v, β, ω, δ)``).
        The controller propagates the GP's latent covariance plus this ``Σ_w``: the noise
        is counted once.
        """
        var = np.asarray(self.hyperparameters["noise"], dtype=float) * self.target_scale ** 2
        Bd = residual_matrix()
        return Bd @ np.diag(var) @ Bd.T


def fit_residual_gp(Z: np.ndarray, Y: np.ndarray, *, iterations: int = 200, lr: float = 0.1,
                    min_noise: float = MIN_NOISE, seed: int = 0,
                    feature_indices: np.ndarray | None = None,
                    mean: str = "constant",
                    lengthscale_prior: str | None = "range-gamma") -> FittedResidualGP:
    """Fit the GPs on ``Z (D, nz)``, ``Y (D, 4)``; ``min_noise`` bounds the standardized
    noise variance from below. ``feature_indices``: indices into ``z`` (default: the
    paper's six GP inputs). ``lengthscale_prior``: one of :data:`LENGTHSCALE_PRIORS`
    (module docstring)."""
    import time

    import gpytorch
    import torch

    from l4acados.models.features import FeatureSelector
    from l4acados.models.gpytorch import GPyTorchResidualModel

    Z, Y = np.asarray(Z, dtype=float), np.asarray(Y, dtype=float)
    nz, ng = NX + NU, 4
    if Z.ndim != 2 or Z.shape[1] != nz or Y.shape != (Z.shape[0], ng):
        raise ValueError(f"Z, Y: expected shapes (D, {nz}) and (D, {ng}), got {Z.shape} and "
                         f"{Y.shape}")
    if lengthscale_prior not in LENGTHSCALE_PRIORS:
        raise ValueError(f"lengthscale_prior: expected one of {LENGTHSCALE_PRIORS}, got "
                         f"{lengthscale_prior!r}")
    idx = gp_input_indices() if feature_indices is None else np.asarray(feature_indices)
    s_f = Z[:, idx].std(axis=0)
    s_f = np.where(s_f > 1e-12, s_f, 1.0)
    s_y = Y.std(axis=0)
    s_y = np.where(s_y > 1e-12, s_y, 1.0)
    S = np.zeros((idx.size, nz))
    S[np.arange(idx.size), idx] = 1.0 / s_f
    torch.manual_seed(seed)
    batch = torch.Size([ng])
    train_x = torch.as_tensor(Z @ S.T, dtype=torch.float64)
    span = input_range(Z @ S.T)
    train_y = torch.as_tensor((Y / s_y).T.copy(), dtype=torch.float64)  # (ng, D)

    class _BatchGP(gpytorch.models.ExactGP):
        def __init__(self, x, y, likelihood):
            super().__init__(x, y, likelihood)
            self.mean_module = (gpytorch.means.ConstantMean(batch_shape=batch)
                                if mean == "constant"
                                else gpytorch.means.ZeroMean(batch_shape=batch))
            bound = ({"lengthscale_constraint": gpytorch.constraints.Interval(
                1e-4, torch.as_tensor(span))} if lengthscale_prior == "range-bound" else {})
            self.covar_module = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(ard_num_dims=idx.size, batch_shape=batch, **bound),
                batch_shape=batch)

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                             self.covar_module(x))

    likelihood = gpytorch.likelihoods.GaussianLikelihood(
        batch_shape=batch, noise_constraint=gpytorch.constraints.GreaterThan(min_noise))
    xb = train_x.unsqueeze(0).expand(ng, -1, -1)
    gp = _BatchGP(xb, train_y, likelihood).double()
    likelihood.double()
    if mean == "constant":  # start at the data mean (Adam moves it by ~lr per step)
        with torch.no_grad():
            gp.mean_module.constant.copy_(train_y.mean(dim=1).reshape(
                gp.mean_module.constant.shape))
    gp.train()
    likelihood.train()
    opt = torch.optim.Adam(gp.parameters(), lr=lr)
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, gp)
    t0 = time.perf_counter()
    loss = torch.tensor(np.nan)
    for _ in range(iterations):
        opt.zero_grad()
        loss = -mll(gp(xb), train_y).sum()
        if lengthscale_prior == "range-gamma":  # the MLL is per data point: so the prior
            loss = loss - lengthscale_log_prior(
                gp.covar_module.base_kernel.lengthscale, span) / train_y.shape[1]
        loss.backward()
        opt.step()
    seconds = time.perf_counter() - t0
    gp.eval()
    likelihood.eval()
    hyper = {
        "lengthscale": gp.covar_module.base_kernel.lengthscale.detach().squeeze(1).tolist(),
        "outputscale": gp.covar_module.outputscale.detach().tolist(),
        "noise": likelihood.noise.detach().squeeze(-1).tolist(),
        "mean": (gp.mean_module.constant.detach().reshape(-1).tolist()
                 if mean == "constant" else [0.0] * ng),
    }
    model = GPyTorchResidualModel(gp, likelihood, feature_selector=FeatureSelector.from_matrix(S))
    B = residual_matrix() * s_y[None, :]
    return FittedResidualGP(model, B, s_f, s_y, seconds, float(loss.detach()), hyper, span)


def linear_explained_variance(Z: np.ndarray, Y: np.ndarray,
                              feature_indices: np.ndarray) -> np.ndarray:
    """R² (4,) of an affine least-squares fit of each target on ``Z[:, feature_indices]``.

    A diagnostic of the input set: how much of each residual a smooth function of these
    inputs can explain at all (1: all of it).
    """
    A = np.hstack([np.asarray(Z)[:, feature_indices], np.ones((Z.shape[0], 1))])
    coef, *_ = np.linalg.lstsq(A, Y, rcond=None)
    res = Y - A @ coef
    var = np.var(Y, axis=0)
    return 1.0 - np.var(res, axis=0) / np.where(var > 0, var, 1.0)


def spectral_radius(par: VehicleParameters, z: np.ndarray, dt: float,
                    fit: FittedResidualGP | None = None) -> float:
    """Spectral radius of ``∂x⁺/∂x`` at ``z = [x, u]`` (nz,) of the RK4 model of ``par``,
    plus the GP residual ``B ∂g/∂x`` when ``fit`` is given (the prediction model of the
    MPC); > 1 means the linearized prediction model is unstable there."""
    import casadi as ca

    F = vehicle_step_function(par, dt, 1)
    xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    jac = ca.Function("J", [xs, us], [ca.jacobian(F(xs, us), xs)])
    z = np.asarray(z, dtype=float).ravel()
    A = np.asarray(jac(z[:NX], z[NX:]))
    if fit is not None:
        ev = fit.model.evaluate(z[None, :], jacobian=True)
        A = A + fit.B @ ev.jacobian[0][:, :NX]
    return float(np.max(np.abs(np.linalg.eigvals(A))))
