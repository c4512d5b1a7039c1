"""From phonemes to mouth parameters: per-phoneme targets and Cohen-Massaro coarticulation.

Five mouth parameters drive the synthetic face (:data:`PARAM_NAMES`): jaw opening and upper-lip raise in [0, 1],
lip stretch and lip rounding in [0, 1], and the lip-corner position in [-1, 1] (positive down, a frown; negative up,
a smile). Each phoneme has a target for each parameter and a dominance (how strongly it imposes that target on its
neighbours); the trajectory is the dominance-weighted mean of all targets (Cohen & Massaro 1993, "Modeling
coarticulation in synthetic visual speech"), so a /p/ always closes the lips while an /h/ takes its neighbours'
shape. The paper's four lip action units are driven by these parameters (:func:`au_driving_parameters`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from avlips.errors import InputShapeError
from avlips.synth.speech import PAUSE

PARAM_NAMES: tuple[str, ...] = ("jaw_open", "lip_stretch", "lip_round", "upper_lip_raise", "corner_depress")
"""The generator's mouth parameters, the columns of every parameter array."""

PARAM_RANGES: dict[str, tuple[float, float]] = {
    "jaw_open": (0.0, 1.0),
    "lip_stretch": (0.0, 1.0),
    "lip_round": (0.0, 1.0),
    "upper_lip_raise": (0.0, 1.0),
    "corner_depress": (-1.0, 1.0),
}

CORNER = PARAM_NAMES.index("corner_depress")

AU_DRIVERS: tuple[str, ...] = ("upper_lip_raise", "jaw_open", "lip_stretch - 0.5 lip_round", "corner_depress")
"""What drives each action unit of :data:`avlips.features.action_units.AU_NAMES`, in that order (AU0, AU1, AU2, AU4).

The paper's AU2 runs from -0.5 (rounded, a pout) through 0 to 1 (fully stretched), hence stretch minus half the
rounding.
"""

