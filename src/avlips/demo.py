"""The built-in demo: runs whatever part of the pipeline exists on generated data, with no data of one's own."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from avlips.streams import STATIC_DELTA_DELTA2, apply_windows, default_streams


def run_demo(output: str | Path, *, seed: int = 0, quiet: bool = False) -> None:
    """Run the demo, writing its files under ``output``."""
    out = Path(output)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.standard_normal((200, 13)), axis=0)
    feats = apply_windows(x - x.mean(axis=0), STATIC_DELTA_DELTA2)
    if not quiet:
        for s in default_streams():
            print(f"stream {s.name}: {s.static_dim} statics, {s.dim} with dynamic features")
        print(f"computed dynamic features of a random 200-frame stream: shape {feats.shape}")
