r"""Pure transformation of a nominal ``AcadosOcp`` into the parametric OCP acados solves.

Given dynamics :math:`x^+ = F(x, u) + B_d\, g(x, u)` with :math:`F` the discretized nominal
model and :math:`g` an external residual model, the residual enters acados only through
parameters, appended after the user's own parameters ``p`` (``np`` entries):

``"embedded"`` (nominal :math:`F` stays in acados as discrete dynamics, written in CasADi
with the same integration scheme as the OCP's integrator)

.. math:: x^+ = F(x, u, p) + B_d\,\big(\hat g + \hat G\,(z - \hat z)\big),\quad z = [x; u],

parameters ``[p, ĝ (ng), vec(Ĝ) (ng·nz, row-major), ẑ (nz)]``;

``"external"`` (the paper's Sec. III-A: affine dynamics, everything from outside)

.. math:: x^+ = \hat A x + \hat B u + \hat c,

parameters ``[p, vec(Â) (nx·nx), vec(B̂) (nx·nu), ĉ (nx)]`` (row-major), with
:math:`\hat c = F(\hat x,\hat u) + B_d g - \hat A \hat x - \hat B \hat u` (Eq. 11).

Non-uniform time steps add the step ``dt`` as one more parameter. Both are *terms*
(:mod:`l4acados.terms`: :class:`ResidualDynamics`, :class:`TimeStep`);
:func:`parametric_ocp` applies any list of terms (the built-in ones, then the user's) through
one :class:`ParameterBuilder`. Nothing here touches the disk or acados' C side; the result
is built by :mod:`l4acados.build`.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np

from l4acados._compat import horizon
from l4acados.errors import ShapeError, UnsupportedOcpError
from l4acados.terms import (
    ExactResidualDynamics,
    ParameterBuilder,
    ResidualDynamics,
    StageLayout,
    Term,
    TimeStep,
    check_exact_hessian,
    wants_dynamics_hessian,
)

__all__ = ["Linearization", "NominalModel", "ParameterLayout", "butcher_tableau",
           "dynamics_terms", "erk_step", "parameter_layout", "parametric_ocp", "transform_ocp"]

Linearization = Literal["embedded", "external"]


@dataclass(frozen=True)
class ParameterLayout:
    """Where each block lives in a stage's parameter vector (offsets into ``p``)."""

    mode: Linearization
    nx: int
    nu: int
    ng: int
    np_user: int
    np_total: int
    g: slice | None = None  #: embedded: ĝ
    G: slice | None = None  #: embedded: Ĝ, row-major (ng, nz)
    zhat: slice | None = None  #: embedded: ẑ
    A: slice | None = None  #: external: Â, row-major (nx, nx)
    B: slice | None = None  #: external: B̂, row-major (nx, nu)
    c: slice | None = None  #: external: ĉ
    dt: slice | None = None  #: step length when the time grid is not uniform

    @property
    def nz(self) -> int:
        return self.nx + self.nu

    @property
    def user(self) -> slice:
        return slice(0, self.np_user)


@dataclass(frozen=True)
class NominalModel:
    """The nominal discretized dynamics and how to evaluate them outside acados."""

    integrator: str  #: ERK, IRK, GNSF or DISCRETE (of the nominal OCP)
    time_steps: np.ndarray  #: (N,)
    num_stages: int
    num_steps: int
    x: Any
    u: Any
    p: Any
    F: ca.Function | None  #: (x, u, p, dt) -> x⁺ as CasADi (None for implicit models)


def butcher_tableau(num_stages: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Explicit Runge-Kutta tableaus ``(A, b, c)`` matching acados' ERK integrator."""
    if num_stages == 1:
        return np.zeros((1, 1)), np.array([1.0]), np.array([0.0])
    if num_stages == 2:
        return np.array([[0.0, 0.0], [0.5, 0.0]]), np.array([0.0, 1.0]), np.array([0.0, 0.5])
    if num_stages == 3:
        return (np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [-1.0, 2.0, 0.0]]),
                np.array([1 / 6, 2 / 3, 1 / 6]), np.array([0.0, 0.5, 1.0]))
    if num_stages == 4:
        return (np.array([[0, 0, 0, 0], [0.5, 0, 0, 0], [0, 0.5, 0, 0], [0, 0, 1.0, 0]]),
                np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]), np.array([0.0, 0.5, 0.5, 1.0]))
    raise UnsupportedOcpError(f"ERK with sim_method_num_stages in (1, 2, 3, 4) expected, got "
                              f"{num_stages}")


