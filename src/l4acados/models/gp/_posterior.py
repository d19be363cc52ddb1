r"""Closed-form GP posteriors: exact (with online point changes) and subset of regressors.

``ng`` independent GPs share the training inputs :math:`X: (n, n_f)`; output ``j`` has
targets :math:`y_j`, constant prior mean :math:`m_j`, kernel :math:`k_j` and noise
:math:`\sigma_j^2`. With :math:`r_j = y_j - m_j`:

**Exact** (cached upper factor :math:`U_j^\top U_j = K_j + \sigma_j^2 I`,
:math:`\alpha_j = (K_j + \sigma_j^2 I)^{-1} r_j`):

.. math::
   \mu_j(x_*) = m_j + k_j(x_*, X)\,\alpha_j, \qquad
   \sigma^2_j(x_*) = k_j(x_*, x_*) - \lVert U_j^{-\top} k_j(X, x_*) \rVert^2 .

Per call only the cross-covariances are new. The BLAS work is two batched GEMMs
(kernel, then mean and mean gradient together, :meth:`StationaryKernel.cross_terms`) and,
for the variance, one in-place triangular *product* per output with the inverse factor
:math:`L_j^{-1} = U_j^{-\top}` cached at the fit, :math:`V_j = L_j^{-1} K_j(X, x_*)`,
:math:`\sigma^2_j = k_j(x_*, x_*) - \lVert V_j \rVert^2_{\text{col}}` (``n^2 N`` flops
like the triangular solve it replaces, at GEMM-like speed). Adding or replacing a
training point changes :math:`U_j` in :math:`O(n^2)` (:mod:`l4acados.models.gp._cholesky`);
an appended point extends :math:`L_j^{-1}` by one row, a removed or replaced one drops it
and the variance uses one in-place triangular solve per output instead.

**Subset of regressors** (Rasmussen & Williams 2006, Sec. 8.3.1; Quiñonero-Candela &
Rasmussen 2005) with ``M`` inducing inputs :math:`Z`: with
:math:`A_j = \sigma_j^2 K_{j,ZZ} + K_{j,ZX} K_{j,XZ}`,

.. math::
   \mu_j(x_*) = m_j + k_j(x_*, Z)\, A_j^{-1} K_{j,ZX}\, r_j, \qquad
   \sigma^2_j(x_*) = \sigma_j^2\, k_j(x_*, Z)\, A_j^{-1} k_j(Z, x_*).

:math:`A_j` is factored stably as :math:`R_j R_j^\top` with :math:`R_j = L_{Z} L_B`,
:math:`L_Z L_Z^\top = K_{ZZ} + \epsilon\sigma_f^2 I` and
:math:`L_B L_B^\top = \sigma^2 I + V V^\top`, :math:`V = L_Z^{-1} K_{ZX}`
(:math:`O(M^2 n)`; the small jitter :math:`\epsilon` keeps coinciding inducing points
harmless).

``predict`` returns, stage-major as the residual model hands them on, ``mean (N, ng)``,
mean gradient ``(N, ng, nf)``, latent variance ``(N, ng)``, clamped below at
``min_variance`` as GPyTorch does; ``predict_reference`` computes the same by the
straightforward maths (squared distances, triangular solves), output-major
``(ng, N)``, ``(ng, N, nf)``, ``(ng, N)``, for tests.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.blas import dtrmm as _dtrmm
from scipy.linalg.blas import dtrsm as _dtrsm
from scipy.linalg.lapack import dtrtri as _dtrtri

from l4acados.errors import L4acadosWarning
from l4acados.models.gp._cholesky import (
    cholesky_append,
    cholesky_delete,
    cholesky_replace_,
    solve_lower,
    solve_upper,
)
from l4acados.models.gp._kernels import StationaryKernel, TrainingTerms

__all__ = ["ExactPosterior", "SoRPosterior", "trajectory_points"]

Prediction = tuple[np.ndarray, np.ndarray | None, np.ndarray | None]


def _upper_cholesky(a: np.ndarray, jitters: tuple[float, ...]) -> np.ndarray:
    """Upper factors of ``a: (B, n, n)``; on failure adds jitter as GPyTorch's psd_safe_cholesky."""
    eye = np.eye(a.shape[-1])
    for j, jitter in enumerate((0.0, *jitters)):
        try:
            lower = np.linalg.cholesky(a + jitter * eye if jitter else a)
        except np.linalg.LinAlgError:
            if j == len(jitters):
                raise
            continue
        if jitter:
            warnings.warn(f"kernel matrix not positive definite, added jitter {jitter:.1e} to "
                          "its diagonal", L4acadosWarning, stacklevel=4)
        return np.ascontiguousarray(lower.transpose(0, 2, 1))
    raise AssertionError("unreachable")


