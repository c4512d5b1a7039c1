"""``avlips serve``: a live avatar in the browser, microphone (and camera) in, lips out in real time.

:mod:`~avlips.serve.protocol` is the versioned WebSocket protocol (its docstring is the reference),
:mod:`~avlips.serve.session` one connection's conversion (a :class:`~avlips.streaming.StreamingConverter` per
connection), :mod:`~avlips.serve.server` the aiohttp server; ``static/`` holds the page (plain ES modules, no build
step, no network beyond this server).
"""

from avlips.serve.protocol import PROTOCOL_VERSION, Limits, ProtocolError
from avlips.serve.session import ServeAssets, ServeSettings, Session

__all__ = ["PROTOCOL_VERSION", "Limits", "ProtocolError", "ServeAssets", "ServeSettings", "Session", "serve"]


def serve(*args: object, **kwargs: object) -> None:
    """:func:`avlips.serve.server.serve` (imported on use: aiohttp is not needed by the rest of avlips)."""
    from avlips.serve.server import serve as _serve

    _serve(*args, **kwargs)  # type: ignore[arg-type]
