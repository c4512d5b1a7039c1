"""avlips.fileio: crafted archives refused before anything is allocated; temporary files of killed writers removed."""

from __future__ import annotations

import io
import json
import os
import struct
import subprocess
import sys
import time
import tracemalloc
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from avlips.errors import FeatureError, ModelFormatError
from avlips.fileio import (
    DEFAULT_MAX_BYTES,
    MAX_MEMBERS,
    STALE_TEMP_SECONDS,
    atomic_path,
    load_npz,
    remove_stale_temporaries,
    save_npz,
)
from crafted_zip import declare_sizes

META = {"format": "t", "version": 1}


def _npy(shape: tuple[int, ...], descr: object = "|u1", data: bytes = b"") -> bytes:
    """An .npy member: a header declaring ``shape`` and ``descr``, then ``data`` (which need not fit it)."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue() + data


def _meta(meta: dict | None = None) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array(json.dumps(meta or META)), allow_pickle=False)
    return buf.getvalue()


def _crafted(path: Path, members: dict[str, bytes], *, declare: dict[str, int] | None = None) -> Path:
    """A deflated zip of ``members``; ``declare`` overrides the uncompressed sizes its directory states."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return declare_sizes(path, declare or {})


def _peak_mb(call: Callable[[], object], error: type[Exception], match: str) -> float:
    """Run ``call``, which must raise ``error`` matching ``match``; return the peak memory traced meanwhile (MB)."""
    tracemalloc.start()
    try:
        with pytest.raises(error, match=match):
            call()
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def _load(path: Path, max_bytes: int = DEFAULT_MAX_BYTES) -> object:
    return load_npz(path, kind="t", versions=(1,), error=FeatureError, max_bytes=max_bytes)


# --------------------------------------------------------------------------------------------- crafted archives


def test_a_zip_bomb_is_refused_from_its_declared_sizes(tmp_path: Path) -> None:
    # A real bomb: 64 MB of zeros deflated to about 64 kB. Its headers are honest; only the total is too large.
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        zf.writestr("__meta__.npy", _meta())
        with zf.open("x.npy", "w") as fh:
            fh.write(_npy((64 * 2**20,)))
            chunk = bytes(2**20)
            for _ in range(64):
                fh.write(chunk)
    assert path.stat().st_size < 200_000
    peak = _peak_mb(lambda: _load(path, max_bytes=2**20), FeatureError, r"bomb\.npz: its arrays would take 64\.0 MB")
    assert peak < 8


def test_a_declared_4_gb_member_is_refused_before_allocating(tmp_path: Path) -> None:
    # The directory says 4 GB and the .npy header agrees: nothing is decompressed or allocated to find out.
    size = 2**32 - 2**20
    header = _npy((size,))
    path = _crafted(
        tmp_path / "big.npz",
        {"__meta__.npy": _meta(), "mouth.npy": header + bytes(4096)},
        declare={"mouth.npy": len(header) + size},
    )
    peak = _peak_mb(lambda: _load(path), FeatureError, r"big\.npz: its arrays would take 4095\.0 MB")
    assert peak < 8


@pytest.mark.parametrize(
    ("member", "match"),
    [
        (_npy((2**40, 2**40), "<f8"), r"declares shape \(1099511627776, 1099511627776\)"),  # would overflow int64
        (_npy((10**6,), "<f8", bytes(800)), "declares shape"),  # more than the member holds: truncated or crafted
        (_npy((3,), "|O"), "dtype object"),
        (_npy((2,), "[('a', '<f8')]"), "dtype"),
        (_npy((2,), [("a", "<f8", (10**6,))]), "dtype"),
        (b"\x93NUMPY\x02\x00" + struct.pack("<I", 2**31) + bytes(100), "header of 2147483648 bytes"),
        (b"\x93NUMPY\x07\x00" + bytes(100), "unsupported .npy version"),
        (b"not an array at all", "not an .npy array"),
        (_npy((-5,), "<f8"), "negative shape"),
    ],
)
def test_crafted_array_headers_are_refused(tmp_path: Path, member: bytes, match: str) -> None:
    path = _crafted(tmp_path / "crafted.npz", {"__meta__.npy": _meta(), "x.npy": member})
    peak = _peak_mb(lambda: _load(path), FeatureError, match)
    assert peak < 8
    with pytest.raises(FeatureError, match=r"crafted\.npz: "):
        _load(path)


