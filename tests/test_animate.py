from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import av
import numpy as np
import pytest
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from avlips.animate import (
    OTHER_SPEAKER_RESIDUAL,
    AnimationInputs,
    animate,
    check_model,
    default_portrait,
    eigenlips_residual,
    length_mismatch_note,
    load_portrait,
    model_eigenlips,
    portrait_transform,
    prepare_inputs,
    resolve_mode,
    write_outputs,
)
from avlips.blas import one_blas_thread
from avlips.cli import main
from avlips.corpus import UtteranceFeatures, extract_recording
from avlips.errors import AvlipsError, FaceNotFoundError, MediaError, ModelFormatError
from avlips.export import AU_NAMES, read_trajectory
from avlips.features.config import FeatureConfig
from avlips.features.eigenlips import Eigenlips
from avlips.features.mouth import crop_mouths
from avlips.media import Audio, read_audio, read_video, write_audio, write_video
from avlips.model.io import LipsModel
from avlips.render import RenderSettings, feathered_mask, invert_affine, smooth_transforms
from avlips.streams import JointLayout, default_streams, resample_to_times

CONFIG = FeatureConfig()


@pytest.fixture(scope="module")
def clip(s1_videos: list[Path]) -> Path:
    return s1_videos[0]


@pytest.fixture(scope="module")
def inputs(clip: Path) -> AnimationInputs:
    return prepare_inputs(clip, CONFIG, video=clip)


@pytest.fixture(scope="module")
def train_features(s1_videos: list[Path]) -> list[UtteranceFeatures]:
    return [extract_recording(p, config=CONFIG) for p in s1_videos[1:3]]


@pytest.fixture(scope="module")
def eigenlips(train_features: list[UtteranceFeatures], inputs: AnimationInputs) -> Eigenlips:
    """Eigenlips fitted on a few s1 clips (the animated clip among them), as a model's basis would be."""
    assert inputs.utterance is not None
    crops = [utt.mouth for utt in train_features] + [inputs.utterance.mouth]
    return Eigenlips(CONFIG.n_lips_components).fit(np.concatenate(crops))


