"""The model's compiled kernels (numba, cached on disk after the first call): Eq. 5's banded system assembled,
factored and solved for every dimension at once (:mod:`avlips.model.mlpg`), and the sparse M-step sums of EM
(:mod:`avlips.model.gmm`).

A module of their own, imported where they are first called, so that importing the model does not import numba:
loading numba and its cached kernels costs about 0.4 s, more than converting a clip takes. Conversion of short clips
solves with LAPACK instead (:func:`avlips.model.mlpg.mlpg`); training (EM, MCTE's thousands of solves, each reused
by its adjoint) and long clips come here.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["generate_kernel", "ldl_kernel", "solve_kernel", "sparse_moments"]


@numba.njit(cache=True, error_model="numpy")
def ldl_kernel(ab: np.ndarray) -> bool:  # pragma: no cover - compiled
    """In-place banded ``L D L^T`` (square-root-free Cholesky) of ``K`` independent systems.

    ``ab[k, j, :] = A[j + k, j]`` (lower band) per system; on return ``ab[0, j]`` holds ``D_j`` and ``ab[k, j]``
    the unit-lower ``L[j + k, j]``. The loop over frames is compiled; the innermost loop runs over the ``K``
    independent systems, so it vectorises. Returns False if a pivot is not positive (not positive definite).
    """
    bw = ab.shape[0] - 1
    T = ab.shape[1]
    K = ab.shape[2]
    inv = np.empty(K)
    for j in range(T):
        reach = min(bw, T - 1 - j)
        d0 = ab[0, j]
        ok = True
        for q in range(K):
            ok &= d0[q] > 0.0  # also False for NaN
            inv[q] = 1.0 / d0[q]
        if not ok:
            return False
        for k in range(1, reach + 1):
            ak = ab[k, j]
            for m in range(k, reach + 1):
                am = ab[m, j]
                tgt = ab[m - k, j + k]
                for q in range(K):
                    tgt[q] -= am[q] * inv[q] * ak[q]
        for k in range(1, reach + 1):
            ak = ab[k, j]
            for q in range(K):
                ak[q] *= inv[q]
    return True


@numba.njit(cache=True, error_model="numpy")
def solve_kernel(cb: np.ndarray, y: np.ndarray) -> None:  # pragma: no cover - compiled
    """In-place ``L D L^T x = y`` with the factors of :func:`ldl_kernel`; ``y`` is ``(T, K)``."""
    bw = cb.shape[0] - 1
    T = cb.shape[1]
    K = cb.shape[2]
    for j in range(T):
        yj = y[j]
        for k in range(1, min(bw, T - 1 - j) + 1):
            lk = cb[k, j]
            yk = y[j + k]
            for q in range(K):
                yk[q] -= lk[q] * yj[q]
    for j in range(T):
        d0 = cb[0, j]
        yj = y[j]
        for q in range(K):
            yj[q] /= d0[q]
    for j in range(T - 1, -1, -1):
        yj = y[j]
        for k in range(1, min(bw, T - 1 - j) + 1):
            lk = cb[k, j]
            yk = y[j + k]
            for q in range(K):
                yj[q] -= lk[q] * yk[q]


@numba.njit(cache=True, error_model="numpy")
def generate_kernel(
    mean: np.ndarray,
    weights: np.ndarray,
    invert: bool,
    lefts: np.ndarray,
    coefs: np.ndarray,
    half: int,
    stride: int,
    bandwidth: int,
) -> tuple[np.ndarray, np.ndarray, int]:  # pragma: no cover - compiled
    """Assemble, factor and solve Eq. 5 for every dimension at once; returns ``(factor, y, status)``.

    ``weights`` are precisions (or variances when ``invert``), ``(T, n_win * D)`` window-major like ``mean``.
    ``status`` is 0 on success, 1 for a non-finite mean or a weight that is not positive and finite, 2 for a system
    that is not positive definite.

    Row ``t`` of window ``i`` holds ``coefs[i, c]`` in column ``t + c - lefts[i]``; so ``A[j + k, j]`` gains
    ``coefs[i, c1] coefs[i, c2] p[t]`` for ``c1 - c2 = k`` and ``j = t + c2 - lefts[i]``, and ``b[j]`` gains
    ``coefs[i, c1] p[t] mean[t]`` with ``j = t + c1 - lefts[i]``. Columns outside ``[0, T)`` do not exist (the
    edges of :func:`avlips.streams.window_matrix`) and windows ``i >= 1`` are skipped in the first and last ``half``
    frames (nnmnkwii's edge rule). The band is stored as ``band[k // stride, j, d] = A_d[j + k, j]`` with ``T``
    padded to ``n * stride`` by identity rows; in memory that is the folded ``(kb + 1, n, stride * D)`` band in
    which frame ``j`` of dimension ``d`` is frame ``j // stride`` of system ``(j % stride) * D + d``.
    """
    T = mean.shape[0]
    width = mean.shape[1]
    n_win = lefts.shape[0]
    D = width // n_win
    n = (T + stride - 1) // stride
    kb = bandwidth // stride
    band = np.zeros((kb + 1, n * stride, D))
    rhs = np.zeros((n * stride, D))
    cb = band.reshape((kb + 1, n, stride * D))
    y = rhs.reshape((n, stride * D))
    prec = np.empty((T, width))
    pm = np.empty((T, width))
    good = True
    for t in range(T):
        wr, mr, pr, qr = weights[t], mean[t], prec[t], pm[t]
        for c in range(width):
            w = wr[c]
            good &= (w > 0.0) & (w < np.inf) & (np.abs(mr[c]) < np.inf)
            p = 1.0 / w if invert else w
            pr[c] = p
            qr[c] = p * mr[c]
    if not good:
        return cb, y, 1
    for i in range(n_win):
        left = lefts[i]
        t_first = half if i > 0 else 0
        t_end = T - half if i > 0 else T
        off = i * D
        for c1 in range(coefs.shape[1]):
            a = coefs[i, c1]
            if a == 0.0:
                continue
            lo = max(t_first, left - c1)
            hi = min(t_end, T + left - c1)
            for t in range(lo, hi):
                dst = rhs[t + c1 - left]
                src = pm[t]
                for d in range(D):
                    dst[d] += a * src[off + d]
            for c2 in range(c1 + 1):
                b = coefs[i, c2]
                if b == 0.0:
                    continue
                bk = band[(c1 - c2) // stride]
                ab_coef = a * b
                lo = max(t_first, left - c2)
                hi = min(t_end, T + left - c1)
                for t in range(lo, hi):
                    dst = bk[t + c2 - left]
                    src = prec[t]
                    for d in range(D):
                        dst[d] += ab_coef * src[off + d]
    for j in range(T, n * stride):
        for d in range(D):
            band[0, j, d] = 1.0
    if not ldl_kernel(cb):
        return cb, y, 2
    solve_kernel(cb, y)
    return cb, y, 0


@numba.njit(cache=True)
def sparse_moments(resp: np.ndarray, z: np.ndarray, skip: float, nk: np.ndarray, sums: np.ndarray) -> None:
    """``nk += resp.sum(0)`` and ``sums += resp.T @ z`` over the posteriors above ``skip`` (in frame order)."""
    n, M = resp.shape
    K = z.shape[1]
    for i in range(n):
        for m in range(M):
            r = resp[i, m]
            if r > skip:
                nk[m] += r
                for k in range(K):
                    sums[m, k] += r * z[i, k]
