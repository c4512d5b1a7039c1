"""Writers (and readers) for what 3-D avatars and 2-D lip-sync tools load: Rhubarb cues, ARKit and Oculus weights.

Every writer takes a path (written atomically: a temporary file beside it, renamed over it when complete) or an
open text stream (``sys.stdout`` for ``-o -``; written to and left open). Text is UTF-8 with ``\\n`` line ends.

**Rhubarb Lip Sync JSON** (:func:`write_rhubarb_json`), byte for byte the layout of Rhubarb 1.14's ``-f json``::

    {
      "metadata": {
        "soundFile": "/abs/path/speech.wav",
        "duration": 2.98
      },
      "mouthCues": [
        { "start": 0.00, "end": 0.31, "value": "X" },
        { "start": 0.31, "end": 0.43, "value": "B" },
        ...
      ]
    }

``soundFile`` is the absolute path of the recording (escaped as Rhubarb escapes it: ``\\uXXXX`` for control and
non-ASCII characters), ``duration`` the recording's length truncated to centiseconds, and every time has two
decimals (Rhubarb's clock is in centiseconds). The cues cover 0 to ``duration`` without gaps; ``value`` is one of
``A B C D E F G H X``. An empty recording has one zero-length cue, as Rhubarb writes it.

**Rhubarb TSV** (:func:`write_rhubarb_tsv`, Rhubarb's ``-f tsv``): one line ``start<TAB>shape`` per cue, then a last
line ``duration<TAB>X`` (``A`` when X is not among the extended shapes), times with two decimals.

**ARKit weights** (:func:`write_weights` with :data:`ARKIT_FORMAT`) and **Oculus visemes** (:data:`OCULUS_FORMAT`):

``.json``
    ``{"format": "avlips-arkit" | "avlips-oculus-visemes", "version": 1, "fps": 25.0, "names": [...],
    "meta": {...}, "frames": [{"frame": 0, "time": 0.0, "weights": [...]}, ...]}``: ``names`` are the columns of
    every ``weights`` list (ARKit: :data:`avlips.blendshapes.ARKIT_MOUTH_NAMES`, Apple's spelling; Oculus:
    :data:`avlips.visemes.OCULUS_VISEMES`), each weight in [0, 1], ``time`` in seconds.
``.csv``
    One header line ``frame,time,<name>,...`` and one line per frame (the names as above); no metadata, so that any
    spreadsheet or engine importer reads it. Numbers are Python's shortest round-trip representation, in both
    formats: reading back gives the same float64 values.

:func:`read_weights`, :func:`read_rhubarb_json` and :func:`read_rhubarb_tsv` read them back.
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from avlips.blendshapes import ARKIT_MOUTH_NAMES
from avlips.errors import FeatureError, InputShapeError
from avlips.fileio import atomic_path
from avlips.formats import check_extended_shapes
from avlips.visemes import DEFAULT_EXTENDED, OCULUS_VISEMES, RHUBARB_SHAPES, MouthCue

ARKIT_FORMAT = "avlips-arkit"
OCULUS_FORMAT = "avlips-oculus-visemes"
VERSION = 1
#: The columns each weights format has.
FORMAT_NAMES: dict[str, tuple[str, ...]] = {ARKIT_FORMAT: ARKIT_MOUTH_NAMES, OCULUS_FORMAT: OCULUS_VISEMES}
WEIGHT_EXTENSIONS: dict[str, str] = {".json": "json", ".csv": "csv"}
#: The largest weights file :func:`read_weights` parses (a 2-hour recording at 60 fps is about 200 MB of JSON).
MAX_READ_BYTES = 512 * 1024 * 1024

Target = str | os.PathLike[str] | TextIO


@contextmanager
def _text_target(target: Target) -> Iterator[TextIO]:
    """A text stream to write: the stream itself, or a temporary file renamed over the path when complete."""
    if hasattr(target, "write"):
        yield target  # type: ignore[misc]
        return
    with atomic_path(target) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as fh:
        yield fh


def _cs(seconds: float) -> int:
    return int(round(seconds * 100))


def _format_cs(cs: int) -> str:
    """Rhubarb's ``formatDuration``: seconds with two decimals (from whole centiseconds, so never ``-0.00``)."""
    return f"{cs // 100}.{cs % 100:02d}"


