r"""Residual models from GPyTorch Gaussian processes (exact, inducing-point, online).

:class:`GPyTorchResidualModel` wraps ``ng`` *independent* GPs, trained as usual in GPyTorch
(a batch-independent multitask ``ExactGP`` with batch shape ``[ng]``, a batched
``ExactGP`` with ``GaussianLikelihood(batch_shape=[ng])``, a single-output ``ExactGP``,
or an ``IndependentModelList`` / list of single-output ``ExactGP``), as the residual
:math:`g` in :math:`x_{k+1} = f(x_k, u_k) + B_d\, g(x_k, u_k)`. With a feature selector
:math:`S` the GPs see the features :math:`f_k = S z_k` and

.. math::
   g(z) = \mu(S z), \qquad \frac{\partial g}{\partial z} = \frac{\partial \mu}{\partial f} S,
   \qquad \Sigma^d(z) = \operatorname{diag}\big(\sigma_1^2(Sz), \dots, \sigma_{n_g}^2(Sz)\big).

One call returns, for all ``N`` stages at once,

- ``value (N, ng)``: the posterior mean :math:`\mu_j(f_k)`;
- ``jacobian (N, ng, nz)``: the Jacobian of the posterior mean;
- ``covariance (N, ng, ng)``: the predictive covariance, diagonal (independent outputs;
  on the generic path a multitask model whose likelihood (``rank > 0``) or kernel couples
  the outputs gives GPyTorch's full ``ng x ng`` block at each stage). By default this is
  the posterior covariance of the *latent* :math:`g` (the paper's :math:`\Sigma^d` in
  zoGPMPC); ``include_likelihood_noise=True`` adds the likelihood
  noise :math:`\sigma_{n,j}^2`, i.e. the covariance of a noisy measurement of ``g``.

**Paths.** ``path="fast"``: closed-form mean, analytic mean Jacobian and variance in
float64 numpy, batched over stages and outputs, for RBF and Matérn (:math:`\nu` = 1/2, 3/2,
5/2) kernels with or without ARD and ``ScaleKernel``, ``ConstantMean`` / ``ZeroMean``, and a
homoskedastic ``GaussianLikelihood`` or rank-0 ``MultitaskGaussianLikelihood``, when all
outputs share their training inputs (maths in :mod:`l4acados.models.gp._posterior`).
Its BLAS work per call is one GEMM for the kernel exponents of all outputs and stages,
one GEMM per output for mean and Jacobian and one triangular solve per output for the
variance, on buffers and BLAS argument lists built once per training set and horizon
(:mod:`l4acados.models.gp._predict`); the feature selection and the chain rule are part
of the same computation. On top of it come the elementwise ``exp`` of the kernel, the
elementwise assembly of value, Jacobian and variance (one compiled call,
:mod:`l4acados.models.gp._native`; numpy without a C compiler) and a fixed cost of the
Python layers (input check, change detection, thread limit; the outputs are views of one
buffer whose finiteness is checked in one pass), compared side by side in
``benchmarks/bench_gp.py``. An exact RBF GP called again with a float64, C-contiguous
``z`` of a shape it has seen takes a shorter way to the same compiled call: the state is
tested by identity, version counters and the hyperparameters' bytes, the thread limit is
entered only where it changes a number, and the finiteness of ``z`` and of the outputs is
tested inside the compiled call; anything unusual (another dtype or layout, a change, a
non-finite entry) takes the full way with its checks and errors. Because of these
shared buffers one model instance must not be evaluated from several threads at once.
``evaluate(..., hessian=True)`` adds the closed-form Hessian of the posterior mean
``(N, ng, nz, nz)`` (fast path only: :mod:`l4acados.models.gp._hessian`; the generic path
raises :class:`~l4acados.errors.UnsupportedGPModelError`).
``path="generic"``: GPyTorch's own posterior (``model(x)``, exact Cholesky, no fast
predictive variances) with the mean Jacobian by autograd, for every other model.
``path="auto"`` (default) takes the fast path when it covers the model, checked by
comparing GPyTorch's prior at a few points with the closed form, and the generic path
otherwise. Both agree to about 1e-10 where both apply.

**Caching.** The factorization of :math:`K + \sigma_n^2 I` (fast path) or GPyTorch's
prediction caches (generic path) are reused between calls until the data or the
hyperparameters change. Before each call the model compares all hyperparameter *values*
(a flat copy, so ``.data`` writes and optimizer steps are seen) and the training tensors'
identity, ``data_ptr`` and ``_version`` (``set_train_data`` and in-place changes of the
tensors are seen); on a change it refactorizes. New parameters or submodules assigned to
the modules are seen too (torch's registration hooks); after *deleting* one, call
:meth:`GPyTorchResidualModel.reset_cache`. :meth:`GPyTorchResidualModel.reset_cache`
forces this. The GPyTorch modules are put in ``eval()`` mode.

**Inducing points** (``approximation=SubsetOfRegressors(num_inducing=10)``): the subset
of regressors approximation with ``M`` inducing points placed along a predicted feature
trajectory (:func:`~l4acados.models.gp._posterior.trajectory_points`). At the first call
they are placed along that call's features; afterwards they move only when told:
:meth:`~GPyTorchResidualModel.on_new_sampling_time` (the controller calls it at the
start of every sampling time) moves them along the features of the last evaluated
trajectory, the one predicted at the previous sampling time;
:meth:`~GPyTorchResidualModel.redistribute_inducing_points` places them along any given
trajectory. Each move refactors the small ``M x M`` system (:math:`O(M^2 D)`).
``SubsetOfRegressors(variance="dtc")`` gives the DTC predictive variance
:math:`k_{**} - Q_{**} + \sigma^2_{\mathrm{SoR}}` instead of SoR's, which shrinks to zero
away from the inducing points, ``variance="fitc"`` the FITC mean and variance
(:class:`SubsetOfRegressors`).

**Online learning** (``data_strategy=OnlineLearningStrategy(max_points)``): new
measurements are passed with :meth:`~GPyTorchResidualModel.record_datapoint` (targets
of Eq. (2)) or :meth:`~GPyTorchResidualModel.process`; the exact fast path changes its
Cholesky factors by one row and column per point (:math:`O(D^2)`, never refactorizing;
compiled Givens rotations, :mod:`l4acados.models.gp._native`, or numpy without a C
compiler),
in place, in buffers allocated once for ``max_points`` of the online strategy (a
replacement at capacity allocates only :math:`O(D)` vectors), and the new training set
is written back into the GPyTorch model with ``set_train_data`` (a change that keeps the
size writes into the tensors the model installed at its previous change, in place, and
drops GPyTorch's cached prediction state: from the first change on, the model's
training tensors are its own and change in place). On the generic path
GPyTorch refactorizes after each change.
:attr:`~GPyTorchResidualModel.training_set` gives the same edits to custom strategies.

**Threads** (``threads=n``): BLAS (numpy's and scipy's) and torch run with ``n`` threads
inside every call, set and restored through ``threadpoolctl`` (default ``None``: the
process' settings).

**Per sampling time**, a controller calls ``model.on_new_sampling_time()`` once before
the first evaluation (it moves inducing points; a no-op otherwise), and, once
:math:`x_{k+1}` is measured, ``model.record_datapoint(z_k, x_next, f_xu, B_d)``
(a no-op with the default :data:`VOID_DATA_STRATEGY`).
"""

