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

from typing import TYPE_CHECKING

import numpy as np

from avlips.errors import InputShapeError

if TYPE_CHECKING:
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


#: The largest coordinate (eye-corner distances) of a landmark of the lips and jaw in a real face (s1: 1.4).
MAX_COORDINATE = 10.0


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


class LipShapeBasis:
    """PCA of lip-shape displacements from the neutral shape: the compressed lip-shape target a model converts.

    A frame's displacement ``shape - neutral`` ``(K, 3)`` is flattened (point-major, ``x, y, z``) to ``3 K`` values
    in canonical units; the basis keeps the ``n_components`` principal directions of the training frames'
    displacements (an exact SVD: ``3 K`` is small). ``neutral_`` is the speaker's neutral shape (the mean of the
    training recordings' neutral shapes), to which :meth:`shapes` adds the reconstructed displacement.

    - ``transform``: ``coefs = ((shape - neutral).ravel() - mean_) @ components_.T``;
    - ``shapes``: ``neutral_ + (coefs @ components_ + mean_).reshape(K, 3)``.
    """

    def __init__(self, n_components: int = 12) -> None:
        if not 1 <= n_components <= 3 * N_SHAPE_POINTS:
            raise InputShapeError(f"lip-shape components must be 1 to {3 * N_SHAPE_POINTS}, got {n_components}")
        self.n_components = int(n_components)
        self.neutral_: np.ndarray | None = None
        self.mean_: np.ndarray | None = None
        self.components_: np.ndarray | None = None
        self.explained_variance_: np.ndarray | None = None
        self.explained_variance_ratio_: np.ndarray | None = None

    def fit(self, displacements: np.ndarray, neutral: np.ndarray) -> LipShapeBasis:
        """Fit on training displacements ``(N, K, 3)`` (valid frames only) and the speaker's neutral ``(K, 3)``."""
        from avlips.errors import TrainingError

        d = _flat(displacements, "lip-shape displacements")
        if len(d) < self.n_components + 1:
            raise TrainingError(
                f"the lip-shape basis of {self.n_components} components needs at least {self.n_components + 1} "
                f"frames with a tracked face, got {len(d)}"
            )
        self.neutral_ = _checked_shape(neutral, "neutral lip shape")
        self.mean_ = d.mean(axis=0)
        _, sv, vt = np.linalg.svd(d - self.mean_, full_matrices=False)
        var = sv**2 / max(len(d) - 1, 1)
        comps = vt[: self.n_components]
        # a deterministic sign: the largest entry of each direction positive
        signs = np.sign(comps[np.arange(len(comps)), np.argmax(np.abs(comps), axis=1)])
        self.components_ = comps * np.where(signs == 0, 1.0, signs)[:, None]
        self.explained_variance_ = var[: self.n_components]
        self.explained_variance_ratio_ = var[: self.n_components] / max(float(var.sum()), 1e-300)
        return self

    def transform(self, shapes: np.ndarray, neutral: np.ndarray) -> np.ndarray:
        """Coefficients ``(T, n_components)`` of shapes ``(T, K, 3)`` of a recording with neutral shape ``(K, 3)``."""
        mean, comps, _ = self._basis()
        d = _flat(shapes, "lip shapes") - _checked_shape(neutral, "neutral lip shape").ravel()
        coefs: np.ndarray = (d - mean) @ comps.T
        return coefs

    def shapes(self, coefs: np.ndarray) -> np.ndarray:
        """Lip shapes ``(T, K, 3)`` (on the speaker's neutral) from coefficients ``(T, n_components)``."""
        mean, comps, neutral = self._basis()
        c = np.asarray(coefs, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != len(comps) or not np.all(np.isfinite(c)):
            raise InputShapeError(f"lip-shape coefficients must be finite (T, {len(comps)}), got {c.shape}")
        out: np.ndarray = neutral[None] + (c @ comps + mean).reshape(len(c), N_SHAPE_POINTS, 3)
        return out

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The fitted basis as plain arrays (for the model file)."""
        mean, comps, neutral = self._basis()
        assert self.explained_variance_ is not None and self.explained_variance_ratio_ is not None
        return {
            "neutral": neutral.copy(),
            "mean": mean.copy(),
            "components": comps.copy(),
            "explained_variance": self.explained_variance_.copy(),
            "explained_variance_ratio": self.explained_variance_ratio_.copy(),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], *, source: str = "lip-shape basis") -> LipShapeBasis:
        """Rebuild a fitted basis from :meth:`to_arrays` output, checking every shape and value.

        Raises
        ------
        ModelFormatError
            A missing array, a wrong shape, non-finite values or components that are not orthonormal.
        """
        from avlips.errors import ModelFormatError

        names = ("neutral", "mean", "components", "explained_variance", "explained_variance_ratio")
        missing = [n for n in names if n not in arrays]
        if missing:
            raise ModelFormatError(f"{source}: lip-shape arrays {missing} are missing")
        a = {n: np.asarray(arrays[n]) for n in names}
        width = 3 * N_SHAPE_POINTS
        comps = a["components"]
        k = comps.shape[0] if comps.ndim == 2 else 0
        expected = {
            "neutral": (N_SHAPE_POINTS, 3), "mean": (width,), "components": (k, width),
            "explained_variance": (k,), "explained_variance_ratio": (k,),
        }  # fmt: skip
        for n, shape in expected.items():
            if a[n].dtype != np.float64 or a[n].shape != shape or not np.all(np.isfinite(a[n])):
                raise ModelFormatError(
                    f"{source}: lip-shape array {n} must be finite float64 {shape}, got {a[n].dtype} {a[n].shape}"
                )
        if not 1 <= k <= width or not np.allclose(comps @ comps.T, np.eye(k), atol=1e-6):
            raise ModelFormatError(f"{source}: lip-shape components must be 1 to {width} orthonormal rows")
        # landmarks in eye-corner units lie within a few of them (s1: 1.4); the displacements' mean is small
        for n, bound in (("neutral", MAX_COORDINATE), ("mean", MAX_COORDINATE)):
            if float(np.max(np.abs(a[n]))) > bound:
                raise ModelFormatError(
                    f"{source}: lip-shape {n} holds {float(np.max(np.abs(a[n]))):.3g} eye-corner distances, beyond "
                    f"any face's (at most {bound:g})"
                )
        obj = cls(k)
        obj.neutral_, obj.mean_, obj.components_ = a["neutral"].copy(), a["mean"].copy(), comps.copy()
        obj.explained_variance_ = a["explained_variance"].copy()
        obj.explained_variance_ratio_ = a["explained_variance_ratio"].copy()
        return obj

    def _basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.mean_ is None or self.components_ is None or self.neutral_ is None:
            from avlips.errors import TrainingError

            raise TrainingError("the lip-shape basis is not fitted")
        return self.mean_, self.components_, self.neutral_


def _checked_shape(shape: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(shape, dtype=np.float64)
    if a.shape != (N_SHAPE_POINTS, 3) or not np.all(np.isfinite(a)):
        raise InputShapeError(f"{what} must be finite ({N_SHAPE_POINTS}, 3), got {a.shape}")
    return a


def _flat(shapes: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(shapes, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (N_SHAPE_POINTS, 3) or not np.all(np.isfinite(a)):
        raise InputShapeError(f"{what} must be finite (T, {N_SHAPE_POINTS}, 3), got {a.shape}")
    return a.reshape(len(a), -1)
