"""Rhubarb mouth cues and Oculus visemes from ARKit weights: the rules, the cue timeline, and real GRID clips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from avlips.blendshapes import ARKIT_MOUTH_NAMES
from avlips.errors import InputShapeError
from avlips.visemes import (
    OCULUS_VISEMES,
    RHUBARB_SHAPES,
    MouthCue,
    cues_at,
    cues_from_frames,
    frame_shapes,
    oculus_visemes,
    rhubarb_cues,
)

IDX = {n: i for i, n in enumerate(ARKIT_MOUTH_NAMES)}
FPS = 25


def pose(**named: float) -> np.ndarray:
    w = np.zeros(len(ARKIT_MOUTH_NAMES))
    for name, value in named.items():
        w[IDX[name]] = value
    return w


POSES = {
    "X": pose(),
    "A": pose(mouthPressLeft=0.9, mouthPressRight=0.9),
    "B": pose(jawOpen=0.2, mouthStretchLeft=0.3, mouthStretchRight=0.3),
    "C": pose(jawOpen=0.45, mouthStretchLeft=0.2, mouthStretchRight=0.2),
    "D": pose(jawOpen=0.9),
    "E": pose(jawOpen=0.4, mouthFunnel=0.7),
    "F": pose(jawOpen=0.15, mouthPucker=1.0),
    "G": pose(jawOpen=0.1, mouthRollLower=0.9),
}


def held(*runs: tuple[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """Weights holding each pose for its number of frames, and their times."""
    w = np.concatenate([np.repeat(POSES[p][None], n, axis=0) for p, n in runs])
    return w, np.arange(len(w)) / FPS


@pytest.mark.parametrize("shape", list(POSES))
def test_each_pose_gives_its_rhubarb_shape(shape: str) -> None:
    w, t = held((shape, 10))
    assert set(frame_shapes(w, t).tolist()) == {shape}


def test_extended_shapes_left_out_become_rhubarbs_basic_shapes() -> None:
    w, t = held(("X", 5), ("G", 5), ("C", 5))
    assert "".join(frame_shapes(w, t, extended_shapes="").tolist()) == "A" * 10 + "C" * 5
    assert "".join(frame_shapes(w, t, extended_shapes="X").tolist()) == "X" * 5 + "A" * 5 + "C" * 5
    cues = rhubarb_cues(w, t, extended_shapes="")
    assert {c.value for c in cues} <= set("ABCDEF")
    for bad in ("Q", "GG", "A"):
        with pytest.raises(InputShapeError, match="extended"):
            frame_shapes(w, t, extended_shapes=bad)


def test_a_one_frame_blip_does_not_make_a_cue_and_jitter_does_not_flicker() -> None:
    w, t = held(("C", 10), ("D", 1), ("C", 10))
    assert set(frame_shapes(w, t).tolist()) == {"C"}  # 40 ms < the 80 ms minimum
    w2, t2 = held(("C", 10), ("D", 3), ("C", 10))
    assert "".join(frame_shapes(w2, t2).tolist()) == "C" * 10 + "D" * 3 + "C" * 10  # held long enough: kept, in place
    # half-way between B and C, noise alone: the hysteresis holds one shape
    mid = 0.5 * (POSES["B"] + POSES["C"])
    noisy = mid + np.random.default_rng(0).normal(0, 0.01, (100, len(mid)))
    shapes = frame_shapes(np.clip(noisy, 0, 1), np.arange(100) / FPS)
    switches = int(np.count_nonzero(shapes[1:] != shapes[:-1]))
    raw = frame_shapes(np.clip(noisy, 0, 1), np.arange(100) / FPS, hysteresis=0, min_duration=0)
    assert switches <= 2 < int(np.count_nonzero(raw[1:] != raw[:-1]))


def test_cues_cover_the_recording_in_centiseconds_with_runs_merged() -> None:
    w, t = held(("X", 8), ("D", 5), ("D", 2), ("A", 6))
    cues = rhubarb_cues(w, t, duration=0.8449)
    assert [c.value for c in cues] == ["X", "D", "A"]
    assert cues[0].start == 0 and cues[-1].end == 0.84  # truncated to centiseconds, as Rhubarb's duration
    assert all(a.end == b.start for a, b in zip(cues[:-1], cues[1:], strict=False))
    assert cues[1] == MouthCue(0.30, 0.58, "D")  # frame 8 at 0.32 s starts half-way after frame 7
    assert all(round(c.start * 100) == pytest.approx(c.start * 100, abs=1e-9) for c in cues)
    np.testing.assert_array_equal(cues_at(cues, t), frame_shapes(w, t))
    assert cues_from_frames(np.array([], dtype="<U1"), np.array([])) == [MouthCue(0.0, 0.0, "X")]


def test_bad_inputs_are_refused() -> None:
    w, t = held(("C", 4))
    with pytest.raises(InputShapeError):
        rhubarb_cues(w, t[::-1])
    with pytest.raises(InputShapeError):
        rhubarb_cues(w[:, :5], t)
    with pytest.raises(InputShapeError, match="need"):
        oculus_visemes(w[:, :3], ARKIT_MOUTH_NAMES[:3])
    with pytest.raises(InputShapeError, match="NaN"):
        oculus_visemes(np.full_like(w, np.nan))


@pytest.mark.parametrize(
    ("shape", "viseme"), [("X", "sil"), ("A", "PP"), ("D", "aa"), ("F", "ou"), ("G", "FF"), ("E", "oh")]
)
def test_oculus_visemes_sum_to_one_and_peak_where_expected(shape: str, viseme: str) -> None:
    v = oculus_visemes(POSES[shape][None])
    assert v.shape == (1, len(OCULUS_VISEMES)) and v.min() >= 0 and v.sum() == pytest.approx(1.0)
    assert OCULUS_VISEMES[int(v.argmax())] == viseme


def test_pauses_alone_are_x_and_x_is_chosen_nowhere_else() -> None:
    w, t = held(("X", 10), ("C", 10), ("X", 10), ("D", 10))
    pauses = np.zeros(len(t), bool)
    pauses[:10] = True  # the neutral lips of frames 20-29 are in speech: not idle
    shapes = "".join(frame_shapes(w, t, pauses=pauses).tolist())
    assert shapes[:10] == "X" * 10 and "X" not in shapes[10:] and shapes[10:20] == "C" * 10
    assert shapes[20:30] in ("A" * 10, "B" * 10, "C" * 10)  # the nearest of the speech shapes, held
    everywhere = np.ones(len(t), bool)
    assert set(frame_shapes(w, t, pauses=everywhere).tolist()) == {"X"}
    assert set(frame_shapes(w, t, pauses=everywhere, extended_shapes="GH").tolist()) == {"A"}  # X's basic shape
    cues = rhubarb_cues(w, t, pauses=pauses)
    assert cues[0] == MouthCue(0.0, 0.38, "X")
    # a shape that a pause cuts shorter than the minimum duration (80 ms, 2 frames) takes its other neighbour's
    w2, t2 = held(("C", 10), ("D", 6), ("X", 10))
    cut = np.zeros(len(t2), bool)
    cut[11:] = True  # the pause starts one frame into the run of C... and D is in it
    assert "".join(frame_shapes(w2, t2, pauses=cut).tolist()) == "C" * 11 + "X" * 15
    cut[:] = False
    cut[1:] = True  # one frame of C at the recording's start, then the pause: X
    assert set(frame_shapes(w2, t2, pauses=cut).tolist()) == {"X"}
    cut[:] = False
    cut[:9] = True
    cut[10:] = True  # one speech frame between two pauses: X
    assert set(frame_shapes(w2, t2, pauses=cut).tolist()) == {"X"}
    for bad in (np.zeros(len(t) - 1, bool), np.zeros(len(t)), np.zeros((len(t), 1), bool)):
        with pytest.raises(InputShapeError, match="pauses"):
            frame_shapes(w, t, pauses=bad)


# -- real clips --------------------------------------------------------------------------------------------------


def speech_mask(grid_dir: Path, clip: str, times: np.ndarray) -> np.ndarray:
    """Frames inside a spoken word of the clip's alignment (times in 1/25000 s)."""
    mask = np.zeros(len(times), bool)
    for line in (grid_dir / "s1" / "align" / f"{clip}.align").read_text().splitlines():
        start, end, word = line.split()
        if word not in ("sil", "sp"):
            mask |= (times >= int(start) / 25000) & (times < int(end) / 25000)
    return mask