@pytest.fixture(scope="module")
def model_path(train_features: list[UtteranceFeatures], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small real model (ML, 4 mixtures) trained on two s1 clips."""
    from avlips.training import TrainSettings, train_model

    path = tmp_path_factory.mktemp("model") / "model.npz"
    train_model(
        train_features, TrainSettings(mixtures=4, criterion="ml", max_iter=10, converter="gmm"), quiet=True
    ).save(path)
    return path


@pytest.fixture(scope="module")
def true_lips(inputs: AnimationInputs, eigenlips: Eigenlips) -> np.ndarray:
    """The clip's own eigenlips coefficients on the MFCC clock: the trajectory a perfect conversion would give."""
    assert inputs.utterance is not None and inputs.video_times is not None
    coefs = eigenlips.transform(inputs.utterance.mouth)
    return resample_to_times(coefs, inputs.video_times, inputs.mfcc_times)


def _stand_in_model(eig: Eigenlips, config: FeatureConfig = CONFIG, streams: tuple[str, ...] = ("mfcc", "au")):
    """What animate needs of a LipsModel, for the checks that come before any conversion."""
    specs = tuple(s for s in default_streams() if s.name in (*streams, "lips"))
    return SimpleNamespace(feature_config=config, layout=JointLayout(specs), eigenlips=eig)


def _mouth_crops(frames: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    return crop_mouths(frames, transforms, CONFIG)


@pytest.mark.realdata
def test_rendered_video_reproduces_the_mouth_with_duration_rate_and_audio(
    tmp_path: Path, clip: Path, inputs: AnimationInputs, eigenlips: Eigenlips, true_lips: np.ndarray
) -> None:
    out = tmp_path / "out.mp4"
    timings: dict[str, float] = {}
    traj = write_outputs(out, inputs, true_lips, "speech+au", eigenlips=eigenlips, timings=timings)
    assert set(timings) == {"render", "encode"}
    original = read_video(clip)
    video = read_video(out)
    assert video.n_frames == original.n_frames == traj.times.shape[0]
    assert video.fps == pytest.approx(25.0) and video.frames.shape[1:] == original.frames.shape[1:]
    assert video.duration == pytest.approx(original.duration, abs=1e-6)
    sound, back = read_audio(clip), read_audio(out)
    assert back.duration == pytest.approx(sound.duration, abs=0.03)
    # In sync: the audio tracks correlate best at zero lag (AAC's priming delay is removed by the decoder).
    n = min(len(sound.samples), len(back.samples)) - 2000
    lags = range(-400, 401, 20)
    corr = [
        np.dot(sound.samples[1000 : 1000 + n - 800], back.samples[1000 + lag : 1000 + lag + n - 800]) for lag in lags
    ]
    assert abs(list(lags)[int(np.argmax(corr))]) <= 20

    assert inputs.transforms is not None
    smooth = smooth_transforms(inputs.transforms, sigma_frames=RenderSettings().transform_sigma_s * 25.0)
    own = _mouth_crops(original.frames, inputs.transforms)
    rendered = _mouth_crops(video.frames, inputs.transforms)
    psnr = peak_signal_noise_ratio(own, rendered)
    ssim = float(np.mean([structural_similarity(a, b, channel_axis=2) for a, b in zip(own, rendered, strict=True)]))
    print(f"mouth region after H.264: PSNR {psnr:.2f} dB, SSIM {ssim:.3f}")
    assert psnr > 28.0 and ssim > 0.85
    # Outside the blend mask only the codec touched the frame: as close to the original as a plain re-encode is.
    import cv2

    plain = tmp_path / "plain.mp4"
    write_video(plain, original.frames, original.fps)
    reencoded = read_video(plain).frames
    mask = feathered_mask(CONFIG.mouth_height, CONFIG.mouth_width)
    for i in (0, 37, 74):
        alpha = cv2.warpAffine(mask, smooth[i], original.frames.shape[2:0:-1], flags=cv2.WARP_INVERSE_MAP)
        outside = cv2.dilate((alpha > 0).astype(np.uint8), np.ones((17, 17), np.uint8)) == 0
        ours = np.abs(video.frames[i].astype(int) - original.frames[i].astype(int))[outside].mean()
        codec = np.abs(reencoded[i].astype(int) - original.frames[i].astype(int))[outside].mean()
        assert ours < 1.1 * codec + 0.2, f"frame {i}: {ours:.2f} vs {codec:.2f} for a plain re-encode"


@pytest.mark.realdata
def test_side_by_side_and_another_frame_rate(
    tmp_path: Path, inputs: AnimationInputs, eigenlips: Eigenlips, true_lips: np.ndarray
) -> None:
    out = tmp_path / "sbs.mp4"
    write_outputs(out, inputs, true_lips, "speech+au", eigenlips=eigenlips, review=True, fps=10.0)
    with av.open(str(out)) as c:
        stream = c.streams.video[0]
        assert (stream.width, stream.height) == (720, 288)
        assert float(stream.average_rate) == pytest.approx(10.0)
        n = sum(1 for _ in c.decode(video=0))
    assert n == 30  # the 3 s clip at 10 fps


@pytest.mark.realdata
@pytest.mark.parametrize("ext", [".csv", ".tsv", ".json", ".npz"])
def test_exports_parse_back_to_the_same_numbers(
    tmp_path: Path, ext: str, inputs: AnimationInputs, true_lips: np.ndarray
) -> None:
    out = tmp_path / f"traj{ext}"
    traj = write_outputs(out, inputs, true_lips, "speech+au")
    back = read_trajectory(out)
    np.testing.assert_array_equal(back.times, traj.times)
    np.testing.assert_array_equal(back.lips, traj.lips)
    assert back.au is not None and traj.au is not None
    np.testing.assert_array_equal(back.au, traj.au)
    assert back.au_names == AU_NAMES and traj.times.shape == (75,)
    assert back.au_valid is not None and back.au_valid.all()  # the face is found in every frame of a GRID clip
    # The exported AUs are the video's own, frame for frame, and the lips the trajectory at the frame times.
    assert inputs.au is not None and inputs.video_times is not None
    np.testing.assert_allclose(traj.au, inputs.au, atol=1e-9)
    np.testing.assert_allclose(traj.lips, resample_to_times(true_lips, inputs.mfcc_times, inputs.video_times))
    if ext == ".npz":
        np.testing.assert_array_equal(back.extra["lips_native"], true_lips)
        assert back.meta["native_rate"] == 200.0 and back.mode == "speech+au"
    speech = write_outputs(tmp_path / f"speech{ext}", inputs, true_lips, "speech")
    assert speech.au is None and read_trajectory(tmp_path / f"speech{ext}").au is None


@pytest.mark.realdata
def test_avatar_video_from_audio_alone(tmp_path: Path, clip: Path, eigenlips: Eigenlips, true_lips: np.ndarray) -> None:
    speech = prepare_inputs(clip, CONFIG)
    assert speech.video is None and speech.utterance is None
    portrait = default_portrait()
    m = portrait_transform(portrait, CONFIG, source="astronaut")
    out = tmp_path / "avatar.mp4"
    lips = true_lips[: speech.mfcc.shape[0]]
    write_outputs(out, speech, lips, "speech", eigenlips=eigenlips, avatar=portrait, avatar_transform=m, fps=30.0)
    video = read_video(out)
    assert video.fps == pytest.approx(30.0)
    assert video.n_frames == int(np.ceil(speech.audio.duration * 30.0))
    assert read_audio(out).duration == pytest.approx(speech.audio.duration, abs=0.03)
    # Only the mouth moves: far from it, every frame equals the first up to codec noise.
    changed = np.abs(video.frames.astype(int) - video.frames[:1].astype(int)).max(axis=(0, 3))
    ys, xs = np.nonzero(changed > 40)
    centre = invert_affine(m) @ np.array([CONFIG.mouth_width / 2, CONFIG.mouth_height / 2, 1.0])
    half_width = CONFIG.mouth_width / 2 / np.sqrt(abs(np.linalg.det(m[:, :2])))  # in frame pixels
    assert len(ys) > 0
    assert np.hypot(xs - centre[0], ys - centre[1]).max() < half_width


def test_modes_default_and_refuse_what_the_inputs_cannot_give() -> None:
    assert resolve_mode(None, has_video=True) == "speech+au"
    assert resolve_mode(None, has_video=False) == "speech"
    assert resolve_mode("au", has_video=True) == "au"
    with pytest.raises(AvlipsError, match="--video"):
        resolve_mode("speech+au", has_video=False)
    with pytest.raises(AvlipsError, match="unknown mode"):
        resolve_mode("lips", has_video=True)


def test_model_that_does_not_fit_is_refused() -> None:
    eig = Eigenlips(2).fit(np.random.default_rng(0).integers(0, 255, (8, 48, 80, 3)).astype(np.uint8))
    check_model(_stand_in_model(eig), "speech+au")
    with pytest.raises(ModelFormatError, match="without the au stream"):
        check_model(_stand_in_model(eig, streams=("mfcc",)), "au")
    small = FeatureConfig(mouth_height=32, mouth_width=64)
    with pytest.raises(ModelFormatError, match="another feature configuration"):
        model_eigenlips(_stand_in_model(eig, config=small))
    with pytest.raises(ModelFormatError, match="feature settings"):
        check_model(SimpleNamespace(), "speech")


def test_bad_inputs_give_clear_errors(tmp_path: Path) -> None:
    eig = Eigenlips(2).fit(np.random.default_rng(0).integers(0, 255, (8, 48, 80, 3)).astype(np.uint8))
    model = _stand_in_model(eig)
    short = tmp_path / "short.wav"
    write_audio(short, Audio(np.zeros(800, dtype=np.float32), 16000))
    with pytest.raises(MediaError, match=r"short\.wav.*too short"):
        prepare_inputs(short, CONFIG)
    with pytest.raises(AvlipsError, match="unknown trajectory format"):
        animate(model, audio=short, output=tmp_path / "out.avi")
    with pytest.raises(AvlipsError, match="not both"):
        animate(model, audio=short, output=tmp_path / "out.mp4", video=short, avatar=short)
    with pytest.raises(AvlipsError, match="needs the lip AUs"):
        animate(model, audio=short, output=tmp_path / "out.mp4", mode="au")
    with pytest.raises(MediaError, match="no such file"):
        load_portrait(tmp_path / "missing.png")
    (tmp_path / "bad.png").write_bytes(b"not an image")
    with pytest.raises(MediaError, match=r"bad\.png"):
        load_portrait(tmp_path / "bad.png")
    assert not list(tmp_path.glob("out*")), "nothing is written when the inputs are refused"


def test_an_output_that_cannot_be_written_is_refused_before_any_work(tmp_path: Path) -> None:
    eig = Eigenlips(2).fit(np.random.default_rng(0).integers(0, 255, (8, 48, 80, 3)).astype(np.uint8))
    model = _stand_in_model(eig)
    (tmp_path / "afile").write_text("a file, not a folder")
    missing_audio = tmp_path / "never-read.wav"  # refused before the audio is opened, so the slow work is not done
    for name in ("out.mp4", "out.csv"):
        with pytest.raises(MediaError, match=rf"afile/{name}: cannot create its folder"):
            animate(model, audio=missing_audio, output=tmp_path / "afile" / name)
    animate_err = main(
        [
            "animate",
            str(tmp_path / "model.npz"),
            "--audio",
            str(missing_audio),
            "-o",
            str(tmp_path / "afile" / "out.mp4"),
        ]
    )
    assert animate_err == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_portraits_that_cannot_be_faces_are_refused_naming_them(tmp_path: Path) -> None:
    import struct
    import zlib

    import cv2

    from avlips.animate import load_portrait

    def png(path: Path, w: int, h: int) -> Path:  # a small file declaring w x h pixels
        def chunk(kind: bytes, data: bytes) -> bytes:
            return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

        rows = zlib.compress(b"\x00" * (3 * w + 1) * min(h, 4), 9)
        path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                         + chunk(b"IDAT", rows) + chunk(b"IEND", b""))  # fmt: skip
        return path

    photo = np.random.default_rng(0).integers(0, 255, (64, 48, 3)).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "photo.jpg"), photo[:, :, ::-1])
    assert load_portrait(tmp_path / "photo.jpg").shape == (64, 48, 3)
    grey16 = np.linspace(0, 65535, 64 * 48).reshape(64, 48).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "grey16.png"), grey16)  # 16-bit grey: scaled to 8 bits, not clipped to white
    back = load_portrait(tmp_path / "grey16.png")
    assert back.shape == (64, 48, 3) and back.dtype == np.uint8 and 120 < back.mean() < 135 and back.min() == 0
    data = (tmp_path / "photo.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])  # was taken, its lower half flat grey
    for path, message in (
        (tmp_path / "cut.jpg", "cut.jpg: not an image it can read .*truncated"),
        (png(tmp_path / "bomb.png", 9000, 9000), "bomb.png: a portrait of 9000x9000 pixels"),  # 243 MB decoded
        (png(tmp_path / "huge.png", 20000, 20000), "huge.png: .*decompression bomb"),
        (png(tmp_path / "wide.png", 60000, 1), "wide.png: a portrait of 60000x1 pixels"),  # MediaPipe would abort
    ):
        with pytest.raises(MediaError, match=message):
            load_portrait(path)


def test_audio_with_nan_samples_is_refused_naming_the_file(tmp_path: Path) -> None:
    import soundfile

    samples = np.random.default_rng(0).normal(0, 0.1, 16000).astype(np.float32)
    samples[800] = np.nan
    soundfile.write(tmp_path / "nan.wav", samples, 16000, subtype="FLOAT")
    with pytest.raises(MediaError, match=r"nan\.wav: .*NaN or infinite samples"):
        prepare_inputs(tmp_path / "nan.wav", CONFIG)


def test_the_options_of_a_rendering_are_refused_with_a_data_output(tmp_path: Path) -> None:
    eig = Eigenlips(2).fit(np.random.default_rng(0).integers(0, 255, (8, 48, 80, 3)).astype(np.uint8))
    model = _stand_in_model(eig)
    missing_audio = tmp_path / "never-read.wav"  # refused before any work
    for options, flags in (({"avatar": "face.png"}, "--avatar"), ({"review": True, "renderer": "pca"},
                                                                  "--side-by-side, --renderer"),
                           ({"crf": 30}, "--crf")):  # fmt: skip
        with pytest.raises(AvlipsError, match=rf"^{flags}: the options of a video output .* is data \(pca\)"):
            animate(model, audio=missing_audio, output=tmp_path / "out.csv", **options)  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.realdata
def test_another_speakers_video_is_noted_as_unlike_the_models_speaker(
    tmp_path: Path, clip: Path, model_path: Path, grid_dir: Path
) -> None:
    """The model is speaker dependent: its mouths on another person's face are the model speaker's, and it says so."""
    own = animate(model_path, audio=clip, video=clip, output=tmp_path / "own.csv")
    assert not [n for n in own.notes if "unlike the model's speaker" in n], own.notes
    other = grid_dir / "others" / "video" / "s30_bwwy5n.mpg"
    result = animate(model_path, audio=other, video=other, output=tmp_path / "other.csv")
    assert [n for n in result.notes if "s30_bwwy5n.mpg" in n and "unlike the model's speaker" in n], result.notes
    # the measure itself: the model's own speaker is explained by its eigenlips far better than another face
    eig = model_eigenlips(LipsModel.load(model_path))
    own_crops = prepare_inputs(clip, CONFIG, video=clip).utterance
    other_crops = prepare_inputs(other, CONFIG, video=other).utterance
    assert own_crops is not None and other_crops is not None
    own_r = eigenlips_residual(eig, own_crops.mouth, own_crops.face_valid)
    other_r = eigenlips_residual(eig, other_crops.mouth, other_crops.face_valid)
    assert own_r < OTHER_SPEAKER_RESIDUAL < other_r, (own_r, other_r)


@pytest.mark.realdata
def test_a_video_without_a_face_is_refused(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    noface = tmp_path / "noface.mp4"
    frames = np.full((15, 96, 128, 3), 90, dtype=np.uint8) + rng.integers(0, 20, (15, 96, 128, 3), dtype=np.uint8)
    write_video(noface, frames, 25.0, audio=Audio(rng.uniform(-0.1, 0.1, 9600).astype(np.float32), 16000))
    with pytest.raises(FaceNotFoundError, match="noface"):
        prepare_inputs(noface, CONFIG, video=noface)
    blank = np.full((200, 200, 3), 128, dtype=np.uint8)
    with pytest.raises(FaceNotFoundError, match="portrait"):
        portrait_transform(blank, CONFIG, source="portrait.png")


@pytest.mark.realdata
def test_animate_end_to_end_with_a_trained_model(
    tmp_path: Path, clip: Path, model_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    result = animate(model_path, audio=clip, video=clip, output=tmp_path / "av.mp4")
    assert result.mode == "speech+au" and result.target == "video"
    assert result.lips.shape == (596, CONFIG.n_lips_components) and np.all(np.isfinite(result.lips))
    assert set(result.timings) == {"decode", "features", "conversion", "render", "encode"}
    assert read_video(tmp_path / "av.mp4").n_frames == 75
    # The CLI: audio alone animates the model's own face of its speaker; a trajectory export by extension.
    assert main(["animate", str(model_path), "--audio", str(clip), "-o", str(tmp_path / "speech.mp4"), "-q"]) == 0
    video = read_video(tmp_path / "speech.mp4")
    assert video.n_frames == 75 and video.fps == pytest.approx(25.0)
    assert (
        main(
            [
                "animate",
                str(model_path),
                "--audio",
                str(clip),
                "--video",
                str(clip),
                "--mode",
                "au",
                "-o",
                str(tmp_path / "au.json"),
                "-q",
            ]
        )
        == 0
    )
    traj = read_trajectory(tmp_path / "au.json")
    assert traj.mode == "au" and traj.au is not None and traj.lips.shape == (75, CONFIG.n_lips_components)
    capsys.readouterr()
    # Errors are one line on stderr and exit status 1.
    assert main(["animate", str(tmp_path / "missing.npz"), "--audio", str(clip), "-o", str(tmp_path / "x.mp4")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("avlips: error:") and "missing.npz" in err and len(err.strip().splitlines()) == 1
    assert (
        main(["animate", str(model_path), "--audio", str(clip), "--mode", "speech+au", "-o", str(tmp_path / "x.mp4")])
        == 1
    )
    assert "--video" in capsys.readouterr().err
    assert not (tmp_path / "x.mp4").exists()


@pytest.mark.realdata
def test_separate_audio_longer_or_shorter_than_the_video(tmp_path: Path, clip: Path, eigenlips: Eigenlips) -> None:
    sound = read_audio(clip, sample_rate=16000)
    cases = {
        "longer": (np.concatenate([sound.samples, np.zeros(32000, np.float32)]), 75, 3.0),  # 2 s more than the video
        "shorter": (sound.samples[:32000], 50, 2.0),  # the first 2 s
    }
    for name, (samples, n_frames, seconds) in cases.items():
        wav = tmp_path / f"{name}.wav"
        write_audio(wav, Audio(samples, 16000))
        inputs = prepare_inputs(wav, CONFIG, video=clip)
        lips = np.zeros((inputs.mfcc.shape[0], CONFIG.n_lips_components))
        out = tmp_path / f"{name}.mp4"
        write_outputs(out, inputs, lips, "speech+au", eigenlips=eigenlips)
        assert read_video(out).n_frames == n_frames, name
        assert read_audio(out).duration == pytest.approx(seconds, abs=0.03), name
        # a data output follows the speech, at the video's rate; beyond the video (a frame period after its last
        # frame) no face was seen: those frames are converted from speech alone
        data = write_outputs(tmp_path / f"{name}.json", inputs, lips, "speech+au", eigenlips=eigenlips)
        assert len(data.times) == int(np.ceil(len(samples) / 16000 * 25)) and data.fps == 25.0, name
        missing = inputs.au_missing_on_mfcc_clock()
        assert missing is not None
        on_screen = inputs.mfcc_times < 3.0 - 1e-9  # the last frame (2.96 s) is on screen for 40 ms
        assert not missing[on_screen].any() and missing[~on_screen].all(), name
        # ... and the file says which frames' AUs are filler: au_valid false from the first frame off screen
        back = read_trajectory(tmp_path / f"{name}.json")
        assert back.au_valid is not None, name
        np.testing.assert_array_equal(back.au_valid, data.times < 3.0 - 1e-9, err_msg=name)
        # two lengths this far apart are likely two recordings: said (the same recording's are not)
        note = length_mismatch_note(inputs, wav, clip)
        assert note is not None and f"{name}.wav" in note and "differ in length" in note, name
    assert length_mismatch_note(prepare_inputs(clip, CONFIG, video=clip), clip, clip) is None


@pytest.mark.realdata
def test_a_model_without_its_speakers_face_uses_the_default_portrait_and_says_so(
    tmp_path: Path, clip: Path, model_path: Path
) -> None:
    from avlips.model.io import LipsModel

    model = LipsModel.load(model_path)
    model.reference_face = None
    result = animate(model, audio=clip, output=tmp_path / "astronaut.mp4", fps=10.0)
    assert result.target == "default portrait" and any("--avatar" in n for n in result.notes)
    video = read_video(tmp_path / "astronaut.mp4")
    assert video.frames.shape[1:] == default_portrait().shape and video.n_frames == 30


@pytest.mark.realdata
def test_animate_converts_with_the_models_converter_or_the_one_asked_for(
    train_features: list[UtteranceFeatures], clip: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from avlips.model.neural import NeuralSettings
    from avlips.training import TrainSettings, train_model

    small = NeuralSettings(hidden=(16,), epochs=2, max_frames=1000)
    settings = TrainSettings(mixtures=2, criterion="ml", max_iter=5, converter="neural", neural=small)
    path = tmp_path / "neural.npz"
    train_model(train_features, settings, quiet=True).save(path)
    by_default = animate(path, audio=clip, output=tmp_path / "a.csv")
    gmm = animate(path, audio=clip, output=tmp_path / "b.csv", converter="gmm")
    assert by_default.trajectory.meta["converter"] == "neural" and gmm.trajectory.meta["converter"] == "gmm"
    assert by_default.lips.shape == gmm.lips.shape and not np.allclose(by_default.lips, gmm.lips)
    assert main(["animate", str(path), "--audio", str(clip), "--converter", "gmm", "-o", str(tmp_path / "c.csv")]) == 0
    np.testing.assert_allclose(read_trajectory(tmp_path / "c.csv").lips, read_trajectory(tmp_path / "b.csv").lips)
    gmm_only = tmp_path / "gmm.npz"
    train_model(
        train_features, TrainSettings(mixtures=2, criterion="ml", max_iter=5, converter="gmm"), quiet=True
    ).save(gmm_only)
    with pytest.raises(ModelFormatError, match="no neural converter"):
        animate(gmm_only, audio=clip, output=tmp_path / "d.csv", converter="neural")


def test_the_muxed_audio_is_cut_and_padded_a_block_at_a_time() -> None:
    from avlips.animate import _muxed_audio

    x = np.arange(1000, dtype=np.float32) / 1000
    audio = Audio(x, 100)
    joined = np.concatenate(list(_muxed_audio(audio, 0.25, 7.5).blocks(1.0)))
    np.testing.assert_array_equal(joined, x[25:750])
    padded = np.concatenate(list(_muxed_audio(audio, -0.5).blocks(3.0)))
    np.testing.assert_array_equal(padded, np.concatenate([np.zeros(50, np.float32), x]))
    assert all(b.size <= 300 for b in _muxed_audio(audio, 0.0).blocks(3.0))


@pytest.mark.realdata
def test_animate_offers_the_gmms_generation_choices(model_path: Path, clip: Path, tmp_path: Path) -> None:
    from avlips.model.convert import Converter
    from avlips.model.inputs import model_input_streams

    model = LipsModel.load(model_path)
    soft = animate(model, audio=clip, output=tmp_path / "s.csv", sequence="soft", gv=True)
    inputs = prepare_inputs(clip, CONFIG)
    want = Converter(model, "speech", "soft", gv=True).convert(model_input_streams(model, {"mfcc": inputs.mfcc}))
    np.testing.assert_allclose(soft.lips, want, rtol=1e-9, atol=1e-9)
    assert (
        main(
            [
                "animate",
                str(model_path),
                "--audio",
                str(clip),
                "--sequence",
                "soft",
                "--gv",
                "-o",
                str(tmp_path / "c.csv"),
            ]
        )
        == 0
    )
    np.testing.assert_allclose(read_trajectory(tmp_path / "c.csv").lips, soft.trajectory.lips)
    # GV-based MLPG by name, on the command line as in the API
    gvm = animate(model, audio=clip, output=tmp_path / "m.csv", gv="mlpg")
    with one_blas_thread():  # as animate converts (avlips.blas): GV's iterations carry BLAS's rounding far
        ours = Converter(model, "speech", gv="mlpg").convert(model_input_streams(model, {"mfcc": inputs.mfcc}))
    np.testing.assert_allclose(gvm.lips, ours, rtol=1e-9, atol=1e-9)
    assert not np.allclose(gvm.lips, animate(model, audio=clip, output=tmp_path / "o.csv").lips)
    argv = ["animate", str(model_path), "--audio", str(clip), "--gv", "mlpg", "-o", str(tmp_path / "g.csv")]
    assert main(argv) == 0
    np.testing.assert_allclose(read_trajectory(tmp_path / "g.csv").lips, gvm.trajectory.lips)
    # a model file from before the GV's variance was kept: refused before any work, naming the file and the way out
    import dataclasses

    old = tmp_path / "old.npz"
    dataclasses.replace(model, gv_variance=None).save(old)
    with pytest.raises(ModelFormatError, match="old.npz: GV-based MLPG.*--gv postfilter"):
        animate(old, audio=clip, output=tmp_path / "x.csv", gv="mlpg")
    assert not (tmp_path / "x.csv").exists()
