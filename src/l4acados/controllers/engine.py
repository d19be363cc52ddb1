r"""The SQP / SQP-RTI engine: ``n >= 1`` instances of one residual-learning OCP.

Dynamics :math:`x_{k+1} = F(x_k, u_k) + B_d\, g(x_k, u_k)` (:class:`ResidualDynamics`)
and any further terms (:mod:`l4acados.terms`) enter acados only through stage
parameters. One SQP iteration of the active instances (paper, Fig. 1):

1. read the iterates ``X (n, N+1, nx)``, ``U (n, N, nu)``, ``Z = [x_k, u_k]_{k<N}``
   ``(n, N, nz)`` (one exchange call per instance, or one for all with acados' batch
   solver);
2. per distinct model: **one** ``evaluate`` on the stacked rows of its terms (the dynamics
   residual: ``(n·N, nz)``, instance-major), split back by term;
3. every term packs its blocks into ``P (n, N+1, np)``; the parameters go to the solvers
   with acados' preparation (``rti_phase 1``) in the same C call;
4. the preparation hooks (e.g. covariance propagation and tightening), then the QP and the
   full step (``rti_phase 2``).

SQP_RTI performs one iteration per solve; SQP repeats them per instance with acados' own
SQP termination (:mod:`l4acados.controllers._sqp_options`: strict ``res < tol``, statuses
0/1/2/4); instances that stop drop out, the others go on. Backends:
:mod:`l4acados.controllers.backends`.

**Unconverged QPs** (the docs, *Concepts*): statuses stay acados' (0 for a QP stopped at
``qp_solver_iter_max``). After every QP its status is read from acados' statistics table
(for one instance by the C exchange with the feedback; else from a view of the table,
:func:`l4acados._compat.last_qp_stats`) and each QP status != 0 is counted per instance,
in the last solve and in :attr:`Engine.qp_unconverged_total`; a run of them whose step
acados applied gets one :class:`~l4acados.errors.QPNotConvergedWarning`.
``check_qp_convergence = False`` turns the reads off.
"""

from __future__ import annotations

import functools
import inspect
import logging
import os
import sys
import time
import warnings
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from math import isfinite
from typing import Any

import numpy as np

from l4acados import _compat
from l4acados._acados import acados_template, quiet
from l4acados._compat import horizon
from l4acados._exchange import QP_UNCONVERGED, install_exchange
from l4acados._native_call import check_pack
from l4acados._setters import as_real, check_field, check_no_nan, check_value, setter_fields
from l4acados.build import BuildInfo, build_ocp_solver
from l4acados.controllers._sqp_options import (
    TOL_NAMES,
    QpWarmStart,
    apply_qp_tolerances,
    check_max_iter,
    check_runtime_option,
    check_step_length,
    check_tolerance,
    check_warm_start,
    sqp_options,
)
from l4acados.controllers.backends import BatchSolverBackend, ListBackend, SingleBackend
from l4acados.errors import (
    AcadosStatus,
    NonFiniteError,
    QPNotConvergedWarning,
    ResidualShapeError,
    ShapeError,
    SolverError,
    UnsupportedOcpError,
)
from l4acados.models.base import (
    ResidualEvaluation,
    ResidualModel,
    check_evaluation_shapes,
    check_model,
    check_model_dimensions,
    validated,
)
from l4acados.nominal_sensitivities import nominal_sensitivities as sensitivities_of
from l4acados.terms import ResidualDynamics, Term, check_terms, split_rows
from l4acados.transform import dynamics_terms, parameter_layout, parametric_ocp

__all__ = ["Engine", "EngineStats", "check_evaluation_shapes", "check_hooks", "stats_field"]

logger = logging.getLogger(__name__)

_NAN = int(AcadosStatus.NAN_DETECTED)
_MAXITER = int(AcadosStatus.MAXITER)
_QP_FLAG = int(QP_UNCONVERGED)
_F64 = np.dtype(np.float64)
_vdot = np.vdot  # (flattens both arguments: one call for a whole array)
#: ``tol_X`` / ``qp_tol_X`` -> (is the NLP tolerance, index in TOL_NAMES)
_TOL_FIELDS = {f"{q}tol_{n}": (not q, i) for q in ("", "qp_") for i, n in enumerate(TOL_NAMES)}


@dataclass
class EngineStats:
    """Time split [s] and per-iteration records of the last solve (all instances)."""

    sqp_iter: int = 0  #: batched iterations (preparation + feedback rounds)
    time_residual_model: float = 0.0
    time_parameters: float = 0.0  #: reading iterates, packing parameters
    time_nominal: float = 0.0  #: external mode: nominal sensitivities outside acados
    time_preparation: float = 0.0  #: parameter write + acados rti_phase 1
    time_hooks: float = 0.0
    time_feedback: float = 0.0  #: acados rti_phase 2
    time_residuals: float = 0.0  #: SQP: KKT residuals for the convergence test
    residuals: list[np.ndarray] = field(default_factory=list)  #: (n, 4) per iteration
    #: per instance: (qp_status, qp_iter) of every QP it solved in the SQP loop
    qp: list[list[tuple[int, int]]] = field(default_factory=list)

    def reset(self, n: int) -> None:
        self.sqp_iter = 0
        self.time_residual_model = self.time_parameters = self.time_nominal = 0.0
        self.time_preparation = self.time_hooks = self.time_feedback = 0.0
        self.time_residuals = 0.0
        if self.residuals:
            self.residuals = []
        if len(self.qp) != n or any(self.qp):
            self.qp = [[]] if n == 1 else [[] for _ in range(n)]


def stats_field(stats: dict[str, Any], field_: str) -> Any:
    """``stats[field_]`` of a front's ``get_stats()``, or a ``KeyError`` naming the fields
    there are."""
    try:
        return stats[field_]
    except KeyError:
        raise KeyError(f"get_stats: unknown field {field_!r}; expected one of "
                       f"{', '.join(sorted(stats))}") from None


