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

    def validate(self, source: str = "feature settings") -> None:
        """Check every setting against :data:`BOUNDS` (and ``fmin < fmax``, ``n_mfcc <= n_mels``, enough crop
        pixels for the eigenlips); raise :class:`FeatureError` naming ``source`` and the setting.

        The bounds keep a crafted file from asking for absurd work (a sample rate of 10^12 Hz, a 1 h window, a NaN
        hop) before any audio is resampled or any buffer is sized from the settings.
        """
        for name, (lo, hi) in BOUNDS.items():
            value = getattr(self, name)
            # written so that NaN fails too
            if not (isinstance(value, int | float) and lo <= value <= hi):
                raise FeatureError(f"{source}: feature setting {name} = {value!r} is outside {lo} to {hi}")
        if not self.fmin < self.fmax:
            raise FeatureError(f"{source}: feature settings fmin = {self.fmin}, fmax = {self.fmax}: need fmin < fmax")
        if self.n_mfcc > self.n_mels:
            raise FeatureError(f"{source}: feature settings ask for {self.n_mfcc} MFCC from {self.n_mels} mel bands")
        pixels = self.mouth_height * self.mouth_width * 3
        if self.n_lips_components > pixels:
            raise FeatureError(
                f"{source}: feature settings ask for {self.n_lips_components} eigenlips from crops of {pixels} values"
            )

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "feature settings") -> FeatureConfig:
        """The settings of a file's metadata, checked (:meth:`validate`); :class:`FeatureError` naming ``source``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise FeatureError(f"{source}: unknown feature settings {sorted(unknown)}; written by another version?")
        defaults = cls()
        values: dict[str, Any] = {}
        for k, v in data.items():
            kind = type(getattr(defaults, k))
            if isinstance(v, bool) or not isinstance(v, int | float | str):
                raise FeatureError(f"{source}: invalid feature setting {k} = {v!r:.40}: not a number")
            try:
                number = float(v)
                values[k] = int(number) if kind is int else number
            except (TypeError, ValueError, OverflowError) as exc:
                raise FeatureError(f"{source}: invalid feature setting {k} = {v!r:.40}: {exc}") from exc
            if kind is int and values[k] != number:
                raise FeatureError(f"{source}: invalid feature setting {k} = {v!r:.40}: not a whole number")
        config = cls(**values)
        config.validate(source)
        return config


#: The largest render-crop scale (``features.mouth``: ``k`` times the crop, 320 x 192 at the default 80 x 48, what
#: a mouth in 4 K video holds). Here, where the sample library's loader reads it without OpenCV.
MAX_MOUTH_SCALE = 4
#: What extraction is asked for: ``"auto"`` or a render-crop scale 1 to :data:`MAX_MOUTH_SCALE` (1: no render crop).
MouthScale = int | str


def check_mouth_scale(requested: object) -> MouthScale:
    """``"auto"`` or an integer from 1 to :data:`MAX_MOUTH_SCALE`; :class:`InputShapeError` otherwise."""
    from avlips.errors import InputShapeError

    if requested == "auto":
        return "auto"
    if isinstance(requested, int) and not isinstance(requested, bool) and 1 <= requested <= MAX_MOUTH_SCALE:
        return int(requested)
    raise InputShapeError(f"mouth scale must be 'auto' or an integer from 1 to {MAX_MOUTH_SCALE}, got {requested!r}")


#: The accepted range of every setting (inclusive). Generous: ten times and a tenth of the paper's values and more.
BOUNDS: dict[str, tuple[float, float]] = {
    "sample_rate": (4000, 192000),
    "window_ms": (1.0, 200.0),
    "hop_ms": (0.5, 100.0),
    "n_mfcc": (1, 128),
    "n_mels": (1, 512),
    "fmin": (0.0, 96000.0),
    "fmax": (1.0, 96000.0),
    "mouth_height": (1, 1024),
    "mouth_width": (1, 1024),
    "n_lips_components": (1, 1024),
    "neutral_frames": (1, 10000),
    "max_gap": (0, 10000),
}
