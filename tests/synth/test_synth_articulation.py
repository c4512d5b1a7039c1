from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avlips.errors import InputShapeError
from avlips.synth.articulation import (
    PARAM_NAMES,
    PARAM_RANGES,
    au_driving_parameters,
    mouth_trajectory,
    phoneme_segments,
)
from avlips.synth.speech import PAUSE

JAW = PARAM_NAMES.index("jaw_open")
ROUND = PARAM_NAMES.index("lip_round")
STRETCH = PARAM_NAMES.index("lip_stretch")


def timed(labels: list[str], durations: list[float]) -> tuple[list[str], np.ndarray, np.ndarray]:
    edges = np.concatenate([[0.0], np.cumsum(durations)])
    return labels, edges[:-1], edges[1:]


def value_at(params: np.ndarray, times: np.ndarray, t: float, k: int) -> float:
    return float(params[int(np.argmin(np.abs(times - t))), k])


def test_long_vowel_reaches_its_target_and_pauses_rest() -> None:
    labels, starts, ends = timed([PAUSE, "a", PAUSE], [0.4, 0.4, 0.4])
    times = np.arange(0, 1.2, 0.01)
    p = mouth_trajectory(labels, starts, ends, times)
    assert p.shape == (times.size, len(PARAM_NAMES))
    assert value_at(p, times, 0.6, JAW) == pytest.approx(0.75, abs=0.05)
    assert value_at(p, times, 0.05, JAW) < 0.02 and value_at(p, times, 1.15, JAW) < 0.02


def test_bilabial_closes_the_mouth_between_open_vowels() -> None:
    labels, starts, ends = timed([PAUSE, "a", "p", "a", PAUSE], [0.3, 0.2, 0.08, 0.2, 0.3])
    times = np.arange(0, 1.08, 0.005)
    p = mouth_trajectory(labels, starts, ends, times)
    centre_p = 0.5 * (starts[2] + ends[2])
    assert value_at(p, times, centre_p, JAW) < 0.15
    assert value_at(p, times, 0.5 * (starts[1] + ends[1]), JAW) > 0.55


def test_weak_consonant_takes_its_neighbours_shape() -> None:
    # /h/ has a weak dominance: between two rounded vowels it stays rounded; /w/ imposes rounding.
    labels, starts, ends = timed([PAUSE, "u:", "h", "u:", PAUSE], [0.3, 0.15, 0.08, 0.15, 0.3])
    times = np.arange(0, 0.98, 0.005)
    p = mouth_trajectory(labels, starts, ends, times)
    assert value_at(p, times, 0.5 * (starts[2] + ends[2]), ROUND) > 0.75
    labels2, s2, e2 = timed([PAUSE, "i:", "w", "i:", PAUSE], [0.3, 0.15, 0.08, 0.15, 0.3])
    q = mouth_trajectory(labels2, s2, e2, times)
    assert value_at(q, times, 0.5 * (s2[2] + e2[2]), ROUND) > 0.6
    stretch_i = value_at(q, times, 0.5 * (s2[1] + e2[1]), STRETCH)
    assert stretch_i > 0.45 and stretch_i > value_at(q, times, 0.5 * (s2[2] + e2[2]), STRETCH) + 0.3


def test_diphthong_glides_between_its_parts() -> None:
    labels, starts, ends = timed([PAUSE, "aU", PAUSE], [0.3, 0.5, 0.3])
    times = np.arange(0, 1.1, 0.005)
    p = mouth_trajectory(labels, starts, ends, times)
    early, late = value_at(p, times, 0.4, JAW), value_at(p, times, 0.72, JAW)
    assert early > late + 0.2
    assert value_at(p, times, 0.72, ROUND) > value_at(p, times, 0.4, ROUND) + 0.3
    assert [s.label for s in phoneme_segments(labels, starts, ends)] == [PAUSE, "aU", "aU", PAUSE]


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.sampled_from(["a", "p", "i:", "u:", "s", "w", "h", "zz?", PAUSE, "aI", "f"]), min_size=1, max_size=12),
    st.integers(0, 2**31 - 1),
)
def test_any_sequence_stays_in_range_and_is_deterministic(labels: list[str], seed: int) -> None:
    rng = np.random.default_rng(seed)
    durations = list(rng.uniform(0.02, 0.3, size=len(labels)))
    names, starts, ends = timed(labels, durations)
    times = np.arange(0, ends[-1], 0.04)
    p = mouth_trajectory(names, starts, ends, times, rng=np.random.default_rng(seed))
    q = mouth_trajectory(names, starts, ends, times, rng=np.random.default_rng(seed))
    np.testing.assert_array_equal(p, q)
    assert np.all(np.isfinite(p))
    for k, name in enumerate(PARAM_NAMES):
        lo, hi = PARAM_RANGES[name]
        assert np.all((p[:, k] >= lo) & (p[:, k] <= hi))


def test_variability_changes_the_trajectory_only_with_a_generator() -> None:
    labels, starts, ends = timed([PAUSE, "a", "s", "u:", PAUSE], [0.2, 0.2, 0.1, 0.2, 0.2])
    times = np.arange(0, 0.9, 0.04)
    base = mouth_trajectory(labels, starts, ends, times)
    varied = mouth_trajectory(labels, starts, ends, times, rng=np.random.default_rng(1))
    off = mouth_trajectory(labels, starts, ends, times, rng=np.random.default_rng(1), variability=0.0)
    assert np.abs(varied - base).max() > 0.01
    np.testing.assert_array_equal(off, base)


def test_au_driving_parameters_columns() -> None:
    p = np.array([[0.5, 0.8, 0.2, 0.3, -0.4]])
    au = au_driving_parameters(p)
    np.testing.assert_allclose(au, [[0.3, 0.5, 0.8 - 0.1, -0.4]])
    with pytest.raises(InputShapeError):
        au_driving_parameters(np.zeros((3, 4)))


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(InputShapeError):
        mouth_trajectory(["a"], np.array([0.0, 0.1]), np.array([0.1]), np.arange(3) / 25)
    with pytest.raises(InputShapeError):
        mouth_trajectory(["a"], np.array([0.1]), np.array([0.1]), np.arange(3) / 25)
    with pytest.raises(InputShapeError):
        mouth_trajectory(["a"], np.array([0.0]), np.array([0.1]), np.zeros((2, 2)))
