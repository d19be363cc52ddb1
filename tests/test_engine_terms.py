"""User terms through the engine: transformed at build time, evaluated with the dynamics
residual's model in ONE call per iteration, packed into path and terminal stage parameters.

The test term is a learned constraint affine at the iterate, ``h(z) ≈ ĥ + Ĥ (z − ẑ)`` of the
residual's second output ``g_1(z) = B v + C F cos θ``, on the path stages and (with
``z = [x_N, 0]``) on the terminal stage. Under a Gauss-Newton Hessian acados linearizes a
CasADi constraint the same way, so the controller with the term must follow exactly the
iterates of the controller whose OCP has ``g_1`` written in CasADi (SQP at tol 1e-10, both
constraints active).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from _analytic_residual import B_, B_RES, C_, g_jac, g_numpy
from l4acados import BatchResidualLearningMPC, ResidualLearningMPC
from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp, cartpole_rk4
from l4acados.models import CallableResidualModel
from l4acados.terms import Term

PAR = CartPoleParameters()
N = 15
X0 = np.array([0.0, 0.5, 0.0, 0.0])
PATH_BOUND = 0.12  # |g_1(z)| <= 0.12 on the path: active at the first stages
V_END = 1.02  # terminal: g_1([x_N, 0]) = B v_N <= B * V_END, i.e. v_N >= V_END: active


class Counting(CallableResidualModel):
    """The analytic residual, recording the row count of every call."""

    def __init__(self):
        super().__init__(g_numpy, g_jac, input_dim=5, output_dim=2)
        self.rows: list[int] = []

    def _evaluate(self, z, *, jacobian, covariance):
        self.rows.append(z.shape[0])
        return super()._evaluate(z, jacobian=jacobian, covariance=covariance)


class LearnedConstraint(Term):
    """``ĥ + Ĥ (z − ẑ)`` of output 1 of ``model`` as one more ``con_h`` row (path stages
    ``0..N-1``) or ``con_h_e`` row (``terminal``, ``z = [x_N, 0]``)."""

    def __init__(self, model, terminal: bool, lower: float, upper: float):
        self.model, self.terminal = model, terminal
        self.stages = (N,) if terminal else tuple(range(N))
        self.lower, self.upper = lower, upper
        self.name = "lc_e" if terminal else "lc"

    def transform(self, ocp, builder):
        m, c = ocp.model, ocp.constraints
        h, H, zh = (builder.add(f"{self.name}_h", 1), builder.add(f"{self.name}_H", 5),
                    builder.add(f"{self.name}_z", 5))
        z = ca.vertcat(m.x, ca.SX.zeros(1)) if self.terminal else ca.vertcat(m.x, m.u)
        expr = h + ca.dot(H, z - zh)
        suffix = "_e" if self.terminal else ""
        setattr(m, f"con_h_expr{suffix}", ca.vertcat(getattr(m, f"con_h_expr{suffix}"), expr))
        for b, v in (("lh", self.lower), ("uh", self.upper)):
            setattr(c, b + suffix, np.append(getattr(c, b + suffix), v))

    def bind(self, layout):
        self.sl = (layout[f"{self.name}_h"], layout[f"{self.name}_H"], layout[f"{self.name}_z"])

    def inputs(self, X, U):
        if self.terminal:
            return np.concatenate([X[:, N], np.zeros((X.shape[0], 1))], axis=1)
        return np.concatenate([X[:, :N], U], axis=2).reshape(-1, 5)

    def pack(self, P, X, U, inputs, evaluation):
        n, k = P.shape[0], len(self.stages)
        h, H, zh = self.sl
        st = list(self.stages)
        P[:, st, h] = evaluation.value[:, 1].reshape(n, k, 1)
        P[:, st, H] = evaluation.jacobian[:, 1, :].reshape(n, k, 5)
        P[:, st, zh] = inputs.reshape(n, k, 5)


def _ocp(typ: str, casadi_constraint: bool):
    ocp = cartpole_ocp(PAR, N=N, nlp_solver_type=typ, fmax=12.0, name="terms_cp")
    ocp.solver_options.nlp_solver_max_iter = 200
    if casadi_constraint:  # the reference: the same function written in CasADi
        m, c = ocp.model, ocp.constraints
        x, u = m.x, m.u
        m.con_h_expr = ca.vertcat(m.con_h_expr, B_ * x[2] + C_ * u[0] * ca.cos(x[1]))
        m.con_h_expr_e = ca.vertcat(m.con_h_expr_e, B_ * x[2])
        c.lh, c.uh = np.append(c.lh, -PATH_BOUND), np.append(c.uh, PATH_BOUND)
        c.lh_e, c.uh_e = np.append(c.lh_e, -1.0), np.append(c.uh_e, B_ * V_END)
    return ocp


def _terms(model, v_end=V_END, path=PATH_BOUND):
    return [LearnedConstraint(model, False, -path, path),
            LearnedConstraint(model, True, -1.0, B_ * v_end)]


@pytest.fixture(scope="module")
def pair():
    model = Counting()
    ours = ResidualLearningMPC(_ocp("SQP", False), B_RES, model, terms=_terms(model))
    ref = ResidualLearningMPC(_ocp("SQP", True), B_RES, Counting())
    for c in (ours, ref):
        for f in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
            c.options_set(f, 1e-10)
    return ours, ref, model


def test_terms_follow_the_casadi_constraint_exactly(pair):
    ours, ref, model = pair
    active_path = active_end = False
    solved = 0
    for x in (X0, 0.9 * X0, 1.1 * X0, 0.8 * X0):
        model.rows.clear()
        for c in (ours, ref):  # each solve from a cold start (the warm QPs fail here)
            c.solver.reset()
        u = ours.solve_for_x0(x, raise_on_failure=False)
        u_ref = ref.solve_for_x0(x, raise_on_failure=False)
        st, st_ref = ours.get_stats(), ref.get_stats()
        assert st["status"] == st_ref["status"]  # HPIPM fails on some: on both alike
        assert st["sqp_iter"] == st_ref["sqp_iter"] >= 1
        X, U = ours.get_solution()
        Xr, Ur = ref.get_solution()
        np.testing.assert_allclose(X, Xr, atol=1e-8, rtol=0)
        np.testing.assert_allclose(U, Ur, atol=1e-8, rtol=0)
        np.testing.assert_allclose(u, u_ref, atol=1e-8, rtol=0)
        # one call per iteration of the shared model on all rows: dynamics N, path N, end 1
        assert model.rows == [2 * N + 1] * len(st["residuals"])
        if st["status"] != 0:
            continue
        solved += 1
        g1 = g_numpy(np.concatenate([X[:N], U], axis=1))[:, 1]
        # (any stage at the bound: acados 0.6 does not constrain stage 0 by con_h_expr)
        active_path |= bool(np.isclose(np.abs(g1), PATH_BOUND, atol=1e-7).any())
        active_end |= bool(np.isclose(X[N, 2], V_END, atol=1e-7))
    assert solved >= 2 and active_path and active_end  # both constraints shape the solution


def test_terminal_block_reaches_acados(pair):
    ours, _, _ = pair
    P = ours.stage_parameters()
    X, _ = ours.get_solution()
    sl = ours.stage_layout
    # the terminal block holds the linearization at the last iterate read (x_N, 0)
    z_end = P[N, sl["lc_e_z"]]
    assert np.all(z_end[4:] == 0.0) and np.abs(z_end[:4]).max() > 0
    np.testing.assert_allclose(P[N, sl["lc_e_h"]], B_ * z_end[2], rtol=1e-12)
    assert np.all(P[:N, sl["lc_e_h"]] == 0.0)  # no terminal block on the path stages


class EvaluationsHook:
    """A batch hook that takes the keyword ``evaluations``."""

    needs_covariance = False

    def __init__(self):
        self.seen: list[dict] = []

    def after_preparation(self, batch, active, Z, evaluation, *, evaluations):
        self.seen.append({type(t).__name__ + str(len(t.stages)): e.value.shape
                          for t, e in evaluations.items()})


def test_batch_with_terms_equals_single_controllers():
    model, hook = Counting(), EvaluationsHook()
    # (loose bounds: the RTI QPs with the active ones fail; their effect is tested above)
    batch = BatchResidualLearningMPC(_ocp("SQP_RTI", False), 2, B_RES, model,
                                     terms=_terms(model, -5.0, 1.0), hooks=[hook], backend="list")
    singles = []
    for _ in range(2):
        m = Counting()
        singles.append(ResidualLearningMPC(_ocp("SQP_RTI", False), B_RES, m,
                                           terms=_terms(m, -5.0, 1.0)))
    X0s = np.array([X0, [0.1, -0.4, 0.0, 0.0]])
    x = X0s.copy()
    for _ in range(6):
        model.rows.clear()
        U0 = batch.solve_for_x0(x)
        assert model.rows == [2 * (2 * N + 1)]  # one call for both instances and all terms
        for i, s in enumerate(singles):
            u = s.solve_for_x0(x[i])
            np.testing.assert_allclose(U0[i], u, atol=1e-10, rtol=0)
            Xb, _ = batch.get_solution()
            np.testing.assert_allclose(Xb[i], s.get_solution()[0], atol=1e-10, rtol=0)
        x = np.array([cartpole_rk4(x[i], U0[i], 1.0 / N, PAR) for i in range(2)])
    assert hook.seen[-1] == {"ResidualDynamics15": (2 * N, 2),
                             "LearnedConstraint15": (2 * N, 2),
                             "LearnedConstraint1": (2, 2)}
