"""Trajectory exports: the converted lips PCA coefficients and the AUs that drove them, per frame with timestamps.

For users who drive their own (3-D) avatars, ``avlips animate ... -o OUT`` writes, by the extension of OUT:

``.csv`` / ``.tsv``
    One header line, then one line per frame: ``frame``, ``time`` (seconds), ``pca_0`` ... ``pca_{K-1}`` and, when
    AUs drove the conversion, one column per AU (``features.action_units.AU_NAMES``) and ``au_valid``: 1 where the
    AUs were measured on a tracked face, 0 where there was none (no face, or beyond the video), so the conversion
    followed speech alone and the AU values are filler (interpolated or held). Numbers are written with Python's
    shortest round-trip representation, so reading them back gives the same float64 values.
``.json``
    ``{"format": "avlips-trajectory", "version": 2, "fps", "mode", "pca_columns", "au_names", "meta", "frames":
    [{"frame", "time", "pca": [...], "au": [...], "au_valid": true}, ...]}`` (``au`` and ``au_valid`` only when AUs
    drove the conversion). Version 1 (before ``au_valid``) is still read.
``.npz``
    Everything: the per-frame arrays above plus any extra arrays (the trajectory at the feature rate, the input
    streams, the transforms, ...), written with ``avlips.fileio.save_npz`` (no pickles, JSON metadata).

All writes are atomic. :func:`read_trajectory` parses any of them back.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from avlips.errors import AvlipsError, FeatureError, InputShapeError
from avlips.fileio import atomic_path, load_npz, not_a_file, save_npz, write_json
from avlips.streams import check_finite

FORMAT = "avlips-trajectory"
NPZ_KIND = "trajectory"
VERSION = 2
#: Versions :func:`read_trajectory` reads: 1 had no ``au_valid`` (read as every frame valid).
READ_VERSIONS = (1, 2)
#: The column (CSV/TSV), frame field (JSON) and array (NPZ) of the AUs' validity.
AU_VALID = "au_valid"
#: The paper's four lip AUs (AU0, AU1, AU2, AU4), as ``features.action_units.AU_NAMES`` names them.
AU_NAMES: tuple[str, ...] = ("upper_lip_raiser", "jaw_lowerer", "lip_stretcher", "lip_corner_depressor")
EXTENSIONS: dict[str, str] = {".csv": "csv", ".tsv": "tsv", ".json": "json", ".npz": "npz"}
_RESERVED = {"times", "lips", "au", AU_VALID}
#: Frame rates an output (a rendered video or a trajectory file) may have; 200, the feature rate, is within.
MIN_FPS = 1.0
MAX_FPS = 240.0


@dataclass
class Trajectory:
    """A lips trajectory per output frame.

    Parameters
    ----------
    times
        ``(N,)`` frame times in seconds.
    lips
        ``(N, K)`` eigenlips PCA coefficients (the converted trajectory, resampled to the frames).
    fps
        Frames per second of these rows.
    mode
        The conversion's input: ``"speech"``, ``"au"`` or ``"speech+au"``.
    au
        ``(N, n_au)`` lip action units that drove the conversion, or None (speech mode).
    au_names
        Names of the AU columns.
    au_valid
        ``(N,)`` bool with ``au``: the frames whose AUs were measured on a tracked face (the others followed speech
        alone; their AU values are filler). None: every frame.
    meta
        JSON-serialisable information (model, sources, settings).
    extra
        Further arrays, kept by ``.npz`` only.
    """

    times: np.ndarray
    lips: np.ndarray
    fps: float
    mode: str
    au: np.ndarray | None = None
    au_names: tuple[str, ...] = AU_NAMES
    au_valid: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=np.float64)
        self.lips = np.asarray(self.lips, dtype=np.float64)
        n = self.times.shape[0]
        if self.times.ndim != 1 or self.lips.ndim != 2 or self.lips.shape[0] != n:
            raise InputShapeError(f"times {self.times.shape} and lips {self.lips.shape} do not match")
        check_finite("trajectory times", self.times)
        check_finite("lips trajectory", self.lips)
        if self.au is not None:
            self.au = np.asarray(self.au, dtype=np.float64)
            if self.au.shape != (n, len(self.au_names)):
                raise InputShapeError(f"AUs must be ({n}, {len(self.au_names)}), got {self.au.shape}")
            check_finite("AU trajectory", self.au)
            valid = np.ones(n, dtype=bool) if self.au_valid is None else np.asarray(self.au_valid)
            if valid.shape != (n,) or not (valid.dtype == bool or np.isin(valid, (0, 1)).all()):
                raise InputShapeError(f"au_valid must be ({n},) bool, got {valid.dtype} {valid.shape}")
            self.au_valid = valid.astype(bool)
        elif self.au_valid is not None:
            raise InputShapeError("au_valid without AUs")
        self.au_names = tuple(self.au_names)
        self.fps = float(self.fps)

    @property
    def au_flags(self) -> np.ndarray:
        """``au_valid`` of a trajectory with AUs (set by the constructor whenever ``au`` is)."""
        if self.au_valid is None:
            raise InputShapeError("a trajectory without AUs has no au_valid")
        return self.au_valid

    @property
    def pca_columns(self) -> list[str]:
        return [f"pca_{k}" for k in range(self.lips.shape[1])]

    @property
    def columns(self) -> list[str]:
        """Column names of the table formats, in order."""
        return ["frame", "time", *self.pca_columns, *((*self.au_names, AU_VALID) if self.au is not None else ())]


def export_format(path: str | os.PathLike[str], *, video: Sequence[str] = ()) -> str:
    """``"csv"``, ``"tsv"``, ``"json"`` or ``"npz"`` from ``path``'s extension; AvlipsError for any other.

    ``video``: the video extensions the caller also accepts (``animate``'s ``.mp4``), listed in the message too.
    """
    ext = Path(path).suffix.lower()
    if ext not in EXTENSIONS:
        known = ", ".join(EXTENSIONS)
        use = f"{known}, or {' or '.join(video)} for a rendered video" if video else known
        what = f"unknown trajectory format {ext!r}" if ext else "no extension, so unknown trajectory format"
        raise AvlipsError(f"{path}: {what}; use one of {use}")
    return EXTENSIONS[ext]


def check_fps(fps: float) -> float:
    """``fps`` as a float if an output can have that frame rate (finite, :data:`MIN_FPS` to :data:`MAX_FPS`).

    Raises
    ------
    AvlipsError
        Anything else (NaN, infinities, 0, 1e9, not a number).
    """
    try:
        value = float(fps)
    except (TypeError, ValueError):
        raise AvlipsError(f"the frame rate must be a number, got {fps!r}") from None
    if not MIN_FPS <= value <= MAX_FPS:  # False for NaN too
        raise AvlipsError(f"the frame rate must lie between {MIN_FPS:g} and {MAX_FPS:g} fps, got {fps!r}")
    return value


def _header_meta(traj: Trajectory) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "version": VERSION,
        "fps": traj.fps,
        "mode": traj.mode,
        "frame_count": int(traj.times.shape[0]),
        "pca_columns": traj.pca_columns,
        "au_names": list(traj.au_names) if traj.au is not None else [],
        "meta": dict(traj.meta),
    }


def write_trajectory(path: str | os.PathLike[str], traj: Trajectory) -> None:
    """Write ``traj`` to ``path`` atomically, in the format its extension names (see the module's docstring)."""
    fmt = export_format(path)
    if fmt == "npz":
        arrays: dict[str, np.ndarray] = {"times": traj.times, "lips": traj.lips}
        if traj.au is not None:
            arrays["au"] = traj.au
            arrays[AU_VALID] = traj.au_flags.astype(np.uint8)
        clash = _RESERVED & set(traj.extra)
        if clash:
            raise InputShapeError(f"extra arrays may not be named {sorted(clash)}")
        arrays.update(traj.extra)
        meta = _header_meta(traj)
        meta["format"] = NPZ_KIND
        meta["extra"] = sorted(traj.extra)
        save_npz(path, arrays, meta, compress=True)
        return
    if fmt == "json":
        doc = _header_meta(traj)
        frames = []
        for i in range(traj.times.shape[0]):
            row: dict[str, Any] = {"frame": i, "time": float(traj.times[i]), "pca": traj.lips[i].tolist()}
            if traj.au is not None:
                row["au"] = traj.au[i].tolist()
                row[AU_VALID] = bool(traj.au_flags[i])
            frames.append(row)
        doc["frames"] = frames
        write_json(path, doc, indent=None)
        return
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            sep = "," if fmt == "csv" else "\t"
            fh.write(sep.join(traj.columns) + "\n")
            n = traj.times.shape[0]
            for lo in range(0, n, ROWS_PER_WRITE):  # Python floats take 4 times an array's bytes: a block at a time
                hi = min(lo + ROWS_PER_WRITE, n)
                values = traj.lips[lo:hi] if traj.au is None else np.concatenate([traj.lips[lo:hi], traj.au[lo:hi]], 1)
                flags = [""] * (hi - lo) if traj.au is None else [f"{sep}{int(v)}" for v in traj.au_flags[lo:hi]]
                rows = zip(traj.times[lo:hi].tolist(), values.tolist(), flags, strict=True)
                for i, (t, row_values, flag) in enumerate(rows, lo):
                    # repr of a float is its shortest exact representation: the file parses back bit for bit.
                    fh.write(sep.join([str(i), repr(t), *map(repr, row_values)]) + flag + "\n")


#: Rows of a .csv / .tsv trajectory turned into text at a time (memory does not grow with the length).
ROWS_PER_WRITE = 4096


def write_trajectory_stdout(traj: Trajectory) -> None:
    """The trajectory's CSV table on standard output (``-o -``), written to a temporary file first: memory stays
    bounded and the text is exactly the file's."""
    import shutil
    import sys
    import tempfile

    with tempfile.TemporaryDirectory(prefix="avlips-") as tmp:
        path = Path(tmp) / "trajectory.csv"
        write_trajectory(path, traj)
        with open(path, encoding="utf-8") as fh:
            shutil.copyfileobj(fh, sys.stdout)
    sys.stdout.flush()


def _fps_from_times(times: np.ndarray) -> float:
    if times.shape[0] < 2 or times[-1] <= times[0]:
        return 0.0
    return float((times.shape[0] - 1) / (times[-1] - times[0]))


def _read_table(path: Path, sep: str) -> Trajectory:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise FeatureError(f"{path}: cannot read the trajectory ({exc})") from exc
    if not lines:
        raise FeatureError(f"{path}: empty file, not an avlips trajectory")
    header = lines[0].split(sep)
    if header[:2] != ["frame", "time"] or len(header) < 3 or not header[2].startswith("pca_"):
        raise FeatureError(f"{path}: not an avlips trajectory table (header {lines[0][:80]!r})")
    n_pca = sum(1 for h in header if h.startswith("pca_"))
    has_valid = header[-1] == AU_VALID  # files from before the column have none
    au_names = tuple(header[2 + n_pca : len(header) - has_valid])
    try:
        rows = np.array([[float(v) for v in line.split(sep)] for line in lines[1:] if line], dtype=np.float64)
    except ValueError as exc:
        raise FeatureError(f"{path}: malformed number in the trajectory ({exc})") from exc
    rows = rows.reshape(-1, len(header))
    if rows.shape[0] == 0:
        raise FeatureError(f"{path}: the trajectory has no frames")
    times = rows[:, 1]
    au = rows[:, 2 + n_pca : 2 + n_pca + len(au_names)] if au_names else None
    valid = rows[:, -1] if has_valid and au is not None else None
    if valid is not None and not np.isin(valid, (0.0, 1.0)).all():
        raise FeatureError(f"{path}: the {AU_VALID} column holds values other than 0 and 1")
    mode = "speech" if au is None else "au-driven"
    return Trajectory(
        times=times,
        lips=rows[:, 2 : 2 + n_pca],
        fps=_fps_from_times(times),
        mode=mode,
        au=au,
        au_names=au_names or AU_NAMES,
        au_valid=None if valid is None else valid.astype(bool),
    )


def _read_json(path: Path) -> Trajectory:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FeatureError(f"{path}: not a readable JSON trajectory ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else None
        raise FeatureError(f"{path}: not an avlips trajectory (format {found!r})")
    version = doc.get("version")
    if type(version) is not int or version not in READ_VERSIONS:  # (True == 1 and 1.0 == 1 in Python)
        raise FeatureError(
            f"{path}: trajectory version {doc.get('version')!r} is not supported (supported: "
            f"{', '.join(map(str, READ_VERSIONS))})"
        )
    try:
        frames = doc["frames"]
        times = np.array([f["time"] for f in frames], dtype=np.float64)
        lips = np.array([f["pca"] for f in frames], dtype=np.float64).reshape(len(frames), -1)
        au_names = tuple(doc.get("au_names") or ())
        au = np.array([f["au"] for f in frames], dtype=np.float64).reshape(len(frames), -1) if au_names else None
        valid = None
        if au is not None and frames and version >= 2:
            flags = [f[AU_VALID] for f in frames]  # (every frame of a version-2 file with AUs has it)
            if not all(isinstance(v, bool) for v in flags):
                raise ValueError(f"{AU_VALID} must be true or false in every frame")
            valid = np.array(flags, dtype=bool)
        return Trajectory(
            times=times,
            lips=lips,
            fps=float(doc["fps"]),
            mode=str(doc["mode"]),
            au=au,
            au_names=au_names or AU_NAMES,
            au_valid=valid,
            meta=dict(doc.get("meta") or {}),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise FeatureError(f"{path}: malformed trajectory ({type(exc).__name__}: {exc})") from exc


def _read_npz(path: Path) -> Trajectory:
    arrays, meta = load_npz(path, kind=NPZ_KIND, versions=READ_VERSIONS, error=FeatureError)
    try:
        extra = {k: arrays[k] for k in meta.get("extra", [])}
        au_names = tuple(meta.get("au_names") or ())
        # version 1 did not reserve the name: an extra array called au_valid there is the user's, not the mask
        valid = arrays.get(AU_VALID) if au_names and meta.get("version") != 1 else None
        return Trajectory(
            times=arrays["times"],
            lips=arrays["lips"],
            fps=float(meta["fps"]),
            mode=str(meta["mode"]),
            au=arrays.get("au") if au_names else None,
            au_names=au_names or AU_NAMES,
            au_valid=valid,
            meta=dict(meta.get("meta") or {}),
            extra=extra,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise FeatureError(f"{path}: malformed trajectory ({type(exc).__name__}: {exc})") from exc


def read_trajectory(path: str | os.PathLike[str]) -> Trajectory:
    """Parse a file written by :func:`write_trajectory` back into a :class:`Trajectory`.

    ``.csv`` / ``.tsv`` carry no metadata: ``fps`` is taken from the timestamps and ``mode`` is ``"speech"`` without
    AU columns, ``"au-driven"`` with them. Files of version 1 (no ``au_valid``) read as every frame valid. Raises
    :class:`~avlips.errors.FeatureError` naming the file when it is not an avlips trajectory.
    """
    p = Path(path)
    fmt = export_format(p)
    why = not_a_file(p)
    if why:
        raise FeatureError(f"{p}: {why}")
    if fmt == "npz":
        return _read_npz(p)
    if fmt == "json":
        return _read_json(p)
    return _read_table(p, "," if fmt == "csv" else "\t")
