r"""Cholesky factors that change by one row and column at a time, in :math:`O(n^2)`.

The online GP keeps :math:`L L^\top = K + \sigma_n^2 I` of its ``n`` training points and
changes it when a point is added or removed, without refactorizing (:math:`O(n^3)`).

**Append** a point with cross-covariances :math:`k \in \mathbb{R}^n` and prior variance
(plus noise) :math:`\kappa`:

.. math::
   \begin{bmatrix} K & k \\ k^\top & \kappa \end{bmatrix}
   = \begin{bmatrix} L & 0 \\ l^\top & \delta \end{bmatrix}
     \begin{bmatrix} L & 0 \\ l^\top & \delta \end{bmatrix}^\top, \qquad
   l = L^{-1} k,\quad \delta = \sqrt{\kappa - l^\top l}.

**Delete** point ``i``: with the blocks of ``L`` around row/column ``i``

.. math::
   L = \begin{bmatrix} L_{11} & & \\ l_{21}^\top & l_{22} & \\ L_{31} & l_{32} & L_{33}
       \end{bmatrix}
   \;\longrightarrow\;
   L' = \begin{bmatrix} L_{11} & \\ L_{31} & L_{33}' \end{bmatrix},\qquad
   L_{33}' L_{33}'^\top = L_{33} L_{33}^\top + l_{32} l_{32}^\top,

a rank-one *update* (never a downdate) of the trailing block.

**Rank-one update** :math:`L' L'^\top = L L^\top + v v^\top`: with :math:`p = L^{-1} v`,
:math:`L' = L M` where :math:`M M^\top = I + p p^\top`. That factor is lower triangular with
:math:`M_{jj} = d_j` and :math:`M_{ij} = p_i \beta_j` (:math:`i > j`), where
:math:`s_j = 1 + \sum_{i<j} p_i^2`, :math:`d_j = \sqrt{s_{j+1}/s_j}` and
:math:`\beta_j = p_j / \sqrt{s_j s_{j+1}}`. Hence column ``j`` of :math:`L'` is

.. math:: L'_{:,j} = d_j L_{:,j} + \beta_j \sum_{i>j} p_i L_{:,i},

a reversed cumulative sum: one triangular solve and a few vectorized passes over the
:math:`n \times n` block, no Python loop over columns.

All functions are pure: they return new C-contiguous arrays and never modify inputs.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_triangular

__all__ = ["cholesky_append", "cholesky_delete", "cholesky_rank_one_update"]


def cholesky_rank_one_update(L: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``L'`` (lower, ``(n, n)``) with ``L' L'^T = L L^T + v v^T``; ``v``: ``(n,)``."""
    n = L.shape[0]
    if n == 0:
        return np.zeros((0, 0))
    p = solve_triangular(L, v, lower=True, check_finite=False)
    s = np.empty(n + 1)
    s[0] = 1.0
    np.cumsum(p * p, out=s[1:])
    s[1:] += 1.0
    d = np.sqrt(s[1:] / s[:-1])
    beta = p / np.sqrt(s[1:] * s[:-1])
    lp = L * p  # column i scaled by p_i
    tail = np.zeros_like(L)  # tail[:, j] = sum_{i > j} p_i L[:, i]
    tail[:, :-1] = np.cumsum(lp[:, :0:-1], axis=1)[:, ::-1]
    out = L * d
    out += tail * beta
    return np.tril(out)


def cholesky_append(L: np.ndarray, k: np.ndarray, kappa: float) -> np.ndarray:
    """Factor of ``[[K, k], [k^T, kappa]]`` from the factor ``L`` of ``K``: ``(n+1, n+1)``.

    Raises ``numpy.linalg.LinAlgError`` if the new matrix is not positive definite.
    """
    n = L.shape[0]
    out = np.zeros((n + 1, n + 1))
    if n:
        out[:n, :n] = L
        l_row = solve_triangular(L, k, lower=True, check_finite=False)
        out[n, :n] = l_row
        delta2 = kappa - float(l_row @ l_row)
    else:
        delta2 = float(kappa)
    if not delta2 > 0.0:
        raise np.linalg.LinAlgError(
            f"cholesky_append: expected a positive definite matrix, got Schur complement "
            f"{delta2:.3e} (a duplicated training input without noise?)")
    out[n, n] = np.sqrt(delta2)
    return out


def cholesky_delete(L: np.ndarray, i: int) -> np.ndarray:
    """Factor of ``K`` with row and column ``i`` removed: ``(n-1, n-1)``."""
    n = L.shape[0]
    if not 0 <= i < n:
        raise IndexError(f"cholesky_delete: expected an index in [0, {n}), got {i}")
    out = np.zeros((n - 1, n - 1))
    out[:i, :i] = L[:i, :i]
    out[i:, :i] = L[i + 1:, :i]
    if i < n - 1:
        out[i:, i:] = cholesky_rank_one_update(np.ascontiguousarray(L[i + 1:, i + 1:]),
                                               L[i + 1:, i])
    return out
