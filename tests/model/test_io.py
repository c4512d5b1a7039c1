"""The model file: round trip, and every kind of bad file refused with ModelFormatError naming it."""

from __future__ import annotations

import io
import json
import math
import struct
import tracemalloc
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from avlips.errors import ModelFormatError
from avlips.features.config import FeatureConfig
from avlips.fileio import load_npz, save_npz
from avlips.model.gmm import JointGMM
from avlips.model.io import FORMAT, MAX_MODEL_BYTES, LipsModel, TrainingInfo, layout_to_dict
from avlips.streams import MAX_WINDOW_REACH, STATIC_DELTA, STATIC_DELTA_DELTA2, JointLayout, StreamSpec

CONFIG = FeatureConfig(n_mfcc=3, n_lips_components=2, mouth_height=4, mouth_width=5)
LAYOUT = JointLayout(
    (
        StreamSpec("mfcc", 3, STATIC_DELTA_DELTA2),
        StreamSpec("au", 4, STATIC_DELTA_DELTA2),
        StreamSpec("lips", 2, STATIC_DELTA),
    )
)


def _eigenlips_arrays(rng: np.random.Generator) -> dict[str, np.ndarray]:
    d = 4 * 5 * 3
    q, _ = np.linalg.qr(rng.normal(size=(d, 2)))
    return {
        "mean": rng.uniform(0, 255, size=d),
        "components": q.T.copy(),
        "explained_variance": np.array([9.0, 4.0]),
        "explained_variance_ratio": np.array([0.5, 0.2]),
        "crop_shape": np.array([4, 5, 3], dtype=np.int64),
    }


def _model(covariance_type: str = "diag") -> LipsModel:
    rng = np.random.default_rng(0)
    X = rng.normal(size=(400, LAYOUT.dim)) + rng.integers(0, 3, size=(400, 1)) * 3.0
    gmm = JointGMM(3, layout=LAYOUT, covariance_type=covariance_type, max_iter=5, stream_weights={"au": 0.5}).fit(X)
    return LipsModel(
        feature_config=CONFIG,
        layout=LAYOUT,
        normalization={
            "mfcc": (rng.normal(size=3), rng.uniform(0.5, 2, size=3)),
            "au": (rng.normal(size=4), rng.uniform(0.5, 2, size=4)),
        },
        eigenlips_arrays=_eigenlips_arrays(rng),
        reference_face=rng.integers(0, 256, size=(6, 7, 3), dtype=np.uint8),
        gv=np.array([3.0, 1.5]),
        gv_variance=np.array([0.5, 0.25]),
        gmm=gmm,
        stream_weights={"mfcc": 1.0, "au": 0.7},
        training=TrainingInfo(
            criterion="mcte",
            mixtures=3,
            ml_log_likelihood=list(gmm.log_likelihood_history_),
            mcte_loss=[3.0, 2.5],
            n_utterances=4,
            n_frames=400,
            settings={"random_state": 0},
        ),
    )


@pytest.mark.parametrize("covariance_type", ["diag", "full"])
def test_round_trip(tmp_path: Path, covariance_type: str) -> None:
    model = _model(covariance_type)
    path = tmp_path / "m.npz"
    model.save(path)
    back = LipsModel.load(path)
    assert back.feature_config == CONFIG
    assert back.layout.names == LAYOUT.names
    assert [s.dim for s in back.layout.streams] == [s.dim for s in LAYOUT.streams]
    for (_, _, c1), (_, _, c2) in zip(back.layout.spec("mfcc").windows, LAYOUT.spec("mfcc").windows, strict=True):
        np.testing.assert_array_equal(c1, c2)
    np.testing.assert_array_equal(back.gmm.means_, model.gmm.means_)
    np.testing.assert_array_equal(back.gmm.covariances_, model.gmm.covariances_)
    assert back.gmm.covariance_type == covariance_type
    np.testing.assert_array_equal(back.gmm.stream_weight_vector(), [1.0, 0.5, 1.0])
    for k in model.normalization:
        np.testing.assert_array_equal(back.normalization[k][1], model.normalization[k][1])
    for k in model.eigenlips_arrays:
        np.testing.assert_array_equal(back.eigenlips_arrays[k], model.eigenlips_arrays[k])
    assert back.reference_face is not None and model.reference_face is not None
    np.testing.assert_array_equal(back.reference_face, model.reference_face)
    np.testing.assert_array_equal(back.gv, [3.0, 1.5])
    np.testing.assert_array_equal(back.gv_variance, [0.5, 0.25])
    assert back.stream_weights == model.stream_weights
    assert back.training == model.training
    x = np.random.default_rng(1).normal(size=(10, 9))
    np.testing.assert_array_equal(back.gmm.predict_proba(x, ("mfcc",)), model.gmm.predict_proba(x, ("mfcc",)))
    assert back.eigenlips.components_.shape == (2, 60)
    assert back.config is back.feature_config
    assert back.input_streams == ("mfcc", "au")
    np.testing.assert_allclose(back.normalize("au", model.normalization["au"][0][None]), 0.0)


