r"""Many instances of one residual-learning OCP, one residual-model call per SQP iteration.

``n_batch`` instances :math:`i` of the same OCP (dynamics
:math:`x_{k+1} = F(x_k, u_k) + B_d\, g(x_k, u_k)`), each with its own initial state, stage
parameters, bounds, cost references and iterate. One SQP iteration of the batch:

1. read all iterates :math:`\hat z^i_k = [\hat x^i_k, \hat u^i_k]`, stacked instance-major
   ``Z: (n_batch·N, nz)`` (row ``i·N + k``);
2. **one** residual-model call on all of them: ``value (n_batch·N, ng)``,
   ``jacobian (n_batch·N, ng, nz)`` (and ``covariance (n_batch·N, ng, ng)`` when a hook
   asks for it);
3. pack the stage parameters of all instances at once (:func:`pack_parameters`, the layout
   of :mod:`l4acados.transform`) and hand them to C;
4. acados' preparation (``rti_phase 1``) and QP (``rti_phase 2``) of every instance.

Instances are independent problems: instance ``i`` follows exactly the iterates of its own
:class:`~l4acados.controllers.residual_learning_mpc.ResidualLearningMPC` given the same
data. A failed instance (QP failure, NaN in its linearization or residual, no convergence)
only gets its status; the others go on. ``raise_on_failure=True`` raises
:class:`~l4acados.errors.BatchSolverError` *after* all instances were solved, naming the
failed ones; its ``.result`` carries the statuses.

Backends (``backend=``): ``"list"`` keeps one compiled solver instance per problem and one
exchange call per instance (works on every acados); ``"batch"`` uses acados'
``AcadosOcpBatchSolver`` (acados >= 0.5 built with OpenMP) so that the exchange and both
solver phases are one C call each for all instances, parallel over ``num_threads``;
``"auto"`` picks ``"batch"`` where it exists and ``n_batch > 1``.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from l4acados import _compat
from l4acados._acados import acados_template, quiet
from l4acados.controllers._batch_backends import BatchSolverBackend, ListBackend
from l4acados.controllers._sqp_options import QpWarmStart, SqpOptions, apply_qp_tolerances
from l4acados.controllers.residual_learning_mpc import (
    ResidualLearningMPC,
    check_evaluation_shapes,
)
from l4acados.errors import (
    AcadosStatus,
    BatchSolverError,
    NonFiniteError,
    ShapeError,
)
from l4acados.models.base import ResidualEvaluation, ResidualModel
from l4acados.transform import Linearization, ParameterLayout

__all__ = ["BatchPreparationHook", "BatchResidualLearningMPC", "BatchSolveResult",
           "pack_parameters"]

logger = logging.getLogger(__name__)

Backend = Literal["auto", "list", "batch"]
_NAN = int(AcadosStatus.NAN_DETECTED)
_MAXITER = int(AcadosStatus.MAXITER)
#: options ResidualLearningMPC.options_set keeps for its loop instead of handing them to
#: acados (always, and in SQP mode)
_LOOP_FIELDS = frozenset({"max_iter", "nlp_solver_max_iter"})
_SQP_LOOP_FIELDS = frozenset({"qp_warm_start", "warm_start_first_qp"})
_QP_TOL_FIELDS = frozenset({"qp_tol_stat", "qp_tol_eq", "qp_tol_ineq", "qp_tol_comp"})
_TOL_FIELDS = {"tol_stat": 0, "tol_eq": 1, "tol_ineq": 2, "tol_comp": 3}
_COST_FIELDS = ("yref", "y_ref", "W", "zl", "zu", "Zl", "Zu", "ext_cost_num_hess")
_CONSTRAINT_FIELDS = ("lbx", "ubx", "lbu", "ubu", "lg", "ug", "lh", "uh", "lphi", "uphi",
                      "C", "D", "lsbx", "usbx")


class BatchPreparationHook(Protocol):
    """Runs after acados' preparation and before the QP, for the instances ``active``."""

    needs_covariance: bool

    def after_preparation(self, batch: BatchResidualLearningMPC, active: np.ndarray,
                          Z: np.ndarray, evaluation: ResidualEvaluation | None) -> None:
        """``Z (len(active), N, nz)``; ``evaluation`` on those rows, instance-major."""


