r"""Learned keep-out constraint: zoGPMPC tightened by the GP's variance vs by the mean only.

A point mass goes from :math:`(-2, 0)` to :math:`(2, 0)` past a keep-out disc that is not
in the OCP (:mod:`.problem`). Per Monte-Carlo run, a GP learns the disc's signed distance
:math:`d(p)` from new noisy samples, and two zero-order GP-MPCs (SQP-RTI, ``N = 20``,
process noise :math:`W`, feedback :math:`K`, :math:`p = 0.95` per stage) drive the true,
noisy system with the same noise sequence:

- *mean only*: ``LearnedConstraint(gp, lower=0, soft=True, ..., tighten=False)``: the row
  :math:`\mu(p) \ge 0`, tightened by the propagated state covariance only,
  :math:`\beta = \gamma\sqrt{C \Sigma C^\top}` (``idx_lh_t = [0]``);
- *mean + GP variance*: ``tighten=True``:
  :math:`\beta = \gamma\sqrt{C \Sigma C^\top + \sigma^2(\hat p)}`, the GP's predictive
  variance at the plan from the same model call that gives the mean.

The row is soft with a large exact (L1) penalty, so that a plan whose first stages cannot
meet the tightened bound (:math:`x_1` is fixed by :math:`x_0`) still has a solution.

Measured: the violation rate of the true constraint :math:`d(p_t) \ge 0` per time step
across runs (its worst step, against :math:`1 - p`, the per-stage chance constraint), the
fraction of runs with any violation, the closed-loop cost
:math:`\sum_t \Delta t\,[(x_t - x_g)^\top Q (x_t - x_g) + u_t^\top R u_t]`, and the time per
step. Writes ``learned_constraint.{json,md,png}`` into ``--out``.

Run: ``l4acados learned-constraint [--quick] [--runs R] [--out DIR]``
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from l4acados.examples.learned_constraint.problem import (
    CENTER,
    DT,
    GOAL,
    NOISE_W,
    RADIUS,
    START,
    N,
    initial_guess,
    make_gp,
    point_mass_ocp,
    samples,
    stage_cost,
    true_distance,
)

__all__ = ["CONTROLLERS", "Settings", "main", "run", "table"]

CONTROLLERS = ("mean only", "mean + GP variance")
UPPER = 50.0  #: upper bound of the learned row (never active)
PENALTY_L1, PENALTY_L2 = 1e3, 1e2  #: slack penalties of the soft learned row
_A = np.block([[np.eye(2), DT * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
_B = np.vstack([0.5 * DT**2 * np.eye(2), DT * np.eye(2)])


@dataclass(frozen=True)
class Settings:
    """Monte-Carlo size and the chance-constraint level."""

    runs: int = 100
    steps: int = 45  #: closed-loop steps (4.5 s)
    samples: int = 30  #: noisy distance samples per run
    probability: float = 0.95
    seed: int = 0

    @classmethod
    def quick_mode(cls) -> Settings:
        return cls(runs=2, steps=12)


def build(tighten: bool, gp: Any, lik: Any, probability: float, cache_dir=None):
    """The zoGPMPC with the learned keep-out row (``tighten``: with the GP's variance)."""
    from l4acados import ZeroOrderGPMPC
    from l4acados.learned import LearnedConstraint
    from l4acados.models import FeatureSelector, GPyTorchResidualModel

    model = GPyTorchResidualModel(gp, lik, feature_selector=FeatureSelector([0, 1], nz=6))
    name = "learned_keepout_var" if tighten else "learned_keepout_mean"
    # soft (an exact L1 penalty): a plan whose first stages cannot satisfy the tightened
    # row (x_1 is fixed by x_0) stays solvable; a finite upper bound (no ±1e10 row)
    term = LearnedConstraint(model, lower=0.0, upper=UPPER, soft=True, zl=PENALTY_L1,
                             zu=PENALTY_L1, Zl=PENALTY_L2, Zu=PENALTY_L2, tighten=tighten)
    return ZeroOrderGPMPC(point_mass_ocp(name), terms=[term], probability=probability,
                          cache_dir=cache_dir)


def closed_loop(mpc: Any, noise: np.ndarray) -> dict[str, Any]:
    """One run from ``START``: ``noise (T, 4)`` added to the true double integrator."""
    X0, U0 = initial_guess()
    for k in range(N + 1):
        mpc.set(k, "x", X0[k])
    for k in range(N):
        mpc.set(k, "u", U0[k])
    T = noise.shape[0]
    X, U = np.zeros((T + 1, 4)), np.zeros((T, 2))
    X[0] = START
    failed, t_solve, beta = 0, 0.0, []
    for t in range(T):
        t0 = time.perf_counter()
        for _ in range(8 if t == 0 else 1):  # converge the first plan (RTI afterwards)
            U[t] = mpc.solve_for_x0(X[t], raise_on_failure=False)
            failed += int(mpc.get_stats()["status"] != 0)
        t_solve += time.perf_counter() - t0
        beta.append(float(mpc.get_backoffs()["lh"][1, 0]))
        X[t + 1] = _A @ X[t] + _B @ U[t] + noise[t]
    d = true_distance(X[1:, :2])
    return {"X": X, "U": U, "distance": d, "cost": float(stage_cost(X[:-1], U).sum()),
            "failed_solves": failed, "ms_per_step": 1e3 * t_solve / T,
            "beta_stage1": float(np.mean(beta))}


def run(settings: Settings, out: Path | None, *, progress: bool = True) -> dict[str, Any]:
    """The Monte Carlo (module docstring); writes the results into ``out`` if given."""
    import torch

    rng = np.random.default_rng(settings.seed)
    P, d = samples(settings.samples, rng)
    gp, lik = make_gp(P, d)
    ctrls = {name: build(t, gp, lik, settings.probability)
             for name, t in zip(CONTROLLERS, (False, True), strict=True)}
    Lw = np.linalg.cholesky(NOISE_W)
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in CONTROLLERS}
    data = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=settings.runs * len(ctrls), desc="Monte-Carlo runs")
    for r in range(settings.runs):
        if r > 0:  # new noisy samples: the GP refactorizes at its next call
            P, d = samples(settings.samples, rng)
            gp.set_train_data(torch.from_numpy(P), torch.from_numpy(d), strict=False)
        data.append((P, d))
        noise = rng.standard_normal((settings.steps, 4)) @ Lw.T
        for name, mpc in ctrls.items():
            runs[name].append(closed_loop(mpc, noise))
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    eps = 1.0 - settings.probability
    rows = {}
    for name, rs in runs.items():
        viol = np.array([r["distance"] < 0.0 for r in rs])  # (runs, T)
        per_step = viol.mean(axis=0)
        rows[name] = {
            "worst_step_violation_rate": float(per_step.max()),
            "runs_with_violation": float(viol.any(axis=1).mean()),
            "min_distance_mean": float(np.mean([r["distance"].min() for r in rs])),
            "cost_mean": float(np.mean([r["cost"] for r in rs])),
            "cost_std": float(np.std([r["cost"] for r in rs])),
            "ms_per_step": float(np.mean([r["ms_per_step"] for r in rs])),
            "failed_solves": int(sum(r["failed_solves"] for r in rs)),
            "beta_stage1_mean": float(np.mean([r["beta_stage1"] for r in rs])),
            "per_step_violation_rate": per_step.tolist(),
        }
    mean, var = rows[CONTROLLERS[0]], rows[CONTROLLERS[1]]
    summary = {
        "settings": asdict(settings), "epsilon": eps, "controllers": rows,
        "cost_ratio_variance_to_mean": var["cost_mean"] / mean["cost_mean"],
        "claim_variance_within_epsilon": bool(var["worst_step_violation_rate"] <= eps),
        "claim_mean_only_exceeds_epsilon": bool(mean["worst_step_violation_rate"] > eps),
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "learned_constraint.json").write_text(json.dumps(summary, indent=2))
        (out / "learned_constraint.md").write_text(table(summary) + "\n")
        _plot(runs, data[0], summary, out / "learned_constraint.png")
    return summary


