"""The main job: a trained model plus speech (and, when a camera saw the face, its lip AUs) in, lip animation out.

``animate(model, audio=..., video=..., avatar=..., mode=..., output=...)`` runs the conversion stage of the paper's
Fig. 2 end to end, in three steps that can also be called one by one:

1. :func:`prepare_inputs`: decode the driving audio (any file with an audio track) and compute its MFCCs with the
   model's feature settings; with a face video, track the face, estimate the four lip AUs (neutral shape from the
   first frames) and the mouth transforms that say where the mouth is in each frame.
2. :func:`convert_lips`: the model's :class:`~avlips.model.convert.Converter` turns the input streams of the chosen
   mode (``speech``, ``au`` or ``speech+au``) into the lips PCA trajectory at the feature rate (MAP mixture sequence,
   Eq. 4, and MLPG, Eq. 5).
3. :func:`write_outputs`: by the extension of the output, ``.mp4`` renders the trajectory into the target face
   (:mod:`avlips.render`) and encodes it with the driving audio; ``.csv`` / ``.tsv`` / ``.json`` / ``.npz`` write the
   trajectory per output frame (:mod:`avlips.export`).

The target face
    With a video, its own frames (the mouth replaced). Without one, a still portrait animated as an avatar (the head
    held still, only the mouth moving): ``avatar`` if given; else the reference face the model keeps of its
    training speaker (``LipsModel.reference_face``, when the model has one), since the mouths the model makes are
    that speaker's; else, as a last resort, the built-in portrait ``skimage.data.astronaut()``, which is another
    person, so :attr:`AnimationResult.notes` says so and suggests ``--avatar``.

Modes
    ``speech+au`` is the default with a video (the paper's A/V input), ``speech`` without one; ``au`` and
    ``speech+au`` need a video.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from avlips.avatar import shape_target
from avlips.blas import one_blas_thread
from avlips.errors import AvlipsError, FaceNotFoundError, MediaError, ModelFormatError, OptionsError, naming_model
from avlips.export import AU_NAMES, Trajectory, check_fps, export_format, write_trajectory
from avlips.features.audio import low_rate_note
from avlips.features.config import FeatureConfig
from avlips.fileio import check_output, not_a_file, writable_folder
from avlips.formats import (
    AVATAR_FORMATS,
    BINARY_FORMATS,
    FORMAT_EXTENSIONS,
    OUTPUT_FORMATS,
    RENDERERS,
    RHUBARB_FORMATS,
    STDOUT,
    check_format_options,
)
from avlips.media import Audio, AudioFile, iter_audio, iter_video, length_note, video_rate, write_video
from avlips.modes import Mode, check_model_mode, resolve_mode, uses_au
from avlips.streams import frame_times, resample_to_times, resample_trajectory

if TYPE_CHECKING:
    from avlips.corpus import AlignedStreams, UtteranceFeatures
    from avlips.features.eigenlips import Eigenlips
    from avlips.model.io import LipsModel
    from avlips.render import InverseTransformer, RenderSettings
    from avlips.samples import SampleLibrary

#: Output extensions: a rendered video, or trajectories (see :mod:`avlips.export`).
VIDEO_EXTENSIONS = (".mp4",)
#: Shortest driving audio accepted, in seconds: below this there is nothing to animate.
MIN_AUDIO_S = 0.1
#: Frame rate of avatar videos and trajectory exports when neither ``fps`` nor a video sets one.
DEFAULT_FPS = 25.0
#: H.264 quality of a video output (x264's constant rate factor): visually lossless.
DEFAULT_CRF = 18
#: Seconds of driving audio decoded (and analysed) at a time: memory does not grow with the audio's length.
AUDIO_BLOCK_S = 10.0
#: Offline conversion in pieces of this many seconds, each with this much more on both sides (then dropped).
CONVERT_BLOCK_S = 20.0
CONVERT_CONTEXT_S = 5.0
#: Image files accepted as a portrait (anything else is read as a video and its first frame taken).
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


@dataclass
class AnimationInputs:
    """What the conversion and the rendering need of the driving media, on one clock.

    The clock is the MFCC clock of :mod:`avlips.corpus`: 0 is the first sample of the driving audio.

    Attributes
    ----------
    audio
        The driving audio at its own rate (muxed into the output as it is). From :func:`prepare_inputs`, an
        :class:`~avlips.media.AudioFile`: its length and rate, the samples decoded again only when asked for (to mux
        them), so a long recording is not held.
    mfcc
        ``(Ta, n_mfcc)`` MFCC statics at ``config.frame_rate``; frame t at ``t / frame_rate`` seconds.
    config
        The model's feature settings they were computed with.
    video
        The face video file (the rendering target; its frames are decoded again, one at a time, when rendering),
        or None (avatar).
    utterance
        With a video, its features as training extracts them (``corpus.extract_recording``): lip AUs, face
        validity, mouth transforms and video frame times on the MFCC clock, one per video frame.
    sources
        The files, for messages and metadata.
    """

    audio: Audio
    mfcc: np.ndarray
    config: FeatureConfig
    video: Path | None = None
    utterance: UtteranceFeatures | None = None
    sources: dict[str, str] = field(default_factory=dict)
    #: The utterance's streams on the MFCC clock, per interpolation: the conversion, the face validity of the output
    #: frames and the exported AUs read them, and aligning is a pass over every stream (once is enough).
    _aligned_by: dict[str, AlignedStreams] = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def fps(self) -> float | None:
        """The video's frame rate, or None."""
        return None if self.utterance is None else float(self.utterance.fps)

    def video_frames(self, indices: np.ndarray) -> Iterator[np.ndarray]:
        """The video's frames at ``indices`` (non-decreasing; repeats allowed), decoded one at a time."""
        if self.video is None:
            raise AvlipsError("no face video was given")
        frames = iter_video(self.video)
        current, frame = -1, None
        for want in np.asarray(indices, dtype=np.int64):
            while current < want:
                try:
                    _, frame = next(frames)
                except StopIteration:
                    raise MediaError(f"{self.video}: the video ended before frame {want}") from None
                current += 1
            assert frame is not None
            yield frame

    @property
    def video_times(self) -> np.ndarray | None:
        """``(Tv,)`` video frame times on the MFCC clock, or None."""
        return None if self.utterance is None else np.asarray(self.utterance.video_times, dtype=np.float64)

    @property
    def au(self) -> np.ndarray | None:
        """``(Tv, 4)`` lip AUs per video frame, or None."""
        return None if self.utterance is None else np.asarray(self.utterance.au, dtype=np.float64)

    @property
    def transforms(self) -> np.ndarray | None:
        """``(Tv, 2, 3)`` frame-to-mouth-crop matrices per video frame, or None."""
        if self.utterance is None or self.utterance.mouth_transforms is None:
            return None
        return np.asarray(self.utterance.mouth_transforms, dtype=np.float64)

    @property
    def face_valid(self) -> np.ndarray | None:
        """``(Tv,)`` frames with a face, or None."""
        return None if self.utterance is None else np.asarray(self.utterance.face_valid, dtype=bool)

    @property
    def mfcc_times(self) -> np.ndarray:
        """Times in seconds of the MFCC frames."""
        return frame_times(self.mfcc.shape[0], self.config.frame_rate)

    def au_on_mfcc_clock(self, interpolation: str = "linear") -> np.ndarray | None:
        """The AUs on every MFCC frame (held beyond the video's ends), aligned as training aligns them."""
        aligned = self._aligned(interpolation)
        return None if aligned is None else np.asarray(aligned["au"], dtype=np.float64)

    def au_missing_on_mfcc_clock(self, interpolation: str = "linear") -> np.ndarray | None:
        """``(Ta,)`` bool: MFCC frames without real AUs (a video frame around them has no face, or none is there)."""
        aligned = self._aligned(interpolation)
        return None if aligned is None else ~np.asarray(aligned.face_valid, dtype=bool)

    def _aligned(self, interpolation: str) -> AlignedStreams | None:
        if self.utterance is None:
            return None
        if interpolation not in self._aligned_by:
            from avlips.corpus import aligned_streams

            self._aligned_by[interpolation] = aligned_streams(self.utterance, interpolation=interpolation, trim=False)
        return self._aligned_by[interpolation]


