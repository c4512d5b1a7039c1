"""The avatar outputs of a model: ``animate --format`` to files and standard output, the calibration in the model
file, the scores against the true video, and a glTF head driven by the written ARKit curves."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from avlips.animate import animate, output_format
from avlips.avatar import frame_fields
from avlips.avatar_export import read_rhubarb_json, read_rhubarb_tsv, read_weights
from avlips.blendshapes import ARKIT_MOUTH_NAMES
from avlips.cli import main
from avlips.errors import AvlipsError, FaceNotFoundError, ModelFormatError
from avlips.evaluation.score import score_model
from avlips.model.io import LipsModel
from avlips.visemes import OCULUS_VISEMES, RHUBARB_SHAPES, MouthCue


def test_the_output_format_follows_the_extension_or_the_flag() -> None:
    assert output_format("a.mp4", None) == "video" and output_format("a.csv", None) == "pca"
    assert output_format("head.glb", None) == "gltf" == output_format("head.GLTF", None)  # a head is gltf's
    assert output_format("a.json", "rhubarb-json") == "rhubarb-json" and output_format("-", "arkit") == "arkit"
    for name, fmt, message in (
        ("-", None, "needs --format"),
        ("a.tsv", "arkit", r"--format arkit writes .csv or .json files, not '.tsv'"),
        ("-", "video", "cannot go to standard output"),
        ("a.txt", None, "unknown trajectory format"),
        ("a.json", "blendshapes", "unknown output format"),
    ):
        with pytest.raises(AvlipsError, match=message):
            output_format(name, fmt)
    with pytest.raises(AvlipsError, match="rhubarb-tsv$"):  # only the formats that can go there
        output_format("-", None)


@pytest.fixture(scope="module")
def model_file(grid_shape_model: LipsModel, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("avatar") / "model.npz"
    grid_shape_model.save(path)
    return path


@pytest.mark.realdata
def test_animate_writes_every_avatar_format(model_file: Path, s1_videos: list[Path], tmp_path: Path) -> None:
    clip = s1_videos[4]  # not trained on
    arkit = tmp_path / "w.json"
    result = animate(model_file, audio=clip, output=arkit, format="arkit")
    track = read_weights(arkit)
    assert track.names == ARKIT_MOUTH_NAMES and track.weights.shape == (len(result.trajectory.times), 27)
    assert 0 <= track.weights.min() and track.weights.max() <= 1
    jaw = track.weights[:, ARKIT_MOUTH_NAMES.index("jawOpen")]
    assert jaw.max() > 0.3 and jaw[:5].max() < 0.2  # speech opens the jaw; the clip starts in silence, closed
    # the AUs are predicted in every mode (here speech: the camera gives none)
    assert result.trajectory.au is None and result.trajectory.extra["au_predicted"].shape == (len(jaw), 4)
    au_open = result.trajectory.extra["au_predicted"][:, 1]
    assert np.corrcoef(au_open, jaw)[0, 1] > 0.8
    csv = tmp_path / "v.csv"
    animate(model_file, audio=clip, output=csv, format="visemes")
    visemes = read_weights(csv)
    assert visemes.names == OCULUS_VISEMES
    np.testing.assert_allclose(visemes.weights.sum(axis=1), 1.0, atol=1e-9)
    sil = visemes.weights[:, OCULUS_VISEMES.index("sil")]
    assert sil[0] == 1.0 and sil[-1] == 1.0 and sil.min() < 0.5  # the pauses (the clip's silences) are silence
    cues_json = tmp_path / "cues.json"
    animate(model_file, audio=clip, output=cues_json, format="rhubarb-json", video=clip)
    doc = json.loads(cues_json.read_text())
    assert set(doc) == {"metadata", "mouthCues"} and set(doc["metadata"]) == {"soundFile", "duration"}
    assert all(set(c) == {"start", "end", "value"} and c["value"] in RHUBARB_SHAPES for c in doc["mouthCues"])
    cues, sound, duration = read_rhubarb_json(cues_json)
    assert sound == str(clip.absolute()) and abs(duration - 2.98) < 0.02 and len({c.value for c in cues}) >= 3
    # X is Rhubarb's pause shape: the clip's leading and trailing silences, and no cue of X shorter than a pause
    assert cues[0].value == "X" and cues[-1].value == "X"
    assert all(c.end - c.start >= 0.34 for c in cues if c.value == "X")
    tsv = tmp_path / "cues.tsv"
    animate(model_file, audio=clip, output=tsv, format="rhubarb-tsv", video=clip)
    assert [c.value for c in read_rhubarb_tsv(tsv)][:-1] == [c.value for c in cues][: len(read_rhubarb_tsv(tsv)) - 1]


@pytest.mark.realdata
def test_the_pauses_do_not_depend_on_the_recording_level(
    model_file: Path, s1_videos: list[Path], tmp_path: Path
) -> None:
    from avlips.media import Audio, read_audio, write_audio

    audio = read_audio(s1_videos[4])
    idle = {}
    for gain in (1.0, 0.1, 3.0):  # -20 dB and +10 dB: each recording is split on its own level
        wav = tmp_path / f"gain{gain}.wav"
        write_audio(wav, Audio(np.clip(audio.samples * gain, -1, 1).astype(np.float32), audio.sample_rate))
        out = tmp_path / f"gain{gain}.json"
        notes = animate(model_file, audio=wav, output=out, format="rhubarb-json").notes
        cues, _, _ = read_rhubarb_json(out)
        idle[gain] = [(c.start, c.end) for c in cues if c.value == "X"]
        # the lips, though, follow loudness: a level far from the training recordings' is noted
        quiet = [n for n in notes if "dB quieter than the speaker's training recordings" in n]
        assert len(quiet) == (gain == 0.1), (gain, notes)
    assert idle[1.0] and idle[0.1] == idle[1.0] and idle[3.0] == idle[1.0]
    # what the pauses hold is not the speech's level: a gated silence, or a noise floor, is not noted
    rate = audio.sample_rate
    gated = audio.samples.copy()
    gated[: int(0.4 * rate)] = 0.0
    gated[-int(0.4 * rate) :] = 0.0
    noisy = audio.samples + np.random.default_rng(0).normal(0, 0.01, audio.samples.size).astype(np.float32)
    for name, samples in (("gated", gated), ("noisy", noisy)):
        wav = tmp_path / f"{name}.wav"
        write_audio(wav, Audio(np.clip(samples, -1, 1).astype(np.float32), rate))
        notes = animate(model_file, audio=wav, output=tmp_path / f"{name}.json", format="rhubarb-json").notes
        assert not [n for n in notes if "than the speaker's training recordings" in n], (name, notes)


@pytest.mark.realdata
def test_digital_silence_is_one_pause(model_file: Path, tmp_path: Path) -> None:
    from avlips.media import Audio, write_audio
    from avlips.streaming.live import run_live

    wav = tmp_path / "silent.wav"  # a muted take: every frame at the floor, no two levels to split
    write_audio(wav, Audio(np.zeros(48000, dtype=np.float32), 16000))
    for run in (animate, run_live):
        run(model_file, audio=wav, output=tmp_path / "s.json", format="rhubarb-json")
        assert read_rhubarb_json(tmp_path / "s.json")[0] == [MouthCue(0.0, 3.0, "X")]
        run(model_file, audio=wav, output=tmp_path / "v.csv", format="visemes")
        assert np.all(read_weights(tmp_path / "v.csv").weights[:, OCULUS_VISEMES.index("sil")] == 1.0)


@pytest.mark.realdata
def test_a_data_output_from_speech_alone_needs_no_face_in_its_video(
    model_file: Path, s1_videos: list[Path], tmp_path: Path
) -> None:
    from avlips.media import read_audio, write_video

    grey = tmp_path / "grey.mp4"  # a video without a face: it sets only the frame rate of a speech-only output
    write_video(grey, np.full((75, 96, 128, 3), 128, np.uint8), 25, audio=read_audio(s1_videos[4], sample_rate=16000))
    result = animate(model_file, audio=grey, video=grey, mode="speech", output=tmp_path / "w.json", format="arkit")
    assert result.mode == "speech" and read_weights(tmp_path / "w.json").weights.shape[0] == 75
    with pytest.raises(FaceNotFoundError):  # the AUs of the video are another matter
        animate(model_file, audio=grey, video=grey, output=tmp_path / "v.json", format="arkit")


@pytest.mark.realdata
def test_the_cues_do_not_depend_on_the_output_frame_rate(
    model_file: Path, s1_videos: list[Path], tmp_path: Path
) -> None:
    from avlips.streaming.live import run_live

    cues = {}
    for fps in (10.0, 25.0, 60.0):  # decided at visemes.CUE_RATE whatever --fps says
        animate(model_file, audio=s1_videos[4], output=tmp_path / f"a{fps}.json", format="rhubarb-json", fps=fps)
        cues[fps] = read_rhubarb_json(tmp_path / f"a{fps}.json")[0]
    assert cues[10.0] == cues[25.0] == cues[60.0] and len(cues[25.0]) >= 4
    run_live(model_file, s1_videos[4], output=tmp_path / "l.json", format="rhubarb-json", fps=60, lookahead_ms=5000,
             past_ms=5000)  # fmt: skip
    assert read_rhubarb_json(tmp_path / "l.json")[0] == cues[25.0]


@pytest.mark.realdata
def test_a_crafted_model_that_converts_to_no_face_is_refused_naming_it(
    model_file: Path, s1_videos: list[Path], tmp_path: Path
) -> None:
    from avlips.fileio import load_npz, save_npz
    from avlips.model.io import FORMAT, VERSION
    from avlips.streaming.live import run_live

    arrays, meta = load_npz(model_file, kind=FORMAT, versions=(VERSION,), error=ModelFormatError)
    # finite and of the right shapes, so they load: scaled by 1e12 they convert to 1e14, which no mouth image gives
    for key, converter, what in (
        ("experts.speech.weight", "gmm", "lips coefficients"),
        ("norm.mfcc.std", "neural", "lips coefficients"),
        ("shape.experts.speech.weight", "gmm", "lip-shape coefficients"),
    ):
        bad = tmp_path / f"{key}.npz"
        scale = 1e-12 if key.endswith("std") else 1e12
        save_npz(bad, {**arrays, key: scale * np.asarray(arrays[key])}, meta)
        out = tmp_path / "w.csv"
        message = f"{key}.npz: the model converts to {what} of .* beyond what any face gives"
        with pytest.raises(ModelFormatError, match=message):
            animate(bad, audio=s1_videos[4], output=out, format="arkit", converter=converter)
        with pytest.raises(ModelFormatError, match=message):
            run_live(bad, s1_videos[4], output=out, format="arkit", converter=converter)
        assert not out.exists()
    # arrays that would turn possible coefficients into frozen or saturated weights, or render garbage: at load
    for key, scale, message in (
        ("norm.mfcc.std", 1e12, "normalisation of 'mfcc' holds .* beyond any feature's"),
        ("eigenlips.mean", 1e12, r"eigenlips mean must be grey levels in \[0, 255\]"),
        ("shape.basis.neutral", 1e12, "lip-shape neutral holds .* beyond any face's"),
        ("shape.calibration.full", 1e-12, r"full scales must be within \[0.0001, 2\]"),
        ("gmm.means", 1e12, "GMM means or covariances beyond any trained on features"),
    ):
        bad = tmp_path / f"load-{key}.npz"
        save_npz(bad, {**arrays, key: scale * np.asarray(arrays[key])}, meta)
        with pytest.raises(ModelFormatError, match=f"load-{key}.npz: .*{message}"):
            LipsModel.load(bad)


@pytest.mark.realdata
def test_an_npz_keeps_the_avatar_outputs_at_the_feature_rate(
    model_file: Path, s1_videos: list[Path], tmp_path: Path
) -> None:
    out = tmp_path / "all.npz"
    result = animate(model_file, audio=s1_videos[4], output=out)
    data = np.load(out)
    n = result.lips.shape[0]
    assert data["arkit_native"].shape == (n, 27) and data["au_predicted_native"].shape == (n, 4)
    assert data["visemes_native"].shape == (n, 15) and data["shape_native"].shape == (n, 6)


@pytest.mark.realdata
def test_cli_writes_to_standard_output(
    model_file: Path, s1_videos: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["animate", str(model_file), "--audio", str(s1_videos[4]), "--format", "rhubarb-tsv", "-o", "-"]) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert lines[0].startswith("0.00\t") and all(len(line.split("\t")) == 2 for line in lines)
    assert "wrote standard output" in err  # messages go to stderr when the data goes to stdout
    assert main(["animate", str(model_file), "--audio", str(s1_videos[4]), "--format", "pca", "-o", "-", "-q"]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines()[0].startswith("frame,time,pca_0") and err == ""
    assert main(["animate", str(model_file), "--audio", str(s1_videos[4]), "-o", "-"]) == 1
    assert "needs --format" in capsys.readouterr().err


@pytest.mark.realdata
def test_a_model_without_the_lip_shape_says_how_to_get_one(
    grid_shape_model: LipsModel, s1_videos: list[Path], tmp_path: Path
) -> None:
    bare = dataclasses.replace(grid_shape_model, shape=None, neural=None, converter="gmm")
    out = tmp_path / "w.json"
    with pytest.raises(ModelFormatError, match="no lip-shape target.*avlips extract"):
        animate(bare, audio=s1_videos[4], output=out, format="arkit")
    assert not out.exists()


@pytest.mark.realdata
def test_the_calibration_survives_the_model_file_and_crafted_ones_are_refused(
    model_file: Path, grid_shape_features: list[Any], tmp_path: Path
) -> None:
    from avlips.fileio import load_npz, save_npz
    from avlips.model.io import FORMAT, VERSION

    model = LipsModel.load(model_file)
    assert model.shape is not None and model.shape.calibration is not None
    assert model.shape.calibration.full[ARKIT_MOUTH_NAMES.index("jawOpen")] > 0.03  # the speaker's jaw range, in E
    arrays, meta = load_npz(model_file, kind=FORMAT, versions=(VERSION,), error=ModelFormatError)
    bad = tmp_path / "bad.npz"
    save_npz(bad, {**arrays, "shape.calibration.full": -np.asarray(arrays["shape.calibration.full"])}, meta)
    with pytest.raises(ModelFormatError, match=r"bad.npz: the blendshape calibration's full scales must be within"):
        LipsModel.load(bad)
    save_npz(bad, {**arrays, "shape.calibration.full": 1e12 * np.asarray(arrays["shape.calibration.full"])}, meta)
    with pytest.raises(ModelFormatError, match=r"bad.npz: .*full scales must be within \[0.0001, 2\]"):
        LipsModel.load(bad)  # (it would freeze every weight at 0)
    # the pause level: between the clips' silence and their speech (GRID clips start in silence)
    assert model.shape.pause_level is not None
    clip = grid_shape_features[0]
    assert np.median(clip.mfcc[:20, 0]) < model.shape.pause_level < np.percentile(clip.mfcc[:, 0], 90)
    for value in (np.array(np.nan), np.zeros(2), np.array(-300, dtype=np.float32), np.array(1e308)):
        save_npz(bad, {**arrays, "shape.pause_level": value}, meta)
        with pytest.raises(ModelFormatError, match="bad.npz: shape target pause_level must be one finite float64"):
            LipsModel.load(bad)
    # a model from before the pause level loads, and its cues take X from the lips
    old = {k: v for k, v in arrays.items() if k != "shape.pause_level"}
    save_npz(bad, old, {**meta, "shape": [k for k in meta["shape"] if k != "pause_level"]})
    assert LipsModel.load(bad).shape.pause_level is None


@pytest.mark.realdata
def test_score_reports_the_avatar_outputs(grid_shape_model: LipsModel, grid_shape_features: list[Any]) -> None:
    results = score_model(grid_shape_model, grid_shape_features[4:], modes=("speech", "speech+au"))
    by = {(e["mode"], e["converter"]): e["avatar"] for e in results}
    for key, a in by.items():
        assert a is not None and a["n_utterances"] == 1, key
        assert -1 <= a["jaw_open_corr"] <= 1 and 0 <= a["rhubarb_agreement"] <= 1
        assert "jawOpen" in a["mouth_names"]
    # an unseen clip's jaw is followed (four training clips make a weak model: the figures of the README come from
    # benchmarks/avatar_targets.py on the open protocol)
    for mode in ("speech", "speech+au"):
        assert by[(mode, "neural")]["jaw_open_corr"] > 0.6, mode


@pytest.mark.realdata
def test_streamed_frames_carry_the_avatar_fields(grid_shape_model: LipsModel, grid_shape_features: list[Any]) -> None:
    from avlips.media import read_audio
    from avlips.streaming import StreamingConverter

    held = grid_shape_features[4]
    conv = StreamingConverter(grid_shape_model, "speech")
    conv.push_audio(read_audio(held.source, sample_rate=16000).samples)
    conv.flush()
    frames = conv.pull_all()
    assert grid_shape_model.shape is not None and frames.shape is not None
    fields = frame_fields(grid_shape_model.shape, frames.shape)
    assert fields["arkit"].shape == (len(frames.times), 27) and fields["visemes"].shape == (len(frames.times), 15)
    assert fields["au_predicted"].shape == (len(frames.times), 4)
    assert fields["arkit"][:, ARKIT_MOUTH_NAMES.index("jawOpen")].max() > 0.3


@pytest.mark.realdata
def test_animate_drives_a_gltf_head(model_file: Path, s1_videos: list[Path], tmp_path: Path) -> None:
    pygltflib = pytest.importorskip("pygltflib")
    from test_gltf import make_head, read_accessor  # the test asset, made in the test (tests/ is on the path)

    head = tmp_path / "head.glb"
    names = ["jawOpen", "mouthSmileLeft", "mouthFunnel"]
    make_head(head, names)
    out = tmp_path / "talking.glb"
    result = animate(model_file, audio=s1_videos[4], output=out, format="gltf", rig=head)
    assert any("24 of the 27 ARKit names have no morph target" in n for n in result.notes)
    gltf = pygltflib.GLTF2().load(str(out))
    (animation,) = gltf.animations
    assert animation.channels[0].target.path == "weights"
    times = read_accessor(gltf, animation.samplers[0].input)
    weights = read_accessor(gltf, animation.samplers[0].output).reshape(len(times), -1)
    arkit = tmp_path / "w.csv"
    animate(model_file, audio=s1_videos[4], output=arkit, format="arkit")
    track = read_weights(arkit)
    np.testing.assert_allclose(times, track.times, atol=1e-6)
    jaw = track.weights[:, ARKIT_MOUTH_NAMES.index("jawOpen")]
    np.testing.assert_allclose(weights[:, names.index("jawOpen")], jaw, atol=1e-6)  # the head's jaw follows the curve
    for name, bad, message in (
        ("x.glb", dict(format="gltf"), "needs --rig"),
        ("x.json", dict(format="arkit", rig=head), "--rig is the head"),
        ("x.json", dict(format="arkit", extended_shapes="GH"), "--extended-shapes is Rhubarb's option"),
    ):
        with pytest.raises(AvlipsError, match=message):
            animate(model_file, audio=s1_videos[4], output=tmp_path / name, **bad)  # type: ignore[arg-type]
    with pytest.raises(AvlipsError, match="head.glb: the output would overwrite the rig"):
        animate(model_file, audio=s1_videos[4], output=head, format="gltf", rig=head)  # the head is never overwritten
    with pytest.raises(AvlipsError, match="cannot go to standard output"):
        animate(model_file, audio=s1_videos[4], output="-", format="gltf", rig=head)


@pytest.mark.realdata
def test_train_flags_leave_out_the_lip_shape_and_the_library(grid_shape_features: list[Any], tmp_path: Path) -> None:
    feats = tmp_path / "features"
    for utt in grid_shape_features[:3]:
        utt.save(feats / f"{Path(utt.id).name}.npz")
    out = tmp_path / "model.npz"
    args = ["train", str(feats), "-o", str(out), "--mixtures", "3", "--max-iter", "3", "--converter", "gmm", "-q"]
    assert main([*args, "--shape-components", "0", "--samples-max-frames", "0"]) == 0
    model = LipsModel.load(out)
    assert model.shape is None and getattr(model, "samples", None) is None
    assert model.training.settings["shape_components"] == 0
    assert main([*args, "--shape-components", "3"]) == 0
    model = LipsModel.load(out)
    assert model.shape is not None and model.shape.n_components == 3 and model.shape.calibration is not None
    with pytest.raises(SystemExit):
        main([*args, "--shape-components", "-1"])


@pytest.mark.realdata
def test_live_json_lines_carry_the_avatar_outputs(
    model_file: Path, s1_videos: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["live", str(model_file), "--audio", str(s1_videos[4]), "-o", "-", "-q"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) > 500  # 5 ms frames of a 3 s clip
    assert all(len(r["arkit"]) == 27 and len(r["visemes"]) == 15 and len(r["au_predicted"]) == 4 for r in rows)
    jaw = np.array([r["arkit"][ARKIT_MOUTH_NAMES.index("jawOpen")] for r in rows])
    # opens in speech; in the leading silence (a small model of few clips) well below that
    assert jaw.max() > 0.3 and jaw[:40].max() < 0.3 * jaw.max()


@pytest.mark.realdata
def test_live_writes_animates_formats_from_the_streamed_frames(
    model_file: Path, s1_videos: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from avlips.streaming.live import run_live

    clip = s1_videos[4]
    # with look-ahead and past beyond the clip the stream is the offline conversion: the same files as animate's
    for fmt, name in (("rhubarb-json", "cues.json"), ("rhubarb-tsv", "cues.tsv"), ("arkit", "w.csv")):
        live, offline = tmp_path / f"live-{name}", tmp_path / f"animate-{name}"
        report = run_live(model_file, clip, output=live, format=fmt, lookahead_ms=5000, past_ms=5000)
        animate(model_file, audio=clip, output=offline, format=fmt)
        assert report.output == live
        if fmt == "arkit":
            a, b = read_weights(live), read_weights(offline)
            np.testing.assert_allclose(a.times, b.times, atol=1e-9)
            np.testing.assert_allclose(a.weights, b.weights, atol=1e-6)
        elif fmt == "rhubarb-json":
            assert read_rhubarb_json(live) == read_rhubarb_json(offline)
            assert read_rhubarb_json(live)[0][0].value == "X"  # the pauses of the streamed audio
        else:
            assert read_rhubarb_tsv(live) == read_rhubarb_tsv(offline)
    # at the default look-ahead, to standard output, at another frame rate
    assert main(["live", str(model_file), "--audio", str(clip), "--format", "visemes", "--fps", "60", "-o", "-",
                 "-q"]) == 0  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    assert doc["fps"] == 60.0 and doc["names"] == list(OCULUS_VISEMES) and abs(len(doc["frames"]) - 60 * 2.98) < 1
    assert (doc["meta"]["model"], doc["meta"]["mode"], doc["meta"]["converter"]) == (str(model_file), "speech",
                                                                                      "neural")  # fmt: skip
    assert main(["live", str(model_file), "--audio", str(clip), "--format", "pca", "-o", "-", "-q"]) == 0
    assert capsys.readouterr().out.splitlines()[0].startswith("frame,time,pca_0")
    # options that do not go together are usage errors (exit 2, as argparse's); outputs it cannot write, errors (1)
    for args, message, status in (
        (["--fps", "30", "-o", str(tmp_path / "t.csv")], "--fps sets the frame rate of the avatar formats", 2),
        (["--format", "arkit", "-o", str(tmp_path / "t.tsv")], "--format arkit writes .csv or .json files", 1),
        (["-o", str(tmp_path / "x.mp4")], "live renders no video", 1),
        (["--format", "arkit", "--extended-shapes", "GH", "-o", str(tmp_path / "t.csv")], "Rhubarb's option", 2),
        (["--format", "gltf", "-o", str(tmp_path / "x.glb")], "needs --rig", 2),
        (["--format", "gltf", "--rig", str(tmp_path / "x.glb"), "-o", "-"], "cannot go to standard output", 1),
    ):
        code = main(["live", str(model_file), "--audio", str(clip), *args, "-q"])
        err = capsys.readouterr().err
        assert code == status and message in err, (args, code, err)
    with pytest.raises(SystemExit) as usage:  # a value no option takes is a usage error, as argparse's own
        main(["live", str(model_file), "--audio", str(clip), "--format", "rhubarb-json", "--extended-shapes", "GQ",
              "-o", str(tmp_path / "c.json")])  # fmt: skip
    assert usage.value.code == 2 and "extended shapes must be some of G, H, X" in capsys.readouterr().err
    with pytest.raises(SystemExit) as usage:
        main(["score", str(model_file), str(tmp_path), "-o", str(tmp_path / "r"), "--modes", "speech,speech"])
    assert usage.value.code == 2 and "modes repeat" in capsys.readouterr().err
    assert not (tmp_path / "t.csv").exists() and not (tmp_path / "c.json").exists()  # refused before any work
    from avlips.errors import MediaError
    from avlips.media import Audio, read_audio, write_audio

    short = tmp_path / "short.wav"  # 50 ms: animate refuses it, and so does live for the formats it writes at the end
    write_audio(short, Audio(read_audio(clip, sample_rate=16000).samples[:800], 16000))
    for name, fmt in (("s.tsv", "rhubarb-tsv"), ("s.csv", None)):  # the trajectory too, as animate's
        with pytest.raises(MediaError, match="short.wav: the audio lasts 0.050 s, too short to animate"):
            run_live(model_file, short, output=tmp_path / name, format=fmt)
        assert not (tmp_path / name).exists()
    pytest.importorskip("pygltflib")
    from test_gltf import make_head  # the test asset, made in the test (tests/ is on the path)

    head, out = tmp_path / "head.glb", tmp_path / "talking.glb"
    make_head(head, ["jawOpen", "mouthFunnel"])
    report = run_live(model_file, clip, output=out, format="gltf", rig=head)
    assert report.output == out and out.stat().st_size > head.stat().st_size
    assert any("25 of the 27 ARKit names have no morph target" in n for n in report.notes)


@pytest.mark.realdata
def test_gv_on_an_avatar_format_says_the_lip_shape_is_left_as_generated(
    model_file: Path, s1_videos: list[Path], tmp_path: Path
) -> None:
    plain = animate(model_file, audio=s1_videos[4], output=tmp_path / "a.json", format="arkit")
    corrected = animate(model_file, audio=s1_videos[4], output=tmp_path / "b.json", format="arkit", gv="postfilter")
    assert any("--gv corrects the eigenlips trajectory" in n for n in corrected.notes)
    assert not any("--gv" in n for n in plain.notes)
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()  # what the note says