@dataclass
class BatchSolveResult:
    """Outcome of one batched solve (or feedback): one entry per instance."""

    status: np.ndarray  #: (n_batch,) int, acados status codes (0 success)
    sqp_iter: np.ndarray  #: (n_batch,) int, SQP iterations taken in the last solve

    @property
    def failed(self) -> np.ndarray:
        """Indices of the instances with a non-zero status."""
        return self.status.nonzero()[0]

    @property
    def success(self) -> bool:
        """All instances succeeded."""
        return self.status.nonzero()[0].size == 0

    def describe(self) -> str:
        """One line naming every failed instance with its status and message."""
        parts = []
        for i in self.failed:
            s = AcadosStatus.from_code(int(self.status[i]))
            msg = s.message if isinstance(s, AcadosStatus) else "unknown status"
            parts.append(f"instance {int(i)}: status {int(self.status[i])} ({msg})")
        return "; ".join(parts) if parts else "all instances succeeded"


@dataclass
class BatchStats:
    """Time split [s] of the last batched solve (all instances together)."""

    sqp_iter: int = 0  #: batched iterations (preparation + feedback rounds)
    time_residual_model: float = 0.0  #: the batched model calls
    time_exchange: float = 0.0  #: reading iterates, packing and setting parameters
    time_nominal: float = 0.0  #: external mode: nominal sensitivities outside acados
    time_preparation: float = 0.0  #: acados rti_phase 1, all instances
    time_hooks: float = 0.0
    time_feedback: float = 0.0  #: acados rti_phase 2, all instances
    time_residuals: float = 0.0  #: SQP: KKT residuals for the convergence test
    residuals: list[np.ndarray] = field(default_factory=list)  #: (n_batch, 4) per iteration

    @property
    def time_acados(self) -> float:
        return self.time_preparation + self.time_feedback

    @property
    def time_total(self) -> float:
        return (self.time_residual_model + self.time_exchange + self.time_nominal
                + self.time_preparation + self.time_hooks + self.time_feedback
                + self.time_residuals)

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in (
            "sqp_iter", "time_residual_model", "time_exchange", "time_nominal",
            "time_preparation", "time_hooks", "time_feedback", "time_residuals")}
        d["time_acados"] = self.time_acados
        d["time_total"] = self.time_total
        d["residuals"] = [r.copy() for r in self.residuals]
        return d


def pack_parameters(layout: ParameterLayout, P: np.ndarray, Z: np.ndarray,
                    value: np.ndarray | None, jacobian: np.ndarray | None, *,
                    B: np.ndarray | None = None, F: np.ndarray | None = None,
                    J: np.ndarray | None = None) -> None:
    r"""Write the residual linearization into stage parameters, in place (pure numerics).

    ``P (..., N, np_total)`` (stages ``k < N``), ``Z (..., N, nz)`` the linearization
    points, ``value (..., N, ng)`` and ``jacobian (..., N, ng, nz)`` (``None``: zero) of the
    residual; any leading batch shape. Embedded: ``ĝ, vec(Ĝ), ẑ``. External: with the
    nominal ``F (..., N, nx)`` and ``J = ∂F/∂z (..., N, nx, nz)``,
    :math:`\hat A, \hat B = J + B_d \hat G` and
    :math:`\hat c = F + B_d \hat g - [\hat A\ \hat B]\,\hat z` (Eq. 11).
    """
    nx = layout.nx
    if layout.mode == "embedded":
        if value is None:
            return
        P[..., layout.g] = value
        if jacobian is not None:
            P[..., layout.G] = jacobian.reshape(*jacobian.shape[:-2], -1)
        else:
            P[..., layout.G] = 0.0
        P[..., layout.zhat] = Z
        return
    if F is None or J is None:
        raise ValueError("external linearization: F and J (nominal sensitivities) expected")
    if value is not None:
        F = F + value @ B.T
        if jacobian is not None:
            J = J + np.einsum("ij,...jk->...ik", B, jacobian)
    c = F - np.einsum("...ij,...j->...i", J, Z)
    P[..., layout.A] = J[..., :nx].reshape(*J.shape[:-2], -1)
    P[..., layout.B] = J[..., nx:].reshape(*J.shape[:-2], -1)
    P[..., layout.c] = c


def _clone_solver(proto: ResidualLearningMPC) -> Any:
    """One more solver instance (own memory and iterate) of the prototype's compiled build."""
    s0 = proto.solver
    if not isinstance(s0, acados_template().AcadosOcpSolver):  # the Cython interface
        with quiet():
            return type(s0)(proto.build_info.model_name, "SQP_RTI", proto.N)
    return _compat.load_ctypes_solver(s0.acados_ocp, "ocp",
                                      proto.build_info.directory / "acados_ocp.json")


