"""``avlips live``: play speech (and a face video) through the streaming converter, as a live session would.

The audio is cut into chunks of ``chunk_ms`` (what a sound card delivers); each chunk is pushed when it would have
arrived, i.e. at the stream time of its last sample, and the video frames up to that time are pushed with it (a
camera delivers a frame when it is taken). With ``realtime`` the session waits for the wall clock, so the frames
come out at the pace of the speech; without, it runs as fast as it can and *simulates* the arrival times, measuring
only the compute. Either way every output frame gets a latency: the time it came out minus its own time (its
centre, ``t / 200`` s), which is the algorithmic look-ahead, plus the wait for the chunk to fill, plus the compute.

Frames can also go out the moment they are made, as JSON lines (``output="-"``: standard output; ``format="jsonl"``
with a file), one object per 5 ms frame, flushed after each chunk: ``{"t": 0.125, "lips": [...20 PCA coefficients],
"latency_ms": 70.3}``, with ``"au": [...4]`` and ``"au_valid": true`` in the AU modes, and, where the model has the
lip-shape target, ``"arkit": [...27]`` (:data:`avlips.blendshapes.ARKIT_MOUTH_NAMES`), ``"visemes": [...15]``
(:data:`avlips.visemes.OCULUS_VISEMES`) and ``"au_predicted": [...4]`` (:func:`avlips.avatar.frame_fields`). A
program reading the pipe gets each frame within the latency printed at the end.

Sources are files; a capture device (``--audio default`` or ``--audio device:N``, ``--video camera:N``) needs the
``sounddevice`` package and a microphone (or a camera for OpenCV), and a clear error says which is missing.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import re
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from avlips.avatar import shape_target
from avlips.errors import AvlipsError, MediaError, OptionsError, naming_model
from avlips.features.audio import low_rate_note
from avlips.formats import AVATAR_FORMATS, LIVE_FORMATS, STDOUT, check_format_options
from avlips.model.convert import neural_converter
from avlips.modes import check_model_mode, resolve_mode
from avlips.streaming.converter import StreamingConverter, gv_stream_note
from avlips.streaming.rows import Rows

#: Accepted ranges (ms) of the session's settings: beyond them a window would take seconds per frame, or a chunk
#: most of a clip, while nothing is gained (the converter's output converges within 250 ms of look-ahead).
LIMITS_MS: dict[str, tuple[float, float]] = {
    "lookahead_ms": (0.0, 5000.0),
    "past_ms": (0.0, 5000.0),
    "chunk_ms": (0.0, 1000.0),
    "video_delay_ms": (0.0, 1000.0),
}

#: Names that mean "a capture device" rather than a file.
_AUDIO_DEVICE = re.compile(r"^(default|mic|microphone|device(:\d+)?)$")
_VIDEO_DEVICE = re.compile(r"^(camera|webcam|camera:\d+|/dev/video\d+)$")


@dataclass
class LiveReport:
    """What a live session did and how fast.

    Attributes
    ----------
    output
        The trajectory file written (None when not asked for).
    mode
        Conversion mode.
    n_frames
        Lips frames output (at the feature rate).
    duration
        Seconds of speech streamed.
    lookahead_ms
        The MLPG look-ahead.
    algorithmic_latency
        Seconds from a frame's time to the last sample it needs (look-ahead, Δ window, half an analysis window).
    latencies
        ``(n_frames,)`` seconds from each frame's time to its output (algorithmic + waiting for the chunk +
        compute; in real time, measured on the wall clock).
    compute_seconds
        Wall time spent in the converter (face tracking included).
    cpu_seconds
        CPU time of the process over the same calls (all threads; on a busy machine the wall time is longer).
    tracking_seconds
        Of which face tracking.
    chunk_ms
        Audio chunk length.
    realtime
        Whether the session waited for the wall clock.
    """

    output: Path | None
    mode: str
    n_frames: int
    duration: float
    lookahead_ms: float
    algorithmic_latency: float
    latencies: np.ndarray
    compute_seconds: float
    cpu_seconds: float
    tracking_seconds: float
    chunk_ms: float
    realtime: bool
    notes: list[str] = field(default_factory=list)

    @property
    def compute_per_10ms(self) -> float:
        """Milliseconds of compute per 10 ms of speech."""
        return 1000.0 * self.compute_seconds / max(self.duration, 1e-9) * 0.01

    @property
    def cpu_per_10ms(self) -> float:
        """Milliseconds of CPU time per 10 ms of speech."""
        return 1000.0 * self.cpu_seconds / max(self.duration, 1e-9) * 0.01

    @property
    def real_time_factor(self) -> float:
        """Compute time over speech time (below 1: faster than real time)."""
        return self.compute_seconds / max(self.duration, 1e-9)

    def latency_ms(self, q: float) -> float:
        """The ``q``-th percentile of the per-frame latency, in milliseconds (NaN when every frame waited for the end
        of the stream, e.g. with a look-ahead longer than it)."""
        return float(np.percentile(self.latencies, q) * 1000.0) if self.latencies.size else float("nan")

    def summary(self) -> str:
        """The latency figures, one line each."""
        lines = [
            f"streamed {self.duration:.2f} s of speech in {self.chunk_ms:g} ms chunks, mode {self.mode}, "
            f"look-ahead {self.lookahead_ms:g} ms: {self.n_frames} lips frames",
            f"algorithmic latency {self.algorithmic_latency * 1000:.1f} ms (look-ahead + the converter's input reach "
            "+ half window)",
            (
                f"end-to-end latency: median {self.latency_ms(50):.1f} ms, 99th percentile {self.latency_ms(99):.1f} "
                f"ms, max {self.latency_ms(100):.1f} ms {'(wall clock)' if self.realtime else '(simulated arrival)'}"
                if self.latencies.size
                else "end-to-end latency: none measured (every frame waited for the end of the stream: the look-ahead "
                "is longer than the speech)"
            ),
            f"compute {self.compute_per_10ms:.3f} ms per 10 ms of speech, CPU {self.cpu_per_10ms:.3f} ms "
            f"(real-time factor {self.real_time_factor:.3f}"
            + (f", face tracking {1000 * self.tracking_seconds / max(self.duration, 1e-9) * 0.01:.3f} ms)"
               if self.tracking_seconds else ")"),
        ]  # fmt: skip
        return "\n".join(lines)


def is_audio_device(source: str) -> bool:
    """Whether ``source`` names a capture device (``default``, ``mic``, ``device:N``) rather than a file."""
    return bool(_AUDIO_DEVICE.match(str(source))) and not Path(source).exists()


def is_video_device(source: str) -> bool:
    """Whether ``source`` names a camera (``camera``, ``camera:N``, ``/dev/videoN``) rather than a file."""
    return bool(_VIDEO_DEVICE.match(str(source))) and not Path(source).is_file()


def _check_audio_device(source: str) -> None:
    """Raise :class:`MediaError` saying why the capture device cannot be used (on this machine: always)."""
    import importlib

    try:  # optional, and not a dependency: imported by name so that its absence is an ordinary error
        sounddevice: Any = importlib.import_module("sounddevice")
    except (ImportError, OSError) as exc:
        raise MediaError(
            f"{source}: live capture needs the 'sounddevice' package and a microphone ({exc}); "
            "give a file with an audio track instead (--audio FILE)"
        ) from exc
    try:
        devices = [d for d in sounddevice.query_devices() if d.get("max_input_channels", 0) > 0]
    except Exception as exc:  # noqa: BLE001 - PortAudio raises its own error types
        raise MediaError(f"{source}: cannot list the audio devices ({exc}); give a file instead") from exc
    if not devices:
        raise MediaError(f"{source}: this machine has no audio capture device; give a file instead (--audio FILE)")
    raise MediaError(  # pragma: no cover - only where a microphone exists
        f"{source}: capture from a device is not supported by this version; record to a file and give --audio FILE"
    )


def _check_video_device(source: str) -> None:
    import cv2

    index = int(source.rsplit(":", 1)[1]) if ":" in source else 0
    if source.startswith("/dev/video"):
        index = int(source[len("/dev/video") :])
    # OpenCV logs a failed open (several lines, one per capture backend) on its own: our message says it once
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        cap = cv2.VideoCapture(index)
        opened = bool(cap.isOpened())
        cap.release()
    finally:
        cv2.utils.logging.setLogLevel(level)
    if not opened:
        raise MediaError(f"{source}: no camera can be opened on this machine; give a video file instead (--video FILE)")
    raise MediaError(  # pragma: no cover - only where a camera exists
        f"{source}: capture from a camera is not supported by this version; give --video FILE"
    )


def _video_frames(
    path: str | os.PathLike[str], start: float, fps: float, span: list[float] | None = None
) -> Iterator[tuple[float, np.ndarray]]:
    """The frames of ``path`` on the audio clock (``start``: the audio track's first sample on the file's clock).

    By their timestamps while these increase, and from the first one that does not (or is missing) by their index
    at ``fps`` from the first frame's: for a file whose timestamps are all 0 or missing that is the offline reader's
    timing (:func:`avlips.media.read_video`; such a file had given one frame here, and no AUs). A file whose
    timestamps fail midway keeps its earlier ones here, where the offline reader, which sees them all first, retimes
    every frame: a stream cannot look ahead. ``span`` receives the first and last time given.
    """
    from avlips.media import iter_video

    last, first, by_index = -np.inf, None, False
    for k, (t, frame) in enumerate(iter_video(path)):
        ok = t is not None and np.isfinite(t)
        if first is None:
            first = float(t) if ok else 0.0
        if not by_index and (not ok or t - start <= last):
            by_index = True
        when = (first + k / fps if by_index else float(t)) - start
        if when <= last:
            continue  # (a frame timed by its index behind the timestamps before it)
        last = when
        if span is not None:
            span[:] = [span[0] if span else when, when]
        yield when, frame


def setting_error(name: str, value: object) -> str | None:
    """Why ``value`` is no value of the setting ``name`` of :data:`LIMITS_MS` (``"must be ..."``), or None."""
    low, high = LIMITS_MS[name]
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        number = math.nan
    strict = name == "chunk_ms"  # a chunk of 0 ms would never end
    if (low < number if strict else low <= number) and number <= high:
        return None
    span = f"above {low:g} and at most {high:g}" if strict else f"from {low:g} to {high:g}"
    return f"must be a number of milliseconds {span}"


def check_settings(**settings_ms: float) -> None:
    """Refuse a setting of :data:`LIMITS_MS` (by name) that is not a finite number in its range.

    Raises
    ------
    AvlipsError
        Naming the setting, its range and the value given.
    """
    for name, value in settings_ms.items():
        problem = setting_error(name, value)
        if problem is not None:
            raise AvlipsError(f"--{name.replace('_', '-')} {problem}, got {value!r}")


def run_live(
    model: Any,
    audio: str | os.PathLike[str],
    *,
    video: str | os.PathLike[str] | None = None,
    mode: str | None = None,
    lookahead_ms: float = 50.0,
    past_ms: float = 250.0,
    chunk_ms: float = 10.0,
    realtime: bool = False,
    output: str | os.PathLike[str] | None = None,
    tracker: Any | None = None,
    video_delay_ms: float = 0.0,
    converter: str | None = None,
    format: str | None = None,
    fps: float | None = None,
    extended_shapes: str | None = None,
    rig: str | os.PathLike[str] | None = None,
    on_note: Callable[[str], None] | None = None,
) -> LiveReport:
    """Stream a recording through :class:`StreamingConverter` and report the latency.

    Parameters
    ----------
    model
        A :class:`~avlips.model.io.LipsModel` or the path of a model file.
    audio
        A file with an audio track (a video's own, too), or a capture device name (see the module docstring).
    video
        A face video (its frames are tracked as they come, for the AUs), or a camera name; optional.
    mode
        ``speech``, ``au`` or ``speech+au``; default ``speech+au`` with a video, ``speech`` without.
    lookahead_ms, past_ms
        The MLPG window of the converter.
    chunk_ms
        Audio chunk length.
    realtime
        Wait for the wall clock (a live session); otherwise as fast as possible.
    output
        Where to write the trajectory (``.csv``, ``.tsv``, ``.json``, ``.npz``; :mod:`avlips.export`), or ``"-"``:
        JSON lines on standard output, each frame the moment it is made.
    tracker
        A face tracker to use (a :class:`~avlips.features.face.FaceTracker`); one is made when needed.
    video_delay_ms
        See :class:`StreamingConverter`: how much older than a frame's deadline its AUs may be.
    converter
        ``"gmm"`` or ``"neural"``; the model's default when None (see :class:`StreamingConverter`).
    format
        ``"jsonl"``: write ``output`` as JSON lines while the frames are made (a file written as it grows, so a
        reader can follow it; ``"-"`` without a format implies it). One of ``animate``'s data formats
        (:data:`avlips.formats.LIVE_FORMATS`: ``pca``, ``arkit``, ``visemes``, ``rhubarb-json``, ``rhubarb-tsv``,
        ``gltf``): that file (or standard output, for the text formats) from the streamed frames, written once the
        stream has ended, as ``animate`` writes it. None: the trajectory file by its extension, written at the end.
    fps
        The frame rate of the avatar formats (default: the video's with a video, else 25, as ``animate``).
    extended_shapes
        The Rhubarb formats' extended shapes (Rhubarb's ``--extendedShapes``; default ``GHX``).
    rig
        ``format="gltf"``: the head whose ARKit-named morph targets the animation drives.
    on_note
        Called with each note known before the stream starts (the audio's rate, the converter's latency), as soon as
        it is known: a user should learn before the frames come that they will come late. Without it those notes
        are in the report with the others.

    Raises
    ------
    MediaError
        Unreadable media, or a capture device this machine does not have.
    ModelFormatError
        A model file that cannot be read or a model the mode cannot use.
    """
    from avlips.animate import output_format
    from avlips.export import check_fps
    from avlips.fileio import check_output
    from avlips.formats import check_extended_shapes
    from avlips.media import iter_audio
    from avlips.model.io import LipsModel

    check_settings(lookahead_ms=lookahead_ms, past_ms=past_ms, chunk_ms=chunk_ms, video_delay_ms=video_delay_ms)
    model_path = model if isinstance(model, str | os.PathLike) else None
    if format is not None and format not in LIVE_FORMATS:
        raise AvlipsError(f"unknown live output format {format!r}; use one of {', '.join(LIVE_FORMATS)}")
    to_stdout = output is not None and str(output) == STDOUT
    # a ".jsonl" file is JSON lines by its extension, as every other output's format is
    jsonl = format == "jsonl" or (
        format is None and output is not None and (to_stdout or Path(output).suffix.lower() == ".jsonl")
    )
    fmt = None if output is None or jsonl else output_format(output, format)  # written at the end: the data format
    if fmt == "video":
        raise AvlipsError(
            f"{output}: live renders no video; write a trajectory or an avatar format (.csv, .json, --format ...), "
            "or use `avlips animate` for a video and `avlips serve` for a browser"
        )
    check_format_options(fmt, rig, extended_shapes)
    if fps is not None:
        if fmt not in AVATAR_FORMATS:
            raise OptionsError(
                "--fps sets the frame rate of the avatar formats (arkit, visemes, rhubarb-json, rhubarb-tsv, gltf); "
                "the trajectory and the JSON lines have the converter's frames (200 a second)"
            )
        fps = check_fps(fps)
    if extended_shapes is not None:
        check_extended_shapes(extended_shapes)
    if output is not None and not to_stdout:
        # refuse an unknown extension, an unwritable folder or an input before any work
        check_output(
            output,
            what="JSON-lines output" if jsonl else "trajectory" if fmt == "pca" else f"{fmt} output",
            inputs={"model": model_path, "audio": audio, "video": video,
                    "rig": rig},
        )  # fmt: skip
    if is_audio_device(str(audio)):
        _check_audio_device(str(audio))
    if video is not None and is_video_device(str(video)):
        _check_video_device(str(video))
    # (its sample library, most of a model file, is left unread: live renders no video)
    lips_model = model if model_path is None else LipsModel.load(model_path, samples=False)
    mode = resolve_mode(mode, has_video=video is not None)
    with naming_model(model_path):  # what the model cannot do, said with its file's name before any work
        check_model_mode(lips_model.layout.names, mode)
        if (converter or getattr(lips_model, "converter", "gmm")) == "neural":
            neural_converter(lips_model)
        if fmt in AVATAR_FORMATS:
            shape_target(lips_model)
    cfg = lips_model.feature_config
    # The file is read a block at a time as it is played, never whole: memory does not grow with its length. The
    # first block opens it (an unreadable file fails here, before any work) and tells its rate and start.
    sound = iter_audio(audio, sample_rate=cfg.sample_rate, block_seconds=READ_BLOCK_S)
    first = next(sound, None)
    if first is None:
        raise MediaError(f"{audio}: the audio track is empty")
    blocks = itertools.chain([first], sound)
    notes: list[str] = []
    note = low_rate_note(audio, sound.native_rate, cfg.sample_rate)
    if note:
        notes.append(note)
    for extra in (gv_stream_note(lips_model), latency_note(lips_model, mode, lookahead_ms, past_ms, converter)):
        if extra:
            notes.append(extra)
    if on_note is not None:
        for text in notes:
            on_note(text)
        notes = []
    rate = cfg.sample_rate
    video_fps = 25.0
    video_span: list[float] = []  # the first and last frame times the stream saw, for the length note
    frames: Iterator[tuple[float, np.ndarray]] | None = None
    if video is not None and mode != "speech":
        # video times on the driving audio's clock, as the offline extraction puts them (corpus.extract_recording)
        video_fps = _nominal_fps(video)
        frames = _video_frames(video, sound.start, video_fps, video_span)
    if fmt in AVATAR_FORMATS and fps is None:
        from avlips.animate import DEFAULT_FPS

        fps = video_fps if frames is not None else DEFAULT_FPS  # animate's rule: the video's rate, else 25
    own_tracker = None
    if frames is not None and tracker is None:
        from avlips.features.face import FaceTracker

        tracker = own_tracker = FaceTracker()
    stream = None
    if jsonl and output is not None:
        # line-buffered, not atomic: the point is that a reader sees each frame as it is made
        stream = sys.stdout if to_stdout else open(output, "w", encoding="utf-8")  # noqa: SIM115 - closed below
    try:
        export = (
            None if fmt is None or output is None
            else Export(output, fmt, fps, extended_shapes, rig, str(model_path or ""))
        )  # fmt: skip
        with naming_model(model_path):
            report = _play(lips_model, mode, blocks, rate, sound.expected_duration, frames, video_fps, tracker,
                           lookahead_ms=lookahead_ms, past_ms=past_ms, chunk_ms=chunk_ms, realtime=realtime,
                           export=export, audio=audio, video=video, video_delay_ms=video_delay_ms,
                           converter=converter, sink=None if stream is None else jsonl_writer(stream))  # fmt: skip
        report.notes[:0] = notes
        if video is not None and len(video_span) == 2 and str(video) != str(audio):
            from avlips.animate import LENGTH_RISK
            from avlips.media import length_note, video_duration

            # the frames streamed end with the speech: a longer video's length is what its container declares
            seen = video_span[1] - video_span[0] + 1.0 / video_fps
            video_s = max(seen, video_duration(video) or 0.0)
            note = length_note(audio, report.duration, video, video_s, risk=LENGTH_RISK)
            if note:
                report.notes.append(note)
        if output is not None:
            report.output = None if to_stdout else Path(output)
        return report
    except (AvlipsError, OSError) as exc:
        if stream is None or to_stdout:
            raise
        # JSON lines cannot be written atomically (a reader follows them): a failed stream's lines are removed, so
        # that no partial output passes for a whole one (Ctrl-C keeps them: the session's frames so far)
        with contextlib.suppress(OSError):  # (a full disk fails the close's flush too)
            stream.close()
        Path(output).unlink(missing_ok=True)  # type: ignore[arg-type]
        removed = f"the partial JSON lines written to {output} were removed"
        if isinstance(exc, OSError):
            raise MediaError(f"{output}: {exc.strerror or exc} ({removed})") from exc
        exc.args = (f"{exc} ({removed})",)
        raise
    finally:
        sound.close()
        if own_tracker is not None:
            own_tracker.close()
        if stream is not None and not to_stdout:
            stream.close()


@dataclass(frozen=True)
class Export:
    """A data format of ``run_live``'s ``format``, written from the streamed frames once the stream has ended."""

    output: str | os.PathLike[str]  # a path, or "-": standard output
    fmt: str  # avlips.formats.LIVE_FORMATS but jsonl
    fps: float | None  # of the avatar formats
    extended_shapes: str | None = None
    rig: str | os.PathLike[str] | None = None
    model: str = ""  # the model file's name, for the file's meta ("" for a model in memory)


#: What a JSON-lines sink receives per chunk: times (k,), lips (k, K), AUs (k, 4) or None, their valid mask or None,
#: latencies (k,) in seconds.
FrameSink = Callable[
    [np.ndarray, np.ndarray, "np.ndarray | None", "np.ndarray | None", np.ndarray, "dict[str, np.ndarray] | None"], None
]


def jsonl_writer(stream: Any) -> FrameSink:
    """A sink writing each frame as one JSON line on ``stream`` and flushing after each call (see the module
    docstring for the fields)."""

    def write(
        t: np.ndarray,
        y: np.ndarray,
        au: np.ndarray | None,
        valid: np.ndarray | None,
        lat: np.ndarray,
        fields: dict[str, np.ndarray] | None = None,
    ) -> None:
        if t.size == 0:
            return
        lines = []
        for i in range(t.size):
            record: dict[str, Any] = {"t": round(float(t[i]), 6), "lips": np.round(y[i], 6).tolist()}
            if au is not None and valid is not None:
                record["au"] = np.round(au[i], 6).tolist()
                record["au_valid"] = bool(valid[i])
            for name, values in (fields or {}).items():  # a lip-shape model's avatar outputs (avatar.frame_fields)
                record[name] = np.round(values[i], 6).tolist()
            record["latency_ms"] = round(float(lat[i]) * 1000.0, 3)
            lines.append(json.dumps(record, separators=(",", ":")))
        stream.write("\n".join(lines) + "\n")
        stream.flush()

    return write


def latency_note(
    model: Any, mode: str, lookahead_ms: float, past_ms: float, converter: str | None = None
) -> str | None:
    """Where the neural converter streams and the model also holds the GMM: how far ahead it reads, against the
    GMM's latency (None otherwise)."""
    if (converter or getattr(model, "converter", "gmm")) != "neural" or getattr(model, "gmm", None) is None:
        return None
    with (
        StreamingConverter(model, mode, lookahead_ms=lookahead_ms, past_ms=past_ms, converter="neural") as own,
        StreamingConverter(model, mode, lookahead_ms=lookahead_ms, converter="gmm") as gmm,
    ):
        return (
            f"the neural converter reads {own.algorithmic_latency * 1000:.0f} ms of speech beyond each frame (its "
            f"input window and the look-ahead); --converter gmm streams at {gmm.algorithmic_latency * 1000:.0f} ms, "
            "with a larger error"
        )


def warm_up(
    model: Any, mode: str, tracker: Any | None = None, frame: np.ndarray | None = None, converter: str | None = None
) -> None:
    """Run the converter once on a little silence (and ``frame``) so that nothing is compiled or loaded while a
    session's first frames wait: the MFCC filters, the compiled MLPG kernel, the face tracker's graph."""
    conv = StreamingConverter(
        model, "speech" if frame is None else mode, lookahead_ms=0, past_ms=5, tracker=tracker, converter=converter
    )
    conv.push_audio(np.zeros(int(0.1 * model.feature_config.sample_rate), dtype=np.float32))
    if frame is not None:
        conv.push_video_frame(frame, 0.0)
    conv.flush()
    conv.pull()
    if tracker is not None and hasattr(tracker, "reset"):
        tracker.reset()


def _play(
    lips_model: Any,
    mode: str,
    blocks: Iterable[np.ndarray],
    rate: int,
    expected_duration: float | None,
    frames: Iterator[tuple[float, np.ndarray]] | None,
    fps: float,
    tracker: Any | None,
    *,
    lookahead_ms: float,
    past_ms: float,
    chunk_ms: float,
    realtime: bool,
    export: Export | None,
    audio: str | os.PathLike[str],
    video: str | os.PathLike[str] | None,
    video_delay_ms: float,
    converter: str | None = None,
    sink: FrameSink | None = None,
) -> LiveReport:
    pending = next(frames, None) if frames is not None else None
    warm_up(lips_model, mode, tracker, None if pending is None else pending[1], converter=converter)
    # the lip shape (ARKit weights, visemes) where the frames go out as JSON lines and the model has it, or where an
    # avatar format is asked for (run_live has checked that the model has it)
    target = getattr(lips_model, "shape", None)
    avatar_out = export is not None and export.fmt in AVATAR_FORMATS
    with_shape = avatar_out or (sink is not None and target is not None and target.calibration is not None)
    conv = StreamingConverter(lips_model, mode, lookahead_ms=lookahead_ms, past_ms=past_ms, video_fps=fps,
                              video_delay_ms=video_delay_ms, tracker=tracker, converter=converter,
                              shape=with_shape, keep_energy=avatar_out)  # fmt: skip

    def avatar_fields(shape: np.ndarray | None) -> dict[str, np.ndarray] | None:
        if shape is None or not with_shape:
            return None
        from avlips.avatar import frame_fields

        assert target is not None
        return frame_fields(target, shape)

    chunk = max(1, int(round(chunk_ms * rate / 1000.0)))
    # one array per output, not a list of small arrays per chunk (four every 10 ms, ~100 bytes each), sized for
    # the frames the container's declared length makes (one per MFCC hop; at most an hour's set aside at once)
    hop = lips_model.feature_config.hop_length
    expected = 1 + int(min(expected_duration or 0.0, 3600.0) * rate) // hop
    times_out, lips_out, au_out, lat = Rows(expected), Rows(expected), Rows(expected), Rows(expected)
    valid_out = Rows(expected)  # with the AUs: 1 where they were measured on a face
    shape_out = Rows(expected if avatar_out else 1)  # the lip shape of every frame, for an avatar format
    compute = cpu = 0.0
    n_in = 0
    wall0 = time.perf_counter()
    try:
        for samples in _chunks(blocks, chunk):
            n_in += samples.size
            arrival = n_in / rate  # stream time at which the chunk is complete
            if realtime:
                delay = wall0 + arrival - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            c0, p0 = time.perf_counter(), time.process_time()

            def take() -> None:
                # the frames out now: their latency is the time now (simulated: arrival + compute so far)
                t, y, au, valid, shape = conv.pull_all()
                now = time.perf_counter()
                out_time = (now - wall0) if realtime else arrival + (now - c0)  # noqa: B023 - used at once
                times_out.append(t)
                lips_out.append(y)
                if au is not None:
                    au_out.append(au)
                    valid_out.append(valid if valid is not None else np.ones(len(au)))
                lat.append(out_time - t)
                if avatar_out and shape is not None:
                    shape_out.append(shape)
                if sink is not None:
                    sink(t, y, au, valid, out_time - t, avatar_fields(shape))

            conv.push_audio(samples)
            take()  # frames that do not wait for the video frames of this chunk go out before the face is tracked
            while frames is not None and pending is not None and pending[0] <= arrival:
                conv.push_video_frame(pending[1], pending[0])
                pending = next(frames, None)
                take()
            if frames is not None and pending is None:  # the video file has ended before the speech: the frames
                conv.end_video()  # after it wait for it no more (speech alone once its last frame is off screen)
                frames = None
                take()
            compute += time.perf_counter() - c0
            cpu += time.process_time() - p0
        c0, p0 = time.perf_counter(), time.process_time()
        conv.flush()
        t, y, au, valid, shape = conv.pull_all()
        c1 = time.perf_counter()
        compute += c1 - c0
        cpu += time.process_time() - p0
        end_time = (c1 - wall0) if realtime else n_in / rate + (c1 - c0)
        times_out.append(t)
        lips_out.append(y)
        if au is not None:
            au_out.append(au)
            valid_out.append(valid if valid is not None else np.ones(len(au)))
        if avatar_out and shape is not None:
            shape_out.append(shape)
        # the frames of the last milliseconds come out only when the stream ends: timed from its end
        lat.append(np.maximum(end_time - t, 0.0))
        if sink is not None:
            sink(t, y, au, valid, np.maximum(end_time - t, 0.0), avatar_fields(shape))
    finally:
        conv.close()
    tracking = conv._face.seconds_tracking if conv._face is not None else 0.0
    times, lips, latencies = times_out.array(), lips_out.array(), lat.array()
    n_stream = max(0, times.size - conv.lookahead - 3)  # frames that did not wait for the end of the stream
    report = LiveReport(
        output=None, mode=mode, n_frames=int(times.size),
        duration=n_in / rate, lookahead_ms=conv.lookahead * 1000.0 / conv.rate,
        algorithmic_latency=conv.algorithmic_latency, latencies=latencies[:n_stream], compute_seconds=compute,
        cpu_seconds=cpu, tracking_seconds=tracking, chunk_ms=chunk * 1000.0 / rate, realtime=realtime,
    )  # fmt: skip
    face = conv._face
    if face is not None and face.n_frames and face.n_detected < face.n_frames:
        share = face.n_detected / face.n_frames
        report.notes.append(
            f"{video}: no face was found in any of its {face.n_frames} frames; the lips followed speech alone"
            if face.n_detected == 0
            else f"{video}: the face was found in {100 * share:.0f}% of its {face.n_frames} frames; the others "
            "fell back on speech"
        )
    if export is not None:
        au_rows = (au_out.array(), valid_out.array() > 0.5) if au_out.n else None
        _write_export(export, lips_model, conv, report, times, lips, au_rows,
                      shape_out.array() if avatar_out else None, audio=audio, video=video,
                      video_delay_ms=video_delay_ms)  # fmt: skip
    return report


def _write_export(
    export: Export,
    lips_model: Any,
    conv: StreamingConverter,
    report: LiveReport,
    times: np.ndarray,
    lips: np.ndarray,
    au: tuple[np.ndarray, np.ndarray] | None,
    shape: np.ndarray | None,
    *,
    audio: str | os.PathLike[str],
    video: str | os.PathLike[str] | None,
    video_delay_ms: float,
) -> None:
    """Write the streamed frames as ``export`` says, as ``animate`` writes its outputs: the trajectory at the
    converter's frames; an avatar format from the lip shape at ``export.fps``, Rhubarb's X on the pauses of the
    streamed audio (the recording's own pause level, found on all of it: the file is written at the end)."""
    from avlips.avatar import export_avatar, format_track
    from avlips.export import AU_NAMES, Trajectory, write_trajectory, write_trajectory_stdout
    from avlips.streams import frame_times

    meta = {
        "source": "avlips live", "model": export.model, "mode": report.mode, "converter": conv.converter,
        "audio": str(audio), "video": None if video is None else str(video),
        "lookahead_ms": report.lookahead_ms, "past_ms": conv.past * 1000.0 / conv.rate,
        "video_delay_ms": video_delay_ms, "algorithmic_latency_ms": report.algorithmic_latency * 1000.0,
        "latency_median_ms": _finite(report.latency_ms(50)), "latency_p99_ms": _finite(report.latency_ms(99)),
    }  # fmt: skip
    from avlips.animate import MIN_AUDIO_S

    if report.duration < MIN_AUDIO_S or times.size == 0:  # as animate refuses it
        raise MediaError(
            f"{audio}: the audio lasts {report.duration:.3f} s, too short to animate (at least {MIN_AUDIO_S} s)"
        )
    if export.fmt == "pca":
        au_values, au_valid = au if au is not None else (None, None)
        traj = Trajectory(times=times, lips=lips, fps=conv.rate, mode=report.mode, au=au_values, au_names=AU_NAMES,
                          au_valid=au_valid, meta=meta)  # fmt: skip
        if str(export.output) == STDOUT:
            write_trajectory_stdout(traj)
        else:
            write_trajectory(export.output, traj)
        return
    assert shape is not None and export.fps is not None and shape.shape[0] > 0
    n = max(int(np.ceil(report.duration * export.fps - 1e-6)), 1)
    track = format_track(shape_target(lips_model), shape, conv.rate, frame_times(n, export.fps), export.fmt,
                         duration=report.duration, mfcc=conv.energy[:, None])  # fmt: skip
    export_avatar(
        export.output, export.fmt, track, fps=export.fps, sound_file=str(audio), duration=report.duration,
        extended_shapes=export.extended_shapes, meta=meta, rig=export.rig, notes=report.notes,
    )  # fmt: skip


def _finite(x: float) -> float | None:
    """JSON has no NaN: None where there is no figure (no frame came out before the end of the stream)."""
    return float(x) if np.isfinite(x) else None


def _nominal_fps(video: str | os.PathLike[str]) -> float:
    """The video's frame rate (25 when it does not say), for the converter's wait for video frames."""
    from avlips.media import iter_video

    times = []
    for t, _ in iter_video(video):
        times.append(t)
        if len(times) >= 8:
            break
    d = np.diff(np.asarray(times, dtype=np.float64))
    d = d[np.isfinite(d) & (d > 0)]
    return float(1.0 / np.median(d)) if d.size else 25.0


#: Seconds of audio decoded at a time from a file (short, so that decoding never holds up a real-time chunk long).
READ_BLOCK_S = 0.5


def _chunks(blocks: Iterable[np.ndarray], size: int) -> Iterator[np.ndarray]:
    """The samples of ``blocks`` in chunks of ``size`` (the last one shorter), whatever the blocks' sizes."""
    carry = np.zeros(0, dtype=np.float32)
    for block in blocks:
        x = np.concatenate([carry, block]) if carry.size else np.asarray(block)
        whole = x.size - x.size % size
        for i in range(0, whole, size):
            yield x[i : i + size]
        carry = x[whole:]
    if carry.size:
        yield carry
