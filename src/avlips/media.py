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
    A file that is missing, empty, not media, of an unsupported codec, or has no stream of the kind needed raises
    :class:`~avlips.errors.MediaError` naming the file and the problem. So does damage: FFmpeg conceals it and goes
    on, so while a file is opened and decoded its log is collected (the demuxer's warnings and everyone's errors) and
    the frames' corrupt flags are read. A truncated file (the demuxer reads a packet short, or the container ends
    early) is always refused. A file whose decoder reports errors is refused by :func:`read_audio` and, by default, by
    :func:`read_video`; ``read_video(path, strict=False)`` accepts damage it can place in frames (a few damaged
    macroblocks, a lost frame) and marks those frames, and the frames predicted from them up to the next key frame,
    in ``Video.damaged``. Damage at the end (the last frame corrupt, frames lost) or that cannot be placed in frames
    is refused there too.

Writing
    :func:`write_video` encodes H.264 (yuv420p) video, with AAC audio when given, into ``.mp4`` (or ``.mov``,
    ``.mkv``); :func:`write_audio` writes 16-bit PCM ``.wav`` (or ``.flac``). Both are atomic (a temporary file
    renamed over the target), so a failure never leaves a half-written file.
"""

from __future__ import annotations

import math
import os
from collections.abc import Generator, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Protocol

import av
import av.logging
import numpy as np

from avlips.errors import InputShapeError, MediaError
from avlips.fileio import atomic_path, not_a_file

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
    damaged
        ``(T,) bool``: the frame has decode errors, follows lost frames, or is predicted from such a frame (up to the
        next key frame). All False unless read with ``strict=False``.
    damage
        What the decoder reported about the damage (``"codec: message"``), for messages.
    """

    frames: np.ndarray
    times: np.ndarray
    fps: float
    damaged: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    damage: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if np.shape(self.damaged) != (self.n_frames,):
            if np.size(self.damaged):
                raise InputShapeError(f"damaged must be ({self.n_frames},), got {np.shape(self.damaged)}")
            object.__setattr__(self, "damaged", np.zeros(self.n_frames, dtype=bool))

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def n_damaged(self) -> int:
        """How many frames are marked ``damaged``."""
        return int(np.count_nonzero(self.damaged))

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

    def blocks(self, seconds: float = 10.0) -> Iterator[np.ndarray]:
        """The samples in consecutive blocks of about ``seconds`` (:func:`write_video` muxes a block at a time)."""
        step = max(int(seconds * self.sample_rate), 1)
        samples = self.samples
        for i in range(0, len(samples), step):
            yield samples[i : i + step]


# --------------------------------------------------------------------------------------------------------- reading


@dataclass
class _DecodeLog:
    """What FFmpeg said while a file was opened and decoded, and what the decoder refused or flagged.

    ``entries`` are ``(level, name, message)`` as PyAV captures them: the demuxer's (named like its format, e.g.
    ``mpeg``, ``wav``) and the decoders' (``mpeg1video``, ``h264``, ``mp2``).
    """

    entries: list[tuple[int, str, str]] = field(default_factory=list)
    demuxer: str = ""
    opened: int = 0  # entries[:opened] came while opening (probing decodes a few frames of every stream)
    failures: list[str] = field(default_factory=list)  # packets the decoder refused (lenient video decoding)
    corrupt_frames: int = 0  # decoded frames FFmpeg flags as corrupt

    def errors(self) -> list[str]:
        """Error-level messages while decoding (``"name: message"``), then the refused packets."""
        found = [
            f"{name}: {text.strip()}" for level, name, text in self.entries[self.opened :] if level <= av.logging.ERROR
        ]
        return found + self.failures

    def truncation(self) -> list[str]:
        """The demuxer's complaints: a packet read short ("Packet corrupt": the file ends inside it) or its errors
        (matroska's "File ended prematurely", mov's "partial file"). Damage here cannot be placed in frames."""
        return [
            f"{name}: {text.strip()}"
            for level, name, text in self.entries
            if name == self.demuxer != "" and (level <= av.logging.ERROR or text.startswith("Packet corrupt"))
        ]