def test_crafted_metadata_and_directories_are_refused(tmp_path: Path) -> None:
    cases: dict[str, tuple[dict[str, bytes], str]] = {
        "huge_meta": ({"__meta__.npy": _npy((), "<U100000000")}, "metadata is <U100000000"),
        "meta_not_text": ({"__meta__.npy": _npy((3,), "<f8", bytes(24))}, "its metadata is float64"),
        "stray": ({"__meta__.npy": _meta(), "readme.txt": b"hi"}, "unexpected or repeated member 'readme.txt'"),
        "deep_json": ({"__meta__.npy": _meta_text("[" * 100_000)}, "damaged or truncated"),
    }
    for name, (members, match) in cases.items():
        # The directory agrees with the header (400 MB of text): the metadata's own bound refuses it.
        declare = {"__meta__.npy": len(members["__meta__.npy"]) + 4 * 10**8} if name == "huge_meta" else None
        path = _crafted(tmp_path / f"{name}.npz", members, declare=declare)
        with pytest.raises(FeatureError, match=match) as info:
            _load(path)
        assert str(path) in str(info.value)
    many = {"__meta__.npy": _meta(), **{f"a{i}.npy": _npy((1,), "|u1", b"\0") for i in range(MAX_MEMBERS + 1)}}
    path = _crafted(tmp_path / "many.npz", many)
    with pytest.raises(FeatureError, match=rf"many\.npz: .*{MAX_MEMBERS + 2} members"):
        _load(path)


def _meta_text(text: str) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array(text), allow_pickle=False)
    return buf.getvalue()


def test_the_kind_check_sees_headers_before_any_array_is_read(tmp_path: Path) -> None:
    path = tmp_path / "x.npz"
    save_npz(path, {"a": np.arange(6.0).reshape(2, 3), "b": np.zeros(4, dtype=bool)}, META)
    seen: dict = {}

    def check(headers: dict, meta: dict) -> None:
        seen.update({k: (h.shape, h.dtype, h.nbytes) for k, h in headers.items()}, meta=meta)
        raise ModelFormatError("array 'a' is too wide")

    with pytest.raises(ModelFormatError, match=r"x\.npz: array 'a' is too wide"):
        load_npz(path, kind="t", versions=(1,), error=ModelFormatError, check=check)
    assert seen == {"a": ((2, 3), np.dtype("<f8"), 48), "b": ((4,), np.dtype("bool"), 4), "meta": META}
    arrays, meta = load_npz(path, kind="t", versions=(1,), error=ModelFormatError, check=lambda h, m: None)
    np.testing.assert_array_equal(arrays["a"], np.arange(6.0).reshape(2, 3))
    assert meta == META and set(arrays) == {"a", "b"}


def test_crafted_feature_files_are_refused_naming_the_file(tmp_path: Path) -> None:
    from avlips.corpus import FEATURES_FORMAT, FEATURES_VERSION, UtteranceFeatures
    from avlips.features.config import FeatureConfig

    cfg = FeatureConfig(mouth_height=4, mouth_width=5)
    meta = {
        "format": FEATURES_FORMAT,
        "version": FEATURES_VERSION,
        "id": "u",
        "fps": 25.0,
        "config": cfg.to_dict(),
        "source": "u.mpg",
        "sources": [],
        "video_frames": 3,
        "mfcc_frames": 24,
    }
    good = {
        "mfcc": np.zeros((24, cfg.n_mfcc)),
        "au": np.zeros((3, 4)),
        "face_valid": np.ones(3, dtype=bool),
        "mouth": np.zeros((3, 4, 5, 3), dtype=np.uint8),
        "video_times": np.arange(3) / 25.0,
    }
    path = tmp_path / "good.npz"
    save_npz(path, good, meta, compress=True)
    assert UtteranceFeatures.load(path).n_video_frames == 3
    # The mouth member declares 10^6 frames of crops where the metadata says 3.
    header = _npy((10**6, 4, 5, 3))
    members = {f"{k}.npy": _array_bytes(v) for k, v in good.items() if k != "mouth"}
    members["mouth.npy"] = header + bytes(2**16)
    bad = _crafted(tmp_path / "mouths.npz", {"__meta__.npy": _meta(meta), **members},
                   declare={"mouth.npy": len(header) + 60 * 10**6})  # fmt: skip
    peak = _peak_mb(lambda: UtteranceFeatures.load(bad), FeatureError, r"mouths\.npz: array 'mouth' declares shape")
    assert peak < 8
    # the same for the lip shape: its member declares 10^6 frames of landmarks
    header = _npy((10**6, 67, 3))
    members = {f"{k}.npy": _array_bytes(v) for k, v in good.items()}
    members["lip_neutral.npy"] = _array_bytes(np.zeros((67, 3)))
    members["lip_shape.npy"] = header + bytes(2**16)
    bad = _crafted(tmp_path / "shapes.npz", {"__meta__.npy": _meta(meta), **members},
                   declare={"lip_shape.npy": len(header) + 8 * 201 * 10**6})  # fmt: skip
    peak = _peak_mb(lambda: UtteranceFeatures.load(bad), FeatureError, r"shapes\.npz: array 'lip_shape' declares shape")
    assert peak < 8
    for change, match in (
        ({"sample_rate": 0}, "sample_rate = 0"),
        ({"hop_ms": float("nan")}, "hop_ms = nan"),
        ({"window_ms": 3.6e6}, "window_ms"),
    ):
        odd = tmp_path / "settings.npz"
        save_npz(odd, good, {**meta, "config": {**cfg.to_dict(), **change}}, compress=True)
        with pytest.raises(FeatureError, match=match) as info:
            UtteranceFeatures.load(odd)
        assert str(info.value).startswith(str(odd))


