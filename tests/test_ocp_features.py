"""Other OCP ingredients survive the transformation: user parameters ``p`` (one value for
all stages; stage-varying with a non-zero residual, both linearizations), NONLINEAR_LS and
EXTERNAL costs, the IRK integrator (external mode), DISCRETE nominal dynamics, and the
transformation errors for what it cannot handle."""

from __future__ import annotations

import numpy as np
import pytest

from _analytic_residual import A_, B_, B_RES, C_, g_jac, g_numpy
from l4acados import ResidualLearningMPC
from l4acados.build import build_ocp_solver
from l4acados.errors import UnsupportedOcpError
from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp, cartpole_rk4
from l4acados.models import CallableResidualModel

PAR = CartPoleParameters()
DT = 1.0 / 20
#: the model name of the external-mode tests: there our controller's OCP (discrete dynamics
#: from parameters) is the same for the ERK, IRK and DISCRETE nominal models, so one name
#: lets the build cache share its solver (the plain references differ and are built apart)
EXTERNAL = "cartpole"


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
    ocp = cartpole_ocp(PAR, integrator="IRK", name=EXTERNAL)
    # enough Newton iterations that both integrators converge to round-off (the OCP's
    # IRK warm-starts its stage values, the standalone one does not)
    ocp.solver_options.sim_method_newton_iter = 8
    compare(ocp, "external", steps=6)


def test_external_mode_with_casadi_nominal_sensitivities():
    ocp = cartpole_ocp(PAR, name=EXTERNAL)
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

    ocp = cartpole_ocp(PAR, name=EXTERNAL)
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


def _global_parameter_in_dynamics(ocp):
    import casadi as ca

    pg = ca.SX.sym("pg", 1)
    ocp.model.p_global = pg  # (an attribute acados >= 0.5 knows; the check reads it anyway)
    ocp.model.f_expl_expr = ocp.model.f_expl_expr * pg


@pytest.mark.parametrize("change,match", [
    (lambda o: setattr(o.model, "z", __import__("casadi").SX.sym("z", 1)), "algebraic"),
    (lambda o: setattr(o.solver_options, "integrator_type", "LIFTED_IRK"), "integrator_type"),
    (lambda o: setattr(o.solver_options, "globalization", "MERIT_BACKTRACKING"), "FIXED_STEP"),
    (lambda o: setattr(o.solver_options, "sim_method_num_stages", 5), "num_stages"),
    (lambda o: _global_parameter_in_dynamics(o), "f_expl_expr depends on model.p_global"),
])
def test_unsupported_ocp_is_refused(change, match):
    ocp = cartpole_ocp(PAR)
    change(ocp)
    with pytest.raises(UnsupportedOcpError, match=match):
        ResidualLearningMPC(ocp)


def _discrete_parametric_reference(typ):
    """Plain acados on x⁺ = RK4(f(x, u; m_pole))(x, u) + B g(x, u), pole mass as ``p``."""
    import casadi as ca

    from l4acados.transform import erk_step

    ocp = cartpole_ocp(PAR, nlp_solver_type=typ, pole_mass_parameter=True, name="cp_p_disc")
    ocp.solver_options.nlp_solver_max_iter = 300
    m = ocp.model
    fc = ca.Function("fc", [m.x, m.u, m.p], [m.f_expl_expr])
    z = ca.vertcat(m.x, m.u)
    g = ca.vertcat(A_ * z[3] * ca.sin(z[1]), B_ * z[2] + C_ * z[4] * ca.cos(z[1]))
    m.disc_dyn_expr = erk_step(fc, m.x, m.u, m.p, DT, 4, 1) + ca.mtimes(ca.DM(B_RES), g)
    m.f_expl_expr = m.f_impl_expr = m.xdot = None
    ocp.solver_options.integrator_type = "DISCRETE"
    return ocp


@pytest.mark.parametrize("typ,mode", [(t, m) for t in ("SQP_RTI", "SQP")
                                      for m in ("embedded", "external")])
def test_stage_varying_parameters_with_a_residual(typ, mode):
    """User parameters that differ per stage (pole mass 0.05..0.35 kg along the horizon,
    changed between sampling times) with a non-zero residual: equal to plain acados on the
    discrete dynamics with the same per-stage ``p``."""
    ref = build_ocp_solver(_discrete_parametric_reference(typ), use_cython=False)[0]
    ocp = cartpole_ocp(PAR, nlp_solver_type=typ, pole_mass_parameter=True, name="cp_p_res")
    ocp.solver_options.nlp_solver_max_iter = 300
    model = CallableResidualModel(g_numpy, g_jac, input_dim=5, output_dim=2)
    mpc = ResidualLearningMPC(ocp, B_RES, model, linearization=mode)
    x = np.array([0.0, np.pi / 8, 0.0, 0.0])
    for step in range(6):
        p = 0.05 + 0.3 * ((np.arange(mpc.N + 1) + 3 * step) % (mpc.N + 1)) / mpc.N
        for k in range(mpc.N + 1):
            ref.set(k, "p", p[k:k + 1])
            mpc.set(k, "p", p[k:k + 1])
        u_ref = ref.solve_for_x0(x)
        assert ref.status == 0
        u = mpc.solve_for_x0(x)
        X, U = mpc.get_solution()
        Xr = np.array([ref.get(k, "x") for k in range(mpc.N + 1)])
        Ur = np.array([ref.get(k, "u") for k in range(mpc.N)])
        np.testing.assert_allclose(X, Xr, atol=1e-8, rtol=0)
        np.testing.assert_allclose(U, Ur, atol=1e-8, rtol=0)
        np.testing.assert_allclose(u, u_ref, atol=1e-8, rtol=0)
        z = np.concatenate([x, u_ref])[None]
        x = cartpole_rk4(x, u_ref, DT, PAR) + B_RES @ g_numpy(z)[0]
