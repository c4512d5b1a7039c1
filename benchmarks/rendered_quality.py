"""Rendered mouth quality as a user sees it: held-out GRID s1 clips rendered into their own video, re-tracked.

For each held-out clip (the model's training record says which clips it never saw), each mode (speech,
speech+au) and each renderer (``pca``: the eigenlips reconstruction; ``samples``: real training mouth crops selected
along the trajectory), the converted mouth is rendered into the clip's own video exactly as ``avlips animate
MODEL --audio CLIP --video CLIP`` does (the same functions: ``prepare_inputs``, ``convert_lips``,
``render_settings``, ``write_outputs``); the output mp4 is then extracted again as training extracts
(``corpus.extract_recording``: the face re-tracked, the aligned mouth crop re-cut) and compared with the original
video's features:

- sharpness: mean gradient magnitude (grey levels per pixel) of the aligned mouth crop, output over original;
- SSIM of the mouth region (``skimage.metrics.structural_similarity`` on the grey crops, its map averaged over the
  region) between output and original;
- flicker: mean absolute frame-to-frame difference of the mouth region, output over original;
- jaw-lowerer spread: standard deviation of the AU re-measured on the output over the original's (and their
  correlation).

The mouth region is the ellipse inscribed in the crop to normalised radius 0.75, where the rendered mouth replaces
the frame's (the blend mask is 1 to 0.55 and fades out by 0.97). A ``passthrough`` row re-encodes the original
frames as the renderers' output is encoded (same H.264 settings) and re-extracts them: what the encoding and the
re-tracking alone cost. Each figure is the mean over clips, with the range over clips beside it.

    .venv/bin/python benchmarks/rendered_quality.py MODEL FEATURES_DIR [--clips 20] [--crf 18] [--scale K]
        [--flat-library]

HD recordings (render crops, ``avlips extract --mouth-scale``): ``--scale K`` measures every figure on the aligned
mouth cut at K times the 80x48 crop (the render crop's resolution; both the original and the output are cut again
so), and adds the finest detail, the mean absolute Laplacian, output over original (the mean gradient's central
differences do not see the finest scale). ``--flat-library`` renders with a library of the model's training clips'
80x48 crops instead of its own (what the same pipeline forced to ``--mouth-scale 1`` gives: the 80x48 features are
the same).

MODEL is from ``avlips train FEATURES_DIR --heldout K`` (its held-out clips are rendered); a model without a
sample library gets one built from its own training clips first (as ``avlips train`` now does). About 10 s per clip
on the shared 2-core machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from skimage.metrics import structural_similarity

from avlips.animate import convert_lips, model_eigenlips, prepare_inputs, render_settings, write_outputs
from avlips.corpus import UtteranceFeatures, extract_recording, load_features_dir
from avlips.features.action_units import AU_NAMES
from avlips.media import read_audio, read_video, write_video
from avlips.model.io import LipsModel
from avlips.render import RenderSettings
from avlips.samples import build_library
from avlips.selection import SelectionSettings

JAW = AU_NAMES.index("jaw_lowerer")
REGION_RADIUS = 0.75


def region_mask(h: int, w: int) -> np.ndarray:
    y = (np.arange(h) + 0.5 - h / 2.0) / (h / 2.0)
    x = (np.arange(w) + 0.5 - w / 2.0) / (w / 2.0)
    return np.sqrt(y[:, None] ** 2 + x[None, :] ** 2) < REGION_RADIUS


def grey(crops: np.ndarray) -> np.ndarray:
    return crops.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


def sharpness(g: np.ndarray, region: np.ndarray) -> float:
    gy, gx = np.gradient(g, axis=(1, 2))
    return float(np.mean(np.hypot(gx, gy)[:, region]))


def flicker(g: np.ndarray, ok: np.ndarray, region: np.ndarray) -> float:
    both = ok[1:] & ok[:-1]
    d = np.abs(np.diff(g, axis=0))[both]
    return float(np.mean(d[:, region]))


def ssim(a: np.ndarray, b: np.ndarray, region: np.ndarray) -> float:
    vals = []
    for x, y in zip(a, b, strict=True):
        _, full = structural_similarity(x, y, data_range=255.0, full=True)
        vals.append(float(np.mean(full[region])))
    return float(np.mean(vals))


def laplacian(g: np.ndarray, region: np.ndarray) -> float:
    import cv2

    return float(np.mean([np.abs(cv2.Laplacian(x.astype(np.float32), cv2.CV_32F))[region].mean() for x in g]))


def mouths(utt: UtteranceFeatures, scale: int) -> np.ndarray:
    """The aligned mouth crops at ``scale`` times the 80x48 crop (its render crops; the crops themselves at 1)."""
    if scale == 1:
        return np.asarray(utt.mouth)
    if utt.render_mouth is None or utt.render_scale != scale:
        raise SystemExit(f"{utt.source}: no render crops at scale {scale}")
    return utt.render_mouth.decode_all(source=utt.source)


def compare(orig: UtteranceFeatures, out: UtteranceFeatures, scale: int = 1) -> dict[str, float]:
    """The figures of one rendered clip against its original (frames with a face in both), on the crops at
    ``scale`` times the 80x48 crop."""
    n = min(len(orig.au), len(out.au))
    ok = np.asarray(orig.face_valid[:n], bool) & np.asarray(out.face_valid[:n], bool)
    crops_in, crops_out = mouths(orig, scale), mouths(out, scale)
    region = region_mask(*crops_in.shape[1:3])
    g_in, g_out = grey(crops_in[:n]), grey(crops_out[:n])
    a, b = np.asarray(out.au)[:n][ok, JAW], np.asarray(orig.au)[:n][ok, JAW]
    fine = {"detail": laplacian(g_out[ok], region) / laplacian(g_in[ok], region)} if scale > 1 else {}
    return {
        **fine,
        "sharpness": sharpness(g_out[ok], region) / sharpness(g_in[ok], region),
        "ssim": ssim(g_out[ok], g_in[ok], region),
        "flicker": flicker(g_out, ok, region) / flicker(g_in, ok, region),
        "jaw_spread": float(a.std() / b.std()),
        "jaw_corr": float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 else float("nan"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("features_dir")
    ap.add_argument("--clips", type=int, default=20, help="held-out clips rendered (default: all, at most 20)")
    ap.add_argument("--modes", default="speech,speech+au")
    ap.add_argument("--renderers", default="pca,samples")
    ap.add_argument("--crf", type=int, default=18)
    ap.add_argument("--crossfade", type=int, default=None, help="the samples renderer's cross-fade frames")
    ap.add_argument("--join-cost", type=float, default=None, help="the selection's join cost")
    ap.add_argument("--no-passthrough", action="store_true")
    ap.add_argument("--scale", type=int, default=1, help="measure at this many times the 80x48 crop (1 to 4)")
    ap.add_argument("--flat-library", action="store_true", help="render with a library of 80x48 crops")
    args = ap.parse_args()
    model = LipsModel.load(args.model)
    utts = load_features_dir(args.features_dir)
    trained = set(model.training.settings.get("utterance_ids", []))
    if not trained:
        raise SystemExit(f"{args.model}: its training record names no utterances; cannot tell which are held out")
    test = [u for u in utts if u.id not in trained][: args.clips]
    if model.samples is None or args.flat_library:
        t0 = time.perf_counter()
        train = [u for u in utts if u.id in trained]
        if args.flat_library:
            train = [dataclasses.replace(u, render_mouth=None) for u in train]
        model.samples = build_library(train, model_eigenlips(model))
        print(f"built a sample library of {len(model.samples)} crops in {time.perf_counter() - t0:.1f} s",
              file=sys.stderr)  # fmt: skip
    print(
        f"{len(test)} held-out clips; sample library {len(model.samples)} crops of {model.samples.crop_shape}, "
        f"{model.samples.nbytes / 1e6:.1f} MB",
        file=sys.stderr,
    )
    base: RenderSettings | None = None  # animate's own settings (render_settings) unless asked otherwise
    if args.crossfade is not None:
        base = dataclasses.replace(base or RenderSettings(), crossfade_frames=args.crossfade)
    if args.join_cost is not None:
        base = dataclasses.replace(base or RenderSettings(), selection=SelectionSettings(join_cost=args.join_cost))
    rows: dict[tuple[str, str], list[dict[str, float]]] = {}
    seconds: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for utt in test:
            inputs = prepare_inputs(utt.source, model.feature_config, video=utt.source)
            if args.scale > 1 and utt.render_scale != args.scale:  # the original's crops at the measured scale
                utt = extract_recording(utt.source, config=model.feature_config, mouth_scale=args.scale)

            def extract(path: Path) -> UtteranceFeatures:
                return extract_recording(path, config=model.feature_config, mouth_scale=args.scale)

            if not args.no_passthrough:
                out = Path(tmp) / "passthrough.mp4"
                video = read_video(utt.source)
                write_video(out, video.frames, video.fps, audio=read_audio(utt.source), crf=args.crf)
                figures = compare(utt, extract(out), args.scale)
                rows.setdefault(("passthrough", "-"), []).append(figures)
            for mode in args.modes.split(","):
                lips = convert_lips(model, inputs, mode)  # type: ignore[arg-type]
                for renderer in args.renderers.split(","):
                    out = Path(tmp) / f"{renderer}-{mode}.mp4"
                    timings: dict[str, float] = {}
                    write_outputs(
                        out,
                        inputs,
                        lips,
                        mode,  # type: ignore[arg-type]
                        eigenlips=model.eigenlips,
                        settings=render_settings(base, renderer, mode),
                        samples=model.samples,
                        crf=args.crf,
                        timings=timings,
                    )
                    seconds[renderer] = seconds.get(renderer, 0.0) + timings.get("render", 0.0)
                    figures = compare(utt, extract(out), args.scale)
                    rows.setdefault((renderer, mode), []).append(figures)
                    print(
                        f"{utt.id} {renderer:8s} {mode:9s} " + " ".join(f"{k} {v:.3f}" for k, v in figures.items()),
                        file=sys.stderr,
                        flush=True,
                    )
    n_frames = sum(len(u.au) for u in test) * len(args.modes.split(","))
    for renderer, s in seconds.items():
        print(f"render time, {renderer}: {1000 * s / n_frames:.2f} ms per frame", file=sys.stderr)
    at = f", measured at {args.scale}x the 80x48 crop" if args.scale > 1 else ""
    print(f"\n{len(test)} held-out GRID s1 clips rendered into their own video (crf {args.crf}), re-tracked{at}:")
    keys = ("detail",) * (args.scale > 1) + ("sharpness", "ssim", "flicker", "jaw_spread", "jaw_corr")
    print(
        "| renderer | mode | "
        + "finest detail (mean abs. Laplacian), output / original | " * (args.scale > 1)
        + "sharpness, output / original | mouth SSIM | flicker, output / original | "
        "jaw-lowerer spread, output / original | jaw-lowerer corr |"
    )
    print("| --- " * (len(keys) + 2) + "|")
    for (renderer, mode), vals in rows.items():
        cells = []
        for key in keys:
            v = np.array([r[key] for r in vals])
            cells.append(f"{np.nanmean(v):.2f} ({np.nanmin(v):.2f}-{np.nanmax(v):.2f})")
        print(f"| {renderer} | {mode} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
