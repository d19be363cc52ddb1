r"""The lane-change experiment as a study (:mod:`l4acados.study`): one task per seed.

The simulation is noise-free, so the seeds are the excitation seeds of the identification
runs (:class:`.closed_loop.InputExcitation`):

- ``base``: the exact-model reference (if asked), the nominal run and the zoGPMPC rows
  with GP data from the nominal run (``plain``): they do not depend on a seed;
- ``excited/seed<s>``: the identification run with seed ``s``, the GP fits on it and the
  zoGPMPC rows with those GPs (each task repeats the few-second nominal run it needs).

Every task returns its metrics, GP information and closed-loop logs (exact JSON round
trip), from which :func:`assemble` rebuilds what
:func:`~.experiment.run_experiment` returns. Over seeds, :func:`seed_table` gives mean ± std
[95 % CI] per zoGPMPC row and the empirical violation rate of the tightened track
constraint: the fraction of on-course control cycles in which the vehicle body left the
corridor, next to its target :math:`1 - p`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from l4acados.study import StudyRun, Task, from_jsonable, summarize, to_jsonable

__all__ = ["assemble", "calibration_markdown", "experiment_task", "pooled_calibration",
           "seed_table", "study_tasks", "violation_rate"]


def violation_rate(log, course) -> dict[str, Any]:
    """Control cycles on the course (``0 <= p_x <= length``) whose vehicle body is outside
    the corridor (``margin < 0``): ``{"count", "cycles", "rate"}``."""
    from l4acados.examples.lane_change.model import IX

    X = log.X
    on = (X[:, IX["px"]] >= 0.0) & (X[:, IX["px"]] <= course.length)
    if not on.any():
        return {"count": 0, "cycles": 0, "rate": float("nan")}
    margin = course.lateral_errors(X[:, IX["px"]], X[:, IX["py"]])["margin"][on]
    count = int(np.sum(margin < 0.0))
    return {"count": count, "cycles": int(on.sum()), "rate": count / int(on.sum())}


def experiment_task(settings: dict[str, Any], inputs: dict[str, Any]) -> dict[str, Any]:
    """:func:`~.experiment.run_experiment` for one part of the study (module docstring)."""
    from l4acados.examples.lane_change.experiment import _limit_threads, run_experiment

    _limit_threads(settings["threads"])
    kw = dict(settings["experiment"])
    seeds = settings.get("seeds")
    import torch

    # GPyTorch's fit draws from torch's global generator: seed it per task, else results
    # differ from process to process
    torch.manual_seed(0 if seeds is None else int(seeds[0]))
    res = run_experiment(**kw, seeds=None if seeds is None else tuple(seeds))
    keep = set(settings["rows"]) if "rows" in settings else None

    def kept(name: str) -> bool:
        return keep is None or name.startswith(tuple(keep))

    logs = [log for log in res["logs"] if kept(log.name)]
    metrics = {k: {**v, "violations": violation_rate(log, res["course"])}
               for (k, v), log in zip(res["metrics"].items(), res["logs"], strict=True)
               if kept(k)}
    calib = {k: v for k, v in res["calibration"].items() if kept(k)}
    return {"metrics": metrics, "robustness": res["robustness"], "gp": res["gp"],
            "logs": [to_jsonable(log) for log in logs], "calibration": to_jsonable(calib)}


def study_tasks(*, quick: bool, features: tuple[str, ...], datasets: tuple[str, ...],
                seeds: Sequence[int], excitation: float, n_points: int, probability: float,
                gp_iterations: int, min_noise: float, exact_reference: bool | None,
                threads: int, gp_noise: str = "learned",
                lengthscale_prior: str | None = "range-gamma") -> list[Task]:
    """``base`` and one ``excited/seed<s>`` task per seed (module docstring)."""
    from l4acados.examples.lane_change.experiment import label

    common = {"quick": quick, "features": list(features), "excitation": excitation,
              "n_points": n_points, "probability": probability,
              "gp_iterations": gp_iterations, "min_noise": min_noise, "gp_noise": gp_noise,
              "lengthscale_prior": lengthscale_prior}
    plain = ["plain"] if "plain" in datasets else []
    tasks = [Task("base", experiment_task, {
        "experiment": {**common, "datasets": plain, "exact_reference": exact_reference},
        "threads": threads})]
    if "excited" in datasets:
        rows = [label(f, "excited") for f in features]
        tasks += [Task(f"excited/seed{s}", experiment_task, {
            "experiment": {**common, "datasets": ["excited"], "exact_reference": False},
            "seeds": [int(s)], "rows": rows, "threads": threads}) for s in seeds]
    return tasks


def assemble(run: StudyRun, seeds: Sequence[int], probability: float,
             gp_iterations: int) -> dict[str, Any]:
    """The result of :func:`~.experiment.run_experiment` from the finished tasks: the first
    seed's runs in the table and the figures, every seed in ``robustness``."""
    from l4acados.examples.lane_change.closed_loop import ClosedLoopLog
    from l4acados.examples.lane_change.controller import MpcSettings
    from l4acados.examples.lane_change.course import IsoDoubleLaneChange
    from l4acados.examples.lane_change.model import true_vehicle

    def logs(res):
        return [ClosedLoopLog(**from_jsonable(d)) for d in res["logs"]]

    base = run.records["base"].result if run.records["base"].ok else None
    excited = [(s, run.records[f"excited/seed{s}"]) for s in seeds
               if f"excited/seed{s}" in run.records]
    first = next((rec.result for _, rec in excited if rec.ok), None)
    metrics: dict[str, Any] = {}
    out_logs: list[Any] = []
    gp: dict[str, Any] = {"spectral_radius_at_start": {}}
    robustness: dict[str, list[Any]] = {}
    parts = ([base] if base else []) + [rec.result for _, rec in excited if rec.ok]
    for part in parts:
        for k, v in part["gp"].items():
            if k == "spectral_radius_at_start":
                gp[k].update(v)
            else:
                gp.setdefault(k, v)
        for name, rows in part["robustness"].items():
            robustness.setdefault(name, []).extend(rows)
    if "seeds" in gp:
        gp["seeds"] = [int(s) for s in seeds]
    head = {k: v for k, v in (base or {"metrics": {}})["metrics"].items()
            if not k.startswith("zoGPMPC")}
    tail = {k: v for k, v in (base or {"metrics": {}})["metrics"].items() if k not in head}
    metrics.update(head)
    base_logs = logs(base) if base else []
    out_logs += [log for log in base_logs if log.name in head]
    if first is not None:
        metrics.update(first["metrics"])
        out_logs += logs(first)
    metrics.update(tail)
    out_logs += [log for log in base_logs if log.name in tail]
    runs: dict[str, list[dict[str, Any]]] = {}
    for part in parts:
        for name, c in from_jsonable(part.get("calibration", {})).items():
            if c is not None:
                runs.setdefault(name, []).append(c)
    calibration = {name: pooled_calibration(cs) for name, cs in runs.items()}
    per_seed = {}
    for s, rec in excited:
        if rec.ok:
            for name, m in rec.result["metrics"].items():
                per_seed.setdefault(name, {})[str(s)] = m
    return {"course": IsoDoubleLaneChange(vehicle_width=true_vehicle().width),
            "settings": MpcSettings(), "logs": out_logs, "metrics": metrics,
            "robustness": robustness, "gp": gp, "probability": probability,
            "gp_iterations": gp_iterations, "per_seed": per_seed,
            "calibration": calibration,
            "tasks": {"total": len(run.records), "failed": len(run.failed),
                      "resumed": run.resumed, "errors": {r.id: r.error for r in run.failed}}}


