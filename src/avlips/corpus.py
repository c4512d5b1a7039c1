"""A corpus of recordings: finding them, extracting their features into a cache, and loading them back.

Recordings
    :func:`find_recordings` searches a folder recursively for video files (``.mpg``, ``.mpeg``, ``.mp4``, ``.mov``,
    ``.avi``, ``.mkv``, ``.m4v``, ``.webm``). A same-named ``.wav`` or ``.flac`` beside a video is its audio (and is
    preferred over the video's own track: it was put there on purpose, e.g. a clean microphone recording); otherwise
    the video's own audio track is used, and a video with neither fails at extraction with a message naming it.
    An utterance's id is its path relative to the corpus folder without the suffix (``s1/video/bbaf2n``).

Extraction (:func:`extract_recording`)
    decode -> 13 MFCCs at 200 fps (:func:`avlips.features.audio.mfcc`) -> face track (MediaPipe Face Mesh) ->
    neutral shape from the first ``config.neutral_frames`` valid frames -> the four lip AUs -> aligned mouth crops.
    A recording where the face is tracked in fewer than :data:`MIN_VALID_FRACTION` of the frames raises
    :class:`~avlips.errors.FaceNotFoundError`.

Damaged media
    A truncated or undecodable file is refused (:class:`~avlips.errors.MediaError`), as is damaged audio. A video
    with a few damaged but decodable frames (damaged macroblocks, a lost frame) is used: its damaged frames, and the
    frames predicted from them up to the next key frame (:func:`avlips.media.read_video` with ``strict=False``), are
    marked ``face_valid`` False, so they are never trained on, and a warning naming the file and the count goes to
    the summary and the manifest. ``strict=True`` refuses such a video instead.

The clock
    Every stored time is in seconds on the MFCC clock: 0 is the first audio sample, and MFCC frame ``t`` is centred at
    ``t / config.frame_rate``. Video frame times come from the stream's timestamps, shifted by the audio track's start
    when both are in one file (``Audio.start``); a separate audio file is taken to start with the video.
    :func:`aligned_streams` interpolates AUs and eigenlips coefficients linearly from the video frame times onto the
    MFCC frame times (the paper: "interpolated to the same frame rate as audio speech MFCCs") and keeps only MFCC
    frames inside the span of the video frames, ``[video_times[0], video_times[-1]]``: nothing is extrapolated. For a
    GRID clip (75 frames at 0, 0.04, ..., 2.96 s; 2.98 s of audio, 596 MFCC frames) that keeps MFCC frames 0..592,
    dropping the last 3 (15 ms after the last video frame).

The cache (:func:`extract_corpus`)
    One ``avlips-features`` v2 file per utterance, ``OUT_DIR/<id>.npz`` (v2 added the lip shape; a v1 file is refused
    with a message to extract again, and :func:`extract_corpus` redoes it), written atomically with the mouth crops
    compressed; its metadata hold the feature configuration and the size and modification time of every source file,
    and it is skipped when all of them still match. A ``manifest.json`` lists every utterance with its status
    (``extracted``, ``cached``, ``failed``) and error message. A failing recording is reported by name, leaves no
    feature file behind (a stale one from an earlier run is removed) and does not stop the others. Source files are
    known by their resolved paths, so ``./corpus`` and ``/abs/corpus``, or a link and its target, share the cache.

Render crops (``mouth_scale``)
    For HD video (at least 1.25 frame pixels per 80x48-crop pixel; GRID gives 0.76) :func:`extract_corpus` also
    stores each frame's mouth at ``k`` times the crop (``render_mouth``, JPEG, arrays ``render_images`` and
    ``render_offsets``, metadata ``render_mouth``), for the samples renderer's library; the 80x48 ``mouth`` and every
    other array are unchanged. The arrays are optional (files without them load as before, at version 2) and are
    checked on load like the others, their declared sizes before anything is read. The cache redoes a file
    extracted with another ``mouth_scale``; a file from before render crops is up to date under ``"auto"`` when its
    own transforms give ``k`` = 1.

Workers (``jobs`` > 1, at most one per core)
    Each worker process holds its own face tracker and extracts one recording at a time. A worker that dies (the
    out-of-memory killer, a crash in native code) fails only the recording it held, by name, and a new worker takes
    its place. Workers die with the process that started them, ``kill -9`` included (Linux: ``PR_SET_PDEATHSIG``;
    elsewhere a thread watching the parent). Ctrl-C (SIGINT) or SIGTERM stops the extraction at once: the workers are
    ended, the manifest lists the recordings finished so far (the others are absent, so running again goes on where
    it stopped) and :class:`ExtractInterrupted` is raised.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from multiprocessing import get_context
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from avlips.errors import AvlipsError, FaceNotFoundError, FeatureError, InputShapeError, MediaError
from avlips.features.config import MAX_MOUTH_SCALE, FeatureConfig, MouthScale, check_mouth_scale
from avlips.features.lip_shape import N_SHAPE_POINTS
from avlips.fileio import (
    MAX_META_BYTES,
    META_KEY,
    ArrayHeader,
    find_duplicates,
    load_npz,
    save_npz,
    writable_folder,
    write_json,
)
from avlips.progress import progress
from avlips.samples import JpegCrops, jpeg_bytes_bound
from avlips.signals import Terminated, check_not_stopped, die_with_parent, sigterm_stops
from avlips.streams import on_screen, resample_to_times
from avlips.timing import Laps

if TYPE_CHECKING:
    from avlips.features.face import FaceTracker
    from avlips.features.lip_shape import LipShapeBasis

PathLike = str | os.PathLike[str]

FEATURES_FORMAT = "avlips-features"
FEATURES_VERSION = 2
#: Older versions, refused with a message to extract again (``avlips extract`` redoes them: they are never cached).
OLD_FEATURES_VERSIONS = (1,)
MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "avlips-features-manifest"

VIDEO_SUFFIXES = (".mpg", ".mpeg", ".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm")
AUDIO_SUFFIXES = (".wav", ".flac")

#: A recording needs a tracked (or gap-interpolated) face in at least this fraction of its frames.
MIN_VALID_FRACTION = 0.5

#: Stages of :func:`extract_recording`, the keys of its ``timings``.
STAGES = ("decode", "mfcc", "tracking", "aus", "crops", "write")


class _Transform(Protocol):
    def transform(self, crops: np.ndarray) -> np.ndarray: ...


# ------------------------------------------------------------------------------------------------- feature files


#: The largest MFCC magnitude audio can give: c0 of a frame at the power floor (-100 dB on every mel band) is
#: -100 * sqrt(40) = -632; every coefficient is bounded by such sums, so anything above this is no extraction's.
MAX_MFCC = 1e4
#: How far a recording's video frames may reach before or beyond its audio (seconds): a video a few minutes
#: longer than its sound is possible, frame times of 1e12 s are not (they would make cues for 538 TiB).
MAX_AV_OFFSET = 600.0
#: Ten times the AUs' own ranges (extraction clips them to the Kinect tracker's, within +-1).
MAX_AU = 10.0
#: The largest lip-shape coordinate (eye-corner distances from the face's centre) a real face gives (s1: 1.4).
MAX_SHAPE = 10.0


@dataclass(frozen=True)
class SourceStamp:
    """A source file as it was when features were extracted: path, size in bytes, modification time (ns)."""

    path: str
    size: int
    mtime_ns: int

    @classmethod
    def of(cls, path: PathLike) -> SourceStamp:
        """The file as it is now, under its resolved path: the cache's key, whichever way the file was named."""
        resolved = Path(path).resolve()
        st = resolved.stat()
        return cls(str(resolved), int(st.st_size), int(st.st_mtime_ns))

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "size": self.size, "mtime_ns": self.mtime_ns}


