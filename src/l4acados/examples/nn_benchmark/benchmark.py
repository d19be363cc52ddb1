r"""NN-residual benchmark against L4CasADi and the original per-stage loop (paper, Fig. 2).

``l4acados bench nn [--quick] [--out DIR] ...`` measures the time per SQP-RTI iteration
(preparation + feedback) of the double integrator with a zero-weight MLP residual
(:mod:`.problem`: ``nx = 2``, ``nu = 1``, 512 neurons per hidden layer) for every
``#layers`` ``L`` and horizon ``N`` of the grid and every thread configuration
(``CPU-T1``, ``CPU-T2``: ``torch.set_num_threads``; ``GPU-T1`` when CUDA is available),
averaged over ``--steps`` closed-loop steps after ``--warmup`` steps, for

- ``l4casadi``: the real ``l4casadi`` package, network inside the acados model;
- ``ours-embedded``, ``ours-external``: :class:`~l4acados.ResidualLearningMPC` with a
  :class:`~l4acados.models.pytorch.PyTorchResidualModel`;
- ``original-paper``: the paper's own code (:mod:`.original_paper`, Cython interfaces, as
  the paper timed it), loaded at run time from ``--original-path`` (default: the snapshot
  in ``../shared/vendor/l4acados-original``) when it is there and the acados in use has
  what it needs (acados >= 0.4, e.g. v0.6.0 via ``ACADOS_SOURCE_DIR``); skipped with the
  reason otherwise;
- ``original-replica``: a ctypes replica of the paper's per-stage loop (:mod:`.original`),

all built with the same acados options (QP solver ``FULL_CONDENSING_HPIPM`` unless
``--qp-solver`` says otherwise). Every statistic is per RTI iteration; targets and
speedups use ``--statistic`` (default the median, robust to the load spikes of a shared
machine; the mean is in the JSON too). All closed loops of one horizon must agree to ``--atol``
(they solve the same problem; the network is zero): otherwise
:class:`~.tools.TrajectoryMismatchError` is raised. Then the targets of :mod:`.targets` are
printed with PASS/MISS.

The grid runs as a study (:mod:`l4acados.study`), one task per horizon ``N``, serially by
default. ``--workers K`` / ``--ray`` run the horizons side by side, which checks the grid
(builds, trajectory agreement) faster but distorts the timings (the tasks share CPUs,
caches and memory bandwidth): benchmark numbers come from a serial run on an idle machine.
``--resume`` continues an interrupted grid (finished horizons are read from
``tasks.jsonl``).

Outputs in ``--out`` (default ``./outputs/nn_benchmark``): ``results.json`` (every
per-iteration time, the time splits, floors, speedups, targets), ``fig2.png`` (top: time vs
``N`` per ``L`` and tool, log-log; bottom: speedups of ours) and ``table.md``.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["BenchmarkOptions", "horizon_task", "main", "run_benchmark"]

FULL_LAYERS = (1, 10, 20)
FULL_HORIZONS = (1, 3, 5, 10, 22, 47, 100, 216)
QUICK_LAYERS = (1,)
QUICK_HORIZONS = (1, 10)
ALL_TOOLS = ("l4casadi", "original-paper", "original-replica", "ours-embedded",
             "ours-external")
#: on request only: ours-embedded with a batched-reverse-mode model (see tools.py)
EXTRA_TOOLS = ("ours-vmap", "ours-eager")


@dataclass
class BenchmarkOptions:
    """What to run (the CLI's options)."""

    layers: tuple[int, ...] = FULL_LAYERS
    horizons: tuple[int, ...] = FULL_HORIZONS
    threads: tuple[int, ...] = (1, 2)
    cuda: bool = True  #: add GPU-T1 when CUDA is available
    tools: tuple[str, ...] = ALL_TOOLS
    steps: int = 100
    warmup: int = 10
    hidden_size: int = 512
    qp_solver: str = "FULL_CONDENSING_HPIPM"
    jacobian: str = "auto"
    atol: float = 1e-6
    floor_repeats: int = 50
    cache_dir: str | None = None
    original_path: str | None = None  #: checkout of the paper's code (None: the snapshot)
    statistic: str = "median"  #: "median", "mean" or "min" per iteration (targets, speedups)
    block: int = 1  #: closed-loop steps a tool runs before the next tool's turn
    weights: str = "zero"  #: the network's weights: "zero" (the paper's) or "random"
    #: the L4CasADi tool's acados OCP solver through Cython (its timings; ``--quick``: ctypes,
    #: the same C solver in a fifth of the build time)
    l4casadi_cython: bool = True
    progress: bool = True
    skipped: dict[str, str] = field(default_factory=dict)  #: tool -> why it did not run


def _configs(opts: BenchmarkOptions) -> list[tuple[str, str, int]]:
    import torch

    out = [(f"CPU-T{t}", "cpu", t) for t in opts.threads]
    if opts.cuda and torch.cuda.is_available():
        out.append(("GPU-T1", "cuda", 1))
    return out


def _build_tools(problem, L: int, device: str, opts: BenchmarkOptions) -> list[Any]:
    from .tools import (
        L4CasADiTool,
        OriginalTool,
        OursTool,
        l4casadi_available,
        mlp_residual_model,
    )

    def model():  # every tool gets its own copy of the network
        return mlp_residual_model(L, hidden_size=opts.hidden_size, device=device,
                                  jacobian=opts.jacobian, weights=opts.weights)

    tools: list[Any] = []
    for name in opts.tools:
        if name == "l4casadi":
            reason = l4casadi_available()
            if reason is None and device != "cpu":
                reason = "the installed l4casadi is built against a CPU-only libtorch"
            if reason is not None:
                opts.skipped.setdefault(f"l4casadi@{device}", reason)
                continue
            tools.append(L4CasADiTool(problem, L, hidden_size=opts.hidden_size, device=device,
                                      cache_dir=opts.cache_dir,
                                      use_cython=opts.l4casadi_cython))
        elif name == "original-paper":
            from .original_paper import OriginalPaperTool, original_paper_available

            reason = original_paper_available(opts.original_path)
            if reason is not None:
                opts.skipped.setdefault("original-paper", reason)
                continue
            tools.append(OriginalPaperTool(problem, L, hidden_size=opts.hidden_size,
                                           device=device, original_path=opts.original_path,
                                           cache_dir=opts.cache_dir))
        elif name == "original-replica":
            tools.append(OriginalTool(problem, model(), cache_dir=opts.cache_dir))
        elif name in ("ours-embedded", "ours-external"):
            tools.append(OursTool(problem, model(), name.split("-")[1],
                                  cache_dir=opts.cache_dir))
        elif name in ("ours-vmap", "ours-eager"):
            other = mlp_residual_model(L, hidden_size=opts.hidden_size, device=device,
                                       jacobian="rev" if name == "ours-vmap" else "batched",
                                       compile="eager", weights=opts.weights)
            tools.append(OursTool(problem, other, "embedded", cache_dir=opts.cache_dir,
                                  name=name))
        else:
            raise ValueError(f"tool: expected one of {ALL_TOOLS + EXTRA_TOOLS}, got {name!r}")
    return tools


def _stats(times_s: np.ndarray) -> dict[str, Any]:
    ms = 1e3 * np.asarray(times_s)
    return {"mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)),
            "std_ms": float(ms.std()), "min_ms": float(ms.min()),
            "times_ms": [round(float(v), 5) for v in ms]}


def horizon_task(settings: dict[str, Any], inputs: dict[str, Any]) -> dict[str, Any]:
    """One task of the benchmark's grid (:mod:`l4acados.study`): every ``L``, device and
    thread configuration of the horizon ``settings["N"]``; the closed loops of the horizon
    must all agree (else :class:`~.tools.TrajectoryMismatchError`)."""
    import torch

    from .problem import DoubleIntegratorProblem
    from .tools import OursTool, check_trajectories, measure_floor, run_closed_loops

    N = int(settings["N"])
    opts = BenchmarkOptions(**{k: tuple(v) if isinstance(v, list) else v
                               for k, v in settings["options"].items()}, progress=False)
    configs = _configs(opts)
    devices = sorted({d for _, d, _ in configs})
    records: list[dict[str, Any]] = []
    floors: list[dict[str, Any]] = []
    checks: list[dict[str, Any]] = []
    threads_before = torch.get_num_threads()
    try:
        problem = DoubleIntegratorProblem(N=N, qp_solver=opts.qp_solver, weights=opts.weights)
        reference = None  # every loop of this horizon must equal the first one
        for L in opts.layers:
            if opts.weights != "zero":  # another network for every L: another problem
                reference = None
            for device in devices:
                tools = _build_tools(problem, L, device, opts)
                for cfg, dev, nthreads in configs:
                    if dev != device:
                        continue
                    torch.set_num_threads(nthreads)
                    res = run_closed_loops(tools, problem, steps=opts.steps,
                                           warmup=opts.warmup, progress=None, block=opts.block)
                    where = f"N={N}, L={L}, {cfg}"
                    both = dict(res) if reference is None else {"reference": reference, **res}
                    dev_max = check_trajectories(both, atol=opts.atol, where=where)
                    if reference is None:
                        reference = next(iter(res.values()))
                    checks.append({"config": cfg, "N": N, "L": L,
                                   "tools": list(res), "max_deviation": dev_max})
                    for tool in tools:
                        r = res[tool.name]
                        rec = {"config": cfg, "N": N, "L": L, "tool": tool.name,
                               **_stats(r.measured)}
                        split = getattr(tool, "splits", [])[opts.warmup:]
                        if split:
                            rec["split_ms"] = {k: 1e3 * float(np.mean([s[k] for s in split]))
                                               for k in split[0]}
                            rec["split_median_ms"] = {
                                k: 1e3 * float(np.median([s[k] for s in split]))
                                for k in split[0]}
                        if isinstance(tool, OursTool):
                            fl = measure_floor(tool, repeats=opts.floor_repeats)
                            floors.append({"config": cfg, "N": N, "L": L, "tool": tool.name,
                                           **{f"{k}_ms": 1e3 * v for k, v in fl.items()}})
                        records.append(rec)
                del tools
    finally:
        torch.set_num_threads(threads_before)
    return {"records": records, "floors": floors, "checks": checks,
            "skipped": dict(opts.skipped)}


def run_benchmark(opts: BenchmarkOptions, *, out: str | Path | None = None, workers: int = 1,
                  ray: str | None = None, resume: bool = False) -> dict[str, Any]:
    """Run the grid, one task per horizon through :func:`l4acados.study.run_tasks` (serial
    by default: tasks running side by side share the CPU and distort each other's timings;
    ``workers``/``ray`` are for checking the grid, not for the numbers); returns the
    JSON-able result (see module docstring), ``"tasks"`` with the failed ones."""
    from l4acados.study import Task, run_tasks

    configs = _configs(opts)
    options = {k: v for k, v in asdict(opts).items() if k not in ("progress", "skipped")}
    tasks = [Task(f"N={N}", horizon_task, {"N": int(N), "options": options})
             for N in opts.horizons]
    run = run_tasks(tasks, out=out, workers=workers, ray=ray, resume=resume,
                    progress=opts.progress, desc="nn benchmark")
    records: list[dict[str, Any]] = []
    floors: list[dict[str, Any]] = []
    checks: list[dict[str, Any]] = []
    for res in run.results().values():
        records += res["records"]
        floors += res["floors"]
        checks += res["checks"]
        for k, v in res["skipped"].items():
            opts.skipped.setdefault(k, v)
    key = f"{opts.statistic}_ms"
    return {"meta": _meta(opts, configs), "records": records, "floors": floors,
            "speedups": _speedups(records, key), "trajectory_checks": checks,
            "targets": _targets(records, floors, [c for c, _, _ in configs], opts.statistic),
            "skipped": dict(opts.skipped),
            "tasks": {"total": len(run.records), "failed": len(run.failed),
                      "errors": {r.id: r.error for r in run.failed}}}


def _targets(records, floors, configs: list[str], statistic: str) -> dict[str, list[dict]]:
    """Per configuration: the targets of ``ours-embedded`` (the default configuration;
    other ``ours-*`` tools are shown in the table and the speedups only)."""
    from .targets import evaluate_targets

    key, ours = f"{statistic}_ms", "ours-embedded"
    out: dict[str, list[dict[str, Any]]] = {}
    for cfg in configs:
        t = {(r["tool"], r["N"], r["L"]): r[key] for r in records if r["config"] == cfg}
        f = {(r["N"], r["L"]): r[f"floor_{key}"] for r in floors
             if r["config"] == cfg and r["tool"] == ours and f"floor_{key}" in r}
        out[cfg] = [tg.as_dict() for tg in evaluate_targets(t, f, ours=ours)]
    return out


def restatistic(result: dict[str, Any], statistic: str) -> dict[str, Any]:
    """The same measurements with speedups and targets of another per-iteration
    ``statistic`` (``"median"``, ``"mean"`` or ``"min"``), e.g. from a saved
    ``results.json`` (``--from-json``)."""
    key = f"{statistic}_ms"
    meta = {**result["meta"], "statistic": f"{statistic} over the steps after the warm-up",
            "statistic_key": key}
    return {**result, "meta": meta, "speedups": _speedups(result["records"], key),
            "targets": _targets(result["records"], result["floors"], meta["configs"],
                                statistic)}


def _speedups(records: list[dict[str, Any]], key: str) -> list[dict[str, Any]]:
    t = {(r["config"], r["tool"], r["N"], r["L"]): r[key] for r in records}
    out = []
    for (cfg, tool, N, L), v in t.items():
        if not tool.startswith("ours-"):
            continue
        for other in ("l4casadi", "original-paper", "original-replica"):
            if (cfg, other, N, L) in t:
                out.append({"config": cfg, "N": N, "L": L, "ours": tool, "over": other,
                            "speedup": t[(cfg, other, N, L)] / v})
    return out


def _meta(opts: BenchmarkOptions, configs) -> dict[str, Any]:
    import importlib.metadata as md

    import torch

    def version(dist: str) -> str | None:
        try:
            return md.version(dist)
        except md.PackageNotFoundError:
            return None

    return {"created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "python": sys.version.split()[0],
            "platform": platform.platform(), "processor": platform.processor(),
            "torch": torch.__version__, "l4casadi": version("l4casadi"),
            "acados": version("comma-deps-acados"), "casadi": version("casadi"),
            "configs": [c for c, _, _ in configs], "layers": list(opts.layers),
            "horizons": list(opts.horizons), "tools": list(opts.tools), "steps": opts.steps,
            "warmup": opts.warmup, "hidden_size": opts.hidden_size,
            "qp_solver": opts.qp_solver, "jacobian": opts.jacobian, "atol": opts.atol,
            "block": opts.block, "weights": opts.weights,
            "statistic": f"{opts.statistic} over the steps after the warm-up",
            "statistic_key": f"{opts.statistic}_ms", "acados_template": _acados_where(),
            "machine": _machine()}


def _acados_where() -> str:
    from l4acados._acados import acados_template

    return str(Path(acados_template().__file__).parent)


def _machine() -> str:
    """CPU model and core count (Linux), for the README's machine description."""
    import os

    model = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} logical cores visible"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="l4acados bench nn", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("outputs") / "nn_benchmark",
                   help="output folder (default: ./outputs/nn_benchmark)")
    p.add_argument("--quick", action="store_true",
                   help=f"CI grid: L in {QUICK_LAYERS}, N in {QUICK_HORIZONS}, one thread, "
                        "30 steps after 5 warm-up steps, the L4CasADi tool's solver through "
                        "ctypes (options given explicitly win)")
    p.add_argument("--layers", type=int, nargs="+", help=f"#hidden layers (default {FULL_LAYERS})")
    p.add_argument("--horizons", type=int, nargs="+", help=f"N (default {FULL_HORIZONS})")
    p.add_argument("--threads", type=int, nargs="+", help="torch CPU threads (default 1 2)")
    p.add_argument("--no-cuda", action="store_true", help="skip GPU-T1 even if CUDA is there")
    p.add_argument("--tools", nargs="+", choices=ALL_TOOLS + EXTRA_TOOLS,
                   help=f"tools (default: {' '.join(ALL_TOOLS)}; ours-vmap / ours-eager: "
                        "ours-embedded with the eager vmap(jacrev) / batched Jacobian instead "
                        "of the compiled one)")
    p.add_argument("--steps", type=int, help="timed closed-loop steps (default 100)")
    p.add_argument("--warmup", type=int, help="untimed steps before (default 10)")
    p.add_argument("--hidden-size", type=int, default=512,
                   help="neurons per hidden layer (default 512, as the paper)")
    p.add_argument("--qp-solver", default="FULL_CONDENSING_HPIPM",
                   help="acados QP solver of every tool (default FULL_CONDENSING_HPIPM)")
    p.add_argument("--jacobian", default="auto",
                   help="PyTorchResidualModel jacobian mode: auto (default), batched, rev, fwd")
    p.add_argument("--atol", type=float, default=1e-6,
                   help="max. trajectory difference between tools (default 1e-6)")
    p.add_argument("--floor-repeats", type=int, default=None,
                   help="repetitions of the floor measurement (model call + acados alone) "
                        "per grid point (default 50; --quick 10)")
    p.add_argument("--cache-dir", default=None, help="solver build cache (default per user)")
    p.add_argument("--original-path", default=None,
                   help="checkout holding the paper's package l4acados_original (default: "
                        "../shared/vendor/l4acados-original beside this repository)")
    p.add_argument("--statistic", choices=("median", "mean", "min"), default="median",
                   help="per-iteration statistic for speedups and targets (default median; "
                        "min: the intrinsic cost, least disturbed by other processes)")
    p.add_argument("--weights", choices=("zero", "random"), default="zero",
                   help="the network's weights: zero (the paper's setup) or fixed random ones "
                        "(compiled code may take shortcuts on zero weights)")
    p.add_argument("--from-json", type=Path, default=None,
                   help="no new measurements: re-evaluate a saved results.json with "
                        "--statistic and write the outputs to --out")
    p.add_argument("--block", type=int, default=1,
                   help="steps each tool runs before the next one's turn (default 1: strict "
                        "lockstep; larger blocks keep each tool's caches warm, as when a "
                        "controller runs alone)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--fail-on-miss", action="store_true",
                   help="exit with status 1 when a CPU-T1 target is missed")
    from l4acados.study.cli import add_study_arguments

    # one task per horizon; serial (the default) keeps the timings clean
    add_study_arguments(p, seeds=False)
    return p


