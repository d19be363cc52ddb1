r"""Learned terminal cost: a short horizon with a value network vs short and long alone.

1. The long-horizon MPC (``N_long = 40``, 2 s, plain acados SQP) swings the cart-pole up in
   closed loop from random states near hanging. The label is *terminal-consistent*: at every
   step the state :math:`x_{10}` of its plan and the cost of the plan's tail from there, which
   is the optimal cost :math:`J^*_{30}(x_{10})` of the remaining 30-step problem (principle of
   optimality; :mod:`.value`). With :math:`V = J^*_{30}` the short horizon *is* the long one:
   :math:`\min \sum_{k<10} \Delta t\,\ell + J^*_{30}(x_{10}) = J^*_{40}(x_0)`. (Fitting
   :math:`J^*_{40}` instead makes the short controller look 10 steps further than the long
   one.) Full mode adds perturbed copies of :math:`x_{10}`, labelled by a 30-step solver
   warm-started from the plan's tail.
2. :math:`V_\theta(x) = \tfrac12\lVert r_\theta(x)\rVert^2` (MLP plus a linear path, tanh,
   :math:`\sin\theta, \cos\theta` and the unwrapped :math:`\theta` as features) is fitted by
   L-BFGS. Then rounds of data aggregation (DAgger): the short horizon with the current
   :math:`V_\theta` runs from the training starts; the terminal states :math:`x_{10}` of *its*
   plans are labelled by the 30-step solver (warm-started along the loop) and the long
   horizon's tail at the states it visits is added; :math:`V_\theta` is refitted on all of it.
3. Closed loop from held-out initial states, three controllers, SQP to 1e-6: the short
   horizon (``N = 10``) with :math:`V_\theta` as terminal cost
   (``ResidualLearningMPC(ocp, terms=[LearnedCost(V, stage="terminal")])``, a
   ``NONLINEAR_LS`` terminal cost on the ``k`` rows of :math:`r_\theta`, the network
   evaluated by PyTorch once per SQP iteration), the short horizon alone and the long horizon
   alone (both plain acados).

Reported per controller: closed-loop cost :math:`\sum_t \Delta t\,\ell(x_t, u_t)` over 5 s,
success (upright at the end), wall time per step, the part of it spent in acados, SQP
iterations per step and solves that did not converge. Writes
``learned_terminal_cost.{json,png}`` into ``--out``.

**The claim** (issue 18): the short horizon with the learned terminal cost comes within a few
percent of the long horizon's closed-loop cost at a fraction of its time. Measured by the
full mode (8 held-out episodes; timings taken on a 2-core machine shared with other jobs):

**MISS.** This code, full mode (run of 2026-12-16; the machine's load average 7 to 10):

   =========================  ================  =======  =======  =========  ==========  ======
   controller                 cost (mean of 8)  success  ms/step  in acados  SQP it/step  failed
   =========================  ================  =======  =======  =========  ==========  ======
   short N=10 + learned V                263.8      6/8    21.94       6.60        28.5     156
   short N=10                            719.0      0/8    11.08      11.05        25.6     154
   long N=40                             110.3      8/8     1.78       1.76         4.1       0
   =========================  ================  =======  =======  =========  ==========  ======

Cost ratio 2.39 (learned episodes 110 to 519 against 104 to 119 for the long horizon), time
ratio 12.3. V: 15 008 samples, relative RMS error 0.057 (train) and 0.062 (held out). Two
earlier variants, same data pipeline: without early stopping the ratio was 3.47 (2/8
upright, held-out error up to 0.5: the fit followed the label noise). In a run whose first
fit had stalled at its initial weights (V close to 0), the first aggregation round
explored widely, and that run got 1.041 (8/8 upright, fit error 0.07) but was 4.7 times
slower. So the cost part can be reached but is not robust: it depends on where the data
come from, not on the size of the fit error.

What limits it:

- *Cost*: the short controller follows the gradient of :math:`V_\theta` at
  :math:`x_{10}`, and a fit within 5 to 7 % in value does not get that gradient right
  everywhere. The labels come from local solvers and are noisy: from a cold start the
  30-step solver can find a worse optimum (116 against 61 on a test state), so labels are
  warm-started, but some are still off. Data aggregation does not make the learner better
  round after round (cost on the training starts 179, 420, 344).
- *Time*: more SQP iterations (2.5 to 12 times those of the long horizon) and solves that
  reach the limit of 100 iterations. The Gauss-Newton curvature :math:`\hat L^\top\hat L`
  of :math:`\tfrac12\lVert r_\theta\rVert^2` leaves out :math:`\sum_i r_i \nabla^2 r_i`, and
  :math:`r` is not small away from upright, so convergence is linear. Each iteration also
  pays for l4acados' Python loop and the network (the "in acados" column is a third of the
  learner's time). On this 4-state model a 40-step acados iteration is cheap (about 0.4
  ms), so a short horizon has little time to gain. The exact learned Hessian (EXACT mode,
  in progress) is the next thing to try.

Run: ``l4acados learned-terminal-cost [--quick] [--out DIR]`` (or
``python -m l4acados.examples.learned_terminal_cost.main``). Quick mode (CI) trains on a few
dozen samples and shows the pipeline, not the claim (its plain acados solvers use the ctypes
interface: the same C solvers, built in a fifth of the time).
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
import torch

from l4acados import capture_acados_output
from l4acados.build import build_ocp_solver
from l4acados.examples.learned_terminal_cost.problem import (
    DT,
    PAR,
    X_HANGING,
    stage_cost,
    swingup_ocp,
    upright,
)
from l4acados.examples.learned_terminal_cost.value import tail_sample, train_value
from l4acados.examples.pendulum.model import cartpole_rk4

logger = logging.getLogger(__name__)

N_SHORT, N_LONG = 10, 40
N_TAIL = N_LONG - N_SHORT  #: the horizon whose optimal cost V approximates


@dataclass(frozen=True)
class Settings:
    quick: bool = False
    steps: int = 100  #: closed-loop steps of the comparison (5 s)
    trajectories: int = 16  #: long-horizon closed loops sampled (training starts)
    sample_steps: int = 100
    perturbations: int = 2  #: perturbed copies of each sampled terminal state
    iterations: int = 400  #: L-BFGS iterations per fit (at most)
    #: rounds of data aggregation: closed loops of the short horizon with the current V
    #: from the training starts, its terminal states labelled, V refitted
    aggregation_rounds: int = 3
    #: before the rounds, aggregate along the closed loops of the short horizon *alone*:
    #: the states a failing short controller reaches, labelled (coverage DAgger's first
    #: rounds, from a V fitted on the teacher's states only, do not reach)
    explore: bool = True
    episodes: int = 8  #: held-out initial states of the comparison
    seed: int = 0

    @classmethod
    def quick_mode(cls) -> Settings:
        return cls(quick=True, steps=60, trajectories=2, sample_steps=25, perturbations=0,
                   iterations=100, aggregation_rounds=1, explore=False, episodes=1)


class PlainMPC:
    """An acados SQP solver as a controller: ``step(x) -> (u, ok)``, warm-started.

    ``use_cython``: acados' Cython interface (the full mode's timings: ~1 µs per
    ``get``/``set``) or its ctypes one (quick mode: a fifth of the build time, the same C
    solver)."""

    def __init__(self, N: int, *, use_cython: bool = True):
        self.N = N
        self.solver, _ = build_ocp_solver(swingup_ocp(N), use_cython=use_cython)

    def reset(self, x: np.ndarray) -> None:
        for k in range(self.N + 1):
            self.solver.set(k, "x", x)
        for k in range(self.N):
            self.solver.set(k, "u", np.zeros(1))

    def warm(self, X: np.ndarray, U: np.ndarray) -> None:
        """Initial guess ``X (N+1, 4)``, ``U (N, 1)``."""
        for k in range(self.N + 1):
            self.solver.set(k, "x", X[k])
        for k in range(self.N):
            self.solver.set(k, "u", U[k])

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
        # l4acados' log (DEBUG, logger 'l4acados.acados'), as the controllers do
        with capture_acados_output():
            return int(self.solver.solve())

    def sqp_iter(self) -> int:
        return int(np.ravel(self.solver.get_stats("sqp_iter"))[0])  # ctypes: shape (1,)

    def solver_seconds(self) -> float:
        """acados' own time of the last solve (``time_tot``)."""
        return float(np.ravel(self.solver.get_stats("time_tot"))[0])

    def plan(self) -> tuple[np.ndarray, np.ndarray]:
        """The current iterate: ``X (N+1, 4)``, ``U (N, 1)``."""
        return (np.array([self.solver.get(k, "x") for k in range(self.N + 1)]),
                np.array([self.solver.get(k, "u") for k in range(self.N)]))

    def cost_to_go(self, x: np.ndarray) -> tuple[float, bool]:
        """:math:`J^*_N(x)` (acados' cost of the solution) and whether it converged."""
        _, ok = self.step(x)
        return float(self.solver.get_cost()), ok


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

    def sqp_iter(self) -> int:
        return int(self.mpc.get_stats()["sqp_iter"])

    def solver_seconds(self) -> float:
        """The acados part of the last solve (preparation and feedback phases)."""
        st = self.mpc.get_stats()
        return float(st["time_preparation"] + st["time_feedback"])

    def plan(self) -> tuple[np.ndarray, np.ndarray]:
        return (np.array([self.mpc.get(k, "x") for k in range(self.N + 1)]),
                np.array([self.mpc.get(k, "u") for k in range(self.N)]))


