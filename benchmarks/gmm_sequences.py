"""The GMM's two mixture sequences against the network, on the clips a model was not trained on.

The MAP sequence (Eq. 4, what MCTE refines) and Toda et al.'s soft, posterior-weighted one (``--sequence soft``),
beside the neural converter, from speech and from speech+AU: the lips error (Eq. 16, squared norm in PCA units, on
the frames with a face) averaged over the model's held-out utterances (``avlips train ... --heldout K`` keeps their
ids). ``benchmarks/timing_shift.py`` gives the other side: how much each moves under a sub-frame delay.

    python benchmarks/gmm_sequences.py MODEL FEATURES_DIR
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from avlips.corpus import load_features_dir
from avlips.model.convert import convert_statics
from avlips.model.inputs import utterance_streams
from avlips.model.io import LipsModel

SYSTEMS = {"gmm, map": {"converter": "gmm"}, "gmm, soft": {"converter": "gmm", "sequence": "soft"},
           "neural": {"converter": "neural"}}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path)
    ap.add_argument("features", type=Path)
    args = ap.parse_args()
    model = LipsModel.load(args.model, samples=False)
    held = set(model.training.settings.get("heldout_ids") or ())
    if not held:
        raise SystemExit(f"{args.model}: no held-out ids (train it with --heldout K)")
    utts = [u for u in load_features_dir(args.features) if u.id in held]
    systems = {k: v for k, v in SYSTEMS.items() if v["converter"] != "neural" or model.neural is not None}
    for mode in ("speech", "speech+au"):
        err: dict[str, list[float]] = {name: [] for name in systems}
        for u in utts:
            a = utterance_streams(u, model)
            ok = a.face_valid
            for name, options in systems.items():
                y = convert_statics(model, {"mfcc": a["mfcc"], "au": a["au"]}, mode, au_missing=~ok, **options)
                err[name].append(float(np.sum((y[ok] - a["lips"][ok]) ** 2, axis=1).mean()))
        cells = ", ".join(f"{name} {np.mean(v):.3e}" for name, v in err.items())
        print(f"{mode:9s} ({len(utts)} clips): {cells}")


if __name__ == "__main__":
    main()
