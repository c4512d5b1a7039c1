"""Pauses in speech (Rhubarb's X): the pause level fitted on a speaker's frames, runs of quiet frames, and times."""

from __future__ import annotations

import numpy as np
import pytest

from avlips.errors import InputShapeError
from avlips.pauses import (
    MAX_GAP,
    MIN_ACTIVITY,
    MIN_PAUSE,
    fit_pause_level,
    pause_frames,
    pauses_at,
    recording_pause_level,
)

RATE = 100.0


def test_the_pause_level_splits_quiet_from_speech_frames() -> None:
    rng = np.random.default_rng(0)
    quiet, loud = rng.normal(-380, 15, 3000), rng.normal(-200, 30, 2000)
    level = fit_pause_level([quiet[:1000], np.concatenate([loud, quiet[1000:]])])
    assert level is not None and -345 < level < -260
    assert np.mean(quiet < level) > 0.99 and np.mean(loud > level) > 0.99


def test_no_level_where_the_frames_show_no_pauses() -> None:
    rng = np.random.default_rng(1)
    assert fit_pause_level([rng.normal(-200, 40, 4000)]) is None  # speech only: one class
    assert fit_pause_level([np.full(100, -300.0)]) is None
    # digital silence: the frames at the floor, differing by rounding (numpy cannot even bin them)
    assert fit_pause_level([np.full(100, -2000.0) + 1e-13 * np.arange(100)]) is None
    assert fit_pause_level([]) is None
    assert fit_pause_level([np.array([np.nan, np.inf])]) is None


def test_each_recording_splits_on_its_own_level_and_a_one_class_one_on_the_speakers() -> None:
    rng = np.random.default_rng(2)
    c0 = np.concatenate([rng.normal(-380, 15, 300), rng.normal(-200, 30, 400), rng.normal(-380, 15, 300)])
    speaker = fit_pause_level([c0])
    assert speaker is not None
    quieter = c0 - 20 * np.sqrt(40)  # the same recording 20 dB quieter: every frame below the speaker's level
    level = recording_pause_level(quieter, speaker)
    assert level == pytest.approx(speaker - 20 * np.sqrt(40), abs=15)
    np.testing.assert_array_equal(pause_frames(quieter, level, RATE), pause_frames(c0, speaker, RATE))
    speech = rng.normal(-200, 30, 500)
    assert recording_pause_level(speech, speaker) == speaker and not pause_frames(speech, speaker, RATE).any()
    silence = rng.normal(-380, 15, 500)
    assert recording_pause_level(silence, speaker) == speaker and pause_frames(silence, speaker, RATE).all()


def test_only_runs_of_quiet_frames_at_least_the_minimum_pause_are_pauses() -> None:
    n = int(MIN_PAUSE * RATE)
    c0 = np.concatenate([np.full(30, -400.0), np.full(30, -100.0), np.full(n - 1, -400.0), np.full(30, -100.0),
                         np.full(n, -400.0)])  # fmt: skip
    p = pause_frames(c0, -300.0, RATE)
    assert not p[: 60 + n - 1].any() and p[-n:].all() and p.sum() == n
    assert pause_frames(c0, -300.0, RATE, min_pause=0.0)[60 : 60 + n - 1].all()
    with pytest.raises(InputShapeError, match="one value per frame"):
        pause_frames(c0[:, None], -300.0, RATE)
    with pytest.raises(InputShapeError, match="finite"):
        pause_frames(c0, float("nan"), RATE)


def test_short_bursts_and_gaps_are_rhubarbs_voice_activity() -> None:
    n = int(MIN_PAUSE * RATE)
    c0 = np.full(3 * n, -400.0)
    c0[n : n + int(MIN_ACTIVITY * RATE) - 1] = -100.0  # a click: shorter than any sound Rhubarb keeps
    c0[2 * n] = np.nan  # NaN is not quiet, and alone it is a click too
    assert pause_frames(c0, -300.0, RATE).all()
    speech = np.full(3 * n, -100.0)
    speech[n : n + int(MAX_GAP * RATE)] = -400.0  # a stop closure inside speech: filled
    assert not pause_frames(speech, -300.0, RATE, min_pause=0.0).any()
    speech[:5] = -400.0  # quiet at the recording's start is not a gap in speech
    assert pause_frames(speech, -300.0, RATE, min_pause=0.0)[:5].all()
    # clicks in a pause, each too short to keep and closer together than a gap Rhubarb fills: still one pause (a
    # voice detector flags none of them; filled first, they would join into a sound long enough to keep)
    clicks = np.full(3 * n, -400.0)
    for k in range(n, 2 * n, int(0.06 * RATE)):
        clicks[k : k + 2] = -100.0
    assert pause_frames(clicks, -300.0, RATE).all()


def test_pauses_at_video_times_take_the_nearest_audio_frame() -> None:
    frames = np.zeros(100, bool)
    frames[40:60] = True
    times = np.array([-0.1, 0.394, 0.396, 0.59, 0.6, 0.99, 5.0])
    np.testing.assert_array_equal(pauses_at(frames, RATE, times), [False, False, True, True, False, False, False])
