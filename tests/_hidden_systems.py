"""Systems of the issue-17 hidden checks (``test_hidden_*``): OCPs none of the other tests use.

- a planar quadrotor ``x = (p_y, p_z, φ, v_y, v_z, ω)``, ``u = (T_1, T_2)`` (nx 6, nu 2,
  thrusts in units of the hover thrust) with a wind force as the OCP's own stage parameter
  ``p``; LINEAR_LS cost, input bounds, a state bound, polytopic ``C x + D u`` rows, a
  slacked nonlinear tilt constraint (``con_h_expr``, ``idxsh``, L1 and L2 slack costs) and
  a terminal nonlinear constraint (``con_h_expr_e``, ``p_y + 0.2 p_z² <= 1.3`` where the
  cost pulls to 1.5); ERK (or IRK) nominal model, ``N = 40``;
- a "mixer" with more inputs than states (nx 2, nu 3), DISCRETE dynamics, NONLINEAR_LS or
  EXTERNAL cost, ``N`` of 1 or 2.

The residual is part of the true dynamics: a smooth analytic ``g(z)`` written once in
CasADi, handed to l4acados as a :class:`CallableResidualModel` (value and Jacobian of the
same expression, mapped over the rows) and to plain acados inside ``disc_dyn_expr =
F(x, u, p) + B g(x, u)``, so the two solve the same NLP.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from l4acados import acados_template
from l4acados.models import CallableResidualModel
from l4acados.transform import erk_step

# ---------------------------------------------------------------- the planar quadrotor
QN, QTF = 40, 2.0
QDT = QTF / QN
MASS, INERTIA, ARM, G0 = 1.0, 0.02, 0.15, 9.81
TH = MASS * G0 / 2  #: the inputs are thrusts in units of the hover thrust per rotor
TMAX = 1.4
VZMAX = 0.8  #: |v_z| bound (state bound)
DMAX, VYMAX = 0.3, 1.2  #: |T1 - T2| (D row) and |v_y| (C row)
TILT = 0.25  #: soft |sin φ + 0.02 ω| <= TILT
HE_MAX = 1.3  #: terminal p_y + 0.2 p_z² <= HE_MAX
YREF = np.array([1.5, 0.5])  #: the cost's position reference, beyond the terminal set
Q_B = np.zeros((6, 2))
Q_B[3, 0] = Q_B[4, 1] = 1.0  #: the residual acts on (v_y, v_z)


def quad_ode(x, u, p):
    phi, vy, vz, w = x[2], x[3], x[4], x[5]
    T = TH * (u[0] + u[1])
    return ca.vertcat(vy, vz, w, -T * ca.sin(phi) / MASS + p[0], T * ca.cos(phi) / MASS - G0,
                      ARM * TH * (u[1] - u[0]) / INERTIA)


def quad_g(z):
    """Per-step drag and lift loss on (v_y, v_z): ``z = (x, u)``, ``(8,) -> (2,)``."""
    phi, vy, vz, w, T1, T2 = z[2], z[3], z[4], z[5], z[6], z[7]
    return ca.vertcat(-0.03 * vy + 0.02 * ca.sin(phi) * (T1 + T2),
                      -0.03 * vz * ca.cos(phi) - 0.002 * w ** 2 + 0.02 * (T1 - T2) ** 2)


def quad_ocp(typ: str, name: str, *, integrator: str = "ERK", residual_in_dynamics=False,
             qp_tol: float = 1e-12, N: int = QN):
    """The quadrotor OCP (module docstring). ``residual_in_dynamics``: plain acados' model of
    the truth, ``RK4(f) + B g`` as DISCRETE dynamics.

    (The numbers are chosen so that its QPs are well conditioned: with ``|T1 - T2| <= 0.2``
    instead of 0.3 the third QP of SQP from the hover guess takes HPIPM 20-200 iterations
    at QP tolerance 1e-12, a count that 1-ulp changes of its data move, so that step and
    the SQP path after it are decided by round-off, in plain acados as in ours.)
    """
    at = acados_template()
    ocp = at.AcadosOcp()
    m = at.AcadosModel()
    m.name = name
    x, u, p, xdot = ca.SX.sym("x", 6), ca.SX.sym("u", 2), ca.SX.sym("wind", 1), ca.SX.sym("xd", 6)
    m.x, m.u, m.p, m.xdot = x, u, p, xdot
    f = quad_ode(x, u, p)
    so = ocp.solver_options
    if residual_in_dynamics:
        fc = ca.Function("fc", [x, u, p], [f])
        m.disc_dyn_expr = (erk_step(fc, x, u, p, QTF / N, 4, 1)
                           + ca.mtimes(ca.DM(Q_B), quad_g(ca.vertcat(x, u))))
        so.integrator_type = "DISCRETE"
    else:
        m.f_expl_expr = f
        m.f_impl_expr = xdot - f
        so.integrator_type = integrator
    m.con_h_expr = ca.sin(x[2]) + 0.02 * x[5]
    m.con_h_expr_e = x[0] + 0.2 * x[1] ** 2
    ocp.model = m
    ocp.dims.N = N
    ocp.parameter_values = np.zeros(1)
    c = ocp.cost
    c.cost_type = c.cost_type_e = "LINEAR_LS"
    c.Vx = np.vstack([np.eye(6), np.zeros((2, 6))])
    c.Vu = np.vstack([np.zeros((6, 2)), np.eye(2)])
    c.Vx_e = np.eye(6)
    c.W = np.diag([4.0, 4.0, 2.0, 0.2, 0.2, 0.05, 1.0, 1.0])
    c.W_e = np.diag([10.0, 10.0, 1.0, 1.0, 1.0, 0.1])
    c.yref = np.array([*YREF, 0, 0, 0, 0, 1.0, 1.0])
    c.yref_e = np.array([*YREF, 0, 0, 0, 0])
    c.zl = c.zu = np.array([2.0])
    c.Zl = c.Zu = np.array([50.0])
    con = ocp.constraints
    con.x0 = np.zeros(6)
    con.idxbu, con.lbu, con.ubu = np.array([0, 1]), np.zeros(2), np.full(2, TMAX)
    con.idxbx, con.lbx, con.ubx = np.array([4]), np.array([-VZMAX]), np.array([VZMAX])
    con.C = np.zeros((2, 6))
    con.C[1, 3] = 1.0
    con.D = np.array([[1.0, -1.0], [0.0, 0.0]])
    con.lg, con.ug = np.array([-DMAX, -VYMAX]), np.array([DMAX, VYMAX])
    con.lh, con.uh = np.array([-TILT]), np.array([TILT])
    con.idxsh = np.array([0])
    con.lsh, con.ush = np.zeros(1), np.zeros(1)
    con.lh_e, con.uh_e = np.array([-10.0]), np.array([HE_MAX])
    so.tf = QTF
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.hessian_approx = "GAUSS_NEWTON"
    so.sim_method_num_stages, so.sim_method_num_steps = 4, 1
    # (IRK: Newton to round-off; set for ERK too, so that the external-mode solvers of
    # both, dynamics from parameters, are one build)
    so.sim_method_newton_iter = 8
    so.nlp_solver_type = typ
    so.nlp_solver_max_iter = 100
    so.qp_solver_iter_max = 200
    so.qp_solver_tol_stat = so.qp_solver_tol_eq = qp_tol
    so.qp_solver_tol_ineq = so.qp_solver_tol_comp = qp_tol
    so.tol = 1e-8
    return ocp


_QX, _QU, _QP = ca.SX.sym("x", 6), ca.SX.sym("u", 2), ca.SX.sym("p", 1)
_QF = ca.Function("F", [_QX, _QU, _QP], [erk_step(ca.Function("f", [_QX, _QU, _QP], [
    quad_ode(_QX, _QU, _QP)]), _QX, _QU, _QP, QDT, 4, 1)
    + ca.mtimes(ca.DM(Q_B), quad_g(ca.vertcat(_QX, _QU)))])


def quad_true_step(x, u, wind=0.0):
    return np.asarray(_QF(x, u, wind)).ravel()


# ------------------------------------------------------------------------ the mixer
MX_DT = 0.2
MX_UMAX = 1.0


def mixer_F(x, u):
    """Nominal discrete map, ``(2,), (3,) -> (2,)``."""
    return ca.vertcat(x[0] + MX_DT * (u[0] - 0.5 * u[2] + 0.3 * ca.sin(x[1])),
                      x[1] + MX_DT * (u[1] + 0.5 * u[2] - 0.2 * x[0] * x[1]))


def mixer_g(z):
    """``z = (x, u)`` ``(5,) -> (2,)``; B is the identity."""
    x0, x1, u0, u1, u2 = z[0], z[1], z[2], z[3], z[4]
    return ca.vertcat(0.05 * ca.sin(x0 + u2) + 0.02 * u0 * u1,
                      -0.04 * x1 * ca.cos(u0) + 0.03 * u2 ** 2)


def mixer_ocp(typ: str, name: str, *, N: int, cost: str = "NONLINEAR_LS",
              residual_in_dynamics=False):
    at = acados_template()
    ocp = at.AcadosOcp()
    m = at.AcadosModel()
    m.name = name
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 3)
    m.x, m.u = x, u
    F = mixer_F(x, u)
    if residual_in_dynamics:
        F = F + mixer_g(ca.vertcat(x, u))
    m.disc_dyn_expr = F
    ocp.model = m
    ocp.dims.N = N
    c = ocp.cost
    W = np.diag([5.0, 3.0, 0.1, 0.1, 0.2])
    ref = np.array([1.0, -0.8])
    if cost == "EXTERNAL":
        c.cost_type = c.cost_type_e = "EXTERNAL"
        e = ca.vertcat(x - ref, u)
        m.cost_expr_ext_cost = 0.5 * ca.mtimes([e.T, ca.DM(W), e]) + 0.1 * ca.sin(x[0]) * u[2]
        m.cost_expr_ext_cost_e = 2.0 * ca.sumsqr(x - ref)
    else:
        c.cost_type = c.cost_type_e = "NONLINEAR_LS"
        m.cost_y_expr = ca.vertcat(x, u, x[0] * u[2])
        m.cost_y_expr_e = x
        c.W = np.diag([*np.diag(W), 0.5])
        c.W_e = np.diag([4.0, 4.0])
        c.yref = np.array([*ref, 0, 0, 0, 0])
        c.yref_e = ref
    con = ocp.constraints
    con.x0 = np.zeros(2)
    con.idxbu = np.arange(3)
    con.lbu, con.ubu = -MX_UMAX * np.ones(3), MX_UMAX * np.ones(3)
    so = ocp.solver_options
    so.tf = N * MX_DT
    so.integrator_type = "DISCRETE"
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.hessian_approx = "GAUSS_NEWTON"
    so.nlp_solver_type = typ
    so.nlp_solver_max_iter = 100
    so.qp_solver_iter_max = 200
    so.qp_solver_tol_stat = so.qp_solver_tol_eq = 1e-12
    so.qp_solver_tol_ineq = so.qp_solver_tol_comp = 1e-12
    so.tol = 1e-9
    return ocp


_MX, _MU = ca.SX.sym("x", 2), ca.SX.sym("u", 3)
_MF = ca.Function("F", [_MX, _MU], [mixer_F(_MX, _MU) + mixer_g(ca.vertcat(_MX, _MU))])


def mixer_true_step(x, u):
    return np.asarray(_MF(x, u)).ravel()


# --------------------------------------------------------------- the residual model
class CasadiResidual(CallableResidualModel):
    """``g(z)`` and its Jacobian from one CasADi expression, mapped over the rows; an
    optional covariance ``cov(z) (rows, ng, ng)`` (numpy); NaN values on the rows where
    ``nan_if(Z)`` holds; the shapes of the calls in ``calls``."""

    def __init__(self, expr, nz: int, *, cov=None):
        z = ca.SX.sym("z", nz)
        e = expr(z)
        self.ng = int(e.shape[0])
        self._f = ca.Function("g", [z], [e, ca.jacobian(e, z)])
        self._maps: dict[int, ca.Function] = {}
        self.nan_if = None
        self.calls: list[tuple[int, ...]] = []
        super().__init__(self._g_value, self._g_jac, covariance=cov, input_dim=nz,
                         output_dim=self.ng)

    def _eval(self, Z):
        n = Z.shape[0]
        if n not in self._maps:
            self._maps[n] = self._f.map(n)
        v, J = self._maps[n](Z.T)
        return (np.asarray(v).T.copy(),
                np.asarray(J).reshape(self.ng, n, -1).transpose(1, 0, 2).copy())

    def _g_value(self, Z):
        self.calls.append(Z.shape)
        v = self._eval(Z)[0]
        if self.nan_if is not None:
            v[self.nan_if(Z)] = np.nan
        return v

    def _g_jac(self, Z):
        return self._eval(Z)[1]


def solve_single_and_compare(single, x0, X, U, U0, tol: float) -> None:
    """Solve ``single`` (a front of one instance) from ``x0`` and hold a batch instance's
    ``X (N+1, nx)``, ``U (N, nu)``, ``U0 (nu,)`` to it (``tol`` absolute)."""
    u0 = single.solve_for_x0(x0)
    Xs, Us = single.get_solution()
    np.testing.assert_allclose(X, Xs, atol=tol, rtol=0)
    np.testing.assert_allclose(U, Us, atol=tol, rtol=0)
    np.testing.assert_allclose(U0, u0, atol=tol, rtol=0)
