"""Atomic, pickle-free ``.npz`` files with a JSON metadata entry: the format of feature caches and models.

A file holds arrays plus one entry ``__meta__``: a JSON object with ``format`` (what kind of file) and ``version``.
Writing goes to a temporary file beside the target, then renames it, so a crash never leaves a half-written file.
Loading never allows pickles and checks the kind and version before anything else is trusted.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
import zipfile
import zlib
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

META_KEY = "__meta__"


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it over ``path``, on failure remove it."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp creates the file 0600; give the result the permissions any new file of the user would have.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def save_npz(
    path: str | os.PathLike[str],
    arrays: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    *,
    compress: bool = False,
) -> None:
    """Write ``arrays`` and the JSON ``meta`` atomically, with ``allow_pickle=False`` semantics."""
    if META_KEY in arrays:
        raise ValueError(f"{META_KEY!r} is reserved")
    payload = {k: np.asarray(v) for k, v in arrays.items()}
    for k, v in payload.items():
        if v.dtype == object:
            raise TypeError(f"array {k!r} has dtype object; it would need a pickle")
    payload[META_KEY] = np.array(json.dumps(dict(meta)))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            if compress:
                np.savez_compressed(fh, allow_pickle=False, **payload)
            else:
                np.savez(fh, allow_pickle=False, **payload)


def load_npz(
    path: str | os.PathLike[str], *, kind: str, versions: tuple[int, ...], error: type[Exception]
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a file written by :func:`save_npz`; raise ``error`` naming the file if it is not a ``kind`` file.

    Returns the arrays (fully read into memory) and the metadata.
    """
    p = Path(path)
    if not p.is_file():
        raise error(f"{p}: no such file")
    # Check the zip signature first: numpy treats any other file as a pickle and says so, which misleads users.
    try:
        with open(p, "rb") as fh:
            signature = fh.read(4)
    except OSError as exc:
        raise error(f"{p}: cannot be read ({exc.strerror})") from exc
    if signature != b"PK\x03\x04":
        raise error(f"{p}: not an {kind} file (not an .npz archive; empty, truncated, or another kind of file)")
    try:
        with np.load(p, allow_pickle=False) as data:
            if META_KEY not in data.files:
                raise error(f"{p}: not an {kind} file (an .npz archive without avlips metadata)")
            meta = json.loads(str(data[META_KEY][()]))
            arrays = {k: data[k] for k in data.files if k != META_KEY}
    except error:
        raise
    # A damaged archive can fail anywhere below np.load (its zip directory, a member's deflate stream, its .npy
    # header): every such failure is just a bad file, for every kind of file.
    except (
        OSError, ValueError, zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, KeyError, json.JSONDecodeError,
        struct.error, zlib.error, UnicodeDecodeError, NotImplementedError, RuntimeError, TypeError,
    ) as exc:  # fmt: skip
        raise error(f"{p}: not a readable {kind} file, damaged or truncated ({type(exc).__name__}: {exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != kind:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise error(f"{p}: not an {kind} file (its format is {found!r})" if found else f"{p}: not an {kind} file")
    if meta.get("version") not in versions:
        raise error(f"{p}: {kind} format version {meta.get('version')!r} is not supported (supported: {versions})")
    return arrays, meta
