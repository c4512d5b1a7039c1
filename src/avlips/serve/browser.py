"""Drive the live-avatar page in headless Chromium with fake capture devices fed a recording (tests, benchmarks).

Uses the system's Chromium and chromedriver (Debian's ``chromium`` and ``chromium-driver``) through Selenium; nothing
is downloaded. Chromium's fake devices play a WAV (``--use-file-for-fake-audio-capture``, looped) and a Y4M video
(``--use-file-for-fake-video-capture``) as microphone and camera, so the page runs exactly as with a person in front
of it. :func:`browser_problem` says why no browser session can be had here (None when one can).
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import os
import shutil
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

CHROMIUM = ("/usr/bin/chromium", "/usr/bin/chromium-browser")
CHROMEDRIVER = ("/usr/bin/chromedriver",)


def _first(paths: tuple[str, ...], name: str) -> str | None:
    for p in paths:
        if os.access(p, os.X_OK):
            return p
    return shutil.which(name)


def browser_problem() -> str | None:
    """Why the page cannot be driven here (no Selenium, no Chromium, no chromedriver), or None."""
    if importlib.util.find_spec("selenium") is None:
        return "selenium is not installed (the dev extra)"
    if _first(CHROMIUM, "chromium") is None:
        return "no Chromium (apt-get install chromium; .ci/run installs it)"
    if _first(CHROMEDRIVER, "chromedriver") is None:
        return "no chromedriver (apt-get install chromium-driver; .ci/run installs it)"
    return None


def fake_audio(source: str | os.PathLike[str], path: str | os.PathLike[str], *, silence_s: float = 1.5,
               rate: int = 48000) -> tuple[float, float]:  # fmt: skip
    """A WAV for the fake microphone: ``silence_s`` of silence, the recording's speech, ``silence_s`` again.

    Returns the speech's span ``(start, end)`` in seconds within the file (it loops in Chromium).
    """
    from avlips.media import Audio, read_audio, write_audio

    speech = np.asarray(read_audio(source, sample_rate=rate).samples, dtype=np.float32)
    pad = np.zeros(int(silence_s * rate), dtype=np.float32)
    write_audio(path, Audio(np.concatenate([pad, speech, pad]), rate))
    return silence_s, silence_s + speech.size / rate


def fake_video(source: str | os.PathLike[str], path: str | os.PathLike[str], *, seconds: float | None = None) -> float:
    """A Y4M (raw YUV 4:2:0) of the recording's frames for the fake camera (looped by Chromium); its frame rate."""
    import av

    from avlips.media import iter_video

    frames = [f for _, f in iter_video(source)]
    fps = 25
    out = av.open(str(path), "w", format="yuv4mpegpipe")
    try:
        stream = out.add_stream("rawvideo", rate=fps)
        stream.pix_fmt = "yuv420p"
        stream.height, stream.width = frames[0].shape[:2]
        n = len(frames) if seconds is None else int(seconds * fps)
        for i in range(n):
            frame = av.VideoFrame.from_ndarray(frames[i % len(frames)], format="rgb24").reformat(format="yuv420p")
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    finally:
        out.close()
    return float(fps)


@contextlib.contextmanager
def background_server(assets: Any, settings: Any, host: str = "127.0.0.1") -> Iterator[Any]:
    """A :class:`~avlips.serve.server.LipsServer` on a free port, its event loop in a thread; stopped on exit."""
    from avlips.serve.server import LipsServer, start

    server = LipsServer(assets, settings, host=host, port=0)
    loop = asyncio.new_event_loop()
    started = threading.Event()
    holder: dict[str, Any] = {}

    def run() -> None:
        asyncio.set_event_loop(loop)
        try:
            holder["runner"] = loop.run_until_complete(start(server, host, 0))
        except BaseException as exc:  # noqa: BLE001 - reported to the caller below
            holder["error"] = exc
        started.set()
        if "runner" in holder:
            loop.run_forever()

    thread = threading.Thread(target=run, name="avlips-serve-test", daemon=True)
    thread.start()
    started.wait(30)
    if "error" in holder:
        raise holder["error"]
    try:
        yield server
    finally:
        if "runner" in holder:
            asyncio.run_coroutine_threadsafe(holder["runner"].cleanup(), loop).result(30)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(30)
        loop.close()


@dataclass
class PageRun:
    """What the page measured (``window.avlips``): its summary and its per-drawn-frame log."""

    summary: dict[str, Any]
    log: np.ndarray  # (n, 5): frame time (s), end-to-end latency (ms), mouth pixel change, audio RMS, processing ms
    console: list[Any]


def run_page(
    url: str,
    *,
    audio_wav: str | os.PathLike[str],
    video_y4m: str | os.PathLike[str] | None = None,
    seconds: float = 8.0,
    timeout: float = 90.0,
    on_tick: Any = None,
) -> PageRun:
    """Open ``url`` (the page, with ``?autostart=1``) in headless Chromium with the fake devices and let it run
    ``seconds`` after the first frame is drawn; ``on_tick(summary)`` every second."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chromium, driver_path = _first(CHROMIUM, "chromium"), _first(CHROMEDRIVER, "chromedriver")
    assert chromium and driver_path, browser_problem()
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in (
        "--headless=new",
        "--no-sandbox",  # CI runs as root
        "--disable-dev-shm-usage",
        "--use-fake-ui-for-media-stream",
        "--use-fake-device-for-media-stream",
        f"--use-file-for-fake-audio-capture={Path(audio_wav).resolve()}",
        "--autoplay-policy=no-user-gesture-required",
        "--disable-background-timer-throttling",
        "--disable-renderer-backgrounding",
        "--enable-precise-memory-info",
        "--no-first-run",
        "--disable-extensions",
        "--disable-component-update",
        "--disable-sync",
        "--metrics-recording-only",
        "--disable-default-apps",
    ):
        options.add_argument(arg)
    if video_y4m is not None:
        options.add_argument(f"--use-file-for-fake-video-capture={Path(video_y4m).resolve()}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=driver_path), options=options)
    try:
        driver.set_script_timeout(30)
        driver.get(url)
        deadline = time.monotonic() + timeout
        first_drawn: float | None = None
        summary: dict[str, Any] = {}
        next_tick = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            summary = driver.execute_script("return window.avlips ? window.avlips.summary() : null") or {}
            if summary.get("errors") or str(summary.get("status", "")).startswith(("error", "no microphone")):
                break
            if first_drawn is None and summary.get("drawn", 0) > 0:
                first_drawn = time.monotonic()
            if first_drawn is not None and time.monotonic() - first_drawn >= seconds:
                break
            if on_tick is not None and time.monotonic() >= next_tick:
                on_tick(summary)
                next_tick += 1.0
            time.sleep(0.25)
        log = driver.execute_script("return window.avlips ? window.avlips.state.log : []") or []
        try:
            console = driver.get_log("browser")
        except Exception:  # noqa: BLE001 - not every driver keeps the console
            console = []
        return PageRun(summary=summary, log=np.asarray(log, dtype=np.float64).reshape(-1, 5), console=console)
    finally:
        driver.quit()
