"""Wall time of the open protocol (leave-20-out) on the 360 GRID s1 utterances with 2 jobs: ML and MCTE, 3 modes.

Goal: under 15 minutes for the whole open protocol (18 folds: per fold the eigenlips, the normalisation, EM with 32
mixtures, MCTE per mode, and the conversion of the fold's 20 test utterances in every mode and criterion, with the
baselines). The robustness conditions and the figures are left out here (``avlips evaluate`` runs them too).

Run from the project root, on features extracted once outside the repository::

    .venv/bin/avlips extract ../shared/data/grid/s1 -o /tmp/avlips-grid-features --jobs 2
    nice .venv/bin/python benchmarks/evaluate.py /tmp/avlips-grid-features --jobs 2

It prints the wall time, the ratio to the 15-minute goal, and where the time goes (seconds summed over folds, per
stage). Other load on the machine changes the figures.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from avlips.evaluation.engine import GMMEngine
from avlips.evaluation.run import EvalSettings, evaluate
from avlips.training import MCTESettings, TrainSettings

GOAL_S = 15 * 60.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("features_dir", nargs="?", default="/tmp/avlips-grid-features")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--mixtures", type=int, default=32)
    ap.add_argument("--holdout", type=int, default=20)
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument("--mcte-epochs", type=int, default=10)
    args = ap.parse_args()
    if not Path(args.features_dir).is_dir():
        print(f"no features at {args.features_dir}; extract them first (see the docstring)", file=sys.stderr)
        return 2
    settings = EvalSettings(protocols=("open",), holdout=args.holdout, mixtures=(args.mixtures,), robustness=False)
    engine = GMMEngine(TrainSettings(max_iter=args.max_iter, mcte=MCTESettings(epochs=args.mcte_epochs)))
    print(
        f"open protocol, leave-{args.holdout}-out, {args.mixtures} mixtures, ML + MCTE, 3 modes, {args.jobs} jobs; "
        f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}, Python {platform.python_version()}, "
        f"numpy {np.__version__}"
    )
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        summary = evaluate(
            args.features_dir, out, settings=settings, engine=engine, jobs=args.jobs, figures=False, quiet=True
        )
        wall = time.perf_counter() - t0
    folds = summary["folds"]
    stages: dict[str, float] = {}
    for f in folds:
        for k, v in f["timings"].items():
            stages[k] = stages.get(k, 0.0) + v
    n = summary["info"]["n_utterances"]
    print(f"{n} utterances, {len(folds)} folds: wall {wall:.0f} s ({wall / 60:.1f} min)")
    verdict = "met" if wall < GOAL_S else "missed"
    print(f"goal {GOAL_S / 60:.0f} min: ratio goal / measured = {GOAL_S / wall:.2f} ({verdict})")
    busy = sum(f["seconds"] for f in folds)
    print(
        f"fold seconds summed over workers: {busy:.0f} s; per stage: "
        + ", ".join(f"{k} {v:.0f}" for k, v in stages.items())
    )
    for e in summary["results"]:
        print(f"  {e['mode']:9s} {e['criterion']:5s} mse {e['mse']:.4g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