@dataclass(frozen=True, eq=False)
class UtteranceFeatures:
    """The extracted features of one recording, at their own rates.

    Attributes
    ----------
    id
        The utterance id (its path in the corpus without the suffix).
    mfcc : (Ta, n_mfcc) float64
        MFCC statics at ``config.frame_rate``; frame ``t`` centred at ``t / config.frame_rate`` s.
    au : (Tv, 4) float64
        The lip action units of every video frame (:data:`avlips.features.action_units.AU_NAMES`).
    face_valid : (Tv,) bool
        The face was tracked in that frame (or interpolated over a short gap).
    mouth : (Tv, h, w, 3) uint8
        Aligned colour mouth crops (``config.mouth_height`` x ``config.mouth_width``).
    video_times : (Tv,) float64
        Video frame times in seconds on the MFCC clock (0 = first audio sample), strictly increasing.
    fps
        The video's nominal frame rate.
    config
        The feature settings used.
    source
        The video file.
    audio_source
        The separate audio file, or ``""`` when the video's own track was used.
    mouth_transforms : (Tv, 2, 3) float64 or None
        The frame-to-crop similarities (``cv2.warpAffine`` convention), for pasting mouths back into the source.
    lip_shape : (Tv, K, 3) float64 or None
        The lip shape of every video frame (:mod:`avlips.features.lip_shape`: the pose-normalised landmarks of
        :data:`~avlips.features.lip_shape.LIP_SHAPE_LANDMARKS`); frames without a valid face hold ``lip_neutral``.
        Extraction always records it; None only for features made in memory without one (a model trained on them
        has no lip-shape target).
    lip_neutral : (K, 3) float64 or None
        The recording's neutral lip shape (the same subset of its neutral face shape); given with ``lip_shape``.
    render_mouth : avlips.samples.JpegCrops or None
        The render crops of an HD recording: every frame's crop ``k`` times the size (2 <= k <= 4), cut by
        ``mouth_transforms`` scaled by ``k`` (:func:`avlips.features.mouth.scale_transforms`) and stored as JPEG;
        the samples renderer's library is made of them. None (the default, and every file before them): the video
        is about the crop's resolution (``mouth_scale`` 1), ``mouth`` is all there is.
    mouth_scale
        What extraction was asked for: ``"auto"`` or a forced scale 1 to 4 (the cache redoes a file asked otherwise).
    stamps
        Size and modification time of the source files when extracted (the cache check compares them).
    """

    id: str
    mfcc: np.ndarray
    au: np.ndarray
    face_valid: np.ndarray
    mouth: np.ndarray
    video_times: np.ndarray
    fps: float
    config: FeatureConfig
    source: str
    audio_source: str = ""
    mouth_transforms: np.ndarray | None = None
    stamps: tuple[SourceStamp, ...] = field(default=())
    lip_shape: np.ndarray | None = None
    lip_neutral: np.ndarray | None = None
    render_mouth: JpegCrops | None = None
    mouth_scale: MouthScale = 1

    def _check_ranges(self, where: str) -> None:
        """Finite values no extraction gives are refused as NaN is: a file edited or made elsewhere, which would
        train or score silently into figures of 1e29 (:data:`MAX_MFCC`, :data:`MAX_AU`, :data:`MAX_SHAPE`)."""
        audio_s = len(self.mfcc) / self.config.frame_rate
        times = np.asarray(self.video_times, dtype=np.float64)
        if times.size and (times[0] < -MAX_AV_OFFSET or times[-1] > audio_s + MAX_AV_OFFSET):
            raise FeatureError(
                f"{where}: video_times run from {times[0]:.3g} to {times[-1]:.3g} s, beyond the {audio_s:.2f} s of "
                f"audio by more than {MAX_AV_OFFSET:g} s: no recording's"
            )
        if times.size and (times[0] > audio_s or times[-1] < 0.0):  # nothing to align, at training or scoring
            raise FeatureError(
                f"{where}: its video frames ({times[0]:.3f} to {times[-1]:.3f} s) and its audio (0 to {audio_s:.3f} s) "
                "do not overlap"
            )
        for name, bound, what in (("mfcc", MAX_MFCC, "any audio's MFCC"), ("au", MAX_AU, "any AU's")):
            value = np.asarray(getattr(self, name))
            top = float(np.max(np.abs(value))) if value.size else 0.0
            if top > bound:
                raise FeatureError(f"{where}: {name} holds {top:.3g}, beyond {what} (at most {bound:g})")
        for name in ("lip_shape", "lip_neutral"):
            value = getattr(self, name)
            if value is not None and value.size and float(np.max(np.abs(value))) > MAX_SHAPE:
                raise FeatureError(f"{where}: {name} holds coordinates beyond {MAX_SHAPE:g} eye-corner distances")

    def __post_init__(self) -> None:
        where = self.source or self.id or "features"
        cfg = self.config
        Tv = int(np.shape(self.video_times)[0]) if np.ndim(self.video_times) == 1 else -1
        checks: list[tuple[str, Any, tuple[int, ...]]] = [
            ("mfcc", self.mfcc, (-1, cfg.n_mfcc)),
            ("au", self.au, (Tv, 4)),
            ("face_valid", self.face_valid, (Tv,)),
            ("mouth", self.mouth, (Tv, cfg.mouth_height, cfg.mouth_width, 3)),
        ]
        if self.mouth_transforms is not None:
            checks.append(("mouth_transforms", self.mouth_transforms, (Tv, 2, 3)))
        if (self.lip_shape is None) != (self.lip_neutral is None):
            raise FeatureError(f"{where}: lip_shape and lip_neutral come together (one is missing)")
        if self.lip_shape is not None:
            checks.append(("lip_shape", self.lip_shape, (Tv, N_SHAPE_POINTS, 3)))
            checks.append(("lip_neutral", self.lip_neutral, (N_SHAPE_POINTS, 3)))
        if Tv < 1:
            raise FeatureError(
                f"{where}: video_times must be a non-empty (Tv,) array, got {np.shape(self.video_times)}"
            )
        for name, arr, shape in checks:
            got = np.shape(arr)
            if len(got) != len(shape) or any(s not in (-1, g) for s, g in zip(shape, got, strict=True)):
                want = "(" + ", ".join("T" if s == -1 else str(s) for s in shape) + ")"
                raise FeatureError(f"{where}: {name} must be {want}, got {got}")
        if len(self.mfcc) == 0:
            raise FeatureError(f"{where}: no MFCC frames")
        if np.any(np.diff(self.video_times) <= 0):
            raise FeatureError(f"{where}: video frame times must increase strictly")
        for name in ("mfcc", "au", "video_times", "lip_shape", "lip_neutral", "mouth_transforms"):
            if getattr(self, name) is not None and not np.all(np.isfinite(getattr(self, name))):
                raise FeatureError(f"{where}: {name} holds NaN or infinite values")
        self._check_ranges(where)
        if np.asarray(self.mouth).dtype != np.uint8 or np.asarray(self.face_valid).dtype != np.bool_:
            raise FeatureError(f"{where}: mouth must be uint8 and face_valid bool")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise FeatureError(f"{where}: fps must be positive, got {self.fps}")
        if self.render_mouth is not None:
            self.render_mouth.validate(where, n_frames=Tv, base_shape=(cfg.mouth_height, cfg.mouth_width))

    @property
    def render_scale(self) -> int:
        """The render crops' scale ``k``, 1 without them."""
        return 1 if self.render_mouth is None else int(self.render_mouth.scale)

    @property
    def n_video_frames(self) -> int:
        return int(len(self.video_times))

    def save(self, path: PathLike) -> None:
        """Write an ``avlips-features`` v2 file atomically (compressed, no pickles)."""
        arrays: dict[str, np.ndarray] = {
            "mfcc": np.asarray(self.mfcc, dtype=np.float64),
            "au": np.asarray(self.au, dtype=np.float64),
            "face_valid": np.asarray(self.face_valid, dtype=bool),
            "mouth": np.asarray(self.mouth, dtype=np.uint8),
            "video_times": np.asarray(self.video_times, dtype=np.float64),
        }
        if self.mouth_transforms is not None:
            arrays["mouth_transforms"] = np.asarray(self.mouth_transforms, dtype=np.float64)
        if self.lip_shape is not None and self.lip_neutral is not None:
            arrays["lip_shape"] = np.asarray(self.lip_shape, dtype=np.float64)
            arrays["lip_neutral"] = np.asarray(self.lip_neutral, dtype=np.float64)
        render = self.render_mouth
        if render is not None:  # JPEG already: stored as it is (the archive's deflate would gain nothing)
            arrays["render_images"] = np.asarray(render.images, dtype=np.uint8)
            arrays["render_offsets"] = np.asarray(render.offsets, dtype=np.int64)
        first = self.stamps[0] if self.stamps else None
        meta = {
            "format": FEATURES_FORMAT,
            "version": FEATURES_VERSION,
            "id": self.id,
            "fps": float(self.fps),
            "config": self.config.to_dict(),
            "source": self.source,
            "audio_source": self.audio_source,
            "source_size": first.size if first else None,
            "source_mtime": first.mtime_ns / 1e9 if first else None,
            "sources": [s.to_dict() for s in self.stamps],
            "video_frames": self.n_video_frames,
            "mfcc_frames": int(len(self.mfcc)),
            "mouth_scale": self.mouth_scale,
        }
        if render is not None:
            meta["render_mouth"] = {"scale": int(render.scale), "quality": int(render.quality)}
        save_npz(path, arrays, meta, compress=True)

    @classmethod
    def load(cls, path: PathLike) -> UtteranceFeatures:
        """Read a file written by :meth:`save`; :class:`FeatureError` naming the file if it is not one."""
        arrays, meta = load_npz(
            path,
            kind=FEATURES_FORMAT,
            versions=(*OLD_FEATURES_VERSIONS, FEATURES_VERSION),
            error=FeatureError,
            check=lambda headers, meta: cls._check_headers(headers, meta, str(path)),
        )
        missing = [k for k in ("mfcc", "au", "face_valid", "mouth", "video_times") if k not in arrays]
        if missing:
            raise FeatureError(f"{path}: feature file lacks the streams {missing}; extract it again")
        try:
            config = FeatureConfig.from_dict(dict(meta["config"]), source=str(path))
            stamps = tuple(SourceStamp(str(s["path"]), int(s["size"]), int(s["mtime_ns"])) for s in meta["sources"])
            render = _render_mouth(arrays, meta, config, str(path))
            return cls(
                id=str(meta["id"]),
                mfcc=arrays["mfcc"],
                au=arrays["au"],
                face_valid=arrays["face_valid"],
                mouth=arrays["mouth"],
                video_times=arrays["video_times"],
                fps=_meta_number(meta, "fps", str(path)),
                config=config,
                source=str(meta["source"]),
                audio_source=str(meta.get("audio_source", "")),
                mouth_transforms=arrays.get("mouth_transforms"),
                stamps=stamps,
                lip_shape=arrays.get("lip_shape"),
                lip_neutral=arrays.get("lip_neutral"),
                render_mouth=render,
                mouth_scale=_stored_mouth_scale(meta, str(path)),
            )
        except FeatureError as exc:
            msg = str(exc)
            source = f"{meta.get('source', '')}: "
            if len(source) > 2 and msg.startswith(source):  # the file is what the user has; its recording may be gone
                msg = msg[len(source) :]
            raise FeatureError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from exc
        except (KeyError, TypeError, ValueError) as exc:
            raise FeatureError(f"{path}: malformed feature file metadata ({type(exc).__name__}: {exc})") from exc

    @staticmethod
    def _check_headers(headers: Mapping[str, ArrayHeader], meta: dict[str, Any], source: str) -> None:
        """Before any array is read: the shapes the arrays' headers declare must be those the metadata implies.

        So a crafted file cannot make the loader allocate more than the frame counts and crop size it states (the
        total is bounded by :func:`avlips.fileio.load_npz` too); a file without the counts is checked after loading.
        """
        if meta.get("version") in OLD_FEATURES_VERSIONS:
            raise FeatureError(
                f"{source}: feature file version {meta.get('version')} (an older avlips: it lacks the lip shape); "
                "extract the corpus again with `avlips extract CORPUS_DIR -o FEATURES_DIR` (old files are redone)"
            )
        config_data, tv, ta = meta.get("config"), meta.get("video_frames"), meta.get("mfcc_frames")
        if not (isinstance(config_data, dict) and isinstance(tv, int) and isinstance(ta, int)):
            return
        cfg = FeatureConfig.from_dict(config_data, source=source)
        expected = {
            "mfcc": (ta, cfg.n_mfcc),
            "au": (tv, 4),
            "face_valid": (tv,),
            "mouth": (tv, cfg.mouth_height, cfg.mouth_width, 3),
            "video_times": (tv,),
            "mouth_transforms": (tv, 2, 3),
            "lip_shape": (tv, N_SHAPE_POINTS, 3),
            "lip_neutral": (N_SHAPE_POINTS, 3),
        }
        render = _render_meta(meta, source)
        if render is not None:
            k = render[0]
            bound = jpeg_bytes_bound(tv, (k * cfg.mouth_height, k * cfg.mouth_width))
            expected["render_offsets"] = (tv + 1,)
            for name, dtype in (("render_images", np.uint8), ("render_offsets", np.int64)):
                if name not in headers:
                    raise FeatureError(f"{source}: the metadata lists render crops but the array {name!r} is missing")
                if headers[name].dtype != dtype or len(headers[name].shape) != 1:
                    raise FeatureError(
                        f"{source}: array {name!r} must be a 1-D {np.dtype(dtype)} array, it declares "
                        f"{headers[name].dtype} {headers[name].shape} (a damaged or crafted file)"
                    )
            if headers["render_images"].shape[0] > bound:
                raise FeatureError(
                    f"{source}: array 'render_images' declares {headers['render_images'].shape[0]} bytes, more than "
                    f"{tv} JPEG crops at scale {k} can take ({bound}; a damaged or crafted file)"
                )
        elif "render_images" in headers or "render_offsets" in headers:
            raise FeatureError(f"{source}: render crop arrays without their metadata (a damaged or crafted file)")
        for name, header in headers.items():
            if name in expected and header.shape != expected[name]:
                raise FeatureError(
                    f"{source}: array {name!r} declares shape {header.shape}, the metadata implies {expected[name]} "
                    "(a damaged or crafted file)"
                )


