"""Face tracking with MediaPipe Face Mesh, and the head pose from a rigid similarity fit.

The tracker is the legacy ``mp.solutions.face_mesh`` solution of mediapipe 0.10.14, whose model ships in the wheel.
It runs in video mode (``static_image_mode=False``): the face detector runs only until a face is found, after which
the landmark model tracks it from the previous frame's landmarks, which is what makes it fast (about 5 ms a frame on
GRID's 360x288 frames on one CPU core; ``benchmarks/face_features.py``).

Landmarks are in pixels: ``x`` and ``y`` are image coordinates (``x`` to the right, ``y`` down) and ``z`` is
mediapipe's relative depth multiplied by the image width, so all three share one scale.

The head pose of every frame is a similarity ``landmarks ≈ scale * canonical @ rotation.T + translation`` fitted
(Umeyama's least-squares solution) on :data:`STABLE_LANDMARKS` only: eye corners, nose bridge, forehead, temples and
cheekbones, points that the mouth and jaw do not move. ``canonical`` is the mean shape of the clip's first detected
frames (generalised Procrustes), turned upright (eye line along ``x``, forehead-to-nose along ``y``) and scaled so that
the outer eye corners are 1 apart; so ``rotation`` is the head's orientation relative to an upright face and ``scale``
the outer eye-corner distance in pixels. Pose-normalised shapes (:meth:`FaceTrack.normalized_landmarks`) are in these
canonical units, which makes everything measured on them pose- and scale-invariant.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np

from avlips.errors import InputShapeError
from avlips.progress import NATIVE_LOGS, progress

#: Number of landmarks of the face mesh without (468) and with (478, iris points added) ``refine_landmarks``.
N_LANDMARKS = 468
N_LANDMARKS_REFINED = 478

# MediaPipe Face Mesh indices (subject's right is the image's left for a non-mirrored camera).
RIGHT_EYE_OUTER, RIGHT_EYE_INNER, LEFT_EYE_INNER, LEFT_EYE_OUTER = 33, 133, 362, 263
FOREHEAD_TOP, NOSE_TIP = 10, 4

#: Landmarks of the rigid pose fit: eye corners, nose bridge and tip, forehead, temples and cheekbones. No lip, chin,
#: jaw-line or eyelid point, so speech and blinks do not move the fitted pose.
STABLE_LANDMARKS: tuple[int, ...] = (
    33, 133, 362, 263,  # eye corners
    168, 6, 197, 195, 5, 4,  # nose bridge down to the tip
    10, 151, 9, 109, 338,  # forehead
    127, 356, 162, 389,  # temples
    116, 345, 117, 346, 50, 280,  # cheekbones
)  # fmt: skip


@dataclass(frozen=True)
class FaceTrack:
    """The face of every frame of a clip: landmarks, validity and head pose.

    Attributes
    ----------
    landmarks : (T, N, 3) float64
        Landmarks in pixels (N = 468, or 478 with the iris points); NaN where ``valid`` is False.
    valid : (T,) bool
        The face was tracked in this frame or interpolated over a gap of at most ``max_gap`` frames.
    detected : (T,) bool
        The tracker found the face in this very frame (``detected`` implies ``valid``).
    rotation : (T, 3, 3), translation : (T, 3), scale : (T,)
        Head pose: ``landmarks[t] ≈ scale[t] * canonical @ rotation[t].T + translation[t]``; NaN where not valid.
    times : (T,) float64
        Frame times (seconds, or frame indices when no times were given).
    canonical : (N, 3) float64
        The reference face of the pose fit, in canonical units (outer eye corners 1 apart, upright).
    source : str
        Where the frames came from (a file name), for messages.
    """

    landmarks: np.ndarray
    valid: np.ndarray
    detected: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: np.ndarray
    times: np.ndarray
    canonical: np.ndarray
    source: str = ""

    def __post_init__(self) -> None:
        T = len(self.valid)
        if self.landmarks.ndim != 3 or self.landmarks.shape[0] != T or self.landmarks.shape[2] != 3:
            raise InputShapeError(
                f"{self.source or 'face track'}: landmarks must be (T, N, 3), got {self.landmarks.shape} for {T} frames"
            )
        N = self.landmarks.shape[1]
        expected = {
            "detected": (T,), "rotation": (T, 3, 3), "translation": (T, 3), "scale": (T,), "times": (T,),
            "canonical": (N, 3),
        }  # fmt: skip
        for name, shape in expected.items():
            if np.shape(getattr(self, name)) != shape:
                raise InputShapeError(
                    f"{self.source or 'face track'}: {name} must be {shape}, got {np.shape(getattr(self, name))}"
                )
        if np.any(self.detected & ~self.valid):
            raise InputShapeError(f"{self.source or 'face track'}: a detected frame must be valid")

    @property
    def n_frames(self) -> int:
        """Number of frames T."""
        return len(self.valid)

    @property
    def n_landmarks(self) -> int:
        """Number of landmarks N per frame."""
        return int(self.landmarks.shape[1])

    def normalized_landmarks(self) -> np.ndarray:
        """Landmarks with the head pose removed, in canonical units: ``R.T (x - t) / s``; NaN where not valid.

        Returns
        -------
        (T, N, 3) float64
        """
        centred = self.landmarks - self.translation[:, None, :]
        return np.einsum("tnj,tjk->tnk", centred, self.rotation) / self.scale[:, None, None]


#: The longest side of a frame the tracker takes: MediaPipe's image resampling (OpenCV's ``remap``) aborts the whole
#: process, with no error to catch, on a side of 32767 pixels or more.
MAX_FRAME_SIDE = 16384


class FaceTracker:
    """MediaPipe Face Mesh in video mode, one face; a context manager that releases the graph on exit.

    Parameters
    ----------
    refine_landmarks
        Add the 10 iris landmarks (478 in all). Off by default: the lips do not need them and the attention model
        costs about 40 % more time per frame.
    min_detection_confidence
        Face detector threshold. 0.5 (mediapipe's default) rejects blank and black frames and still finds GRID's
        frontal faces in every frame.
    min_tracking_confidence
        Below this landmark-model confidence the detector runs again on the next frame.
    static_image_mode
        Detect in every frame (for unrelated still images) instead of tracking from the previous frame.

    Examples
    --------
    >>> with FaceTracker() as tracker:  # doctest: +SKIP
    ...     points = tracker.process(rgb_frame)  # (468, 3) in pixels, or None
    """

    def __init__(
        self,
        *,
        refine_landmarks: bool = False,
        min_detection_confidence: float = 0.5,
        min_tracking_confidence: float = 0.5,
        static_image_mode: bool = False,
    ) -> None:
        self.refine_landmarks = refine_landmarks
        self.n_landmarks = N_LANDMARKS_REFINED if refine_landmarks else N_LANDMARKS
        self._mesh: Any = None
        # mediapipe's native code logs to fd 2 at creation and from its threads for the graph's whole life (TFLite
        # and absl lines no setting silences): the filter drops those lines until close().
        NATIVE_LOGS.acquire(on_exit=self.close)
        try:
            import mediapipe as mp  # slow import (~1 s): only when a tracker is made

            # mediapipe 0.10.14 calls protobuf's deprecated GetPrototype on every frame: a warning per frame that is
            # theirs to mend, not the user's (a filter for that message alone: adding it again replaces it;
            # thread-safe unlike a catch_warnings block around each frame, which serve's tracking threads race on)
            warnings.filterwarnings("ignore", message=r"SymbolDatabase\.GetPrototype\(\) is deprecated")

            self._mesh = mp.solutions.face_mesh.FaceMesh(
                static_image_mode=static_image_mode,
                max_num_faces=1,
                refine_landmarks=refine_landmarks,
                min_detection_confidence=min_detection_confidence,
                min_tracking_confidence=min_tracking_confidence,
            )
        except BaseException:
            NATIVE_LOGS.release()
            raise

    def process(self, rgb: np.ndarray) -> np.ndarray | None:
        """Track the face in one RGB frame.

        Parameters
        ----------
        rgb : (H, W, 3) uint8
            The frame, RGB order. Frames of one video must come in time order.

        Returns
        -------
        (N, 3) float64 or None
            Landmarks in pixels (``z`` scaled by the width), or None when no face is found.
        """
        if self._mesh is None:
            raise RuntimeError("FaceTracker is closed")
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise InputShapeError(
                f"a frame must be a uint8 (H, W, 3) RGB array, got {getattr(rgb, 'dtype', type(rgb))} "
                f"{getattr(rgb, 'shape', '')}"
            )
        if max(rgb.shape[:2]) > MAX_FRAME_SIDE:  # MediaPipe's resampling aborts the process from 32767 px
            raise InputShapeError(
                f"a frame of {rgb.shape[1]}x{rgb.shape[0]} pixels: the face tracker takes sides of at most "
                f"{MAX_FRAME_SIDE}"
            )
        result = self._mesh.process(np.ascontiguousarray(rgb))
        faces = result.multi_face_landmarks
        if not faces:
            return None
        h, w = rgb.shape[:2]
        pts = _landmarks_array(faces[0])
        pts *= np.array([w, h, w], dtype=np.float64)
        return pts

    def reset(self) -> None:
        """Forget the face of the previous frames, so the next frame starts a new clip.

        Costs a millisecond or so (making a tracker: about 20 ms, plus mediapipe's import, about 1 s once per
        process); results after ``reset`` are identical to those of a fresh tracker, so a worker can keep one
        tracker for many clips.
        """
        if self._mesh is None:
            raise RuntimeError("FaceTracker is closed")
        self._mesh.reset()

    def close(self) -> None:
        """Release mediapipe's graph; safe to call twice."""
        if self._mesh is not None:
            try:
                self._mesh.close()
            finally:
                self._mesh = None
                NATIVE_LOGS.release()

    def __enter__(self) -> FaceTracker:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


# A NormalizedLandmarkList whose landmarks hold just x, y, z serialises to 17 bytes per landmark: the field tag and
# length of the landmark (0x0a 0x0f), then three tagged little-endian float32s (0x0d x, 0x15 y, 0x1d z).
_LANDMARK_BYTES = 17
_TAGS = {0: 0x0A, 1: 0x0F, 2: 0x0D, 7: 0x15, 12: 0x1D}


def _landmarks_array(landmark_list: Any) -> np.ndarray:
    """(N, 3) float64 normalised landmarks of a mediapipe ``NormalizedLandmarkList``.

    Reads the serialised message with numpy (about 20 times faster than 468 x 3 Python attribute reads); falls back
    to the attribute reads if the layout is not the plain x, y, z one.
    """
    raw = np.frombuffer(landmark_list.SerializeToString(), dtype=np.uint8)
    if raw.size and raw.size % _LANDMARK_BYTES == 0:
        rows = raw.reshape(-1, _LANDMARK_BYTES)
        if all(np.all(rows[:, col] == tag) for col, tag in _TAGS.items()):
            cols = np.concatenate([rows[:, 3:7], rows[:, 8:12], rows[:, 13:17]], axis=1)
            return np.ascontiguousarray(cols).view("<f4").astype(np.float64)
    return np.array([(p.x, p.y, p.z) for p in landmark_list.landmark], dtype=np.float64)


def similarity_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ≈ s * src @ R.T + t`` (Umeyama 1991), batched over leading axes.

    Parameters
    ----------
    src, dst : (..., K, d)
        Source and target points, broadcast against each other.

    Returns
    -------
    s : (...,), R : (..., d, d) proper rotations (det +1), t : (..., d)
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    src, dst = np.broadcast_arrays(src, dst)
    mu_s = src.mean(axis=-2)
    mu_d = dst.mean(axis=-2)
    a = src - mu_s[..., None, :]
    b = dst - mu_d[..., None, :]
    cov = np.einsum("...ki,...kj->...ij", b, a) / src.shape[-2]
    u, sing, vt = np.linalg.svd(cov)
    d = src.shape[-1]
    # reflection guard: flip the smallest singular direction where det(U V^T) < 0
    sign = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    sign = np.where(sign == 0, 1.0, sign)
    fix = np.ones(sing.shape)
    fix[..., d - 1] = sign
    R = np.einsum("...ij,...j,...jk->...ik", u, fix, vt)
    var_s = np.einsum("...ki,...ki->...", a, a) / src.shape[-2]
    s = np.einsum("...i,...i->...", sing, fix) / var_s
    t = mu_d - s[..., None] * np.einsum("...ij,...j->...i", R, mu_s)
    return s, R, t


def canonical_face(shapes: np.ndarray) -> np.ndarray:
    """Reference face of the pose fit: generalised-Procrustes mean of ``shapes``, upright, outer eye corners 1 apart.

    Parameters
    ----------
    shapes : (K, N, 3)
        Landmarks of a few frames (the clip's first detected ones), in pixels.

    Returns
    -------
    (N, 3) float64
        Centred on the stable landmarks' centroid; ``x`` along the eye line (subject's right eye to left), ``y`` from
        forehead towards the nose tip, ``z = x × y``.
    """
    shapes = np.asarray(shapes, dtype=np.float64)
    if shapes.ndim != 3 or shapes.shape[0] < 1 or shapes.shape[2] != 3 or not np.all(np.isfinite(shapes)):
        raise InputShapeError(f"canonical_face needs finite (K, N, 3) shapes, got {shapes.shape}")
    stable = list(STABLE_LANDMARKS)
    ref = shapes[0]
    for _ in range(3):
        s, R, t = similarity_fit(shapes[:, stable], ref[stable])
        aligned = s[:, None, None] * np.einsum("knj,kij->kni", shapes, R) + t[:, None, :]
        ref = aligned.mean(axis=0)
    x_axis = ref[LEFT_EYE_OUTER] - ref[RIGHT_EYE_OUTER]
    eye_distance = float(np.linalg.norm(x_axis))
    x_axis /= eye_distance
    down = ref[NOSE_TIP] - ref[FOREHEAD_TOP]
    y_axis = down - (down @ x_axis) * x_axis
    y_axis /= np.linalg.norm(y_axis)
    z_axis = np.cross(x_axis, y_axis)
    basis = np.stack([x_axis, y_axis, z_axis], axis=1)  # columns: the new axes in old coordinates
    centred = ref - ref[stable].mean(axis=0)
    result: np.ndarray = centred @ basis / eye_distance
    return result


def _as_frame_list(frames: np.ndarray | Sequence[np.ndarray] | Iterable[np.ndarray]) -> list[np.ndarray]:
    if isinstance(frames, np.ndarray):
        if frames.ndim != 4 or frames.shape[3] != 3:
            raise InputShapeError(f"frames must be (T, H, W, 3), got {frames.shape}")
        return list(frames)
    return list(frames)


def _fill_gaps(points: np.ndarray, detected: np.ndarray, times: np.ndarray, max_gap: int) -> np.ndarray:
    """Mark runs of undetected frames no longer than ``max_gap`` as valid and fill them in ``points`` (in place).

    Interior runs are interpolated linearly in time between the frames on either side; a short run at the start or
    end of the clip holds the nearest detected frame. Longer runs stay invalid and NaN.
    """
    T = len(detected)
    valid = detected.copy()
    t = 0
    while t < T:
        if detected[t]:
            t += 1
            continue
        start = t
        while t < T and not detected[t]:
            t += 1
        end = t  # run is [start, end)
        if end - start > max_gap:
            continue
        before, after = start - 1, end
        if before < 0 and after >= T:
            continue  # nothing detected at all
        if before < 0:
            points[start:end] = points[after]
        elif after >= T:
            points[start:end] = points[before]
        else:
            span = times[after] - times[before]
            w = (times[start:end] - times[before]) / span if span > 0 else np.linspace(0, 1, end - start + 2)[1:-1]
            points[start:end] = (1 - w)[:, None, None] * points[before] + w[:, None, None] * points[after]
        valid[start:end] = True
    return valid


def track_faces(
    frames: np.ndarray | Sequence[np.ndarray] | Iterable[np.ndarray],
    *,
    times: np.ndarray | None = None,
    max_gap: int = 3,
    source: str = "",
    canonical: np.ndarray | None = None,
    canonical_frames: int = 10,
    tracker: FaceTracker | None = None,
    quiet: bool = True,
) -> FaceTrack:
    """Track the face through a clip and fit its head pose.

    Parameters
    ----------
    frames : (T, H, W, 3) uint8 or a sequence of RGB frames
        The clip, in time order.
    times : (T,), optional
        Frame times in seconds; frame indices when not given. Used to interpolate gaps.
    max_gap
        Longest run of frames without a face that is filled (linear interpolation of the landmarks in time; a run
        at either end holds the nearest frame). Filled frames are ``valid`` but not ``detected``; longer runs stay
        invalid (NaN), never silently filled.
    source
        Name of the clip for messages.
    canonical : (N, 3), optional
        Reference face (e.g. a speaker's, shared by all their clips, so that mouth crops of different clips align
        exactly). By default the Procrustes mean of the first ``canonical_frames`` detected frames
        (:func:`canonical_face`).
    tracker
        A :class:`FaceTracker` to use and leave open; it is :meth:`~FaceTracker.reset` first, so the result does not
        depend on what it saw before. Pass one when tracking many clips (making one costs about 20 ms).
        By default one is made for this clip and closed.
    quiet
        No progress bar.

    Returns
    -------
    FaceTrack
        All-NaN pose and landmarks, ``valid`` all False, when no face is found in any frame.
    """
    frame_list = _as_frame_list(frames)
    T = len(frame_list)
    if times is None:
        times_arr = np.arange(T, dtype=np.float64)
    else:
        times_arr = np.asarray(times, dtype=np.float64)
        if times_arr.shape != (T,):
            raise InputShapeError(f"{source or 'track_faces'}: times must be ({T},), got {times_arr.shape}")
    if max_gap < 0:
        raise InputShapeError(f"{source or 'track_faces'}: max_gap must be >= 0, got {max_gap}")

    own = tracker is None
    trk = FaceTracker() if tracker is None else tracker
    if not own:
        trk.reset()
    try:
        n = trk.n_landmarks
        points = np.full((T, n, 3), np.nan)
        for t, frame in enumerate(progress(frame_list, desc="face", quiet=quiet, unit="frame")):
            try:
                found = trk.process(frame)
            except InputShapeError as exc:
                raise InputShapeError(f"{source or 'track_faces'}: frame {t}: {exc}") from exc
            if found is not None:
                points[t] = found
    finally:
        if own:
            trk.close()

    return track_from_landmarks(
        points, times=times_arr, max_gap=max_gap, source=source, canonical=canonical,
        canonical_frames=canonical_frames,
    )  # fmt: skip


def track_from_landmarks(
    points: np.ndarray,
    *,
    times: np.ndarray | None = None,
    max_gap: int = 3,
    source: str = "",
    canonical: np.ndarray | None = None,
    canonical_frames: int = 10,
) -> FaceTrack:
    """Build a :class:`FaceTrack` from landmarks already tracked (NaN rows for frames without a face).

    The same gap filling and pose fit as :func:`track_faces`; for landmarks from another tracker, saved landmarks or
    synthetic ones.

    Parameters
    ----------
    points : (T, N, 3)
        Landmarks in pixels; a frame whose landmarks hold any NaN counts as not detected.
    """
    pts = np.array(points, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[2] != 3 or pts.shape[1] <= max(STABLE_LANDMARKS):
        raise InputShapeError(f"{source or 'landmarks'}: must be (T, N >= {N_LANDMARKS}, 3), got {pts.shape}")
    T, n = pts.shape[:2]
    detected = np.all(np.isfinite(pts), axis=(1, 2))
    pts[~detected] = np.nan
    times_arr = np.arange(T, dtype=np.float64) if times is None else np.asarray(times, dtype=np.float64)
    if times_arr.shape != (T,):
        raise InputShapeError(f"{source or 'landmarks'}: times must be ({T},), got {times_arr.shape}")
    if max_gap < 0:
        raise InputShapeError(f"{source or 'landmarks'}: max_gap must be >= 0, got {max_gap}")
    valid = _fill_gaps(pts, detected, times_arr, max_gap)
    if canonical is None:
        first = np.flatnonzero(detected)[: max(1, canonical_frames)]
        canon = canonical_face(pts[first]) if len(first) else np.full((n, 3), np.nan)
    else:
        canon = np.asarray(canonical, dtype=np.float64)
        if canon.shape != (n, 3) or not np.all(np.isfinite(canon)):
            raise InputShapeError(f"{source or 'landmarks'}: canonical must be finite ({n}, 3), got {canon.shape}")
    rotation = np.full((T, 3, 3), np.nan)
    translation = np.full((T, 3), np.nan)
    scale = np.full(T, np.nan)
    if valid.any():
        stable = list(STABLE_LANDMARKS)
        s, R, tr = similarity_fit(canon[stable], pts[valid][:, stable])
        rotation[valid], translation[valid], scale[valid] = R, tr, s
    return FaceTrack(
        landmarks=pts, valid=valid, detected=detected, rotation=rotation, translation=translation, scale=scale,
        times=times_arr, canonical=canon, source=source,
    )  # fmt: skip
