r"""Closed-form GP posteriors: exact (with online point changes) and subset of regressors.

``ng`` independent GPs share the training inputs :math:`X: (n, n_f)`; output ``j`` has
targets :math:`y_j`, constant prior mean :math:`m_j`, kernel :math:`k_j` and noise
:math:`\sigma_j^2`. With :math:`r_j = y_j - m_j`:

**Exact** (cached upper factor :math:`U_j^\top U_j = K_j + \sigma_j^2 I`,
:math:`\alpha_j = (K_j + \sigma_j^2 I)^{-1} r_j`):

.. math::
   \mu_j(x_*) = m_j + k_j(x_*, X)\,\alpha_j, \qquad
   \sigma^2_j(x_*) = k_j(x_*, x_*) - \lVert U_j^{-\top} k_j(X, x_*) \rVert^2 .

Per call only the cross-covariances are new: one GEMM for the kernel exponents of all
outputs, one GEMM per output for mean and mean gradient, one triangular solve per output
for the variance (:mod:`l4acados.models.gp._predict`, on buffers and BLAS argument lists
built once per training set and horizon).

**Storage and online changes.** The factors live in one flat buffer allocated for a
``capacity`` of points (the online strategy's maximum), the ``n`` active ones as a
contiguous ``(ng, n, n)`` block at its start, so that BLAS reads them without copies;
training inputs and targets likewise. Replacing a point (the online GP at capacity)
changes the factor in place, :math:`O(n^2)`, never refactorizing: compiled
(:mod:`l4acados.models.gp._native`: Givens rotations fused with the shift by one row and
column, then the new column by forward substitution; the weights and the prediction
terms in one more pass) or, without a C compiler,
:func:`~l4acados.models.gp._cholesky.cholesky_replace_` (one triangular solve, a shift
by one row and column, a blocked rank-one update); appending or removing one moves the
rows to the new leading dimension in place (:func:`~l4acados.models.gp._cholesky.relayout_`,
:math:`O(n^2)` memory moves). Only ``O(n)`` vectors are allocated per change. The
training-side terms of the prediction are recomputed after each change (``O(ng n d)``).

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
harmless). Moving the inducing points (at every sampling time, along the last predicted
trajectory) refits in place: :meth:`SoRPosterior.refit` computes all of this for the new
:math:`Z` in one compiled call on the posterior's own buffers (RBF kernels), so the
prediction's buffers and argument lists stay valid.

**Deterministic training conditional** (DTC; Quiñonero-Candela & Rasmussen 2005, Sec. 5;
``variance="dtc"``): the same mean, and the variance of the SoR mean's own prior
:math:`Q_j(x_*, x_*) = k_j(x_*, Z) K_{j,ZZ}^{-1} k_j(Z, x_*)` replaced by the exact prior
variance :math:`k_j(x_*, x_*)`:

.. math::
   \sigma^2_{j,\mathrm{DTC}}(x_*) = k_j(x_*, x_*) - Q_j(x_*, x_*) + \sigma^2_{j,\mathrm{SoR}}(x_*)
   = \sigma_{f,j}^2 - \lVert L_Z^{-1} k_j(Z, x_*)\rVert^2
     + \sigma_j^2 \lVert L_B^{-1} L_Z^{-1} k_j(Z, x_*)\rVert^2 .

SoR's variance is that of a degenerate GP with ``M`` basis functions: it goes to zero away
from the inducing points, where the data say nothing (overconfident); DTC's goes to the
prior variance there, and is SoR's plus the part of the prior the inducing points do not
explain (:math:`k_{**} - Q_{**} \ge 0`). It is also the predictive variance of Titsias'
variational (SGPR) approximation, which GPyTorch's ``InducingPointKernel`` computes
(:math:`k_{**} - Q_{*X}(Q_{XX} + \sigma^2 I)^{-1} Q_{X*}`, equal by Woodbury). The
fast path computes it with two triangular solves on the cross-covariances, the first
(:math:`L_Z`) giving :math:`Q_{**}`, the second (:math:`L_B`, on its result) the SoR term
(:mod:`l4acados.models.gp._predict`).

**Fully independent training conditional** (FITC; Snelson & Ghahramani 2006,
Quiñonero-Candela & Rasmussen 2005, Sec. 6; ``variance="fitc"``): the training points are
conditionally independent given the inducing values, each with its own variance
:math:`\Lambda_{j,ii} = k_j(x_i, x_i) - Q_j(x_i, x_i) + \sigma_j^2`; with
:math:`\Sigma_j = (K_{j,ZZ} + K_{j,ZX}\Lambda_j^{-1}K_{j,XZ})^{-1}`,

.. math::
   \mu_j(x_*) = m_j + k_j(x_*, Z)\,\Sigma_j K_{j,ZX}\Lambda_j^{-1} r_j, \qquad
   \sigma^2_j(x_*) = k_j(x_*, x_*) - Q_j(x_*, x_*) + k_j(x_*, Z)\,\Sigma_j\, k_j(Z, x_*).

Training points far from the inducing points (large :math:`K - Q`) weigh less, so the mean
does not force them through the ``M``-dimensional basis as SoR's does. The same
factorization with :math:`L_B L_B^\top = I + V\Lambda^{-1}V^\top` and
:math:`c_2 = 1`. GPyTorch's ``InducingPointKernel`` in eval mode with its default diagonal
correction predicts this (its training covariance is :math:`Q_{XX} + \Lambda`).

``predict`` returns, stage-major as the residual model hands them on, ``mean (N, ng)``,
mean gradient ``(N, ng, nf)``, latent variance ``(N, ng)``, clamped below at
``min_variance`` as GPyTorch does; ``predict_reference`` computes the same by the
straightforward maths (squared distances, triangular solves), output-major
``(ng, N)``, ``(ng, N, nf)``, ``(ng, N)``, for tests.
"""