def _render_meta(meta: Mapping[str, Any], source: str) -> tuple[int, int] | None:
    """The ``(scale, quality)`` of a feature file's render crops, None without; :class:`FeatureError` if malformed."""
    entry = meta.get("render_mouth")
    if entry is None:
        return None
    scale = entry.get("scale") if isinstance(entry, dict) else None
    quality = entry.get("quality") if isinstance(entry, dict) else None
    ok = all(isinstance(v, int) and not isinstance(v, bool) for v in (scale, quality))
    if not (ok and 2 <= scale <= MAX_MOUTH_SCALE and 1 <= quality <= 100):  # type: ignore[operator]
        raise FeatureError(f"{source}: malformed render crop metadata {entry!r:.80}")
    return int(scale), int(quality)  # type: ignore[arg-type]


def _render_mouth(
    arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], config: FeatureConfig, source: str
) -> JpegCrops | None:
    """The render crops of a loaded feature file (checked again by :class:`UtteranceFeatures`), None without."""
    render = _render_meta(meta, source)
    if render is None:
        if "render_images" in arrays or "render_offsets" in arrays:
            raise FeatureError(f"{source}: render crop arrays without their metadata (a damaged or crafted file)")
        return None
    if "render_images" not in arrays or "render_offsets" not in arrays:
        raise FeatureError(f"{source}: the metadata lists render crops but their arrays are missing")
    k, quality = render
    shape = (k * config.mouth_height, k * config.mouth_width)
    return JpegCrops(arrays["render_images"], arrays["render_offsets"], shape, k, quality)


def _stored_mouth_scale(meta: Mapping[str, Any], source: str) -> MouthScale:
    """The ``mouth_scale`` a file was extracted with (files before it: 1, they hold no render crops)."""
    try:
        return check_mouth_scale(meta.get("mouth_scale", 1))
    except InputShapeError as exc:
        raise FeatureError(f"{source}: {exc}") from exc


def _read_meta(path: Path) -> dict[str, Any] | None:
    """The metadata of a feature file, or None when it is missing or unreadable (only that entry is read).

    Its declared size is checked first, as :func:`avlips.fileio.load_npz` does: a crafted cache file cannot make
    the up-to-date check inflate gigabytes.
    """
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            if zf.getinfo(f"{META_KEY}.npy").file_size > MAX_META_BYTES:
                return None
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data[META_KEY][()]))
    except Exception:  # any unreadable file is simply not up to date
        return None
    return meta if isinstance(meta, dict) else None


# ----------------------------------------------------------------------------------------------------- recordings


@dataclass(frozen=True)
class Recording:
    """One utterance of a corpus: its id, its video, and a separate audio file (None: the video's own track)."""

    id: str
    video: Path
    audio: Path | None = None

    def stamps(self) -> tuple[SourceStamp, ...]:
        files = [self.video] + ([self.audio] if self.audio is not None else [])
        return tuple(SourceStamp.of(f) for f in files)


def find_recordings(corpus_dir: PathLike) -> list[Recording]:
    """Every video under ``corpus_dir`` (recursively, hidden files skipped), with a same-named audio file if any.

    Raises
    ------
    MediaError
        The folder does not exist or holds no video file.
    """
    root = Path(corpus_dir)
    if root.is_file():
        raise MediaError(f"{root}: a file, not a folder: give the folder of the recordings ({root.parent})")
    if not root.is_dir():
        raise MediaError(f"{root}: no such folder")
    videos: list[Path] = []
    others: set[str] = set()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            if name.startswith("."):
                continue
            if Path(name).suffix.lower() in VIDEO_SUFFIXES:
                videos.append(Path(dirpath) / name)
            else:
                others.add(Path(name).suffix.lower() or "(none)")
    if not videos:
        seen = f"; it holds only files with the suffixes {', '.join(sorted(others))}" if others else ""
        raise MediaError(
            f"{root}: no recordings found (looked for video files {', '.join(VIDEO_SUFFIXES)} in it and its subfolders"
            f"{seen})"
        )
    stems: dict[str, int] = {}
    for v in videos:
        key = v.relative_to(root).with_suffix("").as_posix()
        stems[key] = stems.get(key, 0) + 1
    recordings = []
    for v in videos:
        rel = v.relative_to(root)
        key = rel.with_suffix("").as_posix()
        uid = rel.as_posix() if stems[key] > 1 else key  # two videos with one stem keep their suffix in the id
        audio = None
        for suffix in AUDIO_SUFFIXES:
            for candidate in (v.with_suffix(suffix), v.with_suffix(suffix.upper())):
                if candidate.is_file():
                    audio = candidate
                    break
            if audio is not None:
                break
        recordings.append(Recording(uid, v, audio))
    return recordings


