r"""Closed-loop simulation of an MPCC controller on the ground-truth car.

One step :math:`k` (sampling time :math:`\Delta t = 1/30` s):

1. *preparation* on the shifted previous solution (residual model, parameters, acados
   linearization, covariance propagation) — before the state is measured;
2. measure :math:`x(k)`, project it onto the centerline (:math:`\theta_0`), fix stage 0;
3. *feedback*: the QP (SQP-RTI) or the remaining SQP iterations until all KKT residuals are
   below ``tol`` (SQP);
4. apply :math:`u_0`, simulate :math:`x(k+1) = \Phi(x(k), u_0) + w(k)`, record the
   transition, shift the solution one stage as the next warm start.

Recorded per step (``n`` steps): states ``X (n+1, 9)``, inputs ``U (n, 3)``, signed
distance to the centerline ``dist (n+1,)``, times ``(n,)`` [s] (total, preparation,
feedback), SQP iterations and status, and the status and iterations of the step's QPs
(``qp_status``, ``qp_iter``: SQP-RTI reports status 0 also for a QP that HPIPM stopped at
``qp_iter_max``, so the QP status is what tells whether the QPs converged). The
simulation is not real-time: the computation delay is not simulated (the paper instead
scales the simulated time).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from l4acados.errors import SolverError
from l4acados.examples.race_car.controller import MPCCConfig, initial_guess, stage_cost
from l4acados.examples.race_car.model import CarParameters, CarSimulator
from l4acados.examples.race_car.track import Track

__all__ = ["ClosedLoopResult", "run_closed_loop"]


@dataclass
class ClosedLoopResult:
    """Trajectories, timings and the Table I metrics of one closed-loop run."""

    X: np.ndarray  #: (n+1, 9) states, θ the projected progress
    U: np.ndarray  #: (n, 3) applied inputs
    dist: np.ndarray  #: (n+1,) signed distance to the centerline e_c [m]
    time_total: np.ndarray  #: (n,) [s]
    time_prep: np.ndarray  #: (n,) [s]
    time_fbk: np.ndarray  #: (n,) [s]
    sqp_iter: np.ndarray  #: (n,)
    status: np.ndarray  #: (n,)
    X_next: np.ndarray  #: (n, 9) measured successor states (training data)
    track_width: float
    track_length: float
    cost: float  #: mean stage cost (1/n) Σ l(x(k), u(k))
    #: one step's prediction (``step``, ``x``, ``X``, ``U`` and what ``snapshot`` added)
    snapshot: dict[str, Any] | None = None
    failures: int = 0  #: steps whose solver status was not 0
    #: (n,) [s] CPU time of the calling thread for the same work as ``time_total``
    #: (hooks, preparation, feedback / SQP): robust to a loaded machine (one thread)
    time_total_cpu: np.ndarray | None = None
    #: what ``observe`` returned at every step, stacked: ``{name: (n, ...)}`` (untimed)
    observed: dict[str, np.ndarray] | None = None
    #: (n,) per step: 0 when all of the step's QPs converged, else the status of its last
    #: unconverged QP (2: ``qp_iter_max`` reached); ``None`` where not recorded
    qp_status: np.ndarray | None = None
    #: (n,) per step: HPIPM iterations, summed over the step's QPs
    qp_iter: np.ndarray | None = None
    #: QPs, over all steps, whose status was not 0 (SQP: several QPs per step)
    qp_unconverged: int | None = None

    @property
    def n(self) -> int:
        return len(self.U)

    @property
    def laps(self) -> float:
        return float((self.X[-1, 8] - self.X[0, 8]) / self.track_length)

    @property
    def crashed(self) -> bool:
        """The car's centre left the track (``|e_c| > w/2``) at some step."""
        return bool(np.any(np.abs(self.dist) > 0.5 * self.track_width))

    def summary(self) -> dict[str, Any]:
        ms = 1e3
        return {
            "time_total_ms": [ms * float(np.mean(self.time_total)),
                              ms * float(np.std(self.time_total))],
            "time_prep_ms": [ms * float(np.mean(self.time_prep)),
                             ms * float(np.std(self.time_prep))],
            "time_fbk_ms": [ms * float(np.mean(self.time_fbk)),
                            ms * float(np.std(self.time_fbk))],
            "time_cpu_median_ms": (ms * float(np.median(self.time_total_cpu))
                                   if self.time_total_cpu is not None else float("nan")),
            "cost": self.cost, "laps": self.laps, "crashed": self.crashed,
            "steps": self.n, "failures": self.failures,
            "qp_unconverged": self.qp_unconverged,
            "qp_iter_mean": (float(np.mean(self.qp_iter)) if self.qp_iter is not None
                             else float("nan")),
            "sqp_iter_mean": float(np.mean(self.sqp_iter)),
            "max_abs_dist": float(np.max(np.abs(self.dist))),
            "mean_abs_dist": float(np.mean(np.abs(self.dist))),
            "mean_speed": float(np.mean(np.hypot(self.X[:, 3], self.X[:, 4]))),
        }


