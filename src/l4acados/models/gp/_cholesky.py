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

for ``m <= 64`` all rows at once (the suffix sums as one cumulative sum: five passes over
the factor, no Python loop), for larger factors bottom-up, in blocks of ``b = 16`` rows
``J``: with the running sum
:math:`a = \sum_{i \ge j_1} p_i U_{i,:}` of the rows below the block,

.. math:: U'_{J,:} = G_J\, U_{J,:} + \beta_J a^\top, \qquad
   G_J = \operatorname{diag}(d_J) + \operatorname{diag}(\beta_J)\, T\, \operatorname{diag}(p_J),

:math:`T` the strictly upper triangular matrix of ones; then :math:`a \mathrel{+}= p_J^\top
U_{J,:}`. One triangular solve and a few batched matrix products per block, over all ``B``
outputs at once (they share the training inputs, so they change the same row together).

**Right-hand sides carried along.** The GP keeps :math:`w = U^{-\top} r` (then
:math:`\alpha = U^{-1} w`). An update maps it to :math:`U'^{-\top} U^\top w = M^{-1} w`,
and :math:`M^{-1} b` has the closed form
:math:`y_j = \big(b_j - p_j C_j / s_j\big) / d_j` with
:math:`C_j = \sum_{i<j} p_i b_i` (one cumulative sum, :math:`O(n)`). After deleting
point ``i``, :math:`w' = [w_1;\; M^{-1}(w_3 + p\, w_2)]`; after appending,
:math:`w'_{n} = (r_{new} - u^\top w)/\delta`.

**Replace** (delete ``i``, append a new point) streams the factor only once: one
triangular solve with the *old* factor and the two right-hand sides
:math:`[0; 0; u_{23}]` (giving :math:`p`) and :math:`[k_1; 0; k_3]` (giving
:math:`y_1, y_2, y_3`) yields the new column
:math:`u = [y_1;\; M^{-1}(y_3 + p\, y_2)]`.

The GP also carries its inverse factor :math:`U^{-\top}` this way (the right-hand sides
:math:`r = I`, ``c = n`` columns): :math:`O(n^2)` per change like the factor itself, so
predictions need a triangular *product* instead of a triangular solve.

The factor is changed in place where the name ends in ``_``; the others return new arrays.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.blas import dtrsm as _dtrsm

_BLOCK = 16
_DIRECT_MAX = 64  #: factors up to this size are updated in one pass (_update_direct)
_COPY_ROWS = 64  #: rows per block copy through the work buffer (shift_out_, relayout_)

__all__ = [
    "cholesky_append",
    "cholesky_delete",
    "cholesky_delete_",
    "relayout_",
    "shift_out_",
    "work_buffer",
    "cholesky_replace_",
    "cholesky_update_",
    "solve_lower",
    "solve_upper",
]


def _solve(U: np.ndarray, b: np.ndarray, trans: int) -> np.ndarray:
    """BLAS ``trsm`` per output on the Fortran view ``U[j].T`` (the lower factor): no
    copy of ``U``, none of ``solve_triangular``'s checks (the factor is regular)."""
    nb, n = b.shape[0], b.shape[1]
    out = np.empty((nb, n) + b.shape[2:])
    for j in range(U.shape[0]):
        bj = b[j].reshape(n, -1)
        out[j] = _dtrsm(1.0, U[j].T, bj, lower=1, trans_a=trans).reshape(b.shape[1:])
    return out


