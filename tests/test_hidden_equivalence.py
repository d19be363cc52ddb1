"""Equivalence with plain acados on systems the other tests do not use (issue 17's checks).

The planar quadrotor of :mod:`_hidden_systems` (nx 6, nu 2, N 40, the OCP's own stage
parameter, LINEAR_LS, input / state bounds, polytopic rows, a slacked nonlinear and a
terminal nonlinear constraint, all active) and the "mixer" (nu 3 > nx 2, DISCRETE, N 1 and
2, NONLINEAR_LS and EXTERNAL costs): :class:`ResidualLearningMPC` with the residual
``g`` against plain acados solving ``RK4(f) + B g`` as DISCRETE dynamics. SQP and SQP-RTI,
both linearizations, options set by the user through ``options_set`` (tolerances, QP
tolerances, warm start, step length, iteration limit): iterates to 1e-10, statuses and
``sqp_iter`` identical, in a closed loop. IRK in external mode (no residual) against plain
acados on the same IRK model. Bad input is refused before anything is built or solved.

Every solver is built once per module (the cache shares them); each test takes fresh ones.
"""

from __future__ import annotations

import numpy as np
import pytest

from _hidden_systems import (
    DMAX,
    HE_MAX,
    MX_UMAX,
    Q_B,
    QN,
    TMAX,
    VYMAX,
    VZMAX,
    CasadiResidual,
    mixer_g,
    mixer_ocp,
    mixer_true_step,
    quad_g,
    quad_ocp,
    quad_true_step,
)
from _pair import solve_both
from l4acados import BatchResidualLearningMPC, ResidualLearningMPC, acados_template
from l4acados.build import build_ocp_solver
from l4acados.errors import ResidualShapeError, ShapeError, UnsupportedOcpError

TOL = 1e-10
STEPS = 3
MODES = ("embedded", "external")
TYPES = ("SQP", "SQP_RTI")
#: acados >= 0.4 (the source build): ``max_iter`` at run time, the step length renamed
NEW_ACADOS = hasattr(acados_template().AcadosOcpOptions(), "globalization_fixed_step_length")
STEP_LENGTH = "globalization_fixed_step_length" if NEW_ACADOS else "step_length"


def wind(step: int) -> np.ndarray:
    """The stage parameter (a lateral wind force), different per stage and sampling time."""
    k = np.arange(QN + 1)
    return 0.3 * np.sin(0.25 * k + 0.7 * step)[:, None]


def _ours(ocp, mode, model=None, B=None, **kw):
    # external mode: ctypes integrators (a fifth of the Cython build time)
    if mode == "external":
        kw.setdefault("use_cython", False)
    return ResidualLearningMPC(ocp, B, model, linearization=mode, **kw)


@pytest.fixture(scope="module")
def quad():
    """``make(typ, mode)`` -> (plain acados, ours), fresh, both from hover thrust."""
    for typ in TYPES:
        build_ocp_solver(quad_ocp(typ, f"hq_ref_{typ.lower()}", residual_in_dynamics=True),
                         use_cython=False)

    def make(typ, mode, **kw):
        ref = build_ocp_solver(quad_ocp(typ, f"hq_ref_{typ.lower()}",
                                        residual_in_dynamics=True), use_cython=False)[0]
        mpc = _ours(quad_ocp(typ, "hq"), mode, CasadiResidual(quad_g, 8), Q_B, **kw)
        for s in (ref, mpc):
            for k in range(QN):
                s.set(k, "u", np.ones(2))
        return ref, mpc

    return make


def solution(s, N, nu):
    X = np.array([s.get(k, "x") for k in range(N + 1)])
    U = np.array([s.get(k, "u") for k in range(N)]).reshape(N, nu)
    return X, U


def compare(ref, mpc, N, nu, typ):
    """One solve compared: status, sqp_iter, X and U."""
    X, U = mpc.get_solution()
    Xr, Ur = solution(ref, N, nu)
    np.testing.assert_allclose(X, Xr, atol=TOL, rtol=0)
    np.testing.assert_allclose(U, Ur, atol=TOL, rtol=0)
    if typ == "SQP":
        assert mpc.get_stats()["sqp_iter"] == ref.get_stats("sqp_iter")
    return Xr, Ur


