r"""Pendulum on a cart (cart-pole) as an acados OCP.

State ``x = (p, θ, v, ω)`` (cart position, pole angle from upright, their rates), input
``u = F`` (force on the cart). With cart mass ``M``, pole mass ``m``, pole length ``l``:

.. math::
   \dot v = \frac{-m l \sin θ\, ω^2 + m g \cos θ \sin θ + F}{M + m - m \cos^2 θ},\qquad
   \dot ω = \frac{-m l \cos θ \sin θ\, ω^2 + F \cos θ + (M + m) g \sin θ}{l (M + m - m\cos^2θ)}.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from l4acados import acados_template


@dataclass(frozen=True)
class CartPoleParameters:
    cart_mass: float = 1.0  # M [kg]
    pole_mass: float = 0.1  # m [kg]
    pole_length: float = 0.8  # l [m]
    gravity: float = 9.81


def cartpole_ode(x, u, par: CartPoleParameters, *, pole_mass=None):
    """Right-hand side ``ẋ = f_c(x, u)`` as a CasADi expression (works for SX and MX)."""
    M, m, l, g = par.cart_mass, par.pole_mass, par.pole_length, par.gravity
    if pole_mass is not None:
        m = pole_mass
    theta, v, omega = x[1], x[2], x[3]
    F = u[0]
    s, c = ca.sin(theta), ca.cos(theta)
    den = M + m - m * c * c
    vdot = (-m * l * s * omega**2 + m * g * c * s + F) / den
    wdot = (-m * l * c * s * omega**2 + F * c + (M + m) * g * s) / (l * den)
    return ca.vertcat(v, omega, vdot, wdot)


@functools.lru_cache(maxsize=16)
def _rk4_function(par: CartPoleParameters, dt: float) -> ca.Function:
    xs, us = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
    fc = ca.Function("fc", [xs, us], [cartpole_ode(xs, us, par)])
    k1 = fc(xs, us)
    k2 = fc(xs + dt / 2 * k1, us)
    k3 = fc(xs + dt / 2 * k2, us)
    k4 = fc(xs + dt * k3, us)
    return ca.Function("rk4", [xs, us], [xs + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])


def cartpole_rk4(x: np.ndarray, u: np.ndarray, dt: float, par: CartPoleParameters) -> np.ndarray:
    """One RK4 step of the cart-pole with parameters ``par`` (numpy in, numpy out)."""
    return np.asarray(_rk4_function(par, float(dt))(x, u)).ravel()


@functools.lru_cache(maxsize=64)
def _rk4_map(par: CartPoleParameters, dt: float, n: int) -> ca.Function:
    return _rk4_function(par, dt).map(n)


def cartpole_rk4_batch(X: np.ndarray, U: np.ndarray, dt: float,
                       par: CartPoleParameters) -> np.ndarray:
    """RK4 steps for a batch: ``X (n, 4)``, ``U (n, 1)`` -> ``(n, 4)``, one CasADi call."""
    out = _rk4_map(par, float(dt), X.shape[0])(X.T, U.T)
    return np.asarray(out).T


def cartpole_ocp(par: CartPoleParameters = CartPoleParameters(), *, N: int = 20,
                 tf: float = 1.0, fmax: float = 40.0, nlp_solver_type: str = "SQP_RTI",
                 name: str = "cartpole", with_nonlinear_constraint: bool = True,
                 integrator: str = "ERK", cost: str = "LINEAR_LS",
                 pole_mass_parameter: bool = False, soft_tip: bool = False):
    """A stabilisation OCP for the cart-pole.

    Input bounds ``|F| <= fmax``, optionally a nonlinear path and terminal constraint
    on the pole tip position ``|p + l sin θ| <= 2``. ``cost`` is ``"LINEAR_LS"``,
    ``"NONLINEAR_LS"`` (same weights, ``y = (x, u)`` as an expression) or ``"EXTERNAL"``
    (the same quadratic written as an expression). With ``pole_mass_parameter`` the pole
    mass is the OCP parameter ``p`` (default value ``par.pole_mass``).

    With ``soft_tip`` the tip constraint is soft (slack cost ``1e3 |s| + 1e2 s²`` per
    stage): a controller whose model is wrong can drive the cart into states from which
    the hard constraint cannot be met on its prediction, and a hard constraint then makes
    the QP infeasible (HPIPM status 3); a soft one keeps every QP feasible.
    """
    at = acados_template()
    ocp = at.AcadosOcp()
    model = at.AcadosModel()
    model.name = name
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 1)
    xdot = ca.SX.sym("xdot", 4)
    if pole_mass_parameter:
        pm = ca.SX.sym("pole_mass", 1)
        model.p = pm
        ocp.parameter_values = np.array([par.pole_mass])
        f = cartpole_ode(x, u, par, pole_mass=pm)
    else:
        f = cartpole_ode(x, u, par)
    model.x, model.u, model.xdot = x, u, xdot
    model.f_expl_expr = f
    model.f_impl_expr = xdot - f
    ocp.model = model
    ocp.dims.N = N
    nx, nu = 4, 1
    Q = np.diag([2e3, 2e3, 1e-2, 1e-2])
    R = np.diag([1e-2])
    W = np.block([[Q, np.zeros((nx, nu))], [np.zeros((nu, nx)), R]])
    if cost == "LINEAR_LS":
        ocp.cost.cost_type = "LINEAR_LS"
        ocp.cost.cost_type_e = "LINEAR_LS"
        ocp.cost.Vx = np.vstack([np.eye(nx), np.zeros((nu, nx))])
        ocp.cost.Vu = np.vstack([np.zeros((nx, nu)), np.eye(nu)])
        ocp.cost.Vx_e = np.eye(nx)
    elif cost == "NONLINEAR_LS":
        ocp.cost.cost_type = "NONLINEAR_LS"
        ocp.cost.cost_type_e = "NONLINEAR_LS"
        model.cost_y_expr = ca.vertcat(x, u)
        model.cost_y_expr_e = x
    elif cost == "EXTERNAL":
        ocp.cost.cost_type = "EXTERNAL"
        ocp.cost.cost_type_e = "EXTERNAL"
        z = ca.vertcat(x, u)
        model.cost_expr_ext_cost = 0.5 * ca.mtimes([z.T, ca.DM(W), z])
        model.cost_expr_ext_cost_e = 0.5 * ca.mtimes([x.T, ca.DM(Q), x])
    else:
        raise ValueError(f"cost must be LINEAR_LS, NONLINEAR_LS or EXTERNAL, got {cost!r}")
    if cost != "EXTERNAL":
        ocp.cost.W = W
        ocp.cost.W_e = Q
        ocp.cost.yref = np.zeros(nx + nu)
        ocp.cost.yref_e = np.zeros(nx)
    ocp.constraints.lbu = np.array([-fmax])
    ocp.constraints.ubu = np.array([fmax])
    ocp.constraints.idxbu = np.array([0])
    ocp.constraints.x0 = np.array([0.0, np.pi / 6, 0.0, 0.0])
    if with_nonlinear_constraint:
        # keep the cart within |p + l sin θ| <= 2 (tip position), stage and terminal
        tip = x[0] + par.pole_length * ca.sin(x[1])
        model.con_h_expr = tip
        ocp.constraints.lh = np.array([-2.0])
        ocp.constraints.uh = np.array([2.0])
        model.con_h_expr_e = tip
        ocp.constraints.lh_e = np.array([-2.0])
        ocp.constraints.uh_e = np.array([2.0])
        if soft_tip:
            ocp.constraints.idxsh = np.array([0])
            ocp.constraints.idxsh_e = np.array([0])
            for suffix in ("", "_e"):
                setattr(ocp.cost, "zl" + suffix, np.array([1e3]))
                setattr(ocp.cost, "zu" + suffix, np.array([1e3]))
                setattr(ocp.cost, "Zl" + suffix, np.array([1e2]))
                setattr(ocp.cost, "Zu" + suffix, np.array([1e2]))
    so = ocp.solver_options
    so.tf = tf
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.hessian_approx = "GAUSS_NEWTON"
    so.integrator_type = integrator
    so.sim_method_num_stages = 4
    so.sim_method_num_steps = 1
    so.nlp_solver_type = nlp_solver_type
    so.nlp_solver_max_iter = 50
    so.tol = 1e-8
    so.qp_solver_iter_max = 100
    return ocp
