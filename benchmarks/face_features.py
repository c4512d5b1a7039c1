"""Face features on real GRID clips: tracker speed side by side with bare MediaPipe, and eigenlips PSNR.

Run from the project root (one process; the machine's other load changes the figures, so run it on a quiet machine)::

    nice .venv/bin/python benchmarks/face_features.py --clips 24 --held-out 4

It prints, per video frame, wall-clock and CPU time (``time.process_time``: on a shared machine the CPU time is what
says how many frames a free core would do) of: decoding (avlips.media), bare MediaPipe
(``mp.solutions.face_mesh.FaceMesh.process``, the peer), avlips' ``track_faces`` (the same model plus landmark
conversion, gap filling and the pose fit), the AUs, the mouth transforms and the crops, with the ratio of
``track_faces`` to bare MediaPipe; then the PSNR of held-out mouth crops reconstructed from 20 eigenlips against the
mean image.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from avlips.features.action_units import action_units, neutral_shape
from avlips.features.config import FeatureConfig
from avlips.features.eigenlips import Eigenlips
from avlips.features.face import FaceTracker, track_faces
from avlips.features.mouth import crop_mouths, mouth_transforms
from avlips.media import read_video

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid" / "s1" / "video"


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0**2 / np.mean((np.asarray(a, float) - np.asarray(b, float)) ** 2)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DATA, help="folder of GRID s1 .mpg clips")
    parser.add_argument("--clips", type=int, default=24, help="clips to use, spread over the folder (default 24)")
    parser.add_argument("--held-out", type=int, default=4, help="of which held out of the eigenlips fit (default 4)")
    args = parser.parse_args()

    import mediapipe as mp

    paths = sorted(args.data.glob("*.mpg"))
    paths = paths[:: max(1, len(paths) // args.clips)][: args.clips]
    config = FeatureConfig()
    stages = ("decode", "mediapipe", "track_faces", "action_units", "mouth_transforms", "crop")
    times = dict.fromkeys((*stages, "setup"), 0.0)
    cpu = dict.fromkeys((*stages, "setup"), 0.0)
    n_frames = 0
    crops = []

    t0 = time.perf_counter()
    mesh = mp.solutions.face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=False)
    tracker = FaceTracker()
    setup = time.perf_counter() - t0
    clock = [time.perf_counter(), time.process_time()]

    def lap(stage: str) -> None:
        """Charge the time since the last lap to ``stage``."""
        now = [time.perf_counter(), time.process_time()]
        times[stage] += now[0] - clock[0]
        cpu[stage] += now[1] - clock[1]
        clock[:] = now

    for path in paths:
        lap("setup")
        video = read_video(path)
        n_frames += video.n_frames
        mesh.reset()
        lap("decode")
        for frame in video.frames:
            mesh.process(frame)
        lap("mediapipe")
        track = track_faces(video.frames, times=video.times, tracker=tracker, source=path.name)
        lap("track_faces")
        action_units(track, neutral_shape(track, config.neutral_frames))
        lap("action_units")
        mats = mouth_transforms(track, config)
        lap("mouth_transforms")
        crops.append(crop_mouths(video.frames, mats, config))
        lap("crop")
    mesh.close()
    tracker.close()

    print(
        f"{len(paths)} clips, {n_frames} frames of {video.frames.shape[2]}x{video.frames.shape[1]}; "
        f"making the two trackers took {setup:.2f} s (once per process)"
    )
    print(f"{'stage':<18}{'wall ms/frame':>14}{'cpu ms/frame':>14}{'frames/s (cpu)':>16}")
    for name in stages:
        print(
            f"{name:<18}{1000 * times[name] / n_frames:>14.2f}{1000 * cpu[name] / n_frames:>14.2f}"
            f"{n_frames / cpu[name]:>16.0f}"
        )
    print(
        f"track_faces / bare mediapipe: wall {times['track_faces'] / times['mediapipe']:.3f}, "
        f"cpu {cpu['track_faces'] / cpu['mediapipe']:.3f}"
    )
    ours = [k for k in stages if k != "mediapipe"]
    wall_total, cpu_total = sum(times[k] for k in ours), sum(cpu[k] for k in ours)
    print(
        f"decode + face + AUs + crops, one process: {1000 * wall_total / n_frames:.2f} ms/frame wall "
        f"({n_frames / wall_total:.0f} frames/s), {1000 * cpu_total / n_frames:.2f} ms/frame cpu "
        f"({n_frames / cpu_total:.0f} frames/s per free core)"
    )

    train = np.concatenate(crops[: -args.held_out])
    test = np.concatenate(crops[-args.held_out :])
    t = time.perf_counter()
    model = Eigenlips(n_components=config.n_lips_components).fit(train)
    fit_s = time.perf_counter() - t
    recon = model.inverse_transform(model.transform(test))
    mean_image = np.broadcast_to(model.mean_.reshape(model.crop_shape_), test.shape)
    print(
        f"eigenlips: fit on {len(train)} crops in {fit_s:.2f} s, explained variance "
        f"{model.explained_variance_ratio_.sum():.3f}; held-out {len(test)} crops: PSNR {psnr(recon, test):.2f} dB "
        f"with {model.n_components} components vs {psnr(mean_image, test):.2f} dB for the mean image"
    )


if __name__ == "__main__":
    main()
