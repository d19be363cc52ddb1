r"""The controllers' default solver interface (ctypes + the C exchange) against Cython.

``python benchmarks/bench_interface.py [--horizons 10 25] [--iters 3000] [--out DIR]``

On the double integrator of :mod:`l4acados.examples.nn_benchmark` with the cheap analytic
residual of :mod:`bench_engine`, one process builds (or loads) the same controller twice,
``use_cython=True`` and the default (``None``: a ctypes OCP solver whose exchange is called
by :mod:`l4acados._native_call`), and times them interleaved, per horizon:

- ``solve_for_x0`` (x0 in, u0 out: what a closed loop calls), median per call;
- ``preparation() + feedback()`` after acados' own ``constraints_set`` of x0 outside the
  timing (the pattern of :mod:`bench_engine`: acados' Python setter, ~1 µs with Cython and
  ~10 µs with ctypes, runs just before the timed phases).

Check: default / Cython ``<= 1.03`` for ``solve_for_x0`` (PASS/MISS). Timings on a shared
machine are noisy: read the ratios. Writes ``interface.json`` and ``interface.png`` into
``--out`` (default ``benchmarks/results``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
TARGET = 1.03


def measure(N: int, iters: int) -> dict:
    from bench_engine import _fun, _jac

    from l4acados import ResidualLearningMPC
    from l4acados.examples.nn_benchmark.problem import (
        DoubleIntegratorProblem,
        double_integrator_ocp,
    )
    from l4acados.models import CallableResidualModel

    problem = DoubleIntegratorProblem(N=N)
    mpcs = {}
    for name, flag in (("cython", True), ("default", None)):
        mpcs[name] = ResidualLearningMPC(
            double_integrator_ocp(problem, name="di_engine"), problem.B_d,
            CallableResidualModel(_fun, _jac, input_dim=3, output_dim=1), use_cython=flag)
    clock = time.perf_counter
    out: dict = {"N": N}
    for mode in ("solve_for_x0", "phases"):
        t = {k: np.empty(iters) for k in mpcs}
        for i in range(-50, iters):
            x = np.array([np.sin(0.05 * i), 0.3 * np.cos(0.07 * i)])
            for k in (("cython", "default") if i % 2 else ("default", "cython")):
                m = mpcs[k]
                if mode == "solve_for_x0":
                    t0 = clock()
                    m.solve_for_x0(x)
                    t1 = clock()
                else:
                    m.solver.constraints_set(0, "lbx", x)
                    m.solver.constraints_set(0, "ubx", x)
                    t0 = clock()
                    m.preparation()
                    m.feedback()
                    t1 = clock()
                if i >= 0:
                    t[k][i] = t1 - t0
        med = {k: 1e6 * float(np.median(v)) for k, v in t.items()}
        out[mode] = {"cython_us": med["cython"], "default_us": med["default"],
                     "ratio": med["default"] / med["cython"]}
    out["build_s"] = {k: m.build_info.seconds for k, m in mpcs.items()}
    out["built_now"] = {k: not m.build_info.cached for k, m in mpcs.items()}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=[10, 25])
    ap.add_argument("--iters", type=int, default=3000)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    args = ap.parse_args(argv)
    rows = [measure(N, args.iters) for N in args.horizons]
    ok = True
    for r in rows:
        for mode in ("solve_for_x0", "phases"):
            m = r[mode]
            print(f"N={r['N']:3d} {mode:12s} cython {m['cython_us']:7.1f} us  default "
                  f"{m['default_us']:7.1f} us  default/cython {m['ratio']:.3f}")
        verdict = "PASS" if r["solve_for_x0"]["ratio"] <= TARGET else "MISS"
        ok &= verdict == "PASS"
        print(f"{verdict}  N={r['N']}: solve_for_x0 default/cython <= {TARGET}: "
              f"{r['solve_for_x0']['ratio']:.3f}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "interface.json").write_text(json.dumps(
        {"rows": rows, "iters": args.iters, "target": TARGET, "pass": ok,
         "created": time.strftime("%Y-%m-%dT%H:%M:%S")}, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    labels = [f"N={r['N']} {mode}" for r in rows for mode in ("solve_for_x0", "phases")]
    ratios = [r[mode]["ratio"] for r in rows for mode in ("solve_for_x0", "phases")]
    ax.bar(range(len(ratios)), ratios, color="tab:blue")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(TARGET, color="tab:red", ls="--", lw=0.8, label=f"target {TARGET}")
    ax.set_xticks(range(len(ratios)), labels, rotation=20, fontsize=8)
    ax.set_ylabel("default / Cython (median time)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "interface.png", dpi=120)
    print(f"wrote {args.out / 'interface.json'} and interface.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
