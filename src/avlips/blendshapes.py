"""ARKit-named jaw and mouth blendshape weights in [0, 1], measured on the lip shape.

A 3-D rig (Blender shape keys, Unity blend shapes, glTF morph targets, Unreal's Live Link curves) that follows Apple's
ARKit face anchor has one morph target per name of :data:`ARKIT_MOUTH_NAMES` (the 27 jaw and mouth names of ARKit's
52, spelt as Apple spells them). avlips measures each as one geometric quantity of the lip shape
(:mod:`avlips.features.lip_shape`: ``(T, 67, 3)`` pose-normalised landmarks in ``E`` units, the outer eye-corner
distance; ``x`` toward the subject's left (image right), ``y`` down, ``z`` away from the camera), taken as its change
from the speaker's neutral shape, signed so that the named movement is positive. A :class:`BlendshapeCalibration`
fitted on the speaker's own training shapes maps each change to a weight: 0 at the neutral, 1 at a high percentile
(98th by default) of the speaker's own changes, clipped to [0, 1].

"Left" and "Right" are the subject's own (ARKit's convention: ``mouthSmileLeft`` raises the corner on the face's
left, which is the image's right), so a left measure reads the landmarks of larger ``x``.

Names, landmarks (MediaPipe Face Mesh indices; ``Δ`` is the change from the neutral shape, ``y`` down so ``-Δy``
is upward) and measures:

==================== ================================= ===================================================
name                 landmarks                         measure (positive = the named movement)
==================== ================================= ===================================================
jawOpen              17, 18, 200 (lower midline)       ``Δy`` of their mean: the jaw drops
jawLeft / jawRight   17, 18, 200                       ``+Δx`` / ``-Δx`` of their mean: the jaw slides
jawForward           17, 18, 200                       ``-(Δz - Δy)`` of their mean: the jaw comes toward
                                                       the camera beyond the way back an opening jaw takes
                                                       (:data:`JAW_ARC_SLOPE`)
mouthClose           17, 18, 200; 13, 14               jaw drop minus the inner-lip gap's growth: lips kept
                                                       together while the jaw opens (the weight in jawOpen's
                                                       scale, at most jawOpen: ARKit rigs' corrective)
mouthFunnel          61, 291; 13, 14                   ``min(narrowing, opening)``: the corners come in
                                                       (``-Δ`` corner distance) while the lips part
mouthPucker          61, 291; 13, 14                   narrowing minus the opening's growth (at least 0):
                                                       the corners come in with the lips closed
mouthLeft / Right    61, 291                           ``+Δx`` / ``-Δx`` of the corners' midpoint
mouthSmileLeft/Right 291 / 61; 13, 14                  the corner rises against the inner-lip centre
                                                       (``-Δ(y_corner - y_centre)``, as AU4 measures it)
mouthFrownLeft/Right 291 / 61; 13, 14                  the corner falls against the inner-lip centre
mouthDimpleLeft/Rght 291 / 61; 0, 13, 14, 17          ``+Δz`` of the corner against the lips' centres: it
                                                       goes back into the cheek
mouthStretchL/R      291 / 61; 0, 17                   the corner moves outward from the lips' midline
                                                       (``±Δ(x_corner - x_mid)``)
mouthRollLower       17, 14                            the lower red lip thins (``-Δ(y17 - y14)``): rolled in
mouthRollUpper       0, 13                             the upper red lip thins (``-Δ(y13 - y0)``)
mouthShrugLower      17; 18, 200                       the lower lip is pushed up, away from the chin
                                                       (``Δ(y_chin - y17)``, chin = mean of 18, 200)
mouthShrugUpper      0; 2                              the upper lip is pushed forward from under the nose
                                                       (``-Δ(z0 - z2)``)
mouthPressLeft/Right 269, 311, 402, 405 / 39, 81,      both red lips thin on that side (their outer minus
                     178, 181                          inner heights): the lips pressed together
mouthLowerDownL/R    402 / 178; 18, 200                the lower lip's side drops against the chin
mouthUpperUpL/R      311 / 81; 2                       the upper lip's side rises toward the subnasale
==================== ================================= ===================================================

The jaw is read on the lower lip, the skin below it and the top of the chin (17, 18, 200): on GRID s1 their mean
follows the inner-lip gap (the jaw lowerer AU) with a per-clip correlation of 0.88 on average, MediaPipe's lower
chin points (175, 152) only 0.72 (the mesh's chin moves sluggishly).

**Minimum full scale.** The weight is ``clip(change / full, 0, 1)`` with ``full`` the speaker's percentile or
:data:`MIN_FULL_SCALE` of that name, whichever is larger. A name the speaker never moves in (``jawLeft`` on GRID)
then stays near 0 instead of the tracker's jitter (about 0.005 ``E`` per coordinate on GRID) being amplified into
full-scale noise. The minima are in ``E`` (0.01 E is about 1 mm on an adult face).
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from avlips.errors import InputShapeError, ModelFormatError
from avlips.features.action_units import (
    AU_NAMES,
    AU_RANGES,
    FULL_CHANGE,
    LOWER_LIP_INNER,
    MOUTH_CORNER_LEFT,
    MOUTH_CORNER_RIGHT,
    SUBNASALE,
    UPPER_LIP_INNER,
    UPPER_LIP_OUTER,
)
from avlips.features.lip_shape import MAX_COORDINATE, N_SHAPE_POINTS, column

#: Apple's ARKit jaw and mouth blendshape names, in the column order of every weights array.
ARKIT_MOUTH_NAMES: tuple[str, ...] = (
    "jawOpen",
    "jawLeft",
    "jawRight",
    "jawForward",
    "mouthClose",
    "mouthFunnel",
    "mouthPucker",
    "mouthLeft",
    "mouthRight",
    "mouthSmileLeft",
    "mouthSmileRight",
    "mouthFrownLeft",
    "mouthFrownRight",
    "mouthDimpleLeft",
    "mouthDimpleRight",
    "mouthStretchLeft",
    "mouthStretchRight",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthShrugLower",
    "mouthShrugUpper",
    "mouthPressLeft",
    "mouthPressRight",
    "mouthLowerDownLeft",
    "mouthLowerDownRight",
    "mouthUpperUpLeft",
    "mouthUpperUpRight",
)
N_NAMES = len(ARKIT_MOUTH_NAMES)
_JAW_OPEN, _MOUTH_CLOSE = ARKIT_MOUTH_NAMES.index("jawOpen"), ARKIT_MOUTH_NAMES.index("mouthClose")

#: The smallest change (``E``) that may mean a full weight, per name; see the module docstring. Roughly four times
#: the tracker's jitter of the measure on GRID's resting frames, and below what speech reaches where speech moves it.
MIN_FULL_SCALE: dict[str, float] = {
    "jawOpen": 0.04,
    "jawLeft": 0.03,
    "jawRight": 0.03,
    "jawForward": 0.04,
    "mouthClose": 0.03,
    "mouthFunnel": 0.02,
    "mouthPucker": 0.03,
    "mouthLeft": 0.03,
    "mouthRight": 0.03,
    "mouthSmileLeft": 0.02,
    "mouthSmileRight": 0.02,
    "mouthFrownLeft": 0.02,
    "mouthFrownRight": 0.02,
    "mouthDimpleLeft": 0.03,
    "mouthDimpleRight": 0.03,
    "mouthStretchLeft": 0.02,
    "mouthStretchRight": 0.02,
    "mouthRollLower": 0.015,
    "mouthRollUpper": 0.015,
    "mouthShrugLower": 0.02,
    "mouthShrugUpper": 0.03,
    "mouthPressLeft": 0.015,
    "mouthPressRight": 0.015,
    "mouthLowerDownLeft": 0.02,
    "mouthLowerDownRight": 0.02,
    "mouthUpperUpLeft": 0.015,
    "mouthUpperUpRight": 0.015,
}
DEFAULT_PERCENTILE = 98.0

# Columns of the lip-shape array (MediaPipe index -> column).
_JAW = [column(k) for k in (17, 18, 200)]
_CHIN = [column(k) for k in (18, 200)]
_CORNER_R = column(MOUTH_CORNER_RIGHT)
_CORNER_L = column(MOUTH_CORNER_LEFT)
_UPPER_IN = column(UPPER_LIP_INNER)
_LOWER_IN = column(LOWER_LIP_INNER)
_UPPER_OUT = column(UPPER_LIP_OUTER)
_LOWER_OUT = column(17)
_SUBNASALE = column(SUBNASALE)
_LIP_CENTRES = [column(k) for k in (UPPER_LIP_OUTER, UPPER_LIP_INNER, LOWER_LIP_INNER, 17)]
#: How far (``E``) the lower midline goes back (``+z``) per ``E`` the jaw drops, on its opening arc: jawForward is
#: the forward movement beyond it. Measured on GRID s1 (least squares over 4,476 frames of 60 clips: 1.06).
JAW_ARC_SLOPE = 1.0
# Half-way between the centre and each corner: (upper outer, upper inner, lower inner, lower outer).
_SIDE_L = [column(k) for k in (269, 311, 402, 405)]
_SIDE_R = [column(k) for k in (39, 81, 178, 181)]


def _check_shapes(shapes: np.ndarray, what: str = "lip shapes") -> np.ndarray:
    x = np.asarray(shapes, dtype=np.float64)
    if x.ndim < 2 or x.shape[-2:] != (N_SHAPE_POINTS, 3):
        raise InputShapeError(f"{what} must be (..., {N_SHAPE_POINTS}, 3), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise InputShapeError(f"{what} hold NaN or inf; give frames without a face the neutral shape")
    return x


def _quantities(x: np.ndarray) -> dict[str, np.ndarray]:
    """The per-shape quantities the measures are changes of (``(...,)`` each, ``E`` units)."""
    X, Y, Z = x[..., 0], x[..., 1], x[..., 2]
    centre_y = 0.5 * (Y[..., _UPPER_IN] + Y[..., _LOWER_IN])
    mid_x = 0.5 * (X[..., _UPPER_OUT] + X[..., _LOWER_OUT])
    mid_z = Z[..., _LIP_CENTRES].mean(axis=-1)
    chin_y = Y[..., _CHIN].mean(axis=-1)

    def thickness(side: list[int]) -> np.ndarray:
        up_out, up_in, low_in, low_out = side
        thick: np.ndarray = (Y[..., up_in] - Y[..., up_out]) + (Y[..., low_out] - Y[..., low_in])
        return thick

    return {
        "jaw_x": X[..., _JAW].mean(axis=-1),
        "jaw_y": Y[..., _JAW].mean(axis=-1),
        "jaw_z": Z[..., _JAW].mean(axis=-1),
        "gap": Y[..., _LOWER_IN] - Y[..., _UPPER_IN],
        "width": np.linalg.norm(x[..., _CORNER_L, :2] - x[..., _CORNER_R, :2], axis=-1),
        "corners_x": 0.5 * (X[..., _CORNER_L] + X[..., _CORNER_R]),
        "corner_l": Y[..., _CORNER_L] - centre_y,
        "corner_r": Y[..., _CORNER_R] - centre_y,
        "corner_lz": Z[..., _CORNER_L] - mid_z,
        "corner_rz": Z[..., _CORNER_R] - mid_z,
        "reach_l": X[..., _CORNER_L] - mid_x,
        "reach_r": mid_x - X[..., _CORNER_R],
        "lower_red": Y[..., _LOWER_OUT] - Y[..., _LOWER_IN],
        "upper_red": Y[..., _UPPER_IN] - Y[..., _UPPER_OUT],
        "lower_to_chin": chin_y - Y[..., _LOWER_OUT],
        "upper_z": Z[..., _UPPER_OUT] - Z[..., _SUBNASALE],
        "thick_l": thickness(_SIDE_L),
        "thick_r": thickness(_SIDE_R),
        "lower_l": Y[..., _SIDE_L[2]] - chin_y,
        "lower_r": Y[..., _SIDE_R[2]] - chin_y,
        "upper_l": Y[..., _SUBNASALE] - Y[..., _SIDE_L[1]],
        "upper_r": Y[..., _SUBNASALE] - Y[..., _SIDE_R[1]],
    }


@functools.lru_cache(maxsize=16)
def _cached_neutral(data: bytes) -> dict[str, np.ndarray]:
    q = _quantities(np.frombuffer(data, dtype=np.float64).reshape(N_SHAPE_POINTS, 3))
    for value in q.values():
        value.setflags(write=False)  # (shared by every call)
    return q


def _neutral_quantities(neutral: np.ndarray) -> dict[str, np.ndarray]:
    """:func:`_quantities` of a speaker's neutral shape, computed once per neutral: a live session measures a few
    frames at a time, and the neutral's half of the work was done again for each chunk."""
    return _cached_neutral(np.ascontiguousarray(neutral, dtype=np.float64).tobytes())


