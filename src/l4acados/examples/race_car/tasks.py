r"""Table I as a study of tasks (row × seed) for :mod:`l4acados.study`, and its multi-seed table.

Tasks of seed ``s`` (the ``--seed``, ``--seed + 1``, ...; process noise ``w``, the GP data
selection, the online GP's replacements and, with ``x0_spread > 0``, the initial lateral
offset are drawn from it):

- ``<row>/seed<s>`` for every row needed (:func:`~.experiment._needed`);
- ``hyperparameters/seed<s>``: the GP fit on the transitions of ``nominal-rti/seed<s>``,
  which every GP row of that seed depends on; the ``D = 400`` rows also depend on
  ``zo-d0-rti/seed<s>`` (their data).

A row task returns its :meth:`~.closed_loop.ClosedLoopResult.summary`, the violations of
the tightened constraint and, for the first seed and for runs other tasks need, the whole
closed-loop result (exact JSON round trip, :mod:`l4acados.study.encoding`).

Violations: the controller's track constraint :math:`-r \le e^c \le r` is tightened on
both sides for zoGPMPC (per-stage probability :math:`p`), so each side is one tightened
constraint with target violation probability :math:`1 - p`. Its empirical rate in one run
is the fraction of closed-loop steps :math:`k = 1..n` whose measured state has
:math:`e^c_k > r` (``upper``) or :math:`e^c_k < -r` (``lower``); over seeds the table gives
mean ± std [95 % CI] of the per-seed rates (:mod:`l4acados.study.stats`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from l4acados.study import StudyRun, Task, from_jsonable, summarize, to_jsonable

__all__ = ["aggregate", "calibration_markdown", "calibration_over_seeds",
           "hyperparameters_task", "row_task", "study_tasks", "table_markdown_seeds",
           "track_violations"]

#: summary fields averaged over seeds (the first element of [mean, std] pairs)
_METRICS = ("time_total_ms", "time_prep_ms", "time_fbk_ms", "cost", "laps", "max_abs_dist",
            "mean_abs_dist", "sqp_iter_mean", "mean_speed")


def _configs(settings: dict[str, Any]):
    from l4acados.examples.race_car.controller import MPCCConfig
    from l4acados.examples.race_car.experiment import StudyConfig

    cfg = dict(settings["config"])
    cfg["noise_std"] = tuple(cfg["noise_std"])
    mpcc = dict(settings["mpcc"])
    mpcc["T_bounds"] = tuple(mpcc["T_bounds"])
    return StudyConfig(**cfg, progress=False), MPCCConfig(**mpcc)


def _result(d: dict[str, Any]):
    from l4acados.examples.race_car.closed_loop import ClosedLoopResult

    return ClosedLoopResult(**from_jsonable(d))


def initial_state(track, seed: int, spread: float) -> np.ndarray | None:
    """The start on the centerline at ``θ = 0`` (``None``: the closed loop's default) moved
    sideways by ``U(-spread, spread)`` [m] drawn from ``seed``'s own stream."""
    if spread <= 0.0:
        return None
    x0 = np.zeros(9)
    x0[:2] = track.centerline(0.0)[0]
    phi = track.tangent_angle(0.0)[0]
    x0[2], x0[3] = phi, 1.0
    offset = np.random.default_rng([seed, 1]).uniform(-spread, spread)
    x0[:2] += offset * np.array([np.sin(phi), -np.cos(phi)])
    return x0


def _torch_first() -> None:
    """Import PyTorch before any acados solver is loaded in this (worker) process.

    acados' ``libqpOASES_e`` exports its own ``dpotrf_``/``dgemm_`` and is loaded with
    ``RTLD_GLOBAL``; a torch loaded after it resolves its LAPACK calls to those and
    crashes in the GP's Cholesky factorization. A worker may run a row without GP (acados
    only) before one with GP, so every task of the study imports torch first.
    """
    try:
        import torch  # noqa: F401

        import l4acados.models.gpytorch  # noqa: F401
    except ImportError:  # rows without GP need neither
        pass


def _seed_torch(seed: int) -> None:
    """GPyTorch draws random numbers from torch's global generator (the hyperparameter fit
    does); without a seed the results differ from process to process."""
    import torch

    torch.manual_seed(int(seed))


def hyperparameters_task(settings: dict[str, Any], inputs: dict[str, Any]) -> dict[str, Any]:
    """Fit the GP hyperparameters on the nominal run of this seed."""
    _torch_first()
    from l4acados.examples.race_car.experiment import _DEPENDS, _single_thread, _Study
    from l4acados.examples.race_car.track import default_track

    cfg, mpcc = _configs(settings)
    study = _Study(cfg, mpcc, default_track(), None)
    study.results[_DEPENDS["hyper"]] = _result(inputs[settings["data"]]["trajectory"])
    with _single_thread(gp=True):
        _seed_torch(cfg.seed)
        study._fit_hyperparameters()
    return {"hyperparameters": study.hyper.as_dict(), "prior": study.prior.as_dict(),
            "seconds": study.fit_seconds}


def row_task(settings: dict[str, Any], inputs: dict[str, Any]) -> dict[str, Any]:
    """One closed-loop run of one row for one seed."""
    _torch_first()
    from l4acados.examples.race_car.experiment import _DEPENDS, ROWS, _single_thread, _Study
    from l4acados.examples.race_car.gp import GPHyperparameters
    from l4acados.examples.race_car.track import default_track

    cfg, mpcc = _configs(settings)
    row = ROWS[settings["row"]]
    track = default_track()
    study = _Study(cfg, mpcc, track, None)
    if "hyperparameters" in settings:
        h = inputs[settings["hyperparameters"]]
        study.hyper, study.prior = (
            GPHyperparameters(**{k: np.asarray(v, dtype=float) for k, v in h[key].items()})
            for key in ("hyperparameters", "prior"))
        study.fit_seconds = h["seconds"]
    if "data" in settings:
        study.results[_DEPENDS["d400"]] = _result(inputs[settings["data"]]["trajectory"])
    with _single_thread(gp=row.gp is not None):
        if row.gp is not None:
            _seed_torch(cfg.seed)
        res = study.run(row, x0=initial_state(track, cfg.seed, settings["x0_spread"]))
    r = mpcc.track_bound(track)
    viol = track_violations(res.dist, r)
    from scipy.stats import norm

    out: dict[str, Any] = {"summary": res.summary(), "violations": viol, "bound": r,
                           "calibration": to_jsonable(study.calibration(
                               res, float(norm.ppf(cfg.probability))))}
    if settings["trajectory"]:
        out["trajectory"] = to_jsonable(res)
    return out


def track_violations(dist: np.ndarray, bound: float) -> dict[str, dict[str, Any]]:
    """The steps at which the car was outside the tightened track constraint
    ``|e_c| <= bound``: ``dist (n + 1,)`` the lateral error per closed-loop state (the
    initial state first, not counted: no controller chose it); per side (``"upper"``:
    ``e_c > bound``, ``"lower"``: ``e_c < -bound``) ``{"count", "steps", "rate"}``."""
    ec = np.asarray(dist, dtype=float)[1:]
    return {side: {"count": int(np.sum(mask)), "steps": int(ec.size),
                   "rate": float(np.mean(mask)) if ec.size else float("nan")}
            for side, mask in (("upper", ec > bound), ("lower", ec < -bound))}


def _task_id(key: str, seed: int) -> str:
    return f"{key}/seed{seed}"


def study_tasks(keys: Sequence[str], cfg, mpcc, seeds: Sequence[int], *,
                x0_spread: float = 0.0) -> list[Task]:
    """The tasks of rows ``keys`` (and what they depend on) for every seed in ``seeds``."""
    from l4acados.examples.race_car.experiment import _DEPENDS, ROWS, _needed

    needed = _needed(keys)
    feeds = {_DEPENDS["hyper"]} | ({_DEPENDS["d400"]} if any(ROWS[k].D == 400 for k in needed)
                                   else set())
    base_cfg = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "progress"}
    tasks: list[Task] = []
    for i, seed in enumerate(seeds):
        common = {"config": {**base_cfg, "seed": int(seed)}, "mpcc": dataclasses.asdict(mpcc)}
        hyper_id = _task_id("hyperparameters", seed)
        for key in needed:
            row = ROWS[key]
            s = {**common, "row": key, "x0_spread": float(x0_spread),
                 "trajectory": (i == 0 and key in keys) or key in feeds}
            deps: list[str] = []
            if row.gp is not None:
                s["hyperparameters"] = hyper_id
                deps.append(hyper_id)
                if row.D == 400 and row.gp != "exact/online":
                    s["data"] = _task_id(_DEPENDS["d400"], seed)
                    deps.append(s["data"])
            tasks.append(Task(_task_id(key, seed), row_task, s, tuple(deps)))
            if key == _DEPENDS["hyper"] and any(ROWS[k].gp is not None for k in needed):
                data = _task_id(key, seed)
                tasks.append(Task(hyper_id, hyperparameters_task, {**common, "data": data},
                                  (data,)))
    return tasks


