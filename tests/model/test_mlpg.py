from __future__ import annotations

import subprocess
import sys
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avlips.errors import InputShapeError
from avlips.model import mlpg as mlpg_module
from avlips.model.mlpg import edge_mask, mlpg, mlpg_full
from avlips.streams import STATIC_DELTA, STATIC_DELTA_DELTA2, apply_windows, window_matrix

nnmnkwii_paramgen = pytest.importorskip("nnmnkwii.paramgen")

# An asymmetric window set, so that left/right and the band stride are not only exercised by symmetric windows.
SKEWED = ((0, 0, np.array([1.0])), (1, 2, np.array([0.2, -1.0, 0.5, 0.3])))
WINDOW_SETS = {"static+delta": STATIC_DELTA, "static+delta+delta2": STATIC_DELTA_DELTA2, "skewed": SKEWED}


def compiled_mlpg(mean: np.ndarray, var: np.ndarray, windows) -> np.ndarray:
    """:func:`mlpg` through the compiled kernels."""
    with mock.patch.object(mlpg_module, "_use_kernels", lambda unknowns: True):
        return mlpg(mean, var, windows)


def lapack_mlpg(mean: np.ndarray, var: np.ndarray, windows) -> np.ndarray:
    """:func:`mlpg` through LAPACK (a short system in a process that has not loaded the kernels)."""
    with mock.patch.object(mlpg_module, "_use_kernels", lambda unknowns: False):
        return mlpg(mean, var, windows)


SOLVERS = {"lapack": lapack_mlpg, "compiled": compiled_mlpg}


def dense_mlpg(mean: np.ndarray, var: np.ndarray, windows) -> np.ndarray:
    """Eq. 5 per dimension with a dense W and nnmnkwii's edge rule, solved by numpy."""
    T, width = mean.shape
    n = len(windows)
    D = width // n
    W = window_matrix(T, windows).toarray()  # rows t * n + i
    used = edge_mask(T, windows).reshape(-1)
    y = np.empty((T, D))
    for d in range(D):
        cols = [i * D + d for i in range(n)]
        p = (1.0 / var[:, cols]).reshape(-1) * used
        e = mean[:, cols].reshape(-1)
        y[:, d] = np.linalg.solve(W.T @ (p[:, None] * W), W.T @ (p * e))
    return y


def dense_mlpg_full(mean: np.ndarray, cov: np.ndarray, windows) -> np.ndarray:
    """Eq. 5 with per-frame full covariances, built densely on the interleaved layout."""
    T, width = mean.shape
    n = len(windows)
    D = width // n
    W1 = window_matrix(T, windows).toarray()
    big_w = np.zeros((T * width, T * D))
    for t in range(T):
        for i in range(n):
            for d in range(D):
                big_w[t * width + i * D + d, d::D] = W1[t * n + i]
    used = edge_mask(T, windows)
    big_p = np.zeros((T * width, T * width))
    for t in range(T):
        block = np.zeros((width, width))
        if used[t].all():
            block = np.linalg.inv(cov[t])
        else:  # edge frame: dynamic components marginalised out
            block[:D, :D] = np.linalg.inv(cov[t][:D, :D])
        big_p[t * width : (t + 1) * width, t * width : (t + 1) * width] = block
    y = np.linalg.solve(big_w.T @ big_p @ big_w, big_w.T @ big_p @ mean.reshape(-1))
    return y.reshape(T, D)


def random_spd(rng: np.random.Generator, T: int, width: int) -> np.ndarray:
    a = rng.standard_normal((T, width, width))
    return a @ a.transpose(0, 2, 1) / width + np.eye(width) * rng.uniform(0.05, 1.0, (T, 1, 1))


