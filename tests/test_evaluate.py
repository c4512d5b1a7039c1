"""Evaluation: folds, metrics, baselines, noise and face-loss conditions, the protocol and its report.

The protocol is tested twice: with a small stand-in engine on generated utterances (fast, every branch), and on a
few real GRID s1 clips with the real feature and model code (``realdata``).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avlips.errors import AvlipsError, InputShapeError
from avlips.evaluation.baselines import MeanBaseline, RidgeBaseline, context_offsets, stack_context
from avlips.evaluation.folds import FitRecord, closed_fold, leave_k_out_folds
from avlips.evaluation.metrics import (
    articulation_ratio,
    average_folds,
    mean_correlation,
    pool,
    relative_improvement,
    score_utterance,
)
from avlips.evaluation.protocol import EvalSettings, run_folds
from avlips.evaluation.report import PAPER_TABLE1, render_markdown, summarise
from avlips.evaluation.robustness import (
    babble_noise,
    burst_mask,
    frames_from_video_mask,
    mix_at_snr,
    signal_power,
    white_noise,
)

# ----------------------------------------------------------------------------------------------------------- folds


@given(n=st.integers(2, 80), k=st.integers(1, 30), seed=st.integers(0, 2**31))
@settings(max_examples=60, deadline=None)
def test_every_utterance_is_tested_exactly_once(n: int, k: int, seed: int) -> None:
    ids = [f"u{i:03d}" for i in range(n)]
    if k >= n:
        with pytest.raises(AvlipsError, match="leave"):
            leave_k_out_folds(ids, k, seed=seed)
        return
    folds = leave_k_out_folds(ids, k, seed=seed)
    tested = [i for f in folds for i in f.test_ids]
    assert sorted(tested) == ids
    sizes = [len(f.test_ids) for f in folds]
    assert max(sizes) <= k and max(sizes) - min(sizes) <= 1
    for f in folds:
        assert not set(f.train_ids) & set(f.test_ids)
        assert sorted(f.train_ids + f.test_ids) == ids


def test_folds_are_deterministic_for_a_seed_and_change_with_it() -> None:
    ids = [f"u{i}" for i in range(60)]
    a = leave_k_out_folds(ids, 20, seed=3)
    assert a == leave_k_out_folds(list(reversed(ids)), 20, seed=3)
    assert a != leave_k_out_folds(ids, 20, seed=4)
    assert len(a) == 3
    assert closed_fold(ids).train_ids == closed_fold(ids).test_ids == tuple(sorted(ids))
    by_id = {i: i.upper() for i in ids}
    train, test = a[0].split(by_id)
    assert train == [i.upper() for i in a[0].train_ids] and test == [i.upper() for i in a[0].test_ids]


def test_repeated_ids_and_bad_holdout_are_refused() -> None:
    with pytest.raises(AvlipsError, match="repeat"):
        leave_k_out_folds(["a", "b", "a"], 1)
    with pytest.raises(AvlipsError, match="holdout"):
        leave_k_out_folds(["a", "b"], 0)


def test_fit_record_finds_leaks() -> None:
    rec = FitRecord()
    rec.add("gmm", ["a", "b"])
    rec.add("eigenlips", ["b", "c"])
    assert rec.leaked(["x"]) == {}
    assert rec.leaked(["c", "x"]) == {"eigenlips": ["c"]}


# --------------------------------------------------------------------------------------------------------- metrics


def test_mse_is_eq16_with_squared_norm_and_pools_frames() -> None:
    rng = np.random.default_rng(0)
    y1, y2 = rng.normal(size=(50, 20)), rng.normal(size=(30, 20))
    p1, p2 = y1 + 0.5, y2 - 1.0
    s1, s2 = score_utterance("a", p1, y1), score_utterance("b", p2, y2)
    assert s1.mse == pytest.approx(20 * 0.25)
    assert s2.mse == pytest.approx(20 * 1.0)
    m = pool([s1, s2])
    assert m.mse == pytest.approx((50 * 5.0 + 30 * 20.0) / 80)
    y = np.concatenate([y1, y2])
    ss_tot = np.sum((y - y.mean(axis=0)) ** 2)
    assert m.nmse == pytest.approx((50 * 5.0 + 30 * 20.0) / ss_tot)
    assert m.n_frames == 80 and m.n_utterances == 2


def test_nmse_of_predicting_the_mean_is_one_and_correlation_of_an_affine_copy_is_one() -> None:
    rng = np.random.default_rng(1)
    y = rng.normal(size=(100, 5)) * [1, 2, 3, 4, 5]
    m = pool([score_utterance("a", np.tile(y.mean(axis=0), (100, 1)), y)])
    assert m.nmse == pytest.approx(1.0)
    assert np.isnan(m.corr)  # a constant prediction has no correlation
    assert mean_correlation(3 * y + 1, y) == pytest.approx(1.0)
    assert mean_correlation(-y, y) == pytest.approx(-1.0)


def test_articulation_is_the_ratio_of_converted_to_true_motion_on_the_first_coefficients() -> None:
    rng = np.random.default_rng(3)
    y = rng.normal(size=(200, 5)) * [4.0, 3.0, 2.0, 1.0, 1.0]
    half = 0.5 * (y - y.mean(axis=0)) + y.mean(axis=0)
    s = score_utterance("a", half, y)
    assert s.articulation == pytest.approx(0.5)
    assert articulation_ratio(y[:, :3] * 2, y[:, :3]) == pytest.approx(2.0)
    # the 4th and later coefficients do not count
    wild = y.copy()
    wild[:, 3:] *= 10
    assert articulation_ratio(wild, y) == pytest.approx(1.0)
    # pooled: the mean over utterances; a constant truth has no ratio
    flat = score_utterance("b", y[:10], np.zeros((10, 5)))
    assert np.isnan(flat.articulation)
    assert pool([s, score_utterance("c", y, y), flat]).articulation == pytest.approx(0.75)


def test_average_folds_is_unweighted_and_relative_improvement() -> None:
    y = np.zeros((10, 2))
    f1 = pool([score_utterance("a", y + 1, y)])
    f2 = pool([score_utterance("b", np.zeros((40, 2)) + 2, np.zeros((40, 2)))])
    assert average_folds([f1, f2]).mse == pytest.approx((2 + 8) / 2)
    assert relative_improvement(8.93e5, 6.95e5) == pytest.approx(0.2217, abs=1e-3)
    assert np.isnan(relative_improvement(0.0, 1.0))


def test_score_rejects_mismatched_or_non_finite_trajectories() -> None:
    with pytest.raises(InputShapeError, match="u1"):
        score_utterance("u1", np.zeros((5, 2)), np.zeros((6, 2)))
    bad = np.zeros((5, 2))
    bad[2, 1] = np.nan
    with pytest.raises(InputShapeError, match="NaN"):
        score_utterance("u1", bad, np.zeros((5, 2)))


# ------------------------------------------------------------------------------------------------------ robustness


@given(snr=st.floats(-10, 40), seed=st.integers(0, 1000))
@settings(max_examples=40, deadline=None)
def test_mix_at_snr_sets_the_snr(snr: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    clean = np.sin(np.linspace(0, 200, 4000)) * rng.uniform(0.01, 1)
    noise = white_noise(4000, rng) * rng.uniform(0.01, 10)
    noisy = mix_at_snr(clean, noise, snr)
    added = noisy - clean
    assert 10 * np.log10(signal_power(clean) / signal_power(added)) == pytest.approx(snr, abs=1e-9)


def test_mix_refuses_silence_and_shape_mismatch() -> None:
    with pytest.raises(InputShapeError, match="silent"):
        mix_at_snr(np.zeros(10), np.ones(10), 10)
    with pytest.raises(InputShapeError):
        mix_at_snr(np.ones(10), np.ones(11), 10)


def test_babble_sums_several_sources_at_equal_power() -> None:
    rng = np.random.default_rng(2)
    sources = [np.sin(np.arange(n) * f) * a for n, f, a in ((900, 0.1, 0.1), (1200, 0.23, 5.0), (700, 0.37, 1.0))]
    b = babble_noise(2000, sources, rng, talkers=3)
    assert b.shape == (2000,)
    # three unit-power sines of different frequencies: power about 3
    assert signal_power(b) == pytest.approx(3.0, rel=0.15)
    with pytest.raises(InputShapeError):
        babble_noise(10, [np.zeros(5)], rng)


@given(n=st.integers(1, 300), share=st.sampled_from([0.0, 0.1, 0.3, 0.6, 1.0]), seed=st.integers(0, 10**6))
@settings(max_examples=80, deadline=None)
def test_burst_mask_loses_the_exact_share_in_bursts(n: int, share: float, seed: int) -> None:
    mask = burst_mask(n, share, np.random.default_rng(seed), mean_burst=8)
    assert mask.shape == (n,) and mask.dtype == bool
    assert mask.sum() == round(share * n)
    if 0 < mask.sum() < n:
        starts = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int)])) == 1)
        expected = max(1, round(mask.sum() / 8))
        assert len(starts) == min(expected, mask.sum(), n - mask.sum() + 1)


def test_bursts_are_long_on_average() -> None:
    mask = burst_mask(1000, 0.3, np.random.default_rng(0), mean_burst=8)
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]]))))[::2]
    assert runs.mean() == pytest.approx(300 / round(300 / 8))


def test_video_mask_goes_to_the_feature_clock_by_nearest_frame() -> None:
    times = np.arange(5) / 25.0
    video = np.array([False, True, False, False, True])
    frames = frames_from_video_mask(video, times, np.arange(33) / 200.0)
    expected = video[np.clip(np.rint(np.arange(33) / 200.0 * 25.0).astype(int), 0, 4)]
    # ties (exactly half-way) go to the earlier frame; compare away from them
    t = np.arange(33) / 200.0 * 25.0
    away = np.abs(t - np.floor(t) - 0.5) > 1e-9
    np.testing.assert_array_equal(frames[away], expected[away])
    assert 0.3 < frames.mean() < 0.5


# ------------------------------------------------------------------------------------------------------- baselines


def _smooth(x: np.ndarray, a: float = 0.8) -> np.ndarray:
    """A stationary AR(1) filter along time: slowly varying, like features at 200 fps."""
    out = np.empty_like(x)
    out[0] = x[0]
    for t in range(1, len(x)):
        out[t] = a * out[t - 1] + x[t]
    return out


def _toy_streams(rng: np.random.Generator, n: int, T: int = 120) -> list[dict[str, np.ndarray]]:
    """Utterances whose lips are a delayed linear function of smoothed MFCCs plus an AU-driven part."""
    out = []
    fixed = np.random.default_rng(1234)  # one mapping for every call: train and test must share it
    mix_m, mix_a = fixed.normal(size=(13, 20)), fixed.normal(size=(4, 20))
    for _ in range(n):
        m, a = _smooth(rng.normal(size=(T, 13))), _smooth(rng.normal(size=(T, 4)))
        lips = np.roll(m, 4, axis=0) @ mix_m + a @ mix_a + 5.0
        out.append(
            {
                "mfcc": m,
                "au": a,
                "lips": lips,
                "au_valid": np.ones(T, bool),
                "times": np.arange(T) / 200.0,
                "first_frame": np.array(0),
            }
        )
    return out


def test_context_window_stacks_shifted_frames() -> None:
    off = context_offsets(4, 2)
    np.testing.assert_array_equal(off, [-4, -2, 0, 2, 4])
    x = np.arange(10.0)[:, None]
    s = stack_context(x, off)
    np.testing.assert_array_equal(s[5], [1, 3, 5, 7, 9])
    np.testing.assert_array_equal(s[0], [0, 0, 0, 2, 4])


def test_ridge_beats_the_mean_and_speech_au_beats_either() -> None:
    rng = np.random.default_rng(5)
    train, test = _toy_streams(rng, 20), _toy_streams(rng, 5)
    mean = MeanBaseline().fit(train)
    ridge = RidgeBaseline(context=8, stride=2).fit(train)

    def mse(mode: str | None) -> float:
        scores = [
            score_utterance("u", mean.predict(len(u["lips"])) if mode is None else ridge.predict(u, mode), u["lips"])
            for u in test
        ]
        return pool(scores).mse

    m_mean, m_sp, m_au, m_both = mse(None), mse("speech"), mse("au"), mse("speech+au")
    assert m_both < min(m_sp, m_au) < max(m_sp, m_au) < m_mean
    assert m_both < 0.05 * m_mean


def test_ridge_falls_back_on_lost_face_frames() -> None:
    rng = np.random.default_rng(6)
    train, test = _toy_streams(rng, 10), _toy_streams(rng, 1)[0]
    ridge = RidgeBaseline(context=8, stride=2).fit(train)
    lost = np.zeros(len(test["lips"]), bool)
    lost[30:60] = True
    both = ridge.predict(test, "speech+au", lost)
    np.testing.assert_allclose(both[lost], ridge.predict(test, "speech")[lost])
    assert not np.allclose(both[~lost], ridge.predict(test, "speech")[~lost])
    au = ridge.predict(test, "au", lost)  # the one fallback rule: frames without AUs use speech alone, in every mode
    np.testing.assert_allclose(au[lost], ridge.predict(test, "speech")[lost])
    assert not np.allclose(au[~lost], ridge.predict(test, "speech")[~lost])


def test_ridge_fallback_needs_the_speech_model() -> None:
    rng = np.random.default_rng(7)
    train, test = _toy_streams(rng, 4), _toy_streams(rng, 1)[0]
    ridge = RidgeBaseline(("au", "speech+au"), context=8, stride=2).fit(train)
    lost = np.zeros(len(test["lips"]), bool)
    lost[10:20] = True
    ridge.predict(test, "au")  # nothing lost: no fallback needed
    for mode in ("au", "speech+au"):
        with pytest.raises(InputShapeError, match="fit mode 'speech'"):
            ridge.predict(test, mode, lost)


# ------------------------------------------------------------------ the protocol with a stand-in engine (no data)


@dataclass
class FakeUtt:
    """The parts of ``UtteranceFeatures`` the protocol touches."""

    id: str
    streams: dict[str, np.ndarray]
    samples: np.ndarray
    video_times: np.ndarray
    source: str = ""
    config: Any = None


@dataclass
class _Cfg:
    frame_rate: float = 200.0


@dataclass
class SpyEngine:
    """A least-squares 'model', with a log of the ids each fitting step actually received."""

    calls: list[tuple[str, frozenset[str]]] = field(default_factory=list)

    def _saw(self, piece: str, ids: Sequence[str]) -> None:
        self.calls.append((piece, frozenset(ids)))

    def fit(self, train: Sequence[FakeUtt], *, n_components: int, random_state: int) -> Any:
        self._saw("fit", [u.id for u in train])
        offset = float(np.mean([u.streams["lips"].mean() for u in train]))  # stands in for the eigenlips basis
        X = np.concatenate([self._x(u.streams) for u in train])
        Y = np.concatenate([u.streams["lips"] - offset for u in train])
        coef = np.linalg.lstsq(X, Y, rcond=None)[0]
        return {"coef": coef, "refined": False, "k": n_components, "offset": offset, "ids": [u.id for u in train]}

    def refine(self, model: Any, train: Sequence[dict[str, np.ndarray]], *, mode: str, random_state: int) -> Any:
        ids = [str(s["id"]) for s in train]
        self._saw("refine", ids)
        return {**model, "refined": True, "mcte_ids": ids}

    @staticmethod
    def fitted_ids(model: Any, piece: str = "ml") -> list[str]:
        return list(model[{"mcte": "mcte_ids", "neural": "neural_ids"}.get(piece, "ids")])

    def fit_neural(self, model: Any, train: Sequence[dict[str, np.ndarray]], *, modes: Any, random_state: int) -> Any:
        ids = [str(s["id"]) for s in train]
        self._saw("neural", ids)
        return {**model, "refined": True, "neural_ids": ids}

    @staticmethod
    def _x(s: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([s["mfcc"], s["au"], np.ones((len(s["au"]), 1))], 1)

    def streams(self, model: Any, utt: FakeUtt) -> dict[str, np.ndarray]:
        s = dict(utt.streams)
        s["lips"] = s["lips"] - model["offset"]
        s["id"] = np.array(utt.id)
        return s

    def convert(self, model: Any, streams: dict[str, np.ndarray], mode: str, au_missing: np.ndarray | None) -> Any:
        s = {"mfcc": streams["mfcc"].copy(), "au": streams["au"].copy()}
        if mode == "au":
            s["mfcc"][:] = 0
        if mode == "speech":
            s["au"][:] = 0
        if au_missing is not None:
            s["au"][au_missing] = 0
        return self._x(s) @ model["coef"] * (0.95 if model["refined"] else 1.0)

    def audio(self, utt: FakeUtt) -> np.ndarray:
        return utt.samples

    def mfcc(self, utt: FakeUtt, samples: np.ndarray) -> np.ndarray:
        return utt.streams["mfcc"] + (samples - utt.samples)[: len(utt.streams["mfcc"]), None]

    def training_info(self, model: Any) -> dict[str, Any]:
        return {"refined": model["refined"]}


def _fake_corpus(n: int, seed: int = 0) -> dict[str, FakeUtt]:
    rng = np.random.default_rng(seed)
    out = {}
    for k, s in enumerate(_toy_streams(rng, n, T=80)):
        uid = f"u{k:02d}"
        out[uid] = FakeUtt(uid, s, rng.normal(size=400), np.arange(10) / 25.0, config=_Cfg())
    return out


@dataclass
class LeakyEngine(SpyEngine):
    """A buggy engine that also fits on utterances it was not given (it reaches into the whole corpus)."""

    corpus: dict[str, FakeUtt] = field(default_factory=dict)

    def fit(self, train: Sequence[FakeUtt], *, n_components: int, random_state: int) -> Any:
        return super().fit(list(self.corpus.values()), n_components=n_components, random_state=random_state)


def test_the_fit_record_shows_a_leak_the_engine_made() -> None:
    utts = _fake_corpus(6)
    cfg = EvalSettings(protocols=("open",), holdout=3, mixtures=(2,), robustness=False)
    outcomes = run_folds(utts, cfg, LeakyEngine(corpus=utts), quiet=True)
    for o in outcomes:
        leaked = o.record.leaked(o.fold.test_ids)
        assert set(leaked) == {"eigenlips", "normalisation", "gmm"}
        assert leaked["gmm"] == sorted(o.fold.test_ids)


def test_open_protocol_with_a_spy_engine_tests_everything_once_and_never_leaks(tmp_path: Path) -> None:
    utts = _fake_corpus(9)
    engine = SpyEngine()
    cfg = EvalSettings(holdout=3, mixtures=(2, 4), seed=1, snrs_db=(10.0, 0.0), lost_shares=(0.3,), babble_sources=3)
    outcomes = run_folds(utts, cfg, engine, quiet=True)
    open_ = [o for o in outcomes if o.protocol == "open"]
    assert len(open_) == 3 and [o.protocol for o in outcomes].count("closed") == 1
    assert sorted(i for o in open_ for i in o.fold.test_ids) == sorted(utts)
    for o in open_:
        assert o.record.leaked(o.fold.test_ids) == {}
        fitted = {"eigenlips", "normalisation", "gmm", "mcte", "mean", "ridge", "neural", "babble"}
        assert set(o.record.pieces) >= fitted
        assert set(o.record.pieces["babble"]) <= set(o.fold.train_ids)
    # what the engine really received, call by call (folds run in order: closed, then open 0, 1, 2), is exactly
    # each fold's training set: one ML fit (basis, normalisation, GMM) per number of mixtures, and an MCTE per mode
    for piece, per_fold in (("fit", 2), ("refine", 2 * 3), ("neural", 1)):
        got = [ids for p, ids in engine.calls if p == piece]
        want = [frozenset(o.fold.train_ids) for o in outcomes for _ in range(per_fold)]
        assert got == want
    assert frozenset(utts) == want[0]
    summary = summarise(outcomes, cfg)
    keys = {"protocol", "mode", "criterion", "mse", "nmse", "corr"}
    assert all(keys <= set(e) for e in summary["results"])
    crits = {e["criterion"] for e in summary["results"]}
    assert crits == {"ml", "mcte", "mean", "ridge", "neural"}
    per = {(e["protocol"], e["mode"], e["criterion"], e["mixtures"]) for e in summary["results"]}
    assert ("open", "speech+au", "mcte", 4) in per and ("closed", "au", "ml", 2) in per
    # the spy's MCTE scales by 0.95, the AUs carry information: both must show in the figures
    get = {(e["protocol"], e["mode"], e["criterion"], e["mixtures"]): e["mse"] for e in summary["results"]}
    assert get[("closed", "speech+au", "ml", 2)] < get[("closed", "speech", "ml", 2)]
    # noise only hurts modes that read speech; AU mode is untouched, and face loss hurts speech+au
    rob = {(e["mode"], e["criterion"], e["condition"]): e["mse"] for e in summary["robustness"]}
    assert rob[("au", "ml", "white 0 dB")] == pytest.approx(get[("open", "au", "ml", 2)])
    assert rob[("speech", "ml", "white 0 dB")] > rob[("speech", "ml", "white 10 dB")] > get[("open", "speech", "ml", 2)]
    assert rob[("speech+au", "ml", "face lost 30%")] > get[("open", "speech+au", "ml", 2)]
    assert rob[("speech", "ml", "face lost 30%")] == pytest.approx(get[("open", "speech", "ml", 2)])
    md = render_markdown(summary)
    assert "Table 1" in md and "no test utterance fed any fitted piece" in md
    json.dumps(summary, allow_nan=False)


def test_folds_are_reproducible_for_a_seed() -> None:
    utts = _fake_corpus(6)
    cfg = EvalSettings(holdout=2, mixtures=(2,), seed=3, protocols=("open",), robustness=True, snrs_db=(5.0,))
    a = summarise(run_folds(utts, cfg, SpyEngine(), quiet=True), cfg)
    b = summarise(run_folds(utts, cfg, SpyEngine(), quiet=True), cfg)
    assert a["results"] == b["results"] and a["robustness"] == b["robustness"]


def test_settings_refuse_unknown_choices() -> None:
    with pytest.raises(AvlipsError, match="mode"):
        EvalSettings(modes=("lips",))
    with pytest.raises(AvlipsError, match="mixtures"):
        EvalSettings(mixtures=(0,))
    assert EvalSettings(criteria=("mcte",)).criteria == ("ml", "mcte")


def test_paper_table_gives_the_papers_22_percent() -> None:
    gain = relative_improvement(PAPER_TABLE1[("speech", "ml", "closed")], PAPER_TABLE1[("speech+au", "ml", "closed")])
    assert round(100 * gain) == 22


# ------------------------------------------------------------------------------------------- bad features folders


def _features(uid: str, config: Any, *, n_video: int = 10) -> Any:
    from avlips.corpus import UtteranceFeatures

    rng = np.random.default_rng(abs(hash(uid)) % 2**32)
    return UtteranceFeatures(
        id=uid,
        mfcc=rng.normal(size=(8 * n_video, config.n_mfcc)),
        au=rng.normal(size=(n_video, 4)) * 0.1,
        face_valid=np.ones(n_video, bool),
        mouth=rng.integers(0, 255, size=(n_video, config.mouth_height, config.mouth_width, 3), dtype=np.uint8),
        video_times=np.arange(n_video) / 25.0,
        fps=25.0,
        config=config,
        source=f"/nowhere/{uid}.mpg",
    )


def test_an_empty_features_folder_is_a_clear_error(tmp_path: Path) -> None:
    from avlips.errors import FeatureError
    from avlips.evaluation.run import evaluate

    (tmp_path / "feats").mkdir()
    with pytest.raises(FeatureError, match="no feature files"):
        evaluate(tmp_path / "feats", tmp_path / "report", quiet=True)
    assert not (tmp_path / "report").exists()


def test_mixed_feature_settings_are_a_clear_error(tmp_path: Path) -> None:
    from avlips.cli import main
    from avlips.features.config import FeatureConfig

    _features("a", FeatureConfig()).save(tmp_path / "feats" / "a.npz")
    _features("b", FeatureConfig(n_mels=32)).save(tmp_path / "feats" / "b.npz")
    assert main(["evaluate", str(tmp_path / "feats"), "-o", str(tmp_path / "r"), "--quiet"]) == 1


def test_missing_streams_are_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from avlips.cli import main
    from avlips.corpus import FEATURES_FORMAT, FEATURES_VERSION
    from avlips.features.config import FeatureConfig
    from avlips.fileio import save_npz

    good = _features("a", FeatureConfig())
    good.save(tmp_path / "feats" / "a.npz")
    save_npz(
        tmp_path / "feats" / "b.npz",
        {"mfcc": good.mfcc, "face_valid": good.face_valid, "mouth": good.mouth, "video_times": good.video_times},
        {"format": FEATURES_FORMAT, "version": FEATURES_VERSION, "id": "b", "config": FeatureConfig().to_dict()},
    )
    assert main(["evaluate", str(tmp_path / "feats"), "-o", str(tmp_path / "r"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "b.npz" in err and "au" in err and len(err.strip().splitlines()) == 1


def test_too_few_utterances_for_the_holdout_is_a_clear_error(tmp_path: Path) -> None:
    from avlips.errors import FeatureError
    from avlips.evaluation.run import check_features
    from avlips.features.config import FeatureConfig

    utts = [_features(i, FeatureConfig()) for i in "abc"]
    with pytest.raises(FeatureError, match="too few"):
        check_features(utts, EvalSettings(holdout=3), where="feats")
    check_features(utts, EvalSettings(holdout=3, protocols=("closed",)), where="feats")
    no_face = dataclasses.replace(utts[0], face_valid=np.zeros(10, bool))
    with pytest.raises(FeatureError, match="no frame with a tracked face"):
        check_features([no_face, *utts[1:]], EvalSettings(holdout=1), where="feats")


# ---------------------------------------------------------------------------------- a small real run on GRID s1


@pytest.fixture(scope="session")
def small_grid_features(s1_videos: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Five s1 clips extracted once per session (spread over the corpus)."""
    from avlips.corpus import extract_corpus

    corpus = tmp_path_factory.mktemp("grid5")
    for v in s1_videos[:: max(1, len(s1_videos) // 5)][:5]:
        (corpus / v.name).symlink_to(v)
    out = tmp_path_factory.mktemp("grid5-features")
    summary = extract_corpus(corpus, out, jobs=1, quiet=True)
    assert summary.ok
    return out


@pytest.mark.realdata
@pytest.mark.slow
def test_small_real_run_writes_a_complete_valid_report(small_grid_features: Path, tmp_path: Path) -> None:
    from avlips.cli import main

    report = tmp_path / "report"
    rc = main(
        [
            "evaluate", str(small_grid_features), "-o", str(report), "--holdout", "2", "--mixtures", "2",
            "--max-iter", "5", "--mcte-epochs", "1", "--quiet",
        ]
    )  # fmt: skip
    assert rc == 0
    data = json.loads((report / "report.json").read_text())
    ids = sorted(p.stem for p in small_grid_features.rglob("*.npz"))
    assert data["info"]["n_utterances"] == len(ids) == 5
    assert data["info"]["version"] and data["settings"]["seed"] == 0
    # every protocol x mode x criterion, baselines included, with finite figures
    got = {(e["protocol"], e["mode"], e["criterion"]) for e in data["results"]}
    for protocol in ("closed", "open"):
        assert (protocol, "none", "mean") in got
        for mode in ("speech", "au", "speech+au"):
            assert {(protocol, mode, c) for c in ("ml", "mcte", "ridge")} <= got
    for e in data["results"]:
        assert e["mse"] > 0 and np.isfinite(e["mse"]) and e["nmse"] > 0
    # every utterance tested once in the open protocol; nothing fitted on a fold's test utterances
    open_folds = [f for f in data["folds"] if f["protocol"] == "open"]
    assert len(open_folds) == 3
    tested = sorted(Path(i).name for f in open_folds for i in f["test_ids"])
    assert tested == ids
    for f in open_folds:
        assert f["leaked"] == {}
        for piece in ("eigenlips", "normalisation", "gmm", "mcte", "mean", "ridge", "babble"):
            assert f["fitted_on"][piece] and not set(f["fitted_on"][piece]) & set(f["test_ids"])
    # robustness: every condition, noise only hurts the modes that read speech
    rob = {(e["mode"], e["criterion"], e["condition"]): e["mse"] for e in data["robustness"]}
    clean = {(e["mode"], e["criterion"]): e["mse"] for e in data["results"] if e["protocol"] == "open"}
    for cond in ("white 0 dB", "babble 20 dB", "face lost 60%"):
        assert ("speech+au", "ml", cond) in rob
    assert rob[("au", "ml", "white 0 dB")] == pytest.approx(clean[("au", "ml")])
    assert rob[("speech", "ml", "white 0 dB")] > clean[("speech", "ml")]
    # the avatar outputs against the true video, in every mode, for the neural converter and the GMM
    avatar = {(a["protocol"], a["mode"], a["converter"]): a for a in data["avatar"]}
    for protocol in ("closed", "open"):
        for mode in ("speech", "au", "speech+au"):
            for conv in ("neural", "gmm"):
                a = avatar[(protocol, mode, conv)]
                assert a["n_utterances"] == 5 and -1 <= a["jaw_open_corr"] <= 1 and 0 <= a["rhubarb_agreement"] <= 1
    # the report and the figures
    md = (report / "report.md").read_text()
    assert "Table 1" in md and "AUs + Speech" in md and "+22.2%" in md
    assert "The GMM with its linear experts" in md  # the paper's Table 1 beside it is the plain GMM's
    assert "## Avatar outputs against the true video" in md
    from matplotlib.image import imread

    for name in ("fig6_au_histograms.png", "fig7_trajectories.png", "robustness.png"):
        img = imread(report / name)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    assert not list(report.glob(".*.tmp"))


@pytest.mark.realdata
def test_noisy_mfccs_come_from_the_same_pipeline_as_the_features(small_grid_features: Path) -> None:
    from avlips.corpus import load_features_dir
    from avlips.evaluation.engine import GMMEngine

    utt = load_features_dir(small_grid_features)[0]
    engine = GMMEngine()
    clean = engine.mfcc(utt, engine.audio(utt))
    np.testing.assert_allclose(clean, utt.mfcc, atol=1e-6)


def test_a_missing_other_speaker_is_refused_before_any_fold_runs(tmp_path: Path) -> None:
    from avlips.errors import FeatureError
    from avlips.evaluation.run import evaluate
    from avlips.features.config import FeatureConfig

    for uid in "ab":
        _features(uid, FeatureConfig()).save(tmp_path / "feats" / f"{uid}.npz")
    engine = SpyEngine()
    with pytest.raises(FeatureError, match="--other"):
        evaluate(
            tmp_path / "feats",
            tmp_path / "report",
            settings=EvalSettings(protocols=("closed",)),
            engine=engine,
            other=tmp_path / "nowhere.mpg",
            quiet=True,
        )
    assert engine.calls == [] and not (tmp_path / "report").exists()


def test_the_mean_and_spread_over_seeds_and_the_ratio_to_ridge() -> None:
    from avlips.evaluation.report import summarise_seeds

    utts = _fake_corpus(6)
    summaries = []
    for seed in (0, 1, 2):
        cfg = EvalSettings(protocols=("open",), holdout=3, mixtures=(2,), seed=seed, robustness=False)
        summaries.append(summarise(run_folds(utts, cfg, SpyEngine(), quiet=True), cfg))
    agg = summarise_seeds(summaries, (0, 1, 2))
    assert agg["seeds"] == [0, 1, 2]

    def mse(summary: dict[str, Any], crit: str, mode: str = "speech") -> float:
        e = next(e for e in summary["results"] if (e["criterion"], e["mode"]) == (crit, mode))
        return float(e["mse"])

    e = next(e for e in agg["results"] if (e["criterion"], e["mode"]) == ("mcte", "speech"))
    per_seed = [mse(s, "mcte") for s in summaries]
    assert e["n_seeds"] == 3 and e["mse_seeds"] == per_seed
    assert e["mse_mean"] == pytest.approx(np.mean(per_seed)) and e["mse_std"] == pytest.approx(np.std(per_seed))
    ratios = [mse(s, "mcte") / mse(s, "ridge") for s in summaries]
    assert e["ratio_to_ridge_mean"] == pytest.approx(np.mean(ratios))
    assert len(set(per_seed)) > 1, "each seed draws its own folds"
    text = render_markdown({**summaries[0], "seeds": agg})
    assert "Over 3 seeds (0, 1, 2)" in text and "MSE over ridge's" in text and "| neural open" in text
    # the avatar scores too: each seed's fold means, then their mean and spread over the seeds
    names = ("jaw_open_corr", "mouth_set_corr", "all_names_corr", "rhubarb_agreement")
    for k, summary in enumerate(summaries):
        summary["avatar"] = [{"protocol": "open", "mode": "speech", "converter": "neural",
                              **{n: 0.5 + 0.1 * k + 0.01 * i for i, n in enumerate(names)}}]  # fmt: skip
    summaries[2]["avatar"][0]["rhubarb_agreement"] = None  # a seed without cues: left out, not counted as 0
    (row,) = summarise_seeds(summaries, (0, 1, 2))["avatar"]
    assert (row["mode"], row["converter"], row["n_seeds"]) == ("speech", "neural", 3)
    assert row["jaw_open_corr_seeds"] == pytest.approx([0.5, 0.6, 0.7]) and row["jaw_open_corr_mean"] == pytest.approx(
        0.6
    )
    assert row["jaw_open_corr_std"] == pytest.approx(np.std([0.5, 0.6, 0.7]))
    assert row["rhubarb_agreement_seeds"] == pytest.approx([0.53, 0.63])
    text = render_markdown({**summaries[0], "seeds": summarise_seeds(summaries, (0, 1, 2))})
    assert "| open | speech | neural | 0.600 ± 0.082 |" in text


def _seed_reports(tmp_path: Path, seeds: Sequence[int]) -> list[Path]:
    """Report folders of the spy engine's open protocol, one per seed, as ``evaluate --seed S`` writes them."""
    from avlips.fileio import write_json

    utts = _fake_corpus(6)
    folders = []
    for seed in seeds:
        cfg = EvalSettings(protocols=("open",), holdout=3, mixtures=(2,), seed=seed, robustness=False)
        summary = summarise(run_folds(utts, cfg, SpyEngine(), quiet=True), cfg)
        summary["info"] = {"engine": "spy", "n_utterances": 6, "feature_config": {}, "seconds": 1.0 + seed}
        write_json(tmp_path / f"s{seed}" / "report.json", summary)
        folders.append(tmp_path / f"s{seed}")
    return folders


def test_seed_reports_run_apart_merge_into_the_report_over_seeds(tmp_path: Path) -> None:
    import json

    from avlips.cli import main
    from avlips.evaluation.merge import merge_reports
    from avlips.evaluation.report import summarise_seeds

    folders = _seed_reports(tmp_path, (0, 1, 2))
    merged = merge_reports(folders, tmp_path / "all")
    reports = [json.loads((f / "report.json").read_text()) for f in folders]
    assert reports[0]["format"] == "avlips-evaluation" and reports[0]["version"] == 1
    assert merged["format"] == "avlips-evaluation" and merged["version"] == 1
    assert merged["seeds"] == json.loads(json.dumps(summarise_seeds(reports, (0, 1, 2))))  # as --seeds makes it
    assert merged["results"] == reports[0]["results"] and merged["info"]["seconds_per_seed"] == [1.0, 2.0, 3.0]
    assert json.loads((tmp_path / "all" / "report.json").read_text())["seeds"]["seeds"] == [0, 1, 2]
    text = (tmp_path / "all" / "report.md").read_text()
    assert "Over 3 seeds (0, 1, 2)" in text and "Merged from 3 seed reports" in text
    assert main(["evaluate", "--merge", *map(str, folders[:2]), "-o", str(tmp_path / "two"), "-q"]) == 0
    assert "Over 2 seeds (0, 1)" in (tmp_path / "two" / "report.md").read_text()


def test_merging_refuses_what_is_not_one_evaluation_seed_by_seed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from avlips.cli import main
    from avlips.errors import AvlipsError
    from avlips.evaluation.merge import merge_reports

    a, b = _seed_reports(tmp_path, (0, 1))
    other = tmp_path / "other"
    doc = json.loads((b / "report.json").read_text())
    for bad, message in (
        ({**doc, "settings": {**doc["settings"], "holdout": 4}}, r"another evaluation than .*settings\.holdout"),
        ({**doc, "info": {**doc["info"], "n_utterances": 7}}, r"info\.n_utterances"),
        (
            {**doc, "settings": {**doc["settings"], "holdout": 4, "mixtures": [8]}},
            r"settings\.holdout: 4 against 3; settings\.mixtures: \[8\] against \[2\]",
        ),
        ({**doc, "settings": {**doc["settings"], "seed": 0}}, "seed 0 again"),
        ({"results": []}, "not an `avlips evaluate` report"),
        ({**doc, "format": "avlips-score"}, "'avlips-score' file, not an `avlips evaluate` report"),
        ({**doc, "version": 2}, "report format version 2; this avlips reads version 1"),
        ({**doc, "version": True}, "report format version True"),
        ({**doc, "settings": {**doc["settings"], "seed": True}}, "not an `avlips evaluate` report"),
        ({**doc, "results": [{**doc["results"][0], "mse": float("inf")}]}, "a malformed result"),
        (
            {**doc, "results": [{**doc["results"][0], "mse": None}, *doc["results"][1:]]},
            "has a figure in one report and none in the other",
        ),
        ({**doc, "results": [doc["results"][0], *doc["results"]]}, "twice"),
    ):
        other.mkdir(exist_ok=True)
        (other / "report.json").write_text(json.dumps(bad))
        with pytest.raises(AvlipsError, match=message):
            merge_reports([a, other], tmp_path / "out")
    (other / "report.json").write_text("{not json")
    for folders, message in (
        ([a, other], "not a readable report.json"),
        ([a, tmp_path / "nowhere"], "no report here"),
        ([a], "two seeds or more"),
    ):
        with pytest.raises(AvlipsError, match=message):
            merge_reports(folders, tmp_path / "out")
    with pytest.raises(AvlipsError, match="report"):  # the merged report would overwrite a seed's
        merge_reports([a, b], a)
    assert not (tmp_path / "out").exists()
    assert json.loads((a / "report.json").read_text())["settings"]["seed"] == 0  # untouched
    assert main(["evaluate", "-o", str(tmp_path / "out")]) == 1
    assert "needs FEATURES_DIR" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path), "--merge", str(a), str(b), "-o", str(tmp_path / "out")]) == 1
    assert "leave out" in capsys.readouterr().err
    # the options of an evaluation would be ignored by a merge: refused, named
    assert (
        main(["evaluate", "--merge", str(a), str(b), "--protocol", "open", "--jobs", "2", "-o", str(tmp_path / "out")])
        == 1
    )
    assert "leave out --protocol, --jobs" in capsys.readouterr().err
    # named at its default value too (argparse alone cannot tell it from left out)
    for named in (["--seed", "0"], ["--seed=0"], ["-j1"], ["--mixtures", "32"]):
        assert main(["evaluate", "--merge", str(a), str(b), *named, "-o", str(tmp_path / "out")]) == 1
        flag = "--jobs" if named == ["-j1"] else named[0].split("=")[0]
        assert f"leave out {flag}" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
