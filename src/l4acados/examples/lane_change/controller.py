r"""Path-following MPC for the double lane change (paper, Sec. IV-C).

Prediction model: the single-track model of :mod:`.model` with the *nominal* parameters,
RK4 (one step per stage), ``N = 20`` stages of 0.1 s. Nonlinear least-squares stage cost
:math:`\|y - y_{ref}\|^2_{Q}` with the regressor

.. math::
   y = (e^c, e^l, v, ω, \dot a_x, \dot δ_{des}, \dot θ),\qquad
   y_{ref} = (0, 0, v_{ref}, 0, 0, 0, v_{ref}),

which is the paper's :math:`(e^c, e^l, v, ω, \dot a, \dot δ_{des}, \dot θ, v_{ref})`
with its constant last entry moved into :math:`y_{ref}` (a cross-weight between ``v`` and
the constant ``v_ref`` in the paper's :math:`Q^y` is the same as a reference here);
terminal cost on :math:`(e^c, e^l, v)`. Constraints (paper): the boxes
:math:`β \in [-0.17, 0.17]`, :math:`v \in [0.5, 40]`, :math:`δ, δ_{des} \in [-0.61, 0.61]`,
:math:`a_x \in [-5, 5]` (soft, exact L1 penalty plus a quadratic one, so that a measured
state outside a box cannot make the QP infeasible), :math:`\dot a_x \in [-4, 4]`,
:math:`\dot δ_{des} \in [-0.35, 0.35]`, :math:`\dot θ \in [0, 40]` (hard), and the
track-boundary constraint of :mod:`.course` (two nonlinear constraints
:math:`h(x) \le 0`, soft, on stages 1..N), which zoGPMPC tightens by
:math:`Φ^{-1}(p)\sqrt{∇h Σ_k ∇h^T}` with :math:`p = 0.95`.

The state covariance of zoGPMPC is propagated with the GP's predictive covariance on the
residual states ``(v, β, ω, δ)``; ``Σ_0 = 0`` (the state is measured) and a process
noise ``Σ_w`` on the same states (the experiment uses the GP's learned noise,
:meth:`.gp.FittedResidualGP.process_noise`), set after the build
(``set_process_noise``): one solver for every ``Σ_w``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from l4acados import acados_template
from l4acados.errors import SolverError
from l4acados.examples.lane_change.course import IsoDoubleLaneChange
from l4acados.examples.lane_change.model import (
    IX,
    NU,
    NX,
    VehicleParameters,
    nominal_vehicle,
    vehicle_ode,
)

__all__ = ["CostWeights", "LaneChangeMPC", "MpcSettings", "lane_change_ocp", "make_nominal_mpc",
           "make_zogpmpc", "process_noise", "straight_guess"]

#: state-box indices and bounds of the paper
BOX_STATES = ("v", "beta", "delta", "delta_des", "a_x")
BOX_LOWER = np.array([0.5, -0.17, -0.61, -0.61, -5.0])
BOX_UPPER = np.array([40.0, 0.17, 0.61, 0.61, 5.0])
INPUT_LOWER = np.array([-4.0, -0.35, 0.0])
INPUT_UPPER = np.array([4.0, 0.35, 40.0])


@dataclass(frozen=True)
class CostWeights:
    """Diagonal of :math:`Q` for ``y = (e_c, e_l, v, ω, ȧ_x, δ̇_des, θ̇)`` (SI units)."""

    contouring: float = 20.0  #: [1/m²]
    lag: float = 20.0  #: [1/m²]
    velocity: float = 1.0  #: [s²/m²]
    yaw_rate: float = 1.0  #: [s²/rad²]
    jerk: float = 1.0  #: on ȧ_x [s⁶/m²]
    steer_rate: float = 100.0  #: on δ̇_des [s²/rad²]
    progress_rate: float = 0.1  #: on θ̇ - v_ref [s²/m²]
    terminal_scale: float = 1.0  #: terminal weight of (e_c, e_l, v) relative to the stage's

    def stage(self) -> np.ndarray:
        return np.diag([self.contouring, self.lag, self.velocity, self.yaw_rate, self.jerk,
                        self.steer_rate, self.progress_rate])

    def terminal(self) -> np.ndarray:
        return self.terminal_scale * np.diag([self.contouring, self.lag, self.velocity])


@dataclass(frozen=True)
class MpcSettings:
    """Horizon, reference and soft-constraint penalties."""

    N: int = 20
    dt: float = 0.1  #: [s], the prediction step (the control cycle is shorter)
    v_ref: float = 30.0 / 3.6  #: [m/s]
    weights: CostWeights = field(default_factory=CostWeights)
    track_l1: float = 1e3  #: exact penalty on the track-boundary slack [1/m]
    track_l2: float = 1e4  #: quadratic penalty on the track-boundary slack [1/m²]
    box_l1: float = 1e2
    box_l2: float = 1e3
    qp_iter_max: int = 50
    hpipm_mode: str = "ROBUST"
    #: HPIPM's Riccati recursion: 0 classical (factorizes :math:`R + B^T P B`), 1 square
    #: root (acados' default; needs a Cholesky factor of the cost-to-go Hessian
    #: :math:`P`). The stage cost leaves ψ, β, δ, δ_des, a_x unweighted and couples
    #: :math:`p_x, θ` through the lag error only, so :math:`P` is only positive
    #: semidefinite. With the square root, the older HPIPM of the PyPI acados build loses
    #: accuracy on these QPs (the QP stationarity residual at exit creeps up to the 1e-6
    #: tolerance, against ~1e-10 with acados 0.6's HPIPM on the same QP data), 111 of the
    #: 824 QPs of the nominal closed loop end at ``qp_iter_max`` (QP status 2, which
    #: SQP-RTI accepts: acados status 0) and ȧ_x chatters (RMS 0.67 against 0.49 m/s³ on
    #: acados 0.6). With the classical recursion every QP converges on both builds and
    #: the closed loops agree (inputs to 2e-3).
    qp_ric_alg: int = 0


def lane_change_ocp(course: IsoDoubleLaneChange, par: VehicleParameters | None = None,
                    settings: MpcSettings | None = None, *, name: str = "lane_change") -> Any:
    """The path-following ``AcadosOcp`` (SQP-RTI) on the nominal model (module docstring)."""
    at = acados_template()
    par = nominal_vehicle() if par is None else par
    st = MpcSettings() if settings is None else settings
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    model = at.AcadosModel()
    model.name = name
    model.x, model.u = x, u
    model.xdot = ca.SX.sym("xdot", NX)
    f = vehicle_ode(x, u, par)
    model.f_expl_expr = f
    model.f_impl_expr = model.xdot - f
    e_c, e_l = course.errors(x[IX["px"]], x[IX["py"]], x[IX["theta"]])
    v, omega = x[IX["v"]], x[IX["omega"]]
    model.cost_y_expr = ca.vertcat(e_c, e_l, v, omega, u[0], u[1], u[2])
    model.cost_y_expr_e = ca.vertcat(e_c, e_l, v)
    h = course.boundary_constraints(x[IX["px"]], x[IX["py"]], x[IX["theta"]])
    model.con_h_expr = h
    model.con_h_expr_e = h

    ocp = at.AcadosOcp()
    ocp.model = model
    ocp.dims.N = st.N
    ocp.cost.cost_type = "NONLINEAR_LS"
    ocp.cost.cost_type_e = "NONLINEAR_LS"
    ocp.cost.W = st.weights.stage()
    ocp.cost.W_e = st.weights.terminal()
    ocp.cost.yref = np.array([0.0, 0.0, st.v_ref, 0.0, 0.0, 0.0, st.v_ref])
    ocp.cost.yref_e = np.array([0.0, 0.0, st.v_ref])

    c = ocp.constraints
    c.x0 = np.zeros(NX)
    c.idxbu = np.arange(NU)
    c.lbu, c.ubu = INPUT_LOWER.copy(), INPUT_UPPER.copy()
    idx_box = np.array([IX[s] for s in BOX_STATES])
    c.idxbx, c.lbx, c.ubx = idx_box, BOX_LOWER.copy(), BOX_UPPER.copy()
    c.idxsbx = np.arange(idx_box.size)
    c.idxbx_e, c.lbx_e, c.ubx_e = idx_box, BOX_LOWER.copy(), BOX_UPPER.copy()
    c.idxsbx_e = np.arange(idx_box.size)
    big = 1e3  # the lower side of h is never active
    c.lh, c.uh = np.full(2, -big), np.zeros(2)
    c.lh_e, c.uh_e = np.full(2, -big), np.zeros(2)
    c.idxsh = np.arange(2)
    c.idxsh_e = np.arange(2)
    nbx, nh = idx_box.size, 2
    l1 = np.concatenate([np.full(nbx, st.box_l1), np.full(nh, st.track_l1)])
    l2 = np.concatenate([np.full(nbx, st.box_l2), np.full(nh, st.track_l2)])
    ocp.cost.zl, ocp.cost.zu, ocp.cost.Zl, ocp.cost.Zu = l1, l1.copy(), l2, l2.copy()
    ocp.cost.zl_e, ocp.cost.zu_e = l1.copy(), l1.copy()
    ocp.cost.Zl_e, ocp.cost.Zu_e = l2.copy(), l2.copy()

    so = ocp.solver_options
    so.tf = st.N * st.dt
    so.integrator_type = "ERK"
    so.sim_method_num_stages = 4
    so.sim_method_num_steps = 1
    so.nlp_solver_type = "SQP_RTI"
    so.hessian_approx = "GAUSS_NEWTON"
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.qp_solver_iter_max = st.qp_iter_max
    so.hpipm_mode = st.hpipm_mode
    so.qp_solver_ric_alg = st.qp_ric_alg
    so.nlp_solver_max_iter = 1
    return ocp


def straight_guess(x0: np.ndarray, settings: MpcSettings) -> tuple[np.ndarray, np.ndarray]:
    """Initial iterate ``(X (N+1, nx), U (N, nu))``: constant speed along the x-axis."""
    t = settings.dt * np.arange(settings.N + 1)
    X = np.tile(np.asarray(x0, dtype=float), (settings.N + 1, 1))
    X[:, IX["px"]] += x0[IX["v"]] * t
    X[:, IX["theta"]] += x0[IX["v"]] * t
    U = np.zeros((settings.N, NU))
    U[:, 2] = x0[IX["v"]]
    return X, U


class LaneChangeMPC:
    """Closed-loop wrapper: initial iterate, warm-up, one RTI iteration per control cycle.

    ``mpc`` is a :class:`~l4acados.controllers.residual_learning_mpc.ResidualLearningMPC`
    (nominal) or a ``ZeroOrderGPMPC``; anything with ``solver``, ``solve_for_x0``,
    ``get_solution`` and ``get_stats``. When acados fails (QP failure, NaN) the cycle
    applies the fallback input (hold steering set-point and acceleration request, progress
    at the current speed) and the iterate is re-initialized from the measured state;
    ``failures`` counts these cycles.
    """

    def __init__(self, mpc: Any, settings: MpcSettings):
        self.mpc = mpc
        self.settings = settings
        self.failures = 0
        self.consecutive_failures = 0

    def reset_iterate(self, x0: np.ndarray) -> None:
        """Set the straight-line initial guess (:func:`straight_guess`) from ``x0``."""
        X, U = straight_guess(x0, self.settings)
        for k in range(self.settings.N + 1):
            self.mpc.solver.set(k, "x", X[k])
        for k in range(self.settings.N):
            self.mpc.solver.set(k, "u", U[k])

    def initialize(self, x0: np.ndarray, warmup_iterations: int = 10) -> None:
        """Initial guess and ``warmup_iterations`` RTI iterations at ``x0`` (not timed)."""
        self.reset_iterate(x0)
        for _ in range(warmup_iterations):
            self.step(x0)
        self.failures = self.consecutive_failures = 0

    def step(self, x: np.ndarray) -> tuple[np.ndarray, float, int]:
        """``(u0 (nu,), wall time [s], acados status)`` of one RTI iteration at state ``x``."""
        t0 = time.perf_counter()
        try:
            u0 = np.asarray(self.mpc.solve_for_x0(x, raise_on_failure=False), dtype=float)
            status = int(self.mpc.get_stats()["status"])
        except SolverError as err:
            u0, status = None, int(err.status)
        elapsed = time.perf_counter() - t0
        if status == 0 and u0 is not None and np.all(np.isfinite(u0)):
            self.consecutive_failures = 0
            return u0.copy(), elapsed, status
        self.failures += 1
        self.consecutive_failures += 1
        self.reset_iterate(x)
        return np.array([0.0, 0.0, max(float(x[IX["v"]]), 0.0)]), elapsed, max(status, 1)


def make_nominal_mpc(course: IsoDoubleLaneChange, settings: MpcSettings, *,
                     par: VehicleParameters | None = None, cache_dir=None) -> Any:
    """The nominal SQP-RTI controller (a ResidualLearningMPC without residual)."""
    from l4acados.controllers.residual_learning_mpc import ResidualLearningMPC

    return ResidualLearningMPC(lane_change_ocp(course, par, settings), cache_dir=cache_dir)


def process_noise(std: Sequence[float] = (0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """``Σ_w`` (nx, nx): independent noise of std ``(v, β, ω, δ)`` per model step."""
    W = np.zeros((NX, NX))
    for name, s in zip(("v", "beta", "omega", "delta"), std, strict=True):
        W[IX[name], IX[name]] = float(s) ** 2
    return W


def make_zogpmpc(course: IsoDoubleLaneChange, settings: MpcSettings, B: np.ndarray,
                 residual_model: Any, *, probability: float = 0.95,
                 W: np.ndarray | None = None, par: VehicleParameters | None = None,
                 cache_dir=None) -> Any:
    """zoGPMPC: the same OCP, GP residual ``B g``, the track-boundary rows (stages 1..N)
    tightened for satisfaction probability ``probability``; ``Σ_0 = 0``, ``Σ_w = W``."""
    from l4acados.controllers.zero_order_gpmpc import ZeroOrderGPMPC

    at = acados_template()
    ocp = lane_change_ocp(course, par, settings, name="lane_change_zogp")
    desc = at.ZoroDescription()
    desc.P0_mat = np.zeros((NX, NX))
    desc.W_mat = np.zeros((NX, NX))  # Σ_w set below: one solver build for every W
    desc.idx_uh_t = [0, 1]
    desc.idx_uh_e_t = [0, 1]
    ocp.zoro_description = desc
    mpc = ZeroOrderGPMPC(ocp, B, residual_model, probability=probability, cache_dir=cache_dir)
    if W is not None:
        mpc.set_process_noise(np.asarray(W, dtype=float))
    return mpc
