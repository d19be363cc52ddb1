"""Where one GP call's time goes: a profile of ``evaluate(z, covariance=True)`` at D = 100,
400 and 1000 training points (N = 30 stages, 3 outputs, 5 features, RBF ARD; the model of
``benchmarks/bench_gp.py``).

Every part is timed on its own, in turn with the others, and the minimum of the calling
thread's CPU time over the repeats is kept (the least disturbed run on a shared machine):

- ``call``: the whole public call; ``checks``: the base class' input and output checks
  (for reference: the fast path does the input check and one finiteness pass over its
  output buffer instead of the output checks);
  ``fresh``: the change detection (training tensors, hyperparameter values);
  ``threads``: entering and leaving the thread limit;
- ``run``: the prediction itself (:meth:`l4acados.models.gp._predict.Plan.run`: for the
  RBF kernel one compiled call doing the input map, the BLAS calls through scipy's
  ``cython_blas`` entry points, the ``exp`` and the assembly, :mod:`l4acados.models.gp._native`;
  otherwise the BLAS calls through ``scipy.linalg.blas`` and a compiled assembly, numpy's
  small calls without a C compiler);
  ``blas``: its BLAS calls alone (issued through ``scipy.linalg.blas``, so with that
  wrapper's ~1 µs per call), ``exp``: the kernel's elementwise ``exp`` as the call runs
  it (compiled in the fused call); the rest of ``run`` ("numpy in run") is everything
  else in it.

Measured before this profile's prediction path existed (commit 2816117, same machine,
contended, microseconds): D=100: call 329 (BLAS 102, the prediction 256, change
detection 22 of which hyperparameter comparison 17, numpy ``exp`` of the (3, 30, 100)
kernel ~80); D=400: call 1838 (BLAS 1599); D=1000: call 7386 (BLAS 6181); and from
``bench_gp.py`` at that commit: call / BLAS 3.12 (D=100), 1.49 (D=400), 1.24 (D=1000).

Writes ``benchmarks/results/bench_gp_profile.json`` (or ``--out``) and the ``.png`` of the
same name: the call, its prediction and its BLAS work over D (with the 1.3x-BLAS target of
``bench_gp.py``), and per D the split of the call (BLAS, ``exp``, numpy in run, the layers
around run) with call / BLAS (``--no-plot``: no PNG).

    python benchmarks/bench_gp_profile.py
    python benchmarks/bench_gp_profile.py --quick --out /tmp/profile.json   # D = 100, 400
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _exp_of(plan):
    """The kernel's in-place ``exp`` as the call runs it: the compiled one of the fused
    call (:mod:`l4acados.models.gp._native`), else torch's / numpy's."""
    if getattr(plan, "fused", None) is not None:
        from l4acados.models.gp import _native

        lib, a, m = _native.library(), _native.address(plan.e), plan.e.size
        return lambda: lib.l4a_vexp(a, m)
    return plan._kernel_rbf


def profile(d: int, reps: int) -> dict[str, float]:
    from scipy.linalg.blas import dgemm, dtrsm

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_gp

    from l4acados.models.base import as_batch, validated
    from l4acados.models.gpytorch import GPyTorchResidualModel

    model, lik = bench_gp._model(d, "multitask")
    gp = GPyTorchResidualModel(model, lik, path="fast", threads=1)
    z = bench_gp._z(30)
    ev = gp.evaluate(z, covariance=True)
    post = gp._exact
    plan = post.plan(gp._imap, 30)

    def blas():
        dgemm(*plan.gemm_e)
        for args in plan.gemm_h:
            dgemm(*args)
        for args in plan.trsm:
            dtrsm(*args)

    def checks():
        as_batch(z, z.shape[1])
        validated(ev, 30, z.shape[1], 3, True, True, "GP")

    parts = {
        "call": lambda: gp.evaluate(z, covariance=True),
        "checks": checks,
        "fresh": gp._fresh,
        "threads": lambda: (gp._threads.__enter__(), gp._threads.__exit__()),
        "run": lambda: plan.run(z, jacobian=True, variance=True, min_variance=0.0),
        "blas": blas,
        "exp": _exp_of(plan),
    }
    best = {k: float("inf") for k in parts}
    with gp._threads:
        for _ in range(reps):
            for k, fn in parts.items():
                c0 = time.thread_time_ns()
                fn()
                best[k] = min(best[k], (time.thread_time_ns() - c0) / 1e3)
    best["numpy_in_run"] = best["run"] - best["blas"] - best["exp"]
    best["layers"] = best["call"] - best["run"]
    return best


def _plot(res: dict, path: Path) -> None:
    """Left: the call, its prediction (``run``) and its BLAS work over D (and 1.3 times the
    BLAS work, ``bench_gp.py``'s target for the call). Right: per D the call split into
    BLAS, ``exp``, the rest of ``run`` and the layers around it, as shares of the call,
    with call / BLAS above each bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ds = sorted(res["rows"], key=int)
    rows = [res["rows"][d] for d in ds]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.5))
    D = [int(d) for d in ds]
    for key, mk, label in (("call", "o-", "whole call"), ("run", "s--", "prediction (run)"),
                           ("blas", "^-", "its BLAS calls")):
        ax0.plot(D, [r[key] for r in rows], mk, label=label)
    ax0.plot(D, [1.3 * r["blas"] for r in rows], "k:", lw=1,
             label="1.3 × BLAS (bench_gp.py's target for the call)")
    ax0.set(xscale="log", yscale="log", xlabel="training points D",
            ylabel="min thread CPU time per call [µs]",
            title="evaluate(z, covariance=True), N = 30, 3 outputs")
    ax0.set_xticks(D, [str(d) for d in D])
    ax0.set_xticks([], minor=True)
    ax0.legend(fontsize=8)
    x = range(len(rows))
    bottom = [0.0] * len(rows)
    for key, label, color in (("blas", "BLAS", "tab:blue"), ("exp", "exp", "tab:orange"),
                              ("numpy_in_run", "numpy in run", "tab:green"),
                              ("layers", "layers around run (checks, change detection, "
                                         "threads)", "tab:gray")):
        share = [100 * max(r[key], 0.0) / r["call"] for r in rows]
        ax1.bar(x, share, 0.6, bottom=bottom, label=label, color=color)
        bottom = [b + v for b, v in zip(bottom, share, strict=True)]
    for i, r in enumerate(rows):
        ax1.annotate(f"call / BLAS {r['call'] / r['blas']:.2f}\n({r['call']:.0f} µs)",
                     (i, bottom[i]), ha="center", va="bottom", fontsize=8)
    ax1.set_xticks(list(x), [f"D = {d}" for d in ds])
    ax1.set_ylim(0, 130)
    ax1.set(ylabel="share of the call [%]", title="where the call's time goes")
    ax1.legend(fontsize=7, loc="upper left", ncol=2)
    fig.suptitle(f"GP call profile ({res['unit']}; load average "
                 f"{res['load_average'][0]:.1f})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="D = 100 and 400, few repeats")
    p.add_argument("--out", type=Path, default=RESULTS / "bench_gp_profile.json",
                   help="the JSON (the PNG next to it)")
    p.add_argument("--no-plot", action="store_true", help="write no PNG")
    args = p.parse_args(argv)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import torch

    torch.set_num_threads(1)
    res = {"unit": "microseconds (min thread CPU time)", "rows": {}}
    print("| D | call | checks | fresh | threads | run | BLAS | exp | numpy in run | "
          "layers around run | call / BLAS |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for d, reps in ((100, 20), (400, 10)) if args.quick else ((100, 400), (400, 150), (1000, 40)):
        b = profile(d, reps)
        res["rows"][str(d)] = b
        print(f"| {d} | {b['call']:.0f} | {b['checks']:.0f} | {b['fresh']:.0f} | "
              f"{b['threads']:.0f} | {b['run']:.0f} | {b['blas']:.0f} | {b['exp']:.0f} | "
              f"{b['numpy_in_run']:.0f} | {b['layers']:.0f} | {b['call'] / b['blas']:.2f} |")
    res["load_average"] = list(os.getloadavg())
    out = args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"\nresults: {out} (load average {res['load_average'][0]:.1f})")
    if not args.no_plot:
        _plot(res, out.with_suffix(".png"))
        print(f"plot: {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
