"""Maximum-likelihood parameter generation (MLPG): the closed form of Eq. 5.

Given per-frame means ``E`` and variances ``D`` of the static and dynamic features ``Y = W y`` (window-major columns,
``[static | delta | ...]``, each block ``D`` wide), the static trajectory maximising ``N(W y; E, D)`` is

    y_hat = (W^T D^-1 W)^-1 W^T D^-1 E                                                      (Eq. 5)

:func:`mlpg` keeps the signature, layout and result of ``nnmnkwii.paramgen.mlpg``, but solves every dimension at once.
``W^T D^-1 W`` is block-diagonal over dimensions (``D`` independent banded ``T x T`` systems); it is assembled for
all dimensions in one pass and factored by a banded square-root-free Cholesky (``L D L^T``) whose innermost loop runs
over the independent systems, so it vectorises. Only the diagonals ``k = c1 - c2`` of window-coefficient pairs can be
non-zero: for the paper's static + delta windows that is ``k = 2`` alone, so even and odd frames never meet and each
dimension splits into two tridiagonal systems (the "stride" of the band). The kernels are compiled with numba (a
dependency of librosa already), cached on disk after the first call. LAPACK's ``dpbtrf``, which
``scipy.linalg.cholesky_banded`` calls, factors one system at a time and for a band this narrow spends its time in a
BLAS call per column: on one ``12000``-unknown band it is as slow as nnmnkwii (about 1.3 ms for T = 600, D = 20).

:func:`mlpg_full` handles a full conditional covariance per frame (Eq. 8-9), which couples the dimensions; its
system is block-banded and is solved on the frame-major interleaved layout (unknown ``t * D + d``) with
``scipy.linalg.cholesky_banded`` / ``cho_solve_banded``, bandwidth ``D * (b + 1) - 1``, ``b = max(right) + max(left)``
over the windows (there the band is wide and LAPACK is efficient).

Edges: ``W`` is :func:`avlips.streams.window_matrix` (frames beyond the ends are zero), and, as in nnmnkwii, the
dynamic features of the first and last ``max_window_half`` frames are ignored (their precision is zero), where
``max_window_half`` is the largest left or right extent of any window. In :func:`mlpg_full` the same frames keep only
the static block of their covariance (the dynamic components are marginalised out), which equals the diagonal case.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np
from scipy.linalg import cho_solve_banded, cholesky_banded

from avlips.errors import InputShapeError
from avlips.streams import Window, check_windows

__all__ = ["mlpg", "mlpg_full", "edge_mask"]


def _max_half(windows: Sequence[tuple[int, int, np.ndarray]]) -> int:
    return max(max(left, right) for left, right, _ in windows)


def edge_mask(T: int, windows: Sequence[Window]) -> np.ndarray:
    """Which ``(frame, window)`` features MLPG uses: ``(T, n_windows)`` bool, False for ignored edge dynamics.

    The static window (index 0) is always used; every other window is dropped in the first and last
    ``max_window_half`` frames, as ``nnmnkwii.paramgen.mlpg`` does.
    """
    wins = check_windows(windows, what="MLPG windows")
    half = _max_half(wins)
    mask = np.ones((T, len(wins)), dtype=bool)
    if half > 0:
        mask[:half, 1:] = False
        mask[max(T - half, 0) :, 1:] = False
    return mask


def _check_frames(mean_frames: np.ndarray, variance_frames: np.ndarray, n_win: int) -> tuple[np.ndarray, np.ndarray]:
    mean = np.asarray(mean_frames, dtype=np.float64)
    var = np.asarray(variance_frames, dtype=np.float64)
    if mean.ndim != 2 or mean.shape[0] == 0 or mean.shape[1] == 0 or mean.shape[1] % n_win != 0:
        raise InputShapeError(
            f"MLPG means must be (T, D * {n_win}) with T >= 1 for {n_win} windows, got shape {mean.shape}"
        )
    if var.ndim == 1 and var.shape[0] == mean.shape[1]:
        var = np.broadcast_to(var, mean.shape)
    if var.shape != mean.shape:
        raise InputShapeError(f"MLPG variances have shape {var.shape}; the means have {mean.shape}")
    return mean, var


def _check_values(mean: np.ndarray, var: np.ndarray) -> None:
    """Raise the precise error for bad values (the kernel only reports that there are some)."""
    if not np.all(np.isfinite(mean)):
        raise InputShapeError("MLPG means hold NaN or infinite values")
    if not np.all(np.isfinite(var)):
        raise InputShapeError("MLPG variances hold NaN or infinite values")
    if np.any(var <= 0):
        raise InputShapeError(f"MLPG variances must be positive; {int(np.count_nonzero(var <= 0))} are zero or below")


def _frame_range(T: int, shift: int) -> tuple[slice, slice]:
    """Slices ``(dst, src)`` with ``dst = src + shift``, both inside ``[0, T)``."""
    lo, hi = max(0, shift), min(T, T + shift)
    if hi <= lo:
        return slice(0, 0), slice(0, 0)
    return slice(lo, hi), slice(lo - shift, hi - shift)


@numba.njit(cache=True, error_model="numpy")
def _ldl_kernel(ab: np.ndarray) -> bool:  # pragma: no cover - compiled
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
def _solve_kernel(cb: np.ndarray, y: np.ndarray) -> None:  # pragma: no cover - compiled
    """In-place ``L D L^T x = y`` with the factors of :func:`_ldl_kernel`; ``y`` is ``(T, K)``."""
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


@dataclass(frozen=True)
class _Plan:
    """What the compiled kernels need to know about a set of windows (computed once per set)."""

    lefts: np.ndarray  # (n_win,) int64
    coefs: np.ndarray  # (n_win, max_len) zero-padded
    half: int  # edge frames whose dynamic features are ignored
    stride: int  # gcd of the off-diagonals of W^T P W that can be non-zero
    bandwidth: int  # of W^T P W, in frames


@lru_cache(maxsize=64)
def _plan_for(key: tuple[tuple[int, int, tuple[float, ...]], ...]) -> _Plan:
    # Only diagonals k = c1 - c2 with coef[c1] coef[c2] != 0 can be non-zero. For the paper's static + delta windows
    # that is k = 2 alone, so frames of one parity never meet those of the other: the system splits into `stride`
    # independent systems of bandwidth b / stride (here tridiagonal), and is factored that way.
    offsets = [c1 - c2 for _, _, cs in key for c1, a in enumerate(cs) for c2, b in enumerate(cs) if c1 > c2 and a * b]
    stride = math.gcd(*offsets) if offsets else 1
    coefs = np.zeros((len(key), max(len(cs) for _, _, cs in key)))
    for i, (_, _, cs) in enumerate(key):
        coefs[i, : len(cs)] = cs
    return _Plan(
        lefts=np.array([left for left, _, _ in key], dtype=np.int64),
        coefs=coefs,
        half=max(max(left, right) for left, right, _ in key),
        stride=stride,
        bandwidth=max(left + right for left, right, _ in key),
    )


def _plan(windows: Sequence[tuple[int, int, np.ndarray]]) -> _Plan:
    return _plan_for(tuple((left, right, tuple(float(c) for c in coef)) for left, right, coef in windows))


@numba.njit(cache=True, error_model="numpy")
def _generate_kernel(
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
    if not _ldl_kernel(cb):
        return cb, y, 2
    _solve_kernel(cb, y)
    return cb, y, 0


class BandedFactor:
    """``L D L^T`` factor of ``W^T P W`` for every dimension at once (Eq. 5's system), folded by the band stride.

    The ``D`` per-dimension systems are independent; with stride ``s`` each splits further into ``s`` systems.
    Frame ``j`` of dimension ``d`` becomes frame ``j // s`` of system ``(j % s) * D + d`` (``T`` padded to a
    multiple of ``s`` with identity rows), so the compiled factorisation runs over ``ceil(T / s)`` frames with the
    ``s * D`` systems in its innermost, vectorised loop. (LAPACK's ``dpbtrf`` factors one system at a time and, for a
    band this narrow, spends its time in a BLAS call per column: as slow as nnmnkwii.)
    """

    def __init__(
        self, mean: np.ndarray, weights: np.ndarray, windows: Sequence[tuple[int, int, np.ndarray]], invert: bool
    ) -> None:
        plan = _plan(windows)
        T, width = mean.shape
        self.T, self.D, self.s = T, width // len(windows), plan.stride
        self.cb, y, status = _generate_kernel(
            mean, weights, invert, plan.lefts, plan.coefs, plan.half, plan.stride, plan.bandwidth
        )
        if status == 1:
            what = "variances" if invert else "precisions"
            raise InputShapeError(f"MLPG means must be finite and {what} positive and finite")
        if status == 2:
            raise InputShapeError("MLPG system is not positive definite (variances too far apart in scale?)")
        self.y = self._unfold(y)

    def _unfold(self, y: np.ndarray) -> np.ndarray:
        return y.reshape(-1, self.D)[: self.T]

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """``(W^T P W)^-1 rhs`` for ``rhs`` of shape ``(T, D)`` (MCTE's adjoint)."""
        y = np.zeros((self.cb.shape[1] * self.s, self.D))
        y[: self.T] = rhs
        y = y.reshape(self.cb.shape[1], self.s * self.D)
        _solve_kernel(self.cb, y)
        return self._unfold(y)


def mlpg_precision(
    mean: np.ndarray, prec: np.ndarray, windows: Sequence[tuple[int, int, np.ndarray]]
) -> tuple[np.ndarray, BandedFactor]:
    """MLPG from checked ``(T, n_win * D)`` means and precisions (the edge rule is applied here).

    Returns the static trajectory ``(T, D)`` and the factor of ``W^T P W``, so that callers (MCTE's adjoint) can
    solve again with it.
    """
    factor = BandedFactor(np.ascontiguousarray(mean), np.ascontiguousarray(prec), windows, invert=False)
    return factor.y, factor


def mlpg(mean_frames: np.ndarray, variance_frames: np.ndarray, windows: Sequence[Window]) -> np.ndarray:
    """Static trajectory from means and variances of static + dynamic features (Eq. 5, diagonal ``D``).

    Same signature, layout and result as ``nnmnkwii.paramgen.mlpg``; all dimensions are solved together by one
    banded square-root-free Cholesky (``L D L^T``) factorisation.

    Parameters
    ----------
    mean_frames : ndarray, shape (T, D * n_windows)
        Means ``E`` of ``[static | delta | ...]`` per frame, window-major columns.
    variance_frames : ndarray, shape (T, D * n_windows) or (D * n_windows,)
        Variances, per frame or one global vector used for every frame. Must be positive and finite.
    windows : sequence of (left, right, coefficients)
        The windows of :mod:`avlips.streams` (window 0 the static one).

    Returns
    -------
    ndarray, shape (T, D)
        ``(W^T D^-1 W)^-1 W^T D^-1 E``.

    Raises
    ------
    InputShapeError
        Wrong shapes, NaN or infinite values, variances that are zero or negative, malformed windows.
    """
    wins = check_windows(windows, what="MLPG windows")
    mean, var = _check_frames(mean_frames, variance_frames, len(wins))
    try:
        return BandedFactor(np.ascontiguousarray(mean), np.ascontiguousarray(var), wins, invert=True).y
    except InputShapeError:
        _check_values(mean, var)  # the precise message, when the values are at fault
        raise


def _block_reach(windows: Sequence[tuple[int, int, np.ndarray]]) -> int:
    """Frames between the furthest-apart columns that one row of ``W`` (any two windows) touches."""
    return max(right for _, right, _ in windows) + max(left for left, _, _ in windows)


def _full_precisions(cov: np.ndarray, T: int, n_win: int, D: int, half: int) -> np.ndarray:
    """Per-frame precisions ``(T, n_win * D, n_win * D)``; edge frames keep only the inverse static block."""
    try:
        prec = np.linalg.inv(cov)
        edge = np.r_[0 : min(half, T), max(T - half, min(half, T)) : T] if half > 0 and n_win > 1 else np.r_[0:0]
        if edge.size:
            prec[edge] = 0.0
            prec[np.ix_(edge, np.arange(D), np.arange(D))] = np.linalg.inv(
                cov[np.ix_(edge, np.arange(D), np.arange(D))]
            )
    except np.linalg.LinAlgError as exc:
        raise InputShapeError(f"MLPG covariances must be positive definite ({exc})") from exc
    return prec


def mlpg_full(mean_frames: np.ndarray, covariance_frames: np.ndarray, windows: Sequence[Window]) -> np.ndarray:
    """Static trajectory for a full conditional covariance per frame (Eq. 5 with ``D`` from Eq. 9).

    The precision ``D_t^-1`` couples the dimensions (and the windows) of frame ``t``, so ``W^T D^-1 W`` is
    block-banded; it is solved with a banded Cholesky on the frame-major interleaved layout (unknown ``t * D + d``),
    bandwidth ``D * (b + 1) - 1`` with ``b = max(right) + max(left)`` over the windows.

    Parameters
    ----------
    mean_frames : ndarray, shape (T, D * n_windows)
        Means ``E_t`` (Eq. 8), window-major columns.
    covariance_frames : ndarray, shape (T, D * n_windows, D * n_windows) or (D * n_windows, D * n_windows)
        Symmetric positive-definite covariances ``D_t`` in the same column order, per frame or one for all frames.
    windows : sequence of (left, right, coefficients)

    Returns
    -------
    ndarray, shape (T, D)

    Notes
    -----
    In the first and last ``max_window_half`` frames the dynamic components are marginalised out (the precision is
    the inverse of the static block), which for diagonal covariances gives exactly :func:`mlpg`.
    """
    wins = check_windows(windows, what="MLPG windows")
    n_win = len(wins)
    mean = np.asarray(mean_frames, dtype=np.float64)
    cov = np.asarray(covariance_frames, dtype=np.float64)
    if mean.ndim != 2 or mean.shape[0] == 0 or mean.shape[1] == 0 or mean.shape[1] % n_win != 0:
        raise InputShapeError(f"MLPG means must be (T, D * {n_win}) with T >= 1, got shape {mean.shape}")
    T, width = mean.shape
    D = width // n_win
    if cov.shape == (width, width):
        cov = np.broadcast_to(cov, (T, width, width))
    if cov.shape != (T, width, width):
        raise InputShapeError(
            f"MLPG covariances must be ({T}, {width}, {width}) or ({width}, {width}), got {cov.shape}"
        )
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise InputShapeError("MLPG means or covariances hold NaN or infinite values")
    if not np.allclose(cov, cov.transpose(0, 2, 1), rtol=1e-10, atol=1e-12 * float(np.abs(cov).max())):
        raise InputShapeError("MLPG covariances must be symmetric")
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError as exc:
        raise InputShapeError("MLPG covariances must be positive definite") from exc
    prec = _full_precisions(np.array(cov), T, n_win, D, _max_half(wins))
    prec = 0.5 * (prec + prec.transpose(0, 2, 1))
    pm = np.einsum("tab,tb->ta", prec, mean)
    P = prec.reshape(T, n_win, D, n_win, D)

    bw = _block_reach(wins)
    blocks = np.zeros((bw + 1, T, D, D))  # blocks[k, j] = A(j + k, j), a D x D block
    rhs = np.zeros((T, D))
    for i, (li, _ri, ci) in enumerate(wins):
        for c1 in np.flatnonzero(ci):
            s1 = int(c1) - li  # row t of W_i touches column t + s1
            dst, src = _frame_range(T, s1)
            rhs[dst] += ci[c1] * pm[src, i * D : (i + 1) * D]
            for j, (lj, _rj, cj) in enumerate(wins):
                for c2 in np.flatnonzero(cj):
                    s2 = int(c2) - lj
                    k = s1 - s2
                    if k < 0:  # the mirror of a k > 0 term; the band stores the lower half only
                        continue
                    # block (t + s1, t + s2) += ci[c1] cj[c2] P_t[i, j]; indexed by column j = t + s2
                    lo, hi = max(0, s2), min(T, T + s2, T - k)
                    if hi > lo:
                        blocks[k, lo:hi] += (ci[c1] * cj[c2]) * P[lo - s2 : hi - s2, i, :, j, :]
    kd = D * (bw + 1) - 1
    ab = np.zeros((kd + 1, T * D))
    k_idx, d1_idx, d2_idx = np.meshgrid(np.arange(bw + 1), np.arange(D), np.arange(D), indexing="ij")
    r_idx = k_idx * D + d1_idx - d2_idx
    keep = r_idx >= 0
    k_idx, d1_idx, d2_idx, r_idx = k_idx[keep], d1_idx[keep], d2_idx[keep], r_idx[keep]
    cols = np.arange(T)[None, :] * D + d2_idx[:, None]
    ab[r_idx[:, None], cols] = blocks[k_idx, :, d1_idx, d2_idx]
    try:
        cb = cholesky_banded(ab, lower=True, check_finite=False)
    except np.linalg.LinAlgError as exc:
        raise InputShapeError(f"MLPG system is not positive definite ({exc})") from exc
    y = cho_solve_banded((cb, True), rhs.reshape(-1), check_finite=False)
    return y.reshape(T, D)
