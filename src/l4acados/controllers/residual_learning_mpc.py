r"""Residual-learning MPC: acados SQP / SQP-RTI with an external residual model.

Dynamics :math:`x_{k+1} = F(x_k, u_k) + B_d\, g(x_k, u_k)` with :math:`F` the nominal
discretized model of an ordinary ``AcadosOcp`` and :math:`g` a :class:`ResidualModel`,
called **once** per SQP iteration on all stages, ``Z (N, nz)``. This is the engine
(:mod:`l4acados.controllers.engine`, where the iteration and acados' SQP termination are
described) with one instance, on the direct path of the C exchange; the supported
``solver_options`` are listed in :mod:`l4acados.controllers._sqp_options`. Under a
Gauss-Newton Hessian the iterates, iteration counts and statuses are those of acados on the
same model.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from l4acados._setters import as_real
from l4acados.controllers.engine import Engine, check_evaluation_shapes, check_hooks
from l4acados.errors import ShapeError, SolverError
from l4acados.models.base import ResidualEvaluation, ResidualModel
from l4acados.terms import Term
from l4acados.transform import Linearization

__all__ = ["PreparationHook", "ResidualLearningMPC", "SolverStats", "check_evaluation_shapes"]


class PreparationHook(Protocol):
    """Runs after acados' preparation phase and before the QP of every SQP iteration.

    ``after_preparation`` may take a keyword ``evaluations``: then it also gets the
    evaluation of every term with a model, ``{term: ResidualEvaluation}``.
    """

    needs_covariance: bool

    def after_preparation(self, mpc: ResidualLearningMPC, Z: np.ndarray,
                          evaluation: ResidualEvaluation | None) -> None: ...


@dataclass
class SolverStats:
    """Statistics of the last :meth:`ResidualLearningMPC.solve` (or prepare/feedback).

    acados' fields (``sqp_iter``, residuals per iteration, QP status and iterations per SQP
    iteration) next to our time split. :meth:`as_dict` adds ``statistics``, laid out as
    acados' ``get_stats("statistics")`` of an SQP solver: ``(8, sqp_iter + 1)``, rows
    ``iter, res_stat, res_eq, res_ineq, res_comp, qp_status, qp_iter, alpha``; column ``j``
    holds the residuals of iterate ``j`` (NaN where the loop did not evaluate them, e.g. the
    last iterate after ``max_iter`` QPs) and the QP that led to it (zeros in column 0).
    """

    sqp_iter: int = 0
    status: int = 0  #: acados' status (0 also when a QP stopped at its iteration limit)
    #: KKT residuals (stat, eq, ineq, comp) per iteration
    residuals: list[np.ndarray] = field(default_factory=list)
    qp_status: list[int] = field(default_factory=list)  #: per QP solved
    qp_iter: list[int] = field(default_factory=list)  #: per QP solved
    step_length: float = 1.0  #: alpha of every (FIXED_STEP) iteration
    time_residual_model: float = 0.0  #: s, batched model calls
    time_parameters: float = 0.0  #: s, reading the iterate, packing parameters
    time_nominal: float = 0.0  #: s, nominal sensitivities outside acados (external mode)
    time_preparation: float = 0.0  #: s, parameter write and acados rti_phase 1
    time_hooks: float = 0.0  #: s, preparation hooks (covariance propagation)
    time_feedback: float = 0.0  #: s, acados rti_phase 2 (QP)
    #: QPs of this solve that stopped unconverged (QP status != 0, e.g. 2 at
    #: ``qp_solver_iter_max``); ``None`` with ``check_qp_convergence = False``
    qp_unconverged: int | None = 0
    #: the same since construction or ``reset_qp_unconverged()``
    qp_unconverged_total: int | None = 0

    @property
    def time_total(self) -> float:
        return sum(getattr(self, k) for k in _TIMES)

    def statistics(self) -> np.ndarray:
        """acados' SQP statistics table ``(8, sqp_iter + 1)`` (see the class docstring)."""
        n = self.sqp_iter + 1
        S = np.zeros((8, n))
        S[0] = np.arange(n)
        S[1:5] = np.nan
        res = np.array(self.residuals).reshape(-1, 4)[:n]
        S[1:5, : res.shape[0]] = res.T
        m = min(len(self.qp_status), n - 1)
        S[5, 1 : m + 1] = self.qp_status[:m]
        S[6, 1 : m + 1] = self.qp_iter[:m]
        S[7, 1 : m + 1] = self.step_length
        return S

    def as_dict(self) -> dict[str, Any]:
        return {"sqp_iter": self.sqp_iter, "status": self.status,
                "residuals": np.array(self.residuals).reshape(-1, 4),
                "qp_status": np.array(self.qp_status, dtype=int),
                "qp_iter": np.array(self.qp_iter, dtype=int),
                "qp_unconverged": self.qp_unconverged,
                "qp_unconverged_total": self.qp_unconverged_total,
                "statistics": self.statistics(), **{k: getattr(self, k) for k in _TIMES},
                "time_total": self.time_total}