# ----------------------------------------------------------------------------------------------------- extraction


def _timed(
    timings: dict[str, float] | None, cpu_timings: dict[str, float] | None, stage: str
) -> AbstractContextManager[None]:
    """Wall and CPU seconds of a stage of extraction, into the (optional) dicts of the caller."""
    return Laps({} if timings is None else timings, cpu=cpu_timings, digits=None).stage(stage)


def _damage_text(video: Any) -> str:
    """``"12 of 75 frames damaged (the decoder reports '...')"`` for a :class:`avlips.media.Video`."""
    said = list(video.damage)
    more = f" and {len(said) - 1} more" if len(said) > 1 else ""
    reports = f" (the decoder reports {said[0]!r}{more})" if said else ""
    return f"{video.n_damaged} of {video.n_frames} frames damaged{reports}"


def _without_frames(track: Any, drop: np.ndarray, max_gap: int) -> Any:
    """``track`` as if the face had not been found in the ``drop`` frames: they stay invalid (never filled over) and
    the reference face and the pose fit are made without them."""
    from avlips.features.face import track_from_landmarks

    keep = np.asarray(track.detected, dtype=bool) & ~drop
    points = np.where(keep[:, None, None], track.landmarks, np.nan)
    rebuilt = track_from_landmarks(points, times=track.times, max_gap=max_gap, source=track.source)
    valid = rebuilt.valid & ~drop
    landmarks, rotation = rebuilt.landmarks.copy(), rebuilt.rotation.copy()
    translation, scale = rebuilt.translation.copy(), rebuilt.scale.copy()
    for values in (landmarks, rotation, translation, scale):
        values[~valid] = np.nan
    return dataclasses.replace(
        rebuilt, valid=valid, landmarks=landmarks, rotation=rotation, translation=translation, scale=scale
    )


def extract_recording(
    video_path: PathLike,
    *,
    audio_path: PathLike | None = None,
    config: FeatureConfig,
    utt_id: str | None = None,
    tracker: FaceTracker | None = None,
    timings: dict[str, float] | None = None,
    cpu_timings: dict[str, float] | None = None,
    strict: bool = False,
    notes: list[str] | None = None,
    mouth_scale: MouthScale = 1,
) -> UtteranceFeatures:
    """Extract the MFCC, AU and mouth-crop streams of one recording (also used on a single clip for conversion).

    Parameters
    ----------
    video_path
        The video; its own audio track is used unless ``audio_path`` is given.
    audio_path
        A separate audio file of the same utterance, taken to start with the video.
    config
        The feature settings.
    utt_id
        The id to record; the video's file name without suffix by default.
    tracker
        A :class:`avlips.features.face.FaceTracker` to reuse (it is reset first); making one costs about a second.
    timings, cpu_timings
        If given, the wall-clock / CPU seconds (this process, all its threads) spent per stage (:data:`STAGES`) are
        added to them.
    strict
        Refuse a video with damaged frames. By default its damaged frames (and those predicted from them) are kept
        out: ``face_valid`` False, as if the face had not been found there.
    notes
        If given, a warning naming the file and the count of damaged frames is appended when there are any.
    mouth_scale
        The render crop (``render_mouth``, for the samples renderer's library): ``"auto"`` cuts one when the video
        holds at least 1.25 frame pixels per crop pixel, at that scale rounded, 2 to 4
        (:func:`avlips.features.mouth.choose_mouth_scale`); an integer 2 to 4 forces that scale; 1 (the default:
        conversion needs none) cuts none.

    Returns
    -------
    UtteranceFeatures
        With ``video_times`` on the MFCC clock (see the module docstring).

    Raises
    ------
    MediaError
        The video or audio cannot be decoded, is truncated, the audio is damaged, or there is no audio; with
        ``strict``, the video has damaged frames.
    FaceNotFoundError
        The face is tracked in fewer than :data:`MIN_VALID_FRACTION` of the frames (or fewer than
        ``config.neutral_frames``).
    """
    from avlips import media
    from avlips.features.action_units import action_units, neutral_shape
    from avlips.features.audio import mfcc
    from avlips.features.face import track_faces
    from avlips.features.lip_shape import lip_shapes, neutral_lip_shape
    from avlips.features.mouth import choose_mouth_scale, crop_mouths, mouth_transforms, native_scale

    mouth_scale = check_mouth_scale(mouth_scale)
    video_path = Path(video_path)
    audio_file = Path(audio_path) if audio_path is not None else None
    stamps: tuple[SourceStamp, ...] = (SourceStamp.of(video_path),) if video_path.is_file() else ()
    if audio_file is not None and audio_file.is_file():
        stamps += (SourceStamp.of(audio_file),)
    with _timed(timings, cpu_timings, "decode"):
        video = media.read_video(video_path, strict=False)  # damage is judged here, below
        if strict and video.n_damaged:
            raise MediaError(f"{video_path}: {_damage_text(video)}; refused (strict; without it those frames would be "
                             "left out)")  # fmt: skip
        audio = media.read_audio(audio_file or video_path, sample_rate=config.sample_rate)
    with _timed(timings, cpu_timings, "mfcc"):
        cep = mfcc(audio, config)
    with _timed(timings, cpu_timings, "tracking"):
        track = track_faces(
            video.frames, times=video.times, max_gap=config.max_gap, source=str(video_path), tracker=tracker
        )
        if video.n_damaged:
            track = _without_frames(track, video.damaged, config.max_gap)
    n_valid = int(np.count_nonzero(track.valid))
    if n_valid < max(config.neutral_frames, MIN_VALID_FRACTION * video.n_frames):
        left_out = f", {video.n_damaged} damaged frames left out" if video.n_damaged else ""
        if video.n_frames < config.neutral_frames:  # a still, or a clip of a few frames: no face would do
            raise FaceNotFoundError(
                f"{video_path}: {video.n_frames} video frames; the lip AUs need at least {config.neutral_frames} "
                "with the face (its neutral shape is their mean): give a video of the speaker talking"
            )
        raise FaceNotFoundError(
            f"{video_path}: the face was tracked in only {n_valid} of {video.n_frames} frames (at least "
            f"{MIN_VALID_FRACTION:.0%} and {config.neutral_frames} are needed{left_out}); is the face visible, lit "
            "and frontal?"
        )
    if video.n_damaged and notes is not None:
        notes.append(f"{video_path}: {_damage_text(video)}; marked invalid, never trained on")
    if audio_file is not None and notes is not None:
        note = media.length_note(audio_file, audio.duration, video_path, video.duration,
                                 risk="the lips are trained on speech they were not spoken with")  # fmt: skip
        if note:
            notes.append(note)
    with _timed(timings, cpu_timings, "aus"):
        neutral = neutral_shape(track, config.neutral_frames)
        au = action_units(track, neutral)
        lip_neutral = neutral_lip_shape(neutral)
        shapes = lip_shapes(track, fill=lip_neutral)
    with _timed(timings, cpu_timings, "crops"):
        transforms = mouth_transforms(track, config)
        crops = crop_mouths(video.frames, transforms, config)
        scale = choose_mouth_scale(native_scale(transforms, track.valid), mouth_scale)
        render = None
        if scale > 1:
            render = JpegCrops.encode(crop_mouths(video.frames, transforms, config, scale=scale), scale)
    return UtteranceFeatures(
        id=utt_id if utt_id is not None else video_path.stem,
        mfcc=cep,
        au=np.asarray(au, dtype=np.float64),
        face_valid=np.asarray(track.valid, dtype=bool),
        mouth=crops,
        video_times=video.times - audio.start,
        fps=video.fps,
        config=config,
        # absolute: training reads the speaker's face from it, from whatever folder it runs in
        source=os.path.abspath(video_path),
        audio_source=os.path.abspath(audio_file) if audio_file is not None else "",
        mouth_transforms=transforms,
        stamps=stamps,
        lip_shape=shapes,
        lip_neutral=lip_neutral,
        render_mouth=render,
        mouth_scale=mouth_scale,
    )


# ------------------------------------------------------------------------------------------------ corpus extraction


