"""The model file: one ``.npz`` holding everything conversion needs, and nothing that needs a pickle.

A file of format ``"avlips-model"``, version 1 (written through :mod:`avlips.fileio`, atomically) holds

- arrays ``gmm.weights``, ``gmm.means``, ``gmm.covariances``, ``gmm.stream_weights``, ``gmm.log_likelihood_history``
  (see :meth:`avlips.model.gmm.JointGMM.to_arrays`);
- ``norm.<stream>.mean`` and ``norm.<stream>.std``: the input normalisation of each input stream's statics, computed
  on the training data only;
- ``eigenlips.<key>``: the eigenlips basis, as :meth:`avlips.features.eigenlips.Eigenlips.to_arrays` gives it;
- optionally ``reference_face``: one RGB frame of the training speaker, and ``gv``: the lips' global variance;
- optionally ``mode.<mode>.lips_means`` / ``lips_covariances``: the lips columns refined by MCTE for each mode;
- optionally ``samples_*``: the sample library of the samples renderer (:mod:`avlips.samples`, JPEG mouth crops);
- JSON metadata: the format and version, the feature settings, the layout (streams, dimensions, windows), the GMM's
  settings, the conversion stream weights and the training record (criterion, mixtures, ML log-likelihood and MCTE
  loss histories, software version, date), the input preparation (edge rule, interpolant) and the modes with
  their own lips parameters.

Loading checks every array (presence, shape, dtype, finiteness, positive variances and standard deviations, weights
summing to 1) against the layout and the feature settings, and raises :class:`~avlips.errors.ModelFormatError`
naming the file for anything truncated, corrupted, foreign or inconsistent.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from avlips import __version__
from avlips.errors import AvlipsError, FeatureError, ModelFormatError
from avlips.features.config import FeatureConfig
from avlips.fileio import load_npz, save_npz
from avlips.model.context import SpeechContext
from avlips.model.experts import LinearExperts
from avlips.model.gmm import JointGMM
from avlips.model.gv import GV_METHODS
from avlips.model.inputs import LEGACY_PREPARATION, Preparation
from avlips.model.neural import NeuralConverter, NeuralSettings
from avlips.model.shape import ShapeTarget
from avlips.modes import MODE_STREAMS, MODES, check_mode
from avlips.streams import JointLayout, StreamSpec, check_windows

if TYPE_CHECKING:
    from avlips.features.eigenlips import Eigenlips
    from avlips.samples import SampleLibrary

FORMAT = "avlips-model"
VERSION = 1
TARGET_STREAM = "lips"
#: The converters a model may hold: the paper's joint GMM and the neural converter.
CONVERTERS = ("gmm", "neural")
_GMM_KEYS = ("weights", "means", "covariances", "stream_weights", "log_likelihood_history")
#: The most bytes a model file's arrays may hold once loaded, checked on the archive's directory and the arrays'
#: headers before anything is read. A model of the paper's size holds about 2 MB (the eigenlips basis, the GMM and a
#: reference frame); 256 MiB leaves room for thousands of full-covariance mixtures and a 4K reference face.
MAX_MODEL_BYTES = 256 * 2**20
#: The widest static stream a layout may declare (the settings allow at most 128 MFCC and 1024 eigenlips).
MAX_STATIC_DIM = 1024
#: No input stream's mean or spread exceeds the largest value a feature file may hold (MFCC, avlips.corpus.MAX_MFCC).
MAX_FEATURE_VALUE = 1e4
#: The most streams a layout may name (the paper's has 3).
MAX_STREAMS = 16


@dataclass
class TrainingInfo:
    """How a model was trained: kept in the model file for the record and for reports.

    Attributes
    ----------
    criterion
        ``"ml"`` (EM only) or ``"mcte"`` (EM, then minimum converted trajectory error, Eq. 11-15).
    mixtures
        Number of GMM components.
    ml_log_likelihood
        Mean log-likelihood per frame after each EM iteration.
    mcte_loss
        Trajectory loss of Eq. 12 after each MCTE epoch (empty for ``"ml"``).
    mcte_heldout_loss
        The same on held-out utterances, where there were any.
    n_utterances, n_frames
        Training data size (frames on the MFCC clock).
    software_version, date
        avlips version and UTC time (ISO 8601) of training.
    settings
        Any further JSON-able training settings (seed, stream weights used in training, MCTE step size...).
    """

    criterion: str = "ml"
    mixtures: int = 0
    ml_log_likelihood: list[float] = field(default_factory=list)
    mcte_loss: list[float] = field(default_factory=list)
    mcte_heldout_loss: list[float] = field(default_factory=list)
    n_utterances: int = 0
    n_frames: int = 0
    software_version: str = __version__
    date: str = field(default_factory=lambda: datetime.now(UTC).isoformat(timespec="seconds"))
    settings: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Any, *, source: str) -> TrainingInfo:
        if not isinstance(data, dict):
            raise ModelFormatError(f"{source}: training record is not an object")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ModelFormatError(f"{source}: unknown training record fields {sorted(unknown)}")
        try:
            info = cls(**data)
            info.criterion = str(info.criterion)
            info.mixtures = int(info.mixtures)
            info.n_utterances, info.n_frames = int(info.n_utterances), int(info.n_frames)
            info.ml_log_likelihood = [float(v) for v in info.ml_log_likelihood]
            info.mcte_loss = [float(v) for v in info.mcte_loss]
            info.mcte_heldout_loss = [float(v) for v in info.mcte_heldout_loss]
            info.software_version, info.date = str(info.software_version), str(info.date)
            if not isinstance(info.settings, dict):
                raise TypeError("settings must be an object")
        except (TypeError, ValueError) as exc:
            raise ModelFormatError(f"{source}: malformed training record: {exc}") from exc
        if info.criterion not in ("ml", "mcte"):
            raise ModelFormatError(f"{source}: unknown training criterion {info.criterion!r}")
        return info


def layout_to_dict(layout: JointLayout) -> list[dict[str, Any]]:
    """The layout as JSON: streams in order, each with its static dimension and windows ``[left, right, coefs]``."""
    return [
        {
            "name": s.name,
            "static_dim": s.static_dim,
            "windows": [[int(lf), int(rt), [float(c) for c in np.asarray(co)]] for lf, rt, co in s.windows],
        }
        for s in layout.streams
    ]


def layout_from_dict(data: Any, *, source: str) -> JointLayout:
    """Inverse of :func:`layout_to_dict`; raises :class:`ModelFormatError` naming ``source``."""
    try:
        streams = []
        for item in data:
            name = str(item["name"])
            windows = check_windows(item["windows"], what=f"stream {name!r}")
            spec = StreamSpec(name, int(item["static_dim"]), windows)
            if not 1 <= spec.static_dim <= MAX_STATIC_DIM:
                raise ValueError(f"stream {spec.name!r} has {spec.static_dim} dimensions (1 to {MAX_STATIC_DIM})")
            streams.append(spec)
    except (TypeError, ValueError, KeyError) as exc:
        raise ModelFormatError(f"{source}: malformed stream layout: {exc}") from exc
    names = [s.name for s in streams]
    if len(names) > MAX_STREAMS:
        raise ModelFormatError(f"{source}: the layout names {len(names)} streams; at most {MAX_STREAMS} are supported")
    if len(set(names)) != len(names) or TARGET_STREAM not in names or len(names) < 2:
        raise ModelFormatError(f"{source}: the layout must name distinct streams including {TARGET_STREAM!r}: {names}")
    return JointLayout(tuple(streams))


@dataclass
class LipsModel:
    """Everything conversion needs, in one object and one file.

    Attributes
    ----------
    feature_config
        The feature settings of training; conversion must extract exactly these.
    layout
        The joint frame layout (streams, dimensions, windows) of the GMM.
    normalization
        ``{input stream: (mean, std)}`` of that stream's statics, ``(static_dim,)`` each, from the training data;
        inputs are ``(x - mean) / std`` before their dynamic features are taken.
    eigenlips_arrays
        The eigenlips basis as arrays (:meth:`Eigenlips.to_arrays`); :attr:`eigenlips` is the rebuilt basis.
    gmm
        The joint GMM (after MCTE, when trained so).
    stream_weights
        Default stream weights of the posteriors at conversion (``{stream: weight}``).
    training
        The training record.
    reference_face
        Optionally, one ``(H, W, 3)`` uint8 RGB frame of the training speaker (the default avatar of animation).
    gv
        Optionally, the training global variance of the lips statics ``(K,)``: the mean over training utterances of
        each coefficient's variance over the utterance (for the optional GV correction at conversion).
    gv_variance
        Optionally, the variance over training utterances of that per-utterance variance ``(K,)``: the GV model of
        GV-based MLPG (:mod:`avlips.model.gv`); files written before it was kept have none.
    preparation
        How inputs are prepared (:class:`avlips.model.inputs.Preparation`: edge rule, interpolant); files written
        before it was recorded load with :data:`~avlips.model.inputs.LEGACY_PREPARATION`.
    mode_lips
        ``{mode: (means (M, Dy), covariances (M, Dy))}``: the lips columns of the GMM refined by MCTE on that mode's
        own MAP mixture sequence (MCTE fixes the sequence, which depends on the mode's inputs), so each mode
        converts with its own; a mode not listed uses :attr:`gmm`'s.
    context
        ``{input stream: SpeechContext}``: streams read over neighbouring frames, stacked and projected
        (:class:`avlips.model.context.SpeechContext`); the layout's stream is the projection.
    neural
        Optionally, the neural converter (:class:`avlips.model.neural.NeuralConverter`) trained on the same basis
        and normalisation.
    converter
        The converter of this model by default: ``"gmm"`` (the paper's) or ``"neural"`` (needs :attr:`neural`).
    gv_default
        The GV correction of this model's conversions when none is asked for (:data:`avlips.model.gv.GV_METHODS`;
        ``avlips train --gv``): ``"off"`` unless chosen at training.
    shape
        Optionally, the lip-shape target (:class:`avlips.model.shape.ShapeTarget`: its PCA basis and the GMM's shape
        stream); the neural converter then has its lip-shape head too. Models trained on features without the lip
        shape have none.
    """

    feature_config: FeatureConfig
    layout: JointLayout
    normalization: dict[str, tuple[np.ndarray, np.ndarray]]
    eigenlips_arrays: dict[str, np.ndarray]
    gmm: JointGMM
    stream_weights: dict[str, float] = field(default_factory=dict)
    training: TrainingInfo = field(default_factory=TrainingInfo)
    reference_face: np.ndarray | None = None
    gv: np.ndarray | None = None
    gv_variance: np.ndarray | None = None
    preparation: Preparation = field(default_factory=Preparation)
    mode_lips: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    context: dict[str, SpeechContext] = field(default_factory=dict)
    neural: NeuralConverter | None = None
    converter: str = "gmm"
    gv_default: str = "off"
    shape: ShapeTarget | None = None
    #: ``{mode: LinearExperts}`` (:mod:`avlips.model.experts`): the GMM's lips means moved per frame by each mixture's
    #: regression on the mode's inputs; none: the paper's Eq. 10. Old files have none.
    experts: dict[str, LinearExperts] = field(default_factory=dict)
    #: Optionally, the sample library of the samples renderer (:mod:`avlips.samples`: training mouth crops, JPEG).
    samples: SampleLibrary | None = None

    def raw_layout(self) -> JointLayout:
        """The layout with every input stream at its raw static width (what the neural converter reads)."""
        if not self.context:
            return self.layout
        streams = []
        for spec in self.layout.streams:
            if spec.name in self.context:
                spec = StreamSpec(spec.name, self.context[spec.name].input_dim, spec.windows)
            streams.append(spec)
        return JointLayout(tuple(streams))

    def gmm_for(self, mode: str) -> JointGMM:
        """The GMM that converts in ``mode``: :attr:`gmm` with the mode's MCTE-refined lips columns, if any."""
        if mode not in self.mode_lips:
            return self.gmm
        means, covs = self.mode_lips[mode]
        out = copy.copy(self.gmm)
        cols = self.layout.indices((TARGET_STREAM,))
        out.means_ = np.array(self.gmm.means_, dtype=np.float64)
        out.covariances_ = np.array(self.gmm.covariances_, dtype=np.float64)
        out.means_[:, cols] = means
        out.covariances_[:, cols] = covs
        return out

    def experts_shape(self, mode: str) -> tuple[int, int, int] | None:
        """``(M, Dx, Dy)`` of a mode's linear experts: its input streams' width with their dynamics, the lips'."""
        streams = [n for n in self.layout.names if n in MODE_STREAMS.get(mode, ())]
        if not streams or any(n not in self.layout.names for n in MODE_STREAMS.get(mode, ())):
            return None
        dx = sum(self.layout.spec(n).dim for n in streams)
        return (self.gmm.n_components, dx, self.layout.spec(TARGET_STREAM).dim)

    @property
    def config(self) -> FeatureConfig:
        """The feature settings (an alias of :attr:`feature_config`)."""
        return self.feature_config

    @property
    def input_streams(self) -> tuple[str, ...]:
        """The layout's streams other than the target (``lips``), in layout order."""
        return tuple(n for n in self.layout.names if n != TARGET_STREAM)

    def normalize(self, stream: str, statics: np.ndarray) -> np.ndarray:
        """``(x - mean) / std`` of a ``(T, static_dim)`` input stream with the training statistics."""
        mean, std = self.normalization[stream]
        return (np.asarray(statics, dtype=np.float64) - mean) / std

    @functools.cached_property
    def eigenlips(self) -> Eigenlips:
        """The :class:`~avlips.features.eigenlips.Eigenlips` basis rebuilt from :attr:`eigenlips_arrays`."""
        from avlips.features.eigenlips import Eigenlips

        return Eigenlips.from_arrays(self.eigenlips_arrays, source="model eigenlips")

    # ------------------------------------------------------------------------------------------------ checks
    def validate(self, source: str = "model") -> None:
        """Check that the parts fit together; raise :class:`ModelFormatError` naming ``source`` if not."""
        cfg, layout = self.feature_config, self.layout
        names = layout.names
        from avlips.features.audio import check_analysis

        try:  # settings within their ranges that still cannot analyse audio (a hop longer than the window)
            check_analysis(cfg)
        except FeatureError as exc:
            raise ModelFormatError(f"{source}: its feature settings cannot be used: {exc}") from exc
        crop = self.eigenlips_arrays.get("crop_shape")
        crop_want = (cfg.mouth_height, cfg.mouth_width, 3)
        if crop is not None and tuple(int(v) for v in np.asarray(crop).ravel()) != crop_want:
            raise ModelFormatError(
                f"{source}: the eigenlips are of {tuple(int(v) for v in np.asarray(crop).ravel())} crops but the "
                f"feature settings say {crop_want}"
            )
        if TARGET_STREAM not in names:
            raise ModelFormatError(f"{source}: the layout has no {TARGET_STREAM!r} stream")
        expected = {"mfcc": cfg.n_mfcc, TARGET_STREAM: cfg.n_lips_components}
        for name, dim in expected.items():
            # a stream read through a speech context has its raw width before the projection
            actual = self.context[name].input_dim if name in self.context else None
            if name in names and (actual if actual is not None else layout.spec(name).static_dim) != dim:
                raise ModelFormatError(
                    f"{source}: stream {name!r} has {layout.spec(name).static_dim} statics, feature settings say {dim}"
                )
        if set(self.normalization) != set(self.input_streams):
            raise ModelFormatError(
                f"{source}: normalisation covers {sorted(self.normalization)}, inputs are {list(self.input_streams)}"
            )
        for name, (mean, std) in self.normalization.items():
            dim = self.context[name].input_dim if name in self.context else layout.spec(name).static_dim
            for what, a in (("mean", mean), ("std", std)):
                a = np.asarray(a)
                if a.shape != (dim,) or a.dtype != np.float64 or not np.all(np.isfinite(a)):
                    raise ModelFormatError(
                        f"{source}: normalisation {what} of {name!r} must be ({dim},) finite float64, "
                        f"got {a.shape} {a.dtype}"
                    )
            if np.any(np.asarray(std) <= 0):
                raise ModelFormatError(f"{source}: normalisation std of {name!r} must be positive")
            # the streams' own values are bounded (avlips.corpus: MFCC 1e4, AUs 10): no training gives more
            top = max(float(np.max(np.abs(mean))), float(np.max(std)))
            if top > MAX_FEATURE_VALUE:
                raise ModelFormatError(
                    f"{source}: normalisation of {name!r} holds {top:.3g}, beyond any feature's (at most "
                    f"{MAX_FEATURE_VALUE:g})"
                )
        if not self.eigenlips_arrays:
            raise ModelFormatError(f"{source}: no eigenlips basis")
        for key, a in self.eigenlips_arrays.items():
            a = np.asarray(a)
            if a.dtype.kind not in "fiu" or not np.all(np.isfinite(a)):
                raise ModelFormatError(f"{source}: eigenlips array {key!r} must be finite numbers, got {a.dtype}")
        comps = self.eigenlips_arrays.get("components")
        if comps is not None and np.asarray(comps).shape[0] != layout.spec(TARGET_STREAM).static_dim:
            raise ModelFormatError(
                f"{source}: the eigenlips basis has {np.asarray(comps).shape[0]} components, the lips stream "
                f"{layout.spec(TARGET_STREAM).static_dim}"
            )
        face = self.reference_face
        if face is not None:
            face = np.asarray(face)
            if face.dtype != np.uint8 or face.ndim != 3 or face.shape[2] != 3 or min(face.shape) < 1:
                raise ModelFormatError(f"{source}: reference face must be an (H, W, 3) uint8 image, got {face.shape}")
        if self.gv is not None:
            gv = np.asarray(self.gv)
            k = layout.spec(TARGET_STREAM).static_dim
            if gv.shape != (k,) or gv.dtype != np.float64 or not np.all(np.isfinite(gv)) or np.any(gv < 0):
                raise ModelFormatError(f"{source}: global variance must be ({k},) finite, >= 0, got {gv.shape}")
        if self.gv_variance is not None:
            gvv = np.asarray(self.gv_variance)
            k = layout.spec(TARGET_STREAM).static_dim
            if self.gv is None or gvv.shape != (k,) or gvv.dtype != np.float64 or not np.all(np.isfinite(gvv)):
                raise ModelFormatError(f"{source}: the GV's variance must be ({k},) finite, beside a GV")
            if np.any(gvv <= 0):
                raise ModelFormatError(f"{source}: the GV's variance must be positive")
        if layout_to_dict(self.gmm.layout) != layout_to_dict(layout):
            raise ModelFormatError(f"{source}: the GMM's layout differs from the model's")
        if self.mode_lips and self.gmm.covariance_type != "diag":
            raise ModelFormatError(f"{source}: per-mode lips parameters need a diagonal-covariance GMM")
        for name, ctx in self.context.items():
            if name not in self.input_streams or layout.spec(name).static_dim != ctx.dim:
                raise ModelFormatError(f"{source}: the {name!r} context does not fit the layout")
            if np.asarray(self.normalization[name][0]).shape != (ctx.input_dim,):
                raise ModelFormatError(f"{source}: the {name!r} context does not fit its normalisation")
        if self.gv_default not in GV_METHODS:
            raise ModelFormatError(
                f"{source}: unknown default GV correction {self.gv_default!r}; use one of {GV_METHODS}"
            )
        if self.gv_default != "off" and (self.gv is None or (self.gv_default == "mlpg" and self.gv_variance is None)):
            raise ModelFormatError(f"{source}: the default GV correction {self.gv_default!r} needs the training GV")
        if self.converter not in CONVERTERS:
            raise ModelFormatError(f"{source}: unknown converter {self.converter!r}; use one of {CONVERTERS}")
        if self.converter == "neural" and self.neural is None:
            raise ModelFormatError(f"{source}: the default converter is neural but the model holds no neural one")
        if self.neural is not None and self.neural.n_lips != layout.spec(TARGET_STREAM).static_dim:
            raise ModelFormatError(f"{source}: the neural converter's lips do not fit the layout")
        k_shape = self.shape.n_components if self.shape is not None else 0
        if self.neural is not None and self.neural.n_shape != k_shape:
            raise ModelFormatError(
                f"{source}: the neural converter's lip-shape head has {self.neural.n_shape} components, the model's "
                f"lip-shape target {k_shape}"
            )
        if self.shape is not None and self.shape.means.shape[0] != self.gmm.n_components:
            raise ModelFormatError(f"{source}: the lip-shape target has {self.shape.means.shape[0]} mixtures")
        if self.samples is not None:  # the sample library (avlips.samples) checks its own arrays
            self.samples.validate(source, n_components=layout.spec(TARGET_STREAM).static_dim)
        lips_shape = (self.gmm.n_components, layout.spec(TARGET_STREAM).dim)
        for mode, (means, covs) in self.mode_lips.items():
            check_mode(mode)
            means, covs = np.asarray(means), np.asarray(covs)
            if (
                means.shape != lips_shape
                or covs.shape != lips_shape
                or means.dtype != np.float64
                or covs.dtype != np.float64
            ):
                raise ModelFormatError(f"{source}: lips parameters of mode {mode!r} must be {lips_shape} float64")
            if not (np.all(np.isfinite(means)) and np.all(np.isfinite(covs)) and np.all(covs > 0)):
                raise ModelFormatError(f"{source}: lips parameters of mode {mode!r} must be finite, variances > 0")
        if self.experts and self.gmm.covariance_type != "diag":
            raise ModelFormatError(f"{source}: linear experts need a diagonal-covariance GMM")
        for mode, experts in self.experts.items():
            check_mode(mode)
            _check_experts(experts, self.experts_shape(mode), f"{source}: the linear experts of mode {mode!r}")
        for mode, experts in (self.shape.experts if self.shape is not None else {}).items():
            want = self.experts_shape(mode)
            if want is None or mode not in self.experts:
                raise ModelFormatError(f"{source}: lip-shape experts of mode {mode!r}, whose lips have none")
            assert self.shape is not None
            want = (want[0], want[1], self.shape.means.shape[1])
            _check_experts(experts, want, f"{source}: the lip-shape experts of mode {mode!r}")
        for name, w in self.stream_weights.items():
            if name not in names or not (np.isfinite(w) and w >= 0):
                raise ModelFormatError(f"{source}: bad stream weight {name!r}: {w!r}")

    # ------------------------------------------------------------------------------------------------- files
    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the model atomically to ``path`` (``.npz``, no pickles)."""
        self.validate(str(path))
        arrays: dict[str, np.ndarray] = {f"gmm.{k}": v for k, v in self.gmm.to_arrays().items()}
        for name, (mean, std) in self.normalization.items():
            arrays[f"norm.{name}.mean"] = np.asarray(mean, dtype=np.float64)
            arrays[f"norm.{name}.std"] = np.asarray(std, dtype=np.float64)
        for key, a in self.eigenlips_arrays.items():
            arrays[f"eigenlips.{key}"] = np.asarray(a)
        if self.reference_face is not None:
            arrays["reference_face"] = np.asarray(self.reference_face)
        if self.gv is not None:
            arrays["gv"] = np.asarray(self.gv, dtype=np.float64)
        if self.gv_variance is not None:
            arrays["gv_variance"] = np.asarray(self.gv_variance, dtype=np.float64)
        for name, ctx in self.context.items():
            arrays[f"context.{name}.projection"] = np.asarray(ctx.projection, dtype=np.float64)
        neural_arrays = self.neural.to_arrays() if self.neural is not None else {}
        for key, a in neural_arrays.items():
            arrays[f"neural.{key}"] = a
        for mode, (means, covs) in self.mode_lips.items():
            arrays[f"mode.{mode}.lips_means"] = np.asarray(means, dtype=np.float64)
            arrays[f"mode.{mode}.lips_covariances"] = np.asarray(covs, dtype=np.float64)
        shape_arrays = self.shape.to_arrays() if self.shape is not None else {}
        for key, a in shape_arrays.items():
            arrays[f"shape.{key}"] = a
        for mode, experts in self.experts.items():
            arrays.update(experts.to_arrays(f"experts.{mode}"))
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "feature_config": self.feature_config.to_dict(),
            "layout": layout_to_dict(self.layout),
            "gmm": self.gmm.get_params(),
            "normalization_streams": sorted(self.normalization),
            "eigenlips_keys": sorted(self.eigenlips_arrays),
            "reference_face": self.reference_face is not None,
            "gv": self.gv is not None,
            "gv_variance": self.gv_variance is not None,
            "stream_weights": {k: float(v) for k, v in self.stream_weights.items()},
            "training": self.training.to_dict(),
            "preparation": self.preparation.to_dict(),
            "mode_lips": sorted(self.mode_lips),
            "experts": sorted(self.experts),
            "context": {name: list(ctx.offsets) for name, ctx in self.context.items()},
            "converter": self.converter,
            "gv_default": self.gv_default,
            "neural": (
                None
                if self.neural is None
                else {"settings": self.neural.settings.to_dict(), "arrays": sorted(neural_arrays)}
            ),
            "shape": sorted(shape_arrays) if self.shape is not None else None,
        }
        # the sample library (avlips.samples): its arrays under "samples_", its metadata under "samples"
        meta["samples"] = None
        if self.samples is not None:
            from avlips.samples import samples_to_arrays

            sample_arrays, meta["samples"] = samples_to_arrays(self.samples)
            arrays.update(sample_arrays)
        total = sum(int(np.asarray(a).nbytes) for a in arrays.values())
        if total > MAX_MODEL_BYTES:  # a file load would refuse as damaged or crafted: never written
            big = sorted(arrays, key=lambda k: -int(np.asarray(arrays[k]).nbytes))[:3]
            raise ModelFormatError(
                f"{path}: the model's arrays take {total / 2**20:.1f} MB, more than a model file may hold "
                f"({MAX_MODEL_BYTES / 2**20:.0f} MB, what loading accepts); the largest are {', '.join(big)}: train "
                "with fewer sample frames (--samples-max-frames), mixtures or a diagonal covariance"
            )
        save_npz(path, arrays, meta)

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, samples: bool = True) -> LipsModel:
        """Read and validate a model file; with ``samples=False`` its sample library (most of a model file's bytes,
        needed only to render with the samples renderer) is left unread and ``samples`` is None.

        Raises
        ------
        ModelFormatError
            The file is missing, truncated, corrupted, not an avlips model, of another version, or its arrays do
            not fit its layout and settings. The message names the file.
        """
        src = str(Path(path))
        from avlips.samples import ARRAY_PREFIX

        arrays, meta = load_npz(
            path, kind=FORMAT, versions=(VERSION,), error=ModelFormatError, max_bytes=MAX_MODEL_BYTES,
            skip=None if samples else (lambda name: name.startswith(ARRAY_PREFIX)),
        )  # fmt: skip
        try:
            return cls._from_parts(arrays, meta, src, samples=samples)
        except AvlipsError as exc:  # e.g. a FeatureError of the feature settings: the model file is at fault
            msg = str(exc)
            raise ModelFormatError(msg if msg.startswith(src) else f"{src}: {msg}") from exc

    @classmethod
    def _from_parts(
        cls, arrays: dict[str, np.ndarray], meta: dict[str, Any], src: str, *, samples: bool = True
    ) -> LipsModel:
        for key in ("feature_config", "layout", "gmm", "normalization_streams", "eigenlips_keys", "training"):
            if key not in meta:
                raise ModelFormatError(f"{src}: metadata entry {key!r} is missing")
        if not isinstance(meta["feature_config"], dict):
            raise ModelFormatError(f"{src}: feature settings are not an object")
        config = FeatureConfig.from_dict(meta["feature_config"], source=src)
        layout = layout_from_dict(meta["layout"], source=src)
        norm_streams = meta["normalization_streams"]
        eig_keys = meta["eigenlips_keys"]
        if not (isinstance(norm_streams, list) and isinstance(eig_keys, list)):
            raise ModelFormatError(f"{src}: malformed metadata (stream and array lists)")
        expected = {f"gmm.{k}" for k in _GMM_KEYS}
        expected |= {f"norm.{n}.{w}" for n in norm_streams for w in ("mean", "std")}
        expected |= {f"eigenlips.{k}" for k in eig_keys}
        for optional in ("reference_face", "gv", "gv_variance"):
            if meta.get(optional, False):
                expected.add(optional)
        mode_names = meta.get("mode_lips", [])
        if not isinstance(mode_names, list) or not all(isinstance(m, str) and m in MODES for m in mode_names):
            raise ModelFormatError(f"{src}: malformed list of per-mode lips parameters {mode_names!r}")
        expected |= {f"mode.{m}.lips_{w}" for m in mode_names for w in ("means", "covariances")}
        expert_modes = meta.get("experts", [])
        if (
            not isinstance(expert_modes, list)
            or not all(isinstance(m, str) and m in MODES for m in expert_modes)
            or len(set(expert_modes)) != len(expert_modes)
        ):
            raise ModelFormatError(f"{src}: malformed list of linear experts (modes, each once) {expert_modes!r:.200}")
        expected |= {f"experts.{m}.{w}" for m in expert_modes for w in ("weight", "bias")}
        context_meta = meta.get("context", {})
        if not isinstance(context_meta, dict) or not all(
            k in norm_streams and isinstance(v, list) and all(isinstance(o, int) for o in v)
            for k, v in context_meta.items()
        ):
            raise ModelFormatError(f"{src}: malformed speech context {context_meta!r:.200}")
        expected |= {f"context.{k}.projection" for k in context_meta}
        neural_meta = meta.get("neural")
        if neural_meta is not None:
            keys = neural_meta.get("arrays") if isinstance(neural_meta, dict) else None
            if not (isinstance(keys, list) and all(isinstance(k, str) for k in keys) and len(keys) <= 256):
                raise ModelFormatError(f"{src}: malformed neural converter metadata")
            expected |= {f"neural.{k}" for k in keys}
        shape_keys = meta.get("shape")
        if shape_keys is not None:
            if not (
                isinstance(shape_keys, list) and all(isinstance(k, str) for k in shape_keys) and len(shape_keys) <= 64
            ):
                raise ModelFormatError(f"{src}: malformed lip-shape target metadata")
            expected |= {f"shape.{k}" for k in shape_keys}
        from avlips.samples import sample_array_names, samples_from_arrays  # the sample library, optional

        if samples:
            expected |= sample_array_names(meta.get("samples"))
        missing, extra = sorted(expected - set(arrays)), sorted(set(arrays) - expected)
        if missing:
            raise ModelFormatError(f"{src}: arrays {missing} are missing (truncated or damaged file?)")
        if extra:
            raise ModelFormatError(f"{src}: unexpected arrays {extra}")
        gmm_params = meta["gmm"]
        if not isinstance(gmm_params, dict):
            raise ModelFormatError(f"{src}: GMM settings are not an object")
        gmm_params = {k: v for k, v in gmm_params.items() if k in _GMM_SETTINGS}
        try:
            gmm = JointGMM.from_arrays({k: arrays[f"gmm.{k}"] for k in _GMM_KEYS}, layout=layout, **gmm_params)
        except (TypeError, ValueError) as exc:
            raise ModelFormatError(f"{src}: malformed GMM settings: {exc}") from exc
        hist = arrays["gmm.log_likelihood_history"]
        if hist.ndim != 1 or hist.dtype != np.float64:
            raise ModelFormatError(f"{src}: GMM log-likelihood history must be a float64 vector")
        normalization = {n: (arrays[f"norm.{n}.mean"], arrays[f"norm.{n}.std"]) for n in norm_streams}
        eigen = {k: arrays[f"eigenlips.{k}"] for k in eig_keys}
        weights = meta.get("stream_weights", {})
        if not isinstance(weights, dict):
            raise ModelFormatError(f"{src}: stream weights are not an object")
        try:
            stream_weights = {str(k): float(v) for k, v in weights.items()}
        except (TypeError, ValueError) as exc:
            raise ModelFormatError(f"{src}: malformed stream weights: {exc}") from exc
        model = cls(
            feature_config=config,
            layout=layout,
            normalization=normalization,
            eigenlips_arrays=eigen,
            gmm=gmm,
            stream_weights=stream_weights,
            training=TrainingInfo.from_dict(meta["training"], source=src),
            reference_face=arrays.get("reference_face"),
            gv=arrays.get("gv"),
            gv_variance=arrays.get("gv_variance"),
            preparation=(
                Preparation.from_dict(meta["preparation"], source=src) if "preparation" in meta else LEGACY_PREPARATION
            ),
            mode_lips={m: (arrays[f"mode.{m}.lips_means"], arrays[f"mode.{m}.lips_covariances"]) for m in mode_names},
            context={k: SpeechContext(tuple(v), arrays[f"context.{k}.projection"]) for k, v in context_meta.items()},
            converter=str(meta.get("converter", "gmm")),
            gv_default=str(meta.get("gv_default", "off")),
        )
        for m in expert_modes:  # shapes checked against the layout before anything is copied
            want = model.experts_shape(m)
            if want is None:
                raise ModelFormatError(f"{src}: linear experts of mode {m!r}, which the layout cannot convert")
            model.experts[m] = LinearExperts.from_arrays(arrays, f"experts.{m}", want, src)
        if shape_keys is not None:
            model.shape = ShapeTarget.from_arrays(
                {k: arrays[f"shape.{k}"] for k in shape_keys},
                windows=layout.spec(TARGET_STREAM).windows,
                n_mixtures=gmm.n_components,
                source=src,
                expert_inputs={m: e.input_dim for m, e in model.experts.items()},
            )
        if neural_meta is not None:
            model.neural = NeuralConverter.from_arrays(
                {k: arrays[f"neural.{k}"] for k in neural_meta["arrays"]},
                model.raw_layout(),
                NeuralSettings.from_dict(neural_meta.get("settings"), source=src),
                source=src,
            )
        if samples and meta.get("samples") is not None:
            model.samples = samples_from_arrays(
                arrays, meta["samples"], source=src, n_components=layout.spec(TARGET_STREAM).static_dim
            )
        model.validate(src)
        if "components" in eigen:
            from avlips.features.eigenlips import Eigenlips

            Eigenlips.from_arrays(eigen, source=src)
        return model


_GMM_SETTINGS = ("covariance_type", "reg_covar", "max_iter", "tol", "n_init", "random_state")


def _check_experts(experts: LinearExperts, want: tuple[int, int, int] | None, what: str) -> None:
    """:meth:`LipsModel.validate`'s check of one set of linear experts against the ``(M, Dx, Dy)`` it must have."""
    if want is None or experts.weight.shape != want or experts.bias.shape != (want[0], want[2]):
        raise ModelFormatError(f"{what} do not fit the layout")
    if not (np.all(np.isfinite(experts.weight)) and np.all(np.isfinite(experts.bias))):
        raise ModelFormatError(f"{what} hold NaN or infinite values")
