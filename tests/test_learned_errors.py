"""Bad input to learned terms: typed errors naming what was expected and what came, raised
at transform (build) time or in ``pack`` before anything reaches acados (issue 18, item 6);
and the packing of ``n`` instances equals ``n`` packings of one."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from _learned_problems import path_model, terminal_model
from l4acados.errors import NonFiniteError, ShapeError, TermError, UnsupportedOcpError
from l4acados.examples.pendulum.model import cartpole_ocp
from l4acados.learned import LearnedConstraint, LearnedCost
from l4acados.models import CallableResidualModel
from l4acados.models.base import ResidualEvaluation
from l4acados.terms import ParameterBuilder

N = 6


def transformed(term, ocp=None, cost="NONLINEAR_LS", **kw):
    ocp = cartpole_ocp(N=N, cost=cost, **kw) if ocp is None else ocp
    builder = ParameterBuilder(ocp.model.x, 0)
    term.transform(ocp, builder)
    term.bind(builder.layout())
    return ocp, builder.layout()


def const_model(m, d=5, value=0.0):
    return CallableResidualModel(lambda z: np.full((z.shape[0], m), value),
                                 lambda z: np.zeros((z.shape[0], m, d)), input_dim=d,
                                 output_dim=m)


def test_rows_out_of_range():
    with pytest.raises(TermError, match=r"indices in \[0, 5\).*got \[1, 7\].*out of range: \[7\]"):
        transformed(LearnedCost(path_model(), rows=[1, 7]))
    with pytest.raises(TermError, match=r"indices in \[0, 1\).*con_h_expr_e"):
        transformed(LearnedConstraint(terminal_model(), rows=[3], stage="terminal"))


def test_rows_repeated_or_not_integers():
    with pytest.raises(TermError, match=r"distinct.*\[2, 2\].*repeated: \[2\]"):
        LearnedCost(path_model(), rows=[2, 2])
    with pytest.raises(TermError, match="integers"):
        LearnedCost(path_model(), rows=[0.5, 1.0])
    with pytest.raises(TermError, match="non-empty"):
        LearnedCost(path_model(), rows=[])


def test_output_size_not_matching_rows():
    with pytest.raises(ShapeError, match=r"output size expected 1 .*got output_dim = 2"):
        transformed(LearnedCost(path_model(), rows=[3]))
    with pytest.raises(ShapeError, match=r"output size expected 5 .*got output_dim = 2"):
        transformed(LearnedCost(path_model()))  # rows=None: all 5 rows of y
    # a model that does not say its size: caught when its value is packed
    free = CallableResidualModel(lambda z: np.zeros((z.shape[0], 3)))
    term = LearnedCost(free, rows=[0, 1])
    ocp, layout = transformed(term)
    X, U = np.zeros((1, N + 1, 4)), np.zeros((1, N, 1))
    P = np.zeros((1, N + 1, layout.np_total))
    inp = term.inputs(X, U)
    with pytest.raises(ShapeError, match=r"value expected shape \(6, 2\).*got \(6, 3\)"):
        term.pack(P, X, U, inp, free.evaluate(inp))


def test_input_width_not_matching_stage():
    with pytest.raises(ShapeError, match=r"input width expected 4 \(x \(terminal stage\)\)"
                                         r".*input_dim = 5"):
        transformed(LearnedCost(const_model(1, d=5), rows=[0], stage="terminal"))
    with pytest.raises(ShapeError, match=r"input width expected 5 \(z = \[x, u\]\)"):
        transformed(LearnedConstraint(const_model(1, d=4), rows=[0]))


def test_stage_without_such_cost_or_constraint():
    with pytest.raises(UnsupportedOcpError, match="no nonlinear constraint.*con_h_expr_e"
                                                  ".*lower/upper"):
        transformed(LearnedConstraint(terminal_model(), stage="terminal"),
                    with_nonlinear_constraint=False)
    ocp = cartpole_ocp(N=N, cost="LINEAR_LS")
    ocp.cost.W_e = np.zeros((0, 0))
    ocp.cost.Vx_e = np.zeros((0, 4))
    ocp.cost.yref_e = np.zeros(0)
    with pytest.raises(UnsupportedOcpError, match=r"no least-squares cost rows \(ny_e = 0\)"):
        transformed(LearnedCost(terminal_model(), stage="terminal"), ocp)


def test_cost_type_that_cannot_take_the_term():
    with pytest.raises(TermError, match=r"EXTERNAL cost is scalar.*None or \[0\], got \[1\]"):
        transformed(LearnedCost(const_model(1), rows=[1]), cost="EXTERNAL")
    ocp = cartpole_ocp(N=N, cost="EXTERNAL")
    ocp.cost.cost_ext_fun_type = "generic"
    with pytest.raises(UnsupportedOcpError, match="cost_ext_fun_type expected 'casadi'"):
        transformed(LearnedCost(const_model(1)), ocp)
    ocp = cartpole_ocp(N=N)
    try:
        ocp.cost.cost_type_e = "AUTO"  # acados >= 0.4 detects the type at build time
    except Exception:  # noqa: BLE001 - the acados before 0.4 has no AUTO
        return
    with pytest.raises(UnsupportedOcpError, match="cost_type_e expected one of"):
        transformed(LearnedCost(terminal_model(), rows=[0], stage="terminal"), ocp)


def test_nan_from_a_learned_term():
    model = const_model(1, value=np.nan)
    term = LearnedConstraint(model, rows=[0])
    ocp, layout = transformed(term)
    X, U = np.zeros((2, N + 1, 4)), np.zeros((2, N, 1))
    P = np.zeros((2, N + 1, layout.np_total))
    inp = term.inputs(X, U)
    with pytest.raises(NonFiniteError, match="expected finite"):
        model.evaluate(inp)  # the model contract catches it on the engine's call
    bad = np.zeros((inp.shape[0], 1))
    bad[3, 0] = np.inf  # instance 0's 4th stage
    with pytest.raises(NonFiniteError, match=r"returned inf at stage \d+, instance 0"):
        term.pack(P, X, U, inp, ResidualEvaluation(bad, None))
    assert not P.any()  # nothing was written


def test_bad_arguments():
    with pytest.raises(ValueError, match="stage expected one of 'path', 'initial', "
                                         "'terminal', got 'final'"):
        LearnedCost(path_model(), stage="final")
    with pytest.raises(TypeError, match="expected a ResidualModel"):
        LearnedCost(lambda z: z)
    with pytest.raises(TermError, match="lower=upper=None"):
        LearnedConstraint(path_model(rows=[0]), rows=[0], upper=1.0)
    with pytest.raises(TermError, match="soft=False"):
        LearnedConstraint(path_model(rows=[0]), rows=[0], Zl=1.0)
    with pytest.raises(ValueError, match="positive slack penalties"):
        transformed(LearnedConstraint(path_model(rows=[0]), rows=[0], soft=True))
    with pytest.raises(ShapeError, match=r"Zu expected a scalar or shape \(1,\)"):
        transformed(LearnedConstraint(path_model(rows=[0]), rows=[0], soft=True,
                                      Zu=[1.0, 2.0]))
    with pytest.raises(ValueError, match="lower <= upper"):
        transformed(LearnedConstraint(path_model(rows=[0]), lower=1.0, upper=0.0))


def test_initial_constraint_needs_con_h_expr_0():
    ocp = cartpole_ocp(N=N)
    term = LearnedConstraint(path_model(rows=[0]), stage="initial", upper=1.0)
    if hasattr(ocp.model, "con_h_expr_0"):
        transformed(term, ocp)
        assert term.stages == (0,) and ocp.model.con_h_expr_0.shape == (1, 1)
    else:
        with pytest.raises(UnsupportedOcpError, match=r"con_h_expr_0.*acados >= 0\.4"):
            transformed(term, ocp)


def test_stages_of_each_term():
    has_h0 = hasattr(cartpole_ocp().model, "con_h_expr_0")
    t = LearnedCost(path_model(rows=[0]), rows=[2])
    transformed(t)  # no cost_type_0: acados applies the path cost at stage 0
    assert t.stages == tuple(range(N))
    ocp = cartpole_ocp(N=N)
    ocp.cost.cost_type_0 = "NONLINEAR_LS"
    ocp.cost.W_0, ocp.cost.yref_0 = ocp.cost.W, ocp.cost.yref
    ocp.model.cost_y_expr_0 = ocp.model.cost_y_expr
    t = LearnedCost(path_model(rows=[0]), rows=[2])
    transformed(t, ocp)
    assert t.stages == tuple(range(1, N))
    t = LearnedConstraint(path_model(rows=[0]), rows=[0])
    transformed(t)
    assert t.stages == tuple(range(1 if has_h0 else 0, N))
    t = LearnedConstraint(terminal_model(), stage="terminal", upper=1.0)
    ocp, _ = transformed(t)
    assert t.stages == (N,) and t.rows == (1,) and t.appended
    np.testing.assert_array_equal(ocp.constraints.uh_e, [2.0, 1.0])
    np.testing.assert_array_equal(ocp.constraints.lh_e, [-2.0, -1e10])


def test_path_and_initial_cost_terms_commute():
    """With the initial cost inherited from the path, a path term acts on stage 0 too,
    whichever term is transformed first."""
    def build(order):
        ocp = cartpole_ocp(N=N, cost="LINEAR_LS")
        b = ParameterBuilder(ocp.model.x, 0)
        terms = {"path": LearnedCost(path_model(), rows=[0, 4]),
                 "initial": LearnedCost(path_model(rows=[0]), rows=[1], stage="initial")}
        for k in order:
            terms[k].transform(ocp, b)
        return ocp, terms

    a, ta = build(["path", "initial"])
    b, tb = build(["initial", "path"])
    for ocp in (a, b):
        assert ocp.cost.cost_type_0 == "NONLINEAR_LS" and ocp.cost.cost_type == "NONLINEAR_LS"
    assert ta["path"].stages == tb["path"].stages == tuple(range(N))
    syms = lambda e: sorted(str(s) for s in ca.symvar(e))  # noqa: E731
    assert syms(a.model.cost_y_expr_0) == syms(b.model.cost_y_expr_0)
    assert any("cost_path" in s for s in syms(a.model.cost_y_expr_0))
    assert any("cost_initial" in s for s in syms(a.model.cost_y_expr_0))


def test_batched_pack_equals_one_instance_at_a_time():
    rng = np.random.default_rng(0)
    n = 3
    terms = [LearnedCost(path_model(), rows=[1, 3]),
             LearnedConstraint(terminal_model(), rows=[0], stage="terminal")]
    ocp = cartpole_ocp(N=N)
    b = ParameterBuilder(ocp.model.x, 2)
    for t in terms:
        t.transform(ocp, b)
    layout = b.layout()
    for t in terms:
        t.bind(layout)
    X, U = rng.normal(size=(n, N + 1, 4)), rng.normal(size=(n, N, 1))
    P = np.zeros((n, N + 1, layout.np_total))
    for t in terms:
        inp = t.inputs(X, U)
        t.pack(P, X, U, inp, t.model.evaluate(inp))
    for i in range(n):
        Pi = np.zeros((1, N + 1, layout.np_total))
        for t in terms:
            inp = t.inputs(X[i:i + 1], U[i:i + 1])
            t.pack(Pi, X[i:i + 1], U[i:i + 1], inp, t.model.evaluate(inp))
        np.testing.assert_array_equal(P[i], Pi[0])
    # the blocks hold what the model says at the iterate
    t = terms[0]
    sl = layout[t._names[0]]
    z = np.concatenate([X[1, 2], U[1, 2]])[None]
    np.testing.assert_allclose(P[1, 2, sl], t.model.evaluate(z).value[0])
    np.testing.assert_allclose(P[1, 2, layout[t._names[2]]], z[0])
    np.testing.assert_allclose(P[1, 2, layout[t._names[1]]],
                               t.model.evaluate(z).jacobian[0].ravel())
    assert not P[:, :, :2].any()  # the user's parameters are not touched
