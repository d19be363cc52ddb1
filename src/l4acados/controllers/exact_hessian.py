r"""``hessian_approx="EXACT"``: the dynamics residual's curvature in acados' Lagrangian Hessian.

The embedded linearization (:class:`~l4acados.controllers.terms.ResidualDynamics`) gives
acados :math:`x^+ = F(x, u) + B_d\big(\hat g + \hat G\,\Delta z\big)`,
:math:`\Delta z = z - \hat z`, affine in the residual: its Hessian misses
:math:`\sum_i (B_d^\top \pi)_i \nabla^2 g_i`. :class:`ExactResidualDynamics` adds the
second-order Taylor term per output,

.. math:: x^+ = F(x, u) + B_d\Big(\hat g + \hat G\,\Delta z
   + \tfrac12 \big[\Delta z^\top \hat H_i\, \Delta z\big]_{i=1}^{n_g}\Big),

with the block ``H (ng·nz·nz)``, :math:`\hat H_i = \nabla^2 g_i(\hat z)` row-major
(``evaluate(..., hessian=True)`` of the model, ``(N, ng, nz, nz)``). At the linearization
point :math:`\Delta z = 0` value and Jacobian are unchanged and the Hessian acados forms
from its own multipliers :math:`\pi` is :math:`\nabla^2 (\pi^\top F) + \sum_i (B_d^\top
\pi)_i \hat H_i`, that of the same residual written in CasADi. acados' own options act as
in acados: ``regularize_method`` regularizes that Hessian; ``exact_hess_dyn = 0`` drops
the dynamics' curvature, so then no Hessian is requested from the model (nor the term
added); ``exact_hess_cost`` / ``exact_hess_constr`` concern terms this one does not touch.

Why parameters and not acados' custom-Hessian hooks: the term keeps acados' multipliers,
sign conventions and regularization in acados (nothing read back between the phases), and
acados' Python interface has custom Hessians only for EXTERNAL costs, not for DISCRETE
dynamics (a contracted :math:`\sum_i w_i \nabla^2 g_i` would have to go through the cost,
after reading :math:`\pi` back from the solver, and change the cost type of the user's
OCP). The price is ``ng nz^2`` parameters per stage and a quadratic form per output in
the generated Hessian code.

The external linearization (:math:`x^+ = \hat A x + \hat B u + \hat c`) would need the
nominal integrator's second-order sensitivities as parameters as well; it is refused
with ``hessian_approx="EXACT"`` unless ``exact_hess_dyn = 0`` (:func:`check_exact_hessian`),
where acados drops the dynamics' curvature and the learned cost and constraint terms
(:mod:`l4acados.learned`) keep theirs.
"""

from __future__ import annotations

from typing import Any

import casadi as ca

from l4acados.controllers.terms import ParameterBuilder, ResidualDynamics, StageLayout
from l4acados.errors import UnsupportedOcpError

__all__ = ["ExactResidualDynamics", "check_exact_hessian", "wants_dynamics_hessian"]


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
    """:class:`~l4acados.controllers.terms.ResidualDynamics` (embedded, with a model) plus
    the second-order term of the module docstring: block ``H (ng·nz·nz)`` per stage
    ``k < N``."""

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
