"""Progress of long loops and messages beside it, on stderr, in one of three styles.

``auto`` (the default)
    A tqdm bar when stderr is a terminal; otherwise plain periodic lines (``EM 40/100 it (40%), 12.3 s``), one every
    10 % of the loop or every 5 s, and one at its end, so that a log file shows progress without carriage returns;
    none for a loop done within :data:`PLAIN_DELAY` (1 s).
``json``
    One JSON object per line, for programs that drive avlips (like Rhubarb Lip Sync's ``--machineReadable``):
    ``{"type": "progress", "stage": "EM", "done": 40, "total": 100, "unit": "it", "elapsed": 12.3}`` (``total``
    null when unknown) at the start of a loop, every percent (at most ten a second) or second, and at its end;
    :func:`message` lines as ``{"type": "log", "level": ..., "message": ...}``; the command line adds
    ``{"type": "start", ...}`` first and ``{"type": "done"}`` or ``{"type": "failure", "reason": ...}`` last.
``none``
    Nothing.

``quiet=True`` silences a loop in every style. The style is set once per process by :func:`set_style` (the
command line's ``--progress``), or by the environment variable ``AVLIPS_PROGRESS``, which processes started by
avlips inherit.

:data:`NATIVE_LOGS` keeps the log lines of native libraries (MediaPipe's TFLite and absl logging) off stderr while
it is held (by every :class:`avlips.features.face.FaceTracker`), passing everything else through.
"""

from __future__ import annotations

import atexit
import io
import json
import logging
import os
import re
import select
import sys
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")

#: The styles :func:`set_style` accepts.
STYLES = ("auto", "json", "none")
#: Environment variable holding the style (so that worker processes follow their parent).
ENV = "AVLIPS_PROGRESS"
#: Plain lines: one every 1/PLAIN_STEPS of the loop, or every PLAIN_SECONDS, whichever comes first; none for a loop
#: done within PLAIN_DELAY seconds (a log file needs no progress of what took no time).
PLAIN_STEPS = 10
PLAIN_SECONDS = 5.0
PLAIN_DELAY = 1.0
#: JSON lines: one per percent of the loop but at most one every JSON_MIN_SECONDS, and one every JSON_SECONDS when
#: the loop is slower.
JSON_SECONDS = 1.0
JSON_MIN_SECONDS = 0.1


def set_style(style: str) -> None:
    """Set the progress style of this process and of the processes it starts: ``auto``, ``json`` or ``none``."""
    if style not in STYLES:
        raise ValueError(f"unknown progress style {style!r}; use one of {', '.join(STYLES)}")
    os.environ[ENV] = style


def style() -> str:
    """The progress style in force (``auto`` unless :func:`set_style` or ``AVLIPS_PROGRESS`` says otherwise)."""
    value = os.environ.get(ENV, "auto")
    return value if value in STYLES else "auto"


