r"""GP predictions for all stages in a fixed, small number of BLAS calls, on buffers
allocated once.

``ng`` independent GPs (output ``j``: weights :math:`w_j = 1/\ell_j^2 \in \mathbb{R}^d`,
output scale :math:`\sigma_j^2`) share ``n`` kernel points :math:`x_m` (training inputs,
or inducing inputs for the subset of regressors). With the centred inputs
:math:`\tilde x = x - c` (``c``: the points' mean) the exponent of the RBF kernel is

.. math::
   \log k_j(x_*, x_m) = \log\sigma_j^2 - \tfrac12 \sum_d w_{jd} (\tilde x_{*d} - \tilde x_{md})^2
   = \hat x_*^\top q_{jm},\qquad
   \hat x_* = [\tilde x_*,\; \tilde x_*^2,\; 1],\quad
   q_{jm} = [w_j \circ \tilde x_m,\; -\tfrac12 w_j,\;
   \log\sigma_j^2 - \tfrac12 w_j^\top \tilde x_m^2]

(squares elementwise; for Matérn the same product without :math:`\log\sigma_j^2` is
:math:`-r^2/2`). So **one GEMM** :math:`\hat X_* (N, 2d+1) \cdot Q (2d+1, n_g n)` gives the
exponents of all outputs and stages; the training side :math:`Q` is computed once per
training set (:class:`Terms`). Then, per output (the stored layout makes every block
contiguous, so the BLAS calls take no copies):

- ``exp`` in place over all outputs at once (torch's vectorized ``exp`` on the same
  memory when torch is loaded: about 2.5 times numpy's);
- **one GEMM** :math:`H_j = K_j\,[\alpha_j,\; \alpha_j \circ \tilde x] : (N, 1+d)` gives the
  mean :math:`m_j + K_j \alpha_j` and, with the RBF's :math:`\partial k/\partial x_* =
  -k\, w \circ (x_* - x_m)`, the gradient :math:`w_j \circ (H_{j,1:} - \tilde x_* H_{j,0})`
  (Matérn: the same GEMM on :math:`\Phi_j = k'(r)/r` gives the gradient
  :math:`w_j \circ (\tilde x_* H^\Phi_{j,0} - H^\Phi_{j,1:})`, and a GEMV the mean);
- **one triangular solve** :math:`V_j = K_j U_j^{-1}` (BLAS ``trsm``, in place; ``U_j``
  upper, :math:`U_j^\top U_j = K_j(X, X) + \sigma_{n,j}^2 I` for the exact GP,
  :math:`U_j = R_j^\top` for the subset of regressors) and the variance
  :math:`c_{0,j} + c_{1,j} \lVert V_{j,i}\rVert^2` (exact: :math:`c_0 = \sigma_j^2`,
  :math:`c_1 = -1`; SoR: :math:`c_0 = 0`, :math:`c_1 = \sigma_{n,j}^2`);
- optionally (the DTC variance of the inducing-point GP) **a second triangular solve** on
  the result, :math:`W_j = V_j U_{2,j}^{-1}`, and the variance
  :math:`c_{0,j} + c_{1,j} \lVert V_{j,i}\rVert^2 + c_{2,j} \lVert W_{j,i}\rVert^2`
  (DTC: :math:`U_j = L_{Z,j}^\top`, :math:`U_{2,j} = L_{B,j}^\top`,
  :math:`c_0 = \sigma_j^2`, :math:`c_1 = -1`, :math:`c_2 = \sigma_{n,j}^2`; see
  :mod:`l4acados.models.gp._posterior`).

The stage inputs reach the kernel through an :class:`InputMap` (feature selection and
``active_dims`` composed into one index list or one matrix), and the gradient leaves
through it (the chain rule :math:`\partial\mu/\partial z = \partial\mu/\partial x\, C`),
so the model's Jacobian ``(N, ng, nz)`` is written directly. Everything a call needs that
does not depend on the stage inputs (buffers, views, argument tuples of the BLAS calls)
is built once per ``(N, terms)`` and reused (:class:`Plan`); BLAS is called through
scipy's low-level wrappers (``scipy.linalg.blas.dgemm`` / ``dtrsm``, positional
arguments: about 0.5 µs per call).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.blas import dgemm as _dgemm
from scipy.linalg.blas import dtrsm as _dtrsm

__all__ = ["InputMap", "Plan", "Terms", "build_terms", "cross_one"]

_SQRT3 = float(np.sqrt(3.0))
_SQRT5 = float(np.sqrt(5.0))
#: the kernels of the compiled whole prediction (``_native.l4a_gp_predict``), by its code
_FUSED_FAMILY = {"rbf": 0, "matern12": 1, "matern32": 2, "matern52": 3}
#: Matérn 1/2: below this ``r^2`` (the GEMM's) ``r`` is taken from the differences
#: (``L4A_NEAR2`` of ``_native.l4a_gp_predict``)
NEAR_R2 = 1e-6
#: ... and ``r = 0`` (the same point up to rounding) where the differences give
#: ``r^2 <= SAME_R2 (1 + |x~|^2_w)`` (``L4A_SAME2``)
SAME_R2 = 1e-24


@dataclass(frozen=True)
class InputMap:
    """Stage inputs ``z (N, nz)`` to kernel inputs ``(N, d)`` and back for the gradient.

    Exactly one of ``cols`` (a slice: a contiguous block of ``z``), ``index`` (``d``
    indices into ``z``, no repeats) or ``matrix`` (``C: (d, nz)``, kernel input ``C z``)
    is set.
    """

    nz: int
    d: int
    cols: slice | None = None
    index: np.ndarray | None = None
    matrix: np.ndarray | None = None

    @classmethod
    def compose(cls, nz: int, selector_matrix: np.ndarray | None,
                selector_index: np.ndarray | None, active_dims: np.ndarray | None
                ) -> InputMap:
        """The map of a feature selector (``S: (nf, nz)``, its indices if a pure selection;
        both ``None``: ``features = z``) followed by the kernel's ``active_dims``."""
        if selector_matrix is None:
            idx = np.arange(nz) if active_dims is None else np.asarray(active_dims, np.intp)
        elif selector_index is not None:
            idx = np.asarray(selector_index, np.intp)
            if active_dims is not None:
                idx = idx[np.asarray(active_dims, np.intp)]
        else:
            s = np.asarray(selector_matrix, np.float64)
            if active_dims is not None:
                s = s[np.asarray(active_dims, np.intp)]
            return cls(nz, s.shape[0], matrix=np.ascontiguousarray(s))
        d = idx.size
        if np.unique(idx).size != d:  # repeated inputs: the chain rule sums, a matrix does it
            return cls(nz, d, matrix=np.eye(nz)[idx])
        if d and np.all(np.diff(idx) == 1):
            return cls(nz, d, cols=slice(int(idx[0]), int(idx[0]) + d))
        return cls(nz, d, index=idx)


