r"""Value, Jacobian and Hessian of a ``torch.nn.Module`` residual, eager and traced.

For features :math:`f_k = S z_k` (``S = I`` without a feature selector) and one row
:math:`\tilde g: \mathbb{R}^{n_f} \to \mathbb{R}^{n_g}`,

.. math:: \nabla^2_z g_i(z_k) = S^\top\, \nabla^2_f \tilde g_i(f_k)\, S ,

computed per row by ``torch.func``: ``vmap`` over the stages of ``jacrev`` of ``jacrev``
(reverse over reverse; forward over reverse, ``jacfwd``, trips an internal assertion of
torch 2.13 under ``make_fx`` for some modules and leaves autograd unusable afterwards),
the Jacobian and the value riding along as auxiliary outputs of the same pass.
Shapes: ``z (N, nz)``; value ``(N, ng)``, Jacobian ``(N, ng, nz)``, Hessian
``(N, ng, nz, nz)``.

:func:`trace_value_jacobian_hessian` records the same function of
``(z, selection tensors, parameters, buffers)``, selection and chain rule included, once
per batch size with ``make_fx`` on fake tensors and compiles it with ``torch.jit.trace``
(as :mod:`l4acados.models._torch_trace` does for value and Jacobian): one flat float64
output of ``N ng (1 + nz + nz^2)`` numbers of which the three results are views.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch.func import functional_call, jacrev, vmap

from l4acados.models._torch_trace import TraceError, compile_graph, select_features

__all__ = ["row_hessians", "trace_value_jacobian_hessian"]


def row_hessians(row: Callable[[torch.Tensor], torch.Tensor], feats: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(value (N, ng), jacobian (N, ng, nf), hessian (N, ng, nf, nf))`` of ``row:
    (nf,) -> (ng,)`` at every row of ``feats (N, nf)`` (reverse over reverse, vmapped)."""

    def jac_row(f: torch.Tensor):
        jac, value = jacrev(lambda x: (row(x),) * 2, has_aux=True)(f)
        return jac, (jac, value)

    hess, (jac, value) = vmap(jacrev(jac_row, has_aux=True))(feats)
    return value, jac, hess


def trace_value_jacobian_hessian(module: torch.nn.Module, names: Sequence[str], n_params: int,
                                 args: Sequence[torch.Tensor], *, n: int, nz: int, n_sel: int,
                                 device: torch.device, dtype: torch.dtype
                                 ) -> Callable[..., torch.Tensor]:
    """Graph ``(z (n, nz) float64, *args) -> flat float64 (n ng (1 + nz + nz^2),)``;
    ``args`` as for :func:`l4acados.models._torch_trace.trace_value_and_jacobian`. Raises
    :class:`TraceError` with the reason when the module cannot be traced."""

    def value_jacobian_hessian(z: torch.Tensor, *all_args: torch.Tensor) -> torch.Tensor:
        sel, ts = all_args[:n_sel], all_args[n_sel:]
        params = dict(zip(names[:n_params], ts[:n_params], strict=True))
        buffers = dict(zip(names[n_params:], ts[n_params:], strict=True))

        def row(f: torch.Tensor) -> torch.Tensor:
            out = functional_call(module, (params, buffers), (f.unsqueeze(0),))
            if out.ndim != 2 or out.shape[0] != 1:
                raise TraceError(f"expected output shape (1, ng) for input (1, nf), got "
                                 f"{tuple(out.shape)}")
            return out.squeeze(0)

        f = select_features(z, sel, n_sel, dtype)
        value, jac, hess = row_hessians(row, f)
        jac, hess = jac.to(torch.float64), hess.to(torch.float64)
        if n_sel:
            s = sel[-1]  # (nf, nz)
            jac = jac @ s
            hess = s.T @ hess @ s  # (n, ng, nz, nz)
        return torch.cat([value.to(torch.float64).reshape(-1), jac.reshape(-1),
                          hess.reshape(-1)])

    z0 = torch.zeros((n, nz), dtype=torch.float64, device=device)
    return compile_graph(value_jacobian_hessian, z0, args,
                         f"tracing the Hessian of {type(module).__name__}")
