"""Learned cost and constraint terms with ``hessian_approx="EXACT"`` (issue 19): problems
written twice, as l4acados terms and as plain acados with the same functions in CasADi.

The plant is the damped pendulum-like ``x = (p, v)``, ``u = F`` of ``test_exact_hessian``
(its exact Hessian converges quadratically; the cart-pole's needs regularization and
linearly converging SQP, whose iteration counts rounding decides). Learned functions: an
analytic one as a :class:`CallableResidualModel` whose Jacobian and Hessian are CasADi's
derivatives of the same expression evaluated row by row, and small tanh MLPs
(:class:`PyTorchResidualModel`, traced Hessian) with the same weights in CasADi.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from _learned_problems import add_rows, mlp, mlp_ca, mlp_model
from l4acados import acados_template
from l4acados.learned import LearnedConstraint, LearnedCost
from l4acados.models import CallableResidualModel

N = 20
TF = 2.0
FMAX = 1.0
VMAX = 0.9
X0 = np.array([1.5, 0.0])
NX, NU = 2, 1
HAS_H0 = hasattr(acados_template().AcadosModel(), "con_h_expr_0")


def f_nominal(x, u):
    return ca.vertcat(x[1], u[0] - 0.8 * ca.sin(x[0]) - 0.1 * x[1])


# ------------------------------------------------------------ analytic learned functions
def l_path(z):
    p, v, F = z[0], z[1], z[2]
    return ca.vertcat(0.3 * ca.sin(p) * v + 0.3 * F ** 2 * p, 0.4 * v ** 2 - 0.3 * ca.cos(p) * F)


def l_term(x):
    return 0.8 * ca.sin(x[0]) * x[1] + 0.5 * x[0] ** 2 * x[1]


def l_con(z):
    p, v, F = z[0], z[1], z[2]
    return -v + 0.2 * ca.sin(p) * F + 0.1 * p ** 2


class CasadiModel(CallableResidualModel):
    """``ℓ(z)`` with its Jacobian and Hessian from CasADi, row by row; counts the Hessian
    requests; ``hess_scale`` corrupts the Hessian (for the tests that show the curvature
    matters); ``hess_skew`` adds ``hess_skew (E - Eᵀ)`` to every output's Hessian, ``E`` the
    strictly upper triangle of ones: a part the Taylor term ``½ Δzᵀ Ĥ Δz`` does not see."""

    def __init__(self, expr, d: int, hess_scale: float = 1.0, hess_skew: float = 0.0):
        z = ca.SX.sym("z", d)
        e = expr(z)
        m = int(e.shape[0])
        H = ca.vertcat(*[ca.reshape(ca.hessian(e[i], z)[0], 1, d * d) for i in range(m)])
        self._f = ca.Function("f", [z], [e, ca.jacobian(e, z), H])
        self.m, self.d, self.hessian_calls, self.hess_scale = m, d, 0, hess_scale

        def fun(Z):
            return np.array([np.asarray(self._f(r)[0]).ravel() for r in Z])

        def jac(Z):
            return np.array([np.asarray(self._f(r)[1]) for r in Z])

        E = np.triu(np.ones((d, d)), 1)
        skew = hess_skew * (E - E.T)

        def hess(Z):
            self.hessian_calls += 1
            out = np.array([np.asarray(self._f(r)[2]).reshape(m, d, d) for r in Z])
            return self.hess_scale * out + skew

        super().__init__(fun, jac, hessian=hess, input_dim=d, output_dim=m)


# ------------------------------------------------------------------------- the MLPs
NET_INIT = mlp(3, 1, seed=11, scale=0.8)
NET_TERM = mlp(2, 2, seed=12, scale=0.8)
NET_VALUE = mlp(2, 1, seed=13, scale=1.0)
NET_CON = mlp(2, 1, seed=14, scale=0.5)


# ---------------------------------------------------------------------- the nominal OCP
def plant_ocp(typ: str, name: str, *, hessian_approx: str = "EXACT",
              regularize: str | None = None):
    """The plant without a cost: swing it from p = 1.5 to rest, |F| <= FMAX and v <= VMAX
    (both active); RK4, HPIPM, SQP options of the EXACT tests (also used by
    ``test_exact_hessian``)."""
    at = acados_template()
    ocp = at.AcadosOcp()
    m = at.AcadosModel()
    m.name = name
    m.x, m.u, m.xdot = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("xdot", 2)
    m.f_expl_expr = f_nominal(m.x, m.u)
    m.f_impl_expr = m.xdot - m.f_expl_expr
    ocp.model = m
    ocp.dims.N = N
    con = ocp.constraints
    con.lbu, con.ubu, con.idxbu = np.array([-FMAX]), np.array([FMAX]), np.array([0])
    con.lbx, con.ubx, con.idxbx = np.array([-VMAX]), np.array([VMAX]), np.array([1])
    con.x0 = X0
    so = ocp.solver_options
    so.tf = TF
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.integrator_type = "ERK"
    so.sim_method_num_stages, so.sim_method_num_steps = 4, 1
    so.nlp_solver_type = typ
    so.hessian_approx = hessian_approx
    if regularize is not None:
        so.regularize_method = regularize
    so.nlp_solver_max_iter = 200
    so.qp_solver_iter_max = 100
    so.tol = 1e-8
    return ocp


def base_ocp(typ: str, name: str, cost: str = "NONLINEAR_LS", *, exact_hess_cost: int = 1,
             exact_hess_constr: int = 1, hessian_approx: str = "EXACT",
             regularize: str | None = None):
    """:func:`plant_ocp` with the quadratic cost (least squares, or ``EXTERNAL``)."""
    ocp = plant_ocp(typ, name, hessian_approx=hessian_approx, regularize=regularize)
    m = ocp.model
    W, We = np.diag([10.0, 1.0, 0.1]), np.diag([10.0, 1.0])
    c = ocp.cost
    if cost == "EXTERNAL":
        c.cost_type = c.cost_type_e = "EXTERNAL"
        z = ca.vertcat(m.x, m.u)
        m.cost_expr_ext_cost = 0.5 * ca.mtimes([z.T, ca.DM(W), z])
        m.cost_expr_ext_cost_e = 0.5 * ca.mtimes([m.x.T, ca.DM(We), m.x])
    else:
        c.cost_type = c.cost_type_e = "NONLINEAR_LS"
        m.cost_y_expr, m.cost_y_expr_e = ca.vertcat(m.x, m.u), m.x
        c.W, c.W_e = W, We
        c.yref, c.yref_e = np.zeros(3), np.zeros(2)
    ocp.solver_options.exact_hess_cost = exact_hess_cost
    ocp.solver_options.exact_hess_constr = exact_hess_constr
    return ocp


# --------------------------------------------------------------------------- problems
# each: (cost type, terms factory (models) -> list, reference(ocp) with the same in CasADi,
# nominal modifier (what the user's OCP has before the terms), extra base_ocp options)
def nls_terms(scale=1.0):
    return [LearnedCost(CasadiModel(l_path, 3, scale), rows=[0, 1]),
            LearnedCost(mlp_model(NET_INIT), rows=[2], stage="initial"),
            LearnedCost(mlp_model(NET_TERM), rows=[0, 1], stage="terminal")]


def nls_reference(ocp):
    m, c = ocp.model, ocp.cost
    x, u = m.x, m.u
    z = ca.vertcat(x, u)
    y = add_rows(m.cost_y_expr, [0, 1], l_path(z))
    m.cost_y_expr = y
    c.cost_type_0, c.W_0, c.yref_0 = "NONLINEAR_LS", c.W, c.yref
    m.cost_y_expr_0 = add_rows(y, [2], mlp_ca(NET_INIT, z))
    m.cost_y_expr_e = add_rows(m.cost_y_expr_e, [0, 1], mlp_ca(NET_TERM, x))


def external_nominal(ocp):
    """Custom Hessians (the nominal ones, written by the user; acados' order [u; x])."""
    m = ocp.model
    m.cost_expr_ext_cost_custom_hess = ca.hessian(m.cost_expr_ext_cost,
                                                  ca.vertcat(m.u, m.x))[0]
    m.cost_expr_ext_cost_custom_hess_e = ca.hessian(m.cost_expr_ext_cost_e, m.x)[0]


def external_terms(scale=1.0, skew=0.0):
    return [LearnedCost(CasadiModel(lambda z: l_path(z)[0], 3, scale, skew)),
            LearnedCost(mlp_model(NET_VALUE), stage="terminal")]


def external_reference(ocp):
    m = ocp.model
    x, u = m.x, m.u
    lp = l_path(ca.vertcat(x, u))[0]
    m.cost_expr_ext_cost = m.cost_expr_ext_cost + lp
    m.cost_expr_ext_cost_custom_hess = (m.cost_expr_ext_cost_custom_hess
                                        + ca.hessian(lp, ca.vertcat(u, x))[0])
    ce = m.cost_expr_ext_cost_e
    m.cost_expr_ext_cost_e = ce + mlp_ca(NET_VALUE, x)
    m.cost_expr_ext_cost_custom_hess_e = (ca.hessian(ce, x)[0]
                                          + ca.hessian(mlp_ca(NET_VALUE, x), x)[0])


def conl_nominal(ocp):
    m, c = ocp.model, ocp.cost
    r = ca.SX.sym("r", 3)
    c.cost_type = "CONVEX_OVER_NONLINEAR"
    m.cost_r_in_psi_expr = r
    m.cost_psi_expr = 0.5 * ca.mtimes([r.T, ca.DM(c.W), r]) + 5.0 * r[0] ** 4


def conl_terms(scale=1.0):
    return [LearnedCost(CasadiModel(l_path, 3, scale), rows=[0, 1])]


def conl_reference(ocp):
    m = ocp.model
    m.cost_y_expr = add_rows(m.cost_y_expr, [0, 1], l_path(ca.vertcat(m.x, m.u)))


H_UP = 0.85  #: the learned path constraint's upper bound (active)
HE = 0.1  #: the terminal constraint's upper bound (active)


def hard_nominal(ocp):
    m, con = ocp.model, ocp.constraints
    m.con_h_expr_e = m.x[0]
    con.lh_e, con.uh_e = np.array([-1.0]), np.array([HE])


def hard_terms(scale=1.0):
    return [LearnedConstraint(CasadiModel(l_con, 3, scale), lower=-5.0, upper=H_UP),
            LearnedConstraint(mlp_model(NET_CON), rows=[0], stage="terminal")]


def hard_reference(ocp):
    m, con = ocp.model, ocp.constraints
    x, u = m.x, m.u
    m.con_h_expr = l_con(ca.vertcat(x, u))
    con.lh, con.uh = np.array([-5.0]), np.array([H_UP])
    m.con_h_expr_e = m.con_h_expr_e + mlp_ca(NET_CON, x)


def soft_nominal(ocp):
    hard_nominal(ocp)


S_UP = 0.65  #: the soft path constraint's upper bound (violated: slacks at work)


def soft_terms(scale=1.0):
    return [LearnedConstraint(CasadiModel(l_con, 3, scale), lower=-5.0, upper=S_UP, soft=True,
                              Zu=20.0, zu=1.0),
            LearnedConstraint(CasadiModel(l_term, 2, scale), rows=[0], stage="terminal",
                              soft=True, Zl=50.0, Zu=50.0, zl=1.0, zu=1.0)]


def soft_reference(ocp):
    m, con, c = ocp.model, ocp.constraints, ocp.cost
    x, u = m.x, m.u
    m.con_h_expr = l_con(ca.vertcat(x, u))
    con.lh, con.uh = np.array([-5.0]), np.array([S_UP])
    con.idxsh = np.array([0])
    con.lsh, con.ush = np.zeros(1), np.zeros(1)
    c.Zl, c.Zu, c.zl, c.zu = np.zeros(1), np.array([20.0]), np.zeros(1), np.array([1.0])
    m.con_h_expr_e = m.con_h_expr_e + l_term(x)
    con.idxsh_e = np.array([0])
    con.lsh_e, con.ush_e = np.zeros(1), np.zeros(1)
    c.Zl_e, c.Zu_e, c.zl_e, c.zu_e = (np.array([50.0]),) * 2 + (np.array([1.0]),) * 2


def l_init(z):
    p, v, F = z[0], z[1], z[2]
    return F + 0.3 * ca.sin(p) * v + 0.2 * p * F ** 2


def initial_terms(scale=1.0):
    return [LearnedConstraint(CasadiModel(l_init, 3, scale), stage="initial", lower=-0.5,
                              upper=1.0)]


def initial_reference(ocp):
    m, con = ocp.model, ocp.constraints
    m.con_h_expr_0 = l_init(ca.vertcat(m.x, m.u))
    con.lh_0, con.uh_0 = np.array([-0.5]), np.array([1.0])


#: the closed loop's initial state per problem (from X0 the hard constraints' second QP is
#: infeasible for plain acados already)
START = {"hard_h": np.array([1.0, 0.2])}


def _none(ocp):
    return None


PROBLEMS = {
    "nls": ("NONLINEAR_LS", nls_terms, nls_reference, _none, {}),
    "external": ("EXTERNAL", external_terms, external_reference, external_nominal, {}),
    # acados allows CONVEX_OVER_NONLINEAR with EXACT only with exact_hess_cost = 0
    "conl": ("NONLINEAR_LS", conl_terms, conl_reference, conl_nominal,
             {"exact_hess_cost": 0}),
    "hard_h": ("NONLINEAR_LS", hard_terms, hard_reference, hard_nominal, {}),
    "soft_h": ("NONLINEAR_LS", soft_terms, soft_reference, soft_nominal, {}),
}
if HAS_H0:  # initial-stage nonlinear constraints (con_h_expr_0): acados >= 0.4
    PROBLEMS["initial_h"] = ("NONLINEAR_LS", initial_terms, initial_reference, _none, {})


def nominal_ocp(name: str, typ: str, tag: str = "", **kw):
    cost, _, _, nominal, opts = PROBLEMS[name]
    ocp = base_ocp(typ, f"exht_{name}_{typ}{tag}".lower(), cost, **{**opts, **kw})
    nominal(ocp)
    return ocp


def reference_ocp(name: str, typ: str, tag: str = "", **kw):
    ocp = nominal_ocp(name, typ, "_ref" + tag, **kw)
    PROBLEMS[name][2](ocp)
    return ocp


def _rk4(x, u, h):
    k1 = f_nominal(x, u)
    k2 = f_nominal(x + h / 2 * k1, u)
    k3 = f_nominal(x + h / 2 * k2, u)
    k4 = f_nominal(x + h * k3, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


_X, _U = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
_F = ca.Function("F", [_X, _U], [_rk4(_X, _U, TF / N)])


def plant_step(x, u):
    return np.asarray(_F(x, u)).ravel()
