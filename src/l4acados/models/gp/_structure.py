r"""What a user's GPyTorch model looks like, read once and on every change.

:class:`GPyTorchGP` accepts the usual ways of writing ``ng`` independent GPs in GPyTorch:

=============  ===================================================  ==========================
layout         model                                                targets
=============  ===================================================  ==========================
``multitask``  one ``ExactGP`` returning a ``MultitaskMultivariate``  ``(n, ng)``
               ``Normal.from_batch_mvn(...)`` (batch ``[ng]`` mean
               and kernel), ``MultitaskGaussianLikelihood`` rank 0
``batch``      one ``ExactGP`` with batch ``[ng]``, batched           ``(ng, n)``
               ``GaussianLikelihood(batch_shape=[ng])``
``single``     one single-output ``ExactGP``, ``GaussianLikelihood``  ``(n,)``
``list``       ``IndependentModelList`` or a list of single-output   ``(n,)`` each
               ``ExactGP`` (likelihoods: ``LikelihoodList``, list,
               or each model's own)
=============  ===================================================  ==========================

It provides the training data as float64 numpy ``X: (n, nf)``, ``Y: (n, ng)`` (when all
outputs share their training inputs), the closed-form description of mean, kernel and
noise when they are covered (:class:`ClosedForm`, else :class:`Unsupported` with the
reason), a cheap change fingerprint, and GPyTorch's own posterior with an autograd mean
Jacobian (the generic path).

**Change detection.** Hyperparameter *values* are compared at every call (cheap: a few
``torch.equal`` on the cached parameter list). The list itself (which parameters the
modules hold) is walked again only when some module in the process registered a
parameter or a submodule since the last walk (assignment, ``register_parameter``,
``add_module``), seen through torch's global registration hooks, which count them: a walk
over the module tree at every call costs more than the rest of the check, and most with a
cold cache, as between the solver's calls. Deleting a parameter or submodule
(``del module.name``) is not counted: call ``reset_cache()`` of the residual model then.

The closed form is trusted only after a probe: the prior mean and covariance (and the
likelihood noise) that GPyTorch's ``forward`` gives at a few points must equal the ones
computed from the extracted hyperparameters; a ``forward`` that does anything else
(warped inputs, extra kernels) then falls back to the generic path.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import gpytorch
import numpy as np
import torch
from gpytorch.kernels import MaternKernel, RBFKernel, ScaleKernel
from gpytorch.likelihoods import (
    GaussianLikelihood,
    LikelihoodList,
    MultitaskGaussianLikelihood,
)
from gpytorch.likelihoods.noise_models import HomoskedasticNoise
from gpytorch.means import ConstantMean, ZeroMean
from gpytorch.models import ExactGP, IndependentModelList

from l4acados.models.gp._kernels import KernelFamily, StationaryKernel

__all__ = ["ClosedForm", "GPyTorchGP", "Unsupported"]

Layout = Literal["multitask", "batch", "single", "list"]

#: registrations of parameters / submodules seen in this process (see module docstring)
_REGISTRATIONS = [0]
_HOOKS: list[Any] = []


def _count_registration(module: Any, name: str, value: Any) -> None:
    _REGISTRATIONS[0] += 1


def _install_registration_hooks() -> None:
    if not _HOOKS:
        from torch.nn.modules import module as torch_module

        _HOOKS.append(torch_module.register_module_parameter_registration_hook(
            _count_registration))
        _HOOKS.append(torch_module.register_module_module_registration_hook(
            _count_registration))


class Unsupported(Exception):  # noqa: N818 (internal signal, never reaches the user as is)
    """The closed-form path does not cover this model; ``str(self)`` says why."""


@dataclass(frozen=True)
class ClosedForm:
    """Constant prior mean ``(ng,)``, kernels, and noise variances ``(ng,)``."""

    mean: np.ndarray
    kernel: StationaryKernel
    noise: np.ndarray


class GPyTorchGP:
    """``ng`` independent GPyTorch GPs (see module docstring for the accepted layouts)."""

    def __init__(self, gp_model: Any, likelihood: Any = None):
        if isinstance(gp_model, IndependentModelList | Sequence) and not isinstance(
                gp_model, ExactGP):
            models = list(gp_model.models if isinstance(gp_model, IndependentModelList)
                          else gp_model)
            if not models:
                raise TypeError("gp_model: expected at least one GP in the model list, got none")
            for i, m in enumerate(models):
                if not isinstance(m, ExactGP):
                    raise TypeError(f"gp_model[{i}]: expected a gpytorch.models.ExactGP, "
                                    f"got {type(m).__name__}")
            if likelihood is None:
                liks = [m.likelihood for m in models]
            elif isinstance(likelihood, LikelihoodList):
                liks = list(likelihood.likelihoods)
            elif isinstance(likelihood, Sequence):
                liks = list(likelihood)
            else:
                raise TypeError("likelihood: expected None, a LikelihoodList or a list of "
                                f"likelihoods for a model list, got {type(likelihood).__name__}")
            if len(liks) != len(models):
                raise ValueError(f"likelihood: expected {len(models)} likelihoods (one per "
                                 f"model), got {len(liks)}")
            self.layout: Layout = "list"
            self.models, self.likelihoods = models, liks
            self.ng = len(models)
            self._roots = [gp_model] if isinstance(gp_model, torch.nn.Module) else list(models)
            self._roots += liks
        elif isinstance(gp_model, ExactGP):
            lik = gp_model.likelihood if likelihood is None else likelihood
            if isinstance(lik, MultitaskGaussianLikelihood):
                self.layout, self.ng = "multitask", int(lik.num_tasks)
            elif isinstance(lik, gpytorch.likelihoods.Likelihood):
                targets = gp_model.train_targets
                batch = _likelihood_batch(lik)
                if batch:
                    self.layout, self.ng = "batch", batch
                elif targets is not None and targets.dim() == 2:  # batched targets (ng, n)
                    self.layout, self.ng = "batch", int(targets.shape[0])
                else:
                    self.layout, self.ng = "single", 1
            else:
                raise TypeError("likelihood: expected a gpytorch likelihood, got "
                                f"{type(lik).__name__}")
            self.models, self.likelihoods = [gp_model], [lik]
            self._roots = [gp_model, lik]
        else:
            raise TypeError("gp_model: expected a gpytorch ExactGP, an IndependentModelList "
                            f"or a list of ExactGPs, got {type(gp_model).__name__}")
        for m in self.models:
            if m.train_inputs is not None and len(m.train_inputs) != 1:
                raise TypeError(f"{type(m).__name__}: expected one training-input tensor, got "
                                f"{len(m.train_inputs)}")
        self.dtype = next((p.dtype for r in self._roots for p in r.parameters()), torch.float64)
        self._walked: tuple[int, list[torch.Tensor]] | None = None
        #: (write_train_data) per model the train_inputs / train_targets objects that
        #: set_train_data installed last
        self._installed: tuple | None = None

    # --- change detection -----------------------------------------------------------------

    def parameters(self) -> list[torch.Tensor]:
        """All parameters of the model and likelihood modules, each once; walked again only
        after a registration somewhere in the process (module docstring)."""
        if self._walked is not None and self._walked[0] == _REGISTRATIONS[0]:
            return self._walked[1]
        _install_registration_hooks()
        generation = _REGISTRATIONS[0]
        params = self._walk()
        self._walked = (generation, params)
        return params

    def forget_parameters(self) -> None:
        """Walk the modules again at the next :meth:`parameters`."""
        self._walked = None

    def _walk(self) -> list[torch.Tensor]:
        """A walk over the modules' own dicts (a third of ``Module.parameters()``)."""
        seen: dict[int, torch.Tensor] = {}
        stack = list(self._roots)
        done: set[int] = set()
        while stack:
            m = stack.pop()
            if id(m) in done:
                continue
            done.add(id(m))
            for p in m._parameters.values():
                if p is not None:
                    seen.setdefault(id(p), p)
            stack.extend(c for c in m._modules.values() if c is not None)
        return list(seen.values())

    def parameter_snapshot(self) -> _Snapshot:
        """The hyperparameter values now (compared by value: ``.data`` writes count)."""
        return _Snapshot(self.parameters())

    def parameters_equal(self, snapshot: _Snapshot | None) -> bool:
        """Whether the hyperparameters still have the values in ``snapshot``."""
        if snapshot is None:
            return False
        return snapshot.matches(self.parameters())

    def data_fingerprint(self) -> tuple:
        """Identity, storage, version counter and shape of every training tensor."""

        def tag(t: torch.Tensor | None) -> tuple | None:
            if t is None:
                return None
            return (id(t), t.data_ptr(), t._version, tuple(t.shape))

        out = []
        for m in self.models:
            inputs = m.train_inputs
            out.append((None if inputs is None else tuple(tag(t) for t in inputs),
                        tag(m.train_targets)))
        return tuple(out)

    def data_watch(self) -> tuple:
        """The training tensors now, for :meth:`data_unchanged`: per model its
        ``train_inputs`` tuple and ``train_targets`` (the objects), and per tensor its
        storage, version counter and shape."""
        models, tensors = [], []
        for m in self.models:
            inputs, targets = m.train_inputs, m.train_targets
            models.append((m, inputs, targets))
            for t in (*(inputs or ()), targets):
                if t is not None:
                    tensors.append((t, t.data_ptr(), t._version, t.shape))
        return tuple(models), tuple(tensors)

    @staticmethod
    def data_unchanged(watch: tuple) -> bool:
        """Whether the training data is still that of ``watch`` (:meth:`data_watch`): the
        same objects, storages, version counters and shapes (then
        :meth:`data_fingerprint` is unchanged too; a new but equal ``train_inputs`` tuple
        counts as a change here)."""
        models, tensors = watch
        for m, inputs, targets in models:
            if m.train_inputs is not inputs or m.train_targets is not targets:
                return False
        for t, ptr, version, shape in tensors:
            if t._version != version or t.data_ptr() != ptr or t.shape != shape:
                return False
        return True

    def reset_gpytorch_caches(self) -> None:
        for m in self.models:
            m.prediction_strategy = None

    def eval(self) -> None:
        for r in self._roots:
            if r.training:
                r.eval()

    # --- training data --------------------------------------------------------------------

    def shared_train_data(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``X: (n, nf)``, ``Y: (n, ng)`` float64, ``None`` without data.

        Raises :class:`Unsupported` if the outputs do not share their training inputs.
        """
        def as_np(t: torch.Tensor) -> np.ndarray:
            return np.array(t.detach().cpu().to(torch.float64).numpy())

        if self.layout == "list":
            if any(m.train_inputs is None for m in self.models):
                if all(m.train_inputs is None for m in self.models):
                    return None
                raise Unsupported("some GPs in the model list have training data, some not")
            xs = [m.train_inputs[0] for m in self.models]
            for j, x in enumerate(xs[1:], 1):
                if x.shape != xs[0].shape or not torch.equal(x, xs[0]):
                    raise Unsupported(f"model {j} has other training inputs than model 0 "
                                      "(the closed-form path needs inputs shared by all outputs)")
            if xs[0].dim() != 2:
                raise Unsupported(f"expected training inputs of shape (n, nf), got "
                                  f"{tuple(xs[0].shape)}")
            y = np.stack([as_np(m.train_targets).reshape(-1) for m in self.models], axis=1)
            return as_np(xs[0]), y
        m = self.models[0]
        if m.train_inputs is None or m.train_targets is None:
            return None
        x, y = m.train_inputs[0], m.train_targets
        if self.layout == "batch" and x.dim() == 3:
            if x.shape[0] != self.ng or not all(torch.equal(x[0], x[j]) for j in range(self.ng)):
                raise Unsupported("the batched GP has other training inputs per output (the "
                                  "closed-form path needs inputs shared by all outputs)")
            x = x[0]
        if x.dim() != 2:
            raise Unsupported(f"expected training inputs of shape (n, nf), got {tuple(x.shape)}")
        yn = as_np(y)
        if self.layout == "batch":
            yn = yn.reshape(self.ng, -1).T
        elif self.layout == "single":
            yn = yn.reshape(-1, 1)
        return as_np(x), np.ascontiguousarray(yn)

    def set_train_data(self, x: np.ndarray, y: np.ndarray) -> None:
        """Write ``X: (n, nf)``, ``Y: (n, ng)`` back into the GPyTorch model(s)."""
        xt = torch.as_tensor(x, dtype=self.dtype)
        yt = torch.as_tensor(y, dtype=self.dtype)
        if self.layout == "list":
            for j, m in enumerate(self.models):
                m.set_train_data(xt, yt[:, j].contiguous(), strict=False)
            self._installed = self._install_views()
            return
        m = self.models[0]
        if self.layout == "multitask":
            m.set_train_data(xt, yt, strict=False)
        elif self.layout == "single":
            m.set_train_data(xt, yt[:, 0].contiguous(), strict=False)
        else:
            old = m.train_inputs
            if old is not None and old[0].dim() == 3:
                xt = xt.expand(self.ng, *xt.shape)
            m.set_train_data(xt, yt.T.contiguous(), strict=False)
        self._installed = self._install_views()

    def write_train_data(self, x: np.ndarray, y: np.ndarray) -> bool:
        """Write ``X: (n, nf)``, ``Y: (n, ng)`` into the training tensors that
        :meth:`set_train_data` installed last, in place, and drop GPyTorch's cached
        prediction state, as its ``set_train_data`` does. Only where the models still hold
        exactly those tensors (CPU, contiguous, not requiring gradients at the install)
        and the shapes are theirs: else ``False`` and nothing written. No new tensors and
        no version-counter change: a fingerprint or watch (:meth:`data_watch`) taken after
        that install stays valid. (The tensors are this object's own since then, not the
        user's.)"""
        inst = self._installed
        if inst is None:
            return False
        models, views = inst
        if not self.data_unchanged((models, ())):  # (the same objects; no tensor test)
            return False
        srcs = []
        for v, j in views:  # j: None for X, a column of Y, -1: Y, -2: Y^T
            src = x if j is None else y if j == -1 else y.T if j == -2 else y[:, j]
            if v.shape != src.shape:
                return False
            srcs.append(src)
        for (v, _), src in zip(views, srcs, strict=True):
            v[...] = src
        for m in self.models:
            if m.prediction_strategy is not None:
                m.prediction_strategy = None
        return True

    def _install_views(self) -> tuple | None:
        """The models' training tensors now (after :meth:`set_train_data`) and numpy views
        of them for :meth:`write_train_data`, ``None`` where a tensor is not a plain
        writable CPU one."""
        models = self.data_watch()[0]
        views = []
        for j, (_m, inputs, targets) in enumerate(models):
            if inputs is None or targets is None:
                return None
            xt = inputs[0][0] if inputs[0].dim() == 3 else inputs[0]
            col = {"multitask": -1, "batch": -2, "single": 0}.get(self.layout, j)
            for t, k in ((xt, None), (targets, col)):
                if t.device.type != "cpu" or t.requires_grad or not t.is_contiguous():
                    return None
                views.append((t.numpy(), k))
        return tuple(models), tuple(views)

    def __getstate__(self) -> dict:
        # the views of write_train_data would be copied apart from the tensors: a copy
        # (pickle, deepcopy) installs its own tensors at its first change
        state = self.__dict__.copy()
        state["_installed"] = None
        return state

    # --- closed form ----------------------------------------------------------------------

    def closed_form(self, nf: int) -> ClosedForm:
        """Mean, kernels and noise as arrays; raises :class:`Unsupported` if not covered."""
        means, kernels, noises = [], [], []
        for m, lik in zip(self.models, self.likelihoods, strict=True):
            k_out = self.ng if self.layout != "list" else 1
            if not hasattr(m, "mean_module") or not hasattr(m, "covar_module"):
                raise Unsupported(f"{type(m).__name__} has no mean_module / covar_module")
            means.append(_constant_mean(m.mean_module, k_out))
            kernels.append(_kernel_params(m.covar_module, k_out, nf))
            noises.append(_noise(lik, k_out))
        families = {k[0] for k in kernels}
        if len(families) != 1:
            raise Unsupported(f"the outputs use different kernel families {sorted(families)}")
        ads = [k[3] for k in kernels]
        if any((a is None) != (ads[0] is None) or (a is not None and not np.array_equal(a, ads[0]))
               for a in ads):
            raise Unsupported("the outputs use different active_dims")
        kernel = StationaryKernel(family=kernels[0][0],
                                  lengthscale=np.concatenate([k[1] for k in kernels]),
                                  outputscale=np.concatenate([k[2] for k in kernels]),
                                  active_dims=ads[0])
        return ClosedForm(np.concatenate(means), kernel, np.concatenate(noises))

    def check_closed_form(self, cf: ClosedForm, x: np.ndarray) -> None:
        """Compare GPyTorch's prior and noise at the probe points ``x: (P, nf)`` with ``cf``."""
        xt = torch.as_tensor(x, dtype=self.dtype)
        try:
            mean_g, cov_g, noise_g = self._prior(xt)
        except Unsupported:
            raise
        except Exception as err:  # a forward the probe cannot read is not the closed form
            raise Unsupported(f"GPyTorch's prior could not be compared ({err!r})") from err
        cov = cf.kernel.gram(x)
        mean = np.repeat(cf.mean[:, None], x.shape[0], axis=1)
        tol = 1e-9 if self.dtype == torch.float64 else 1e-4

        def size(a: np.ndarray) -> float:
            return float(np.max(np.abs(a))) if a.size else 0.0

        # relative to each quantity's own size (an absolute floor let a forward that scales
        # a small prior covariance pass); the noise, read as a difference of variances, to
        # the prior's size too
        for what, ours, theirs, scale in (
                ("prior mean", mean, mean_g, size(mean_g)),
                ("prior covariance", cov, cov_g, size(cov_g)),
                ("likelihood noise", cf.noise, noise_g, max(size(noise_g), size(cov_g)))):
            if ours.shape != theirs.shape or not np.allclose(ours, theirs, rtol=tol,
                                                             atol=tol * scale):
                raise Unsupported(f"GPyTorch's {what} differs from the closed form (the "
                                  "model's forward does more than mean_module and covar_module)")

    def _prior(self, x: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """GPyTorch's prior mean ``(ng, P)``, covariance ``(ng, P, P)``, noise ``(ng,)``."""
        means, covs, noises = [], [], []
        with torch.no_grad(), gpytorch.settings.lazily_evaluate_kernels(False):
            for m, lik in zip(self.models, self.likelihoods, strict=True):
                prior = m.forward(self._model_input(m, x))
                noisy = lik(prior)
                mean = prior.mean.to(torch.float64)
                cov = prior.covariance_matrix.to(torch.float64)
                # (the covariances' diagonals: .variance is clamped at GPyTorch's
                # min_variance, which a small prior variance would read as less noise)
                dvar = (_diagonal(noisy) - _diagonal(prior)).to(torch.float64)
                p = x.shape[0]
                if self.layout == "multitask":
                    g = self.ng
                    if getattr(prior, "_interleaved", True):
                        blocks = cov.reshape(p, g, p, g).permute(1, 3, 0, 2)
                    else:
                        blocks = cov.reshape(g, p, g, p).permute(0, 2, 1, 3)
                    off = blocks.clone()
                    off[range(g), range(g)] = 0.0
                    if torch.any(off != 0):
                        raise Unsupported("the multitask prior couples the outputs")
                    means.append(mean.T)
                    covs.append(blocks[range(g), range(g)])
                    noises.append(dvar.mean(0))
                else:
                    means.append(mean.reshape(-1, p))
                    covs.append(cov.reshape(-1, p, p))
                    noises.append(dvar.reshape(-1, p).mean(1))
        mean = torch.cat(means).detach().numpy()
        cov = torch.cat(covs).detach().numpy()
        noise = torch.cat(noises).detach().numpy()
        n_out = self.ng
        return (np.broadcast_to(mean, (n_out, x.shape[0])), np.broadcast_to(cov, (n_out,) +
                cov.shape[1:]), np.broadcast_to(noise, (n_out,)))

    # --- GPyTorch's own posterior (the generic path) ----------------------------------------

    def posterior(self, feats: np.ndarray, *, jacobian: bool, variance: bool,
                  include_noise: bool, max_cholesky_size: int
                  ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Mean ``(N, ng)``, mean Jacobian ``(N, ng, nf)``, variance ``(N, ng)``, float64;
        for the ``multitask`` layout the variance is the full covariance of the outputs
        at each point, ``(N, ng, ng)`` (a likelihood with ``rank > 0`` or a kernel that
        couples the tasks gives off-diagonal entries; the other layouts are independent
        models).

        Values, variances and GPyTorch's caches come from a pass without autograd: with
        inputs that require grad GPyTorch does not zero the self-distances on the kernel
        diagonal, which costs ~1e-8 for kernels that are not smooth at zero distance
        (Matérn 1/2). The Jacobian comes from a second pass that skips the variances.
        """
        self.eval()
        means, jacs, variances = [], [], []
        with (gpytorch.settings.fast_pred_var(False),
              gpytorch.settings.max_cholesky_size(max_cholesky_size)):
            for m, lik in zip(self.models, self.likelihoods, strict=True):
                with torch.no_grad(), gpytorch.settings.skip_posterior_variances(not variance):
                    out = m(self._model_input(m, torch.tensor(feats, dtype=self.dtype)))
                    means.append(self._columns(out.mean))
                    if variance:
                        dist = lik(out) if include_noise else out
                        variances.append(_task_blocks(dist) if self.layout == "multitask"
                                         else self._columns(dist.variance))
                if jacobian:
                    with torch.enable_grad(), gpytorch.settings.skip_posterior_variances(True):
                        x = torch.tensor(feats, dtype=self.dtype, requires_grad=True)
                        mean = self._columns(m(self._model_input(m, x)).mean)
                        k = mean.shape[1]
                        jacs.append(torch.stack([
                            torch.autograd.grad(mean[:, j].sum(), x, retain_graph=j < k - 1,
                                                allow_unused=True, materialize_grads=True)[0]
                            for j in range(k)], dim=1))

        def cat(parts: list[torch.Tensor]) -> np.ndarray:
            return torch.cat(parts, dim=1).detach().to(torch.float64).numpy()

        return (cat(means), cat(jacs) if jacobian else None,
                cat(variances) if variance else None)  # (multitask: one model, (N, ng, ng))

    def _model_input(self, m: ExactGP, x: torch.Tensor) -> torch.Tensor:
        if self.layout == "batch" and m.train_inputs is not None and m.train_inputs[0].dim() == 3:
            return x.expand(self.ng, *x.shape)
        return x

    def _columns(self, t: torch.Tensor) -> torch.Tensor:
        """A mean or variance as ``(N, outputs of this model)``."""
        if self.layout == "multitask":
            return t
        if self.layout == "batch":
            return t.reshape(self.ng, -1).T
        return t.reshape(-1, 1)


def _diagonal(dist: Any) -> torch.Tensor:
    """The unclamped variances of a distribution, shaped as its mean (``(P, g)`` for a
    ``MultitaskMultivariateNormal``: the diagonals of :func:`_task_blocks`)."""
    if isinstance(dist, gpytorch.distributions.MultitaskMultivariateNormal):
        return _task_blocks(dist).diagonal(dim1=-2, dim2=-1)
    return dist.covariance_matrix.diagonal(dim1=-2, dim2=-1).reshape(dist.mean.shape)


def _task_blocks(dist: Any) -> torch.Tensor:
    """The ``(N, ng, ng)`` covariance of the tasks at each of the ``N`` points of a
    ``MultitaskMultivariateNormal`` (interleaved or not)."""
    n, g = dist.mean.shape[-2], dist.mean.shape[-1]
    cov = dist.covariance_matrix
    if getattr(dist, "_interleaved", True):
        blocks = cov.reshape(n, g, n, g).diagonal(dim1=0, dim2=2)  # (g, g, N)
    else:
        blocks = cov.reshape(g, n, g, n).diagonal(dim1=1, dim2=3)
    return blocks.permute(2, 0, 1).contiguous()


class _Snapshot:
    """Values of a parameter list, compared in about 0.3 µs per parameter.

    CPU tensors are read through numpy views of their memory (``data_ptr`` detects a
    swapped ``.data``, the bytes of the view any in-place change); other tensors are kept
    as copies and compared with ``torch.equal``.
    """

    def __init__(self, params: list[torch.Tensor]):
        self.params = params
        self._ptrs = [p.data_ptr() for p in params]
        self._views: list[np.ndarray] = []
        self._other: list[tuple[torch.Tensor, torch.Tensor]] = []
        for p in params:
            t = p.detach()
            if t.device.type == "cpu" and t.is_contiguous() and t.dtype in _NUMPY_DTYPES:
                self._views.append(t.numpy())
            else:
                self._other.append((p, t.clone()))
        self._bytes = b"".join([v.tobytes() for v in self._views])

    def matches(self, params: list[torch.Tensor]) -> bool:
        if params is not self.params:  # walked again: the same tensors?
            if len(params) != len(self.params) or any(
                    a is not b for a, b in zip(params, self.params, strict=True)):
                return False
            self.params = params
        if [p.data_ptr() for p in params] != self._ptrs:
            return False
        if b"".join([v.tobytes() for v in self._views]) != self._bytes:
            return False
        if self._other:
            with torch.no_grad():
                return all(p.shape == q.shape and torch.equal(p, q) for p, q in self._other)
        return True


_NUMPY_DTYPES = (torch.float64, torch.float32, torch.float16, torch.int64, torch.int32)


# --- extraction helpers ---------------------------------------------------------------------


def _likelihood_batch(lik: Any) -> int:
    noise = getattr(lik, "noise", None)
    if isinstance(noise, torch.Tensor) and noise.dim() >= 2 and noise.shape[0] > 1:
        return int(noise.shape[0])
    return 0


def _per_output(t: torch.Tensor, k: int, what: str) -> np.ndarray:
    """A hyperparameter of batch shape ``()``, ``(1,)`` or ``(k,)`` as ``(k,)`` float64."""
    a = t.detach().cpu().to(torch.float64).numpy().reshape(-1)
    if a.size == 1:
        return np.repeat(a, k)
    if a.size != k:
        raise Unsupported(f"{what}: expected 1 or {k} values, got shape {tuple(t.shape)}")
    return a


def _constant_mean(mean: Any, k: int) -> np.ndarray:
    if type(mean) is ZeroMean:
        return np.zeros(k)
    if type(mean) is ConstantMean:
        return _per_output(mean.constant, k, "ConstantMean.constant")
    raise Unsupported(f"mean {type(mean).__name__} is not ConstantMean or ZeroMean")


def _kernel_params(kernel: Any, k: int, nf: int
                   ) -> tuple[KernelFamily, np.ndarray, np.ndarray, np.ndarray | None]:
    outputscale = np.ones(k)
    active = kernel.active_dims
    if type(kernel) is ScaleKernel:
        # ScaleKernel copies the base kernel's active_dims, selects the inputs itself and
        # calls base_kernel.forward (which does not select again)
        outputscale = _per_output(kernel.outputscale, k, "ScaleKernel.outputscale")
        kernel = kernel.base_kernel
    if type(kernel) is RBFKernel:
        family: KernelFamily = "rbf"
    elif type(kernel) is MaternKernel and float(kernel.nu) in (0.5, 1.5, 2.5):
        family = {0.5: "matern12", 1.5: "matern32", 2.5: "matern52"}[float(kernel.nu)]
    else:
        raise Unsupported(f"kernel {type(kernel).__name__} is not RBFKernel or MaternKernel "
                          "(nu 1/2, 3/2, 5/2), optionally inside a ScaleKernel")
    ad = None
    d = nf
    if active is not None:
        ad = active.detach().cpu().numpy().astype(np.intp)
        if ad.ndim != 1 or np.any(ad < 0) or np.any(ad >= nf):
            raise Unsupported(f"active_dims {ad.tolist()} do not fit nf={nf} features")
        d = ad.size
    ls = kernel.lengthscale.detach().cpu().to(torch.float64).numpy()
    ls = ls.reshape(-1, ls.shape[-1])  # (batch, d or 1)
    if ls.shape[-1] not in (1, d):
        raise Unsupported(f"lengthscale of shape {tuple(kernel.lengthscale.shape)} does not fit "
                          f"{d} kernel inputs")
    if ls.shape[0] not in (1, k):
        raise Unsupported(f"lengthscale batch {ls.shape[0]} does not fit {k} outputs")
    return family, np.broadcast_to(ls, (k, d)).copy(), outputscale, ad


def _noise(lik: Any, k: int) -> np.ndarray:
    if isinstance(lik, MultitaskGaussianLikelihood):
        if lik.rank != 0:
            raise Unsupported("MultitaskGaussianLikelihood with rank > 0 couples the outputs")
        total = np.zeros(k)
        if lik.has_task_noise:
            total = total + _per_output(lik.task_noises, k, "task_noises")
        if lik.has_global_noise:
            total = total + _per_output(lik.noise, k, "noise")
        return total
    if type(lik) is GaussianLikelihood and type(lik.noise_covar) is HomoskedasticNoise:
        return _per_output(lik.noise, k, "GaussianLikelihood.noise")
    raise Unsupported(f"likelihood {type(lik).__name__} is not a homoskedastic "
                      "GaussianLikelihood or a rank-0 MultitaskGaussianLikelihood")
