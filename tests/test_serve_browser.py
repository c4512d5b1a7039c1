"""The live-avatar page in a real browser: headless Chromium (Debian's) driven by Selenium, its fake microphone and
camera fed a real GRID recording. Marked slow (``make test-all``); skipped, saying why, without Chromium."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from avlips.serve.browser import background_server, browser_problem, fake_audio, fake_video, run_page
from avlips.serve.session import ServeAssets, ServeSettings
from test_serve import small_model

pytestmark = [pytest.mark.slow, pytest.mark.realdata]


@pytest.fixture(scope="module")
def browser() -> None:
    problem = browser_problem()
    if problem:
        pytest.skip(f"no browser for the page tests: {problem}")


@pytest.fixture(scope="module")
def assets(s1_videos: list[Path]) -> ServeAssets:
    return ServeAssets.from_model(small_model(tuple(s1_videos[:3])))


@pytest.fixture(scope="module")
def media(s1_videos: list[Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    folder = tmp_path_factory.mktemp("fake-devices")
    clip = s1_videos[10]  # not a training clip
    span = fake_audio(clip, folder / "speech.wav", silence_s=1.5)
    fake_video(clip, folder / "face.y4m")
    return {"wav": folder / "speech.wav", "y4m": folder / "face.y4m", "span": span}


def test_page_animates_the_mouth_from_the_microphone(browser: None, assets: ServeAssets, media: dict[str, Any]) -> None:
    with background_server(assets, ServeSettings()) as server:
        run = run_page(f"http://127.0.0.1:{server.port}/?autostart=1", audio_wav=media["wav"], seconds=9.0)
    s = run.summary
    assert s["errors"] == [] and s["status"] == "live", (s, run.console)
    assert s["ready"]["mode"] == "speech" and s["frames"] > 1000 and s["drawn"] > 100
    latency, change, rms = run.log[:, 1], run.log[:, 2], run.log[:, 3]
    # the mouth moves during speech and rests in silence (the fake microphone plays 1.5 s of silence, the clip,
    # 1.5 s of silence, looped; the page knows the loudness of the audio at each frame's time)
    speech, silence = rms > 0.01, rms < 1e-4
    assert speech.sum() > 30 and silence.sum() > 30
    assert np.mean(change[speech]) > 2.5 * np.mean(change[silence])
    # the page measured the latency from capture to drawing: never below what the converter must wait for
    algorithmic = s["ready"]["algorithmic_latency_ms"]
    assert latency.min() >= algorithmic - 2.0, (latency.min(), algorithmic)
    assert s["p50"] >= algorithmic and s["n"] == s["drawn"]
    print(
        f"\npage latency (speech): median {s['p50']} ms, p99 {s['p99']} ms over {s['n']} frames drawn; "
        f"algorithmic {algorithmic} ms; server CPU share {s['stats']['cpu_share']}"
    )


def test_page_sends_the_camera_and_gets_aus(browser: None, assets: ServeAssets, media: dict[str, Any]) -> None:
    with background_server(assets, ServeSettings()) as server:
        run = run_page(f"http://127.0.0.1:{server.port}/?autostart=1&camera=1", audio_wav=media["wav"],
                       video_y4m=media["y4m"], seconds=9.0)  # fmt: skip
    s = run.summary
    assert s["errors"] == [] and s["status"] == "live", (s, run.console)
    assert s["ready"]["mode"] == "speech+au" and s["cameraFrames"] > 100
    assert s["auFrames"] > 300, s  # the face in the camera drives the AUs (after the canonical face's 0.4 s)
    assert s["stats"]["tracking_cpu_s"] > 0
    assert run.log[:, 1].min() >= s["ready"]["algorithmic_latency_ms"] - 2.0
    print(
        f"\npage latency (speech + camera): median {s['p50']} ms, p99 {s['p99']} ms over {s['n']} frames; "
        f"camera frame capture to send {s['cameraDelayMs']:.1f} ms; dropped {s['stats']['video_dropped']}"
    )
