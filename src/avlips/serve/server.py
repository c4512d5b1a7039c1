"""``avlips serve``: the HTTP and WebSocket server (aiohttp) of the live avatar.

Routes: ``GET /`` the page, ``GET /static/NAME`` its modules (a fixed list shipped in the package: the server reads no
other file), ``GET /health`` a JSON status, ``GET /ws`` the WebSocket of :mod:`avlips.serve.protocol`.

Each connection gets a :class:`~avlips.serve.session.Session` (its own streaming converter) driven by a worker thread
of its own, so a connection's compute (MFCC, MLPG, face tracking) never blocks the event loop or another
connection, and its messages are handled in order. Safety: the server binds to 127.0.0.1 unless told otherwise;
requests must name the server by a host it answers to (a page on another site that resolves its name to
127.0.0.1 is refused: DNS rebinding), and a browser's ``Origin`` must be the server's own or one allowed with
``--allow-origin``; message sizes, message rates, the audio's pace and concurrent connections are bounded
(:class:`~avlips.serve.protocol.Limits`), and anything beyond, or any malformed message, gets an ``error`` reply
and closes that connection only.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import ipaddress
import logging
import math
import signal
import time
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from importlib import resources
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSCloseCode, WSMsgType, web
from aiohttp.http_exceptions import HttpProcessingError

from avlips.serve.protocol import (
    AudioChunk,
    Control,
    Hello,
    Landmarks,
    ProtocolError,
    VideoFrame,
    error_message,
    json_message,
    parse_binary,
    parse_text,
)
from avlips.serve.session import LIVE_LATENCY_MS, ServeAssets, ServeSettings, Session

log = logging.getLogger("avlips.serve")

#: Camera frames waiting for the tracker beyond which new ones are dropped (the AU clock bridges short gaps).
MAX_TRACKING_BACKLOG = 2

#: The page's files, all the server ever reads from disk after start-up (package data of avlips.serve).
STATIC_FILES: dict[str, str] = {
    "index.html": "text/html",
    "app.js": "text/javascript",
    "protocol.js": "text/javascript",
    "avatar.js": "text/javascript",
    "capture.js": "text/javascript",
    "worklet.js": "text/javascript",
    "style.css": "text/css",
}

_LOOPBACK_NAMES = ("localhost", "127.0.0.1", "[::1]")


def _is_wildcard(host: str) -> bool:
    return host in ("0.0.0.0", "::", "")


def _host_port(host: str, port: int) -> str:
    h = f"[{host}]" if ":" in host and not host.startswith("[") else host
    return f"{h}:{port}"


@dataclass
class _Bucket:
    """A token bucket: ``rate`` per second on average, ``capacity`` at once."""

    rate: float
    capacity: float
    tokens: float = math.nan
    at: float = field(default_factory=time.monotonic)

    def take(self) -> bool:
        now = time.monotonic()
        if math.isnan(self.tokens):
            self.tokens = self.capacity
        self.tokens = min(self.capacity, self.tokens + (now - self.at) * self.rate)
        self.at = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class LipsServer:
    """The application's state: the shared assets, the settings, the live connections.

    Parameters
    ----------
    assets
        The model and the messages every connection gets (:meth:`ServeAssets.from_model`).
    settings
        Conversion settings and limits.
    host, port
        Where the server listens (they decide which ``Host`` and ``Origin`` it accepts).
    allow_origins
        More origins (``scheme://host:port``) whose pages may connect.
    """

    def __init__(
        self,
        assets: ServeAssets,
        settings: ServeSettings,
        *,
        host: str = "127.0.0.1",
        port: int = 8750,
        allow_origins: Iterable[str] = (),
    ) -> None:
        self.assets = assets
        self.settings = settings
        self.host = host
        self.port = port
        self.extra_origins = {o.rstrip("/").lower() for o in allow_origins}
        self.connections = 0
        self.refused = 0
        self.served = 0
        self._sockets: set[web.WebSocketResponse] = set()
        self._open: list[_Connection] = []  # in the order they came
        self.stopping = False
        self._last_shed = -math.inf

    async def close_all(self, timeout: float = 2.0) -> None:
        """Close every open WebSocket with 1001 (going away), all at once and within ``timeout`` (a close waits for
        the client's answer): the clients learn at once that the server stops, and the connections end before the
        runner's shutdown (it had waited 35 s for them). No connection is taken after this."""
        self.stopping = True

        async def close(ws: web.WebSocketResponse) -> None:
            with contextlib.suppress(Exception):
                await ws.close(code=WSCloseCode.GOING_AWAY, message=b"server stopping")

        if self._sockets:  # (not cancelled at the timeout: a close cut short would reach the client as 1006)
            await asyncio.wait([asyncio.ensure_future(close(ws)) for ws in list(self._sockets)], timeout=timeout)

    # -------------------------------------------------------------------------------------- who may connect
    def allowed_hosts(self, port: int | None = None) -> set[str]:
        """``host:port`` values of the ``Host`` header this server answers to (loopback names, the bound host)."""
        p = self.port if port is None else port
        names = set(_LOOPBACK_NAMES)
        if not _is_wildcard(self.host):
            names.add(self.host if not (":" in self.host and not self.host.startswith("[")) else f"[{self.host}]")
        return {_host_port(n, p).lower() for n in names} | {n.lower() for n in names if p == 80}

    def host_ok(self, request: web.Request) -> bool:
        if _is_wildcard(self.host):
            return True  # listening everywhere: any name of this machine (the Origin check still applies)
        return (request.host or "").lower() in self.allowed_hosts(self._port_of(request))

    def origin_ok(self, request: web.Request) -> bool:
        """A browser's Origin must be this server (as the request names it) or one allowed explicitly; clients that
        send no Origin (programs, not pages) are not subject to cross-site requests."""
        origin = request.headers.get("Origin")
        if origin is None:
            return True
        origin = origin.rstrip("/").lower()
        if origin in self.extra_origins:
            return True
        parts = urlsplit(origin)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            return False
        return parts.netloc == (request.host or "").lower() and self.host_ok(request)

    def _port_of(self, request: web.Request) -> int:
        # behind the test client or an ephemeral port, the port actually bound
        sock = request.transport.get_extra_info("sockname") if request.transport is not None else None
        return int(sock[1]) if sock else self.port

    # ------------------------------------------------------------------------------------------------- routes
    async def index(self, request: web.Request) -> web.StreamResponse:
        return await self.static(request, "index.html")

    async def static(self, request: web.Request, name: str | None = None) -> web.StreamResponse:
        if not self.host_ok(request):
            raise web.HTTPForbidden(text="this server answers to localhost only (see --host)")
        name = name or request.match_info["name"]
        if name not in STATIC_FILES:
            raise web.HTTPNotFound()
        body = resources.files("avlips.serve").joinpath("static", name).read_bytes()
        return web.Response(
            body=body,
            content_type=STATIC_FILES[name],
            headers={"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"},
        )

    async def health(self, request: web.Request) -> web.Response:
        if not self.host_ok(request):
            raise web.HTTPForbidden(text="this server answers to localhost only (see --host)")
        return web.json_response(
            {"ok": True, "connections": self.connections, "served": self.served, "refused": self.refused}
        )

    async def websocket(self, request: web.Request) -> web.StreamResponse:
        if not self.host_ok(request):
            self.refused += 1
            raise web.HTTPForbidden(text="this server answers to localhost only (see --host)")
        if not self.origin_ok(request):
            self.refused += 1
            log.warning("refused a connection from origin %s", request.headers.get("Origin"))
            raise web.HTTPForbidden(text="origin not allowed (see --allow-origin)")
        limits = self.settings.limits
        # the WebSocket layer itself refuses (close 1009, no reply) what is far beyond any message's limit; between
        # a kind's limit and that, the protocol replies with an error first
        ws = web.WebSocketResponse(max_msg_size=2 * limits.max_message_bytes, compress=False, heartbeat=30.0)
        await ws.prepare(request)
        if self.stopping:
            await ws.close(code=WSCloseCode.GOING_AWAY, message=b"server stopping")
            return ws
        if self.connections >= limits.max_connections:
            self.refused += 1
            await _refuse(ws, ProtocolError("busy", f"the server serves {limits.max_connections} connections at once; "
                                            "try again later"))  # fmt: skip
            return ws
        self.connections += 1
        self.served += 1
        self._sockets.add(ws)
        connection = _Connection(self, ws)
        self._open.append(connection)
        try:
            await connection.run()
        finally:
            self.connections -= 1
            self._sockets.discard(ws)
            self._open.remove(connection)
        return ws

    def overloaded(self, connection: _Connection, lag_s: float) -> bool:
        """``connection``'s conversion is ``lag_s`` behind its audio, beyond the limit: whether it must close now.

        The connections share the cores and fall behind together, so closing each as it crosses the limit closed
        them all at once (eight real-time clients on two cores). Instead one connection goes at a time, the newest
        (``connection`` itself, or another, shed), and the others are given :data:`SHED_GRACE_S` to catch up before
        the next goes, and none goes while the one reporting is catching up (its lag lower than a grace period
        before: its backlog drains); one :data:`SHED_CAP` times the limit behind goes regardless.
        """
        if lag_s > SHED_CAP * self.settings.limits.max_queue_s:
            return True
        now = time.monotonic()
        mark = connection.lag_mark  # its lag a grace period ago: is it still falling behind, or catching up?
        if mark is None or now - mark[0] >= SHED_GRACE_S:
            if mark is not None:
                connection.lag_growing = lag_s > mark[1] + SHED_GROWTH * self.settings.limits.max_queue_s
            connection.lag_mark = (now, lag_s)
        if not connection.lag_growing or now - self._last_shed < SHED_GRACE_S:
            return False  # catching up its backlog, or the last one shed is still taking effect
        self._last_shed = now
        going = [c for c in self._open if c.failed is None]  # (one shed stays open until its close is answered)
        newest = going[-1] if going else connection
        if newest is connection:
            return True
        newest.shed(
            ProtocolError(
                "overloaded",
                f"the server cannot keep up with {len(going)} connections: the newest "
                "is closed so that the others keep up",
            )  # fmt: skip
        )
        return False

    def app(self) -> web.Application:
        """The aiohttp application."""
        app = web.Application(client_max_size=64 * 1024)
        app.add_routes(
            [
                web.get("/", self.index),
                web.get("/health", self.health),
                web.get("/ws", self.websocket),
                web.get("/static/{name}", self.static),
            ]
        )
        return app


async def _refuse(ws: web.WebSocketResponse, exc: ProtocolError) -> None:
    with contextlib.suppress(ConnectionError, RuntimeError):
        await ws.send_str(error_message(exc.code, str(exc)))
    await ws.close(code=exc.close_code, message=exc.code.encode())


#: Seconds the other connections are given to catch up after the newest was shed for load (:meth:`overloaded`).
SHED_GRACE_S = 1.0
#: A connection this many times the queue limit behind is closed whatever the others do.
SHED_CAP = 3.0
#: How much (in queue limits) a connection's lag must grow over a grace period for it to count as falling behind.
SHED_GROWTH = 0.1


class _Connection:
    """One WebSocket: reads and checks messages in the event loop, converts them in its own thread, in order."""

    def __init__(self, server: LipsServer, ws: web.WebSocketResponse) -> None:
        self.server = server
        self.ws = ws
        self.limits = server.settings.limits
        self.loop = asyncio.get_running_loop()
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="avlips-serve")
        # face tracking in a thread of its own: a camera frame (10-30 ms to track) never holds up an audio chunk
        self.tracker_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="avlips-track")
        self.tracking = 0
        self.pipelines: set[asyncio.Future[None]] = set()
        self.session: Session | None = None
        self.outbox: asyncio.Queue[asyncio.Future[list[str]] | None] = asyncio.Queue()
        self.messages = _Bucket(self.limits.max_messages_per_s, self.limits.max_messages_per_s * self.limits.burst_s)
        self.frames = _Bucket(self.limits.max_video_fps, self.limits.max_video_fps * self.limits.burst_s)
        self.first_audio: float | None = None
        self.received_s = 0.0
        self.failed: ProtocolError | None = None
        self.lag_mark: tuple[float, float] | None = None  # (time, lag) of its overload, for LipsServer.overloaded
        self.lag_growing = True

    def shed(self, exc: ProtocolError) -> None:
        """Close this connection for the server's load (from another connection's handler, in the event loop)."""
        if self.failed is None:
            self.failed = exc
            log.warning("shedding a connection: %s", exc)
            self.pipelines.add(asyncio.ensure_future(_refuse(self.ws, exc)))

    async def run(self) -> None:
        sender = asyncio.create_task(self._send_loop())
        try:
            await self._read_loop()
        except ProtocolError as exc:
            self.failed = exc
        finally:
            await self.outbox.put(None)
            with contextlib.suppress(Exception):
                await sender
            if self.failed is not None and not self.ws.closed:
                log.info("closing a connection: %s: %s", self.failed.code, self.failed)
                await _refuse(self.ws, self.failed)
            for task in list(self.pipelines):
                task.cancel()
            # the tracker is closed with the session: after the frame being tracked, if any
            await self.loop.run_in_executor(None, self.tracker_pool.shutdown)
            if self.session is not None:
                with contextlib.suppress(Exception):
                    await self.loop.run_in_executor(self.pool, self.session.close)
            self.pool.shutdown(wait=False)
            if not self.ws.closed:
                await self.ws.close()

    async def _receive(self, timeout: float | None = None) -> Any:
        msg = await self.ws.receive(timeout=timeout)
        if msg.type in (WSMsgType.CLOSE, WSMsgType.CLOSING, WSMsgType.CLOSED):
            return None
        if msg.type == WSMsgType.ERROR:
            raise ProtocolError("too_large" if self.ws.close_code == WSCloseCode.MESSAGE_TOO_BIG else "bad_message",
                                f"the connection failed: {msg.data}")  # fmt: skip
        if not self.messages.take():
            raise ProtocolError("rate_limit", f"more than {self.limits.max_messages_per_s:g} messages a second")
        if msg.type == WSMsgType.TEXT:
            return parse_text(msg.data, self.limits)
        if msg.type == WSMsgType.BINARY:
            return parse_binary(msg.data, self.limits)
        raise ProtocolError("unsupported", f"unexpected WebSocket message type {msg.type}")

    async def _read_loop(self) -> None:
        try:
            first = await self._receive(timeout=self.limits.hello_timeout_s)
        except TimeoutError:
            raise ProtocolError("timeout", f"no hello within {self.limits.hello_timeout_s:g} s") from None
        if first is None:
            return
        if not isinstance(first, Hello):
            raise ProtocolError("bad_message", "the first message must be a hello")
        hello = first
        self.session = await self._call(Session, self.server.assets, self.server.settings, hello)
        await self._call(self.session.warm_up)
        await self.ws.send_str(self.session.info.message())
        if hello.assets:
            await self.ws.send_bytes(self.server.assets.basis)
            await self.ws.send_bytes(self.server.assets.avatar)
        session = self.session
        idle = self.limits.idle_timeout_s
        last_media = time.monotonic()
        while True:
            if self.failed is not None:  # the conversion of an earlier message failed
                return
            try:
                item = await self._receive(timeout=max(last_media + idle - time.monotonic(), 0.001))
            except TimeoutError:
                raise ProtocolError("timeout", f"no audio or camera frame for {idle:g} s") from None
            if item is None:
                return
            received = time.perf_counter()
            if isinstance(item, AudioChunk | VideoFrame | Landmarks):
                last_media = time.monotonic()
            if isinstance(item, AudioChunk):
                self._check_pace(item, session, hello)
                await self._submit(session.audio, item, received, queued=item.samples.size / hello.sample_rate)
            elif isinstance(item, VideoFrame | Landmarks):
                if not self.frames.take():
                    raise ProtocolError("rate_limit", f"more than {self.limits.max_video_fps:g} camera frames a second")
                if isinstance(item, Landmarks):
                    await self._submit(session.landmarks, item, received)
                elif self.tracking >= MAX_TRACKING_BACKLOG:
                    session.video_dropped += 1  # the tracker is behind: a lost frame is a short gap in the AUs
                else:
                    self._start_tracking(session, item, received)
            elif isinstance(item, Control):
                if item.type == "ping":
                    await self.ws.send_str(json_message("pong", id=item.id, server_ms=time.time() * 1000.0))
                elif item.type == "end_video":
                    await self._tracked()
                    await self._submit(session.end_video)
                else:  # end: the last frames, then close
                    await self._tracked()
                    await self._submit(session.end, received)
                    return
            else:
                raise ProtocolError("bad_message", "hello may be sent once only")

    def _check_pace(self, chunk: AudioChunk, session: Session, hello: Hello) -> None:
        now = time.monotonic()
        if self.first_audio is None:
            self.first_audio = now
        self.received_s += chunk.samples.size / hello.sample_rate  # counted here: the session counts when converted
        ahead = self.received_s - (now - self.first_audio)
        if ahead > self.limits.max_audio_ahead_s:
            raise ProtocolError(
                "rate_limit",
                f"the audio runs {ahead:.1f} s ahead of the wall clock (at most {self.limits.max_audio_ahead_s:g} s): "
                "send it at the pace it is captured",
            )
        if session.queued_s > self.limits.max_queue_s and self.server.overloaded(self, session.queued_s):
            raise ProtocolError(
                "overloaded", f"the conversion is {session.queued_s:.1f} s behind the audio received: the server "
                "cannot keep up (too many connections for its cores?)"
            )  # fmt: skip

    def _start_tracking(self, session: Session, frame: VideoFrame, received: float) -> None:
        """Track a camera frame in the tracking thread, then add its landmarks in the conversion thread (in order:
        both threads take their work first come, first served)."""
        self.tracking += 1

        async def pipeline() -> None:
            try:
                marks = await self.loop.run_in_executor(self.tracker_pool, session.track, frame)
            except ProtocolError as exc:
                self.failed = self.failed or exc
                await self.outbox.put(None)  # stop sending; the reader sees the failure at its next message
                await _refuse(self.ws, exc)
                return
            finally:
                self.tracking -= 1
            if marks is not None and self.failed is None:
                await self._submit(lambda: session.landmarks(marks, received, checked=True))

        task = asyncio.ensure_future(pipeline())
        self.pipelines.add(task)
        task.add_done_callback(self.pipelines.discard)

    async def _tracked(self) -> None:
        """Wait for the camera frames being tracked (before end_video or end, which they must precede)."""
        if self.pipelines:
            await asyncio.gather(*list(self.pipelines), return_exceptions=True)

    async def _call(self, fn: Any, *args: Any) -> Any:
        return await self.loop.run_in_executor(self.pool, fn, *args)

    async def _submit(self, fn: Any, *args: Any, queued: float = 0.0) -> None:
        assert self.session is not None
        session = self.session
        session.queued_s += queued

        def work() -> list[str]:
            try:
                # a connection closed (shed for load, or failed) converts nothing more of what it had queued: its
                # backlog would take the cores the others need to catch up
                return [] if self.failed is not None else list(fn(*args))
            finally:
                session.queued_s -= queued

        await self.outbox.put(self.loop.run_in_executor(self.pool, work))

    async def _send_loop(self) -> None:
        while True:
            fut = await self.outbox.get()
            if fut is None:
                return
            try:
                out = await fut
            except ProtocolError as exc:
                self.failed = exc
                # a message after the failing one may still be waiting for the reader: close ends the read
                await _refuse(self.ws, exc)
                return
            except Exception as exc:  # noqa: BLE001 - a bug in one connection must not take the server down
                log.exception("a connection failed")
                self.failed = ProtocolError("internal", f"internal error: {type(exc).__name__}")
                await _refuse(self.ws, self.failed)
                return
            for text in out:
                if self.ws.closed:
                    return
                await self.ws.send_str(text)


