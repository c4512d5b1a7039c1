"""Dynamic features (delta windows) computed as frames arrive, equal to :func:`avlips.streams.apply_windows`."""

from __future__ import annotations

from collections.abc import Sequence

import numba
import numpy as np

from avlips.errors import InputShapeError
from avlips.streams import Window, check_windows


class WindowSums:
    """:func:`avlips.streams.apply_windows` for a fixed set of windows, cheap on a few frames."""

    def __init__(self, windows: Sequence[Window]) -> None:
        self.windows = check_windows(windows, what="streaming windows")
        self.left = max(w[0] for w in self.windows)
        self.right = max(w[1] for w in self.windows)
        # per window, the non-zero (offset into the context, coefficient) terms, in apply_windows' order
        terms = [
            [(k - lw + self.left, float(c)) for k, c in enumerate(np.asarray(co, dtype=np.float64)) if c != 0.0]
            for lw, _rw, co in self.windows
        ]
        width = max(1, max(len(t) for t in terms))
        self._count = np.array([len(t) for t in terms], dtype=np.int64)
        self._offset = np.zeros((len(terms), width), dtype=np.int64)
        self._coef = np.zeros((len(terms), width))
        for i, t in enumerate(terms):
            for j, (k, c) in enumerate(t):
                self._offset[i, j], self._coef[i, j] = k, c

    def inner(self, ctx: np.ndarray) -> np.ndarray:
        """Windowed features of ``ctx[left : len - right]``, from the context around them: ``(n, n_win * dim)``."""
        n = ctx.shape[0] - self.left - self.right
        out = np.zeros((max(n, 0), len(self.windows) * ctx.shape[1]))
        if n > 0:
            _window_sums(np.ascontiguousarray(ctx, dtype=np.float64), self._offset, self._coef, self._count, out)
        return out

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Equal to ``apply_windows(x, windows)``: zero beyond the edges."""
        ctx = np.zeros((x.shape[0] + self.left + self.right, x.shape[1]))
        ctx[self.left : self.left + x.shape[0]] = x
        return self.inner(ctx)


class StreamingWindows:
    """``[w_0 x | w_1 x | ...]`` of a stream pushed a few frames at a time.

    A frame's windowed features come out once its right context (the widest window's ``right`` frames) is in; before
    the first frame and, after :meth:`flush`, beyond the last, frames are zero (``edges="zero"``, the edge convention
    of :func:`avlips.streams.apply_windows` and of the MLPG matrix ``W``) or the edge frame repeated
    (``"replicate"``, :func:`avlips.model.inputs.windows_with_edges`). So the concatenated output of a whole stream
    equals the offline features, whatever the chunking. Memory: ``left + right`` frames.

    Parameters
    ----------
    windows
        ``(left, right, coefficients)`` triples, nnmnkwii's convention.
    dim
        Static dimension of the stream.
    edges
        ``"zero"`` or ``"replicate"``: the frames beyond the stream's ends.
    """

    def __init__(self, windows: Sequence[Window], dim: int, *, edges: str = "zero") -> None:
        if edges not in ("zero", "replicate"):
            raise InputShapeError(f"unknown edge rule {edges!r}; use 'zero' or 'replicate'")
        self.edges = edges
        self._started = False
        self.windows = check_windows(windows, what="streaming windows")
        self.dim = int(dim)
        self.left = max(w[0] for w in self.windows)
        self.right = max(w[1] for w in self.windows)
        self._hist = np.zeros((self.left, self.dim))  # the zeros before the stream, then the last frames seen
        self._pending = np.zeros((0, self.dim))  # frames waiting for their right context
        self._flushed = False
        self._sums = WindowSums(self.windows)

    @property
    def width(self) -> int:
        """Output width, ``dim * len(windows)``."""
        return self.dim * len(self.windows)

    def push(self, frames: np.ndarray) -> np.ndarray:
        """Add ``(k, dim)`` static frames; return the windowed features of the frames now complete."""
        x = np.asarray(frames, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise InputShapeError(f"expected (k, {self.dim}) frames, got shape {x.shape}")
        if self._flushed:
            raise InputShapeError("the stream was flushed; start a new one")
        if not self._started and x.shape[0]:
            self._started = True
            if self.edges == "replicate":  # the frames before the stream are its first frame
                self._hist = np.repeat(x[:1], self.left, axis=0)
        self._pending = np.concatenate([self._pending, x])
        n_ready = self._pending.shape[0] - self.right
        if n_ready <= 0:
            return np.zeros((0, self.width))
        return self._emit(n_ready, self._pending)

    def flush(self) -> np.ndarray:
        """Windowed features of the frames still waiting, with the edge rule beyond the end."""
        if self._flushed:
            return np.zeros((0, self.width))
        self._flushed = True
        n_ready = self._pending.shape[0]
        if n_ready == 0:
            return np.zeros((0, self.width))
        beyond = (
            np.repeat(self._pending[-1:], self.right, axis=0)
            if self.edges == "replicate"
            else np.zeros((self.right, self.dim))
        )
        return self._emit(n_ready, np.concatenate([self._pending, beyond]))

    def _emit(self, n_ready: int, ahead: np.ndarray) -> np.ndarray:
        out = self._sums.inner(np.concatenate([self._hist, ahead[: n_ready + self.right]]))
        seen = np.concatenate([self._hist, self._pending[:n_ready]])
        self._hist = seen[seen.shape[0] - self.left :] if self.left else np.zeros((0, self.dim))
        self._pending = self._pending[n_ready:]
        return out


@numba.njit(cache=True)
def _window_sums(
    ctx: np.ndarray, offset: np.ndarray, coef: np.ndarray, count: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``out[t, i*dim + d] = sum_j coef[i, j] * ctx[t + offset[i, j], d]``, summed in term order from 0 (as
    :func:`avlips.streams.apply_windows` does, so the numbers are the same)."""
    n, width = out.shape[0], ctx.shape[1]
    for i in range(count.shape[0]):
        for t in range(n):
            for d in range(width):
                acc = 0.0
                for j in range(count[i]):
                    acc += coef[i, j] * ctx[t + offset[i, j], d]
                out[t, i * width + d] = acc
