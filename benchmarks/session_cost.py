"""CPU a live session takes per second of speech: what bounds ``avlips serve``'s connections.

One :class:`avlips.serve.session.Session` (the server's per-connection conversion, without the network) is fed a GRID
clip, looped, at 48 kHz in 10 ms chunks as fast as it takes them; its CPU time over the audio's length is the share
of a core a real-time connection needs in its conversion thread (``stats``' ``cpu_share``; the server's event loop,
WebSocket I/O and JSON come on top). ``--profile`` prints where the time goes.

    python benchmarks/session_cost.py MODEL [--converter gmm] [--seconds 9] [--repeat 2] [--profile]
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np

from avlips.media import read_audio
from avlips.model.io import LipsModel
from avlips.serve.protocol import AudioChunk, Hello
from avlips.serve.session import ServeAssets, ServeSettings, Session

ROOT = Path(__file__).resolve().parents[1]
RATE = 48000


def run(model: LipsModel, assets: ServeAssets, x: np.ndarray, converter: str | None) -> float:
    session = Session(assets, ServeSettings(converter=converter), Hello(version=1, sample_rate=RATE))
    session.warm_up()
    chunk = RATE // 100
    t0 = time.process_time()
    for seq, i in enumerate(range(0, x.size, chunk)):
        session.audio(AudioChunk(seq=seq, capture_ms=math.nan, samples=x[i : i + chunk]), time.perf_counter())
    cpu = time.process_time() - t0
    session.close()
    return cpu / (x.size / RATE)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path)
    ap.add_argument("--converter", choices=("gmm", "neural"), default="gmm")
    ap.add_argument("--seconds", type=float, default=9.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]

    model = LipsModel.load(args.model, samples=False)
    assets = ServeAssets.from_model(model)
    data = Path(os.environ.get("AVLIPS_DATA", ROOT.parent / "shared" / "data")) / "grid" / "s1" / "video"
    x = np.asarray(read_audio(data / "bbaz5s.mpg", sample_rate=RATE).samples, dtype=np.float32)
    x = np.resize(x, int(args.seconds * RATE))
    with threadpool_limits(limits=1):  # as the server's conversion threads
        if args.profile:
            import cProfile
            import pstats

            profile = cProfile.Profile()
            profile.runcall(run, model, assets, x, args.converter)
            pstats.Stats(profile).sort_stats("cumulative").print_stats(20)
        shares = [run(model, assets, x, args.converter) for _ in range(args.repeat)]
    print(f"{args.converter}: {', '.join(f'{s:.3f}' for s in shares)} of a core per real-time connection "
          f"({args.seconds:g} s of GRID speech at 48 kHz in 10 ms chunks, {args.repeat} runs)")  # fmt: skip


if __name__ == "__main__":
    main()
