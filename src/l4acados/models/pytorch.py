r"""Residual models from PyTorch modules.

A :class:`PyTorchResidualModel` wraps any ``torch.nn.Module`` :math:`\tilde g` that maps
a batch of features ``(N, nf) -> (N, ng)``. With a feature selector :math:`S`
(:class:`~l4acados.models.features.FeatureSelector`) the residual is

.. math:: g(z_k) = \tilde g(S z_k), \qquad
   \frac{\partial g}{\partial z}(z_k) = \frac{\partial \tilde g}{\partial f}(S z_k)\, S,

and without one :math:`S = I`. Shapes (``N`` stages):

- ``z``: ``(N, nz)``, features ``S z``: ``(N, nf)``
- ``value``: ``(N, ng)``, ``jacobian``: ``(N, ng, nz)``; no covariance

One call computes value and Jacobian for all stages together:

- ``"batched"``: one forward pass over the whole batch and ``ng`` backward passes of
  :math:`\sum_k \tilde g_i(f_k)` with ``torch.autograd.grad``; since rows do not interact,
  row ``k`` of the gradient is :math:`\partial \tilde g_i / \partial f (f_k)`. Cheapest for
  ``ng <= nf`` (about 3x faster than ``vmap(jacrev)`` for wide MLPs here);
- ``"rev"`` / ``"fwd"``: ``torch.func`` ``vmap`` over the stages of ``jacrev`` (``ng``
  backward passes per stage) or ``jacfwd`` (``nf`` tangents per stage), with the value as
  the auxiliary output of the same pass.

``"auto"`` picks ``"batched"`` when ``ng <= nf`` and ``"fwd"`` otherwise.

**Compiled path** (``compile="auto"``, the default): the batched value-and-Jacobian
function above, feature selection and chain rule included, is traced once per batch size
``N`` into one graph of ATen operations and compiled with TorchScript
(:mod:`l4acados.models._torch_trace`): ``z (N, nz)`` float64 in, one flat float64 buffer
out, of which value ``(N, ng)`` and Jacobian ``(N, ng, nz)`` are views. The parameters are
inputs of the graph, so in-place changes are seen at the next call without a rebuild;
converted copies (other ``dtype``/``device`` than the module's) are refreshed when a
parameter's version counter or storage changes; :meth:`PyTorchResidualModel.sync_parameters`
re-reads the module and drops the graphs (rebuilt at the next call). A module that cannot be
traced (data-dependent Python control flow, ``.item()``, ...) or whose graph disagrees with
the eager path on the call that built it falls back to the eager path below, with the reason
logged (``compile="trace"`` raises :class:`~l4acados.models._torch_trace.TraceError`
instead; ``compile="eager"`` never traces). A graph whose output has another ``ng`` than
earlier calls raises :class:`~l4acados.errors.ResidualShapeError`.
The features go to the device in one transfer and value and Jacobian come back stacked
in one ``(N, ng, 1 + nf)`` tensor; the selection and the chain rule run on the host.

The parameters are used through ``torch.func.functional_call`` as detached tensors, so
no autograd graph over them is built and their ``.grad`` is never touched. When the
module already has the requested ``device`` and ``dtype`` these tensors share storage
with the module, and in-place changes (an optimizer step, ``load_state_dict``) are seen
at once; otherwise they are converted copies, refreshed at the next call whenever a
parameter's version counter or storage address has changed (a check of a few hundred
nanoseconds per tensor). Replacing a parameter object (``layer.weight = Parameter(...)``)
is not tracked: call :meth:`PyTorchResidualModel.sync_parameters` after that. Modules with
dropout or batch normalization should be in ``eval()`` mode (``vmap`` refuses random
operations).

Results are float64 numpy whatever the module's dtype (float32 modules compute in
float32, then the result is converted).

**Hessians** (``evaluate(..., hessian=True)``, ``hessian (N, ng, nz, nz)``, then
:math:`S^\top \nabla^2_f \tilde g_i\, S`): compiled, per row reverse-over-reverse
``vmap(jacrev(jacrev))`` with value and Jacobian as auxiliary outputs
(:mod:`l4acados.models._torch_hessian`), traced per batch size like the
value-and-Jacobian graph (kept beside it, checked once against the eager path); eager
(``compile="eager"``, or a module whose Hessian cannot be traced: reason logged and kept in
:attr:`PyTorchResidualModel.hessian_fallback_reason`), batch-wide double backward with
``ng (1 + nf)`` autograd passes, which also serves data-dependent control flow. Calls
without a Hessian are unchanged.
"""

