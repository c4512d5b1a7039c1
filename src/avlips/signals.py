"""SIGTERM stops a command as Ctrl-C does: its files are left whole or not at all, and it says why it stopped."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


class Terminated(KeyboardInterrupt):
    """SIGTERM was received: the command unwinds as from Ctrl-C (temporary files removed, manifests written)."""


@contextmanager
def sigterm_stops() -> Iterator[None]:
    """Within the block SIGTERM raises :class:`Terminated` in this process, unless the program handles SIGTERM
    itself; only the main thread can set a handler. A process forked inside the block keeps the default (it dies),
    so that a pool's ``terminate()`` still ends its workers."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        yield
        return
    owner = os.getpid()

    def stop(signum: int, frame: Any) -> None:
        if os.getpid() != owner:  # a forked child: die as it would have
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        raise Terminated

    signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextmanager
def signals_held() -> Iterator[None]:
    """Within the block Ctrl-C and SIGTERM wait: they take effect, as they would have, when it ends (a set of
    renames is never left half done). Python runs signal handlers in the main thread only, so a handler that
    records the signal defers it whichever thread the system delivered it to (a thread mask would not: BLAS's
    threads still take it). Outside the main thread the block runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    held = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.signal(s, lambda signum, frame: pending.append(signum)) for s in held}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if pending:
            signal.raise_signal(pending[0])  # to the handler it would have met
