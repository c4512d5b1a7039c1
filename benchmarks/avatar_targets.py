"""The avatar outputs on unseen recordings: ARKit jawOpen, the mouth set and Rhubarb cues against the true video.

Open protocol (leave-20-out folds of the 360 GRID s1 utterances, the folds of ``avlips evaluate --protocol open``):
per fold, the default model is trained on the fold's training utterances and scored on its test utterances by
``avlips score``'s code (:mod:`avlips.evaluation.avatar_metrics`), in speech and speech+AU modes with both
converters. The first fold is also trained without the lip-shape target, for the target's cost in training time, and
the conversion of its test utterances is timed with and without it, side by side (on the compiled MLPG kernels and on
LAPACK's path).

    python benchmarks/avatar_targets.py FEATURES_DIR [--folds 0,3,6,9,12,15] [--jobs 2] [-o report.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from avlips.corpus import load_features_dir
from avlips.evaluation.avatar_metrics import AVATAR_KEYS
from avlips.evaluation.folds import leave_k_out_folds
from avlips.evaluation.score import score_model
from avlips.model.convert import convert_targets
from avlips.model.inputs import utterance_streams
from avlips.training import TrainSettings, train_model

MODES = ("speech", "speech+au")


def conversion_seconds(model, bare, utts, repeats: int = 15, converter=None, lapack=False) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Seconds to convert every utterance in both modes with ``converter`` (the model's default), with the lip shape
    (``model``) and without (``bare``): interleaved, one BLAS thread (threaded BLAS on a busy 2-core machine only
    spins: 10x slower and noisy), the median of ``repeats``. In this process training has loaded the compiled MLPG
    kernels, so MLPG runs on them, as in ``serve`` and ``evaluate``; ``lapack`` times LAPACK's path instead, the one
    a single ``animate`` command takes (``avlips.model.mlpg._use_kernels``)."""
    from unittest import mock

    from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]

    if lapack:
        with mock.patch("avlips.model.mlpg._use_kernels", lambda unknowns: False):
            return conversion_seconds(model, bare, utts, repeats, converter)

    streams = [utterance_streams(u, model) for u in utts]
    times: dict[bool, list[float]] = {True: [], False: []}
    with threadpool_limits(limits=1):
        for _ in range(repeats):
            for shape, m in ((True, model), (False, bare)):
                t0 = time.perf_counter()
                for a in streams:
                    for mode in MODES:
                        convert_targets(m, a, mode, au_missing=~a.face_valid, shape=shape, converter=converter)
                times[shape].append(time.perf_counter() - t0)
    return float(np.median(times[True])), float(np.median(times[False]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("features", type=Path)
    ap.add_argument("--folds", default="0,3,6,9,12,15", help="open-protocol fold indices (default: every third)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("-o", "--output", type=Path, default=Path("avatar-targets.json"))
    ap.add_argument("--cost-only", action="store_true", help="only the first fold's training and conversion times")
    args = ap.parse_args()
    feats = load_features_dir(args.features)
    by_id = {u.id: u for u in feats}
    folds = leave_k_out_folds(sorted(by_id), 20, seed=0)
    picked = [int(k) for k in args.folds.split(",")]
    results: list[dict] = []
    cost: dict[str, float] = {}
    for k in picked:
        fold = folds[k]
        train, test = fold.split(by_id)
        t0 = time.perf_counter()
        model = train_model(train, TrainSettings(), jobs=args.jobs, quiet=True)
        seconds = time.perf_counter() - t0
        laps = model.training.settings["seconds"]
        heads = sum(v.get("shape_head_seconds", 0.0) for v in model.training.settings["neural_fit"].values()
                    if isinstance(v, dict))  # fmt: skip
        share = (laps.get("shape", 0.0) + heads) / sum(laps.values())
        print(json.dumps({"fold": k, "train_s": seconds, "shape_s": laps.get("shape", 0.0), "shape_head_s": heads,
                          "shape_share_of_training": share}), flush=True)  # fmt: skip
        if k == picked[0]:
            t1 = time.perf_counter()
            bare = train_model(train, TrainSettings(shape_components=0), jobs=args.jobs, quiet=True)
            cost = {
                "train_s_with_shape": seconds,
                "train_s_without": time.perf_counter() - t1,
            }
            cost["convert_s_with_shape"], cost["convert_s_without"] = conversion_seconds(model, bare, test)
            cost["lapack_convert_s_with_shape"], cost["lapack_convert_s_without"] = conversion_seconds(
                model, bare, test, lapack=True
            )
            # the GMM converts the shape with its own linear experts
            cost["gmm_convert_s_with_shape"], cost["gmm_convert_s_without"] = conversion_seconds(
                model, bare, test, converter="gmm"
            )
            # ... and without those experts (the mixtures' shape means alone, as models from before them)
            plain = dataclasses.replace(model, shape=dataclasses.replace(model.shape, experts={}))
            cost["gmm_convert_s_shape_no_experts"], cost["gmm_convert_s_without_2"] = conversion_seconds(
                plain, bare, test, converter="gmm"
            )
            print(json.dumps(cost), flush=True)
            if args.cost_only:
                break
        for entry in score_model(model, test, modes=MODES):
            row = {"fold": k, "mode": entry["mode"], "converter": entry["converter"], **entry["avatar"]}
            results.append(row)
            print(json.dumps(row), flush=True)
    summary = []
    for mode in MODES:
        for conv in ("neural", "gmm"):
            rows = [r for r in results if r["mode"] == mode and r["converter"] == conv]
            if not rows:
                continue
            stats = {}
            for key in AVATAR_KEYS:
                v = np.array([r[key] for r in rows], dtype=np.float64)
                stats[key] = {"mean": float(np.nanmean(v)), "std_over_folds": float(np.nanstd(v))}
            summary.append({"mode": mode, "converter": conv, "folds": len(rows), **stats})
    args.output.write_text(
        json.dumps({"folds": picked, "cost": cost, "summary": summary, "results": results}, indent=1)
    )
    print("\n| mode | converter | jawOpen corr | mouth-set corr | all-names corr | Rhubarb agreement | speech frames |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for s in summary:
        cells = [f"{s[k]['mean']:.3f} ± {s[k]['std_over_folds']:.3f}" for k in AVATAR_KEYS]
        print(f"| {s['mode']} | {s['converter']} | " + " | ".join(cells) + " |")
    if cost:
        print(f"\ntraining {cost['train_s_with_shape']:.0f} s with the lip shape, {cost['train_s_without']:.0f} s "
              f"without ({cost['train_s_with_shape'] / cost['train_s_without']:.3f}x); conversion "
              f"{cost['convert_s_with_shape'] / cost['convert_s_without']:.3f}x (on LAPACK's MLPG, as one animate "
              f"command: {cost['lapack_convert_s_with_shape'] / cost['lapack_convert_s_without']:.3f}x; the GMM's "
              f"{cost['gmm_convert_s_with_shape'] / cost['gmm_convert_s_without']:.3f}x, without the shape's experts "
              f"{cost['gmm_convert_s_shape_no_experts'] / cost['gmm_convert_s_without_2']:.3f}x)")  # fmt: skip


if __name__ == "__main__":
    main()
