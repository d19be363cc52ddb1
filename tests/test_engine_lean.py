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
        original = engine.check_pack
        engine.check_pack = lambda: None
        try:
            mpc._plan()
        finally:
            engine.check_pack = original
    native = inspect.getclosurevars(mpc._prepare).nonlocals["native"]
    assert (native is None) is (not request.param)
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
    # (planted in acados' iterate, as a diverging solve leaves it: the front's set refuses it)
    mpc.solver.set(stage, field, np.array([bad, 0.0][: mpc.nx if field == "x" else mpc.nu]))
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
    mpc.solver.set(N, "x", np.array([np.nan, 0.0]))  # (below the front, which refuses it)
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


def test_check_pack():
    """The compiled check and packing: a ResidualEvaluation of exactly-ndarray float64,
    C-contiguous, finite value (N, ng) and Jacobian (N, ng, nz) or None, packed per stage
    with Z; anything else: False, and nothing written."""
    from l4acados._native_call import check_pack
    from l4acados.models.base import ResidualEvaluation as RE

    f = check_pack()
    assert f is not None  # CI has a compiler and Python's headers
    n, ng, nz, npt, og, oG, oz = 4, 2, 3, 16, 1, 3, 11
    rng = np.random.default_rng(0)
    v, J, Z = rng.random((n, ng)), rng.random((n, ng, nz)), rng.random((n, nz))
    types, layout = (RE, np.ndarray, np.dtype(np.float64)), (n, ng, nz, npt, og, oG, oz)
    P = np.full((n + 1, npt), 7.0)
    assert f(RE(v, J), types, Z, P, layout)
    expect = np.full((n + 1, npt), 7.0)
    expect[:n, og:og + ng], expect[:n, oG:oG + ng * nz] = v, J.reshape(n, -1)
    expect[:n, oz:oz + nz] = Z
    np.testing.assert_array_equal(P, expect)
    P[:] = 7.0
    assert f(RE(v), types, Z, P, layout)  # no Jacobian: G = 0
    expect[:n, oG:oG + ng * nz] = 0.0
    np.testing.assert_array_equal(P, expect)

    class Sub(np.ndarray):
        pass

    bad_nan, bad_inf, bad_last = v.copy(), J.copy(), J.copy()
    bad_nan[n - 1, ng - 1], bad_inf[0, 0, 0], bad_last[-1, -1, -1] = np.nan, -np.inf, np.inf
    wrong = [RE(v[:-1], J), RE(v, J[:, :, :2]), RE(rng.random((ng, n)).T, J),
             RE(v.astype(np.float32), J), RE(v.astype(">f8"), J), RE(v.view(Sub), J),
             RE(v, J.view(Sub)), RE(bad_nan, J), RE(v, bad_inf), RE(v, bad_last),
             RE(v.tolist(), J),
             (v, J)]
    for ev in wrong:
        P[:] = 7.0
        assert not f(ev, types, Z, P, layout)
        assert (P == 7.0).all()  # nothing written
    for z, p in ((Z[:-1], P), (Z.astype(np.float32), P), (Z, P[:, :-2]), (Z, P.T),
                 (Z, P[:1])):
        assert not f(RE(v, J), types, z, p, layout)
    P[:] = 7.0
    for bad in ((og, oG, npt - 1), (npt - 1, oG, oz), (og, npt - 2, oz), (-1, oG, oz)):
        assert not f(RE(v, J), types, Z, P, (n, ng, nz, npt, *bad))  # a block outside
        assert (P == 7.0).all()
    with pytest.raises(TypeError, match="check_pack"):
        f(RE(v, J), types, Z, P)