def aggregate(run: StudyRun, keys: Sequence[str], seeds: Sequence[int],
              probability: float) -> dict[str, Any]:
    """Per row: the per-seed results and their summaries over the finished seeds."""
    from l4acados.examples.race_car.experiment import ROWS

    rows: dict[str, Any] = {}
    for key in keys:
        recs = [run.records[_task_id(key, s)] for s in seeds]
        done = [(s, r.result) for s, r in zip(seeds, recs, strict=True) if r.ok]
        per_seed = {str(s): {**res["summary"], "violations": res["violations"]}
                    for s, res in done}
        calib = {str(s): from_jsonable(res["calibration"]) for s, res in done
                 if res.get("calibration") is not None}
        agg: dict[str, Any] = {}
        for m in _METRICS:
            vals = [v[m][0] if isinstance(v[m], list) else v[m] for v in per_seed.values()]
            agg[m] = summarize(vals).as_dict()
        for side in ("upper", "lower"):
            agg[f"violation_rate_{side}"] = summarize(
                [v["violations"][side]["rate"] for v in per_seed.values()],
                bounds=(0.0, 1.0)).as_dict()
        tightened = ROWS[key].covariance is not None
        rows[key] = {
            **dataclasses.asdict(ROWS[key]), "seeds": [int(s) for s, _ in done],
            "failed_seeds": {str(s): r.error for s, r in zip(seeds, recs, strict=True)
                             if not r.ok},
            "crashed": sum(v["crashed"] for v in per_seed.values()),
            "solver_failures": sum(v["failures"] for v in per_seed.values()),
            # QPs not converged, summed over the seeds (None: a seed did not record them)
            "qp_unconverged": (None if any(v.get("qp_unconverged") is None
                                           for v in per_seed.values())
                               else sum(v["qp_unconverged"] for v in per_seed.values())),
            "violation_target": (1.0 - probability) if tightened else None,
            "bound": done[0][1]["bound"] if done else None,
            "summary": agg, "per_seed": per_seed,
            "calibration": calibration_over_seeds(calib) if calib else None}
    return rows


