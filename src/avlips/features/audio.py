"""The audio stream: 13 MFCCs every 5 ms from a 20 ms window (the paper's Section IV), statics only.

Framing
    Audio is first resampled to ``config.sample_rate`` (mono). Frame ``t`` is a ``config.window_ms`` Hann window
    (zero-padded to the next power of two for the FFT) centred on sample ``t * hop_length``, i.e. at
    ``t / config.frame_rate`` seconds from the first sample; the signal is padded with zeros at both ends
    (librosa's ``center=True``, ``pad_mode="constant"``), so there are ``1 + N // hop_length`` frames for ``N``
    samples and the first frame is centred on the first sample.

Cepstra
    Power spectrum -> ``config.n_mels`` mel bands (Slaney mel scale and area normalisation, librosa's defaults)
    between ``config.fmin`` and ``config.fmax`` -> ``10 log10(max(power, 1e-10))`` -> orthonormal DCT-II, the first
    ``config.n_mfcc`` coefficients (c0 included). The power floor is fixed (not relative to the loudest frame, unlike
    librosa's default ``top_db=80``), so a frame's features do not depend on the rest of the utterance, and digital
    silence gives finite values.

The computation is librosa's (``librosa.feature.mfcc`` on ``librosa.feature.melspectrogram`` with these settings:
the tests check agreement to 1e-9), written out in numpy: importing librosa and compiling its numba functions costs
several seconds in every new process, longer than extracting a GRID clip.

Dynamic features (delta, delta-delta) are added later, after normalisation, by :func:`avlips.streams.apply_windows`.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from avlips.errors import FeatureError, InputShapeError
from avlips.features.config import FeatureConfig
from avlips.media import Audio, resample_audio

#: Power floor before the logarithm (-100 dB): digital silence gives finite cepstra.
POWER_FLOOR = 1e-10


def _n_fft(win_length: int) -> int:
    """The FFT size of a window: the next power of two."""
    return 1 << max(0, int(win_length - 1).bit_length())


@dataclass(frozen=True)
class MfccParams:
    """The analysis settings of :func:`mfcc` in samples (librosa's names); :meth:`from_config` gives those it uses.

    The streaming MFCC (:class:`avlips.streaming.mfcc.StreamingMFCC`) is built from these, so both analyses frame
    and filter the signal the same way.
    """

    sample_rate: int
    n_mfcc: int
    n_fft: int
    hop_length: int
    win_length: int
    n_mels: int
    fmin: float
    fmax: float | None
    window: str = "hann"
    power_floor: float = POWER_FLOOR

    @classmethod
    def from_config(cls, config: FeatureConfig) -> MfccParams:
        """The parameters :func:`mfcc` uses for ``config``."""
        return cls(
            sample_rate=int(config.sample_rate),
            n_mfcc=config.n_mfcc,
            n_fft=_n_fft(config.win_length),
            hop_length=config.hop_length,
            win_length=config.win_length,
            n_mels=config.n_mels,
            fmin=config.fmin,
            fmax=config.fmax,
        )


def _hz_to_mel(hz: np.ndarray) -> np.ndarray:
    """Slaney's mel scale (librosa's default, ``htk=False``): linear below 1 kHz, logarithmic above."""
    f_sp, min_log_hz, min_log_mel, logstep = 200.0 / 3, 1000.0, 15.0, np.log(6.4) / 27.0
    hz = np.asarray(hz, dtype=np.float64)
    mels = hz / f_sp
    return np.where(hz >= min_log_hz, min_log_mel + np.log(np.maximum(hz, min_log_hz) / min_log_hz) / logstep, mels)


def _mel_to_hz(mels: np.ndarray) -> np.ndarray:
    f_sp, min_log_hz, min_log_mel, logstep = 200.0 / 3, 1000.0, 15.0, np.log(6.4) / 27.0
    mels = np.asarray(mels, dtype=np.float64)
    return np.where(mels >= min_log_mel, min_log_hz * np.exp(logstep * (mels - min_log_mel)), f_sp * mels)


@lru_cache(maxsize=8)
def _mel_basis(sr: int, n_fft: int, n_mels: int, fmin: float, fmax: float) -> np.ndarray:
    """Triangular mel filters with Slaney area normalisation, ``(n_mels, 1 + n_fft // 2)``, as librosa's ``mel``.

    In float32 like librosa's (its default dtype), so the features agree to the last bits.
    """
    fft_freqs = np.fft.rfftfreq(n_fft, 1.0 / sr)
    mel_f = _mel_to_hz(np.linspace(_hz_to_mel(np.array(fmin)), _hz_to_mel(np.array(fmax)), n_mels + 2))
    fdiff = np.diff(mel_f)
    ramps = mel_f[:, None] - fft_freqs[None, :]
    lower = -ramps[:-2] / fdiff[:-1, None]
    upper = ramps[2:] / fdiff[1:, None]
    # float32 throughout, rounded where librosa rounds (the triangles, then the normalised filters).
    weights = np.maximum(0.0, np.minimum(lower, upper)).astype(np.float32)
    weights *= (2.0 / (mel_f[2 : n_mels + 2] - mel_f[:n_mels]))[:, None]
    weights.setflags(write=False)
    return weights


def mel_filters(params: MfccParams) -> np.ndarray:
    """The mel filterbank :func:`mfcc` applies, ``(n_mels, 1 + n_fft // 2)`` float32 (read-only, cached)."""
    fmax = params.sample_rate / 2.0 if params.fmax is None else float(params.fmax)
    return _mel_basis(int(params.sample_rate), int(params.n_fft), int(params.n_mels), float(params.fmin), fmax)


def periodic_hann(n: int) -> np.ndarray:
    """``scipy.signal.get_window("hann", n, fftbins=True)``, bit for bit, without importing ``scipy.signal``
    (0.45 s of every command's start-up): the symmetric window of ``n + 1`` points, its last one dropped."""
    if n == 1:
        return np.ones(1)
    fac = np.linspace(-np.pi, np.pi, n + 1)
    w = np.zeros(n + 1)
    w += 0.5 * np.cos(0 * fac)
    w += 0.5 * np.cos(fac)
    result: np.ndarray = w[:-1]
    return result


@lru_cache(maxsize=8)
def _window(win_length: int, n_fft: int) -> np.ndarray:
    """Periodic Hann window of ``win_length`` samples, zero-padded on both sides to ``n_fft`` (librosa's framing)."""
    win = periodic_hann(win_length)
    left = (n_fft - win_length) // 2
    out = np.zeros(n_fft)
    out[left : left + win_length] = win
    out.setflags(write=False)
    return out


#: Frames analysed at once: a frame's FFT takes ``n_fft`` numbers several times over (about 12 KB for 512 points),
#: so a signal is analysed 1.3 s at a time (3 MB) rather than all at once (2.5 MB per second of audio).
FRAMES_PER_BATCH = 256


def check_analysis(config: FeatureConfig) -> None:
    """Refuse settings with which the MFCC analysis cannot work (:class:`FeatureError`), before any audio is read."""
    _checked_params(config)


def _checked_params(config: FeatureConfig) -> MfccParams:
    """The analysis settings of ``config``, refused when they cannot work (:class:`FeatureError`)."""
    params = MfccParams.from_config(config)
    sr, hop, win = params.sample_rate, params.hop_length, params.win_length
    if hop <= 0 or win < hop:
        raise FeatureError(f"MFCC framing: window {config.window_ms} ms and hop {config.hop_ms} ms do not fit")
    if not (0.0 <= config.fmin < config.fmax <= sr / 2.0):
        raise FeatureError(f"MFCC bands: need 0 <= fmin < fmax <= {sr / 2:g} Hz, got {config.fmin}..{config.fmax}")
    if not (1 <= config.n_mfcc <= config.n_mels):
        raise FeatureError(f"MFCC: need 1 <= n_mfcc <= n_mels, got {config.n_mfcc} and {config.n_mels}")
    return params


def _checked_samples(samples: np.ndarray, what: str = "audio") -> np.ndarray:
    x = np.asarray(samples, dtype=np.float32)
    if x.ndim != 1:
        raise InputShapeError(f"{what} must be mono (N,), got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise InputShapeError(f"{what} holds NaN or infinite samples")
    return x


@lru_cache(maxsize=8)
def dct_matrix(n_in: int, n_out: int) -> np.ndarray:
    """The first ``n_out`` orthonormal DCT-II basis vectors as an ``(n_in, n_out)`` matrix: ``x @ dct_matrix(...)`` is
    ``scipy.fft.dct(x, type=2, norm="ortho")[..., :n_out]`` (to rounding; tested), without importing ``scipy.fft``
    (45 ms of every command's start-up). For 40 mel bands a product is as fast as the transform."""
    k = np.arange(n_out)[None, :]
    n = np.arange(n_in)[:, None]
    basis = np.cos(np.pi * k * (2 * n + 1) / (2 * n_in)) * np.sqrt(2.0 / n_in)
    basis[:, 0] /= np.sqrt(2.0)
    basis.setflags(write=False)
    return basis


def _cepstra(padded: np.ndarray, params: MfccParams, out: np.ndarray) -> None:
    """The MFCC of every frame of ``padded`` (frame ``j`` its samples ``[j * hop, j * hop + n_fft)``) into ``out``.

    Frame by frame the same arithmetic whatever the batch, so a signal analysed in pieces gives the frames of the
    whole one (the FFT and the DCT are per row; only the filterbank product's rounding may differ, ~1e-13). One
    BLAS thread: threaded OpenBLAS splits these products differently from run to run on some CPUs (AMD EPYC), and
    the features of one recording would differ in their last bits between two extractions.
    """
    from avlips.blas import one_blas_thread

    hop, n_fft = params.hop_length, params.n_fft
    frames = np.lib.stride_tricks.sliding_window_view(padded, n_fft)[::hop]
    window = _window(params.win_length, n_fft)
    mel_t = mel_filters(params).T.astype(np.float64)  # the filterbank the streaming MFCC uses too
    with one_blas_thread():
        for b in range(0, frames.shape[0], FRAMES_PER_BATCH):
            power = np.abs(np.fft.rfft(frames[b : b + FRAMES_PER_BATCH] * window, axis=1)) ** 2  # (n, 1 + n_fft // 2)
            log_mel = 10.0 * np.log10(np.maximum(power @ mel_t, POWER_FLOOR))
            out[b : b + FRAMES_PER_BATCH] = log_mel @ dct_matrix(params.n_mels, params.n_mfcc)


def n_frames(n_samples: int, params: MfccParams) -> int:
    """Frames of the centred framing of ``n_samples`` samples: ``1 + n_samples // hop_length`` for an even FFT."""
    half = params.n_fft // 2
    return (n_samples + 2 * half - params.n_fft) // params.hop_length + 1


def mfcc(audio: Audio, config: FeatureConfig) -> np.ndarray:
    """Mel-frequency cepstral coefficients of ``audio`` at ``config.frame_rate`` frames per second.

    Parameters
    ----------
    audio
        Mono audio at any rate; resampled to ``config.sample_rate`` first (soxr, high quality).
    config
        ``sample_rate``, ``window_ms``, ``hop_ms``, ``n_mfcc``, ``n_mels``, ``fmin``, ``fmax``.

    Returns
    -------
    np.ndarray
        ``(T, config.n_mfcc)`` float64 statics, ``T = 1 + N // config.hop_length`` for ``N`` samples at
        ``config.sample_rate``; frame ``t`` is centred at ``t / config.frame_rate`` seconds after the first sample.

    Raises
    ------
    InputShapeError
        Empty, non-mono or non-finite samples.
    FeatureError
        Settings that cannot work (``fmax`` above the Nyquist frequency, a window shorter than the hop, ...).
    """
    samples = _checked_samples(audio.samples)
    if samples.size == 0:
        raise InputShapeError("audio holds no samples")
    params = _checked_params(config)
    if audio.sample_rate != params.sample_rate:
        samples = resample_audio(samples, int(audio.sample_rate), params.sample_rate)
    # Centred frames: n_fft // 2 zeros on both sides, so frame t is centred on sample t * hop.
    padded = np.pad(samples.astype(np.float64), params.n_fft // 2)
    out = np.empty((n_frames(samples.size, params), params.n_mfcc), dtype=np.float64)
    _cepstra(padded, params, out)
    return out


def iter_mfcc(blocks: Iterable[np.ndarray], config: FeatureConfig) -> Iterator[np.ndarray]:
    """:func:`mfcc` of a signal given in blocks: its frames, a few at a time, as soon as their windows are in.

    Parameters
    ----------
    blocks
        Mono samples at ``config.sample_rate`` (e.g. :func:`avlips.media.iter_audio`'s), in blocks of any size.
    config
        The feature settings.

    Yields
    ------
    np.ndarray
        ``(k, n_mfcc)`` float64 frames, in order; together the frames of ``mfcc`` of the joined blocks (to
        rounding, ~1e-13), ``1 + N // hop_length`` of them for ``N`` samples. Only a window's worth of samples is
        kept between blocks, so memory does not grow with the signal.

    Raises
    ------
    InputShapeError
        A block that is not mono or holds NaN or infinite samples; no samples at all (at the end).
    FeatureError
        Settings that cannot work (before the first block is read).
    """
    params = _checked_params(config)
    hop, n_fft = params.hop_length, params.n_fft
    half = n_fft // 2
    buffer = np.zeros(half, dtype=np.float64)  # the zeros before the signal, as mfcc's padding
    first = -half  # signal index of buffer[0]
    n_samples = next_frame = 0
    for block in blocks:
        x = _checked_samples(block, "an audio block")
        n_samples += x.size
        buffer = np.concatenate([buffer, x.astype(np.float64)])
        # frame t spans signal samples [t * hop - half, t * hop - half + n_fft)
        stop = (first + buffer.size + half - n_fft) // hop + 1
        if stop > next_frame:
            yield _frames(buffer, first, next_frame, stop, params)
            keep = stop * hop - half - first
            buffer, first, next_frame = buffer[keep:], first + keep, stop
    if n_samples == 0:
        raise InputShapeError("audio holds no samples")
    total = n_frames(n_samples, params)
    if total > next_frame:
        buffer = np.concatenate([buffer, np.zeros(n_fft, dtype=np.float64)])  # the zeros after the signal
        yield _frames(buffer, first, next_frame, total, params)


def _frames(buffer: np.ndarray, first: int, start: int, stop: int, params: MfccParams) -> np.ndarray:
    """Frames ``start..stop-1`` of the signal whose samples from index ``first`` on are in ``buffer``."""
    lo = start * params.hop_length - params.n_fft // 2 - first
    hi = lo + (stop - start - 1) * params.hop_length + params.n_fft
    out = np.empty((stop - start, params.n_mfcc), dtype=np.float64)
    _cepstra(buffer[lo:hi], params, out)
    return out


#: The longest signal :func:`mfcc_of_blocks` sets space aside for at once, in seconds (beyond, it grows).
MAX_EXPECTED_S = 3600


def mfcc_of_blocks(
    blocks: Iterable[np.ndarray], config: FeatureConfig, *, expected_samples: int | None = None
) -> np.ndarray:
    """All the frames of :func:`iter_mfcc` as one ``(T, n_mfcc)`` array: :func:`mfcc` of the joined blocks.

    The frames are written into one array as they come, not gathered in a list and joined (which holds them
    twice). ``expected_samples``, an estimate of the signal's length (e.g. what its container declares), sets its
    size at once; beyond it the array grows, and it is trimmed to the frames there are at the end.
    """
    params = _checked_params(config)
    # a container may declare anything: the estimate sets aside at most an hour's frames
    expected = min(max(int(expected_samples or 0), 0), MAX_EXPECTED_S * params.sample_rate)
    guess = n_frames(expected, params) + 64 if expected else 4096
    out = np.empty((guess, config.n_mfcc), dtype=np.float64)
    n = 0
    for frames in iter_mfcc(blocks, config):
        if n + frames.shape[0] > out.shape[0]:
            # out owns its data and no view of it exists, so it may move
            out.resize((max(n + frames.shape[0], out.shape[0] * 3 // 2), config.n_mfcc), refcheck=False)
        out[n : n + frames.shape[0]] = frames
        n += frames.shape[0]
    out.resize((n, config.n_mfcc), refcheck=False)
    return out


def low_rate_note(source: object, rate: int, model_rate: int) -> str | None:
    """The note for driving audio sampled below the model's rate (upsampled: band-limited speech), or None."""
    if rate >= model_rate:
        return None
    return (
        f"{source}: the audio is sampled at {rate} Hz and was upsampled to the {model_rate} Hz the model's "
        f"features were made at; it holds nothing above {rate / 2000:g} kHz (band-limited speech), so the lips "
        "may follow it less well"
    )