def _times(stats: dict[str, Any]) -> tuple[float, float]:
    prep = (stats["time_residual_model"] + stats["time_parameters"] + stats["time_nominal"]
            + stats["time_preparation"] + stats["time_hooks"])
    return prep, stats["time_feedback"]


def _qp_record(stats: dict[str, Any]) -> tuple[int, int, int]:
    """``(status, iterations, unconverged)`` of the QPs of one step from ``get_stats()``:
    status 0 when all converged, else the last nonzero one; iterations summed; the count
    of QPs whose status was not 0."""
    qs = np.ravel(stats.get("qp_status", ())).astype(int)
    qi = np.ravel(stats.get("qp_iter", ())).astype(int)
    bad = qs[qs != 0]
    return (int(bad[-1]) if bad.size else 0), int(qi.sum()), int(bad.size)


def _set_iterate(mpc, X: np.ndarray, U: np.ndarray) -> None:
    for k in range(len(U)):
        mpc.set(k, "x", X[k])
        mpc.set(k, "u", U[k])
    mpc.set(len(U), "x", X[-1])


def _reset(mpc, track: Track, cfg: MPCCConfig, x: np.ndarray,
           model_params: CarParameters) -> None:
    """Clear acados' memory after a failed QP and warm-start from a rollout."""
    mpc.solver.reset()
    _set_iterate(mpc, *initial_guess(track, cfg, x, model_params))


