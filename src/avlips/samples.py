"""The sample library: real mouth crops of the training speaker, for rendering by trajectory-guided sample selection.

The PCA renderer draws the mouth as the reconstruction of 20 eigenlips, which smears the teeth and softens the lip
edges. Sample selection (Wang, Qian, Soong et al., Interspeech 2010) instead shows real mouth images from the
training recordings, chosen along the converted PCA trajectory (:mod:`avlips.selection`). This module keeps those
images: the aligned mouth crops of the training utterances (``UtteranceFeatures.mouth``, the canonical crop of
``features.mouth``), each with its eigenlips coefficients (the selection's target space) and its place in its
recording (recording index and video frame, so selection can favour consecutive frames of one recording).

Storage
    Each crop is JPEG-encoded (quality 90, no chroma subsampling: 44 dB PSNR against the crop, its mean gradient
    within 1 % of the crop's; the 20 eigenlips reconstruct a held-out crop at about 36 dB), about 1.7 KB for an
    80x48 crop with its coefficients and place, against 11.5 KB raw. The encoded bytes are one ``uint8`` array with
    the offsets of each image beside it: plain arrays, no pickles, decoded only for the frames rendered. The 340
    training utterances of GRID s1 (25,461 crops) take 44 MB; 20 minutes of 25 fps video (30,000 crops) would take
    about 52 MB. A size-bounded
    library (``max_frames``) keeps whole one-second segments of recordings, chosen greedily to cover the PCA space
    (farthest-point: each new segment holds the frame worst served so far), so consecutive frames stay together.

HD recordings
    When every training utterance holds render crops (``UtteranceFeatures.render_mouth``: the mouth cut at ``k``
    times the 80x48 crop from 720p/1080p video, already JPEG in the feature file), the library holds those instead,
    their bytes kept as they are (``scale`` ``k``, ``crop_shape`` ``k`` times the feature crop); the coefficients
    stay those of the 80x48 crops. Mixed scales give the smallest common one (larger crops reduced by area), or the
    80x48 crops when a recording has none, with a note. A 160x96 crop takes about 3.3-3.8 KB (twice an 80x48 one),
    so by default such a library is bounded by bytes, :data:`DEFAULT_MAX_BYTES` (62 MB, what the default 80x48
    library takes), as well as by frames.

In the model file
    The arrays go under the ``samples_`` prefix (:func:`samples_to_arrays`, :func:`samples_from_arrays`) with a small
    metadata entry; loading checks every array (dtype, shape, bounds, finiteness, JPEG markers) before use, and an
    image that does not decode to the crop's shape raises :class:`~avlips.errors.ModelFormatError` when it is drawn.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from avlips.errors import InputShapeError, ModelFormatError, TrainingError
from avlips.features.config import MAX_MOUTH_SCALE

if TYPE_CHECKING:
    from avlips.corpus import UtteranceFeatures
    from avlips.features.eigenlips import Eigenlips

#: Prefix of the library's arrays in a model file.
ARRAY_PREFIX = "samples_"
#: The library's arrays (without the prefix).
ARRAY_KEYS = ("images", "offsets", "coefs", "recording", "frame")
#: JPEG quality of the stored crops (see the module docstring for what it keeps).
DEFAULT_QUALITY = 90
#: Frames of one segment of a size-bounded library (one second of 25 fps video).
SEGMENT_FRAMES = 25
#: Frames of the PCA space a size-bounded library is chosen to cover (a random draw of the training frames).
COVERAGE_POINTS = 4000
#: The most crops a library may hold (about 27 hours of 25 fps video; the model file's size bound comes first).
MAX_FRAMES = 2_500_000
#: Crops a library keeps unless told otherwise: 24 minutes of 25 fps video, about 62 MB (beyond: a covering subset),
#: so a model of a long corpus stays well inside the model file's bound (``model.io.MAX_MODEL_BYTES``).
DEFAULT_MAX_FRAMES = 36_000
_JPEG_START = (0xFF, 0xD8)
#: Bytes a library may take by default when its crops are render crops (larger than 80x48): the size of the default
#: 80x48 library (:data:`DEFAULT_MAX_FRAMES` at about 1.7 KB), so a model of HD video is no larger than one of GRID.
DEFAULT_MAX_BYTES = 62_000_000
#: The most JPEG bytes one stored crop may declare per pixel value (a JPEG at quality 100 of noise takes about 1.2).
MAX_JPEG_BYTES_PER_VALUE = 2.0
#: ... plus this much for the JPEG headers.
JPEG_OVERHEAD = 4096


def jpeg_bytes_bound(n: int, shape: tuple[int, int]) -> int:
    """The most bytes ``n`` stored JPEG crops of ``shape`` (h, w) may take: a bound checked before anything is read."""
    return int(n) * (int(MAX_JPEG_BYTES_PER_VALUE * shape[0] * shape[1] * 3) + JPEG_OVERHEAD)


def check_jpeg_arrays(
    images: Any, offsets: Any, n: int, *, source: str, what: str, error: type[Exception] = ModelFormatError
) -> None:
    """JPEG files stored one after another: ``images`` uint8 (B,), ``offsets`` int64 (n + 1,) cutting it into ``n``
    files that each start with the JPEG marker; ``error`` naming ``source`` and ``what`` otherwise."""
    for key, a, dtype in (("images", images, np.uint8), ("offsets", offsets, np.int64)):
        if not isinstance(a, np.ndarray) or a.dtype != dtype or a.ndim != 1:
            got = f"{a.dtype} {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
            raise error(f"{source}: {what} {key!r} must be a 1-D {np.dtype(dtype)} array, got {got}")
    if offsets.shape != (n + 1,):
        raise error(f"{source}: {what} offsets hold {offsets.shape[0] - 1} images, expected {n}")
    if offsets[0] != 0 or offsets[-1] != images.shape[0] or np.any(np.diff(offsets) < 2):
        raise error(f"{source}: {what} image offsets do not cut the image bytes into images")
    starts = offsets[:-1]
    if not (np.all(images[starts] == _JPEG_START[0]) and np.all(images[starts + 1] == _JPEG_START[1])):
        raise error(f"{source}: a {what} image is not a JPEG file (damaged file?)")


def decode_jpeg(data: np.ndarray, shape: tuple[int, int]) -> np.ndarray | None:
    """One stored JPEG as a ``uint8 (h, w, 3)`` RGB image, or None when it does not decode to ``shape``: its header
    is read first, so that a crafted file's few kilobytes declaring a huge image are never decoded."""
    import cv2  # (imported where images are coded: a model loads without OpenCV)

    from avlips.jpeg import jpeg_header_size

    try:
        if jpeg_header_size(np.ascontiguousarray(data, dtype=np.uint8).tobytes()) != (shape[1], shape[0]):
            return None
    except ValueError:
        return None
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if bgr is None or bgr.shape != (shape[0], shape[1], 3):
        return None
    return np.ascontiguousarray(bgr[:, :, ::-1])


