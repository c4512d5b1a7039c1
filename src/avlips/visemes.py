"""Visemes from ARKit weights: Rhubarb Lip Sync mouth cues (A-H, X) and Oculus's 15 viseme weights.

Both are read off five articulatory features of each frame, computed from the ARKit weights of
:mod:`avlips.blendshapes` (each in [0, 1], calibrated on the speaker):

============ ================================================================================================
feature      from the weights
============ ================================================================================================
``open``     ``jawOpen - mouthClose``: how far the lips are apart, in the jaw's scale (``mouthClose`` is the
             part of the jaw's opening that the lips cancel, ARKit's convention: a jaw opened with the lips
             kept together is closed)
``round``    ``max(mouthPucker, mouthFunnel)``: the lips rounded, closed (pucker) or open (funnel)
``spread``   ``(mouthStretchLeft + mouthStretchRight) / 2``: the corners drawn out
``press``    ``max(closure, (mouthPressLeft + mouthPressRight) / 2, min(mouthRollLower, mouthRollUpper))``:
             the lips pressed or rolled together, with ``closure = mouthClose / max(jawOpen,``
             :data:`CLOSURE_JAW_FLOOR` ``)``: the share of the jaw's opening the lips hold shut, and below the
             floor the lips held shut against the floor's opening (a barely opened jaw held shut is pressed in
             proportion, not fully)
``tuck``     ``max(mouthRollLower - mouthRollUpper, 0)``: the lower lip drawn in alone (under the upper teeth)
============ ================================================================================================

Each viseme is a prototype point in that space; a frame is nearest to some of them.

**Rhubarb mouth cues** (Rhubarb's own meanings; the prototype as ``(open, round, spread, press, tuck)``):

===== ====================================================== ==============================
shape Rhubarb's meaning                                      prototype
===== ====================================================== ==============================
A     closed mouth, slight pressure (M, B, P)                (0, 0, 0, 0.8, 0)
B     slightly open, clenched teeth (most consonants, EE)    (0.2, 0, 0.3, 0, 0)
C     open (EH as in men, AE as in bat)                      (0.45, 0, 0.2, 0, 0)
D     wide open (AA as in father)                            (0.85, 0, 0.1, 0, 0)
E     slightly rounded, no wider open than C (AO, ER)        (0.4, 0.65, 0, 0, 0)
F     puckered (UW as in you, OW as in show, W)              (0.15, 1, 0, 0, 0)
G     upper teeth on the lower lip (F, V)                    (0.1, 0, 0, 0.2, 0.8)
H     tongue raised behind the upper teeth (long L)          never chosen: the tongue is not in the lip shape
X     idle, lips closed and relaxed (pauses)                 (0, 0, 0, 0, 0)
===== ====================================================== ==============================

**X is a time, not a geometry, where the audio is known.** Rhubarb gives its idle shape to the pauses in speech of
at least 35 cs and nothing else; with ``pauses`` (:mod:`avlips.pauses`: the audio's frames in such a pause, from the
recording's pause level) X is the shape of exactly those frames, and every other frame is read off the lips with X left
out of the prototypes. Without ``pauses`` (no audio, or a model from before the pause level) X is one more prototype:
the lips closed and relaxed.

A shape that a pause cuts shorter than the minimum duration takes its other neighbour's shape.

Per frame the nearest prototype is the candidate; the shape held so far stays while its distance is within
``hysteresis`` of the nearest one, and a new shape takes over only once it has been the candidate for
``min_duration`` seconds in a row (it then starts where it first was the candidate): cues do not flicker from frame
to frame, and a decision is final ``min_duration`` after the frame (so streaming can use it with that latency).
As in Rhubarb, A-F are the basic shapes and G, H, X the extended ones (Rhubarb's ``--extendedShapes``, default
``"GHX"``): an extended shape left out is replaced by its basic shape as Rhubarb replaces it (G by A, H by C, X by A).

Cues cover ``[0, duration]`` without gaps: frame ``i`` stands for the time from half-way after the previous frame
to half-way before the next one (the first from 0, the last to ``duration``); its times are rounded to centiseconds,
Rhubarb's clock, runs of one shape are merged and cues of zero length dropped.

**Oculus visemes** (``sil PP FF TH DD kk CH SS nn RR aa E ih oh ou``, the OVRLipSync order) are weights in [0, 1]
that sum to 1 per frame, as OVRLipSync's are: ``softmax(-|f - p_v|^2 / (2 sigma^2))`` over the prototypes ``p_v``;
with ``pauses``, a pause's frames are ``sil`` alone (OVRLipSync's silence), as they are Rhubarb's X.
The tongue consonants (TH, DD, kk, nn) differ from each other only in what the tongue does: their prototypes differ
by the opening alone and they share the weight of a slightly open, neutral mouth.

======== ============================= ======== ==============================
viseme   prototype                     viseme   prototype
======== ============================= ======== ==============================
sil      (0, 0, 0, 0, 0)               SS       (0.1, 0, 0.5, 0, 0)
PP       (0, 0, 0, 0.9, 0)             nn       (0.15, 0, 0.1, 0, 0)
FF       (0.1, 0, 0, 0.2, 0.8)         RR       (0.25, 0.45, 0, 0, 0)
TH       (0.2, 0, 0, 0, 0)             aa       (0.85, 0, 0.1, 0, 0)
DD       (0.2, 0, 0.2, 0, 0)           E        (0.5, 0, 0.4, 0, 0)
kk       (0.3, 0, 0.1, 0, 0)           ih       (0.3, 0, 0.4, 0, 0)
CH       (0.15, 0.6, 0, 0, 0)          oh       (0.55, 0.6, 0, 0, 0)
                                       ou       (0.2, 1, 0, 0, 0)
======== ============================= ======== ==============================
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from avlips.blendshapes import ARKIT_MOUTH_NAMES
from avlips.errors import InputShapeError
from avlips.formats import EXTENDED_SHAPES, check_extended_shapes  # noqa: F401 - re-exported (they lived here)

FEATURE_NAMES: tuple[str, ...] = ("open", "round", "spread", "press", "tuck")

#: Rhubarb's shapes, in Rhubarb's order.
RHUBARB_SHAPES: tuple[str, ...] = ("A", "B", "C", "D", "E", "F", "G", "H", "X")
BASIC_SHAPES: tuple[str, ...] = ("A", "B", "C", "D", "E", "F")
#: What Rhubarb puts in place of an extended shape that is not in the target set.
BASIC_OF: dict[str, str] = {"G": "A", "H": "C", "X": "A"}
DEFAULT_EXTENDED = "GHX"
#: Prototypes ``(open, round, spread, press, tuck)``; H has none (never chosen; see the module docstring).
RHUBARB_PROTOTYPES: dict[str, tuple[float, ...]] = {
    "A": (0.0, 0.0, 0.0, 0.8, 0.0),
    "B": (0.2, 0.0, 0.3, 0.0, 0.0),
    "C": (0.45, 0.0, 0.2, 0.0, 0.0),
    "D": (0.85, 0.0, 0.1, 0.0, 0.0),
    "E": (0.4, 0.65, 0.0, 0.0, 0.0),
    "F": (0.15, 1.0, 0.0, 0.0, 0.0),
    "G": (0.1, 0.0, 0.0, 0.2, 0.8),
    "X": (0.0, 0.0, 0.0, 0.0, 0.0),
}
DEFAULT_HYSTERESIS = 0.05
#: Rhubarb's own shortest segment is 8 cs.
DEFAULT_MIN_DURATION = 0.08
#: Frames per second on which Rhubarb cues are decided, whatever the output's frame rate (``--fps``): the hysteresis
#: acts frame by frame, so a finer grid would give other cues, and it was set at the video rate the speaker's true
#: lip shape has (GRID's 25 fps). Cue times stay Rhubarb's centiseconds.
CUE_RATE = 25.0

#: Oculus OVRLipSync's visemes, in its order.
OCULUS_VISEMES: tuple[str, ...] = ("sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "ih", "oh",
                                   "ou")  # fmt: skip
OCULUS_PROTOTYPES: dict[str, tuple[float, ...]] = {
    "sil": (0.0, 0.0, 0.0, 0.0, 0.0),
    "PP": (0.0, 0.0, 0.0, 0.9, 0.0),
    "FF": (0.1, 0.0, 0.0, 0.2, 0.8),
    "TH": (0.2, 0.0, 0.0, 0.0, 0.0),
    "DD": (0.2, 0.0, 0.2, 0.0, 0.0),
    "kk": (0.3, 0.0, 0.1, 0.0, 0.0),
    "CH": (0.15, 0.6, 0.0, 0.0, 0.0),
    "SS": (0.1, 0.0, 0.5, 0.0, 0.0),
    "nn": (0.15, 0.0, 0.1, 0.0, 0.0),
    "RR": (0.25, 0.45, 0.0, 0.0, 0.0),
    "aa": (0.85, 0.0, 0.1, 0.0, 0.0),
    "E": (0.5, 0.0, 0.4, 0.0, 0.0),
    "ih": (0.3, 0.0, 0.4, 0.0, 0.0),
    "oh": (0.55, 0.6, 0.0, 0.0, 0.0),
    "ou": (0.2, 1.0, 0.0, 0.0, 0.0),
}
DEFAULT_SIGMA = 0.15
#: ``jawOpen`` below which the lips' closure counts against this opening rather than the jaw's own (the ``press``
#: feature): 0.36, the ratio of ``mouthClose``'s minimum full scale (0.03 E) to the full scale of GRID s1's jaw
#: (0.0825 E), so that a small opening held shut reads as it did when ``mouthClose`` had a scale of its own.
CLOSURE_JAW_FLOOR = 0.36


class MouthCue(NamedTuple):
    """One Rhubarb mouth cue: ``value`` (a shape letter) from ``start`` to ``end`` seconds (centiseconds)."""

    start: float
    end: float
    value: str


def viseme_features(weights: np.ndarray, names: Sequence[str] = ARKIT_MOUTH_NAMES) -> np.ndarray:
    """The five features ``(T, 5)`` (:data:`FEATURE_NAMES`; module docstring) of ARKit weights ``(T, n)``.

    ``names`` are the weights' columns; every name the features read must be among them.
    """
    w = np.asarray(weights, dtype=np.float64)
    names = tuple(names)
    if w.ndim != 2 or w.shape[1] != len(names):
        raise InputShapeError(f"ARKit weights must be (T, {len(names)}) for {len(names)} names, got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise InputShapeError("ARKit weights hold NaN or inf")
    index = {n: i for i, n in enumerate(names)}
    needed = ("jawOpen", "mouthClose", "mouthPucker", "mouthFunnel", "mouthStretchLeft", "mouthStretchRight",
              "mouthPressLeft", "mouthPressRight", "mouthRollLower", "mouthRollUpper")  # fmt: skip
    missing = [n for n in needed if n not in index]
    if missing:
        raise InputShapeError(f"visemes need the ARKit weights {', '.join(missing)}")
    c = {n: np.clip(w[:, index[n]], 0.0, 1.0) for n in needed}
    closure = c["mouthClose"] / np.maximum(c["jawOpen"], CLOSURE_JAW_FLOOR)
    return np.stack(
        [
            np.maximum(c["jawOpen"] - c["mouthClose"], 0.0),
            np.maximum(c["mouthPucker"], c["mouthFunnel"]),
            0.5 * (c["mouthStretchLeft"] + c["mouthStretchRight"]),
            np.maximum.reduce(
                [
                    np.minimum(closure, 1.0),
                    0.5 * (c["mouthPressLeft"] + c["mouthPressRight"]),
                    np.minimum(c["mouthRollLower"], c["mouthRollUpper"]),
                ]
            ),
            np.maximum(c["mouthRollLower"] - c["mouthRollUpper"], 0.0),
        ],
        axis=1,
    )


def _distances(features: np.ndarray, prototypes: dict[str, tuple[float, ...]]) -> np.ndarray:
    p = np.array(list(prototypes.values()))
    d: np.ndarray = np.linalg.norm(features[:, None, :] - p[None, :, :], axis=2)
    return d


def frame_shapes(
    weights: np.ndarray,
    times: np.ndarray,
    *,
    names: Sequence[str] = ARKIT_MOUTH_NAMES,
    extended_shapes: str = DEFAULT_EXTENDED,
    hysteresis: float = DEFAULT_HYSTERESIS,
    min_duration: float = DEFAULT_MIN_DURATION,
    pauses: np.ndarray | None = None,
) -> np.ndarray:
    """The Rhubarb shape of every frame, ``(T,)`` of one-letter strings, after hysteresis and the minimum duration.

    Parameters
    ----------
    weights : (T, n)
        ARKit weights (:meth:`avlips.blendshapes.BlendshapeCalibration.weights`), columns ``names``.
    times : (T,)
        Frame times in seconds, increasing.
    extended_shapes
        Which of Rhubarb's extended shapes G, H, X may appear (Rhubarb's ``--extendedShapes``).
    hysteresis
        How much nearer (feature distance) a new shape must be than the one held for it to become the candidate.
    min_duration
        Seconds a new shape must stay the candidate before it takes over (at least one frame).
    pauses : (T,) bool, optional
        The frames in a pause of speech (:func:`avlips.pauses.pauses_at`): X there and nowhere else (the module
        docstring); None: X by its prototype.
    """
    allowed = check_extended_shapes(extended_shapes)
    f = viseme_features(weights, names)
    t = _check_times(times, len(f))
    if not (hysteresis >= 0 and math.isfinite(hysteresis)) or not (min_duration >= 0 and math.isfinite(min_duration)):
        raise InputShapeError(f"hysteresis and min_duration must be finite and >= 0, got {hysteresis}, {min_duration}")
    prototypes = RHUBARB_PROTOTYPES
    if pauses is not None:
        pauses = np.asarray(pauses)
        if pauses.dtype != bool or pauses.shape != (len(f),):
            raise InputShapeError(f"pauses must be ({len(f)},) bool, got {pauses.dtype} {pauses.shape}")
        prototypes = {k: v for k, v in RHUBARB_PROTOTYPES.items() if k != "X"}
    letters = list(prototypes)
    out = np.empty(len(f), dtype="<U1")
    if len(f) == 0:
        return out
    d = _distances(f, prototypes)
    best = np.argmin(d, axis=1)
    step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    needed = max(1, int(round(min_duration / step))) if step > 0 else 1
    chosen = np.empty(len(f), dtype=np.int64)
    held = int(best[0])
    pending, since, count = -1, 0, 0
    for i in range(len(f)):  # a small state machine: O(T), causal up to `needed` frames
        cand = held if d[i, held] - d[i, best[i]] <= hysteresis else int(best[i])
        if cand == held:
            pending, count = -1, 0
        elif cand == pending:
            count += 1
        else:
            pending, since, count = cand, i, 1
        chosen[i] = held
        if pending >= 0 and count >= needed:
            chosen[since : i + 1] = pending
            held, pending, count = pending, -1, 0
    out[:] = [letters[k] for k in chosen]
    if pauses is not None:
        out[pauses] = "X"
        _absorb_cut_shapes(out, needed)
    for shape, basic in BASIC_OF.items():
        if shape not in allowed:
            out[out == shape] = basic
    return out


def _absorb_cut_shapes(shapes: np.ndarray, needed: int) -> None:
    """In place: a shape that a pause cut shorter than ``needed`` frames (a run beside an X) becomes its other
    neighbour's shape (X where that is X too, or the recording's end), so that no cue is shorter than the minimum."""
    change = np.flatnonzero(shapes[1:] != shapes[:-1]) + 1
    starts, stops = np.concatenate([[0], change]), np.concatenate([change, [len(shapes)]])
    values = [str(shapes[i]) for i in starts]
    for i, (lo, hi) in enumerate(zip(starts.tolist(), stops.tolist(), strict=True)):
        left = values[i - 1] if i > 0 else None
        right = values[i + 1] if i + 1 < len(values) else None
        if values[i] == "X" or hi - lo >= needed or "X" not in (left, right):
            continue
        other = right if left == "X" else left
        shapes[lo:hi] = other if other is not None else "X"


def _check_times(times: np.ndarray, n: int) -> np.ndarray:
    t = np.asarray(times, dtype=np.float64)
    if t.shape != (n,):
        raise InputShapeError(f"times must be ({n},) for {n} frames, got {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0) or (n and t[0] < 0):
        raise InputShapeError("frame times must be finite, >= 0 and increasing")
    return t


def cues_from_frames(
    shapes: np.ndarray, times: np.ndarray, *, duration: float | None = None, idle: str = "X"
) -> list[MouthCue]:
    """Merge per-frame shapes into Rhubarb's cues covering ``[0, duration]`` (the module docstring's rule).

    ``duration`` (seconds) is truncated to centiseconds as Rhubarb truncates the recording's; by default it is half
    a frame after the last frame. Without frames the result is Rhubarb's for an empty recording: one zero-length
    ``idle`` cue at 0.
    """
    labels = np.asarray(shapes)
    t = _check_times(times, len(labels))
    if duration is None:
        step = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
        duration = float(t[-1] + step / 2) if len(t) else 0.0
    if not (math.isfinite(duration) and duration >= 0):
        raise InputShapeError(f"duration must be finite and >= 0, got {duration}")
    end_cs = int(math.floor(duration * 100 + 1e-6))
    if len(t) == 0 or end_cs == 0:
        return [MouthCue(0.0, 0.0, idle)]  # Rhubarb's cue for an empty animation
    bounds = np.concatenate([[0.0], 0.5 * (t[1:] + t[:-1]), [np.inf]])
    bounds_cs = np.minimum(np.round(bounds * 100), end_cs).astype(np.int64)
    starts: list[int] = []
    ends: list[int] = []
    values: list[str] = []
    for i, value in enumerate(labels.tolist()):
        lo, hi = int(bounds_cs[i]), int(bounds_cs[i + 1])
        if hi <= lo:
            continue
        if values and values[-1] == value:
            ends[-1] = hi
        else:
            starts.append(lo)
            ends.append(hi)
            values.append(str(value))
    if not values:  # every frame beyond the duration
        return [MouthCue(0.0, end_cs / 100, idle)]
    ends[-1] = end_cs
    return [MouthCue(lo / 100, hi / 100, v) for lo, hi, v in zip(starts, ends, values, strict=True)]


def rhubarb_cues(
    weights: np.ndarray,
    times: np.ndarray,
    *,
    names: Sequence[str] = ARKIT_MOUTH_NAMES,
    duration: float | None = None,
    extended_shapes: str = DEFAULT_EXTENDED,
    hysteresis: float = DEFAULT_HYSTERESIS,
    min_duration: float = DEFAULT_MIN_DURATION,
    pauses: np.ndarray | None = None,
) -> list[MouthCue]:
    """Rhubarb Lip Sync mouth cues from ARKit weights: :func:`frame_shapes` (``pauses`` included), then
    :func:`cues_from_frames`.

    Returns
    -------
    list of MouthCue
        Contiguous from 0 to ``duration`` (centiseconds), neighbours of different shapes, as Rhubarb writes them.
    """
    shapes = frame_shapes(weights, times, names=names, extended_shapes=extended_shapes, hysteresis=hysteresis,
                          min_duration=min_duration, pauses=pauses)  # fmt: skip
    idle = "X" if "X" in extended_shapes else BASIC_OF["X"]
    return cues_from_frames(shapes, times, duration=duration, idle=idle)


def cues_at(cues: Sequence[MouthCue], times: np.ndarray) -> np.ndarray:
    """The shape of ``cues`` at each of ``times`` ``(T,)`` (the last cue's beyond its end): to compare two cue
    tracks frame by frame."""
    t = np.asarray(times, dtype=np.float64)
    if not cues:
        raise InputShapeError("no mouth cues")
    starts = np.array([c.start for c in cues])
    values = np.array([c.value for c in cues])
    idx = np.clip(np.searchsorted(starts, t + 1e-9, side="right") - 1, 0, len(cues) - 1)
    result: np.ndarray = values[idx]
    return result


def oculus_visemes(
    weights: np.ndarray,
    names: Sequence[str] = ARKIT_MOUTH_NAMES,
    *,
    sigma: float = DEFAULT_SIGMA,
    pauses: np.ndarray | None = None,
) -> np.ndarray:
    """Oculus's 15 viseme weights ``(T, 15)`` (:data:`OCULUS_VISEMES` order) in [0, 1], summing to 1 per frame.

    ``sigma`` is the width of each prototype's kernel in feature units (smaller: sharper choices). ``pauses``
    ``(T,)`` bool (:func:`avlips.pauses.pauses_at`): those frames are OVRLipSync's silence, ``sil`` alone, as they are
    Rhubarb's X; None: every frame by its geometry (the streamed frames, which know no pause yet).
    """
    if not (sigma > 0 and math.isfinite(sigma)):
        raise InputShapeError(f"sigma must be positive, got {sigma}")
    f = viseme_features(weights, names)
    logits = -(_distances(f, OCULUS_PROTOTYPES) ** 2) / (2 * sigma**2)
    logits -= logits.max(axis=1, keepdims=True) if len(f) else 0.0
    e = np.exp(logits)
    result: np.ndarray = e / e.sum(axis=1, keepdims=True)
    if pauses is not None:
        pauses = np.asarray(pauses)
        if pauses.dtype != bool or pauses.shape != (len(f),):
            raise InputShapeError(f"pauses must be ({len(f)},) bool, got {pauses.dtype} {pauses.shape}")
        result[pauses] = 0.0
        result[pauses, OCULUS_VISEMES.index("sil")] = 1.0
    return result
