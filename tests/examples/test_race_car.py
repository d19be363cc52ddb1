"""The racing example (paper Sec. IV-B, Table I): geometry, model, cost, and the findings
of the study in its quick mode (450 closed-loop steps of the key rows)."""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest

from l4acados.examples.race_car.controller import MPCCConfig, cost_matrix, stage_cost
from l4acados.examples.race_car.model import (
    CarSimulator,
    NumericFunction,
    car_ode,
    nominal_parameters,
    rk4_function,
    slip_angles,
    true_parameters,
)
from l4acados.examples.race_car.track import Segment, Track, default_track


@pytest.fixture(scope="module")
def track() -> Track:
    return default_track()


# ------------------------------------------------------------------ track
def test_track_is_closed_smooth_and_arc_length_parameterised(track):
    th = np.linspace(0.0, track.length, 3000)
    speed = np.linalg.norm(track.derivative(th), axis=1)
    np.testing.assert_allclose(speed, 1.0, atol=1e-3)
    np.testing.assert_allclose(track.centerline(track.length), track.centerline(0.0),
                               atol=1e-12)
    kappa = track.curvature(th)
    # corners of radius 0.25..0.5 m (smoothing keeps the peaks a little below 1/0.25)
    assert 2.5 < np.max(np.abs(kappa)) < 4.5
    # continuous curvature: |dκ/dθ| bounded (a raw arc-straight layout would jump)
    assert np.max(np.abs(np.diff(kappa) / np.diff(th))) < 50.0
    # the total turning of a simple closed curve is 2π
    phi = np.unwrap(track.tangent_angle(th))
    assert abs(phi[-1] - phi[0] - 2 * np.pi) < 1e-2


def test_track_projection_and_errors(track):
    rng = np.random.default_rng(1)
    for theta in rng.uniform(0, track.length, 20):
        phi = track.tangent_angle(theta)[0]
        normal_right = np.array([np.sin(phi), -np.cos(phi)])
        offset = rng.uniform(-0.15, 0.15)
        p = track.centerline(theta)[0] + offset * normal_right
        th = track.project(p, theta + 0.1)
        assert abs(th - theta) < 1e-6
        ec, el = track.errors(p, th)
        assert ec[0] == pytest.approx(offset, abs=1e-8)  # e_c > 0: right of the centerline
        assert abs(el[0]) < 1e-8
    # laps are not wrapped
    assert track.project(track.centerline(0.2)[0], track.length + 0.1) == pytest.approx(
        track.length + 0.2, abs=1e-6)


def test_track_casadi_matches_numpy(track):
    X, Y, T = ca.SX.sym("X"), ca.SX.sym("Y"), ca.SX.sym("T")
    f = ca.Function("e", [X, Y, T], list(track.casadi_errors(X, Y, T)))
    p, theta = np.array([1.0, 0.3]), 7.3
    ec, el = track.errors(p, theta)
    out = f(p[0], p[1], theta)
    assert float(out[0]) == pytest.approx(ec[0], abs=1e-12)
    assert float(out[1]) == pytest.approx(el[0], abs=1e-12)


def test_track_layout_errors():
    S, A = Segment.straight, Segment.arc
    with pytest.raises(ValueError, match="360"):
        Track([S(free=True), A(0.5, 90), S(free=True)])
    with pytest.raises(ValueError, match="two free straights"):
        Track([S(1.0), A(0.5, 180), S(1.0), A(0.5, 180)])
    with pytest.raises(ValueError, match="width"):
        Track([S(free=True), A(0.5, 180), S(free=True), A(0.5, 180)], width=0.0)


# ------------------------------------------------------------------ model and cost
def test_model_is_defined_at_standstill_and_reversing():
    x, u = ca.SX.sym("x", 9), ca.SX.sym("u", 3)
    p = true_parameters()
    f = ca.Function("f", [x, u], [car_ode(x, u, p.vector(), p)])
    jac = ca.Function("J", [x, u], [ca.jacobian(car_ode(x, u, p.vector(), p), x)])
    for vx in (-0.5, 0.0, 0.05, 1.0):
        xs = np.array([0, 0, 0, vx, 0.1, 2.0, 0.5, 0.3, 0])
        assert np.all(np.isfinite(np.asarray(f(xs, np.zeros(3)))))
        assert np.all(np.isfinite(np.asarray(jac(xs, np.zeros(3)))))
    af, ar = slip_angles(np.array([0, 0, 0, 0.0, 0.0, 0.0, 0, 0.2, 0]), p)
    assert float(af) == pytest.approx(0.2) and float(ar) == pytest.approx(0.0)


