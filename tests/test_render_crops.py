"""Render crops (issue 13): HD recordings keep their mouths at k times the 80x48 crop for the samples renderer.

The scale measured from the transforms, the scaled transforms cutting the same face, the optional arrays of the
feature file (checked on load, old files unchanged), the cache, ``--mouth-scale``, libraries of mixed scales, and on
real GRID clips: at their own size nothing changes; upscaled twice they get k = 2 and a sharper rendered mouth.
"""

from __future__ import annotations

import dataclasses
import io
import shutil
import zipfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from avlips.cli import main
from avlips.corpus import UtteranceFeatures, extract_corpus, extract_recording, load_features_dir
from avlips.errors import FeatureError, InputShapeError, ModelFormatError
from avlips.features.config import FeatureConfig, check_mouth_scale
from avlips.features.eigenlips import Eigenlips
from avlips.features.mouth import choose_mouth_scale, crop_mouths, native_scale, scale_transforms
from avlips.fileio import load_npz, save_npz
from avlips.render import feathered_mask, paste_mouth, render_scale
from avlips.samples import JpegCrops, build_library, samples_from_arrays, samples_to_arrays
from crafted_zip import declare_sizes

CONFIG = FeatureConfig()
H, W = CONFIG.mouth_height, CONFIG.mouth_width


def similarity(scale: float, angle: float, tx: float, ty: float) -> np.ndarray:
    """A frame-to-crop matrix: ``scale`` crop pixels per frame pixel, rotated by ``angle``."""
    c, s = scale * np.cos(angle), scale * np.sin(angle)
    return np.array([[c, -s, tx], [s, c, ty]])