from __future__ import annotations

import functools
import warnings
from typing import Literal

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.blas import dtrsv as _dtrsv
from scipy.linalg.lapack import dtrtri as _dtrtri

from l4acados.errors import L4acadosWarning
from l4acados.models.gp import _native
from l4acados.models.gp._cholesky import (
    cholesky_delete_,
    cholesky_replace_,
    relayout_,
    solve_lower,
    work_buffer,
)
from l4acados.models.gp._kernels import StationaryKernel, TrainingTerms
from l4acados.models.gp._predict import InputMap, Plan, Terms, build_terms, cross_one

__all__ = ["ExactPosterior", "SoRPosterior", "SoRVariance", "check_sor_variance",
           "trajectory_points"]

Prediction = tuple[np.ndarray, np.ndarray | None, np.ndarray | None]
#: predictive variance of the inducing-point GP: subset of regressors or DTC
SoRVariance = Literal["sor", "dtc", "fitc"]


def check_sor_variance(variance: object) -> None:
    """Raise ``ValueError`` unless ``variance`` is ``"sor"``, ``"dtc"`` or ``"fitc"``."""
    if not isinstance(variance, str) or variance not in ("sor", "dtc", "fitc"):
        raise ValueError(f"variance: expected 'sor', 'dtc' or 'fitc', got {variance!r}")


def fitc_diagonal(kernel: StationaryKernel, v: np.ndarray, noise: np.ndarray) -> np.ndarray:
    r"""FITC's :math:`\Lambda_j = \operatorname{diag}(K_{j,XX} - Q_{j,XX}) + \sigma_j^2`
    ``(ng, n)`` from ``v = L_Z^{-1} K_{ZX}: (ng, M, n)`` (the difference clamped at 0)."""
    q = np.einsum("gmn,gmn->gn", v, v)
    return np.maximum(kernel.outputscale[:, None] - q, 0.0) + noise[:, None]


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


