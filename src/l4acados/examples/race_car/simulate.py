r"""Autonomous miniature racing with zoGPMPC: the study of the paper's Sec. IV-B, Table I.

Rows (``--rows``, keys below), all measured in one command on this machine:

=====================  ==============================================================
key                    controller
=====================  ==============================================================
``exact-rti``          MPCC with the exact (ground-truth) model, SQP-RTI
``nominal-rti``        MPCC with the nominal model (RWD, over-estimated grip), SQP-RTI
``zo-d0-rti``          zoGPMPC, exact GP without data (the prior), SQP-RTI
``zo-d400-rti``        zoGPMPC, exact GP, 400 random points of the ``zo-d0-rti`` run
``zo-ind400-rti``      zoGPMPC, inducing-point GP (10 points, FITC), same data
``zo-online100-rti``   zoGPMPC, exact GP learning online, at most 100 points
``exact-sqp``          as ``exact-rti`` with SQP (tol 1e-4, at most 30 iterations)
``nominal-sqp``        as ``nominal-rti`` with SQP
``zo-d0-sqp``          as ``zo-d0-rti`` with SQP (zero-order covariance updates)
``zo-d400-sqp``        as ``zo-d400-rti`` with SQP
``cautious-d400-sqp``  cautious GP-MPC: covariances fixed per sampling time, SQP
=====================  ==============================================================

Pipeline: the GP hyperparameters are fitted (GPyTorch, exact marginal likelihood) on the
transitions of the ``nominal-rti`` run; the ``D = 400`` rows use 400 random transitions
of the ``zo-d0-rti`` run, as in the paper. Runs a requested row depends on are run
even if not requested (and then not shown in the table).

*The prior* (``D = 0``). The paper states that the GP learns the residual of the
velocity prediction (Eq. 2) and that with ``D = 0``, "the prior GP uncertainty", the car
stays close to the centerline and respects the track constraint; it leaves open the mean
function, the hyperparameters and the data they come from. Without data a GP predicts
:math:`y \sim \mathcal N(m, s + \sigma_n^2)` at every state, and the controller propagates
:math:`\Sigma^d = s` per stage: the tube is calibrated only if :math:`m` and :math:`s` are
the residual's mean and spread. A zero mean with the marginal-likelihood outputscale
(the earlier setup) is not: the nominal model's error has a systematic part (the
over-estimated grip, e.g. :math:`\bar y_{v_y} \approx -0.03` m/s per step against a
spread of 0.04), which a zero-mean prior leaves in the prediction; errors of one sign
add up along the horizon, the planned stages ride the tightened bound and the car
crossed its track bound on ~9 % of the steps (target 1 - p = 1 %). So (``--gp-mean``,
``--prior``): every GP has a constant prior mean per output, fitted with the other
hyperparameters (:func:`.gp.fit_gp`), and the ``D = 0`` row's prior is matched to the
first two moments of the residual on the hyperparameter data (:func:`.gp.moment_prior`:
:math:`m = \bar y`, :math:`s = \overline{(y - m)^2} - \sigma_n^2`).

*Calibration* (``table.md`` sections and ``calibration.png``, every GP row,
:mod:`.experiment`): along each closed loop the one-step z-scores
:math:`(y(k) - \mu(k))/\sigma(k)`, :math:`\sigma^2 = \Sigma^d + \Sigma_w`, per output
(mean, std, coverage of the 95 / 99 % intervals), and per stage :math:`j` of the plan the
back-off :math:`\beta_j` against the realized :math:`e^c(k+j) - \hat e^c_j(k)`.

*The inducing-point row.* The paper uses the subset-of-regressors (SoR) approximation with
10 inducing points along the predicted trajectory. Its one-step predictions were
overconfident (seed 0, 450 steps, fitted GP noise: yaw-rate z std 1.50, 82 % of the
residuals inside the 95 % interval, against 1.03 / 94 % for the exact GP on the same 400
points along the same closed loop), and not only through its variance: SoR forces every
training point through the ``M = 10`` basis functions, so its mean is worse too (yaw-rate
RMS error 0.155 vs 0.109 rad/s); the DTC variance (:math:`k_{**} - Q_{**}` added, same mean)
only reached 85 %. FITC (:class:`~l4acados.models.gpytorch.SubsetOfRegressors`
``variance="fitc"``) gives each training point the noise
:math:`k_{ii} - Q_{ii} + \sigma_n^2`, so points the inducing points do not explain weigh
less: RMS error 0.121, z std 0.98 / 1.07 (v_y, ω), coverage 96 / 93 %. The row uses FITC
(``--inducing-variance sor`` gives the paper's).

*The GP noise* (``--gp-noise``) is fixed at the process noise the controller propagates,
:math:`B_d^+\Sigma_w B_d^{+\top}` (the measurement noise :math:`v(k)` of Eq. 2). Fitted with
the other hyperparameters, v_x was over-covered on every row (98 % inside the 95 %
interval, z std 0.72–0.82): its residual is almost pure process noise (second moment
1.0e-4 against :math:`\Sigma_w` = 1.0e-4), the fit gave it a noise of 3.7e-5 and short
lengthscales, and the latent variance held the rest, which the controller adds once more as
:math:`\Sigma_w`. With the noise fixed (2 seeds × 450 steps) every GP row's one-step 95 %
intervals cover 93.6–96.3 %, z std 0.92–1.07, laps and costs unchanged.

*The tube near the car.* The stage-1 back-off is zero, as the paper's formulation gives
it: :math:`\Sigma_0 = 0` (Eq. 4c) and :math:`\Sigma_1 = B_d\Sigma^d B_d^\top + \Sigma_w`
(Eq. 5) with :math:`B_d` and :math:`\Sigma_w` on the velocities only, so :math:`\Sigma_1`
has no position part and :math:`C\Sigma_1 C^\top = 0` for the track constraint. The
realized one-step change of :math:`e^c` is 0.48 ± 0.63 mm: the velocity residual acts
*during* the step, and the nominal positions integrate the nominal velocities. On the
nominal run (seed 0, 450 steps) the position residual is explained by the first-order
hold of the velocity residual, :math:`\Delta p \approx \tfrac{\Delta t}{2} R(\psi)\,
y_{v}`, :math:`\Delta\psi \approx \tfrac{\Delta t}{2} y_\omega` (correlation 0.94 /
0.96 / 0.93 for X, Y, ψ); after subtracting it the one-step :math:`e^c` error is
-0.04 ± 0.20 mm. So the principled fix is a state-dependent :math:`B_d(x)` with these
position rows (the GP's velocity residual integrated over the step), which the paper's
constant :math:`B_d` cannot express; it is not implemented here. The error is small
against the 40 mm safety margin, but it is a bias, carried along the plan: the mean
realized deviation grows with the stage (D = 400, seed 0: 0.9 / 1.6 / 2.8 mm at stages
2 / 5 / 10 against back-offs of 0.7 / 3.5 / 12 mm), so the near stages of the tube are
exceeded more often than :math:`1 - p`; far stages mostly measure the re-planning of the
closed loop, not the open-loop prediction.

Columns: computation time per sampling time, total / preparation / feedback, mean ± std
[ms] (preparation: everything before the state is measured: residual model, parameters,
acados linearization, covariance propagation, data updates; feedback: the QP, for SQP all
further iterations), mean closed-loop stage cost, laps in ``--steps`` steps at 30 Hz,
crashed (``|e_c| > w/2`` at some step), and extra columns: SQP iterations, mean and max
``|e_c|``.

Outputs in ``--out`` (default ``./outputs/race_car``): ``table.md``, ``table.json``,
``calibration.png`` (all seeds), ``fig4_distance.png``, ``fig5_trajectories.png``,
``tube.png`` (the first seed's runs), ``tasks.jsonl`` (every finished task, written at
once) and ``study.log``.

The rows run as a study (:mod:`l4acados.study`, tasks in :mod:`.tasks`): ``--seeds S``
repeats every row over the seeds ``--seed .. --seed + S - 1`` (process noise, data
selection, with ``--x0-spread`` the initial lateral offset) and the table then gives
mean ± std [95 % confidence interval] over seeds, crashes as ``k/S`` and, next to the
target ``1 - p``, the empirical violation rate of each side of the tightened track
constraint. ``--workers K`` runs the tasks on K local processes, ``--ray [ADDRESS]`` on Ray;
the results (timings aside) are the same however they run. With several tasks side by
side on few cores the timing columns are slower than a serial run's: take timings from a
serial run (the default) on an idle machine. ``--resume`` continues an interrupted study.

Usage::

    l4acados race --demo                      # representative subset, a few minutes
    l4acados race                             # all rows, N_sim = 3000 (long)
    l4acados race --quick --out /tmp/race     # the test suite's short run
    l4acados race --rows exact-rti,zo-d0-rti --steps 600
    l4acados race --seeds 20 --workers 8      # Monte Carlo over 20 seeds, 8 processes
    l4acados race --seeds 20 --ray auto       # the same on a running Ray cluster
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from l4acados.examples.race_car.closed_loop import ClosedLoopResult
from l4acados.examples.race_car.controller import MPCCConfig
from l4acados.examples.race_car.experiment import (
    DEMO_ROWS,
    QUICK_ROWS,
    ROWS,
    Row,
    StudyConfig,
    _needed,
    _single_thread,
    _Study,
)
from l4acados.examples.race_car.tasks import (
    _qp_cell,
    _result,
    aggregate,
    calibration_markdown,
    study_tasks,
    table_markdown_seeds,
)
from l4acados.examples.race_car.track import Track, default_track

__all__ = ["ROWS", "Row", "StudyConfig", "main", "run_study"]

logger = logging.getLogger(__name__)



def run_study(keys: Sequence[str], cfg: StudyConfig | None = None,
              mpcc: MPCCConfig | None = None, *, track: Track | None = None,
              cache_dir: str | os.PathLike | None = None) -> dict[str, Any]:
    """Run the rows ``keys`` (and what they depend on); returns
    ``{"rows": {key: summary}, "results": {key: ClosedLoopResult}, ...}``."""
    cfg = cfg or StudyConfig()
    mpcc = mpcc or MPCCConfig()
    unknown = [k for k in keys if k not in ROWS]
    if unknown:
        raise ValueError(f"rows: expected keys from {list(ROWS)}, got {unknown}")
    study = _Study(cfg, mpcc, track or default_track(), cache_dir)
    t0 = time.perf_counter()
    with _single_thread(gp=any(ROWS[k].gp is not None for k in _needed(keys))):
        for key in _needed(keys):
            study.run(ROWS[key])
    rows = {k: {**asdict(ROWS[k]), **study.results[k].summary()} for k in keys}
    return {
        "rows": rows, "results": study.results, "requested": list(keys),
        "time_targets": time_targets({k: study.results[k] for k in keys}),
        "hyperparameters": None if study.hyper is None else study.hyper.as_dict(),
        "gp_fit_seconds": study.fit_seconds, "wall_seconds": time.perf_counter() - t0,
        "config": {**asdict(cfg), "mpcc": asdict(mpcc)},
        "track": {"length": study.track.length, "width": study.track.width,
                  "soft_bound": mpcc.track_bound(study.track)},
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count()},
    }


# ------------------------------------------------------------------------- table
def _pm(v: Sequence[float]) -> str:
    return f"{v[0]:.2f} ± {v[1]:.2f}"


def table_markdown(rows: dict[str, dict[str, Any]]) -> str:
    """Table I as markdown (times in ms: wall-clock mean ± std per sampling time, and the
    median CPU time of the calling thread for the same work; "QPs not converged": the
    run's QPs whose HPIPM status was not 0, which SQP-RTI applies without a failure
    status); rows with ``violations`` (the study runner's) get the violation rates of
    both sides of the tightened track constraint and, for zoGPMPC rows, the target
    ``1 - p`` (``violation_target``)."""
    head = ["Name", "Covariance", "Optimizer", "GP model", "D", "Time, total", "Time, prep",
            "Time, fdbk", "CPU, median", "Cost", "Laps", "Crashed", "SQP iter.",
            "mean abs(e_c) [m]", "max abs(e_c) [m]", "QPs not converged"]
    viol = all("violations" in r for r in rows.values())
    if viol:
        head += ["viol. e_c > r [%]", "viol. e_c < -r [%]", "target 1-p [%]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows.values():
        cells = [r["name"], r["covariance"] or "-", r["optimizer"], r["gp"] or "-",
                 "-" if r["D"] is None else str(r["D"]), _pm(r["time_total_ms"]),
                 _pm(r["time_prep_ms"]), _pm(r["time_fbk_ms"]),
                 f"{r.get('time_cpu_median_ms', float('nan')):.2f}", f"{r['cost']:.3f}",
                 f"{r['laps']:.2f}", "✗" if r["crashed"] else "",
                 f"{r['sqp_iter_mean']:.1f}", f"{r['mean_abs_dist']:.3f}",
                 f"{r['max_abs_dist']:.3f}", _qp_cell(r.get("qp_unconverged"))]
        if viol:
            target = r.get("violation_target")
            cells += [f"{100 * r['violations'][side]['rate']:.1f}" for side in ("upper", "lower")]
            cells.append("-" if target is None else f"{100 * target:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


#: (name, row, reference row, bound): time(row) <= bound * time(reference), Table I / issue 12
TIME_TARGETS = (
    ("zoGPMPC exact D=400 <= 2.0 x nominal (SQP-RTI)", "zo-d400-rti", "nominal-rti", 2.0),
    ("zoGPMPC online D=100 <= 1.5 x nominal (SQP-RTI)", "zo-online100-rti", "nominal-rti", 1.5),
    ("zoGPMPC inducing (M=10) <= exact, D=400 (SQP-RTI)", "zo-ind400-rti", "zo-d400-rti", 1.0),
)


def time_targets(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The computation-time targets whose rows were run (all rows of one run): ratio of the
    total time per sampling time, wall-clock by mean (Table I's column) and by median,
    and the calling thread's CPU time by median (robust to other processes on the
    machine: the rows run one after the other, so a load that changes between rows
    moves wall-clock ratios), each with its verdict."""
    out = []
    for name, key, ref, bound in TIME_TARGETS:
        if key not in results or ref not in results:
            continue
        a, b = results[key].time_total, results[ref].time_total
        mean, med = float(np.mean(a) / np.mean(b)), float(np.median(a) / np.median(b))
        ca, cb = results[key].time_total_cpu, results[ref].time_total_cpu
        cpu = float(np.median(ca) / np.median(cb)) if ca is not None and cb is not None \
            else float("nan")
        out.append({"target": name, "row": key, "reference": ref, "bound": bound,
                    "ratio_mean": mean, "ratio_median": med, "ratio_cpu_median": cpu,
                    "time_ms_mean": 1e3 * float(np.mean(a)),
                    "reference_ms_mean": 1e3 * float(np.mean(b)),
                    "cpu_ms_median": 1e3 * float(np.median(ca)) if ca is not None else None,
                    "reference_cpu_ms_median": 1e3 * float(np.median(cb))
                    if cb is not None else None,
                    "pass_mean": mean <= bound, "pass_median": med <= bound,
                    "pass_cpu_median": cpu <= bound})
    return out


def targets_markdown(targets: list[dict[str, Any]]) -> str:
    """The :func:`time_targets` as a markdown table (empty string if none)."""
    if not targets:
        return ""
    def verdict(ok: bool) -> str:
        return "PASS" if ok else "MISS"

    lines = ["| target | row / ref. [ms, wall mean] | row / ref. [ms, CPU median] | "
             "ratio: wall mean | wall median | CPU median |", "|---|---:|---:|---|---|---|"]
    for t in targets:
        cpu_ms = "-" if t["cpu_ms_median"] is None else \
            f"{t['cpu_ms_median']:.2f} / {t['reference_cpu_ms_median']:.2f}"
        lines.append(f"| {t['target']} | {t['time_ms_mean']:.2f} / {t['reference_ms_mean']:.2f}"
                     f" | {cpu_ms} | {t['ratio_mean']:.2f} {verdict(t['pass_mean'])} | "
                     f"{t['ratio_median']:.2f} {verdict(t['pass_median'])} | "
                     f"{t['ratio_cpu_median']:.2f} {verdict(t['pass_cpu_median'])} |")
    return "\n".join(lines) + "\n"


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# ------------------------------------------------------------------------- CLI
def _parse(argv: list[str] | None) -> argparse.Namespace:
    from l4acados.study.cli import add_study_arguments

    ap = argparse.ArgumentParser(
        prog="l4acados race",
        description="MPCC race car with zoGPMPC: closed-loop study of Table I (paper "
                    "Sec. IV-B). Writes table.md/.json, tasks.jsonl and figures into --out.")
    ap.add_argument("--out", type=Path, default=Path("outputs") / "race_car",
                    help="output folder (default: ./outputs/race_car)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true",
                      help=f"short run ({_QUICK_STEPS} steps) of the key rows (tests)")
    mode.add_argument("--demo", action="store_true",
                      help=f"representative subset, {_DEMO_STEPS} steps (a few minutes)")
    ap.add_argument("--rows", default=None,
                    help="comma-separated row keys or 'all' (default: all; with --quick / "
                         f"--demo their subsets); keys: {', '.join(ROWS)}")
    ap.add_argument("--steps", type=int, default=None,
                    help="closed-loop steps per row (default 3000; --quick "
                         f"{_QUICK_STEPS}, --demo {_DEMO_STEPS})")
    ap.add_argument("--seed", type=int, default=0,
                    help="the first seed (process noise, data selection); --seeds S runs "
                         "seed, seed+1, ..., seed+S-1")
    ap.add_argument("--x0-spread", type=float, default=0.0, metavar="M",
                    help="random initial lateral offset U(-M, M) [m] per seed (default 0: "
                         "every run starts on the centerline)")
    ap.add_argument("--probability", type=float, default=StudyConfig.probability,
                    help="per-stage probability of the tightened track constraint")
    ap.add_argument("--grip-factor", type=float, default=StudyConfig.grip_factor,
                    help="grip over-estimate of the nominal model")
    ap.add_argument("--gp-mean", choices=("constant", "zero"), default=StudyConfig.gp_mean,
                    help="GP prior mean: a constant per output fitted with the other "
                         "hyperparameters (default), or zero (the nominal model)")
    ap.add_argument("--prior", choices=("moments", "likelihood"), default=StudyConfig.prior,
                    help="the D = 0 row's prior: matched to the residual's mean and second "
                         "moment (default), or the marginal-likelihood fit of the other rows")
    ap.add_argument("--inducing-variance", choices=("fitc", "dtc", "sor"),
                    default=StudyConfig.inducing_variance,
                    help="the inducing-point row's approximation: FITC (default, "
                         "calibrated), DTC or the paper's subset of regressors")
    ap.add_argument("--gp-noise", choices=("process", "fitted"), default=StudyConfig.gp_noise,
                    help="GP likelihood noise: fixed at the process noise the controller "
                         "propagates (default) or fitted with the other hyperparameters")
    ap.add_argument("--no-plots", action="store_true", help="write no figures")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--ctypes", action="store_true",
                    help="ctypes for every solver (default: the controllers' automatic choice)")
    add_study_arguments(ap)
    return ap.parse_args(argv)