def _rewrite(src: Path, dst: Path, *, arrays: dict | None = None, meta: dict | None = None, drop: str = "") -> None:
    a, m = load_npz(src, kind=FORMAT, versions=(1,), error=ModelFormatError)
    a.update(arrays or {})
    m.update(meta or {})
    a.pop(drop, None)
    save_npz(dst, a, m)


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    path = tmp_path / "good.npz"
    _model().save(path)
    return path


def test_truncated_files(saved: Path, tmp_path: Path) -> None:
    data = saved.read_bytes()
    for frac in (0.0, 0.1, 0.5, 0.9, 0.999):
        bad = tmp_path / f"trunc{frac}.npz"
        bad.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(ModelFormatError, match=str(bad)):
            LipsModel.load(bad)


def test_corrupted_bytes(saved: Path, tmp_path: Path) -> None:
    data = bytearray(saved.read_bytes())
    rng = np.random.default_rng(2)
    for i, pos in enumerate(rng.choice(len(data), size=25, replace=False)):
        bad = tmp_path / f"corrupt{i}.npz"
        flipped = bytearray(data)
        flipped[pos] ^= 0xFF
        bad.write_bytes(bytes(flipped))
        try:
            LipsModel.load(bad)
        except ModelFormatError as exc:
            assert str(bad) in str(exc)
        # A flip in a zip field nobody checks (e.g. a timestamp) may leave a valid model: then it must be the same.
        else:
            np.testing.assert_array_equal(LipsModel.load(bad).gmm.means_, LipsModel.load(saved).gmm.means_)


def test_foreign_files(tmp_path: Path) -> None:
    text = tmp_path / "notes.npz"
    text.write_text("hello")
    plain = tmp_path / "plain.npz"
    np.savez(plain, x=np.zeros(3))
    zipped = tmp_path / "other.npz"
    with zipfile.ZipFile(zipped, "w") as zf:
        zf.writestr("readme.txt", "not numpy")
    other_kind = tmp_path / "features.npz"
    save_npz(other_kind, {"x": np.zeros(2)}, {"format": "avlips-features", "version": 1})
    for path in (text, plain, zipped, other_kind, tmp_path / "missing.npz"):
        with pytest.raises(ModelFormatError, match=str(path)):
            LipsModel.load(path)


