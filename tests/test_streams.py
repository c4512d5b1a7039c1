from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avlips.errors import InputShapeError
from avlips.streams import (
    STATIC_DELTA,
    STATIC_DELTA_DELTA2,
    JointLayout,
    apply_windows,
    default_streams,
    frame_times,
    resample_to_times,
    window_matrix,
)


def test_default_streams_match_the_paper() -> None:
    layout = JointLayout(default_streams())
    assert [(s.name, s.dim) for s in layout.streams] == [("mfcc", 39), ("au", 12), ("lips", 40)]
    assert layout.dim == 91
    assert layout.slice("au") == slice(39, 51)
    np.testing.assert_array_equal(layout.indices(["lips", "mfcc"]), np.r_[0:39, 51:91])


@settings(max_examples=30, deadline=None)
@given(T=st.integers(1, 30), D=st.integers(1, 4), seed=st.integers(0, 2**16))
def test_apply_windows_equals_w_times_x(T: int, D: int, seed: int) -> None:
    x = np.random.default_rng(seed).standard_normal((T, D))
    # The last: a window wider than short streams (it reaches past both edges at once).
    wide = (STATIC_DELTA[0], (2, 3, np.array([0.5, -1.0, 0.0, 2.0, 0.25, -0.75])))
    for windows in (STATIC_DELTA, STATIC_DELTA_DELTA2, wide):
        feats = apply_windows(x, windows)
        W = window_matrix(T, windows).toarray()
        n = len(windows)
        for d in range(D):
            np.testing.assert_allclose((W @ x[:, d]).reshape(T, n), feats[:, d::D], atol=1e-12)


def test_apply_windows_equals_nnmnkwii() -> None:
    from nnmnkwii.preprocessing import delta_features

    x = np.random.default_rng(0).standard_normal((50, 5))
    np.testing.assert_allclose(apply_windows(x, STATIC_DELTA_DELTA2), delta_features(x, list(STATIC_DELTA_DELTA2)))


def test_paper_delta_definitions_inside() -> None:
    x = np.arange(10.0)[:, None] ** 2
    f = apply_windows(x, STATIC_DELTA_DELTA2)
    t = 4
    assert f[t, 1] == pytest.approx(0.5 * (x[t + 1, 0] - x[t - 1, 0]))
    assert f[t, 2] == pytest.approx(x[t + 1, 0] - 2 * x[t, 0] + x[t - 1, 0])
    # edges: zero outside [0, T)
    assert f[0, 1] == pytest.approx(0.5 * x[1, 0])


def test_resample_interpolates_and_holds_ends() -> None:
    v = np.array([[0.0], [1.0], [3.0]])
    out = resample_to_times(v, np.array([0.0, 1.0, 2.0]), np.array([-1.0, 0.5, 1.5, 5.0]))
    np.testing.assert_allclose(out[:, 0], [0.0, 0.5, 2.0, 3.0])
    np.testing.assert_allclose(frame_times(3, 200.0), [0.0, 0.005, 0.01])


def test_bad_shapes_raise() -> None:
    with pytest.raises(InputShapeError):
        apply_windows(np.zeros(5), STATIC_DELTA)
    with pytest.raises(InputShapeError):
        resample_to_times(np.zeros((3, 1)), np.array([0.0, 0.0, 1.0]), np.zeros(2))
    layout = JointLayout(default_streams())
    with pytest.raises(InputShapeError):
        layout.stack({"mfcc": np.zeros((3, 39)), "au": np.zeros((3, 12)), "lips": np.zeros((4, 40))})


def test_atomic_files_get_ordinary_permissions(tmp_path: Path) -> None:
    import os

    from avlips.fileio import load_npz, save_npz

    path = tmp_path / "x.npz"
    save_npz(path, {"a": np.arange(3)}, {"format": "t", "version": 1})
    umask = os.umask(0)
    os.umask(umask)
    assert (os.stat(path).st_mode & 0o777) == (0o666 & ~umask)
    arrays, meta = load_npz(path, kind="t", versions=(1,), error=ValueError)
    np.testing.assert_array_equal(arrays["a"], np.arange(3))
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_a_file_that_is_not_npz_gets_a_plain_message(tmp_path: Path) -> None:
    from avlips.errors import ModelFormatError
    from avlips.fileio import load_npz

    text = tmp_path / "notes.npz"
    text.write_text("hello")
    with pytest.raises(ModelFormatError, match=r"notes\.npz: not an avlips-model file \(not an \.npz archive") as info:
        load_npz(text, kind="avlips-model", versions=(1,), error=ModelFormatError)
    assert "pickle" not in str(info.value)


def test_a_damaged_archive_is_the_callers_error_for_every_kind(tmp_path: Path) -> None:
    from avlips.errors import FeatureError
    from avlips.fileio import load_npz, save_npz

    path = tmp_path / "feats.npz"
    save_npz(path, {"a": np.random.default_rng(0).standard_normal(5000)}, {"format": "t", "version": 1}, compress=True)
    raw = bytearray(path.read_bytes())
    for i in range(200, 2200, 7):  # inside the first member's deflate stream
        raw[i] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(FeatureError, match=r"feats\.npz: "):
        load_npz(path, kind="t", versions=(1,), error=FeatureError)


def test_check_windows_is_the_one_bound_on_windows() -> None:
    from avlips.model.mlpg import mlpg
    from avlips.streaming.windows import StreamingWindows
    from avlips.streams import MAX_WINDOW_REACH, MAX_WINDOWS, check_windows

    wins = check_windows([(1, 1, [-0.5, 0, 0.5])])
    assert wins[0][:2] == (1, 1) and wins[0][2].dtype == np.float64
    edge = (MAX_WINDOW_REACH, MAX_WINDOW_REACH, np.ones(2 * MAX_WINDOW_REACH + 1))
    assert len(check_windows([STATIC_DELTA[0], edge])) == 2
    # The crafted window that used to hang MLPG: 200,001 coefficients.
    huge = (100_000, 100_000, np.ones(200_001))
    bad: list[tuple[list, str]] = [
        ([], "at least one window"),
        ([STATIC_DELTA[0]] * (MAX_WINDOWS + 1), "at most"),
        ([huge], "from 0 to"),
        ([(MAX_WINDOW_REACH + 1, 0, np.ones(MAX_WINDOW_REACH + 2))], "from 0 to"),
        ([(-1, 1, np.ones(1))], "from 0 to"),
        ([(0.5, 0, np.ones(1))], "whole numbers"),
        ([(float("nan"), 0, np.ones(1))], "left, right, coefficients"),
        ([(1, 1, np.ones(2))], "coefficients"),
        ([(1, 1, [0.0, np.nan, 1.0])], "NaN"),
        ([(1, 1, ["a", "b", "c"])], "not numbers"),
        ([(1, 1)], "left, right, coefficients"),
    ]
    for windows, match in bad:
        with pytest.raises(InputShapeError, match=match) as info:
            check_windows(windows, what="lips windows")
        assert str(info.value).startswith("lips windows: ")
    # Every user of windows goes through it, so each refuses the crafted window at once.
    x = np.zeros((4, 2))
    for call in (
        lambda: apply_windows(x, [huge]),
        lambda: window_matrix(4, [huge]),
        lambda: mlpg(np.zeros((4, 2)), np.ones((4, 2)), (STATIC_DELTA[0], huge)),
        lambda: StreamingWindows((STATIC_DELTA[0], huge), 2),
    ):
        with pytest.raises(InputShapeError, match="from 0 to"):
            call()
