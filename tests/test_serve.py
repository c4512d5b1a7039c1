"""``avlips serve`` over a real socket on 127.0.0.1: GRID speech (and camera frames) in, the streaming converter's
frames out; the safety rules (Origin, Host, limits, malformed messages close only their connection); ``avlips live
-o -`` JSON lines."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import io
import json
import logging
import math
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import pytest

from avlips.features.config import FeatureConfig
from avlips.serve.protocol import (
    KIND_AVATAR,
    KIND_BASIS,
    Limits,
    audio_message,
    decode_asset,
    decode_basis,
    hello_message,
    landmarks_message,
    video_message,
)
from avlips.serve.resample import StreamResampler
from avlips.serve.server import LipsServer, check_bind, start
from avlips.serve.session import ServeAssets, ServeSettings
from avlips.streaming import StreamingConverter

CONFIG = FeatureConfig()
CLIENT_RATE = 48000


@functools.lru_cache(maxsize=2)
def small_model(videos: tuple[Path, ...]) -> Any:
    """A small real model (ML, 8 mixtures, GMM converter) on a few s1 clips; cached for the test session (the
    browser tests use it too)."""
    from avlips.corpus import extract_recording
    from avlips.training import TrainSettings, train_model

    feats = [extract_recording(p, config=CONFIG) for p in videos]
    return train_model(feats, TrainSettings(mixtures=8, criterion="ml", max_iter=15, converter="gmm"), quiet=True)


@pytest.fixture(scope="module")
def model(s1_videos: list[Path]) -> Any:
    return small_model(tuple(s1_videos[:3]))


@pytest.fixture(scope="module")
def assets(model: Any) -> ServeAssets:
    return ServeAssets.from_model(model)


@pytest.fixture(scope="module")
def clip(s1_videos: list[Path]) -> Path:
    return s1_videos[10]  # not a training clip


@pytest.fixture(scope="module")
def clip_audio(clip: Path) -> np.ndarray:
    from avlips.media import read_audio

    return np.asarray(read_audio(clip, sample_rate=CLIENT_RATE).samples, dtype=np.float32)


@contextlib.asynccontextmanager
async def running(
    assets: ServeAssets, settings: ServeSettings | None = None, **start_options: Any
) -> AsyncIterator[LipsServer]:
    server = LipsServer(assets, settings or ServeSettings(), port=0)
    runner = await start(server, "127.0.0.1", 0, **start_options)
    try:
        yield server
    finally:
        await runner.cleanup()


def _url(server: LipsServer, path: str = "/ws") -> str:
    return f"http://127.0.0.1:{server.port}{path}"


async def _collect(ws: aiohttp.ClientWebSocketResponse, timeout: float = 30.0) -> list[Any]:
    """Every message until the server closes (bounded by ``timeout``)."""
    out: list[Any] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = await ws.receive(timeout=max(0.1, deadline - time.monotonic()))
        if msg.type == aiohttp.WSMsgType.TEXT:
            out.append(json.loads(msg.data))
        elif msg.type == aiohttp.WSMsgType.BINARY:
            out.append(msg.data)
        else:
            break
    return out


async def _send_audio(ws: Any, x: np.ndarray, *, chunk: int = 480, paced: bool = False) -> None:
    t0 = time.perf_counter()
    for seq, i in enumerate(range(0, x.size, chunk)):
        if paced:
            await asyncio.sleep(max(0.0, t0 + (i + chunk) / CLIENT_RATE - time.perf_counter()))
        await ws.send_bytes(audio_message(x[i : i + chunk], seq=seq, capture_ms=time.perf_counter() * 1e3))


def _frames(messages: list[Any]) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
    fr = [m for m in messages if isinstance(m, dict) and m["type"] == "frames"]
    t = np.concatenate([m["times"] for m in fr]) if fr else np.zeros(0)
    y = np.concatenate([np.asarray(m["lips"]) for m in fr]) if fr else np.zeros((0, 20))
    return t, y, fr


def _offline_stream(model: Any, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the server's converter computes: the same resampler, then the streaming converter."""
    r = StreamResampler(CLIENT_RATE, CONFIG.sample_rate)
    conv = StreamingConverter(model, "speech", past_ms=250, lookahead_ms=50)
    ts, ys = [], []
    for i in range(0, x.size, 480):
        conv.push_audio(r(x[i : i + 480]))
        t, y = conv.pull()
        ts.append(t)
        ys.append(y)
    conv.push_audio(r(np.zeros(0, np.float32), last=True))
    conv.flush()
    t, y = conv.pull()
    return np.concatenate([*ts, t]), np.concatenate([*ys, y])