def test_simulator_and_nominal_model():
    truth, nominal = true_parameters(), nominal_parameters()
    assert nominal.gamma == 0.0 and truth.gamma == 0.5  # RWD vs 4WD
    assert nominal.Df > truth.Df and nominal.Dr > truth.Dr  # over-estimated grip
    sim = CarSimulator(dt=1 / 30, noise_std=(0, 0, 0))
    x = np.array([0, 0, 0, 2.0, 0, 0, 0.5, 0.2, 0])
    xn = sim.step(x, np.zeros(3))
    # the controller's 3-step RK4 of the true model is close to the 10-substep truth
    F = rk4_function(1 / 30, 3, truth)
    np.testing.assert_allclose(np.asarray(F(x, np.zeros(3), truth.vector())).ravel(), xn,
                               atol=1e-3)
    assert xn[5] > 0.5  # it turns left


def test_numeric_function_equals_the_plain_casadi_call():
    """The buffered calls of the online row's nominal model give the plain call's numbers
    bit for bit, each call from its own arguments (a new array every time); a function
    with a sparse result falls back to the plain call."""
    truth = true_parameters()
    F = rk4_function(1 / 30, 3, truth)
    fast = NumericFunction(F)
    assert fast._trigger is not None  # the buffers are used here (CasADi >= 3.6)
    rng = np.random.default_rng(4)
    outs = []
    for _ in range(5):
        x, u = rng.uniform(-1, 1, 9) + np.r_[0, 0, 0, 2, 0, 0, 0, 0, 0], rng.uniform(-1, 1, 3)
        ref = np.asarray(F(x, u, truth.vector())).ravel()
        out = fast(x, u, truth.vector())
        np.testing.assert_array_equal(out, ref)
        outs.append(out)
    assert len({id(o) for o in outs}) == 5 and not np.array_equal(outs[0], outs[1])
    a = ca.SX.sym("a", 2)
    sparse = NumericFunction(ca.Function("s", [a], [ca.vertcat(a[0], ca.SX(1, 1))]))
    assert sparse._trigger is None
    np.testing.assert_array_equal(sparse(np.array([3.0, 4.0])), [3.0, 0.0])


def test_cost_is_bounded_below_and_rewards_progress(track):
    cfg = MPCCConfig()
    Q = cost_matrix(cfg)
    assert np.min(np.linalg.eigvalsh(Q)) > 0
    x = np.zeros((2, 9))
    x[:, :2] = track.centerline(np.array([1.0, 1.0]))
    x[:, 8] = 1.0
    u = np.array([[0, 0, 1.0], [0, 0, 3.0]])
    cost = stage_cost(track, cfg, x, u)
    assert np.all(cost > 0) and cost[1] < cost[0]


def test_gp_targets_vanish_for_a_perfect_model():
    pytest.importorskip("gpytorch")
    from l4acados.examples.race_car import gp

    truth = true_parameters()
    sim = CarSimulator(truth, dt=1 / 30, substeps=3, noise_std=(0, 0, 0))
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.normal(size=(5, 3)), rng.uniform(1, 3, 5),
                         rng.normal(0, 0.1, (5, 2)), rng.uniform(0, 1, 5),
                         rng.uniform(-0.3, 0.3, 5), rng.uniform(0, 5, 5)])
    U = rng.normal(size=(5, 3))
    Xn = np.array([sim.step(x, u) for x, u in zip(X, U, strict=True)])
    Y = gp.transition_targets(X, U, Xn, truth, 1 / 30, 3)
    assert Y.shape == (5, 3)
    np.testing.assert_allclose(Y, 0.0, atol=1e-12)
    assert gp.B_D.shape == (9, 3) and np.all(gp.B_D[[3, 4, 5], [0, 1, 2]] == 1)


