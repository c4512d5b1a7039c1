"""The lip-shape target: its basis, the GMM's shape stream, the neural head, the model file and streaming."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from avlips.corpus import UtteranceFeatures, aligned_streams
from avlips.errors import FeatureError, InputShapeError, ModelFormatError, TrainingError
from avlips.features.lip_shape import N_SHAPE_POINTS, LipShapeBasis, column
from avlips.fileio import load_npz, save_npz
from avlips.media import read_audio
from avlips.model.convert import convert_statics, convert_targets
from avlips.model.io import FORMAT, VERSION, LipsModel
from avlips.streaming import StreamingConverter
from avlips.training import TrainSettings, train_model


def _opening_shapes(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Shapes whose only motion is the lower lip and chin moving down by ``opening``, plus small noise."""
    neutral = rng.normal(size=(N_SHAPE_POINTS, 3))
    opening = rng.uniform(0, 0.3, size=n)
    moving = np.zeros((N_SHAPE_POINTS, 3))
    for mp in (14, 17, 152, 18, 200, 199, 175):
        moving[column(mp), 1] = 1.0
    shapes = neutral + opening[:, None, None] * moving + rng.normal(scale=1e-4, size=(n, N_SHAPE_POINTS, 3))
    return shapes, neutral


def test_the_basis_finds_the_one_motion_and_round_trips() -> None:
    rng = np.random.default_rng(0)
    shapes, neutral = _opening_shapes(rng, 400)
    basis = LipShapeBasis(3).fit(shapes - neutral, neutral)
    assert basis.explained_variance_ratio_ is not None and basis.explained_variance_ratio_[0] > 0.99
    coefs = basis.transform(shapes, neutral)
    np.testing.assert_allclose(basis.shapes(coefs), shapes, atol=1e-3)
    again = LipShapeBasis.from_arrays(basis.to_arrays(), source="m.npz")
    np.testing.assert_array_equal(again.transform(shapes, neutral), coefs)
    with pytest.raises(InputShapeError, match=r"must be finite \(T, 67, 3\)"):
        basis.transform(shapes[:, :10], neutral)
    with pytest.raises(TrainingError, match="at least 4 frames"):
        LipShapeBasis(3).fit(shapes[:2] - neutral, neutral)
    bad = basis.to_arrays()
    bad["components"] = bad["components"] * 2.0
    with pytest.raises(ModelFormatError, match="m.npz: lip-shape components must be .* orthonormal"):
        LipShapeBasis.from_arrays(bad, source="m.npz")
    with pytest.raises(ModelFormatError, match=r"m.npz: lip-shape arrays \['mean'\] are missing"):
        LipShapeBasis.from_arrays({k: v for k, v in basis.to_arrays().items() if k != "mean"}, source="m.npz")


# -- real GRID clips --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def features(grid_shape_features: list[UtteranceFeatures]) -> list[UtteranceFeatures]:
    return grid_shape_features


@pytest.fixture(scope="module")
def model(grid_shape_model: LipsModel) -> LipsModel:
    return grid_shape_model


@pytest.mark.realdata
def test_a_model_converts_the_lip_shape_with_both_converters(
    model: LipsModel, features: list[UtteranceFeatures], tmp_path: Path
) -> None:
    assert model.shape is not None and model.shape.n_components == 6
    assert model.neural is not None and model.neural.n_shape == 6
    held = features[4]
    truth = aligned_streams(held, model.eigenlips, interpolation="cubic", lip_shape=model.shape.basis)
    valid = truth.face_valid
    for converter in ("gmm", "neural"):
        out = convert_targets(model, truth, "speech+au", au_missing=~valid, converter=converter)
        assert out["shape"].shape == (len(valid), 6) and np.all(np.isfinite(out["shape"]))
        # the same lips as without the shape: the extra target changes nothing of the eigenlips
        lips = convert_statics(model, truth, "speech+au", au_missing=~valid, converter=converter)
        np.testing.assert_array_equal(out["lips"], lips)
        # the jaw's motion of an unseen clip, from the camera's AUs: the first coefficient follows the truth
        r = np.corrcoef(out["shape"][:, 0], truth["shape"][:, 0])[0, 1]
        assert r > 0.7, (converter, r)  # four training clips and a 32-wide network: a weak model, still a strong fit
        landmarks = model.shape.shapes(out["shape"])
        assert landmarks.shape == (len(valid), N_SHAPE_POINTS, 3)
    assert "shape" not in convert_targets(model, truth, "speech", shape=False)
    # the model file keeps it
    path = tmp_path / "m.npz"
    model.save(path)
    again = LipsModel.load(path)
    assert again.shape is not None and again.neural is not None and again.neural.n_shape == 6
    for converter in ("gmm", "neural"):
        a = convert_targets(model, truth, "speech", converter=converter)["shape"]
        b = convert_targets(again, truth, "speech", converter=converter)["shape"]
        np.testing.assert_array_equal(a, b)


