r"""Learned cost and constraint terms (the paper's Sec. III-A: external sensitivities "into
the cost and constraints of the OCP").

A learned term is a :class:`~l4acados.models.base.ResidualModel` :math:`\ell` of the stage
input :math:`z = [x; u]` (of :math:`x` on the terminal stage) that is added to rows of an
expression of the OCP. acados never sees :math:`\ell`: at every SQP iteration the engine
evaluates it once on all stages (and instances) the term covers and the term writes its
linearization at the iterate :math:`\hat z`

.. math:: \ell(z) \approx \hat\ell + \hat L\,(z - \hat z)

as stage parameters ``[ℓ̂ (m), vec(L̂) (m·d, row-major), ẑ (d)]``. With the scatter matrix
:math:`S \in \{0,1\}^{n \times m}` of the ``rows``:

- ``LearnedCost`` on ``NONLINEAR_LS`` (and ``LINEAR_LS``, rewritten to the equivalent
  ``NONLINEAR_LS`` :math:`y = V_x x + V_u u`): :math:`y = y_\text{nom}(x, u, p) + S\,\ell`;
  the Gauss-Newton Hessian is :math:`J^\top W J`, :math:`J = J_\text{nom} + S \hat L`;
- ``LearnedCost`` on ``CONVEX_OVER_NONLINEAR``: the inner residual
  :math:`r = r_\text{nom}(x, u, p) + S\,\ell`, Hessian :math:`J^\top \nabla^2\psi\, J`;
- ``LearnedCost`` on ``EXTERNAL``: :math:`c = c_\text{nom}(x, u, p) + \ell` (``m = 1``),
  exact value and gradient; with ``hessian_approx="GAUSS_NEWTON"`` the Hessian is the
  **nominal** one (the affine model has no curvature): what acados computes for
  :math:`c_\text{nom}`, or the user's ``cost_expr_ext_cost_custom_hess``; with
  ``"EXACT"`` the learned curvature is added (below);
- ``LearnedConstraint``: :math:`h = h_\text{nom}(x, u, p) + S\,\ell` on rows of
  ``con_h_expr``, or :math:`\ell` appended as new rows with bounds ``lower``/``upper``;
  hard, or soft with acados' slacks (``idxsh``) and the given penalties.

At :math:`z = \hat z` value and Jacobian of every modified expression equal those of the same
function written in CasADi, so the QP acados builds (and its iterates) are the same.

``hessian_approx="EXACT"`` (issue 19): where acados' Lagrangian Hessian contains the
curvature of the expression the term enters, the term adds the second-order Taylor term
per output, :math:`\ell_i(z) \approx \hat\ell_i + \hat L_i \Delta z + \tfrac12
\Delta z^\top \hat H_i \Delta z`, :math:`\Delta z = z - \hat z`, with the block ``H
(m·d·d)``, :math:`\hat H_i = \nabla^2 \ell_i(\hat z)` row-major (``evaluate(...,
hessian=True)``, ``(n·S, m, d, d)``). Value and Jacobian at :math:`\hat z` are unchanged;
the Hessian acados forms with its own weights is that of the same function in CasADi:

- ``NONLINEAR_LS`` (and rewritten ``LINEAR_LS``): acados adds :math:`\sum_j (W (y -
  y_\text{ref}))_j \nabla^2 y_j` to :math:`J^\top W J`, so the rows get :math:`\sum_i
  (W r)_{r_i} \hat H_i`; only with ``exact_hess_cost`` (default 1);
- ``CONVEX_OVER_NONLINEAR``: acados' Hessian is always the generalized Gauss-Newton
  :math:`J^\top \nabla^2\psi\, J` (no curvature of the inner residual, whatever
  ``hessian_approx``): no block, no Hessian requested;
- ``EXTERNAL``: acados uses the full Hessian of :math:`c` (``exact_hess_cost`` does not
  act on it), or the custom Hessian, to which :math:`\hat H` is added (in acados' order
  :math:`[u; x]`);
- ``LearnedConstraint``: acados adds :math:`\sum_j \lambda_{h,j} \nabla^2 h_j` (hard and
  soft rows alike): only with ``exact_hess_constr`` (default 1).

Where a term adds nothing (``GAUSS_NEWTON``, the flag 0, ``CONVEX_OVER_NONLINEAR``) the
parameter layout and the model calls are those without EXACT. ``regularize_method`` acts
on acados' Hessian as for the CasADi function.

Why Taylor terms and not a contracted :math:`\sum_i w_i \nabla^2 \ell_i` through acados'
custom-Hessian hooks: the weights (:math:`W r`, :math:`\lambda_h`) are acados' own, so
nothing is read back between the phases and acados' sign conventions, slacks and
regularization apply unchanged; acados' Python interface has custom Hessians for EXTERNAL
costs only (not for least squares or ``h``). Measured (``benchmarks/bench_hessian.py``,
``design``): writing the Taylor block is ~1 µs per iteration for N = 20, reading acados'
multipliers per stage for a contraction ~0.4-0.7 ms (contended machine); the price of the
Taylor terms is ``m d^2`` parameters per stage and a quadratic form per row in the
generated code.

Stages: ``"initial"`` is stage 0 (the ``_0`` fields), ``"terminal"`` stage ``N`` (the ``_e``
fields, a model of ``x``), ``"path"`` the stages the path fields act on: ``1..N-1``, and
stage 0 too where acados applies the path field there (a cost without its own
``cost_type_0``; nonlinear constraints of an acados without ``con_h_expr_0``, before v0.4).

Shapes, for ``n`` instances and ``S = len(stages)`` stages: model inputs ``(n·S, d)``
instance-major, value ``(n·S, m)``, Jacobian ``(n·S, m, d)``.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from typing import Any, Literal

import casadi as ca
import numpy as np

from l4acados._compat import horizon
from l4acados.errors import NonFiniteError, ShapeError, TermError, UnsupportedOcpError
from l4acados.models.base import ResidualEvaluation, ResidualModel
from l4acados.terms import ParameterBuilder, StageLayout, Term

__all__ = ["LearnedConstraint", "LearnedCost", "LearnedTerm"]

Stage = Literal["path", "initial", "terminal"]
_SUFFIX = {"path": "", "initial": "_0", "terminal": "_e"}

#: what one-sided appended constraints use for the missing bound (acados' ACADOS_INFTY)
INFINITY = 1e10

# bookkeeping shared by the terms of one transformation (keyed by its ParameterBuilder):
# whether a cost term materialized the initial cost as a copy of the path cost, so that
# path terms also act on stage 0 whichever term is transformed first
_SHARED: weakref.WeakKeyDictionary[ParameterBuilder, dict[str, Any]] = (
    weakref.WeakKeyDictionary())


def _shared(builder: ParameterBuilder) -> dict[str, Any]:
    return _SHARED.setdefault(builder, {})


def _empty(expr: Any) -> bool:
    return expr is None or (isinstance(expr, list) and not expr) or (
        hasattr(expr, "numel") and expr.numel() == 0) or (
        isinstance(expr, np.ndarray) and expr.size == 0)


def _length(expr: Any) -> int:
    return 0 if _empty(expr) else int(expr.shape[0])


def _arr(v: Any) -> np.ndarray:
    return np.zeros(0) if v is None else np.asarray(v, dtype=float).ravel()


def _iarr(v: Any) -> np.ndarray:
    return np.zeros(0, dtype=int) if v is None else np.asarray(v, dtype=int).ravel()


def _unique_name(builder: ParameterBuilder, base: str) -> str:
    taken = builder.layout().blocks
    k = 0
    while f"{base}{k}_lhat" in taken:
        k += 1
    return f"{base}{k}"


class LearnedTerm(Term):
    """Common part of :class:`LearnedCost` and :class:`LearnedConstraint`: the model, its
    stages, the blocks ``ℓ̂, vec(L̂), ẑ`` and their packing (the subclasses say where the
    affine model enters the OCP)."""

    _kind = "term"

    def __init__(self, model: ResidualModel, *, rows: Sequence[int] | None = None,
                 stage: Stage = "path"):
        if not isinstance(model, ResidualModel):
            raise TypeError(f"{type(self).__name__}: model expected a ResidualModel (e.g. "
                            f"CallableResidualModel, PyTorchResidualModel), got "
                            f"{type(model).__name__}")
        if stage not in _SUFFIX:
            raise ValueError(f"{type(self).__name__}: stage expected one of 'path', "
                             f"'initial', 'terminal', got {stage!r}")
        self.model = model
        self.stage: Stage = stage
        self.rows: tuple[int, ...] | None = None if rows is None else _check_rows_type(
            rows, type(self).__name__)
        self.stages: tuple[int, ...] = ()
        self.m = 0  #: number of learned outputs (rows)
        self.d = 0  #: model input width (nx + nu, or nx on the terminal stage)
        self._names: tuple[str, str, str] | None = None
        self._slices: tuple[slice, slice, slice] | None = None
        self._stage_index: slice | list[int] = []
        self.exact = False  #: whether the term carries its Hessian (the block ``H``)
        self._h_name: str | None = None
        self._h_slice: slice | None = None
        self._h_sym: Any = None

    # ------------------------------------------------------------------ build time
    def _start(self, ocp: Any, builder: ParameterBuilder) -> tuple[Any, int]:
        """Check the model's width; allocate nothing yet. Returns ``(z symbol, N)``."""
        x, u = ocp.model.x, ocp.model.u
        N = horizon(ocp)
        z = x if self.stage == "terminal" else ca.vertcat(x, u)
        self.d = int(z.shape[0])
        inp = self.model.input_dim
        if inp is not None and int(inp) != self.d:
            what = "x (terminal stage)" if self.stage == "terminal" else "z = [x, u]"
            raise ShapeError(f"{self._what()}: the model's input width expected {self.d} "
                             f"({what}), got input_dim = {inp}")
        return z, N

    def _check_output_dim(self) -> None:
        out = self.model.output_dim
        if out is not None and int(out) != self.m:
            raise ShapeError(f"{self._what()}: the model's output size expected {self.m} "
                             f"(one per row {list(self._rows_or_range())}), got output_dim "
                             f"= {out}")

    def _rows_or_range(self) -> tuple[int, ...]:
        return self.rows if self.rows is not None else tuple(range(self.m))

    def _affine(self, builder: ParameterBuilder, z: Any, exact: bool = False) -> Any:
        """Allocate the blocks and return ``ℓ̂ + L̂ (z − ẑ)`` as a CasADi expression (m, 1);
        ``exact``: plus ``½ [Δzᵀ Ĥ_i Δz]_i`` with the block ``H (m·d·d)`` (module
        docstring)."""
        base = _unique_name(builder, f"{self._kind}_{self.stage}_")
        names = (f"{base}_lhat", f"{base}_L", f"{base}_zhat")
        lhat = builder.add(names[0], self.m)
        Lvec = builder.add(names[1], self.m * self.d)
        zhat = builder.add(names[2], self.d)
        self._names = names
        L = ca.reshape(Lvec, self.d, self.m).T  # row-major vec(L̂)
        dz = z - zhat
        ell = lhat + ca.mtimes(L, dz)
        self.exact = bool(exact)
        if self.exact:
            self._h_name = f"{base}_H"
            H = self._h_sym = builder.add(self._h_name, self.m * self.d * self.d)
            ell = ell + ca.vertcat(*[
                0.5 * ca.bilin(self._hessian_block(H, i), dz, dz) for i in range(self.m)])
        return ell

    def _hessian_block(self, H: Any, i: int) -> Any:
        """``Ĥ_i (d, d)`` from the row-major block ``H``."""
        dd = self.d * self.d
        return ca.reshape(H[i * dd:(i + 1) * dd], self.d, self.d).T

    def needs_hessian(self) -> bool:
        """Whether the term carries the model's Hessian (``hessian_approx="EXACT"`` where
        acados uses the curvature of the term's expression, module docstring)."""
        return self.exact

    def _set_stages(self, stages: Sequence[int]) -> None:
        self.stages = tuple(int(s) for s in stages)
        s = self.stages
        contiguous = len(s) > 0 and s == tuple(range(s[0], s[-1] + 1))
        self._stage_index = slice(s[0], s[-1] + 1) if contiguous else list(s)

    def bind(self, layout: StageLayout) -> None:
        if self._names is None:
            raise RuntimeError(f"{self._what()}: bind() before transform()")
        self._slices = tuple(layout[n] for n in self._names)  # type: ignore[assignment]
        self._h_slice = layout[self._h_name] if self.exact else None

    # ------------------------------------------------------------------ run time
    def inputs(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Model inputs ``(n·S, d)``: ``[x_k, u_k]`` (``x_N`` on the terminal stage) of the
        term's stages, instance-major."""
        idx = self._stage_index
        if self.stage == "terminal":  # a copy: X may be the engine's read-only view
            return np.array(X[:, idx, :].reshape(-1, self.d), dtype=np.float64)
        Z = np.concatenate([X[:, idx, :], U[:, idx, :]], axis=2)
        return Z.reshape(-1, self.d)

    def pack(self, P: np.ndarray, X: np.ndarray, U: np.ndarray, inputs: np.ndarray | None,
             evaluation: ResidualEvaluation | None) -> None:
        """``P[:, stages, ℓ̂] = value``, ``P[:, stages, vec(L̂)] = jacobian`` (zero when the
        model gives none), ``P[:, stages, ẑ] = inputs``."""
        if self._slices is None:
            raise RuntimeError(f"{self._what()}: pack() before bind()")
        if inputs is None or evaluation is None:
            raise TypeError(f"{self._what()}: pack() needs the model's inputs and evaluation")
        n, S = P.shape[0], len(self.stages)
        M = n * S
        value = np.asarray(evaluation.value)
        if value.shape != (M, self.m):
            raise ShapeError(f"{self._what()}: model value expected shape ({M}, {self.m}) "
                             f"({n} instances x {S} stages, {self.m} rows), got {value.shape}")
        if not np.isfinite(value).all():
            bad = np.argwhere(~np.isfinite(value))[0]
            raise NonFiniteError(f"{self._what()}: the model returned {value[tuple(bad)]} at "
                                 f"stage {self.stages[bad[0] % S]}, instance {bad[0] // S}, "
                                 f"output {bad[1]}; expected finite values")
        sl_l, sl_L, sl_z = self._slices
        idx = self._stage_index
        P[:, idx, sl_l] = value.reshape(n, S, self.m)
        jac = evaluation.jacobian
        if jac is None:
            P[:, idx, sl_L] = 0.0
        else:
            jac = np.asarray(jac)
            if jac.shape != (M, self.m, self.d):
                raise ShapeError(f"{self._what()}: model Jacobian expected shape "
                                 f"({M}, {self.m}, {self.d}), got {jac.shape}")
            if not np.isfinite(jac).all():
                raise NonFiniteError(f"{self._what()}: the model's Jacobian is not finite; "
                                     "expected finite values")
            P[:, idx, sl_L] = jac.reshape(n, S, self.m * self.d)
        P[:, idx, sl_z] = inputs.reshape(n, S, self.d)
        if self.exact:
            self._pack_hessian(P, evaluation, n, S)

    def _pack_hessian(self, P: np.ndarray, evaluation: ResidualEvaluation, n: int,
                      S: int) -> None:
        """``P[:, stages, H] = hessian (n·S, m, d, d)`` row-major."""
        hess = evaluation.hessian
        M, m, d = n * S, self.m, self.d
        if hess is None:
            raise TypeError(f"{self._what()}: hessian_approx='EXACT' needs the model's "
                            f"Hessian (evaluate(..., hessian=True)), got none")
        hess = np.asarray(hess)
        if hess.shape != (M, m, d, d):
            raise ShapeError(f"{self._what()}: model Hessian expected shape ({M}, {m}, {d}, "
                             f"{d}), got {hess.shape}")
        if not np.isfinite(hess).all():
            raise NonFiniteError(f"{self._what()}: the model's Hessian is not finite; "
                                 "expected finite values")
        P[:, self._stage_index, self._h_slice] = hess.reshape(n, S, m * d * d)

    def _what(self) -> str:
        return f"{type(self).__name__}(stage={self.stage!r}, rows={self.rows})"

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({type(self.model).__name__}, rows={self.rows}, "
                f"stage={self.stage!r})")


def _check_rows_type(rows: Any, who: str) -> tuple[int, ...]:
    arr = np.asarray(rows)
    if arr.ndim != 1 or arr.size == 0 or arr.dtype.kind not in "iu":
        raise TermError(f"{who}: rows expected a non-empty 1-D sequence of integers, got "
                        f"{rows!r}")
    if np.unique(arr).size != arr.size:
        dup = sorted({int(r) for r in arr if np.count_nonzero(arr == r) > 1})
        raise TermError(f"{who}: rows expected distinct indices, got {arr.tolist()} "
                        f"(repeated: {dup})")
    return tuple(int(r) for r in arr)


def _check_rows_range(rows: tuple[int, ...], n: int, field: str, who: str) -> None:
    bad = [r for r in rows if r < 0 or r >= n]
    if bad:
        raise TermError(f"{who}: rows expected indices in [0, {n}) (the {n} rows of {field}), "
                        f"got {list(rows)} (out of range: {bad})")


def _exact_hessian(ocp: Any, flag: str | None) -> bool:
    """Whether acados forms an exact Hessian with the curvature ``flag`` covers:
    ``hessian_approx == "EXACT"`` and ``solver_options.<flag>`` (default 1) not 0
    (``flag=None``: EXACT alone decides)."""
    so = ocp.solver_options
    if so.hessian_approx != "EXACT":
        return False
    return flag is None or int(getattr(so, flag, 1)) != 0


def _scatter(n: int, rows: Sequence[int]) -> ca.DM:
    E = np.zeros((n, len(rows)))
    for i, r in enumerate(rows):
        E[r, i] = 1.0
    return ca.DM(E)


# ------------------------------------------------------------------------------ costs
_COST_TYPES = ("LINEAR_LS", "NONLINEAR_LS", "CONVEX_OVER_NONLINEAR", "EXTERNAL")


def _copy_path_cost_to_initial(ocp: Any) -> None:
    """What acados does when ``cost_type_0`` is not set, done now, explicitly."""
    cost, model = ocp.cost, ocp.model
    cost.cost_type_0 = cost.cost_type
    if cost.cost_type in ("LINEAR_LS", "NONLINEAR_LS"):
        cost.W_0 = cost.W
        cost.yref_0 = cost.yref
    if cost.cost_type == "LINEAR_LS":
        cost.Vx_0 = cost.Vx
        cost.Vu_0 = cost.Vu
    if cost.cost_type == "CONVEX_OVER_NONLINEAR":
        cost.yref_0 = cost.yref
    cost.cost_ext_fun_type_0 = cost.cost_ext_fun_type
    model.cost_y_expr_0 = model.cost_y_expr
    model.cost_expr_ext_cost_0 = model.cost_expr_ext_cost
    model.cost_expr_ext_cost_custom_hess_0 = model.cost_expr_ext_cost_custom_hess
    if hasattr(model, "cost_psi_expr_0"):
        model.cost_psi_expr_0 = model.cost_psi_expr
        model.cost_r_in_psi_expr_0 = model.cost_r_in_psi_expr


class LearnedCost(LearnedTerm):
    r"""A learned model added to the cost of a stage.

    ``NONLINEAR_LS`` / ``CONVEX_OVER_NONLINEAR``: :math:`y = y_\text{nom} + S(\hat\ell +
    \hat L (z - \hat z))`; ``LINEAR_LS`` becomes that ``NONLINEAR_LS``; ``EXTERNAL``:
    :math:`c = c_\text{nom} + \hat\ell + \hat L (z - \hat z)`, with the nominal Hessian
    under ``GAUSS_NEWTON``. With ``hessian_approx="EXACT"`` the least-squares rows and the
    EXTERNAL cost get :math:`\tfrac12 \Delta z^\top \hat H_i \Delta z` too, so acados'
    Hessian has the learned curvature (module docstring; not for
    ``CONVEX_OVER_NONLINEAR``, whose Hessian in acados is Gauss-Newton).

    Parameters
    ----------
    model
        :class:`~l4acados.models.base.ResidualModel` of ``z = [x, u]`` (``x`` on the terminal
        stage), ``m`` outputs, its own feature selection inside.
    rows
        Rows of ``cost_y_expr`` (``_0``, ``_e``; of ``y = V_x x + V_u u`` for ``LINEAR_LS``)
        the model's ``m`` outputs are added to, in that order; ``None``: all rows. For
        ``EXTERNAL`` the cost is scalar: ``None`` or ``[0]``.
    stage
        ``"path"``, ``"initial"`` or ``"terminal"`` (see the module docstring).
    """

    _kind = "cost"

    def transform(self, ocp: Any, builder: ParameterBuilder) -> None:
        z, N = self._start(ocp, builder)
        cost = ocp.cost
        sfx = _SUFFIX[self.stage]
        shared = _shared(builder)
        if self.stage != "terminal" and cost.cost_type_0 is None:
            _copy_path_cost_to_initial(ocp)  # acados would copy it at build time anyway
            shared["initial_cost_from_path"] = True
        targets = [sfx]
        if self.stage == "path" and shared.get("initial_cost_from_path"):
            targets.append("_0")  # stage 0 has the path cost: the term acts there too
        if self.stage == "path" and N < 2 and "_0" not in targets:
            raise UnsupportedOcpError(f"{self._what()}: a path cost needs stages 1..N-1, "
                                      f"the horizon is N = {N}")
        ctype = getattr(cost, f"cost_type{sfx}")
        if ctype not in _COST_TYPES:
            raise UnsupportedOcpError(f"{self._what()}: cost_type{sfx} expected one of "
                                      f"{_COST_TYPES}, got {ctype!r}")
        if ctype == "EXTERNAL":
            if self.rows not in (None, (0,)):
                raise TermError(f"{self._what()}: an EXTERNAL cost is scalar: rows expected "
                                f"None or [0], got {list(self.rows)}")
            self.m = 1
        else:
            ny = self._ny(ocp, sfx, ctype)
            if ny == 0:
                raise UnsupportedOcpError(f"{self._what()}: the {self.stage} stage has no "
                                          f"least-squares cost rows (ny{sfx} = 0)")
            if self.rows is not None:
                _check_rows_range(self.rows, ny, f"cost_y_expr{sfx}", self._what())
                self.m = len(self.rows)
            else:
                self.m = ny
        self._check_output_dim()
        ell = self._affine(builder, z, self._wants_hessian(ocp, ctype))
        for t in targets:  # the inherited initial cost is the path's (maybe rewritten to NLS)
            self._add_to(ocp, t, getattr(cost, f"cost_type{t}"), ell)
        if self.stage == "terminal":
            self._set_stages([N])
        elif self.stage == "initial":
            self._set_stages([0])
        else:
            self._set_stages(range(0 if "_0" in targets else 1, N))

    @staticmethod
    def _wants_hessian(ocp: Any, ctype: str) -> bool:
        """Whether acados' Hessian of ``ctype`` has the curvature of the term's rows (module
        docstring): least squares with ``exact_hess_cost``, EXTERNAL with EXACT, never for
        CONVEX_OVER_NONLINEAR (acados' generalized Gauss-Newton)."""
        if ctype == "EXTERNAL":
            return _exact_hessian(ocp, None)
        if ctype in ("LINEAR_LS", "NONLINEAR_LS"):
            return _exact_hessian(ocp, "exact_hess_cost")
        return False

    def _ny(self, ocp: Any, sfx: str, ctype: str) -> int:
        if ctype == "LINEAR_LS":
            return int(np.asarray(getattr(ocp.cost, f"Vx{sfx}")).shape[0])
        return _length(getattr(ocp.model, f"cost_y_expr{sfx}"))

    def _add_to(self, ocp: Any, sfx: str, ctype: str, ell: Any) -> None:
        cost, model = ocp.cost, ocp.model
        if ctype == "EXTERNAL":
            if getattr(cost, f"cost_ext_fun_type{sfx}", "casadi") != "casadi":
                raise UnsupportedOcpError(f"{self._what()}: cost_ext_fun_type{sfx} expected "
                                          "'casadi' (a CasADi expression the learned term is "
                                          f"added to), got "
                                          f"{getattr(cost, f'cost_ext_fun_type{sfx}')!r}")
            c = getattr(model, f"cost_expr_ext_cost{sfx}")
            if _empty(c):
                raise UnsupportedOcpError(f"{self._what()}: cost_type{sfx} is EXTERNAL but "
                                          f"model.cost_expr_ext_cost{sfx} is empty")
            setattr(model, f"cost_expr_ext_cost{sfx}", c + ell)
            hess = getattr(model, f"cost_expr_ext_cost_custom_hess{sfx}", None)
            if self.exact and not _empty(hess):
                # acados uses the user's Hessian (of [u; x]) instead of CasADi's: add Ĥ there
                H = self._hessian_block(self._h_sym, 0)
                H = 0.5 * (H + H.T)  # what the Taylor term's Hessian is
                if sfx != "_e":
                    nx = int(model.x.shape[0])
                    order = list(range(nx, self.d)) + list(range(nx))  # [u; x] from [x; u]
                    H = H[order, order]
                setattr(model, f"cost_expr_ext_cost_custom_hess{sfx}", hess + H)
            return
        if ctype == "LINEAR_LS":
            x, u = model.x, model.u
            Vx = np.asarray(getattr(cost, f"Vx{sfx}"), dtype=float)
            y = ca.mtimes(ca.DM(Vx), x)
            if sfx != "_e":
                Vu = np.asarray(getattr(cost, f"Vu{sfx}"), dtype=float)
                if Vu.size:
                    y = y + ca.mtimes(ca.DM(Vu), u)
                Vz = getattr(cost, f"Vz{sfx}", None)
                if Vz is not None and np.size(Vz) and np.any(np.asarray(Vz) != 0):
                    raise UnsupportedOcpError(f"{self._what()}: LINEAR_LS with Vz{sfx} "
                                              "(algebraic states) is not supported")
            setattr(cost, f"cost_type{sfx}", "NONLINEAR_LS")
            setattr(model, f"cost_y_expr{sfx}", y)
        y = getattr(model, f"cost_y_expr{sfx}")
        ny = _length(y)
        setattr(model, f"cost_y_expr{sfx}",
                y + ca.mtimes(_scatter(ny, self._rows_or_range()), ell))


# ------------------------------------------------------------------------ constraints
def _has_initial_constraints(ocp: Any) -> bool:
    """Whether this acados has initial-stage nonlinear constraints (``con_h_expr_0``,
    acados >= 0.4); before, the path constraints act on stage 0 too."""
    return hasattr(ocp.model, "con_h_expr_0") and hasattr(ocp.constraints, "lh_0")


def _check_tighten(v: Any, who: str) -> bool | tuple[bool, ...]:
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (str, bytes)) or not isinstance(v, (Sequence, np.ndarray)):
        raise TypeError(f"{who}: tighten expected a bool or a sequence of bools (one per "
                        f"row), got {type(v).__name__} {v!r}")
    items = list(np.asarray(v).ravel()) if isinstance(v, np.ndarray) else list(v)
    if not items or not all(isinstance(f, (bool, np.bool_)) for f in items):
        raise TypeError(f"{who}: tighten expected a bool or a non-empty sequence of bools "
                        f"(one per row), got {v!r}")
    return tuple(bool(f) for f in items)


