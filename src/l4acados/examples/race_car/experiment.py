r"""The rows of Table I and how one row runs: what :mod:`.simulate` (the command, tables,
figures) and :mod:`.tasks` (the study's tasks) both need.

A row is one controller (:data:`ROWS`); :class:`_Study` builds it, fits the GP
hyperparameters on the ``nominal-rti`` run and draws the ``D = 400`` data from the
``zo-d0-rti`` run, runs the closed loop and, for every GP row, checks the calibration of
its predictions along the closed loop (:meth:`_Study.calibration`):

- one step: the realized residual :math:`y(k) = B_d^+(x(k+1) - f(x(k), u(k)))` (Eq. 2)
  against the model's prediction :math:`\mathcal N(\mu(z_k), \Sigma^d(z_k) + \Sigma_w)`,
  :math:`z_k = (x(k), u(k))`, as z-scores :math:`(y - \mu)/\sigma` per output
  (:func:`l4acados.study.stats.calibration`: spread and coverage of the 95 / 99 %
  intervals);
- the tube: at stage :math:`j` of the plan made at step :math:`k`, the back-off
  :math:`\beta_j = \gamma\sqrt{C\Sigma_j C^\top}` of the track constraint against the
  realized :math:`\Delta_j(k) = e^c(k+j) - \hat e^c_j(k)`: with a calibrated tube
  :math:`\Delta_j > \beta_j` on a fraction :math:`\le 1 - p` of the steps (the closed
  loop re-plans, so the realized deviation is at most the open-loop one).
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from l4acados.examples.race_car.closed_loop import ClosedLoopResult, run_closed_loop
from l4acados.examples.race_car.controller import MPCCConfig, mpcc_ocp, zoro_description
from l4acados.examples.race_car.model import (
    CarParameters,
    CarSimulator,
    NumericFunction,
    nominal_parameters,
    rk4_function,
    true_parameters,
)
from l4acados.examples.race_car.track import Track

__all__ = ["DEMO_ROWS", "QUICK_ROWS", "ROWS", "TUBE_STAGES", "ModelStudy", "Row", "StudyConfig",
           "single_thread"]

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
#: stages j of the plan whose back-off is checked against the realized e_c(k+j) - ê_c,j(k)
TUBE_STAGES = (1, 2, 5, 10, 20, 30)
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
    #: GP prior mean: a constant per output fitted with the other hyperparameters, or zero
    gp_mean: Literal["constant", "zero"] = "constant"
    #: the D = 0 row's prior: moment-matched to the residual (:func:`.gp.moment_prior`),
    #: or the marginal-likelihood hyperparameters of the other rows
    prior: Literal["moments", "likelihood"] = "moments"
    #: the inducing-point row's approximation (``SubsetOfRegressors(variance=...)``): FITC
    #: (calibrated one-step predictions), DTC (SoR's mean, the prior's variance away from
    #: the inducing points) or the paper's subset of regressors (overconfident)
    inducing_variance: Literal["fitc", "dtc", "sor"] = "fitc"
    #: GP likelihood noise: fixed at the process noise :math:`B_d^+ \Sigma_w B_d^{+\top}`
    #: the controller propagates (Eq. 2's measurement noise v(k)), or fitted with the other
    #: hyperparameters (then the latent variance absorbs part of the noise, counted twice)
    gp_noise: Literal["process", "fitted"] = "process"
    progress: bool = True
    use_cython: bool | None = None  #: the controllers' default: ctypes OCP solver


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
        self.prior = None  #: the D = 0 row's hyperparameters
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
            return gp.residual_model(self.prior)
        feats, targets = self._data(self.results[_DEPENDS["d400"]])
        rng = np.random.default_rng(self.cfg.seed)
        idx = rng.choice(len(feats), size=min(row.D, len(feats)), replace=False)
        inducing = 10 if row.gp == "inducing" else None
        return gp.residual_model(self.hyper, feats[idx], targets[idx], inducing=inducing,
                                 inducing_variance=self.cfg.inducing_variance)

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
                               max_points=self.cfg.gp_fit_points, seed=self.cfg.seed,
                               constant_mean=self.cfg.gp_mean == "constant",
                               noise=None if self.cfg.gp_noise == "fitted" else
                               np.asarray(self.cfg.noise_std, dtype=float) ** 2)
        self.prior = gp.moment_prior(self.hyper, targets) if self.cfg.prior == "moments" \
            else self.hyper
        self.fit_seconds = time.perf_counter() - t0
        logger.info("GP hyperparameters fitted in %.1f s: %s; prior (D = 0): %s",
                    self.fit_seconds, self.hyper.as_dict(), self.prior.as_dict())

    # --------------------------------------------------------------- one row
    def run(self, row: Row, x0: np.ndarray | None = None) -> ClosedLoopResult:
        mpc, model, params = self._controller(row)
        sim = CarSimulator(dt=self.mpcc.dt, noise_std=self.cfg.noise_std, rng=self.cfg.seed)
        on_step = before = None
        if row.gp == "exact/online":
            from l4acados.examples.race_car import gp

            F = NumericFunction(rk4_function(self.mpcc.dt, self.mpcc.num_steps, params,
                                             name="car_online"))
            p = params.vector()

            def on_step(k, x, u, x_next):
                t0 = time.perf_counter()
                model.record_datapoint(np.concatenate([x, u]), x_next, F(x, u, p), gp.B_D)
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
            observe=None if model is None else self._observer(model, row),
            progress=self.cfg.progress, desc=row.key)
        self.results[row.key] = res
        return res


    def _observer(self, model, row: Row):
        """What the calibration check needs at every step (untimed): the model's one-step
        prediction of ``y(k)`` at ``z(k) = (x(k), u(k))`` (latent mean and variance), the
        stage-1 back-off of the track constraint and the planned ``e_c`` at stage 1."""
        from l4acados.examples.race_car import gp

        twin = self._residual_model(row) if row.gp == "inducing" else None
        track = self.track

        def observe(mpc, x, u, X_pred):
            mu, var = gp.one_step_prediction(model, np.concatenate([x, u])[None], twin)
            beta = np.nan_to_num(mpc.get_backoffs()["uh"][:, 0])
            beta[-1] = mpc.get_backoffs()["uh_e"][0]
            return {"mu": mu[0], "var": var[0], "backoff": beta,
                    "ec_pred": track.errors(X_pred[:, :2], X_pred[:, 8])[0]}
        return observe


    def calibration(self, res: ClosedLoopResult, gamma: float) -> dict[str, Any] | None:
        """Calibration of a GP row's one-step predictions along its closed loop (``None``
        for rows without GP): z-scores ``(y(k) - μ(k)) / σ(k)`` per output, with
        ``y(k) = B_d⁺ (x(k+1) - f(x(k), u(k)))`` and ``σ² = Σ^d + Σ_w`` (the variance the
        covariance propagation gives ``y``), and the stage-1 back-off ``β₁`` of the track
        constraint against the realized change ``Δ(k) = e_c(k+1) - ê_c,1(k)`` from the
        plan: ``Δ / (β₁/γ)`` and the rate of ``Δ > β₁`` (target ``1 - p``)."""
        from l4acados.examples.race_car import gp
        from l4acados.study.stats import calibration, z_scores

        obs = res.observed
        if obs is None:
            return None
        ok = np.isin(res.status, (0, 2))
        y = gp.transition_targets(res.X[:-1], res.U, res.X_next, self.nominal,
                                  self.mpcc.dt, self.mpcc.num_steps)
        var = obs["var"] + np.asarray(self.cfg.noise_std) ** 2
        z = z_scores(y, obs["mu"], var)[ok]
        tube = {}
        n = res.n
        for j in TUBE_STAGES:
            if j >= n:
                continue
            delta = res.dist[j:n] - obs["ec_pred"][:n - j, j]
            beta = obs["backoff"][:n - j, j]
            sel = ok[:n - j]
            tube[str(j)] = {
                "backoff_mean": float(np.mean(beta[sel])),
                "delta_mean": float(np.mean(delta[sel])),
                "delta_std": float(np.std(delta[sel])),
                "exceed_upper": float(np.mean(delta[sel] > beta[sel])),
                "exceed_lower": float(np.mean(delta[sel] < -beta[sel]))}
        return {
            "outputs": {name: calibration(z[:, j]) for j, name in enumerate(gp.OUTPUT_NAMES)},
            "z": z, "tube": tube,
            "residual": {"mean": y[ok].mean(axis=0), "rms": np.sqrt((y[ok] ** 2).mean(axis=0)),
                         "std": y[ok].std(axis=0),
                         "sigma_mean": np.sqrt(var[ok]).mean(axis=0),
                         "mu_rms": np.sqrt((obs["mu"][ok] ** 2).mean(axis=0))}}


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


# --------------------------------------------------------------- for scripts (benchmarks)
class ModelStudy(_Study):
    """The study with residual models given from outside, for scripts such as
    ``benchmarks/bench_gp_scaling.py``: a row whose key is in :attr:`models` runs with
    that model (any other row builds its own, as in the study).

    ``transitions(res)`` gives a run's GP features ``(n, 5)`` and targets ``(n, 3)``
    (Eq. 2); ``fit_hyperparameters()`` fits :attr:`hyper` on the ``nominal-rti`` run
    (which must have been run).
    """

    def __init__(self, cfg: StudyConfig, mpcc: MPCCConfig, track: Track,
                 cache_dir: str | os.PathLike | None = None):
        super().__init__(cfg, mpcc, track, cache_dir)
        self.models: dict[str, Any] = {}

    def _residual_model(self, row: Row):
        model = self.models.get(row.key)
        return model if model is not None else super()._residual_model(row)

    def transitions(self, res: ClosedLoopResult) -> tuple[np.ndarray, np.ndarray]:
        return self._data(res)

    def fit_hyperparameters(self) -> None:
        self._fit_hyperparameters()


def single_thread(*, gp: bool = True) -> contextlib.AbstractContextManager[None]:
    """One torch and BLAS thread (the paper's CPU-T1) inside the ``with`` block."""
    return _single_thread(gp=gp)
