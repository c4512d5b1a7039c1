"""The evaluation's speed-ups compute the same numbers, to the bit, as the plain code they replaced.

Each test holds a fast path (fewer copies, no recomputation) against a straightforward reference written here: the
windows without a product for 1.0, MCTE's in-place gradients, the eigenlips projection of integer crops, PCA and
ridge on their own temporaries, the k-means start's per-chunk responsibilities, and the engine handing out the
streams that training has just aligned.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from sklearn.decomposition import PCA
from sklearn.linear_model import Ridge

from avlips.corpus import UtteranceFeatures
from avlips.evaluation.baselines import RidgeBaseline
from avlips.evaluation.engine import GMMEngine
from avlips.features.config import FeatureConfig
from avlips.features.eigenlips import Eigenlips
from avlips.model.gmm import JointGMM
from avlips.model.inputs import utterance_streams
from avlips.model.mcte import _frame_gradients, _used
from avlips.model.mlpg import mlpg_precision
from avlips.streams import (
    STATIC_DELTA,
    STATIC_DELTA_DELTA2,
    JointLayout,
    StreamSpec,
    apply_checked_windows,
    apply_windows,
    check_windows,
)
from avlips.training import TrainSettings


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal values, dtype, shape and signs of zero."""
    return (
        a.dtype == b.dtype
        and a.shape == b.shape
        and np.array_equal(a, b)
        and np.array_equal(np.signbit(a), np.signbit(b))
    )


def _windows_reference(x: np.ndarray, windows: tuple) -> np.ndarray:
    """The plain loop: zeros, then ``c * x[t + shift]`` added per non-zero coefficient, in order."""
    T, D = x.shape
    out = np.zeros((T, D * len(windows)))
    for i, (left, _right, coef) in enumerate(windows):
        block = out[:, i * D : (i + 1) * D]
        for k, c in enumerate(coef):
            shift = k - left
            if c == 0.0 or abs(shift) >= T:
                continue
            if shift >= 0:
                block[: T - shift] += c * x[shift:]
            else:
                block[-shift:] += c * x[: T + shift]
    return out


WIDE = ((0, 0, np.array([1.0])), (2, 3, np.array([0.25, 1.0, 0.0, -2.0, 1.0, 0.5])))


@pytest.mark.parametrize("windows", [STATIC_DELTA, STATIC_DELTA_DELTA2, WIDE])
@pytest.mark.parametrize("T", [1, 2, 3, 4, 7, 40])
def test_windows_match_the_plain_loop_to_the_bit(windows: tuple, T: int) -> None:
    rng = np.random.default_rng(T)
    x = rng.standard_normal((T, 5))
    x[rng.random(x.shape) < 0.2] = 0.0
    x[rng.random(x.shape) < 0.2] = -0.0
    wins = check_windows(windows)
    ref = _windows_reference(x, wins)
    assert _same(apply_windows(x, windows), ref)
    assert _same(apply_checked_windows(x, wins), ref)


@pytest.mark.parametrize("windows", [STATIC_DELTA, STATIC_DELTA_DELTA2])
@pytest.mark.parametrize("T", [1, 2, 5, 60])
def test_mcte_frame_gradients_match_eq14_15_to_the_bit(windows: tuple, T: int) -> None:
    rng = np.random.default_rng(T)
    wins = check_windows(windows)
    Dy = 3
    E = rng.standard_normal((T, len(wins) * Dy))
    P = np.exp(rng.standard_normal((T, len(wins) * Dy)))
    y_hat, factor = mlpg_precision(E, P, wins)
    r = rng.standard_normal((T, Dy))
    used = _used(T, wins, Dy)
    # the reference: W lambda and W y_hat from one windowed array, then Eq. 14-15 with temporaries
    lam = factor.solve(-2.0 * r)
    both = apply_windows(np.hstack([lam, y_hat]), wins).reshape(T, len(wins), 2, Dy)
    g_E = P * (both[:, :, 0, :].reshape(T, -1) * used)
    g_theta = g_E * (E - both[:, :, 1, :].reshape(T, -1))
    fast_E, fast_theta = _frame_gradients(r, factor, E, P, y_hat, used, wins)
    assert _same(fast_E, g_E) and _same(fast_theta, g_theta)


def _crops(rng: np.random.Generator, n: int) -> np.ndarray:
    opening = np.sin(np.linspace(0, 9, n))[:, None, None, None]
    base = rng.uniform(60, 160, size=(1, 6, 8, 3))
    return np.clip(base + 50 * opening * rng.normal(size=(1, 6, 8, 3)) + rng.normal(0, 8, (n, 6, 8, 3)), 0, 255)


def test_eigenlips_fit_and_projection_match_the_float_copies_to_the_bit() -> None:
    rng = np.random.default_rng(0)
    crops = _crops(rng, 300).astype(np.uint8)
    basis = Eigenlips(5, random_state=0).fit(crops)
    # the reference fit: PCA on a float32 copy that it copies again, QR in float64
    pca = PCA(n_components=5, svd_solver="randomized", random_state=0).fit(crops.reshape(300, -1).astype(np.float32))
    q, r = np.linalg.qr(np.asarray(pca.components_, dtype=np.float64).T)
    assert np.array_equal(basis.components_, (q * np.sign(np.diag(r))).T)
    assert np.array_equal(basis.mean_, np.asarray(pca.mean_, dtype=np.float64))
    assert np.array_equal(basis.explained_variance_ratio_, np.asarray(pca.explained_variance_ratio_, np.float64))
    # integer crops are projected without a float64 copy; the numbers are those of the copy
    rows = crops[:40].reshape(40, -1)
    assert _same(basis.transform(crops[:40]), (rows.astype(np.float64) - basis.mean_) @ basis.components_.T)
    # the basis of the model file projects exactly as the fitted one (the evaluation reuses training's streams)
    loaded = Eigenlips.from_arrays(basis.to_arrays())
    assert _same(loaded.transform(crops), basis.transform(crops))
    # float crops: the caller's array is left alone by the in-place PCA, and NaN is still refused
    floats = crops.astype(np.float32)
    kept = floats.copy()
    Eigenlips(5, random_state=0).fit(floats)
    assert np.array_equal(floats, kept)
    floats[3, 0, 0, 0] = np.nan
    with pytest.raises(Exception, match="NaN"):
        Eigenlips(5, random_state=0).fit(floats)
    with pytest.raises(Exception, match="NaN"):
        basis.transform(floats)


