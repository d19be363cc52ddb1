r"""Which constraints are tightened, where, and how the numbers travel to the C side.

A :class:`TighteningLayout` is the *structure* of the tightening, read from the nominal
``AcadosOcp`` and its ``ZoroDescription`` (index lists ``idx_lbx_t, idx_ubx_t, idx_lbu_t,
idx_ubu_t, idx_lg_t, idx_ug_t, idx_lh_t, idx_uh_t`` and the terminal ``*_e_t`` ones): it
fixes the compiled custom update. :class:`UncertaintySettings` holds the *numbers*
(``K``, :math:`G\Sigma_w G^\top`, :math:`B_d`, :math:`P_0`, :math:`\gamma_j`, nominal bounds)
that can change at run time without recompiling.

Stages at which each kind of constraint is tightened (acados' stage-0 state bounds hold
the fixed initial state :math:`\bar x_0` and are never tightened; as in acados' zoRO, the
stage-0 linear and nonlinear constraints are not tightened either):

========================  =============  =============================================
field                     stages         row :math:`C_j + D_j K`
========================  =============  =============================================
``lbu, ubu``              0 .. N-1       :math:`K_{i}`, ``i = idxbu[j]``
``lbx, ubx``              1 .. N-1       :math:`e_i^\top`, ``i = idxbx[j]``
``lg, ug``                1 .. N-1       :math:`C_j + D_j K` (linear constraint ``j``)
``lh, uh``                1 .. N-1       :math:`h_{x,j} + h_{u,j} K` (Jacobian rows of h)
``lbx_e, ubx_e``          N              :math:`e_i^\top`, ``i = idxbx_e[j]``
``lg_e, ug_e``            N              :math:`C^e_j`
``lh_e, uh_e``            N              :math:`h^e_{x,j}`
========================  =============  =============================================

Lower bounds are raised by :math:`\beta_j`, upper bounds lowered by it.

**Learned constraint rows with variance** (:class:`~l4acados.learned.LearnedConstraint`
with ``tighten=``): a row :math:`j` of ``h`` (``h_e``) that is the mean of a learned model
:math:`\ell` with predictive variance :math:`\sigma^2_{\ell,j}(\hat z_k)` is tightened by

.. math:: \beta_j = \gamma_j \sqrt{(C_j + D_j K)\,\Sigma_k\,(C_j + D_j K)^\top
          + \sigma^2_{\ell,j}(\hat z_k)},

:math:`C_j, D_j` the QP's Jacobian rows (they include the learned :math:`\hat L`). Such
rows join the ``lh``/``uh`` (``lh_e``/``uh_e``) fields on every side whose bound in the
OCP is finite (:math:`|b| < 10^{10}`), after the description's own ``idx_lh_t`` entries
(a row listed there too keeps its place and gains the variance); a :class:`LearnedRows`
says which rows and which model output. Their variances travel in the update array.

Data exchanged with the compiled update (one ``float64`` array, see
:mod:`l4acados.uncertainty.custom_update`):

- configure: ``[1, status, K (nu·nx), GΣ_wGᵀ (nx·nx), B_d (nx·nd), γ (all tightened rows),
  nominal bounds (per field: stages × full bound vector)]``
- update: ``[2, status, P0 (nx·nx), Σ^d (N·nd·nd), σ²_ℓ (per field with learned rows:
  stages × tightened rows, zero where not learned), out β (per field: stages × tightened
  rows)]``
- read: ``[3, status, out Σ_0..Σ_N ((N+1)·nx·nx)]`` (the covariances of the last update,
  kept in the C memory; copied out only on request)

all matrices row-major; ``nd`` is the residual model's output dimension.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from l4acados._compat import horizon
from l4acados.errors import ShapeError, ZoroDescriptionError
from l4acados.uncertainty.propagate import gamma_from_probability, process_noise_covariance

__all__ = ["CMD_CONFIGURE", "CMD_READ", "CMD_UPDATE", "FIELD_KEYS", "LearnedRows",
           "TightenedField",
           "TighteningLayout", "UncertaintySettings", "ZoroDescriptionError",
           "tightening_layout", "uncertainty_settings", "updated_gammas",
           "zoro_description_of", "zoro_tightening"]

#: bounds at least this large are infinite (acados' ACADOS_INFTY): not tightened
_INFINITY = 1e10

CMD_CONFIGURE = 1
CMD_UPDATE = 2
CMD_READ = 3

Kind = Literal["x", "u", "g", "h"]

#: key -> (kind, lower?, terminal?, acados bound array, acados index array or None)
_FIELDS: dict[str, tuple[Kind, bool, bool, str, str | None]] = {
    "lbu": ("u", True, False, "lbu", "idxbu"),
    "ubu": ("u", False, False, "ubu", "idxbu"),
    "lbx": ("x", True, False, "lbx", "idxbx"),
    "ubx": ("x", False, False, "ubx", "idxbx"),
    "lg": ("g", True, False, "lg", None),
    "ug": ("g", False, False, "ug", None),
    "lh": ("h", True, False, "lh", None),
    "uh": ("h", False, False, "uh", None),
    "lbx_e": ("x", True, True, "lbx_e", "idxbx_e"),
    "ubx_e": ("x", False, True, "ubx_e", "idxbx_e"),
    "lg_e": ("g", True, True, "lg_e", None),
    "ug_e": ("g", False, True, "ug_e", None),
    "lh_e": ("h", True, True, "lh_e", None),
    "uh_e": ("h", False, True, "uh_e", None),
}
#: the tightenable fields, in the order used everywhere (data layout, C code)
FIELD_KEYS: tuple[str, ...] = tuple(_FIELDS)


@dataclass(frozen=True)
class TightenedField:
    """One tightened bound field (e.g. ``"ubx"``) and where its numbers live."""

    key: str  #: ZoroDescription name without ``idx_``/``_t``: ``"ubx"``, ``"lh_e"``, ...
    field: str  #: acados constraints field at its stages: ``"ubx"``, ``"lh"``, ...
    kind: Kind
    lower: bool  #: lower bound (raised by β) or upper bound (lowered by β)
    stages: tuple[int, ...]
    size: int  #: length of the full bound vector at these stages
    idx: tuple[int, ...]  #: tightened entries of the bound vector
    rows: tuple[int, ...]  #: state / input index (x, u) or row of the QP's C, D (g, h)
    gamma_offset: int
    nominal_offset: int
    beta_offset: int
    #: per entry ``(source, output)``: the learned model whose variance ``σ²`` enters the
    #: back-off (index into the ``learned`` rows of :func:`tightening_layout`, its model
    #: output), ``(-1, -1)`` for none
    var_src: tuple[tuple[int, int], ...] = ()
    var_offset: int = -1  #: offset of the field's σ² block in the update (-1: none)

    @property
    def n(self) -> int:
        return len(self.idx)

    @property
    def learned(self) -> bool:
        """Whether any entry adds a learned model's variance."""
        return self.var_offset >= 0


