"""The GMM's training settings that cost time, against its error on unseen recordings: EM's frame step, MCTE's epochs.

For each setting, a GMM-only model (no neural converter, no sample library) is trained on the training utterances of
one open-protocol fold (leave-20-out, the folds of ``--seed``), once by ML and once with MCTE, one thread, and scored
on the fold's 20 test utterances by ``avlips score``'s code; one JSON line per (setting, criterion) with EM's and
MCTE's seconds and the MSE per mode.

    python benchmarks/gmm_training_cost.py FEATURES_DIR [--fold 0] [--seed 0] [--em-frame-steps 1,2] [--mcte-epochs 10]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from threadpoolctl import threadpool_limits

from avlips.corpus import load_features_dir
from avlips.evaluation.folds import leave_k_out_folds
from avlips.evaluation.score import score_model
from avlips.training import MCTESettings, TrainSettings, train_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("features", type=Path)
    ap.add_argument("--fold", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--em-frame-steps", default="1,2")
    ap.add_argument("--mcte-epochs", default="10", help="comma-separated; each with every EM frame step")
    args = ap.parse_args()
    by_id = {u.id: u for u in load_features_dir(args.features)}
    train, test = leave_k_out_folds(sorted(by_id), 20, seed=args.seed)[args.fold].split(by_id)
    for step in (int(s) for s in args.em_frame_steps.split(",")):
        for epochs in (int(e) for e in args.mcte_epochs.split(",")):
            for criterion in ("ml", "mcte"):
                settings = TrainSettings(
                    converter="gmm", samples_max_frames=0, random_state=args.seed, em_frame_step=step,
                    criterion=criterion, mcte=MCTESettings(epochs=epochs),
                )  # fmt: skip
                with threadpool_limits(limits=1):
                    model = train_model(train, settings, quiet=True, jobs=1)
                    scores = score_model(model, test, modes=("speech", "au", "speech+au"))
                seconds = model.training.settings["seconds"]
                print(json.dumps({"em_frame_step": step, "mcte_epochs": epochs if criterion == "mcte" else None,
                                  "criterion": criterion, "em_s": seconds.get("em"), "mcte_s": seconds.get("mcte"),
                                  **{e["mode"]: round(e["mse"]) for e in scores}}), flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
