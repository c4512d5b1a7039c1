"""Seconds per stage of a long job, accumulated: the one stopwatch of training, extraction and the evaluation."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


class Laps:
    """Wall seconds (and optionally CPU seconds) per named stage, accumulated into plain dicts.

    ``lap(stage)`` adds the time since the previous lap (or since the start) to ``stage``; ``stage(name)`` is a
    context manager that adds the time of its block. The dicts are the caller's (reports keep them as they are).

    Parameters
    ----------
    seconds
        Where wall seconds go (a new dict when None).
    cpu
        Where CPU seconds of this process go (``time.process_time``); None: not measured.
    digits
        Rounding of the stored figures (None: full precision).
    """

    def __init__(
        self, seconds: dict[str, float] | None = None, *, cpu: dict[str, float] | None = None, digits: int | None = 3
    ) -> None:
        self.seconds = {} if seconds is None else seconds
        self.cpu = cpu
        self.digits = digits
        self._last = time.perf_counter()

    def _add(self, into: dict[str, float], stage: str, value: float) -> None:
        total = into.get(stage, 0.0) + value
        into[stage] = round(total, self.digits) if self.digits is not None else total

    def lap(self, stage: str) -> None:
        """Add the seconds since the previous lap to ``stage``."""
        now = time.perf_counter()
        self._add(self.seconds, stage, now - self._last)
        self._last = now

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Add the wall (and CPU) seconds of the block to ``name``, even when it raises."""
        start, cpu_start = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self._add(self.seconds, name, time.perf_counter() - start)
            if self.cpu is not None:
                self._add(self.cpu, name, time.process_time() - cpu_start)
