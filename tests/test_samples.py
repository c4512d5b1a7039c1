"""The sample library (avlips.samples): what it keeps, how it is stored, and that damaged files are refused."""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from avlips.errors import ModelFormatError, TrainingError
from avlips.features.eigenlips import Eigenlips
from avlips.samples import (
    ARRAY_PREFIX,
    SampleLibrary,
    build_library,
    samples_from_arrays,
    samples_to_arrays,
)

H, W = 48, 80


@dataclass
class Utt:
    """What build_library reads of ``corpus.UtteranceFeatures``."""

    id: str
    mouth: np.ndarray
    face_valid: np.ndarray
    fps: float = 25.0


def mouth_frames(openings: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Crops of a dark mouth opening on skin, opened by ``openings`` (0..1), with texture and noise."""
    y, x = np.mgrid[0:H, 0:W]
    out = np.empty((len(openings), H, W, 3), dtype=np.uint8)
    texture = rng.normal(0, 6, (H, W, 1))
    for i, o in enumerate(openings):
        inside = ((x - W / 2) / 22.0) ** 2 + ((y - H / 2) / (2.0 + 14.0 * o)) ** 2 < 1.0
        img = np.where(inside[..., None], [60.0, 20.0, 30.0], [200.0, 150.0, 130.0]) + texture
        out[i] = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    return out


def corpus(n: int = 6, frames: int = 40, seed: int = 0) -> list[Utt]:
    rng = np.random.default_rng(seed)
    utts = []
    for i in range(n):
        t = np.arange(frames)
        openings = 0.5 + 0.5 * np.sin(2 * np.pi * t / (10 + 3 * i) + i)
        valid = np.ones(frames, dtype=bool)
        valid[[5, 6]] = False  # a short loss of the face: no samples there
        utts.append(Utt(f"u{i}", mouth_frames(openings, rng), valid))
    return utts


@pytest.fixture(scope="module")
def basis() -> Eigenlips:
    crops = np.concatenate([u.mouth for u in corpus()])
    return Eigenlips(8, random_state=0).fit(crops)


def test_library_keeps_every_frame_with_a_face_in_order(basis: Eigenlips) -> None:
    utts = corpus()
    lib = build_library(utts, basis)
    assert len(lib) == sum(int(u.face_valid.sum()) for u in utts)
    assert lib.ids == [u.id for u in utts]
    # sorted by recording and frame; the lost frames are not there
    order = np.lexsort((lib.frame, lib.recording))
    np.testing.assert_array_equal(order, np.arange(len(lib)))
    assert not np.any((lib.recording == 0) & np.isin(lib.frame, [5, 6]))
    # each sample is its crop (JPEG at 44 dB or so) with the crop's own coefficients
    for i in (0, 17, len(lib) - 1):
        crop = utts[lib.recording[i]].mouth[lib.frame[i]]
        err = lib.decode(i).astype(float) - crop
        assert 10 * np.log10(255**2 / np.mean(err**2)) > 30
        np.testing.assert_allclose(lib.coefs[i], basis.transform(crop[None])[0], rtol=1e-4, atol=1e-2)


def test_neighbours_stay_inside_a_recording_and_skip_lost_frames(basis: Eigenlips) -> None:
    lib = build_library(corpus(), basis)
    idx = np.arange(len(lib))
    nxt = lib.neighbour(idx, 1)
    ok = nxt >= 0
    assert np.all(lib.recording[nxt[ok]] == lib.recording[ok])
    assert np.all(lib.frame[nxt[ok]] == lib.frame[ok] + 1)
    # frame 4 of recording 0 has no next frame (5 and 6 were lost); the last frame of a recording has none either
    four = int(np.flatnonzero((lib.recording == 0) & (lib.frame == 4))[0])
    assert nxt[four] == -1
    assert nxt[int(np.flatnonzero(lib.recording == 0)[-1])] == -1
    prev = lib.neighbour(idx, -1)
    np.testing.assert_array_equal(lib.neighbour(prev[prev >= 0], 1), idx[prev >= 0])


def test_a_bounded_library_keeps_whole_segments_and_the_rare_shapes(basis: Eigenlips) -> None:
    rng = np.random.default_rng(1)
    closed = [Utt(f"c{i}", mouth_frames(np.full(50, 0.05) + rng.uniform(0, 0.05, 50), rng), np.ones(50, bool))
              for i in range(9)]  # fmt: skip
    wide = Utt("wide", mouth_frames(np.full(30, 1.0), rng), np.ones(30, bool))
    utts = [*closed, wide]
    lib = build_library(utts, Eigenlips(6, random_state=0).fit(np.concatenate([u.mouth for u in utts])), max_frames=80)
    assert len(lib) <= 80
    assert "wide" in {lib.ids[r] for r in lib.recording}  # one recording in ten, far from the others: kept
    # whole segments: every kept run of a recording is a run of consecutive frames of at least a few frames
    runs = np.split(np.arange(len(lib)), np.flatnonzero(lib.neighbour(np.arange(len(lib)), 1)[:-1] < 0) + 1)
    assert min(len(r) for r in runs) >= 5
    with pytest.raises(TrainingError):
        build_library(utts, basis, max_frames=0)


def test_round_trip_through_arrays(basis: Eigenlips) -> None:
    lib = build_library(corpus(), basis)
    arrays, meta = samples_to_arrays(lib)
    assert set(arrays) == {ARRAY_PREFIX + k for k in ("images", "offsets", "coefs", "recording", "frame")}
    back = samples_from_arrays(arrays, meta, source="m.npz", n_components=8)
    for key in ("images", "offsets", "coefs", "recording", "frame"):
        np.testing.assert_array_equal(getattr(back, key), getattr(lib, key))
    assert (back.crop_shape, back.fps, back.ids) == (lib.crop_shape, lib.fps, lib.ids)
    assert lib.nbytes == sum(a.nbytes for a in arrays.values())


def _broken(lib: SampleLibrary, how: str) -> tuple[dict[str, np.ndarray], dict]:
    arrays, meta = samples_to_arrays(lib)
    arrays = {k: v.copy() for k, v in arrays.items()}
    p = ARRAY_PREFIX
    if how == "dtype":
        arrays[p + "coefs"] = arrays[p + "coefs"].astype(np.float64)
    elif how == "offsets":
        arrays[p + "offsets"][3] = arrays[p + "offsets"][2] - 1
    elif how == "not jpeg":
        arrays[p + "images"][arrays[p + "offsets"][4]] = 0
    elif how == "unsorted":
        arrays[p + "frame"][[1, 2]] = arrays[p + "frame"][[2, 1]]
    elif how == "nan":
        arrays[p + "coefs"][0, 0] = np.nan
    elif how == "recording":
        arrays[p + "recording"][-1] = len(meta["ids"])
    elif how == "missing":
        del arrays[p + "frame"]
    elif how == "meta":
        meta = {**meta, "crop_shape": "big"}
    elif how == "count":
        arrays[p + "frame"] = arrays[p + "frame"][:-1]
    return arrays, meta


@pytest.mark.parametrize(
    "how", ["dtype", "offsets", "not jpeg", "unsorted", "nan", "recording", "missing", "meta", "count"]
)
def test_damaged_libraries_are_refused_naming_the_file(basis: Eigenlips, how: str) -> None:
    lib = build_library(corpus(3), basis)
    arrays, meta = _broken(lib, how)
    with pytest.raises(ModelFormatError, match="m.npz"):
        samples_from_arrays(arrays, meta, source="m.npz")


def test_wrong_basis_size_and_an_undecodable_image(basis: Eigenlips) -> None:
    lib = build_library(corpus(3), basis)
    arrays, meta = samples_to_arrays(lib)
    with pytest.raises(ModelFormatError, match="eigenlips coefficients"):
        samples_from_arrays(arrays, meta, source="m.npz", n_components=20)
    images = arrays[ARRAY_PREFIX + "images"].copy()
    start, stop = lib.offsets[2], lib.offsets[3]
    images[start + 2 : stop] = 7  # the marker survives, the image does not
    damaged = samples_from_arrays({**arrays, ARRAY_PREFIX + "images": images}, meta, source="m.npz")
    with pytest.raises(ModelFormatError, match="m.npz: sample 2"):
        damaged.decode(2, source="m.npz")
    assert damaged.decode(3).shape == (H, W, 3)


def test_real_grid_crops_take_the_documented_size(s1_videos: list[Path]) -> None:
    from avlips.corpus import extract_recording
    from avlips.features.config import FeatureConfig

    utts = [extract_recording(v, config=FeatureConfig()) for v in s1_videos[:2]]
    eig = Eigenlips(20, random_state=0).fit(np.concatenate([u.mouth for u in utts]))
    lib = build_library(utts, eig)
    per_crop = lib.nbytes / len(lib)
    # the module docstring: about 1.6 KB per 80x48 crop, 49 MB for 20 minutes of 25 fps video
    assert 1000 < per_crop < 2200, per_crop
    crops = np.stack([utts[r].mouth[f] for r, f in zip(lib.recording, lib.frame, strict=True)])
    decoded = np.stack([lib.decode(i) for i in range(len(lib))])
    err = decoded.astype(float) - crops
    assert 10 * np.log10(255**2 / np.mean(err**2)) > 40
    # JPEG keeps the edges: the mean gradient magnitude of the stored crops within 3 % of the crops'

    def grad(a: np.ndarray) -> float:
        gy, gx = np.gradient(a.astype(float).mean(axis=-1), axis=(1, 2))
        return float(np.mean(np.hypot(gx, gy)))

    assert abs(grad(decoded) / grad(crops) - 1) < 0.03


# ------------------------------------------------------------------------------------------------ in a real model


@pytest.fixture(scope="module")
def real(s1_videos: list[Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list]:
    """A small real model (ML, 4 mixtures, the GMM) trained on two s1 clips, with its library; a third clip."""
    from avlips.corpus import extract_recording
    from avlips.features.config import FeatureConfig
    from avlips.training import TrainSettings, train_model

    feats = [extract_recording(v, config=FeatureConfig()) for v in s1_videos[:2]]
    path = tmp_path_factory.mktemp("model") / "model.npz"
    train_model(feats, TrainSettings(mixtures=4, criterion="ml", max_iter=10, converter="gmm"), quiet=True).save(path)
    return path, s1_videos[2], feats


def _mouth_sharpness(video: Path) -> float:
    from avlips.corpus import extract_recording
    from avlips.features.config import FeatureConfig

    utt = extract_recording(video, config=FeatureConfig())
    g = utt.mouth[utt.face_valid].astype(float).mean(axis=-1)
    gy, gx = np.gradient(g, axis=(1, 2))
    return float(np.mean(np.hypot(gx, gy)))


def test_a_trained_model_keeps_its_library_through_its_file(real: tuple[Path, Path, list], tmp_path: Path) -> None:
    from avlips.model.io import LipsModel

    path, _, feats = real
    model = LipsModel.load(path)
    assert model.samples is not None
    assert len(model.samples) == sum(int(u.face_valid.sum()) for u in feats)
    assert model.samples.n_components == model.eigenlips.components_.shape[0]
    np.testing.assert_allclose(
        model.samples.coefs[:5], model.eigenlips.transform(feats[0].mouth[feats[0].face_valid][:5]), rtol=1e-4,
        atol=1e-2,
    )  # fmt: skip
    # what the library adds to the file is its arrays (about 1.7 KB a crop), nothing more
    added = model.samples.nbytes
    model.samples = None
    model.save(tmp_path / "without.npz")
    assert abs(path.stat().st_size - (tmp_path / "without.npz").stat().st_size - added) < 4000
    assert added / len(LipsModel.load(path).samples or ()) < 2200
    assert model.training.settings["seconds"]["samples"] >= 0


def test_a_damaged_library_in_a_model_file_is_refused(real: tuple[Path, Path, list], tmp_path: Path) -> None:
    from avlips.model.io import LipsModel

    path, _, _ = real
    bad = tmp_path / "bad.npz"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(bad, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename == "samples_frame.npy":
                continue  # a library with a missing array
            dst.writestr(info, data)
    with pytest.raises(ModelFormatError, match="samples_frame"):
        LipsModel.load(bad)


def test_data_outputs_leave_the_library_unread(
    real: tuple[Path, Path, list], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import avlips.fileio
    from avlips.animate import animate
    from avlips.model.io import LipsModel

    path, clip, _ = real
    light = LipsModel.load(path, samples=False)
    assert light.samples is None and light.eigenlips is not None
    full = LipsModel.load(path)
    np.testing.assert_array_equal(light.gmm.means_, full.gmm.means_)
    read: list[str] = []
    real_read = avlips.fileio._read_array

    def reading(zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> np.ndarray:
        read.append(info.filename)
        return real_read(zf, info)

    monkeypatch.setattr(avlips.fileio, "_read_array", reading)
    result = animate(path, audio=clip, output=tmp_path / "a.csv")
    assert read and not [name for name in read if name.startswith("samples_")]
    assert "renderer" not in result.trajectory.meta  # nothing was rendered
    read.clear()
    assert animate(path, audio=clip, output=tmp_path / "a.mp4").trajectory.meta["renderer"] == "samples"
    assert "samples_images.npy" in read
    # an unread library's arrays are still checked against their declared sizes
    bad = tmp_path / "bad.npz"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(bad, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            dst.writestr(info, data[: len(data) // 2] if info.filename == "samples_images.npy" else data)
    with pytest.raises(ModelFormatError, match="samples_images"):
        LipsModel.load(bad, samples=False)


def test_the_samples_renderer_gives_sharper_mouths_than_pca(real: tuple[Path, Path, list], tmp_path: Path) -> None:
    from avlips.animate import animate

    path, clip, _ = real
    sharp = {}
    for renderer in ("samples", "pca"):
        out = tmp_path / f"{renderer}.mp4"
        result = animate(path, audio=clip, video=clip, output=out, renderer=renderer)
        assert result.trajectory.meta["renderer"] == renderer
        sharp[renderer] = _mouth_sharpness(out)
    # real crops keep the teeth and lip edges that 20 eigenlips smear
    assert sharp["samples"] > 1.05 * sharp["pca"], sharp
    default = animate(path, audio=clip, output=tmp_path / "d.mp4")
    assert default.trajectory.meta["renderer"] == "samples"


def test_renderer_and_crf_are_checked(real: tuple[Path, Path, list], tmp_path: Path) -> None:
    from avlips.animate import animate
    from avlips.errors import AvlipsError
    from avlips.model.io import LipsModel

    path, clip, _ = real
    model = LipsModel.load(path)
    model.samples = None
    with pytest.raises(ModelFormatError, match="no sample library"):
        animate(model, audio=clip, output=tmp_path / "a.mp4", renderer="samples")
    assert animate(model, audio=clip, output=tmp_path / "b.mp4").trajectory.meta["renderer"] == "pca"
    with pytest.raises(AvlipsError, match="crf"):
        animate(path, audio=clip, output=tmp_path / "c.mp4", crf=52)
    small = tmp_path / "small.mp4"
    animate(path, audio=clip, output=small, crf=40)
    animate(path, audio=clip, output=tmp_path / "big.mp4", crf=10)
    assert small.stat().st_size < (tmp_path / "big.mp4").stat().st_size


def test_an_avatar_of_another_person_is_noted(real: tuple[Path, Path, list], grid_dir: Path, tmp_path: Path) -> None:
    from avlips.animate import animate

    path, clip, _ = real
    other = grid_dir / "others" / "video" / "s30_bwwy5n.mpg"  # the first frame of another GRID speaker
    noted = animate(path, audio=clip, avatar=other, output=tmp_path / "o.mp4").notes
    assert any("portrait is unlike the model's speaker's" in n for n in noted), noted
    own = animate(path, audio=clip, avatar=clip, output=tmp_path / "s.mp4").notes
    assert not any("unlike the model's speaker" in n for n in own), own


def test_side_by_side_panels_are_labelled() -> None:
    from avlips.render import side_by_side

    left = np.full((288, 360, 3), 90, np.uint8)
    plain = side_by_side(left, left)
    labelled = side_by_side(left, left, ("original", "avlips: speech, neural, samples"))
    changed = np.any(labelled != plain, axis=-1)
    rows, cols = np.nonzero(changed)
    assert rows.max() < 40  # captions along the top only
    assert cols.min() < 360 <= cols.max()  # one on each panel


def test_a_library_is_bounded_by_default(basis: Eigenlips, monkeypatch: pytest.MonkeyPatch) -> None:
    import avlips.samples as samples

    utts = corpus()
    monkeypatch.setattr(samples, "DEFAULT_MAX_FRAMES", 100)
    assert len(build_library(utts, basis)) <= 100
    assert len(build_library(utts, basis, max_frames=10_000)) == sum(int(u.face_valid.sum()) for u in utts)


def test_a_sample_declaring_another_size_is_refused_before_it_is_decoded(monkeypatch: pytest.MonkeyPatch) -> None:
    """A crafted library's few kilobytes may declare a huge image: the header is read, the image never decoded."""
    import cv2

    from avlips.samples import decode_jpeg

    ok, big = cv2.imencode(".jpg", np.zeros((2000, 3000, 3), np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 1])
    ok2, right = cv2.imencode(".jpg", np.full((48, 80, 3), 128, np.uint8))
    assert ok and ok2 and big.size < 100_000

    def refuse(*args: object) -> None:
        raise AssertionError("decoded")

    with monkeypatch.context() as m:
        m.setattr(cv2, "imdecode", refuse)
        assert decode_jpeg(big, (48, 80)) is None
        assert decode_jpeg(np.frombuffer(b"not a jpeg", np.uint8), (48, 80)) is None
    image = decode_jpeg(right, (48, 80))
    assert image is not None and image.shape == (48, 80, 3)
