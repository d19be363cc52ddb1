"""Closed loop with a GPyTorch residual (models issue, "closed-loop test").

The controller's cart-pole model has a pole of 0.1 kg, the true one 0.6 kg. A GP trained
with GPyTorch on transitions of the true system (targets ``y = B⁺(x⁺ − F(x, u))``, Eq. 2,
on the velocity states) is the residual of a :class:`ResidualLearningMPC`; its closed-loop
tracking cost must be strictly lower than the nominal controller's.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
gpytorch = pytest.importorskip("gpytorch")

from l4acados import ResidualLearningMPC  # noqa: E402
from l4acados.examples.pendulum.model import (  # noqa: E402
    CartPoleParameters,
    cartpole_ocp,
    cartpole_rk4,
    cartpole_rk4_batch,
)
from l4acados.models import FeatureSelector  # noqa: E402
from l4acados.models.gpytorch import GPyTorchResidualModel, residual_targets  # noqa: E402

NOMINAL = CartPoleParameters(pole_mass=0.1)
TRUE = CartPoleParameters(pole_mass=0.6)
DT = 0.05
B_D = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])  # residual on (v, ω)
FEATURES = [1, 2, 3, 4]  # (θ, v, ω, F)
Q = np.diag([2e3, 2e3, 1e-2, 1e-2])


class IndependentGP(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood):
        super().__init__(x, y, likelihood)
        batch = torch.Size([2])
        self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(batch_shape=batch, ard_num_dims=len(FEATURES)),
            batch_shape=batch)

    def forward(self, x):
        mvn = gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))
        return gpytorch.distributions.MultitaskMultivariateNormal.from_batch_mvn(mvn)


def training_data(n=300, seed=0):
    """Random states and inputs around the operating region, one true step each."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-1.0, -0.6, -4.0, -5.0], [1.0, 0.6, 4.0, 5.0], size=(n, 4))
    U = rng.uniform(-40.0, 40.0, size=(n, 1))
    x_next = cartpole_rk4_batch(X, U, DT, TRUE)
    y = residual_targets(x_next, cartpole_rk4_batch(X, U, DT, NOMINAL), B_D)
    return np.hstack([X, U]), y


def fit_gp(z, y):
    x = torch.as_tensor(z[:, FEATURES], dtype=torch.float64)
    t = torch.as_tensor(y, dtype=torch.float64)
    lik = gpytorch.likelihoods.MultitaskGaussianLikelihood(
        num_tasks=2, rank=0, has_global_noise=False,
        noise_constraint=gpytorch.constraints.GreaterThan(1e-10)).double()
    gp = IndependentGP(x, t, lik).double()
    # data-informed initial hyperparameters, then a short marginal-likelihood fit
    gp.covar_module.base_kernel.lengthscale = x.std(0).repeat(2, 1, 1)
    gp.covar_module.outputscale = t.var(0)
    lik.task_noises = 1e-4 * t.var(0)
    gp.train()
    lik.train()
    opt = torch.optim.Adam(gp.parameters(), lr=0.05)
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, gp)
    for _ in range(60):
        opt.zero_grad()
        (-mll(gp(x), t)).backward()
        opt.step()
    gp.eval()
    lik.eval()
    return gp, lik


def closed_loop_cost(mpc, steps=40):
    x = np.array([0.0, np.pi / 6, 0.0, 0.0])
    cost = 0.0
    for _ in range(steps):
        u = mpc.solve_for_x0(x)
        x = cartpole_rk4(x, u, DT, TRUE)
        cost += float(x @ Q @ x)
    return cost / steps


def test_gp_residual_beats_the_nominal_model_in_closed_loop():
    z, y = training_data()
    gp, lik = fit_gp(z, y)
    model = GPyTorchResidualModel(gp, lik, feature_selector=FeatureSelector.from_indices(
        FEATURES, nz=5))
    # the GP really learned the residual on fresh points
    z_test, y_test = training_data(n=50, seed=1)
    err = model.evaluate(z_test).value - y_test
    assert model.path == "fast"
    assert np.sqrt(np.mean(err**2)) < 0.2 * np.sqrt(np.mean(y_test**2))

    def ocp():
        return cartpole_ocp(NOMINAL, nlp_solver_type="SQP_RTI", name="cartpole_gp_loop")

    nominal = ResidualLearningMPC(ocp())
    learned = ResidualLearningMPC(ocp(), B_D, model)
    exact = ResidualLearningMPC(cartpole_ocp(TRUE, nlp_solver_type="SQP_RTI",
                                             name="cartpole_gp_loop"))
    c_nom, c_gp, c_exact = (closed_loop_cost(m) for m in (nominal, learned, exact))
    print(f"closed-loop cost: nominal {c_nom:.2f}, GP {c_gp:.2f}, exact {c_exact:.2f}")
    assert c_gp < c_nom
    # and most of the gap to the exact model is closed
    assert c_gp - c_exact < 0.5 * (c_nom - c_exact)