class _Predicting:
    """Shared prediction entry points on :class:`~l4acados.models.gp._predict.Plan`."""

    kernel: StationaryKernel
    mean: np.ndarray
    noise: np.ndarray
    min_variance: float

    def _init_plans(self) -> None:
        self._plans: dict[int, Plan] = {}
        self._workspace: dict[str, np.ndarray] = {}
        self._imaps: dict[int, InputMap] = {}

    def _kernel_constants(self) -> tuple[np.ndarray, np.ndarray | None]:
        """``1 / lengthscale^2 (ng, d)`` and ``log outputscale (ng,)`` (RBF; Matérn:
        ``None``), computed once per kernel."""
        kc = self.__dict__.get("_kc")
        if kc is None or kc[0] is not self.kernel:
            kern = self.kernel
            logs2 = None
            if kern.family == "rbf":
                with np.errstate(divide="ignore"):
                    logs2 = np.ascontiguousarray(np.log(kern.outputscale), dtype=np.float64)
            wts = np.ascontiguousarray(1.0 / (kern.lengthscale * kern.lengthscale))
            kc = self._kc = (kern, wts, logs2)
        return kc[1], kc[2]

    def _terms(self) -> Terms:
        raise NotImplementedError

    def __getstate__(self) -> dict:
        # plans hold views of the buffers and BLAS argument lists: a copy (pickle,
        # deepcopy) would hold copies of them instead, so plans are rebuilt after a copy
        state = self.__dict__.copy()
        state["_plans"], state["_workspace"] = {}, {}
        if "_refit_call" in state:  # (SoRPosterior: addresses of this instance's buffers)
            state["_refit_call"] = None
        if state.get("_scratch") is not False:  # the addresses of this instance's buffers
            state.pop("_scratch", None)
        return state

    def plan(self, imap: InputMap, N: int) -> Plan:
        """The :class:`Plan` for ``N`` stages (built when the terms or ``imap`` changed)."""
        plan = self._plans.get(N)
        terms = self._terms()
        if plan is not None and plan.imap is imap:
            plan.adopt(terms)  # same buffers, same hyperparameters: only values changed
        if plan is None or plan.terms is not terms or plan.imap is not imap:
            plan = Plan.build(terms, imap, N, self._workspace)
            self._plans[N] = plan
        return plan

    def evaluate(self, z: np.ndarray, imap: InputMap, *, jacobian: bool, covariance: bool,
                 include_noise: bool = False
                 ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """``value (N, ng)``, Jacobian ``(N, ng, nz)``, covariance ``(N, ng, ng)`` at the
        stage inputs ``z: (N, nz)`` mapped to the kernel inputs by ``imap``."""
        return self.plan(imap, z.shape[0]).run(
            z, jacobian=jacobian, variance=covariance, min_variance=self.min_variance,
            noise=self.noise if include_noise else None)

    def predict(self, xs: np.ndarray, *, jacobian: bool, variance: bool) -> Prediction:
        """Stage-major ``mean (N, ng)``, gradient ``(N, ng, nf)``, latent variance
        ``(N, ng)`` at the features ``xs: (N, nf)`` (the kernel's ``active_dims`` apply)."""
        nf = xs.shape[1]
        imap = self._imaps.get(nf)
        if imap is None:
            imap = self._imaps[nf] = InputMap.compose(nf, None, None, self.kernel.active_dims)
        value, jac, cov = self.evaluate(np.ascontiguousarray(xs, dtype=np.float64), imap,
                                        jacobian=jacobian, covariance=variance)
        var = None
        if variance:
            var = np.ascontiguousarray(np.diagonal(cov, axis1=1, axis2=2))
        return value, jac, var


class ExactPosterior(_Predicting):
    """Exact GP posterior with a cached factor, changed point by point (module docstring).

    Keeps ``u`` (the upper factors, a view of the active block), ``w = U^{-T} r``
    (``alpha = U^{-1} w``), carried through every change
    (:mod:`l4acados.models.gp._cholesky`), and the prediction :class:`Terms`.
    ``capacity``: the number of points the buffers hold (grown by doubling if exceeded).
    """

    def __init__(self, kernel: StationaryKernel, mean: np.ndarray, noise: np.ndarray,
                 nf: int, *, capacity: int = 0, min_variance: float = 0.0):
        self.kernel, self.mean, self.noise = kernel, np.asarray(mean, np.float64), \
            np.asarray(noise, np.float64)
        self.min_variance = float(min_variance)
        self.nf = int(nf)
        self._n = 0
        self._alloc(max(int(capacity), 0))
        ng = self.mean.shape[0]
        self.w = np.zeros((ng, 0))
        self.alpha = np.zeros((ng, 0))
        self._t: Terms | None = None
        self._c1 = -np.ones(ng)  # variance coefficient of the exact GP (_predict.Terms)
        self._version = 0
        self._init_plans()

    def _alloc(self, cap: int, keep: int = 0) -> None:
        ng, nf = self.mean.shape[0], self.nf
        d = self.kernel.lengthscale.shape[1]
        ubuf = np.zeros(ng * cap * cap)
        xbuf, ybuf = np.zeros((cap, nf)), np.zeros((cap, ng))
        if keep:
            ubuf[:ng * keep * keep] = self._ubuf[:ng * keep * keep]
            xbuf[:keep], ybuf[:keep] = self._xbuf[:keep], self._ybuf[:keep]
        self._ubuf, self._xbuf, self._ybuf = ubuf, xbuf, ybuf
        self._qt = np.empty(ng * cap * (2 * d + 1))
        self._abt = np.empty(ng * cap * (1 + d))
        self._work = work_buffer(ng, cap)
        self.capacity = cap

    @classmethod
    def fit(cls, kernel: StationaryKernel, mean: np.ndarray, noise: np.ndarray, x: np.ndarray,
            y: np.ndarray, *, jitters: tuple[float, ...] = (), min_variance: float = 0.0,
            capacity: int | None = None) -> ExactPosterior:
        """Factorize ``K(x, x) + diag(noise)`` for ``x: (n, nf)``, ``y: (n, ng)``."""
        n = x.shape[0]
        post = cls(kernel, mean, noise, x.shape[1], capacity=max(n, capacity or 0),
                   min_variance=min_variance)
        if n:
            k = kernel.gram(x)
            k[:, np.arange(n), np.arange(n)] += post.noise[:, None]
            ng = post.mean.shape[0]
            post._ubuf[:ng * n * n] = _upper_cholesky(k, jitters).reshape(-1)
            post._xbuf[:n], post._ybuf[:n] = x, y
            post._n = n
            post.w = solve_lower(post.u, y.T - post.mean[:, None])
        post._changed()
        return post

    # --- state ----------------------------------------------------------------------------

    @property
    def n(self) -> int:
        return self._n

    @property
    def u(self) -> np.ndarray:
        """The upper factors ``(ng, n, n)`` (a view of the buffer)."""
        ng, n = self.mean.shape[0], self._n
        return self._ubuf[:ng * n * n].reshape(ng, n, n)

    @property
    def x(self) -> np.ndarray:
        """Training inputs ``(n, nf)`` (a view of the buffer)."""
        return self._xbuf[:self._n]

    @property
    def y(self) -> np.ndarray:
        """Training targets ``(n, ng)`` (a view of the buffer)."""
        return self._ybuf[:self._n]

    def _changed(self) -> None:
        """``alpha = U^{-1} w`` and the prediction terms after a change (``O(ng n^2)``)."""
        ng, n = self.mean.shape[0], self._n
        self._version += 1
        if n == 0:
            self.alpha = np.zeros((ng, 0))
            self._t = None
            return
        u = self.u
        kern = self.kernel
        xa = self.x if kern.active_dims is None else self.x[:, kern.active_dims]
        sc = self._native()
        if sc is not None and kern.active_dims is None:  # one compiled pass (_native)
            self.w = sc.w(self.w)
            wts, logs2 = self._kernel_constants()
            self.alpha, centre = sc.changed(n, self.w, sc.constants(kern, wts, logs2))
            self._native_terms(centre)
            return
        self.alpha = np.empty((ng, n))
        for j in range(ng):  # U alpha = w: U[j].T is the lower factor in Fortran order
            self.alpha[j] = _dtrsv(u[j].T, self.w[j], 1, 0, 1, 1)
        self._t = build_terms(kern.family, xa, kern.lengthscale, kern.outputscale, self.alpha,
                              u, kern.outputscale, self._c1, self.mean, qt_out=self._qt,
                              abt_out=self._abt, version=self._version,
                              layout=(n, id(self._ubuf), id(self._qt), id(self._abt)))

    def _native_terms(self, centre: np.ndarray) -> None:
        """The prediction terms on the buffers the compiled pass has just written."""
        ng, n, kern = self.mean.shape[0], self._n, self.kernel
        wts = self._kernel_constants()[0]
        d = wts.shape[1]
        qt = self._qt[:ng * n * (2 * d + 1)].reshape(ng * n, 2 * d + 1)
        abt = self._abt[:ng * (1 + d) * n].reshape(ng, 1 + d, n)
        self._t = Terms(kern.family, n, centre, wts, kern.outputscale, qt, abt, self.u,
                        kern.outputscale, self._c1, self.mean, self._version,
                        (n, id(self._ubuf), id(self._qt), id(self._abt)))

    def _terms(self) -> Terms:
        return self._t

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._changed()  # terms as views of this copy's buffers

    def _cross(self, x_new: np.ndarray) -> np.ndarray:
        """``k_j(x_new, x_m): (ng, n)`` with the current training inputs."""
        ad = self.kernel.active_dims
        return cross_one(self._t, x_new if ad is None else x_new[ad])

    def _kappa(self) -> np.ndarray:
        """A new point's prior variance plus noise ``(ng,)`` (computed once per kernel)."""
        kp = self.__dict__.get("_kp")
        if kp is None or kp[0] is not self.kernel:
            kp = self._kp = (self.kernel, self.kernel.outputscale + self.noise)
        return kp[1]

    def _ensure_capacity(self, n: int) -> None:
        if n > self.capacity:
            self._alloc(max(n, 2 * self.capacity), keep=self._n)
            self._plans.clear()

    # --- changes --------------------------------------------------------------------------

    def append(self, x_new: np.ndarray, y_new: np.ndarray) -> None:
        """Add the point ``x_new: (nf,)`` with targets ``y_new: (ng,)`` (``O(n^2)``)."""
        ng, n = self.mean.shape[0], self._n
        kern = self.kernel
        if 0 < n < self.capacity and kern.family == "rbf" and kern.active_dims is None and \
                self._t is not None:  # within the buffers: one compiled call (_native)
            sc = self._native()
            if sc is not None:
                self.w = sc.w(self.w)
                self.alpha, centre = sc.append_point(
                    n, x_new, y_new, self._kappa(), self.mean, self._t.centre,
                    sc.constants(kern, *self._kernel_constants()), self._ybuf)
                self.w = sc.w_view
                self._n = n + 1
                self._version += 1
                self._native_terms(centre)
                return
        self._ensure_capacity(n + 1)
        r_new = y_new - self.mean
        if n:
            u_col = solve_lower(self.u, self._cross(x_new))
        else:
            u_col = np.zeros((ng, 0))
        delta2 = self._kappa() - np.einsum("bi,bi->b", u_col, u_col)
        if not np.all(delta2 > 0.0):
            raise np.linalg.LinAlgError(
                "Cholesky append: expected a positive definite kernel matrix, got Schur "
                f"complement {float(np.min(delta2)):.3e} (a duplicated training input with "
                "zero noise?)")
        delta = np.sqrt(delta2)
        u = relayout_(self._ubuf, ng, n, n + 1, self._work)
        u[:, :n, n] = u_col
        u[:, n, n] = delta
        last = (r_new - np.einsum("bi,bi->b", u_col, self.w)) / delta
        self.w = np.concatenate([self.w, last[:, None]], axis=1)
        self._xbuf[n], self._ybuf[n] = x_new, y_new
        self._n = n + 1
        self._changed()

    def remove(self, i: int) -> None:
        """Remove training point ``i`` (``O(n^2)``)."""
        n = self._n
        if not 0 <= i < n:
            raise IndexError(f"remove: expected an index in [0, {n}), got {i}")
        ng = self.mean.shape[0]
        sc = self._native()
        if sc is not None:
            self.w = sc.w(self.w)
            sc.delete(n, i)
            self.w = self.w[:, :n - 1].copy()
        else:
            self.w = cholesky_delete_(self.u, i, w=self.w, work=self._work)
        relayout_(self._ubuf, ng, n, n - 1, self._work)
        self._shift_data(i)
        self._n = n - 1
        self._changed()

    def _native(self) -> _native.Scratch | None:
        """The compiled functions' buffers (``None``: numpy versions, no compiler). Chosen
        at the first use and kept (``L4ACADOS_GP_NATIVE=0`` then counts for this
        posterior's life)."""
        sc = self.__dict__.get("_scratch")
        if sc is False:
            return None
        if sc is None or sc.ub is not self._ubuf:
            lib = _native.library()
            if lib is None:
                self._scratch = False
                return None
            sc = self._scratch = _native.Scratch(
                lib, self.mean.shape[0], self.capacity, self.kernel.lengthscale.shape[1],
                self._ubuf, self._xbuf, self._qt, self._abt)
        return sc

    def _shift_data(self, i: int) -> None:
        n = self._n
        self._xbuf[i:n - 1] = self._xbuf[i + 1:n].copy()
        self._ybuf[i:n - 1] = self._ybuf[i + 1:n].copy()

    def replace(self, i: int, x_new: np.ndarray, y_new: np.ndarray) -> None:
        """Remove point ``i`` and append a new one, in place (``O(n^2)``, no refactorization,
        no reallocation)."""
        n = self._n
        if not 0 <= i < n:
            raise IndexError(f"replace: expected an index in [0, {n}), got {i}")
        sc = self._native()
        kern = self.kernel
        if sc is not None and kern.family == "rbf" and kern.active_dims is None and \
                self._t is not None:  # kernel values, Givens, shift, terms: one call
            self.w = sc.w(self.w)
            self.alpha, centre = sc.replace_point(
                n, i, x_new, y_new, self._kappa(), self.mean, self._t.centre,
                sc.constants(kern, *self._kernel_constants()), self._ybuf)
            self._version += 1
            self._native_terms(centre)
            return
        if sc is not None:  # compiled Givens version (l4acados.models.gp._native)
            self.w = sc.w(self.w)
            sc.replace(n, i, self._cross(x_new), self._kappa(), y_new - self.mean)
        else:
            k = np.delete(self._cross(x_new), i, axis=1)
            self.w = cholesky_replace_(self.u, i, k, self._kappa(), w=self.w,
                                       r_new=y_new - self.mean, work=self._work)
        self._shift_data(i)
        self._xbuf[n - 1], self._ybuf[n - 1] = x_new, y_new
        self._changed()

    # --- prediction -----------------------------------------------------------------------

    def evaluate(self, z: np.ndarray, imap: InputMap, *, jacobian: bool, covariance: bool,
                 include_noise: bool = False
                 ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        if self._n == 0:
            return self._prior(z.shape[0], imap.nz, jacobian, covariance, include_noise)
        return super().evaluate(z, imap, jacobian=jacobian, covariance=covariance,
                                include_noise=include_noise)

    def _prior(self, nn: int, nz: int, jacobian: bool, covariance: bool,
               include_noise: bool) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        ng = self.mean.shape[0]
        value = np.repeat(self.mean[None, :], nn, axis=0)
        jac = np.zeros((nn, ng, nz)) if jacobian else None
        cov = None
        if covariance:
            var = self.kernel.outputscale + (self.noise if include_noise else 0.0)
            cov = np.zeros((nn, ng, ng))
            cov.reshape(nn, ng * ng)[:, ::ng + 1] = var
        return value, jac, cov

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


class SoRPosterior(_Predicting):
    """Subset-of-regressors posterior for the inducing inputs ``z: (M, nf)`` (module docstring).

    The prediction terms on ``z`` are built at the fit, so a prediction is the same few
    BLAS calls as the exact GP's with ``M`` points: ``variance="sor"`` one triangular
    solve (``U = R^T``), ``variance="dtc"`` two (``U = L_Z^T``, then ``L_B^T``).
    ``r = L_Z L_B: (ng, M, M)``; ``lz``, ``lb``: the two factors (needed for ``"dtc"``
    and ``"fitc"``).
    """

    def __init__(self, kernel: StationaryKernel, mean: np.ndarray, noise: np.ndarray,
                 z: np.ndarray, r: np.ndarray, alpha: np.ndarray, min_variance: float = 0.0,
                 *, variance: SoRVariance = "sor", lz: np.ndarray | None = None,
                 lb: np.ndarray | None = None):
        check_sor_variance(variance)
        if variance != "sor" and (lz is None or lb is None):
            raise ValueError(f"variance={variance!r}: expected the factors lz and lb, got None")
        self.kernel, self.mean, self.noise, self.z = kernel, mean, noise, z
        # own C-contiguous arrays: refit() writes the new values into them
        c64 = np.ascontiguousarray
        self.r, self.alpha, self.min_variance = c64(r, np.float64).copy(), \
            c64(alpha, np.float64).copy(), float(min_variance)
        self.variance = variance
        self.lz = None if lz is None else c64(lz, np.float64).copy()
        self.lb = None if lb is None else c64(lb, np.float64).copy()
        ng, m = mean.shape[0], z.shape[0]
        d = kernel.lengthscale.shape[1]
        za = z if kernel.active_dims is None else z[:, kernel.active_dims]
        qt, abt = np.empty(ng * m * (2 * d + 1)), np.empty(ng * (1 + d) * m)
        if variance == "sor":
            u, u2, c0, c1, c2 = c64(self.r.transpose(0, 2, 1)), None, np.zeros(ng), noise, None
        else:  # k** - ||L_Z^{-1} k||^2 + c2 ||L_B^{-1} L_Z^{-1} k||^2
            u, u2 = c64(self.lz.transpose(0, 2, 1)), c64(self.lb.transpose(0, 2, 1))
            c0, c1, c2 = kernel.outputscale, -np.ones(ng), self._c2()
        # layout: where the terms live; a refit writes new values there, so the plans
        # take them (Plan.adopt)
        self._t = build_terms(kernel.family, za, kernel.lengthscale, kernel.outputscale,
                              self.alpha, u, c0, c1, mean, qt_out=qt, abt_out=abt,
                              layout=("sor", m, id(qt), id(abt), id(u), id(u2)), u2=u2,
                              c2=c2)
        #: (training inputs transposed (nf, n), targets minus the mean (ng, n), jitter) of
        #: the fit, for refit()
        self._refit_from: tuple[np.ndarray, np.ndarray, float] | None = None
        self._refit_call: tuple | None = None
        self._init_plans()

    def _c2(self) -> np.ndarray:
        """The coefficient ``c2`` of ``||R^{-1} k||^2`` in the variance: ``(ng,)``."""
        return np.ones_like(self.noise) if self.variance == "fitc" else self.noise

    def _terms(self) -> Terms:
        return self._t

    @classmethod
    def fit(cls, kernel: StationaryKernel, mean: np.ndarray, noise: np.ndarray, x: np.ndarray,
            y: np.ndarray, z: np.ndarray, *, jitter: float = 1e-8, min_variance: float = 0.0,
            x_terms: TrainingTerms | None = None, variance: SoRVariance = "sor"
            ) -> SoRPosterior:
        """``x_terms``: ``kernel.training_terms(x, ...)`` if already known (refits with new
        inducing points then reuse the scaled training inputs: one GEMM for ``K_ZX``);
        ``variance``: ``"sor"``, ``"dtc"`` or ``"fitc"`` (module docstring)."""
        check_sor_variance(variance)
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
            r_y = y.T - mean[:, None]
            if variance == "fitc":  # b = I + V Lambda^-1 V^T, c = K_ZX Lambda^-1 r
                lam = fitc_diagonal(kernel, v, noise)
                b = eye + (v / lam[:, None, :]) @ v.transpose(0, 2, 1)
                c = np.einsum("gmn,gn->gm", kzx, r_y / lam)
            else:
                b = noise[:, None, None] * eye + v @ v.transpose(0, 2, 1)
                c = np.einsum("gmn,gn->gm", kzx, r_y)
        else:
            b = (np.ones_like(noise) if variance == "fitc" else noise)[:, None, None] * \
                np.broadcast_to(eye, (ng, m, m))
            c = np.zeros((ng, m))
        lb = np.linalg.cholesky(b)
        r = lz @ lb
        rinv = _inverse_triangular(r)
        alpha = np.einsum("gkm,gk->gm", rinv, np.einsum("gmk,gk->gm", rinv, c))
        post = cls(kernel, mean, noise, z, r, alpha, min_variance, variance=variance,
                   lz=lz, lb=lb)
        if x.shape[0]:
            post._refit_from = (np.ascontiguousarray(x.T, np.float64),
                                np.ascontiguousarray(y.T - mean[:, None], np.float64),
                                float(jitter))
        return post

    def refit(self, z: np.ndarray) -> bool:
        """:meth:`fit` again for new inducing inputs ``z: (M, nf)`` (the same ``M``,
        training set, kernel, noise, jitter and variance form), in place: one compiled
        call (``_native.l4a_sor_refit``; kernel values from the differences themselves,
        the factors' products and solves without LAPACK) writes the factors, ``alpha``
        and the prediction terms into this posterior's buffers, so that its plans take
        the new terms without a rebuild (:meth:`Plan.adopt`). About 20 numpy and LAPACK
        calls and a plan rebuild less per sampling time where the inducing points follow
        the trajectory.

        Returns ``False`` (nothing changed) where it does not apply: no C compiler, a
        Matérn kernel, active dimensions, a posterior without training data or another
        ``M``; the caller fits anew then. Raises ``numpy.linalg.LinAlgError`` as
        :meth:`fit` does (a kernel matrix not positive definite); this posterior is
        then partly overwritten and must not be used."""
        src, kern = self._refit_from, self.kernel
        if src is None or kern.family != "rbf" or kern.active_dims is not None or \
                z.shape != self.z.shape:
            return False
        call = self._refit_call
        if call is None:
            lib = _native.library()
            if lib is None:
                return False
            call = self._refit_call = self._refit_arguments(lib, src)
        lib, args, f, zbuf, centre, _ = call
        zbuf[...] = z
        status = lib.l4a_sor_refit(_native.address(args), _native.address(f))
        if status:
            ng = self.mean.shape[0]
            which = "K_ZZ + jitter I" if status <= ng else "B"
            raise np.linalg.LinAlgError(
                f"subset of regressors refit: expected a positive definite {which} for "
                f"output {(status - 1) % ng}, got a non-positive pivot (coinciding inducing "
                "points with zero jitter?)")
        self.z = z
        t = self._t
        self._t = Terms(t.family, t.n, centre.copy(), t.w, t.s2, t.qt, t.abt, t.u, t.c0,
                        t.c1, t.mean, t.version + 1, t.layout, t.u2, t.c2)
        return True

    def _refit_arguments(self, lib, src: tuple[np.ndarray, np.ndarray, float]) -> tuple:
        """The compiled refit's arguments on this posterior's buffers (made once)."""
        a = _native.address
        x, ry, jitter = src  # x: (nf, n)
        kern, t = self.kernel, self._t
        ng, m, d, n = self.mean.shape[0], self.z.shape[0], kern.lengthscale.shape[1], \
            x.shape[1]
        wts, logs2 = self._kernel_constants()  # (RBF: logs2 is not None)
        s2 = np.ascontiguousarray(kern.outputscale, np.float64)
        noise = np.ascontiguousarray(self.noise, np.float64)
        zbuf, rt, w = np.empty((m, d)), np.empty((ng, m, m)), np.empty((ng, m))
        centre, kzx, lam, cv = np.empty(d), np.empty((m, n)), np.empty(n), np.empty(m)
        kind = {"sor": 0, "dtc": 1, "fitc": 2}[self.variance]
        args = np.array([ng, n, m, d, kind, a(zbuf), a(x), a(ry), a(wts), a(s2), a(logs2),
                         a(noise), a(self.lz), a(self.lb), a(self.r), a(t.u),
                         0 if t.u2 is None else a(t.u2), a(rt), a(w), a(self.alpha),
                         a(centre), a(t.qt), a(t.abt), a(kzx), a(lam), a(cv)],
                        dtype=np.int64)
        f = np.array([jitter])
        keep = (x, ry, wts, s2, logs2, noise, rt, w, kzx, lam, cv)
        return lib, args, f, zbuf, centre, keep

    def predict_reference(self, xs: np.ndarray, *, jacobian: bool, variance: bool
                          ) -> Prediction:
        """Straightforward maths of :meth:`predict`, output-major (for tests)."""
        kxz, grad = self.kernel.cross(xs, self.z, self.alpha, gradient=jacobian)
        mu = self.mean[:, None] + np.einsum("gNm,gm->gN", kxz, self.alpha)
        var = None
        if variance:
            w = np.stack([solve_triangular(self.r[j], kxz[j].T, lower=True, check_finite=False)
                          for j in range(self.mean.shape[0])])
            coef = self.noise if self.variance == "sor" else self._c2()
            var = coef[:, None] * np.einsum("gmN,gmN->gN", w, w)
            if self.variance != "sor":  # + k** - Q**, Q** = ||L_Z^{-1} k||^2
                a = np.stack([solve_triangular(self.lz[j], kxz[j].T, lower=True,
                                               check_finite=False)
                              for j in range(self.mean.shape[0])])
                var += self.kernel.prior_variance(xs.shape[0]) - np.einsum("gmN,gmN->gN", a, a)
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
    lo, hi, frac = _trajectory_weights(n, m)
    out = features[hi] - features[lo]
    out *= frac
    out += features[lo]
    return out


@functools.lru_cache(maxsize=64)
def _trajectory_weights(n: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stages ``lo``, ``hi: (m,)`` and weights ``frac: (m, 1)`` of
    :func:`trajectory_points` (they depend on ``n`` and ``m`` only; read-only arrays)."""
    s = np.linspace(0.0, n - 1.0, m)
    lo = np.minimum(np.floor(s).astype(np.intp), n - 1)
    hi = np.minimum(lo + 1, n - 1)
    frac = (s - lo)[:, None]
    for a in (lo, hi, frac):
        a.setflags(write=False)
    return lo, hi, frac
