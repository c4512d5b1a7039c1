"""Conversion with one BLAS thread against two (the default on the 2-core machine), side by side, interleaved.

    python benchmarks/blas_threads.py MODEL FEATURES_DIR [--utterances 4] [--rounds 60]

Each round converts the first ``--utterances`` utterances in speech mode with each converter, under 1 and under 2
BLAS threads; medians per utterance. On a busy machine threaded BLAS only spins on these small products.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]

from avlips.corpus import load_features_dir
from avlips.model.convert import convert_targets
from avlips.model.inputs import utterance_streams
from avlips.model.io import LipsModel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path)
    ap.add_argument("features", type=Path)
    ap.add_argument("--utterances", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=60)
    args = ap.parse_args()
    model = LipsModel.load(args.model)
    streams = [utterance_streams(u, model) for u in load_features_dir(args.features)[: args.utterances]]
    print(f"load average {os.getloadavg()[0]:.1f}")
    for conv in ("neural", "gmm"):
        times: dict[int, list[float]] = {1: [], 2: []}
        for _ in range(args.rounds):
            for threads in (1, 2):
                with threadpool_limits(threads):
                    t0 = time.perf_counter()
                    for a in streams:
                        convert_targets(model, a, "speech", converter=conv, shape=False)
                    times[threads].append((time.perf_counter() - t0) / len(streams))
        one, two = (1000 * statistics.median(times[k]) for k in (1, 2))
        print(f"{conv}: {one:.2f} ms an utterance with 1 BLAS thread, {two:.2f} ms with 2 ({two / one:.1f}x)")


if __name__ == "__main__":
    main()
