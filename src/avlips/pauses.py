"""Pauses in speech: where Rhubarb Lip Sync puts its idle mouth shape X.

Rhubarb's X is not a lip geometry but a time of the recording: "used for pauses in speech" (its README), given to
every pause of at least 35 cs (shorter ones hold or relax the shape around them; Rhubarb's ``pauseAnimation``).
A frame of the audio is quiet when its MFCC ``c0`` is below the recording's **pause level** (below). As Rhubarb's voice
activity detection does, quiet gaps of at most :data:`MAX_GAP` inside speech are filled and bursts of sound shorter
than :data:`MIN_ACTIVITY` (a click, a breath) dropped, here before the gaps are filled as well as after (Rhubarb's
detector never flags a click as voice; a level does, and two clicks 60 ms apart would otherwise fill into 8 cs of
"speech"); a frame is then in a pause when it lies in a run of quiet frames at least :data:`MIN_PAUSE` long.

``c0`` is the orthonormal DCT's first coefficient of the log mel spectrum (:mod:`avlips.features.audio`):
``sqrt(n_mels)`` times the mean mel band level in dB, so it follows the recording's loudness. The pause level is the
Otsu split of the frames' ``c0`` (the threshold that best separates the two classes of their histogram, pauses and
speech): each recording's own (:func:`recording_pause_level`), so that a recording made quieter or louder than the
training ones still finds its pauses, and where the recording shows no two classes (all speech, all silence, or too
short) the speaker's, fitted at training on the training audio and kept in the model
(:attr:`avlips.model.shape.ShapeTarget.pause_level`). Two classes are there when the split explains at least
:data:`MIN_BIMODALITY` of the variance (Otsu's effectiveness, unit-free: 0.64 for one Gaussian class, 0.75 for a
uniform one, 0.77-0.93 for GRID s1's 360 utterances).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from avlips.errors import InputShapeError

#: Rhubarb's shortest pause that gets X (35 cs); shorter quiet stretches keep the shapes around them.
MIN_PAUSE = 0.35
#: Rhubarb's voice activity: quiet gaps up to 10 cs are filled, sounds shorter than 5 cs dropped.
MAX_GAP = 0.10
MIN_ACTIVITY = 0.05
#: The share of the frames' variance that the split between pauses and speech must explain (see the module docstring).
MIN_BIMODALITY = 0.75
_BINS = 256


def fit_pause_level(c0: Sequence[np.ndarray]) -> float | None:
    """The Otsu split of the frames' ``c0`` (one array per recording), or None if they show no pauses.

    None where the frames have fewer than two distinct finite values (or differ by rounding alone) or the split
    explains less than
    :data:`MIN_BIMODALITY` of their variance (one class: all speech or all silence).
    """
    x = np.concatenate([np.asarray(c, dtype=np.float64).ravel() for c in c0]) if len(c0) else np.empty(0)
    x = x[np.isfinite(x)]
    # a spread below a millionth of the level is rounding, not two classes (digital silence: every frame at the floor)
    if x.size < 2 or not float(np.ptp(x)) > 1e-6 * max(1.0, float(np.max(np.abs(x)))):
        return None
    hist, edges = np.histogram(x, _BINS)
    centres = 0.5 * (edges[1:] + edges[:-1])
    below = np.cumsum(hist)[:-1].astype(np.float64)  # frames at or below each candidate split
    above = x.size - below
    sum_below = np.cumsum(hist * centres)[:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_below = sum_below / below
        mean_above = (float(np.sum(hist * centres)) - sum_below) / above
        between = below * above * (mean_below - mean_above) ** 2 / x.size**2  # Otsu's between-class variance
    between[~np.isfinite(between)] = -1.0
    k = int(np.argmax(between))
    if between[k] < MIN_BIMODALITY * float(x.var()):
        return None
    return float(edges[k + 1])


def speech_level(c0: Sequence[np.ndarray], pause_level: float | None) -> float | None:
    """The median ``c0`` of the frames (one array per recording) above ``pause_level``: how loud the speech is,
    whatever the pauses hold (a gated silence, a noise floor); None without a level or such frames."""
    if pause_level is None:
        return None
    x = np.concatenate([np.asarray(c, dtype=np.float64).ravel() for c in c0]) if len(c0) else np.empty(0)
    x = x[np.isfinite(x) & (x >= pause_level)]
    return float(np.median(x)) if x.size else None


def recording_pause_level(c0: np.ndarray, speaker_level: float) -> float:
    """The pause level of one recording: its own split (:func:`fit_pause_level`), or ``speaker_level`` where it
    shows no two classes."""
    own = fit_pause_level([np.asarray(c0, dtype=np.float64)])
    return own if own is not None else float(speaker_level)


def pause_frames(c0: np.ndarray, level: float, rate: float, *, min_pause: float = MIN_PAUSE) -> np.ndarray:
    """``(T,)`` bool: the audio frames (``c0`` at ``rate`` frames/s) in a run below ``level`` at least ``min_pause``
    seconds long, after Rhubarb's smoothing of voice activity (the module docstring)."""
    c = np.asarray(c0, dtype=np.float64)
    if c.ndim != 1:
        raise InputShapeError(f"c0 must be one value per frame (T,), got {c.shape}")
    if not (np.isfinite(level) and rate > 0 and np.isfinite(min_pause) and min_pause >= 0):
        raise InputShapeError(f"pause level, rate and min_pause must be finite (rate > 0), got {level}, {rate}, "
                              f"{min_pause}")  # fmt: skip
    active = ~(c < level)  # NaN frames are not quiet

    def frames(seconds: float) -> int:
        return max(1, int(np.ceil(seconds * rate - 1e-9)))

    def drop_bursts() -> None:
        for start, stop in _runs(active):
            if stop - start < frames(MIN_ACTIVITY):
                active[start:stop] = False

    # A click or a breath in a pause is no voice, which Rhubarb's voice activity detector (WebRTC's) never flags; a
    # level does: such bursts are dropped before the gaps are filled too, or two of them would join into "speech".
    drop_bursts()
    for start, stop in _runs(~active):  # fill the short gaps in speech (not the recording's ends)
        if 0 < start and stop < len(c) and stop - start <= frames(MAX_GAP):
            active[start:stop] = True
    drop_bursts()
    out = np.zeros(c.shape, dtype=bool)
    for start, stop in _runs(~active):
        if stop - start >= frames(min_pause):
            out[start:stop] = True
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``(start, stop)`` of every run of True in ``mask``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def pauses_at(frames: np.ndarray, rate: float, times: np.ndarray) -> np.ndarray:
    """``(len(times),)`` bool: :func:`pause_frames`' mask at ``times`` (s; the nearest audio frame, none beyond)."""
    f = np.asarray(frames, dtype=bool)
    t = np.asarray(times, dtype=np.float64)
    idx = np.round(t * rate)
    inside = np.isfinite(idx) & (idx >= 0) & (idx < len(f))
    out = np.zeros(t.shape, dtype=bool)
    out[inside] = f[idx[inside].astype(np.int64)]
    return out