def quad_loop(ref, mpc, typ, steps=STEPS, expect=0):
    x = np.zeros(6)
    sols = []
    for step in range(steps):
        P = wind(step)
        for k in range(QN + 1):
            ref.set(k, "p", P[k])
            mpc.set(k, "p", P[k])
        st_ref, st = solve_both(ref, mpc, x)
        assert st == st_ref == expect
        Xr, Ur = compare(ref, mpc, QN, 2, typ)
        sols.append((Xr, Ur))
        x = quad_true_step(x, Ur[0], P[0, 0])
    return sols


def quad_activity(ref, X, U):
    """What is active at the converged solution of the quadrotor."""
    D = np.abs(U[:, 0] - U[:, 1])
    slack = max(np.abs(np.r_[ref.get(k, "sl"), ref.get(k, "su")]).max() for k in range(1, QN))
    return {"ubu": np.isclose(U, TMAX, atol=1e-7).any(),
            "vz": np.isclose(np.abs(X[1:, 4]), VZMAX, atol=1e-7).any(),
            "D": np.isclose(D, DMAX, atol=1e-7).any(),
            "C": np.isclose(np.abs(X[1:QN, 3]), VYMAX, atol=1e-7).any(),
            "slack": slack > 1e-2,
            "h_e": np.isclose(X[QN, 0] + 0.2 * X[QN, 1] ** 2, HE_MAX, atol=1e-7)
            and ref.get(QN, "lam").max() > 1e-3}


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("typ", TYPES)
def test_quadrotor_equals_plain_acados(quad, typ, mode):
    ref, mpc = quad(typ, mode)
    sols = quad_loop(ref, mpc, typ)
    if typ == "SQP":  # a fair test: every kind of constraint is active at the solution
        act = quad_activity(ref, *sols[0])
        assert all(act.values()), act


def test_quadrotor_casadi_nominal_sensitivities(quad):
    """External mode with the mapped CasADi sensitivities instead of the integrators."""
    ref, mpc = quad("SQP", "external", nominal_sensitivities="casadi")
    assert mpc.integrators == ()
    quad_loop(ref, mpc, "SQP", steps=2)


def _tols(s, tol):
    for f in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
        s.options_set(f, tol)


@pytest.mark.parametrize("mode", MODES)
def test_user_options_as_acados(quad, mode):
    """tol_X 1e-9, qp_tol_X of their own, warm-started QPs and a step length < 1, set at
    run time on both: the same iterations (more of them: alpha = 0.7), QP iterations and
    statuses, iterates; acados' statistics table gives the same alpha.

    (On this OCP at tol 1e-10 the stationarity residual of the converged iterates sits at
    the QP's round-off floor, 0.8-1.2e-10 under 1-ulp changes of the residual's Jacobian,
    and with hot-started QPs, ``qp_warm_start = 2``, the QP iteration counts from the fifth
    QP on change with 1-ulp changes too: 17, 200 or 21 for acados' 12. There the counts are
    decided by round-off, in plain acados as in ours, so they are not compared here.)"""
    ref, mpc = quad("SQP", mode)
    for s in (ref, mpc):
        _tols(s, 1e-9)
        s.options_set("qp_tol_stat", 1e-11)
        s.options_set("qp_tol_comp", 1e-11)
        s.options_set("qp_warm_start", 1)
        s.options_set(STEP_LENGTH, 0.7)
        if NEW_ACADOS:  # a Levenberg-Marquardt term on the Hessian (acados >= 0.4)
            s.options_set("levenberg_marquardt", 1e-3)
    quad_loop(ref, mpc, "SQP", steps=2)
    assert ref.get_stats("sqp_iter") > 15
    S, Sr = mpc.get_stats()["statistics"], ref.get_stats("statistics")
    np.testing.assert_array_equal(S[5:8, 1:], Sr[5:8, 1:])  # QP statuses, iterations, alpha