@dataclass
class UtteranceStatus:
    """One manifest entry."""

    id: str
    source: str
    audio: str | None
    file: str
    status: str  # "extracted", "cached" or "failed"; "" while not done
    error: str | None = None
    video_frames: int | None = None
    mfcc_frames: int | None = None
    seconds: float = 0.0
    warning: str | None = None  # the recording was used, with damaged frames left out

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id, "source": self.source, "audio": self.audio, "file": self.file, "status": self.status,
            "error": self.error, "warning": self.warning, "video_frames": self.video_frames,
            "mfcc_frames": self.mfcc_frames, "seconds": round(self.seconds, 4),
        }  # fmt: skip


@dataclass
class ExtractSummary:
    """What :func:`extract_corpus` did: one :class:`UtteranceStatus` per recording, the manifest, time per stage.

    ``timings`` and ``cpu_timings`` are wall-clock and CPU seconds per stage (:data:`STAGES`), summed over the
    recordings extracted in this run (over all workers). ``notes`` say what was adjusted (jobs capped at the core
    count). After an interruption ``utterances`` holds only the recordings done, ``pending`` counts the others.
    """

    utterances: list[UtteranceStatus]
    manifest: Path
    elapsed: float
    jobs: int
    timings: dict[str, float] = field(default_factory=dict)
    cpu_timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    interrupted: bool = False
    pending: int = 0

    def count(self, status: str) -> int:
        return sum(1 for u in self.utterances if u.status == status)

    @property
    def ok(self) -> bool:
        """Whether every recording was extracted or was already up to date."""
        return self.count("failed") == 0 and not self.interrupted

    @property
    def failures(self) -> list[UtteranceStatus]:
        return [u for u in self.utterances if u.status == "failed"]

    @property
    def warnings(self) -> list[UtteranceStatus]:
        """The recordings used with damaged frames left out."""
        return [u for u in self.utterances if u.warning and u.status != "failed"]

    @property
    def video_frames(self) -> int:
        """Video frames extracted in this run (cached ones not counted)."""
        return sum(u.video_frames or 0 for u in self.utterances if u.status == "extracted")

    def report(self) -> str:
        """A human-readable summary: a line per failure and per warning (by name), the notes, then the counts."""

        def named(u: UtteranceStatus, text: str) -> str:
            # the message of a media file usually starts with its path already; say it once
            return f"{u.id}: {text}" if text.startswith(f"{u.source}:") else f"{u.id} ({u.source}): {text}"

        lines = [f"failed: {named(u, u.error or '')}" for u in self.failures]
        lines += [f"warning: {named(u, u.warning or '')}" for u in self.warnings]
        lines += [f"note: {n}" for n in self.notes]
        rate = (
            f", {self.video_frames / self.elapsed:.0f} video frames/s" if self.elapsed > 0 and self.video_frames else ""
        )
        stopped = f", {self.pending} not done (interrupted)" if self.interrupted else ""
        lines.append(
            f"{len(self.utterances) + self.pending} recordings: {self.count('extracted')} extracted, "
            f"{self.count('cached')} up to date, {self.count('failed')} failed{stopped} in {self.elapsed:.1f} s with "
            f"{self.jobs} job(s){rate}; manifest {self.manifest}"
        )
        return "\n".join(lines)


class ExtractInterrupted(KeyboardInterrupt):
    """:func:`extract_corpus` was stopped (Ctrl-C, SIGTERM); ``summary`` is what was done, as the manifest lists it.

    A :class:`KeyboardInterrupt`, so code that stops on Ctrl-C stops on it too.
    """

    def __init__(self, summary: ExtractSummary, *, terminated: bool = False) -> None:
        super().__init__(f"extraction interrupted; the manifest {summary.manifest} lists the recordings done")
        self.summary = summary
        self.terminated = terminated  # by SIGTERM (else Ctrl-C)


def _is_up_to_date(target: Path, rec: Recording, config: FeatureConfig, mouth_scale: MouthScale = "auto") -> bool:
    meta = _read_meta(target) if target.is_file() else None
    if meta is None or meta.get("format") != FEATURES_FORMAT or meta.get("version") != FEATURES_VERSION:
        return False
    if meta.get("config") != config.to_dict() or meta.get("id") != rec.id:
        return False
    try:
        now = [s.to_dict() for s in rec.stamps()]
    except OSError:
        return False
    if meta.get("sources") != now:
        return False
    if "mouth_scale" in meta:
        return bool(meta["mouth_scale"] == mouth_scale)
    # A file from before render crops holds none: right for 1, and for "auto" when its video gives 1 (GRID)
    return mouth_scale == 1 or (mouth_scale == "auto" and _old_file_scale(target) == 1)


def _old_file_scale(path: Path) -> int | None:
    """The scale ``"auto"`` gives the video of a feature file made before render crops, from its stored transforms
    (so an existing cache of low-resolution video stays valid); None when they cannot be read."""
    import zipfile

    from avlips.features.mouth import choose_mouth_scale, native_scale

    try:
        with zipfile.ZipFile(path) as zf:
            sizes = [zf.getinfo(f"{name}.npy").file_size for name in ("mouth_transforms", "face_valid")]
        if sum(sizes) > 64 * 2**20:  # a crafted size: not read
            return None
        with np.load(path, allow_pickle=False) as data:
            transforms = np.asarray(data["mouth_transforms"], dtype=np.float64)
            valid = np.asarray(data["face_valid"], dtype=bool)
        return choose_mouth_scale(native_scale(transforms, valid), "auto")
    except Exception:  # unreadable: simply not up to date
        return None


def _previous_warnings(manifest: Path) -> dict[str, str]:
    """The damaged-frame warnings of the recordings an earlier manifest lists as done: a cached file keeps its
    warning, and ``strict`` extracts it again (to refuse it)."""
    try:
        doc = json.loads(manifest.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT or not isinstance(doc.get("utterances"), list):
        return {}
    return {
        e["id"]: e["warning"]
        for e in doc["utterances"]
        if isinstance(e, dict) and isinstance(e.get("id"), str) and isinstance(e.get("warning"), str)
        and e.get("status") in ("extracted", "cached")
    }  # fmt: skip


@dataclass
class _Outcome:
    """What extracting one recording gave: an error or the frame counts, wall and CPU seconds per stage, a warning."""

    error: str | None = None
    video_frames: int | None = None
    mfcc_frames: int | None = None
    wall: dict[str, float] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)
    warning: str | None = None
    render_scale: int = 1


# The worker's tracker: one per process, made when the worker starts, because mediapipe's graph must be created in
# the process that uses it and costs about a second to make; it is reset before every clip.
_WORKER_TRACKER: FaceTracker | None = None


def _limit_threads() -> Callable[[], None]:
    """One BLAS and one OpenCV thread while extracting, since the parallelism is across recordings (``jobs``).

    The arrays of one clip are small; OpenBLAS's threads would only spin against the other jobs (a 596 x 257 x 40
    product takes 0.25 ms on one thread and 5-8 ms of CPU on two busy cores). Returns what restores the settings.
    """
    import cv2
    from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]  # a dependency of scikit-learn

    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    limits = threadpool_limits(limits=1)

    def restore() -> None:
        limits.restore_original_limits()
        cv2.setNumThreads(cv_threads)

    return restore


def _extract_to_file(
    rec: Recording,
    target: Path,
    config: FeatureConfig,
    tracker: FaceTracker | None,
    strict: bool,
    mouth_scale: MouthScale = "auto",
) -> _Outcome:
    """Extract one recording into ``target``; every failure becomes the outcome's error."""
    wall: dict[str, float] = {}
    cpu: dict[str, float] = {}
    notes: list[str] = []
    try:
        feats = extract_recording(
            rec.video, audio_path=rec.audio, config=config, utt_id=rec.id, tracker=tracker, timings=wall,
            cpu_timings=cpu, strict=strict, notes=notes, mouth_scale=mouth_scale,
        )  # fmt: skip
        with _timed(wall, cpu, "write"):
            feats.save(target)
        warning = "; ".join(notes) or None
        return _Outcome(None, feats.n_video_frames, len(feats.mfcc), wall, cpu, warning, feats.render_scale)
    except AvlipsError as exc:
        return _Outcome(str(exc), wall=wall, cpu=cpu)
    except Exception as exc:  # a bug or a library failure on one file must not stop the corpus; it is reported
        return _Outcome(f"{rec.video}: unexpected {type(exc).__name__}: {exc}", wall=wall, cpu=cpu)


# -- worker processes


