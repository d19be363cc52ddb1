r"""Dynamic single-track vehicle with steer-by-wire lag and a progress state (paper, Sec. IV-C).

State (``nx = 10``) and input (``nu = 3``)

.. math::
   x = (p_x, p_y, ψ, v, β, ω, δ, δ_{des}, a_x, θ), \qquad
   u = (\dot a_x, \dot δ_{des}, \dot θ),

with the position of the centre of gravity :math:`(p_x, p_y)` [m], heading :math:`ψ`
[rad], speed :math:`v` [m/s], side-slip angle :math:`β` [rad], yaw rate :math:`ω`
[rad/s], wheel steering angle :math:`δ` and its set-point :math:`δ_{des}` [rad], the
acceleration request :math:`a_x` [m/s²] of the vehicle platform's acceleration interface,
and the progress :math:`θ` [m] along the reference path (see :mod:`.course`).

Body-frame velocities :math:`v_x = v\cos β`, :math:`v_y = v\sin β`; slip angles and
forces

.. math::
   α_f = δ - \arctan\frac{v_y + l_f ω}{v_x}, \qquad
   α_r = -\arctan\frac{v_y - l_r ω}{v_x},

   F_{y,f} = F_y(α_f; C_f, F_{z,f}),\quad F_{y,r} = F_y(α_r; C_r, F_{z,r}),\quad
   F_x = m k_a a_x - m g c_r - \tfrac12 ρ c_dA\, v^2,

   F_X = F_x - F_{y,f}\sin δ,\quad F_Y = F_{y,f}\cos δ + F_{y,r},\quad
   M_z = l_f F_{y,f}\cos δ - l_r F_{y,r},

and the dynamics

.. math::
   \dot p_x = v\cos(ψ+β),\quad \dot p_y = v\sin(ψ+β),\quad \dot ψ = ω,

   \dot v = \frac{F_X\cos β + F_Y\sin β}{m},\quad
   \dot β = \frac{F_Y\cos β - F_X\sin β}{m v} - ω,\quad \dot ω = \frac{M_z}{I_z},

   \dot δ = \frac{k_δ δ_{des} - δ}{T_δ},\quad \dot δ_{des} = u_2,\quad
   \dot a_x = u_1,\quad \dot θ = u_3.

The tyre law is either linear, :math:`F_y = C α`, or the simplified magic formula
:math:`F_y = μ F_z \sin(c \arctan(b α))` with :math:`b = C / (c μ F_z)` (same cornering
stiffness :math:`C` at :math:`α = 0`, saturating at :math:`μ F_z`); static axle loads
:math:`F_{z,f} = m g l_r / L`, :math:`F_{z,r} = m g l_f / L`.

Two parameter sets are provided (:class:`VehicleParameters`):

- :func:`true_vehicle` (the "real" car the simulation integrates): a mid-size passenger
  car (1850 kg, wheelbase 2.85 m, width 1.85 m) with magic-formula tyres of moderate
  cornering stiffness (front 90 kN/rad, rear 120 kN/rad per axle: understeering), a
  steer-by-wire actuator with lag :math:`T_δ = 0.25` s and a compliance gain
  :math:`k_δ = 0.9`, and an acceleration interface that delivers :math:`k_a = 0.85` of
  the request against rolling resistance and drag.
- :func:`nominal_vehicle` (the *basic nominal parameterisation* of the MPC): the same
  geometry and mass (from the data sheet), but linear tyres with catalogue stiffness
  160 kN/rad on both axles, an almost ideal steering actuator (:math:`T_δ = 0.05` s,
  :math:`k_δ = 1`), and an ideal acceleration interface (:math:`k_a = 1`, no resistance).

Everything the nominal model gets wrong acts on :math:`(v, β, ω, δ)`, and its
continuous-time error depends on :math:`(v, β, ω, δ, δ_{des}, a_x)` only; over one model
step the set-point and the acceleration request move with the inputs, so the discrete
residual of ``B_d = [0_{3×4}; I_4; 0_{3×4}]`` also depends on :math:`(\dot a_x,
\dot δ_{des})` (δ's most: its lag integrates the set-point ramp). The GP therefore takes
these eight inputs by default (:data:`.experiment.GP_FEATURE_SETS`, ``"paper+rates"``);
:func:`gp_input_indices` gives the six state inputs, the paper's GP inputs.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import casadi as ca
import numpy as np

__all__ = [
    "INPUT_NAMES",
    "STATE_NAMES",
    "VehicleParameters",
    "gp_input_indices",
    "nominal_vehicle",
    "residual_matrix",
    "rk4_step",
    "true_vehicle",
    "vehicle_ode",
    "vehicle_step_function",
]

STATE_NAMES = ("px", "py", "psi", "v", "beta", "omega", "delta", "delta_des", "a_x", "theta")
INPUT_NAMES = ("jerk", "delta_des_rate", "theta_rate")
NX, NU = len(STATE_NAMES), len(INPUT_NAMES)
IX = {name: i for i, name in enumerate(STATE_NAMES)}


@dataclass(frozen=True)
class VehicleParameters:
    """Physical parameters of the single-track model (SI units)."""

    mass: float = 1850.0  #: m [kg]
    yaw_inertia: float = 3400.0  #: I_z [kg m²]
    lf: float = 1.30  #: CoG to front axle [m]
    lr: float = 1.55  #: CoG to rear axle [m]
    width: float = 1.85  #: vehicle width [m] (sets the ISO 3888-1 lane widths)
    cornering_front: float = 90e3  #: C_f, per axle [N/rad]
    cornering_rear: float = 120e3  #: C_r, per axle [N/rad]
    tire: Literal["linear", "magic"] = "magic"
    friction: float = 1.0  #: μ (magic formula only)
    shape_factor: float = 1.3  #: c of the magic formula (lateral)
    steer_time_constant: float = 0.25  #: T_δ [s]
    steer_gain: float = 0.9  #: k_δ (steady-state δ / δ_des)
    accel_gain: float = 0.85  #: k_a (delivered / requested acceleration)
    rolling_resistance: float = 0.015  #: c_r
    drag_area: float = 0.70  #: c_d A [m²]
    air_density: float = 1.2  #: ρ [kg/m³]
    gravity: float = 9.81  #: g [m/s²]

    @property
    def wheelbase(self) -> float:
        return self.lf + self.lr


def true_vehicle() -> VehicleParameters:
    """The simulated ("real") vehicle: magic-formula tyres, slow steering, drivetrain losses."""
    return VehicleParameters()


def nominal_vehicle() -> VehicleParameters:
    """The MPC's basic nominal parameterisation (linear stiff tyres, ideal actuators)."""
    return replace(VehicleParameters(), tire="linear", cornering_front=160e3,
                   cornering_rear=160e3, steer_time_constant=0.05, steer_gain=1.0,
                   accel_gain=1.0, rolling_resistance=0.0, drag_area=0.0)