def _penalty(v: Any, m: int, name: str, who: str) -> np.ndarray:
    arr = np.asarray(0.0 if v is None else v, dtype=float)
    if arr.ndim == 0:
        arr = np.full(m, float(arr))
    if arr.shape != (m,):
        raise ShapeError(f"{who}: {name} expected a scalar or shape ({m},), got {arr.shape}")
    if not np.isfinite(arr).all() or np.any(arr < 0):
        raise ValueError(f"{who}: {name} expected finite non-negative penalties, got "
                         f"{arr.tolist()}")
    return arr


class LearnedConstraint(LearnedTerm):
    r"""A learned model added to the nonlinear constraints of a stage.

    With ``hessian_approx="EXACT"`` (and ``exact_hess_constr`` not 0) the rows get
    :math:`\tfrac12 \Delta z^\top \hat H_i \Delta z` too: acados weights their curvature
    with its multipliers :math:`\lambda_h` (module docstring).

    Parameters
    ----------
    model
        :class:`~l4acados.models.base.ResidualModel` of ``z = [x, u]`` (``x`` on the terminal
        stage), ``m`` outputs.
    rows
        Rows of ``con_h_expr`` (``_0``, ``_e``) the outputs are added to:
        :math:`h = h_\text{nom} + S\,\ell`, bounds ``lh``/``uh`` as in the OCP. ``None``
        with ``lower``/``upper`` given: :math:`\ell` is appended as ``m`` new rows with
        these bounds (a missing one is :data:`INFINITY`); ``None`` without bounds: all rows.
    stage
        ``"path"``, ``"initial"`` (needs ``con_h_expr_0``, acados >= 0.4) or ``"terminal"``.
    lower, upper
        Bounds of appended rows, scalars or ``(m,)``.
    soft
        Make the term's rows soft with acados' slacks (``idxsh``, slack bounds zero) and the
        penalties ``Zl, Zu`` (quadratic) and ``zl, zu`` (linear), scalars or ``(m,)``, at
        least one of them positive; rows the OCP already has as soft stay soft with the
        OCP's penalties (and ``soft`` changes nothing for them). ``soft=False`` leaves the
        slack structure of existing rows as the OCP has it; appended rows are hard.
    tighten
        Zero-order GP-MPC only (:class:`~l4acados.ZeroOrderGPMPC`,
        :class:`~l4acados.BatchZeroOrderGPMPC`): which rows are tightened *with the
        model's predictive variance*; ``False`` (default) for none, ``True`` for all, or
        one bool per row (``(m,)``, in the order of the model's outputs). A tightened row
        :math:`j` (model output :math:`o`) at stage :math:`k` is moved inwards on each side
        whose bound is finite (:math:`|b| < 10^{10}`) by

        .. math:: \beta_j = \gamma_j \sqrt{(C_j + D_j K)\,\Sigma_k\,(C_j + D_j K)^\top
                  + \sigma^2_{\ell,o}(\hat z_k)},

        with :math:`C_j, D_j` ``(1, nx), (1, nu)`` the row's Jacobians *including* the
        learned :math:`\hat L` (the QP's), :math:`K` ``(nu, nx)`` the feedback gain,
        :math:`\Sigma_k` ``(nx, nx)`` the propagated state covariance,
        :math:`\sigma^2_{\ell,o}(\hat z_k)` the diagonal entry ``covariance[:, o, o]`` of
        the model's evaluation ``covariance (n·S, m, m)`` at the iterate (from the same
        model call that gives the mean and Jacobian), and :math:`\gamma_j` the quantile of
        the ``lh``/``uh`` field (``lh_e``/``uh_e`` on the terminal stage) of the
        controller. Stages 1..N-1 (path, as every tightened ``h``; stage 0 is not
        tightened) and N (terminal); ``stage="initial"`` cannot be tightened. Rows with
        ``False`` keep the mean only: :math:`h = h_\text{nom} + \hat\ell + \hat L (z -
        \hat z)`, tightened only if the ``ZoroDescription`` lists them (``idx_lh_t``, by
        their row index; appended rows follow the OCP's), then without
        :math:`\sigma^2_\ell`. The model must give a predictive covariance (a
        :class:`~l4acados.models.GPyTorchResidualModel`: exact, inducing or online).
    """

    _kind = "constraint"

    def __init__(self, model: ResidualModel, *, rows: Sequence[int] | None = None,
                 stage: Stage = "path", lower: Any = None, upper: Any = None,
                 soft: bool = False, Zl: Any = None, Zu: Any = None, zl: Any = None,
                 zu: Any = None, tighten: bool | Sequence[bool] = False):
        super().__init__(model, rows=rows, stage=stage)
        self.tighten: bool | tuple[bool, ...] = _check_tighten(tighten, self._what())
        #: whether any row is tightened with the model's variance
        self.tightens = self.tighten is True or (isinstance(self.tighten, tuple)
                                                 and any(self.tighten))
        if self.tightens and stage == "initial":
            raise TermError(f"{self._what()}: tighten expected False on the initial stage "
                            "(zero-order GP-MPC does not tighten stage-0 constraints), got "
                            f"{tighten!r}")
        if self.tightens and getattr(model, "provides_covariance", None) is False:
            raise TermError(f"{self._what()}: tighten={tighten!r} needs a model with a "
                            f"predictive variance (e.g. GPyTorchResidualModel); "
                            f"{type(model).__name__} gives none")
        self._wants_covariance: Any = None  # set by the zoGPMPC that tightens the rows
        if rows is not None and (lower is not None or upper is not None):
            raise TermError(f"{self._what()}: lower/upper are the bounds of appended rows; "
                            "with rows given the OCP's lh/uh apply: expected lower=upper=None")
        if not soft and any(v is not None for v in (Zl, Zu, zl, zu)):
            raise TermError(f"{self._what()}: slack penalties given with soft=False; "
                            "expected soft=True")
        self.lower, self.upper, self.soft = lower, upper, bool(soft)
        self._penalties = {"Zl": Zl, "Zu": Zu, "zl": zl, "zu": zu}
        self.appended = False  #: whether the rows are new (appended after the OCP's own)

    # ------------------------------------------------------- zero-order GP-MPC tightening
    @property
    def tightened_rows(self) -> tuple[tuple[int, int], ...]:
        """``(h row, model output)`` of the rows tightened with the model's variance (after
        the controller's build; ``()`` for ``tighten=False``)."""
        if not self.tightens or self.rows is None:
            return ()
        flags = (True,) * len(self.rows) if self.tighten is True else self.tighten
        return tuple((r, o) for o, (r, f) in enumerate(zip(self.rows, flags, strict=True))
                     if f)

    def claim_tightening(self, wants_covariance: Any) -> None:
        """Called by the zero-order GP-MPC front that tightens this term's rows:
        ``wants_covariance()`` says whether the model's covariance is needed in the coming
        model call (every iteration, or once per solve for ``covariance_update="fixed"``)."""
        self._wants_covariance = wants_covariance

    def needs_covariance(self) -> bool:
        """Whether the coming model call must give the covariance (rows tightened by a
        zoGPMPC that updates in this iteration)."""
        w = self._wants_covariance
        return w is not None and self.tightens and bool(w())

    def transform(self, ocp: Any, builder: ParameterBuilder) -> None:
        if self.tightens and self._wants_covariance is None:
            raise TermError(f"{self._what()}: tighten={self.tighten!r} acts in "
                            "ZeroOrderGPMPC / BatchZeroOrderGPMPC (the propagated state "
                            "covariance); expected tighten=False in this controller")
        z, N = self._start(ocp, builder)
        model, con = ocp.model, ocp.constraints
        sfx = _SUFFIX[self.stage]
        initial_own = _has_initial_constraints(ocp)
        if self.stage == "initial" and not initial_own:
            raise UnsupportedOcpError(
                f"{self._what()}: initial-stage nonlinear constraints (con_h_expr_0) need "
                "acados >= 0.4; this acados has none (its path constraints act on stage 0: "
                "use stage='path')")
        if self.stage == "path" and N < 2 and initial_own:
            raise UnsupportedOcpError(f"{self._what()}: path constraints need stages 1..N-1, "
                                      f"the horizon is N = {N}")
        h = getattr(model, f"con_h_expr{sfx}")
        nh = _length(h)
        self.appended = self.rows is None and (self.lower is not None or
                                               self.upper is not None)
        if self.appended:
            lo, up = np.atleast_1d(_arr(self.lower)), np.atleast_1d(_arr(self.upper))
            m = self._appended_size(lo, up)
            self.m = m
            lo = np.full(m, -INFINITY) if self.lower is None else np.broadcast_to(lo, (m,))
            up = np.full(m, INFINITY) if self.upper is None else np.broadcast_to(up, (m,))
            if np.any(lo > up) or not (np.isfinite(lo).all() and np.isfinite(up).all()):
                raise ValueError(f"{self._what()}: expected finite lower <= upper, got lower "
                                 f"{lo.tolist()}, upper {up.tolist()}")
            self.rows = tuple(range(nh, nh + m))
        else:
            if nh == 0:
                raise UnsupportedOcpError(
                    f"{self._what()}: the {self.stage} stage has no nonlinear constraint "
                    f"(con_h_expr{sfx} is empty): give lower/upper to append the learned rows")
            if self.rows is not None:
                _check_rows_range(self.rows, nh, f"con_h_expr{sfx}", self._what())
            else:
                self.rows = tuple(range(nh))
            self.m = len(self.rows)
        self._check_output_dim()
        if isinstance(self.tighten, tuple) and len(self.tighten) != self.m:
            raise ShapeError(f"{self._what()}: tighten expected one bool per row ({self.m}: "
                             f"rows {list(self.rows)}), got {len(self.tighten)} "
                             f"({list(self.tighten)})")
        soft_new = self._soft_rows(ocp, sfx) if self.soft else []
        ell = self._affine(builder, z, _exact_hessian(ocp, "exact_hess_constr"))
        if self.appended:
            setattr(model, f"con_h_expr{sfx}", ell if nh == 0 else ca.vertcat(h, ell))
            setattr(con, f"lh{sfx}", np.concatenate([_arr(getattr(con, f"lh{sfx}")), lo]))
            setattr(con, f"uh{sfx}", np.concatenate([_arr(getattr(con, f"uh{sfx}")), up]))
        else:
            setattr(model, f"con_h_expr{sfx}", h + ca.mtimes(_scatter(nh, self.rows), ell))
        if soft_new:
            self._add_slacks(ocp, sfx, soft_new, initial_own)
        if self.stage == "terminal":
            self._set_stages([N])
        elif self.stage == "initial":
            self._set_stages([0])
        else:
            self._set_stages(range(1 if initial_own else 0, N))

    def _appended_size(self, lo: np.ndarray, up: np.ndarray) -> int:
        sizes = {a.size for a, v in ((lo, self.lower), (up, self.upper))
                 if v is not None and a.size != 1}
        out = self.model.output_dim
        if out is not None:
            sizes.add(int(out))
        if len(sizes) > 1:
            raise ShapeError(f"{self._what()}: the appended rows' size expected one value, "
                             f"got lower {lo.size}, upper {up.size}, model output_dim {out}")
        return sizes.pop() if sizes else 1

    def _soft_rows(self, ocp: Any, sfx: str) -> list[int]:
        con = ocp.constraints
        if np.size(getattr(con, f"idxs_rev{sfx}", [])) > 0:
            raise UnsupportedOcpError(f"{self._what()}: soft learned rows with idxs_rev{sfx} "
                                      "set are not supported: use idxsh")
        have = set(_iarr(getattr(con, f"idxsh{sfx}")).tolist())
        return [r for r in self.rows if r not in have]  # type: ignore[union-attr]

    def _add_slacks(self, ocp: Any, sfx: str, new: list[int], initial_own: bool) -> None:
        con, cost = ocp.constraints, ocp.cost
        k = len(new)
        pos_of = {r: i for i, r in enumerate(self.rows)}  # type: ignore[arg-type]
        pen = {}
        for name, v in self._penalties.items():
            full = _penalty(v, self.m, name, self._what())
            pen[name] = full[[pos_of[r] for r in new]]
        if not any(np.any(p > 0) for p in pen.values()):
            raise ValueError(f"{self._what()}: soft=True expected positive slack penalties "
                             "(Zl, Zu, zl, zu), got none")
        n = lambda f: int(np.size(getattr(con, f, [])))  # noqa: E731
        if sfx == "_e":
            pos = n("idxsbx_e") + n("idxsg_e") + n("idxsh_e")
        elif sfx == "_0":
            pos = n("idxsbu") + n("idxsg") + n("idxsh_0")
        else:
            pos = n("idxsbu") + n("idxsbx") + n("idxsg") + n("idxsh")
            if initial_own and cost.zl_0 is None and cost.zu_0 is None and \
                    cost.Zl_0 is None and cost.Zu_0 is None:
                # acados copies the path penalties to stage 0 when their sizes agree:
                # keep stage 0 as it was before the path got new slacks
                ns0 = n("idxsbu") + n("idxsg") + n("idxsh_0") + n("idxsphi_0")
                ns = pos + n("idxsphi")
                if ns0 == ns and ns0 > 0:
                    for f in ("Zl", "Zu", "zl", "zu"):
                        setattr(cost, f"{f}_0", _arr(getattr(cost, f)).copy())
        setattr(con, f"idxsh{sfx}", np.concatenate([_iarr(getattr(con, f"idxsh{sfx}")),
                                                   np.asarray(new, dtype=int)]))
        for f in ("lsh", "ush"):
            old = _arr(getattr(con, f"{f}{sfx}"))
            nsh_old = _iarr(getattr(con, f"idxsh{sfx}")).size - k
            if old.size == 0:
                old = np.zeros(nsh_old)
            setattr(con, f"{f}{sfx}", np.concatenate([old, np.zeros(k)]))
        for f in ("Zl", "Zu", "zl", "zu"):
            old = _arr(getattr(cost, f"{f}{sfx}"))
            if old.size < pos:
                raise ShapeError(f"{self._what()}: cost.{f}{sfx} expected at least {pos} "
                                 f"entries (the OCP's own slacks), got {old.size}")
            setattr(cost, f"{f}{sfx}", np.concatenate([old[:pos], pen[f], old[pos:]]))
