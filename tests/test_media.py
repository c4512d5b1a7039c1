"""Media decoding and encoding: real GRID clips, round trips through the encoder, and bad files."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
from scipy.signal import correlate

from avlips.errors import InputShapeError, MediaError
from avlips.media import Audio, has_audio, iter_video, read_audio, read_video, write_audio, write_video


@pytest.fixture(scope="module")
def clip(s1_videos: list[Path]) -> Path:
    """A GRID s1 clip with the full 75 frames."""
    return next(p for p in s1_videos if p.stem == "bbaf2n")


def tone(seconds: float, rate: int, freq: float = 440.0, amp: float = 0.5) -> Audio:
    t = np.arange(int(seconds * rate)) / rate
    return Audio((amp * np.sin(2 * np.pi * freq * t)).astype(np.float32), rate)


def gradient_frames(n: int, h: int, w: int) -> np.ndarray:
    """Smooth moving gradients (easy for H.264, so round-trip errors stay small)."""
    y, x = np.mgrid[0:h, 0:w]
    frames = np.empty((n, h, w, 3), dtype=np.uint8)
    for i in range(n):
        frames[i, ..., 0] = (x * 255 // max(w - 1, 1) + 4 * i) % 256
        frames[i, ..., 1] = y * 255 // max(h - 1, 1)
        frames[i, ..., 2] = 128
    return frames


def no_temp_files(folder: Path) -> bool:
    return not [p for p in folder.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp")]


# -- the GRID recordings -------------------------------------------------------------------------------------------


def test_read_grid_video(clip: Path) -> None:
    video = read_video(clip)
    assert video.frames.shape == (75, 288, 360, 3)
    assert video.frames.dtype == np.uint8
    assert video.fps == 25.0
    assert video.size == (288, 360)
    np.testing.assert_allclose(video.times, np.arange(75) / 25.0, atol=1e-9)
    assert video.duration == pytest.approx(3.0)
    # A real picture: not blank, not constant over time.
    assert video.frames.std() > 20
    assert np.abs(video.frames[40].astype(int) - video.frames[0]).mean() > 0.5


def test_iter_video_streams_the_same_frames(clip: Path) -> None:
    video = read_video(clip)
    for i, (t, frame) in enumerate(iter_video(clip)):
        assert t == pytest.approx(video.times[i])
        np.testing.assert_array_equal(frame, video.frames[i])
    assert i == 74


def test_read_grid_audio(clip: Path) -> None:
    audio = read_audio(clip)
    assert audio.sample_rate == 44100
    assert audio.samples.ndim == 1 and audio.samples.dtype == np.float32
    assert audio.duration == pytest.approx(2.978, abs=0.01)
    assert audio.start == 0.0
    assert 0.05 < np.abs(audio.samples).max() <= 1.0
    resampled = read_audio(clip, sample_rate=16000)
    assert resampled.sample_rate == 16000
    assert resampled.duration == pytest.approx(audio.duration, abs=1e-3)

    # Resampling keeps the signal: the energy envelope (10 ms blocks) agrees.
    def envelope(a: Audio) -> np.ndarray:
        n = a.sample_rate // 100
        x = a.samples[: len(a.samples) // n * n].reshape(-1, n)
        return np.sqrt((x.astype(np.float64) ** 2).mean(axis=1))

    e1, e2 = envelope(audio), envelope(resampled)
    m = min(len(e1), len(e2))
    assert np.corrcoef(e1[:m], e2[:m])[0, 1] > 0.99


def test_mono_mix_is_the_channel_mean(tmp_path: Path) -> None:
    rate = 16000
    left = tone(0.5, rate, 300.0, 0.4).samples
    right = tone(0.5, rate, 700.0, 0.2).samples
    path = tmp_path / "stereo.wav"
    with av.open(str(path), "w") as c:
        s = c.add_stream("pcm_s16le", rate=rate, layout="stereo")
        frame = av.AudioFrame.from_ndarray(np.stack([left, right]), format="fltp", layout="stereo")
        frame.sample_rate = rate
        c.mux(s.encode(frame))
        c.mux(s.encode(None))
    audio = read_audio(path)
    np.testing.assert_allclose(audio.samples, (left + right) / 2, atol=2e-4)


def test_other_speakers_wav_matches_the_video_track(grid_dir: Path) -> None:
    wav = grid_dir / "others" / "video" / "s30_bwwy5n.wav"
    audio = read_audio(wav)
    assert audio.sample_rate == 16000
    assert audio.duration == pytest.approx(3.0, abs=0.01)
    track = read_audio(wav.with_suffix(".mpg"), sample_rate=16000)
    a, b = audio.samples.astype(np.float64), track.samples.astype(np.float64)
    c = correlate(a - a.mean(), b - b.mean(), mode="full", method="fft")
    peak = int(np.argmax(np.abs(c)))
    lag_ms = (peak - (len(b) - 1)) / 16.0
    assert abs(lag_ms) < 20  # the same utterance on (nearly) the same clock; the MP2 track lags ~11 ms (codec delay)
    assert c[peak] / np.sqrt((a**2).sum() * (b**2).sum()) > 0.9


# -- round trips through the encoder -------------------------------------------------------------------------------


def test_write_video_round_trip_with_audio(tmp_path: Path, clip: Path) -> None:
    video = read_video(clip)
    audio = read_audio(clip, sample_rate=16000)
    out = tmp_path / "out.mp4"
    write_video(out, video.frames, video.fps, audio=audio)
    assert no_temp_files(tmp_path)
    back = read_video(out)
    assert back.n_frames == 75 and back.fps == 25.0 and back.size == (288, 360)
    np.testing.assert_allclose(back.times, np.arange(75) / 25.0, atol=1e-3)
    assert np.abs(back.frames.astype(int) - video.frames).mean() < 4.0
    sound = read_audio(out)
    assert sound.sample_rate == 16000
    assert abs(sound.duration - audio.duration) < 1 / 25
    with av.open(str(out)) as c:
        assert c.streams.video[0].codec_context.name == "h264"
        assert c.streams.video[0].codec_context.pix_fmt == "yuv420p"
        assert c.streams.audio[0].codec_context.name == "aac"


def test_write_video_from_an_iterator_with_odd_size(tmp_path: Path) -> None:
    frames = gradient_frames(12, 45, 61)
    out = tmp_path / "odd.mp4"
    write_video(out, (f for f in frames), 30.0)
    back = read_video(out)
    assert back.n_frames == 12 and back.size == (46, 62) and back.fps == pytest.approx(30.0)
    assert np.abs(back.frames[:, :45, :61].astype(int) - frames).mean() < 4.0
    # The padding repeats the last row and column.
    assert np.abs(back.frames[:, 45].astype(int) - back.frames[:, 44]).mean() < 4.0


@pytest.mark.parametrize("suffix", [".mov", ".mkv"])
def test_other_containers_round_trip(tmp_path: Path, suffix: str) -> None:
    frames = gradient_frames(10, 32, 48)
    out = tmp_path / f"clip{suffix}"
    write_video(out, frames, 25, audio=tone(0.4, 16000))
    back = read_video(out)
    assert back.n_frames == 10 and back.size == (32, 48)
    # Matroska keeps no record of AAC's padding of the last frame (up to 1024 samples); mov does.
    slack = 1024 / 16000 if suffix == ".mkv" else 0.0
    assert abs(read_audio(out).duration - 0.4) < 1 / 25 + slack


def test_reads_avi(tmp_path: Path) -> None:
    frames = gradient_frames(8, 32, 48)
    path = tmp_path / "clip.avi"
    with av.open(str(path), "w") as c:
        vs = c.add_stream("mpeg4", rate=Fraction(25))
        vs.width, vs.height, vs.pix_fmt = 48, 32, "yuv420p"
        aus = c.add_stream("pcm_s16le", rate=8000, layout="mono")
        for i, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts = i
            c.mux(vs.encode(vf))
        c.mux(vs.encode(None))
        af = av.AudioFrame.from_ndarray(tone(0.32, 8000).samples[None, :], format="fltp", layout="mono")
        af.sample_rate = 8000
        c.mux(aus.encode(af))
        c.mux(aus.encode(None))
    video = read_video(path)
    assert video.n_frames == 8 and video.fps == 25.0
    np.testing.assert_allclose(np.diff(video.times), 0.04, atol=1e-6)
    assert read_audio(path, sample_rate=16000).duration == pytest.approx(0.32, abs=0.01)


@pytest.mark.parametrize("suffix", [".wav", ".flac"])
def test_write_audio_round_trip(tmp_path: Path, suffix: str) -> None:
    audio = tone(0.25, 22050)
    out = tmp_path / f"a{suffix}"
    write_audio(out, audio)
    back = read_audio(out)
    assert back.sample_rate == 22050
    np.testing.assert_allclose(back.samples, audio.samples, atol=1.0 / 32768 + 1e-6)  # 16-bit PCM


# -- bad inputs ------------------------------------------------------------------------------------------------------


def test_truncated_video_is_reported(tmp_path: Path, clip: Path) -> None:
    data = clip.read_bytes()
    cut = tmp_path / "cut.mpg"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(MediaError, match=r"cut\.mpg.*(corrupt|truncated)"):
        read_video(cut)


@pytest.mark.parametrize("fraction", [0.05, 0.31, 0.5, 0.9, 0.99])
def test_truncated_clip_is_refused_as_audio_too(tmp_path: Path, clip: Path, fraction: float) -> None:
    # The audio of a GRID clip cut short decoded without a decoder error: only the demuxer's short read shows it.
    data = clip.read_bytes()
    cut = tmp_path / "cut.mpg"
    cut.write_bytes(data[: int(len(data) * fraction)])
    for read in (read_audio, read_video, lambda p: read_video(p, strict=False)):
        with pytest.raises(MediaError, match=r"cut\.mpg: the file is truncated"):
            read(cut)


def test_truncated_wav_is_refused_every_time(tmp_path: Path) -> None:
    path = tmp_path / "speech.wav"
    write_audio(path, tone(1.0, 16000))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # an even cut: whole samples, no decoder error, only a short read
    for _ in range(2):  # the same message again is not folded away as a repeat of the last one
        with pytest.raises(MediaError, match=r"speech\.wav: the file is truncated"):
            read_audio(path)


def test_a_wav_cut_on_a_packet_boundary_is_refused_by_its_header(tmp_path: Path) -> None:
    from avlips.media import iter_audio

    path = tmp_path / "speech.wav"
    write_audio(path, tone(1.0, 16000))
    data = path.read_bytes()
    header = len(data) - 2 * 16000  # 16-bit mono: the header, then 2 bytes a sample
    for cut in (header + 2048 * 4, header + 2048 * 10):  # on FFmpeg's packet boundaries: it says nothing
        path.write_bytes(data[:cut])
        with pytest.raises(MediaError, match=r"speech\.wav: the file is truncated: its header declares 1\.00 s"):
            read_audio(path)
        with pytest.raises(MediaError, match="truncated"):
            list(iter_audio(path, block_seconds=0.1))
    path.write_bytes(data)
    assert len(read_audio(path).samples) == 16000  # whole, it reads


def damage(data: bytes, offset: int, n: int, seed: int = 0) -> bytes:
    """``data`` with ``n`` random bytes from ``offset`` on."""
    out = bytearray(data)
    out[offset : offset + n] = np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()
    return bytes(out)


def test_audio_at_a_rate_no_speech_has_is_refused_before_decoding(tmp_path: Path) -> None:
    import struct

    data = np.zeros(100_000, "<i2").tobytes()  # 200 kB at 1 Hz: 28 hours to analyse, taking gigabytes
    for rate in (1, 3999):
        fmt = struct.pack("<IHHIIHH", 16, 1, 1, rate, 2 * rate, 2, 16)
        path = tmp_path / f"at{rate}.wav"
        path.write_bytes(b"RIFF" + struct.pack("<I", 36 + len(data)) + b"WAVEfmt " + fmt + b"data"
                         + struct.pack("<I", len(data)) + data)  # fmt: skip
        with pytest.raises(MediaError, match=rf"at{rate}\.wav: audio at {rate} Hz; speech needs at least 4000 Hz"):
            read_audio(path)


def test_audio_with_nan_or_infinite_samples_is_refused_naming_the_file(tmp_path: Path) -> None:
    import soundfile

    for bad in (np.nan, np.inf, -np.inf):
        samples = np.zeros(16000, np.float32)
        samples[5000] = bad
        path = tmp_path / f"bad{bad}.wav"
        soundfile.write(path, samples, 16000, subtype="FLOAT")
        with pytest.raises(MediaError, match=r"bad.*\.wav: the audio holds NaN or infinite samples"):
            read_audio(path)


def test_a_frame_rate_no_video_has_is_read_off_the_frames_times(tmp_path: Path) -> None:
    from fractions import Fraction

    import av

    from avlips.media import video_rate

    path = tmp_path / "declares1000.mkv"  # frames 40 ms apart in a stream that declares 1000 fps
    with av.open(str(path), "w") as out:
        stream = out.add_stream("mpeg4", rate=1000)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        stream.codec_context.time_base = Fraction(1, 1000)
        for i in range(10):
            frame = av.VideoFrame.from_ndarray(np.full((48, 64, 3), 20 * i, np.uint8), format="rgb24")
            frame.pts, frame.time_base = 40 * i, Fraction(1, 1000)
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode(None):
            out.mux(packet)
    assert video_rate(path) is None  # not believed: beyond --fps's range
    video = read_video(path)
    assert video.fps == pytest.approx(25.0) and video.n_frames == 10


def test_damaged_frames_of_a_grid_clip_are_marked(tmp_path: Path, clip: Path) -> None:
    # 16 random bytes 40% into the file: the decoder conceals damaged macroblocks of one P frame, whose errors every
    # later frame of its group of pictures (12 frames, I then P) inherits.
    data = clip.read_bytes()
    bad = tmp_path / "damaged.mpg"
    bad.write_bytes(damage(data, int(0.4 * len(data)), 16, seed=1))
    with pytest.raises(MediaError, match=r"damaged\.mpg: the file is corrupt.*decoder reports 'mpeg1video: "):
        read_video(bad)
    video = read_video(bad, strict=False)
    good = read_video(clip)
    assert video.n_frames == 75 and not good.damaged.any() and good.damage == ()
    np.testing.assert_array_equal(np.flatnonzero(video.damaged), np.arange(30, 36))  # up to the I frame at 36
    assert video.n_damaged == 6 and video.damage and video.damage[0].startswith("mpeg1video: ")
    changed = np.flatnonzero(np.any(video.frames != good.frames, axis=(1, 2, 3)))
    assert changed.size and set(changed) <= set(np.flatnonzero(video.damaged))  # every changed frame is marked
    np.testing.assert_array_equal(video.times, good.times)
    # The audio of the clip is intact and reads as before.
    np.testing.assert_array_equal(read_audio(bad).samples, read_audio(clip).samples)


def test_lost_frames_and_damage_at_the_end(tmp_path: Path, clip: Path) -> None:
    import re

    data = bytearray(clip.read_bytes())
    pictures = [m.start() for m in re.finditer(re.escape(b"\x00\x00\x01\x00"), data)]  # MPEG-1 picture start codes
    assert len(pictures) == 75
    data[pictures[20] : pictures[20] + 4] = b"\xff" * 4  # picture 20 runs into picture 19: lost, 19 damaged
    lost = tmp_path / "lost.mpg"
    lost.write_bytes(bytes(data))
    video = read_video(lost, strict=False)
    assert video.n_frames == 74
    np.testing.assert_allclose(video.times, np.delete(np.arange(75), 20) / 25, atol=1e-9)  # a gap at 0.8 s
    np.testing.assert_array_equal(np.flatnonzero(video.damaged), [19, 20, 21, 22])  # up to the I frame (frame 24)
    data = clip.read_bytes()
    end = tmp_path / "end.mpg"  # the last frame's data damaged: as good as truncated
    end.write_bytes(damage(data, len(data) - 3000, 64, seed=2))
    with pytest.raises(MediaError, match=r"end\.mpg: the file is (truncated|corrupt)"):
        read_video(end, strict=False)


def textured_frames(n: int) -> np.ndarray:
    """A random texture moving 1 px down and 2 px right per frame: H.264 P and B frames with real residuals."""
    tex = np.random.default_rng(0).integers(0, 256, (96 + n, 128 + 2 * n, 3), dtype=np.uint8)
    return np.stack([tex[i : i + 96, 2 * i : 2 * i + 128] for i in range(n)])


def test_damaged_h264_frames_are_marked(tmp_path: Path) -> None:
    # Which damage H.264 notices depends on the bytes x264 wrote: damage the second half of one frame's packet after
    # another until the decoder reports it, then every frame that decodes differently must be marked.
    src = tmp_path / "clip.mp4"
    write_video(src, textured_frames(40), 25, threads=1)
    good = read_video(src)
    with av.open(str(src)) as container:
        packets = sorted((p.pts, p.pos, p.size) for p in container.demux(container.streams.video[0]) if p.size)
    data = src.read_bytes()
    bad = tmp_path / "damaged.mp4"
    for _, pos, size in packets[20:36]:
        bad.write_bytes(damage(data, pos + size // 2, size // 2))
        try:
            video = read_video(bad, strict=False)
        except MediaError:
            continue  # damage the decoder reports but cannot place, or at the end: refused
        if video.n_damaged:
            break
    else:
        pytest.fail("no damaged packet was reported by the decoder")
    assert video.n_frames == 40 and 0 < video.n_damaged < 40 and not video.damaged[0]
    changed = np.flatnonzero(np.any(video.frames != good.frames, axis=(1, 2, 3)))
    assert set(changed) <= set(np.flatnonzero(video.damaged))
    with pytest.raises(MediaError, match=r"damaged\.mp4: the file is corrupt"):
        read_video(bad)


def test_video_without_audio(tmp_path: Path) -> None:
    path = tmp_path / "silent.mp4"
    write_video(path, gradient_frames(5, 32, 32), 25)
    assert read_video(path).n_frames == 5
    with pytest.raises(MediaError, match=r"silent\.mp4: no audio track"):
        read_audio(path)


def test_audio_file_has_no_video(tmp_path: Path) -> None:
    path = tmp_path / "speech.wav"
    write_audio(path, tone(0.1, 16000))
    with pytest.raises(MediaError, match=r"speech\.wav: no video stream"):
        read_video(path)


@pytest.mark.parametrize(
    ("content", "message"),
    [(b"", "empty"), (b"this is not a video\n" * 10, "not a media file"), (bytes(range(256)) * 40, "not a media file")],
)
def test_not_media(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "bad.mp4"
    path.write_bytes(content)
    for reader in (read_video, read_audio):
        with pytest.raises(MediaError, match=rf"bad\.mp4: .*{message}"):
            reader(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(MediaError, match="no such file"):
        read_video(tmp_path / "nothing.mpg")


def x264_threads(path: Path) -> int:
    """The thread count x264 wrote into its settings message in the stream."""
    import re

    found = re.search(rb"[ :]threads=(\d+)", path.read_bytes())
    assert found is not None, "x264 settings not found in the stream"
    return int(found.group(1))


_WRITE_NOISE = """
import sys
import numpy as np
from avlips.media import write_video
frames = np.random.default_rng(0).integers(0, 256, (6, 288, 360, 3), dtype=np.uint8)
write_video(sys.argv[1], frames, 25, threads=int(sys.argv[2]))
"""


def test_write_video_threads_give_reproducible_bytes(tmp_path: Path) -> None:
    # Noisy frames at GRID's size: enough macroblock rows for x264 to use several threads when asked. Each file is
    # written by a fresh process, as two runs of a program would write it.
    import subprocess
    import sys

    paths = {name: tmp_path / f"{name}.mp4" for name in ("one_a", "one_b", "two")}
    for name, path in paths.items():
        threads = "2" if name == "two" else "1"
        subprocess.run([sys.executable, "-c", _WRITE_NOISE, str(path), threads], check=True, timeout=120)
    assert paths["one_a"].read_bytes() == paths["one_b"].read_bytes()
    assert x264_threads(paths["one_a"]) == 1
    assert x264_threads(paths["two"]) == 2  # the keyword reaches the encoder
    assert read_video(paths["one_a"]).frames.shape == (6, 288, 360, 3)


def test_write_video_rejects_bad_input_and_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "v.mp4"
    with pytest.raises(InputShapeError, match="no frames"):
        write_video(out, [], 25)
    with pytest.raises(InputShapeError, match="frame 1"):
        write_video(out, [np.zeros((16, 16, 3), np.uint8), np.zeros((16, 18, 3), np.uint8)], 25)
    with pytest.raises(InputShapeError, match="RGB"):
        write_video(out, np.zeros((3, 16, 16), np.uint8), 25)
    with pytest.raises(InputShapeError, match="fps"):
        write_video(out, np.zeros((3, 16, 16, 3), np.uint8), 0)
    # each message names the file being written
    for frames, fps, kw in (
        ([np.zeros((16, 16, 3), np.uint8), np.zeros((16, 18, 3), np.uint8)], 25, {}),
        (np.zeros((3, 16, 16), np.uint8), 25, {}),
        (np.full((3, 16, 16, 3), np.nan), 25, {}),
        (np.zeros((3, 16, 16, 3), np.uint8), 0, {}),
        (np.zeros((3, 16, 16, 3), np.uint8), 25, {"threads": 0}),
        (np.zeros((3, 16, 16, 3), np.uint8), 25, {"audio": Audio(np.zeros((2, 5), np.float32), 16000)}),
    ):
        with pytest.raises(InputShapeError) as info:
            write_video(out, frames, fps, **kw)  # type: ignore[arg-type]
        assert str(out) in str(info.value)
    with pytest.raises(MediaError, match="suffix"):
        write_video(tmp_path / "v.gif", np.zeros((3, 16, 16, 3), np.uint8), 25)
    for threads in (0, -1, 1.5):
        with pytest.raises(InputShapeError, match="threads"):
            write_video(out, np.zeros((3, 16, 16, 3), np.uint8), 25, threads=threads)  # type: ignore[arg-type]

    def failing() -> object:
        yield np.zeros((16, 16, 3), np.uint8)
        raise RuntimeError("source failed")

    with pytest.raises(RuntimeError):
        write_video(out, failing(), 25)  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []


def test_write_audio_rejects_bad_input(tmp_path: Path) -> None:
    with pytest.raises(MediaError, match="suffix"):
        write_audio(tmp_path / "a.mp3", tone(0.1, 8000))
    with pytest.raises(InputShapeError):
        write_audio(tmp_path / "a.wav", Audio(np.zeros(0, np.float32), 8000))
    with pytest.raises(InputShapeError):
        write_audio(tmp_path / "a.wav", Audio(np.full(10, np.nan, np.float32), 8000))
    assert list(tmp_path.iterdir()) == []


def write_offset_clip(path: Path, video_start_frames: int, audio_start_samples: int) -> None:
    """An mkv whose video and audio streams start at chosen times (video 25 fps, audio 8 kHz)."""
    with av.open(str(path), "w") as c:
        vs = c.add_stream("libx264", rate=Fraction(25))
        vs.width, vs.height, vs.pix_fmt = 64, 48, "yuv420p"
        aus = c.add_stream("pcm_s16le", rate=8000, layout="mono")
        for i, f in enumerate(gradient_frames(10, 48, 64)):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts = video_start_frames + i
            c.mux(vs.encode(vf))
        c.mux(vs.encode(None))
        af = av.AudioFrame.from_ndarray(tone(0.5, 8000).samples[None, :], format="fltp", layout="mono")
        af.sample_rate, af.pts = 8000, audio_start_samples
        c.mux(aus.encode(af))
        c.mux(aus.encode(None))


@pytest.mark.parametrize(("video_start", "audio_start"), [(10, 1600), (0, 1600), (5, 0)])
def test_streams_share_the_file_clock(tmp_path: Path, video_start: int, audio_start: int) -> None:
    path = tmp_path / "offset.mkv"
    write_offset_clip(path, video_start, audio_start)
    video, audio = read_video(path), read_audio(path)
    origin = min(video_start / 25, audio_start / 8000)  # the container starts with its earliest stream
    np.testing.assert_allclose(video.times, video_start / 25 - origin + np.arange(10) / 25, atol=1e-3)
    assert audio.start == pytest.approx(audio_start / 8000 - origin, abs=1e-3)
    assert audio.duration == pytest.approx(0.5, abs=1e-3)


def test_has_audio(tmp_path: Path, clip: Path) -> None:
    assert has_audio(clip)
    silent = tmp_path / "silent.mp4"
    write_video(silent, gradient_frames(3, 16, 16), 25)
    assert not has_audio(silent)
