r"""Monte-Carlo closed loop: 64 cart-poles, one batched controller, one model call per step.

Each instance :math:`i` is a cart-pole whose true pole mass :math:`m_i \sim U[0.4, 0.8]` kg
is unknown to the controller (nominal 0.1 kg), starts from its own
:math:`x_{0,i} = (p_0, θ_0, 0, 0)`, :math:`p_0 \sim U[-0.8, 0.8]` m,
:math:`θ_0 \sim U[-25°, 25°]`, and is disturbed by process noise
:math:`w_{k,i} \sim \mathcal N(0, \mathrm{diag}(0, 0, σ_v^2, σ_ω^2))` at every step. Two
batched SQP-RTI controllers (:class:`~l4acados.BatchResidualLearningMPC`) run all
instances at once:

- ``nominal``: the 0.1 kg model alone;
- ``residual``: plus the residual :math:`g = F_{0.6} - F_{0.1}` (the model error of the
  mean true mass, CasADi value and Jacobian), called **once per step for all
  instances and stages**, ``Z: (n_batch·N, 5)``.

The tip constraint :math:`|p + l \sin θ| \le 2` is soft in both controllers (L1 + L2
slack penalties, stages 0..N): at stage 0 it only involves the measured state, so as a hard
constraint a single true-system violation (model error, noise) makes every following QP
infeasible, and the failures, not the models, would decide the comparison.

Per instance: success (pole within 10° of upright over the whole last second; the noise
keeps it moving), violations of the tip constraint of the true system, closed-loop cost
and solver failures (a failed instance restarts from a zero iterate; the others are not
touched); per controller: success and violation rates and the wall time per step.
Writes ``montecarlo.json``, ``montecarlo.png`` and ``montecarlo.md`` into ``--out``.

Run: ``l4acados batch-montecarlo [--n-batch 64] [--steps 60] [--quick] [--out DIR]``
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np

from l4acados.controllers.batch_residual_learning_mpc import BatchResidualLearningMPC
from l4acados.examples.pendulum.model import (
    CartPoleParameters,
    cartpole_ocp,
    cartpole_ode,
)
from l4acados.models import CallableResidualModel

NOMINAL = CartPoleParameters(pole_mass=0.1)
MEAN_TRUE = CartPoleParameters(pole_mass=0.6)
N, TF = 20, 1.0
DT = TF / N
TIP_LIMIT = 2.0
Q = np.diag([2e3, 2e3, 1e-2, 1e-2])
WARM_START = 5
SUCCESS_DEG = 10.0
SLACK_L1, SLACK_L2 = 1e3, 1e3  # penalties of the soft tip constraint
QUICK = (16, 60)  # instances, steps of --quick (the success window is the last 20 steps)


def study_ocp():
    """The nominal (0.1 kg) cart-pole OCP of both controllers, tip constraint soft."""
    ocp = cartpole_ocp(NOMINAL, nlp_solver_type="SQP_RTI", name="cartpole_mc")
    c, cost = ocp.constraints, ocp.cost
    c.idxsh = c.idxsh_e = np.array([0])
    cost.zl = cost.zu = cost.zl_e = cost.zu_e = np.array([SLACK_L1])
    cost.Zl = cost.Zu = cost.Zl_e = cost.Zu_e = np.array([SLACK_L2])
    return ocp


@functools.lru_cache(maxsize=8)
def _residual_map(n: int) -> ca.Function:
    """``z -> (g, ∂g/∂z)`` of ``g = F_0.6 - F_0.1`` (RK4 steps), mapped over ``n`` rows."""
    z = ca.SX.sym("z", 5)
    x, u = z[:4], z[4:]

    def rk4(par):
        f = ca.Function("f", [x, u], [cartpole_ode(x, u, par)])
        k1 = f(x, u)
        k2 = f(x + DT / 2 * k1, u)
        k3 = f(x + DT / 2 * k2, u)
        k4 = f(x + DT * k3, u)
        return x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    g = rk4(MEAN_TRUE) - rk4(NOMINAL)
    return ca.Function("g", [z], [g, ca.jacobian(g, z)]).map(n)


def residual_model() -> CallableResidualModel:
    """The model error of the mean true mass, ``g(z) = F_0.6(z) - F_0.1(z)``:
    ``z (n, 5)`` -> ``(n, 4)`` and its Jacobian ``(n, 4, 5)``, one CasADi call."""
    cache: dict = {}

    def both(z: np.ndarray):
        key = z.tobytes()
        if key not in cache:
            cache.clear()
            g, J = _residual_map(z.shape[0])(z.T)
            cache[key] = (np.asarray(g).T,
                          np.asarray(J).reshape(4, z.shape[0], 5).transpose(1, 0, 2))
        return cache[key]

    return CallableResidualModel(lambda z: both(z)[0], lambda z: both(z)[1], input_dim=5,
                                 output_dim=4)


def scenarios(n: int, seed: int) -> dict[str, np.ndarray]:
    """Initial states ``(n, 4)``, true pole masses ``(n,)`` and a noise seed per instance."""
    rng = np.random.default_rng(seed)
    x0 = np.zeros((n, 4))
    x0[:, 0] = rng.uniform(-0.8, 0.8, n)
    x0[:, 1] = np.radians(rng.uniform(-25.0, 25.0, n))
    return {"x0": x0, "pole_mass": rng.uniform(0.4, 0.8, n),
            "noise_seed": rng.integers(0, 2**31 - 1, n)}


@functools.lru_cache(maxsize=8)
def _true_map(n: int) -> ca.Function:
    """RK4 step of the cart-pole with the pole mass as an input, mapped over ``n``."""
    x, u, m = ca.SX.sym("x", 4), ca.SX.sym("u", 1), ca.SX.sym("m", 1)
    f = ca.Function("f", [x, u, m], [cartpole_ode(x, u, NOMINAL, pole_mass=m)])
    k1 = f(x, u, m)
    k2 = f(x + DT / 2 * k1, u, m)
    k3 = f(x + DT / 2 * k2, u, m)
    k4 = f(x + DT * k3, u, m)
    step = ca.Function("step", [x, u, m], [x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    return step.map(n)


def true_step(X: np.ndarray, U: np.ndarray, masses: np.ndarray, W: np.ndarray) -> np.ndarray:
    """One step of every instance's own true system (pole mass ``masses (n,)``) plus its
    noise ``W (n, 4)``; one CasADi call for all."""
    out = _true_map(X.shape[0])(X.T, U.T, masses[None, :])
    return np.asarray(out).T + W


def closed_loop(mpc: BatchResidualLearningMPC, sc: dict, steps: int, sigma: np.ndarray):
    n = sc["x0"].shape[0]
    noise = [np.random.default_rng(int(s)) for s in sc["noise_seed"]]
    X = sc["x0"].copy()
    xs, us, status, times = [X.copy()], [], [], []
    mpc.reset()
    for _ in range(WARM_START):  # RTI iterations at the initial states before the loop
        mpc.solve_for_x0(X, raise_on_failure=False)
    for _ in range(steps):
        t0 = time.perf_counter()
        U = mpc.solve_for_x0(X, raise_on_failure=False)
        times.append(time.perf_counter() - t0)
        status.append(mpc.status.copy())
        W = np.array([r.standard_normal(4) for r in noise]) * sigma
        X = true_step(X, U, sc["pole_mass"], W)
        xs.append(X.copy())
        us.append(U.copy())
        for i in np.flatnonzero(status[-1] != 0):  # a failed instance restarts cold
            mpc.reset(int(i))
    return (np.stack(xs, 1), np.stack(us, 1), np.stack(status, 1),
            np.array(times), n)


def outcomes(X: np.ndarray, U: np.ndarray, S: np.ndarray) -> dict:
    """Per-instance outcomes of trajectories ``X (n, T+1, 4)``, ``U (n, T, 1)``."""
    tip = X[:, :, 0] + MEAN_TRUE.pole_length * np.sin(X[:, :, 1])
    viol = np.abs(tip) > TIP_LIMIT + 1e-9
    last = X[:, -int(round(1.0 / DT)):, :]
    success = np.all(np.abs(np.degrees(last[:, :, 1])) < SUCCESS_DEG, axis=1)
    cost = (np.einsum("ntj,jk,ntk->n", X, Q, X) / X.shape[1]
            + 1e-2 * np.mean(U[:, :, 0] ** 2, axis=1))
    return {"success": success, "violated": np.any(viol, axis=1),
            "violation_steps": viol.sum(axis=1), "max_tip": np.abs(tip).max(axis=1),
            "cost": cost, "solver_failures": (S != 0).sum(axis=1)}


def run(n_batch: int, steps: int, seed: int, sigma_v: float = 0.02,
        sigma_w: float = 0.05) -> dict:
    """The whole study; returns the JSON-able results."""
    sc = scenarios(n_batch, seed)
    sigma = np.array([0.0, 0.0, sigma_v, sigma_w])
    ocp = study_ocp()
    controllers = {
        "nominal": BatchResidualLearningMPC(ocp, n_batch),
        "residual": BatchResidualLearningMPC(ocp, n_batch, np.eye(4), residual_model()),
    }
    results: dict = {"n_batch": n_batch, "steps": steps, "seed": seed, "dt": DT,
                     "sigma": sigma.tolist(), "scenarios": {k: v.tolist() for k, v in sc.items()},
                     "controllers": {}}
    for name, mpc in controllers.items():
        t0 = time.perf_counter()
        X, U, S, times, _ = closed_loop(mpc, sc, steps, sigma)
        wall = time.perf_counter() - t0
        o = outcomes(X, U, S)
        results["controllers"][name] = {
            "backend": mpc.backend,
            "success_rate": float(np.mean(o["success"])),
            "violation_rate": float(np.mean(o["violated"])),
            "violation_step_rate": float(np.mean(o["violation_steps"]) / (steps + 1)),
            "mean_cost": float(np.mean(o["cost"])),
            "median_cost": float(np.median(o["cost"])),
            "solver_failure_rate": float(np.mean(o["solver_failures"]) / steps),
            "wall_time_s": wall,
            "time_per_step_ms": 1e3 * float(np.median(times)),
            "time_per_step_per_instance_us": 1e6 * float(np.median(times)) / n_batch,
            "per_instance": {k: np.asarray(v).tolist() for k, v in o.items()},
            "theta_deg": np.degrees(X[:, :, 1]).tolist(),
            "tip": (X[:, :, 0] + MEAN_TRUE.pole_length * np.sin(X[:, :, 1])).tolist(),
        }
    return results


def table(results: dict) -> str:
    backend = next(iter(results["controllers"].values()))["backend"]
    lines = [f"Monte Carlo: {results['n_batch']} cart-poles, {results['steps']} steps, "
             f"one batched SQP-RTI controller each (backend {backend!r})", "",
             "| controller | success | tip violated (instances) | violated steps | median cost |"
             " solver failures | ms / step (all) | µs / step / instance | wall [s] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results["controllers"].items():
        lines.append(f"| {name} | {100 * r['success_rate']:.1f} % | "
                     f"{100 * r['violation_rate']:.1f} % | "
                     f"{100 * r['violation_step_rate']:.2f} % | {r['median_cost']:.1f} | "
                     f"{100 * r['solver_failure_rate']:.2f} % | {r['time_per_step_ms']:.2f} | "
                     f"{r['time_per_step_per_instance_us']:.0f} | {r['wall_time_s']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="l4acados batch-montecarlo",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--n-batch", type=int, default=64,
                    help=f"cart-poles solved together (default 64; --quick: {QUICK[0]})")
    ap.add_argument("--steps", type=int, default=60,
                    help=f"closed-loop steps of 0.05 s (default 60; --quick: {QUICK[1]})")
    ap.add_argument("--seed", type=int, default=0,
                    help="seed of the pole masses, initial states and process noise (default 0)")
    ap.add_argument("--quick", action="store_true",
                    help=f"{QUICK[0]} instances, {QUICK[1]} steps")
    ap.add_argument("--out", type=Path, default=Path("outputs/montecarlo"),
                    help="output folder (default: ./outputs/montecarlo)")
    args = ap.parse_args(argv)
    n, steps = QUICK if args.quick else (args.n_batch, args.steps)
    window = int(round(1.0 / DT))
    if steps < window or n < 1:
        ap.error(f"expected --steps >= {window} (success is judged over the last second) and "
                 f"--n-batch >= 1, got {steps} and {n}")
    results = run(n, steps, args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    text = table(results)
    (args.out / "montecarlo.md").write_text(text + "\n")
    (args.out / "montecarlo.json").write_text(json.dumps(results))
    _plot(results, args.out / "montecarlo.png")
    sys.stdout.write(text + f"\n\nwrote {args.out}/montecarlo.json, montecarlo.png, "
                     "montecarlo.md\n")
    return 0


def _plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    names = list(results["controllers"])
    fig, axes = plt.subplots(2, len(names), figsize=(6 * len(names), 6.5), sharex=True,
                             squeeze=False)
    for j, name in enumerate(names):
        r = results["controllers"][name]
        th, tip = np.array(r["theta_deg"]), np.array(r["tip"])
        t = results["dt"] * np.arange(th.shape[1])
        ok = np.array(r["per_instance"]["success"], dtype=bool)
        for i in range(th.shape[0]):
            c = "tab:green" if ok[i] else "tab:red"
            axes[0][j].plot(t, th[i], color=c, alpha=0.35, lw=0.8)
            axes[1][j].plot(t, tip[i], color=c, alpha=0.35, lw=0.8)
        for s in (-1, 1):
            axes[1][j].axhline(s * TIP_LIMIT, color="k", ls="--", lw=1)
        axes[0][j].set_title(f"{name}: success {100 * r['success_rate']:.0f} %, tip violated "
                             f"{100 * r['violation_rate']:.0f} %")
        axes[0][j].set_ylabel("pole angle [deg]")
        axes[0][j].set_ylim(-90, 90)
        axes[1][j].set_ylim(-4, 4)
        axes[1][j].set_ylabel("tip position [m]")
        axes[1][j].set_xlabel("time [s]")
    handles = [Line2D([], [], color="tab:green", lw=1.5,
                      label=f"stabilised (|θ| < {SUCCESS_DEG:.0f}° over the last second)"),
               Line2D([], [], color="tab:red", lw=1.5, label="not stabilised"),
               Line2D([], [], color="k", ls="--", lw=1,
                      label=f"tip constraint |p + l sin θ| ≤ {TIP_LIMIT:g} m")]
    for ax in axes[1]:
        ax.legend(handles=handles, loc="lower right", fontsize=8, framealpha=0.9)
    fig.suptitle(f"{results['n_batch']} cart-poles (pole mass 0.4-0.8 kg, noise), one batched "
                 "controller")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
