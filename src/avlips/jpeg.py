"""A JPEG's image size, read from its frame header before it is decoded.

A small file may declare a huge image: a camera frame sent to ``serve``, or a sample of a crafted model's library,
of a few kilobytes could decode to gigabytes. Both read the header first and refuse a size they do not expect.
"""

from __future__ import annotations

__all__ = ["jpeg_header_size"]

#: The start-of-frame markers (baseline, progressive, lossless, arithmetic-coded...): they carry the image size.
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_header_size(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """``(width, height)`` of the JPEG ``data`` from its frame header; ValueError saying why where there is none."""
    data = bytes(data)  # (the frame header may follow large ICC or EXIF segments: read as far as it takes)
    if len(data) < 4 or data[0] != 0xFF or data[1] != 0xD8:
        raise ValueError("the payload is not a JPEG (no start-of-image marker)")
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise ValueError("a damaged JPEG (a marker was expected)")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if length < 2:
            break
        if marker in _SOF:
            if i + 9 > len(data):
                break
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            if width == 0 or height == 0:
                break
            return width, height
        if marker in (0xDA, 0xD9):  # scan data or the end before any frame header
            break
        i += 2 + length
    raise ValueError("a JPEG without a readable frame header")