@settings(max_examples=40, deadline=None)
@given(
    T=st.integers(1, 40),
    D=st.integers(1, 4),
    which=st.sampled_from(sorted(WINDOW_SETS)),
    seed=st.integers(0, 2**32 - 1),
    log_spread=st.floats(0.0, 4.0),
)
def test_mlpg_equals_nnmnkwii_and_dense(T: int, D: int, which: str, seed: int, log_spread: float) -> None:
    windows = WINDOW_SETS[which]
    rng = np.random.default_rng(seed)
    mean = rng.standard_normal((T, D * len(windows))) * 3.0
    var = 10.0 ** rng.uniform(-log_spread, log_spread, mean.shape)
    theirs = nnmnkwii_paramgen.mlpg(mean, var, windows)
    scale = np.abs(theirs).max() + 1e-300
    dense = dense_mlpg(mean, var, windows)
    for solve in SOLVERS.values():  # LAPACK for small systems, the compiled kernels for large ones
        ours = solve(mean, var, windows)
        assert ours.shape == (T, D)
        np.testing.assert_allclose(ours, theirs, rtol=1e-8, atol=1e-8 * scale)
        np.testing.assert_allclose(ours, dense, rtol=1e-8, atol=1e-8 * scale)


def test_a_large_system_goes_to_the_compiled_kernels_and_agrees_with_lapack() -> None:
    rng = np.random.default_rng(3)
    T = mlpg_module.COMPILED_FROM // 4 + 1
    mean = rng.standard_normal((T, 12))
    var = rng.uniform(0.1, 3.0, mean.shape)
    assert mlpg_module._use_kernels(T * 4)  # 4 dimensions: above COMPILED_FROM
    assert mlpg_module._use_kernels(1000) == ("avlips.model.kernels" in sys.modules)  # small: only once loaded
    with mock.patch.object(mlpg_module, "_lapack_mlpg", side_effect=AssertionError("LAPACK used")):
        compiled = mlpg(mean, var, STATIC_DELTA_DELTA2)
    lapack = lapack_mlpg(mean, var, STATIC_DELTA_DELTA2)
    np.testing.assert_allclose(compiled, lapack, rtol=1e-9, atol=1e-9 * np.abs(lapack).max())


