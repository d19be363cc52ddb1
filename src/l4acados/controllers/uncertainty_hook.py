r"""The zero-order GP-MPC preparation hook: covariances and tightening for ``n`` instances.

After acados' preparation of the active instances :math:`i` (one residual call with
covariance :math:`\Sigma^d (n·N, nd, nd)` for all of them), per instance the covariances
:math:`\Sigma^i_k` are propagated and the selected bounds moved by the back-offs
:math:`\beta^i_j` before its QP: the formulas (Eqs. 5-6 of the paper, learned constraint
rows with their predictive variance :math:`\sigma^2_{\ell,j}` under the root) are in
:mod:`l4acados.controllers.zero_order_gpmpc`. The variances of learned rows are the
diagonal of the covariance ``(n·S, m, m)`` of that term's evaluation in this iteration
(the engine's ``last_evaluations``), written into the update array's σ² block
(:mod:`l4acados.uncertainty.tightening`).
Backends: ``"c"`` (the compiled custom update of :mod:`l4acados.uncertainty.custom_update`
in each instance's solver: one call per instance and iteration) and ``"numpy"`` (QP matrices
read through the Python interface, :mod:`l4acados.uncertainty.propagate`, bounds set with
``constraints_set``). Every instance has its own settings (``P0``, nominal bounds; ``K``,
``Σ_w``, ``γ`` set for all at once by the fronts).

The QP solved in the feedback phase uses the bounds tightened in this iteration on every
acados. acados >= 0.4 copies the model's bounds into the QP in the feedback phase; an older
acados (the PyPI build; :func:`l4acados._compat.qp_bounds_set_in_preparation`, read from its
headers) already did so in the preparation phase, so bounds written after it would reach
only the next QP. There, the ``"c"`` backend also moves the QP's bound vectors by the change
of each bound it writes (:math:`d_{lb} \mathrel{+}= lb_{new} - lb_{prep}`,
:math:`d_{ub} \mathrel{-}= ub_{new} - ub_{prep}` in acados' negated upper layout; no extra
cost beyond a few vector entries), and the ``"numpy"`` backend, which cannot write the QP
through acados' Python interface, runs acados' preparation phase of the instance once more
after writing the bounds: one more linearization (dynamics, cost and constraint Jacobians
at the same iterate) per instance and iteration, on that acados only, counted in
``time_hooks``.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from l4acados._compat import qp_bounds_set_in_preparation
from l4acados._output import capture
from l4acados.controllers.backends import exchange_call
from l4acados.errors import PropagationError, ShapeError
from l4acados.models.base import ResidualEvaluation
from l4acados.uncertainty.propagate import constraint_backoffs, propagate_covariances
from l4acados.uncertainty.tightening import (
    CMD_READ,
    CMD_UPDATE,
    TighteningLayout,
    UncertaintySettings,
)

__all__ = ["UncertaintyHook"]

_STATUS = {-1: "data array of the wrong length", -2: "update before configuration",
           -3: "unknown command", -4: "the solver has no QP memory"}


class UncertaintyHook:
    """Propagation and tightening of ``n`` instances (a batch preparation hook).

    ``covariance_update``: ``"zero-order"`` (every SQP iteration) or ``"fixed"`` (once per
    solve, after :meth:`new_solve`); ``backend``: ``"c"`` or ``"numpy"``, switchable
    between solves. :meth:`attach` hands it the instances' solvers.
    """

    per_instance = True  #: called as a batch hook by one controller too (``active = [0]``)

    def __init__(self, tightening: TighteningLayout | None, settings: UncertaintySettings | None,
                 n: int, covariance_update: str, backend: str, learned: Sequence[Any] = ()):
        self.n = n
        self.covariance_update, self.backend = covariance_update, backend
        self._fresh = True
        self.updates = 0  #: propagations run so far (one per hook call with work)
        self.solvers: tuple[Any, ...] = ()
        #: the LearnedConstraint terms whose rows add their model's variance
        self.learned_terms: tuple[Any, ...] = tuple(learned)
        for t in self.learned_terms:
            t.claim_tightening(self._wants_update)
        self.tightening: TighteningLayout | None = None
        self.settings: list[UncertaintySettings] = []
        if tightening is not None and settings is not None:
            self.set_layout(tightening, settings)

    def set_layout(self, tightening: TighteningLayout, settings: UncertaintySettings) -> None:
        """The structure and numbers (``tightening.learned[s]`` belongs to
        ``learned_terms[s]``); allocates the data arrays of the ``n`` instances."""
        lay = self.tightening = tightening
        n = self.n
        if len(lay.learned) != len(self.learned_terms):
            raise ValueError(f"tightening: expected {len(self.learned_terms)} learned row "
                             f"sets (one per learned term), got {len(lay.learned)}")
        self.settings = [settings] + [copy.deepcopy(settings) for _ in range(n - 1)]
        self._var_maps = _variance_maps(lay)
        self._cfg = np.zeros((n, lay.configure_len))
        self._upd = np.zeros((n, lay.update_len))
        self._upd[:, 0] = CMD_UPDATE
        self._read = np.zeros(lay.read_len)
        self._Sigma: list[np.ndarray | None] = [None] * n
        self._last_backend: list[str | None] = [None] * n
        self._dirty = np.ones(n, dtype=bool)
        self._have = np.zeros(n, dtype=bool)
        # the per-step constants of the C way (built once): each instance's update row, the
        # Σ^d block of instance 0's row (flat), its length; the C calls on the rows
        # (:meth:`_update_calls`, made again for new solvers or a new layout)
        self._rows = tuple(self._upd)
        self._sd_sl = slice(lay.upd_Sd, lay.upd_var)
        self._sd0 = self._upd[0, self._sd_sl]
        self._sd_size = lay.N * lay.nd * lay.nd
        self._calls: tuple[Any, ...] = ()
        self._calls_for: tuple[Any, ...] | None = None
        for i in range(n):
            self.set_initial_covariance(i, settings.P0)

    def attach(self, solvers) -> None:
        self.solvers = tuple(solvers)
        if self.backend == "c":
            for i in range(self.n):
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
        lay = self.tightening
        self.settings[i].P0 = P0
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
        key = self.tightening.key_at(stage, field_)
        if key is None:
            return None
        f = self.tightening.field(key)
        v = np.asarray(value, dtype=float).ravel()
        if v.shape != (f.size,):
            who = "" if self.n == 1 else f" of instance {i}"
            raise ShapeError(f"{field_}{who} at stage {stage}: expected shape ({f.size},), got "
                             f"{v.shape}")
        self.settings[i].nominal[key][stage - f.stages[0]] = v
        self._dirty[i] = True
        return v

    # ------------------------------------------------------------ the hook
    def after_preparation(self, batch: Any, active: np.ndarray, Z: np.ndarray,
                          evaluation: ResidualEvaluation | None) -> None:
        if not self._wants_update():
            return
        self._fresh = False
        # the quick way (one instance, C backend, a float64 array covariance of the expected
        # size): the checks and writes of the general way below on the prebuilt row, the
        # compiled update called without acados' per-call argument handling
        if (self.n == 1 and self.backend == "c" and active.shape == (1,)
                and evaluation is not None and self._sd_size):
            cov = evaluation.covariance
            if type(cov) is np.ndarray and cov.size == self._sd_size:
                self._sd0[:] = cov.reshape(-1)
                if self._var_maps:
                    self._learned_variances(batch.last_evaluations, active)
                if self._dirty[0]:
                    self._configure(0)
                row = self._rows[0]
                row[1] = 1.0
                self._update_calls()[0]()
                if row[1] != 0.0:
                    self._check(row, 0, "update")
                self._last_backend[0] = "c"
                self._have[0] = True
                self.updates += 1
                return
        self._after_preparation(batch, active, evaluation)

    def _after_preparation(self, batch: Any, active: np.ndarray,
                           evaluation: ResidualEvaluation | None) -> None:
        """The general way of :meth:`after_preparation` (any instances, either backend)."""
        lay, N = self.tightening, self.tightening.N
        if lay.nd > 0 and active.size and (evaluation is None or evaluation.covariance is None):
            raise PropagationError("the residual model returned no covariance: expected "
                                   f"({active.size * N}, {lay.nd}, {lay.nd}) (or construct "
                                   "with use_residual_covariance=False)")
        upd, Sd = self._upd, None
        if lay.nd > 0 and active.size:
            Sd = evaluation.covariance.reshape(active.size, N, lay.nd, lay.nd)
            upd[active, self._sd_sl] = Sd.reshape(active.size, -1)
        else:
            upd[active, self._sd_sl] = 0.0
        if self._var_maps and active.size:
            self._learned_variances(batch.last_evaluations, active)
        c = self.backend == "c"
        calls = self._update_calls() if c else ()
        for a, i in enumerate(active.tolist()):
            if c:
                if self._dirty[i]:
                    self._configure(i)
                row = self._rows[i]
                row[1] = 1.0
                calls[i]()
                if row[1] != 0.0:
                    self._check(row, i, "update")
            else:
                self._update_numpy(i, np.zeros((N, lay.nd, lay.nd)) if Sd is None else Sd[a])
                if qp_bounds_set_in_preparation():
                    self._prepare_again(i)
            self._last_backend[i] = self.backend
        self._have[active] = True
        self.updates += 1

    def _update_calls(self) -> tuple[Any, ...]:
        """Per instance, its solver's custom update on its update row as a call without
        arguments (:func:`~l4acados.controllers.backends.exchange_call`), made once for
        these solvers and this layout."""
        if self._calls_for is self.solvers:
            return self._calls
        self._calls = tuple(exchange_call(s, row) for s, row in zip(self.solvers, self._rows,
                                                                    strict=True))
        self._calls_for = self.solvers
        return self._calls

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
            raise PropagationError(f"{self._who(i)}custom update ({what}) failed with status "
                                   f"{status} ({_STATUS.get(status, 'unknown')}); expected 0")

    def _configure(self, i: int) -> None:
        self.settings[i].pack_configure(self.tightening, out=self._cfg[i])
        self.solvers[i].custom_update(self._cfg[i])
        self._check(self._cfg[i], i, "configure")
        self._dirty[i] = False

    def _update_numpy(self, i: int, Sd: np.ndarray) -> None:
        lay, st, solver = self.tightening, self.settings[i], self.solvers[i]
        N, nx, nu = lay.N, lay.nx, st.K.shape[0]
        get = solver.get_from_qp_in
        A = np.array([get(k, "A") for k in range(N)]).reshape(N, nx, nx)
        Bm = np.array([get(k, "B") for k in range(N)]).reshape(N, nx, nu)
        Sigma = propagate_covariances(A, Bm, st.K, Sd if lay.nd else None,
                                      st.B_d if lay.nd else None, st.W, None, st.P0)
        d = self._upd[i]
        self._Sigma[i] = Sigma
        CD: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}
        for f in lay.fields:
            if not f.stages:
                continue
            # the bound's rows as C x + D u (unit rows for x and u), u = û + K (x − x̂)
            rows, m, S = list(f.rows), f.n, len(f.stages)
            C, D = np.zeros((S, m, nx)), np.zeros((S, m, nu))
            for s, k in enumerate(f.stages):
                if f.kind in ("x", "u"):
                    (C if f.kind == "x" else D)[s, range(m), rows] = 1.0
                    continue
                if k not in CD:
                    CD[k] = (get(k, "C"), get(k, "D") if k < N else None)
                C[s] = CD[k][0][rows]
                if CD[k][1] is not None:
                    D[s] = CD[k][1][rows]
            s2 = None
            if f.learned:  # learned rows: + the model's variance
                v0 = lay.upd_var + f.var_offset
                s2 = d[v0:v0 + S * m].reshape(S, m)
            beta = constraint_backoffs(Sigma[list(f.stages)], C, D, st.K, st.gamma[f.key], s2)
            self._beta(i, f)[...] = beta
            for k, vec in zip(f.stages, self._moved(i, f), strict=True):
                solver.constraints_set(int(k), f.field, vec)
        d[1] = 0.0

    # ------------------------------------------------------------ results
    def require(self, i: int) -> None:
        if not self._have[i]:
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

    def _beta(self, i: int, f: Any) -> np.ndarray:
        """Instance ``i``'s back-offs of field ``f`` (a view into its update array),
        ``(len(f.stages), f.n)``."""
        o = self.tightening.upd_beta + f.beta_offset
        return self._upd[i, o:o + len(f.stages) * f.n].reshape(len(f.stages), f.n)

    def _moved(self, i: int, f: Any) -> np.ndarray:
        """Instance ``i``'s nominal bounds of ``f`` moved in by its back-offs,
        ``(len(f.stages), f.size)``."""
        V = self.settings[i].nominal[f.key].copy()
        V[:, list(f.idx)] += (1.0 if f.lower else -1.0) * self._beta(i, f)
        return V

    def backoffs(self, i: int) -> dict[str, np.ndarray]:
        """Back-offs per tightened field of instance ``i``'s last update: path fields
        ``(N+1, n)`` (NaN where not tightened), terminal fields ``(n,)``."""
        self.require(i)
        N = self.tightening.N
        out: dict[str, np.ndarray] = {}
        for f in self.tightening.fields:
            vals = self._beta(i, f)
            if f.stages == (N,) and f.key.endswith("_e"):
                out[f.key] = vals[0].copy()
            else:
                out[f.key] = np.full((N + 1, f.n), np.nan)
                out[f.key][list(f.stages)] = vals
        return out

    def tightened_bounds(self, i: int) -> dict[str, np.ndarray]:
        """The full bound vectors of instance ``i``'s last update: ``(N+1, size)`` (terminal
        ``(size,)``), nominal where not tightened."""
        self.require(i)
        N = self.tightening.N
        out: dict[str, np.ndarray] = {}
        for f in self.tightening.fields:
            V = self._moved(i, f)
            if f.key.endswith("_e"):
                out[f.key] = V[0]
            else:
                out[f.key] = np.full((N + 1, f.size), np.nan)
                out[f.key][list(f.stages)] = V
        return out


def _variance_maps(lay: TighteningLayout) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Per learned row set ``s``: ``(dst, src)`` index arrays, ``dst`` into the σ² block of
    the update array, ``src`` into the term's per-instance variances ``(S·m,)`` (stage
    position in the term's stages times ``m`` plus the model output)."""
    dst: list[list[int]] = [[] for _ in lay.learned]
    src: list[list[int]] = [[] for _ in lay.learned]
    for f in lay.fields:
        if not f.learned:
            continue
        for s, k in enumerate(f.stages):
            for j, (s_, out) in enumerate(f.var_src):
                if s_ < 0:
                    continue
                lr = lay.learned[s_]
                dst[s_].append(f.var_offset + s * f.n + j)
                src[s_].append(lr.stages.index(k) * lr.m + out)
    return tuple((np.asarray(a, dtype=int), np.asarray(b, dtype=int))
                 for a, b in zip(dst, src, strict=True))