@dataclass(frozen=True)
class LearnedRows:
    """Rows of ``con_h_expr`` (``terminal``: ``con_h_expr_e``) tightened with the
    predictive variance of a learned constraint's model: row ``rows[i]`` is model output
    ``outputs[i]``; the model is evaluated on the term's ``stages`` (``m`` outputs)."""

    terminal: bool
    rows: tuple[int, ...]
    outputs: tuple[int, ...]
    stages: tuple[int, ...]
    m: int


@dataclass(frozen=True)
class TighteningLayout:
    """Structure of the tightening for one OCP (what the compiled update depends on)."""

    N: int
    nx: int
    nu: int
    nd: int  #: residual output dimension (0: no GP term)
    ng: int  #: linear constraints per stage 0..N-1
    nh: int  #: nonlinear constraints per stage 0..N-1
    ng_e: int
    nh_e: int
    fields: tuple[TightenedField, ...]
    n_gamma: int
    n_nominal: int
    n_beta: int
    n_var: int = 0  #: σ² entries of learned rows in the update array
    learned: tuple[LearnedRows, ...] = ()

    # ----- data layout
    @property
    def configure_len(self) -> int:
        return self.cfg_nominal + self.n_nominal

    @property
    def cfg_K(self) -> int:
        return 2

    @property
    def cfg_W(self) -> int:
        return self.cfg_K + self.nu * self.nx

    @property
    def cfg_Bd(self) -> int:
        return self.cfg_W + self.nx * self.nx

    @property
    def cfg_gamma(self) -> int:
        return self.cfg_Bd + self.nx * self.nd

    @property
    def cfg_nominal(self) -> int:
        return self.cfg_gamma + self.n_gamma

    @property
    def upd_P0(self) -> int:
        return 2

    @property
    def upd_Sd(self) -> int:
        return self.upd_P0 + self.nx * self.nx

    @property
    def upd_var(self) -> int:
        return self.upd_Sd + self.N * self.nd * self.nd

    @property
    def upd_beta(self) -> int:
        return self.upd_var + self.n_var

    @property
    def update_len(self) -> int:
        return self.upd_beta + self.n_beta

    @property
    def read_len(self) -> int:
        return 2 + (self.N + 1) * self.nx * self.nx

    def field(self, key: str) -> TightenedField | None:
        for f in self.fields:
            if f.key == key:
                return f
        return None

    def key_at(self, stage: int, acados_field: str) -> str | None:
        """The tightened field that ``constraints_set(stage, acados_field)`` writes, if any."""
        for f in self.fields:
            if f.field == acados_field and stage in f.stages:
                return f.key
        return None

    def beta(self, data: np.ndarray, f: TightenedField) -> np.ndarray:
        """The back-offs of field ``f`` in an update array ``data``: a view
        ``(len(f.stages), f.n)``."""
        o = self.upd_beta + f.beta_offset
        return data[o:o + len(f.stages) * f.n].reshape(len(f.stages), f.n)

    def by_stage(self, f: TightenedField, V: np.ndarray) -> np.ndarray:
        """Rows ``V (len(f.stages), w)`` of field ``f`` as the results give them: a terminal
        field's ``(w,)``, a path field's ``(N+1, w)`` with NaN at the stages not tightened."""
        if f.key.endswith("_e"):
            return V[0].copy()
        out = np.full((self.N + 1, V.shape[1]), np.nan)
        out[list(f.stages)] = V
        return out

    def variance_maps(self) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """Per learned row set ``s``: ``(dst, src)`` index arrays, ``dst`` into the σ² block
        of the update array, ``src`` into the term's per-instance variances ``(S·m,)``
        (stage position in the term's stages times ``m`` plus the model output)."""
        dst: list[list[int]] = [[] for _ in self.learned]
        src: list[list[int]] = [[] for _ in self.learned]
        for f in self.fields:
            if not f.learned:
                continue
            for s, k in enumerate(f.stages):
                for j, (s_, out) in enumerate(f.var_src):
                    if s_ < 0:
                        continue
                    lr = self.learned[s_]
                    dst[s_].append(f.var_offset + s * f.n + j)
                    src[s_].append(lr.stages.index(k) * lr.m + out)
        return tuple((np.asarray(a, dtype=int), np.asarray(b, dtype=int))
                     for a, b in zip(dst, src, strict=True))

    def tag(self) -> str:
        """Short hash of the structure (symbol suffix of the compiled update)."""
        desc = {k: v for k, v in self.__dict__.items() if k not in ("fields", "learned")}
        desc["fields"] = [f.__dict__ for f in self.fields]
        if self.learned:
            desc["learned"] = [r.__dict__ for r in self.learned]
        return hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()[:12]


