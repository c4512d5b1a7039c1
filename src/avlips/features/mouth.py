"""Aligned colour mouth crops: a similarity transform per frame fixed by the head pose, and the crops it cuts.

The crop is a rectangle fixed on the canonical face (:attr:`avlips.features.face.FaceTrack.canonical`, outer eye
corners 1 apart, upright): centred :data:`CROP_CENTRE_DOWN` below the centre of the resting mouth (upper and lower
outer lip centres and the two corners, landmarks 0, 17, 61, 291), :data:`CROP_WIDTH` wide and as high as the crop's
aspect ratio makes it (``config.mouth_height / config.mouth_width``), so by default 0.90 x 0.54 canonical units:
from just under the nose to below the lower lip with the jaw open, corner to corner with skin to spare on either side.

Every frame, the rectangle's points are carried into the frame by the head pose of the rigid fit on the stable
landmarks (eyes, nose, forehead, temples), not by the lips: the lips' own motion never moves the crop, and a given
point of the face always lands on the same crop pixel however the head moves. The 2 x 3 matrix of each frame is the
least-squares 2-D similarity from those frame points to their crop pixels (exact for in-plane head motion, the best
similarity for a turned head).

Convention (shared with :mod:`avlips.render`): ``transforms[t]`` maps frame pixel coordinates ``(x, y, 1)`` to crop
pixel coordinates, pixel centres at integers, as ``cv2.warpAffine(frame, transforms[t], (width, height))`` expects;
``cv2.invertAffineTransform`` gives the way back.

Render crops
    The eigenlips and every stored trajectory use the ``mouth_height`` x ``mouth_width`` crop (80 x 48), which is
    about the native resolution of GRID's 360 x 288 video. A 720p or 1080p recording holds 2-3 frame pixels per crop
    pixel (:func:`native_scale`), so the samples renderer can show its real mouths sharper: extraction also cuts a
    *render crop* ``k`` times the size (:func:`choose_mouth_scale`; ``k`` from 2 to :data:`MAX_MOUTH_SCALE`) with the
    same transforms scaled by ``k`` (:func:`scale_transforms`), so crop pixel ``(u, v)`` of the render crop sees the
    point of the face that crop pixel ``((u + 0.5) / k - 0.5, (v + 0.5) / k - 0.5)`` of the 80 x 48 crop sees.
"""

from __future__ import annotations

import cv2
import numpy as np

from avlips.errors import FaceNotFoundError, InputShapeError
from avlips.features.config import MAX_MOUTH_SCALE, FeatureConfig, check_mouth_scale
from avlips.features.face import FaceTrack, similarity_fit

#: Landmarks whose mean on the canonical face is the resting mouth centre.
MOUTH_CENTRE_LANDMARKS: tuple[int, ...] = (0, 17, 61, 291)
#: Crop width in canonical units (outer eye-corner distances); the resting mouth is about 0.58 wide.
CROP_WIDTH = 0.90
#: The crop's centre lies this far (canonical units) below the resting mouth centre, room for the jaw to open.
CROP_CENTRE_DOWN = 0.02
#: ``mouth_scale="auto"`` cuts a render crop once the video holds at least this many frame pixels per crop pixel
#: (below it the 80 x 48 crop keeps 80 % of the linear detail or more; GRID's 360 x 288 video gives 0.76, the crop
#: oversampling its mouth, and the same video upscaled twice 1.52).
AUTO_SCALE_THRESHOLD = 1.25


def crop_rectangle(canonical: np.ndarray, config: FeatureConfig) -> tuple[np.ndarray, float, float]:
    """The crop rectangle on the canonical face: its centre (3,), width and height in canonical units."""
    canonical = np.asarray(canonical, dtype=np.float64)
    centre = canonical[list(MOUTH_CENTRE_LANDMARKS)].mean(axis=0) + np.array([0.0, CROP_CENTRE_DOWN, 0.0])
    width = CROP_WIDTH
    height = CROP_WIDTH * config.mouth_height / config.mouth_width
    return centre, width, height


def _check_config(config: FeatureConfig) -> tuple[int, int]:
    h, w = int(config.mouth_height), int(config.mouth_width)
    if h < 2 or w < 2:
        raise InputShapeError(f"mouth crop size must be at least 2 x 2 pixels, got {h} x {w}")
    return h, w