@pytest.mark.parametrize("mode", MODES)
def test_rti_tolerances_set_at_run_time_as_acados(quad, mode):
    """SQP_RTI with ``tol_X`` set at run time: acados (>= 0.4) hands it to the QP solver too,
    so a loose one changes the QP iterations and the plans; the PyPI acados ends the process
    on ``tol_X`` in SQP_RTI, there the reference gets the QP tolerances that acados >= 0.4
    would set."""
    ref, mpc = quad("SQP_RTI", mode)
    _tols(mpc, 1e-3)
    if NEW_ACADOS:
        _tols(ref, 1e-3)
    else:
        for f in ("qp_tol_stat", "qp_tol_eq", "qp_tol_ineq", "qp_tol_comp"):
            ref.options_set(f, 1e-3)
    np.testing.assert_array_equal(mpc.sqp_settings.qp_tol, [1e-3] * 4)
    qp_iter = []
    for _ in range(2):
        quad_loop(ref, mpc, "SQP_RTI", steps=2)
        qp_iter.append(int(ref.get_stats("qp_iter")[-1]))  # (acados': a leading 0)
        assert mpc.get_stats("qp_iter").tolist() == qp_iter[-1:]
    assert min(qp_iter) > 0


@pytest.mark.parametrize("typ", TYPES)
def test_refused_options_are_refused_at_run_time_too(quad, typ):
    """What ``solver_options`` may not hold (the loop cannot reproduce it) is refused by
    ``options_set`` as well, before acados sees it (acados 0.6 would take it)."""
    _, mpc = quad(typ, "embedded")
    with pytest.raises(UnsupportedOcpError, match="advanced-step RTI"):
        mpc.options_set("as_rti_level", 1)
    if NEW_ACADOS:
        mpc.options_set("as_rti_level", 4)  # the default passes
    if typ == "SQP":
        with pytest.raises(UnsupportedOcpError, match="Levenberg-Marquardt"):
            mpc.options_set("with_adaptive_levenberg_marquardt", True)
        with pytest.raises(UnsupportedOcpError, match="from the NLP iterate"):
            mpc.options_set("warm_start_first_qp_from_nlp", True)
        with pytest.raises(UnsupportedOcpError, match="FIXED_STEP"):
            mpc.options_set("globalization", "MERIT_BACKTRACKING")


def test_maxiter_as_acados(quad):
    """Not converged after ``max_iter`` QPs: both stop with status 2 after 6 iterations
    (plain acados built with ``nlp_solver_max_iter = 6``, ours told at run time)."""
    _, mpc = quad("SQP", "embedded")
    ocp = quad_ocp("SQP", "hq_ref_sqp_it6", residual_in_dynamics=True)
    ocp.solver_options.nlp_solver_max_iter = 6
    ref = build_ocp_solver(ocp, use_cython=False)[0]
    for k in range(QN):
        ref.set(k, "u", np.ones(2))
    mpc.options_set("max_iter", 6)
    quad_loop(ref, mpc, "SQP", steps=1, expect=2)
    stats = mpc.get_stats()
    assert stats["sqp_iter"] == 6 and stats["residuals"].shape == (6, 4)


def test_infeasible_qp_as_acados(quad):
    """Contradictory polytopic rows at one stage: QP failure (4) in the same iteration."""
    ref, mpc = quad("SQP", "embedded")
    for s in (ref, mpc):
        s.constraints_set(5, "lg", np.array([0.5, -VYMAX]))
        s.constraints_set(5, "ug", np.array([-0.5, VYMAX]))
    x = np.zeros(6)
    st_ref, st = solve_both(ref, mpc, x)
    assert st == st_ref == 4
    assert mpc.get_stats()["sqp_iter"] == ref.get_stats("sqp_iter")


