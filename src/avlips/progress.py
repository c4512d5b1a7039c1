"""Progress bars for long loops: tqdm on stderr, silent with ``quiet`` or when stderr is not a terminal."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


def progress(
    iterable: Iterable[T], *, total: int | None = None, desc: str = "", quiet: bool = False, unit: str = "it"
) -> Iterator[T]:
    """Wrap ``iterable`` in a progress bar unless ``quiet`` or stderr is not a terminal."""
    disable = quiet or not sys.stderr.isatty()
    yield from tqdm(iterable, total=total, desc=desc, disable=disable, unit=unit, leave=False, file=sys.stderr)
