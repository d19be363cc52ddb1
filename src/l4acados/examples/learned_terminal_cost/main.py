r"""Learned terminal cost: a short horizon with a value network vs short and long alone.

1. The long-horizon MPC (``N = 40``, 2 s) swings the cart-pole up in closed loop from
   random states near hanging; every visited state (and perturbed copies) is labelled with
   its optimal cost :math:`J^*_{40}(x)`.
2. A network :math:`V_\theta(x) = \tfrac12\lVert r_\theta(x)\rVert^2` is fitted to these
   cost-to-go samples (:mod:`.value`); then (full mode) rounds of data aggregation: the
   short horizon with the current :math:`V_\theta` runs from the training starts, the
   states it visits are labelled by the long horizon, and :math:`V_\theta` is refitted.
3. Closed loop from held-out initial states, three controllers, SQP to 1e-6:
   the short horizon (``N = 10``) with :math:`V_\theta` as terminal cost
   (``ResidualLearningMPC(ocp, terms=[LearnedCost(V, stage="terminal")])``, the network
   evaluated once per SQP iteration by PyTorch), the short horizon alone, and the long
   horizon alone (both plain acados).

Reported per controller: closed-loop cost :math:`\sum_t \Delta t\,\ell(x_t, u_t)`, success
(upright at the end), time per step. The claim measured: the short horizon with the learned
terminal cost comes within a few percent of the long horizon's closed-loop cost at a
fraction of its time. Writes ``learned_terminal_cost.{json,png}`` into ``--out``.

Run: ``python -m l4acados.examples.learned_terminal_cost.main [--quick] [--out DIR]``
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from l4acados._output import capture
from l4acados.build import build_ocp_solver
from l4acados.examples.learned_terminal_cost.problem import (
    DT,
    PAR,
    X_HANGING,
    stage_cost,
    swingup_ocp,
    upright,
)
from l4acados.examples.learned_terminal_cost.value import sample_cost_to_go, train_value
from l4acados.examples.pendulum.model import cartpole_rk4

logger = logging.getLogger(__name__)

N_SHORT, N_LONG = 10, 40


@dataclass(frozen=True)
class Settings:
    quick: bool = False
    steps: int = 100  #: closed-loop steps (5 s)
    trajectories: int = 8  #: long-horizon closed loops sampled
    sample_steps: int = 80
    perturbations: int = 0  #: perturbed copies per visited state
    epochs: int = 1500
    #: rounds of data aggregation: closed loops of the short horizon with the current V
    #: from the training starts, their states labelled by the long horizon, V refitted
    #: (the short horizon visits states the long one never does)
    aggregation_rounds: int = 2
    episodes: int = 4  #: held-out initial states of the comparison
    seed: int = 0

    @classmethod
    def quick_mode(cls) -> Settings:
        return cls(quick=True, steps=60, trajectories=2, sample_steps=40, perturbations=0,
                   epochs=300, aggregation_rounds=0, episodes=1)


class PlainMPC:
    """An acados SQP solver as a controller: ``step(x) -> (u, ok)``, warm-started."""

    def __init__(self, N: int):
        self.N = N
        self.solver, _ = build_ocp_solver(swingup_ocp(N), use_cython=True)

    def reset(self, x: np.ndarray) -> None:
        for k in range(self.N + 1):
            self.solver.set(k, "x", x)
        for k in range(self.N):
            self.solver.set(k, "u", np.zeros(1))

    def step(self, x: np.ndarray) -> tuple[np.ndarray, bool]:
        self.solver.set(0, "lbx", x)
        self.solver.set(0, "ubx", x)
        status = self._solve()
        if status not in (0, 2):  # a failed QP leaves a broken iterate: cold start once
            self.reset(x)
            status = self._solve()
        return self.solver.get(0, "u"), status == 0

    def _solve(self) -> int:
        # plain acados prints its messages ("maximum iterations reached"): collect them into
        # l4acados' log as the controllers do (L4ACADOS_VERBOSE=1 lets them through)
        capture.begin()
        try:
            return int(self.solver.solve())
        finally:
            capture.end()

    def cost_to_go(self, x: np.ndarray) -> tuple[np.ndarray, float, bool]:
        u, ok = self.step(x)
        return u, float(self.solver.get_cost()), ok


class LearnedTerminalMPC:
    """The short horizon with the learned terminal cost, through l4acados' terms."""

    def __init__(self, N: int, net):
        from l4acados import LearnedCost, ResidualLearningMPC
        from l4acados.models import PyTorchResidualModel

        self.N = N
        model = PyTorchResidualModel(net)
        ocp = swingup_ocp(N, learned_rows=net.k)
        self.mpc = ResidualLearningMPC(ocp, terms=[LearnedCost(model, stage="terminal")])

    def reset(self, x: np.ndarray) -> None:
        for k in range(self.N + 1):
            self.mpc.set(k, "x", x)
        for k in range(self.N):
            self.mpc.set(k, "u", np.zeros(1))

    def step(self, x: np.ndarray) -> tuple[np.ndarray, bool]:
        u = self.mpc.solve_for_x0(x, raise_on_failure=False)
        status = int(self.mpc.get_stats()["status"])
        if status not in (0, 2):  # as PlainMPC: cold start once after a failed QP
            self.reset(x)
            u = self.mpc.solve_for_x0(x, raise_on_failure=False)
            status = int(self.mpc.get_stats()["status"])
        return u, status == 0


