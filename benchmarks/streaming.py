"""Real-time conversion: latency, compute per 10 ms of speech, and convergence to the offline conversion.

Run from the project root (one process; other load on the machine lengthens the wall times, so the CPU time of the
process is printed beside them)::

    nice .venv/bin/python benchmarks/streaming.py --train-clips 8 --test-clips 5

A model is trained first on GRID s1 clips (ML, not timed). Then, on other s1 clips, each streamed in 10 ms chunks
through ``avlips.streaming.live.run_live`` (arrival of each chunk simulated at its stream time, compute measured):

- latency: from a frame's own time to its output (algorithmic look-ahead + waiting for the chunk + compute),
  median and 99th percentile over all frames, speech and speech+au (face tracked frame by frame), look-ahead 50 ms;
  goal < 80 ms;
- compute per 10 ms of speech, without AUs (goal < 1 ms) and with AUs, face tracking included (goal < 2 ms), wall and
  CPU (speech+au twice: with the freshest AUs, where a lips frame may wait for a camera frame to be tracked, and
  with AUs 40 ms older, where none waits); side by side with the peer, the offline conversion of ``avlips animate``
  (``prepare_inputs`` + ``convert_lips``: features and conversion of the whole clip at once), with the ratio
  streaming / offline;
- convergence: RMS difference between the streaming and the offline trajectories, relative to the RMS of the offline
  one, for look-aheads 0 to 400 ms (past context 250 ms, and longer for the last rows).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from avlips.animate import convert_lips, prepare_inputs
from avlips.corpus import extract_recording
from avlips.features.config import FeatureConfig
from avlips.features.face import FaceTracker
from avlips.media import read_audio, read_video
from avlips.streaming import StreamingConverter
from avlips.streaming.live import run_live
from avlips.training import TrainSettings, train_model

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid" / "s1" / "video"
LOOKAHEADS = (0, 25, 50, 100, 200, 400)


def stream_clip(model: Any, mode: str, clip: Path, landmarks: list[Any] | None, lookahead: float, past: float) -> Any:
    """The streaming trajectory of a clip (AUs from landmarks tracked beforehand, pushed as the audio reaches them)."""
    cfg = model.feature_config
    sound = read_audio(clip, sample_rate=cfg.sample_rate)
    x = np.asarray(sound.samples)
    conv = StreamingConverter(model, mode, lookahead_ms=lookahead, past_ms=past)
    vt = None if landmarks is None else read_video(clip).times - sound.start
    ys, k, chunk = [], 0, 160
    for i in range(0, x.size, chunk):
        conv.push_audio(x[i : i + chunk])
        while vt is not None and landmarks is not None and k < vt.size and vt[k] <= (i + chunk) / cfg.sample_rate:
            conv.push_landmarks(landmarks[k], vt[k])
            k += 1
        ys.append(conv.pull()[1])
    conv.flush()
    ys.append(conv.pull()[1])
    return np.concatenate(ys)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DATA, help="folder of GRID s1 .mpg clips")
    parser.add_argument("--train-clips", type=int, default=8, help="clips the model is trained on (default 8)")
    parser.add_argument("--test-clips", type=int, default=5, help="clips streamed (default 5)")
    parser.add_argument("--mixtures", type=int, default=32, help="GMM components (default 32)")
    parser.add_argument("--lookahead-ms", type=float, default=50.0, help="look-ahead of the timing runs (default 50)")
    args = parser.parse_args()

    paths = sorted(args.data.glob("*.mpg"))
    if len(paths) < args.train_clips + args.test_clips:
        raise SystemExit(f"{args.data}: need {args.train_clips + args.test_clips} clips, found {len(paths)}")
    cfg = FeatureConfig()
    t0 = time.perf_counter()
    feats = [extract_recording(p, config=cfg) for p in paths[: args.train_clips]]
    model = train_model(feats, TrainSettings(mixtures=args.mixtures, criterion="ml", max_iter=30), quiet=True)
    tests = paths[args.train_clips : args.train_clips + args.test_clips]
    print(f"model: {args.mixtures} mixtures (ML) on {args.train_clips} s1 clips, trained in "
          f"{time.perf_counter() - t0:.0f} s; streaming {len(tests)} other clips in 10 ms chunks")  # fmt: skip

    # ---- latency and compute, with the offline peer
    print(
        f"\nlook-ahead {args.lookahead_ms:g} ms           algorithmic  latency ms        compute ms per 10 ms of "
        "speech                   offline peer      streaming /"
    )
    print("                                   ms   median / p99      wall / CPU                           wall / CPU"
          "       offline (CPU)")  # fmt: skip
    with FaceTracker() as tracker:
        # warm-up, not timed: librosa's first call compiles, the compiled MLPG kernel and mediapipe load
        for mode in ("speech", "speech+au"):
            video = paths[0] if mode != "speech" else None
            convert_lips(model, prepare_inputs(paths[0], cfg, video=video), mode)
            run_live(model, paths[0], video=video, mode=mode, tracker=tracker)
        for mode, delay in (("speech", 0.0), ("speech+au", 0.0), ("speech+au", 40.0)):
            lat, wall, cpu, track, dur = [], 0.0, 0.0, 0.0, 0.0
            off_wall = off_cpu = 0.0
            for clip in tests:
                video = clip if mode != "speech" else None
                tracker.reset()
                rep = run_live(model, clip, video=video, mode=mode, lookahead_ms=args.lookahead_ms, tracker=tracker,
                               video_delay_ms=delay)  # fmt: skip
                lat.append(rep.latencies)
                wall, cpu, dur = wall + rep.compute_seconds, cpu + rep.cpu_seconds, dur + rep.duration
                track += rep.tracking_seconds
                w0, c0 = time.perf_counter(), time.process_time()
                convert_lips(model, prepare_inputs(clip, cfg, video=video), mode)
                off_wall += time.perf_counter() - w0
                off_cpu += time.process_time() - c0
            lats = np.concatenate(lat) * 1000.0
            per = 10.0 / (dur * 1000.0) * 1000.0  # ms per 10 ms of speech, per second of compute
            name = mode + (f", AUs {delay:g} ms older" if delay else "")
            line = (
                f"{name:28s} {rep.algorithmic_latency * 1000:5.1f}   "
                f"{np.median(lats):6.1f} / {np.percentile(lats, 99):6.1f}      "
                f"{wall * per:6.3f} / {cpu * per:6.3f}"
            )
            line += f" (tracking {track * per:.3f} wall)" if track else " " * 23
            line += f"   {off_wall * per:6.3f} / {off_cpu * per:6.3f}    {cpu / off_cpu:5.2f}"
            print(line)  # fmt: skip

        # ---- convergence to the offline conversion
        print("\nconvergence: RMS(streaming - offline) / RMS(offline), mean over clips")
        print("look-ahead ms   past ms   speech     speech+au")
        refs: dict[str, list[np.ndarray]] = {"speech": [], "speech+au": []}
        marks: list[list[Any]] = []
        for clip in tests:
            refs["speech"].append(convert_lips(model, prepare_inputs(clip, cfg), "speech"))
            refs["speech+au"].append(convert_lips(model, prepare_inputs(clip, cfg, video=clip), "speech+au"))
            tracker.reset()
            marks.append([tracker.process(f) for f in read_video(clip).frames])
        for la, past in [(la, 250.0) for la in LOOKAHEADS] + [(200, 1000.0), (400, 1000.0), (1000, 3000.0)]:
            row = []
            for mode in ("speech", "speech+au"):
                errs = []
                for clip, ref, lm in zip(tests, refs[mode], marks, strict=True):
                    y = stream_clip(model, mode, clip, lm if mode != "speech" else None, la, past)
                    errs.append(np.sqrt(np.mean((y - ref) ** 2)) / np.sqrt(np.mean(ref**2)))
                row.append(float(np.mean(errs)))
            print(f"{la:10g} {past:9g}   {row[0]:8.4f}   {row[1]:8.4f}")


if __name__ == "__main__":
    main()
