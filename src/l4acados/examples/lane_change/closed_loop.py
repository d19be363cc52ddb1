r"""Closed-loop simulation of the lane change, metrics and GP training data.

The "real" vehicle (:func:`.model.true_vehicle`) is integrated with RK4 at the control
cycle :math:`Δt_c = 20` ms (two sub-steps); every cycle the controller performs one SQP-RTI
iteration for the measured state and the first input is held for one cycle. The progress
:math:`θ` is the controller's own (virtual) state, integrated with the applied
:math:`\dot θ`.

Metrics over the course (sections 1-5, :math:`0 \le p_x \le 110` m), from the true states:

- lateral tracking error :math:`e^c` of the CoG (projection onto the reference path):
  RMS and max of :math:`|e^c|`;
- boundary violations: samples where the vehicle body leaves the corridor
  (``margin < 0``, see :meth:`.course.IsoDoubleLaneChange.lateral_errors`), and the
  deepest violation [m];
- actuation effort: RMS of the applied rates :math:`\dot a_x` [m/s³] and
  :math:`\dot δ_{des}` [rad/s];
- comfort: RMS lateral jerk :math:`\dot a_y`, with :math:`a_y = v(ω + \dot β)` the
  acceleration normal to the velocity, differentiated numerically;
- computation time per control cycle (the whole RTI iteration: residual model,
  parameters, covariance propagation, acados preparation and feedback): mean ± std, max.

GP data (paper: "equally spaced data points along the driven path"): ``D`` samples at
equal travelled distance along a closed-loop run; for sample :math:`i` at time
:math:`t_i` the regression target is the one-step prediction error of the MPC's nominal
discrete model :math:`F` over the model step :math:`Δt = 0.1` s,

.. math:: y_i = B_d^\top\big(x(t_i + Δt) - F(x(t_i), \bar u_i)\big),

with :math:`\bar u_i` the mean of the inputs applied during :math:`[t_i, t_i + Δt]` (for
the rate inputs this reproduces :math:`δ_{des}` and :math:`a_x` at :math:`t_i + Δt`
exactly). Inputs of the GP: :math:`(v, β, ω, δ, δ_{des}, a_x)` at :math:`t_i`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from l4acados.examples.lane_change.course import IsoDoubleLaneChange
from l4acados.examples.lane_change.model import (
    IX,
    NU,
    NX,
    VehicleParameters,
    residual_matrix,
    vehicle_ode,
    vehicle_step_function,
)

__all__ = ["ClosedLoopLog", "compute_metrics", "gp_training_data", "run_closed_loop",
           "start_state"]


@dataclass
class ClosedLoopLog:
    """What a closed-loop run records; ``n`` control cycles."""

    name: str
    dt: float  #: control cycle [s]
    X: np.ndarray  #: (n, nx) true states (θ: the controller's)
    U: np.ndarray  #: (n, nu) applied inputs
    solve_time: np.ndarray  #: (n,) wall time of the RTI iteration [s]
    status: np.ndarray  #: (n,) acados status
    prediction_steps: np.ndarray  #: (m,) cycles at which predictions were stored
    X_pred: np.ndarray  #: (m, N+1, nx) predicted states
    pos_cov: np.ndarray | None = None  #: (m, N+1, 2, 2) predicted (p_x, p_y) covariance
    time_split: dict[str, np.ndarray] = field(default_factory=dict)  #: per-cycle stats [s]

    @property
    def t(self) -> np.ndarray:
        return self.dt * np.arange(self.X.shape[0])


def start_state(course: IsoDoubleLaneChange, v0: float, px0: float | None = None) -> np.ndarray:
    """On the lane-1 centre line at ``px0`` (default: start of the run-in), speed ``v0``."""
    px0 = course.theta_range[0] + 5.0 if px0 is None else px0
    x0 = np.zeros(NX)
    x0[IX["px"]] = px0
    x0[IX["py"]] = float(course.edges(px0)[1])
    x0[IX["v"]] = v0
    x0[IX["theta"]] = px0
    return x0


def run_closed_loop(controller: Any, truth: VehicleParameters, x0: np.ndarray, *,
                    name: str, dt: float = 0.02, px_end: float = 115.0,
                    max_steps: int = 2000, prediction_every: int = 5,
                    covariances: bool = False, progress: bool = False) -> ClosedLoopLog:
    """Simulate until the CoG passes ``px_end`` (or ``max_steps`` cycles).

    ``controller`` is a :class:`.controller.LaneChangeMPC`; with ``covariances`` its MPC
    must provide ``get_covariances() -> (N+1, nx, nx)``.
    """
    from tqdm.auto import tqdm

    step = vehicle_step_function(truth, dt, 2, name="truth_step")
    x = np.asarray(x0, dtype=float).copy()
    Xs, Us, T, S = [], [], [], []
    split: dict[str, list[float]] = {}
    pred_steps, preds, covs = [], [], []
    bar = tqdm(total=max(px_end - x[IX["px"]], 0.0), desc=name, unit="m", disable=not progress,
               leave=False)
    for k in range(max_steps):
        if x[IX["px"]] >= px_end:
            break
        u, elapsed, status = controller.step(x)
        stats = controller.mpc.get_stats()
        for key, val in stats.items():
            if key.startswith("time_"):
                split.setdefault(key, []).append(float(val))
        Xs.append(x.copy())
        Us.append(u)
        T.append(elapsed)
        S.append(status)
        if k % prediction_every == 0:
            Xp, _ = controller.mpc.get_solution()
            pred_steps.append(k)
            preds.append(Xp)
            if covariances:
                P = np.asarray(controller.mpc.get_covariances())
                covs.append(P[:, :2, :2].copy())
        px_before = x[IX["px"]]
        x_next = np.asarray(step(x, u), dtype=float).ravel()
        if not np.all(np.isfinite(x_next)):
            break
        x = x_next
        bar.update(max(x[IX["px"]] - px_before, 0.0))
    bar.close()
    return ClosedLoopLog(
        name=name, dt=dt, X=np.array(Xs), U=np.array(Us).reshape(-1, NU),
        solve_time=np.array(T), status=np.array(S, dtype=int),
        prediction_steps=np.array(pred_steps, dtype=int), X_pred=np.array(preds),
        pos_cov=np.array(covs) if covariances else None,
        time_split={k: np.array(v) for k, v in split.items()})


def _lateral_acceleration(X: np.ndarray, U: np.ndarray, par: VehicleParameters) -> np.ndarray:
    xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    f = ca.Function("f", [xs, us], [vehicle_ode(xs, us, par)]).map(X.shape[0])
    xdot = np.asarray(f(X.T, U.T)).T
    return X[:, IX["v"]] * (X[:, IX["omega"]] + xdot[:, IX["beta"]])


def compute_metrics(log: ClosedLoopLog, course: IsoDoubleLaneChange,
                    truth: VehicleParameters) -> dict[str, float]:
    """Tracking, boundary, effort, comfort and timing metrics (module docstring)."""
    X, U = log.X, log.U
    on_course = (X[:, IX["px"]] >= 0.0) & (X[:, IX["px"]] <= course.length)
    lat = course.lateral_errors(X[:, IX["px"]], X[:, IX["py"]])
    ec, margin = lat["e_c"][on_course], lat["margin"][on_course]
    a_y = _lateral_acceleration(X, U, truth)
    jerk = np.gradient(a_y, log.dt)[on_course]
    t_ms = 1e3 * log.solve_time
    completed = bool(X[-1, IX["px"]] >= course.length)

    def rms(a):
        return float(np.sqrt(np.mean(np.square(a)))) if a.size else math.nan

    out = {
        "completed": completed,
        "cycles": int(X.shape[0]),
        "lateral_error_rms_m": rms(ec),
        "lateral_error_max_m": float(np.max(np.abs(ec))),
        "boundary_violations": int(np.sum(margin < 0.0)),
        "boundary_violation_max_m": float(max(0.0, -float(np.min(margin)))),
        "min_margin_m": float(np.min(margin)),
        "jerk_rms_m_s3": rms(U[on_course, 0]),
        "steer_rate_rms_rad_s": rms(U[on_course, 1]),
        "lateral_jerk_rms_m_s3": rms(jerk),
        "speed_error_rms_m_s": rms(X[on_course, IX["v"]] - 30.0 / 3.6),
        "time_mean_ms": float(np.mean(t_ms)),
        "time_std_ms": float(np.std(t_ms)),
        "time_max_ms": float(np.max(t_ms)),
        "time_p99_ms": float(np.percentile(t_ms, 99)),
        "failed_qps": int(np.sum(log.status != 0)),
    }
    for key, val in log.time_split.items():
        if key != "time_total":
            out[f"{key}_mean_ms"] = float(1e3 * np.mean(val))
    return out


def gp_training_data(log: ClosedLoopLog, nominal: VehicleParameters, *, n_points: int = 136,
                     model_dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """``(Z (D, nz), Y (D, 4))``: stage inputs ``[x, ū]`` and residual targets (docstring)."""
    ratio = model_dt / log.dt
    m = int(round(ratio))
    if abs(ratio - m) > 1e-9 or m < 1:
        raise ValueError(f"model_dt / control dt: expected an integer, got {ratio}")
    X, U = log.X, log.U
    n_valid = X.shape[0] - m
    if n_valid < n_points:
        raise ValueError(f"n_points: expected at most {n_valid} (the run has {X.shape[0]} "
                         f"cycles), got {n_points}")
    F = vehicle_step_function(nominal, model_dt, 1, name="nominal_step")
    dist = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(X[:, 0]), np.diff(X[:, 1])))])
    targets = np.linspace(dist[0], dist[n_valid - 1], n_points)
    idx = np.unique(np.searchsorted(dist[:n_valid], targets).clip(0, n_valid - 1))
    Ubar = np.stack([U[i:i + m].mean(axis=0) for i in idx])
    Z = np.hstack([X[idx], Ubar])
    Fmap = F.map(idx.size)
    X_nom = np.asarray(Fmap(X[idx].T, Ubar.T)).T
    Y = (X[idx + m] - X_nom) @ residual_matrix()
    return Z, Y
