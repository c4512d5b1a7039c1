"""The one stopwatch: laps and stages add up into the caller's dicts."""

from __future__ import annotations

import time

import pytest

from avlips.timing import Laps


def test_laps_add_the_time_since_the_previous_lap_and_stages_their_block() -> None:
    seconds: dict[str, float] = {"em": 1.0}
    cpu: dict[str, float] = {}
    laps = Laps(seconds, cpu=cpu, digits=None)
    time.sleep(0.02)
    laps.lap("em")
    assert 1.015 < seconds["em"] < 1.5  # added to what was there
    with laps.stage("busy"):
        sum(i * i for i in range(200_000))  # CPU work
    assert seconds["busy"] > 0 and cpu["busy"] > 0
    with pytest.raises(ValueError), laps.stage("fails"):
        raise ValueError
    assert "fails" in seconds  # a stage that raises is still counted
    rounded = Laps(digits=3)
    rounded.lap("x")
    assert rounded.seconds["x"] == round(rounded.seconds["x"], 3)