def check_B(B, nx: int, model: ResidualModel | None, ng: str = "ng") -> np.ndarray | None:
    """``B (nx, ng)`` (identity by default) for ``model``; ``None`` without a model
    (``ng``: how errors name the residual's width)."""
    if model is None:
        if B is not None:
            raise ValueError("B given without a residual_model")
        return None
    B = np.eye(nx) if B is None else np.asarray(B, dtype=float)
    if B.ndim != 2 or B.shape[0] != nx or B.shape[1] < 1:
        raise ShapeError(f"B: expected shape ({nx}, {ng}) with {ng} >= 1, got {B.shape}")
    if not np.all(np.isfinite(B)):
        raise ShapeError("B: expected finite entries")
    if model.output_dim is not None and model.output_dim != B.shape[1]:
        raise ResidualShapeError(f"residual_model has {model.output_dim} outputs, but B has "
                                 f"{B.shape[1]} columns: expected them equal")
    return B


def check_hooks(hooks: Any) -> tuple[Any, ...]:
    """``hooks`` as a tuple of preparation hooks (``after_preparation`` and
    ``needs_covariance``), checked before anything is built."""
    if isinstance(hooks, (str, bytes)) or not isinstance(hooks, Sequence):
        raise TypeError(f"hooks: expected a sequence of preparation hooks, got "
                        f"{type(hooks).__name__}")
    for h in hooks:
        if not callable(getattr(h, "after_preparation", None)) or not (
                hasattr(type(h), "needs_covariance")  # (a property may need the build)
                or "needs_covariance" in getattr(h, "__dict__", ())):
            raise TypeError(f"hooks: expected objects with after_preparation(...) and "
                            f"needs_covariance, got {type(h).__name__}")
    return tuple(hooks)


def check_choice(what: str, value: Any, choices: Sequence[str]) -> str:
    """``value`` if it is one of ``choices``, else a ``ValueError`` naming them."""
    if value not in choices:
        names = [repr(c) for c in choices]
        raise ValueError(f"{what}: expected {', '.join(names[:-1])} or {names[-1]}, got "
                         f"{value!r}")
    return value


def takes_evaluations(hook: Any) -> bool:
    """Whether ``hook.after_preparation`` accepts the keyword ``evaluations``."""
    try:
        return "evaluations" in inspect.signature(hook.after_preparation).parameters
    except (TypeError, ValueError):
        return False