def measures(shapes: np.ndarray, neutral: np.ndarray) -> np.ndarray:
    """Each name's measure (the module docstring's table): its change from the neutral shape, in ``E``.

    Parameters
    ----------
    shapes : (T, 67, 3)
        Lip shapes (:func:`avlips.features.lip_shape.lip_shapes`, or a model's prediction), finite.
    neutral : (67, 3)
        The speaker's neutral lip shape.

    Returns
    -------
    (T, 27) float64
        Columns in :data:`ARKIT_MOUTH_NAMES` order; 0 at the neutral, positive for the named movement (negative
        values are the opposite movement, which the weights clip to 0).
    """
    x = _check_shapes(shapes)
    n = _check_shapes(neutral, "the neutral lip shape")
    if n.shape != (N_SHAPE_POINTS, 3):
        raise InputShapeError(f"the neutral lip shape must be ({N_SHAPE_POINTS}, 3), got {n.shape}")
    q, q0 = _quantities(x), _neutral_quantities(n)
    d = {k: q[k] - q0[k] for k in q}
    narrowing = -d["width"]
    opening = d["gap"]
    columns = {
        "jawOpen": d["jaw_y"],
        "jawLeft": d["jaw_x"],
        "jawRight": -d["jaw_x"],
        "jawForward": -(d["jaw_z"] - JAW_ARC_SLOPE * d["jaw_y"]),
        "mouthClose": d["jaw_y"] - d["gap"],
        "mouthFunnel": np.minimum(narrowing, opening),
        "mouthPucker": narrowing - np.maximum(opening, 0.0),
        "mouthLeft": d["corners_x"],
        "mouthRight": -d["corners_x"],
        "mouthSmileLeft": -d["corner_l"],
        "mouthSmileRight": -d["corner_r"],
        "mouthFrownLeft": d["corner_l"],
        "mouthFrownRight": d["corner_r"],
        "mouthDimpleLeft": d["corner_lz"],
        "mouthDimpleRight": d["corner_rz"],
        "mouthStretchLeft": d["reach_l"],
        "mouthStretchRight": d["reach_r"],
        "mouthRollLower": -d["lower_red"],
        "mouthRollUpper": -d["upper_red"],
        "mouthShrugLower": d["lower_to_chin"],
        "mouthShrugUpper": -d["upper_z"],
        "mouthPressLeft": -d["thick_l"],
        "mouthPressRight": -d["thick_r"],
        "mouthLowerDownLeft": d["lower_l"],
        "mouthLowerDownRight": d["lower_r"],
        "mouthUpperUpLeft": d["upper_l"],
        "mouthUpperUpRight": d["upper_r"],
    }
    return np.stack([columns[name] for name in ARKIT_MOUTH_NAMES], axis=-1)


