from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d
from threadpoolctl import threadpool_limits

from avlips.errors import InputShapeError, TrainingError
from avlips.model.convert import Converter
from avlips.model.gmm import JointGMM
from avlips.model.mcte import mixture_gradients, train_mcte, trajectory_loss
from avlips.streams import STATIC_DELTA, STATIC_DELTA_DELTA2, JointLayout, StreamSpec, apply_windows

LAYOUT = JointLayout((StreamSpec("mfcc", 3, STATIC_DELTA_DELTA2), StreamSpec("lips", 2, STATIC_DELTA)))


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread():
    # Small matrices on a shared machine: threaded BLAS only spins.
    with threadpool_limits(1):
        yield


def corpus(n_utt: int, T: int, seed: int) -> list[dict[str, np.ndarray]]:
    """Smooth latent s; the input sees it through a nonlinearity, the lips are another nonlinear function of it."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_utt):
        s = gaussian_filter1d(rng.standard_normal(T), sigma=5.0) * 6.0
        mfcc = np.column_stack([s, np.sin(2.0 * s), s**2 - 1.0]) + 0.05 * rng.standard_normal((T, 3))
        lips = np.column_stack([np.tanh(2.0 * s), np.sin(3.0 * s) + 0.5 * s**2])
        out.append({"mfcc": mfcc, "lips": lips})
    return out


@cache
def train_set() -> list[dict[str, np.ndarray]]:
    return corpus(12, 150, seed=0)


@cache
def ml_gmm() -> JointGMM:
    X = np.concatenate(
        [LAYOUT.stack({s.name: apply_windows(u[s.name], s.windows) for s in LAYOUT.streams}) for u in train_set()]
    )
    return JointGMM(6, layout=LAYOUT, max_iter=40, random_state=0).fit(X)


def _central_differences(f, x: np.ndarray, h: float) -> np.ndarray:
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += h
        xm[idx] -= h
        g[idx] = (f(xp) - f(xm)) / (2 * h)
    return g


@pytest.mark.parametrize("windows", [STATIC_DELTA, STATIC_DELTA_DELTA2], ids=["static+delta", "static+delta+delta2"])
def test_analytic_gradients_match_finite_differences(windows) -> None:
    rng = np.random.default_rng(5)
    M, Dy, T = 4, 2, 25
    width = Dy * len(windows)
    mu = rng.standard_normal((M, width))
    theta = rng.uniform(-1.0, 1.5, (M, width))
    seq = rng.integers(0, M - 1, T)  # the last mixture is unused: its gradient must be zero
    seq[:3] = 0  # the edge frames' dynamics are ignored by MLPG, but their statics count
    y = rng.standard_normal((T, Dy))
    loss, g_mu, g_theta = mixture_gradients(mu, theta, seq, y, windows)
    assert loss == pytest.approx(trajectory_loss(mu, theta, seq, y, windows))
    fd_mu = _central_differences(lambda m: trajectory_loss(m, theta, seq, y, windows), mu, 1e-5)
    fd_theta = _central_differences(lambda t: trajectory_loss(mu, t, seq, y, windows), theta, 1e-5)
    np.testing.assert_allclose(g_mu, fd_mu, rtol=1e-5, atol=1e-7 * max(1.0, np.abs(fd_mu).max()))
    np.testing.assert_allclose(g_theta, fd_theta, rtol=1e-5, atol=1e-7 * max(1.0, np.abs(fd_theta).max()))
    assert np.all(g_mu[M - 1] == 0) and np.all(g_theta[M - 1] == 0)
    assert np.abs(g_mu).max() > 0 and np.abs(g_theta).max() > 0


def test_gradient_functions_reject_bad_arrays() -> None:
    rng = np.random.default_rng(8)
    M, Dy, T = 3, 2, 10
    mu = rng.standard_normal((M, 2 * Dy))
    theta = np.zeros((M, 2 * Dy))
    seq = rng.integers(0, M, T)
    y = rng.standard_normal((T, Dy))
    for fn in (trajectory_loss, mixture_gradients):
        for bad_seq in (np.r_[seq[:-1], -1], np.r_[seq[:-1], M], seq[:-1], seq.astype(float)):
            with pytest.raises(InputShapeError, match="mixture sequence"):
                fn(mu, theta, bad_seq, y, STATIC_DELTA)
        with pytest.raises(InputShapeError, match="log-precisions"):
            fn(mu, theta[:, :-1], seq, y, STATIC_DELTA)
        with pytest.raises(InputShapeError, match="log-precisions"):
            fn(mu, theta, seq, y, STATIC_DELTA_DELTA2)
        with pytest.raises(InputShapeError, match="NaN"):
            fn(mu, np.full_like(theta, np.nan), seq, y, STATIC_DELTA)


def _trajectory_mse(gmm: JointGMM, utts: list[dict[str, np.ndarray]]) -> float:
    conv = Converter(gmm, mode="speech")
    return float(np.mean([np.sum((conv.convert(u) - u["lips"]) ** 2) for u in utts]))


def test_mcte_lowers_the_training_trajectory_error_below_ml() -> None:
    gmm = ml_gmm()
    before = gmm.means_.copy(), gmm.covariances_.copy()
    seen: list[tuple[int, float]] = []
    res = train_mcte(gmm, train_set(), epochs=6, random_state=0, callback=lambda e, loss: seen.append((e, loss)))
    # the ML model is untouched; the result is a refined copy
    np.testing.assert_array_equal(gmm.means_, before[0])
    np.testing.assert_array_equal(gmm.covariances_, before[1])
    assert res.gmm is not gmm
    assert len(res.loss_history) == 7 and [e for e, _ in seen] == list(range(7))
    assert res.loss_history[0] == pytest.approx(_trajectory_mse(gmm, train_set()), rel=1e-10)  # Eq. 12 of ML
    assert min(res.loss_history[1:]) < 0.95 * res.loss_history[0]
    assert _trajectory_mse(res.gmm, train_set()) == pytest.approx(min(res.loss_history), rel=1e-10)
    assert res.best_epoch == int(np.argmin(res.loss_history))
    # only the lips columns moved, and the variances stay positive
    lips = LAYOUT.indices(("lips",))
    other = np.setdiff1d(np.arange(LAYOUT.dim), lips)
    np.testing.assert_array_equal(res.gmm.means_[:, other], gmm.means_[:, other])
    assert not np.allclose(res.gmm.means_[:, lips], gmm.means_[:, lips])
    assert np.all(res.gmm.covariances_ > 0)


def test_means_only_and_precisions_only_both_help() -> None:
    gmm = ml_gmm()
    for which in ("means", "precisions"):
        res = train_mcte(gmm, train_set()[:6], epochs=2, learning_rate=0.3, update=(which,), random_state=1)
        assert min(res.loss_history[1:]) < res.loss_history[0]
        lips = LAYOUT.indices(("lips",))
        moved_means = not np.allclose(res.gmm.means_[:, lips], gmm.means_[:, lips])
        moved_vars = not np.allclose(res.gmm.covariances_[:, lips], gmm.covariances_[:, lips])
        assert (moved_means, moved_vars) == ((True, False) if which == "means" else (False, True))


def test_heldout_early_stopping_keeps_the_best_epoch() -> None:
    gmm = ml_gmm()
    held = corpus(4, 150, seed=9)
    res = train_mcte(gmm, train_set()[:6], heldout=held, epochs=6, learning_rate=0.3, patience=1, random_state=2)
    assert len(res.heldout_loss_history) == len(res.loss_history)
    assert res.best_epoch == int(np.argmin(res.heldout_loss_history))
    assert _trajectory_mse(res.gmm, held) == pytest.approx(min(res.heldout_loss_history), rel=1e-10)
    if len(res.heldout_loss_history) < 7:  # it stopped early: exactly `patience` epochs after its best one
        assert len(res.heldout_loss_history) - 1 == res.best_epoch + 1


def test_same_seed_same_result() -> None:
    a = train_mcte(ml_gmm(), train_set()[:5], epochs=2, random_state=3)
    b = train_mcte(ml_gmm(), train_set()[:5], epochs=2, random_state=3)
    np.testing.assert_array_equal(a.gmm.means_, b.gmm.means_)
    assert a.loss_history == b.loss_history


def test_bad_input_raises() -> None:
    gmm = ml_gmm()
    u = train_set()[0]
    with pytest.raises(TrainingError, match="at least one"):
        train_mcte(gmm, [])
    with pytest.raises(InputShapeError, match="no 'lips'"):
        train_mcte(gmm, [{"mfcc": u["mfcc"]}])
    with pytest.raises(InputShapeError, match="frames"):
        train_mcte(gmm, [{"mfcc": u["mfcc"], "lips": u["lips"][:-3]}])
    with pytest.raises(InputShapeError, match="NaN"):
        train_mcte(gmm, [{"mfcc": u["mfcc"], "lips": np.full_like(u["lips"], np.nan)}])
    with pytest.raises(TrainingError, match="update"):
        train_mcte(gmm, [u], update=("weights",))
    with pytest.raises(TrainingError, match="learning rate"):
        train_mcte(gmm, [u], learning_rate=0.0)
    X = np.concatenate(
        [LAYOUT.stack({s.name: apply_windows(v[s.name], s.windows) for s in LAYOUT.streams}) for v in train_set()[:3]]
    )
    full = JointGMM(2, layout=LAYOUT, covariance_type="full", max_iter=5).fit(X)
    with pytest.raises(TrainingError, match="diagonal"):
        train_mcte(full, [u])


def test_invalid_frames_are_left_out_and_objects_work_like_mappings() -> None:
    from types import SimpleNamespace

    gmm = ml_gmm()
    utts = train_set()[:4]
    valid = [np.arange(len(u["lips"])) % 7 != 3 for u in utts]
    garbage = [dict(u, lips=np.where(v[:, None], u["lips"], np.nan), valid=v) for u, v in zip(utts, valid, strict=True)]
    res = train_mcte(gmm, garbage, epochs=2, random_state=0)
    assert np.all(np.isfinite(res.gmm.means_)) and np.all(np.isfinite(res.loss_history))
    conv = Converter(gmm, mode="speech")
    expected = np.mean([np.sum(((conv.convert(u) - u["lips"]) ** 2)[v]) for u, v in zip(utts, valid, strict=True)])
    assert res.loss_history[0] == pytest.approx(expected, rel=1e-10)
    objects = [SimpleNamespace(inputs={"mfcc": g["mfcc"]}, lips=g["lips"], valid=g["valid"]) for g in garbage]
    res_obj = train_mcte(gmm, objects, epochs=2, random_state=0)
    np.testing.assert_array_equal(res_obj.gmm.means_, res.gmm.means_)
