"""The four lip action units of the paper's Fig. 5, from tracked face landmarks.

The paper takes them from the Kinect face tracker; here they are normalised geometric measures of the MediaPipe
landmarks with the Kinect tracker's meaning and ranges. All are measured on the pose-normalised shape
(:meth:`avlips.features.face.FaceTrack.normalized_landmarks`: head rotation, translation and scale removed by the
rigid fit of the stable landmarks), in canonical units ``E`` (the outer eye-corner distance, about 9.5 cm on an
adult), in the upright face plane (``x`` along the eye line, ``y`` down). Each is the change of one measure from the
neutral shape (the paper's shape units: :func:`neutral_shape`, the mean of a recording's first frames, then fixed),
divided by the change that means "fully" (``FULL_*`` constants), then clipped to the Kinect range:

- AU0 upper lip raiser: ``m = y[2] - y[0]``, the subnasale above the upper lip's outer centre (it grows as the
  lip rises); ``AU0 = (m - m0) / 0.08`` in [-1, 1] (negative: the lip pushed down).
- AU1 jaw lowerer: ``m = y[14] - y[13]``, the inner-lip gap at the centre; ``AU1 = (m - m0) / 0.40`` in [0, 1].
- AU2 lip stretcher: ``m = |(x, y)[291] - (x, y)[61]|``, the mouth-corner distance in the face plane;
  ``AU2 = (m - m0) / 0.20`` in [-1, 1].
- AU4 lip corner depressor: ``m = (y[61] + y[291]) / 2 - (y[13] + y[14]) / 2``, the corners below the inner-lip
  centre; ``AU4 = (m - m0) / 0.08`` in [-1, 1] (frown +, smile -).

The "full" changes, in ``E``: the outer upper lip rising 0.08 (≈ 8 mm) bares the teeth (AU0 = 1); an inner-lip gap
0.40 wider than at rest (≈ 4 cm) is a fully open mouth (AU1 = 1); a mouth 0.20 wider (+35 % of a resting 0.58) is
the joker's smile (AU2 = 1), so a pout that narrows it by 0.10 is the Kinect's rounded -0.5; corners 0.08 below
(above) the lip centre is a very sad frown, +1 (a very happy smile, -1). On GRID's s1, speech moves AU1 up to about
0.2, AU2 between about -0.25 and 0.15.

Frames where the face is not ``valid`` (a gap longer than ``max_gap``) get 0, the neutral face, in every AU: the
output is never NaN; keep ``track.valid`` beside it as the mask. Frames interpolated over a short gap get the AUs of
their interpolated landmarks.
"""

from __future__ import annotations

import numpy as np

from avlips.errors import FaceNotFoundError, InputShapeError
from avlips.features.face import FaceTrack

#: The paper's AU0, AU1, AU2, AU4, in this column order.
AU_NAMES: tuple[str, ...] = ("upper_lip_raiser", "jaw_lowerer", "lip_stretcher", "lip_corner_depressor")

# MediaPipe Face Mesh landmarks of the measures.
SUBNASALE = 2
UPPER_LIP_OUTER = 0
UPPER_LIP_INNER = 13
LOWER_LIP_INNER = 14
MOUTH_CORNER_RIGHT = 61  # subject's right: image left
MOUTH_CORNER_LEFT = 291

#: Change of each measure (in outer eye-corner distances) that makes the AU 1, in AU_NAMES order.
FULL_RAISE = 0.08
FULL_OPEN_GAP = 0.40
FULL_STRETCH = 0.20
FULL_CORNER_DROP = 0.08
FULL_CHANGE = np.array([FULL_RAISE, FULL_OPEN_GAP, FULL_STRETCH, FULL_CORNER_DROP])

#: Kinect face tracker ranges, (low, high) per AU, in AU_NAMES order.
AU_RANGES: tuple[tuple[float, float], ...] = ((-1.0, 1.0), (0.0, 1.0), (-1.0, 1.0), (-1.0, 1.0))


