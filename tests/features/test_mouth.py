"""Mouth alignment: the transform convention, stability under head motion, and crops of real GRID clips."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from avlips.errors import FaceNotFoundError, InputShapeError
from avlips.features.config import FeatureConfig
from avlips.features.face import N_LANDMARKS, FaceTrack, FaceTracker, track_faces, track_from_landmarks
from avlips.features.mouth import crop_mouths, crop_rectangle, mouth_transforms
from avlips.media import read_video

CONFIG = FeatureConfig()
MOUTH_POINTS = [0, 13, 14, 17, 61, 291, 2]  # lips, corners and the nose base


def apply(mats: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply 2 x 3 matrices (T, 2, 3) to points (T, K, 2)."""
    return np.einsum("tij,tkj->tki", mats[:, :, :2], points) + mats[:, None, :, 2]


def planar_motion(T: int, rng: np.random.Generator) -> np.ndarray:
    """(T, 2, 3) random in-plane similarities: rotation, scale and shift varying from frame to frame."""
    out = np.empty((T, 2, 3))
    for t in range(T):
        a, s = rng.uniform(-0.3, 0.3), rng.uniform(0.7, 1.4)
        out[t] = [[s * np.cos(a), -s * np.sin(a), rng.uniform(-30, 30)], [s * np.sin(a), s * np.cos(a), 0.0]]
        out[t, 1, 2] = rng.uniform(-30, 30)
    return out


def test_the_crop_rectangle_lands_on_the_crop() -> None:
    rng = np.random.default_rng(0)
    canon = rng.normal(scale=0.5, size=(N_LANDMARKS, 3))
    pts = 70.0 * canon + np.array([180.0, 140.0, 0.0])  # an upright face, 70 px per canonical unit
    track = track_from_landmarks(pts[None], canonical=canon)
    M = mouth_transforms(track, CONFIG)[0]
    centre, width, height = crop_rectangle(canon, CONFIG)
    h, w = CONFIG.mouth_height, CONFIG.mouth_width
    frame_centre = 70.0 * centre[:2] + [180.0, 140.0]
    np.testing.assert_allclose(M[:, :2] @ frame_centre + M[:, 2], [(w - 1) / 2, (h - 1) / 2], atol=1e-9)
    # a crop pixel spans width / w canonical units in both directions (square pixels)
    np.testing.assert_allclose(M[:, :2], np.eye(2) * w / (70.0 * width), atol=1e-12)
    assert height / width == pytest.approx(h / w)


def test_the_same_face_point_lands_on_the_same_crop_pixel_under_head_motion() -> None:
    rng = np.random.default_rng(1)
    canon = rng.normal(scale=0.5, size=(N_LANDMARKS, 3))
    T = 8
    pts = 60.0 * canon[None] + np.array([180.0, 140.0, 0.0]) + rng.normal(scale=0.5, size=(T, N_LANDMARKS, 3))
    motion = planar_motion(T, rng)
    moved = pts.copy()
    moved[..., :2] = apply(motion, pts[..., :2])
    moved[..., 2] *= np.linalg.norm(motion[:, 0, :2], axis=1)[:, None]  # depth scales with the image
    a = mouth_transforms(track_from_landmarks(pts, canonical=canon), CONFIG)
    b = mouth_transforms(track_from_landmarks(moved, canonical=canon), CONFIG)
    probe = rng.uniform(100, 250, size=(T, 5, 2))  # any frame points, mouth or not
    np.testing.assert_allclose(apply(a, probe), apply(b, apply(motion, probe)), atol=1e-6)


def test_frames_without_a_face_take_the_nearest_transform() -> None:
    rng = np.random.default_rng(2)
    canon = rng.normal(scale=0.5, size=(N_LANDMARKS, 3))
    T = 12
    pts = 60.0 * canon[None] + np.linspace(0, 40, T)[:, None, None] * np.array([1.0, 0.5, 0.0])
    pts[3:9] = np.nan  # a long gap: frames 3-5 take frame 2's transform, 6-8 frame 9's
    track = track_from_landmarks(pts, canonical=canon, max_gap=3)
    mats = mouth_transforms(track, CONFIG)
    assert np.isfinite(mats).all()
    np.testing.assert_array_equal(mats[3:6], np.broadcast_to(mats[2], (3, 2, 3)))
    np.testing.assert_array_equal(mats[6:9], np.broadcast_to(mats[9], (3, 2, 3)))
    with pytest.raises(FaceNotFoundError, match="no face"):
        mouth_transforms(track_from_landmarks(np.full((3, N_LANDMARKS, 3), np.nan)), CONFIG)