@dataclass
class AnimationResult:
    """What :func:`animate` made.

    Attributes
    ----------
    output
        The file written.
    mode
        The conversion mode used.
    trajectory
        The lips trajectory (and driving AUs) per output frame, as exported.
    lips
        ``(T, K)`` the converted trajectory at the feature rate ``rate``.
    rate
        The feature rate (frames per second).
    target
        What the mouth was rendered into: ``"video"``, ``"avatar"``, ``"model reference face"``,
        ``"default portrait"``, or ``"none"`` for a trajectory export.
    notes
        Messages for the user (e.g. that a default portrait of another person was used).
    timings
        Seconds per stage: ``decode``, ``features``, ``conversion``, ``render``, ``encode`` (or ``export``).
    """

    output: Path
    mode: str
    trajectory: Trajectory
    lips: np.ndarray
    rate: float
    target: str
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.trajectory.times.shape[0])

    @property
    def fps(self) -> float:
        return self.trajectory.fps


# ------------------------------------------------------------------------------------------------------ step 1


def _check_audio(audio: Audio, source: str) -> None:
    if audio.duration < MIN_AUDIO_S:
        raise MediaError(
            f"{source}: the audio lasts {audio.duration:.3f} s, too short to animate (at least {MIN_AUDIO_S} s)"
        )


def prepare_inputs(
    audio: str | os.PathLike[str],
    config: FeatureConfig,
    *,
    video: str | os.PathLike[str] | None = None,
    quiet: bool = True,
    timings: dict[str, float] | None = None,
) -> AnimationInputs:
    """Decode the driving media and compute the features the model's settings ask for, as training did.

    Parameters
    ----------
    audio
        Any file with an audio track (``.wav``, ``.flac``, a video's own track).
    config
        The model's feature settings.
    video
        A face video: its features (lip AUs, mouth transforms) come from ``corpus.extract_recording``, the same
        extraction as training's, with ``audio`` as its sound track.
    quiet
        No progress bars.
    timings
        If given, ``decode`` and ``features`` seconds are added to it.

    Raises
    ------
    MediaError
        Unreadable media, no audio track, audio too short.
    FaceNotFoundError
        No face (or too few frames with one) in the video.
    """
    from avlips.features.audio import mfcc_of_blocks

    t = timings if timings is not None else {}
    t0 = time.perf_counter()
    sources = {"audio": str(audio)}
    # The audio is read a block at a time and never held: what is kept of it is its length and rate, its samples
    # are decoded again only to be muxed into a video (AudioFile).
    stream = iter_audio(audio, sample_rate=config.sample_rate if video is None else None, block_seconds=AUDIO_BLOCK_S)
    if video is None:
        # The samples of read_audio(audio, sample_rate=config.sample_rate), what extraction uses, and their MFCC
        # frames as mfcc() gives them, block by block.
        decode: dict[str, float] = {"decode": 0.0}
        blocks = _timed(stream, decode, "decode")
        first = next(blocks, None)  # opens the file: its declared length sets the size of the MFCC array
        if first is None:  # a few native samples that resample to none
            _check_audio(AudioFile.from_stream(stream), str(audio))
        expected = None if stream.expected_duration is None else int(stream.expected_duration * config.sample_rate)
        feats = mfcc_of_blocks(itertools.chain([] if first is None else [first], blocks), config,
                               expected_samples=expected)  # fmt: skip
        sound = AudioFile.from_stream(stream)
        _check_audio(sound, str(audio))
        total = time.perf_counter() - t0
        t.update(decode=t.get("decode", 0.0) + decode["decode"], features=t.get("features", 0.0) + total
                 - decode["decode"])  # fmt: skip
        return AnimationInputs(audio=sound, mfcc=feats, config=config, sources=sources)

    for _ in stream:  # its length and rate (extraction decodes it again, with the video)
        pass
    sound = AudioFile.from_stream(stream)
    _check_audio(sound, str(audio))

    from avlips.corpus import extract_recording

    sources["video"] = str(video)
    t1 = time.perf_counter()
    same = Path(audio).resolve() == Path(video).resolve()
    stages: dict[str, float] = {}
    utt = extract_recording(video, audio_path=None if same else audio, config=config, timings=stages)
    if utt.mouth_transforms is None:
        raise FaceNotFoundError(f"{video}: no mouth transforms were extracted; the mouth cannot be placed")
    # extract_recording decodes the media again; count that as decoding, the rest as features.
    redecode = stages.get("decode", 0.0)
    t.update(
        decode=t.get("decode", 0.0) + t1 - t0 + redecode,
        features=t.get("features", 0.0) + time.perf_counter() - t1 - redecode,
    )
    return AnimationInputs(
        audio=sound,
        mfcc=np.asarray(utt.mfcc, dtype=np.float64),
        config=config,
        video=Path(video),
        utterance=utt,
        sources=sources,
    )


# ------------------------------------------------------------------------------------------------------ step 2


def _model_config(model: Any) -> FeatureConfig:
    config = getattr(model, "feature_config", None)
    if not isinstance(config, FeatureConfig):
        raise ModelFormatError("the model carries no feature settings; was it written by avlips?")
    return config


def model_eigenlips(model: Any) -> Eigenlips:
    """The model's eigenlips basis (``LipsModel.eigenlips``), checked against its feature settings."""
    config = _model_config(model)
    eig = getattr(model, "eigenlips", None)
    if eig is None or getattr(eig, "components_", None) is None:
        raise ModelFormatError("the model holds no eigenlips basis, so its trajectories cannot be rendered")
    shape = tuple(eig.crop_shape_ or ())
    if shape != (config.mouth_height, config.mouth_width, 3):
        raise ModelFormatError(
            f"the model's eigenlips are of {shape} crops but its feature settings say "
            f"{config.mouth_height}x{config.mouth_width}x3: another feature configuration"
        )
    return cast("Eigenlips", eig)


