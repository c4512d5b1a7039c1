"""From a model's converted lip shape to what avatars apply: landmarks, ARKit weights, AUs, visemes, Rhubarb cues.

The one path from a lip-shape trajectory (PCA coefficients at the feature rate, from whichever converter made it,
offline or streaming) to the outputs of ``animate --format`` and ``live`` (:data:`AVATAR_FORMATS`):

1. resample the coefficients to the output frames (the lips' own linear resampling,
   :func:`avlips.streams.resample_trajectory`);
2. reconstruct the landmarks on the speaker's neutral (:meth:`avlips.model.shape.ShapeTarget.shapes`);
3. measure the ARKit weights with the speaker's calibration (:class:`avlips.blendshapes.BlendshapeCalibration`) and
   the four lip AUs (:func:`avlips.blendshapes.shape_action_units`: predicted in every mode);
4. the visemes of :mod:`avlips.visemes` from the weights; the writers of :mod:`avlips.avatar_export`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TextIO

import numpy as np

from avlips.errors import ModelFormatError
from avlips.formats import AVATAR_FORMATS, RHUBARB_FORMATS
from avlips.model.shape import ShapeTarget


@dataclass
class AvatarTrack:
    """The avatar outputs of each output frame.

    Attributes
    ----------
    times : (n,)
        Frame times in seconds.
    shapes : (n, 67, 3)
        Lip-shape landmarks (:mod:`avlips.features.lip_shape`) on the speaker's neutral.
    arkit : (n, 27)
        ARKit weights in [0, 1] (:data:`avlips.blendshapes.ARKIT_MOUTH_NAMES`).
    aus : (n, 4)
        The lip AUs measured on the predicted shape (:data:`avlips.features.action_units.AU_NAMES`).
    pauses : (n,) bool or None
        The frames in a pause of the speech (:mod:`avlips.pauses`), where Rhubarb's cues are X; None where the
        audio or the model's pause level is not known (X is then read off the lips).
    """

    times: np.ndarray
    shapes: np.ndarray
    arkit: np.ndarray
    aus: np.ndarray
    pauses: np.ndarray | None = None


def shape_target(model: Any) -> ShapeTarget:
    """The model's lip-shape target with its calibration, or :class:`ModelFormatError` saying how to get one."""
    target = getattr(model, "shape", None)
    if target is None or target.calibration is None:
        raise ModelFormatError(
            "the model has no lip-shape target, so no ARKit weights or visemes: extract the features again with "
            "`avlips extract` (older feature files lack the lip shape) and train a new model"
        )
    return target


def avatar_track(
    target: ShapeTarget, coefs: np.ndarray, rate: float, times: np.ndarray, *, mfcc: np.ndarray | None = None
) -> AvatarTrack:
    """Steps 1-3 of the module docstring: coefficients ``(T, k)`` at ``rate`` frames/s to the frames at ``times``;
    with the recording's ``mfcc`` ``(Ta, n_mfcc)`` (the same clock and rate), its pauses for Rhubarb's X."""
    from avlips.blendshapes import shape_action_units
    from avlips.streams import resample_trajectory

    assert target.calibration is not None and target.basis.neutral_ is not None
    t = np.asarray(times, dtype=np.float64)
    at = resample_trajectory(np.asarray(coefs, dtype=np.float64), rate, t)
    shapes = target.shapes(at)
    return AvatarTrack(
        t,
        shapes,
        target.calibration.weights(shapes),
        shape_action_units(shapes, target.basis.neutral_),
        speech_pauses(target, mfcc, rate, t),
    )


def format_track(
    target: ShapeTarget,
    coefs: np.ndarray,
    rate: float,
    times: np.ndarray,
    fmt: str,
    *,
    duration: float,
    mfcc: np.ndarray | None = None,
) -> AvatarTrack:
    """The track ``fmt`` is written from: :func:`avatar_track` at the output frames ``times``, but for the Rhubarb
    formats at :data:`avlips.visemes.CUE_RATE` over ``[0, duration)`` seconds, so that the cues do not depend on
    the output's frame rate."""
    from avlips.streams import frame_times
    from avlips.visemes import CUE_RATE

    if fmt in RHUBARB_FORMATS:
        times = frame_times(max(int(np.ceil(duration * CUE_RATE - 1e-6)), 1), CUE_RATE)
    return avatar_track(target, coefs, rate, times, mfcc=mfcc)


def speech_pauses(target: ShapeTarget, mfcc: np.ndarray | None, rate: float, times: np.ndarray) -> np.ndarray | None:
    """``(n,)`` bool: which of ``times`` lie in a pause of the speech whose MFCCs ``(Ta, n_mfcc)`` are at ``rate``
    (:mod:`avlips.pauses`: the recording's own pause level, else the model's); None without MFCCs or a model pause
    level (a model from before it)."""
    from avlips.pauses import pause_frames, pauses_at, recording_pause_level

    if mfcc is None or target.pause_level is None:
        return None
    c0 = np.asarray(mfcc, dtype=np.float64)[:, 0]
    level = recording_pause_level(c0, target.pause_level)
    return pauses_at(pause_frames(c0, level, rate), rate, np.asarray(times, dtype=np.float64))


