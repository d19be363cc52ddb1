"""Where one race-car SQP-RTI step's time goes, per GP row (the rows of
``benchmarks/bench_gp_scaling.py``): nominal, exact D, online D, inducing D.

Per closed-loop step the controller's own time split (``get_stats()``: residual model call,
parameters (reading iterates, packing), acados' preparation (parameter write +
``rti_phase 1``), the zoGPMPC hook (covariance propagation and tightening, C custom
update), acados' feedback (the QP, ``rti_phase 2``), the online update (``on_step``)) and
the QP iterations; and the residual model's call alone (its ``evaluate`` timed inside the
step). Medians over the steps, in microseconds (wall clock of the calling thread, one
BLAS/torch thread).

``--floor``: what bounds a row (exact and online GP on the compiled whole prediction):
before every model call inside the step, the call's own BLAS work (the GEMMs and
triangular solves of ``benchmarks/bench_gp.py``'s ``_blas_work``, on the call's own
buffers) runs once, timed (``blas_cold``: with the caches as acados' phases and the rest
of the step left them), then the call itself (``gp_call``, now after its factors were
just read). ``floor`` is the row's step with the call replaced by its BLAS work, over the
nominal step: ``(step_cpu - gp_call) / nominal step_cpu`` (the BLAS work stays in), the
step time the row would have if the GP call cost only its own BLAS calls, the rest of the
step (acados, hook, packing) as measured; ``actual`` the row's step without the extra
BLAS work, ``(step_cpu - blas_cold) / nominal``. Medians over the steps, per round against
that round's nominal row.

Writes ``benchmarks/results/bench_gp_race_profile.json`` (or ``--out``) and the ``.png`` of
the same name: per row (medians over the rounds) the step's split stacked, against the
nominal row's step and with ``bench_gp_scaling.py``'s targets for exact D=400 (1.6x) and
online D=100 (1.5x); with ``--floor`` also each GP row's actual step and its floor over
nominal per round (``--no-plot``: no PNG).

    python benchmarks/bench_gp_race_profile.py --steps 120 --rows exact:400 online:100
    python benchmarks/bench_gp_race_profile.py --floor --rows exact:400 --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
PARTS = ("time_residual_model", "time_parameters", "time_preparation", "time_hooks",
         "time_feedback")
#: ``bench_gp_scaling.py``'s targets: a row's step over the nominal step (CPU, median)
SCALING_TARGETS = {"exact-400": 1.6, "online-100": 1.5}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=120)
    p.add_argument("--rows", nargs="+", default=["exact:400", "online:100"],
                   help="variant:D, variant in exact, online, inducing")
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--parts", action="store_true",
                   help="also time the parts of an online point change (targets, the "
                        "posterior's change, its compiled parts, the GPyTorch write-back)")
    p.add_argument("--floor", action="store_true",
                   help="also time the GP call's own BLAS work, cold, in the step: the "
                        "floor of the row (module docstring)")
    p.add_argument("--out", type=Path, default=RESULTS / "bench_gp_race_profile.json",
                   help="the JSON (the PNG next to it)")
    p.add_argument("--no-plot", action="store_true", help="write no PNG")
    args = p.parse_args(argv)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_gp_scaling as bs
    from bench_gp import _blas_work

    from l4acados.examples.race_car import gp
    from l4acados.examples.race_car.closed_loop import run_closed_loop
    from l4acados.examples.race_car.controller import MPCCConfig
    from l4acados.examples.race_car.experiment import (
        ROWS,
        ModelStudy,
        Row,
        StudyConfig,
        single_thread,
    )
    from l4acados.examples.race_car.model import CarSimulator, NumericFunction, rk4_function
    from l4acados.examples.race_car.track import default_track

    cfg = StudyConfig(steps=args.steps, progress=False, gp_iterations=40)
    study = ModelStudy(cfg, MPCCConfig(), default_track())
    out: dict = {"unit": "microseconds, median over steps", "rows": {}}

    def profile(key, row, model):
        mpc, model, params = study._controller(row)
        recs: list[dict] = []
        acc = dict.fromkeys(("preparation", "feedback", "gp_call", "hook", "hook_custom_update",
                             "online_update", "blas_cold"),
                            0.0)

        def timed(name, fn):
            def wrapper(*a, **k):
                c0 = time.thread_time()
                try:
                    return fn(*a, **k)
                finally:
                    acc[name] += time.thread_time() - c0
            return wrapper
        mpc.preparation = timed("preparation", mpc.preparation)
        mpc.feedback = timed("feedback", mpc.feedback)
        if model is not None and args.floor and row.gp in ("exact", "exact/online"):
            call, blas_of = timed("gp_call", model.evaluate), {}

            def with_blas(z, **kw):
                # the call's BLAS work on its plan's buffers, cold, before the call (which
                # then computes everything again from z); none before the plan exists
                post = model._exact
                plan = None if post is None else post._plans.get(z.shape[0])
                if plan is not None and getattr(plan, "fused", None) is not None:
                    if blas_of.get("plan") is not plan:
                        blas_of["plan"], blas_of["fn"] = plan, _blas_work(model, z.shape[0])[0]
                    c0 = time.thread_time()
                    blas_of["fn"]()
                    acc["blas_cold"] += time.thread_time() - c0
                return call(z, **kw)
            model.evaluate = with_blas
        elif model is not None:
            model.evaluate = timed("gp_call", model.evaluate)
        if model is not None:
            hook = mpc._hook
            # the engine calls its bound hook calls (bound at construction): time those
            mpc._hook_calls = tuple(timed("hook", h) for h in mpc._hook_calls)
            # the C part of the hook: its prebuilt calls of the solver's custom update
            hook._calls = tuple(timed("hook_custom_update", c) for c in hook._calls)
        if args.parts and row.gp == "exact/online":
            from l4acados.models import gpytorch as gpt
            from l4acados.models.gp import data as gp_data
            from l4acados.models.gp._posterior import ExactPosterior as post

            for obj, name, label in (
                    (gp_data, "residual_targets", "part_targets"),
                    (model._strategies[0], "process", "part_strategy"),
                    (model, "_edit", "part_edit"), (post, "replace", "part_posterior"),
                    (post, "_changed", "part_changed"), (post, "_cross", "part_cross"),
                    (model._gp, "set_train_data", "part_write_back")):
                acc[label] = 0.0
                setattr(obj, name, timed(label, getattr(obj, name)))
            gpt.residual_targets = gp_data.residual_targets
            args.parts = False  # (class attributes: wrapped once)
        on_step = None
        if row.gp == "exact/online":
            F = NumericFunction(rk4_function(study.mpcc.dt, study.mpcc.num_steps, params,
                                             name="car_online"))
            pv = params.vector()
            record = timed("online_update", model.record_datapoint)

            def on_step(k, x, u, x_next):
                t0 = time.perf_counter()  # as the study's on_step: F inside
                record(np.concatenate([x, u]), x_next, F(x, u, pv), gp.B_D)
                return time.perf_counter() - t0

        def observe(m, x, u, X):
            st = m.get_stats()
            r = {k: st[k] for k in PARTS}
            r.update(acc)
            r["qp_iter"] = sum(st.get("qp_iter") or [0])
            acc.update(dict.fromkeys(acc, 0.0))
            recs.append(r)
            return {}
        sim = CarSimulator(dt=study.mpcc.dt, noise_std=cfg.noise_std, rng=cfg.seed)
        res = run_closed_loop(mpc, study.track, study.mpcc, sim, params, n_steps=cfg.steps,
                              optimizer=row.optimizer, on_step=on_step, observe=observe)
        med = {k: float(np.median([r[k] for r in recs[5:]])) for k in recs[0]}
        med = {k: (v if k == "qp_iter" else 1e6 * v) for k, v in med.items()}
        med["step_cpu"] = 1e6 * float(np.median(res.time_total_cpu))
        med["step_wall"] = 1e6 * float(np.median(res.time_total))
        if args.floor:
            m = min(len(recs), len(res.time_total_cpu))  # (one record per step)
            steps = 1e6 * np.asarray(res.time_total_cpu[5:m])
            call = 1e6 * np.array([r["gp_call"] for r in recs[5:m]])
            blas = 1e6 * np.array([r["blas_cold"] for r in recs[5:m]])
            med["floor_step"] = float(np.median(steps - call))
            med["actual_step"] = float(np.median(steps - blas))
        return med

    with single_thread(gp=True):
        nominal = study.run(ROWS["nominal-rti"])
        study.fit_hyperparameters()
        rng = np.random.default_rng(0)
        for _ in range(args.rounds):
            out["rows"].setdefault("nominal", []).append(
                profile("nominal", ROWS["nominal-rti"], None))
            for spec in args.rows:
                variant, d = spec.split(":")
                d = int(d)
                feats, targets = bs._data(study, nominal, d, rng)
                kw = {"inducing": 10} if variant == "inducing" else \
                    {"online": d, "seed": 0} if variant == "online" else {}
                key = f"{variant}-{d}"
                study.models[key] = gp.residual_model(study.hyper, feats, targets, **kw)
                row = Row(key, "zoGPMPC", "SQP-RTI",
                          gp={"exact": "exact", "online": "exact/online",
                              "inducing": "inducing"}[variant], D=d,
                          covariance="zero-order")
                out["rows"].setdefault(key, []).append(profile(key, row, None))
    cols = ["step_cpu", "step_wall", "preparation", "gp_call", "hook", "hook_custom_update",
            "feedback", "online_update",
            *PARTS, "qp_iter"] + (["blas_cold"] if args.floor else [])
    print("| row | " + " | ".join(c.replace("time_", "") for c in cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    parts = sorted({k for r in out["rows"].values() for m in r for k in m
                    if k.startswith("part_")})
    if parts:
        print("| row | " + " | ".join(parts) + " |")
        print("|---" * (len(parts) + 1) + "|")
        for key, rounds in out["rows"].items():
            for m in rounds:
                if parts[0] in m:
                    print(f"| {key} | " + " | ".join(f"{m[c]:.0f}" for c in parts) + " |")
    for key, rounds in out["rows"].items():
        for m in rounds:
            print(f"| {key} | " + " | ".join(f"{m.get(c, float('nan')):.0f}" for c in cols)
                  + " |")
    if args.floor:
        _print_floor(out)
    out["load_average"] = list(os.getloadavg())
    path = args.out
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print(f"\nresults: {path} (load average {out['load_average'][0]:.1f})")
    if not args.no_plot:
        _plot(out, path.with_suffix(".png"))
        print(f"plot: {path.with_suffix('.png')}")
    return 0


def _plot(out: dict, path: Path) -> None:
    """Left: per row the medians over the rounds of the step's parts (the controller's
    ``get_stats`` split and the online update; with ``--floor`` without the extra BLAS
    work in the model call) stacked, the whole step (CPU; ``actual_step``) as a marker,
    the nominal step as a line and the targets of ``bench_gp_scaling.py`` where a row has
    one. Right (with ``--floor``): per GP row and round, the actual step and the floor over
    that round's nominal step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    floors = out.get("floor") or {}
    fig, axes = plt.subplots(1, 2 if floors else 1, figsize=(14 if floors else 9, 4.8),
                             squeeze=False, gridspec_kw={"width_ratios": [1.6, 1]}
                             if floors else None)
    ax = axes[0][0]
    keys = list(out["rows"])

    def median(k, fn):
        return float(np.median([fn(m) for m in out["rows"][k]])) / 1e3  # ms

    # with --floor, the extra BLAS work runs inside the model call: left out of the bars
    # and of the step (``actual_step``), as in the ratios of the floor table
    parts = (("residual model call", lambda m: max(m["time_residual_model"]
                                                   - m.get("blas_cold", 0.0), 0.0)),
             ("parameters (iterates, packing)", lambda m: m["time_parameters"]),
             ("acados preparation", lambda m: m["time_preparation"]),
             ("zoGPMPC hook (tightening)", lambda m: m["time_hooks"]),
             ("acados feedback (QP)", lambda m: m["time_feedback"]),
             ("online update (on_step)", lambda m: m.get("online_update", 0.0)))
    x = np.arange(len(keys))
    bottom = np.zeros(len(keys))
    for j, (label, fn) in enumerate(parts):
        v = np.array([median(k, fn) for k in keys])
        ax.bar(x, v, 0.6, bottom=bottom, label=label, color=f"C{j}")
        bottom += v
    step = np.array([median(k, lambda m: m.get("actual_step", m["step_cpu"])) for k in keys])
    ax.plot(x, step, "k_", ms=24, mew=2, label="whole step (CPU)")
    nominal = step[keys.index("nominal")] if "nominal" in keys else None
    if nominal:
        ax.axhline(nominal, color="gray", ls="--", lw=1, label="nominal step")
        for xi, st, top in zip(x, step, bottom, strict=True):
            ax.annotate(f"{st / nominal:.2f}× nominal", (xi, max(st, top)), ha="center",
                        va="bottom", fontsize=8, xytext=(0, 6), textcoords="offset points")
        for k, bound in SCALING_TARGETS.items():
            if k in keys:
                i = keys.index(k)
                ax.plot([i - 0.35, i + 0.35], [bound * nominal] * 2, "r:", lw=1.5,
                        label="target (bench_gp_scaling.py)" if i == min(
                            keys.index(t) for t in SCALING_TARGETS if t in keys) else None)
    ax.set_xticks(x, keys)
    ax.set_ylim(0, 1.6 * max(float(bottom.max()), float(step.max())))  # room for the legend
    ax.set(ylabel="time per step [ms] (median over the steps)",
           title=f"race car SQP-RTI step per row (medians over {len(out['rows'][keys[0]])} "
                 "round(s))" + ("; without --floor's extra BLAS work" if floors else ""))
    ax.legend(fontsize=7, loc="upper left", ncol=2)
    if floors:
        ax = axes[0][1]
        fk = list(floors)
        for i, k in enumerate(fk):
            n = len(floors[k])
            w = 0.8 / (2 * n)
            for j, f in enumerate(floors[k]):  # per round: actual and floor side by side
                c = i - 0.4 + (2 * j + 1) * w
                for dx, key, color, label in ((-w / 2, "actual_ratio", "tab:blue",
                                               "actual step / nominal"),
                                              (w / 2, "floor_ratio", "tab:orange",
                                               "floor (call → its BLAS work) / nominal")):
                    ax.bar(c + dx, f[key], w, color=color, label=label)
                    ax.annotate(f"{f[key]:.2f}", (c + dx, f[key]), ha="center", va="bottom",
                                fontsize=7)
            if k in SCALING_TARGETS:
                ax.plot([i - 0.4, i + 0.4], [SCALING_TARGETS[k]] * 2, "r:", lw=1.5,
                        label="target (bench_gp_scaling.py)")
        ax.axhline(1.0, color="gray", ls="--", lw=1, label="nominal")
        ax.set_xticks(range(len(fk)), fk)
        top = max(max(f["actual_ratio"], f["floor_ratio"]) for v in floors.values() for f in v)
        ax.set_ylim(0, 1.35 * max(top, *SCALING_TARGETS.values()))  # room for the legend
        ax.set(ylabel="step / nominal step [-] (CPU, median)",
               title="floor vs actual (one pair of bars per round)")
        handles, labels = ax.get_legend_handles_labels()
        uniq = dict(zip(labels, handles, strict=True))
        ax.legend(uniq.values(), uniq.keys(), fontsize=7, loc="upper left", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _print_floor(out: dict) -> None:
    """Per GP row and round: the row's step and its floor over that round's nominal step."""
    nominal = out["rows"].get("nominal", [])
    print("\n| row | round | nominal step | step (actual) | / nominal | floor step (call -> its "
          "BLAS work) | floor / nominal | GP call | its BLAS work, cold |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    floors = out.setdefault("floor", {})
    for key, rounds in out["rows"].items():
        for j, m in enumerate(rounds):
            if "floor_step" not in m or not m.get("blas_cold") or j >= len(nominal):
                continue
            nom = nominal[j]["step_cpu"]
            f = floors.setdefault(key, [])
            f.append({"round": j, "nominal": nom, "actual_ratio": m["actual_step"] / nom,
                      "floor_ratio": m["floor_step"] / nom})
            print(f"| {key} | {j} | {nom:.0f} | {m['actual_step']:.0f} | "
                  f"{m['actual_step'] / nom:.2f} | {m['floor_step']:.0f} | "
                  f"{m['floor_step'] / nom:.2f} | {m['gp_call']:.0f} | {m['blas_cold']:.0f} |")


if __name__ == "__main__":
    raise SystemExit(main())