@functools.lru_cache(maxsize=16)
def _neutral_lip_measures(data: bytes, used: tuple[int, ...]) -> np.ndarray:
    """The AU measures of a neutral shape (:func:`shape_action_units`'s reference), once per neutral."""
    from avlips.features.action_units import lip_measures

    n = np.frombuffer(data, dtype=np.float64).reshape(N_SHAPE_POINTS, 3)
    mesh = np.zeros((1, MOUTH_CORNER_LEFT + 1, 3))
    for k in used:
        mesh[0, k] = n[column(k)]
    out: np.ndarray = lip_measures(mesh)[0]
    out.setflags(write=False)  # (shared by every call)
    return out


def shape_action_units(shapes: np.ndarray, neutral: np.ndarray) -> np.ndarray:
    """The four lip AUs of :mod:`avlips.features.action_units` measured on lip shapes, ``(T, 4)``.

    The same measures, full changes and ranges as :func:`avlips.features.action_units.action_units` (every landmark
    they read is in the lip shape), so a model's predicted shape gives AUs in every mode.
    """
    from avlips.features.action_units import lip_measures

    x = _check_shapes(shapes)
    n = _check_shapes(neutral, "the neutral lip shape")
    if n.shape != (N_SHAPE_POINTS, 3):
        raise InputShapeError(f"the neutral lip shape must be ({N_SHAPE_POINTS}, 3), got {n.shape}")
    used = (SUBNASALE, UPPER_LIP_OUTER, UPPER_LIP_INNER, LOWER_LIP_INNER, MOUTH_CORNER_RIGHT, MOUTH_CORNER_LEFT)
    flat = x.reshape(-1, N_SHAPE_POINTS, 3)

    def on_face_mesh(points: np.ndarray) -> np.ndarray:
        # lip_measures reads Face Mesh indices; place the few landmarks it reads (the rest stay 0, unread)
        mesh = np.zeros((len(points), MOUTH_CORNER_LEFT + 1, 3))
        for k in used:
            mesh[:, k] = points[:, column(k)]
        return mesh

    low = np.array([r[0] for r in AU_RANGES])
    high = np.array([r[1] for r in AU_RANGES])
    m0 = _neutral_lip_measures(np.ascontiguousarray(n, dtype=np.float64).tobytes(), used)
    out = np.empty((len(flat), len(AU_NAMES)))
    for lo in range(0, len(flat), 4096):  # bounded temporary memory for long recordings
        out[lo : lo + 4096] = (lip_measures(on_face_mesh(flat[lo : lo + 4096])) - m0) / FULL_CHANGE
    result: np.ndarray = np.clip(out, low, high).reshape(x.shape[:-2] + (len(AU_NAMES),))
    return result