def write_avatar(
    output: str | os.PathLike[str] | TextIO,
    fmt: str,
    track: AvatarTrack,
    *,
    fps: float,
    sound_file: str = "",
    duration: float | None = None,
    file_format: str | None = None,
    extended_shapes: str | None = None,
    meta: Mapping[str, Any] | None = None,
) -> None:
    """Write one of the text formats of :data:`AVATAR_FORMATS` (a path, written atomically, or a text stream); a
    glTF head is animated by :func:`avlips.gltf.apply_blendshape_animation` (``animate --format gltf --rig HEAD``).

    ``file_format`` (``"csv"`` or ``"json"``) for the weight formats written to a stream; a path's extension says it
    otherwise. ``extended_shapes``: Rhubarb's extended shapes (``GHX`` by default).
    """
    from avlips import avatar_export, visemes

    extended = visemes.DEFAULT_EXTENDED if extended_shapes is None else extended_shapes
    if fmt == "arkit":
        avatar_export.write_weights(
            output, track.arkit, track.times, fps, format=avatar_export.ARKIT_FORMAT, file_format=file_format,
            meta=meta,
        )  # fmt: skip
    elif fmt == "visemes":
        avatar_export.write_weights(
            output, visemes.oculus_visemes(track.arkit, pauses=track.pauses), track.times, fps,
            format=avatar_export.OCULUS_FORMAT,
            file_format=file_format, meta=meta,
        )  # fmt: skip
    elif fmt in RHUBARB_FORMATS:
        cues = visemes.rhubarb_cues(
            track.arkit, track.times, duration=duration, extended_shapes=extended, pauses=track.pauses
        )
        if fmt == "rhubarb-json":
            avatar_export.write_rhubarb_json(output, cues, sound_file=sound_file, duration=duration)
        else:
            avatar_export.write_rhubarb_tsv(output, cues, duration=duration, extended_shapes=extended)
    else:
        raise ValueError(f"unknown avatar format {fmt!r}; use one of {AVATAR_FORMATS}")


def export_avatar(
    output: str | os.PathLike[str],
    fmt: str,
    track: AvatarTrack,
    *,
    fps: float,
    sound_file: str = "",
    duration: float | None = None,
    extended_shapes: str | None = None,
    meta: Mapping[str, Any] | None = None,
    rig: str | os.PathLike[str] | None = None,
    notes: list[str] | None = None,
) -> None:
    """Write ``track`` as ``fmt`` (:data:`AVATAR_FORMATS`) to ``output``, a path or ``-`` (standard output), as
    ``animate`` and ``live`` do: the text formats by :func:`write_avatar` (CSV or JSON by the extension, JSON on
    standard output); ``gltf`` as ``rig``'s head with its ARKit-named morph targets animated (the names it lacks said
    in ``notes``)."""
    import sys
    from pathlib import Path

    from avlips.formats import STDOUT

    if fmt == "gltf":
        from avlips.blendshapes import ARKIT_MOUTH_NAMES
        from avlips.gltf import apply_blendshape_animation

        if rig is None:
            raise ValueError("--format gltf needs the rig to animate")
        report = apply_blendshape_animation(rig, track.arkit, track.times, ARKIT_MOUTH_NAMES, output)
        if notes is not None and report.missing:
            notes.append(
                f"{rig}: {len(report.missing)} of the {len(ARKIT_MOUTH_NAMES)} ARKit names have no morph target "
                f"there ({', '.join(report.missing[:6])}{', ...' if len(report.missing) > 6 else ''}); their curves "
                "were left out"
            )
        if notes is not None and report.replaced:
            notes.append(f"{rig}: its animation 'avlips' (from an earlier run) was replaced by this one")
        return
    to_stdout = str(output) == STDOUT
    write_avatar(
        sys.stdout if to_stdout else output, fmt, track, fps=fps, sound_file=sound_file, duration=duration,
        file_format="json" if to_stdout or Path(str(output)).suffix.lower() == ".json" else "csv",
        extended_shapes=extended_shapes, meta=meta,
    )  # fmt: skip
    if to_stdout:
        sys.stdout.flush()


def frame_fields(target: ShapeTarget, coefs: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame avatar outputs of streamed lip-shape rows ``(k, n_shape)`` (no resampling: the frames' own times).

    Returns ``{"arkit": (k, 27), "visemes": (k, 15), "au_predicted": (k, 4)}``: ARKit weights, Oculus's viseme
    weights (frame by frame; Rhubarb's cues need the minimum duration, so they are an offline format) and the lip
    AUs measured on the shape. ``live`` and ``serve`` send them beside the PCA coefficients.
    """
    from avlips.blendshapes import shape_action_units
    from avlips.visemes import oculus_visemes

    assert target.calibration is not None and target.basis.neutral_ is not None
    shapes = target.shapes(np.asarray(coefs, dtype=np.float64))  # no rows give (0, ...) arrays all through
    weights = target.calibration.weights(shapes)
    return {
        "arkit": weights,
        "visemes": oculus_visemes(weights),
        "au_predicted": shape_action_units(shapes, target.basis.neutral_),
    }
