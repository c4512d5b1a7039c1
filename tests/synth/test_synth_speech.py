from __future__ import annotations

import numpy as np
import pytest

from avlips.synth.speech import GRID_GRAMMAR, PAUSE, SpeechError, random_sentence, speakable, synthesize


def test_synthesize_gives_audio_and_contiguous_phoneme_timings() -> None:
    s = synthesize("bin blue")
    assert s.sample_rate == 22050
    assert s.samples.dtype == np.float32 and s.samples.ndim == 1
    assert 0.3 < s.duration < 2.0
    assert np.abs(s.samples).max() <= 1.0 and np.abs(s.samples).max() > 0.05
    assert s.starts[0] == 0.0 and s.ends[-1] == pytest.approx(s.duration)
    np.testing.assert_allclose(s.ends[:-1], s.starts[1:])
    assert np.all(s.ends > s.starts)
    words = [p for p in s.phonemes if p != PAUSE]
    assert words[:3] == ["b", "I", "n"] and words[3:6] == ["b", "l", "u:"]
    # Stress marks are gone and no two pauses follow each other.
    assert not any("'" in p or "," in p for p in s.phonemes)
    assert all(not (a == b == PAUSE) for a, b in zip(s.phonemes, s.phonemes[1:], strict=False))


def test_speaking_rate_changes_duration_and_timings_scale() -> None:
    fast = synthesize("place red at f two now", rate=220)
    slow = synthesize("place red at f two now", rate=120)
    assert slow.duration > 1.4 * fast.duration
    assert [p for p in fast.phonemes if p != PAUSE] == [p for p in slow.phonemes if p != PAUSE]


def test_empty_text_is_refused() -> None:
    with pytest.raises(SpeechError, match="empty"):
        synthesize("   ")


def test_unknown_voice_is_refused() -> None:
    with pytest.raises(SpeechError, match="voice"):
        synthesize("hello", voice="no-such-voice-xx")
    assert synthesize("hello").duration > 0  # the engine still works afterwards


def test_random_sentences_follow_the_grid_grammar_and_the_seed() -> None:
    a = [random_sentence(np.random.default_rng(3)) for _ in range(2)]
    assert a[0] == a[1]
    rng = np.random.default_rng(0)
    drawn = {random_sentence(rng) for _ in range(50)}
    assert len(drawn) > 40
    for sentence in drawn:
        words = sentence.split()
        assert len(words) == len(GRID_GRAMMAR)
        assert all(w in choices for w, choices in zip(words, GRID_GRAMMAR, strict=True))


def test_letter_a_is_said_by_name() -> None:
    assert speakable("set red at a now") == "set red at eh now"
    said = [p for p in synthesize(speakable("at a now")).phonemes if p != PAUSE]
    assert "eI" in said and "@" not in said


def test_output_does_not_depend_on_what_was_said_before() -> None:
    # libespeak-ng keeps state between utterances; a fresh library per call makes speech a function of its arguments.
    first = synthesize("set white at h seven please", rate=150, pitch=45)
    synthesize("bin blue by q nine again", rate=200, pitch=70)
    again = synthesize("set white at h seven please", rate=150, pitch=45)
    np.testing.assert_array_equal(first.samples, again.samples)
    np.testing.assert_array_equal(first.starts, again.starts)
    assert first.phonemes == again.phonemes
