"""Benchmark of the GPyTorch residual model: fast path, generic path, online, inducing points.

Times one call ``evaluate(z, jacobian=True, covariance=True)`` (posterior mean, mean
Jacobian and covariance at ``N`` stages) of ``ng = 3`` independent GPs on ``nf = 5`` inputs
(a batch-independent multitask ``ExactGP`` with ``MultitaskGaussianLikelihood``, the usual
GPyTorch form, or ``--layout batch``), for

1. the exact GP, ``D`` training points, fast closed-form path vs GPyTorch + autograd, and
   the fast call against its own BLAS work, timed alternately in the same loop: the
   call's own BLAS calls on its own buffers (one GEMM for the kernel exponents of all
   outputs, one GEMM per output for mean and Jacobian, one triangular solve per output
   for the variance, :mod:`l4acados.models.gp._predict`), and the same plus the
   elementwise ``exp`` of the kernel (the one non-BLAS pass the algebra needs);
2. the online exact GP at its capacity ``D``: one new point (replacing a random one,
   rank-one Cholesky up/downdate) plus one evaluation, per sampling time; the update alone
   (minimum over repeats) compiled (:mod:`l4acados.models.gp._native`) and, timed in turn
   with it, the numpy version used without a C compiler;
3. at ``D = 400``: subset of regressors with ``M = 10`` inducing points (redistribution at
   every sampling time + one evaluation) vs the exact GP (one evaluation).

The call is timed with ``watch_changes=True`` (the default: every call tests the GPyTorch
model for changes) and, as its own line, with ``watch_changes=False`` (the model taken as
frozen between calls).

Targets: fast call <= 1.3 x its BLAS work at D = 100, 400, 1000, N = 30; online
update cost growing as D^2 (fitted slope <= 2.3); inducing not slower than exact.
Prints a markdown table with ratios and the targets (PASS/MISS), writes
``benchmarks/results/bench_gp[_quick].json`` and ``.png``. BLAS and torch run with
``--threads`` threads (default 1: stable numbers on a shared machine). Each entry is the
median wall-clock time per call and, in ``*_cpu_s``, the median CPU time of the calling
thread (with one thread, what the call costs on an otherwise idle core; on a loaded
machine wall-clock time also counts waiting for a core); the call-vs-BLAS section takes
the minimum over repeats instead (the least disturbed run of each, timed in turn).
Targets are judged on both.

    python benchmarks/bench_gp.py            # full: D in {100, 400, 1000, 2000}, N in {10, 30, 100}
    python benchmarks/bench_gp.py --quick    # D in {100, 400}, N in {10, 30}
    python benchmarks/bench_gp.py --quick --only blas --kernel matern52  # Matérn 5/2

With ``--kernel matern52`` the BLAS work also counts the mean gradient's GEMMs (one per
output on the kernel's derivative factor), and "+ exp" is numpy's Matérn elementwise work
(``sqrt``, ``exp`` and the polynomial) instead of the compiled ``exp``.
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
NF, NG = 5, 3


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes, few repetitions")
    p.add_argument("--threads", type=int, default=1, help="BLAS / torch threads (default 1)")
    p.add_argument("--layout", choices=["multitask", "batch"], default="multitask")
    p.add_argument("--kernel", choices=["rbf", "matern52"], default="rbf",
                   help="the GPs' kernel (ARD, scaled; default rbf; results go to "
                        "bench_gp[...]_matern52.json for Matérn 5/2)")
    p.add_argument("--min-time", type=float, default=None,
                   help="seconds of repetitions per measurement (default 0.3, quick 0.1)")
    p.add_argument("--only", nargs="+", choices=["exact", "blas", "online", "inducing"],
                   default=None,
                   help="run only these sections (results go to bench_gp_<sections>.json)")
    p.add_argument("--out", type=Path, default=None, help="JSON path (PNG next to it)")
    p.add_argument("--no-plot", action="store_true")
    return p.parse_args(argv)


def _set_threads(n: int) -> None:
    # before numpy / torch are imported, so that the BLAS thread pools start with n threads
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)


def _model(d: int, layout: str, seed: int = 0, kernel: str = "rbf"):
    import gpytorch
    import numpy as np
    import torch

    rng = np.random.default_rng(seed)
    x = torch.from_numpy(rng.uniform(-2, 2, (d, NF)))
    y = torch.from_numpy(np.stack([np.sin(x[:, 0].numpy() + j) * np.cos(x[:, 1].numpy())
                                   for j in range(NG)], 1) + 0.05 * rng.standard_normal((d, NG)))
    batch = torch.Size([NG])

    class GP(gpytorch.models.ExactGP):
        def __init__(self, x, y, lik):
            super().__init__(x, y, lik)
            self.mean_module = gpytorch.means.ConstantMean(batch_shape=batch)
            base = gpytorch.kernels.RBFKernel(batch_shape=batch, ard_num_dims=NF) \
                if kernel == "rbf" else \
                gpytorch.kernels.MaternKernel(nu=2.5, batch_shape=batch, ard_num_dims=NF)
            self.covar_module = gpytorch.kernels.ScaleKernel(base, batch_shape=batch)

        def forward(self, x):
            mvn = gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                            self.covar_module(x))
            if layout == "multitask":
                return gpytorch.distributions.MultitaskMultivariateNormal.from_batch_mvn(mvn)
            return mvn

    if layout == "multitask":
        lik = gpytorch.likelihoods.MultitaskGaussianLikelihood(num_tasks=NG)
        model = GP(x, y, lik)
    else:
        lik = gpytorch.likelihoods.GaussianLikelihood(batch_shape=batch)
        model = GP(x, y.T.contiguous(), lik)
    model.double()
    lik.double()
    model.covar_module.base_kernel.lengthscale = torch.from_numpy(
        rng.uniform(1.0, 2.0, (NG, 1, NF)))
    model.covar_module.outputscale = torch.tensor([1.0, 0.7, 1.3], dtype=torch.float64)
    lik.noise = 1e-2
    model.eval()
    lik.eval()
    return model, lik


def _time(fn, min_time: float, max_reps: int = 200) -> tuple[float, float]:
    """Median wall-clock and calling-thread CPU seconds per call (after one warm-up call)."""
    import numpy as np

    fn()
    wall: list[float] = []
    cpu: list[float] = []
    start = time.perf_counter()
    while len(wall) < 3 or (time.perf_counter() - start < min_time and len(wall) < max_reps):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - t0)
    return float(np.median(wall)), float(np.median(cpu))


def _time_pair(f, g, min_time: float, max_reps: int = 400
               ) -> tuple[tuple[float, float], tuple[float, float]]:
    """Median (wall, cpu) seconds of ``f`` and of ``g``, called alternately (same load)."""
    import numpy as np

    f()
    g()
    rows: list[tuple[float, float, float, float]] = []
    start = time.perf_counter()
    while len(rows) < 5 or (time.perf_counter() - start < min_time and len(rows) < max_reps):
        t0, c0 = time.perf_counter(), time.thread_time()
        f()
        t1, c1 = time.perf_counter(), time.thread_time()
        g()
        rows.append((t1 - t0, c1 - c0, time.perf_counter() - t1, time.thread_time() - c1))
    m = np.median(np.array(rows), axis=0)
    return (float(m[0]), float(m[1])), (float(m[2]), float(m[3]))


def _time_in_turn(fns, min_time: float, max_reps: int = 600) -> list[tuple[float, float]]:
    """Minimum (wall, cpu) seconds of each of ``fns``, called in turn (same load; the
    minimum over repeats is the least disturbed call on a shared machine)."""
    import numpy as np

    for fn in fns:
        fn()
    rows: list[list[float]] = []
    start = time.perf_counter()
    while len(rows) < 9 or (time.perf_counter() - start < min_time and len(rows) < max_reps):
        row = []
        for fn in fns:
            t0, c0 = time.perf_counter(), time.thread_time()
            fn()
            row += [time.perf_counter() - t0, time.thread_time() - c0]
        rows.append(row)
    m = [float(v) for v in np.min(np.array(rows), axis=0)]
    return [(m[2 * i], m[2 * i + 1]) for i in range(len(fns))]


def _blas_work(gp, n: int):
    """The fast call's own BLAS work: ``(blas, blas_exp)``.

    ``blas()`` makes exactly the BLAS calls of one call of ``gp`` (a fast-path
    :class:`GPyTorchResidualModel` already evaluated at ``n`` stages) on its own buffers,
    with the same argument lists: the GEMM ``(n, 2 NF + 1) @ (2 NF + 1, NG D)``, ``NG``
    GEMMs ``(n, D) @ (D, 1 + NF)`` and ``NG`` triangular solves ``(n, D) / (D, D)``.
    ``blas_exp()`` adds the in-place ``exp`` of the ``(NG D, n)`` kernel.
    """
    from scipy.linalg.blas import dgemm, dtrsm

    plan = gp._exact.plan(gp._imap, n)

    def blas():
        dgemm(*plan.gemm_e)
        for args in plan.gemm_h:
            dgemm(*args)
        for args in plan.gemm_hphi:  # (Matérn: the mean gradient's GEMMs)
            dgemm(*args)
        for args in plan.trsm:
            dtrsm(*args)

    if plan.terms.family != "rbf":  # the Matérn kernel's elementwise work, numpy's

        def kernel_exp():
            plan._kernel_matern(True)
    elif getattr(plan, "fused", None) is not None:  # the fused call's compiled exp
        from l4acados.models.gp import _native

        lib, a_e, m_e = _native.library(), _native.address(plan.e), plan.e.size

        def kernel_exp():
            lib.l4a_vexp(a_e, m_e)
    else:
        kernel_exp = plan._kernel_rbf

    def blas_exp():
        dgemm(*plan.gemm_e)
        kernel_exp()
        for args in plan.gemm_h:
            dgemm(*args)
        for args in plan.gemm_hphi:
            dgemm(*args)
        for args in plan.trsm:
            dtrsm(*args)

    return blas, blas_exp


def _slope(ds: list[int], ts: list[float]) -> float:
    import numpy as np

    return float(np.polyfit(np.log(ds), np.log(ts), 1)[0]) if len(ds) >= 2 else float("nan")


def _z(n: int, seed: int = 1):
    import numpy as np

    # a smooth trajectory through the data region
    steps = 0.15 * np.random.default_rng(seed).standard_normal((n, NF))
    return np.clip(np.cumsum(steps, axis=0), -2, 2)


def run(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch
    from tqdm import tqdm

    from l4acados.models.gpytorch import (
        GPyTorchResidualModel,
        OnlineLearningStrategy,
        SubsetOfRegressors,
    )

    torch.set_num_threads(args.threads)
    quick = args.quick
    min_time = args.min_time if args.min_time is not None else (0.1 if quick else 0.3)
    ds = [100, 400] if quick else [100, 400, 1000, 2000]
    ns = [10, 30] if quick else [10, 30, 100]
    online_ds = [100, 400, 1000] if quick else [100, 400, 1000, 2000]
    out: dict = {"exact": [], "blas": [], "online": [], "inducing": {}}
    sections = set(args.only or ["exact", "blas", "online", "inducing"])

    for d in tqdm(ds if "exact" in sections else [], desc="exact GP", file=sys.stderr):
        model, lik = _model(d, args.layout, kernel=args.kernel)
        fast = GPyTorchResidualModel(model, lik, path="fast")
        generic = GPyTorchResidualModel(model, lik, path="generic")
        for n in ns:
            z = _z(n)
            a = fast.evaluate(z, covariance=True)
            b = generic.evaluate(z, covariance=True)
            err = max(float(np.abs(a.value - b.value).max()),
                      float(np.abs(a.jacobian - b.jacobian).max()),
                      float(np.abs(a.covariance - b.covariance).max()))
            t_fast, c_fast = _time(lambda m=fast, z=z: m.evaluate(z, covariance=True),
                                   min_time)
            t_gen, c_gen = _time(lambda m=generic, z=z: m.evaluate(z, covariance=True),
                                 min_time, max_reps=20)
            out["exact"].append({"D": d, "N": n, "fast_s": t_fast, "generic_s": t_gen,
                                 "fast_cpu_s": c_fast, "generic_cpu_s": c_gen,
                                 "max_abs_diff": err})

    for d in tqdm([100, 400, 1000] if "blas" in sections else [], desc="GP vs its BLAS",
                  file=sys.stderr):
        model, lik = _model(d, args.layout, kernel=args.kernel)
        fast = GPyTorchResidualModel(model, lik, path="fast", threads=args.threads)
        z = _z(30)
        fast.evaluate(z, covariance=True)
        blas, blas_exp = _blas_work(fast, 30)

        def call(watch: bool, m=fast, z=z):
            # the same model, buffers and plan with and without change detection (what
            # watch_changes=False gives a model built so; set here, not rebuilt, so that
            # both calls read the same factors)
            m._watch_changes = watch
            return m.evaluate(z, covariance=True)

        with fast._threads:
            (t_gp, c_gp), (t_fr, c_fr), (t_blas, c_blas), (t_bexp, c_bexp) = _time_in_turn(
                (lambda: call(True), lambda: call(False), blas, blas_exp), 2 * min_time)
        fast._watch_changes = True
        out["blas"].append({"D": d, "N": 30, "gp_s": t_gp, "gp_cpu_s": c_gp,
                            "gp_frozen_s": t_fr, "gp_frozen_cpu_s": c_fr, "blas_s": t_blas,
                            "blas_cpu_s": c_blas, "blas_exp_s": t_bexp,
                            "blas_exp_cpu_s": c_bexp})

    rng = np.random.default_rng(3)
    for d in tqdm(online_ds if "online" in sections else [], desc="online GP", file=sys.stderr):
        models = {}
        for version in ("compiled", "numpy"):  # numpy: the point changes without a compiler
            old = os.environ.get("L4ACADOS_GP_NATIVE")
            if version == "numpy":
                os.environ["L4ACADOS_GP_NATIVE"] = "0"
            try:
                model, lik = _model(d, args.layout, seed=2, kernel=args.kernel)
                gp = GPyTorchResidualModel(model, lik,
                                           data_strategy=OnlineLearningStrategy(d, seed=0))
                gp.evaluate(_z(30), covariance=True)  # factors (and the version) chosen here
            finally:
                if old is None:
                    os.environ.pop("L4ACADOS_GP_NATIVE", None)
                else:
                    os.environ["L4ACADOS_GP_NATIVE"] = old
            models[version] = gp
        z = _z(30)
        native = models["compiled"]._exact._native() is not None

        def step(gp=models["compiled"], z=z):
            x_new = rng.uniform(-2, 2, NF)
            gp.process(x_new, np.sin(x_new[:NG]))
            return gp.evaluate(z, covariance=True)

        def update(gp):
            x_new = rng.uniform(-2, 2, NF)
            gp.process(x_new, np.sin(x_new[:NG]))

        t_step, c_step = _time(step, min_time, max_reps=50)
        (t_update, c_update), (t_np, c_np) = _time_in_turn(
            (lambda m=models: update(m["compiled"]), lambda m=models: update(m["numpy"])),
            min_time, max_reps=50 if d < 1000 else 15)
        out["online"].append({"D": d, "N": 30, "update_and_eval_s": t_step,
                              "update_s": t_update, "update_and_eval_cpu_s": c_step,
                              "update_cpu_s": c_update, "update_numpy_s": t_np,
                              "update_numpy_cpu_s": c_np, "compiled": native})

    if "inducing" not in sections:
        return out
    model, lik = _model(400, args.layout, seed=4, kernel=args.kernel)
    exact = GPyTorchResidualModel(model, lik)
    sor = GPyTorchResidualModel(model, lik, approximation=SubsetOfRegressors(num_inducing=10))
    z = _z(30)
    sor.evaluate(z, covariance=True)

    def sor_step():
        sor.on_new_sampling_time()
        return sor.evaluate(z, covariance=True)

    t_exact, c_exact = _time(lambda: exact.evaluate(z, covariance=True), min_time)
    t_ind, c_ind = _time(sor_step, min_time)
    out["inducing"] = {"D": 400, "N": 30, "M": 10, "exact_s": t_exact, "inducing_s": t_ind,
                       "exact_cpu_s": c_exact, "inducing_cpu_s": c_ind}
    return out


def _targets(res: dict) -> list[tuple[str, str, bool, bool]]:
    """``(target, measured (wall | cpu), pass on wall time, pass on CPU time)``."""
    rows = []
    for b in res["blas"]:
        rw, rc = b["gp_s"] / b["blas_s"], b["gp_cpu_s"] / b["blas_cpu_s"]
        rows.append((f"GP call <= 1.3x its BLAS work (D={b['D']}, N={b['N']})",
                     f"{rw:.2f}x \\| {rc:.2f}x", rw <= 1.3, rc <= 1.3))
    for b in res["blas"]:
        if "gp_frozen_s" not in b:
            continue
        rw, rc = b["gp_frozen_s"] / b["blas_s"], b["gp_frozen_cpu_s"] / b["blas_cpu_s"]
        rows.append((f"GP call, watch_changes=False, <= 1.3x its BLAS work (D={b['D']}, "
                     f"N={b['N']})", f"{rw:.2f}x \\| {rc:.2f}x", rw <= 1.3, rc <= 1.3))
    e = next((r for r in res["exact"] if r["D"] == 400 and r["N"] == 30), None)
    if e is not None:
        rw, rc = e["generic_s"] / e["fast_s"], e["generic_cpu_s"] / e["fast_cpu_s"]
        rows.append(("fast path >= 5x faster than generic (D=400, N=30)",
                     f"{rw:.1f}x \\| {rc:.1f}x", rw >= 5.0, rc >= 5.0))
    ind = res["inducing"]
    if ind:
        rows.append(("inducing (M=10) not slower than exact (D=400, N=30)",
                     f"{1e3 * ind['inducing_s']:.2f} vs {1e3 * ind['exact_s']:.2f} ms \\| "
                     f"{1e3 * ind['inducing_cpu_s']:.2f} vs {1e3 * ind['exact_cpu_s']:.2f} ms",
                     ind["inducing_s"] <= ind["exact_s"],
                     ind["inducing_cpu_s"] <= ind["exact_cpu_s"]))
    on = [r for r in res["online"] if r["D"] >= 400]
    if len(on) >= 2:
        sw = _slope([r["D"] for r in on], [r["update_s"] for r in on])
        sc = _slope([r["D"] for r in on], [r["update_cpu_s"] for r in on])
        rows.append(("online update cost order D^2 (fitted slope over D >= 400 <= 2.3)",
                     f"{sw:.2f} \\| {sc:.2f}", sw <= 2.3, sc <= 2.3))
    o = next((r for r in res["online"] if r["D"] == 1000), None)
    if o is not None:
        mw, mc = 1e3 * o["update_and_eval_s"], 1e3 * o["update_and_eval_cpu_s"]
        rows.append(("online update + evaluation (D=1000, N=30) well below 33 ms "
                     "(<= 16.5 ms)", f"{mw:.1f} ms \\| {mc:.1f} ms", mw <= 16.5, mc <= 16.5))
    return rows


def _ms(r: dict, key: str, digits: int = 2) -> str:
    return f"{1e3 * r[key + '_s']:.{digits}f} \\| {1e3 * r[key + '_cpu_s']:.{digits}f}"


def _markdown(res: dict) -> str:
    meta = res.get("meta", {})
    lines = [f"Kernel: {meta.get('kernel', 'rbf')} (ARD, scaled). "
             f"Times in ms, `wall \\| cpu` (median; {meta.get('threads', 1)} thread(s), load "
             f"average at the end {meta.get('load_average', ['?'])[0]:.1f} on "
             f"{meta.get('cpu_count', '?')} cores).", "",
             "### Exact GP, one call (value + Jacobian + covariance)", "",
             "| D | N | fast | generic | generic / fast (wall, cpu) | max abs diff |",
             "|---:|---:|---:|---:|---:|---:|"]
    for r in res["exact"]:
        lines.append(f"| {r['D']} | {r['N']} | {_ms(r, 'fast', 3)} | {_ms(r, 'generic', 1)} | "
                     f"{r['generic_s'] / r['fast_s']:.0f}x, "
                     f"{r['generic_cpu_s'] / r['fast_cpu_s']:.0f}x | "
                     f"{r['max_abs_diff']:.1e} |")
    lines += ["", "### Fast GP call vs its own BLAS work (same run, timed alternately)", "",
              "BLAS work: the call's own GEMMs and triangular solves on its own buffers "
              "(minimum over repeats, timed in turn); + exp: the same plus the kernel's "
              "elementwise exp; frozen: the same GP with `watch_changes=False` (no test "
              "of the GPyTorch model for changes per call).", "",
              "| D | N | GP call | GP call, frozen | its BLAS work | BLAS + exp | "
              "GP / BLAS (wall, cpu) | frozen / BLAS | GP / (BLAS + exp) (wall, cpu) |",
              "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res["blas"]:
        fr = (f"{_ms(r, 'gp_frozen', 3)}", f"{r['gp_frozen_s'] / r['blas_s']:.2f}, "
              f"{r['gp_frozen_cpu_s'] / r['blas_cpu_s']:.2f}") if "gp_frozen_s" in r \
            else ("-", "-")
        lines.append(f"| {r['D']} | {r['N']} | {_ms(r, 'gp', 3)} | {fr[0]} | "
                     f"{_ms(r, 'blas', 3)} | {_ms(r, 'blas_exp', 3)} | "
                     f"{r['gp_s'] / r['blas_s']:.2f}, {r['gp_cpu_s'] / r['blas_cpu_s']:.2f} | "
                     f"{fr[1]} | {r['gp_s'] / r['blas_exp_s']:.2f}, "
                     f"{r['gp_cpu_s'] / r['blas_exp_cpu_s']:.2f} |")
    lines += ["", "### Online exact GP at capacity D (one new point replaces a random one; "
              "N = 30)", "", "update: compiled point changes (`l4acados.models.gp._native`); "
              "numpy: the same without a compiler, timed in turn with it (minimum over "
              "repeats)", "",
              "| D | update | update (numpy) | numpy / compiled (wall, cpu) "
              "| update + evaluation |",
              "|---:|---:|---:|---:|---:|"]
    for r in res["online"]:
        lines.append(f"| {r['D']} | {_ms(r, 'update')} | {_ms(r, 'update_numpy')} | "
                     f"{r['update_numpy_s'] / r['update_s']:.2f}, "
                     f"{r['update_numpy_cpu_s'] / r['update_cpu_s']:.2f} | "
                     f"{_ms(r, 'update_and_eval')} |")
    ind = res["inducing"] or {"M": 10, "D": 400, "N": 30, "exact_s": float("nan"),
                              "exact_cpu_s": float("nan"), "inducing_s": float("nan"),
                              "inducing_cpu_s": float("nan")}
    lines += ["", f"### Inducing points (M = {ind['M']}) vs exact, D = {ind['D']}, "
              f"N = {ind['N']}", "",
              "| model | per sampling time | ratio (wall, cpu) |", "|---|---:|---:|",
              f"| exact (cached Cholesky) | {_ms(ind, 'exact', 3)} | 1, 1 |",
              f"| inducing (redistribute + evaluate) | {_ms(ind, 'inducing', 3)} | "
              f"{ind['inducing_s'] / ind['exact_s']:.2f}, "
              f"{ind['inducing_cpu_s'] / ind['exact_cpu_s']:.2f} |",
              "", "### Targets", "", "| target | measured (wall \\| cpu) | wall | cpu |",
              "|---|---|---|---|"]
    for name, measured, ok_w, ok_c in _targets(res):
        lines.append(f"| {name} | {measured} | {'PASS' if ok_w else 'MISS'} | "
                     f"{'PASS' if ok_c else 'MISS'} |")
    return "\n".join(lines)


def _plot(res: dict, path: Path) -> None:
    """One panel per section that ran: exact GP (fast vs generic), the call against its
    BLAS work (with and without change detection, the 1.3x target), online GP, inducing."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [k for k in ("exact", "blas", "online", "inducing") if res.get(k)]
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(4.7 * len(panels), 4), squeeze=False)
    for ax, key in zip(axes[0], panels, strict=True):
        if key == "exact":
            for n in sorted({r["N"] for r in res["exact"]}):
                rows = [r for r in res["exact"] if r["N"] == n]
                d = [r["D"] for r in rows]
                ax.loglog(d, [1e3 * r["fast_s"] for r in rows], "o-", label=f"fast, N={n}")
                ax.loglog(d, [1e3 * r["generic_s"] for r in rows], "s--",
                          label=f"generic, N={n}")
            ax.set(xlabel="training points D", ylabel="ms per call", title="exact GP")
        elif key == "blas":
            rows = res["blas"]
            d = [r["D"] for r in rows]
            ax.semilogx(d, [r["gp_s"] / r["blas_s"] for r in rows], "o-",
                        label="GP call (watch_changes=True)")
            if all("gp_frozen_s" in r for r in rows):
                ax.semilogx(d, [r["gp_frozen_s"] / r["blas_s"] for r in rows], "s-",
                            label="GP call (watch_changes=False)")
            ax.semilogx(d, [r["blas_exp_s"] / r["blas_s"] for r in rows], "^--",
                        label="BLAS + exp")
            ax.axhline(1.3, color="k", lw=0.8, ls=":", label="target 1.3x")
            ax.set(xlabel="training points D", ylabel="time / the call's BLAS work",
                   title=f"GP call vs its BLAS work (N={rows[0]['N']})")
        elif key == "online":
            d = [r["D"] for r in res["online"]]
            ax.loglog(d, [1e3 * r["update_s"] for r in res["online"]], "o-", label="update")
            ax.loglog(d, [1e3 * r["update_and_eval_s"] for r in res["online"]], "s-",
                      label="update + evaluation (N=30)")
            ax.axhline(33.0, color="k", lw=0.8, ls=":", label="33 ms")
            ax.set(xlabel="capacity D", ylabel="ms per sampling time", title="online GP")
        else:
            ind = res["inducing"]
            ax.bar(["exact", f"inducing M={ind['M']}"],
                   [1e3 * ind["exact_s"], 1e3 * ind["inducing_s"]])
            ax.set(ylabel="ms per sampling time", title=f"D={ind['D']}, N={ind['N']}")
        if key != "inducing":
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    _set_threads(args.threads)
    import numpy as np
    import torch

    res = run(args)
    res["meta"] = {"quick": args.quick, "threads": args.threads, "layout": args.layout,
                   "kernel": args.kernel,
                   "nf": NF, "ng": NG, "python": platform.python_version(),
                   "numpy": np.__version__, "torch": torch.__version__,
                   "machine": platform.machine(), "processor": platform.processor(),
                   "cpu_count": os.cpu_count(), "load_average": list(os.getloadavg()),
                   "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    res["targets"] = [{"target": n, "measured_wall_cpu": m, "pass_wall": bool(w),
                       "pass_cpu": bool(c)} for n, m, w, c in _targets(res)]
    name = "bench_gp" + ("_" + "_".join(args.only) if args.only else "") + \
        ("_quick" if args.quick else "") + ("" if args.kernel == "rbf" else f"_{args.kernel}")
    out = args.out or RESULTS / f"{name}.json"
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
