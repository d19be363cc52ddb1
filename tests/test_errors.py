"""Bad input gets a clear error before anything reaches acados (foundation issue, Sec. 4)."""

from __future__ import annotations

import numpy as np
import pytest

from l4acados import ResidualLearningMPC, _compat
from l4acados.errors import (
    AcadosStatus,
    L4acadosError,
    NonFiniteError,
    ResidualDtypeError,
    ResidualShapeError,
    ShapeError,
    SolverError,
    UnsupportedOcpError,
)
from l4acados.examples.pendulum.model import cartpole_ocp
from l4acados.models import CallableResidualModel

X0 = np.array([0.0, np.pi / 8, 0.0, 0.0])


class Switchable:
    """A residual whose output can be swapped for a bad one between calls."""

    def __init__(self):
        self.bad = None

    def __call__(self, z):
        if self.bad is not None:
            return self.bad(z)
        return np.zeros((z.shape[0], 4))


@pytest.fixture(scope="module")
def mpc_and_fun():
    fun = Switchable()
    mpc = ResidualLearningMPC(cartpole_ocp(nlp_solver_type="SQP"),
                              residual_model=CallableResidualModel(fun))
    return mpc, fun


@pytest.mark.parametrize("bad,error,match", [
    (lambda z: np.zeros((z.shape[0], 3)), ResidualShapeError, r"expected shape \(20, 4\)"),
    (lambda z: np.zeros((z.shape[0] - 1, 4)), ResidualShapeError, r"got \(19, 4\)"),
    (lambda z: np.zeros(z.shape[0] * 4), ResidualShapeError, "value expected shape"),
    (lambda z: np.full((z.shape[0], 4), "a"), ResidualDtypeError, "dtype"),
    (lambda z: np.zeros((z.shape[0], 4), dtype=complex), ResidualDtypeError, "complex"),
    (lambda z: np.where(np.arange(4) == 2, np.nan, 0.0) * np.ones((z.shape[0], 1)),
     NonFiniteError, "nan"),
    (lambda z: np.full((z.shape[0], 4), np.inf), NonFiniteError, "inf"),
])
def test_bad_residual_output_raises_before_acados(mpc_and_fun, bad, error, match):
    mpc, fun = mpc_and_fun
    fun.bad = None
    mpc.solve_for_x0(X0)
    params_before = mpc.stage_parameters()
    X_before, _ = mpc.get_solution()
    fun.bad = bad
    try:
        with pytest.raises(error, match=match) as info:
            mpc.solve_for_x0(X0)
    finally:
        fun.bad = None
    assert isinstance(info.value, L4acadosError)
    # nothing reached acados: parameters and iterate are untouched
    np.testing.assert_array_equal(mpc.stage_parameters(), params_before)
    np.testing.assert_array_equal(mpc.get_solution()[0], X_before)


def test_wrong_B_shape():
    model = CallableResidualModel(lambda z: np.zeros((z.shape[0], 2)))
    with pytest.raises(ShapeError, match=r"expected shape \(4, ng\).*got \(3, 2\)"):
        ResidualLearningMPC(cartpole_ocp(), np.zeros((3, 2)), model)
    with pytest.raises(ShapeError, match="got \\(4,\\)"):
        ResidualLearningMPC(cartpole_ocp(), np.zeros(4), model)


def test_B_and_model_output_dim_must_agree():
    model = CallableResidualModel(lambda z: np.zeros((z.shape[0], 3)), output_dim=3)
    with pytest.raises(ResidualShapeError, match="3 outputs.*2 columns"):
        ResidualLearningMPC(cartpole_ocp(), np.zeros((4, 2)), model)


def test_not_an_ocp_or_model():
    with pytest.raises(TypeError, match="AcadosOcp"):
        ResidualLearningMPC(object())
    with pytest.raises(TypeError, match="ResidualModel"):
        ResidualLearningMPC(cartpole_ocp(), residual_model=lambda z: z)


