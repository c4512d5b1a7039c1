"""Trajectory error metrics: the paper's MSE (Eq. 16), a normalised MSE and correlation.

What we compute, since the paper's Eq. 16 writes a norm where its figures (about 1e5 to 1e6) only fit a squared one:

- ``mse``: ``(1/T) sum_t ||yhat_t - y_t||_2^2``, the squared Euclidean error summed over the 20 PCA dimensions and
  averaged over frames, in the PCA units of the eigenlips basis (coefficients of mouth crops in 0-255 pixel values).
  Over several utterances the frames are pooled (a frame-weighted mean).
- ``nmse``: the same sum of squared errors divided by the total variance of the true trajectory about its own mean,
  pooled over the same frames: 1 is the error of predicting the (unknown) mean of the test frames at every frame.
- ``corr``: Pearson's correlation between the converted and the true trajectory, per utterance and PCA dimension,
  averaged over dimensions and then utterances (dimensions where either is constant are left out of the mean).
- ``articulation``: how far the mouth moves against the truth: per utterance the ratio of the converted to the
  true standard deviation over time of the first :data:`ARTICULATION_DIMS` PCA coefficients (the mouth's largest
  motions: opening first), averaged over those dimensions and then utterances. 1 is the truth's range; a converter
  that mumbles stays well below it, whatever its MSE.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from avlips.errors import InputShapeError
from avlips.streams import check_finite

#: PCA coefficients the articulation ratio is measured on.
ARTICULATION_DIMS = 3


@dataclass(frozen=True)
class UtteranceScore:
    """Sufficient statistics of one converted utterance, from which every metric is pooled.

    Attributes
    ----------
    id
        The utterance.
    n_frames
        T.
    sse
        Sum over frames and dimensions of the squared error.
    sum_true
        Sum over frames of the true trajectory, ``(D,)``.
    sumsq_true
        Sum over frames and dimensions of the squared true trajectory.
    corr
        Mean over dimensions of the per-dimension correlation, NaN when no dimension has variance in both.
    articulation
        Mean over the first :data:`ARTICULATION_DIMS` dimensions of ``std(predicted) / std(true)`` (NaN where the
        truth does not move).
    """

    id: str
    n_frames: int
    sse: float
    sum_true: np.ndarray
    sumsq_true: float
    corr: float
    articulation: float = float("nan")

    @property
    def mse(self) -> float:
        """Eq. 16 on this utterance (squared norm)."""
        return self.sse / self.n_frames


def score_utterance(utt_id: str, predicted: np.ndarray, true: np.ndarray) -> UtteranceScore:
    """Score one converted trajectory against the truth.

    Parameters
    ----------
    utt_id
        Name of the utterance (kept in the score).
    predicted, true
        ``(T, D)`` trajectories in the same units.

    Returns
    -------
    UtteranceScore
    """
    predicted = np.asarray(predicted, dtype=np.float64)
    true = np.asarray(true, dtype=np.float64)
    if predicted.shape != true.shape or predicted.ndim != 2 or predicted.shape[0] == 0:
        raise InputShapeError(f"{utt_id}: converted {predicted.shape} and true {true.shape} trajectories differ")
    check_finite(f"{utt_id}: converted trajectory", predicted)
    check_finite(f"{utt_id}: true trajectory", true)
    err = predicted - true
    return UtteranceScore(
        id=utt_id,
        n_frames=true.shape[0],
        sse=float(np.sum(err * err)),
        sum_true=true.sum(axis=0),
        sumsq_true=float(np.sum(true * true)),
        corr=mean_correlation(predicted, true),
        articulation=articulation_ratio(predicted, true),
    )


def articulation_ratio(predicted: np.ndarray, true: np.ndarray) -> float:
    """Mean over the first :data:`ARTICULATION_DIMS` dimensions of ``std(predicted) / std(true)`` over time."""
    k = min(ARTICULATION_DIMS, true.shape[1])
    sd_true = np.asarray(true, dtype=np.float64)[:, :k].std(axis=0)
    sd_pred = np.asarray(predicted, dtype=np.float64)[:, :k].std(axis=0)
    ok = sd_true > 1e-12
    return float(np.mean(sd_pred[ok] / sd_true[ok])) if np.any(ok) else float("nan")


def mean_correlation(predicted: np.ndarray, true: np.ndarray) -> float:
    """Mean over dimensions of Pearson's r between two ``(T, D)`` arrays; NaN if no dimension varies in both."""
    p = predicted - predicted.mean(axis=0)
    t = true - true.mean(axis=0)
    sp = np.sqrt(np.sum(p * p, axis=0))
    st = np.sqrt(np.sum(t * t, axis=0))
    # a constant trajectory (the mean baseline, a dimension that never moves) has no defined correlation; "constant"
    # is relative to the values' magnitude, since subtracting a mean leaves rounding noise
    ok = (np.ptp(predicted, axis=0) > 1e-9 * (1.0 + np.max(np.abs(predicted), axis=0))) & (
        np.ptp(true, axis=0) > 1e-9 * (1.0 + np.max(np.abs(true), axis=0))
    )
    if not np.any(ok):
        return float("nan")
    r = np.sum(p[:, ok] * t[:, ok], axis=0) / (sp[ok] * st[ok])
    return float(np.mean(r))


