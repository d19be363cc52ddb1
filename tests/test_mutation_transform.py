"""Faults in the OCP transformation the other tests let through (found by mutation).

- A time grid given by ``solver_options.shooting_nodes`` alone: the steps are their
  differences.
- A grid that is only slightly non-uniform still gets its per-stage step parameter (a
  loose "uniform" test would use the first step everywhere); an exactly uniform grid with
  round-off of ``np.diff`` does not.
- The OCP's default ``parameter_values`` are the controller's parameters until the user
  sets ``p``: the first solve without any ``set(k, "p", ...)`` equals plain acados.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from _hidden_systems import CasadiResidual, mixer_g
from l4acados import acados_template
from l4acados.build import build_ocp_solver
from l4acados.terms import TimeStep
from l4acados.transform import dynamics_terms, nominal_model
from test_hidden_equivalence import MODES, _ours, compare, free_x0_ocp, solution

N = 4


def small_ocp(**so):
    ocp = acados_template().AcadosOcp()
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    ocp.model.name = "mut_grid"
    ocp.model.x, ocp.model.u = x, u
    ocp.model.f_expl_expr = ca.vertcat(x[1], -x[0] + u[0])
    ocp.dims.N = N
    s = ocp.solver_options
    s.integrator_type, s.nlp_solver_type = "ERK", "SQP_RTI"
    for k, v in so.items():
        setattr(s, k, v)
    return ocp


def test_shooting_nodes_give_the_time_steps():
    nodes = np.array([0.0, 0.1, 0.3, 0.6, 1.0])
    ocp = small_ocp(tf=1.0, shooting_nodes=nodes)
    np.testing.assert_allclose(nominal_model(ocp).time_steps, [0.1, 0.2, 0.3, 0.4],
                               rtol=0, atol=1e-15)
    _, terms = dynamics_terms(ocp, None, "embedded")
    assert any(isinstance(t, TimeStep) for t in terms)


@pytest.mark.parametrize("last", [0.1005, 0.11, 0.15])
def test_a_slightly_non_uniform_grid_gets_its_steps(last):
    ts = np.array([0.1, 0.1, 0.1, last])
    ocp = small_ocp(tf=float(ts.sum()), time_steps=ts)
    _, terms = dynamics_terms(ocp, None, "embedded")
    steps = [t for t in terms if isinstance(t, TimeStep)]
    assert len(steps) == 1
    np.testing.assert_array_equal(steps[0].time_steps, ts)


def test_a_uniform_grid_with_round_off_has_no_step_parameter():
    ts = np.diff(np.linspace(0.0, 0.7, N + 1))
    assert np.ptp(ts) > 0.0  # round-off: not exactly equal
    ocp = small_ocp(tf=0.7, time_steps=ts)
    _, terms = dynamics_terms(ocp, None, "embedded")
    assert not any(isinstance(t, TimeStep) for t in terms)


@pytest.mark.parametrize("mode", MODES)
def test_default_parameter_values_before_any_set(mode):
    """The mixer of ``test_hidden_equivalence`` with ``p (2,)`` in its cost and an active
    constraint, ``parameter_values = (0.1, 0.5)``: solved without setting ``p``."""
    ref = build_ocp_solver(free_x0_ocp("SQP", "hx0_ref_sqp", True), use_cython=False)[0]
    mpc = _ours(free_x0_ocp("SQP", "hx0", False), mode, CasadiResidual(mixer_g, 5))
    assert (ref.solve(), mpc.solve()) == (0, 0)
    Xr, _ = compare(ref, mpc, 2, 3, "SQP")
    # the defaults matter: with p = 0 the plan differs
    ref0 = build_ocp_solver(free_x0_ocp("SQP", "hx0_ref_sqp", True), use_cython=False)[0]
    for k in range(3):
        ref0.set(k, "p", np.zeros(2))
    assert ref0.solve() == 0
    assert np.abs(solution(ref0, 2, 3)[0] - Xr).max() > 1e-3
