"""Lip action units: their meaning on edited shapes, pose invariance, and their behaviour on real GRID clips."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from avlips.errors import FaceNotFoundError, InputShapeError
from avlips.features.action_units import (
    AU_NAMES,
    AU_RANGES,
    FULL_OPEN_GAP,
    FULL_STRETCH,
    LOWER_LIP_INNER,
    MOUTH_CORNER_LEFT,
    MOUTH_CORNER_RIGHT,
    UPPER_LIP_INNER,
    UPPER_LIP_OUTER,
    action_units,
    lip_measures,
    neutral_shape,
)
from avlips.features.face import N_LANDMARKS, FaceTrack, FaceTracker, track_faces, track_from_landmarks
from avlips.media import read_video

FPS = 25.0


def face_like(rng: np.random.Generator) -> np.ndarray:
    """A random 3-D cloud with a plausible closed mouth (canonical-like units, eye distance ~1)."""
    pts = rng.normal(scale=0.4, size=(N_LANDMARKS, 3))
    pts[UPPER_LIP_OUTER] = [0.0, 0.82, 0.0]
    pts[UPPER_LIP_INNER] = pts[LOWER_LIP_INNER] = [0.0, 0.88, 0.05]
    pts[17] = [0.0, 1.0, 0.05]
    pts[MOUTH_CORNER_RIGHT] = [-0.29, 0.85, 0.2]
    pts[MOUTH_CORNER_LEFT] = [0.29, 0.85, 0.2]
    pts[2] = [0.0, 0.63, -0.08]
    return pts


def test_each_au_responds_to_its_own_deformation() -> None:
    rng = np.random.default_rng(0)
    neutral = face_like(rng)
    T = 5
    shapes = np.repeat(neutral[None], T, axis=0)
    shapes[1, LOWER_LIP_INNER, 1] += 0.25 * FULL_OPEN_GAP  # lips parted half way, about their centre
    shapes[1, UPPER_LIP_INNER, 1] -= 0.25 * FULL_OPEN_GAP
    shapes[2, MOUTH_CORNER_LEFT, 0] += 0.5 * FULL_STRETCH  # mouth wider by half a full stretch
    shapes[2, MOUTH_CORNER_RIGHT, 0] -= 0.5 * FULL_STRETCH
    shapes[3, [MOUTH_CORNER_LEFT, MOUTH_CORNER_RIGHT], 1] += 0.04  # corners down: frown
    shapes[4, UPPER_LIP_OUTER, 1] -= 0.04  # upper lip raised
    track = track_from_landmarks(shapes * 70.0 + 100.0, canonical=neutral)
    au = action_units(track, neutral_shape(track, 1))
    expected = np.zeros((T, 4))
    expected[1, 1] = 0.5
    expected[2, 2] = 1.0
    expected[3, 3] = 0.5
    expected[4, 0] = 0.5
    np.testing.assert_allclose(au, expected, atol=1e-9)


def test_aus_are_clipped_to_the_kinect_ranges() -> None:
    rng = np.random.default_rng(1)
    neutral = face_like(rng)
    shapes = np.repeat(neutral[None], 3, axis=0)
    shapes[1, LOWER_LIP_INNER, 1] += 5.0  # absurdly open
    shapes[1, [MOUTH_CORNER_LEFT, MOUTH_CORNER_RIGHT], 1] -= 5.0  # absurd smile
    shapes[2, LOWER_LIP_INNER, 1] -= 0.3  # lips crossed: a negative gap, still AU1 = 0
    track = track_from_landmarks(shapes, canonical=neutral)
    au = action_units(track, neutral)
    low, high = np.array(AU_RANGES).T
    assert (au >= low).all() and (au <= high).all()
    assert au[1, 1] == 1.0 and au[1, 3] == -1.0 and au[2, 1] == 0.0


def test_aus_do_not_move_when_only_the_head_moves_landmarks() -> None:
    rng = np.random.default_rng(2)
    neutral = face_like(rng)
    T = 12
    shapes = neutral[None] + rng.normal(scale=0.01, size=(T, N_LANDMARKS, 3))  # some mouth motion
    shapes[:, LOWER_LIP_INNER, 1] += np.linspace(0, 0.2, T)
    still = track_from_landmarks(shapes * 60.0)
    moved_pts = np.empty_like(shapes)
    for t in range(T):  # a different 3-D rotation, scale and translation in every frame
        q, r = np.linalg.qr(rng.normal(size=(3, 3)) * 0.2 + np.eye(3))
        q = q * np.sign(np.diag(r))
        moved_pts[t] = rng.uniform(30, 120) * shapes[t] @ q.T + rng.normal(size=3) * 50
    moved = track_from_landmarks(moved_pts)
    a = action_units(still, neutral_shape(still, 3))
    b = action_units(moved, neutral_shape(moved, 3))
    assert np.abs(a).max() > 0.1  # the mouth does move
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_invalid_frames_give_zero_and_the_neutral_needs_enough_frames() -> None:
    rng = np.random.default_rng(3)
    neutral = face_like(rng)
    shapes = np.repeat(neutral[None], 10, axis=0)
    shapes[:, LOWER_LIP_INNER, 1] += 0.1
    shapes[2:8] = np.nan  # 6 frames without a face: longer than max_gap
    track = track_from_landmarks(shapes, max_gap=3, canonical=neutral)
    au = action_units(track, neutral)
    assert np.isfinite(au).all()
    np.testing.assert_array_equal(au[~track.valid], 0.0)
    assert (au[track.valid, 1] > 0.2).all()
    assert neutral_shape(track, 4).shape == (N_LANDMARKS, 3)
    with pytest.raises(FaceNotFoundError, match="fewer than the 5"):
        neutral_shape(track, 5)
    with pytest.raises(InputShapeError):
        action_units(track, neutral[:100])


# -- real clips --------------------------------------------------------------------------------------------------


def speech_frames(grid_dir: Path, clip: str, n_frames: int) -> np.ndarray:
    """Mask of the video frames inside a word of the clip's alignment (times in 1/25000 s)."""
    mask = np.zeros(n_frames, bool)
    for line in (grid_dir / "s1" / "align" / f"{clip}.align").read_text().splitlines():
        start, end, word = line.split()
        if word not in ("sil", "sp"):
            mask[int(int(start) / 25000 * FPS) : int(np.ceil(int(end) / 25000 * FPS))] = True
    return mask