def erk_step(f, x, u, p, dt, num_stages: int, num_steps: int):
    """``num_steps`` explicit RK steps of ``ẋ = f(x, u, p)`` over ``dt`` (CasADi)."""
    A, b, _ = butcher_tableau(num_stages)
    h = dt / num_steps
    for _ in range(num_steps):
        k = []
        for i in range(num_stages):
            xi = x
            for j in range(i):
                if A[i, j] != 0.0:
                    xi = xi + h * A[i, j] * k[j]
            k.append(f(xi, u, p))
        x = x + h * sum(float(b[i]) * k[i] for i in range(num_stages) if b[i] != 0.0)
    return x


def _sym_like(expr, name: str, n: int):
    return (ca.MX if isinstance(expr, ca.MX) else ca.SX).sym(name, n)


def _time_steps(ocp) -> np.ndarray:
    so = ocp.solver_options
    N = horizon(ocp)
    ts = getattr(so, "time_steps", None)
    if ts is not None and np.size(ts) > 0:
        ts = np.asarray(ts, dtype=float).ravel()
        if ts.shape != (N,):
            raise ShapeError(f"solver_options.time_steps: expected shape ({N},), got {ts.shape}")
        return ts
    shooting = getattr(so, "shooting_nodes", None)
    if shooting is not None and np.size(shooting) > 0:
        return np.diff(np.asarray(shooting, dtype=float).ravel())
    if so.tf is None or not so.tf > 0:
        raise UnsupportedOcpError(f"solver_options.tf must be positive, got {so.tf!r}")
    return np.full(N, so.tf / N)


def _empty(expr) -> bool:
    return expr is None or (hasattr(expr, "numel") and expr.numel() == 0) or (
        isinstance(expr, (list, np.ndarray)) and np.size(expr) == 0)


def nominal_model(ocp) -> NominalModel:
    """Extract the nominal discretized model ``F(x, u, p, dt)`` of ``ocp``."""
    model, so = ocp.model, ocp.solver_options
    integrator = so.integrator_type
    x, u = model.x, model.u
    p = model.p if not _empty(model.p) else _sym_like(x, "p_empty", 0)
    dt = _sym_like(x, "dt", 1)
    ts = _time_steps(ocp)
    ns, nsteps = int(so.sim_method_num_stages), int(so.sim_method_num_steps)
    if not _empty(getattr(model, "z", None)):
        raise UnsupportedOcpError("algebraic states (model.z) are not supported")
    pg = getattr(model, "p_global", None)
    dyn = {"DISCRETE": "disc_dyn_expr", "ERK": "f_expl_expr"}.get(integrator, "f_impl_expr")
    if not _empty(pg) and not _empty(getattr(model, dyn, None)) \
            and ca.depends_on(getattr(model, dyn), pg):
        raise UnsupportedOcpError(
            f"model.{dyn} depends on model.p_global: global parameters in the dynamics are "
            f"not supported (the nominal model is a function of x, u and the stage "
            f"parameters p); expected them in the cost or constraints only, or pass them "
            f"as stage parameters (model.p)")
    F = None
    if integrator == "DISCRETE":
        if _empty(model.disc_dyn_expr):
            raise UnsupportedOcpError("integrator_type DISCRETE needs model.disc_dyn_expr")
        F = ca.Function("F", [x, u, p, dt], [model.disc_dyn_expr], {"allow_free": True}
                        if isinstance(x, ca.MX) else {})
    elif integrator == "ERK":
        if _empty(model.f_expl_expr):
            raise UnsupportedOcpError("integrator_type ERK needs model.f_expl_expr")
        fc = ca.Function("fc", [x, u, p], [model.f_expl_expr])
        F = ca.Function("F", [x, u, p, dt], [erk_step(fc, x, u, p, dt, ns, nsteps)])
    elif integrator in ("IRK", "GNSF"):
        if _empty(model.f_impl_expr):
            raise UnsupportedOcpError(f"integrator_type {integrator} needs model.f_impl_expr")
    else:
        raise UnsupportedOcpError(f"integrator_type in (ERK, IRK, GNSF, DISCRETE) expected, got "
                                  f"{integrator!r}")
    return NominalModel(integrator, ts, ns, nsteps, x, u, p, F)