@dataclass
class UncertaintySettings:
    """The run-time numbers of the tightening (changeable without recompiling)."""

    K: np.ndarray  #: (nu, nx) ancillary feedback, u = û + K (x − x̂)
    W: np.ndarray  #: (nx, nx) G Σ_w Gᵀ
    B_d: np.ndarray  #: (nx, nd)
    P0: np.ndarray  #: (nx, nx)
    gamma: dict[str, np.ndarray] = field(default_factory=dict)  #: key -> (n,)
    nominal: dict[str, np.ndarray] = field(default_factory=dict)  #: key -> (stages, size)

    def pack_configure(self, layout: TighteningLayout, out: np.ndarray | None = None
                       ) -> np.ndarray:
        data = np.zeros(layout.configure_len) if out is None else out
        data[0], data[1] = CMD_CONFIGURE, 0.0
        data[layout.cfg_K:layout.cfg_W] = self.K.ravel()
        data[layout.cfg_W:layout.cfg_Bd] = self.W.ravel()
        data[layout.cfg_Bd:layout.cfg_gamma] = self.B_d.ravel()
        for f in layout.fields:
            g0 = layout.cfg_gamma + f.gamma_offset
            data[g0:g0 + f.n] = self.gamma[f.key]
            n0 = layout.cfg_nominal + f.nominal_offset
            data[n0:n0 + len(f.stages) * f.size] = self.nominal[f.key].ravel()
        return data

    def set_nominal(self, layout: TighteningLayout, stage: int, acados_field: str, value,
                    who: str = "") -> np.ndarray | None:
        """For a tightened field at ``stage``: record ``value`` as its nominal bound vector
        (checked; ``who`` names the instance in the error) and return it; else ``None``."""
        key = layout.key_at(stage, acados_field)
        if key is None:
            return None
        f = layout.field(key)
        v = np.asarray(value, dtype=float).ravel()
        if v.shape != (f.size,):
            raise ShapeError(f"{acados_field}{who} at stage {stage}: expected shape "
                             f"({f.size},), got {v.shape}")
        self.nominal[key][stage - f.stages[0]] = v
        return v

    def moved(self, layout: TighteningLayout, data: np.ndarray, f: TightenedField
              ) -> np.ndarray:
        """The nominal bounds of field ``f`` moved in by the back-offs in the update array
        ``data``, ``(len(f.stages), f.size)``."""
        V = self.nominal[f.key].copy()
        V[:, list(f.idx)] += (1.0 if f.lower else -1.0) * layout.beta(data, f)
        return V


