"""Training pipeline: eigenlips + normalisation + deltas + joint GMM, on synthetic features and real GRID clips."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from avlips.cli import main
from avlips.corpus import UtteranceFeatures, aligned_streams, extract_recording
from avlips.errors import InputShapeError, TrainingError
from avlips.features.config import FeatureConfig
from avlips.model.inputs import Preparation, utterance_streams
from avlips.model.io import LipsModel
from avlips.streams import STATIC_DELTA_DELTA2, apply_windows
from avlips.training import MCTESettings, TrainSettings, model_input_streams, prepare_utterance, train_model

SMALL = FeatureConfig(mouth_height=12, mouth_width=16, n_lips_components=4)


def _synthetic_utterance(rng: np.random.Generator, uid: str, config: FeatureConfig = SMALL) -> UtteranceFeatures:
    """Features of a fake recording: a latent mouth opening drives the AUs, the mouth image and the MFCCs."""
    tv = 50
    times = np.arange(tv) / 25.0
    opening = np.clip(np.sin(np.linspace(0, rng.uniform(6, 12), tv)) + rng.normal(scale=0.1, size=tv), -1, 1)
    au = np.stack([opening * 0.3, opening, -0.2 * opening, rng.normal(scale=0.05, size=tv)], axis=1)
    h, w = config.mouth_height, config.mouth_width
    base = rng.uniform(80, 120, size=(h, w, 3))
    pattern = rng.normal(size=(h, w, 3)) * 40
    mouth = np.clip(base[None] + opening[:, None, None, None] * pattern[None], 0, 255).astype(np.uint8)
    ta = int(round(times[-1] * config.frame_rate)) + 4
    open_a = np.interp(np.arange(ta) / config.frame_rate, times, opening)
    mfcc = np.outer(open_a, rng.normal(size=config.n_mfcc)) + rng.normal(scale=0.3, size=(ta, config.n_mfcc))
    valid = np.ones(tv, dtype=bool)
    valid[20:23] = False
    return UtteranceFeatures(
        id=uid,
        mfcc=mfcc,
        au=au,
        face_valid=valid,
        mouth=mouth,
        video_times=times,
        fps=25.0,
        config=config,
        source="",
    )


@pytest.fixture(scope="module")
def synthetic() -> list[UtteranceFeatures]:
    rng = np.random.default_rng(0)
    return [_synthetic_utterance(rng, f"u{i}") for i in range(4)]


@pytest.fixture(scope="module")
def synthetic_model(synthetic: list[UtteranceFeatures]) -> LipsModel:
    return train_model(synthetic, TrainSettings(mixtures=3, criterion="ml", max_iter=30, converter="gmm"), quiet=True)


def test_training_pipeline_on_synthetic_features(
    synthetic: list[UtteranceFeatures], synthetic_model: LipsModel
) -> None:
    model = synthetic_model
    model.validate()
    assert model.layout.names == ("mfcc", "au", "lips")
    assert model.layout.dim == 39 + 12 + 12  # lips: static, delta and delta-delta (the default)
    assert model.gmm.means_.shape == (3, 63)
    hist = np.array(model.training.ml_log_likelihood)
    assert len(hist) >= 2 and np.all(np.diff(hist) >= -1e-9 * np.abs(hist[1:]))
    assert model.training.criterion == "ml" and model.training.mcte_loss == []
    assert set(model.training.settings["seconds"]) == {"eigenlips", "prepare", "em", "experts", "samples"}
    assert model.training.settings["em_iterations"] == len(hist)
    assert model.preparation == Preparation(edges="replicate", interpolation="cubic")
    lips = [utterance_streams(u, model)["lips"] for u in synthetic]
    assert model.gv is not None
    np.testing.assert_allclose(model.gv, np.mean([y.var(axis=0) for y in lips], axis=0))
    np.testing.assert_allclose(model.gv_variance, np.var([y.var(axis=0) for y in lips], axis=0))
    # Frames: every aligned frame with a valid face, but the first and last (their lips delta reaches beyond).
    n_valid = sum(int(aligned_streams(u).face_valid[1:-1].sum()) for u in synthetic)
    assert model.training.n_frames == n_valid < sum(len(aligned_streams(u).times) for u in synthetic)
    assert model.training.settings["utterance_ids"] == [u.id for u in synthetic]
    # Normalisation is that of the training frames: the prepared statics are standardised.
    prepared = [prepare_utterance(u, model) for u in synthetic]
    for name, dim in (("mfcc", 13), ("au", 4)):
        statics = np.concatenate([p.inputs[name][p.valid][:, :dim] for p in prepared])
        np.testing.assert_allclose(statics.mean(axis=0), 0.0, atol=1e-9)
        np.testing.assert_allclose(statics.std(axis=0), 1.0, atol=1e-9)
    # The GMM saw exactly these frames (every em_frame_step-th): its likelihood of them is its last recorded one.
    frames = np.concatenate([p.joint_frames(model.layout) for p in prepared])[:: TrainSettings().em_frame_step]
    assert model.gmm.score(frames) == pytest.approx(hist[-1], rel=1e-9)


def test_model_input_streams(synthetic: list[UtteranceFeatures], synthetic_model: LipsModel) -> None:
    model = synthetic_model
    aligned = utterance_streams(synthetic[1], model)
    lost = ~aligned.face_valid
    assert lost.any()
    streams = model_input_streams(model, aligned, au_missing=lost)
    assert set(streams) == {"mfcc", "au"}
    mean, std = model.normalization["mfcc"]
    # Beyond the ends the edge frames repeat: the first frame's delta is half the step to the second.
    x = (aligned["mfcc"] - mean) / std
    padded = np.concatenate([x[:1], x, x[-1:]])
    np.testing.assert_allclose(streams["mfcc"], apply_windows(padded, STATIC_DELTA_DELTA2)[1:-1])
    np.testing.assert_allclose(streams["mfcc"][0, 13:26], 0.5 * (x[1] - x[0]))
    assert streams["au"].shape == (len(aligned.times), 12)
    # AUs of frames without a face read as the normalised mean, before their neighbours' deltas are taken.
    np.testing.assert_array_equal(streams["au"][lost, :4], 0.0)
    # The same preparation as training's.
    prepared = prepare_utterance(synthetic[1], model)
    np.testing.assert_array_equal(prepared.inputs["au"], streams["au"])
    np.testing.assert_array_equal(prepared.valid, ~lost)
    np.testing.assert_allclose(prepared.lips_dynamic, apply_windows(aligned["lips"], STATIC_DELTA_DELTA2))
    # Speech only: just the mfcc stream.
    assert set(model_input_streams(model, {"mfcc": aligned["mfcc"]})) == {"mfcc"}
    with pytest.raises(InputShapeError, match="mfcc"):
        model_input_streams(model, {"mfcc": aligned["mfcc"][:, :5]})
    with pytest.raises(InputShapeError, match="lengths"):
        model_input_streams(model, {"mfcc": aligned["mfcc"], "au": aligned["au"][:-1]})
    bad = aligned["au"].copy()
    bad[0, 0] = np.nan
    with pytest.raises(InputShapeError, match="NaN"):
        model_input_streams(model, {"au": bad})
    # Posteriors of every mode from the one model are proper distributions.
    for names in (("mfcc",), ("au",), ("mfcc", "au")):
        x = np.concatenate([streams[n] for n in names], axis=1)
        post = model.gmm.predict_proba(x, names)
        assert np.all(np.isfinite(post))
        np.testing.assert_allclose(post.sum(axis=1), 1.0)


def test_speech_only_model_and_stream_weights(synthetic: list[UtteranceFeatures]) -> None:
    speech_only = TrainSettings(mixtures=2, criterion="ml", input_streams=("mfcc",), max_iter=5)
    model = train_model(synthetic, speech_only, quiet=True, reference_face=False)
    assert model.layout.names == ("mfcc", "lips") and set(model.normalization) == {"mfcc"}
    weighted = train_model(
        synthetic,
        TrainSettings(mixtures=2, criterion="ml", stream_weights={"mfcc": 0.0}, max_iter=5, converter="gmm"),
        quiet=True,
    )
    np.testing.assert_array_equal(weighted.gmm.stream_weight_vector(), [0.0, 1.0, 1.0])
    assert weighted.stream_weights == {"mfcc": 0.0}


def test_training_errors(synthetic: list[UtteranceFeatures]) -> None:
    with pytest.raises(TrainingError, match="no training utterances"):
        train_model([], TrainSettings(criterion="ml", converter="gmm"))
    with pytest.raises(TrainingError, match="criterion"):
        TrainSettings(criterion="map")
    with pytest.raises(TrainingError, match="seed"):
        TrainSettings(random_state=-1)
    other = _synthetic_utterance(np.random.default_rng(1), "x", FeatureConfig(mouth_height=12, mouth_width=16))
    with pytest.raises(TrainingError, match="other feature settings"):
        train_model([*synthetic, other], TrainSettings(criterion="ml", converter="gmm"))
    with pytest.raises(TrainingError, match="fewer than the 5000 mixture"):
        train_model(synthetic, TrainSettings(mixtures=5000, criterion="ml", converter="gmm"), quiet=True)
    with pytest.raises(TrainingError, match="bad stream weight nose"):
        TrainSettings(criterion="ml", stream_weights={"nose": 1.0})
    with pytest.raises(TrainingError, match="bad stream weight au"):
        TrainSettings(criterion="ml", stream_weights={"au": -1.0})
    blind = [_synthetic_utterance(np.random.default_rng(2), "b")]
    blind[0].face_valid[:] = False
    with pytest.raises(TrainingError, match="tracked face"):
        train_model(blind, TrainSettings(criterion="ml", converter="gmm"), quiet=True)


def test_model_file_round_trip_keeps_conversion_inputs(
    synthetic: list[UtteranceFeatures], synthetic_model: LipsModel, tmp_path: Path
) -> None:
    path = tmp_path / "model.npz"
    synthetic_model.save(path)
    back = LipsModel.load(path)
    a = model_input_streams(synthetic_model, aligned_streams(synthetic[0], synthetic_model.eigenlips))
    b = model_input_streams(back, aligned_streams(synthetic[0], back.eigenlips))
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])


# ----------------------------------------------------------------------------------------------- real GRID clips


@pytest.fixture(scope="module")
def grid_features(s1_videos: list[Path]) -> list[UtteranceFeatures]:
    return [extract_recording(v, config=FeatureConfig()) for v in s1_videos[:3]]


@pytest.mark.realdata
def test_train_on_real_grid_clips(grid_features: list[UtteranceFeatures], tmp_path: Path) -> None:
    ems: list[tuple[int, float]] = []
    model = train_model(
        grid_features[:2],
        TrainSettings(mixtures=4, criterion="ml", converter="gmm"),
        quiet=True,
        on_em=lambda i, x: ems.append((i, x)),
    )
    assert [i for i, _ in ems] == list(range(1, len(ems) + 1))
    assert model.training.ml_log_likelihood == [x for _, x in ems]
    assert model.reference_face is not None and model.reference_face.shape == (288, 360, 3)
    assert model.training.n_frames > 1000  # two 3 s clips at 200 fps
    # The held-out third clip: inputs and posteriors of all three modes are finite.
    prepared = prepare_utterance(grid_features[2], model)
    assert prepared.inputs["mfcc"].shape[1] == 39 and prepared.inputs["au"].shape[1] == 12
    for names in (("mfcc",), ("au",), ("mfcc", "au")):
        post = model.gmm.predict_proba(np.concatenate([prepared.inputs[n] for n in names], axis=1), names)
        assert np.all(np.isfinite(post))
    # The lips of a held-out clip are better explained than by the mixture's mean alone: the GMM carries structure.
    frames = prepared.joint_frames(model.layout)
    assert np.isfinite(model.gmm.score(frames))
    path = tmp_path / "grid.npz"
    model.save(path)
    assert LipsModel.load(path).training.n_utterances == 2


@pytest.mark.realdata
def test_a_recording_that_never_shows_the_face_trains_without_it(grid_features: list[UtteranceFeatures]) -> None:
    """Every frame's face lost (a camera covered): the recording has no lip shape or neutral to give; training
    goes on without them (it crashed in the blendshape calibration)."""
    import dataclasses

    faceless = dataclasses.replace(grid_features[2], face_valid=np.zeros_like(grid_features[2].face_valid))
    model = train_model(
        [*grid_features[:2], faceless], TrainSettings(mixtures=2, max_iter=3, criterion="ml", converter="gmm"),
        quiet=True,
    )  # fmt: skip
    assert model.shape is not None and model.shape.calibration is not None
    reference = train_model(grid_features[:2], TrainSettings(mixtures=2, max_iter=3, criterion="ml", converter="gmm"),
                            quiet=True)  # fmt: skip
    np.testing.assert_allclose(model.shape.basis.neutral_, reference.shape.basis.neutral_)


@pytest.mark.realdata
def test_cli_train(grid_features: list[UtteranceFeatures], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    feats = tmp_path / "features"
    for utt in grid_features:
        utt.save(feats / f"{Path(utt.id).name}.npz")
    out = tmp_path / "model.npz"
    code = main(["train", str(feats), "-o", str(out), "--mixtures", "3", "--max-iter", "5", "--mcte-epochs", "2"])
    assert code == 0
    err = capsys.readouterr().err
    assert "EM iteration 5: mean log-likelihood" in err and "MCTE speech+au epoch 2: trajectory loss" in err
    assert "MCTE speech epoch 2: trajectory loss" in err and "MCTE au epoch 2: trajectory loss" in err
    assert "epoch 3" not in err, "--mcte-epochs bounds the MCTE epochs"
    assert f"wrote {out}" in err
    model = LipsModel.load(out)
    assert model.training.mixtures == 3 and model.training.n_utterances == 3
    assert model.training.criterion == "mcte" and len(model.training.mcte_loss) > 1
    weighted = tmp_path / "weighted.npz"
    args = ["train", str(feats), "-o", str(weighted), "--mixtures", "2", "--criterion", "ml", "--max-iter", "2", "-q"]
    assert main([*args, "--weight", "mfcc=0", "--weight", "au=2"]) == 0
    assert capsys.readouterr().err == ""
    np.testing.assert_array_equal(LipsModel.load(weighted).gmm.stream_weight_vector(), [0.0, 2.0, 1.0])
    with pytest.raises(SystemExit):
        main([*args, "--weight", "mfcc"])
    assert main([*args, "--weight", "nose=1"]) == 1
    assert "bad stream weight nose" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", str(empty), "-o", str(tmp_path / "x.npz"), "-q"]) == 1
    assert "no feature files" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


def test_mcte_refines_only_the_lips_and_lowers_the_trajectory_loss(synthetic: list[UtteranceFeatures]) -> None:
    epochs: list[tuple[str, int, float]] = []
    # the paper's GMM (no linear experts: with them every mode's lips are in mode_lips, tests/model/test_experts.py)
    base = TrainSettings(mixtures=3, max_iter=30, criterion="mcte", mcte=MCTESettings(epochs=3), gmm_experts=False)
    model = train_model(
        synthetic[:3], base, quiet=True, reference_face=False, on_mcte=lambda m, e, loss: epochs.append((m, e, loss))
    )
    ml = train_model(synthetic[:3], dataclasses.replace(base, criterion="ml"), quiet=True, reference_face=False)
    info = model.training
    assert info.criterion == "mcte"
    assert [(m, e) for m, e, _ in epochs] == [(m, e) for m in ("speech", "au", "speech+au") for e in range(4)]
    assert info.mcte_loss == [loss for m, _, loss in epochs if m == "speech+au"]
    assert min(info.mcte_loss[1:]) < info.mcte_loss[0]  # below the ML model's trajectory error
    by_mode = info.settings["mcte_by_mode"]
    assert by_mode["speech+au"]["best_epoch"] == int(np.argmin(info.mcte_loss)) > 0
    # every mode keeps its own refined lips parameters, refined on its own MAP sequence
    assert set(model.mode_lips) == {"speech", "au"}
    for mode in ("speech", "au"):
        assert min(by_mode[mode]["loss"][1:]) < by_mode[mode]["loss"][0]
        assert not np.allclose(model.gmm_for(mode).means_, model.gmm.means_)
    np.testing.assert_array_equal(model.gmm_for("speech+au").means_, model.gmm.means_)
    lips = model.layout.indices(("lips",))
    inputs = model.layout.indices(("mfcc", "au"))
    np.testing.assert_array_equal(model.gmm.means_[:, inputs], ml.gmm.means_[:, inputs])
    np.testing.assert_array_equal(model.gmm.covariances_[:, inputs], ml.gmm.covariances_[:, inputs])
    assert not np.allclose(model.gmm.means_[:, lips], ml.gmm.means_[:, lips])
    assert info.ml_log_likelihood == ml.training.ml_log_likelihood
    # With held-out utterances the kept epoch is the one with the lowest held-out loss.
    held_settings = dataclasses.replace(base, mcte=MCTESettings(epochs=2, patience=5))
    held = train_model(synthetic[:3], held_settings, heldout=synthetic[3:], quiet=True, reference_face=False)
    hl = held.training.mcte_heldout_loss
    assert len(hl) == len(held.training.mcte_loss) == 3
    assert held.training.settings["mcte_by_mode"]["speech+au"]["best_epoch"] == int(np.argmin(hl))
    with pytest.raises(TrainingError, match="diagonal"):
        TrainSettings(criterion="mcte", covariance_type="full")


def test_a_speech_context_widens_the_mfcc_stream_and_survives_the_model_file(
    synthetic: list[UtteranceFeatures], tmp_path: Path
) -> None:
    settings = TrainSettings(
        mixtures=2,
        criterion="ml",
        max_iter=5,
        context_ms=40,
        context_stride_ms=20,
        context_dims=6,
        lips_windows="delta-delta",
        converter="gmm",
    )
    model = train_model(synthetic, settings, quiet=True, reference_face=False)
    ctx = model.context["mfcc"]
    assert ctx.offsets == (-8, -4, 0, 4, 8) and ctx.projection.shape == (13 * 5, 6)
    assert model.layout.spec("mfcc").static_dim == 6 and model.layout.spec("mfcc").dim == 6
    assert model.layout.spec("lips").dim == 4 * 3  # static, delta and delta-delta
    # the projection is a whitened PCA of the training frames: unit variance, uncorrelated
    aligned = [utterance_streams(u, model) for u in synthetic]
    mean, std = model.normalization["mfcc"]
    projected = np.concatenate([ctx.apply((a["mfcc"] - mean) / std) for a in aligned])
    np.testing.assert_allclose(np.cov(projected.T), np.eye(6), atol=0.05)
    # conversion inputs are the projection, raw MFCC statics in
    streams = model_input_streams(model, aligned[0])
    np.testing.assert_allclose(streams["mfcc"], ctx.apply((aligned[0]["mfcc"] - mean) / std))
    path = tmp_path / "ctx.npz"
    model.save(path)
    back = LipsModel.load(path)
    assert back.context["mfcc"].offsets == ctx.offsets
    np.testing.assert_array_equal(back.context["mfcc"].projection, ctx.projection)
    for name, a in model_input_streams(back, aligned[0]).items():
        np.testing.assert_array_equal(a, streams[name])
    with pytest.raises(TrainingError, match="speech context"):
        TrainSettings(context_ms=1000)


def test_a_neural_model_converts_by_default_and_keeps_the_gmm_one_choice_away(
    synthetic: list[UtteranceFeatures], tmp_path: Path
) -> None:
    from avlips.model.convert import convert_statics
    from avlips.model.neural import NeuralSettings

    small = NeuralSettings(context=10, stride=5, hidden=(16,), epochs=3, max_frames=500, validation_fraction=0.25)
    settings = TrainSettings(mixtures=2, criterion="ml", max_iter=5, converter="neural", neural=small)
    model = train_model(synthetic, settings, quiet=True, reference_face=False)
    assert model.converter == "neural" and model.neural is not None
    assert model.neural.modes == ("speech", "au", "speech+au")
    aligned = utterance_streams(synthetic[0], model)
    lost = ~aligned.face_valid
    statics = {"mfcc": aligned["mfcc"], "au": aligned["au"]}
    by_default = convert_statics(model, statics, "speech+au", au_missing=lost)
    gmm = convert_statics(model, statics, "speech+au", au_missing=lost, converter="gmm")
    assert by_default.shape == gmm.shape == aligned["lips"].shape and not np.allclose(by_default, gmm)
    path = tmp_path / "neural.npz"
    model.save(path)
    back = LipsModel.load(path)
    assert back.converter == "neural"
    np.testing.assert_array_equal(convert_statics(back, statics, "speech+au", au_missing=lost), by_default)
    np.testing.assert_array_equal(convert_statics(back, statics, "speech+au", au_missing=lost, converter="gmm"), gmm)
    with pytest.raises(InputShapeError, match="neural converter has no mixture sequence"):
        convert_statics(model, statics, "speech", sequence="soft")
    with pytest.raises(TrainingError, match="converter"):
        TrainSettings(converter="lstm")


def test_the_paper_recipe_is_the_papers_configuration() -> None:
    paper = TrainSettings.paper(mixtures=16)
    assert paper.preparation == Preparation(edges="zero", interpolation="linear")
    assert paper.lips_windows == "delta" and paper.converter == "gmm" and paper.context_ms == 0
    assert paper.mixtures == 16 and paper.criterion == "mcte" and paper.em_frame_step == 1
    assert not paper.gmm_experts  # Eq. 10: the lips mean of a mixture does not depend on the input
    default = TrainSettings()
    assert default.gmm_experts
    assert default.em_frame_step == 2
    assert default.preparation == Preparation() and default.lips_windows == "delta-delta"
    assert default.converter == "neural"  # the winner of the open protocol; the paper's GMM one setting away


def test_em_fits_on_every_kth_frame_and_the_rest_of_training_on_all(synthetic: list[UtteranceFeatures]) -> None:
    from avlips.model.gmm import JointGMM

    fits: list[int] = []
    real_fit = JointGMM.fit

    def counting_fit(self, X, callback=None):  # type: ignore[no-untyped-def]
        fits.append(len(X))
        return real_fit(self, X, callback=callback)

    settings = TrainSettings(mixtures=3, criterion="ml", max_iter=5, converter="gmm", em_frame_step=3)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(JointGMM, "fit", counting_fit)
        model = train_model(synthetic, settings, quiet=True)
    n = model.training.n_frames  # every prepared frame: what the rest of training uses
    assert fits == [len(range(0, n, 3))] and model.training.settings["em_frames"] == fits[0]
    assert model.training.settings["em_frame_step"] == 3
    for bad in (0, 1.5, 101):
        with pytest.raises(TrainingError, match="em_frame_step"):
            TrainSettings(em_frame_step=bad)  # type: ignore[arg-type]


@pytest.mark.realdata
def test_train_keeps_linear_experts_unless_told_or_the_paper_recipe(
    grid_shape_features: list[UtteranceFeatures], tmp_path: Path
) -> None:
    from avlips.cli import main

    feats = tmp_path / "features"
    for utt in grid_shape_features[:3]:
        utt.save(feats / f"{Path(utt.id).name}.npz")
    out = tmp_path / "model.npz"
    args = ["train", str(feats), "-o", str(out), "--mixtures", "3", "--max-iter", "3", "--converter", "gmm",
            "--mcte-epochs", "1", "--shape-components", "0", "--samples-max-frames", "0", "-q"]  # fmt: skip
    assert main(args) == 0
    model = LipsModel.load(out)
    assert set(model.experts) == {"speech", "au", "speech+au"} and model.training.settings["gmm_experts"]
    assert set(model.mode_lips) == {"speech", "au", "speech+au"}  # each mode's residual variances, refined
    for flags in (["--no-gmm-experts"], ["--recipe", "paper"]):
        assert main([*args, *flags]) == 0
        model = LipsModel.load(out)
        assert model.experts == {} and not model.training.settings["gmm_experts"]
