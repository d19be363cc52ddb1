r"""Benchmark: covariance propagation + constraint tightening in C (BLASFEO custom update)
versus the numpy reference, per SQP-RTI iteration of zero-order GP-MPC.

Problem: nx = 9 (three damped, coupled pendulum-like joints with a filtered state each),
nu = 3, residual output nd = 3 (``B_d`` onto the joint accelerations) with a state-dependent
diagonal predictive covariance, ERK4 nominal model, bounds on joint angles and inputs and
one nonlinear (disc) constraint, all tightened; N in {10, 30, 100}.

Per configuration and backend, a closed loop of SQP-RTI iterations is run on the
mean-residual plant, and the time of the tightening (``time_hooks`` of ``get_stats``) and
of the whole iteration (``time_total``) are recorded. Targets: numpy / C >= 10x and the C
share of the iteration <= 5 %.

    python benchmarks/bench_zogpmpc.py [--quick] [--horizons 10 30 100] [--steps 300] [--no-plot]

Writes ``benchmarks/results/bench_zogpmpc.{json,md,png}`` (or into ``--out``; the figure:
per horizon the tightening's time with the C and the numpy backend, the ratio numpy / C
against its 10x target and the C share of the iteration against its 5 % target;
``--no-plot``: no PNG).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import casadi as ca
import numpy as np
from tqdm import tqdm

from l4acados import ZeroOrderGPMPC, acados_template
from l4acados.models import CallableResidualModel
from l4acados.uncertainty import constraint_backoffs, propagate_covariances

NX, NU, ND = 9, 3, 3
DT = 0.05
B_D = np.vstack([np.zeros((3, 3)), np.eye(3), np.zeros((3, 3))])
SIGMA0 = 0.02


def ode(x, u):
    q, qd, s = x[0:3], x[3:6], x[6:9]
    qdd = -ca.sin(q) - 0.2 * qd + u + 0.1 * s
    coupling = ca.vertcat(q[1] - q[0], q[2] - q[1], q[0] - q[2])
    return ca.vertcat(qd, qdd + 0.1 * coupling, -s + 0.5 * q)


def residual(z):
    q, u = z[:, 0:3], z[:, 9:12]
    return 0.05 * np.sin(q) + 0.02 * u


def residual_jac(z):
    J = np.zeros((z.shape[0], ND, NX + NU))
    i = np.arange(3)
    J[:, i, i] = 0.05 * np.cos(z[:, 0:3])
    J[:, i, 9 + i] = 0.02
    return J


def residual_cov(z):
    v = SIGMA0**2 * (1.0 + 0.1 * z[:, 0:3] ** 2)
    C = np.zeros((z.shape[0], ND, ND))
    i = np.arange(3)
    C[:, i, i] = v
    return C


def make_ocp(N: int):
    at = acados_template()
    ocp = at.AcadosOcp()
    m = at.AcadosModel()
    m.name = f"bench_zo_n{N}"
    x, u, xdot = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("xdot", NX)
    m.x, m.u, m.xdot = x, u, xdot
    f = ode(x, u)
    m.f_expl_expr, m.f_impl_expr = f, xdot - f
    m.con_h_expr = x[0] ** 2 + x[1] ** 2
    ocp.model = m
    ocp.dims.N = N
    ocp.cost.cost_type = ocp.cost.cost_type_e = "LINEAR_LS"
    ocp.cost.W = np.diag([10.0] * 3 + [0.1] * 3 + [0.01] * 3 + [0.01] * 3)
    ocp.cost.W_e = np.diag([10.0] * 3 + [0.1] * 3 + [0.01] * 3)
    ocp.cost.Vx = np.vstack([np.eye(NX), np.zeros((NU, NX))])
    ocp.cost.Vu = np.vstack([np.zeros((NX, NU)), np.eye(NU)])
    ocp.cost.Vx_e = np.eye(NX)
    ocp.cost.yref = np.r_[0.6 * np.ones(3), np.zeros(9)]
    ocp.cost.yref_e = np.r_[0.6 * np.ones(3), np.zeros(6)]
    c = ocp.constraints
    c.idxbx = np.arange(3)
    c.lbx, c.ubx = -0.8 * np.ones(3), 0.5 * np.ones(3)
    c.idxbx_e = np.arange(3)
    c.lbx_e, c.ubx_e = -0.8 * np.ones(3), 0.5 * np.ones(3)
    c.idxbu = np.arange(3)
    c.lbu, c.ubu = -3.0 * np.ones(3), 3.0 * np.ones(3)
    c.lh, c.uh = np.array([-1.0]), np.array([0.45])
    c.x0 = np.zeros(NX)
    so = ocp.solver_options
    so.tf = N * DT
    so.integrator_type = "ERK"
    so.sim_method_num_stages, so.sim_method_num_steps = 4, 1
    so.nlp_solver_type = "SQP_RTI"
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.hessian_approx = "GAUSS_NEWTON"
    zd = at.ZoroDescription()
    zd.P0_mat = np.zeros((NX, NX))
    zd.W_mat = 1e-6 * np.eye(NX)
    K = np.zeros((NU, NX))
    K[:, 0:3] = -1.0 * np.eye(3)
    K[:, 3:6] = -0.5 * np.eye(3)
    zd.fdbk_K_mat = K
    zd.idx_lbx_t = zd.idx_ubx_t = [0, 1, 2]
    zd.idx_lbu_t = zd.idx_ubu_t = [0, 1, 2]
    zd.idx_uh_t = [0]
    zd.idx_ubx_e_t = [0, 1, 2]
    ocp.zoro_description = zd
    return ocp


def make_controller(N: int, backend: str, cache_dir) -> ZeroOrderGPMPC:
    model = CallableResidualModel(residual, residual_jac, covariance=residual_cov,
                                  input_dim=NX + NU, output_dim=ND)
    return ZeroOrderGPMPC(make_ocp(N), B_D, model, probability=0.9, backend=backend,
                          cache_dir=cache_dir)


def plant_step(mpc: ZeroOrderGPMPC, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    F = mpc.nominal.F
    z = np.r_[x, u][None]
    return np.asarray(F(x, u, np.zeros(0), DT)).ravel() + B_D @ residual(z)[0]


def run_loop(mpc: ZeroOrderGPMPC, steps: int, warmup: int, desc: str) -> dict[str, np.ndarray]:
    x = np.zeros(NX)
    hooks, totals, qp = [], [], []
    for i in tqdm(range(steps + warmup), desc=desc, leave=False):
        u = mpc.solve_for_x0(x, raise_on_failure=False)
        st = mpc.get_stats()
        if i >= warmup:
            hooks.append(st["time_hooks"])
            totals.append(st["time_total"])
            qp.append(st["time_feedback"])
        x = plant_step(mpc, x, u)
    return {"hook": np.array(hooks), "total": np.array(totals), "qp": np.array(qp)}


def numpy_math_only(N: int, repeats: int) -> float:
    """Median seconds of the bare numpy maths (no acados get/set) for one iteration."""
    rng = np.random.default_rng(0)
    A = np.eye(NX)[None] + 0.05 * rng.standard_normal((N, NX, NX))
    B = 0.05 * rng.standard_normal((N, NX, NU))
    K = 0.1 * rng.standard_normal((NU, NX))
    Sd = np.tile(SIGMA0**2 * np.eye(ND), (N, 1, 1))
    W = 1e-6 * np.eye(NX)
    C = rng.standard_normal((N - 1, 1, NX))
    D = rng.standard_normal((N - 1, 1, NU))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        S = propagate_covariances(A, B, K, Sd, B_D, W, None, np.zeros((NX, NX)))
        np.sqrt(np.maximum(np.diagonal(S[1:N], axis1=1, axis2=2)[:, :3], 0))
        KSK = K[None] @ S[:N] @ K.T[None]
        np.sqrt(np.maximum(np.diagonal(KSK, axis1=1, axis2=2), 0))
        constraint_backoffs(S[1:N], C, D, K, 1.28)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def _plot(rows: list[dict], steps: int, path: Path) -> None:
    """Per horizon: the tightening's median time per iteration, C vs numpy (and the bare
    numpy maths, the whole C iteration for scale); the ratio numpy / C against its target;
    the C share of the iteration against its target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(14, 4.2))
    Ns = [r["N"] for r in rows]
    x = np.arange(len(rows))
    bars = (("c_us", "C (BLASFEO custom update)", "tab:blue"),
            ("numpy_us", "numpy backend", "tab:orange"),
            ("numpy_math_only_us", "numpy maths only (no acados get/set)", "tab:purple"),
            ("iteration_c_us", "whole iteration (C backend)", "tab:gray"))
    for j, (key, label, color) in enumerate(bars):
        ax0.bar(x + (j - 1.5) * 0.2, [r[key] for r in rows], 0.2, label=label, color=color)
    ax0.set_yscale("log")
    top = max(max(r[k] for k, _, _ in bars) for r in rows)
    ax0.set_ylim(top=30 * top)  # room for the legend
    ax0.set(ylabel="time per SQP-RTI iteration [µs] (median)",
            title="covariance propagation + tightening")
    ax0.legend(fontsize=7, loc="upper left")
    ax1.bar(x, [r["ratio"] for r in rows], 0.5,
            color=["tab:green" if r["pass_ratio"] else "tab:red" for r in rows])
    ax1.axhline(10.0, color="k", ls=":", lw=1, label="target ≥ 10x")
    ax1.set_ylim(0, 1.2 * max(10.0, *(r["ratio"] for r in rows)))
    ax1.set(ylabel="numpy / C [-]", title="speed-up of the C backend")
    ax1.legend(fontsize=7)
    ax2.bar(x, [100 * r["share_c"] for r in rows], 0.5,
            color=["tab:green" if r["pass_share"] else "tab:red" for r in rows])
    ax2.axhline(5.0, color="k", ls=":", lw=1, label="target ≤ 5 %")
    ax2.set_ylim(0, 1.3 * max(5.0, *(100 * r["share_c"] for r in rows)))
    ax2.set(ylabel="C tightening / whole iteration [%]", title="share of the iteration (C)")
    ax2.legend(fontsize=7)
    for ax in (ax0, ax1, ax2):
        ax.set_xticks(x, [str(n) for n in Ns])
        ax.set_xlabel("horizon N [stages]")
    fig.suptitle(f"zero-order GP-MPC, nx={NX}, nu={NU}, nd={ND}: medians over {steps} "
                 "iterations (green: target met, red: missed)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short loops (smoke mode)")
    ap.add_argument("--horizons", type=int, nargs="+", default=[10, 30, 100])
    ap.add_argument("--steps", type=int, default=300, help="measured RTI iterations")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    ap.add_argument("--cache-dir", type=Path, default=None, help="solver build cache")
    ap.add_argument("--no-plot", action="store_true", help="write no PNG")
    args = ap.parse_args(argv)
    steps = 30 if args.quick else args.steps
    warmup = 5 if args.quick else 20
    rows = []
    for N in args.horizons:
        t0 = time.perf_counter()
        ctrl_c = make_controller(N, "c", args.cache_dir)
        build_s = time.perf_counter() - t0
        ctrl_np = make_controller(N, "numpy", args.cache_dir)
        res_c = run_loop(ctrl_c, steps, warmup, f"N={N} C")
        res_np = run_loop(ctrl_np, steps, warmup, f"N={N} numpy")
        math_np = numpy_math_only(N, 50 if args.quick else 200)
        hook_c, hook_np = float(np.median(res_c["hook"])), float(np.median(res_np["hook"]))
        total_c = float(np.median(res_c["total"]))
        row = {"N": N, "nx": NX, "nu": NU, "nd": ND, "steps": steps,
               "build_or_load_s": build_s,
               "c_us": 1e6 * hook_c, "numpy_us": 1e6 * hook_np,
               "numpy_math_only_us": 1e6 * math_np,
               "iteration_c_us": 1e6 * total_c,
               "iteration_numpy_us": 1e6 * float(np.median(res_np["total"])),
               "qp_us": 1e6 * float(np.median(res_c["qp"])),
               "ratio": hook_np / hook_c, "share_c": hook_c / total_c}
        row["pass_ratio"] = row["ratio"] >= 10.0
        row["pass_share"] = row["share_c"] <= 0.05
        rows.append(row)
    lines = ["| N | C [µs] | numpy [µs] | numpy maths only [µs] | ratio numpy/C | "
             "iteration (C) [µs] | C share | ratio ≥ 10x | share ≤ 5 % |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['N']} | {r['c_us']:.1f} | {r['numpy_us']:.1f} | "
                     f"{r['numpy_math_only_us']:.1f} | {r['ratio']:.1f}x | "
                     f"{r['iteration_c_us']:.0f} | {100 * r['share_c']:.1f} % | "
                     f"{'PASS' if r['pass_ratio'] else 'MISS'} | "
                     f"{'PASS' if r['pass_share'] else 'MISS'} |")
    table = "\n".join(lines)
    header = (f"zero-order GP-MPC tightening per SQP-RTI iteration, nx={NX}, nu={NU}, nd={ND} "
              f"(medians over {steps} iterations; {platform.processor() or platform.machine()})")
    print(header)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_zogpmpc.md").write_text(header + "\n\n" + table + "\n")
    (args.out / "bench_zogpmpc.json").write_text(json.dumps(
        {"quick": args.quick, "python": platform.python_version(), "rows": rows}, indent=2))
    print(f"wrote {args.out / 'bench_zogpmpc.md'} and bench_zogpmpc.json")
    if not args.no_plot:
        _plot(rows, steps, args.out / "bench_zogpmpc.png")
        print(f"wrote {args.out / 'bench_zogpmpc.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
