"""Speed of ``avlips animate`` from audio to mp4, against real time at 25 fps (goal: at least 4 times real time).

Run from the project root (one process; the machine's other load changes the figures, so run it on a quiet machine)::

    nice .venv/bin/python benchmarks/animate.py --train-clips 6 --speech-clips 10

A small model is trained first on GRID s1 clips (not timed). The driving speech is the audio of ``--speech-clips``
other s1 clips joined into one wav (about 3 s each). Timed, after one warm-up call (librosa's first call compiles):

- ``speech -> avatar``: ``animate(model, audio=wav, output=mp4)`` in speech mode on the model's reference face
  (decode + MFCC + conversion + render + H.264/AAC encode), the benchmark's goal;
- ``speech+au -> video``: ``animate(model, audio=clip, video=clip, output=mp4)`` on one clip, which adds face
  tracking, AUs and mouth transforms (reported, no goal).

It prints the breakdown per stage (ms per output frame), the output frames per second and the ratio to real time
(25 fps): ``x real time`` = output fps / 25.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from avlips.animate import animate
from avlips.corpus import extract_recording
from avlips.features.config import FeatureConfig
from avlips.media import Audio, read_audio, write_audio
from avlips.training import TrainSettings, train_model

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid" / "s1" / "video"
REAL_TIME_FPS = 25.0
STAGES = ("decode", "features", "conversion", "render", "encode")


def report(name: str, seconds: float, n_frames: int, timings: dict[str, float]) -> None:
    fps = n_frames / seconds
    parts = ", ".join(f"{k} {1000 * timings.get(k, 0.0) / n_frames:.2f}" for k in STAGES)
    other = seconds - sum(timings.get(k, 0.0) for k in STAGES)
    print(
        f"{name}: {n_frames} frames in {seconds:.2f} s = {fps:.1f} fps = {fps / REAL_TIME_FPS:.2f} x real time (25 fps)"
    )
    print(f"    ms per frame: {parts}, other {1000 * other / n_frames:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DATA, help="folder of GRID s1 .mpg clips")
    parser.add_argument("--train-clips", type=int, default=6, help="clips the model is trained on (default 6)")
    parser.add_argument("--speech-clips", type=int, default=10, help="clips joined as the speech (default 10)")
    parser.add_argument("--mixtures", type=int, default=16, help="GMM components of the model (default 16)")
    parser.add_argument("--repeats", type=int, default=2, help="timed runs of each case, the best kept (default 2)")
    parser.add_argument("--model", type=Path, help="animate with this model file instead of training a small one")
    parser.add_argument("--renderer", choices=("samples", "pca"), help="the renderer (default: animate's)")
    args = parser.parse_args()

    paths = sorted(args.data.glob("*.mpg"))
    if len(paths) < args.train_clips + args.speech_clips:
        raise SystemExit(f"{args.data}: need {args.train_clips + args.speech_clips} clips, found {len(paths)}")
    config = FeatureConfig()
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        t0 = time.perf_counter()
        model_path = args.model or tmp / "model.npz"
        if args.model is None:
            features = [extract_recording(p, config=config) for p in paths[: args.train_clips]]
            model = train_model(
                features,
                TrainSettings(mixtures=args.mixtures, criterion="ml", max_iter=30, converter="gmm"),
                quiet=True,
            )
            model.save(model_path)
            trained = time.perf_counter() - t0
            print(f"model: {args.mixtures} mixtures on {args.train_clips} clips, trained in {trained:.1f} s (untimed)")
        else:
            print(f"model: {args.model}")

        speech_paths = paths[args.train_clips : args.train_clips + args.speech_clips]
        sounds = [read_audio(p) for p in speech_paths]
        wav = tmp / "speech.wav"
        write_audio(wav, Audio(np.concatenate([s.samples for s in sounds]), sounds[0].sample_rate))
        duration = sum(s.duration for s in sounds)
        print(f"driving speech: {len(sounds)} clips joined, {duration:.1f} s at {sounds[0].sample_rate} Hz")

        animate(model_path, audio=speech_paths[0], output=tmp / "warmup.mp4", renderer=args.renderer)  # compiles
        clip = speech_paths[0]
        cases: list[tuple[str, Path, Path | None]] = [
            ("speech -> avatar mp4", wav, None),
            ("speech+au -> video mp4 (1 clip, face tracking included)", clip, clip),
        ]
        for name, audio, video in cases:
            best: tuple[float, int, dict[str, float]] | None = None
            for _ in range(args.repeats):
                t = time.perf_counter()
                result = animate(
                    model_path, audio=audio, video=video, output=tmp / "out.mp4", quiet=True, renderer=args.renderer
                )
                seconds = time.perf_counter() - t
                if best is None or seconds < best[0]:
                    best = (seconds, result.n_frames, result.timings)
            assert best is not None
            report(name, *best)


if __name__ == "__main__":
    main()
