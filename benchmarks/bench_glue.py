r"""Framework glue of :class:`~l4acados.ResidualLearningMPC` per iteration, vs the original loop.

``python benchmarks/bench_glue.py [--horizons 1 10 30 100] [--steps 200] [--out DIR] [--no-plot]``

Problem: the double integrator of :mod:`l4acados.examples.nn_benchmark.problem` with a
cheap analytic residual :math:`g(z) = a \sin(s)`, ``(N, 3) -> (N, 1)``, Jacobian
:math:`(a\cos s, 0, 0)`, as a :class:`~l4acados.models.CallableResidualModel`. Per RTI
iteration (preparation + feedback, over ``--steps`` closed-loop steps) the wall time
:math:`t` is split with ``get_stats()`` into the residual model :math:`t_g` (the whole
``evaluate`` call), reading the iterate and packing/setting parameters :math:`t_p`, nominal
sensitivities outside acados :math:`t_F` (external mode), acados' preparation
:math:`t_{prep}` and QP :math:`t_{fb}`. The *glue* of one iteration is everything that is
neither the residual model nor acados' own work,

.. math:: \text{glue}(N) = t - t_g^{raw} - t_{prep} - t_{fb} - N\, t_{sim},

with :math:`t_g^{raw}` the residual's own arithmetic (its two numpy functions called
directly, median of a tight loop: what the model wrapper adds, conversions and checks,
counts as glue, as in issue 12) and :math:`t_{sim}` acados' own time of one integrator call
(its ``time_tot``; external mode and the original loop only); the table's per-stage column
and ``fits_outside_model_call`` subtract the whole model call :math:`t_g` instead. Over the
horizons, the medians are fitted as
:math:`\text{glue}(N) \approx a + b N` (least squares): :math:`a` is the fixed cost per
iteration, :math:`b` the cost per stage. Targets (issue 12) for the default configuration
``ours-embedded``: :math:`a \le 10` µs and :math:`b \le 1` µs; the other tools' fits are
printed for comparison (external mode adds the assembly of :math:`A, B, c` in numpy, the
original loop ≈ 45–50 µs per stage in the paper's profile). The ctypes replica of the
paper's per-stage loop (:mod:`l4acados.examples.nn_benchmark.original`) runs in the same
closed loops, interleaved step by step. Writes ``glue.json`` and ``glue.png`` (the glue per
iteration over the horizons with each tool's fit and the target line, and the fitted
:math:`a` and :math:`b` per tool against their targets; ``--no-plot``: none) into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

#: targets of the default configuration (ours-embedded): fixed µs per iteration, µs per stage
FIXED_TARGET_US = 10.0
PER_STAGE_TARGET_US = 1.0
TARGET_TOOL = "ours-embedded"
AMPLITUDE = 0.1


def _fun(z):
    return AMPLITUDE * np.sin(z[:, :1])


def _jac(z):
    J = np.zeros((z.shape[0], 1, 3))
    J[:, 0, 0] = AMPLITUDE * np.cos(z[:, 0])
    return J


def cheap_residual():
    from l4acados.models import CallableResidualModel

    return CallableResidualModel(_fun, _jac, input_dim=3, output_dim=1)


def raw_model_time(N: int, repeats: int = 500) -> float:
    """Median time [s] of the residual's own arithmetic (``fun`` and ``jac`` called
    directly, no wrapper, no checks) on an ``(N, 3)`` batch."""
    z = np.random.default_rng(N).standard_normal((N, 3))
    t = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        _fun(z)
        _jac(z)
        t[i] = time.perf_counter() - t0
    return float(np.median(t))


def sim_time_per_call(sim, nx: int, nu: int, repeats: int = 300) -> float:
    """acados' own time [s] of one integrator call (mean of its ``time_tot``)."""
    x, u = np.array([0.3, -0.2])[:nx], np.array([0.5])[:nu]
    total = 0.0
    for _ in range(repeats):
        sim.set("x", x)
        sim.set("u", u)
        sim.solve()
        total += float(np.asarray(sim.get("time_tot")).ravel()[0])
    return total / repeats