_QUICK_STEPS = 450
_DEMO_STEPS = 1500


def write_study_outputs(rows: dict[str, dict[str, Any]], meta: dict[str, Any], out: Path,
                        *, trajectories: dict[str, ClosedLoopResult], plots: bool = True,
                        mpcc: MPCCConfig | None = None) -> tuple[list[Path], str]:
    """``table.md`` and ``table.json`` of a study run by :func:`main`, and the figures of
    the first seed's runs (``trajectories``); returns the files and the markdown."""
    mpcc = mpcc or MPCCConfig()
    out.mkdir(parents=True, exist_ok=True)
    seeds, tasks = meta["seeds"], meta["tasks"]
    steps = meta["config"]["steps"]
    if len(seeds) == 1:
        first = {k: {**r, **r["per_seed"][str(seeds[0])], "violation_target":
                     r["violation_target"]} for k, r in rows.items() if r["per_seed"]}
        md = table_markdown(first) if first else ""
        note = f"seed {seeds[0]}"
    else:
        md = table_markdown_seeds(rows, len(seeds))
        note = (f"{len(seeds)} seeds {seeds[0]}..{seeds[-1]}: mean ± std over seeds "
                "[95 % confidence interval of the mean]")
    p = meta["config"]["probability"]
    text = (f"# Table I: autonomous miniature racing ({steps} steps at 30 Hz, {note})\n\n"
            + md + f"\nviol.: fraction of closed-loop steps with the measured e_c beyond the "
            f"controller's track bound r = {meta['track']['soft_bound']:.3f} m (each side a "
            f"tightened constraint of the zoGPMPC rows, target 1 - p = {100 * (1 - p):.1f} %)."
            f"\n\nTasks: {tasks['total']}, {tasks['finished']} finished, {tasks['failed']} "
            f"failed ({meta['runner']}).\n")
    for tid, err in tasks["errors"].items():
        text += f"- failed: {tid}: {err}\n"
    targets = targets_markdown(meta.get("time_targets", []))
    if targets:
        text += f"\n## Computation-time targets (same run, seed {seeds[0]})\n\n" + targets
    calib = calibration_markdown(rows, p)
    if calib:
        text += "\n" + calib
    # the pooled z-scores go into the figure, not into table.json
    z = {k: r["calibration"]["z"] for k, r in rows.items() if r.get("calibration")}
    rows = {k: ({**r, "calibration": {kk: vv for kk, vv in r["calibration"].items()
                                      if kk != "z"}} if r.get("calibration") else r)
            for k, r in rows.items()}
    files = [out / "table.md", out / "table.json"]
    files[0].write_text(text)
    first_rows = {k: {**asdict(ROWS[k]), **r["per_seed"][str(seeds[0])]}
                  for k, r in rows.items() if str(seeds[0]) in r["per_seed"]}
    files[1].write_text(json.dumps(_jsonable({"rows": first_rows, "study": rows, **meta}),
                                   indent=2))
    if plots and z:
        from l4acados.examples.race_car import plots as P
        from l4acados.examples.race_car.gp import OUTPUT_NAMES

        files.append(P.plot_calibration(z, OUTPUT_NAMES, out / "calibration.png"))
    if plots and trajectories:
        from l4acados.examples.race_car import plots as P

        tr = default_track()
        files += [P.plot_trajectories(trajectories, tr, out / "fig5_trajectories.png"),
                  P.plot_distance(trajectories, tr, mpcc, out / "fig4_distance.png")]
        tube = next((k for k in ("zo-d400-rti", "zo-online100-rti", "zo-d0-rti")
                     if k in trajectories and trajectories[k].snapshot is not None), None)
        if tube is not None:
            files.append(P.plot_tube(trajectories[tube], tr, mpcc, p, out / "tube.png",
                                     title=tube))
    return files, text