def mouth_transforms(track: FaceTrack, config: FeatureConfig) -> np.ndarray:
    """The similarity of every frame that maps frame pixels to mouth-crop pixels.

    Parameters
    ----------
    track
        Face track with its head pose.
    config
        ``mouth_height`` x ``mouth_width`` is the crop size.

    Returns
    -------
    (T, 2, 3) float64
        ``cv2.warpAffine`` matrices. Frames without a valid face take the matrix of the nearest valid frame (so the
        array is finite; ``track.valid`` says which crops are real).

    Raises
    ------
    FaceNotFoundError
        No valid frame at all.
    """
    h, w = _check_config(config)
    valid = np.flatnonzero(track.valid)
    if len(valid) == 0:
        raise FaceNotFoundError(
            f"{track.source or 'face track'}: no face in any of its {track.n_frames} frames, so no mouth to crop"
        )
    centre, width, height = crop_rectangle(track.canonical, config)
    # A 3 x 3 grid over the rectangle, in the plane of the mouth, and the crop pixels it must land on.
    gx, gy = np.meshgrid(np.linspace(-0.5, 0.5, 3), np.linspace(-0.5, 0.5, 3))
    grid = np.stack([gx.ravel() * width, gy.ravel() * height, np.zeros(gx.size)], axis=1) + centre
    crop_uv = np.stack([(gx.ravel() + 0.5) * w - 0.5, (gy.ravel() + 0.5) * h - 0.5], axis=1)

    s = track.scale[valid]
    R = track.rotation[valid]
    t = track.translation[valid]
    frame_xy = (s[:, None, None] * np.einsum("kj,tij->tki", grid, R) + t[:, None, :])[..., :2]
    s2, R2, t2 = similarity_fit(frame_xy, crop_uv)
    mats = np.concatenate([s2[:, None, None] * R2, t2[:, :, None]], axis=2)

    # Frames without a face take the matrix of the nearest valid frame (the earlier one on a tie).
    frames = np.arange(track.n_frames)
    pos = np.searchsorted(valid, frames)
    after = valid[np.minimum(pos, len(valid) - 1)]
    before = valid[np.maximum(pos - 1, 0)]
    pick = np.where(np.abs(before - frames) <= np.abs(after - frames), before, after)
    out: np.ndarray = mats[np.searchsorted(valid, pick)]
    return out


def crop_mouths(frames: np.ndarray, transforms: np.ndarray, config: FeatureConfig, *, scale: int = 1) -> np.ndarray:
    """Cut the aligned colour mouth crop out of every frame (bilinear, borders replicated).

    Parameters
    ----------
    frames : (T, H, W, 3) uint8
        RGB frames (a sequence of frames also works).
    transforms : (T, 2, 3)
        From :func:`mouth_transforms`.
    config
        The crop size.
    scale
        Cut the render crop ``scale`` times the size (the ``transforms`` are those of the crop, scaled here by
        :func:`scale_transforms`).

    Returns
    -------
    (T, scale * mouth_height, scale * mouth_width, 3) uint8
    """
    h, w = _check_config(config)
    h, w = h * scale, w * scale
    mats = np.asarray(transforms, dtype=np.float64)
    T = len(frames)
    if mats.shape != (T, 2, 3) or not np.all(np.isfinite(mats)):
        raise InputShapeError(f"transforms must be finite ({T}, 2, 3) for {T} frames, got {mats.shape}")
    mats = scale_transforms(mats, scale)
    out = np.empty((T, h, w, 3), dtype=np.uint8)
    for i in range(T):
        frame = frames[i]
        if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise InputShapeError(f"frame {i} must be a uint8 (H, W, 3) RGB array, got {getattr(frame, 'shape', '')}")
        out[i] = cv2.warpAffine(frame, mats[i], (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out


def native_scale(transforms: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Frame pixels per crop pixel: the median over ``valid`` frames of ``1 / sqrt(|det A|)`` of each similarity.

    About 1.0 on GRID (360 x 288: the 80 x 48 crop is cut at native resolution), about 2 for a face filling a third
    of a 720p frame. NaN when no frame is valid or a transform is not finite.
    """
    mats = np.asarray(transforms, dtype=np.float64)
    if mats.ndim != 3 or mats.shape[1:] != (2, 3):
        raise InputShapeError(f"transforms must be (T, 2, 3), got {mats.shape}")
    ok = np.ones(len(mats), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if ok.shape != (len(mats),):
        raise InputShapeError(f"valid must be ({len(mats)},), got {ok.shape}")
    a = mats[ok, :, :2]
    det = np.abs(a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0])
    det = det[np.isfinite(det) & (det > 0)]
    return float(np.median(1.0 / np.sqrt(det))) if det.size else float("nan")


def choose_mouth_scale(native: float, requested: object = "auto") -> int:
    """The render crop's scale ``k`` (1: no render crop) for a video of ``native`` frame pixels per crop pixel.

    ``"auto"``: 1 below :data:`AUTO_SCALE_THRESHOLD`, else ``native`` rounded to the nearest integer, from 2 to
    :data:`MAX_MOUTH_SCALE` (rounded, not floored: at 1.6 the k = 2 crop oversamples by 1.25, where k = 1 would
    keep 62 % of the detail); an integer is taken as asked (a forced scale, upsampling where the video is smaller).
    """
    asked = check_mouth_scale(requested)
    if asked != "auto":
        return int(asked)
    if not (np.isfinite(native) and native >= AUTO_SCALE_THRESHOLD):
        return 1
    return int(min(MAX_MOUTH_SCALE, max(2, np.floor(native + 0.5))))


def scale_transforms(transforms: np.ndarray, scale: int) -> np.ndarray:
    """Frame-to-crop matrices for a crop ``scale`` times the size, pixel centres kept at integers.

    The crop's pixel ``u`` (centre at ``u``) covers ``[u - 0.5, u + 0.5]``; at ``scale`` k it is ``k (u + 0.5) - 0.5``:
    the linear part times k and the translation ``k t + (k - 1) / 2``. ``scale`` 1 returns ``transforms`` itself.
    """
    if scale == 1:
        return np.asarray(transforms)
    if not (isinstance(scale, int | np.integer) and 1 <= scale <= 64):
        raise InputShapeError(f"a crop scale must be a positive integer, got {scale!r}")
    out = np.array(transforms, dtype=np.float64) * float(scale)
    out[..., 2] += (scale - 1) / 2.0
    return out