def _worker_main(
    conn: Connection, parent_pid: int, config: FeatureConfig, strict: bool, mouth_scale: MouthScale = "auto"
) -> None:
    """A worker process: set up once, say "ready", then extract each recording the parent sends, until None."""
    global _WORKER_TRACKER
    # Ctrl-C reaches the whole process group; the parent decides, and ends the workers itself. (SIGINT is ignored
    # from the start already, see _sigint_ignored; this holds where the worker was started from another thread.)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent_pid)
    from avlips.features.face import FaceTracker

    # A worker reports everything through the pipe; what reaches its stderr is mediapipe's native logging (XNNPACK,
    # feedback tensors), a few lines per clip that would bury the progress bar and the summary.
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    os.close(devnull)
    _limit_threads()  # this process only extracts: the limits stay for its lifetime
    _WORKER_TRACKER = FaceTracker()
    conn.send("ready")
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if task is None:
            return
        rec, target = task
        conn.send(_extract_to_file(rec, target, config, _WORKER_TRACKER, strict, mouth_scale))


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Ignore SIGINT in this process while a worker starts: the worker inherits that through exec, and Python then
    keeps it (it installs its Ctrl-C handler only over the default), so a Ctrl-C in the worker's first second does
    not print a traceback from its imports. A Ctrl-C within the few milliseconds of a start is lost here too (a
    blocked one would not be: but a signal mask is not inherited by the worker). Only the main thread sets handlers.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _death(rec: Recording, exitcode: int | None) -> str:
    """The error of a recording whose worker died."""
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        hint = {"SIGKILL": ", as the out-of-memory killer does", "SIGSEGV": ", a crash in native code"}.get(name, "")
        how = f"killed by {name}{hint}"
    else:
        how = f"exit status {exitcode}"
    return f"{rec.video}: the worker process died while extracting it ({how}); the other recordings went on"


@dataclass
class _Worker:
    process: BaseProcess
    conn: Connection
    ready: bool = False
    task: tuple[Recording, Path] | None = None


class _Workers:
    """The worker processes of one :func:`extract_corpus` run, each on its own pipe, one recording at a time.

    Unlike a ``ProcessPoolExecutor``, whose one dead worker breaks the pool and fails every pending recording, a
    dead worker here fails only the recording it held, and a new worker takes its place.
    """

    #: Workers that die before they are ready, in a row, before the run gives up.
    START_FAILURES = 3

    def __init__(self, n_workers: int, config: FeatureConfig, strict: bool, mouth_scale: MouthScale = "auto") -> None:
        # spawn, not fork: mediapipe, PyAV and tqdm hold threads that a forked child would inherit half-dead.
        self._context = get_context("spawn")
        self._args = (os.getpid(), config, strict, mouth_scale)
        self._n = n_workers
        self._workers: list[_Worker] = []

    def _start(self) -> _Worker:
        parent_end, child_end = self._context.Pipe()
        process = self._context.Process(
            target=_worker_main, args=(child_end, *self._args), name="avlips-extract", daemon=True
        )
        with _sigint_ignored():
            process.start()
        child_end.close()
        return _Worker(process, parent_end)

    def run(self, todo: Sequence[tuple[Recording, Path]]) -> Iterator[tuple[Recording, Path, _Outcome]]:
        """Extract ``todo``, yielding each recording with its outcome as it finishes (in no fixed order)."""
        queue = deque(todo)
        self._workers = workers = [self._start() for _ in range(min(self._n, len(queue)))]
        start_failures = 0
        while queue or any(w.task is not None for w in workers):
            wait([w.conn for w in workers] + [w.process.sentinel for w in workers])
            for i, w in enumerate(workers):
                message: Any = None
                try:
                    if w.conn.poll():
                        message = w.conn.recv()
                except (EOFError, OSError):  # it died while writing
                    message = None
                if message == "ready":
                    w.ready, start_failures = True, 0
                elif isinstance(message, _Outcome) and w.task is not None:
                    rec, target = w.task
                    w.task = None
                    yield rec, target, message
                elif message is None and not w.process.is_alive():
                    w.process.join()
                    w.conn.close()
                    if w.task is not None:
                        rec, target = w.task
                        _remove_temporary(target)
                        yield rec, target, _Outcome(_death(rec, w.process.exitcode))
                    elif not w.ready:
                        start_failures += 1
                        if start_failures >= self.START_FAILURES:
                            raise AvlipsError(
                                f"the extraction worker processes die while starting (exit status "
                                f"{w.process.exitcode}); run with one job to see why"
                            )
                    workers[i] = w = self._start()
                if w.ready and w.task is None and queue:
                    w.task = queue.popleft()
                    try:
                        w.conn.send(w.task)
                    except OSError:  # it just died: the recording goes back, the death is seen next round
                        queue.appendleft(w.task)
                        w.task = None

    def stop(self) -> list[tuple[Recording, Path, _Outcome]]:
        """End every worker: idle ones are asked to exit, busy ones (an interruption) are terminated at once.

        Returns the recordings whose outcome was already on its way, so that the manifest can list them.
        """
        late = []
        for w in self._workers:
            try:
                message = w.conn.recv() if w.task is not None and w.conn.poll() else None
            except (EOFError, OSError):
                message = None
            if isinstance(message, _Outcome) and w.task is not None:
                late.append((*w.task, message))
                w.task = None
        for w in self._workers:
            if w.process.is_alive() and w.task is None:
                try:
                    w.conn.send(None)
                except OSError:
                    pass
            elif w.process.is_alive():
                w.process.terminate()
        deadline = time.monotonic() + 2.0
        for w in self._workers:
            w.process.join(max(0.0, deadline - time.monotonic()))
            if w.process.is_alive():
                w.process.kill()
                w.process.join()
            w.conn.close()
            if w.task is not None:  # ended in the middle of a recording: its temporary file stays behind
                _remove_temporary(w.task[1])
        self._workers = []
        return late


def _remove_temporary(target: Path) -> None:
    """Remove what a worker ended while writing ``target`` left: ``fileio.atomic_path``'s hidden temporary file."""
    for tmp in target.parent.glob(f".{glob.escape(target.name)}.*.tmp"):
        tmp.unlink(missing_ok=True)