#: The largest full scale a calibration may hold: a measure of two eye-corner distances is a whole face, not a mouth
#: motion (a model file whose calibration is scaled by 1e12 would otherwise freeze every weight at 0).
MAX_FULL_SCALE = 2.0
#: ... and the smallest: a full scale of a ten-thousandth of the eye-corner distance saturates every weight at 1.
SMALLEST_FULL_SCALE = 1e-4


@dataclass(frozen=True)
class BlendshapeCalibration:
    """A speaker's mapping of lip shapes to ARKit weights: the neutral shape and the change that means 1 per name.

    Attributes
    ----------
    neutral : (67, 3)
        The speaker's neutral lip shape; every measure is 0 there.
    full : (27,)
        Per name (:data:`ARKIT_MOUTH_NAMES` order), the change of its measure (``E``) that gives weight 1: the
        ``percentile`` of the speaker's training changes, at least :data:`MIN_FULL_SCALE`.
    percentile
        The percentile it was fitted with.
    spread : (27,)
        The speaker's own percentile before the minimum was applied (a record of the speaker's range; a name whose
        ``spread`` is below its minimum is one the speaker hardly moves in).
    """

    neutral: np.ndarray
    full: np.ndarray
    percentile: float = DEFAULT_PERCENTILE
    spread: np.ndarray | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """The weights' columns: :data:`ARKIT_MOUTH_NAMES`."""
        return ARKIT_MOUTH_NAMES

    @classmethod
    def fit(
        cls,
        shapes: np.ndarray | Iterable[np.ndarray],
        neutral: np.ndarray,
        *,
        percentile: float = DEFAULT_PERCENTILE,
        min_full: Mapping[str, float] | None = None,
    ) -> BlendshapeCalibration:
        """Fit on a speaker's training shapes (frames with a face only).

        Parameters
        ----------
        shapes : (N, 67, 3) or a sequence of (T_i, 67, 3)
            The speaker's lip shapes, on the same neutral as the model predicts them (a recording's shapes minus its
            own neutral plus ``neutral``).
        neutral : (67, 3)
            The speaker's neutral lip shape.
        percentile
            The percentile of each measure's changes that means 1 (50 < p <= 100).
        min_full
            Minimum full scale per name, replacing entries of :data:`MIN_FULL_SCALE`.
        """
        if not 50.0 < float(percentile) <= 100.0:
            raise InputShapeError(f"the calibration percentile must be in (50, 100], got {percentile}")
        parts = [shapes] if isinstance(shapes, np.ndarray) else list(shapes)
        if not parts:
            raise InputShapeError("no lip shapes to calibrate the blendshapes on")
        m = np.concatenate([measures(p, neutral).reshape(-1, N_NAMES) for p in parts])
        if len(m) == 0:
            raise InputShapeError("no lip shapes to calibrate the blendshapes on")
        minima = dict(MIN_FULL_SCALE)
        for name, value in (min_full or {}).items():
            if name not in minima or not SMALLEST_FULL_SCALE <= value <= MAX_FULL_SCALE:
                raise InputShapeError(
                    f"min_full: {name!r} must be one of ARKIT_MOUTH_NAMES with a value in [{SMALLEST_FULL_SCALE:g}, "
                    f"{MAX_FULL_SCALE:g}]"
                )
            minima[name] = float(value)
        spread = np.percentile(m, percentile, axis=0)
        full = np.maximum(spread, np.array([minima[name] for name in ARKIT_MOUTH_NAMES]))
        return cls(np.array(neutral, dtype=np.float64), full, float(percentile), spread)

    def weights(self, shapes: np.ndarray) -> np.ndarray:
        """ARKit weights ``(T, 27)`` in [0, 1] (columns :data:`ARKIT_MOUTH_NAMES`) of lip shapes ``(T, 67, 3)``.

        ``mouthClose`` follows ARKit's rigs, which author it on top of ``jawOpen`` (the lips brought together while
        the jaw is open): its measure is taken in ``jawOpen``'s full scale and never exceeds ``jawOpen``, so that a
        rig given both closes the lips exactly and never pushes them through each other.
        """
        m = measures(shapes, self.neutral)
        w: np.ndarray = np.clip(m / self.full, 0.0, 1.0)
        w[..., _MOUTH_CLOSE] = np.clip(m[..., _MOUTH_CLOSE] / self.full[_JAW_OPEN], 0.0, w[..., _JAW_OPEN])
        return w

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The calibration as plain arrays for a model file (``neutral``, ``full``, ``spread``, ``percentile``,
        ``names``)."""
        spread = self.full if self.spread is None else self.spread
        return {
            "neutral": np.asarray(self.neutral, dtype=np.float64),
            "full": np.asarray(self.full, dtype=np.float64),
            "spread": np.asarray(spread, dtype=np.float64),
            "percentile": np.array(self.percentile, dtype=np.float64),
            "names": np.array(ARKIT_MOUTH_NAMES),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], source: str) -> BlendshapeCalibration:
        """Rebuild from :meth:`to_arrays`, checking every array; :class:`ModelFormatError` naming ``source``."""
        missing = [k for k in ("neutral", "full", "spread", "percentile", "names") if k not in arrays]
        if missing:
            raise ModelFormatError(f"{source}: the blendshape calibration lacks {', '.join(missing)}")
        names = np.asarray(arrays["names"])
        if names.dtype.kind != "U" or tuple(names.tolist()) != ARKIT_MOUTH_NAMES:
            raise ModelFormatError(f"{source}: the blendshape calibration's names are not ARKit's {N_NAMES} mouth "
                                   "names in avlips's order")  # fmt: skip
        checked = {}
        for key, shape in (("neutral", (N_SHAPE_POINTS, 3)), ("full", (N_NAMES,)), ("spread", (N_NAMES,)),
                           ("percentile", ())):  # fmt: skip
            a = np.asarray(arrays[key])
            if a.shape != shape or a.dtype.kind != "f" or not np.all(np.isfinite(a)):
                raise ModelFormatError(f"{source}: the blendshape calibration's {key} must be finite floats of "
                                       f"shape {shape}, got {a.dtype} {a.shape}")  # fmt: skip
            checked[key] = a.astype(np.float64)
        full = checked["full"]
        if np.any(full < SMALLEST_FULL_SCALE) or np.any(full > MAX_FULL_SCALE):
            raise ModelFormatError(
                f"{source}: the blendshape calibration's full scales must be within [{SMALLEST_FULL_SCALE:g}, "
                f"{MAX_FULL_SCALE:g}] (eye-corner distances; a speaker's are 0.01-0.1), got {full.min():.3g} to "
                f"{full.max():.3g}"
            )
        if float(np.max(np.abs(checked["neutral"]))) > MAX_COORDINATE:
            raise ModelFormatError(f"{source}: the blendshape calibration's neutral lies beyond any face's")
        percentile = float(checked["percentile"])
        if not 50.0 < percentile <= 100.0:
            raise ModelFormatError(
                f"{source}: the blendshape calibration's percentile {percentile} is not in (50, 100]"
            )
        return cls(checked["neutral"], checked["full"], percentile, checked["spread"])
