r"""Many instances of one residual-learning OCP, one residual-model call per SQP iteration.

``n_batch`` instances :math:`i` of the same OCP (dynamics
:math:`x_{k+1} = F(x_k, u_k) + B_d\, g(x_k, u_k)`), each with its own initial state, stage
parameters, bounds, cost references and iterate; per SQP iteration **one** residual-model
call on all iterates, ``Z (n_batch·N, nz)`` instance-major (row ``i·N + k``), and one
parameter write and solver phase per instance or, with acados' batch solver, for all.
This is the engine (:mod:`l4acados.controllers.engine`) with ``n_batch`` instances.
Instances are independent problems: instance ``i`` follows exactly the iterates of its own
:class:`~l4acados.controllers.residual_learning_mpc.ResidualLearningMPC` given the same
data. A failed instance (QP failure, NaN in its linearization or residual, no convergence)
only gets its status; the others go on. ``raise_on_failure=True`` raises
:class:`~l4acados.errors.BatchSolverError` *after* all instances were solved, naming the
failed ones; its ``.result`` carries the statuses. Backends (``backend=``): ``"list"``, a
solver per instance (every acados), ``"batch"``, acados' ``AcadosOcpBatchSolver`` (one C
call for all instances; acados >= 0.5 with OpenMP), ``"auto"`` (docs: *Many controllers*).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np

from l4acados import _compat
from l4acados._setters import (
    ITERATE_FIELDS,
    MATRIX_FIELDS,
    SETTER_FIELDS,
    as_real,
    check_no_nan,
)
from l4acados.controllers.engine import Engine, check_choice, check_hooks
from l4acados.errors import AcadosStatus, BatchSolverError, NonFiniteError, ShapeError
from l4acados.models.base import ResidualEvaluation, ResidualModel
from l4acados.terms import Term
from l4acados.transform import Linearization

__all__ = ["BatchPreparationHook", "BatchResidualLearningMPC", "BatchSolveResult",
           "check_index"]

Backend = Literal["auto", "list", "batch"]
#: the acados setter :meth:`BatchResidualLearningMPC.set` forwards a field to (else ``set``)
_SETTER = {f: setter for setter, fields in SETTER_FIELDS.items() for f in fields}
_TIMES = ("time_residual_model", "time_nominal", "time_preparation", "time_hooks",
          "time_feedback", "time_residuals")


class BatchPreparationHook(Protocol):
    """Runs after acados' preparation and before the QP, for the instances ``active``
    (may take a keyword ``evaluations``: ``{term: evaluation}`` of the active rows)."""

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
        """One line per failed instance: its index, status code and acados' message."""
        parts = []
        for i in self.failed:
            s = AcadosStatus.from_code(int(self.status[i]))
            msg = s.message if isinstance(s, AcadosStatus) else "unknown status"
            parts.append(f"instance {int(i)}: status {int(self.status[i])} ({msg})")
        return "; ".join(parts) if parts else "all instances succeeded"


def check_index(i, n_batch: int) -> int:
    """``i`` as an instance index in ``[0, n_batch)`` (TypeError / IndexError)."""
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
        raise TypeError(f"instance index: expected an int in [0, {n_batch}), got "
                        f"{type(i).__name__}")
    if not 0 <= int(i) < n_batch:
        raise IndexError(f"instance index: expected 0 <= i < n_batch = {n_batch}, got {i}")
    return int(i)


def choose_backend(backend: str, n_batch) -> str:
    """Check ``n_batch`` and ``backend`` (``"auto"``, ``"list"``, ``"batch"``) and return
    the engine backend: ``"single"``, ``"list"`` or ``"batch"``."""
    if isinstance(n_batch, bool) or not isinstance(n_batch, (int, np.integer)):
        raise TypeError(f"n_batch: expected an int >= 1, got {type(n_batch).__name__}")
    if n_batch < 1:
        raise ValueError(f"n_batch: expected an int >= 1, got {n_batch}")
    check_choice("backend", backend, ("auto", "list", "batch"))
    # a batch of one gains nothing from acados' batch solver but its Python overhead
    use_batch = _compat.has_batch_solver() and (
        backend == "batch" or (backend == "auto" and int(n_batch) > 1))
    if backend == "batch" and not use_batch:
        raise NotImplementedError(
            "backend='batch' needs acados' AcadosOcpBatchSolver (acados >= 0.5 built from "
            "source with OpenMP); this installation has none: use backend='list'")
    return "batch" if use_batch else ("single" if int(n_batch) == 1 else "list")


