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
    One ``avlips-features`` v1 file per utterance, ``OUT_DIR/<id>.npz``, written atomically with the mouth crops
    compressed; its metadata hold the feature configuration and the size and modification time of every source file,
    and it is skipped when all of them still match. A ``manifest.json`` lists every utterance with its status
    (``extracted``, ``cached``, ``failed``) and error message. A failing recording is reported by name, leaves no
    feature file behind (a stale one from an earlier run is removed) and does not stop the others.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from avlips.errors import AvlipsError, FaceNotFoundError, FeatureError, InputShapeError, MediaError
from avlips.features.config import FeatureConfig
from avlips.fileio import META_KEY, ArrayHeader, load_npz, save_npz, write_json
from avlips.progress import progress
from avlips.streams import resample_to_times

if TYPE_CHECKING:
    from avlips.features.face import FaceTracker

PathLike = str | os.PathLike[str]

FEATURES_FORMAT = "avlips-features"
FEATURES_VERSION = 1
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


@dataclass(frozen=True)
class SourceStamp:
    """A source file as it was when features were extracted: path, size in bytes, modification time (ns)."""

    path: str
    size: int
    mtime_ns: int

    @classmethod
    def of(cls, path: PathLike) -> SourceStamp:
        st = Path(path).stat()
        return cls(str(path), int(st.st_size), int(st.st_mtime_ns))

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
        for name in ("mfcc", "au", "video_times"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise FeatureError(f"{where}: {name} holds NaN or infinite values")
        if np.asarray(self.mouth).dtype != np.uint8 or np.asarray(self.face_valid).dtype != np.bool_:
            raise FeatureError(f"{where}: mouth must be uint8 and face_valid bool")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise FeatureError(f"{where}: fps must be positive, got {self.fps}")

    @property
    def n_video_frames(self) -> int:
        return int(len(self.video_times))

    def save(self, path: PathLike) -> None:
        """Write an ``avlips-features`` v1 file atomically (compressed, no pickles)."""
        arrays: dict[str, np.ndarray] = {
            "mfcc": np.asarray(self.mfcc, dtype=np.float64),
            "au": np.asarray(self.au, dtype=np.float64),
            "face_valid": np.asarray(self.face_valid, dtype=bool),
            "mouth": np.asarray(self.mouth, dtype=np.uint8),
            "video_times": np.asarray(self.video_times, dtype=np.float64),
        }
        if self.mouth_transforms is not None:
            arrays["mouth_transforms"] = np.asarray(self.mouth_transforms, dtype=np.float64)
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
        }
        save_npz(path, arrays, meta, compress=True)

    @classmethod
    def load(cls, path: PathLike) -> UtteranceFeatures:
        """Read a file written by :meth:`save`; :class:`FeatureError` naming the file if it is not one."""
        arrays, meta = load_npz(
            path,
            kind=FEATURES_FORMAT,
            versions=(FEATURES_VERSION,),
            error=FeatureError,
            check=lambda headers, meta: cls._check_headers(headers, meta, str(path)),
        )
        missing = [k for k in ("mfcc", "au", "face_valid", "mouth", "video_times") if k not in arrays]
        if missing:
            raise FeatureError(f"{path}: feature file lacks the streams {missing}; extract it again")
        try:
            config = FeatureConfig.from_dict(dict(meta["config"]), source=str(path))
            stamps = tuple(SourceStamp(str(s["path"]), int(s["size"]), int(s["mtime_ns"])) for s in meta["sources"])
            return cls(
                id=str(meta["id"]),
                mfcc=arrays["mfcc"],
                au=arrays["au"],
                face_valid=arrays["face_valid"],
                mouth=arrays["mouth"],
                video_times=arrays["video_times"],
                fps=float(meta["fps"]),
                config=config,
                source=str(meta["source"]),
                audio_source=str(meta.get("audio_source", "")),
                mouth_transforms=arrays.get("mouth_transforms"),
                stamps=stamps,
            )
        except FeatureError as exc:
            msg = str(exc)
            raise FeatureError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from exc
        except (KeyError, TypeError, ValueError) as exc:
            raise FeatureError(f"{path}: malformed feature file metadata ({type(exc).__name__}: {exc})") from exc

    @staticmethod
    def _check_headers(headers: Mapping[str, ArrayHeader], meta: dict[str, Any], source: str) -> None:
        """Before any array is read: the shapes the arrays' headers declare must be those the metadata implies.

        So a crafted file cannot make the loader allocate more than the frame counts and crop size it states (the
        total is bounded by :func:`avlips.fileio.load_npz` too); a file without the counts is checked after loading.
        """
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
        }
        for name, header in headers.items():
            if name in expected and header.shape != expected[name]:
                raise FeatureError(
                    f"{source}: array {name!r} declares shape {header.shape}, the metadata implies {expected[name]} "
                    "(a damaged or crafted file)"
                )