@dataclass
class Terms:
    """What a prediction needs from the kernel points, per output ``j`` (module docstring).

    ``qt: (ng*n, 2d+1)`` the rows :math:`q_{jm}`; ``abt: (ng, 1+d, n)`` the rows
    :math:`\\alpha_j` and :math:`\\alpha_j \\circ \\tilde x_{:,k}`; ``u: (ng, n, n)`` upper
    factors (C-contiguous), ``None`` without variances; ``c0, c1 (ng,)`` the variance
    coefficients; ``mean (ng,)`` the prior means; ``u2: (ng, n, n)`` upper factors of an
    optional second solve on ``K U^{-1}`` with coefficients ``c2 (ng,)`` (``None``: none).
    """

    family: str
    n: int
    centre: np.ndarray
    w: np.ndarray
    s2: np.ndarray
    qt: np.ndarray
    abt: np.ndarray
    u: np.ndarray | None
    c0: np.ndarray
    c1: np.ndarray
    mean: np.ndarray
    version: int = 0
    #: where ``qt``, ``abt`` and ``u`` live (``(n, buffer ids)``); terms with the same
    #: layout and hyperparameters can run on one :class:`Plan` (``None``: never shared)
    layout: tuple | None = None
    u2: np.ndarray | None = None
    c2: np.ndarray | None = None


