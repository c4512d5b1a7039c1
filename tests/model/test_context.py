"""The speech context's projections (avlips.model.context.SpeechContext.fit): PCA and CCA against the lips."""

from __future__ import annotations

import numpy as np
import pytest

from avlips.errors import TrainingError
from avlips.model.context import SpeechContext, stack_context


def _speech_and_lips(seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Loud MFCC directions that say nothing of the lips, and a quiet one, 2 frames ahead, that drives them."""
    rng = np.random.default_rng(seed)
    frames, lips = [], []
    for _ in range(6):
        x = rng.standard_normal((400, 5)) * np.array([10.0, 8.0, 6.0, 4.0, 0.5])
        driver = np.roll(x[:, 4], -2)
        frames.append(x)
        lips.append(np.stack([driver, 0.5 * driver], axis=1) + 0.01 * rng.standard_normal((400, 2)))
    return frames, lips


@pytest.mark.parametrize("dims", [1, 2, 6])
def test_cca_keeps_what_predicts_the_lips_and_whitens(dims: int) -> None:
    frames, lips = _speech_and_lips()
    offsets = (-2, 0, 2)
    cca = SpeechContext.fit(frames, offsets, dims, targets=lips)
    pca = SpeechContext.fit(frames, offsets, dims)
    z = np.concatenate([cca.apply(x) for x in frames])
    np.testing.assert_allclose(np.cov(z, rowvar=False).reshape(dims, dims), np.eye(dims), atol=0.05)
    y = np.concatenate(lips)[:, 0]
    r_cca = abs(np.corrcoef(z[:, 0], y)[0, 1])
    r_pca = max(abs(np.corrcoef(c, y)[0, 1]) for c in np.concatenate([pca.apply(x) for x in frames]).T)
    assert r_cca > 0.99 and r_pca < 0.5  # PCA keeps the loud directions; CCA the one 2 frames ahead
    stacked = stack_context(frames[0], np.array(offsets))
    np.testing.assert_allclose(cca.apply(frames[0]), stacked @ cca.projection)


def test_cca_frames_without_a_target_are_left_out_and_bad_targets_refused() -> None:
    frames, lips = _speech_and_lips(1)
    damaged = [y.copy() for y in lips]
    damaged[0][:50] = np.nan  # frames without a face
    a = SpeechContext.fit(frames, (-2, 0, 2), 2, targets=damaged)
    assert np.all(np.isfinite(a.projection))
    with pytest.raises(TrainingError, match="one row per stacked frame"):
        SpeechContext.fit(frames, (-2, 0, 2), 2, targets=[y[:-1] for y in lips])
