from __future__ import annotations

from functools import cache
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d
from threadpoolctl import threadpool_limits

from avlips.errors import InputShapeError, ModelFormatError
from avlips.model.convert import Converter, apply_gv, global_variance, stream_frames
from avlips.model.gmm import JointGMM
from avlips.model.mlpg import edge_mask
from avlips.streams import STATIC_DELTA, STATIC_DELTA_DELTA2, JointLayout, StreamSpec, apply_windows, window_matrix

# A small layout with the paper's structure: two input streams with delta + delta-delta, lips with delta.
LAYOUT = JointLayout(
    (
        StreamSpec("mfcc", 3, STATIC_DELTA_DELTA2),
        StreamSpec("au", 2, STATIC_DELTA_DELTA2),
        StreamSpec("lips", 2, STATIC_DELTA),
    )
)


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread():
    # Small matrices on a shared machine: threaded BLAS only spins (10x slower here under load).
    with threadpool_limits(1):
        yield


def synthetic_corpus(n_utt: int, T: int, seed: int) -> list[dict[str, np.ndarray]]:
    """Paired sequences: smooth latents s1 (seen by "mfcc") and s2 (seen by "au"); lips a nonlinear f(s1, s2)."""
    rng = np.random.default_rng(seed)
    utts = []
    for _ in range(n_utt):
        s = gaussian_filter1d(rng.standard_normal((T, 2)), sigma=6.0, axis=0) * 6.0
        s1, s2 = s[:, 0], s[:, 1]
        mfcc = np.column_stack([s1, np.sin(2.0 * s1), s1**2 - 1.0]) + 0.05 * rng.standard_normal((T, 3))
        au = np.column_stack([s2, np.tanh(2.0 * s2)]) + 0.05 * rng.standard_normal((T, 2))
        lips = np.column_stack([np.tanh(2.0 * s1) + 0.8 * s2, np.sin(2.0 * s2) + 0.5 * s1**2])
        utts.append({"mfcc": mfcc, "au": au, "lips": lips})
    return utts


def joint_frames(utts: list[dict[str, np.ndarray]]) -> np.ndarray:
    return np.concatenate(
        [LAYOUT.stack({s.name: apply_windows(u[s.name], s.windows) for s in LAYOUT.streams}) for u in utts]
    )


@cache
def train_set() -> list[dict[str, np.ndarray]]:
    return synthetic_corpus(24, 200, seed=0)


@cache
def fitted(M: int, covariance_type: str = "diag") -> JointGMM:
    gmm = JointGMM(M, layout=LAYOUT, covariance_type=covariance_type, max_iter=60, random_state=0)
    return gmm.fit(joint_frames(train_set()))


def mse(conv: Converter, utts: list[dict[str, np.ndarray]]) -> float:
    return float(np.mean([np.mean((conv.convert(u) - u["lips"]) ** 2) for u in utts]))


def test_error_falls_as_components_grow() -> None:
    errors = [mse(Converter(fitted(M), mode="speech+au"), train_set()) for M in (1, 4, 16)]
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.5 * errors[0]


def test_speech_plus_au_beats_either_alone() -> None:
    test = synthetic_corpus(6, 200, seed=1)
    gmm = fitted(16)
    both, speech, au = (mse(Converter(gmm, mode=m), test) for m in ("speech+au", "speech", "au"))
    assert both < 0.8 * speech
    assert both < 0.8 * au


def test_full_covariance_uses_the_conditional_mean() -> None:
    # With few components the linear regression inside each component (Eq. 8) is what tracks the nonlinear map.
    utts = train_set()[:8]
    diag = mse(Converter(fitted(4, "diag"), mode="speech+au"), utts)
    full = mse(Converter(fitted(4, "full"), mode="speech+au"), utts)
    assert full < 0.7 * diag


