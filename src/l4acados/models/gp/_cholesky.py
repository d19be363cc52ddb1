r"""Cholesky factors that change by one row and column at a time, in :math:`O(n^2)`.

The online GP keeps, for each of its ``B`` outputs, the *upper* factor
:math:`U^\top U = K + \sigma_n^2 I` of its ``n`` training points, stacked as ``U: (B, n, n)``
(C-contiguous; row ``j`` of ``U`` is column ``j`` of the lower factor :math:`L = U^\top`).
Points are added and removed without refactorizing (which would be :math:`O(n^3)`).

**Append** a point with cross-covariances :math:`k \in \mathbb{R}^n` and prior variance plus
noise :math:`\kappa`:

.. math::
   \begin{bmatrix} K & k \\ k^\top & \kappa \end{bmatrix}
   = \begin{bmatrix} U & u \\ 0 & \delta \end{bmatrix}^\top
     \begin{bmatrix} U & u \\ 0 & \delta \end{bmatrix}, \qquad
   u = U^{-\top} k,\quad \delta = \sqrt{\kappa - u^\top u}.

**Delete** point ``i``: with the blocks of ``U`` around row/column ``i``

.. math::
   U = \begin{bmatrix} U_{11} & u_{12} & U_{13} \\ & u_{22} & u_{23}^\top \\ & & U_{33}
       \end{bmatrix}
   \;\longrightarrow\;
   U' = \begin{bmatrix} U_{11} & U_{13} \\ & U_{33}' \end{bmatrix},\qquad
   U_{33}'^\top U_{33}' = U_{33}^\top U_{33} + u_{23} u_{23}^\top,

a rank-one *update* (never a downdate, so it is stable) of the trailing block.

**Rank-one update** :math:`U'^\top U' = U^\top U + x x^\top`: with :math:`p = U^{-\top} x`,
:math:`U' = M^\top U` where :math:`M M^\top = I + p p^\top`. That factor is lower triangular
with :math:`M_{jj} = d_j`, :math:`M_{ij} = p_i \beta_j` (:math:`i > j`), where
:math:`s_j = 1 + \sum_{i<j} p_i^2`, :math:`d_j = \sqrt{s_{j+1}/s_j}`,
:math:`\beta_j = p_j / \sqrt{s_j s_{j+1}}`. Row ``j`` of :math:`U'` is therefore

.. math:: U'_{j,:} = U_{j,:} / d_j + \beta_j\, a_j, \qquad a_j = \sum_{i \ge j} p_i U_{i,:},

computed bottom-up with a running sum :math:`a_j` restricted to the columns ``>= j``:
one triangular solve and three vector operations per row, batched over ``B`` (all
outputs share the training inputs, so they change the same row at the same time).

The factor is changed in place where the name ends in ``_``; the others return new arrays.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_triangular

__all__ = [
    "cholesky_append",
    "cholesky_delete",
    "cholesky_replace_",
    "cholesky_update_",
    "solve_lower",
    "solve_upper",
]


def solve_lower(U: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``U[j]^{-T} b[j]`` for every output ``j``; ``U: (B, n, n)``, ``b: (B, n, ...)``."""
    return np.stack([solve_triangular(U[j], b[j], trans="T", lower=False, check_finite=False)
                     for j in range(U.shape[0])])


