r"""Second derivatives shared by the residual models.

**Chain rule through a feature selector.** With features :math:`f = S z`
(:class:`~l4acados.models.features.FeatureSelector`, ``S: (nf, nz)``) and
:math:`g(z) = \tilde g(S z)`,

.. math:: \nabla^2_z g_i(z) = S^\top\, \nabla^2_f \tilde g_i(S z)\, S,

``(..., ng, nf, nf) -> (..., ng, nz, nz)`` (:func:`chain_hessian`); a pure selection
with distinct indices scatters instead of multiplying.

**Finite differences** (:func:`finite_difference_hessian`) of a batched black box
``fun: (M, nz) -> (M, ng)`` with steps :math:`h_p` per coordinate:

.. math::
   \partial_{pp} g &\approx \frac{g(z + h_p e_p) - 2 g(z) + g(z - h_p e_p)}{h_p^2}, \\
   \partial_{pq} g &\approx \frac{g(z^{++}) - g(z^{+-}) - g(z^{-+}) + g(z^{--})}{4 h_p h_q},
   \quad z^{\pm\pm} = z \pm h_p e_p \pm h_q e_q \;(p < q),

all perturbed rows stacked into ONE call of ``(1 + 2 nz + 2 nz (nz - 1)) N`` rows. The
truncation error is :math:`O(h^2)` and the rounding error :math:`O(\epsilon / h^2)`,
so the default relative step is :math:`10^{-4} \approx \epsilon^{1/4}` (errors of about
``1e-8`` relative to the size of ``g``'s fourth derivatives and of ``g`` itself).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from l4acados.errors import ResidualShapeError
from l4acados.models.features import FeatureSelector

__all__ = ["chain_hessian", "finite_difference_hessian"]


def chain_hessian(selector: FeatureSelector | None, hess_f: np.ndarray) -> np.ndarray:
    """``S^T H S`` over the last two axes: ``(..., nf, nf) -> (..., nz, nz)``, float64
    (``selector=None``: returned as it is)."""
    hess = np.asarray(hess_f, dtype=np.float64)
    if selector is None:
        return hess
    nf, nz = selector.nf, selector.nz
    if hess.ndim < 2 or hess.shape[-2:] != (nf, nf):
        raise ResidualShapeError(f"feature Hessian: expected shape (..., {nf}, {nf}), got "
                                 f"{hess.shape}")
    idx = selector.indices
    if idx is not None and np.unique(idx).size == idx.size:
        out = np.zeros(hess.shape[:-2] + (nz, nz))
        out[..., idx[:, None], idx[None, :]] = hess
        return out
    s = selector.matrix
    return np.einsum("pa,...pq,qb->...ab", s, hess, s, optimize=True)


def finite_difference_hessian(fun: Callable[[np.ndarray], np.ndarray], z: np.ndarray,
                              step: float) -> tuple[np.ndarray, np.ndarray]:
    """``(value (N, ng), hessian (N, ng, nz, nz))`` of ``fun`` at the rows of ``z: (N, nz)``
    by central second differences in one batched call (module docstring); the step of
    coordinate ``p`` is ``step * max(1, |z_p|)``."""
    n, nz = z.shape
    h = step * np.maximum(1.0, np.abs(z))  # (N, nz)
    steps = np.zeros((nz, n, nz))
    steps[np.arange(nz), :, np.arange(nz)] = h.T  # steps[p] = h_p e_p, row-wise
    pairs = [(p, q) for p in range(nz) for q in range(p + 1, nz)]
    blocks = [z[None], z + steps, z - steps]
    if pairs:
        sp = steps[[p for p, _ in pairs]]
        sq = steps[[q for _, q in pairs]]
        blocks += [z + sp + sq, z + sp - sq, z - sp + sq, z - sp - sq]
    stacked = np.concatenate([b.reshape(-1, n, nz) for b in blocks]).reshape(-1, nz)
    out = np.asarray(fun(stacked), dtype=np.float64)
    if out.ndim != 2 or out.shape[0] != stacked.shape[0]:
        raise ResidualShapeError(f"fun: expected shape ({stacked.shape[0]}, ng) for input "
                                 f"{stacked.shape}, got {out.shape}")
    out = out.reshape(-1, n, out.shape[1])  # (rows, N, ng)
    value = out[0]
    plus, minus = out[1:1 + nz], out[1 + nz:1 + 2 * nz]  # (nz, N, ng)
    hess = np.empty((n, out.shape[2], nz, nz))
    hT = h.T[:, :, None]  # (nz, N, 1)
    diag = (plus - 2.0 * value[None] + minus) / hT ** 2  # (nz, N, ng)
    hess[:, :, np.arange(nz), np.arange(nz)] = diag.transpose(1, 2, 0)
    if pairs:
        k = len(pairs)
        base = 1 + 2 * nz
        pp, pm, mp, mm = (out[base + i * k: base + (i + 1) * k] for i in range(4))
        p_idx = np.array([p for p, _ in pairs])
        q_idx = np.array([q for _, q in pairs])
        cross = (pp - pm - mp + mm) / (4.0 * hT[p_idx] * hT[q_idx])  # (k, N, ng)
        cross = cross.transpose(1, 2, 0)  # (N, ng, k)
        hess[:, :, p_idx, q_idx] = cross
        hess[:, :, q_idx, p_idx] = cross
    return value, hess
