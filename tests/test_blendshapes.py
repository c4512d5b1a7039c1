"""ARKit blendshape measures and their per-speaker calibration, on generated lip shapes and on real GRID clips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from avlips.blendshapes import (
    ARKIT_MOUTH_NAMES,
    MIN_FULL_SCALE,
    BlendshapeCalibration,
    measures,
    shape_action_units,
)
from avlips.errors import InputShapeError, ModelFormatError
from avlips.features.action_units import AU_NAMES
from avlips.features.lip_shape import AROUND, INNER_LIP, JAW, N_SHAPE_POINTS, OUTER_LIP, column

IDX = {n: i for i, n in enumerate(ARKIT_MOUTH_NAMES)}


def neutral_mouth() -> np.ndarray:
    """A resting mouth in canonical units: lip contours on ellipses, the jaw below, the skin around."""
    shape = np.zeros((N_SHAPE_POINTS, 3))

    def contour(points: tuple[int, ...], half_width: float, up: float, down: float, y0: float) -> None:
        # from the subject's right corner (-x) over the upper lip to the left corner (+x), back under the lower lip
        for k, mp in enumerate(points):
            a = np.pi * (1 - k / 10) if k <= 10 else np.pi * (k - 10) / 10 * -1 + 2 * np.pi
            x = half_width * np.cos(a)
            y = y0 - up * np.sin(a) if np.sin(a) >= 0 else y0 - down * np.sin(a)
            shape[column(mp)] = (x, y, -0.05 * abs(np.sin(a)))

    contour(OUTER_LIP, 0.29, 0.06, 0.07, 0.90)
    contour(INNER_LIP, 0.25, 0.004, 0.004, 0.90)
    for k, mp in enumerate(JAW):
        shape[column(mp)] = (0.0, 1.0 + 0.05 * k, 0.0) if k < 5 else ((-1) ** k * 0.4, 1.0 + 0.02 * k, 0.1)
    for k, mp in enumerate(AROUND):
        shape[column(mp)] = (0.0, 0.72 + 0.04 * k, -0.05) if k < 2 else ((-1) ** k * 0.35, 0.8 + 0.02 * k, 0.0)
    return shape


def move(shape: np.ndarray, points: tuple[int, ...], dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> None:
    for mp in points:
        shape[column(mp), :] += (dx, dy, dz)


LOWER = OUTER_LIP[11:] + INNER_LIP[11:] + JAW  # the lower lip (outer, inner) and the jaw: what an opening moves


def open_jaw(s: np.ndarray, a: float) -> None:
    move(s, LOWER, dy=0.08 * a)
    move(s, (61, 78, 291, 308), dy=0.04 * a)  # the corners, between the lips, go half as far


def smile(s: np.ndarray, a: float) -> None:
    move(s, (61, 78), dx=-0.02 * a, dy=-0.025 * a)
    move(s, (291, 308), dx=0.02 * a, dy=-0.025 * a)


def pucker(s: np.ndarray, a: float) -> None:
    lips = OUTER_LIP + INNER_LIP
    s[[column(k) for k in lips], 0] *= 1 - 0.15 * a
    move(s, lips, dz=-0.03 * a)


def slide_jaw_left(s: np.ndarray, a: float) -> None:
    move(s, LOWER, dx=0.03 * a)


MOVES = {"open": open_jaw, "smile": smile, "pucker": pucker, "jaw_left": slide_jaw_left}


def training_shapes(rng: np.random.Generator, n: int = 400, moves: tuple[str, ...] = tuple(MOVES)) -> np.ndarray:
    base = neutral_mouth()
    out = np.repeat(base[None], n, axis=0)
    for i in range(n):
        for name in moves:
            if rng.random() < 0.4:
                MOVES[name](out[i], rng.random())
    return out + rng.normal(0, 0.001, out.shape)


@pytest.fixture(scope="module")
def calibration() -> BlendshapeCalibration:
    return BlendshapeCalibration.fit(training_shapes(np.random.default_rng(0)), neutral_mouth())


def weights_of(cal: BlendshapeCalibration, *moves: str, amount: float = 1.0) -> dict[str, float]:
    s = neutral_mouth()
    for m in moves:
        MOVES[m](s, amount)
    return dict(zip(ARKIT_MOUTH_NAMES, cal.weights(s[None])[0].tolist(), strict=True))


def test_the_neutral_shape_gives_zero_and_weights_lie_in_0_1(calibration: BlendshapeCalibration) -> None:
    assert np.all(measures(neutral_mouth()[None], neutral_mouth()) == 0)
    assert max(weights_of(calibration).values()) == 0
    w = calibration.weights(training_shapes(np.random.default_rng(1), 200))
    assert w.shape == (200, len(ARKIT_MOUTH_NAMES)) and w.min() >= 0 and w.max() <= 1
    assert w.max() == 1  # beyond the 98th percentile of the speaker's range: clipped


@pytest.mark.parametrize(
    ("movement", "active", "quiet"),
    [
        ("open", ["jawOpen"], ["mouthClose", "mouthSmileLeft", "mouthSmileRight", "jawLeft", "jawRight",
                               "mouthPucker", "mouthLeft", "mouthRight"]),
        ("smile", ["mouthSmileLeft", "mouthSmileRight", "mouthStretchLeft", "mouthStretchRight"],
         ["jawOpen", "mouthFrownLeft", "mouthFrownRight", "mouthPucker", "mouthFunnel", "mouthLeft", "mouthRight"]),
        ("pucker", ["mouthPucker"], ["jawOpen", "mouthFunnel", "mouthSmileLeft", "mouthSmileRight",
                                     "mouthStretchLeft", "mouthStretchRight"]),
        ("jaw_left", ["jawLeft"], ["jawRight", "jawOpen", "mouthSmileLeft", "mouthSmileRight"]),
    ],
)  # fmt: skip
def test_each_movement_raises_its_own_weights_and_leaves_the_others_low(
    calibration: BlendshapeCalibration, movement: str, active: list[str], quiet: list[str]
) -> None:
    w = weights_of(calibration, movement)
    for name in active:
        assert w[name] > 0.6, (movement, name, w[name])
    for name in quiet:
        assert w[name] < 0.15, (movement, name, w[name])


def test_lips_kept_together_while_the_jaw_drops_is_mouth_close(calibration: BlendshapeCalibration) -> None:
    s = neutral_mouth()
    move(s, OUTER_LIP[11:] + INNER_LIP[11:] + JAW, dy=0.05)
    move(s, OUTER_LIP[:11] + INNER_LIP[:11], dy=0.05)  # the upper lip follows down: the lips stay closed
    m = measures(s[None], neutral_mouth())[0]
    assert m[IDX["mouthClose"]] == pytest.approx(0.05) and m[IDX["jawOpen"]] == pytest.approx(0.05)
    open_only = neutral_mouth()
    open_jaw(open_only, 0.625)  # the same 0.05 drop, the lips parting with it
    assert measures(open_only[None], neutral_mouth())[0, IDX["mouthClose"]] == pytest.approx(0.0, abs=1e-12)
    # the weight follows ARKit's rigs, where mouthClose is a corrective on jawOpen: in the jaw's scale, so the lips
    # held shut give mouthClose = jawOpen (the rig closes them exactly), and never above it (nor lips through lips)
    w = calibration.weights(np.stack([s, open_only]))
    assert w[0, IDX["mouthClose"]] == pytest.approx(w[0, IDX["jawOpen"]]) and w[0, IDX["jawOpen"]] > 0.3
    assert w[1, IDX["mouthClose"]] == pytest.approx(0.0, abs=1e-12)
    pressed = neutral_mouth()
    move(pressed, OUTER_LIP[:11] + INNER_LIP[:11], dy=0.02)  # the upper lip pressed down, the jaw still
    assert calibration.weights(pressed[None])[0, IDX["mouthClose"]] == 0.0


def test_left_is_the_subjects_left_the_image_right() -> None:
    s = neutral_mouth()
    move(s, (291, 308), dy=-0.02)  # the corner of larger x (image right) rises
    m = measures(s[None], neutral_mouth())[0]
    assert m[IDX["mouthSmileLeft"]] > 0.015 and m[IDX["mouthSmileRight"]] == pytest.approx(0.0, abs=1e-12)


def test_a_name_the_speaker_never_moves_in_stays_near_zero() -> None:
    rng = np.random.default_rng(2)
    shapes = training_shapes(rng, 400, moves=("open",)) + rng.normal(0, 0.003, (400, N_SHAPE_POINTS, 3))
    cal = BlendshapeCalibration.fit(shapes, neutral_mouth())
    j = IDX["jawLeft"]
    assert cal.spread is not None and cal.spread[j] < MIN_FULL_SCALE["jawLeft"] == cal.full[j]
    test = training_shapes(np.random.default_rng(3), 200, moves=("open",))
    test += rng.normal(0, 0.003, test.shape)
    assert np.percentile(cal.weights(test)[:, j], 98) < 0.25
    # without the minimum the tracker's jitter would be blown up to full scale
    loose = BlendshapeCalibration.fit(shapes, neutral_mouth(), min_full={"jawLeft": 1e-4})
    assert np.percentile(loose.weights(test)[:, j], 98) > 0.8
    with pytest.raises(InputShapeError, match=r"min_full: 'jawLeft' must be .* in \[0.0001, 2\]"):
        BlendshapeCalibration.fit(shapes, neutral_mouth(), min_full={"jawLeft": 1e-6})  # it would saturate at 1
    assert np.percentile(cal.weights(test)[:, IDX["jawOpen"]], 98) > 0.8


def test_arrays_round_trip_and_every_damage_names_the_source(calibration: BlendshapeCalibration) -> None:
    arrays = calibration.to_arrays()
    back = BlendshapeCalibration.from_arrays(arrays, "s1.npz")
    shapes = training_shapes(np.random.default_rng(4), 20)
    np.testing.assert_array_equal(back.weights(shapes), calibration.weights(shapes))
    assert back.percentile == calibration.percentile and back.names == ARKIT_MOUTH_NAMES
    damaged = [
        {k: v for k, v in arrays.items() if k != "full"},
        {**arrays, "full": arrays["full"][:-1]},
        {**arrays, "full": np.where(np.arange(len(arrays["full"])) == 3, np.nan, arrays["full"])},
        {**arrays, "full": -arrays["full"]},
        {**arrays, "neutral": arrays["neutral"][:10]},
        {**arrays, "names": arrays["names"][::-1]},
        {**arrays, "names": np.arange(len(ARKIT_MOUTH_NAMES))},
        {**arrays, "percentile": np.array(20.0)},
        {**arrays, "spread": arrays["spread"].astype(np.int64)},
    ]
    for bad in damaged:
        with pytest.raises(ModelFormatError, match="s1.npz"):
            BlendshapeCalibration.from_arrays(bad, "s1.npz")


def test_bad_shapes_are_refused() -> None:
    cal = BlendshapeCalibration.fit(training_shapes(np.random.default_rng(5), 50), neutral_mouth())
    with pytest.raises(InputShapeError):
        cal.weights(np.zeros((3, 10, 3)))
    bad = np.repeat(neutral_mouth()[None], 2, axis=0)
    bad[1, 4, 1] = np.nan
    with pytest.raises(InputShapeError, match="NaN"):
        cal.weights(bad)
    with pytest.raises(InputShapeError):
        BlendshapeCalibration.fit(bad[:1], neutral_mouth(), percentile=40)
    with pytest.raises(InputShapeError):
        BlendshapeCalibration.fit([], neutral_mouth())


def test_the_four_aus_on_lip_shapes_are_those_of_action_units() -> None:
    s = neutral_mouth()
    open_jaw(s, 1.0)
    au = shape_action_units(np.stack([neutral_mouth(), s]), neutral_mouth())
    assert np.all(au[0] == 0)
    # the inner-lip gap grew by 0.08 E: a fifth of the 0.40 that is a fully open jaw
    assert au[1, AU_NAMES.index("jaw_lowerer")] == pytest.approx(0.08 / 0.40)


# -- real clips --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def s1_shapes(s1_videos: list[Path]) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(id, lip shapes, neutral lip shape, AUs, valid) of three s1 clips."""
    from avlips.features.action_units import action_units, neutral_shape
    from avlips.features.face import FaceTracker, track_faces
    from avlips.features.lip_shape import lip_shapes, neutral_lip_shape
    from avlips.media import read_video

    out = []
    with FaceTracker() as tracker:
        for path in s1_videos[:3]:
            video = read_video(path)
            track = track_faces(video.frames, times=video.times, tracker=tracker, source=str(path))
            neutral = neutral_shape(track, 5)
            lip_neutral = neutral_lip_shape(neutral)
            out.append((path.stem, lip_shapes(track, fill=lip_neutral), lip_neutral, action_units(track, neutral),
                        track.valid))  # fmt: skip
    return out


