r"""Compiled point changes of the online GP's Cholesky factors (C, through ``ctypes``).

The factors are the *upper* :math:`U_b^\top U_b = K_b + \sigma_b^2 I`, ``B`` of them stored
contiguously as ``(B, n, n)`` (row ``j`` of :math:`U_b` contiguous), with the carried
right-hand sides :math:`w_b = U_b^{-\top} r_b: (B, n)` (notation of
:mod:`l4acados.models.gp._cholesky`).

**Delete** point ``i`` (:math:`U_{33}'^\top U_{33}' = U_{33}^\top U_{33} + u_{23}u_{23}^\top`)
with Givens rotations (LINPACK's ``dchud``): rotation ``r`` combines row ``r`` of the
trailing block with the carried row :math:`x` (initially :math:`u_{23}^\top`),

.. math::
   \begin{bmatrix} U'_{r,r:} \\ x'_{r:} \end{bmatrix} =
   \begin{bmatrix} c & s \\ -s & c \end{bmatrix}
   \begin{bmatrix} U_{r,r:} \\ x_{r:} \end{bmatrix}, \qquad
   c = U_{rr}/\rho,\; s = x_r/\rho,\; \rho = \sqrt{U_{rr}^2 + x_r^2},

which zeroes :math:`x_r`; a product of orthogonal rotations, so the update is backward
stable (it is an *update*, never a downdate). The same rotations applied to
:math:`[w_3;\, w_2]` give the new :math:`w_3'`
(:math:`U_{33}'^\top w_3' = U_{33}^\top w_3 + u_{23} w_2`, as the rows of ``r`` stay
fixed). Each trailing row is read once and written one row up and one column left in the
same pass (the shift out of row and column ``i``); the rows above move their columns
right of ``i`` one to the left. :math:`\approx 3 m^2` flops and one pass over the factor
per output (``m = n - 1 - i``).

**Replace** (delete ``i``, append a new point as the last): after the delete, the new
column :math:`u = U'^{-\top} k` by forward substitution on the rows of :math:`U'`
(row-wise ``axpy``), :math:`\delta = \sqrt{\kappa - u^\top u}` and
:math:`w_{n} = (r_{new} - u^\top w)/\delta`. ``O(n^2)`` per output, in place, no
allocation.

The C source below is compiled once per machine (compiler, flags and source hashed) into
``<cache>/native/<key>/`` of l4acados' cache directory (:func:`l4acados._acados.cache_root`,
``$L4ACADOS_CACHE_DIR``), under a file lock; never into the working directory or
site-packages. Without a C compiler (or with ``L4ACADOS_GP_NATIVE=0``) :func:`library`
returns ``None``, says why in the log once, and the callers use the numpy versions of
:mod:`l4acados.models.gp._cholesky`.
"""

from __future__ import annotations

import ctypes
import logging
import os
import subprocess

import numpy as np

from l4acados._native_call import compile_once, compiler

__all__ = ["Scratch", "address", "library"]

_log = logging.getLogger(__name__)