def test_other_version(saved: Path, tmp_path: Path) -> None:
    bad = tmp_path / "v2.npz"
    _rewrite(saved, bad, meta={"version": 2})
    with pytest.raises(ModelFormatError, match="version"):
        LipsModel.load(bad)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"arrays": {"gmm.means": np.zeros((3, 5))}}, "means"),
        ({"arrays": {"gmm.covariances": np.zeros((3, 31))}}, "covariances"),
        ({"arrays": {"gmm.weights": np.array([0.5, 0.5, 0.5])}}, "sum to 1"),
        ({"arrays": {"gmm.weights": np.array([1, 0, 0], dtype=np.int64)}}, "dtype"),
        ({"arrays": {"norm.mfcc.std": np.array([1.0, 0.0, 1.0])}}, "positive"),
        ({"arrays": {"norm.au.mean": np.zeros(3)}}, "normalisation mean"),
        ({"arrays": {"norm.au.mean": np.array([0.0, np.nan, 0.0, 0.0])}}, "normalisation mean"),
        ({"arrays": {"eigenlips.components": np.zeros((3, 60))}}, "components"),
        ({"drop": "gmm.means"}, "missing"),
        ({"arrays": {"extra": np.zeros(2)}}, "unexpected"),
        ({"meta": {"layout": [{"name": "mfcc", "static_dim": 3, "windows": []}]}}, "layout"),
        (
            {"meta": {"feature_config": {"n_mfcc": 5, "n_lips_components": 2, "mouth_height": 4, "mouth_width": 5}}},
            "statics",
        ),
        ({"meta": {"feature_config": {"bogus": 1}}}, "unknown feature settings"),
        ({"meta": {"feature_config": {**CONFIG.to_dict(), "hop_ms": 100.0}}}, "settings cannot be used: MFCC framing"),
        ({"meta": {"feature_config": {**CONFIG.to_dict(), "mouth_height": 1}}}, r"eigenlips are of \(4, 5, 3\) crops"),
        ({"meta": {"training": {"criterion": "magic"}}}, "criterion"),
        ({"meta": {"stream_weights": {"nose": 1.0}}}, "stream weight"),
        ({"arrays": {"reference_face": np.zeros((4, 4, 3))}}, "reference face"),
        ({"arrays": {"gv": np.array([1.0, -1.0])}}, "global variance"),
        ({"arrays": {"gv_variance": np.array([1.0, 0.0])}}, "GV's variance must be positive"),
        ({"arrays": {"gv_variance": np.array([1.0, 1.0, 1.0])}}, "GV's variance must be"),
        ({"drop": "gv_variance"}, "missing"),
    ],
)
def test_inconsistent_contents(saved: Path, tmp_path: Path, change: dict, message: str) -> None:
    bad = tmp_path / "bad.npz"
    _rewrite(saved, bad, **change)
    with pytest.raises(ModelFormatError, match=message) as info:
        LipsModel.load(bad)
    assert str(bad) in str(info.value)


def test_save_refuses_an_inconsistent_model_and_leaves_no_file(tmp_path: Path) -> None:
    model = _model()
    model.normalization.pop("au")
    with pytest.raises(ModelFormatError, match="normalisation"):
        model.save(tmp_path / "m.npz")
    assert list(tmp_path.iterdir()) == []


def test_save_refuses_a_model_larger_than_loading_accepts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import avlips.model.io as model_io

    model = _model()
    model.save(tmp_path / "fits.npz")
    monkeypatch.setattr(model_io, "MAX_MODEL_BYTES", 1000)  # as a library of 150 000 mouths would overflow 256 MB
    with pytest.raises(ModelFormatError, match=r"big\.npz: the model's arrays take .* more than a model file may hold"):
        model.save(tmp_path / "big.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fits.npz"]  # written, it would never have loaded


def test_metadata_is_plain_json(saved: Path) -> None:
    with np.load(saved, allow_pickle=False) as data:
        meta = json.loads(str(data["__meta__"][()]))
    assert meta["format"] == "avlips-model" and meta["version"] == 1
    assert meta["training"]["mixtures"] == 3 and meta["gmm"]["covariance_type"] == "diag"
    assert [s["name"] for s in meta["layout"]] == ["mfcc", "au", "lips"]


# ------------------------------------------------------------------------- crafted files: bounded before allocating


def _with_member(
    src: Path, dst: Path, name: str, shape: tuple[int, ...], descr: str = "|u1", *, declare: bool = True
) -> Path:
    """``src`` with member ``name`` replaced by one whose .npy header declares ``shape`` (and, with ``declare``, its
    zip directory entry the matching size), though it holds only a few bytes: a zip bomb before it is inflated."""
    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(head, {"descr": descr, "fortran_order": False, "shape": shape})
    declared = len(head.getvalue()) + math.prod(shape) * np.dtype(descr).itemsize
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            if info.filename != name:
                zout.writestr(info.filename, zin.read(info))
        zout.writestr(name, head.getvalue() + bytes(4096))
    if not declare:
        return dst
    raw = bytearray(dst.read_bytes())
    entry = raw.rfind(b"PK\x01\x02")
    assert raw[entry + 46 : entry + 46 + len(name)] == name.encode()  # the last directory entry is the new member
    raw[entry + 24 : entry + 28] = struct.pack("<L", declared)
    dst.write_bytes(bytes(raw))
    return dst


