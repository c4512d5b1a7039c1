"""The GMM's input preparation and lips windows, side by side with ridge on open-protocol folds of real data.

Trains the joint GMM (ML, then MCTE per mode) with each variant on the training utterances of some leave-20-out
folds and seeds, and scores the held-out utterances against ridge on the same folds and inputs. Scores are on the
frames at the video's own frame times (``kmse``), where the truth does not depend on the interpolant (every variant's
interpolant passes through the video frames), and on every 200 fps frame (``mse``). Also the articulation ratio and
the zigzag (RMS of the second difference over RMS of the first: a 2-frame zigzag makes it large).

    .venv/bin/python benchmarks/gmm_variants.py FEATURES_DIR --folds 0,5 --seeds 0,1 --variants legacy,new,new+dd

One JSON line per (fold, seed, variant, mode, system) on stdout, then a summary table; takes about a minute per
variant, fold and seed on 2 cores (32 mixtures, 30 EM iterations, 5 MCTE epochs).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from avlips.corpus import load_features_dir
from avlips.evaluation.baselines import RidgeBaseline
from avlips.evaluation.engine import GMMEngine
from avlips.evaluation.folds import leave_k_out_folds
from avlips.evaluation.metrics import pool, score_utterance
from avlips.model.inputs import LEGACY_PREPARATION, Preparation
from avlips.training import MCTESettings, TrainSettings

VARIANTS = {
    "legacy": dict(preparation=LEGACY_PREPARATION),
    "edges": dict(preparation=Preparation(edges="replicate", interpolation="linear")),
    "new": dict(preparation=Preparation()),
    "new+dd": dict(preparation=Preparation(), lips_windows="delta-delta"),
    "legacy+dd": dict(preparation=LEGACY_PREPARATION, lips_windows="delta-delta"),
    "ctx": dict(preparation=Preparation(), context_ms=160, context_stride_ms=40, context_dims=24),
    "ctx-lin": dict(
        preparation=Preparation(interpolation="linear"), context_ms=160, context_stride_ms=40, context_dims=24
    ),
    "ctx32": dict(preparation=Preparation(), context_ms=160, context_stride_ms=20, context_dims=32),
    "ctx200": dict(preparation=Preparation(), context_ms=200, context_stride_ms=40, context_dims=32),
    "cca": dict(context_ms=160, context_stride_ms=40, context_dims=24, context_projection="cca"),
    "cca200": dict(context_ms=200, context_stride_ms=40, context_dims=24, context_projection="cca"),
    "cca40": dict(context_ms=200, context_stride_ms=40, context_dims=40, context_projection="cca"),
    "pca200": dict(context_ms=200, context_stride_ms=40, context_dims=24),
    "base": dict(),
    "experts": dict(gmm_experts=True),
    "experts-a": dict(gmm_experts=True, mcte_update=("means", "precisions", "experts")),
    "cca-experts": dict(
        context_ms=200, context_stride_ms=40, context_dims=24, context_projection="cca", gmm_experts=True
    ),
    "cca-experts-a": dict(
        context_ms=200,
        context_stride_ms=40,
        context_dims=24,
        context_projection="cca",
        gmm_experts=True,
        mcte_update=("means", "precisions", "experts"),
    ),
    "pca-experts": dict(context_ms=200, context_stride_ms=40, context_dims=24, gmm_experts=True),
    "ctx+dd": dict(
        preparation=Preparation(), context_ms=160, context_stride_ms=40, context_dims=24, lips_windows="delta-delta"
    ),
}


def articulation(pred: np.ndarray, true: np.ndarray) -> float:
    return float(np.mean(pred[:, :3].std(axis=0) / np.maximum(true[:, :3].std(axis=0), 1e-9)))


def zigzag(pred: np.ndarray) -> float:
    d2 = np.diff(pred, 2, axis=0)
    return float(np.sqrt(np.mean(d2**2)) / max(np.sqrt(np.mean(np.diff(pred, axis=0) ** 2)), 1e-9))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("features")
    ap.add_argument("--folds", default="0")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--variants", default="legacy,new")
    ap.add_argument("--mixtures", type=int, default=32)
    ap.add_argument("--max-iter", type=int, default=30)
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--n-train", type=int, default=0)
    ap.add_argument("--modes", default="speech,speech+au")
    ap.add_argument(
        "--inner", action="store_true", help="test on 20 of each fold's training utterances (seeded), train on the rest"
    )
    args = ap.parse_args()
    utts = {u.id: u for u in load_features_dir(args.features)}
    folds = leave_k_out_folds(sorted(utts), 20, seed=0)
    modes = args.modes.split(",")
    rows = []
    for fi in map(int, args.folds.split(",")):
        fold = folds[fi]
        train, test = fold.split(utts)
        if args.inner:  # choose settings without the fold's test utterances
            pick = set(np.random.default_rng(fi).choice(len(train), 20, replace=False).tolist())
            train, test = [u for i, u in enumerate(train) if i not in pick], [train[i] for i in sorted(pick)]
        if args.n_train:
            train = train[: args.n_train]
        for seed in map(int, args.seeds.split(",")):
            for vname in args.variants.split(","):
                t0 = time.perf_counter()
                variant = dict(VARIANTS[vname])
                settings = TrainSettings(
                    mixtures=args.mixtures,
                    max_iter=args.max_iter,
                    mcte=MCTESettings(epochs=args.epochs, update=variant.pop("mcte_update", ("means", "precisions"))),
                    random_state=seed,
                    **variant,
                )
                eng = GMMEngine(settings)
                ml = eng.fit(train, n_components=args.mixtures, random_state=seed)
                tr = [eng.streams(ml, u) for u in train]
                te = [eng.streams(ml, u) for u in test]
                ridge = RidgeBaseline(tuple(dict.fromkeys([*modes, "speech"]))).fit(tr)
                for mode in modes:
                    mc = eng.refine(ml, tr, mode=mode, random_state=seed)
                    for crit, model in (("ml", ml), ("mcte", mc), ("ridge", None)):
                        scores, art, zz, kscores = [], [], [], []
                        for s in te:
                            missing = None if mode == "speech" else ~s["au_valid"]
                            if model is None:
                                pred = ridge.predict(s, mode, missing)
                            else:
                                pred = eng.convert(model, s, mode, missing)
                            scores.append(score_utterance(str(s["id"]), pred, s["lips"]))
                            ph = s["times"] * 25.0
                            knots = np.abs(ph - np.round(ph)) < 1e-6
                            kscores.append(score_utterance(str(s["id"]), pred[knots], s["lips"][knots]))
                            art.append(articulation(pred, s["lips"]))
                            zz.append(zigzag(pred))
                        m = pool(scores)
                        km = pool(kscores)
                        row = dict(
                            fold=fi,
                            seed=seed,
                            variant=vname,
                            mode=mode,
                            crit=crit,
                            mse=m.mse,
                            kmse=km.mse,
                            nmse=m.nmse,
                            corr=m.corr,
                            art=float(np.mean(art)),
                            zigzag=float(np.mean(zz)),
                        )
                        rows.append(row)
                        print(json.dumps(row), flush=True)
                print(f"# {vname} fold {fi} seed {seed}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    summary(rows)
    return 0


def summary(rows: list[dict[str, object]]) -> None:
    ridge = {(r["fold"], r["seed"], r["variant"], r["mode"]): r["kmse"] for r in rows if r["crit"] == "ridge"}
    groups: dict[tuple[object, ...], list[dict[str, object]]] = {}
    for r in rows:
        if r["crit"] != "ridge":
            groups.setdefault((r["variant"], r["mode"], r["crit"]), []).append(r)
    print("variant | mode | system | runs | kmse | kmse over ridge (mean ± std) | articulation | zigzag")
    for (variant, mode, crit), rs in sorted(groups.items(), key=lambda kv: str(kv[0])):
        ratios = [float(r["kmse"]) / float(ridge[(r["fold"], r["seed"], variant, mode)]) for r in rs]  # type: ignore[arg-type]
        print(
            f"{variant} | {mode} | {crit} | {len(rs)} | {np.mean([r['kmse'] for r in rs]):.4g} | "
            f"{np.mean(ratios):.3f} ± {np.std(ratios):.3f} | {np.mean([r['art'] for r in rs]):.2f} | "
            f"{np.mean([r['zigzag'] for r in rs]):.2f}"
        )


if __name__ == "__main__":
    raise SystemExit(main())
