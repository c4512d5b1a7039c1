"""``avlips score`` and ``avlips train --heldout``: a trained model measured on recordings it never saw (real GRID)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from avlips.cli import main
from avlips.corpus import UtteranceFeatures, extract_recording
from avlips.errors import AvlipsError
from avlips.evaluation.score import score, score_model
from avlips.features.config import FeatureConfig
from avlips.model.io import LipsModel
from avlips.model.neural import NeuralSettings
from avlips.training import TrainSettings, train_model

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def features(s1_videos: list[Path]) -> list[UtteranceFeatures]:
    return [extract_recording(v, config=FeatureConfig()) for v in s1_videos[:6]]


@pytest.fixture(scope="module")
def model(features: list[UtteranceFeatures]) -> LipsModel:
    small = NeuralSettings(hidden=(32,), epochs=3, max_frames=2000)
    settings = TrainSettings(mixtures=4, max_iter=10, converter="neural", neural=small)
    return train_model(features[:4], settings, quiet=True, reference_face=False)


def _on_disk(model: LipsModel, unseen: list[UtteranceFeatures], tmp_path: Path) -> tuple[Path, Path]:
    """The model file and a folder of the unseen utterances' feature files, as a user has them."""
    feats = tmp_path / "unseen"
    for utt in unseen:
        utt.save(feats / f"{utt.id}.npz")
    model_path = tmp_path / "m.npz"
    model.save(model_path)
    return model_path, feats


def test_score_reports_every_mode_and_converter_in_the_shape_of_evaluate(
    model: LipsModel, features: list[UtteranceFeatures], tmp_path: Path
) -> None:
    model_path, feats = _on_disk(model, features[4:], tmp_path)
    report = score(model_path, feats, tmp_path / "report")
    on_disk = json.loads((tmp_path / "report" / "report.json").read_text())
    assert on_disk["results"] == report["results"]
    assert report["notes"] == []  # unseen recordings of the model's speaker: nothing to say
    # the utterances it trained on: their scores are optimistic, and the report says so
    from avlips.evaluation.score import score_notes

    (note,) = score_notes(model, features[3:5])
    assert note.startswith(f"1 of the 2 utterances was trained on (e.g. {features[3].id})")
    assert "| speech+au | neural |" in (tmp_path / "report" / "report.md").read_text()
    got = {(e["mode"], e["converter"]) for e in report["results"]}
    assert got == {(m, c) for m in ("speech", "au", "speech+au") for c in ("neural", "gmm")}
    for e in report["results"]:
        assert e["protocol"] == "score" and e["n_utterances"] == 2 and e["mse"] > 0
        assert {"mode", "criterion", "mse", "nmse", "corr", "articulation"} <= set(e)
        assert e["criterion"] == ("neural" if e["converter"] == "neural" else "mcte")
    # the figures are those of the per-utterance conversion, pooled over frames
    speech = next(e for e in report["results"] if (e["mode"], e["converter"]) == ("speech", "gmm"))
    per = score_model(model, features[4:], modes=["speech"], converters=["gmm"])[0]
    assert per["mse"] == pytest.approx(speech["mse"])
    assert np.mean([u["articulation"] for u in per["per_utterance"]]) == pytest.approx(speech["articulation"])
    with pytest.raises(AvlipsError, match="no 'neural' converter"):
        score_model(
            train_model(
                features[:4],
                TrainSettings(mixtures=2, max_iter=3, criterion="ml", converter="gmm"),
                quiet=True,
                reference_face=False,
            ),
            features[4:],
            converters=["neural"],
        )


