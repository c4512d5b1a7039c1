from __future__ import annotations

import numpy as np
import pytest

from avlips.errors import InputShapeError
from avlips.synth.corpus import make_utterance
from avlips.synth.face import FRAME_SIZE, UPPER_OUTER, face_rig, mesh_targets, render_frame

REST = np.zeros(5)
OPEN = np.array([0.8, 0.2, 0.0, 0.3, 0.0])


def signed_areas(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    a = points[tri]
    return (a[:, 1, 0] - a[:, 0, 0]) * (a[:, 2, 1] - a[:, 0, 1]) - (a[:, 2, 0] - a[:, 0, 0]) * (a[:, 1, 1] - a[:, 0, 1])


def test_photo_landmarks_put_the_mouth_below_the_nose_in_the_frame_centre() -> None:
    rig = face_rig()
    w, h = FRAME_SIZE
    lips = rig.points[rig.lip_index["upper_outer"]]
    assert len(lips) == len(UPPER_OUTER)
    # The mouth is about 70 px wide at frame scale and lies below the frame centre.
    assert 55 < rig.width < 85
    assert rig.centre[1] > rig.crop_centre[1] + 0.08 * h
    # In the photo (512 x 512) the astronaut's mouth is centred near (223, 140), 18 pixels below the crop centre
    # (224, 122); frames are 1.6 times the photo's scale. So the face mesh found the real mouth.
    np.testing.assert_allclose((rig.centre - rig.crop_centre) / 1.6, [223.0 - 224.0, 140.0 - 122.0], atol=4.0)
    assert abs(rig.centre[0] - rig.crop_centre[0]) < 0.05 * w


def test_frames_have_the_video_size_and_only_the_lower_face_moves() -> None:
    rest = render_frame(REST)
    opened = render_frame(OPEN)
    w, h = FRAME_SIZE
    assert rest.shape == opened.shape == (h, w, 3) and rest.dtype == np.uint8
    diff = np.abs(rest.astype(int) - opened.astype(int)).sum(axis=2) > 30
    ys, xs = np.nonzero(diff)
    assert diff.sum() > 500
    # Changes lie in the lower half of the face, not in the eyes or the hair.
    assert ys.min() > 0.5 * h - 10 and ys.max() < h
    assert np.all(np.abs(xs - w / 2) < 0.3 * w)


def test_open_mouth_is_dark_inside_with_teeth() -> None:
    rig = face_rig()
    w, h = FRAME_SIZE
    frame = render_frame(np.array([0.9, 0.0, 0.0, 0.0, 0.0]))
    # Centre of the opening, in frame pixels (no head motion: the crop centre is the frame centre).
    li = rig.lip_index
    targets = mesh_targets(rig, np.array([0.9, 0.0, 0.0, 0.0, 0.0]))
    top, bottom = targets[li["upper_inner"][5]], targets[li["lower_inner"][5]]
    to_frame = np.array([w / 2, h / 2]) - rig.crop_centre
    column = frame[int(top[1] + to_frame[1]) : int(bottom[1] + to_frame[1]), int(top[0] + to_frame[0])]
    brightness = column.astype(float).mean(axis=1)
    assert brightness.min() < 90  # the dark mouth interior (or the tongue)
    assert brightness.max() > 150  # teeth
    rest = render_frame(REST)
    mid = rest[int(top[1] + to_frame[1]) + 2, int(top[0] + to_frame[0])].astype(float).mean()
    assert mid > 120  # a closed mouth shows lips, no dark interior


def test_head_pose_moves_the_whole_frame() -> None:
    base = render_frame(REST)
    shifted = render_frame(REST, np.array([0.0, 3.0, 0.0]))
    np.testing.assert_array_equal(shifted[:, 23:-23], base[:, 20:-26])
    rotated = render_frame(REST, np.array([2.0, 0.0, 0.0]))
    assert np.abs(rotated.astype(int) - base.astype(int)).mean() > 2


def test_mesh_does_not_fold_over_generated_speech() -> None:
    rig = face_rig()
    tri = rig.triangles
    # Triangles inside the mouth opening (all three corners on the inner lip contours) collapse when the lips close;
    # every other triangle must keep its orientation.
    inner = np.concatenate([rig.lip_index["upper_inner"], rig.lip_index["lower_inner"]])
    check = ~np.isin(tri, inner).all(axis=1)
    rest_area = signed_areas(rig.points, tri)[check]
    for i in range(3):
        utt = make_utterance(i, seed=5)
        for p in utt.params[::2]:
            area = signed_areas(mesh_targets(rig, p), tri)[check]
            assert np.all(area * rest_area > 0), f"folded mesh at {p}"


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(InputShapeError):
        render_frame(np.zeros(4))
    with pytest.raises(InputShapeError):
        render_frame(np.array([np.nan, 0, 0, 0, 0]))
