"""GP-MPC time per sampling time vs the GP's data size, on the race car (SQP-RTI, N = 30).

One run, one process, one BLAS/torch thread (the paper's CPU-T1), rows timed one after the
other in the same closed loop as ``l4acados race`` (:mod:`l4acados.examples.race_car`):

- ``nominal``: MPCC with the nominal model (no GP), the reference;
- ``exact`` D: zoGPMPC with the exact GP on D training points;
- ``online`` D: zoGPMPC with the exact GP learning online at capacity D (every sampling
  time the new transition replaces a random point: the rank-one update of the factors is
  part of the step);
- ``online-numpy`` D (only when asked for): the same with the numpy point changes (what
  runs without a C compiler; ``L4ACADOS_GP_NATIVE=0``), for a side-by-side comparison;
- ``inducing`` D: zoGPMPC with the subset-of-regressors GP (10 inducing points moved along
  the last prediction every sampling time) on D training points;

for D in {100, 200, 400, 1000, 2000} (``--quick``: {100, 400}). The data: transitions of the
nominal run (features ``(v_x, v_y, omega, T, delta)``, targets of Eq. (2)), resampled with
a small jitter of the features where D exceeds the run's length; the hyperparameters are
fitted on the nominal run (GPyTorch, exact marginal likelihood). Reported per row: median
CPU time of the calling thread per sampling time (robust to other processes on a shared
machine) and median wall-clock time.

Targets (PASS/MISS, ratios of medians measured in this run):

- exact D=400 <= 1.6 x nominal; online D=100 <= 1.5 x nominal;
- online GP-MPC real time (<= 33 ms per sampling time at 30 Hz) up to D = 1000 and more.

Writes ``benchmarks/results/bench_gp_scaling[_quick].json`` and ``.png``.

    python benchmarks/bench_gp_scaling.py            # D up to 2000, 300 steps per row
    python benchmarks/bench_gp_scaling.py --quick    # D in {100, 400}, 120 steps
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
REAL_TIME_S = 1.0 / 30.0


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="D in {100, 400}, fewer steps")
    p.add_argument("--steps", type=int, default=None, help="closed-loop steps per row")
    p.add_argument("--ds", type=int, nargs="+", default=None, help="data sizes D")
    p.add_argument("--variants", nargs="+", default=["exact", "online", "inducing"],
                   choices=["exact", "online", "online-numpy", "inducing"],
                   help="online-numpy: the online GP with the numpy point changes (what "
                        "runs without a C compiler), for a side-by-side comparison")
    p.add_argument("--rounds", type=int, default=1,
                   help="repeat the nominal row and every GP row this many times, alternating "
                        "(fresh models each round); ratios are the median of the per-round "
                        "ratios to that round's nominal row (default: 1)")
    p.add_argument("--out", type=Path, default=None, help="JSON path (PNG next to it)")
    p.add_argument("--no-plot", action="store_true")
    args = p.parse_args(argv)
    if args.rounds < 1:
        p.error(f"--rounds: expected >= 1, got {args.rounds}")
    return args


def _data(study, nominal, d: int, rng):
    """``d`` (features, targets) pairs from the nominal run, jittered where resampled."""
    import numpy as np

    feats, targets = study.transitions(nominal)
    n = len(feats)
    idx = rng.permutation(n)[:min(d, n)]
    if d > n:
        extra = rng.integers(n, size=d - n)
        idx = np.concatenate([idx, extra])
    f = feats[idx].copy()
    if d > n:
        f[n:] += 0.01 * feats.std(axis=0) * rng.standard_normal((d - n, f.shape[1]))
    return f, targets[idx].copy()


def run(args: argparse.Namespace) -> dict:
    import numpy as np
    from tqdm import tqdm

    from l4acados.examples.race_car import gp
    from l4acados.examples.race_car.controller import MPCCConfig
    from l4acados.examples.race_car.experiment import (
        ROWS,
        ModelStudy,
        Row,
        StudyConfig,
        single_thread,
    )
    from l4acados.examples.race_car.track import default_track

    quick = args.quick
    steps = args.steps or (120 if quick else 300)
    ds = args.ds or ([100, 400] if quick else [100, 200, 400, 1000, 2000])
    cfg = StudyConfig(steps=steps, progress=False, gp_iterations=40 if quick else 100)
    study = ModelStudy(cfg, MPCCConfig(), default_track())
    models = study.models
    out: dict = {"steps": steps, "rounds": args.rounds, "rows": []}
    jobs = [(v, d) for d in ds for v in args.variants]
    runs: dict = {}  # (variant, D) -> one summary per round
    with single_thread(gp=True):
        nominal = study.run(ROWS["nominal-rti"])
        study.fit_hyperparameters()
        runs[("nominal", None)] = [_summary("nominal", None, nominal)]
        bar = tqdm(total=len(jobs) * args.rounds, desc="GP-MPC rows", file=sys.stderr)
        for r in range(args.rounds):
            if r:  # the nominal row again, beside this round's GP rows
                runs[("nominal", None)].append(
                    _summary("nominal", None, study.run(ROWS["nominal-rti"])))
            rng = np.random.default_rng(0)  # the same data (from the first nominal run) each round
            for variant, d in jobs:
                res = _gp_row(study, models, nominal, variant, d, rng, gp, Row)
                runs.setdefault((variant, d), []).append(_summary(variant, d, res))
                bar.update()
        bar.close()
    nom = runs[("nominal", None)]
    for per_round in runs.values():
        row = dict(per_round[0])
        for key in ("cpu_median_s", "wall_median_s", "wall_mean_s", "wall_p95_s"):
            row[key] = float(np.median([x[key] for x in per_round]))
        row["failures"] = int(sum(x["failures"] for x in per_round))
        row["cpu_median_rounds_s"] = [x["cpu_median_s"] for x in per_round]
        for kind in ("cpu", "wall"):
            row[f"ratio_{kind}"] = float(np.median(
                [x[f"{kind}_median_s"] / n[f"{kind}_median_s"]
                 for x, n in zip(per_round, nom, strict=True)]))
        out["rows"].append(row)
    return out


def _gp_row(study, models, nominal, variant: str, d: int, rng, gp, Row):
    """One zoGPMPC run of ``variant`` with a fresh GP model of ``D = d`` points."""
    feats, targets = _data(study, nominal, d, rng)
    key = f"{variant}-{d}"
    kw = {"inducing": 10} if variant == "inducing" else \
        {"online": d, "seed": 0} if variant.startswith("online") else {}
    old = os.environ.get("L4ACADOS_GP_NATIVE")
    if variant == "online-numpy":
        os.environ["L4ACADOS_GP_NATIVE"] = "0"
    try:
        models[key] = gp.residual_model(study.hyper, feats, targets, **kw)
        models[key].training_data  # noqa: B018 (factors, and their version, now)
    finally:
        if old is None:
            os.environ.pop("L4ACADOS_GP_NATIVE", None)
        else:
            os.environ["L4ACADOS_GP_NATIVE"] = old
    row = Row(key, "zoGPMPC", "SQP-RTI",
              gp={"exact": "exact", "online": "exact/online", "online-numpy": "exact/online",
                  "inducing": "inducing"}[variant], D=d, covariance="zero-order")
    return study.run(row)


def _summary(variant: str, d: int | None, res) -> dict:
    import numpy as np

    return {"variant": variant, "D": d, "cpu_median_s": float(np.median(res.time_total_cpu)),
            "wall_median_s": float(np.median(res.time_total)),
            "wall_mean_s": float(np.mean(res.time_total)),
            "wall_p95_s": float(np.percentile(res.time_total, 95)),
            "failures": int(np.sum(np.asarray(res.status) != 0)),
            "steps": int(len(res.time_total))}


def _row(res: dict, variant: str, d: int | None) -> dict | None:
    return next((r for r in res["rows"] if r["variant"] == variant and r["D"] == d), None)


def _ratio(row: dict, nom: dict, kind: str) -> float:
    """``row`` / nominal: the median of the per-round ratios where the rows have them."""
    if f"ratio_{kind}" in row:
        return row[f"ratio_{kind}"]
    return row[f"{kind}_median_s"] / nom[f"{kind}_median_s"]


def _targets(res: dict) -> list[tuple[str, str, bool, bool]]:
    """``(target, measured (cpu | wall), pass on CPU, pass on wall)``."""
    nom = _row(res, "nominal", None)
    rows = []
    for name, variant, d, bound in (("exact D=400 <= 1.6 x nominal", "exact", 400, 1.6),
                                    ("online D=100 <= 1.5 x nominal", "online", 100, 1.5)):
        r = _row(res, variant, d)
        if r is None or nom is None:
            continue
        rc, rw = _ratio(r, nom, "cpu"), _ratio(r, nom, "wall")
        rows.append((name, f"{rc:.2f}x \\| {rw:.2f}x", rc <= bound, rw <= bound))
    online = sorted((r for r in res["rows"] if r["variant"] == "online"), key=lambda r: r["D"])
    if online:
        ok_c = [r["D"] for r in online if r["cpu_median_s"] <= REAL_TIME_S]
        ok_w = [r["D"] for r in online if r["wall_median_s"] <= REAL_TIME_S]
        top_c = max(ok_c) if ok_c else 0
        top_w = max(ok_w) if ok_w else 0
        rows.append(("online GP-MPC <= 33 ms per step up to D >= 1000",
                     f"real time up to D={top_c} \\| D={top_w}", top_c >= 1000, top_w >= 1000))
    return rows


def _markdown(res: dict) -> str:
    meta = res.get("meta", {})
    lines = [f"Race car, SQP-RTI, N = 30, {res['steps']} steps per row, "
             f"{res.get('rounds', 1)} round(s), one thread; load "
             f"average at the end {meta.get('load_average', ['?'])[0]:.1f} on "
             f"{meta.get('cpu_count', '?')} cores. Times in ms per sampling time, median "
             "`cpu \\| wall`.", "",
             "| variant | D | time per step | / nominal (cpu) | p95 wall | real time (<= 33 ms) "
             "| failed QPs |", "|---|---:|---:|---:|---:|---|---:|"]
    nom = _row(res, "nominal", None)
    for r in res["rows"]:
        ratio = _ratio(r, nom, "cpu") if nom else float("nan")
        rt = "yes" if r["cpu_median_s"] <= REAL_TIME_S else "no"
        lines.append(f"| {r['variant']} | {r['D'] if r['D'] is not None else '-'} | "
                     f"{1e3 * r['cpu_median_s']:.2f} \\| {1e3 * r['wall_median_s']:.2f} | "
                     f"{ratio:.2f} | {1e3 * r['wall_p95_s']:.2f} | {rt} | {r['failures']} |")
    lines += ["", "| target | measured (cpu \\| wall) | cpu | wall |", "|---|---|---|---|"]
    for name, measured, ok_c, ok_w in _targets(res):
        lines.append(f"| {name} | {measured} | {'PASS' if ok_c else 'MISS'} | "
                     f"{'PASS' if ok_w else 'MISS'} |")
    return "\n".join(lines)


def _plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for variant, marker in (("exact", "o"), ("online", "s"), ("online-numpy", "x"),
                            ("inducing", "^")):
        rows = sorted((r for r in res["rows"] if r["variant"] == variant), key=lambda r: r["D"])
        if rows:
            ax.loglog([r["D"] for r in rows], [1e3 * r["cpu_median_s"] for r in rows],
                      marker + "-", label=variant)
    nom = _row(res, "nominal", None)
    if nom:
        ax.axhline(1e3 * nom["cpu_median_s"], color="0.5", lw=1, label="nominal (no GP)")
    ax.axhline(1e3 * REAL_TIME_S, color="k", ls=":", lw=1, label="33 ms (30 Hz)")
    ax.set(xlabel="GP data points D", ylabel="ms per sampling time (median CPU)",
           title="zoGPMPC race car, SQP-RTI, N = 30, one thread")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    res = run(args)
    res["meta"] = {"quick": args.quick, "python": platform.python_version(),
                   "machine": platform.machine(), "cpu_count": os.cpu_count(),
                   "load_average": list(os.getloadavg()),
                   "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    res["targets"] = [{"target": n, "measured_cpu_wall": m, "pass_cpu": bool(c),
                       "pass_wall": bool(w)} for n, m, c, w in _targets(res)]
    out = args.out or RESULTS / ("bench_gp_scaling" + ("_quick" if args.quick else "") + ".json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(_markdown(res))
    print(f"\nresults: {out}")
    if not args.no_plot:
        _plot(res, out.with_suffix(".png"))
        print(f"plot: {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