def test_converting_a_clip_does_not_load_numba() -> None:
    code = (
        "import sys, numpy as np; from avlips.model.mlpg import mlpg; from avlips.streams import STATIC_DELTA;"
        "mlpg(np.zeros((600, 40)), np.ones((600, 40)), STATIC_DELTA); print('numba' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False", done.stderr


def test_global_variance_vector_is_used_for_every_frame() -> None:
    rng = np.random.default_rng(0)
    mean = rng.standard_normal((25, 6))
    gvar = rng.uniform(0.1, 2.0, 6)
    np.testing.assert_allclose(
        mlpg(mean, gvar, STATIC_DELTA_DELTA2), mlpg(mean, np.tile(gvar, (25, 1)), STATIC_DELTA_DELTA2), rtol=1e-12
    )


@pytest.mark.parametrize("which", sorted(WINDOW_SETS))
def test_recovers_the_trajectory_behind_consistent_means(which: str) -> None:
    windows = WINDOW_SETS[which]
    rng = np.random.default_rng(1)
    y = np.cumsum(rng.standard_normal((200, 5)), axis=0)  # a smooth-ish random walk
    means = apply_windows(y, windows)  # E = W y exactly, edges included
    for var in (np.full(means.shape, 1e-8), rng.uniform(0.01, 100.0, means.shape)):
        np.testing.assert_allclose(mlpg(means, var, windows), y, rtol=1e-7, atol=1e-7)


def test_tiny_static_variance_pins_the_statics() -> None:
    rng = np.random.default_rng(2)
    mean = rng.standard_normal((50, 8))
    var = np.ones_like(mean)
    var[:, :4] = 1e-10  # statics nearly certain: the delta means cannot pull the trajectory away
    np.testing.assert_allclose(mlpg(mean, var, STATIC_DELTA), mean[:, :4], atol=1e-7)


@settings(max_examples=15, deadline=None)
@given(
    T=st.integers(1, 14),
    D=st.integers(1, 3),
    which=st.sampled_from(sorted(WINDOW_SETS)),
    seed=st.integers(0, 2**32 - 1),
)
def test_mlpg_full_equals_dense_reference(T: int, D: int, which: str, seed: int) -> None:
    windows = WINDOW_SETS[which]
    rng = np.random.default_rng(seed)
    width = D * len(windows)
    mean = rng.standard_normal((T, width))
    cov = random_spd(rng, T, width)
    np.testing.assert_allclose(mlpg_full(mean, cov, windows), dense_mlpg_full(mean, cov, windows), rtol=1e-8, atol=1e-9)


def test_mlpg_full_with_diagonal_covariances_is_mlpg() -> None:
    rng = np.random.default_rng(3)
    mean = rng.standard_normal((60, 9))
    var = rng.uniform(0.1, 3.0, mean.shape)
    cov = np.einsum("ti,ij->tij", var, np.eye(9))
    np.testing.assert_allclose(
        mlpg_full(mean, cov, STATIC_DELTA_DELTA2), mlpg(mean, var, STATIC_DELTA_DELTA2), rtol=1e-9
    )
    # one shared covariance for all frames
    np.testing.assert_allclose(
        mlpg_full(mean, cov[0], STATIC_DELTA_DELTA2), mlpg(mean, var[0], STATIC_DELTA_DELTA2), rtol=1e-9
    )


def test_mlpg_full_cross_dimension_covariance_changes_the_result() -> None:
    rng = np.random.default_rng(4)
    mean = rng.standard_normal((30, 4))
    cov = random_spd(rng, 30, 4)
    diag = np.einsum("tii->ti", cov)
    assert not np.allclose(mlpg_full(mean, cov, STATIC_DELTA), mlpg(mean, diag, STATIC_DELTA), atol=1e-3)


@pytest.mark.parametrize(
    ("mean", "var", "match"),
    [
        (np.zeros((10, 4)), np.zeros((10, 4)), "positive"),
        (np.zeros((10, 4)), -np.ones((10, 4)), "positive"),
        (np.full((10, 4), np.nan), np.ones((10, 4)), "NaN"),
        (np.zeros((10, 4)), np.full((10, 4), np.inf), "NaN or infinite"),
        (np.zeros((10, 4)), np.full((10, 4), np.nan), "NaN"),
        (np.zeros((10, 5)), np.ones((10, 5)), "D \\* 2"),
        (np.zeros((0, 4)), np.ones((0, 4)), "T >= 1"),
        (np.zeros(4), np.ones(4), "D \\* 2"),
        (np.zeros((10, 4)), np.ones((9, 4)), "variances have shape"),
    ],
)
@pytest.mark.parametrize("solver", sorted(SOLVERS))
def test_bad_input_raises(mean: np.ndarray, var: np.ndarray, match: str, solver: str) -> None:
    with pytest.raises(InputShapeError, match=match):
        SOLVERS[solver](mean, var, STATIC_DELTA)


def test_bad_windows_and_full_covariances_raise() -> None:
    with pytest.raises(InputShapeError, match="coefficients"):
        mlpg(np.zeros((5, 4)), np.ones((5, 4)), [(0, 0, np.array([1.0])), (1, 1, np.array([1.0, 2.0]))])
    with pytest.raises(InputShapeError, match="at least one window"):
        mlpg(np.zeros((5, 4)), np.ones((5, 4)), [])
    mean = np.zeros((5, 4))
    with pytest.raises(InputShapeError, match="covariances must be"):
        mlpg_full(mean, np.ones((5, 4)), STATIC_DELTA)
    not_spd = np.broadcast_to(np.diag([1.0, -1.0, 1.0, 1.0]), (5, 4, 4))
    with pytest.raises(InputShapeError, match="positive definite"):
        mlpg_full(mean, not_spd, STATIC_DELTA)
    asym = np.broadcast_to(np.eye(4) + np.triu(np.ones((4, 4)), 1), (5, 4, 4))
    with pytest.raises(InputShapeError, match="symmetric"):
        mlpg_full(mean, asym, STATIC_DELTA)
