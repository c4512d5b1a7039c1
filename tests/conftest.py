"""Shared fixtures: where the real GRID recordings are (``AVLIPS_DATA``), skipping with the reason when absent."""

from __future__ import annotations

import os
from pathlib import Path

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
