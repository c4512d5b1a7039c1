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

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.fft
import scipy.signal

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


@lru_cache(maxsize=8)
def _window(win_length: int, n_fft: int) -> np.ndarray:
    """Periodic Hann window of ``win_length`` samples, zero-padded on both sides to ``n_fft`` (librosa's framing)."""
    win = scipy.signal.get_window("hann", win_length, fftbins=True)
    left = (n_fft - win_length) // 2
    out = np.zeros(n_fft)
    out[left : left + win_length] = win
    out.setflags(write=False)
    return out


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
    samples = np.asarray(audio.samples, dtype=np.float32)
    if samples.ndim != 1:
        raise InputShapeError(f"audio must be mono (N,), got shape {samples.shape}")
    if samples.size == 0:
        raise InputShapeError("audio holds no samples")
    if not np.all(np.isfinite(samples)):
        raise InputShapeError("audio holds NaN or infinite samples")
    params = MfccParams.from_config(config)
    sr, hop, win, n_fft = params.sample_rate, params.hop_length, params.win_length, params.n_fft
    if hop <= 0 or win < hop:
        raise FeatureError(f"MFCC framing: window {config.window_ms} ms and hop {config.hop_ms} ms do not fit")
    if not (0.0 <= config.fmin < config.fmax <= sr / 2.0):
        raise FeatureError(f"MFCC bands: need 0 <= fmin < fmax <= {sr / 2:g} Hz, got {config.fmin}..{config.fmax}")
    if not (1 <= config.n_mfcc <= config.n_mels):
        raise FeatureError(f"MFCC: need 1 <= n_mfcc <= n_mels, got {config.n_mfcc} and {config.n_mels}")
    if audio.sample_rate != sr:
        samples = resample_audio(samples, int(audio.sample_rate), sr)
    # Centred frames: n_fft // 2 zeros on both sides, so frame t is centred on sample t * hop.
    padded = np.pad(samples.astype(np.float64), n_fft // 2)
    frames = np.lib.stride_tricks.sliding_window_view(padded, n_fft)[::hop]
    power = np.abs(np.fft.rfft(frames * _window(win, n_fft), axis=1)) ** 2  # (T, 1 + n_fft // 2)
    mel = power @ mel_filters(params).T.astype(np.float64)  # the filterbank the streaming MFCC uses too
    log_mel = 10.0 * np.log10(np.maximum(mel, POWER_FLOOR))
    cep = scipy.fft.dct(log_mel, type=2, axis=1, norm="ortho")[:, : config.n_mfcc]
    return np.ascontiguousarray(cep, dtype=np.float64)