def calibration_over_seeds(per_seed: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """A GP row's calibration (:meth:`.experiment._Study.calibration` per seed) over
    seeds: per output the z-scores of all seeds pooled (:func:`~l4acados.study.stats.
    calibration`) and the per-seed coverages summarised; per checked stage ``j`` of the
    tube the per-seed rates of ``Δ_j > β_j`` and ``Δ_j < -β_j`` summarised. ``z`` holds
    the pooled z-scores ``(n, 3)`` for the figure."""
    from l4acados.examples.race_car.gp import OUTPUT_NAMES
    from l4acados.study.stats import calibration

    runs = list(per_seed.values())
    z = np.concatenate([r["z"] for r in runs])
    outputs = {}
    for j, name in enumerate(OUTPUT_NAMES):
        pooled = calibration(z[:, j])
        pooled["per_seed_coverage"] = {
            lvl: summarize([r["outputs"][name]["coverage"][lvl] for r in runs],
                           bounds=(0.0, 1.0)).as_dict() for lvl in pooled["coverage"]}
        outputs[name] = pooled
    tube = {}
    for j in runs[0]["tube"]:
        tube[j] = {k: summarize([r["tube"][j][k] for r in runs if j in r["tube"]],
                                bounds=(0.0, 1.0) if k.startswith("exceed") else None
                                ).as_dict() for k in runs[0]["tube"][j]}
    return {"outputs": outputs, "tube": tube, "z": z}


def calibration_markdown(rows: dict[str, dict[str, Any]], probability: float) -> str:
    """Two tables: the one-step z-scores per GP row and output (pooled over seeds; the
    coverage also as mean ± std over seeds), and the tube check per stage."""
    from l4acados.study import Summary

    def cov(c: dict[str, Any], lvl: str) -> str:
        s = Summary(**c["per_seed_coverage"][lvl])
        return f"{100 * c['coverage'][lvl]:.1f} ({s.format(1, scale=100.0, ci=False)})"

    gp_rows = {k: r for k, r in rows.items() if r.get("calibration")}
    if not gp_rows:
        return ""
    lines = ["## Calibration of the one-step predictions", "",
             "z = (y(k) - μ(k)) / σ(k) along each closed loop, y(k) = B_d⁺ (x(k+1) - "
             "f(x(k), u(k))), σ² = Σ^d + Σ_w; a calibrated prediction has z ~ N(0, 1): mean "
             "0, std 1, coverage of the central 95 / 99 % intervals 95 / 99 % (pooled over "
             "seeds; in brackets mean ± std over seeds).", "",
             "| row | output | n | z mean | z std | z rms | coverage 95 % [%] | "
             "coverage 99 % [%] |", "|---|---|---|---|---|---|---|---|"]
    for key, r in gp_rows.items():
        for name, c in r["calibration"]["outputs"].items():
            lines.append(f"| {key} | {name} | {c['n']} | {c['mean']:+.2f} | {c['std']:.2f} "
                         f"| {c['rms']:.2f} | {cov(c, '95')} | {cov(c, '99')} |")
    target = 100 * (1 - probability)
    lines += ["", "## The tube: back-off of the track constraint against the realized "
              "deviation", "",
              f"Stage j of the plan made at step k: back-off β_j against Δ_j = e_c(k+j) - "
              f"ê_c,j(k); rate of Δ_j > β_j and Δ_j < -β_j (target at most 1 - p = "
              f"{target:.1f} % each; the closed loop re-plans, so the realized deviation is "
              "at most the open-loop one). Mean ± std over seeds.", "",
              "| row | stage j | mean β_j [mm] | mean Δ_j [mm] | std Δ_j [mm] | "
              "Δ_j > β_j [%] | Δ_j < -β_j [%] |", "|---|---|---|---|---|---|---|"]
    for key, r in gp_rows.items():
        for j, t in r["calibration"]["tube"].items():
            lines.append(
                f"| {key} | {j} | {_cell(t['backoff_mean'], 1, 1e3)} | "
                f"{_cell(t['delta_mean'], 1, 1e3)} | {_cell(t['delta_std'], 1, 1e3)} | "
                f"{_cell(t['exceed_upper'], 1, 100.0)} | "
                f"{_cell(t['exceed_lower'], 1, 100.0)} |")
    return "\n".join(lines) + "\n"


def _qp_cell(n: int | None) -> str:
    """The "QPs not converged" cell: the count, or a dash where it was not recorded."""
    return "–" if n is None else str(n)


def _cell(s: dict[str, Any], digits: int = 2, scale: float = 1.0) -> str:
    from l4acados.study import Summary

    if s["n"] == 0:
        return "failed"
    return Summary(**s).format(digits, scale=scale)


def table_markdown_seeds(rows: dict[str, dict[str, Any]], n_seeds: int) -> str:
    """Table I over seeds: mean ± std [95 % CI] per column, crashes as ``k/S``, and the
    empirical violation rate of each side of the tightened track constraint."""
    head = ["Name", "Covariance", "Optimizer", "GP model", "D", "Time, total [ms]",
            "Time, prep [ms]", "Time, fdbk [ms]", "Cost", "Laps", "Crashed",
            "mean abs(e_c) [m]", "max abs(e_c) [m]", "viol. e_c > r [%]", "viol. e_c < -r [%]",
            "target 1-p [%]", "QPs not converged", "seeds"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows.values():
        s = r["summary"]
        n = len(r["seeds"])
        target = "-" if r["violation_target"] is None else f"{100 * r['violation_target']:.1f}"
        cells = [r["name"], r["covariance"] or "-", r["optimizer"], r["gp"] or "-",
                 "-" if r["D"] is None else str(r["D"]), _cell(s["time_total_ms"]),
                 _cell(s["time_prep_ms"]), _cell(s["time_fbk_ms"]), _cell(s["cost"], 3),
                 _cell(s["laps"]), f"{r['crashed']}/{n}", _cell(s["mean_abs_dist"], 3),
                 _cell(s["max_abs_dist"], 3),
                 _cell(s["violation_rate_upper"], 1, 100.0),
                 _cell(s["violation_rate_lower"], 1, 100.0), target,
                 _qp_cell(r.get("qp_unconverged")),
                 f"{n}/{n_seeds}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
