"""The lip-shape target: pose-normalised 3-D landmarks of the lips, jaw and the skin around the mouth.

Beside the eigenlips (the mouth's appearance) a model converts speech and AUs into the mouth's geometry, which a 3-D
rig can apply: ARKit-named blendshape weights and visemes are measured on it (:mod:`avlips.blendshapes`,
:mod:`avlips.visemes`). The shape of a frame is the :data:`LIP_SHAPE_LANDMARKS` subset of the face track's
pose-normalised landmarks (:meth:`avlips.features.face.FaceTrack.normalized_landmarks`: head rotation, translation
and scale removed, canonical units ``E`` = the outer eye-corner distance, ``x`` along the eye line, ``y`` down, ``z``
away from the camera), so it does not move with the head.

A recording's shapes are stored with its neutral shape (the same subset of
:func:`avlips.features.action_units.neutral_shape`); training converts the displacement from the neutral (as the AUs
are changes from it, so a recording's small offset of the pose fit cancels) and the model adds it back to the
speaker's mean neutral.
"""

from __future__ import annotations

import numpy as np

from avlips.errors import InputShapeError
from avlips.features.face import FaceTrack

#: MediaPipe Face Mesh indices of the outer lip contour, from the subject's right mouth corner (image left) over the
#: upper lip to the left corner and back under the lower lip.
OUTER_LIP: tuple[int, ...] = (61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291, 375, 321, 405, 314, 17, 84, 181, 91, 146)
#: The inner lip contour (the lips' opening), in the same order.
INNER_LIP: tuple[int, ...] = (78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308, 324, 318, 402, 317, 14, 87, 178, 88, 95)
#: Chin and jaw: the midline below the lower lip down to the chin, then the jaw line on both sides.
JAW: tuple[int, ...] = (18, 200, 199, 175, 152, 148, 176, 149, 150, 136, 172, 377, 400, 378, 379, 365, 397)
#: Skin around the mouth: subnasale and philtrum, cheeks beside the corners (dimples), below the corners.
AROUND: tuple[int, ...] = (2, 164, 57, 287, 43, 273, 212, 432, 92, 322)

#: All of them, in this order: the columns of a lip-shape array ``(T, K, 3)``.
LIP_SHAPE_LANDMARKS: tuple[int, ...] = OUTER_LIP + INNER_LIP + JAW + AROUND
N_SHAPE_POINTS = len(LIP_SHAPE_LANDMARKS)

_COLUMN = {mp: k for k, mp in enumerate(LIP_SHAPE_LANDMARKS)}


def column(mediapipe_index: int) -> int:
    """The column of a lip-shape array holding MediaPipe landmark ``mediapipe_index``.

    Raises
    ------
    KeyError
        The landmark is not one of :data:`LIP_SHAPE_LANDMARKS`.
    """
    return _COLUMN[mediapipe_index]


def lip_shapes(track: FaceTrack, fill: np.ndarray | None = None) -> np.ndarray:
    """The lip shape of every frame of a face track, ``(T, K, 3)`` in canonical units.

    Parameters
    ----------
    track
        The recording's face track.
    fill : (K, 3), optional
        The shape given to frames without a valid face (the recording's neutral shape), so that the array is finite;
        keep ``track.valid`` as the mask. Without it those frames are NaN.
    """
    if track.n_landmarks <= max(LIP_SHAPE_LANDMARKS):
        raise InputShapeError(
            f"{track.source or 'face track'}: the lip shape needs {max(LIP_SHAPE_LANDMARKS) + 1} or more landmarks, "
            f"got {track.n_landmarks}"
        )
    shapes = track.normalized_landmarks()[:, list(LIP_SHAPE_LANDMARKS), :]
    if fill is not None:
        fill = np.asarray(fill, dtype=np.float64)
        if fill.shape != (N_SHAPE_POINTS, 3) or not np.all(np.isfinite(fill)):
            raise InputShapeError(f"the fill shape must be finite ({N_SHAPE_POINTS}, 3), got {fill.shape}")
        shapes[~np.asarray(track.valid, dtype=bool)] = fill
    result: np.ndarray = shapes
    return result


def neutral_lip_shape(neutral: np.ndarray) -> np.ndarray:
    """The :data:`LIP_SHAPE_LANDMARKS` subset ``(K, 3)`` of a neutral face shape ``(N, 3)``."""
    neutral = np.asarray(neutral, dtype=np.float64)
    if neutral.ndim != 2 or neutral.shape[1] != 3 or neutral.shape[0] <= max(LIP_SHAPE_LANDMARKS):
        raise InputShapeError(f"a neutral face shape must be (N >= 468, 3), got {neutral.shape}")
    result: np.ndarray = neutral[list(LIP_SHAPE_LANDMARKS)]
    return result