@contextmanager
def _ffmpeg_log() -> Iterator[_DecodeLog]:
    """Collect FFmpeg's warnings and errors (damage reports) while a file is opened and decoded.

    FFmpeg conceals damage (a truncated last picture, a corrupt slice) and goes on; its log and the frames' flags are
    the only places where the damage shows, so the messages are captured and judged by the caller. Opening is
    inside: probing may read a short file to its end. The log level and PyAV's folding of repeated lines (which
    would hide a message identical to the last one of the previous file) are process-wide; both are restored.
    """
    previous, repeated = av.logging.get_level(), av.logging.get_skip_repeated()
    av.logging.set_level(av.logging.WARNING)
    av.logging.set_skip_repeated(False)
    log = _DecodeLog()
    try:
        with av.logging.Capture(local=False) as logs:
            log.entries = logs
            yield log
    finally:
        av.logging.set_level(previous)
        av.logging.set_skip_repeated(repeated)
        log.entries = list(log.entries)


def _open(path: PathLike, log: _DecodeLog | None = None) -> Any:
    p = Path(path)
    why = not_a_file(p)
    if why:
        raise MediaError(f"{p}: {why}")
    if p.stat().st_size == 0:
        raise MediaError(f"{p}: the file is empty")
    try:
        container = av.open(str(p), mode="r")
    except av.FFmpegError as exc:
        raise MediaError(f"{p}: not a media file FFmpeg can read ({exc.strerror or exc})") from exc
    if log is not None:
        log.demuxer, log.opened = str(container.format.name), len(log.entries)
    return container


def _more(items: list[str]) -> str:
    return f" (and {len(items) - 1} more)" if len(items) > 1 else ""


def _check_truncation(path: PathLike, log: _DecodeLog) -> None:
    found = log.truncation()
    if found:
        raise MediaError(
            f"{Path(path)}: the file is truncated or its container is damaged: the demuxer reports {found[0]!r}"
            f"{_more(found)}"
        )


def _check_damage(path: PathLike, log: _DecodeLog) -> None:
    """Refuse any damage: truncation, decoder errors, frames flagged corrupt."""
    _check_truncation(path, log)
    p, errors = Path(path), log.errors()
    if errors:
        raise MediaError(f"{p}: the file is corrupt or truncated: the decoder reports {errors[0]!r}{_more(errors)}")
    if log.corrupt_frames:
        raise MediaError(f"{p}: the file is corrupt: the decoder flags {log.corrupt_frames} frame(s) as damaged")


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


def video_rate(path: PathLike) -> float | None:
    """The nominal frame rate of the file's video stream, from its container (nothing decoded), or None where it
    declares none. MediaError for a missing, empty or non-media file, or one without video."""
    with _open(path) as container:
        return _nominal_fps(_video_stream(container, path))


def video_duration(path: PathLike) -> float | None:
    """The video stream's duration as its container declares it, in seconds (nothing decoded), or None."""
    with _open(path) as container:
        stream = _video_stream(container, path)
        if stream.duration is not None and stream.time_base is not None:
            return float(stream.duration * stream.time_base)
        return None if container.duration is None else float(container.duration) / av.time_base


#: The frame rates a container may declare and be believed (``--fps``'s range): a file declaring 1000 fps for frames
#: 40 ms apart is read by its frames' times instead.
PLAUSIBLE_FPS = (1.0, 240.0)


def _nominal_fps(stream: Any) -> float | None:
    for rate in (stream.average_rate, stream.guessed_rate, stream.base_rate):
        if rate is not None and PLAUSIBLE_FPS[0] <= float(rate) <= PLAUSIBLE_FPS[1]:
            return float(rate)
    return None


@dataclass(frozen=True, eq=False)
class _Frame:
    time: float  # raw, from the timestamps (NaN where there is none)
    rgb: np.ndarray
    corrupt: bool  # FFmpeg flags it: decoded with errors, concealed
    key: bool
    bidirectional: bool  # a B picture: it may be predicted from the next anchor too


