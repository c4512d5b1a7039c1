"""Zip archives that lie about their members' sizes: the crafted files of the bad-input tests (a small archive whose
directory declares gigabytes must be refused before anything is allocated)."""

from __future__ import annotations

import struct
from pathlib import Path


def declare_sizes(path: Path, declare: dict[str, int]) -> Path:
    """Rewrite ``path`` so that its local headers and central directory state ``declare[name]`` as the uncompressed
    size of each named member (the data are left as they are)."""
    raw = bytearray(path.read_bytes())
    for name, size in declare.items():
        for sig, size_at, name_len_at, name_at in ((b"PK\x03\x04", 22, 26, 30), (b"PK\x01\x02", 24, 28, 46)):
            pos = raw.find(sig)
            while pos >= 0:
                (n,) = struct.unpack("<H", raw[pos + name_len_at : pos + name_len_at + 2])
                if raw[pos + name_at : pos + name_at + n] == name.encode():
                    raw[pos + size_at : pos + size_at + 4] = struct.pack("<L", size)
                pos = raw.find(sig, pos + 4)
    path.write_bytes(bytes(raw))
    return path
