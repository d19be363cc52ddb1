"""ISO 3888-1 double lane change example: course, vehicle model, data, metrics, and the
quick closed-loop experiment (nominal SQP-RTI vs zoGPMPC)."""

from __future__ import annotations

import json
import math

import casadi as ca
import numpy as np
import pytest

from l4acados.examples.lane_change.closed_loop import (
    ClosedLoopLog,
    compute_metrics,
    gp_training_data,
    start_state,
)
from l4acados.examples.lane_change.course import IsoDoubleLaneChange, smoothstep
from l4acados.examples.lane_change.model import (
    IX,
    NU,
    NX,
    gp_input_indices,
    nominal_vehicle,
    residual_matrix,
    true_vehicle,
    vehicle_ode,
    vehicle_step_function,
)

V_REF = 30.0 / 3.6


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Small matrices on a shared 2-core machine: BLAS/torch threads only slow them down."""
    import contextlib

    import scipy.linalg  # noqa: F401  (load scipy's BLAS so that the limit covers it)

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional
        threadpool_limits = None
    try:
        import torch
    except ImportError:
        torch = None
    before = torch.get_num_threads() if torch is not None else None
    if torch is not None:
        torch.set_num_threads(1)
    ctx = threadpool_limits(1) if threadpool_limits is not None else contextlib.nullcontext()
    with ctx:
        yield
    if torch is not None:
        torch.set_num_threads(before)


@pytest.fixture(scope="module")
def course() -> IsoDoubleLaneChange:
    return IsoDoubleLaneChange(vehicle_width=1.85)


# ----------------------------------------------------------------------------- course
def test_iso_lane_widths_and_sections(course):
    w = 1.85
    assert course.lane_widths == pytest.approx((1.1 * w + 0.25, w + 1.0, 1.3 * w + 0.25))
    np.testing.assert_allclose(course.section_starts, [0, 15, 45, 70, 95, 110])
    wide = IsoDoubleLaneChange(vehicle_width=2.2)
    assert wide.lane_widths[2] == pytest.approx(3.0)  # the standard caps section 5 at 3 m


def test_path_through_lane_centres_with_constant_corridor_in_lanes(course):
    w1, w3, w5 = course.lane_widths
    half = 0.5 * course.vehicle_width
    for lo, hi, centre, width in [(0, 15, w1 / 2, w1), (45, 70, 3.5 + w3 / 2, w3),
                                  (95, 110, w5 / 2, w5)]:
        d = course.evaluate(np.linspace(lo, hi, 7))
        np.testing.assert_allclose(d["y_c"], centre, atol=1e-12)
        np.testing.assert_allclose(d["phi"], 0.0, atol=1e-12)
        np.testing.assert_allclose(d["b_left"], width / 2 - half, atol=1e-12)
        np.testing.assert_allclose(d["b_right"], width / 2 - half, atol=1e-12)
    # the corridor never widens beyond the neighbouring lanes in the free sections
    d = course.evaluate(np.linspace(15, 95, 200))
    assert np.all(d["y_left"] - d["y_right"] <= max(w1, w3, w5) + 1e-12)
    assert np.all(d["b_left"] > 0) and np.all(d["b_right"] > 0)


def test_path_is_curvature_continuous(course):
    th = ca.SX.sym("th")
    _, yc, _ = course.edges(th)
    d1 = ca.jacobian(yc, th)
    d2 = ca.jacobian(d1, th)
    f = ca.Function("f", [th], [yc, d1, d2])
    for s in course.section_starts[1:5]:  # slope and curvature vanish at the section joints
        for t in (s - 1e-9, s + 1e-9):
            _, a, b = (float(v) for v in f(t))
            assert abs(a) < 1e-6 and abs(b) < 1e-6
    assert smoothstep(0.5) == pytest.approx(0.5)
    slope = np.array([float(f(t)[1]) for t in np.linspace(15, 95, 161)])
    assert np.max(np.abs(slope)) < 0.28


def test_contouring_and_lag_errors(course):
    px, py, th = ca.SX.sym("px"), ca.SX.sym("py"), ca.SX.sym("th")
    ec, el = course.errors(px, py, th)
    f = ca.Function("e", [px, py, th], [ec, el])
    for t in (5.0, 30.0, 60.0, 82.0):
        d = course.evaluate(np.array([t]))
        phi, yc = d["phi"][0], d["y_c"][0]
        n = np.array([-np.sin(phi), np.cos(phi)])
        p = np.array([t, yc]) + 0.3 * n  # 0.3 m to the left of the reference point
        e_c, e_l = (float(v) for v in f(p[0], p[1], t))
        assert e_c == pytest.approx(0.3, abs=1e-12)
        assert e_l == pytest.approx(0.0, abs=1e-12)
        assert course.project(p[0], p[1]) == pytest.approx(t, abs=1e-6)
    lat = course.lateral_errors(np.array([60.0, 60.0]), np.array([4.925, 4.925 + 0.6]))
    assert lat["margin"][0] == pytest.approx(0.5)
    assert lat["margin"][1] < 0  # body outside the corridor


# ----------------------------------------------------------------------------- model
def _ode(par):
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    return ca.Function("f", [x, u], [vehicle_ode(x, u, par)])


def test_straight_driving_nominal_holds_speed_truth_loses_it():
    x = np.zeros(NX)
    x[IX["v"]] = V_REF
    u = np.array([0.0, 0.0, V_REF])
    fn = np.asarray(_ode(nominal_vehicle())(x, u)).ravel()
    ft = np.asarray(_ode(true_vehicle())(x, u)).ravel()
    assert fn[IX["px"]] == pytest.approx(V_REF) and fn[IX["v"]] == 0.0
    assert ft[IX["v"]] < -0.1  # rolling resistance and drag the nominal model ignores
    np.testing.assert_allclose(ft[[IX["beta"], IX["omega"]]], 0.0, atol=1e-12)


def test_model_mirror_symmetry_and_steering_lag():
    par = true_vehicle()
    f = _ode(par)
    x = np.zeros(NX)
    x[[IX["v"], IX["beta"], IX["omega"], IX["delta"], IX["delta_des"]]] = [8.0, 0.01, 0.1,
                                                                           0.05, 0.08]
    mirror = np.ones(NX)
    mirror[[IX["py"], IX["psi"], IX["beta"], IX["omega"], IX["delta"], IX["delta_des"]]] = -1
    u = np.array([0.3, 0.1, 8.0])
    um = u * np.array([1, -1, 1])
    np.testing.assert_allclose(np.asarray(f(mirror * x, um)).ravel(),
                               mirror * np.asarray(f(x, u)).ravel(), atol=1e-12)
    ddot = float(f(x, u)[IX["delta"]])
    assert ddot == pytest.approx((par.steer_gain * 0.08 - 0.05) / par.steer_time_constant)


def test_residual_map_and_gp_inputs():
    B = residual_matrix()
    assert B.shape == (NX, 4)
    np.testing.assert_array_equal(np.argmax(B, axis=0),
                                  [IX["v"], IX["beta"], IX["omega"], IX["delta"]])
    assert [int(i) for i in gp_input_indices()] == [IX[n] for n in
                                                     ("v", "beta", "omega", "delta",
                                                      "delta_des", "a_x")]


# ----------------------------------------------------------------------------- data
def _open_loop_log(par, dt: float, n: int) -> ClosedLoopLog:
    step = vehicle_step_function(par, dt, 1)
    x = np.zeros(NX)
    x[IX["v"]] = V_REF
    rng = np.random.default_rng(1)
    X, U = [], []
    for _ in range(n):
        u = np.array([rng.uniform(-1, 1), rng.uniform(-0.2, 0.2), V_REF])
        X.append(x.copy())
        U.append(u)
        x = np.asarray(step(x, u)).ravel()
    return ClosedLoopLog("open loop", dt, np.array(X), np.array(U), np.zeros(n),
                         np.zeros(n, dtype=int), np.zeros(0, dtype=int), np.zeros((0, 21, NX)))


def test_gp_targets_are_the_one_step_residual():
    nom, tru = nominal_vehicle(), true_vehicle()
    Z, Y = gp_training_data(_open_loop_log(nom, 0.1, 60), nom, n_points=20, model_dt=0.1)
    assert Z.shape == (20, NX + NU) and Y.shape == (20, 4)
    np.testing.assert_allclose(Y, 0.0, atol=1e-12)  # the nominal vehicle has no residual
    log = _open_loop_log(tru, 0.1, 60)
    Z, Y = gp_training_data(log, nom, n_points=20, model_dt=0.1)
    Ft = vehicle_step_function(tru, 0.1, 1)
    Fn = vehicle_step_function(nom, 0.1, 1)
    for z, y in zip(Z, Y, strict=True):
        x, u = z[:NX], z[NX:]
        np.testing.assert_allclose(y, (np.asarray(Ft(x, u) - Fn(x, u)).ravel()) @ residual_matrix(),
                                   atol=1e-12)
    gaps = np.hypot(*np.diff(Z[:, :2], axis=0).T)  # equally spaced, up to one sample
    sample = np.max(np.hypot(*np.diff(log.X[:, :2], axis=0).T))
    assert np.all(np.abs(gaps - gaps.mean()) <= sample + 1e-9)
    with pytest.raises(ValueError, match="expected at most"):
        gp_training_data(log, nom, n_points=200, model_dt=0.1)
    with pytest.raises(ValueError, match="integer"):
        gp_training_data(log, nom, n_points=10, model_dt=0.15)


def test_metrics_of_a_straight_offset_run(course):
    n = 600
    X = np.zeros((n, NX))
    X[:, IX["px"]] = np.linspace(-5, 115, n)
    offset = 0.3  # beyond the 0.2175 m lane-1 margin, inside lane 3's 0.5 m
    X[:, IX["py"]] = np.asarray(course.edges(X[:, IX["px"]])[1]) + offset
    X[:, IX["v"]] = V_REF
    U = np.zeros((n, NU))
    U[:, 1] = 0.1
    log = ClosedLoopLog("offset", 0.02, X, U, np.full(n, 1e-3), np.zeros(n, dtype=int),
                        np.zeros(0, dtype=int), np.zeros((0, 21, NX)))
    m = compute_metrics(log, course, true_vehicle())
    in_lanes = (X[:, 0] >= 0) & (X[:, 0] <= 15)
    assert m["boundary_violations"] >= in_lanes.sum()
    assert m["boundary_violation_max_m"] == pytest.approx(offset - 0.2175, abs=1e-3)
    assert m["steer_rate_rms_rad_s"] == pytest.approx(0.1)
    assert m["time_mean_ms"] == pytest.approx(1.0)
    assert m["completed"] is True
    assert 0.25 < m["lateral_error_rms_m"] < 0.31  # ~0.3 in the lanes, less in the changes


def test_violation_rate_counts_cycles_on_the_course(course):
    """On the path centre: no violation; 5 m beside it: every cycle on the course
    (0 <= p_x <= length) violates; cycles before and after the course do not count."""
    from l4acados.examples.lane_change.tasks import violation_rate

    n = 300
    X = np.zeros((n, NX))
    X[:, IX["px"]] = np.linspace(-10.0, course.length + 10.0, n)
    on = int(np.sum((X[:, IX["px"]] >= 0.0) & (X[:, IX["px"]] <= course.length)))
    centre = np.asarray(course.evaluate(X[:, IX["px"]])["y_c"])
    for shift, count in ((0.0, 0), (5.0, on)):
        X[:, IX["py"]] = centre + shift
        log = ClosedLoopLog("v", 0.02, X.copy(), np.zeros((n, NU)), np.zeros(n),
                            np.zeros(n, dtype=int), np.zeros(0, dtype=int), np.zeros((0, 21, NX)))
        assert violation_rate(log, course) == {"count": count, "cycles": on,
                                               "rate": count / on}
    X[:, IX["px"]] = -1.0  # never on the course
    log = ClosedLoopLog("v", 0.02, X, np.zeros((n, NU)), np.zeros(n), np.zeros(n, dtype=int),
                        np.zeros(0, dtype=int), np.zeros((0, 21, NX)))
    r = violation_rate(log, course)
    assert r["cycles"] == 0 and np.isnan(r["rate"])


def test_start_state_on_lane_one(course):
    x0 = start_state(course, V_REF)
    assert x0[IX["py"]] == pytest.approx(course.lane_widths[0] / 2)
    assert x0[IX["theta"]] == x0[IX["px"]] < 0


# ----------------------------------------------------------------------------- GP fit
def test_fit_residual_gp_scales_and_interpolates():
    pytest.importorskip("gpytorch")
    from l4acados.examples.lane_change.gp import fit_residual_gp

    rng = np.random.default_rng(0)
    Z = rng.standard_normal((60, NX + NU)) * 0.1
    Z[:, IX["v"]] += V_REF
    f = Z[:, gp_input_indices()]
    Y = np.stack([0.02 * f[:, 0], np.sin(10 * f[:, 1]), f[:, 2] ** 2, 0.5 * f[:, 3]], axis=1)
    fit = fit_residual_gp(Z, Y, iterations=100)
    np.testing.assert_allclose(fit.B, residual_matrix() * Y.std(axis=0))
    ev = fit.model.evaluate(Z[:10], jacobian=True, covariance=True)
    np.testing.assert_allclose(ev.value, Y[:10] / fit.target_scale, atol=0.05)
    assert ev.jacobian.shape == (10, 4, NX + NU) and ev.covariance.shape == (10, 4, 4)
    assert np.all(ev.jacobian[:, :, [IX["px"], IX["theta"]]] == 0.0)
    with pytest.raises(ValueError, match="expected shapes"):
        fit_residual_gp(Z[:, :5], Y)


def test_lengthscale_log_prior_known_answer():
    """ℓ_i ~ Gamma(a, b / r_i) (rate b / r_i): log p = a log(b/r) - log Γ(a) + (a - 1) log ℓ
    - (b/r) ℓ, summed; the span r of an input is its data range (1 for a constant input)."""
    torch = pytest.importorskip("torch")
    from l4acados.examples.lane_change.gp import (
        LENGTHSCALE_GAMMA,
        input_range,
        lengthscale_log_prior,
    )

    assert LENGTHSCALE_GAMMA == (3.0, 6.0)
    ell = np.array([[0.5, 2.0, 7.0], [1.0, 0.1, 3.0]])
    span = np.array([1.0, 4.0, 5.0])
    a, b = LENGTHSCALE_GAMMA
    rate = b / span
    expected = np.sum(a * np.log(rate) - math.lgamma(a) + (a - 1) * np.log(ell) - rate * ell)
    got = lengthscale_log_prior(torch.as_tensor(ell), span)
    assert float(got) == pytest.approx(expected, rel=1e-12)
    F = np.array([[0.0, 1.0, 2.0], [3.0, 1.0, -1.0], [1.0, 1.0, 0.5]])
    np.testing.assert_array_equal(input_range(F), [3.0, 1.0, 3.0])


def test_lengthscale_prior_pulls_in_what_one_curve_leaves_unidentified():
    """Issue 22: noise-free data along one curve (the nominal-data row's case) leave the
    lengthscales unidentified and the marginal likelihood alone makes them longer than the
    data's range; the hyperprior ℓ/r ~ Gamma(3, 6) pulls them in, the hard bound keeps
    them within r. Short fits (60 Adam steps): the direction, not the optimum, is tested."""
    pytest.importorskip("gpytorch")
    from l4acados.examples.lane_change.gp import fit_residual_gp

    t = np.linspace(0.0, 1.0, 60)
    Z = np.zeros((t.size, NX + NU))
    Z[:, IX["v"]] = V_REF + 0.5 * t
    for k, (i, a) in enumerate(zip(gp_input_indices()[1:], (0.02, 0.1, 0.05, 0.06, 1.0),
                                   strict=True)):
        Z[:, i] = a * np.sin(2.0 * t + k)
    Y = 1e-3 * np.stack([np.cos(3 * t), t ** 2, np.sin(4 * t), np.exp(t)], axis=1)
    ell = {}
    for prior in (None, "range-gamma", "range-bound"):
        fit = fit_residual_gp(Z, Y, iterations=60, lengthscale_prior=prior)
        ell[prior] = np.array(fit.hyperparameters["lengthscale"])
        assert fit.input_range.shape == (6,) and np.all(fit.input_range > 0)
        span = fit.input_range
    assert np.any(ell[None] > span), ell[None] / span
    assert np.all(ell["range-gamma"] < 0.75 * ell[None]), ell["range-gamma"] / ell[None]
    assert np.all(ell["range-bound"] <= span), ell["range-bound"] / span
    with pytest.raises(ValueError, match="lengthscale_prior"):
        fit_residual_gp(Z, Y, iterations=1, lengthscale_prior="gamma")


def test_learned_noise_is_the_process_noise():
    """Σ_w = B_d diag(s_y² σ_n²) B_dᵀ: the standardized likelihood noise in the targets'
    units on the residual states (paper, Eq. 3: y = g + v, v ~ N(0, B_d† Σ_w B_d†ᵀ))."""
    from l4acados.examples.lane_change.gp import FittedResidualGP

    s_y = np.array([2e-3, 5e-4, 1e-3, 4e-4])
    noise = [1e-2, 1e-6, 4e-3, 2e-5]
    fit = FittedResidualGP(model=None, B=residual_matrix() * s_y, feature_scale=np.ones(8),
                           target_scale=s_y, train_seconds=0.0, final_loss=0.0,
                           hyperparameters={"noise": noise})
    W = fit.process_noise()
    expected = np.zeros((NX, NX))
    for j, name in enumerate(("v", "beta", "omega", "delta")):
        expected[IX[name], IX[name]] = s_y[j] ** 2 * noise[j]
    np.testing.assert_allclose(W, expected, rtol=1e-14, atol=0.0)


def test_one_step_calibration_known_answer():
    """A model that predicts μ = y_true + offset with variance c (standardized): the
    z-scores are (y - s_y μ̃) / sqrt(s_y² c + w) with w the process-noise diagonal on
    (v, β, ω, δ); without W the latent variance alone."""
    from types import SimpleNamespace

    from l4acados.examples.lane_change.closed_loop import one_step_calibration
    from l4acados.examples.lane_change.controller import process_noise

    nom, tru = nominal_vehicle(), true_vehicle()
    log = _open_loop_log(tru, 0.02, 80)
    s_y = np.array([2e-3, 5e-4, 1e-3, 4e-4])
    c = np.array([0.5, 2.0, 1.0, 0.25])
    offset = np.array([1e-3, -2e-4, 5e-4, 1e-4])
    Fn = vehicle_step_function(nom, 0.1, 1)
    n = 80 - 5

    def evaluate(Z, jacobian=False, covariance=False):
        assert Z.shape == (n, NX + NU) and covariance
        return SimpleNamespace(value=np.tile(offset / s_y, (Z.shape[0], 1)),
                               covariance=np.tile(np.diag(c), (Z.shape[0], 1, 1)))

    fit = SimpleNamespace(model=SimpleNamespace(evaluate=evaluate), target_scale=s_y)
    # the realized residual written out: plant over 5 control cycles vs one nominal step
    Y = np.stack([(log.X[k + 5] - np.asarray(Fn(log.X[k], log.U[k:k + 5].mean(axis=0))).ravel()
                   )[[IX["v"], IX["beta"], IX["omega"], IX["delta"]]] for k in range(n)])
    std = np.array([1e-3, 2e-4, 3e-4, 1e-4])
    for W, w in ((None, np.zeros(4)), (process_noise(std), std ** 2)):
        res = one_step_calibration(log, fit, nom, model_dt=0.1, W=W)
        z = (Y - offset) / np.sqrt(s_y ** 2 * c + w)
        np.testing.assert_allclose(res["z"], z, rtol=1e-9, atol=1e-12)
        # the parts of the variance: squared error, latent, noise (per cycle and output)
        np.testing.assert_allclose(res["parts"][:, :, 0], (Y - offset) ** 2, rtol=1e-9,
                                   atol=1e-20)
        np.testing.assert_allclose(res["parts"][:, :, 1], np.tile(s_y ** 2 * c, (n, 1)),
                                   rtol=1e-12)
        np.testing.assert_allclose(res["parts"][:, :, 2], np.tile(w, (n, 1)), rtol=1e-12,
                                   atol=0.0)
        for j, name in enumerate(("v", "beta", "omega", "delta")):
            assert res["outputs"][name]["n"] == n
            assert res["outputs"][name]["coverage"]["95"] == pytest.approx(
                np.mean(np.abs(z[:, j]) <= 1.959963984540054))


def test_variance_decomposition_known_answer():
    """Errors e = (1, 2, 3, 4) σ_a with a latent part σ_a² and a noise part 2 σ_a²:
    coverage |e| <= 1.96 σ of the latent alone 1/4 (e <= 1.96 σ_a), of the noise alone
    2/4 (e <= 2.77 σ_a), of both 3/4 (e <= 3.39 σ_a); means and the noise share (2/3)
    written out; a zero variance covers a zero error only."""
    from l4acados.examples.lane_change.closed_loop import variance_decomposition

    sa2 = np.array([1e-6, 4e-8, 1e-4, 2.5e-7])  # one σ_a² per output
    k = np.arange(1.0, 5.0)[:, None]
    parts = np.stack([k ** 2 * sa2, np.tile(sa2, (4, 1)), np.tile(2 * sa2, (4, 1))],
                     axis=-1)
    dec = variance_decomposition(parts)
    assert list(dec) == ["v", "beta", "omega", "delta"]
    for j, d in enumerate(dec.values()):
        assert d["mse"] == pytest.approx(7.5 * sa2[j], rel=1e-12)
        assert d["latent"] == pytest.approx(sa2[j], rel=1e-12)
        assert d["noise"] == pytest.approx(2 * sa2[j], rel=1e-12)
        assert d["noise_share"] == pytest.approx(2 / 3, rel=1e-12)
        assert (d["coverage_latent"], d["coverage_noise"], d["coverage"]) == (0.25, 0.5, 0.75)
    parts[:, :, 2] = 0.0  # no noise: the noise alone covers nothing (the errors are > 0)
    parts[0, :, 0] = 0.0  # ... except a zero error
    dec = variance_decomposition(parts)
    assert all(d["coverage_noise"] == 0.25 and d["noise_share"] == 0.0 for d in dec.values())
    with pytest.raises(ValueError, match="expected shape"):
        variance_decomposition(parts[:, :3])


def test_noise_at_bound_flags_outputs_held_at_min_noise():
    from types import SimpleNamespace

    from l4acados.examples.lane_change.experiment import NOISE_BOUND_MARGIN, noise_at_bound

    fit = SimpleNamespace(hyperparameters={"noise": [1.2e-6, 1e-6, 2e-6, 2e-5]})
    assert noise_at_bound(fit, 1e-6) == [True, True, False, False]
    assert noise_at_bound(fit, 1e-9) == [False] * 4
    assert NOISE_BOUND_MARGIN * 1e-6 > 1.2e-6


# ----------------------------------------------------------------------------- controller
def test_nominal_mpc_qps_converge(course):
    """The nominal SQP-RTI closed loop through the run-in and the first lane change
    (~270 cycles): every QP converges (QP status 0; SQP-RTI reports status 0 also for a QP
    stopped at ``qp_iter_max``, so the QP status is what tells). With acados' default
    square-root Riccati recursion (``qp_ric_alg = 1``) the PyPI build's HPIPM stopped at
    ``qp_iter_max`` from cycle 157 on and ȧ_x chattered (``MpcSettings.qp_ric_alg``)."""
    from l4acados.examples.lane_change.closed_loop import run_closed_loop
    from l4acados.examples.lane_change.controller import (
        LaneChangeMPC,
        MpcSettings,
        lane_change_ocp,
        make_nominal_mpc,
    )

    settings = MpcSettings()
    assert lane_change_ocp(course, settings=settings).solver_options.qp_solver_ric_alg == 0
    x0 = start_state(course, settings.v_ref)
    ctl = LaneChangeMPC(make_nominal_mpc(course, settings), settings)
    ctl.initialize(x0)
    log = run_closed_loop(ctl, true_vehicle(), x0, name="nominal",
                          px_end=x0[IX["px"]] + 45.0)
    assert log.aborted is None and log.X.shape[0] > 250
    assert np.all(log.status == 0)
    assert log.qp_status is not None and log.qp_status.shape == log.status.shape
    assert np.all(log.qp_status == 0), np.flatnonzero(log.qp_status)
    metrics = compute_metrics(log, course, true_vehicle(), settings.v_ref)
    assert metrics["qp_unconverged"] == 0 and metrics["solver_failures"] == 0


def test_metrics_count_unconverged_qps(course):
    n = 10
    X = np.zeros((n, NX))
    X[:, IX["px"]] = np.linspace(1.0, 2.0, n)
    X[:, IX["v"]] = V_REF
    qp = np.zeros(n, dtype=int)
    qp[[2, 5, 6]] = 2
    log = ClosedLoopLog("qp", 0.02, X, np.zeros((n, NU)), np.full(n, 1e-3),
                        np.zeros(n, dtype=int), np.zeros(0, dtype=int), np.zeros((0, 2, NX)),
                        qp_status=qp)
    assert compute_metrics(log, course, true_vehicle())["qp_unconverged"] == 3
    log.qp_status = None
    assert compute_metrics(log, course, true_vehicle())["qp_unconverged"] is None


# ----------------------------------------------------------------------------- experiment
@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    pytest.importorskip("gpytorch")
    from _cli import run_cli

    out = tmp_path_factory.mktemp("lane_change")
    # a subprocess, as a user runs it: exit status 0, no acados C lines on stdout
    proc = run_cli(["lane-change", "--quick", "--out", str(out), "--no-progress"],
                   tmp_path_factory.mktemp("cwd"))
    assert "nominal SQP-RTI" in proc.stdout and "zoGPMPC" in proc.stdout
    return out, json.loads((out / "results.json").read_text())


@pytest.mark.slow
def test_quick_experiment_writes_outputs(quick_run):
    out, res = quick_run
    for name in ("results.md", "results.json", "lane_change.png", "signals.png",
                 "calibration.png"):
        assert (out / name).stat().st_size > 0
    table = (out / "results.md").read_text()
    assert "## Calibration of the GP's one-step predictions" in table
    assert "nominal SQP-RTI" in table and "zoGPMPC" in table
    assert res["gp"]["data_points"] == 136
    assert res["gp"]["gp_noise"] == "learned"
    assert res["gp"]["lengthscale_prior"] == "range-gamma"
    for key in ("paper+rates/excited/seed0", "paper+rates/plain"):
        assert len(res["gp"][key]["input_range"]) == 8
        assert all(r > 0 for r in res["gp"][key]["input_range"])
    assert res["gp"]["paper+rates/excited/seed0"]["inputs"] == [
        "v", "beta", "omega", "delta", "delta_des", "a_x", "jerk", "delta_des_rate"]
    assert "Diagnostics" in table


@pytest.mark.slow
def test_nominal_mpc_tracks_poorly(quick_run):
    nominal = quick_run[1]["metrics"]["nominal SQP-RTI"]
    assert nominal["completed"]
    assert nominal["boundary_violations"] > 0
    assert nominal["lateral_error_max_m"] > 0.5


@pytest.mark.slow
def test_zogpmpc_improves_on_nominal(quick_run):
    """The paper's finding, with GP data from the excited identification run (seed 0),
    GP inputs with the input rates (the default; with the paper's six inputs alone two
    of five excitation seeds gave an unstable GP linearization and a failed run)."""
    from l4acados.examples.lane_change.simulate import label

    m = quick_run[1]["metrics"]
    nominal, zo = m["nominal SQP-RTI"], m[label("paper+rates", "excited")]
    assert zo["completed"] and zo["solver_failures"] == 0
    assert zo["boundary_violations"] == 0
    assert zo["lateral_error_rms_m"] < 0.7 * nominal["lateral_error_rms_m"]
    assert zo["lateral_error_max_m"] < 0.7 * nominal["lateral_error_max_m"]
    assert zo["jerk_rms_m_s3"] < nominal["jerk_rms_m_s3"]
    assert zo["steer_rate_rms_rad_s"] < nominal["steer_rate_rms_rad_s"]
    assert zo["lateral_jerk_rms_m_s3"] < nominal["lateral_jerk_rms_m_s3"]
    # every cycle was timed (the "well within the 20 ms control cycle" claim is read from
    # the results table: wall times depend on the machine's load, not asserted here)
    for res in (nominal, zo):
        assert 0.0 < res["time_mean_ms"] <= res["time_max_ms"] < math.inf
        assert 0.0 <= res["time_std_ms"] < math.inf


@pytest.mark.slow
def test_gp_from_the_plain_nominal_run_works_with_the_input_rates(quick_run):
    """The paper's own protocol: GP data from the noise-free nominal run. With the paper's
    six GP inputs alone its GP made the prediction model unstable at straight driving
    (spectral radius 1.2-1.4, the run failed at once: its inputs are nearly collinear and
    the δ residual depends on δ̇_des, which they leave out); with the input rates as GP
    inputs (the residual g(x, u) of the paper's Eq. 1) the same data give a stable model
    and the paper's improvement."""
    from l4acados.examples.lane_change.simulate import label

    res = quick_run[1]
    rho = res["gp"]["spectral_radius_at_start"]
    assert rho["true model"] == pytest.approx(1.0, abs=1e-3)
    assert rho["nominal + GP (paper+rates/plain)"] < 1.05
    assert rho["nominal + GP (paper+rates/excited/seed0)"] < 1.01
    nominal, zo = res["metrics"]["nominal SQP-RTI"], res["metrics"][label("paper+rates",
                                                                            "plain")]
    assert zo["completed"] and zo["solver_failures"] == 0
    assert zo["boundary_violations"] == 0
    assert zo["lateral_error_rms_m"] < 0.7 * nominal["lateral_error_rms_m"]


@pytest.mark.slow
def test_every_zogpmpc_run_has_its_calibration(quick_run):
    """One-step z-scores of the GP along each zoGPMPC closed loop: every residual state,
    one sample per control cycle that has a successor one model step (5 cycles) later;
    for the excited-data row also on a held-out identification run."""
    from l4acados.examples.lane_change.experiment import HELD_OUT_SUFFIX
    from l4acados.examples.lane_change.simulate import label

    res = quick_run[1]
    calib = res["calibration"]
    row = label("paper+rates", "excited")
    assert set(calib) == {row, row + HELD_OUT_SUFFIX, label("paper+rates", "plain")}
    zo = res["metrics"][row]
    for key, c in calib.items():
        assert list(c["outputs"]) == ["v", "beta", "omega", "delta"]
        for out in c["outputs"].values():
            if key == row:
                assert out["n"] == zo["cycles"] - 5
            assert out["n"] > 700
            # the nominal-data row is not calibrated (its one noise-free run is interpolated,
            # its fitted noise ~1e-8, its closed loop leaves the data): δ 43.8 % on both
            # acados builds with the lengthscale prior (40.0 % without it, the marginal
            # likelihood alone; 69 % on PyPI acados before MpcSettings.qp_ric_alg, when its
            # nominal closed loop chattered)
            low = 0.4 if "nominal run" in key else 0.5
            assert low < out["coverage"]["95"] <= out["coverage"]["99"] <= 1.0, (key, out)
        # the variance decomposition covers what the z-scores cover, and the noise part is
        # the controller's Σ_w (the GP's learned noise, s_y² σ_n²)
        dec = c["decomposition"]
        for name, out in c["outputs"].items():
            assert dec[name]["coverage"] == pytest.approx(out["coverage"]["95"], abs=1e-12)
            assert dec[name]["coverage_latent"] <= dec[name]["coverage"]
            assert dec[name]["coverage_noise"] <= dec[name]["coverage"]
        gp = res["gp"]["paper+rates/" + ("plain" if "nominal run" in key else "excited/seed0")]
        np.testing.assert_allclose([dec[n]["noise"] for n in c["outputs"]],
                                   np.square(gp["process_noise_std"]), rtol=1e-9)


@pytest.fixture(scope="module")
def five_seeds(tmp_path_factory):
    """The quick study over 5 excitation seeds, excited data only (the calibration claims
    are over seeds: one run is ~800 strongly correlated steps)."""
    pytest.importorskip("gpytorch")
    from _cli import run_cli

    out = tmp_path_factory.mktemp("lane_change_5")
    run_cli(["lane-change", "--quick", "--seeds", "5", "--datasets", "excited", "--out",
             str(out), "--no-progress"], tmp_path_factory.mktemp("cwd5"))
    return json.loads((out / "results.json").read_text())


@pytest.mark.slow
def test_excited_data_row_is_calibrated_over_five_seeds(five_seeds):
    """Issue 22, pooled over 5 seeds (~4000 steps a row): the default row's one-step
    predictions (GP inputs with the input rates, data from the excited run, the learned
    noise as Σ_w, the lengthscale prior ℓ/r ~ Gamma(3, 6)) are calibrated on a held-out
    identification run (v / β / ω / δ 92.8 / 95.3 / 95.8 / 94.4 % on PyPI acados, 92.7 /
    95.9 / 95.7 / 93.9 % on acados 0.6) and, for β, ω and δ, near nominal along the
    zoGPMPC closed loop (91.0 / 91.7 / 92.7 %; 91.7 / 91.8 / 91.3 %, z std 1.01-1.11);
    v stays conservative there (99.1 %; 99.5 %: the loop runs faster than the
    identification data, its latent variance alone covers 98.6 %, lane_change/simulate.py).
    Without the prior (the marginal likelihood alone) δ was conservative too: 98.6 / 98.1 %
    on the closed loop (over the upper bound here). With the noise held at the earlier
    bound 1e-6, β and ω on the held-out run were 98.0 / 96.9 % (98.3 / 97.4 %) and
    99.1 / 98.1 % on the closed loop. Fig. 6's claim on every seed: no boundary
    violation."""
    from l4acados.examples.lane_change.experiment import HELD_OUT_SUFFIX
    from l4acados.examples.lane_change.simulate import label

    calib = five_seeds["calibration"]
    row = label("paper+rates", "excited")
    held_out, closed = calib[row + HELD_OUT_SUFFIX], calib[row]
    assert held_out["runs"] == closed["runs"] == 5
    for name, c in held_out["outputs"].items():
        assert 0.90 <= c["coverage"]["95"] <= 0.975, (name, c)
        assert 0.97 <= c["coverage"]["99"], (name, c)
        assert 0.85 < c["std"] < 1.15 and abs(c["mean"]) < 0.3, (name, c)
    for name, c in closed["outputs"].items():
        assert 0.88 <= c["coverage"]["95"], (name, c)
        assert 0.95 <= c["coverage"]["99"], (name, c)
        if name in ("beta", "omega", "delta"):
            assert c["coverage"]["95"] <= 0.975 and 0.85 < c["std"] < 1.2, (name, c)
    runs = five_seeds["robustness"][row]
    assert len(runs) == 5
    assert all(r["completed"] and r["boundary_violations"] == 0 for r in runs)


@pytest.mark.slow
def test_fitted_noise_is_an_estimate_not_its_lower_bound(quick_run):
    """Issue 22: the simulation is noise-free, and the maximum-likelihood noise of β and ω
    lies near 5e-7-1e-6 (standardized). With the earlier lower bound min_noise = 1e-6 the
    fit stopped at the bound on 4 of 5 seeds (seed 0: 1.26e-6 and 1.31e-6), the noise was
    the bound, and the predictive variance near the data, which scales with it, over-
    covered the closed loop (β, ω 99.1 / 98.1 % at 95 %, 5 seeds; with the bound at 1e-9:
    94.9 / 96.5 %). Every GP row's fitted noise stays clear of its bound."""
    gp = quick_run[1]["gp"]
    assert gp["min_noise"] <= 1e-8
    rows = [k for k, v in gp.items() if isinstance(v, dict) and "noise_at_lower_bound" in v]
    assert set(rows) == {"paper+rates/excited/seed0", "paper+rates/plain"}
    for key in rows:
        assert not any(gp[key]["noise_at_lower_bound"]), (key, gp[key]["hyperparameters"])


@pytest.mark.slow
def test_aborted_runs_are_marked_where_and_why(quick_run):
    out, res = quick_run
    table = (out / "results.md").read_text()
    aborted = {k: m for k, m in res["metrics"].items() if m["aborted"]}
    for name, m in aborted.items():
        assert m["abort_note"].startswith("aborted at p_x = ")
        assert m["aborted"] in m["abort_note"]
        assert f"| {name} | no ({m['abort_note']}) |" in table
    for m in res["metrics"].values():
        if not m["aborted"]:
            assert m["abort_note"] is None


def test_abort_note_says_where_and_why():
    X = np.zeros((26, NX))
    X[:, IX["px"]] = np.linspace(-20.0, -11.0, 26)
    log = ClosedLoopLog(name="zo", dt=0.02, X=X, U=np.zeros((26, NU)),
                        solve_time=np.zeros(26), status=np.full(26, 4),
                        prediction_steps=np.zeros(0, dtype=int), X_pred=np.zeros((0, 2, NX)),
                        aborted="25 consecutive solver failures")
    assert log.abort_note() == ("aborted at p_x = -11.0 m (t = 0.5 s): 25 consecutive "
                                "solver failures")
    log.aborted = None
    assert log.abort_note() is None
