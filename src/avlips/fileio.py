"""Atomic, pickle-free ``.npz`` files with a JSON metadata entry: the format of feature caches and models.

A file holds arrays plus one entry ``__meta__``: a JSON object with ``format`` (what kind of file) and ``version``.
Writing goes to a temporary file beside the target, then renames it, so a crash never leaves a half-written file.
Loading never allows pickles and checks the kind and version before anything else is trusted.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import math
import os
import re
import socket
import struct
import tempfile
import time
import zipfile
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

import numpy as np

from avlips.signals import check_not_stopped

META_KEY = "__meta__"


#: A temporary file of a dead writer on another machine (a shared folder) is removed once it is this old.
STALE_TEMP_SECONDS = 24 * 3600


def _host_tag() -> str:
    """Eight hex digits naming this machine, so that a writer's process id is only judged on its own machine."""
    return f"{zlib.crc32(socket.gethostname().encode()):08x}"


def _temp_prefix(target: Path) -> str:
    return f".{target.name}.{os.getpid()}-{_host_tag()}."


def _alive(pid: int) -> bool:
    if pid <= 0 or os.name != "posix":
        return True  # cannot tell: keep the file
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # e.g. another user's process
        return True
    return True


_TEMP_TAIL = r"\.(\d+)-([0-9a-f]{8})\.[A-Za-z0-9_]+\.tmp"


def remove_stale_temporaries(path: str | os.PathLike[str], *, every_target: bool = False) -> list[Path]:
    """Remove the temporary files that writers of ``path`` killed before they finished (``kill -9``, power loss) left.

    A temporary file of :func:`atomic_path` is ``.<name>.<pid>-<host>.<random>.tmp`` beside the target. It is stale
    when its writer's process is gone (on this machine), or, written on another machine, when it is older than
    :data:`STALE_TEMP_SECONDS`. Live writers' files, other targets' files and any other file are left alone.
    :func:`atomic_path` calls this before every write; with ``every_target``, ``path`` is a folder and the stale
    temporary files of every target in it are removed (a command can call it on its output folder).
    Returns the files removed.
    """
    target = Path(path)
    if every_target:
        folder, start, pattern = target, ".", re.compile(r"\..+" + _TEMP_TAIL)
    else:
        folder, start = target.parent, f".{target.name}."
        pattern = re.compile(re.escape(start[:-1]) + _TEMP_TAIL)
    here = _host_tag()
    removed = []
    try:
        candidates = [p for p in folder.iterdir() if p.name.startswith(start) and p.name.endswith(".tmp")]
    except OSError:
        return []
    for p in candidates:
        m = pattern.fullmatch(p.name)
        if m is None:
            continue
        try:
            if m.group(2) == here:
                stale = not _alive(int(m.group(1)))
            else:
                stale = time.time() - p.stat().st_mtime > STALE_TEMP_SECONDS
            if stale and p.is_file():
                p.unlink()
                removed.append(p)
            elif stale and p.is_dir():  # a staging folder (:func:`replaced_together`)
                import shutil

                shutil.rmtree(p)
                removed.append(p)
        except OSError:  # gone already, or not ours to remove
            continue
    return removed


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it over ``path``, on failure remove it.

    The temporary file's name carries the writer's process id, so that the temporary files of writers killed before
    they finished are removed by the next write to the same target (:func:`remove_stale_temporaries`).
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(target)
    fd, tmp_name = tempfile.mkstemp(prefix=_temp_prefix(target), suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp creates the file 0600; give the result the permissions any new file of the user would have.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield tmp
        check_not_stopped()  # a stop whose exception a library swallowed still keeps the old file
        os.replace(tmp, target)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            _name_the_output(exc, tmp, target)
        raise


#: The errors of a write that fails for want of room (said of the output when they name no file).
_NO_ROOM = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def _name_the_output(exc: OSError, tmp: Path, target: Path) -> None:
    """Make ``exc`` name the output where it names its temporary file (``os.replace`` names both), or where it is
    a full disk that names nothing; other errors (an input's, a pipe's) are left as they are."""
    if exc.filename in (str(tmp), tmp) or (exc.filename is None and exc.errno in _NO_ROOM):
        exc.filename = str(target)
    if exc.filename2 in (str(tmp), tmp, str(target), target):
        exc.filename2 = None


@contextmanager
def replaced_together(folder: str | os.PathLike[str], names: Sequence[str]) -> Iterator[Path]:
    """Yield a staging folder inside ``folder``; the files of ``names`` written there then replace ``folder``'s as
    one set.

    Afterwards each of ``names`` in ``folder`` is this write's, or absent where this write made none (a figure of an
    earlier run would otherwise sit beside this run's report). An error keeps what was written before it (a failing
    figure loses nothing of the report); Ctrl-C or SIGTERM leave ``folder`` as it was. The set is moved in by
    renames with both signals held (:func:`avlips.signals.signals_held`), so no interruption leaves it half old,
    half new; the staging folder of a run killed outright is removed by the next.
    """
    import shutil

    from avlips.signals import signals_held

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out / "set")  # a staging folder of a run killed before it moved its set in
    stage = Path(tempfile.mkdtemp(prefix=_temp_prefix(out / "set"), suffix=".tmp", dir=out))

    def move_in() -> None:
        check_not_stopped()
        with signals_held():
            for name in names:
                if (stage / name).exists():
                    os.replace(stage / name, out / name)
                else:
                    (out / name).unlink(missing_ok=True)

    try:
        try:
            yield stage
        except Exception:
            move_in()
            raise
        move_in()
    finally:
        shutil.rmtree(stage, ignore_errors=True)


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


