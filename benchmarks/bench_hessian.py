r"""Benchmark: SQP with ``hessian_approx="EXACT"`` vs ``"GAUSS_NEWTON"`` where the learned
curvature matters (issue 19).

SQP to tol 1e-8 from a cold start (zero iterate), ``max_iter`` 100, RK4, per model type:

- ``terminal_value``: the damped pendulum ``x = (p, v)``, ``|F| <= 1``, from ``p0 = 2``, a
  short horizon (N = 8, 0.8 s) with a learned terminal value :math:`V(x)` on an EXTERNAL
  terminal cost (``LearnedCost(stage="terminal")``), as the learned terminal cost
  example's value network: under GAUSS_NEWTON the terminal Hessian is the nominal one
  (here ``1e-3 I``), under EXACT it is :math:`\nabla^2 V` (``regularize_method``
  MIRROR: the pendulum's exact Hessian is indefinite);
- ``dynamics``: a double integrator with linear drag, the learned residual on the velocity
  :math:`g = -0.2 v^2 + 0.1 \sin(p) F` (quadratic drag), moved from rest to ``p = 3``
  (N = 20, 2 s, ``|F| <= 5``, heavy terminal weight: large multipliers, so the residual's
  curvature :math:`\pi^\top B_d \nabla^2 g` that GAUSS_NEWTON drops matters).

Models of the same function: ``callable`` (analytic value, Jacobian and user Hessian),
``pytorch`` (an MLP fitted to it, traced Hessian), ``jax`` (the analytic function in
``jax.numpy``, ``jax.hessian``), ``gp`` (an exact GPyTorch GP, RBF, fixed hyperparameters,
fitted to samples; closed-form mean Hessian). Per row: status, SQP iterations, time to the
solution (best of ``--repeats``), the model's share. PASS/MISS: EXACT needs fewer SQP
iterations than GAUSS_NEWTON. Timings on a shared machine are contended: compare the
ratios of one run.

Design measurement (Taylor terms in parameters vs a contracted Hessian
:math:`\sum_i w_i \nabla^2 \ell_i`): per SQP iteration the Taylor block costs writing
``m·d²`` numbers per stage; a contracted block ``d²`` per stage but needs acados'
multipliers first (``get(k, "pi")`` / ``"lam"`` per stage, then the contraction). Both are
timed here on the dynamics problem (``design`` in the JSON).

Writes ``benchmarks/results/bench_hessian[_quick].json`` and ``.png`` (or ``--out``).

    python benchmarks/bench_hessian.py [--quick] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch  # before acados' libraries (see tests/test_batch_benchmark.py)

RESULTS = Path(__file__).resolve().parent / "results"
MODELS = ("callable", "pytorch", "jax", "gp")
CASES = ("terminal_value", "dynamics")


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="one timed solve per row, the MLP fitted to 400 samples")
    p.add_argument("--repeats", type=int, default=None, help="solves per row (default 5)")
    p.add_argument("--out", type=Path, default=None, help="JSON path (PNG beside it)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: on a "
                   "shared machine more threads spin on these small models)")
    p.add_argument("--no-plot", action="store_true")
    args = p.parse_args(argv)
    if args.threads < 1:
        p.error(f"--threads must be >= 1, got {args.threads}")
    if args.repeats is not None and args.repeats < 1:
        p.error(f"--repeats must be >= 1, got {args.repeats}")
    return args


# --------------------------------------------------------------------- the functions
def value_np(x):
    p, v = x[:, 0], x[:, 1]
    return np.stack([8.0 * (1 - np.cos(p)) + 1.5 * v ** 2 + 2.0 * np.sin(p) * v], 1)


def value_jac(x):
    p, v = x[:, 0], x[:, 1]
    J = np.zeros((x.shape[0], 1, 2))
    J[:, 0, 0] = 8.0 * np.sin(p) + 2.0 * np.cos(p) * v
    J[:, 0, 1] = 3.0 * v + 2.0 * np.sin(p)
    return J


def value_hess(x):
    p, v = x[:, 0], x[:, 1]
    H = np.zeros((x.shape[0], 1, 2, 2))
    H[:, 0, 0, 0] = 8.0 * np.cos(p) - 2.0 * np.sin(p) * v
    H[:, 0, 0, 1] = H[:, 0, 1, 0] = 2.0 * np.cos(p)
    H[:, 0, 1, 1] = 3.0
    return H


A_DRAG, B_RES = 0.2, 0.1


def res_np(z):
    p, v, F = z[:, 0], z[:, 1], z[:, 2]
    return np.stack([-A_DRAG * v ** 2 + B_RES * np.sin(p) * F], 1)


def res_jac(z):
    p, v, F = z[:, 0], z[:, 1], z[:, 2]
    J = np.zeros((z.shape[0], 1, 3))
    J[:, 0, 0] = B_RES * np.cos(p) * F
    J[:, 0, 1] = -2 * A_DRAG * v
    J[:, 0, 2] = B_RES * np.sin(p)
    return J


def res_hess(z):
    p, F = z[:, 0], z[:, 2]
    H = np.zeros((z.shape[0], 1, 3, 3))
    H[:, 0, 0, 0] = -B_RES * np.sin(p) * F
    H[:, 0, 1, 1] = -2 * A_DRAG
    H[:, 0, 0, 2] = H[:, 0, 2, 0] = B_RES * np.cos(p)
    return H


FUN = {"terminal_value": (value_np, value_jac, value_hess, 2),
       "dynamics": (res_np, res_jac, res_hess, 3)}
#: sampling boxes (lower, upper) of the fitted models
BOX = {"terminal_value": (np.array([-3.0, -3.0]), np.array([3.0, 3.0])),
       "dynamics": (np.array([-0.5, -1.0, -5.0]), np.array([3.5, 4.0, 5.0]))}


def _jax_fun(case):
    import jax.numpy as jnp

    if case == "terminal_value":
        return lambda x: jnp.stack([8.0 * (1 - jnp.cos(x[0])) + 1.5 * x[1] ** 2
                                    + 2.0 * jnp.sin(x[0]) * x[1]])
    return lambda z: jnp.stack([-A_DRAG * z[1] ** 2 + B_RES * jnp.sin(z[0]) * z[2]])


def _samples(case, n, seed):
    d = FUN[case][3]
    rng = np.random.default_rng(seed)
    lo, hi = BOX[case]
    Z = lo + (hi - lo) * rng.uniform(0, 1, (n, d))
    return Z, FUN[case][0](Z)[:, 0]


def _fit_mlp(case, steps, samples=2000):
    torch.manual_seed(0)
    Z, y = _samples(case, samples, 1)
    net = torch.nn.Sequential(torch.nn.Linear(Z.shape[1], 32), torch.nn.Tanh(),
                              torch.nn.Linear(32, 32), torch.nn.Tanh(),
                              torch.nn.Linear(32, 1)).double()
    Zt, yt = torch.from_numpy(Z), torch.from_numpy(y)[:, None]
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(steps):
        opt.zero_grad()
        loss = torch.mean((net(Zt) - yt) ** 2)
        loss.backward()
        opt.step()
    return net.eval(), float(loss.detach()) / float(torch.var(yt))


def _gp(case):
    import gpytorch

    Z, y = _samples(case, 150, 2)
    x, t = torch.from_numpy(Z), torch.from_numpy(y)

    class GP(gpytorch.models.ExactGP):
        def __init__(self, x, y, lik):
            super().__init__(x, y, lik)
            self.mean_module = gpytorch.means.ZeroMean()
            self.covar_module = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[1]))

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                             self.covar_module(x))

    lik = gpytorch.likelihoods.GaussianLikelihood().double()
    gp = GP(x, t, lik).double()
    with torch.no_grad():
        gp.covar_module.base_kernel.lengthscale = torch.tensor(0.4 * (BOX[case][1]
                                                                      - BOX[case][0]))
        gp.covar_module.outputscale = float(np.var(y)) * 2
        lik.noise = 1e-4
    return gp.eval(), lik.eval()


def make_model(kind, case, quick):
    from l4acados.models import (
        CallableResidualModel,
        GPyTorchResidualModel,
        JAXResidualModel,
        PyTorchResidualModel,
    )

    fun, jac, hess, d = FUN[case]
    if kind == "callable":
        return CallableResidualModel(fun, jac, hessian=hess, input_dim=d, output_dim=1), None
    if kind == "pytorch":
        # quick mode (the test): the fit on a fifth of the samples (it was most of the run
        # time; the claim rests on the analytic model, the MLP's rows report their fit)
        net, rel = _fit_mlp(case, 1500, samples=400 if quick else 2000)
        return PyTorchResidualModel(net), rel
    if kind == "jax":
        return JAXResidualModel(_jax_fun(case), input_dim=d, output_dim=1), None
    gp, lik = _gp(case)
    return GPyTorchResidualModel(gp, lik), None


# --------------------------------------------------------------------------- the OCPs
def _ocp(case, hessian_approx):
    import casadi as ca

    from l4acados import acados_template

    at = acados_template()
    ocp = at.AcadosOcp()
    m = at.AcadosModel()
    m.name = f"bh_{case}_{hessian_approx}".lower()
    m.x, m.u, m.xdot = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("xdot", 2)
    ocp.model = m
    N, tf = (8, 0.8) if case == "terminal_value" else (20, 2.0)
    ocp.dims.N = N
    c = ocp.cost
    c.cost_type = "NONLINEAR_LS"
    m.cost_y_expr = ca.vertcat(m.x, m.u)
    con = ocp.constraints
    if case == "terminal_value":
        m.f_expl_expr = ca.vertcat(m.x[1], m.u[0] - 0.8 * ca.sin(m.x[0]) - 0.1 * m.x[1])
        c.W, c.yref = np.diag([1.0, 0.1, 0.05]), np.zeros(3)
        c.cost_type_e = "EXTERNAL"
        m.cost_expr_ext_cost_e = 0.5e-3 * ca.sumsqr(m.x)
        x0, umax, reg = np.array([2.0, 0.0]), 1.0, "MIRROR"
    else:  # a double integrator with linear drag; the learned residual: quadratic drag
        m.f_expl_expr = ca.vertcat(m.x[1], m.u[0] - 0.1 * m.x[1])
        c.W, c.yref = np.diag([1.0, 0.1, 0.1]), np.array([3.0, 0.0, 0.0])
        c.cost_type_e = "NONLINEAR_LS"
        m.cost_y_expr_e = m.x
        c.W_e, c.yref_e = np.diag([100.0, 100.0]), np.array([3.0, 0.0])
        x0, umax, reg = np.zeros(2), 5.0, "NO_REGULARIZE"
    m.f_impl_expr = m.xdot - m.f_expl_expr
    con.lbu, con.ubu, con.idxbu = np.array([-umax]), np.array([umax]), np.array([0])
    con.x0 = x0
    so = ocp.solver_options
    so.tf = tf
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.integrator_type = "ERK"
    so.sim_method_num_stages, so.sim_method_num_steps = 4, 1
    so.nlp_solver_type = "SQP"
    so.hessian_approx = hessian_approx
    so.regularize_method = reg
    so.nlp_solver_max_iter = 100
    so.tol = 1e-8
    return ocp, x0


def _controller(case, model, hessian_approx):
    from l4acados import ResidualLearningMPC
    from l4acados.learned import LearnedCost

    ocp, x0 = _ocp(case, hessian_approx)
    if case == "terminal_value":
        mpc = ResidualLearningMPC(ocp, terms=[LearnedCost(model, stage="terminal")],
                                  use_cython=False)
    else:
        mpc = ResidualLearningMPC(ocp, B=np.array([[0.0], [1.0]]), residual_model=model,
                                  use_cython=False)
    for f in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
        mpc.options_set(f, 1e-8)
    return mpc, x0


def _cold(mpc):
    N = mpc.N
    for k in range(N + 1):
        mpc.set(k, "x", np.zeros(2))
        mpc.set(k, "lam", np.zeros_like(mpc.get(k, "lam")))
    for k in range(N):
        mpc.set(k, "u", np.zeros(1))
        mpc.set(k, "pi", np.zeros(2))


def run_row(case, kind, hessian_approx, model, repeats):
    mpc, x0 = _controller(case, model, hessian_approx)
    best, st, it, t_model = np.inf, None, None, None
    _cold(mpc)
    mpc.solve_for_x0(x0, raise_on_failure=False)  # warm-up: tracing, JIT compilation
    for _ in range(repeats):
        _cold(mpc)
        t0 = time.perf_counter()
        mpc.solve_for_x0(x0, raise_on_failure=False)
        t = time.perf_counter() - t0
        stats = mpc.get_stats()
        st, it = int(stats["status"]), int(stats["sqp_iter"])
        if t < best:
            best, t_model = t, float(stats.get("time_residual_model", np.nan))
    return {"case": case, "model": kind, "hessian_approx": hessian_approx, "status": st,
            "sqp_iter": it, "time_s": best, "time_model_s": t_model}, mpc


def design_measurement(mpc, rounds=200):
    """Per SQP iteration: writing the Taylor block (m·d² per stage) vs reading the
    multipliers and contracting to a d² block (what custom-Hessian hooks would need)."""
    N, m, d = mpc.N, 1, mpc.nz
    H = np.random.default_rng(0).standard_normal((N, m, d, d))
    P = np.zeros((N, m * d * d + 8))
    Pc = np.zeros((N, d * d + 8))
    B = np.array([[0.0], [1.0]])
    t0 = time.perf_counter()
    for _ in range(rounds):
        P[:, 8:] = H.reshape(N, -1)
    taylor = (time.perf_counter() - t0) / rounds
    t0 = time.perf_counter()
    for _ in range(rounds):
        pi = np.array([mpc.get(k, "pi") for k in range(N)])  # acados' multipliers
        w = pi @ B  # (N, m)
        Pc[:, 8:] = np.einsum("nm,nmij->nij", w, H).reshape(N, -1)
    contracted = (time.perf_counter() - t0) / rounds
    return {"taylor_pack_s": taylor, "contracted_read_and_pack_s": contracted,
            "taylor_params_per_stage": m * d * d, "contracted_params_per_stage": d * d}


def main(argv=None) -> int:
    args = _parse(argv)
    torch.set_num_threads(args.threads)
    repeats = args.repeats or (1 if args.quick else 5)
    rows, fits = [], {}
    design = None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        def tqdm(x, **_):
            return x
    jobs = [(c, k) for c in CASES for k in MODELS]
    for case, kind in tqdm(jobs, desc="bench_hessian", file=sys.stderr):
        model, rel = make_model(kind, case, args.quick)
        if rel is not None:
            fits[f"{case}/{kind}"] = rel
        for ha in ("GAUSS_NEWTON", "EXACT"):
            row, mpc = run_row(case, kind, ha, model, repeats)
            rows.append(row)
            if case == "dynamics" and kind == "callable" and ha == "EXACT":
                design = design_measurement(mpc, 50 if args.quick else 500)
    print(f"{'case':16s} {'model':9s} {'GN iter':>8s} {'EX iter':>8s} {'GN ms':>8s} "
          f"{'EX ms':>8s}  fewer iterations with EXACT")
    verdicts = []
    for case, kind in jobs:
        gn, ex = [next(r for r in rows if r["case"] == case and r["model"] == kind
                       and r["hessian_approx"] == h) for h in ("GAUSS_NEWTON", "EXACT")]
        ok = ex["status"] == 0 and (gn["status"] != 0 or ex["sqp_iter"] < gn["sqp_iter"])
        verdicts.append(ok)
        print(f"{case:16s} {kind:9s} {gn['sqp_iter']:8d} {ex['sqp_iter']:8d} "
              f"{1e3 * gn['time_s']:8.1f} {1e3 * ex['time_s']:8.1f}  "
              f"{'PASS' if ok else 'MISS'} (status GN {gn['status']}, EXACT {ex['status']})")
    if design is not None:
        print(f"design: Taylor block {1e6 * design['taylor_pack_s']:.1f} us/iteration "
              f"({design['taylor_params_per_stage']} per stage) vs contracted "
              f"{1e6 * design['contracted_read_and_pack_s']:.1f} us/iteration "
              f"(multipliers read + contraction, {design['contracted_params_per_stage']} per "
              "stage)")
    print(f"targets: {sum(verdicts)}/{len(verdicts)} PASS")
    out = args.out or RESULTS / ("bench_hessian_quick.json" if args.quick
                                 else "bench_hessian.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"python": platform.python_version(), "machine": platform.machine(),
            "torch_threads": args.threads,
            "repeats": repeats, "quick": bool(args.quick), "tol": 1e-8,
            "mlp_relative_mse": fits, "note": "shared machine: timings contended"}
    out.write_text(json.dumps({"meta": meta, "rows": rows, "design": design,
                               "pass": verdicts}, indent=1))
    if not args.no_plot:
        _plot(rows, out.with_suffix(".png"))
    print(f"wrote {out}")
    return 0


def _plot(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    labels = [f"{c}\n{k}" for c in CASES for k in MODELS]
    xs = np.arange(len(labels))
    for ax, key, title in ((axes[0], "sqp_iter", "SQP iterations to tol 1e-8"),
                           (axes[1], "time_s", "time to solution [ms]")):
        for j, ha in enumerate(("GAUSS_NEWTON", "EXACT")):
            vals = [next(r[key] for r in rows if r["case"] == c and r["model"] == k
                         and r["hessian_approx"] == ha) for c in CASES for k in MODELS]
            vals = np.array(vals, dtype=float) * (1e3 if key == "time_s" else 1)
            ax.bar(xs + (j - 0.5) * 0.4, vals, 0.4, label=ha)
        ax.set_xticks(xs, labels, fontsize=7)
        ax.set_title(title)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
