r"""The SQP engine against the commit before it, side by side (issue 17).

``python benchmarks/bench_engine.py [--before 2816117] [--after COMMIT] [--rounds 3]
[--iters 300] [--quick]``

Two source trees run the same measurements in alternating subprocesses (``before``: a
``git worktree`` of the commit before the engine, created for the run and removed after;
``after``: this checkout), ``--rounds`` times each; the medians over rounds are compared.
Per tree and round, on the double integrator of :mod:`l4acados.examples.nn_benchmark` with
the cheap analytic residual of :mod:`bench_glue` (``CallableResidualModel``, embedded):

- **fixed cost** per SQP-RTI iteration at ``N ∈ {10, 25, 50, 100}``: the wall time of
  ``preparation() + feedback()`` minus acados' own RTI step on the same solver (one
  ``solve()`` with ``rti_phase 0``, timed alone, interleaved) minus the raw numpy arithmetic
  of the residual (its two functions called directly): what the framework adds, the model
  wrapper's checks included. Fitted :math:`a + b N` (least squares). Targets: ``a <= 15``
  µs, ``b <= 1`` µs (after). A diagnostic ``a_cold``/``b_cold`` subtracts the same
  arithmetic timed right after acados' solve instead (cold caches, as it runs inside ours).
- **step time** of the single controller at ``N = 25`` (median of ``preparation +
  feedback``) and **glue** as :mod:`bench_glue` measures it (wall minus the model's raw
  arithmetic minus ``time_preparation`` and ``time_feedback`` of ``get_stats``): after
  within 3 % of before or better.
- ``BatchResidualLearningMPC(n_batch=1)`` vs ``ResidualLearningMPC``, same problem,
  interleaved ``solve()`` calls: ratio ``<= 1.03`` (after).
- ``BatchResidualLearningMPC(n_batch=64)``, ``N = 20``: time of ``solve_for_x0``; after
  at least as fast as before (ratio after/before ``<= 1``).

Timings on a shared machine are noisy: the ratios are what to read. Writes
``engine.json`` and ``engine.png`` into ``--out`` (default ``benchmarks/results``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
HORIZONS = (10, 25, 50, 100)
A_TARGET_US, B_TARGET_US = 15.0, 1.0
STEP_N, BATCH_N, BATCH_SIZE = 25, 20, 64
AMPLITUDE = 0.1


def _fun(z):
    return AMPLITUDE * np.sin(z[:, :1])


def _jac(z):
    J = np.zeros((z.shape[0], 1, 3))
    J[:, 0, 0] = AMPLITUDE * np.cos(z[:, 0])
    return J


def _raw_model_s(N: int, repeats: int = 400) -> float:
    z = np.random.default_rng(N).standard_normal((N, 3))
    t = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        _fun(z)
        _jac(z)
        t[i] = time.perf_counter() - t0
    return float(np.median(t))


# ------------------------------------------------------------------ worker (one tree)
def _worker(iters: int, quick: bool) -> dict:
    from l4acados import BatchResidualLearningMPC, ResidualLearningMPC
    from l4acados.examples.nn_benchmark.problem import (
        DoubleIntegratorProblem,
        double_integrator_ocp,
    )
    from l4acados.models import CallableResidualModel

    def model():
        return CallableResidualModel(_fun, _jac, input_dim=3, output_dim=1)

    def ocp_of(problem):
        return double_integrator_ocp(problem, name="di_engine")

    def x0_at(i):
        return np.array([np.sin(0.05 * i), 0.3 * np.cos(0.07 * i)])

    out: dict = {"fixed": {}}
    horizons = HORIZONS[:2] if quick else HORIZONS
    for N in horizons:
        problem = DoubleIntegratorProblem(N=N)
        mpc = ResidualLearningMPC(ocp_of(problem), problem.B_d, model())
        s = mpc.solver
        t_ours, t_acados, glue = np.empty(iters), np.empty(iters), np.empty(iters)
        t_raw_cold = np.empty(iters)
        raw = _raw_model_s(N)
        zr = np.random.default_rng(N).standard_normal((N, 3))
        clock = time.perf_counter
        for i in range(-20, iters):
            x = x0_at(i)
            s.constraints_set(0, "lbx", x)
            s.constraints_set(0, "ubx", x)
            t0 = clock()
            mpc.preparation()
            mpc.feedback()
            t1 = clock()
            st = mpc.get_stats()
            s.options_set("rti_phase", 0)
            t2 = clock()
            s.solve()
            t3 = clock()
            _fun(zr)  # the same arithmetic right after a C solve (cold caches, as in ours)
            _jac(zr)
            t4 = clock()
            if i >= 0:
                t_ours[i], t_acados[i], t_raw_cold[i] = t1 - t0, t3 - t2, t4 - t3
                glue[i] = (t1 - t0) - raw - st["time_preparation"] - st["time_feedback"]
        out["fixed"][N] = {"ours_us": 1e6 * float(np.median(t_ours)),
                           "acados_us": 1e6 * float(np.median(t_acados)),
                           "raw_model_us": 1e6 * raw,
                           "fixed_us": 1e6 * float(np.median(t_ours - t_acados) - raw),
                           "raw_model_cold_us": 1e6 * float(np.median(t_raw_cold)),
                           "fixed_cold_us": 1e6 * float(np.median(t_ours - t_acados
                                                                  - t_raw_cold)),
                           "glue_us": 1e6 * float(np.median(glue))}
        if N == STEP_N:
            out["step_us"] = out["fixed"][N]["ours_us"]
            out["glue_us"] = out["fixed"][N]["glue_us"]
            b1 = BatchResidualLearningMPC(ocp_of(problem), 1, problem.B_d, model())
            ts, tb = np.empty(iters), np.empty(iters)
            for i in range(-20, iters):
                x = x0_at(i)
                s.constraints_set(0, "lbx", x)
                s.constraints_set(0, "ubx", x)
                b1.set_all(0, "lbx", x[None])
                b1.set_all(0, "ubx", x[None])
                t0 = clock()
                mpc.solve()
                t1 = clock()
                b1.solve()
                t2 = clock()
                if i >= 0:
                    ts[i], tb[i] = t1 - t0, t2 - t1
            out["batch1_us"], out["single_us"] = (1e6 * float(np.median(tb)),
                                                  1e6 * float(np.median(ts)))
    problem = DoubleIntegratorProblem(N=BATCH_N)
    n = 8 if quick else BATCH_SIZE
    b = BatchResidualLearningMPC(ocp_of(problem), n, problem.B_d, model())
    X = np.stack([x0_at(i) for i in range(n)])
    t = np.empty(max(iters // 10, 10))
    for i in range(-3, t.size):
        t0 = time.perf_counter()
        b.solve_for_x0(X)
        if i >= 0:
            t[i] = time.perf_counter() - t0
    out["batch64_us"] = 1e6 * float(np.median(t))
    out["batch64_n"] = n
    return out


# ------------------------------------------------------------------ driver
def _fit(fixed: dict, key: str = "fixed_us") -> tuple[float, float]:
    Ns = np.array(sorted(fixed, key=int), dtype=float)
    y = np.array([fixed[k][key] for k in sorted(fixed, key=int)])
    b, a = np.polyfit(Ns, y, 1)
    return float(a), float(b)


def _run_tree(src: Path, iters: int, quick: bool) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src / "src"))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--iters", str(iters)]
    if quick:
        cmd.append("--quick")
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tempfile.gettempdir())
    if p.returncode != 0:
        raise RuntimeError(f"worker in {src} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _median_of(rounds: list[dict], *keys) -> float:
    vals = []
    for r in rounds:
        v = r
        for k in keys:
            v = v[k]
        vals.append(v)
    return float(np.median(vals))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="2816117", help="commit before the engine")
    ap.add_argument("--after", default=None,
                    help="commit to compare (default: this checkout as it is)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--quick", action="store_true", help="two horizons, n=8, few iterations")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(_worker(args.iters, args.quick)))
        return 0
    if args.quick:
        args.iters, args.rounds = min(args.iters, 60), min(args.rounds, 1)
    tmp = Path(tempfile.mkdtemp(prefix="l4a-bench-"))
    trees = {"before": tmp / "before", "after": ROOT}
    if args.after:
        trees["after"] = tmp / "after"
    for side, commit in (("before", args.before), ("after", args.after)):
        if commit:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach",
                            str(trees[side]), commit], check=True, capture_output=True)
    res: dict[str, list[dict]] = {"before": [], "after": []}
    try:
        for r in range(args.rounds):
            for side, src in trees.items():
                t0 = time.time()
                res[side].append(_run_tree(src, args.iters, args.quick))
                print(f"round {r + 1}/{args.rounds} {side}: {time.time() - t0:.0f} s",
                      flush=True)
    finally:
        for side in ("before", "after"):
            if trees[side] != ROOT:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(trees[side])], capture_output=True)
    summary: dict = {}
    for side, rounds in res.items():
        fixed = {N: {k: _median_of(rounds, "fixed", N, k) for k in rounds[0]["fixed"][N]}
                 for N in rounds[0]["fixed"]}
        a, b = _fit(fixed)
        a_cold, b_cold = _fit(fixed, "fixed_cold_us") if "fixed_cold_us" in fixed[
            next(iter(fixed))] else (float("nan"), float("nan"))
        summary[side] = {"fixed": fixed, "a_us": a, "b_us": b,
                         "a_cold_us": a_cold, "b_cold_us": b_cold,
                         **{k: _median_of(rounds, k) for k in
                            ("step_us", "glue_us", "batch1_us", "single_us", "batch64_us")}}
        summary[side]["batch1_ratio"] = summary[side]["batch1_us"] / summary[side]["single_us"]
    be, af = summary["before"], summary["after"]
    checks = [
        ("fixed cost a <= 15 us", af["a_us"] <= A_TARGET_US,
         f"a = {af['a_us']:.1f} us (before {be['a_us']:.1f})"),
        ("per stage b <= 1 us", af["b_us"] <= B_TARGET_US,
         f"b = {af['b_us']:.2f} us (before {be['b_us']:.2f})"),
        ("step time after/before <= 1.03", af["step_us"] <= 1.03 * be["step_us"],
         f"{af['step_us']:.1f} / {be['step_us']:.1f} us = {af['step_us'] / be['step_us']:.3f}"),
        ("glue after/before <= 1.03", af["glue_us"] <= 1.03 * be["glue_us"],
         f"{af['glue_us']:.1f} / {be['glue_us']:.1f} us = {af['glue_us'] / be['glue_us']:.3f}"),
        ("batch(n=1)/single <= 1.03", af["batch1_ratio"] <= 1.03,
         f"{af['batch1_ratio']:.3f} (before {be['batch1_ratio']:.3f})"),
        (f"batch n={res['after'][0]['batch64_n']} after/before <= 1",
         af["batch64_us"] <= be["batch64_us"],
         f"{af['batch64_us']:.0f} / {be['batch64_us']:.0f} us = "
         f"{af['batch64_us'] / be['batch64_us']:.3f}"),
    ]
    print(f"{'N':>5} {'fixed before':>13} {'fixed after':>12} {'acados':>8} [us]")
    for N in af["fixed"]:
        print(f"{N:>5} {be['fixed'][N]['fixed_us']:13.1f} {af['fixed'][N]['fixed_us']:12.1f} "
              f"{af['fixed'][N]['acados_us']:8.1f}")
    for name, ok, detail in checks:
        print(f"{'PASS' if ok else 'MISS'}  {name}: {detail}")
    print(f"(diagnostic) a, b with the raw arithmetic timed right after a C solve, as it "
          f"runs in ours: after {af['a_cold_us']:.1f}, {af['b_cold_us']:.2f} us; before "
          f"{be['a_cold_us']:.1f}, {be['b_cold_us']:.2f} us")
    args.out.mkdir(parents=True, exist_ok=True)
    doc = {"summary": summary, "rounds": res, "checks": [
        {"name": n, "pass": bool(ok), "detail": d} for n, ok, d in checks],
        "before": args.before, "iters": args.iters, "quick": args.quick,
        "note": "shared machine: compare the ratios, absolute times are contended",
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    (args.out / "engine.json").write_text(json.dumps(doc, indent=1))
    _plot(summary, args.out / "engine.png")
    print(f"wrote {args.out / 'engine.json'} and engine.png")
    return 0


def _plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 4))
    for side, mk in (("before", "o--"), ("after", "s-")):
        s = summary[side]
        Ns = np.array(sorted(s["fixed"], key=int), dtype=float)
        y = [s["fixed"][k]["fixed_us"] for k in sorted(s["fixed"], key=int)]
        ax0.plot(Ns, y, mk, label=f"{side}: a={s['a_us']:.1f} µs, b={s['b_us']:.2f} µs")
    ax0.axhline(A_TARGET_US, color="gray", lw=0.8, ls=":")
    ax0.set_xlabel("horizon N")
    ax0.set_ylabel("fixed cost per RTI iteration [µs]")
    ax0.legend()
    keys = ("step_us", "glue_us", "batch1_us", "batch64_us")
    ratios = [summary["after"][k] / summary["before"][k] for k in keys]
    ax1.bar(range(len(keys)), ratios, color="tab:blue")
    ax1.axhline(1.0, color="gray", lw=0.8)
    ax1.set_xticks(range(len(keys)), ["step N=25", "glue N=25", "batch n=1", "batch n=64"])
    ax1.set_ylabel("after / before")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