def _cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def extract_corpus(
    corpus_dir: PathLike,
    out_dir: PathLike,
    *,
    config: FeatureConfig | None = None,
    jobs: int = 1,
    quiet: bool = False,
    recordings: Sequence[Recording] | None = None,
    strict: bool = False,
    mouth_scale: MouthScale = "auto",
) -> ExtractSummary:
    """Extract every recording of ``corpus_dir`` into a cached feature file in ``out_dir``, with a manifest.

    Parameters
    ----------
    corpus_dir
        Searched with :func:`find_recordings`.
    out_dir
        Receives ``<id>.npz`` per utterance and ``manifest.json``.
    config
        Feature settings (default :class:`FeatureConfig()`); a cached file made with other settings is redone.
    jobs
        Worker processes (each with its own face tracker), at most the number of cores (a note says so when more
        are asked for); 1 runs in this process.
    quiet
        No progress bar.
    recordings
        Extract these instead of searching ``corpus_dir`` (ids and paths as :func:`find_recordings` gives them).
    strict
        Refuse (fail) a recording whose video has damaged frames; by default it is used with those frames left out
        and a warning (see the module docstring).
    mouth_scale
        ``"auto"`` (a render crop for the samples renderer when the video holds at least 1.25 frame pixels per
        crop pixel), 1 (none) or a forced scale 2 to 4: :func:`extract_recording`'s. A file extracted with another
        ``mouth_scale`` is redone (a file from before render crops counts as 1, and as up to date under ``"auto"``
        when its video gives 1).

    Returns
    -------
    ExtractSummary
        ``.ok`` is True when every recording succeeded or was up to date; ``.report()`` is the summary.

    Raises
    ------
    MediaError
        ``corpus_dir`` does not exist or holds no recording (nothing is written then).
        ``out_dir`` cannot be created or written.
    ExtractInterrupted
        Ctrl-C or SIGTERM: the workers are ended and the manifest lists the recordings done (its ``interrupted``
        is true); running again goes on from there.
    """
    config = config if config is not None else FeatureConfig()
    mouth_scale = check_mouth_scale(mouth_scale)
    if int(jobs) != jobs or jobs < 1:
        raise InputShapeError(f"jobs must be a positive integer, got {jobs!r}")
    start = time.perf_counter()
    recs = list(recordings) if recordings is not None else find_recordings(corpus_dir)
    dup = find_duplicates([r.id for r in recs])
    if dup:
        raise InputShapeError(f"recordings share ids {dup[:5]}")
    out = writable_folder(out_dir, what="the features folder", error=MediaError)
    notes: list[str] = []
    recs, twins = _one_of_each_file(recs)
    if twins:  # a link, or the same file under two names: it would be trained on twice
        named = ", ".join(f"{a} (= {b})" for a, b in twins[:3]) + (", ..." if len(twins) > 3 else "")
        notes.append(f"{len(twins)} recording(s) are another one's file under a second name, left out: {named}")
    cores = _cores()
    if jobs > cores:
        notes.append(f"{jobs} jobs asked for, but this machine has {cores} core(s): using {cores}")
        jobs = cores
    manifest = out / MANIFEST_NAME
    warned = _previous_warnings(manifest)
    statuses: dict[str, UtteranceStatus] = {}
    scales: dict[str, int] = {}  # the render crops' scale of each recording done (1: none)
    todo: list[tuple[Recording, Path]] = []
    for rec in recs:
        target = out / f"{rec.id}.npz"
        entry = UtteranceStatus(
            rec.id, str(rec.video), str(rec.audio) if rec.audio else None, target.relative_to(out).as_posix(), ""
        )
        statuses[rec.id] = entry
        replaced = _other_recordings_file(target, rec)
        if replaced:
            notes.append(f"{target.relative_to(out).as_posix()} was extracted from {replaced}; it is replaced by "
                         f"{rec.video}'s features (another corpus into this folder?)")  # fmt: skip
        if _is_up_to_date(target, rec, config, mouth_scale) and not (strict and rec.id in warned):
            meta = _read_meta(target) or {}
            entry.status, entry.warning = "cached", warned.get(rec.id)
            entry.video_frames, entry.mfcc_frames = meta.get("video_frames"), meta.get("mfcc_frames")
            render = meta.get("render_mouth")
            scales[rec.id] = int(render.get("scale", 1)) if isinstance(render, dict) else 1
        else:
            todo.append((rec, target))

    timings: dict[str, float] = {}
    cpu_timings: dict[str, float] = {}

    def finish(rec: Recording, target: Path, outcome: _Outcome) -> None:
        entry = statuses[rec.id]
        entry.seconds = sum(outcome.wall.values())  # work on this recording, wherever and whenever it ran
        for totals, part in ((timings, outcome.wall), (cpu_timings, outcome.cpu)):
            for k, v in part.items():
                totals[k] = totals.get(k, 0.0) + v
        if outcome.error is None:
            entry.video_frames, entry.mfcc_frames = outcome.video_frames, outcome.mfcc_frames
            entry.warning, entry.status = outcome.warning, "extracted"
            scales[rec.id] = outcome.render_scale
        else:
            target.unlink(missing_ok=True)  # a stale file from an earlier run no longer matches its source
            entry.error, entry.status = outcome.error, "failed"

    n_workers = min(int(jobs), len(todo))
    interrupted = terminated = False
    try:
        with sigterm_stops():
            if n_workers <= 1 and todo:
                from avlips.features.face import FaceTracker

                restore = _limit_threads()
                try:
                    with FaceTracker() as tracker:
                        for rec, target in progress(todo, desc="extract", quiet=quiet, unit="utt"):
                            outcome = _extract_to_file(rec, target, config, tracker, strict, mouth_scale)
                            finish(rec, target, outcome)
                finally:
                    restore()
            elif todo:
                pool = _Workers(n_workers, config, strict, mouth_scale)
                try:
                    for rec, target, outcome in progress(
                        pool.run(todo), total=len(todo), desc="extract", quiet=quiet, unit="utt"
                    ):
                        finish(rec, target, outcome)
                finally:
                    for rec, target, outcome in pool.stop():  # finished as the run was stopped
                        finish(rec, target, outcome)
            check_not_stopped()  # a stop a library swallowed is a stop: the manifest below says so
    except BaseException as exc:
        # Ctrl-C, SIGTERM, or workers that cannot start: the manifest still lists what was done, and only that.
        entries = [statuses[r.id] for r in recs if statuses[r.id].status]
        _write_manifest(manifest, entries, config, corpus_dir, interrupted=True)
        if not isinstance(exc, KeyboardInterrupt):
            raise
        interrupted, terminated = True, isinstance(exc, Terminated)
    else:
        entries = [statuses[r.id] for r in recs]
        _write_manifest(manifest, entries, config, corpus_dir)
        notes.extend(_scale_notes(scales, config))
        notes.extend(_foreign_notes(out, {e.file for e in entries}))
    summary = ExtractSummary(
        entries, manifest, time.perf_counter() - start, n_workers or 1, timings, cpu_timings, notes, interrupted,
        len(recs) - len(entries),
    )  # fmt: skip
    if interrupted:
        raise ExtractInterrupted(summary, terminated=terminated)
    return summary


