r"""Residual models from JAX functions.

A :class:`JAXResidualModel` wraps a JAX-traceable function of ONE feature vector,
``fun(f) -> y`` with ``f: (nf,)`` and ``y: (ng,)``; batching over the stages is done
here with ``jax.vmap`` (a function written for batches ``(N, nf) -> (N, ng)`` is not
accepted: write it for one row). With a feature selector :math:`S`
(:class:`~l4acados.models.features.FeatureSelector`)

.. math:: g(z_k) = \tilde g(S z_k), \qquad
   \frac{\partial g}{\partial z}(z_k) = \frac{\partial \tilde g}{\partial f}(S z_k)\, S,

and without one :math:`S = I`. Shapes (``N`` stages):

- ``z``: ``(N, nz)``, features ``S z``: ``(N, nf)``
- ``value``: ``(N, ng)``, ``jacobian``: ``(N, ng, nz)``; no covariance

Value and Jacobian come from one jitted ``vmap(jacrev(fun, has_aux=True))`` (or
``jacfwd``; ``"auto"`` picks reverse mode when ``ng <= nf``), stacked on the device into
one ``(N, ng, 1 + nf)`` array so that a single transfer brings them back. ``jax.jit``
compiles once per batch shape ``(N, nf)``, i.e. once for a fixed horizon.

``evaluate(..., hessian=True)`` runs a second jitted function, ``vmap`` of value,
``jacrev`` and ``jax.hessian`` (forward-over-reverse) of ``fun``, and maps the feature
Hessian back by :math:`\nabla^2_z g_i = S^\top \nabla^2_f \tilde g_i\, S`
(``hessian (N, ng, nz, nz)``); it is compiled at the first such call, so calls without
a Hessian are unchanged.

Constructing a model calls ``jax.config.update("jax_enable_x64", True)``: this is a
global JAX setting, and from then on JAX creates float64 arrays by default in the whole
process. A ``fun`` that casts to float32 internally still computes in float32; the result
is converted to float64.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from l4acados.errors import ResidualShapeError
from l4acados.models._hessian import chain_hessian
from l4acados.models.base import ResidualEvaluation, ResidualModel
from l4acados.models.features import FeatureSelector

__all__ = ["JAXResidualModel"]

JacobianMode = Literal["auto", "rev", "fwd"]


class JAXResidualModel(ResidualModel):
    """Residual model from a JAX function of one feature vector ``(nf,) -> (ng,)``.

    Parameters
    ----------
    fun:
        JAX-traceable function of a single feature vector; closes over its parameters.
    feature_selector:
        Map from ``z`` to ``fun``'s input, or ``None`` for ``features = z``.
    jacobian:
        ``"rev"`` (``jax.jacrev``), ``"fwd"`` (``jax.jacfwd``) or ``"auto"`` (``rev`` if
        ``ng <= nf``, decided from ``jax.eval_shape`` at the first call).
    input_dim:
        ``nz`` when there is no feature selector (checked on every call); with a selector
        it is the selector's ``nz``.
    output_dim:
        ``ng`` if known; otherwise taken from the first call.
    """

    def __init__(self, fun: Callable[[Any], Any], *,
                 feature_selector: FeatureSelector | None = None,
                 jacobian: JacobianMode = "auto", input_dim: int | None = None,
                 output_dim: int | None = None):
        if not callable(fun):
            raise TypeError(f"fun must be callable, got {type(fun).__name__}")
        if feature_selector is not None and not isinstance(feature_selector, FeatureSelector):
            raise TypeError("feature_selector must be a FeatureSelector or None, got "
                            f"{type(feature_selector).__name__}")
        if jacobian not in ("auto", "rev", "fwd"):
            raise ValueError(f"jacobian must be 'auto', 'rev' or 'fwd', got {jacobian!r}")
        if feature_selector is not None and input_dim not in (None, feature_selector.nz):
            raise ValueError(f"input_dim={input_dim} contradicts the feature selector's "
                             f"nz={feature_selector.nz}")
        jax.config.update("jax_enable_x64", True)  # global: see the module docstring
        self._fun = fun
        self._selector = feature_selector
        self._mode: JacobianMode = jacobian
        self._input_dim = feature_selector.nz if feature_selector is not None else input_dim
        self._output_dim = output_dim
        self._value_fn = jax.jit(jax.vmap(fun))
        self._jac_fns: dict[str, Callable[[Any], Any]] = {}
        self._hess_fn: Callable[[Any], Any] | None = None
        self._ng_for_nf: dict[int, int] = {}

    @property
    def feature_selector(self) -> FeatureSelector | None:
        """The map ``z -> S z`` to ``fun``'s input (``None``: ``fun`` sees ``z``)."""
        return self._selector

    def _check_signature(self, nf: int) -> int:
        """``ng`` from the traced output shape of ``fun`` on ``(nf,)`` (no computation)."""
        if nf in self._ng_for_nf:
            return self._ng_for_nf[nf]
        out = jax.eval_shape(self._fun, jax.ShapeDtypeStruct((nf,), jnp.float64))
        shape = getattr(out, "shape", None)
        if shape is None or len(shape) != 1:
            raise ResidualShapeError(f"fun: expected to map one feature vector ({nf},) to "
                                     f"(ng,), got output shape {shape}")
        if self._output_dim is None:
            self._output_dim = int(shape[0])
        self._ng_for_nf[nf] = int(shape[0])
        return int(shape[0])

    def _jac_fn(self, mode: Literal["rev", "fwd"]) -> Callable[[Any], Any]:
        if mode not in self._jac_fns:
            transform = jax.jacrev if mode == "rev" else jax.jacfwd
            row = transform(lambda f: (self._fun(f),) * 2, has_aux=True)

            def batched(feats):
                jac, value = jax.vmap(row)(feats)
                return jnp.concatenate([value[:, :, None], jac], axis=2)  # (N, ng, 1 + nf)

            self._jac_fns[mode] = jax.jit(batched)
        return self._jac_fns[mode]

    provides_covariance = False  #: a deterministic function: no predictive covariance

    def _evaluate(self, z, *, jacobian, covariance):
        if covariance:
            raise TypeError("JAXResidualModel has no predictive covariance: fun gives a "
                            "point prediction")
        feats = self._selector.select(z) if self._selector is not None else z
        n, nf = feats.shape
        ng = self._check_signature(nf)
        if not jacobian:
            return ResidualEvaluation(np.asarray(self._value_fn(feats), dtype=np.float64))
        mode = self._mode if self._mode != "auto" else ("rev" if ng <= nf else "fwd")
        out = np.asarray(self._jac_fn(mode)(feats), dtype=np.float64)  # one transfer back
        value, jac_f = out[:, :, 0], out[:, :, 1:]
        jac_z = self._selector.chain(jac_f) if self._selector is not None else jac_f
        return ResidualEvaluation(value, jac_z)

    def _evaluate_hessian(self, z, *, jacobian, covariance):
        if covariance:
            raise TypeError("JAXResidualModel has no predictive covariance: fun gives a "
                            "point prediction")
        feats = self._selector.select(z) if self._selector is not None else z
        self._check_signature(feats.shape[1])
        if self._hess_fn is None:
            fun = self._fun

            def row(f):
                return fun(f), jax.jacrev(fun)(f), jax.hessian(fun)(f)

            self._hess_fn = jax.jit(jax.vmap(row))
        value, jac_f, hess_f = (np.asarray(a, dtype=np.float64)
                                for a in self._hess_fn(feats))
        sel = self._selector
        jac = (sel.chain(jac_f) if sel is not None else jac_f) if jacobian else None
        return ResidualEvaluation(value, jac, None, chain_hessian(sel, hess_f))