class NativeLogFilter:
    """While held, what native code writes to file descriptor 2 passes through a pipe that drops its log lines.

    MediaPipe's native code writes ``INFO: Created TensorFlow Lite XNNPACK delegate for CPU.``, absl's ``WARNING: All
    log messages before absl::InitializeLog() ...`` and ``W0000 00:00:... inference_feedback_manager.cc:114] ...``
    to fd 2 when a face mesh is made and, from its own threads, after a reset and at close; no environment variable
    silences them (``GLOG_minloglevel``, ``TF_CPP_MIN_LOG_LEVEL`` and absl's flags were tried; absl reads its flags
    from a command line that mediapipe never gives it). So the filter replaces fd 2 with a pipe for as long as it is
    held and a thread copies to the real stderr everything but those lines. Python's own writes (messages, warnings,
    tracebacks, progress bars) do not take that detour: ``sys.stderr`` is swapped for :class:`DirectStderr`, which
    writes straight to the real stderr, so they stay in order with stdout. Holds nest (a count); the last release
    restores fd 2 and ``sys.stderr``, as does the exit.
    """

    #: Lines dropped: TFLite's INFO lines, absl's pre-initialisation notice, absl/glog INFO and WARNING lines.
    NOISE = re.compile(
        rb"(?:INFO: (?:Created|Initialized) TensorFlow Lite[^\n]*"
        rb"|WARNING: All log messages before absl::InitializeLog\(\) is called are written to STDERR"
        rb"|[IW]\d{4} \d\d:\d\d:\d+\.\d+ +\d+ [\w.+-]+:\d+\][^\n]*)\n"
    )
    #: An unfinished line that may be the start of one of them (held back until its end, or HOLD_SECONDS).
    START = re.compile(
        rb"(?:I(?:N(?:F(?:O(?::.*)?)?)?)?|W(?:A(?:R(?:N(?:I(?:N(?:G(?::.*)?)?)?)?)?)?)?|[IW]\d.*)\Z", re.DOTALL
    )
    HOLD_SECONDS = 0.2

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._holders = 0
        self._saved: int | None = None
        self._pump: threading.Thread | None = None
        self.terminal = False
        self._exit_hook = False
        self._at_exit: list[weakref.WeakMethod[Callable[[], object]]] = []
        self._python_stderr: Any = None  # the sys.stderr replaced by a DirectStderr, restored at the last release

    def write_direct(self, data: bytes) -> None:
        """Write ``data`` to the real stderr: the saved descriptor while held, fd 2 otherwise."""
        with self._lock:
            fd = self._saved if self._saved is not None else 2
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]

    def direct_fileno(self) -> int:
        """The descriptor of the real stderr now (for a terminal's size, or isatty)."""
        saved = self._saved
        return saved if saved is not None else 2

    @property
    def active(self) -> bool:
        """Whether fd 2 is the filter's pipe now."""
        return self._saved is not None

    def acquire(self, on_exit: Callable[[], object] | None = None) -> None:
        """Hold the filter (install it at the first hold).

        ``on_exit`` (a bound method, held weakly) is called at exit before fd 2 is restored, if the holder still
        lives: a tracker never closed is closed then, while its last native lines are still filtered.
        """
        with self._lock:
            if on_exit is not None:
                self._at_exit = [ref for ref in self._at_exit if ref() is not None]
                self._at_exit.append(weakref.WeakMethod(on_exit))
            self._holders += 1
            if self._holders > 1:
                return
            _flush_stderr()
            try:
                self.terminal = os.isatty(2)
                saved = os.dup(2)
                read_end, write_end = os.pipe()
                os.dup2(write_end, 2)
                os.close(write_end)
            except OSError:  # no fd 2 (a daemon): nothing to filter
                return
            self._saved = saved
            self._pump = threading.Thread(
                target=self._copy, args=(read_end, os.dup(saved)), daemon=True, name="avlips-native-log-filter"
            )
            self._pump.start()
            if _writes_fd2(sys.stderr):  # not when it is replaced already (captured): then it has no fd 2 to bypass
                self._python_stderr, sys.stderr = sys.stderr, DirectStderr(self, sys.stderr)
            if not self._exit_hook:
                atexit.register(self.release_all)
                self._exit_hook = True

    def release(self) -> None:
        """Give a hold back (restore fd 2 at the last)."""
        with self._lock:
            if self._holders == 0:
                return
            self._holders -= 1
            if self._holders or self._saved is None:
                return
            _flush_stderr()
            if self._python_stderr is not None:
                if isinstance(sys.stderr, DirectStderr):
                    sys.stderr = self._python_stderr
                self._python_stderr = None
            os.dup2(self._saved, 2)  # closes the pipe's write end here: the copying thread reads to its end
            os.close(self._saved)
            self._saved, pump = None, self._pump
            self._pump = None
        if pump is not None:
            pump.join(timeout=1.0)  # longer only if a child process still holds the pipe

    def release_all(self) -> None:
        """Call the holders' ``on_exit`` and restore fd 2 whatever the holds (at exit)."""
        for ref in self._at_exit:
            callback = ref()
            if callback is not None:
                try:
                    callback()
                except Exception:  # noqa: BLE001 - exiting anyway; a holder's cleanup must not stop the restore
                    pass
        self._at_exit.clear()
        with self._lock:
            self._holders = min(self._holders, 1)
        self.release()

    @classmethod
    def _copy(cls, read_end: int, out: int) -> None:
        """Copy the pipe to ``out`` without the noise lines, which native code may write in several pieces."""

        def send(data: bytes) -> None:
            view = memoryview(data)
            while view:
                view = view[os.write(out, view) :]

        held = b""  # the start of a line that may turn out to be noise, kept until its end (or a moment) comes
        try:
            while True:
                if held and not select.select([read_end], [], [], cls.HOLD_SECONDS)[0]:
                    send(held)  # nothing more came: not a native log line after all
                    held = b""
                    continue
                chunk = os.read(read_end, 1 << 16)
                if not chunk:
                    break
                data = held + chunk
                cut = max(data.rfind(b"\n"), data.rfind(b"\r")) + 1
                done, tail = data[:cut], data[cut:]
                text = cls.NOISE.sub(b"", done)
                held = tail if cls.START.match(tail) else b""
                send(text if held else text + tail)
            send(held)
        except OSError:
            pass  # the real stderr went away: nothing can be shown
        finally:
            os.close(read_end)
            os.close(out)


