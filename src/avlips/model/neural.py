"""A neural converter beside the joint GMM: a feed-forward network on a context window of input frames, then MLPG.

The successor of the GMM method in speech synthesis (Zen, Senior & Schuster 2013): per mode a multilayer perceptron
maps the input frames around frame ``t`` to the lips statics **and** their dynamic features at ``t``; MLPG (Eq. 5,
:func:`avlips.model.mlpg.mlpg`) then turns those means, with per-dimension variances estimated on held-out residuals,
into a smooth static trajectory.

Inputs and targets
------------------
The network of a mode reads the mode's input statics (``mfcc``, ``au`` or both, concatenated in that order, each
already normalised to zero mean and unit deviation on the training frames, as :meth:`LipsModel.normalize` gives) at
the frame offsets :func:`avlips.model.context.context_offsets` ``(context, stride)`` around each frame, edge frames
repeated (:func:`avlips.model.context.stack_context`; columns offset-major, ``[mfcc | au]`` within an offset). It
predicts ``[static | delta | ...]`` of the lips (the layout's lips windows, :func:`avlips.streams.apply_windows`;
the edges are replicated before the windows are applied, so the edge frames' deltas are not the outliers that zero
padding makes), standardised with the training frames' mean and deviation. Frames without a valid face are not
trained on (their lips are interpolated), and their AUs read as 0 (the normalised mean), as at conversion.

Training
--------
Plain numpy: ReLU hidden layers, a linear output, squared error, an L2 penalty ``alpha`` (scikit-learn
``MLPRegressor``'s convention: the gradient of a batch of ``B`` frames is ``(X^T delta + alpha W) / B``), Adam, in
float32. Each epoch draws ``max_frames`` frames at random from the training frames (neighbouring 5 ms frames are
nearly equal, so a fresh draw per epoch sees more of the corpus than a fixed subset at the same cost). A share
``validation_fraction`` of the utterances is held out (the same utterances for every mode): the epoch with the
lowest validation error is kept (early stopping after ``patience`` epochs without improvement), and the held-out
residuals give MLPG's variances of the statics and deltas, per dimension.

The lip-shape head
------------------
When the training utterances carry the lip-shape target (``"shape"``: PCA coefficients of the lip shape,
:mod:`avlips.model.shape`), each mode's network gets a linear output head on its last hidden layer, fitted after the
network by ridge regression (``SHAPE_RIDGE`` relative to the mean squared activation) on at most
``SHAPE_HEAD_FRAMES`` training frames, predicting the shape's ``[static | delta | ...]`` standardised; its held-out
residuals give MLPG's variances. The network itself, and so the lips, are exactly what they are without it; the
head costs one matrix product per frame at conversion. (With an ensemble, the head reads the first member's hidden
layer.)

Conversion
----------
:meth:`NeuralConverter.convert` is a numpy forward pass and one MLPG solve per utterance. Frames without AUs
(``au_missing``) use the speech network in every mode, the project's one fallback rule ("frames without AUs use speech
alone", as the GMM's): the speech network's means and variances replace the mode's on those frames before MLPG, so
the trajectory stays smooth across the switch. Mode ``"au"`` therefore needs ``mfcc`` given too for the fallback;
without it the lost frames get the training mean (with the training variance).

Streaming
---------
The network at frame ``t`` reads input frames up to ``t + lookahead_frames``. A streaming converter keeps a buffer of
normalised input statics, stacks it with :meth:`NeuralConverter.stack_inputs` (or
:func:`~avlips.model.context.stack_context` with :attr:`NeuralConverter.offsets`), feeds the rows whose right context
has arrived to :meth:`NeuralConverter.predict_frames`, and runs windowed MLPG on the means with
:meth:`NeuralConverter.variances`; the whole latency is ``lookahead_frames`` plus the MLPG window's own look-ahead.

Defaults
--------
Chosen on two inner leave-20-out folds of the training utterances of the open protocol's first fold (never on its
test utterances; ``benchmarks/neural_trial.py --inner 2 --try ...``). Speech error as a share of ridge's: +-300 ms
in steps of 30 ms 0.78 against 0.79 for +-200 ms in steps of 25 ms (+-150 ms had equalled +-200 ms, 0.815 and 0.813,
in an earlier round); ``alpha`` 1 0.81 against 0.81 for 1e-4 and 0.85 for 10; halving the step on a plateau 0.79
against 0.81 for a constant one; MLPG 0.78 against 0.85 for the raw statics (and better in every mode). Dropout (0.83
and 0.86), a smaller step (0.81), 128-wide layers (0.82) were worse; 512-wide layers (0.805) and two-network ensembles
(0.80) gained little for 2-4 times the time. A later round (three inner folds, ``--inner 3 --try weight_power=0
--try weight_power=0.5 --try weight_power=1``; speech, AUs, speech+au as shares of ridge's): weighting each lips
coefficient's loss by its variance to the power 0.5 (``weight_power``, so the loss leans towards the coefficients
that dominate the paper's error) 0.758, 0.656, 0.642 against 0.767, 0.662, 0.658 with equal weights and 0.761,
0.669, 0.655 at the power 1; two networks on 20,000 frames an epoch each (``--try ensemble=2,max_frames=20000``)
0.754, 0.672, 0.638, for 1.3 times the time (they run all 30 epochs). Also tried in that round, and not kept (their
code is gone, so no figures here): an exponential moving average of the weights (better from AUs, worse from
speech), and minimum trajectory error fine-tuning through MLPG's adjoint (worse from speech and AUs, twice the
time). One fit of the three modes on 340 GRID utterances (200,000 frames) takes about 30-35 s on one core.

The model file
--------------
:meth:`NeuralConverter.to_arrays` gives plain arrays (no pickles) and :meth:`NeuralSettings.to_dict` the JSON
settings; :meth:`NeuralConverter.from_arrays` checks every shape, dtype, value and size against the layout and the
settings and raises :class:`~avlips.errors.ModelFormatError` naming the file.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]  # a dependency of scikit-learn

from avlips.errors import InputShapeError, ModelFormatError, TrainingError
from avlips.model.context import context_offsets, stack_context
from avlips.model.gv import GlobalVariance, generate
from avlips.modes import MODE_STREAMS as MODES
from avlips.streams import JointLayout, apply_windows

__all__ = ["NeuralSettings", "NeuralConverter", "lips_targets"]

TARGET = "lips"

#: Bounds on the sizes a settings object (and so a model file) may ask for: far above any useful value, far below
#: what would exhaust memory when a crafted file is loaded.
MAX_CONTEXT = 1000  # frames (5 s at 200 fps)
MAX_LAYERS = 8
MAX_WIDTH = 4096
MAX_INPUT = 65536
MAX_ENSEMBLE = 16
MAX_SHAPE = 201  # lip-shape components: 3 coordinates of 67 points

_VAR_FLOOR = 1e-6  # relative to the target variance: MLPG needs positive, finite variances
SHAPE = "shape"
#: Ridge penalty of the lip-shape head, relative to the mean squared hidden activation.
SHAPE_RIDGE = 1e-3
#: Frames the lip-shape head is fitted on, and its residuals measured on (evenly spaced): a ridge regression on 256
#: features needs far fewer than the network, and the two forward passes are the head's whole cost.
SHAPE_HEAD_FRAMES = 20_000


# ------------------------------------------------------------------------------------------------------ settings


@dataclass(frozen=True)
class NeuralSettings:
    """Settings of the neural converter (all of it goes into the model file's metadata).

    Parameters
    ----------
    context, stride
        Half-width of the input window and the step between its frames, in feature frames (200 fps: 60 and 6 are
        +-300 ms in steps of 30 ms, 21 frames).
    lookahead
        The window's right reach in frames, at most ``context`` (None: ``context``, the symmetric window). Streaming
        waits for it: ``lookahead=6`` (30 ms) lets a low-latency stream keep the past ``context`` frames.
    hidden
        Widths of the hidden layers (ReLU).
    epochs
        Epochs at most (early stopping may end sooner).
    max_frames
        Training frames drawn at random for each epoch (all when there are fewer).
    alpha
        L2 penalty on the weights (scikit-learn ``MLPRegressor``'s ``alpha``).
    learning_rate
        Adam's step size.
    batch_size
        Frames per Adam step.
    validation_fraction
        Share of the training utterances held out for early stopping and MLPG's variances (0: none; then every
        epoch runs and the variances come from the training residuals).
    patience
        Epochs without a lower validation error before training stops.
    lr_decay
        Factor on the learning rate after each epoch without a lower validation error (1: constant).
    weight_power
        The loss weight of each lips coefficient (its static and dynamic targets alike, all standardised): its
        static variance to this power, normalised to a mean of 1. 0: every target counts alike; 1: the coefficients
        count as in the paper's error (Eq. 16, the squared norm in PCA units), where the first few dominate.
    ensemble
        Networks trained per mode, each from its own initial weights and frame draws; their outputs are averaged.
    mlpg
        Generate the trajectory by MLPG from the predicted statics and deltas (True), or take the predicted statics
        as they are (False).
    random_state
        Seed of the initial weights, the validation split and the frame draws.
    """

    context: int = 60
    stride: int = 6
    hidden: tuple[int, ...] = (256, 256)
    epochs: int = 30
    max_frames: int = 40_000
    alpha: float = 1.0
    learning_rate: float = 1e-3
    batch_size: int = 256
    validation_fraction: float = 0.1
    patience: int = 5
    lr_decay: float = 0.5
    weight_power: float = 0.5
    ensemble: int = 1
    mlpg: bool = True
    random_state: int = 0
    lookahead: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(self.hidden))
        problems = []

        def integer(name: str, lo: int, hi: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or not lo <= v <= hi:
                problems.append(f"{name} must be an integer in [{lo}, {hi}], got {v!r}")

        def real(name: str, lo: float, hi: float, *, open_lo: bool = False) -> None:
            v = getattr(self, name)
            ok = isinstance(v, int | float | np.floating) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or v < lo or v > hi or (open_lo and v == lo):
                problems.append(f"{name} must be a number in {'(' if open_lo else '['}{lo}, {hi}], got {v!r}")

        integer("context", 0, MAX_CONTEXT)
        integer("stride", 1, MAX_CONTEXT)
        integer("epochs", 1, 100_000)
        integer("max_frames", 1, 100_000_000)
        integer("batch_size", 1, 65_536)
        integer("patience", 1, 100_000)
        integer("random_state", 0, 2**32 - 1)
        real("alpha", 0.0, 1e6)
        real("learning_rate", 0.0, 1.0, open_lo=True)
        real("validation_fraction", 0.0, 0.5)
        integer("ensemble", 1, MAX_ENSEMBLE)
        real("lr_decay", 0.0, 1.0, open_lo=True)
        real("weight_power", 0.0, 2.0)
        if self.validation_fraction == 0.5:
            problems.append("validation_fraction must be below 0.5")
        if self.lookahead is not None:
            integer("lookahead", 0, self.context if isinstance(self.context, int) else MAX_CONTEXT)
        if not isinstance(self.mlpg, bool):
            problems.append(f"mlpg must be true or false, got {self.mlpg!r}")
        if not 1 <= len(self.hidden) <= MAX_LAYERS or not all(
            isinstance(h, int | np.integer) and not isinstance(h, bool) and 1 <= h <= MAX_WIDTH for h in self.hidden
        ):
            problems.append(f"hidden must be 1 to {MAX_LAYERS} layer widths in [1, {MAX_WIDTH}], got {self.hidden!r}")
        if problems:
            raise InputShapeError("neural converter settings: " + "; ".join(problems))

    @property
    def offsets(self) -> np.ndarray:
        """The input window's frame offsets, :func:`~avlips.model.context.context_offsets` ``(context, stride)``;
        with ``lookahead``, those up to it on the right, and ``lookahead`` itself."""
        both = context_offsets(self.context, self.stride)
        if self.lookahead is None or self.lookahead >= self.context:
            return both
        kept = both[both <= self.lookahead]
        return kept if kept[-1] == self.lookahead else np.append(kept, np.int64(self.lookahead))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings (``hidden`` as a list)."""
        d = dataclasses.asdict(self)
        d["hidden"] = [int(h) for h in self.hidden]
        return d

    @classmethod
    def from_dict(cls, data: Any, *, source: str = "neural settings") -> NeuralSettings:
        """Inverse of :meth:`to_dict`; :class:`ModelFormatError` naming ``source`` for unknown or invalid fields.

        Missing fields take their defaults (a file written before a field existed).
        """
        if not isinstance(data, Mapping):
            raise ModelFormatError(f"{source}: neural converter settings are not an object")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ModelFormatError(f"{source}: unknown neural converter settings {unknown}")
        values = dict(data)
        if "hidden" in values:
            h = values["hidden"]
            if not isinstance(h, list | tuple):
                raise ModelFormatError(f"{source}: neural converter settings: hidden must be a list, got {h!r}")
            values["hidden"] = tuple(h)
        values.setdefault("weight_power", 0.0)  # files from before it existed were trained with equal weights
        try:
            return cls(**values)
        except InputShapeError as exc:
            raise ModelFormatError(f"{source}: {exc}") from exc


# ------------------------------------------------------------------------------------------------------- helpers


def lips_targets(lips: np.ndarray, windows: Sequence[Any]) -> np.ndarray:
    """``[static | delta | ...]`` of a ``(T, D)`` lips trajectory with its edge frames replicated.

    :func:`avlips.streams.apply_windows` counts frames beyond the ends as zero, which makes the edge frames' deltas
    outliers (the lips are not mean-normalised); replicating the edges gives the deltas a stationary trajectory has.
    """
    half = max(max(int(w[0]), int(w[1])) for w in windows)
    T = lips.shape[0]
    padded = np.concatenate([np.repeat(lips[:1], half, axis=0), lips, np.repeat(lips[-1:], half, axis=0)])
    return apply_windows(padded, windows)[half : half + T]


Member = tuple[list[np.ndarray], list[np.ndarray]]  # one network's weights and biases, float32, layer by layer


def _forward(member: Member, x: np.ndarray) -> np.ndarray:
    """Standardised outputs ``(N, n_out)`` float32 of one network on stacked inputs ``(N, n_in)``."""
    return _forward_hidden(member, x)[1]


def _forward_hidden(member: Member, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The last hidden layer ``(N, h)`` and the standardised outputs ``(N, n_out)``, float32."""
    weights, biases = member
    h = np.asarray(x, dtype=np.float32)
    hidden = h
    last = len(weights) - 1
    for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
        if i == last:
            hidden = h
        h = h @ w
        h += b
        if i < last:
            np.maximum(h, 0.0, out=h)
    return hidden, h


@dataclass
class _Head:
    """A linear output head on the last hidden layer (the lip shape's), its standardisation and MLPG's variances."""

    weight: np.ndarray  # (h, n_out) float32
    bias: np.ndarray  # (n_out,) float32
    target_mean: np.ndarray  # (n_out,) float64
    target_scale: np.ndarray  # (n_out,) float64
    variance: np.ndarray  # (n_out,) float64

    def predict(self, hidden: np.ndarray) -> np.ndarray:
        out = hidden @ self.weight
        out += self.bias
        return out.astype(np.float64) * self.target_scale + self.target_mean


@dataclass(frozen=True)
class _JointLayer:
    """A network's lips outputs and its shape head's side by side, window-major: the layout of one MLPG solve."""

    order: np.ndarray  # the joint columns' indices into [lips outputs | shape-head outputs]
    lips: np.ndarray  # the joint column of each lips output
    shape: np.ndarray  # the joint column of each shape-head output
    scale: np.ndarray  # float64, the standardisation of each joint column
    mean: np.ndarray
    variance: np.ndarray  # MLPG's variances, in the same order
    weight: np.ndarray | None  # (h, n_lips_out + n_shape_out) float32: the two output layers as one (one member)
    bias: np.ndarray | None  # float32


class _Table(NamedTuple):
    """What conversion needs of a network for its targets: their means from stacked inputs, MLPG's variances, and
    the training mean and scale (the prior where a frame has no input)."""

    predict: Callable[[np.ndarray], np.ndarray]
    variance: np.ndarray
    mean: np.ndarray
    scale: np.ndarray


@dataclass
class _Net:
    """One mode's networks (an ensemble, averaged), the targets' standardisation and MLPG's variances."""

    members: list[Member]
    target_mean: np.ndarray  # (n_out,) float64
    target_scale: np.ndarray  # (n_out,) float64
    variance: np.ndarray  # (n_out,) float64, in lips units
    shape: _Head | None = None
    #: With a shape head: the two targets' columns side by side (:func:`~avlips.model.shape.side_by_side`), their
    #: standardisation and variances, and with one member the lips' output layer and the head as one layer
    #: (:meth:`attach_shape`).
    _joint: _JointLayer | None = field(default=None, init=False, repr=False, compare=False)

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Standardised outputs ``(N, n_out)`` float32: the mean of the members' outputs."""
        out = _forward(self.members[0], x)
        for member in self.members[1:]:
            out += _forward(member, x)
        if len(self.members) > 1:
            out /= np.float32(len(self.members))
        return out

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Means ``(N, n_out)`` float64 in lips units."""
        if self._joint is not None and self._joint.weight is not None:  # the lips of the one output layer: the same
            return self.joint_means(x)[:, self._joint.lips]  # numbers with and without the shape
        return self.forward(x).astype(np.float64) * self.target_scale + self.target_mean

    def predict_both(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The lips means and, with a shape head, the shape's ``[static | delta | ...]`` means."""
        if self.shape is None:
            return self.predict(x), None
        if self._joint is not None and self._joint.weight is not None:
            joint = self.joint_means(x)
            return joint[:, self._joint.lips], joint[:, self._joint.shape]
        hidden, out = _forward_hidden(self.members[0], x)
        for member in self.members[1:]:
            out += _forward(member, x)
        if len(self.members) > 1:
            out /= np.float32(len(self.members))
        return out.astype(np.float64) * self.target_scale + self.target_mean, self.shape.predict(hidden)

    def attach_shape(self, head: _Head, n_windows: int) -> None:
        """Give the network its lip-shape head, and the two targets' joint table (see :meth:`table`)."""
        self.shape = head
        weights, biases = self.members[0]
        n_lips, n_shape = weights[-1].shape[1], head.weight.shape[1]
        lips_cols = np.arange(n_lips).reshape(n_windows, -1)
        shape_cols = n_lips + np.arange(n_shape).reshape(n_windows, -1)
        order = np.concatenate([lips_cols, shape_cols], axis=1).reshape(-1)  # window-major, lips then shape
        where = np.argsort(order)  # the joint column of each original output
        one = len(self.members) == 1  # an ensemble averages its members' lips: no single output layer to join
        self._joint = _JointLayer(
            order=order,
            lips=where[:n_lips],
            shape=where[n_lips:],
            scale=np.concatenate([self.target_scale, head.target_scale])[order],
            mean=np.concatenate([self.target_mean, head.target_mean])[order],
            variance=np.concatenate([self.variance, head.variance])[order],
            weight=np.ascontiguousarray(np.concatenate([weights[-1], head.weight], axis=1)[:, order]) if one else None,
            bias=np.concatenate([biases[-1], head.bias])[order].astype(np.float32) if one else None,
        )

    def table(self, with_shape: bool) -> _Table:
        """The lips' table, or with ``with_shape`` (and a head) the lips' and the shape's ``[static | delta | ...]``
        side by side (``side_by_side(lips, shape, n_windows)``, the layout of one MLPG solve for both).

        With one member the joint means come from one output layer (the lips' and the head's as one product, no
        interleaving per utterance: the lip shape's share of conversion, issue 12 asks at most 10 %), and
        :meth:`predict` takes the lips from it too, so they are the same numbers with or without the shape.
        """
        joint = self._joint
        if not with_shape:
            return _Table(self.predict, self.variance, self.target_mean, self.target_scale)
        if joint is None:
            raise InputShapeError("the neural converter has no lip-shape head (train on features with the lip shape)")
        return _Table(self.joint_means, joint.variance, joint.mean, joint.scale)

    def joint_means(self, x: np.ndarray) -> np.ndarray:
        """Means ``(N, n_lips_out + n_shape_out)`` float64 of the joint table's columns."""
        joint = self._joint
        assert joint is not None
        if joint.weight is None or joint.bias is None:  # an ensemble: its lips and the head's outputs, interleaved
            lips, shape = self.predict_both(x)
            assert shape is not None
            return np.concatenate([lips, shape], axis=1)[:, joint.order]
        weights, biases = self.members[0]
        h = np.asarray(x, dtype=np.float32)
        for w, b in zip(weights[:-1], biases[:-1], strict=True):
            h = h @ w
            h += b
            np.maximum(h, 0.0, out=h)
        out = h @ joint.weight
        out += joint.bias
        means: np.ndarray = out.astype(np.float64) * joint.scale + joint.mean
        return means


@dataclass
class _Data:
    """The training frames of one mode: inputs of every frame, with which frames are targets and each one's bounds."""

    x: np.ndarray  # (N, d_in) float32, every frame of every utterance
    y: np.ndarray  # (N, n_out) float32, standardised targets
    start: np.ndarray  # (N,) int64: first frame of the frame's utterance
    stop: np.ndarray  # (N,) int64: one past its last frame
    train: np.ndarray  # indices of the training target frames
    val: np.ndarray  # indices of the validation target frames
    weight: np.ndarray  # (n_out,) float32: each target column's weight in the loss
    _padded: tuple[int, np.ndarray, np.ndarray] | None = None  # (reach, x with edges repeated, row shift per frame)

    def batch(self, idx: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Stacked inputs ``(len(idx), n_off * d_in)`` of frames ``idx``, edges repeated within each utterance."""
        reach = int(np.max(np.abs(offsets))) if offsets.size else 0
        if self._padded is None or self._padded[0] < reach:
            self._padded = (reach, *self._pad(reach))
        _, padded, shift = self._padded
        # the same rows as clipping every index to its utterance, without the clip on every batch
        return padded[(idx + shift[idx])[:, None] + offsets[None, :]].reshape(len(idx), -1)

    def _pad(self, reach: int) -> tuple[np.ndarray, np.ndarray]:
        """``x`` with each utterance's edge frames repeated ``reach`` times, and each frame's row shift into it."""
        firsts = np.flatnonzero(np.r_[True, self.start[1:] != self.start[:-1]]) if self.x.shape[0] else np.zeros(0, int)
        parts, shift = [], np.empty(self.x.shape[0], dtype=np.int64)
        for k, a in enumerate(firsts):
            b = int(self.stop[a])
            u = self.x[a:b]
            parts += [np.repeat(u[:1], reach, axis=0), u, np.repeat(u[-1:], reach, axis=0)]
            shift[a:b] = reach * (2 * k + 1)
        return (np.concatenate(parts) if parts else self.x), shift


# ----------------------------------------------------------------------------------------------------- converter


class NeuralConverter:
    """Per-mode feed-forward networks from a context window of input frames to lips statics and deltas, then MLPG.

    See the module docstring for the inputs, training, conversion and streaming.

    Parameters
    ----------
    layout
        The joint layout; the input streams' static dimensions and the lips' static dimension and windows come
        from it.
    settings
        :class:`NeuralSettings` (the defaults when None).

    Attributes
    ----------
    modes
        The fitted modes, in :data:`avlips.modes.MODES` order (empty before :meth:`fit`).
    fit_info
        Per fitted mode: epochs run, the best epoch, its validation and training errors (standardised units) and
        the seconds it took; ``"seconds"``: the whole fit.
    """

    def __init__(self, layout: JointLayout, settings: NeuralSettings | None = None) -> None:
        if not isinstance(layout, JointLayout) or TARGET not in layout.names:
            raise InputShapeError("the neural converter needs a JointLayout with a lips stream")
        self.layout = layout
        self.settings = settings if settings is not None else NeuralSettings()
        self.windows = layout.spec(TARGET).windows
        self.n_lips = layout.spec(TARGET).static_dim
        #: Static dimension of the lip-shape head's target (0: no head; see the module docstring).
        self.n_shape = 0
        self._nets: dict[str, _Net] = {}
        self.fit_info: dict[str, Any] = {}

    # ------------------------------------------------------------------------------------------------ sizes
    @property
    def modes(self) -> tuple[str, ...]:
        return tuple(m for m in MODES if m in self._nets)

    @property
    def offsets(self) -> np.ndarray:
        """The input window's frame offsets (see :func:`~avlips.model.context.context_offsets`)."""
        return self.settings.offsets

    @property
    def lookahead_frames(self) -> int:
        """Input frames after frame ``t`` that the network reads to convert frame ``t`` (the window's right reach)."""
        return int(self.offsets.max())

    @property
    def n_outputs(self) -> int:
        """Width of the predicted ``[static | delta | ...]`` lips frame."""
        return self.n_lips * len(self.windows)

    def input_streams(self, mode: str) -> tuple[str, ...]:
        """The input streams of ``mode`` in the order they are concatenated."""
        self._check_mode(mode)
        return MODES[mode]

    def input_dim(self, mode: str) -> int:
        """Width of one stacked input row of ``mode``: ``len(offsets) * sum of the streams' static dimensions``."""
        return len(self.offsets) * sum(self.layout.spec(n).static_dim for n in self.input_streams(mode))

    @staticmethod
    def _check_mode(mode: str) -> None:
        if mode not in MODES:
            raise InputShapeError(f"unknown mode {mode!r}; modes are {', '.join(MODES)}")

    def _net(self, mode: str) -> _Net:
        self._check_mode(mode)
        if mode not in self._nets:
            raise InputShapeError(f"mode {mode!r} was not fitted; fitted modes are {list(self.modes)}")
        return self._nets[mode]

    # ------------------------------------------------------------------------------------------------ inputs
    def _statics(
        self, inputs: Mapping[str, np.ndarray], names: Sequence[str], au_missing: np.ndarray | None, what: str
    ) -> np.ndarray:
        """The named input statics side by side ``(T, d)`` float32, lost AU frames set to 0, checked."""
        parts = []
        for name in names:
            if name not in inputs:
                raise InputShapeError(f"{what}needs the input stream {name!r}; got {sorted(inputs)}")
            x = np.asarray(inputs[name], dtype=np.float64)
            dim = self.layout.spec(name).static_dim
            if x.ndim != 2 or x.shape[1] != dim:
                raise InputShapeError(f"{what}input stream {name!r} must be (T, {dim}), got {x.shape}")
            if name == "au" and au_missing is not None:
                if au_missing.shape != (x.shape[0],):
                    raise InputShapeError(f"{what}au_missing must be ({x.shape[0]},) bool, got {au_missing.shape}")
                x = np.where(au_missing[:, None], 0.0, x)  # lost frames hold no AUs (maybe NaN): the normalised mean
            if not np.all(np.isfinite(x)):
                bad = int(x.size - np.count_nonzero(np.isfinite(x)))
                raise InputShapeError(f"{what}input stream {name!r} holds {bad} NaN or infinite values")
            parts.append(x)
        lengths = {p.shape[0] for p in parts}
        if len(lengths) != 1:
            raise InputShapeError(f"{what}input streams have different lengths {sorted(lengths)}")
        return np.concatenate(parts, axis=1).astype(np.float32)

    def stack_inputs(
        self, inputs: Mapping[str, np.ndarray], mode: str, au_missing: np.ndarray | None = None
    ) -> np.ndarray:
        """The stacked context rows ``(T, input_dim(mode))`` of an utterance's normalised input statics.

        Frames where ``au_missing`` is True read as 0 (the normalised mean) in the AU stream. Edge frames are
        repeated (:func:`~avlips.model.context.stack_context`).
        """
        names = self.input_streams(mode)
        missing = None if au_missing is None else np.asarray(au_missing, dtype=bool)
        x = self._statics(inputs, names, missing, "")
        if x.shape[0] == 0:
            raise InputShapeError("the utterance is empty (0 frames)")
        return stack_context(x, self.offsets)

    def predict_frames(self, stacked: np.ndarray, mode: str, *, shape: bool = False) -> np.ndarray:
        """Predicted lips ``[static | delta | ...]`` means ``(N, n_outputs)`` in eigenlips units, before MLPG; with
        ``shape``, the lips' and the lip-shape head's side by side in each window block (``side_by_side``: the
        layout of one MLPG solve for both), from one forward pass.

        Parameters
        ----------
        stacked
            Stacked input rows ``(N, input_dim(mode))`` (from :meth:`stack_inputs`, or a streaming buffer stacked
            with :attr:`offsets`).
        mode
            A fitted mode.
        shape
            The lip-shape head's outputs too (:class:`InputShapeError` without one).
        """
        net = self._net(mode)
        x = np.asarray(stacked)
        if x.ndim != 2 or x.shape[1] != self.input_dim(mode):
            raise InputShapeError(f"stacked inputs of mode {mode!r} must be (N, {self.input_dim(mode)}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise InputShapeError("stacked inputs hold NaN or infinite values")
        return net.table(shape).predict(x)

    def variances(self, mode: str, *, shape: bool = False) -> np.ndarray:
        """MLPG's variances of :meth:`predict_frames`'s columns (held-out residuals), with ``shape`` its joint ones."""
        return self._net(mode).table(shape).variance.copy()

    # ------------------------------------------------------------------------------------------------ convert
    def convert(
        self,
        inputs: Mapping[str, np.ndarray],
        mode: str,
        au_missing: np.ndarray | None = None,
        *,
        use_mlpg: bool | None = None,
    ) -> np.ndarray:
        """The lips statics ``(T, n_lips)`` of one utterance, in eigenlips units.

        Parameters
        ----------
        inputs
            Normalised input statics by stream name (``mfcc (T, 13)``, ``au (T, 4)``); the mode's streams, plus
            ``mfcc`` where AU modes should fall back on speech.
        mode
            ``"speech"``, ``"au"`` or ``"speech+au"`` (fitted).
        au_missing
            ``(T,)`` bool, frames without AUs: they use the speech network (or, in mode ``"au"`` without ``mfcc``,
            the training mean). Ignored in mode ``"speech"``. AU values there may be NaN.
        use_mlpg
            Override :attr:`NeuralSettings.mlpg`.

        Raises
        ------
        InputShapeError
            An unknown or unfitted mode, a missing stream, wrong shapes, NaN or inf.
        """
        return self.convert_targets(inputs, mode, au_missing, use_mlpg=use_mlpg, shape=False)[TARGET]

    def convert_targets(
        self,
        inputs: Mapping[str, np.ndarray],
        mode: str,
        au_missing: np.ndarray | None = None,
        *,
        use_mlpg: bool | None = None,
        shape: bool = True,
        gv: GlobalVariance | None = None,
    ) -> dict[str, np.ndarray]:
        """:meth:`convert`, and with ``shape`` the lip-shape head's statics ``(T, n_shape)`` from the same pass.

        ``gv``: a GV correction of the lips in MLPG (:mod:`avlips.model.gv`). Returns ``{"lips": ..., "shape":
        ...}`` (``"shape"`` only where asked for and the converter has the head).
        """
        net = self._net(mode)
        shape = shape and net.shape is not None
        missing = None
        if au_missing is not None and mode != "speech":
            missing = np.asarray(au_missing, dtype=bool)
            if missing.ndim != 1:
                raise InputShapeError(f"au_missing must be (T,) bool, got {missing.shape}")
            if not missing.any():
                missing = None
        stacked = self.stack_inputs(inputs, mode, missing)
        table = net.table(shape)
        means = table.predict(stacked)
        var = np.broadcast_to(table.variance, means.shape)
        if missing is not None:
            var = var.copy()
            if "mfcc" in inputs:
                speech = self._net("speech") if "speech" in self._nets else None
                if speech is None:
                    raise InputShapeError(f"{mode} falls back to speech on frames without AUs: fit mode 'speech' too")
                fallback = speech.table(shape)
                means[missing] = fallback.predict(self.stack_inputs(inputs, "speech")[missing])
                var[missing] = fallback.variance
            else:  # no input at all on those frames: the training mean, with the training variance
                means[missing] = table.mean
                var[missing] = table.scale**2
        k = self.n_lips
        raw = not (self.settings.mlpg if use_mlpg is None else use_mlpg)
        # the statics are the first block of the window-major columns; MLPG solves both targets at once
        if raw and gv is not None:
            raise InputShapeError("a GV correction needs MLPG (use_mlpg=False leaves none)")
        y = means[:, : k + (self.n_shape if shape else 0)] if raw else generate(means, var, self.windows, gv)
        out = {TARGET: np.ascontiguousarray(y[:, :k])}
        if shape:
            out[SHAPE] = np.ascontiguousarray(y[:, k:])
        return out

    # ---------------------------------------------------------------------------------------------------- fit
    def fit(
        self, utterances: Sequence[Mapping[str, np.ndarray]], modes: Sequence[str] = ("speech", "au", "speech+au")
    ) -> NeuralConverter:
        """Train one network per mode on the utterances (see the module docstring).

        Parameters
        ----------
        utterances
            Each ``{"mfcc": (T, 13), "au": (T, 4), "lips": (T, n_lips), "valid": (T,) bool}``: input statics
            normalised on the training frames, lips statics in eigenlips units, ``valid`` the frames with a tracked
            face (all frames when absent). ``au`` is needed only by the AU modes.
        modes
            The modes to train.

        Raises
        ------
        TrainingError
            No utterances, no valid frame, too few utterances to hold some out.
        InputShapeError
            Unknown modes, missing streams, wrong shapes, NaN or inf.
        """
        tic = time.perf_counter()
        modes = tuple(dict.fromkeys(modes))
        if not modes:
            raise InputShapeError("no modes to fit")
        for m in modes:
            self._check_mode(m)
        if not utterances:
            raise TrainingError("the neural converter needs training utterances")
        s = self.settings
        rng = np.random.default_rng(s.random_state)
        lips, valid, shapes = [], [], []
        with_shape = all(SHAPE in u for u in utterances)
        for k, u in enumerate(utterances):
            y = np.asarray(u[TARGET] if TARGET in u else np.empty((0, 0)), dtype=np.float64)
            if y.ndim != 2 or y.shape[1] != self.n_lips or y.shape[0] == 0:
                raise InputShapeError(f"training utterance {k}: lips must be (T, {self.n_lips}), got {y.shape}")
            if not np.all(np.isfinite(y)):
                raise InputShapeError(f"training utterance {k}: lips hold NaN or infinite values")
            v = np.asarray(u["valid"], dtype=bool) if "valid" in u else np.ones(len(y), dtype=bool)
            if v.shape != (len(y),):
                raise InputShapeError(f"training utterance {k}: valid must be ({len(y)},) bool, got {v.shape}")
            lips.append(lips_targets(y, self.windows))
            valid.append(v)
            if with_shape:
                z = np.asarray(u[SHAPE], dtype=np.float64)
                if z.ndim != 2 or z.shape[0] != len(y) or z.shape[1] < 1 or not np.all(np.isfinite(z)):
                    raise InputShapeError(
                        f"training utterance {k}: shape must be finite (T={len(y)}, k), got {z.shape}"
                    )
                shapes.append(lips_targets(z, self.windows))
        n_utt = len(utterances)
        n_val = int(round(s.validation_fraction * n_utt)) if s.validation_fraction > 0 else 0
        if s.validation_fraction > 0:
            n_val = max(n_val, 1)
            if n_val >= n_utt:
                raise TrainingError(
                    f"validation_fraction {s.validation_fraction} holds out all {n_utt} utterances; give more "
                    "utterances or set it to 0"
                )
        val_utts = set(rng.permutation(n_utt)[:n_val].tolist())
        lengths = np.array([len(y) for y in lips])
        ends = np.cumsum(lengths)
        starts = ends - lengths
        start = np.repeat(starts, lengths)
        stop = np.repeat(ends, lengths)
        is_val = np.repeat([k in val_utts for k in range(n_utt)], lengths)
        ok = np.concatenate(valid)
        train_idx, val_idx = np.flatnonzero(ok & ~is_val), np.flatnonzero(ok & is_val)
        if train_idx.size == 0:
            raise TrainingError("no training frame has a valid face")
        y_all = np.concatenate(lips)
        t_mean = y_all[train_idx].mean(axis=0)
        t_scale = y_all[train_idx].std(axis=0)
        t_scale = np.where(t_scale > 1e-12 * (1.0 + np.abs(t_mean)), t_scale, 1.0)
        y_std = ((y_all - t_mean) / t_scale).astype(np.float32)
        static_var = t_scale[: self.n_lips] ** 2
        w = (static_var / static_var.mean()) ** s.weight_power
        column_weight = np.tile(w / w.mean(), len(self.windows)).astype(np.float32)
        shape_targets = np.concatenate(shapes) if with_shape else np.zeros((0, 0))  # every mode's head fits them
        seeds = rng.integers(0, 2**32, size=len(MODES))
        nets: dict[str, _Net] = {}
        info: dict[str, Any] = {}
        for mode in modes:
            parts = []
            for k, (u, v) in enumerate(zip(utterances, valid, strict=True)):
                what = f"training utterance {k}: "
                xk = self._statics(u, MODES[mode], ~v if "au" in MODES[mode] else None, what)
                if xk.shape[0] != len(v):
                    raise InputShapeError(f"{what}input streams have {xk.shape[0]} frames, lips {len(v)}")
                parts.append(xk)
            x = np.concatenate(parts)
            data = _Data(x, y_std, start, stop, train_idx, val_idx, column_weight)
            t0 = time.perf_counter()
            # one BLAS thread: these products are small, and threaded BLAS on a busy machine only spins (a fit took
            # 6x longer with two threads than with one at a load of 6 on 2 cores)
            member_rng = np.random.default_rng(seeds[list(MODES).index(mode)])
            members, runs = [], []
            with threadpool_limits(limits=1):
                for _ in range(s.ensemble):
                    member, run = self._train(data, member_rng)
                    members.append(member)
                    runs.append(run)
            net = _Net(members, t_mean.copy(), t_scale.copy(), np.zeros(0))
            net.variance = self._residual_variance(net, data)
            t_head = time.perf_counter()
            if with_shape:
                with threadpool_limits(limits=1):
                    net.attach_shape(self._fit_shape_head(members[0], data, shape_targets), len(self.windows))
            mode_info: dict[str, Any] = runs[0] if len(runs) == 1 else {"members": runs}
            mode_info["seconds"] = round(time.perf_counter() - t0, 3)
            mode_info["shape_head_seconds"] = round(time.perf_counter() - t_head, 3) if with_shape else 0.0
            nets[mode], info[mode] = net, mode_info
        self._nets.update(nets)
        self.n_shape = shapes[0].shape[1] // len(self.windows) if with_shape else 0
        self.fit_info = {**info, "seconds": round(time.perf_counter() - tic, 3), "n_validation_utterances": n_val}
        return self

    def _train(self, data: _Data, rng: np.random.Generator) -> tuple[Member, dict[str, Any]]:
        """One network: Adam on the standardised squared error; the weights of the best validation epoch."""
        s = self.settings
        offsets = self.offsets
        sizes = [len(offsets) * data.x.shape[1], *s.hidden, data.y.shape[1]]
        weights, biases = [], []
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = math.sqrt(6.0 / (fan_in + fan_out))  # Glorot, as MLPRegressor
            weights.append(rng.uniform(-bound, bound, size=(fan_in, fan_out)).astype(np.float32))
            biases.append(rng.uniform(-bound, bound, size=fan_out).astype(np.float32))
        params = [*weights, *biases]
        m1 = [np.zeros_like(p) for p in params]
        m2 = [np.zeros_like(p) for p in params]
        work = [(np.empty_like(p), np.empty_like(p)) for p in params]  # Adam's temporaries, allocated once
        beta1, beta2, eps = 0.9, 0.999, 1e-8
        n_layers = len(weights)
        # early stopping on at most 20,000 evenly spaced validation frames: enough to rank epochs, cheap to run
        val = data.val[np.linspace(0, len(data.val) - 1, min(len(data.val), 20_000)).astype(int)]
        x_val = data.batch(val, offsets) if val.size else None
        best = (np.inf, 0, [p.copy() for p in params])
        history: list[float] = []
        train_hist: list[float] = []
        step = 0
        alpha = np.float32(s.alpha)
        rate = s.learning_rate
        for epoch in range(s.epochs):
            n = min(s.max_frames, data.train.size)
            pool = data.train
            order = rng.choice(pool, size=n, replace=False) if n < pool.size else rng.permutation(pool)
            sse = 0.0
            for b0 in range(0, n, s.batch_size):
                idx = order[b0 : b0 + s.batch_size]
                B = len(idx)
                acts = [data.batch(idx, offsets)]
                for i in range(n_layers):
                    h = acts[-1] @ weights[i]
                    h += biases[i]
                    if i < n_layers - 1:
                        np.maximum(h, 0.0, out=h)
                    acts.append(h)
                delta = acts[-1] - data.y[idx]
                sse += float(np.einsum("ij,ij,j->", delta, delta, data.weight))
                delta *= data.weight  # the gradient of the weighted loss
                grads_w: list[np.ndarray] = [np.empty(0)] * n_layers
                grads_b: list[np.ndarray] = [np.empty(0)] * n_layers
                for i in range(n_layers - 1, -1, -1):
                    gw = acts[i].T @ delta
                    gw += alpha * weights[i]
                    gw /= B
                    grads_w[i] = gw
                    grads_b[i] = delta.mean(axis=0)
                    if i > 0:
                        delta = delta @ weights[i].T
                        delta *= acts[i] > 0
                step += 1
                lr = rate * math.sqrt(1 - beta2**step) / (1 - beta1**step)
                for p, g, a, v, (b1, b2) in zip(params, [*grads_w, *grads_b], m1, m2, work, strict=True):
                    # a = beta1 a + (1 - beta1) g; v = beta2 v + (1 - beta2) g^2; p -= lr a / (sqrt(v) + eps),
                    # in place, each product in the order the plain expressions take
                    a *= beta1
                    np.multiply(g, 1 - beta1, out=b1)
                    a += b1
                    v *= beta2
                    np.multiply(g, g, out=b1)
                    b1 *= 1 - beta2
                    v += b1
                    np.sqrt(v, out=b2)
                    b2 += eps
                    np.multiply(a, lr, out=b1)
                    b1 /= b2
                    p -= b1
            train_hist.append(sse / (n * data.y.shape[1]))
            if x_val is not None:
                err = _forward((weights, biases), x_val) - data.y[val]
                loss = float(np.mean(err * err * data.weight))
            else:
                loss = train_hist[-1]
            history.append(loss)
            if loss < best[0]:
                best = (loss, epoch, [p.copy() for p in params])
            elif epoch - best[1] >= s.patience:
                break
            else:
                rate *= s.lr_decay  # a plateau: smaller steps settle into the minimum the larger ones circle
        kept = best[2]
        return (kept[:n_layers], kept[n_layers:]), {
            "epochs": len(history),
            "best_epoch": best[1] + 1,
            "validation_mse": [round(v, 6) for v in history] if x_val is not None else [],
            "train_mse": [round(v, 6) for v in train_hist],
        }

    def _fit_shape_head(self, member: Member, data: _Data, targets: np.ndarray) -> _Head:
        """Ridge regression of the standardised shape targets on the last hidden layer (see the module docstring)."""
        pick = data.train[np.linspace(0, data.train.size - 1, min(data.train.size, SHAPE_HEAD_FRAMES)).astype(int)]
        t_mean = targets[data.train].mean(axis=0)
        t_scale = targets[data.train].std(axis=0)
        t_scale = np.where(t_scale > 1e-12 * (1.0 + np.abs(t_mean)), t_scale, 1.0)
        y_pick = (targets[pick] - t_mean) / t_scale
        hidden = np.concatenate(
            [
                _forward_hidden(member, data.batch(pick[b : b + 8192], self.offsets))[0]
                for b in range(0, pick.size, 8192)
            ]
        ).astype(np.float64)
        h_mean = hidden.mean(axis=0)
        hc = hidden - h_mean
        gram = hc.T @ hc
        ridge = SHAPE_RIDGE * max(float(np.trace(gram)) / gram.shape[0], 1e-12)
        weight = np.linalg.solve(gram + ridge * np.eye(gram.shape[0]), hc.T @ y_pick)
        bias = -h_mean @ weight
        head = _Head(weight.astype(np.float32), bias.astype(np.float32), t_mean, t_scale, np.zeros(0))
        idx = data.val if data.val.size else data.train
        idx = idx[np.linspace(0, len(idx) - 1, min(len(idx), SHAPE_HEAD_FRAMES)).astype(int)]
        res = np.concatenate(
            [
                head.predict(_forward_hidden(member, data.batch(idx[b : b + 8192], self.offsets))[0])
                - targets[idx[b : b + 8192]]
                for b in range(0, len(idx), 8192)
            ]
        )
        head.variance = np.maximum(np.mean(res * res, axis=0), _VAR_FLOOR * t_scale**2)
        return head

    def _residual_variance(self, net: _Net, data: _Data) -> np.ndarray:
        """Per-dimension residual variance (lips units) on the validation frames, or the training frames if none."""
        idx = data.val if data.val.size else data.train
        idx = idx[np.linspace(0, len(idx) - 1, min(len(idx), 50_000)).astype(int)]
        parts = []
        for b0 in range(0, len(idx), 8192):
            chunk = idx[b0 : b0 + 8192]
            parts.append(net.forward(data.batch(chunk, self.offsets)).astype(np.float64) - data.y[chunk])
        res = np.concatenate(parts) * net.target_scale
        var = np.mean(res * res, axis=0)
        floor = _VAR_FLOOR * net.target_scale**2
        return np.maximum(var, floor)

    # ------------------------------------------------------------------------------------------ model file
    @staticmethod
    def _head_from_arrays(
        arrays: Mapping[str, np.ndarray], mode: str, settings: NeuralSettings, n_windows: int, source: str
    ) -> _Head:
        """A mode's lip-shape head from the model file's arrays, every shape, dtype and value checked."""
        hidden = settings.hidden[-1]
        w = np.asarray(arrays[f"{mode}.shape.w"])
        n_out = w.shape[1] if w.ndim == 2 else 0
        if not (w.dtype == np.float32 and w.shape == (hidden, n_out) and 0 < n_out <= MAX_SHAPE * n_windows):
            raise ModelFormatError(
                f"{source}: neural array {mode}.shape.w must be float32 ({hidden}, k), got {w.shape}"
            )
        if n_out % n_windows:
            raise ModelFormatError(
                f"{source}: neural array {mode}.shape.w width {n_out} is not a multiple of the windows"
            )
        parts = {"w": w}
        for key, dtype in (("b", np.float32), ("target_mean", np.float64), ("target_scale", np.float64),
                           ("variance", np.float64)):  # fmt: skip
            name = f"{mode}.shape.{key}"
            if name not in arrays:
                raise ModelFormatError(f"{source}: neural converter array {name} is missing")
            a = np.asarray(arrays[name])
            if a.dtype != dtype or a.shape != (n_out,) or not np.all(np.isfinite(a)):
                raise ModelFormatError(f"{source}: neural array {name} must be finite {dtype.__name__} ({n_out},)")
            if key in ("target_scale", "variance") and not np.all(a > 0):
                raise ModelFormatError(f"{source}: neural array {name} must be positive")
            parts[key] = a.copy()
        if not np.all(np.isfinite(w)):
            raise ModelFormatError(f"{source}: neural array {mode}.shape.w holds NaN or infinite values")
        return _Head(w.copy(), parts["b"], parts["target_mean"], parts["target_scale"], parts["variance"])

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The fitted networks as plain arrays (for :func:`avlips.fileio.save_npz`; store the settings beside).

        Keys: ``"offsets"`` (int64) and per fitted mode ``"<mode>.net<k>.w<i>"``, ``"<mode>.net<k>.b<i>"`` (float32,
        network ``k`` of the ensemble, layer ``i``), ``"<mode>.target_mean"``, ``"<mode>.target_scale"``,
        ``"<mode>.variance"`` (float64, ``(n_outputs,)``); with a lip-shape head ``"<mode>.shape.w"``,
        ``"<mode>.shape.b"`` (float32) and ``"<mode>.shape.target_mean"``, ``.target_scale``, ``.variance`` (float64).
        """
        if not self._nets:
            raise InputShapeError("the neural converter is not fitted")
        out: dict[str, np.ndarray] = {"offsets": self.offsets.astype(np.int64)}
        for mode in self.modes:
            net = self._nets[mode]
            for k, (weights, biases) in enumerate(net.members):
                for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
                    out[f"{mode}.net{k}.w{i}"] = w.copy()
                    out[f"{mode}.net{k}.b{i}"] = b.copy()
            out[f"{mode}.target_mean"] = net.target_mean.copy()
            out[f"{mode}.target_scale"] = net.target_scale.copy()
            out[f"{mode}.variance"] = net.variance.copy()
            if net.shape is not None:
                head = net.shape
                out[f"{mode}.shape.w"], out[f"{mode}.shape.b"] = head.weight.copy(), head.bias.copy()
                out[f"{mode}.shape.target_mean"] = head.target_mean.copy()
                out[f"{mode}.shape.target_scale"] = head.target_scale.copy()
                out[f"{mode}.shape.variance"] = head.variance.copy()
        return out

    @classmethod
    def from_arrays(
        cls,
        arrays: Mapping[str, np.ndarray],
        layout: JointLayout,
        settings: NeuralSettings,
        *,
        source: str = "neural converter",
    ) -> NeuralConverter:
        """Rebuild a fitted converter from :meth:`to_arrays` output, checking everything against layout and settings.

        Raises
        ------
        ModelFormatError
            Naming ``source``: a missing or unknown array, a wrong shape or dtype (weights float32, the rest float64,
            offsets int64), non-finite values, scales or variances that are not positive, offsets that do not match
            the settings, or sizes beyond the bounds of :class:`NeuralSettings`.
        """
        try:
            conv = cls(layout, settings)
        except InputShapeError as exc:
            raise ModelFormatError(f"{source}: {exc}") from exc
        n_layers = len(settings.hidden) + 1
        n_out = conv.n_outputs
        if "offsets" not in arrays:
            raise ModelFormatError(f"{source}: neural converter array 'offsets' is missing")
        off = np.asarray(arrays["offsets"])
        if off.dtype != np.int64 or off.shape != conv.offsets.shape or not np.array_equal(off, conv.offsets):
            raise ModelFormatError(
                f"{source}: neural converter offsets {off.shape} {off.dtype} do not match its settings "
                f"(context {settings.context}, stride {settings.stride})"
            )
        modes = [m for m in MODES if f"{m}.net0.w0" in arrays]
        if not modes:
            raise ModelFormatError(f"{source}: the neural converter holds no network")
        expected = {"offsets"}
        for mode in modes:
            nets = range(settings.ensemble)
            keys = [f"{mode}.net{k}.{p}{i}" for k in nets for i in range(n_layers) for p in ("w", "b")]
            keys += [f"{mode}.target_mean", f"{mode}.target_scale", f"{mode}.variance"]
            expected.update(keys)
            missing = [k for k in keys if k not in arrays]
            if missing:
                raise ModelFormatError(f"{source}: neural converter arrays {missing} are missing")
            if any(n not in layout.names for n in MODES[mode]):
                raise ModelFormatError(f"{source}: the layout lacks the input streams of neural mode {mode!r}")
            sizes = [conv.input_dim(mode), *settings.hidden, n_out]
            if sizes[0] > MAX_INPUT:
                raise ModelFormatError(f"{source}: neural mode {mode!r} input width {sizes[0]} exceeds {MAX_INPUT}")
            members: list[Member] = []
            for k in nets:
                weights: list[np.ndarray] = []
                biases: list[np.ndarray] = []
                for i in range(n_layers):
                    for p, shape, into in (("w", (sizes[i], sizes[i + 1]), weights), ("b", (sizes[i + 1],), biases)):
                        name = f"{mode}.net{k}.{p}{i}"
                        a = np.asarray(arrays[name])
                        if a.dtype != np.float32 or a.shape != shape:
                            raise ModelFormatError(
                                f"{source}: neural array {name} must be float32 {shape}, got {a.dtype} {a.shape}"
                            )
                        if not np.all(np.isfinite(a)):
                            raise ModelFormatError(f"{source}: neural array {name} holds NaN or infinite values")
                        into.append(a.copy())
                members.append((weights, biases))
            vecs: dict[str, np.ndarray] = {}
            for key in ("target_mean", "target_scale", "variance"):
                name = f"{mode}.{key}"
                a = np.asarray(arrays[name])
                if a.dtype != np.float64 or a.shape != (n_out,):
                    raise ModelFormatError(
                        f"{source}: neural array {name} must be float64 ({n_out},), got {a.dtype} {a.shape}"
                    )
                if not np.all(np.isfinite(a)):
                    raise ModelFormatError(f"{source}: neural array {name} holds NaN or infinite values")
                if key != "target_mean" and not np.all(a > 0):
                    raise ModelFormatError(f"{source}: neural array {name} must be positive")
                vecs[key] = a.copy()
            conv._nets[mode] = _Net(members, vecs["target_mean"], vecs["target_scale"], vecs["variance"])
            if f"{mode}.shape.w" in arrays:
                head = cls._head_from_arrays(arrays, mode, settings, len(conv.windows), source)
                conv._nets[mode].attach_shape(head, len(conv.windows))
                expected.update(f"{mode}.shape.{k}" for k in ("w", "b", "target_mean", "target_scale", "variance"))
        heads = {m: net.shape.weight.shape[1] // len(conv.windows) for m, net in conv._nets.items() if net.shape}
        if heads and (len(heads) != len(conv._nets) or len(set(heads.values())) != 1):
            raise ModelFormatError(f"{source}: every neural mode needs a lip-shape head of one width, got {heads}")
        conv.n_shape = next(iter(heads.values()), 0)
        unknown = sorted(set(arrays) - expected)
        if unknown:
            raise ModelFormatError(f"{source}: unknown neural converter arrays {unknown[:5]}")
        return conv
