"""The WebSocket protocol of ``avlips serve``, version 1: message layouts, their parsing and their encoding.

Pure functions on bytes and strings (no network, no files): the server, the page (``static/protocol.js``, the same
layouts in JavaScript), the example client and the tests all go through these definitions.

Connection
----------
The client opens ``ws://HOST:PORT/ws``. A browser's ``Origin`` must be the server's own (or one given with
``--allow-origin``). The first message must be ``hello``; the server answers ``ready``, then (unless the hello asked
``"assets": false``) one ``basis`` and one ``avatar`` binary message. From then on the client streams ``audio`` (and
optionally ``video`` or ``landmarks``) binary messages and the server streams ``frames`` text messages back.
``end`` flushes: the server sends the last frames, then ``end``, and closes (1000).

Text messages (UTF-8 JSON objects, at most ``Limits.max_text_bytes``), client to server
    ``{"type": "hello", "version": 1, "sample_rate": 48000, "mode": "speech", "video_fps": 25,
    "frame_rate": 200, "assets": true, "client": "name"}``: ``version`` and ``sample_rate`` (the PCM's rate,
    8000-192000 Hz: any rate, resampled to the model's) are required; ``mode`` (``speech``, ``au``, ``speech+au``)
    defaults to ``speech``; ``video_fps`` (1-60) is the camera's nominal rate, with which frames wait for the video
    in the AU modes; ``frame_rate`` (a divisor of the model's 200: 200, 100, 50, 40, 25, 20, 10) thins the frames
    sent; ``assets`` asks for the eigenlips basis and the avatar.
    ``{"type": "end_video"}``: no more camera frames (the lips stop waiting for them); ``{"type": "end"}``: the
    audio has ended; ``{"type": "ping", "id": any}``: answered with ``pong`` (the same ``id`` and ``server_ms``).

Binary messages, client to server (little-endian; a 16-byte header, then the payload)
    ``audio``: ``u8 kind = 1``, ``u8 format`` (1 = float32 in [-1, 1], 2 = int16), ``u16 0``, ``u32 seq``,
    ``f64 capture_ms`` (the client's clock when the chunk's last sample was captured; NaN when unknown), then mono
    samples at the hello's rate. At most ``Limits.max_audio_bytes``.
    ``video``: ``u8 kind = 2``, ``u8 format`` (1 = JPEG), ``u16 0``, ``u32 seq``, ``f64 t`` (seconds on the audio
    clock: the time of the sample captured with the frame, i.e. samples sent before it / sample rate), then the
    JPEG (at most ``Limits.max_video_bytes`` and ``Limits.max_video_pixels``).
    ``landmarks``: ``u8 kind = 3``, ``u8 0``, ``u16 n``, ``u32 seq``, ``f64 t``, then ``n`` x 3 float32 (x, y, z in
    pixels, MediaPipe Face Mesh order, n = 468 or 478); ``n = 0``: no face in that frame.

Text messages, server to client
    ``ready``: ``version``, ``session`` (an id), ``mode``, ``converter``, ``sample_rate`` (the model's),
    ``frame_rate`` (of the frames sent), ``n_components``, ``algorithmic_latency_ms``, ``lookahead_ms``,
    ``limits`` (what this server refuses beyond), ``fields`` (the optional per-frame fields this model fills: a
    subset of ``OPTIONAL_FIELDS``).
    ``frames``: ``seq`` (counts the frames messages), ``times`` (``k`` frame centres, seconds on the audio clock),
    ``lips`` (``k`` x ``n_components`` PCA coefficients), ``au`` (``k`` x 4 lip AUs that drove each frame, or
    null), ``latency`` (``algorithmic_ms``: the converter's fixed look-ahead and input reach, ``resampler_ms``:
    the delay of the server's resampling, ``processing_ms``: server time from the arrival of the message that
    released these frames to their sending, ``input_seq``, ``input_end`` (seconds of audio received then) and
    ``capture_ms`` (the ``audio`` message's own stamp, echoed: the client's end-to-end latency of frame ``t`` is
    ``now - (capture_ms - 1000 * (input_end - t))``)). Optional fields, present only when the model provides them
    (:data:`OPTIONAL_FIELDS`; ``ready``'s ``fields`` lists them): with a lip-shape target and its calibration,
    ``arkit`` (``k`` x 27 ARKit mouth blendshape weights in [0, 1], in the order of ``ready``'s ``arkit_names``),
    ``visemes`` (``k`` x 15 Oculus viseme weights, ``ready``'s ``viseme_names``) and ``au_predicted`` (``k`` x 4
    lip AUs measured on the converted shape) (:func:`avlips.avatar.frame_fields`).
    ``stats`` (about once a second): ``audio_s`` received, ``frames`` sent, ``cpu_s`` (the connection's compute
    thread's CPU time), ``cpu_share`` (of one core, over the last interval), ``queue_s`` (audio waiting).
    ``pong``; ``end`` (``frames``: the total sent); ``error`` (``code``, ``message``), after which the server closes
    that connection with the WebSocket close code of :data:`CLOSE_CODES`.

Server to client, binary (``u8 kind``, ``u8 0``, ``u16 0``, ``u32 header_bytes``, a JSON header padded with spaces
to a multiple of 4 bytes, then the payload)
    ``basis`` (kind 0x81): header ``{"crop": [h, w, 3], "n_components": K, "dtype": "float32"}``; payload the
    eigenlips mean (h*w*3 float32, RGB in [0, 255]) then the K components (K*h*w*3 float32, row-major): a mouth is
    ``mean + lips @ components`` reshaped to ``(h, w, 3)``.
    ``avatar`` (kind 0x82): header ``{"width", "height", "format": "png", "crop_to_frame": 2x3 affine (crop pixel
    -> avatar pixel), "mask": {"inner", "outer"}}`` (the feathered elliptical blend of :func:`avlips.render.
    feathered_mask`); payload the still image.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from avlips.errors import AvlipsError
from avlips.features.face import MAX_FRAME_SIDE
from avlips.modes import MODES

PROTOCOL_VERSION = 1

#: Binary message kinds.
KIND_AUDIO, KIND_VIDEO, KIND_LANDMARKS = 1, 2, 3
KIND_BASIS, KIND_AVATAR = 0x81, 0x82
#: Audio sample formats.
FORMAT_FLOAT32, FORMAT_INT16 = 1, 2
FORMAT_JPEG = 1

#: Per-frame fields beside ``times``/``lips``/``au`` that a model may provide; the place where the ARKit weights and
#: visemes of a lip-shape model go (see :func:`frames_message`). A ``ready`` message lists those a model fills.
OPTIONAL_FIELDS = ("arkit", "visemes", "au_predicted")

#: The header of every client binary message: kind, format (landmarks: 0), u16 (landmarks: n), seq, f64.
_HEADER = struct.Struct("<BBHId")
HEADER_BYTES = _HEADER.size  # 16
_ASSET = struct.Struct("<BBHI")

#: Frame rates a client may ask for: the model's 200 fps divided by a whole number.
FRAME_RATES = (200, 100, 50, 40, 25, 20, 10)

#: error code -> WebSocket close code sent after the error message.
CLOSE_CODES: dict[str, int] = {
    "bad_message": 1008,  # policy violation: malformed, out of order, or out of range
    "unsupported": 1003,  # a kind or format this version does not read
    "unsupported_version": 1002,
    "too_large": 1009,
    "rate_limit": 1008,
    "overloaded": 1013,  # try again later: the compute cannot keep up
    "busy": 1013,  # too many connections
    "timeout": 1008,
    "model": 1011,  # the model cannot serve what was asked (e.g. its mode)
    "internal": 1011,
}


class ProtocolError(AvlipsError):
    """A message that breaks the protocol or its limits: ``code`` (a key of :data:`CLOSE_CODES`) says which."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code if code in CLOSE_CODES else "bad_message"

    @property
    def close_code(self) -> int:
        return CLOSE_CODES[self.code]


