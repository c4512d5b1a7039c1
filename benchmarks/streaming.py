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

Each for the joint GMM and, beside it, the neural converter of the same model (the default network, inputs at
+-300 ms, and one per extra ``--neural-context-ms``, fitted on the same clips): its offline peer is
``convert_statics(..., converter="neural")``, and its algorithmic latency is the look-ahead + the network's right
reach + 10 ms.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from avlips.animate import AnimationInputs, prepare_inputs
from avlips.corpus import extract_recording
from avlips.features.config import FeatureConfig
from avlips.features.face import FaceTracker
from avlips.media import read_audio, read_video
from avlips.model.convert import convert_statics
from avlips.model.inputs import utterance_streams
from avlips.model.neural import NeuralSettings
from avlips.modes import uses_au
from avlips.streaming import StreamingConverter
from avlips.streaming.live import run_live
from avlips.training import TrainSettings, fit_neural, train_model

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid" / "s1" / "video"
LOOKAHEADS = (0, 25, 50, 100, 200, 400)


def offline(model: Any, inputs: AnimationInputs, mode: str, converter: str) -> np.ndarray:
    """The offline conversion of a whole clip (what ``avlips animate`` converts), by either converter."""
    statics = {"mfcc": inputs.mfcc}
    missing = None
    if uses_au(mode):
        interp = model.preparation.interpolation
        statics["au"] = inputs.au_on_mfcc_clock(interp)
        missing = inputs.au_missing_on_mfcc_clock(interp)
    return convert_statics(model, statics, mode, au_missing=missing, converter=converter)