class ArrayHeader(NamedTuple):
    """What an ``.npy`` member's header declares, read before any of its data."""

    shape: tuple[int, ...]
    dtype: np.dtype[Any]

    @property
    def nbytes(self) -> int:
        """Bytes the array takes once loaded (exact, in Python integers: no overflow for absurd shapes)."""
        return math.prod(self.shape) * self.dtype.itemsize


#: Default for :func:`load_npz`'s ``max_bytes``: the most bytes a file's arrays may take once loaded (the feature
#: kinds; models have their own, smaller cap).
DEFAULT_MAX_BYTES = 2 * 2**30
#: The most members an archive may have, and the most bytes its zip directory may take.
MAX_MEMBERS = 1024
MAX_DIRECTORY_BYTES = 4 * 2**20
#: The most bytes the JSON metadata may take once loaded (as numpy's 4-byte unicode).
MAX_META_BYTES = 16 * 2**20
#: The longest ``.npy`` header accepted (numpy's own default limit for untrusted files).
MAX_HEADER_BYTES = 10000
#: What a member's array may hold: booleans, numbers, text; never objects, records or sub-arrays.
_DTYPE_KINDS = "biufcUS"

HeaderCheck = Callable[[Mapping[str, ArrayHeader], dict[str, Any]], None]


def _mb(n: int) -> str:
    return f"{n / 2**20:.1f} MB" if n < 2**40 else f"{n:.3g} bytes"


def _directory_size(fh: BinaryIO, size: int) -> tuple[int, int] | None:
    """``(entries, bytes)`` of the zip directory from its end record (zip64 too), or None where there is none.

    Read before :class:`zipfile.ZipFile` parses the directory, which it holds in memory whole.
    """
    tail_len = min(size, 22 + 0xFFFF)  # the end record and the longest comment
    fh.seek(size - tail_len)
    tail = fh.read(tail_len)
    i = tail.rfind(b"PK\x05\x06")
    if i < 0 or len(tail) - i < 22:
        return None  # not a zip archive: zipfile says so
    entries, cd_bytes, cd_offset = struct.unpack("<2xHLL", tail[i + 8 : i + 20])
    if entries == 0xFFFF or cd_bytes == 0xFFFFFFFF or cd_offset == 0xFFFFFFFF:
        # zip64: the locator sits just before the end record and gives the offset of the zip64 end record.
        if i < 20 or tail[i - 20 : i - 16] != b"PK\x06\x07":
            return None
        (record_offset,) = struct.unpack("<Q", tail[i - 12 : i - 4])
        fh.seek(record_offset)
        record = fh.read(56)
        if len(record) < 56 or record[:4] != b"PK\x06\x06":
            return None
        entries, cd_bytes = struct.unpack("<QQ", record[32:48])
    return entries, cd_bytes