def closed_loop(ctrl, x0: np.ndarray, steps: int) -> dict:
    ctrl.reset(x0)
    X, U, times, fails = [x0], [], [], 0
    x = x0
    for _ in range(steps):
        t0 = time.perf_counter()
        u, ok = ctrl.step(x)
        times.append(time.perf_counter() - t0)
        fails += not ok
        x = cartpole_rk4(x, u, DT, PAR)
        X.append(x)
        U.append(np.asarray(u).ravel())
    X, U = np.array(X), np.array(U)
    return {"X": X, "U": U, "cost": float(stage_cost(X[:-1], U).sum()),
            "success": upright(X[-1]), "ms_per_step": 1e3 * float(np.mean(times)),
            "failed_solves": fails}


def run(settings: Settings, out: Path | None = None, *, progress: bool = True) -> dict:
    """Sample, train, compare; returns the summary (and writes JSON + PNG into ``out``)."""
    tqdm = _tqdm(progress)
    long_mpc = PlainMPC(N_LONG)
    long_mpc.reset(X_HANGING)
    t0 = time.perf_counter()
    X, J = sample_cost_to_go(long_mpc.cost_to_go, trajectories=settings.trajectories,
                             steps=settings.sample_steps, perturbations=settings.perturbations,
                             seed=settings.seed, progress=tqdm)
    t_data = time.perf_counter() - t0
    t0 = time.perf_counter()
    net, fit = train_value(X, J, epochs=settings.epochs, seed=settings.seed, progress=tqdm)
    rng0 = np.random.default_rng(settings.seed + 500)
    for _ in range(settings.aggregation_rounds):
        learner = LearnedTerminalMPC(N_SHORT, net)
        for _ in range(settings.trajectories):
            x0 = X_HANGING + rng0.uniform([-0.5, -0.6, -0.5, -1.0], [0.5, 0.6, 0.5, 1.0])
            visited = closed_loop(learner, x0, settings.sample_steps)["X"][:-1]
            long_mpc.reset(x0)
            for x in visited:
                _, cost, ok = long_mpc.cost_to_go(x)
                if ok:
                    X, J = np.vstack([X, x]), np.append(J, cost)
        net, fit = train_value(X, J, epochs=settings.epochs, seed=settings.seed,
                               progress=tqdm)
    fit.update(data_seconds=t_data, train_seconds=time.perf_counter() - t0,
               aggregation_rounds=settings.aggregation_rounds)
    controllers = {f"short N={N_SHORT} + learned V": LearnedTerminalMPC(N_SHORT, net),
                   f"short N={N_SHORT}": PlainMPC(N_SHORT),
                   f"long N={N_LONG}": long_mpc}
    rng = np.random.default_rng(settings.seed + 1000)
    starts = [X_HANGING + rng.uniform([-0.3, -0.3, -0.3, -0.5], [0.3, 0.3, 0.3, 0.5])
              for _ in range(settings.episodes)]
    runs: dict[str, list[dict]] = {name: [] for name in controllers}
    bar = tqdm(total=len(starts) * len(controllers), desc="closed loops") if tqdm else None
    for x0 in starts:
        for name, ctrl in controllers.items():
            runs[name].append(closed_loop(ctrl, x0, settings.steps))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    rows = {name: {"cost": float(np.mean([r["cost"] for r in rs])),
                   "success": f"{sum(r['success'] for r in rs)}/{len(rs)}",
                   "ms_per_step": float(np.mean([r["ms_per_step"] for r in rs])),
                   "failed_solves": int(sum(r["failed_solves"] for r in rs))}
            for name, rs in runs.items()}
    learned, longn = rows[f"short N={N_SHORT} + learned V"], rows[f"long N={N_LONG}"]
    summary = {
        "settings": asdict(settings), "fit": fit, "controllers": rows,
        "cost_ratio_learned_to_long": learned["cost"] / longn["cost"],
        "time_ratio_learned_to_long": learned["ms_per_step"] / longn["ms_per_step"],
    }
    summary["claim_within_5_percent"] = bool(summary["cost_ratio_learned_to_long"] <= 1.05)
    summary["claim_faster"] = bool(summary["time_ratio_learned_to_long"] < 1.0)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "learned_terminal_cost.json").write_text(json.dumps(summary, indent=2))
        _plot(runs, out / "learned_terminal_cost.png")
    return summary