def build_terms(family: str, xa: np.ndarray, lengthscale: np.ndarray, s2: np.ndarray,
                alpha: np.ndarray, u: np.ndarray | None, c0: np.ndarray, c1: np.ndarray,
                mean: np.ndarray, *, qt_out: np.ndarray | None = None,
                abt_out: np.ndarray | None = None, centre: np.ndarray | None = None,
                version: int = 0, layout: tuple | None = None,
                u2: np.ndarray | None = None, c2: np.ndarray | None = None) -> Terms:
    """:class:`Terms` for kernel points ``xa: (n, d)`` (the kernel's inputs), weights
    ``alpha: (ng, n)``; ``qt_out`` / ``abt_out``: flat buffers to write into (at least
    ``ng n (2d+1)`` and ``ng n (1+d)`` long), else new arrays; ``u2``, ``c2``: the
    optional second solve of the variance (:class:`Terms`). ``O(ng n d)``."""
    ng, d = lengthscale.shape
    n = xa.shape[0]
    if centre is None:
        centre = xa.mean(axis=0) if n else np.zeros(d)
    w = 1.0 / (lengthscale * lengthscale)
    xt = xa - centre  # (n, d)
    qt = (np.empty(ng * n * (2 * d + 1)) if qt_out is None else
          qt_out[:ng * n * (2 * d + 1)]).reshape(ng, n, 2 * d + 1)
    np.multiply(xt[None, :, :], w[:, None, :], out=qt[:, :, :d])
    qt[:, :, d:2 * d] = -0.5 * w[:, None, :]
    np.einsum("gnd,nd->gn", qt[:, :, :d], xt, out=qt[:, :, 2 * d])
    qt[:, :, 2 * d] *= -0.5
    if family == "rbf":
        with np.errstate(divide="ignore"):
            qt[:, :, 2 * d] += np.log(s2)[:, None]
    abt = (np.empty(ng * (1 + d) * n) if abt_out is None else
           abt_out[:ng * (1 + d) * n]).reshape(ng, 1 + d, n)
    abt[:, 0, :] = alpha
    np.multiply(alpha[:, None, :], xt.T[None, :, :], out=abt[:, 1:, :])
    return Terms(family, n, np.asarray(centre, np.float64), w, np.asarray(s2, np.float64),
                 qt.reshape(ng * n, 2 * d + 1), abt, u, np.asarray(c0, np.float64),
                 np.asarray(c1, np.float64), np.asarray(mean, np.float64), version, layout,
                 u2, None if c2 is None else np.asarray(c2, np.float64))


def cross_one(terms: Terms, xa: np.ndarray) -> np.ndarray:
    """Kernel values ``k_j(x, x_m): (ng, n)`` of one point (its kernel inputs ``xa: (d,)``)
    with the terms' points: one GEMV (``q_{jm}^T \\hat x``) and the kernel function."""
    d = xa.shape[0]
    xh = np.empty(2 * d + 1)
    np.subtract(xa, terms.centre, out=xh[:d])
    np.multiply(xh[:d], xh[:d], out=xh[d:2 * d])
    xh[2 * d] = 1.0
    e = terms.qt @ xh
    ng = terms.mean.shape[0]
    if terms.family == "rbf":
        return np.exp(e, out=e).reshape(ng, terms.n)
    r = np.sqrt(np.maximum(-2.0 * e, 0.0)).reshape(ng, terms.n)
    s2 = terms.s2[:, None]
    if terms.family == "matern12":
        return s2 * np.exp(-r)
    if terms.family == "matern32":
        return s2 * (1.0 + _SQRT3 * r) * np.exp(-_SQRT3 * r)
    return s2 * (1.0 + _SQRT5 * r + (5.0 / 3.0) * r * r) * np.exp(-_SQRT5 * r)


def _torch_view(a: np.ndarray):
    """A torch tensor on the memory of ``a`` if torch is loaded (for its fast ``exp``)."""
    torch = sys.modules.get("torch")
    if torch is None:
        return None
    try:
        return torch.from_numpy(a)
    except Exception:  # pragma: no cover - an unusual torch build
        return None


