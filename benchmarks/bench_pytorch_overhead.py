r"""What :meth:`PyTorchResidualModel.evaluate` costs beyond the torch arithmetic.

``python benchmarks/bench_pytorch_overhead.py [--layers 1 20] [--batch 1 10 30 100] [--no-plot]``

Network: the NN benchmark's MLP (:func:`~l4acados.examples.nn_benchmark.problem.ZeroMLP`,
512 tanh neurons per hidden layer, random weights here) on the features ``x = z[:, :2]`` of
``z = (x, u)``, ``(N, 3) -> (N, 1)``, one torch thread. Timed side by side, interleaved call
by call (medians over ``--repeats`` rounds), per call:

- ``raw``: the torch work written by hand, eager: one forward pass over the batch and one
  batch-wide backward pass (``torch.autograd.grad``) on the float32 features, no checks,
  no conversions (the issue's "raw torch forward + backward");
- ``graph``: the traced value-and-Jacobian graph of the compiled path called directly;
- ``evaluate``: ``PyTorchResidualModel.evaluate(z)`` (compiled path: input checks,
  ``z`` -> tensor, graph, views, finiteness check);
- ``eager``: the same with ``compile="eager"``.

Each timed call's result (value and Jacobian) is compared with the module's own, computed
row by row with ``torch.autograd.functional.jacobian`` (``check`` in the JSON: largest
deviations relative to the largest entry). Overhead of ``evaluate`` = ``evaluate - raw``
(target <= 30 µs, issue 12) and, stricter, ``evaluate - graph`` (everything that is not the
graph's own work). Writes
``overhead.json`` and ``overhead.png`` (the four calls' times and the two overheads per
batch size against the target; ``--no-plot``: no PNG) into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

OVERHEAD_TARGET_US = 30.0


def _raw(net, f32):
    """Forward + one batch-wide backward pass, eager, nothing else."""
    import torch

    with torch.enable_grad():
        f = f32.detach().requires_grad_(True)
        y = net(f)
        (g,) = torch.autograd.grad(y[:, 0].sum(), f)
    return y.detach(), g


def _reference(net, z):
    """The module's own value ``(N, 1)`` and Jacobian w.r.t. ``z`` ``(N, 1, 3)``, row by row
    with ``torch.autograd.functional.jacobian`` (independent of the timed paths)."""
    import torch

    f = torch.from_numpy(z[:, :2].astype(np.float32))
    with torch.no_grad():
        value = net(f).double().numpy()
    jac = np.zeros((z.shape[0], 1, z.shape[1]))
    for i in range(z.shape[0]):
        Ji = torch.autograd.functional.jacobian(lambda r: net(r[None])[0], f[i])
        jac[i, :, :2] = Ji.double().numpy()
    return value, jac


def _check(net, z, calls) -> dict:
    """Largest deviation of each timed call's result from :func:`_reference`, relative to
    the largest entry of the reference (float32 network: agreement to ~1e-7)."""
    value, jac = _reference(net, z)
    out = {}
    for k, fn in calls.items():
        if k == "graph":  # the compiled graph's raw output; ``evaluate`` wraps it
            continue
        res = fn()
        if k == "raw":
            v, g = (t.double().numpy() for t in res)
            J = np.zeros_like(jac)
            J[:, 0, :2] = g
        else:
            v, J = res.value, res.jacobian
        out[k] = {"value": float(np.max(np.abs(v - value)) / np.max(np.abs(value))),
                  "jacobian": float(np.max(np.abs(J - jac)) / np.max(np.abs(jac)))}
    return out


def run(layers, batches, repeats: int) -> list[dict]:
    import torch

    from l4acados.examples.nn_benchmark.problem import ZeroMLP
    from l4acados.models.features import FeatureSelector
    from l4acados.models.pytorch import PyTorchResidualModel

    torch.set_num_threads(1)
    rows = []
    for L in layers:
        net = ZeroMLP(L)
        gen = torch.Generator().manual_seed(0)
        with torch.no_grad():
            for p in net.parameters():
                p.copy_(0.05 * torch.randn(p.shape, generator=gen))
        sel = FeatureSelector(np.array([0, 1]), nz=3)
        compiled = PyTorchResidualModel(net, feature_selector=sel)
        eager = PyTorchResidualModel(net, feature_selector=sel, compile="eager")
        for N in batches:
            z = np.random.default_rng(N).standard_normal((N, 3))
            f32 = torch.from_numpy(z[:, :2].astype(np.float32))
            compiled.evaluate(z)
            if not compiled.compiled:
                raise RuntimeError(f"not compiled: {compiled.compile_fallback_reason}")
            graph, args, zt = compiled._graphs[N], compiled._graph_args, torch.from_numpy(z)

            calls = {"raw": partial(_raw, net, f32), "graph": partial(graph, zt, *args),
                     "evaluate": partial(compiled.evaluate, z),
                     "eager": partial(eager.evaluate, z)}
            times = {k: np.empty(repeats) for k in calls}
            clock = time.perf_counter
            for _ in range(5):
                for fn in calls.values():
                    fn()
            for i in range(repeats):
                for k, fn in calls.items():
                    t0 = clock()
                    fn()
                    times[k][i] = clock() - t0
            med = {k: 1e6 * float(np.median(v)) for k, v in times.items()}
            rows.append({"L": L, "N": N, **{f"{k}_us": v for k, v in med.items()},
                         "overhead_vs_raw_us": med["evaluate"] - med["raw"],
                         "overhead_vs_graph_us": med["evaluate"] - med["graph"],
                         "check": _check(net, z, calls)})
    return rows


def format_rows(rows: list[dict]) -> str:
    lines = ["| L | N | raw µs | graph µs | evaluate µs | eager µs | evaluate − raw µs | "
             "evaluate − graph µs |", "|" + "---|" * 8]
    for r in rows:
        lines.append(f"| {r['L']} | {r['N']} | {r['raw_us']:.1f} | {r['graph_us']:.1f} | "
                     f"{r['evaluate_us']:.1f} | {r['eager_us']:.1f} | "
                     f"{r['overhead_vs_raw_us']:.1f} | {r['overhead_vs_graph_us']:.1f} |")
    lines.append("")
    for r in rows:
        for what, v in (("evaluate - raw", r["overhead_vs_raw_us"]),
                        ("evaluate - graph", r["overhead_vs_graph_us"])):
            verdict = "PASS" if v <= OVERHEAD_TARGET_US else "MISS"
            lines.append(f"[{verdict}] {what}, L={r['L']}, N={r['N']}: {v:.1f} µs (target "
                         f"<= {OVERHEAD_TARGET_US:.0f} µs)")
    return "\n".join(lines)


def _plot(rows: list[dict], path: Path) -> None:
    """Per network depth over the batch size: the four timed calls, and the overhead of
    ``evaluate`` (over the raw torch work and over the graph) against its target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.5))
    for j, L in enumerate(dict.fromkeys(r["L"] for r in rows)):
        sel = sorted((r for r in rows if r["L"] == L), key=lambda r: r["N"])
        Ns = [r["N"] for r in sel]
        for k, mk in (("raw", "o"), ("graph", "^"), ("evaluate", "s"), ("eager", "x")):
            ax0.plot(Ns, [r[f"{k}_us"] for r in sel], f"{mk}-", color=f"C{j}",
                     alpha=1.0 if k == "evaluate" else 0.6, label=f"{k}, L={L}")
        for k, mk, what in (("overhead_vs_raw_us", "o-", "evaluate − raw"),
                            ("overhead_vs_graph_us", "s--", "evaluate − graph")):
            ax1.plot(Ns, [r[k] for r in sel], mk, color=f"C{j}", label=f"{what}, L={L}")
    ax1.axhline(OVERHEAD_TARGET_US, color="k", ls=":", lw=1,
                label=f"target ≤ {OVERHEAD_TARGET_US:.0f} µs")
    ax0.set(xscale="log", yscale="log", xlabel="batch size N [stages]",
            ylabel="time per call [µs] (median)", title="value + Jacobian per call")
    ax1.set_yscale("symlog", linthresh=10.0)  # differences of noisy medians: either sign
    ax1.set(xscale="log", xlabel="batch size N [stages]",
            ylabel="overhead per call [µs] (symlog)",
            title="overhead of PyTorchResidualModel.evaluate")
    Ns = sorted({r["N"] for r in rows})
    for ax in (ax0, ax1):
        ax.set_xticks(Ns, [str(n) for n in Ns])
        ax.set_xticks([], minor=True)
    ax0.legend(fontsize=7, ncol=2)
    ax1.legend(fontsize=7)
    fig.suptitle("PyTorchResidualModel: MLP of L hidden layers (512 tanh), one torch thread",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--layers", type=int, nargs="+", default=[1, 20])
    p.add_argument("--batch", "-N", type=int, nargs="+", default=[1, 10, 30, 100])
    p.add_argument("--repeats", type=int, default=300)
    p.add_argument("--out", type=Path, default=Path("outputs") / "bench_pytorch_overhead")
    p.add_argument("--no-plot", action="store_true", help="write no PNG")
    args = p.parse_args(argv)
    rows = run(args.layers, args.batch, args.repeats)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "overhead.json"
    path.write_text(json.dumps({"rows": rows, "target_us": OVERHEAD_TARGET_US,
                                "repeats": args.repeats,
                                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}, indent=1))
    print(format_rows(rows))
    print(f"wrote {path}")
    if not args.no_plot:
        _plot(rows, path.with_suffix(".png"))
        print(f"wrote {path.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
