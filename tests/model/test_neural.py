"""The neural converter: learning, MLPG smoothing, the speech fallback, determinism and the model-file arrays."""

from __future__ import annotations

import dataclasses
from functools import cache

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d
from threadpoolctl import threadpool_limits

from avlips.errors import InputShapeError, ModelFormatError, TrainingError
from avlips.evaluation.baselines import RidgeBaseline
from avlips.model.context import context_offsets, stack_context
from avlips.model.mlpg import mlpg
from avlips.model.neural import NeuralConverter, NeuralSettings, lips_targets
from avlips.streams import STATIC_DELTA, STATIC_DELTA_DELTA2, JointLayout, StreamSpec, apply_windows

LAYOUT = JointLayout(
    (
        StreamSpec("mfcc", 3, STATIC_DELTA_DELTA2),
        StreamSpec("au", 2, STATIC_DELTA_DELTA2),
        StreamSpec("lips", 2, STATIC_DELTA),
    )
)
SETTINGS = NeuralSettings(
    context=12, stride=3, hidden=(32, 32), epochs=40, max_frames=3000, batch_size=64, learning_rate=3e-3, patience=8
)
MODES = ("speech", "au", "speech+au")


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread():
    # Small matrices on a shared machine: threaded BLAS only spins.
    with threadpool_limits(1):
        yield


def corpus(n_utt: int, T: int, seed: int) -> list[dict[str, np.ndarray]]:
    """Smooth latents s1 (seen linearly by "mfcc", 6 frames later than the lips) and s2 (seen by "au").

    The lips are even (nonlinear) functions of them, which no linear map of the inputs can follow: lips_0 is s1^2
    (speech sees it) and lips_1 is |s2| (the AUs see it). Inputs are roughly unit-variance, as normalised inputs are.
    """
    rng = np.random.default_rng(seed)
    mix = np.random.default_rng(99).normal(size=(1, 3))  # one mixing for every call
    utts = []
    for _ in range(n_utt):
        s = gaussian_filter1d(rng.standard_normal((T + 6, 2)), sigma=5.0, axis=0) * 5.0
        s1, s2 = s[6:, 0], s[:T, 1]
        mfcc = s[:T, :1] @ mix + 0.1 * rng.standard_normal((T, 3))  # the sound lags the mouth by 6 frames
        au = np.stack([s2, -s2], axis=1) + 0.1 * rng.standard_normal((T, 2))
        lips = np.stack([s1**2, np.abs(s2)], axis=1) * 10.0
        utts.append({"mfcc": mfcc, "au": au, "lips": lips, "valid": np.ones(T, bool)})
    return utts


@cache
def fitted(random_state: int = 0) -> NeuralConverter:
    return NeuralConverter(LAYOUT, dataclasses.replace(SETTINGS, random_state=random_state)).fit(corpus(30, 160, 1))


def mse(pred: np.ndarray, true: np.ndarray, dims: slice | list[int] = slice(None)) -> float:
    return float(np.mean(np.sum((pred[:, dims] - true[:, dims]) ** 2, axis=1)))


#: The lips dimensions each mode's inputs can explain.
SEEN = {"speech": [0], "au": [1], "speech+au": [0, 1]}


def test_it_learns_a_nonlinear_mapping_that_ridge_on_the_same_context_cannot() -> None:
    conv = fitted()
    test = corpus(6, 160, 2)
    ridge = RidgeBaseline(MODES, context=SETTINGS.context, stride=SETTINGS.stride).fit(corpus(30, 160, 1))
    mean = np.concatenate([u["lips"] for u in corpus(30, 160, 1)]).mean(axis=0)
    for mode in MODES:
        d = SEEN[mode]
        nn = np.mean([mse(conv.convert(u, mode), u["lips"], d) for u in test])
        lin = np.mean([mse(ridge.predict(u, mode), u["lips"], d) for u in test])
        flat = np.mean([mse(np.tile(mean, (len(u["lips"]), 1)), u["lips"], d) for u in test])
        assert nn < 0.5 * lin, (mode, nn, lin)
        assert nn < 0.3 * flat, (mode, nn, flat)
    assert set(conv.fit_info) >= {*MODES, "seconds"}


