from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from avlips.cli import main
from avlips.corpus import UtteranceFeatures
from avlips.errors import FeatureError
from avlips.features.face import track_faces
from avlips.fileio import save_npz
from avlips.media import read_audio, read_video
from avlips.synth.articulation import PARAM_NAMES, PARAM_RANGES
from avlips.synth.corpus import (
    MANIFEST_NAME,
    POSE_NAMES,
    SynthCorpus,
    load_mouth_params,
    make_utterance,
    render_utterance,
    utterance_id,
)
from avlips.synth.face import FRAME_SIZE
from avlips.synth.validate import au_agreement


def test_corpus_files_and_ground_truth(synth_corpus: SynthCorpus) -> None:
    root = synth_corpus.directory
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    assert [u["id"] for u in manifest["utterances"]] == list(synth_corpus.ids)
    assert manifest["seed"] == 0 and manifest["param_names"] == list(PARAM_NAMES)
    for uid, sentence, video in zip(synth_corpus.ids, synth_corpus.sentences, synth_corpus.videos, strict=True):
        assert video == root / f"{uid}.mp4" and uid == utterance_id(int(uid[3:6]), sentence)
        arrays, meta = load_mouth_params(root / f"{uid}.mouth.npz")
        n = arrays["times"].shape[0]
        assert arrays["params"].shape == (n, len(PARAM_NAMES)) and arrays["au_targets"].shape == (n, 4)
        assert arrays["pose"].shape == (n, len(POSE_NAMES))
        for k, name in enumerate(PARAM_NAMES):
            lo, hi = PARAM_RANGES[name]
            assert lo <= arrays["params"][:, k].min() and arrays["params"][:, k].max() <= hi
        jaw = arrays["params"][:, 0]
        assert jaw[:5].max() < 0.05, "clips start with the mouth closed (the neutral frames)"
        assert jaw.max() > 0.3, "speech opens the jaw"
        assert np.abs(arrays["pose"][:, 0]).max() <= 2.0 and np.abs(arrays["pose"][:, 1:]).max() <= 3.0
        assert meta["sentence"] == sentence and meta["id"] == uid
        np.testing.assert_allclose(arrays["times"], np.arange(n) / 25.0)
        # The csv holds the same numbers.
        with open(root / f"{uid}.mouth.csv") as fh:
            rows = list(csv.reader(fh))
        assert rows[0] == ["time", *PARAM_NAMES, *POSE_NAMES] and len(rows) == n + 1
        np.testing.assert_allclose(np.array(rows[1:], float)[:, 1:6], arrays["params"], atol=1e-6)
        lines = (root / f"{uid}.phonemes.tsv").read_text().splitlines()
        assert lines[0] == "start\tend\tphoneme" and len(lines) == len(meta["phonemes"]) + 1
        np.testing.assert_allclose(arrays["phoneme_starts"][1:], arrays["phoneme_ends"][:-1])


def test_video_frames_and_audio_match_the_ground_truth(synth_corpus: SynthCorpus) -> None:
    video_path = synth_corpus.videos[0]
    video = read_video(video_path)
    arrays, meta = load_mouth_params(video_path.with_suffix(".mouth.npz"))
    assert video.frames.shape == (arrays["times"].shape[0], FRAME_SIZE[1], FRAME_SIZE[0], 3)
    assert video.fps == pytest.approx(25.0)
    audio = read_audio(video_path)
    assert audio.duration == pytest.approx(video.duration, abs=0.08)
    # Speech is where the phonemes say: the first (lead) pause is near-silent, the middle is loud.
    sr = audio.sample_rate
    lead_end = float(arrays["phoneme_ends"][0])
    lead = audio.samples[: int(0.8 * lead_end * sr)]
    middle = audio.samples[int(lead_end * sr) : int((lead_end + 0.5) * sr)]
    assert np.sqrt(np.mean(lead**2)) < 0.1 * np.sqrt(np.mean(middle**2))


def test_mediapipe_finds_the_face_in_every_frame(synth_corpus: SynthCorpus) -> None:
    for video_path in synth_corpus.videos[:2]:
        video = read_video(video_path)
        track = track_faces(video.frames, times=video.times, source=str(video_path))
        assert track.detected.all(), f"{video_path}: face missed in {np.flatnonzero(~track.detected)}"