@dataclass(frozen=True)
class Limits:
    """What the server accepts; beyond it a message is refused (an ``error`` reply, then that connection closes).

    Attributes
    ----------
    max_text_bytes, max_audio_bytes, max_video_bytes
        Largest text message, ``audio`` message and ``video`` message (header included).
    max_video_pixels
        Largest camera frame (width x height), read from the JPEG header before decoding.
    max_messages_per_s
        Messages per second per connection, averaged over ``burst_s`` (a token bucket).
    max_video_fps
        Camera frames per second per connection (same bucket rule).
    max_audio_ahead_s
        How far the audio received may run ahead of the wall clock since its first chunk: a live source cannot,
        so a client sending faster is refused (a file must be paced).
    max_queue_s
        Audio received but not yet converted: beyond it the compute cannot keep up (``overloaded``).
    max_connections
        Concurrent WebSocket connections; one more is refused with ``busy``. Each takes about a quarter of a core
        (the GMM, the lip shape's ARKit weights and visemes, resampling from 48 kHz) and the conversions share one
        interpreter: on the 2-core machine of the README, 3 real-time clients keep up (latency p99 0.2-0.35 s), 4
        do not (two are shed) (``benchmarks/serve.py MODEL clients --connections N``).
    hello_timeout_s
        Time a client has to send its hello.
    idle_timeout_s
        Time after the hello (or the last audio or camera frame) without any, after which the connection is closed
        (``timeout``): a client that sends nothing would hold its slot for ever (a microphone sends silence).
    """

    max_text_bytes: int = 16 * 1024
    max_audio_bytes: int = HEADER_BYTES + 4 * 96_000  # 2 s of float32 at 48 kHz
    max_video_bytes: int = 1024 * 1024
    max_video_pixels: int = 1920 * 1080
    max_messages_per_s: float = 1000.0
    max_video_fps: float = 60.0
    burst_s: float = 2.0
    max_audio_ahead_s: float = 2.0
    max_queue_s: float = 2.0
    max_connections: int = 3
    hello_timeout_s: float = 10.0
    idle_timeout_s: float = 30.0

    @property
    def max_message_bytes(self) -> int:
        """The largest message of any kind (the WebSocket layer refuses anything above twice this outright)."""
        return max(self.max_text_bytes, self.max_audio_bytes, self.max_video_bytes)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ------------------------------------------------------------------------------------------- client messages


