"""Corpus extraction speed: video frames per second over the GRID s1 clips with 1 and 2 jobs, and where the time goes.

The whole extraction (`avlips.corpus.extract_corpus`, as `avlips extract` runs it) into a fresh temporary folder:
decoding (video and audio), MFCC, face tracking, AUs, mouth crops and the compressed feature-file write, worker
start-up included. Goal (issue 3): at least 300 video frames per second with 2 jobs, i.e. the 360 clips (27,000
frames) in 90 s. The stage times are summed over the worker processes; the CPU seconds (all threads of a worker)
say what idle cores would give where the machine is shared, as the project's is.

    nice .venv/bin/python benchmarks/extract.py              # all 360 clips, --jobs 1 then --jobs 2
    nice .venv/bin/python benchmarks/extract.py --clips 40   # a quick run
    nice .venv/bin/python benchmarks/extract.py --corpus DIR --jobs 1 --mouth-scale 1,auto   # render crops' cost

``--corpus`` times another folder of clips (e.g. ``benchmarks/upscaled_corpus.py``'s HD stand-ins) and
``--mouth-scale`` each of the given settings in turn (``avlips extract --mouth-scale``).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from avlips.corpus import STAGES, extract_corpus, find_recordings
from avlips.features.config import FeatureConfig

GOAL_FPS = 300.0


def default_data() -> Path:
    root = Path(__file__).resolve().parents[1]
    return Path(os.environ.get("AVLIPS_DATA", root.parent / "shared" / "data"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clips", type=int, default=None, help="only the first N s1 clips (default: all)")
    parser.add_argument("--jobs", default="1,2", help="comma-separated job counts to time (default: 1,2)")
    parser.add_argument("--data", type=Path, default=default_data(), help="folder holding grid/ (AVLIPS_DATA)")
    parser.add_argument("--corpus", type=Path, default=None, help="another folder of clips (default: GRID s1's)")
    parser.add_argument("--mouth-scale", default="auto", help="comma-separated --mouth-scale settings (default: auto)")
    args = parser.parse_args(argv)

    corpus = args.corpus or args.data / "grid" / "s1" / "video"
    if not corpus.is_dir():
        print(f"clips not found at {corpus}; set AVLIPS_DATA or give --corpus", file=sys.stderr)
        return 2
    recordings = find_recordings(corpus)[: args.clips]
    jobs_list = [int(j) for j in args.jobs.split(",")]
    config = FeatureConfig()
    load = os.getloadavg()[0]
    print(f"extraction of {len(recordings)} clips of {corpus}, {os.cpu_count()} CPUs, load average {load:.1f} before")
    results: dict[int, float] = {}
    for jobs, scale in ((j, m) for m in args.mouth_scale.split(",") for j in jobs_list):
        mouth_scale = scale if scale == "auto" else int(scale)
        with tempfile.TemporaryDirectory(prefix="avlips-bench-") as out:
            t0 = time.perf_counter()
            summary = extract_corpus(
                corpus, out, config=config, jobs=jobs, quiet=True, recordings=recordings, mouth_scale=mouth_scale
            )
            wall = time.perf_counter() - t0
            size = sum(f.stat().st_size for f in Path(out).glob("*.npz")) / max(len(recordings), 1)
        print(f"  load average after --jobs {jobs} --mouth-scale {scale}: {os.getloadavg()[0]:.1f}")
        print(f"  feature files: {size / 1024:.0f} KB a clip")
        if not summary.ok:
            for u in summary.failures:
                print(f"  failed: {u.id}: {u.error}", file=sys.stderr)
        frames = summary.video_frames
        fps = frames / wall
        results[jobs] = fps
        work = sum(summary.timings.get(s, 0.0) for s in STAGES)
        cpu = sum(summary.cpu_timings.get(s, 0.0) for s in STAGES)
        print(
            f"--jobs {jobs} --mouth-scale {scale}: {frames} video frames in {wall:.1f} s = {fps:.0f} frames/s "
            f"({fps / GOAL_FPS:.2f} x the {GOAL_FPS:.0f} frames/s goal)"
        )
        print(f"    {'stage':9s} {'wall s':>7s} {'ms/frame':>8s} {'share':>6s} {'CPU s':>7s} {'CPU ms/frame':>12s}")
        for stage in STAGES:
            sec, cpu_sec = summary.timings.get(stage, 0.0), summary.cpu_timings.get(stage, 0.0)
            print(
                f"    {stage:9s} {sec:7.1f} {1000 * sec / max(frames, 1):8.2f} {sec / work:6.1%} {cpu_sec:7.1f} "
                f"{1000 * cpu_sec / max(frames, 1):12.2f}"
            )
        print(f"    {'other':9s} {jobs * wall - work:7.1f}  (start-up, scheduling, waiting: jobs x wall - stage time)")
        # On a shared machine the wall clock mostly measures the other users; the CPU time does not.
        per_frame = cpu / max(frames, 1)
        print(
            f"    CPU {1000 * per_frame:.2f} ms per frame: {jobs / per_frame:.0f} frames/s on {jobs} idle core(s), "
            "start-up aside"
        )
    if 1 in results:
        for jobs, fps in results.items():
            if jobs != 1:
                print(f"speed-up --jobs {jobs} / --jobs 1: {fps / results[1]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
