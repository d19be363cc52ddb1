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
- QPs not converged: cycles whose QP ended other than converged (``qp_unconverged``;
  mostly ``qp_iter_max`` reached, which SQP-RTI applies without a failure status);
- computation time per control cycle (the whole RTI iteration: residual model,
  parameters, covariance propagation, acados preparation and feedback): mean ± std, max.

GP data (paper: "equally spaced data points along the driven path"): ``D`` samples at
equal travelled distance along a closed-loop run; for sample :math:`i` at time
:math:`t_i` the regression target is the one-step prediction error of the MPC's nominal
discrete model :math:`F` over the model step :math:`Δt = 0.1` s,

.. math:: y_i = B_d^\top\big(x(t_i + Δt) - F(x(t_i), \bar u_i)\big),

with :math:`\bar u_i` the mean of the inputs applied during :math:`[t_i, t_i + Δt]` (for
the rate inputs this reproduces :math:`δ_{des}` and :math:`a_x` at :math:`t_i + Δt`
exactly). Inputs of the GP: :math:`(v, β, ω, δ, δ_{des}, a_x)` at :math:`t_i` and, by
default, the mean input rates :math:`(\bar{\dot a}_x, \bar{\dot δ}_{des})` of
:math:`\bar u_i` (:data:`.experiment.GP_FEATURE_SETS`).

Identification run (:class:`InputExcitation`): the simulation is noise-free, so a plain
closed-loop run of the nominal MPC moves along one curve in the GP's input space, on
which :math:`β, ω, δ, δ_{des}` (and :math:`δ_{des} - δ` with :math:`\dot δ_{des}`) are
almost collinear: the GP then fits the data but its mean Jacobian across that curve,
which zoGPMPC uses in the prediction model, is arbitrary. The experiment therefore also
records a run with a small piecewise-constant random excitation of the applied input
rates (held for one model step), the standard remedy of system identification (on a
real car, road and driver disturbances play this part).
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

__all__ = ["RESIDUAL_NAMES", "ClosedLoopLog", "InputExcitation", "compute_metrics",
           "gp_training_data", "one_step_calibration", "one_step_residuals",
           "run_closed_loop", "start_state", "variance_decomposition"]

#: the GP outputs: residuals of these states (the columns of B_d)
RESIDUAL_NAMES = ("v", "beta", "omega", "delta")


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
    aborted: str | None = None  #: why the run stopped early (None: reached the end)
    #: (n,) status of each cycle's QP (0 converged; 2 ``qp_iter_max`` reached, which
    #: SQP-RTI does not count as a failure); ``None`` where not recorded
    qp_status: np.ndarray | None = None

    @property
    def t(self) -> np.ndarray:
        return self.dt * np.arange(self.X.shape[0])

    def abort_note(self) -> str | None:
        """Where and why the run stopped early (``None``: it reached the end), e.g.
        ``"aborted at p_x = 61.2 m (t = 7.3 s): 25 consecutive solver failures"``."""
        if self.aborted is None:
            return None
        if self.X.shape[0] == 0:
            return f"aborted before the first cycle: {self.aborted}"
        return (f"aborted at p_x = {self.X[-1, IX['px']]:.1f} m (t = {self.t[-1]:.1f} s): "
                f"{self.aborted}")