def test_kmeans_start_from_labels_matches_the_dense_responsibilities() -> None:
    rng = np.random.default_rng(1)
    layout = JointLayout((StreamSpec("mfcc", 3, STATIC_DELTA), StreamSpec("lips", 2, STATIC_DELTA)))
    X = rng.standard_normal((1000, layout.dim)) * rng.uniform(0.5, 3, layout.dim) + rng.standard_normal(layout.dim)
    gmm = JointGMM(4, layout=layout, max_iter=2, random_state=0, chunk_size=96, n_jobs=1).fit(X)
    labels = rng.integers(0, 4, len(X))
    fast, ref = copy.deepcopy(gmm), copy.deepcopy(gmm)
    fast._m_step_from_labels(X, labels)
    resp = np.zeros((len(X), 4))
    resp[np.arange(len(X)), labels] = 1.0
    stats = ref._new_stats()
    for start in range(0, len(X), ref.chunk_size):
        ref._accumulate(stats, X[start : start + ref.chunk_size] - ref._center, resp[start : start + ref.chunk_size])
    ref._m_step(stats, len(X))
    for name in ("weights_", "means_", "covariances_"):
        assert _same(getattr(fast, name), getattr(ref, name))


def test_ridge_on_the_kept_rows_only_matches_the_full_regressors() -> None:
    rng = np.random.default_rng(2)
    train = [
        {"mfcc": rng.standard_normal((T, 13)), "au": rng.standard_normal((T, 4)), "lips": rng.standard_normal((T, 6))}
        for T in (37, 80, 5, 61)
    ]
    before = copy.deepcopy(train)
    fast = RidgeBaseline(("speech", "au", "speech+au"), context=8, stride=4, max_frames=101).fit(train)
    for u, v in zip(train, before, strict=True):
        assert all(np.array_equal(u[k], v[k]) for k in u)
    y = np.concatenate([u["lips"] for u in train])
    keep = np.linspace(0, len(y) - 1, 101).astype(int)
    for mode in fast.modes:
        X = np.concatenate([fast._regressors(u, mode) for u in train])
        ref = Ridge(alpha=fast.alpha).fit(X[keep], y[keep])
        assert _same(fast.models_[mode].coef_, ref.coef_) and _same(fast.models_[mode].intercept_, ref.intercept_)


SMALL = FeatureConfig(mouth_height=12, mouth_width=16, n_lips_components=4)


def _utterance(rng: np.random.Generator, uid: str) -> UtteranceFeatures:
    tv = 40
    times = np.arange(tv) / 25.0
    opening = np.sin(np.linspace(0, rng.uniform(6, 12), tv)) + rng.normal(scale=0.1, size=tv)
    au = np.stack([opening * 0.3, opening, -0.2 * opening, rng.normal(scale=0.05, size=tv)], axis=1)
    pattern = rng.normal(size=(12, 16, 3)) * 40
    mouth = np.clip(100 + opening[:, None, None, None] * pattern[None], 0, 255).astype(np.uint8)
    ta = int(round(times[-1] * SMALL.frame_rate)) + 4
    open_a = np.interp(np.arange(ta) / SMALL.frame_rate, times, opening)
    mfcc = np.outer(open_a, rng.normal(size=SMALL.n_mfcc)) + rng.normal(scale=0.3, size=(ta, SMALL.n_mfcc))
    valid = np.ones(tv, dtype=bool)
    valid[10:12] = False
    return UtteranceFeatures(
        id=uid, mfcc=mfcc, au=au, face_valid=valid, mouth=mouth, video_times=times, fps=25.0, config=SMALL, source=""
    )


def test_the_engine_hands_out_the_streams_training_aligned_once() -> None:
    rng = np.random.default_rng(3)
    utts = [_utterance(rng, f"u{i}") for i in range(4)]
    engine = GMMEngine(TrainSettings(max_iter=3, eigenlips_max_samples=200))
    model = engine.fit(utts, n_components=2, random_state=0)
    other = engine.fit(utts[:3], n_components=2, random_state=0)
    earlier = engine.streams(model, utts[0])  # not the last fit's model: aligned afresh
    assert engine._aligned is not None and len(engine._aligned[1]) == 3
    assert _same(earlier["lips"], np.asarray(utterance_streams(utts[0], model)["lips"], dtype=np.float64))
    cached = [engine.streams(other, u) for u in utts[:3]]
    assert engine._aligned is None  # all handed out: nothing held
    for u, s in zip(utts, cached, strict=False):
        fresh = utterance_streams(u, other)
        again = engine.streams(other, u)  # aligned afresh now
        assert set(s) == set(again) == {*fresh, "au_valid", "times", "first_frame", "id"}
        for k in s:
            assert np.array_equal(s[k], again[k]) and s[k].dtype == again[k].dtype, k
        assert all(_same(np.asarray(fresh[k], dtype=np.float64), s[k]) for k in fresh)
