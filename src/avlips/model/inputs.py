"""The one preparation of a model's inputs, for training, MCTE, evaluation, animation and streaming.

From the statics of an utterance on the MFCC clock to what the joint GMM sees:

1. each input stream's statics are standardised with the model's training mean and deviation
   (:meth:`avlips.model.io.LipsModel.normalize`);
2. AU frames without a face (``au_missing``) are set to 0, the normalised mean, so that they carry nothing into the
   dynamic features of their neighbours (their posteriors use speech alone, :mod:`avlips.modes`);
3. a stream with a speech context (:class:`avlips.model.context.SpeechContext`: the MFCC frames around each frame,
   stacked and projected) is replaced by its projection;
4. the dynamic features are taken with the stream's windows (:func:`avlips.streams.apply_windows`), the frames
   beyond the utterance's ends being the edge frames repeated (``edges="replicate"``, models from this version on)
   or zero (``"zero"``, the first models' rule; zero is the mean, but the edge frames' deltas then measure the jump
   from the mean to the first frame, an outlier EM spent a mixture on).

The lips (the target) keep zero beyond the edges, the rule of MLPG's ``W`` (so ``Y = W y`` holds exactly); MLPG
ignores the dynamic features of the edge frames, and training leaves those frames out of EM
(:func:`lips_edge_frames`).

Every user of a model calls :func:`model_input_streams` (or :func:`prepare_utterance`, which adds the lips and the
valid mask for training and MCTE), so a model converts exactly the inputs it was trained on.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from avlips.errors import InputShapeError, ModelFormatError
from avlips.streams import JointLayout, Window, apply_windows

if TYPE_CHECKING:
    from avlips.corpus import AlignedStreams, UtteranceFeatures
    from avlips.model.context import SpeechContext
    from avlips.model.io import LipsModel

TARGET_STREAM = "lips"

#: Rules for the frames beyond an utterance's ends in the input streams' dynamic features.
EDGE_RULES = ("zero", "replicate")
#: Interpolants that put the video streams (AUs, eigenlips) on the MFCC clock.
INTERPOLATIONS = ("linear", "cubic")


@dataclass(frozen=True)
class Preparation:
    """How a model's inputs are prepared; stored in the model file, so conversion repeats what training did.

    Attributes
    ----------
    edges
        ``"replicate"`` (default) or ``"zero"`` (models written before it existed): the input streams' frames beyond
        the utterance's ends, for their dynamic features.
    interpolation
        ``"cubic"`` (default) or ``"linear"`` (the first models): how the 25 fps video streams are put on the
        200 fps MFCC clock (:func:`avlips.streams.resample_to_times`).
    """

    edges: str = "replicate"
    interpolation: str = "cubic"

    def __post_init__(self) -> None:
        if self.edges not in EDGE_RULES:
            raise ModelFormatError(f"unknown edge rule {self.edges!r}; use one of {EDGE_RULES}")
        if self.interpolation not in INTERPOLATIONS:
            raise ModelFormatError(f"unknown interpolation {self.interpolation!r}; use one of {INTERPOLATIONS}")

    def to_dict(self) -> dict[str, str]:
        return {"edges": self.edges, "interpolation": self.interpolation}

    @classmethod
    def from_dict(cls, data: object, *, source: str) -> Preparation:
        if not isinstance(data, dict) or set(data) - {"edges", "interpolation"}:
            raise ModelFormatError(f"{source}: malformed input preparation {data!r}")
        try:
            return cls(**{k: str(v) for k, v in data.items()})
        except ModelFormatError as exc:
            raise ModelFormatError(f"{source}: {exc}") from None


#: What models written before the preparation was recorded did.
LEGACY_PREPARATION = Preparation(edges="zero", interpolation="linear")


def windows_with_edges(x: np.ndarray, windows: Sequence[Window], edges: str) -> np.ndarray:
    """``apply_windows(x, windows)`` with the frames beyond the ends zero, or the edge frames repeated."""
    if edges == "zero" or x.shape[0] == 0:
        return apply_windows(x, windows)
    if edges != "replicate":
        raise InputShapeError(f"unknown edge rule {edges!r}; use one of {EDGE_RULES}")
    reach = max(max(left, right) for left, right, _ in windows)
    if reach == 0:
        return apply_windows(x, windows)
    padded = np.concatenate([np.repeat(x[:1], reach, axis=0), x, np.repeat(x[-1:], reach, axis=0)])
    return apply_windows(padded, windows)[reach : reach + x.shape[0]]


def normalized_statics(
    normalization: Mapping[str, tuple[np.ndarray, np.ndarray]],
    statics: Mapping[str, np.ndarray],
    *,
    au_missing: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Steps 1 and 2: the input statics standardised, AUs of frames without a face at the normalised mean.

    What the neural converter reads (it stacks its own context); :func:`input_streams` goes on from here.

    Parameters
    ----------
    normalization
        ``{stream: (mean, std)}`` of the training frames; only these streams are read from ``statics``.
    statics
        ``{stream: (T, static_dim)}`` on the MFCC clock (absent streams are left out, other keys ignored).
    au_missing
        ``(T,)`` bool: frames without AUs (their values may be NaN).

    Raises
    ------
    InputShapeError
        A stream of the wrong width, NaN or inf (outside ``au_missing``), streams of different lengths.
    """
    out: dict[str, np.ndarray] = {}
    lengths = set()
    for name, (mean, std) in normalization.items():
        if name not in statics:
            continue
        x = np.asarray(statics[name], dtype=np.float64)
        width = np.asarray(mean).shape[0]
        if x.ndim != 2 or x.shape[1] != width:
            raise InputShapeError(f"input stream {name!r} must be (T, {width}), got {x.shape}")
        lengths.add(x.shape[0])
        x = (x - mean) / std
        if name == "au" and au_missing is not None:
            lost = np.asarray(au_missing, dtype=bool)
            if lost.shape != (x.shape[0],):
                raise InputShapeError(f"au_missing must be ({x.shape[0]},) bool, got {lost.shape}")
            x = np.where(lost[:, None], 0.0, x)
        if not np.all(np.isfinite(x)):
            raise InputShapeError(f"input stream {name!r} holds NaN or infinite values")
        out[name] = x
    if len(lengths) > 1:
        raise InputShapeError(f"input streams have different lengths {sorted(lengths)}")
    return out


