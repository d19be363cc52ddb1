r"""Traced value-and-Jacobian graphs of a ``torch.nn.Module`` (the compiled path of
:class:`~l4acados.models.pytorch.PyTorchResidualModel`).

For a batch size ``N`` the function

.. math:: (z, \theta) \mapsto \big[\operatorname{vec} \tilde g(S z; \theta),\;
   \operatorname{vec} \tfrac{\partial \tilde g}{\partial f}(S z; \theta)\, S\big]

(``z``: ``(N, nz)`` float64, :math:`\theta` the module's parameters and buffers, output one
flat float64 vector of ``N ng + N ng nz`` entries, so that value ``(N, ng)`` and Jacobian
``(N, ng, nz)`` are both C-contiguous views of it) is recorded once as a graph of ATen
operations with ``torch.fx.experimental.proxy_tensor.make_fx`` on *fake* tensors, then
compiled by ``torch.jit.trace``. The Jacobian comes from ``ng`` batch-wide reverse passes
(``torch.func.vjp``, rows do not interact) or, in forward mode, from ``nf`` tangents
(``torch.func.jvp``). The parameters are inputs of the graph, not constants: in-place
changes (optimizer steps, ``load_state_dict``) need no rebuild.

Measured on the development machine (one thread, 512-neuron tanh MLP, ``nf = 2``,
``ng = 1``), one value + Jacobian call, µs: N = 1, L = 1: eager autograd 122,
``torch.compile`` (inductor) 128 (after 21 s of compilation), FX graph 77, this traced
graph 46–52 (parameters as inputs; frozen constants: 46); N = 100, L = 1: 1220 / 1150 /
970 / 830–930; N = 100, L = 20: 18200 eager, 17700 traced. Hence ``jit.trace`` of the
``make_fx`` graph, with the parameters as inputs.

Tracing on fake tensors has no data: Python control flow on tensor values
(``if x.sum() > 0``), ``.item()``, ``.numpy()`` make it fail, and the caller falls back to
the eager path. Every fresh graph is checked once against the eager path on the call that
built it (shape and values), so a module whose trace does not represent it (random or
stateful behaviour) is caught there.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch.func import functional_call, jvp, vjp, vmap

__all__ = ["TraceError", "selection_tensors", "trace_value_and_jacobian"]


class TraceError(RuntimeError):
    """The module could not be traced into a value-and-Jacobian graph (reason in text)."""


def selection_tensors(S: np.ndarray | None, indices: np.ndarray | None,
                      device: torch.device) -> list[torch.Tensor]:
    """The feature selection as graph inputs: ``[]`` (no selection), ``[indices, S]``
    (a pure selection: indexing, chain rule by ``S``) or ``[S]`` (a matrix)."""
    if S is None:
        return []
    S64 = torch.tensor(np.array(S, dtype=np.float64), device=device)
    if indices is not None:
        return [torch.tensor(np.array(indices, dtype=np.int64), device=device), S64]
    return [S64]


def trace_value_and_jacobian(module: torch.nn.Module, names: Sequence[str], n_params: int,
                             args: Sequence[torch.Tensor], *, n: int, nz: int, n_sel: int,
                             forward_mode: bool, device: torch.device,
                             dtype: torch.dtype) -> Callable[..., torch.Tensor]:
    """Graph ``(z (n, nz) float64, *args) -> flat float64 (n ng (1 + nz),)``.

    ``args`` are the ``n_sel`` tensors of :func:`selection_tensors`, then the module's
    parameters and buffers; ``names[:n_params]`` are the parameter names and
    ``names[n_params:]`` the buffer names, in the order of ``args[n_sel:]``. Raises
    :class:`TraceError` with the reason when the module cannot be traced.
    """

    def value_and_jacobian(z: torch.Tensor, *all_args: torch.Tensor) -> torch.Tensor:
        sel, ts = all_args[:n_sel], all_args[n_sel:]
        params = dict(zip(names[:n_params], ts[:n_params], strict=True))
        buffers = dict(zip(names[n_params:], ts[n_params:], strict=True))

        def g(f: torch.Tensor) -> torch.Tensor:
            return functional_call(module, (params, buffers), (f,))

        f = select_features(z, sel, n_sel, dtype)
        if forward_mode:
            # all nf tangents at once (vmap), the primal once: every layer's weights are
            # read for the primal and, right after, for the stacked tangents
            nf = f.shape[1]
            tangents = torch.eye(nf, dtype=f.dtype, device=f.device)[:, None, :].expand(
                nf, f.shape[0], nf)

            def push(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                return jvp(g, (f,), (t,))

            y, cols = vmap(push, out_dims=(None, 0))(tangents)  # cols: (nf, n, ng)
            jac_f = cols.permute(1, 2, 0)  # (n, ng, nf)
        else:
            y, pull = vjp(g, f)
            if y.ndim != 2 or y.shape[0] != f.shape[0]:
                raise TraceError(f"expected output shape ({f.shape[0]}, ng) for input "
                                 f"{tuple(f.shape)}, got {tuple(y.shape)}")
            rows = []
            for i in range(y.shape[1]):
                cot = torch.zeros_like(y)
                cot[:, i] = 1.0
                rows.append(pull(cot)[0])
            jac_f = torch.stack(rows, dim=1)  # (n, ng, nf)
        if y is None or y.ndim != 2 or y.shape[0] != f.shape[0]:
            shape = None if y is None else tuple(y.shape)
            raise TraceError(f"expected output shape ({f.shape[0]}, ng) for input "
                             f"{tuple(f.shape)}, got {shape}")
        jac_z = jac_f.to(torch.float64)
        if n_sel:
            jac_z = jac_z @ sel[-1]  # chain rule by S (n, ng, nf) @ (nf, nz)
        return torch.cat([y.to(torch.float64).reshape(-1), jac_z.reshape(-1)])

    z0 = torch.zeros((n, nz), dtype=torch.float64, device=device)
    return compile_graph(value_and_jacobian, z0, args, f"tracing {type(module).__name__}")


def select_features(z: torch.Tensor, sel: Sequence[torch.Tensor], n_sel: int,
                    dtype: torch.dtype) -> torch.Tensor:
    """The model's features ``f = S z`` inside a traced graph: ``z`` itself (no selector),
    an index selection (``n_sel == 2``) or a matrix product (``n_sel == 1``)."""
    if n_sel == 0:
        return z.to(dtype)
    if n_sel == 2:
        return z.index_select(1, sel[0]).to(dtype)
    return z.to(dtype) @ sel[0].to(dtype).T


def compile_graph(fn: Callable[..., torch.Tensor], z0: torch.Tensor,
                  args: Sequence[torch.Tensor], what: str) -> Callable[..., torch.Tensor]:
    """``fn(z0, *args)`` traced on fake tensors (``make_fx``) and compiled with
    ``torch.jit.trace``; the FX graph itself where TorchScript fails. Any failure of the
    tracing raises :class:`TraceError` ``"<what> failed: ..."`` (a reason to stay eager)."""
    from torch.fx.experimental.proxy_tensor import make_fx

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gm = make_fx(fn, tracing_mode="fake")(z0, *args)
    except TraceError:
        raise
    except Exception as exc:  # any failure of tracing is a reason to stay eager
        raise TraceError(f"{what} failed: {type(exc).__name__}: {exc}") from exc
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with torch.no_grad():
                return torch.jit.trace(gm, (z0, *args), check_trace=False)
    except Exception:  # TorchScript unavailable: the FX graph itself runs (slower)
        return gm