def test_mlpg_smooths_the_frame_predictions() -> None:
    conv = fitted()
    u = corpus(1, 200, 3)[0]
    for mode in MODES:
        raw = conv.convert(u, mode, use_mlpg=False)
        smooth = conv.convert(u, mode)
        rough_raw = np.mean(np.diff(raw, n=2, axis=0) ** 2)
        rough = np.mean(np.diff(smooth, n=2, axis=0) ** 2)
        assert rough < 0.5 * rough_raw, (mode, rough, rough_raw)
        # and it is Eq. 5 on the network's means with the held-out residual variances
        means = conv.predict_frames(conv.stack_inputs(u, mode), mode)
        np.testing.assert_allclose(smooth, mlpg(means, conv.variances(mode), LAYOUT.spec("lips").windows))
        assert mse(smooth, u["lips"]) < 1.1 * mse(raw, u["lips"])


def test_the_gv_corrections_generate_from_the_networks_means_and_variances() -> None:
    from avlips.model.gv import GlobalVariance, apply_gv, gv_mlpg, gv_statistics

    conv = fitted()
    u = corpus(1, 200, 3)[0]
    mean, var = gv_statistics([t["lips"] for t in corpus(30, 160, 1)])
    windows = LAYOUT.spec("lips").windows
    for mode in MODES:
        plain = conv.convert(u, mode)
        post = conv.convert_targets(u, mode, gv=GlobalVariance("postfilter", mean))["lips"]
        np.testing.assert_allclose(post, apply_gv(plain, mean))
        ours = conv.convert_targets(u, mode, gv=GlobalVariance("mlpg", mean, var))["lips"]
        means = conv.predict_frames(conv.stack_inputs(u, mode), mode)
        np.testing.assert_allclose(ours, gv_mlpg(means, conv.variances(mode), windows, mean, var))
    with pytest.raises(InputShapeError, match="needs MLPG"):
        conv.convert_targets(u, "speech", use_mlpg=False, gv=GlobalVariance("postfilter", mean))


def test_variances_are_residual_variances_of_statics_and_deltas() -> None:
    conv = fitted()
    for mode in MODES:
        var = conv.variances(mode)
        assert var.shape == (4,) and np.all(var > 0)
        scale = conv._nets[mode].target_scale
        assert np.all(var < scale**2)  # the network explains part of every target's variance


def test_au_missing_frames_use_the_speech_network() -> None:
    conv = fitted()
    u = corpus(1, 160, 4)[0]
    lost = np.zeros(160, bool)
    lost[40:90] = True
    speech = conv.convert(u, "speech", use_mlpg=False)
    with_nan = {**u, "au": np.where(lost[:, None], np.nan, u["au"])}  # lost frames may hold anything
    for mode in ("au", "speech+au"):
        own = conv.convert(u, mode, use_mlpg=False)
        out = conv.convert(with_nan, mode, lost, use_mlpg=False)
        # to float32 rounding: the lost frames are one block of the product there, and BLAS may round by shape
        np.testing.assert_allclose(out[lost], speech[lost], rtol=0, atol=1e-6 * np.abs(speech).max())
        assert not np.allclose(out[~lost], speech[~lost])
        assert np.allclose(out[:20], own[:20], atol=1e-3)  # far from the lost frames the AU context is unchanged
        # with MLPG the speech network's means and variances are spliced in before the solve
        blank = {**u, "au": np.where(lost[:, None], 0.0, u["au"])}
        means = conv.predict_frames(conv.stack_inputs(blank, mode), mode)
        var = np.tile(conv.variances(mode), (160, 1))
        means[lost] = conv.predict_frames(conv.stack_inputs(u, "speech"), "speech")[lost]
        var[lost] = conv.variances("speech")
        ref = mlpg(means, var, LAYOUT.spec("lips").windows)
        np.testing.assert_allclose(conv.convert(with_nan, mode, lost), ref, rtol=0, atol=1e-6 * np.abs(ref).max())
    # AU mode without speech falls back on the training mean; speech mode ignores au_missing
    au_only = {"au": with_nan["au"]}
    out = conv.convert(au_only, "au", lost, use_mlpg=False)
    np.testing.assert_allclose(out[lost], np.tile(conv._nets["au"].target_mean[:2], (50, 1)))
    np.testing.assert_array_equal(conv.convert(u, "speech", lost), conv.convert(u, "speech"))