def check_model(model: Any, mode: Mode) -> None:
    """Raise :class:`ModelFormatError` when the model cannot serve ``mode``."""
    _model_config(model)
    check_model_mode(getattr(getattr(model, "layout", None), "names", ()), mode)


def convert_lips(
    model: LipsModel,
    inputs: AnimationInputs,
    mode: Mode,
    *,
    block_s: float = CONVERT_BLOCK_S,
    context_s: float = CONVERT_CONTEXT_S,
    converter: str | None = None,
    sequence: str = "map",
    gv: bool | str | None = None,
) -> np.ndarray:
    """The lips PCA trajectory ``(T, K)``: :func:`convert_lip_targets` without the lip shape."""
    out = convert_lip_targets(
        model, inputs, mode, block_s=block_s, context_s=context_s, converter=converter, sequence=sequence, gv=gv
    )
    return out["lips"]


def convert_lip_targets(
    model: LipsModel,
    inputs: AnimationInputs,
    mode: Mode,
    *,
    block_s: float = CONVERT_BLOCK_S,
    context_s: float = CONVERT_CONTEXT_S,
    converter: str | None = None,
    sequence: str = "map",
    gv: bool | str | None = None,
    shape: bool = False,
) -> dict[str, np.ndarray]:
    """``{"lips": (T, K)}`` (and with ``shape`` the lip shape's PCA ``"shape": (T, k)``, :mod:`avlips.model.shape`).

    The lips PCA trajectory ``(T, K)`` at the feature rate, from the input streams of ``mode`` (Eq. 4-5).

    The AUs are put on the MFCC clock as training put them (:func:`avlips.corpus.aligned_streams` with the model's
    interpolant, every MFCC frame kept) and converted by :func:`avlips.model.convert.convert_statics`, the one
    conversion: the model layer's one preparation of inputs, then the ``converter`` (the model's default when None):
    the neural converter, or the GMM's MAP mixture sequence (Eq. 4, or ``sequence="soft"``) and MLPG trajectory
    (Eq. 5; ``gv`` a GV correction, :func:`avlips.model.convert.gv_choice`, for either converter). Frame t is at
    ``t / frame_rate`` seconds; frames without AUs (no face, or beyond the video) use speech alone.

    Long inputs are converted in pieces, so memory does not grow with their length: each ``block_s`` seconds are
    converted with ``context_s`` seconds more on each side, which are then dropped. MLPG couples all the frames
    through the dynamic features, but a frame's influence dies away exponentially (the streaming convergence table in
    the README): on 60 s of joined GRID s1 speech, the largest difference from the whole-utterance trajectory, over
    its RMS, was 2e-2 with 1 s of context, 1.5e-7 with 3 s, 3e-10 with the default 5 s (8 mixtures; 0 with 32),
    checked in ``tests/test_memory.py``. An input no longer than ``block_s + 2 context_s`` is converted whole.
    """

    check_model(model, mode)
    if not (block_s > 0 and context_s >= 0):
        raise AvlipsError(
            f"conversion blocks of {block_s} s with {context_s} s of context: need block_s > 0, context_s >= 0"
        )
    # Speech is always given: where the face is lost (no AUs), the converter falls back on it.
    statics: dict[str, np.ndarray] = {"mfcc": inputs.mfcc}
    au_missing = None
    if uses_au(mode):
        aligned = inputs._aligned(model.preparation.interpolation)
        if aligned is None:
            raise AvlipsError(f"mode {mode!r} needs the lip AUs of a face video")
        statics["au"] = np.asarray(aligned["au"], dtype=np.float64)
        au_missing = ~np.asarray(aligned.face_valid, dtype=bool)
    which: str = converter or str(getattr(model, "converter", "gmm"))
    T = inputs.mfcc.shape[0]
    rate = inputs.config.frame_rate
    block, context = max(int(round(block_s * rate)), 1), int(round(context_s * rate))
    if T <= block + 2 * context:
        block = T
    out: dict[str, np.ndarray] = {}
    with one_blas_thread():  # small products: threads only spin on them (avlips.blas)
        for start in range(0, T, block):
            stop = min(start + block, T)
            lo, hi = max(start - context, 0), min(stop + context, T)
            pieces = _convert_piece(model, which, mode, statics, au_missing, lo, hi, sequence, gv, shape)
            for name, piece in pieces.items():
                if piece.ndim != 2 or piece.shape[0] != hi - lo or not np.all(np.isfinite(piece)):
                    raise ModelFormatError(
                        f"the model's conversion gave an unusable {name} trajectory of shape {piece.shape} for "
                        f"{hi - lo} input frames"
                    )
                if name not in out:
                    out[name] = piece if (lo, hi) == (0, T) else np.empty((T, piece.shape[1]), dtype=np.float64)
                if out[name] is not piece:
                    out[name][start:stop] = piece[start - lo : stop - lo]
    return out


def _convert_piece(
    model: LipsModel,
    converter: str,
    mode: Mode,
    statics: dict[str, np.ndarray],
    au_missing: np.ndarray | None,
    lo: int,
    hi: int,
    sequence: str = "map",
    gv: bool | str | None = None,
    shape: bool = False,
) -> dict[str, np.ndarray]:
    """The trajectories of frames ``lo..hi-1`` converted on their own, by the one conversion (as any input)."""
    from avlips.model.convert import convert_targets

    missing = None if au_missing is None else au_missing[lo:hi]
    piece = {name: x[lo:hi] for name, x in statics.items()}
    return convert_targets(
        model, piece, mode, au_missing=missing, converter=converter, sequence=sequence, gv=gv, shape=shape
    )


# ------------------------------------------------------------------------------------------------------ step 3


def load_portrait(path: str | os.PathLike[str]) -> np.ndarray:
    """An RGB ``uint8`` portrait from an image file (or the first frame of a video); MediaError naming the file."""
    from avlips.features.face import MAX_FRAME_SIDE

    p = Path(path)
    why = not_a_file(p)
    if why:
        raise MediaError(f"{p}: {why}")
    if p.suffix.lower() not in IMAGE_EXTENSIONS:  # a video: its first frame, the rest never decoded
        first = next(iter_video(p), None)
        if first is None:
            raise MediaError(f"{p}: the video has no frame to take the portrait from")
        frame = first[1]
    else:
        from PIL import Image, ImageOps, UnidentifiedImageError

        try:
            with Image.open(p) as image:
                # the size is the header's: a small file may declare a huge image (a decompression bomb)
                w, h = image.size
                if w * h > MAX_PORTRAIT_PIXELS or max(w, h) > MAX_FRAME_SIDE:
                    raise MediaError(
                        f"{p}: a portrait of {w}x{h} pixels; at most {MAX_PORTRAIT_PIXELS // 1_000_000} megapixels "
                        f"with sides of at most {MAX_FRAME_SIDE} are taken"
                    )
                image.load()  # a truncated file fails here, not as a half-grey face
                frame = _rgb8(ImageOps.exif_transpose(image), p)
        except Image.DecompressionBombError as exc:  # Pillow's own refusal of a far larger one
            raise MediaError(f"{p}: {exc}") from exc
        except (UnidentifiedImageError, OSError, ValueError) as exc:
            raise MediaError(f"{p}: not an image it can read ({exc})") from exc
    return np.ascontiguousarray(frame, dtype=np.uint8)


