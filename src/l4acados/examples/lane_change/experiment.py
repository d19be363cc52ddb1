r"""The lane-change experiment itself (:func:`run_experiment`): what :mod:`.simulate` (the
command, tables, figures) and :mod:`.tasks` (the study's tasks) both need.

Besides the closed-loop metrics, every zoGPMPC run gets a calibration check of its GP
along the closed loop (:func:`.closed_loop.one_step_calibration`): the realized residual
over one model step, :math:`y_k = B_d^\top(x(t_k + Δt) - F(x(t_k), \bar u_k))`, against
the GP's prediction :math:`\mathcal N(\mu(z_k), \Sigma^d(z_k) + B_d^\top Σ_w B_d)` at
every control cycle, as z-scores per residual state. :math:`Σ_w` is the GP's learned noise
(:meth:`.gp.FittedResidualGP.process_noise`), the process noise the controller propagates
(``gp_noise="learned"``). For GP data from an excited run the same check runs on a
held-out identification run (excitation seed + :data:`HELD_OUT_SEED_OFFSET`): the GP's
calibration where it was trained, next to the closed loop's (:mod:`.simulate` has the
numbers). Each check also splits the predictive variance into its latent and noise parts
against the realized squared error (:func:`.closed_loop.variance_decomposition`), and
``result["gp"][key]["noise_at_lower_bound"]`` flags outputs whose fitted noise is held at
its lower bound ``min_noise`` (:func:`noise_at_bound`; logged as a warning).
"""

from __future__ import annotations

import logging
import os
from typing import Any

import numpy as np

from l4acados.examples.lane_change.closed_loop import (
    RESIDUAL_NAMES,
    ClosedLoopLog,
    InputExcitation,
    compute_metrics,
    gp_training_data,
    one_step_calibration,
    run_closed_loop,
    start_state,
)
from l4acados.examples.lane_change.controller import (
    LaneChangeMPC,
    MpcSettings,
    make_nominal_mpc,
    make_zogpmpc,
)
from l4acados.examples.lane_change.course import IsoDoubleLaneChange
from l4acados.examples.lane_change.gp import MIN_NOISE
from l4acados.examples.lane_change.model import (
    INPUT_NAMES,
    NX,
    STATE_NAMES,
    gp_input_indices,
    nominal_vehicle,
    true_vehicle,
)

__all__ = ["GP_FEATURE_SETS", "GP_NOISE_MODES", "NOISE_BOUND_MARGIN", "label", "noise_at_bound",
           "run_experiment"]

logger = logging.getLogger(__name__)

#: name -> indices into z = [x, u] of the GP inputs
GP_FEATURE_SETS: dict[str, np.ndarray] = {
    "paper": gp_input_indices(),
    "paper+rates": np.concatenate([gp_input_indices(), [NX + 0, NX + 1]]),
}

def _limit_threads(n: int) -> None:
    """One thread for torch and BLAS: small matrices, a shared machine, stable timings."""
    import scipy.linalg  # noqa: F401  (load scipy's BLAS before limiting it)
    import torch

    torch.set_num_threads(n)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: without it BLAS keeps its default thread count
        return
    threadpool_limits(n)


#: the held-out identification run of excitation seed s has seed s + this offset
HELD_OUT_SEED_OFFSET = 1000
#: calibration key of a row's GP on its held-out identification run: row name + this
HELD_OUT_SUFFIX = ": GP on a held-out identification run"
#: how the GP's fitted likelihood noise enters the controller and the calibration
GP_NOISE_MODES = ("learned", "latent")