SOURCE = r"""
#include <math.h>
#include <string.h>

/* an AVX2 clone of a loop where the compiler makes one (GCC on x86-64 Linux; the loader
   picks it at run time): the same operations in the same order (no FMA contraction
   under -std=c99), so the same results as the default version; used where it pays
   (the exp loop: 2.5x, its table lookups become gathers) */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define L4A_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define L4A_CLONES
#endif

/* an AVX2 + FMA version of the exp loop written with intrinsics (GCC and clang on
   x86-64), taken at run time where the CPU has both (__builtin_cpu_supports) */
#if defined(__GNUC__) && defined(__x86_64__)
#define L4A_VEXP_AVX2 1
#include <immintrin.h>
#endif

/* dst = c src + s x, x = c x - s src (dst lies before src: no overlap) */
static void rotate(double *restrict dst, const double *restrict src, double *restrict x,
                   int len, double c, double s)
{
    int j;
    for (j = 0; j < len; j++) {
        double uj = src[j], xj = x[j];
        dst[j] = c * uj + s * xj;
        x[j] = c * xj - s * uj;
    }
}

/* Drop row and column i of the upper factor U (n x n, row-major) and restore
   U^T U by Givens rotations with the old row i (module docstring); the result is the
   leading (n-1) x (n-1) block (leading dimension n). w (length n, or NULL): the carried
   right-hand side, its first n-1 entries become the new one. x: n doubles of scratch. */
static void delete_one(int n, int i, double *restrict U, double *restrict w,
                       double *restrict x)
{
    int m = n - 1 - i, r, j;  /* new row r of the trailing block: old row r + 1 */
    double rho = w ? w[i] : 0.0;
    for (j = 0; j < m; j++)
        x[j] = U[(size_t)i * n + i + 1 + j];
    for (r = 0; r < i; r++)
        memmove(U + (size_t)r * n + i, U + (size_t)r * n + i + 1,
                (size_t)(n - 1 - i) * sizeof(double));
    for (r = i; r < n - 1; r++) {
        double *dst = U + (size_t)r * n + r;              /* new row r from column r */
        const double *src = U + (size_t)(r + 1) * n + r + 1;  /* old row r + 1 */
        double *xr = x + (r - i);
        int len = n - 1 - r;
        double a = src[0], b = xr[0];
        double h = hypot(a, b);
        double c = a / h, s = b / h;
        dst[0] = h;
        rotate(dst + 1, src + 1, xr + 1, len - 1, c, s);
        if (w) {
            double wr = w[r + 1];
            w[r] = c * wr + s * rho;
            rho = c * rho - s * wr;
        }
    }
}

int l4a_chol_delete(int nb, int n, int i, double *U, double *w, double *work)
{
    int b;
    for (b = 0; b < nb; b++)
        delete_one(n, i, U + (size_t)b * n * n, w ? w + (size_t)b * n : 0, work);
    return 0;
}

/* Delete point i, then append the new point as the last one: k (nb x n) are its
   cross-covariances with the *old* points (entry i is skipped), kappa (nb) its prior
   variance plus noise, rnew (nb) its target minus the prior mean. Returns 0, or 1 + b
   when the Schur complement of output b is not positive (U is then left changed).

   One pass over each factor: row j of U' is final as soon as the delete has made it (the
   shift of a row above i, the rotation of a row from i on), and the forward substitution
   U'^T u = k (row-wise: u_j = t_j / U'_jj, t_l -= u_j U'_jl for l > j) takes it right
   then, in the same loop over its columns. The same operations in the same order as the
   delete (delete_one) followed by the substitution, so the same results, with the rows
   read once instead of twice (the factors of D = 1000 do not fit in the caches). */
L4A_CLONES
int l4a_chol_replace(int nb, int n, int i, double *U, const double *k,
                     const double *kappa, double *w, const double *rnew, double *work)
{
    int b, j, l, r;
    for (b = 0; b < nb; b++) {
        double *Ub = U + (size_t)b * n * n, *wb = w + (size_t)b * n;
        const double *kb = k + (size_t)b * n;
        double *t = work, *x = work + n, d2, dot, rho = wb[i];
        int m = n - 1 - i;
        for (j = 0; j < n - 1; j++)
            t[j] = kb[j < i ? j : j + 1];
        for (j = 0; j < m; j++)
            x[j] = Ub[(size_t)i * n + i + 1 + j];
        for (r = 0; r < i; r++) {  /* rows above i: columns right of i one to the left */
            double *row = Ub + (size_t)r * n, ur;
            memmove(row + i, row + i + 1, (size_t)m * sizeof(double));
            ur = t[r] / row[r];
            t[r] = ur;
            for (l = r + 1; l < n - 1; l++)
                t[l] -= ur * row[l];
        }
        for (r = i; r < n - 1; r++) {  /* rows from i on: rotation r with the old row i */
            double *dst = Ub + (size_t)r * n + r;              /* new row r from column r */
            const double *src = Ub + (size_t)(r + 1) * n + r + 1;  /* old row r + 1 */
            double *xr = x + (r - i), *tr = t + r;
            int len = n - 1 - r;
            double a = src[0], bb = xr[0];
            double h = hypot(a, bb);
            double c = a / h, s = bb / h, ur = tr[0] / h, wr = wb[r + 1];
            dst[0] = h;
            tr[0] = ur;
            for (l = 1; l < len; l++) {
                double uj = src[l], xj = xr[l], dj = c * uj + s * xj;
                dst[l] = dj;
                xr[l] = c * xj - s * uj;
                tr[l] -= ur * dj;
            }
            wb[r] = c * wr + s * rho;
            rho = c * rho - s * wr;
        }
        d2 = kappa[b];
        dot = 0.0;
        for (j = 0; j < n - 1; j++) {
            d2 -= t[j] * t[j];
            dot += t[j] * wb[j];
        }
        if (!(d2 > 0.0))
            return 1 + b;
        d2 = sqrt(d2);
        for (j = 0; j < n - 1; j++) {
            Ub[(size_t)j * n + n - 1] = t[j];
            Ub[(size_t)(n - 1) * n + j] = 0.0;
        }
        Ub[(size_t)(n - 1) * n + n - 1] = d2;
        wb[n - 1] = (rnew[b] - dot) / d2;
    }
    return 0;
}

/* a . b with four partial sums (no loop-carried latency chain) */
L4A_CLONES
static double dot(const double *restrict a, const double *restrict b, int n)
{
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    int l = 0;
    for (; l + 4 <= n; l += 4) {
        s0 += a[l] * b[l];
        s1 += a[l + 1] * b[l + 1];
        s2 += a[l + 2] * b[l + 2];
        s3 += a[l + 3] * b[l + 3];
    }
    for (; l < n; l++)
        s0 += a[l] * b[l];
    return (s0 + s1) + (s2 + s3);
}

/* After a change: alpha = U^{-1} w (back substitution on the rows of U) and the
   prediction terms of l4acados.models.gp._predict.build_terms for the kernel inputs
   xa (n x d): centre (d), qt (ng x n x (2d+1)), abt (ng x (1+d) x n); wts (ng x d) the
   inverse squared lengthscales, logs2 (ng) the log output scales (NULL: Matern, no
   log term). U (ng x n x n) upper, w and alpha (ng x n). */
void l4a_gp_changed(int ng, int n, int d, const double *U, const double *w, double *alpha,
                    const double *xa, const double *wts, const double *logs2,
                    double *centre, double *qt, double *abt)
{
    int g, j, l, q = 2 * d + 1;
    for (g = 0; g < ng; g++) {
        const double *Ug = U + (size_t)g * n * n;
        const double *wg = w + (size_t)g * n;
        double *ag = alpha + (size_t)g * n;
        for (j = n - 1; j >= 0; j--) {
            const double *row = Ug + (size_t)j * n;
            ag[j] = (wg[j] - dot(row + j + 1, ag + j + 1, n - 1 - j)) / row[j];
        }
    }
    for (l = 0; l < d; l++) {
        double m = 0.0;
        for (j = 0; j < n; j++)
            m += xa[(size_t)j * d + l];
        centre[l] = n ? m / n : 0.0;
    }
    for (g = 0; g < ng; g++) {
        const double *wg = wts + (size_t)g * d;
        const double *ag = alpha + (size_t)g * n;
        double *ab = abt + (size_t)g * (1 + d) * n;
        for (j = 0; j < n; j++) {
            double *row = qt + ((size_t)g * n + j) * q;
            double s = 0.0;
            for (l = 0; l < d; l++) {
                double t = xa[(size_t)j * d + l] - centre[l];
                row[l] = wg[l] * t;
                row[d + l] = -0.5 * wg[l];
                s += wg[l] * t * t;
                ab[(size_t)(1 + l) * n + j] = ag[j] * t;
            }
            row[2 * d] = -0.5 * s + (logs2 ? logs2[g] : 0.0);
            ab[j] = ag[j];
        }
    }
}

/* The elementwise work of a prediction after its BLAS calls
   (l4acados.models.gp._predict.Plan.run): value (N x ng) = mean + H[:, 0];
   jacobian (N x ng x nz, entries index[k] written) = sign w (Hg[1:] - x~ Hg[0])
   (sign +1 for RBF, -1 for Matern); variance max(c0 + c1 |V_i|^2, min_var) (+ noise)
   on the diagonal of cov (N x ng x ng). h, hg: (ng, 1+d, N); xht: (2d+1, N); V:
   (ng n, N); q: N doubles of scratch. hg, jac NULL: no Jacobian; V, cov NULL: no
   variance; noise NULL: none added. */
void l4a_gp_assemble(int ng, int n, int N, int d, int nz, const double *h,
                     const double *hg, double sign, const double *xht, const double *w,
                     const double *mean, const long long *index, const double *V,
                     const double *c0, const double *c1, double min_var,
                     const double *noise, double *q, double *value, double *jac,
                     double *cov)
{
    int g, i, k, m;
    for (g = 0; g < ng; g++) {
        const double *h0 = h + (size_t)g * (1 + d) * N;
        for (i = 0; i < N; i++)
            value[(size_t)i * ng + g] = h0[i] + mean[g];
    }
    if (hg && jac) {
        for (g = 0; g < ng; g++) {
            const double *g0 = hg + (size_t)g * (1 + d) * N;
            for (k = 0; k < d; k++) {
                const double *gk = g0 + (size_t)(1 + k) * N, *xk = xht + (size_t)k * N;
                double wk = sign * w[(size_t)g * d + k];
                double *jk = jac + (size_t)g * nz + index[k];
                for (i = 0; i < N; i++)
                    jk[(size_t)i * ng * nz] = wk * (gk[i] - xk[i] * g0[i]);
            }
        }
    }
    if (V && cov) {
        for (g = 0; g < ng; g++) {
            for (i = 0; i < N; i++)
                q[i] = 0.0;
            for (m = 0; m < n; m++) {
                const double *row = V + ((size_t)g * n + m) * N;
                for (i = 0; i < N; i++)
                    q[i] += row[i] * row[i];
            }
            for (i = 0; i < N; i++) {
                double v = c0[g] + c1[g] * q[i];
                if (v < min_var)
                    v = min_var;
                if (noise)
                    v += noise[g];
                cov[((size_t)i * ng + g) * ng + g] = v;
            }
        }
    }
}

/* ---- the whole prediction in one call (l4acados.models.gp._predict.Plan, RBF) ---- */

#include <stdint.h>

/* BLAS as scipy.linalg.cython_blas exports it (function pointers taken from its
   capsules at run time: no link-time BLAS) */
typedef void (*l4a_dgemm_t)(char *, char *, int *, int *, int *, double *, double *, int *,
                            double *, int *, double *, double *, int *);
typedef void (*l4a_dtrsm_t)(char *, char *, char *, char *, int *, int *, double *,
                            double *, int *, double *, int *);

/* e <- exp(e), m entries, branch-free so that the loop vectorizes (an AVX2 clone where
   the compiler makes one): x = k ln2/64 + r with k = round(64 x / ln2) (Cody-Waite,
   ln2/64 in two parts, |r| <= ln2/128), exp(x) = 2^(k >> 6) 2^((k & 63)/64) exp(r),
   exp(r) by its Taylor polynomial of degree 5 (truncation below 4e-17 relative), the
   64 powers 2^(j/64) from libm's exp2 once, 2^(k >> 6) from the exponent bits (k from
   the low bits of 64 x / ln2 + 1.5 2^52); about 2 ulp. 0 below -708 (the true value is
   under 3.3e-308), +inf above 709 (overflow a factor < 2.2 early), NaN stays NaN. */
static double l4a_exp2_64[64];
static volatile int l4a_exp2_ready = 0;

L4A_CLONES
static void vexp_loop(double *restrict e, long long m, const double *restrict T)
{
    const double c64 = 92.332482616893656877, shift = 6755399441055744.0;
    const double l2hi = 6.93147180369123816490e-01 / 64.0;
    const double l2lo = 1.90821492927058770002e-10 / 64.0;
    const int64_t shift_bits = 0x4338000000000000LL;
    long long i;
    for (i = 0; i < m; i++) {
        double x = e[i];
        double xc = x < -708.0 ? -708.0 : x;
        double t, k, r, p, y;
        union { double d; int64_t i; } ub, us;
        int64_t ki;
        xc = xc > 709.0 ? 709.0 : xc;
        t = xc * c64 + shift;
        k = t - shift;
        r = (xc - k * l2hi) - k * l2lo;
        ub.d = t;
        ki = ub.i - shift_bits;
        p = 1.0 / 120.0;
        p = p * r + 1.0 / 24.0;
        p = p * r + 1.0 / 6.0;
        p = p * r + 0.5;
        p = p * r + 1.0;
        p = p * r + 1.0;
        us.i = ((ki >> 6) + 1023) << 52;
        y = p * T[ki & 63] * us.d;
        y = x > 709.0 ? INFINITY : y;
        e[i] = x < -708.0 ? 0.0 : y;
    }
}

#ifdef L4A_VEXP_AVX2
/* vexp_loop on four entries at a time: the same reduction, table and bounds; the
   polynomial by Estrin's scheme with fused multiply-adds ((1 + r) + r^2 ((1/2 + r/6) +
   r^2 (1/24 + r/120)): a dependency chain of three instead of ten operations, which the
   loop's speed is bound by), the table read as one gather; results within an ulp of
   vexp_loop's (rounding of the fused operations), the same about 2 ulp from exp.
   NaN stays NaN: the clamps take the constant as their first operand (max/min return
   the second one where either is NaN) and only x < -708 (false for NaN) sets 0. */
__attribute__((target("avx2,fma")))
static void vexp_avx2(double *restrict e, long long m, const double *restrict T)
{
    const __m256d c64 = _mm256_set1_pd(92.332482616893656877);
    const __m256d shift = _mm256_set1_pd(6755399441055744.0);
    const __m256d l2hi = _mm256_set1_pd(6.93147180369123816490e-01 / 64.0);
    const __m256d l2lo = _mm256_set1_pd(1.90821492927058770002e-10 / 64.0);
    const __m256d lo = _mm256_set1_pd(-708.0), hi = _mm256_set1_pd(709.0);
    const __m256d one = _mm256_set1_pd(1.0), c2 = _mm256_set1_pd(0.5);
    const __m256d c3 = _mm256_set1_pd(1.0 / 6.0), c4 = _mm256_set1_pd(1.0 / 24.0);
    const __m256d c5 = _mm256_set1_pd(1.0 / 120.0), inf = _mm256_set1_pd(INFINITY);
    const __m256i shift_bits = _mm256_set1_epi64x(0x4338000000000000LL);
    const __m256i low6 = _mm256_set1_epi64x(63), bias = _mm256_set1_epi64x(1023LL * 64);
    long long i;
    for (i = 0; i + 4 <= m; i += 4) {
        __m256d x = _mm256_loadu_pd(e + i);
        __m256d xc = _mm256_min_pd(hi, _mm256_max_pd(lo, x));
        __m256d t = _mm256_fmadd_pd(xc, c64, shift);
        __m256d k = _mm256_sub_pd(t, shift);
        __m256d r = _mm256_fnmadd_pd(k, l2lo, _mm256_fnmadd_pd(k, l2hi, xc));
        __m256i ki = _mm256_sub_epi64(_mm256_castpd_si256(t), shift_bits);
        __m256d r2 = _mm256_mul_pd(r, r);
        __m256d q = _mm256_fmadd_pd(r2, _mm256_fmadd_pd(r, c5, c4), _mm256_fmadd_pd(r, c3, c2));
        __m256d p = _mm256_fmadd_pd(r2, q, _mm256_add_pd(r, one));
        __m256d tab = _mm256_i64gather_pd(T, _mm256_and_si256(ki, low6), 8);
        /* 2^(k >> 6) as (k + 1023 64) >> 6 in the exponent bits: k >= -65371 here, so
           the shift is of a positive number (AVX2 has no arithmetic 64-bit shift) */
        __m256i ex = _mm256_slli_epi64(_mm256_srli_epi64(_mm256_add_epi64(ki, bias), 6), 52);
        __m256d y = _mm256_mul_pd(_mm256_mul_pd(p, tab), _mm256_castsi256_pd(ex));
        y = _mm256_blendv_pd(y, inf, _mm256_cmp_pd(x, hi, _CMP_GT_OQ));
        y = _mm256_andnot_pd(_mm256_cmp_pd(x, lo, _CMP_LT_OQ), y);
        _mm256_storeu_pd(e + i, y);
    }
    if (i < m)
        vexp_loop(e + i, m - i, T);
}
#endif

/* 1: vexp_avx2, 0: vexp_loop, -1: not decided yet (the CPU's features at the first call) */
static volatile int l4a_vexp_kind = -1;

/* the exp loop l4a_vexp takes: 1 the AVX2 + FMA one (where compiled in and the CPU has
   both), 0 the portable one, -1 decided by the CPU; returns the one taken before (for
   tests comparing the two; -1 before the first call) */
int l4a_vexp_select(int kind)
{
    int old = l4a_vexp_kind;
#ifdef L4A_VEXP_AVX2
    __builtin_cpu_init();
    if (kind > 0 && !(__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")))
        kind = 0;
#else
    if (kind > 0)
        kind = 0;
#endif
    l4a_vexp_kind = kind;
    return old;
}

void l4a_vexp(double *e, long long m)
{
    if (!l4a_exp2_ready) {
        int j;
        for (j = 0; j < 64; j++)
            l4a_exp2_64[j] = exp2(j / 64.0);
        l4a_exp2_ready = 1;
    }
    if (l4a_vexp_kind < 0) {
#ifdef L4A_VEXP_AVX2
        __builtin_cpu_init();
        l4a_vexp_kind = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#else
        l4a_vexp_kind = 0;
#endif
    }
#ifdef L4A_VEXP_AVX2
    if (l4a_vexp_kind) {
        vexp_avx2(e, m, l4a_exp2_64);
        return;
    }
#endif
    vexp_loop(e, m, l4a_exp2_64);
}

/* Append a point as point n (of n + 1): k (nb x n) its cross-covariances with the n
   points (overwritten by the new column of the factor), kappa (nb) its prior variance
   plus noise, rnew (nb) its target minus the prior mean. U (nb factors n x n) and w
   (nb x n) move to the (n + 1) layout in place (the last factor first, each from its last
   row: every destination lies at or after its source) and get the new column, diagonal
   and entry. Returns 0, or 1 + b when the Schur complement of output b is not positive
   (then nothing is changed: the check comes before the move). */
static int chol_append(int nb, int n, double *U, double *k, const double *kappa,
                       double *w, const double *rnew, double *d2s)
{
    int b, j, l, m = n + 1;
    for (b = 0; b < nb; b++) {  /* U^T t = k in the old layout, t in place of k */
        const double *Ub = U + (size_t)b * n * n;
        double *t = k + (size_t)b * n, d2 = kappa[b];
        for (j = 0; j < n; j++) {
            const double *row = Ub + (size_t)j * n;
            double uj = t[j] / row[j];
            t[j] = uj;
            for (l = j + 1; l < n; l++)
                t[l] -= uj * row[l];
        }
        for (j = 0; j < n; j++)
            d2 -= t[j] * t[j];
        if (!(d2 > 0.0))
            return 1 + b;
        d2s[b] = d2;
    }
    for (b = nb - 1; b >= 0; b--) {
        double *Ub = U + (size_t)b * m * m;
        for (j = n - 1; j >= 0; j--)
            memmove(Ub + (size_t)j * m, U + (size_t)b * n * n + (size_t)j * n,
                    (size_t)n * sizeof(double));
        memmove(w + (size_t)b * m, w + (size_t)b * n, (size_t)n * sizeof(double));
    }
    for (b = 0; b < nb; b++) {
        double *Ub = U + (size_t)b * m * m, *wb = w + (size_t)b * m;
        const double *t = k + (size_t)b * n;
        double d = sqrt(d2s[b]), dot = 0.0;
        for (j = 0; j < n; j++) {
            Ub[(size_t)j * m + n] = t[j];
            Ub[(size_t)n * m + j] = 0.0;
            dot += t[j] * wb[j];
        }
        Ub[(size_t)n * m + n] = d;
        wb[n] = (rnew[b] - dot) / d;
    }
    return 0;
}

/* Replace point i of an exact RBF posterior by (xnew (d), ynew (ng)) in one call:
   its kernel values with the current points from the current terms (qt, centre: as
   l4acados.models.gp._predict.cross_one), the factor change of l4a_chol_replace, the
   shift of the points' rows (xb (n x d), yb (n x ng)) with the new point last, and the
   new alpha and terms of l4a_gp_changed. a: int64 arguments, addresses as integers:
   0 ng, 1 n, 2 d, 3 i, 4 U, 5 w, 6 alpha, 7 xb, 8 yb, 9 qt, 10 abt, 11 old centre (d),
   12 new centre (d), 13 wts, 14 logs2, 15 kappa (ng), 16 mean (ng), 17 k (ng n),
   18 rnew (ng), 19 work (2 n). Returns 0, or 1 + b as l4a_chol_replace (then U is
   changed, the points are not). i = -1: append the point instead, as point n of n + 1
   (chol_append; on failure nothing is changed; U, w, the buffers must hold n + 1). */
int l4a_gp_replace_point(const long long *a, const double *xnew, const double *ynew)
{
    int ng = (int)a[0], n = (int)a[1], d = (int)a[2], i = (int)a[3], q = 2 * d + 1;
    double *U = (double *)(intptr_t)a[4], *w = (double *)(intptr_t)a[5];
    double *alpha = (double *)(intptr_t)a[6], *xb = (double *)(intptr_t)a[7];
    double *yb = (double *)(intptr_t)a[8], *qt = (double *)(intptr_t)a[9];
    double *abt = (double *)(intptr_t)a[10];
    const double *c_old = (const double *)(intptr_t)a[11];
    double *c_new = (double *)(intptr_t)a[12];
    const double *wts = (const double *)(intptr_t)a[13];
    const double *logs2 = (const double *)(intptr_t)a[14];
    const double *kappa = (const double *)(intptr_t)a[15];
    const double *mean = (const double *)(intptr_t)a[16];
    double *k = (double *)(intptr_t)a[17], *rnew = (double *)(intptr_t)a[18];
    double *work = (double *)(intptr_t)a[19];
    int g, m, l, status;
    for (m = 0; m < n * ng; m++) {  /* exponents q_gm . [x~, x~^2, 1] */
        const double *row = qt + (size_t)m * q;
        double s = row[2 * d];
        for (l = 0; l < d; l++) {
            double t = xnew[l] - c_old[l];
            s += row[l] * t + row[d + l] * (t * t);
        }
        k[m] = s;
    }
    l4a_vexp(k, (long long)n * ng);
    for (g = 0; g < ng; g++)
        rnew[g] = ynew[g] - mean[g];
    if (i < 0) {
        status = chol_append(ng, n, U, k, kappa, w, rnew, work);
        if (status)
            return status;
        memcpy(xb + (size_t)n * d, xnew, (size_t)d * sizeof(double));
        memcpy(yb + (size_t)n * ng, ynew, (size_t)ng * sizeof(double));
        l4a_gp_changed(ng, n + 1, d, U, w, alpha, xb, wts, logs2, c_new, qt, abt);
        return 0;
    }
    status = l4a_chol_replace(ng, n, i, U, k, kappa, w, rnew, work);
    if (status)
        return status;
    memmove(xb + (size_t)i * d, xb + (size_t)(i + 1) * d, (size_t)(n - 1 - i) * d * sizeof(double));
    memmove(yb + (size_t)i * ng, yb + (size_t)(i + 1) * ng,
            (size_t)(n - 1 - i) * ng * sizeof(double));
    memcpy(xb + (size_t)(n - 1) * d, xnew, (size_t)d * sizeof(double));
    memcpy(yb + (size_t)(n - 1) * ng, ynew, (size_t)ng * sizeof(double));
    l4a_gp_changed(ng, n, d, U, w, alpha, xb, wts, logs2, c_new, qt, abt);
    return 0;
}

/* The prediction of l4acados.models.gp._predict.Plan.run in one call (RBF and Matern
   kernels). a: int64
   arguments, addresses as integers:
   0 ng, 1 n, 2 N, 3 d, 4 nz, 5 jacobian, 6 variance, 7 index (d, int64), 8 centre (d),
   9 xht ((2d+1) x N, last row ones), 10 qt (ng n x (2d+1)), 11 e (ng n x N),
   12 abt (ng x (1+d) x n), 13 h (ng x (1+d) x N), 14 u (ng x n x n, upper),
   15 w (ng x d), 16 mean (ng), 17 c0, 18 c1 (ng), 19 noise (ng, or 0), 20 q (2 N),
   21 out (value N ng, Jacobian N ng nz, covariance N ng ng), 22 dgemm, 23 dtrsm,
   24 u2 (ng x n x n or 0: no second solve), 25 c2 (ng), 26 kernel (0 RBF, 1 Matern 1/2,
   2 Matern 3/2, 3 Matern 5/2), 27 phi (ng n x N: k'(r)/r, Matern with Jacobian, else 0),
   28 hphi (ng x (1+d) x N, the same), 29 s2 (ng, the output scales; Matern);
   f: 0 min_var. z: (N, nz) stage inputs. Returns 0. */
/* The Matern kernels from e = -r^2/2 (ng blocks of m entries, output scales s2), as
   l4acados.models.gp._predict.Plan._kernel_matern: e <- k(r), phi <- k'(r)/r (if grad),
   with c = 1, sqrt 3, sqrt 5 and E = s2 exp(-c r):
     1/2: k = E, phi = -E/r (0 at r = 0: not differentiable there);
     3/2: k = (1 + c r) E, phi = -3 E;
     5/2: k = (1 + c r + 5/3 r^2) E, phi = -5/3 (1 + c r) E.
   phi holds -c r for the exp first; it is written with or without a Jacobian (the
   caller's phi buffer is there for every Matern plan).
   Matern 1/2 near a kernel point (r^2 < L4A_NEAR2 from the GEMM, whose r^2 has an
   absolute error of a few ulp of |x~|^2 w, i.e. r wrong by ~1e-8 there): r is computed
   again from the differences (near_r, from xht and qt), and phi is 0 there (r = 0: not
   differentiable; 0 < r <= sqrt(L4A_NEAR2): that point's gradient term is added from
   the differences by near_jacobian, not through the GEMM, where 1/r would cancel).
   Returns whether any entry was near (Matern 1/2 only, else 0). */
#define L4A_NEAR2 1e-6

/* r = |x~_s - x~_m|_w of stage s and kernel point m (row m of qt: [w x~_m, -w/2, .]),
   0 where the points are the same up to rounding (r^2 <= L4A_SAME2 (1 + |x~_s|_w^2):
   there the direction of the difference is noise) */
#define L4A_SAME2 1e-24
static double near_r(const double *xht, const double *qt, int N, int d, size_t m, size_t s)
{
    const double *qm = qt + m * (size_t)(2 * d + 1);
    double r2 = 0.0, x2 = 0.0;
    int k;
    for (k = 0; k < d; k++) {
        double w = -2.0 * qm[d + k], x = xht[(size_t)k * N + s], t = x - qm[k] / w;
        r2 += w * (t * t);
        x2 += w * (x * x);
    }
    return r2 <= L4A_SAME2 * (1.0 + x2) ? 0.0 : sqrt(r2);
}

L4A_CLONES
static int matern_kernel(double *restrict e, double *restrict phi, int ng, size_t m,
                         int fam, const double *s2, const double *xht, const double *qt,
                         int N, int d)
{
    const double c = fam == 1 ? 1.0 : fam == 2 ? 1.7320508075688772935 : 2.2360679774997896964;
    size_t i, all = (size_t)ng * m;
    int g, near = 0;
    for (i = 0; i < all; i++) {
        double r2 = -2.0 * e[i], r;
        near |= r2 < L4A_NEAR2;
        r2 = r2 > 0.0 ? r2 : 0.0;
        r = sqrt(r2);
        e[i] = r;
        phi[i] = -c * r;
    }
    near = near && fam == 1;
    if (near)
        for (i = 0; i < all; i++)
            if (e[i] * e[i] < L4A_NEAR2) {
                e[i] = near_r(xht, qt, N, d, i / (size_t)N, i % (size_t)N);
                phi[i] = -e[i];
            }
    l4a_vexp(phi, (long long)all);
    for (g = 0; g < ng; g++) {
        double *eg = e + (size_t)g * m, *pg = phi + (size_t)g * m, sg = s2[g];
        if (fam == 1) {
            for (i = 0; i < m; i++) {
                double r = eg[i], ex = sg * pg[i];
                eg[i] = ex;
                pg[i] = r * r >= L4A_NEAR2 ? -ex / r : 0.0;
            }
        } else if (fam == 2) {
            for (i = 0; i < m; i++) {
                double r = eg[i], ex = sg * pg[i];
                eg[i] = (1.0 + c * r) * ex;
                pg[i] = -3.0 * ex;
            }
        } else {
            for (i = 0; i < m; i++) {
                double r = eg[i], ex = sg * pg[i], p = 1.0 + c * r;
                eg[i] = (p + (5.0 / 3.0) * (r * r)) * ex;
                pg[i] = (-5.0 / 3.0) * p * ex;
            }
        }
    }
    return near;
}

/* Matern 1/2: the mean gradient's terms of the kernel points near a stage (those whose phi
   matern_kernel set to 0) from the differences: jac[s, g, index[k]] +=
   w_gk phi alpha_gm (x~_sk - x~_mk), phi = -k/r (0 at r = 0); e holds the kernel values
   k = s2 exp(-r), so only entries with k >= s2 exp(-sqrt(L4A_NEAR2)) (one comparison)
   are looked at */
static void near_jacobian(const double *e, const double *xht, const double *qt,
                          const double *abt, const double *w, const long long *index,
                          const double *s2, int ng, int n, int N, int d, int nz, double *jk)
{
    size_t m, s, q1 = (size_t)(2 * d + 1);
    int k;
    for (m = 0; m < (size_t)ng * n; m++) {
        size_t g = m / (size_t)n;
        double alpha = abt[g * (size_t)(1 + d) * n + m % (size_t)n];
        double kmin = 0.9989 * s2[g];  /* < exp(-1e-3) */
        for (s = 0; s < (size_t)N; s++) {
            double r, f;
            if (!(e[m * N + s] >= kmin))
                continue;
            r = near_r(xht, qt, N, d, m, s);
            if (!(r * r < L4A_NEAR2) || r == 0.0)
                continue;
            f = -e[m * N + s] / r * alpha;
            for (k = 0; k < d; k++) {
                double wk = w[g * d + k];
                double t = xht[(size_t)k * N + s] - qt[m * q1 + k] / wk;
                jk[(s * ng + g) * nz + index[k]] += wk * f * t;
            }
        }
    }
}

/* q[i] = sum_m e[m N + i]^2: the squared column norms of an (n, N) row-major block, four
   rows per pass over q (one pass per row made the loop wait on q's loads and stores) */
L4A_CLONES
static void column_squares(const double *restrict e, int n, int N, double *restrict q)
{
    int i, m;
    for (i = 0; i < N; i++)
        q[i] = 0.0;
    for (m = 0; m + 4 <= n; m += 4) {
        const double *r0 = e + (size_t)m * N, *r1 = r0 + N, *r2 = r1 + N, *r3 = r2 + N;
        for (i = 0; i < N; i++)
            q[i] += (r0[i] * r0[i] + r1[i] * r1[i]) + (r2[i] * r2[i] + r3[i] * r3[i]);
    }
    for (; m < n; m++) {
        const double *row = e + (size_t)m * N;
        for (i = 0; i < N; i++)
            q[i] += row[i] * row[i];
    }
}

/* 1 if a (m entries) holds a NaN or an infinity, else 0: x * 0 is 0 for every finite x
   and NaN otherwise (no overflow of a plain sum); four sums, so that the additions
   overlap */
static int any_nonfinite(const double *a, size_t m)
{
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    size_t i;
    for (i = 0; i + 4 <= m; i += 4) {
        s0 += a[i] * 0.0;
        s1 += a[i + 1] * 0.0;
        s2 += a[i + 2] * 0.0;
        s3 += a[i + 3] * 0.0;
    }
    for (; i < m; i++)
        s0 += a[i] * 0.0;
    s0 += s1 + s2 + s3;
    return s0 != s0;
}

/* The whole prediction; returns 0, or 1 if the stage inputs z or the outputs written
   (value, the Jacobian if asked for, the covariance if asked for) are not all finite */
int l4a_gp_predict(const long long *a, const double *f, const double *z)
{
    int ng = (int)a[0], n = (int)a[1], N = (int)a[2], d = (int)a[3], nz = (int)a[4];
    int jac = (int)a[5], var = (int)a[6];
    const long long *index = (const long long *)(intptr_t)a[7];
    const double *centre = (const double *)(intptr_t)a[8];
    double *xht = (double *)(intptr_t)a[9], *qt = (double *)(intptr_t)a[10];
    double *e = (double *)(intptr_t)a[11], *abt = (double *)(intptr_t)a[12];
    double *h = (double *)(intptr_t)a[13], *u = (double *)(intptr_t)a[14];
    const double *w = (const double *)(intptr_t)a[15];
    const double *mean = (const double *)(intptr_t)a[16];
    const double *c0 = (const double *)(intptr_t)a[17];
    const double *c1 = (const double *)(intptr_t)a[18];
    const double *noise = (const double *)(intptr_t)a[19];
    double *q = (double *)(intptr_t)a[20], *out = (double *)(intptr_t)a[21];
    l4a_dgemm_t gemm = (l4a_dgemm_t)(intptr_t)a[22];
    l4a_dtrsm_t trsm = (l4a_dtrsm_t)(intptr_t)a[23];
    double *u2 = (double *)(intptr_t)a[24];
    const double *c2 = (const double *)(intptr_t)a[25];
    int fam = (int)a[26];
    double *phi = (double *)(intptr_t)a[27], *hphi = (double *)(intptr_t)a[28];
    const double *s2 = (const double *)(intptr_t)a[29];
    double one = 1.0, zero = 0.0, min_var = f[0];
    char cn = 'N', cr = 'R', cl = 'L', ct = 'T';
    int q1 = 2 * d + 1, ngn = ng * n, d1 = 1 + d, g, i, k, near = 0;
    size_t nv = (size_t)N * ng, nj = (size_t)N * ng * nz;
    double *value = out, *jk = out + nv, *cov = out + nv + nj;

    for (k = 0; k < d; k++) {  /* xht = [x~; x~^2; 1] */
        const double *zk = z + index[k];
        double ck = centre[k], *x1 = xht + (size_t)k * N, *x2 = xht + (size_t)(d + k) * N;
        for (i = 0; i < N; i++) {
            double t = zk[(size_t)i * nz] - ck;
            x1[i] = t;
            x2[i] = t * t;
        }
    }
    gemm(&cn, &cn, &N, &ngn, &q1, &one, xht, &N, qt, &q1, &zero, e, &N);
    if (fam == 0)
        l4a_vexp(e, (long long)ngn * N);
    else
        near = matern_kernel(e, phi, ng, (size_t)n * N, fam, s2, xht, qt, N, d);
    for (g = 0; g < ng; g++)
        gemm(&cn, &cn, &N, &d1, &n, &one, e + (size_t)g * n * N, &N,
             abt + (size_t)g * d1 * n, &n, &zero, h + (size_t)g * d1 * N, &N);
    if (fam != 0 && jac)  /* the Matern mean gradient: phi blocks times the same terms */
        for (g = 0; g < ng; g++)
            gemm(&cn, &cn, &N, &d1, &n, &one, phi + (size_t)g * n * N, &N,
                 abt + (size_t)g * d1 * n, &n, &zero, hphi + (size_t)g * d1 * N, &N);
    for (g = 0; g < ng; g++) {
        const double *h0 = h + (size_t)g * d1 * N;
        for (i = 0; i < N; i++)
            value[(size_t)i * ng + g] = h0[i] + mean[g];
        if (jac) {  /* RBF: w (H[1:] - x~ H[0]); Matern: -w (Hphi[1:] - x~ Hphi[0]) */
            const double *hg = fam == 0 ? h0 : hphi + (size_t)g * d1 * N;
            for (k = 0; k < d; k++) {
                const double *gk = hg + (size_t)(1 + k) * N, *xk = xht + (size_t)k * N;
                double wk = w[(size_t)g * d + k];
                double *jg = jk + (size_t)g * nz + index[k];
                if (fam == 0)
                    for (i = 0; i < N; i++)
                        jg[(size_t)i * ng * nz] = wk * (gk[i] - xk[i] * hg[i]);
                else
                    for (i = 0; i < N; i++)
                        jg[(size_t)i * ng * nz] = wk * (xk[i] * hg[i] - gk[i]);
            }
        }
    }
    if (near && jac)
        near_jacobian(e, xht, qt, abt, w, index, s2, ng, n, N, d, nz, jk);
    if (!var)
        return any_nonfinite(z, (size_t)N * nz) | any_nonfinite(out, nv + (jac ? nj : 0));
    for (g = 0; g < ng; g++) {
        double *eg = e + (size_t)g * n * N, *q2 = q + N;
        trsm(&cr, &cl, &ct, &cn, &N, &n, &one, u + (size_t)g * n * n, &n, eg, &N);
        column_squares(eg, n, N, q);
        for (i = 0; i < N; i++)
            q[i] = c0[g] + c1[g] * q[i];
        if (u2) {  /* W = V U2^{-1}, + c2 |W|^2 */
            trsm(&cr, &cl, &ct, &cn, &N, &n, &one, u2 + (size_t)g * n * n, &n, eg, &N);
            column_squares(eg, n, N, q2);
            for (i = 0; i < N; i++)
                q[i] += c2[g] * q2[i];
        }
        for (i = 0; i < N; i++) {
            double v = q[i] < min_var ? min_var : q[i];
            if (noise)
                v += noise[g];
            cov[((size_t)i * ng + g) * ng + g] = v;
        }
    }
    return any_nonfinite(z, (size_t)N * nz) | any_nonfinite(out, nv + (jac ? nj : 0)) |
        any_nonfinite(cov, (size_t)N * ng * ng);
}

/* ---- subset of regressors: a refit for new inducing inputs in one call ------------- */

/* a (m x m, row-major) <- its lower Cholesky factor, zeros above the diagonal (as
   numpy.linalg.cholesky); 1 where a pivot is not positive */
static int chol_lower(double *a, int m)
{
    int i, j, k;
    for (j = 0; j < m; j++) {
        double s = a[(size_t)j * m + j], d;
        for (k = 0; k < j; k++)
            s -= a[(size_t)j * m + k] * a[(size_t)j * m + k];
        if (!(s > 0.0))
            return 1;
        d = sqrt(s);
        a[(size_t)j * m + j] = d;
        for (i = j + 1; i < m; i++) {
            double t = a[(size_t)i * m + j];
            for (k = 0; k < j; k++)
                t -= a[(size_t)i * m + k] * a[(size_t)j * m + k];
            a[(size_t)i * m + j] = t / d;
        }
    }
    for (i = 0; i < m; i++)
        for (j = i + 1; j < m; j++)
            a[(size_t)i * m + j] = 0.0;
    return 0;
}

/* dst (m x m) = src^T */
static void transpose(double *restrict dst, const double *restrict src, int m)
{
    int i, j;
    for (i = 0; i < m; i++)
        for (j = 0; j < m; j++)
            dst[(size_t)i * m + j] = src[(size_t)j * m + i];
}

/* The subset-of-regressors posterior (l4acados.models.gp._posterior.SoRPosterior.fit) for
   new inducing inputs z, the same training set, RBF kernel and variance form, into the
   posterior's own buffers. Per output g, with K the kernel (output scale s2, inverse
   squared lengthscales wts):
     L_Z = chol(K_ZZ + jitter s2 I);  V = L_Z^{-1} K_ZX (rows of K_ZX, forward);
     fitc: Lambda = max(s2 - colsum(V^2), 0) + noise, B = I + V Lambda^{-1} V^T,
           c = K_ZX Lambda^{-1} r = L_Z (V Lambda^{-1} r);
     sor, dtc: B = noise I + V V^T, c = L_Z (V r);
     L_B = chol(B), R = L_Z L_B, w = R^{-1} c, then alpha = R^{-T} w and the prediction
   terms by l4a_gp_changed on U = R^T. Kernel values from the differences themselves
   (exp through l4a_vexp). a: int64 arguments, addresses as integers:
   0 ng, 1 n, 2 M, 3 d, 4 variance (0 sor, 1 dtc, 2 fitc), 5 z (M x d), 6 x^T (d x n),
   7 r (ng x n: targets minus the prior mean), 8 wts (ng x d), 9 s2, 10 logs2, 11 noise
   (ng), 12 lz, 13 lb, 14 rr (ng x M x M lower, out), 15 u (ng x M x M upper, out: R^T for
   sor, L_Z^T otherwise), 16 u2 (ng x M x M upper, out: L_B^T; 0 for sor), 17 rt (ng x M x
   M scratch), 18 w (ng x M scratch), 19 alpha (ng x M out), 20 centre (d out), 21 qt
   (ng M x (2d+1) out), 22 abt (ng x (1+d) x M out), 23 kzx (M x n scratch), 24 lam (n
   scratch), 25 cv (M scratch); f: 0 jitter. Returns 0, 1 + g if K_ZZ of output g is not
   positive definite, 1 + ng + g if its B is not (the outputs then partly written). */
L4A_CLONES
int l4a_sor_refit(const long long *a, const double *f)
{
    int ng = (int)a[0], n = (int)a[1], M = (int)a[2], d = (int)a[3], var = (int)a[4];
    const double *z = (const double *)(intptr_t)a[5], *x = (const double *)(intptr_t)a[6];
    const double *ry = (const double *)(intptr_t)a[7];
    const double *wts = (const double *)(intptr_t)a[8];
    const double *s2 = (const double *)(intptr_t)a[9];
    const double *logs2 = (const double *)(intptr_t)a[10];
    const double *noise = (const double *)(intptr_t)a[11];
    double *lz = (double *)(intptr_t)a[12], *lb = (double *)(intptr_t)a[13];
    double *rr = (double *)(intptr_t)a[14], *u = (double *)(intptr_t)a[15];
    double *u2 = (double *)(intptr_t)a[16], *rt = (double *)(intptr_t)a[17];
    double *w = (double *)(intptr_t)a[18], *alpha = (double *)(intptr_t)a[19];
    double *centre = (double *)(intptr_t)a[20], *qt = (double *)(intptr_t)a[21];
    double *abt = (double *)(intptr_t)a[22], *kzx = (double *)(intptr_t)a[23];
    double *lam = (double *)(intptr_t)a[24], *cv = (double *)(intptr_t)a[25];
    double jitter = f[0];
    int g, i, j, k, l;
    size_t mm = (size_t)M * M;
    for (g = 0; g < ng; g++) {
        const double *wg = wts + (size_t)g * d, *rg = ry + (size_t)g * n;
        double *Lz = lz + g * mm, *Lb = lb + g * mm, *R = rr + g * mm, *wv = w + (size_t)g * M;
        double s2g = s2[g], ng2 = noise[g];
        for (i = 0; i < M; i++) {  /* K_ZZ + jitter s2 I, lower part */
            for (j = 0; j < i; j++) {
                double s = 0.0;
                for (k = 0; k < d; k++) {
                    double t = z[(size_t)i * d + k] - z[(size_t)j * d + k];
                    s += wg[k] * t * t;
                }
                Lz[(size_t)i * M + j] = -0.5 * s;
            }
        }
        for (i = 0; i < M; i++) {
            for (j = 0; j < i; j++)
                Lz[(size_t)i * M + j] = s2g * exp(Lz[(size_t)i * M + j]);
            Lz[(size_t)i * M + i] = s2g + jitter * s2g;
        }
        if (chol_lower(Lz, M))
            return 1 + g;
        for (i = 0; i < M; i++) {  /* K_ZX rows: exponents (over the points), then exp */
            double *row = kzx + (size_t)i * n;
            const double *zi = z + (size_t)i * d;
            for (j = 0; j < n; j++)
                row[j] = 0.0;
            for (k = 0; k < d; k++) {
                const double *xk = x + (size_t)k * n;
                double zk = zi[k], wk = -0.5 * wg[k];
                for (j = 0; j < n; j++) {
                    double t = zk - xk[j];
                    row[j] += wk * (t * t);
                }
            }
            for (j = 0; j < n; j++)
                row[j] += logs2[g];
        }
        l4a_vexp(kzx, (long long)M * n);
        for (i = 0; i < M; i++) {  /* V = L_Z^{-1} K_ZX, in place, row by row */
            double *row = kzx + (size_t)i * n, inv = 1.0 / Lz[(size_t)i * M + i];
            for (k = 0; k < i; k++) {
                const double *rk = kzx + (size_t)k * n;
                double lik = Lz[(size_t)i * M + k];
                for (j = 0; j < n; j++)
                    row[j] -= lik * rk[j];
            }
            for (j = 0; j < n; j++)
                row[j] *= inv;
        }
        /* fitc: the rows of V and r scaled by Lambda^{-1/2} (B = I + V_s V_s^T,
           V Lambda^{-1} r = V_s r_s); sor, dtc: unscaled (B = noise I + V V^T) */
        if (var == 2) {
            for (j = 0; j < n; j++)
                lam[j] = 0.0;
            for (i = 0; i < M; i++) {
                const double *row = kzx + (size_t)i * n;
                for (j = 0; j < n; j++)
                    lam[j] += row[j] * row[j];
            }
            for (j = 0; j < n; j++) {
                double q = s2g - lam[j];
                lam[j] = 1.0 / sqrt((q > 0.0 ? q : 0.0) + ng2);  /* Lambda^{-1/2} */
            }
            for (i = 0; i < M; i++) {
                double *row = kzx + (size_t)i * n;
                for (j = 0; j < n; j++)
                    row[j] *= lam[j];
            }
            for (j = 0; j < n; j++)
                lam[j] *= rg[j];
        } else {
            memcpy(lam, rg, (size_t)n * sizeof(double));
        }
        for (i = 0; i < M; i++) {  /* B (lower part) and cv = V_s r_s */
            const double *vi = kzx + (size_t)i * n;
            cv[i] = dot(vi, lam, n);
            for (k = 0; k <= i; k++)
                Lb[(size_t)i * M + k] = dot(vi, kzx + (size_t)k * n, n);
            Lb[(size_t)i * M + i] += var == 2 ? 1.0 : ng2;
        }
        if (chol_lower(Lb, M))
            return 1 + ng + g;
        for (i = 0; i < M; i++) {  /* R = L_Z L_B (lower), c = L_Z cv, w = R^{-1} c */
            double c = 0.0;
            for (k = 0; k <= i; k++)
                c += Lz[(size_t)i * M + k] * cv[k];
            for (j = 0; j < M; j++) {
                double t = 0.0;
                if (j <= i)
                    for (l = j; l <= i; l++)
                        t += Lz[(size_t)i * M + l] * Lb[(size_t)l * M + j];
                R[(size_t)i * M + j] = t;
            }
            for (k = 0; k < i; k++)
                c -= R[(size_t)i * M + k] * wv[k];
            wv[i] = c / R[(size_t)i * M + i];
        }
        transpose(rt + g * mm, R, M);
        if (var == 0) {
            memcpy(u + g * mm, rt + g * mm, mm * sizeof(double));
        } else {
            transpose(u + g * mm, Lz, M);
            transpose(u2 + g * mm, Lb, M);
        }
    }
    l4a_gp_changed(ng, M, d, rt, w, alpha, z, wts, logs2, centre, qt, abt);
    return 0;
}
"""