@pytest.mark.realdata
def test_the_servers_resampled_speech_gives_lives_lips(model: Any, clip: Path, clip_audio: np.ndarray) -> None:
    """48 kHz through the server's resampler, and the file read at the model's rate (soxr), as `live` reads it: the
    same lips but for the two filters (the resampler's delay is a wait, not a shift of the signal)."""
    from avlips.media import read_audio

    _, served = _offline_stream(model, clip_audio)
    conv = StreamingConverter(model, "speech", past_ms=250, lookahead_ms=50)
    conv.push_audio(read_audio(clip, sample_rate=CONFIG.sample_rate).samples)
    conv.flush()
    live = conv.pull_all()[1]
    assert served.shape == live.shape
    assert np.sqrt(np.mean((served - live) ** 2)) < 0.05 * np.sqrt(np.mean(live**2))


@pytest.mark.realdata
def test_speech_session_streams_the_converters_frames(model: Any, assets: ServeAssets, clip_audio: np.ndarray) -> None:
    settings = ServeSettings(limits=Limits(max_audio_ahead_s=10.0, max_queue_s=10.0))

    async def run() -> list[Any]:
        async with running(assets, settings) as server, aiohttp.ClientSession() as http:
            async with http.ws_connect(_url(server)) as ws:
                await ws.send_str(hello_message(CLIENT_RATE))
                ready = json.loads((await ws.receive(timeout=30)).data)
                basis = (await ws.receive(timeout=10)).data
                avatar = (await ws.receive(timeout=10)).data
                await _send_audio(ws, clip_audio)
                await ws.send_str('{"type": "end"}')
                rest = await _collect(ws)
                assert ws.close_code == 1000
                return [ready, basis, avatar, *rest]

    messages = asyncio.run(run())
    ready, basis, avatar = messages[:3]
    assert ready["type"] == "ready" and ready["version"] == 1 and ready["mode"] == "speech"
    assert ready["converter"] == "gmm" and ready["algorithmic_latency_ms"] == pytest.approx(65.0)
    assert 0 < ready["resampler_ms"] < 3 and ready["fields"] == assets.fields
    mean, comp, crop = decode_basis(basis)
    np.testing.assert_allclose(mean, model.eigenlips.mean_.reshape(-1), rtol=1e-6)
    assert comp.shape == (ready["n_components"], int(np.prod(crop)))
    kind, header, png = decode_asset(avatar)
    assert kind == KIND_AVATAR and bytes(png[:4]) == b"\x89PNG"
    assert np.asarray(header["crop_to_frame"]).shape == (2, 3) and set(header["colour"]) == {"gain", "offset"}
    t, y, fr = _frames(messages)
    want_t, want_y = _offline_stream(model, clip_audio)
    np.testing.assert_allclose(t, want_t, atol=1e-6)
    np.testing.assert_allclose(y, want_y, rtol=0, atol=1e-3)  # JSON keeps 4 decimals
    assert np.ptp(y[:, 0]) > 1.0  # the lips move
    lat = fr[0]["latency"]
    assert lat["algorithmic_ms"] == ready["algorithmic_latency_ms"] and lat["processing_ms"] >= 0
    assert lat["capture_ms"] is not None and lat["input_end"] > 0
    end = [m for m in messages if isinstance(m, dict) and m["type"] == "end"]
    assert end and end[0]["frames"] == t.size
    stats = [m for m in messages if isinstance(m, dict) and m["type"] == "stats"]
    assert stats and stats[-1]["cpu_s"] > 0
    assert stats[-1]["audio_s"] == pytest.approx(clip_audio.size / CLIENT_RATE, abs=1e-3)


