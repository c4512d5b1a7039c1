"""``avlips serve`` under load: concurrent speech connections in real time, each connection's CPU share, the page's
end-to-end latency in headless Chromium, and a soak of any length with the server's memory sampled.

    .venv/bin/python benchmarks/serve.py MODEL clients [--connections 4] [--seconds 30] [--converter gmm]
    .venv/bin/python benchmarks/serve.py MODEL browser [--seconds 30] [--camera] [--converter gmm] [--repeat 3]
    .venv/bin/python benchmarks/serve.py MODEL browser --seconds 600          # the 10-minute soak

The server runs as its own process (``avlips serve MODEL --port 0``), as a user would run it. ``clients``: this
process plays a GRID clip (1.5 s of silence on each side, looped for ``--seconds``) on each connection at the pace of
a microphone (10 ms chunks at 48 kHz) and times every frame from the moment its audio was sent; a connection keeps
up in real time when its frames do not fall behind (the lag of its last frames stays at the algorithmic latency).
``browser``: the page with Chromium's fake microphone (and camera) fed the same recording; its own latency figures
(audio captured to mouth drawn, see the README). Both sample the server's resident memory and CPU time from /proc.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RATE = 48000


def _clip() -> Path:
    data = Path(os.environ.get("AVLIPS_DATA", ROOT.parent / "shared" / "data"))
    clips = sorted((data / "grid" / "s1" / "video").glob("*.mpg"))
    if not clips:
        raise SystemExit(f"no GRID clips under {data}")
    return clips[10]


def _proc_stats(pid: int) -> tuple[float, float]:
    """(resident MB, CPU seconds user + system) of a process, from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    cpu = (int(fields[11]) + int(fields[12])) / ticks
    with open(f"/proc/{pid}/status") as f:
        rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024
    return rss, cpu


class Server:
    """``avlips serve MODEL --port 0`` in a subprocess; ``url`` once it listens."""

    def __init__(self, model: str, converter: str | None, connections: int) -> None:
        cmd = [str(Path(sys.executable).parent / "avlips"), "serve", model, "--port", "0",
               "--max-connections", str(max(connections, 8))]  # fmt: skip
        if converter:
            cmd += ["--converter", converter]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line.startswith("serving"):
            raise SystemExit(f"serve did not start: {line!r}")
        self.url = line.split()[1]
        self.line = line.strip()

    def stats(self) -> tuple[float, float]:
        return _proc_stats(self.proc.pid)

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(timeout=30)


def _speech(seconds: float) -> np.ndarray:
    from avlips.media import read_audio

    x = np.asarray(read_audio(_clip(), sample_rate=RATE).samples, dtype=np.float32)
    pad = np.zeros(int(1.5 * RATE), dtype=np.float32)
    loop = np.concatenate([pad, x, pad])
    return np.resize(loop, int(seconds * RATE))


async def _client(url: str, x: np.ndarray, index: int) -> dict[str, Any]:
    """One connection playing ``x`` at its pace (examples/ws_client.py's stream), summarised."""
    sys.path.insert(0, str(ROOT / "examples"))
    from ws_client import Refused, stream

    try:
        info = await stream(url.replace("http", "ws") + "ws", x, RATE, client=f"bench {index}")
    except Refused as refused:  # the server closed it (overloaded: shed)
        return {"refused": str(refused)}
    ms = info["latency_ms"][: max(1, info["latency_ms"].size - 100)]  # the last frames wait for the end
    stats = info.get("stats", [])
    cpu = [s["cpu_share"] for s in stats[1:-1]] or [s["cpu_share"] for s in stats]
    return {"p50": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max()),
            "frames": int(info["latency_ms"].size), "cpu_share": float(np.mean(cpu)),
            "cpu_share_max": float(np.max(cpu)),
            "send_late_s": info["send_late_s"], "algorithmic": info["ready"]["algorithmic_latency_ms"]}  # fmt: skip