def closed_loop(ctrl, x0: np.ndarray, steps: int, on_step=None) -> dict:
    """``steps`` steps of ``ctrl`` on the simulated cart-pole from ``x0``;
    ``on_step(ctrl, x, ok)`` after each solve (outside the timing)."""
    ctrl.reset(x0)
    X, U, times, iters, acados, fails = [x0], [], [], [], [], 0
    x = x0
    for _ in range(steps):
        t0 = time.perf_counter()
        u, ok = ctrl.step(x)
        times.append(time.perf_counter() - t0)
        iters.append(ctrl.sqp_iter())
        acados.append(ctrl.solver_seconds())
        fails += not ok
        if on_step is not None:
            on_step(ctrl, x, ok)
        x = cartpole_rk4(x, u, DT, PAR)
        X.append(x)
        U.append(np.asarray(u).ravel())
    X, U = np.array(X), np.array(U)
    return {"X": X, "U": U, "cost": float(stage_cost(X[:-1], U).sum()),
            "success": upright(X[-1]), "ms_per_step": 1e3 * float(np.mean(times)),
            "acados_ms_per_step": 1e3 * float(np.mean(acados)),
            "sqp_iter": float(np.mean(iters)), "failed_solves": fails}


def _train_start(rng: np.random.Generator) -> np.ndarray:
    return X_HANGING + rng.uniform([-0.5, -0.6, -0.5, -1.0], [0.5, 0.6, 0.5, 1.0])