def test_bad_x0(mpc_and_fun):
    mpc, _ = mpc_and_fun
    with pytest.raises(ShapeError, match=r"expected shape \(4,\), got \(3,\)"):
        mpc.solve_for_x0(np.zeros(3))
    with pytest.raises(ShapeError, match="finite"):
        mpc.solve_for_x0(np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(TypeError, match=r"x0: expected an array of shape \(4,\), got None"):
        mpc.solve_for_x0(None)


@pytest.mark.parametrize("stage", [-1, 21, 2.0, True])
@pytest.mark.parametrize("call", ["get", "set", "cost_set", "constraints_set", "p"])
def test_bad_stage_is_refused_before_acados(mpc_and_fun, call, stage):
    """A stage outside [0, N]: an IndexError (the PyPI acados' cost_set and constraints_set
    crash the process on one; a negative p stage was numpy's last stage)."""
    mpc, _ = mpc_and_fun
    args = {"get": ("x",), "set": ("x", np.zeros(4)), "cost_set": ("yref", np.zeros(5)),
            "constraints_set": ("lbu", np.zeros(1)), "p": ("p", np.zeros(0))}[call]
    with pytest.raises(IndexError, match=r"stage: expected an int in \[0, N\] = \[0, 20\]"):
        getattr(mpc, "set" if call == "p" else call)(stage, *args)
    mpc.get(np.int64(20), "x")  # (numpy ints are stages too)


def test_unknown_setter_field_is_refused_and_lists_are_values(mpc_and_fun):
    """acados ends the process (``exit``) on a field its cost or constraint module does not
    know: refused first, naming the fields. Values may be lists, as numpy would take them."""
    mpc, _ = mpc_and_fun
    with pytest.raises(ValueError, match=r"cost_set: unknown field 'Q'; expected one of "
                                         r"yref, y_ref, W"):
        mpc.cost_set(3, "Q", np.eye(4))
    with pytest.raises(ValueError, match=r"constraints_set: unknown field 'lsbx'; expected "
                                         r"one of lbx, ubx"):
        mpc.constraints_set(3, "lsbx", np.zeros(1))
    mpc.set(3, "x", [0.0, 0.1, 0.0, 0.0])
    mpc.cost_set(3, "yref", [0, 0, 0, 0, 0])
    mpc.constraints_set(3, "lbu", [-30])
    np.testing.assert_array_equal(mpc.get(3, "x"), [0.0, 0.1, 0.0, 0.0])
    mpc.constraints_set(3, "lbu", [-40.0])  # (the fixture's bound, cartpole_ocp's fmax)


@pytest.mark.parametrize("call,args", [
    ("set", ("x", [0.0, np.nan, 0.0, 0.0])), ("cost_set", ("yref", np.full(5, np.nan))),
    ("constraints_set", ("lbu", [np.nan]))])
def test_nan_values_are_refused_before_acados(mpc_and_fun, call, args):
    """acados takes NaN values and fails in the next solve: refused at once; an infinite
    bound (an unbounded side) passes."""
    mpc, _ = mpc_and_fun
    expect = "finite values, got non-finite" if call == "set" else "no NaN entries, got NaN"
    with pytest.raises(NonFiniteError, match=rf"{args[0]} at stage 3: expected {expect} at "
                                             r"index \[\["):
        getattr(mpc, call)(3, *args)
    mpc.constraints_set(3, "ubu", [np.inf])
    mpc.constraints_set(3, "ubu", [40.0])  # (the fixture's bound again)


def test_negative_print_level_is_refused(mpc_and_fun):
    mpc, _ = mpc_and_fun
    with pytest.raises(ValueError, match="print_level: expected a non-negative integer.*got -1"):
        mpc.options_set("print_level", -1)  # (acados: exit)
    mpc.options_set("print_level", 0)


def test_bad_user_parameter_shape(mpc_and_fun):
    mpc, _ = mpc_and_fun
    with pytest.raises(ShapeError, match=r"expected shape \(0,\), got \(2,\)"):
        mpc.set(0, "p", np.zeros(2))


def test_nonzero_status_raises_or_is_returned(mpc_and_fun):
    mpc, fun = mpc_and_fun
    fun.bad = None
    mpc.options_set("max_iter", 1)
    mpc.options_set("tol_stat", 1e-14)
    try:
        for k in range(mpc.N + 1):  # cold start: one iteration cannot converge
            mpc.set(k, "x", np.zeros(4))
        with pytest.raises(SolverError, match="status 2") as info:
            mpc.solve_for_x0(X0)
        assert info.value.status is AcadosStatus.MAXITER
        assert "maximum number of SQP iterations" in str(info.value)
        for k in range(mpc.N + 1):
            mpc.set(k, "x", np.zeros(4))
        mpc.solve_for_x0(X0, raise_on_failure=False)
        assert mpc.get_stats()["status"] == AcadosStatus.MAXITER
    finally:
        mpc.options_set("max_iter", 50)
        mpc.options_set("tol_stat", 1e-8)


def test_rti_phase_is_not_user_settable(mpc_and_fun):
    mpc, _ = mpc_and_fun
    with pytest.raises(ValueError, match="rti_phase"):
        mpc.options_set("rti_phase", 1)


def test_feedback_before_preparation():
    mpc = ResidualLearningMPC(cartpole_ocp())
    with pytest.raises(RuntimeError, match="before preparation"):
        mpc.feedback()


# ---------------------------------------------------------------- calls acados would crash on
def test_setter_values_and_fields_are_checked_before_acados(mpc_and_fun):
    """What acados' setters crash on or take wrongly (found by fuzzing the fronts): a field
    that is not a str, None, complex values, a matrix for a vector field, ``pi`` at the last
    stage (acados writes past its memory), an infinite iterate; a scalar is one entry."""
    mpc, _ = mpc_and_fun
    with pytest.raises(TypeError, match="set: field expected a str, got NoneType"):
        mpc.set(3, None, np.zeros(4))
    with pytest.raises(TypeError, match="x at stage 3: expected real numbers, got None"):
        mpc.set(3, "x", None)
    with pytest.raises(TypeError, match="expected real numbers, got complex values"):
        mpc.set(3, "x", np.zeros(4) + 1j)
    with pytest.raises(ShapeError, match=r"yref at stage 0: expected a vector, got shape "
                                         r"\(3, 3\)"):
        mpc.set(0, "yref", np.ones((3, 3)))
    with pytest.raises(ValueError, match="pi at stage 20: expected a stage < N = 20"):
        mpc.set(20, "pi", np.ones(1))
    with pytest.raises(NonFiniteError, match="x at stage 3: expected finite values"):
        mpc.set(3, "x", [0.0, np.inf, 0.0, 0.0])
    with pytest.raises(ValueError, match="constraints_set: unknown field 'uphi'"):
        mpc.constraints_set(3, "uphi", [1.0])  # (BGH constraints: acados exits on it)
    if not _compat.has_solver_option("cost_scaling"):  # (the PyPI acados: exit on it)
        with pytest.raises(ValueError, match="cost_set: unknown field 'scaling'"):
            mpc.cost_set(3, "scaling", 0.1)
    mpc.constraints_set(3, "lbu", -40.0)  # (a scalar: one entry)


@pytest.mark.parametrize("field,value,match", [
    ("print_level", 2**31, "print_level: expected a non-negative integer <= 2147483647"),
    ("step_length", float("inf"), "step_length: expected a finite number, got inf"),
    ("globalization_fixed_step_length", -1.5, r"expected a number in \[0, 1\]"),
    ("globalization_fixed_step_length", 1.5, r"expected a number in \[0, 1\], got 1.5"),
    ("qp_mu0", float("nan"), "qp_mu0: expected a finite number, got nan"),
])
def test_options_acados_crashes_on_are_refused(mpc_and_fun, field, value, match):
    mpc, _ = mpc_and_fun
    with pytest.raises(ValueError, match=match):
        mpc.options_set(field, value)


def test_initialize_t_slacks_where_acados_has_none(mpc_and_fun):
    """The PyPI acados' interface lists the option, its C library ends the process on it."""
    mpc, _ = mpc_and_fun
    if _compat.has_solver_option("initialize_t_slacks"):
        mpc.options_set("initialize_t_slacks", 0)  # (SQP: the default passes)
    else:
        with pytest.raises(UnsupportedOcpError, match="this acados has no such option"):
            mpc.options_set("initialize_t_slacks", 0)


def test_solver_phase_and_arguments_are_checked(mpc_and_fun, tmp_path):
    mpc, _ = mpc_and_fun
    for bad in (True, 3, np.array([]), np.ones((2, 2)), 1.0):
        with pytest.raises(ValueError, match="rti_phase: expected 1 or 2"):
            mpc.solver_phase(bad)
    with pytest.raises(TypeError, match="hooks: expected objects with after_preparation"):
        ResidualLearningMPC(cartpole_ocp(), hooks=[object()], cache_dir=tmp_path)
    with pytest.raises(TypeError, match="hooks: expected a sequence of preparation hooks"):
        ResidualLearningMPC(cartpole_ocp(), hooks="ab", cache_dir=tmp_path)
    with pytest.raises(TypeError, match="use_cython: expected True, False or None"):
        ResidualLearningMPC(cartpole_ocp(), use_cython="yes", cache_dir=tmp_path)
    assert not any(tmp_path.rglob("*")), "something was built before the refusal"