class InputExcitation:
    r"""A controller whose applied inputs carry a random excitation (identification runs).

    Every ``hold_cycles`` cycles a new offset :math:`d \sim U([-a, a])` (``a =
    amplitude`` (nu,)) is drawn; the applied input is ``clip(u + d, lower, upper)``.
    It wraps a :class:`.controller.LaneChangeMPC` and passes ``mpc`` and the failure
    counters through, so :func:`run_closed_loop` takes it as a controller.
    """

    def __init__(self, controller: Any, amplitude: np.ndarray, *, hold_cycles: int = 5,
                 seed: int = 0, lower: np.ndarray | None = None,
                 upper: np.ndarray | None = None):
        amp = np.asarray(amplitude, dtype=float).ravel()
        if amp.shape != (NU,) or np.any(amp < 0):
            raise ValueError(f"amplitude: expected {NU} non-negative values, got {amplitude}")
        if hold_cycles < 1:
            raise ValueError(f"hold_cycles: expected >= 1, got {hold_cycles}")
        self.controller = controller
        self.amplitude = amp
        self.hold_cycles = int(hold_cycles)
        self.lower = np.full(NU, -np.inf) if lower is None else np.asarray(lower, dtype=float)
        self.upper = np.full(NU, np.inf) if upper is None else np.asarray(upper, dtype=float)
        self._rng = np.random.default_rng(seed)
        self._offset = np.zeros(NU)
        self._cycle = 0

    mpc = property(lambda self: self.controller.mpc)
    failures = property(lambda self: self.controller.failures)
    consecutive_failures = property(lambda self: self.controller.consecutive_failures)

    def initialize(self, x0: np.ndarray, warmup_iterations: int = 10) -> None:
        self.controller.initialize(x0, warmup_iterations)

    def step(self, x: np.ndarray) -> tuple[np.ndarray, float, int]:
        u, elapsed, status = self.controller.step(x)
        if self._cycle % self.hold_cycles == 0:
            self._offset = self._rng.uniform(-1.0, 1.0, NU) * self.amplitude
        self._cycle += 1
        return np.clip(u + self._offset, self.lower, self.upper), elapsed, status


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
                    covariances: bool = False, max_consecutive_failures: int = 25,
                    progress: bool = False) -> ClosedLoopLog:
    """Simulate until the CoG passes ``px_end`` (or ``max_steps`` cycles, or the
    controller failed ``max_consecutive_failures`` cycles in a row).

    ``controller`` is a :class:`.controller.LaneChangeMPC`; with ``covariances`` its MPC
    must provide ``get_covariances() -> (N+1, nx, nx)``.
    """
    from tqdm.auto import tqdm

    step = vehicle_step_function(truth, dt, 2, name="truth_step")
    x = np.asarray(x0, dtype=float).copy()
    Xs, Us, T, S, Q = [], [], [], [], []
    split: dict[str, list[float]] = {}
    pred_steps, preds, covs = [], [], []
    aborted = None
    bar = tqdm(total=max(px_end - x[IX["px"]], 0.0), desc=name, unit="m", disable=not progress,
               leave=False)
    for k in range(max_steps):
        if x[IX["px"]] >= px_end:
            break
        if controller.consecutive_failures >= max_consecutive_failures:
            aborted = f"{controller.consecutive_failures} consecutive solver failures"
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
        qp_status = np.ravel(stats.get("qp_status", ()))
        Q.append(int(qp_status[-1]) if qp_status.size else status)
        if k % prediction_every == 0 and status == 0:
            Xp, _ = controller.mpc.get_solution()
            pred_steps.append(k)
            preds.append(Xp)
            if covariances:
                P = np.asarray(controller.mpc.get_covariances())
                covs.append(P[:, :2, :2].copy())
        px_before = x[IX["px"]]
        x_next = np.asarray(step(x, u), dtype=float).ravel()
        if not np.all(np.isfinite(x_next)):
            aborted = "non-finite vehicle state"
            break
        x = x_next
        bar.update(max(x[IX["px"]] - px_before, 0.0))
    else:
        aborted = f"not at px = {px_end} m after {max_steps} cycles"
    bar.close()
    return ClosedLoopLog(
        name=name, dt=dt, X=np.array(Xs), U=np.array(Us).reshape(-1, NU),
        solve_time=np.array(T), status=np.array(S, dtype=int),
        prediction_steps=np.array(pred_steps, dtype=int), X_pred=np.array(preds),
        pos_cov=np.array(covs) if covariances else None,
        time_split={k: np.array(v) for k, v in split.items()}, aborted=aborted,
        qp_status=np.array(Q, dtype=int))


def _lateral_acceleration(X: np.ndarray, U: np.ndarray, par: VehicleParameters) -> np.ndarray:
    xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    f = ca.Function("f", [xs, us], [vehicle_ode(xs, us, par)]).map(X.shape[0])
    xdot = np.asarray(f(X.T, U.T)).T
    return X[:, IX["v"]] * (X[:, IX["omega"]] + xdot[:, IX["beta"]])


