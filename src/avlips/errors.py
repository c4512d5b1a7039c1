"""The exceptions a user of avlips sees.

Every message names the file (where there is one) and says what to do. The command line turns these into one line
on stderr and a non-zero exit status; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager


class AvlipsError(Exception):
    """Base class of every error avlips raises on bad input or bad use."""


class OptionsError(AvlipsError):
    """Options that do not go together (``--crf`` with a data output, ``--rig`` without ``--format gltf``): a usage
    error, exit status 2 on the command line as argparse's own (a bad value of one option)."""


class MediaError(AvlipsError):
    """A media file cannot be read or written: corrupt, empty, unsupported, or missing a needed track."""


class FaceNotFoundError(AvlipsError):
    """No face (or too few frames with a face) where one is needed."""


class FeatureError(AvlipsError):
    """Features are missing, inconsistent (another feature configuration) or malformed."""


class ModelFormatError(AvlipsError):
    """A model file is truncated, corrupted, from elsewhere, or does not fit the data it is used with."""


@contextmanager
def naming_model(path: str | os.PathLike[str] | None) -> Iterator[None]:
    """Within: a :class:`ModelFormatError` that does not name the model file gets ``path`` in front (found at
    conversion, e.g. a crafted model's impossible output, where the file's name is not known)."""
    try:
        yield
    except ModelFormatError as exc:
        if path is None or str(exc).startswith(os.fspath(path)):
            raise
        raise ModelFormatError(f"{os.fspath(path)}: {exc}") from None


class TrainingError(AvlipsError):
    """Training cannot proceed on the data given (too few frames, degenerate streams, non-finite values)."""


class InputShapeError(AvlipsError, ValueError):
    """Arrays of the wrong shape, or holding NaN or inf, were passed to the API."""
