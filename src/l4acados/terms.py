r"""Terms: what is computed outside acados and enters its OCP as stage parameters.

A term owns parameter blocks appended after the user's parameters ``p``, the model inputs
of the rows it covers, and the packing of its linearization into those blocks;
:func:`l4acados.transform.parametric_ocp` applies a list of terms to a nominal OCP, and the
engine (:mod:`l4acados.controllers.engine`) evaluates every model once per SQP iteration
on the stacked rows of its terms and calls ``term.pack(P, X, U, inputs, evaluation)`` with
``P (n, N+1, np_total)``.

Learned terms are affine in their input :math:`z` at the linearization point :math:`\hat z`,
:math:`\ell(z) \approx \hat\ell + \hat L (z - \hat z)`, so the QP acados builds has the value
and the Jacobian of the same function written in CasADi. With ``hessian_approx="EXACT"``
the dynamics residual adds its second-order term (:class:`ExactResidualDynamics`).

The built-in terms live here: :class:`ResidualDynamics`, :class:`ExactResidualDynamics`,
:class:`TimeStep`; the learned cost and constraint terms in :mod:`l4acados.learned`.
This is the transformation's layer (below the controllers): nothing here touches acados
or the disk.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from l4acados.errors import UnsupportedOcpError
from l4acados.models.base import ResidualEvaluation, ResidualModel

__all__ = ["ExactResidualDynamics", "ParameterBuilder", "ResidualDynamics", "StageLayout",
           "Term", "TimeStep", "check_exact_hessian", "check_terms", "split_rows",
           "wants_dynamics_hessian"]


@dataclass(frozen=True)
class StageLayout:
    """Offsets of every parameter block in a stage's parameter vector ``p (np_total,)``."""

    np_user: int
    np_total: int
    blocks: dict[str, slice] = field(default_factory=dict)

    @property
    def user(self) -> slice:
        """The user's own parameters ``p[:np_user]``."""
        return slice(0, self.np_user)

    def __getitem__(self, name: str) -> slice:
        try:
            return self.blocks[name]
        except KeyError:
            raise KeyError(f"no parameter block {name!r}; blocks: {sorted(self.blocks)}") from None


class ParameterBuilder:
    """Build-time allocator of parameter blocks after the user's ``np_user`` parameters.

    ``add(name, size)`` returns a CasADi symbol ``(size, 1)`` of the class of ``like`` (SX
    or MX, as ``ocp.model.x``); :meth:`layout` gives the finished :class:`StageLayout` and
    :meth:`symbols` the blocks in order (to be appended to the user's ``p``).
    """

    def __init__(self, like: Any, np_user: int):
        self._cls = ca.MX if isinstance(like, ca.MX) else ca.SX
        self.np_user = int(np_user)
        self._off = self.np_user
        self._blocks: dict[str, slice] = {}
        self._syms: list[Any] = []

    def add(self, name: str, size: int) -> Any:
        """A new block ``name`` of ``size`` entries: its CasADi symbol ``(size, 1)``."""
        if name in self._blocks:
            raise ValueError(f"parameter block {name!r} allocated twice: expected unique names")
        if int(size) < 0:
            raise ValueError(f"parameter block {name!r}: expected size >= 0, got {size}")
        self._blocks[name] = slice(self._off, self._off + int(size))
        self._off += int(size)
        s = self._cls.sym(f"l4a_{name}", int(size))
        self._syms.append(s)
        return s

    def symbols(self) -> list[Any]:
        """The blocks' symbols in allocation order (appended to the user's ``p``)."""
        return list(self._syms)

    def layout(self) -> StageLayout:
        """The finished :class:`StageLayout` (``np_total`` and a slice per block)."""
        return StageLayout(self.np_user, self._off, dict(self._blocks))


