"""Outputs of the NN benchmark: ``results.json``, ``table.md`` and ``fig2.png``.

The figure mirrors the paper's Fig. 2: one column per thread configuration; top row the
time per RTI iteration [ms] (the benchmark's statistic, median by default) over ``N``
(log-log), one colour per ``#layers``, one marker/line style per tool; bottom row the
speedup of ``ours-embedded`` over L4CasADi (solid), the paper's original code (dashed) and
its ctypes replica (dotted), with the line ``speedup = 1``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = ["markdown_table", "plot_figure", "write_outputs"]

_STYLE = {"l4casadi": ("o", "-"), "original-paper": ("P", ":"),
          "original-replica": ("s", ":"), "ours-embedded": ("^", "-"),
          "ours-external": ("v", "--"), "ours-vmap": ("D", "-."), "ours-eager": ("x", "-.")}
_PEERS = ("l4casadi", "original-paper", "original-replica")


def _stat(result: dict[str, Any]) -> str:
    return result["meta"].get("statistic_key", "mean_ms")


def markdown_table(result: dict[str, Any]) -> str:
    """Per configuration: ms per iteration of every tool (the chosen statistic), the floor,
    speedups."""
    recs = result["records"]
    fkey = "floor_" + _stat(result)
    floor = {(f["config"], f["N"], f["L"]): f.get(fkey, f["floor_ms"]) for f in result["floors"]
             if f["tool"] == "ours-embedded"}
    tools = [t for t in _STYLE if any(r["tool"] == t for r in recs)]
    ours = [t for t in tools if t.startswith("ours-")]
    pairs = [(o, other) for o in ours for other in _PEERS if other in tools]
    key = _stat(result)
    t = {(r["config"], r["tool"], r["N"], r["L"]): r[key] for r in recs}
    lines: list[str] = []
    for cfg in result["meta"]["configs"]:
        pts = sorted({(r["L"], r["N"]) for r in recs if r["config"] == cfg})
        if not pts:
            continue
        lines += [f"### {cfg} ({key.split('_')[0]} ms per RTI iteration, "
                  f"{result['meta']['steps']} steps)", ""]
        head = ["L", "N", *tools, "floor (emb.)",
                *[f"{o[5:]} vs {'L4CasADi' if b == 'l4casadi' else b}" for o, b in pairs]]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        for L, N in pts:
            row = [str(L), str(N)]
            row += [f"{t[(cfg, tool, N, L)]:.3f}" if (cfg, tool, N, L) in t else "–"
                    for tool in tools]
            row.append(f"{floor[(cfg, N, L)]:.3f}" if (cfg, N, L) in floor else "–")
            for o, other in pairs:
                a, b = (cfg, other, N, L), (cfg, o, N, L)
                row.append(f"{t[a] / t[b]:.2f}x" if a in t and b in t else "–")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def _targets_text(result: dict[str, Any]) -> str:
    from .targets import Target, format_targets

    out = []
    for cfg, items in result["targets"].items():
        tg = [Target(d["name"], d["required"], d["achieved"], d["kind"]) for d in items]
        note = " (the paper's targets)" if cfg == "CPU-T1" else " (informative)"
        out += [f"targets, {cfg}{note}:", format_targets(tg), ""]
    return "\n".join(out)


def plot_figure(result: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = result["records"]
    configs = [c for c in result["meta"]["configs"] if any(r["config"] == c for r in recs)]
    layers = sorted({r["L"] for r in recs})
    # one colour per tool (the speedup over a peer takes the peer's colour), one line
    # width per depth L: distinguishable with any number of depths, one included
    colors = {t: plt.cm.tab10(i) for i, t in enumerate(_STYLE)}
    widths = {L: 1.2 + 1.3 * i for i, L in enumerate(layers)}
    ncol = max(1, len(configs))
    fig, axes = plt.subplots(2, ncol, figsize=(4.8 * ncol + 3.6, 8.0), squeeze=False,
                             sharex=True)
    for j, cfg in enumerate(configs):
        top, bot = axes[0, j], axes[1, j]
        for tool, (marker, ls) in _STYLE.items():
            for L in layers:
                pts = sorted((r["N"], r[_stat(result)]) for r in recs
                             if r["config"] == cfg and r["tool"] == tool and r["L"] == L)
                if pts:
                    top.plot(*zip(*pts, strict=True), marker=marker, ls=ls, color=colors[tool],
                             lw=widths[L], ms=5, label=f"{tool}, L={L}")
        for peer, ls in (("l4casadi", "-"), ("original-paper", "--"), ("original-replica", ":")):
            for L in layers:
                pts = sorted((s["N"], s["speedup"]) for s in result["speedups"]
                             if s["config"] == cfg and s["L"] == L and s["over"] == peer
                             and s["ours"] == "ours-embedded")
                if pts:
                    bot.plot(*zip(*pts, strict=True), ls=ls, marker=_STYLE[peer][0], ms=5,
                             lw=widths[L], color=colors[peer], label=f"vs {peer}, L={L}")
        bot.axhline(1.0, color="k", lw=0.8)
        top.set(xscale="log", yscale="log", title=cfg)
        bot.set(xscale="log", yscale="log", xlabel="horizon N")
        top.grid(True, which="both", alpha=0.3)
        bot.grid(True, which="both", alpha=0.3)
        if j == 0:
            top.set_ylabel("time per RTI iteration [ms]")
            bot.set_ylabel("speedup of ours-embedded (> 1: faster)")
    axes[0, -1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                       title="tool, hidden layers L", title_fontsize=8)
    axes[1, -1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                       title="ours-embedded vs", title_fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def write_outputs(result: dict[str, Any], out_dir: Path) -> tuple[list[Path], str]:
    """Write JSON, markdown and PNG into ``out_dir``; return the paths and the text shown."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    table = markdown_table(result)
    targets = _targets_text(result)
    js = out_dir / "results.json"
    js.write_text(json.dumps(result, indent=1))
    md = out_dir / "table.md"
    md.write_text(f"# NN residual benchmark (paper Fig. 2)\n\n{table}\n```\n{targets}```\n")
    png = plot_figure(result, out_dir / "fig2.png")
    return [js, md, png], f"{table}\n{targets}"