def _rgb8(image: Any, path: Path) -> np.ndarray:
    """An 8-bit RGB array of a Pillow image: 16-bit grey scaled to 8 bits (Pillow's ``convert`` clips it to white),
    floating-point images refused (no scale to read them by)."""
    if image.mode == "F":
        raise MediaError(f"{path}: a floating-point image; give an 8- or 16-bit photo")
    if image.mode.startswith("I"):  # 16- or 32-bit integer grey ("I;16", "I"): 16-bit data, as OpenCV reads it
        grey = np.asarray(image, dtype=np.float64)
        scale = 257.0 if grey.max(initial=0.0) > 255.0 else 1.0
        grey8 = np.clip(np.round(grey / scale), 0, 255).astype(np.uint8)
        return np.repeat(grey8[..., None], 3, axis=2)
    return np.asarray(image.convert("RGB"))


#: The most pixels a portrait may have (an 8K photo has 33 million).
MAX_PORTRAIT_PIXELS = 50_000_000


def default_portrait() -> np.ndarray:
    """The built-in portrait: ``skimage.data.astronaut()`` (a real face photo that ships with scikit-image)."""
    from skimage import data

    return np.ascontiguousarray(data.astronaut()[:, :, :3], dtype=np.uint8)


def portrait_transform(portrait: np.ndarray, config: FeatureConfig, *, source: str) -> np.ndarray:
    """The one frame-to-mouth-crop transform of a still portrait (its face tracked once)."""
    from avlips.features.face import track_faces
    from avlips.features.mouth import mouth_transforms

    track = track_faces([portrait], times=np.zeros(1), max_gap=0, source=source)
    if not track.valid.any():
        raise FaceNotFoundError(f"{source}: no face found in the portrait; give a frontal, well-lit face photo")
    return np.asarray(mouth_transforms(track, config)[0], dtype=np.float64)


def _output_times(
    inputs: AnimationInputs, fps: float | None, *, video_frames: bool = True
) -> tuple[np.ndarray, float, np.ndarray | None]:
    """Output frame times (seconds from the start of the audio), the frame rate, and video frame indices.

    A video output shows the face video's frames, so it has those the audio covers; a data output
    (``video_frames=False``) follows the speech, at the video's frame rate by default: beyond the face video its
    frames are converted from speech alone.
    """
    audio_end = inputs.audio.duration
    if inputs.video is None or not video_frames:
        rate = float(fps or inputs.fps or DEFAULT_FPS)
        n = max(int(np.ceil(audio_end * rate - 1e-6)), 1)
        return frame_times(n, rate), rate, None
    vt = inputs.video_times
    video_fps = inputs.fps
    assert vt is not None and video_fps is not None
    if fps is None or abs(fps - video_fps) < 1e-9:
        keep = np.flatnonzero((vt >= -0.5 / video_fps) & (vt < audio_end))
        if keep.size == 0:
            raise MediaError(
                f"{inputs.sources.get('audio')}: the audio ({audio_end:.2f} s) does not overlap the "
                f"video's frames ({vt[0]:.2f} to {vt[-1]:.2f} s)"
            )
        return vt[keep], video_fps, keep
    # Another rate: each output frame shows the video frame on screen at its time.
    start, end = max(float(vt[0]), 0.0), min(float(vt[-1]) + 1.0 / video_fps, audio_end)
    n = int(np.ceil((end - start) * fps - 1e-6))
    if n < 1:
        raise MediaError(f"{inputs.sources.get('audio')}: the audio does not overlap the video's frames")
    times = start + frame_times(n, float(fps))
    idx = np.clip(np.searchsorted(vt, times + 1e-9, side="right") - 1, 0, len(vt) - 1)
    return times, float(fps), idx


def _trajectory(
    inputs: AnimationInputs, lips: np.ndarray, mode: Mode, times: np.ndarray, fps: float, meta: dict[str, Any]
) -> Trajectory:
    rate = inputs.config.frame_rate
    lips_t = resample_trajectory(lips, rate, times)
    au = au_valid = None
    if mode != "speech" and inputs.au is not None and inputs.video is not None:
        assert inputs.video_times is not None
        au = resample_to_times(inputs.au, inputs.video_times, times)
        missing = inputs.au_missing_on_mfcc_clock()  # the conversion's rule: no face there, speech alone drove it
        assert missing is not None
        au_valid = ~missing[np.clip(np.rint(times * rate).astype(np.int64), 0, len(missing) - 1)]
    extra: dict[str, np.ndarray] = {"lips_native": lips, "mfcc_native": inputs.mfcc}
    au_native = inputs.au_on_mfcc_clock() if mode != "speech" else None
    if au_native is not None:
        extra["au_native"] = au_native[: lips.shape[0]]
    if inputs.transforms is not None:
        extra["video_transforms"] = inputs.transforms
    meta = {**meta, "native_rate": rate, "feature_config": inputs.config.to_dict(), "sources": dict(inputs.sources)}
    return Trajectory(
        times=times,
        lips=lips_t,
        fps=fps,
        mode=mode,
        au=au,
        au_names=AU_NAMES,
        au_valid=au_valid,
        meta=meta,
        extra=extra,
    )


def _timed(frames: Iterator[np.ndarray], timings: dict[str, float], key: str) -> Iterator[np.ndarray]:
    """Pass frames through, adding the time spent making them to ``timings[key]``."""
    while True:
        t0 = time.perf_counter()
        try:
            frame = next(frames)
        except StopIteration:
            timings[key] = timings.get(key, 0.0) + time.perf_counter() - t0
            return
        timings[key] = timings.get(key, 0.0) + time.perf_counter() - t0
        yield frame


@dataclass(frozen=True)
class _MuxedAudio:
    """The driving audio from the first output frame (``shift`` samples in) to ``stop``, a block at a time.

    What :func:`avlips.media.write_video` muxes; a long recording is never held whole (an :class:`AudioFile` is
    decoded again block by block). A negative shift pads the start with silence.
    """

    audio: Audio
    shift: int
    stop: int | None

    @property
    def sample_rate(self) -> int:
        return int(self.audio.sample_rate)

    def blocks(self, seconds: float = 10.0) -> Iterator[np.ndarray]:
        if self.shift < 0:
            yield np.zeros(-self.shift, dtype=np.float32)
        pos = 0
        for block in self.audio.blocks(seconds):
            lo = max(self.shift - pos, 0)
            hi = block.size if self.stop is None else min(block.size, self.stop - pos)
            if hi > lo:
                yield np.asarray(block[lo:hi], dtype=np.float32)
            pos += block.size
            if self.stop is not None and pos >= self.stop:
                break


