"""Linear experts of the diagonal GMM (avlips.model.experts): fit, conversion, MCTE, model file, training."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from avlips.errors import InputShapeError, ModelFormatError
from avlips.model.convert import Converter, stream_frames
from avlips.model.experts import LinearExperts, fit_experts
from avlips.model.gmm import JointGMM
from avlips.model.gv import generate
from avlips.model.mcte import train_mcte
from avlips.streams import JointLayout, default_streams


def test_fit_recovers_each_mixtures_line_and_its_residual_variance() -> None:
    rng = np.random.default_rng(0)
    a = [rng.standard_normal((3, 2)), rng.standard_normal((3, 2))]
    xs, ys, seqs = [], [], []
    for _ in range(4):
        x = rng.standard_normal((500, 3))
        seq = rng.integers(0, 2, 500)
        y = np.where(seq[:, None] == 0, x @ a[0] + 1.0, x @ a[1] - 2.0) + 0.01 * rng.standard_normal((500, 2))
        xs.append(x)
        ys.append(y)
        seqs.append(seq)
    means = np.array([[0.5, 0.5], [-1.0, -1.0]])
    experts, resid = fit_experts(xs, ys, seqs, means, np.ones((2, 2)), ridge=1e-6)
    np.testing.assert_allclose(experts.weight[0], a[0], atol=2e-3)
    np.testing.assert_allclose(experts.weight[1], a[1], atol=2e-3)
    # E = mu + A x + d reproduces the frames: the bias absorbs the difference to the GMM's mean
    x = rng.standard_normal((10, 3))
    np.testing.assert_allclose(means[0] + experts.offsets(x, np.zeros(10, int)), x @ a[0] + 1.0, atol=5e-3)
    np.testing.assert_allclose(resid, 1e-4, rtol=0.2)


def test_a_mixture_with_too_few_frames_keeps_its_gmm_parameters() -> None:
    rng = np.random.default_rng(1)
    x = rng.standard_normal((100, 4))
    seq = np.zeros(100, int)
    seq[:5] = 1  # 5 frames < 2 * Dx
    variances = np.array([[2.0, 2.0], [3.0, 3.0]])
    experts, resid = fit_experts([x], [rng.standard_normal((100, 2))], [seq], np.zeros((2, 2)), variances)
    assert np.all(experts.weight[1] == 0) and np.all(experts.bias[1] == 0)
    np.testing.assert_array_equal(resid[1], variances[1])
    assert np.any(experts.weight[0] != 0)


def test_valid_frames_only_are_fitted() -> None:
    rng = np.random.default_rng(2)
    x = rng.standard_normal((400, 2))
    y = x @ np.array([[1.0], [2.0]])
    y_bad = y.copy()
    y_bad[:100] = 1e6  # frames without a face: garbage that must not enter the fit
    valid = np.arange(400) >= 100
    experts, _ = fit_experts([x], [y_bad], [np.zeros(400, int)], np.zeros((1, 1)), np.ones((1, 1)), valid=[valid],
                             ridge=1e-9)  # fmt: skip
    np.testing.assert_allclose(experts.weight[0], [[1.0], [2.0]], atol=1e-6)


def test_offsets_refuse_inputs_of_the_wrong_width() -> None:
    experts = LinearExperts(np.zeros((2, 3, 4)), np.zeros((2, 4)))
    with pytest.raises(InputShapeError, match=r"\(T, 3\)"):
        experts.offsets(np.zeros((5, 2)), np.zeros(5, int))
    with pytest.raises(InputShapeError):
        LinearExperts(np.zeros((2, 3, 4)), np.zeros((3, 4)))


@pytest.fixture(scope="module")
def gmm() -> JointGMM:
    from tests.test_streaming import standin_gmm

    return standin_gmm(JointLayout(default_streams()), np.random.default_rng(6), mixtures=4, n=3000)


def _random_experts(gmm: JointGMM, mode: str, seed: int) -> LinearExperts:
    rng = np.random.default_rng(seed)
    dx = {"speech": 39, "au": 12, "speech+au": 51}[mode]
    return LinearExperts(0.05 * rng.standard_normal((4, dx, 40)), 0.1 * rng.standard_normal((4, 40)))


@pytest.mark.parametrize("sequence", ["map", "soft"])
def test_the_converter_moves_each_frames_mean_by_its_experts_offset(gmm: JointGMM, sequence: str) -> None:
    rng = np.random.default_rng(3)
    inputs = {"mfcc": rng.standard_normal((80, 13))}
    experts = {"speech": _random_experts(gmm, "speech", 4)}
    conv = Converter(gmm, "speech", sequence, experts=experts)
    got = conv.convert(inputs)
    plain = Converter(gmm, "speech", sequence).convert(inputs)
    assert np.abs(got - plain).max() > 1e-3  # the experts change the trajectory
    x = stream_frames(gmm.layout, "mfcc", inputs["mfcc"])
    post = conv.posteriors(inputs)
    cols = gmm.layout.indices(("lips",))
    mu, var = gmm.means_[:, cols], gmm.covariances_[:, cols]
    if sequence == "map":
        m = post.argmax(axis=1)
        want = generate(mu[m] + experts["speech"].offsets(x, m), var[m], conv.windows, None)
    else:
        E = mu[None] + experts["speech"].all_offsets(x)
        prec = post @ (1 / var)
        want = generate(np.einsum("tm,tmk->tk", post, E / var[None]) / prec, 1 / prec, conv.windows, None)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_frames_without_aus_read_speechs_experts(gmm: JointGMM) -> None:
    rng = np.random.default_rng(5)
    inputs = {"mfcc": rng.standard_normal((60, 13)), "au": rng.standard_normal((60, 4))}
    lost = np.zeros(60, bool)
    lost[20:30] = True
    experts = {m: _random_experts(gmm, m, k) for k, m in enumerate(("speech", "speech+au"))}
    conv = Converter(gmm, "speech+au", experts=experts)
    frames, mask, _ = conv._inputs(inputs, lost)
    seq = conv.posteriors(inputs, lost).argmax(axis=1)
    off = conv.expert_offsets(frames, mask, seq)
    x_speech = stream_frames(gmm.layout, "mfcc", inputs["mfcc"], edges=conv.edges)
    np.testing.assert_allclose(off[lost], experts["speech"].offsets(x_speech[lost], seq[lost]))
    x_full = np.concatenate([frames["mfcc"], frames["au"]], axis=1)
    np.testing.assert_allclose(off[~lost], experts["speech+au"].offsets(x_full[~lost], seq[~lost]))


def _utterances(gmm: JointGMM, n: int, seed: int) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    mix = np.random.default_rng(99).standard_normal((13, 20))
    for _ in range(n):
        mfcc = np.cumsum(rng.normal(0, 0.3, (120, 13)), axis=0) / 3
        out.append({"mfcc": mfcc, "lips": np.tanh(mfcc @ mix) + 0.05 * rng.standard_normal((120, 20))})
    return out


def test_mcte_refines_the_experts_and_lowers_the_loss(gmm: JointGMM) -> None:
    utts = _utterances(gmm, 6, 1)
    conv = Converter(gmm, "speech")
    xs = [stream_frames(gmm.layout, "mfcc", u["mfcc"]) for u in utts]
    seqs = [conv.mixture_sequence({"mfcc": u["mfcc"]}) for u in utts]
    ys = [stream_frames(gmm.layout, "lips", u["lips"]) for u in utts]
    cols = gmm.layout.indices(("lips",))
    experts, resid = fit_experts(xs, ys, seqs, gmm.means_[:, cols], gmm.covariances_[:, cols])
    start = JointGMM.from_arrays(gmm.to_arrays(), layout=gmm.layout)
    start.covariances_[:, cols] = resid
    plain = train_mcte(gmm, utts, mode="speech", epochs=3)
    both = ("means", "precisions", "experts")
    result = train_mcte(start, utts, mode="speech", epochs=3, experts={"speech": experts}, update=both)
    assert result.experts is not None and np.abs(result.experts.weight - experts.weight).max() > 0
    fixed = train_mcte(start, utts, mode="speech", epochs=3, experts={"speech": experts})
    assert fixed.experts is None  # the weights stay the ML ones unless asked for
    assert fixed.loss_history[-1] < fixed.loss_history[0]
    assert result.loss_history[-1] < result.loss_history[0]
    assert result.loss_history[0] < plain.loss_history[0]  # the experts' ML is already below the plain ML
    # the converter with the refined experts gives the loss MCTE reports for them
    best = Converter(result.gmm, "speech", experts={"speech": result.experts})
    loss = np.mean([np.sum((best.convert({"mfcc": u["mfcc"]}) - u["lips"]) ** 2) for u in utts])
    assert loss == pytest.approx(min(result.loss_history), rel=1e-9)


def test_a_full_covariance_gmm_refuses_experts(gmm: JointGMM) -> None:
    rng = np.random.default_rng(0)
    full = JointGMM(2, layout=gmm.layout, covariance_type="full", max_iter=3, random_state=0)
    full.fit(rng.standard_normal((400, gmm.layout.dim)))
    with pytest.raises(ModelFormatError, match="diagonal"):
        Converter(full, "speech", experts={"speech": _random_experts(gmm, "speech", 0)})


# ------------------------------------------------------------------------------------------- trained models
@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[object, Path]:
    from tests.test_training import _synthetic_utterance

    from avlips.training import MCTESettings, TrainSettings, train_model

    rng = np.random.default_rng(0)
    feats = [_synthetic_utterance(rng, f"u{i}") for i in range(4)]
    settings = TrainSettings(mixtures=3, max_iter=20, mcte=MCTESettings(epochs=2), converter="gmm", gmm_experts=True)
    model = train_model(feats, settings, quiet=True)
    path = tmp_path_factory.mktemp("experts") / "model.npz"
    model.save(path)
    return model, path


def test_training_fits_experts_for_every_mode_and_the_file_keeps_them(trained: tuple[object, Path]) -> None:
    from avlips.model.io import LipsModel

    model, path = trained
    assert set(model.experts) == {"speech", "au", "speech+au"}  # type: ignore[attr-defined]
    loaded = LipsModel.load(path)
    for mode, ex in model.experts.items():  # type: ignore[attr-defined]
        np.testing.assert_array_equal(loaded.experts[mode].weight, ex.weight)
        np.testing.assert_array_equal(loaded.experts[mode].bias, ex.bias)
        assert np.any(ex.weight != 0)


@pytest.mark.parametrize(
    ("key", "damage", "message"),
    [
        ("experts.speech.weight", lambda a: a[:, :5], r"experts\.speech\.weight must be float64 \(3, "),
        ("experts.au.bias", lambda a: np.full_like(a, np.nan), r"experts\.au\.bias holds NaN or infinite"),
        ("experts.speech.weight", lambda a: np.where(a == a.flat[0], np.inf, a), r"speech\.weight holds NaN"),
        ("experts.speech+au.weight", lambda a: a.astype(np.float32), r"experts\.speech\+au\.weight"),
    ],
)
def test_a_model_file_with_damaged_experts_is_refused_naming_it(
    trained: tuple[object, Path], tmp_path: Path, key: str, damage: object, message: str
) -> None:
    from avlips.fileio import load_npz, save_npz
    from avlips.model.io import FORMAT, LipsModel

    _, path = trained
    arrays, meta = load_npz(path, kind=FORMAT, versions=(1,), error=ModelFormatError)
    arrays[key] = damage(arrays[key])  # type: ignore[operator]
    bad = tmp_path / "bad.npz"
    save_npz(bad, arrays, meta)
    with pytest.raises(ModelFormatError, match=r"bad\.npz") as info:
        LipsModel.load(bad)
    assert info.match(message)


def test_a_model_file_listing_experts_it_lacks_is_refused(trained: tuple[object, Path], tmp_path: Path) -> None:
    from avlips.fileio import load_npz, save_npz
    from avlips.model.io import FORMAT, LipsModel

    _, path = trained
    arrays, meta = load_npz(path, kind=FORMAT, versions=(1,), error=ModelFormatError)
    del arrays["experts.au.weight"]
    bad = tmp_path / "bad.npz"
    save_npz(bad, arrays, meta)
    with pytest.raises(ModelFormatError, match=r"experts\.au\.weight.*missing"):
        LipsModel.load(bad)


def test_a_model_file_listing_a_mode_twice_is_refused(trained: tuple[object, Path], tmp_path: Path) -> None:
    from avlips.fileio import load_npz, save_npz
    from avlips.model.io import FORMAT, LipsModel

    _, path = trained
    arrays, meta = load_npz(path, kind=FORMAT, versions=(1,), error=ModelFormatError)
    meta["experts"] = [*meta["experts"], *meta["experts"]]  # each copy would be loaded again
    bad = tmp_path / "twice.npz"
    save_npz(bad, arrays, meta)
    with pytest.raises(ModelFormatError, match=r"twice\.npz: malformed list of linear experts \(modes, each once\)"):
        LipsModel.load(bad)


def test_full_covariance_trains_no_experts_and_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tests.test_training import _synthetic_utterance

    from avlips.cli import main
    from avlips.training import TrainSettings

    assert TrainSettings(covariance_type="full", criterion="ml").to_dict()["gmm_experts"] is False  # as trained
    assert TrainSettings().to_dict()["gmm_experts"] is True
    feats = tmp_path / "features"
    rng = np.random.default_rng(0)
    for i in range(2):
        _synthetic_utterance(rng, f"u{i}").save(feats / f"u{i}.npz")
    out = tmp_path / "model.npz"
    args = ["train", str(feats), "-o", str(out), "--covariance", "full", "--criterion", "ml", "--gmm-experts", "-q"]
    assert main(args) == 1
    assert "--gmm-experts needs a diagonal-covariance GMM" in capsys.readouterr().err
    assert not out.exists()