def run(horizons, steps: int, warmup: int, cache_dir) -> dict:
    from l4acados.examples.nn_benchmark.problem import DoubleIntegratorProblem
    from l4acados.examples.nn_benchmark.tools import (
        OriginalTool,
        OursTool,
        check_trajectories,
        run_closed_loops,
    )

    rows = []
    for N in horizons:
        problem = DoubleIntegratorProblem(N=N)
        tools = [OursTool(problem, cheap_residual(), "embedded", cache_dir=cache_dir),
                 OursTool(problem, cheap_residual(), "external", cache_dir=cache_dir),
                 OriginalTool(problem, cheap_residual(), cache_dir=cache_dir),
                 OursTool(problem, cheap_residual(), "external", cache_dir=cache_dir,
                          name="ours-external-casadi", nominal_sensitivities="casadi")]
        res = run_closed_loops(tools, problem, steps=steps, warmup=warmup)
        dev = check_trajectories(res, where=f"glue benchmark N={N}")
        t_sim = {"ours-external": sim_time_per_call(tools[1].mpc.integrators[0], 2, 1),
                 "original-replica": sim_time_per_call(tools[2].mpc.sim, 2, 1)}
        t_raw = raw_model_time(N)
        for tool in tools:
            wall = res[tool.name].measured
            split = tool.splits[warmup:]

            def col(key, split=split):
                return np.array([s.get(key, 0.0) for s in split])

            model = col("time_residual_model")
            if tool.name == "original-replica":
                acados_ocp = col("time_acados")
                params = nominal = prep = fb = np.full(len(split), np.nan)
            else:
                params, nominal = col("time_parameters"), col("time_nominal")
                prep, fb = col("time_preparation"), col("time_feedback")
                acados_ocp = prep + fb
            sim_total = N * t_sim.get(tool.name, 0.0)
            glue_it = wall - model - acados_ocp - sim_total  # per iteration
            # the definition: everything but acados and the model's own arithmetic
            # (the model wrapper's conversions and checks count as glue)
            glue_raw = wall - t_raw - acados_ocp - sim_total
            glue = glue_it / N
            row = {"N": N, "tool": tool.name, "max_trajectory_deviation": dev,
                   "acados_sim_us": 1e6 * sim_total, "raw_model_us": 1e6 * t_raw}
            for key, v in (("wall", wall), ("model", model), ("parameters", params),
                           ("nominal", nominal), ("preparation", prep), ("feedback", fb),
                           ("acados_ocp", acados_ocp), ("glue_per_stage", glue),
                           ("glue", glue_it), ("glue_beyond_raw_model", glue_raw)):
                row[f"{key}_us"] = 1e6 * float(np.mean(v))
                row[f"{key}_median_us"] = 1e6 * float(np.median(v))
                row[f"{key}_min_us"] = 1e6 * float(np.min(v)) if np.all(v == v) else np.nan
            rows.append(row)
        del tools
    return {"rows": rows, "fits": fit_glue(rows),
            "fits_outside_model_call": fit_glue(rows, "glue"), "target_fixed_us": FIXED_TARGET_US,
            "target_per_stage_us": PER_STAGE_TARGET_US, "target_tool": TARGET_TOOL,
            "steps": steps, "warmup": warmup, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def fit_glue(rows: list[dict], key: str = "glue_beyond_raw_model") -> dict[str, dict[str, float]]:
    """Per tool: least-squares ``glue(N) = a + b N`` over the horizons (median of ``key``
    per iteration, µs; default: everything but acados and the raw model arithmetic, the
    issue's definition); with one horizon only ``a`` (``b`` NaN)."""
    fits = {}
    for tool in dict.fromkeys(r["tool"] for r in rows):
        pts = sorted((r["N"], r[f"{key}_median_us"]) for r in rows if r["tool"] == tool)
        Ns = np.array([p[0] for p in pts], dtype=float)
        g = np.array([p[1] for p in pts])
        if len(set(Ns)) >= 2:
            b, a = np.polyfit(Ns, g, 1)
        else:
            a, b = float(g[0]), float("nan")
        fits[tool] = {"fixed_us": float(a), "per_stage_us": float(b),
                      "horizons": [int(n) for n in Ns]}
    return fits


def format_rows(result: dict) -> str:
    """Markdown table of the medians (robust to load spikes on a shared machine; the
    means are in the JSON) and the PASS/MISS lines."""
    head = ("| N | tool | wall µs | model µs | params µs | nominal µs | acados prep µs | "
            "acados QP µs | acados sim µs | glue/stage µs (median) | glue/stage µs (mean) | "
            "glue/stage µs (best iteration) |")
    lines = [head, "|" + "---|" * 12]

    def f(v):
        return "–" if v != v else f"{v:.1f}"  # NaN: not split for the original loop

    for r in result["rows"]:
        cells = [f(r[f"{k}_median_us"]) for k in ("wall", "model", "parameters", "nominal",
                                                 "preparation", "feedback")]
        lines.append(f"| {r['N']} | {r['tool']} | " + " | ".join(cells)
                     + f" | {f(r['acados_sim_us'])} | {f(r['glue_per_stage_median_us'])} | "
                     f"{f(r['glue_per_stage_us'])} | {f(r['glue_per_stage_min_us'])} |")
    lines.append("")
    lines.append("glue(N) = a + b N, least squares over the horizons (median per iteration), "
                 "glue = wall - acados - the model's raw arithmetic (issue 12's definition):")
    for tool, fit in result["fits"].items():
        a, b = fit["fixed_us"], fit["per_stage_us"]
        text = f"{tool}: a = {a:.1f} µs per iteration, b = {b:.2f} µs per stage"
        if tool != TARGET_TOOL:
            lines.append(f"  {text}")
            continue
        for what, v, req in (("fixed cost a", a, FIXED_TARGET_US),
                             ("per-stage cost b", b, PER_STAGE_TARGET_US)):
            if v != v:
                lines.append(f"[MISS] {what} of {tool}: not fitted (needs two horizons)")
                continue
            verdict = "PASS" if v <= req else f"MISS by {100 * (v / req - 1):.0f}%"
            lines.append(f"[{verdict}] {what} of {tool}: {v:.2f} µs (target <= {req:.0f} µs)")
        lines.append(f"  ({text})")
    inner = result["fits_outside_model_call"]
    lines.append("not counting the model wrapper (glue = wall - acados - whole evaluate call): "
                 + "; ".join(f"{t}: a = {f['fixed_us']:.1f}, b = {f['per_stage_us']:.2f}"
                             for t, f in inner.items()))
    return "\n".join(lines)


def _plot(result: dict, path: Path) -> None:
    """``glue(N)`` per tool (medians, the issue's definition) with its fit ``a + b N`` and the
    target line of the default configuration; the fitted ``a`` and ``b`` per tool against
    their targets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(15, 4.5),
                                        gridspec_kw={"width_ratios": [1.6, 1, 1]})
    fits = result["fits"]
    tools = list(fits)
    colors = {t: f"C{i}" for i, t in enumerate(tools)}
    Nmax = max(r["N"] for r in result["rows"])
    grid = np.geomspace(min(r["N"] for r in result["rows"]), Nmax, 100)
    for tool in tools:
        pts = sorted((r["N"], r["glue_beyond_raw_model_median_us"]) for r in result["rows"]
                     if r["tool"] == tool)
        ax0.plot([p[0] for p in pts], [p[1] for p in pts], "o", color=colors[tool])
        a, b = fits[tool]["fixed_us"], fits[tool]["per_stage_us"]
        label = f"{tool}: a = {a:.1f} µs, b = {b:.2f} µs"
        if b == b:
            ax0.plot(grid, a + b * grid, "-", color=colors[tool], label=label)
        else:
            ax0.plot([], [], "o", color=colors[tool], label=label)
    ax0.plot(grid, FIXED_TARGET_US + PER_STAGE_TARGET_US * grid, "k:",
             label=f"target ({TARGET_TOOL}): a ≤ {FIXED_TARGET_US:.0f} µs, "
                   f"b ≤ {PER_STAGE_TARGET_US:.0f} µs")
    ax0.set_xscale("log")
    horizons = sorted({r["N"] for r in result["rows"]})
    ax0.set_xticks(horizons, [str(n) for n in horizons])
    ax0.set_xticks([], minor=True)
    ax0.set_yscale("log")
    ax0.set(xlabel="horizon N [stages]", ylabel="glue per RTI iteration [µs] (median)",
            title="glue = wall − acados − the model's raw arithmetic")
    ax0.legend(fontsize=7)
    x = np.arange(len(tools))
    for ax, key, target, what in ((ax1, "fixed_us", FIXED_TARGET_US, "fixed cost a"),
                                  (ax2, "per_stage_us", PER_STAGE_TARGET_US,
                                   "per-stage cost b")):
        v = [fits[t][key] for t in tools]
        h = [max(y, 1e-3) if y == y else 1e-3 for y in v]  # (log axis: a fit may be <= 0)
        ax.bar(x, h, color=[colors[t] for t in tools])
        for xi, y, hi in zip(x, v, h, strict=True):
            ax.annotate("n/a" if y != y else f"{y:.2f}", (xi, hi), ha="center", va="bottom",
                        fontsize=7)
        ax.axhline(target, color="k", ls=":", lw=1, label=f"target ≤ {target:.0f} µs "
                                                         f"({TARGET_TOOL})")
        ax.set_yscale("log")
        ax.set_xticks(x, tools, rotation=20, ha="right", fontsize=7)
        ax.set(ylabel=f"{what} [µs]", title=f"fitted {what} per tool")
        ax.legend(fontsize=7)
    fig.suptitle(f"framework glue per RTI iteration ({result['steps']} steps per horizon)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--horizons", type=int, nargs="+", default=[1, 10, 30, 100])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--out", type=Path, default=Path("outputs") / "bench_glue")
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--no-plot", action="store_true", help="write no PNG")
    args = p.parse_args(argv)
    result = run(args.horizons, args.steps, args.warmup, args.cache_dir)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "glue.json"
    path.write_text(json.dumps(result, indent=1))
    print(format_rows(result))
    print(f"wrote {path}")
    if not args.no_plot:
        _plot(result, path.with_suffix(".png"))
        print(f"wrote {path.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