@dataclass(frozen=True)
class Hello:
    """The first message: what the client sends and wants."""

    version: int
    sample_rate: int
    mode: str = "speech"
    video_fps: float = 25.0
    frame_rate: int = 200
    assets: bool = True
    client: str = ""


@dataclass(frozen=True)
class Control:
    """``end_video``, ``end`` or ``ping`` (with its ``id``)."""

    type: str
    id: Any = None


@dataclass(frozen=True)
class AudioChunk:
    seq: int
    capture_ms: float
    samples: np.ndarray  # float32 (n,)


@dataclass(frozen=True)
class VideoFrame:
    seq: int
    t: float
    jpeg: bytes
    width: int
    height: int


@dataclass(frozen=True)
class Landmarks:
    seq: int
    t: float
    points: np.ndarray | None  # (n, 3) float64 or None (no face)


ClientMessage = Hello | Control | AudioChunk | VideoFrame | Landmarks

_HELLO_KEYS = {"type", "version", "sample_rate", "mode", "video_fps", "frame_rate", "assets", "client"}


def _number(obj: dict[str, Any], key: str, low: float, high: float, default: float | None = None) -> float:
    value = obj.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ProtocolError("bad_message", f"hello: {key!r} must be a number from {low:g} to {high:g}, got {value!r}")
    if not low <= value <= high:
        raise ProtocolError("bad_message", f"hello: {key!r} must be from {low:g} to {high:g}, got {value!r}")
    return float(value)