def main(argv: list[str] | None = None) -> int:
    from l4acados.study import run_tasks
    from l4acados.study.cli import runner_options

    args = _parse(argv)
    if args.rows in (None, ""):
        keys = list(QUICK_ROWS if args.quick else DEMO_ROWS if args.demo else ROWS)
    elif args.rows == "all":
        keys = list(ROWS)
    else:
        keys = [k.strip() for k in args.rows.split(",") if k.strip()]
    unknown = [k for k in keys if k not in ROWS]
    if unknown:
        raise SystemExit(f"l4acados race: unknown rows {unknown}; expected keys from "
                         f"{', '.join(ROWS)}")
    steps = args.steps or (_QUICK_STEPS if args.quick else _DEMO_STEPS if args.demo else 3000)
    if steps < 2:
        raise SystemExit(f"l4acados race: --steps: expected at least 2, got {steps}")
    if not 0.5 < args.probability < 1.0:
        raise SystemExit(f"l4acados race: --probability: expected a value in (0.5, 1), got "
                         f"{args.probability}")
    if args.x0_spread < 0:
        raise SystemExit(f"l4acados race: --x0-spread: expected >= 0, got {args.x0_spread}")
    cfg = StudyConfig(steps=steps, seed=args.seed, probability=args.probability,
                      grip_factor=args.grip_factor, gp_mean=args.gp_mean,
                      prior=args.prior, inducing_variance=args.inducing_variance,
                      gp_noise=args.gp_noise,
                      progress=False,
                      use_cython=False if args.ctypes else None)
    mpcc = MPCCConfig()
    if any(ROWS[k].gp is not None for k in _needed(keys)):
        with _single_thread(gp=True):  # a missing GPyTorch fails here, before any task
            pass
    seeds = [args.seed + i for i in range(args.seeds)]
    tasks = study_tasks(keys, cfg, mpcc, seeds, x0_spread=args.x0_spread)
    t0 = time.perf_counter()
    opts = runner_options(args)
    run = run_tasks(tasks, out=args.out, progress=not args.no_progress, desc="race",
                    **opts)
    rows = aggregate(run, keys, seeds, args.probability)
    hyper = {tid.split("/seed")[1]: {"fitted": rec.result["hyperparameters"],
                                     "prior (D = 0)": rec.result["prior"]}
             for tid, rec in run.records.items() if tid.startswith("hyperparameters/")
             and rec.ok}
    track = default_track()
    runner = ("Ray " + (opts["ray"] if opts["ray"] != "local" else "(local)")
              if opts["ray"] else f"{opts['workers']} worker processes"
              if opts["workers"] > 1 else "serial")
    meta = {
        "requested": keys, "seeds": seeds, "runner": runner,
        "tasks": {"total": len(run.records), "finished": len(run.records) - len(run.failed),
                  "failed": len(run.failed), "resumed": run.resumed,
                  "errors": {r.id: r.error for r in run.failed}},
        "hyperparameters": hyper, "wall_seconds": time.perf_counter() - t0,
        "config": {**asdict(cfg), "x0_spread": args.x0_spread, "mpcc": asdict(mpcc)},
        "track": {"length": track.length, "width": track.width,
                  "soft_bound": mpcc.track_bound(track)},
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count()}}
    first = {k: _result(run.records[f"{k}/seed{seeds[0]}"].result["trajectory"])
             for k in keys if run.records[f"{k}/seed{seeds[0]}"].ok}
    meta["time_targets"] = time_targets(first)
    files, text = write_study_outputs(rows, meta, args.out, trajectories=first,
                                      plots=not args.no_plots, mpcc=mpcc)
    print(text)
    print(f"wrote {', '.join(str(f) for f in files)}, {args.out / 'tasks.jsonl'} "
          f"({meta['wall_seconds']:.0f} s)")
    return 1 if run.failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