# -fno-trapping-math: the comparisons of the exp loop become selects (vectorized); no
# traps are enabled, results are unchanged. -fno-math-errno: sqrt without the errno branch
# (the Matérn kernel's loop vectorizes); errno is never read, results are unchanged
_FLAGS = ["-O3", "-fno-trapping-math", "-fno-math-errno", "-fPIC", "-shared", "-std=c99"]
_state: dict[str, object] = {}


def library() -> ctypes.CDLL | None:
    """The compiled functions (built at the first call), or ``None`` (logged once) when
    there is no C compiler, the build fails, or ``L4ACADOS_GP_NATIVE=0``."""
    if os.environ.get("L4ACADOS_GP_NATIVE", "1") == "0":
        if not _state.get("off_logged"):
            _log.info("GP factor updates: numpy version (L4ACADOS_GP_NATIVE=0)")
            _state["off_logged"] = True
        return None
    if "lib" in _state:
        return _state["lib"]  # type: ignore[return-value]
    lib = None
    cc = compiler()
    if cc is None:
        _log.warning("GP factor updates: no C compiler found (CC, cc, gcc); using the "
                     "numpy version (slower for small factors)")
    else:
        try:
            lib = ctypes.CDLL(str(compile_once(SOURCE, "l4a_gp_native.so", cc, _FLAGS,
                                               ["-lm"])))
        except (OSError, subprocess.SubprocessError) as err:
            _log.warning("GP factor updates: compiling the C version failed (%s); using "
                         "the numpy version", err)
    if lib is not None:
        p, i = ctypes.c_void_p, ctypes.c_int
        lib.l4a_chol_delete.argtypes = [i, i, i, p, p, p]
        lib.l4a_chol_replace.argtypes = [i, i, i, p, p, p, p, p, p]
        lib.l4a_chol_delete.restype = lib.l4a_chol_replace.restype = i
        lib.l4a_gp_changed.argtypes = [i, i, i, p, p, p, p, p, p, p, p, p]
        lib.l4a_gp_changed.restype = None
        d = ctypes.c_double
        lib.l4a_gp_assemble.argtypes = [i, i, i, i, i, p, p, d, p, p, p, p, p, p, p, d, p, p,
                                        p, p, p]
        lib.l4a_gp_assemble.restype = None
        lib.l4a_vexp.argtypes = [p, ctypes.c_longlong]
        lib.l4a_vexp.restype = None
        lib.l4a_vexp_select.argtypes = [i]
        lib.l4a_vexp_select.restype = i
        lib.l4a_gp_predict.argtypes = [p, p, p]
        lib.l4a_gp_predict.restype = i
        lib.l4a_gp_replace_point.argtypes = [p, p, p]
        lib.l4a_gp_replace_point.restype = i
        lib.l4a_sor_refit.argtypes = [p, p]
        lib.l4a_sor_refit.restype = i
    _state["lib"] = lib
    return lib