# ------------------------------------------------------------------------ IRK, no residual
@pytest.mark.parametrize("typ", TYPES)
def test_irk_external_equals_plain_acados(typ):
    ref = build_ocp_solver(quad_ocp(typ, f"hq_irk_{typ.lower()}", integrator="IRK"),
                           use_cython=False)[0]
    mpc = _ours(quad_ocp(typ, "hq", integrator="IRK"), "external")
    for s in (ref, mpc):
        for k in range(QN):
            s.set(k, "u", np.ones(2))
    x = np.zeros(6)
    for step in range(2):
        P = wind(step)
        for k in range(QN + 1):
            ref.set(k, "p", P[k])
            mpc.set(k, "p", P[k])
        assert solve_both(ref, mpc, x) == (0, 0)
        _, Ur = compare(ref, mpc, QN, 2, typ)
        x = solution(ref, QN, 2)[0][1]


# ------------------------------------------------------------- the mixer: nu > nx, N 1, 2
MIXER = [(1, "NONLINEAR_LS", "SQP", "embedded"), (2, "EXTERNAL", "SQP", "external"),
         (2, "EXTERNAL", "SQP_RTI", "external")]


@pytest.mark.parametrize("N,cost,typ,mode", MIXER)
def test_mixer_equals_plain_acados(N, cost, typ, mode):
    name = f"hmix{N}_{cost[:3].lower()}"
    ref = build_ocp_solver(mixer_ocp(typ, f"{name}_ref_{typ.lower()}", N=N, cost=cost,
                                     residual_in_dynamics=True), use_cython=False)[0]
    mpc = _ours(mixer_ocp(typ, name, N=N, cost=cost), mode, CasadiResidual(mixer_g, 5))
    x = np.array([0.3, -0.2])
    active = False
    for _ in range(4 if typ == "SQP" else 8):
        assert solve_both(ref, mpc, x) == (0, 0)
        Xr, Ur = compare(ref, mpc, N, 3, typ)
        active |= bool(np.isclose(np.abs(Ur), MX_UMAX, atol=1e-8).any())
        x = mixer_true_step(x, Ur[0])
    assert active  # an input bound is active in the compared plans


def free_x0_ocp(typ: str, name: str, truth: bool):
    """The mixer (N 2) whose stage 0 fixes only x_1 (x_0 is optimized), with its own
    parameters ``p (2,)`` in the cost (``y = (x - p, ...)``) and in a nonlinear constraint
    ``x_0 p_1 + u_0² <= 0.6`` (active)."""
    import casadi as ca

    o = mixer_ocp(typ, name, N=2, residual_in_dynamics=truth)
    m, c = o.model, o.constraints
    p = ca.SX.sym("p", 2)
    m.p = p
    o.parameter_values = np.array([0.1, 0.5])
    m.cost_y_expr = ca.vertcat(m.x - p, m.u, m.x[0] * m.u[2])
    m.con_h_expr = m.x[0] * p[1] + m.u[0] ** 2
    c.lh, c.uh = np.array([-1.0]), np.array([0.6])
    if hasattr(c, "remove_x0_elimination"):  # acados 0.6 keeps mixer_ocp's x0 otherwise
        c.remove_x0_elimination()
    c.idxbx_0, c.lbx_0, c.ubx_0 = np.array([1]), np.array([-0.2]), np.array([-0.2])
    if hasattr(c, "idxbxe_0"):
        c.idxbxe_0 = np.array([0])
    return o


@pytest.mark.parametrize("mode", MODES)
def test_free_initial_state_and_parameters_in_cost_and_constraints(mode):
    """Stage 0 bounds one of the two states: SQP's ``solve()`` equals plain acados (the
    free initial state is optimized, h active at stage 1), with per-stage ``p`` changing between
    solves; ``solve_for_x0`` (one controller, a batch) is refused with a clear error before
    acados."""
    typ = "SQP"
    ref = build_ocp_solver(free_x0_ocp(typ, f"hx0_ref_{typ.lower()}", True),
                           use_cython=False)[0]
    mpc = _ours(free_x0_ocp(typ, "hx0", False), mode, CasadiResidual(mixer_g, 5))
    for step in range(3):
        P = np.array([[0.1 + 0.1 * k + 0.05 * step, 0.5 - 0.1 * k] for k in range(3)])
        for k in range(3):
            ref.set(k, "p", P[k])
            mpc.set(k, "p", P[k])
        assert (ref.solve(), mpc.solve()) == (0, 0)
        Xr, Ur = compare(ref, mpc, 2, 3, typ)
        assert Xr[0, 1] == -0.2 and abs(Xr[0, 0]) > 0.5  # x_1 fixed, x_0 chosen
    # (acados >= 0.4 has no h at stage 0 without con_h_expr_0: stage 1 is common)
    np.testing.assert_allclose(Xr[1, 0] * P[1, 1] + Ur[1, 0] ** 2, 0.6, atol=1e-8)
    with pytest.raises(UnsupportedOcpError, match=r"stage 0 bounds the states \[1\]"):
        mpc.solve_for_x0(np.zeros(2))
    if mode == "embedded":
        batch = BatchResidualLearningMPC(free_x0_ocp(typ, "hx0", False), 2, None,
                                         CasadiResidual(mixer_g, 5), backend="list")
        with pytest.raises(UnsupportedOcpError, match="not all 2"):
            batch.solve_for_x0(np.zeros((2, 2)))


