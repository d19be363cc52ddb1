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
The features go to the device in one transfer and value and Jacobian come back stacked
in one ``(N, ng, 1 + nf)`` tensor; the selection and the chain rule run on the host.

The parameters are used through ``torch.func.functional_call`` as detached tensors, so
no autograd graph over them is built and their ``.grad`` is never touched. When the
module already has the requested ``device`` and ``dtype`` these tensors share storage
with the module, and in-place changes (an optimizer step, ``load_state_dict``) are seen
at once; otherwise they are converted copies made at construction: call
:meth:`PyTorchResidualModel.sync_parameters` after changing the module. Modules with
dropout or batch normalization should be in ``eval()`` mode (``vmap`` refuses random
operations).

Results are float64 numpy whatever the module's dtype (float32 modules compute in
float32, then the result is converted).
"""

from __future__ import annotations

from typing import Literal

import torch
from torch.func import functional_call, jacfwd, jacrev, vmap

from l4acados.errors import ResidualShapeError
from l4acados.models.base import ResidualEvaluation, ResidualModel
from l4acados.models.features import FeatureSelector

__all__ = ["PyTorchFeatureSelector", "PyTorchResidualModel"]

#: The issue's name for the feature selector: the same (framework-neutral, numpy)
#: :class:`~l4acados.models.features.FeatureSelector`, shared with the GPyTorch and JAX
#: models. It has no device: the selection runs on the host before the transfer.
PyTorchFeatureSelector = FeatureSelector

JacobianMode = Literal["auto", "batched", "rev", "fwd"]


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
    """

    def __init__(self, model: torch.nn.Module, *, feature_selector: FeatureSelector | None = None,
                 device: torch.device | str | None = None, dtype: torch.dtype | None = None,
                 jacobian: JacobianMode = "auto", input_dim: int | None = None):
        if not isinstance(model, torch.nn.Module):
            raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
        if feature_selector is not None and not isinstance(feature_selector, FeatureSelector):
            raise TypeError("feature_selector must be a FeatureSelector or None, got "
                            f"{type(feature_selector).__name__}")
        if jacobian not in ("auto", "batched", "rev", "fwd"):
            raise ValueError("jacobian must be 'auto', 'batched', 'rev' or 'fwd', got "
                             f"{jacobian!r}")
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
        self.sync_parameters()

    # --- properties ---------------------------------------------------------------------

    @property
    def module(self) -> torch.nn.Module:
        return self._model

    @property
    def feature_selector(self) -> FeatureSelector | None:
        return self._selector

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def dtype(self) -> torch.dtype:
        return self._dtype

    def sync_parameters(self) -> None:
        """Re-read the module's parameters and buffers (detached, on device and dtype)."""

        def convert(t: torch.Tensor) -> torch.Tensor:
            t = t.detach()
            if t.is_floating_point():
                return t.to(device=self._device, dtype=self._dtype)
            return t.to(device=self._device)

        self._params = {k: convert(v) for k, v in self._model.named_parameters()}
        self._buffers = {k: convert(v) for k, v in self._model.named_buffers()}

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

    def _evaluate(self, z, *, jacobian, covariance):
        if covariance:
            raise TypeError("PyTorchResidualModel has no predictive covariance: a neural "
                            "network gives a point prediction (use a GPyTorchResidualModel)")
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