def parse_text(text: str, limits: Limits = Limits()) -> Hello | Control:
    """Parse a text message (``hello``, ``end_video``, ``end``, ``ping``).

    Raises
    ------
    ProtocolError
        Not JSON, not an object, an unknown type, a missing or out-of-range field, or too long.
    """
    if len(text) > limits.max_text_bytes or len(text.encode("utf-8", "replace")) > limits.max_text_bytes:
        raise ProtocolError("too_large", f"text messages are at most {limits.max_text_bytes} bytes")
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise ProtocolError("bad_message", f"a text message must be a JSON object ({exc})") from None
    if not isinstance(obj, dict):
        raise ProtocolError("bad_message", "a text message must be a JSON object with a 'type'")
    kind = obj.get("type")
    if kind == "hello":
        unknown = set(obj) - _HELLO_KEYS
        if unknown:
            raise ProtocolError("bad_message", f"hello: unknown field(s) {sorted(unknown)}")
        version = obj.get("version")
        if version != PROTOCOL_VERSION:
            raise ProtocolError(
                "unsupported_version", f"this server speaks protocol version {PROTOCOL_VERSION}, not {version!r}"
            )
        rate = _number(obj, "sample_rate", 8000, 192000)
        if rate != int(rate):
            raise ProtocolError("bad_message", f"hello: 'sample_rate' must be a whole number of Hz, got {rate!r}")
        mode = obj.get("mode", "speech")
        if mode not in MODES:
            raise ProtocolError("bad_message", f"hello: 'mode' must be one of {', '.join(MODES)}, got {mode!r}")
        frame_rate = obj.get("frame_rate", 200)
        if frame_rate not in FRAME_RATES or isinstance(frame_rate, bool):
            raise ProtocolError(
                "bad_message", f"hello: 'frame_rate' must be one of {list(FRAME_RATES)}, got {frame_rate!r}"
            )
        assets = obj.get("assets", True)
        client = obj.get("client", "")
        if not isinstance(assets, bool) or not isinstance(client, str) or len(client) > 200:
            raise ProtocolError("bad_message", "hello: 'assets' must be true or false and 'client' a short string")
        return Hello(
            version=PROTOCOL_VERSION,
            sample_rate=int(rate),
            mode=mode,
            video_fps=_number(obj, "video_fps", 1, 60, 25.0),
            frame_rate=int(frame_rate),
            assets=assets,
            client=client,
        )
    if kind in ("end_video", "end"):
        if set(obj) != {"type"}:
            raise ProtocolError("bad_message", f"{kind}: no fields other than 'type'")
        return Control(kind)
    if kind == "ping":
        if set(obj) - {"type", "id"}:
            raise ProtocolError("bad_message", "ping: only 'type' and 'id'")
        ident = obj.get("id")
        finite = not isinstance(ident, float) or math.isfinite(ident)  # NaN, Infinity: no JSON to answer with
        if not (ident is None or isinstance(ident, int | float | str)) or not finite or len(str(ident)) > 64:
            raise ProtocolError("bad_message", "ping: 'id' must be a finite number or a short string")
        return Control("ping", ident)
    raise ProtocolError("bad_message", f"unknown message type {kind!r} (hello, end_video, end, ping)")


def parse_binary(data: bytes, limits: Limits = Limits()) -> AudioChunk | VideoFrame | Landmarks:
    """Parse a binary message (``audio``, ``video``, ``landmarks``).

    Raises
    ------
    ProtocolError
        A short or oversized message, an unknown kind or format, samples or points that are not finite, a JPEG
        whose header cannot be read or that is too large.
    """
    n = len(data)
    if n < HEADER_BYTES:
        raise ProtocolError("bad_message", f"a binary message needs its {HEADER_BYTES}-byte header, got {n} bytes")
    kind, fmt, count, seq, value = _HEADER.unpack_from(data)
    payload = memoryview(data)[HEADER_BYTES:]
    if kind == KIND_AUDIO:
        if n > limits.max_audio_bytes:
            raise ProtocolError("too_large", f"audio messages are at most {limits.max_audio_bytes} bytes, got {n}")
        if fmt == FORMAT_FLOAT32:
            if len(payload) % 4:
                raise ProtocolError("bad_message", "float32 audio: the payload is not a whole number of samples")
            samples = np.frombuffer(payload, dtype="<f4").astype(np.float32)
            if not np.all(np.isfinite(samples)):
                raise ProtocolError("bad_message", "float32 audio: samples must be finite")
            np.clip(samples, -1.0, 1.0, out=samples)
        elif fmt == FORMAT_INT16:
            if len(payload) % 2:
                raise ProtocolError("bad_message", "int16 audio: the payload is not a whole number of samples")
            samples = np.frombuffer(payload, dtype="<i2").astype(np.float32) / 32768.0
        else:
            raise ProtocolError("unsupported", f"audio format {fmt} (1 = float32, 2 = int16)")
        if math.isinf(value):
            raise ProtocolError("bad_message", "audio: capture_ms must be finite or NaN")
        return AudioChunk(seq=seq, capture_ms=value, samples=samples)
    if kind in (KIND_VIDEO, KIND_LANDMARKS):
        if not math.isfinite(value) or value < 0 or value > 1e7:
            raise ProtocolError("bad_message", f"video: t must be a time in seconds on the audio clock, got {value}")
    if kind == KIND_VIDEO:
        if n > limits.max_video_bytes:
            raise ProtocolError("too_large", f"video messages are at most {limits.max_video_bytes} bytes, got {n}")
        if fmt != FORMAT_JPEG:
            raise ProtocolError("unsupported", f"video format {fmt} (1 = JPEG)")
        jpeg = bytes(payload)
        width, height = jpeg_size(jpeg)
        if width * height > limits.max_video_pixels or max(width, height) > MAX_FRAME_SIDE:
            raise ProtocolError(
                "too_large",
                f"camera frames are at most {limits.max_video_pixels} pixels with sides of at most {MAX_FRAME_SIDE}, "
                f"got {width}x{height}",
            )
        return VideoFrame(seq=seq, t=value, jpeg=jpeg, width=width, height=height)
    if kind == KIND_LANDMARKS:
        if count == 0:
            points = None
        else:
            if count not in (468, 478) or len(payload) != count * 12:
                raise ProtocolError(
                    "bad_message", f"landmarks: n must be 468 or 478 with n x 3 float32, got n={count}, {n} bytes"
                )
            points = np.frombuffer(payload, dtype="<f4").astype(np.float64).reshape(count, 3)
            if not np.all(np.isfinite(points)) or np.abs(points).max() > 1e5:
                raise ProtocolError("bad_message", "landmarks: points must be finite pixel coordinates")
        return Landmarks(seq=seq, t=value, points=points)
    raise ProtocolError("unsupported", f"unknown binary message kind {kind} (1 audio, 2 video, 3 landmarks)")


