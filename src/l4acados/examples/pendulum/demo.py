"""Cart-pole closed loop: a residual model corrects a wrong pole mass.

The controller's nominal model assumes a pole of 0.1 kg; the real one weighs 0.6 kg.
The residual ``g = F_true(x, u) - F_nominal(x, u)`` (the discrete-time model error, as a
data-driven model would learn it from Eq. (2)) is handed to :class:`ResidualLearningMPC`
as a black box with batched finite-difference Jacobians. Three controllers stabilise the
pole from 30° in closed loop: nominal, nominal + residual, and the exact model. The demo
prints a table and writes ``cartpole.png`` and ``cartpole.json`` into ``--out``.

Run: ``l4acados pendulum [--out DIR] [--steps N] [--rti]``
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


def closed_loop(mpc: ResidualLearningMPC, steps: int, x0: np.ndarray):
    xs, us, times = [x0], [], []
    x = x0
    for _ in range(steps):
        t0 = time.perf_counter()
        u = mpc.solve_for_x0(x)
        times.append(time.perf_counter() - t0)
        x = cartpole_rk4(x, u, DT, TRUE)
        xs.append(x)
        us.append(u)
    return np.array(xs), np.array(us).reshape(-1, 1), np.array(times)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="l4acados pendulum", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("outputs/pendulum"))
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--rti", action="store_true", help="SQP-RTI instead of SQP")
    ap.add_argument("--linearization", choices=["embedded", "external"], default="embedded")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    typ = "SQP_RTI" if args.rti else "SQP"
    x0 = np.array([0.0, np.pi / 6, 0.0, 0.0])
    model = FiniteDifferenceResidualModel(residual_of(TRUE, NOMINAL), input_dim=5, output_dim=4)

    def ocp(par):
        o = cartpole_ocp(par, nlp_solver_type=typ, name="cartpole_demo")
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
    for name, mpc in controllers.items():
        X, U, t = closed_loop(mpc, args.steps, x0)
        cost = float(np.mean(np.einsum("ni,ij,nj->n", X, Q, X)) + 1e-2 * np.mean(U**2))
        results[name] = {"X": X, "U": U, "cost": cost, "time_ms": 1e3 * t,
                         "final_angle_deg": float(np.degrees(X[-1, 1]))}
    args.out.mkdir(parents=True, exist_ok=True)
    lines = ["| controller | closed-loop cost | final angle [deg] | time/step [ms] |",
             "|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['cost']:.2f} | {r['final_angle_deg']:.3f} | "
                     f"{r['time_ms'].mean():.2f} ± {r['time_ms'].std():.2f} |")
    table = "\n".join(lines)
    (args.out / "cartpole.md").write_text(table + "\n")
    (args.out / "cartpole.json").write_text(json.dumps(
        {n: {"cost": r["cost"], "final_angle_deg": r["final_angle_deg"],
             "time_ms_mean": float(r["time_ms"].mean()), "X": r["X"].tolist(),
             "U": r["U"].tolist()} for n, r in results.items()}, indent=1))
    _plot(results, args.out / "cartpole.png")
    sys.stdout.write(table + f"\n\nwrote {args.out}/cartpole.png, cartpole.json, cartpole.md\n")
    return 0


def _plot(results, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for name, r in results.items():
        t = DT * np.arange(len(r["X"]))
        axes[0].plot(t, np.degrees(r["X"][:, 1]), label=name)
        axes[1].plot(t, r["X"][:, 0], label=name)
        axes[2].step(t[:-1], r["U"][:, 0], where="post", label=name)
    axes[0].set_ylabel("pole angle [deg]")
    axes[1].set_ylabel("cart position [m]")
    axes[2].set_ylabel("force [N]")
    axes[2].set_xlabel("time [s]")
    axes[0].legend()
    fig.suptitle("Cart-pole with a wrong pole mass: residual learning MPC")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