from __future__ import annotations

import ctypes
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import gpytorch
import numpy as np
import torch

from l4acados.errors import (
    NonFiniteError,
    ResidualShapeError,
    UnsupportedGPModelError,
)
from l4acados.models._hessian import chain_hessian
from l4acados.models.base import ResidualEvaluation, ResidualModel, as_batch, validated
from l4acados.models.features import FeatureSelector
from l4acados.models.gp._hessian import MeanHessian
from l4acados.models.gp._posterior import (
    ExactPosterior,
    SoRPosterior,
    SoRVariance,
    check_sor_variance,
    trajectory_points,
)
from l4acados.models.gp._predict import InputMap
from l4acados.models.gp._structure import ClosedForm, GPyTorchGP, Unsupported
from l4acados.models.gp._threads import ThreadLimit
from l4acados.models.gp.data import (
    VOID_DATA_STRATEGY,
    DataStrategy,
    OnlineLearningStrategy,
    RecordDataStrategy,
    TrainingSetEditor,
    VoidDataStrategy,
    load_records,
    residual_targets,
)

__all__ = [
    "VOID_DATA_STRATEGY",
    "DataStrategy",
    "GPyTorchResidualModel",
    "OnlineLearningStrategy",
    "RecordDataStrategy",
    "SubsetOfRegressors",
    "TrainingSetEditor",
    "UnsupportedGPModelError",
    "VoidDataStrategy",
    "load_records",
    "residual_targets",
]

_log = logging.getLogger(__name__)

GPPath = Literal["auto", "fast", "generic"]


@dataclass(frozen=True)
class SubsetOfRegressors:
    r"""Subset-of-regressors approximation with ``num_inducing`` inducing points.

    ``jitter`` (relative to each output scale) is added to the inducing-point kernel
    matrix; ``redistribute=False`` makes :meth:`GPyTorchResidualModel.on_new_sampling_time`
    keep the inducing points where they are.

    ``variance`` chooses the approximation of the predictive distribution
    (Quiñonero-Candela & Rasmussen 2005; with
    :math:`Q_{**} = k(x_*, Z) K_{ZZ}^{-1} k(Z, x_*)` and
    :math:`A = \sigma_n^2 K_{ZZ} + K_{ZX} K_{XZ}`; ``"sor"`` and ``"dtc"`` have the same
    mean):

    - ``"sor"`` (default, the paper's): :math:`\sigma_n^2\, k(x_*, Z) A^{-1} k(Z, x_*)`,
      the variance of a degenerate GP with ``M`` basis functions. It shrinks to zero away
      from the inducing points: overconfident between and beyond them.
    - ``"dtc"`` (deterministic training conditional, Quiñonero-Candela & Rasmussen 2005;
      the predictive variance of GPyTorch's ``InducingPointKernel``):
      :math:`k(x_*, x_*) - Q_{**} + \sigma_n^2\, k(x_*, Z) A^{-1} k(Z, x_*)`, which goes
      to the prior variance away from the inducing points and is never below SoR's. One
      more ``M x M`` triangular solve per output and call.
    - ``"fitc"`` (fully independent training conditional, Snelson & Ghahramani 2006; what
      GPyTorch's ``InducingPointKernel`` predicts with its default diagonal correction):
      each training point gets its own noise
      :math:`\Lambda_{ii} = k(x_i, x_i) - Q(x_i, x_i) + \sigma_n^2`, which changes the
      mean too (training points the inducing points do not explain weigh less), and the
      variance :math:`k_{**} - Q_{**} + k(x_*, Z)(K_{ZZ} + K_{ZX}\Lambda^{-1}K_{XZ})^{-1}
      k(Z, x_*)`. The same cost as ``"dtc"`` per call.

    Maths and factorization in :mod:`l4acados.models.gp._posterior`.
    """

    num_inducing: int = 10
    jitter: float = 1e-8
    redistribute: bool = True
    variance: SoRVariance = "sor"

    def __post_init__(self) -> None:
        if isinstance(self.num_inducing, bool) or not isinstance(self.num_inducing, int) \
                or self.num_inducing < 1:
            raise ValueError(f"num_inducing: expected a positive integer, got "
                             f"{self.num_inducing!r}")
        if not (np.isfinite(self.jitter) and self.jitter >= 0):
            raise ValueError(f"jitter: expected a finite number >= 0, got {self.jitter!r}")
        check_sor_variance(self.variance)


