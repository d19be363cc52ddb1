r"""Model predictive contouring control (MPCC) of the race car as an ``AcadosOcp``.

Stage cost (nonlinear least squares, paper Sec. IV-B, after Liniger et al. 2015, Eq. 13)

.. math::
   l(x, u) = \lVert y(x, u)\rVert^2_{Q},\qquad
   y = (e^c, e^l, \dot T, \dot\delta, \dot\theta, 1) \in \mathbb{R}^6,

zero terminal cost. :math:`Q` is block diagonal: :math:`q_c, q_l` on the contouring and
lag error, :math:`r_T, r_\delta` on the input rates, and on :math:`(\dot\theta, 1)`

.. math::
   Q_{\theta} = q_\theta \begin{pmatrix} 1 & -\bar v\\ -\bar v & \bar v^2 + \epsilon
   \end{pmatrix},\qquad
   (\dot\theta, 1)\, Q_\theta\, (\dot\theta, 1)^\top = q_\theta(\dot\theta - \bar v)^2
   + q_\theta\epsilon,

positive definite (:math:`\det Q_\theta = q_\theta^2\epsilon > 0`), so the cost is bounded
below by 0. With :math:`\bar v` above the car's top speed, the cross term
:math:`-2 q_\theta \bar v\,\dot\theta` is the MPCC progress reward and
:math:`q_\theta\dot\theta^2` its regularization. (acados minimises
:math:`\tfrac12 \lVert y\rVert^2_W`; we hand it :math:`W = 2Q`.)

Constraints: input bounds on :math:`\dot T, \dot\delta, \dot\theta`, state bounds on
:math:`T, \delta`, soft bounds :math:`|\alpha_f|, |\alpha_r| \le \alpha_{max}` on the slip
angles (the plan stays where the tires grip, as in Liniger et al.: without them the MPCC
plans drifts at large body slip), and the track constraint on the signed distance to the
centerline

.. math:: -r \le e^c(X, Y, \theta) \le r,\qquad r = w/2 - m_{\text{safe}},

(nonlinear, stages 0..N, soft with L1 + L2 slack penalties); the safety margin
:math:`m_{\text{safe}}` leaves room for model errors before the hard track limit
:math:`|e^c| \le w/2` (checked in simulation). For zoGPMPC both sides are tightened by
:math:`\gamma\sqrt{C\Sigma_k C^\top}`, :math:`C = \partial e^c/\partial x`.

Discretization: 30 Hz, :math:`N = 30` (a 1 s horizon), RK4 with ``num_steps`` substeps.
Solver: Gauss-Newton Hessian plus a Levenberg-Marquardt term :math:`\lambda I`
(``levenberg_marquardt``; full steps diverge without it), HPIPM with partial condensing;
SQP stops when all KKT residuals are below ``tol = 1e-4`` or after ``max_iter = 30``.
The car parameters that differ between the ground truth and the nominal model are the
acados parameters ``p`` (:data:`~l4acados.examples.race_car.model.PARAMETER_NAMES`).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from l4acados import acados_template
from l4acados.examples.race_car.model import (
    CarParameters,
    car_ode,
    slip_angles,
    true_parameters,
)
from l4acados.examples.race_car.track import Track

__all__ = ["MPCCConfig", "mpcc_ocp", "stage_cost", "cost_matrix", "zoro_description"]


@dataclass(frozen=True)
class MPCCConfig:
    """Horizon, weights and bounds of the MPCC problem."""

    N: int = 30  #: horizon (stages)
    dt: float = 1 / 30  #: sampling time [s]
    num_steps: int = 3  #: RK4 steps per stage (the tire dynamics are fast at low speed)
    q_c: float = 1.0  #: contouring error weight [1/m^2]
    q_l: float = 100.0  #: lag error weight [1/m^2]
    r_dT: float = 1e-3  #: drive-rate weight [s^2]
    r_ddelta: float = 1e-2  #: steering-rate weight [s^2/rad^2]
    q_theta: float = 0.1  #: progress weight [s^2/m^2]
    v_ref: float = 5.0  #: progress reference speed v̄ (above the top speed) [m/s]
    eps_theta: float = 1e-2  #: makes Q_θ definite [m^2/s^2]
    safety_margin: float = 0.04  #: controller's track bound is w/2 - this [m]
    #: bound on the slip angles |α_f|, |α_r| [rad]: keeps the plan in the tires' identified,
    #: gripping range (no drifting; Liniger et al. 2015 bound the tires likewise)
    alpha_max: float = 0.3
    slack_l1: float = 50.0  #: L1 penalty of the track-constraint slack [1/m]
    slack_l2: float = 1000.0  #: L2 penalty [1/m^2]
    T_bounds: tuple[float, float] = (-0.1, 1.0)  #: drive command (duty cycle; -0.1: brake)
    delta_max: float = 0.35  #: [rad]
    dT_max: float = 10.0  #: [1/s]
    ddelta_max: float = 4.0  #: [rad/s]
    dtheta_max: float = 5.0  #: [m/s]
    tol: float = 1e-4  #: SQP tolerance on all KKT residuals
    max_iter: int = 30  #: SQP iterations
    #: Hessian regularization λ I of the full-step (RTI) iterations: without it the
    #: Gauss-Newton steps overshoot in the uncosted states (heading, yaw rate) and diverge
    levenberg_marquardt: float = 1e-2

    @property
    def tf(self) -> float:
        return self.N * self.dt

    def track_bound(self, track: Track) -> float:
        """``r = w/2 - safety_margin`` [m]."""
        return 0.5 * track.width - self.safety_margin


def cost_matrix(cfg: MPCCConfig) -> np.ndarray:
    """``Q`` ``(6, 6)`` of the stage cost ``‖y‖²_Q`` (module docstring)."""
    Q = np.zeros((6, 6))
    Q[0, 0], Q[1, 1], Q[2, 2], Q[3, 3] = cfg.q_c, cfg.q_l, cfg.r_dT, cfg.r_ddelta
    v = cfg.v_ref
    Q[4:, 4:] = cfg.q_theta * np.array([[1.0, -v], [-v, v * v + cfg.eps_theta]])
    return Q


def stage_cost(track: Track, cfg: MPCCConfig, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``l(x_k, u_k)`` for states ``(n, 9)`` and inputs ``(n, 3)``: ``(n,)``."""
    x, u = np.atleast_2d(x), np.atleast_2d(u)
    ec, el = track.errors(x[:, :2], x[:, 8])
    y = np.column_stack([ec, el, u, np.ones(len(x))])
    return np.einsum("ni,ij,nj->n", y, cost_matrix(cfg), y)


