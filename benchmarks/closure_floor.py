"""The visemes' closure floor (``avlips.visemes.CLOSURE_JAW_FLOOR``) against the Rhubarb agreement it gives.

MODEL must come from ``avlips train FEATURES -o MODEL --heldout K``: its held-out utterances (their ids are in the
model) are converted from speech, and their Rhubarb cues compared with the true video's, as ``avlips score`` does
(:func:`avlips.evaluation.avatar_metrics.score_avatar`), for each floor. The floor changes the reference's cues as
much as the prediction's (both are read by the same rules), so the figures say how the rule moves the measure, not
how good the lips are; it shows why the floor was not chosen by them.

    python benchmarks/closure_floor.py MODEL FEATURES_DIR [--floors 0.1,0.2,0.36,1.0]
"""

from __future__ import annotations

import argparse

import avlips.visemes as visemes
from avlips.corpus import load_features_dir
from avlips.evaluation.avatar_metrics import score_avatar, summarize
from avlips.model.convert import convert_targets
from avlips.model.inputs import utterance_streams
from avlips.model.io import LipsModel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("features")
    ap.add_argument("--floors", default="0.1,0.2,0.36,1.0")
    args = ap.parse_args()
    model = LipsModel.load(args.model, samples=False)
    held = set(model.training.settings.get("heldout_ids") or ())
    if not held:
        raise SystemExit(f"{args.model}: no held-out utterances (train it with --heldout K)")
    utts = [u for u in load_features_dir(args.features) if u.id in held]
    shapes = {}
    for u in utts:
        streams = utterance_streams(u, model)
        shapes[u.id] = convert_targets(model, streams, "speech", au_missing=~streams.face_valid)["shape"]
    default = visemes.CLOSURE_JAW_FLOOR
    print(f"{len(utts)} held-out utterances, from speech (the default floor is {default})")
    try:
        for floor in (float(f) for f in args.floors.split(",")):
            visemes.CLOSURE_JAW_FLOOR = floor  # read by viseme_features at each call
            s = summarize([score_avatar(model, u, shapes[u.id]) for u in utts], model)
            print(f"floor {floor:5.2f}: Rhubarb agreement {100 * s['rhubarb_agreement']:.1f} %, "
                  f"on the speech frames {100 * s['rhubarb_speech_agreement']:.1f} %")  # fmt: skip
    finally:
        visemes.CLOSURE_JAW_FLOOR = default


if __name__ == "__main__":
    main()
