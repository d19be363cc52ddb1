r"""What acados' own SQP hands to its QP solver, and which ``solver_options`` our loop honours.

The engine drives an ``SQP_RTI`` solver through ``rti_phase`` 1/2; acados' ``SQP`` (read
from ``ocp_nlp_sqp.c`` / ``ocp_nlp_common.c`` of the PyPI build's era and of v0.6.0) does
more per solve, which the loop repeats (:func:`sqp_options`):

- QP tolerances ``qp_tol_X = tol_X`` (at creation and at every ``options_set("tol_X")``),
  then the explicit ``qp_solver_tol_X`` or a later ``options_set("qp_tol_X")``, for ``X``
  in stat, eq, ineq, comp;
- a cold first QP per solve, ``qp_solver_warm_start`` for iterations ``i ≥ 1``;
- the test at the start of iteration ``i`` (at :math:`w_i`): status 0 when every
  ``res_X < tol_X`` (strict), 1 on a NaN residual; status 2 after ``max_iter`` QPs without
  linearizing again (unless ``eval_residual_at_max_iter``); 4 when a QP's status is
  neither 0 nor 2, the failed QP counted in ``sqp_iter``.

What the loop cannot reproduce is refused, in ``solver_options`` and at ``options_set``
(the tables ``_REFUSED_SQP`` and ``_REFUSED_BOTH``; for users: the docs, *Concepts*, "When
the iterates are acados'"). acados' cost test against ``tol_unbounded``, which
``FIXED_STEP`` never updates, is not repeated. Everything here is pure: no acados call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from l4acados.errors import UnsupportedOcpError

__all__ = ["TOL_NAMES", "SqpOptions", "check_loop_options", "check_max_iter",
           "check_runtime_option", "check_step_length", "check_tolerance", "check_warm_start",
           "sqp_options"]

#: residual / tolerance order of acados: stationarity, equalities, inequalities, complementarity
TOL_NAMES = ("stat", "eq", "ineq", "comp")

_MISSING = object()


def check_tolerance(name: str, value: Any) -> float:
    """``value`` as a float if it is a positive finite number, else a ``ValueError``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a positive finite number, got {value!r} "
                         f"({type(value).__name__})")
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name}: expected a positive finite number, got {value!r}")
    return v


def check_max_iter(name: str, value: Any, upper: int | None = None) -> int:
    """``value`` as an int in ``[0, upper]`` (``ValueError``)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0 \
            or (upper is not None and value > upper):
        limit = "" if upper is None else f" <= {upper}"
        raise ValueError(f"{name}: expected a non-negative integer{limit}, got {value!r}")
    return int(value)


def check_step_length(name: str, value: Any) -> float:
    """``value`` as a float in ``[0, 1]`` (acados >= 0.4 ends the process on another)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if isinstance(value, bool) or not 0.0 <= v <= 1.0:
        raise ValueError(f"{name}: expected a number in [0, 1], got {value!r}")
    return v


def check_warm_start(name: str, value: Any) -> int:
    if (isinstance(value, bool) or not isinstance(value, (int, np.integer))
            or value not in (0, 1, 2)):
        raise ValueError(f"{name}: expected 0 (cold), 1 (warm) or 2 (hot), got {value!r}")
    return int(value)


@dataclass
class SqpOptions:
    """The SQP settings the loop applies, as acados' SQP would hold them."""

    tol: np.ndarray  #: (4,) NLP tolerances (stat, eq, ineq, comp)
    qp_tol: np.ndarray  #: (4,) QP solver tolerances
    max_iter: int
    qp_warm_start: int = 0
    eval_residual_at_max_iter: bool = False
    step_length: float = 1.0
    changed_qp_tol: bool = field(default=True, repr=False)  #: to be handed to the QP solver


def apply_qp_tolerances(solver: Any, qp_tol: np.ndarray) -> None:
    """Hand a QP solver the tolerances ``(stat, eq, ineq, comp)`` acados' SQP gives it."""
    for name, value in zip(TOL_NAMES, qp_tol, strict=True):
        solver.options_set(f"qp_tol_{name}", float(value))


@dataclass
class QpWarmStart:
    """The warm-start setting one QP solver holds; :meth:`set` talks to acados only when
    it changes."""

    state: int | None = None  #: what the solver holds (None: unknown, set next time)
    first_set: bool = False  #: ``warm_start_first_qp`` handed over already

    def set(self, solver: Any, warm: int) -> None:
        if warm == self.state:
            return
        if warm and not self.first_set:
            # without it the RTI step of the older acados forces a cold start on every call;
            # acados 0.6 reads it only on its very first call, which is over by now
            solver.options_set("warm_start_first_qp", 1)
            self.first_set = True
        solver.options_set("qp_warm_start", int(warm))
        self.state = warm


