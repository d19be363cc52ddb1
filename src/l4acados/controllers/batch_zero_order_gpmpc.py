r"""Zero-order GP-MPC for many instances of one OCP: one GP call with covariance for all.

Every SQP iteration of the batch calls the residual model **once** on all instances and
stages, ``Z: (n_batch·N, nz)`` -> mean, Jacobian and covariance
``Σ^d (n_batch·N, nd, nd)``; then, per instance :math:`i` and in C (the compiled custom
update of :class:`~l4acados.controllers.zero_order_gpmpc.ZeroOrderGPMPC`),

.. math::
   \Sigma^i_{k+1} = (A^i_k + B^i_k K)\,\Sigma^i_k\,(A^i_k + B^i_k K)^\top
                    + B_d\,\Sigma^d(\hat z^i_k)\,B_d^\top + G \Sigma_w G^\top,
   \qquad \beta^i_j = \gamma_j \sqrt{(C_j + D_j K)\,\Sigma^i_k\,(C_j + D_j K)^\top},

and its selected constraints are tightened by :math:`\beta^i` before its QP. Each instance
has its own initial covariance :math:`P^i_0` and nominal bounds; process noise, feedback
gain and :math:`\gamma` are common. Instance ``i`` follows exactly the iterates of its own
``ZeroOrderGPMPC`` (C backend) on the same data.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from l4acados import _compat
from l4acados.controllers.batch_residual_learning_mpc import (
    BatchResidualLearningMPC,
    BatchSolveResult,
    _check_index,
    _with_batch_functionality,
)
from l4acados.controllers.zero_order_gpmpc import CovarianceUpdate, ZeroOrderGPMPC
from l4acados.errors import PropagationError, ShapeError
from l4acados.models.base import ResidualEvaluation, ResidualModel
from l4acados.transform import Linearization
from l4acados.uncertainty.tightening import CMD_READ, CMD_UPDATE, check_matrix, noise_matrix

__all__ = ["BatchZeroOrderGPMPC"]

_BOUND_FIELDS = ("lbx", "ubx", "lbu", "ubu", "lg", "ug", "lh", "uh")


class _Hook:
    def __init__(self, owner: BatchZeroOrderGPMPC):
        self.owner = owner

    @property
    def needs_covariance(self) -> bool:
        o = self.owner
        return o.tightening.nd > 0 and o._wants_update()

    def after_preparation(self, batch, active, Z, evaluation) -> None:
        self.owner._after_preparation(active, evaluation)


class BatchZeroOrderGPMPC:
    """``n_batch`` instances of :class:`ZeroOrderGPMPC` (C backend) with one model call.

    Parameters are those of :class:`ZeroOrderGPMPC` plus ``n_batch`` and ``num_threads``
    (see :class:`BatchResidualLearningMPC`). Attributes: ``batch`` (the inner
    :class:`BatchResidualLearningMPC`), ``tightening``, ``settings`` (per instance, a list),
    ``n_batch, N, nx, nu``.
    """

    def __init__(self, ocp, n_batch: int, B: np.ndarray | None = None,
                 residual_model: ResidualModel | None = None, *,
                 probability: float | Mapping[str, float | Sequence[float]] | None = None,
                 backoff_scaling_gamma: float | None = None,
                 covariance_update: CovarianceUpdate = "zero-order",
                 use_residual_covariance: bool = True,
                 linearization: Linearization = "embedded", num_threads: int = 1,
                 use_cython: bool = True, cache_dir=None, backend: str = "auto",
                 zoro_description: Any = None):
        if isinstance(n_batch, bool) or not isinstance(n_batch, (int, np.integer)):
            raise TypeError(f"n_batch: expected an int >= 1, got {type(n_batch).__name__}")
        if n_batch < 1:
            raise ValueError(f"n_batch: expected an int >= 1, got {n_batch}")
        if backend not in ("auto", "list", "batch"):
            raise ValueError(f"backend: expected 'auto', 'list' or 'batch', got {backend!r}")
        # a batch of one gains nothing from acados' batch solver but its Python overhead
        use_batch = _compat.has_batch_solver() and (
            backend == "batch" or (backend == "auto" and int(n_batch) > 1))
        if backend == "batch" and not use_batch:
            raise NotImplementedError("backend='batch' needs acados' AcadosOcpBatchSolver; "
                                      "this installation has none: use backend='list'")
        if use_batch:
            ocp = _with_batch_functionality(ocp)
            use_cython = False
        proto = ZeroOrderGPMPC(ocp, B, residual_model, probability=probability,
                               backoff_scaling_gamma=backoff_scaling_gamma,
                               covariance_update=covariance_update, backend="c",
                               use_residual_covariance=use_residual_covariance,
                               linearization=linearization, use_cython=use_cython,
                               cache_dir=cache_dir, zoro_description=zoro_description)
        self.covariance_update = covariance_update
        self.tightening = proto.tightening
        self._proto = proto
        bs = _compat.load_batch_solver(proto.mpc.solver, int(n_batch), num_threads) \
            if use_batch else None
        self.batch = BatchResidualLearningMPC._from_prototype(
            proto.mpc, int(n_batch), num_threads=num_threads, hooks=(_Hook(self),),
            batch_solver=bs)
        n = self.n_batch = self.batch.n_batch
        self.N, self.nx, self.nu = self.batch.N, self.batch.nx, self.batch.nu
        lay = self.tightening
        self.settings = [copy.deepcopy(proto.settings) for _ in range(n)]
        self._cfg = np.zeros((n, lay.configure_len))
        self._upd = np.zeros((n, lay.update_len))
        self._upd[:, 0] = CMD_UPDATE
        for i in range(n):
            self._upd[i, lay.upd_P0:lay.upd_Sd] = self.settings[i].P0.ravel()
        self._read = np.zeros(lay.read_len)
        self._dirty = np.ones(n, dtype=bool)
        self._have = np.zeros(n, dtype=bool)
        self._fresh = True
        self.covariance_updates = 0
        for i in range(n):
            self._configure(i)

    # ------------------------------------------------------------ iteration
    def preparation(self) -> None:
        """One model call (with covariance), acados preparation, propagation and tightening
        in C for every instance."""
        self._fresh = True
        self.batch.preparation()

    def feedback(self, *, raise_on_failure: bool = True) -> BatchSolveResult:
        """QP and step of every prepared instance with its tightened bounds (as
        :meth:`BatchResidualLearningMPC.feedback`)."""
        return self.batch.feedback(raise_on_failure=raise_on_failure)

    def solve(self, *, raise_on_failure: bool = True) -> BatchSolveResult:
        """Solve all instances (as :meth:`BatchResidualLearningMPC.solve`), propagating and
        tightening at every SQP iteration."""
        self._fresh = True
        return self.batch.solve(raise_on_failure=raise_on_failure)

    def solve_for_x0(self, X0: np.ndarray, *, raise_on_failure: bool = True) -> np.ndarray:
        """``X0 (n_batch, nx)`` -> ``U0 (n_batch, nu)``."""
        self._fresh = True
        return self.batch.solve_for_x0(X0, raise_on_failure=raise_on_failure)

    status = property(lambda self: self.batch.status, doc="(n_batch,) last statuses")
    last_result = property(lambda self: self.batch.last_result)

    def get_solution(self) -> tuple[np.ndarray, np.ndarray]:
        """``X (n_batch, N+1, nx)``, ``U (n_batch, N, nu)`` of the current iterates."""
        return self.batch.get_solution()

    def get_stats(self) -> dict[str, Any]:
        """As :meth:`BatchResidualLearningMPC.get_stats`."""
        return self.batch.get_stats()

    def get(self, i: int, stage: int, field_: str) -> np.ndarray:
        """Like ``AcadosOcpSolver.get`` for instance ``i``."""
        return self.batch.get(i, stage, field_)

    def set(self, i: int, stage: int, field_: str, value) -> None:
        """As :meth:`BatchResidualLearningMPC.set`; tightened bound fields set the instance's
        nominal bounds (tightened at its next update)."""
        if field_ in _BOUND_FIELDS and self._record_nominal(i, stage, field_, value):
            return
        self.batch.set(i, stage, field_, value)

    constraints_set = set

    def set_all(self, stage: int, field_: str, values) -> None:
        """``values (n_batch, dim)``: row ``i`` goes to instance ``i`` (see :meth:`set`)."""
        v = self.batch._check_batch(values, None, f"{field_} at stage {stage}")
        for i in range(self.n_batch):
            self.set(i, stage, field_, v[i])

    def set_params(self, P: np.ndarray) -> None:
        """The user's parameters of all instances and stages, ``P (n_batch, N+1, np)``."""
        self.batch.set_params(P)

    def cost_set(self, i: int, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.cost_set`` for instance ``i``."""
        self.batch.cost_set(i, stage, field_, value)

    def reset(self, i: int | None = None) -> None:
        """Zero the iterate of instance ``i`` (all when ``None``), clear its status."""
        self.batch.reset(i)

    # ------------------------------------------------------------ uncertainty settings
    def set_initial_covariance(self, i: int, P0: np.ndarray) -> None:
        """:math:`\\Sigma^i_0` ``(nx, nx)`` of instance ``i``."""
        i = _check_index(i, self.n_batch)
        lay = self.tightening
        self.settings[i].P0 = check_matrix(P0, (self.nx, self.nx), "P0", psd=True)
        self._upd[i, lay.upd_P0:lay.upd_Sd] = self.settings[i].P0.ravel()

    def set_process_noise(self, W: np.ndarray, G: np.ndarray | None = None) -> None:
        """Common :math:`\\Sigma_w` ``(nw, nw)`` and ``G`` ``(nx, nw)``."""
        Wm = noise_matrix(W, G, self.nx)
        for st in self.settings:
            st.W = Wm.copy()
        self._dirty[:] = True

    def set_feedback_gain(self, K: np.ndarray | None) -> None:
        """Common ancillary feedback ``K`` ``(nu, nx)`` (``u = û + K (x − x̂)``); ``None``: zero."""
        K = np.zeros((self.nu, self.nx)) if K is None else check_matrix(
            K, (self.nu, self.nx), "K")
        for st in self.settings:
            st.K = K.copy()
        self._dirty[:] = True

    # ------------------------------------------------------------ results
    def get_covariances(self, i: int) -> np.ndarray:
        """:math:`\\Sigma^i_0..\\Sigma^i_N` ``(N+1, nx, nx)`` of instance ``i``'s last update."""
        i = _check_index(i, self.n_batch)
        if not self._have[i]:
            raise PropagationError(f"instance {i}: no covariance propagation has run yet")
        lay, d = self.tightening, self._read
        d[0], d[1] = CMD_READ, 1.0
        self.batch.solvers[i].custom_update(d)
        self._check(d, i, "read")
        return d[2:].reshape(lay.N + 1, lay.nx, lay.nx).copy()

    def get_backoffs(self, i: int) -> dict[str, np.ndarray]:
        """Back-offs of instance ``i``, as :meth:`ZeroOrderGPMPC.get_backoffs`."""
        i = _check_index(i, self.n_batch)
        if not self._have[i]:
            raise PropagationError(f"instance {i}: no covariance propagation has run yet")
        lay = self.tightening
        out: dict[str, np.ndarray] = {}
        for f in lay.fields:
            o = lay.upd_beta + f.beta_offset
            vals = self._upd[i, o:o + len(f.stages) * f.n].reshape(len(f.stages), f.n)
            if f.stages == (lay.N,) and f.key.endswith("_e"):
                out[f.key] = vals[0].copy()
            else:
                full = np.full((lay.N + 1, f.n), np.nan)
                full[list(f.stages)] = vals
                out[f.key] = full
        return out

    # ------------------------------------------------------------ internals
    def _record_nominal(self, i: int, stage: int, field_: str, value) -> bool:
        i = _check_index(i, self.n_batch)
        key = self.tightening.key_at(stage, field_)
        if key is None:
            return False
        f = self.tightening.field(key)
        v = np.asarray(value, dtype=float).ravel()
        if v.shape != (f.size,):
            raise ShapeError(f"{field_} of instance {i} at stage {stage}: expected shape "
                             f"({f.size},), got {v.shape}")
        self.settings[i].nominal[key][stage - f.stages[0]] = v
        self._dirty[i] = True
        self.batch.constraints_set(i, stage, field_, v)
        return True

    def _wants_update(self) -> bool:
        return self.covariance_update == "zero-order" or self._fresh

    @staticmethod
    def _check(data: np.ndarray, i: int, what: str) -> None:
        if int(data[1]) != 0:
            raise PropagationError(f"instance {i}: custom update ({what}) failed with status "
                                   f"{int(data[1])}; expected 0")

    def _configure(self, i: int) -> None:
        self.settings[i].pack_configure(self.tightening, out=self._cfg[i])
        self.batch.solvers[i].custom_update(self._cfg[i])
        self._check(self._cfg[i], i, "configure")
        self._dirty[i] = False

    def _after_preparation(self, active: np.ndarray, ev: ResidualEvaluation | None) -> None:
        if not self._wants_update():
            return
        self._fresh = False
        lay, N = self.tightening, self.N
        if lay.nd > 0 and active.size and (ev is None or ev.covariance is None):
            raise PropagationError("the residual model returned no covariance: expected "
                                   f"({active.size * N}, {lay.nd}, {lay.nd})")
        Sd_all = None if lay.nd == 0 or ev is None else ev.covariance.reshape(
            active.size, N * lay.nd * lay.nd)
        upd = self._upd
        if Sd_all is not None:
            upd[active, lay.upd_Sd:lay.upd_beta] = Sd_all
        else:
            upd[active, lay.upd_Sd:lay.upd_beta] = 0.0
        upd[active, 1] = 1.0
        solvers = self.batch.solvers
        for i in active:
            if self._dirty[i]:
                self._configure(i)
            solvers[i].custom_update(upd[i])
        bad = active[upd[active, 1] != 0.0]
        if bad.size:
            self._check(upd[bad[0]], int(bad[0]), "update")
        self._have[active] = True
        self.covariance_updates += 1
