r"""A point mass passing a keep-out disc that the controller knows only from a GP.

State :math:`x = [p_x, p_y, v_x, v_y]`, input :math:`u = [a_x, a_y]`, exact double
integrator (:math:`\Delta t = 0.1` s), process noise :math:`w \sim \mathcal N(0, W)` in the
true system. The keep-out region is the disc :math:`\lVert p - c\rVert \ge r`; its signed
distance :math:`d(p) = \lVert p - c\rVert - r` is *not* in the OCP: a GP learns it from
noisy samples :math:`d(p_i) + \varepsilon_i`, and the OCP gets the learned row
:math:`\ell(p) = \mu(p) \ge 0` (:class:`~l4acados.learned.LearnedConstraint`, appended as
``h`` row 0, a model of the features :math:`p = S z`).

Shapes: ``ocp`` has ``nx = 4``, ``nu = 2``; samples ``P (n, 2)``, ``d (n,)``.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from l4acados._acados import acados_template

__all__ = ["CENTER", "DT", "GOAL", "K_FEEDBACK", "NOISE_W", "N", "RADIUS", "START",
           "initial_guess", "make_gp", "samples", "stage_cost", "true_distance",
           "point_mass_ocp"]

DT, N = 0.1, 20
CENTER, RADIUS = np.array([0.0, 0.1]), 0.6
START = np.array([-2.0, 0.0, 0.0, 0.0])
GOAL = np.array([2.0, 0.0, 0.0, 0.0])
Q_DIAG, R_DIAG = np.array([1.0, 1.0, 0.1, 0.1]), np.array([0.05, 0.05])
#: process noise of the true system (and of the covariance propagation)
NOISE_W = np.diag([2e-4, 2e-4, 1e-3, 1e-3])
#: ancillary feedback u = û + K (x − x̂) of the propagation (a PD law per axis)
K_FEEDBACK = np.hstack([-2.0 * np.eye(2), -2.5 * np.eye(2)])
SAMPLE_NOISE = 0.1  #: std of the noisy distance samples
SAMPLE_BOX = np.array([[-2.5, 2.5], [-1.5, 1.5]])


def true_distance(p: np.ndarray) -> np.ndarray:
    """Signed distance ``(...,)`` of positions ``p (..., 2)`` to the disc (negative inside)."""
    return np.linalg.norm(np.asarray(p) - CENTER, axis=-1) - RADIUS


def samples(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` uniform positions in the sample box and their noisy distances."""
    P = rng.uniform(SAMPLE_BOX[:, 0], SAMPLE_BOX[:, 1], (n, 2))
    return P, true_distance(P) + SAMPLE_NOISE * rng.standard_normal(n)


def make_gp(P: np.ndarray, d: np.ndarray) -> tuple[Any, Any]:
    """A single-output exact GP (float64, hand-set hyperparameters: RBF lengthscale 0.7,
    output scale 1, constant prior mean 0.8 "free", noise variance ``SAMPLE_NOISE²``)."""
    import gpytorch
    import torch

    class GP(gpytorch.models.ExactGP):
        def __init__(self, x, y, lik):
            super().__init__(x, y, lik)
            self.mean_module = gpytorch.means.ConstantMean()
            self.covar_module = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel())

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                             self.covar_module(x))

    lik = gpytorch.likelihoods.GaussianLikelihood().double()
    gp = GP(torch.from_numpy(P), torch.from_numpy(d), lik).double()
    gp.mean_module.constant.data.fill_(0.8)
    gp.covar_module.base_kernel.lengthscale = torch.tensor(0.7, dtype=torch.float64)
    gp.covar_module.outputscale = torch.tensor(1.0, dtype=torch.float64)
    lik.noise = torch.tensor(SAMPLE_NOISE**2, dtype=torch.float64)
    gp.eval()
    lik.eval()
    return gp, lik


def point_mass_ocp(name: str) -> Any:
    """The nominal OCP (no keep-out constraint), SQP-RTI, with its ``ZoroDescription``:
    process noise ``NOISE_W``, feedback ``K_FEEDBACK``, the learned row ``h_0`` (appended
    by the term) tightened (``idx_lh_t = [0]``)."""
    at = acados_template()
    ocp = at.AcadosOcp()
    m = at.AcadosModel()
    m.name = name
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    A = np.block([[np.eye(2), DT * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    B = np.vstack([0.5 * DT**2 * np.eye(2), DT * np.eye(2)])
    m.x, m.u = x, u
    m.disc_dyn_expr = ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)
    ocp.model = m
    ocp.dims.N = N
    ocp.cost.cost_type = ocp.cost.cost_type_e = "LINEAR_LS"
    ocp.cost.W = np.diag(np.concatenate([Q_DIAG, R_DIAG]))
    ocp.cost.W_e = 10.0 * np.diag(Q_DIAG)
    ocp.cost.Vx = np.vstack([np.eye(4), np.zeros((2, 4))])
    ocp.cost.Vu = np.vstack([np.zeros((4, 2)), np.eye(2)])
    ocp.cost.Vx_e = np.eye(4)
    ocp.cost.yref = np.concatenate([GOAL, np.zeros(2)])
    ocp.cost.yref_e = GOAL.copy()
    c = ocp.constraints
    c.idxbu, c.lbu, c.ubu = np.arange(2), -2.0 * np.ones(2), 2.0 * np.ones(2)
    c.x0 = START.copy()
    so = ocp.solver_options
    so.tf = N * DT
    so.integrator_type = "DISCRETE"
    so.nlp_solver_type = "SQP_RTI"
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.hessian_approx = "GAUSS_NEWTON"
    so.qp_solver_iter_max = 200
    z = at.ZoroDescription()
    z.W_mat = NOISE_W.copy()
    z.P0_mat = np.zeros((4, 4))
    z.fdbk_K_mat = K_FEEDBACK.copy()
    z.idx_lh_t = [0]  # the appended learned row: tightened by Σ (and σ² with tighten=True)
    ocp.zoro_description = z
    return ocp


def initial_guess() -> tuple[np.ndarray, np.ndarray]:
    """``X (N+1, 4)``, ``U (N, 2)``: an arc above the disc from ``START`` towards ``GOAL``
    (the problem is non-convex: the guess picks the side)."""
    s = np.linspace(0.0, 1.0, N + 1)
    X = np.zeros((N + 1, 4))
    X[:, 0] = START[0] + s * (GOAL[0] - START[0])
    X[:, 1] = 1.2 * np.sin(np.pi * s)
    return X, np.zeros((N, 2))


def stage_cost(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``(T,)``: :math:`\\Delta t\\,[(x-x_g)^\\top Q (x-x_g) + u^\\top R u]` of ``X (T, 4)``,
    ``U (T, 2)``."""
    e = X - GOAL
    return DT * ((e**2) @ Q_DIAG + (U**2) @ R_DIAG)