def test_fallback_needs_the_speech_network() -> None:
    conv = NeuralConverter(LAYOUT, dataclasses.replace(SETTINGS, epochs=2)).fit(corpus(6, 80, 5), modes=("au",))
    u = corpus(1, 80, 6)[0]
    lost = np.zeros(80, bool)
    lost[10:20] = True
    conv.convert(u, "au")
    with pytest.raises(InputShapeError, match="fit mode 'speech'"):
        conv.convert(u, "au", lost)
    with pytest.raises(InputShapeError, match="not fitted"):
        conv.convert(u, "speech")


def test_round_trip_through_arrays_gives_identical_outputs(tmp_path) -> None:
    conv = fitted()
    arrays = conv.to_arrays()
    path = tmp_path / "nn.npz"
    np.savez(path, **arrays)
    with np.load(path, allow_pickle=False) as f:
        loaded = {k: f[k] for k in f.files}
    settings = NeuralSettings.from_dict(conv.settings.to_dict())
    assert settings == conv.settings
    again = NeuralConverter.from_arrays(loaded, LAYOUT, settings, source=str(path))
    u = corpus(1, 120, 7)[0]
    lost = np.zeros(120, bool)
    lost[50:70] = True
    assert again.modes == MODES
    for mode in MODES:
        np.testing.assert_array_equal(again.convert(u, mode), conv.convert(u, mode))
        np.testing.assert_array_equal(again.convert(u, mode, lost), conv.convert(u, mode, lost))


def _refused(arrays: dict[str, np.ndarray], match: str, settings: NeuralSettings = SETTINGS) -> None:
    with pytest.raises(ModelFormatError, match=rf"crafted\.npz: .*{match}"):
        NeuralConverter.from_arrays(arrays, LAYOUT, settings, source="crafted.npz")


def test_crafted_arrays_are_refused() -> None:
    good = fitted().to_arrays()

    def but(**changes: np.ndarray | None) -> dict[str, np.ndarray]:
        out = {k.replace("__", "."): v for k, v in good.items()}
        for k, v in changes.items():
            key = k.replace("__", ".").replace("_plus_", "+")
            if v is None:
                out.pop(key)
            else:
                out[key] = v
        return out

    w0 = good["speech.net0.w0"]
    _refused(but(speech__net0__w0=w0[:-1]), "speech.net0.w0 must be float32")
    _refused(but(speech__net0__w0=w0.astype(np.float64)), "speech.net0.w0 must be float32")
    _refused(but(speech__net0__w0=np.full_like(w0, np.nan)), "NaN")
    _refused(but(speech_plus_au__net0__b1=np.full(32, np.inf, np.float32)), "NaN or infinite")
    _refused(but(au__variance=np.zeros(4)), "au.variance must be positive")
    _refused(but(au__target_scale=-np.ones(4)), "must be positive")
    _refused(but(au__target_mean=np.zeros(5)), r"float64 \(4,\)")
    _refused(but(speech__net0__w2=None), "missing")
    _refused(but(offsets=np.arange(3, dtype=np.int64)), "offsets")
    _refused(but(offsets=None), "offsets")
    _refused(but(extra=np.zeros(1)), "unknown")
    _refused({"offsets": good["offsets"]}, "no network")
    # a huge layer asked for by the settings: the sizes must match the settings, which are bounded
    _refused(but(speech__net0__w1=np.zeros((32, 10**5), np.float32)), "speech.net0.w1 must be float32")
    with pytest.raises(ModelFormatError, match="crafted.npz: .*hidden"):
        NeuralSettings.from_dict({**SETTINGS.to_dict(), "hidden": [10**6]}, source="crafted.npz")
    with pytest.raises(ModelFormatError, match="crafted.npz: .*context"):
        NeuralSettings.from_dict({**SETTINGS.to_dict(), "context": 10**7}, source="crafted.npz")
    with pytest.raises(ModelFormatError, match="crafted.npz: unknown"):
        NeuralSettings.from_dict({**SETTINGS.to_dict(), "surprise": 1}, source="crafted.npz")
    with pytest.raises(ModelFormatError, match="crafted.npz"):
        NeuralSettings.from_dict([1, 2], source="crafted.npz")