def check_bind(host: str, *, public: bool) -> None:
    """Refuse to listen beyond this machine unless asked (``--public``).

    Raises
    ------
    AvlipsError
        A host that is not a loopback address or ``localhost``.
    """
    from avlips.errors import OptionsError

    if host == "localhost":
        return
    try:
        loopback = ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        loopback = False
    if not loopback and not public:
        raise OptionsError(
            f"--host {host}: the server would accept connections from other machines; add --public to mean it"
        )


class _BadRequestsInOneLine(logging.Filter):
    """aiohttp logs every malformed HTTP request (a bad chunk size, an over-long line: anyone's to send) with its
    traceback, though it has answered 400: one line says it, without the traceback."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, HttpProcessingError):
            reason = str(getattr(exc, "message", "") or exc).strip().splitlines()[0]
            record.msg, record.args = f"{record.getMessage()}: refused ({type(exc).__name__}: {reason})", ()
            record.exc_info = record.exc_text = None
            record.levelno, record.levelname = logging.WARNING, "WARNING"
        return True


_BAD_REQUESTS = _BadRequestsInOneLine()


#: Seconds a connection may stay idle before its request is whole (or between requests) before the server closes it.
#: aiohttp's default is an hour, so clients that open connections and send nothing, or half a request, held sockets
#: and file descriptors for that long. A websocket, once open, is a running request and is not idle in this sense.
IDLE_TIMEOUT_S = 30.0


async def start(server: LipsServer, host: str, port: int, *, idle_timeout: float = IDLE_TIMEOUT_S) -> web.AppRunner:
    """Start listening; returns the runner (``await runner.cleanup()`` stops it). ``port`` 0 picks a free port,
    written back to ``server.port``. Connections idle for ``idle_timeout`` seconds outside a request are closed."""
    aiohttp_server_log = logging.getLogger("aiohttp.server")
    if _BAD_REQUESTS not in aiohttp_server_log.filters:
        aiohttp_server_log.addFilter(_BAD_REQUESTS)
    runner = web.AppRunner(server.app(), access_log=None, handle_signals=False, keepalive_timeout=idle_timeout)
    await runner.setup()
    site = web.TCPSite(runner, host, port, reuse_address=True)
    await site.start()
    sockets = [s for s in getattr(site._server, "sockets", []) or []]  # the bound port (port 0: the OS's choice)
    if sockets:
        server.port = int(sockets[0].getsockname()[1])
    return runner


def live_converter(model: Any, settings: ServeSettings) -> tuple[ServeSettings, str | None]:
    """The settings with the converter a live server uses, and a note where it is not the model's default.

    With no converter chosen, the model's default serves unless its algorithmic latency from speech exceeds
    :data:`~avlips.serve.session.LIVE_LATENCY_MS` and the model also holds the GMM: then the GMM serves (a
    microphone's lips 360 ms late are of no use to a call), and the note says so and how to have the other.
    """
    from avlips.streaming.converter import StreamingConverter

    if settings.converter is not None or getattr(model, "gmm", None) is None:
        return settings, None
    default = StreamingConverter(model, "speech", lookahead_ms=settings.lookahead_ms, past_ms=settings.past_ms)
    latency = default.algorithmic_latency * 1000.0
    default.close()
    if default.converter == "gmm" or latency <= LIVE_LATENCY_MS:
        return settings, None
    note = (
        f"the GMM serves: the model's {default.converter} converter reads {latency:.0f} ms of speech ahead (over "
        f"{LIVE_LATENCY_MS:.0f} ms); --converter {default.converter} to serve it anyway, or train with "
        "--neural-lookahead-ms 20 for a neural converter that streams at 80 ms"
    )
    return dataclasses.replace(settings, converter="gmm"), note


def serve(
    model: Any,
    *,
    host: str = "127.0.0.1",
    port: int = 8750,
    settings: ServeSettings | None = None,
    avatar: str | None = None,
    allow_origins: Iterable[str] = (),
    public: bool = False,
    on_ready: Any = None,
) -> str | None:
    """Serve ``model`` until interrupted (the ``avlips serve`` command); returns the name of the signal that stopped
    it (``"SIGINT"``, ``"SIGTERM"``), a clean shutdown: the connections are closed and the port released.

    Parameters
    ----------
    model
        A :class:`~avlips.model.io.LipsModel` or a model file's path.
    host, port
        Where to listen (127.0.0.1 by default: this machine only; another host needs ``public``).
    settings
        Converter and limits.
    avatar
        A portrait (image file) to draw the mouth on; default the model's reference face.
    allow_origins
        Other origins whose pages may connect.
    public
        Allow a host other than a loopback address.
    on_ready
        Called with the URL and a dict of what the server converts with (``converter``,
        ``algorithmic_latency_ms`` of speech, ``avatar``, and a ``note`` where the converter is not the model's
        default: :func:`live_converter`) once listening.

    Raises
    ------
    AvlipsError
        An unreadable model, a model without eigenlips, an avatar without a face, a host refused by
        :func:`check_bind`, a port in use.
    """
    import os

    from avlips.errors import AvlipsError
    from avlips.model.io import LipsModel
    from avlips.streaming.converter import StreamingConverter, gv_stream_note

    check_bind(host, public=public)
    settings = settings or ServeSettings()
    # the page draws the eigenlips mouth: the model's sample library is left unread
    lips_model = LipsModel.load(model, samples=False) if isinstance(model, str | os.PathLike) else model
    settings, note = live_converter(lips_model, settings)
    gv_note = gv_stream_note(lips_model)
    note = "; ".join(n for n in (note, gv_note) if n) or None
    assets = ServeAssets.from_model(lips_model, avatar=avatar)
    server = LipsServer(assets, settings, host=host, port=port, allow_origins=allow_origins)
    with StreamingConverter(lips_model, "speech", lookahead_ms=settings.lookahead_ms, past_ms=settings.past_ms,
                            converter=settings.converter) as probe:  # fmt: skip
        info = {"converter": probe.converter, "algorithmic_latency_ms": round(probe.algorithmic_latency * 1000.0, 1),
                "note": note}  # fmt: skip

    async def main() -> None:
        try:
            runner = await start(server, host, port)
        except OSError as exc:
            raise AvlipsError(f"cannot listen on {_host_port(host, port)}: {exc.strerror or exc}") from None
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()

        def stopped_by(sig: signal.Signals) -> None:
            stopped.append(sig.name)
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):  # Ctrl-C and a service manager's stop: a clean shutdown
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, stopped_by, sig)
        try:
            url = f"http://{_host_port('127.0.0.1' if _is_wildcard(host) else host, server.port)}/"
            if on_ready is not None:
                on_ready(url, info)
            await stop.wait()
        finally:
            await server.close_all()
            await runner.cleanup()

    stopped: list[str] = []
    asyncio.run(main())
    return stopped[0] if stopped else None