def jpeg_size(data: bytes) -> tuple[int, int]:
    """``(width, height)`` from a JPEG's frame header, read before decoding (a small file may declare a huge image).

    Raises
    ------
    ProtocolError
        Not a JPEG, or no frame header before the data.
    """
    from avlips.jpeg import jpeg_header_size

    try:
        return jpeg_header_size(data)
    except ValueError as exc:
        raise ProtocolError("bad_message", f"video: {exc}") from None


# ------------------------------------------------------------------------------------- encoding (both ways)


def audio_message(samples: np.ndarray, *, seq: int, capture_ms: float = math.nan, int16: bool = False) -> bytes:
    """An ``audio`` message of mono ``samples`` (float in [-1, 1])."""
    x = np.asarray(samples, dtype=np.float32).reshape(-1)
    if int16:
        body = (np.clip(x, -1.0, 32767 / 32768) * 32768.0).astype("<i2").tobytes()
        return _HEADER.pack(KIND_AUDIO, FORMAT_INT16, 0, seq, capture_ms) + body
    return _HEADER.pack(KIND_AUDIO, FORMAT_FLOAT32, 0, seq, capture_ms) + x.astype("<f4").tobytes()


def video_message(jpeg: bytes, *, seq: int, t: float) -> bytes:
    """A ``video`` message: a JPEG camera frame taken at ``t`` seconds on the audio clock."""
    return _HEADER.pack(KIND_VIDEO, FORMAT_JPEG, 0, seq, t) + bytes(jpeg)


def landmarks_message(points: np.ndarray | None, *, seq: int, t: float) -> bytes:
    """A ``landmarks`` message: ``(n, 3)`` face-mesh points in pixels, or None for no face."""
    if points is None:
        return _HEADER.pack(KIND_LANDMARKS, 0, 0, seq, t)
    p = np.asarray(points, dtype="<f4")
    return _HEADER.pack(KIND_LANDMARKS, 0, p.shape[0], seq, t) + p.tobytes()


def hello_message(sample_rate: int, **fields: Any) -> str:
    """A ``hello`` message (see the module docstring for the fields)."""
    return json.dumps({"type": "hello", "version": PROTOCOL_VERSION, "sample_rate": int(sample_rate), **fields})


def _round(x: np.ndarray, digits: int) -> list[Any]:
    # JSON holds what a renderer needs: 6 significant digits of a coefficient, microseconds of time
    return list(np.round(np.asarray(x, dtype=np.float64), digits).tolist())


