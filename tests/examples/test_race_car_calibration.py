"""The calibration check of the GP rows (issue 22): the statistics on cases with a known
answer, the moment-matched prior, and the one-step prediction of every GP model kind."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from l4acados.study.stats import calibration, z_scores


def test_calibration_of_samples_from_the_predicted_gaussian():
    """y ~ N(μ, σ²) with a different μ, σ per sample: z ~ N(0, 1), so mean 0, std 1 and
    the coverage of each level within 4 binomial standard errors."""
    rng = np.random.default_rng(0)
    n = 20000
    mu = rng.uniform(-3, 3, n)
    sd = rng.uniform(0.1, 2.0, n)
    y = mu + sd * rng.standard_normal(n)
    c = calibration(z_scores(y, mu, sd ** 2), levels=(0.5, 0.95, 0.99))
    assert c["n"] == n
    assert abs(c["mean"]) < 4 / math.sqrt(n)
    assert c["std"] == pytest.approx(1.0, abs=0.03)
    assert c["rms"] == pytest.approx(1.0, abs=0.03)
    for key, level in (("50", 0.5), ("95", 0.95), ("99", 0.99)):
        se = math.sqrt(level * (1 - level) / n)
        assert c["coverage_se"][key] == pytest.approx(se)
        assert abs(c["coverage"][key] - level) < 4 * se, key


def test_calibration_of_an_overconfident_and_a_biased_prediction():
    """σ half the true one: z ~ N(0, 4), the 95 % interval covers P(|N(0,1)| <= 0.98);
    a bias of one σ: z ~ N(1, 1), mean 1 and rms √2."""
    rng = np.random.default_rng(1)
    n = 20000
    y = rng.standard_normal(n)
    half = calibration(z_scores(y, np.zeros(n), np.full(n, 0.25)))
    expected = 2 * norm.cdf(0.5 * norm.ppf(0.975)) - 1
    assert half["coverage"]["95"] == pytest.approx(expected, abs=0.015)
    assert half["std"] == pytest.approx(2.0, abs=0.06)
    biased = calibration(z_scores(y, -np.ones(n), np.ones(n)))
    assert biased["mean"] == pytest.approx(1.0, abs=0.03)
    assert biased["rms"] == pytest.approx(math.sqrt(2.0), abs=0.03)
    assert biased["coverage"]["95"] == pytest.approx(
        norm.cdf(1.96 - 1) - norm.cdf(-1.96 - 1), abs=0.015)


def test_calibration_rejects_bad_input():
    with pytest.raises(ValueError, match="one shape"):
        z_scores(np.zeros(3), np.zeros(2), np.ones(3))
    with pytest.raises(ValueError, match="positive variance"):
        z_scores(np.zeros(2), np.zeros(2), np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="levels"):
        calibration(np.zeros(3), levels=(1.5,))
    assert calibration(np.array([np.nan, np.inf]))["n"] == 0


@pytest.fixture(scope="module")
def residuals():
    """Targets with a systematic part (a mean) and a spread, and features for them."""
    rng = np.random.default_rng(2)
    feats = rng.normal(size=(150, 5))
    targets = np.column_stack([0.02 + 0.01 * rng.standard_normal(150),
                               -0.03 + 0.04 * np.sin(feats[:, 1]),
                               0.1 + 0.3 * rng.standard_normal(150)])
    return feats, targets


@pytest.mark.parametrize("constant_mean", [True, False])
def test_moment_prior_predicts_the_residuals_mean_and_second_moment(residuals,
                                                                    constant_mean):
    """Without data the GP predicts N(m, s + σ_n²) everywhere: m the residual's mean
    (zero-mean GP: 0), s + σ_n² its second moment about m."""
    pytest.importorskip("gpytorch")
    from l4acados.examples.race_car import gp

    feats, targets = residuals
    hyper = gp.fit_gp(feats, targets, iterations=5, constant_mean=constant_mean)
    prior = gp.moment_prior(hyper, targets)
    m = targets.mean(axis=0) if constant_mean else np.zeros(3)
    z = np.random.default_rng(3).normal(size=(4, 12))
    mu, var = gp.one_step_prediction(gp.residual_model(prior), z)
    np.testing.assert_allclose(mu, np.broadcast_to(m, (4, 3)), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(var + prior.noise, np.broadcast_to(
        np.mean((targets - m) ** 2, axis=0), (4, 3)), rtol=1e-9)
    np.testing.assert_array_equal(prior.noise, hyper.noise)


def test_fit_with_the_process_noise_keeps_it_and_fits_the_rest(residuals):
    """``fit_gp(noise=...)`` (the study's ``gp_noise="process"``): the likelihood noise stays
    at the given process noise, the other hyperparameters move; the moment-matched prior then
    predicts the residual's second moment as ``s + noise``."""
    pytest.importorskip("gpytorch")
    from l4acados.examples.race_car import gp

    feats, targets = residuals
    noise = np.array([1e-4, 2e-4, 1e-2])
    free = gp.fit_gp(feats, targets, iterations=20)
    fixed = gp.fit_gp(feats, targets, iterations=20, noise=noise)
    np.testing.assert_allclose(fixed.noise, noise, rtol=1e-12)
    assert np.max(np.abs(free.noise / noise - 1.0)) > 0.1  # fitted, it goes elsewhere
    start = np.maximum(feats[:300].std(axis=0), 1e-3)
    assert np.all(np.abs(fixed.lengthscale / start - 1.0).max(axis=1) > 1e-3)  # fitted
    prior = gp.moment_prior(fixed, targets)
    second = np.mean((targets - targets.mean(axis=0)) ** 2, axis=0)
    np.testing.assert_allclose(prior.outputscale + noise,
                               np.maximum(second, noise + 0.01 * second), rtol=1e-12)


def test_one_step_prediction_of_every_model_kind(residuals):
    """Exact: the model's own prediction; subset of regressors: a twin with the model's
    inducing points predicts what the model predicts, and the model is left alone."""
    pytest.importorskip("gpytorch")
    from l4acados.examples.race_car import gp

    feats, targets = residuals
    hyper = gp.fit_gp(feats, targets, iterations=5)
    rng = np.random.default_rng(4)
    z = np.zeros((6, 12))
    z[:, list(gp.FEATURE_INDICES)] = rng.normal(size=(6, 5))
    exact = gp.residual_model(hyper, feats, targets)
    ev = exact.evaluate(z, jacobian=False, covariance=True)
    mu, var = gp.one_step_prediction(exact, z)
    np.testing.assert_array_equal(mu, ev.value)
    np.testing.assert_array_equal(var, np.diagonal(ev.covariance, axis1=1, axis2=2))

    sor = gp.residual_model(hyper, feats, targets, inducing=4)
    twin = gp.residual_model(hyper, feats, targets, inducing=4)
    trajectory = np.zeros((30, 12))
    trajectory[:, list(gp.FEATURE_INDICES)] = rng.normal(size=(30, 5))
    sor.evaluate(trajectory, covariance=True)  # places the inducing points along it
    inducing = sor.inducing_points
    mu, var = gp.one_step_prediction(sor, z, twin)
    ev = sor.evaluate(z, jacobian=False, covariance=True)
    np.testing.assert_allclose(mu, ev.value, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(var, np.diagonal(ev.covariance, axis1=1, axis2=2),
                               rtol=1e-10, atol=1e-16)
    np.testing.assert_array_equal(sor.inducing_points, inducing)
    with pytest.raises(ValueError, match="twin"):
        gp.one_step_prediction(sor, z)