def solve_lower(U: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``U[j]^{-T} b[j]`` for every output ``j``; ``U: (B, n, n)``, ``b: (B, n, ...)``."""
    return _solve(U, b, 0)


def solve_upper(U: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``U[j]^{-1} b[j]`` for every output ``j``; ``U: (B, n, n)``, ``b: (B, n, ...)``."""
    return _solve(U, b, 1)


def _coefficients(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``s (B, m+1)``, ``d (B, m)``, ``beta (B, m)`` of the factor ``M`` (module docstring)."""
    nb, m = p.shape
    s = np.empty((nb, m + 1))
    s[:, 0] = 1.0
    np.cumsum(p * p, axis=1, out=s[:, 1:])
    s[:, 1:] += 1.0
    return s, np.sqrt(s[:, 1:] / s[:, :-1]), p / np.sqrt(s[:, 1:] * s[:, :-1])


def cholesky_update_(U: np.ndarray, x: np.ndarray, *, p: np.ndarray | None = None,
                     rhs: np.ndarray | None = None) -> np.ndarray | None:
    """In place: ``U[j]^T U[j] += x[j] x[j]^T``; ``U: (B, m, m)`` upper (rows contiguous).

    ``p = U^{-T} x`` if already known. With ``rhs: (B, m)`` or ``(B, m, c)`` returns
    ``U'^{-T} U^T rhs`` of the same shape.
    """
    nb, m = x.shape
    if m == 0:
        return None if rhs is None else rhs.copy()
    if p is None:
        p = solve_lower(U, x)
    s, d, beta = _coefficients(p)
    if m <= _DIRECT_MAX:
        _update_direct(U, p, d, beta)
    else:
        _update_blocked(U, p, d, beta)
    if rhs is None:
        return None
    b = rhs if rhs.ndim == 3 else rhs[:, :, None]
    pp, ss, dd = p[:, :, None], s[:, :-1, None], d[:, :, None]
    c = np.zeros(b.shape)
    np.cumsum((pp * b)[:, :-1], axis=1, out=c[:, 1:])
    y = (b - pp * c / ss) / dd
    return y if rhs.ndim == 3 else y[:, :, 0]


def _update_direct(U: np.ndarray, p: np.ndarray, d: np.ndarray, beta: np.ndarray) -> None:
    """All rows at once: ``U'_j = U_j / d_j + beta_j a_j`` with the suffix sums
    :math:`a_j = \\sum_{i \\ge j} p_i U_i` as one cumulative sum (five passes over the
    factor, no Python loop; for small factors, where the loop would dominate)."""
    a = p[:, :, None] * U
    np.cumsum(a[:, ::-1], axis=1, out=a[:, ::-1])
    a *= beta[:, :, None]
    U /= d[:, :, None]
    U += a


def _update_blocked(U: np.ndarray, p: np.ndarray, d: np.ndarray, beta: np.ndarray) -> None:
    """Bottom-up in blocks of rows, ``O(m^2 b)`` (module docstring)."""
    nb, m = p.shape
    # constant block size keeps the update O(m^2 b); larger blocks for small m, where the
    # Python loop over blocks costs more than the extra flops
    block = _BLOCK if m > 8 * _BLOCK else 2 * _BLOCK
    acc = np.zeros((nb, 1, m))
    work = np.empty((nb, block, m))
    strict = np.triu(np.ones((block, block)), 1)
    for j1 in range(m, 0, -block):
        j0 = max(0, j1 - block)
        nr = j1 - j0
        pj, bj = p[:, j0:j1], beta[:, j0:j1]
        g = bj[:, :, None] * strict[:nr, :nr] * pj[:, None, :]
        g[:, np.arange(nr), np.arange(nr)] = d[:, j0:j1]
        blk = U[:, j0:j1, j0:]
        a = acc[:, :, j0:]
        new = work[:, :nr, :m - j0]
        np.matmul(g, blk, out=new)
        new += bj[:, :, None] * a  # a is zero in the block's own columns (U upper)
        a += pj[:, None, :] @ blk
        blk[...] = new


def _new_column(U: np.ndarray, k: np.ndarray, kappa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``u = U^{-T} k`` and ``delta`` of the appended point."""
    u = solve_lower(U, k) if U.shape[1] else np.zeros((U.shape[0], 0))
    delta2 = kappa - np.einsum("bi,bi->b", u, u)
    if not np.all(delta2 > 0.0):
        raise np.linalg.LinAlgError(
            "Cholesky append: expected a positive definite kernel matrix, got Schur complement "
            f"{float(np.min(delta2)):.3e} (a duplicated training input with zero noise?)")
    return u, np.sqrt(delta2)


def _appended_rhs(w: np.ndarray, u: np.ndarray, delta: np.ndarray, r_new: np.ndarray
                  ) -> np.ndarray:
    """``w: (B, n)`` or ``(B, n, c)`` (``r_new: (B,)`` or ``(B, c)``) with its new last row."""
    if w.ndim == 3:
        last = (r_new - np.einsum("bi,bic->bc", u, w)) / delta[:, None]
        return np.concatenate([w, last[:, None, :]], axis=1)
    last = (r_new - np.einsum("bi,bi->b", u, w)) / delta
    return np.concatenate([w, last[:, None]], axis=1)


def _carry(w: np.ndarray, p: np.ndarray, i: int) -> np.ndarray:
    """``w_3 + p w_2`` (rows after ``i`` plus ``p`` times row ``i``) for 2-D or 3-D ``w``."""
    if w.ndim == 3:
        return w[:, i + 1:] + p[:, :, None] * w[:, i:i + 1]
    return w[:, i + 1:] + p * w[:, i:i + 1]


def cholesky_append(U: np.ndarray, k: np.ndarray, kappa: np.ndarray, *,
                    w: np.ndarray | None = None, r_new: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray | None]:
    """Factor ``(B, n+1, n+1)`` with one point appended; ``k: (B, n)``, ``kappa: (B,)``.

    With ``w = U^{-T} r: (B, n)`` and the new point's ``r_new: (B,)`` also returns
    ``w' (B, n+1)`` (``w: (B, n, c)``, ``r_new: (B, c)``: ``c`` right-hand sides at once).
    Raises ``numpy.linalg.LinAlgError`` if the new matrix is not positive definite.
    """
    nb, n = k.shape
    u, delta = _new_column(U, k, kappa)
    out = np.zeros((nb, n + 1, n + 1))
    out[:, :n, :n] = U
    out[:, :n, n] = u
    out[:, n, n] = delta
    return out, (None if w is None else _appended_rhs(w, u, delta, r_new))


def _trailing_p(U: np.ndarray, i: int) -> np.ndarray:
    """``U33^{-T} u23`` for deleting point ``i``, solved with the whole contiguous factor
    (the zero leading right-hand side keeps the leading unknowns zero; no block copy)."""
    rhs = np.zeros(U.shape[:2])
    rhs[:, i + 1:] = U[:, i, i + 1:]
    return solve_lower(U, rhs)[:, i + 1:]


def cholesky_delete(U: np.ndarray, i: int, *, w: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray | None]:
    """Factor ``(B, n-1, n-1)`` with row and column ``i`` removed (and ``w'`` for ``w``:
    ``(B, n)`` or ``(B, n, c)``)."""
    n = U.shape[1]
    if not 0 <= i < n:
        raise IndexError(f"Cholesky delete: expected an index in [0, {n}), got {i}")
    p = _trailing_p(U, i)
    out = np.zeros((U.shape[0], n - 1, n - 1))
    out[:, :i, :i] = U[:, :i, :i]
    out[:, :i, i:] = U[:, :i, i + 1:]
    out[:, i:, i:] = U[:, i + 1:, i + 1:]
    rhs = None if w is None else _carry(w, p, i)
    w3 = cholesky_update_(out[:, i:, i:], U[:, i, i + 1:], p=p, rhs=rhs)
    return out, (None if w is None else np.concatenate([w[:, :i], w3], axis=1))


def cholesky_replace_(U: np.ndarray, i: int, k: np.ndarray, kappa: np.ndarray, *,
                      w: np.ndarray | None = None, r_new: np.ndarray | None = None,
                      work: np.ndarray | None = None) -> np.ndarray | None:
    """In place: delete point ``i``, then append a new point as the last one.

    ``k: (B, n-1)`` are the new point's cross-covariances with the remaining points in
    their new order (old order with ``i`` removed). With ``w = U^{-T} r`` (``(B, n)`` or
    ``(B, n, c)``) and ``r_new`` (``(B,)`` or ``(B, c)``) returns the new ``w``. Allocates
    only ``O(n c)`` memory (``work``: see :func:`shift_out_`); one solve with the old
    factor (module docstring).
    """
    nb, n, _ = U.shape
    if not 0 <= i < n:
        raise IndexError(f"Cholesky replace: expected an index in [0, {n}), got {i}")
    rhs = np.zeros((nb, n, 2))
    rhs[:, i + 1:, 0] = U[:, i, i + 1:]
    rhs[:, :i, 1] = k[:, :i]
    rhs[:, i + 1:, 1] = k[:, i:]
    sol = solve_lower(U, rhs)
    p = sol[:, i + 1:, 0]
    y1, y2, y3 = sol[:, :i, 1], sol[:, i:i + 1, 1], sol[:, i + 1:, 1]
    x = U[:, i, i + 1:].copy()
    carried = [(y3 + p * y2)[:, :, None]]
    if w is not None:
        c = _carry(w, p, i)
        carried.append(c if c.ndim == 3 else c[:, :, None])
    shift_out_(U, i, work)
    out = cholesky_update_(U[:, i:n - 1, i:n - 1], x, p=p,
                           rhs=np.concatenate(carried, axis=2))
    u = np.concatenate([y1, out[:, :, 0]], axis=1)
    delta2 = kappa - np.einsum("bi,bi->b", u, u)
    if not np.all(delta2 > 0.0):
        raise np.linalg.LinAlgError(
            "Cholesky replace: expected a positive definite kernel matrix, got Schur "
            f"complement {float(np.min(delta2)):.3e} (a duplicated input with zero noise?)")
    U[:, n - 1, :] = 0.0
    U[:, :n - 1, n - 1] = u
    U[:, n - 1, n - 1] = np.sqrt(delta2)
    if w is None:
        return None
    rest = out[:, :, 1:] if w.ndim == 3 else out[:, :, 1]
    w_kept = np.concatenate([w[:, :i], rest], axis=1)
    return _appended_rhs(w_kept, u, np.sqrt(delta2), r_new)


def work_buffer(nb: int, capacity: int) -> np.ndarray:
    """The scratch space of :func:`shift_out_` and :func:`relayout_`: ``(B, 64, capacity)``."""
    return np.empty((nb, _COPY_ROWS, max(capacity, 1)))


def _copy_rows(dst: np.ndarray, src: np.ndarray, work: np.ndarray | None, *,
               backwards: bool = False) -> None:
    """``dst[...] = src`` for ``(B, rows, cols)`` views whose memory may overlap, in blocks
    of rows through ``work`` (no temporary arrays). Safe when every destination row lies
    at or before its source row in memory (``backwards=False``) or at or after it
    (``backwards=True``)."""
    nb, rows, cols = src.shape
    if rows == 0 or cols == 0:
        return
    if work is None or work.shape[0] < nb or work.shape[2] < cols:
        work = np.empty((nb, _COPY_ROWS, cols))
    b = work.shape[1]
    starts = range(0, rows, b)
    for r0 in (reversed(starts) if backwards else starts):
        r1 = min(rows, r0 + b)
        tmp = work[:nb, :r1 - r0, :cols]
        tmp[...] = src[:, r0:r1]
        dst[:, r0:r1] = tmp


def shift_out_(U: np.ndarray, i: int, work: np.ndarray | None = None) -> None:
    """In place: drop row and column ``i`` of ``U: (B, n, n)`` by moving the columns right
    of ``i`` one to the left and the trailing block one up and left; the result is
    ``U[:, :n-1, :n-1]`` (before its rank-one update, module docstring). ``work``: a
    :func:`work_buffer` (else one is allocated)."""
    n = U.shape[1]
    if i < n - 1:
        _copy_rows(U[:, :i, i:n - 1], U[:, :i, i + 1:], work)
        _copy_rows(U[:, i:n - 1, i:n - 1], U[:, i + 1:, i + 1:], work)


def cholesky_delete_(U: np.ndarray, i: int, *, w: np.ndarray | None = None,
                     work: np.ndarray | None = None) -> np.ndarray | None:
    """In place: the factor without point ``i`` in ``U[:, :n-1, :n-1]`` (row and column
    ``n-1`` are left as they were); returns ``w'`` for ``w`` (``(B, n)`` or ``(B, n, c)``)."""
    n = U.shape[1]
    if not 0 <= i < n:
        raise IndexError(f"Cholesky delete: expected an index in [0, {n}), got {i}")
    p = _trailing_p(U, i)
    x = U[:, i, i + 1:].copy()
    rhs = None if w is None else _carry(w, p, i)
    shift_out_(U, i, work)
    w3 = cholesky_update_(U[:, i:n - 1, i:n - 1], x, p=p, rhs=rhs)
    return None if w is None else np.concatenate([w[:, :i], w3], axis=1)


def relayout_(flat: np.ndarray, nb: int, n_old: int, n_new: int,
              work: np.ndarray | None = None) -> np.ndarray:
    """In place: ``B`` contiguous ``(n_old, n_old)`` matrices at the start of ``flat`` become
    contiguous ``(n_new, n_new)`` ones keeping their leading ``min(n_old, n_new)`` block
    (a grown matrix gets zeros in its new row and column). Returns the ``(B, n_new,
    n_new)`` view. ``O(B n^2)`` memory moves, no allocation with ``work``."""
    m = min(n_old, n_new)
    if n_new == n_old:
        return flat[:nb * n_new * n_new].reshape(nb, n_new, n_new)
    size = max(nb * n_old * n_old, nb * n_new * n_new)
    if flat.size < size:
        raise ValueError(f"relayout: expected a buffer of at least {size} values, got "
                         f"{flat.size}")
    grow = n_new > n_old
    src = flat[:nb * n_old * n_old].reshape(nb, n_old, n_old)
    dst = flat[:nb * n_new * n_new].reshape(nb, n_new, n_new)
    for j in (range(nb - 1, -1, -1) if grow else range(nb)):
        _copy_rows(dst[j:j + 1, :m, :m], src[j:j + 1, :m, :m], work, backwards=grow)
    if grow:
        dst[:, m:, :] = 0.0
        dst[:, :m, m:] = 0.0
    return dst