@pytest.mark.realdata
def test_camera_frames_drive_the_aus(assets: ServeAssets, clip: Path, clip_audio: np.ndarray) -> None:
    """speech+au with JPEG frames of the speaker (times on the audio clock): the frames carry the AUs the face
    gives, once the canonical face is fixed (0.4 s)."""
    import cv2

    from avlips.media import iter_video, read_audio

    start = read_audio(clip).start
    video = [(t - start, f) for t, f in iter_video(clip)]
    settings = ServeSettings(limits=Limits(max_audio_ahead_s=10.0, max_queue_s=10.0))

    async def run() -> list[Any]:
        async with running(assets, settings) as server, aiohttp.ClientSession() as http:
            async with http.ws_connect(_url(server)) as ws:
                await ws.send_str(hello_message(CLIENT_RATE, mode="speech+au", assets=False))
                assert json.loads((await ws.receive(timeout=60)).data)["type"] == "ready"
                k, t0 = 0, time.perf_counter()
                for seq, i in enumerate(range(0, clip_audio.size, 480)):
                    x = clip_audio[i : i + 480]
                    # at the pace of a camera and a microphone (frames come faster than tracking are dropped)
                    await asyncio.sleep(max(0.0, t0 + (i + x.size) / CLIENT_RATE - time.perf_counter()))
                    await ws.send_bytes(audio_message(x, seq=seq))
                    while k < len(video) and video[k][0] <= (i + x.size) / CLIENT_RATE:
                        ok, jpg = cv2.imencode(".jpg", video[k][1][:, :, ::-1])
                        await ws.send_bytes(video_message(bytes(jpg), seq=k, t=max(video[k][0], 1e-6)))
                        k += 1
                await ws.send_str('{"type": "end"}')
                return await _collect(ws, timeout=60)

    messages = asyncio.run(run())
    fr = [m for m in messages if isinstance(m, dict) and m["type"] == "frames"]
    au = np.concatenate([np.asarray(m["au"]) for m in fr])
    t = np.concatenate([m["times"] for m in fr])
    assert au.shape == (t.size, 4)
    assert np.abs(au[t > 0.6]).max() > 0.05  # AUs from the tracked face, not the speech-only zeros
    assert not any(isinstance(m, dict) and m["type"] == "error" for m in messages)
    stats = [m for m in messages if isinstance(m, dict) and m["type"] == "stats"][-1]
    # a tracker slower than the camera drops frames by design, so how many depends on the machine's load (a few when
    # quiet, 25 of 75 while an evaluation held both cores): most must still be tracked
    assert stats["tracking_cpu_s"] > 0 and stats["video_dropped"] < len(video) // 2


def test_bind_is_local_unless_public() -> None:
    check_bind("127.0.0.1", public=False)
    check_bind("localhost", public=False)
    check_bind("::1", public=False)
    from avlips.errors import AvlipsError

    with pytest.raises(AvlipsError, match="--public"):
        check_bind("0.0.0.0", public=False)
    check_bind("0.0.0.0", public=True)


async def _idle(server: LipsServer) -> None:
    """Wait (at most 5 s) until the server has finished with its connections (a close ends the client's side
    first)."""
    for _ in range(100):
        if server.connections == 0:
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"{server.connections} connections still open")


async def _error_of(server: LipsServer, *messages: str | bytes, hello: bool = True) -> tuple[dict[str, Any], int]:
    """Send ``messages`` (after a hello) on a new connection; the error reply and the close code."""
    async with aiohttp.ClientSession() as http, http.ws_connect(_url(server)) as ws:
        if hello:
            await ws.send_str(hello_message(16000, assets=False))
            assert json.loads((await ws.receive(timeout=30)).data)["type"] == "ready"
        for m in messages:
            if isinstance(m, str):
                await ws.send_str(m)
            else:
                await ws.send_bytes(m)
        got = [m for m in await _collect(ws, timeout=10) if isinstance(m, dict)]
        errors = [m for m in got if m["type"] == "error"]
        assert errors, got
        return errors[0], int(ws.close_code or 0)


