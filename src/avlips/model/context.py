"""Input context: the frames around each frame, stacked side by side (the one place where context is stacked).

Lips move up to 100-200 ms ahead of the sound, so a converter that sees one input frame (and its Δ/ΔΔ) misses most
of what predicts the mouth. The ridge baseline and the neural converter read the input frames at
``context_offsets(context, stride)`` around each frame; at 200 fps, ``context=40, stride=8`` is +-200 ms in steps of
one 25 fps video frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from avlips.errors import InputShapeError, ModelFormatError, TrainingError
from avlips.streams import Window, check_windows

__all__ = ["SpeechContext", "context_offsets", "shift_windows", "stack_context"]


def context_offsets(context: int, stride: int) -> np.ndarray:
    """Frame offsets ``-context, ..., 0, ..., +context`` in steps of ``stride`` (0 always included).

    When ``stride`` does not divide ``context`` the outermost offsets are the largest multiples of ``stride`` not
    beyond ``context``, so the window stays symmetric.

    Parameters
    ----------
    context
        Half-width of the window in frames, ``>= 0``.
    stride
        Step between the window's frames, ``>= 1``.

    Returns
    -------
    ndarray of int64, shape (2 * (context // stride) + 1,)
    """
    if context < 0 or stride < 1:
        raise InputShapeError(f"context {context} must be >= 0 and stride {stride} >= 1")
    right = np.arange(0, context + 1, stride)
    return np.concatenate([-right[:0:-1], right])


def stack_context(x: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Frames ``x[t + o]`` for every offset side by side, ``(T, D * len(offsets))``; edge frames are repeated.

    Columns are offset-major: columns ``k * D .. (k + 1) * D - 1`` hold ``x[t + offsets[k]]`` (clipped to
    ``[0, T - 1]``).
    """
    T = x.shape[0]
    idx = np.clip(np.arange(T)[:, None] + offsets[None, :], 0, T - 1)
    return x[idx].reshape(T, -1)


def shift_windows(offsets: Sequence[int]) -> tuple[Window, ...]:
    """One window per offset, each picking ``x[t + o]``: :func:`stack_context` as windows (for streaming)."""
    out = []
    for o in offsets:
        o = int(o)
        coef = np.zeros(abs(o) + 1)
        coef[-1 if o >= 0 else 0] = 1.0
        out.append((max(-o, 0), max(o, 0), coef))
    return check_windows(out, what="context offsets")


#: Most frames a speech context may stack, and most dimensions it may project onto (bounds for model files).
MAX_CONTEXT_FRAMES = 32
MAX_CONTEXT_DIMS = 128


@dataclass(frozen=True)
class SpeechContext:
    """The speech a frame's lips depend on: normalised MFCC frames stacked at offsets, then projected.

    Lips move up to 100-200 ms ahead of the sound, and the paper's converter sees one MFCC frame with its Δ/ΔΔ
    (+-10 ms). This widens the joint GMM's speech stream to the frames at ``offsets`` (edge frames repeated) and
    reduces them to ``projection.shape[1]`` dimensions by a whitened PCA fitted on the training frames, so the
    diagonal GMM sees decorrelated, unit-variance inputs. The same projection serves training, conversion and
    streaming (where the right-most offset adds to the look-ahead).

    Attributes
    ----------
    offsets
        Frame offsets, increasing, 0 included.
    projection
        ``(static_dim * len(offsets), P)``: stacked frames (offset-major, as :func:`stack_context`) to the stream.
    """

    offsets: tuple[int, ...]
    projection: np.ndarray

    def __post_init__(self) -> None:
        offs = tuple(int(o) for o in self.offsets)
        object.__setattr__(self, "offsets", offs)
        w = np.asarray(self.projection)
        if not (1 <= len(offs) <= MAX_CONTEXT_FRAMES) or 0 not in offs or list(offs) != sorted(set(offs)):
            raise ModelFormatError(
                f"context offsets must be 1 to {MAX_CONTEXT_FRAMES} increasing frames, 0 included: {offs}"
            )
        shift_windows(offs)  # every offset within the windows' reach
        if w.ndim != 2 or w.shape[0] % len(offs) or not 1 <= w.shape[1] <= MAX_CONTEXT_DIMS:
            raise ModelFormatError(
                f"context projection must be (D * {len(offs)}, P <= {MAX_CONTEXT_DIMS}), got {w.shape}"
            )
        if w.dtype != np.float64 or not np.all(np.isfinite(w)):
            raise ModelFormatError("context projection must be finite float64")

    @property
    def input_dim(self) -> int:
        """Static dimension of the stacked stream (13 MFCCs)."""
        return int(self.projection.shape[0] // len(self.offsets))

    @property
    def dim(self) -> int:
        """Dimension of the projected stream."""
        return int(self.projection.shape[1])

    @property
    def right(self) -> int:
        """Frames of look-ahead the context needs."""
        return max(self.offsets[-1], 0)

    def windows(self) -> tuple[Window, ...]:
        return shift_windows(self.offsets)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``(T, input_dim)`` normalised statics -> ``(T, dim)``."""
        return np.asarray(stack_context(np.asarray(x, dtype=np.float64), np.asarray(self.offsets)) @ self.projection)

    @classmethod
    def fit(
        cls,
        frames: Sequence[np.ndarray],
        offsets: Sequence[int],
        dims: int,
        *,
        max_frames: int = 50_000,
        rng: np.random.Generator | None = None,
        targets: Sequence[np.ndarray] | None = None,
    ) -> SpeechContext:
        """The projection of the stacked frames of training utterances (each ``(T_i, D)`` normalised statics).

        Without ``targets``: a whitened PCA (the directions of most speech variance). With ``targets`` (each
        ``(T_i, K)``, what the speech should predict, e.g. the lips statics and their Δ; NaN rows are left out): the
        canonical directions of speech against them (CCA, in the whitened space of the stacked frames), which keep
        what predicts the lips rather than what varies most in the sound; past the targets' rank the remaining
        dimensions are the leading principal directions orthogonal to those. Either way each projected dimension
        has unit variance and no correlation with the others over the training frames, as a diagonal GMM wants.
        """
        offs = np.asarray(sorted(set(int(o) for o in offsets)))
        stacked = np.concatenate([stack_context(np.asarray(x, dtype=np.float64), offs) for x in frames if len(x)])
        y = None
        if targets is not None:
            if len(targets) != len(frames) or any(len(t) != len(x) for t, x in zip(targets, frames, strict=True)):
                raise TrainingError("the speech context's targets must have one row per stacked frame")
            pairs = zip(targets, frames, strict=True)
            y = np.concatenate([np.asarray(t, dtype=np.float64) for t, x in pairs if len(x)])
            keep = np.all(np.isfinite(y), axis=1)
            stacked, y = stacked[keep], y[keep]
        if stacked.shape[0] <= dims:
            raise TrainingError(f"the speech context needs more than {dims} training frames, got {stacked.shape[0]}")
        if stacked.shape[0] > max_frames:
            rng = rng or np.random.default_rng(0)
            pick = np.sort(rng.choice(stacked.shape[0], max_frames, replace=False))
            stacked = stacked[pick]
            y = None if y is None else y[pick]
        if not 1 <= dims <= min(stacked.shape[1], MAX_CONTEXT_DIMS):
            top = min(stacked.shape[1], MAX_CONTEXT_DIMS)
            raise TrainingError(f"context dimensions must be 1 to {top}, got {dims}")
        centred = stacked - stacked.mean(axis=0)
        _, sv, vt = np.linalg.svd(centred, full_matrices=False)
        var = sv**2 / max(centred.shape[0] - 1, 1)
        if y is None:
            proj = vt[:dims].T / np.sqrt(np.maximum(var[:dims], 1e-12))
        else:
            proj = _canonical_projection(centred, y, vt, var, dims)
        return cls(tuple(int(o) for o in offs), np.ascontiguousarray(proj, dtype=np.float64))


def _canonical_projection(centred: np.ndarray, y: np.ndarray, vt: np.ndarray, var: np.ndarray, dims: int) -> np.ndarray:
    """CCA of the centred stacked frames against ``y``, then principal directions: ``(D, dims)``, whitened.

    ``vt`` and ``var`` are the frames' principal directions and variances. Directions of negligible variance are
    dropped before whitening (a stacked window repeats near-constant MFCCs), so that noise is not amplified.
    """
    n = max(centred.shape[0] - 1, 1)
    keep = var > 1e-10 * var[0]
    white = vt[keep].T / np.sqrt(var[keep])  # (D, r): the stacked frames to unit-variance, uncorrelated coordinates
    z = centred @ white
    yc = y - y.mean(axis=0)
    uy, sy, vyt = np.linalg.svd(yc, full_matrices=False)
    y_rank = int(np.sum(sy > 1e-10 * max(float(sy[0]), 1e-300)))
    y_white = uy[:, :y_rank] * np.sqrt(n)  # the targets whitened
    a, _, _ = np.linalg.svd(z.T @ y_white / n, full_matrices=False)  # canonical directions in z, by correlation
    k = min(dims, y_rank, a.shape[1])
    basis = a[:, :k]
    if k < dims:  # then the leading principal directions of what the canonical ones leave out
        lead = np.eye(z.shape[1])[:, : min(dims + k, z.shape[1])]  # z's leading principal axes
        u, _, _ = np.linalg.svd(lead - basis @ (basis.T @ lead), full_matrices=False)  # orthogonal to the basis
        basis = np.concatenate([basis, u[:, : dims - k]], axis=1)
    return white @ basis
