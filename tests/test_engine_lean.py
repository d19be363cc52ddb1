"""The lean path of one controller (engine, ``_lean_preparation``): the wrapper's checks of a
``CallableResidualModel`` done by the engine at a lower price must catch what the wrapper
catches, before anything reaches acados, and convert what it converts."""

from __future__ import annotations

import contextlib
import inspect

import numpy as np
import pytest

from l4acados import ResidualLearningMPC
from l4acados.errors import NonFiniteError, ResidualShapeError, SolverError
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
        if self.mode == "nan_value":
            v[N - 1, 0] = np.nan  # (the last entry: the whole array is tested)
        if self.mode == "inf_value":
            v[0, 0] = np.inf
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
def test_converted_outputs_give_the_same_iterates(lean, mode):
    mpc, res = lean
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
                                        ("inf_jacobian", "jacobian contains -inf"),
                                        ("nan_value", "value contains nan"),
                                        ("inf_value", "value contains inf")])
def test_nonfinite_output_raises_before_acados(lean, mode, match):
    """Value or Jacobian non-finite anywhere: the wrapper's error, nothing reaches acados
    (with the compiled check of l4acados._native_call, and with its numpy fallback)."""
    mpc, res = lean
    _solve(mpc, res, None)
    P_before = mpc.stage_parameters()
    X_before, _ = mpc.get_solution()
    with pytest.raises(NonFiniteError, match=match):
        _solve(mpc, res, mode)
    np.testing.assert_array_equal(mpc.stage_parameters(), P_before)
    np.testing.assert_array_equal(mpc.get_solution()[0], X_before)


@pytest.fixture(params=[True, False], ids=["compiled", "numpy"])
def lean(setup, request):
    """The fixture's controller with its lean path planned with the compiled check of
    l4acados._native_call, or with the numpy fallback (planned back after the test)."""
    from l4acados.controllers import engine

    mpc, res = setup
    if not request.param:
        original = engine.finite_f64
        engine.finite_f64 = lambda: None
        try:
            mpc._plan()
        finally:
            engine.finite_f64 = original
    check = inspect.getclosurevars(mpc._prepare).nonlocals["finite"]
    assert (check is engine._finite_f64_numpy) is (not request.param)
    yield mpc, res
    mpc._plan()


def test_short_value_raises(setup):
    mpc, res = setup
    with pytest.raises(ResidualShapeError, match=r"value expected shape \(12, 1\)"):
        _solve(mpc, res, "short")


@pytest.mark.parametrize("stage,field,bad", [(4, "x", np.nan), (0, "x", np.inf),
                                             (N - 1, "u", -np.inf)])
def test_nonfinite_iterate_never_reaches_the_model(setup, stage, field, bad):
    """A NaN or inf anywhere in ``Z`` (the exchange's test as it reads the iterate, up to
    the last stage's ``u``): the wrapper's error, the model never called on it."""
    mpc, res = setup
    _solve(mpc, res, None)
    mpc.set(stage, field, np.array([bad, 0.0][: mpc.nx if field == "x" else mpc.nu]))
    res.saw_nonfinite_input = False
    with pytest.raises(NonFiniteError, match="residual model input z"):
        mpc.preparation()
    assert not res.saw_nonfinite_input
    mpc.solver.reset()


def test_a_nonfinite_terminal_state_is_not_the_models_input(setup):
    """``x_N`` is not a model input (``Z`` holds stages ``k < N``): no error, as through the
    wrapper; the exchange's finiteness test stops at ``Z``."""
    mpc, res = setup
    _solve(mpc, res, None)
    mpc.set(N, "x", np.array([np.nan, 0.0]))
    res.saw_nonfinite_input = False
    try:
        with contextlib.suppress(SolverError):  # (acados' own status on the NaN: not ours)
            mpc.preparation()
            mpc.feedback(raise_on_failure=False)
        assert not res.saw_nonfinite_input
    finally:
        mpc.solver.reset()
        mpc.solve_for_x0(X0, raise_on_failure=False)  # (nothing left prepared)
        mpc.solver.reset()


def test_finite_f64():
    """The compiled check: C-contiguous native float64 of exactly the shape, all finite."""
    from l4acados._native_call import finite_f64

    f = finite_f64()
    assert f is not None  # CI has a compiler and Python's headers
    v, J = np.random.default_rng(0).random((5, 2)), np.zeros((5, 2, 3))
    assert f(v, (5, 2), J, (5, 2, 3)) and f(v, (5, 2), None, (5, 2, 3)) and f()
    assert not f(v, (5, 3)) and not f(v, (10,)) and not f(v, (5, 2), J, (5, 2, 4))
    assert not f(np.asfortranarray(J), (5, 2, 3)) and not f(v[:, :1], (5, 1))
    assert not f(v.astype(np.float32), (5, 2)) and not f(v.astype(">f8"), (5, 2))
    assert f(np.array([np.finfo(float).max, 5e-324, -0.0]), (3,))
    for bad in (np.nan, -np.nan, np.inf, -np.inf):
        for k in (0, 9):
            w = v.copy()
            w.flat[k] = bad
            assert not f(w, (5, 2)) and not f(v, (5, 2), w, (5, 2))
    with pytest.raises(TypeError, match="pairs"):
        f(v)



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