def test_fit_is_deterministic_for_a_random_state() -> None:
    data = corpus(8, 100, 8)
    s = dataclasses.replace(SETTINGS, epochs=3)
    a = NeuralConverter(LAYOUT, s).fit(data).to_arrays()
    b = NeuralConverter(LAYOUT, s).fit(data).to_arrays()
    c = NeuralConverter(LAYOUT, dataclasses.replace(s, random_state=1)).fit(data).to_arrays()
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["speech.net0.w0"], c["speech.net0.w0"])


def test_frames_without_a_face_are_not_trained_on() -> None:
    data = corpus(10, 100, 9)
    poisoned = [{**u, "lips": u["lips"].copy(), "valid": u["valid"].copy()} for u in data]
    for u in poisoned:
        u["lips"][30:50] = 1e4  # what a lost face would leave, had it been trained on
        u["valid"][30:50] = False
    s = dataclasses.replace(SETTINGS, epochs=5)
    conv = NeuralConverter(LAYOUT, s).fit(poisoned, modes=("speech",))
    assert np.all(np.abs(conv._nets["speech"].target_mean) < 100)
    out = conv.convert(corpus(1, 100, 10)[0], "speech")
    assert np.all(np.abs(out) < 500)


def test_settings_are_validated_and_round_trip() -> None:
    s = NeuralSettings(context=30, stride=6, hidden=[64], mlpg=False)  # a list becomes a tuple
    assert s.hidden == (64,) and NeuralSettings.from_dict(s.to_dict()) == s
    # missing fields: defaults, but for the loss weights, which files from before them were trained without
    assert NeuralSettings.from_dict({"context": 20}) == NeuralSettings(context=20, weight_power=0.0)
    for bad in (
        {"context": -1},
        {"stride": 0},
        {"hidden": ()},
        {"hidden": (0,)},
        {"hidden": (8,) * 9},
        {"epochs": 0},
        {"alpha": float("nan")},
        {"learning_rate": 0.0},
        {"validation_fraction": 0.5},
        {"batch_size": 2.5},
        {"mlpg": 1},
        {"lr_decay": 0.0},
        {"lr_decay": 1.5},
        {"ensemble": 0},
        {"ensemble": 17},
        {"weight_power": -0.5},
        {"weight_power": 3.0},
    ):
        with pytest.raises(InputShapeError, match="neural converter settings"):
            NeuralSettings(**bad)  # type: ignore[arg-type]


def test_each_coefficient_weighs_in_the_loss_by_its_variance_to_the_weight_power(monkeypatch) -> None:
    seen = {}
    real_train = NeuralConverter._train

    def spy(self, data, rng):
        seen[self.settings.weight_power] = data.weight.copy()
        return real_train(self, data, rng)

    monkeypatch.setattr(NeuralConverter, "_train", spy)
    utts = corpus(8, 80, 4)
    var = np.concatenate([u["lips"] for u in utts]).var(axis=0)
    fits = {}
    for power in (0.0, 1.0):
        settings = dataclasses.replace(SETTINGS, weight_power=power, epochs=2, validation_fraction=0.25)
        fits[power] = NeuralConverter(LAYOUT, settings).fit(utts, ("speech",))
    n_win = len(LAYOUT.spec("lips").windows)
    np.testing.assert_array_equal(seen[0.0], np.ones(2 * n_win, np.float32))
    w = var / var.mean()  # the statics' variances (those of the training frames the network fits)
    np.testing.assert_allclose(seen[1.0], np.tile(w / w.mean(), n_win), rtol=0.05)
    assert not np.allclose(fits[0.0].convert(utts[0], "speech"), fits[1.0].convert(utts[0], "speech"))
    # a model file from before the setting existed was trained with equal weights, and says so
    old = {k: v for k, v in NeuralSettings().to_dict().items() if k != "weight_power"}
    assert NeuralSettings.from_dict(old).weight_power == 0.0 and NeuralSettings().weight_power == 0.5