@pytest.mark.realdata
def test_cues_of_real_speech_are_not_all_idle(grid_dir: Path, s1_videos: list[Path]) -> None:
    from avlips.blendshapes import BlendshapeCalibration
    from avlips.features.action_units import neutral_shape
    from avlips.features.face import FaceTracker, track_faces
    from avlips.features.lip_shape import lip_shapes, neutral_lip_shape
    from avlips.media import read_video

    clips = []
    with FaceTracker() as tracker:
        for path in s1_videos[:4]:
            video = read_video(path)
            track = track_faces(video.frames, times=video.times, tracker=tracker, source=str(path))
            neutral = neutral_lip_shape(neutral_shape(track, 5))
            times = video.times - video.times[0]
            clips.append((path.stem, lip_shapes(track, fill=neutral), neutral, track.valid, times))
    train, test = clips[:2], clips[2:]
    neutral = np.mean([c[2] for c in train], axis=0)
    cal = BlendshapeCalibration.fit([(s - n + neutral)[ok] for _, s, n, ok, _ in train], neutral)
    for clip, shapes, own, _, times in test:
        weights = cal.weights(shapes - own + neutral)
        cues = rhubarb_cues(weights, times, duration=times[-1] + 0.04)
        shapes_at = cues_at(cues, times)
        spoken = speech_mask(grid_dir, clip, times)
        counts = {s: int(np.count_nonzero(shapes_at[spoken] == s)) for s in RHUBARB_SHAPES}
        print(
            f"\n{clip}: {len(cues)} cues; shapes on the {spoken.sum()} speech frames {counts}; "
            f"on the silent ones {np.unique(shapes_at[~spoken], return_counts=True)}"
        )
        assert {c.value for c in cues} <= set(RHUBARB_SHAPES)
        assert np.mean(shapes_at[spoken] == "X") < 0.5, clip
        assert len({s for s, n in counts.items() if n}) >= 3, clip  # speech goes through several mouth shapes
        assert len(cues) < len(times) / 3  # runs, not frames


def test_oculus_silence_is_the_pause() -> None:
    w = np.zeros((6, len(ARKIT_MOUTH_NAMES)))
    w[:, ARKIT_MOUTH_NAMES.index("jawOpen")] = 0.9  # an open mouth: geometrically far from sil
    pauses = np.array([True, True, False, False, False, True])
    v = oculus_visemes(w, pauses=pauses)
    sil = OCULUS_VISEMES.index("sil")
    np.testing.assert_array_equal(v[pauses, sil], 1.0)
    np.testing.assert_allclose(v.sum(axis=1), 1.0)
    assert np.all(v[~pauses, sil] < 0.1)
    np.testing.assert_array_equal(v[~pauses], oculus_visemes(w)[~pauses])  # the other frames by their geometry
    with pytest.raises(InputShapeError, match=r"pauses must be \(6,\) bool"):
        oculus_visemes(w, pauses=pauses[:5])
