r"""Autonomous miniature racing with zoGPMPC: the study of the paper's Sec. IV-B, Table I.

Rows (``--rows``, keys below), all measured in one command on this machine:

=====================  ==============================================================
key                    controller
=====================  ==============================================================
``exact-rti``          MPCC with the exact (ground-truth) model, SQP-RTI
``nominal-rti``        MPCC with the nominal model (RWD, over-estimated grip), SQP-RTI
``zo-d0-rti``          zoGPMPC, exact GP without data (the prior), SQP-RTI
``zo-d400-rti``        zoGPMPC, exact GP, 400 random points of the ``zo-d0-rti`` run
``zo-ind400-rti``      zoGPMPC, subset-of-regressors GP (10 inducing points), same data
``zo-online100-rti``   zoGPMPC, exact GP learning online, at most 100 points
``exact-sqp``          as ``exact-rti`` with SQP (tol 1e-4, at most 30 iterations)
``nominal-sqp``        as ``nominal-rti`` with SQP
``zo-d0-sqp``          as ``zo-d0-rti`` with SQP (zero-order covariance updates)
``zo-d400-sqp``        as ``zo-d400-rti`` with SQP
``cautious-d400-sqp``  cautious GP-MPC: covariances fixed per sampling time, SQP
=====================  ==============================================================

Pipeline: the GP hyperparameters are fitted (GPyTorch, exact marginal likelihood) on the
transitions of the ``nominal-rti`` run; the ``D = 400`` rows use 400 random transitions
of the ``zo-d0-rti`` run, as in the paper. Runs a requested row depends on are run
even if not requested (and then not shown in the table).

Columns: computation time per sampling time, total / preparation / feedback, mean ± std
[ms] (preparation: everything before the state is measured: residual model, parameters,
acados linearization, covariance propagation, data updates; feedback: the QP, for SQP all
further iterations), mean closed-loop stage cost, laps in ``--steps`` steps at 30 Hz,
crashed (``|e_c| > w/2`` at some step), and extra columns: SQP iterations, max ``|e_c|``.

Outputs in ``--out`` (default ``./outputs/race_car``): ``table.md``, ``table.json``,
``fig4_distance.png``, ``fig5_trajectories.png``, ``tube.png`` (the first seed's runs),
``tasks.jsonl`` (every finished task, written at once) and ``study.log``.

The rows run as a study (:mod:`l4acados.study`, tasks in :mod:`.tasks`): ``--seeds S``
repeats every row over the seeds ``--seed .. --seed + S - 1`` (process noise, data
selection, with ``--x0-spread`` the initial lateral offset) and the table then gives
mean ± std [95 % confidence interval] over seeds, crashes as ``k/S`` and, next to the
target ``1 - p``, the empirical violation rate of each side of the tightened track
constraint. ``--workers K`` runs the tasks on K local processes, ``--ray [ADDRESS]`` on Ray;
the results (timings aside) are the same however they run. With several tasks side by
side on few cores the timing columns are slower than a serial run's: take timings from a
serial run (the default) on an idle machine. ``--resume`` continues an interrupted study.

Usage::

    l4acados race --demo                      # representative subset, a few minutes
    l4acados race                             # all rows, N_sim = 3000 (long)
    l4acados race --quick --out /tmp/race     # the test suite's short run
    l4acados race --rows exact-rti,zo-d0-rti --steps 600
    l4acados race --seeds 20 --workers 8      # Monte Carlo over 20 seeds, 8 processes
    l4acados race --seeds 20 --ray auto       # the same on a running Ray cluster
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import platform
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from l4acados.examples.race_car.closed_loop import ClosedLoopResult, run_closed_loop
from l4acados.examples.race_car.controller import MPCCConfig, mpcc_ocp, zoro_description
from l4acados.examples.race_car.model import (
    CarParameters,
    CarSimulator,
    nominal_parameters,
    rk4_function,
    true_parameters,
)
from l4acados.examples.race_car.track import Track, default_track

__all__ = ["ROWS", "Row", "StudyConfig", "main", "run_study"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Row:
    """One configuration of Table I."""

    key: str
    name: str
    optimizer: Literal["SQP-RTI", "SQP"]
    model: Literal["exact", "nominal"] = "nominal"
    gp: Literal["exact", "inducing", "exact/online"] | None = None
    D: int | None = None  #: training points (online: the maximum)
    covariance: Literal["zero-order", "fixed"] | None = None


ROWS: dict[str, Row] = {r.key: r for r in [
    Row("exact-rti", "Exact model", "SQP-RTI", model="exact"),
    Row("nominal-rti", "Nominal model", "SQP-RTI"),
    Row("zo-d0-rti", "zoGPMPC", "SQP-RTI", gp="exact", D=0, covariance="zero-order"),
    Row("zo-d400-rti", "zoGPMPC", "SQP-RTI", gp="exact", D=400, covariance="zero-order"),
    Row("zo-ind400-rti", "zoGPMPC", "SQP-RTI", gp="inducing", D=400, covariance="zero-order"),
    Row("zo-online100-rti", "zoGPMPC", "SQP-RTI", gp="exact/online", D=100,
        covariance="zero-order"),
    Row("exact-sqp", "Exact model", "SQP", model="exact"),
    Row("nominal-sqp", "Nominal model", "SQP"),
    Row("zo-d0-sqp", "zoGPMPC", "SQP", gp="exact", D=0, covariance="zero-order"),
    Row("zo-d400-sqp", "zoGPMPC", "SQP", gp="exact", D=400, covariance="zero-order"),
    Row("cautious-d400-sqp", "Cautious GPMPC", "SQP", gp="exact", D=400, covariance="fixed"),
]}
QUICK_ROWS = ("exact-rti", "nominal-rti", "zo-d0-rti", "zo-d400-rti", "zo-ind400-rti",
              "zo-online100-rti", "exact-sqp")
DEMO_ROWS = ("exact-rti", "nominal-rti", "zo-d0-rti", "zo-d400-rti", "zo-online100-rti",
             "exact-sqp")
# rows whose runs feed others: hyperparameters from the nominal run, D=400 from D=0
_DEPENDS = {"hyper": "nominal-rti", "d400": "zo-d0-rti"}


@dataclass(frozen=True)
class StudyConfig:
    """Settings shared by all rows."""

    steps: int = 3000  #: N_sim
    seed: int = 0  #: process noise and data selection
    probability: float = 0.99  #: per-stage satisfaction probability of the track bound
    grip_factor: float = 1.3  #: nominal model's grip over-estimate
    noise_std: tuple[float, float, float] = (0.01, 0.01, 0.1)  #: w on (v_x, v_y, ω)
    gp_iterations: int = 100
    gp_fit_points: int = 300
    progress: bool = True
    use_cython: bool = True


def _needed(keys: Sequence[str]) -> list[str]:
    """``keys`` plus the runs they depend on, in execution order."""
    order = list(ROWS)
    need = set(keys)
    if any(ROWS[k].gp is not None for k in keys):
        need.add(_DEPENDS["hyper"])
    if any(ROWS[k].D == 400 for k in keys):
        need.add(_DEPENDS["d400"])
    return [k for k in order if k in need]


class _Study:
    """Runs rows, sharing the track, the configuration, the data and the hyperparameters."""

    def __init__(self, cfg: StudyConfig, mpcc: MPCCConfig, track: Track,
                 cache_dir: str | os.PathLike | None):
        self.cfg, self.mpcc, self.track, self.cache_dir = cfg, mpcc, track, cache_dir
        self.true = true_parameters()
        self.nominal = nominal_parameters(cfg.grip_factor)
        self.results: dict[str, ClosedLoopResult] = {}
        self.hyper = None
        self.fit_seconds = 0.0

    # --------------------------------------------------------------- controllers
    def _ocp(self, row: Row):
        kind = "SQP_RTI" if row.optimizer == "SQP-RTI" else "SQP"
        return mpcc_ocp(self.track, self.mpcc, nlp_solver_type=kind)

    def _set_params(self, mpc, params: CarParameters) -> None:
        for k in range(self.mpcc.N + 1):
            mpc.set(k, "p", params.vector())

    def _controller(self, row: Row):
        from l4acados.controllers.residual_learning_mpc import ResidualLearningMPC

        kw = {"use_cython": self.cfg.use_cython, "cache_dir": self.cache_dir}
        if row.gp is None:
            mpc = ResidualLearningMPC(self._ocp(row), **kw)
            params = self.true if row.model == "exact" else self.nominal
            self._set_params(mpc, params)
            return mpc, None, params
        from l4acados.controllers.zero_order_gpmpc import ZeroOrderGPMPC
        from l4acados.examples.race_car import gp

        model = self._residual_model(row)
        ocp = self._ocp(row)
        ocp.zoro_description = zoro_description(self.mpcc, noise_std=self.cfg.noise_std)
        mpc = ZeroOrderGPMPC(ocp, gp.B_D, model, probability=self.cfg.probability,
                             covariance_update=row.covariance, **kw)
        self._set_params(mpc, self.nominal)
        return mpc, model, self.nominal

    def _residual_model(self, row: Row):
        from l4acados.examples.race_car import gp

        if self.hyper is None:
            self._fit_hyperparameters()
        if row.gp == "exact/online":
            return gp.residual_model(self.hyper, online=row.D, seed=self.cfg.seed)
        if row.D == 0:
            return gp.residual_model(self.hyper)
        feats, targets = self._data(self.results[_DEPENDS["d400"]])
        rng = np.random.default_rng(self.cfg.seed)
        idx = rng.choice(len(feats), size=min(row.D, len(feats)), replace=False)
        inducing = 10 if row.gp == "inducing" else None
        return gp.residual_model(self.hyper, feats[idx], targets[idx], inducing=inducing)

    def _data(self, res: ClosedLoopResult) -> tuple[np.ndarray, np.ndarray]:
        from l4acados.examples.race_car import gp

        targets = gp.transition_targets(res.X[:-1], res.U, res.X_next, self.nominal,
                                        self.mpcc.dt, self.mpcc.num_steps)
        return res.X[:-1][:, list(gp.FEATURE_INDICES)], targets

    def _fit_hyperparameters(self) -> None:
        from l4acados.examples.race_car import gp

        t0 = time.perf_counter()
        feats, targets = self._data(self.results[_DEPENDS["hyper"]])
        self.hyper = gp.fit_gp(feats, targets, iterations=self.cfg.gp_iterations,
                               max_points=self.cfg.gp_fit_points, seed=self.cfg.seed)
        self.fit_seconds = time.perf_counter() - t0
        logger.info("GP hyperparameters fitted in %.1f s: %s", self.fit_seconds,
                    self.hyper.as_dict())

    # --------------------------------------------------------------- one row
    def run(self, row: Row, x0: np.ndarray | None = None) -> ClosedLoopResult:
        mpc, model, params = self._controller(row)
        sim = CarSimulator(dt=self.mpcc.dt, noise_std=self.cfg.noise_std, rng=self.cfg.seed)
        on_step = before = None
        if row.gp == "exact/online":
            from l4acados.examples.race_car import gp

            F = rk4_function(self.mpcc.dt, self.mpcc.num_steps, params, name="car_online")
            p = params.vector()

            def on_step(k, x, u, x_next):
                t0 = time.perf_counter()
                model.record_datapoint(np.concatenate([x, u]), x_next,
                                       np.asarray(F(x, u, p)).ravel(), gp.B_D)
                return time.perf_counter() - t0
        # the controller itself calls model.on_new_sampling_time() (inducing points)
        snapshot = None
        if row.gp is not None:
            def snapshot(m):
                return {"covariances": m.get_covariances(),
                        "backoffs": m.get_backoffs()["uh"][:, 0],
                        "backoff_e": float(m.get_backoffs()["uh_e"][0])}
        L = self.track.length
        res = run_closed_loop(
            mpc, self.track, self.mpcc, sim, params, n_steps=self.cfg.steps, x0=x0,
            optimizer=row.optimizer, on_step=on_step, before_step=before,
            snapshot_when=_tube_step(L, self.cfg.steps), snapshot=snapshot,
            progress=self.cfg.progress, desc=row.key)
        self.results[row.key] = res
        return res


def _tube_step(L: float, steps: int):
    """Snapshot at the entry of the tight left-right section on the second lap (or at
    the last step of a shorter run)."""
    def when(k: int, x: np.ndarray) -> bool:
        return (x[8] >= L + 3.3) or k == steps - 1
    return when


@contextlib.contextmanager
def _single_thread(*, gp: bool) -> Iterator[None]:
    """One torch and BLAS thread (the paper's CPU-T1) while the block runs; ``gp``: the
    rows need PyTorch and GPyTorch (clear error if missing)."""
    if gp:
        try:
            import torch

            import l4acados.models.gpytorch  # noqa: F401  (loads scipy.linalg's BLAS too)
        except ImportError as exc:
            raise ImportError(
                f"the GP rows need PyTorch and GPyTorch ({exc}): `pip install "
                f"l4acados[gpytorch]`, or choose rows without GP, e.g. --rows "
                f"exact-rti,nominal-rti,exact-sqp,nominal-sqp") from exc
        torch.set_num_threads(1)
    # one BLAS thread: with several, OpenBLAS spins on a loaded machine and the GP's
    # triangular solves take ~10x longer. threadpoolctl limits the libraries loaded so
    # far, hence after the imports above.
    import scipy.linalg  # noqa: F401

    try:
        from threadpoolctl import threadpool_limits

        limits = threadpool_limits(1)
    except ImportError:  # pragma: no cover - threadpoolctl is optional
        limits = None
    try:
        yield
    finally:
        if limits is not None:
            limits.restore_original_limits()


def run_study(keys: Sequence[str], cfg: StudyConfig | None = None,
              mpcc: MPCCConfig | None = None, *, track: Track | None = None,
              cache_dir: str | os.PathLike | None = None) -> dict[str, Any]:
    """Run the rows ``keys`` (and what they depend on); returns
    ``{"rows": {key: summary}, "results": {key: ClosedLoopResult}, ...}``."""
    cfg = cfg or StudyConfig()
    mpcc = mpcc or MPCCConfig()
    unknown = [k for k in keys if k not in ROWS]
    if unknown:
        raise ValueError(f"rows: expected keys from {list(ROWS)}, got {unknown}")
    study = _Study(cfg, mpcc, track or default_track(), cache_dir)
    t0 = time.perf_counter()
    with _single_thread(gp=any(ROWS[k].gp is not None for k in _needed(keys))):
        for key in _needed(keys):
            study.run(ROWS[key])
    rows = {k: {**asdict(ROWS[k]), **study.results[k].summary()} for k in keys}
    return {
        "rows": rows, "results": study.results, "requested": list(keys),
        "time_targets": time_targets({k: study.results[k] for k in keys}),
        "hyperparameters": None if study.hyper is None else study.hyper.as_dict(),
        "gp_fit_seconds": study.fit_seconds, "wall_seconds": time.perf_counter() - t0,
        "config": {**asdict(cfg), "mpcc": asdict(mpcc)},
        "track": {"length": study.track.length, "width": study.track.width,
                  "soft_bound": mpcc.track_bound(study.track)},
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count()},
    }


# ------------------------------------------------------------------------- table
def _pm(v: Sequence[float]) -> str:
    return f"{v[0]:.2f} ± {v[1]:.2f}"


def table_markdown(rows: dict[str, dict[str, Any]]) -> str:
    """Table I as markdown (times in ms: wall-clock mean ± std per sampling time, and the
    median CPU time of the calling thread for the same work); rows with ``violations``
    (the study runner's) get the violation rates of both sides of the tightened track
    constraint and, for zoGPMPC rows, the target ``1 - p`` (``violation_target``)."""
    head = ["Name", "Covariance", "Optimizer", "GP model", "D", "Time, total", "Time, prep",
            "Time, fdbk", "CPU, median", "Cost", "Laps", "Crashed", "SQP iter.",
            "max abs(e_c) [m]"]
    viol = all("violations" in r for r in rows.values())
    if viol:
        head += ["viol. e_c > r [%]", "viol. e_c < -r [%]", "target 1-p [%]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows.values():
        cells = [r["name"], r["covariance"] or "-", r["optimizer"], r["gp"] or "-",
                 "-" if r["D"] is None else str(r["D"]), _pm(r["time_total_ms"]),
                 _pm(r["time_prep_ms"]), _pm(r["time_fbk_ms"]),
                 f"{r.get('time_cpu_median_ms', float('nan')):.2f}", f"{r['cost']:.3f}",
                 f"{r['laps']:.2f}", "✗" if r["crashed"] else "",
                 f"{r['sqp_iter_mean']:.1f}", f"{r['max_abs_dist']:.3f}"]
        if viol:
            target = r.get("violation_target")
            cells += [f"{100 * r['violations'][side]['rate']:.1f}" for side in ("upper", "lower")]
            cells.append("-" if target is None else f"{100 * target:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


#: (name, row, reference row, bound): time(row) <= bound * time(reference), Table I / issue 12
TIME_TARGETS = (
    ("zoGPMPC exact D=400 <= 2.0 x nominal (SQP-RTI)", "zo-d400-rti", "nominal-rti", 2.0),
    ("zoGPMPC online D=100 <= 1.5 x nominal (SQP-RTI)", "zo-online100-rti", "nominal-rti", 1.5),
    ("zoGPMPC inducing (M=10) <= exact, D=400 (SQP-RTI)", "zo-ind400-rti", "zo-d400-rti", 1.0),
)


def time_targets(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The computation-time targets whose rows were run (all rows of one run): ratio of the
    total time per sampling time, wall-clock by mean (Table I's column) and by median,
    and the calling thread's CPU time by median (robust to other processes on the
    machine: the rows run one after the other, so a load that changes between rows
    moves wall-clock ratios), each with its verdict."""
    out = []
    for name, key, ref, bound in TIME_TARGETS:
        if key not in results or ref not in results:
            continue
        a, b = results[key].time_total, results[ref].time_total
        mean, med = float(np.mean(a) / np.mean(b)), float(np.median(a) / np.median(b))
        ca, cb = results[key].time_total_cpu, results[ref].time_total_cpu
        cpu = float(np.median(ca) / np.median(cb)) if ca is not None and cb is not None \
            else float("nan")
        out.append({"target": name, "row": key, "reference": ref, "bound": bound,
                    "ratio_mean": mean, "ratio_median": med, "ratio_cpu_median": cpu,
                    "time_ms_mean": 1e3 * float(np.mean(a)),
                    "reference_ms_mean": 1e3 * float(np.mean(b)),
                    "cpu_ms_median": 1e3 * float(np.median(ca)) if ca is not None else None,
                    "reference_cpu_ms_median": 1e3 * float(np.median(cb))
                    if cb is not None else None,
                    "pass_mean": mean <= bound, "pass_median": med <= bound,
                    "pass_cpu_median": cpu <= bound})
    return out


def targets_markdown(targets: list[dict[str, Any]]) -> str:
    """The :func:`time_targets` as a markdown table (empty string if none)."""
    if not targets:
        return ""
    def verdict(ok: bool) -> str:
        return "PASS" if ok else "MISS"

    lines = ["| target | row / ref. [ms, wall mean] | row / ref. [ms, CPU median] | "
             "ratio: wall mean | wall median | CPU median |", "|---|---:|---:|---|---|---|"]
    for t in targets:
        cpu_ms = "-" if t["cpu_ms_median"] is None else \
            f"{t['cpu_ms_median']:.2f} / {t['reference_cpu_ms_median']:.2f}"
        lines.append(f"| {t['target']} | {t['time_ms_mean']:.2f} / {t['reference_ms_mean']:.2f}"
                     f" | {cpu_ms} | {t['ratio_mean']:.2f} {verdict(t['pass_mean'])} | "
                     f"{t['ratio_median']:.2f} {verdict(t['pass_median'])} | "
                     f"{t['ratio_cpu_median']:.2f} {verdict(t['pass_cpu_median'])} |")
    return "\n".join(lines) + "\n"


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def write_outputs(study: dict[str, Any], out: Path, *, plots: bool = True,
                  track: Track | None = None, mpcc: MPCCConfig | None = None) -> list[Path]:
    """Write ``table.md``, ``table.json`` and the figures into ``out``."""
    mpcc = mpcc or MPCCConfig()
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "table.md", out / "table.json"]
    md = table_markdown(study["rows"])
    targets = targets_markdown(study.get("time_targets", []))
    if targets:
        md += "\n## Computation-time targets (same run)\n\n" + targets
    steps = study["config"]["steps"]
    files[0].write_text(f"# Table I: autonomous miniature racing ({steps} steps at 30 Hz)\n\n"
                        + md)
    data = {k: v for k, v in study.items() if k != "results"}
    files[1].write_text(json.dumps(_jsonable(data), indent=2))
    if plots:
        from l4acados.examples.race_car import plots as P

        tr = track or default_track()
        res = {k: study["results"][k] for k in study["requested"]}
        files += [P.plot_trajectories(res, tr, out / "fig5_trajectories.png"),
                  P.plot_distance(res, tr, mpcc, out / "fig4_distance.png")]
        tube = next((k for k in ("zo-d400-rti", "zo-online100-rti", "zo-d0-rti")
                     if k in res and res[k].snapshot is not None), None)
        if tube is not None:
            files.append(P.plot_tube(res[tube], tr, mpcc, study["config"]["probability"],
                                     out / "tube.png", title=tube))
    return files


# ------------------------------------------------------------------------- CLI
def _parse(argv: list[str] | None) -> argparse.Namespace:
    from l4acados.study.cli import add_study_arguments

    ap = argparse.ArgumentParser(
        prog="l4acados race",
        description="MPCC race car with zoGPMPC: closed-loop study of Table I (paper "
                    "Sec. IV-B). Writes table.md/.json, tasks.jsonl and figures into --out.")
    ap.add_argument("--out", type=Path, default=Path("outputs") / "race_car",
                    help="output folder (default: ./outputs/race_car)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true",
                      help=f"short run ({_QUICK_STEPS} steps) of the key rows (tests)")
    mode.add_argument("--demo", action="store_true",
                      help=f"representative subset, {_DEMO_STEPS} steps (a few minutes)")
    ap.add_argument("--rows", default=None,
                    help="comma-separated row keys or 'all' (default: all; with --quick / "
                         f"--demo their subsets); keys: {', '.join(ROWS)}")
    ap.add_argument("--steps", type=int, default=None,
                    help="closed-loop steps per row (default 3000; --quick "
                         f"{_QUICK_STEPS}, --demo {_DEMO_STEPS})")
    ap.add_argument("--seed", type=int, default=0,
                    help="the first seed (process noise, data selection); --seeds S runs "
                         "seed, seed+1, ..., seed+S-1")
    ap.add_argument("--x0-spread", type=float, default=0.0, metavar="M",
                    help="random initial lateral offset U(-M, M) [m] per seed (default 0: "
                         "every run starts on the centerline)")
    ap.add_argument("--probability", type=float, default=StudyConfig.probability,
                    help="per-stage probability of the tightened track constraint")
    ap.add_argument("--grip-factor", type=float, default=StudyConfig.grip_factor,
                    help="grip over-estimate of the nominal model")
    ap.add_argument("--no-plots", action="store_true", help="write no figures")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--ctypes", action="store_true", help="ctypes instead of Cython solvers")
    add_study_arguments(ap)
    return ap.parse_args(argv)


_QUICK_STEPS = 450
_DEMO_STEPS = 1500


def write_study_outputs(rows: dict[str, dict[str, Any]], meta: dict[str, Any], out: Path,
                        *, trajectories: dict[str, ClosedLoopResult], plots: bool = True,
                        mpcc: MPCCConfig | None = None) -> tuple[list[Path], str]:
    """``table.md`` and ``table.json`` of a study run by :func:`main`, and the figures of
    the first seed's runs (``trajectories``); returns the files and the markdown."""
    from l4acados.examples.race_car.tasks import table_markdown_seeds

    mpcc = mpcc or MPCCConfig()
    out.mkdir(parents=True, exist_ok=True)
    seeds, tasks = meta["seeds"], meta["tasks"]
    steps = meta["config"]["steps"]
    if len(seeds) == 1:
        first = {k: {**r, **r["per_seed"][str(seeds[0])], "violation_target":
                     r["violation_target"]} for k, r in rows.items() if r["per_seed"]}
        md = table_markdown(first) if first else ""
        note = f"seed {seeds[0]}"
    else:
        md = table_markdown_seeds(rows, len(seeds))
        note = (f"{len(seeds)} seeds {seeds[0]}..{seeds[-1]}: mean ± std over seeds "
                "[95 % confidence interval of the mean]")
    p = meta["config"]["probability"]
    text = (f"# Table I: autonomous miniature racing ({steps} steps at 30 Hz, {note})\n\n"
            + md + f"\nviol.: fraction of closed-loop steps with the measured e_c beyond the "
            f"controller's track bound r = {meta['track']['soft_bound']:.3f} m (each side a "
            f"tightened constraint of the zoGPMPC rows, target 1 - p = {100 * (1 - p):.1f} %)."
            f"\n\nTasks: {tasks['total']}, {tasks['finished']} finished, {tasks['failed']} "
            f"failed ({meta['runner']}).\n")
    for tid, err in tasks["errors"].items():
        text += f"- failed: {tid}: {err}\n"
    targets = targets_markdown(meta.get("time_targets", []))
    if targets:
        text += f"\n## Computation-time targets (same run, seed {seeds[0]})\n\n" + targets
    files = [out / "table.md", out / "table.json"]
    files[0].write_text(text)
    first_rows = {k: {**asdict(ROWS[k]), **r["per_seed"][str(seeds[0])]}
                  for k, r in rows.items() if str(seeds[0]) in r["per_seed"]}
    files[1].write_text(json.dumps(_jsonable({"rows": first_rows, "study": rows, **meta}),
                                   indent=2))
    if plots and trajectories:
        from l4acados.examples.race_car import plots as P

        tr = default_track()
        files += [P.plot_trajectories(trajectories, tr, out / "fig5_trajectories.png"),
                  P.plot_distance(trajectories, tr, mpcc, out / "fig4_distance.png")]
        tube = next((k for k in ("zo-d400-rti", "zo-online100-rti", "zo-d0-rti")
                     if k in trajectories and trajectories[k].snapshot is not None), None)
        if tube is not None:
            files.append(P.plot_tube(trajectories[tube], tr, mpcc, p, out / "tube.png",
                                     title=tube))
    return files, text


def main(argv: list[str] | None = None) -> int:
    from l4acados.examples.race_car.tasks import _result, aggregate, study_tasks
    from l4acados.study import run_tasks
    from l4acados.study.cli import runner_options

    args = _parse(argv)
    if args.rows in (None, ""):
        keys = list(QUICK_ROWS if args.quick else DEMO_ROWS if args.demo else ROWS)
    elif args.rows == "all":
        keys = list(ROWS)
    else:
        keys = [k.strip() for k in args.rows.split(",") if k.strip()]
    unknown = [k for k in keys if k not in ROWS]
    if unknown:
        raise SystemExit(f"l4acados race: unknown rows {unknown}; expected keys from "
                         f"{', '.join(ROWS)}")
    steps = args.steps or (_QUICK_STEPS if args.quick else _DEMO_STEPS if args.demo else 3000)
    if steps < 2:
        raise SystemExit(f"l4acados race: --steps: expected at least 2, got {steps}")
    if not 0.5 < args.probability < 1.0:
        raise SystemExit(f"l4acados race: --probability: expected a value in (0.5, 1), got "
                         f"{args.probability}")
    if args.x0_spread < 0:
        raise SystemExit(f"l4acados race: --x0-spread: expected >= 0, got {args.x0_spread}")
    cfg = StudyConfig(steps=steps, seed=args.seed, probability=args.probability,
                      grip_factor=args.grip_factor, progress=False,
                      use_cython=not args.ctypes)
    mpcc = MPCCConfig()
    if any(ROWS[k].gp is not None for k in _needed(keys)):
        with _single_thread(gp=True):  # a missing GPyTorch fails here, before any task
            pass
    seeds = [args.seed + i for i in range(args.seeds)]
    tasks = study_tasks(keys, cfg, mpcc, seeds, x0_spread=args.x0_spread)
    t0 = time.perf_counter()
    opts = runner_options(args)
    run = run_tasks(tasks, out=args.out, progress=not args.no_progress, desc="race",
                    **opts)
    rows = aggregate(run, keys, seeds, args.probability)
    hyper = {tid.split("/seed")[1]: rec.result["hyperparameters"]
             for tid, rec in run.records.items() if tid.startswith("hyperparameters/")
             and rec.ok}
    track = default_track()
    runner = ("Ray " + (opts["ray"] if opts["ray"] != "local" else "(local)")
              if opts["ray"] else f"{opts['workers']} worker processes"
              if opts["workers"] > 1 else "serial")
    meta = {
        "requested": keys, "seeds": seeds, "runner": runner,
        "tasks": {"total": len(run.records), "finished": len(run.records) - len(run.failed),
                  "failed": len(run.failed), "resumed": run.resumed,
                  "errors": {r.id: r.error for r in run.failed}},
        "hyperparameters": hyper, "wall_seconds": time.perf_counter() - t0,
        "config": {**asdict(cfg), "x0_spread": args.x0_spread, "mpcc": asdict(mpcc)},
        "track": {"length": track.length, "width": track.width,
                  "soft_bound": mpcc.track_bound(track)},
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count()}}
    first = {k: _result(run.records[f"{k}/seed{seeds[0]}"].result["trajectory"])
             for k in keys if run.records[f"{k}/seed{seeds[0]}"].ok}
    meta["time_targets"] = time_targets(first)
    files, text = write_study_outputs(rows, meta, args.out, trajectories=first,
                                      plots=not args.no_plots, mpcc=mpcc)
    print(text)
    print(f"wrote {', '.join(str(f) for f in files)}, {args.out / 'tasks.jsonl'} "
          f"({meta['wall_seconds']:.0f} s)")
    return 1 if run.failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
