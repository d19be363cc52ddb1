"""The lean path of one controller (engine, ``_lean_preparation``): the wrapper's checks of a
``CallableResidualModel`` done by the engine at a lower price must catch what the wrapper
catches, before anything reaches acados, and convert what it converts."""

from __future__ import annotations

import numpy as np
import pytest

from l4acados import ResidualLearningMPC
from l4acados.errors import NonFiniteError, ResidualShapeError
from l4acados.examples.nn_benchmark.problem import DoubleIntegratorProblem, double_integrator_ocp
from l4acados.models import CallableResidualModel

N = 12
X0 = np.array([0.4, -0.2])


class Residual:
    """``g(z) = a sin(z_0)`` with its Jacobian; ``mode`` makes one output bad, and every
    input row the model ever saw is checked for finiteness."""

    def __init__(self):
        self.mode = None
        self.saw_nonfinite_input = False

    def fun(self, z):
        self.saw_nonfinite_input |= not np.isfinite(z).all()
        v = 0.1 * np.sin(z[:, :1])
        if self.mode == "float32":
            return v.astype(np.float32)
        if self.mode == "strided":
            return np.hstack([v, v])[:, :1]  # not C-contiguous
        if self.mode == "short":
            return v[1:]
        return v

    def jac(self, z):
        J = np.zeros((z.shape[0], 1, 3))
        J[:, 0, 0] = 0.1 * np.cos(z[:, 0])
        if self.mode == "nan_jacobian":
            J[3, 0, 1] = np.nan
        if self.mode == "inf_jacobian":
            J[0, 0, 2] = -np.inf
        return J


@pytest.fixture(scope="module")
def setup():
    res = Residual()
    problem = DoubleIntegratorProblem(N=N)
    mpc = ResidualLearningMPC(double_integrator_ocp(problem, name="di_lean"), problem.B_d,
                              CallableResidualModel(res.fun, res.jac, input_dim=3,
                                                    output_dim=1))
    return mpc, res


def _solve(mpc, res, mode):
    res.mode = mode
    try:
        mpc.solve_for_x0(X0)
    finally:
        res.mode = None
    return mpc.get_solution()


@pytest.mark.parametrize("mode", ["float32", "strided"])
def test_converted_outputs_give_the_same_iterates(setup, mode):
    mpc, res = setup
    mpc.solver.reset()
    X_ref, _ = _solve(mpc, res, None)  # one RTI step from the zero iterate
    P_ref = mpc.stage_parameters()
    mpc.solver.reset()
    X, _ = _solve(mpc, res, mode)  # the same step, the model's output converted
    ev = mpc.last_evaluation
    assert ev.value.dtype == np.float64 and ev.value.flags.c_contiguous
    tol = 1e-7 if mode == "float32" else 0.0
    np.testing.assert_allclose(mpc.stage_parameters(), P_ref, rtol=0, atol=tol)
    np.testing.assert_allclose(X, X_ref, rtol=0, atol=10 * tol + 1e-14)


@pytest.mark.parametrize("mode,match", [("nan_jacobian", "jacobian contains nan"),
                                        ("inf_jacobian", "jacobian contains -inf")])
def test_nonfinite_jacobian_raises_before_acados(setup, mode, match):
    mpc, res = setup
    _solve(mpc, res, None)
    P_before = mpc.stage_parameters()
    X_before, _ = mpc.get_solution()
    with pytest.raises(NonFiniteError, match=match):
        _solve(mpc, res, mode)
    np.testing.assert_array_equal(mpc.stage_parameters(), P_before)
    np.testing.assert_array_equal(mpc.get_solution()[0], X_before)


def test_short_value_raises(setup):
    mpc, res = setup
    with pytest.raises(ResidualShapeError, match=r"value expected shape \(12, 1\)"):
        _solve(mpc, res, "short")


def test_nonfinite_iterate_never_reaches_the_model(setup):
    mpc, res = setup
    _solve(mpc, res, None)
    mpc.set(4, "x", np.array([np.nan, 0.0]))
    res.saw_nonfinite_input = False
    with pytest.raises(NonFiniteError, match="residual model input z"):
        mpc.preparation()
    assert not res.saw_nonfinite_input
    mpc.solver.reset()



def test_new_sampling_time_reaches_models_that_define_it(setup):
    """The engine skips only the base class' no-op ``on_new_sampling_time``: a subclass's
    override and one set on the instance are called once per sampling time."""
    mpc, res = setup
    calls = []

    class Renewing(CallableResidualModel):
        def on_new_sampling_time(self):
            calls.append("class")

    original = mpc.residual_model
    try:
        mpc.residual_model = Renewing(res.fun, res.jac, input_dim=3, output_dim=1)
        _solve(mpc, res, None)
        mpc.preparation()
        mpc.feedback()
        assert calls == ["class", "class"]
        plain = CallableResidualModel(res.fun, res.jac, input_dim=3, output_dim=1)
        plain.on_new_sampling_time = lambda: calls.append("instance")
        mpc.residual_model = plain
        _solve(mpc, res, None)
        assert calls == ["class", "class", "instance"]
    finally:
        mpc.residual_model = original


def test_a_replaced_model_is_the_one_evaluated(setup):
    """After ``mpc.residual_model = other`` the lean path calls ``other`` (its values reach
    the parameters), not the model it was planned with."""
    mpc, res = setup
    original = mpc.residual_model
    try:
        mpc.residual_model = CallableResidualModel(lambda z: 3.0 * res.fun(z), res.jac,
                                                   input_dim=3, output_dim=1)
        _solve(mpc, res, None)
        assert mpc.last_evaluations[mpc.terms[0]] is mpc.last_evaluation
        g = mpc.stage_parameters()[:N, mpc.stage_layout["g"]]
        zhat = mpc.stage_parameters()[:N, mpc.stage_layout["zhat"]]
        np.testing.assert_array_equal(g, 3.0 * res.fun(zhat))
    finally:
        mpc.residual_model = original