# Targets (jaw, stretch, round, upper-lip raise, corner) of monophthongs and consonants, eSpeak mnemonics.
_VOWELS: dict[str, tuple[float, float, float, float, float]] = {
    "a": (0.75, 0.45, 0.00, 0.15, -0.10),
    "a#": (0.40, 0.20, 0.00, 0.05, 0.00),
    "A:": (0.90, 0.15, 0.05, 0.10, 0.05),
    "@": (0.35, 0.15, 0.00, 0.05, 0.00),
    "3:": (0.35, 0.10, 0.30, 0.05, 0.05),
    "E": (0.60, 0.45, 0.00, 0.12, -0.05),
    "e": (0.45, 0.55, 0.00, 0.12, -0.15),
    "I": (0.30, 0.55, 0.00, 0.10, -0.10),
    "i": (0.25, 0.70, 0.00, 0.12, -0.20),
    "i:": (0.20, 0.80, 0.00, 0.15, -0.25),
    "0": (0.75, 0.00, 0.45, 0.08, 0.10),
    "O:": (0.55, 0.00, 0.65, 0.05, 0.10),
    "O": (0.55, 0.00, 0.60, 0.05, 0.10),
    "o": (0.45, 0.00, 0.70, 0.05, 0.10),
    "U": (0.30, 0.00, 0.65, 0.05, 0.10),
    "u:": (0.20, 0.00, 0.95, 0.05, 0.15),
    "V": (0.55, 0.20, 0.00, 0.08, 0.00),
}
_CONSONANTS: dict[str, tuple[float, float, float, float, float]] = {
    "p": (0.00, 0.10, 0.10, 0.00, 0.00),
    "b": (0.00, 0.10, 0.10, 0.00, 0.00),
    "m": (0.00, 0.10, 0.10, 0.00, 0.00),
    "f": (0.12, 0.25, 0.00, 0.55, 0.00),
    "v": (0.12, 0.25, 0.00, 0.55, 0.00),
    "T": (0.25, 0.30, 0.00, 0.30, 0.00),
    "D": (0.25, 0.30, 0.00, 0.30, 0.00),
    "s": (0.12, 0.55, 0.00, 0.40, -0.10),
    "z": (0.12, 0.55, 0.00, 0.40, -0.10),
    "S": (0.15, 0.05, 0.60, 0.45, 0.05),
    "Z": (0.15, 0.05, 0.60, 0.45, 0.05),
    "tS": (0.15, 0.05, 0.60, 0.45, 0.05),
    "dZ": (0.15, 0.05, 0.60, 0.45, 0.05),
    "t": (0.25, 0.30, 0.00, 0.15, 0.00),
    "d": (0.25, 0.30, 0.00, 0.15, 0.00),
    "n": (0.22, 0.30, 0.00, 0.10, 0.00),
    "l": (0.30, 0.30, 0.00, 0.12, 0.00),
    "k": (0.30, 0.20, 0.00, 0.10, 0.00),
    "g": (0.30, 0.20, 0.00, 0.10, 0.00),
    "N": (0.30, 0.20, 0.00, 0.08, 0.00),
    "h": (0.35, 0.20, 0.00, 0.08, 0.00),
    "r": (0.20, 0.05, 0.45, 0.12, 0.05),
    "w": (0.10, 0.00, 0.95, 0.05, 0.10),
    "j": (0.15, 0.60, 0.00, 0.15, -0.15),
    "?": (0.20, 0.20, 0.00, 0.05, 0.00),
    PAUSE: (0.00, 0.00, 0.00, 0.00, 0.00),
}
# Diphthongs (and triphthongs) glide from their first part to their second over the segment.
_GLIDES: dict[str, tuple[str, ...]] = {
    "aI": ("a", "I"),
    "aU": ("a", "U"),
    "eI": ("e", "I"),
    "oU": ("@", "U"),
    "OI": ("O", "I"),
    "i@": ("i:", "@"),
    "e@": ("E", "@"),
    "o@": ("O:", "@"),
    "O@": ("O:", "@"),
    "U@": ("U", "@"),
    "A@": ("A:", "@"),
    "I@": ("I", "@"),
    "aI@": ("a", "I", "@"),
    "aU@": ("a", "U", "@"),
    "@L": ("@", "l"),
    "@5": ("@", "l"),
    "3": ("@",),
    "aa": ("A:",),
    "IR": ("I",),
    "VR": ("V",),
}
# Dominance per parameter (jaw, stretch, round, raise, corner): how hard a segment holds its target.
_STRONG_LIPS = {"p": (5.0, 1.5, 1.5, 3.0, 1.0), "b": (5.0, 1.5, 1.5, 3.0, 1.0), "m": (5.0, 1.5, 1.5, 3.0, 1.0)}
_DOMINANCE: dict[str, tuple[float, float, float, float, float]] = {
    **_STRONG_LIPS,
    "f": (3.00, 1.50, 1.50, 3.00, 1.00),
    "v": (3.00, 1.50, 1.50, 3.00, 1.00),
    "w": (2.00, 3.00, 4.00, 1.00, 1.00),
    "S": (1.00, 2.00, 2.00, 1.50, 1.00),
    "Z": (1.00, 2.00, 2.00, 1.50, 1.00),
    "tS": (1.00, 2.00, 2.00, 1.50, 1.00),
    "dZ": (1.00, 2.00, 2.00, 1.50, 1.00),
    "r": (0.80, 1.20, 1.50, 0.12, 0.80),
    "s": (1.20, 1.20, 1.00, 1.20, 1.00),
    "z": (1.20, 1.20, 1.00, 1.20, 1.00),
    "t": (0.70, 0.30, 0.30, 0.15, 0.40),
    "d": (0.70, 0.30, 0.30, 0.15, 0.40),
    "n": (0.70, 0.30, 0.30, 0.10, 0.40),
    "l": (0.70, 0.30, 0.30, 0.12, 0.40),
    "k": (0.50, 0.30, 0.30, 0.10, 0.30),
    "g": (0.50, 0.30, 0.30, 0.10, 0.30),
    "N": (0.50, 0.30, 0.30, 0.08, 0.30),
    "h": (0.20, 0.20, 0.20, 0.08, 0.20),
    "?": (0.30, 0.30, 0.30, 0.05, 0.30),
    PAUSE: (1.0, 1.0, 1.0, 1.0, 1.0),
}
_VOWEL_DOMINANCE = (1.0, 1.0, 1.0, 1.0, 1.0)
_CONSONANT_DOMINANCE = (0.8, 0.6, 0.6, 0.6, 0.6)
_DEFAULT_TARGET = _VOWELS["@"]