def _array_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, a, allow_pickle=False)
    return buf.getvalue()


def test_valid_files_load_unchanged(tmp_path: Path) -> None:
    arrays = {
        "f": np.random.default_rng(0).standard_normal((5, 3)),
        "fortran": np.asfortranarray(np.arange(12.0).reshape(3, 4)),
        "u8": np.arange(10, dtype=np.uint8),
        "b": np.array([True, False]),
        "i": np.array([[1, 2]], dtype=np.int64),
        "s": np.array("text"),
        "empty": np.zeros((0, 4)),
    }
    for compress in (False, True):
        path = tmp_path / f"ok{compress}.npz"
        save_npz(path, arrays, META, compress=compress)
        back, meta = load_npz(path, kind="t", versions=(1,), error=FeatureError)
        assert meta == META and set(back) == set(arrays)
        for k, a in arrays.items():
            np.testing.assert_array_equal(back[k], a)
            assert back[k].dtype == a.dtype and back[k].shape == a.shape


# ------------------------------------------------------------------------------------ temporary files of killed writers


def _temps(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def test_kill_9_during_an_atomic_write_leaves_a_temporary_file_that_the_next_write_removes(tmp_path: Path) -> None:
    target = tmp_path / "model.npz"
    code = (
        "import os, signal, sys\n"
        "from avlips.fileio import atomic_path\n"
        "with atomic_path(sys.argv[1]) as tmp:\n"
        "    tmp.write_bytes(b'half a model')\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    done = subprocess.run([sys.executable, "-c", code, str(target)], capture_output=True, timeout=120)
    assert done.returncode == -9
    left = _temps(tmp_path)
    assert len(left) == 1 and left[0].startswith(".model.npz.") and not target.exists()
    other = tmp_path / "other.npz"
    subprocess.run([sys.executable, "-c", code, str(other)], capture_output=True, timeout=120)
    save_npz(target, {"a": np.zeros(2)}, META)
    assert _temps(tmp_path) == [n for n in _temps(tmp_path) if n.startswith(".other.npz.")]  # only that target's
    assert len(_temps(tmp_path)) == 1 and target.exists()
    assert [p.name for p in remove_stale_temporaries(tmp_path, every_target=True)][0].startswith(".other.npz.")
    assert _temps(tmp_path) == []


def test_live_writers_and_foreign_files_are_left_alone(tmp_path: Path) -> None:
    target = tmp_path / "x.npz"
    here = f".x.npz.{os.getpid()}-"
    with atomic_path(target) as mine:
        mine.write_bytes(b"in progress")
        assert mine.name.startswith(here)
        # Another process writing the same target now: the next write must not remove its file.
        save_npz(target, {"a": np.zeros(1)}, META)
        assert mine.exists()
    host = mine.name.split("-")[1][:8]
    other_host = "0" * 8 if host != "0" * 8 else "1" * 8
    fresh = tmp_path / f".x.npz.1234-{other_host}.abcdefgh.tmp"  # another machine's writer: only judged by age
    old = tmp_path / f".x.npz.1234-{other_host}.ijklmnop.tmp"
    unrelated = [tmp_path / ".x.npz.tmp", tmp_path / ".x.npz.notes.tmp", tmp_path / "x.npz.99999999-0.tmp"]
    for p in (fresh, old, *unrelated):
        p.write_bytes(b"")
    long_ago = time.time() - STALE_TEMP_SECONDS - 60
    os.utime(old, (long_ago, long_ago))
    save_npz(target, {"a": np.zeros(1)}, META)
    assert not old.exists() and fresh.exists() and all(p.exists() for p in unrelated)


def test_the_extract_cache_check_does_not_inflate_a_crafted_metadata_member(tmp_path: Path) -> None:
    """corpus._read_meta (is a cached feature file up to date?) checks the metadata's declared size first."""
    import io
    import zipfile

    from avlips.corpus import _read_meta
    from avlips.fileio import MAX_META_BYTES, META_KEY

    def archive(path: Path, text: str) -> Path:
        buf = io.BytesIO()
        np.save(buf, np.array(text), allow_pickle=False)
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.writestr(f"{META_KEY}.npy", buf.getvalue())
        return path

    small = archive(tmp_path / "ok.npz", '{"format": "x"}')
    assert _read_meta(small) == {"format": "x"}
    # valid JSON, 4 bytes a character as numpy stores text: far beyond the bound once inflated, small on disk
    bomb = archive(tmp_path / "bomb.npz", '{"pad": "' + "x" * MAX_META_BYTES + '"}')
    assert bomb.stat().st_size < 1_000_000
    assert _read_meta(bomb) is None
