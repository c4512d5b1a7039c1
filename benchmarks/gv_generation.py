"""Generation with and without the global variance: error, articulation and cost on unseen recordings.

For each seed, a default model (GMM with MCTE and the neural converter) is trained on the training utterances of
fold ``--fold`` of that seed's open protocol (leave-20-out) and scored on the fold's 20 test utterances by ``avlips
score``'s code, once per GV choice (``off``: Eq. 5; ``postfilter``; ``mlpg``: Toda & Tokuda's GV-based MLPG,
:mod:`avlips.model.gv`). Printed per seed, then the mean and spread over seeds of each choice's MSE over ``off``'s
and its articulation (converted over true spread of the first 3 PCA coefficients), and the conversion time of the 20
utterances (one thread).

    python benchmarks/gv_generation.py FEATURES_DIR [--seeds 0,1,2] [--fold 0] [--models DIR] [--jobs 2]

``--models DIR`` keeps the trained models (``seed{S}-fold{F}.npz``) and reuses them on the next run.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from avlips.blas import one_blas_thread
from avlips.corpus import load_features_dir
from avlips.evaluation.folds import leave_k_out_folds
from avlips.evaluation.score import score_model
from avlips.model.gv import GV_METHODS
from avlips.model.io import LipsModel
from avlips.training import TrainSettings, train_model

MODES = ("speech", "speech+au")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("features", type=Path)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--fold", type=int, default=0)
    ap.add_argument("--models", type=Path, help="folder to keep (and reuse) the trained models")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    by_id = {u.id: u for u in load_features_dir(args.features)}
    rows: dict[tuple[str, str, str], list[tuple[float, float, float]]] = defaultdict(list)
    print("| seed | mode | converter | gv | mse | over off | articulation | seconds (20 utterances) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for seed in (int(s) for s in args.seeds.split(",")):
        fold = leave_k_out_folds(sorted(by_id), 20, seed=seed)[args.fold]
        train, test = fold.split(by_id)
        path = args.models / f"seed{seed}-fold{args.fold}.npz" if args.models else None
        if path is not None and path.exists():
            model = LipsModel.load(path)
        else:
            settings = TrainSettings(random_state=seed, samples_max_frames=0)
            model = train_model(train, settings, jobs=args.jobs, quiet=True)
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                model.save(path)
        off: dict[tuple[str, str], float] = {}
        for gv in GV_METHODS:
            with one_blas_thread():
                tic = time.perf_counter()
                results = score_model(model, test, modes=MODES, gv=gv)
                seconds = time.perf_counter() - tic
            for e in results:
                key = (e["mode"], e["converter"])
                off.setdefault(key, e["mse"])
                ratio = e["mse"] / off[key]
                rows[(e["mode"], e["converter"], gv)].append((ratio, e["articulation"], seconds))
                print(f"| {seed} | {e['mode']} | {e['converter']} | {gv} | {e['mse']:.4g} | {ratio:.3f} | "
                      f"{e['articulation']:.3f} | {seconds:.2f} |", flush=True)  # fmt: skip
    print("\nMean ± std over seeds (the time is for every mode and converter of one GV choice):\n")
    print("| mode | converter | gv | mse over off | articulation | seconds |")
    print("| --- | --- | --- | --- | --- | --- |")
    for (mode, conv, gv), vals in rows.items():
        a = np.asarray(vals)
        print(f"| {mode} | {conv} | {gv} | {a[:, 0].mean():.3f} ± {a[:, 0].std():.3f} | "
              f"{a[:, 1].mean():.3f} ± {a[:, 1].std():.3f} | {a[:, 2].mean():.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