@dataclass(frozen=True)
class Segment:
    """One articulatory segment: a phoneme, or one part of a diphthong, with its target and dominance."""

    label: str
    start: float
    end: float
    target: np.ndarray  # (5,)
    dominance: np.ndarray  # (5,)
    time_constant: float  # seconds: how fast its dominance decays outside the segment


def phoneme_segments(phonemes: Sequence[str], starts: np.ndarray, ends: np.ndarray) -> list[Segment]:
    """Turn timed phonemes into articulatory segments, splitting diphthongs into their parts.

    Unknown mnemonics get a neutral vowel target (schwa) with weak dominance, so new espeak-ng phonemes never fail.
    """
    if not (len(phonemes) == len(starts) == len(ends)):
        raise InputShapeError(f"{len(phonemes)} phonemes but {len(starts)} starts and {len(ends)} ends")
    segs: list[Segment] = []
    for label, t0, t1 in zip(phonemes, np.asarray(starts, float), np.asarray(ends, float), strict=True):
        if t1 <= t0:
            continue
        parts = _GLIDES.get(label, (label,))
        edges = np.linspace(t0, t1, len(parts) + 1)
        for part, a, b in zip(parts, edges[:-1], edges[1:], strict=True):
            if part in _VOWELS:
                target, dom, tau = _VOWELS[part], _VOWEL_DOMINANCE, 0.07
            elif part in _CONSONANTS:
                target, dom = _CONSONANTS[part], _DOMINANCE.get(part, _CONSONANT_DOMINANCE)
                # Closures and pauses hold hard but briefly; other consonants spread a little further.
                tau = 0.03 if part == PAUSE or part in _STRONG_LIPS else 0.04
            else:
                target, dom, tau = _DEFAULT_TARGET, (0.5,) * 5, 0.06
            segs.append(Segment(label, float(a), float(b), np.asarray(target, float), np.asarray(dom, float), tau))
    return segs