def blas_pointers() -> tuple[int, int] | None:
    """The addresses of ``dgemm`` and ``dtrsm`` of scipy's BLAS
    (``scipy.linalg.cython_blas``' capsules: the process's own BLAS, its thread limits
    included), or ``None`` (logged once) where they cannot be read."""
    if "blas" in _state:
        return _state["blas"]  # type: ignore[return-value]
    ptrs = None
    try:
        from scipy.linalg import cython_blas

        # own prototypes (ctypes.pythonapi's shared function objects stay untouched)
        get_name = ctypes.PYFUNCTYPE(ctypes.c_char_p, ctypes.py_object)(
            ("PyCapsule_GetName", ctypes.pythonapi))
        get_pointer = ctypes.PYFUNCTYPE(ctypes.c_void_p, ctypes.py_object, ctypes.c_char_p)(
            ("PyCapsule_GetPointer", ctypes.pythonapi))
        caps = cython_blas.__pyx_capi__
        out = []
        for name in ("dgemm", "dtrsm"):
            cap = caps[name]
            out.append(int(get_pointer(cap, get_name(cap)) or 0))
        if all(out):
            ptrs = (out[0], out[1])
    except Exception as err:  # an unusual scipy build: the BLAS calls stay in Python
        _log.warning("GP prediction: scipy's BLAS entry points not found (%s); using the "
                     "BLAS calls through scipy.linalg.blas", err)
    _state["blas"] = ptrs
    return ptrs