def test_score_gv_choice_scores_the_gv_correction_of_both_converters(
    model: LipsModel, features: list[UtteranceFeatures], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from avlips.model.convert import convert_statics
    from avlips.model.inputs import utterance_streams

    model_path, feats = _on_disk(model, features[4:], tmp_path)
    assert (
        main(["score", str(model_path), str(feats), "-o", str(tmp_path / "r"), "--modes", "speech", "--gv", "mlpg"])
        == 0
    )
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["info"]["gv"] == "mlpg" and {e["gv"] for e in report["results"]} == {"mlpg"}
    plain = {e["converter"]: e for e in score_model(model, features[4:], modes=["speech"])}
    for e in report["results"]:
        a = utterance_streams(features[4], model)
        want = convert_statics(model, {"mfcc": a["mfcc"]}, "speech", converter=e["converter"], gv="mlpg")
        got = e["per_utterance"][0]["mse"]
        assert got == pytest.approx(float(np.mean(np.sum((want - a["lips"]) ** 2, axis=1))))
        assert got != pytest.approx(plain[e["converter"]]["per_utterance"][0]["mse"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        main(["score", str(model_path), str(feats), "-o", str(tmp_path / "r2"), "--gv", "boost"])
    assert exit_.value.code == 2
    assert "invalid choice: 'boost'" in capsys.readouterr().err


def test_score_refuses_a_report_over_its_model_before_the_work(model: LipsModel, tmp_path: Path) -> None:
    path = tmp_path / "report.json"
    model.save(path)
    before = path.read_bytes()
    with pytest.raises(AvlipsError, match="report.json"):
        score(path, tmp_path / "nothing-here", tmp_path)
    assert path.read_bytes() == before
    # an unknown mode is refused before the features are read (here there are none to read)
    with pytest.raises(AvlipsError, match="unknown mode 'foo'"):
        score(path, tmp_path / "nothing-here", tmp_path / "out", modes=["speech", "foo"])
    with pytest.raises(AvlipsError, match="modes repeat: speech, speech"):  # scored and printed twice
        score(path, tmp_path / "nothing-here", tmp_path / "out", modes=["speech", "speech"])
    with pytest.raises(AvlipsError, match="unknown converter 'rnn'"):
        score(path, tmp_path / "nothing-here", tmp_path / "out", converters=["rnn"])
    if model.neural is None:  # a converter the model lacks, before the features load
        with pytest.raises(AvlipsError, match="no neural converter"):
            score(path, tmp_path / "nothing-here", tmp_path / "out", converters=["neural"])


def test_train_says_when_it_cannot_read_the_speakers_face(
    features: list[UtteranceFeatures], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import dataclasses

    feats = tmp_path / "features"
    for utt in features[:3]:  # extracted elsewhere, with a relative path that does not lead here
        dataclasses.replace(utt, source="elsewhere/clip.mpg").save(feats / f"{utt.id}.npz")
    args = ["train", str(feats), "-o", str(tmp_path / "m.npz"), "--mixtures", "2", "--max-iter", "2",
            "--mcte-epochs", "1", "--converter", "gmm"]  # fmt: skip
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "none of the first training videos could be read ('elsewhere/clip.mpg'" in err
    assert LipsModel.load(tmp_path / "m.npz").reference_face is None


def test_cli_train_heldout_prints_the_held_out_scores(
    features: list[UtteranceFeatures], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    feats = tmp_path / "features"
    for utt in features[:5]:
        utt.save(feats / f"{utt.id}.npz")
    out = tmp_path / "m.npz"
    args = [
        "train",
        str(feats),
        "-o",
        str(out),
        "--mixtures",
        "2",
        "--max-iter",
        "3",
        "--mcte-epochs",
        "1",
        "--converter",
        "gmm",
        "--gv",
        "mlpg",
        "--heldout",
        "2",
    ]
    assert main(args) == 0
    cap = capsys.readouterr()
    assert "holding out 2 utterances" in cap.err
    lines = [line for line in cap.out.splitlines() if " mse " in line]
    assert len(lines) == 3 and all("(2 utterances, GV mlpg)" in line for line in lines)
    trained = LipsModel.load(out)
    assert trained.training.n_utterances == 3
    assert trained.gv_default == "mlpg"  # kept as the model's default: score and animate use it unless told
    held = [u for u in features[:5] if u.id not in trained.training.settings["utterance_ids"]]
    assert sorted(trained.training.settings["heldout_ids"]) == sorted(u.id for u in held)  # kept to score again
    assert score_model(trained, held) == score_model(trained, held, gv="mlpg")
    assert score_model(trained, held)[0]["mse"] != score_model(trained, held, gv="off")[0]["mse"]
    assert main([*args[:-1], "5"]) == 1
    assert "leaves nothing to train on" in capsys.readouterr().err
    assert main([*args[:-1], "4"]) == 1
    assert "leaves 1 of the 5 utterances to train on; training needs 2" in capsys.readouterr().err
    # GV-based MLPG and a full-covariance GMM: refused before training (the model could not convert by its default)
    full = [*args[:-2], "--covariance", "full", "--criterion", "ml", "-o", str(tmp_path / "full.npz")]
    assert main(full) == 1
    assert "--gv mlpg needs a diagonal-covariance GMM" in capsys.readouterr().err
    assert not (tmp_path / "full.npz").exists()
    assert main(["train", str(feats), "-o", str(out), "--recipe", "paper", "--converter", "neural", "-q"]) == 1
    assert "paper" in capsys.readouterr().err