def _decode_frames(container: Any, stream: Any, path: PathLike, log: _DecodeLog, *, lenient: bool) -> Iterator[_Frame]:
    """Decode ``stream``; ``lenient`` skips packets the decoder refuses (recorded in ``log.failures``)."""
    origin = _container_start(container)
    try:
        for packet in container.demux(stream):
            try:
                frames = packet.decode()
            except av.FFmpegError as exc:
                if not lenient:
                    raise
                log.failures.append(f"{stream.codec_context.name}: {exc.strerror or exc}")
                continue
            for frame in frames:
                t = float(frame.pts * frame.time_base) - origin if frame.pts is not None else math.nan
                corrupt = bool(frame.is_corrupt)
                log.corrupt_frames += corrupt
                yield _Frame(t, frame.to_ndarray(format="rgb24"), corrupt, bool(frame.key_frame), frame.pict_type == 3)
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
        The file cannot be opened, has no video stream, or is damaged in any way (raised after the last frame).
    """
    with _ffmpeg_log() as log:
        container = _open(path, log)
        with container:
            for frame in _decode_frames(container, _video_stream(container, path), path, log, lenient=False):
                yield frame.time, frame.rgb
    _check_damage(path, log)


def _damaged_frames(frames: list[_Frame], times: np.ndarray, fps: float, lost: bool) -> np.ndarray:
    """Frames with decode errors, and after lost frames (a gap in the timestamps, when ``lost``), with the frames
    predicted from them: on to the next key frame, and back over the B pictures just before (which may refer to
    a damaged anchor or, in a B pyramid, to a damaged B picture)."""
    n = len(frames)
    start = np.array([f.corrupt for f in frames], dtype=bool)
    if lost and n > 1 and np.all(np.isfinite(times)) and np.all(np.diff(times) > 0):
        start[1:] |= np.diff(times) > 1.5 / fps
    damaged = np.zeros(n, dtype=bool)
    for i in np.flatnonzero(start):
        j = i
        while j < n and (j == i or not frames[j].key):
            damaged[j] = True
            j += 1
        k = i - 1
        while k >= 0 and frames[k].bidirectional:
            damaged[k] = True
            k -= 1
    return damaged


def _stream_end(container: Any, stream: Any) -> float | None:
    """Where the container says the stream ends (seconds on the file's clock), or None."""
    if stream.duration is None or stream.time_base is None:
        return None
    start = stream.start_time or 0
    return float((start + stream.duration) * stream.time_base) - _container_start(container)


def read_video(path: PathLike, *, strict: bool = True) -> Video:
    """Decode every frame of the first video stream of ``path``.

    Parameters
    ----------
    path
        Any container FFmpeg reads (``.mpg``, ``.mp4``, ``.mov``, ``.avi``, ``.mkv``, ...).
    strict
        Refuse any damage (the default). ``False`` accepts a damaged but decodable file and marks its damaged
        frames in ``Video.damaged`` (see the module docstring); truncated files are refused either way.

    Returns
    -------
    Video
        RGB frames, their presentation times in seconds (from the stream's timestamps, or index / fps where the
        file has none or they do not increase), the nominal frame rate, and the damaged frames.

    Raises
    ------
    MediaError
        Missing, empty, not media, no video stream, no frames, or damaged (truncated / corrupt).
    """
    decoded: list[_Frame] = []
    p = Path(path)
    with _ffmpeg_log() as log:
        container = _open(p, log)
        with container:
            stream = _video_stream(container, p)
            fps = _nominal_fps(stream)
            decoded.extend(_decode_frames(container, stream, p, log, lenient=not strict))
            end = _stream_end(container, stream)
    if strict:
        _check_damage(p, log)
    else:
        _check_truncation(p, log)
    if not decoded:
        raise MediaError(f"{p}: the video stream holds no decodable frames")
    shapes = {f.rgb.shape for f in decoded}
    if len(shapes) != 1:
        raise MediaError(f"{p}: the frame size changes within the video ({sorted(shapes)}); not supported")
    raw = np.asarray([f.time for f in decoded], dtype=np.float64)
    if fps is None:
        steps = np.diff(raw[np.isfinite(raw)])
        steps = steps[steps > 0]
        if steps.size == 0:
            raise MediaError(f"{p}: the video has no frame rate and its frames no usable timestamps")
        fps = 1.0 / float(np.median(steps))
    t_arr = raw
    if not np.all(np.isfinite(t_arr)) or np.any(np.diff(t_arr) <= 0):
        first = float(t_arr[0]) if math.isfinite(float(t_arr[0])) else 0.0
        t_arr = first + np.arange(len(decoded), dtype=np.float64) / fps
    damaged = np.zeros(len(decoded), dtype=bool)
    errors = log.errors()
    if not strict and (errors or log.corrupt_frames):
        damaged = _damaged_frames(decoded, raw, fps, lost=bool(errors))
        said = errors or [f"{log.corrupt_frames} frame(s) flagged corrupt"]
        if decoded[-1].corrupt:
            raise MediaError(f"{p}: the file is truncated or damaged at its end: its last frame does not decode "
                             f"cleanly (the decoder reports {said[0]!r}{_more(said)})")  # fmt: skip
        if not damaged.any():
            raise MediaError(f"{p}: the file is corrupt: the decoder reports {said[0]!r}{_more(said)}, in no frame "
                             "it can tell")  # fmt: skip
        if end is not None and np.isfinite(raw[-1]) and raw[-1] + 1.0 / fps < end - 1.5 / fps:
            raise MediaError(f"{p}: the file is truncated or damaged at its end: its frames end at "
                             f"{raw[-1] + 1 / fps:.2f} s, its stream at {end:.2f} s")  # fmt: skip
        return Video(np.stack([f.rgb for f in decoded]), t_arr, float(fps), damaged=damaged, damage=tuple(said))
    return Video(frames=np.stack([f.rgb for f in decoded]), times=t_arr, fps=float(fps))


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
    # One decoder for both: the blocks of iter_audio joined (a long file is held once, as the result).
    stream = iter_audio(path, sample_rate=sample_rate, block_seconds=60.0)
    blocks = list(stream)
    samples = blocks[0] if len(blocks) == 1 else np.concatenate([np.zeros(0, np.float32), *blocks])
    return Audio(samples=samples, sample_rate=stream.sample_rate or stream.native_rate, start=stream.start)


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
    audio: AudioBlocks | None = None,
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
        Mono audio to mux as AAC, starting with the first frame: an :class:`Audio` (or anything with
        ``sample_rate`` and ``blocks()``, e.g. an :class:`AudioFile` decoded again block by block), encoded a block at
        a time; ``None`` writes video only.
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
    if audio is not None and not (isinstance(audio.sample_rate, int | np.integer) and audio.sample_rate > 0):
        raise InputShapeError(f"{p}: audio must have a positive integer sample rate, got {audio.sample_rate!r}")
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
            if astream is not None and audio is not None:
                _mux_audio(container, astream, audio, p)
    except av.FFmpegError as exc:
        raise MediaError(f"{p}: cannot encode the video ({exc.strerror or exc})") from exc


class AudioBlocks(Protocol):
    """Audio given a block at a time (:meth:`Audio.blocks`): what :func:`write_video` muxes."""

    @property
    def sample_rate(self) -> int: ...

    def blocks(self, seconds: float = ...) -> Iterator[np.ndarray]: ...


def _mux_audio(container: Any, astream: Any, audio: AudioBlocks, path: Path) -> None:
    """Encode ``audio`` a block at a time (the AAC encoder cuts the blocks into its frames): bounded memory."""
    pts = 0
    for block in audio.blocks():
        samples = np.asarray(block, dtype=np.float32)
        if samples.ndim != 1:
            raise InputShapeError(f"{path}: audio must be mono (N,) blocks, got {samples.shape}")
        if not samples.size:
            continue
        samples = np.clip(samples, -1.0, 1.0)
        af = av.AudioFrame.from_ndarray(np.ascontiguousarray(samples[None, :]), format="fltp", layout="mono")
        af.sample_rate = int(audio.sample_rate)
        af.pts = pts
        pts += samples.size
        container.mux(astream.encode(af))
    container.mux(astream.encode(None))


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


# ------------------------------------------------------------------------------------------------- reading in blocks

#: Native samples held back while the packets' ends may still cut them (AAC's padding of its last frame, at most
#: one frame of 1024 or 2048 samples), when a file's packets give no end yet.
_HOLD_SAMPLES = 1 << 15


class AudioStream:
    """The first audio track of a file, decoded and resampled a block at a time: :func:`iter_audio`'s iterator.

    Iterating gives ``float32`` mono blocks whose concatenation is ``read_audio(path, sample_rate=...).samples``
    exactly (soxr's streaming resampler gives the same samples as its one-shot one). What the file says is filled in
    as it is read: ``native_rate`` and ``expected_duration`` (what the container declares, None if nothing; an
    estimate, e.g. for the space to set aside) once the first block is out, ``start`` (the first sample's time on
    the file's clock), and ``n_native`` / ``n_samples``, the native and output samples so far (the totals once
    exhausted). Memory is a block or two, whatever the file's length.
    """

    def __init__(self, path: PathLike, *, sample_rate: int | None = None, block_seconds: float = 10.0) -> None:
        if sample_rate is not None and (int(sample_rate) != sample_rate or sample_rate <= 0):
            raise InputShapeError(f"sample_rate must be a positive integer, got {sample_rate!r}")
        if not (math.isfinite(block_seconds) and block_seconds > 0):
            raise InputShapeError(f"block_seconds must be a positive number, got {block_seconds!r}")
        self.path = Path(path)
        self.sample_rate = None if sample_rate is None else int(sample_rate)
        self.block_seconds = float(block_seconds)
        self.native_rate = 0
        self.expected_duration: float | None = None
        self.start = 0.0
        self.n_native = 0
        self.n_samples = 0
        self._blocks = self._generate()

    def __iter__(self) -> AudioStream:
        return self

    def __next__(self) -> np.ndarray:
        return next(self._blocks)

    def close(self) -> None:
        """Stop reading (the file is closed); further iteration ends at once."""
        self._blocks.close()

    @property
    def duration(self) -> float:
        """Seconds read so far at the native rate (the track's length once exhausted, as ``read_audio``'s)."""
        return self.n_native / self.native_rate if self.native_rate else 0.0

    def _generate(self) -> Generator[np.ndarray, None, None]:
        # FFmpeg's log is captured only while this generator decodes, never across a yield: captures are a stack
        # (the innermost gets the messages), and the caller may decode another file between two blocks (live reads
        # a video beside the audio), so holding one open would take that file's messages.
        p = self.path
        log = _DecodeLog()
        with _ffmpeg_log() as part:
            container = _open(p, part)
        log.entries, log.demuxer, log.opened = list(part.entries), part.demuxer, part.opened
        with container:
            if not container.streams.audio:
                kinds = sorted({s.type for s in container.streams}) or ["none"]
                raise MediaError(
                    f"{p}: no audio track in the file (streams: {', '.join(kinds)}); give an audio file (a file "
                    "cut short before its first audio packet reads this way too)"
                )
            stream = container.streams.audio[0]
            origin = _container_start(container)
            rate = int(stream.rate or stream.codec_context.sample_rate or 0)
            if rate <= 0:
                raise MediaError(f"{p}: the audio track has no sample rate")
            if rate < MIN_AUDIO_RATE:  # no speech there, and a few bytes would declare hours of it
                raise MediaError(f"{p}: audio at {rate} Hz; speech needs at least {MIN_AUDIO_RATE} Hz")
            self.native_rate = rate
            if stream.duration is not None and stream.time_base is not None:
                self.expected_duration = float(stream.duration * stream.time_base)
            elif container.duration is not None:
                self.expected_duration = float(container.duration) / av.time_base
            # uncompressed audio's header tells its length exactly (a WAV's data size): a file cut short on a packet
            # boundary decodes without a word from FFmpeg, so the length is checked against it at the end
            declared = _wav_declared_seconds(p) if stream.codec_context.name.startswith("pcm_") else None
            out_rate = self.sample_rate or rate
            block = max(1, int(round(self.block_seconds * rate)))
            # The same decoding as read_audio's: planar float at the native rate, the plain mean of the channels.
            resampler = av.AudioResampler(format="fltp", rate=rate)
            soxr_stream = None
            if out_rate != rate:
                import soxr  # a dependency of librosa

                soxr_stream = soxr.ResampleStream(rate, out_rate, 1, dtype="float32", quality="HQ")
            packets = container.demux(stream)
            pending: list[np.ndarray] = []
            n_pending = 0
            start: float | None = None
            end: float | None = None  # the end of the last packet: where encoder padding of the last frame begins
            done = False

            def releasable() -> int:
                # Samples before the last packet's end so far are kept whatever comes later (read_audio cuts the
                # rest); without packet ends, all but a margin for the encoder's padding.
                if start is None or end is None or end <= start:
                    return n_pending - _HOLD_SAMPLES
                return min(n_pending, max(1, int(round((end - start) * rate))) - self.n_native)

            while not done:
                with _ffmpeg_log() as part:
                    try:
                        while not done and releasable() < block:
                            packet = next(packets, None)
                            done = packet is None
                            frames = resampler.resample(None) if done else []
                            if packet is not None:
                                if packet.pts is not None and packet.duration and packet.time_base is not None:
                                    packet_end = float((packet.pts + packet.duration) * packet.time_base) - origin
                                    end = packet_end if end is None else max(end, packet_end)
                                for frame in packet.decode():
                                    if start is None and frame.pts is not None:
                                        start = float(frame.pts * frame.time_base) - origin
                                    frames.extend(resampler.resample(frame))
                            for out in frames:
                                chunk = out.to_ndarray().mean(axis=0, dtype=np.float32)
                                pending.append(chunk)
                                n_pending += chunk.size
                    except av.FFmpegError as exc:
                        raise MediaError(f"{p}: cannot decode the audio ({exc.strerror or exc})") from exc
                log.entries.extend(part.entries)
                self.start = start or 0.0
                if done:
                    _check_damage(p, log)  # before the last block: a damaged file never reads through
                    release = n_pending if start is None or end is None or end <= start else releasable()
                else:
                    release = block
                joined = pending[0] if len(pending) == 1 else np.concatenate([np.zeros(0, np.float32), *pending])
                x = joined[: max(release, 0)]
                pending = [joined[x.size :]] if not done and x.size < joined.size else []
                n_pending = 0 if done else joined.size - x.size
                if not np.all(np.isfinite(x)):  # a float file's damage: clipping would turn inf into full scale
                    raise MediaError(f"{p}: the audio holds NaN or infinite samples")
                np.clip(x, -1.0, 1.0, out=x)
                self.n_native += x.size
                if done and self.n_native == 0:
                    raise MediaError(f"{p}: the audio track holds no samples")
                if done and declared is not None and self.n_native < (declared - 0.01) * rate:
                    raise MediaError(
                        f"{p}: the file is truncated: its header declares {declared:.2f} s of audio, it holds "
                        f"{self.n_native / rate:.2f} s"
                    )
                if soxr_stream is not None:
                    x = np.asarray(soxr_stream.resample_chunk(x, last=done), dtype=np.float32)
                if x.size:
                    self.n_samples += x.size
                    yield x


def _wav_declared_seconds(path: Path) -> float | None:
    """The length a RIFF/WAVE file's header declares (its ``data`` chunk's size over the block size), or None: not
    a WAV, a header that gives none (0, or a placeholder near 2**31 or 2**32 as streamed WAVs write), or one that
    cannot be read.
    (FFmpeg's own duration of a WAV comes from the file's size, so it cannot tell a truncated file.)"""
    import struct

    try:
        with open(path, "rb") as fh:
            head = fh.read(12)
            if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"WAVE":
                return None
            rate = align = 0
            for _ in range(64):  # chunks before the data: fmt, LIST, fact, ...
                header = fh.read(8)
                if len(header) < 8:
                    return None
                tag, size = header[:4], struct.unpack("<I", header[4:])[0]
                if tag == b"fmt ":
                    fmt = fh.read(size)
                    if len(fmt) < 16:
                        return None
                    rate, align = struct.unpack("<I", fmt[4:8])[0], struct.unpack("<H", fmt[12:14])[0]
                    if size % 2:
                        fh.seek(1, 1)
                elif tag == b"data":
                    if not rate or not align or size == 0 or size >= 0x7FFF0000:  # placeholders of a streamed WAV
                        return None
                    return size / align / rate
                else:
                    fh.seek(size + size % 2, 1)
    except OSError:
        return None
    return None


def lengths_differ(audio_seconds: float, video_seconds: float) -> bool:
    """Whether a speech file and a face video differ in length by more than half a second and a tenth of the speech:
    likely two recordings rather than one recording's two tracks."""
    return abs(video_seconds - audio_seconds) > max(0.5, 0.1 * audio_seconds)


def length_note(audio: PathLike, audio_s: float, video: PathLike, video_s: float, *, risk: str) -> str | None:
    """The note where a speech file and a face video differ in length (:func:`lengths_differ`), ``risk`` saying what
    pairing two recordings would do (extraction, ``animate`` and ``live`` each say theirs), or None."""
    if not lengths_differ(audio_s, video_s):
        return None
    return (
        f"{audio} ({audio_s:.2f} s) and {video} ({video_s:.2f} s) differ in length: if they are not one recording, "
        f"{risk}"
    )


#: The lowest sample rate of a recording read (the lowest of the feature settings' range): below it a file holds
#: no speech, and 200 kB at 1 Hz would be 28 hours of "audio" to analyse.
MIN_AUDIO_RATE = 4000


def iter_audio(path: PathLike, *, sample_rate: int | None = None, block_seconds: float = 10.0) -> AudioStream:
    """Decode the first audio track of ``path`` in blocks of about ``block_seconds``, resampled to ``sample_rate``.

    The blocks join into exactly what :func:`read_audio` gives (mono ``float32`` in [-1, 1], soxr high quality),
    but only a block or two is ever held, so a long recording is read in bounded memory.

    Raises
    ------
    MediaError
        As :func:`read_audio`, while iterating: at the first block for a file that cannot be opened or has no audio
        track, before the last block for damage or an empty track.
    InputShapeError
        A bad ``sample_rate`` or ``block_seconds`` (at once).
    """
    return AudioStream(path, sample_rate=sample_rate, block_seconds=block_seconds)


class AudioFile(Audio):
    """The audio of a file known by its rate, length and start, its samples decoded only when asked for.

    ``samples`` decodes the file again (as :func:`read_audio`) on every access and keeps nothing, so an
    :class:`Audio` that is needed whole only at the very end (the sound muxed into a rendered video) costs no memory
    until then. Made from an exhausted :class:`AudioStream` (:meth:`from_stream`).
    """

    path: Path
    n_samples: int

    def __init__(self, path: PathLike, *, sample_rate: int, n_samples: int, start: float = 0.0) -> None:
        # Audio is a frozen dataclass: its fields are set as its own __init__ would, without the samples.
        object.__setattr__(self, "path", Path(path))
        object.__setattr__(self, "sample_rate", int(sample_rate))
        object.__setattr__(self, "start", float(start))
        object.__setattr__(self, "n_samples", int(n_samples))

    @classmethod
    def from_stream(cls, stream: AudioStream) -> AudioFile:
        """The audio an exhausted :class:`AudioStream` read, at its native rate."""
        return cls(stream.path, sample_rate=stream.native_rate, n_samples=stream.n_native, start=stream.start)

    @property
    def samples(self) -> np.ndarray:
        """The file's samples at its native rate, decoded now (into one array of the known length: held once).

        Raises
        ------
        MediaError
            The file cannot be read any more, or has changed length since.
        """
        out = np.empty(self.n_samples, dtype=np.float32)
        n = 0
        for block in iter_audio(self.path):
            if n + block.size > out.size:
                raise MediaError(f"{self.path}: the file has changed since it was read (it is longer now)")
            out[n : n + block.size] = block
            n += block.size
        if n != out.size:
            raise MediaError(f"{self.path}: the file has changed since it was read (it is shorter now)")
        return out

    def blocks(self, seconds: float = 10.0) -> Iterator[np.ndarray]:
        """The file's samples decoded again a block at a time (a block or two held, whatever the length).

        Raises
        ------
        MediaError
            The file cannot be read any more, or has changed length since.
        """
        n = 0
        for block in iter_audio(self.path, block_seconds=seconds):
            n += block.size
            if n > self.n_samples:
                raise MediaError(f"{self.path}: the file has changed since it was read (it is longer now)")
            yield block
        if n != self.n_samples:
            raise MediaError(f"{self.path}: the file has changed since it was read (it is shorter now)")

    @property
    def duration(self) -> float:
        return self.n_samples / self.sample_rate

    def __repr__(self) -> str:
        return f"AudioFile({str(self.path)!r}, sample_rate={self.sample_rate}, n_samples={self.n_samples})"
