"""Eigenlips: PCA of mouth crops on synthetic data, a saved round trip, and held-out reconstruction on GRID clips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from avlips.errors import InputShapeError, ModelFormatError, TrainingError
from avlips.features.config import FeatureConfig
from avlips.features.eigenlips import Eigenlips
from avlips.features.face import FaceTracker, track_faces
from avlips.features.mouth import crop_mouths, mouth_transforms
from avlips.fileio import load_npz, save_npz
from avlips.media import read_video

SHAPE = (6, 8, 3)


def low_rank_crops(n: int, rank: int, rng: np.random.Generator, noise: float = 0.0) -> np.ndarray:
    d = int(np.prod(SHAPE))
    basis = np.linalg.qr(rng.normal(size=(d, rank)))[0].T
    x = 120.0 + rng.normal(scale=[20.0 * 0.7**k for k in range(rank)], size=(n, rank)) @ basis
    x += rng.normal(scale=noise, size=x.shape)
    return np.clip(x, 0, 255).reshape((n, *SHAPE))


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0**2 / np.mean((np.asarray(a, float) - np.asarray(b, float)) ** 2)))


def test_pca_recovers_a_low_rank_basis() -> None:
    rng = np.random.default_rng(0)
    crops = low_rank_crops(200, rank=4, rng=rng)
    model = Eigenlips(n_components=4).fit(crops)
    np.testing.assert_allclose(model.components_ @ model.components_.T, np.eye(4), atol=1e-10)
    held_out = low_rank_crops(20, rank=4, rng=np.random.default_rng(0))  # same basis (same seed), new draws
    recon = model.inverse_transform(model.transform(held_out))
    assert recon.shape == held_out.shape
    np.testing.assert_allclose(recon, held_out, atol=1e-3)  # float32 fit
    assert np.all(np.diff(model.explained_variance_) <= 0)
    assert model.explained_variance_ratio_.sum() == pytest.approx(1.0, abs=1e-5)
    coefs = model.transform(crops)
    np.testing.assert_allclose(coefs.var(axis=0, ddof=1), model.explained_variance_, rtol=1e-4)


def test_fit_is_deterministic_and_partial_variance_is_explained() -> None:
    crops = low_rank_crops(150, rank=10, rng=np.random.default_rng(1), noise=2.0)
    a = Eigenlips(n_components=3, random_state=5).fit(crops)
    b = Eigenlips(n_components=3, random_state=5).fit(crops)
    np.testing.assert_array_equal(a.components_, b.components_)
    assert 0.5 < a.explained_variance_ratio_.sum() < 1.0
    sub = Eigenlips(n_components=3, random_state=5, max_samples=60).fit(crops)
    assert sub.components_.shape == (3, int(np.prod(SHAPE)))


def test_arrays_round_trip_through_a_file(tmp_path: Path) -> None:
    crops = low_rank_crops(80, rank=6, rng=np.random.default_rng(2), noise=1.0).astype(np.uint8)
    model = Eigenlips(n_components=5).fit(crops)
    path = tmp_path / "lips.npz"
    save_npz(path, model.to_arrays(), {"format": "eigenlips-test", "version": 1})
    arrays, _ = load_npz(path, kind="eigenlips-test", versions=(1,), error=ModelFormatError)
    again = Eigenlips.from_arrays(arrays)
    assert again.crop_shape_ == SHAPE and again.n_components == 5
    for key, value in model.to_arrays().items():
        np.testing.assert_array_equal(again.to_arrays()[key], value)  # bit for bit
    np.testing.assert_allclose(again.transform(crops), model.transform(crops), rtol=1e-12, atol=1e-10)
    coefs = model.transform(crops[:3])
    np.testing.assert_allclose(again.inverse_transform(coefs), model.inverse_transform(coefs), rtol=1e-12)


def test_from_arrays_refuses_inconsistent_arrays() -> None:
    model = Eigenlips(n_components=3).fit(low_rank_crops(40, rank=5, rng=np.random.default_rng(3), noise=1.0))
    good = model.to_arrays()
    bad_cases = {
        "missing": {k: v for k, v in good.items() if k != "mean"},
        "mean shape": {**good, "mean": good["mean"][:-1]},
        "crop shape": {**good, "crop_shape": np.array([6, 8, 4])},
        "variances": {**good, "explained_variance": good["explained_variance"][:2]},
        "nan": {**good, "components": np.where(np.eye(3, good["components"].shape[1]) > 0, np.nan, 0.0)},
        "not orthonormal": {**good, "components": 2.0 * good["components"]},
    }
    for case, arrays in bad_cases.items():
        with pytest.raises(ModelFormatError, match="lips.npz"):
            Eigenlips.from_arrays(arrays, source="lips.npz")
        assert case


def test_misuse_raises_clear_errors() -> None:
    crops = low_rank_crops(30, rank=3, rng=np.random.default_rng(4))
    with pytest.raises(TrainingError, match="not fitted"):
        Eigenlips(3).transform(crops)
    with pytest.raises(TrainingError, match="at least 21"):
        Eigenlips(20).fit(crops[:10])
    with pytest.raises(InputShapeError, match="max_samples"):
        Eigenlips(3, max_samples=3)
    assert Eigenlips(3, max_samples=4).fit(crops).components_.shape[0] == 3  # the smallest sample that works
    model = Eigenlips(3).fit(crops)
    with pytest.raises(InputShapeError, match="basis is for"):
        model.transform(np.zeros((2, 5, 8, 3)))
    with pytest.raises(InputShapeError):
        model.inverse_transform(np.zeros((2, 4)))
    with pytest.raises(InputShapeError):
        model.inverse_transform(np.full((2, 3), np.inf))


# -- real clips --------------------------------------------------------------------------------------------------


@pytest.mark.realdata
def test_pca_reconstructs_held_out_mouths_far_better_than_the_mean(s1_videos: list[Path]) -> None:
    config = FeatureConfig()
    clips = s1_videos[::60][:5]  # four to fit, a fifth (another sentence) held out
    crops = []
    with FaceTracker() as tracker:
        for path in clips:
            video = read_video(path)
            track = track_faces(video.frames, tracker=tracker)
            crops.append(crop_mouths(video.frames, mouth_transforms(track, config), config))
    train, test = np.concatenate(crops[:-1]), crops[-1]
    model = Eigenlips(n_components=config.n_lips_components).fit(train)
    recon = model.inverse_transform(model.transform(test))
    mean_image = np.broadcast_to(model.mean_.reshape(model.crop_shape_), test.shape)
    pca_db, mean_db = psnr(recon, test), psnr(mean_image, test)
    print(
        f"\nheld-out mouth crops ({len(test)} frames of {clips[-1].name}; fit on {len(train)}): PSNR with "
        f"{model.n_components} eigenlips {pca_db:.2f} dB, mean image {mean_db:.2f} dB; explained variance "
        f"{model.explained_variance_ratio_.sum():.3f}"
    )
    assert pca_db > mean_db + 6.0
    assert model.explained_variance_ratio_[0] > model.explained_variance_ratio_[-1]