def run_experiment(*, quick: bool = False, features: tuple[str, ...] = ("paper+rates",),
                   datasets: tuple[str, ...] = ("excited", "plain"),
                   excitation: float = 0.05, seeds: tuple[int, ...] | None = None,
                   n_points: int = 136, probability: float = 0.95,
                   gp_iterations: int = 200, min_noise: float = MIN_NOISE,
                   gp_noise: str = "learned", lengthscale_prior: str | None = "range-gamma",
                   exact_reference: bool | None = None, cache_dir: str | os.PathLike | None = None,
                   progress: bool = False) -> dict[str, Any]:
    """Run the controllers; returns ``{"logs": [...], "metrics": {...}, "gp": {...}, ...}``.

    ``datasets``: where the GP data come from: ``"plain"`` the nominal run itself (the
    paper's protocol), ``"excited"`` a second nominal run whose applied rates carry a
    random excitation of ``excitation`` rad/s on δ̇_des and ``10 * excitation`` m/s³ on
    ȧ_x (:class:`.closed_loop.InputExcitation`). One zoGPMPC run per (features, dataset);
    for the excited dataset one per excitation seed in ``seeds`` (default ``(0,)`` with
    ``quick``, else ``(0, 1, 2, 3, 4)``): the first seed's run goes into the table and the
    figures, all of them into ``result["robustness"]``; the calibration of every zoGPMPC
    run's GP into ``result["calibration"][run name]`` (module docstring).

    ``gp_noise``: ``"learned"`` (default) the GP's fitted likelihood noise is the
    controller's process noise, :math:`Σ_w` = :meth:`.gp.FittedResidualGP.process_noise`,
    and the calibration's prediction is latent + that noise; ``"latent"`` the earlier
    setup: :math:`Σ_w = 0` and the latent variance alone (the noise dropped).

    ``lengthscale_prior``: the GP lengthscales' hyperprior, one of
    :data:`.gp.LENGTHSCALE_PRIORS` (default ``"range-gamma"``, see :mod:`.gp`).
    """
    if gp_noise not in GP_NOISE_MODES:
        raise ValueError(f"gp_noise: expected one of {GP_NOISE_MODES}, got {gp_noise!r}")
    for f in features:
        if f not in GP_FEATURE_SETS:
            raise ValueError(f"features: expected names in {sorted(GP_FEATURE_SETS)}, got {f!r}")
    for d in datasets:
        if d not in ("plain", "excited"):
            raise ValueError(f"datasets: expected 'plain' or 'excited', got {d!r}")
    if "excited" in datasets and not excitation > 0:
        raise ValueError(f"excitation: expected > 0 for the excited dataset, got {excitation}")
    from l4acados.examples.lane_change.controller import INPUT_LOWER, INPUT_UPPER
    from l4acados.examples.lane_change.gp import (
        fit_residual_gp,
        linear_explained_variance,
        spectral_radius,
    )

    exact_reference = (not quick) if exact_reference is None else exact_reference
    seeds = ((0,) if quick else (0, 1, 2, 3, 4)) if seeds is None else tuple(seeds)
    if not seeds:
        raise ValueError("seeds: expected at least one excitation seed")
    course = IsoDoubleLaneChange(vehicle_width=true_vehicle().width)
    settings = MpcSettings()
    truth, nominal = true_vehicle(), nominal_vehicle()
    x0 = start_state(course, settings.v_ref)
    logs: list[ClosedLoopLog] = []
    metrics: dict[str, dict[str, Any]] = {}

    robustness: dict[str, list[dict[str, Any]]] = {}
    calibration: dict[str, dict[str, Any] | None] = {}

    def run(name: str, ctl: Any, covariances: bool = False, record: bool = True):
        ctl.initialize(x0)
        log = run_closed_loop(ctl, truth, x0, name=name, covariances=covariances,
                              progress=progress)
        if record:
            logs.append(log)
            metrics[name] = compute_metrics(log, course, truth, settings.v_ref)
            logger.info("%s: %s", name, metrics[name])
        return log

    if exact_reference:
        run("MPC on the true model (reference)", LaneChangeMPC(
            make_nominal_mpc(course, settings, par=truth, cache_dir=cache_dir), settings))
    nominal_mpc = make_nominal_mpc(course, settings, cache_dir=cache_dir)
    plain = run("nominal SQP-RTI", LaneChangeMPC(nominal_mpc, settings))
    runs: list[tuple[str, int | None, ClosedLoopLog]] = []
    held_out: dict[int, ClosedLoopLog] = {}
    if "excited" in datasets:
        amplitude = np.array([10.0 * excitation, excitation, 0.0])
        hold = int(round(settings.dt / plain.dt))

        def identification_run(seed: int) -> ClosedLoopLog:
            ctl = InputExcitation(LaneChangeMPC(nominal_mpc, settings), amplitude,
                                  hold_cycles=hold, seed=seed, lower=INPUT_LOWER,
                                  upper=INPUT_UPPER)
            return run(f"identification run (seed {seed})", ctl, record=False)

        for seed in seeds:
            runs.append(("excited", seed, identification_run(seed)))
            # an independent run of the training distribution: the GP's calibration where
            # it was trained, next to the closed loop's (which leaves that distribution)
            held_out[seed] = identification_run(HELD_OUT_SEED_OFFSET + seed)
    if "plain" in datasets:
        runs.append(("plain", None, plain))
    z0 = np.concatenate([x0, [0.0, 0.0, settings.v_ref]])
    gp_info: dict[str, Any] = {
        "data_points": n_points, "excitation": excitation, "seeds": list(seeds),
        "min_noise": min_noise, "gp_noise": gp_noise, "lengthscale_prior": lengthscale_prior,
        "spectral_radius_at_start": {"true model": spectral_radius(truth, z0, settings.dt),
                                     "nominal model": spectral_radius(nominal, z0,
                                                                      settings.dt)}}
    for d, seed, log in runs:
        if log.aborted is not None:
            raise RuntimeError(f"the {d} data run stopped early ({log.aborted}): no GP data")
        Z, Y = gp_training_data(log, nominal, n_points=n_points, model_dt=settings.dt)
        first = seed is None or seed == seeds[0]
        for f in features:
            key = f"{f}/{d}" + ("" if seed is None else f"/seed{seed}")
            fit = fit_residual_gp(Z, Y, iterations=gp_iterations, min_noise=min_noise,
                                  feature_indices=GP_FEATURE_SETS[f],
                                  lengthscale_prior=lengthscale_prior)
            names = [(STATE_NAMES + INPUT_NAMES)[i] for i in GP_FEATURE_SETS[f]]
            rho = spectral_radius(nominal, z0, settings.dt, fit)
            gp_info[key] = {
                "inputs": names, "dataset": d, "seed": seed, "train_seconds": fit.train_seconds,
                "final_loss": fit.final_loss, "hyperparameters": fit.hyperparameters,
                "feature_scale": fit.feature_scale.tolist(),
                "target_scale": fit.target_scale.tolist(),
                "input_range": fit.input_range.tolist(),
                "process_noise_std": np.sqrt(np.diag(fit.process_noise())[3:7]).tolist(),
                "linear_r2_of_targets": linear_explained_variance(
                    Z, Y, GP_FEATURE_SETS[f]).tolist(),
                "noise_at_lower_bound": noise_at_bound(fit, min_noise)}
            if any(gp_info[key]["noise_at_lower_bound"]):
                logger.warning("%s: the GP's fitted noise is at its lower bound min_noise = "
                               "%g for %s: it is the bound, not an estimate, and the "
                               "predictive variance near the data scales with it", key,
                               min_noise, ", ".join(n for n, b in zip(
                                   RESIDUAL_NAMES, gp_info[key]["noise_at_lower_bound"],
                                   strict=True) if b))
            if first:
                gp_info["spectral_radius_at_start"][f"nominal + GP ({key})"] = rho
            W = fit.process_noise() if gp_noise == "learned" else None
            mpc = make_zogpmpc(course, settings, fit.B, fit.model, probability=probability,
                               W=W, cache_dir=cache_dir)
            name = label(f, d)
            log_zo = run(name if first else f"{name} seed {seed}", LaneChangeMPC(mpc, settings),
                         covariances=True, record=first)
            calibration[log_zo.name] = one_step_calibration(log_zo, fit, nominal,
                                                            model_dt=settings.dt, W=W)
            if seed is not None:
                calibration[f"{log_zo.name}{HELD_OUT_SUFFIX}"] = one_step_calibration(
                    held_out[seed], fit, nominal, model_dt=settings.dt, W=W)
            m = metrics[name] if first else compute_metrics(log_zo, course, truth,
                                                             settings.v_ref)
            robustness.setdefault(name, []).append(
                {"seed": seed, "spectral_radius_at_start": rho, **m})
    return {"course": course, "settings": settings, "logs": logs, "metrics": metrics,
            "robustness": robustness, "gp": gp_info, "probability": probability,
            "gp_iterations": gp_iterations, "calibration": calibration}


#: a fitted noise below this multiple of its lower bound counts as held at the bound
NOISE_BOUND_MARGIN = 1.5


def noise_at_bound(fit: Any, min_noise: float) -> list[bool]:
    """Per GP output: is the fitted (standardized) likelihood noise of ``fit``
    (:class:`.gp.FittedResidualGP`) held at its lower bound ``min_noise`` (below
    :data:`NOISE_BOUND_MARGIN` times it)? There the noise is the bound, not an estimate."""
    noise = np.asarray(fit.hyperparameters["noise"], dtype=float)
    return [bool(n < NOISE_BOUND_MARGIN * min_noise) for n in noise]


def label(features: str, dataset: str) -> str:
    """Table name of the zoGPMPC run with GP ``features`` trained on ``dataset``."""
    inputs = {"paper": "paper GP inputs", "paper+rates": "GP inputs + ȧ_x, δ̇_des"}[features]
    data = {"excited": "data: excited run", "plain": "data: nominal run"}[dataset]
    return f"zoGPMPC ({inputs}; {data})"
