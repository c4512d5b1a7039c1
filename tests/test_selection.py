"""Trajectory-guided sample selection (avlips.selection): the Viterbi optimum, its costs, and streaming."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from avlips.errors import InputShapeError
from avlips.samples import SampleLibrary, encode_crop
from avlips.selection import Lattice, SelectionSettings, StreamingSelector, select_samples


def library(coefs: np.ndarray, recording: np.ndarray, frame: np.ndarray) -> SampleLibrary:
    """A library of the given coefficients (the images are blank: selection reads only the coefficients)."""
    n = len(coefs)
    enc = [encode_crop(np.full((4, 4, 3), 128, np.uint8)) for _ in range(n)]
    offsets = np.concatenate([[0], np.cumsum([len(e) for e in enc])]).astype(np.int64)
    lib = SampleLibrary(
        images=np.concatenate(enc),
        offsets=offsets,
        coefs=np.asarray(coefs, np.float32),
        recording=np.asarray(recording, np.int32),
        frame=np.asarray(frame, np.int32),
        crop_shape=(4, 4),
        fps=25.0,
        ids=[f"r{i}" for i in range(int(np.max(recording)) + 1)],
    )
    lib.validate()
    return lib


def random_library(seed: int = 0, recordings: int = 8, frames: int = 30, dim: int = 5) -> SampleLibrary:
    """Smooth random trajectories, one per recording, as the samples' coefficients."""
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(recordings):
        steps = rng.normal(0, 0.3, (frames, dim))
        parts.append(np.cumsum(steps, axis=0) + rng.normal(0, 1, dim))
    rec = np.repeat(np.arange(recordings), frames)
    frm = np.tile(np.arange(frames), recordings)
    return library(np.concatenate(parts), rec, frm)


def test_a_trajectory_from_the_library_is_its_own_run() -> None:
    lib = random_library()
    run = np.flatnonzero(lib.recording == 3)[4:24]
    sel = select_samples(lib, lib.coefs[run].astype(np.float64))
    np.testing.assert_array_equal(sel.index, run)
    assert not sel.joins.any() and sel.cost == pytest.approx(0.0, abs=1e-6)


def _path_cost(lattice: Lattice, path: tuple[int, ...], y: np.ndarray) -> float:
    p = np.asarray(path)
    cost = float(sum(lattice.target_cost(p[t : t + 1], y[t])[0] for t in range(len(p))))
    return cost + float(sum(lattice.concat_cost(p[t - 1 : t], p[t : t + 1])[0, 0] for t in range(1, len(p))))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_viterbi_finds_the_cheapest_sequence(seed: int) -> None:
    # every sample a candidate: the lattice is complete and Viterbi must match exhaustive search
    rng = np.random.default_rng(seed)
    lib = library(rng.normal(0, 1, (7, 3)), np.array([0, 0, 0, 1, 1, 2, 2]), np.array([0, 1, 2, 0, 1, 0, 1]))
    settings = SelectionSettings(candidates=7, beam=0, join_cost=0.3, continuity=0.5)
    y = rng.normal(0, 1, (4, 3))
    lattice = Lattice(lib, settings)
    best = min(itertools.product(range(7), repeat=4), key=lambda p: _path_cost(lattice, p, y))
    sel = select_samples(lib, y, settings)
    assert _path_cost(lattice, tuple(sel.index), y) == pytest.approx(_path_cost(lattice, best, y))
    assert sel.cost == pytest.approx(_path_cost(lattice, best, y))