def pooled_calibration(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One row's calibration over its runs (one per seed): the z-scores ``(n, 4)`` pooled
    and :func:`~l4acados.study.stats.calibration` of them per residual state; with the
    runs' ``parts`` also their pooled :func:`~.closed_loop.variance_decomposition`."""
    from l4acados.examples.lane_change.closed_loop import RESIDUAL_NAMES
    from l4acados.study.stats import calibration

    z = np.concatenate([r["z"] for r in runs])
    out = {"outputs": {name: calibration(z[:, j]) for j, name in enumerate(RESIDUAL_NAMES)},
           "z": z, "runs": len(runs)}
    if all("parts" in r for r in runs):
        from l4acados.examples.lane_change.closed_loop import variance_decomposition

        out["parts"] = np.concatenate([r["parts"] for r in runs])
        out["decomposition"] = variance_decomposition(out["parts"])
    return out


def calibration_markdown(calib: dict[str, dict[str, Any]],
                         notes: dict[str, str] | None = None, *,
                         gp_noise: str = "learned") -> str:
    """The one-step calibration table of the zoGPMPC rows (markdown, empty if none);
    ``gp_noise`` as in :func:`~.experiment.run_experiment` (says what σ² is)."""
    if not calib:
        return ""
    var = ("the GP's latent variance plus its learned noise (the controller's Σ_w): what "
           "the controller propagates over one step" if gp_noise == "learned" else
           "the GP's latent variance alone (Σ_w = 0, the learned noise dropped)")
    lines = ["## Calibration of the GP's one-step predictions", "",
             "z = (y_k - μ_k) / σ_k at every control cycle, y_k the realized residual over "
             f"one model step (0.1 s), σ² {var}. Calibrated: z mean 0, std 1, "
             "coverage 95 / 99 %. Pooled over the runs (seeds) of each row.", "",
             "| row | runs | output | n | z mean | z std | z rms | coverage 95 % [%] | "
             "coverage 99 % [%] |", "|---|---|---|---|---|---|---|---|---|"]
    for name, c in calib.items():
        row = name + (f" ({notes[name]})" if notes and notes.get(name) else "")
        for out, v in c["outputs"].items():
            lines.append(f"| {row} | {c['runs']} | {out} | {v['n']} | {v['mean']:+.2f} | "
                         f"{v['std']:.2f} | {v['rms']:.2f} | {100 * v['coverage']['95']:.1f} "
                         f"| {100 * v['coverage']['99']:.1f} |")
    dec = {k: c["decomposition"] for k, c in calib.items() if "decomposition" in c}
    if dec:
        lines += ["", "Variance decomposition (pooled): mean squared one-step error e², mean "
                  "latent variance σ²_lat and noise variance σ²_n (the controller's Σ_w), the "
                  "median noise share σ²_n / (σ²_lat + σ²_n), and the 95 % coverage of each "
                  "part alone (a part alone above 95 % is larger than the error it stands "
                  "for).", "",
                  "| row | output | mean e² | mean σ²_lat | σ²_n | noise share | coverage, "
                  "latent only [%] | coverage, noise only [%] | coverage, both [%] |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for name, d in dec.items():
            for out, v in d.items():
                lines.append(f"| {name} | {out} | {v['mse']:.3g} | {v['latent']:.3g} | "
                             f"{v['noise']:.3g} | {v['noise_share']:.2f} | "
                             f"{100 * v['coverage_latent']:.1f} | "
                             f"{100 * v['coverage_noise']:.1f} | {100 * v['coverage']:.1f} |")
    return "\n".join(lines) + "\n"


def seed_table(per_seed: dict[str, dict[str, dict[str, Any]]], n_seeds: int,
               probability: float) -> tuple[str, dict[str, Any]]:
    """Markdown table over seeds (mean ± std [95 % CI]) and its numbers."""
    cols = [("lateral_error_rms_m", "e_c RMS [m]", 3, 1.0),
            ("lateral_error_max_m", "e_c max [m]", 3, 1.0),
            ("jerk_rms_m_s3", "RMS ȧ_x [m/s³]", 3, 1.0),
            ("time_mean_ms", "time/cycle [ms]", 2, 1.0)]
    head = (["controller", "seeds", "reached the end", "solver failures"]
            + [c[1] for c in cols] + ["boundary violations [% of cycles]", "target 1-p [%]"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    numbers: dict[str, Any] = {}
    for name, runs in per_seed.items():
        ms = list(runs.values())
        summ = {key: summarize([m[key] for m in ms]) for key, *_ in cols}
        rate = summarize([m["violations"]["rate"] for m in ms], bounds=(0.0, 1.0))
        numbers[name] = {**{k: v.as_dict() for k, v in summ.items()},
                         "violation_rate": rate.as_dict(),
                         "violation_target": 1.0 - probability,
                         "completed": sum(bool(m["completed"]) for m in ms),
                         "solver_failures": sum(m["solver_failures"] for m in ms),
                         "seeds": list(runs)}
        cells = [name, f"{len(ms)}/{n_seeds}", f"{numbers[name]['completed']}/{len(ms)}",
                 str(numbers[name]["solver_failures"])]
        cells += [summ[key].format(d, scale=sc) for key, _, d, sc in cols]
        cells += [rate.format(1, scale=100.0), f"{100 * (1 - probability):.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n", numbers
