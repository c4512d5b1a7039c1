"""Shared fixtures: where the real GRID recordings are (``AVLIPS_DATA``), skipping with the reason when absent."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    """``AVLIPS_DATA`` or, by default, ``../shared/data`` from the project root."""
    return Path(os.environ.get("AVLIPS_DATA", PROJECT_ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def grid_dir() -> Path:
    """The GRID subset folder (``s1/``, ``others/``); skips the test when it is not there."""
    grid = data_root() / "grid"
    if not (grid / "s1" / "video").is_dir():
        pytest.skip(f"real GRID recordings not found at {grid} (set AVLIPS_DATA to the folder holding grid/)")
    return grid


@pytest.fixture(scope="session")
def s1_videos(grid_dir: Path) -> list[Path]:
    """The s1 utterance videos, sorted by name."""
    return sorted((grid_dir / "s1" / "video").glob("*.mpg"))


@pytest.fixture(scope="session")
def grid_shape_features(s1_videos: list[Path]) -> list[Any]:
    """Features of the first five s1 clips, extracted here (with the lip shape)."""
    from avlips.corpus import extract_recording
    from avlips.features.config import FeatureConfig

    return [extract_recording(v, config=FeatureConfig()) for v in s1_videos[:5]]


@pytest.fixture(scope="session")
def grid_shape_model(grid_shape_features: list[Any]) -> Any:
    """A small default model (neural and GMM, with a 6-component lip-shape target) on the first four clips."""
    from avlips.model.neural import NeuralSettings
    from avlips.training import TrainSettings, train_model

    quick = NeuralSettings(hidden=(32, 32), epochs=6, max_frames=4000, context=20, stride=10)
    settings = TrainSettings(mixtures=6, max_iter=15, neural=quick, shape_components=6)
    return train_model(grid_shape_features[:4], settings, quiet=True)
