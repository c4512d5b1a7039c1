"""Peak memory of ``avlips animate`` and ``avlips live`` against the length of the driving audio (goal: at most
100 MB more for 20 minutes than for 3 seconds).

Run from the project root (about 5-10 minutes on the shared 2-core machine)::

    nice .venv/bin/python benchmarks/memory.py

A small model is trained first (8 mixtures, ML, 10 EM iterations, on ``--train-clips`` GRID s1 clips; not
measured). The driving speech of each length is the audio of other s1 clips joined end to end, over and over, into
one ``.wav`` in a temporary folder (written block by block, so this process never holds it). Each command then runs
in a subprocess of its own, and its peak resident set size comes from ``os.wait4``, the kernel's figure for that
child alone:

- ``avlips animate MODEL --audio LONG.wav -o out.csv`` (speech, trajectory export);
- ``avlips animate MODEL --audio LONG.wav -o out.mp4`` (speech, rendered into the model's reference face and
  encoded; ``--no-mp4-above S`` skips it above S seconds, as the render is the slow part);
- ``avlips live MODEL --audio LONG.wav -o out.csv`` (the streaming converter in 10 ms chunks).

It prints a table of peak RSS (MB) per command and length and the growth from the shortest to the longest.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DATA = Path(os.environ.get("AVLIPS_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
LENGTHS = (3.0, 60.0, 300.0, 1200.0)
GOAL_MB = 100.0


def clips_folder(data: Path) -> Path:
    """The GRID s1 clips under ``data`` (``$AVLIPS_DATA``, or the folder of clips itself)."""
    for candidate in (data / "grid" / "s1" / "video", data / "s1" / "video", data):
        if any(candidate.glob("*.mpg")):
            return candidate
    raise SystemExit(f"{data}: no GRID s1 .mpg clips found (set AVLIPS_DATA)")


def write_long_wav(path: Path, sounds: list[np.ndarray], rate: int, seconds: float) -> float:
    """Join ``sounds`` end to end, repeating them, to ``seconds`` of 16-bit PCM at ``rate``; return its length."""
    import soundfile

    target = int(round(seconds * rate))
    written = 0
    with soundfile.SoundFile(str(path), mode="w", samplerate=rate, channels=1, subtype="PCM_16") as f:
        i = 0
        while written < target:
            block = sounds[i % len(sounds)][: target - written]
            f.write(block)
            written += block.size
            i += 1
    return written / rate


#: Runs argv[1:] and prints its peak RSS in KiB. A child's ru_maxrss counts the memory of the process it was forked
#: from (Linux carries the forked image's high-water mark over exec), so the command is started from this small
#: interpreter rather than from the benchmark, which holds the model and the clips.
_LAUNCHER = (
    "import os, subprocess, sys\n"
    "proc = subprocess.Popen(sys.argv[1:])\n"
    "_, status, usage = os.wait4(proc.pid, 0)\n"
    "print(usage.ru_maxrss, file=sys.stderr)\n"
    "sys.exit(os.waitstatus_to_exitcode(status))\n"
)


def peak_rss_mb(command: list[str], log: Path) -> tuple[float, float]:
    """Run ``command``; return its peak resident set size (MB) and wall seconds. Fails loudly on a non-zero exit."""
    t0 = time.perf_counter()
    with open(log, "wb") as out:
        proc = subprocess.run(
            [sys.executable, "-S", "-c", _LAUNCHER, *command], stdout=out, stderr=subprocess.PIPE, check=False
        )
    seconds = time.perf_counter() - t0
    lines = proc.stderr.decode(errors="replace").strip().splitlines()
    if proc.returncode != 0 or not lines or not lines[-1].isdigit():
        raise SystemExit(f"{' '.join(command)} failed ({proc.returncode}):\n" + "\n".join(lines[-20:]))
    return int(lines[-1]) / 1024.0, seconds  # ru_maxrss is in KiB on Linux


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DATA, help="$AVLIPS_DATA or a folder of GRID s1 .mpg clips")
    parser.add_argument("--train-clips", type=int, default=4, help="clips the model is trained on (default 4)")
    parser.add_argument("--speech-clips", type=int, default=10, help="clips joined as the speech (default 10)")
    parser.add_argument(
        "--lengths", type=float, nargs="+", default=LENGTHS, help="seconds of audio (default 3 60 300 1200)"
    )
    parser.add_argument(
        "--no-mp4-above",
        type=float,
        default=float("inf"),
        metavar="S",
        help="skip the mp4 export above S seconds of audio (default: never)",
    )
    parser.add_argument("--commands", nargs="+", default=["csv", "mp4", "live"], choices=["csv", "mp4", "live"])
    args = parser.parse_args()

    from avlips.corpus import extract_recording
    from avlips.features.config import FeatureConfig
    from avlips.media import read_audio
    from avlips.training import TrainSettings, train_model

    paths = sorted(clips_folder(args.data).glob("*.mpg"))
    if len(paths) < args.train_clips + args.speech_clips:
        raise SystemExit(f"need {args.train_clips + args.speech_clips} clips, found {len(paths)}")
    avlips = [sys.executable, "-m", "avlips.cli"]
    if Path(sys.executable).with_name("avlips").exists():
        avlips = [str(Path(sys.executable).with_name("avlips"))]
    with tempfile.TemporaryDirectory(prefix="avlips-memory-") as tmp_dir:
        tmp = Path(tmp_dir)
        t0 = time.perf_counter()
        features = [extract_recording(p, config=FeatureConfig()) for p in paths[: args.train_clips]]
        model = train_model(
            features, TrainSettings(mixtures=8, criterion="ml", max_iter=10, converter="gmm"), quiet=True
        )
        model_path = tmp / "model.npz"
        model.save(model_path)
        print(f"model: 8 mixtures (ML, 10 iterations) on {args.train_clips} clips, {time.perf_counter() - t0:.1f} s")
        sounds = [read_audio(p) for p in paths[args.train_clips : args.train_clips + args.speech_clips]]
        rate = sounds[0].sample_rate
        samples = [s.samples for s in sounds]
        print(
            f"driving speech: the audio of {len(sounds)} clips ({sum(s.duration for s in sounds):.1f} s at "
            f"{rate} Hz) joined and repeated"
        )

        runs = {"csv": ("animate", "out.csv"), "mp4": ("animate", "out.mp4"), "live": ("live", "live.csv")}
        peaks: dict[tuple[str, float], float] = {}  # (command, seconds) -> MB; absent: skipped
        for seconds in args.lengths:
            wav = tmp / "speech.wav"
            duration = write_long_wav(wav, samples, rate, seconds)
            for name in args.commands:
                if name == "mp4" and seconds > args.no_mp4_above:
                    print(f"  {duration:7.1f} s  {name:4s}  skipped (--no-mp4-above {args.no_mp4_above:g})")
                    continue
                verb, out = runs[name]
                cmd = [*avlips, verb, str(model_path), "--audio", str(wav), "-o", str(tmp / out)]
                mb, wall = peak_rss_mb(cmd, tmp / "log.txt")
                peaks[name, seconds] = mb
                print(f"  {duration:7.1f} s  {name:4s}  peak RSS {mb:7.1f} MB  ({wall:6.1f} s)", flush=True)
            wav.unlink()

    labels = {"csv": "`animate -o out.csv`", "mp4": "`animate -o out.mp4`", "live": "`live -o out.csv`"}
    heads = [f"{s / 60:g} min" if s >= 60 else f"{s:g} s" for s in args.lengths]
    print()
    print("| peak RSS (MB) | " + " | ".join(heads) + " | growth |")
    print("| --- | " + " | ".join("---" for _ in heads) + " | --- |")
    growths: list[float] = []
    for name in args.commands:
        got = [peaks[name, s] for s in args.lengths if (name, s) in peaks]
        cells = [f"{peaks[name, s]:.0f}" if (name, s) in peaks else "skipped" for s in args.lengths]
        if len(got) > 1:
            growths.append(got[-1] - got[0])
        growth = f"{got[-1] - got[0]:+.0f}" if len(got) > 1 else "-"
        print(f"| {labels[name]} | " + " | ".join(cells) + f" | {growth} |")
    print(
        f"\nlargest growth {max(growths, default=0.0):+.0f} MB from the shortest to the longest (goal at most "
        f"{GOAL_MB:.0f} MB); largest peak {max(peaks.values(), default=0.0):.0f} MB"
    )


if __name__ == "__main__":
    main()