class Term(abc.ABC):
    """Something computed outside acados whose linearization enters as stage parameters.

    The protocol is described in the module docstring; the engine
    (:mod:`l4acados.controllers.engine`) calls ``transform`` and ``bind`` once, and per
    SQP iteration ``inputs``, one ``model.evaluate`` per distinct model and ``pack``.

    Attributes: ``model`` (a :class:`ResidualModel` the engine evaluates, or ``None``; a
    model object shared by several terms is called once on all their rows) and ``stages``
    (the stages ``0..N`` whose parameters the term writes).
    """

    model: ResidualModel | None = None
    stages: tuple[int, ...] = ()
    #: optional (engine): the term's blocks never change; packed once, at construction
    constant: bool = False
    #: optional (engine): the inputs are the rows ``z = [x_k, u_k]`` of stages
    #: ``k < N`` (instance-major, ``(n·N, nz)``): the engine hands its own copy of the
    #: iterate instead of calling :meth:`inputs`
    uses_stage_iterate: bool = False

    def needs_covariance(self) -> bool:
        """Whether the engine asks the model for its predictive covariance."""
        return False

    def needs_hessian(self) -> bool:
        """Whether the engine asks the model for its Hessian (``hessian_approx="EXACT"``)."""
        return False

    @abc.abstractmethod
    def transform(self, ocp: Any, builder: ParameterBuilder) -> None:
        """Build time: modify the (already copied) OCP's expressions, allocating the
        term's parameter blocks through ``builder``; typed errors on bad input."""

    def bind(self, layout: StageLayout) -> None:
        """After every term transformed: take the term's slices from ``layout``."""
        return None

    def inputs(self, X: np.ndarray, U: np.ndarray) -> np.ndarray | None:
        """Model inputs ``(M, d)`` of the rows this term covers, instance-major (row
        ``i·len(stages) + j`` for stage ``stages[j]`` of instance ``i``), from
        ``X (n, N+1, nx)`` and ``U (n, N, nu)``; ``None`` for a term without a model."""
        return None

    @abc.abstractmethod
    def pack(self, P: np.ndarray, X: np.ndarray, U: np.ndarray, inputs: np.ndarray | None,
             evaluation: ResidualEvaluation | None) -> None:
        """Write the term's blocks into ``P (n, N+1, np_total)`` in place, from the model's
        ``evaluation`` of ``inputs`` (value ``(M, m)``, jacobian ``(M, m, d)``)."""


def check_terms(terms: Sequence[Term], N: int) -> tuple[Term, ...]:
    """``terms`` as a tuple of :class:`Term` objects with models (or ``None``) and stages in
    ``[0, N]`` (``TypeError`` / ``ValueError`` naming the first that is not)."""
    out = tuple(terms)
    for t in out:
        if not isinstance(t, Term):
            raise TypeError(f"terms: expected l4acados Term objects, got {type(t).__name__}")
        if t.model is not None and not isinstance(t.model, ResidualModel):
            raise TypeError(f"term {type(t).__name__}: model expected a ResidualModel or None, "
                            f"got {type(t.model).__name__}")
        bad = [k for k in t.stages if not 0 <= int(k) <= N]
        if bad:
            raise ValueError(f"term {type(t).__name__}: stages expected in [0, N] = [0, {N}], "
                             f"got {bad}")
    return out


def split_rows(counts: Sequence[int]) -> list[slice]:
    """Consecutive row slices of the given sizes (to split one stacked evaluation)."""
    out, o = [], 0
    for c in counts:
        out.append(slice(o, o + int(c)))
        o += int(c)
    return out


