"""How the samples renderer's per-mode settings were chosen: the selection gain and the sharpening, on clips no model
involved has seen.

A default model is trained on every s1 clip but ``--inner`` clips drawn at random (seeded; they are neither trained
on nor in its sample library). Each inner clip is rendered into its own video from speech and from speech+au, as
``avlips animate MODEL --audio CLIP --video CLIP`` does, once per candidate value, and re-tracked as
``benchmarks/rendered_quality.py`` does (its ``compare``: sharpness, mouth SSIM, flicker, jaw-lowerer spread and
correlation, output over original). The rule of ``avlips.animate.SELECTION_GAIN`` / ``SELECTION_SHARPEN``: the
smallest gain whose mean jaw-lowerer spread reaches 0.91 (the re-tracking's own ceiling), then, at that gain, the
smallest sharpening whose mean sharpness reaches 0.97.

    python benchmarks/render_tuning.py FEATURES_DIR [--inner 8] [--seed 2026] [--model M.npz]
        [--gains speech=1.4,1.6,1.8,2.0 --gains speech+au=1,1.2,1.4] [--sharpen 0.6,0.8,1.0]

About 2 minutes of training and 5-10 s per clip and setting on the 2-core machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

from avlips.animate import convert_lips, prepare_inputs, render_settings, write_outputs
from avlips.corpus import extract_recording, load_features_dir
from avlips.model.io import LipsModel
from avlips.render import SAMPLES_SHARPEN
from avlips.training import TrainSettings, train_model

SPREAD_GOAL, SHARP_GOAL = 0.91, 0.97


def _grid(text: str) -> tuple[str, list[float]]:
    mode, _, values = text.partition("=")
    return mode, [float(v) for v in values.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("features", type=Path)
    ap.add_argument("--inner", type=int, default=8, help="clips left out of the model and its library")
    ap.add_argument("--seed", type=int, default=2026, help="which clips")
    ap.add_argument("--model", type=Path, help="reuse (or write) the model trained without the inner clips")
    ap.add_argument("--gains", action="append", type=_grid, help="MODE=G1,G2,... (repeatable)")
    ap.add_argument("--sharpen", default="0.6,0.8,1.0", help="amounts tried at each mode's chosen gain")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).parent))
    from rendered_quality import compare  # the re-tracked figures, measured as that benchmark measures them

    gains = dict(args.gains or [("speech", [1.4, 1.6, 1.8, 2.0]), ("speech+au", [1.0, 1.2, 1.4])])
    feats = load_features_dir(args.features)
    inner = set(np.random.default_rng(args.seed).choice(len(feats), args.inner, replace=False).tolist())
    test = [u for i, u in enumerate(feats) if i in inner]
    if args.model is not None and args.model.exists():
        model = LipsModel.load(args.model)
        if set(model.training.settings.get("utterance_ids", [])) & {u.id for u in test}:
            raise SystemExit(f"{args.model} was trained on some of the inner clips")
    else:
        model = train_model([u for i, u in enumerate(feats) if i not in inner], TrainSettings(), jobs=2, quiet=True)
        if args.model is not None:
            model.save(args.model)

    def measure(mode: str, gain: float, sharpen: float) -> dict[str, float]:
        rows = []
        with tempfile.TemporaryDirectory() as tmp:
            for utt in test:
                inputs = prepare_inputs(utt.source, model.feature_config, video=utt.source)
                s = render_settings(None, "samples", mode)
                s = dataclasses.replace(s, selection=dataclasses.replace(s.selection, gain=gain), sharpen=sharpen)
                out = Path(tmp) / "out.mp4"
                lips = convert_lips(model, inputs, mode)  # type: ignore[arg-type]
                write_outputs(out, inputs, lips, mode, eigenlips=model.eigenlips, settings=s,  # type: ignore[arg-type]
                              samples=model.samples, crf=18)  # fmt: skip
                rows.append(compare(utt, extract_recording(out, config=model.feature_config)))
        mean = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}
        print(f"{mode:9s} gain {gain:<4g} sharpen {sharpen:<4g} "
              + " ".join(f"{k} {v:.3f}" for k, v in mean.items()), flush=True)  # fmt: skip
        return mean

    for mode, grid in gains.items():
        spreads = {g: measure(mode, g, SAMPLES_SHARPEN)["jaw_spread"] for g in grid}  # the renderer's own sharpening
        chosen = next((g for g in grid if spreads[g] >= SPREAD_GOAL), grid[-1])
        sharp = {a: measure(mode, chosen, a)["sharpness"] for a in map(float, args.sharpen.split(","))}
        amount = next((a for a, v in sharp.items() if v >= SHARP_GOAL), max(sharp))
        print(f"{mode}: gain {chosen:g} (spread >= {SPREAD_GOAL}), sharpen {amount:g} (sharpness >= {SHARP_GOAL})")


if __name__ == "__main__":
    main()