def table(summary: dict) -> str:
    lines = [f"{'controller':<26} {'closed-loop cost':>16} {'success':>8} {'ms/step':>9} "
             f"{'failed solves':>13}"]
    for name, r in summary["controllers"].items():
        lines.append(f"{name:<26} {r['cost']:>16.2f} {r['success']:>8} "
                     f"{r['ms_per_step']:>9.2f} {r['failed_solves']:>13}")
    f = summary["fit"]
    cr, tr = summary["cost_ratio_learned_to_long"], summary["time_ratio_learned_to_long"]
    lines += ["", f"value network: {f['samples']} samples ({f['data_seconds']:.1f} s), "
              f"relative RMS error train {f['rel_rms_train']:.3f}, held-out "
              f"{f['rel_rms_heldout']:.3f} ({f['train_seconds']:.1f} s training)",
              f"short + learned V vs long: cost ratio {cr:.3f} "
              f"({'PASS' if cr <= 1.05 else 'MISS'}: within 5 %), time ratio {tr:.2f} "
              f"({'PASS' if tr < 1.0 else 'MISS'}: faster)"]
    return "\n".join(lines)


def _plot(runs: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for (name, rs), color in zip(runs.items(), ("C0", "C1", "C2"), strict=False):
        r = rs[0]
        t = np.arange(r["X"].shape[0]) * DT
        axes[0].plot(t, r["X"][:, 1], color=color, label=name)
        axes[1].step(t[:-1], r["U"][:, 0], color=color, where="post")
        axes[2].plot(t[:-1], np.cumsum(stage_cost(r["X"][:-1], r["U"])), color=color)
    axes[0].set(xlabel="t [s]", ylabel="θ [rad]", title="pole angle (first episode)")
    axes[1].set(xlabel="t [s]", ylabel="F [N]", title="force")
    axes[2].set(xlabel="t [s]", ylabel="cost", title="accumulated closed-loop cost")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _tqdm(enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="l4acados learned-terminal-cost", description=__doc__
                                .split("\n")[0])
    p.add_argument("--quick", action="store_true", help="few samples, one episode (CI)")
    p.add_argument("--out", type=Path, default=Path("outputs") / "learned_terminal_cost",
                   help="output folder (default: ./outputs/learned_terminal_cost)")
    p.add_argument("--episodes", type=int, default=None,
                   help="closed-loop episodes per controller (default: the mode's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        p.error(f"--episodes: expected an integer >= 1, got {args.episodes}")
    logging.basicConfig(level=logging.WARNING)
    s = Settings.quick_mode() if args.quick else Settings()
    if args.episodes is not None:
        s = Settings(**{**asdict(s), "episodes": args.episodes})
    summary = run(s, args.out, progress=not args.no_progress)
    sys.stdout.write(table(summary) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
