"""Feature extraction: one module per stream (audio, face, action units, mouth crops, eigenlips)."""

from avlips.features.config import FeatureConfig

__all__ = ["FeatureConfig"]