def table(summary: dict) -> str:
    """A markdown table of the controllers and the claims (PASS/MISS)."""
    eps = summary["epsilon"]
    lines = ["| controller | worst-step violation rate | runs with a violation | "
             "mean min. distance | closed-loop cost | ms/step | failed solves |",
             "|---|---|---|---|---|---|---|"]
    for name, r in summary["controllers"].items():
        lines.append(f"| {name} | {r['worst_step_violation_rate']:.3f} | "
                     f"{r['runs_with_violation']:.3f} | {r['min_distance_mean']:.3f} | "
                     f"{r['cost_mean']:.2f} ± {r['cost_std']:.2f} | {r['ms_per_step']:.2f} | "
                     f"{r['failed_solves']} |")
    s = summary["settings"]
    v = summary["claim_variance_within_epsilon"]
    m = summary["claim_mean_only_exceeds_epsilon"]
    lines += ["", f"{s['runs']} runs x {s['steps']} steps, 1 - p = {eps:.3f} per stage; "
              f"cost ratio (variance / mean only) {summary['cost_ratio_variance_to_mean']:.3f}",
              f"with the GP variance, worst-step violation rate <= 1 - p: "
              f"{'PASS' if v else 'MISS'}; mean only above 1 - p: {'PASS' if m else 'MISS'}"]
    return "\n".join(lines)


