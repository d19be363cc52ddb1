r"""The nominal model's sensitivities outside acados (``linearization="external"``).

In external mode the dynamics term (:class:`~l4acados.terms.ResidualDynamics`)
writes :math:`x^+ = \hat A x + \hat B u + \hat c` from the nominal step :math:`F(z_k, p_k)`
and its Jacobian :math:`\partial F / \partial z` at every row of the stacked iterate. This
module makes the function that gives them,
``sens(Z (M, nz), P (M, np_user)) -> (F (M, nx), J (M, nx, nz))``, rows stage-major per
instance (stage ``k = row mod N``):

- ``"casadi"``: the OCP's ERK (or DISCRETE) step as one CasADi function with its Jacobian,
  mapped over all ``M`` rows (one call);
- ``"integrator"``: one acados ``AcadosSim`` with forward sensitivities per distinct step
  length (built through :mod:`l4acados.build`), called per row, as in the paper.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from l4acados._acados import acados_template
from l4acados.build import BuildInfo, build_sim_solver
from l4acados.errors import SolverError, UnsupportedOcpError
from l4acados.transform import NominalModel

__all__ = ["Sensitivities", "nominal_sensitivities"]

#: ``(Z (M, nz), P_user (M, np_user)) -> (F (M, nx), ∂F/∂z (M, nx, nz))``
Sensitivities = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def nominal_sensitivities(nominal: NominalModel, ocp: Any, np_user: int, how: str, *,
                          use_cython: bool | None, cache_dir, isolate: bool
                          ) -> tuple[Sensitivities, list[Any], list[BuildInfo]]:
    """The sensitivities of the module docstring for the nominal ``ocp`` (``how``:
    ``"casadi"`` or ``"integrator"``; DISCRETE models always use CasADi); also the
    integrators built and their build records. A failed integrator call raises
    :class:`SolverError`, or with ``isolate`` gives NaN rows (that instance's failure)."""
    N, nx = nominal.time_steps.size, int(nominal.x.shape[0])
    nz = nx + int(nominal.u.shape[0])
    if how == "casadi" and nominal.F is None:
        raise UnsupportedOcpError(
            f"nominal_sensitivities='casadi' needs an ERK or DISCRETE model, got "
            f"integrator_type {nominal.integrator}: use 'integrator'")
    if nominal.integrator == "DISCRETE" or how == "casadi":
        x, u, p = nominal.x, nominal.u, nominal.p
        dt = (ca.MX if isinstance(x, ca.MX) else ca.SX).sym("dt", 1)
        Fx = nominal.F(x, u, p, dt)
        f = ca.Function("F_jac", [x, u, p, dt], [Fx, ca.jacobian(Fx, ca.vertcat(x, u))])
        maps: dict[int, Any] = {}
        ts = nominal.time_steps

        def casadi_sens(Z, P):
            M = Z.shape[0]
            fm = maps.get(M)
            if fm is None:
                fm = maps[M] = f.map(M)
            F, J = fm(Z[:, :nx].T, Z[:, nx:].T, P.T, np.tile(ts, M // N)[None, :])
            return np.asarray(F).T, np.asarray(J).reshape(nx, M, nz).transpose(1, 0, 2)

        return casadi_sens, [], []
    at = acados_template()
    steps = np.unique(nominal.time_steps)
    built, infos = [], []
    for T in steps:
        sim = at.AcadosSim()
        sim.model = at.AcadosModel()
        sim.model.name = f"{ocp.model.name}_nominal"
        for attr in ("x", "u", "p", "xdot", "z", "f_expl_expr", "f_impl_expr"):
            setattr(sim.model, attr, getattr(ocp.model, attr))
        for k, v in (("T", float(T)), ("integrator_type", nominal.integrator),
                     ("num_stages", nominal.num_stages), ("num_steps", nominal.num_steps),
                     ("newton_iter", ocp.solver_options.sim_method_newton_iter),
                     ("sens_forw", True), ("sens_adj", False), ("sens_hess", False),
                     ("sens_algebraic", False)):
            setattr(sim.solver_options, k, v)
        if np_user:
            sim.parameter_values = np.zeros(np_user)
        solver, info = build_sim_solver(sim, use_cython=use_cython, cache_dir=cache_dir)
        built.append(solver)
        infos.append(info)
    index = {float(T): i for i, T in enumerate(steps)}
    sims = [built[index[float(T)]] for T in nominal.time_steps]

    def integrator_sens(Z, P):
        M = Z.shape[0]
        F, J = np.empty((M, nx)), np.empty((M, nx, nz))
        for r in range(M):
            k = r % N
            sim = sims[k]
            sim.set("x", Z[r, :nx])
            sim.set("u", Z[r, nx:])
            if np_user:
                sim.set("p", P[r])
            status = sim.solve()
            if status != 0:
                if not isolate:
                    raise SolverError(status, where=f"integrator at stage {k}")
                F[r] = J[r] = np.nan  # a failed linearization of that instance
                continue
            F[r] = sim.get("x")
            J[r] = sim.get("S_forw")
        return F, J

    return integrator_sens, built, infos
