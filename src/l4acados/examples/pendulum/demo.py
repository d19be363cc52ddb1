"""Cart-pole closed loop: a residual model corrects a wrong pole mass.

The controller's nominal model assumes a pole of 0.1 kg; the real one weighs 0.6 kg.
The residual ``g = F_true(x, u) - F_nominal(x, u)`` (the discrete-time model error over one
step of ``dt = 0.05 s``, as a data-driven model would learn it from Eq. (2)) is handed to
:class:`ResidualLearningMPC` as a black box with batched finite-difference Jacobians
(``z = [x, u]``, ``nz = 5``, ``B = I (4, 4)``). Three controllers stabilise the pole from
30° in closed loop: nominal, nominal + residual, and the exact model. The tip constraint
``|p + l sin θ| <= 2`` is soft (see :func:`cartpole_ocp`): under SQP-RTI (``--rti``, one
QP per step) the nominal controller's wrong model swings the cart into states where a
hard one cannot be met and its QP is infeasible. The demo prints a table and writes
``cartpole.png``, ``cartpole.json`` and ``cartpole.md`` into ``--out``.

Run: ``l4acados pendulum [--out DIR] [--steps N] [--rti] [--linearization external]``
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from l4acados.controllers.residual_learning_mpc import ResidualLearningMPC
from l4acados.examples.pendulum.model import (
    CartPoleParameters,
    cartpole_ocp,
    cartpole_rk4,
    cartpole_rk4_batch,
)
from l4acados.models import FiniteDifferenceResidualModel

NOMINAL = CartPoleParameters(pole_mass=0.1)
TRUE = CartPoleParameters(pole_mass=0.6)
N, TF = 20, 1.0
DT = TF / N


def residual_of(true: CartPoleParameters, nominal: CartPoleParameters):
    """``g(z) = F_true(z) - F_nominal(z)`` over a batch ``z: (N, 5)`` -> ``(N, 4)``."""

    def g(z: np.ndarray) -> np.ndarray:
        X, U = z[:, :4], z[:, 4:]
        return cartpole_rk4_batch(X, U, DT, true) - cartpole_rk4_batch(X, U, DT, nominal)

    return g


def closed_loop(mpc: ResidualLearningMPC, steps: int, x0: np.ndarray, bar=None):
    """``steps`` steps on the true cart-pole; a failed solve is counted and its input
    (acados' last iterate) applied, as a real-time loop has to."""
    xs, us, times, failures = [x0], [], [], 0
    x = x0
    for _ in range(steps):
        t0 = time.perf_counter()
        u = mpc.solve_for_x0(x, raise_on_failure=False)
        times.append(time.perf_counter() - t0)
        failures += mpc.get_stats()["status"] != 0
        x = cartpole_rk4(x, u, DT, TRUE)
        xs.append(x)
        us.append(u)
        if bar is not None:
            bar.update()
    return np.array(xs), np.array(us).reshape(-1, 1), np.array(times), failures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="l4acados pendulum", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("outputs/pendulum"),
                    help="output folder (default: ./outputs/pendulum)")
    ap.add_argument("--steps", type=int, default=60,
                    help="closed-loop steps of 0.05 s per controller (default 60; --quick 15)")
    ap.add_argument("--quick", action="store_true", help="15 steps (tests)")
    ap.add_argument("--rti", action="store_true",
                    help="SQP-RTI (one QP per step) instead of SQP to convergence (default)")
    ap.add_argument("--linearization", choices=["embedded", "external"], default="embedded",
                    help="residual inside acados' dynamics (embedded, default) or affine "
                    "dynamics computed outside (external; paper, Sec. III-A)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.quick and "--steps" not in (argv if argv is not None else sys.argv):
        args.steps = 15
    if args.steps < 1:
        ap.error(f"--steps: expected a positive number of steps, got {args.steps}")
    logging.basicConfig(level=logging.WARNING)
    typ = "SQP_RTI" if args.rti else "SQP"
    x0 = np.array([0.0, np.pi / 6, 0.0, 0.0])
    model = FiniteDifferenceResidualModel(residual_of(TRUE, NOMINAL), input_dim=5, output_dim=4)

    def ocp(par):
        o = cartpole_ocp(par, nlp_solver_type=typ, name="cartpole_demo", soft_tip=True)
        o.solver_options.tol = 1e-6
        o.solver_options.nlp_solver_max_iter = 200
        return o

    lin = args.linearization
    controllers = {
        "nominal (m=0.1)": ResidualLearningMPC(ocp(NOMINAL), linearization=lin),
        "nominal + residual": ResidualLearningMPC(ocp(NOMINAL), np.eye(4), model,
                                                  linearization=lin),
        "exact (m=0.6)": ResidualLearningMPC(ocp(TRUE), linearization=lin),
    }
    Q = np.diag([2e3, 2e3, 1e-2, 1e-2])
    results = {}
    from tqdm.auto import tqdm

    with tqdm(total=len(controllers) * args.steps, desc="closed loop", unit="step",
              disable=args.no_progress, leave=False) as bar:
        for name, mpc in controllers.items():
            X, U, t, failures = closed_loop(mpc, args.steps, x0, bar)
            cost = float(np.mean(np.einsum("ni,ij,nj->n", X, Q, X)) + 1e-2 * np.mean(U**2))
            results[name] = {"X": X, "U": U, "cost": cost, "time_ms": 1e3 * t,
                             "final_angle_deg": float(np.degrees(X[-1, 1])),
                             "failed_solves": int(failures),
                             "stabilised": bool(abs(np.degrees(X[-1, 1])) < 5.0)}
    args.out.mkdir(parents=True, exist_ok=True)
    lines = [f"Cart-pole, pole 0.6 kg, {args.steps} steps of {DT} s from 30°, {typ}, "
             f"{lin} linearization", "",
             "| controller | closed-loop cost | final angle [deg] | stabilised | failed solves "
             "| time/step [ms] |", "|---|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['cost']:.2f} | {r['final_angle_deg']:.3f} | "
                     f"{'yes' if r['stabilised'] else 'no'} | {r['failed_solves']} | "
                     f"{r['time_ms'].mean():.2f} ± {r['time_ms'].std():.2f} |")
    lines += ["", "stabilised: |final angle| < 5°; failed solves: steps whose solve returned "
              "a non-zero acados status (its input was applied all the same)"]
    table = "\n".join(lines)
    (args.out / "cartpole.md").write_text(table + "\n")
    (args.out / "cartpole.json").write_text(json.dumps(
        {n: {"cost": r["cost"], "final_angle_deg": r["final_angle_deg"],
             "stabilised": r["stabilised"], "failed_solves": r["failed_solves"],
             "time_ms_mean": float(r["time_ms"].mean()), "X": r["X"].tolist(),
             "U": r["U"].tolist()} for n, r in results.items()}, indent=1))
    _plot(results, args.out / "cartpole.png")
    sys.stdout.write(table + f"\n\nwrote {args.out}/cartpole.png, cartpole.json, cartpole.md\n")
    return 0


def _plot(results, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # the corrected controller follows the exact one: draw it dashed with markers on top
    styles = [dict(color="tab:red", lw=2.0, zorder=2),
              dict(color="tab:blue", lw=1.6, ls="--", marker="o", ms=3.5, markevery=3, zorder=4),
              dict(color="black", lw=3.0, alpha=0.45, zorder=3)]
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for (name, r), style in zip(results.items(), styles, strict=False):
        t = DT * np.arange(len(r["X"]))
        axes[0].plot(t, np.degrees(r["X"][:, 1]), label=name, **style)
        axes[1].plot(t, r["X"][:, 0], label=name, **style)
        step_style = {k: v for k, v in style.items() if k not in ("marker", "ms", "markevery")}
        axes[2].step(t[:-1], r["U"][:, 0], where="post", label=name, **step_style)
    axes[0].set_ylabel("pole angle [deg]")
    axes[1].set_ylabel("cart position [m]")
    axes[2].set_ylabel("force [N]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(title="controller (plant: pole 0.6 kg)")
    fig.suptitle("Cart-pole with a wrong pole mass: residual learning MPC")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