class GPyTorchResidualModel(ResidualModel):
    """Residual model from ``ng`` independent GPyTorch GPs (see module docstring).

    Parameters
    ----------
    gp_model:
        A ``gpytorch.models.ExactGP`` (multitask, batched or single-output), an
        ``IndependentModelList`` or a list of single-output ``ExactGP``.
    likelihood:
        Its likelihood (``LikelihoodList`` or list for model lists); ``None``: the
        models' own ``.likelihood``.
    feature_selector:
        Map from ``z`` to the GP inputs, or ``None`` for ``features = z``.
    path:
        ``"auto"``, ``"fast"`` (raise :class:`UnsupportedGPModelError` if not covered) or
        ``"generic"``.
    approximation:
        ``None`` (exact GP) or :class:`SubsetOfRegressors` (fast path only).
    data_strategy:
        A :class:`DataStrategy` or a sequence of them, run in order on every
        :meth:`process` / :meth:`record_datapoint`; default :data:`VOID_DATA_STRATEGY`.
    include_likelihood_noise:
        Add the likelihood noise to the returned covariance (default ``False``: latent).
    max_cholesky_size:
        GPyTorch's ``max_cholesky_size`` on the generic path (the default keeps GPyTorch
        from switching to conjugate gradients, so it is exact).
    input_dim:
        ``nz`` without feature selector; default: the width of the training inputs.
    threads:
        Number of BLAS threads (and torch intra-op threads) inside every call
        of :meth:`evaluate`, :meth:`process` / :meth:`record_datapoint` and
        :meth:`redistribute_inducing_points`, set with ``threadpoolctl`` on entry and
        restored on exit (all BLAS libraries loaded at the model's first call: numpy's
        and scipy's). ``None`` (default): leave the process' settings alone. One thread
        is usually fastest for the small solves of MPC on a shared machine.
    watch_changes:
        ``True`` (default): every call tests whether the GPyTorch model changed since the
        last one (its training tensors' identity, storage, version counter and shape; the
        bytes of every hyperparameter: 3-5 µs per call at ``D = 100``) and refits if so.
        ``False``: the GPyTorch model is taken as frozen between calls (as a deployed
        controller's GP is): changes made through this object (:meth:`process`,
        :meth:`record_datapoint`, the data strategies, :meth:`training_set`,
        :meth:`redistribute_inducing_points`) are seen as always, changes made to the
        GPyTorch modules directly (more training, ``set_train_data``, assigned
        hyperparameters) only after :meth:`reset_cache`; until then the predictions are
        those of the model as it was (GPyTorch's own prediction cache in ``eval()`` mode
        behaves alike).
    """

    def __init__(self, gp_model: Any, likelihood: Any = None, *,
                 feature_selector: FeatureSelector | None = None, path: GPPath = "auto",
                 approximation: SubsetOfRegressors | None = None,
                 data_strategy: DataStrategy | Sequence[DataStrategy] = VOID_DATA_STRATEGY,
                 include_likelihood_noise: bool = False, max_cholesky_size: int = 10**9,
                 input_dim: int | None = None, threads: int | None = None,
                 watch_changes: bool = True):
        if not isinstance(watch_changes, (bool, np.bool_)):
            raise TypeError(f"watch_changes: expected a bool, got {type(watch_changes).__name__}")
        if feature_selector is not None and not isinstance(feature_selector, FeatureSelector):
            raise TypeError("feature_selector: expected a FeatureSelector or None, got "
                            f"{type(feature_selector).__name__}")
        if path not in ("auto", "fast", "generic"):
            raise ValueError(f"path: expected 'auto', 'fast' or 'generic', got {path!r}")
        if approximation is not None and not isinstance(approximation, SubsetOfRegressors):
            raise TypeError("approximation: expected None or SubsetOfRegressors, got "
                            f"{type(approximation).__name__}")
        if approximation is not None and path == "generic":
            raise UnsupportedGPModelError("approximation=SubsetOfRegressors needs the fast "
                                          "path: expected path='auto' or 'fast', got 'generic'")
        strategies = (data_strategy,) if isinstance(data_strategy, DataStrategy) \
            else tuple(data_strategy)
        for s in strategies:
            if not isinstance(s, DataStrategy):
                raise TypeError(f"data_strategy: expected DataStrategy instances, got "
                                f"{type(s).__name__}")
        if feature_selector is not None and input_dim not in (None, feature_selector.nz):
            raise ValueError(f"input_dim={input_dim} contradicts the feature selector's "
                             f"nz={feature_selector.nz}")
        self._gp = GPyTorchGP(gp_model, likelihood)
        self._gp.eval()
        self._selector = feature_selector
        self._path_requested: GPPath = path
        self._approx = approximation
        self._strategies = strategies
        self._include_noise = bool(include_likelihood_noise)
        self._max_cholesky_size = int(max_cholesky_size)
        self._input_dim = feature_selector.nz if feature_selector is not None else input_dim
        self._editor = _Editor(self)
        self._threads = ThreadLimit(threads)
        self._watch_changes = bool(watch_changes)
        # state, rebuilt by _refresh when the GPyTorch model changes
        self._params: Any = None  # the hyperparameters' snapshot (_structure._Snapshot)
        self._fingerprint: tuple | None = None
        self._watch: tuple | None = None  # the training tensors at _fingerprint (_structure)
        self._quick: dict[tuple[int, int], _QuickCall] = {}  # per z shape (evaluate)
        self._x: np.ndarray | None = None  # (n, nf) training inputs (shared), None: unknown
        self._y: np.ndarray | None = None  # (n, ng)
        self._nf: int | None = None
        self._path: Literal["fast", "generic"] | None = None
        self._cf: ClosedForm | None = None
        self._exact: ExactPosterior | None = None
        self._sor: SoRPosterior | None = None
        self._inducing: np.ndarray | None = None
        self._x_terms: tuple | None = None  # (x, kernel, terms of x) for SoR refits
        self._imap: InputMap | None = None  # z -> kernel inputs (fast path)
        self._last_z: np.ndarray | None = None  # SoR: the last evaluated stage inputs
        if self._input_dim is None:
            data = self._read_data_or_none()
            if data is not None and self._selector is None:
                self._input_dim = data[0].shape[1]

    def __getstate__(self) -> dict:
        # the quick calls hold the compiled function and views of the plans' buffers
        # (which a copy rebuilds): a copy (pickle, deepcopy) makes its own at its first call
        state = self.__dict__.copy()
        state["_quick"] = {}
        return state

    # --- properties ---------------------------------------------------------------------

    @property
    def input_dim(self) -> int | None:
        return self._input_dim

    @property
    def output_dim(self) -> int:
        return self._gp.ng

    @property
    def feature_selector(self) -> FeatureSelector | None:
        """The map ``z -> S z`` to the GP inputs (``None``: the GPs see ``z``)."""
        return self._selector

    @property
    def threads(self) -> int | None:
        """BLAS threads inside each call (``None``: the process' setting)."""
        return self._threads.n

    @property
    def path(self) -> Literal["fast", "generic"] | None:
        """The path in use (``None`` until the first call or after a change)."""
        return self._path

    @property
    def inducing_points(self) -> np.ndarray | None:
        """The current inducing inputs ``(M, nf)`` (``None``: not placed yet, or exact GP)."""
        return None if self._inducing is None else self._inducing.copy()

    @property
    def training_data(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the training set ``(X (n, nf), Y (n, ng))`` the model predicts with."""
        self._refresh(self._nf)
        if self._x is None:
            nf = self._nf if self._nf is not None else 0
            return np.zeros((0, nf)), np.zeros((0, self._gp.ng))
        return self._x.copy(), self._y.copy()

    @property
    def data_strategies(self) -> tuple[DataStrategy, ...]:
        """The data strategies run on every :meth:`process`, in order."""
        return self._strategies

    @property
    def training_set(self) -> TrainingSetEditor:
        """The training set as the data strategies change it (``size``, ``append``,
        ``remove``, ``replace``; each change is written back into the GPyTorch model)."""
        return self._editor

    # --- change detection ---------------------------------------------------------------

    def reset_cache(self) -> None:
        """Forget every factorization; the next call re-reads the GPyTorch model (also
        its module tree, e.g. after ``del`` of a parameter or submodule)."""
        self._params = None
        self._fingerprint = self._watch = None
        self._quick = {}
        self._gp.forget_parameters()

    def _read_data_or_none(self) -> tuple[np.ndarray, np.ndarray] | None:
        try:
            return self._gp.shared_train_data()
        except Unsupported:
            return None

    @property
    def watch_changes(self) -> bool:
        """Whether every call tests the GPyTorch model for changes (the constructor's
        ``watch_changes``)."""
        return self._watch_changes

    def _refresh(self, nf: int | None) -> None:
        """Rebuild the state if hyperparameters or training data changed since last time
        (with ``watch_changes=False``: only after :meth:`reset_cache`)."""
        if not self._watch_changes and self._params is not None and self._nf is not None:
            return
        if self._watch is not None and self._nf is not None and \
                self._gp.data_unchanged(self._watch) and \
                self._gp.parameters_equal(self._params):
            return  # (the fingerprint's test below, cheaper: same objects, versions)
        fingerprint = self._gp.data_fingerprint()
        if self._fingerprint == fingerprint and self._gp.parameters_equal(self._params):
            if self._nf is None and nf is not None:  # first width seen (no training data)
                self._nf = nf
                self._rebuild()
            return
        self._params, self._fingerprint = self._gp.parameter_snapshot(), fingerprint
        self._watch = self._gp.data_watch()
        self._gp.reset_gpytorch_caches()
        reason = None
        try:
            data = self._gp.shared_train_data()
        except Unsupported as err:
            data, reason = None, str(err)
        if data is not None:
            self._x, self._y = data
            self._nf = data[0].shape[1]
        else:
            self._x = self._y = None
            if self._nf is None:
                self._nf = nf if nf is not None else (
                    self._selector.nf if self._selector is not None else None)
        try:
            self._rebuild(reason)
        except BaseException:
            self.reset_cache()  # retried (and raised again) on the next call
            raise

    def _rebuild(self, reason: str | None = None) -> None:
        self._exact = self._sor = None
        self._quick = {}
        self._cf = None
        if self._selector is None and self._input_dim is None and self._nf is not None:
            self._input_dim = self._nf  # the first width seen is the width from now on
        if self._path_requested == "generic":
            self._path = "generic"
            return
        if reason is None and self._nf is None:
            self._path = None  # no data and no width yet: decided at the first call
            return
        if reason is None:
            try:
                cf = self._gp.closed_form(self._nf)
                self._gp.check_closed_form(cf, self._probe_points(cf))
            except Unsupported as err:
                reason = str(err)
        if reason is not None:
            if self._path_requested == "fast" or self._approx is not None:
                what = "path='fast'" if self._approx is None else "SubsetOfRegressors"
                raise UnsupportedGPModelError(f"{what} does not cover this model: {reason}; "
                                              "expected the forms listed in "
                                              "l4acados.models.gpytorch")
            if self._path != "generic":
                _log.info("GPyTorchResidualModel: generic GPyTorch path (%s)", reason)
            self._path = "generic"
            return
        self._cf = cf
        self._path = "fast"
        nz = self._selector.nz if self._selector is not None else self._nf
        sel = self._selector
        self._imap = InputMap.compose(nz, None if sel is None else sel.matrix,
                                      None if sel is None else sel.indices,
                                      cf.kernel.active_dims)
        if self._approx is None:
            self._exact = ExactPosterior.fit(cf.kernel, cf.mean, cf.noise, *self._xy(),
                                             jitters=self._jitters(),
                                             min_variance=self._min_variance(),
                                             capacity=self._capacity())

    def _capacity(self) -> int:
        """Points the exact posterior's buffers hold: the online strategies' maximum."""
        return max([s.max_points for s in self._strategies
                    if isinstance(s, OnlineLearningStrategy)] + [0])

    def _xy(self) -> tuple[np.ndarray, np.ndarray]:
        if self._x is None:
            return np.zeros((0, self._nf)), np.zeros((0, self._gp.ng))
        return self._x, self._y

    def _probe_points(self, cf: ClosedForm) -> np.ndarray:
        x, _ = self._xy()
        rng = np.random.default_rng(0)
        scale = np.ones(self._nf)
        if cf.kernel.active_dims is None:
            scale = np.min(cf.kernel.lengthscale, axis=0)
        centre = x.mean(axis=0) if x.shape[0] else np.zeros(self._nf)
        extra = centre + 0.7 * scale * rng.standard_normal((2, self._nf))
        return np.concatenate([x[:3], extra])

    @staticmethod
    def _min_variance() -> float:
        return float(gpytorch.settings.min_variance.value(torch.float64))

    @staticmethod
    def _jitters() -> tuple[float, ...]:
        j = float(gpytorch.settings.cholesky_jitter.value(torch.float64))
        return (j, 10 * j, 100 * j)

    # --- evaluation ---------------------------------------------------------------------

    def _features(self, z: np.ndarray) -> np.ndarray:
        return self._selector.select(z) if self._selector is not None else z

    def evaluate(self, z: np.ndarray, *, jacobian: bool = True, covariance: bool = False,
                 hessian: bool = False) -> ResidualEvaluation:
        # as the base class, but a fast-path result (shapes and layout fixed by its plan:
        # float64, C-contiguous views of one buffer) is checked for finiteness in one pass
        # over that buffer: a finite sum means every entry is finite. Before that, the
        # quick call (_QuickCall): a float64 C-contiguous z of a shape seen before, with
        # model and data unchanged, goes straight to the compiled prediction, which also
        # tests z and its outputs for finiteness; anything else (or a non-finite entry)
        # takes the full way below, with its checks and errors.
        if not hessian and type(z) is np.ndarray and z.dtype is _F64 and \
                z.flags.c_contiguous:
            quick = self._quick.get(z.shape)
            if quick is not None:
                out = quick(z, jacobian, covariance)
                if out is not None:
                    return out
        if hessian:
            return super().evaluate(z, jacobian=jacobian, covariance=covariance, hessian=True)
        z = as_batch(z, self.input_dim, name="residual model input z")
        out = self._evaluate(z, jacobian=jacobian, covariance=covariance)
        if type(out) is _FastEvaluation and out.value.shape[0] == z.shape[0] and \
                (out.jacobian is None or out.jacobian.shape[2] == z.shape[1]) and \
                math.isfinite(np.add.reduce(out.value.base)):
            old = self._quick.get(z.shape)
            if old is None or old.plan is not self._exact_plan(z.shape[0]):
                quick = _QuickCall.make(self, z.shape)  # new, or for a new plan
                if quick is not None:
                    self._quick[z.shape] = quick
                else:
                    self._quick.pop(z.shape, None)
            return out
        return validated(out, z.shape[0], z.shape[1], self.output_dim, jacobian, covariance,
                          type(self).__name__)

    def _exact_plan(self, N: int) -> Any:
        """The exact posterior's plan for ``N`` stages (``None``: none)."""
        return None if self._exact is None else self._exact._plans.get(N)

    def _evaluate(self, z, *, jacobian, covariance):
        with self._threads:
            return self._evaluate_unlimited(z, jacobian, covariance)

    _mean_hessian: MeanHessian | None = None  # hessian=True (l4acados.models.gp._hessian)

    def _evaluate_hessian(self, z, *, jacobian, covariance):
        with self._threads:
            out = self._evaluate_unlimited(z, jacobian, covariance)
            self._mean_hessian = MeanHessian.refit(
                self._mean_hessian, self._path, self._cf, *self._xy(),
                self._inducing if self._approx is not None else None,
                self._approx.jitter if self._approx is not None else 0.0, self._jitters(),
                variance=self._approx.variance if self._approx is not None else "sor")
            hess = chain_hessian(self._selector, self._mean_hessian(self._features(z)))
        return ResidualEvaluation(out.value, out.jacobian, out.covariance, hess)

    def _evaluate_unlimited(self, z: np.ndarray, jacobian: bool, covariance: bool
                            ) -> ResidualEvaluation:
        if self._path == "fast" and self._fresh():
            return self._evaluate_fast(z, jacobian, covariance)
        feats = np.ascontiguousarray(self._features(z))
        self._refresh(feats.shape[1])
        if self._path == "fast" and (self._nf is None or feats.shape[1] == self._nf):
            return self._evaluate_fast(z, jacobian, covariance)
        if self._nf is not None and feats.shape[1] != self._nf:
            raise ResidualShapeError(f"GPyTorchResidualModel: expected {self._nf} GP input "
                                     f"features, got {feats.shape[1]}")
        ng, n = self._gp.ng, feats.shape[0]
        mean, jac_f, var = self._gp.posterior(
            feats, jacobian=jacobian, variance=covariance,
            include_noise=self._include_noise, max_cholesky_size=self._max_cholesky_size)
        jac = None
        if jacobian:
            jac = self._selector.chain(jac_f) if self._selector is not None else jac_f
        cov = None
        if covariance and var.ndim == 3:  # multitask: GPyTorch's blocks (N, ng, ng)
            cov = np.ascontiguousarray(var)
        elif covariance:
            cov = np.zeros((n, ng, ng))
            cov.reshape(n, ng * ng)[:, ::ng + 1] = var
        return ResidualEvaluation(mean, jac, cov)

    def _fresh(self) -> bool:
        """Whether the cached state still describes the GPyTorch model (module docstring:
        training tensors' identity, storage and version; hyperparameter values); without
        ``watch_changes``: whether there is a state (none after :meth:`reset_cache`)."""
        if not self._watch_changes:
            return self._params is not None
        return self._fingerprint == self._gp.data_fingerprint() and \
            self._gp.parameters_equal(self._params)

    def _evaluate_fast(self, z: np.ndarray, jacobian: bool, covariance: bool
                       ) -> ResidualEvaluation:
        """The closed-form path on the stage inputs ``z`` (features and the chain rule in
        the prediction's own input map, :mod:`l4acados.models.gp._predict`)."""
        if self._approx is None:
            post = self._exact
        else:
            self._last_z = z.copy()  # for on_new_sampling_time (z may be the caller's)
            post = self._current_sor(self._features(z)) if self._sor is None or \
                self._sor.z is not self._inducing else self._sor
        value, jac, cov = post.evaluate(z, self._imap, jacobian=jacobian,
                                        covariance=covariance,
                                        include_noise=self._include_noise)
        if value.base is None or (jac is not None and jac.base is not value.base) or \
                (cov is not None and cov.base is not value.base):
            return ResidualEvaluation(value, jac, cov)  # the prior (no data): checked as usual
        return _FastEvaluation(value, jac, cov)

    # --- inducing points ------------------------------------------------------------------

    def _current_sor(self, feats: np.ndarray) -> SoRPosterior:
        if self._inducing is None:
            self._inducing = trajectory_points(feats, self._approx.num_inducing)
        if self._sor is None or self._sor.z is not self._inducing:
            sor = self._sor  # (reset at every change of data or hyperparameters)
            if sor is not None:
                try:
                    if sor.refit(self._inducing):  # in place, compiled
                        return sor
                except np.linalg.LinAlgError:
                    self._sor = None  # partly overwritten
                    raise
            cf = self._cf
            x, y = self._xy()
            if self._x_terms is None or self._x_terms[0] is not x or \
                    self._x_terms[1] is not cf.kernel:
                self._x_terms = (x, cf.kernel, cf.kernel.training_terms(
                    x, np.zeros((self._gp.ng, x.shape[0]))))
            self._sor = SoRPosterior.fit(cf.kernel, cf.mean, cf.noise, x, y,
                                         self._inducing, jitter=self._approx.jitter,
                                         min_variance=self._min_variance(),
                                         x_terms=self._x_terms[2],
                                         variance=self._approx.variance)
        return self._sor

    def redistribute_inducing_points(self, features_or_z: np.ndarray, *,
                                     space: Literal["auto", "z", "features"] = "auto") -> None:
        """Place the inducing points along the trajectory ``features_or_z: (N, nz | nf)``.

        ``space="auto"`` reads a width of ``nz`` as stage inputs ``z`` (passed through the
        feature selector) and ``nf`` as features; with ``nz == nf`` it means ``z``.
        Refactors the subset-of-regressors system now. Needs ``approximation``.
        """
        if self._approx is None:
            raise UnsupportedGPModelError("redistribute_inducing_points needs "
                                          "approximation=SubsetOfRegressors(...)")
        if space not in ("auto", "z", "features"):
            raise ValueError(f"space: expected 'auto', 'z' or 'features', got {space!r}")
        arr = np.asarray(features_or_z, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] == 0:
            raise ResidualShapeError(f"trajectory: expected shape (N, nz) or (N, nf), got "
                                     f"{arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise NonFiniteError("trajectory: expected finite values, got NaN or Inf")
        nz = self._selector.nz if self._selector is not None else self._input_dim
        nf = self._selector.nf if self._selector is not None else self._nf
        if space == "auto":
            space = "z" if (self._selector is not None and arr.shape[1] == nz) else "features"
        if space == "z":
            if nz is not None and arr.shape[1] != nz:
                raise ResidualShapeError(f"trajectory z: expected shape (N, {nz}), got "
                                         f"{arr.shape}")
            arr = self._features(arr)
        self._refresh(arr.shape[1])
        nf = self._nf if self._nf is not None else nf
        if nf is not None and arr.shape[1] != nf:
            raise ResidualShapeError(f"trajectory features: expected shape (N, {nf}), got "
                                     f"{arr.shape}")
        self._inducing = trajectory_points(np.ascontiguousarray(arr), self._approx.num_inducing)
        with self._threads:
            self._current_sor(arr)

    def on_new_sampling_time(self) -> None:
        """Hook for the controller, called once at the start of every sampling time.

        With :class:`SubsetOfRegressors` (and ``redistribute=True``) this moves the
        inducing points along the features of the last evaluated trajectory (the one
        predicted at the previous sampling time). Otherwise it does nothing.
        """
        if self._approx is not None and self._approx.redistribute \
                and self._last_z is not None:
            self.redistribute_inducing_points(self._features(self._last_z), space="features")

    # --- data -----------------------------------------------------------------------------

    def record_datapoint(self, z: np.ndarray, x_next: np.ndarray, f_xu: np.ndarray,
                         B_d: np.ndarray) -> np.ndarray:  # noqa: N803
        """Targets ``y = B_d^+ (x_next - f_xu)`` of Eq. (2), passed on to :meth:`process`.

        ``z: (nz,)`` or ``(n, nz)``; ``x_next``, ``f_xu``: ``(nx,)`` or ``(n, nx)``;
        ``B_d: (nx, ng)``. Returns the targets ``(n, ng)``.
        """
        y = np.atleast_2d(residual_targets(x_next, f_xu, B_d))
        self.process(z, y)
        return y

    def process(self, z: np.ndarray, y: np.ndarray) -> None:
        """Hand the pairs ``(z (n, nz) or (nz,), y (n, ng) or (ng,))`` to the data strategies."""
        nz, ng = self.input_dim, self._gp.ng
        if type(z) is np.ndarray and type(y) is np.ndarray and z.dtype is _F64 and \
                y.dtype is _F64 and z.shape == (nz,) and y.shape == (ng,) and \
                math.isfinite(z.dot(z) + y.dot(y)):  # one finite pair: as below, shorter
            feats = np.ascontiguousarray(self._features(z.reshape(1, nz)))
            self._process(feats, y.reshape(1, ng))
            return
        zz = np.asarray(z, dtype=np.float64)
        yy = np.asarray(y, dtype=np.float64)
        zz = zz[None, :] if zz.ndim == 1 else zz
        yy = yy[None, :] if yy.ndim == 1 else yy
        zz = as_batch(zz, self.input_dim, name="process: z")
        yy = as_batch(yy, self._gp.ng, name="process: y")
        if zz.shape[0] != yy.shape[0]:
            raise ResidualShapeError(f"process: expected as many targets as inputs, got "
                                     f"{yy.shape[0]} and {zz.shape[0]}")
        self._process(np.ascontiguousarray(self._features(zz)), yy)

    def _process(self, feats: np.ndarray, yy: np.ndarray) -> None:
        if self._threads.settled():  # the limit would change nothing
            for s in self._strategies:
                s.process(feats, yy, self._editor)
            return
        with self._threads:
            for s in self._strategies:
                s.process(feats, yy, self._editor)

    # --- training-set edits (through _Editor) ---------------------------------------------

    def _edit(self, op: str, index: int | None, feats: np.ndarray | None,
              targets: np.ndarray | None) -> None:
        nf = None if feats is None else feats.shape[0]
        self._refresh(nf)
        if self._nf is not None and feats is not None and feats.shape[0] != self._nf:
            raise ResidualShapeError(f"training point: expected {self._nf} features, got "
                                     f"{feats.shape[0]}")
        if self._x is None:
            try:
                if self._gp.shared_train_data() is None:
                    self._x, self._y = self._xy()
            except Unsupported as err:
                raise UnsupportedGPModelError(f"online learning needs training inputs shared "
                                              f"by all outputs: {err}") from None
        x, y = self._x, self._y
        n = x.shape[0]
        if index is not None and not 0 <= index < n:
            raise IndexError(f"training point index: expected a value in [0, {n}), got {index}")
        post = self._exact
        if post is not None and post.n == n and post.x.shape == x.shape:
            # the posterior keeps the points in the same order: copies of its buffers
            # after the change are the new arrays (no delete / concatenate)
            _edit_posterior(post, op, index, feats, targets)
            x, y = post.x.copy(), post.y.copy()
        else:
            if op == "append":
                x, y = np.concatenate([x, feats[None]]), np.concatenate([y, targets[None]])
            elif op == "remove":
                x, y = np.delete(x, index, axis=0), np.delete(y, index, axis=0)
            else:
                x = np.concatenate([np.delete(x, index, axis=0), feats[None]])
                y = np.concatenate([np.delete(y, index, axis=0), targets[None]])
            if post is not None:
                _edit_posterior(post, op, index, feats, targets)
        self._sor = None
        self._x, self._y = x, y
        if n != x.shape[0] or not self._gp.write_train_data(x, y):
            # new tensors (the first change, or a new size); otherwise the last ones, in
            # place (fingerprint and watch stay valid)
            self._gp.set_train_data(x, y)
            self._fingerprint = self._gp.data_fingerprint()
            self._watch = self._gp.data_watch()
        if self._path is None or (self._path == "fast" and self._exact is None
                                  and self._approx is None):
            self._rebuild()


@dataclass(frozen=True)
class _FastEvaluation(ResidualEvaluation):
    """A fast-path result: ``value``, ``jacobian``, ``covariance`` are consecutive views of
    one float64 buffer ``value.base`` (:meth:`~l4acados.models.gp._predict.Plan.run`)."""


_F64 = np.dtype(np.float64)


class _QuickCall:
    """:meth:`GPyTorchResidualModel.evaluate` of an exact GP at stage inputs of one shape
    ``(N, nz)``, for a z already float64 and C-contiguous: the compiled whole prediction
    (``Plan.fused``) on the plan's buffers with no other per-call work than

    - the state test: the same exact posterior, its terms those of the plan (or new values
      on the same buffers, :meth:`~l4acados.models.gp._predict.Plan.adopt`), training
      tensors unchanged (``GPyTorchGP.data_unchanged``, against the model's last
      fingerprint), hyperparameters unchanged (their bytes, as ``_fresh``); the last two
      only with ``watch_changes``;
    - the thread limit only where it changes a number (``ThreadLimit.settled``);
    - the finiteness of ``z`` and of the outputs, tested by the compiled call itself
      (its return value), and
    - a copy of each output asked for, from views of the output buffer made once, in a
      :class:`ResidualEvaluation`.

    ``z`` is copied into the call's own input buffer, so that the compiled function is
    called with arguments made once per flags (ctypes objects, no conversion and no
    ``__array_interface__`` per call).

    ``__call__`` returns ``None`` where any of this does not hold: the caller then takes
    the full way (input check, change detection, its errors)."""

    __slots__ = ("model", "post", "plan", "fused", "entries", "views", "zbuf")

    def __init__(self, model: GPyTorchResidualModel, post: ExactPosterior, plan: Any):
        self.model, self.post, self.plan = model, post, plan
        # the compiled prediction without argument types: called with ctypes objects
        self.fused = ctypes.CFUNCTYPE(ctypes.c_int)(
            ctypes.cast(plan.fused, ctypes.c_void_p).value)
        self.fused.argtypes = None
        #: per flags: (its arguments as ctypes objects, the arrays they point to) or None
        self.entries: dict[tuple[bool, bool], tuple | None] = {}
        ng, N, nz = post.mean.shape[0], plan.N, plan.imap.nz
        self.zbuf = np.empty((N, nz))  # the stage inputs, copied in for the call
        nv, nj, ob = N * ng, N * ng * nz, plan.obuf
        #: value (N, ng), Jacobian (N, ng, nz), covariance (N, ng, ng): views of the
        #: plan's output buffer (as ``Plan._outputs`` lays it out)
        self.views = (ob[:nv].reshape(N, ng), ob[nv:nv + nj].reshape(N, ng, nz),
                      ob[nv + nj:].reshape(N, ng, ng))

    @classmethod
    def make(cls, model: GPyTorchResidualModel, shape: tuple[int, int]) -> _QuickCall | None:
        """For the state the model's last (full) call left, or ``None`` where it is not an
        exact GP on the compiled whole prediction."""
        post = model._exact
        if model._path != "fast" or model._approx is not None or post is None or \
                post.n == 0 or model._watch is None:
            return None
        plan = post._plans.get(shape[0])
        if plan is None or plan.fused is None or plan.imap is not model._imap or \
                plan.terms is not post._terms() or plan.imap.nz != shape[1]:
            return None
        return cls(model, post, plan)

    def _entry(self, jacobian: bool, covariance: bool) -> tuple | None:
        """The compiled call's arguments for these flags as ctypes objects (those of
        ``Plan.fused_entry``, the arrays they point to kept with them; :attr:`zbuf` for
        ``z``), or ``None``."""
        m, post = self.model, self.post
        entry = self.plan.fused_entry(jacobian, covariance, post.min_variance,
                                      post.noise if m._include_noise else None)
        if entry is None:
            return None
        (a, f), keep = entry
        vp = ctypes.c_void_p
        return (vp(a), vp(f), vp(self.zbuf.ctypes.data)), keep, self.zbuf

    def __call__(self, z: np.ndarray, jacobian: bool, covariance: bool
                 ) -> ResidualEvaluation | None:
        m, post, plan = self.model, self.post, self.plan
        if m._exact is not post or m._path != "fast" or not plan.adopt(post._terms()) or (
                m._watch_changes and (not m._gp.data_unchanged(m._watch)
                                      or not m._gp.parameters_equal(m._params))):
            return None
        entry = self.entries.get((jacobian, covariance), False)
        if entry is False:
            entry = self.entries[(bool(jacobian), bool(covariance))] = self._entry(
                bool(jacobian), bool(covariance))
        if entry is None:
            return None
        self.zbuf[...] = z  # (the shape of this call's key, float64)
        (a, f, zp), threads = entry[0], m._threads
        if threads.settled():
            bad = self.fused(a, f, zp)
        else:
            with threads:
                bad = self.fused(a, f, zp)
        if bad:
            return None  # the full way finds what is not finite and says where
        value, jac, cov = self.views
        return ResidualEvaluation(value.copy(), jac.copy() if jacobian else None,
                                  cov.copy() if covariance else None)


class _Editor(TrainingSetEditor):
    """The model's training set as the data strategies see it."""

    def __init__(self, model: GPyTorchResidualModel):
        self._model = model

    @property
    def size(self) -> int:
        m = self._model
        m._refresh(m._nf)
        return 0 if m._x is None else m._x.shape[0]

    def append(self, features: np.ndarray, targets: np.ndarray) -> None:
        self._model._edit("append", None, _row(features, "features"), _row(targets, "targets"))

    def remove(self, index: int) -> None:
        self._model._edit("remove", _index(index), None, None)

    def replace(self, index: int, features: np.ndarray, targets: np.ndarray) -> None:
        self._model._edit("replace", _index(index), _row(features, "features"),
                          _row(targets, "targets"))


def _edit_posterior(post: ExactPosterior, op: str, index: int | None,
                    feats: np.ndarray | None, targets: np.ndarray | None) -> None:
    """The training-set edit ``op`` (``"append"``, ``"remove"``, ``"replace"``) on the
    exact posterior's factors, in place."""
    if op == "append":
        post.append(feats, targets)
    elif op == "remove":
        post.remove(index)
    else:
        post.replace(index, feats, targets)


def _row(a: np.ndarray, what: str) -> np.ndarray:
    """A data point's ``features`` or ``targets`` as a flat float64 row, finite (a NaN in
    the training set spoils every later prediction)."""
    if a is None or np.iscomplexobj(a):
        raise TypeError(f"training set {what}: expected real numbers, got "
                        f"{'None' if a is None else 'complex values'}")
    v = np.ascontiguousarray(a, dtype=np.float64).reshape(-1)
    if not np.isfinite(v).all():
        raise NonFiniteError(f"training set {what}: expected finite values, got {v}")
    return v


def _index(i: Any) -> int:
    if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)):
        raise TypeError(f"training set index: expected an int, got {i!r}")
    return int(i)