def test_map_sequence_is_the_argmax_of_the_posteriors() -> None:
    gmm = fitted(8)
    u = train_set()[0]
    conv = Converter(gmm, mode="speech")
    post = conv.posteriors(u)
    np.testing.assert_allclose(post.sum(axis=1), 1.0)
    m = conv.mixture_sequence(u)
    np.testing.assert_array_equal(m, gmm.predict(apply_windows(u["mfcc"], STATIC_DELTA_DELTA2), ("mfcc",)))
    # the statics-only and the with-dynamics forms of the input are the same input
    with_dyn = {"mfcc": apply_windows(u["mfcc"], STATIC_DELTA_DELTA2)}
    np.testing.assert_array_equal(conv.convert(u), conv.convert(with_dyn))


def _soft_objective_gradient(y: np.ndarray, post: np.ndarray, E: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Gradient of sum_t sum_m gamma_tm log N(W y; E_tm, D_m) w.r.t. y (full D_m, per frame), dense."""
    T, Dy = y.shape
    n = len(STATIC_DELTA)
    W1 = window_matrix(T, STATIC_DELTA).toarray()
    Y = np.stack([(W1 @ y[:, d]).reshape(T, n) for d in range(Dy)], axis=2).reshape(T, n * Dy)  # window-major
    used = np.repeat(edge_mask(T, STATIC_DELTA), Dy, axis=1)
    grad_Y = np.zeros_like(Y)
    for t in range(T):
        for m in range(post.shape[1]):
            keep = used[t]
            P = np.zeros((n * Dy, n * Dy))
            P[np.ix_(keep, keep)] = np.linalg.inv(D[m][np.ix_(keep, keep)])
            grad_Y[t] += post[t, m] * P @ (E[t, m] - Y[t])
    # back through Y = W y
    g = grad_Y.reshape(T, n, Dy)
    return np.stack([W1.T @ g[:, :, d].reshape(-1) for d in range(Dy)], axis=1)


@pytest.mark.parametrize("covariance_type", ["diag", "full"])
def test_soft_generation_maximises_the_posterior_weighted_likelihood(covariance_type: str) -> None:
    gmm = fitted(4, covariance_type)
    u = {k: v[:40] for k, v in train_set()[3].items()}
    conv = Converter(gmm, mode="speech+au", sequence="soft")
    y = conv.convert(u)
    post = conv.posteriors(u)
    X = np.concatenate([apply_windows(u[s], LAYOUT.spec(s).windows) for s in ("mfcc", "au")], axis=1)
    E, D = gmm.conditional(X, ("mfcc", "au"))
    if covariance_type == "diag":
        D = np.einsum("mi,ij->mij", D, np.eye(D.shape[1]))
    grad = _soft_objective_gradient(y, post, E, D)
    assert np.abs(grad).max() < 1e-6 * max(1.0, float(np.abs(_soft_objective_gradient(y + 0.1, post, E, D)).max()))
    # and it differs from MAP generation (the posteriors are not all hard)
    assert not np.allclose(y, Converter(gmm, mode="speech+au").convert(u), atol=1e-6)


def test_missing_aus_fall_back_to_speech_posteriors() -> None:
    gmm = fitted(8)
    u = dict(train_set()[1])
    T = u["mfcc"].shape[0]
    both = Converter(gmm, mode="speech+au")
    speech = Converter(gmm, mode="speech")
    all_missing = np.ones(T, dtype=bool)
    u_nan = dict(u, au=np.full_like(u["au"], np.nan))
    np.testing.assert_allclose(both.convert(u_nan, au_missing=all_missing), speech.convert(u), rtol=1e-10)
    mask = np.zeros(T, dtype=bool)
    mask[50:90] = True
    u_part = dict(u, au=np.where(mask[:, None], np.nan, u["au"]))
    post = both.posteriors(u_part, au_missing=mask)
    np.testing.assert_allclose(post[mask], speech.posteriors(u)[mask], rtol=1e-10)
    filled = dict(u, au=np.where(mask[:, None], 0.0, u["au"]))  # what the lost frames are replaced by
    np.testing.assert_allclose(post[~mask], both.posteriors(filled)[~mask], rtol=1e-10)
    au_dyn = stream_frames(LAYOUT, "au", u["au"])
    assert not np.allclose(post[mask], both.posteriors(dict(u, au=au_dyn))[mask])
    y = both.convert(u_part, au_missing=mask)
    assert y.shape == (T, 2) and np.all(np.isfinite(y))
    # AU mode without speech: the lost frames have only the mixture weights
    au_only = Converter(gmm, mode="au")
    post_au = au_only.posteriors({"au": u_part["au"]}, au_missing=mask)
    np.testing.assert_allclose(post_au[mask], np.broadcast_to(gmm.weights_, (int(mask.sum()), 8)))
    # ... and with speech given, speech
    post_au_sp = au_only.posteriors({"au": u_part["au"], "mfcc": u["mfcc"]}, au_missing=mask)
    np.testing.assert_allclose(post_au_sp[mask], speech.posteriors(u)[mask], rtol=1e-10)


def test_missing_aus_with_full_covariance_condition_on_speech() -> None:
    gmm = fitted(4, "full")
    u = train_set()[2]
    T = u["mfcc"].shape[0]
    got = Converter(gmm, mode="speech+au").convert(dict(u, au=np.full_like(u["au"], np.nan)), np.ones(T, bool))
    np.testing.assert_allclose(got, Converter(gmm, mode="speech").convert(u), rtol=1e-8, atol=1e-10)


def test_global_variance_post_filter() -> None:
    utts = train_set()
    gv = global_variance([u["lips"] for u in utts])
    np.testing.assert_allclose(gv, np.mean([u["lips"].var(axis=0) for u in utts], axis=0))
    gmm = fitted(8)
    plain = Converter(gmm, mode="speech+au").convert(utts[0])
    y = Converter(gmm, mode="speech+au", gv=gv).convert(utts[0])
    np.testing.assert_allclose(y.var(axis=0), gv, rtol=1e-10)
    np.testing.assert_allclose(y.mean(axis=0), plain.mean(axis=0), atol=1e-10)
    # MLPG smooths: converted trajectories are less variable than the truth, which GV restores
    assert np.all(plain.var(axis=0) < y.var(axis=0))
    # gv=True reads the model's stored GV (a LipsModel-like holder)
    holder = SimpleNamespace(gmm=gmm, stream_weights={}, gv=gv)
    np.testing.assert_allclose(Converter(holder, mode="speech+au", gv=True).convert(utts[0]), y)
    with pytest.raises(ModelFormatError, match="global variance"):
        Converter(gmm, gv=True)
    flat = apply_gv(np.column_stack([np.ones(10), np.arange(10.0)]), np.array([4.0, 4.0]))
    np.testing.assert_allclose(flat[:, 0], 1.0)  # a constant dimension stays constant
    np.testing.assert_allclose(flat[:, 1].var(), 4.0)


def test_gv_choices_by_name_for_the_gmm() -> None:
    from avlips.model.gv import gv_mlpg, gv_statistics
    from avlips.model.mlpg import mlpg

    utts = train_set()
    mean, var = gv_statistics([u["lips"] for u in utts])
    gmm = fitted(8)
    holder = SimpleNamespace(gmm=gmm, stream_weights={}, gv=mean, gv_variance=var)
    u = utts[0]
    post = Converter(holder, mode="speech+au", gv="postfilter").convert(u)
    np.testing.assert_allclose(post, Converter(holder, mode="speech+au", gv=True).convert(u))
    ours = Converter(holder, mode="speech+au", gv="mlpg").convert(u)
    # the same MAP sequence and tables as plain MLPG, generated by GV-based MLPG
    conv = Converter(holder, mode="speech+au")
    frames, mask, _ = conv._inputs(u, None)
    m = np.argmax(conv._posteriors(frames, mask), axis=1)
    E, D = conv._conditional(frames, mask)
    np.testing.assert_allclose(ours, gv_mlpg(E[m], D[m], conv.windows, mean, var))
    assert not np.allclose(ours, mlpg(E[m], D[m], conv.windows))
    np.testing.assert_array_equal(Converter(holder, mode="speech+au", gv="off").convert(u), conv.convert(u))
    with pytest.raises(ModelFormatError, match="retrain"):  # a model file from before the GV's variance was kept
        Converter(SimpleNamespace(gmm=gmm, stream_weights={}, gv=mean), mode="speech+au", gv="mlpg")
    with pytest.raises(InputShapeError, match="unknown GV choice"):
        Converter(holder, mode="speech+au", gv="more")
    with pytest.raises(InputShapeError, match="diagonal"):
        Converter(SimpleNamespace(gmm=fitted(4, "full"), stream_weights={}, gv=mean, gv_variance=var), gv="mlpg")


def test_stream_weights_reach_the_posteriors() -> None:
    gmm = fitted(8)
    u = train_set()[0]
    au_only = Converter(gmm, mode="speech+au", stream_weights={"mfcc": 0.0, "au": 1.0}).posteriors(u)
    np.testing.assert_allclose(au_only, Converter(gmm, mode="au").posteriors(u), rtol=1e-8, atol=1e-12)


def test_bad_use_raises() -> None:
    gmm = fitted(4)
    u = train_set()[0]
    with pytest.raises(InputShapeError, match="unknown mode"):
        Converter(gmm, mode="video")
    with pytest.raises(InputShapeError, match="unknown sequence"):
        Converter(gmm, sequence="viterbi")
    with pytest.raises(ModelFormatError, match="JointGMM"):
        Converter(object())
    with pytest.raises(ModelFormatError, match="not fitted"):
        Converter(JointGMM(2, layout=LAYOUT))
    conv = Converter(gmm, mode="speech+au")
    with pytest.raises(InputShapeError, match="needs the input stream"):
        conv.convert({"mfcc": u["mfcc"]})
    with pytest.raises(InputShapeError, match="different lengths"):
        conv.convert({"mfcc": u["mfcc"], "au": u["au"][:-1]})
    with pytest.raises(InputShapeError, match="statics or"):
        conv.convert({"mfcc": u["mfcc"][:, :2], "au": u["au"]})
    with pytest.raises(InputShapeError, match="NaN"):
        conv.convert({"mfcc": u["mfcc"], "au": np.full_like(u["au"], np.nan)})
    with pytest.raises(InputShapeError, match="empty"):
        conv.convert({"mfcc": u["mfcc"][:0], "au": u["au"][:0]})
    with pytest.raises(InputShapeError, match="au_missing"):
        conv.convert(u, au_missing=np.zeros(3, bool))
    with pytest.raises(InputShapeError, match="global variance"):
        Converter(gmm, gv=np.ones(5))


def test_short_utterances_convert() -> None:
    gmm = fitted(4)
    for T in (1, 2, 3):
        u = {k: v[:T] for k, v in train_set()[0].items()}
        for seq in ("map", "soft"):
            y = Converter(gmm, mode="speech+au", sequence=seq, gv=np.ones(2)).convert(u)
            assert y.shape == (T, 2) and np.all(np.isfinite(y))


def test_batched_mixture_sequences_equal_one_at_a_time() -> None:
    gmm = fitted(8)
    conv = Converter(gmm, mode="speech+au")
    utts = train_set()[:4]
    masks = [None, np.arange(200) < 30, None, np.arange(200) % 5 == 0]
    batched = conv.mixture_sequences([(u, m) for u, m in zip(utts, masks, strict=True)])
    for u, m, seq in zip(utts, masks, batched, strict=True):
        np.testing.assert_array_equal(seq, conv.mixture_sequence(u, au_missing=m))
    assert conv.mixture_sequences([]) == []