def test_lookahead_and_streaming_rows() -> None:
    conv = fitted()
    assert conv.lookahead_frames == 12
    np.testing.assert_array_equal(conv.offsets, context_offsets(12, 3))
    assert NeuralConverter(LAYOUT, NeuralSettings(context=40, stride=6)).lookahead_frames == 36
    u = corpus(1, 100, 11)[0]
    # a streaming buffer stacked on its own gives the same rows wherever the full context is inside it
    rows = stack_context(np.concatenate([u["mfcc"], u["au"]], axis=1)[20:70], conv.offsets)
    full = conv.predict_frames(conv.stack_inputs(u, "speech+au"), "speech+au")
    inner = slice(12, 50 - 12)
    # to float32 rounding (some BLAS kernels round a product by its number of rows)
    np.testing.assert_allclose(
        conv.predict_frames(rows, "speech+au")[inner], full[20:70][inner], rtol=0, atol=1e-6 * np.abs(full).max()
    )
    assert conv.input_dim("speech+au") == 9 * 5
    with pytest.raises(InputShapeError, match=r"\(N, 45\)"):
        conv.predict_frames(rows[:, :-1], "speech+au")


def test_bad_inputs_are_refused() -> None:
    conv = fitted()
    u = corpus(1, 50, 12)[0]
    with pytest.raises(InputShapeError, match="unknown mode"):
        conv.convert(u, "lips")
    with pytest.raises(InputShapeError, match="'au'"):
        conv.convert({"mfcc": u["mfcc"]}, "speech+au")
    with pytest.raises(InputShapeError, match=r"\(T, 3\)"):
        conv.convert({"mfcc": u["mfcc"][:, :2]}, "speech")
    with pytest.raises(InputShapeError, match="NaN"):
        conv.convert({"mfcc": np.full((50, 3), np.nan)}, "speech")
    with pytest.raises(InputShapeError, match="different lengths"):
        conv.convert({"mfcc": u["mfcc"], "au": u["au"][:40]}, "speech+au")
    with pytest.raises(InputShapeError, match="au_missing"):
        conv.convert(u, "au", np.ones(49, bool))
    with pytest.raises(TrainingError):
        NeuralConverter(LAYOUT, SETTINGS).fit([])
    with pytest.raises(TrainingError, match="holds out all"):
        NeuralConverter(LAYOUT, dataclasses.replace(SETTINGS, validation_fraction=0.4)).fit(corpus(1, 50, 0))
    with pytest.raises(InputShapeError, match="lips"):
        NeuralConverter(LAYOUT, SETTINGS).fit([{"mfcc": u["mfcc"], "lips": u["lips"][:, :1]}])
    with pytest.raises(InputShapeError, match="not fitted"):
        NeuralConverter(LAYOUT, SETTINGS).to_arrays()


def test_edge_targets_replicate_the_edges() -> None:
    y = np.tile(np.array([[5.0, -3.0]]), (10, 1))
    t = lips_targets(y, STATIC_DELTA)
    np.testing.assert_array_equal(t[:, :2], y)
    np.testing.assert_array_equal(t[:, 2:], 0.0)  # a constant trajectory has no delta, edges included
    z = np.arange(10.0)[:, None]
    np.testing.assert_array_equal(lips_targets(z, STATIC_DELTA)[1:-1], apply_windows(z, STATIC_DELTA)[1:-1])


def test_an_ensemble_averages_its_networks_and_round_trips() -> None:
    data = corpus(10, 100, 13)
    s = dataclasses.replace(SETTINGS, epochs=4, ensemble=2)
    conv = NeuralConverter(LAYOUT, s).fit(data, modes=("speech",))
    arrays = conv.to_arrays()
    assert not np.array_equal(arrays["speech.net0.w0"], arrays["speech.net1.w0"])
    u = corpus(1, 80, 14)[0]
    rows = conv.stack_inputs(u, "speech")
    singles = []
    for k in range(2):
        mine = {key: v for key, v in arrays.items() if ".net" not in key or f".net{k}." in key}
        one = {key.replace(f".net{k}.", ".net0."): v for key, v in mine.items()}
        net = NeuralConverter.from_arrays(one, LAYOUT, dataclasses.replace(s, ensemble=1), source="one.npz")
        singles.append(net.predict_frames(rows, "speech"))
    np.testing.assert_allclose(conv.predict_frames(rows, "speech"), np.mean(singles, axis=0), rtol=1e-5, atol=1e-4)
    again = NeuralConverter.from_arrays(arrays, LAYOUT, s, source="two.npz")
    np.testing.assert_array_equal(again.convert(u, "speech"), conv.convert(u, "speech"))
    with pytest.raises(ModelFormatError, match=r"two\.npz: .*net1.* missing"):
        NeuralConverter.from_arrays({k: v for k, v in arrays.items() if ".net1." not in k}, LAYOUT, s, source="two.npz")
    with pytest.raises(ModelFormatError, match=r"two\.npz: unknown"):
        NeuralConverter.from_arrays(arrays, LAYOUT, dataclasses.replace(s, ensemble=1), source="two.npz")