def _muxed_audio(audio: Audio, first_time: float, end_time: float | None = None) -> _MuxedAudio:
    """The driving audio from the first output frame (``first_time`` s after its first sample) to ``end_time``."""
    stop = None if end_time is None else max(int(round(end_time * audio.sample_rate)), 0)
    return _MuxedAudio(audio, int(round(first_time * audio.sample_rate)), stop)


def write_outputs(
    output: str | os.PathLike[str],
    inputs: AnimationInputs,
    lips: np.ndarray,
    mode: Mode,
    *,
    eigenlips: InverseTransformer | None = None,
    avatar: np.ndarray | None = None,
    avatar_transform: np.ndarray | None = None,
    target_name: str = "video",
    fps: float | None = None,
    review: bool = False,
    settings: RenderSettings | None = None,
    quiet: bool = True,
    meta: dict[str, Any] | None = None,
    timings: dict[str, float] | None = None,
    samples: SampleLibrary | None = None,
    crf: int = 18,
    labels: tuple[str, str] | None = None,
    extra: dict[str, np.ndarray] | None = None,
) -> Trajectory:
    """Write the converted trajectory: rendered into a face (``.mp4``) or as a trajectory file (by extension).

    ``extra``: further arrays for the ``.npz`` (e.g. the avatar outputs at the feature rate).

    Parameters
    ----------
    output
        ``.mp4``, or ``.csv`` / ``.tsv`` / ``.json`` / ``.npz`` (:mod:`avlips.export`).
    inputs
        From :func:`prepare_inputs`: the audio (muxed as it is), the video and its mouth transforms.
    lips
        ``(T, K)`` PCA trajectory at ``inputs.config.frame_rate``, frame t at t / rate s after the audio's start.
    mode
        The mode that made it (recorded; AUs are exported unless it is ``speech``).
    eigenlips
        The model's basis, for ``.mp4``.
    avatar, avatar_transform
        Without a video: the still portrait and its frame-to-crop transform.
    fps
        Output frame rate: the video's by default, else :data:`DEFAULT_FPS`.
    review
        ``.mp4`` side by side: original | converted.
    samples
        The model's sample library, for ``settings.renderer == "samples"``.
    crf
        ``.mp4``: H.264 quality (x264's constant rate factor: 0 lossless, 18 visually lossless, 51 worst).
    labels
        With ``review``, the captions of the two panels.

    Returns
    -------
    The trajectory per output frame (what a trajectory file holds).
    """
    t = timings if timings is not None else {}
    out = Path(output)
    is_video = out.suffix.lower() in VIDEO_EXTENSIONS
    if not is_video:
        export_format(out, video=VIDEO_EXTENSIONS)  # refuses unknown extensions before any work
    fps = None if fps is None else check_fps(fps)
    check_output(out, inputs=inputs.sources, error=MediaError)  # never over the media it is made from
    times, rate, idx = _output_times(inputs, fps, video_frames=is_video)
    traj = _trajectory(inputs, lips, mode, times, rate, {**(meta or {}), "target": target_name, "review": review})
    traj.extra.update(extra or {})
    if not is_video:
        t0 = time.perf_counter()
        write_trajectory(out, traj)
        t["export"] = t.get("export", 0.0) + time.perf_counter() - t0
        return traj
    if eigenlips is None:
        raise AvlipsError("rendering a video needs the model's eigenlips basis")
    from avlips.render import RenderTarget, avatar_target, render_frames  # OpenCV and SciPy's ndimage: video only

    if inputs.video is not None and inputs.transforms is not None and idx is not None:
        transforms = inputs.transforms
        valid = inputs.face_valid[idx] if inputs.face_valid is not None else np.ones(len(idx), dtype=bool)
        target = RenderTarget(
            frames=inputs.video_frames(idx), times=times, fps=rate, transforms=transforms[idx], valid=valid
        )
    elif avatar is not None and avatar_transform is not None:
        target = avatar_target(avatar, avatar_transform, duration=inputs.audio.duration, fps=rate)
    else:
        raise AvlipsError("rendering a video needs a face video or a portrait")
    t0 = time.perf_counter()
    render: dict[str, float] = {}
    frames = _timed(
        render_frames(
            eigenlips,
            lips,
            inputs.config.frame_rate,
            target,
            settings=settings,
            review=review,
            quiet=quiet,
            samples=samples,
            labels=labels,
        ),
        render,
        "render",
    )
    # With a video, the sound ends with its last frame shown (an audio track longer than the video is cut).
    end = float(times[-1]) + 1.0 / rate if inputs.video is not None else None
    write_video(out, frames, rate, audio=_muxed_audio(inputs.audio, float(times[0]), end), crf=crf)
    total = time.perf_counter() - t0
    t["render"] = t.get("render", 0.0) + render.get("render", 0.0)
    t["encode"] = t.get("encode", 0.0) + total - render.get("render", 0.0)
    return traj


def length_mismatch_note(
    inputs: AnimationInputs, audio: str | os.PathLike[str], video: str | os.PathLike[str] | np.ndarray | None
) -> str | None:
    """A note where the speech and a separate face video differ in length by more than half a second and a tenth:
    likely two recordings, whose AUs then drive lips they were never spoken with."""
    times, fps = inputs.video_times, inputs.fps
    if times is None or fps is None or not isinstance(video, str | os.PathLike) or str(video) == str(audio):
        return None
    video_s = float(times[-1] - times[0]) + 1.0 / fps
    return length_note(audio, float(inputs.audio.duration), video, video_s, risk=LENGTH_RISK)


#: What pairing two recordings of different lengths does to an animation (:func:`avlips.media.length_note`).
LENGTH_RISK = "the video's AUs drive lips they were never spoken with"


#: Decibels by which a recording's level may differ from the speaker's training recordings before it is noted.
LEVEL_NOTE_DB = 10.0


def level_note(model: Any, mfcc: np.ndarray, audio: str | os.PathLike[str]) -> str | None:
    """A note where the recording is much quieter or louder than the speaker's training recordings, or None.

    The converters hear loudness (MFCC ``c0``): a recording 12 dB down opens the mouth visibly less. The levels
    compared are those of the speech, the median ``c0`` of the frames above the pause level
    (:func:`avlips.pauses.speech_level`: the recording's own split, else the speaker's), against the speaker's the
    model keeps (``model.shape.speech_level``), so a gated silence or a noise floor in the pauses changes nothing;
    ``c0`` is ``sqrt(n_mels)`` times the mean mel level in dB. Nothing is said for a model without the level.
    """
    from avlips.pauses import recording_pause_level, speech_level

    target = getattr(model, "shape", None)
    speaker, pause = getattr(target, "speech_level", None), getattr(target, "pause_level", None)
    if speaker is None or pause is None or not np.size(mfcc):
        return None
    c0 = np.asarray(mfcc, dtype=np.float64)[:, 0]
    own = speech_level([c0], recording_pause_level(c0, pause))
    if own is None:
        return None
    db = (own - speaker) / math.sqrt(model.feature_config.n_mels)
    if abs(db) <= LEVEL_NOTE_DB:
        return None
    return (
        f"{audio} is about {abs(db):.0f} dB {'quieter' if db < 0 else 'louder'} than the speaker's training "
        f"recordings: the converter hears loudness, so the mouth opens {'less' if db < 0 else 'more'} than it "
        "should; bring the recording to the training level"
    )