from __future__ import annotations

import logging
from typing import Any, Literal

import numpy as np
import torch
from torch.func import functional_call, jacfwd, jacrev, vmap

from l4acados.errors import ResidualShapeError
from l4acados.models._hessian import chain_hessian
from l4acados.models._torch_hessian import trace_value_jacobian_hessian
from l4acados.models._torch_trace import (
    TraceError,
    selection_tensors,
    trace_value_and_jacobian,
)
from l4acados.models.base import ResidualEvaluation, ResidualModel, _PrecheckedEvaluation
from l4acados.models.features import FeatureSelector
from l4acados.models.gp._threads import ThreadLimit

__all__ = ["PyTorchFeatureSelector", "PyTorchResidualModel"]

#: The issue's name for the feature selector: the same (framework-neutral, numpy)
#: :class:`~l4acados.models.features.FeatureSelector`, shared with the GPyTorch and JAX
#: models. It has no device: the selection runs on the host before the transfer.
PyTorchFeatureSelector = FeatureSelector

JacobianMode = Literal["auto", "batched", "rev", "fwd"]
CompileMode = Literal["auto", "trace", "eager"]

logger = logging.getLogger(__name__)


class PyTorchResidualModel(ResidualModel):
    """Residual model from a ``torch.nn.Module`` mapping ``(N, nf) -> (N, ng)``.

    Parameters
    ----------
    model:
        The module; it is called on single feature rows of shape ``(1, nf)`` (under
        ``vmap``) for the Jacobian and on the whole batch ``(N, nf)`` for value-only calls,
        so rows must not interact (no batch statistics).
    feature_selector:
        Map from ``z`` to the module's input, or ``None`` for ``features = z``.
    device, dtype:
        Where and in which precision the module is evaluated; default: those of its
        first floating-point parameter (CPU and ``torch.get_default_dtype()`` if it has
        none). The module itself is not moved.
    jacobian:
        ``"batched"`` (batch-wide reverse mode), ``"rev"`` (``vmap(jacrev)``), ``"fwd"``
        (``vmap(jacfwd)``) or ``"auto"`` (``batched`` if ``ng <= nf``, else ``fwd``;
        decided at the first call).
    input_dim:
        ``nz`` when there is no feature selector (checked on every call); with a selector
        it is the selector's ``nz``.
    compile:
        ``"auto"``: traced value-and-Jacobian graphs (see module docstring), eager when the
        module cannot be traced (reason logged at WARNING); ``"trace"``: the same but a
        module that cannot be traced raises :class:`TraceError`; ``"eager"``: never trace.
    threads:
        Number of torch intra-op threads (and BLAS threads) inside every call, restored
        afterwards; ``None`` (default): the process' setting, untouched. Small networks
        evaluated on a few rows gain nothing from threads and lose much when the cores are
        busy (a small tanh MLP on one row took 48 ms with torch's 2 threads on a loaded
        2-core machine, 0.2 ms with ``threads=1``).
    """

    #: why the Hessian runs eagerly (``None`` while its graphs are in use or not yet tried)
    hessian_fallback_reason: str | None = None

    def __init__(self, model: torch.nn.Module, *, feature_selector: FeatureSelector | None = None,
                 device: torch.device | str | None = None, dtype: torch.dtype | None = None,
                 jacobian: JacobianMode = "auto", input_dim: int | None = None,
                 compile: CompileMode = "auto",  # noqa: A002 (the option's natural name)
                 threads: int | None = None):
        if not isinstance(model, torch.nn.Module):
            raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
        if feature_selector is not None and not isinstance(feature_selector, FeatureSelector):
            raise TypeError("feature_selector must be a FeatureSelector or None, got "
                            f"{type(feature_selector).__name__}")
        if jacobian not in ("auto", "batched", "rev", "fwd"):
            raise ValueError("jacobian must be 'auto', 'batched', 'rev' or 'fwd', got "
                             f"{jacobian!r}")
        if compile not in ("auto", "trace", "eager"):
            raise ValueError(f"compile must be 'auto', 'trace' or 'eager', got {compile!r}")
        if dtype is not None and (not isinstance(dtype, torch.dtype)
                                  or not dtype.is_floating_point):
            raise TypeError(f"dtype must be a floating-point torch.dtype, got {dtype!r}")
        if feature_selector is not None and input_dim not in (None, feature_selector.nz):
            raise ValueError(f"input_dim={input_dim} contradicts the feature selector's "
                             f"nz={feature_selector.nz}")
        ref = next((p for p in model.parameters() if p.is_floating_point()), None)
        self._model = model
        self._selector = feature_selector
        self._device = torch.device(device) if device is not None else (
            ref.device if ref is not None else torch.device("cpu"))
        self._dtype = dtype if dtype is not None else (
            ref.dtype if ref is not None else torch.get_default_dtype())
        self._mode: JacobianMode = jacobian
        self._input_dim = feature_selector.nz if feature_selector is not None else input_dim
        self._output_dim: int | None = None
        self._compile: CompileMode = compile
        self._threads = ThreadLimit(threads)  # validates threads
        #: why the compiled path is off (``None`` while it is on or not yet tried)
        self.compile_fallback_reason: str | None = None
        self._graphs: dict[int, Any] = {}
        self.sync_parameters()

    # --- properties ---------------------------------------------------------------------

    @property
    def module(self) -> torch.nn.Module:
        """The wrapped ``torch.nn.Module``."""
        return self._model

    @property
    def feature_selector(self) -> FeatureSelector | None:
        """The map ``z -> S z`` to the module's input (``None``: the module sees ``z``)."""
        return self._selector

    @property
    def device(self) -> torch.device:
        """The device the module is evaluated on."""
        return self._device

    @property
    def dtype(self) -> torch.dtype:
        """The floating-point type the module is evaluated in."""
        return self._dtype

    @property
    def compiled(self) -> bool:
        """Whether value-and-Jacobian calls run traced graphs (``False`` before the first
        call, with ``compile="eager"`` and after a fallback)."""
        return bool(self._graphs) and self.compile_fallback_reason is None

    def sync_parameters(self) -> None:
        """Re-read the module's parameters and buffers (detached, on device and dtype) and
        drop the traced graphs (rebuilt at the next call)."""

        def convert(t: torch.Tensor) -> torch.Tensor:
            t = t.detach()
            if t.is_floating_point():
                return t.to(device=self._device, dtype=self._dtype)
            return t.to(device=self._device)

        named_p = list(self._model.named_parameters())
        named_b = list(self._model.named_buffers())
        self._params = {k: convert(v) for k, v in named_p}
        self._buffers = {k: convert(v) for k, v in named_b}
        self._originals = [v for _, v in named_p] + [v for _, v in named_b]
        self._names = [k for k, _ in named_p] + [k for k, _ in named_b]
        self._n_params = len(named_p)
        self._tensors = list(self._params.values()) + list(self._buffers.values())
        sel = self._selector
        self._sel_tensors = selection_tensors(None if sel is None else sel.matrix,
                                              None if sel is None else sel.indices,
                                              self._device)
        self._graph_args = self._sel_tensors + self._tensors
        self._stamp = self._parameter_stamp()
        self._graphs = {}

    def _parameter_stamp(self) -> list[tuple[int, int]]:
        """Version counter and storage address of every parameter and buffer: changes with
        any in-place update (optimizer step, ``load_state_dict``) or ``.data`` swap."""
        return [(t._version, t.data_ptr()) for t in self._originals]

    def _refresh_if_changed(self) -> None:
        stamp = self._parameter_stamp()
        if stamp == self._stamp:
            return
        shapes = [t.shape for t in self._tensors]
        graphs = self._graphs
        self.sync_parameters()  # converted copies and detached aliases of the new data
        if [t.shape for t in self._tensors] == shapes:
            self._graphs = graphs  # parameters are graph inputs: the graphs stay valid

    # --- evaluation ---------------------------------------------------------------------

    def _forward(self, features: torch.Tensor) -> torch.Tensor:
        return functional_call(self._model, (self._params, self._buffers), (features,))

    def _row(self, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One feature row ``(nf,) -> (ng,)``, value twice (differentiated and aux)."""
        out = self._forward(f.unsqueeze(0))
        if out.ndim != 2 or out.shape[0] != 1:
            raise ResidualShapeError(f"{type(self._model).__name__}: expected output shape "
                                     f"(N, ng) for input (N, nf), got {tuple(out.shape)} for "
                                     f"input {(1, f.shape[0])}")
        y = out.squeeze(0)
        return y, y

    def _resolve_mode(self, features: torch.Tensor) -> Literal["batched", "rev", "fwd"]:
        if self._mode != "auto":
            return self._mode
        if self._output_dim is None:  # one forward pass on one row, first call only
            self._remember_output_dim(self._checked_value(self._forward(features[:1]), 1).shape[1])
        return "batched" if self._output_dim <= features.shape[1] else "fwd"

    def _batched_jacobian(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Value ``(N, ng)`` and Jacobian ``(N, ng, nf)`` from ``ng`` batch-wide backward
        passes (valid because the rows do not interact)."""
        with torch.enable_grad():
            f = feats.detach().requires_grad_(True)
            y = self._checked_value(self._forward(f), feats.shape[0])
            ng = y.shape[1]
            rows = [torch.autograd.grad(y[:, i].sum(), f, retain_graph=i < ng - 1)[0]
                    for i in range(ng)]
        return y.detach(), torch.stack(rows, dim=1)

    def _checked_value(self, out: torch.Tensor, n: int) -> torch.Tensor:
        if out.ndim != 2 or out.shape[0] != n:
            raise ResidualShapeError(f"{type(self._model).__name__}: expected output shape "
                                     f"({n}, ng), got {tuple(out.shape)}")
        return out

    provides_covariance = False  #: a deterministic function: no predictive covariance

    @property
    def threads(self) -> int | None:
        """Threads inside each call (``None``: the process' setting)."""
        return self._threads.n

    def _evaluate(self, z, *, jacobian, covariance):
        if self._threads.n is None:
            return self._evaluate_here(z, jacobian=jacobian, covariance=covariance)
        with self._threads:
            return self._evaluate_here(z, jacobian=jacobian, covariance=covariance)

    def _evaluate_here(self, z, *, jacobian, covariance):
        if covariance:
            raise TypeError("PyTorchResidualModel has no predictive covariance: a neural "
                            "network gives a point prediction (use a GPyTorchResidualModel)")
        self._refresh_if_changed()
        if jacobian and self._compile != "eager" and self.compile_fallback_reason is None:
            graph = self._graphs.get(z.shape[0])
            if graph is None:
                graph = self._build_graph(z)
            if graph is not None:
                return self._run_graph(graph, z)
        feats_np = self._selector.select(z) if self._selector is not None else z
        # the one host -> device transfer (dtype converted in the same copy)
        feats = torch.from_numpy(feats_np).to(device=self._device, dtype=self._dtype)
        n = feats.shape[0]
        with torch.no_grad():  # the torch.func transforms still differentiate the rows
            if not jacobian:
                value = self._checked_value(self._forward(feats), n)
                out = value.to(device="cpu", dtype=torch.float64).numpy()
                self._remember_output_dim(out.shape[1])
                return ResidualEvaluation(out)
            mode = self._resolve_mode(feats)
            if mode == "batched":
                value, jac = self._batched_jacobian(feats)
            else:
                transform = jacrev if mode == "rev" else jacfwd
                jac, value = vmap(transform(self._row, has_aux=True))(feats)
            stacked = torch.cat([value.unsqueeze(2), jac], dim=2)  # (N, ng, 1 + nf)
            # the one device -> host transfer
            out = stacked.to(device="cpu", dtype=torch.float64).numpy()
        self._remember_output_dim(out.shape[1])
        value_np, jac_f = out[:, :, 0], out[:, :, 1:]
        jac_z = self._selector.chain(jac_f) if self._selector is not None else jac_f
        return ResidualEvaluation(value_np, jac_z)

    def _remember_output_dim(self, ng: int) -> None:
        # set once: later calls are checked against it by ResidualModel.evaluate
        if self._output_dim is None:
            self._output_dim = int(ng)

    # --- compiled path --------------------------------------------------------------------

    def _run_graph(self, graph: Any, z: np.ndarray) -> ResidualEvaluation:
        n = z.shape[0]
        zt = torch.from_numpy(z)  # no copy; the graph converts to the module's dtype
        if self._device.type != "cpu":
            flat = graph(zt.to(self._device), *self._graph_args).cpu()
        else:
            flat = graph(zt, *self._graph_args)
        out = flat.numpy()
        ng = self._output_dim
        if out.shape[0] != n * ng * (1 + z.shape[1]):  # e.g. a stateful module
            raise ResidualShapeError(f"{type(self._model).__name__}: compiled graph for N={n} "
                                     f"returned {out.shape[0]} numbers, expected "
                                     f"{n * ng * (1 + z.shape[1])} (N ng (1 + nz), ng={ng})")
        k = n * ng
        value, jac = out[:k].reshape(n, ng), out[k:].reshape(n, ng, z.shape[1])
        if np.isfinite(out).all():  # one pass; shapes and dtype hold by construction
            return _PrecheckedEvaluation(value, jac)
        return ResidualEvaluation(value, jac)  # ResidualModel.evaluate says where

    def _build_graph(self, z: np.ndarray) -> Any:
        """Trace the graph for batch size ``N = len(z)``, check it against the eager path
        on ``z`` and remember it; ``None`` (after logging why) when the eager path must
        serve this model from now on."""
        n, nz = z.shape
        feats = torch.from_numpy(self._selector.select(z) if self._selector is not None else z)
        mode = self._resolve_mode(feats.to(device=self._device, dtype=self._dtype))
        try:
            graph = trace_value_and_jacobian(
                self._model, self._names, self._n_params, self._graph_args, n=n, nz=nz,
                n_sel=len(self._sel_tensors), forward_mode=mode == "fwd",
                device=self._device, dtype=self._dtype)
            ref = self._eager(z)
            if self._output_dim is None:
                self._remember_output_dim(ref.value.shape[1])
            if ref.value.shape[1] != self._output_dim:
                raise ResidualShapeError(
                    f"{type(self._model).__name__}: expected {self._output_dim} outputs "
                    f"(as in earlier calls), got {ref.value.shape[1]} for N={n}")
            got = self._run_graph(graph, z)
            self._check_against_eager(got, ref)
        except TraceError as exc:
            return self._fall_back(str(exc))
        self._graphs[n] = graph
        return graph

    def _check_against_eager(self, got: ResidualEvaluation, ref: ResidualEvaluation) -> None:
        """The graph must reproduce the eager path on the call that built it (up to the
        rounding of the module's dtype), else it does not represent the module."""
        eps = float(torch.finfo(self._dtype).eps)
        for what, a, b in (("value", got.value, ref.value), ("jacobian", got.jacobian,
                                                            ref.jacobian)):
            scale = float(np.max(np.abs(b[np.isfinite(b)]), initial=0.0))
            tol = 64 * eps * (1.0 + scale)
            if a.shape != b.shape or not np.allclose(a, b, rtol=0.0, atol=tol,
                                                     equal_nan=True):
                diff = (float(np.max(np.abs(a - b))) if a.shape == b.shape
                        else f"shape {a.shape} vs {b.shape}")
                raise TraceError(f"the traced graph of {type(self._model).__name__} disagrees "
                                 f"with the eager path ({what}: max |difference| {diff}, "
                                 f"tolerance {tol:.2g}): the module is random, stateful or "
                                 f"not traceable")

    def _fall_back(self, reason: str) -> None:
        if self._compile == "trace":
            raise TraceError(reason)
        self.compile_fallback_reason = reason
        self._graphs = {}
        logger.warning("PyTorchResidualModel: using the eager path for %s (%s)",
                       type(self._model).__name__, reason)
        return None

    def _eager(self, z: np.ndarray) -> ResidualEvaluation:
        mode, self._compile = self._compile, "eager"
        try:
            return self._evaluate(z, jacobian=True, covariance=False)
        finally:
            self._compile = mode

    # --- Hessian (module docstring; graphs live in self._graphs under ("hessian", N)) ---

    def _evaluate_hessian(self, z, *, jacobian, covariance):
        if self._threads.n is None:
            return self._hessian_here(z, jacobian=jacobian, covariance=covariance)
        with self._threads:
            return self._hessian_here(z, jacobian=jacobian, covariance=covariance)

    def _hessian_here(self, z, *, jacobian, covariance):
        if covariance:
            raise TypeError("PyTorchResidualModel has no predictive covariance: a neural "
                            "network gives a point prediction (use a GPyTorchResidualModel)")
        self._refresh_if_changed()
        if self._compile != "eager" and self.hessian_fallback_reason is None:
            graph = self._graphs.get(("hessian", z.shape[0]))
            if graph is None:
                graph = self._build_hessian_graph(z)
            if graph is not None:
                return self._run_hessian_graph(graph, z)
        return self._eager_hessian(z)

    def _eager_hessian(self, z: np.ndarray) -> ResidualEvaluation:
        feats_np = self._selector.select(z) if self._selector is not None else z
        feats = torch.from_numpy(feats_np).to(device=self._device, dtype=self._dtype)
        value, jac, hess = self._batched_hessian(feats)
        value, jac_f, hess_f = (t.to(device="cpu", dtype=torch.float64).numpy()
                                for t in (value, jac, hess))
        self._remember_output_dim(value.shape[1])
        sel = self._selector
        jac_z = sel.chain(jac_f) if sel is not None else jac_f
        return ResidualEvaluation(value, jac_z, None, chain_hessian(sel, hess_f))

    def _batched_hessian(self, feats: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Value ``(N, ng)``, Jacobian ``(N, ng, nf)`` and Hessian ``(N, ng, nf, nf)`` by
        batch-wide double backward (``ng (1 + nf)`` passes; rows do not interact). Unlike
        ``vmap`` this also serves modules with data-dependent Python control flow."""
        n, nf = feats.shape
        with torch.enable_grad():
            f = feats.detach().requires_grad_(True)
            y = self._checked_value(self._forward(f), n)
            ng = y.shape[1]
            jac = torch.zeros((n, ng, nf), dtype=f.dtype, device=f.device)
            hess = torch.zeros((n, ng, nf, nf), dtype=f.dtype, device=f.device)
            for i in range(ng):
                (g,) = torch.autograd.grad(y[:, i].sum(), f, retain_graph=True,
                                           create_graph=True, allow_unused=True)
                if g is None:
                    continue
                jac[:, i] = g.detach()
                if not g.requires_grad:  # affine in f: zero Hessian
                    continue
                for p in range(nf):
                    (h,) = torch.autograd.grad(g[:, p].sum(), f, retain_graph=True,
                                               allow_unused=True)
                    if h is not None:
                        hess[:, i, p] = h
        return y.detach(), jac, hess

    def _run_hessian_graph(self, graph: Any, z: np.ndarray) -> ResidualEvaluation:
        n, nz = z.shape
        zt = torch.from_numpy(z)
        flat = graph(zt.to(self._device), *self._graph_args).cpu()
        out = flat.numpy()
        ng = self._output_dim
        if out.shape[0] != n * ng * (1 + nz + nz * nz):
            raise ResidualShapeError(f"{type(self._model).__name__}: compiled Hessian graph "
                                     f"for N={n} returned {out.shape[0]} numbers, expected "
                                     f"{n * ng * (1 + nz + nz * nz)} (ng={ng})")
        k, kj = n * ng, n * ng * (1 + nz)
        return ResidualEvaluation(out[:k].reshape(n, ng), out[k:kj].reshape(n, ng, nz),
                                  None, out[kj:].reshape(n, ng, nz, nz))

    def _build_hessian_graph(self, z: np.ndarray) -> Any:
        """Trace, check against the eager path on ``z`` and remember the Hessian graph for
        ``N = len(z)``; ``None`` (reason logged) when the Hessian stays eager."""
        n, nz = z.shape
        try:
            ref = self._eager_hessian(z)
            graph = trace_value_jacobian_hessian(
                self._model, self._names, self._n_params, self._graph_args, n=n, nz=nz,
                n_sel=len(self._sel_tensors), device=self._device, dtype=self._dtype)
            got = self._run_hessian_graph(graph, z)
            eps = float(torch.finfo(self._dtype).eps)
            for what, a, b in (("value", got.value, ref.value),
                               ("jacobian", got.jacobian, ref.jacobian),
                               ("hessian", got.hessian, ref.hessian)):
                tol = 64 * eps * (1.0 + float(np.max(np.abs(b), initial=0.0)))
                if not np.allclose(a, b, rtol=0.0, atol=tol, equal_nan=True):
                    raise TraceError(f"the traced Hessian graph disagrees with the eager "
                                     f"path ({what}: max |difference| "
                                     f"{float(np.max(np.abs(a - b))):.3g}, tolerance {tol:.2g})")
        except TraceError as exc:
            if self._compile == "trace":
                raise
            self.hessian_fallback_reason = str(exc)
            logger.warning("PyTorchResidualModel: eager Hessian for %s (%s)",
                           type(self._model).__name__, exc)
            return None
        self._graphs[("hessian", n)] = graph
        return graph
