r"""Residual models from plain numpy callables.

``fun(z) -> value`` takes the whole batch ``z: (N, nz)`` and returns ``(N, ng)``;
``jac(z) -> (N, ng, nz)`` likewise. :class:`FiniteDifferenceResidualModel` differentiates
a black box with one batched call per perturbed coordinate: central differences
:math:`\partial g/\partial z_j \approx (g(z + h e_j) - g(z - h e_j)) / 2h` use ``2 nz``
extra rows stacked into a single call of shape ``(2 nz N, nz)``.

Hessians ``(N, ng, nz, nz)`` (``evaluate(..., hessian=True)``): :class:`CallableResidualModel`
calls the user's ``hessian(z)``; built without one it raises :class:`NotImplementedError`
(no silent finite differences of a function the user differentiated by hand: wrap ``fun``
in :class:`FiniteDifferenceResidualModel` for those). :class:`FiniteDifferenceResidualModel`
takes central second differences with the relative ``hessian_step`` in one batched call
(:func:`l4acados.models._hessian.finite_difference_hessian`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np

from l4acados.models._hessian import finite_difference_hessian
from l4acados.models.base import ResidualEvaluation, ResidualModel

__all__ = ["CallableResidualModel", "FiniteDifferenceResidualModel"]

ArrayFun = Callable[[np.ndarray], np.ndarray]


class CallableResidualModel(ResidualModel):
    """Wrap ``fun`` (and optionally ``jac``) taking the whole batch ``z: (N, nz)``.

    Without ``jac`` the Jacobian is ``None`` ("use zero"): wrap ``fun`` in
    :class:`FiniteDifferenceResidualModel` to differentiate it instead.
    ``covariance``, if given, maps ``z: (N, nz)`` to ``(N, ng, ng)``; ``hessian``, if
    given, maps ``z: (N, nz)`` to ``(N, ng, nz, nz)`` (without it a Hessian request raises
    :class:`NotImplementedError`).
    """

    def __init__(self, fun: ArrayFun, jac: ArrayFun | None = None, *,
                 covariance: ArrayFun | None = None, hessian: ArrayFun | None = None,
                 input_dim: int | None = None, output_dim: int | None = None):
        if not callable(fun):
            raise TypeError(f"fun must be callable, got {type(fun).__name__}")
        if jac is not None and not callable(jac):
            raise TypeError(f"jac must be callable or None, got {type(jac).__name__}")
        if hessian is not None and not callable(hessian):
            raise TypeError(f"hessian must be callable or None, got {type(hessian).__name__}")
        self._fun, self._jac, self._cov, self._hess = fun, jac, covariance, hessian
        self._input_dim, self._output_dim = input_dim, output_dim

    @property
    def provides_covariance(self) -> bool:
        """Whether a ``covariance`` function was given."""
        return self._cov is not None

    def _evaluate_hessian(self, z, *, jacobian, covariance):
        if self._hess is None:
            raise NotImplementedError("hessian requested, but this CallableResidualModel was "
                                      "built without a hessian function: expected "
                                      "CallableResidualModel(fun, jac, hessian=...) or a "
                                      "FiniteDifferenceResidualModel")
        out = self._evaluate(z, jacobian=jacobian, covariance=covariance)
        return ResidualEvaluation(out.value, out.jacobian, out.covariance, self._hess(z))

    def _evaluate(self, z, *, jacobian, covariance):
        value = self._fun(z)
        jac = self._jac(z) if (jacobian and self._jac is not None) else None
        if covariance and self._cov is None:
            raise TypeError("covariance requested, but this CallableResidualModel was built "
                            "without a covariance function")
        cov = self._cov(z) if covariance else None
        return ResidualEvaluation(value, jac, cov)


class FiniteDifferenceResidualModel(ResidualModel):
    """Black-box ``fun`` with a batched finite-difference Jacobian.

    ``step`` is relative: the perturbation of coordinate ``j`` is
    ``step * max(1, |z_j|)``; ``hessian_step`` likewise for the central second differences
    of ``evaluate(..., hessian=True)`` (module docstring of :mod:`l4acados.models._hessian`).
    """

    def __init__(self, fun: ArrayFun, step: float = 1e-6,
                 scheme: Literal["central", "forward"] = "central", *,
                 hessian_step: float = 1e-4,
                 input_dim: int | None = None, output_dim: int | None = None):
        if not callable(fun):
            raise TypeError(f"fun must be callable, got {type(fun).__name__}")
        if not (np.isfinite(step) and step > 0):
            raise ValueError(f"step must be a positive finite number, got {step!r}")
        if not (np.isfinite(hessian_step) and hessian_step > 0):
            raise ValueError(f"hessian_step must be a positive finite number, got "
                             f"{hessian_step!r}")
        self._hessian_step = float(hessian_step)
        if scheme not in ("central", "forward"):
            raise ValueError(f"scheme must be 'central' or 'forward', got {scheme!r}")
        self._fun, self._step, self._scheme = fun, float(step), scheme
        self._input_dim, self._output_dim = input_dim, output_dim

    provides_covariance = False  #: finite differences of a function: no covariance

    def _evaluate(self, z, *, jacobian, covariance):
        if covariance:
            raise TypeError("FiniteDifferenceResidualModel has no predictive covariance")
        n, nz = z.shape
        if not jacobian:
            return ResidualEvaluation(self._fun(z))
        h = self._step * np.maximum(1.0, np.abs(z))  # (N, nz)
        eye = np.eye(nz)
        # rows: [z, z + h_j e_j for j, (z - h_j e_j for j)], one call for all of them
        plus = z[None, :, :] + eye[:, None, :] * h[None, :, :]  # (nz, N, nz)
        if self._scheme == "central":
            minus = z[None, :, :] - eye[:, None, :] * h[None, :, :]
            stacked = np.concatenate([z[None], plus, minus]).reshape(-1, nz)
        else:
            stacked = np.concatenate([z[None], plus]).reshape(-1, nz)
        out = np.asarray(self._fun(stacked), dtype=np.float64)
        out = out.reshape(-1, n, out.shape[-1])
        value = out[0]
        if self._scheme == "central":
            diff = (out[1:1 + nz] - out[1 + nz:]) / (2.0 * h.T[:, :, None])
        else:
            diff = (out[1:1 + nz] - value[None]) / h.T[:, :, None]
        jac = np.transpose(diff, (1, 2, 0))  # (nz, N, ng) -> (N, ng, nz)
        return ResidualEvaluation(value, jac)

    def _evaluate_hessian(self, z, *, jacobian, covariance):
        if covariance:
            raise TypeError("FiniteDifferenceResidualModel has no predictive covariance")
        value, hess = finite_difference_hessian(self._fun, z, self._hessian_step)
        jac = self._evaluate(z, jacobian=True, covariance=False).jacobian if jacobian else None
        return ResidualEvaluation(value, jac, None, hess)