def output_format(output: str | os.PathLike[str], fmt: str | None) -> str:
    """The output's format (:data:`OUTPUT_FORMATS`): ``fmt``, checked against the output's name, or the one its
    extension names (``.mp4`` a video, ``.glb`` / ``.gltf`` the animated head of ``gltf``, ``.csv`` / ``.tsv`` /
    ``.json`` / ``.npz`` the PCA trajectory). ``-`` is
    standard output, for the text formats; AvlipsError naming the output for a mismatch."""
    name = str(output)
    ext = Path(name).suffix.lower()
    if fmt is None:
        if name == STDOUT:
            text = [f for f in OUTPUT_FORMATS if f not in BINARY_FORMATS]
            raise AvlipsError(f"-o - (standard output) needs --format: one of {', '.join(text)}")
        if ext in VIDEO_EXTENSIONS:
            return "video"
        if ext in FORMAT_EXTENSIONS["gltf"]:  # a head is only ever the glTF format's (it still needs --rig)
            return "gltf"
        export_format(name, video=VIDEO_EXTENSIONS)
        return "pca"
    if fmt not in OUTPUT_FORMATS:
        raise AvlipsError(f"unknown output format {fmt!r}; use one of {', '.join(OUTPUT_FORMATS)}")
    allowed = FORMAT_EXTENSIONS[fmt]
    if name == STDOUT:
        if fmt in BINARY_FORMATS:
            raise AvlipsError(f"--format {fmt} cannot go to standard output; name a {' or '.join(allowed)} file")
        return fmt
    if ext not in allowed:
        raise AvlipsError(f"{name}: --format {fmt} writes {' or '.join(allowed)} files, not {ext or 'no extension'!r}")
    return fmt


def _write_data(
    output: str | os.PathLike[str],
    fmt: str,
    inputs: AnimationInputs,
    converted: dict[str, np.ndarray],
    mode: Mode,
    lip_shape: Any,
    *,
    fps: float | None,
    meta: dict[str, Any],
    audio: str | os.PathLike[str],
    extended_shapes: str | None,
    timings: dict[str, float],
    rig: str | os.PathLike[str] | None = None,
    notes: list[str] | None = None,
) -> Trajectory:
    """Write a data format (an avatar format, or the PCA trajectory to standard output); the trajectory made."""
    from avlips.avatar import avatar_track, export_avatar, format_track
    from avlips.export import write_trajectory_stdout

    t0 = time.perf_counter()
    times, rate, _ = _output_times(inputs, fps, video_frames=False)
    traj = _trajectory(inputs, converted["lips"], mode, times, rate, meta)
    if fmt == "pca":  # (only standard output comes here)
        write_trajectory_stdout(traj)
    else:
        rate_in, duration = inputs.config.frame_rate, inputs.audio.duration
        track = avatar_track(lip_shape, converted["shape"], rate_in, times, mfcc=inputs.mfcc)
        traj.extra["au_predicted"] = track.aus
        if fmt in RHUBARB_FORMATS:  # the cues at their own rate (the track's AUs stay the output frames')
            track = format_track(
                lip_shape, converted["shape"], rate_in, times, fmt, duration=duration, mfcc=inputs.mfcc
            )
        export_avatar(
            output, fmt, track, fps=rate, sound_file=str(audio), duration=duration, extended_shapes=extended_shapes,
            meta={**meta, "sources": dict(inputs.sources)}, rig=rig, notes=notes,
        )  # fmt: skip
    timings["export"] = timings.get("export", 0.0) + time.perf_counter() - t0
    return traj


# ------------------------------------------------------------------------------------------------------ all


def load_model(path: str | os.PathLike[str], *, samples: bool = True) -> Any:
    """``LipsModel.load(path, samples=samples)`` (ModelFormatError for anything that is not an avlips model)."""
    from avlips.model.io import LipsModel

    return LipsModel.load(path, samples=samples)


#: RMS grey levels of a video's mouth crops left unexplained by the model's eigenlips above which the face is taken
#: for another speaker's. Measured with a 20-clip GRID s1 model: unseen s1 clips 3-5, five other GRID speakers 10-14.
OTHER_SPEAKER_RESIDUAL = 8.0
#: The renderer of a model with a sample library, unless asked otherwise (README, "Renderers": the measurements).
DEFAULT_RENDERER = "samples"


def eigenlips_residual(eigenlips: Eigenlips, mouth: np.ndarray, valid: np.ndarray | None = None) -> float:
    """RMS difference (grey levels) between mouth crops and their projection on the eigenlips basis.

    Small for the speaker the basis was fitted on (the PCA of Fig. 2 explains their mouths), large for another face:
    the rendered mouth is then the model's speaker's, not this person's.
    """
    crops = mouth if valid is None else mouth[np.asarray(valid, bool)]
    if len(crops) == 0:
        return float("nan")
    rebuilt = eigenlips.inverse_transform(eigenlips.transform(crops)).astype(np.float64)
    return float(np.sqrt(np.mean((crops.astype(np.float64) - rebuilt) ** 2)))


def other_speaker_note(
    eigenlips: Eigenlips,
    mouth: np.ndarray,
    valid: np.ndarray | None,
    source: str,
    what: str = "video",
    *,
    rendered: bool = True,
) -> str | None:
    """The note that a face is not the model's speaker's (:func:`eigenlips_residual` above the threshold), or None.

    ``rendered``: the output is a video (the lips' colour will not match); else a data output (its mouth moves as
    the model speaker's does)."""
    residual = eigenlips_residual(eigenlips, mouth, valid)
    if not residual > OTHER_SPEAKER_RESIDUAL:
        return None
    what_follows = (
        "the rendered lips are the model speaker's, so colour and shape will not match this face"
        if rendered
        else "the animation follows how the model's speaker moves, not this face"
    )
    return (
        f"{source}: the mouth in this {what} is unlike the model's speaker's (eigenlips residual "
        f"{residual:.1f} grey levels); {what_follows}: the model is speaker dependent"
    )


def resolve_renderer(model: Any, renderer: str | None) -> str:
    """The renderer to use: ``renderer`` if given (checked against the model), else :data:`DEFAULT_RENDERER` when the
    model holds a sample library and ``"pca"`` when it does not."""
    has_samples = getattr(model, "samples", None) is not None
    if renderer is None:
        return DEFAULT_RENDERER if has_samples else "pca"
    if renderer not in RENDERERS:
        raise AvlipsError(f"unknown renderer {renderer!r}; use one of {', '.join(RENDERERS)}")
    if renderer == "samples" and not has_samples:
        raise ModelFormatError(
            "the model holds no sample library (it was trained before avlips kept one, or without it): use "
            "--renderer pca, or train the model again"
        )
    return renderer


