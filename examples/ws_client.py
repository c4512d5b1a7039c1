"""A WebSocket client of ``avlips serve``: stream a recording's speech at its own pace, print the lips frames.

    avlips serve model.npz &
    python examples/ws_client.py bbaf2n.mpg                 # ws://127.0.0.1:8750/ws, real time
    python examples/ws_client.py speech.wav --rate 48000 --jsonl > lips.jsonl

Each ``frames`` message holds a few frames (times on the audio clock, PCA coefficients) and the latency figures;
this client prints one JSON line per frame and, at the end, its own end-to-end latency (the time a frame arrived
minus the time its audio was sent, on this machine's clock) beside the server's figures. The protocol is
``avlips.serve.protocol`` (its docstring documents every message).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time

import aiohttp
import numpy as np

from avlips.media import read_audio
from avlips.serve.protocol import audio_message, hello_message


class Refused(Exception):
    """The server refused the session or closed it with an error (busy, overloaded, ...)."""


async def stream(
    url: str, samples: np.ndarray, rate: int, *, chunk_ms: float = 10.0, jsonl: bool = False, client: str = "ws_client"
) -> dict:
    """Send ``samples`` (mono, at ``rate``) at their own pace; returns ``ready``, the ``stats``/``end``/``note``
    messages and ``latency_ms``: each frame's arrival minus the capture (send) time of its audio, in ms."""
    chunk = max(1, int(rate * chunk_ms / 1000))
    latencies: list[float] = []
    info: dict = {}
    async with aiohttp.ClientSession() as http, http.ws_connect(url, max_msg_size=0) as ws:
        await ws.send_str(hello_message(rate, mode="speech", assets=False, client=client))
        ready = json.loads((await ws.receive()).data)
        if ready.get("type") != "ready":
            raise Refused(f"the server refused: {ready.get('code')}: {ready.get('message')}")
        info["ready"] = ready

        async def receive() -> None:
            async for msg in ws:
                if msg.type != aiohttp.WSMsgType.TEXT:
                    continue
                m = json.loads(msg.data)
                if m["type"] == "frames":
                    now = time.perf_counter() * 1000.0
                    lat = m["latency"]
                    # every per-frame field the server sends: lips, au, and where the model has them arkit,
                    # visemes, au_predicted, ... (the protocol's OPTIONAL_FIELDS)
                    fields = [k for k, v in m.items() if isinstance(v, list) and len(v) == len(m["times"])]
                    for i, t in enumerate(m["times"]):
                        if lat["capture_ms"] is not None:  # the chunk's send time, echoed
                            latencies.append(now - (lat["capture_ms"] - 1000.0 * (lat["input_end"] - t)))
                        if jsonl:
                            frame = {"t": t, **{k: m[k][i] for k in fields if k != "times"}}
                            print(json.dumps(frame), flush=True)
                elif m["type"] in ("stats", "end", "error", "note"):
                    info.setdefault(m["type"], []).append(m)
                    if m["type"] == "error":
                        raise Refused(f"the server refused: {m['code']}: {m['message']}")

        reader = asyncio.create_task(receive())
        t0 = time.perf_counter()
        for seq, i in enumerate(range(0, samples.size, chunk)):
            # a live source delivers each chunk when its last sample is captured (the server refuses faster)
            await asyncio.sleep(max(0.0, t0 + (i + chunk) / rate - time.perf_counter()))
            if reader.done():  # the server closed the session (its error is raised below)
                break
            await ws.send_bytes(audio_message(samples[i : i + chunk], seq=seq, capture_ms=time.perf_counter() * 1e3))
        info["send_late_s"] = time.perf_counter() - (t0 + samples.size / rate)  # behind the pace at the end?
        if not reader.done():
            await ws.send_str(json.dumps({"type": "end"}))
        await reader
        if "end" not in info:  # the server went away (stopped: 1001) before the session's end
            raise Refused(f"the server closed the session before its end (close code {ws.close_code})")
    info["latency_ms"] = np.asarray(latencies)
    return info


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("audio", help="a file with an audio track")
    p.add_argument("--url", default="ws://127.0.0.1:8750/ws")
    p.add_argument("--rate", type=int, default=48000, help="sample rate to send at (the server resamples)")
    p.add_argument("--chunk-ms", type=float, default=10.0)
    p.add_argument("--jsonl", action="store_true", help="print each frame as a JSON line on stdout")
    args = p.parse_args()
    samples = np.asarray(read_audio(args.audio, sample_rate=args.rate).samples, dtype=np.float32)
    try:
        info = asyncio.run(stream(args.url, samples, args.rate, chunk_ms=args.chunk_ms, jsonl=args.jsonl))
    except Refused as exc:
        raise SystemExit(str(exc)) from None
    ready = info["ready"]
    ms = info["latency_ms"][:-40]  # the last frames come out only when the stream ends
    lat = {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99))} if ms.size else {}
    print(f"converter {ready['converter']}, algorithmic latency {ready['algorithmic_latency_ms']} ms, resampler "
          f"{ready['resampler_ms']} ms; client-side latency median {lat.get('median', float('nan')):.1f} ms, "
          f"p99 {lat.get('p99', float('nan')):.1f} ms; {info.get('end', [{}])[-1].get('frames')} frames",
          file=sys.stderr)  # fmt: skip


if __name__ == "__main__":
    main()
