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

Writes ``benchmarks/results/bench_gp_profile.json``.

    python benchmarks/bench_gp_profile.py
"""

from __future__ import annotations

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


def main() -> int:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import torch

    torch.set_num_threads(1)
    res = {"unit": "microseconds (min thread CPU time)", "rows": {}}
    print("| D | call | checks | fresh | threads | run | BLAS | exp | numpy in run | "
          "layers around run | call / BLAS |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for d, reps in ((100, 400), (400, 150), (1000, 40)):
        b = profile(d, reps)
        res["rows"][str(d)] = b
        print(f"| {d} | {b['call']:.0f} | {b['checks']:.0f} | {b['fresh']:.0f} | "
              f"{b['threads']:.0f} | {b['run']:.0f} | {b['blas']:.0f} | {b['exp']:.0f} | "
              f"{b['numpy_in_run']:.0f} | {b['layers']:.0f} | {b['call'] / b['blas']:.2f} |")
    res["load_average"] = list(os.getloadavg())
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = RESULTS / "bench_gp_profile.json"
    out.write_text(json.dumps(res, indent=2))
    print(f"\nresults: {out} (load average {res['load_average'][0]:.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