def stream_clip(
    model: Any, mode: str, clip: Path, landmarks: list[Any] | None, lookahead: float, past: float, converter: str
) -> Any:
    """The streaming trajectory of a clip (AUs from landmarks tracked beforehand, pushed as the audio reaches them)."""
    cfg = model.feature_config
    sound = read_audio(clip, sample_rate=cfg.sample_rate)
    x = np.asarray(sound.samples)
    conv = StreamingConverter(model, mode, lookahead_ms=lookahead, past_ms=past, converter=converter)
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
    parser.add_argument("--neural-context-ms", type=float, nargs="*", default=[100.0],
                        help="input half-widths of further neural converters, beside the default 300 ms "
                        "(stride 20 ms; default: 100)")  # fmt: skip
    args = parser.parse_args()

    paths = sorted(args.data.glob("*.mpg"))
    if len(paths) < args.train_clips + args.test_clips:
        raise SystemExit(f"{args.data}: need {args.train_clips + args.test_clips} clips, found {len(paths)}")
    cfg = FeatureConfig()
    t0 = time.perf_counter()
    feats = [extract_recording(p, config=cfg) for p in paths[: args.train_clips]]
    model = train_model(feats, TrainSettings(mixtures=args.mixtures, criterion="ml", max_iter=30, converter="neural"),
                        quiet=True)  # fmt: skip
    default_ms = model.neural.lookahead_frames * 1000.0 / cfg.frame_rate
    # (name, model, converter): the GMM and the neural converters, all on the same basis and normalisation
    systems: list[tuple[str, Any, str]] = [("gmm", model, "gmm"), (f"neural {default_ms:g} ms", model, "neural")]
    aligned = [utterance_streams(u, model) for u in feats]
    for ms in args.neural_context_ms:
        context = int(round(ms * cfg.frame_rate / 1000.0))
        settings = NeuralSettings(context=context, stride=max(1, int(round(20.0 * cfg.frame_rate / 1000.0))))
        other = dataclasses.replace(model, neural=fit_neural(model, aligned, settings))
        systems.append((f"neural {ms:g} ms", other, "neural"))
    tests = paths[args.train_clips : args.train_clips + args.test_clips]
    print(f"model: {args.mixtures} mixtures (ML) on {args.train_clips} s1 clips, and neural converters (default "
          f"network, inputs at +-{default_ms:g} ms{''.join(f', +-{ms:g} ms' for ms in args.neural_context_ms)}) on "
          f"the same clips, trained in {time.perf_counter() - t0:.0f} s; streaming {len(tests)} other clips in "
          "10 ms chunks")  # fmt: skip

    # ---- latency and compute, with the offline peer
    print(
        f"\nlook-ahead {args.lookahead_ms:g} ms                  algorithmic  latency ms        compute ms per 10 ms "
        "of speech                   offline peer      streaming /"
    )
    print("                                          ms   median / p99      wall / CPU                           "
          "wall / CPU       offline (CPU)")  # fmt: skip
    with FaceTracker() as tracker:
        # warm-up, not timed: librosa's first call compiles, the compiled MLPG kernel and mediapipe load
        for mode in ("speech", "speech+au"):
            video = paths[0] if mode != "speech" else None
            for _, m, which in systems[:2]:
                offline(m, prepare_inputs(paths[0], cfg, video=video), mode, which)
                run_live(m, paths[0], video=video, mode=mode, tracker=tracker, converter=which)
        for sys_name, m, which in systems:
            for mode, delay in (("speech", 0.0), ("speech+au", 0.0), ("speech+au", 40.0)):
                lat, wall, cpu, track, dur = [], 0.0, 0.0, 0.0, 0.0
                off_wall = off_cpu = 0.0
                for clip in tests:
                    video = clip if mode != "speech" else None
                    tracker.reset()
                    rep = run_live(m, clip, video=video, mode=mode, lookahead_ms=args.lookahead_ms, tracker=tracker,
                                   video_delay_ms=delay, converter=which)  # fmt: skip
                    lat.append(rep.latencies)
                    wall, cpu, dur = wall + rep.compute_seconds, cpu + rep.cpu_seconds, dur + rep.duration
                    track += rep.tracking_seconds
                    w0, c0 = time.perf_counter(), time.process_time()
                    offline(m, prepare_inputs(clip, cfg, video=video), mode, which)
                    off_wall += time.perf_counter() - w0
                    off_cpu += time.process_time() - c0
                lats = np.concatenate(lat) * 1000.0
                per = 10.0 / (dur * 1000.0) * 1000.0  # ms per 10 ms of speech, per second of compute
                name = f"{sys_name}: {mode}" + (f", AUs {delay:g} ms older" if delay else "")
                line = (
                    f"{name:40s} {rep.algorithmic_latency * 1000:5.1f}   "
                    f"{np.median(lats):6.1f} / {np.percentile(lats, 99):6.1f}      "
                    f"{wall * per:6.3f} / {cpu * per:6.3f}"
                )
                line += f" (tracking {track * per:.3f} wall)" if track else " " * 23
                line += f"   {off_wall * per:6.3f} / {off_cpu * per:6.3f}    {cpu / off_cpu:5.2f}"
                print(line)  # fmt: skip

        # ---- convergence to the offline conversion
        print("\nconvergence: RMS(streaming - offline) / RMS(offline), mean over clips; algorithmic latency in ms")
        header = "look-ahead ms   past ms"
        for sys_name, _, _ in systems:
            header += f" | {sys_name + ': latency':>20s}   speech  speech+au"
        print(header)
        modes = ("speech", "speech+au")
        refs: dict[tuple[str, str], list[np.ndarray]] = {(n, mode): [] for n, _, _ in systems for mode in modes}
        marks: list[list[Any]] = []
        for clip in tests:
            plain, with_video = prepare_inputs(clip, cfg), prepare_inputs(clip, cfg, video=clip)
            for sys_name, m, which in systems:
                refs[(sys_name, "speech")].append(offline(m, plain, "speech", which))
                refs[(sys_name, "speech+au")].append(offline(m, with_video, "speech+au", which))
            tracker.reset()
            marks.append([tracker.process(f) for f in read_video(clip).frames])
        for la, past in [(la, 250.0) for la in LOOKAHEADS] + [(200, 1000.0), (400, 1000.0), (1000, 3000.0)]:
            line = f"{la:10g} {past:9g}"
            for sys_name, m, which in systems:
                row = []
                for mode in modes:
                    errs = []
                    for clip, ref, lm in zip(tests, refs[(sys_name, mode)], marks, strict=True):
                        y = stream_clip(m, mode, clip, lm if mode != "speech" else None, la, past, which)
                        errs.append(np.sqrt(np.mean((y - ref) ** 2)) / np.sqrt(np.mean(ref**2)))
                    row.append(float(np.mean(errs)))
                latency = StreamingConverter(m, "speech", lookahead_ms=la, converter=which).algorithmic_latency
                line += f" | {latency * 1000:20.0f}   {row[0]:6.4f}     {row[1]:6.4f}"
            print(line)


if __name__ == "__main__":
    main()
