r"""Closed-form Hessian of the GP posterior mean (stationary RBF / Matérn ARD kernels).

The posterior mean of output :math:`j` is a weighted sum of kernel columns,
:math:`\mu_j(x) = m_j + \sum_i \alpha_{ji}\, k_j(x, c_i)`, with centres :math:`c_i` and
weights :math:`\alpha_j`:

- exact GP: :math:`c = X` (training inputs), :math:`\alpha_j = (K_j + \sigma_j^2 I)^{-1}
  (y_j - m_j)`;
- subset of regressors: :math:`c = Z` (inducing inputs), :math:`\alpha_j = A_j^{-1}
  K_{j,ZX} (y_j - m_j)`, :math:`A_j = \sigma_j^2 (K_{j,ZZ} + \epsilon \sigma_{f,j}^2 I)
  + K_{j,ZX} K_{j,XZ}`, factored as in :mod:`l4acados.models.gp._posterior`
  (:math:`L_Z L_Z^\top = K_{ZZ} + \epsilon\sigma_f^2 I`, :math:`V = L_Z^{-1} K_{ZX}`,
  :math:`\alpha = L_Z^{-\top} (\sigma^2 I + V V^\top)^{-1} V r`); the same for DTC;
  FITC: :math:`\alpha = L_Z^{-\top} (I + V \Lambda^{-1} V^\top)^{-1} V \Lambda^{-1} r`
  (:math:`\Lambda`: :func:`~l4acados.models.gp._posterior.fitc_diagonal`).

The weights are computed here from the closed-form description (kernel, prior mean,
noise) and the data, once per change of any of them (:meth:`MeanHessian.refit`).

For a stationary kernel :math:`k(r)`, :math:`u = (x - c)/\ell` (on the kernel's active
dimensions), :math:`r = \lVert u \rVert`, :math:`\phi = k'(r)/r` and
:math:`\psi = \phi'(r)/r`,

.. math::
   \frac{\partial^2 k}{\partial x_p \partial x_q} = \frac{\phi\, \delta_{pq}
   + \psi\, u_p u_q}{\ell_p \ell_q}, \qquad
   \nabla^2 \mu_j(x) = \frac{\big(\sum_i \alpha_{ji}\phi_i\big) I + \sum_i \alpha_{ji}
   \psi_i\, u_i u_i^\top}{\ell \ell^\top}\ \text{(elementwise)},

with (:math:`\sigma^2` the output scale)

.. math::
   \begin{array}{lll}
   \text{RBF:} & \phi = -\sigma^2 e^{-r^2/2}, & \psi = \sigma^2 e^{-r^2/2} \\
   \text{Matérn 1/2:} & \phi = -\sigma^2 e^{-r}/r, & \psi = \sigma^2 e^{-r} (1 + r)/r^3 \\
   \text{Matérn 3/2:} & \phi = -3\sigma^2 e^{-\sqrt3 r}, & \psi = 3\sqrt3\,\sigma^2
      e^{-\sqrt3 r}/r \\
   \text{Matérn 5/2:} & \phi = -\tfrac53 \sigma^2 (1 + \sqrt5 r) e^{-\sqrt5 r}, &
      \psi = \tfrac{25}{3} \sigma^2 e^{-\sqrt5 r}.
   \end{array}

At :math:`r = 0` (a query on a centre) Matérn 3/2 is twice differentiable with
:math:`\psi u u^\top \to 0`, so that term is zero; Matérn 1/2 is not differentiable there
and its terms are taken as zero (as its gradient is in :mod:`l4acados.models.gp._kernels`).
Shapes: queries ``xs (N, nf)``, centres ``(n, nf)``, weights ``(ng, n)``, result
``(N, ng, nf, nf)`` (zero outside the active dimensions); the work is one
``(ng, N, d, n) @ (ng, N, n, d)`` batched product.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from l4acados.errors import UnsupportedGPModelError
from l4acados.models.gp._kernels import StationaryKernel

__all__ = ["MeanHessian"]

_SQRT3 = float(np.sqrt(3.0))
_SQRT5 = float(np.sqrt(5.0))


def _phi_psi(family: str, s2: np.ndarray, sq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``phi, psi`` (module docstring) for squared scaled distances ``sq (ng, N, n)`` and
    output scales ``s2 (ng, 1, 1)``."""
    if family == "rbf":
        k = s2 * np.exp(-0.5 * sq)
        return -k, k
    r = np.sqrt(sq)
    pos = r > 0.0
    safe = np.where(pos, r, 1.0)
    if family == "matern12":
        e = s2 * np.exp(-r)
        return (np.where(pos, -e / safe, 0.0),
                np.where(pos, e * (1.0 + r) / safe ** 3, 0.0))
    if family == "matern32":
        e = s2 * np.exp(-_SQRT3 * r)
        return -3.0 * e, np.where(pos, 3.0 * _SQRT3 * e / safe, 0.0)
    if family == "matern52":
        e = s2 * np.exp(-_SQRT5 * r)
        return (-5.0 / 3.0) * (1.0 + _SQRT5 * r) * e, (25.0 / 3.0) * e
    raise UnsupportedGPModelError(f"mean Hessian: expected an RBF or Matérn kernel, got "
                                  f"{family!r}")


