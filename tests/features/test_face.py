"""Face tracking and the rigid head-pose fit: synthetic checks of the geometry, real GRID clips for the tracker."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avlips.errors import InputShapeError
from avlips.features.face import (
    LEFT_EYE_OUTER,
    MAX_FRAME_SIDE,
    N_LANDMARKS,
    N_LANDMARKS_REFINED,
    RIGHT_EYE_OUTER,
    STABLE_LANDMARKS,
    FaceTrack,
    FaceTracker,
    _landmarks_array,
    canonical_face,
    similarity_fit,
    track_faces,
    track_from_landmarks,
)
from avlips.media import read_video


def random_rotation(rng: np.random.Generator, d: int = 3) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(d, d)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def synthetic_face(rng: np.random.Generator, n: int = N_LANDMARKS) -> np.ndarray:
    """A random but fixed 3-D point cloud standing in for a face, in pixel-like units."""
    return rng.normal(scale=40.0, size=(n, 3)) + np.array([180.0, 150.0, 0.0])


# -- geometry ----------------------------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**16), d=st.sampled_from([2, 3]))
def test_similarity_fit_recovers_a_known_similarity(seed: int, d: int) -> None:
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(12, d))
    R = random_rotation(rng, d)
    s = float(rng.uniform(0.2, 5.0))
    t = rng.normal(size=d) * 10
    dst = s * src @ R.T + t
    s_hat, R_hat, t_hat = similarity_fit(src, dst)
    np.testing.assert_allclose(s_hat, s, rtol=1e-9)
    np.testing.assert_allclose(R_hat, R, atol=1e-9)
    np.testing.assert_allclose(t_hat, t, atol=1e-8)


def test_similarity_fit_is_batched_and_never_reflects() -> None:
    rng = np.random.default_rng(1)
    src = rng.normal(size=(10, 3))
    mirrored = src * np.array([-1.0, 1.0, 1.0])  # no rotation gives this: the fit must stay a proper rotation
    dst = np.stack([src * 2 + 1, mirrored])
    s, R, _ = similarity_fit(src, dst)
    assert s.shape == (2,) and R.shape == (2, 3, 3)
    np.testing.assert_allclose(np.linalg.det(R), [1.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(s[0], 2.0)


def test_canonical_face_is_upright_unit_and_pose_free() -> None:
    rng = np.random.default_rng(2)
    face = synthetic_face(rng)
    shapes = []
    for _ in range(4):
        R = random_rotation(rng)
        shapes.append(rng.uniform(0.5, 2.0) * face @ R.T + rng.normal(size=3) * 30)
    canon = canonical_face(np.stack(shapes))
    assert np.linalg.norm(canon[LEFT_EYE_OUTER] - canon[RIGHT_EYE_OUTER]) == pytest.approx(1.0)
    eye_line = canon[LEFT_EYE_OUTER] - canon[RIGHT_EYE_OUTER]
    np.testing.assert_allclose(eye_line[1:], 0.0, atol=1e-12)  # eye line along +x
    np.testing.assert_allclose(canon[list(STABLE_LANDMARKS)].mean(axis=0), 0.0, atol=1e-12)
    # the same face seen in any pose gives the same canonical face
    again = canonical_face((3.0 * face @ random_rotation(rng).T)[None])
    np.testing.assert_allclose(canon, again, atol=1e-9)


def test_pose_of_a_moving_rigid_face_is_recovered_and_removed() -> None:
    rng = np.random.default_rng(3)
    face = synthetic_face(rng)
    T = 6
    Rs = np.stack([random_rotation(rng) for _ in range(T)])
    ss = rng.uniform(0.5, 2.0, size=T)
    ts = rng.normal(size=(T, 3)) * 20
    points = ss[:, None, None] * np.einsum("nj,tij->tni", face, Rs) + ts[:, None, :]
    track = track_from_landmarks(points)
    assert track.valid.all() and track.detected.all()
    # every frame normalises to the canonical face, and the pose reproduces the landmarks
    np.testing.assert_allclose(track.normalized_landmarks(), np.broadcast_to(track.canonical, points.shape), atol=1e-9)
    rebuilt = track.scale[:, None, None] * np.einsum("nj,tij->tni", track.canonical, track.rotation)
    np.testing.assert_allclose(rebuilt + track.translation[:, None, :], points, atol=1e-8)
    # relative motion between frames is the true one
    np.testing.assert_allclose(track.scale / track.scale[0], ss / ss[0], rtol=1e-9)


def test_short_gaps_are_interpolated_long_gaps_left_invalid() -> None:
    rng = np.random.default_rng(4)
    face = synthetic_face(rng)
    T = 20
    shift = np.arange(T, dtype=float)[:, None, None] * np.array([2.0, -1.0, 0.5])  # a steady drift
    points = face[None] + shift
    points[[0]] = np.nan  # 1-frame gap at the start: held
    points[4:6] = np.nan  # 2-frame gap: interpolated
    points[9:14] = np.nan  # 5-frame gap: longer than max_gap
    track = track_from_landmarks(points, times=np.arange(T) * 0.04, max_gap=3)
    assert not track.detected[[0, 4, 5, 9, 10, 11, 12, 13]].any()
    np.testing.assert_array_equal(track.valid, ~np.isin(np.arange(T), range(9, 14)))
    np.testing.assert_allclose(track.landmarks[4:6], (face[None] + shift)[4:6], atol=1e-9)  # linear drift is exact
    np.testing.assert_allclose(track.landmarks[0], track.landmarks[1])
    assert np.isnan(track.landmarks[9:14]).all() and np.isnan(track.scale[9:14]).all()
    assert np.isfinite(track.scale[track.valid]).all()


def test_no_face_anywhere_gives_an_all_invalid_track() -> None:
    track = track_from_landmarks(np.full((4, N_LANDMARKS, 3), np.nan))
    assert not track.valid.any() and not track.detected.any()
    assert np.isnan(track.canonical).all()


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(InputShapeError):
        track_from_landmarks(np.zeros((3, 10, 3)))
    with pytest.raises(InputShapeError):
        track_from_landmarks(np.zeros((3, N_LANDMARKS, 3)), times=np.arange(4.0))
    with pytest.raises(InputShapeError, match="canonical"):
        track_from_landmarks(synthetic_face(np.random.default_rng(0))[None], canonical=np.zeros((5, 3)))
    good = track_from_landmarks(synthetic_face(np.random.default_rng(0))[None])
    with pytest.raises(InputShapeError, match="scale"):
        FaceTrack(**{**good.__dict__, "scale": np.ones(2)})


# -- the tracker on real frames ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tracker() -> Iterator[FaceTracker]:
    with FaceTracker() as trk:
        yield trk


def test_landmarks_are_read_exactly_from_mediapipe_messages() -> None:
    from mediapipe.framework.formats import landmark_pb2

    rng = np.random.default_rng(5)
    values = rng.uniform(-1, 1, size=(N_LANDMARKS, 3)).astype(np.float32)
    plain = landmark_pb2.NormalizedLandmarkList()
    odd = landmark_pb2.NormalizedLandmarkList()  # extra fields: not the fast layout
    for x, y, z in values:
        plain.landmark.add(x=x, y=y, z=z)
        odd.landmark.add(x=x, y=y, z=z, visibility=0.5)
    for message in (plain, odd):
        np.testing.assert_array_equal(_landmarks_array(message), values.astype(np.float64))


def test_blank_and_black_frames_have_no_face(tracker: FaceTracker) -> None:
    rng = np.random.default_rng(0)
    for frame in (
        np.zeros((288, 360, 3), np.uint8),
        np.full((288, 360, 3), 200, np.uint8),
        rng.integers(0, 256, size=(288, 360, 3), dtype=np.uint8),
    ):
        tracker.reset()
        assert tracker.process(frame) is None
    track = track_faces(np.zeros((3, 64, 64, 3), np.uint8), tracker=tracker)
    assert not track.detected.any() and not track.valid.any()


def test_process_refuses_what_is_not_an_rgb_frame(tracker: FaceTracker) -> None:
    with pytest.raises(InputShapeError):
        tracker.process(np.zeros((288, 360, 3), np.float32))
    with pytest.raises(InputShapeError):
        tracker.process(np.zeros((288, 360), np.uint8))
    frames = [np.zeros((50, 50, 3), np.uint8), np.zeros((50, 50, 3), np.float64)]
    with pytest.raises(InputShapeError, match="clip.mp4: frame 1"):
        track_faces(frames, source="clip.mp4", tracker=tracker)
    # a side MediaPipe cannot resample would abort the process: refused before it gets there, naming the clip
    wide = [np.zeros((4, MAX_FRAME_SIDE + 1, 3), np.uint8)]
    with pytest.raises(InputShapeError, match=rf"wide.avi: frame 0: a frame of {MAX_FRAME_SIDE + 1}x4 pixels"):
        track_faces(wide, source="wide.avi", tracker=tracker)


@pytest.mark.realdata
def test_face_tracked_in_every_frame_of_s1_clips(s1_videos: list[Path], tracker: FaceTracker) -> None:
    for path in s1_videos[:3]:
        video = read_video(path)
        track = track_faces(video.frames, times=video.times, source=path.name, tracker=tracker)
        assert track.detected.all(), f"{path.name}: face lost in frames {np.flatnonzero(~track.detected)}"
        h, w = video.frames.shape[1:3]
        xy = track.landmarks[..., :2]
        assert (xy >= 0).all() and (xy[..., 0] < w).all() and (xy[..., 1] < h).all()
        # the stable landmarks really are rigid: residual of the pose fit ~1 % of the eye-corner distance
        stable = list(STABLE_LANDMARKS)
        residual = np.linalg.norm(track.normalized_landmarks()[:, stable] - track.canonical[stable], axis=-1)
        assert residual.mean() < 0.015, residual.mean()
        # scale is the outer eye-corner distance in pixels
        eyes = np.linalg.norm(track.landmarks[:, LEFT_EYE_OUTER] - track.landmarks[:, RIGHT_EYE_OUTER], axis=-1)
        np.testing.assert_allclose(track.scale, eyes, rtol=0.05)


@pytest.mark.realdata
def test_black_frames_in_a_real_clip_are_gaps(s1_videos: list[Path], tracker: FaceTracker) -> None:
    frames = read_video(s1_videos[0]).frames[:30].copy()
    frames[10:12] = 0  # short gap: interpolated
    frames[18:23] = 0  # long gap: left invalid
    track = track_faces(frames, max_gap=3, tracker=tracker)
    gaps = np.zeros(30, bool)
    gaps[10:12] = gaps[18:23] = True
    np.testing.assert_array_equal(track.detected, ~gaps)
    np.testing.assert_array_equal(track.valid, ~np.isin(np.arange(30), range(18, 23)))
    expected = track.landmarks[9] + (track.landmarks[12] - track.landmarks[9]) * (1 / 3)
    np.testing.assert_allclose(track.landmarks[10], expected)
    assert np.isnan(track.landmarks[18:23]).all()


@pytest.mark.realdata
def test_a_reused_tracker_gives_the_same_track_as_a_fresh_one(s1_videos: list[Path], tracker: FaceTracker) -> None:
    first = read_video(s1_videos[1]).frames[:15]
    second = read_video(s1_videos[2]).frames[:15]
    track_faces(first, tracker=tracker)
    reused = track_faces(second, tracker=tracker)
    fresh = track_faces(second)
    np.testing.assert_array_equal(reused.landmarks, fresh.landmarks)


@pytest.mark.realdata
def test_refined_landmarks_add_the_iris_points(s1_videos: list[Path], tracker: FaceTracker) -> None:
    frame = read_video(s1_videos[0]).frames[0]
    plain = tracker.process(frame)
    with FaceTracker(refine_landmarks=True) as refined_tracker:
        refined = refined_tracker.process(frame)
    assert plain is not None and refined is not None
    assert plain.shape == (N_LANDMARKS, 3) and refined.shape == (N_LANDMARKS_REFINED, 3)
    # the same face: the eye corners agree to a couple of pixels
    corners = [LEFT_EYE_OUTER, RIGHT_EYE_OUTER]
    assert np.abs(plain[corners, :2] - refined[corners, :2]).max() < 3.0