def compute_metrics(log: ClosedLoopLog, course: IsoDoubleLaneChange,
                    truth: VehicleParameters, v_ref: float = 30.0 / 3.6) -> dict[str, Any]:
    """Tracking, boundary, effort, comfort and timing metrics (module docstring)."""
    X, U = log.X, log.U
    n = X.shape[0]
    on_course = (X[:, IX["px"]] >= 0.0) & (X[:, IX["px"]] <= course.length) if n else \
        np.zeros(0, dtype=bool)
    completed = log.aborted is None and n > 0 and bool(X[-1, IX["px"]] >= course.length)

    def rms(a):
        return float(np.sqrt(np.mean(np.square(a)))) if a.size else math.nan

    def amax(a):
        return float(np.max(a)) if a.size else math.nan

    if on_course.any():
        lat = course.lateral_errors(X[:, IX["px"]], X[:, IX["py"]])
        ec, margin = lat["e_c"][on_course], lat["margin"][on_course]
        a_y = _lateral_acceleration(X, U, truth)
        jerk = np.gradient(a_y, log.dt)[on_course] if n > 1 else np.zeros(0)
    else:
        ec = margin = jerk = np.zeros(0)
    t_ms = 1e3 * log.solve_time
    out = {
        "completed": completed,
        "aborted": log.aborted,
        "abort_note": log.abort_note(),
        "cycles": int(n),
        "lateral_error_rms_m": rms(ec),
        "lateral_error_max_m": amax(np.abs(ec)),
        "boundary_violations": int(np.sum(margin < 0.0)),
        "boundary_violation_max_m": max(0.0, amax(-margin)) if margin.size else math.nan,
        "min_margin_m": -amax(-margin) if margin.size else math.nan,
        "jerk_rms_m_s3": rms(U[on_course, 0]),
        "steer_rate_rms_rad_s": rms(U[on_course, 1]),
        "lateral_jerk_rms_m_s3": rms(jerk),
        "speed_error_rms_m_s": rms(X[on_course, IX["v"]] - v_ref),
        "time_mean_ms": float(np.mean(t_ms)) if t_ms.size else math.nan,
        "time_std_ms": float(np.std(t_ms)) if t_ms.size else math.nan,
        "time_max_ms": amax(t_ms),
        "time_p99_ms": float(np.percentile(t_ms, 99)) if t_ms.size else math.nan,
        "solver_failures": int(np.sum(log.status != 0)),
        "qp_unconverged": (int(np.sum(log.qp_status != 0)) if log.qp_status is not None
                           else None),
    }
    for key, val in log.time_split.items():
        if key != "time_total":
            out[f"{key}_mean_ms"] = float(1e3 * np.mean(val)) if val.size else math.nan
    return out


def gp_training_data(log: ClosedLoopLog, nominal: VehicleParameters, *, n_points: int = 136,
                     model_dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """``(Z (D, nz), Y (D, 4))``: stage inputs ``[x, ū]`` and residual targets (docstring)."""
    ratio = model_dt / log.dt
    m = int(round(ratio))
    if abs(ratio - m) > 1e-9 or m < 1:
        raise ValueError(f"model_dt / control dt: expected an integer, got {ratio}")
    X = log.X
    n_valid = X.shape[0] - m
    if n_valid < n_points:
        raise ValueError(f"n_points: expected at most {n_valid} (the run has {X.shape[0]} "
                         f"cycles), got {n_points}")
    dist = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(X[:, 0]), np.diff(X[:, 1])))])
    targets = np.linspace(dist[0], dist[n_valid - 1], n_points)
    idx = np.unique(np.searchsorted(dist[:n_valid], targets).clip(0, n_valid - 1))
    return one_step_residuals(log, nominal, idx, m, model_dt)


