"""Other OCP ingredients survive the transformation: user parameters ``p``, NONLINEAR_LS and
EXTERNAL costs, the IRK integrator (external mode), DISCRETE nominal dynamics, and the
transformation errors for what it cannot handle."""

from __future__ import annotations

import numpy as np
import pytest

from l4acados import ResidualLearningMPC
from l4acados.build import build_ocp_solver
from l4acados.errors import UnsupportedOcpError
from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp, cartpole_rk4

PAR = CartPoleParameters()
DT = 1.0 / 20


def compare(ocp, mode, steps=10, set_p=None):
    ref = build_ocp_solver(ocp, use_cython=False)[0]
    mpc = ResidualLearningMPC(ocp, linearization=mode)
    if set_p is not None:
        for k in range(mpc.N + 1):
            ref.set(k, "p", set_p)
            mpc.set(k, "p", set_p)
            np.testing.assert_array_equal(mpc.get(k, "p"), set_p)
    x = np.array([0.0, np.pi / 8, 0.0, 0.0])
    for _ in range(steps):
        u_ref = ref.solve_for_x0(x)
        u = mpc.solve_for_x0(x)
        X, U = mpc.get_solution()
        Xr = np.array([ref.get(k, "x") for k in range(mpc.N + 1)])
        np.testing.assert_allclose(X, Xr, atol=1e-8, rtol=0)
        np.testing.assert_allclose(u, u_ref, atol=1e-8, rtol=0)
        x = cartpole_rk4(x, u_ref, DT, PAR)


@pytest.mark.parametrize("cost", ["NONLINEAR_LS", "EXTERNAL"])
def test_costs_and_user_parameters(cost):
    ocp = cartpole_ocp(PAR, cost=cost, pole_mass_parameter=True, name=f"cp_{cost.lower()}")
    compare(ocp, "embedded", set_p=np.array([0.12]))


def test_irk_integrator_external_mode():
    ocp = cartpole_ocp(PAR, integrator="IRK", name="cp_irk")
    # enough Newton iterations that both integrators converge to round-off (the OCP's
    # IRK warm-starts its stage values, the standalone one does not)
    ocp.solver_options.sim_method_newton_iter = 8
    compare(ocp, "external", steps=6)


def test_external_mode_with_casadi_nominal_sensitivities():
    ocp = cartpole_ocp(PAR, name="cp_ext_casadi")
    ref = build_ocp_solver(ocp, use_cython=False)[0]
    mpc = ResidualLearningMPC(ocp, linearization="external", nominal_sensitivities="casadi")
    assert mpc.integrators == ()  # no integrator: one mapped CasADi call per iteration
    x = np.array([0.0, np.pi / 8, 0.0, 0.0])
    for _ in range(8):
        u_ref = ref.solve_for_x0(x)
        u = mpc.solve_for_x0(x)
        Xr = np.array([ref.get(k, "x") for k in range(mpc.N + 1)])
        np.testing.assert_allclose(mpc.get_solution()[0], Xr, atol=1e-8, rtol=0)
        np.testing.assert_allclose(u, u_ref, atol=1e-8, rtol=0)
        x = cartpole_rk4(x, u_ref, DT, PAR)
    with pytest.raises(UnsupportedOcpError, match="ERK or DISCRETE"):
        ResidualLearningMPC(cartpole_ocp(PAR, integrator="IRK", name="cp_irk"),
                            linearization="external", nominal_sensitivities="casadi")
    with pytest.raises(ValueError, match="nominal_sensitivities"):
        ResidualLearningMPC(ocp, linearization="external", nominal_sensitivities="sim")


def test_irk_embedded_is_refused_at_construction():
    ocp = cartpole_ocp(PAR, integrator="IRK", name="cp_irk")
    with pytest.raises(UnsupportedOcpError, match="external"):
        ResidualLearningMPC(ocp, linearization="embedded")


def test_discrete_nominal_dynamics_external_mode():
    import casadi as ca

    from l4acados.transform import erk_step

    ocp = cartpole_ocp(PAR, name="cp_discrete")
    m = ocp.model
    p0 = ca.SX.sym("p", 0)
    fc = ca.Function("fc", [m.x, m.u, p0], [m.f_expl_expr])
    m.disc_dyn_expr = erk_step(fc, m.x, m.u, p0, DT, 4, 1)
    m.f_expl_expr = m.f_impl_expr = m.xdot = None
    ocp.solver_options.integrator_type = "DISCRETE"
    compare(ocp, "external", steps=6)


def test_erk_stage_counts_match_acados():
    """The CasADi ERK scheme of the embedded mode is acados' own, for 1..4 stages."""
    for ns, steps in [(1, 2), (2, 1), (3, 1)]:
        ocp = cartpole_ocp(PAR, name=f"cp_erk{ns}", with_nonlinear_constraint=False)
        ocp.solver_options.sim_method_num_stages = ns
        ocp.solver_options.sim_method_num_steps = steps
        compare(ocp, "embedded", steps=2)


@pytest.mark.parametrize("change,match", [
    (lambda o: setattr(o.model, "z", __import__("casadi").SX.sym("z", 1)), "algebraic"),
    (lambda o: setattr(o.solver_options, "integrator_type", "LIFTED_IRK"), "integrator_type"),
    (lambda o: setattr(o.solver_options, "globalization", "MERIT_BACKTRACKING"), "FIXED_STEP"),
    (lambda o: setattr(o.solver_options, "sim_method_num_stages", 5), "num_stages"),
])
def test_unsupported_ocp_is_refused(change, match):
    ocp = cartpole_ocp(PAR)
    change(ocp)
    with pytest.raises(UnsupportedOcpError, match=match):
        ResidualLearningMPC(ocp)