# --------------------------------------------------------------------------- reading
def _get(desc: Any, name: str, default=None):
    if isinstance(desc, Mapping):
        return desc.get(name, default)
    return getattr(desc, name, default)


def zoro_description_of(ocp, override: Any = None) -> Any:
    """``override``, else ``ocp.zoro_description`` (an acados ``ZoroDescription`` or the dict
    ``process_zoro_description`` returns); ``ZoroDescriptionError`` when neither is given."""
    desc = override if override is not None else getattr(ocp, "zoro_description", None)
    if desc is None:
        raise ZoroDescriptionError("expected ocp.zoro_description (an acados "
                                   "ZoroDescription with W_mat, P0_mat and the indices of "
                                   "the tightened constraints), got none")
    return desc


def _arr(obj, name: str) -> np.ndarray:
    return np.atleast_1d(np.asarray(getattr(obj, name), dtype=float)).ravel()


def _idx_list(desc, key: str, size: int) -> tuple[int, ...]:
    raw = _get(desc, f"idx_{key}_t", None)
    if raw is None:
        return ()
    arr = np.atleast_1d(np.asarray(raw))
    if arr.size == 0:
        return ()
    integral = arr.dtype.kind in "iu" or (arr.dtype.kind == "f" and np.all(np.mod(arr, 1) == 0))
    if arr.ndim != 1 or not integral:
        raise ZoroDescriptionError(f"idx_{key}_t: expected a list of integers, got {raw!r}")
    arr = arr.astype(int)
    if size == 0:
        raise ZoroDescriptionError(f"idx_{key}_t = {arr.tolist()}: expected no entries, as the "
                                   f"OCP has no {key} constraints")
    if np.any(arr < 0) or np.any(arr >= size):
        raise ZoroDescriptionError(f"idx_{key}_t: expected indices in [0, {size}) into the "
                                   f"{key} vector, got {arr.tolist()}")
    if len(set(arr.tolist())) != arr.size:
        raise ZoroDescriptionError(f"idx_{key}_t: expected unique indices, got {arr.tolist()}")
    return tuple(int(i) for i in arr)


