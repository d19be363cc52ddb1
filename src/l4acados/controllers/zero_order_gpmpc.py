r"""Zero-order GP-MPC: residual-learning MPC with covariance propagation and tightening.

Dynamics :math:`x_{k+1} = F(x_k, u_k) + B_d\, g(x_k, u_k) + G w_k` with a residual model
whose prediction is Gaussian, :math:`g \sim \mathcal N(\mu^d, \Sigma^d)`, and
:math:`w_k \sim \mathcal N(0, \Sigma_w)`. Between the linearization (acados' preparation
phase) and the QP of every SQP iteration the state covariances along the current iterate
are propagated (paper, Eq. 5, with an optional ancillary feedback
:math:`u = \hat u + K (x - \hat x)`),

.. math::
   \Sigma_0 = P_0,\qquad
   \Sigma_{k+1} = (A_k + B_k K)\,\Sigma_k\,(A_k + B_k K)^\top
                  + B_d\,\Sigma^d(\hat z_k)\,B_d^\top + G \Sigma_w G^\top,

with :math:`A_k, B_k` the QP's dynamics Jacobians (nominal plus :math:`B_d \hat G`) and
:math:`\Sigma^d(\hat z_k)` ``(N, nd, nd)`` from the same batched residual call that gives the
mean and Jacobian, and each selected constraint is tightened by (Eq. 6)

.. math:: \beta_j = \gamma_j \sqrt{(C_j + D_j K)\,\Sigma_k\,(C_j + D_j K)^\top},
          \qquad \gamma_j = \Phi^{-1}(p_j).

The uncertainty is described by an acados ``ZoroDescription`` on the nominal OCP
(``ocp.zoro_description``): ``P0_mat`` :math:`P_0`, ``W_mat`` :math:`\Sigma_w`,
``unc_jac_G_mat`` :math:`G` (default identity), ``fdbk_K_mat`` :math:`K` (default zero;
sign convention :math:`u = \hat u + K (x - \hat x)`, i.e. :math:`A + BK`: acados' own zoRO
template propagates with :math:`A - BK`, so negate a gain taken from there),
``backoff_scaling_gamma`` and the index lists
``idx_lbx_t, idx_ubx_t, idx_lbu_t, idx_ubu_t, idx_lg_t, idx_ug_t, idx_lh_t, idx_uh_t`` plus
their terminal ``*_e_t`` versions (indices into the respective bound vectors; see
:mod:`l4acados.uncertainty.tightening` for the stages each applies to).

Backends: ``"c"`` (default) runs both formulas inside the solver, compiled from this
project's BLASFEO template as acados custom update (one call per SQP iteration); ``"numpy"``
reads the QP matrices through the Python interface, evaluates
:mod:`l4acados.uncertainty.propagate` and sets the bounds with ``constraints_set``.

Variants (Table I of the paper): ``covariance_update="zero-order"`` re-tightens at every SQP
iteration; ``"fixed"`` (cautious GP-MPC) computes covariances and tightenings once per
:meth:`ZeroOrderGPMPC.solve`, at the initial iterate (the previous sampling time's
prediction), and keeps them while the OCP is solved to convergence. For SQP-RTI the two
coincide.

After each update :meth:`~ZeroOrderGPMPC.get_covariances` ``(N+1, nx, nx)`` and
:meth:`~ZeroOrderGPMPC.get_backoffs` return what was used. With the C backend nothing is
recomputed: the back-offs are written by the C code into the array passed to the update,
and the covariances, kept in the solver's custom-update memory, are copied out by one
extra C call when :meth:`~ZeroOrderGPMPC.get_covariances` is called (so the SQP loop
does not pay for copying ``(N+1)·nx²`` numbers it does not need).
"""

from __future__ import annotations

import copy
import logging
import weakref
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from l4acados._acados import acados_template
from l4acados._compat import without_zoro_description
from l4acados.controllers.residual_learning_mpc import PreparationHook, ResidualLearningMPC
from l4acados.errors import PropagationError, ShapeError
from l4acados.models.base import ResidualEvaluation, ResidualModel
from l4acados.transform import Linearization
from l4acados.uncertainty.custom_update import (
    CUSTOM_UPDATE_FILENAME,
    CUSTOM_UPDATE_HEADER_FILENAME,
    render_custom_update,
)
from l4acados.uncertainty.propagate import constraint_backoffs, propagate_covariances
from l4acados.uncertainty.tightening import (
    CMD_READ,
    CMD_UPDATE,
    TighteningLayout,
    UncertaintySettings,
    ZoroDescriptionError,
    check_matrix,
    gammas,
    noise_matrix,
    tightening_layout,
    uncertainty_settings,
)

