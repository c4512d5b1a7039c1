"""Decoding and encoding audio and video with PyAV: the only module of avlips that touches codecs.

Reading
    :func:`read_video` decodes every frame of the first video stream of any container FFmpeg knows (the GRID ``.mpg``
    with MPEG-1 video, ``.mp4``, ``.mov``, ``.avi``, ``.mkv``) to RGB ``uint8`` frames with their presentation
    times; :func:`iter_video` does the same one frame at a time. :func:`read_audio` decodes the first audio stream of
    any file (video containers included, ``.wav``, ``.flac``) to a mono ``float32`` mix, the mean of the channels,
    resampled with soxr (high quality) when a ``sample_rate`` is asked for.

The clock
    Times are seconds on the file's own clock, counted from the container's start (the earliest stream start), so
    the video times of a file and the ``start`` of its audio track are on one clock: ``Audio.start`` is the time of
    the first audio sample. A separate audio file (``.wav``) starts at 0, and so is taken to start with the video.
    Video frame times come from the stream's presentation timestamps; where a file has none (or they do not
    increase), from the frame index and the frame rate.

Errors
    A file that is missing, empty, not media, of an unsupported codec, has no stream of the kind needed, or whose
    decoder reports damage (a truncated or corrupt file: FFmpeg's error-level messages while decoding are collected)
    raises :class:`~avlips.errors.MediaError` naming the file and the problem.

Writing
    :func:`write_video` encodes H.264 (yuv420p) video, with AAC audio when given, into ``.mp4`` (or ``.mov``,
    ``.mkv``); :func:`write_audio` writes 16-bit PCM ``.wav`` (or ``.flac``). Both are atomic (a temporary file
    renamed over the target), so a failure never leaves a half-written file.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import av.logging
import numpy as np

from avlips.errors import InputShapeError, MediaError
from avlips.fileio import atomic_path

PathLike = str | os.PathLike[str]

#: Output containers :func:`write_video` knows, by file suffix.
VIDEO_CONTAINERS = {".mp4": "mp4", ".mov": "mov", ".mkv": "matroska"}
#: Output formats :func:`write_audio` knows, by file suffix.
AUDIO_FORMATS = {".wav": "WAV", ".flac": "FLAC"}


@dataclass(frozen=True, eq=False)
class Video:
    """Decoded video frames.

    Attributes
    ----------
    frames
        ``uint8 (T, H, W, 3)`` RGB frames.
    times
        ``(T,)`` float64 presentation time of each frame in seconds, on the file's clock (see the module docstring).
    fps
        The stream's nominal frame rate (frames per second).
    """

    frames: np.ndarray
    times: np.ndarray
    fps: float

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        """``(height, width)`` in pixels."""
        return int(self.frames.shape[1]), int(self.frames.shape[2])

    @property
    def duration(self) -> float:
        """Seconds spanned by the frames: frame count over frame rate."""
        return self.n_frames / self.fps


@dataclass(frozen=True, eq=False)
class Audio:
    """Mono audio.

    Attributes
    ----------
    samples
        ``float32 (N,)`` samples in [-1, 1].
    sample_rate
        Samples per second.
    start
        Time of the first sample in seconds on the file's clock (0 for an audio-only file).
    """

    samples: np.ndarray
    sample_rate: int
    start: float = 0.0

    @property
    def duration(self) -> float:
        """Length in seconds."""
        return len(self.samples) / self.sample_rate


# --------------------------------------------------------------------------------------------------------- reading


@contextmanager
def _ffmpeg_errors() -> Iterator[list[str]]:
    """Collect FFmpeg's error-level log messages (decoder damage reports) while decoding.

    FFmpeg conceals damage (a truncated last picture, a corrupt slice) and goes on; its log is the only place where
    the damage shows, so the messages are captured and turned into a :class:`MediaError` by the caller. The log level
    is process-wide in FFmpeg; it is restored afterwards.
    """
    previous = av.logging.get_level()
    av.logging.set_level(av.logging.ERROR)
    messages: list[str] = []
    try:
        with av.logging.Capture(local=False) as logs:
            yield messages
    finally:
        av.logging.set_level(previous)
    messages.extend(f"{name}: {text.strip()}" for level, name, text in logs if level <= av.logging.ERROR)


def _open(path: PathLike) -> Any:
    p = Path(path)
    if not p.is_file():
        raise MediaError(f"{p}: no such file")
    if p.stat().st_size == 0:
        raise MediaError(f"{p}: the file is empty")
    try:
        return av.open(str(p), mode="r")
    except av.FFmpegError as exc:
        raise MediaError(f"{p}: not a media file FFmpeg can read ({exc.strerror or exc})") from exc


def _check_damage(path: PathLike, messages: list[str]) -> None:
    if messages:
        more = f" (and {len(messages) - 1} more)" if len(messages) > 1 else ""
        raise MediaError(f"{Path(path)}: the file is corrupt or truncated: the decoder reports {messages[0]!r}{more}")


def _container_start(container: Any) -> float:
    start = container.start_time
    return 0.0 if start is None else float(start) / av.time_base


def has_audio(path: PathLike) -> bool:
    """Whether the media file ``path`` has at least one audio stream (nothing is decoded).

    Raises
    ------
    MediaError
        Missing, empty or not a media file.
    """
    with _open(path) as container:
        return len(container.streams.audio) > 0


def _video_stream(container: Any, path: PathLike) -> Any:
    if not container.streams.video:
        kinds = sorted({s.type for s in container.streams}) or ["none"]
        raise MediaError(f"{Path(path)}: no video stream in the file (streams: {', '.join(kinds)})")
    stream = container.streams.video[0]
    if stream.codec_context is None or not stream.codec_context.name:
        raise MediaError(f"{Path(path)}: the video codec is not supported")
    stream.thread_type = "AUTO"
    return stream


def _nominal_fps(stream: Any) -> float | None:
    for rate in (stream.average_rate, stream.guessed_rate, stream.base_rate):
        if rate is not None and float(rate) > 0 and math.isfinite(float(rate)):
            return float(rate)
    return None


def _decode_frames(container: Any, stream: Any, path: PathLike) -> Iterator[tuple[float, np.ndarray]]:
    origin = _container_start(container)
    try:
        for frame in container.decode(stream):
            t = float(frame.pts * frame.time_base) - origin if frame.pts is not None else math.nan
            yield t, frame.to_ndarray(format="rgb24")
    except av.FFmpegError as exc:
        raise MediaError(f"{Path(path)}: cannot decode the video ({exc.strerror or exc})") from exc


def iter_video(path: PathLike) -> Iterator[tuple[float, np.ndarray]]:
    """Decode the first video stream of ``path`` one frame at a time.

    Yields
    ------
    time, frame
        Presentation time in seconds on the file's clock (raw, from the stream's timestamps; ``None`` timestamps
        are yielded as NaN) and the ``uint8 (H, W, 3)`` RGB frame.

    Raises
    ------
    MediaError
        The file cannot be opened, has no video stream, or the decoder reports damage (raised after the last frame).
    """
    container = _open(path)
    with container, _ffmpeg_errors() as messages:
        yield from _decode_frames(container, _video_stream(container, path), path)
    _check_damage(path, messages)


def read_video(path: PathLike) -> Video:
    """Decode every frame of the first video stream of ``path``.

    Parameters
    ----------
    path
        Any container FFmpeg reads (``.mpg``, ``.mp4``, ``.mov``, ``.avi``, ``.mkv``, ...).

    Returns
    -------
    Video
        RGB frames, their presentation times in seconds (from the stream's timestamps, or index / fps where the
        file has none or they do not increase) and the nominal frame rate.

    Raises
    ------
    MediaError
        Missing, empty, not media, no video stream, no frames, or damaged (truncated / corrupt).
    """
    times: list[float] = []
    frames: list[np.ndarray] = []
    container = _open(path)
    with container, _ffmpeg_errors() as messages:
        stream = _video_stream(container, path)
        fps = _nominal_fps(stream)
        for t, frame in _decode_frames(container, stream, path):
            times.append(t)
            frames.append(frame)
    _check_damage(path, messages)
    if not frames:
        raise MediaError(f"{Path(path)}: the video stream holds no decodable frames")
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise MediaError(f"{Path(path)}: the frame size changes within the video ({sorted(shapes)}); not supported")
    t_arr = np.asarray(times, dtype=np.float64)
    if fps is None:
        steps = np.diff(t_arr[np.isfinite(t_arr)])
        steps = steps[steps > 0]
        if steps.size == 0:
            raise MediaError(f"{Path(path)}: the video has no frame rate and its frames no usable timestamps")
        fps = 1.0 / float(np.median(steps))
    if not np.all(np.isfinite(t_arr)) or np.any(np.diff(t_arr) <= 0):
        first = float(t_arr[0]) if math.isfinite(float(t_arr[0])) else 0.0
        t_arr = first + np.arange(len(frames), dtype=np.float64) / fps
    return Video(frames=np.stack(frames), times=t_arr, fps=float(fps))


def read_audio(path: PathLike, *, sample_rate: int | None = None) -> Audio:
    """Decode the first audio stream of ``path`` to mono float audio.

    Parameters
    ----------
    path
        Any file with an audio track: ``.wav``, ``.flac``, or a video container (the GRID ``.mpg`` holds MP2 at
        44.1 kHz stereo).
    sample_rate
        Resample to this rate (soxr, high quality); ``None`` keeps the file's rate.

    Returns
    -------
    Audio
        The mean of the channels as ``float32`` in [-1, 1], its rate, and the time of its first sample on the file's
        clock.

    Raises
    ------
    MediaError
        Missing, empty, not media, no audio stream, an empty audio track, or damaged.
    """
    if sample_rate is not None and (int(sample_rate) != sample_rate or sample_rate <= 0):
        raise InputShapeError(f"sample_rate must be a positive integer, got {sample_rate!r}")
    p = Path(path)
    chunks: list[np.ndarray] = []
    container = _open(p)
    with container, _ffmpeg_errors() as messages:
        if not container.streams.audio:
            kinds = sorted({s.type for s in container.streams}) or ["none"]
            raise MediaError(f"{p}: no audio track in the file (streams: {', '.join(kinds)}); give an audio file")
        stream = container.streams.audio[0]
        origin = _container_start(container)
        rate = int(stream.rate or stream.codec_context.sample_rate or 0)
        if rate <= 0:
            raise MediaError(f"{p}: the audio track has no sample rate")
        # Planar float at the native rate and layout; channels are averaged below (a plain mean, no weighting).
        resampler = av.AudioResampler(format="fltp", rate=rate)
        start: float | None = None
        end: float | None = None  # the end of the last packet: where encoder padding of the last frame begins
        try:
            for packet in container.demux(stream):
                if packet.pts is not None and packet.duration and packet.time_base is not None:
                    packet_end = float((packet.pts + packet.duration) * packet.time_base) - origin
                    end = packet_end if end is None else max(end, packet_end)
                for frame in packet.decode():
                    if start is None and frame.pts is not None:
                        start = float(frame.pts * frame.time_base) - origin
                    for out in resampler.resample(frame):
                        chunks.append(out.to_ndarray().mean(axis=0, dtype=np.float32))
            for out in resampler.resample(None):
                chunks.append(out.to_ndarray().mean(axis=0, dtype=np.float32))
        except av.FFmpegError as exc:
            raise MediaError(f"{p}: cannot decode the audio ({exc.strerror or exc})") from exc
    _check_damage(p, messages)
    samples = np.concatenate(chunks) if chunks else np.zeros(0, dtype=np.float32)
    if start is not None and end is not None and end > start:
        # AAC pads its last frame to 1024 samples; mp4 / mov record the true length in the last packet's duration.
        samples = samples[: max(1, int(round((end - start) * rate)))]
    if samples.size == 0:
        raise MediaError(f"{p}: the audio track holds no samples")
    np.clip(samples, -1.0, 1.0, out=samples)
    if sample_rate is not None and sample_rate != rate:
        samples = resample_audio(samples, rate, int(sample_rate))
        rate = int(sample_rate)
    return Audio(samples=samples.astype(np.float32, copy=False), sample_rate=rate, start=start or 0.0)


def resample_audio(samples: np.ndarray, rate: int, target_rate: int) -> np.ndarray:
    """Resample mono ``samples`` from ``rate`` to ``target_rate`` Hz with soxr (high quality), as ``float32``."""
    import soxr  # type: ignore[import-untyped]  # a dependency of librosa

    x = np.asarray(samples, dtype=np.float32)
    if x.ndim != 1:
        raise InputShapeError(f"expected mono samples (N,), got shape {x.shape}")
    if rate == target_rate:
        return x
    return np.asarray(soxr.resample(x, rate, target_rate, quality="HQ"), dtype=np.float32)


# --------------------------------------------------------------------------------------------------------- writing


def _even(frame: np.ndarray) -> np.ndarray:
    """Pad a frame to even height and width by repeating its last row / column (yuv420p needs even sizes)."""
    h, w = frame.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return frame
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def _check_frame(frame: np.ndarray, index: int, shape: tuple[int, ...] | None, path: Path) -> np.ndarray:
    f = np.asarray(frame)
    if f.ndim != 3 or f.shape[2] != 3:
        raise InputShapeError(f"{path}: frame {index} must be (H, W, 3) RGB, got shape {f.shape}")
    if shape is not None and f.shape != shape:
        raise InputShapeError(f"{path}: frame {index} has shape {f.shape}, the first frame {shape}; all must match")
    if f.dtype != np.uint8:
        if not np.issubdtype(f.dtype, np.number) or not np.all(np.isfinite(f)):
            raise InputShapeError(f"{path}: frame {index} must be uint8 (or finite numbers in [0, 255]), got {f.dtype}")
        f = np.clip(np.rint(f), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(f)


def write_video(
    path: PathLike,
    frames: Iterable[np.ndarray] | np.ndarray,
    fps: float,
    *,
    audio: Audio | None = None,
    crf: int = 18,
    threads: int | None = None,
) -> None:
    """Encode frames (and audio) into a video file, atomically.

    Parameters
    ----------
    path
        ``.mp4`` (or ``.mov``, ``.mkv``).
    frames
        RGB frames ``(H, W, 3)``, all the same size: an array ``(T, H, W, 3)`` or any iterable, so a long video
        need not be held in memory. ``uint8``; other numbers are rounded and clipped to [0, 255]. An odd height or
        width is padded to even by repeating the last row / column (H.264 yuv420p needs even sizes).
    fps
        Frame rate; frame ``i`` is shown at ``i / fps`` seconds.
    audio
        Mono audio to mux as AAC, starting with the first frame; ``None`` writes video only.
    crf
        x264 constant rate factor (lower is better quality; 18 is visually near lossless).
    threads
        x264 encoder threads; None: the codec's default (one per core or so, the fastest). x264's output depends on
        its thread count, and the default count on the machine's cores, so the bytes (and a grey level here and
        there in the decoded frames) may differ between machines; ``threads=1`` makes the encoding independent of
        the machine's cores, more slowly: two runs of a program write the same bytes for the same frames (tested).
        Not yet explained: after other encoding and decoding in the same process, a single-threaded file has been
        seen to differ a little from the next one written with the same frames.

    Raises
    ------
    MediaError
        An unsupported suffix or an encoder failure; nothing is left at ``path``.
    InputShapeError
        No frames, frames of different sizes or not RGB, a bad frame rate or thread count.
    """
    p = Path(path)
    fmt = VIDEO_CONTAINERS.get(p.suffix.lower())
    if fmt is None:
        raise MediaError(f"{p}: cannot write video with suffix {p.suffix!r}; use one of {sorted(VIDEO_CONTAINERS)}")
    if not (isinstance(fps, int | float) and math.isfinite(fps) and fps > 0):
        raise InputShapeError(f"{p}: fps must be a positive number, got {fps!r}")
    if threads is not None and not (isinstance(threads, int | np.integer) and threads >= 1):
        raise InputShapeError(f"{p}: threads must be a positive integer or None, got {threads!r}")
    if audio is not None and (audio.samples.ndim != 1 or audio.sample_rate <= 0):
        raise InputShapeError(f"{p}: audio must be mono (N,) with a positive rate, got {audio.samples.shape}")
    iterator = iter(frames)
    try:
        first = _check_frame(next(iterator), 0, None, p)
    except StopIteration:
        raise InputShapeError(f"{p}: no frames to write") from None
    shape = first.shape
    rate = Fraction(fps).limit_denominator(1001)
    try:
        with atomic_path(p) as tmp, av.open(str(tmp), mode="w", format=fmt) as container:
            even = _even(first)
            vstream = container.add_stream("libx264", rate=rate)
            vstream.width, vstream.height = even.shape[1], even.shape[0]
            vstream.pix_fmt = "yuv420p"
            vstream.options = {"crf": str(int(crf)), "preset": "veryfast"}
            if threads is not None:
                vstream.codec_context.thread_count = int(threads)
            astream = None
            if audio is not None:
                astream = container.add_stream("aac", rate=int(audio.sample_rate), layout="mono")
            index = 0
            frame: np.ndarray | None = first
            while frame is not None:
                vf = av.VideoFrame.from_ndarray(_even(frame), format="rgb24")
                vf.pts = index
                container.mux(vstream.encode(vf))
                index += 1
                try:
                    frame = _check_frame(next(iterator), index, shape, p)
                except StopIteration:
                    frame = None
            container.mux(vstream.encode(None))
            if astream is not None and audio is not None and audio.samples.size:
                samples = np.clip(np.asarray(audio.samples, dtype=np.float32), -1.0, 1.0)
                af = av.AudioFrame.from_ndarray(np.ascontiguousarray(samples[None, :]), format="fltp", layout="mono")
                af.sample_rate = int(audio.sample_rate)
                af.pts = 0
                container.mux(astream.encode(af))  # the encoder cuts it into AAC frames itself
                container.mux(astream.encode(None))
    except av.FFmpegError as exc:
        raise MediaError(f"{p}: cannot encode the video ({exc.strerror or exc})") from exc


def write_audio(path: PathLike, audio: Audio) -> None:
    """Write mono audio as 16-bit PCM ``.wav`` (or ``.flac``), atomically; samples are clipped to [-1, 1]."""
    import soundfile

    p = Path(path)
    fmt = AUDIO_FORMATS.get(p.suffix.lower())
    if fmt is None:
        raise MediaError(f"{p}: cannot write audio with suffix {p.suffix!r}; use one of {sorted(AUDIO_FORMATS)}")
    samples = np.asarray(audio.samples, dtype=np.float32)
    if samples.ndim != 1 or samples.size == 0 or audio.sample_rate <= 0:
        raise InputShapeError(f"{p}: audio must be non-empty mono (N,) with a positive rate, got {samples.shape}")
    if not np.all(np.isfinite(samples)):
        raise InputShapeError(f"{p}: audio holds NaN or infinite samples")
    with atomic_path(p) as tmp:
        soundfile.write(str(tmp), np.clip(samples, -1.0, 1.0), int(audio.sample_rate), format=fmt, subtype="PCM_16")