@pytest.mark.realdata
def test_jaw_open_follows_the_jaw_lowerer_on_another_clip(
    s1_shapes: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
) -> None:
    (_, shapes, neutral, _, valid), *others = s1_shapes
    cal = BlendshapeCalibration.fit(shapes[valid], neutral)
    for clip, other, other_neutral, au, ok in others:
        rebased = other - other_neutral + neutral  # on the calibration's neutral, as a model predicts shapes
        w = cal.weights(rebased)[ok]
        r = np.corrcoef(w[:, IDX["jawOpen"]], au[ok, AU_NAMES.index("jaw_lowerer")])[0, 1]
        print(f"\n{clip}: r(jawOpen, jaw lowerer) = {r:.3f}; weight ranges (p2-p98): "
              + ", ".join(f"{n} {np.percentile(w[:, i], 2):.2f}-{np.percentile(w[:, i], 98):.2f}"
                          for i, n in enumerate(ARKIT_MOUTH_NAMES)))  # fmt: skip
        assert r > 0.8, (clip, r)
        assert w[:, IDX["jawOpen"]].max() > 0.5  # speech opens the jaw well into the weight's range
        assert np.percentile(w[:, IDX["jawLeft"]], 98) < 0.5  # GRID's speaker does not slide the jaw
        np.testing.assert_allclose(shape_action_units(other, other_neutral)[ok], au[ok], atol=1e-12)