def input_streams(
    layout: JointLayout,
    normalization: Mapping[str, tuple[np.ndarray, np.ndarray]],
    statics: Mapping[str, np.ndarray],
    *,
    au_missing: np.ndarray | None = None,
    edges: str = "replicate",
    context: Mapping[str, SpeechContext] | None = None,
) -> dict[str, np.ndarray]:
    """Normalised input streams with their dynamic features, ``{stream: (T, static_dim * n_windows)}``.

    Parameters
    ----------
    layout, normalization
        The model's stream layout and ``{stream: (mean, std)}`` of the training frames.
    statics, au_missing
        As :func:`normalized_statics` (only the layout's input streams are read).
    edges
        The edge rule of the input streams' dynamic features (see the module docstring).
    context
        ``{stream: SpeechContext}``: streams whose statics are stacked over neighbouring frames and projected.

    Raises
    ------
    InputShapeError
        As :func:`normalized_statics`.
    """
    names = [s.name for s in layout.streams if s.name != TARGET_STREAM]
    norm = normalized_statics({n: normalization[n] for n in names}, statics, au_missing=au_missing)
    out: dict[str, np.ndarray] = {}
    for name, x in norm.items():
        ctx = (context or {}).get(name)
        if ctx is not None:
            x = ctx.apply(x)
        out[name] = windows_with_edges(x, layout.spec(name).windows, edges)
    return out


