from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from avlips.errors import AvlipsError, FeatureError, InputShapeError
from avlips.export import (
    AU_NAMES,
    MAX_FPS,
    MIN_FPS,
    Trajectory,
    check_fps,
    export_format,
    read_trajectory,
    write_trajectory,
)


def _trajectory(rng: np.random.Generator, n: int = 30, k: int = 20, with_au: bool = True) -> Trajectory:
    fps = 25.0
    return Trajectory(
        times=np.arange(n) / fps,
        lips=rng.standard_normal((n, k)) * 1e3,
        fps=fps,
        mode="speech+au" if with_au else "speech",
        au=rng.standard_normal((n, 4)) if with_au else None,
        au_valid=(np.arange(n) % 7 != 3) if with_au else None,  # a face lost now and then
        meta={"model": "m.npz", "audio": "a.wav"},
    )


@pytest.mark.parametrize("ext", [".csv", ".tsv", ".json", ".npz"])
@pytest.mark.parametrize("with_au", [True, False])
def test_round_trip_gives_the_same_numbers(tmp_path: Path, ext: str, with_au: bool) -> None:
    traj = _trajectory(np.random.default_rng(1), with_au=with_au)
    path = tmp_path / f"t{ext}"
    write_trajectory(path, traj)
    back = read_trajectory(path)
    np.testing.assert_array_equal(back.times, traj.times)
    np.testing.assert_array_equal(back.lips, traj.lips)
    if with_au:
        assert back.au is not None and traj.au is not None
        np.testing.assert_array_equal(back.au, traj.au)
        assert back.au_names == AU_NAMES
        assert back.au_valid is not None and back.au_valid.dtype == bool
        np.testing.assert_array_equal(back.au_valid, traj.au_valid)
    else:
        assert back.au is None and back.au_valid is None
    assert back.fps == pytest.approx(traj.fps)
    if ext in (".json", ".npz"):
        assert back.mode == traj.mode and back.meta == traj.meta
    assert not list(tmp_path.glob(".*.tmp")), "a temporary file was left behind"


def test_table_layout_is_what_the_docs_say(tmp_path: Path) -> None:
    traj = _trajectory(np.random.default_rng(2), n=3, k=2)
    write_trajectory(tmp_path / "t.tsv", traj)
    lines = (tmp_path / "t.tsv").read_text().splitlines()
    assert lines[0].split("\t") == ["frame", "time", "pca_0", "pca_1", *AU_NAMES, "au_valid"]
    assert len(lines) == 4
    first = lines[1].split("\t")
    assert first[0] == "0" and float(first[1]) == 0.0 and float(first[2]) == traj.lips[0, 0]
    assert [line.split("\t")[-1] for line in lines[1:]] == ["1", "1", "1"]
    write_trajectory(tmp_path / "t.json", traj)
    doc = json.loads((tmp_path / "t.json").read_text())
    assert doc["format"] == "avlips-trajectory" and doc["fps"] == 25.0 and len(doc["frames"]) == 3
    assert doc["frames"][2]["pca"] == traj.lips[2].tolist()
    assert traj.au is not None and doc["frames"][1]["au"] == traj.au[1].tolist()
    assert doc["version"] == 2 and doc["frames"][1]["au_valid"] is True


def test_files_from_before_au_valid_read_as_every_frame_valid(tmp_path: Path) -> None:
    """Version 1 had no au_valid column or field: such files still read, every frame valid."""
    traj = _trajectory(np.random.default_rng(4), n=4, k=2)
    write_trajectory(tmp_path / "t.csv", traj)
    lines = (tmp_path / "t.csv").read_text().splitlines()
    (tmp_path / "old.csv").write_text("\n".join(line.rsplit(",", 1)[0] for line in lines) + "\n")
    write_trajectory(tmp_path / "t.json", traj)
    doc = json.loads((tmp_path / "t.json").read_text())
    doc["version"] = 1
    for frame in doc["frames"]:
        del frame["au_valid"]
    (tmp_path / "old.json").write_text(json.dumps(doc))
    from avlips.fileio import save_npz

    meta = {"format": "trajectory", "version": 1, "fps": 25.0, "mode": "speech+au", "frame_count": 4,
            "pca_columns": traj.pca_columns, "au_names": list(AU_NAMES), "meta": {}, "extra": ["au_valid"]}  # fmt: skip
    assert traj.au is not None
    # version 1 did not reserve the name: an extra array called au_valid is the user's there
    save_npz(tmp_path / "old.npz", {"times": traj.times, "lips": traj.lips, "au": traj.au,
                                    "au_valid": np.zeros(4, np.uint8)}, meta, compress=True)  # fmt: skip
    assert "au_valid" in read_trajectory(tmp_path / "old.npz").extra
    for name in ("old.csv", "old.json", "old.npz"):
        back = read_trajectory(tmp_path / name)
        assert back.au is not None and back.au_names == AU_NAMES, name
        np.testing.assert_array_equal(back.au, traj.au)
        assert back.au_valid is not None and back.au_valid.all(), name