def _read_header(zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> tuple[ArrayHeader, int]:
    """The header of an ``.npy`` member and its length, reading only the header's bytes.

    numpy's own reader would read a header of any declared length (up to 4 GB) before checking it; here the length is
    checked first, and numpy's parser is given only those bytes.
    """
    with zf.open(info) as fh:
        preamble = fh.read(10)
        if len(preamble) < 10 or preamble[:6] != b"\x93NUMPY":
            raise ValueError(f"member {info.filename!r} is not an .npy array")
        major = preamble[6]
        if major == 1:
            (length,) = struct.unpack("<H", preamble[8:10])
            start = 10
        elif major in (2, 3):
            preamble += fh.read(2)
            (length,) = struct.unpack("<I", preamble[8:12])
            start = 12
        else:
            raise ValueError(f"member {info.filename!r} has an unsupported .npy version {major}")
        if length > MAX_HEADER_BYTES:
            raise ValueError(f"member {info.filename!r} has an .npy header of {length} bytes")
        header = fh.read(length)
    buf = io.BytesIO(preamble[:start] + header)
    version = np.lib.format.read_magic(buf)
    if version == (3, 0):
        # numpy has no public reader of 3.0 headers (2.0 with UTF-8 field names, which avlips never writes)
        raise ValueError(f"member {info.filename!r} has an unsupported .npy version 3.0")
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, _fortran, dtype = read(buf, max_header_size=MAX_HEADER_BYTES)
    if any(d < 0 for d in shape):
        raise ValueError(f"member {info.filename!r} declares a negative shape {shape}")
    return ArrayHeader(tuple(int(d) for d in shape), dtype), start + length


def load_npz(
    path: str | os.PathLike[str],
    *,
    kind: str,
    versions: tuple[int, ...],
    error: type[Exception],
    max_bytes: int = DEFAULT_MAX_BYTES,
    check: HeaderCheck | None = None,
    skip: Callable[[str], bool] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a file written by :func:`save_npz`; raise ``error`` naming the file if it is not a ``kind`` file.

    Every size is bounded before anything is allocated: the zip directory (at most :data:`MAX_MEMBERS` members), each
    member's ``.npy`` header (no objects, no records, a shape the member's declared size can hold), the metadata (at
    most :data:`MAX_META_BYTES`) and the arrays together (at most ``max_bytes`` once loaded). So a crafted file, such
    as a small archive whose members would decompress to gigabytes, is refused without using that memory.

    Parameters
    ----------
    path
        The file.
    kind, versions
        The ``format`` the metadata must name and the versions accepted.
    error
        The exception class raised (``ModelFormatError``, ``FeatureError``...), its message naming the file.
    max_bytes
        The most bytes the arrays may take once loaded, for this kind of file.
    check
        Called with the arrays' headers (``{name: ArrayHeader}``, the metadata left out) and the metadata, after the
        kind and version are checked and before any array is read: a kind's own bounds (shapes that must agree
        with its metadata). It raises ``error``; a message that does not name the file gets its name in front.
    skip
        Arrays whose names it returns True for are checked like the others (header, declared size) but not read
        nor returned: the parts of a file a caller does not need (a model's sample library for a CSV output).

    Returns
    -------
    arrays, meta
        The arrays (fully read into memory; those ``skip`` leaves out are absent) and the metadata.
    """
    p = Path(path)
    why = not_a_file(p)
    if why:
        raise error(f"{p}: {why}")
    # Check the zip signature first: numpy treats any other file as a pickle and says so, which misleads users.
    try:
        with open(p, "rb") as fh:
            signature = fh.read(4)
            directory = _directory_size(fh, os.fstat(fh.fileno()).st_size) if signature == b"PK\x03\x04" else None
    except OSError as exc:
        raise error(f"{p}: cannot be read ({exc.strerror})") from exc
    if signature != b"PK\x03\x04":
        raise error(f"{p}: not an {kind} file (not an .npz archive; empty, truncated, or another kind of file)")
    if directory is not None and (directory[0] > MAX_MEMBERS or directory[1] > MAX_DIRECTORY_BYTES):
        raise error(
            f"{p}: not an {kind} file (its zip directory lists {directory[0]} members in {_mb(directory[1])}; "
            f"at most {MAX_MEMBERS} are allowed)"
        )
    try:
        with zipfile.ZipFile(p) as zf:
            arrays, meta = _read_members(zf, p, kind=kind, versions=versions, error=error, max_bytes=max_bytes,
                                         check=check, skip=skip)  # fmt: skip
    except error:
        raise
    # A damaged archive can fail anywhere below (its zip directory, a member's deflate stream, its .npy header):
    # every such failure is just a bad file, for every kind of file.
    except (
        OSError, ValueError, zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, KeyError, json.JSONDecodeError,
        struct.error, zlib.error, UnicodeDecodeError, NotImplementedError, RuntimeError, TypeError, SyntaxError,
        OverflowError,
    ) as exc:  # fmt: skip
        raise error(f"{p}: not a readable {kind} file, damaged or truncated ({type(exc).__name__}: {exc})") from exc
    return arrays, meta


def _read_members(
    zf: zipfile.ZipFile,
    p: Path,
    *,
    kind: str,
    versions: tuple[int, ...],
    error: type[Exception],
    max_bytes: int,
    check: HeaderCheck | None,
    skip: Callable[[str], bool] | None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    infos = zf.infolist()
    if len(infos) > MAX_MEMBERS:
        raise error(f"{p}: not an {kind} file ({len(infos)} members; at most {MAX_MEMBERS} are allowed)")
    names = [i.filename for i in infos]
    if f"{META_KEY}.npy" not in names:
        raise error(f"{p}: not an {kind} file (an .npz archive without avlips metadata)")
    members: dict[str, zipfile.ZipInfo] = {}
    for info in infos:
        name = info.filename.removesuffix(".npy")
        if not info.filename.endswith(".npy") or name in members:
            raise error(f"{p}: not an {kind} file (unexpected or repeated member {info.filename!r})")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise error(f"{p}: not an {kind} file (member {info.filename!r} uses another compression method)")
        members[name] = info
    headers: dict[str, tuple[ArrayHeader, int]] = {name: _read_header(zf, info) for name, info in members.items()}
    for name, (header, offset) in headers.items():
        if header.dtype.hasobject or header.dtype.kind not in _DTYPE_KINDS or header.dtype.subdtype is not None:
            raise error(f"{p}: array {name!r} has dtype {header.dtype}, which avlips never writes")
        held = members[name].file_size - offset
        if header.nbytes > held:
            raise error(
                f"{p}: array {name!r} declares shape {header.shape} ({_mb(header.nbytes)}) but its member holds "
                f"{_mb(max(held, 0))}; the file is damaged or crafted"
            )
    meta_header = headers[META_KEY][0]
    if meta_header.dtype.kind != "U" or meta_header.shape != () or meta_header.nbytes > MAX_META_BYTES:
        raise error(
            f"{p}: not an {kind} file (its metadata is {meta_header.dtype} {meta_header.shape}, "
            f"{_mb(meta_header.nbytes)}; at most {_mb(MAX_META_BYTES)} of text is allowed)"
        )
    total = sum(h.nbytes for name, (h, _) in headers.items() if name != META_KEY)
    if total > max_bytes:
        raise error(
            f"{p}: its arrays would take {_mb(total)} once loaded; an {kind} file may take at most {_mb(max_bytes)} "
            "(a damaged or crafted file?)"
        )
    meta = json.loads(str(_read_array(zf, members[META_KEY])[()]))
    if not isinstance(meta, dict) or meta.get("format") != kind:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise error(f"{p}: not an {kind} file (its format is {found!r})" if found else f"{p}: not an {kind} file")
    if meta.get("version") not in versions:
        raise error(f"{p}: {kind} format version {meta.get('version')!r} is not supported (supported: {versions})")
    if check is not None:
        try:
            check({name: h for name, (h, _) in headers.items() if name != META_KEY}, meta)
        except error as exc:
            msg = str(exc)
            if msg.startswith(str(p)):
                raise
            raise error(f"{p}: {msg}") from exc
    wanted = {name: info for name, info in members.items() if name != META_KEY and not (skip and skip(name))}
    return {name: _read_array(zf, info) for name, info in wanted.items()}, meta


def _read_array(zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> np.ndarray:
    """Read a member whose header was checked (its shape and dtype bounded) with numpy's reader, never a pickle."""
    with zf.open(info) as fh:
        return np.lib.format.read_array(fh, allow_pickle=False, max_header_size=MAX_HEADER_BYTES)


# ------------------------------------------------------------------------------------- outputs, JSON files, ids


def not_a_file(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` is no regular file to read (``"no such file"``, a folder, a device or pipe), or None if it is
    one: "no such file" had been said of folders and of ``/dev/zero`` too."""
    p = Path(path)
    if p.is_file():
        return None
    if not p.exists():
        return "no such file"
    if p.is_dir():
        return "a folder, not a file"
    return "not a regular file (a device, a pipe or a socket)"


def _error_class(error: type[Exception] | None) -> type[Exception]:
    from avlips.errors import MediaError

    return MediaError if error is None else error


def writable_folder(
    folder: str | os.PathLike[str],
    *,
    name: str | os.PathLike[str] | None = None,
    what: str = "the folder",
    error: type[Exception] | None = None,
    create: bool = True,
) -> Path:
    """Check that files can be created in ``folder`` (made, with its parents, if missing), before any work.

    Parameters
    ----------
    folder
        The folder.
    name
        What the message names first: the path the user gave (an output in this folder); default ``folder``.
    what
        How the message calls the folder, e.g. ``"the features folder"``.
    error
        The exception raised; :class:`avlips.errors.MediaError` by default.
    create
        Make a missing folder now; with False only check that it could be made (nothing is written, so a command
        refused later for another reason leaves no empty folder behind).

    Returns
    -------
    Path
        ``folder``.

    Raises
    ------
    error
        A file stands where the folder (or a parent) should be, it cannot be created, or it is not writable.
    """
    err = _error_class(error)
    out = Path(folder)
    label = os.fspath(name) if name is not None else os.fspath(out)
    if create:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise err(f"{label}: cannot create {what} ({exc.strerror or exc})") from exc
    if out.is_dir():
        problem = _cannot_create_in(out)
        if problem:
            raise err(f"{label}: {what} is not writable ({problem})")
        return out
    existing = out
    while not existing.exists() and existing != existing.parent:  # the part of the path that is there
        existing = existing.parent
    if not existing.is_dir():
        raise err(f"{label}: cannot create {what} ({str(existing)!r} is a file, not a folder)")
    problem = _cannot_create_in(existing)
    if problem:
        raise err(f"{label}: cannot create {what} ({str(existing)!r} is not writable: {problem})")
    return out


def _cannot_create_in(folder: Path) -> str | None:
    """Why no file can be created in ``folder``, or None: a file is made and removed at once. (``os.access`` is
    true for root on any folder, read-only mounts and /sys included, so the work would be done and then lost.)"""
    try:
        fd, probe = tempfile.mkstemp(prefix=".avlips-probe-", dir=folder)
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    return None


def _same_file(a: str, b: str) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:  # a hard link, or another spelling of the name on a case-insensitive file system
        return os.path.exists(a) and os.path.exists(b) and os.path.samefile(a, b)
    except OSError:
        return False


def check_output(
    path: str | os.PathLike[str],
    *,
    inputs: Mapping[str, Any] | None = None,
    outside: Mapping[str, Any] | None = None,
    what: str = "output",
    error: type[Exception] | None = None,
) -> Path:
    """Refuse an output file that cannot or must not be written, before any of the (slow) work is done.

    Nothing is written: a missing folder is only checked to be makeable (the atomic write makes it).

    Parameters
    ----------
    path
        The output file, as the user gave it (messages name it).
    inputs
        ``{description: path}`` of what the command reads (None values, arrays and capture-device names that are no
        file are skipped). An output that is one of them (the same path once resolved, through a symlink, a hard link
        or another spelling: ``os.path.samefile``) is refused, so that no write destroys an input.
    outside
        ``{description: folder}`` of folders the output must not be written into (e.g. a features folder, where
        every ``.npz`` is read as a feature file).
    what
        How messages call the output (``"model file"``, ``"trajectory"``).
    error
        The exception raised; :class:`avlips.errors.MediaError` by default.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    error
        The output is a folder, is an input, lies in a folder it must not, or its folder cannot be made or written.
    """
    err = _error_class(error)
    out, name = Path(path), os.fspath(path)  # messages name the output as the user gave it
    if out.is_dir():
        raise err(f"{name}: is a folder; give a file name for the {what}")
    for desc, source in (inputs or {}).items():
        if (
            isinstance(source, str | os.PathLike)
            and os.path.exists(source)
            and _same_file(os.fspath(out), os.fspath(source))
        ):
            raise err(
                f"{name}: the {what} would overwrite the {desc} {os.fspath(source)!r} it is made from; "
                "give another output name"
            )
    for desc, folder in (outside or {}).items():
        if isinstance(folder, str | os.PathLike) and os.path.isdir(folder):
            inside = Path(os.path.realpath(out)).is_relative_to(os.path.realpath(folder))
            if inside:
                raise err(
                    f"{name}: the {what} may not go into the {desc} {os.fspath(folder)!r} (everything in it "
                    "is read as input); give a path outside it"
                )
    writable_folder(out.parent, name=name, what=f"its folder {str(out.parent)!r}", error=err, create=False)
    return out


def write_json(path: str | os.PathLike[str], obj: Any, *, indent: int | None = 1, allow_nan: bool = False) -> None:
    """Write ``obj`` as JSON (one trailing newline) atomically.

    ``allow_nan=False`` (the default) refuses NaN and infinities, which are not JSON (give None instead), with a
    ValueError before anything is written.
    """
    text = json.dumps(obj, indent=indent, allow_nan=allow_nan) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def find_duplicates(ids: list[str] | tuple[str, ...]) -> list[str]:
    """The ids that occur more than once in ``ids``, sorted (empty when all are distinct)."""
    from collections import Counter

    return sorted(k for k, n in Counter(ids).items() if n > 1)