def model_input_streams(
    model: LipsModel, statics: Mapping[str, np.ndarray], *, au_missing: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """:func:`input_streams` with the model's layout, normalisation and edge rule: what conversion takes."""
    return input_streams(
        model.layout,
        model.normalization,
        statics,
        au_missing=au_missing,
        # a model-like object without these (a bare stand-in) prepares as the first models did
        edges=getattr(model, "preparation", LEGACY_PREPARATION).edges,
        context=getattr(model, "context", None),
    )


def lips_edge_frames(T: int, windows: Sequence[Window]) -> np.ndarray:
    """``(T,)`` bool: frames whose lips dynamic features reach beyond the utterance (left out of EM)."""
    reach = max(max(left, right) for left, right, _ in windows)
    edge = np.zeros(T, dtype=bool)
    edge[: min(reach, T)] = True
    edge[max(T - reach, 0) :] = True
    return edge


@dataclass
class PreparedUtterance:
    """One utterance as training, MCTE and the evaluation see it.

    Attributes
    ----------
    id
        The utterance id.
    inputs
        ``{input stream: (T, dim)}``: :func:`input_streams` with the AUs of frames without a face blanked.
    lips
        ``(T, K)`` eigenlips statics (the trajectory ``y`` of Eq. 11).
    lips_dynamic
        ``(T, K * n_windows)``: the lips with their dynamic features (``Y = W y``).
    valid
        ``(T,)`` bool: frames where the face was tracked (their lips are true; elsewhere AUs count as missing).
    em_frames
        ``(T,)`` bool: the frames EM is trained on (valid, and not an edge frame of the lips' windows).
    """

    id: str
    inputs: dict[str, np.ndarray]
    lips: np.ndarray
    lips_dynamic: np.ndarray
    valid: np.ndarray
    em_frames: np.ndarray

    def joint_frames(self, layout: JointLayout) -> np.ndarray:
        """The EM frames ``(n, D)`` in layout order."""
        return layout.stack({**self.inputs, TARGET_STREAM: self.lips_dynamic})[self.em_frames]


def prepare_aligned(
    uid: str,
    aligned: AlignedStreams,
    layout: JointLayout,
    normalization: Mapping[str, tuple[np.ndarray, np.ndarray]],
    preparation: Preparation,
    context: Mapping[str, SpeechContext] | None = None,
) -> PreparedUtterance:
    """:class:`PreparedUtterance` from an utterance's statics on the MFCC clock (training's own statistics)."""
    valid = np.asarray(aligned.face_valid, dtype=bool)
    inputs = input_streams(layout, normalization, aligned, au_missing=~valid, edges=preparation.edges, context=context)
    lips = np.asarray(aligned[TARGET_STREAM], dtype=np.float64)
    windows = layout.spec(TARGET_STREAM).windows
    lips_dyn = apply_windows(lips, windows)
    em = valid & ~lips_edge_frames(lips.shape[0], windows)
    return PreparedUtterance(uid, inputs, lips, lips_dyn, valid, em)


def utterance_streams(utt: UtteranceFeatures, model: LipsModel) -> AlignedStreams:
    """The statics of one utterance on the MFCC clock with the model's eigenlips and interpolation (and its lip-shape
    basis, where the model has the target and the features the shape: the ``"shape"`` stream)."""
    from avlips.corpus import aligned_streams

    target = getattr(model, "shape", None)
    basis = target.basis if target is not None and utt.lip_shape is not None else None
    return aligned_streams(utt, model.eigenlips, interpolation=model.preparation.interpolation, lip_shape=basis)


def prepare_utterance(utt: UtteranceFeatures, model: LipsModel) -> PreparedUtterance:
    """An utterance prepared with a trained model's basis, statistics and rules (held-out MCTE, evaluation)."""
    return prepare_aligned(
        utt.id, utterance_streams(utt, model), model.layout, model.normalization, model.preparation, model.context
    )