@pytest.mark.realdata
def test_crafted_shape_arrays_are_refused(model: LipsModel, tmp_path: Path) -> None:
    path = tmp_path / "m.npz"
    model.save(path)
    arrays, meta = load_npz(path, kind=FORMAT, versions=(VERSION,), error=ModelFormatError)
    cases = {
        "shape.experts.speech.weight": np.zeros((3, 4, 5)),
        "shape.experts.au.bias": np.full_like(arrays["shape.experts.au.bias"], np.nan),
        "shape.means": np.zeros((99, 18)),
        "shape.variances": -np.asarray(arrays["shape.variances"]),
        "neural.speech.shape.w": np.zeros((32, 17), np.float32),
        "neural.au.shape.variance": np.full(18, np.nan),
    }
    for key, value in cases.items():
        bad = tmp_path / f"bad-{key}.npz"
        listed = {**meta, "shape": sorted({*meta["shape"], key[len("shape.") :]})} if key.startswith("shape.") else meta
        save_npz(bad, {**arrays, key: value}, listed)
        with pytest.raises(ModelFormatError, match=f"bad-{key}"):
            LipsModel.load(bad)
    bad = tmp_path / "bad-mode.npz"
    other = {"shape.experts.other.weight": np.zeros((1, 1, 1)), "shape.experts.other.bias": np.zeros((1, 1))}
    save_npz(bad, {**arrays, **other}, {**meta, "shape": [*meta["shape"], "experts.other.weight",
                                                          "experts.other.bias"]})  # fmt: skip
    with pytest.raises(ModelFormatError, match="bad-mode.npz: lip-shape experts of mode 'other', whose lips have none"):
        LipsModel.load(bad)
    # the messages name the shape's arrays as the file does, not the lips' of the same mode
    save_npz(bad, {**arrays, "shape.experts.speech.bias": np.zeros((1, 2))}, meta)
    with pytest.raises(ModelFormatError, match=r"array shape\.experts\.speech\.bias must be float64"):
        LipsModel.load(bad)
    listed = {**meta, "shape": [*meta["shape"], "experts.speech.foo"]}
    save_npz(bad, {**arrays, "shape.experts.speech.foo": np.zeros(1)}, listed)
    with pytest.raises(ModelFormatError, match=r"unknown shape target arrays \['experts\.speech\.foo'\]"):
        LipsModel.load(bad)
    # a neural converter with a head of another width than the shape target
    model2 = dataclasses.replace(model, shape=None)
    with pytest.raises(ModelFormatError, match="lip-shape head has 6 components, the model's lip-shape target 0"):
        model2.validate("m2")


@pytest.mark.realdata
def test_streaming_gives_the_offline_lip_shape(model: LipsModel, features: list[UtteranceFeatures]) -> None:
    held = features[4]
    audio = read_audio(held.source, sample_rate=model.feature_config.sample_rate)
    for converter in ("gmm", "neural"):
        # an MLPG window over the whole clip: the streaming solution is the offline one
        conv = StreamingConverter(model, "speech", converter=converter, past_ms=3500, lookahead_ms=3500)
        for i in range(0, len(audio.samples), 1234):
            conv.push_audio(audio.samples[i : i + 1234])
        conv.flush()
        frames = conv.pull_all()
        offline = convert_targets(model, {"mfcc": held.mfcc}, "speech", converter=converter)
        assert frames.shape is not None and frames.shape.shape == offline["shape"].shape
        np.testing.assert_allclose(frames.shape, offline["shape"], rtol=0, atol=1e-6 * offline["shape"].std())
        np.testing.assert_allclose(frames.lips, offline["lips"], rtol=0, atol=1e-6 * offline["lips"].std())
    plain = StreamingConverter(model, "speech", shape=False)
    plain.push_audio(audio.samples)
    plain.flush()
    assert plain.pull_all().shape is None
    without = dataclasses.replace(model, shape=None, neural=None, converter="gmm")
    with pytest.raises(ModelFormatError, match="no lip-shape target"):
        StreamingConverter(without, "speech", shape=True)


@pytest.mark.realdata
@pytest.mark.parametrize("mode", ["speech", "au", "speech+au"])
def test_the_gmms_lip_shape_experts_stream_as_offline_with_face_losses(
    model: LipsModel, features: list[UtteranceFeatures], mode: str
) -> None:
    from tests.test_streaming import _aus, _offline_statics

    assert model.shape is not None and set(model.shape.experts) == set(model.experts) == {"speech", "au", "speech+au"}
    rate = model.feature_config.sample_rate
    x = read_audio(features[4].source, sample_rate=rate).samples
    au = _aus(len(x) / rate) if mode != "speech" else None  # the face lost for 160 ms: speech's experts there
    conv = StreamingConverter(model, mode, converter="gmm", past_ms=3500, lookahead_ms=3500)
    k = 0
    for i in range(0, len(x), 1234):
        conv.push_audio(x[i : i + 1234])
        while au is not None and k < au[0].size and au[0][k] <= min(i + 1234, len(x)) / rate:
            conv.push_au(au[1][k] if au[2][k] else None, au[0][k])
            k += 1
    conv.flush()
    streamed = conv.pull_all().shape
    statics, missing = _offline_statics(model, x, au)
    offline = convert_targets(model, statics, mode, au_missing=missing, converter="gmm")["shape"]
    assert streamed is not None and streamed.shape == offline.shape
    np.testing.assert_allclose(streamed, offline, rtol=0, atol=1e-6 * offline.std())
    # the experts move the shape (a model from before them converts with the mixtures' means alone, as it did)
    bare = dataclasses.replace(model, shape=dataclasses.replace(model.shape, experts={}))
    plain = convert_targets(bare, statics, mode, au_missing=missing, converter="gmm")["shape"]
    assert np.abs(plain - offline).max() > 1e-2 * offline.std()


@pytest.mark.realdata
def test_features_without_the_lip_shape_train_a_model_without_it(features: list[UtteranceFeatures]) -> None:
    bare = [dataclasses.replace(u, lip_shape=None, lip_neutral=None) for u in features[:3]]
    model = train_model(bare, TrainSettings(mixtures=3, max_iter=5, criterion="ml", converter="gmm"), quiet=True)
    assert model.shape is None
    basis = LipShapeBasis(2).fit(np.random.default_rng(0).normal(size=(5, N_SHAPE_POINTS, 3)), np.zeros((67, 3)))
    with pytest.raises(FeatureError, match="no lip shape .*extract them again"):
        aligned_streams(bare[0], model.eigenlips, lip_shape=basis)
