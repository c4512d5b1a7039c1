"""Feature settings, saved with every feature file and model so conversion extracts exactly what training did."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from avlips.errors import FeatureError


@dataclass(frozen=True)
class FeatureConfig:
    """Every setting that changes the features.

    Parameters
    ----------
    sample_rate
        Audio is resampled to this rate (Hz), mono, before MFCC analysis.
    window_ms, hop_ms
        MFCC analysis window and shift; the paper uses 20 ms and 5 ms, so 200 frames per second.
    n_mfcc, n_mels, fmin, fmax
        Number of cepstra (the paper: 13, c0 included), mel bands and their frequency range.
    mouth_height, mouth_width
        Size in pixels of the aligned colour mouth crop.
    n_lips_components
        Eigenlips (PCA) coefficients kept, the paper's 20.
    neutral_frames
        Leading frames of a recording whose mean shape is the neutral shape (the paper's shape units).
    max_gap
        Longest run of frames without a tracked face that is interpolated; longer runs stay marked invalid.
    """

    sample_rate: int = 16000
    window_ms: float = 20.0
    hop_ms: float = 5.0
    n_mfcc: int = 13
    n_mels: int = 40
    fmin: float = 0.0
    fmax: float = 8000.0
    mouth_height: int = 48
    mouth_width: int = 80
    n_lips_components: int = 20
    neutral_frames: int = 5
    max_gap: int = 3

    @property
    def frame_rate(self) -> float:
        """Feature frames per second of every stream after alignment (the MFCC rate)."""
        return 1000.0 / self.hop_ms

    @property
    def hop_length(self) -> int:
        return int(round(self.sample_rate * self.hop_ms / 1000.0))

    @property
    def win_length(self) -> int:
        return int(round(self.sample_rate * self.window_ms / 1000.0))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "feature settings") -> FeatureConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise FeatureError(f"{source}: unknown feature settings {sorted(unknown)}; written by another version?")
        try:
            return cls(**{k: type(getattr(cls(), k))(v) for k, v in data.items()})
        except (TypeError, ValueError) as exc:
            raise FeatureError(f"{source}: invalid feature settings: {exc}") from exc
