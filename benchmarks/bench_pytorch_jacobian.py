"""Time one value + Jacobian call of PyTorchResidualModel: eager modes (batch-wide reverse,
vmap(jacrev), vmap(jacfwd)) and the compiled (traced) path.

MLP with ``--width`` neurons per hidden layer (tanh), ``--layers`` hidden layers,
input 3, output 2, batches of N stages; torch runs on ``--threads`` threads. Each
configuration is timed over ``--repeats`` calls after ``--warmup`` calls; the table
shows the median and the best time per call. Results go to
``benchmarks/results/bench_pytorch_jacobian-<time>.json`` and the figure (per depth, the
modes' median and best time per call over the batch size) to the ``.png`` of the same
name (``--out`` elsewhere, ``--no-plot`` none; ``benchmarks/results`` is git-ignored).

    python benchmarks/bench_pytorch_jacobian.py            # layers 1,10,20 x N 10,30,100
    python benchmarks/bench_pytorch_jacobian.py --quick    # a few seconds
    python benchmarks/bench_pytorch_jacobian.py --quick --out DIR --no-plot
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from l4acados.models.pytorch import PyTorchResidualModel

NX_IN, NG_OUT = 3, 2


def make_mlp(layers: int, width: int, dtype: torch.dtype) -> torch.nn.Module:
    sizes = [NX_IN] + [width] * layers + [NG_OUT]
    mods: list[torch.nn.Module] = []
    for i in range(len(sizes) - 1):
        mods += [torch.nn.Linear(sizes[i], sizes[i + 1]), torch.nn.Tanh()]
    return torch.nn.Sequential(*mods[:-1]).to(dtype).eval()


def time_calls(model: PyTorchResidualModel, z: np.ndarray, warmup: int,
               repeats: int) -> list[float]:
    for _ in range(warmup):
        model.value_and_jacobian(z)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        model.value_and_jacobian(z)
        times.append(time.perf_counter() - t0)
    return times


def _plot(rows: list[dict], meta: dict, path: Path) -> None:
    """One panel per depth: median (line) and best (open marker) time per call of each mode
    over the batch size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    depths = list(dict.fromkeys(r["layers"] for r in rows))
    fig, axes = plt.subplots(1, len(depths), figsize=(4.5 * len(depths) + 1, 4.2),
                             squeeze=False, sharey=True)
    for ax, layers in zip(axes[0], depths, strict=True):
        for j, mode in enumerate(dict.fromkeys(r["mode"] for r in rows)):
            sel = sorted((r for r in rows if r["layers"] == layers and r["mode"] == mode),
                         key=lambda r: r["N"])
            Ns = [r["N"] for r in sel]
            ax.plot(Ns, [1e3 * r["median_s"] for r in sel], "o-", color=f"C{j}",
                    label=f"{mode} (median)")
            ax.plot(Ns, [1e3 * r["best_s"] for r in sel], "o", mfc="none", color=f"C{j}",
                    label=f"{mode} (best)")
        ax.set(xscale="log", yscale="log", xlabel="batch size N [stages]",
               title=f"{layers} hidden layer(s) × {meta['width']}")
        Ns = sorted({r["N"] for r in rows})
        ax.set_xticks(Ns, [str(n) for n in Ns])
        ax.set_xticks([], minor=True)
    axes[0][0].set_ylabel("value + Jacobian per call [ms]")
    axes[0][0].legend(fontsize=7, ncol=2)
    fig.suptitle(f"PyTorchResidualModel Jacobian modes: torch {meta['torch']}, "
                 f"{meta['device']}, {meta['dtype']}, {meta['threads']} thread(s), "
                 f"{meta['repeats']} calls", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layers", type=int, nargs="+", default=[1, 10, 20])
    parser.add_argument("--batch", "-N", type=int, nargs="+", default=[10, 30, 100])
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--modes", nargs="+", choices=["batched", "rev", "fwd", "compiled"],
                        default=["batched", "rev", "fwd", "compiled"],
                        help="eager Jacobian modes, and 'compiled' (the traced graph, auto mode)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--quick", action="store_true",
                        help="layers 1 and 10, N 10 and 30, 5 repeats")
    parser.add_argument("--out", type=Path,
                        default=Path(__file__).resolve().parent / "results")
    parser.add_argument("--no-plot", action="store_true", help="write no PNG")
    args = parser.parse_args(argv)
    if args.quick:
        args.layers, args.batch, args.warmup, args.repeats = [1, 10], [10, 30], 1, 5

    torch.set_num_threads(args.threads)  # a benchmark script may set global state
    dtype = getattr(torch, args.dtype)
    rng = np.random.default_rng(0)
    rows = []
    header = f"{'layers':>6} {'N':>5} {'mode':>8} {'median ms':>10} {'best ms':>9}"
    print(f"torch {torch.__version__}, {args.device}, {args.dtype}, "
          f"{args.threads} thread(s), width {args.width}")
    print(header)
    print("-" * len(header))
    for layers in args.layers:
        torch.manual_seed(layers)
        mlp = make_mlp(layers, args.width, dtype).to(args.device)
        for n in args.batch:
            z = rng.standard_normal((n, NX_IN))
            for mode in args.modes:
                model = (PyTorchResidualModel(mlp) if mode == "compiled" else
                         PyTorchResidualModel(mlp, jacobian=mode, compile="eager"))
                times = time_calls(model, z, args.warmup, args.repeats)
                med, best = statistics.median(times), min(times)
                rows.append({"layers": layers, "N": n, "mode": mode, "median_s": med,
                             "best_s": best, "times_s": times})
                print(f"{layers:>6} {n:>5} {mode:>8} {1e3 * med:>10.3f} {1e3 * best:>9.3f}")

    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"bench_pytorch_jacobian-{time.strftime('%Y%m%d-%H%M%S')}.json"
    meta = {"torch": torch.__version__, "device": args.device, "dtype": args.dtype,
            "threads": args.threads, "width": args.width, "input": NX_IN,
            "output": NG_OUT, "warmup": args.warmup, "repeats": args.repeats,
            "machine": platform.platform(), "processor": platform.processor()}
    path.write_text(json.dumps({"meta": meta, "results": rows}, indent=2))
    print(f"wrote {path}")
    if not args.no_plot:
        _plot(rows, meta, path.with_suffix(".png"))
        print(f"wrote {path.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
