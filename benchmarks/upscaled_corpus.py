"""GRID s1 clips resized to a larger frame: the stand-in for HD video of the render-crop figures (README, "HD video:
render crops" and "HD recordings"), since no real HD recording is at hand.

``cubic`` resizes by cubic interpolation and encodes with H.264 at crf 18: no detail beyond GRID's own, as an
upscaled video has; ``nearest`` repeats pixels and encodes losslessly (crf 0): GRID's own detail kept exactly, at
twice the scale, so a larger crop can show what it keeps. The audio is copied.

    python benchmarks/upscaled_corpus.py -o OUT_DIR [--data ../shared/data/grid/s1/video] [--clips 16]
        [--kind cubic|nearest] [--size 720x576]

Then ``avlips extract OUT_DIR -o FEATURES`` (``--mouth-scale auto`` picks k = 2 at 720x576) and
``benchmarks/rendered_quality.py MODEL FEATURES --scale 2`` (with ``--flat-library`` for the 80x48 library).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import cv2
import numpy as np

from avlips.media import read_audio, read_video, write_video

KINDS = {"cubic": (cv2.INTER_CUBIC, 18), "nearest": (cv2.INTER_NEAREST, 0)}


def main() -> None:
    default = Path(os.environ.get("AVLIPS_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--output", type=Path, required=True)
    ap.add_argument("--data", type=Path, default=default / "grid" / "s1" / "video")
    ap.add_argument("--clips", type=int, default=16, help="the first N clips, by name")
    ap.add_argument("--kind", choices=sorted(KINDS), default="cubic")
    ap.add_argument("--size", default="720x576", help="WIDTHxHEIGHT")
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    interpolation, crf = KINDS[args.kind]
    clips = sorted(args.data.glob("*.mpg"))[: args.clips]
    if not clips:
        raise SystemExit(f"no .mpg clip in {args.data}")
    args.output.mkdir(parents=True, exist_ok=True)
    for clip in clips:
        out = args.output / f"{clip.stem}.mp4"
        if out.exists():
            continue
        video = read_video(clip)
        frames = np.stack([cv2.resize(f, (width, height), interpolation=interpolation) for f in video.frames])
        write_video(out, frames, video.fps, audio=read_audio(clip), crf=crf)
        print(out, flush=True)


if __name__ == "__main__":
    main()
