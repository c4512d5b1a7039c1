"""The neural converter against the ridge baseline on held-out utterances of extracted features (issue 11, item 4).

For each of the first ``--folds`` folds of the open protocol (leave-20-out, the protocol's folds for ``--seed``) it
fits, on the fold's training utterances only: an eigenlips basis (20 components, 6000 crops), the input
normalisation (mean and deviation of the training frames), the ridge baseline with the protocol's settings
(+-200 ms in steps of 40 ms, alpha 1) and :class:`avlips.model.neural.NeuralConverter`; then it prints, per mode, the
MSE of each on the fold's held-out utterances (Eq. 16, squared norm, PCA units, as Table 1:
:mod:`avlips.evaluation.metrics`, pooled per fold and averaged over folds), the ratio neural / ridge, and the
articulation ratio (standard deviation of the converted over the true trajectory, first 3 PCA coefficients, per
utterance, mean). Frames without a face use speech alone in every mode and both systems.

``--inner K`` chooses settings without touching the outer test utterances: it runs K inner folds (leave-20-out) of
the *training* utterances of outer fold 0, with every ``--try`` setting, and prints each setting's mean ratio to
ridge. ``--seeds`` repeats the neural fits with other random states (mean and spread).

Usage::

    .venv/bin/python benchmarks/neural_trial.py out/features-s1 --folds 2
    .venv/bin/python benchmarks/neural_trial.py out/features-s1 --inner 2 --try context=30 --try context=60
    .venv/bin/python benchmarks/neural_trial.py out/features-s1 --folds 3 --seeds 0,1,2 --try hidden=512x512
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from avlips.corpus import UtteranceFeatures, aligned_streams, load_features_dir
from avlips.evaluation.baselines import RidgeBaseline
from avlips.evaluation.folds import leave_k_out_folds
from avlips.evaluation.metrics import average_folds, pool, score_utterance
from avlips.features.eigenlips import Eigenlips
from avlips.model.neural import NeuralConverter, NeuralSettings
from avlips.streams import JointLayout, default_streams

MODES = ("speech", "au", "speech+au")
Streams = dict[str, np.ndarray]


def prepare(train: Sequence[UtteranceFeatures], test: Sequence[UtteranceFeatures], seed: int) -> dict[str, Any]:
    """Fit the basis and the normalisation on ``train``; the aligned streams of both sets (raw and normalised)."""
    rng = np.random.default_rng(seed)
    index = [(i, j) for i, u in enumerate(train) for j in np.flatnonzero(u.face_valid)]
    pick = np.sort(rng.choice(len(index), size=min(6000, len(index)), replace=False))
    crops = np.stack([train[index[k][0]].mouth[index[k][1]] for k in pick])
    basis = Eigenlips(20, random_state=seed).fit(crops)

    def streams(u: UtteranceFeatures) -> Streams:
        a = aligned_streams(u, basis)
        return {"mfcc": a["mfcc"], "au": a["au"], "lips": a["lips"], "valid": np.asarray(a.face_valid, bool)}

    tr, te = [streams(u) for u in train], [streams(u) for u in test]
    norm = {}
    for name in ("mfcc", "au"):
        x = np.concatenate([s[name] for s in tr])
        sd = x.std(axis=0)
        norm[name] = (x.mean(axis=0), np.where(sd > 1e-12, sd, 1.0))

    def normalised(s: Streams) -> Streams:
        return {**s, **{n: (s[n] - m) / d for n, (m, d) in norm.items()}}

    return {"train": tr, "test": te, "train_n": [normalised(s) for s in tr], "test_n": [normalised(s) for s in te]}


def articulation(pred: np.ndarray, true: np.ndarray) -> float:
    """Mean over the first 3 PCA coefficients of std(converted) / std(true) on one utterance."""
    sd = true[:, :3].std(axis=0)
    return float(np.mean(pred[:, :3].std(axis=0) / np.where(sd > 0, sd, np.nan)))


def score(preds: Mapping[str, list[np.ndarray]], test: Sequence[Streams]) -> dict[str, tuple[Any, float]]:
    """Per mode: the pooled metrics of one fold and the mean articulation ratio."""
    out = {}
    for mode, ys in preds.items():
        scores = [score_utterance(str(k), y, s["lips"]) for k, (y, s) in enumerate(zip(ys, test, strict=True))]
        art = float(np.nanmean([articulation(y, s["lips"]) for y, s in zip(ys, test, strict=True)]))
        out[mode] = (pool(scores), art)
    return out


def missing_of(s: Streams, mode: str) -> np.ndarray | None:
    lost = ~s["valid"]
    return lost if mode != "speech" and lost.any() else None


def run_ridge(data: Mapping[str, Any]) -> dict[str, tuple[Any, float]]:
    ridge = RidgeBaseline(MODES, context=40, stride=8, alpha=1.0).fit(data["train"])
    return score({m: [ridge.predict(s, m, missing_of(s, m)) for s in data["test"]] for m in MODES}, data["test"])


def run_neural(
    data: Mapping[str, Any], settings: NeuralSettings, layout: JointLayout, *, both_generations: bool = False
) -> tuple[dict[str, dict[str, tuple[Any, float]]], float]:
    tic = time.perf_counter()
    conv = NeuralConverter(layout, settings).fit(data["train_n"], MODES)
    fit_s = time.perf_counter() - tic
    out = {}
    gens = (True, False) if both_generations else (settings.mlpg,)
    for g in gens:
        preds = {m: [conv.convert(s, m, missing_of(s, m), use_mlpg=g) for s in data["test_n"]] for m in MODES}
        out["mlpg" if g else "static"] = score(preds, data["test"])
    runs = {m: conv.fit_info[m].get("members", [conv.fit_info[m]]) for m in MODES}
    epochs = {m: [(r["epochs"], r["best_epoch"]) for r in rs] for m, rs in runs.items()}
    print(f"    neural fit {fit_s:.1f} s, epochs (run, best) {epochs}", flush=True)
    return out, fit_s


def parse_try(spec: str, base: NeuralSettings) -> NeuralSettings:
    """``context=60,stride=6,hidden=512x512,mlpg=0``: fields of :class:`NeuralSettings` over ``base``."""
    values: dict[str, Any] = {}
    types = {f.name: f.type for f in dataclasses.fields(NeuralSettings)}
    for item in filter(None, spec.split(",")):
        key, _, val = item.partition("=")
        if key not in types:
            raise SystemExit(f"--try: unknown setting {key!r}; settings are {sorted(types)}")
        if key == "hidden":
            values[key] = tuple(int(v) for v in val.split("x"))
        elif key == "mlpg":
            values[key] = val.lower() in ("1", "true", "yes")
        elif isinstance(getattr(base, key), float):
            values[key] = float(val)
        else:
            values[key] = int(val)
    return dataclasses.replace(base, **values)


def summarise(
    label: str, per_fold: Sequence[dict[str, tuple[Any, float]]], ridge: Sequence[dict[str, tuple[Any, float]]]
) -> dict[str, float]:
    ratios = {}
    for mode in MODES:
        mse = average_folds([f[mode][0] for f in per_fold]).mse
        r_mse = average_folds([f[mode][0] for f in ridge]).mse
        art = float(np.mean([f[mode][1] for f in per_fold]))
        ratios[mode] = mse / r_mse
        print(f"  {label:<44} {mode:<10} mse {mse:.3e}  ratio to ridge {mse / r_mse:.3f}  articulation {art:.2f}")
    return ratios


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("features", help="features folder from `avlips extract`")
    ap.add_argument("--folds", type=int, default=2, help="outer open-protocol folds to run (default 2)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the folds and the eigenlips (default 0)")
    ap.add_argument("--seeds", default="", help="random states of the neural fits, comma-separated")
    ap.add_argument("--inner", type=int, default=0, help="run K inner folds of outer fold 0's training utterances")
    ap.add_argument("--try", dest="tries", action="append", default=[], help="settings to try, e.g. context=60,mlpg=0")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    utts = {u.id: u for u in load_features_dir(args.features)}
    print(f"{len(utts)} utterances loaded in {time.perf_counter() - t0:.1f} s", flush=True)
    layout = JointLayout(default_streams())
    base = NeuralSettings()
    tries = [parse_try(t, base) for t in args.tries] or [base]
    seeds = [int(s) for s in args.seeds.split(",") if s] or [None]
    outer = leave_k_out_folds(sorted(utts), 20, seed=args.seed)

    if args.inner:
        fold = outer[0]
        inner = leave_k_out_folds(list(fold.train_ids), 20, seed=args.seed + 1)[: args.inner]
        print(f"inner folds of outer fold 0 ({len(fold.train_ids)} training utterances; test ids untouched)")
        folds = [(f.train_ids, f.test_ids) for f in inner]
    else:
        folds = [(f.train_ids, f.test_ids) for f in outer[: args.folds]]
        print(f"outer folds {list(range(len(folds)))} of {len(outer)} (leave-20-out, seed {args.seed})")

    ridge_scores: list[dict[str, tuple[Any, float]]] = []
    results: dict[tuple[int, int | None, str], list[dict[str, tuple[Any, float]]]] = {}
    fit_times: list[float] = []
    for k, (train_ids, test_ids) in enumerate(folds):
        tic = time.perf_counter()
        data = prepare([utts[i] for i in train_ids], [utts[i] for i in test_ids], args.seed)
        print(f"fold {k}: {len(train_ids)} train / {len(test_ids)} test, prepared in {time.perf_counter() - tic:.1f} s")
        ridge_scores.append(run_ridge(data))
        for t, settings in enumerate(tries):
            for seed in seeds:
                s = settings if seed is None else dataclasses.replace(settings, random_state=seed)
                out, fit_s = run_neural(data, s, layout, both_generations=True)
                fit_times.append(fit_s)
                for gen, sc in out.items():
                    results.setdefault((t, seed, gen), []).append(sc)

    print("\nresults (MSE averaged over folds; ratio = neural / ridge on the same folds)")
    for mode in MODES:
        m = average_folds([f[mode][0] for f in ridge_scores]).mse
        art = float(np.mean([f[mode][1] for f in ridge_scores]))
        print(f"  {'ridge (+-200 ms / 40 ms, alpha 1)':<44} {mode:<10} mse {m:.3e}  articulation {art:.2f}")
    table: dict[tuple[int, str], list[dict[str, float]]] = {}
    for (t, seed, gen), per_fold in results.items():
        label = f"try {t} seed {seed if seed is not None else tries[t].random_state} {gen}"
        table.setdefault((t, gen), []).append(summarise(label, per_fold, ridge_scores))
    if len(seeds) > 1:
        print("\nover seeds (mean +- std of the ratio)")
        for (t, gen), rows in table.items():
            cells = [f"{m} {np.mean([r[m] for r in rows]):.3f} +- {np.std([r[m] for r in rows]):.3f}" for m in MODES]
            print(f"  try {t} {gen}: " + "; ".join(cells))
    for t, s in enumerate(tries):
        print(f"try {t}: {s.to_dict()}")
    total = time.perf_counter() - t0
    print(f"neural fit (3 modes) {np.mean(fit_times):.1f} s mean, {np.max(fit_times):.1f} s max; total {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
