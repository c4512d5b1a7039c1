"""Input context: the frames around each frame, stacked side by side (the one place where context is stacked).

Lips move up to 100-200 ms ahead of the sound, so a converter that sees one input frame (and its Δ/ΔΔ) misses most
of what predicts the mouth. The ridge baseline and the neural converter read the input frames at
``context_offsets(context, stride)`` around each frame; at 200 fps, ``context=40, stride=8`` is +-200 ms in steps of
one 25 fps video frame.
"""

from __future__ import annotations

import numpy as np

from avlips.errors import InputShapeError

__all__ = ["context_offsets", "stack_context"]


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