class DirectStderr(io.TextIOBase):
    """``sys.stderr`` while :data:`NATIVE_LOGS` is held: text written straight to the real stderr, not the pipe.

    Objects that keep it (a progress bar made meanwhile) go on working after the release: it then writes to fd 2.
    """

    def __init__(self, native: NativeLogFilter, original: Any) -> None:
        super().__init__()
        self._native = native
        self._encoding = getattr(original, "encoding", None) or "utf-8"

    @property
    def encoding(self) -> str:  # type: ignore[override]
        return self._encoding

    def write(self, text: str) -> int:
        self._native.write_direct(text.encode(self._encoding, "backslashreplace"))
        return len(text)

    def writable(self) -> bool:
        return True

    def fileno(self) -> int:
        return self._native.direct_fileno()

    def isatty(self) -> bool:
        try:
            return os.isatty(self.fileno())
        except OSError:
            return False


def _writes_fd2(stream: Any) -> bool:
    try:
        return bool(stream.fileno() == 2)
    except (AttributeError, OSError, ValueError):
        return False


def _flush_stderr() -> None:
    try:
        sys.stderr.flush()
    except (AttributeError, OSError, ValueError):
        pass


#: The process' one filter of native log lines.
NATIVE_LOGS = NativeLogFilter()


def stderr_is_terminal() -> bool:
    """Whether stderr shows on a terminal (true also while :data:`NATIVE_LOGS` holds fd 2 of a terminal)."""
    try:
        if NATIVE_LOGS.active and _writes_fd2(sys.stderr):  # the pipe: tell by the real stderr
            return NATIVE_LOGS.terminal
        return bool(sys.stderr.isatty())
    except (AttributeError, OSError, ValueError):  # replaced (captured) or closed
        return False


def emit(kind: str, **fields: Any) -> None:
    """Write one JSON event line ``{"type": kind, **fields}`` to stderr (in the ``json`` style only)."""
    if style() != "json":
        return
    line = json.dumps({"type": kind, **fields}, allow_nan=False, default=str)
    print(line, file=sys.stderr, flush=True)