@dataclass(frozen=True, eq=False)
class JpegCrops:
    """The render crops of one recording (``UtteranceFeatures.render_mouth``): ``scale`` times the 80x48 crop, JPEG.

    Attributes
    ----------
    images
        ``uint8 (B,)``: the JPEG files of every video frame's crop, one after another (the library's codec:
        :data:`DEFAULT_QUALITY`, no chroma subsampling, so a library built from them keeps these bytes as they are).
    offsets
        ``int64 (T + 1,)``: frame ``t`` is ``images[offsets[t]:offsets[t + 1]]``.
    shape
        ``(height, width)`` of the crops: ``scale`` times the feature configuration's.
    scale
        The crop's scale ``k`` (2 to ``features.config.MAX_MOUTH_SCALE``).
    quality
        The JPEG quality they were stored with.
    """

    images: np.ndarray
    offsets: np.ndarray
    shape: tuple[int, int]
    scale: int
    quality: int = DEFAULT_QUALITY

    def __len__(self) -> int:
        return int(self.offsets.shape[0]) - 1

    @classmethod
    def encode(cls, crops: np.ndarray, scale: int, quality: int = DEFAULT_QUALITY) -> JpegCrops:
        """Crops ``uint8 (T, h, w, 3)`` RGB as JPEG files."""
        crops = np.asarray(crops)
        if crops.ndim != 4 or crops.shape[3] != 3 or crops.dtype != np.uint8:
            raise InputShapeError(f"render crops must be uint8 (T, h, w, 3), got {crops.dtype} {crops.shape}")
        encoded = [encode_crop(c, quality) for c in crops]
        offsets = np.zeros(len(encoded) + 1, dtype=np.int64)
        offsets[1:] = np.cumsum([len(e) for e in encoded])
        images = np.concatenate(encoded) if encoded else np.zeros(0, dtype=np.uint8)
        return cls(images, offsets, (int(crops.shape[1]), int(crops.shape[2])), int(scale), int(quality))

    def data(self, index: int) -> np.ndarray:
        """The JPEG bytes of frame ``index``."""
        return self.images[int(self.offsets[index]) : int(self.offsets[index + 1])]

    def decode(self, index: int, *, source: str = "render crops") -> np.ndarray:
        """Frame ``index`` as a ``uint8 (h, w, 3)`` RGB crop; :class:`~avlips.errors.FeatureError` if it is damaged."""
        from avlips.errors import FeatureError

        i = int(index)
        if not 0 <= i < len(self):
            raise InputShapeError(f"frame {i} is not among {len(self)} render crops")
        image = decode_jpeg(self.data(i), self.shape)
        if image is None:
            h, w = self.shape
            raise FeatureError(f"{source}: render crop {i} is not a {w}x{h} JPEG image (damaged file?)")
        return image

    def decode_all(self, *, source: str = "render crops") -> np.ndarray:
        """Every crop, ``uint8 (T, h, w, 3)``."""
        return (
            np.stack([self.decode(i, source=source) for i in range(len(self))])
            if len(self)
            else np.zeros((0, *self.shape, 3), dtype=np.uint8)
        )

    def validate(self, source: str, *, n_frames: int, base_shape: tuple[int, int]) -> None:
        """The arrays (:func:`check_jpeg_arrays`), ``n_frames`` images of ``scale`` x ``base_shape``, a bounded size;
        :class:`~avlips.errors.FeatureError` naming ``source``."""
        from avlips.errors import FeatureError

        if not (isinstance(self.scale, int) and 2 <= self.scale <= MAX_MOUTH_SCALE):
            raise FeatureError(f"{source}: render crop scale must be 2 to {MAX_MOUTH_SCALE}, got {self.scale!r}")
        want = (self.scale * base_shape[0], self.scale * base_shape[1])
        if tuple(self.shape) != want:
            raise FeatureError(
                f"{source}: render crops are {self.shape[1]}x{self.shape[0]}, scale {self.scale} of the "
                f"{base_shape[1]}x{base_shape[0]} crop makes {want[1]}x{want[0]}"
            )
        if not 1 <= self.quality <= 100:
            raise FeatureError(f"{source}: bad render crop JPEG quality {self.quality!r}")
        check_jpeg_arrays(self.images, self.offsets, n_frames, source=source, what="render crop", error=FeatureError)
        if self.images.shape[0] > jpeg_bytes_bound(n_frames, want):
            raise FeatureError(f"{source}: render crops take {self.images.shape[0]} bytes, more than {want} JPEGs can")