# ------------------------------------------------------------------ CLI
def test_cli_rejects_unknown_rows(tmp_path):
    from l4acados.examples.race_car.simulate import main

    with pytest.raises(SystemExit, match="unknown rows"):
        main(["--rows", "exact-rti,warp-drive", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="probability"):
        main(["--probability", "1.5", "--out", str(tmp_path)])


def test_dependencies_are_run_first():
    from l4acados.examples.race_car.simulate import _needed

    assert _needed(["zo-d400-rti"]) == ["nominal-rti", "zo-d0-rti", "zo-d400-rti"]
    assert _needed(["exact-sqp"]) == ["exact-sqp"]


def test_track_violations_count_each_side_after_the_initial_state():
    from l4acados.examples.race_car.tasks import track_violations

    # the initial state (outside, 0.9) is not counted; 0.5 is on the bound (inside)
    v = track_violations(np.array([0.9, 0.1, 0.6, 0.5, -0.7, -0.2, 0.55, -0.5]), 0.5)
    assert v["upper"] == {"count": 2, "steps": 7, "rate": 2 / 7}
    assert v["lower"] == {"count": 1, "steps": 7, "rate": 1 / 7}
    empty = track_violations(np.array([0.0]), 0.5)
    assert empty["upper"]["steps"] == 0 and np.isnan(empty["upper"]["rate"])


def test_time_targets_are_ratios_of_the_rows_measured():
    from types import SimpleNamespace

    from l4acados.examples.race_car.simulate import targets_markdown, time_targets

    def row(wall, cpu):
        return SimpleNamespace(time_total=np.asarray(wall), time_total_cpu=np.asarray(cpu))

    res = {"nominal-rti": row([1.0, 1.0, 4.0], [1.0, 1.0, 1.0]),
           "zo-d400-rti": row([2.0, 2.0, 2.0], [1.9, 2.1, 2.0]),
           "zo-online100-rti": row([1.0, 2.0, 3.0], [1.6, 1.6, 1.6])}
    t = {x["row"]: x for x in time_targets(res)}
    assert set(t) == {"zo-d400-rti", "zo-online100-rti"}  # no inducing row: no target
    d400 = t["zo-d400-rti"]
    assert d400["ratio_mean"] == pytest.approx(1.0) and d400["pass_mean"]
    assert d400["ratio_median"] == pytest.approx(2.0) and d400["pass_median"]
    assert d400["ratio_cpu_median"] == pytest.approx(2.0) and d400["pass_cpu_median"]
    online = t["zo-online100-rti"]
    assert online["ratio_cpu_median"] == pytest.approx(1.6) and not online["pass_cpu_median"]
    md = targets_markdown(list(t.values()))
    assert md.count("\n") == 4 and "1.60 MISS" in md
    assert targets_markdown([]) == ""


# ------------------------------------------------------------------ the study
@pytest.fixture(scope="module")
def quick_study(tmp_path_factory):
    """``l4acados race --quick``: 450 steps of the key rows, with plots."""
    pytest.importorskip("gpytorch")
    from _cli import run_cli

    out = tmp_path_factory.mktemp("race_quick")
    # a subprocess, as a user runs it: exit status 0, no acados C lines on stdout
    proc = run_cli(["race", "--quick", "--out", str(out), "--no-progress"],
                   tmp_path_factory.mktemp("cwd"))
    assert "| Exact model |" in proc.stdout and "Computation-time targets" in proc.stdout
    return out, json.loads((out / "table.json").read_text())


def test_quick_study_writes_table_and_figures(quick_study):
    out, data = quick_study
    for name in ("table.md", "table.json", "fig4_distance.png", "fig5_trajectories.png",
                 "tube.png", "calibration.png"):
        assert (out / name).stat().st_size > 0, name
    md = (out / "table.md").read_text()
    assert "## Calibration of the one-step predictions" in md
    assert "## The tube: back-off of the track constraint" in md
    table, targets = md.split("\n## Computation-time targets")
    assert table.count("\n| ") == 1 + len(data["rows"])  # header + one line per row
    assert {t["row"] for t in data["time_targets"]} == {"zo-d400-rti", "zo-online100-rti",
                                                        "zo-ind400-rti"}
    assert targets.count("PASS") + targets.count("MISS") == 3 * len(data["time_targets"])
    for row in data["rows"].values():
        assert row["failures"] == 0
        total, prep, fbk = (row[k][0] for k in ("time_total_ms", "time_prep_ms",
                                                  "time_fbk_ms"))
        assert total == pytest.approx(prep + fbk, rel=1e-9) and total > 0


def test_every_qp_of_the_quick_study_converges(quick_study):
    """No row applies unconverged QPs: SQP-RTI reports status 0 also for a QP that HPIPM
    stopped at ``qp_iter_max`` (the lane-change loop chattered so on the PyPI build), so
    the count of QPs whose status was not 0 is what tells. The table shows it."""
    out, data = quick_study
    head = (out / "table.md").read_text().split("\n")[2]
    assert "QPs not converged" in head
    for key, row in data["rows"].items():
        assert row["qp_unconverged"] == 0, key
        # HPIPM iterations per step (summed over an SQP step's QPs) below qp_iter_max per QP
        assert 0 < row["qp_iter_mean"] < 50 * row["sqp_iter_mean"], key


def test_closed_loop_counts_qps_stopped_at_the_iteration_limit(track):
    """The per-step QP record catches what SQP-RTI's status hides: with QP tolerances of
    1e-15 HPIPM stops the QPs at ``qp_iter_max`` (QP status 2) while every step reports
    status 0; with the example's tolerances all converge."""
    from l4acados.examples.race_car.closed_loop import run_closed_loop
    from l4acados.examples.race_car.experiment import ROWS, StudyConfig, _Study

    cfg = MPCCConfig()
    study = _Study(StudyConfig(steps=40, progress=False), cfg, track, None)
    runs = {}
    for tol in (None, 1e-15):
        mpc, _, params = study._controller(ROWS["nominal-rti"])
        if tol is not None:
            for field in ("qp_tol_stat", "qp_tol_eq", "qp_tol_ineq", "qp_tol_comp"):
                mpc.solver.options_set(field, tol)
        sim = CarSimulator(dt=cfg.dt, noise_std=(0.0, 0.0, 0.0), rng=0)
        runs[tol] = run_closed_loop(mpc, track, cfg, sim, params, n_steps=40,
                                      optimizer="SQP-RTI", warmup_iterations=0)
    ok, cut = runs[None], runs[1e-15]
    assert ok.qp_status.shape == ok.qp_iter.shape == (40,)
    assert ok.qp_unconverged == 0 and np.all(ok.qp_status == 0) and np.all(ok.qp_iter < 50)
    assert ok.summary()["qp_unconverged"] == 0
    assert np.all(cut.status == 0) and cut.failures == 0  # SQP-RTI does not tell
    assert np.all(cut.qp_iter == 50)  # qp_iter_max
    assert set(np.unique(cut.qp_status)) <= {0, 2} and cut.qp_unconverged > 20
    assert cut.qp_unconverged == np.count_nonzero(cut.qp_status)  # one QP per RTI step


def test_finding_nominal_crashes_exact_does_not(quick_study):
    rows = quick_study[1]["rows"]
    assert rows["nominal-rti"]["crashed"]
    assert not rows["exact-rti"]["crashed"]
    assert not rows["exact-sqp"]["crashed"]


def test_finding_prior_gp_is_cautious(quick_study):
    """Paper, Fig. 4: with D = 0 the car stays closer to the centerline (than with the exact
    model and than with data) and respects the tightened track constraint."""
    rows = quick_study[1]["rows"]
    d0, exact = rows["zo-d0-rti"], rows["exact-rti"]
    assert not d0["crashed"]
    assert d0["laps"] < exact["laps"] - 0.2
    assert d0["mean_abs_dist"] < exact["mean_abs_dist"]  # closer to the centerline
    assert d0["mean_abs_dist"] < rows["zo-d400-rti"]["mean_abs_dist"]
    for side in ("upper", "lower"):  # target 1 - p = 1 %; one short run: a loose bound
        assert d0["violations"][side]["rate"] <= 0.03, side


def test_every_gp_row_has_calibrated_one_step_predictions(quick_study):
    """The z-scores (y - μ)/σ of every GP row along its closed loop: near N(0, 1), the
    95 % interval covering near 95 % of the steps, for each of the three outputs. The
    inducing-point row too: it predicts with FITC (with the paper's subset of regressors,
    ``--inducing-variance sor``, ω had z std 1.50 and 82 % coverage in this run: its
    variance shrinks away from the 10 inducing points and its mean is worse)."""
    study = quick_study[1]["study"]
    gp_rows = [k for k, r in study.items() if r["gp"] is not None]
    assert set(gp_rows) == {"zo-d0-rti", "zo-d400-rti", "zo-ind400-rti", "zo-online100-rti"}
    for key in gp_rows:
        calib = study[key]["calibration"]
        assert "z" not in calib  # the z-scores go into the figure only
        assert list(calib["outputs"]) == ["v_x", "v_y", "omega"]
        for name, c in calib["outputs"].items():
            assert c["n"] == 450, (key, name)
            assert abs(c["mean"]) < 0.4, (key, name, c)
            assert 0.6 < c["std"] < 1.3, (key, name, c)
            assert 0.88 <= c["coverage"]["95"] <= 1.0, (key, name, c)
            assert 0.95 <= c["coverage"]["99"] <= 1.0, (key, name, c)
        # stage 1 is not tightened: Σ_1 has no position part (B_d, Σ_w on velocities)
        assert calib["tube"]["1"]["backoff_mean"]["mean"] == 0.0
        assert calib["tube"]["10"]["backoff_mean"]["mean"] > 0.0
    for key in ("exact-rti", "nominal-rti"):
        assert study[key]["calibration"] is None
    assert quick_study[1]["config"]["inducing_variance"] == "fitc"


def test_finding_data_improves_the_gp(quick_study):
    rows = quick_study[1]["rows"]
    d0, exact = rows["zo-d0-rti"]["laps"], rows["exact-rti"]["laps"]
    for key in ("zo-d400-rti", "zo-ind400-rti", "zo-online100-rti"):
        row = rows[key]
        assert not row["crashed"], key
        assert row["laps"] > d0 + 0.15, key  # clearly more than without data
        assert row["laps"] > exact - 0.2, key  # close to the exact model