def message(text: str, *, level: str = "info") -> None:
    """Write a line of text to stderr without breaking a progress bar (``tqdm.write``); a log event in ``json``."""
    current = style()
    if current == "json":
        emit("log", level=level, message=text)
    elif current == "auto":
        if "tqdm" in sys.modules:  # a bar may be drawn: write above it
            sys.modules["tqdm"].tqdm.write(text, file=sys.stderr)
        else:  # no bar was ever drawn (tqdm is imported with the first; its import costs 40 ms of start-up)
            print(text, file=sys.stderr)
        sys.stderr.flush()


class LogLines(logging.Handler):
    """Log records as :func:`message` lines (``avlips: warning: ...``; a log event in ``json``): the server's
    warnings, and aiohttp's, had reached stderr as Python's bare last-resort lines, plain text in the json style."""

    def emit(self, record: logging.LogRecord) -> None:
        level = "warning" if record.levelno >= logging.WARNING else "info"
        text = record.getMessage()
        message(text if style() == "json" else f"avlips: {level}: {text}", level=level)


#: The loggers of avlips and of the libraries whose records a command shows (:class:`LogLines`).
LOGGERS = ("avlips", "aiohttp")


def _fraction(done: int, total: int | None) -> str:
    return f" ({100 * done // total}%)" if total else ""


def _plain(iterable: Iterable[T], total: int | None, desc: str, unit: str) -> Iterator[T]:
    start = last_time = time.monotonic()
    done = last_done = 0
    label = desc or "progress"

    def line() -> None:
        count = f"{done}/{total}" if total else f"{done}"
        print(
            f"{label} {count} {unit}{_fraction(done, total)}, {time.monotonic() - start:.1f} s",
            file=sys.stderr,
            flush=True,
        )

    try:
        for item in iterable:
            yield item
            done += 1
            now = time.monotonic()
            # a tenth of the loop since the last line (not a tenth's boundary: 89 % and 90 % came one frame apart)
            step = total is not None and total > 0 and PLAIN_STEPS * (done - last_done) >= total
            if (step or now - last_time >= PLAIN_SECONDS) and now - start >= PLAIN_DELAY:
                line()
                last_time, last_done = now, done
    finally:
        if done != last_done and time.monotonic() - start >= PLAIN_DELAY:
            line()  # where the loop stopped: its end, an early stop (EM converged) or an error


def _json(iterable: Iterable[T], total: int | None, desc: str, unit: str) -> Iterator[T]:
    start = last_time = time.monotonic()
    done = last_done = 0

    def event() -> None:
        emit(
            "progress",
            stage=desc or "progress",
            done=done,
            total=total,
            unit=unit,
            elapsed=round(time.monotonic() - start, 3),
        )

    event()
    try:
        for item in iterable:
            yield item
            done += 1
            now = time.monotonic()
            step = total is not None and total > 0 and 100 * done // total > 100 * last_done // total
            if (step and now - last_time >= JSON_MIN_SECONDS) or now - last_time >= JSON_SECONDS:
                event()
                last_time, last_done = now, done
    finally:
        if done != last_done:
            event()


def progress(
    iterable: Iterable[T], *, total: int | None = None, desc: str = "", quiet: bool = False, unit: str = "it"
) -> Iterator[T]:
    """Iterate over ``iterable`` showing its progress in the style in force (see the module docstring).

    Parameters
    ----------
    iterable
        What to iterate over.
    total
        Its length, if known (taken from ``len(iterable)`` when it has one).
    desc
        The stage's name (``"EM"``, ``"extract"``).
    quiet
        Show nothing.
    unit
        What one item is (``"utt"``, ``"frame"``).
    """
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)  # type: ignore[arg-type]
    current = style()
    if quiet or current == "none":
        yield from iterable
    elif current == "json":
        yield from _json(iterable, total, desc, unit)
    elif stderr_is_terminal():
        from tqdm import tqdm

        yield from tqdm(iterable, total=total, desc=desc, unit=unit, leave=False, file=sys.stderr)
    else:
        yield from _plain(iterable, total, desc, unit)
