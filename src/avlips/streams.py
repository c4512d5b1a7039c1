"""Streams, their dynamic features, and putting them on one clock.

A stream is a time-major ``(T, D)`` float64 array with a frame rate carried beside it. With dynamic features it is
laid out window-major, ``[static | delta | delta-delta]``, each block ``D`` wide (nnmnkwii's convention).

Windows are ``(left, right, coefficients)`` triples, as in nnmnkwii: the window value at frame ``t`` is
``sum_k coefficients[k] * x[t - left + k]``. There is one definition of the edges, shared by :func:`apply_windows`
and the matrix :func:`window_matrix` used by MLPG: frames outside ``[0, T)`` are zero. So ``Y = W y`` holds exactly,
edges included. Streams are mean-normalised before their deltas are taken, so zero beyond the edges is the mean.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from avlips.errors import InputShapeError

if TYPE_CHECKING:
    import scipy.sparse as sp

Window = tuple[int, int, np.ndarray]

STATIC_WINDOW: Window = (0, 0, np.array([1.0]))
#: The paper's delta: 1/2 (x[t+1] - x[t-1]).
DELTA_WINDOW: Window = (1, 1, np.array([-0.5, 0.0, 0.5]))
#: The paper's delta-delta: x[t+1] - 2 x[t] + x[t-1].
DELTA2_WINDOW: Window = (1, 1, np.array([1.0, -2.0, 1.0]))

STATIC_DELTA: tuple[Window, ...] = (STATIC_WINDOW, DELTA_WINDOW)
STATIC_DELTA_DELTA2: tuple[Window, ...] = (STATIC_WINDOW, DELTA_WINDOW, DELTA2_WINDOW)


@dataclass(frozen=True)
class StreamSpec:
    """A named stream: its static dimension and the windows that give its dynamic features."""

    name: str
    static_dim: int
    windows: tuple[Window, ...]

    @property
    def dim(self) -> int:
        """Width of the stream with its dynamic features."""
        return self.static_dim * len(self.windows)


def default_streams(n_mfcc: int = 13, n_lips: int = 20) -> tuple[StreamSpec, ...]:
    """The paper's streams: MFCC + delta + delta-delta (39), 4 lip AUs with both (12), lips PCA + delta (40)."""
    return (
        StreamSpec("mfcc", n_mfcc, STATIC_DELTA_DELTA2),
        StreamSpec("au", 4, STATIC_DELTA_DELTA2),
        StreamSpec("lips", n_lips, STATIC_DELTA),
    )


INPUT_STREAMS = ("mfcc", "au")
OUTPUT_STREAM = "lips"


@dataclass(frozen=True)
class JointLayout:
    """Where each stream sits in the joint frame vector ``[mfcc | au | lips]``."""

    streams: tuple[StreamSpec, ...]

    @property
    def dim(self) -> int:
        return sum(s.dim for s in self.streams)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.streams)

    def spec(self, name: str) -> StreamSpec:
        for s in self.streams:
            if s.name == name:
                return s
        raise KeyError(f"no stream {name!r}; streams are {self.names}")

    def slice(self, name: str) -> slice:
        start = 0
        for s in self.streams:
            if s.name == name:
                return slice(start, start + s.dim)
            start += s.dim
        raise KeyError(f"no stream {name!r}; streams are {self.names}")

    def indices(self, names: Sequence[str]) -> np.ndarray:
        """Column indices of the named streams, in layout order."""
        return np.concatenate([np.arange(self.dim)[self.slice(n)] for n in self.names if n in names])

    def stack(self, parts: Mapping[str, np.ndarray]) -> np.ndarray:
        """Concatenate per-stream arrays (each with its dynamic features) into joint frames."""
        arrays = [np.asarray(parts[s.name], dtype=np.float64) for s in self.streams]
        lengths = {a.shape[0] for a in arrays}
        if len(lengths) != 1:
            raise InputShapeError(f"streams have different lengths {sorted(lengths)}")
        for s, a in zip(self.streams, arrays, strict=True):
            if a.ndim != 2 or a.shape[1] != s.dim:
                raise InputShapeError(f"stream {s.name!r} must be (T, {s.dim}), got {a.shape}")
        return np.concatenate(arrays, axis=1)


#: The furthest a window may reach on either side, in frames (at 200 frames per second, a quarter of a second). The
#: paper's windows reach 1; MLPG's work grows with the square of the reach, so a model file asking for more is refused
#: before anything is allocated or solved.
MAX_WINDOW_REACH = 50
#: The most windows a stream may have (static, delta, delta-delta... ; the paper uses 2 or 3; the speech context of
#: :class:`avlips.model.context.SpeechContext` is one shift window per stacked frame).
MAX_WINDOWS = 32