def _check_cues(cues: Sequence[MouthCue]) -> list[tuple[int, int, str]]:
    out = []
    last = 0
    for cue in cues:
        start, end, value = cue
        if not (math.isfinite(start) and math.isfinite(end)) or start < 0 or end < start:
            raise InputShapeError(f"a mouth cue must have 0 <= start <= end, got {cue}")
        if value not in RHUBARB_SHAPES:
            raise InputShapeError(f"a mouth cue's value must be one of {' '.join(RHUBARB_SHAPES)}, got {value!r}")
        lo, hi = _cs(start), _cs(end)
        if lo < last:
            raise InputShapeError(f"mouth cues must be in time order without overlaps, got {cue} after {last / 100}")
        out.append((lo, hi, str(value)))
        last = hi
    if not out:
        raise InputShapeError("no mouth cues to write (an empty recording has one zero-length cue)")
    return out


def _duration_cs(cues: list[tuple[int, int, str]], duration: float | None) -> int:
    if duration is None:
        return cues[-1][1]
    if not (math.isfinite(duration) and duration >= 0):
        raise InputShapeError(f"the duration must be finite and >= 0, got {duration}")
    return int(math.floor(duration * 100 + 1e-6))  # truncated to centiseconds, as Rhubarb's


def write_rhubarb_json(
    target: Target, cues: Sequence[MouthCue], *, sound_file: str | os.PathLike[str] = "", duration: float | None = None
) -> None:
    """Write mouth cues in Rhubarb Lip Sync's JSON layout (module docstring).

    Parameters
    ----------
    target
        A path (written atomically) or a text stream.
    cues
        From :func:`avlips.visemes.rhubarb_cues`.
    sound_file
        The recording the cues are of; written as its absolute path ("" when there is no file).
    duration
        The recording's length in seconds (truncated to centiseconds); by default the last cue's end.
    """
    checked = _check_cues(cues)
    total = _duration_cs(checked, duration)
    sound = str(Path(sound_file).absolute()) if str(sound_file) else ""
    lines = [
        "{",
        '  "metadata": {',
        # json.dumps escapes exactly as Rhubarb's escapeJsonString: \" \\ \b \f \n \r \t, \uXXXX (UTF-16, lower
        # case) below 0x20 and from 0x80
        f'    "soundFile": {json.dumps(sound, ensure_ascii=True)},',
        f'    "duration": {_format_cs(total)}',
        "  },",
        '  "mouthCues": [',
    ]
    lines.append(",\n".join(
        f'    {{ "start": {_format_cs(lo)}, "end": {_format_cs(hi)}, "value": "{value}" }}' for lo, hi, value in checked
    ))  # fmt: skip
    lines += ["  ]", "}"]
    with _text_target(target) as fh:
        fh.write("\n".join(lines) + "\n")


def write_rhubarb_tsv(
    target: Target,
    cues: Sequence[MouthCue],
    *,
    duration: float | None = None,
    extended_shapes: str = DEFAULT_EXTENDED,
) -> None:
    """Write mouth cues in Rhubarb Lip Sync's TSV layout: ``start<TAB>shape`` per cue, then ``end<TAB>X`` (or
    ``A`` when ``extended_shapes`` leaves X out)."""
    checked = _check_cues(cues)
    total = _duration_cs(checked, duration)
    closed = "X" if "X" in check_extended_shapes(extended_shapes) else "A"
    rows = [f"{_format_cs(lo)}\t{value}\n" for lo, hi, value in checked if hi > lo]  # Rhubarb writes no empty cue
    rows.append(f"{_format_cs(total)}\t{closed}\n")
    with _text_target(target) as fh:
        fh.write("".join(rows))