@pytest.mark.realdata
def test_malformed_messages_close_only_their_connection(assets: ServeAssets, clip_audio: np.ndarray) -> None:
    x16 = clip_audio[::3].copy()  # 16 kHz for this test's sessions (any rate is accepted)

    async def run() -> None:
        async with running(assets) as server, aiohttp.ClientSession() as http:
            async with http.ws_connect(_url(server)) as good:
                await good.send_str(hello_message(16000, assets=False))
                assert json.loads((await good.receive(timeout=30)).data)["type"] == "ready"
                cases = [
                    (("not json",), "bad_message", 1008),
                    (('{"type": "hello", "version": 1, "sample_rate": 16000}',), "bad_message", 1008),  # twice
                    ((b"\x01\x01",), "bad_message", 1008),
                    ((b"\x07" + bytes(15),), "unsupported", 1003),
                    ((audio_message(np.zeros(150_000), seq=0),), "too_large", 1009),
                    ((video_message(b"\xff\xd8garbage", seq=0, t=0.1),), "bad_message", 1008),
                    ((landmarks_message(np.zeros((5, 3)), seq=0, t=0.1),), "bad_message", 1008),
                    (('{"type": "pong"}',), "bad_message", 1008),
                ]
                for messages, code, close in cases:
                    err, got_close = await _error_of(server, *messages)
                    assert (err["code"], got_close) == (code, close), (messages, err)
                    assert err["message"]
                # not a hello first
                err, close = await _error_of(server, audio_message(np.zeros(160), seq=0), hello=False)
                assert (err["code"], close) == ("bad_message", 1008)
                # the first connection was not disturbed: it still converts
                await _send_audio(good, x16[: 16000 // 2], chunk=160)
                await good.send_str('{"type": "end"}')
                rest = await _collect(good)
                t, _, _ = _frames(rest)
                assert t.size > 50 and any(m["type"] == "end" for m in rest if isinstance(m, dict))
                # a message far beyond every limit is refused by the WebSocket layer itself (1009)
                async with http.ws_connect(_url(server)) as ws:
                    await ws.send_str(hello_message(16000, assets=False))
                    await ws.receive(timeout=30)
                    try:
                        await ws.send_bytes(bytes(4 * server.settings.limits.max_message_bytes))
                        await _collect(ws, timeout=10)
                        assert ws.close_code == 1009
                    except ConnectionError:
                        pass  # closed while the client was still sending: refused all the same
                await _idle(server)
                async with http.get(_url(server, "/health")) as r:
                    assert (await r.json())["connections"] == 0

    asyncio.run(run())


@pytest.mark.realdata
def test_limits_refuse_clearly(assets: ServeAssets) -> None:
    async def run() -> None:
        limits = Limits(max_connections=1, hello_timeout_s=0.5, max_messages_per_s=50, burst_s=1.0)
        async with running(assets, ServeSettings(limits=limits)) as server, aiohttp.ClientSession() as http:
            # no hello in time
            async with http.ws_connect(_url(server)) as ws:
                got = [m for m in await _collect(ws, timeout=5) if isinstance(m, dict)]
                assert got[0]["code"] == "timeout" and ws.close_code == 1008
            # audio faster than the wall clock
            await _idle(server)
            err, close = await _error_of(server, *[audio_message(np.zeros(16000), seq=i) for i in range(4)])
            assert err["code"] == "rate_limit" and "ahead of the wall clock" in err["message"] and close == 1008
            # too many messages a second
            await _idle(server)
            err, close = await _error_of(server, *['{"type": "ping", "id": 1}'] * 200)
            assert err["code"] == "rate_limit" and close == 1008
            # a second connection while one is open
            await _idle(server)
            async with http.ws_connect(_url(server)) as first:
                await first.send_str(hello_message(16000, assets=False))
                await first.receive(timeout=30)
                async with http.ws_connect(_url(server)) as second:
                    got = [m for m in await _collect(second, timeout=5) if isinstance(m, dict)]
                    assert got[0]["code"] == "busy" and second.close_code == 1013
                await first.send_str('{"type": "ping", "id": "still here"}')
                pong = json.loads((await first.receive(timeout=5)).data)
                assert pong == {"type": "pong", "id": "still here", "server_ms": pong["server_ms"]}

    asyncio.run(run())


@pytest.mark.realdata
def test_a_silent_client_loses_its_slot_and_a_stopping_server_closes_every_socket(assets: ServeAssets) -> None:
    async def run() -> None:
        limits = Limits(idle_timeout_s=0.5)
        async with running(assets, ServeSettings(limits=limits)) as server, aiohttp.ClientSession() as http:
            # a hello, then only pings: no audio, no camera frame
            async with http.ws_connect(_url(server)) as ws:
                await ws.send_str(hello_message(16000, assets=False))
                assert json.loads((await ws.receive(timeout=30)).data)["type"] == "ready"
                for k in range(4):
                    await ws.send_str(json.dumps({"type": "ping", "id": k}))
                    await asyncio.sleep(0.2)
                got = [m for m in await _collect(ws, timeout=5) if isinstance(m, dict)]
                errors = [m for m in got if m["type"] == "error"]
                assert errors and errors[0]["code"] == "timeout" and ws.close_code == 1008, got
            await _idle(server)
            # the server stops with a client connected: the client hears it at once (1001, going away)
            async with http.ws_connect(_url(server)) as ws:
                await ws.send_str(hello_message(16000, assets=False))
                await ws.receive(timeout=30)
                t0 = time.monotonic()
                await server.close_all()
                await _collect(ws, timeout=5)
                assert ws.close_code == 1001 and time.monotonic() - t0 < 2.0
            await _idle(server)

    asyncio.run(run())


@pytest.mark.realdata
def test_origin_host_and_files(assets: ServeAssets) -> None:
    async def run() -> None:
        async with running(assets) as server, aiohttp.ClientSession() as http:
            own = f"http://127.0.0.1:{server.port}"
            async with http.ws_connect(_url(server), origin=own) as ws:
                await ws.send_str('{"type": "ping", "id": 0}')  # before hello: refused, but the socket opened
                await _collect(ws, timeout=5)
            for origin in ("http://evil.example", f"http://evil.example:{server.port}", "null"):
                with pytest.raises(aiohttp.WSServerHandshakeError) as info:
                    await http.ws_connect(_url(server), origin=origin)
                assert info.value.status == 403
            # a page of another site whose name resolves here (DNS rebinding) names its own host
            headers = {"Host": f"evil.example:{server.port}", "Origin": f"http://evil.example:{server.port}"}
            with pytest.raises(aiohttp.WSServerHandshakeError):
                await http.ws_connect(_url(server), headers=headers)
            async with http.get(_url(server, "/"), headers={"Host": f"evil.example:{server.port}"}) as r:
                assert r.status == 403
            async with http.get(_url(server, "/")) as r:
                assert r.status == 200 and "<html" in (await r.text()).lower()
            for name in ("app.js", "protocol.js", "avatar.js", "capture.js", "worklet.js"):
                async with http.get(_url(server, f"/static/{name}")) as r:
                    assert r.status == 200 and r.content_type == "text/javascript"
            for path in ("/static/..%2F..%2Fserver.py", "/static/session.py", "/static/%2Fetc%2Fpasswd", "/model"):
                async with http.get(_url(server, path)) as r:
                    assert r.status == 404, path

    asyncio.run(run())


@pytest.mark.realdata
def test_malformed_http_requests_are_one_line_each(assets: ServeAssets, caplog: pytest.LogCaptureFixture) -> None:
    async def run() -> list[bytes]:
        answers = []
        async with running(assets) as server:
            for raw in (
                b"POST /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nTransfer-Encoding: chunked\r\n\r\nZZZ\r\n\r\n",
                b"GET /" + b"a" * 20000 + b" HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n",
            ):
                reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
                writer.write(raw)
                await writer.drain()
                answers.append(await reader.read(64))
                writer.close()
            await asyncio.sleep(0.2)
        return answers

    with caplog.at_level(logging.WARNING, logger="aiohttp.server"):
        answers = asyncio.run(run())
    assert all(a.startswith(b"HTTP/1.0 400") for a in answers)  # answered, the server still up
    records = [r for r in caplog.records if r.name == "aiohttp.server"]
    assert len(records) == 2 and all(r.exc_info is None and "refused (" in r.getMessage() for r in records)


@pytest.mark.realdata
def test_idle_and_half_open_connections_are_closed(assets: ServeAssets) -> None:
    """A client that connects and sends nothing, or half a request, loses its socket after the idle timeout; an
    open websocket that idles as long does not."""

    async def run() -> tuple[list[bytes], dict[str, Any]]:
        async with running(assets, idle_timeout=0.5) as server:
            silent, _ = await asyncio.open_connection("127.0.0.1", server.port)
            half, half_writer = await asyncio.open_connection("127.0.0.1", server.port)
            half_writer.write(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # no blank line: the headers never end
            await half_writer.drain()
            async with aiohttp.ClientSession() as http, http.ws_connect(_url(server)) as ws:
                ends = [await asyncio.wait_for(r.read(), timeout=10) for r in (silent, half)]
                await asyncio.sleep(1.0)  # the websocket idles past the timeout too
                await ws.send_str(hello_message(16000, assets=False))
                ready = json.loads((await ws.receive(timeout=30)).data)
        return ends, ready

    ends, ready = asyncio.run(run())
    assert ends == [b"", b""]  # closed by the server, unanswered
    assert ready["type"] == "ready"


def test_basis_kind_is_distinct() -> None:
    assert KIND_BASIS != KIND_AVATAR


# -------------------------------------------------------------------------------------------- live -o -


@pytest.mark.realdata
def test_live_writes_json_lines_to_stdout(
    model: Any, clip: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from avlips.cli import main

    path = tmp_path / "model.npz"
    model.save(path)
    assert main(["live", str(path), "--audio", str(clip), "-o", "-"]) == 0
    out, err = capsys.readouterr()
    lines = [json.loads(line) for line in out.splitlines()]
    assert "end-to-end latency" in err and "end-to-end" not in out  # the summary on stderr
    t = np.array([r["t"] for r in lines])
    np.testing.assert_allclose(t, np.arange(t.size) / 200.0, atol=1e-6)
    assert all(len(r["lips"]) == 20 and r["latency_ms"] >= 0 for r in lines)
    assert "au" not in lines[0]
    # a file too, with --format jsonl (any name) or by its .jsonl extension, holding the same frames; refused: an
    # unknown extension without --format
    target = tmp_path / "frames.txt"
    assert main(["live", str(path), "--audio", str(clip), "-o", str(target), "--format", "jsonl", "-q"]) == 0
    again = [json.loads(line) for line in target.read_text().splitlines()]
    assert [r["lips"] for r in again] == [r["lips"] for r in lines]
    by_name = tmp_path / "x.jsonl"
    assert main(["live", str(path), "--audio", str(clip), "-o", str(by_name), "-q"]) == 0
    assert [json.loads(line)["lips"] for line in by_name.read_text().splitlines()] == [r["lips"] for r in lines]
    assert main(["live", str(path), "--audio", str(clip), "-o", str(tmp_path / "x.xyz"), "-q"]) == 1
    # a stream that fails (damage found at its end) leaves no partial lines behind
    cut = tmp_path / "cut.mpg"
    data = clip.read_bytes()
    cut.write_bytes(data[: len(data) * 4 // 5])
    capsys.readouterr()
    assert main(["live", str(path), "--audio", str(cut), "-o", str(by_name), "-q"]) == 1
    assert "the partial JSON lines written to" in capsys.readouterr().err and not by_name.exists()
    # a reader that stops early (`| head -n 3`) stops the command quietly, with status 0
    import subprocess
    import sys

    cmd = [str(Path(sys.executable).parent / "avlips"), "live", str(path), "--audio", str(clip), "-o", "-"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
    assert proc.stdout is not None and proc.stderr is not None
    first = [json.loads(proc.stdout.readline()) for _ in range(3)]
    proc.stdout.close()
    assert proc.wait(timeout=60) == 0 and [r["t"] for r in first] == [0.0, 0.005, 0.01]
    assert "error" not in proc.stderr.read()


@pytest.mark.realdata
def test_live_json_lines_are_written_as_they_are_made(model: Any, clip: Path) -> None:
    """With --realtime each chunk's frames reach the stream before the next chunk is played."""
    from avlips.streaming.live import run_live

    class Clock(io.StringIO):
        def __init__(self) -> None:
            super().__init__()
            self.stamps: list[tuple[float, int]] = []

        def flush(self) -> None:
            self.stamps.append((time.perf_counter(), self.getvalue().count("\n")))

    stream = Clock()
    import sys

    old, sys.stdout = sys.stdout, stream
    try:
        t0 = time.perf_counter()
        run_live(model, clip, output="-", realtime=True)
    finally:
        sys.stdout = old
    wall = np.array([s[0] - t0 for s in stream.stamps])
    lines = np.array([s[1] for s in stream.stamps])
    # lines arrive throughout the clip, not at its end: frame n (at n / 200 s) was written by n / 200 + 0.2 s
    assert lines[-1] > 500 and np.all(np.diff(lines) >= 0)
    half = np.searchsorted(lines, lines[-1] // 2)
    assert wall[half] < (lines[-1] // 2) / 200.0 + 0.2
    assert not math.isnan(wall[0])


@pytest.mark.realdata
def test_lip_shape_models_send_arkit_weights_and_visemes(grid_shape_model: Any, clip_audio: np.ndarray) -> None:
    """With a lip-shape target, each frame also carries the ARKit weights, viseme weights and shape AUs (the
    optional fields, named in ready); without the target's calibration, none."""
    import time as _time

    from avlips.avatar import frame_fields
    from avlips.serve.protocol import AudioChunk, Hello
    from avlips.serve.session import Session

    assets = ServeAssets.from_model(grid_shape_model)
    assert assets.fields == ["arkit", "visemes", "au_predicted"]
    session = Session(assets, ServeSettings(converter="gmm"), Hello(version=1, sample_rate=CLIENT_RATE))
    ready = json.loads(session.info.message())
    assert ready["fields"] == assets.fields and len(ready["arkit_names"]) == 27 and len(ready["viseme_names"]) == 15
    out = []
    for seq, i in enumerate(range(0, clip_audio.size, 480)):
        chunk = AudioChunk(seq=seq, capture_ms=math.nan, samples=clip_audio[i : i + 480])
        out += session.audio(chunk, _time.perf_counter())
    out += session.end(_time.perf_counter())
    session.close()
    frames = [m for m in map(json.loads, out) if m["type"] == "frames"]
    arkit = np.concatenate([m["arkit"] for m in frames])
    visemes = np.concatenate([m["visemes"] for m in frames])
    n = sum(len(m["times"]) for m in frames)
    assert arkit.shape == (n, 27) and visemes.shape == (n, 15) and len(frames[0]["au_predicted"][0]) == 4
    assert arkit.min() >= 0 and arkit.max() <= 1 and np.ptp(arkit, axis=0).max() > 0.05  # the mouth moves
    # the fields are frame_fields of the converter's own lip-shape rows
    conv = StreamingConverter(grid_shape_model, "speech", converter="gmm")
    r = StreamResampler(CLIENT_RATE, CONFIG.sample_rate)
    conv.push_audio(r(clip_audio))
    conv.push_audio(r(np.zeros(0, np.float32), last=True))
    conv.flush()
    want = frame_fields(grid_shape_model.shape, conv.pull_all().shape)["arkit"]
    np.testing.assert_allclose(arkit, want, atol=1e-4)
    bare = Session(dataclasses.replace(assets, fields=[]), ServeSettings(converter="gmm"), Hello(1, CLIENT_RATE))
    got = bare.audio(AudioChunk(0, math.nan, clip_audio[:48000]), _time.perf_counter())
    bare.close()
    first = json.loads(got[0])
    assert first["type"] == "frames" and "arkit" not in first and "visemes" not in first
    assert json.loads(bare.info.message())["fields"] == []


@pytest.mark.realdata
def test_serve_command_listens_answers_and_stops(
    model: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import signal
    import subprocess
    import sys
    import urllib.request

    from avlips.cli import main

    path = tmp_path / "model.npz"
    model.save(path)
    assert main(["serve", str(path), "--host", "0.0.0.0"]) == 2  # options that do not go together: usage error
    assert "--public" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["serve", str(path), "--port", "70000"])
    assert info.value.code == 2
    cmd = [str(Path(sys.executable).parent / "avlips"), "serve", str(path), "--port", "0", "--converter", "gmm"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("serving http://127.0.0.1:") and "algorithmic latency 65 ms" in line, line
        url = line.split()[1]
        with urllib.request.urlopen(url + "health", timeout=10) as r:
            assert json.loads(r.read())["ok"] is True
    finally:
        proc.send_signal(signal.SIGTERM)  # a service manager's stop: a clean shutdown, exit status 0, said
        assert proc.wait(timeout=30) == 0
    assert proc.stderr is not None and "stopped (SIGTERM)" in proc.stderr.read()
    # a signal while it starts (importing, loading the model): the same clean stop, naming the signal
    for sig in (signal.SIGINT, signal.SIGTERM):
        proc = subprocess.Popen([*cmd, "--progress", "json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)  # fmt: skip
        assert proc.stderr is not None
        assert '"type": "start"' in proc.stderr.readline()  # the command has begun
        time.sleep(0.5)  # within its start-up (its imports and the model's load take longer)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0 and f"stopped ({sig.name})" in err, (sig, out, err)
        assert '"type": "done"' in err and "failure" not in err
    # -q: errors only, but the URL is the command's output (with --port 0 nothing else tells the port)
    proc = subprocess.Popen([*cmd, "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert line.startswith("serving http://127.0.0.1:") and proc.returncode == 0 and err == "", (line, err)


@pytest.mark.realdata
def test_frame_rate_thins_the_frames(assets: ServeAssets, clip_audio: np.ndarray) -> None:
    """hello's frame_rate keeps every n-th frame of the model's 200 a second (the same frames, not averaged)."""
    import time as _time

    from avlips.serve.protocol import AudioChunk, Hello
    from avlips.serve.session import Session

    def frames(rate: int) -> tuple[np.ndarray, np.ndarray]:
        session = Session(assets, ServeSettings(), Hello(version=1, sample_rate=CLIENT_RATE, frame_rate=rate))
        out = []
        for seq, i in enumerate(range(0, clip_audio.size, 480)):
            out += session.audio(AudioChunk(seq, math.nan, clip_audio[i : i + 480]), _time.perf_counter())
        out += session.end(_time.perf_counter())
        session.close()
        t, y, _ = _frames([json.loads(m) for m in out])
        return t, y

    t200, y200 = frames(200)
    t50, y50 = frames(50)
    np.testing.assert_allclose(t50, t200[::4], atol=1e-9)
    np.testing.assert_allclose(y50, y200[::4], atol=1e-9)


def test_a_neural_default_too_late_for_live_gives_way_to_the_gmm(grid_shape_model: Any) -> None:
    from avlips.serve.server import live_converter
    from avlips.serve.session import LIVE_LATENCY_MS

    assert grid_shape_model.converter == "neural"
    late = StreamingConverter(grid_shape_model, "speech").algorithmic_latency * 1000.0
    assert late > LIVE_LATENCY_MS  # its +-100 ms input window and the 50 ms look-ahead
    chosen, note = live_converter(grid_shape_model, ServeSettings())
    assert chosen.converter == "gmm" and note is not None and f"{late:.0f} ms" in note and "--converter neural" in note
    asked, none = live_converter(grid_shape_model, ServeSettings(converter="neural"))  # asked for: it serves
    assert asked.converter == "neural" and none is None
    gmm_default = dataclasses.replace(grid_shape_model, converter="gmm")
    assert live_converter(gmm_default, ServeSettings()) == (ServeSettings(), None)
    no_gmm = dataclasses.replace(grid_shape_model, gmm=None)
    assert live_converter(no_gmm, ServeSettings()) == (ServeSettings(), None)  # nothing else to serve with


def test_an_overloaded_server_sheds_its_newest_connection_not_all(monkeypatch: pytest.MonkeyPatch) -> None:
    """Connections fall behind together on shared cores: the newest goes (shed), the others get time to catch up;
    one twice the limit behind goes regardless (eight clients on two cores had all been closed at once)."""
    import avlips.serve.server as srv

    class Stub:
        def __init__(self) -> None:
            self.shed_with: list[str] = []
            self.failed: Exception | None = None
            self.lag_mark: tuple[float, float] | None = None
            self.lag_growing = True

        def shed(self, exc: Exception) -> None:
            self.shed_with.append(str(exc))
            self.failed = exc

    server = LipsServer(None, ServeSettings(limits=Limits(max_queue_s=2.0)))  # type: ignore[arg-type]
    old, middle, new = Stub(), Stub(), Stub()
    server._open = [old, middle, new]  # type: ignore[list-item]
    clock = [100.0]
    monkeypatch.setattr(srv.time, "monotonic", lambda: clock[0])
    assert server.overloaded(old, 2.5) is False and len(new.shed_with) == 1  # the newest is shed, the old stays
    assert "cannot keep up with 3 connections" in new.shed_with[0]
    assert server.overloaded(middle, 2.5) is False and middle.shed_with == []  # within the grace: nobody goes
    assert server.overloaded(old, 2.0 * srv.SHED_CAP + 0.5) is True  # far behind: it goes itself
    clock[0] += srv.SHED_GRACE_S
    assert server.overloaded(old, 2.6) is False and middle.shed_with == []  # catching up (lag not grown): none goes
    clock[0] += srv.SHED_GRACE_S
    # still falling behind: the next newest goes (the one shed before is still open, its close not yet answered)
    assert server.overloaded(old, 3.5) is False and len(middle.shed_with) == 1 and len(new.shed_with) == 1
    clock[0] += srv.SHED_GRACE_S
    assert server.overloaded(old, 4.0) is True  # the last one left, falling behind: it goes itself
    assert old.shed_with == []
