"""MFCC statics: framing and rate on real GRID audio, agreement with librosa, silence, locality, bad settings."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import librosa
import numpy as np
import pytest

from avlips.errors import FeatureError, InputShapeError
from avlips.features.audio import MfccParams, mfcc
from avlips.features.config import FeatureConfig
from avlips.media import Audio, read_audio

CONFIG = FeatureConfig()


def noisy_tone(n: int, rate: int = 16000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    return (0.1 * rng.standard_normal(n) + 0.3 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)


def test_grid_frame_count_and_rate(s1_videos: list[Path]) -> None:
    audio = read_audio(s1_videos[0])  # 44.1 kHz stereo MP2, resampled inside mfcc
    feats = mfcc(audio, CONFIG)
    n16 = int(round(len(audio.samples) * CONFIG.sample_rate / audio.sample_rate))
    assert CONFIG.frame_rate == 200.0
    assert feats.shape == (1 + n16 // CONFIG.hop_length, 13)
    assert feats.shape[0] == pytest.approx(audio.duration * 200, abs=1.5)
    assert feats.dtype == np.float64 and np.all(np.isfinite(feats))
    # Speech, not a constant: c0 (log energy) varies by tens of dB over the utterance.
    assert np.ptp(feats[:, 0]) > 50


def test_audio_at_another_rate_is_resampled_first() -> None:
    def chord(rate: int) -> Audio:
        t = np.arange(rate // 2) / rate
        x = 0.2 * np.sin(2 * np.pi * 300 * t) + 0.1 * np.sin(2 * np.pi * 1200 * t) + 0.05 * np.sin(2 * np.pi * 3000 * t)
        return Audio(x.astype(np.float32), rate)

    at_44k, at_16k = mfcc(chord(44100), CONFIG), mfcc(chord(16000), CONFIG)
    assert at_44k.shape == at_16k.shape == (101, 13)
    np.testing.assert_allclose(at_44k[5:-5], at_16k[5:-5], atol=0.01)  # edges: the resampler's filter warm-up


@pytest.mark.parametrize(
    "config",
    [CONFIG, FeatureConfig(sample_rate=22050, window_ms=25.0, hop_ms=10.0, n_mels=26, fmin=60.0, fmax=7600.0)],
    ids=["paper", "other"],
)
def test_equals_librosa_mfcc(config: FeatureConfig) -> None:
    # A noisy tone has under 80 dB of dynamic range, where librosa's default top_db clipping does nothing.
    x = noisy_tone(9000, rate=config.sample_rate)
    n_fft = 1 << (config.win_length - 1).bit_length()
    ref = librosa.feature.mfcc(
        y=x.astype(np.float64), sr=config.sample_rate, n_mfcc=config.n_mfcc, n_fft=n_fft, hop_length=config.hop_length,
        win_length=config.win_length, n_mels=config.n_mels, fmin=config.fmin, fmax=config.fmax, pad_mode="constant",
    ).T  # fmt: skip
    ours = mfcc(Audio(x, config.sample_rate), config)
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9)
    # The exposed parameters (which the streaming MFCC is built from) are the settings that reproduce librosa here.
    params = MfccParams.from_config(config)
    assert (params.sample_rate, params.n_fft, params.hop_length, params.win_length) == (
        config.sample_rate, n_fft, config.hop_length, config.win_length,
    )  # fmt: skip
    assert (params.n_mfcc, params.n_mels, params.fmin, params.fmax) == (
        config.n_mfcc, config.n_mels, config.fmin, config.fmax,
    )  # fmt: skip


def test_streaming_uses_the_offline_parameters() -> None:
    import avlips.streaming

    assert avlips.streaming.MfccParams is MfccParams


def test_frame_t_is_centred_at_t_over_frame_rate() -> None:
    rate = 16000
    x = np.zeros(rate, dtype=np.float32)
    for click_s in (0.1, 0.4235, 0.8):
        x[:] = 0.0
        x[int(round(click_s * rate))] = 0.9
        c0 = mfcc(Audio(x, rate), CONFIG)[:, 0]
        assert int(np.argmax(c0)) == int(round(click_s * CONFIG.frame_rate))


def test_silence_is_finite_and_constant() -> None:
    feats = mfcc(Audio(np.zeros(3200, np.float32), 16000), CONFIG)
    assert feats.shape == (41, 13)
    assert np.all(np.isfinite(feats))
    # constant to rounding: the cepstra other than c0 are zero to 1e-13, whose last digits depend on BLAS's kernels
    np.testing.assert_allclose(feats, feats[0][None, :].repeat(len(feats), axis=0), rtol=1e-12, atol=1e-11)


def test_features_are_local_to_their_frame() -> None:
    # A quiet passage followed, much later, by a very loud one: the quiet frames do not change (no relative floor).
    quiet = (1e-4 * noisy_tone(4000, seed=1)).astype(np.float32)
    loud = np.concatenate([quiet, np.zeros(4000, np.float32), 0.9 * np.sign(noisy_tone(4000, seed=2))])
    a, b = mfcc(Audio(quiet, 16000), CONFIG), mfcc(Audio(loud.astype(np.float32), 16000), CONFIG)
    np.testing.assert_allclose(b[:40], a[:40], atol=1e-6)


def test_settings_change_the_features() -> None:
    x = noisy_tone(4000)
    wider = mfcc(Audio(x, 16000), dataclasses.replace(CONFIG, hop_ms=10.0))
    assert wider.shape == (1 + 4000 // 160, 13)
    fewer = mfcc(Audio(x, 16000), dataclasses.replace(CONFIG, n_mfcc=8))
    np.testing.assert_allclose(fewer, mfcc(Audio(x, 16000), CONFIG)[:, :8])


def test_bad_input() -> None:
    with pytest.raises(InputShapeError, match="no samples"):
        mfcc(Audio(np.zeros(0, np.float32), 16000), CONFIG)
    with pytest.raises(InputShapeError, match="NaN"):
        mfcc(Audio(np.array([0.0, np.nan], np.float32), 16000), CONFIG)
    with pytest.raises(InputShapeError, match="mono"):
        mfcc(Audio(np.zeros((2, 100), np.float32), 16000), CONFIG)
    with pytest.raises(FeatureError, match="fmax"):
        mfcc(Audio(noisy_tone(1000), 16000), dataclasses.replace(CONFIG, fmax=9000.0))
    with pytest.raises(FeatureError, match="n_mfcc"):
        mfcc(Audio(noisy_tone(1000), 16000), dataclasses.replace(CONFIG, n_mfcc=50))


def test_the_hann_window_is_scipys_bit_for_bit() -> None:
    import scipy.signal

    from avlips.features.audio import periodic_hann

    for n in (1, 2, 3, 320, 321, 400, 512, 1024):
        np.testing.assert_array_equal(periodic_hann(n), scipy.signal.get_window("hann", n, fftbins=True))


def test_the_dct_matrix_is_scipys_orthonormal_dct() -> None:
    import scipy.fft

    from avlips.features.audio import dct_matrix

    x = np.random.default_rng(0).standard_normal((7, 40)) * 30.0
    for n_in, n_out in ((40, 13), (40, 40), (26, 13), (1, 1)):
        ref = scipy.fft.dct(x[:, :n_in], type=2, axis=1, norm="ortho")[:, :n_out]
        np.testing.assert_allclose(x[:, :n_in] @ dct_matrix(n_in, n_out), ref, rtol=1e-12, atol=1e-12 * 30)
