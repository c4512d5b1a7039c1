"""The real engine of the evaluation: avlips' own training (:func:`avlips.training.train_model`) and conversion.

A fold's ML model is ``train_model(train, criterion="ml")``: the eigenlips basis, the input normalisation and the
joint GMM, all fitted on the fold's training utterances. Its MCTE models are copies of it refined by
:func:`avlips.model.mcte.train_mcte`, one per mode (MCTE holds the MAP mixture sequence of Eq. 4 fixed, and that
sequence comes from the mode's inputs), so MCTE starts from the fold's ML model and EM is not run again.
Conversion is :class:`avlips.model.convert.Converter` on the model's normalised input statics (the converter takes the
dynamic features itself, after blanking frames without AUs, so a lost face leaks nothing through the deltas).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from avlips.corpus import UtteranceFeatures
from avlips.errors import FeatureError


@dataclass
class GMMEngine:
    """Fits and converts with avlips' training and conversion code (see the module docstring).

    Parameters
    ----------
    covariance_type
        ``"diag"``, the paper's (Eq. 10).
    max_iter, tol, reg_covar
        EM settings passed to :func:`avlips.training.train_model`.
    eigenlips_max_samples
        Mouth crops the fold's PCA is fitted on, at most (drawn from the fold's training utterances).
    mcte_options
        Keyword arguments of :func:`avlips.model.mcte.train_mcte` (epochs, step size, ...).
    sequence
        Mixture sequence of conversion: ``"map"`` (Eq. 4, the paper) or ``"soft"``.
    """

    covariance_type: str = "diag"
    max_iter: int = 100
    tol: float = 1e-4
    reg_covar: float = 1e-3
    eigenlips_max_samples: int = 6000
    mcte_options: Mapping[str, Any] = field(default_factory=dict)
    sequence: str = "map"

    def describe(self) -> dict[str, Any]:
        """The engine's settings, for the report."""
        return {
            "engine": "avlips.training.train_model + avlips.model.convert.Converter",
            "covariance_type": self.covariance_type,
            "max_iter": self.max_iter,
            "tol": self.tol,
            "reg_covar": self.reg_covar,
            "eigenlips_max_samples": self.eigenlips_max_samples,
            "mcte_options": dict(self.mcte_options),
            "sequence": self.sequence,
            "stream_weights": "equal (1) in training; each mode's posteriors use only its own streams",
        }

    def fit(self, train: Sequence[UtteranceFeatures], *, n_components: int, random_state: int) -> Any:
        from avlips.training import train_model

        return train_model(
            train,
            mixtures=n_components,
            criterion="ml",
            covariance_type=self.covariance_type,
            random_state=random_state,
            jobs=1,
            quiet=True,
            max_iter=self.max_iter,
            tol=self.tol,
            reg_covar=self.reg_covar,
            eigenlips_max_samples=self.eigenlips_max_samples,
            reference_face=False,
        )

    def refine(self, model: Any, train: Sequence[Mapping[str, np.ndarray]], *, mode: str, random_state: int) -> Any:
        from avlips.model.mcte import train_mcte

        utts = [{**self._inputs(model, s, mode, None), "lips": s["lips"]} for s in train]
        result = train_mcte(model, utts, mode=mode, random_state=random_state, quiet=True, **dict(self.mcte_options))
        refined = copy.copy(model)  # shares the basis and normalisation; only the GMM differs
        refined.gmm = result.gmm
        refined.training = copy.deepcopy(model.training)
        refined.training.criterion = "mcte"
        refined.training.mcte_loss = [float(x) for x in result.loss_history]
        return refined

    def streams(self, model: Any, utt: UtteranceFeatures) -> dict[str, np.ndarray]:
        from avlips.training import utterance_streams

        aligned = utterance_streams(utt, model)
        out = {k: np.asarray(v, dtype=np.float64) for k, v in aligned.items()}
        out["au_valid"] = np.asarray(aligned.face_valid, dtype=bool)
        out["times"] = np.asarray(aligned.times, dtype=np.float64)
        out["first_frame"] = np.array(aligned.first_frame)
        return out

    def convert(
        self, model: Any, streams: Mapping[str, np.ndarray], mode: str, au_missing: np.ndarray | None
    ) -> np.ndarray:
        from avlips.model.convert import Converter

        inputs = self._inputs(model, streams, mode, au_missing)
        y = Converter(model, mode=mode, sequence=self.sequence).convert(inputs, au_missing)
        return np.asarray(y, dtype=np.float64)

    @staticmethod
    def _inputs(
        model: Any, streams: Mapping[str, np.ndarray], mode: str, au_missing: np.ndarray | None
    ) -> dict[str, np.ndarray]:
        """The mode's input statics, normalised as in training (the converter adds the dynamic features)."""
        from avlips.model.convert import MODES

        needed = set(MODES[mode]) | ({"mfcc"} if au_missing is not None else set())
        return {n: model.normalize(n, streams[n]) for n in model.input_streams if n in needed}

    def audio(self, utt: UtteranceFeatures) -> np.ndarray:
        from avlips.media import read_audio

        path = utt.audio_source or utt.source
        if not path:
            raise FeatureError(f"{utt.id}: the features do not say which file the audio came from")
        return np.asarray(read_audio(path, sample_rate=utt.config.sample_rate).samples, dtype=np.float64)

    def mfcc(self, utt: UtteranceFeatures, samples: np.ndarray) -> np.ndarray:
        from avlips.features.audio import mfcc
        from avlips.media import Audio

        audio = Audio(samples=np.asarray(samples, dtype=np.float32), sample_rate=utt.config.sample_rate)
        return mfcc(audio, utt.config)

    def training_info(self, model: Any) -> dict[str, Any]:
        t = model.training
        ll = list(t.ml_log_likelihood)
        return {
            "criterion": t.criterion,
            "mixtures": t.mixtures,
            "em_iterations": len(ll),
            "ml_log_likelihood": ll[-1] if ll else None,
            "mcte_loss": [float(x) for x in t.mcte_loss],
            "n_frames": t.n_frames,
            "eigenlips_explained_variance": t.settings.get("eigenlips_explained_variance_ratio"),
        }
