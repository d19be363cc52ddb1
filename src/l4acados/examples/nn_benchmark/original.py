r"""A replica of the paper's original controller loop, to measure what l4acados gains over it.

The original implementation (paper, Sec. III-A) hands acados the affine dynamics

.. math:: x_{k+1} = \hat A_k x_k + \hat B_k u_k + \hat c_k,\qquad
   \hat c_k = F(\hat x_k, \hat u_k) + B_d g(\hat z_k) - \hat A_k \hat x_k - \hat B_k \hat u_k,

as stage parameters, like ``linearization="external"``, but assembles them in a Python loop
over the stages through the ctypes interfaces of ``AcadosOcpSolver`` and
``AcadosSimSolver``. Per stage ``k`` of one RTI preparation:

1. ``ocp.get(k, "x")``, ``ocp.get(k, "u")``, stack ``ẑ_k``;
2. (after one batched residual-model call for all stages)
   ``sim.set("x")``, ``sim.set("u")``, ``sim.solve()``, ``sim.get("x")``, ``sim.get("Sx")``,
   ``sim.get("Su")``: the nominal ``F(ẑ_k)`` and its sensitivities;
3. ``Â_k = S_x + B_d ∂g/∂x``, ``B̂_k = S_u + B_d ∂g/∂u``, ``ĉ_k`` as above, stacked with
   ``np.hstack`` into the parameter vector and sent with ``ocp.set(k, "p")``.

That is 9 Python→C calls and a handful of small numpy operations per stage, the
≈45–50 µs per stage the paper's profile shows. This module is benchmark code written from
that description; it is not part of the library API.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from l4acados import acados_template
from l4acados._compat import horizon
from l4acados.build import build_ocp_solver, build_sim_solver
from l4acados.errors import SolverError
from l4acados.models.base import ResidualModel
from l4acados.transform import transform_ocp

__all__ = ["OriginalLoopMPC"]


class OriginalLoopMPC:
    """Per-stage RTI loop over ctypes acados solvers (the paper's original controller).

    ``ocp`` is the nominal OCP with an ERK integrator, ``B`` the ``(nx, ng)`` residual map,
    ``residual_model`` the batched residual. ``preparation()`` / ``feedback()`` as in
    :class:`~l4acados.controllers.residual_learning_mpc.ResidualLearningMPC`.
    """

    def __init__(self, ocp: Any, B: np.ndarray, residual_model: ResidualModel, *,
                 cache_dir: str | os.PathLike | None = None):
        at = acados_template()
        self.N = horizon(ocp)
        self.nx = int(ocp.model.x.shape[0])
        self.nu = int(ocp.model.u.shape[0])
        self.B = np.asarray(B, dtype=float)
        self.residual_model = residual_model
        new_ocp, self.layout, nominal = transform_ocp(ocp, self.B, self.B.shape[1], "external")
        new_ocp.model.name = f"{ocp.model.name}_orig"
        self.solver, self.build_info = build_ocp_solver(new_ocp, use_cython=False,
                                                        cache_dir=cache_dir)
        if ocp.solver_options.integrator_type != "ERK":
            raise ValueError(f"the replica needs an ERK nominal OCP, got "
                             f"{ocp.solver_options.integrator_type!r}")
        sim = at.AcadosSim()
        m = at.AcadosModel()
        m.name = f"{ocp.model.name}_orig_sim"
        for attr in ("x", "u", "xdot", "f_expl_expr", "f_impl_expr"):
            setattr(m, attr, getattr(ocp.model, attr))
        sim.model = m
        so = sim.solver_options
        so.T = float(nominal.time_steps[0])
        so.integrator_type = "ERK"
        so.num_stages = nominal.num_stages
        so.num_steps = nominal.num_steps
        so.sens_forw = True
        so.sens_adj = False
        so.sens_hess = False
        so.sens_algebraic = False
        self.sim, self.sim_build_info = build_sim_solver(sim, use_cython=False,
                                                         cache_dir=cache_dir)
        N, nx, nu = self.N, self.nx, self.nu
        self.x_hat = np.zeros((N + 1, nx))
        self.u_hat = np.zeros((N, nu))
        self.z_hat = np.zeros((N, nx + nu))
        self.p_hat = np.zeros((N + 1, self.layout.np_total))
        #: seconds spent in the residual model / in acados' ``solve`` (both phases) during
        #: the last preparation + feedback (the rest is the loop's glue and the integrator)
        self.time_model = 0.0
        self.time_acados = 0.0

    def preparation(self) -> None:
        solver, sim, N, nx, B = self.solver, self.sim, self.N, self.nx, self.B
        solver.options_set("rti_phase", 1)
        for k in range(N):
            self.x_hat[k, :] = solver.get(k, "x")
            self.u_hat[k, :] = solver.get(k, "u")
            self.z_hat[k, :] = np.hstack((self.x_hat[k, :], self.u_hat[k, :]))
        self.x_hat[N, :] = solver.get(N, "x")
        t0 = time.perf_counter()
        g, G = self.residual_model.value_and_jacobian(self.z_hat)
        self.time_model = time.perf_counter() - t0
        for k in range(N):
            sim.set("x", self.x_hat[k, :])
            sim.set("u", self.u_hat[k, :])
            status = sim.solve()
            if status != 0:
                raise SolverError(status, where=f"integrator at stage {k}")
            F = sim.get("x")
            A = sim.get("Sx") + B @ G[k, :, :nx]
            Bu = sim.get("Su") + B @ G[k, :, nx:]
            c = F + B @ g[k, :] - A @ self.x_hat[k, :] - Bu @ self.u_hat[k, :]
            self.p_hat[k, :] = np.hstack((A.reshape(-1), Bu.reshape(-1), c))
            solver.set(k, "p", self.p_hat[k, :])
        self.p_hat[N, :] = self.p_hat[N - 1, :]  # unused by the terminal stage
        solver.set(N, "p", self.p_hat[N, :])
        t0 = time.perf_counter()
        status = solver.solve()
        self.time_acados = time.perf_counter() - t0
        if status not in (0, 5):
            raise SolverError(status, where="preparation")

    def feedback(self) -> int:
        self.solver.options_set("rti_phase", 2)
        t0 = time.perf_counter()
        status = int(self.solver.solve())
        self.time_acados += time.perf_counter() - t0
        if status != 0:
            raise SolverError(status, where="feedback")
        return status