class TimeStep(Term):
    """Non-uniform step lengths ``dt_k`` as the parameter block ``dt (1)`` of stages
    ``k < N`` (no model; packed once)."""

    constant = True

    def __init__(self, time_steps: np.ndarray):
        self.time_steps = np.asarray(time_steps, dtype=float).ravel()
        self.stages = tuple(range(self.time_steps.size))
        self._sym: Any = None
        self._slice: slice | None = None

    def symbol(self, builder: ParameterBuilder) -> Any:
        """The ``dt`` symbol, allocated on first use (the dynamics term needs it)."""
        if self._sym is None:
            self._sym = builder.add("dt", 1)
        return self._sym

    def transform(self, ocp: Any, builder: ParameterBuilder) -> None:
        self.symbol(builder)

    def bind(self, layout: StageLayout) -> None:
        self._slice = layout["dt"]

    def pack(self, P, X, U, inputs, evaluation) -> None:
        P[:, : self.time_steps.size, self._slice] = self.time_steps[:, None]


class ResidualDynamics(Term):
    r"""The dynamics :math:`x^+ = F(x, u) + B_d\, g(z)`, :math:`z = [x; u]`, stages ``k < N``.

    ``"embedded"``: the nominal :math:`F` in CasADi (the OCP's integration scheme) plus the
    residual's linearization :math:`B_d (\hat g + \hat G (z - \hat z))`, blocks
    ``g (ng)``, ``G (ng·nz, row-major)``, ``zhat (nz)`` (none without a model).
    ``"external"``: :math:`x^+ = \hat A x + \hat B u + \hat c`, blocks ``A (nx·nx)``,
    ``B (nx·nu)``, ``c (nx)`` row-major, with the nominal sensitivities ``F, ∂F/∂z`` from
    ``sensitivities(Z, P_user) -> (F (M, nx), J (M, nx, nz))`` (set by the engine) and
    :math:`\hat c = F + B_d \hat g - [\hat A\ \hat B]\, \hat z` (Eq. 11).
    """

    uses_stage_iterate = True

    def __init__(self, model: ResidualModel | None, B: np.ndarray | None, mode: str,
                 nominal: Any, N: int, nx: int, nu: int, time_step: TimeStep | None = None):
        self.model, self.B, self.mode, self.nominal = model, B, mode, nominal
        self.N, self.nx, self.nu, self.nz = N, nx, nu, nx + nu
        self.ng = 0 if B is None else int(B.shape[1])
        self.output_dim, self.input_dim = self.ng, self.nz  # what the engine checks
        self.stages = tuple(range(N))
        self.time_step = time_step
        self.sensitivities: Any = None
        self.time_nominal = 0.0  #: s, accumulated in the external-mode sensitivities
        self._P: np.ndarray | None = None
        self._views: tuple = ()
        self._n = 0
        self._external = mode == "external"

    def transform(self, ocp: Any, builder: ParameterBuilder) -> None:
        model, nx, nu, nz, ng = ocp.model, self.nx, self.nu, self.nz, self.ng
        x, u = model.x, model.u
        if self.mode == "embedded":
            p_user = model.p if builder.np_user else (
                ca.MX if isinstance(x, ca.MX) else ca.SX).sym("p_empty", 0)
            if ng:
                g, G, zhat = (builder.add("g", ng), builder.add("G", ng * nz),
                              builder.add("zhat", nz))
            dt = (self.time_step.symbol(builder) if self.time_step is not None
                  else float(self.nominal.time_steps[0]))
            dyn = self.nominal.F(x, u, p_user, dt)
            if ng:
                Gm = ca.reshape(G, nz, ng).T
                dyn = dyn + ca.mtimes(ca.DM(self.B), g + ca.mtimes(Gm, ca.vertcat(x, u) - zhat))
        else:
            A, Bu, c = builder.add("A", nx * nx), builder.add("B", nx * nu), builder.add("c", nx)
            dyn = (ca.mtimes(ca.reshape(A, nx, nx).T, x) + ca.mtimes(ca.reshape(Bu, nu, nx).T, u)
                   + c)
        model.disc_dyn_expr = dyn
        for attr in ("f_expl_expr", "f_impl_expr", "xdot"):
            if hasattr(model, attr):
                setattr(model, attr, None)
        ocp.solver_options.integrator_type = "DISCRETE"

    def bind(self, layout: StageLayout) -> None:
        self.layout = layout
        if self.mode == "embedded":
            self._blocks = tuple(layout.blocks.get(k) for k in ("g", "G", "zhat"))
        else:
            self._blocks = (layout["A"], layout["B"], layout["c"])

    def _make_views(self, P: np.ndarray) -> None:
        n, N, nx, nz, ng = P.shape[0], self.N, self.nx, self.nz, self.ng
        Pk = P[:, :N]
        a, b, c = self._blocks
        if self.mode == "external":
            self._views = (Pk[..., a].reshape(n, N, nx, nx),
                           Pk[..., b].reshape(n, N, nx, nz - nx), Pk[..., c])
        else:  # (n, N, ·): one instance's arrays go in by broadcasting, without a reshape
            self._views = (Pk[..., a], Pk[..., b].reshape(n, N, ng, nz), Pk[..., c]) if ng else ()
        self._P, self._n = P, n

    def pack(self, P, X, U, inputs, evaluation) -> None:
        if P is not self._P:
            self._make_views(P)
        if self._external:
            self.pack_external(P, inputs, evaluation)
        elif evaluation is not None:  # embedded: three strided copies into the views
            g, G, zhat = self._views
            v, J = evaluation.value, evaluation.jacobian
            if self._n == 1:
                g[...] = v
                G[...] = 0.0 if J is None else J
                zhat[...] = inputs
            else:
                g[...] = v.reshape(g.shape)
                G[...] = 0.0 if J is None else J.reshape(G.shape)
                zhat[...] = inputs.reshape(zhat.shape)

    def pack_one(self, P: np.ndarray) -> Any:
        """Embedded mode, one instance: :meth:`pack` of an evaluation into ``P (1, N+1,
        np_total)`` as a call ``(Z, value, jacobian)`` on views made once; ``None`` in
        external mode or without a model."""
        if self._external or not self.ng:
            return None
        if P is not self._P:
            self._make_views(P)
        g, G, zhat = self._views

        def pack(Z: np.ndarray, v: np.ndarray, J: np.ndarray | None) -> None:
            g[...] = v
            G[...] = 0.0 if J is None else J
            zhat[...] = Z

        return pack

    def pack_external(self, P, Z, evaluation) -> None:
        n, N, nx = P.shape[0], self.N, self.nx
        t0 = time.perf_counter()
        F, J = self.sensitivities(Z, P[:, :N, self.layout.user].reshape(n * N, self.layout.np_user))
        self.time_nominal += time.perf_counter() - t0
        if evaluation is not None:
            F = F + evaluation.value @ self.B.T
            if evaluation.jacobian is not None:
                J = J + np.einsum("ij,njk->nik", self.B, evaluation.jacobian)
        c = F - np.einsum("nij,nj->ni", J, Z)
        A, Bu, cv = self._views
        A[...] = J[:, :, :nx].reshape(n, N, nx, nx)
        Bu[...] = J[:, :, nx:].reshape(n, N, nx, self.nu)
        cv[...] = c.reshape(n, N, nx)