def _bound_sizes(ocp) -> dict[str, int]:
    c = ocp.constraints

    def n(name):
        return int(np.size(getattr(c, name)))

    return {"lbu": n("idxbu"), "ubu": n("idxbu"), "lbx": n("idxbx"), "ubx": n("idxbx"),
            "lg": n("lg"), "ug": n("ug"), "lh": n("lh"), "uh": n("uh"),
            "lbx_e": n("idxbx_e"), "ubx_e": n("idxbx_e"), "lg_e": n("lg_e"), "ug_e": n("ug_e"),
            "lh_e": n("lh_e"), "uh_e": n("uh_e")}


def tightening_layout(ocp, description: Any, nd: int,
                      learned: Sequence[LearnedRows] = ()) -> TighteningLayout:
    """Validate the index lists of ``description`` against ``ocp`` and lay out the data.

    ``learned``: rows of ``h`` / ``h_e`` whose back-off adds a learned model's variance
    (module docstring); they join the ``lh``/``uh`` (``lh_e``/``uh_e``) fields on the sides
    with a finite bound in ``ocp``.
    """
    N = horizon(ocp)
    nx, nu = int(ocp.model.x.shape[0]), int(ocp.model.u.shape[0])
    if ocp.constraints.constr_type != "BGH" or getattr(ocp.constraints, "constr_type_e",
                                                       "BGH") != "BGH":
        raise ZoroDescriptionError(f"constraint tightening needs constr_type 'BGH', got "
                                   f"{ocp.constraints.constr_type!r}")
    sizes = _bound_sizes(ocp)
    ng, nh = sizes["lg"], sizes["lh"]
    ng_e, nh_e = sizes["lg_e"], sizes["lh_e"]
    c = ocp.constraints
    learned = tuple(learned)
    fields: list[TightenedField] = []
    og = on = ob = ov = 0
    for key, (kind, lower, terminal, bounds, idx_name) in _FIELDS.items():
        idx = _idx_list(description, key, sizes[key])
        src: dict[int, tuple[int, int]] = {}
        if kind == "h":
            vec = _arr(c, bounds) if sizes[key] else np.zeros(0)
            for s_, lr in enumerate(learned):
                if lr.terminal != terminal:
                    continue
                for r, o in zip(lr.rows, lr.outputs, strict=True):
                    if not 0 <= r < sizes[key]:
                        raise ZoroDescriptionError(f"learned row {r} of {key}: expected an "
                                                   f"index in [0, {sizes[key]})")
                    if abs(vec[r]) < _INFINITY or r in idx:  # infinite sides stay
                        src[r] = (s_, o)
            idx = idx + tuple(r for r in src if r not in idx)
        if not idx:
            continue
        if terminal:
            stages: tuple[int, ...] = (N,)
        elif kind == "u":
            stages = tuple(range(N))
        else:
            stages = tuple(range(1, N))
        if kind in ("x", "u"):
            index = np.atleast_1d(np.asarray(getattr(c, idx_name), dtype=int))
            rows = tuple(int(index[i]) for i in idx)
        elif kind == "g":
            rows = idx
        else:
            rows = tuple((ng_e if terminal else ng) + i for i in idx)
        acados_field = key[:-2] if terminal else key
        var_src = tuple(src.get(i, (-1, -1)) for i in idx) if src else ()
        f = TightenedField(key=key, field=acados_field, kind=kind, lower=lower, stages=stages,
                           size=sizes[key], idx=idx, rows=rows, gamma_offset=og,
                           nominal_offset=on, beta_offset=ob, var_src=var_src,
                           var_offset=ov if src else -1)
        fields.append(f)
        og += f.n
        on += len(stages) * f.size
        ob += len(stages) * f.n
        if src:
            ov += len(stages) * f.n
    return TighteningLayout(N=N, nx=nx, nu=nu, nd=int(nd), ng=ng, nh=nh, ng_e=ng_e, nh_e=nh_e,
                            fields=tuple(fields), n_gamma=og, n_nominal=on, n_beta=ob,
                            n_var=ov, learned=learned)


