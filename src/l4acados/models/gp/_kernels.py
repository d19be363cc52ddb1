r"""Closed-form stationary kernels (RBF, Matérn 1/2, 3/2, 5/2) with ARD, in numpy.

One kernel per output ``j = 0 .. ng-1`` (independent GPs, each with its own
hyperparameters), evaluated batched over outputs and points. With lengthscales
:math:`\ell_j \in \mathbb{R}^{d}` and output scale :math:`\sigma_j^2`,

.. math::
   r = \lVert (x - x') / \ell_j \rVert, \qquad
   k_j(x, x') = \sigma_j^2 \cdot \begin{cases}
     e^{-r^2/2} & \text{RBF} \\
     e^{-r} & \text{Matérn } 1/2 \\
     (1 + \sqrt 3 r)\, e^{-\sqrt 3 r} & \text{Matérn } 3/2 \\
     (1 + \sqrt 5 r + \tfrac53 r^2)\, e^{-\sqrt 5 r} & \text{Matérn } 5/2
   \end{cases}

(GPyTorch's ``RBFKernel`` and ``MaternKernel``, optionally inside a ``ScaleKernel``; without
one :math:`\sigma_j^2 = 1`). The kernel may act on a subset ``active_dims`` of the ``nf``
features. Gradients with respect to the first argument use
:math:`\partial k / \partial x = \phi(r)\,(x - x') / \ell^2` with
:math:`\phi = k'(r)/r`:

.. math::
   \phi = -k \;(\text{RBF}),\quad -\sigma^2 e^{-r}/r \;(1/2),\quad
   -3\sigma^2 e^{-\sqrt3 r} \;(3/2),\quad -\tfrac53 \sigma^2 (1 + \sqrt5 r) e^{-\sqrt5 r}\;(5/2).

Matérn 1/2 is not differentiable at :math:`r = 0`; there the gradient is taken as zero.

The GP mean needs only :math:`\sum_i \alpha_i \partial k(x_*, x_i)/\partial x_*`, which is
:math:`\big(x_* \sum_i w_i - \sum_i w_i x_i\big)/\ell^2` with :math:`w_i = \alpha_i \phi_i`:
two matrix products, never an ``(N, n, d)`` array.

Shapes: inputs ``(n, nf)`` shared by all outputs; ``gram``: ``(ng, n1, n2)``;
``cross``: ``(ng, N, n)`` and the mean gradient ``(ng, N, nf)``.
Squared distances use :math:`\lVert a\rVert^2 + \lVert b\rVert^2 - 2 a^\top b` on inputs
centred at the second argument's mean (clamped at zero).

**Prediction fast path** (:meth:`StationaryKernel.cross_terms`). Everything that depends
only on the training inputs and :math:`\alpha` is computed once per training set
(:class:`TrainingTerms`): the scaled inputs :math:`b_i = (x_i - c)/\ell`, transposed for
the GEMM and augmented by the row terms (RBF: :math:`\log\sigma^2 - \lVert b_i\rVert^2/2`),
and :math:`[\alpha,\; \alpha \circ b]: (n, 1 + d)`. Per call, one batched GEMM
:math:`[a,\, -\lVert a\rVert^2/2,\, 1]\,[b,\, 1,\, \text{row}]^\top` gives the kernel
(RBF in place as
:math:`\exp(\min(a^\top b - \lVert a\rVert^2/2 + \log\sigma^2 - \lVert b\rVert^2/2,\,
\log\sigma^2))`, the clamp of :math:`r^2 \ge 0`), and one more,
:math:`\Phi\,[\alpha,\; \alpha\circ b]: (N, 1 + d)`, gives both the mean
:math:`k\alpha` and the gradient: :math:`\nabla\mu = (a\,(\Phi\alpha) - \Phi(\alpha\circ
b))/\ell`, with :math:`\Phi = -K` for RBF (the same GEMM serves mean and gradient).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["KernelFamily", "StationaryKernel", "TrainingTerms"]

KernelFamily = Literal["rbf", "matern12", "matern32", "matern52"]

_SQRT3 = float(np.sqrt(3.0))
_SQRT5 = float(np.sqrt(5.0))


@dataclass(frozen=True)
class TrainingTerms:
    """Per-training-set precomputations of :meth:`StationaryKernel.cross_terms`.

    ``centre: (d,)``, ``inv_ell: (ng, 1, d)``, ``bt: (ng, d + 2, n)`` the scaled centred
    inputs transposed with two extra rows, ones and (RBF) ``log s2 - |b|^2 / 2`` or
    (Matérn) ``|b|^2``, so that one GEMM gives the exponent or the squared distance;
    ``log_s2: (ng, 1, 1)``, ``ab: (ng, n, 1 + d)`` ``[alpha, alpha * b]``.
    """

    centre: np.ndarray
    inv_ell: np.ndarray
    bt: np.ndarray
    log_s2: np.ndarray
    ab: np.ndarray
    unique_dims: bool = True


@dataclass(frozen=True)
class StationaryKernel:
    """``ng`` independent stationary kernels (see module docstring).

    ``lengthscale``: ``(ng, d)``; ``outputscale``: ``(ng,)``; ``active_dims``: indices of
    the ``d`` features the kernel sees (``None``: all ``nf == d``).
    """

    family: KernelFamily
    lengthscale: np.ndarray
    outputscale: np.ndarray
    active_dims: np.ndarray | None = None

    @property
    def ng(self) -> int:
        return self.outputscale.shape[0]

    def _scaled(self, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.active_dims is not None:
            x1, x2 = x1[:, self.active_dims], x2[:, self.active_dims]
        centre = x2.mean(axis=0) if x2.shape[0] else 0.0
        ell = self.lengthscale[:, None, :]
        return (x1 - centre) / ell, (x2 - centre) / ell  # (ng, n1, d), (ng, n2, d)

    @staticmethod
    def _sqdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        aa = np.einsum("gnd,gnd->gn", a, a)[:, :, None]
        bb = np.einsum("gnd,gnd->gn", b, b)[:, None, :]
        sq = aa + bb - 2.0 * (a @ b.transpose(0, 2, 1))
        return np.maximum(sq, 0.0, out=sq)

    def _from_sqdist(self, sq: np.ndarray, want_phi: bool) -> tuple[np.ndarray, np.ndarray | None]:
        s2 = self.outputscale[:, None, None]
        if self.family == "rbf":
            k = s2 * np.exp(-0.5 * sq)
            return k, (-k if want_phi else None)
        r = np.sqrt(sq)
        if self.family == "matern12":
            e = s2 * np.exp(-r)
            phi = None
            if want_phi:
                with np.errstate(divide="ignore", invalid="ignore"):
                    phi = np.where(r > 0.0, -e / r, 0.0)
            return e, phi
        if self.family == "matern32":
            e = s2 * np.exp(-_SQRT3 * r)
            return (1.0 + _SQRT3 * r) * e, (-3.0 * e if want_phi else None)
        e = s2 * np.exp(-_SQRT5 * r)
        poly = 1.0 + _SQRT5 * r
        k = (poly + (5.0 / 3.0) * sq) * e
        return k, ((-5.0 / 3.0) * poly * e if want_phi else None)

    def gram(self, x1: np.ndarray, x2: np.ndarray | None = None) -> np.ndarray:
        """``k_j(x1_a, x2_b)``: ``(ng, n1, n2)``; ``x2=None`` means ``x1`` (exact zero diagonal)."""
        same = x2 is None
        a, b = self._scaled(x1, x1 if same else x2)
        sq = self._sqdist(a, b)
        if same:
            idx = np.arange(x1.shape[0])
            sq[:, idx, idx] = 0.0
        return self._from_sqdist(sq, want_phi=False)[0]

    def prior_variance(self, n: int) -> np.ndarray:
        """``k_j(x, x)`` for ``n`` points: ``(ng, n)`` (stationary: the output scale)."""
        return np.repeat(self.outputscale[:, None], n, axis=1)

    def cross(self, xs: np.ndarray, x: np.ndarray, alpha: np.ndarray, *,
              gradient: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Cross-covariances ``(ng, N, n)`` and ``sum_i alpha[j, i] dk_j(xs, x_i)/dxs``.

        ``xs: (N, nf)``, ``x: (n, nf)``, ``alpha: (ng, n)``; the gradient is ``(ng, N, nf)``
        (``None`` unless ``gradient``).
        """
        a, b = self._scaled(xs, x)
        k, phi = self._from_sqdist(self._sqdist(a, b), want_phi=gradient)
        if not gradient:
            return k, None
        w = phi * alpha[:, None, :]  # (ng, N, n)
        g = (a * w.sum(axis=2, keepdims=True) - w @ b) / self.lengthscale[:, None, :]
        if self.active_dims is not None:
            full = np.zeros((self.ng, xs.shape[0], xs.shape[1]))
            np.add.at(full, (slice(None), slice(None), self.active_dims), g)
            g = full
        return k, g

    def training_terms(self, x: np.ndarray, alpha: np.ndarray) -> TrainingTerms:
        """Precompute the terms of :meth:`cross_terms` for inputs ``x: (n, nf)`` and
        weights ``alpha: (ng, n)`` (``O(ng n d)``)."""
        xa = x if self.active_dims is None else x[:, self.active_dims]
        ng, n, d = self.ng, xa.shape[0], xa.shape[1]
        centre = xa.mean(axis=0) if n else np.zeros(d)
        inv_ell = 1.0 / self.lengthscale[:, None, :]
        b = (xa - centre) * inv_ell  # (ng, n, d)
        bb = np.einsum("gnd,gnd->gn", b, b)
        with np.errstate(divide="ignore"):
            log_s2 = np.log(self.outputscale)[:, None, None]
        # augmented so that one GEMM [a, c_a, 1] @ bt gives the exponent (RBF) or r^2
        bt = np.empty((ng, d + 2, n))
        bt[:, :d] = b.transpose(0, 2, 1)
        bt[:, d] = 1.0
        bt[:, d + 1] = log_s2[:, :, 0] - 0.5 * bb if self.family == "rbf" else bb
        ab = np.concatenate([alpha[:, :, None], alpha[:, :, None] * b], axis=2)
        unique = self.active_dims is None or \
            np.unique(self.active_dims).size == np.asarray(self.active_dims).size
        return TrainingTerms(centre, inv_ell, bt, log_s2, ab, bool(unique))

    def cross_terms(self, xs: np.ndarray, terms: TrainingTerms, *, gradient: bool
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Cross-covariances ``k: (ng, N, n)`` (a fresh array, the caller may overwrite
        it), ``k @ alpha: (ng, N)`` and the mean gradient ``(ng, N, nf)`` (or ``None``),
        in two batched GEMMs (module docstring). ``xs: (N, nf)``."""
        xa = xs if self.active_dims is None else xs[:, self.active_dims]
        ng, nn, d = self.ng, xa.shape[0], xa.shape[1]
        a_aug = np.empty((ng, nn, d + 2))
        a = a_aug[:, :, :d]
        np.multiply(xa - terms.centre, terms.inv_ell, out=a)  # (ng, N, d)
        aa = np.einsum("gnd,gnd->gn", a, a)
        rbf = self.family == "rbf"
        if rbf:
            a_aug[:, :, d] = -0.5 * aa  # exponent a.b - |a|^2/2 + log s2 - |b|^2/2
        else:
            a *= -2.0  # r^2 = -2 a.b + |a|^2 + |b|^2
            a_aug[:, :, d] = aa
        a_aug[:, :, d + 1] = 1.0
        k = np.matmul(a_aug, terms.bt)  # (ng, N, n)
        if rbf:
            np.minimum(k, terms.log_s2, out=k)  # r^2 >= 0
            np.exp(k, out=k)
            h = np.matmul(k, terms.ab if gradient else terms.ab[:, :, :1])
            k_alpha = h[:, :, 0]
            if not gradient:
                return k, k_alpha, None
            # phi = -k: grad = (k (alpha b) - a (k alpha)) / ell
            g = (h[:, :, 1:] - a * h[:, :, :1]) * terms.inv_ell
        else:
            np.maximum(k, 0.0, out=k)
            k, phi = self._from_sqdist(k, want_phi=gradient)
            k_alpha = np.matmul(k, terms.ab[:, :, :1])[:, :, 0]
            if not gradient:
                return k, k_alpha, None
            a *= -0.5
            h = np.matmul(phi, terms.ab)  # [phi alpha, phi (alpha b)]
            g = (a * h[:, :, :1] - h[:, :, 1:]) * terms.inv_ell
        if self.active_dims is not None:
            full = np.zeros((self.ng, xs.shape[0], xs.shape[1]))
            if terms.unique_dims:
                full[:, :, self.active_dims] = g
            else:
                np.add.at(full, (slice(None), slice(None), self.active_dims), g)
            g = full
        return k, k_alpha, g
