"""How far each ARKit weight moves on unseen utterances: the true video's and the converted ones, name by name.

MODEL must come from ``avlips train FEATURES -o MODEL --heldout K``: its held-out utterances (their ids are in the
model) are converted from speech and from speech+AU, and the ARKit weights of the converted lip shape and of the true
video's (on the video frames with a face) are summarised by their median, 95th percentile and maximum per name, with
the share of frames where ``mouthClose`` exceeds ``jawOpen`` (never, by ARKit's rig convention, which the weights
follow). It says which names a speaker moves, and how far, before a rig is driven with them.

    python benchmarks/arkit_ranges.py MODEL FEATURES_DIR
"""

from __future__ import annotations

import argparse

import numpy as np

from avlips.avatar import shape_target
from avlips.blendshapes import ARKIT_MOUTH_NAMES
from avlips.corpus import load_features_dir
from avlips.model.convert import convert_targets
from avlips.model.inputs import utterance_streams
from avlips.model.io import LipsModel
from avlips.streams import resample_trajectory


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("features")
    args = ap.parse_args()
    model = LipsModel.load(args.model, samples=False)
    held = set(model.training.settings.get("heldout_ids") or ())
    if not held:
        raise SystemExit(f"{args.model}: no held-out utterances (train it with --heldout K)")
    target = shape_target(model)
    assert target.calibration is not None and target.basis.neutral_ is not None
    rate = model.feature_config.frame_rate
    found = {"true": [], "speech": [], "speech+au": []}  # type: dict[str, list[np.ndarray]]
    for utt in load_features_dir(args.features):
        if utt.id not in held:
            continue
        assert utt.lip_shape is not None and utt.lip_neutral is not None
        valid = np.asarray(utt.face_valid, dtype=bool)
        found["true"].append(
            target.calibration.weights((utt.lip_shape - utt.lip_neutral + target.basis.neutral_)[valid])
        )
        streams = utterance_streams(utt, model)
        times = np.clip(np.asarray(utt.video_times)[valid], 0.0, (len(streams["mfcc"]) - 1) / rate)
        for mode in ("speech", "speech+au"):
            coefs = convert_targets(model, streams, mode, au_missing=~streams.face_valid)["shape"]
            shapes = target.shapes(resample_trajectory(coefs, rate, times))
            found[mode].append(target.calibration.weights(shapes))
    w = {k: np.concatenate(v) for k, v in found.items()}
    print(f"{len(found['true'])} held-out utterances, {len(w['true'])} video frames with a face")
    print(f"{'name':20s}" + "".join(f" | {k:^14s}" for k in w))
    print(f"{'':20s}" + " |  p50  p95  max " * len(w))
    for i, name in enumerate(ARKIT_MOUTH_NAMES):
        cells = "".join(
            f" | {np.percentile(v[:, i], 50):4.2f} {np.percentile(v[:, i], 95):4.2f} {v[:, i].max():4.2f}"
            for v in w.values()
        )
        print(f"{name:20s}{cells}")
    jaw, close = ARKIT_MOUTH_NAMES.index("jawOpen"), ARKIT_MOUTH_NAMES.index("mouthClose")
    for k, v in w.items():
        print(f"{k}: mouthClose above jawOpen in {np.mean(v[:, close] > v[:, jaw] + 1e-12):.1%} of the frames")


if __name__ == "__main__":
    main()
