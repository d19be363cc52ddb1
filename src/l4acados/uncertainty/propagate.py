r"""Numpy reference of the zero-order GP-MPC covariance recursion and constraint back-offs.

With the linearized dynamics :math:`A_k, B_k` (nominal plus GP mean, at the current
iterate), an ancillary feedback :math:`u = \hat u + K (x - \hat x)`, the GP's predictive
covariance :math:`\Sigma^d_k` mapped by :math:`B_d`, and process noise
:math:`w = G \tilde w`, :math:`\tilde w \sim \mathcal N(0, \Sigma_w)`:

.. math::
   \Sigma_0 = P_0,\qquad
   \Sigma_{k+1} = (A_k + B_k K)\,\Sigma_k\,(A_k + B_k K)^\top
                  + B_d \Sigma^d_k B_d^\top + G \Sigma_w G^\top,\quad k = 0..N-1.

A constraint row :math:`j` with Jacobians :math:`C_j = \partial h_j / \partial x`,
:math:`D_j = \partial h_j / \partial u` is tightened by the back-off

.. math:: \beta_j = \gamma_j \sqrt{(C_j + D_j K)\,\Sigma_k\,(C_j + D_j K)^\top},
          \qquad \gamma_j = \Phi^{-1}(p_j),

(``max(·, 0)`` under the root guards against round-off). A row that is the mean of a
learned model with predictive variance :math:`\sigma^2_{\ell,j}` (a learned GP constraint)
adds it under the root: :math:`\gamma_j \sqrt{(C_j + D_j K)\Sigma_k(C_j + D_j K)^\top +
\sigma^2_{\ell,j}}`. Bounds on state ``i`` have
:math:`C_j = e_i^\top, D_j = 0`; bounds on input ``i`` have :math:`C_j = 0, D_j = e_i^\top`,
so :math:`\beta_j = \gamma_j \sqrt{(K \Sigma_k K^\top)_{ii}}`.

Shapes: ``A (N, nx, nx)``, ``B (N, nx, nu)``, ``K (nu, nx)``, ``Sigma_d (N, ng, ng)``,
``B_d (nx, ng)``, ``W (nw, nw)``, ``G (nx, nw)``, ``P0 (nx, nx)``; result ``(N+1, nx, nx)``.
The compiled BLASFEO implementation (:mod:`l4acados.uncertainty.custom_update`) computes
the same numbers inside the acados solver; tests hold both to 1e-10. :func:`update_numpy`
is its numpy twin: the same update command on the same data array.
"""

from __future__ import annotations

import functools
from statistics import NormalDist
from typing import TYPE_CHECKING, Any

import numpy as np

from l4acados.errors import ShapeError

if TYPE_CHECKING:
    from l4acados.uncertainty.tightening import TighteningLayout, UncertaintySettings

__all__ = ["constraint_backoffs", "gamma_from_probability", "propagate_covariances",
           "process_noise_covariance", "update_numpy"]


