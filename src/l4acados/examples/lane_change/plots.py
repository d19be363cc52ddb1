"""Figures of the lane-change example (PNG, matplotlib Agg): the paper's Fig. 6 and signals."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from l4acados.examples.lane_change.closed_loop import ClosedLoopLog
from l4acados.examples.lane_change.course import IsoDoubleLaneChange
from l4acados.examples.lane_change.model import IX

__all__ = ["plot_lane_change", "plot_signals"]

_COLORS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _course_background(ax, course: IsoDoubleLaneChange, x_max: float) -> None:
    th = np.linspace(course.theta_range[0], x_max, 800)
    d = course.evaluate(th)
    ax.plot(th, d["y_left"], color="k", lw=1.5)
    ax.plot(th, d["y_right"], color="k", lw=1.5, label="lane edges (cones)")
    ax.plot(th, d["y_c"], color="k", ls="--", lw=0.8, label="reference path")
    ax.plot(th, d["y_c"] + d["b_left"] / np.cos(d["phi"]), color="0.5", ls=":", lw=1.0)
    ax.plot(th, d["y_c"] - d["b_right"] / np.cos(d["phi"]), color="0.5", ls=":", lw=1.0,
            label="CoG corridor (edges − w/2)")
    for s in course.section_starts:
        ax.axvline(s, color="0.85", lw=0.8, zorder=0)


def plot_lane_change(logs: Sequence[ClosedLoopLog], course: IsoDoubleLaneChange, path: Path, *,
                     gamma: float = 1.6448536269514722, bars_every: float = 1.0) -> Path:
    """Fig. 6, one panel per controller: path, boundaries, the closed-loop trajectory and,
    for controllers with covariances, the predicted positions every ``bars_every`` s with
    ±γσ bars of the predicted lateral position (the intervals the track constraint is
    tightened with; γ = Φ⁻¹(0.95) by default)."""
    plt = _pyplot()
    n = max(len(logs), 1)
    fig, axes = plt.subplots(n, 1, figsize=(11, 2.6 * n + 0.6), sharex=True, squeeze=False)
    x_max = course.length + 10.0
    _, _, y_hi = course.edges(np.array([course.section_starts[2]]))
    for ax, color, log in zip(axes[:, 0], _COLORS, logs, strict=False):
        _course_background(ax, course, x_max)
        ax.plot(log.X[:, IX["px"]], log.X[:, IX["py"]], color=color, lw=2.0, label=log.name)
        _mark_abort(ax, log, log.X[:, IX["py"]], color)
        if log.pos_cov is not None and log.X_pred.shape[0] == log.pos_cov.shape[0]:
            every = max(1, int(round(bars_every / (log.dt * _stride(log)))))
            for j in range(0, log.prediction_steps.size, every):
                Xp, P = log.X_pred[j], log.pos_cov[j]
                phi = course.evaluate(Xp[:, IX["theta"]])["phi"]
                normal = np.stack([-np.sin(phi), np.cos(phi)], axis=1)
                sd = np.sqrt(np.maximum(np.einsum("ki,kij,kj->k", normal, P, normal), 0.0))
                ax.plot(Xp[:, IX["px"]], Xp[:, IX["py"]], color=color, lw=0.6, alpha=0.6)
                ax.errorbar(Xp[1:, IX["px"]], Xp[1:, IX["py"]], yerr=gamma * sd[1:],
                            fmt="none", ecolor=color, elinewidth=0.7, alpha=0.7, capsize=1.5)
        ax.set_ylim(-1.5, float(np.max(y_hi)) + 1.5)
        ax.set_ylabel("y [m]")
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    axes[-1, 0].set_xlim(course.theta_range[0] + 5.0, x_max)
    axes[-1, 0].set_xlabel("x [m]")
    axes[0, 0].set_title("ISO 3888-1 double lane change at 30 km/h "
                         f"(bars: ±{gamma:.2f}σ of the predicted lateral position)")
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def _mark_abort(ax, log: ClosedLoopLog, y: np.ndarray, color: str) -> None:
    """A cross at the last state of a run that stopped early, with the note why."""
    note = log.abort_note()
    if note is None or log.X.shape[0] == 0:
        return
    px = float(log.X[-1, IX["px"]])
    ax.plot([px], [float(y[-1])], marker="X", ms=10, color=color, mec="k", ls="none",
            label=f"{log.name}: {note}")
    ax.annotate(note, (px, float(y[-1])), xytext=(6, -12), textcoords="offset points",
                fontsize=7, color=color)


def _stride(log: ClosedLoopLog) -> int:
    if log.prediction_steps.size < 2:
        return 1
    return max(1, int(np.median(np.diff(log.prediction_steps))))


def plot_signals(logs: Sequence[ClosedLoopLog], course: IsoDoubleLaneChange, path: Path) -> Path:
    """Lateral error, steering, speed and input rates over the course coordinate."""
    plt = _pyplot()
    fig, axes = plt.subplots(5, 1, figsize=(10, 11), sharex=True)
    for color, log in zip(_COLORS, logs, strict=False):
        px = log.X[:, IX["px"]]
        lat = course.lateral_errors(px, log.X[:, IX["py"]])
        axes[0].plot(px, lat["e_c"], color=color, label=log.name)
        _mark_abort(axes[0], log, lat["e_c"], color)
        axes[1].plot(px, log.X[:, IX["delta"]], color=color)
        axes[1].plot(px, log.X[:, IX["delta_des"]], color=color, ls=":", lw=0.8)
        axes[2].plot(px, log.X[:, IX["v"]], color=color)
        axes[3].plot(px, log.U[:, 1], color=color)
        axes[4].plot(px, log.U[:, 0], color=color)
    axes[0].set_ylabel("e_c [m]")
    axes[1].set_ylabel("δ (—), δ_des (⋯) [rad]")
    axes[2].set_ylabel("v [m/s]")
    axes[3].set_ylabel("δ̇_des [rad/s]")
    axes[4].set_ylabel("ȧ_x [m/s³]")
    axes[4].set_xlabel("x [m]")
    axes[0].legend(fontsize=8)
    for ax in axes:
        for s in course.section_starts:
            ax.axvline(s, color="0.85", lw=0.8, zorder=0)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