def _tire_force(alpha, stiffness: float, fz: float, par: VehicleParameters):
    if par.tire == "linear":
        return stiffness * alpha
    if par.tire == "magic":
        peak = par.friction * fz
        b = stiffness / (par.shape_factor * peak)
        return peak * ca.sin(par.shape_factor * ca.atan(b * alpha))
    raise ValueError(f"tire: expected 'linear' or 'magic', got {par.tire!r}")


def vehicle_ode(x, u, par: VehicleParameters):
    """``ẋ = f_c(x, u)`` (10,) as a CasADi expression (SX or MX) of ``x`` (10,), ``u`` (3,)."""
    psi, v, beta, omega = x[2], x[3], x[4], x[5]
    delta, delta_des, a_x = x[6], x[7], x[8]
    m, g, lf, lr = par.mass, par.gravity, par.lf, par.lr
    vx, vy = v * ca.cos(beta), v * ca.sin(beta)
    alpha_f = delta - ca.atan((vy + lf * omega) / vx)
    alpha_r = -ca.atan((vy - lr * omega) / vx)
    fz_f = m * g * lr / par.wheelbase
    fz_r = m * g * lf / par.wheelbase
    fy_f = _tire_force(alpha_f, par.cornering_front, fz_f, par)
    fy_r = _tire_force(alpha_r, par.cornering_rear, fz_r, par)
    fx = (m * par.accel_gain * a_x - m * g * par.rolling_resistance
          - 0.5 * par.air_density * par.drag_area * v * v)
    f_X = fx - fy_f * ca.sin(delta)
    f_Y = fy_f * ca.cos(delta) + fy_r
    m_z = lf * fy_f * ca.cos(delta) - lr * fy_r
    return ca.vertcat(
        v * ca.cos(psi + beta),
        v * ca.sin(psi + beta),
        omega,
        (f_X * ca.cos(beta) + f_Y * ca.sin(beta)) / m,
        (f_Y * ca.cos(beta) - f_X * ca.sin(beta)) / (m * v) - omega,
        m_z / par.yaw_inertia,
        (par.steer_gain * delta_des - delta) / par.steer_time_constant,
        u[1],
        u[0],
        u[2],
    )


def rk4_step(f, x, u, dt: float, num_steps: int = 1):
    """``num_steps`` classical Runge-Kutta steps of ``ẋ = f(x, u)`` over ``dt``."""
    h = dt / num_steps
    for _ in range(num_steps):
        k1 = f(x, u)
        k2 = f(x + h / 2 * k1, u)
        k3 = f(x + h / 2 * k2, u)
        k4 = f(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def vehicle_step_function(par: VehicleParameters, dt: float, num_steps: int = 1,
                          name: str = "vehicle_step") -> ca.Function:
    """CasADi function ``(x (10,), u (3,)) -> x⁺`` of ``num_steps`` RK4 steps over ``dt``."""
    xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    f = ca.Function("f", [xs, us], [vehicle_ode(xs, us, par)])
    return ca.Function(name, [xs, us], [rk4_step(f, xs, us, dt, num_steps)])


def residual_matrix() -> np.ndarray:
    """``B_d`` (10, 4): the residual acts on ``(v, β, ω, δ)`` (paper: [0_{3×4}; I_4; 0_{3×4}])."""
    B = np.zeros((NX, 4))
    B[3:7, :] = np.eye(4)
    return B


def gp_input_indices() -> np.ndarray:
    """Indices into ``z = [x, u]`` of the GP inputs ``(v, β, ω, δ, δ_des, a_x)``."""
    return np.array([IX[n] for n in ("v", "beta", "omega", "delta", "delta_des", "a_x")])
