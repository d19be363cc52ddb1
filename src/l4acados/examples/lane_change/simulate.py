r"""ISO 3888-1 double lane change at 30 km/h: nominal SQP-RTI vs zoGPMPC (paper, Fig. 6).

The experiment, following the paper's Sec. IV-C:

1. *nominal*: SQP-RTI MPC on the basic nominal model (:func:`.model.nominal_vehicle`),
   driving the "real" vehicle (:func:`.model.true_vehicle`) through the course;
2. GP data, ``D = 136`` points equally spaced along a driven path
   (:func:`.closed_loop.gp_training_data`), from one of two runs (``--datasets``):
   ``plain``, the nominal run itself (the paper's protocol), or ``excited``, the same
   nominal controller with a small random excitation on the applied input rates
   (:class:`.closed_loop.InputExcitation`, ``--excitation``, ``--seeds``): the
   simulation is noise-free, and without excitation the GP inputs of one closed-loop run
   are nearly collinear (see :mod:`.closed_loop`); an exact GP is trained on the
   residual of :math:`(v, β, ω, δ)` (``B_d = [0_{3×4}; I_4; 0_{3×4}]``, :mod:`.gp`) with
   the paper's inputs :math:`(v, β, ω, δ, δ_{des}, a_x)` (``--gp-features paper``) or
   these plus the input rates :math:`(\dot a_x, \dot δ_{des})` (``paper+rates``);
3. *zoGPMPC*: the same nominal model plus the GP, SQP-RTI, with the track-boundary
   constraint tightened for :math:`p = 95\,\%`, on the same course.

With ``--exact-reference`` (default outside ``--quick``) an MPC on the true model is run
too. Writes ``results.md`` (table and diagnostics: how well the GP inputs explain the
targets, the spectral radius of each linearized prediction model at the start, the
predicted position uncertainty, the excitation-seed study, the one-step calibration of
every zoGPMPC run's GP: z-scores of the realized residual against the GP's prediction,
:mod:`.experiment`), ``results.json`` (all metrics, settings, GP hyperparameters),
``lane_change.png`` (Fig. 6), ``signals.png`` and ``calibration.png`` (z-score histograms
against :math:`\mathcal N(0, 1)`) into ``--out``. A run that stopped early (solver
failures) is marked in the table and the figures with where and why.

*GP inputs, noise and calibration* (issue 22). The paper's GP inputs for the lane change
are the six states :math:`(v, β, ω, δ, δ_{des}, a_x)` (Sec. IV-C), its residual model is
:math:`g(x(k), u(k))` (Eq. 1). In this simulation, over one model step the residual of δ
depends on the commanded rate :math:`\dot δ_{des}` (the lag integrates the set-point
ramp) and that of v on :math:`\dot a_x`: with the six state inputs alone δ's one-step
prediction was not calibrated (z std 1.39, 79 % inside the 95 % interval, excitation seed
0) and two of five excitation seeds gave an unstable GP linearization (failed runs; with
the learned noise as Σ_w, below). The GP inputs are
therefore :math:`(v, β, ω, δ, δ_{des}, a_x, \dot a_x, \dot δ_{des})` by default, a
deviation from the paper (``--gp-features paper+rates``; ``paper`` gives the paper's six;
the paper does not say how its vehicle's steering residual relates to the commanded rate,
nor compare its GP's uncertainty with the realized residual). With them the paper's
protocol, GP data from the nominal run, works too (stable prediction model, Fig. 6's
improvement).

The simulation is noise-free, so the GP's fitted likelihood noise is its estimate of what
its inputs do not explain: mainly the input's variation within a model step (the plant is
controlled every 20 ms, the model holds ``u`` for 0.1 s), the :math:`v(k)` of the paper's
Eq. 3. It is the controller's process noise, :math:`Σ_w = B_d\operatorname{diag}(s_y^2
σ_n^2)B_d^\top` (:meth:`.gp.FittedResidualGP.process_noise`), and the calibration predicts
with the latent variance plus this noise: counted once, as the controller propagates it
(``--gp-noise latent``: Σ_w = 0 and the latent variance alone, the earlier setup).

The GP lengthscales carry a hyperprior tied to the data's extent (:mod:`.gp`,
``--lengthscale-prior``): :math:`\ell_{j,i}/r_i \sim \operatorname{Gamma}(3, 6)`, with
:math:`r_i` the training inputs' range in input ``i`` (BoTorch's former default for inputs
scaled to the unit cube: mode a third, mean half of the range), maximized with the marginal
likelihood (MAP); ``none``: the marginal likelihood alone (the earlier setup),
``range-bound``: :math:`\ell \le r`. The paper fits its GPs by the marginal likelihood
after "basic data preprocessing" and states no hyperprior or bound.

Measured (``--quick --seeds 5``, pooled, coverage of the 95 % interval for v / β / ω / δ,
PyPI acados unless said; acados 0.6 within 1.4 points (docs/zero-order-gpmpc.md);
``results.md`` has the tables, with the *variance decomposition*
(:func:`.closed_loop.variance_decomposition`): the mean squared one-step error against the
latent and the noise part, and what each part alone covers):

- *The noise's lower bound* (found this round). The simulation is noise-free: what the GP
  inputs leave unexplained in β and ω is tiny, and the maximum-likelihood noise of these
  outputs is 4.8e-7 to 1.0e-6 (standardized; 1000 instead of 200 Adam steps: the same).
  With the earlier lower bound ``min_noise = 1e-6`` the fit stopped at the bound on 4 of 5
  seeds (and on the nominal-data row's β, ω, δ): the noise was the bound, not an
  estimate, and the latent variance near the training data, which scales with the
  noise, with it. The bound is now 1e-9 (``--min-noise``, a numerical guard that does not
  bind; a fit held at it is flagged in ``results.json`` and logged). Closed loop, β / ω:
  99.1 / 98.1 % → **94.9 / 96.5 %** (z std 0.75 / 0.81 → 0.90 / 0.89); held-out
  identification run 98.0 / 96.9 % → 95.3 / 94.9 %; v and δ unchanged (their noise is
  fitted, 20-470× above the old bound). Per seed the closed loop's β, ω coverage spreads
  over 85-100 % (one run is ~800 strongly correlated steps), the pooled figure is the
  summary. (The PyPI figures in this list were measured while that build's QPs stopped
  at ``qp_iter_max`` and its closed loops chattered, RMS ȧ_x 0.375 against 0.035 m/s³
  on acados 0.6; fixed by ``MpcSettings.qp_ric_alg``: since, both builds give held-out
  93.6-95.7 % and closed-loop β, ω 91-92 %, see docs/zero-order-gpmpc.md.) With
  acados 0.6 the same change gave on the held-out run 94.2 / 95.3 / 96.1 /
  94.9 % (was 94.2 / 98.3 / 97.4 / 94.9 %) and on the closed loop 100 / 90.7 / 92.1 /
  98.3 % (was 100 / 95.0 / 94.9 / 98.2 %): β, ω there slightly under-covered, with
  z std 1.06 / 1.05 and z mean +0.20 / +0.27 (the mean's bias where the loop leaves the
  data, not the variance's size).
- *The lengthscale prior* (this round; the bullets below it were measured without it).
  Why: on the nominal-data row, one noise-free run, the marginal likelihood is degenerate:
  with 1000 instead of 200 Adam steps its noise goes to the 1e-9 guard on all four outputs
  while lengthscales and outputscales grow together (the δ GP's ℓ up to 42, σ_f² up to 59,
  standardized; at 200 steps ℓ/r up to 3.4): a near-polynomial interpolant. Its closed loop
  leaves the data (faster than the nominal run; 1.3 training standard deviations off along
  the data's fifth principal direction) while every closed-loop point lies within 0.02-0.18
  lengthscales of a training point, so the latent variance stays small (δ: mean latent
  variance 0.16× the mean squared error). With the prior, 5 seeds: held-out identification
  run 92.8 / 95.3 / 95.8 / 94.4 % (was 93.6 / 95.1 / 95.7 / 94.7), **closed loop 99.1 /
  91.0 / 91.7 / 92.7 %** (was 99.2 / 91.2 / 91.8 / 98.6: δ now near nominal), nominal-data
  row **97.2 / 87.2 / 75.4 / 43.8 %** (was 84.2 / 84.6 / 70.9 / 40.0; δ z mean -0.77, std
  2.16: its mean is biased where its one run does not reach: the nominal run steers, |δ|
  above 30 % of its maximum, at v = 7.19-8.06 m/s, 5-95 %, the zoGPMPC loop at 8.30-8.36
  m/s, every manoeuvre an extrapolation in v); 0 boundary violations on
  every run, both builds. The rate 6 is BoTorch's, not tuned: 3 or 12 (evaluated on the
  earlier closed loops) give the nominal-data δ 41 or 60 %, the excited closed-loop δ 96.6
  or 92.5 % (β 91.9 or 97.1 %). Compared, chosen by this evidence: ``range-bound`` (closed loop
  96.8 / 98.7 / 96.1 / 95.3 %, nominal-data row 100 / 89.1 / 81.5 / 64.0 %, but every
  lengthscale at the bound, and the nominal-data row's closed loop left the corridor on 14
  cycles, e_c RMS 0.187 m); inputs whitened by the data's covariance (nominal-data row 98 /
  91 / 88 / 81 % on its earlier closed loop, but its own closed loop and one of five excited
  seeds did not reach the end); block cross-validation of the hyperparameters (5 and 10
  contiguous blocks: nominal-data β or δ down to 37 / 33 %); the noise prior Gamma(1.1,
  0.05) on top (no change); the outputscale fixed at the targets' variance (held-out β, ω
  86 %); 1000 Adam steps with the prior (nominal-data δ 48 %, its noise at the guard); a
  noise floor at the simulator's own unexplained level (the effect of the input's variation
  within a model step, the nominal model on 20 ms steps with the applied against the mean
  input: on the zoGPMPC closed loop 1e-7 to 1e-5 standardized, at most 1 % of the
  nominal-data row's mean squared one-step error there, δ 1.2e-3; the integrator's error
  is deterministic, no noise): no remedy.
  (Whitening's closed loops aside, these last five were evaluated on the earlier fits'
  closed loops and the held-out runs, not with closed loops of their own.)
- *v stays conservative on the closed loop* (99.1 % with the prior; before it v and δ:
  97.5 / 98.2 % (z std 0.70 / 0.75;
  held-out identification run 92.3 / 93.3 %, z std 1.07 / 1.05). The decomposition bounds
  it: on the closed loop the latent variance *alone* already covers 96.5 / 96.7 % (mean
  latent variance 2.1× / 0.96× the mean squared error), the noise adds the rest (noise
  share, median: 0.18 / 0.43); on the held-out identification run the latent variance
  alone covers 84.8 / 71.6 % and the noise is needed (both: 92.3 / 93.3 %). A constant
  noise cannot serve both: the residual's unexplained part is heteroscedastic — on the
  identification run the one-step error per σ_n grows from 0.7 to 3.5 across the
  quartiles of |δ̇_des| and with the input's variation within a model step (the
  excitation's steps; 5× larger RMS than on the closed loop) — and the closed loop runs
  where the identification data are sparse (v 8.26-8.40 m/s against 7.27-8.22 m/s, 5-95 %:
  the nominal MPC of the identification run loses speed, its model lacks the drivetrain
  losses; input-rate RMS 0.18 against 0.83 m/s³ for ȧ_x, 0.06 against 0.16 rad/s for
  δ̇_des), so its latent variance is set by distance to data while its error is small.
- *Tried and not adopted* (5 seeds unless said; the first three with the old bound): excitation
  aligned with the model steps (no excitation step inside a sampled window: v 93.5 %, δ
  **84.3 %**, β, ω 99.5 / 99.2 %); the ȧ_x excitation at 0.15 instead of 0.5 m/s³ (v 90.4
  %, β 100 %: the identification run's ȧ_x is mostly the nominal MPC's own); the
  outputscale and noise refitted by the likelihood of a first zoGPMPC closed loop's
  one-step residuals, training data kept (on a second closed loop v / β / ω / δ 94.5 /
  98.1 / 98.7 / 95.4 %, but on the held-out identification run 71.6 / 93.9 / 93.7 / 64.3
  %, and a second closed-loop run per seed); 1000 Adam steps with the new bound (ω 98.0 %,
  δ 99.9 %: the converged lengthscales give δ more latent variance); a second data round
  with the new bound (68 identification + 68 zoGPMPC points, seeds 0 and 1: on the next
  closed loop ω 97.6 / 99.7 %, δ 99.1 %; on the held-out identification run β, ω, δ 70-81
  %); outputscale and noise of each output scaled together by the maximum of the
  block cross-validation likelihood over that common scale (5 contiguous blocks of the
  data, the posterior mean unchanged, GPML Sec. 5.4.2's closed form for left-out blocks;
  tried 2026-12-25, 5 seeds): factors 0.36-2.1 on the nominal-data row, whose closed loop
  went to v / β / ω / δ 75.9 / 73.4 / 52.0 / 75.5 % (was 97.2 / 87.2 / 75.4 / 43.8: δ
  better, the others worse, as the data's own blocks say the GP is over-dispersed in
  v, β, ω where the closed loop finds it over-confident), the excited rows 0.70-1.33,
  their coverage within 2.4 points of before. Earlier rounds: leave-one-out
  hyperparameters, a linear mean, an affine fit plus GP,
  the second data round with the old bound (β, ω 100 %; 136 closed-loop points alone: β, ω
  75-80 %), half the excitation (``--excitation 0.025``, 3 seeds: δ 75 %, β 100 %).
- The row with data from the nominal run is not calibrated (without the prior: v / β / ω /
  δ 84.2 / 84.6 / 70.9 / 40.0 % on both builds, δ z std 2.41; with it 97.2 / 87.2 / 75.4 /
  43.8 %, δ z std 2.16; 92.4 / 99.9 / 98.1 / 69.4 % on the PyPI build's chattering loop):
  its noise-free data are nearly collinear, one run that the GP interpolates (its fitted
  noise for β, ω ~7e-9), and the nominal run is far from the zoGPMPC closed loop. The old bound 1e-6
  held three of its four noises and made it less over-confident (PyPI 93.9 / 100 / 100 /
  72.6 %, acados 0.6 100 / 100 / 100 / 86.5 %); a bound is no remedy for data that do not
  cover the closed loop. A heteroscedastic noise would not change v's figure (its latent
  variance alone covers 98.6 % of the closed loop with the prior) and would lower β, ω, δ
  (the closed loop's small input rates, noise share only 0.04-0.22 there): not built.

What the paper states (constraint satisfaction at p = 95 %, the improvement over the
nominal MPC) holds for every seed: 0 boundary violations, e_c RMS 0.135 ± 0.002 m against
0.309 m for the nominal MPC (with the prior: 0.128-0.139 m, nominal-data row 0.148 m). The
paper leaves open how its GP's uncertainty compares with the realized residual, how the
noise and lengthscale hyperparameters are bounded or given priors, and how its
identification data relate to the closed loop's operating range.

``--quick`` (the test suite's mode) skips the exact-model reference (one solver build
less) and runs one excitation seed instead of five; course, controllers, GP training and
the closed-loop runs are the full ones (they take seconds; an under-trained GP changes
the outcome).

The runs are a study (:mod:`l4acados.study`, tasks in :mod:`.tasks`): one task for the
seed-free runs and one per excitation seed, on local processes with ``--workers K`` or on
Ray with ``--ray [ADDRESS]``, each finished task written at once to ``--out/tasks.jsonl``
(``--resume`` continues). With several seeds ``results.md`` adds mean ± std [95 % CI] over
seeds of the excited-data zoGPMPC rows and their boundary-violation rate next to 1 - p.

Usage: ``l4acados lane-change [--out DIR] [--quick] [--datasets excited,plain]
[--gp-features paper,paper+rates] [--seeds 5 | --seeds 0,1,2] [--workers K] [--ray]``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from l4acados.examples.lane_change.experiment import (
    GP_FEATURE_SETS,
    GP_NOISE_MODES,
    _limit_threads,
    label,
    run_experiment,
)
from l4acados.examples.lane_change.gp import MIN_NOISE
from l4acados.examples.lane_change.model import nominal_vehicle, true_vehicle
from l4acados.examples.lane_change.tasks import (
    assemble,
    calibration_markdown,
    pooled_calibration,
    seed_table,
    study_tasks,
)

__all__ = ["GP_FEATURE_SETS", "label", "main", "run_experiment"]

logger = logging.getLogger(__name__)

def _fmt(v: Any, digits: int = 3) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return "–" if math.isnan(v) else f"{v:.{digits}f}"
    return str(v)


def results_table(metrics: dict[str, dict[str, Any]]) -> str:
    """Markdown table of the metrics of each controller."""
    head = ("| controller | reached the end | e_c RMS [m] | e_c max [m] | boundary violations "
            "[cycles] | max violation [m] | RMS ȧ_x [m/s³] | RMS δ̇_des [rad/s] | "
            "RMS lateral jerk [m/s³] | RMS v − v_ref [m/s] | time/cycle [ms] | max [ms] | "
            "solver failures | QPs not converged |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, m in metrics.items():
        t = f"{_fmt(m['time_mean_ms'], 2)} ± {_fmt(m['time_std_ms'], 2)}"
        qp = m.get("qp_unconverged")
        done = _fmt(m["completed"]) + (f" ({m['abort_note']})" if m.get("abort_note") else "")
        lines.append(
            f"| {name} | {done} | {_fmt(m['lateral_error_rms_m'])} | "
            f"{_fmt(m['lateral_error_max_m'])} | {m['boundary_violations']} | "
            f"{_fmt(m['boundary_violation_max_m'])} | {_fmt(m['jerk_rms_m_s3'])} | "
            f"{_fmt(m['steer_rate_rms_rad_s'])} | {_fmt(m['lateral_jerk_rms_m_s3'])} | "
            f"{_fmt(m['speed_error_rms_m_s'])} | {t} | {_fmt(m['time_max_ms'], 2)} | "
            f"{m['solver_failures']} | {'–' if qp is None else qp} |")
    return "\n".join(lines) + "\n"


def _json_ready(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_ready(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _load_note() -> str:
    try:
        return f", load average {os.getloadavg()[0]:.1f} at the end"
    except OSError:
        return ""


def _diagnostics(result: dict[str, Any]) -> list[str]:
    gp = result["gp"]
    lines = ["", "## Diagnostics", "",
             "R² of an affine least-squares fit of the GP targets (residuals of v, β, ω, δ "
             "over one model step) on the GP inputs:", "",
             "| GP inputs (data) | v | β | ω | δ |", "|---|---|---|---|---|"]
    for info in gp.values():
        if isinstance(info, dict) and "linear_r2_of_targets" in info:
            r2 = " | ".join(f"{v:.3f}" for v in info["linear_r2_of_targets"])
            seed = "" if info["seed"] is None else f", seed {info['seed']}"
            lines.append(f"| {', '.join(info['inputs'])} ({info['dataset']} data{seed}) | "
                         f"{r2} |")
    lines += ["", "Spectral radius of the linearized prediction model ∂x⁺/∂x at the start "
              "state (straight driving at v_ref; > 1: unstable):", ""]
    for name, rho in gp["spectral_radius_at_start"].items():
        lines.append(f"- {name}: {rho:.3f}")
    lines += ["", "Largest predicted lateral-position standard deviation (any stage, any "
              "cycle):", ""]
    for log in result["logs"]:
        if log.pos_cov is not None and log.pos_cov.size:
            sd = np.sqrt(np.max(log.pos_cov[:, :, 1, 1]))
            lines.append(f"- {log.name}: {sd:.3g} m")
    rob = {k: v for k, v in result["robustness"].items() if len(v) > 1}
    for name, rows in rob.items():
        lines += ["", f"Excitation seeds, {name} (first row: the table's run):", "",
                  "| seed | ρ at start | reached the end | solver failures | e_c RMS [m] | "
                  "e_c max [m] | boundary violations | RMS ȧ_x [m/s³] | RMS δ̇_des [rad/s] | "
                  "RMS lateral jerk [m/s³] |", "|" + "---|" * 10]
        for r in rows:
            lines.append(
                f"| {r['seed']} | {r['spectral_radius_at_start']:.3f} | {_fmt(r['completed'])} "
                f"| {r['solver_failures']} | {_fmt(r['lateral_error_rms_m'])} | "
                f"{_fmt(r['lateral_error_max_m'])} | {r['boundary_violations']} | "
                f"{_fmt(r['jerk_rms_m_s3'])} | {_fmt(r['steer_rate_rms_rad_s'])} | "
                f"{_fmt(r['lateral_jerk_rms_m_s3'])} |")
    return lines + [""]


def write_outputs(result: dict[str, Any], out: Path, *, quick: bool) -> dict[str, Path]:
    """``results.md``, ``results.json``, ``lane_change.png``, ``signals.png`` and, with
    zoGPMPC runs, ``calibration.png`` in ``out``; runs that stopped early are marked
    where and why in the table and the figures."""
    from l4acados.examples.lane_change.plots import plot_lane_change, plot_signals

    out.mkdir(parents=True, exist_ok=True)
    course, settings = result["course"], result["settings"]
    table = results_table(result["metrics"])
    md = ["# ISO 3888-1 double lane change at 30 km/h: nominal SQP-RTI vs zoGPMPC", "",
          f"Control cycle {1e3 * result['logs'][0].dt:.0f} ms, N = {settings.N}, "
          f"model step {settings.dt} s, track constraint p = {result['probability']:.0%}, "
          f"GP data D = {result['gp']['data_points']}"
          f"{' (quick mode)' if quick else ''}. Machine: {platform.processor() or 'cpu'}, "
          f"{os.cpu_count()} logical CPUs, 1 thread"
          f"{_load_note()}.", "", table, *_diagnostics(result)]
    paths = {"markdown": out / "results.md", "json": out / "results.json",
             "figure": out / "lane_change.png", "signals": out / "signals.png"}
    paths["markdown"].write_text("\n".join(md))
    payload = {
        "metrics": result["metrics"], "robustness": result["robustness"],
        "gp": result["gp"], "quick": quick,
        "probability": result["probability"], "gp_iterations": result["gp_iterations"],
        "settings": asdict(settings), "course": asdict(course),
        "lane_widths_m": list(course.lane_widths),
        "vehicle_true": asdict(true_vehicle()), "vehicle_nominal": asdict(nominal_vehicle()),
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0],
                    "cpus": os.cpu_count()},
    }
    calib = {k: (c if "runs" in c else pooled_calibration([c]))
             for k, c in result.get("calibration", {}).items() if c is not None}
    payload["calibration"] = {k: {kk: v for kk, v in c.items() if kk not in ("z", "parts")}
                              for k, c in calib.items()}
    paths["json"].write_text(json.dumps(_json_ready(payload), indent=2))
    plot_lane_change(result["logs"], course, paths["figure"])
    plot_signals(result["logs"], course, paths["signals"])
    if calib:
        from l4acados.examples.lane_change.closed_loop import RESIDUAL_NAMES
        from l4acados.examples.race_car.plots import plot_calibration

        notes = {log.name: log.abort_note() for log in result["logs"] if log.abort_note()}
        from l4acados.examples.lane_change.experiment import HELD_OUT_SUFFIX

        # the held-out check on a second title line (the row names are long)
        panels = {k.replace(HELD_OUT_SUFFIX, "\n" + HELD_OUT_SUFFIX.lstrip(": ")): c["z"]
                  for k, c in calib.items()}
        paths["calibration"] = plot_calibration(panels, RESIDUAL_NAMES,
                                                out / "calibration.png", notes=notes)
        with paths["markdown"].open("a") as f:
            f.write("\n" + calibration_markdown(
                calib, notes, gp_noise=result["gp"].get("gp_noise", "learned")))
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="l4acados lane-change",
                                     description="ISO 3888-1 double lane change: nominal "
                                                 "SQP-RTI vs zoGPMPC (paper, Fig. 6)")
    parser.add_argument("--out", type=Path, default=Path("outputs") / "lane_change",
                        help="output folder (default: ./outputs/lane_change)")
    parser.add_argument("--quick", action="store_true",
                        help="no exact-model reference (one solver build less; for tests)")
    parser.add_argument("--gp-features", default="paper+rates",
                        help="comma-separated GP input sets: paper, paper+rates "
                             "(default: paper+rates)")
    parser.add_argument("--gp-noise", default="learned", choices=GP_NOISE_MODES,
                        help="learned: the GP's fitted noise is the controller's Σ_w and "
                             "part of the calibrated prediction (default); latent: Σ_w = 0, "
                             "latent variance only")
    parser.add_argument("--datasets", default="excited,plain",
                        help="comma-separated GP data sources: excited (identification run "
                             "with input excitation), plain (the nominal run itself)")
    parser.add_argument("--excitation", type=float, default=0.05,
                        help="excitation amplitude on δ̇_des [rad/s] (ȧ_x: 10x [m/s³])")
    parser.add_argument("--seeds", default=None,
                        help="excitation seeds: a count S (seeds 0..S-1) or a comma-separated "
                             "list (default: 1 with --quick, else 5); with several, "
                             "results.md adds mean ± std [95%% CI] over seeds")
    parser.add_argument("--min-noise", type=float, default=MIN_NOISE,
                        help="lower bound of the GP noise variance (standardized targets)")
    parser.add_argument("--lengthscale-prior", default="range-gamma",
                        choices=("range-gamma", "range-bound", "none"),
                        help="GP lengthscales: range-gamma (default): hyperprior l / r ~ "
                             "Gamma(3, 6), r the training inputs' range; range-bound: l <= r; "
                             "none: marginal likelihood alone")
    parser.add_argument("--data-points", type=int, default=136, help="GP data points D")
    parser.add_argument("--probability", type=float, default=0.95,
                        help="satisfaction probability of the track constraint")
    parser.add_argument("--gp-iterations", type=int, default=200,
                        help="Adam iterations of the GP hyperparameter fit")
    parser.add_argument("--exact-reference", action=argparse.BooleanOptionalAction,
                        default=None, help="also run an MPC on the true model")
    parser.add_argument("--cache-dir", default=None, help="solver build cache")
    parser.add_argument("--threads", type=int, default=1, help="torch / BLAS threads")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    from l4acados.study.cli import add_study_arguments, runner_options

    add_study_arguments(parser, seeds=False)
    args = parser.parse_args(argv)
    features = tuple(f.strip() for f in args.gp_features.split(",") if f.strip())
    bad = [f for f in features if f not in GP_FEATURE_SETS]
    if bad or not features:
        parser.error(f"--gp-features: expected names in {sorted(GP_FEATURE_SETS)}, got {bad}")
    datasets = tuple(d.strip() for d in args.datasets.split(",") if d.strip())
    if not datasets or any(d not in ("excited", "plain") for d in datasets):
        parser.error(f"--datasets: expected names in ['excited', 'plain'], got {datasets}")
    if "excited" in datasets and not args.excitation > 0:
        parser.error(f"--excitation: expected > 0, got {args.excitation}")
    if not 0.5 <= args.probability < 1.0:
        parser.error(f"--probability: expected a value in [0.5, 1), got {args.probability}")
    _limit_threads(args.threads)
    try:
        if args.seeds is None:
            seeds: tuple[int, ...] = (0,) if args.quick else (0, 1, 2, 3, 4)
        elif "," in args.seeds:
            seeds = tuple(int(v) for v in args.seeds.split(",") if v.strip())
        else:
            seeds = tuple(range(int(args.seeds)))
    except ValueError:
        parser.error(f"--seeds: expected a count or comma-separated integers, got "
                     f"{args.seeds!r}")
    if not seeds or len(set(seeds)) != len(seeds):
        parser.error(f"--seeds: expected at least one seed, each once, got {args.seeds!r}")
    from l4acados.study import run_tasks

    tasks = study_tasks(quick=args.quick, features=features, datasets=datasets, seeds=seeds,
                        excitation=args.excitation, n_points=args.data_points,
                        probability=args.probability, gp_iterations=args.gp_iterations,
                        min_noise=args.min_noise, exact_reference=args.exact_reference,
                        threads=args.threads, gp_noise=args.gp_noise,
                        lengthscale_prior=(None if args.lengthscale_prior == "none"
                                           else args.lengthscale_prior))
    run = run_tasks(tasks, out=args.out, progress=not args.no_progress, desc="lane change",
                    **runner_options(args))
    if not run.records["base"].ok:
        sys.stdout.write(f"the nominal runs failed: {run.records['base'].error}\n")
        return 1
    result = assemble(run, seeds, args.probability, args.gp_iterations)
    paths = write_outputs(result, args.out, quick=args.quick)
    tasks_line = (f"Tasks: {result['tasks']['total']}, {result['tasks']['failed']} failed"
                  + "".join(f"\n- failed: {k}: {v}" for k, v in
                            result["tasks"]["errors"].items()) + "\n")
    extra = ["", tasks_line]
    data = json.loads(paths["json"].read_text())
    data["tasks"] = result["tasks"]
    if len(seeds) > 1 and result["per_seed"]:
        table, numbers = seed_table(result["per_seed"], len(seeds), args.probability)
        extra = ["", f"## Over {len(seeds)} excitation seeds ({', '.join(map(str, seeds))}): "
                 "mean ± std [95 % confidence interval of the mean]", "",
                 "Boundary violations: share of the control cycles on the course in which "
                 "the vehicle body left the corridor (the tightened constraint).", "",
                 table, tasks_line]
        data["over_seeds"] = numbers
    paths["json"].write_text(json.dumps(_json_ready(data), indent=2))
    with paths["markdown"].open("a") as f:
        f.write("\n".join(extra))
    sys.stdout.write(results_table(result["metrics"]))
    sys.stdout.write("\n" + "\n".join(extra[1:]))
    sys.stdout.write(f"\nwritten: {', '.join(str(p) for p in paths.values())}\n")
    return 1 if run.failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
