"""Why Rhubarb cues from speech disagree with those of the true video: agreement, the majority guess, the confusions,
and what a stronger jitter filter (larger minimum full scales of the ARKit calibration) would do.

A default model (the neural converter) is trained on one open-protocol fold's training utterances; on its 20 test
utterances the cues from speech are compared frame by frame with the cues measured on each utterance's own video
(X on the pauses of the utterance's audio in both, as ``avlips evaluate`` compares them), both through the model's
calibration, then through calibrations whose minimum full scales (all names but jawOpen)
are multiplied, refitted on the same training shapes. ``--gains`` also widens the predicted lip shape before the
cue rules (its coefficients times each gain; 1 is the plain prediction); ``--inner K`` scores on K utterances drawn
from the fold's training set (seeded) with a model trained on the others, so that a gain can be chosen without the
test utterances.

    python benchmarks/rhubarb_cues.py FEATURES_DIR [--fold 1] [--scales 1,1.5,2] [--gains 1] [--inner 0] [--jobs 2]
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from avlips.avatar import avatar_track, speech_pauses
from avlips.blendshapes import MIN_FULL_SCALE, BlendshapeCalibration
from avlips.corpus import load_features_dir
from avlips.evaluation.folds import leave_k_out_folds
from avlips.model.convert import convert_targets
from avlips.model.inputs import utterance_streams
from avlips.training import TrainSettings, train_model
from avlips.visemes import cues_at, rhubarb_cues


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("features", type=Path)
    ap.add_argument("--fold", type=int, default=1)
    ap.add_argument("--scales", default="1,1.5,2")
    ap.add_argument("--gains", default="1", help="factors on the predicted lip shape's coefficients")
    ap.add_argument("--inner", type=int, default=0, help="score on this many of the fold's training utterances")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    by_id = {u.id: u for u in load_features_dir(args.features)}
    fold = leave_k_out_folds(sorted(by_id), 20, seed=0)[args.fold]
    train, test = fold.split(by_id)
    if args.inner:  # held out of the fold's training set: the test utterances stay unseen
        pick = set(np.random.default_rng(7).choice(len(train), args.inner, replace=False).tolist())
        train, test = [u for k, u in enumerate(train) if k not in pick], [u for k, u in enumerate(train) if k in pick]
    model = train_model(train, TrainSettings(samples_max_frames=0), jobs=args.jobs, quiet=True)
    target = model.shape
    assert target is not None and target.basis.neutral_ is not None
    basis, rate = target.basis, model.feature_config.frame_rate
    recon = [basis.shapes(basis.transform(u.lip_shape[u.face_valid], u.lip_neutral)) for u in train]
    converted, truth, times = [], [], []
    for u in test:
        a = utterance_streams(u, model)
        coefs = convert_targets(model, a, "speech")["shape"]
        converted.append(np.concatenate([np.repeat(coefs[:1], a.first_frame, axis=0), coefs]))
        truth.append(u.lip_shape - u.lip_neutral + basis.neutral_)
        times.append(u.video_times)
    for gain, scale in ((float(g), float(x)) for g in args.gains.split(",") for x in args.scales.split(",")):
        pred = [
            avatar_track(target, gain * c, rate, np.clip(vt, 0.0, (len(c) - 1) / rate)).shapes
            for c, vt in zip(converted, times, strict=True)
        ]
        minima = {k: v * scale for k, v in MIN_FULL_SCALE.items() if k != "jawOpen"}
        cal = BlendshapeCalibration.fit(recon, basis.neutral_, min_full=minima)
        x, y = [], []
        for p, s, vt, u in zip(pred, truth, times, test, strict=True):
            duration = float(vt[-1]) + 1.0 / test[0].fps
            pauses = speech_pauses(target, u.mfcc, rate, vt)  # X on the audio's pauses in both, as evaluate has it
            x.append(cues_at(rhubarb_cues(cal.weights(s), vt, duration=duration, pauses=pauses), vt))
            y.append(cues_at(rhubarb_cues(cal.weights(p), vt, duration=duration, pauses=pauses), vt))
        true, got = np.concatenate(x), np.concatenate(y)
        top, n_top = Counter(true.tolist()).most_common(1)[0]
        wrong = true != got
        ab_as_x = np.mean(np.isin(true[wrong], ["A", "B"]) & (got[wrong] == "X")) if wrong.any() else 0.0
        print(
            f"gain {gain:g}, minimum full scales x{scale:g}: agreement {np.mean(~wrong):.3f};"
            f" always-{top} guess {n_top / len(true):.3f}; true X {np.mean(true == 'X'):.3f};"
            f" disagreeing frames true A or B predicted X {ab_as_x:.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
