"""Signals and processes: SIGTERM stops a command as Ctrl-C does (its files whole or absent, and it says why it
stopped), a set of renames waits for them, and worker processes end with the process that started them."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


class Terminated(KeyboardInterrupt):
    """SIGTERM was received: the command unwinds as from Ctrl-C (temporary files removed, manifests written)."""


#: The stop signals (SIGINT, SIGTERM) received within :func:`sigterm_stops`. The exception a handler raises can be
#: swallowed where the signal lands (in a ctypes callback while numba compiles, ``train`` then went on and replaced
#: the model), so the points that commit an output look here too (:func:`check_not_stopped`).
_received: list[int] = []


def stop_received() -> int | None:
    """The first stop signal received within :func:`sigterm_stops` (its number), or None."""
    return _received[0] if _received else None


def forget_stop() -> None:
    """A stop the command took as its normal end (``serve``): :func:`check_not_stopped` no longer raises it."""
    _received.clear()


def check_not_stopped() -> None:
    """Raise the exception of a stop signal received within :func:`sigterm_stops` (:class:`Terminated` for SIGTERM,
    KeyboardInterrupt for Ctrl-C), in case the one its handler raised was swallowed; not while that exception is
    being handled (an ``except`` or ``finally`` it passes through writes what the stop leaves, deliberately)."""
    sig = stop_received()
    if isinstance(sys.exc_info()[1], KeyboardInterrupt):
        return  # the stop is being handled where it was raised (extract's manifest of what was done is written)
    if sig is not None:  # (only within the block: it is cleared as the block ends)
        raise Terminated if sig == signal.SIGTERM else KeyboardInterrupt


@contextmanager
def sigterm_stops() -> Iterator[None]:
    """Within the block SIGTERM raises :class:`Terminated` in this process, unless the program handles SIGTERM
    itself; only the main thread can set a handler. A process forked inside the block keeps the default (it dies),
    so that a pool's ``terminate()`` still ends its workers. Both SIGTERM and Ctrl-C (where Python's own handler
    has it) are also recorded, for :func:`check_not_stopped`."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        yield
        return
    owner = os.getpid()
    _received.clear()

    def stop(signum: int, frame: Any) -> None:
        if os.getpid() != owner:  # a forked child: die as it would have
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        _received.append(signal.SIGTERM)
        raise Terminated

    def interrupt(signum: int, frame: Any) -> None:
        if os.getpid() == owner:
            _received.append(signal.SIGINT)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    own_sigint = signal.getsignal(signal.SIGINT) is signal.default_int_handler
    if own_sigint:
        signal.signal(signal.SIGINT, interrupt)
    try:
        yield
    finally:
        _received.clear()  # outside the block no write is held back by an old stop
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if own_sigint:
            signal.signal(signal.SIGINT, signal.default_int_handler)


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


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent_pid: int) -> None:
    """End this worker when the process that started it ends, however it ends (``kill -9`` included).

    On Linux the kernel sends SIGKILL when the parent goes (``prctl(PR_SET_PDEATHSIG)``); everywhere, a thread also
    checks once a second that the parent is still there (extraction's and evaluation's workers).
    """
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the watching thread below still ends the worker
            pass
    if os.getppid() != parent_pid:  # the parent went before the request took effect
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="avlips-watch-parent", daemon=True).start()
