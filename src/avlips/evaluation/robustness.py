"""The conditions of the robustness test: noisy speech at a given SNR, and face tracking lost in bursts.

The paper motivates A/V input by speech-to-lips conversion not being robust to noise, while tracked AUs are not
affected by it (Section I). These functions degrade only the test utterances of a fold: noise is added to the
waveform (the MFCCs are then extracted again from the noisy audio), and face loss is a per-frame mask on which the
converter falls back from speech+AU to speech.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from avlips.errors import InputShapeError

#: SNRs of the noise conditions, in dB.
SNRS_DB: tuple[float, ...] = (20.0, 10.0, 5.0, 0.0)
#: Shares of test frames on which the face is lost.
LOST_SHARES: tuple[float, ...] = (0.1, 0.3, 0.6)
NOISE_KINDS: tuple[str, ...] = ("white", "babble")


def signal_power(x: np.ndarray) -> float:
    """Mean square of a waveform."""
    x = np.asarray(x, dtype=np.float64)
    return float(np.mean(x * x)) if x.size else 0.0


def mix_at_snr(clean: np.ndarray, noise: np.ndarray, snr_db: float) -> np.ndarray:
    """Add ``noise`` to ``clean`` scaled so that ``10 log10(P_clean / P_noise) = snr_db`` over the whole signal.

    Parameters
    ----------
    clean, noise
        Waveforms of the same length (``noise`` is not modified).
    snr_db
        Target signal-to-noise ratio in dB.

    Returns
    -------
    numpy.ndarray
        ``clean + g * noise`` as float64; not clipped (MFCCs do not need [-1, 1]).
    """
    clean = np.asarray(clean, dtype=np.float64)
    noise = np.asarray(noise, dtype=np.float64)
    if clean.shape != noise.shape or clean.ndim != 1:
        raise InputShapeError(f"clean {clean.shape} and noise {noise.shape} must be 1-D and of the same length")
    pc, pn = signal_power(clean), signal_power(noise)
    if pc <= 0 or pn <= 0:
        raise InputShapeError("cannot set an SNR with a silent signal or silent noise")
    gain = np.sqrt(pc / (pn * 10.0 ** (snr_db / 10.0)))
    return clean + gain * noise


def white_noise(n: int, rng: np.random.Generator) -> np.ndarray:
    """Gaussian white noise of ``n`` samples, unit variance."""
    return rng.standard_normal(n)


def babble_noise(n: int, sources: Sequence[np.ndarray], rng: np.random.Generator, *, talkers: int = 6) -> np.ndarray:
    """Babble: the sum of ``talkers`` speech waveforms, each at unit power, at random offsets, looped to ``n``.

    Parameters
    ----------
    n
        Samples wanted.
    sources
        Speech waveforms to draw from (other utterances, never the one being degraded: the caller chooses them).
    rng
        Picks the talkers and their offsets.
    talkers
        How many voices overlap (fewer if fewer sources are given).

    Returns
    -------
    numpy.ndarray
        ``(n,)`` float64.
    """
    usable = [np.asarray(s, dtype=np.float64) for s in sources if np.size(s) > 0 and signal_power(s) > 0]
    if not usable:
        raise InputShapeError("babble needs at least one non-silent source waveform")
    k = min(talkers, len(usable))
    out = np.zeros(n)
    for i in rng.choice(len(usable), size=k, replace=False):
        s = usable[int(i)] / np.sqrt(signal_power(usable[int(i)]))
        start = int(rng.integers(len(s)))
        idx = (start + np.arange(n)) % len(s)
        out += s[idx]
    return out


def burst_mask(n: int, share: float, rng: np.random.Generator, *, mean_burst: float = 8.0) -> np.ndarray:
    """A boolean mask of ``n`` frames with ``round(share * n)`` of them True, in bursts of consecutive frames.

    The lost frames are split into ``max(1, round(lost / mean_burst))`` bursts of random (positive) lengths, and the
    kept frames into the gaps between and around them, so the share is exact and the bursts never touch.

    Parameters
    ----------
    n
        Number of frames (video frames: the tracker loses whole frames).
    share
        Fraction of frames lost, in [0, 1].
    rng
        Source of the burst lengths and positions.
    mean_burst
        Mean length of a burst in frames (8 video frames are 0.32 s at 25 fps).

    Returns
    -------
    numpy.ndarray
        ``(n,)`` bool, True where the face is lost.
    """
    if not 0.0 <= share <= 1.0:
        raise InputShapeError(f"share of lost frames must be in [0, 1], got {share}")
    lost = int(round(share * n))
    mask = np.zeros(n, dtype=bool)
    if lost == 0:
        return mask
    if lost == n:
        mask[:] = True
        return mask
    kept = n - lost
    # bursts must be separated by at least one kept frame
    n_bursts = int(min(max(1, round(lost / mean_burst)), lost, kept + 1))
    lengths = _composition(lost, n_bursts, rng, minimum=1)
    inner = n_bursts - 1  # gaps between bursts need at least one kept frame each
    gaps = _composition(kept - inner, n_bursts + 1, rng, minimum=0)
    gaps[1:-1] += 1
    pos = 0
    for i in range(n_bursts):
        pos += int(gaps[i])
        mask[pos : pos + int(lengths[i])] = True
        pos += int(lengths[i])
    return mask


def _composition(total: int, parts: int, rng: np.random.Generator, *, minimum: int) -> np.ndarray:
    """``parts`` integers >= ``minimum`` summing to ``total``, uniformly random among such compositions."""
    free = total - parts * minimum
    if free < 0:
        raise InputShapeError(f"cannot split {total} into {parts} parts of at least {minimum}")
    cuts = np.sort(rng.choice(free + parts - 1, size=parts - 1, replace=False)) if parts > 1 else np.array([], int)
    edges = np.concatenate([[-1], cuts, [free + parts - 1]])
    return np.diff(edges) - 1 + minimum


def frames_from_video_mask(video_mask: np.ndarray, video_times: np.ndarray, frame_times: np.ndarray) -> np.ndarray:
    """Carry a per-video-frame mask onto feature frames at ``frame_times`` (seconds) by the nearest video frame.

    Parameters
    ----------
    video_mask
        ``(Tv,)`` bool.
    video_times
        ``(Tv,)`` increasing times of the video frames in seconds.
    frame_times
        ``(T,)`` times of the feature frames on the same clock.

    Returns
    -------
    numpy.ndarray
        ``(T,)`` bool.
    """
    video_mask = np.asarray(video_mask, dtype=bool)
    video_times = np.asarray(video_times, dtype=np.float64)
    t = np.asarray(frame_times, dtype=np.float64)
    if video_mask.shape != video_times.shape or video_mask.ndim != 1 or video_mask.size == 0:
        raise InputShapeError(f"video mask {video_mask.shape} and times {video_times.shape} do not match")
    if len(video_times) == 1:
        return np.full(t.shape, bool(video_mask[0]))
    right = np.clip(np.searchsorted(video_times, t), 1, len(video_times) - 1)
    left = right - 1
    nearest = np.where(np.abs(t - video_times[left]) <= np.abs(video_times[right] - t), left, right)
    return video_mask[nearest]