def _plot(runs: dict, data: tuple, summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    ax = axes[0]
    th = np.linspace(0, 2 * np.pi, 200)
    ax.fill(CENTER[0] + RADIUS * np.cos(th), CENTER[1] + RADIUS * np.sin(th), color="0.8",
            label="keep-out disc (unknown)")
    P, d = data
    ax.scatter(P[:, 0], P[:, 1], s=10, c="k", marker="x", label="samples (run 0)")
    for (name, rs), color in zip(runs.items(), ("C1", "C0"), strict=True):
        for i, r in enumerate(rs[:20]):
            ax.plot(r["X"][:, 0], r["X"][:, 1], color=color, alpha=0.5, lw=1,
                    label=name if i == 0 else None)
    ax.plot(*GOAL[:2], "g*", ms=10)
    ax.set(xlabel="p_x", ylabel="p_y", aspect="equal", title="closed loops (first 20 runs)")
    ax.legend(fontsize=7, loc="lower left")
    ax = axes[1]
    t = DT * np.arange(1, summary["settings"]["steps"] + 1)
    for (name, r), color in zip(summary["controllers"].items(), ("C1", "C0"), strict=True):
        ax.step(t, r["per_step_violation_rate"], where="mid", color=color, label=name)
    ax.axhline(summary["epsilon"], color="k", ls="--", label="1 - p")
    ax.set(xlabel="t [s]", ylabel="violation rate", title="true constraint violated, per step")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="l4acados learned-constraint",
                                description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="two short runs (CI)")
    p.add_argument("--runs", type=int, default=None, help="Monte-Carlo runs (default: 100)")
    p.add_argument("--out", type=Path, default=Path("outputs") / "learned_constraint",
                   help="output folder (default: ./outputs/learned_constraint)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.runs is not None and args.runs < 1:
        p.error(f"--runs: expected an integer >= 1, got {args.runs}")
    logging.basicConfig(level=logging.WARNING)
    s = Settings.quick_mode() if args.quick else Settings()
    if args.runs is not None:
        s = Settings(**{**asdict(s), "runs": args.runs})
    summary = run(s, args.out, progress=not args.no_progress)
    sys.stdout.write(table(summary) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
