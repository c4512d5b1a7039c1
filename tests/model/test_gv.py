"""Global variance: the GV model, the post-filter and Toda & Tokuda's GV-based MLPG (avlips.model.gv)."""

from __future__ import annotations

import numpy as np
import pytest

from avlips.errors import InputShapeError, ModelFormatError
from avlips.model.gv import GlobalVariance, apply_gv, generate, global_variance, gv_mlpg, gv_statistics
from avlips.model.mlpg import edge_mask, mlpg
from avlips.streams import STATIC_DELTA, STATIC_DELTA_DELTA2, apply_windows

WINDOW_SETS = {"delta": STATIC_DELTA, "delta-delta": STATIC_DELTA_DELTA2}


def _smoothed_problem(T: int = 400, D: int = 4, seed: int = 0, windows=STATIC_DELTA_DELTA2):
    """A random walk seen as a regression sees it: its features shrunk towards 0 (the mean), the statics noisy, so
    MLPG's trajectory falls short of the truth's variance."""
    rng = np.random.default_rng(seed)
    true = np.cumsum(rng.normal(size=(T, D)), axis=0)
    true -= true.mean(axis=0)
    n = len(windows)
    E = 0.6 * apply_windows(true, windows)
    E[:, :D] += rng.normal(scale=1.0, size=(T, D))
    var = np.tile(np.r_[np.full(D, 4.0), np.full((n - 1) * D, 0.5)], (T, 1))
    return true, E, var


def _objective(y, E, var, windows, mu, sig2, G):
    """Toda's objective per GV dimension: omega log N(W y; E, D) + log N(v(y); mu, sig2) (up to constants)."""
    T, n = y.shape[0], len(windows)
    D = y.shape[1]
    keep = np.repeat(edge_mask(T, windows), D, axis=1)
    lik = (-0.5 * keep * (apply_windows(y, windows) - E) ** 2 / var).reshape(T, n, D).sum(axis=(0, 1))
    return lik[:G] / (n * T) - (y[:, :G].var(axis=0) - mu) ** 2 / (2 * sig2)


@pytest.mark.parametrize("name", sorted(WINDOW_SETS))
def test_gv_mlpg_raises_the_objective_above_mlpg_and_the_postfilter(name: str) -> None:
    windows = WINDOW_SETS[name]
    true, E, var = _smoothed_problem(windows=windows)
    y0 = mlpg(E, var, windows)
    mu, sig2 = true.var(axis=0), (0.05 * true.var(axis=0)) ** 2
    assert np.all(y0.var(axis=0) < 0.9 * mu), "the problem must over-smooth for the test to mean anything"
    y = gv_mlpg(E, var, windows, mu, sig2)
    ours = _objective(y, E, var, windows, mu, sig2, 4)
    assert np.all(ours > _objective(y0, E, var, windows, mu, sig2, 4))
    assert np.all(ours >= _objective(apply_gv(y0, mu), E, var, windows, mu, sig2, 4) - 1e-9)
    # a sharp GV model: the variance lands near its mean, where MLPG's fell short
    np.testing.assert_allclose(y.var(axis=0), mu, rtol=0.05)


def test_gv_mlpg_with_a_vague_gv_model_returns_to_mlpg() -> None:
    true, E, var = _smoothed_problem(T=300, D=3, seed=1)
    y0 = mlpg(E, var, STATIC_DELTA_DELTA2)
    # the GV term vanishes: the ascent must walk back from the post-filtered start to the MLPG trajectory
    y = gv_mlpg(E, var, STATIC_DELTA_DELTA2, true.var(axis=0), np.full(3, 1e12), max_iter=200, tol=1e-7)
    np.testing.assert_allclose(y, y0, atol=1e-3 * y0.std())


def test_gv_mlpg_leaves_the_dimensions_beyond_the_gv_as_mlpg_makes_them() -> None:
    true, E, var = _smoothed_problem(D=5, seed=2)
    y0 = mlpg(E, var, STATIC_DELTA_DELTA2)
    y = gv_mlpg(E, var, STATIC_DELTA_DELTA2, true.var(axis=0)[:3], np.full(3, 1.0))
    np.testing.assert_array_equal(y[:, 3:], y0[:, 3:])
    assert not np.allclose(y[:, :3], y0[:, :3])


def test_generate_is_mlpg_the_postfilter_or_gv_mlpg() -> None:
    true, E, var = _smoothed_problem(D=3, seed=3)
    w = STATIC_DELTA_DELTA2
    y0 = mlpg(E, var, w)
    np.testing.assert_array_equal(generate(E, var, w), y0)
    mu = true.var(axis=0)
    post = generate(E, var, w, GlobalVariance("postfilter", mu[:2]))
    np.testing.assert_allclose(post[:, :2], apply_gv(y0[:, :2], mu[:2]))
    np.testing.assert_array_equal(post[:, 2], y0[:, 2])
    both = generate(E, var, w, GlobalVariance("mlpg", mu, mu**2 * 1e-2))
    np.testing.assert_array_equal(both, gv_mlpg(E, var, w, mu, mu**2 * 1e-2))
    one = generate(E[:1], var[:1], w, GlobalVariance("mlpg", mu, mu))  # one frame has no variance to correct
    np.testing.assert_array_equal(one, mlpg(E[:1], var[:1], w))


def test_gv_statistics_are_the_mean_and_variance_of_the_per_utterance_variances() -> None:
    rng = np.random.default_rng(4)
    trajectories = [rng.normal(scale=s, size=(50 + 10 * i, 2)) for i, s in enumerate((1.0, 2.0, 3.0))]
    per = np.array([y.var(axis=0) for y in trajectories])
    mean, var = gv_statistics(trajectories)
    np.testing.assert_allclose(mean, per.mean(axis=0))
    np.testing.assert_allclose(mean, global_variance(trajectories))
    np.testing.assert_allclose(var, per.var(axis=0))
    _, floored = gv_statistics(trajectories[:1])  # one utterance: no spread, floored rather than zero
    assert np.all(floored > 0)


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda: GlobalVariance("mlpg", np.ones(3)), ModelFormatError, "retrain"),
        (lambda: GlobalVariance("boost", np.ones(3)), InputShapeError, "unknown GV method"),
        (lambda: GlobalVariance("postfilter", np.array([1.0, np.nan])), InputShapeError, "finite"),
        (lambda: GlobalVariance("mlpg", np.ones(3), np.array([1.0, 0.0, 1.0])), InputShapeError, "positive"),
        (
            lambda: gv_mlpg(np.zeros((10, 6)), np.ones((10, 6)), STATIC_DELTA, np.ones(4), np.ones(4)),
            InputShapeError,
            "G <= 3",
        ),  # fmt: skip
        (
            lambda: gv_mlpg(np.zeros((10, 6)), np.ones((10, 6)), STATIC_DELTA, np.ones(3), np.ones(3), weight=0.0),
            InputShapeError,
            "weight",
        ),  # fmt: skip
        (
            lambda: gv_mlpg(np.full((10, 6), np.nan), np.ones((10, 6)), STATIC_DELTA, np.ones(3), np.ones(3)),
            InputShapeError,
            "NaN",
        ),  # fmt: skip
        (
            lambda: generate(
                np.zeros((10, 6)), np.ones((10, 6)), STATIC_DELTA, GlobalVariance("postfilter", np.ones(4))
            ),
            InputShapeError,
            "GV of 4 dimensions",
        ),  # fmt: skip
    ],
)
def test_bad_gv_inputs_are_refused_clearly(call, error, match) -> None:
    with pytest.raises(error, match=match):
        call()