def test_crop_follows_the_warpaffine_convention() -> None:
    frame = np.random.default_rng(3).integers(0, 256, size=(100, 120, 3), dtype=np.uint8)
    x0, y0 = 17, 29
    mats = np.array([[[1.0, 0.0, -x0], [0.0, 1.0, -y0]]])  # frame (x0, y0) -> crop pixel (0, 0)
    crop = crop_mouths(frame[None], mats, CONFIG)
    assert crop.shape == (1, CONFIG.mouth_height, CONFIG.mouth_width, 3) and crop.dtype == np.uint8
    np.testing.assert_array_equal(crop[0], frame[y0 : y0 + CONFIG.mouth_height, x0 : x0 + CONFIG.mouth_width])


def test_crop_refuses_bad_input() -> None:
    frames = np.zeros((2, 50, 50, 3), np.uint8)
    with pytest.raises(InputShapeError):
        crop_mouths(frames, np.zeros((3, 2, 3)), CONFIG)
    with pytest.raises(InputShapeError):
        crop_mouths(frames, np.full((2, 2, 3), np.nan), CONFIG)
    with pytest.raises(InputShapeError):
        crop_mouths(frames.astype(float), np.zeros((2, 2, 3)), CONFIG)


# -- real clips --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def clip(s1_videos: list[Path]) -> tuple[np.ndarray, FaceTrack]:
    video = read_video(s1_videos[0])
    return video.frames, track_faces(video.frames, times=video.times)


@pytest.mark.realdata
def test_real_crops_hold_the_mouth_steadily(clip: tuple[np.ndarray, FaceTrack]) -> None:
    frames, track = clip
    mats = mouth_transforms(track, CONFIG)
    crops = crop_mouths(frames, mats, CONFIG)
    assert crops.shape == (len(frames), CONFIG.mouth_height, CONFIG.mouth_width, 3)
    in_crop = apply(mats, track.landmarks[:, MOUTH_POINTS, :2])
    h, w = CONFIG.mouth_height, CONFIG.mouth_width
    # lips and corners are inside the crop, with skin around them; the nose base lies just above it
    lips = in_crop[:, :-1]
    assert (lips[..., 0] > 0.08 * w).all() and (lips[..., 0] < 0.92 * w).all()
    assert (lips[..., 1] >= 0.1 * h).all() and (lips[..., 1] < 0.9 * h).all()
    # the nose base, which speech hardly moves, stays put relative to the crop (the crop does not follow the lips)
    jitter = in_crop[:, -1].std(axis=0)
    assert (jitter < 1.0).all(), jitter


@pytest.mark.realdata
def test_real_crops_are_stable_under_synthetic_head_motion(clip: tuple[np.ndarray, FaceTrack]) -> None:
    frames, track = clip
    T, H, W = frames.shape[:3]
    phase = 2 * np.pi * np.arange(T) / T
    motion = np.empty((T, 2, 3))
    moved = np.empty_like(frames)
    for t in range(T):
        A = cv2.getRotationMatrix2D((W / 2, H / 2), 8 * np.sin(phase[t]), 1 + 0.12 * np.sin(0.5 * phase[t] + 0.3))
        A[:, 2] += [10 * np.sin(1.5 * phase[t]), -6 * np.cos(phase[t])]
        motion[t] = A
        moved[t] = cv2.warpAffine(frames[t], A, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    with FaceTracker() as tracker:
        moved_track = track_faces(moved, tracker=tracker)
    a = mouth_transforms(track, CONFIG)
    b = mouth_transforms(moved_track, CONFIG)
    points = track.landmarks[:, MOUTH_POINTS, :2]
    err = np.linalg.norm(apply(a, points) - apply(b, apply(motion, points)), axis=-1)
    print(f"\ncrop pixel of a mouth point, head still vs moving: mean {err.mean():.2f} px, max {err.max():.2f} px")
    assert err.mean() < 1.5 and err.max() < 3.5
    crops_a = crop_mouths(frames, a, CONFIG).astype(float)
    crops_b = crop_mouths(moved, b, CONFIG).astype(float)
    assert np.abs(crops_a - crops_b).mean() < 6.0  # grey levels; mostly resampling blur