def mpcc_ocp(track: Track, cfg: MPCCConfig = MPCCConfig(), *,
             params: CarParameters | None = None, nlp_solver_type: str = "SQP_RTI",
             name: str = "race_car"):
    """The MPCC ``AcadosOcp`` (module docstring); ``params`` fills ``parameter_values``
    (default: the ground truth). ``constraints.x0`` is a placeholder: set stage 0 per step."""
    at = acados_template()
    fixed = params or true_parameters()
    ocp = at.AcadosOcp()
    model = at.AcadosModel()
    model.name = name
    x = ca.SX.sym("x", 9)
    u = ca.SX.sym("u", 3)
    p = ca.SX.sym("p", 11)
    xdot = ca.SX.sym("xdot", 9)
    f = car_ode(x, u, p, fixed)
    model.x, model.u, model.p, model.xdot = x, u, p, xdot
    model.f_expl_expr = f
    model.f_impl_expr = xdot - f
    ec, el = track.casadi_errors(x[0], x[1], x[8])
    model.cost_y_expr = ca.vertcat(ec, el, u, 1.0)
    model.cost_y_expr_e = ca.vertcat(ec, el)
    alpha_f, alpha_r = slip_angles(x, fixed)
    model.con_h_expr = ca.vertcat(ec, alpha_f, alpha_r)
    model.con_h_expr_e = ec
    ocp.model = model
    ocp.dims.N = cfg.N
    ocp.parameter_values = fixed.vector()

    ocp.cost.cost_type = "NONLINEAR_LS"
    ocp.cost.cost_type_e = "NONLINEAR_LS"
    ocp.cost.W = 2.0 * cost_matrix(cfg)
    ocp.cost.yref = np.zeros(6)
    ocp.cost.W_e = np.zeros((2, 2))
    ocp.cost.yref_e = np.zeros(2)

    c = ocp.constraints
    c.x0 = np.zeros(9)
    c.idxbu = np.array([0, 1, 2])
    c.lbu = np.array([-cfg.dT_max, -cfg.ddelta_max, 0.0])
    c.ubu = np.array([cfg.dT_max, cfg.ddelta_max, cfg.dtheta_max])
    c.idxbx = np.array([6, 7])
    c.lbx = np.array([cfg.T_bounds[0], -cfg.delta_max])
    c.ubx = np.array([cfg.T_bounds[1], cfg.delta_max])
    c.idxbx_e = np.array([6, 7])
    c.lbx_e, c.ubx_e = c.lbx.copy(), c.ubx.copy()
    r, a = cfg.track_bound(track), cfg.alpha_max
    c.lh, c.uh = np.array([-r, -a, -a]), np.array([r, a, a])
    c.lh_e, c.uh_e = np.array([-r]), np.array([r])
    c.idxsh = np.array([0, 1, 2])
    c.idxsh_e = np.array([0])
    cost = ocp.cost
    cost.zl = cost.zu = np.full(3, cfg.slack_l1)
    cost.Zl = cost.Zu = np.full(3, cfg.slack_l2)
    cost.zl_e = cost.zu_e = np.array([cfg.slack_l1])
    cost.Zl_e = cost.Zu_e = np.array([cfg.slack_l2])

    so = ocp.solver_options
    so.tf = cfg.tf
    so.integrator_type = "ERK"
    so.sim_method_num_stages = 4
    so.sim_method_num_steps = cfg.num_steps
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.qp_solver_cond_N = cfg.N // 3
    so.hessian_approx = "GAUSS_NEWTON"
    so.nlp_solver_type = nlp_solver_type
    so.nlp_solver_max_iter = cfg.max_iter
    so.tol = cfg.tol
    so.qp_solver_iter_max = 50
    so.qp_solver_warm_start = 1
    so.levenberg_marquardt = cfg.levenberg_marquardt
    return ocp