def test_extracted_aus_follow_the_true_mouth_parameters(
    synth_corpus: SynthCorpus, synth_features: list[UtteranceFeatures]
) -> None:
    agreement = au_agreement(synth_features, synth_corpus.directory)
    print("\n" + agreement.report())
    r = agreement.correlations
    assert agreement.n_utterances == len(synth_corpus.ids)
    assert r[1] > 0.9, "AU1 (jaw lowerer) must follow the jaw opening"
    assert r[2] > 0.8, "AU2 (lip stretcher) must follow stretch minus half the rounding"
    assert r[0] > 0.3 and r[3] > 0.3  # weaker: the tracker mixes lip stretch into both (see the README)


def test_generation_is_deterministic_and_independent_of_corpus_size(synth_corpus: SynthCorpus) -> None:
    again = make_utterance(3, seed=0)
    frames = np.stack(list(render_utterance(again)))
    np.testing.assert_array_equal(frames, np.stack(list(render_utterance(make_utterance(3, seed=0)))))
    arrays, meta = load_mouth_params(synth_corpus.directory / f"{synth_corpus.ids[3]}.mouth.npz")
    assert again.id == synth_corpus.ids[3] and again.sentence == meta["sentence"]
    np.testing.assert_array_equal(again.params, arrays["params"])
    np.testing.assert_array_equal(again.pose, arrays["pose"])
    twice = make_utterance(3, seed=0)
    np.testing.assert_array_equal(again.speech.samples, twice.speech.samples)
    other = make_utterance(3, seed=1)
    assert other.sentence != again.sentence or not np.array_equal(other.params, again.params)


def test_a_given_sentence_is_spoken(tmp_path: Path) -> None:
    utt = make_utterance(0, seed=0, sentence="bin blue at a one soon")
    assert utt.id == "syn000_bbaa1s"
    assert utt.speech.phonemes[1:4] == ("b", "I", "n")
    assert utt.n_frames == int(np.floor(utt.speech.duration * 25))


def test_bad_ground_truth_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(FeatureError, match="no such file"):
        load_mouth_params(tmp_path / "missing.mouth.npz")
    bad = tmp_path / "bad.mouth.npz"
    save_npz(
        bad,
        {"params": np.zeros((3, 5)), "au_targets": np.zeros((3, 4)), "pose": np.zeros((2, 3)), "times": np.zeros(3)},
        {"format": "avlips-synth-mouth", "version": 1},
    )
    with pytest.raises(FeatureError, match="pose"):
        load_mouth_params(bad)
    other = tmp_path / "other.npz"
    save_npz(other, {"x": np.zeros(2)}, {"format": "avlips-model", "version": 1})
    with pytest.raises(FeatureError, match="not an avlips"):
        load_mouth_params(other)


@pytest.mark.slow
def test_cli_writes_the_same_files_with_two_workers(
    synth_corpus: SynthCorpus, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "c"
    assert main(["synth-corpus", "-o", str(out), "--utterances", "2", "--seed", "0", "--jobs", "2"]) == 0
    assert "wrote 2 synthetic utterances" in capsys.readouterr().out
    for uid in synth_corpus.ids[:2]:
        for suffix in (".mouth.npz", ".mouth.csv", ".phonemes.tsv"):
            mine, theirs = out / f"{uid}{suffix}", synth_corpus.directory / f"{uid}{suffix}"
            assert mine.read_bytes() == theirs.read_bytes(), f"{uid}{suffix} differs between runs"
        # The frames are rendered identically, but the threaded H.264 encoder may round differently from run to run.
        mine_v, theirs_v = read_video(out / f"{uid}.mp4"), read_video(synth_corpus.directory / f"{uid}.mp4")
        assert mine_v.frames.shape == theirs_v.frames.shape
        assert np.abs(mine_v.frames.astype(int) - theirs_v.frames.astype(int)).mean() < 1.0
        np.testing.assert_allclose(
            read_audio(out / f"{uid}.mp4").samples, read_audio(synth_corpus.directory / f"{uid}.mp4").samples, atol=1e-4
        )
    with pytest.raises(SystemExit):
        main(["synth-corpus", "-o", str(out), "--utterances", "0"])


def test_an_output_that_cannot_be_a_folder_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    assert main(["synth-corpus", "-o", str(blocker / "corpus"), "--utterances", "1", "-q"]) == 1
    err = capsys.readouterr().err
    assert f"{blocker / 'corpus'}: cannot create the folder" in err and "Traceback" not in err
    assert main(["demo", "-o", str(blocker), "-q"]) == 1
    assert f"{blocker}: cannot create the demo's folder" in capsys.readouterr().err