def solve_upper(U: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``U[j]^{-1} b[j]`` for every output ``j``; ``U: (B, n, n)``, ``b: (B, n, ...)``."""
    return np.stack([solve_triangular(U[j], b[j], lower=False, check_finite=False)
                     for j in range(U.shape[0])])


def cholesky_update_(U: np.ndarray, x: np.ndarray) -> None:
    """In place: ``U[j]^T U[j] += x[j] x[j]^T``; ``U: (B, m, m)`` upper (rows contiguous)."""
    nb, m = x.shape
    if m == 0:
        return
    p = solve_lower(U, x)
    s = np.empty((nb, m + 1))
    s[:, 0] = 1.0
    np.cumsum(p * p, axis=1, out=s[:, 1:])
    s[:, 1:] += 1.0
    inv_d = np.sqrt(s[:, :-1] / s[:, 1:])[:, :, None]
    beta = (p / np.sqrt(s[:, 1:] * s[:, :-1]))[:, :, None]
    pc = p[:, :, None]
    acc = np.zeros((nb, m))
    tmp = np.empty((nb, m))
    for j in range(m - 1, -1, -1):
        row, a, t = U[:, j, j:], acc[:, j:], tmp[:, j:]
        np.multiply(row, pc[:, j], out=t)
        a += t
        row *= inv_d[:, j]
        np.multiply(a, beta[:, j], out=t)
        row += t


def _new_column(U: np.ndarray, k: np.ndarray, kappa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``u = U^{-T} k`` and ``delta`` of the appended point; ``U`` may be the leading block."""
    u = solve_lower(U, k) if U.shape[1] else np.zeros((U.shape[0], 0))
    delta2 = kappa - np.einsum("bi,bi->b", u, u)
    if not np.all(delta2 > 0.0):
        raise np.linalg.LinAlgError(
            "Cholesky append: expected a positive definite kernel matrix, got Schur complement "
            f"{float(np.min(delta2)):.3e} (a duplicated training input with zero noise?)")
    return u, np.sqrt(delta2)


def cholesky_append(U: np.ndarray, k: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    """Factor ``(B, n+1, n+1)`` with one point appended; ``k: (B, n)``, ``kappa: (B,)``.

    Raises ``numpy.linalg.LinAlgError`` if the new matrix is not positive definite.
    """
    nb, n = k.shape
    u, delta = _new_column(U, k, kappa)
    out = np.zeros((nb, n + 1, n + 1))
    out[:, :n, :n] = U
    out[:, :n, n] = u
    out[:, n, n] = delta
    return out


def cholesky_delete(U: np.ndarray, i: int) -> np.ndarray:
    """Factor ``(B, n-1, n-1)`` of the kernel matrix with row and column ``i`` removed."""
    n = U.shape[1]
    if not 0 <= i < n:
        raise IndexError(f"Cholesky delete: expected an index in [0, {n}), got {i}")
    out = np.zeros((U.shape[0], n - 1, n - 1))
    out[:, :i, :i] = U[:, :i, :i]
    out[:, :i, i:] = U[:, :i, i + 1:]
    out[:, i:, i:] = U[:, i + 1:, i + 1:]
    cholesky_update_(out[:, i:, i:], U[:, i, i + 1:])
    return out


def cholesky_replace_(U: np.ndarray, i: int, k: np.ndarray, kappa: np.ndarray) -> None:
    """In place: delete point ``i``, then append a new point as the last one.

    ``k: (B, n-1)`` are the new point's cross-covariances with the remaining points in
    their new order (old order with ``i`` removed). No memory is allocated beyond ``O(n)``.
    """
    nb, n, _ = U.shape
    if not 0 <= i < n:
        raise IndexError(f"Cholesky replace: expected an index in [0, {n}), got {i}")
    x = U[:, i, i + 1:].copy()
    U[:, :i, i:n - 1] = U[:, :i, i + 1:].copy()
    U[:, i:n - 1, i:n - 1] = U[:, i + 1:, i + 1:].copy()
    cholesky_update_(U[:, i:n - 1, i:n - 1], x)
    # the leading (n-1) block solves through the full, contiguous factor: a unit last row
    # and column decouple the last unknown, which comes out as zero
    U[:, n - 1, :] = 0.0
    U[:, :, n - 1] = 0.0
    U[:, n - 1, n - 1] = 1.0
    kk = np.zeros((nb, n))
    kk[:, :n - 1] = k
    u, delta = _new_column(U, kk, kappa)
    U[:, :n - 1, n - 1] = u[:, :n - 1]
    U[:, n - 1, n - 1] = delta