def one_step_residuals(log: ClosedLoopLog, nominal: VehicleParameters, idx: np.ndarray,
                       m: int, model_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Z (n, nz), Y (n, 4))`` at the cycles ``idx`` (each ``< len(log.X) - m``): the stage
    input ``[x, ū]`` and the residual over one model step of ``m`` cycles (docstring)."""
    X, U = log.X, log.U
    F = vehicle_step_function(nominal, model_dt, 1, name="nominal_step")
    Ubar = np.stack([U[i:i + m].mean(axis=0) for i in idx])
    Z = np.hstack([X[idx], Ubar])
    X_nom = np.asarray(F.map(idx.size)(X[idx].T, Ubar.T)).T
    Y = (X[idx + m] - X_nom) @ residual_matrix()
    return Z, Y


def one_step_calibration(log: ClosedLoopLog, fit: Any, nominal: VehicleParameters, *,
                         model_dt: float = 0.1, W: np.ndarray | None = None
                         ) -> dict[str, Any] | None:
    r"""The GP's one-step predictions along a closed loop against the realized residuals.

    At every cycle ``k`` with a successor one model step later: :math:`y_k` as in
    :func:`gp_training_data` and the prediction :math:`\mathcal N(s_y \odot \tilde\mu,
    s_y^2 \odot \tilde\sigma^2 + \operatorname{diag}(B_d^\top W B_d))` of ``fit``
    (:class:`.gp.FittedResidualGP`, the latent variance the controller propagates;
    ``W``: its process noise :math:`Σ_w`, default none); returns ``{"outputs": {name:
    calibration}, "z": (n, 4), "parts": (n, 4, 3)}`` (:func:`l4acados.study.stats.
    calibration`; ``parts``: the squared error, the latent variance and the noise variance
    per cycle and output, for :func:`variance_decomposition`), ``None`` for a run shorter
    than one model step."""
    from l4acados.study.stats import calibration, z_scores

    m = int(round(model_dt / log.dt))
    n = log.X.shape[0] - m
    if n < 1:
        return None
    Z, Y = one_step_residuals(log, nominal, np.arange(n), m, model_dt)
    ev = fit.model.evaluate(Z, jacobian=False, covariance=True)
    s_y = np.asarray(fit.target_scale, dtype=float)
    mean = ev.value * s_y
    var = np.diagonal(ev.covariance, axis1=1, axis2=2) * s_y ** 2
    latent = var.copy()
    noise = np.zeros_like(var)
    if W is not None:
        Bd = residual_matrix()
        noise = noise + np.diag(Bd.T @ np.asarray(W, dtype=float) @ Bd)[None, :]
        var = var + noise
    z = z_scores(Y, mean, var)
    return {"outputs": {name: calibration(z[:, j]) for j, name in enumerate(RESIDUAL_NAMES)},
            "z": z, "parts": np.stack([(Y - mean) ** 2, latent, noise], axis=-1)}


def variance_decomposition(parts: np.ndarray) -> dict[str, dict[str, float]]:
    r"""Which part of the one-step predictive variance meets the realized error, per
    residual state, from ``parts (n, 4, 3)`` = :math:`(e_k^2, σ^2_{lat,k}, σ^2_{n})` of
    :func:`one_step_calibration` (:math:`e_k = y_k - μ_k`):

    ``mse`` :math:`\overline{e^2}`, ``latent`` :math:`\overline{σ^2_{lat}}` and
    ``noise`` :math:`\overline{σ^2_n}` (means), ``noise_share`` the median of
    :math:`σ^2_n / (σ^2_{lat} + σ^2_n)`, and the 95 % coverage of the latent variance
    alone (``coverage_latent``), of the noise alone (``coverage_noise``) and of both
    (``coverage``): a part alone that already covers more than 95 % is larger than the
    error it stands for.
    """
    parts = np.asarray(parts, dtype=float)
    if parts.ndim != 3 or parts.shape[1:] != (len(RESIDUAL_NAMES), 3):
        raise ValueError(f"parts: expected shape (n, {len(RESIDUAL_NAMES)}, 3), got "
                         f"{parts.shape}")
    e2, lat, noise = parts[:, :, 0], parts[:, :, 1], parts[:, :, 2]

    def cover(v):  # |e| <= Φ⁻¹(0.975) σ (a zero variance covers a zero error only)
        return np.mean(e2 <= 1.959963984540054 ** 2 * v, axis=0)

    tot = lat + noise
    share = np.median(np.divide(noise, tot, out=np.zeros_like(tot), where=tot > 0), axis=0)
    c_all, c_lat, c_noise = cover(tot), cover(lat), cover(noise)
    return {name: {"mse": float(np.mean(e2[:, j])), "latent": float(np.mean(lat[:, j])),
                   "noise": float(np.mean(noise[:, j])), "noise_share": float(share[j]),
                   "coverage": float(c_all[j]), "coverage_latent": float(c_lat[j]),
                   "coverage_noise": float(c_noise[j])}
            for j, name in enumerate(RESIDUAL_NAMES)}