def zoro_description(cfg: MPCCConfig, *, noise_std=(0.01, 0.01, 0.1), prob: float = 0.95,
                     P0: np.ndarray | None = None):
    """acados ``ZoroDescription`` for zoGPMPC: tighten both sides of the track constraint
    (``h`` index 0, stages and terminal) by ``γ sqrt(C Σ Cᵀ)``, ``γ = Φ⁻¹(prob)``;
    process noise ``Σ_w`` on ``(v_x, v_y, ω)`` from ``noise_std`` (per step)."""
    from scipy.stats import norm

    at = acados_template()
    W = np.zeros((9, 9))
    W[3:6, 3:6] = np.diag(np.asarray(noise_std, dtype=float) ** 2)
    desc = at.ZoroDescription()
    desc.backoff_scaling_gamma = float(norm.ppf(prob))
    desc.fdbk_K_mat = np.zeros((3, 9))
    desc.P0_mat = np.zeros((9, 9)) if P0 is None else np.asarray(P0, dtype=float)
    desc.W_mat = W
    desc.idx_lh_t = [0]
    desc.idx_uh_t = [0]
    desc.idx_lh_e_t = [0]
    desc.idx_uh_e_t = [0]
    return desc


def initial_guess(track: Track, cfg: MPCCConfig, x0: np.ndarray, params: CarParameters,
                  *, lookahead: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """A dynamically consistent warm start ``(X (N+1, 9), U (N, 3))`` from ``x0`` (9,).

    Full-step SQP does not converge from an arbitrary guess; a rollout of the controller's
    own discretized model under a pure-pursuit steering law, a constant drive command and
    the progress of the projected position is feasible for the dynamics and close to a
    slow solution, from which the (real-time) iterations converge.
    """
    from l4acados.examples.race_car.model import rk4_function

    F = rk4_function(cfg.dt, cfg.num_steps, params, name="car_guess")
    p = params.vector()
    wheelbase = params.lf + params.lr
    X = np.zeros((cfg.N + 1, 9))
    U = np.zeros((cfg.N, 3))
    X[0] = x0
    for k in range(cfg.N):
        x = X[k]
        target = track.centerline(x[8] + lookahead)[0]
        d = target - x[:2]
        alpha = np.arctan2(d[1], d[0]) - x[2]
        alpha = np.arctan2(np.sin(alpha), np.cos(alpha))
        delta_des = np.clip(np.arctan(2 * wheelbase * np.sin(alpha) / lookahead),
                            -cfg.delta_max, cfg.delta_max)
        ddelta = np.clip((delta_des - x[7]) / cfg.dt, -cfg.ddelta_max, cfg.ddelta_max)
        dT = np.clip((0.3 - x[6]) / cfg.dt, -cfg.dT_max, cfg.dT_max)
        xn = np.asarray(F(x, np.array([dT, ddelta, 0.0]), p)).ravel()
        theta_n = track.project(xn[:2], x[8])
        dtheta = float(np.clip((theta_n - x[8]) / cfg.dt, 0.0, cfg.dtheta_max))
        U[k] = (dT, ddelta, dtheta)
        X[k + 1] = np.asarray(F(x, U[k], p)).ravel()
    return X, U