def test_join_cost_trades_joins_for_target_distance() -> None:
    lib = random_library(1)
    rng = np.random.default_rng(5)
    y = np.cumsum(rng.normal(0, 0.3, (60, 5)), axis=0)
    free = select_samples(lib, y, SelectionSettings(join_cost=0.0, continuity=0.0))
    # with no concatenation cost each frame takes its nearest sample
    nearest = np.argmin(((lib.coefs[None].astype(float) - y[:, None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(free.index, nearest)
    dear = select_samples(lib, y, SelectionSettings(join_cost=1.0))
    assert dear.joins.sum() < free.joins.sum()
    dist = [float(np.sum((lib.coefs[s.index] - y) ** 2)) for s in (free, dear)]
    assert dist[0] <= dist[1]
    # the beam keeps long runs alive: without it runs are no longer
    nobeam = select_samples(lib, y, SelectionSettings(join_cost=1.0, beam=0))
    assert dear.cost <= nobeam.cost + 1e-9


def test_streaming_with_a_full_lookahead_is_the_offline_selection() -> None:
    lib = random_library(2)
    y = np.cumsum(np.random.default_rng(3).normal(0, 0.3, (50, 5)), axis=0)
    offline = select_samples(lib, y)
    sel = StreamingSelector(lib, lookahead=50)
    got = [sel.push(y[i : i + 7]) for i in range(0, 50, 7)]
    assert sum(len(g) for g in got) == 0
    np.testing.assert_array_equal(sel.flush(), offline.index)


@pytest.mark.parametrize("lookahead", [0, 3, 8])
def test_streaming_decides_each_frame_from_the_frames_up_to_its_lookahead(lookahead: int) -> None:
    lib = random_library(4)
    rng = np.random.default_rng(6)
    y = np.cumsum(rng.normal(0, 0.3, (40, 5)), axis=0)
    other = y.copy()
    other[25:] += rng.normal(0, 2, (15, 5))  # a different future from frame 25 on

    def decided(targets: np.ndarray) -> np.ndarray:
        sel = StreamingSelector(lib, lookahead=lookahead)
        out = [sel.push(targets[t : t + 1]) for t in range(len(targets))]
        assert all(len(o) == (1 if t >= lookahead else 0) for t, o in enumerate(out))
        return np.concatenate([*out, sel.flush()])

    a, b = decided(y), decided(other)
    assert len(a) == 40
    # frames decided before frame 25 arrived (t + lookahead < 25) are the same whatever came after
    np.testing.assert_array_equal(a[: 25 - lookahead], b[: 25 - lookahead])


def test_streaming_cost_approaches_offline_with_lookahead() -> None:
    lib = random_library(7, recordings=12)
    y = np.cumsum(np.random.default_rng(8).normal(0, 0.3, (80, 5)), axis=0)
    lattice = Lattice(lib)
    offline = select_samples(lib, y).cost

    def cost(lookahead: int) -> float:
        sel = StreamingSelector(lib, lookahead=lookahead)
        path = np.concatenate([sel.push(y), sel.flush()])
        return _path_cost(lattice, tuple(path), y)

    assert cost(0) >= offline - 1e-9
    assert cost(12) <= cost(0) + 1e-9
    assert cost(80) == pytest.approx(offline)


def test_bad_inputs_are_refused() -> None:
    lib = random_library()
    with pytest.raises(InputShapeError, match=r"\(T, 5\)"):
        select_samples(lib, np.zeros((3, 4)))
    with pytest.raises(InputShapeError, match="finite"):
        select_samples(lib, np.full((3, 5), np.nan))
    with pytest.raises(InputShapeError):
        SelectionSettings(candidates=0)
    with pytest.raises(InputShapeError):
        SelectionSettings(join_cost=-1.0)
    with pytest.raises(InputShapeError):
        StreamingSelector(lib, lookahead=-1)
    assert len(select_samples(lib, np.zeros((0, 5))).index) == 0


# ------------------------------------------------------------------------------------------------ rendering plan


def two_runs() -> tuple[SampleLibrary, np.ndarray]:
    """Two recordings of 20 frames, far apart, and a trajectory: frames 0-9 of the first, then 10-19 of the second."""
    t = np.arange(20, dtype=float)
    a = np.stack([t, np.zeros(20), np.zeros(20)], axis=1)
    b = np.stack([t, np.full(20, 3.0), np.zeros(20)], axis=1)
    lib = library(np.concatenate([a, b]), np.repeat([0, 1], 20), np.tile(np.arange(20), 2))
    return lib, np.concatenate([a[:10], b[10:]])


def test_the_plan_at_the_library_rate_cross_fades_each_jump() -> None:
    from avlips.render import sample_plan

    lib, traj = two_runs()
    times = np.arange(20) / 25.0
    cut = sample_plan(lib, traj, 25.0, times, crossfade=0)
    assert [i.tolist() for i, _ in cut] == [[k] for k in [*range(10), *range(30, 40)]]
    fade = dict(enumerate(sample_plan(lib, traj, 25.0, times, crossfade=2)))
    for g in (*range(9), *range(11, 20)):  # away from the jump: one sample each
        assert fade[g][0].tolist() == [cut[g][0][0]] and fade[g][1].tolist() == [1.0]
    # frame 9: 3/4 the old run, 1/4 the new sample's previous frame; frame 10: 1/4 the old run's next, 3/4 the new
    assert dict(zip(*fade[9], strict=True)) == pytest.approx({9: 0.75, 29: 0.25})
    assert dict(zip(*fade[10], strict=True)) == pytest.approx({10: 0.25, 30: 0.75})


def test_the_plan_at_another_rate_blends_neighbouring_frames() -> None:
    from avlips.render import sample_plan

    lib, traj = two_runs()
    plan = sample_plan(lib, traj[:8], 25.0, np.arange(14) / 50.0, crossfade=0)
    assert [i.tolist() for i, _ in plan[::2]] == [[k] for k in range(7)]
    for k in range(1, 14, 2):  # half-way between grid frames (k - 1) / 2 and (k + 1) / 2
        assert dict(zip(*plan[k], strict=True)) == pytest.approx({(k - 1) // 2: 0.5, (k + 1) // 2: 0.5})
    for _, w in plan:
        assert w.sum() == pytest.approx(1.0)


def test_the_samples_renderer_paints_the_selected_crop_into_the_frame() -> None:
    from avlips.render import RenderSettings, avatar_target, render_frames

    h, w = 48, 80
    colours = np.array([[200, 40, 40], [40, 200, 40], [40, 40, 200]], dtype=np.uint8)
    enc = [encode_crop(np.tile(c, (h, w, 1))) for c in colours]
    offsets = np.concatenate([[0], np.cumsum([len(e) for e in enc])]).astype(np.int64)
    lib = SampleLibrary(
        images=np.concatenate(enc),
        offsets=offsets,
        coefs=np.eye(3, dtype=np.float32) * 10,
        recording=np.array([0, 1, 2], np.int32),
        frame=np.zeros(3, np.int32),
        crop_shape=(h, w),
        fps=25.0,
        ids=["a", "b", "c"],
    )
    portrait = np.full((240, 320, 3), 128, np.uint8)
    transform = np.array([[1.0, 0.0, -(160 - w / 2)], [0.0, 1.0, -(120 - h / 2)]])  # mouth crop at the centre
    target = avatar_target(portrait, transform, duration=3 / 25, fps=25.0)
    traj = np.repeat(np.eye(3) * 10, 8, axis=0)  # 8 feature frames (200 fps) per video frame: sample 0, 1, 2
    # (each sample alone in its recording: a low continuity weight, so that following the trajectory pays)
    settings = RenderSettings(
        renderer="samples", colour="none", crossfade_frames=0, selection=SelectionSettings(continuity=0.1)
    )
    frames = list(render_frames(None, traj, 200.0, target, settings=settings, samples=lib))  # type: ignore[arg-type]
    for frame, colour in zip(frames, colours, strict=True):
        assert np.abs(frame[120, 160].astype(int) - colour).max() <= 3
        assert np.array_equal(frame[5, 5], portrait[5, 5])  # outside the mask: untouched
    with pytest.raises(InputShapeError, match="sample library"):
        next(render_frames(None, traj, 200.0, target, settings=settings))  # type: ignore[arg-type]


def test_a_gain_widens_the_selected_movement() -> None:
    lib = random_library(9, recordings=12)
    y = 0.5 * np.cumsum(np.random.default_rng(10).normal(0, 0.3, (60, 5)), axis=0)
    spread = {}
    for gain in (1.0, 1.5):
        sel = select_samples(lib, y, SelectionSettings(gain=gain))
        spread[gain] = float(np.std(lib.coefs[sel.index], axis=0).sum())
    assert spread[1.5] > 1.2 * spread[1.0]
    with pytest.raises(InputShapeError, match="gain"):
        SelectionSettings(gain=3.0)
    # streaming scales about the mean so far: with everything pushed before anything is decided it is the offline
    # selection of the targets scaled about their running mean, which stays finite and gives one sample per frame
    stream = StreamingSelector(lib, SelectionSettings(gain=1.5), lookahead=4)
    path = np.concatenate([stream.push(y[:30]), stream.push(y[30:]), stream.flush()])
    assert path.shape == (60,) and np.all((path >= 0) & (path < len(lib)))


def test_animate_widens_the_selection_by_mode() -> None:
    from avlips.animate import SELECTION_GAIN, SELECTION_SHARPEN, render_settings
    from avlips.render import RenderSettings

    assert render_settings(None, "samples", "speech").sharpen == SELECTION_SHARPEN["speech"]
    assert render_settings(None, "samples", "speech+au").sharpen is None  # the renderer's own amount
    # speech alone moves least, so it is widened most
    assert render_settings(None, "samples", "speech").selection.gain == SELECTION_GAIN["speech"]
    assert SELECTION_GAIN["speech"] > render_settings(None, "samples", "speech+au").selection.gain > 1
    assert render_settings(None, "samples", "au").selection.gain == 1.0
    assert render_settings(None, "pca", "speech").renderer == "pca"
    own = RenderSettings(crossfade_frames=0)
    chosen = render_settings(own, "samples", "speech")
    assert chosen.selection.gain == 1.0 and chosen.crossfade_frames == 0 and chosen.renderer == "samples"
    assert chosen.sharpen is None


def test_the_plan_selects_as_select_samples_within_its_lookahead() -> None:
    from avlips.render import iter_sample_plan, resample_trajectory

    lib = random_library(11, recordings=10)
    traj = np.cumsum(np.random.default_rng(12).normal(0, 0.3, (60 * 8, 5)), axis=0) / 8  # 60 frames at 200 fps
    times = np.arange(60) / 25.0
    for gain in (1.0, 1.3):
        settings = SelectionSettings(gain=gain)
        offline = select_samples(lib, resample_trajectory(traj, 200.0, times), settings).index
        plan = iter_sample_plan(lib, traj, 200.0, times, selection=settings, crossfade=0, lookahead=60)
        np.testing.assert_array_equal([int(i[0]) for i, _ in plan], offline)
        # a short look-ahead decides most frames alike, in bounded memory
        short = [int(i[0]) for i, _ in iter_sample_plan(lib, traj, 200.0, times, selection=settings, crossfade=0,
                                                          lookahead=10)]  # fmt: skip
        assert np.mean(np.asarray(short) == offline) > 0.8


def test_deciding_in_batches_keeps_at_least_the_lookahead() -> None:
    lib = random_library(13)
    y = np.cumsum(np.random.default_rng(14).normal(0, 0.3, (45, 5)), axis=0)
    many = StreamingSelector(lib, lookahead=5, batch=4)
    counts = [len(many.push(y[t : t + 1])) for t in range(45)]
    assert counts[:8] == [0] * 8 and counts[8] == 4  # nothing until 5 + 4 wait, then 4 at once
    assert len(many.decided) + len(many.flush()) == 45
    # the first batch is decided from the best path into frame 8, as a selector of those 9 frames decides them
    alone = StreamingSelector(lib, lookahead=9)
    alone.push(y[:9])
    np.testing.assert_array_equal(many.decided[:4], alone.flush()[:4])
    with pytest.raises(InputShapeError):
        StreamingSelector(lib, batch=0)