@dataclass
class SampleLibrary:
    """Encoded training mouth crops with their eigenlips coefficients and places in their recordings.

    Samples are sorted by recording, then by video frame, so the frame after sample ``i`` in its recording, when
    kept, is sample ``i + 1`` (:meth:`neighbour`).

    Attributes
    ----------
    images
        ``uint8 (B,)``: the JPEG files of every crop, one after another.
    offsets
        ``int64 (N + 1,)``: sample ``i`` is ``images[offsets[i]:offsets[i + 1]]``.
    coefs
        ``float32 (N, K)``: each crop's eigenlips coefficients (the model's basis).
    recording
        ``int32 (N,)``: index of the sample's recording (into :attr:`ids`), non-decreasing.
    frame
        ``int32 (N,)``: the sample's video frame in its recording, increasing within a recording.
    crop_shape
        ``(height, width)`` of the crops.
    fps
        Frame rate of the recordings (consecutive samples are ``1 / fps`` s apart).
    ids
        The recordings' ids.
    quality
        JPEG quality the crops were stored with.
    scale
        The crops' scale ``k``: ``crop_shape`` is ``k`` times the feature crop (80x48) whose transforms place them
        (1: the feature crops themselves; ``k`` > 1: the render crops of HD recordings, ``features.mouth``).
    """

    images: np.ndarray
    offsets: np.ndarray
    coefs: np.ndarray
    recording: np.ndarray
    frame: np.ndarray
    crop_shape: tuple[int, int]
    fps: float
    ids: list[str] = field(default_factory=list)
    quality: int = DEFAULT_QUALITY
    scale: int = 1

    def __len__(self) -> int:
        return int(self.coefs.shape[0])

    @property
    def base_shape(self) -> tuple[int, int]:
        """``(height, width)`` of the feature crop the samples' scale is relative to."""
        return self.crop_shape[0] // self.scale, self.crop_shape[1] // self.scale

    @property
    def nbytes(self) -> int:
        """Bytes the library's arrays take (what it adds to a model file)."""
        return int(sum(np.asarray(getattr(self, k)).nbytes for k in ARRAY_KEYS))

    @property
    def n_components(self) -> int:
        return int(self.coefs.shape[1])

    def neighbour(self, index: np.ndarray, step: int = 1) -> np.ndarray:
        """The sample ``step`` frames after (before, if negative) each ``index`` in its recording, or -1 if not kept."""
        idx = np.asarray(index, dtype=np.int64)
        j = idx + step
        inside = (idx >= 0) & (j >= 0) & (j < len(self))
        jc = np.clip(j, 0, max(len(self) - 1, 0))
        ic = np.clip(idx, 0, max(len(self) - 1, 0))
        ok = inside & (self.recording[jc] == self.recording[ic]) & (self.frame[jc] == self.frame[ic] + step)
        return np.where(ok, j, -1)

    def decode(self, index: int, *, source: str = "sample library") -> np.ndarray:
        """Sample ``index`` as a ``uint8 (h, w, 3)`` RGB crop; :class:`ModelFormatError` if it does not decode."""
        i = int(index)
        if not 0 <= i < len(self):
            raise InputShapeError(f"sample {i} is not in a library of {len(self)}")
        image = decode_jpeg(self.images[int(self.offsets[i]) : int(self.offsets[i + 1])], self.crop_shape)
        if image is None:
            h, w = self.crop_shape
            raise ModelFormatError(f"{source}: sample {i} is not a {w}x{h} JPEG image (damaged file?)")
        return image

    def validate(self, source: str = "sample library", *, n_components: int | None = None) -> None:
        """Check every array's dtype, shape and bounds; raise :class:`ModelFormatError` naming ``source`` if not."""
        for key, dtype, ndim in (
            ("images", np.uint8, 1),
            ("offsets", np.int64, 1),
            ("coefs", np.float32, 2),
            ("recording", np.int32, 1),
            ("frame", np.int32, 1),
        ):
            a = getattr(self, key)
            if not isinstance(a, np.ndarray) or a.dtype != dtype or a.ndim != ndim:
                got = f"{a.dtype} {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
                want = f"a {ndim}-D {np.dtype(dtype)} array"
                raise ModelFormatError(f"{source}: samples {key!r} must be {want}, got {got}")
        n = len(self)
        if not 1 <= n <= MAX_FRAMES:
            raise ModelFormatError(f"{source}: a sample library holds 1 to {MAX_FRAMES} samples, this one {n}")
        if self.offsets.shape != (n + 1,) or self.recording.shape != (n,) or self.frame.shape != (n,):
            raise ModelFormatError(f"{source}: the sample arrays disagree on the number of samples ({n})")
        if n_components is not None and self.coefs.shape[1] != n_components:
            raise ModelFormatError(
                f"{source}: samples have {self.coefs.shape[1]} eigenlips coefficients, the model {n_components}"
            )
        if not np.all(np.isfinite(self.coefs)):
            raise ModelFormatError(f"{source}: sample coefficients must be finite")
        check_jpeg_arrays(self.images, self.offsets, n, source=source, what="sample")
        if not (len(self.ids) >= 1 and all(isinstance(i, str) for i in self.ids)):
            raise ModelFormatError(f"{source}: the sample library names no recordings")
        rec, frm = self.recording, self.frame
        if rec.min() < 0 or rec.max() >= len(self.ids) or frm.min() < 0:
            raise ModelFormatError(f"{source}: sample recording or frame indices out of range")
        same = rec[1:] == rec[:-1]
        if np.any(rec[1:] < rec[:-1]) or np.any(same & (frm[1:] <= frm[:-1])):
            raise ModelFormatError(f"{source}: samples are not sorted by recording and frame")
        h, w = self.crop_shape
        if not (1 <= h <= 1024 and 1 <= w <= 1024) or not (np.isfinite(self.fps) and 1 <= self.fps <= 240):
            raise ModelFormatError(f"{source}: bad sample crop shape {self.crop_shape} or frame rate {self.fps}")
        if not 1 <= self.quality <= 100:
            raise ModelFormatError(f"{source}: bad JPEG quality {self.quality}")
        k = self.scale
        if not (isinstance(k, int) and 1 <= k <= MAX_MOUTH_SCALE and h % k == 0 and w % k == 0 and h >= 2 * k):
            raise ModelFormatError(
                f"{source}: bad sample crop scale {k!r} (1 to {MAX_MOUTH_SCALE}, dividing the crop shape {h}x{w})"
            )


