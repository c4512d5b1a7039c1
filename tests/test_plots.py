"""Figures: each writes a readable PNG atomically, and refuses malformed input without leaving a file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from avlips.errors import InputShapeError
from avlips.evaluation import plots


def _png(path: Path) -> np.ndarray:
    img = imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    return img


def test_au_histograms_draw_every_speaker(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    path = tmp_path / "fig6.png"
    plots.au_histograms(path, {"s1": rng.normal(size=(500, 4)), "s30": rng.normal(1.0, 0.5, size=(75, 4))})
    img = _png(path)
    assert img[..., :3].std() > 0.05  # not a blank canvas
    assert not list(tmp_path.glob(".*.tmp"))


def test_au_histograms_refuse_bad_shapes(tmp_path: Path) -> None:
    with pytest.raises(InputShapeError, match="s1"):
        plots.au_histograms(tmp_path / "x.png", {"s1": np.zeros((10, 3))})
    with pytest.raises(InputShapeError):
        plots.au_histograms(tmp_path / "x.png", {})
    assert not list(tmp_path.iterdir())


def test_trajectories_figure(tmp_path: Path) -> None:
    T = 300
    t = np.arange(T) / 200.0
    traj = {
        "id": "video/bbaf2n",
        "au": np.stack([np.sin(t * k) for k in (1, 2, 3, 4)], axis=1).tolist(),
        "lips0": (100 * np.sin(3 * t)).tolist(),
        "converted_lips0": {
            "speech/ml": (90 * np.sin(3 * t)).tolist(),
            "speech+au/mcte": (95 * np.sin(3 * t)).tolist(),
        },
    }
    plots.trajectories(tmp_path / "fig7.png", traj, frame_rate=200.0)
    _png(tmp_path / "fig7.png")
    with pytest.raises(InputShapeError):
        plots.trajectories(tmp_path / "bad.png", {**traj, "lips0": [1.0, 2.0]}, frame_rate=200.0)
    assert not (tmp_path / "bad.png").exists()


def test_robustness_figure(tmp_path: Path) -> None:
    entries = []
    for mode in ("speech", "au", "speech+au"):
        for crit in ("ml", "ridge"):
            for noise in ("white", "babble"):
                for snr in (20.0, 10.0, 0.0):
                    entries.append(
                        {"mode": mode, "criterion": crit, "kind": "noise", "noise": noise, "snr_db": snr,
                         "mse": 1e6 / (1 + snr)}
                    )  # fmt: skip
            for share in (0.1, 0.6):
                entries.append({"mode": mode, "criterion": crit, "kind": "face_lost", "lost_share": share, "mse": 1e5})
    clean = [{"mode": m, "criterion": c, "mse": 5e4} for m in ("speech", "au", "speech+au") for c in ("ml", "ridge")]
    plots.robustness(tmp_path / "rob.png", entries, clean, criterion="ml")
    _png(tmp_path / "rob.png")
    with pytest.raises(InputShapeError):
        plots.robustness(tmp_path / "none.png", [], clean)