@pytest.fixture(scope="module")
def s1_tracks(s1_videos: list[Path]) -> list[tuple[str, np.ndarray, FaceTrack]]:
    out = []
    with FaceTracker() as tracker:
        for path in s1_videos[:3]:
            video = read_video(path)
            out.append((path.stem, video.frames, track_faces(video.frames, times=video.times, tracker=tracker)))
    return out


@pytest.mark.realdata
def test_aus_are_near_zero_on_the_silent_frames(
    grid_dir: Path, s1_tracks: list[tuple[str, np.ndarray, FaceTrack]]
) -> None:
    for clip, _, track in s1_tracks:
        au = action_units(track, neutral_shape(track, 5))
        speech = speech_frames(grid_dir, clip, track.n_frames)
        first_word = int(np.argmax(speech))
        last_word = track.n_frames - int(np.argmax(speech[::-1]))
        assert first_word >= 15 and last_word <= track.n_frames - 10, clip
        # the three frames after the neutral ones (0.2-0.3 s), before the lips get ready to speak: GRID's speakers
        # often part the lips or breathe from 0.3 s on, well ahead of the first word
        rest_start = np.abs(au[5:8])
        rest_end = np.abs(au[last_word + 5 :])  # the mouth closed again after the last word
        spoken = np.abs(au[speech])
        print(
            f"\n{clip} mean |AU| at rest {rest_start.mean(0).round(3)}, end {rest_end.mean(0).round(3)}, "
            f"speaking {spoken.mean(0).round(3)}"
        )
        # the tracker's jitter alone is about 0.03 on AU0, AU2, AU4 (0.2 px of landmark noise)
        assert rest_start.mean() < 0.04 and rest_start.max() < 0.12, (clip, rest_start.max(axis=0))
        assert rest_end.mean() < 0.06 and rest_end.max() < 0.15, (clip, rest_end.max(axis=0))
        # while speaking they do move: on average, and the jaw clearly
        assert spoken.mean() > 1.5 * max(rest_start.mean(), rest_end.mean()), clip
        jaw = AU_NAMES.index("jaw_lowerer")
        assert spoken[:, jaw].max() > 2 * max(rest_start[:, jaw].max(), rest_end[:, jaw].max()), clip


@pytest.mark.realdata
def test_jaw_lowerer_follows_the_inner_lip_gap(s1_tracks: list[tuple[str, np.ndarray, FaceTrack]]) -> None:
    for clip, _, track in s1_tracks:
        au = action_units(track, neutral_shape(track, 5))
        gap_px = np.linalg.norm(track.landmarks[:, 14, :2] - track.landmarks[:, 13, :2], axis=1)  # raw pixels
        r = np.corrcoef(au[:, AU_NAMES.index("jaw_lowerer")], gap_px)[0, 1]
        assert r > 0.9, (clip, r)


@pytest.mark.realdata
def test_aus_do_not_move_when_only_the_head_moves_in_the_video(
    s1_tracks: list[tuple[str, np.ndarray, FaceTrack]],
) -> None:
    _, frames, track = s1_tracks[0]
    T, H, W = frames.shape[:3]
    phase = 2 * np.pi * np.arange(T) / T
    moved = np.empty_like(frames)
    for t in range(T):  # rotate up to 8 degrees, scale 0.88-1.12, shift up to 10 px, all varying in time
        A = cv2.getRotationMatrix2D((W / 2, H / 2), 8 * np.sin(phase[t]), 1 + 0.12 * np.sin(0.5 * phase[t] + 0.3))
        A[:, 2] += [10 * np.sin(1.5 * phase[t]), -6 * np.cos(phase[t])]
        moved[t] = cv2.warpAffine(frames[t], A, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    moved_track = track_faces(moved)
    a = action_units(track, neutral_shape(track, 5))
    b = action_units(moved_track, neutral_shape(moved_track, 5))
    diff = np.abs(a - b).mean(axis=0)
    # what the same measures give without removing the pose (pixels over the first frame's face size)
    raw_a = lip_measures(track.landmarks) / track.scale[0]
    raw_b = lip_measures(moved_track.landmarks) / moved_track.scale[0]
    naive = np.abs((raw_a - raw_a[:5].mean(0)) - (raw_b - raw_b[:5].mean(0))).mean(axis=0) / np.array(
        [0.08, 0.40, 0.20, 0.08]
    )
    print(f"\nAU change under head motion (mean |diff|): {dict(zip(AU_NAMES, diff.round(3), strict=True))}")
    print(f"without pose removal: {dict(zip(AU_NAMES, naive.round(3), strict=True))}")
    assert (diff < 0.06).all(), diff
    assert diff[2] < naive[2] / 2  # the width measure would see the scale change
    for k in range(4):
        assert np.corrcoef(a[:, k], b[:, k])[0, 1] > 0.8, AU_NAMES[k]