def _cholesky(a: np.ndarray, jitters: tuple[float, ...]) -> np.ndarray:
    eye = np.eye(a.shape[1])  # absolute jitters, as the fast path's own factorization
    for jit in (0.0, *jitters):
        try:
            return np.linalg.cholesky(a + jit * eye if jit else a)
        except np.linalg.LinAlgError:
            continue
    raise np.linalg.LinAlgError("mean Hessian: kernel matrix not positive definite")


@dataclass(frozen=True)
class MeanHessian:
    """Posterior-mean Hessians of ``ng`` GPs with kernel ``kernel``, centres ``centres
    (n, nf)`` and weights ``alpha (ng, n)`` (module docstring); ``key`` holds the objects
    they were computed from (compared by identity in :meth:`refit`)."""

    kernel: StationaryKernel
    centres: np.ndarray
    alpha: np.ndarray
    key: tuple = ()

    @classmethod
    def refit(cls, old: MeanHessian | None, path: str | None, closed_form, x: np.ndarray,
              y: np.ndarray, inducing: np.ndarray | None, jitter: float,
              jitters: tuple[float, ...] = (), variance: str = "sor") -> MeanHessian:
        """``old`` if it was computed from the same objects, else fitted anew.

        ``path``: the residual model's path (only ``"fast"`` has a closed form);
        ``closed_form``: its :class:`~l4acados.models.gp._structure.ClosedForm`;
        ``x (n, nf)``, ``y (n, ng)``: training data; ``inducing (M, nf)`` (subset of
        regressors, with relative ``jitter``) or ``None`` (exact GP); ``jitters``: the
        absolute diagonal jitters tried in turn when the exact kernel matrix is not positive
        definite (the residual model's own); ``variance``: the inducing-point
        approximation (``"fitc"`` has its own mean weights).
        """
        if path != "fast" or closed_form is None:
            raise UnsupportedGPModelError("hessian=True needs the closed-form (fast) GP path: "
                                          "expected RBF or Matérn kernels as listed in "
                                          f"l4acados.models.gpytorch, got path {path!r}")
        key = (closed_form, x, y, inducing)
        if old is not None and len(old.key) == 4 and all(
                a is b for a, b in zip(old.key, key, strict=True)):
            return old
        kern, mean, noise = closed_form.kernel, closed_form.mean, closed_form.noise
        ng, n = mean.shape[0], x.shape[0]
        r = y.T - mean[:, None]  # (ng, n)
        if inducing is None:
            if n == 0:
                return cls(kern, x, np.zeros((ng, 0)), key)
            k = kern.gram(x)
            k[:, np.arange(n), np.arange(n)] += noise[:, None]
            low = _cholesky(k, jitters)
            alpha = np.linalg.solve(low.transpose(0, 2, 1), np.linalg.solve(
                low, r[:, :, None]))[:, :, 0]
            return cls(kern, x, alpha, key)
        m = inducing.shape[0]
        if n == 0:
            return cls(kern, inducing, np.zeros((ng, m)), key)
        kzz = kern.gram(inducing)
        kzz[:, np.arange(m), np.arange(m)] += jitter * kern.outputscale[:, None]
        lz = np.linalg.cholesky(kzz)
        v = np.linalg.solve(lz, kern.gram(inducing, x))  # (ng, M, n)
        if variance == "fitc":
            from l4acados.models.gp._posterior import fitc_diagonal

            lam = fitc_diagonal(kern, v, noise)
            b = np.eye(m) + (v / lam[:, None, :]) @ v.transpose(0, 2, 1)
            r = r / lam
        else:
            b = noise[:, None, None] * np.eye(m) + v @ v.transpose(0, 2, 1)
        vr = np.einsum("gmn,gn->gm", v, r)[:, :, None]
        alpha = np.linalg.solve(lz.transpose(0, 2, 1), np.linalg.solve(b, vr))[:, :, 0]
        return cls(kern, inducing, alpha, key)

    def __call__(self, xs: np.ndarray) -> np.ndarray:
        """``(N, ng, nf, nf)`` Hessians of the posterior means at the rows of ``xs (N, nf)``."""
        kern = self.kernel
        ad = kern.active_dims
        xa = xs if ad is None else xs[:, ad]
        ca = self.centres if ad is None else self.centres[:, ad]
        ng, nn, nf = kern.ng, xs.shape[0], xs.shape[1]
        ell = kern.lengthscale[:, None, None, :]  # (ng, 1, 1, d)
        u = (xa[None, :, None, :] - ca[None, None, :, :]) / ell  # (ng, N, n, d)
        sq = np.einsum("gNnd,gNnd->gNn", u, u)
        phi, psi = _phi_psi(kern.family, kern.outputscale[:, None, None], sq)
        w = psi * self.alpha[:, None, :]  # (ng, N, n)
        h = np.matmul(u.transpose(0, 1, 3, 2) * w[:, :, None, :], u)  # (ng, N, d, d)
        d = h.shape[-1]
        h[:, :, np.arange(d), np.arange(d)] += np.einsum("gNn,gn->gN", phi,
                                                         self.alpha)[:, :, None]
        inv = 1.0 / kern.lengthscale  # (ng, d)
        h *= inv[:, None, :, None] * inv[:, None, None, :]
        h = h.transpose(1, 0, 2, 3)  # stage-major (N, ng, d, d)
        if ad is None:
            return np.ascontiguousarray(h)
        full = np.zeros((nn, ng, nf, nf))
        idx = np.asarray(ad)
        np.add.at(full, (slice(None), slice(None), idx[:, None], idx[None, :]), h)
        return full
