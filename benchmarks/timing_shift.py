"""How much a sub-frame shift of the speech moves each converter's lips: the MAP mixture sequence's brittleness.

The speech of the clips a model was not trained on (``avlips train ... --heldout K`` keeps their ids in the model) is
converted as it is and delayed by 1.5 ms (24 samples at 16 kHz, a third of a 5 ms frame: what a resampler's delay or
a capture's jitter gives), and the RMS difference of the two lips trajectories is reported over the first's RMS, per
converter (the GMM with its MAP and soft mixture sequences, the network), beside what delaying a converted trajectory
itself by as much does: what a converter adds above that is its sensitivity to timing.

Then the same clips as ``serve`` hears them from a 48 kHz client (its streaming resampler, in 10 ms chunks) against
the file read at the model's rate (as ``live`` reads it), through the streaming converter of each converter: what
remains there is the two resamplers' filters.

    python benchmarks/timing_shift.py MODEL [--clips 6] [--shift-samples 24]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from avlips.animate import convert_lips, prepare_inputs
from avlips.media import Audio, read_audio, write_audio
from avlips.model.io import LipsModel

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path)
    ap.add_argument("--clips", type=int, default=6)
    ap.add_argument("--shift-samples", type=int, default=24)
    args = ap.parse_args()
    model = LipsModel.load(args.model, samples=False)
    held = model.training.settings.get("heldout_ids") or []
    if not held:
        raise SystemExit(f"{args.model}: no held-out ids (train it with --heldout K)")
    data = Path(os.environ.get("AVLIPS_DATA", ROOT.parent / "shared" / "data")) / "grid" / "s1"
    rate = model.feature_config.sample_rate
    systems = {"gmm, map": {"converter": "gmm"}, "gmm, soft": {"converter": "gmm", "sequence": "soft"}}
    if getattr(model, "neural", None) is not None:
        systems["neural"] = {"converter": "neural"}
    out: dict[str, list[float]] = {name: [] for name in systems}
    shift_only: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        for uid in held[: args.clips]:
            x = read_audio(data / f"{uid}.mpg", sample_rate=rate).samples
            shifted = np.concatenate([np.zeros(args.shift_samples, np.float32), x[: -args.shift_samples]])
            paths = [Path(tmp) / "a.wav", Path(tmp) / "b.wav"]
            for path, samples in zip(paths, (x, shifted), strict=True):
                write_audio(path, Audio(samples, rate))
            inputs = [prepare_inputs(p, model.feature_config) for p in paths]
            for name, options in systems.items():
                a, b = (convert_lips(model, i, "speech", **options) for i in inputs)  # type: ignore[arg-type]
                n = min(len(a), len(b))
                out[name].append(float(np.sqrt(np.mean((a[:n] - b[:n]) ** 2)) / np.sqrt(np.mean(a[:n] ** 2))))
                if name == "neural" or (name == "gmm, soft" and "neural" not in systems):
                    # the trajectory itself delayed: what the shift alone would do (linear interpolation)
                    t = np.arange(len(a), dtype=np.float64)
                    lag = args.shift_samples / rate * model.feature_config.frame_rate  # frames
                    moved = np.stack([np.interp(t - lag, t, a[:, k]) for k in range(a.shape[1])], axis=1)
                    shift_only.append(float(np.sqrt(np.mean((a - moved) ** 2)) / np.sqrt(np.mean(a**2))))
    print(f"a {1000 * args.shift_samples / rate:.2f} ms delay of the speech, {len(out[next(iter(out))])} clips:")
    for name, values in {**out, "the shift alone": shift_only}.items():
        print(f"  {name:15s} lips moved by {100 * np.mean(values):.1f} % of their RMS (clips: "
              f"{', '.join(f'{100 * v:.1f}' for v in values)})")  # fmt: skip
    gaps = resampler_gap(model, [data / f"{uid}.mpg" for uid in held[: args.clips]])
    print("48 kHz through serve's resampler against the file read at the model's rate, streamed (look-ahead 50 ms):")
    for name, values in gaps.items():
        print(f"  {name:15s} lips differ by {100 * np.mean(values):.1f} % of their RMS (clips: "
              f"{', '.join(f'{100 * v:.1f}' for v in values)})")  # fmt: skip


def resampler_gap(model: LipsModel, clips: list[Path]) -> dict[str, list[float]]:
    """Per converter, the RMS difference (over the RMS) of the streamed lips from 48 kHz through the server's
    resampler and from the file read at the model's rate."""
    from avlips.serve.resample import StreamResampler
    from avlips.streaming.converter import StreamingConverter

    rate = model.feature_config.sample_rate
    out: dict[str, list[float]] = {}
    for clip in clips:
        direct = read_audio(clip, sample_rate=rate).samples
        x48 = np.asarray(read_audio(clip, sample_rate=48000).samples)
        r = StreamResampler(48000, rate)
        pieces = [r(x48[i : i + 480]) for i in range(0, x48.size, 480)] + [r(np.zeros(0), last=True)]
        served = np.concatenate(pieces).astype(np.float32)
        for converter in ("gmm", "neural") if getattr(model, "neural", None) is not None else ("gmm",):
            lips = []
            for samples in (direct, served):
                with StreamingConverter(model, "speech", lookahead_ms=50, converter=converter) as conv:
                    conv.push_audio(samples)
                    conv.flush()
                    lips.append(conv.pull_all()[1])
            n = min(len(lips[0]), len(lips[1]))
            a, b = lips[0][:n], lips[1][:n]
            out.setdefault(converter, []).append(float(np.sqrt(np.mean((a - b) ** 2)) / np.sqrt(np.mean(a**2))))
    return out


if __name__ == "__main__":
    main()
