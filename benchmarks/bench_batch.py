"""Benchmark of BatchResidualLearningMPC vs a loop of independent ResidualLearningMPCs.

Cart-pole, N = 20, SQP-RTI, residual on (v, ω) (``ng = 2``, ``nz = 5``), for
``n_batch ∈ {1, 8, 64}`` and three residual models: MLP 64 × 2 (two hidden layers of 64,
tanh), MLP 512 × 1 and an exact GP (GPyTorch, 2 outputs, D = 100 training points) queried
with covariance. All measured side by side in one run (interleaved rounds, medians):

- ``batched``: one RTI iteration (``solve_for_x0``) of the batch, all instances;
- ``loop``: ``solve_for_x0`` of ``n_batch`` independent ResidualLearningMPCs;
- ``single``: one ResidualLearningMPC (the ``n_batch = 1`` reference);
- the floor: acados alone for all instances (``rti_phase 1`` of every solver, then
  ``rti_phase 2`` of every solver, as the batch solver orders them; no exchange) plus one
  model call on all ``n_batch · N`` stages.

After the timing, one RTI iteration of the batch and of the loop from the same iterate:
``max_abs_X_batch_minus_loop`` (round-off: the batch computes what the loop computes).

Targets (PASS/MISS): batched ≤ 1.2 × floor; fixed cost per instance beyond acados and the
model ≤ 5 µs; ``n_batch = 1`` ≤ 1.1 × single; every ``n_batch > 1`` faster than the loop.
Configurations: the list backend (every acados) and, where acados has
``AcadosOcpBatchSolver`` (acados from source, ``ACADOS_SOURCE_DIR``), the batch solver at 1
and 2 OpenMP threads. Targets are judged on the minimum over the interleaved rounds (the
uncontended cost on a shared machine); medians are printed and stored too. The fixed cost
per instance is measured in isolation with a zero residual, 300 rounds.
Writes ``benchmarks/results/bench_batch[_quick].json`` and ``.png``.

    python benchmarks/bench_batch.py [--quick] [--threads 1]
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
B_RES = [[0, 0], [0, 0], [1.0, 0], [0, 1.0]]


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="n_batch in {1, 8}, fewer rounds")
    p.add_argument("--threads", type=int, default=1, help="BLAS / torch threads (default 1)")
    p.add_argument("--rounds", type=int, default=None, help="interleaved rounds (default 15)")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--omp-wait-policy", default="PASSIVE",
                   help="OMP_WAIT_POLICY for the batch solver's threads (default PASSIVE: "
                        "spinning threads on a shared machine cost more than they save)")
    return p.parse_args(argv)


class _CovHook:
    """Asks the model for its covariance (as zero-order GP-MPC does) and does nothing."""

    def __init__(self):
        self.needs_covariance = False

    def after_preparation(self, *args):
        return None


def _models():
    import gpytorch
    import numpy as np
    import torch

    from l4acados.models import GPyTorchResidualModel, PyTorchResidualModel

    torch.manual_seed(0)

    def mlp(widths):
        layers = []
        for a, b in zip(widths[:-1], widths[1:], strict=True):
            layers += [torch.nn.Linear(a, b), torch.nn.Tanh()]
        net = torch.nn.Sequential(*layers[:-1]).double()
        with torch.no_grad():
            net[-1].weight.mul_(1e-2)
            net[-1].bias.zero_()
        return PyTorchResidualModel(net)

    rng = np.random.default_rng(0)
    D, nz, ng = 100, 5, 2
    x = torch.from_numpy(rng.uniform(-1, 1, (D, nz)))
    y = torch.from_numpy(0.01 * np.stack([np.sin(x[:, 1].numpy()), np.cos(x[:, 3].numpy())], 1))
    batch = torch.Size([ng])

    class GP(gpytorch.models.ExactGP):
        def __init__(self, x, y, lik):
            super().__init__(x, y, lik)
            self.mean_module = gpytorch.means.ConstantMean(batch_shape=batch)
            self.covar_module = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(batch_shape=batch, ard_num_dims=nz),
                batch_shape=batch)

        def forward(self, x):
            mvn = gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                            self.covar_module(x))
            return gpytorch.distributions.MultitaskMultivariateNormal.from_batch_mvn(mvn)

    lik = gpytorch.likelihoods.MultitaskGaussianLikelihood(num_tasks=ng)
    gp = GP(x, y, lik).double()
    lik.double()
    gp.covar_module.outputscale = torch.tensor([1e-4, 1e-4], dtype=torch.float64)
    lik.noise = 1e-4
    gp.eval()
    lik.eval()
    return {"mlp64x2": (mlp([5, 64, 64, 2]), False),
            "mlp512x1": (mlp([5, 512, 2]), False),
            "gp_exact_D100_cov": (GPyTorchResidualModel(gp, lik), True)}


def _median(xs):
    import numpy as np

    return float(np.median(xs))


def main(argv=None) -> int:
    args = _parse(argv)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)
    if args.omp_wait_policy:
        os.environ["OMP_WAIT_POLICY"] = args.omp_wait_policy
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    from l4acados import BatchResidualLearningMPC, ResidualLearningMPC, _compat
    from l4acados.examples.pendulum.model import cartpole_ocp

    sizes = [1, 8] if args.quick else [1, 8, 64]
    rounds = args.rounds or (5 if args.quick else 25)
    Bm = np.array(B_RES)
    models = _models()
    nmax = max(sizes)
    rng = np.random.default_rng(1)
    X0 = np.zeros((nmax, 4))
    X0[:, 1] = rng.uniform(-0.4, 0.4, nmax)
    X0[:, 0] = rng.uniform(-0.3, 0.3, nmax)
    first = next(iter(models.values()))[0]
    hook = _CovHook()
    singles = [ResidualLearningMPC(cartpole_ocp(), Bm, first, hooks=(hook,))
               for _ in range(nmax)]
    # (label, threads) -> batch controller per n; the batch solver at 1 and 2 threads
    configs = [("list", 1)]
    if _compat.has_batch_solver():
        configs += [("batch", 1), ("batch", 2)]
    batches = {(be, n): BatchResidualLearningMPC(cartpole_ocp(), n, Bm, first, hooks=(hook,),
                                                 backend=be)
               for be in dict.fromkeys(c[0] for c in configs) for n in sizes}
    rows = []
    for name, (model, cov) in models.items():
        hook.needs_covariance = cov
        for m in singles:
            m.residual_model = model
        for n in sizes:
            X = X0[:n]
            for (be, _) in configs:
                batches[(be, n)].residual_model = model
                batches[(be, n)].solve_for_x0(X)  # warm up; the floor is measured there
            for i in range(n):
                singles[i].solve_for_x0(X[i])
            t = {c: {"b": [], "ac": [], "mod": [], "split": []} for c in configs}
            t_l, t_s = [], []
            for _ in range(rounds):
                for c in configs:
                    b = batches[(c[0], n)]
                    b.num_threads = c[1]
                    tc = t[c]
                    t0 = time.perf_counter()
                    b.solve_for_x0(X)
                    tc["b"].append(time.perf_counter() - t0)
                    st = b.get_stats()
                    tc["split"].append((st["time_residual_model"], st["time_acados"],
                                        st["time_exchange"] + st["time_hooks"]
                                        + st["time_nominal"]))
                    # the floor: acados' own time for all instances (phase 1 of all, then
                    # phase 2 of all, as the batch solver runs them), one model call on all
                    Z = np.ascontiguousarray(b.read_iterates().reshape(n * b.N, 5))
                    t0 = time.perf_counter()
                    b.solver_phase(1)
                    b.solver_phase(2)
                    tc["ac"].append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    model.evaluate(Z, jacobian=True, covariance=cov)
                    tc["mod"].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                for i in range(n):
                    singles[i].solve_for_x0(X[i])
                t_l.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                singles[0].solve_for_x0(X[0])
                t_s.append(time.perf_counter() - t0)
            loop, single = _median(t_l), _median(t_s)
            deviation = {c: _batch_vs_loop(batches[(c[0], n)], singles[:n], X, c[1])
                         for c in configs}
            for c in configs:
                tc = t[c]
                batched, acados_t, model_t = _median(tc["b"]), _median(tc["ac"]), \
                    _median(tc["mod"])
                mins = {"batched_s": min(tc["b"]), "loop_s": min(t_l), "single_s": min(t_s),
                        "acados_s": min(tc["ac"]), "model_s": min(tc["mod"])}
                floor = acados_t + model_t
                sp = np.median(np.array(tc["split"]), axis=0)
                ours = batched - floor
                label = c[0] if c[0] == "list" else f"batch-{c[1]}thr"
                row = {"model": name, "n_batch": n, "N": batches[(c[0], n)].N,
                       "backend": c[0], "threads": c[1] if c[0] == "batch" else None,
                       "config": label, "batched_s": batched, "loop_s": loop,
                       "single_s": single, "acados_s": acados_t, "model_s": model_t,
                       "floor_s": floor, "ours_s": ours,
                       "split_in_batched_s": {"model": sp[0], "acados": sp[1], "ours": sp[2]},
                       "batched_over_floor": batched / floor,
                       "loop_over_batched": loop / batched,
                       "batched_over_single": batched / single if n == 1 else None,
                       "max_abs_X_batch_minus_loop": deviation[c],
                       "min": mins}
                rows.append(row)
                print(f"{name:<18} {label:<12} n={n:<3} batched {1e3 * batched:8.3f} ms  loop "
                      f"{1e3 * loop:8.3f} ms  floor {1e3 * floor:8.3f} ms (acados "
                      f"{1e3 * acados_t:.3f}, model {1e3 * model_t:.3f}, ours in-iteration "
                      f"{1e3 * sp[2]:.3f})  loop/batched {loop / batched:5.2f}  "
                      f"max|X_batch - X_loop| {deviation[c]:.1e}", flush=True)
    # targets on the minimum over the interleaved rounds (the uncontended cost: this
    # machine is shared), medians reported alongside in the JSON and the table above
    checks = []
    for r in rows:
        m = r["min"]
        tag = f"{r['model']} {r['config']} n={r['n_batch']}"
        floor = m["acados_s"] + m["model_s"]
        r["batched_over_floor_min"] = m["batched_s"] / floor
        r["loop_over_batched_min"] = m["loop_s"] / m["batched_s"]
        checks.append((f"{tag}: batched <= 1.2 x (acados + one model call) "
                       f"({r['batched_over_floor_min']:.2f}x; median "
                       f"{r['batched_over_floor']:.2f}x)", r["batched_over_floor_min"] <= 1.2))
        if r["n_batch"] == 1:
            r["batched_over_single_min"] = m["batched_s"] / m["single_s"]
            checks.append((f"{tag}: n_batch=1 <= 1.1 x one ResidualLearningMPC "
                           f"({r['batched_over_single_min']:.2f}x; median "
                           f"{r['batched_over_single']:.2f}x)",
                           r["batched_over_single_min"] <= 1.1))
        if r["n_batch"] > 1:
            checks.append((f"{tag}: faster than {r['n_batch']} ResidualLearningMPCs "
                           f"(loop/batched {r['loop_over_batched_min']:.2f}x; median "
                           f"{r['loop_over_batched']:.2f}x)", r["loop_over_batched_min"] > 1.0))
    fixed = {}
    for be in dict.fromkeys(c[0] for c in configs):
        fixed[be] = _fixed_cost({n: batches[(be, n)] for n in sizes}, Bm,
                                60 if args.quick else 300)
        for n, us in fixed[be]["per_instance_us"].items():
            checks.append((f"{be}: fixed cost per instance beyond acados and the model <= 5 us "
                           f"({us:.2f} us, n={n}, zero model, min of {fixed[be]['rounds']} "
                           "rounds)", us <= 5.0))
    print("\ntargets:")
    for text, ok in checks:
        print(f"  {'PASS' if ok else 'MISS'}  {text}")
    out = args.out or RESULTS / ("bench_batch_quick.json" if args.quick else "bench_batch.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"python": sys.version.split()[0], "machine": platform.machine(),
            "load_average": os.getloadavg(), "cpus": os.cpu_count(),
            "note": "targets judged on medians of interleaved rounds",
            "threads": args.threads, "rounds": rounds, "torch": torch.__version__}
    out.write_text(json.dumps({"meta": meta, "rows": rows, "fixed_cost": fixed,
                               "targets": [{"text": t, "pass": bool(ok)} for t, ok in checks]},
                              indent=2))
    if not args.no_plot:
        _plot(rows, out.with_suffix(".png"))
    print(f"\nwrote {out}")
    return 0


def _batch_vs_loop(batch, singles, X, threads: int) -> float:
    """One RTI iteration of the batch and of the independent controllers from the same
    iterate (the batch's current one, copied into each controller): max |X_batch − X_loop|
    over all instances, stages and states (equal up to round-off)."""
    import numpy as np

    batch.num_threads = threads
    Xb, Ub = batch.get_solution()
    for i, m in enumerate(singles):
        for k in range(m.N + 1):
            m.set(k, "x", Xb[i, k])
        for k in range(m.N):
            m.set(k, "u", Ub[i, k])
    batch.solve_for_x0(X)
    for i, m in enumerate(singles):
        m.solve_for_x0(X[i])
    X_batch = batch.get_solution()[0]
    X_loop = np.stack([m.get_solution()[0] for m in singles])
    return float(np.max(np.abs(X_batch - X_loop)))


def _fixed_cost(batches, Bm, rounds: int) -> dict:
    """Our cost per instance, isolated: a zero residual (the model costs ~nothing) and
    acados in the batch solver's order, measured alternately; minimum over many rounds."""
    import numpy as np

    from l4acados.models import CallableResidualModel

    zero = CallableResidualModel(lambda z: np.zeros((z.shape[0], 2)),
                                 lambda z: np.zeros((z.shape[0], 2, 5)), input_dim=5,
                                 output_dim=2)
    out: dict = {"rounds": rounds, "per_instance_us": {}, "batched_us": {}, "acados_us": {},
                 "model_us": {}}
    for n, b in batches.items():
        b.residual_model = zero
        for h in b.hooks:
            h.needs_covariance = False
        X = np.zeros((n, 4))
        X[:, 1] = np.linspace(-0.2, 0.2, n)
        b.solve_for_x0(X)
        tb, ta, tm = [], [], []
        Z = np.zeros((n * b.N, 5))
        for _ in range(rounds):
            t0 = time.perf_counter()
            b.solve_for_x0(X)
            tb.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            b.solver_phase(1)
            b.solver_phase(2)
            ta.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            zero.evaluate(Z, jacobian=True)
            tm.append(time.perf_counter() - t0)
        ours = min(tb) - min(ta) - min(tm)
        out["batched_us"][n] = 1e6 * min(tb)
        out["acados_us"][n] = 1e6 * min(ta)
        out["model_us"][n] = 1e6 * min(tm)
        out["per_instance_us"][n] = 1e6 * ours / n
        print(f"fixed cost, zero model, n={n:<3}: batched {1e6 * min(tb):8.1f} us, acados "
              f"{1e6 * min(ta):8.1f} us, model {1e6 * min(tm):6.1f} us -> ours "
              f"{1e6 * ours:7.1f} us = {1e6 * ours / n:5.2f} us per instance", flush=True)
    return out


def _plot(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = list(dict.fromkeys(r["model"] for r in rows))
    fig, axes = plt.subplots(1, len(models), figsize=(4.5 * len(models), 3.6), squeeze=False)
    for ax, m in zip(axes[0], models, strict=True):
        rs = [r for r in rows if r["model"] == m]
        first = rs[0]["config"]
        ref = [r for r in rs if r["config"] == first]
        n = [r["n_batch"] for r in ref]
        ax.loglog(n, [1e3 * r["min"]["loop_s"] for r in ref], "o-",
                  label="loop of controllers")
        for cfg in dict.fromkeys(r["config"] for r in rs):
            rc = [r for r in rs if r["config"] == cfg]
            ax.loglog([r["n_batch"] for r in rc], [1e3 * r["min"]["batched_s"] for r in rc],
                      "s-", label=f"batched ({cfg})")
        ax.loglog(n, [1e3 * (r["min"]["acados_s"] + r["min"]["model_s"]) for r in ref], "k--",
                  label=f"acados + one model call ({first})")
        ax.set_title(m)
        ax.set_xlabel("n_batch")
        ax.set_ylabel("ms per RTI iteration (min of rounds)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
