"""Long inputs in bounded memory: audio read, analysed and converted in blocks that join into the whole-signal result.

- ``media.iter_audio`` gives ``read_audio``'s samples exactly, block by block;
- ``features.audio.iter_mfcc`` / ``mfcc_of_blocks`` give ``mfcc``'s frames (to ~1e-13) whatever the blocks;
- ``animate.convert_lips`` in pieces with context equals the whole-utterance conversion within a documented
  tolerance (real GRID speech joined);
- ``animate`` on 10 minutes of generated audio to ``.csv`` peaks (tracemalloc) far below what the whole-signal
  path took, and little above what 1 minute takes.
"""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from avlips.animate import CONVERT_BLOCK_S, CONVERT_CONTEXT_S, AnimationInputs, animate, convert_lips, prepare_inputs
from avlips.corpus import UtteranceFeatures, extract_recording
from avlips.errors import InputShapeError, MediaError
from avlips.features.audio import iter_mfcc, mfcc, mfcc_of_blocks
from avlips.features.config import FeatureConfig
from avlips.media import Audio, AudioFile, iter_audio, read_audio, write_audio, write_video

CONFIG = FeatureConfig()


def _tones_and_noise(seconds: float, rate: int = 16000, seed: int = 0) -> np.ndarray:
    """Speech-like test audio: a few drifting tones under noise, with pauses."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    x = 0.2 * np.sin(2 * np.pi * (220 + 30 * np.sin(0.7 * t)) * t) + 0.1 * np.sin(2 * np.pi * 1320 * t)
    x *= np.sin(2 * np.pi * 0.9 * t) > -0.3  # pauses
    return (x + 0.02 * rng.standard_normal(t.size)).astype(np.float32)


# ------------------------------------------------------------------------------------------------------ audio


@pytest.mark.parametrize("block_seconds", [0.01, 0.37, 10.0])
def test_iter_audio_gives_read_audios_samples_exactly(tmp_path: Path, block_seconds: float) -> None:
    wav = tmp_path / "a.wav"
    write_audio(wav, Audio(_tones_and_noise(7.3, 44100), 44100))
    mp4 = tmp_path / "a.mp4"  # AAC: the padding of its last frame is cut by the packets' end
    write_video(mp4, [np.zeros((16, 16, 3), np.uint8)] * 20, 25.0, audio=Audio(_tones_and_noise(0.8, 44100), 44100))
    # read_audio is iter_audio's blocks joined: anchor both on an independent reader of the 16-bit wav
    import soundfile

    pcm, _ = soundfile.read(wav, dtype="float32")
    np.testing.assert_allclose(read_audio(wav).samples, pcm, rtol=0, atol=1e-6)
    for path in (wav, mp4):
        for rate in (None, 16000):
            ref = read_audio(path, sample_rate=rate)
            stream = iter_audio(path, sample_rate=rate, block_seconds=block_seconds)
            blocks = list(stream)
            np.testing.assert_array_equal(np.concatenate(blocks), ref.samples)
            native = read_audio(path)
            assert stream.native_rate == native.sample_rate and stream.n_native == native.samples.size
            assert stream.start == native.start and stream.n_samples == ref.samples.size
            if block_seconds < 1 and path == wav:  # bounded blocks (the resampler may hold back a few hundred)
                assert len(blocks) > 5 and max(b.size for b in blocks) <= block_seconds * (rate or 44100) + 1024
            whole = AudioFile.from_stream(stream)
            assert whole.duration == native.duration and whole.sample_rate == native.sample_rate
            np.testing.assert_array_equal(whole.samples, native.samples)  # decoded again, on demand
    for wrong in (10, 10**6):  # the file is not the one that was read
        with pytest.raises(MediaError, match="changed since it was read"):
            _ = AudioFile(wav, sample_rate=44100, n_samples=wrong).samples


def test_iter_audio_refuses_what_read_audio_refuses(tmp_path: Path) -> None:
    (tmp_path / "empty.wav").write_bytes(b"")
    (tmp_path / "junk.wav").write_bytes(b"not audio at all" * 10)
    for name, match in (("missing.wav", "no such file"), ("empty.wav", "empty"), ("junk.wav", "not a media file")):
        with pytest.raises(MediaError, match=match):
            list(iter_audio(tmp_path / name))
    silent = tmp_path / "silent.mp4"
    write_video(silent, [np.zeros((16, 16, 3), np.uint8)] * 3, 25.0)
    with pytest.raises(MediaError, match="no audio track"):
        list(iter_audio(silent))
    with pytest.raises(InputShapeError):
        iter_audio(silent, block_seconds=0)


@pytest.mark.realdata
def test_iter_audio_of_a_grid_clip(s1_videos: list[Path]) -> None:
    ref = read_audio(s1_videos[0], sample_rate=16000)
    got = np.concatenate(list(iter_audio(s1_videos[0], sample_rate=16000, block_seconds=0.25)))
    np.testing.assert_array_equal(got, ref.samples)


# ------------------------------------------------------------------------------------------------------ MFCC


def test_blocked_mfcc_equals_the_whole_one() -> None:
    x = _tones_and_noise(9.0)
    ref = mfcc(Audio(x, 16000), CONFIG)
    scale = np.abs(ref).max()
    rng = np.random.default_rng(1)
    cuts = np.sort(rng.choice(x.size, 300, replace=False))
    for blocks in (
        [x],
        [x[i : i + 1] for i in range(0, 4000)] + [x[4000:]],  # one sample at a time, then the rest
        [x[i : i + 80] for i in range(0, x.size, 80)],  # exactly a hop
        [x[i : i + 333] for i in range(0, x.size, 333)],
        np.split(x, cuts),  # random sizes, empty blocks included
    ):
        got = np.concatenate(list(iter_mfcc(blocks, CONFIG)))
        assert got.shape == ref.shape == (1 + x.size // CONFIG.hop_length, CONFIG.n_mfcc)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * scale)
    for expected in (None, 10, x.size, 10 * x.size):  # the size set aside is only an estimate
        np.testing.assert_allclose(mfcc_of_blocks(np.split(x, cuts), CONFIG, expected_samples=expected), ref,
                                   rtol=0, atol=1e-12 * scale)  # fmt: skip
    with pytest.raises(InputShapeError, match="no samples"):
        list(iter_mfcc([np.zeros(0, np.float32)], CONFIG))
    with pytest.raises(InputShapeError, match="NaN"):
        list(iter_mfcc([x[:1000], np.array([np.nan], np.float32)], CONFIG))


# ------------------------------------------------------------------------------------------------ conversion


@pytest.fixture(scope="module")
def train_features(s1_videos: list[Path]) -> list[UtteranceFeatures]:
    return [extract_recording(p, config=CONFIG) for p in s1_videos[:4]]


@pytest.fixture(scope="module")
def model(train_features: list[UtteranceFeatures]):  # noqa: ANN201 - a LipsModel
    from avlips.training import TrainSettings, train_model

    return train_model(
        train_features, TrainSettings(mixtures=8, criterion="ml", max_iter=10, converter="gmm"), quiet=True
    )


@pytest.fixture(scope="module")
def joined_speech(s1_videos: list[Path], tmp_path_factory: pytest.TempPathFactory) -> AnimationInputs:
    """About a minute of real speech: the audio of 20 other s1 clips joined."""
    sounds = [read_audio(p) for p in s1_videos[4:24]]
    wav = tmp_path_factory.mktemp("speech") / "joined.wav"
    write_audio(wav, Audio(np.concatenate([s.samples for s in sounds]), sounds[0].sample_rate))
    return prepare_inputs(wav, CONFIG)


@pytest.mark.realdata
@pytest.mark.slow
def test_blocked_conversion_equals_the_whole_one(model, joined_speech: AnimationInputs) -> None:  # noqa: ANN001
    inputs = joined_speech
    assert inputs.mfcc.shape[0] > 2 * CONVERT_BLOCK_S * CONFIG.frame_rate  # three pieces at least
    whole = convert_lips(model, inputs, "speech", block_s=1e9)
    rms = float(np.sqrt(np.mean(whole**2)))
    blocked = convert_lips(model, inputs, "speech")  # 20 s blocks with 5 s of context on each side
    # the documented tolerance: the largest difference below 1e-8 of the trajectory's RMS (measured 3e-10)
    assert np.abs(blocked - whole).max() < 1e-8 * rms
    # the context is what makes it so: without it, the pieces' ends are visibly off
    bare = convert_lips(model, inputs, "speech", context_s=0.0)
    assert np.abs(bare - whole).max() > 1e-3 * rms
    # the influence dies away with the context's length
    errors = [np.abs(convert_lips(model, inputs, "speech", block_s=10.0, context_s=c) - whole).max()
              for c in (0.5, 2.0, CONVERT_CONTEXT_S)]  # fmt: skip
    assert errors[0] > errors[1] > errors[2]


@pytest.mark.realdata
@pytest.mark.slow
def test_blocked_conversion_with_the_face_equals_the_whole_one(model, s1_videos: list[Path]) -> None:  # noqa: ANN001
    """The AUs (and the frames without a face) are sliced with the speech: one preparation path per piece."""
    clip = s1_videos[30]
    inputs = prepare_inputs(clip, CONFIG, video=clip)
    for mode in ("speech+au", "au"):
        whole = convert_lips(model, inputs, mode)  # 3 s: one piece
        blocked = convert_lips(model, inputs, mode, block_s=0.4, context_s=2.0)
        assert np.abs(blocked - whole).max() < 1e-4 * float(np.sqrt(np.mean(whole**2))), mode


# --------------------------------------------------------------------------------------------- whole command


def _peak_mb(run) -> float:  # noqa: ANN001
    tracemalloc.start()
    try:
        run()
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


@pytest.mark.realdata
@pytest.mark.slow
def test_ten_minutes_of_audio_animate_in_bounded_memory(model, tmp_path: Path) -> None:  # noqa: ANN001
    model_path = tmp_path / "model.npz"
    model.save(model_path)
    peaks = {}
    for minutes in (1, 10):
        wav = tmp_path / f"{minutes}.wav"
        write_audio(wav, Audio(_tones_and_noise(60.0 * minutes, seed=minutes), 16000))
        out = tmp_path / f"{minutes}.csv"
        peaks[minutes] = _peak_mb(lambda wav=wav, out=out: animate(model_path, audio=wav, output=out))
        assert out.stat().st_size > 0
    print(f"tracemalloc peaks: 1 min {peaks[1]:.1f} MB, 10 min {peaks[10]:.1f} MB")
    # The whole-signal path held the audio and the MFCC's FFT frames of the whole signal at once: 1.4 GB (RSS) for
    # 10 minutes, 2.5 MB per second in the FFT alone. What must be held is the MFCC and the trajectory at 200 fps
    # (33 numbers a frame: 28 MB more for 9 minutes more) and the export's rows; holding the audio at 16 kHz would
    # add 33 MB, converting the whole signal at once some 250 MB.
    assert peaks[10] < 90
    assert peaks[10] - peaks[1] < 50