def run(settings: Settings, out: Path | None = None, *, progress: bool = True) -> dict:
    """Sample, train, compare; returns the summary (and writes JSON + PNG into ``out``)."""
    # one thread: on a machine whose cores are busy, PyTorch's thread pool makes a call of
    # the tiny network take ~50 ms instead of ~0.2 ms (measured on the 2-core CI machine)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run(settings, out, _tqdm(progress))
    finally:
        torch.set_num_threads(threads)


def _run(settings: Settings, out: Path | None, tqdm) -> dict:
    s = settings
    # quick mode (CI) times nothing it claims: ctypes solvers, built in a fifth of the time
    cython = not s.quick
    long_mpc, tail = PlainMPC(N_LONG, use_cython=cython), PlainMPC(N_TAIL, use_cython=cython)
    rng = np.random.default_rng(s.seed)
    starts = [_train_start(rng) for _ in range(s.trajectories)]
    X: list[np.ndarray] = []
    J: list[float] = []
    source: list[int] = []  # 0 teacher tail, 1 perturbed, 2 aggregation

    def teacher(ctrl, x, ok):
        if not ok:
            return
        Xp, Up = ctrl.plan()
        xs, js = tail_sample(Xp, Up, N_SHORT)
        X.append(xs)
        J.append(js)
        source.append(0)
        for _ in range(s.perturbations):
            xp = xs + rng.normal(0.0, [0.1, 0.15, 0.3, 0.5])
            tail.warm(Xp[N_SHORT:], Up[N_SHORT:])
            jp, okp = tail.cost_to_go(xp)
            if okp:
                X.append(xp)
                J.append(jp)
                source.append(1)
        if bar is not None:
            bar.update(1)

    t0 = time.perf_counter()
    bar = tqdm(total=len(starts) * s.sample_steps, desc="long-horizon samples") if tqdm else None
    for x0 in starts:
        closed_loop(long_mpc, x0, s.sample_steps, on_step=teacher)
    if bar is not None:
        bar.close()

    def aggregate(ctrl, x, ok):
        # the learner's terminal state, labelled by the tail horizon (warm-started from
        # its previous label), and the teacher's terminal state at the learner's state
        Xp, _ = ctrl.plan()
        jt, okt = tail.cost_to_go(Xp[-1])
        if okt:
            X.append(Xp[-1])
            J.append(jt)
            source.append(2)
        _, okl = long_mpc.step(x)
        if okl:
            xs, js = tail_sample(*long_mpc.plan(), N_SHORT)
            X.append(xs)
            J.append(js)
            source.append(2)
        if bar is not None:
            bar.update(1)

    if s.explore:
        short = PlainMPC(N_SHORT, use_cython=cython)
        bar = tqdm(total=len(starts) * s.sample_steps,
                   desc="aggregation along the short horizon alone") if tqdm else None
        for x0 in starts:
            tail.reset(x0)
            long_mpc.reset(x0)
            closed_loop(short, x0, s.sample_steps, on_step=aggregate)
        if bar is not None:
            bar.close()
    t_data = time.perf_counter() - t0
    t_agg = 0.0
    t0 = time.perf_counter()
    net, fit = train_value(np.array(X), np.array(J), iterations=s.iterations, seed=s.seed,
                           progress=tqdm)
    history = [dict(fit, round=0)]

    for r in range(s.aggregation_rounds):
        learner = LearnedTerminalMPC(N_SHORT, net)
        ta = time.perf_counter()
        bar = tqdm(total=len(starts) * s.sample_steps,
                   desc=f"aggregation {r + 1}/{s.aggregation_rounds}") if tqdm else None
        costs = []
        for x0 in starts:
            tail.reset(x0)
            long_mpc.reset(x0)
            costs.append(closed_loop(learner, x0, s.sample_steps, on_step=aggregate)["cost"])
        history[-1]["learner_cost_on_training_starts"] = float(np.mean(costs))
        if bar is not None:
            bar.close()
        t_agg += time.perf_counter() - ta
        net, fit = train_value(np.array(X), np.array(J), iterations=s.iterations, seed=s.seed,
                               progress=tqdm, init=net)
        history.append(dict(fit, round=r + 1))
    src = np.array(source)
    fit.update(data_seconds=t_data + t_agg, train_seconds=time.perf_counter() - t0 - t_agg,
               aggregation_rounds=s.aggregation_rounds, rounds=history,
               samples_teacher=int((src == 0).sum()), samples_perturbed=int((src == 1).sum()),
               samples_aggregated=int((src == 2).sum()))
    controllers = {f"short N={N_SHORT} + learned V": LearnedTerminalMPC(N_SHORT, net),
                   f"short N={N_SHORT}": PlainMPC(N_SHORT, use_cython=cython),
                   f"long N={N_LONG}": long_mpc}
    rng = np.random.default_rng(s.seed + 1000)
    tests = [X_HANGING + rng.uniform([-0.3, -0.3, -0.3, -0.5], [0.3, 0.3, 0.3, 0.5])
             for _ in range(s.episodes)]
    runs: dict[str, list[dict]] = {name: [] for name in controllers}
    bar = tqdm(total=len(tests) * len(controllers), desc="closed loops") if tqdm else None
    for x0 in tests:
        for name, ctrl in controllers.items():
            runs[name].append(closed_loop(ctrl, x0, s.steps))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    rows = {name: {"cost": float(np.mean([r["cost"] for r in rs])),
                   "success": f"{sum(r['success'] for r in rs)}/{len(rs)}",
                   "ms_per_step": float(np.mean([r["ms_per_step"] for r in rs])),
                   "acados_ms_per_step": float(np.mean([r["acados_ms_per_step"] for r in rs])),
                   "sqp_iter": float(np.mean([r["sqp_iter"] for r in rs])),
                   "failed_solves": int(sum(r["failed_solves"] for r in rs)),
                   "costs": [r["cost"] for r in rs]}
            for name, rs in runs.items()}
    learned, longn = rows[f"short N={N_SHORT} + learned V"], rows[f"long N={N_LONG}"]
    summary = {
        "settings": asdict(s), "fit": fit, "controllers": rows,
        "cost_ratio_learned_to_long": learned["cost"] / longn["cost"],
        "time_ratio_learned_to_long": learned["ms_per_step"] / longn["ms_per_step"],
    }
    summary["claim_within_5_percent"] = bool(summary["cost_ratio_learned_to_long"] <= 1.05)
    summary["claim_faster"] = bool(summary["time_ratio_learned_to_long"] < 1.0)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "learned_terminal_cost.json").write_text(json.dumps(summary, indent=2))
        _plot(runs, summary, out / "learned_terminal_cost.png")
    return summary


