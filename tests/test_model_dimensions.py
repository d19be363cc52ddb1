"""Model widths are checked when a controller is made, before anything is built:
``z = [x, u]`` (``nz = nx + nu``) against the model's input (or its feature selector's),
its output against ``B`` (``ng`` columns); the errors name the widths and
``feature_selector``."""

from __future__ import annotations

import numpy as np
import pytest

from l4acados import ResidualLearningMPC
from l4acados.errors import ResidualShapeError
from l4acados.examples.pendulum.model import cartpole_ocp
from l4acados.models import CallableResidualModel, FeatureSelector
from l4acados.models.base import check_model_dimensions

NZ, NG = 5, 4  # cart-pole: nx = 4, nu = 1; B = I


def _net(n_in: int, n_out: int):
    torch = pytest.importorskip("torch")
    return torch.nn.Sequential(torch.nn.Linear(n_in, 8), torch.nn.Tanh(),
                               torch.nn.Linear(8, n_out)).double()


def test_torch_net_of_the_wrong_input_width_fails_at_construction(tmp_path):
    from l4acados.models import PyTorchResidualModel

    g = PyTorchResidualModel(_net(3, NG))
    with pytest.raises(ResidualShapeError) as info:
        ResidualLearningMPC(cartpole_ocp(), np.eye(4), g, cache_dir=tmp_path)
    msg = str(info.value)
    for part in ("expects 3 input features", "z = [x, u]", "nz = nx + nu = 5",
                 "feature_selector", "FeatureSelector.from_indices"):
        assert part in msg, msg
    assert not (tmp_path / "solvers").exists()  # raised before any build


def test_torch_net_behind_a_selector_of_the_wrong_width():
    from l4acados.models import PyTorchResidualModel

    g = PyTorchResidualModel(_net(3, NG), feature_selector=FeatureSelector.from_indices(
        [0, 1], nz=NZ))
    with pytest.raises(ResidualShapeError, match=r"expects 3 input features.*feature_selector "
                                                 r"hands it nf = 2"):
        check_model_dimensions(g, NZ, NG)
    ok = PyTorchResidualModel(_net(3, NG), feature_selector=FeatureSelector.from_indices(
        [0, 1, 4], nz=NZ))
    check_model_dimensions(ok, NZ, NG)


def test_torch_net_output_width_against_B():
    from l4acados.models import PyTorchResidualModel

    g = PyTorchResidualModel(_net(NZ, 2))
    with pytest.raises(ResidualShapeError, match=r"returns 2 outputs.*B has ng = 4 columns"):
        check_model_dimensions(g, NZ, NG)
    check_model_dimensions(g, NZ, 2)


def test_selector_built_for_another_z():
    from l4acados.models import PyTorchResidualModel

    g = PyTorchResidualModel(_net(2, NG), feature_selector=FeatureSelector.from_indices(
        [0, 1], nz=6))
    with pytest.raises(ResidualShapeError, match=r"feature_selector expects z of width 6.*"
                                                 r"z = \[x, u\] has nz = nx \+ nu = 5.*nz=5"):
        check_model_dimensions(g, NZ, NG)


def test_gp_without_feature_selector_fails_at_construction(tmp_path):
    torch = pytest.importorskip("torch")
    gpytorch = pytest.importorskip("gpytorch")
    from l4acados.models import GPyTorchResidualModel

    class GP(gpytorch.models.ExactGP):
        def __init__(self, x, y, lik):
            super().__init__(x, y, lik)
            self.mean_module = gpytorch.means.ZeroMean()
            self.covar_module = gpytorch.kernels.RBFKernel()

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                             self.covar_module(x))

    x = torch.randn(20, 3, dtype=torch.float64)
    lik = gpytorch.likelihoods.GaussianLikelihood().double()
    gp = GP(x, torch.zeros(20, dtype=torch.float64), lik).double().eval()
    g = GPyTorchResidualModel(gp, lik)
    with pytest.raises(ResidualShapeError) as info:
        ResidualLearningMPC(cartpole_ocp(), np.eye(4)[:, :1], g, cache_dir=tmp_path)
    msg = str(info.value)
    for part in ("takes inputs of width 3", "z = [x, u] has nz = nx + nu = 5",
                 "feature_selector", "nz=5"):
        assert part in msg, msg
    assert not (tmp_path / "solvers").exists()
    ok = GPyTorchResidualModel(gp, lik, feature_selector=FeatureSelector.from_indices(
        [1, 2, 4], nz=NZ))
    check_model_dimensions(ok, NZ, 1)
    with pytest.raises(ResidualShapeError, match=r"returns 1 outputs.*ng = 4"):
        check_model_dimensions(ok, NZ, NG)


def test_declared_widths_of_a_callable():
    g = CallableResidualModel(lambda z: z[:, :NG], input_dim=4)
    with pytest.raises(ResidualShapeError, match=r"takes inputs of width 4.*nz = nx \+ nu = 5"
                                                 r".*feature_selector"):
        check_model_dimensions(g, NZ, NG)
    check_model_dimensions(CallableResidualModel(lambda z: z[:, :NG]), NZ, NG)  # undeclared
    check_model_dimensions(None, NZ, 0)