#: The samples renderer's selection gain (``SelectionSettings.gain``) by mode: the mouths selected along a converted
#: trajectory open less than the speaker's (from speech alone the trajectory itself moves less than the truth, and
#: nearest samples of a finite library pull towards its dense middle in every mode). Chosen on 8 s1 clips a model
#: trained on the other 352 never saw (neither in training nor in its library), as the smallest gain at which the
#: jaw-lowerer AU re-measured on the rendered video spreads at least 0.91 of the original's (the re-tracking's own
#: ceiling: 0.90-0.93 for the untouched video): speech 0.90 at 1.4, 0.94 at 1.6, 0.97 at 1.8; speech+au 0.85 at 1,
#: 0.90 at 1.2, 0.91 at 1.4; mouth SSIM within 0.005 throughout (``benchmarks/render_tuning.py``; README,
#: "Renderers"). AU mode: not measured, 1.
SELECTION_GAIN: dict[str, float] = {"speech": 1.6, "speech+au": 1.4}
#: The samples renderer's unsharp mask by mode where it differs from :data:`avlips.render.SAMPLES_SHARPEN` (0.6):
#: mouths selected from speech alone change sample more often, and each cross-fade and resampling softens them.
#: Chosen on the same 8 unseen clips, at the gains above, as the smallest amount whose re-extracted mouth is at least
#: 0.97 as sharp as the original's (0.95, the goal, plus the 0.02 by which the mean moves between sets of clips):
#: speech 0.963 at 0.6, 0.979 at 0.8, 0.994 at 1.0; speech+au 0.972 at 0.6; mouth SSIM within 0.004 throughout.
SELECTION_SHARPEN: dict[str, float] = {"speech": 0.8}


def render_settings(settings: RenderSettings | None, renderer: str, mode: str) -> RenderSettings:
    """The rendering settings of :func:`animate`: ``settings`` (default :class:`RenderSettings`) with ``renderer``,
    and, for the samples renderer without settings of one's own, the mode's :data:`SELECTION_GAIN` and
    :data:`SELECTION_SHARPEN`."""
    from avlips.render import RenderSettings

    chosen = dataclasses.replace(settings or RenderSettings(), renderer=cast("Any", renderer))
    if settings is None and renderer == "samples":
        if mode in SELECTION_GAIN:
            selection = dataclasses.replace(chosen.selection, gain=SELECTION_GAIN[mode])
            chosen = dataclasses.replace(chosen, selection=selection)
        if mode in SELECTION_SHARPEN:
            chosen = dataclasses.replace(chosen, sharpen=SELECTION_SHARPEN[mode])
    return chosen


def check_output_folder(output: str | os.PathLike[str]) -> None:
    """Refuse an output whose folder cannot be made or written, before any of the (slow) work is done.

    A missing folder is made, as :func:`avlips.fileio.atomic_path` would; nothing else is written.

    Raises
    ------
    MediaError
        The folder (or a parent) is a file, cannot be created, or is not writable; the message names the output.
    """
    folder = Path(output).parent
    writable_folder(folder, name=output, what=f"its folder {str(folder)!r}", error=MediaError)