def clients(args: argparse.Namespace) -> None:
    x = _speech(args.seconds)
    server = Server(args.model, args.converter, args.connections)
    rss0, cpu0 = server.stats()
    samples: list[tuple[float, float]] = []

    async def run() -> list[dict[str, Any]]:
        async def sample() -> None:
            while True:
                samples.append(server.stats())
                await asyncio.sleep(1.0)

        sampler = asyncio.create_task(sample())
        out = await asyncio.gather(*[_client(server.url, x, i) for i in range(args.connections)])
        sampler.cancel()
        return list(out)

    try:
        t0 = time.perf_counter()
        results = asyncio.run(run())
        wall = time.perf_counter() - t0
        rss1, cpu1 = server.stats()
    finally:
        server.stop()
    print(
        f"{server.line}\n{args.connections} connections x {args.seconds:g} s of speech (load average before/after "
        f"{args.load0:.1f}/{os.getloadavg()[0]:.1f}, {os.cpu_count()} cores)"
    )
    for i, r in enumerate(results):
        if "refused" in r:
            print(f"  connection {i}: {r['refused']}")
            continue
        print(
            f"  connection {i}: latency median {r['p50']:.1f} ms, p99 {r['p99']:.1f} ms, max {r['max']:.1f} ms "
            f"(algorithmic {r['algorithmic']} ms); {r['frames']} frames; CPU share {r['cpu_share']:.3f} of a core "
            f"(max {r['cpu_share_max']:.3f}); sending {r['send_late_s'] * 1000:.0f} ms behind the pace at the end"
        )
    print(
        f"  server process: CPU {(cpu1 - cpu0) / wall:.2f} cores over {wall:.1f} s "
        f"({(cpu1 - cpu0) / wall / args.connections:.3f} per connection, all threads); resident memory "
        f"{rss0:.0f} MB idle, {max(s[0] for s in samples):.0f} MB peak, {rss1:.0f} MB at the end"
    )


def browser(args: argparse.Namespace) -> None:
    from avlips.serve.browser import browser_problem, fake_audio, fake_video, run_page

    problem = browser_problem()
    if problem:
        raise SystemExit(problem)
    tmp = Path(tempfile.mkdtemp())
    fake_audio(_clip(), tmp / "speech.wav")
    if args.camera:
        fake_video(_clip(), tmp / "face.y4m")
    server = Server(args.model, args.converter, 1)
    print(f"{server.line}; load average {args.load0:.1f}")
    memory: list[tuple[float, float, float | None]] = []
    t0 = time.perf_counter()

    def tick(summary: dict[str, Any]) -> None:
        if int(time.perf_counter() - t0) % 10 == 0:
            memory.append((time.perf_counter() - t0, server.stats()[0], summary.get("heap")))

    try:
        for r in range(args.repeat):
            run = run_page(server.url + "?autostart=1" + ("&camera=1" if args.camera else ""),
                           audio_wav=tmp / "speech.wav", video_y4m=tmp / "face.y4m" if args.camera else None,
                           seconds=args.seconds, timeout=args.seconds + 120, on_tick=tick)  # fmt: skip
            s = run.summary
            if s.get("errors"):
                raise SystemExit(f"the page reported errors: {s['errors']}")
            drawn_fps = s["drawn"] / max(s["seconds"], 1e-9)
            frames_fps = s["frames"] / max(s["seconds"], 1e-9)
            print(f"run {r + 1}: {'speech + camera' if args.camera else 'speech'}, {s['seconds']:.0f} s: latency "
                  f"median {s['p50']} ms, p99 {s['p99']} ms, max {s['max']} ms over {s['n']} frames drawn "
                  f"({drawn_fps:.1f}/s; {frames_fps:.0f} lips frames/s received); algorithmic "
                  f"{s['ready']['algorithmic_latency_ms']} ms; server CPU share {s['stats']['cpu_share']:.3f}"
                  + (f"; camera frames {s['cameraFrames']} (capture to send {s['cameraDelayMs']:.1f} ms), "
                     f"dropped {s['stats']['video_dropped']}" if args.camera else ""))  # fmt: skip
        if memory:
            first, last = memory[0], memory[-1]
            print(
                f"server resident memory {first[1]:.0f} MB at {first[0]:.0f} s, {last[1]:.0f} MB at {last[0]:.0f} s "
                f"(peak {max(m[1] for m in memory):.0f}); page JS heap {first[2]} -> {last[2]} bytes"
            )
    finally:
        server.stop()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model")
    p.add_argument("what", choices=("clients", "browser"))
    p.add_argument("--connections", type=int, default=4)
    p.add_argument("--seconds", type=float, default=30.0, help="length of each session (the soak: 600)")
    p.add_argument("--converter", choices=("gmm", "neural"))
    p.add_argument("--camera", action="store_true", help="browser: the fake camera too (speech+au)")
    p.add_argument("--repeat", type=int, default=1, help="browser: sessions one after the other")
    args = p.parse_args()
    args.load0 = os.getloadavg()[0]
    (clients if args.what == "clients" else browser)(args)


if __name__ == "__main__":
    main()