@dataclass
class Plan:
    """Buffers, views and BLAS argument tuples for ``N`` stages and one :class:`Terms`.

    Built by :meth:`build` (once per ``N`` and training set; a few dozen µs), run by
    :meth:`run` (the per-call work only).
    """

    terms: Terms
    imap: InputMap
    N: int
    xht: np.ndarray = field(repr=False)  # (2d+1, N): [x~; x~^2; 1]
    e: np.ndarray = field(repr=False)  # (ng*n, N): exponent, kernel, then V (in place)
    h: np.ndarray = field(repr=False)  # (ng, 1+d, N)
    tmp: np.ndarray = field(repr=False)  # (ng, d, N)
    q: np.ndarray = field(repr=False)  # (ng, N)
    phi: np.ndarray | None = field(repr=False)  # Matérn: (ng*n, N)
    r: np.ndarray | None = field(repr=False)  # Matérn: (ng*n, N)
    hphi: np.ndarray | None = field(repr=False)  # Matérn: (ng, 1+d, N)
    gemm_e: tuple = field(repr=False)
    gemm_h: list = field(repr=False)
    gemm_hphi: list = field(repr=False)
    trsm: list = field(repr=False)
    trsm2: list = field(repr=False)  # the optional second solve (Terms.u2)
    e_torch: object = field(repr=False)
    w3: np.ndarray = field(repr=False)  # (ng, d, 1)
    c0: np.ndarray = field(repr=False)  # (ng, 1)
    c1: np.ndarray = field(repr=False)  # (ng, 1)
    s2: np.ndarray = field(repr=False)  # (ng, 1)
    c2: np.ndarray | None = field(repr=False, default=None)  # (ng, 1)

    #: the compiled elementwise work after the BLAS calls (l4acados.models.gp._native:
    #: value, Jacobian for index maps, variance), set up at the first run
    #: (:meth:`_setup_compiled`; instance attributes, not fields): ``None`` before,
    #: ``False`` for the numpy assembly
    asm = None
    #: the compiled whole prediction (RBF, Matérn; index maps; ``_native.l4a_gp_predict``) or
    #: ``None``; its argument arrays per (jacobian, variance, clamp, noise) in the instance
    #: attribute ``fused_args``
    fused = None

    @classmethod
    def build(cls, terms: Terms, imap: InputMap, N: int,
              workspace: dict[str, np.ndarray] | None = None) -> Plan:
        """``workspace``: named flat buffers reused across plans (grown when too small)."""
        ng = terms.mean.shape[0]
        n, d = terms.n, imap.d
        ws = {} if workspace is None else workspace

        def buf(name: str, size: int) -> np.ndarray:
            a = ws.get(name)
            if a is None or a.size < size:
                a = np.empty(max(size, 1))
                ws[name] = a
            return a[:size]

        xht = np.empty((2 * d + 1, N))
        xht[2 * d] = 1.0
        e = buf("e", ng * n * N).reshape(ng * n, N)
        h = np.empty((ng, 1 + d, N))
        matern = terms.family != "rbf"
        phi = buf("phi", ng * n * N).reshape(ng * n, N) if matern else None
        r = buf("r", ng * n * N).reshape(ng * n, N) if matern else None
        hphi = np.empty((ng, 1 + d, N)) if matern else None
        blocks = [e[j * n:(j + 1) * n] for j in range(ng)]
        gemm_e = (1.0, xht.T, terms.qt.T, 0.0, e.T, 0, 0, 1)
        gemm_h = [(1.0, blocks[j].T, terms.abt[j].T, 0.0, h[j].T, 0, 0, 1) for j in range(ng)]
        gemm_hphi = []
        if matern:
            pblocks = [phi[j * n:(j + 1) * n] for j in range(ng)]
            gemm_hphi = [(1.0, pblocks[j].T, terms.abt[j].T, 0.0, hphi[j].T, 0, 0, 1)
                         for j in range(ng)]
        trsm = [] if terms.u is None else [
            (1.0, terms.u[j].T, blocks[j].T, 1, 1, 1, 0, 1) for j in range(ng)]
        trsm2 = [] if terms.u is None or terms.u2 is None else [
            (1.0, terms.u2[j].T, blocks[j].T, 1, 1, 1, 0, 1) for j in range(ng)]
        return cls(terms, imap, N, xht, e, h, np.empty((ng, d, N)), np.empty((ng, N)), phi, r,
                   hphi, gemm_e, gemm_h, gemm_hphi, trsm, trsm2, _torch_view(e),
                   terms.w[:, :, None].copy(), terms.c0[:, None].copy(),
                   terms.c1[:, None].copy(), terms.s2[:, None].copy(),
                   None if terms.c2 is None else terms.c2[:, None].copy())

    def _setup_compiled(self) -> object:
        """The compiled assembly (``False``: numpy) for this plan, its output buffer
        ``obuf`` (value, Jacobian, covariance) and the arrays its arguments point to."""
        from l4acados.models.gp import _native

        terms, imap, N = self.terms, self.imap, self.N
        ng = terms.mean.shape[0]
        # index maps only; the whole prediction in one call where scipy's BLAS
        # entry points are at hand (``fused``), else the assembly after the BLAS calls,
        # for the variance c0 + c1 |V|^2 only (a variance with more terms, e.g. a second
        # solve ``terms.u2``, keeps the numpy assembly)
        plain_variance = getattr(terms, "u2", None) is None
        lib = _native.library() if imap.matrix is None else None
        blas = _native.blas_pointers() if lib is not None and terms.family in _FUSED_FAMILY \
            else None
        self.fused = None
        if lib is None or (blas is None and not plain_variance):
            self.asm = False
            return False
        self.obuf = np.zeros(N * ng * (1 + imap.nz + ng))  # value, jacobian, covariance
        index = np.ascontiguousarray(
            imap.index if imap.index is not None else
            np.arange(imap.cols.start, imap.cols.stop), dtype=np.int64)
        self.asm_keep = (index, terms.mean.astype(np.float64).copy())
        self.asm_args: dict = {}
        self.asm = lib.l4a_gp_assemble
        self.asm_variance_only_plain = not plain_variance
        if blas is not None:
            self.fused = lib.l4a_gp_predict
            self.fused_blas = blas
            self.fused_q = np.empty(2 * N)
            self.fused_args = {}
            self.fused_centre = np.array(terms.centre, dtype=np.float64)
            self.fused_terms = terms
        return self.asm

    def _fused_args(self, jacobian: bool, variance: bool, min_variance: float,
                    noise: np.ndarray | None) -> tuple | None:
        """The arguments of the compiled whole prediction (``_native.l4a_gp_predict``):
        the int64 argument array, the doubles and the arrays they point to; ``None``
        where it does not apply (a variance without factors, a buffer not contiguous)."""
        from l4acados.models.gp._native import address as a

        t = self.terms
        ng, d, N, nz, n = t.mean.shape[0], self.imap.d, self.N, self.imap.nz, t.n
        u, u2 = t.u, getattr(t, "u2", None)
        if variance and u is None:
            return None
        need = [(t.qt, (ng * n, 2 * d + 1)), (t.abt, (ng, 1 + d, n))]
        need += [(x, (ng, n, n)) for x in (u, u2) if x is not None]
        for arr, shape in need:
            if arr.shape != shape or arr.dtype != np.float64 or not arr.flags.c_contiguous:
                return None
        index, mean = self.asm_keep
        noise_c = None if noise is None else np.ascontiguousarray(noise, np.float64).copy()
        c2 = None if u2 is None else np.ascontiguousarray(t.c2, np.float64)
        gemm, trsm = self.fused_blas
        # pointers into the plan's own copies (centre: refreshed in _run_fused when the
        # terms change on the same buffers) and the terms' buffers (kept by that rule)
        args = np.array([ng, n, N, d, nz, int(jacobian), int(variance), a(index),
                         a(self.fused_centre), a(self.xht), a(t.qt), a(self.e), a(t.abt),
                         a(self.h), 0 if u is None else a(u), a(self.w3), a(mean), a(self.c0),
                         a(self.c1), 0 if noise_c is None else a(noise_c), a(self.fused_q),
                         a(self.obuf), gemm, trsm, 0 if u2 is None else a(u2),
                         0 if c2 is None else a(c2), _FUSED_FAMILY[t.family],
                         0 if self.phi is None else a(self.phi),
                         0 if self.hphi is None else a(self.hphi), a(self.s2)],
                        dtype=np.int64)
        f = np.array([float(min_variance)])
        return (a(args), a(f)), (args, f, noise_c, c2)

    def _assemble_args(self, jacobian: bool, variance: bool, min_variance: float,
                       noise: np.ndarray | None) -> tuple[tuple, np.ndarray | None]:
        """The argument tuple of the compiled assembly (addresses taken once per flags) and
        the noise copy it points to (kept alive with it)."""
        from l4acados.models.gp._native import address as a

        t, ng, d, N, nz = self.terms, self.terms.mean.shape[0], self.imap.d, self.N, \
            self.imap.nz
        nv = N * ng
        index, mean = self.asm_keep
        noise_c = None if noise is None else np.ascontiguousarray(noise, np.float64).copy()
        hg = (self.h if t.family == "rbf" else self.hphi) if jacobian else None
        ob = a(self.obuf)
        args = (ng, t.n, N, d, nz, a(self.h), None if hg is None else a(hg),
                1.0 if t.family == "rbf" else -1.0, a(self.xht), a(self.w3), a(mean),
                a(index), a(self.e) if variance else None, a(self.c0), a(self.c1),
                float(min_variance), None if noise_c is None else a(noise_c), a(self.q), ob,
                ob + 8 * nv if jacobian else None,
                ob + 8 * (nv + N * ng * nz) if variance else None)
        return args, noise_c

    def matches(self, terms: Terms, imap: InputMap, N: int) -> bool:
        return self.terms is terms and self.imap is imap and self.N == N

    # --- the call -------------------------------------------------------------------------

    def _inputs(self, z: np.ndarray) -> None:
        """``xht[:d] = (C z - c)^T``, ``xht[d:2d] = xht[:d]^2``."""
        im, d, xht = self.imap, self.imap.d, self.xht
        centre = self.terms.centre[:, None]
        if im.cols is not None:
            np.subtract(z[:, im.cols].T, centre, out=xht[:d])
        elif im.index is not None:
            np.subtract(z.T[im.index], centre, out=xht[:d])
        else:
            np.matmul(im.matrix, z.T, out=xht[:d])
            xht[:d] -= centre
        np.multiply(xht[:d], xht[:d], out=xht[d:2 * d])

    def _kernel_rbf(self) -> None:
        if self.e_torch is not None:
            self.e_torch.exp_()
        else:
            np.exp(self.e, out=self.e)

    def _kernel_matern(self, gradient: bool) -> None:
        """``e <- k``, ``phi <- k'(r)/r`` (if ``gradient``), from ``e = -r^2/2``."""
        ng, n = self.terms.mean.shape[0], self.terms.n
        e, r, phi = self.e, self.r, self.phi
        e *= -2.0
        np.maximum(e, 0.0, out=e)  # r^2 >= 0
        np.sqrt(e, out=r)
        fam = self.terms.family
        s2 = self.s2[:, :, None]
        e3, p3 = e.reshape(ng, n, -1), phi.reshape(ng, n, -1)
        if fam == "matern12":
            near = self._near_matern12(e, r)
            np.negative(r, out=e)
            np.exp(e, out=e)
            e3 *= s2
            if gradient:
                with np.errstate(divide="ignore", invalid="ignore"):
                    np.divide(e, r, out=phi)
                phi *= -1.0
                if near is not None:  # their terms from the differences (run)
                    phi[near] = 0.0
            return
        c = _SQRT3 if fam == "matern32" else _SQRT5
        np.multiply(r, -c, out=phi)
        np.exp(phi, out=phi)
        p3 *= s2  # phi = s2 exp(-c r)
        if fam == "matern32":
            np.multiply(r, c, out=e)
            e += 1.0
            e *= phi  # k = (1 + c r) s2 exp(-c r)
            if gradient:
                phi *= -3.0
            return
        # Matérn 5/2: k = (1 + c r + 5/3 r^2) s2 exp(-c r), phi = -5/3 (1 + c r) s2 exp(-c r)
        e *= 5.0 / 3.0  # e held r^2
        r *= c
        r += 1.0  # r <- 1 + c r
        e += r
        e *= phi
        if gradient:
            phi *= r
            phi *= -5.0 / 3.0

    #: Matérn 1/2: the entries of ``e`` near a kernel point at the last kernel evaluation,
    #: ``(rows, stages, r)`` (:meth:`_near_matern12`), or ``None``
    near = None

    def _near_matern12(self, r2: np.ndarray, r: np.ndarray) -> tuple | None:
        r"""Matérn 1/2 near a kernel point: ``r`` again from the differences where the
        GEMM's ``r2 (ng*n, N)`` is below ``NEAR_R2`` (its few-ulp error of
        :math:`|\tilde x|^2 w` moves ``r`` by ~1e-8 there; the kernel is ``e^{-r}``); the
        entries found (:attr:`near`), whose gradient terms :meth:`_near_jacobian` adds."""
        self.near = None
        rows, cols = np.nonzero(r2 < NEAR_R2)
        if rows.size == 0:
            return None
        t, d = self.terms, self.imap.d
        w = -2.0 * t.qt[rows, d:2 * d]  # (k, d)
        xs = self.xht[:d, cols].T
        diff = xs - t.qt[rows, :d] / w
        rr = np.einsum("kd,kd->k", w * diff, diff)
        rr[rr <= SAME_R2 * (1.0 + np.einsum("kd,kd->k", w * xs, xs))] = 0.0  # the same point
        r[rows, cols] = np.sqrt(rr)
        self.near = (rows, cols, diff)
        return rows, cols

    def _near_jacobian(self, jac: np.ndarray, k: np.ndarray) -> None:
        r"""Add the gradient terms :math:`\phi\,\alpha_m (\tilde x_* - \tilde x_m)`
        (times ``w``, through the input map) of the entries in :attr:`near` (their kernel
        values ``k``) to ``jac`` (``phi = -k/r``, 0 at ``r = 0``)."""
        rows, cols, diff = self.near
        t = self.terms
        ng, n = t.mean.shape[0], t.n
        r = self.r[rows, cols]
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(r > 0.0, -k / r, 0.0) * t.abt[rows // n, 0, rows % n]
        tmp = np.zeros((ng, self.imap.d, self.N))
        np.add.at(tmp, (rows // n, slice(None), cols), f[:, None] * diff)
        jac += self._jacobian(tmp, np.zeros_like(jac))

    def run(self, z: np.ndarray, *, jacobian: bool, variance: bool, min_variance: float,
            noise: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """``value (N, ng)``, ``jacobian (N, ng, nz)``, ``covariance (N, ng, ng)`` (diagonal;
        ``noise (ng,)`` added after the clamp at ``min_variance``), fresh arrays: C-contiguous
        consecutive views of one new flat buffer (``value.base``, so that one pass checks
        them all)."""
        t = self.terms
        ng, d, N, nz = t.mean.shape[0], self.imap.d, self.N, self.imap.nz
        nv, nj = N * ng, (N * ng * nz if jacobian else 0)
        asm = self.asm
        if asm is None:
            asm = self._setup_compiled()
        if self.fused is not None:
            out = self._run_fused(z, jacobian, variance, min_variance, noise)
            if out is not None:
                return out
            if self.asm_variance_only_plain and variance:
                asm = False  # a second solve: the numpy assembly
        self._inputs(z)
        _dgemm(*self.gemm_e)
        rbf = t.family == "rbf"
        if rbf:
            self._kernel_rbf()
        else:
            self._kernel_matern(jacobian)
        h = self.h
        for args in self.gemm_h:
            _dgemm(*args)
        if asm is not False:
            if rbf or self.near is None or not jacobian:
                return self._run_compiled(jacobian, variance, min_variance, noise)
            k_near = self.e[self.near[0], self.near[1]]  # (the solve overwrites e)
            value, jac, cov = self._run_compiled(jacobian, variance, min_variance, noise)
            self._near_jacobian(jac, k_near)
            return value, jac, cov
        buf = np.zeros(nv + nj + (N * ng * ng if variance else 0))
        value = buf[:nv].reshape(N, ng)
        np.add(h[:, 0, :].T, t.mean, out=value)
        jac = None
        if jacobian:
            tmp = self.tmp
            if rbf:
                hg = h
            else:
                for args in self.gemm_hphi:
                    _dgemm(*args)
                hg = self.hphi
            np.multiply(self.xht[None, :d, :], hg[:, :1, :], out=tmp)
            if rbf:
                np.subtract(hg[:, 1:, :], tmp, out=tmp)
            else:
                np.subtract(tmp, hg[:, 1:, :], out=tmp)
            jac = self._jacobian(tmp, buf[nv:nv + nj].reshape(N, ng, nz))
            if not rbf and self.near is not None:
                self._near_jacobian(jac, self.e[self.near[0], self.near[1]])
        cov = None
        if variance:
            for args in self.trsm:
                _dtrsm(*args)
            q = self.q
            e3 = self.e.reshape(ng, t.n, N)
            np.einsum("gmi,gmi->gi", e3, e3, out=q)
            cov = buf[nv + nj:].reshape(N, ng, ng)
            diag = cov.reshape(N, ng * ng)[:, ::ng + 1].T  # (ng, N) view
            np.multiply(q, self.c1, out=diag)
            np.add(diag, self.c0, out=diag)
            if self.trsm2:  # W = V U2^{-1} in place, + c2 ||W||^2
                for args in self.trsm2:
                    _dtrsm(*args)
                np.einsum("gmi,gmi->gi", e3, e3, out=q)
                q *= self.c2
                diag += q
            np.maximum(diag, min_variance, out=diag)
            if noise is not None:
                np.add(diag, noise[:, None], out=diag)
        return value, jac, cov

    def _run_fused(self, z: np.ndarray, jacobian: bool, variance: bool, min_variance: float,
                   noise: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None] | None:
        """The whole prediction in one compiled call (``None``: not applicable here)."""
        if self.fused_terms is not self.terms:  # new terms on the same buffers
            self.fused_centre[:] = self.terms.centre
            self.fused_terms = self.terms
        entry = self.fused_entry(jacobian, variance, min_variance, noise)
        if entry is None:
            return None
        if z.dtype != np.float64 or not z.flags.c_contiguous or \
                z.shape != (self.N, self.imap.nz):
            z = np.ascontiguousarray(z, dtype=np.float64).reshape(self.N, self.imap.nz)
        self.fused(*entry[0], z.__array_interface__["data"][0])
        return self._outputs(jacobian, variance)

    def fused_entry(self, jacobian: bool, variance: bool, min_variance: float,
                    noise: np.ndarray | None) -> tuple | None:
        """The compiled whole prediction's arguments for these flags (made once, kept in
        ``fused_args``; :meth:`_fused_args`), ``None`` where it does not apply."""
        key = (jacobian, variance, min_variance, None if noise is None else noise.tobytes())
        entry = self.fused_args.get(key, False)
        if entry is False:
            entry = self.fused_args[key] = self._fused_args(jacobian, variance, min_variance,
                                                            noise)
        return entry

    def adopt(self, terms: Terms | None) -> bool:
        """Take ``terms`` (new values on the buffers of this plan's terms, the same
        hyperparameters: equal ``layout``) in place of :attr:`terms`; ``False`` (nothing
        changed) where they are not such terms (a new plan is needed)."""
        if terms is self.terms:
            return True
        if terms is None or terms.layout is None or self.terms.layout != terms.layout:
            return False
        self.terms = terms
        if self.fused is not None and self.fused_terms is not terms:
            self.fused_centre[:] = terms.centre
            self.fused_terms = terms
        return True

    def _outputs(self, jacobian: bool, variance: bool
                 ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Value, Jacobian and covariance as views of one copy of ``obuf``."""
        ng, N, nz = self.terms.mean.shape[0], self.N, self.imap.nz
        nv, nj = N * ng, N * ng * nz
        out = self.obuf.copy()
        return (out[:nv].reshape(N, ng),
                out[nv:nv + nj].reshape(N, ng, nz) if jacobian else None,
                out[nv + nj:].reshape(N, ng, ng) if variance else None)

    def _run_compiled(self, jacobian: bool, variance: bool, min_variance: float,
                      noise: np.ndarray | None
                      ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """After the kernel's GEMMs: the Matérn gradient GEMMs, the solves and the compiled
        assembly into ``obuf``, handed out as views of one copy of it."""
        if jacobian and self.terms.family != "rbf":
            for args in self.gemm_hphi:
                _dgemm(*args)
        if variance:
            for args in self.trsm:
                _dtrsm(*args)
        key = (jacobian, variance, min_variance, None if noise is None else noise.tobytes())
        entry = self.asm_args.get(key)
        if entry is None:
            entry = self.asm_args[key] = self._assemble_args(jacobian, variance, min_variance,
                                                             noise)
        self.asm(*entry[0])
        return self._outputs(jacobian, variance)

    def _jacobian(self, tmp: np.ndarray, jac: np.ndarray) -> np.ndarray:
        """``tmp (ng, d, N)`` (gradient over the kernel inputs, before the weights) to the
        Jacobian, written into ``jac: (N, ng, nz)`` (zeros on entry)."""
        im = self.imap
        if im.matrix is not None:
            tmp *= self.w3
            np.matmul(tmp.transpose(2, 0, 1), im.matrix, out=jac)
            return jac
        if im.cols is not None and im.d == im.nz:
            np.multiply(tmp, self.w3, out=jac.transpose(1, 2, 0))
            return jac
        jt = jac.transpose(1, 2, 0)
        if im.cols is not None:
            np.multiply(tmp, self.w3, out=jt[:, im.cols, :])
        else:
            tmp *= self.w3
            jt[:, im.index, :] = tmp
        return jac
