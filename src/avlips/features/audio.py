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

Dynamic features (delta, delta-delta) are added later, after normalisation, by :func:`avlips.streams.apply_windows`.
"""

from __future__ import annotations

import numpy as np

from avlips.errors import FeatureError, InputShapeError
from avlips.features.config import FeatureConfig
from avlips.media import Audio, resample_audio

#: Power floor before the logarithm (-100 dB): digital silence gives finite cepstra.
POWER_FLOOR = 1e-10


def _n_fft(win_length: int) -> int:
    return 1 << max(0, int(win_length - 1).bit_length())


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
    import librosa

    samples = np.asarray(audio.samples, dtype=np.float32)
    if samples.ndim != 1:
        raise InputShapeError(f"audio must be mono (N,), got shape {samples.shape}")
    if samples.size == 0:
        raise InputShapeError("audio holds no samples")
    if not np.all(np.isfinite(samples)):
        raise InputShapeError("audio holds NaN or infinite samples")
    sr = int(config.sample_rate)
    hop, win = config.hop_length, config.win_length
    if hop <= 0 or win < hop:
        raise FeatureError(f"MFCC framing: window {config.window_ms} ms and hop {config.hop_ms} ms do not fit")
    if not (0.0 <= config.fmin < config.fmax <= sr / 2.0):
        raise FeatureError(f"MFCC bands: need 0 <= fmin < fmax <= {sr / 2:g} Hz, got {config.fmin}..{config.fmax}")
    if not (1 <= config.n_mfcc <= config.n_mels):
        raise FeatureError(f"MFCC: need 1 <= n_mfcc <= n_mels, got {config.n_mfcc} and {config.n_mels}")
    if audio.sample_rate != sr:
        samples = resample_audio(samples, int(audio.sample_rate), sr)
    mel = librosa.feature.melspectrogram(
        y=samples.astype(np.float64),
        sr=sr,
        n_fft=_n_fft(win),
        hop_length=hop,
        win_length=win,
        window="hann",
        center=True,
        pad_mode="constant",
        power=2.0,
        n_mels=config.n_mels,
        fmin=config.fmin,
        fmax=config.fmax,
    )
    log_mel = librosa.power_to_db(mel, ref=1.0, amin=POWER_FLOOR, top_db=None)
    cep = librosa.feature.mfcc(S=log_mel, n_mfcc=config.n_mfcc, dct_type=2, norm="ortho")
    return np.ascontiguousarray(cep.T, dtype=np.float64)