def check_windows(windows: Sequence[Window], *, what: str = "windows") -> tuple[Window, ...]:
    """The windows as ``(int, int, float64 coefficients)`` triples, or :class:`InputShapeError` naming ``what``.

    A window is valid when ``0 <= left, right <= MAX_WINDOW_REACH``, its coefficients are ``left + right + 1``
    finite numbers, and there are between 1 and :data:`MAX_WINDOWS` windows. Every user of windows (the dynamic
    features, ``W``, MLPG, MCTE, streaming, the model file's layout) checks them here.
    """
    try:
        n = len(windows)
    except TypeError as exc:
        raise InputShapeError(f"{what}: expected a sequence of (left, right, coefficients) windows") from exc
    if n == 0:
        raise InputShapeError(f"{what}: at least one window is needed")
    if n > MAX_WINDOWS:
        raise InputShapeError(f"{what}: {n} windows; at most {MAX_WINDOWS} are supported")
    out = []
    for w in windows:
        try:
            left_raw, right_raw, coef_raw = w
            left, right = int(left_raw), int(right_raw)
            integral = left == left_raw and right == right_raw
        except (TypeError, ValueError, OverflowError) as exc:
            raise InputShapeError(f"{what}: a window must be (left, right, coefficients), got {w!r:.80}") from exc
        if not integral or not (0 <= left <= MAX_WINDOW_REACH and 0 <= right <= MAX_WINDOW_REACH):
            raise InputShapeError(
                f"{what}: window reach ({left_raw!r:.20}, {right_raw!r:.20}) must be whole numbers of frames from 0 "
                f"to {MAX_WINDOW_REACH}"
            )
        try:
            coef = np.array(coef_raw, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputShapeError(f"{what}: window ({left}, {right}) coefficients are not numbers") from exc
        if coef.shape != (left + right + 1,):
            raise InputShapeError(
                f"{what}: window ({left}, {right}, {np.shape(coef)} coefficients) must have left + right + 1 "
                "coefficients"
            )
        if not np.all(np.isfinite(coef)):
            raise InputShapeError(f"{what}: window ({left}, {right}) coefficients hold NaN or infinite values")
        out.append((left, right, coef))
    return tuple(out)


def apply_windows(x: np.ndarray, windows: Sequence[Window]) -> np.ndarray:
    """Static and dynamic features ``[w_0 x | w_1 x | ...]`` of a ``(T, D)`` array; zero beyond the edges.

    Equal to ``nnmnkwii.preprocessing.delta_features`` and to ``window_matrix(T, windows) @ x`` per dimension.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise InputShapeError(f"expected a (T, D) array, got shape {x.shape}")
    return apply_checked_windows(x, check_windows(windows))


def apply_checked_windows(x: np.ndarray, windows: Sequence[Window]) -> np.ndarray:
    """:func:`apply_windows` of a ``(T, D)`` float64 array and windows already checked by :func:`check_windows`.

    For callers that apply the same windows many times (MCTE's gradients); the arithmetic is that of
    :func:`apply_windows` (which calls this), so the results are the same to the bit.
    """
    T, D = x.shape
    out = np.zeros((T, D * len(windows)))
    for i, (left, _right, coef) in enumerate(windows):
        block = out[:, i * D : (i + 1) * D]
        for k, c in enumerate(coef):
            if c == 0.0:
                continue
            shift = k - left  # this coefficient multiplies x[t + shift]
            if abs(shift) >= T:
                continue  # it reaches past the stream from every frame: zero (and the slices below would misfit)
            src = x[shift:] if shift >= 0 else x[: T + shift]
            # 1.0 * x is x to the bit: no product to compute for the static window
            block[max(-shift, 0) : T - max(shift, 0)] += src if c == 1.0 else c * src
    return out


def window_matrix(T: int, windows: Sequence[Window]) -> sp.csr_matrix:
    """The paper's W for one dimension: ``(T * n_windows, T)``, rows frame-major (frame t, window i at t*n + i)."""
    windows = check_windows(windows)
    n = len(windows)
    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []
    for t in range(T):
        for i, (left, _right, coef) in enumerate(windows):
            for k, c in enumerate(coef):
                j = t + k - left
                if 0 <= j < T and c != 0.0:
                    rows.append(t * n + i)
                    cols.append(j)
                    vals.append(float(c))
    import scipy.sparse as sp  # (only the tests and dense references build W; conversion never does)

    return sp.csr_matrix((vals, (rows, cols)), shape=(T * n, T))


def check_finite(name: str, x: np.ndarray) -> None:
    """Raise :class:`InputShapeError` naming ``name`` when ``x`` holds NaN or inf."""
    if not np.all(np.isfinite(x)):
        bad = int(np.size(x) - np.count_nonzero(np.isfinite(x)))
        raise InputShapeError(f"{name} holds {bad} NaN or infinite values")


def hermite_tangents(values: np.ndarray, times: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Tangents of the local cubic interpolant at each frame, ``(T, D)``: a frame's central difference.

    ``(x[i+1] - x[i-1]) / (t[i+1] - t[i-1])`` (Catmull-Rom's), one-sided where a neighbour is missing (the ends) or
    not ``valid`` (a frame without a face: its value is a filler), 0 where both are. So a tangent depends only on
    the valid frames next to it, and a streaming interpolant with one more frame of look-ahead gives the same numbers.
    """
    T = values.shape[0]
    ok = np.ones(T, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    prev_ok = np.zeros(T, dtype=bool)
    next_ok = np.zeros(T, dtype=bool)
    prev_ok[1:] = ok[:-1]
    next_ok[:-1] = ok[1:]
    lo = np.where(prev_ok, np.arange(T) - 1, np.arange(T))
    hi = np.where(next_ok, np.arange(T) + 1, np.arange(T))
    span = times[hi] - times[lo]
    out = np.zeros_like(values)
    has = span > 0
    out[has] = (values[hi[has]] - values[lo[has]]) / span[has, None]
    return out


def resample_to_times(
    values: np.ndarray,
    times: np.ndarray,
    target_times: np.ndarray,
    *,
    kind: str = "linear",
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Interpolation of ``(T, D)`` frames taken at ``times`` onto ``target_times`` (held at the ends).

    This is how AUs and eigenlips (25 fps video) are put on the MFCC clock (200 fps). ``kind="linear"`` is the
    paper's (``np.interp``); its delta is then constant between video frames and its delta-delta a train of spikes
    at them. ``kind="cubic"`` is the cubic Hermite interpolant with :func:`hermite_tangents` (``valid`` marks the
    frames whose values are real): continuous with its first derivative, local (a value depends on the two frames
    around it and their neighbours), and equal to the linear one on straight lines.
    """
    values = np.asarray(values, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    target_times = np.asarray(target_times, dtype=np.float64)
    if values.ndim != 2 or times.shape != (values.shape[0],):
        raise InputShapeError(f"values {values.shape} and times {times.shape} do not match")
    if values.shape[0] == 0:
        raise InputShapeError("cannot resample an empty stream")
    if np.any(np.diff(times) <= 0):
        raise InputShapeError("frame times must increase strictly")
    if kind == "linear" or values.shape[0] == 1:
        out = np.empty((len(target_times), values.shape[1]))
        for d in range(values.shape[1]):
            out[:, d] = np.interp(target_times, times, values[:, d])
        return out
    if kind != "cubic":
        raise InputShapeError(f"unknown interpolation {kind!r}; use 'linear' or 'cubic'")
    m = hermite_tangents(values, times, valid)
    t = np.clip(target_times, times[0], times[-1])  # held at the ends
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    h = times[i + 1] - times[i]
    s = ((t - times[i]) / h)[:, None]
    s2, s3 = s * s, s * s * s
    return (
        (2 * s3 - 3 * s2 + 1) * values[i]
        + (s3 - 2 * s2 + s) * h[:, None] * m[i]
        + (-2 * s3 + 3 * s2) * values[i + 1]
        + (s3 - s2) * h[:, None] * m[i + 1]
    )


def frame_times(n_frames: int, rate: float, offset: float = 0.0) -> np.ndarray:
    """Times in seconds of ``n_frames`` frames at ``rate`` frames per second, the first at ``offset``."""
    return offset + np.arange(n_frames, dtype=np.float64) / rate


def resample_trajectory(
    trajectory: np.ndarray, rate: float, target_times: np.ndarray, *, start: float = 0.0
) -> np.ndarray:
    """A ``(T, K)`` trajectory at ``rate`` frames per second (frame t at ``start + t / rate`` s), at ``target_times``.

    Linear interpolation (:func:`resample_to_times`), held at the ends.
    """
    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim != 2 or traj.shape[0] == 0:
        raise InputShapeError(f"a trajectory must be a non-empty (T, K) array, got {traj.shape}")
    check_finite("the lips trajectory", traj)
    if traj.shape[0] == 1:
        return np.repeat(traj, len(target_times), axis=0)
    return resample_to_times(traj, frame_times(traj.shape[0], rate, start), np.asarray(target_times, float))


def on_screen(times: np.ndarray, video_times: np.ndarray, period: float) -> np.ndarray:
    """``(len(times),)`` bool: the times a frame of the video is on screen, from a period before its first frame's
    time to a period after its last's (a speech track longer than the video has no face beyond it)."""
    vt = np.asarray(video_times, dtype=np.float64)
    if vt.size == 0:
        return np.zeros(np.shape(times), dtype=bool)
    eps = 1e-9
    return (times > vt[0] - period - eps) & (times < vt[-1] + period - eps)