def _check_ocp(ocp) -> None:
    so = ocp.solver_options
    if so.nlp_solver_type not in ("SQP", "SQP_RTI"):
        raise UnsupportedOcpError(f"nlp_solver_type in (SQP, SQP_RTI) expected, got "
                                  f"{so.nlp_solver_type!r}")
    glob = getattr(so, "globalization", "FIXED_STEP")
    if glob != "FIXED_STEP":
        raise UnsupportedOcpError(f"globalization FIXED_STEP expected (full SQP steps, as the "
                                  f"residual model is evaluated per iteration), got {glob!r}")
    if ocp.model.x is None or ocp.model.u is None:
        raise UnsupportedOcpError("ocp.model.x and ocp.model.u must be set")


def dynamics_terms(ocp, B: np.ndarray | None, mode: Linearization,
                   model: Any = None) -> tuple[NominalModel, list[Term]]:
    """Check ``ocp`` and return its nominal model and the built-in terms: the dynamics
    residual :class:`ResidualDynamics` (``B (nx, ng)`` or ``None`` for the nominal
    problem) and, for a non-uniform time grid in embedded mode, :class:`TimeStep`."""
    if mode not in ("embedded", "external"):
        raise ValueError(f"linearization must be 'embedded' or 'external', got {mode!r}")
    _check_ocp(ocp)
    nominal = nominal_model(ocp)
    if mode == "embedded" and nominal.F is None:
        raise UnsupportedOcpError(
            f"linearization='embedded' needs a model acados' ERK or DISCRETE dynamics can "
            f"express in CasADi; integrator_type {nominal.integrator} is implicit: use "
            f"linearization='external'")
    ts = nominal.time_steps
    uniform = bool(np.allclose(ts, ts[0], rtol=0, atol=1e-14))
    step = TimeStep(ts) if not uniform and mode == "embedded" else None
    nx, nu = int(ocp.model.x.shape[0]), int(ocp.model.u.shape[0])
    check_exact_hessian(ocp, mode)
    exact = mode == "embedded" and B is not None and wants_dynamics_hessian(ocp)
    dyn = (ExactResidualDynamics if exact else ResidualDynamics)(
        model, B, mode, nominal, horizon(ocp), nx, nu, step)
    return nominal, [dyn] + ([step] if step is not None else [])


def parametric_ocp(ocp, terms: Sequence[Term]) -> tuple[Any, StageLayout]:
    """A copy of ``ocp`` transformed by every term in order (their parameter blocks after
    the user's ``p``), and the finished :class:`StageLayout`; ``ocp`` is not modified."""
    new = copy.deepcopy(ocp)
    model = new.model
    p_user = model.p if not _empty(model.p) else None
    np_user = 0 if p_user is None else int(p_user.shape[0])
    pv = np.asarray(ocp.parameter_values, dtype=float).ravel()
    if np_user and pv.size not in (0, np_user):
        raise ShapeError(f"ocp.parameter_values: expected {np_user} entries, got {pv.size}")
    builder = ParameterBuilder(model.x, np_user)
    for t in terms:
        t.transform(new, builder)
    layout = builder.layout()
    for t in terms:
        t.bind(layout)
    syms = ([p_user] if p_user is not None else []) + builder.symbols()
    model.p = ca.vertcat(*syms) if syms else []
    new.solver_options.nlp_solver_type = "SQP_RTI"
    defaults = np.zeros(layout.np_total)
    if np_user and pv.size:
        defaults[:np_user] = pv
    new.parameter_values = defaults
    new.dims.np = layout.np_total
    return new, layout


def parameter_layout(layout: StageLayout, mode: Linearization, nx: int, nu: int,
                     ng: int) -> ParameterLayout:
    """The :class:`ParameterLayout` view of the built-in blocks of ``layout``."""
    b = layout.blocks
    return ParameterLayout(mode=mode, nx=nx, nu=nu, ng=ng, np_user=layout.np_user,
                           np_total=layout.np_total,
                           **{k: b[k] for k in ("g", "G", "zhat", "A", "B", "c", "dt") if k in b})


def transform_ocp(ocp, B: np.ndarray | None, ng: int, mode: Linearization):
    """Return ``(parametric_ocp, layout, nominal)`` with the built-in terms only; ``ocp``
    itself is not modified.

    ``B`` is the ``(nx, ng)`` map of the residual onto the state, ``None`` (with ``ng=0``)
    for the nominal problem.
    """
    nominal, terms = dynamics_terms(ocp, B if ng else None, mode)
    new, layout = parametric_ocp(ocp, terms)
    nx, nu = int(ocp.model.x.shape[0]), int(ocp.model.u.shape[0])
    return new, parameter_layout(layout, mode, nx, nu, ng), nominal