def _read_text(source: str | os.PathLike[str] | TextIO, what: str) -> tuple[str, str]:
    if hasattr(source, "read"):
        return source.read(MAX_READ_BYTES + 1), getattr(source, "name", "<stream>")
    path = Path(source)
    try:
        size = path.stat().st_size
        if size > MAX_READ_BYTES:
            raise FeatureError(f"{path}: {size} bytes is more than a {what} file may have ({MAX_READ_BYTES})")
        return path.read_text(encoding="utf-8"), str(path)
    except (OSError, UnicodeDecodeError) as exc:
        raise FeatureError(f"{path}: cannot read the {what} file: {exc}") from exc


def read_rhubarb_json(source: str | os.PathLike[str] | TextIO) -> tuple[list[MouthCue], str, float]:
    """Parse a Rhubarb JSON file (Rhubarb's own or avlips's): ``(cues, soundFile, duration)``; FeatureError if not
    one."""
    text, name = _read_text(source, "Rhubarb JSON")
    try:
        obj = json.loads(text)
        cues = [MouthCue(float(c["start"]), float(c["end"]), str(c["value"])) for c in obj["mouthCues"]]
        meta = obj["metadata"]
        return cues, str(meta["soundFile"]), float(meta["duration"])
    except (ValueError, KeyError, TypeError) as exc:
        raise FeatureError(f"{name}: not a Rhubarb Lip Sync JSON file ({exc})") from exc


def read_rhubarb_tsv(source: str | os.PathLike[str] | TextIO) -> list[MouthCue]:
    """Parse a Rhubarb TSV file into cues (each to the next line's time; the last line is the end)."""
    text, name = _read_text(source, "Rhubarb TSV")
    try:
        rows = [(float(t), v) for t, v in (line.split("\t") for line in text.splitlines() if line)]
    except ValueError as exc:
        raise FeatureError(f"{name}: not a Rhubarb Lip Sync TSV file ({exc})") from exc
    if not rows:
        raise FeatureError(f"{name}: an empty Rhubarb TSV file")
    return [MouthCue(a[0], b[0], a[1]) for a, b in zip(rows[:-1], rows[1:], strict=True)]


@dataclass
class WeightTrack:
    """Weights per frame as a weights file holds them (:func:`read_weights`)."""

    format: str
    version: int
    fps: float
    names: tuple[str, ...]
    times: np.ndarray
    weights: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)


def weights_format(path: str | os.PathLike[str]) -> str:
    """``"json"`` or ``"csv"`` from a weights file's extension; InputShapeError for any other."""
    ext = Path(path).suffix.lower()
    if ext not in WEIGHT_EXTENSIONS:
        raise InputShapeError(f"{path}: a weights file must end in .json or .csv, not {ext or 'nothing'!r}")
    return WEIGHT_EXTENSIONS[ext]


