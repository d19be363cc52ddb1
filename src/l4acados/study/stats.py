r"""Summaries over seeds: mean ± std with a Student-t confidence interval, and rates.

For values :math:`v_1..v_S` (one per seed):

.. math:: \bar v = \tfrac1S \sum_s v_s,\qquad
   s_v = \sqrt{\tfrac{1}{S-1}\sum_s (v_s - \bar v)^2},\qquad
   \bar v \pm t_{S-1,\,(1+c)/2}\, s_v / \sqrt S,

the interval for the mean at confidence :math:`c` (default 95 %); with one seed the
standard deviation is 0 and the interval is undefined (``None``).

Violation rates are computed per seed (violating steps / steps) and summarised like any
other value: the steps of one closed-loop run are correlated in time, so a binomial
interval over all pooled steps would be too narrow; the seeds are independent.

*Calibration* of a Gaussian one-step prediction :math:`y_k \sim \mathcal N(\mu_k,
\sigma_k^2)` (per output) from the realized :math:`y_k`: the z-scores
:math:`z_k = (y_k - \mu_k)/\sigma_k` are :math:`\mathcal N(0, 1)` when the prediction is
right, so their mean is 0, their standard deviation 1, their root mean square
:math:`\sqrt{\overline{z^2}}` 1, and the central interval of level :math:`c`,
:math:`|z| \le \Phi^{-1}((1+c)/2)`, covers a fraction :math:`c` of them (coverage). With
:math:`n` independent samples the coverage has the binomial standard error
:math:`\sqrt{c(1-c)/n}` (:func:`calibration` reports it as ``coverage_se``; steps of one
run are correlated, so take the spread over seeds for an interval).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Summary", "calibration", "summarize", "z_scores"]


@dataclass(frozen=True)
class Summary:
    """Mean, sample standard deviation and confidence interval of ``n`` values."""

    mean: float
    std: float
    n: int
    ci_low: float | None
    ci_high: float | None
    confidence: float

    def as_dict(self) -> dict[str, float | int | None]:
        """The summary as a JSON-ready dict (``mean, std, n, ci_low, ci_high, confidence``)."""
        return {"mean": self.mean, "std": self.std, "n": self.n, "ci_low": self.ci_low,
                "ci_high": self.ci_high, "confidence": self.confidence}

    def format(self, digits: int = 2, *, scale: float = 1.0, ci: bool = True) -> str:
        """``"m ± s [lo, hi]"`` (one value: ``"m"``), values multiplied by ``scale``."""
        m = f"{scale * self.mean:.{digits}f}"
        if self.n < 2:
            return m
        out = f"{m} ± {scale * self.std:.{digits}f}"
        if ci and self.ci_low is not None:
            out += f" [{scale * self.ci_low:.{digits}f}, {scale * self.ci_high:.{digits}f}]"
        return out


def summarize(values: Sequence[float], confidence: float = 0.95, *,
              bounds: tuple[float, float] | None = None) -> Summary:
    """:class:`Summary` of ``values`` (module docstring); NaNs are left out. ``bounds``:
    the range the quantity lives in (e.g. ``(0, 1)`` for rates), to which the interval is
    clipped."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a value in (0, 1), got {confidence}")
    v = [float(x) for x in values if not math.isnan(float(x))]
    n = len(v)
    if n == 0:
        return Summary(math.nan, math.nan, 0, None, None, confidence)
    mean = math.fsum(v) / n
    if n == 1:
        return Summary(mean, 0.0, 1, None, None, confidence)
    std = math.sqrt(math.fsum((x - mean) ** 2 for x in v) / (n - 1))
    from scipy.stats import t

    half = float(t.ppf(0.5 * (1.0 + confidence), n - 1)) * std / math.sqrt(n)
    lo, hi = mean - half, mean + half
    if bounds is not None:
        lo, hi = max(lo, bounds[0]), min(hi, bounds[1])
    return Summary(mean, std, n, lo, hi, confidence)


def z_scores(y: np.ndarray, mean: np.ndarray, var: np.ndarray) -> np.ndarray:
    """``(y - mean) / sqrt(var)`` for arrays of one shape, e.g. ``(n, ng)``; raises
    ``ValueError`` on mismatched shapes or a variance that is not positive."""
    y, mean, var = (np.asarray(a, dtype=float) for a in (y, mean, var))
    if not y.shape == mean.shape == var.shape:
        raise ValueError(f"z_scores: expected y, mean and var of one shape, got {y.shape}, "
                         f"{mean.shape}, {var.shape}")
    if np.any(~(var > 0.0)):
        raise ValueError("z_scores: expected a positive variance, got "
                         f"min {np.nanmin(var) if var.size else 'empty'}")
    return (y - mean) / np.sqrt(var)


def calibration(z: np.ndarray, levels: Sequence[float] = (0.95, 0.99)) -> dict[str, Any]:
    """Calibration of the z-scores ``z: (n,)`` (module docstring): ``n``, ``mean``,
    ``std`` (sample), ``rms``, and per level ``c`` (keys ``"95"``, ``"99"``, ...) the
    ``coverage`` of ``|z| <= Φ⁻¹((1+c)/2)`` with its binomial ``coverage_se``.
    Non-finite scores are left out of all of these and counted in ``n_nonfinite``."""
    from scipy.stats import norm

    zz = np.asarray(z, dtype=float).ravel()
    finite = np.isfinite(zz)
    zz = zz[finite]
    n = int(zz.size)
    out: dict[str, Any] = {
        "n": n, "n_nonfinite": int(finite.size - n), "mean": float(np.mean(zz)) if n else math.nan,
        "std": float(np.std(zz, ddof=1)) if n > 1 else math.nan,
        "rms": float(np.sqrt(np.mean(zz ** 2))) if n else math.nan,
        "coverage": {}, "coverage_se": {}}
    for c in levels:
        if not 0.0 < c < 1.0:
            raise ValueError(f"levels: expected values in (0, 1), got {c}")
        key = f"{100 * c:g}"
        half = float(norm.ppf(0.5 * (1.0 + c)))
        out["coverage"][key] = float(np.mean(np.abs(zz) <= half)) if n else math.nan
        out["coverage_se"][key] = math.sqrt(c * (1.0 - c) / n) if n else math.nan
    return out
