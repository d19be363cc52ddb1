r"""Figures of the racing study (PNG, matplotlib's Agg backend).

- :func:`plot_trajectories` (paper, Fig. 5): the track with the closed-loop trajectories,
  coloured by speed :math:`\sqrt{v_x^2 + v_y^2}`, one panel per row;
- :func:`plot_distance` (Fig. 4): signed distance to the centerline :math:`e^c` over the
  progress, with the zones of the soft constraint (green, :math:`|e^c| \le r`), the
  safety margin (yellow, :math:`r < |e^c| \le w/2`) and beyond the track limit (red);
- :func:`plot_tube`: one step's predicted trajectory with its confidence tube, the
  predicted lateral position :math:`\pm\gamma\sigma_k`, :math:`\sigma_k^2 = n_k^\top
  \Sigma^{XY}_k n_k` with :math:`n_k` the track normal at :math:`\theta_k`;
- :func:`plot_calibration`: histograms of the one-step z-scores
  :math:`(y - \mu)/\sigma` per GP row (rows) and output (columns) against the density
  of :math:`\mathcal N(0, 1)`, with the coverage of the central 95 % interval (also used
  by the lane-change study).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from l4acados.examples.race_car.closed_loop import ClosedLoopResult
from l4acados.examples.race_car.controller import MPCCConfig
from l4acados.examples.race_car.track import Track

__all__ = ["plot_calibration", "plot_distance", "plot_trajectories", "plot_tube"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _track(ax, track: Track) -> None:
    c, left, right = track.boundaries()
    ax.plot(c[:, 0], c[:, 1], color="0.6", lw=0.6, ls="--")
    ax.plot(left[:, 0], left[:, 1], color="k", lw=1.0)
    ax.plot(right[:, 0], right[:, 1], color="k", lw=1.0)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_trajectories(results: Mapping[str, ClosedLoopResult], track: Track,
                      path: Path) -> Path:
    """Fig. 5: closed-loop trajectories coloured by speed, one panel per result."""
    plt = _pyplot()
    n = len(results)
    cols = min(n, 3)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols + 0.8, 2.6 * rows), squeeze=False,
                             layout="constrained")
    vmax = max(float(np.max(np.hypot(r.X[:, 3], r.X[:, 4]))) for r in results.values())
    sc = None
    for ax, (key, res) in zip(axes.flat, results.items(), strict=False):
        _track(ax, track)
        speed = np.hypot(res.X[:, 3], res.X[:, 4])
        sc = ax.scatter(res.X[:, 0], res.X[:, 1], c=speed, s=2, cmap="viridis", vmin=0.0,
                        vmax=vmax)
        crashed = np.abs(res.dist) > 0.5 * track.width
        if np.any(crashed):
            ax.scatter(res.X[crashed, 0], res.X[crashed, 1], s=8, marker="x", color="r")
        ax.set_title(f"{key}: {res.laps:.1f} laps" + (" (crashed)" if res.crashed else ""),
                     fontsize=9)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    if sc is not None:
        fig.colorbar(sc, ax=axes.ravel().tolist(), shrink=0.9, label="speed [m/s]")
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_distance(results: Mapping[str, ClosedLoopResult], track: Track, cfg: MPCCConfig,
                  path: Path) -> Path:
    """Fig. 4: distance to the centerline over the progress (laps), with the zones."""
    plt = _pyplot()
    groups = [[k for k in results if not k.startswith(("zo-", "cautious"))],
              [k for k in results if k.startswith(("zo-", "cautious"))]]
    groups = [g for g in groups if g]
    fig, axes = plt.subplots(len(groups), 1, figsize=(10, 3.0 * len(groups)), squeeze=False,
                             sharex=True)
    r, w2 = cfg.track_bound(track), 0.5 * track.width
    lim = 1.6 * w2
    for ax, keys in zip(axes[:, 0], groups, strict=True):
        ax.axhspan(-r, r, color="tab:green", alpha=0.12, lw=0)
        for s in (-1, 1):
            ax.axhspan(s * r, s * w2, color="gold", alpha=0.25, lw=0)
            ax.axhspan(s * w2, s * lim, color="tab:red", alpha=0.15, lw=0)
        for y in (-w2, -r, r, w2):
            ax.axhline(y, color="0.4", lw=0.6, ls="--")
        for k in keys:
            res = results[k]
            laps = (res.X[:, 8] - res.X[0, 8]) / track.length
            ax.plot(laps, res.dist, lw=0.8, label=k)
        ax.set_ylim(-lim, lim)
        ax.set_ylabel("distance to centerline $e^c$ [m]")
        ax.legend(loc="upper right", fontsize=8, ncol=3)
    axes[-1, 0].set_xlabel("progress [laps]")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_tube(res: ClosedLoopResult, track: Track, cfg: MPCCConfig, probability: float,
              path: Path, *, title: str = "") -> Path:
    """The predicted trajectory of one step with its confidence tube ``±γσ``."""
    from scipy.stats import norm

    snap = res.snapshot
    if snap is None or "covariances" not in snap:
        raise ValueError("plot_tube: expected a result with a snapshot holding covariances")
    plt = _pyplot()
    X, S = snap["X"], snap["covariances"]
    gamma = float(norm.ppf(probability))
    phi = track.tangent_angle(X[:, 8])
    nrm = np.column_stack([-np.sin(phi), np.cos(phi)])
    sig = np.sqrt(np.maximum(np.einsum("ki,kij,kj->k", nrm, S[:, :2, :2], nrm), 0.0))
    upper = X[:, :2] + gamma * sig[:, None] * nrm
    lower = X[:, :2] - gamma * sig[:, None] * nrm
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    _track(ax[0], track)
    poly = np.vstack([upper, lower[::-1]])
    ax[0].fill(poly[:, 0], poly[:, 1], color="tab:orange", alpha=0.35,
               label=f"±γσ tube (p = {probability})")
    ax[0].plot(X[:, 0], X[:, 1], "o-", ms=2, color="tab:blue", label="prediction")
    pad = 0.4
    ax[0].set_xlim(X[:, 0].min() - pad, X[:, 0].max() + pad)
    ax[0].set_ylim(X[:, 1].min() - pad, X[:, 1].max() + pad)
    ax[0].legend(fontsize=8, loc="best")
    ax[0].set_title(f"{title} step {snap['step']}", fontsize=9)
    ec, _ = track.errors(X[:, :2], X[:, 8])
    k = np.arange(len(X))
    r = cfg.track_bound(track)
    ax[1].fill_between(k, ec - gamma * sig, ec + gamma * sig, color="tab:orange", alpha=0.35)
    ax[1].plot(k, ec, "o-", ms=2, label="predicted $e^c$")
    b = np.nan_to_num(np.append(snap["backoffs"][:-1], snap.get("backoff_e", np.nan)))
    ax[1].plot(k, r - b, color="tab:green", lw=1, label="tightened bound $r - β_k$")
    ax[1].plot(k, -r + b, color="tab:green", lw=1)
    for y in (-0.5 * track.width, 0.5 * track.width):
        ax[1].axhline(y, color="tab:red", lw=0.8, ls="--")
    ax[1].set_xlabel("prediction stage k")
    ax[1].set_ylabel("[m]")
    ax[1].set_ylim(-track.width, track.width)
    ax[1].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_calibration(z: Mapping[str, np.ndarray], outputs: tuple[str, ...], path: Path, *,
                     notes: Mapping[str, str] | None = None) -> Path:
    """``z[row]: (n, len(outputs))`` z-scores: one panel per row and output, the
    histogram (density) over ``[-6, 6]`` (the share beyond in the legend) against the
    standard normal density; ``notes[row]`` is added to the row's title (e.g. why a run
    stopped early)."""
    from scipy.stats import norm

    plt = _pyplot()
    rows = list(z)
    nr, nc = max(len(rows), 1), len(outputs)
    fig, axes = plt.subplots(nr, nc, figsize=(3.4 * nc, 2.4 * nr + 0.4), squeeze=False)
    grid = np.linspace(-6, 6, 241)
    for i, key in enumerate(rows):
        zz = np.atleast_2d(np.asarray(z[key], dtype=float))
        for j, name in enumerate(outputs):
            ax = axes[i, j]
            col = zz[:, j][np.isfinite(zz[:, j])] if zz.size else np.zeros(0)
            if col.size:
                ax.hist(np.clip(col, -6, 6), bins=48, range=(-6, 6), density=True,
                        color="tab:blue", alpha=0.6,
                        label=f"z: cov. 95 % {100 * np.mean(np.abs(col) <= 1.96):.1f} %, "
                              f"|z| > 6: {100 * np.mean(np.abs(col) > 6):.1f} %")
            ax.plot(grid, norm.pdf(grid), color="k", lw=1.2, label="N(0, 1)")
            for q in (-1.96, 1.96):
                ax.axvline(q, color="0.5", ls=":", lw=0.8)
            title = f"{key}: {name}"
            if notes and notes.get(key):
                title += f"\n({notes[key]})"
            ax.set_title(title, fontsize=8)
            ax.set_xlim(-6, 6)
            ax.legend(fontsize=6, loc="upper left")
            if i == nr - 1:
                ax.set_xlabel("z = (y - μ) / σ")
    fig.suptitle("One-step calibration along the closed loop (dotted: ±1.96)", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