__all__ = ["PropagationError", "ZeroOrderGPMPC"]

logger = logging.getLogger(__name__)

CovarianceUpdate = Literal["zero-order", "fixed"]
Backend = Literal["c", "numpy"]
_BOUND_FIELDS = ("lbx", "ubx", "lbu", "ubu", "lg", "ug", "lh", "uh")
_STATUS = {-1: "data array of the wrong length", -2: "update before configuration",
           -3: "unknown command", -4: "the solver has no QP memory"}


class _Hook:
    """The preparation hook handed to the inner ResidualLearningMPC."""

    def __init__(self, owner: ZeroOrderGPMPC):
        self._owner = weakref.ref(owner)

    @property
    def needs_covariance(self) -> bool:
        owner = self._owner()
        return owner is not None and owner._wants_covariance()

    def after_preparation(self, mpc: ResidualLearningMPC, Z: np.ndarray,
                          evaluation: ResidualEvaluation | None) -> None:
        owner = self._owner()
        if owner is not None:
            owner._after_preparation(evaluation)


class ZeroOrderGPMPC:
    """Zero-order GP-MPC on a :class:`ResidualLearningMPC` (see module docstring).

    Parameters
    ----------
    ocp:
        Nominal ``AcadosOcp`` carrying ``ocp.zoro_description`` (an acados
        ``ZoroDescription``, or the dict ``process_zoro_description`` returns); it is not
        modified.
    B:
        ``(nx, nd)`` map :math:`B_d` of the residual onto the state (default identity).
    residual_model:
        A :class:`ResidualModel` whose ``evaluate(..., covariance=True)`` gives
        :math:`\\Sigma^d` ``(N, nd, nd)``; ``None``: nominal model with process noise only.
    probability:
        Satisfaction probabilities :math:`p_j` (:math:`\\gamma_j = \\Phi^{-1}(p_j)`): one
        number for all tightened constraints, or a mapping field -> number or one value
        per entry of the field's index list, e.g. ``{"ubx": 0.95, "lh": [0.9, 0.99]}``.
    backoff_scaling_gamma:
        Common :math:`\\gamma` for all constraints not given in ``probability`` (default:
        the description's ``backoff_scaling_gamma``).
    covariance_update:
        ``"zero-order"`` (every SQP iteration) or ``"fixed"`` (once per solve).
    backend:
        ``"c"`` (compiled custom update, default) or ``"numpy"`` (reference). Both run on
        the same compiled solver; the attribute ``backend`` may be switched between solves.
    use_residual_covariance:
        ``False`` drops the :math:`B_d \\Sigma^d B_d^\\top` term (no covariance is requested
        from the model), e.g. for models without predictive covariance.
    linearization, use_cython, cache_dir, hooks:
        As for :class:`ResidualLearningMPC`; ``hooks`` run after the tightening.
    zoro_description:
        Overrides ``ocp.zoro_description``.

    Attributes: ``mpc`` (the inner :class:`ResidualLearningMPC`), ``tightening`` (the
    :class:`~l4acados.uncertainty.tightening.TighteningLayout`: fields, stages, indices),
    ``settings`` (the current ``K``, ``G Σ_w Gᵀ``, ``B_d``, ``P0``, ``γ`` and nominal
    bounds), and those of the inner controller (``solver, N, nx, nu, nz, ng, B, layout,
    last_evaluation``). Change the numbers with :meth:`set_initial_covariance`,
    :meth:`set_process_noise`, :meth:`set_feedback_gain`, :meth:`set_backoff_scaling` and
    nominal bounds with :meth:`constraints_set`; none of them recompiles.
    """

    def __init__(self, ocp, B: np.ndarray | None = None,
                 residual_model: ResidualModel | None = None, *,
                 probability: float | Mapping[str, float | Sequence[float]] | None = None,
                 backoff_scaling_gamma: float | None = None,
                 covariance_update: CovarianceUpdate = "zero-order",
                 backend: Backend = "c",
                 use_residual_covariance: bool = True,
                 linearization: Linearization = "embedded",
                 use_cython: bool = True,
                 cache_dir=None,
                 hooks: Sequence[PreparationHook] = (),
                 zoro_description: Any = None):
        at = acados_template()
        if not isinstance(ocp, at.AcadosOcp):
            raise TypeError(f"ocp: expected an acados_template.AcadosOcp, got "
                            f"{type(ocp).__name__}")
        if covariance_update not in ("zero-order", "fixed"):
            raise ValueError(f"covariance_update: expected 'zero-order' or 'fixed', got "
                             f"{covariance_update!r}")
        if backend not in ("c", "numpy"):
            raise ValueError(f"backend: expected 'c' or 'numpy', got {backend!r}")
        desc = zoro_description if zoro_description is not None else getattr(
            ocp, "zoro_description", None)
        if desc is None:
            raise ZoroDescriptionError("expected ocp.zoro_description (an acados "
                                       "ZoroDescription with W_mat, P0_mat and the indices of "
                                       "the tightened constraints), got none")
        if ocp.model.x is None or ocp.model.u is None:
            raise ZoroDescriptionError("ocp.model.x and ocp.model.u must be set")
        nx = int(ocp.model.x.shape[0])
        if residual_model is not None and not isinstance(residual_model, ResidualModel):
            raise TypeError(f"residual_model: expected a l4acados ResidualModel or None, got "
                            f"{type(residual_model).__name__}")
        Bd = None
        if residual_model is not None:
            Bd = np.eye(nx) if B is None else np.asarray(B, dtype=float)
            if Bd.ndim != 2 or Bd.shape[0] != nx or Bd.shape[1] < 1:
                raise ShapeError(f"B: expected shape ({nx}, nd) with nd >= 1, got {Bd.shape}")
        elif B is not None:
            raise ValueError("B given without a residual_model")
        use_cov = bool(use_residual_covariance) and residual_model is not None
        nd = Bd.shape[1] if use_cov else 0
        self.covariance_update: CovarianceUpdate = covariance_update
        self.backend: Backend = backend
        self.tightening: TighteningLayout = tightening_layout(ocp, desc, nd)
        self.settings: UncertaintySettings = uncertainty_settings(
            ocp, desc, self.tightening, Bd if use_cov else None, probability=probability,
            backoff_scaling_gamma=backoff_scaling_gamma)

        inner = without_zoro_description(ocp)
        inner.solver_options = copy.deepcopy(ocp.solver_options)
        so = inner.solver_options
        so.custom_update_filename = CUSTOM_UPDATE_FILENAME
        so.custom_update_header_filename = CUSTOM_UPDATE_HEADER_FILENAME
        so.custom_update_copy = False
        sources = render_custom_update(self.tightening)

        self._hook = _Hook(self)
        self._fresh = True
        self._dirty = True
        self._have_result = False
        self._n_updates = 0
        lay = self.tightening
        self._cfg = np.zeros(lay.configure_len)
        self._upd = np.zeros(lay.update_len)
        self._upd[0] = CMD_UPDATE
        self._upd_P0 = self._upd[lay.upd_P0:lay.upd_Sd].reshape(lay.nx, lay.nx)
        self._upd_Sd = self._upd[lay.upd_Sd:lay.upd_beta].reshape(lay.N, lay.nd, lay.nd)
        self._upd_P0[:] = self.settings.P0
        self._read = np.zeros(lay.read_len)
        self._Sigma: np.ndarray | None = None  # numpy backend's result
        self._last_backend: Backend | None = None
        self._Sd_zero = np.zeros((lay.N, lay.nd, lay.nd))
        self.mpc = ResidualLearningMPC(inner, Bd, residual_model, linearization=linearization,
                                       use_cython=use_cython, cache_dir=cache_dir,
                                       hooks=(self._hook, *hooks), extra_files=sources)
        if backend == "c":
            self._configure()

    # ------------------------------------------------------------ properties
    solver = property(lambda self: self.mpc.solver, doc="the acados solver")
    N = property(lambda self: self.mpc.N)
    nx = property(lambda self: self.mpc.nx)
    nu = property(lambda self: self.mpc.nu)
    nz = property(lambda self: self.mpc.nz)
    ng = property(lambda self: self.mpc.ng, doc="residual output dimension")
    B = property(lambda self: self.mpc.B, doc="(nx, ng) residual map B_d")
    layout = property(lambda self: self.mpc.layout, doc="the parameter layout")
    last_evaluation = property(lambda self: self.mpc.last_evaluation)
    build_info = property(lambda self: self.mpc.build_info)
    covariance_updates = property(lambda self: self._n_updates,
                                  doc="number of propagations run so far")

    def __getattr__(self, name: str):
        if name != "mpc" and "mpc" in self.__dict__:
            return getattr(self.__dict__["mpc"], name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # ------------------------------------------------------------ iteration
    def preparation(self) -> None:
        """Residual call, acados preparation, covariance propagation and tightening."""
        self._fresh = True
        self.mpc.preparation()

    def feedback(self, *, raise_on_failure: bool = True) -> int:
        """QP solve with the tightened bounds (``rti_phase 2``); returns the status."""
        return self.mpc.feedback(raise_on_failure=raise_on_failure)

    def solve(self, *, raise_on_failure: bool = True) -> int:
        """One SQP-RTI iteration, or SQP iterations to convergence (as the OCP says)."""
        self._fresh = True
        return self.mpc.solve(raise_on_failure=raise_on_failure)

    def solve_for_x0(self, x0: np.ndarray, *, raise_on_failure: bool = True) -> np.ndarray:
        """Fix the initial state to ``x0`` (nx,), solve, and return ``u0`` (nu,)."""
        self._fresh = True
        return self.mpc.solve_for_x0(x0, raise_on_failure=raise_on_failure)

    # ------------------------------------------------------------ pass-through
    def get(self, stage: int, field_: str) -> np.ndarray:
        """Like ``AcadosOcpSolver.get`` (see :meth:`ResidualLearningMPC.get`)."""
        return self.mpc.get(stage, field_)

    def set(self, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.set``; bounds of tightened fields become the new nominal
        bounds (tightened again at the next update)."""
        if field_ in _BOUND_FIELDS and self._record_nominal(stage, field_, value):
            return
        self.mpc.set(stage, field_, value)

    def get_solution(self) -> tuple[np.ndarray, np.ndarray]:
        """``(X (N+1, nx), U (N, nu))`` of the current iterate."""
        return self.mpc.get_solution()

    def cost_set(self, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.cost_set``."""
        self.mpc.cost_set(stage, field_, value)

    def constraints_set(self, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.constraints_set``; for tightened fields ``value`` is the
        *nominal* bound vector (tightened at the next update)."""
        if field_ in _BOUND_FIELDS and self._record_nominal(stage, field_, value):
            return
        self.mpc.constraints_set(stage, field_, value)

    def options_set(self, field_: str, value) -> None:
        """acados options, as :meth:`ResidualLearningMPC.options_set`."""
        self.mpc.options_set(field_, value)

    def get_stats(self) -> dict[str, Any]:
        """As :meth:`ResidualLearningMPC.get_stats`; ``time_hooks`` holds the time of the
        propagation and tightening."""
        return self.mpc.get_stats()

    def get_residuals(self) -> np.ndarray:
        """KKT residuals ``(stat, eq, ineq, comp)`` at the current iterate."""
        return self.mpc.get_residuals()

    # ------------------------------------------------------------ uncertainty settings
    def set_initial_covariance(self, P0: np.ndarray) -> None:
        """:math:`\\Sigma_0` ``(nx, nx)`` for the next updates (e.g. from an estimator)."""
        self.settings.P0 = check_matrix(P0, (self.nx, self.nx), "P0", psd=True)
        self._upd_P0[:] = self.settings.P0

    def set_feedback_gain(self, K: np.ndarray | None) -> None:
        """Ancillary feedback ``K`` ``(nu, nx)`` (``u = û + K (x − x̂)``); ``None``: zero."""
        K = np.zeros((self.nu, self.nx)) if K is None else check_matrix(
            K, (self.nu, self.nx), "K")
        self.settings.K = K
        self._dirty = True

    def set_process_noise(self, W: np.ndarray, G: np.ndarray | None = None) -> None:
        """Process-noise covariance :math:`\\Sigma_w` ``(nw, nw)`` and its map ``G``
        ``(nx, nw)`` (``None``: identity)."""
        self.settings.W = noise_matrix(W, G, self.nx)
        self._dirty = True

    def set_backoff_scaling(self, gamma: float | None = None, *, probability=None) -> None:
        """New :math:`\\gamma_j`: a common ``gamma`` for all fields and/or ``probability``
        (as in the constructor); fields named in neither keep their current values."""
        if gamma is not None and probability is not None and not isinstance(probability,
                                                                             Mapping):
            raise ZoroDescriptionError("give either gamma or a single probability, not both")
        new = gammas(self.tightening, 1.0 if gamma is None else float(gamma), probability)
        if gamma is None and isinstance(probability, Mapping):
            new = {k: (new[k] if k in probability else v) for k, v in self.settings.gamma.items()}
        elif gamma is None and probability is None:
            return
        self.settings.gamma = new
        self._dirty = True

    # ------------------------------------------------------------ results
    def _require_result(self) -> None:
        if not self._have_result:
            raise PropagationError("no covariance propagation has run yet: call solve() or "
                                   "preparation() first")

    def get_covariances(self) -> np.ndarray:
        """Predicted state covariances :math:`\\Sigma_0..\\Sigma_N` ``(N+1, nx, nx)`` of the
        last update (with the C backend as written back by the C code)."""
        self._require_result()
        lay = self.tightening
        if self._last_backend == "numpy":
            return self._Sigma.copy()
        d = self._read
        d[0], d[1] = CMD_READ, 1.0
        self.mpc.solver.custom_update(d)
        self._check_status(d, "read")
        return d[2:].reshape(lay.N + 1, lay.nx, lay.nx).copy()

    def get_backoffs(self) -> dict[str, np.ndarray]:
        """Back-offs :math:`\\beta_j` of the last update per tightened field.

        Path fields (``"lbx"``, ``"ubu"``, ``"lh"``, ...): ``(N+1, n)`` indexed by stage, NaN
        where the field is not tightened (stage 0 for states and constraints, stage N);
        terminal fields (``"lbx_e"``, ...): ``(n,)``. Columns follow ``idx_<field>_t``.
        """
        self._require_result()
        lay = self.tightening
        out: dict[str, np.ndarray] = {}
        for f in lay.fields:
            o = lay.upd_beta + f.beta_offset
            vals = self._upd[o:o + len(f.stages) * f.n].reshape(len(f.stages), f.n)
            if f.stages == (lay.N,) and f.key.endswith("_e"):
                out[f.key] = vals[0].copy()
            else:
                full = np.full((lay.N + 1, f.n), np.nan)
                full[list(f.stages)] = vals
                out[f.key] = full
        return out

    def get_tightened_bounds(self) -> dict[str, np.ndarray]:
        """The bound vectors set by the last update: like :meth:`get_backoffs` but the full
        vectors ``(N+1, size)`` (terminal: ``(size,)``), nominal where not tightened."""
        beta = self.get_backoffs()
        out: dict[str, np.ndarray] = {}
        for f in self.tightening.fields:
            nom = self.settings.nominal[f.key]
            sign = 1.0 if f.lower else -1.0
            if f.key.endswith("_e"):
                v = nom[0].copy()
                v[list(f.idx)] += sign * beta[f.key]
            else:
                v = np.full((self.N + 1, f.size), np.nan)
                v[list(f.stages)] = nom
                for j, i in enumerate(f.idx):
                    v[list(f.stages), i] += sign * beta[f.key][list(f.stages), j]
            out[f.key] = v
        return out

    # ------------------------------------------------------------ internals
    def _record_nominal(self, stage: int, field_: str, value) -> bool:
        key = self.tightening.key_at(stage, field_)
        if key is None:
            return False
        f = self.tightening.field(key)
        v = np.asarray(value, dtype=float).ravel()
        if v.shape != (f.size,):
            raise ShapeError(f"{field_} at stage {stage}: expected shape ({f.size},), got "
                             f"{v.shape}")
        self.settings.nominal[key][stage - f.stages[0]] = v
        self._dirty = True
        self.mpc.constraints_set(stage, field_, v)
        return True

    def _wants_update(self) -> bool:
        return self.covariance_update == "zero-order" or self._fresh

    def _wants_covariance(self) -> bool:
        return self.tightening.nd > 0 and self._wants_update()

    def _configure(self) -> None:
        self.settings.pack_configure(self.tightening, out=self._cfg)
        self.mpc.solver.custom_update(self._cfg)
        self._check_status(self._cfg, "configure")
        self._dirty = False

    @staticmethod
    def _check_status(data: np.ndarray, what: str) -> None:
        status = int(data[1])
        if status != 0:
            raise PropagationError(f"custom update ({what}) failed with status {status} "
                                   f"({_STATUS.get(status, 'unknown')}); expected 0")

    def _after_preparation(self, ev: ResidualEvaluation | None) -> None:
        if not self._wants_update():
            return
        self._fresh = False
        lay = self.tightening
        Sd = self._Sd_zero
        if lay.nd > 0:
            if ev is None or ev.covariance is None:
                raise PropagationError("the residual model returned no covariance: expected "
                                       f"({lay.N}, {lay.nd}, {lay.nd}) (or construct with "
                                       "use_residual_covariance=False)")
            Sd = ev.covariance
        if self.backend == "c":
            self._update_c(Sd)
        else:
            self._update_numpy(Sd)
        self._last_backend = self.backend
        self._n_updates += 1
        self._have_result = True

    def _update_c(self, Sd: np.ndarray) -> None:
        if self._dirty:
            self._configure()
        d = self._upd
        d[1] = 1.0
        self._upd_Sd[:] = Sd
        self.mpc.solver.custom_update(d)
        if d[1] != 0.0:
            self._check_status(d, "update")

    def _qp_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        N, nx, nu = self.N, self.nx, self.nu
        get = self.mpc.solver.get_from_qp_in
        A = np.empty((N, nx, nx))
        B = np.empty((N, nx, nu))
        for k in range(N):
            A[k] = get(k, "A")
            B[k] = get(k, "B")
        return A, B

    def _update_numpy(self, Sd: np.ndarray) -> None:
        lay, st, solver = self.tightening, self.settings, self.mpc.solver
        A, Bm = self._qp_matrices()
        Sigma = propagate_covariances(A, Bm, st.K, Sd if lay.nd else None,
                                      st.B_d if lay.nd else None, st.W, None, st.P0)
        d = self._upd
        self._upd_Sd[:] = Sd
        self._Sigma = Sigma
        CD: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}
        KSK = None
        for f in lay.fields:
            stages = np.array(f.stages, dtype=int)
            if stages.size == 0:
                continue
            rows = np.array(f.rows, dtype=int)
            S = Sigma[stages]
            if f.kind == "x":
                var = S[:, rows, rows]
                beta = st.gamma[f.key] * np.sqrt(np.maximum(var, 0.0))
            elif f.kind == "u":
                if KSK is None:
                    KSK = st.K[None] @ Sigma[: self.N] @ st.K.T[None]
                var = KSK[stages][:, rows, rows]
                beta = st.gamma[f.key] * np.sqrt(np.maximum(var, 0.0))
            else:
                C = np.empty((stages.size, rows.size, self.nx))
                D = np.zeros((stages.size, rows.size, self.nu))
                for s, k in enumerate(f.stages):
                    if k not in CD:
                        Ck = solver.get_from_qp_in(k, "C")
                        Dk = solver.get_from_qp_in(k, "D") if k < self.N else None
                        CD[k] = (Ck, Dk)
                    Ck, Dk = CD[k]
                    C[s] = Ck[rows]
                    if Dk is not None:
                        D[s] = Dk[rows]
                beta = constraint_backoffs(S, C, D, st.K, st.gamma[f.key])
            o = lay.upd_beta + f.beta_offset
            d[o:o + beta.size] = beta.ravel()
            sign = 1.0 if f.lower else -1.0
            idx = list(f.idx)
            for s, k in enumerate(f.stages):
                vec = st.nominal[f.key][s].copy()
                vec[idx] += sign * beta[s]
                solver.constraints_set(int(k), f.field, vec)
        d[1] = 0.0