def address(a: np.ndarray) -> int:
    """The address of ``a``'s first element (for the compiled functions' arguments)."""
    return a.__array_interface__["data"][0]


_addr = address


class Scratch:
    """Buffers of an exact posterior the compiled functions work on, with their addresses
    taken once (``ndarray.ctypes.data`` costs microseconds per call).

    ``ub, xb, qt, abt``: the posterior's flat factor, input, term buffers (contiguous,
    capacity-sized); own buffers for ``w`` and ``alpha`` ``(B, n)``, a new point's
    cross-covariances ``k (B, n)``, ``kappa, r_new (B,)``, the ``centre (d,)`` and ``2 n``
    doubles of work.
    """

    def __init__(self, lib: ctypes.CDLL, nb: int, cap: int, d: int, ub: np.ndarray,
                 xb: np.ndarray, qt: np.ndarray, abt: np.ndarray):
        for a in (ub, xb, qt, abt):
            if a.dtype != np.float64 or not a.flags.c_contiguous:
                raise ValueError("Scratch: expected C-contiguous float64 buffers")
        self.lib, self.nb, self.cap, self.d = lib, nb, cap, d
        self.ub, self.xb, self.qt, self.abt = ub, xb, qt, abt
        cap1 = max(cap, 1)
        self.wb, self.ab, self.kb = (np.zeros(nb * cap1) for _ in range(3))
        self.small = np.zeros(2 * nb + d)  # kappa, r_new, centre
        # 2 n: the replace's substitution and rotation rows (also the Schur complements
        # of an append)
        self.work = np.empty(max(2 * cap1, nb))
        self.a_ub, self.a_xb, self.a_qt, self.a_abt = map(_addr, (ub, xb, qt, abt))
        self.a_wb, self.a_ab, self.a_kb, self.a_work = map(
            _addr, (self.wb, self.ab, self.kb, self.work))
        a_small = _addr(self.small)
        self.a_kappa, self.a_rnew, self.a_centre = a_small, a_small + 8 * nb, \
            a_small + 16 * nb
        self._consts: tuple | None = None
        self._wview: np.ndarray | None = None

    def w(self, w: np.ndarray) -> np.ndarray:
        """``w (B, n)`` as a view of the own buffer (copied there unless it is one)."""
        if w is self._wview:
            return w
        nb, n = w.shape
        view = self.wb[:nb * n].reshape(nb, n)
        view[...] = w
        self._wview = view
        return view

    def constants(self, key: object, wts: np.ndarray, logs2: np.ndarray | None
                  ) -> tuple[int, int | None]:
        """Addresses of the kernel constants ``wts (B, d)`` and ``logs2 (B,)`` (kept)."""
        if self._consts is None or self._consts[0] is not key:
            wts = np.ascontiguousarray(wts, dtype=np.float64)
            logs2 = None if logs2 is None else np.ascontiguousarray(logs2, dtype=np.float64)
            if wts.shape != (self.nb, self.d):
                raise ValueError(f"wts: expected shape {(self.nb, self.d)}, got {wts.shape}")
            self._consts = (key, wts, logs2, _addr(wts),
                            None if logs2 is None else _addr(logs2))
        return self._consts[3], self._consts[4]

    def changed(self, n: int, w: np.ndarray, wts_logs2: tuple[int, int | None],
                xa: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``alpha = U^{-1} w`` and the terms (into ``qt``, ``abt``) for the ``n`` active
        points; ``xa``: the kernel inputs ``(n, d)`` if not the leading rows of ``xb``.
        Returns ``alpha (B, n)`` (a view of the own buffer) and a new ``centre (d,)``."""
        nb, d = self.nb, self.d
        if w is not self._wview or w.shape != (nb, n) or n > self.cap:
            raise ValueError(f"changed: expected w as a view of the buffer, shape {(nb, n)}")
        a_x = self.a_xb
        if xa is not None:
            if xa.shape != (n, d) or xa.dtype != np.float64 or not xa.flags.c_contiguous:
                raise ValueError(f"xa: expected a C-contiguous float64 {(n, d)} array")
            a_x = _addr(xa)
        elif self.xb.shape[-1] != d:
            raise ValueError("changed: the kernel inputs are not the buffer's columns")
        a_w, a_l = wts_logs2
        self.lib.l4a_gp_changed(nb, n, d, self.a_ub, self.a_wb, self.a_ab, a_x, a_w, a_l,
                                self.a_centre, self.a_qt, self.a_abt)
        return self.ab[:nb * n].reshape(nb, n), self.small[2 * nb:].copy()

    def replace(self, n: int, i: int, k: np.ndarray, kappa: np.ndarray, r_new: np.ndarray
                ) -> None:
        """In place: delete point ``i`` of the ``n`` and append the new one last (module
        docstring); ``w`` is the own buffer's view. ``k: (B, n)`` the new point's
        cross-covariances with the current points (entry ``i`` ignored), ``kappa, r_new:
        (B,)``. Raises ``numpy.linalg.LinAlgError`` if the new kernel matrix is not
        positive definite."""
        nb = self.nb
        if not (0 <= i < n <= self.cap):
            raise IndexError(f"replace: expected 0 <= i < n <= {self.cap}, got {i}, {n}")
        self.kb[:nb * n] = k.reshape(-1)
        sm = self.small
        sm[:nb] = kappa
        sm[nb:2 * nb] = r_new
        self._rp_keep = None  # (kappa written here: _point writes its own again)
        status = self.lib.l4a_chol_replace(nb, n, i, self.a_ub, self.a_kb, self.a_kappa,
                                           self.a_wb, self.a_rnew, self.a_work)
        if status:
            raise np.linalg.LinAlgError(
                "Cholesky replace: expected a positive definite kernel matrix, got a "
                f"non-positive Schur complement for output {status - 1} (a duplicated "
                "input with zero noise?)")

    def replace_point(self, n: int, i: int, x_new: np.ndarray, y_new: np.ndarray,
                      kappa: np.ndarray, mean: np.ndarray, centre: np.ndarray,
                      wts_logs2: tuple[int, int | None], yb: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`replace` for an RBF kernel on the buffer's columns, with the kernel
        values of ``x_new (d,)``, the shift of the points (``xb`` and ``yb (cap, B)``, the
        new point last), alpha and the terms in one compiled call
        (``l4a_gp_replace_point``). ``centre``: the current terms' centre; ``w``: the own
        buffer's view. Returns as :meth:`changed`; raises as :meth:`replace`."""
        if not (0 <= i < n <= self.cap):
            raise IndexError(f"replace: expected 0 <= i < n <= {self.cap}, got {i}, {n}")
        return self._point(n, i, x_new, y_new, kappa, mean, centre, wts_logs2, yb)

    def append_point(self, n: int, x_new: np.ndarray, y_new: np.ndarray, kappa: np.ndarray,
                     mean: np.ndarray, centre: np.ndarray, wts_logs2: tuple[int, int | None],
                     yb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`replace_point`'s append: ``x_new`` becomes point ``n`` of ``n + 1``
        (``1 <= n < cap``); factor and ``w`` move to the ``(n + 1)`` layout in place (the
        own ``w`` view becomes ``(B, n + 1)``: :attr:`w_view`). Returns alpha ``(B, n + 1)``
        and the new centre; raises as :meth:`replace` (then nothing is changed)."""
        if not (1 <= n < self.cap):
            raise IndexError(f"append: expected 1 <= n < {self.cap}, got {n}")
        out = self._point(n, -1, x_new, y_new, kappa, mean, centre, wts_logs2, yb)
        self._wview = self.wb[:self.nb * (n + 1)].reshape(self.nb, n + 1)
        return out

    @property
    def w_view(self) -> np.ndarray | None:
        """The own buffer's ``w (B, n)`` view of the last change."""
        return self._wview

    def _point(self, n: int, i: int, x_new: np.ndarray, y_new: np.ndarray,
               kappa: np.ndarray, mean: np.ndarray, centre: np.ndarray,
               wts_logs2: tuple[int, int | None], yb: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """``l4a_gp_replace_point`` (``i = -1``: the append)."""
        nb, d = self.nb, self.d
        if self.xb.shape[-1] != d or yb.shape != (self.cap, nb) or \
                yb.dtype != np.float64 or not yb.flags.c_contiguous:
            raise ValueError("replace_point: expected the kernel inputs as the buffer's "
                             f"columns and C-contiguous float64 targets {(self.cap, nb)}")
        args = self.__dict__.get("_rp_args")
        if args is None:
            args = self._rp_args = np.zeros(20, dtype=np.int64)
            self._rp_mean = np.zeros(nb)
            self._rp_x = np.zeros(d + nb)
            args[[0, 2, 4, 5, 6, 7, 9, 10, 12, 15, 16, 17, 18, 19]] = [
                nb, d, self.a_ub, self.a_wb, self.a_ab, self.a_xb, self.a_qt, self.a_abt,
                self.a_centre, self.a_kappa, _addr(self._rp_mean), self.a_kb, self.a_rnew,
                self.a_work]
            self._rp_addr = (_addr(args), _addr(self._rp_x), _addr(self._rp_x) + 8 * d)
        centre = np.ascontiguousarray(centre, dtype=np.float64)
        a_w, a_l = wts_logs2
        args[1], args[3], args[11] = n, i, _addr(centre)
        if self.__dict__.get("_rp_keep") != (id(yb), id(kappa), id(mean), a_w, a_l):
            # (kept arrays: the same objects keep their values, the posterior's own)
            args[8], args[13], args[14] = _addr(yb), a_w, 0 if a_l is None else a_l
            self.small[:nb] = kappa
            self._rp_mean[:] = mean
            self._rp_keep = (id(yb), id(kappa), id(mean), a_w, a_l)
            self._rp_refs = (yb, kappa, mean)  # alive while their ids are the key
        self._rp_x[:d], self._rp_x[d:] = x_new, y_new
        a_args, a_x, a_y = self._rp_addr
        status = self.lib.l4a_gp_replace_point(a_args, a_x, a_y)
        if status:
            what = "append" if i < 0 else "replace"
            raise np.linalg.LinAlgError(
                f"Cholesky {what}: expected a positive definite kernel matrix, got a "
                f"non-positive Schur complement for output {status - 1} (a duplicated "
                "input with zero noise?)")
        m = n + 1 if i < 0 else n
        return self.ab[:nb * m].reshape(nb, m), self.small[2 * nb:].copy()

    def delete(self, n: int, i: int) -> None:
        """In place: point ``i`` out of the ``n`` (factor: leading ``(n-1, n-1)`` block of
        the ``(n, n)`` layout; ``w``: the own buffer's ``(B, n)`` view, first ``n-1``
        entries of each row)."""
        if not (0 <= i < n <= self.cap):
            raise IndexError(f"delete: expected 0 <= i < n <= {self.cap}, got {i}, {n}")
        self.lib.l4a_chol_delete(self.nb, n, i, self.a_ub, self.a_wb, self.a_work)