def textured_frame(height: int = 288, width: int = 360, seed: int = 0) -> np.ndarray:
    """A smooth random colour image with fine texture: detail at every scale."""
    rng = np.random.default_rng(seed)
    coarse = cv2.resize(rng.uniform(0, 255, (height // 8, width // 8, 3)).astype(np.float32), (width, height))
    fine = rng.normal(0, 25, (height, width, 3)).astype(np.float32)
    return np.clip(coarse + cv2.GaussianBlur(fine, (0, 0), 0.7), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------- the scale


def test_the_native_scale_is_frame_pixels_per_crop_pixel() -> None:
    mats = np.stack([similarity(1 / 2.0, 0.2, 5, 3), similarity(1 / 2.2, -0.1, 0, 0), similarity(1 / 1.8, 0, 1, 1)])
    assert native_scale(mats) == pytest.approx(2.0)
    bad = mats.copy()
    bad[1] = np.nan  # a frame without a face (NaN) is left out by valid
    assert native_scale(bad, np.array([True, False, True])) == pytest.approx(1.9)
    assert np.isnan(native_scale(mats, np.zeros(3, bool)))
    table = {0.76: 1, 1.2: 1, 1.25: 2, 1.52: 2, 2.49: 2, 2.6: 3, 3.6: 4, 9.0: 4, float("nan"): 1}
    assert {n: choose_mouth_scale(n) for n in table} == table
    assert choose_mouth_scale(0.5, 3) == 3 and choose_mouth_scale(3.0, 1) == 1  # forced scales are taken as asked
    for bad_value in (0, 5, 2.0, "2", True, None, "max"):
        with pytest.raises(InputShapeError, match="mouth scale"):
            check_mouth_scale(bad_value)


def test_scaled_transforms_cut_the_same_face_at_k_times_the_size() -> None:
    frame = cv2.resize(textured_frame(), (720, 576), interpolation=cv2.INTER_CUBIC)
    mats = np.stack([similarity(1 / 2.4, 0.15, -250, -170)])  # 2.4 frame pixels per crop pixel, turned 9 degrees
    assert scale_transforms(mats, 1) is mats
    small = crop_mouths(frame[None], mats, CONFIG)
    for k in (2, 3):
        big = crop_mouths(frame[None], mats, CONFIG, scale=k)
        assert big.shape == (1, k * H, k * W, 3)
        down = cv2.resize(big[0], (W, H), interpolation=cv2.INTER_AREA).astype(float)
        # pixel centres line up: the render crop reduced by area is the 80x48 crop (a half-pixel shift would not be)
        psnr = 10 * np.log10(255**2 / np.mean((down - small[0]) ** 2))
        shifted = np.roll(down, 1, axis=1)
        assert psnr > 30 and psnr > 10 * np.log10(255**2 / np.mean((shifted - small[0]) ** 2)) + 3


def test_a_face_point_lands_where_the_pixel_centre_convention_puts_it() -> None:
    """A blob at frame point p: in the k-times crop its centroid is at ``k (M p + 0.5) - 0.5`` (each 80x48 pixel's
    centre is the centre of the k x k block it becomes)."""
    p = np.array([301.3, 248.6])
    y, x = np.mgrid[0:576, 0:720]
    blob = 255 * np.exp(-((x - p[0]) ** 2 + (y - p[1]) ** 2) / (2 * 4.0**2))
    frame = np.repeat(blob[:, :, None], 3, axis=2).astype(np.uint8)
    m = similarity(1 / 2.2, 0.2, 0, 0)
    m[:, 2] = np.array([37.4, 22.7]) - m[:, :2] @ p  # p lands near the crop's centre
    at = m[:, :2] @ p + m[:, 2]
    for k in (1, 2, 3):
        crop = crop_mouths(frame[None], m[None], CONFIG, scale=k)[0, :, :, 0].astype(float)
        v, u = np.mgrid[0 : k * H, 0 : k * W]
        centroid = np.array([(u * crop).sum(), (v * crop).sum()]) / crop.sum()
        np.testing.assert_allclose(centroid, k * (at + 0.5) - 0.5, atol=0.08)


def test_a_render_crop_pastes_where_the_crop_does() -> None:
    """A k = 2 crop pasted by the scaled transform covers the face exactly where its 80x48 crop would."""
    frame = textured_frame(576, 720)
    m = similarity(1 / 2.0, 0.1, -200, -150)
    crops = {k: crop_mouths(frame[None], m[None], CONFIG, scale=k)[0].astype(np.float32) for k in (1, 2)}
    blank = np.full_like(frame, 128)
    pasted = {}
    for k, crop in crops.items():
        mask = feathered_mask(k * H, k * W)
        pasted[k] = paste_mouth(blank, crop, scale_transforms(m, k), mask, interpolation="cubic").astype(float)
    changed = [np.any(pasted[k] != 128, axis=-1) for k in (1, 2)]
    assert np.mean(changed[0] != changed[1]) < 0.002  # the same place
    inside = changed[0] & changed[1]
    err = {k: np.abs(pasted[k][inside] - frame[inside].astype(float)).mean() for k in (1, 2)}
    # back in the frame, the 160x96 crop shows the face's fine texture that the 80x48 one cannot hold
    alpha = cv2.warpAffine(feathered_mask(H, W), m, (720, 576), flags=cv2.WARP_INVERSE_MAP)
    core = alpha > 0.99
    full = {k: np.abs(pasted[k][core] - frame[core].astype(float)).mean() for k in (1, 2)}
    assert full[2] < 0.7 * full[1], (full, err)


def test_a_library_of_hd_crops_is_rendered_at_what_the_target_allows() -> None:
    grid_like = np.repeat(similarity(1 / 0.76, 0, 0, 0)[None], 4, axis=0)
    hd = np.repeat(similarity(1 / 2.3, 0, 0, 0)[None], 4, axis=0)
    assert render_scale(1, hd) == 1  # an 80x48 library: as before
    assert render_scale(2, hd) == 2 and render_scale(3, hd) == 2 and render_scale(2, grid_like) == 1


# --------------------------------------------------------------------------------------------- feature files


def _features(k: int = 2, frames: int = 6, seed: int = 0) -> UtteranceFeatures:
    rng = np.random.default_rng(seed)
    mouth = rng.integers(0, 256, (frames, H, W, 3), dtype=np.uint8)
    big = np.stack([cv2.resize(c, (k * W, k * H), interpolation=cv2.INTER_CUBIC) for c in mouth])
    return UtteranceFeatures(
        id=f"u{seed}", mfcc=rng.normal(size=(8 * frames, 13)), au=np.zeros((frames, 4)),
        face_valid=np.ones(frames, bool), mouth=mouth, video_times=np.arange(frames) / 25.0, fps=25.0,
        config=CONFIG, source=f"u{seed}.mp4", mouth_transforms=np.repeat(similarity(0.5, 0, 0, 0)[None], frames, 0),
        render_mouth=JpegCrops.encode(big, k), mouth_scale="auto",
    )  # fmt: skip


def test_render_crops_go_through_the_feature_file(tmp_path: Path) -> None:
    utt = _features(3)
    utt.save(tmp_path / "u.npz")
    back = UtteranceFeatures.load(tmp_path / "u.npz")
    assert back.render_scale == 3 and back.mouth_scale == "auto"
    assert back.render_mouth is not None and utt.render_mouth is not None
    np.testing.assert_array_equal(back.render_mouth.images, utt.render_mouth.images)
    assert back.render_mouth.decode(2).shape == (3 * H, 3 * W, 3)
    # without render crops the file holds none of their arrays, and loads as files before them did
    plain = dataclasses.replace(utt, render_mouth=None, mouth_scale=1)
    plain.save(tmp_path / "p.npz")
    with zipfile.ZipFile(tmp_path / "p.npz") as zf:
        assert not [n for n in zf.namelist() if n.startswith("render_")]
    arrays, meta = load_npz(tmp_path / "p.npz", kind="avlips-features", versions=(2,), error=FeatureError)
    del meta["mouth_scale"]  # a file written before render crops
    save_npz(tmp_path / "old.npz", arrays, meta, compress=True)
    old = UtteranceFeatures.load(tmp_path / "old.npz")
    assert old.render_mouth is None and old.mouth_scale == 1 and old.render_scale == 1


def _npy_header(shape: tuple[int, ...], descr: str) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def _rewrite(src: Path, dst: Path, members: dict[str, bytes], *, declare: dict[str, int] | None = None) -> Path:
    """``src`` with some members replaced; ``declare`` overrides the uncompressed sizes the zip directory states."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for name in zin.namelist():
            zout.writestr(name, members.get(name, zin.read(name)))
    return declare_sizes(dst, declare or {})


def _array(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, a, allow_pickle=False)
    return buf.getvalue()


def test_damaged_or_crafted_render_crops_are_refused_naming_the_file(tmp_path: Path) -> None:
    import tracemalloc

    utt = _features(2)
    good = tmp_path / "good.npz"
    utt.save(good)
    arrays, meta = load_npz(good, kind="avlips-features", versions=(2,), error=FeatureError)

    def saved(name: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
        path = tmp_path / f"{name}.npz"
        save_npz(path, arrays, meta, compress=True)
        return path

    wrong_scale = saved("scale", arrays, {**meta, "render_mouth": {"scale": 3, "quality": 90}})  # 160x96 JPEGs
    cases = {
        saved("offsets", {**arrays, "render_offsets": arrays["render_offsets"][:-1]}, meta): "render_offsets",
        saved("dtype", {**arrays, "render_images": arrays["render_images"].astype(np.int16)}, meta): "render_images",
        saved("no-meta", arrays, {k: v for k, v in meta.items() if k != "render_mouth"}): "without their metadata",
        saved("no-array", {k: v for k, v in arrays.items() if k != "render_images"}, meta): "render_images",
        saved("meta", arrays, {**meta, "render_mouth": {"scale": 7, "quality": 90}}): "render crop metadata",
        saved("marker", {**arrays, "render_images": np.roll(arrays["render_images"], 1)}, meta): "not a JPEG",
    }
    for path, match in cases.items():
        with pytest.raises(FeatureError, match=rf"{path.name}: .*{match}"):
            UtteranceFeatures.load(path)
    loaded = UtteranceFeatures.load(wrong_scale)  # the markers hold: the damage shows when a crop is decoded
    with pytest.raises(FeatureError, match="scale.npz: render crop 0 is not a 240x144 JPEG"):
        assert loaded.render_mouth is not None
        loaded.render_mouth.decode(0, source=str(wrong_scale))
    # a member declaring a gigabyte of render crops is refused before anything is allocated
    header = _npy_header((2**30,), "|u1")
    crafted = _rewrite(good, tmp_path / "huge.npz", {"render_images.npy": header + bytes(2**16)},
                       declare={"render_images.npy": len(header) + 2**30})  # fmt: skip
    tracemalloc.start()
    try:
        with pytest.raises(FeatureError, match=r"huge\.npz: array 'render_images' declares 1073741824 bytes"):
            UtteranceFeatures.load(crafted)
        peak = tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()
    assert peak < 8, peak
    # in memory too: crops of the wrong size for their scale
    with pytest.raises(FeatureError, match="render crops are 160x96, scale 3"):
        dataclasses.replace(utt, render_mouth=dataclasses.replace(utt.render_mouth, scale=3))  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------- the library


def test_a_library_of_render_crops_keeps_their_bytes_and_scale(tmp_path: Path) -> None:
    utts = [_features(2, seed=s) for s in range(3)]
    eig = Eigenlips(4, random_state=0).fit(np.concatenate([u.mouth for u in utts]))
    lib = build_library(utts, eig)
    assert (lib.scale, lib.crop_shape, lib.base_shape) == (2, (2 * H, 2 * W), (H, W))
    first = utts[0].render_mouth
    assert first is not None
    np.testing.assert_array_equal(lib.images[lib.offsets[0] : lib.offsets[1]], first.data(0))  # not re-encoded
    np.testing.assert_allclose(lib.coefs[0], eig.transform(utts[0].mouth[:1])[0], rtol=1e-4, atol=1e-2)
    arrays, meta = samples_to_arrays(lib)
    back = samples_from_arrays(arrays, meta, source="m.npz")
    assert (back.scale, back.crop_shape) == (2, lib.crop_shape) and back.decode(5).shape == (2 * H, 2 * W, 3)
    with pytest.raises(ModelFormatError, match="m.npz: bad sample crop scale 5"):
        samples_from_arrays(arrays, {**meta, "scale": 5}, source="m.npz")
    with pytest.raises(ModelFormatError, match="m.npz: malformed"):
        samples_from_arrays(arrays, {**meta, "scale": "2"}, source="m.npz")
    # an 80x48 library's metadata is as before (no scale entry)
    plain = [dataclasses.replace(u, render_mouth=None) for u in utts]
    assert "scale" not in samples_to_arrays(build_library(plain, eig))[1]


def test_a_library_of_render_crops_is_bounded_by_bytes(monkeypatch: pytest.MonkeyPatch) -> None:
    import avlips.samples as samples

    utts = [_features(2, frames=30, seed=s) for s in range(4)]
    eig = Eigenlips(4, random_state=0).fit(np.concatenate([u.mouth for u in utts]))
    full = build_library(utts, eig)
    assert len(full) == 120
    monkeypatch.setattr(samples, "DEFAULT_MAX_BYTES", full.nbytes // 2)
    half = build_library(utts, eig)
    assert 25 <= len(half) <= 60 and half.nbytes <= full.nbytes // 2 * 1.1
    assert len(build_library(utts, eig, max_frames=100)) <= 100  # a given frame bound is a frame bound
    plain = [dataclasses.replace(u, render_mouth=None) for u in utts]
    assert len(build_library(plain, eig)) == 120  # 80x48 crops: bounded by frames, as before


def test_mixed_scales_give_the_smallest_common_one_with_a_note() -> None:
    utts = [_features(2, seed=0), _features(3, seed=1), _features(2, seed=2)]
    eig = Eigenlips(4, random_state=0).fit(np.concatenate([u.mouth for u in utts]))
    notes: list[str] = []
    lib = build_library(utts, eig, notes=notes)
    assert lib.scale == 2 and lib.crop_shape == (2 * H, 2 * W)
    assert len(notes) == 1 and "2 at 2x, 1 at 3x" in notes[0] and "160x96" in notes[0]
    # the 3x crops were reduced to 2x: close to the 2x crops of the same 80x48 crop
    big = utts[1].render_mouth
    assert big is not None
    i = int(np.flatnonzero(lib.recording == 1)[0])
    reduced = cv2.resize(big.decode(0), (2 * W, 2 * H), interpolation=cv2.INTER_AREA).astype(float)
    assert np.abs(lib.decode(i).astype(float) - reduced).mean() < 6
    notes.clear()
    mixed = [utts[0], dataclasses.replace(utts[1], render_mouth=None)]
    assert build_library(mixed, eig, notes=notes).crop_shape == (H, W) and "1 at 1x, 1 at 2x" in notes[0]


def test_extraction_says_which_mouths_were_kept() -> None:
    from avlips.corpus import _scale_notes

    assert _scale_notes({"a": 1, "b": 1}, CONFIG) == []
    (mixed,) = _scale_notes({"a": 2, "b": 3, "c": 2, "d": 1}, CONFIG)
    assert "1 without, 2 at 160x96, 1 at 240x144" in mixed and "keeps 80x48 mouths" in mixed
    assert "keeps 160x96 mouths" in _scale_notes({"a": 2, "b": 3}, CONFIG)[0]


# ------------------------------------------------------------------------------------------------- the CLI


@pytest.mark.parametrize("value", ["0", "5", "2.5", "big", "-1", ""])
def test_bad_mouth_scales_are_usage_errors(value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["extract", str(tmp_path), "-o", str(tmp_path / "f"), "--mouth-scale", value])
    assert stop.value.code == 2
    assert "--mouth-scale: must be auto or an integer from 1 to 4" in capsys.readouterr().err
    with pytest.raises(InputShapeError, match="mouth scale"):
        extract_corpus(tmp_path, tmp_path / "f", mouth_scale=value)


# ----------------------------------------------------------------------------------------- real GRID clips


@pytest.mark.realdata
def test_grid_clips_at_their_own_size_are_unchanged(s1_videos: list[Path], tmp_path: Path) -> None:
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    shutil.copy(s1_videos[0], corpus / s1_videos[0].name)
    auto = extract_corpus(corpus, tmp_path / "auto", quiet=True)
    one = extract_corpus(corpus, tmp_path / "one", quiet=True, mouth_scale=1)
    assert auto.ok and one.ok and not auto.notes
    name = f"{s1_videos[0].stem}.npz"
    a = UtteranceFeatures.load(tmp_path / "auto" / name)
    b = UtteranceFeatures.load(tmp_path / "one" / name)
    assert a.render_mouth is None and a.render_scale == 1 and a.mouth_scale == "auto"
    assert native_scale(a.mouth_transforms, a.face_valid) < 1.0  # GRID: the 80x48 crop oversamples the mouth
    with zipfile.ZipFile(tmp_path / "auto" / name) as za, zipfile.ZipFile(tmp_path / "one" / name) as zb:
        arrays = [n for n in za.namelist() if n != "__meta__.npy"]
        assert arrays == [n for n in zb.namelist() if n != "__meta__.npy"]
        assert all(za.read(n) == zb.read(n) for n in arrays)  # byte for byte
    eig = Eigenlips(8, random_state=0).fit(a.mouth)
    la, lb = build_library([a], eig), build_library([b], eig)
    assert la.scale == 1 and np.array_equal(la.images, lb.images) and "scale" not in samples_to_arrays(la)[1]
    # the cache: the same request is up to date, another is redone, a file from before render crops is kept
    assert extract_corpus(corpus, tmp_path / "auto", quiet=True).count("cached") == 1
    assert extract_corpus(corpus, tmp_path / "auto", quiet=True, mouth_scale=1).count("extracted") == 1
    arrays_, meta = load_npz(tmp_path / "one" / name, kind="avlips-features", versions=(2,), error=FeatureError)
    del meta["mouth_scale"]
    save_npz(tmp_path / "one" / name, arrays_, meta, compress=True)
    assert extract_corpus(corpus, tmp_path / "one", quiet=True).count("cached") == 1  # auto gives 1 here
    forced = extract_corpus(corpus, tmp_path / "one", quiet=True, mouth_scale=2)
    assert forced.count("extracted") == 1
    assert UtteranceFeatures.load(tmp_path / "one" / name).render_scale == 2


def _upscaled(src: Path, dst: Path, interpolation: int, crf: int) -> Path:
    from avlips.media import read_audio, read_video, write_video

    video = read_video(src)
    frames = np.stack([cv2.resize(f, (2 * f.shape[1], 2 * f.shape[0]), interpolation=interpolation)
                       for f in video.frames])  # fmt: skip
    write_video(dst, frames, video.fps, audio=read_audio(src), crf=crf)
    return dst


def _detail(crops: np.ndarray) -> tuple[float, float]:
    """Mean gradient magnitude (the benchmark's sharpness) and mean absolute Laplacian (the finest detail)."""
    g = crops.astype(np.float32).mean(axis=-1)
    gy, gx = np.gradient(g, axis=(1, 2))
    lap = np.mean([np.abs(cv2.Laplacian(x, cv2.CV_32F)).mean() for x in g])
    return float(np.mean(np.hypot(gx, gy))), float(lap)


@pytest.mark.realdata
@pytest.mark.slow
def test_grid_clips_upscaled_twice_render_sharper_mouths(
    s1_videos: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Three s1 clips upscaled 2x (nearest neighbour, lossless: detail at the new resolution that an 80x48 crop
    cannot hold); a model on two with k = 2 against the same pipeline forced to scale 1, rendered into the third."""
    from avlips.animate import animate
    from avlips.model.io import LipsModel
    from avlips.training import TrainSettings, train_model

    corpus = tmp_path / "corpus"
    corpus.mkdir()
    clips = [_upscaled(v, corpus / f"{v.stem}.mp4", cv2.INTER_NEAREST, 0) for v in s1_videos[:3]]
    summary = extract_corpus(corpus, tmp_path / "features", quiet=True)
    assert summary.ok and "3 recording(s) keep mouths at 160x96" in summary.report()
    feats = load_features_dir(tmp_path / "features")
    assert [u.render_scale for u in feats] == [2, 2, 2]
    assert all(1.3 < native_scale(u.mouth_transforms, u.face_valid) < 1.8 for u in feats)
    train = feats[:2]
    # the 80x48 features are those of --mouth-scale 1 (the render crop is cut beside them)
    one = extract_recording(clips[0], config=CONFIG, mouth_scale=1)
    np.testing.assert_array_equal(one.mouth, train[0].mouth)
    settings = TrainSettings(mixtures=4, criterion="ml", max_iter=10, converter="gmm")
    model = train_model(train, settings, quiet=True)
    assert model.samples is not None and (model.samples.crop_shape, model.samples.scale) == ((96, 160), 2)
    path = tmp_path / "model.npz"
    model.save(path)
    assert LipsModel.load(path).samples.crop_shape == (96, 160)  # type: ignore[union-attr]
    # recordings of mixed scales train (the 80x48 library here), with a note
    mixed = [train[0], dataclasses.replace(train[1], render_mouth=None)]
    assert train_model(mixed, settings).samples.crop_shape == (48, 80)  # type: ignore[union-attr]
    assert "render crops of mixed scales (1 at 1x, 1 at 2x" in capsys.readouterr().err
    forced = LipsModel.load(path)
    forced.samples = build_library([dataclasses.replace(u, render_mouth=None) for u in train], forced.eigenlips)
    measured = {}
    original = extract_recording(clips[2], config=CONFIG, mouth_scale=2)
    for name, m in (("k2", LipsModel.load(path)), ("k1", forced)):
        out = tmp_path / f"{name}.mp4"
        animate(m, audio=clips[2], video=clips[2], output=out, crf=0)
        again = extract_recording(out, config=CONFIG, mouth_scale=2)  # the aligned mouth at the render crop's size
        assert again.render_mouth is not None and original.render_mouth is not None
        ok = np.asarray(again.face_valid) & np.asarray(original.face_valid)
        out_detail = _detail(again.render_mouth.decode_all()[ok])
        in_detail = _detail(original.render_mouth.decode_all()[ok])
        measured[name] = [o / i for o, i in zip(out_detail, in_detail, strict=True)]
    print("\ndetail of the re-extracted 160x96 mouth over the original's (gradient, Laplacian):", measured)
    # the finest detail: the 160x96 samples keep it (0.83 of the original's measured, against 0.72)
    assert measured["k2"][1] > 1.08 * measured["k1"][1], measured
    # the mean gradient (central differences, blind to the finest scale) stays near the original's for both
    assert 0.9 < measured["k2"][0] < 1.1, measured
