"""How well the avatar outputs follow the true video: ARKit weights and Rhubarb cues, predicted against measured.

The truth of an utterance is measured on its own video: its tracked lip shapes, moved onto the speaker's neutral
(``shape - recording neutral + model neutral``, as :mod:`avlips.model.shape` trains on them), through the model's
calibration (:class:`avlips.blendshapes.BlendshapeCalibration`). The prediction is the converted lip shape
(:func:`avlips.avatar.avatar_track`) at the video frames. Both are compared on the frames with a tracked face:

- ``jaw_open_corr``: the correlation of predicted and true ``jawOpen`` per utterance, and its mean;
- ``mouth_set_corr``: per utterance, the mean correlation over the ARKit names the speaker moves in (those whose
  calibrated range, :attr:`BlendshapeCalibration.spread`, reaches the name's minimum full scale: in the others the
  truth is the tracker's jitter, :data:`avlips.blendshapes.MIN_FULL_SCALE`) and whose true weight moves in the
  utterance, then the mean over utterances; ``mouth_names`` lists them; ``all_names_corr`` is the same over every
  name whose true weight moves in the utterance, the speaker's own or not;
- ``rhubarb_agreement``: the share of frames whose Rhubarb cue (:func:`avlips.visemes.rhubarb_cues`) from the
  prediction is the cue from the truth. Both take the pauses of the utterance's own audio (:mod:`avlips.pauses`,
  the model's pause level) for Rhubarb's X, as ``animate`` does, so the two agree on pause frames by construction;
  ``rhubarb_speech_agreement`` is the share over the other frames alone, where the lips decide.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from avlips.corpus import UtteranceFeatures

#: A true weight whose standard deviation over an utterance is below this does not move there (no correlation).
MIN_MOVEMENT = 1e-3


@dataclass
class AvatarScore:
    """One utterance's avatar scores (see the module docstring); NaN where undefined."""

    id: str
    jaw_open_corr: float
    mouth_set_corr: float
    all_names_corr: float
    rhubarb_agreement: float
    n_frames: int
    rhubarb_speech_agreement: float = float("nan")
    n_speech_frames: int = 0


#: The summary's scores, in the reports' column order.
AVATAR_KEYS = ("jaw_open_corr", "mouth_set_corr", "all_names_corr", "rhubarb_agreement", "rhubarb_speech_agreement")


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    if a.std() < MIN_MOVEMENT or b.std() < 1e-12:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def moving_names(calibration: Any) -> np.ndarray:
    """``(27,)`` bool: the names whose speaker's range reaches their minimum full scale (see the module docstring)."""
    spread = np.asarray(calibration.spread if calibration.spread is not None else calibration.full)
    result: np.ndarray = spread >= np.asarray(calibration.full) - 1e-12
    return result


def score_avatar(model: Any, utt: UtteranceFeatures, shape_coefs: np.ndarray) -> AvatarScore:
    """Score a converted lip-shape trajectory ``(T, k)`` (at the feature rate, frame 0 at the audio's start)."""
    from avlips.avatar import avatar_track, format_track, shape_target, speech_pauses
    from avlips.blendshapes import ARKIT_MOUTH_NAMES
    from avlips.visemes import cues_at, rhubarb_cues

    target = shape_target(model)
    assert target.calibration is not None and target.basis.neutral_ is not None
    if utt.lip_shape is None or utt.lip_neutral is None:
        raise ValueError(f"{utt.source or utt.id}: the features hold no lip shape; extract them again")
    valid = np.asarray(utt.face_valid, dtype=bool)
    times = np.asarray(utt.video_times, dtype=np.float64)
    end = (len(shape_coefs) - 1) / model.feature_config.frame_rate
    keep = valid & (times >= 0) & (times <= end)
    truth_shapes = utt.lip_shape - utt.lip_neutral + target.basis.neutral_
    truth = target.calibration.weights(truth_shapes)
    rate = model.feature_config.frame_rate
    pred = avatar_track(target, shape_coefs, rate, np.clip(times, 0.0, end)).arkit
    pauses = speech_pauses(target, utt.mfcc, rate, times)
    jaw = ARKIT_MOUTH_NAMES.index("jawOpen")
    corrs = [_corr(truth[keep, k], pred[keep, k]) for k in range(truth.shape[1])]
    finite = [c for c, k in zip(corrs, moving_names(target.calibration), strict=True) if k and np.isfinite(c)]
    every = [c for c in corrs if np.isfinite(c)]
    duration = float(times[-1]) + 1.0 / utt.fps
    cue_t = rhubarb_cues(truth, times, duration=duration, pauses=pauses)  # at the truth's own frames
    # the cues animate writes: decided at the cue rate (the video's frames for GRID's 25 fps)
    cues = format_track(target, shape_coefs, rate, times, "rhubarb-json", duration=duration, mfcc=utt.mfcc)
    cue_p = rhubarb_cues(cues.arkit, cues.times, duration=duration, pauses=cues.pauses)
    same = cues_at(cue_t, times[keep]) == cues_at(cue_p, times[keep])
    spoken = same[~pauses[keep]] if pauses is not None else same
    return AvatarScore(
        utt.id,
        corrs[jaw],
        float(np.mean(finite)) if finite else float("nan"),
        float(np.mean(every)) if every else float("nan"),
        float(np.mean(same)) if same.size else float("nan"),
        int(keep.sum()),
        float(np.mean(spoken)) if spoken.size else float("nan"),
        int(spoken.size),
    )


def summarize(scores: Sequence[AvatarScore], model: Any = None) -> dict[str, Any]:
    """Means over utterances (NaN entries left out) and the frame-weighted Rhubarb agreements; with the model, the
    names the mouth-set correlation is over."""
    from avlips.blendshapes import ARKIT_MOUTH_NAMES

    def mean(name: str) -> float | None:
        v = np.array([getattr(s, name) for s in scores], dtype=np.float64)
        v = v[np.isfinite(v)]
        return float(v.mean()) if v.size else None

    def pooled(name: str, count: str) -> float | None:
        frames = np.array([getattr(s, count) for s in scores], dtype=np.float64)
        agree = np.array([getattr(s, name) for s in scores], dtype=np.float64)
        ok = np.isfinite(agree) & (frames > 0)
        return float((agree[ok] * frames[ok]).sum() / frames[ok].sum()) if ok.any() else None

    return {
        "jaw_open_corr": mean("jaw_open_corr"),
        "mouth_set_corr": mean("mouth_set_corr"),
        "all_names_corr": mean("all_names_corr"),
        "rhubarb_agreement": pooled("rhubarb_agreement", "n_frames"),
        "rhubarb_speech_agreement": pooled("rhubarb_speech_agreement", "n_speech_frames"),
        "n_utterances": len(scores),
        "mouth_names": (
            None
            if model is None or model.shape is None or model.shape.calibration is None
            else [n for n, k in zip(ARKIT_MOUTH_NAMES, moving_names(model.shape.calibration), strict=True) if k]
        ),
    }