def _with_batch_functionality(ocp):
    """A copy of ``ocp`` whose build includes acados' batch functions (OpenMP)."""
    import copy

    ocp_b = copy.deepcopy(ocp)
    _compat.set_batch_functionality(ocp_b)
    return ocp_b


def _batch_solver_prototype(ocp, n_batch: int, num_threads: int, B, model,
                            kw: dict) -> tuple[ResidualLearningMPC, Any]:
    """The prototype (ctypes: what acados' batch solver wraps) and the batch solver."""
    proto = ResidualLearningMPC(_with_batch_functionality(ocp), B, model, use_cython=False,
                                **kw)
    return proto, _compat.load_batch_solver(proto.solver, n_batch, num_threads)


def _check_index(i, n_batch: int) -> int:
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
        raise TypeError(f"instance index: expected an int in [0, {n_batch}), got "
                        f"{type(i).__name__}")
    if not 0 <= int(i) < n_batch:
        raise IndexError(f"instance index: expected 0 <= i < n_batch = {n_batch}, got {i}")
    return int(i)


class BatchResidualLearningMPC:
    r"""``n_batch`` independent instances of one residual-learning OCP (module docstring).

    Parameters
    ----------
    ocp:
        The nominal ``AcadosOcp`` (as for :class:`ResidualLearningMPC`); not modified. Its
        numbers (bounds, references, parameter values) are every instance's start values.
    n_batch:
        Number of instances, ``>= 1``.
    B, residual_model, linearization, use_cython, cache_dir, extra_files,
    nominal_sensitivities:
        As for :class:`ResidualLearningMPC`; the model is called once per iteration on
        ``Z (n_batch·N, nz)``, instance-major.
    num_threads:
        OpenMP threads of the batch solver (``backend="batch"``); the list backend runs
        the instances one after another and ignores it.
    backend:
        ``"auto"``, ``"list"`` or ``"batch"`` (see module docstring).
    hooks:
        :class:`BatchPreparationHook` objects.

    Attributes: ``n_batch, N, nx, nu, nz, ng, B, layout``, ``solvers`` (the per-instance
    acados solvers), ``status`` (the last statuses, ``(n_batch,)``), ``build_info``.
    """

    def __init__(self, ocp: Any, n_batch: int, B: np.ndarray | None = None,
                 residual_model: ResidualModel | None = None, *,
                 linearization: Linearization = "embedded", num_threads: int = 1,
                 use_cython: bool = True, cache_dir: str | os.PathLike | None = None,
                 backend: Backend = "auto",
                 hooks: Sequence[BatchPreparationHook] = (),
                 extra_files: Mapping[str, str] | None = None,
                 nominal_sensitivities: Literal["integrator", "casadi"] = "integrator"):
        if isinstance(n_batch, bool) or not isinstance(n_batch, (int, np.integer)):
            raise TypeError(f"n_batch: expected an int >= 1, got {type(n_batch).__name__}")
        if n_batch < 1:
            raise ValueError(f"n_batch: expected an int >= 1, got {n_batch}")
        if isinstance(num_threads, bool) or not isinstance(num_threads, (int, np.integer)) \
                or num_threads < 1:
            raise ValueError(f"num_threads: expected an int >= 1, got {num_threads!r}")
        if backend not in ("auto", "list", "batch"):
            raise ValueError(f"backend: expected 'auto', 'list' or 'batch', got {backend!r}")
        # a batch of one gains nothing from acados' batch solver but its Python overhead
        use_batch = _compat.has_batch_solver() and (
            backend == "batch" or (backend == "auto" and int(n_batch) > 1))
        if backend == "batch" and not use_batch:
            raise NotImplementedError(
                "backend='batch' needs acados' AcadosOcpBatchSolver (acados >= 0.5 built from "
                "source with OpenMP); this installation has none: use backend='list'")
        kw = dict(linearization=linearization, cache_dir=cache_dir, extra_files=extra_files,
                  nominal_sensitivities=nominal_sensitivities)
        if not use_batch:
            # the prototype does every check, the transformation and the (cached) build
            proto = ResidualLearningMPC(ocp, B, residual_model, use_cython=use_cython, **kw)
            self._setup(proto, int(n_batch), int(num_threads), tuple(hooks))
            return
        proto, bs = _batch_solver_prototype(ocp, int(n_batch), int(num_threads), B,
                                            residual_model, kw)
        self._setup(proto, int(n_batch), int(num_threads), tuple(hooks), batch_solver=bs)

    # ------------------------------------------------------------------ setup
    @classmethod
    def _from_prototype(cls, proto: ResidualLearningMPC, n_batch: int, *, num_threads: int = 1,
                        hooks: Sequence[BatchPreparationHook] = (), batch_solver: Any = None
                        ) -> BatchResidualLearningMPC:
        """A batch around an already built controller (list backend: its solver becomes
        instance 0) or around an ``AcadosOcpBatchSolver`` of its build."""
        self = cls.__new__(cls)
        self._setup(proto, n_batch, num_threads, tuple(hooks), batch_solver=batch_solver)
        return self

    def _setup(self, proto: ResidualLearningMPC, n_batch: int, num_threads: int,
               hooks: tuple, batch_solver: Any = None) -> None:
        self._proto = proto
        self.n_batch = n_batch
        self.hooks = hooks
        self.N, self.nx, self.nu, self.nz = proto.N, proto.nx, proto.nu, proto.nz
        self.ng, self.B = proto.ng, proto.B
        self.residual_model = proto.residual_model
        self.layout: ParameterLayout = proto.layout
        self.linearization = proto.linearization
        self.build_info = proto.build_info
        self._nlp_solver_type = proto._nlp_solver_type
        # the SQP settings are the prototype's (its options_set validates and updates them)
        self._sqp: SqpOptions = proto._sqp
        N, npt = self.N, self.layout.np_total
        if batch_solver is None:
            solvers = [proto.solver] + [_clone_solver(proto) for _ in range(n_batch - 1)]
            self._be = ListBackend(solvers, N, self.nx, self.nu, npt)
        else:
            self._be = BatchSolverBackend(batch_solver, N, self.nx, self.nu, npt)
        self.backend: str = self._be.name
        self.num_threads = num_threads
        self.solvers: tuple[Any, ...] = self._be.solvers
        self._params = self._be.params
        self._params[:] = proto._params[None]
        for s in self.solvers:
            if s is not proto.solver:
                for k in range(N + 1):
                    s.set(k, "p", self._params[0, k])
        self._qp_warm = [QpWarmStart() for _ in self.solvers]
        if self._nlp_solver_type == "SQP":
            self._apply_qp_tolerances()
        self._F_jac = None
        if self.layout.mode == "external" and proto._F_jac is not None:
            self._F_jac = proto._F_jac.map(n_batch)
        self.status = np.zeros(n_batch, dtype=int)
        self._sqp_iter = np.zeros(n_batch, dtype=int)
        self._prepared = np.zeros(n_batch, dtype=bool)
        self._any_prepared = False  # == self._prepared.any(), kept as a Python bool
        self._all = np.arange(n_batch)
        self._in_sqp = False
        self.stats = BatchStats()
        self.last_evaluation: ResidualEvaluation | None = None

    @property
    def num_threads(self) -> int:
        """OpenMP threads of the batch solver (the list backend runs instances in turn)."""
        return self._num_threads

    @num_threads.setter
    def num_threads(self, value: int) -> None:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"num_threads: expected an int >= 1, got {value!r}")
        self._num_threads = int(value)
        self._be.set_num_threads(self._num_threads)

    # --------------------------------------------------------------- iteration
    def _read_iterates(self, active: np.ndarray) -> np.ndarray:
        """``Z (len(active), N, nz)`` of the instances ``active``."""
        return self._be.read(active)

    def _nominal_sensitivities(self, active: np.ndarray, Z: np.ndarray):
        """``F (n, N, nx)``, ``J (n, N, nx, nz)`` for the active instances."""
        n, N, nx, nz = active.size, self.N, self.nx, self.nz
        lay = self.layout
        P = self._params[active, :N, lay.user]
        if self._F_jac is not None:
            f = self._F_jac if n == self.n_batch else self._proto._F_jac.map(n)
            Zf = Z.reshape(n * N, nz)
            ts = np.tile(self._proto.nominal.time_steps, n)[None, :]
            F, Jc = f(Zf[:, :nx].T, Zf[:, nx:].T, P.reshape(n * N, -1).T, ts)
            F = np.asarray(F).T.reshape(n, N, nx)
            J = np.asarray(Jc).reshape(nx, n * N, nz).transpose(1, 0, 2).reshape(n, N, nx, nz)
            return F, J
        sims = self._proto._sim_of_stage
        F = np.empty((n, N, nx))
        J = np.empty((n, N, nx, nz))
        for a in range(n):
            for k in range(N):
                sim = sims[k]
                sim.set("x", Z[a, k, :nx])
                sim.set("u", Z[a, k, nx:])
                if lay.np_user:
                    sim.set("p", P[a, k])
                if sim.solve() != 0:  # reported as a NaN/failed linearization below
                    F[a, k] = np.nan
                    J[a, k] = np.nan
                    continue
                F[a, k] = sim.get("x")
                J[a, k] = sim.get("S_forw")
        return F, J

    def _evaluate(self, active: np.ndarray, Z: np.ndarray, cov: bool):
        """One model call on all active instances; instances whose rows give non-finite
        output are isolated (evaluated alone) and returned in ``bad``."""
        model = self.residual_model
        n, N = active.size, self.N
        try:
            ev = model.evaluate(Z.reshape(n * N, self.nz), jacobian=True, covariance=cov)
        except NonFiniteError:
            keep, bad = [], []
            for a in range(n):
                try:
                    model.evaluate(Z[a], jacobian=True, covariance=cov)
                    keep.append(a)
                except NonFiniteError:
                    bad.append(a)
            if not keep:
                return None, np.arange(n), np.array(bad, dtype=int)
            keep_a = np.array(keep, dtype=int)
            ev = model.evaluate(Z[keep_a].reshape(-1, self.nz), jacobian=True, covariance=cov)
            return ev, keep_a, np.array(bad, dtype=int)
        return ev, np.arange(n), np.empty(0, dtype=int)

    def _check_shapes(self, ev: ResidualEvaluation, rows: int) -> None:
        check_evaluation_shapes(ev, rows, self.ng, self.nz,
                                     type(self.residual_model).__name__, "n_batch·N")

    def _fail(self, idx: np.ndarray, status: int) -> None:
        self.status[idx] = status
        self._prepared[idx] = False
        self._any_prepared = bool(self._prepared.any())

    def _active(self) -> np.ndarray:
        return (self.status == 0).nonzero()[0]

    def _prepare(self, active: np.ndarray) -> None:
        """Preparation of the instances ``active`` (status 0); failures set their status."""
        st = self.stats
        N = self.N
        t0 = time.perf_counter()
        # a non-finite iterate is caught by the model's input check (and isolated in
        # _evaluate), without a model by acados itself or the external-mode check below
        Z = np.ascontiguousarray(self._read_iterates(active))
        t1 = time.perf_counter()
        ev = None
        if self.residual_model is not None and active.size:
            cov = any(h.needs_covariance for h in self.hooks)
            ev, keep, bad = self._evaluate(active, Z, cov)
            if bad.size:
                self._fail(active[bad], _NAN)
                active, Z = active[keep], Z[keep]
            if ev is not None:
                self._check_shapes(ev, active.size * N)
        t2 = time.perf_counter()
        n = active.size
        lay = self.layout
        full = n == self.n_batch  # all instances: work on views, nothing to copy back
        Pk = self._params[:, :N] if full else self._params[active, :N]
        value = None if ev is None else ev.value.reshape(n, N, self.ng)
        jac = None if ev is None or ev.jacobian is None else ev.jacobian.reshape(
            n, N, self.ng, self.nz)
        F = J = None
        tn = 0.0
        if lay.mode == "external":
            ta = time.perf_counter()
            F, J = self._nominal_sensitivities(active, Z)
            tn = time.perf_counter() - ta
        pack_parameters(lay, Pk, Z, value, jac, B=self.B, F=F, J=J)
        if not full:
            self._params[active, :N] = Pk
        if lay.mode == "external" and not np.isfinite(Pk).all():
            badp = ~np.all(np.isfinite(Pk.reshape(n, -1)), axis=1)
            self._fail(active[badp], _NAN)
            keep = ~badp
            active, Z = active[keep], Z[keep]
            ev = _take(ev, keep, N)
        self._be.write_params(active)
        t3 = time.perf_counter()
        stat = self._be.phase(active, 1)
        t4 = time.perf_counter()
        if _NAN in stat:
            nan = np.array(stat) == _NAN
            self._fail(active[nan], _NAN)
            keep = ~nan
            active, Z = active[keep], Z[keep]
            ev = _take(ev, keep, N)
        self._prepared[active] = True
        self._any_prepared = active.size > 0
        self.last_evaluation = ev
        for h in self.hooks:
            h.after_preparation(self, active, Z, ev)
        t5 = time.perf_counter()
        st.time_exchange += (t1 - t0) + (t3 - t2) - tn
        st.time_nominal += tn
        st.time_residual_model += t2 - t1
        st.time_preparation += t4 - t3
        st.time_hooks += t5 - t4

    def _feedback(self, active: np.ndarray) -> None:
        t0 = time.perf_counter()
        if active.size == self.n_batch:
            self.status[:] = self._be.phase(active, 2)
            self._sqp_iter += 1
            self._prepared[:] = False
            self._any_prepared = False
        else:
            self.status[active] = self._be.phase(active, 2)
            self._sqp_iter[active] += 1
            self._prepared[active] = False
            self._any_prepared = bool(self._prepared.any())
        self.stats.time_feedback += time.perf_counter() - t0

    def _result(self, raise_on_failure: bool, where: str) -> BatchSolveResult:
        res = BatchSolveResult(self.status.copy(), self._sqp_iter.copy())
        self.last_result = res
        if raise_on_failure and not res.success:
            raise BatchSolverError(res, where=where)
        return res

    def preparation(self) -> None:
        """Read all iterates, one residual-model call, parameters, acados' preparation
        phase (and the hooks) for every instance. Starts a new sampling time: statuses of
        earlier failures are cleared."""
        if not self._in_sqp:
            self.stats = BatchStats()
            self.status[:] = 0
            self._sqp_iter[:] = 0
            t0 = time.perf_counter()
            if self.residual_model is not None:
                self.residual_model.on_new_sampling_time()
            self.stats.time_residual_model += time.perf_counter() - t0
            self._prepare(self._all)
        else:
            self._prepare(self._active())

    def feedback(self, *, raise_on_failure: bool = True) -> BatchSolveResult:
        """QP and step (``rti_phase 2``) of every prepared instance."""
        if not self._any_prepared:
            if (self.status != 0).all():
                return self._result(raise_on_failure, "feedback")
            raise RuntimeError("feedback() called before preparation()")
        self._any_prepared = False
        idx = self._prepared.nonzero()[0]
        self._feedback(self._all if idx.size == self.n_batch else idx)
        self.stats.sqp_iter += 1
        return self._result(raise_on_failure, "feedback")

    def solve(self, *, raise_on_failure: bool = True) -> BatchSolveResult:
        """SQP_RTI: one iteration for all instances (preparation, if not done yet, and
        feedback). SQP: iterate every instance until its KKT residuals are below the
        tolerances (status 0) or ``nlp_solver_max_iter`` (status 2, MAXITER)."""
        if self._nlp_solver_type == "SQP_RTI":
            if not self._any_prepared:
                self.preparation()
            return self.feedback(raise_on_failure=raise_on_failure)
        was_prepared = self._any_prepared
        if not was_prepared:
            self.stats = BatchStats()
            self.status[:] = 0
            self._sqp_iter[:] = 0
            if self.residual_model is not None:
                t0 = time.perf_counter()
                self.residual_model.on_new_sampling_time()
                self.stats.time_residual_model += time.perf_counter() - t0
        if self._sqp.changed_qp_tol:
            self._apply_qp_tolerances()
        self._in_sqp = True
        try:
            self._sqp_loop()
        finally:
            self._in_sqp = False
        self._prepared[:] = False
        self._any_prepared = False
        return self._result(raise_on_failure, "SQP")

    def _sqp_loop(self) -> None:
        """Per instance, the loop of :meth:`ResidualLearningMPC._sqp_loop` (acados' SQP):
        convergence tested right after linearizing (``res < tol``), NaN residuals give
        status 1, a failed QP its status, MAXITER after ``max_iter`` QPs; the first QP of
        a solve cold, the later ones warm. Instances that stop drop out of the batch."""
        opts, n = self._sqp, self.n_batch
        running = self.status == 0
        converged = np.zeros(n, dtype=bool)
        for it in range(opts.max_iter + 1):
            last = it >= opts.max_iter
            if last and not opts.eval_residual_at_max_iter:
                break  # acados stops after max_iter QPs without linearizing again
            idx = np.flatnonzero(running & ~self._prepared)
            if idx.size:
                self._prepare(idx)
            running &= self.status == 0
            t0 = time.perf_counter()
            res = np.full((n, 4), np.nan)
            for i in np.flatnonzero(running):
                res[i] = np.asarray(self.solvers[i].get_residuals(recompute=True),
                                    dtype=float).ravel()
            self.stats.time_residuals += time.perf_counter() - t0
            self.stats.residuals.append(res)
            nan = running & np.isnan(res).any(axis=1)
            self.status[nan] = _NAN
            running &= ~nan
            done = running & np.all(res < opts.tol, axis=1)
            converged |= done
            running &= ~done
            if last or not running.any():
                break
            active = np.flatnonzero(running)
            warm = 0 if it == 0 else opts.qp_warm_start
            for i in active:
                self._qp_warm[i].set(self.solvers[i], warm)
            self._feedback(active)
            self.stats.sqp_iter += 1
            running &= self.status == 0
        self.status[running] = _MAXITER
        self.status[converged] = 0

    def _apply_qp_tolerances(self) -> None:
        for s in self.solvers:
            apply_qp_tolerances(s, self._sqp.qp_tol)
        self._sqp.changed_qp_tol = False

    def solve_for_x0(self, X0: np.ndarray, *, raise_on_failure: bool = True) -> np.ndarray:
        """Fix the initial states ``X0 (n_batch, nx)``, solve all instances, return
        ``U0 (n_batch, nu)`` (for failed instances their current ``u_0``: check
        :attr:`status` / :attr:`last_result` when ``raise_on_failure=False``)."""
        X0 = self._check_batch(X0, self.nx, "X0")
        self._be.set_x0(X0)
        self.solve(raise_on_failure=raise_on_failure)
        return self._be.get(0, "u").reshape(self.n_batch, self.nu)

    # ------------------------------------------------------------ setters/getters
    def _check_batch(self, values, dim: int | None, what: str) -> np.ndarray:
        v = np.asarray(values, dtype=float)
        if v.ndim == 1 and dim == 1 and v.shape[0] == self.n_batch:
            v = v[:, None]
        if v.ndim != 2 or v.shape[0] != self.n_batch or (dim is not None and v.shape[1] != dim):
            d = "dim" if dim is None else str(dim)
            raise ShapeError(f"{what}: expected shape (n_batch, {d}) = ({self.n_batch}, {d}), "
                             f"got {v.shape}")
        if what == "X0" and not np.isfinite(v).all():
            bad = np.flatnonzero(~np.all(np.isfinite(v), axis=1))
            raise NonFiniteError(f"X0: expected finite values, got non-finite rows {bad.tolist()}")
        return np.ascontiguousarray(v)

    def _check_stage(self, stage) -> int:
        if isinstance(stage, bool) or not isinstance(stage, (int, np.integer)) \
                or not 0 <= int(stage) <= self.N:
            raise IndexError(f"stage: expected an int in [0, N] = [0, {self.N}], got {stage!r}")
        return int(stage)

    def set(self, i: int, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.set`` for instance ``i``; ``"p"`` sets the user's own
        parameters ``(np,)`` only; constraint and cost fields go to the respective module."""
        i, stage = _check_index(i, self.n_batch), self._check_stage(stage)
        s = self.solvers[i]
        if field_ == "p":
            v = np.asarray(value, dtype=float).ravel()
            npu = self.layout.np_user
            if v.shape != (npu,):
                raise ShapeError(f"p of instance {i} at stage {stage}: expected shape ({npu},),"
                                 f" got {v.shape}")
            self._params[i, stage, self.layout.user] = v
            s.set(stage, "p", self._params[i, stage])
            return
        v = np.asarray(value, dtype=float)
        if field_ in _CONSTRAINT_FIELDS:
            s.constraints_set(stage, field_, v)
        elif field_ in _COST_FIELDS:
            s.cost_set(stage, field_, v)
        else:
            s.set(stage, field_, v)

    def set_all(self, stage: int, field_: str, values) -> None:
        """``values (n_batch, dim)``: row ``i`` goes to instance ``i`` (see :meth:`set`)."""
        stage = self._check_stage(stage)
        dim = {"x": self.nx, "u": self.nu, "p": self.layout.np_user}.get(field_)
        if field_ in ("lbx", "ubx") and stage == 0:
            dim = self.nx
        v = self._check_batch(values, dim, f"{field_} at stage {stage}")
        if field_ != "p" and self._be.set_batched(stage, field_, v):  # one C call
            return
        for i in range(self.n_batch):
            self.set(i, stage, field_, v[i])

    def set_params(self, P: np.ndarray) -> None:
        """The user's parameters of all instances and stages, ``P (n_batch, N+1, np)``."""
        npu = self.layout.np_user
        P = np.asarray(P, dtype=float)
        if P.shape != (self.n_batch, self.N + 1, npu):
            raise ShapeError(f"P: expected shape (n_batch, N+1, np) = ({self.n_batch}, "
                             f"{self.N + 1}, {npu}), got {P.shape}")
        self._params[:, :, self.layout.user] = P
        for i, s in enumerate(self.solvers):
            for k in range(self.N + 1):
                s.set(k, "p", self._params[i, k])

    def get_params(self) -> np.ndarray:
        """``(n_batch, N+1, np)`` user parameters."""
        return self._params[:, :, self.layout.user].copy()

    def get(self, i: int, stage: int, field_: str) -> np.ndarray:
        """Like ``AcadosOcpSolver.get`` for instance ``i``."""
        i, stage = _check_index(i, self.n_batch), self._check_stage(stage)
        if field_ == "p":
            return self._params[i, stage, self.layout.user].copy()
        return self.solvers[i].get(stage, field_)

    def cost_set(self, i: int, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.cost_set`` for instance ``i`` (e.g. ``"yref"`` ``(ny,)``)."""
        i, stage = _check_index(i, self.n_batch), self._check_stage(stage)
        self.solvers[i].cost_set(stage, field_, np.asarray(value, dtype=float))

    def constraints_set(self, i: int, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.constraints_set`` for instance ``i`` (e.g. ``"lbx"``
        ``(nbx,)``)."""
        i, stage = _check_index(i, self.n_batch), self._check_stage(stage)
        self.solvers[i].constraints_set(stage, field_, np.asarray(value, dtype=float))

    def get_solution(self) -> tuple[np.ndarray, np.ndarray]:
        """``X (n_batch, N+1, nx)``, ``U (n_batch, N, nu)`` of the current iterates."""
        return self._be.solution(self.nx, self.nu)

    def set_iterate(self, X: np.ndarray, U: np.ndarray) -> None:
        """Initial guesses ``X (n_batch, N+1, nx)``, ``U (n_batch, N, nu)``."""
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        N = self.N
        if X.shape != (self.n_batch, N + 1, self.nx) or U.shape != (self.n_batch, N, self.nu):
            raise ShapeError(f"X, U: expected shapes ({self.n_batch}, {N + 1}, {self.nx}) and "
                             f"({self.n_batch}, {N}, {self.nu}), got {X.shape}, {U.shape}")
        for i, s in enumerate(self.solvers):
            for k in range(N + 1):
                s.set(k, "x", X[i, k])
                if k < N:
                    s.set(k, "u", U[i, k])
        self._prepared[:] = False
        self._any_prepared = False

    def reset(self, i: int | None = None) -> None:
        """Zero the iterate of instance ``i`` (all when ``None``), clear its status."""
        idx = range(self.n_batch) if i is None else [_check_index(i, self.n_batch)]
        for j in idx:
            self.solvers[j].reset()
            self.status[j] = 0
            self._prepared[j] = False
        self._any_prepared = bool(self._prepared.any())

    def options_set(self, field_: str, value) -> None:
        """acados options for all instances; the SQP settings (``tol_*``, ``qp_tol_*``,
        ``max_iter``, ``qp_warm_start``, ...) are validated and act as in
        :meth:`ResidualLearningMPC.options_set`, for every instance."""
        if field_ == "rti_phase":
            raise ValueError("rti_phase is managed by BatchResidualLearningMPC: call "
                             "preparation() and feedback()")
        proto = self._proto
        # validates, updates the shared SQP settings, or sets the prototype's own solver
        proto.options_set(field_, value)
        sqp = self._nlp_solver_type == "SQP"
        if sqp and field_ == "qp_warm_start":
            for w in self._qp_warm:
                w.state = None  # set again before the next QP
        kept_by_the_loop = field_ in _TOL_FIELDS or field_ in _LOOP_FIELDS or (
            sqp and (field_ in _QP_TOL_FIELDS or field_ in _SQP_LOOP_FIELDS))
        if kept_by_the_loop:
            return  # SQP tolerances reach every solver at the next solve
        for s in self.solvers:
            if s is not proto.solver:
                s.options_set(field_, value)

    def get_stats(self) -> dict[str, Any]:
        """Batched iterations, time split [s] of the last solve (all instances), statuses
        and SQP iterations per instance."""
        d = self.stats.as_dict()
        d["status"] = self.status.copy()
        d["sqp_iter_per_instance"] = self._sqp_iter.copy()
        return d

    def get_residuals(self) -> np.ndarray:
        """KKT residuals ``(n_batch, 4)`` at the current iterates."""
        with quiet():
            return np.array([np.asarray(s.get_residuals(recompute=True), dtype=float).ravel()
                             for s in self.solvers])


def _take(ev: ResidualEvaluation | None, keep: np.ndarray, N: int) -> ResidualEvaluation | None:
    """The rows of the kept instances (``keep`` a boolean mask over instances)."""
    if ev is None:
        return None
    rows = np.repeat(keep, N)
    return ResidualEvaluation(ev.value[rows],
                              None if ev.jacobian is None else ev.jacobian[rows],
                              None if ev.covariance is None else ev.covariance[rows])