# ------------------------------------------------------------------------------------------------ building


def encode_crop(crop: np.ndarray, quality: int = DEFAULT_QUALITY) -> np.ndarray:
    """One RGB ``uint8`` crop as JPEG bytes (no chroma subsampling)."""
    import cv2

    params = [
        cv2.IMWRITE_JPEG_QUALITY,
        int(quality),
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
    ]
    ok, data = cv2.imencode(".jpg", np.ascontiguousarray(crop[:, :, ::-1]), params)
    if not ok:
        raise InputShapeError("a mouth crop could not be JPEG-encoded")
    return np.asarray(data, dtype=np.uint8).ravel()


def cover_segments(
    coefs: np.ndarray, segments: Sequence[np.ndarray], max_frames: int, *, rng: np.random.Generator
) -> np.ndarray:
    """Rows of ``coefs`` in whole ``segments`` (index arrays), at most ``max_frames``, chosen to cover the space.

    Farthest-point selection on a random draw of :data:`COVERAGE_POINTS` rows: each step adds the segment holding
    the drawn row farthest from every row kept so far (the first: the one nearest the mean), passing over segments
    that no longer fit in ``max_frames``. Returns the kept rows, sorted.
    """
    n = coefs.shape[0]
    owner = np.empty(n, dtype=np.int64)
    for s, idx in enumerate(segments):
        owner[idx] = s
    points = np.sort(rng.choice(n, size=min(COVERAGE_POINTS, n), replace=False))
    p = coefs[points].astype(np.float64)
    p_sq = np.sum(p * p, axis=1)
    point_owner = owner[points]
    nearest = np.full(len(points), np.inf)
    kept: list[np.ndarray] = []
    total = 0
    far = int(np.argmin(np.sum((p - p.mean(axis=0)) ** 2, axis=1)))
    while nearest[far] >= 0:
        seg = int(point_owner[far])
        rows = segments[seg]
        served = point_owner == seg
        if total + len(rows) <= max_frames:
            kept.append(rows)
            total += len(rows)
            c = coefs[rows].astype(np.float64)
            d = p_sq[:, None] + np.sum(c * c, axis=1)[None, :] - 2.0 * p @ c.T
            nearest = np.minimum(nearest, d.min(axis=1))
        # a segment too long for what is left is passed over; either way its points need no more service
        nearest[served] = -1.0
        far = int(np.argmax(nearest))
    return np.sort(np.concatenate(kept)) if kept else np.zeros(0, dtype=np.int64)


