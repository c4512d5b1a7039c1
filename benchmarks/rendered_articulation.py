"""Articulation as a user sees it: held-out GRID s1 clips rendered into their own video, the output re-tracked.

For each converter (the default neural one, the GMM of the same model, the paper's recipe) and mode (speech,
speech+au), ``avlips.animate`` renders the converted mouth into the clip's own video (``--video``, the speaker's
face as the target); ``corpus.extract_recording`` then tracks the face in the output mp4 exactly as extraction does
for training, and the jaw-lowerer AU (mouth opening) measured on the output is compared with the one measured on the
original video: the ratio of their standard deviations over the clip (1: the mouth opens as far as the truth; the
issue's complaint was 0.17-0.66 from speech) and their correlation. The eigenlips MSE of the re-extracted mouth
against the original's is printed beside it.

    .venv/bin/python benchmarks/rendered_articulation.py FEATURES_DIR [--clips 6] [--seed 0]

FEATURES_DIR is ``avlips extract`` of the 360 GRID s1 clips (their videos are read back through the features'
sources). Models are trained on every other utterance (the clips rendered are never trained on). About 10-15
minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from avlips.animate import animate
from avlips.corpus import extract_recording, load_features_dir
from avlips.features.action_units import AU_NAMES
from avlips.model.inputs import utterance_streams
from avlips.model.io import LipsModel
from avlips.training import MCTESettings, TrainSettings, train_model

JAW = AU_NAMES.index("jaw_lowerer")


def _model(cache: Path | None, name: str, train: Callable[[], LipsModel]) -> LipsModel:
    path = None if cache is None else cache / f"{name}.npz"
    if path is not None and path.is_file():
        return LipsModel.load(path)
    model = train()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path)
    return model


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("features_dir")
    ap.add_argument("--clips", type=int, default=6, help="held-out clips rendered (default 6)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mixtures", type=int, default=32)
    ap.add_argument("--max-iter", type=int, default=30)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--cache", type=Path, help="keep the trained models here and reuse them on a rerun")
    ap.add_argument("--train", type=int, default=0, help="train on this many utterances only (a quick smoke run)")
    args = ap.parse_args()
    utts = load_features_dir(args.features_dir)
    rng = np.random.default_rng(args.seed)
    pick = set(rng.choice(len(utts), args.clips, replace=False).tolist())
    test = [u for i, u in enumerate(utts) if i in pick]
    train = [u for i, u in enumerate(utts) if i not in pick]
    if args.train:
        train = train[: args.train]
    t0 = time.perf_counter()
    common = dict(mixtures=args.mixtures, max_iter=args.max_iter, mcte=MCTESettings(epochs=5), random_state=args.seed)
    default = _model(
        args.cache,
        "default",
        lambda: train_model(train, TrainSettings(converter="neural", **common), jobs=args.jobs, quiet=True),
    )
    paper = _model(
        args.cache, "paper", lambda: train_model(train, TrainSettings.paper(**common), jobs=args.jobs, quiet=True)
    )
    print(
        f"trained on {len(train)} utterances in {time.perf_counter() - t0:.0f} s; rendering {len(test)} held-out "
        "clips into their own video",
        file=sys.stderr,
    )
    systems = [("neural", default, "neural"), ("gmm", default, "gmm"), ("paper gmm", paper, "gmm")]
    rows: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for utt in test:
            orig = np.asarray(utt.au, dtype=np.float64)
            valid = np.asarray(utt.face_valid, dtype=bool)
            for name, model, converter in systems:
                for mode in ("speech", "speech+au"):
                    out = Path(tmp) / f"{utt.id}-{converter}-{mode}.mp4"
                    animate(model, audio=utt.source, video=utt.source, mode=mode, output=out, converter=converter)
                    again = extract_recording(out, config=model.feature_config)
                    n = min(len(again.au), len(orig))
                    ok = valid[:n] & np.asarray(again.face_valid[:n], dtype=bool)
                    a, b = np.asarray(again.au)[:n][ok, JAW], orig[:n][ok, JAW]
                    ratio = float(a.std() / b.std()) if b.std() > 0 else float("nan")
                    corr = float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else float("nan")
                    # the mouth crops of the output on the model's basis, against the original's
                    lips_out = utterance_streams(again, model)["lips"]
                    lips_in = utterance_streams(utt, model)["lips"]
                    m = min(len(lips_out), len(lips_in))
                    mse = float(np.mean(np.sum((lips_out[:m] - lips_in[:m]) ** 2, axis=1)))
                    rows.setdefault((name, mode), []).append((ratio, corr, mse))
                    print(
                        f"{utt.id} {name:9s} {mode:9s} jaw std ratio {ratio:.2f} corr {corr:.2f} mouth mse {mse:.4g}",
                        file=sys.stderr,
                        flush=True,
                    )
    print(f"\n{len(test)} held-out GRID s1 clips (seed {args.seed}), rendered into their own video and re-tracked:")
    print(
        "| converter | mode | jaw-lowerer std, output / original (mean, min-max) | jaw-lowerer corr | "
        "re-extracted mouth MSE |"
    )
    print("| --- | --- | --- | --- | --- |")
    for (name, mode), vals in rows.items():
        r = np.array(vals)
        print(
            f"| {name} | {mode} | {np.nanmean(r[:, 0]):.2f} ({np.nanmin(r[:, 0]):.2f}-{np.nanmax(r[:, 0]):.2f}) | "
            f"{np.nanmean(r[:, 1]):.2f} | {np.mean(r[:, 2]):.4g} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