def animate(
    model: Any,
    *,
    audio: str | os.PathLike[str],
    output: str | os.PathLike[str],
    video: str | os.PathLike[str] | None = None,
    avatar: str | os.PathLike[str] | np.ndarray | None = None,
    mode: str | None = None,
    fps: float | None = None,
    review: bool = False,
    settings: RenderSettings | None = None,
    quiet: bool = True,
    converter: str | None = None,
    sequence: str = "map",
    gv: bool | str | None = None,
    renderer: str | None = None,
    crf: int | None = None,
    format: str | None = None,
    extended_shapes: str | None = None,
    rig: str | os.PathLike[str] | None = None,
) -> AnimationResult:
    """Animate lips from speech (and the lip AUs of a face video): the conversion stage of the paper's Fig. 2.

    Parameters
    ----------
    model
        A trained ``LipsModel`` or the path of its file.
    audio
        The driving speech: any file with an audio track (a video's own track too).
    output
        ``.mp4`` (rendered video with the audio muxed in), ``.csv``, ``.tsv``, ``.json`` (trajectory per frame:
        time, PCA coefficients, driving AUs) or ``.npz`` (everything).
    video
        The speaker's face video: its AUs drive ``au`` / ``speech+au`` modes and its frames are the target.
    avatar
        Without a video, the still portrait to animate (a file or an RGB array); default: the model's reference face
        of its speaker, else ``skimage.data.astronaut()`` (see the module docstring).
    mode
        ``speech``, ``au`` or ``speech+au``; default ``speech+au`` with a video, ``speech`` without.
    fps
        Output frame rate; default the video's, else 25.
    review
        ``.mp4`` side by side: original | converted.
    settings
        Rendering settings.
    quiet
        No progress bars.
    converter
        ``"neural"`` or ``"gmm"`` (the paper's); default: the model's (``LipsModel.converter``).
    sequence
        The GMM's mixture sequence: ``"map"`` (Eq. 4, the paper's) or ``"soft"`` (posterior-weighted, Toda et al.
        2007); not for the neural converter.
    gv
        The global-variance correction, either converter: ``"off"`` (or False), ``"postfilter"`` (or True: scaled
        to the model's training GV) or ``"mlpg"`` (Toda & Tokuda's GV-based MLPG, :mod:`avlips.model.gv`); None:
        the model's default (``LipsModel.gv_default``, chosen by ``avlips train --gv``).
    renderer
        ``.mp4``: ``"samples"`` (real training mouth crops selected along the trajectory, :mod:`avlips.selection`;
        needs the model's sample library) or ``"pca"`` (the eigenlips reconstruction); default
        :func:`resolve_renderer`'s: :data:`DEFAULT_RENDERER` when the model holds a library. Overrides
        ``settings.renderer``.
    crf
        ``.mp4``: H.264 quality, 0 to 51 (x264's constant rate factor; 18 is visually lossless, lower is larger);
        default :data:`DEFAULT_CRF`. Refused with a data output, as the other video options are.

    Returns
    -------
    AnimationResult

    Raises
    ------
    MediaError, FaceNotFoundError, ModelFormatError, AvlipsError
        Unreadable or too short media, no face, a model that does not fit the inputs or the mode, a bad output name.
    """
    timings: dict[str, float] = {}
    out = Path(output)
    to_stdout = str(output) == STDOUT
    fmt = output_format(output, format)
    is_video = not to_stdout and out.suffix.lower() in VIDEO_EXTENSIONS
    fps = None if fps is None else check_fps(fps)
    if extended_shapes is not None:
        from avlips.formats import check_extended_shapes

        check_extended_shapes(extended_shapes)
    # Before any work: an output it cannot write, or one that is an input (it would destroy the model or the media).
    check_format_options(fmt, rig, extended_shapes)
    if not is_video:  # the options of a rendering, which a data output would ignore
        given = [flag for flag, value in (("--avatar", avatar), ("--side-by-side", review or None),
                                          ("--renderer", renderer), ("--crf", crf)) if value is not None]  # fmt: skip
        if given:
            raise OptionsError(f"{', '.join(given)}: the options of a video output (.mp4); {output} is data ({fmt})")
    if not to_stdout:
        sources = {"model": model, "audio": audio, "video": video, "avatar": avatar, "rig": rig}
        check_output(out, error=MediaError, inputs=sources)
    model_path = None
    if isinstance(model, str | os.PathLike):
        model_path = str(model)
        # the sample library (most of the file) only renders video; it is left unread for data outputs
        model = load_model(model, samples=is_video)
    resolved = resolve_mode(mode, has_video=video is not None)
    if video is not None and resolved == "speech" and not is_video:
        # a data output from speech alone: the video sets only its frame rate, and its face is never needed
        fps = fps if fps is not None else video_rate(video)
        video = None
    if video is not None and avatar is not None:
        raise AvlipsError("give either --video (a face video as the target) or --avatar (a portrait), not both")
    from avlips.model.convert import check_gv, gv_choice, neural_converter

    config = _model_config(model)
    check_model(model, resolved)
    if converter is not None and converter not in ("gmm", "neural"):
        raise AvlipsError(f"unknown converter {converter!r}; use gmm or neural")
    if converter == "neural":
        neural_converter(model)
    if sequence != "map" and (converter or getattr(model, "converter", "gmm")) != "gmm":
        raise AvlipsError("--sequence chooses the GMM's mixture sequence: add --converter gmm")

    check_gv(model, gv, model_path, converters=(converter,))  # a choice the model cannot serve: before any work
    # an .npz keeps everything: the avatar outputs too, where the model has the lip shape
    npz_avatar = fmt == "pca" and out.suffix.lower() == ".npz" and getattr(model, "shape", None) is not None
    lip_shape = shape_target(model) if fmt in AVATAR_FORMATS or npz_avatar else None  # refused before any work
    eigenlips = model_eigenlips(model)
    chosen = None
    if is_video:
        chosen = resolve_renderer(model, renderer)
    elif renderer is not None and renderer not in RENDERERS:
        raise AvlipsError(f"unknown renderer {renderer!r}; use one of {', '.join(RENDERERS)}")
    crf = DEFAULT_CRF if crf is None else crf
    if not (isinstance(crf, int) and 0 <= crf <= 51):
        raise AvlipsError(f"crf must be an integer from 0 to 51, got {crf!r}")
    if chosen is not None:  # a video (the rendering modules are not imported for data outputs)
        settings = render_settings(settings, chosen, resolved)
    inputs = prepare_inputs(audio, config, video=video, quiet=quiet, timings=timings)
    t0 = time.perf_counter()
    with naming_model(model_path):
        converted = convert_lip_targets(
            model, inputs, resolved, converter=converter, sequence=sequence, gv=gv, shape=lip_shape is not None
        )
    lips = converted["lips"]
    timings["conversion"] = time.perf_counter() - t0
    notes: list[str] = []
    note = low_rate_note(audio, inputs.audio.sample_rate, config.sample_rate)
    if note:
        notes.append(note)
    note = length_mismatch_note(inputs, audio, video)
    if note:
        notes.append(note)
    note = level_note(model, inputs.mfcc, audio)
    if note:
        notes.append(note)
    if lip_shape is not None and fmt != "pca" and gv_choice(model, gv) is not None:
        # the avatar outputs come from the lip shape, which the GV (a statistic of the eigenlips) does not correct
        notes.append("--gv corrects the eigenlips trajectory (video, pca); the avatar formats come from the lip shape "
                     "as generated")  # fmt: skip
    portrait = None
    portrait_m = None
    target_name = "video" if video is not None and is_video else "none"  # (a data output is not rendered)
    if inputs.utterance is not None:
        note = other_speaker_note(eigenlips, inputs.utterance.mouth, inputs.utterance.face_valid, str(video),
                                  rendered=is_video)  # fmt: skip
        if note:
            notes.append(note)
    if video is None and is_video:
        t0 = time.perf_counter()
        if isinstance(avatar, np.ndarray):
            portrait, source, target_name = np.ascontiguousarray(avatar, dtype=np.uint8), "the portrait", "avatar"
        elif avatar is not None:
            portrait, source, target_name = load_portrait(avatar), str(avatar), "avatar"
        elif getattr(model, "reference_face", None) is not None:
            portrait, source, target_name = (
                np.asarray(model.reference_face, np.uint8),
                "the model's face",
                "model reference face",
            )
        else:
            portrait, source, target_name = default_portrait(), "the default portrait", "default portrait"
            notes.append(
                "the model keeps no face of its speaker, so the mouth was rendered into the built-in portrait "
                "(skimage's astronaut, another person); pass --avatar PORTRAIT for the speaker's own face"
            )
        portrait_m = portrait_transform(portrait, config, source=source)
        if target_name == "avatar":  # the same check as a face video's, on the portrait's one mouth
            from avlips.features.mouth import crop_mouths

            crop = crop_mouths(portrait[None], portrait_m[None], config)
            note = other_speaker_note(eigenlips, crop, None, source, "portrait")
            if note:
                notes.append(note)
        timings["features"] = timings.get("features", 0.0) + time.perf_counter() - t0
    meta = {"model": model_path or "", "mode": resolved, "converter": converter or getattr(model, "converter", "gmm")}
    if is_video:  # (a data output is not rendered)
        meta["renderer"] = chosen
    labels = ("original" if video is not None else "portrait", f"avlips: {resolved}, {meta['converter']}, {chosen}")
    if fmt in AVATAR_FORMATS or to_stdout:
        traj = _write_data(
            output, fmt, inputs, converted, resolved, lip_shape, fps=fps, meta=meta, audio=audio,
            extended_shapes=extended_shapes, timings=timings, rig=rig, notes=notes,
        )  # fmt: skip
    else:
        extra = None
        if npz_avatar:
            from avlips.avatar import frame_fields

            assert lip_shape is not None
            extra = {f"{k}_native": v for k, v in frame_fields(lip_shape, converted["shape"]).items()}
            extra["shape_native"] = converted["shape"]
        with naming_model(model_path):  # the renderer reads the model's sample library: a damaged one is named
            traj = write_outputs(
                out,
                inputs,
                lips,
                resolved,
                eigenlips=eigenlips,
                avatar=portrait,
                avatar_transform=portrait_m,
                target_name=target_name,
                fps=fps,
                review=review,
                settings=settings,
                quiet=quiet,
                meta=meta,
                timings=timings,
                samples=getattr(model, "samples", None),
                crf=crf,
                labels=labels,
                extra=extra,
            )
    return AnimationResult(
        output=out,
        mode=resolved,
        trajectory=traj,
        lips=lips,
        rate=config.frame_rate,
        target=target_name,
        notes=notes,
        timings=timings,
    )


__all__ = [
    "AnimationInputs",
    "AnimationResult",
    "animate",
    "check_model",
    "check_output_folder",
    "eigenlips_residual",
    "model_eigenlips",
    "convert_lips",
    "default_portrait",
    "load_portrait",
    "other_speaker_note",
    "prepare_inputs",
    "resolve_mode",
    "render_settings",
    "resolve_renderer",
    "write_outputs",
]