@dataclass
class FrameLatency:
    """The latency figures of one ``frames`` message (milliseconds; see the module docstring)."""

    algorithmic_ms: float
    resampler_ms: float
    processing_ms: float
    input_seq: int
    input_end: float
    capture_ms: float | None


def frames_message(
    seq: int,
    times: np.ndarray,
    lips: np.ndarray,
    latency: FrameLatency,
    *,
    au: np.ndarray | None = None,
    extra: dict[str, Any] | None = None,
) -> str:
    """A ``frames`` message. ``extra`` holds the optional per-frame fields (keys of :data:`OPTIONAL_FIELDS`, each a
    sequence of ``len(times)`` values) where the model provides them; other keys are refused."""
    msg: dict[str, Any] = {
        "type": "frames",
        "seq": seq,
        "times": _round(times, 6),
        "lips": _round(lips, 4),
        "au": None if au is None else _round(au, 4),
        "latency": {k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(latency).items()},
    }
    for key, values in (extra or {}).items():
        if key not in OPTIONAL_FIELDS:
            raise ValueError(f"{key!r} is not a frames field (optional fields: {OPTIONAL_FIELDS})")
        rows = np.asarray(values)
        msg[key] = _round(rows, 4) if rows.dtype.kind == "f" else rows.tolist()
    return json.dumps(msg, allow_nan=False, separators=(",", ":"))


def json_message(type_: str, **fields: Any) -> str:
    """Any other server text message (``ready``, ``stats``, ``pong``, ``end``)."""
    return json.dumps({"type": type_, **fields}, allow_nan=False, separators=(",", ":"))


def error_message(code: str, message: str) -> str:
    """An ``error`` message; the server closes the connection with ``CLOSE_CODES[code]`` after it."""
    return json_message("error", code=code, message=message)


def asset_message(kind: int, header: dict[str, Any], payload: bytes) -> bytes:
    """A server binary message: kind, the JSON header padded to a multiple of 4 bytes, the payload."""
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 4)
    return _ASSET.pack(kind, 0, 0, len(head)) + head + payload


def basis_message(mean: np.ndarray, components: np.ndarray, crop_shape: tuple[int, int, int]) -> bytes:
    """The ``basis`` message: the eigenlips mean ``(h*w*3,)`` and components ``(K, h*w*3)`` as float32."""
    mean32 = np.asarray(mean, dtype="<f4").reshape(-1)
    comp32 = np.asarray(components, dtype="<f4").reshape(-1, mean32.size)
    header = {"crop": list(crop_shape), "n_components": int(comp32.shape[0]), "dtype": "float32"}
    return asset_message(KIND_BASIS, header, mean32.tobytes() + comp32.tobytes())


def decode_asset(data: bytes) -> tuple[int, dict[str, Any], memoryview]:
    """``(kind, header, payload)`` of a server binary message (for clients)."""
    if len(data) < _ASSET.size:
        raise ProtocolError("bad_message", "a server binary message is shorter than its header")
    kind, _, _, head_len = _ASSET.unpack_from(data)
    head = bytes(data[_ASSET.size : _ASSET.size + head_len])
    return kind, json.loads(head), memoryview(data)[_ASSET.size + head_len :]


def decode_basis(data: bytes) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int]]:
    """``(mean (h*w*3,), components (K, h*w*3), crop)`` of a ``basis`` message."""
    kind, header, payload = decode_asset(data)
    if kind != KIND_BASIS:
        raise ProtocolError("bad_message", f"not a basis message (kind {kind:#x})")
    crop = tuple(int(v) for v in header["crop"])
    size = int(np.prod(crop))
    values = np.frombuffer(payload, dtype="<f4")
    return values[:size], values[size:].reshape(int(header["n_components"]), size), crop  # type: ignore[return-value]


@dataclass
class ServerInfo:
    """The fields of a ``ready`` message."""

    session: str
    mode: str
    converter: str
    sample_rate: int
    frame_rate: int
    n_components: int
    algorithmic_latency_ms: float
    lookahead_ms: float
    resampler_ms: float
    limits: dict[str, Any]
    fields: list[str] = field(default_factory=list)
    arkit_names: list[str] | None = None
    viseme_names: list[str] | None = None
    version: int = PROTOCOL_VERSION

    def message(self) -> str:
        return json_message("ready", **asdict(self))