def test_au_valid_must_be_flags(tmp_path: Path) -> None:
    with pytest.raises(InputShapeError, match="au_valid"):
        Trajectory(times=np.arange(2.0), lips=np.zeros((2, 1)), fps=25.0, mode="au", au=np.zeros((2, 4)),
                   au_valid=np.array([0.5, 1.0]))  # fmt: skip
    with pytest.raises(InputShapeError, match="au_valid without AUs"):
        Trajectory(times=np.arange(2.0), lips=np.zeros((2, 1)), fps=25.0, mode="speech", au_valid=np.ones(2, bool))
    write_trajectory(tmp_path / "t.csv", _trajectory(np.random.default_rng(5), n=3, k=1))
    text = (tmp_path / "t.csv").read_text().splitlines()
    text[2] = text[2].rsplit(",", 1)[0] + ",2"
    (tmp_path / "bad.csv").write_text("\n".join(text) + "\n")
    with pytest.raises(FeatureError, match=r"bad\.csv.*au_valid"):
        read_trajectory(tmp_path / "bad.csv")
    write_trajectory(tmp_path / "t.json", _trajectory(np.random.default_rng(5), n=3, k=1))
    doc = json.loads((tmp_path / "t.json").read_text())
    doc["frames"][1]["au_valid"] = 1
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(FeatureError, match=r"bad\.json.*au_valid"):
        read_trajectory(tmp_path / "bad.json")
    doc["frames"][1]["au_valid"] = True
    doc["version"] = True  # (True == 1 in Python)
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(FeatureError, match=r"bad\.json: trajectory version True is not supported"):
        read_trajectory(tmp_path / "bad.json")


def test_npz_keeps_extra_arrays(tmp_path: Path) -> None:
    traj = _trajectory(np.random.default_rng(3))
    traj.extra = {"lips_native": np.arange(12.0).reshape(6, 2), "transforms": np.ones((30, 2, 3))}
    write_trajectory(tmp_path / "t.npz", traj)
    back = read_trajectory(tmp_path / "t.npz")
    assert sorted(back.extra) == ["lips_native", "transforms"]
    np.testing.assert_array_equal(back.extra["lips_native"], traj.extra["lips_native"])
    traj.extra = {"lips": np.zeros(3)}
    with pytest.raises(InputShapeError, match="lips"):
        write_trajectory(tmp_path / "u.npz", traj)


@settings(max_examples=25, deadline=None)
@given(
    arrays(
        np.float64,
        st.tuples(st.integers(1, 6), st.integers(1, 5)),
        elements=st.floats(allow_nan=False, allow_infinity=False, width=64),
    )
)
def test_csv_round_trip_is_exact_for_any_finite_float(
    tmp_path_factory: pytest.TempPathFactory, lips: np.ndarray
) -> None:
    path = tmp_path_factory.mktemp("h") / "t.csv"
    traj = Trajectory(times=np.arange(lips.shape[0]) * 0.04, lips=lips, fps=25.0, mode="speech")
    write_trajectory(path, traj)
    np.testing.assert_array_equal(read_trajectory(path).lips, lips)


def test_bad_inputs_give_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(AvlipsError, match="unknown trajectory format"):
        export_format(tmp_path / "t.xlsx")
    with pytest.raises(InputShapeError, match="NaN"):
        Trajectory(times=np.arange(2.0), lips=np.array([[0.0], [np.nan]]), fps=25.0, mode="speech")
    with pytest.raises(InputShapeError, match="do not match"):
        Trajectory(times=np.arange(3.0), lips=np.zeros((2, 4)), fps=25.0, mode="speech")
    with pytest.raises(FeatureError, match="no such file"):
        read_trajectory(tmp_path / "missing.csv")
    (tmp_path / "other.csv").write_text("a,b,c\n1,2,3\n")
    with pytest.raises(FeatureError, match=r"other\.csv.*not an avlips trajectory"):
        read_trajectory(tmp_path / "other.csv")
    (tmp_path / "bad.csv").write_text("frame,time,pca_0\n0,0.0,x\n")
    with pytest.raises(FeatureError, match="malformed number"):
        read_trajectory(tmp_path / "bad.csv")
    (tmp_path / "other.json").write_text('{"format": "something-else"}')
    with pytest.raises(FeatureError, match="not an avlips trajectory"):
        read_trajectory(tmp_path / "other.json")
    np.savez(tmp_path / "plain.npz", x=np.zeros(3))
    with pytest.raises(FeatureError, match="plain.npz"):
        read_trajectory(tmp_path / "plain.npz")


def test_au_names_match_the_features_module() -> None:
    action_units = pytest.importorskip("avlips.features.action_units")
    assert tuple(action_units.AU_NAMES) == AU_NAMES


def test_unknown_extension_message_lists_every_supported_one(tmp_path: Path) -> None:
    with pytest.raises(
        AvlipsError,
        match=r"t\.avi: unknown trajectory format '\.avi'; use one of \.csv, \.tsv, "
        r"\.json, \.npz, or \.mp4 for a rendered video",
    ):
        export_format(tmp_path / "t.avi", video=(".mp4",))
    with pytest.raises(AvlipsError, match=r"noext: no extension.*\.csv, \.tsv, \.json, \.npz$"):
        export_format(tmp_path / "noext")


@pytest.mark.parametrize("fps", [float("inf"), float("nan"), 0.0, -25.0, 0.5, 1e9, "x"])
def test_frame_rates_outside_the_range_are_refused(fps: Any) -> None:
    with pytest.raises(AvlipsError, match="frame rate"):
        check_fps(fps)


def test_frame_rates_in_the_range_are_floats() -> None:
    assert check_fps(25) == 25.0 and check_fps(MIN_FPS) == MIN_FPS and check_fps(200.0) == 200.0
    assert check_fps(MAX_FPS) == MAX_FPS