_TIMES = tuple(k for k in SolverStats.__dataclass_fields__ if k.startswith("time_"))


class ResidualLearningMPC(Engine):
    """acados OCP solver for ``x⁺ = F(x, u) + B g(x, u)`` with an external residual ``g``.

    Parameters
    ----------
    ocp:
        An ordinary ``AcadosOcp`` for the nominal model (ERK / IRK continuous explicit or
        implicit dynamics, or DISCRETE), with its own parameters, costs and constraints.
        It is not modified.
    B:
        ``(nx, ng)`` map of the residual onto the state; default identity ``(nx, nx)``.
    residual_model:
        A :class:`ResidualModel` of ``z = [x, u]`` with ``ng`` outputs; ``None`` solves the
        nominal problem.
    linearization:
        ``"embedded"`` (nominal model inside acados, residual linearization as parameters)
        or ``"external"`` (affine dynamics ``A x + B u + c`` as parameters, nominal
        sensitivities from an acados integrator per stage).
    use_cython:
        acados' Python interface of the built solvers: ``True`` Cython, ``False`` ctypes,
        ``None`` (default): ctypes for the OCP solver (driven through the C exchange; no
        Cython wrapper to compile) and Cython for the integrators of
        ``linearization="external"`` (called per stage). Pass ``True`` when your own code
        calls the solver's methods often (the README has the cost per call).
    cache_dir:
        Where generated code and builds go; default per user, or ``$L4ACADOS_CACHE_DIR``.
    hooks:
        :class:`PreparationHook` objects run between preparation and feedback.
    extra_files:
        Extra sources for the code export directory (used for custom update functions).
    nominal_sensitivities:
        External mode only: ``"integrator"`` (an ``AcadosSimSolver`` call per stage, as in
        the paper) or ``"casadi"`` (the same ERK scheme as one CasADi function mapped over
        all stages: one call per iteration; ERK and DISCRETE models). DISCRETE models
        always use the CasADi path.
    terms:
        Further :class:`~l4acados.terms.Term` objects (e.g. learned cost or
        constraint terms), transformed after the built-in ones and evaluated and packed
        every iteration.

    Attributes: ``N, nx, nu, nz, ng, B, residual_model, linearization, layout`` (the
    :class:`~l4acados.transform.ParameterLayout`), ``stage_layout`` (every block),
    ``terms``, ``nominal``, ``solver``, ``build_info``, ``build_infos``, ``hooks``,
    ``last_evaluation`` (the dynamics residual's) and ``last_evaluations`` (per term).

    Unconverged QPs: a QP stopped at ``qp_solver_iter_max`` still gives acados' status 0;
    they are counted, ``get_stats("qp_unconverged")`` for the last solve and
    :attr:`qp_unconverged_total` (reset by :meth:`reset_qp_unconverged`), the first of a run
    warns with :class:`~l4acados.errors.QPNotConvergedWarning`;
    ``check_qp_convergence = False`` switches this off (the engine's module docstring).
    """

    def __init__(self, ocp: Any, B: np.ndarray | None = None,
                 residual_model: ResidualModel | None = None, *,
                 linearization: Linearization = "embedded", use_cython: bool | None = None,
                 cache_dir: str | os.PathLike | None = None,
                 hooks: Sequence[PreparationHook] = (),
                 extra_files: Mapping[str, str] | None = None,
                 nominal_sensitivities: Literal["integrator", "casadi"] = "integrator",
                 terms: Sequence[Term] = ()):
        hooks = check_hooks(hooks)
        self._build(ocp, 1, B, residual_model, linearization=linearization, terms=terms,
                    use_cython=use_cython, cache_dir=cache_dir, extra_files=extra_files,
                    nominal_sensitivities=nominal_sensitivities, backend="single",
                    num_threads=1, isolate=False)
        self._hooked(hooks)

    # --------------------------------------------------------------- iteration
    def feedback(self, *, raise_on_failure: bool = True) -> int:
        """QP solve and step (``rti_phase 2``); returns the acados status."""
        if self._any_prepared:  # (_feedback_prepared's single path, one frame less)
            status = self._feedback_one()
            self.stats.sqp_iter += 1
        else:
            status = self._feedback_prepared()
        if status and raise_on_failure:
            raise SolverError(status, where="feedback")
        return status

    def solve(self, *, raise_on_failure: bool = True) -> int:
        """SQP_RTI: one iteration (preparation, if not done yet, and feedback).

        SQP: iterate as acados' SQP (module docstring): status 0 when all KKT residuals are
        below tolerance, 2 (MAXITER) after ``nlp_solver_max_iter`` QPs, 4 (QP_FAILURE) when
        a QP fails, 1 on a NaN residual.
        """
        where = self._solve()
        status = self._mv0[0][0]
        if status != 0 and raise_on_failure:
            raise SolverError(status, where=where)
        return status

    def solve_for_x0(self, x0: np.ndarray, *, raise_on_failure: bool = True) -> np.ndarray:
        """Fix the initial state to ``x0`` (nx,), solve, and return ``u0`` (nu,)."""
        if x0 is None:  # (numpy would make it a NaN)
            raise TypeError(f"x0: expected an array of shape ({self.nx},), got None")
        x0 = as_real(x0, "x0").ravel()
        if x0.shape != (self.nx,):
            raise ShapeError(f"x0: expected shape ({self.nx},), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ShapeError(f"x0: expected finite values, got {x0}")
        if not self._x0_all:  # stage 0 must bound every state (constraints.x0)
            self._check_x0_fixable()
        self._be.set_x0(x0[None])  # through the C exchange (acados' set where it cannot)
        self.solve(raise_on_failure=raise_on_failure)
        return self._be.get(0, "u")[0]

    # ------------------------------------------------------------ pass-through
    def get(self, stage: int, field_: str) -> np.ndarray:
        """Like ``AcadosOcpSolver.get``; ``"p"`` returns the user's own parameters.
        ``stage`` in ``[0, N]`` (else ``IndexError``), as for the setters."""
        stage = self._check_stage(stage)
        if field_ == "p":
            return self._P[0, stage, self.layout.user].copy()
        return self.solver.get(stage, field_)

    def set(self, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.set``; ``"p"`` sets the user's own parameters only."""
        if field_ == "p":
            self._set_user_params(0, self._check_stage(stage), value, "")
            return
        self._forward(0, "set", stage, field_, value)

    def cost_set(self, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.cost_set`` (``yref``, ``W``, ...) at ``stage``."""
        self._forward(0, "cost_set", stage, field_, value)

    def constraints_set(self, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.constraints_set`` (``lbx``, ``ubu``, ...) at ``stage``."""
        self._forward(0, "constraints_set", stage, field_, value)

    def get_stats(self, field_: str | None = None) -> Any:
        """Statistics of the last solve (or preparation + feedback): ``sqp_iter``,
        ``status``, ``residuals`` ``(n, 4)`` per evaluated iterate, ``qp_status`` and
        ``qp_iter`` per QP, ``qp_unconverged`` (how many of those QPs stopped unconverged,
        QP status != 0, although ``status`` may be 0: see :class:`SolverStats`),
        ``qp_unconverged_total``, ``statistics`` (acados' SQP table) and the time split
        [s]. With ``field_`` (as acados' ``get_stats(field)``) that entry alone."""
        return self._get_stats(field_)

    def _stats_dict(self) -> dict[str, Any]:
        e, qp = self.stats, self.stats.qp[0]
        if self._nlp_solver_type == "SQP_RTI" and self._sqp_iter[0] == 1 and not qp:
            qp.append(self._last_qp_info(0))  # the one QP of this RTI iteration
        return SolverStats(int(self._sqp_iter[0]), int(self.status[0]),
                           [r[0] for r in e.residuals], [q[0] for q in qp], [q[1] for q in qp],
                           self._sqp.step_length, **{k: getattr(e, k) for k in _TIMES}
                           ).as_dict()

    def reset_stats(self) -> None:
        """Clear the statistics and the status of the last solve (``qp_unconverged`` too;
        :meth:`reset_qp_unconverged` clears the total)."""
        self.stats.reset(1)
        self._sqp_iter[:] = 0
        self.status[:] = 0
        self._qp_bad[:] = 0
        self._qp_any = False