def options_from_args(args: argparse.Namespace) -> BenchmarkOptions:
    quick = args.quick

    def pick(value, full, quick_value):
        return tuple(value) if value else (quick_value if quick else full)

    steps = args.steps if args.steps is not None else (30 if quick else 100)
    warmup = args.warmup if args.warmup is not None else (5 if quick else 10)
    if steps < 1 or warmup < 0:
        raise SystemExit(f"--steps >= 1 and --warmup >= 0 expected, got {steps}, {warmup}")
    for flag, vals in (("--layers", args.layers), ("--horizons", args.horizons),
                       ("--threads", args.threads)):
        if vals and min(vals) < 1:
            raise SystemExit(f"{flag}: expected integers >= 1, got {' '.join(map(str, vals))}")
    if not quick and steps < 100:
        print(f"note: {steps} steps; the benchmark asks for >= 100 for its numbers")
    return BenchmarkOptions(
        layers=pick(args.layers, FULL_LAYERS, QUICK_LAYERS),
        horizons=pick(args.horizons, FULL_HORIZONS, QUICK_HORIZONS),
        threads=pick(args.threads, (1, 2), (1,)), cuda=not args.no_cuda,
        tools=pick(args.tools, ALL_TOOLS, ALL_TOOLS), steps=steps, warmup=warmup,
        hidden_size=args.hidden_size, qp_solver=args.qp_solver, jacobian=args.jacobian,
        atol=args.atol,
        floor_repeats=args.floor_repeats if args.floor_repeats else (10 if quick else 50),
        cache_dir=args.cache_dir, original_path=args.original_path,
        statistic=args.statistic, block=args.block, weights=args.weights,
        l4casadi_cython=not quick, progress=not args.no_progress)


def main(argv: list[str] | None = None) -> int:
    from .report import write_outputs

    args = _parser().parse_args(argv)
    if args.from_json is not None:
        import json

        result = restatistic(json.loads(args.from_json.read_text()), args.statistic)
    else:
        from l4acados.study.cli import runner_options

        result = run_benchmark(options_from_args(args), out=args.out, **runner_options(args))
    paths, text = write_outputs(result, args.out)
    print(text)
    for tool, why in result["skipped"].items():
        print(f"skipped {tool}: {why}")
    tasks = result["tasks"]
    print(f"tasks: {tasks['total']}, {tasks['failed']} failed"
          + "".join(f"\n- failed: {k}: {v}" for k, v in tasks["errors"].items()))
    print("wrote " + ", ".join(str(p) for p in paths))
    missed = [t for t in result["targets"].get("CPU-T1", []) if not t["passed"]]
    return 1 if (args.fail_on_miss and missed) or tasks["failed"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