# ----------------------------------------------------------------------------- bad input
def test_bad_input_is_refused_before_acados(tmp_path):
    """Construction errors come before anything is generated (the cache stays empty);
    call errors before the solver is touched."""
    cache = tmp_path / "cache"
    model = CasadiResidual(quad_g, 8)
    ocp = quad_ocp("SQP", "hq_bad")
    with pytest.raises(ShapeError, match=r"B: expected shape \(6, ng\)"):
        ResidualLearningMPC(ocp, np.ones((5, 2)), model, cache_dir=cache)
    with pytest.raises(ResidualShapeError, match="2 outputs, but B has 3 columns"):
        ResidualLearningMPC(ocp, np.ones((6, 3)), model, cache_dir=cache)
    with pytest.raises(ShapeError, match="finite"):
        ResidualLearningMPC(ocp, np.full((6, 2), np.nan), model, cache_dir=cache)
    with pytest.raises(ValueError, match="linearization"):
        ResidualLearningMPC(ocp, Q_B, model, linearization="exact", cache_dir=cache)
    with pytest.raises(UnsupportedOcpError, match="external"):
        ResidualLearningMPC(quad_ocp("SQP", "hq_bad", integrator="IRK"), Q_B, model,
                            cache_dir=cache)
    bad = quad_ocp("SQP", "hq_bad")
    bad.solver_options.globalization = "MERIT_BACKTRACKING"
    with pytest.raises(UnsupportedOcpError, match="FIXED_STEP"):
        ResidualLearningMPC(bad, Q_B, model, cache_dir=cache)
    with pytest.raises(ResidualShapeError, match="input"):  # a model of 5 inputs, nz = 8
        ResidualLearningMPC(ocp, Q_B, CasadiResidual(mixer_g, 5), cache_dir=cache)
    bad = quad_ocp("SQP", "hq_bad")
    bad.solver_options.tol = float("inf")  # (acados refuses negative ones itself)
    with pytest.raises(ValueError, match="positive finite"):
        ResidualLearningMPC(bad, Q_B, model, cache_dir=cache)
    assert not (cache / "solvers").exists() or not any((cache / "solvers").iterdir())


def test_bad_calls_are_refused(quad):
    _, mpc = quad("SQP_RTI", "embedded")
    with pytest.raises(ShapeError, match=r"x0: expected shape \(6,\)"):
        mpc.solve_for_x0(np.zeros(5))
    with pytest.raises(ShapeError, match="finite"):
        mpc.solve_for_x0(np.array([0, 0, np.nan, 0, 0, 0.0]))
    with pytest.raises(ShapeError, match=r"p at stage 3: expected shape \(1,\)"):
        mpc.set(3, "p", np.zeros(2))
    with pytest.raises(ValueError, match="positive finite"):
        mpc.options_set("tol_stat", -1e-6)
    with pytest.raises(ValueError, match="0 \\(cold\\), 1 \\(warm\\) or 2"):
        mpc.options_set("qp_warm_start", 3)
    with pytest.raises(ValueError, match="rti_phase"):
        mpc.options_set("rti_phase", 1)
    assert mpc.get_stats()["sqp_iter"] == 0  # nothing was solved