def run_closed_loop(mpc, track: Track, cfg: MPCCConfig, simulator: CarSimulator,
                    model_params: CarParameters, *, n_steps: int, optimizer: str,
                    x0: np.ndarray | None = None, warmup_iterations: int = 30,
                    on_step: Callable[[int, np.ndarray, np.ndarray, np.ndarray], float]
                    | None = None,
                    before_step: Callable[[], None] | None = None,
                    snapshot_when: Callable[[int, np.ndarray], bool] | None = None,
                    snapshot: Callable[[Any], dict[str, Any]] | None = None,
                    observe: Callable[[Any, np.ndarray, np.ndarray, np.ndarray],
                                      dict[str, Any]] | None = None,
                    progress: bool = False, desc: str = "") -> ClosedLoopResult:
    """Run ``n_steps`` closed-loop steps (module docstring).

    ``mpc`` is a :class:`~l4acados.controllers.ResidualLearningMPC` (or a subclass such as
    ``ZeroOrderGPMPC``) for :func:`~l4acados.examples.race_car.controller.mpcc_ocp`;
    ``model_params`` the car parameters of its model (for the warm start);
    ``optimizer`` ``"SQP-RTI"`` or ``"SQP"``. ``on_step(k, x, u, x_next)`` is called after
    every step (e.g. online learning) and returns the seconds it spent, which count as
    preparation time of the next step. ``before_step()`` runs at the start of every
    sampling time (e.g. moving inducing points), timed as preparation. At the first step
    ``k`` with ``snapshot_when(k, x)`` the prediction is stored, with ``snapshot(mpc)``
    (e.g. covariances) added. ``observe(mpc, x, u, X_pred)`` is called after every
    feedback, untimed, with the applied input and the predicted states ``(N+1, 9)`` (the
    fallback rollout after a failure); its values are stacked into
    :attr:`ClosedLoopResult.observed` (e.g. the one-step predictions for calibration).
    """
    if optimizer not in ("SQP-RTI", "SQP"):
        raise ValueError(f"optimizer: expected 'SQP-RTI' or 'SQP', got {optimizer!r}")
    from tqdm.auto import tqdm

    if x0 is None:
        x0 = np.zeros(9)
        x0[:2] = track.centerline(0.0)[0]
        x0[2] = track.tangent_angle(0.0)[0]
        x0[3] = 1.0
    x = np.array(x0, dtype=float)
    x[8] = track.project(x[:2], float(x[8]))
    Xg, Ug = initial_guess(track, cfg, x, model_params)
    _set_iterate(mpc, Xg, Ug)
    mpc.set(0, "lbx", x)
    mpc.set(0, "ubx", x)
    for _ in range(warmup_iterations):  # converge on the first OCP (not timed)
        mpc.preparation()
        if mpc.feedback(raise_on_failure=False) != 0:
            _set_iterate(mpc, Xg, Ug)
            break

    n = int(n_steps)
    Xs, Xn, Us = np.zeros((n + 1, 9)), np.zeros((n, 9)), np.zeros((n, 3))
    dist = np.zeros(n + 1)
    t_prep, t_fbk, t_cpu = np.zeros(n), np.zeros(n), np.zeros(n)
    extra_cpu = 0.0
    iters, status = np.zeros(n, dtype=int), np.zeros(n, dtype=int)  # QPs per step
    qp_status, qp_iter = np.zeros(n, dtype=int), np.zeros(n, dtype=int)
    qp_bad = 0
    snap: dict[str, Any] | None = None
    extra_prep = 0.0
    failures = 0
    failed = False
    U_prev = Ug
    obs: dict[str, list[np.ndarray]] = {}
    for k in tqdm(range(n), desc=desc or optimizer, disable=not progress, leave=False):
        t0, c0 = time.perf_counter(), time.thread_time()
        if before_step is not None:
            before_step()
        t_before, c_before = time.perf_counter() - t0, time.thread_time() - c0
        if failed:  # acados' QP memory after a failed QP: start afresh from a rollout
            _reset(mpc, track, cfg, x, model_params)
        c0 = time.thread_time()  # the reset is not counted (as in the wall-clock times)
        try:
            mpc.preparation()
        except SolverError as err:
            # acados reports the status of the last (failed) QP also after a completed
            # preparation phase; the linearization is in place, so go on to the feedback
            if not failed:
                raise
            del err
        c_prep = c_before + time.thread_time() - c0
        st_prep = mpc.get_stats()
        x[8] = track.project(x[:2], float(x[8]))
        mpc.set(0, "lbx", x)
        mpc.set(0, "ubx", x)
        if optimizer == "SQP-RTI":
            c1 = time.thread_time()
            st = mpc.feedback(raise_on_failure=False)
            t_cpu[k] = c_prep + time.thread_time() - c1 + extra_cpu
            stats = mpc.get_stats()
            prep, fbk = _times(stats)
            it = 1
        else:
            c1 = time.thread_time()
            st = mpc.solve(raise_on_failure=False)
            t_cpu[k] = c_prep + time.thread_time() - c1 + extra_cpu
            stats = mpc.get_stats()
            p1, f1 = _times(stats)
            prep = sum(_times(st_prep))
            fbk = p1 + f1
            it = stats["sqp_iter"]
        t_prep[k], t_fbk[k] = prep + extra_prep + t_before, fbk
        iters[k], status[k] = it, st
        qp_status[k], qp_iter[k], bad = _qp_record(stats)
        qp_bad += bad
        Xs[k] = x
        ec, _ = track.errors(x[:2], x[8])
        dist[k] = ec[0]
        X_pred, U_pred = mpc.get_solution()
        # SQP stopping at the iteration limit (status 2) still returns a usable iterate
        failed = st not in (0, 2) or not (np.all(np.isfinite(X_pred))
                                          and np.all(np.isfinite(U_pred)))
        if failed:
            failures += 1
            u = U_prev[1] if len(U_prev) > 1 else np.zeros(3)
            X_pred, U_pred = initial_guess(track, cfg, x, model_params)
        else:
            u = U_pred[0]
        if snap is None and not failed and snapshot_when is not None and snapshot_when(k, x):
            snap = {"step": k, "x": x.copy(), "X": X_pred.copy(), "U": U_pred.copy(),
                    **(snapshot(mpc) if snapshot is not None else {})}
        if observe is not None:
            for key, v in observe(mpc, x, u, X_pred).items():
                obs.setdefault(key, []).append(np.asarray(v, dtype=float))
        Us[k] = u
        x_next = simulator.step(x, u)
        x_next[8] = x[8] + cfg.dt * u[2]
        Xn[k] = x_next
        c2 = time.thread_time()
        extra_prep = on_step(k, x, u, x_next) if on_step is not None else 0.0
        extra_cpu = time.thread_time() - c2 if on_step is not None else 0.0
        x = x_next
        # shift the solution as the next warm start
        X_shift = np.vstack([X_pred[1:], X_pred[-1:]])
        U_shift = np.vstack([U_pred[1:], U_pred[-1:]])
        _set_iterate(mpc, X_shift, U_shift)
        U_prev = U_pred
    x[8] = track.project(x[:2], float(x[8]))
    Xs[n] = x
    dist[n] = track.errors(x[:2], x[8])[0][0]
    cost = float(np.mean(stage_cost(track, cfg, Xs[:n], Us)))
    return ClosedLoopResult(X=Xs, U=Us, dist=dist, time_total=t_prep + t_fbk, time_prep=t_prep,
                            time_fbk=t_fbk, sqp_iter=iters, status=status, X_next=Xn,
                            track_width=track.width, track_length=track.length, cost=cost,
                            snapshot=snap, failures=failures, time_total_cpu=t_cpu,
                            observed={k: np.stack(v) for k, v in obs.items()} or None,
                            qp_status=qp_status, qp_iter=qp_iter, qp_unconverged=qp_bad)