@dataclass(frozen=True)
class Metrics:
    """Pooled metrics of a set of converted utterances (one fold, or the average of several)."""

    mse: float
    nmse: float
    corr: float
    n_frames: int
    n_utterances: int
    articulation: float = float("nan")

    def to_dict(self) -> dict[str, float | int | None]:
        return {
            "mse": _num(self.mse),
            "nmse": _num(self.nmse),
            "corr": _num(self.corr),
            "articulation": _num(self.articulation),
            "n_frames": self.n_frames,
            "n_utterances": self.n_utterances,
        }


def _num(x: float) -> float | None:
    """JSON has no NaN: undefined figures (a constant prediction's correlation) become null."""
    return None if not np.isfinite(x) else float(x)


def pool(scores: Sequence[UtteranceScore]) -> Metrics:
    """Pool utterance scores into MSE (frame-weighted), NMSE (against the pooled variance) and mean correlation."""
    if not scores:
        raise InputShapeError("no utterances to score")
    n = sum(s.n_frames for s in scores)
    sse = sum(s.sse for s in scores)
    total = np.sum([s.sum_true for s in scores], axis=0)
    sumsq = sum(s.sumsq_true for s in scores)
    ss_tot = sumsq - float(total @ total) / n
    return Metrics(
        mse=sse / n,
        nmse=sse / ss_tot if ss_tot > 0 else float("nan"),
        corr=_finite_mean([s.corr for s in scores]),
        n_frames=n,
        n_utterances=len(scores),
        articulation=_finite_mean([s.articulation for s in scores]),
    )


def _finite_mean(values: Sequence[float]) -> float:
    arr = np.asarray(values, dtype=np.float64)
    arr = arr[np.isfinite(arr)]
    return float(arr.mean()) if arr.size else float("nan")


def average_folds(per_fold: Sequence[Metrics]) -> Metrics:
    """The paper's "results of all folds are averaged": the unweighted mean of each fold's metrics."""
    if not per_fold:
        raise InputShapeError("no folds to average")

    return Metrics(
        mse=_finite_mean([m.mse for m in per_fold]),
        nmse=_finite_mean([m.nmse for m in per_fold]),
        corr=_finite_mean([m.corr for m in per_fold]),
        n_frames=sum(m.n_frames for m in per_fold),
        n_utterances=sum(m.n_utterances for m in per_fold),
        articulation=_finite_mean([m.articulation for m in per_fold]),
    )


def relative_improvement(baseline: float, improved: float) -> float:
    """``(baseline - improved) / baseline``: the share of the baseline's error removed (0.22 is the paper's 22%)."""
    if not np.isfinite(baseline) or not np.isfinite(improved) or baseline == 0:
        return float("nan")
    return (baseline - improved) / baseline
