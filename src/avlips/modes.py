"""Conversion modes: which input streams drive the lips, the one table and the one check.

The paper converts from speech, from the lip action units of a face video, or from both; one joint model serves all
three, the modes differing only in which input streams the posteriors condition on. Every module that needs to know
which streams a mode reads (conversion, MCTE, streaming, the evaluation and its baselines, animation, the CLI) asks
this one.

Frames without AUs (the face lost, or outside the video) use speech alone in every mode and every converter: the
one fallback rule of the project.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal, cast

from avlips.errors import AvlipsError, InputShapeError, ModelFormatError

Mode = Literal["speech", "au", "speech+au"]

#: mode -> the input streams it reads, in layout order.
MODE_STREAMS: dict[str, tuple[str, ...]] = {"speech": ("mfcc",), "au": ("au",), "speech+au": ("mfcc", "au")}

#: The modes in the order reports and help texts list them.
MODES: tuple[str, ...] = tuple(MODE_STREAMS)

#: The stream the modes fall back on where AUs are missing.
FALLBACK_STREAM = "mfcc"

__all__ = [
    "FALLBACK_STREAM",
    "MODES",
    "MODE_STREAMS",
    "Mode",
    "check_mode",
    "check_model_mode",
    "mode_of_streams",
    "mode_streams",
    "resolve_mode",
    "uses_au",
]


def check_mode(mode: str) -> Mode:
    """``mode`` if it is one of :data:`MODES`; :class:`InputShapeError` otherwise."""
    if mode not in MODE_STREAMS:
        raise InputShapeError(f"unknown mode {mode!r}; use one of {', '.join(MODES)}")
    return cast(Mode, mode)


def mode_streams(mode: str) -> tuple[str, ...]:
    """The input streams ``mode`` reads (``"speech+au"`` -> ``("mfcc", "au")``)."""
    return MODE_STREAMS[check_mode(mode)]


def uses_au(mode: str) -> bool:
    """Whether ``mode`` reads the lip AUs (so needs a face video)."""
    return "au" in mode_streams(mode)


def mode_of_streams(streams: Iterable[str]) -> Mode | None:
    """The mode that reads exactly the input streams among ``streams`` (other names are ignored), or None."""
    present = set(streams)
    for mode, needed in MODE_STREAMS.items():
        if set(needed) == present & {"mfcc", "au"}:
            return cast(Mode, mode)
    return None


def resolve_mode(mode: str | None, *, has_video: bool) -> Mode:
    """The conversion mode of a command: ``mode`` checked against the inputs, or the default.

    The default is ``"speech+au"`` with a face video (the paper's A/V input), ``"speech"`` without one.
    """
    if mode is None:
        return "speech+au" if has_video else "speech"
    try:
        checked = check_mode(mode)
    except InputShapeError as exc:
        raise AvlipsError(str(exc)) from None
    if uses_au(checked) and not has_video:
        raise AvlipsError(f"mode {mode!r} needs the lip AUs of a face video: give --video, or use --mode speech")
    return checked


def check_model_mode(stream_names: Iterable[str], mode: str, *, target: str = "lips") -> None:
    """Raise :class:`ModelFormatError` when a model with streams ``stream_names`` cannot convert in ``mode``."""
    names = tuple(stream_names)
    if target not in names:
        raise ModelFormatError(f"the model has no {target} stream; was it written by avlips?")
    missing = [n for n in mode_streams(mode) if n not in names]
    if missing:
        raise ModelFormatError(
            f"the model was trained without the {', '.join(missing)} stream, so it cannot convert in mode {mode!r}"
        )