def test_training_streams_must_have_one_length() -> None:
    u = corpus(2, 60, 15)
    u[1] = {**u[1], "mfcc": u[1]["mfcc"][:50]}
    with pytest.raises(InputShapeError, match="training utterance 1: input streams have 50 frames, lips 60"):
        NeuralConverter(LAYOUT, dataclasses.replace(SETTINGS, validation_fraction=0.0)).fit(u, modes=("speech",))


def test_a_shorter_lookahead_reads_less_of_the_future_and_says_so() -> None:
    """The lips lead the sound by 6 frames here: a window that stops short of them cannot follow speech."""
    test = corpus(6, 160, 7)
    errors = {}
    for look in (0, 6):
        settings = dataclasses.replace(SETTINGS, lookahead=look)
        assert settings.offsets.max() == look and settings.offsets.min() == -SETTINGS.context
        conv = NeuralConverter(LAYOUT, settings).fit(corpus(30, 160, 1), modes=("speech",))
        assert conv.lookahead_frames == look
        errors[look] = np.mean([mse(conv.convert(u, "speech"), u["lips"], [0]) for u in test])
        again = NeuralConverter.from_arrays(conv.to_arrays(), LAYOUT, settings)
        np.testing.assert_array_equal(again.convert(test[0], "speech"), conv.convert(test[0], "speech"))
        with pytest.raises(ModelFormatError, match="offsets"):
            NeuralConverter.from_arrays(conv.to_arrays(), LAYOUT, dataclasses.replace(settings, lookahead=look + 3))
    assert errors[6] < 0.5 * errors[0], errors
    with pytest.raises(InputShapeError, match="lookahead must be an integer in"):
        NeuralSettings(context=12, lookahead=13)


def test_the_joint_output_layer_gives_the_two_table_conversion() -> None:
    # The lip shape goes through one output layer with the lips (its columns already MLPG's side-by-side layout):
    # the same numbers as the lips' layer and the shape head apart, interleaved (an ensemble's path), and the lips
    # the same with and without it.
    train = corpus(12, 160, 1)
    for u in train:
        u["shape"] = np.stack([u["lips"][:, 0] - u["lips"][:, 1], 0.5 * u["lips"][:, 1]], axis=1)
    conv = NeuralConverter(LAYOUT, dataclasses.replace(SETTINGS, epochs=5)).fit(train)
    assert conv.n_shape == 2
    u = corpus(1, 150, 4)[0]
    lost = np.zeros(150, bool)
    lost[40:70] = True
    for mode in MODES:
        net = conv._nets[mode]
        fused = net._joint
        assert fused is not None and fused.weight is not None
        for missing in (None, lost):
            got = conv.convert_targets(u, mode, missing)
            # the two tables: the lips' layer and the head, interleaved for one MLPG solve
            two_tables = {m: dataclasses.replace(n._joint, weight=None, bias=None) for m, n in conv._nets.items()}
            kept = {m: n._joint for m, n in conv._nets.items()}
            for m, n in conv._nets.items():
                n._joint = two_tables[m]
            try:
                ref = conv.convert_targets(u, mode, missing)
            finally:
                for m, n in conv._nets.items():
                    n._joint = kept[m]
            for key in ("lips", "shape"):
                np.testing.assert_allclose(got[key], ref[key], rtol=1e-5, atol=1e-5 * np.abs(ref[key]).max())
            np.testing.assert_array_equal(got["lips"], conv.convert_targets(u, mode, missing, shape=False)["lips"])
            raw = conv.convert_targets(u, mode, missing, use_mlpg=False)
            assert raw["lips"].shape == (150, 2) and raw["shape"].shape == (150, 2)
            np.testing.assert_array_equal(raw["lips"], conv.convert_targets(u, mode, missing, shape=False,
                                                                            use_mlpg=False)["lips"])  # fmt: skip
