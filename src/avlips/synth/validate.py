"""How well features extracted from synthetic clips follow the generator's ground truth."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from avlips.errors import FeatureError
from avlips.synth.articulation import AU_DRIVERS
from avlips.synth.corpus import load_mouth_params

if TYPE_CHECKING:
    from avlips.corpus import UtteranceFeatures

AU_LABELS = ("AU0 upper lip raiser", "AU1 jaw lowerer", "AU2 lip stretcher", "AU4 lip corner depressor")


@dataclass(frozen=True)
class AUAgreement:
    """Pearson correlation of each extracted AU with the mouth parameter that drives it, over a corpus.

    Attributes
    ----------
    correlations : numpy.ndarray
        ``(4,)`` in ``AU_NAMES`` order (AU0, AU1, AU2, AU4).
    n_frames, n_utterances : int
        Frames (with a tracked face) and utterances compared.
    """

    correlations: np.ndarray
    n_frames: int
    n_utterances: int

    def report(self) -> str:
        lines = [f"AUs vs true mouth parameters ({self.n_frames} frames of {self.n_utterances} utterances):"]
        for label, driver, r in zip(AU_LABELS, AU_DRIVERS, self.correlations, strict=True):
            lines.append(f"  {label:26s} vs {driver:28s} r = {r:.3f}")
        return "\n".join(lines)


def au_agreement(features: Sequence[UtteranceFeatures], corpus_dir: str | os.PathLike[str]) -> AUAgreement:
    """Compare the AUs of extracted synthetic utterances with the ``<id>.mouth.npz`` ground truth in ``corpus_dir``.

    Parameters
    ----------
    features : sequence of UtteranceFeatures
        From :func:`avlips.corpus.extract_corpus` / :func:`avlips.corpus.load_features_dir` on the corpus.
    corpus_dir : path
        The folder :func:`avlips.synth.corpus.write_synth_corpus` wrote.

    Raises
    ------
    FeatureError
        An utterance has no ground-truth file, or its frame count differs from the ground truth's.
    """
    root = Path(corpus_dir)
    got: list[np.ndarray] = []
    want: list[np.ndarray] = []
    for utt in features:
        path = root / f"{utt.id}.mouth.npz"
        arrays, _ = load_mouth_params(path)
        targets = arrays["au_targets"]
        if targets.shape[0] != utt.au.shape[0]:
            raise FeatureError(
                f"{path}: {targets.shape[0]} frames of ground truth but {utt.au.shape[0]} video frames extracted"
            )
        keep = np.asarray(utt.face_valid, dtype=bool)
        got.append(utt.au[keep])
        want.append(targets[keep])
    if not got:
        raise FeatureError(f"{root}: no utterances to compare")
    a, t = np.concatenate(got), np.concatenate(want)
    corr = np.array([_pearson(a[:, k], t[:, k]) for k in range(4)])
    return AUAgreement(corr, int(a.shape[0]), len(got))


def _pearson(x: np.ndarray, y: np.ndarray) -> float:
    if x.std() == 0 or y.std() == 0:
        return 0.0
    return float(np.corrcoef(x, y)[0, 1])