def table(summary: dict) -> str:
    lines = [f"{'controller':<26} {'closed-loop cost':>16} {'success':>8} {'ms/step':>8} "
             f"{'in acados':>9} {'SQP iter/step':>13} {'failed solves':>13}"]
    for name, r in summary["controllers"].items():
        lines.append(f"{name:<26} {r['cost']:>16.2f} {r['success']:>8} "
                     f"{r['ms_per_step']:>8.2f} {r['acados_ms_per_step']:>9.2f} "
                     f"{r['sqp_iter']:>13.1f} {r['failed_solves']:>13}")
    f = summary["fit"]
    cr, tr = summary["cost_ratio_learned_to_long"], summary["time_ratio_learned_to_long"]
    lines += ["", f"value network: {f['samples']} samples ({f['data_seconds']:.1f} s), "
              f"relative RMS error train {f['rel_rms_train']:.3f}, held-out "
              f"{f['rel_rms_heldout']:.3f} ({f['train_seconds']:.1f} s training)",
              f"short + learned V vs long: cost ratio {cr:.3f} "
              f"({'PASS' if cr <= 1.05 else 'MISS'}: within 5 %), time ratio {tr:.2f} "
              f"({'PASS' if tr < 1.0 else 'MISS'}: faster)"]
    return "\n".join(lines)


def _plot(runs: dict, summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(17, 3.6))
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
    # the learner's closed-loop cost with the V of each fit: on the training starts while
    # aggregating (fits 0 .. R-1), then the final V on the held-out episodes
    ax = axes[3]
    rounds = [h for h in summary["fit"]["rounds"] if "learner_cost_on_training_starts" in h]
    names = list(runs)
    ax.plot([h["round"] for h in rounds], [h["learner_cost_on_training_starts"] for h in rounds],
            "o--", color="C0", label=f"{names[0]} (training starts)")
    final = summary["controllers"][names[0]]["cost"]
    ax.plot([len(rounds)], [final], "s", color="C0", label=f"{names[0]} (held-out)")
    for name, color in zip(names[1:], ("C1", "C2"), strict=False):
        ax.axhline(summary["controllers"][name]["cost"], color=color, ls=":",
                   label=f"{name} (held-out)")
    ax.set(xlabel="fit of V (0: before the aggregation rounds)", ylabel="mean closed-loop cost",
           yscale="log", title="data aggregation")
    ax.legend(fontsize=7)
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
