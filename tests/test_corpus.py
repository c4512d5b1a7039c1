"""Corpus extraction: the cache, failures, damaged media, worker processes, the manifest, loading and the clock."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from avlips.cli import main
from avlips.corpus import (
    FEATURES_VERSION,
    AlignedStreams,
    ExtractSummary,
    Recording,
    UtteranceFeatures,
    aligned_streams,
    extract_corpus,
    extract_recording,
    find_recordings,
    load_features_dir,
    read_manifest,
)
from avlips.errors import FeatureError, MediaError
from avlips.features.audio import mfcc
from avlips.features.config import FeatureConfig
from avlips.features.lip_shape import N_SHAPE_POINTS, column
from avlips.fileio import load_npz, save_npz
from avlips.media import Audio, read_audio, read_video, write_video

CONFIG = FeatureConfig()
GOOD = ("good/bbaf2n", "good/bbaf4p", "good/s30_bwwy5n")
BAD = ("bad/truncated", "bad/silent", "bad/notmedia", "bad/noface")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory, s1_videos: list[Path], grid_dir: Path) -> Path:
    """Copies of two s1 clips and one s30 clip with its .wav, and four bad recordings."""
    root = tmp_path_factory.mktemp("corpus")
    good, bad = root / "good", root / "bad"
    good.mkdir()
    bad.mkdir()
    by_name = {p.stem: p for p in s1_videos}
    for name in ("bbaf2n", "bbaf4p"):
        shutil.copy(by_name[name], good / f"{name}.mpg")
    others = grid_dir / "others" / "video"
    for suffix in (".mpg", ".wav"):
        shutil.copy(others / f"s30_bwwy5n{suffix}", good / f"s30_bwwy5n{suffix}")
    data = by_name["bbaf2n"].read_bytes()
    (bad / "truncated.mpg").write_bytes(data[: len(data) // 2])
    write_video(bad / "silent.mp4", read_video(by_name["bbaf2n"]).frames[:20], 25)
    (bad / "notmedia.mp4").write_text("not a video\n" * 50)
    tone = (0.3 * np.sin(np.arange(16000) / 3)).astype(np.float32)
    write_video(bad / "noface.mp4", np.full((25, 96, 128, 3), 120, np.uint8), 25, audio=Audio(tone, 16000))
    (root / ".hidden.mpg").write_bytes(data)  # hidden files are not recordings
    return root


@pytest.fixture(scope="module")
def extracted(corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, ExtractSummary]:
    out = tmp_path_factory.mktemp("features")
    return out, extract_corpus(corpus, out, config=CONFIG, jobs=1, quiet=True)


# -- finding recordings --------------------------------------------------------------------------------------------


def test_find_recordings(corpus: Path) -> None:
    recs = {r.id: r for r in find_recordings(corpus)}
    assert sorted(recs) == sorted(GOOD + BAD)
    assert recs["good/s30_bwwy5n"].audio == corpus / "good" / "s30_bwwy5n.wav"
    assert recs["good/bbaf2n"].audio is None
    assert recs["good/bbaf2n"].video == corpus / "good" / "bbaf2n.mpg"


def test_find_recordings_keeps_ids_unique(tmp_path: Path) -> None:
    (tmp_path / "a.mpg").write_bytes(b"x")
    (tmp_path / "a.mp4").write_bytes(b"x")
    (tmp_path / "b.avi").write_bytes(b"x")
    assert sorted(r.id for r in find_recordings(tmp_path)) == ["a.mp4", "a.mpg", "b"]


def test_one_file_under_two_names_is_extracted_once(tmp_path: Path) -> None:
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    (corpus / "a.mpg").write_bytes(b"not media")  # (fails fast: what matters is which recordings are tried)
    (corpus / "link.mpg").symlink_to(corpus / "a.mpg")
    os.link(corpus / "a.mpg", corpus / "hard.mpg")
    summary = extract_corpus(corpus, tmp_path / "out", config=CONFIG, jobs=1, quiet=True)
    assert [u.id for u in summary.utterances] == ["a"]  # trained on once, not three times
    assert [n for n in summary.notes if "2 recording(s) are another one's file" in n and "link (= a)" in n]


@pytest.mark.realdata
def test_another_corpus_into_the_same_folder_says_which_files_it_replaces(
    s1_videos: list[Path], tmp_path: Path
) -> None:
    first, second = tmp_path / "a", tmp_path / "b"
    for corpus, clip in ((first, s1_videos[0]), (second, s1_videos[1])):
        corpus.mkdir()
        shutil.copy(clip, corpus / "take1.mpg")  # one name, two recordings
    extract_corpus(first, tmp_path / "out", config=CONFIG, jobs=1, quiet=True)
    again = extract_corpus(first, tmp_path / "out", config=CONFIG, jobs=1, quiet=True)
    assert not [n for n in again.notes if "is replaced by" in n]  # the same recording: cached, nothing to say
    moved = tmp_path / "a-moved"
    first.rename(moved)  # the same recording in a folder of another name: not another recording
    assert not [n for n in extract_corpus(moved, tmp_path / "out", config=CONFIG, jobs=1, quiet=True).notes
                if "is replaced by" in n]  # fmt: skip
    other = extract_corpus(second, tmp_path / "out", config=CONFIG, jobs=1, quiet=True)
    assert [n for n in other.notes if n.startswith(f"take1.npz was extracted from {(moved / 'take1.mpg').resolve()}")]


def test_empty_or_missing_folder(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("no videos here")
    (tmp_path / "speech.wav").write_bytes(b"")
    with pytest.raises(MediaError, match=rf"{tmp_path}: no recordings found") as found:
        find_recordings(tmp_path)
    assert ".mp4" in str(found.value) and "only files with the suffixes .txt, .wav" in str(found.value)
    with pytest.raises(MediaError, match="no recordings found"):
        extract_corpus(tmp_path, tmp_path / "out", config=CONFIG, quiet=True)
    assert not (tmp_path / "out").exists()
    with pytest.raises(MediaError, match="no such folder"):
        find_recordings(tmp_path / "missing")
    (tmp_path / "clip.mpg").write_bytes(b"")
    with pytest.raises(MediaError, match="clip.mpg: a file, not a folder: give the folder of the recordings"):
        find_recordings(tmp_path / "clip.mpg")


def test_a_features_folder_that_cannot_be_made_is_one_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    (corpus / "clip.mpg").write_text("not a video")
    (tmp_path / "afile").write_text("a file, not a folder")
    with pytest.raises(MediaError, match=r"afile/features: cannot create the features folder"):
        extract_corpus(corpus, tmp_path / "afile" / "features", config=CONFIG, quiet=True)
    assert main(["extract", str(corpus), "-o", str(tmp_path / "afile" / "features"), "-q"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "afile/features" in err[0] and "Traceback" not in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "corpus"]


# -- extraction ------------------------------------------------------------------------------------------------------


def test_summary_reports_every_failure_by_name(extracted: tuple[Path, ExtractSummary]) -> None:
    out, summary = extracted
    assert not summary.ok
    assert summary.count("extracted") == 3 and summary.count("failed") == 4
    errors = {u.id: u.error or "" for u in summary.failures}
    assert sorted(errors) == sorted(BAD)
    assert "truncated.mpg" in errors["bad/truncated"] and "truncated" in errors["bad/truncated"]
    assert "silent.mp4" in errors["bad/silent"] and "no audio" in errors["bad/silent"]
    assert "notmedia.mp4" in errors["bad/notmedia"] and "not a media file" in errors["bad/notmedia"]
    assert "noface.mp4" in errors["bad/noface"] and "tracked in only 0 of 25 frames" in errors["bad/noface"]
    report = summary.report()
    for uid in BAD:
        assert uid in report
    for u in summary.failures:  # one line per failure, naming its file once
        (line,) = [line for line in report.splitlines() if line.startswith(f"failed: {u.id}")]
        assert line.count(Path(u.source).name) == 1, line
    assert "3 extracted" in report and "4 failed" in report
    assert summary.video_frames == 75 * 3
    assert set(summary.timings) == set(summary.cpu_timings) == {"decode", "mfcc", "tracking", "aus", "crops", "write"}
    assert 0 < summary.cpu_timings["tracking"] and summary.timings["tracking"] > 0


def test_manifest_and_no_partial_files(extracted: tuple[Path, ExtractSummary]) -> None:
    out, summary = extracted
    manifest = read_manifest(out)
    entries = {e["id"]: e for e in manifest["utterances"]}
    assert sorted(entries) == sorted(GOOD + BAD)
    assert manifest["config"] == CONFIG.to_dict()
    for uid in GOOD:
        assert entries[uid]["status"] == "extracted" and entries[uid]["error"] is None
        assert (out / entries[uid]["file"]).is_file()
    for uid in BAD:
        assert entries[uid]["status"] == "failed" and entries[uid]["error"]
        assert not (out / f"{uid}.npz").exists()
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert files == sorted([f"{uid}.npz" for uid in GOOD] + ["manifest.json"])


def test_features_of_a_grid_clip(extracted: tuple[Path, ExtractSummary], corpus: Path) -> None:
    out, _ = extracted
    utt = UtteranceFeatures.load(out / "good" / "bbaf2n.npz")
    assert utt.id == "good/bbaf2n" and utt.source == str(corpus / "good" / "bbaf2n.mpg") and utt.audio_source == ""
    assert utt.mfcc.shape == (596, 13)
    assert utt.au.shape == (75, 4) and utt.face_valid.shape == (75,)
    assert utt.face_valid.all()  # the face is tracked in every frame of the s1 clips
    assert utt.mouth.shape == (75, 48, 80, 3) and utt.mouth.dtype == np.uint8
    np.testing.assert_allclose(utt.video_times, np.arange(75) / 25, atol=1e-9)
    assert utt.fps == 25.0 and utt.config == CONFIG
    np.testing.assert_array_equal(utt.mfcc, mfcc(read_audio(corpus / "good" / "bbaf2n.mpg"), CONFIG))
    # the lip shape: pose-normalised lips and jaw in outer eye-corner units; the mouth opens during speech
    assert utt.lip_shape is not None and utt.lip_neutral is not None
    assert utt.lip_shape.shape == (75, N_SHAPE_POINTS, 3) and utt.lip_neutral.shape == (N_SHAPE_POINTS, 3)
    width = np.linalg.norm(utt.lip_neutral[column(61)] - utt.lip_neutral[column(291)])
    assert 0.4 < width < 0.8  # a resting mouth is about 0.6 eye-corner distances wide
    gap = utt.lip_shape[:, column(14), 1] - utt.lip_shape[:, column(13), 1]
    assert gap.max() - gap.min() > 0.05 and np.corrcoef(gap, utt.au[:, 1])[0, 1] > 0.99  # the jaw-lowerer's own gap
    s30 = UtteranceFeatures.load(out / "good" / "s30_bwwy5n.npz")
    assert s30.audio_source == str(corpus / "good" / "s30_bwwy5n.wav")
    assert s30.mfcc.shape == (601, 13)  # the .wav (3.00 s at 16 kHz), not the video's track (2.98 s)


def test_reextraction_reproduces_identical_features(extracted: tuple[Path, ExtractSummary], corpus: Path) -> None:
    out, _ = extracted
    stored = UtteranceFeatures.load(out / "good" / "bbaf4p.npz")
    again = extract_recording(corpus / "good" / "bbaf4p.mpg", config=CONFIG, utt_id="good/bbaf4p")
    for name in ("mfcc", "au", "face_valid", "mouth", "video_times", "mouth_transforms", "lip_shape", "lip_neutral"):
        np.testing.assert_array_equal(getattr(again, name), getattr(stored, name), err_msg=name)
    assert again.stamps == stored.stamps


def test_cache_is_skipped_when_up_to_date(extracted: tuple[Path, ExtractSummary], corpus: Path) -> None:
    out, _ = extracted
    before = {uid: (out / f"{uid}.npz").stat().st_mtime_ns for uid in GOOD}
    second = extract_corpus(corpus, out, config=CONFIG, jobs=1, quiet=True)
    assert {u.id: u.status for u in second.utterances if u.id in GOOD} == dict.fromkeys(GOOD, "cached")
    assert {uid: (out / f"{uid}.npz").stat().st_mtime_ns for uid in GOOD} == before
    assert second.count("failed") == 4
    # A changed source (its modification time) is extracted again; the others stay cached.
    src = corpus / "good" / "bbaf4p.mpg"
    st = src.stat()
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))
    third = extract_corpus(corpus, out, config=CONFIG, jobs=1, quiet=True)
    status = {u.id: u.status for u in third.utterances}
    assert status["good/bbaf4p"] == "extracted"
    assert status["good/bbaf2n"] == status["good/s30_bwwy5n"] == "cached"
    assert not [n for n in third.notes if "not from this corpus" in n]
    # a feature file another extraction left in the folder: train and score would read it, so it is noted
    (out / "elsewhere").mkdir(exist_ok=True)
    shutil.copy(out / "good" / "bbaf2n.npz", out / "elsewhere" / "x.npz")
    fourth = extract_corpus(corpus, out, config=CONFIG, jobs=1, quiet=True)
    assert [n for n in fourth.notes if "1 feature file(s) not from this corpus (elsewhere/x.npz)" in n], fourth.notes
    (out / "elsewhere" / "x.npz").unlink()


def test_other_settings_are_extracted_again_and_not_mixed(
    extracted: tuple[Path, ExtractSummary], corpus: Path, tmp_path: Path
) -> None:
    out, _ = extracted
    for uid in GOOD[:2]:
        (tmp_path / "good").mkdir(exist_ok=True)
        shutil.copy(out / f"{uid}.npz", tmp_path / f"{uid}.npz")
    other = dataclasses.replace(CONFIG, n_mels=32)
    recs = [r for r in find_recordings(corpus) if r.id == "good/bbaf2n"]
    summary = extract_corpus(corpus, tmp_path, config=other, quiet=True, recordings=recs)
    assert [u.status for u in summary.utterances] == ["extracted"]
    assert UtteranceFeatures.load(tmp_path / "good" / "bbaf2n.npz").config == other
    with pytest.raises(FeatureError, match=r"bbaf\S*\.npz: made with other feature settings.*n_mels"):
        load_features_dir(tmp_path)


@pytest.mark.slow
def test_two_jobs_give_the_same_features(
    extracted: tuple[Path, ExtractSummary], corpus: Path, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    out, _ = extracted
    recs = [r for r in find_recordings(corpus) if r.id in GOOD[:2]] + [
        Recording("bad/notmedia", corpus / "bad" / "notmedia.mp4")
    ]
    summary = extract_corpus(corpus, tmp_path, config=CONFIG, jobs=2, quiet=True, recordings=recs)
    # the workers' native logging (mediapipe) does not reach the user's terminal
    assert "inference_feedback_manager" not in capfd.readouterr().err
    assert summary.jobs == 2 and summary.count("extracted") == 2
    assert [u.id for u in summary.failures] == ["bad/notmedia"]
    for uid in GOOD[:2]:
        a, b = UtteranceFeatures.load(out / f"{uid}.npz"), UtteranceFeatures.load(tmp_path / f"{uid}.npz")
        for name in ("mfcc", "au", "face_valid", "mouth", "video_times"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{uid} {name}")


def test_cli_extract(
    extracted: tuple[Path, ExtractSummary], corpus: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = extracted
    assert main(["extract", str(corpus), "-o", str(out), "-q"]) == 1
    err = capsys.readouterr().err
    for name in ("truncated.mpg", "silent.mp4", "notmedia.mp4", "noface.mp4"):
        assert name in err
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(corpus / "good" / "bbaf2n.mpg", one / "bbaf2n.mpg")
    assert main(["extract", str(one), "-o", str(tmp_path / "feats"), "--jobs", "1"]) == 0
    assert "1 extracted, 0 up to date, 0 failed" in capsys.readouterr().out
    assert main(["extract", str(one), "-o", str(tmp_path / "feats"), "-q"]) == 0
    assert capsys.readouterr().out == ""
    assert [u.id for u in load_features_dir(tmp_path / "feats")] == ["bbaf2n"]
    assert main(["extract", str(corpus / "missing"), "-o", str(out)]) == 1
    assert "no such folder" in capsys.readouterr().err


# -- loading ---------------------------------------------------------------------------------------------------------


def test_load_features_dir(extracted: tuple[Path, ExtractSummary]) -> None:
    out, _ = extracted
    utts = load_features_dir(out)
    assert [u.id for u in utts] == sorted(GOOD)


def test_load_features_dir_refuses_bad_folders(tmp_path: Path, extracted: tuple[Path, ExtractSummary]) -> None:
    out, _ = extracted
    with pytest.raises(FeatureError, match="no feature files"):
        load_features_dir(tmp_path)
    with pytest.raises(FeatureError, match="no such folder"):
        load_features_dir(tmp_path / "missing")
    with pytest.raises(FeatureError, match=r"bbaf2n\.npz: a file, not a folder: give the folder of the feature files"):
        load_features_dir(out / "good" / "bbaf2n.npz")
    utt = UtteranceFeatures.load(out / "good" / "bbaf2n.npz")
    meta = {"format": "avlips-features", "version": FEATURES_VERSION, "id": "x", "fps": 25.0,
            "config": CONFIG.to_dict(), "source": "x.mpg", "sources": []}  # fmt: skip
    save_npz(tmp_path / "nomouth.npz", {"mfcc": utt.mfcc, "au": utt.au, "face_valid": utt.face_valid,
                                        "video_times": utt.video_times}, meta)  # fmt: skip
    with pytest.raises(FeatureError, match=r"nomouth\.npz: .*mouth"):
        load_features_dir(tmp_path)
    (tmp_path / "nomouth.npz").unlink()
    # a file of the first version (no lip shape) is refused, saying to extract again
    old = {k: v for k, v in np.load(out / "good" / "bbaf2n.npz").items() if not k.startswith(("lip_", "__"))}
    save_npz(tmp_path / "old.npz", old, {**meta, "version": 1})
    with pytest.raises(FeatureError, match=r"old\.npz: feature file version 1 .*lip shape.*avlips extract"):
        load_features_dir(tmp_path)
    (tmp_path / "old.npz").unlink()
    stored = {k: v for k, v in np.load(out / "good" / "bbaf2n.npz").items() if not k.startswith("__")}
    _, good_meta = load_npz(out / "good" / "bbaf2n.npz", kind="avlips-features", versions=(FEATURES_VERSION,),
                            error=FeatureError)  # fmt: skip
    save_npz(tmp_path / "fps.npz", stored, {**good_meta, "fps": "25"})  # a number written as text: damaged
    with pytest.raises(FeatureError, match=r"fps\.npz: the metadata's fps must be a number, got '25'"):
        load_features_dir(tmp_path)
    (tmp_path / "fps.npz").unlink()
    save_npz(tmp_path / "model.npz", {"w": np.ones(3)}, {"format": "avlips-model", "version": 1})
    with pytest.raises(FeatureError, match=r"model\.npz: not an avlips-features file \(its format is .avlips-model.\)"):
        load_features_dir(tmp_path)
    # several bad files: every one of them said at once
    (tmp_path / "zero.npz").write_bytes(b"")
    with pytest.raises(
        FeatureError, match=r"2 of its 2 feature files cannot be used:\n  .*model\.npz.*\n  .*zero\.npz"
    ):
        load_features_dir(tmp_path)


def test_features_are_validated() -> None:
    base = dict(
        id="u", mfcc=np.zeros((100, 13)), au=np.zeros((10, 4)), face_valid=np.ones(10, bool),
        mouth=np.zeros((10, 48, 80, 3), np.uint8), video_times=np.arange(10) / 25.0, fps=25.0, config=CONFIG,
        source="u.mpg",
    )  # fmt: skip
    UtteranceFeatures(**base)  # type: ignore[arg-type]
    bad = {
        "mfcc": np.zeros((100, 12)), "au": np.zeros((9, 4)), "mouth": np.zeros((10, 40, 80, 3), np.uint8),
        "video_times": np.arange(10)[::-1] / 25.0, "face_valid": np.ones(10, int),
    }  # fmt: skip
    for name, value in bad.items():
        with pytest.raises(FeatureError, match="u.mpg"):
            UtteranceFeatures(**{**base, name: value})  # type: ignore[arg-type]
    shape, neutral = np.zeros((10, N_SHAPE_POINTS, 3)), np.zeros((N_SHAPE_POINTS, 3))
    UtteranceFeatures(**base, lip_shape=shape, lip_neutral=neutral)  # type: ignore[arg-type]
    nan = shape.copy()
    nan[3, 4, 1] = np.nan
    for extra, message in (
        ({"lip_shape": shape}, "come together"),
        ({"lip_shape": shape[:9], "lip_neutral": neutral}, r"lip_shape must be \(10, 67, 3\)"),
        ({"lip_shape": shape, "lip_neutral": neutral[:5]}, "lip_neutral must be"),
        ({"lip_shape": nan, "lip_neutral": neutral}, "lip_shape holds NaN"),
        ({"mouth_transforms": np.full((10, 2, 3), np.inf)}, "mouth_transforms holds NaN"),
        # finite but no extraction's: they would train and score into figures of 1e29
        ({"mfcc": np.full((100, 13), 1e6)}, "mfcc holds 1e.06, beyond any audio's MFCC"),
        ({"au": np.full((10, 4), 1e12)}, r"au holds 1e\+12, beyond any AU's \(at most 10\)"),
        ({"video_times": np.arange(10) * 1e12}, r"video_times run from 0 to 9e\+12 s, beyond the 0.50 s of audio"),
        ({"video_times": 5.0 + np.arange(10) * 0.04}, r"its video frames \(5.000 to 5.360 s\) and its audio \(0 to"),
        ({"lip_shape": shape + 1e12, "lip_neutral": neutral}, "lip_shape holds coordinates beyond 10 eye-corner"),
    ):
        with pytest.raises(FeatureError, match=f"u.mpg: .*{message}"):
            UtteranceFeatures(**{**base, **extra})  # type: ignore[arg-type]


# -- the common clock ---------------------------------------------------------------------------------------------


class MeanColour:
    """A stand-in for eigenlips with an exactly known projection: the mean of each colour channel."""

    def transform(self, crops: np.ndarray) -> np.ndarray:
        return crops.reshape(len(crops), -1, 3).mean(axis=1)


def test_aligned_streams_on_a_grid_clip(extracted: tuple[Path, ExtractSummary]) -> None:
    from avlips.features.eigenlips import Eigenlips

    out, _ = extracted
    utts = load_features_dir(out)
    utt = next(u for u in utts if u.id == "good/bbaf2n")
    eig = Eigenlips(n_components=5).fit(np.concatenate([u.mouth for u in utts]))
    streams = aligned_streams(utt, eig)
    assert isinstance(streams, AlignedStreams) and set(streams) == {"mfcc", "au", "lips"}
    # MFCC frames 0..592 (0 .. 2.96 s) lie within the video's span; 593..595 would need extrapolation.
    assert {k: v.shape for k, v in streams.items()} == {"mfcc": (593, 13), "au": (593, 4), "lips": (593, 5)}
    assert streams.first_frame == 0 and streams.face_valid.all()
    np.testing.assert_allclose(streams.times, np.arange(593) / 200)
    np.testing.assert_array_equal(streams["mfcc"], utt.mfcc[:593])
    # Video frame k is at MFCC frame 8k: the values there are the video's; in between, linear.
    np.testing.assert_allclose(streams["au"][::8], utt.au, atol=1e-12)
    lips = eig.transform(utt.mouth)
    np.testing.assert_allclose(streams["lips"][::8], lips, atol=1e-9)
    np.testing.assert_allclose(streams["lips"][4], (lips[0] + lips[1]) / 2, atol=1e-9)
    assert set(aligned_streams(utt)) == {"mfcc", "au"}


def test_aligned_streams_offsets_and_invalid_frames() -> None:
    Tv = 10
    au = np.tile(np.arange(Tv, dtype=float)[:, None], (1, 4))
    valid = np.ones(Tv, bool)
    valid[3] = False
    au[3] = 0.0  # what the AU estimator leaves in a frame without a face
    mouth = np.repeat(np.arange(Tv, dtype=np.uint8)[:, None, None, None] * 20, 48, axis=1)
    mouth = np.ascontiguousarray(np.broadcast_to(mouth, (Tv, 48, 80, 3)))
    utt = UtteranceFeatures(
        id="u", mfcc=np.random.default_rng(0).normal(size=(300, 13)), au=au, face_valid=valid, mouth=mouth,
        video_times=0.125 + np.arange(Tv) / 8.0, fps=8.0, config=CONFIG, source="u.mpg",
    )  # fmt: skip
    s = aligned_streams(utt, MeanColour())
    # Video from 0.125 to 1.25 s: MFCC frames 25..250 (nothing before the first video frame, nothing extrapolated).
    assert s.first_frame == 25 and len(s["mfcc"]) == 226
    np.testing.assert_allclose(s.times, np.arange(25, 251) / 200)
    np.testing.assert_array_equal(s["mfcc"], utt.mfcc[25:251])
    # The frame without a face (at 0.5 s) is filled from its neighbours, and marked wherever it contributes.
    np.testing.assert_allclose(s["au"][:, 0], (s.times - 0.125) * 8, atol=1e-9)
    np.testing.assert_array_equal(s.face_valid, ~((s.times > 0.375) & (s.times < 0.625)))
    assert np.all(np.isfinite(s["lips"]))
    # No overlap at all is an error naming the recording (refused as the features are made or loaded)
    with pytest.raises(FeatureError, match="u.mpg.*do not overlap"):
        aligned_streams(dataclasses.replace(utt, video_times=10.0 + np.arange(Tv) / 8.0))


def test_manifest_is_json(extracted: tuple[Path, ExtractSummary]) -> None:
    out, _ = extracted
    doc = json.loads((out / "manifest.json").read_text())
    assert doc["format"] == "avlips-features-manifest" and doc["version"] == 1


def test_frames_without_a_face_are_marked_not_filled(s1_videos: list[Path], tmp_path: Path) -> None:
    clip = next(p for p in s1_videos if p.stem == "bbaf2n")
    frames = read_video(clip).frames.copy()
    frames[30:40] = 128  # ten frames with no face: longer than max_gap, so never interpolated
    path = tmp_path / "gap.mp4"
    write_video(path, frames, 25, audio=read_audio(clip, sample_rate=16000))
    utt = extract_recording(path, config=CONFIG)
    expected = np.ones(75, bool)
    expected[30:40] = False
    np.testing.assert_array_equal(utt.face_valid, expected)
    assert np.all(np.isfinite(utt.au))
    s = aligned_streams(utt, MeanColour())
    # On the MFCC clock: invalid from just after video frame 29 to just before frame 40 (MFCC frames 233..319).
    invalid = np.flatnonzero(~s.face_valid)
    assert (invalid[0], invalid[-1], len(invalid)) == (233, 319, 87)
    assert np.all(np.isfinite(s["au"])) and np.all(np.isfinite(s["lips"]))


def test_a_speech_file_of_another_length_than_its_video_is_noted(s1_videos: list[Path], tmp_path: Path) -> None:
    from avlips.media import Audio, write_audio

    clip = next(p for p in s1_videos if p.stem == "bbaf2n")
    sound = read_audio(clip, sample_rate=16000)
    write_audio(tmp_path / "short.wav", Audio(sound.samples[:800], 16000))  # 0.05 s beside a 3 s video
    notes: list[str] = []
    extract_recording(clip, audio_path=tmp_path / "short.wav", config=CONFIG, notes=notes)
    assert [n for n in notes if "short.wav (0.05 s)" in n and "differ in length" in n], notes
    notes.clear()
    write_audio(tmp_path / "same.wav", sound)
    extract_recording(clip, audio_path=tmp_path / "same.wav", config=CONFIG, notes=notes)
    assert notes == []


# -- the cache's key, the jobs ------------------------------------------------------------------------------------


def test_the_cache_is_keyed_by_the_resolved_path(
    extracted: tuple[Path, ExtractSummary], corpus: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out, _ = extracted
    good = [r for r in find_recordings(corpus) if r.id in GOOD]
    link = tmp_path / "link"
    link.symlink_to(corpus, target_is_directory=True)
    monkeypatch.chdir(corpus.parent)
    for name in (link, Path(corpus.name), Path(".") / corpus.name / ".." / corpus.name):
        recs = [r for r in find_recordings(name) if r.id in GOOD]
        assert [r.video for r in recs] != [r.video for r in good]  # other names of the same files
        summary = extract_corpus(name, out, config=CONFIG, quiet=True, recordings=recs)
        assert [u.status for u in summary.utterances] == ["cached"] * len(GOOD), name


def test_jobs_are_capped_at_the_core_count(corpus: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    recs = [Recording("bad/notmedia", corpus / "bad" / "notmedia.mp4")]
    summary = extract_corpus(corpus, tmp_path / "out", config=CONFIG, jobs=cores + 3, quiet=True, recordings=recs)
    assert summary.notes == [f"{cores + 3} jobs asked for, but this machine has {cores} core(s): using {cores}"]
    assert summary.jobs == 1  # one recording: no more workers than recordings either
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(corpus / "bad" / "notmedia.mp4", one / "notmedia.mp4")
    assert main(["extract", str(one), "-o", str(tmp_path / "out"), "-j", str(cores + 1)]) == 1
    assert f"avlips: note: {cores + 1} jobs asked for" in capsys.readouterr().err


# -- damaged media -------------------------------------------------------------------------------------------------


def damage(data: bytes, offset: int, n: int, seed: int = 0) -> bytes:
    """``data`` with ``n`` random bytes from ``offset`` on."""
    out = bytearray(data)
    out[offset : offset + n] = np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()
    return bytes(out)


def test_cli_extract_leaves_out_damaged_frames_and_strict_refuses_them(
    s1_videos: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # 16 random bytes 40% into a GRID clip: damaged macroblocks in frame 30, inherited up to the I frame at 36.
    clip = next(p for p in s1_videos if p.stem == "bbaf2n")
    corpus, out = tmp_path / "corpus", tmp_path / "out"
    corpus.mkdir()
    data = clip.read_bytes()
    (corpus / "dam.mpg").write_bytes(damage(data, int(0.4 * len(data)), 16, seed=1))
    assert main(["extract", str(corpus), "-o", str(out)]) == 0
    captured = capsys.readouterr()
    (line,) = captured.err.splitlines()
    assert line.startswith("avlips: warning: dam: ") and str(corpus / "dam.mpg") in line
    assert "6 of 75 frames damaged (the decoder reports 'mpeg1video: " in line and "never trained on" in line
    assert "1 extracted" in captured.out
    utt = UtteranceFeatures.load(out / "dam.npz")
    expected = np.ones(75, bool)
    expected[30:36] = False
    np.testing.assert_array_equal(utt.face_valid, expected)  # the face is tracked in every other frame of s1
    assert np.all(np.isfinite(utt.au)) and not aligned_streams(utt).face_valid[30 * 8 - 7 : 35 * 8 + 8].any()
    entry = read_manifest(out)["utterances"][0]
    assert entry["status"] == "extracted" and "6 of 75 frames damaged" in entry["warning"]
    # Up to date on the next run, and still reported; --strict extracts it again, to refuse it.
    assert main(["extract", str(corpus), "-o", str(out)]) == 0
    assert "6 of 75 frames damaged" in capsys.readouterr().err
    assert read_manifest(out)["utterances"][0]["status"] == "cached"
    assert main(["extract", str(corpus), "-o", str(out), "--strict", "-q"]) == 1
    line, counts = capsys.readouterr().err.splitlines()
    assert "1 failed" in counts and line.startswith("avlips: failed: dam: ")
    assert "6 of 75 frames damaged" in line and "refused (strict" in line
    assert not (out / "dam.npz").exists()
    # Cut short instead, the clip is refused either way.
    (corpus / "dam.mpg").write_bytes(data[: len(data) * 3 // 4])
    with pytest.raises(MediaError, match=r"dam\.mpg: the file is truncated"):
        extract_recording(corpus / "dam.mpg", config=CONFIG)


# -- synthetic recordings and worker processes --------------------------------------------------------------------


@pytest.fixture(scope="module")
def synth_clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One synthetic talking-head clip (H.264 mp4 with speech, 3 s) from :mod:`avlips.synth`."""
    from avlips.synth.corpus import make_utterance, write_utterance

    return write_utterance(tmp_path_factory.mktemp("synth"), make_utterance(0, seed=0))