# ------------------------------------------------ hessian_approx="EXACT"
def wants_dynamics_hessian(ocp: Any) -> bool:
    """Whether acados forms an exact Hessian with the dynamics' curvature for ``ocp``:
    ``hessian_approx == "EXACT"`` and ``exact_hess_dyn`` not 0."""
    so = ocp.solver_options
    return so.hessian_approx == "EXACT" and int(getattr(so, "exact_hess_dyn", 1)) != 0


def check_exact_hessian(ocp: Any, mode: str) -> None:
    """Refuse what EXACT mode does not cover (before anything is built).

    Also refused: a ``CONVEX_OVER_NONLINEAR`` cost with ``hessian_approx="EXACT"``. acados'
    Python interface then requires ``exact_hess_cost = 0``, which its C cost module does not
    accept ("field exact_hess not available in ocp_nlp_cost_conl_opts_set"), and acados ends
    the process (PyPI build and v0.6.0): a typed error instead of a lost process."""
    if ocp.solver_options.hessian_approx == "EXACT":
        for suffix, where in (("_0", "initial"), ("", "path"), ("_e", "terminal")):
            if getattr(ocp.cost, f"cost_type{suffix}", None) == "CONVEX_OVER_NONLINEAR":
                raise UnsupportedOcpError(
                    f"cost_type{suffix} = 'CONVEX_OVER_NONLINEAR' ({where} cost) with "
                    "hessian_approx='EXACT': acados rejects its own exact_hess_cost option "
                    "for this cost type and ends the process; expected "
                    "hessian_approx='GAUSS_NEWTON' (acados' Hessian of this cost is the "
                    "generalized Gauss-Newton one in either case) or another cost type")
    if mode == "external" and wants_dynamics_hessian(ocp):
        raise UnsupportedOcpError(
            "hessian_approx='EXACT' with linearization='external' is not covered for the "
            "dynamics' curvature: the affine dynamics A x + B u + c carry neither the nominal "
            "integrator's second-order sensitivities nor the residual's Hessian (learned cost "
            "and constraint terms are covered); expected linearization='embedded', "
            "hessian_approx='GAUSS_NEWTON' or solver_options.exact_hess_dyn = 0 (acados then "
            "drops the dynamics' curvature, the terms' curvature stays)")