# (option, is-default predicate, what acados would do that the loop cannot)
_REFUSED_SQP: tuple[tuple[str, Any, str], ...] = (
    ("nlp_solver_warm_start_first_qp", lambda v: not v,
     "warm-starting the first QP of each SQP solve"),
    ("nlp_solver_warm_start_first_qp_from_nlp", lambda v: not v,
     "initializing the first QP from the NLP iterate"),
    ("initialize_t_slacks", lambda v: not v, "initializing the slacks t at each solve"),
    ("nlp_solver_ext_qp_res", lambda v: not v, "external QP residuals in the statistics"),
    ("nlp_solver_tol_min_step_norm", lambda v: v is None or v == 0.0,
     "the minimum-step termination test (status 3)"),
    ("timeout_max_time", lambda v: v is None or v == 0.0, "the timeout test"),
    ("nlp_qp_tol_strategy", lambda v: v in (None, "FIXED_QP_TOL"),
     "adapting the QP tolerances per iteration"),
    ("qpscaling_scale_objective", lambda v: v in (None, "NO_OBJECTIVE_SCALING"),
     "QP objective scaling"),
    ("qpscaling_scale_constraints", lambda v: v in (None, "NO_CONSTRAINT_SCALING"),
     "QP constraint scaling"),
    ("with_adaptive_levenberg_marquardt", lambda v: not v,
     "the adaptive Levenberg-Marquardt term"),
    ("with_anderson_acceleration", lambda v: not v, "Anderson acceleration"),
    ("store_iterates", lambda v: not v, "storing the iterates"),
    ("log_primal_step_norm", lambda v: not v, "logging primal step norms"),
    ("log_dual_step_norm", lambda v: not v, "logging dual step norms"),
)

_REFUSED_BOTH: tuple[tuple[str, Any, str], ...] = (
    ("as_rti_level", lambda v: v in (None, 4), "advanced-step RTI"),
    ("rti_log_residuals", lambda v: not v, "RTI residual logging"),
)


def _refuse(name: str, value: Any, nlp_solver_type: str, where: str) -> None:
    """:class:`UnsupportedOcpError` when option ``name`` is in the tables with a value
    other than its default (``where``: how the user set it)."""
    table = _REFUSED_BOTH + (_REFUSED_SQP if nlp_solver_type == "SQP" else ())
    for option, is_default, what in table:
        if option == name and not is_default(value):
            raise UnsupportedOcpError(
                f"{where} is not supported by ResidualLearningMPC ({nlp_solver_type}): acados "
                f"would do {what}, which the rti_phase loop cannot reproduce; leave it at its "
                f"default")


def check_loop_options(so, nlp_solver_type: str) -> None:
    """Refuse ``solver_options`` the loop cannot honour (:class:`UnsupportedOcpError`)."""
    for name, _, _ in _REFUSED_BOTH + _REFUSED_SQP:
        value = getattr(so, name, _MISSING)
        if value is not _MISSING:  # (an acados without the option: nothing to refuse)
            _refuse(name, value, nlp_solver_type, f"solver_options.{name} = {value!r}")


#: ``options_set`` names (acados >= 0.4) of refused ``solver_options`` -> their names there
_RUNTIME_NAMES = {"as_rti_level": "as_rti_level",
                  "with_adaptive_levenberg_marquardt": "with_adaptive_levenberg_marquardt",
                  "warm_start_first_qp_from_nlp": "nlp_solver_warm_start_first_qp_from_nlp"}


def check_runtime_option(field_: str, value: Any, nlp_solver_type: str) -> None:
    """Refuse at ``options_set`` what :func:`check_loop_options` refuses in
    ``solver_options`` (:class:`UnsupportedOcpError`); other fields pass."""
    name = _RUNTIME_NAMES.get(field_)
    if name is not None:
        _refuse(name, value, nlp_solver_type, f"options_set({field_!r}, {value!r})")


def sqp_options(so) -> SqpOptions:
    """Validated SQP settings from an ``AcadosOcp.solver_options`` (nothing is built)."""
    typ = getattr(so, "nlp_solver_type", "SQP_RTI")
    check_loop_options(so, typ)
    tol = np.array([check_tolerance(f"solver_options.nlp_solver_tol_{n}",
                                    getattr(so, f"nlp_solver_tol_{n}", None)) for n in TOL_NAMES])
    qp_tol = tol.copy()
    for i, n in enumerate(TOL_NAMES):
        v = getattr(so, f"qp_solver_tol_{n}", None)
        if v is None:  # not given: the QP solver keeps the NLP tolerance
            continue
        qp_tol[i] = check_tolerance(f"solver_options.qp_solver_tol_{n}", v)
    max_iter = check_max_iter("solver_options.nlp_solver_max_iter",
                              getattr(so, "nlp_solver_max_iter", 20))
    ws = check_warm_start("solver_options.qp_solver_warm_start",
                          getattr(so, "qp_solver_warm_start", 0) or 0)
    ev = bool(getattr(so, "eval_residual_at_max_iter", False) or False)
    step = getattr(so, "globalization_fixed_step_length", _MISSING)
    if step is _MISSING:
        step = getattr(so, "nlp_solver_step_length", 1.0)
    return SqpOptions(tol=tol, qp_tol=qp_tol, max_iter=max_iter, qp_warm_start=ws,
                      eval_residual_at_max_iter=ev, step_length=float(step))
