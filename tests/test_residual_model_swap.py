"""``residual_model`` replaced on a built controller (e.g. after retraining): the next
preparation uses the new model exactly as a controller built with it would (stage
parameters and iterates to round-off), the lean one-instance path and the general path
alike (a swap re-plans), for one controller and a batch; a model that does not fit is
refused at the assignment with the construction's errors."""

from __future__ import annotations

import numpy as np
import pytest

from l4acados import BatchResidualLearningMPC, ResidualLearningMPC
from l4acados.errors import ResidualShapeError
from l4acados.examples.nn_benchmark.problem import DoubleIntegratorProblem, double_integrator_ocp
from l4acados.models import CallableResidualModel, ResidualModel
from l4acados.models.base import ResidualEvaluation

N = 10
PROBLEM = DoubleIntegratorProblem(N=N)
X0 = np.array([0.6, -0.3])


def callable_model(a: float) -> CallableResidualModel:
    """``g(z) = a sin(z_0) + 0.05 z_2``: a model the lean path takes."""

    def fun(z):
        return a * np.sin(z[:, :1]) + 0.05 * z[:, 2:3]

    def jac(z):
        J = np.zeros((z.shape[0], 1, 3))
        J[:, 0, 0] = a * np.cos(z[:, 0])
        J[:, 0, 2] = 0.05
        return J

    return CallableResidualModel(fun, jac, input_dim=3, output_dim=1)


class OwnEvaluate(ResidualModel):
    """The same maths through an overridden ``evaluate``: the general path."""

    input_dim, output_dim = 3, 1

    def __init__(self, a: float):
        self._inner = callable_model(a)

    def _evaluate(self, z, *, jacobian, covariance):
        return self._inner._evaluate(z, jacobian=jacobian, covariance=covariance)

    def evaluate(self, z, *, jacobian=True, covariance=False, hessian=False):
        ev = self._inner.evaluate(z, jacobian=jacobian)
        return ResidualEvaluation(ev.value.copy(), ev.jacobian.copy())


def _single(model):
    return ResidualLearningMPC(double_integrator_ocp(PROBLEM, name="di_swap"), PROBLEM.B_d,
                               model)


def _steps(mpc, steps=3):
    """A short closed loop on the model's own prediction; the iterates and parameters."""
    x, out = X0.copy(), []
    for _ in range(steps):
        u = mpc.solve_for_x0(x)
        X, U = mpc.get_solution()
        out.append((X, U, mpc.stage_parameters()))
        x = X[1]
        assert np.all(np.isfinite(u))
    return out


def _same(a, b):
    for (X, U, P), (Xb, Ub, Pb) in zip(a, b, strict=True):
        np.testing.assert_allclose(P, Pb, rtol=0, atol=1e-12)
        np.testing.assert_allclose(X, Xb, rtol=0, atol=1e-10)
        np.testing.assert_allclose(U, Ub, rtol=0, atol=1e-10)


@pytest.mark.parametrize("new", ["callable", "own_evaluate"])
def test_a_swapped_model_acts_as_if_built_with_it(new):
    make = callable_model if new == "callable" else OwnEvaluate
    mpc = _single(callable_model(0.2))
    _steps(mpc, 2)  # used with the first model
    mpc.residual_model = make(-0.3)
    assert isinstance(mpc.residual_model, type(make(0.0)))
    mpc.solver.reset()
    got = _steps(mpc)
    ref = _single(make(-0.3))
    ref.solver.reset()
    _same(got, _steps(ref))
    # and back: the first model's results again
    mpc.residual_model = callable_model(0.2)
    mpc.solver.reset()
    fresh = _single(callable_model(0.2))
    fresh.solver.reset()
    _same(_steps(mpc), _steps(fresh))


def test_a_swap_changes_the_prediction():
    """(The test above is not vacuous: the two models give other parameters.)"""
    a, b = _single(callable_model(0.2)), _single(callable_model(-0.3))
    for m in (a, b):
        m.solver.reset()
    assert np.abs(_steps(a, 1)[0][2] - _steps(b, 1)[0][2]).max() > 1e-3


def test_batch_swap_acts_as_if_built_with_it():
    ocp = double_integrator_ocp(PROBLEM, name="di_swap")
    batch = BatchResidualLearningMPC(ocp, 2, PROBLEM.B_d, callable_model(0.2))
    X0s = np.stack([X0, -X0])
    batch.solve_for_x0(X0s)
    batch.residual_model = OwnEvaluate(-0.3)
    batch.reset()
    ref = BatchResidualLearningMPC(ocp, 2, PROBLEM.B_d, OwnEvaluate(-0.3))
    ref.reset()
    for _ in range(2):
        U, Ur = batch.solve_for_x0(X0s), ref.solve_for_x0(X0s)
        np.testing.assert_allclose(U, Ur, rtol=0, atol=1e-10)
        np.testing.assert_allclose(batch.stage_parameters(), ref.stage_parameters(),
                                   rtol=0, atol=1e-12)


def test_models_that_do_not_fit_are_refused_at_the_assignment():
    mpc = _single(callable_model(0.2))
    before = mpc.residual_model
    with pytest.raises(TypeError, match="expected a l4acados ResidualModel"):
        mpc.residual_model = lambda z: z[:, :1]
    with pytest.raises(ValueError, match="takes another model"):
        mpc.residual_model = None
    with pytest.raises(ResidualShapeError, match="2 outputs, but B has 1 columns"):
        mpc.residual_model = CallableResidualModel(lambda z: z[:, :2], input_dim=3,
                                                   output_dim=2)
    with pytest.raises(ResidualShapeError, match="takes inputs of width 4"):
        mpc.residual_model = CallableResidualModel(lambda z: z[:, :1], input_dim=4,
                                                   output_dim=1)
    assert mpc.residual_model is before  # nothing changed
    mpc.solve_for_x0(X0)


def test_a_controller_without_a_model_takes_none_only():
    mpc = ResidualLearningMPC(double_integrator_ocp(PROBLEM, name="di_swap_nominal"))
    mpc.residual_model = None
    with pytest.raises(ValueError, match="takes another model"):
        mpc.residual_model = callable_model(0.2)


def test_zero_order_gpmpc_propagates_the_swapped_models_covariance(cache_dir):
    """The tube after a swap is the new model's: Σ_k in closed form with its Σ^d."""
    from l4acados import ZeroOrderGPMPC
    from test_zero_order_gpmpc import (
        B_D,
        K_FB,
        P_SAT,
        ConstantCovariance,
        closed_form,
        fresh,
        linear_ocp,
    )
    from test_zero_order_gpmpc import N as ZN

    zo = ZeroOrderGPMPC(linear_ocp(), B_D, ConstantCovariance(4e-3).model,
                        probability=P_SAT, cache_dir=cache_dir)
    W = 2e-4 * np.eye(2)
    zo.set_process_noise(W)
    fresh(zo)
    zo.solve_for_x0(np.zeros(2))
    new = ConstantCovariance(1.5e-2)
    zo.residual_model = new.model
    for backend in ("c", "numpy"):
        zo.backend = backend
        fresh(zo)
        zo.solve_for_x0(np.zeros(2))
        S = zo.get_covariances()
        for k in range(ZN + 1):
            np.testing.assert_allclose(S[k], closed_form(np.zeros((2, 2)), W, new.s2, K_FB, k),
                                       rtol=0, atol=1e-13)
    assert new.calls > 0
