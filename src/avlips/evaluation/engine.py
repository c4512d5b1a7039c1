"""The real engine of the evaluation: avlips' own training (:func:`avlips.training.train_model`) and conversion.

A fold's ML model is ``train_model(train, settings)`` with ``criterion="ml"``: the eigenlips basis, the input
normalisation and the joint GMM, all fitted on the fold's training utterances. Its MCTE models are copies of it
refined by :func:`avlips.model.mcte.train_mcte`, one per mode (MCTE holds the MAP mixture sequence of Eq. 4 fixed,
and that sequence comes from the mode's inputs), so MCTE starts from the fold's ML model and EM is not run again.
Inputs go through the model layer's one preparation (:func:`avlips.model.inputs.model_input_streams`), the AUs of
frames without a face blanked, exactly as ``avlips train`` and ``avlips animate`` prepare them; MCTE's loss leaves out
the frames without a face, as ``avlips train``'s does.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from avlips.corpus import AlignedStreams, UtteranceFeatures
from avlips.errors import FeatureError
from avlips.training import TrainSettings

if TYPE_CHECKING:
    from avlips.evaluation.avatar_metrics import AvatarScore
    from avlips.model.io import LipsModel


@dataclass
class GMMEngine:
    """Fits and converts with avlips' training and conversion code (see the module docstring).

    Parameters
    ----------
    settings
        The training settings of every fold (:class:`avlips.training.TrainSettings`); the criterion is forced to
        ``"ml"`` for the fold's fit (MCTE runs per mode in :meth:`refine`), and the mixtures and seed come from the
        protocol.
    sequence
        Mixture sequence of conversion: ``"map"`` (Eq. 4, the paper) or ``"soft"``.
    """

    settings: TrainSettings = field(default_factory=lambda: TrainSettings(eigenlips_max_samples=6000))
    sequence: str = "map"
    # The last fit's model and its training utterances' aligned streams (by id of the utterance object, with the
    # object), which training has just computed: streams() hands each out once instead of aligning it again.
    _aligned: tuple[Any, dict[int, tuple[UtteranceFeatures, AlignedStreams]]] | None = field(
        default=None, init=False, repr=False, compare=False
    )

    def describe(self) -> dict[str, Any]:
        """The engine's settings, for the report."""
        return {
            "engine": "avlips.training.train_model + avlips.model.convert.Converter",
            "training": self.settings.to_dict(),
            "sequence": self.sequence,
            "stream_weights": "equal (1) in training; each mode's posteriors use only its own streams",
        }

    def fit(self, train: Sequence[UtteranceFeatures], *, n_components: int, random_state: int) -> LipsModel:
        from avlips.training import train_model_with_streams

        # the fold's GMM (ML); MCTE per mode and the neural converter are fitted by refine and fit_neural; no sample
        # library (the evaluation scores trajectories, it renders nothing)
        settings = dataclasses.replace(
            self.settings,
            criterion="ml",
            converter="gmm",
            mixtures=n_components,
            random_state=random_state,
            samples_max_frames=0,
        )
        self._aligned = None
        model, aligned = train_model_with_streams(train, settings, jobs=1, quiet=True, reference_face=False)
        self._aligned = (model, {id(u): (u, a) for u, a in zip(train, aligned, strict=True)})
        return model

    @staticmethod
    def fitted_ids(model: LipsModel, piece: str = "ml") -> list[str]:
        """The utterance ids a model's ``piece`` (``"ml"``: basis, normalisation, GMM; ``"mcte"``) was fitted on,
        as recorded by the code that fitted it."""
        key = {"mcte": "mcte_utterance_ids", "neural": "neural_utterance_ids"}.get(piece, "utterance_ids")
        return [str(i) for i in model.training.settings.get(key, [])]

    def refine(
        self, model: LipsModel, train: Sequence[Mapping[str, np.ndarray]], *, mode: str, random_state: int
    ) -> LipsModel:
        from avlips.model.mcte import train_mcte

        utts = [
            {
                **self._inputs(model, s, mode, ~np.asarray(s["au_valid"], dtype=bool)),
                "lips": s["lips"],
                "valid": np.asarray(s["au_valid"], dtype=bool),
            }
            for s in train
        ]
        options = dataclasses.asdict(self.settings.mcte)
        # from the mode's own ML lips parameters (with linear experts: the residual variances about them)
        result = train_mcte(
            model.gmm_for(mode), utts, mode=mode, random_state=random_state, quiet=True, experts=model.experts,
            **options,
        )  # fmt: skip
        refined = copy.copy(model)  # shares the basis and normalisation; only the GMM differs
        refined.gmm = result.gmm
        if result.experts is not None:  # the mode's experts refined beside its means
            refined.experts = {**model.experts, mode: result.experts}
        refined.mode_lips = {}
        refined.training = copy.deepcopy(model.training)
        refined.training.criterion = "mcte"
        refined.training.mcte_loss = [float(x) for x in result.loss_history]
        refined.training.settings["mcte_utterance_ids"] = [str(s["id"]) for s in train if "id" in s]
        return refined

    def streams(self, model: LipsModel, utt: UtteranceFeatures) -> dict[str, np.ndarray]:
        from avlips.model.inputs import utterance_streams

        aligned = self._take_aligned(model, utt)
        if aligned is None:
            aligned = utterance_streams(utt, model)
        out = {k: np.asarray(v, dtype=np.float64) for k, v in aligned.items()}
        out["au_valid"] = np.asarray(aligned.face_valid, dtype=bool)
        out["times"] = np.asarray(aligned.times, dtype=np.float64)
        out["first_frame"] = np.array(aligned.first_frame)
        out["id"] = np.array(utt.id)
        return out

    def _take_aligned(self, model: LipsModel, utt: UtteranceFeatures) -> AlignedStreams | None:
        """The streams the fit of ``model`` aligned for ``utt`` (once: the entry is dropped), or None."""
        if self._aligned is None or self._aligned[0] is not model:
            return None
        cache = self._aligned[1]
        entry = cache.pop(id(utt), None)
        if not cache:
            self._aligned = None  # all handed out: hold neither the model nor the streams any longer
        return entry[1] if entry is not None and entry[0] is utt else None

    def fit_neural(
        self, model: LipsModel, train: Sequence[Mapping[str, np.ndarray]], *, modes: Sequence[str], random_state: int
    ) -> LipsModel:
        from avlips.model.inputs import normalized_statics
        from avlips.model.neural import NeuralConverter

        utts = []
        for s in train:
            valid = np.asarray(s["au_valid"], dtype=bool)
            norm = normalized_statics(model.normalization, s, au_missing=~valid)
            utt = {**norm, "lips": s["lips"], "valid": valid}
            if "shape" in s:  # the lip-shape head, as training fits it
                utt["shape"] = s["shape"]
            utts.append(utt)
        settings = dataclasses.replace(self.settings.neural, random_state=random_state)
        net = NeuralConverter(model.raw_layout(), settings).fit(utts, modes=list(modes))
        out = copy.copy(model)  # shares the basis and normalisation
        out.neural, out.converter = net, "neural"
        out.training = copy.deepcopy(model.training)
        out.training.settings["neural_utterance_ids"] = [str(s["id"]) for s in train]
        out.training.settings["neural_fit"] = net.fit_info
        return out

    def convert(
        self, model: LipsModel, streams: Mapping[str, np.ndarray], mode: str, au_missing: np.ndarray | None
    ) -> np.ndarray:
        from avlips.model.convert import convert_statics
        from avlips.modes import FALLBACK_STREAM, mode_streams

        needed = set(mode_streams(mode)) | ({FALLBACK_STREAM} if au_missing is not None else set())
        statics = {n: streams[n] for n in model.input_streams if n in needed}
        missing = au_missing if "au" in statics else None
        sequence = self.sequence if model.converter == "gmm" else "map"
        return convert_statics(model, statics, mode, au_missing=missing, sequence=sequence)

    def avatar(
        self,
        model: LipsModel,
        utt: UtteranceFeatures,
        streams: Mapping[str, np.ndarray],
        mode: str,
        au_missing: np.ndarray | None,
    ) -> AvatarScore | None:
        """The avatar outputs of one converted utterance against its own video (:mod:`avlips.evaluation.
        avatar_metrics`), or None where the model or the features have no lip shape."""
        from avlips.evaluation.avatar_metrics import score_avatar
        from avlips.model.convert import convert_targets
        from avlips.modes import FALLBACK_STREAM, mode_streams

        target = getattr(model, "shape", None)
        if target is None or target.calibration is None or utt.lip_shape is None:
            return None
        needed = set(mode_streams(mode)) | ({FALLBACK_STREAM} if au_missing is not None else set())
        statics = {n: streams[n] for n in model.input_streams if n in needed}
        missing = au_missing if "au" in statics else None
        sequence = self.sequence if model.converter == "gmm" else "map"
        out = convert_targets(model, statics, mode, au_missing=missing, sequence=sequence)
        if "shape" not in out:
            return None
        first = int(streams["first_frame"])  # back on the audio's clock
        coefs = np.concatenate([np.repeat(out["shape"][:1], first, axis=0), out["shape"]])
        return score_avatar(model, utt, coefs)

    @staticmethod
    def _inputs(
        model: LipsModel, streams: Mapping[str, np.ndarray], mode: str, au_missing: np.ndarray | None
    ) -> dict[str, np.ndarray]:
        """The mode's input streams (and speech, the fallback where AUs miss), prepared as training prepared them."""
        from avlips.model.inputs import model_input_streams
        from avlips.modes import FALLBACK_STREAM, mode_streams

        needed = set(mode_streams(mode)) | ({FALLBACK_STREAM} if au_missing is not None else set())
        statics = {n: streams[n] for n in model.input_streams if n in needed}
        return model_input_streams(model, statics, au_missing=au_missing if "au" in statics else None)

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

    def training_info(self, model: LipsModel) -> dict[str, Any]:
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
            **({"neural": t.settings["neural_fit"]} if model.converter == "neural" else {}),
        }