def _psd(M: np.ndarray, name: str) -> np.ndarray:
    if not np.all(np.isfinite(M)):
        raise ZoroDescriptionError(f"{name}: expected finite entries")
    scale = max(1.0, float(np.max(np.abs(M))) if M.size else 1.0)
    if not np.allclose(M, M.T, rtol=0, atol=1e-12 * scale):
        raise ZoroDescriptionError(f"{name}: expected a symmetric matrix, got asymmetry "
                                   f"{float(np.max(np.abs(M - M.T))):.3g}")
    if M.size and float(np.min(np.linalg.eigvalsh(0.5 * (M + M.T)))) < -1e-10 * scale:
        raise ZoroDescriptionError(f"{name}: expected a positive semi-definite matrix, got "
                                   f"smallest eigenvalue "
                                   f"{float(np.min(np.linalg.eigvalsh(M))):.3g}")
    return 0.5 * (M + M.T)


def check_matrix(value, shape: tuple[int, int], name: str, *, psd: bool = False) -> np.ndarray:
    """Float ``shape`` matrix (``ShapeError`` otherwise), optionally symmetric PSD."""
    M = np.asarray(value, dtype=float)
    if M.ndim == 1 and shape[0] == 1:
        M = M.reshape(shape) if M.size == shape[0] * shape[1] else M
    if M.shape != shape:
        raise ShapeError(f"{name}: expected shape {shape}, got {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ZoroDescriptionError(f"{name}: expected finite entries")
    return _psd(M, name) if psd else M.copy()


def noise_matrix(W, G, nx: int) -> np.ndarray:
    """Validated :math:`G \\Sigma_w G^\\top` ``(nx, nx)``; ``G=None``: identity."""
    if W is None:
        raise ZoroDescriptionError("W_mat: expected the (nw, nw) process-noise covariance, "
                                   "got None")
    W = np.asarray(W, dtype=float)
    if W.ndim != 2 or W.shape[0] != W.shape[1]:
        raise ShapeError(f"W_mat: expected a square (nw, nw) matrix, got shape {W.shape}")
    W = _psd(W, "W_mat")
    nw = W.shape[0]
    if G is None:
        if nw != nx:
            raise ShapeError(f"W_mat: without unc_jac_G_mat expected shape ({nx}, {nx}), got "
                             f"{W.shape}")
    else:
        G = check_matrix(G, (nx, nw), "unc_jac_G_mat")
    return process_noise_covariance(W, G)


def gammas(layout: TighteningLayout, common: float,
           probability: float | Mapping[str, float | Sequence[float]] | None
           ) -> dict[str, np.ndarray]:
    r"""Per-field :math:`\gamma_j`: from ``probability`` (:math:`\Phi^{-1}(p_j)`) where given,
    ``common`` elsewhere."""
    if isinstance(common, (bool, np.bool_)) or not isinstance(
            common, (int, float, np.integer, np.floating)) or not np.isfinite(common):
        raise ZoroDescriptionError(f"backoff_scaling_gamma: expected a finite number, got "
                                   f"{common!r}")
    out = {f.key: np.full(f.n, float(common)) for f in layout.fields}
    if probability is None:
        return out
    if not isinstance(probability, Mapping):
        g = gamma_from_probability(probability)
        if np.ndim(g) != 0:
            raise ZoroDescriptionError(f"probability: expected a number in (0, 1) or a mapping "
                                       f"field -> probabilities, got {probability!r}")
        return {k: np.full_like(v, g) for k, v in out.items()}
    for key, p in probability.items():
        if key not in _FIELDS:
            raise ZoroDescriptionError(f"probability: expected keys among {list(FIELD_KEYS)}, "
                                       f"got {key!r}")
        f = layout.field(key)
        if f is None:
            raise ZoroDescriptionError(f"probability[{key!r}] given, but idx_{key}_t of the "
                                       f"ZoroDescription is empty: expected a tightened field")
        g = np.atleast_1d(gamma_from_probability(p))
        if g.shape not in ((1,), (f.n,)):
            raise ShapeError(f"probability[{key!r}]: expected a number or {f.n} values (one per "
                             f"entry of idx_{key}_t), got {np.size(p)}")
        out[key] = np.broadcast_to(g, (f.n,)).astype(float)
    return out


def updated_gammas(layout: TighteningLayout, old: dict[str, np.ndarray],
                   gamma: float | None = None, probability=None) -> dict[str, np.ndarray] | None:
    r"""New :math:`\gamma_j`: a common ``gamma`` for all fields and/or ``probability`` (as
    :func:`gammas`); with a mapping alone the fields it does not name keep ``old``. ``None``
    when neither is given."""
    single = probability is not None and not isinstance(probability, Mapping)
    if gamma is not None and single:
        raise ZoroDescriptionError("give either gamma or a single probability, not both")
    if gamma is None and probability is None:
        return None
    new = gammas(layout, 1.0 if gamma is None else gamma, probability)
    if gamma is None and not single:
        return {k: (new[k] if k in probability else v) for k, v in old.items()}
    return new


def nominal_bounds(ocp, layout: TighteningLayout) -> dict[str, np.ndarray]:
    """Nominal bound vectors of every tightened field at its stages, ``(stages, size)``."""
    c = ocp.constraints
    out = {}
    for f in layout.fields:
        vec = _arr(c, _FIELDS[f.key][3])
        out[f.key] = np.tile(vec, (len(f.stages), 1))
    return out


def uncertainty_settings(ocp, description: Any, layout: TighteningLayout,
                         B_d: np.ndarray | None, *,
                         probability=None, backoff_scaling_gamma: float | None = None
                         ) -> UncertaintySettings:
    """Validate the numbers of ``description`` and collect them."""
    nx, nu, nd = layout.nx, layout.nu, layout.nd
    W = noise_matrix(_get(description, "W_mat"), _get(description, "unc_jac_G_mat"), nx)
    P0 = _get(description, "P0_mat")
    P0 = np.zeros((nx, nx)) if P0 is None else check_matrix(P0, (nx, nx), "P0_mat", psd=True)
    K = _get(description, "fdbk_K_mat")
    K = np.zeros((nu, nx)) if K is None else check_matrix(K, (nu, nx), "fdbk_K_mat")
    Bd = np.zeros((nx, nd)) if B_d is None else np.asarray(B_d, dtype=float).reshape(nx, nd)
    common = backoff_scaling_gamma
    if common is None:
        common = _get(description, "backoff_scaling_gamma", 1.0)
        common = 1.0 if common is None else common
        if probability is not None and not isinstance(probability, Mapping):
            common = 1.0  # replaced by the scalar probability below
    elif probability is not None and not isinstance(probability, Mapping):
        raise ZoroDescriptionError("give either backoff_scaling_gamma or a single probability, "
                                   "not both (a mapping of probabilities per field may be "
                                   "combined with backoff_scaling_gamma for the other fields)")
    try:
        if isinstance(common, (bool, np.bool_)):
            raise TypeError("a bool")
        common = float(common)
    except (TypeError, ValueError) as exc:
        raise ZoroDescriptionError(f"backoff_scaling_gamma: expected a number, got "
                                   f"{common!r}") from exc
    g = gammas(layout, common, probability)
    return UncertaintySettings(K=K, W=W, B_d=Bd, P0=P0, gamma=g,
                               nominal=nominal_bounds(ocp, layout))


def zoro_tightening(ocp, description: Any, B_d: np.ndarray | None,
                    learned: Sequence[LearnedRows] = (), *, probability=None,
                    backoff_scaling_gamma: float | None = None
                    ) -> tuple[TighteningLayout, UncertaintySettings]:
    """The layout (:func:`tightening_layout`) and the settings (:func:`uncertainty_settings`)
    of ``ocp`` and ``description``; ``B_d (nx, nd)``, ``None``: no residual covariance."""
    layout = tightening_layout(ocp, description, 0 if B_d is None else B_d.shape[1], learned)
    return layout, uncertainty_settings(ocp, description, layout, B_d, probability=probability,
                                        backoff_scaling_gamma=backoff_scaling_gamma)