def write_weights(
    target: Target,
    weights: np.ndarray,
    times: np.ndarray,
    fps: float,
    *,
    format: str = ARKIT_FORMAT,
    file_format: str | None = None,
    meta: Mapping[str, Any] | None = None,
) -> None:
    """Write ARKit weights or Oculus visemes per frame (module docstring) as JSON or CSV.

    Parameters
    ----------
    target
        A path (written atomically; ``.json`` or ``.csv`` unless ``file_format`` says) or a text stream
        (``file_format`` then needed).
    weights : (T, n)
        In [0, 1], columns the format's names (:data:`FORMAT_NAMES`).
    times : (T,)
        Frame times in seconds.
    fps
        The frames' rate.
    format
        :data:`ARKIT_FORMAT` or :data:`OCULUS_FORMAT`.
    file_format
        ``"json"`` or ``"csv"``; by default from the path's extension.
    meta
        JSON-serialisable information for the JSON file (model, sources, settings).
    """
    if format not in FORMAT_NAMES:
        raise InputShapeError(f"the weights format must be one of {', '.join(FORMAT_NAMES)}, got {format!r}")
    names = FORMAT_NAMES[format]
    if file_format is None:
        if hasattr(target, "write"):
            raise InputShapeError("writing weights to a stream needs file_format='json' or 'csv'")
        file_format = weights_format(target)
    if file_format not in ("json", "csv"):
        raise InputShapeError(f"file_format must be 'json' or 'csv', got {file_format!r}")
    w = np.asarray(weights, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != len(names) or t.shape != (len(w),):
        raise InputShapeError(f"{format} needs weights (T, {len(names)}) and times (T,), got {w.shape}, {t.shape}")
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(t))):
        raise InputShapeError(f"{format}: weights and times must be finite")
    if w.size and (w.min() < 0 or w.max() > 1):
        raise InputShapeError(f"{format}: weights must lie in [0, 1], got {w.min()} to {w.max()}")
    if not (math.isfinite(fps) and fps > 0):
        raise InputShapeError(f"fps must be positive, got {fps}")
    with _text_target(target) as fh:
        if file_format == "csv":
            fh.write(",".join(("frame", "time", *names)) + "\n")
            for lo in range(0, len(w), 4096):  # a block of rows at a time: memory does not grow with the length
                buf = io.StringIO()
                block_t = t[lo : lo + 4096].tolist()
                for k, row in enumerate(w[lo : lo + 4096].tolist()):
                    # repr of a Python float is its shortest exact representation: it parses back bit for bit
                    buf.write(f"{lo + k},{block_t[k]!r}," + ",".join(repr(v) for v in row) + "\n")
                fh.write(buf.getvalue())
        else:
            head = {"format": format, "version": VERSION, "fps": float(fps), "names": list(names),
                    "meta": dict(meta or {})}  # fmt: skip
            text = json.dumps(head, allow_nan=False)
            fh.write(text[:-1] + ', "frames": [')
            for i in range(len(w)):
                row = {"frame": i, "time": float(t[i]), "weights": w[i].tolist()}
                fh.write(("\n" if i == 0 else ",\n") + json.dumps(row, allow_nan=False))
            fh.write("\n]}\n")


def read_weights(source: str | os.PathLike[str], *, format: str | None = None) -> WeightTrack:
    """Read a weights file of :func:`write_weights` back (``format`` to insist on one); FeatureError naming the file
    for anything else."""
    path = Path(source)
    kind = weights_format(path)
    text, name = _read_text(path, "weights")
    try:
        if kind == "csv":
            lines = [line for line in text.splitlines() if line]
            header = lines[0].split(",")
            if header[:2] != ["frame", "time"]:
                raise ValueError("the header must start with frame,time")
            names = tuple(header[2:])
            fmt = next((f for f, n in FORMAT_NAMES.items() if n == names), None)
            if fmt is None:
                raise ValueError("its columns are neither ARKit's mouth names nor Oculus's visemes")
            table = np.array([[float(v) for v in line.split(",")] for line in lines[1:]]).reshape(-1, len(header))
            times, weights = table[:, 1], table[:, 2:]
            # from the times (the CSV keeps no header of its own), to a thousandth: their digits are rounded
            fps = round(1.0 / float(np.median(np.diff(times))), 3) if len(times) > 1 else 0.0
            track = WeightTrack(fmt, VERSION, fps, names, times, weights)
        else:
            obj = json.loads(text)
            fmt = obj["format"]
            if fmt not in FORMAT_NAMES or obj["version"] != VERSION:
                raise ValueError(f"format {fmt!r} version {obj.get('version')!r} is not one avlips writes")
            names = tuple(obj["names"])
            if names != FORMAT_NAMES[fmt]:
                raise ValueError(f"the names are not those of {fmt}")
            frames = obj["frames"]
            times = np.array([f["time"] for f in frames], dtype=np.float64)
            weights = np.array([f["weights"] for f in frames], dtype=np.float64).reshape(-1, len(names))
            track = WeightTrack(fmt, VERSION, float(obj["fps"]), names, times, weights, dict(obj.get("meta", {})))
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise FeatureError(f"{name}: not an avlips weights file ({exc})") from exc
    if format is not None and track.format != format:
        raise FeatureError(f"{name}: holds {track.format}, not {format}")
    if not (np.all(np.isfinite(track.weights)) and np.all(np.isfinite(track.times))):
        raise FeatureError(f"{name}: holds non-finite numbers")
    return track