def _meta_number(meta: dict[str, Any], key: str, source: str) -> float:
    """A number of a feature file's metadata, as the writer stores it (a string such as "25" is a damaged file)."""
    value = meta[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FeatureError(f"{source}: the metadata's {key} must be a number, got {value!r:.40}")
    return float(value)


def _other_recordings_file(target: Path, rec: Recording) -> str | None:
    """The video a feature file about to be written over was made from, where it is another recording than
    ``rec``'s (another path, and not the same file moved: its size and modification time differ), else None."""
    meta = _read_meta(target) if target.is_file() else None
    sources = meta.get("sources") if isinstance(meta, dict) else None
    stamp = sources[0] if isinstance(sources, list) and sources and isinstance(sources[0], dict) else {}
    old = stamp.get("path")
    if not isinstance(old, str):
        return None
    try:
        now = SourceStamp.of(rec.video)
    except OSError:
        return None
    moved = stamp.get("size") == now.size and stamp.get("mtime_ns") == now.mtime_ns
    return old if old != now.path and not moved else None


def _one_of_each_file(recs: Sequence[Recording]) -> tuple[list[Recording], list[tuple[str, str]]]:
    """The recordings, each file once (symbolic links and hard links resolved), and the ``(left out, kept)`` ids."""
    kept: list[Recording] = []
    seen: dict[tuple[int, int], str] = {}
    twins: list[tuple[str, str]] = []
    for rec in recs:
        try:
            st = Path(rec.video).stat()
            key = (st.st_dev, st.st_ino)
        except OSError:  # missing or unreadable: extraction says so, by name
            kept.append(rec)
            continue
        if key in seen:
            twins.append((rec.id, seen[key]))
            continue
        seen[key] = rec.id
        kept.append(rec)
    return kept, twins


def _foreign_notes(out: Path, listed: set[str]) -> list[str]:
    """A note where the features folder holds feature files this corpus did not make (another extraction into the
    same folder): training and scoring read every feature file in the folder, not the manifest's."""
    found = (p.relative_to(out).as_posix() for p in out.rglob("*.npz"))
    others = sorted(r for r in found if r not in listed and not any(part.startswith(".") for part in r.split("/")))
    if not others:
        return []
    return [f"{out}: {len(others)} feature file(s) not from this corpus ({', '.join(others[:3])}"
            f"{', ...' if len(others) > 3 else ''}): train and score read them too"]  # fmt: skip


def _scale_notes(scales: Mapping[str, int], config: FeatureConfig) -> list[str]:
    """What the user should know of the render crops: that there are some, and when recordings got different ones
    (training then uses the smallest common scale, or the 80x48 crops)."""
    counts = {k: sum(1 for v in scales.values() if v == k) for k in sorted(set(scales.values()))}
    if set(counts) <= {1}:
        return []
    h, w = config.mouth_height, config.mouth_width
    kinds = ", ".join(f"{n} at {w * k}x{h * k}" if k > 1 else f"{n} without" for k, n in counts.items())
    if len(counts) == 1:
        ((k, n),) = counts.items()
        return [f"render crops for the samples renderer (HD video): {n} recording(s) keep mouths at {w * k}x{h * k}"]
    low = min(counts)
    used = f"{w * low}x{h * low}" if low > 1 else f"{w}x{h}"
    return [f"render crops of different sizes ({kinds}): a model trained on all of them keeps {used} mouths"]


def _write_manifest(
    path: Path,
    entries: Sequence[UtteranceStatus],
    config: FeatureConfig,
    corpus: PathLike,
    *,
    interrupted: bool = False,
) -> None:
    doc = {
        "format": MANIFEST_FORMAT,
        "version": 1,
        "corpus": str(corpus),
        "config": config.to_dict(),
        "interrupted": interrupted,
        "counts": {s: sum(1 for e in entries if e.status == s) for s in ("extracted", "cached", "failed")},
        "utterances": [e.to_dict() for e in entries],
    }
    write_json(path, doc, allow_nan=True)


def read_manifest(features_dir: PathLike) -> dict[str, Any]:
    """The manifest of an extracted features folder; :class:`FeatureError` if there is none or it is malformed."""
    path = Path(features_dir) / MANIFEST_NAME
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise FeatureError(f"{path}: no readable manifest ({exc}); run `avlips extract` first") from exc
    if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT:
        raise FeatureError(f"{path}: not an avlips features manifest")
    return doc


# ------------------------------------------------------------------------------------------------------- loading


def load_features_dir(features_dir: PathLike) -> list[UtteranceFeatures]:
    """Load every feature file under ``features_dir`` (recursively), sorted by id.

    Raises
    ------
    FeatureError
        The folder is missing or holds no feature file, a file is not a valid feature file (named), or the files
        were made with different feature settings (the first differing file and settings are named).
    """
    root = Path(features_dir)
    if root.is_file():
        raise FeatureError(f"{root}: a file, not a folder: give the folder of the feature files ({root.parent})")
    if not root.is_dir():
        raise FeatureError(f"{root}: no such folder")
    files = sorted(
        p for p in root.rglob("*.npz") if not any(part.startswith(".") for part in p.relative_to(root).parts)
    )
    if not files:
        raise FeatureError(f"{root}: no feature files (.npz); run `avlips extract CORPUS_DIR -o {root}` first")
    utts, bad = [], []
    for f in files:  # every bad file said at once, not one per run
        try:
            utts.append(UtteranceFeatures.load(f))
        except FeatureError as exc:
            bad.append(str(exc))
    if len(bad) == 1:
        raise FeatureError(bad[0])
    if bad:
        listed = "\n  ".join(bad[:10]) + (f"\n  ... and {len(bad) - 10} more" if len(bad) > 10 else "")
        raise FeatureError(f"{root}: {len(bad)} of its {len(files)} feature files cannot be used:\n  {listed}")
    ref = utts[0].config.to_dict()
    for f, u in zip(files, utts, strict=True):
        cfg = u.config.to_dict()
        if cfg != ref:
            diff = {k: (ref[k], cfg[k]) for k in ref if ref[k] != cfg[k]}
            raise FeatureError(
                f"{f}: made with other feature settings than {files[0]} ({diff}); extract the corpus again with one "
                "configuration"
            )
    dup = find_duplicates([u.id for u in utts])
    if dup:
        raise FeatureError(f"{root}: several feature files hold the same utterance ids {dup[:5]}")
    return sorted(utts, key=lambda u: u.id)


# ----------------------------------------------------------------------------------------------------- alignment


def common_config(utterances: Sequence[UtteranceFeatures], *, error: type[AvlipsError] = FeatureError) -> FeatureConfig:
    """The feature settings every utterance was extracted with; ``error`` naming the first that differs.

    The one check of feature-setting consistency (training, the evaluation and feature folders use it): a model
    trained on mixed settings would convert none of them correctly.
    """
    if not utterances:
        raise error("no utterances")
    config = utterances[0].config
    for utt in utterances[1:]:
        if utt.config != config:
            ref, cur = config.to_dict(), utt.config.to_dict()
            diff = {k: (ref[k], cur[k]) for k in ref if ref[k] != cur[k]}
            raise error(
                f"{utt.source or utt.id}: made with other feature settings than "
                f"{utterances[0].source or utterances[0].id} ({diff}); extract the corpus again with one configuration"
            )
    return config


class AlignedStreams(dict[str, np.ndarray]):
    """The statics of the streams of one utterance on the MFCC clock: a ``dict`` name -> ``(T, static_dim)``.

    Attributes
    ----------
    face_valid : (T,) bool
        True where both video frames the value is interpolated from had a valid face.
    times : (T,) float64
        Seconds of each kept frame on the MFCC clock.
    first_frame : int
        Index in ``utt.mfcc`` of the first kept frame (the kept frames are ``first_frame .. first_frame + T - 1``).
    """

    face_valid: np.ndarray
    times: np.ndarray
    first_frame: int

    def __init__(
        self, streams: Mapping[str, np.ndarray], *, face_valid: np.ndarray, times: np.ndarray, first_frame: int
    ) -> None:
        super().__init__(streams)
        self.face_valid = face_valid
        self.times = times
        self.first_frame = first_frame


def _fill_invalid(values: np.ndarray, times: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Replace the frames without a face by linear interpolation between the valid ones (held at the ends)."""
    if valid.all() or not valid.any():
        return values
    out = values.copy()
    out[~valid] = resample_to_times(values[valid], times[valid], times[~valid])
    return out


def aligned_streams(
    utt: UtteranceFeatures,
    eigenlips: _Transform | None = None,
    *,
    interpolation: str = "linear",
    trim: bool = True,
    lip_shape: LipShapeBasis | None = None,
) -> AlignedStreams:
    """Put MFCC, AU and eigenlips statics on one clock, the MFCC frames, trimmed to a common length.

    AU and eigenlips coefficients (``eigenlips.transform(utt.mouth)``) are interpolated linearly from the video frame
    times onto the MFCC frame times ``t / config.frame_rate`` (:func:`avlips.streams.resample_to_times`), as the paper
    does. Only MFCC frames within ``[video_times[0], video_times[-1]]`` are kept, never extrapolated: a GRID clip keeps
    MFCC frames 0..592 of 596. Video frames without a valid face are first filled from their valid neighbours (so
    values stay finite and smooth) and the result's ``face_valid`` is False wherever an invalid frame contributes.

    Parameters
    ----------
    utt
        Extracted features.
    eigenlips
        A fitted :class:`avlips.features.eigenlips.Eigenlips` (anything with ``transform(crops) -> (Tv, K)``);
        None leaves out the ``"lips"`` stream (conversion input needs only ``"mfcc"`` and ``"au"``).
    interpolation
        ``"linear"`` (the paper's) or ``"cubic"``: the interpolant of :func:`avlips.streams.resample_to_times` (a
        model records which it was trained with, :class:`avlips.model.inputs.Preparation`).
    trim
        Keep only the MFCC frames within the video's span (training: no extrapolated truth). ``False`` keeps every
        MFCC frame (animation: the output covers the whole audio), the values held beyond the video's ends; valid
        there for a frame period only (where the edge frame is on screen, :func:`avlips.streams.on_screen`), as on
        the streaming clock: beyond, no face was seen and conversion falls back on speech.
    lip_shape
        A fitted :class:`~avlips.features.lip_shape.LipShapeBasis`: adds the ``"shape"`` stream, the PCA
        coefficients of the utterance's lip shapes (on the same clock, by the same interpolant).

    Returns
    -------
    AlignedStreams
        ``{"mfcc": (T, n_mfcc), "au": (T, 4), "lips": (T, K)}`` (and ``"shape": (T, k)``) with ``.face_valid``,
        ``.times``, ``.first_frame``.

    Raises
    ------
    FeatureError
        The audio and video do not overlap in time; a lip shape is asked for and the features have none.
    """
    rate = utt.config.frame_rate
    t_all = np.arange(len(utt.mfcc), dtype=np.float64) / rate
    vt = np.asarray(utt.video_times, dtype=np.float64)
    eps = 1e-9
    inside = (t_all >= vt[0] - eps) & (t_all <= vt[-1] + eps)
    keep = np.flatnonzero(inside) if trim else np.arange(len(t_all))
    if not inside.any():
        raise FeatureError(
            f"{utt.source or utt.id}: audio (0..{t_all[-1]:.3f} s) and video ({vt[0]:.3f}..{vt[-1]:.3f} s) do not "
            "overlap"
        )
    first, last = int(keep[0]), int(keep[-1]) + 1
    times = t_all[first:last]
    valid_v = np.asarray(utt.face_valid, dtype=bool)
    streams: dict[str, np.ndarray] = {"mfcc": np.asarray(utt.mfcc[first:last], dtype=np.float64)}
    video_streams: dict[str, np.ndarray] = {"au": np.asarray(utt.au, dtype=np.float64)}
    if eigenlips is not None:
        video_streams["lips"] = np.asarray(eigenlips.transform(utt.mouth), dtype=np.float64)
    if lip_shape is not None:
        if utt.lip_shape is None or utt.lip_neutral is None:
            raise FeatureError(
                f"{utt.source or utt.id}: the features hold no lip shape (made without one, or by an older avlips); "
                "extract them again with `avlips extract`"
            )
        video_streams["shape"] = lip_shape.transform(utt.lip_shape, utt.lip_neutral)
    for name, values in video_streams.items():
        if values.ndim != 2 or values.shape[0] != len(vt):
            raise FeatureError(f"{utt.source or utt.id}: {name} must have one row per video frame, got {values.shape}")
        filled = _fill_invalid(values, vt, valid_v)
        streams[name] = resample_to_times(filled, vt, times, kind=interpolation, valid=valid_v)
    # A frame is valid when both video frames around it are (a cubic's outer neighbours count only when valid), and
    # it is on screen: no face was seen more than a frame period before the video's first frame or after its last.
    invalid = np.interp(times, vt, (~valid_v).astype(np.float64))
    return AlignedStreams(streams, face_valid=(invalid == 0.0) & on_screen(times, vt, 1.0 / utt.fps), times=times,
                          first_frame=first)  # fmt: skip
