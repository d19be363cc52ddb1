r"""What acados' own SQP hands to its QP solver, and which ``solver_options`` our loop honours.

:class:`~l4acados.controllers.residual_learning_mpc.ResidualLearningMPC` drives an
``SQP_RTI`` solver through ``rti_phase`` 1/2 in a Python loop. acados' ``SQP`` does more than
repeat that pair: read from its C source (``ocp_nlp_sqp.c`` and ``ocp_nlp_common.c`` of the
PyPI build's era and of v0.6.0), per solve it

- gives the QP solver the NLP tolerances: ``qp_tol_X = tol_X`` at creation and at every
  ``options_set("tol_X")``, then the explicit ``qp_solver_tol_X`` where one is given (and
  later ``options_set("qp_tol_X")``), for ``X`` in stat, eq, ineq, comp;
- cold-starts the first QP of a solve and warm-starts the QPs of iterations ``i ≥ 1`` with
  ``qp_solver_warm_start``;
- tests convergence at the start of iteration ``i`` (after linearizing at the iterate
  :math:`w_i`): status 0 when ``res_stat < tol_stat``, ``res_eq < tol_eq``,
  ``res_ineq < tol_ineq`` and ``res_comp < tol_comp`` (strict), status 1 on a NaN residual;
  after ``max_iter`` QPs it stops with status 2 without linearizing again (unless
  ``eval_residual_at_max_iter``); a QP status other than 0 (success) or 2 (QP maximum
  iterations) stops with status 4, the failed QP counted in ``sqp_iter``.

The SQP_RTI solver we drive gets none of the SQP-only settings from its generated code, so the
loop applies them itself (:func:`sqp_options`); what it cannot reproduce is refused
(:func:`check_loop_options`, the tables ``_REFUSED_SQP`` and ``_REFUSED_BOTH`` below; the
table of every option for users: the docs, *Concepts*, "When the iterates are acados'").

``options_set`` on the controller: ``tol_X`` (NLP and QP tolerance, as acados), ``qp_tol_X``
(QP only), ``max_iter`` / ``nlp_solver_max_iter``, ``qp_warm_start``; tolerances must be
positive finite numbers; the run-time names of refused options (acados 0.6's
``as_rti_level``, ``with_adaptive_levenberg_marquardt``, ``warm_start_first_qp_from_nlp``)
are refused there too (:func:`check_runtime_option`). acados' ``ocp_nlp_sqp`` also tests a
cost value against ``tol_unbounded`` (-1e10), which ``FIXED_STEP`` never updates; the loop
does not.

Everything here is pure: no acados call, nothing built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from l4acados.errors import UnsupportedOcpError

__all__ = ["TOL_NAMES", "SqpOptions", "check_loop_options", "check_max_iter",
           "check_runtime_option", "check_tolerance", "check_warm_start", "sqp_options"]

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


def check_max_iter(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name}: expected a non-negative integer, got {value!r}")
    return int(value)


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


def check_loop_options(so, nlp_solver_type: str) -> None:
    """Refuse ``solver_options`` the loop cannot honour (:class:`UnsupportedOcpError`)."""
    table = _REFUSED_BOTH + (_REFUSED_SQP if nlp_solver_type == "SQP" else ())
    for name, is_default, what in table:
        value = getattr(so, name, _MISSING)
        if value is _MISSING:  # this acados has no such option
            continue
        if not is_default(value):
            raise UnsupportedOcpError(
                f"solver_options.{name} = {value!r} is not supported by ResidualLearningMPC "
                f"({nlp_solver_type}): acados would do {what}, which the rti_phase loop cannot "
                f"reproduce; leave it at its default")


#: ``options_set`` names (acados >= 0.4) of refused ``solver_options`` -> their names there
_RUNTIME_NAMES = {"as_rti_level": "as_rti_level",
                  "with_adaptive_levenberg_marquardt": "with_adaptive_levenberg_marquardt",
                  "warm_start_first_qp_from_nlp": "nlp_solver_warm_start_first_qp_from_nlp"}


def check_runtime_option(field_: str, value: Any, nlp_solver_type: str) -> None:
    """Refuse at ``options_set`` what :func:`check_loop_options` refuses in
    ``solver_options`` (:class:`UnsupportedOcpError`); other fields pass."""
    name = _RUNTIME_NAMES.get(field_)
    if name is None:
        return
    table = _REFUSED_BOTH + (_REFUSED_SQP if nlp_solver_type == "SQP" else ())
    for option, is_default, what in table:
        if option == name and not is_default(value):
            raise UnsupportedOcpError(
                f"options_set({field_!r}, {value!r}) is not supported by ResidualLearningMPC "
                f"({nlp_solver_type}): acados would do {what}, which the rti_phase loop cannot "
                f"reproduce; leave it at its default")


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
