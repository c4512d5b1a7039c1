"""Maximum-likelihood parameter generation (MLPG): the closed form of Eq. 5.

Given per-frame means ``E`` and variances ``D`` of the static and dynamic features ``Y = W y`` (window-major columns,
``[static | delta | ...]``, each block ``D`` wide), the static trajectory maximising ``N(W y; E, D)`` is

    y_hat = (W^T D^-1 W)^-1 W^T D^-1 E                                                      (Eq. 5)

:func:`mlpg` keeps the signature, layout and result of ``nnmnkwii.paramgen.mlpg``, but solves every dimension at once.
``W^T D^-1 W`` is block-diagonal over dimensions (``D`` independent banded ``T x T`` systems); it is assembled for
all dimensions in one pass and factored by a banded square-root-free Cholesky (``L D L^T``) whose innermost loop runs
over the independent systems, so it vectorises. Only the diagonals ``k = c1 - c2`` of window-coefficient pairs can be
non-zero: for the paper's static + delta windows that is ``k = 2`` alone, so even and odd frames never meet and each
dimension splits into two tridiagonal systems (the "stride" of the band). The kernels
(:mod:`avlips.model.kernels`) are compiled with numba (a dependency of librosa already), cached on disk after
the first call, and imported on first use. LAPACK's ``dpbtrf``, which ``scipy.linalg.solveh_banded`` calls, factors
one system at a time and for a band this narrow spends its time in a BLAS call per column: about 6 times slower per
unknown (1-2 ms for T = 600, D = 28). Loading numba and its cached kernels costs about 0.4 s, though, so until a
process has loaded them (training does, for EM and MCTE's :func:`mlpg_precision`) :func:`mlpg` solves systems of
fewer than :data:`COMPILED_FROM` unknowns (a conversion of a clip of some seconds) with LAPACK; the two agree to
rounding (tested).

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
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.linalg import cho_solve_banded, cholesky_banded, solveh_banded

from avlips.errors import InputShapeError
from avlips.streams import Window, check_windows

__all__ = ["COMPILED_FROM", "mlpg", "mlpg_full", "edge_mask"]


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


def _lapack_mlpg(mean: np.ndarray, var: np.ndarray, windows: Sequence[tuple[int, int, np.ndarray]]) -> np.ndarray:
    """Eq. 5 by LAPACK's banded Cholesky (``dpbsv``), the ``D`` systems laid end to end in one band.

    The same system as :class:`BandedFactor` (the same edge rule), assembled with numpy slices; about 6 times slower
    per unknown than the compiled kernels (1-2 ms for T = 600, D = 28) but free of numba's 0.4 s load, so short
    conversions come here. Systems of different dimensions never meet: the band entries that would join the last
    frame of one to the first of the next are never written.
    """
    plan = _plan(windows)
    T, width = mean.shape
    D, bw = width // len(windows), plan.bandwidth
    if not (np.all(np.isfinite(mean)) and np.all((var > 0.0) & (var < np.inf))):
        raise InputShapeError("MLPG means must be finite and variances positive and finite")
    band = np.zeros((bw + 1, D, T))  # band[k, d, j] = A_d[j + k, j]
    rhs = np.zeros((D, T))
    for i, (left, _, coef) in enumerate(windows):
        prec = 1.0 / var[:, i * D : (i + 1) * D].T
        pm = prec * mean[:, i * D : (i + 1) * D].T
        t_first, t_end = (plan.half, T - plan.half) if i > 0 else (0, T)  # nnmnkwii's edge rule
        for c1 in map(int, np.flatnonzero(coef)):
            lo, hi = max(t_first, left - c1), min(t_end, T + left - c1)
            if hi > lo:  # row t of window i holds coef[c1] in column t + c1 - left
                rhs[:, lo + c1 - left : hi + c1 - left] += coef[c1] * pm[:, lo:hi]
            for c2 in map(int, np.flatnonzero(coef[: c1 + 1])):
                lo, hi = max(t_first, left - c2), min(t_end, T + left - c1)
                if hi > lo:
                    band[c1 - c2, :, lo + c2 - left : hi + c2 - left] += coef[c1] * coef[c2] * prec[:, lo:hi]
    try:
        y = solveh_banded(band.reshape(bw + 1, D * T), rhs.reshape(-1), lower=True, check_finite=False)
    except np.linalg.LinAlgError as exc:
        raise InputShapeError("MLPG system is not positive definite (variances too far apart in scale?)") from exc
    return y.reshape(D, T).T


#: Unknowns (frames x dimensions) from which :func:`mlpg` uses the compiled kernels even before they are loaded:
#: there numba's one-off load (about 0.4 s) is paid back within the call (LAPACK takes about 3.3 us an unknown, the
#: kernels 0.5 us).
COMPILED_FROM = 150_000


def _use_kernels(unknowns: int) -> bool:
    """The compiled kernels for a large system, or once this process has loaded them (training does): then they are
    free; LAPACK otherwise (a command converting one clip never pays numba's load)."""
    return unknowns >= COMPILED_FROM or "avlips.model.kernels" in sys.modules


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
        from avlips.model.kernels import generate_kernel  # numba: loaded on first use (see that module)

        plan = _plan(windows)
        T, width = mean.shape
        self.T, self.D, self.s = T, width // len(windows), plan.stride
        self.cb, y, status = generate_kernel(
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
        from avlips.model.kernels import solve_kernel

        y = np.zeros((self.cb.shape[1] * self.s, self.D))
        y[: self.T] = rhs
        y = y.reshape(self.cb.shape[1], self.s * self.D)
        solve_kernel(self.cb, y)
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
        if not _use_kernels(mean.shape[0] * (mean.shape[1] // len(wins))):
            return _lapack_mlpg(mean, var, wins)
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