def _mat(a, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.shape != shape:
        raise ShapeError(f"{name}: expected shape {shape}, got {arr.shape}")
    return arr


def gamma_from_probability(p) -> np.ndarray | float:
    r"""Back-off scaling :math:`\gamma = \Phi^{-1}(p)` for satisfaction probabilities ``p``
    in ``(0, 1)`` (scalar or array)."""
    arr = np.asarray(p, dtype=float)
    if not np.all((arr > 0.0) & (arr < 1.0)):
        raise ValueError(f"satisfaction probabilities: expected values in (0, 1), got {arr}")
    inv = np.vectorize(NormalDist().inv_cdf, otypes=[float])(arr)
    return float(inv) if arr.ndim == 0 else inv


def process_noise_covariance(W, G=None) -> np.ndarray:
    r""":math:`G \Sigma_w G^\top` ``(nx, nx)``; ``G=None`` means identity (``nw = nx``)."""
    W = np.asarray(W, dtype=float)
    if W.ndim != 2 or W.shape[0] != W.shape[1]:
        raise ShapeError(f"W: expected a square (nw, nw) matrix, got shape {W.shape}")
    if G is None:
        return W.copy()
    G = np.asarray(G, dtype=float)
    if G.ndim != 2 or G.shape[1] != W.shape[0]:
        raise ShapeError(f"G: expected shape (nx, {W.shape[0]}), got {G.shape}")
    return G @ W @ G.T


def propagate_covariances(A, B, K, Sigma_d, B_d, W, G, P0) -> np.ndarray:
    r"""State covariances :math:`\Sigma_0..\Sigma_N` ``(N+1, nx, nx)`` (module docstring).

    ``K=None``: no feedback; ``Sigma_d=None`` or ``B_d=None``: no GP term; ``W=None``: no
    process noise; ``G=None``: identity.
    """
    A = np.asarray(A, dtype=float)
    if A.ndim != 3 or A.shape[1] != A.shape[2]:
        raise ShapeError(f"A: expected shape (N, nx, nx), got {A.shape}")
    N, nx = A.shape[0], A.shape[1]
    B = np.asarray(B, dtype=float)
    if B.ndim != 3 or B.shape[:2] != (N, nx):
        raise ShapeError(f"B: expected shape ({N}, {nx}, nu), got {B.shape}")
    nu = B.shape[2]
    P0 = _mat(P0, (nx, nx), "P0")
    AK = A if K is None else A + B @ _mat(K, (nu, nx), "K")[None]
    add = np.zeros((N, nx, nx))
    if W is not None:
        add += process_noise_covariance(W, G)[None]
    if Sigma_d is not None and B_d is not None:
        B_d = np.asarray(B_d, dtype=float)
        if B_d.ndim != 2 or B_d.shape[0] != nx:
            raise ShapeError(f"B_d: expected shape ({nx}, ng), got {B_d.shape}")
        Sd = _mat(Sigma_d, (N, B_d.shape[1], B_d.shape[1]), "Sigma_d")
        add += B_d[None] @ Sd @ B_d.T[None]
    S = np.empty((N + 1, nx, nx))
    S[0] = P0
    for k in range(N):
        S[k + 1] = AK[k] @ S[k] @ AK[k].T + add[k]
    return S


def constraint_backoffs(Sigma, C, D=None, K=None, gamma=1.0, variance=None) -> np.ndarray:
    r"""Back-offs :math:`\gamma_j \sqrt{(C_j + D_j K) \Sigma (C_j + D_j K)^\top
    + \sigma^2_j}`.

    ``Sigma (..., nx, nx)``, ``C (..., m, nx)``, ``D (..., m, nu)`` or ``None``, ``K (nu, nx)``
    or ``None``, ``gamma`` scalar or ``(m,)``, ``variance`` :math:`\sigma^2_j` ``(..., m)``
    or ``None`` (zero: a learned row's predictive variance); leading dimensions broadcast.
    Returns ``(..., m)``.
    """
    Sigma = np.asarray(Sigma, dtype=float)
    CK = np.asarray(C, dtype=float)
    if D is not None and K is not None:
        CK = CK + np.asarray(D, dtype=float) @ np.asarray(K, dtype=float)
    var = np.einsum("...ij,...jk,...ik->...i", CK, Sigma, CK)
    if variance is not None:
        var = var + np.asarray(variance, dtype=float)
    return np.asarray(gamma, dtype=float) * np.sqrt(np.maximum(var, 0.0))


def update_numpy(layout: TighteningLayout, settings: UncertaintySettings, solver: Any,
                 data: np.ndarray) -> np.ndarray:
    r"""The compiled update's command on its update array ``data`` (the protocol of
    :mod:`l4acados.uncertainty.tightening`), in numpy: the QP's :math:`A_k, B_k, C_k, D_k`
    read with ``solver.get_from_qp_in``, :math:`\Sigma^d` and :math:`\sigma^2_\ell` from
    ``data``, every :math:`\beta_j` written into ``data`` and the tightened bounds into
    the solver with ``constraints_set``. Returns :math:`\Sigma_0..\Sigma_N`
    ``(N+1, nx, nx)``."""
    lay, st = layout, settings
    N, nx, nu, nd = lay.N, lay.nx, lay.nu, lay.nd
    get = functools.cache(solver.get_from_qp_in)
    A = np.array([get(k, "A") for k in range(N)]).reshape(N, nx, nx)
    B = np.array([get(k, "B") for k in range(N)]).reshape(N, nx, nu)
    Sd = data[lay.upd_Sd:lay.upd_var].reshape(N, nd, nd) if nd else None
    Sigma = propagate_covariances(A, B, st.K, Sd, st.B_d if nd else None, st.W, None, st.P0)
    for f in lay.fields:
        if not f.stages:
            continue
        # the bound's rows as C x + D u (unit rows for x and u), u = û + K (x − x̂)
        rows, m, S = list(f.rows), f.n, len(f.stages)
        C, D = np.zeros((S, m, nx)), np.zeros((S, m, nu))
        if f.kind in ("x", "u"):
            (C if f.kind == "x" else D)[:, range(m), rows] = 1.0
        else:
            for s, k in enumerate(f.stages):
                C[s] = get(k, "C")[rows]
                if k < N:
                    D[s] = get(k, "D")[rows]
        s2 = None
        if f.learned:  # learned rows: + the model's variance
            v0 = lay.upd_var + f.var_offset
            s2 = data[v0:v0 + S * m].reshape(S, m)
        lay.beta(data, f)[...] = constraint_backoffs(Sigma[list(f.stages)], C, D, st.K,
                                                     st.gamma[f.key], s2)
        for k, vec in zip(f.stages, st.moved(lay, data, f), strict=True):
            solver.constraints_set(int(k), f.field, vec)
    data[1] = 0.0
    return Sigma
