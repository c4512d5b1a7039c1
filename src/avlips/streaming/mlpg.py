"""MLPG (Eq. 5) over many short windows at once: the sliding-window form used by the streaming converter.

Offline, Eq. 5 solves one banded system over a whole utterance (:func:`avlips.model.mlpg.mlpg`). Streaming, lips
frame ``t`` is taken from the solution of the same system restricted to the frames ``[t - past, t + lookahead]``;
as both grow it tends to the offline frame (the influence of a far frame on frame ``t`` decays geometrically). Each
window is treated as its own utterance, with the edge rule of the offline MLPG (and nnmnkwii's): the dynamic
features of a window's first and last ``max_window_half`` frames are ignored. At the true start and end of the stream
this is exactly the offline system; inside the stream it cuts the window without pulling it towards zero.

Every window and dimension is an independent banded system of ``L`` unknowns; a compiled kernel builds and solves
them all (banded Cholesky, ``O(L * bandwidth**2)`` each), so a batch costs microseconds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numba
import numpy as np

from avlips.errors import InputShapeError
from avlips.streams import Window, check_windows


class WindowedMLPG:
    """Eq. 5 over sliding windows of a sequence of MAP mixtures, for one set of windows (e.g. the lips' static + Δ).

    Parameters
    ----------
    windows
        ``(left, right, coefficients)`` triples of the output stream.
    means, variances
        ``(M, D * n_windows)`` conditional means and variances of each mixture component (Eq. 10), window-major.
    """

    def __init__(self, windows: Sequence[Window], means: np.ndarray, variances: np.ndarray) -> None:
        windows = check_windows(windows, what="MLPG windows")
        n_win = len(windows)
        means = np.asarray(means, dtype=np.float64)
        variances = np.asarray(variances, dtype=np.float64)
        if means.ndim != 2 or means.shape != variances.shape or means.shape[1] % n_win:
            raise InputShapeError(f"means {means.shape} and variances {variances.shape} must be (M, D * {n_win})")
        if not (np.all(np.isfinite(means)) and np.all(np.isfinite(variances)) and np.all(variances > 0)):
            raise InputShapeError("MLPG means must be finite and variances positive and finite")
        self.windows = tuple(windows)
        self.dim = means.shape[1] // n_win
        self.lefts = np.array([int(w[0]) for w in windows], dtype=np.int64)
        self.widths = np.array([len(w[2]) for w in windows], dtype=np.int64)
        self.coefs = np.zeros((n_win, int(self.widths.max())))
        for i, w in enumerate(windows):
            self.coefs[i, : len(w[2])] = w[2]
        self.half = max(max(int(w[0]), int(w[1])) for w in windows)
        self.bandwidth = max(int(w[0]) + int(w[1]) for w in windows)
        self.prec = 1.0 / variances
        self.prec_mean = means * self.prec

    def solve(
        self, mix: np.ndarray, starts: np.ndarray, length: int, lo: np.ndarray, hi: np.ndarray, keep: int
    ) -> np.ndarray:
        """Frame ``keep`` of the solution of each window ``b``: frames ``starts[b] + [0, length)`` of ``mix``.

        ``mix`` holds component indices; window ``b`` uses its positions ``[lo[b], hi[b])`` (the rest is padding,
        e.g. before the stream's start). Returns ``(B, D)``.
        """
        starts = np.asarray(starts, dtype=np.int64)
        lo_a = np.asarray(lo, dtype=np.int64)
        hi_a = np.asarray(hi, dtype=np.int64)
        if np.any(lo_a < 0) or np.any(hi_a > length) or np.any(lo_a > keep) or np.any(hi_a <= keep):
            raise InputShapeError("each window must hold its output frame")
        if np.any(starts + lo_a < 0) or np.any(starts + hi_a > mix.shape[0]):
            raise InputShapeError("a window reaches outside the mixture sequence")
        return self.solve_unchecked(np.asarray(mix, dtype=np.int64), starts, int(length), lo_a, hi_a, int(keep))

    def solve_unchecked(
        self, mix: np.ndarray, starts: np.ndarray, length: int, lo: np.ndarray, hi: np.ndarray, keep: int
    ) -> np.ndarray:
        """:meth:`solve` without its checks (int64 arrays that satisfy them), for the streaming converter's loop."""
        out = np.zeros((starts.shape[0], self.dim))
        _solve_windows(
            mix, self.prec, self.prec_mean, starts, length, lo, hi, keep,
            self.lefts, self.widths, self.coefs, self.half, self.bandwidth, out,
        )  # fmt: skip
        return out

    @classmethod
    def for_frames(cls, windows: Sequence[Window], dim: int) -> WindowedMLPG:
        """A solver without component tables, for :meth:`solve_frames` (per-frame means and variances, e.g. a
        network's predictions)."""
        n_win = len(windows)
        return cls(windows, np.zeros((0, dim * n_win)), np.ones((0, dim * n_win)))

    def solve_frames(
        self,
        prec: np.ndarray,
        prec_mean: np.ndarray,
        starts: np.ndarray,
        length: int,
        lo: np.ndarray,
        hi: np.ndarray,
        keep: int,
    ) -> np.ndarray:
        """As :meth:`solve_unchecked`, with per-frame tables: row ``j`` of ``prec`` (``1 / variance``) and
        ``prec_mean`` (``mean / variance``), ``(n, D * n_windows)`` window-major, is frame ``j`` of the sequence.

        The same kernel, the frame index in place of the component index (``mix = arange(n)``); the windows must lie
        inside ``[0, n)`` as for :meth:`solve`.
        """
        prec = np.ascontiguousarray(prec, dtype=np.float64)
        prec_mean = np.ascontiguousarray(prec_mean, dtype=np.float64)
        if prec.shape != prec_mean.shape or prec.ndim != 2 or prec.shape[1] != self.dim * len(self.windows):
            raise InputShapeError(
                f"per-frame tables {prec.shape} and {prec_mean.shape} must be (n, {self.dim * len(self.windows)})"
            )
        out = np.zeros((starts.shape[0], self.dim))
        _solve_windows(
            np.arange(prec.shape[0], dtype=np.int64), prec, prec_mean, starts, length, lo, hi, keep,
            self.lefts, self.widths, self.coefs, self.half, self.bandwidth, out,
        )  # fmt: skip
        return out


def mlpg_windows(
    mean_frames: np.ndarray,
    variance_frames: np.ndarray,
    windows: Sequence[Window],
    *,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
) -> np.ndarray:
    """Solve Eq. 5 independently in each of ``B`` windows of ``L`` frames.

    Parameters
    ----------
    mean_frames, variance_frames
        ``(B, L, D * n_windows)``, window-major columns ``[static | delta | ...]`` as in nnmnkwii's ``mlpg``: the
        means ``E`` (Eq. 6, 8 or 10) and variances ``D`` (Eq. 7, 9 or 10) of the MAP mixture of each frame.
    windows
        ``(left, right, coefficients)`` triples.
    lo, hi
        ``(B,)``: window ``b`` holds real frames ``[lo[b], hi[b])`` of its ``L``; the others are padding (solved to 0,
        coupled to nothing). Default: all ``L``. The dynamic features of the first and last ``max_window_half``
        real frames are ignored, as offline.

    Returns
    -------
    numpy.ndarray
        ``(B, L, D)`` trajectories (0 on padding); one window over a whole stream gives
        :func:`avlips.model.mlpg.mlpg` (and nnmnkwii's ``mlpg``).
    """
    mean = np.asarray(mean_frames, dtype=np.float64)
    var = np.asarray(variance_frames, dtype=np.float64)
    n_win = len(windows)
    if mean.ndim != 3 or mean.shape != var.shape or mean.shape[2] % n_win:
        raise InputShapeError(f"means {mean.shape} and variances {var.shape} must be equal (B, L, D * {n_win})")
    B, L, DW = mean.shape
    lo_a = np.zeros(B, dtype=np.int64) if lo is None else np.asarray(lo, dtype=np.int64)
    hi_a = np.full(B, L, dtype=np.int64) if hi is None else np.asarray(hi, dtype=np.int64)
    if lo_a.shape != (B,) or hi_a.shape != (B,) or np.any(lo_a < 0) or np.any(hi_a > L) or np.any(lo_a >= hi_a):
        raise InputShapeError(f"lo and hi must be ({B},) with 0 <= lo < hi <= {L}")
    inside = (np.arange(L)[None, :] >= lo_a[:, None]) & (np.arange(L)[None, :] < hi_a[:, None])
    var = np.where(inside[:, :, None], var, 1.0)
    mean = np.where(inside[:, :, None], mean, 0.0)
    solver = WindowedMLPG(windows, mean.reshape(B * L, DW), var.reshape(B * L, DW))
    out = np.zeros((B, L, DW // n_win))
    mix = np.arange(B * L)
    starts = np.arange(B) * L
    for j in range(L):  # one output position at a time: this form is for checks, not speed
        ok = (lo_a <= j) & (hi_a > j)
        if ok.any():
            out[ok, j] = solver.solve(mix, starts[ok], L, lo_a[ok], hi_a[ok], j)
    return out


@numba.njit(cache=True)
def _solve_windows(
    mix: np.ndarray,
    prec: np.ndarray,
    prec_mean: np.ndarray,
    starts: np.ndarray,
    L: int,
    lo: np.ndarray,
    hi: np.ndarray,
    keep: int,
    lefts: np.ndarray,
    widths: np.ndarray,
    coefs: np.ndarray,
    half: int,
    u: int,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Build ``W^T D^-1 W`` and ``W^T D^-1 E`` of every window, solve by banded Cholesky, keep one frame.

    The dimensions of a window are independent systems with the same band structure, so the innermost loops run
    over them (contiguous, vectorised). Back substitution stops at the kept frame.
    """
    B = starts.shape[0]
    n_win = lefts.shape[0]
    D = out.shape[1]
    band = np.zeros((u + 1, L, D))  # lower storage: band[k, j, d] = A_d[j + k, j]
    rhs = np.zeros((L, D))
    for b in range(B):
        a, z, s0 = lo[b], hi[b], starts[b]
        band[:, a:z, :] = 0.0
        rhs[a:z, :] = 0.0
        for t in range(a, z):
            m = mix[s0 + t]
            for i in range(n_win):
                if i > 0 and (t < a + half or t >= z - half):
                    continue  # the edge rule of the offline MLPG
                base = i * D
                for k in range(widths[i]):
                    ck = coefs[i, k]
                    j = t - lefts[i] + k
                    if ck == 0.0 or j < a or j >= z:
                        continue
                    for d in range(D):
                        rhs[j, d] += ck * prec_mean[m, base + d]
                    for k2 in range(k, widths[i]):
                        c2 = coefs[i, k2]
                        j2 = t - lefts[i] + k2
                        if c2 == 0.0 or j2 >= z:
                            continue
                        cc = ck * c2
                        for d in range(D):
                            band[k2 - k, j, d] += cc * prec[m, base + d]
        # banded Cholesky A = C C^T on [a, z), in place, then C y = rhs and C^T x = y down to the kept frame
        for j in range(a, z):
            reach = min(u, z - 1 - j)
            for d in range(D):
                band[0, j, d] = np.sqrt(band[0, j, d])
            for k in range(1, reach + 1):
                for d in range(D):
                    band[k, j, d] /= band[0, j, d]
            for k in range(1, reach + 1):
                for q in range(k, reach + 1):
                    for d in range(D):
                        band[q - k, j + k, d] -= band[q, j, d] * band[k, j, d]
        for j in range(a, z):
            reach = min(u, z - 1 - j)
            for d in range(D):
                rhs[j, d] /= band[0, j, d]
            for k in range(1, reach + 1):
                for d in range(D):
                    rhs[j + k, d] -= band[k, j, d] * rhs[j, d]
        for j in range(z - 1, keep - 1, -1):
            reach = min(u, z - 1 - j)
            for k in range(1, reach + 1):
                for d in range(D):
                    rhs[j, d] -= band[k, j, d] * rhs[j + k, d]
            for d in range(D):
                rhs[j, d] /= band[0, j, d]
        for d in range(D):
            out[b, d] = rhs[keep, d]