def _stage_major(k_alpha: np.ndarray, prior_mean: np.ndarray,
                 grad: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Output-major cross terms ``k_alpha (ng, N)``, ``grad (ng, N, nf)`` plus the prior
    mean ``(ng,)`` as stage-major ``mean (N, ng)``, ``grad (N, ng, nf)`` (contiguous)."""
    k_alpha += prior_mean[:, None]
    mean = np.ascontiguousarray(k_alpha.T)
    if grad is not None:
        grad = np.ascontiguousarray(grad.transpose(1, 0, 2))
    return mean, grad


@dataclass
class ExactPosterior:
    """Exact GP posterior with a cached factor, changed point by point (module docstring).

    Besides ``u`` it keeps ``w = U^{-T} r`` (``alpha = U^{-1} w``), carried through every
    change (:mod:`l4acados.models.gp._cholesky`), the kernel's
    :class:`~l4acados.models.gp._kernels.TrainingTerms` and, from the fit on, the inverse
    factor ``linv = U^{-T}`` (lower): the variance then needs one triangular *product* per
    output (about twice as fast as a triangular solve with ``N`` right-hand sides).
    ``append`` carries ``linv`` along (one more row, ``O(n^2)``); ``remove`` and
    ``replace`` drop it (carrying it through the rank-one update would cost several
    ``O(n^2)`` passes per change, more than the solves it saves at one evaluation per
    change) and the variance falls back to one in-place triangular solve per output.
    """

    kernel: StationaryKernel
    mean: np.ndarray  # (ng,)
    noise: np.ndarray  # (ng,)
    x: np.ndarray  # (n, nf)
    y: np.ndarray  # (n, ng)
    u: np.ndarray  # (ng, n, n) upper factor
    w: np.ndarray  # (ng, n) U^{-T} (y - mean)
    alpha: np.ndarray  # (ng, n)
    min_variance: float = 0.0
    linv: np.ndarray | None = None  # (ng, n, n) lower, U^{-T}
    terms: TrainingTerms | None = None

    @classmethod
    def fit(cls, kernel: StationaryKernel, mean: np.ndarray, noise: np.ndarray, x: np.ndarray,
            y: np.ndarray, *, jitters: tuple[float, ...] = (), min_variance: float = 0.0
            ) -> ExactPosterior:
        ng, n = mean.shape[0], x.shape[0]
        if n:
            k = kernel.gram(x)
            k[:, np.arange(n), np.arange(n)] += noise[:, None]
            u = _upper_cholesky(k, jitters)
            w = solve_lower(u, y.T - mean[:, None])
            linv = _inverse_lower(u)
        else:
            u, w, linv = np.zeros((ng, 0, 0)), np.zeros((ng, 0)), np.zeros((ng, 0, 0))
        post = cls(kernel, mean, noise, x, y, u, w, np.zeros((ng, n)), min_variance, linv)
        post._update_alpha()
        return post

    @property
    def n(self) -> int:
        return self.x.shape[0]

    def _update_alpha(self) -> None:
        self.alpha = solve_upper(self.u, self.w) if self.n else np.zeros((self.mean.shape[0], 0))
        self.terms = self.kernel.training_terms(self.x, self.alpha)

    def _kappa(self) -> np.ndarray:
        return self.kernel.prior_variance(1)[:, 0] + self.noise

    def _stacked(self, cols: np.ndarray | slice) -> np.ndarray:
        """``[w, linv[:, :, cols]]: (ng, n, 1 + c)``, the right-hand sides carried along."""
        return np.concatenate([self.w[:, :, None], self.linv[:, :, cols]], axis=2)

    def _unstack(self, carried: np.ndarray, delta: np.ndarray) -> None:
        """Split the carried ``[w', L']``; ``delta``: the appended point's diagonal."""
        self.w = np.ascontiguousarray(carried[:, :, 0])
        ng, n = carried.shape[0], carried.shape[1]
        linv = np.zeros((ng, n, n))
        linv[:, :, :n - 1] = carried[:, :, 1:]
        linv[:, n - 1, n - 1] = 1.0 / delta
        self.linv = linv

    def append(self, x_new: np.ndarray, y_new: np.ndarray) -> None:
        """Add the point ``x_new: (nf,)`` with targets ``y_new: (ng,)`` (``O(n^2)``)."""
        ng, n = self.mean.shape[0], self.n
        k = self.kernel.gram(x_new[None, :], self.x)[:, 0, :] if n else np.zeros((ng, 0))
        if self.linv is None:
            self.u, self.w = cholesky_append(self.u, k, self._kappa(), w=self.w,
                                             r_new=y_new - self.mean)
        else:
            r_new = np.zeros((ng, 1 + n))
            r_new[:, 0] = y_new - self.mean
            self.u, carried = cholesky_append(self.u, k, self._kappa(),
                                              w=self._stacked(slice(None)), r_new=r_new)
            self._unstack(carried, self.u[:, n, n])
        self.x = np.concatenate([self.x, x_new[None, :]])
        self.y = np.concatenate([self.y, y_new[None, :]])
        self._update_alpha()

    def remove(self, i: int) -> None:
        """Remove training point ``i`` (``O(n^2)``)."""
        if not 0 <= i < self.n:
            raise IndexError(f"remove: expected an index in [0, {self.n}), got {i}")
        self.u, self.w = cholesky_delete(self.u, i, w=self.w)
        self.linv = None
        self.x = np.delete(self.x, i, axis=0)
        self.y = np.delete(self.y, i, axis=0)
        self._update_alpha()

    def replace(self, i: int, x_new: np.ndarray, y_new: np.ndarray) -> None:
        """Remove point ``i`` and append a new one, in place (``O(n^2)``, no refactorization)."""
        if not 0 <= i < self.n:
            raise IndexError(f"replace: expected an index in [0, {self.n}), got {i}")
        x = np.delete(self.x, i, axis=0)
        k = self.kernel.gram(x_new[None, :], x)[:, 0, :]
        self.w = cholesky_replace_(self.u, i, k, self._kappa(), w=self.w,
                                   r_new=y_new - self.mean)
        self.linv = None
        self.x = np.concatenate([x, x_new[None, :]])
        self.y = np.concatenate([np.delete(self.y, i, axis=0), y_new[None, :]])
        self._update_alpha()

    def predict(self, xs: np.ndarray, *, jacobian: bool, variance: bool) -> Prediction:
        """Stage-major ``mean (N, ng)``, gradient ``(N, ng, nf)``, variance ``(N, ng)``.

        BLAS work: two batched GEMMs for the kernel, mean and gradient
        (:meth:`StationaryKernel.cross_terms`) and, for the variance, one in-place
        triangular matrix product ``L_j^{-1} K_j(X, x_*)`` per output (``n^2 N`` flops, no
        triangular *solve*: the inverse factor is cached; after ``remove`` / ``replace``
        an in-place triangular solve) and one row-wise dot product.
        """
        ng, nn = self.mean.shape[0], xs.shape[0]
        if self.n == 0:
            grad = np.zeros((nn, ng, xs.shape[1])) if jacobian else None
            var = self.kernel.prior_variance(nn).T.copy() if variance else None
            return np.repeat(self.mean[None, :], nn, axis=0), grad, var
        k, k_alpha, grad = self.kernel.cross_terms(xs, self.terms, gradient=jacobian)
        mean, grad = _stage_major(k_alpha, self.mean, grad)
        var = None
        if variance:
            for j in range(ng):  # k[j] <- k[j] L_j^{-T}, in place (F-order view of k[j]^T)
                if self.linv is not None:
                    out = _dtrmm(1.0, self.linv[j].T, k[j].T, lower=0, trans_a=1,
                                 overwrite_b=1)
                else:  # u[j].T: the lower factor L_j, Fortran order
                    out = _dtrsm(1.0, self.u[j].T, k[j].T, lower=1, overwrite_b=1)
                if not np.may_share_memory(out, k):  # pragma: no cover - BLAS copied after all
                    k[j] = out.T
            q = np.einsum("gNn,gNn->Ng", k, k)
            var = self.kernel.outputscale[None, :] - q
            np.maximum(var, self.min_variance, out=var)
        return mean, grad, var

    def predict_reference(self, xs: np.ndarray, *, jacobian: bool, variance: bool
                          ) -> Prediction:
        """The straightforward maths of :meth:`predict` (one triangular solve per output,
        kernel and gradient from the squared distances), output-major: ``mean (ng, N)``,
        gradient ``(ng, N, nf)``, variance ``(ng, N)``. For tests."""
        ng, nn = self.mean.shape[0], xs.shape[0]
        if self.n == 0:
            grad = np.zeros((ng, nn, xs.shape[1])) if jacobian else None
            var = self.kernel.prior_variance(nn) if variance else None
            return np.repeat(self.mean[:, None], nn, axis=1), grad, var
        kxs, grad = self.kernel.cross(xs, self.x, self.alpha, gradient=jacobian)
        mu = self.mean[:, None] + np.einsum("gNn,gn->gN", kxs, self.alpha)
        var = None
        if variance:
            v = solve_lower(self.u, kxs.transpose(0, 2, 1))  # (ng, n, N)
            var = self.kernel.prior_variance(nn) - np.einsum("gnN,gnN->gN", v, v)
            np.maximum(var, self.min_variance, out=var)
        return mu, grad, var


def _inverse_triangular(lower: np.ndarray) -> np.ndarray:
    """Inverses ``(B, m, m)`` of the lower triangular ``lower: (B, m, m)`` (LAPACK trtri)."""
    out = np.empty_like(lower)
    for j in range(lower.shape[0]):
        inv, info = _dtrtri(lower[j], lower=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"inverting a triangular factor: LAPACK dtrtri info "
                                        f"{info}; expected 0 (a singular matrix?)")
        out[j] = inv
    return out


def _inverse_lower(u: np.ndarray) -> np.ndarray:
    """``U_j^{-T}: (B, n, n)`` (lower, C-contiguous) of the upper factors ``u: (B, n, n)``."""
    out = np.empty_like(u)
    for j in range(u.shape[0]):
        inv, info = _dtrtri(u[j].T, lower=1)  # u[j].T: the lower factor, Fortran order
        if info != 0:
            raise np.linalg.LinAlgError(f"inverting the Cholesky factor: LAPACK dtrtri info "
                                        f"{info}; expected 0 (a singular kernel matrix?)")
        out[j] = inv
    return out


@dataclass(frozen=True)
class SoRPosterior:
    """Subset-of-regressors posterior for the inducing inputs ``z: (M, nf)`` (module docstring).

    ``rinv = R^{-1}`` and the kernel's training terms on ``z`` are cached at the fit, so a
    prediction is two batched GEMMs for kernel, mean and gradient and one for the variance.
    """

    kernel: StationaryKernel
    mean: np.ndarray  # (ng,)
    noise: np.ndarray  # (ng,)
    z: np.ndarray  # (M, nf)
    r: np.ndarray  # (ng, M, M) lower, R R^T = A
    alpha: np.ndarray  # (ng, M)
    min_variance: float = 0.0
    rinv: np.ndarray | None = None  # (ng, M, M) lower, R^{-1}
    terms: TrainingTerms | None = None

    @classmethod
    def fit(cls, kernel: StationaryKernel, mean: np.ndarray, noise: np.ndarray, x: np.ndarray,
            y: np.ndarray, z: np.ndarray, *, jitter: float = 1e-8, min_variance: float = 0.0,
            x_terms: TrainingTerms | None = None) -> SoRPosterior:
        """``x_terms``: ``kernel.training_terms(x, ...)`` if already known (refits with new
        inducing points then reuse the scaled training inputs: one GEMM for ``K_ZX``)."""
        ng, m = mean.shape[0], z.shape[0]
        kzz = kernel.gram(z)
        kzz[:, np.arange(m), np.arange(m)] += jitter * kernel.outputscale[:, None]
        lz = np.linalg.cholesky(kzz)  # (ng, M, M)
        lz_inv = _inverse_triangular(lz)
        eye = np.eye(m)
        if x.shape[0]:
            kzx = kernel.gram(z, x) if x_terms is None else \
                kernel.cross_terms(z, x_terms, gradient=False)[0]  # (ng, M, n)
            v = lz_inv @ kzx
            b = noise[:, None, None] * eye + v @ v.transpose(0, 2, 1)
            c = np.einsum("gmn,gn->gm", kzx, y.T - mean[:, None])
        else:
            b = noise[:, None, None] * np.broadcast_to(eye, (ng, m, m))
            c = np.zeros((ng, m))
        r = lz @ np.linalg.cholesky(b)
        rinv = _inverse_triangular(r)
        alpha = np.einsum("gkm,gk->gm", rinv, np.einsum("gmk,gk->gm", rinv, c))
        return cls(kernel, mean, noise, z, r, alpha, min_variance, rinv,
                   kernel.training_terms(z, alpha))

    def predict(self, xs: np.ndarray, *, jacobian: bool, variance: bool) -> Prediction:
        """Stage-major ``mean (N, ng)``, gradient ``(N, ng, nf)``, variance ``(N, ng)``."""
        k, k_alpha, grad = self.kernel.cross_terms(xs, self.terms, gradient=jacobian)
        mean, grad = _stage_major(k_alpha, self.mean, grad)
        var = None
        if variance:
            w = np.matmul(k, self.rinv.transpose(0, 2, 1))  # (ng, N, M): (R^{-1} k(Z, x))^T
            var = self.noise[None, :] * np.einsum("gNm,gNm->Ng", w, w)
            np.maximum(var, self.min_variance, out=var)
        return mean, grad, var

    def predict_reference(self, xs: np.ndarray, *, jacobian: bool, variance: bool
                          ) -> Prediction:
        """Straightforward maths of :meth:`predict`, output-major (for tests)."""
        kxz, grad = self.kernel.cross(xs, self.z, self.alpha, gradient=jacobian)
        mu = self.mean[:, None] + np.einsum("gNm,gm->gN", kxz, self.alpha)
        var = None
        if variance:
            w = np.stack([solve_triangular(self.r[j], kxz[j].T, lower=True, check_finite=False)
                          for j in range(self.mean.shape[0])])
            var = self.noise[:, None] * np.einsum("gmN,gmN->gN", w, w)
            np.maximum(var, self.min_variance, out=var)
        return mu, grad, var


def trajectory_points(features: np.ndarray, m: int) -> np.ndarray:
    """``m`` points spread evenly (by stage index) along the trajectory ``features: (N, nf)``.

    Linear interpolation between consecutive stages, first and last stage included; for
    ``N >= m`` with ``(N - 1) / (m - 1)`` integral these are stages of the trajectory.
    """
    n = features.shape[0]
    if m == 1:
        return features[[n // 2]].copy()
    s = np.linspace(0.0, n - 1.0, m)
    lo = np.minimum(np.floor(s).astype(np.intp), n - 1)
    hi = np.minimum(lo + 1, n - 1)
    frac = (s - lo)[:, None]
    return features[lo] + frac * (features[hi] - features[lo])
