r"""Framework glue of :class:`~l4acados.ResidualLearningMPC` per stage, vs the original loop.

``python benchmarks/bench_glue.py [--horizons 10 30 100] [--steps 200] [--out DIR]``

Problem: the double integrator of :mod:`l4acados.examples.nn_benchmark.problem` with a
cheap analytic residual :math:`g(z) = a \sin(s)`, ``(N, 3) -> (N, 1)``, Jacobian
:math:`(a\cos s, 0, 0)`, as a :class:`~l4acados.models.CallableResidualModel`. Per RTI
iteration (preparation + feedback, mean over ``--steps`` closed-loop steps) the wall time
:math:`t` is split with ``get_stats()`` into the residual model :math:`t_g`, reading the
iterate and packing/setting parameters :math:`t_p`, nominal sensitivities outside acados
:math:`t_F` (external mode), acados' preparation :math:`t_{prep}` and QP :math:`t_{fb}`.
The *glue per stage* is everything that is neither the residual model nor acados' own work,

.. math:: \text{glue} = \big(t - t_g - t_{prep} - t_{fb} - N\, t_{sim}\big) / N,

with :math:`t_{sim}` acados' own time of one integrator call (its ``time_tot``; external
mode and the original loop only). The replica of the paper's original per-stage loop
(:mod:`l4acados.examples.nn_benchmark.original`, ctypes interfaces) runs in the same closed
loops, interleaved step by step. Target: glue <= 2 µs per stage for ours; the original
spends ≈ 45–50 µs per stage. Writes ``glue.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

GLUE_TARGET_US = 2.0
AMPLITUDE = 0.1


def cheap_residual():
    from l4acados.models import CallableResidualModel

    def fun(z):
        return AMPLITUDE * np.sin(z[:, :1])

    def jac(z):
        J = np.zeros((z.shape[0], 1, 3))
        J[:, 0, 0] = AMPLITUDE * np.cos(z[:, 0])
        return J

    return CallableResidualModel(fun, jac, input_dim=3, output_dim=1)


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
    from l4acados.examples.nn_benchmark.tools import (OriginalTool, OursTool,
                                                      check_trajectories, run_closed_loops)

    rows = []
    for N in horizons:
        problem = DoubleIntegratorProblem(N=N)
        tools = [OursTool(problem, cheap_residual(), "embedded", cache_dir=cache_dir),
                 OursTool(problem, cheap_residual(), "external", cache_dir=cache_dir),
                 OriginalTool(problem, cheap_residual(), cache_dir=cache_dir)]
        res = run_closed_loops(tools, problem, steps=steps, warmup=warmup)
        dev = check_trajectories(res, where=f"glue benchmark N={N}")
        t_sim = {"ours-external": sim_time_per_call(tools[1].mpc._sims[0], 2, 1),
                 "original": sim_time_per_call(tools[2].mpc.sim, 2, 1)}
        for tool in tools:
            wall = res[tool.name].measured
            split = tool.splits[warmup:]

            def mean(key, split=split):
                return float(np.mean([s.get(key, 0.0) for s in split]))

            t = float(np.mean(wall))
            model = mean("time_residual_model")
            if tool.name == "original":
                acados_ocp = mean("time_acados")
                params = nominal = prep = fb = float("nan")
            else:
                params, nominal = mean("time_parameters"), mean("time_nominal")
                prep, fb = mean("time_preparation"), mean("time_feedback")
                acados_ocp = prep + fb
            sim_total = N * t_sim.get(tool.name, 0.0)
            glue = (t - model - acados_ocp - sim_total) / N
            rows.append({"N": N, "tool": tool.name, "wall_us": 1e6 * t,
                         "median_wall_us": 1e6 * float(np.median(wall)),
                         "model_us": 1e6 * model, "parameters_us": 1e6 * params,
                         "nominal_us": 1e6 * nominal, "preparation_us": 1e6 * prep,
                         "feedback_us": 1e6 * fb, "acados_ocp_us": 1e6 * acados_ocp,
                         "acados_sim_us": 1e6 * sim_total, "glue_per_stage_us": 1e6 * glue,
                         "max_trajectory_deviation": dev})
        del tools
    return {"rows": rows, "target_glue_per_stage_us": GLUE_TARGET_US, "steps": steps,
            "warmup": warmup, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def format_rows(result: dict) -> str:
    head = ("| N | tool | wall µs | model µs | params µs | nominal µs | acados prep µs | "
            "acados QP µs | acados sim µs | glue/stage µs |")
    lines = [head, "|" + "---|" * 10]

    def f(v):
        return "–" if v != v else f"{v:.1f}"  # NaN: not split for the original loop

    for r in result["rows"]:
        lines.append(f"| {r['N']} | {r['tool']} | {f(r['wall_us'])} | {f(r['model_us'])} | "
                     f"{f(r['parameters_us'])} | {f(r['nominal_us'])} | "
                     f"{f(r['preparation_us'])} | {f(r['feedback_us'])} | "
                     f"{f(r['acados_sim_us'])} | {f(r['glue_per_stage_us'])} |")
    lines.append("")
    for r in result["rows"]:
        if not r["tool"].startswith("ours-"):
            continue
        g = r["glue_per_stage_us"]
        ok = g <= GLUE_TARGET_US
        orig = next(o["glue_per_stage_us"] for o in result["rows"]
                    if o["N"] == r["N"] and o["tool"] == "original")
        verdict = "PASS" if ok else f"MISS by {100 * (g / GLUE_TARGET_US - 1):.0f}%"
        lines.append(f"[{verdict}] glue per stage {r['tool']}, N={r['N']}: {g:.2f} µs "
                     f"(target <= {GLUE_TARGET_US:.1f} µs; original loop: {orig:.1f} µs, "
                     f"{orig / max(g, 1e-9):.0f}x more)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--horizons", type=int, nargs="+", default=[10, 30, 100])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--out", type=Path, default=Path("outputs") / "bench_glue")
    p.add_argument("--cache-dir", default=None)
    args = p.parse_args(argv)
    result = run(args.horizons, args.steps, args.warmup, args.cache_dir)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "glue.json"
    path.write_text(json.dumps(result, indent=1))
    print(format_rows(result))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
