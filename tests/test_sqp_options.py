"""Bad SQP input is refused with a clear error before anything is built (issue 11).

``solver_options`` the rti_phase loop cannot honour raise ``UnsupportedOcpError`` naming the
option; a tolerance that is not a positive finite number raises ``ValueError``, in
``solver_options`` and in ``options_set``. The pure option logic
(:mod:`l4acados.controllers._sqp_options`) is checked against acados' rules.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from l4acados import ResidualLearningMPC
from l4acados.controllers._sqp_options import check_tolerance, sqp_options
from l4acados.errors import UnsupportedOcpError
from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp

PAR = CartPoleParameters()


def _ocp(typ="SQP"):
    # the default cart-pole's name: our controller's solver is the one other tests build
    # (shared through the build cache; acados' SQP options are read, not built in)
    return cartpole_ocp(PAR, nlp_solver_type=typ, name="cartpole")


def _assert_nothing_built(cache):
    assert not any(cache.rglob("*")), f"something was built into {cache}"


# options present in this acados and a value the loop refuses
REFUSED = [
    ("nlp_solver_ext_qp_res", 1, "SQP"),
    ("nlp_solver_warm_start_first_qp", True, "SQP"),
    ("nlp_solver_warm_start_first_qp_from_nlp", True, "SQP"),
    ("nlp_solver_tol_min_step_norm", 1e-12, "SQP"),
    ("timeout_max_time", 1.0, "SQP"),
    ("nlp_qp_tol_strategy", "ADAPTIVE_CURRENT_RES_JOINT", "SQP"),
    ("qpscaling_scale_objective", "OBJECTIVE_GERSHGORIN", "SQP"),
    ("with_adaptive_levenberg_marquardt", True, "SQP"),
    ("with_anderson_acceleration", True, "SQP"),
    ("store_iterates", True, "SQP"),
    ("as_rti_level", 1, "SQP_RTI"),
    ("rti_log_residuals", 1, "SQP_RTI"),
]


@pytest.mark.parametrize("name,value,typ", REFUSED)
def test_unsupported_option_is_refused_before_building(tmp_path, name, value, typ):
    ocp = _ocp(typ)
    if not hasattr(ocp.solver_options, name):
        pytest.skip(f"this acados has no solver_options.{name}")
    try:
        setattr(ocp.solver_options, name, value)
    except Exception:  # acados_template refuses some combinations itself
        object.__setattr__(ocp.solver_options, f"_AcadosOcpOptions__{name}", value)
    with pytest.raises(UnsupportedOcpError, match=name):
        ResidualLearningMPC(ocp, cache_dir=tmp_path)
    _assert_nothing_built(tmp_path)


class _Options:
    """Stand-in for solver_options with every option a given acados may have."""

    nlp_solver_type = "SQP"
    nlp_solver_tol_stat = nlp_solver_tol_eq = nlp_solver_tol_ineq = 1e-8
    nlp_solver_tol_comp = 1e-8
    nlp_solver_max_iter = 10


@pytest.mark.parametrize("name,value,typ", REFUSED + [("initialize_t_slacks", 1, "SQP")])
def test_pure_check_refuses_by_name(name, value, typ):
    """The check reads options by name, so it covers options this acados lacks too."""
    opts = _Options()
    opts.nlp_solver_type = typ
    setattr(opts, name, value)
    with pytest.raises(UnsupportedOcpError, match=name):
        sqp_options(opts)
    sqp_options(_Options())  # the defaults pass


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
@pytest.mark.parametrize("field", ["nlp_solver_tol_stat", "nlp_solver_tol_comp",
                                   "qp_solver_tol_eq"])
def test_non_finite_tolerance_in_solver_options(tmp_path, field, bad):
    ocp = _ocp()
    # acados_template accepts inf (and refuses nan itself): write the value past its setter
    object.__setattr__(ocp.solver_options, f"_AcadosOcpOptions__{field}", bad)
    assert getattr(ocp.solver_options, field) is bad
    with pytest.raises(ValueError, match=f"solver_options.{field}: expected a positive finite"):
        ResidualLearningMPC(ocp, cache_dir=tmp_path)
    _assert_nothing_built(tmp_path)


@pytest.mark.parametrize("bad", [0.0, -1e-8, math.inf, math.nan, "1e-8", None, True])
def test_check_tolerance(bad):
    with pytest.raises(ValueError, match="expected a positive finite number"):
        check_tolerance("tol_stat", bad)
    assert check_tolerance("tol_stat", 1e-10) == 1e-10
    assert check_tolerance("tol_stat", np.float32(1e-3)) == pytest.approx(1e-3)


def test_qp_tolerances_follow_acados_rules():
    """QP tolerance = NLP tolerance unless qp_solver_tol_X is given."""
    ocp = _ocp()
    so = ocp.solver_options
    so.tol = 1e-10
    so.qp_solver_tol_comp = 1e-12
    so.nlp_solver_max_iter = 7
    so.qp_solver_warm_start = 1
    opts = sqp_options(so)
    np.testing.assert_array_equal(opts.tol, [1e-10] * 4)
    np.testing.assert_array_equal(opts.qp_tol, [1e-10, 1e-10, 1e-10, 1e-12])
    assert opts.max_iter == 7 and opts.qp_warm_start == 1
    assert opts.eval_residual_at_max_iter is False


@pytest.fixture(scope="module")
def mpc():
    return ResidualLearningMPC(_ocp())


@pytest.mark.parametrize("field", ["tol_stat", "tol_eq", "tol_ineq", "tol_comp", "qp_tol_stat",
                                   "qp_tol_comp"])
@pytest.mark.parametrize("bad", [0.0, -1.0, math.inf, math.nan, "small", None])
def test_options_set_rejects_bad_tolerance(mpc, field, bad):
    before = (mpc.sqp_settings.tol.copy(), mpc.sqp_settings.qp_tol.copy())
    with pytest.raises(ValueError, match=f"{field}: expected a positive finite number"):
        mpc.options_set(field, bad)
    np.testing.assert_array_equal(mpc.sqp_settings.tol, before[0])  # nothing changed
    np.testing.assert_array_equal(mpc.sqp_settings.qp_tol, before[1])


def test_options_set_tolerances_as_acados(mpc):
    """tol_X sets the NLP and the QP tolerance; qp_tol_X only the QP one; later tol_X
    overrides an earlier qp_tol_X (acados' order)."""
    mpc.options_set("tol_ineq", 1e-9)
    assert mpc.sqp_settings.tol[2] == 1e-9 and mpc.sqp_settings.qp_tol[2] == 1e-9
    mpc.options_set("qp_tol_ineq", 1e-11)
    assert mpc.sqp_settings.tol[2] == 1e-9 and mpc.sqp_settings.qp_tol[2] == 1e-11
    mpc.options_set("tol_ineq", 1e-8)
    assert mpc.sqp_settings.qp_tol[2] == 1e-8
    with pytest.raises(ValueError, match="max_iter"):
        mpc.options_set("max_iter", -1)
    with pytest.raises(ValueError, match="qp_warm_start"):
        mpc.options_set("qp_warm_start", 3)
    with pytest.raises(UnsupportedOcpError, match="warm_start_first_qp"):
        mpc.options_set("warm_start_first_qp", 1)
    with pytest.raises(UnsupportedOcpError, match="FIXED_STEP"):
        mpc.options_set("globalization", "MERIT_BACKTRACKING")