def build_library(
    utterances: Sequence[UtteranceFeatures],
    eigenlips: Eigenlips,
    *,
    max_frames: int | None = None,
    quality: int = DEFAULT_QUALITY,
    random_state: int = 0,
    notes: list[str] | None = None,
) -> SampleLibrary:
    """The sample library of the training utterances: every crop of a frame with a face, or a covering subset.

    Parameters
    ----------
    utterances
        Training features (one feature configuration, one frame rate); their ``mouth`` crops are the samples, or
        their render crops (``render_mouth``, HD recordings: :mod:`avlips.features.mouth`) when every utterance has
        them: at the smallest scale among them (larger ones are resized to it), with a note when they differ.
    eigenlips
        The model's basis: the samples' coefficients are ``eigenlips.transform`` of their (80x48) ``mouth`` crops.
    max_frames
        Keep at most this many crops (whole one-second segments covering the PCA space, :func:`cover_segments`);
        None: :data:`DEFAULT_MAX_FRAMES`, and for render crops also as many as :data:`DEFAULT_MAX_BYTES` hold (their
        mean stored size says how many).
    quality
        JPEG quality of the stored crops (render crops stored at this quality are kept as they are, not re-encoded).
    random_state
        Seed of the coverage draw.
    notes
        If given, what was adjusted is appended (render crops of mixed scales, some recordings without them).

    Raises
    ------
    TrainingError
        No utterance, no frame with a face, mixed frame rates or crop sizes, ``max_frames`` below one segment, a
        render crop that does not decode.
    """
    if not utterances:
        raise TrainingError("no utterances to build a sample library from")
    if max_frames is not None and max_frames < 1:
        raise TrainingError(f"the sample library's size bound must be at least 1 frame, got {max_frames}")
    fps = float(utterances[0].fps)
    shape = tuple(np.asarray(utterances[0].mouth).shape[1:3])
    coefs_parts, rec_parts, frame_parts = [], [], []
    for r, utt in enumerate(utterances):
        mouth = np.asarray(utt.mouth)
        if abs(float(utt.fps) - fps) > 1e-3 or tuple(mouth.shape[1:3]) != shape:
            raise TrainingError(f"{utt.id}: the sample library needs one frame rate and crop size for all recordings")
        frames = np.flatnonzero(np.asarray(utt.face_valid, dtype=bool))
        if frames.size == 0:
            continue
        coefs_parts.append(np.asarray(eigenlips.transform(mouth[frames]), dtype=np.float32))
        rec_parts.append(np.full(frames.size, r, dtype=np.int32))
        frame_parts.append(frames.astype(np.int32))
    if not coefs_parts:
        raise TrainingError("no frame of the utterances has a face: no sample library")
    coefs = np.concatenate(coefs_parts)
    recording = np.concatenate(rec_parts)
    frame = np.concatenate(frame_parts)
    scale = _library_scale(utterances, notes)
    keep = np.arange(len(coefs))
    if max_frames is None:
        max_frames = DEFAULT_MAX_FRAMES
        if scale > 1:  # larger crops: as many as the byte budget holds
            per_sample = _mean_render_bytes(utterances, recording, frame, scale) + 4 * coefs.shape[1] + 16
            max_frames = max(1, min(max_frames, int(DEFAULT_MAX_BYTES // per_sample)))
    if len(coefs) > max_frames:
        segments = _segments(recording, frame)
        keep = cover_segments(coefs, segments, max_frames, rng=np.random.default_rng(random_state))
        if keep.size == 0:
            raise TrainingError(f"a sample library of at most {max_frames} frames holds no whole segment")
    crop_shape = (int(shape[0]) * scale, int(shape[1]) * scale)
    encoded = [_sample_image(utterances[recording[i]], int(frame[i]), scale, crop_shape, quality) for i in keep]
    offsets = np.zeros(len(encoded) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(e) for e in encoded])
    library = SampleLibrary(
        images=np.concatenate(encoded),
        offsets=offsets,
        coefs=np.ascontiguousarray(coefs[keep]),
        recording=recording[keep],
        frame=frame[keep],
        crop_shape=crop_shape,
        fps=fps,
        ids=[u.id for u in utterances],
        quality=int(quality),
        scale=scale,
    )
    library.validate("the new sample library")
    return library


def _render_scale(utt: Any) -> int:
    """The scale of an utterance's render crops, 1 without (``mouth`` only; also what duck-typed features give)."""
    render = getattr(utt, "render_mouth", None)
    return 1 if render is None else int(render.scale)


def _library_scale(utterances: Sequence[Any], notes: list[str] | None) -> int:
    """The smallest render-crop scale of the utterances (1 when one has none), with a note when they differ."""
    scales = [_render_scale(u) for u in utterances]
    scale = min(scales)
    if len(set(scales)) > 1 and notes is not None:
        counts = ", ".join(f"{scales.count(k)} at {k}x" for k in sorted(set(scales)))
        h, w = np.asarray(utterances[0].mouth).shape[1:3]
        size = f"{w * scale}x{h * scale}"
        why = "the recordings were extracted with different --mouth-scale or differ in resolution"
        notes.append(f"render crops of mixed scales ({counts}; {why}): the sample library holds {size} crops")
    return scale


def _mean_render_bytes(utterances: Sequence[Any], recording: np.ndarray, frame: np.ndarray, scale: int) -> float:
    """Mean stored bytes of the render crops of the library's frames (at ``scale``: larger ones scaled by area)."""
    total = 0.0
    for r in np.unique(recording):
        render = utterances[int(r)].render_mouth
        sizes = np.diff(render.offsets)[frame[recording == r]]
        total += float(sizes.sum()) * (scale / render.scale) ** 2
    return total / max(len(frame), 1)


def _sample_image(utt: Any, index: int, scale: int, shape: tuple[int, int], quality: int) -> np.ndarray:
    """The stored JPEG of one sample: the 80x48 crop encoded, or the render crop (kept as stored when it has the
    library's scale and quality, else decoded, resized by area to ``shape`` and encoded)."""
    if scale == 1:
        return encode_crop(np.asarray(utt.mouth)[index], quality)
    render: JpegCrops = utt.render_mouth
    image = decode_jpeg(render.data(index), render.shape)
    if image is None:
        raise TrainingError(f"{utt.source or utt.id}: render crop {index} is not a JPEG image (damaged file?)")
    if render.scale == scale and render.quality == quality:
        return np.array(render.data(index), dtype=np.uint8)
    import cv2

    if image.shape[:2] != shape:
        image = cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    return encode_crop(image, quality)


def _segments(recording: np.ndarray, frame: np.ndarray) -> list[np.ndarray]:
    """Runs of consecutive frames of one recording, cut into pieces of at most :data:`SEGMENT_FRAMES`."""
    breaks = np.flatnonzero((np.diff(recording) != 0) | (np.diff(frame) != 1)) + 1
    out: list[np.ndarray] = []
    for run in np.split(np.arange(len(recording)), breaks):
        out.extend(run[i : i + SEGMENT_FRAMES] for i in range(0, len(run), SEGMENT_FRAMES))
    return out


# ------------------------------------------------------------------------------------------------ model file


def samples_to_arrays(library: SampleLibrary) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The library as model-file arrays (``samples_<key>``) and its metadata entry."""
    arrays = {ARRAY_PREFIX + k: np.asarray(getattr(library, k)) for k in ARRAY_KEYS}
    meta = {
        "crop_shape": [int(v) for v in library.crop_shape],
        "fps": float(library.fps),
        "ids": list(library.ids),
        "quality": int(library.quality),
        "n": len(library),
    }
    if library.scale != 1:  # (absent: 1, what every library before render crops was)
        meta["scale"] = int(library.scale)
    return arrays, meta


def sample_array_names(meta: Any) -> set[str]:
    """The arrays a model file must hold for its ``samples`` metadata entry (none when it is null)."""
    return set() if meta is None else {ARRAY_PREFIX + k for k in ARRAY_KEYS}


def samples_from_arrays(
    arrays: Mapping[str, np.ndarray], meta: Any, *, source: str, n_components: int | None = None
) -> SampleLibrary:
    """Inverse of :func:`samples_to_arrays`, validated; :class:`ModelFormatError` naming ``source``."""
    if not isinstance(meta, dict):
        raise ModelFormatError(f"{source}: the sample library's metadata is not an object")
    try:
        shape = meta["crop_shape"]
        crop_shape = (int(shape[0]), int(shape[1]))
        if len(shape) != 2:
            raise ValueError("crop_shape must be [height, width]")
        fps, quality, ids = float(meta["fps"]), int(meta["quality"]), meta["ids"]
        scale = meta.get("scale", 1)
        if not isinstance(ids, list):
            raise TypeError("ids must be a list")
        if isinstance(scale, bool) or not isinstance(scale, int):
            raise TypeError(f"scale must be an integer, got {scale!r}")
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ModelFormatError(f"{source}: malformed sample library metadata: {exc}") from exc
    missing = sorted(sample_array_names(meta) - set(arrays))
    if missing:
        raise ModelFormatError(f"{source}: arrays {missing} are missing (truncated or damaged file?)")
    library = SampleLibrary(
        **{k: arrays[ARRAY_PREFIX + k] for k in ARRAY_KEYS},
        crop_shape=crop_shape,
        fps=fps,
        ids=list(ids),
        quality=quality,
        scale=scale,
    )
    library.validate(source, n_components=n_components)
    return library


__all__ = [
    "ARRAY_PREFIX",
    "DEFAULT_MAX_BYTES",
    "DEFAULT_MAX_FRAMES",
    "JpegCrops",
    "SampleLibrary",
    "build_library",
    "cover_segments",
    "encode_crop",
    "sample_array_names",
    "samples_from_arrays",
    "samples_to_arrays",
]
