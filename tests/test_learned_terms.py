"""Learned cost and constraint terms reproduce plain acados (issue 18).

Each problem is the cart-pole (N = 20, input bounds, tip constraint) with learned terms
(analytic functions as ``CallableResidualModel``, small MLPs as ``PyTorchResidualModel``),
against plain acados solving the same functions written in CasADi. SQP-RTI: the iterates
(X, U, pi, lam) of every iteration agree to 1e-8 from the same start; SQP at tol 1e-10:
as many RTI iterations as acados' SQP needed give its solution to 1e-8.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from _learned_problems import (
    NX,
    TermDriver,
    add_rows,
    ell_path_ca,
    ell_term_ca,
    init,
    iterate_of,
    mlp,
    mlp_ca,
    mlp_model,
    path_model,
    set_x0,
    terminal_model,
)
from l4acados.build import build_ocp_solver
from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp
from l4acados.learned import LearnedConstraint, LearnedCost

PAR = CartPoleParameters()
N = 20
TOL = 1e-8
X0S = [np.array([0.0, np.pi / 6, 0.0, 0.0]), np.array([0.3, -0.4, 0.5, -0.2])]
HAS_H0 = hasattr(cartpole_ocp().model, "con_h_expr_0")


def base(cost="NONLINEAR_LS", typ="SQP_RTI", **kw):
    ocp = cartpole_ocp(PAR, N=N, nlp_solver_type=typ, cost=cost, **kw)
    ocp.solver_options.tol = 1e-10
    ocp.solver_options.nlp_solver_max_iter = 200
    return ocp


# --------------------------------------------------------------------------- problems
# each: (nominal OCP factory, terms factory, reference(ocp) modifying a nominal OCP)
NET_INIT = mlp(5, 1, seed=1)
NET_TERM = mlp(4, 2, seed=2)
NET_EXT = mlp(4, 1, seed=3)
NET_CON = mlp(4, 1, seed=4, scale=0.5)


def nls_terms():
    return [LearnedCost(path_model(), rows=[1, 3]),
            LearnedCost(mlp_model(NET_INIT), rows=[0], stage="initial"),
            # rows out of order: output 0 goes to row 1, output 1 to row 0
            LearnedCost(mlp_model(NET_TERM), rows=[1, 0], stage="terminal")]


def nls_reference(ocp):
    m, c = ocp.model, ocp.cost
    x, u = m.x, m.u
    y = add_rows(m.cost_y_expr, [1, 3], ell_path_ca(x, u))
    m.cost_y_expr = y
    c.cost_type_0, c.W_0, c.yref_0 = "NONLINEAR_LS", c.W, c.yref
    m.cost_y_expr_0 = add_rows(y, [0], mlp_ca(NET_INIT, ca.vertcat(x, u)))
    m.cost_y_expr_e = add_rows(m.cost_y_expr_e, [1, 0], mlp_ca(NET_TERM, x))


def conl_ocp(typ="SQP_RTI"):
    ocp = base("NONLINEAR_LS", typ)
    m, c = ocp.model, ocp.cost
    r = ca.SX.sym("r", 5)
    W = ca.DM(c.W)
    c.cost_type = "CONVEX_OVER_NONLINEAR"
    m.cost_r_in_psi_expr = r
    m.cost_psi_expr = 0.5 * ca.mtimes([r.T, W, r]) + 50.0 * r[1] ** 4
    c.cost_type_e = "LINEAR_LS"
    c.Vx_e = np.eye(NX)
    return ocp


def conl_terms():
    return [LearnedCost(path_model(), rows=[0, 2]),
            LearnedCost(terminal_model(), rows=[1], stage="terminal")]


def conl_reference(ocp):
    m, c = ocp.model, ocp.cost
    m.cost_y_expr = add_rows(m.cost_y_expr, [0, 2], ell_path_ca(m.x, m.u))
    c.cost_type_e = "NONLINEAR_LS"
    m.cost_y_expr_e = add_rows(m.x, [1], ell_term_ca(m.x))


def ext_terms():
    return [LearnedCost(path_model(rows=[1])),
            LearnedCost(mlp_model(NET_EXT), stage="terminal")]


def ext_reference(ocp):
    m = ocp.model
    x, u = m.x, m.u
    c0, ce = m.cost_expr_ext_cost, m.cost_expr_ext_cost_e
    m.cost_expr_ext_cost = c0 + ell_path_ca(x, u)[1]
    m.cost_expr_ext_cost_custom_hess = ca.hessian(c0, ca.vertcat(u, x))[0]
    m.cost_expr_ext_cost_e = ce + mlp_ca(NET_EXT, x)
    m.cost_expr_ext_cost_custom_hess_e = ca.hessian(ce, x)[0]


def hard_terms():
    return [LearnedCost(path_model(rows=[0]), rows=[0]),  # LINEAR_LS -> NONLINEAR_LS, stage 0 too
            LearnedConstraint(path_model(rows=[1]), rows=[0]),
            LearnedConstraint(mlp_model(NET_CON), stage="terminal", upper=0.05,
                              lower=-0.3)]


def hard_reference(ocp):
    m, c = ocp.model, ocp.cost
    x, u = m.x, m.u
    c.cost_type = "NONLINEAR_LS"
    m.cost_y_expr = add_rows(ca.vertcat(x, u), [0], ell_path_ca(x, u)[0])
    if HAS_H0:  # path constraints act on stages 1..N-1; stage 0 has its own (none)
        pass
    m.con_h_expr = m.con_h_expr + ell_path_ca(x, u)[1]
    m.con_h_expr_e = ca.vertcat(m.con_h_expr_e, mlp_ca(NET_CON, x))
    ocp.constraints.lh_e = np.array([-2.0, -0.3])
    ocp.constraints.uh_e = np.array([2.0, 0.05])


VMAX = 0.9


def soft_ocp(typ):
    """A soft bound on ω (its slack comes before those of h in acados' order). (A soft
    input bound would do too, but there acados' own SQP and SQP-RTI converge to different
    points on the PyPI acados.)"""
    ocp = base("NONLINEAR_LS", typ)
    ocp.constraints.idxbx = np.array([3])
    ocp.constraints.lbx, ocp.constraints.ubx = np.array([-3.0]), np.array([3.0])
    ocp.constraints.idxsbx = np.array([0])
    ocp.cost.Zl, ocp.cost.Zu = np.array([20.0]), np.array([20.0])
    ocp.cost.zl, ocp.cost.zu = np.array([5.0]), np.array([5.0])
    return ocp


def soft_terms():
    return [LearnedConstraint(path_model(rows=[1]), lower=-VMAX, upper=VMAX, soft=True,
                              Zu=50.0, zu=2.0),
            LearnedConstraint(terminal_model(), rows=[0], stage="terminal", soft=True,
                              Zl=10.0, Zu=10.0, zl=1.0, zu=1.0)]


def soft_reference(ocp):
    m, con, c = ocp.model, ocp.constraints, ocp.cost
    x, u = m.x, m.u
    m.con_h_expr = ca.vertcat(m.con_h_expr, ell_path_ca(x, u)[1])
    con.lh = np.array([-2.0, -VMAX])
    con.uh = np.array([2.0, VMAX])
    con.idxsh = np.array([1])
    c.Zl, c.Zu, c.zl, c.zu = (np.array([20.0, 0.0]), np.array([20.0, 50.0]),
                              np.array([5.0, 0.0]), np.array([5.0, 2.0]))
    m.con_h_expr_e = m.con_h_expr_e + ell_term_ca(x)
    con.idxsh_e = np.array([0])
    c.Zl_e, c.Zu_e, c.zl_e, c.zu_e = (np.array([10.0]),) * 2 + (np.array([1.0]),) * 2


def initial_terms():
    return [LearnedConstraint(path_model(rows=[0]), stage="initial", lower=-1.0, upper=1.0)]


def initial_reference(ocp):
    m, con = ocp.model, ocp.constraints
    m.con_h_expr_0 = ell_path_ca(m.x, m.u)[0]
    con.lh_0, con.uh_0 = np.array([-1.0]), np.array([1.0])


PROBLEMS = {
    "nls": (lambda typ: base("NONLINEAR_LS", typ), nls_terms, nls_reference),
    "conl": (conl_ocp, conl_terms, conl_reference),
    "external": (lambda typ: base("EXTERNAL", typ), ext_terms, ext_reference),
    "hard_h": (lambda typ: base("LINEAR_LS", typ), hard_terms, hard_reference),
    "soft_h": (soft_ocp, soft_terms, soft_reference),
}
if HAS_H0:  # initial-stage nonlinear constraints (con_h_expr_0): acados >= 0.4
    PROBLEMS["initial_h"] = (lambda typ: base("NONLINEAR_LS", typ), initial_terms,
                             initial_reference)


def reference_ocp(name, typ):
    make, _, modify = PROBLEMS[name]
    ocp = make(typ)
    ocp.model.name = f"ref_{name}"
    modify(ocp)
    return ocp


def assert_same_iterate(a, b):
    """X, U to 1e-8; multipliers pi, lam to 1e-8 relative to their largest entry (the
    cart-pole's weights of 2e3 make them O(1e3))."""
    for got, want, name in zip(a, b, ("X", "U", "pi", "lam"), strict=True):
        scale = 1.0 if name in ("X", "U") else max(1.0, float(np.abs(want).max()))
        np.testing.assert_allclose(got, want, atol=TOL * scale, rtol=0, err_msg=name)


@pytest.fixture(scope="module")
def solvers():
    cache = {}

    def get(name, which):
        if (name, which) not in cache:
            make, terms, _ = PROBLEMS[name]
            if which.startswith("learned"):
                cache[(name, which)] = TermDriver(make("SQP_RTI"), terms())
            else:
                cache[(name, which)] = build_ocp_solver(reference_ocp(name, which),
                                                        use_cython=False)[0]
        return cache[(name, which)]

    return get


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_rti_iterates_equal_plain_acados(solvers, name):
    drv, ref = solvers(name, "learned"), solvers(name, "SQP_RTI")
    active = 0
    for x0 in X0S:
        for s in (drv.solver, ref):
            init(s, N, x0)
            set_x0(s, x0)
        for _ in range(6):
            st = drv.iterate()
            assert ref.solve() == st
            a, b = iterate_of(drv.solver, N), iterate_of(ref, N)
            assert_same_iterate(a, b)
            active += int(np.sum(np.abs(b[3]) > 1e-6))
    assert active > 0  # some constraint (bounds, h) is active
    if name == "soft_h":  # the soft rows are violated (slacks at work)
        assert max(np.abs(ref.get(k, "su")).max() for k in range(1, N + 1)) > 1e-3
    if name == "initial_h":  # |0.05 F_0 + ...| <= 1 holds F_0 below the input bound 40
        assert abs(ref.get(0, "u")[0]) < 25.0


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_sqp_solution_equals_plain_acados(solvers, name):
    """acados' SQP (tol 1e-10) and as many learned RTI iterations give one solution."""
    drv, ref = solvers(name, "learned_sqp"), solvers(name, "SQP")
    for f in ("stat", "eq", "ineq", "comp"):  # acados' SQP gives its QPs the NLP tolerances
        drv.solver.options_set(f"qp_tol_{f}", 1e-10)
    x0 = X0S[0]
    for s in (drv.solver, ref):
        init(s, N, x0)
        set_x0(s, x0)
    assert ref.solve() == 0
    n_iter = int(np.ravel(ref.get_stats("sqp_iter"))[0])
    assert 2 <= n_iter < 200
    for _ in range(n_iter):
        assert drv.iterate() == 0
    assert_same_iterate(iterate_of(drv.solver, N), iterate_of(ref, N))
    # converged: one more iteration does not move the iterate
    before = iterate_of(drv.solver, N)
    drv.iterate()
    assert_same_iterate(iterate_of(drv.solver, N), before)
