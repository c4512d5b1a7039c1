"""Baselines evaluated on the same folds and features as the GMM: the training mean, and ridge regression.

Both work on the static streams of the feature clock (``mfcc (T, 13)``, ``au (T, 4)``, ``lips (T, 20)``, as from
:func:`avlips.corpus.aligned_streams`), fitted on a fold's training utterances only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from sklearn.linear_model import Ridge

from avlips.errors import InputShapeError, TrainingError
from avlips.model.context import context_offsets, stack_context
from avlips.modes import MODE_STREAMS

__all__ = ["MeanBaseline", "RidgeBaseline", "context_offsets", "stack_context"]

Streams = Mapping[str, np.ndarray]


class MeanBaseline:
    """Predicts the mean lips vector of the training frames at every frame, whatever the input."""

    def fit(self, train: Sequence[Streams]) -> MeanBaseline:
        """Average the ``lips`` stream over all training frames."""
        if not train:
            raise TrainingError("the mean baseline needs training utterances")
        lips = np.concatenate([np.asarray(u["lips"], dtype=np.float64) for u in train])
        self.mean_ = lips.mean(axis=0)
        return self

    def predict(self, n_frames: int) -> np.ndarray:
        """``(n_frames, D)`` copies of the training mean."""
        return np.tile(self.mean_, (n_frames, 1))


class RidgeBaseline:
    """Ridge regression (scikit-learn ``Ridge``) of the lips statics on a context window of input frames, per mode.

    Inputs are standardised with the training frames' mean and deviation; then each frame's regressors are the
    input frames at ``context_offsets(context, stride)`` around it.

    Parameters
    ----------
    modes
        Conversion modes to fit (keys of :data:`avlips.modes.MODE_STREAMS`).
    context, stride
        Half-width of the window and the step between its frames, in feature frames (at 200 fps, 40 and 8 are
        +-200 ms in steps of one 25 fps video frame).
    alpha
        Ridge penalty on the standardised regressors.
    max_frames
        Training frames used at most (an evenly spaced subset beyond that; neighbouring 5 ms frames are nearly equal).
    """

    def __init__(
        self,
        modes: Sequence[str] = ("speech", "au", "speech+au"),
        *,
        context: int = 40,
        stride: int = 8,
        alpha: float = 1.0,
        max_frames: int = 100_000,
    ) -> None:
        for m in modes:
            if m not in MODE_STREAMS:
                raise InputShapeError(f"unknown mode {m!r}; modes are {sorted(MODE_STREAMS)}")
        self.modes = tuple(modes)
        self.offsets = context_offsets(context, stride)
        self.alpha = alpha
        self.max_frames = max_frames

    def _regressors(self, utt: Streams, mode: str, au_missing: np.ndarray | None = None) -> np.ndarray:
        parts = []
        for name in MODE_STREAMS[mode]:
            x = (np.asarray(utt[name], dtype=np.float64) - self.mean_[name]) / self.scale_[name]
            if name == "au" and au_missing is not None:
                x = np.where(au_missing[:, None], 0.0, x)  # a lost AU frame reads as the training mean
            parts.append(stack_context(x, self.offsets))
        return np.concatenate(parts, axis=1)

    def fit(self, train: Sequence[Streams]) -> RidgeBaseline:
        """Standardise on the training frames and fit one ridge model per mode."""
        if not train:
            raise TrainingError("the ridge baseline needs training utterances")
        names = sorted({n for m in self.modes for n in MODE_STREAMS[m]})
        self.mean_: dict[str, np.ndarray] = {}
        self.scale_: dict[str, np.ndarray] = {}
        for name in names:
            x = np.concatenate([np.asarray(u[name], dtype=np.float64) for u in train])
            self.mean_[name] = x.mean(axis=0)
            sd = x.std(axis=0)
            self.scale_[name] = np.where(sd > 1e-12, sd, 1.0)
        y = np.concatenate([np.asarray(u["lips"], dtype=np.float64) for u in train])
        self.lips_mean_ = y.mean(axis=0)
        keep = np.linspace(0, len(y) - 1, min(len(y), self.max_frames)).astype(int)
        # the kept frames by utterance (keep is sorted): each utterance's regressors are built whole (the context
        # window reaches its neighbours) and only its kept rows stacked, not every frame's
        ends = np.cumsum([len(u["lips"]) for u in train])
        bounds = np.searchsorted(keep, np.concatenate([[0], ends]))
        rows = [keep[bounds[k] : bounds[k + 1]] - (ends[k - 1] if k else 0) for k in range(len(train))]
        self.models_: dict[str, Ridge] = {}
        for mode in self.modes:
            X = np.concatenate([self._regressors(u, mode)[r] for u, r in zip(train, rows, strict=True)])
            # X is this fit's own array: Ridge may centre it in place (the same arithmetic, one copy fewer)
            self.models_[mode] = Ridge(alpha=self.alpha, copy_X=False).fit(X, y[keep])
        return self

    def predict(self, utt: Streams, mode: str, au_missing: np.ndarray | None = None) -> np.ndarray:
        """Lips statics ``(T, D)`` of one utterance in ``mode``.

        Where ``au_missing`` is True (face lost), both AU modes use the speech model for that frame: the project's one
        fallback rule, "frames without AUs use speech alone", as the GMM's. So ``au_missing`` in mode ``"au"`` or
        ``"speech+au"`` needs mode ``"speech"`` fitted and the ``mfcc`` stream in ``utt``. In the AU model's own
        context window a lost frame reads as the training mean of the AUs.
        """
        if mode not in self.models_:
            raise InputShapeError(f"mode {mode!r} was not fitted; fitted modes are {list(self.models_)}")
        out = self.models_[mode].predict(self._regressors(utt, mode, au_missing))
        if au_missing is not None and np.any(au_missing) and mode != "speech":
            if "speech" not in self.models_:
                raise InputShapeError(f"{mode} falls back to speech on frames without AUs: fit mode 'speech' too")
            out[au_missing] = self.models_["speech"].predict(self._regressors(utt, "speech"))[au_missing]
        return np.asarray(out, dtype=np.float64)
