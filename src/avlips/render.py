"""Rendering: a lips PCA trajectory back into photo-realistic mouth images, composited into a target face.

This is the last box of the paper's Fig. 2 ("the converted PCA trajectories are used in rendering photo-realistic
lips movement for an avatar"). The steps, per output video frame:

1. The trajectory (at the feature rate, 200 fps) is resampled to the frame's time (:func:`resample_trajectory`) and
   turned into a mouth image in the canonical crop frame by the eigenlips basis (``Eigenlips.inverse_transform``,
   the inverse of the PCA projection: mean + coefficients @ components).
2. The image is colour matched to the target (:class:`ColourMatch`: per-channel mean and standard deviation in Lab,
   measured in a ring of skin around the mouth, smoothed over time so the correction does not flicker).
3. It is warped into the frame by the inverse of the alignment transform that maps frame pixels to crop pixels
   (``features.mouth.mouth_transforms``), with transforms smoothed over time (:func:`smooth_transforms`) so landmark
   jitter does not make the mouth swim, and blended in with a feathered elliptical mask (:func:`feathered_mask`), so
   there is no visible box. Pixels where the mask is zero are left exactly as they were.

Two renderers make the mouth image of step 1 (``RenderSettings.renderer``): ``"pca"`` reconstructs it from the
trajectory by the eigenlips basis, as above; ``"samples"`` shows real training mouth crops of the model's sample
library (:mod:`avlips.samples`), chosen along the trajectory by :func:`avlips.selection.select_samples` (target and
concatenation costs, Viterbi) and joined by short cross-fades where the sequence jumps (:func:`sample_plan`), so
teeth and lip edges keep their real texture. Steps 2 and 3 are the same for both. A library of HD render crops
(``k`` times the 80x48 crop, :mod:`avlips.features.mouth`) is pasted at its own size, the frame-to-crop transform
scaled by ``k`` (:func:`avlips.features.mouth.scale_transforms`), or at the smaller scale a smaller face allows
(:func:`render_scale`: the samples reduced by area first); masks, colour ring and sharpening are made at the size of
the pasted image.

Targets (:class:`RenderTarget`) are either the speaker's own video (its frames and per-frame transforms) or a still
portrait animated as an avatar (:func:`avatar_target`: one transform, the head held still). Frames are produced
lazily (:func:`render_frames`), so long videos are never held in memory, and go to ``media.write_video``.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal, Protocol

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d

from avlips.errors import FaceNotFoundError, InputShapeError
from avlips.features.mouth import choose_mouth_scale, native_scale, scale_transforms
from avlips.formats import RENDERERS
from avlips.progress import progress
from avlips.selection import SelectionSettings, StreamingSelector
from avlips.streams import frame_times, resample_trajectory

if TYPE_CHECKING:
    from avlips.samples import SampleLibrary

ColourMode = Literal["lab", "none"]
#: The samples renderer's unsharp-mask amount: chosen on 4 GRID s1 training clips left out of the library (0.6:
#: re-extracted mouth sharpness 0.96-0.97 of the original's against 0.91-0.92 without, SSIM unchanged).
SAMPLES_SHARPEN = 0.6
Interpolation = Literal["linear", "cubic", "lanczos"]
#: OpenCV's interpolation flag of each name.
_INTERPOLATION = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC, "lanczos": cv2.INTER_LANCZOS4}
RendererName = Literal["pca", "samples"]


class InverseTransformer(Protocol):
    """What rendering needs of ``features.eigenlips.Eigenlips``."""

    def inverse_transform(self, coefs: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class RenderSettings:
    """How mouths are blended into the target.

    Parameters
    ----------
    mask_inner, mask_outer
        The blend mask is an ellipse inscribed in the mouth crop; at normalised elliptical radius ``r`` (1 at the
        crop's edge) it is 1 for ``r <= mask_inner``, 0 for ``r >= mask_outer``, with a smooth (C1) ramp between.
    colour
        ``"lab"``: match the mouth's per-channel mean and standard deviation in Lab to the target's, in a ring of
        skin around the mouth; ``"none"``: paste the reconstructed colours as they are.
    ring_inner, ring_outer
        The ring (normalised elliptical radii) where colour statistics are measured: skin inside the crop, around
        the lips, where mouth and target should agree.
    max_gain
        The colour gain (ratio of standard deviations) is clipped to ``[1 / max_gain, max_gain]``.
    colour_smoothing_s
        Time constant in seconds of the exponential smoothing of the colour correction (0: none).
    transform_sigma_s
        Standard deviation in seconds of the Gaussian smoothing of the transforms over time (0: none).
    renderer
        ``"pca"``: the mouth is the eigenlips reconstruction of the trajectory; ``"samples"``: real mouth crops of
        the model's sample library, selected along the trajectory (:func:`sample_plan`).
    crossfade_frames
        With ``"samples"``: frames over which a jump between two recordings' samples is cross-faded (0: a cut).
    selection
        With ``"samples"``: the selection's costs and lattice (:class:`avlips.selection.SelectionSettings`).
    interpolation
        How the mouth image is resampled into the frame: ``"linear"``, ``"cubic"`` or ``"lanczos"``; None: the
        renderer's own, ``"cubic"`` for ``"samples"`` (on GRID s1 its re-extracted mouth is 2-3 % sharper than
        with linear, which blurs a real crop a second time) and ``"linear"`` for ``"pca"``.
    sharpen
        With ``"samples"``: the amount of an unsharp mask (Gaussian, 1 pixel) on the selected crop, which restores
        what the two resamplings of a sample (cut from its frame into the library, warped into the target) take
        from its edges; None: :data:`SAMPLES_SHARPEN`.
    """

    mask_inner: float = 0.55
    mask_outer: float = 0.97
    colour: ColourMode = "lab"
    ring_inner: float = 0.75
    ring_outer: float = 0.97
    max_gain: float = 1.5
    colour_smoothing_s: float = 0.25
    transform_sigma_s: float = 0.04
    renderer: RendererName = "pca"
    crossfade_frames: int = 1
    selection: SelectionSettings = field(default_factory=SelectionSettings)
    interpolation: Interpolation | None = None
    sharpen: float | None = None

    def __post_init__(self) -> None:
        if self.sharpen is not None and not (np.isfinite(self.sharpen) and 0.0 <= self.sharpen <= 2.0):
            raise InputShapeError(f"sharpen must be from 0 to 2, got {self.sharpen!r}")
        if self.interpolation is not None and self.interpolation not in _INTERPOLATION:
            names = ", ".join(_INTERPOLATION)
            raise InputShapeError(f"unknown interpolation {self.interpolation!r}; use one of {names}")
        if self.renderer not in RENDERERS:
            raise InputShapeError(f"unknown renderer {self.renderer!r}; use one of {', '.join(RENDERERS)}")
        if not (isinstance(self.crossfade_frames, int) and 0 <= self.crossfade_frames <= 25):
            raise InputShapeError(f"crossfade_frames must be an integer from 0 to 25, got {self.crossfade_frames!r}")
        if not 0.0 <= self.mask_inner < self.mask_outer <= 1.0:
            raise InputShapeError(f"need 0 <= mask_inner < mask_outer <= 1, got {self.mask_inner}, {self.mask_outer}")
        if not 0.0 <= self.ring_inner < self.ring_outer <= 1.0:
            raise InputShapeError(f"need 0 <= ring_inner < ring_outer <= 1, got {self.ring_inner}, {self.ring_outer}")
        if self.colour not in ("lab", "none"):
            raise InputShapeError(f"colour must be 'lab' or 'none', got {self.colour!r}")
        if self.max_gain < 1.0 or self.colour_smoothing_s < 0.0 or self.transform_sigma_s < 0.0:
            raise InputShapeError("max_gain must be >= 1 and the smoothing times >= 0")


def _elliptical_radius(height: int, width: int) -> np.ndarray:
    """Normalised elliptical radius at each pixel centre: 1 on the ellipse inscribed in the ``height x width`` box."""
    y = (np.arange(height) + 0.5 - height / 2.0) / (height / 2.0)
    x = (np.arange(width) + 0.5 - width / 2.0) / (width / 2.0)
    return np.sqrt(y[:, None] ** 2 + x[None, :] ** 2)


def feathered_mask(height: int, width: int, *, inner: float = 0.55, outer: float = 0.97) -> np.ndarray:
    """A feathered elliptical blend mask over a mouth crop, float32 ``(height, width)`` in [0, 1].

    1 inside normalised radius ``inner``, 0 beyond ``outer``, a smoothstep between, so the pasted mouth has no edge.
    With ``outer < 1`` the crop's border pixels are 0, so the warped mask is exactly 0 outside the mouth's place.
    """
    if height < 2 or width < 2:
        raise InputShapeError(f"mask size must be at least 2x2, got {height}x{width}")
    if not 0.0 <= inner < outer <= 1.0:
        raise InputShapeError(f"need 0 <= inner < outer <= 1, got {inner}, {outer}")
    r = _elliptical_radius(height, width)
    u = np.clip((outer - r) / (outer - inner), 0.0, 1.0)
    return (u * u * (3.0 - 2.0 * u)).astype(np.float32)


def ring_mask(height: int, width: int, *, inner: float = 0.75, outer: float = 0.97) -> np.ndarray:
    """Boolean ``(height, width)`` ring between normalised elliptical radii ``inner`` and ``outer``."""
    r = _elliptical_radius(height, width)
    ring = (r >= inner) & (r < outer)
    if not ring.any():
        raise InputShapeError(f"the colour ring ({inner}, {outer}) holds no pixel of a {height}x{width} crop")
    return ring


def invert_affine(transform: np.ndarray) -> np.ndarray:
    """Inverse of a ``(2, 3)`` affine map (cv2.warpAffine convention), or of each of a ``(T, 2, 3)`` stack."""
    m = np.asarray(transform, dtype=np.float64)
    if m.shape[-2:] != (2, 3):
        raise InputShapeError(f"affine transforms must be (..., 2, 3), got {m.shape}")
    a = m[..., :2]
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    if np.any(np.abs(det) < 1e-12):
        raise InputShapeError("a transform is singular (zero scale)")
    inv_a = np.empty_like(a)
    inv_a[..., 0, 0] = a[..., 1, 1] / det
    inv_a[..., 0, 1] = -a[..., 0, 1] / det
    inv_a[..., 1, 0] = -a[..., 1, 0] / det
    inv_a[..., 1, 1] = a[..., 0, 0] / det
    inv_t = -np.einsum("...ij,...j->...i", inv_a, m[..., 2])
    return np.concatenate([inv_a, inv_t[..., None]], axis=-1)


def smooth_transforms(transforms: np.ndarray, *, sigma_frames: float, valid: np.ndarray | None = None) -> np.ndarray:
    """Smooth frame-to-crop transforms over time, filling frames without a face from their neighbours.

    The crop-to-frame maps (where the mouth sits in frame pixels) are smoothed element-wise with a Gaussian of
    ``sigma_frames`` (a mean of similarity matrices is again a similarity), then inverted back. Frames where
    ``valid`` is False get transforms interpolated linearly from the valid ones (held at the ends).

    Parameters
    ----------
    transforms
        ``(T, 2, 3)`` frame-to-crop matrices; entries of invalid frames may be anything, NaN included.
    sigma_frames
        Standard deviation of the Gaussian in frames; 0 leaves the (filled) transforms as they are.
    valid
        ``(T,)`` bool, frames whose transform is trustworthy; all by default.

    Returns
    -------
    ``(T, 2, 3)`` smoothed frame-to-crop matrices.

    Raises
    ------
    FaceNotFoundError
        When no frame is valid.
    """
    m = np.asarray(transforms, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] != (2, 3):
        raise InputShapeError(f"transforms must be (T, 2, 3), got {m.shape}")
    T = m.shape[0]
    ok = np.ones(T, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if ok.shape != (T,):
        raise InputShapeError(f"valid must be ({T},), got {ok.shape}")
    ok = ok & np.all(np.isfinite(m.reshape(T, 6)), axis=1)
    if not ok.any():
        raise FaceNotFoundError("no frame has a face to place the mouth in")
    inv = np.zeros_like(m)
    inv[ok] = invert_affine(m[ok])
    flat = inv.reshape(T, 6)
    t = np.arange(T, dtype=np.float64)
    if not ok.all():
        for d in range(6):
            flat[:, d] = np.interp(t, t[ok], flat[ok, d])
    if sigma_frames > 0 and T > 1:
        flat = gaussian_filter1d(flat, sigma_frames, axis=0, mode="nearest")
    return invert_affine(flat.reshape(T, 2, 3))


def mouth_images(eigenlips: InverseTransformer, coefs: np.ndarray, *, chunk: int = 64) -> Iterator[np.ndarray]:
    """Mouth images ``float32 (h, w, 3)`` in [0, 255] of each row of ``coefs`` (``Eigenlips.inverse_transform``).

    Reconstructed ``chunk`` frames at a time, so a long trajectory never becomes one huge image array.
    """
    coefs = np.asarray(coefs, dtype=np.float64)
    if coefs.ndim != 2:
        raise InputShapeError(f"PCA coefficients must be (T, K), got {coefs.shape}")
    for start in range(0, coefs.shape[0], chunk):
        images = np.asarray(eigenlips.inverse_transform(coefs[start : start + chunk]), dtype=np.float32)
        if images.ndim != 4 or images.shape[-1] != 3:
            raise InputShapeError(f"inverse_transform must give (T, h, w, 3) images, got {images.shape}")
        yield from np.clip(images, 0.0, 255.0)


#: One output frame's mouth as a blend of library samples: ``(sample indices, weights summing to 1)``.
Blend = tuple[np.ndarray, np.ndarray]


#: Grid frames of look-ahead of the samples renderer's selection (10 s at 25 fps): far beyond where Viterbi's paths
#: merge, so a long input is selected in bounded memory with the whole utterance's result.
PLAN_LOOKAHEAD = 250
#: Grid frames resampled and selected at a time.
PLAN_BLOCK = 250


def sample_plan(
    library: SampleLibrary,
    trajectory: np.ndarray,
    rate: float,
    times: np.ndarray,
    *,
    start: float = 0.0,
    selection: SelectionSettings | None = None,
    crossfade: int = 1,
    lookahead: int = PLAN_LOOKAHEAD,
) -> list[Blend]:
    """:func:`iter_sample_plan` as a list."""
    return list(
        iter_sample_plan(
            library, trajectory, rate, times, start=start, selection=selection, crossfade=crossfade, lookahead=lookahead
        )
    )


def iter_sample_plan(
    library: SampleLibrary,
    trajectory: np.ndarray,
    rate: float,
    times: np.ndarray,
    *,
    start: float = 0.0,
    selection: SelectionSettings | None = None,
    crossfade: int = 1,
    lookahead: int = PLAN_LOOKAHEAD,
) -> Iterator[Blend]:
    """Which library samples make the mouth of each output frame, and with what weights, frame by frame.

    The trajectory is resampled to a grid at the library's frame rate from the first output time, so that
    "the next frame of a recording" means what it meant when the library was recorded, and the samples are
    selected along it (:class:`avlips.selection.StreamingSelector` with ``lookahead`` grid frames, a block at a
    time: bounded memory, and :func:`avlips.selection.select_samples`'s result whenever the input is shorter than
    the look-ahead; a ``selection.gain`` scales about the trajectory's mean). Where the sequence jumps (frame ``k``
    is not the next frame of frame ``k - 1``'s sample) the ``crossfade`` frames around the jump blend both runs,
    each continued by its own neighbouring frames in its recording: with 1, frame ``k`` is half the old run's next
    frame and half the new sample; with 2, frame ``k - 1`` is 3/4 the old run and 1/4 the frame before the new
    sample, frame ``k`` 1/4 the old run's next frame and 3/4 the new sample. An output frame between two grid frames
    (another output rate) blends them linearly; at the library's rate, starting on the grid, each output frame is
    one grid frame.

    Parameters
    ----------
    library
        The samples, in the basis of ``trajectory``.
    trajectory
        ``(T, K)`` PCA coefficients at ``rate`` frames per second, frame t at ``start + t / rate`` seconds.
    times
        ``(N,)`` output frame times (seconds), non-decreasing.
    selection
        The selection's costs.
    crossfade
        Frames of each cross-fade (0: cuts).
    lookahead
        Grid frames of the selection's look-ahead.

    Yields
    ------
    One ``(indices, weights)`` per output frame.
    """
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1 or times.size == 0 or np.any(np.diff(times) < 0):
        raise InputShapeError(f"output times must be a non-empty non-decreasing (N,) array, got {times.shape}")
    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim != 2 or traj.shape[0] == 0:
        raise InputShapeError(f"a trajectory must be a non-empty (T, K) array, got {traj.shape}")
    settings = selection or SelectionSettings()
    fps = float(library.fps)
    t0 = float(times[0])
    u = (times - t0) * fps
    last = int(np.floor(u[-1] + 1e-6))
    n_grid = last + (2 if u[-1] - last >= 1e-3 else 1)  # one more grid frame only for a last frame between two
    center = traj.mean(axis=0) if settings.gain != 1.0 else None
    selector = StreamingSelector(library, settings, lookahead=lookahead, center=center, batch=max(lookahead, 1))
    succ = library.neighbour(np.arange(len(library)), 1)
    half, after = crossfade // 2, crossfade - crossfade // 2 - 1  # a jump at k fades frames k - half .. k + after
    path: dict[int, int] = {}  # the decided grid frames still needed

    def decided() -> Iterator[int]:
        for lo in range(0, n_grid, PLAN_BLOCK):
            grid = t0 + np.arange(lo, min(lo + PLAN_BLOCK, n_grid)) / fps
            yield from selector.push(resample_trajectory(traj, rate, grid, start=start)).tolist()
        yield from selector.flush().tolist()

    def jump(k: int) -> bool:
        return k >= 1 and int(succ[path[k - 1]]) != path[k]

    def grid_plan(g: int) -> dict[int, float]:
        mix = {path[g]: 1.0}
        for k in range(max(g - after, 1), g + half + 1):
            if k not in path or not jump(k):
                continue
            d = g - k
            if d < 0:  # still in the old run (if no other jump comes first): the frame |d| before the new sample
                if any(jump(j) for j in range(g + 1, k)):
                    continue
                old, new = path[g], int(library.neighbour(np.array([path[k]]), d)[0])
            else:  # in the new run: the old run's continuation
                if any(jump(j) for j in range(k + 1, g + 1)):
                    continue
                old, new = int(library.neighbour(np.array([path[k - 1]]), d + 1)[0]), path[g]
            if old >= 0 and new >= 0:  # else that neighbour is not in the library: a cut
                mix = _mix({old: 1.0}, {new: 1.0}, (d + half + 0.5) / crossfade)
        return mix

    def grid_plans() -> Iterator[tuple[int, dict[int, float]]]:
        n, g = 0, 0
        for sample in decided():
            path[n] = sample
            n += 1
            while g + half < n:  # frame g's blend needs the path up to g + half
                yield g, grid_plan(g)
                g += 1
                path.pop(g - after - 2, None)
        while g < n:
            yield g, grid_plan(g)
            g += 1

    plans = grid_plans()
    have: dict[int, dict[int, float]] = {}

    def plan_of(g: int) -> dict[int, float]:
        while g not in have:
            k, mix = next(plans)
            have[k] = mix
        return have[g]

    for position in u:
        g0 = int(np.floor(position + 1e-6))
        f = float(position - g0)
        mix = plan_of(g0) if f < 1e-3 else _mix(plan_of(g0), plan_of(g0 + 1), f)
        for done in [k for k in have if k < g0]:
            del have[done]
        yield np.fromiter(mix.keys(), dtype=np.int64), np.fromiter(mix.values(), dtype=np.float64)


def render_scale(library_scale: int, transforms: np.ndarray, valid: np.ndarray | None = None) -> int:
    """The scale a library of ``library_scale`` crops is rendered at into a target with these frame-to-crop
    transforms: what ``mouth_scale="auto"`` would cut from the target (its face's resolution), at most the
    library's, so a small face gets the samples reduced by area rather than aliased by the warp. 1 for a library of
    80x48 crops (as before render crops)."""
    if library_scale <= 1:
        return 1
    return max(1, min(int(library_scale), choose_mouth_scale(native_scale(transforms, valid), "auto")))


def _unsharp(image: np.ndarray, amount: float, sigma: float = 1.0) -> np.ndarray:
    """``image + amount (image - blur(image))``: restores the edges two resamplings soften, clipped to [0, 255]."""
    blur = cv2.GaussianBlur(image, (0, 0), sigma)
    return np.clip(image + np.float32(amount) * (image - blur), 0.0, 255.0)


def _mix(a: dict[int, float], b: dict[int, float], w: float) -> dict[int, float]:
    """``(1 - w) a + w b`` of two sample blends."""
    out = {i: (1.0 - w) * v for i, v in a.items()}
    for i, v in b.items():
        out[i] = out.get(i, 0.0) + w * v
    return out


def sample_mouths(
    library: SampleLibrary,
    plan: Iterable[Blend],
    *,
    source: str = "sample library",
    shape: tuple[int, int] | None = None,
) -> Iterator[np.ndarray]:
    """Mouth images ``float32 (h, w, 3)`` in [0, 255] of each output frame's blend of samples, decoded lazily.

    A decoded sample is kept while the frames around it use it (runs and cross-fades reuse them). ``shape``
    ``(h, w)``: each sample resized to it by area first (a library of HD crops rendered into a smaller face);
    None: the library's ``crop_shape``.
    """
    size = tuple(library.crop_shape) if shape is None else (int(shape[0]), int(shape[1]))
    cache: dict[int, np.ndarray] = {}
    for indices, weights in plan:
        image = np.zeros((*size, 3), dtype=np.float32)
        for i, w in zip(indices.tolist(), weights.tolist(), strict=True):
            if i not in cache:
                sample = library.decode(i, source=source)
                if sample.shape[:2] != size:
                    sample = cv2.resize(sample, (size[1], size[0]), interpolation=cv2.INTER_AREA)
                cache[i] = sample.astype(np.float32)
            image += np.float32(w) * cache[i]
        keep = set(indices.tolist())
        for i in [j for j in cache if j not in keep and abs(j - max(keep)) > 2]:
            del cache[i]
        yield np.clip(image, 0.0, 255.0)


def _to_lab(rgb255: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb255, dtype=np.float32) * np.float32(1 / 255), cv2.COLOR_RGB2Lab)


def _from_lab(lab: np.ndarray) -> np.ndarray:
    rgb = cv2.cvtColor(np.ascontiguousarray(lab, dtype=np.float32), cv2.COLOR_Lab2RGB)
    return np.clip(rgb * np.float32(255.0), 0.0, 255.0)


def _ring_stats(lab: np.ndarray, ring: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pixels = lab[ring]
    return pixels.mean(axis=0), pixels.std(axis=0)


class ColourMatch:
    """Colour correction of reconstructed mouths to the target, steady over time.

    Per Lab channel, the gain ``g = std_target / std_mouth`` (clipped to ``[1/max_gain, max_gain]``) and offset
    ``o = mean_target - g * mean_mouth`` are measured on the ``ring`` pixels of the mouth and of the target's crop
    at the same place, then smoothed exponentially over frames with weight ``alpha`` for the newest (1: none).

    Parameters
    ----------
    ring
        ``(h, w)`` bool, the pixels where both images show the skin around the lips.
    alpha
        Weight of the newest frame's correction in the running average, in (0, 1].
    max_gain
        Bound on the gain, >= 1.
    """

    def __init__(self, ring: np.ndarray, *, alpha: float = 1.0, max_gain: float = 1.5) -> None:
        if not 0.0 < alpha <= 1.0:
            raise InputShapeError(f"alpha must be in (0, 1], got {alpha}")
        self.ring = np.asarray(ring, dtype=bool)
        self.alpha = float(alpha)
        self.max_gain = float(max_gain)
        self.gain: np.ndarray | None = None
        self.offset: np.ndarray | None = None

    def target_stats(self, target_crop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lab mean and standard deviation of the target crop's ring pixels (reusable while the target is still)."""
        return _ring_stats(_to_lab(target_crop), self.ring)

    def update(
        self,
        mouth: np.ndarray,
        target_crop: np.ndarray | None = None,
        *,
        target: tuple[np.ndarray, np.ndarray] | None = None,
        mouth_lab: np.ndarray | None = None,
    ) -> None:
        """Fold this frame's correction into the running one.

        ``mouth`` is float RGB in [0, 255] (or give its Lab image as ``mouth_lab``); the target is its crop (RGB) or
        its ring statistics ``target`` from :meth:`target_stats`.
        """
        src_mean, src_std = _ring_stats(_to_lab(mouth) if mouth_lab is None else mouth_lab, self.ring)
        if target is None:
            if target_crop is None:
                raise InputShapeError("ColourMatch.update needs the target crop or its statistics")
            target = self.target_stats(target_crop)
        dst_mean, dst_std = target
        gain = np.clip(dst_std / np.maximum(src_std, 1e-3), 1.0 / self.max_gain, self.max_gain)
        offset = dst_mean - gain * src_mean
        if self.gain is None or self.offset is None:
            self.gain, self.offset = gain, offset
        else:
            self.gain = self.gain + self.alpha * (gain - self.gain)
            self.offset = self.offset + self.alpha * (offset - self.offset)

    def apply(self, mouth: np.ndarray, *, mouth_lab: np.ndarray | None = None) -> np.ndarray:
        """The corrected ``mouth`` (float32 RGB in [0, 255]); unchanged before the first :meth:`update`."""
        if self.gain is None or self.offset is None:
            return np.asarray(mouth, dtype=np.float32)
        lab = _to_lab(mouth) if mouth_lab is None else mouth_lab
        return _from_lab(lab * self.gain.astype(np.float32) + self.offset.astype(np.float32))


def _bounding_box(inverse: np.ndarray, h: int, w: int, height: int, width: int) -> tuple[int, int, int, int] | None:
    """Frame-pixel box ``(x0, y0, x1, y1)`` holding the crop rectangle mapped by ``inverse``, clipped; None if empty."""
    corners = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], dtype=np.float64)
    pts = corners @ inverse.T
    x0 = max(int(np.floor(pts[:, 0].min())) - 1, 0)
    y0 = max(int(np.floor(pts[:, 1].min())) - 1, 0)
    x1 = min(int(np.ceil(pts[:, 0].max())) + 2, width)
    y1 = min(int(np.ceil(pts[:, 1].max())) + 2, height)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def paste_mouth(
    frame: np.ndarray,
    mouth: np.ndarray,
    transform: np.ndarray,
    mask: np.ndarray,
    *,
    colour: ColourMatch | None = None,
    target_stats: tuple[np.ndarray, np.ndarray] | None = None,
    interpolation: Interpolation = "linear",
) -> np.ndarray:
    """Composite one mouth image into one frame at the place given by the frame-to-crop ``transform``.

    Parameters
    ----------
    frame
        ``uint8 (H, W, 3)`` RGB target frame (not modified).
    mouth
        ``(h, w, 3)`` RGB mouth image in [0, 255], in the canonical crop frame.
    transform
        ``(2, 3)`` matrix mapping frame pixels to crop pixels; the mouth is warped by its inverse.
    mask
        ``(h, w)`` blend weights in [0, 1] over the crop (:func:`feathered_mask`).
    colour
        If given, updated with this frame's statistics and applied to the mouth first.
    target_stats
        The target's ring statistics (:meth:`ColourMatch.target_stats`), when known (a still target); else measured.
    interpolation
        How the mouth is resampled into the frame (the mask always linearly: it is smooth).

    Returns
    -------
    A new ``uint8 (H, W, 3)`` frame; pixels where the warped mask is 0 equal ``frame``'s exactly.
    """
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise InputShapeError(f"frames must be uint8 (H, W, 3), got {frame.dtype} {frame.shape}")
    h, w = mask.shape
    if mouth.shape != (h, w, 3):
        raise InputShapeError(f"mouth image {mouth.shape} does not match the mask {mask.shape}")
    m = np.asarray(transform, dtype=np.float64)
    if colour is not None:
        if target_stats is None:
            target_stats = colour.target_stats(
                cv2.warpAffine(frame, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            )
        lab = _to_lab(mouth)
        colour.update(mouth, target=target_stats, mouth_lab=lab)
        mouth = colour.apply(mouth, mouth_lab=lab)
    H, W = frame.shape[:2]
    box = _bounding_box(invert_affine(m), h, w, H, W)
    out = frame.copy()
    if box is None:
        return out
    x0, y0, x1, y1 = box
    # The same map, expressed for the sub-image at (x0, y0): dst pixel (x, y) samples crop pixel m @ (x + x0, y + y0).
    sub = m.copy()
    sub[:, 2] = m[:, 2] + m[:, :2] @ np.array([x0, y0], dtype=np.float64)
    size = (x1 - x0, y1 - y0)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    warped = cv2.warpAffine(
        np.ascontiguousarray(mouth, np.float32),
        sub,
        size,
        flags=_INTERPOLATION[interpolation] | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    alpha = cv2.warpAffine(
        np.ascontiguousarray(mask, np.float32), sub, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0
    )
    roi = out[y0:y1, x0:x1].astype(np.float32)
    blended = roi + alpha[:, :, None] * (warped - roi)
    out[y0:y1, x0:x1] = np.clip(np.rint(blended), 0, 255).astype(np.uint8)
    return out


def side_by_side(left: np.ndarray, right: np.ndarray, labels: tuple[str, str] | None = None) -> np.ndarray:
    """``left | right`` as one frame, for reviewing a rendering against the original, each panel labelled."""
    if left.shape != right.shape:
        raise InputShapeError(f"side-by-side frames differ in shape: {left.shape} and {right.shape}")
    out = np.concatenate([left, right], axis=1)
    if labels:
        width = left.shape[1]
        scale = max(left.shape[0] / 576.0, 0.35)
        thick = max(int(round(2 * scale)), 1)
        text_mask = np.zeros(out.shape[:2], dtype=np.uint8)
        for i, text in enumerate(labels):
            org = (i * width + max(int(8 * scale), 4), max(int(24 * scale), 12))
            cv2.putText(text_mask, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, 255, thick, cv2.LINE_AA)
        # white text on a dark outline, readable on any background; the outline is the text's own mask grown (a
        # second, thicker putText does not cover it: OpenCV 5 spaces the glyphs of thicker text further apart)
        outline = cv2.dilate(text_mask, np.ones((3, 3), np.uint8))
        dark = outline[..., None].astype(np.float32) / 255.0
        ink = text_mask[..., None].astype(np.float32) / 255.0
        blended = out.astype(np.float32) * (1.0 - dark) * (1.0 - ink) + 255.0 * ink
        out = np.clip(np.round(blended), 0, 255).astype(np.uint8)
    return out


@dataclass
class RenderTarget:
    """The face the mouth is rendered into: frames, their times, and where the mouth is in each.

    Parameters
    ----------
    frames
        ``uint8 (H, W, 3)`` RGB frames, one per output frame (a sequence, an array or a lazy iterable).
    times
        ``(N,)`` presentation times of the output frames in seconds.
    fps
        Output frame rate.
    transforms
        ``(N, 2, 3)`` frame-to-crop matrices (``features.mouth.mouth_transforms``), one per output frame.
    valid
        ``(N,)`` bool: frames with a face; the others are passed through unchanged. All frames by default.
    still
        True for a still portrait (the head held still): transforms are not smoothed.
    """

    frames: Iterable[np.ndarray]
    times: np.ndarray
    fps: float
    transforms: np.ndarray
    valid: np.ndarray | None = None
    still: bool = False

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=np.float64)
        n = self.times.shape[0]
        self.transforms = np.asarray(self.transforms, dtype=np.float64)
        if self.transforms.shape != (n, 2, 3):
            raise InputShapeError(f"target has {n} frame times but transforms of shape {self.transforms.shape}")
        self.valid = np.ones(n, dtype=bool) if self.valid is None else np.asarray(self.valid, dtype=bool)
        if self.valid.shape != (n,):
            raise InputShapeError(f"target has {n} frame times but valid of shape {self.valid.shape}")
        if not self.fps > 0:
            raise InputShapeError(f"frame rate must be positive, got {self.fps}")

    @property
    def n_frames(self) -> int:
        return int(self.times.shape[0])


def avatar_target(portrait: np.ndarray, transform: np.ndarray, *, duration: float, fps: float) -> RenderTarget:
    """A still portrait as a target lasting ``duration`` seconds: the same frame and transform at every frame."""
    portrait = np.asarray(portrait)
    if portrait.ndim != 3 or portrait.shape[2] != 3 or portrait.dtype != np.uint8:
        raise InputShapeError(f"a portrait must be uint8 (H, W, 3) RGB, got {portrait.dtype} {portrait.shape}")
    if not duration > 0 or not fps > 0:
        raise InputShapeError(f"duration and fps must be positive, got {duration}, {fps}")
    # Enough frames to cover the whole duration: frame i shows [i / fps, (i + 1) / fps).
    n = max(int(np.ceil(duration * fps - 1e-6)), 1)
    m = np.asarray(transform, dtype=np.float64)
    if m.shape != (2, 3):
        raise InputShapeError(f"the portrait's transform must be (2, 3), got {m.shape}")
    return RenderTarget(
        frames=itertools.repeat(portrait, n),
        times=frame_times(n, fps),
        fps=fps,
        transforms=np.repeat(m[None], n, axis=0),
        still=True,
    )


def render_frames(
    eigenlips: InverseTransformer,
    trajectory: np.ndarray,
    rate: float,
    target: RenderTarget,
    *,
    settings: RenderSettings | None = None,
    review: bool = False,
    quiet: bool = True,
    start: float = 0.0,
    samples: SampleLibrary | None = None,
    labels: tuple[str, str] | None = None,
) -> Iterator[np.ndarray]:
    """Render a lips PCA trajectory into a target, one ``uint8 (H, W, 3)`` frame per target frame, lazily.

    Parameters
    ----------
    eigenlips
        The model's eigenlips basis (``Eigenlips``); its ``inverse_transform`` gives mouth images.
    trajectory
        ``(T, K)`` PCA coefficients (the converted trajectory, MLPG's output, Eq. 5) at ``rate`` frames per second,
        frame t at ``start + t / rate`` seconds.
    rate
        The trajectory's frame rate (the feature rate, 200).
    target
        Where to render: :class:`RenderTarget` or :func:`avatar_target`.
    settings
        Blending, colour matching and smoothing (:class:`RenderSettings`).
    review
        Side by side: the original target frame left, the rendered one right (twice as wide).
    quiet
        No progress bar.
    samples
        The model's sample library, for ``settings.renderer == "samples"``.
    labels
        With ``review``, the two panels' captions (e.g. ``("original", "avlips speech+au, samples")``).

    Yields
    ------
    The rendered frames, in order, ``target.n_frames`` of them.
    """
    s = settings or RenderSettings()
    coefs = resample_trajectory(trajectory, rate, target.times, start=start)
    transforms = target.transforms
    if not target.still:
        transforms = smooth_transforms(transforms, sigma_frames=s.transform_sigma_s * target.fps, valid=target.valid)
    valid = target.valid if target.valid is not None else np.ones(target.n_frames, dtype=bool)
    interpolation: Interpolation = s.interpolation or ("cubic" if s.renderer == "samples" else "linear")
    if s.renderer == "samples":
        if samples is None:
            raise InputShapeError("the samples renderer needs the model's sample library")
        plan = iter_sample_plan(
            samples, trajectory, rate, target.times, start=start, selection=s.selection, crossfade=s.crossfade_frames
        )
        # The library's HD crops are pasted at their own size, or at the size the target's face allows when that is
        # smaller (resized by area: a warp alone would alias); the transforms follow the crop's scale.
        scale = render_scale(samples.scale, transforms, valid)
        base_h, base_w = samples.base_shape
        transforms = scale_transforms(transforms, scale)
        mouths = iter(sample_mouths(samples, plan, shape=(scale * base_h, scale * base_w)))
        amount = SAMPLES_SHARPEN if s.sharpen is None else s.sharpen
        if amount > 0:
            mouths = (_unsharp(m, amount) for m in mouths)
    else:
        mouths = iter(mouth_images(eigenlips, coefs))
    first = next(mouths)  # its size sets the masks; it is still the first mouth rendered
    mouths = itertools.chain([first], mouths)
    h, w = first.shape[:2]
    mask = feathered_mask(h, w, inner=s.mask_inner, outer=s.mask_outer)
    colour: ColourMatch | None = None
    if s.colour == "lab":
        alpha = 1.0 if s.colour_smoothing_s == 0 else float(1.0 - np.exp(-1.0 / (s.colour_smoothing_s * target.fps)))
        colour = ColourMatch(ring_mask(h, w, inner=s.ring_inner, outer=s.ring_outer), alpha=alpha, max_gain=s.max_gain)
    n = 0
    still_stats: tuple[np.ndarray, np.ndarray] | None = None
    frames = progress(target.frames, total=target.n_frames, desc="render", quiet=quiet, unit="frame")
    for frame, mouth, m, ok in zip(frames, mouths, transforms, valid, strict=False):
        if colour is not None and target.still and still_stats is None:
            # A still target: its colour around the mouth is measured once.
            still_stats = colour.target_stats(
                cv2.warpAffine(np.asarray(frame), m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            )
        out = (
            paste_mouth(frame, mouth, m, mask, colour=colour, target_stats=still_stats, interpolation=interpolation)
            if ok
            else np.asarray(frame).copy()
        )
        yield side_by_side(np.asarray(frame), out, labels) if review else out
        n += 1
    if n != target.n_frames:
        raise InputShapeError(f"the target gave {n} frames, expected {target.n_frames}")


__all__: Sequence[str] = (
    "RENDERERS",
    "ColourMatch",
    "RenderSettings",
    "RenderTarget",
    "avatar_target",
    "feathered_mask",
    "invert_affine",
    "iter_sample_plan",
    "mouth_images",
    "paste_mouth",
    "render_frames",
    "resample_trajectory",
    "render_scale",
    "ring_mask",
    "sample_mouths",
    "sample_plan",
    "side_by_side",
    "smooth_transforms",
)
