r"""The zero-order GP-MPC preparation hook: covariances and tightening for ``n`` instances.

After acados' preparation of the active instances :math:`i` (one residual call with
covariance :math:`\Sigma^d (n·N, nd, nd)` for all of them), per instance the covariances
:math:`\Sigma^i_k` are propagated and the selected bounds moved by the back-offs
:math:`\beta^i_j` before its QP (the formulas: :mod:`l4acados.controllers.zero_order_gpmpc`).
The hook writes each instance's :math:`\Sigma^d` and the variances of learned rows (the
diagonal of the covariance ``(n·S, m, m)`` of that term's evaluation in this iteration)
into its update array (:mod:`l4acados.uncertainty.tightening`) and runs the update on it:
``"c"``, the compiled custom update of :mod:`l4acados.uncertainty.custom_update` in the
instance's solver, or ``"numpy"``, its twin
:func:`~l4acados.uncertainty.propagate.update_numpy`. Every instance has its own settings
(``P0``, nominal bounds; ``K``, ``Σ_w``, ``γ`` set for all at once by the fronts).

On an acados that copies the bounds into the QP in the preparation phase
(:func:`l4acados._compat.qp_bounds_set_in_preparation`: the PyPI build) the C update also
moves the QP's bound vectors, and the numpy backend runs the preparation phase once more
(docs: *Zero-order GP-MPC*, which QP gets the tightened bounds).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from l4acados._compat import qp_bounds_set_in_preparation
from l4acados._exchange import exchange_call
from l4acados._output import capture
from l4acados.errors import PropagationError, ShapeError
from l4acados.models.base import ResidualEvaluation
from l4acados.uncertainty.custom_update import STATUS_MESSAGES
from l4acados.uncertainty.propagate import update_numpy
from l4acados.uncertainty.tightening import (
    CMD_READ,
    CMD_UPDATE,
    TighteningLayout,
    UncertaintySettings,
    check_matrix,
)

__all__ = ["UncertaintyHook"]

_BOUND_FIELDS = ("lbx", "ubx", "lbu", "ubu", "lg", "ug", "lh", "uh")


def negative(variances: np.ndarray) -> bool:
    """Whether some of ``variances`` are negative beyond round-off (``-1e-9`` relative to
    the largest; a GP's predictive variance may be a little below 0 at its data)."""
    return bool(variances.min() < -1e-9 * max(1.0, float(np.abs(variances).max())))


class UncertaintyHook:
    """Propagation and tightening of ``n`` instances (a batch preparation hook).

    ``covariance_update``: ``"zero-order"`` (every SQP iteration) or ``"fixed"`` (once per
    solve, after :meth:`new_solve`); ``backend``: ``"c"`` or ``"numpy"``, switchable
    between solves. :meth:`attach` hands it the instances' solvers.
    """

    per_instance = True  #: called as a batch hook by one controller too (``active = [0]``)

    def __init__(self, n: int, covariance_update: str, backend: str,
                 learned: Sequence[Any] = ()):
        self.n = n
        self.covariance_update, self.backend = covariance_update, backend
        self._fresh = True
        self.updates = 0  #: propagations run so far (one per hook call with work)
        self.solvers: tuple[Any, ...] = ()
        #: the LearnedConstraint terms whose rows add their model's variance
        self.learned_terms: tuple[Any, ...] = tuple(learned)
        for t in self.learned_terms:
            t.claim_tightening(self._wants_update)
        self.tightening: TighteningLayout | None = None  #: from :meth:`set_layout`
        self.settings: list[UncertaintySettings] = []

    def set_layout(self, tightening: TighteningLayout, settings: UncertaintySettings) -> None:
        """The structure and numbers (``tightening.learned[s]`` belongs to
        ``learned_terms[s]``); allocates the data arrays of the ``n`` instances."""
        lay = self.tightening = tightening
        n = self.n
        if len(lay.learned) != len(self.learned_terms):
            raise ValueError(f"tightening: expected {len(self.learned_terms)} learned row "
                             f"sets (one per learned term), got {len(lay.learned)}")
        self.settings = [settings] + [copy.deepcopy(settings) for _ in range(n - 1)]
        self._var_maps = lay.variance_maps()
        self._cfg = np.zeros((n, lay.configure_len))
        self._upd = np.zeros((n, lay.update_len))
        self._upd[:, 0] = CMD_UPDATE
        self._read = np.zeros(lay.read_len)
        self._Sigma: list[np.ndarray | None] = [None] * n  #: of the numpy backend
        self._last_backend: list[str | None] = [None] * n  #: None: no update yet
        self._dirty = np.ones(n, dtype=bool)
        # the per-step constants (built once): each instance's update row, the Σ^d block of
        # instance 0's row (flat) and its length
        self._rows = tuple(self._upd)
        self._sd_sl = slice(lay.upd_Sd, lay.upd_var)
        self._sd0 = self._upd[0, self._sd_sl]
        self._sd_size = lay.N * lay.nd * lay.nd
        for i in range(n):
            self.set_initial_covariance(i, settings.P0)
        if self.solvers:  # a new layout: new rows to call the updates on
            self.attach(self.solvers)

    def attach(self, solvers) -> None:
        """The instances' solvers; per instance its custom update on its update row, as a
        call without arguments (:func:`~l4acados._exchange.exchange_call`)."""
        self.solvers = tuple(solvers)
        self._calls = tuple(exchange_call(s, row) for s, row in zip(self.solvers, self._rows,
                                                                    strict=True))
        if self.backend == "c":
            for i in range(len(self.solvers)):
                self._configure(i)

    # ------------------------------------------------------------ settings
    def new_solve(self) -> None:
        """A new solve begins (``"fixed"`` updates once per solve)."""
        self._fresh = True

    def _wants_update(self) -> bool:
        return self.covariance_update == "zero-order" or self._fresh

    @property
    def needs_covariance(self) -> bool:
        return self.tightening.nd > 0 and self._wants_update()

    def set_initial_covariance(self, i: int, P0: np.ndarray) -> None:
        """Instance ``i``'s :math:`\\Sigma_0` ``(nx, nx)`` (checked: symmetric PSD)."""
        lay = self.tightening
        self.settings[i].P0 = P0 = check_matrix(P0, (lay.nx, lay.nx), "P0", psd=True)
        self._upd[i, lay.upd_P0:lay.upd_Sd] = P0.ravel()

    def set_common(self, **values: Any) -> None:
        """Set ``K``, ``W`` and/or ``gamma`` of every instance (applied at the next update)."""
        for st in self.settings:
            for k, v in values.items():
                setattr(st, k, copy.deepcopy(v))
        self._dirty[:] = True

    def record_nominal(self, i: int, stage: int, field_: str, value) -> np.ndarray | None:
        """For a tightened ``field_`` at ``stage``: the nominal bound vector of instance
        ``i`` (checked, recorded, tightened at the next update); else ``None``."""
        if field_ not in _BOUND_FIELDS:  # (quick: not a bound)
            return None
        v = self.settings[i].set_nominal(self.tightening, stage, field_, value,
                                         "" if self.n == 1 else f" of instance {i}")
        if v is not None:
            self._dirty[i] = True
        return v

    # ------------------------------------------------------------ the hook
    def after_preparation(self, batch: Any, active: np.ndarray, Z: np.ndarray,
                          evaluation: ResidualEvaluation | None) -> None:
        if not self._wants_update():
            return
        self._fresh = False
        lay, upd = self.tightening, self._upd
        cov = None if evaluation is None else evaluation.covariance
        if self.n == 1 and self._sd_size and type(cov) is np.ndarray \
                and cov.size == self._sd_size:
            self._sd0[:] = cov.reshape(-1)  # one instance: straight into its prebuilt row
        elif lay.nd > 0 and active.size:
            if cov is None:
                raise PropagationError("the residual model returned no covariance: expected "
                                       f"({active.size * lay.N}, {lay.nd}, {lay.nd}) (or "
                                       "construct with use_residual_covariance=False)")
            Sd = cov.reshape(active.size, lay.N, lay.nd, lay.nd)
            upd[active, self._sd_sl] = Sd.reshape(active.size, -1)
        if self._var_maps and active.size:
            self._learned_variances(batch.last_evaluations, active)
        if self.backend == "c":
            for i in active.tolist():
                if self._dirty[i]:
                    self._configure(i)
                row = self._rows[i]
                row[1] = 1.0
                self._calls[i]()
                if row[1] != 0.0:
                    self._check(row, i, "update")
                self._last_backend[i] = "c"
        else:
            for i in active.tolist():
                self._Sigma[i] = update_numpy(lay, self.settings[i], self.solvers[i], upd[i])
                if qp_bounds_set_in_preparation():
                    self._prepare_again(i)
                self._last_backend[i] = "numpy"
        self.updates += 1

    def _learned_variances(self, evaluations: Mapping[Any, ResidualEvaluation],
                           active: np.ndarray) -> None:
        """σ²_ℓ of the learned rows of the active instances into their update arrays, from
        the evaluation (with covariance) of this iteration's one model call."""
        o = self.tightening.upd_var
        for s_, (dst, src) in enumerate(self._var_maps):
            t = self.learned_terms[s_]
            ev = evaluations.get(t)
            if ev is None or ev.covariance is None:
                raise PropagationError(
                    f"{t!r}: tighten= needs the model's predictive covariance, the model "
                    f"returned none: expected ({active.size * len(t.stages)}, {t.m}, {t.m})")
            cov = np.asarray(ev.covariance)
            M = active.size * len(t.stages)
            if cov.shape != (M, t.m, t.m):
                raise ShapeError(f"{t!r}: the model's covariance expected shape "
                                 f"({M}, {t.m}, {t.m}), got {cov.shape}")
            var = np.diagonal(cov, axis1=1, axis2=2).reshape(active.size, -1)  # (n, S m)
            if var.min(initial=0.0) < 0.0 and negative(var):
                raise PropagationError(f"{t!r}: the model's variance {var.min():.3g} < 0: "
                                       f"expected positive semi-definite covariances")
            self._upd[active[:, None], o + dst[None, :]] = var[:, src]

    def _prepare_again(self, i: int) -> None:
        """acados' preparation phase of instance ``i`` again, at the same iterate and
        parameters (same QP matrices), so that its QP takes the bounds just written (an
        acados that copies bounds into the QP in the preparation phase). Its status is
        that of the preparation before, reported by the controller."""
        solver = self.solvers[i]
        solver.options_set("rti_phase", 1)
        capture.begin()  # acados' C output -> l4acados._output
        try:
            solver.solve()
        finally:
            capture.end()

    def _who(self, i: int) -> str:
        return "" if self.n == 1 else f"instance {i}: "

    def _check(self, data: np.ndarray, i: int, what: str) -> None:
        status = int(data[1])
        if status != 0:
            why = STATUS_MESSAGES.get(status, "unknown")
            raise PropagationError(f"{self._who(i)}custom update ({what}) failed with status "
                                   f"{status} ({why}); expected 0")

    def _configure(self, i: int) -> None:
        self.settings[i].pack_configure(self.tightening, out=self._cfg[i])
        self.solvers[i].custom_update(self._cfg[i])
        self._check(self._cfg[i], i, "configure")
        self._dirty[i] = False

    # ------------------------------------------------------------ results
    def require(self, i: int) -> None:
        if self._last_backend[i] is None:
            raise PropagationError(f"{self._who(i)}no covariance propagation has run yet: call "
                                   "solve() or preparation() first")

    def covariances(self, i: int) -> np.ndarray:
        """:math:`\\Sigma^i_0..\\Sigma^i_N` ``(N+1, nx, nx)`` of instance ``i``'s last update."""
        self.require(i)
        lay = self.tightening
        if self._last_backend[i] == "numpy":
            return self._Sigma[i].copy()
        d = self._read
        d[0], d[1] = CMD_READ, 1.0
        self.solvers[i].custom_update(d)
        self._check(d, i, "read")
        return d[2:].reshape(lay.N + 1, lay.nx, lay.nx).copy()

    def backoffs(self, i: int) -> dict[str, np.ndarray]:
        """Back-offs per tightened field of instance ``i``'s last update: path fields
        ``(N+1, n)`` (NaN where not tightened), terminal fields ``(n,)``."""
        self.require(i)
        lay = self.tightening
        return {f.key: lay.by_stage(f, lay.beta(self._upd[i], f)) for f in lay.fields}

    def tightened_bounds(self, i: int) -> dict[str, np.ndarray]:
        """The full bound vectors of instance ``i``'s last update: ``(N+1, size)`` (terminal
        ``(size,)``), nominal where not tightened."""
        self.require(i)
        lay, st = self.tightening, self.settings[i]
        return {f.key: lay.by_stage(f, st.moved(lay, self._upd[i], f)) for f in lay.fields}