def lip_measures(shapes: np.ndarray) -> np.ndarray:
    """The four raw lip measures of pose-normalised shapes (see the module docstring), in ``E`` units.

    Parameters
    ----------
    shapes : (..., N, 3)
        Pose-normalised landmarks (:meth:`FaceTrack.normalized_landmarks`) or a neutral shape.

    Returns
    -------
    (..., 4) float64
        Upper-lip height below the nose, inner-lip gap, mouth width, corner drop; in :data:`AU_NAMES` order.
    """
    x = np.asarray(shapes, dtype=np.float64)
    if x.ndim < 2 or x.shape[-1] != 3 or x.shape[-2] <= MOUTH_CORNER_LEFT:
        raise InputShapeError(f"lip measures need (..., N >= 468, 3) landmarks, got {x.shape}")
    y = x[..., 1]
    raise_ = y[..., SUBNASALE] - y[..., UPPER_LIP_OUTER]
    gap = y[..., LOWER_LIP_INNER] - y[..., UPPER_LIP_INNER]
    width = np.linalg.norm(x[..., MOUTH_CORNER_LEFT, :2] - x[..., MOUTH_CORNER_RIGHT, :2], axis=-1)
    corner = 0.5 * (y[..., MOUTH_CORNER_RIGHT] + y[..., MOUTH_CORNER_LEFT]) - 0.5 * (
        y[..., UPPER_LIP_INNER] + y[..., LOWER_LIP_INNER]
    )
    return np.stack([raise_, gap, width, corner], axis=-1)


def neutral_shape(track: FaceTrack, n_frames: int) -> np.ndarray:
    """The neutral shape (the paper's shape units): mean pose-normalised shape of the first valid frames.

    Estimated once from the first ``n_frames`` valid frames of a recording (GRID's clips start in silence with the
    mouth closed) and then kept fixed for all its frames; pass a speaker's neutral shape to :func:`action_units` to
    share it between recordings.

    Parameters
    ----------
    track
        The recording's face track.
    n_frames
        How many leading valid frames to average (``FeatureConfig.neutral_frames``).

    Returns
    -------
    (N, 3) float64
        In canonical units (outer eye corners 1 apart).

    Raises
    ------
    FaceNotFoundError
        Fewer than ``n_frames`` valid frames.
    """
    if n_frames < 1:
        raise InputShapeError(f"neutral_shape needs n_frames >= 1, got {n_frames}")
    idx = np.flatnonzero(track.valid)[:n_frames]
    if len(idx) < n_frames:
        raise FaceNotFoundError(
            f"{track.source or 'face track'}: the face was found in {len(idx)} of {track.n_frames} frames, fewer "
            f"than the {n_frames} needed for the neutral shape; is a face visible, lit and frontal?"
        )
    shapes = track.normalized_landmarks()[idx]
    result: np.ndarray = shapes.mean(axis=0)
    return result


def action_units(track: FaceTrack, neutral: np.ndarray) -> np.ndarray:
    """The four lip action units of every frame (Fig. 5: AU0, AU1, AU2, AU4), pose- and scale-invariant.

    Parameters
    ----------
    track
        The recording's face track (head pose from the rigid fit).
    neutral : (N, 3)
        The neutral shape from :func:`neutral_shape`.

    Returns
    -------
    (T, 4) float64
        Columns in :data:`AU_NAMES` order, clipped to :data:`AU_RANGES`; 0 in frames where ``track.valid`` is False.
    """
    neutral = np.asarray(neutral, dtype=np.float64)
    if neutral.shape != track.canonical.shape or not np.all(np.isfinite(neutral)):
        raise InputShapeError(
            f"{track.source or 'face track'}: neutral shape must be finite {track.canonical.shape} to match the "
            f"track's landmarks, got {neutral.shape}"
        )
    au = np.zeros((track.n_frames, len(AU_NAMES)))
    if track.valid.any():
        measures = lip_measures(track.normalized_landmarks()[track.valid])
        au[track.valid] = (measures - lip_measures(neutral)) / FULL_CHANGE
    low = np.array([r[0] for r in AU_RANGES])
    high = np.array([r[1] for r in AU_RANGES])
    clipped: np.ndarray = np.clip(au, low, high)
    return clipped