#: the most OpenMP threads a batch solver is given (far more crash OpenMP's thread start)
MAX_THREADS = 1024


def _check_threads(num_threads) -> int:
    if isinstance(num_threads, bool) or not isinstance(num_threads, (int, np.integer)) \
            or not 1 <= num_threads <= MAX_THREADS:
        raise ValueError(f"num_threads: expected an int in [1, {MAX_THREADS}], got "
                         f"{num_threads!r}")
    return int(num_threads)


class BatchResidualLearningMPC(Engine):
    r"""``n_batch`` independent instances of one residual-learning OCP (module docstring).

    Parameters
    ----------
    ocp:
        The nominal ``AcadosOcp`` (as for :class:`ResidualLearningMPC`); not modified. Its
        numbers (bounds, references, parameter values) are every instance's start values.
    n_batch:
        Number of instances, ``>= 1``.
    B, residual_model, linearization, use_cython, cache_dir, extra_files,
    nominal_sensitivities, terms:
        As for :class:`ResidualLearningMPC`; the model is called once per iteration on
        ``Z (n_batch·N, nz)``, instance-major.
    num_threads:
        OpenMP threads of the batch solver (``backend="batch"``, 1 to 1024); the list
        backend runs the instances one after another and ignores it.
    backend:
        ``"auto"``, ``"list"`` or ``"batch"`` (see module docstring).
    hooks:
        :class:`BatchPreparationHook` objects.

    Attributes: ``n_batch, N, nx, nu, nz, ng, B, layout, terms``, ``solvers`` (the
    per-instance acados solvers), ``status`` (the last statuses, ``(n_batch,)``),
    ``backend``, ``build_info``.

    Unconverged QPs (acados' status stays 0 for a QP stopped at ``qp_solver_iter_max``)
    are counted per instance: ``get_stats("qp_unconverged")`` ``(n_batch,)`` for the last
    solve, :attr:`qp_unconverged_total` ``(n_batch,)``; one
    :class:`~l4acados.errors.QPNotConvergedWarning` names the instances whose runs start
    (as for :class:`~l4acados.controllers.residual_learning_mpc.ResidualLearningMPC`).
    """

    _batched = True

    def __init__(self, ocp: Any, n_batch: int, B: np.ndarray | None = None,
                 residual_model: ResidualModel | None = None, *,
                 linearization: Linearization = "embedded", num_threads: int = 1,
                 use_cython: bool | None = None, cache_dir: str | os.PathLike | None = None,
                 backend: Backend = "auto",
                 hooks: Sequence[BatchPreparationHook] = (),
                 extra_files: Mapping[str, str] | None = None,
                 nominal_sensitivities: Literal["integrator", "casadi"] = "integrator",
                 terms: Sequence[Term] = ()):
        be = choose_backend(backend, n_batch)
        num_threads = _check_threads(num_threads)
        hooks = check_hooks(hooks)
        self._build(ocp, int(n_batch), B, residual_model, linearization=linearization,
                    terms=terms, use_cython=use_cython, cache_dir=cache_dir,
                    extra_files=extra_files, nominal_sensitivities=nominal_sensitivities,
                    backend=be, num_threads=num_threads, isolate=True)
        self.n_batch = self.n
        self.backend: str = "list" if be == "single" else be
        self.num_threads = num_threads
        self._hooked(hooks)
        self.last_result: BatchSolveResult | None = None

    @property
    def num_threads(self) -> int:
        """OpenMP threads of the batch solver (the list backend runs instances in turn)."""
        return self._num_threads

    @num_threads.setter
    def num_threads(self, value: int) -> None:
        self._num_threads = _check_threads(value)
        self._be.set_num_threads(self._num_threads)

    # --------------------------------------------------------------- iteration
    def _result(self, raise_on_failure: bool, where: str) -> BatchSolveResult:
        res = BatchSolveResult(self.status.copy(), self._sqp_iter.copy())
        self.last_result = res
        if raise_on_failure and not res.success:
            raise BatchSolverError(res, where=where)
        return res

    def feedback(self, *, raise_on_failure: bool = True) -> BatchSolveResult:
        """QP and step (``rti_phase 2``) of every prepared instance."""
        self._feedback_prepared()
        return self._result(raise_on_failure, "feedback")

    def solve(self, *, raise_on_failure: bool = True) -> BatchSolveResult:
        """SQP_RTI: one iteration for all instances (preparation, if not done yet, and
        feedback). SQP: iterate every instance until its KKT residuals are below the
        tolerances (status 0) or ``nlp_solver_max_iter`` (status 2, MAXITER)."""
        return self._result(raise_on_failure, self._solve())

    def solve_for_x0(self, X0: np.ndarray, *, raise_on_failure: bool = True) -> np.ndarray:
        """Fix the initial states ``X0 (n_batch, nx)``, solve all instances, return
        ``U0 (n_batch, nu)`` (for failed instances their current ``u_0``: check
        ``status`` / ``last_result`` when ``raise_on_failure=False``). Stage 0 must bound
        every state (``constraints.x0``), else :class:`~l4acados.errors.UnsupportedOcpError`."""
        X0 = self.check_batch(X0, self.nx, "X0")
        self._check_x0_fixable()
        self._be.set_x0(X0)
        self.solve(raise_on_failure=raise_on_failure)
        return self._be.get(0, "u").reshape(self.n_batch, self.nu)

    # ------------------------------------------------------------ setters/getters
    def check_batch(self, values, dim: int | None, what: str) -> np.ndarray:
        """``values`` as a C-contiguous float array ``(n_batch, dim)`` (ShapeError)."""
        v = as_real(values, what)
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

    def _at(self, i, stage) -> tuple[int, int]:
        return check_index(i, self.n_batch), self._check_stage(stage)

    def set(self, i: int, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.set`` for instance ``i``; ``"p"`` sets the user's own
        parameters ``(np,)`` only; constraint and cost fields go to the respective module."""
        if field_ == "p":
            i, stage = self._at(i, stage)
            self._set_user_params(i, stage, value, f"of instance {i} ")
        else:
            self._forward(check_index(i, self.n_batch), _SETTER.get(field_, "set"), stage,
                          field_, value)

    def set_all(self, stage: int, field_: str, values) -> None:
        """``values (n_batch, dim)``: row ``i`` goes to instance ``i`` (see :meth:`set`); a
        matrix field (``W``, ``C``, ``D``, ...) takes ``(n_batch, rows, cols)``."""
        stage = self._check_stage(stage)
        what = f"{field_} at stage {stage}"
        M = as_real(values, what)
        if M.ndim == 3 and field_ in MATRIX_FIELDS:  # instance by instance
            if M.shape[0] != self.n_batch:
                raise ShapeError(f"{field_} at stage {stage}: expected shape (n_batch, rows, "
                                 f"cols) with n_batch = {self.n_batch}, got {M.shape}")
            for i in range(self.n_batch):
                self.set(i, stage, field_, M[i])
            return
        # the widths: acados' (its batched setters end the process on a wrong one), else
        # those known here; other fields are checked by acados' setters
        dim = self.layout.np_user if field_ == "p" else self._be.width(stage, field_)
        if dim is None:
            dim = {"x": self.nx, "u": self.nu if stage < self.N else 0}.get(field_)
        if dim is None and field_ in ("lbx", "ubx") and stage == 0:
            dim = self._idxbx_0.size
        v = check_no_nan(self.check_batch(M, dim, what), what, field_ in ITERATE_FIELDS)
        if field_ != "p" and self._be.set_batched(self._check_field("set", stage, field_),
                                                  field_, v):  # one C call
            return
        for i in range(self.n_batch):
            self.set(i, stage, field_, v[i])

    def set_params(self, P: np.ndarray) -> None:
        """The user's parameters of all instances and stages, ``P (n_batch, N+1, np)``."""
        npu = self.layout.np_user
        P = as_real(P, "P")
        if P.shape != (self.n_batch, self.N + 1, npu):
            raise ShapeError(f"P: expected shape (n_batch, N+1, np) = ({self.n_batch}, "
                             f"{self.N + 1}, {npu}), got {P.shape}")
        self._P[:, :, self.layout.user] = check_no_nan(P, "P")
        for i in range(self.n_batch):
            self._be.write_params(i)

    def get_params(self) -> np.ndarray:
        """``(n_batch, N+1, np)`` user parameters."""
        return self._P[:, :, self.layout.user].copy()

    def get(self, i: int, stage: int, field_: str) -> np.ndarray:
        """Like ``AcadosOcpSolver.get`` for instance ``i``."""
        i, stage = self._at(i, stage)
        if field_ == "p":
            return self._P[i, stage, self.layout.user].copy()
        return self.solvers[i].get(stage, field_)

    def cost_set(self, i: int, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.cost_set`` for instance ``i`` at ``stage``."""
        self._forward(check_index(i, self.n_batch), "cost_set", stage, field_, value)

    def constraints_set(self, i: int, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.constraints_set`` for instance ``i`` at ``stage``."""
        self._forward(check_index(i, self.n_batch), "constraints_set", stage, field_, value)

    def set_iterate(self, X: np.ndarray, U: np.ndarray) -> None:
        """Initial guesses ``X (n_batch, N+1, nx)``, ``U (n_batch, N, nu)``."""
        X, U = as_real(X, "X"), as_real(U, "U")
        N = self.N
        if X.shape != (self.n_batch, N + 1, self.nx) or U.shape != (self.n_batch, N, self.nu):
            raise ShapeError(f"X, U: expected shapes ({self.n_batch}, {N + 1}, {self.nx}) and "
                             f"({self.n_batch}, {N}, {self.nu}), got {X.shape}, {U.shape}")
        check_no_nan(X, "X", finite=True)
        check_no_nan(U, "U", finite=True)
        for i, s in enumerate(self.solvers):
            for k in range(N + 1):
                s.set(k, "x", X[i, k])
                if k < N:
                    s.set(k, "u", U[i, k])
        self._prepared[:] = False
        self._any_prepared = False

    def reset(self, i: int | None = None) -> None:
        """Zero the iterate of instance ``i`` (all when ``None``), clear its status."""
        idx = range(self.n_batch) if i is None else [check_index(i, self.n_batch)]
        for j in idx:
            self.solvers[j].reset()
            self.status[j] = 0
            self._prepared[j] = False
        self._any_prepared = bool(self._prepared.any())

    def get_stats(self, field_: str | None = None) -> Any:
        """Batched iterations, time split [s] of the last solve (all instances), statuses
        and SQP iterations per instance, per instance the ``(qp_status, qp_iter)`` of
        every QP of the SQP loop (``qp_per_instance``), ``qp_unconverged`` and
        ``qp_unconverged_total`` ``(n_batch,)`` (QPs with status != 0, acados' status
        possibly 0: class docstring; ``None`` with ``check_qp_convergence = False``). With
        ``field_`` (as acados' ``get_stats(field)``) that entry alone."""
        return self._get_stats(field_)

    def _stats_dict(self) -> dict[str, Any]:
        st = self.stats
        d: dict[str, Any] = {k: getattr(st, k) for k in _TIMES}
        d["sqp_iter"] = st.sqp_iter
        d["time_exchange"] = st.time_parameters
        d["time_acados"] = st.time_preparation + st.time_feedback
        d["time_total"] = sum(d[k] for k in _TIMES) + st.time_parameters
        d["residuals"] = [r.copy() for r in st.residuals]
        d["status"] = self.status.copy()
        d["sqp_iter_per_instance"] = self._sqp_iter.copy()
        d["qp_per_instance"] = [np.array(q, dtype=int).reshape(-1, 2) for q in st.qp]
        return d
