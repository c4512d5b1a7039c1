"""The neural converter's input window against its streaming latency: error and articulation on unseen recordings.

For each right reach of the window (``NeuralSettings.lookahead``; the window keeps its 300 ms of the past), a default
model is trained on the training utterances of one open-protocol fold and scored on its 20 test utterances by
``avlips score``'s code; the GMM of the same model is scored beside it, and each converter's streaming algorithmic
latency printed (``StreamingConverter.algorithmic_latency`` at the default 50 ms MLPG look-ahead).

    python benchmarks/neural_lookahead.py FEATURES_DIR [--fold 0] [--lookahead-ms 20,30,300] [--jobs 2]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from avlips.corpus import load_features_dir
from avlips.evaluation.folds import leave_k_out_folds
from avlips.evaluation.score import score_model
from avlips.model.neural import NeuralSettings
from avlips.streaming import StreamingConverter
from avlips.training import TrainSettings, train_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("features", type=Path)
    ap.add_argument("--fold", type=int, default=0)
    ap.add_argument("--lookahead-ms", default="20,30,300")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    by_id = {u.id: u for u in load_features_dir(args.features)}
    fold = leave_k_out_folds(sorted(by_id), 20, seed=0)[args.fold]
    train, test = fold.split(by_id)
    rate = train[0].config.frame_rate
    print("| window ahead (ms) | mode | converter | mse | articulation | jawOpen corr | latency (ms) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for ms in (float(x) for x in args.lookahead_ms.split(",")):
        neural = dataclasses.replace(NeuralSettings(), lookahead=int(round(ms * rate / 1000.0)))
        model = train_model(train, TrainSettings(neural=neural, samples_max_frames=0), jobs=args.jobs, quiet=True)
        latency = {
            c: 1000 * StreamingConverter(model, "speech", converter=c).algorithmic_latency for c in ("neural", "gmm")
        }
        for e in score_model(model, test, modes=("speech", "speech+au")):
            jaw = e["avatar"]["jaw_open_corr"] if e["avatar"] else float("nan")
            print(f"| {ms:g} | {e['mode']} | {e['converter']} | {e['mse']:.4g} | {e['articulation']:.3f} | {jaw:.3f} | "
                  f"{latency[e['converter']]:.0f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