def _read_meta(path: Path) -> dict[str, Any] | None:
    """The metadata of a feature file, or None when it is missing or unreadable (only that entry is read)."""
    try:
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
    if not root.is_dir():
        raise MediaError(f"{root}: no such folder")
    videos: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            if not name.startswith(".") and Path(name).suffix.lower() in VIDEO_SUFFIXES:
                videos.append(Path(dirpath) / name)
    if not videos:
        raise MediaError(
            f"{root}: no recordings found (looked for video files {', '.join(VIDEO_SUFFIXES)} in it and its subfolders)"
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


@contextmanager
def _timed(timings: dict[str, float] | None, cpu_timings: dict[str, float] | None, stage: str) -> Iterator[None]:
    start, cpu_start = time.perf_counter(), time.process_time()
    try:
        yield
    finally:
        if timings is not None:
            timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - start
        if cpu_timings is not None:
            cpu_timings[stage] = cpu_timings.get(stage, 0.0) + time.process_time() - cpu_start


def extract_recording(
    video_path: PathLike,
    *,
    audio_path: PathLike | None = None,
    config: FeatureConfig,
    utt_id: str | None = None,
    tracker: FaceTracker | None = None,
    timings: dict[str, float] | None = None,
    cpu_timings: dict[str, float] | None = None,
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

    Returns
    -------
    UtteranceFeatures
        With ``video_times`` on the MFCC clock (see the module docstring).

    Raises
    ------
    MediaError
        The video or audio cannot be decoded, or there is no audio.
    FaceNotFoundError
        The face is tracked in fewer than :data:`MIN_VALID_FRACTION` of the frames (or fewer than
        ``config.neutral_frames``).
    """
    from avlips import media
    from avlips.features.action_units import action_units, neutral_shape
    from avlips.features.audio import mfcc
    from avlips.features.face import track_faces
    from avlips.features.mouth import crop_mouths, mouth_transforms

    video_path = Path(video_path)
    audio_file = Path(audio_path) if audio_path is not None else None
    stamps: tuple[SourceStamp, ...] = (SourceStamp.of(video_path),) if video_path.is_file() else ()
    if audio_file is not None and audio_file.is_file():
        stamps += (SourceStamp.of(audio_file),)
    with _timed(timings, cpu_timings, "decode"):
        video = media.read_video(video_path)
        audio = media.read_audio(audio_file or video_path, sample_rate=config.sample_rate)
    with _timed(timings, cpu_timings, "mfcc"):
        cep = mfcc(audio, config)
    with _timed(timings, cpu_timings, "tracking"):
        track = track_faces(
            video.frames, times=video.times, max_gap=config.max_gap, source=str(video_path), tracker=tracker
        )
    n_valid = int(np.count_nonzero(track.valid))
    if n_valid < max(config.neutral_frames, MIN_VALID_FRACTION * video.n_frames):
        raise FaceNotFoundError(
            f"{video_path}: the face was tracked in only {n_valid} of {video.n_frames} frames (at least "
            f"{MIN_VALID_FRACTION:.0%} are needed); is the face visible, lit and frontal?"
        )
    with _timed(timings, cpu_timings, "aus"):
        au = action_units(track, neutral_shape(track, config.neutral_frames))
    with _timed(timings, cpu_timings, "crops"):
        transforms = mouth_transforms(track, config)
        crops = crop_mouths(video.frames, transforms, config)
    return UtteranceFeatures(
        id=utt_id if utt_id is not None else video_path.stem,
        mfcc=cep,
        au=np.asarray(au, dtype=np.float64),
        face_valid=np.asarray(track.valid, dtype=bool),
        mouth=crops,
        video_times=video.times - audio.start,
        fps=video.fps,
        config=config,
        source=str(video_path),
        audio_source=str(audio_file) if audio_file is not None else "",
        mouth_transforms=transforms,
        stamps=stamps,
    )


# ------------------------------------------------------------------------------------------------ corpus extraction


@dataclass
class UtteranceStatus:
    """One manifest entry."""

    id: str
    source: str
    audio: str | None
    file: str
    status: str  # "extracted", "cached" or "failed"
    error: str | None = None
    video_frames: int | None = None
    mfcc_frames: int | None = None
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id, "source": self.source, "audio": self.audio, "file": self.file, "status": self.status,
            "error": self.error, "video_frames": self.video_frames, "mfcc_frames": self.mfcc_frames,
            "seconds": round(self.seconds, 4),
        }  # fmt: skip


@dataclass
class ExtractSummary:
    """What :func:`extract_corpus` did: one :class:`UtteranceStatus` per recording, the manifest, time per stage.

    ``timings`` and ``cpu_timings`` are wall-clock and CPU seconds per stage (:data:`STAGES`), summed over the
    recordings extracted in this run (over all workers).
    """

    utterances: list[UtteranceStatus]
    manifest: Path
    elapsed: float
    jobs: int
    timings: dict[str, float] = field(default_factory=dict)
    cpu_timings: dict[str, float] = field(default_factory=dict)

    def count(self, status: str) -> int:
        return sum(1 for u in self.utterances if u.status == status)

    @property
    def ok(self) -> bool:
        """Whether every recording was extracted or was already up to date."""
        return self.count("failed") == 0

    @property
    def failures(self) -> list[UtteranceStatus]:
        return [u for u in self.utterances if u.status == "failed"]

    @property
    def video_frames(self) -> int:
        """Video frames extracted in this run (cached ones not counted)."""
        return sum(u.video_frames or 0 for u in self.utterances if u.status == "extracted")

    def report(self) -> str:
        """A human-readable summary: one line per failure (by name), then the counts."""
        # the error of a media file usually starts with its path already; say it once
        lines = [f"failed: {u.id}: {u.error}" if (u.error or "").startswith(f"{u.source}:")
                 else f"failed: {u.id} ({u.source}): {u.error}" for u in self.failures]
        rate = (
            f", {self.video_frames / self.elapsed:.0f} video frames/s" if self.elapsed > 0 and self.video_frames else ""
        )
        lines.append(
            f"{len(self.utterances)} recordings: {self.count('extracted')} extracted, {self.count('cached')} up to "
            f"date, {self.count('failed')} failed in {self.elapsed:.1f} s with {self.jobs} job(s){rate}; "
            f"manifest {self.manifest}"
        )
        return "\n".join(lines)


def _is_up_to_date(target: Path, rec: Recording, config: FeatureConfig) -> bool:
    meta = _read_meta(target) if target.is_file() else None
    if meta is None or meta.get("format") != FEATURES_FORMAT or meta.get("version") != FEATURES_VERSION:
        return False
    if meta.get("config") != config.to_dict() or meta.get("id") != rec.id:
        return False
    try:
        now = [s.to_dict() for s in rec.stamps()]
    except OSError:
        return False
    return bool(meta.get("sources") == now)


#: What a worker returns: error message or None, video frames, MFCC frames, wall and CPU seconds per stage.
_Result = tuple[str | None, int | None, int | None, dict[str, float], dict[str, float]]

# The worker's tracker: one per process, made by the pool initializer, because mediapipe's graph must be created in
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


def _worker_init() -> None:
    global _WORKER_TRACKER
    from avlips.features.face import FaceTracker

    # A worker reports everything through its return value; what reaches its stderr is mediapipe's native logging
    # (XNNPACK, feedback tensors), a few lines per clip that would bury the progress bar and the summary.
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    os.close(devnull)
    _limit_threads()  # this process only extracts: the limits stay for its lifetime
    _WORKER_TRACKER = FaceTracker()


def _extract_to_file(rec: Recording, target: Path, config: FeatureConfig, tracker: FaceTracker | None) -> _Result:
    """Extract one recording into ``target``; returns (error or None, video frames, mfcc frames, wall and CPU times)."""
    wall: dict[str, float] = {}
    cpu: dict[str, float] = {}
    try:
        feats = extract_recording(
            rec.video, audio_path=rec.audio, config=config, utt_id=rec.id, tracker=tracker, timings=wall,
            cpu_timings=cpu,
        )  # fmt: skip
        with _timed(wall, cpu, "write"):
            feats.save(target)
        return None, feats.n_video_frames, len(feats.mfcc), wall, cpu
    except AvlipsError as exc:
        return str(exc), None, None, wall, cpu
    except Exception as exc:  # a bug or a library failure on one file must not stop the corpus; it is reported
        return f"{rec.video}: unexpected {type(exc).__name__}: {exc}", None, None, wall, cpu


def _worker_run(rec: Recording, target: Path, config: FeatureConfig) -> _Result:
    return _extract_to_file(rec, target, config, _WORKER_TRACKER)


def extract_corpus(
    corpus_dir: PathLike,
    out_dir: PathLike,
    *,
    config: FeatureConfig | None = None,
    jobs: int = 1,
    quiet: bool = False,
    recordings: Sequence[Recording] | None = None,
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
        Worker processes (each with its own face tracker); 1 runs in this process.
    quiet
        No progress bar.
    recordings
        Extract these instead of searching ``corpus_dir`` (ids and paths as :func:`find_recordings` gives them).

    Returns
    -------
    ExtractSummary
        ``.ok`` is True when every recording succeeded or was up to date; ``.report()`` is the summary.

    Raises
    ------
    MediaError
        ``corpus_dir`` does not exist or holds no recording (nothing is written then).
        ``out_dir`` cannot be created or written.
    """
    config = config if config is not None else FeatureConfig()
    if int(jobs) != jobs or jobs < 1:
        raise InputShapeError(f"jobs must be a positive integer, got {jobs!r}")
    start = time.perf_counter()
    recs = list(recordings) if recordings is not None else find_recordings(corpus_dir)
    ids = [r.id for r in recs]
    if len(set(ids)) != len(ids):
        raise InputShapeError(f"recordings share ids {sorted({i for i in ids if ids.count(i) > 1})[:5]}")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MediaError(f"{out}: cannot create the features folder ({exc.strerror or exc})") from exc
    if not os.access(out, os.W_OK | os.X_OK):
        raise MediaError(f"{out}: the features folder is not writable")
    statuses: dict[str, UtteranceStatus] = {}
    todo: list[tuple[Recording, Path]] = []
    for rec in recs:
        target = out / f"{rec.id}.npz"
        entry = UtteranceStatus(
            rec.id, str(rec.video), str(rec.audio) if rec.audio else None, target.relative_to(out).as_posix(), ""
        )
        statuses[rec.id] = entry
        if _is_up_to_date(target, rec, config):
            meta = _read_meta(target) or {}
            entry.status = "cached"
            entry.video_frames, entry.mfcc_frames = meta.get("video_frames"), meta.get("mfcc_frames")
        else:
            todo.append((rec, target))

    timings: dict[str, float] = {}
    cpu_timings: dict[str, float] = {}

    def finish(rec: Recording, target: Path, result: _Result) -> None:
        error, n_video, n_mfcc, wall, cpu = result
        entry = statuses[rec.id]
        entry.seconds = sum(wall.values())  # work on this recording, wherever and whenever it ran
        for totals, part in ((timings, wall), (cpu_timings, cpu)):
            for k, v in part.items():
                totals[k] = totals.get(k, 0.0) + v
        if error is None:
            entry.status, entry.video_frames, entry.mfcc_frames = "extracted", n_video, n_mfcc
        else:
            entry.status, entry.error = "failed", error
            target.unlink(missing_ok=True)  # a stale file from an earlier run no longer matches its source

    n_workers = min(int(jobs), len(todo))
    if n_workers <= 1:
        from avlips.features.face import FaceTracker

        if todo:
            restore = _limit_threads()
            try:
                with FaceTracker() as tracker:
                    for rec, target in progress(todo, desc="extract", quiet=quiet, unit="utt"):
                        finish(rec, target, _extract_to_file(rec, target, config, tracker))
            finally:
                restore()
    else:
        # spawn, not fork: mediapipe, PyAV and tqdm hold threads that a forked child would inherit half-dead.
        with ProcessPoolExecutor(n_workers, mp_context=get_context("spawn"), initializer=_worker_init) as pool:
            submitted: dict[Future[Any], tuple[Recording, Path]] = {}
            for rec, target in todo:
                submitted[pool.submit(_worker_run, rec, target, config)] = (rec, target)
            done = as_completed(submitted)
            for fut in progress(done, total=len(submitted), desc="extract", quiet=quiet, unit="utt"):
                rec, target = submitted[fut]
                try:
                    result = fut.result()
                except BrokenProcessPool:
                    result = (f"{rec.video}: the worker process died while extracting it", None, None, {}, {})
                finish(rec, target, result)

    entries = [statuses[r.id] for r in recs]
    manifest = out / MANIFEST_NAME
    _write_manifest(manifest, entries, config, corpus_dir)
    return ExtractSummary(entries, manifest, time.perf_counter() - start, n_workers or 1, timings, cpu_timings)


def _write_manifest(path: Path, entries: Sequence[UtteranceStatus], config: FeatureConfig, corpus: PathLike) -> None:
    doc = {
        "format": MANIFEST_FORMAT,
        "version": 1,
        "corpus": str(corpus),
        "config": config.to_dict(),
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
    if not root.is_dir():
        raise FeatureError(f"{root}: no such folder")
    files = sorted(
        p for p in root.rglob("*.npz") if not any(part.startswith(".") for part in p.relative_to(root).parts)
    )
    if not files:
        raise FeatureError(f"{root}: no feature files (.npz); run `avlips extract CORPUS_DIR -o {root}` first")
    utts = [UtteranceFeatures.load(f) for f in files]
    ref = utts[0].config.to_dict()
    for f, u in zip(files, utts, strict=True):
        cfg = u.config.to_dict()
        if cfg != ref:
            diff = {k: (ref[k], cfg[k]) for k in ref if ref[k] != cfg[k]}
            raise FeatureError(
                f"{f}: made with other feature settings than {files[0]} ({diff}); extract the corpus again with one "
                "configuration"
            )
    ids = [u.id for u in utts]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise FeatureError(f"{root}: several feature files hold the same utterance ids {dup[:5]}")
    return sorted(utts, key=lambda u: u.id)


# ----------------------------------------------------------------------------------------------------- alignment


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
        MFCC frame (animation: the output covers the whole audio), the values held beyond the video's ends (valid
        where the edge frame is, as the streaming clock holds them).

    Returns
    -------
    AlignedStreams
        ``{"mfcc": (T, n_mfcc), "au": (T, 4), "lips": (T, K)}`` with ``.face_valid``, ``.times``, ``.first_frame``.

    Raises
    ------
    FeatureError
        The audio and video do not overlap in time.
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
    for name, values in video_streams.items():
        if values.ndim != 2 or values.shape[0] != len(vt):
            raise FeatureError(f"{utt.source or utt.id}: {name} must have one row per video frame, got {values.shape}")
        filled = _fill_invalid(values, vt, valid_v)
        streams[name] = resample_to_times(filled, vt, times, kind=interpolation, valid=valid_v)
    # A frame is valid when both video frames around it are (a cubic's outer neighbours count only when valid).
    invalid = np.interp(times, vt, (~valid_v).astype(np.float64))
    return AlignedStreams(streams, face_valid=invalid == 0.0, times=times, first_frame=first)