def copies(clip: Path, folder: Path, n: int) -> Path:
    folder.mkdir()
    for i in range(n):
        shutil.copy(clip, folder / f"c{i:02d}{clip.suffix}")
    return folder


def test_a_damaged_synthetic_clip_is_used_without_its_damaged_frames(synth_clip: Path, tmp_path: Path) -> None:
    import av

    from avlips.media import read_video

    with av.open(str(synth_clip)) as container:
        packets = sorted((p.pts, p.pos, p.size) for p in container.demux(container.streams.video[0]) if p.size)
    data = synth_clip.read_bytes()
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    bad = corpus / "dam.mp4"
    # Which damage H.264 notices depends on the bytes x264 wrote: damage one late frame after another until the
    # decoder reports it (x264 makes one key frame, so the damage runs on to the end).
    for _, pos, size in packets[len(packets) * 3 // 4 :]:
        bad.write_bytes(damage(data, pos + size // 2, size // 2))
        try:
            damaged = read_video(bad, strict=False).damaged
        except MediaError:
            continue
        if damaged.any():
            break
    else:
        pytest.fail("no damaged packet was reported by the decoder")
    notes: list[str] = []
    utt = extract_recording(bad, config=CONFIG, notes=notes)
    assert not utt.face_valid[damaged].any() and utt.face_valid[~damaged].mean() > 0.9
    (note,) = notes
    assert note.startswith(f"{bad}: {damaged.sum()} of {len(damaged)} frames damaged")
    summary = extract_corpus(corpus, tmp_path / "out", config=CONFIG, quiet=True, strict=True)
    assert [u.id for u in summary.failures] == ["dam"] and "refused (strict" in (summary.failures[0].error or "")


def _children(pid: int) -> dict[int, str]:
    """The live (not zombie) processes whose parent is ``pid``, with their command lines (from /proc)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            state, ppid = (entry / "stat").read_text().rsplit(")", 1)[1].split()[:2]
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, ValueError):
            continue
        if int(ppid) == pid and state != "Z":
            found[int(entry.name)] = command
    return found


def _workers(pid: int) -> list[int]:
    """The extraction workers of ``pid`` (multiprocessing's resource tracker is a child too)."""
    return sorted(p for p, command in _children(pid).items() if "spawn_main" in command)


def _running(pid: int) -> bool:
    try:
        return (Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]) != "Z"
    except OSError:
        return False


def _cpu_ticks(pid: int) -> int:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0
    return int(fields[11]) + int(fields[12])  # utime + stime


def _wait_for(condition: Callable[[], bool], seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="finds the worker processes in /proc")
needs_two_cores = pytest.mark.skipif(
    len(os.sched_getaffinity(0)) < 2 if hasattr(os, "sched_getaffinity") else True,
    reason="two worker processes need two cores (jobs are capped at the core count)",
)


def _extract_command(corpus: Path, out: Path) -> subprocess.Popen[str]:
    """``avlips extract CORPUS -o OUT -j 2`` in its own process group (as a terminal runs it), progress as lines."""
    env = {**os.environ, "AVLIPS_PROGRESS": "auto"}
    return subprocess.Popen(
        [sys.executable, "-m", "avlips.cli", "extract", str(corpus), "-o", str(out), "-j", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True, env=env,
    )  # fmt: skip


@pytest.mark.slow
@needs_proc
@needs_two_cores
def test_a_dead_worker_fails_only_its_recording(synth_clip: Path, tmp_path: Path) -> None:
    corpus, out = copies(synth_clip, tmp_path / "corpus", 6), tmp_path / "out"
    killed: list[int] = []

    def kill_a_busy_worker() -> None:  # as the out-of-memory killer would, once both workers are at work
        if _wait_for(lambda: any(out.glob("*.npz")), 120):
            before = {p: _cpu_ticks(p) for p in _workers(os.getpid())}
            time.sleep(0.3)
            busy = max(before, key=lambda p: _cpu_ticks(p) - before[p])
            os.kill(busy, signal.SIGKILL)
            killed.append(busy)

    killer = threading.Thread(target=kill_a_busy_worker)
    killer.start()
    try:
        summary = extract_corpus(corpus, out, config=CONFIG, jobs=2, quiet=True)
    finally:
        killer.join()
    assert killed and summary.jobs == 2
    (failed,) = summary.failures
    assert failed.error is not None and failed.error.startswith(f"{failed.source}: the worker process died")
    assert "killed by SIGKILL" in failed.error
    assert summary.count("extracted") == 5  # the others, one of them by the worker that replaced the dead one
    done = sorted(f"{u.id}.npz" for u in summary.utterances if u.status == "extracted")
    assert sorted(p.name for p in out.iterdir()) == [*done, "manifest.json"]  # no temporary file left behind
    assert _workers(os.getpid()) == []


@pytest.mark.slow
@pytest.mark.slow
@needs_proc
@needs_two_cores
@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_an_interrupted_extraction_stops_at_once_and_goes_on_later(synth_clip: Path, tmp_path: Path, how: str) -> None:
    corpus, out = copies(synth_clip, tmp_path / "corpus", 10), tmp_path / "out"
    proc = _extract_command(corpus, out)
    try:
        assert _wait_for(lambda: any(out.glob("*.npz")), 120), proc.stderr
        workers = _workers(proc.pid)
        assert len(workers) == 2
        sent = time.monotonic()
        if how == "ctrl-c":
            os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C: the whole process group, workers included
        else:
            proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        took = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    why, status = ("interrupted", 130) if how == "ctrl-c" else ("terminated", 143)
    assert proc.returncode == status, err
    assert took < 5 and "Traceback" not in err
    assert err.splitlines()[-1].startswith(f"avlips: {why}; the manifest lists the recordings done")
    assert _wait_for(lambda: not any(_running(p) for p in workers), 5)
    manifest = read_manifest(out)
    listed = {e["id"] for e in manifest["utterances"]}
    files = {p.stem for p in out.glob("*.npz")}
    assert manifest["interrupted"] is True and manifest["counts"]["extracted"] == len(listed)
    assert {e["status"] for e in manifest["utterances"]} == {"extracted"}
    assert 1 <= len(listed) and listed <= files and len(files) < 10  # stopped, not run to the end
    assert len(files - listed) <= 2  # at most the two in hand, finished as they were stopped
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []  # no temporary file left behind
    if how == "ctrl-c":  # running again goes on where it stopped
        again = extract_corpus(corpus, out, config=CONFIG, jobs=2, quiet=True)
        assert again.ok and again.count("cached") == len(files) and again.count("extracted") == 10 - len(files)
        assert read_manifest(out)["interrupted"] is False


@pytest.mark.slow
@needs_proc
@needs_two_cores
def test_workers_die_with_their_parent(synth_clip: Path, tmp_path: Path) -> None:
    corpus, out = copies(synth_clip, tmp_path / "corpus", 10), tmp_path / "out"
    proc = _extract_command(corpus, out)
    workers: list[int] = []
    try:
        assert _wait_for(lambda: any(out.glob("*.npz")), 120), proc.stderr
        workers = _workers(proc.pid)
        assert len(workers) == 2 and all(_running(p) for p in workers)
        proc.kill()  # kill -9: no handler runs in the parent
        proc.wait()
        assert _wait_for(lambda: not any(_running(p) for p in workers), 10)
    finally:
        for pid in workers:
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.slow
@needs_proc
@needs_two_cores
@pytest.mark.parametrize("how", ["sigterm", "kill"])
def test_an_evaluation_stopped_takes_its_fold_workers_with_it(synth_clip: Path, tmp_path: Path, how: str) -> None:
    """A stopped evaluate's workers had gone on with their folds for an hour, each on a core, results unread."""
    features = tmp_path / "features"
    extract_corpus(copies(synth_clip, tmp_path / "corpus", 6), features, config=CONFIG, jobs=1, quiet=True)
    proc = subprocess.Popen(
        [sys.executable, "-m", "avlips.cli", "evaluate", str(features), "-o", str(tmp_path / "report"), "--protocol",
         "open", "--holdout", "2", "--jobs", "2", "--no-robustness", "--mixtures", "2", "-q"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        assert _wait_for(lambda: len(_workers(proc.pid)) == 2, 120)
        workers = _workers(proc.pid)
        time.sleep(3.0)  # at work on their folds
        proc.send_signal(signal.SIGTERM if how == "sigterm" else signal.SIGKILL)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    if how == "sigterm":
        assert proc.returncode == 143 and err.strip().endswith("avlips: terminated"), err
    assert _wait_for(lambda: not any(_running(p) for p in workers), 10)
    assert not (tmp_path / "report" / "report.json").exists()
