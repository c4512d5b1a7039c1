"""Training a lips model from extracted features: eigenlips, the joint GMM (ML, EM), then MCTE (section IV).

Pipeline of :func:`train_model`:

1. The eigenlips basis (PCA, :class:`~avlips.features.eigenlips.Eigenlips`) is fitted on mouth crops of the
   training utterances (frames with a valid face; at most ``eigenlips_max_samples`` of them, drawn at random).
2. Every utterance's streams are put on the MFCC clock (:func:`avlips.corpus.aligned_streams`: AUs and eigenlips
   interpolated to 200 fps by the settings' interpolant, cubic by default, trimmed to the span of the video).
3. Inputs are prepared by the model layer's one path (:mod:`avlips.model.inputs`): the statics of each input stream
   (``mfcc``, ``au``) are normalised with the mean and standard deviation of the training frames (kept in the model,
   so conversion does exactly the same), AUs of frames without a face set to the normalised mean, and the dynamic
   features taken per utterance (the paper's Δ and ΔΔ, the edge frames repeated beyond the ends). The lips
   coefficients are not normalised (MLPG generates them in the eigenlips' own units).
4. Frames without a valid face, and the two edge frames whose lips Δ reaches beyond the utterance, are dropped, and
   the rest stacked into the joint ``[mfcc | au | lips]`` vectors.
5. :class:`~avlips.model.gmm.JointGMM` is fitted by EM (ML), then, unless ``criterion="ml"``, refined by MCTE
   (Eq. 11-15, :func:`avlips.model.mcte.train_mcte`) once per mode, each mode on its own MAP mixture sequence.
6. Where the features hold the lip shape, its PCA (:class:`~avlips.features.lip_shape.LipShapeBasis`) is fitted in
   step 1, its coefficients put on the clock in step 2, and after EM the GMM is extended by the shape stream (its
   M-step with the final responsibilities, :mod:`avlips.model.shape`); the neural converter gets its lip-shape head.

Everything is set by one typed :class:`TrainSettings`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from avlips.corpus import AlignedStreams, UtteranceFeatures, aligned_streams, common_config
from avlips.errors import InputShapeError, MediaError, TrainingError
from avlips.features.config import FeatureConfig
from avlips.features.eigenlips import Eigenlips
from avlips.features.lip_shape import N_SHAPE_POINTS, LipShapeBasis
from avlips.model.context import SpeechContext, context_offsets
from avlips.model.gmm import JointGMM
from avlips.model.gv import gv_statistics
from avlips.model.inputs import (
    LEGACY_PREPARATION,
    Preparation,
    PreparedUtterance,
    model_input_streams,
    normalized_statics,
    prepare_aligned,
    prepare_utterance,
    utterance_streams,
)
from avlips.model.io import CONVERTERS, TARGET_STREAM, LipsModel, TrainingInfo
from avlips.model.neural import NeuralConverter, NeuralSettings
from avlips.model.shape import SHAPE_STREAM, ShapeTarget
from avlips.modes import MODES, mode_of_streams, mode_streams
from avlips.pauses import fit_pause_level, speech_level
from avlips.progress import progress
from avlips.streams import (
    INPUT_STREAMS,
    STATIC_DELTA,
    STATIC_DELTA_DELTA2,
    STATIC_WINDOW,
    JointLayout,
    StreamSpec,
    Window,
    apply_windows,
    default_streams,
)
from avlips.timing import Laps

# The preparation of inputs lives in the model layer (avlips.model.inputs); these names stay importable from here.
__all__ = [
    "CRITERIA",
    "MCTESettings",
    "PreparedUtterance",
    "TrainSettings",
    "model_input_streams",
    "prepare_utterance",
    "train_model",
    "train_model_with_streams",
    "utterance_streams",
]

CRITERIA = ("ml", "mcte")
#: How the GMM's speech context is projected: a whitened PCA of the frames, or CCA against the lips statics and Δ.
CONTEXT_PROJECTIONS = ("pca", "cca")
#: The lips stream's windows by name.
LIPS_WINDOWS: dict[str, tuple[Window, ...]] = {"delta": STATIC_DELTA, "delta-delta": STATIC_DELTA_DELTA2}

#: Input standard deviations below this are treated as 1 (a constant stream carries no information to scale).
MIN_STD = 1e-8


@dataclass(frozen=True)
class MCTESettings:
    """Settings of the MCTE refinement (:func:`avlips.model.mcte.train_mcte`; see there for their meaning)."""

    epochs: int = 10
    learning_rate: float = 0.1
    precision_learning_rate: float | None = None
    decay_updates: int | None = None
    update: tuple[str, ...] = ("means", "precisions")
    patience: int = 2

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "update": list(self.update)}


@dataclass(frozen=True)
class TrainSettings:
    """Everything :func:`train_model` fits by, in one typed, checked object (recorded in the model file).

    Attributes
    ----------
    mixtures
        GMM components.
    criterion
        ``"mcte"`` (ML, then minimum converted trajectory error, the paper's best) or ``"ml"``.
    covariance_type
        ``"diag"`` (the paper's, Eq. 10) or ``"full"`` (Eq. 8-9).
    stream_weights
        ``{stream: weight}`` of the GMM's log-likelihood in training and, by default, at conversion.
    input_streams
        Input streams of the model (``("mfcc", "au")`` by default; ``("mfcc",)`` for a speech-only model).
    random_state
        Seed of everything random (eigenlips subsample and SVD, k-means, MCTE order).
    max_iter, tol, reg_covar
        EM settings (:class:`~avlips.model.gmm.JointGMM`).
    em_frame_step
        EM (and its k-means start) fits on every ``em_frame_step``-th training frame: at the 5 ms hop neighbouring
        frames are nearly equal (the MFCC windows overlap by 75 %, the lips and AUs are interpolated from 25 fps
        video), so every second frame carries nearly all of the information at half the cost. MCTE, the lip-shape
        stream and the neural converter use every frame. 1: every frame (the paper's recipe).
    eigenlips_max_samples
        Mouth crops the PCA is fitted on, at most.
    mcte
        The MCTE settings.
    mcte_modes
        Modes MCTE refines the lips parameters for, each on its own MAP sequence (kept per mode in the model);
        by default every mode the input streams allow.
    preparation
        How inputs are prepared (edge rule, interpolant of the video streams): :class:`avlips.model.inputs.Preparation`.
    context_ms, context_stride_ms, context_dims
        Speech context (:class:`avlips.model.context.SpeechContext`): the normalised MFCC frames within
        ``+-context_ms`` in steps of ``context_stride_ms``, projected by a whitened PCA onto ``context_dims``
        dimensions, replace the MFCC statics and their Δ/ΔΔ (the stacked frames carry the dynamics); 0 ms: the
        paper's one frame with Δ and ΔΔ. Streaming pays the right half of the context in look-ahead.
    context_projection
        How the speech context is projected: ``"pca"`` (a whitened PCA of the stacked frames) or ``"cca"`` (their
        canonical directions against the lips statics and Δ: what predicts the lips; :meth:`SpeechContext.fit`).
    gmm_experts
        Linear experts of the diagonal GMM (:mod:`avlips.model.experts`): each mixture's lips mean moved by its own
        ridge regression on the mode's inputs, fitted on the ML MAP sequence, with the residual variances; MCTE
        then refines the means and variances about them. The paper's Eq. 10 without (``False``, its recipe).
        Diagonal covariance only: a full-covariance GMM has its own conditional means (Eq. 8) and trains none.
    converter
        The model's default converter: ``"neural"`` (the default: the neural converter of :mod:`avlips.model.neural`,
        trained beside the GMM on the same basis and normalisation; the GMM stays in the model, one
        ``--converter gmm`` away) or ``"gmm"`` (the paper's joint GMM only).
    neural
        The neural converter's settings (:class:`avlips.model.neural.NeuralSettings`).
    lips_windows
        The lips' dynamic features: ``"delta"`` (the paper's static + Δ) or ``"delta-delta"`` (static + Δ + ΔΔ: the
        ΔΔ term of MLPG penalises the 2-frame zigzag that the central Δ window cannot see).
    shape_components
        PCA components of the lip-shape target (:mod:`avlips.model.shape`; 8 keep 99.5% of the variance of the
        lip-shape displacements on GRID's s1); 0 trains no lip-shape target. Features without a lip shape train
        none either.
    """

    mixtures: int = 32
    criterion: str = "mcte"
    covariance_type: str = "diag"
    stream_weights: Mapping[str, float] = field(default_factory=dict)
    input_streams: tuple[str, ...] = INPUT_STREAMS
    random_state: int = 0
    max_iter: int = 100
    tol: float = 1e-4
    reg_covar: float = 1e-3
    em_frame_step: int = 2
    eigenlips_max_samples: int = 6000
    mcte: MCTESettings = field(default_factory=MCTESettings)
    mcte_modes: tuple[str, ...] | None = None
    preparation: Preparation = field(default_factory=Preparation)
    lips_windows: str = "delta-delta"
    converter: str = "neural"
    neural: NeuralSettings = field(default_factory=NeuralSettings)
    context_ms: float = 0.0
    context_stride_ms: float = 40.0
    context_dims: int = 24
    context_projection: str = "pca"
    gmm_experts: bool = True
    #: The samples renderer's library (:mod:`avlips.samples`): at most this many training mouth crops, 0 for none,
    #: None for every crop with a face up to ``samples.DEFAULT_MAX_FRAMES`` (about 1.7 KB each: 44 MB for GRID s1).
    samples_max_frames: int | None = None
    shape_components: int = 8

    def __post_init__(self) -> None:
        if self.samples_max_frames is not None and not (
            isinstance(self.samples_max_frames, int) and self.samples_max_frames >= 0
        ):
            raise TrainingError(f"samples_max_frames must be None or an integer >= 0, got {self.samples_max_frames!r}")
        if not (isinstance(self.shape_components, int) and 0 <= self.shape_components <= 3 * N_SHAPE_POINTS):
            raise TrainingError(
                f"lip-shape components must be an integer 0 to {3 * N_SHAPE_POINTS}, got {self.shape_components!r}"
            )
        if not (0 <= self.context_ms <= 250 and 5 <= self.context_stride_ms <= 250 and 1 <= self.context_dims <= 128):
            raise TrainingError(
                f"speech context must be 0 to 250 ms in steps of 5 to 250 ms onto 1 to 128 dimensions, got "
                f"{self.context_ms} ms, {self.context_stride_ms} ms, {self.context_dims}"
            )
        if self.context_projection not in CONTEXT_PROJECTIONS:
            raise TrainingError(
                f"unknown context projection {self.context_projection!r}; use one of {CONTEXT_PROJECTIONS}"
            )
        if self.converter not in CONVERTERS:
            raise TrainingError(f"unknown converter {self.converter!r}; use one of {CONVERTERS}")
        if self.lips_windows not in LIPS_WINDOWS:
            raise TrainingError(f"unknown lips windows {self.lips_windows!r}; use one of {tuple(LIPS_WINDOWS)}")
        if self.criterion not in CRITERIA:
            raise TrainingError(f"unknown training criterion {self.criterion!r}; use one of {CRITERIA}")
        if not (isinstance(self.mixtures, int) and self.mixtures >= 1):
            raise TrainingError(f"mixtures must be a positive integer, got {self.mixtures!r}")
        if not (isinstance(self.random_state, int) and self.random_state >= 0):
            raise TrainingError(f"the seed must be an integer >= 0, got {self.random_state!r}")
        unknown = [s for s in self.input_streams if s not in INPUT_STREAMS]
        if unknown or not self.input_streams:
            raise TrainingError(
                f"input streams must be a non-empty subset of {INPUT_STREAMS}, got {tuple(self.input_streams)}"
            )
        if self.criterion == "mcte" and self.covariance_type != "diag":
            raise TrainingError("MCTE refines diagonal-covariance GMMs only (the paper's case); use criterion='ml'")
        names = (*self.input_streams, TARGET_STREAM)
        for name, w in self.stream_weights.items():
            if name not in names or not (np.isfinite(w) and w >= 0):
                raise TrainingError(f"bad stream weight {name}={w!r}: streams are {names}, weights finite and >= 0")
        for mode in self.mcte_modes or ():
            if mode not in MODES or not set(mode_streams(mode)) <= set(self.input_streams):
                raise TrainingError(f"MCTE mode {mode!r} needs input streams the model lacks ({self.input_streams})")
        if not (isinstance(self.em_frame_step, int) and 1 <= self.em_frame_step <= 100):
            raise TrainingError(f"em_frame_step must be an integer 1 to 100, got {self.em_frame_step!r}")
        if self.mcte.epochs < 0:
            raise TrainingError(f"MCTE epochs must be >= 0, got {self.mcte.epochs}")

    @classmethod
    def paper(cls, **changes: Any) -> TrainSettings:
        """The paper's own configuration: linear interpolation, zero beyond the edges, lips static + Δ, the GMM.

        ``changes`` override fields (e.g. ``mixtures``). The defaults differ from it where measurements on GRID
        said so (README, "Evaluation").
        """
        return cls(
            **{
                "preparation": LEGACY_PREPARATION,
                "lips_windows": "delta",
                "converter": "gmm",
                "em_frame_step": 1,
                "context_ms": 0.0,
                "gmm_experts": False,
                **changes,
            }
        )

    @property
    def modes(self) -> tuple[str, ...]:
        """The modes MCTE refines (``mcte_modes``, or every mode the input streams allow)."""
        if self.mcte_modes is not None:
            return tuple(self.mcte_modes)
        return tuple(m for m in MODES if set(mode_streams(m)) <= set(self.input_streams))

    def to_dict(self) -> dict[str, Any]:
        """The settings as JSON-able values."""
        return {
            "mixtures": self.mixtures,
            "criterion": self.criterion,
            "covariance_type": self.covariance_type,
            "stream_weights": dict(self.stream_weights),
            "input_streams": list(self.input_streams),
            "random_state": self.random_state,
            "max_iter": self.max_iter,
            "tol": self.tol,
            "reg_covar": self.reg_covar,
            "em_frame_step": self.em_frame_step,
            "eigenlips_max_samples": self.eigenlips_max_samples,
            "mcte": self.mcte.to_dict(),
            "mcte_modes": list(self.modes),
            "preparation": self.preparation.to_dict(),
            "lips_windows": self.lips_windows,
            "converter": self.converter,
            "neural": self.neural.to_dict() if self.converter == "neural" else None,
            "context_ms": self.context_ms,
            "context_stride_ms": self.context_stride_ms,
            "context_dims": self.context_dims,
            "context_projection": self.context_projection,
            "gmm_experts": self.gmm_experts and self.covariance_type == "diag",  # what is trained: diagonal only
            "samples_max_frames": self.samples_max_frames,
            "shape_components": self.shape_components,
        }


def _check_features(features: Sequence[UtteranceFeatures]) -> FeatureConfig:
    if len(features) == 0:
        raise TrainingError("no training utterances")
    return common_config(features, error=TrainingError)


def _eigenlips_crops(features: Sequence[UtteranceFeatures], max_samples: int, rng: np.random.Generator) -> np.ndarray:
    """At most ``max_samples`` mouth crops of valid-face frames, drawn at random over all utterances."""
    index = [(i, j) for i, utt in enumerate(features) for j in np.flatnonzero(np.asarray(utt.face_valid))]
    if not index:
        raise TrainingError("no frame of the training utterances has a tracked face; cannot fit the eigenlips")
    pick = np.sort(rng.choice(len(index), size=min(max_samples, len(index)), replace=False))
    return np.stack([features[index[k][0]].mouth[index[k][1]] for k in pick])


def _with_a_face(features: Sequence[UtteranceFeatures]) -> list[UtteranceFeatures]:
    """The recordings with a face in some frame: one that never shows it (every frame lost) has no lip shape to give,
    nor a neutral."""
    return [u for u in features if np.any(u.face_valid)]


def _lip_shape_basis(features: Sequence[UtteranceFeatures], n_components: int) -> LipShapeBasis | None:
    """The lip-shape PCA on every valid training frame, or None (none asked for, or features without the shape)."""
    if n_components == 0 or any(u.lip_shape is None or u.lip_neutral is None for u in features):
        return None
    seen = _with_a_face(features)
    if not seen:
        return None  # (the eigenlips have refused such features already)
    neutrals = [np.asarray(u.lip_neutral) for u in seen]
    displacements = np.concatenate(
        [np.asarray(u.lip_shape)[np.asarray(u.face_valid, dtype=bool)] - n for u, n in zip(seen, neutrals, strict=True)]
    )
    return LipShapeBasis(n_components).fit(displacements, np.mean(neutrals, axis=0))


def _shape_target(
    basis: LipShapeBasis,
    gmm: JointGMM,
    layout: JointLayout,
    prepared: Sequence[PreparedUtterance],
    aligned: Sequence[AlignedStreams],
    stream_weights: Mapping[str, float],
) -> ShapeTarget:
    """The GMM's shape stream: its M-step with the final E-step's responsibilities (:mod:`avlips.model.shape`)."""
    resp = [gmm.predict_proba(p.joint_frames(layout), layout.names, stream_weights or None) for p in prepared]
    statics = [np.asarray(a["shape"], dtype=np.float64) for a in aligned]
    return ShapeTarget.fit(basis, layout.spec(TARGET_STREAM).windows, statics, [p.em_frames for p in prepared], resp)


def _reference_face(features: Sequence[UtteranceFeatures]) -> np.ndarray | None:
    """The first frame of the first training video that can be read (the default avatar), or None."""
    from avlips.media import iter_video

    for utt in features[:3]:
        if not utt.source:
            continue
        frames = iter_video(utt.source)
        try:
            _, frame = next(frames)
            return np.ascontiguousarray(frame, dtype=np.uint8)
        except (MediaError, OSError, StopIteration):
            continue
        finally:
            close = getattr(frames, "close", None)  # a generator: close the container now, not at collection
            if close is not None:
                close()
    return None


def _normalization(aligned: Sequence[AlignedStreams], names: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Mean and std of each input stream's statics over the valid training frames."""
    out = {}
    for name in names:
        frames = np.concatenate([a[name][a.face_valid] for a in aligned])
        mean = frames.mean(axis=0)
        std = frames.std(axis=0)
        out[name] = (mean, np.where(std > MIN_STD, std, 1.0))
    return out


def _speech_context(
    aligned: Sequence[AlignedStreams],
    normalization: Mapping[str, tuple[np.ndarray, np.ndarray]],
    settings: TrainSettings,
    config: FeatureConfig,
    rng: np.random.Generator,
) -> dict[str, SpeechContext]:
    """The MFCC stream's speech context fitted on every training frame (none at ``context_ms=0``)."""
    if settings.context_ms <= 0 or "mfcc" not in settings.input_streams:
        return {}
    reach = int(round(settings.context_ms * config.frame_rate / 1000.0))
    stride = max(int(round(settings.context_stride_ms * config.frame_rate / 1000.0)), 1)
    mean, std = normalization["mfcc"]
    frames = [((a["mfcc"] - mean) / std) for a in aligned]
    offsets = [int(o) for o in context_offsets(reach, stride)]
    targets = None
    if settings.context_projection == "cca":  # what the speech should predict: the lips statics and their Δ
        targets = [_lips_and_delta(a[TARGET_STREAM], a.face_valid) for a in aligned]
    ctx = SpeechContext.fit(frames, offsets, settings.context_dims, rng=rng, targets=targets)
    return {"mfcc": ctx}


def _lips_and_delta(lips: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``[lips | central difference]`` per frame, NaN where the frame or a neighbour has no face (left out)."""
    y = np.asarray(lips, dtype=np.float64)
    padded = np.concatenate([y[:1], y, y[-1:]])
    out = np.concatenate([y, 0.5 * (padded[2:] - padded[:-2])], axis=1)
    ok = np.asarray(valid, dtype=bool)
    ok = ok & np.r_[ok[:1], ok[:-1]] & np.r_[ok[1:], ok[-1:]]
    out[~ok] = np.nan
    return out


def _layout(config: FeatureConfig, settings: TrainSettings, context: Mapping[str, SpeechContext]) -> JointLayout:
    """The joint layout: the paper's streams, the lips' windows of the settings, a projected MFCC with a context."""
    specs = {s.name: s for s in default_streams(n_mfcc=config.n_mfcc, n_lips=config.n_lips_components)}
    specs[TARGET_STREAM] = StreamSpec(TARGET_STREAM, config.n_lips_components, LIPS_WINDOWS[settings.lips_windows])
    if "mfcc" in context:  # the stacked frames carry the dynamics: statics only
        specs["mfcc"] = StreamSpec("mfcc", context["mfcc"].dim, (STATIC_WINDOW,))
    names = (*settings.input_streams, TARGET_STREAM)
    return JointLayout(tuple(specs[n] for n in (*INPUT_STREAMS, TARGET_STREAM) if n in names))


def train_model(
    features: Sequence[UtteranceFeatures],
    settings: TrainSettings | None = None,
    *,
    jobs: int = 1,
    quiet: bool = False,
    heldout: Sequence[UtteranceFeatures] = (),
    reference_face: bool = True,
    on_em: Callable[[int, float], None] | None = None,
    on_mcte: Callable[[str, int, float], None] | None = None,
) -> LipsModel:
    """Train a lips model on extracted features (see the module docstring for the steps).

    Parameters
    ----------
    features
        Training utterances (one feature configuration).
    settings
        What to fit and how (:class:`TrainSettings`; its defaults are the paper's method with MCTE per mode).
    jobs
        Threads for the preparation of utterances and the BLAS of EM and MCTE.
    quiet
        No progress bars.
    heldout
        Utterances for MCTE's early stopping (never used for anything else).
    reference_face
        Keep the first frame of the first training video in the model (the default avatar of animation).
    on_em, on_mcte
        Called after each EM iteration with ``(iteration, mean log-likelihood)`` and after each MCTE epoch with
        ``(mode, epoch, loss of Eq. 12)`` (epoch 0: the loss of the ML model).

    Returns
    -------
    LipsModel

    Raises
    ------
    TrainingError
        No utterances, mixed feature settings, no valid frames, fewer frames than mixtures.
    """
    model, _ = train_model_with_streams(
        features,
        settings,
        jobs=jobs,
        quiet=quiet,
        heldout=heldout,
        reference_face=reference_face,
        on_em=on_em,
        on_mcte=on_mcte,
    )
    return model


def train_model_with_streams(
    features: Sequence[UtteranceFeatures],
    settings: TrainSettings | None = None,
    *,
    jobs: int = 1,
    quiet: bool = False,
    heldout: Sequence[UtteranceFeatures] = (),
    reference_face: bool = True,
    on_em: Callable[[int, float], None] | None = None,
    on_mcte: Callable[[str, int, float], None] | None = None,
) -> tuple[LipsModel, list[AlignedStreams]]:
    """:func:`train_model`, and the training utterances' streams it put on the MFCC clock (in ``features`` order).

    They are what :func:`avlips.model.inputs.utterance_streams` gives for each utterance and the trained model (the
    same basis, lip-shape basis and interpolant), so a caller that needs them next (the evaluation's folds) need not
    align the utterances again. Same arguments, errors and model as :func:`train_model`.
    """
    settings = settings or TrainSettings()
    if jobs < 1:
        raise TrainingError(f"jobs must be at least 1, got {jobs}")
    config = _check_features(features)
    rng = np.random.default_rng(settings.random_state)
    stream_weights = dict(settings.stream_weights)
    from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]

    seconds: dict[str, float] = {}
    lap = Laps(seconds).lap

    with threadpool_limits(limits=jobs):
        eigen = Eigenlips(config.n_lips_components, random_state=settings.random_state)
        eigen.fit(_eigenlips_crops(features, settings.eigenlips_max_samples, rng))
        shape_basis = _lip_shape_basis(features, settings.shape_components)
        lap("eigenlips")

        def align(utt: UtteranceFeatures) -> AlignedStreams:
            return aligned_streams(utt, eigen, interpolation=settings.preparation.interpolation, lip_shape=shape_basis)

        with ThreadPoolExecutor(max_workers=jobs) as pool:
            aligned = list(
                progress(pool.map(align, features), total=len(features), desc="aligning", quiet=quiet, unit="utt")
            )
        names = [n for n in INPUT_STREAMS if n in settings.input_streams]
        if not any(a.face_valid.any() for a in aligned):
            raise TrainingError("no frame of the training utterances has a tracked face")
        normalization = _normalization(aligned, names)
        context = _speech_context(aligned, normalization, settings, config, rng)
        layout = _layout(config, settings, context)
        prepared = [
            prepare_aligned(u.id, a, layout, normalization, settings.preparation, context)
            for u, a in zip(features, aligned, strict=True)
        ]
        frames = np.concatenate([p.joint_frames(layout) for p in prepared])
        lap("prepare")

        gmm = JointGMM(
            settings.mixtures,
            layout=layout,
            covariance_type=settings.covariance_type,
            stream_weights=stream_weights or None,
            reg_covar=settings.reg_covar,
            max_iter=settings.max_iter,
            tol=settings.tol,
            random_state=settings.random_state,
            n_jobs=jobs,
        )
        bar = progress(range(settings.max_iter), desc="EM", quiet=quiet, unit="it")

        def em_step(it: int, ll: float) -> None:
            next(bar, None)
            if on_em is not None:
                on_em(it, ll)

        try:
            gmm.fit(frames[:: settings.em_frame_step], callback=em_step)
        except (TrainingError, InputShapeError) as exc:
            raise TrainingError(
                f"training the GMM on {len(frames)} frames of {len(features)} utterances: {exc}"
            ) from exc
        finally:
            close = getattr(bar, "close", None)
            if close is not None:
                close()
        lap("em")

        eigen_arrays = eigen.to_arrays()
        model = LipsModel(
            feature_config=config,
            layout=layout,
            normalization=normalization,
            eigenlips_arrays=eigen_arrays,
            gmm=gmm,
            stream_weights={k: float(v) for k, v in stream_weights.items()},
            preparation=settings.preparation,
            context=context,
            training=TrainingInfo(
                criterion=settings.criterion,
                mixtures=settings.mixtures,
                ml_log_likelihood=list(gmm.log_likelihood_history_),
                n_utterances=len(features),
                n_frames=int(frames.shape[0]),
                settings={
                    **settings.to_dict(),
                    "eigenlips_samples": int(
                        min(settings.eigenlips_max_samples, sum(int(np.sum(u.face_valid)) for u in features))
                    ),
                    "eigenlips_explained_variance_ratio": float(np.sum(eigen_arrays["explained_variance_ratio"])),
                    "em_iterations": int(gmm.n_iter_),
                    "em_frames": int(frames[:: settings.em_frame_step].shape[0]),
                    "em_converged": bool(gmm.converged_),
                    "seconds": seconds,
                    # what was actually fitted on, so an evaluation can check that no test utterance leaked in
                    "utterance_ids": [u.id for u in features],
                },
            ),
        )
        del frames
        if shape_basis is not None:
            model.shape = _shape_target(shape_basis, gmm, layout, prepared, aligned, stream_weights)
            seen = _with_a_face(features)  # (all hold a lip shape: shape_basis is fitted)
            model.shape.fit_calibration(
                [np.asarray(u.lip_shape)[np.asarray(u.face_valid, dtype=bool)] for u in seen],
                [np.asarray(u.lip_neutral) for u in seen],
            )
            c0 = [np.asarray(u.mfcc)[:, 0] for u in features]
            model.shape.pause_level = fit_pause_level(c0)
            model.shape.speech_level = speech_level(c0, model.shape.pause_level)
            lap("shape")
        if settings.gmm_experts and settings.covariance_type == "diag":
            shape_statics = [a["shape"] for a in aligned] if model.shape is not None else None
            fit_mode_experts(model, prepared, settings.modes, shape_statics=shape_statics)
            lap("experts")
        if settings.criterion == "mcte":
            held = [prepare_utterance(u, model) for u in heldout]
            refine_by_mode(model, prepared, held, settings, quiet=quiet, on_mcte=on_mcte)
            lap("mcte")
        if settings.converter == "neural":
            # the seed of everything random seeds the networks too
            neural = dataclasses.replace(settings.neural, random_state=settings.random_state)
            model.neural = fit_neural(model, aligned, neural, quiet=quiet)
            model.converter = "neural"
            lap("neural")
            model.training.settings["neural_fit"] = model.neural.fit_info
    if reference_face:
        model.reference_face = _reference_face(features)
    # Global variance of the true lips trajectories (Toda et al. 2007), for the optional GV correction.
    lips = [p.lips for p in prepared if len(p.lips) >= 2]
    if lips:
        model.gv, model.gv_variance = gv_statistics(lips)
    if settings.samples_max_frames != 0:  # the samples renderer's real mouth crops, in the model's basis
        from avlips.samples import build_library

        library_notes: list[str] = []  # render crops of mixed scales: the smallest common one, said once
        model.samples = build_library(
            features, eigen, max_frames=settings.samples_max_frames, random_state=settings.random_state,
            notes=library_notes,
        )  # fmt: skip
        if not quiet:
            from avlips.progress import message

            for note in library_notes:
                message(f"avlips: note: {note}", level="note")
        lap("samples")
    model.validate("trained model")
    return model, aligned


def fit_neural(
    model: LipsModel, aligned: Sequence[AlignedStreams], settings: NeuralSettings, *, quiet: bool = True
) -> NeuralConverter:
    """The neural converter of every mode the model's inputs allow, on the model's basis and normalisation."""
    utts = []
    for a in aligned:
        valid = np.asarray(a.face_valid, dtype=bool)
        norm = normalized_statics(model.normalization, a, au_missing=~valid)
        utt = {**norm, TARGET_STREAM: np.asarray(a[TARGET_STREAM], dtype=np.float64), "valid": valid}
        if model.shape is not None and SHAPE_STREAM in a:
            utt[SHAPE_STREAM] = np.asarray(a[SHAPE_STREAM], dtype=np.float64)
        utts.append(utt)
    modes = [m for m in MODES if set(mode_streams(m)) <= set(model.input_streams)]
    try:
        return NeuralConverter(model.raw_layout(), settings).fit(utts, modes=modes)
    except InputShapeError as exc:
        raise TrainingError(f"training the neural converter: {exc}") from exc


def fit_mode_experts(
    model: LipsModel,
    train: Sequence[PreparedUtterance],
    modes: Sequence[str],
    *,
    shape_statics: Sequence[np.ndarray] | None = None,
) -> None:
    """Each mode's linear experts (:mod:`avlips.model.experts`) on its ML MAP sequence over the EM frames, in place.

    The mode's lips variances become the residual variances about the experts' means (:attr:`LipsModel.mode_lips`,
    every mode's: :attr:`LipsModel.gmm` stays the density EM fitted), which MCTE then refines. With
    ``shape_statics`` (per training utterance, the lip-shape PCA coefficients on its clock) the lip-shape target's
    experts too, on the same inputs and sequences (:attr:`avlips.model.shape.ShapeTarget.experts`; its variances
    stay the mixtures', as MCTE leaves the shape's).
    """
    from avlips.model.convert import Converter
    from avlips.model.experts import LinearExperts, fit_experts

    base = model.gmm
    cols = model.layout.indices((TARGET_STREAM,))
    target = model.shape if shape_statics is not None else None
    shape_dyn = (
        [apply_windows(np.asarray(s, dtype=np.float64), target.windows) for s in shape_statics]
        if target is not None and shape_statics is not None
        else None
    )
    fitted = {}
    for mode in modes:
        conv = Converter(base, mode, stream_weights=model.stream_weights or None, experts={})
        prepared = [conv._inputs(p.inputs, None if mode == "speech" else ~p.valid) for p in train]  # once
        seqs = conv._sequences(prepared)
        xs = [conv._stack(frames, conv.streams, slice(None)) for frames, _, _ in prepared]
        valid = [p.em_frames for p in train]
        ys, means, variances = [p.lips_dynamic for p in train], base.means_[:, cols], base.covariances_[:, cols]
        if target is not None and shape_dyn is not None:  # one fit for both: each mixture's inputs solved once
            ys = [np.hstack([y, s]) for y, s in zip(ys, shape_dyn, strict=True)]
            means, variances = np.hstack([means, target.means]), np.hstack([variances, target.variances])
        experts, resid = fit_experts(xs, ys, seqs, means, variances, valid=valid)
        dy = len(cols)
        lips = LinearExperts(
            np.ascontiguousarray(experts.weight[:, :, :dy]), np.ascontiguousarray(experts.bias[:, :dy])
        )
        fitted[mode] = (lips, np.ascontiguousarray(resid[:, :dy]))
        if target is not None and shape_dyn is not None:
            target.experts[mode] = LinearExperts(experts.weight[:, :, dy:].copy(), experts.bias[:, dy:].copy())
    for mode, (experts, resid) in fitted.items():  # every mode's, the full one's too: the GMM stays EM's density
        model.experts[mode] = experts
        model.mode_lips[mode] = (np.array(base.means_[:, cols], dtype=np.float64), resid)


def refine_by_mode(
    model: LipsModel,
    train: Sequence[PreparedUtterance],
    held: Sequence[PreparedUtterance],
    settings: TrainSettings,
    *,
    quiet: bool = True,
    on_mcte: Callable[[str, int, float], None] | None = None,
) -> None:
    """MCTE refinement of the lips means and precisions (Eq. 11-15), once per mode, on the model in place.

    MCTE holds the MAP mixture sequence (Eq. 4) fixed, and that sequence comes from the mode's inputs, so each mode
    gets its own refined lips parameters (:attr:`LipsModel.mode_lips`); :attr:`LipsModel.gmm` keeps those of the
    mode reading every input stream (the paper's speech+au), so a reader that knows nothing of modes gets the
    paper's model. All start from the same ML model.
    """
    from avlips.model.mcte import train_mcte

    full_mode = mode_of_streams(model.input_streams)
    options = dataclasses.asdict(settings.mcte)
    cols = model.layout.indices((TARGET_STREAM,))
    record: dict[str, Any] = {}
    starts = {mode: model.gmm_for(mode) for mode in settings.modes}  # ML (with experts: residual variances)
    refined_experts: dict[str, Any] = {}
    for mode in settings.modes:
        callback = None if on_mcte is None else (lambda ep, loss, m=mode: on_mcte(m, ep, loss))
        result = train_mcte(
            starts[mode],
            list(train),
            experts=model.experts,
            mode=mode,
            heldout=list(held) or None,
            stream_weights=model.stream_weights or None,
            random_state=settings.random_state,
            callback=callback,
            quiet=quiet,
            **options,
        )
        refined = result.gmm
        if result.experts is not None:  # every mode's MCTE ran with the ML experts; the refined ones serve after
            refined_experts[mode] = result.experts
        if mode == full_mode:
            model.training.mcte_loss = [float(v) for v in result.loss_history]
            model.training.mcte_heldout_loss = [float(v) for v in result.heldout_loss_history]
        if mode == full_mode and mode not in model.mode_lips:  # (with experts every mode has its own)
            model.gmm = refined
        else:
            model.mode_lips[mode] = (
                np.array(refined.means_[:, cols], dtype=np.float64),
                np.array(refined.covariances_[:, cols], dtype=np.float64),
            )
        record[mode] = {
            "best_epoch": int(result.best_epoch),
            "loss": [float(v) for v in result.loss_history],
            "heldout_loss": [float(v) for v in result.heldout_loss_history],
        }
    model.experts.update(refined_experts)
    model.training.settings["mcte_by_mode"] = record