class Engine:
    """The loop of the module docstring for ``n`` instances (the fronts subclass it).

    Built from a nominal ``AcadosOcp``: the built-in terms (:func:`dynamics_terms`) and the
    user's ``terms`` transform it (:func:`parametric_ocp`), the C exchange becomes its
    custom update, and ``backend`` (``"single"`` for ``n = 1``, ``"list"``, ``"batch"``)
    gives the solvers. ``isolate``: a failing instance only gets its status (the batch);
    otherwise failures raise (the single controller).
    """

    _batched = False  #: the batch front (its results carry the instance axis)

    def _build(self, ocp: Any, n: int, B, residual_model, *, linearization, terms,
               use_cython: bool | None, cache_dir, extra_files, nominal_sensitivities,
               backend: str, num_threads: int, isolate: bool) -> None:
        at = acados_template()
        if not isinstance(ocp, at.AcadosOcp):
            raise TypeError(f"ocp: expected an acados_template.AcadosOcp, got {type(ocp).__name__}")
        check_model(residual_model)
        if use_cython is not None and not isinstance(use_cython, (bool, np.bool_)):
            raise TypeError(f"use_cython: expected True, False or None, got {use_cython!r}")
        if ocp.model.x is None or ocp.model.u is None:
            raise UnsupportedOcpError("ocp.model.x and ocp.model.u must be set")
        nx, nu = int(ocp.model.x.shape[0]), int(ocp.model.u.shape[0])
        try:
            N = horizon(ocp)
        except ValueError as exc:
            raise UnsupportedOcpError(str(exc)) from None
        if N < 1:
            raise UnsupportedOcpError(f"a horizon N >= 1 expected (solver_options.N_horizon "
                                      f"or dims.N), got {N}")
        self.n, self.N, self.nx, self.nu, self.nz = n, N, nx, nu, nx + nu
        #: the states stage 0 bounds (``constraints.idxbx_0``): ``solve_for_x0`` needs all
        self._idxbx_0 = np.asarray(getattr(ocp.constraints, "idxbx_0", ()), dtype=int).ravel()
        self._x0_all = self._idxbx_0.size == nx
        self.B = check_B(B, nx, residual_model)
        self.ng = 0 if self.B is None else self.B.shape[1]
        check_model_dimensions(residual_model, self.nz, self.ng)  # before anything is built
        self.linearization = linearization
        user_terms = check_terms(terms, N)
        so = ocp.solver_options
        self._nlp_solver_type = so.nlp_solver_type
        self._sqp = sqp_options(so)  # refuses what the loop cannot honour, before building
        check_choice("nominal_sensitivities", nominal_sensitivities, ("integrator", "casadi"))
        t0 = time.perf_counter()
        self.nominal, builtin = dynamics_terms(ocp, self.B, linearization, residual_model)
        self._dyn: ResidualDynamics = builtin[0]
        self.terms: tuple[Term, ...] = (*builtin, *user_terms)
        new_ocp, self.stage_layout = parametric_ocp(ocp, self.terms)
        self.layout = parameter_layout(self.stage_layout, linearization, nx, nu, self.ng)
        npt = self.stage_layout.np_total
        if callable(extra_files):  # sources that depend on the transformed OCP
            extra_files = extra_files(new_ocp)
        files = install_exchange(new_ocp, N, nx, nu, npt, dict(extra_files or {}))
        if backend == "batch":
            _compat.set_batch_functionality(new_ocp)
            use_cython = False
        self._setter_fields = setter_fields(new_ocp)
        self.solver, self.build_info = build_ocp_solver(
            new_ocp, use_cython=use_cython, cache_dir=cache_dir, extra_files=files)
        self.build_infos: list[BuildInfo] = [self.build_info]
        if backend == "single":
            self._be = SingleBackend(self.solver, N, nx, nu, npt)
        elif backend == "list":
            self._be = ListBackend([self.solver] + [self._clone_solver() for _ in range(n - 1)],
                                   N, nx, nu, npt)
        else:
            bs = _compat.load_batch_solver(self.solver, n, num_threads)
            self._be = BatchSolverBackend(bs, N, nx, nu, npt)
        self.solvers: tuple[Any, ...] = self._be.solvers
        self._sims: list[Any] = []
        if linearization == "external":
            self._dyn.sensitivities, self._sims, infos = sensitivities_of(
                self.nominal, ocp, self.layout.np_user, nominal_sensitivities,
                use_cython=use_cython, cache_dir=cache_dir, isolate=isolate)
            self.build_infos += infos
        logger.info("%s ready in %.2f s", type(self).__name__, time.perf_counter() - t0)
        self._setup_loop(isolate, new_ocp.parameter_values)

    def _setup_loop(self, isolate: bool, defaults: np.ndarray) -> None:
        n, N, nx, nz = self.n, self.N, self.nx, self.nz
        be = self._be
        self._isolate = isolate
        self._P = be.params  # (n, N+1, np)
        self._P[:] = defaults
        it = be.iterate  # (n, N nz + nx)
        rs, es = it.strides[0], it.itemsize
        self._Z = it[:, : N * nz].reshape(n, N, nz)
        self._X = np.lib.stride_tricks.as_strided(it, (n, N + 1, nx), (rs, nz * es, es),
                                                  writeable=False)
        self._U = np.lib.stride_tricks.as_strided(it[:, nx:], (n, N, self.nu),
                                                  (rs, nz * es, es), writeable=False)
        for t in self.terms:
            if t.constant:
                t.pack(self._P, self._X, self._U, None, None)
        for i, s in enumerate(self.solvers):
            for k in range(N + 1):
                s.set(k, "p", self._P[i, k])
        self._qp_warm = [QpWarmStart() for _ in self.solvers]
        if self._nlp_solver_type == "SQP":
            self._apply_qp_tolerances()
        self.status = np.zeros(n, dtype=int)
        self._sqp_iter = np.zeros(n, dtype=int)
        self._prepared = np.zeros(n, dtype=bool)
        self._any_prepared = False  # == self._prepared.any(), kept as a Python bool
        # instance 0's status, SQP iterations and prepared flag as memoryviews of those
        # arrays (the single path's writes: half the cost of numpy's item assignment)
        self._mv0 = (memoryview(self.status), memoryview(self._sqp_iter),
                     memoryview(self._prepared))
        self._all = np.arange(n)
        self._in_sqp = False
        self.stats = EngineStats()
        self.stats.reset(n)
        # unconverged QPs (module docstring): per instance in the current solve, in total,
        # and whether a run of them was warned about; Python bools mirror .any()
        self._qp_check = True
        self._qp_tables: list[Any] = [None] * n
        ref = weakref.ref(self)  # (the solvers do not keep the engine alive)

        def rebind(i: int) -> None:
            if (eng := ref()) is not None:
                eng._qp_bind(i)

        for i, s in enumerate(self.solvers):
            self._qp_bind(i)
            if isinstance(self._qp_tables[i], np.ndarray):  # a view: bound again on new memory
                _compat.on_new_memory(s, functools.partial(rebind, i))
        self._qp_bad = np.zeros(n, dtype=int)
        self._qp_total = np.zeros(n, dtype=int)
        self._qp_warned = np.zeros(n, dtype=bool)
        self._qp_any = self._qp_run = False
        self.hooks: tuple[Any, ...] = ()
        self._hook_calls: tuple[Any, ...] = ()
        self.last_evaluation: ResidualEvaluation | None = None
        self._evs: dict[Term, ResidualEvaluation] = {}
        self._plan()

    def _plan(self) -> None:
        """Which terms are packed, the models to call and the direct path (after a change
        of model too)."""
        N, nz, terms = self.N, self.nz, self.terms
        self._packed = tuple(t for t in terms if not t.constant and (
            t.model is not None or t is not self._dyn or self.linearization == "external"))
        self._terminal = any(N in t.stages for t in terms if not t.constant)
        groups: dict[int, tuple[ResidualModel, list[Term]]] = {}
        for t in terms:
            if t.model is not None:
                groups.setdefault(id(t.model), (t.model, []))[1].append(t)
        self._groups = tuple((m, tuple(ts)) for m, ts in groups.values())
        self._models = tuple(m for m, _ in self._groups)
        # the models whose on_new_sampling_time is not the base class' no-op
        base = ResidualModel.on_new_sampling_time
        self._renewing = tuple(m for m in self._models if type(m).on_new_sampling_time
                               is not base or "on_new_sampling_time" in getattr(m, "__dict__", ()))
        # n = 1 and the dynamics residual the only term, with a model: the lean path, the
        # model's own _evaluate with its wrapper's checks done here at a lower price
        # (finiteness of Z tested by the C exchange as it reads it; shapes, C order and
        # finiteness of value and Jacobian in one compiled call, l4acados._native_call,
        # or numpy; what is not plainly right goes through the wrapper's check, for its
        # conversion or its error)
        model, ng = self._dyn.model, self.ng
        self._single = isinstance(self._be, SingleBackend)
        if self._single:
            self._prepare1, self._feedback1 = self._be.phase_calls(self._terminal)
            self._feedback_one = self._single_feedback()
        lean = (self._single and model is not None and self._packed == (self._dyn,)
                and len(self._groups) == 1 and not self._dyn.needs_hessian()
                and type(model).evaluate is ResidualModel.evaluate
                and model.input_dim in (None, nz) and model.output_dim in (None, ng))
        self._prepare = self._lean_preparation() if lean else self._prepare_all

    @property
    def last_evaluations(self) -> dict[Term, ResidualEvaluation]:
        """The evaluation of every term with a model at the last preparation (rows of the
        instances prepared then)."""
        return self._evs

    @property
    def residual_model(self) -> ResidualModel | None:
        """The dynamics residual's model; may be replaced by another of the same output
        width (e.g. after retraining), not added to or removed from a controller."""
        return self._dyn.model

    @residual_model.setter
    def residual_model(self, model: ResidualModel | None) -> None:
        check_model(model)
        if (model is None) != (self._dyn.model is None):
            raise ValueError("residual_model: a controller built with (without) a model "
                             "takes another model (None) only")
        if model is not None:  # as at construction: widths against z and B
            check_B(self.B, self.nx, model)
            check_model_dimensions(model, self.nz, self.ng)
        self._dyn.model = model
        self._plan()

    # ------------------------------------------------------------------ fronts
    def preparation(self) -> None:
        """Read the iterates, one call per model, parameters, acados' preparation phase and
        the hooks, for every instance. Outside the SQP loop this starts a new sampling
        time: the statistics and the statuses of earlier failures are cleared."""
        if not self._in_sqp:
            self._begin_sampling_time()
            self._prepare(None)
        else:
            self._prepare(None if self.n == 1 else (self.status == 0).nonzero()[0])

    def _feedback_prepared(self) -> int | None:
        """The QP phase of every prepared instance; ``RuntimeError`` when none is (unless
        every instance of an isolating batch has failed). One instance: its status."""
        if not self._any_prepared:
            if self._isolate and (self.status != 0).all():
                return None
            raise RuntimeError("feedback() called before preparation()")
        if self._single:
            status = self._feedback_one()
            self.stats.sqp_iter += 1
            return status
        idx = self._prepared.nonzero()[0]
        self._feedback(None if idx.size == self.n else idx)
        self.stats.sqp_iter += 1
        return None

    def _solve(self) -> str:
        """SQP_RTI: one iteration (preparation, if not done yet, and feedback); SQP: the
        loop of the module docstring. Returns where it ran (``"feedback"``, ``"SQP"``)."""
        if self._nlp_solver_type == "SQP_RTI":
            if not self._any_prepared:
                self.preparation()
            elif not self._single:
                # instances reset since the preparation (status 0, not prepared) get
                # theirs now: one iteration for every instance that has not failed
                todo = np.flatnonzero(~self._prepared & (self.status == 0))
                if todo.size:
                    self._prepare(todo)
            self._feedback_prepared()
            return "feedback"
        if not self._any_prepared:
            self._begin_sampling_time()
        self._run_sqp()
        return "SQP"

    def _hooked(self, hooks: Sequence[Any]) -> None:
        """Install the front's ``hooks``, called after every preparation as
        ``after_preparation(front, active, Z, evaluation)`` (batch, or a hook with
        ``per_instance = True``) or ``(front, Z[0], evaluation)`` (one controller), with the
        keyword ``evaluations`` (per term) where it takes it; their ``needs_covariance``
        asks the dynamics model for a covariance."""
        self.hooks = tuple(hooks)

        def bind(h):
            after = h.after_preparation
            kw = (lambda: {"evaluations": self._evs}) if takes_evaluations(h) else dict
            if self._batched or getattr(h, "per_instance", False):
                return lambda a, Z, ev: after(self, a, Z, ev, **kw())
            return lambda a, Z, ev: after(self, Z[0], ev, **kw())

        self._hook_calls = tuple(bind(h) for h in self.hooks)

    def get_residuals(self) -> np.ndarray:
        """KKT residuals ``(stat, eq, ineq, comp)`` at the current iterate: ``(4,)`` for
        one controller, ``(n_batch, 4)`` for a batch."""
        with quiet():
            R = np.array([self._residuals_of(i) for i in range(self.n)])
        return R[0] if not self._batched else R

    def stage_parameters(self) -> np.ndarray:
        """A copy of every stage's whole parameter vector as last handed to acados (the
        user's ``p`` and the terms' blocks, :attr:`stage_layout`): ``(N+1, np_total)``
        for one controller, ``(n_batch, N+1, np_total)`` for a batch."""
        return (self._P if self._batched else self._P[0]).copy()

    def get_solution(self) -> tuple[np.ndarray, np.ndarray]:
        """The current iterate: ``X (N+1, nx)``, ``U (N, nu)`` for one controller,
        ``X (n_batch, N+1, nx)``, ``U (n_batch, N, nu)`` for a batch."""
        self._be.read(None)
        X, U = self._X.copy(), self._U.copy()
        return (X, U) if self._batched else (X[0], U[0])

    def read_iterates(self) -> np.ndarray:
        """A copy of every instance's ``Z = [x_k, u_k]_{k<N}``, ``(n, N, nz)``."""
        self._be.read(None)
        return self._Z.copy()

    def solver_phase(self, rti_phase: int) -> np.ndarray:
        """acados' phase ``rti_phase`` (1 or 2) of every instance alone (no model, no
        parameters: the floor the benchmarks compare against); statuses ``(n,)``."""
        if isinstance(rti_phase, bool) or not isinstance(rti_phase, (int, np.integer)) \
                or rti_phase not in (1, 2):
            raise ValueError(f"rti_phase: expected 1 or 2, got {rti_phase!r}")
        return self._be.phase(None, int(rti_phase))

    # ------------------------------------------------------------------ setup
    def _clone_solver(self) -> Any:
        """One more solver instance (own memory and iterate) of the compiled build."""
        s0 = self.solver
        if not isinstance(s0, acados_template().AcadosOcpSolver):  # the Cython interface
            with quiet():
                return type(s0)(self.build_info.model_name, "SQP_RTI", self.N)
        return _compat.load_ctypes_solver(_compat.solver_ocp(s0), "ocp",
                                          self.build_info.directory / "acados_ocp.json")

    # --------------------------------------------------------------- iteration
    def _begin_sampling_time(self) -> None:
        """New statistics and statuses; every model's ``on_new_sampling_time``."""
        st = self.stats
        st.reset(self.n)
        if self._qp_any:
            self._qp_bad.fill(0)
            self._qp_any = False
        if self.n == 1:  # (a scalar write is cheaper than a fill)
            mv = self._mv0
            mv[0][0] = mv[1][0] = 0
        else:
            self.status.fill(0)
            self._sqp_iter.fill(0)
        if self._renewing:
            t0 = time.perf_counter()
            for m in self._renewing:
                m.on_new_sampling_time()
            st.time_residual_model += time.perf_counter() - t0

    def _prepare_all(self, active: np.ndarray | None) -> None:
        """Preparation of the instances ``active`` (``None``: all): read the iterates,
        evaluate, pack, acados' preparation, the hooks. Failures set their status
        (``isolate``) or raise. :meth:`_plan` binds it (or the closure of
        :meth:`_lean_preparation`) as ``_prepare``."""
        st, clock, be = self.stats, time.perf_counter, self._be
        t0 = clock()
        be.read(active)
        if active is None:
            Z, X, U = self._Z.copy(), self._X, self._U
        else:
            Z, X, U = self._Z[active], self._X[active], self._U[active]
        t1 = clock()
        active, Z, X, U, inputs, evs = self._evaluate_all(active, Z, X, U)
        t2 = clock()
        tn0 = self._dyn.time_nominal
        P = self._P if active is None else self._P[active]
        for t in self._packed:
            t.pack(P, X, U, inputs[t], evs.get(t))
        if active is not None:
            self._P[active] = P
        tn = self._dyn.time_nominal - tn0
        idx = self._all if active is None else active
        if self._isolate and self.linearization == "external":
            bad = ~np.isfinite(P.reshape(P.shape[0], -1)).all(axis=1)
            if bad.any():
                idx, Z, evs = self._drop(idx, Z, evs, ~bad)
                active = idx
        t3 = clock()
        # acados keeps reporting the status of the last QP from the preparation phase
        # (e.g. 4 after a failed QP), so only a NaN in the linearization counts here
        if self._single:  # (a Python int: cheaper than numpy on one status)
            nan = idx.size and self._prepare1() == _NAN
            keep = np.zeros(1, dtype=bool) if nan else None
        else:
            nan = be.prepare(active, self._terminal) == _NAN
            keep = ~nan if nan.any() else None
        t4 = clock()
        if keep is not None and self._isolate:
            idx, Z, evs = self._drop(idx, Z, evs, keep)
        ev = evs.get(self._dyn)
        self.last_evaluation, self._evs = ev, evs
        if idx.size:
            self._prepared[0 if self._single else idx] = True  # (a scalar write: cheaper)
            self._any_prepared = True
            for h in self._hook_calls:
                h(idx, Z, ev)
        st.time_residual_model += t2 - t1
        st.time_parameters += (t1 - t0) + (t3 - t2) - tn
        st.time_nominal += tn
        st.time_preparation += t4 - t3
        st.time_hooks += clock() - t4
        if keep is not None and not self._isolate:
            raise SolverError(_NAN, where="preparation")

    def _lean_preparation(self) -> Any:
        """:meth:`_prepare_all` on the lean path of :meth:`_plan` (one instance, the dynamics
        residual alone): the model's own ``_evaluate``, the wrapper's checks done here at a
        lower price; what it does not cover (a covariance asked for, a non-finite iterate)
        goes to :meth:`_prepare_all`. A closure over what it touches: right after acados'
        C code the caches are cold, and locals cost less than attribute lookups then."""
        N, nz, ng, dyn, P, X, U = self.N, self.nz, self.ng, self._dyn, self._P, self._X, self._U
        model, st, prepared, every = dyn.model, self.stats, self._mv0[2], self._all
        read1, prepare1, raw, pack = self._be.read1, self._prepare1, model._evaluate, dyn.pack
        prepare_all, clock, F64 = self._prepare_all, time.perf_counter, _F64
        Z1 = self._Z[0]
        sv, sj, ndarray = (N, ng), (N, ng, nz), np.ndarray
        pack1 = dyn.pack_one(P)  # (embedded mode: views made once)

        def checked(ev: Any) -> ResidualEvaluation:
            """The wrapper's check: converts, or raises its error."""
            ev = validated(ev, N, nz, model.output_dim, True, False, type(model).__name__)
            self._check_dynamics(ev, N)
            return ev

        # embedded mode, compiled: the checks of value and Jacobian and their packing
        # (with Z as zhat) in one call; else the same in numpy
        native = check_pack() if pack1 is not None else None
        lay, types, P0 = self.stage_layout, (ResidualEvaluation, ndarray, F64), P[0]
        blocks = () if native is None else tuple(
            int(x) for x in (N, ng, nz, lay.np_total, lay["g"].start, lay["G"].start,
                             lay["zhat"].start))

        def prepare_one(active: np.ndarray | None = None) -> None:
            for h in self.hooks:
                if h.needs_covariance:
                    return prepare_all(active)
            t0 = clock()
            if not read1():  # (the exchange tests Z's finiteness)
                return prepare_all(active)  # the wrapper's error, or the status (batch)
            Z = Z1.copy()
            t1 = clock()
            ev = raw(Z, jacobian=True, covariance=False)
            t2 = clock()
            tn = 0.0
            if native is not None:
                if not native(ev, types, Z, P0, blocks):
                    ev = checked(ev)
                    pack1(Z, ev.value, ev.jacobian)
            else:
                v = ev.value if isinstance(ev, ResidualEvaluation) else None
                J = ev.jacobian if v is not None else None
                if not (type(v) is ndarray and v.dtype is F64
                        and (J is None or (type(J) is ndarray and J.dtype is F64))
                        and _finite_f64_numpy(v, sv, J, sj)):  # shapes, C order, finite
                    ev = checked(ev)
                if pack1 is not None:
                    pack1(Z, ev.value, ev.jacobian)
                else:
                    tn0 = dyn.time_nominal
                    pack(P, X, U, Z, ev)
                    tn = dyn.time_nominal - tn0
            t3 = clock()
            nan = prepare1() == _NAN  # (as in _prepare_all)
            t4 = clock()
            self.last_evaluation, self._evs = ev, {dyn: ev}
            if self._hook_calls and not (nan and self._isolate):
                for h in self._hook_calls:
                    h(every, Z[None], ev)
                st.time_hooks += clock() - t4
            st.time_residual_model += t2 - t1
            st.time_parameters += (t1 - t0) + (t3 - t2) - tn
            if tn:
                st.time_nominal += tn
            st.time_preparation += t4 - t3
            prepared[0] = self._any_prepared = True
            if nan:
                if not self._isolate:
                    raise SolverError(_NAN, where="preparation")
                self._fail(every, _NAN)
            return None

        return prepare_one

    def _evaluate_all(self, active, Z, X, U):
        """:meth:`_evaluate` on the rows of ``active``; with ``isolate``, instances whose
        rows give non-finite input or output are found by evaluating them alone, get
        status 1 and drop out. Returns ``active, Z, X, U`` (of the instances left), the
        inputs and the evaluations per term."""
        if not self._groups or (active is not None and not active.size):
            Zrows = Z.reshape(-1, self.nz)
            return (active, Z, X, U, {t: Zrows if t.uses_stage_iterate else t.inputs(X, U)
                                      for t in self._packed}, {})
        try:
            return (active, Z, X, U, *self._evaluate(Z, X, U))
        except NonFiniteError:
            if not self._isolate:
                raise
            idx = self._all if active is None else active
            keep = np.ones(idx.size, dtype=bool)
            for a in range(idx.size):
                try:
                    self._evaluate(Z[a:a + 1], X[a:a + 1], U[a:a + 1])
                except NonFiniteError:
                    keep[a] = False
            if keep.all():
                raise
        self._fail(idx[~keep], _NAN)
        return self._evaluate_all(idx[keep], Z[keep], X[keep], U[keep])

    def _check_dynamics(self, ev: ResidualEvaluation, rows: int) -> None:
        check_evaluation_shapes(ev, rows, self.ng, self.nz, type(self._dyn.model).__name__,
                                "n_batch·N" if self._batched else "N")

    def _drop(self, idx, Z, evs, keep):
        """Status 1 for the instances ``idx[~keep]``; ``idx``, ``Z`` and the evaluations
        of those kept."""
        self._fail(idx[~keep], _NAN)
        return idx[keep], Z[keep], {t: _take(e, keep) for t, e in evs.items()}

    def _fail(self, idx: np.ndarray, status: int) -> None:
        self.status[idx] = status
        self._prepared[idx] = False
        self._any_prepared = bool(self._prepared.any())

    def _evaluate(self, Z: np.ndarray, X: np.ndarray, U: np.ndarray
                  ) -> tuple[dict[Term, Any], dict[Term, ResidualEvaluation]]:
        """Inputs and evaluations of every term, one ``evaluate`` per distinct model."""
        n, N = Z.shape[0], self.N
        Zrows = Z.reshape(n * N, self.nz)
        inputs = {t: Zrows if t.uses_stage_iterate else t.inputs(X, U)
                  for t in self.terms if not t.constant}
        evs: dict[Term, ResidualEvaluation] = {}
        dyn = self._dyn
        for model, terms in self._groups:
            cov = any(t.needs_covariance() for t in terms) or (
                dyn in terms and any(h.needs_covariance for h in self.hooks))
            ins = [inputs[t] for t in terms]
            rows = split_rows([a.shape[0] for a in ins])
            ev = model.evaluate(ins[0] if len(ins) == 1 else np.concatenate(ins),
                                jacobian=True, covariance=cov,
                                hessian=any(t.needs_hessian() for t in terms))
            if ev.value.shape[0] != rows[-1].stop:
                raise ResidualShapeError(f"{type(model).__name__}: value expected "
                                         f"{rows[-1].stop} rows (one per input row), got "
                                         f"shape {ev.value.shape}")
            parts = {terms[0]: ev} if len(terms) == 1 else {
                t: _rows(ev, sl) for t, sl in zip(terms, rows, strict=True)}
            if dyn in parts:
                self._check_dynamics(parts[dyn], n * N)
            evs.update(parts)
        return inputs, evs

    def _feedback(self, active: np.ndarray | None) -> None:
        """The QP phase of ``active`` (``None``: all)."""
        if self._single:
            self._feedback_one()
            return
        t0 = time.perf_counter()
        if active is not None and active.size == self.n:
            active = None
        sel = slice(None) if active is None else active
        status = self._be.feedback(active)
        self.status[sel] = status
        self._sqp_iter[sel] += 1
        self._prepared[sel] = False
        self._any_prepared = active is not None and bool(self._prepared.any())
        self.stats.time_feedback += time.perf_counter() - t0
        if self._qp_check:
            idx = range(self.n) if active is None else active.tolist()
            tabs = self._qp_tables
            qs = [tabs[i][0] for i in idx]
            if self._qp_run or any(qs):
                self._qp_record(idx, qs, status)

    def _single_feedback(self) -> Any:
        """:meth:`_feedback` of the one instance (single backend) as a call without
        arguments returning its status (:meth:`_plan` binds it as ``_feedback_one``; a
        closure: locals cost less than attribute lookups right after acados)."""
        feedback1, last_qp, clock = self._feedback1, self._be.last_qp, time.perf_counter
        (status_, sqp_iter, prepared), st = self._mv0, self.stats

        def feedback_one() -> int:
            t0 = clock()
            status = feedback1()
            q = 0.0
            if status >= _QP_FLAG:  # the exchange read a QP status != 0 from acados' table
                status -= _QP_FLAG
                if self._qp_check:
                    q = last_qp[0]
            status_[0] = status
            sqp_iter[0] += 1
            prepared[0] = self._any_prepared = False
            st.time_feedback += clock() - t0
            if q or self._qp_run:
                self._qp_record((0,), (q,), (status,))
            return status

        return feedback_one

    # ------------------------------------------------------------ QP convergence
    def _qp_bind(self, i: int) -> None:
        """Instance ``i``'s last ``(qp_status, qp_iter)`` (:func:`_compat.last_qp_stats`)."""
        self._qp_tables[i] = _compat.last_qp_stats(self.solvers[i])

    def _qp_record(self, idx: Sequence[int], qp_status: Sequence[float],
                   status: Sequence[int]) -> None:
        """Count the unconverged QPs (``qp_status != 0``) of the instances ``idx`` after
        their feedback (``status``: the calls' statuses), end the runs of the converged
        ones, warn once for the runs this starts."""
        new = []
        for i, q, st in zip(idx, qp_status, status, strict=True):
            if q:
                self._qp_bad[i] += 1
                self._qp_total[i] += 1
                self._qp_any = True
                if st == 0 and not self._qp_warned[i]:  # acados applied the step
                    self._qp_warned[i] = True
                    new.append((i, int(q)))
            elif self._qp_warned[i]:
                self._qp_warned[i] = False
        self._qp_run = bool(self._qp_warned.any())
        if new:
            self._warn_qp(new)

    def _warn_qp(self, new: list[tuple[int, int]]) -> None:
        """One :class:`QPNotConvergedWarning` for the runs of ``(instance, qp_status)`` that
        start now, attributed to the first caller outside this package's controllers."""
        q = new[0][1]
        s = AcadosStatus.from_code(q)
        what = (f"QP status {q} ({'qp_solver_iter_max reached' if q == _MAXITER else s.message})"
                if isinstance(s, AcadosStatus) else f"QP status {q}")
        who = (f"instance{'s' if len(new) > 1 else ''} {', '.join(str(i) for i, _ in new)}: "
               if self._batched else "")
        level, f = 1, sys._getframe(0)
        while f is not None and f.f_code.co_filename.startswith(_HERE):
            f, level = f.f_back, level + 1
        warnings.warn(f"{type(self).__name__}: {who}a QP stopped unconverged with {what} and "
                      f"acados applied its step with status 0; counted in "
                      f"get_stats()['qp_unconverged'] and qp_unconverged_total, not warned "
                      f"again until a QP converges", QPNotConvergedWarning, stacklevel=level)

    @property
    def check_qp_convergence(self) -> bool:
        """Whether every QP's status is read and unconverged QPs are counted and warned
        about (module docstring); ``False``: no reads, the counts read ``None``."""
        return self._qp_check

    @check_qp_convergence.setter
    def check_qp_convergence(self, value: bool) -> None:
        if not isinstance(value, (bool, np.bool_)):
            raise TypeError(f"check_qp_convergence: expected a bool, got {type(value).__name__}")
        self._qp_check = bool(value)
        self._qp_warned.fill(False)  # (a run ends; after switching on, the next one warns)
        self._qp_run = False

    @property
    def qp_unconverged_total(self) -> int | np.ndarray | None:
        """Unconverged QPs (QP status != 0) since construction or
        :meth:`reset_qp_unconverged`: an ``int`` for one controller, ``(n_batch,)`` ints for
        a batch (a copy); ``None`` with ``check_qp_convergence = False``."""
        if not self._qp_check:
            return None
        return self._qp_total.copy() if self._batched else int(self._qp_total[0])

    def reset_qp_unconverged(self) -> None:
        """Zero :attr:`qp_unconverged_total` and end the runs warned about (the next
        unconverged QP warns again)."""
        self._qp_total.fill(0)
        self._qp_warned.fill(False)
        self._qp_run = False

    def _get_stats(self, field_: str | None) -> Any:
        """The fronts' ``get_stats(field_)``: their :meth:`_stats_dict` with the QP counts,
        or one entry (the counts without building the rest: every step may ask)."""
        if field_ == "qp_unconverged":
            return self._qp_unconverged()
        if field_ == "qp_unconverged_total":
            return self.qp_unconverged_total
        d = self._stats_dict()
        d["qp_unconverged"] = self._qp_unconverged()
        d["qp_unconverged_total"] = self.qp_unconverged_total
        return d if field_ is None else stats_field(d, field_)

    def _stats_dict(self) -> dict[str, Any]:
        """The front's statistics of the last solve, without the QP counts."""
        raise NotImplementedError

    def _qp_unconverged(self) -> int | np.ndarray | None:
        """``qp_unconverged`` of ``get_stats``: the last solve's unconverged QPs (an ``int``,
        or ``(n_batch,)`` ints), ``None`` when not checked."""
        if not self._qp_check:
            return None
        return self._qp_bad.copy() if self._batched else int(self._qp_bad[0])

    def _run_sqp(self) -> None:
        """acados' SQP per instance (module docstring); statuses in :attr:`status`."""
        self._in_sqp = True
        try:
            self._sqp_loop()
        finally:
            self._in_sqp = False
            self._prepared[:] = False
            self._any_prepared = False

    def _sqp_loop(self) -> None:
        opts, n, st = self._sqp, self.n, self.stats
        if opts.changed_qp_tol:
            self._apply_qp_tolerances()
        running = self.status == 0
        converged = np.zeros(n, dtype=bool)
        for it in range(opts.max_iter + 1):
            last = it >= opts.max_iter
            if last and not opts.eval_residual_at_max_iter:
                break  # acados stops after max_iter QPs without linearizing again
            idx = np.flatnonzero(running & ~self._prepared)
            if idx.size:
                self._prepare(None if idx.size == n else idx)
            running &= self.status == 0
            t0 = time.perf_counter()
            res = np.full((n, 4), np.nan)
            for i in np.flatnonzero(running):
                res[i] = self._residuals_of(i)
            st.time_residuals += time.perf_counter() - t0
            st.residuals.append(res)
            nan = running & np.isnan(res).any(axis=1)
            self.status[nan] = _NAN
            running &= ~nan
            done = running & np.all(res < opts.tol, axis=1)
            converged |= done
            running &= ~done
            if last or not running.any():
                break
            active = np.flatnonzero(running)
            warm = 0 if it == 0 else opts.qp_warm_start  # cold first QP, then warm
            for i in active:
                self._qp_warm[i].set(self.solvers[i], warm)
            self._feedback(None if active.size == n else active)
            st.sqp_iter += 1
            for i in active:
                st.qp[i].append(self._last_qp_info(i))
            running &= self.status == 0
            if not running.any():  # every QP failed: stop as acados does, nothing to test
                break
        self.status[running] = _MAXITER
        self.status[converged] = 0

    def _last_qp_info(self, i: int) -> tuple[int, int]:
        """``(qp_status, qp_iter)`` of the QP of instance ``i``'s last feedback (acados'
        statistics table, in place where the interface allows)."""
        t = self._qp_tables[i]
        if isinstance(t, np.ndarray):
            return int(t[0]), int(t[1])
        S = self.solvers[i].get_stats("statistics")
        return int(S[1, -1]), int(S[2, -1])

    # ------------------------------------------------------------------ options
    def _apply_qp_tolerances(self) -> None:
        """Hand every QP solver the tolerances acados' SQP would give it."""
        for s in self.solvers:
            apply_qp_tolerances(s, self._sqp.qp_tol)
        self._sqp.changed_qp_tol = False

    @property
    def sqp_settings(self):
        """The SQP settings the loop applies (:class:`~._sqp_options.SqpOptions`: ``tol``,
        ``qp_tol``, ``max_iter``, ``qp_warm_start``, ...); change them with
        :meth:`options_set`."""
        return self._sqp

    @property
    def integrators(self) -> tuple[Any, ...]:
        """The acados integrators of the nominal sensitivities (external mode with
        ``nominal_sensitivities="integrator"``; empty otherwise)."""
        return tuple(self._sims)

    def options_set(self, field_: str, value) -> None:
        """acados options for every instance; in SQP mode ``tol_*``, ``qp_tol_*``,
        ``max_iter`` and ``qp_warm_start`` act on the loop as they act on acados' SQP.

        ``tol_X`` sets the NLP tolerance and, as in acados, the QP tolerance ``X`` (in
        SQP_RTI too, as acados >= 0.4 does); ``qp_tol_X`` the QP tolerance only. Tolerances
        must be positive finite numbers.
        """
        if field_ == "rti_phase":
            raise ValueError(f"rti_phase is managed by {type(self).__name__}: call "
                             f"preparation() and feedback()")
        check_runtime_option(field_, value, self._nlp_solver_type)
        if isinstance(value, (float, np.floating)) and not isfinite(value) \
                and field_ not in _TOL_FIELDS:  # (tolerances: their own message)
            raise ValueError(f"{field_}: expected a finite number, got {value!r}")
        sqp, opts = self._nlp_solver_type == "SQP", self._sqp
        if field_ in _TOL_FIELDS:
            v = check_tolerance(field_, value)
            nlp, i = _TOL_FIELDS[field_]
            if nlp:
                opts.tol[i] = v
            opts.qp_tol[i] = v
            if sqp:
                opts.changed_qp_tol = True  # (handed to the QP solvers at the next solve)
            else:  # SQP_RTI: the QP's, as acados >= 0.4 sets it (the PyPI build exits)
                for s in self.solvers:
                    s.options_set(f"qp_tol_{TOL_NAMES[i]}", v)
            return
        if field_ in ("max_iter", "nlp_solver_max_iter"):
            opts.max_iter = check_max_iter(field_, value)
            return
        if field_ == "print_level":  # (acados ends the process on a negative C int)
            value = check_max_iter(field_, value, 2**31 - 1)
        if field_ == "qp_warm_start":
            w = check_warm_start(field_, value)
            opts.qp_warm_start = w
            if sqp:
                for q in self._qp_warm:
                    q.state = None  # set again before the next QP
            else:
                for s in self.solvers:
                    s.options_set(field_, w)
            return
        if sqp and field_ == "warm_start_first_qp":
            if value:
                raise UnsupportedOcpError("warm_start_first_qp is not supported in SQP mode: "
                                          "the loop cold-starts the first QP of each solve")
            return
        if field_ == "globalization" and value != "FIXED_STEP":
            raise UnsupportedOcpError(f"globalization FIXED_STEP expected (full SQP steps, as "
                                      f"the residual model is evaluated per iteration), got "
                                      f"{value!r}")
        if sqp and field_ == "initialize_t_slacks" and value:
            raise UnsupportedOcpError("initialize_t_slacks is not supported in SQP mode: the "
                                      "loop does not initialize the slacks t at each solve")
        if field_ == "initialize_t_slacks" and not _compat.has_solver_option(field_):
            raise UnsupportedOcpError("initialize_t_slacks: this acados has no such option "
                                      "(its C library ends the process on it)")
        if field_ in ("step_length", "globalization_fixed_step_length"):  # (acados < / >= 0.4)
            opts.step_length = check_step_length(field_, value)
        for s in self.solvers:
            s.options_set(field_, value)

    def _check_x0_fixable(self) -> None:
        """``solve_for_x0`` sets ``lbx = ubx = x0`` at stage 0, which needs stage 0 to bound
        every state (as acados' own ``solve_for_x0``): a clear error instead of acados'."""
        if not self._x0_all:
            raise UnsupportedOcpError(
                f"solve_for_x0: stage 0 bounds the states {self._idxbx_0.tolist()} "
                f"(constraints.idxbx_0), not all {self.nx}: expected constraints.x0 to be "
                f"set; or set the stage-0 bounds with set(0, 'lbx'/'ubx', ...) (shape "
                f"({self._idxbx_0.size},)) and call solve()")

    def _check_stage(self, stage) -> int:
        """``stage`` as an int in ``[0, N]`` (``IndexError``; acados' setters of the PyPI
        build do not check it and crash)."""
        if type(stage) is int and 0 <= stage <= self.N:
            return stage
        if isinstance(stage, bool) or not isinstance(stage, (int, np.integer)) \
                or not 0 <= int(stage) <= self.N:
            raise IndexError(f"stage: expected an int in [0, N] = [0, {self.N}], got {stage!r}")
        return int(stage)

    def _forward(self, i: int, setter: str, stage, field_: str, value) -> None:
        """Instance ``i``'s acados ``setter`` (``"set"``, ``"cost_set"``,
        ``"constraints_set"``) at ``stage``, field and value checked first
        (:mod:`l4acados._setters`: acados ends the process on much that is wrong)."""
        stage = self._check_field(setter, self._check_stage(stage), field_)
        getattr(self.solvers[i], setter)(stage, field_,
                                         check_value(value, field_, f"{field_} at stage {stage}"))

    def _check_field(self, setter: str, stage: int, field_: str) -> int:
        """``stage`` if acados' ``setter`` knows ``field_`` there
        (:func:`l4acados._setters.check_field`)."""
        return check_field(self._setter_fields, setter, stage, field_, self.N)

    def _set_user_params(self, i: int, stage: int, value, what: str) -> None:
        """The user's parameters ``(np,)`` of instance ``i`` at ``stage``."""
        v = as_real(value, f"p {what}at stage {stage}").ravel()
        npu = self.layout.np_user
        if v.shape != (npu,):
            raise ShapeError(f"p {what}at stage {stage}: expected shape ({npu},), got {v.shape}")
        self._P[i, stage, : npu] = check_no_nan(v, f"p {what}at stage {stage}")
        self.solvers[i].set(stage, "p", self._P[i, stage])

    def _residuals_of(self, i: int) -> np.ndarray:
        return np.asarray(self.solvers[i].get_residuals(recompute=True), dtype=float).ravel()


_HERE = os.path.dirname(os.path.abspath(__file__)) + os.sep



def _finite_f64_numpy(*pairs: Any) -> bool:
    """Whether every float64 array ``a`` of the ``(a, shape)`` pairs (``None``: skipped)
    is C-contiguous, of that shape and finite (by one dot product each: a NaN or inf
    entry, or an overflow, makes it non-finite; numpy may warn then)."""
    for a, shape in zip(pairs[::2], pairs[1::2], strict=True):
        if a is not None and not (a.shape == shape and a.flags.c_contiguous
                                  and isfinite(_vdot(a, np.ones(a.size)))):
            return False
    return True


def _rows(ev: ResidualEvaluation, rows: Any) -> ResidualEvaluation:
    """``ev`` on the rows ``rows`` (a slice or a boolean mask over rows)."""
    return ResidualEvaluation(*(None if a is None else a[rows]
                                for a in (ev.value, ev.jacobian, ev.covariance, ev.hessian)))


def _take(ev: ResidualEvaluation, keep: np.ndarray) -> ResidualEvaluation:
    """The rows of the kept instances (``keep`` a boolean mask over instances)."""
    return _rows(ev, np.repeat(keep, ev.value.shape[0] // keep.size))