def test_a_zip_bomb_model_is_refused_before_allocating(saved: Path, tmp_path: Path) -> None:
    # A 40000 x 35000 RGB reference face: 4.2 GB once inflated, in a file of a few kB.
    bomb = _with_member(saved, tmp_path / "bomb.npz", "reference_face.npy", (40000, 35000, 3))
    assert bomb.stat().st_size < 100_000
    tracemalloc.start()
    try:
        with pytest.raises(ModelFormatError, match=r"bomb\.npz: its arrays would take 4005\.\d MB") as info:
            LipsModel.load(bomb)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20
    assert f"at most {MAX_MODEL_BYTES / 2**20:.1f} MB" in str(info.value)


def test_an_array_header_declaring_a_huge_shape_is_refused(saved: Path, tmp_path: Path) -> None:
    # The header says 2^62 float64 (the product overflows int64), the member holds a few bytes: no MemoryError.
    bad = _with_member(saved, tmp_path / "huge.npz", "gmm.means.npy", (2**31, 2**31), "<f8", declare=False)
    with pytest.raises(ModelFormatError, match=r"huge\.npz: .*gmm\.means"):
        LipsModel.load(bad)


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"sample_rate": 0}, "sample_rate = 0"),
        ({"sample_rate": 10**12}, "sample_rate"),
        ({"hop_ms": float("nan")}, "hop_ms = nan"),
        ({"window_ms": 3.6e6}, "window_ms"),
        ({"hop_ms": -5.0}, "hop_ms"),
        ({"n_mels": 10**9}, "n_mels"),
        ({"mouth_height": 10**6}, "mouth_height"),
        ({"n_mfcc": 50, "n_mels": 40}, "50 MFCC from 40 mel bands"),
        ({"fmin": 9000.0}, "fmin"),
        ({"max_gap": 2.5}, "whole number"),
        ({"sample_rate": float("inf")}, "sample_rate"),
        ({"neutral_frames": "many"}, "neutral_frames"),
    ],
)
def test_absurd_feature_settings_are_refused(saved: Path, tmp_path: Path, settings: dict, match: str) -> None:
    bad = tmp_path / "settings.npz"
    _rewrite(saved, bad, meta={"feature_config": {**CONFIG.to_dict(), **settings}})
    with pytest.raises(ModelFormatError, match=match) as info:
        LipsModel.load(bad)
    assert str(info.value).startswith(f"{bad}: ") and str(bad) not in str(info.value)[len(str(bad)) :]


def test_a_window_of_200001_coefficients_is_refused_at_once(saved: Path, tmp_path: Path) -> None:
    layout = layout_to_dict(LAYOUT)
    layout[2]["windows"][1] = [100_000, 100_000, [0.0] * 100_000 + [1.0] + [0.0] * 100_000]
    bad = tmp_path / "window.npz"
    _rewrite(saved, bad, meta={"layout": layout})
    with pytest.raises(ModelFormatError, match=rf"window\.npz: .*'lips'.*from 0 to {MAX_WINDOW_REACH}"):
        LipsModel.load(bad)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda lay: lay[0].update(static_dim=10**12), "dimensions"),
        (lambda lay: lay[0].update(windows=[[0, 0, [1.0]]] * 100), "at most"),
        (lambda lay: lay[0].update(windows=[[1.5, 1, [0.0, 1.0, 0.0]]]), "whole numbers"),
        (lambda lay: lay.extend({**lay[0], "name": f"s{i}"} for i in range(20)), "at most 16"),
    ],
)
def test_absurd_layouts_are_refused(saved: Path, tmp_path: Path, change: Callable[[list], None], match: str) -> None:
    layout = layout_to_dict(LAYOUT)
    change(layout)
    bad = tmp_path / "layout.npz"
    _rewrite(saved, bad, meta={"layout": layout})
    with pytest.raises(ModelFormatError, match=match) as info:
        LipsModel.load(bad)
    assert str(bad) in str(info.value)