class ExactResidualDynamics(ResidualDynamics):
    r""":class:`ResidualDynamics` (embedded, with a model) with the residual's curvature in
    acados' Lagrangian Hessian (``hessian_approx="EXACT"``).

    The embedded linearization is affine in the residual, so its Hessian misses
    :math:`\sum_i (B_d^\top \pi)_i \nabla^2 g_i`. This term adds the second-order Taylor
    term per output, :math:`\Delta z = z - \hat z`,

    .. math:: x^+ = F(x, u) + B_d\Big(\hat g + \hat G\,\Delta z
       + \tfrac12 \big[\Delta z^\top \hat H_i\, \Delta z\big]_{i=1}^{n_g}\Big),

    block ``H (ng·nz·nz)`` per stage ``k < N``, :math:`\hat H_i = \nabla^2 g_i(\hat z)`
    row-major (``evaluate(..., hessian=True)``, ``(N, ng, nz, nz)``). At :math:`\Delta z = 0`
    value and Jacobian are unchanged, and the Hessian acados forms from its multipliers
    :math:`\pi` is :math:`\nabla^2 (\pi^\top F) + \sum_i (B_d^\top \pi)_i \hat H_i`, that of
    the same residual written in CasADi; ``regularize_method`` and ``exact_hess_dyn`` act
    as in acados (why parameters and not acados' custom-Hessian hooks: the docs, *Concepts*).
    """

    def needs_hessian(self) -> bool:
        return self.model is not None

    def transform(self, ocp: Any, builder: ParameterBuilder) -> None:
        super().transform(ocp, builder)
        ng, nz = self.ng, self.nz
        names = list(builder.layout().blocks)
        zhat = builder.symbols()[names.index("zhat")]
        H = builder.add("H", ng * nz * nz)
        dz = ca.vertcat(ocp.model.x, ocp.model.u) - zhat
        quad = [0.5 * ca.bilin(ca.reshape(H[i * nz * nz:(i + 1) * nz * nz], nz, nz).T, dz, dz)
                for i in range(ng)]
        ocp.model.disc_dyn_expr = ocp.model.disc_dyn_expr + ca.mtimes(ca.DM(self.B),
                                                                      ca.vertcat(*quad))

    def bind(self, layout: StageLayout) -> None:
        super().bind(layout)
        self._h_slice = layout["H"]

    def pack(self, P, X, U, inputs, evaluation) -> None:
        super().pack(P, X, U, inputs, evaluation)
        if evaluation is not None:
            P[:, : self.N, self._h_slice] = evaluation.hessian.reshape(P.shape[0], self.N, -1)