def mouth_trajectory(
    phonemes: Sequence[str],
    starts: np.ndarray,
    ends: np.ndarray,
    times: np.ndarray,
    *,
    rng: np.random.Generator | None = None,
    variability: float = 1.0,
) -> np.ndarray:
    """Mouth parameters at ``times`` for a timed phoneme sequence, with Cohen-Massaro coarticulation.

    Each segment s has a target T_s and dominance D_s(t) = a_s exp(-d_s(t) / tau_s), d_s(t) the distance from t to
    the segment's core (its middle 80%); each parameter is sum_s D_s(t) T_s / sum_s D_s(t). The result is smoothed
    with a 15 ms Gaussian on a 1 ms grid (muscles do not jump) before being read at ``times``.

    Parameters
    ----------
    phonemes, starts, ends :
        Timed phonemes, as in :class:`avlips.synth.speech.Speech`.
    times : numpy.ndarray
        ``(T,)`` seconds at which to return the parameters (video frame times).
    rng : numpy.random.Generator, optional
        Source of speaker variability: per-utterance gains on each parameter and per-segment target jitter. Without
        it the trajectory is the canonical one.
    variability : float
        Scale of that variability (0 turns it off).

    Returns
    -------
    numpy.ndarray
        ``(T, 5)`` float64, columns :data:`PARAM_NAMES`, each inside :data:`PARAM_RANGES`.
    """
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1:
        raise InputShapeError(f"times must be 1-D, got shape {times.shape}")
    segs = phoneme_segments(phonemes, starts, ends)
    if not segs:
        raise InputShapeError("no phoneme segment of positive length")
    lo = min(float(times.min(initial=0.0)), segs[0].start)
    hi = max(float(times.max(initial=0.0)), segs[-1].end)
    grid = np.arange(lo - 0.05, hi + 0.05, 0.001)
    targets = np.stack([s.target for s in segs])  # (S, 5)
    if rng is not None and variability > 0:
        gains = 1.0 + variability * rng.uniform(-0.15, 0.15, size=(1, 5))
        jitter = variability * rng.normal(0.0, 0.04, size=targets.shape)
        is_pause = np.array([s.label == PAUSE for s in segs])
        targets = np.where(is_pause[:, None], targets, targets * gains + jitter)
    num = np.zeros((grid.size, 5))
    den = np.zeros((grid.size, 5))
    for s, target in zip(segs, targets, strict=True):
        centre, half = 0.5 * (s.start + s.end), 0.4 * (s.end - s.start)
        dist = np.maximum(np.abs(grid - centre) - half, 0.0)
        d = np.exp(-dist / s.time_constant)[:, None] * s.dominance[None, :]
        num += d * target
        den += d
    dense = gaussian_filter1d(num / np.maximum(den, 1e-12), sigma=15.0, axis=0, mode="nearest")
    out = np.stack([np.interp(times, grid, dense[:, k]) for k in range(5)], axis=1)
    return clip_parameters(out)


def expression_drift(times: np.ndarray, rng: np.random.Generator, *, amplitude: float = 0.6) -> np.ndarray:
    """A slow smile or frown over an utterance: what the lip corners do besides speaking.

    ``a (1 - cos(2 pi f t)) / 2`` with ``a`` uniform in ``[-amplitude, amplitude]`` (negative: smile) and ``f``
    uniform in 0.25-0.6 Hz; it starts at 0, so the neutral frames at the start of a clip stay neutral. Added to the
    ``corner_depress`` parameter, it lets the corners move independently of the articulation (whose corner targets
    follow the lip spreading of the vowels).

    Returns
    -------
    numpy.ndarray
        ``(T,)`` offsets for ``corner_depress``.
    """
    a = rng.uniform(-amplitude, amplitude)
    f = rng.uniform(0.25, 0.6)
    return np.asarray(a * 0.5 * (1.0 - np.cos(2 * np.pi * f * np.asarray(times, dtype=np.float64))))


def clip_parameters(params: np.ndarray) -> np.ndarray:
    """Clip ``(T, 5)`` mouth parameters into :data:`PARAM_RANGES`."""
    lo = np.array([PARAM_RANGES[n][0] for n in PARAM_NAMES])
    hi = np.array([PARAM_RANGES[n][1] for n in PARAM_NAMES])
    return np.clip(params, lo, hi)


def au_driving_parameters(params: np.ndarray) -> np.ndarray:
    """The value each of the paper's four lip AUs should follow, from ``(T, 5)`` mouth parameters.

    Returns ``(T, 4)`` in the order of ``avlips.features.action_units.AU_NAMES``: upper-lip raise (AU0), jaw
    opening (AU1), stretch minus half the rounding (AU2, -0.5 = pout, 1 = full stretch), corner depression (AU4).
    See :data:`AU_DRIVERS`.
    """
    p = np.asarray(params, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != len(PARAM_NAMES):
        raise InputShapeError(f"mouth parameters must be (T, {len(PARAM_NAMES)}), got shape {p.shape}")
    idx = {n: i for i, n in enumerate(PARAM_NAMES)}
    return np.stack(
        [
            p[:, idx["upper_lip_raise"]],
            p[:, idx["jaw_open"]],
            p[:, idx["lip_stretch"]] - 0.5 * p[:, idx["lip_round"]],
            p[:, idx["corner_depress"]],
        ],
        axis=1,
    )
