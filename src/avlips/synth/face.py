"""A real face photo whose mouth follows the generator's mouth parameters.

The photo is ``skimage.data.astronaut()`` (Eileen Collins, NASA; it ships with scikit-image). The MediaPipe face
mesh is run once on the still photo to find the lips, chin and cheeks; those landmarks become the vertices of a
triangle mesh over the lower face, framed by fixed anchors. For each frame the vertices are moved by the mouth
parameters (jaw opening drops the lower lip and the chin, stretch and rounding widen or narrow the lips, the
upper-lip raise lifts the upper lip, the corner parameter moves the corners down or up), the image is warped
piecewise-affinely from the photo to the moved mesh, and the opening between the inner lip contours is painted with a
dark mouth interior, upper teeth fixed to the skull, lower teeth that ride with the jaw, and the tongue. Parameter
zero is a closed, relaxed mouth (the photo itself smiles with parted lips). The frame is then rotated and shifted by
a small head motion and cropped around the face.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import Delaunay

from avlips.errors import FaceNotFoundError, InputShapeError
from avlips.synth.articulation import PARAM_NAMES

# MediaPipe face-mesh indices of the lip contours, each running from the left corner to the right corner.
UPPER_OUTER = (61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291)
LOWER_OUTER = (61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291)
UPPER_INNER = (78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308)
LOWER_INNER = (78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308)
_CHIN = 152
_SUBNASALE = 2

FRAME_SIZE = (360, 288)
"""(width, height) of the synthetic video frames: GRID's frame size."""

_UPSCALE = 1.6  # photo pixels to frame pixels: the face is about 150 px wide, as in GRID
_CROP_CENTRE = (224.0, 122.0)  # photo pixels: between the eyes and the chin

# Mouth motion, in mouth widths (W).
_JAW_DROP = 0.5  # full jaw opening
_STRETCH = 0.17  # lateral corner motion per side at full stretch: +34 % width, the joker's smile
_ROUND = 0.085  # inward corner motion per side at full rounding: half the stretch's, as the paper's AU2 (-0.5)
_RAISE = 0.16  # upper lip lift, toward the nose
_CORNER = 0.2  # corner drop at +1
_CORNER_RISE = 0.1  # corner rise at -1: less, the photo already smiles
_TEETH_SHOW = 0.035  # upper teeth edge below the lips' seam
_TONGUE = (70, 28, 34)  # in the shadow of the palate
_UPPER_TEETH = (218, 210, 194)
_LOWER_TEETH = (196, 188, 172)
_DROP_FALLOFF = 0.35  # the lower lip drops less toward the corners
_CORNER_POWER = 3.0  # how far along the lips from the corners the corner motion reaches (lower: further)
_INNER_LIFT = 0.5  # share of the upper-lip raise that the inner lip edge follows


@dataclass(frozen=True)
class FaceRig:
    """The photo at frame scale with its mouth mesh; built once by :func:`face_rig`.

    Coordinates are pixels of :attr:`canvas` (the photo upscaled to frame scale and cropped to what a frame can show),
    with pixel centres at integers (OpenCV's convention).
    """

    canvas: np.ndarray  # uint8 (Hc, Wc, 3)
    points: np.ndarray  # (N, 2) mesh vertices at rest (the photo)
    triangles: np.ndarray  # (K, 3) vertex indices
    n_moving: int  # vertices [0, n_moving) move; the rest are fixed anchors
    lip_index: dict[str, np.ndarray]  # contour name -> vertex indices, left corner to right corner
    centre: np.ndarray  # (2,) mouth centre (between the outer corners)
    width: float  # outer corner to outer corner
    seam: np.ndarray  # (11,) y of the closed lips' seam along the inner contours
    roi: tuple[int, int, int, int]  # x0, y0, x1, y1 of the region the mesh covers
    soft: np.ndarray  # (N_other, 22) weights of the outer-lip vertices' motion for the other moving vertices
    other: np.ndarray  # (N_other,) indices of the other moving vertices
    jaw_weight: np.ndarray  # (N,) how much each vertex rides with the jaw
    crop_centre: np.ndarray  # (2,) canvas point at the frame's centre
    moving_triangles: np.ndarray  # triangles with a moving vertex (the others map by the identity)
    grid: tuple[np.ndarray, np.ndarray]  # float32 pixel x and y coordinates of the region


def _photo() -> np.ndarray:
    from skimage import data

    return np.ascontiguousarray(data.astronaut()[..., :3])


@functools.lru_cache(maxsize=1)
def _photo_landmarks() -> np.ndarray:
    """MediaPipe face-mesh landmarks (478, 2) of the still photo, in photo pixels (pixel centres at integers)."""
    import mediapipe as mp

    img = _photo()
    h, w = img.shape[:2]
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1, refine_landmarks=True) as mesh:
        res = mesh.process(img)
    if not res.multi_face_landmarks:
        raise FaceNotFoundError("skimage.data.astronaut(): MediaPipe found no face in the photo")
    lm = np.array([[p.x * w, p.y * h] for p in res.multi_face_landmarks[0].landmark], dtype=np.float64)
    # Rounded to a quarter pixel so tiny differences between CPUs in the tracker do not change the frames.
    return np.round((lm - 0.5) * 4.0) / 4.0


@functools.lru_cache(maxsize=1)
def face_rig() -> FaceRig:
    """Build (once per process) the mesh and canvas that :func:`render_frame` animates."""
    photo = _photo()
    canvas = cv2.resize(photo, None, fx=_UPSCALE, fy=_UPSCALE, interpolation=cv2.INTER_CUBIC)
    lm = (_photo_landmarks() + 0.5) * _UPSCALE - 0.5
    crop_centre = (np.asarray(_CROP_CENTRE) + 0.5) * _UPSCALE - 0.5
    # Keep only what a frame can show, with a margin for the head motion: less to copy and warp per frame.
    half = np.array(FRAME_SIZE, dtype=np.float64) / 2.0 + 32.0
    ox, oy = np.maximum(np.floor(crop_centre - half), 0).astype(int)
    ex, ey = np.minimum(np.ceil(crop_centre + half), [canvas.shape[1], canvas.shape[0]]).astype(int)
    canvas = np.ascontiguousarray(canvas[oy:ey, ox:ex])
    lm = lm - [ox, oy]
    crop_centre = crop_centre - [ox, oy]
    contours = {"upper_outer": UPPER_OUTER, "lower_outer": LOWER_OUTER, "upper_inner": UPPER_INNER}
    contours["lower_inner"] = LOWER_INNER
    lip_ids: list[int] = []
    for ids in contours.values():
        lip_ids += [i for i in ids if i not in lip_ids]
    left, right = lm[61], lm[291]
    centre = 0.5 * (left + right)
    width = float(np.linalg.norm(right - left))
    # Region of the mesh: the lower face, from below the nose to below the chin, cheek to cheek.
    x0, x1 = centre[0] - 1.45 * width, centre[0] + 1.45 * width
    y0, y1 = centre[1] - 0.55 * width, lm[_CHIN, 1] + 0.75 * width
    roi = (int(np.floor(x0)), int(np.floor(y0)), int(np.ceil(x1)), int(np.ceil(y1)))
    outer_poly = np.concatenate([lm[list(UPPER_OUTER)], lm[list(LOWER_OUTER)][::-1]]).astype(np.float32)
    others: list[int] = []
    for i in range(468):  # the iris points (468-477) are not part of the surface
        if i in lip_ids:
            continue
        x, y = lm[i]
        if not (x0 + 6 < x < x1 - 6 and y0 + 6 < y < y1 - 6):
            continue
        # Points inside the lips other than their contours would tear the lips; leave them out.
        if cv2.pointPolygonTest(outer_poly, (float(x), float(y)), True) > -1.0:
            continue
        others.append(i)
    moving = lip_ids + others
    step = 0.25 * width
    xs = np.linspace(x0, x1, max(2, int(round((x1 - x0) / step)) + 1))
    ys = np.linspace(y0, y1, max(2, int(round((y1 - y0) / step)) + 1))
    border = [(x, y0) for x in xs] + [(x, y1) for x in xs] + [(x0, y) for y in ys[1:-1]] + [(x1, y) for y in ys[1:-1]]
    points = np.concatenate([lm[moving], np.asarray(border)])
    tri = Delaunay(points).simplices.astype(np.int64)
    pos = {m: k for k, m in enumerate(moving)}
    lip_index = {name: np.array([pos[i] for i in ids]) for name, ids in contours.items()}
    seam = 0.5 * (points[lip_index["upper_inner"], 1] + points[lip_index["lower_inner"], 1])
    # Jaw weight: 1 on and below the lower lip near the midline, fading toward the corners' height and the ears.
    y_corner = 0.5 * (left[1] + right[1])
    y_lower = float(points[lip_index["lower_outer"][5], 1])
    rise = np.clip((points[:, 1] - y_corner) / max(y_lower - y_corner, 1.0), 0.0, 1.0)
    rise = rise * rise * (3 - 2 * rise)
    lateral = np.maximum(np.abs(points[:, 0] - centre[0]) - 0.5 * width, 0.0) / (0.5 * width)
    jaw_weight = rise * np.exp(-(lateral**2))
    jaw_weight[len(moving) :] = 0.0
    # Other vertices follow the nearby outer-lip motion (Gaussian weights, fading to zero away from the lips).
    other = np.arange(len(lip_ids), len(moving))
    outer_idx = np.concatenate([lip_index["upper_outer"], lip_index["lower_outer"]])
    d2 = ((points[other, None, :] - points[None, outer_idx, :]) ** 2).sum(-1)
    g = np.exp(-d2 / (2 * (0.22 * width) ** 2))
    soft = g / (g.sum(axis=1, keepdims=True) + 0.15)
    yy_grid, xx_grid = np.mgrid[roi[1] : roi[3], roi[0] : roi[2]].astype(np.float32)
    # Between the upper lip and the nose the skin compresses: no motion at the subnasale and above.
    y_nose = lm[_SUBNASALE, 1]
    y_lip = float(points[lip_index["upper_outer"][5], 1])
    soft *= np.clip((points[other, 1] - y_nose) / max(y_lip - y_nose, 1.0), 0.0, 1.0)[:, None]
    # Right above the upper lip (between it and the nose) the skin follows the lip in proportion to its height: a
    # linear compression, which cannot fold however far the lip rises.
    upper = points[lip_index["upper_outer"]]
    for row, k in enumerate(other):
        x, y = points[k]
        if not (upper[0, 0] < x < upper[-1, 0]):
            continue
        y_edge = float(np.interp(x, upper[:, 0], upper[:, 1]))
        if not (y_nose < y < y_edge):
            continue
        j = int(np.clip(np.searchsorted(upper[:, 0], x), 1, len(upper) - 1))
        f = (x - upper[j - 1, 0]) / (upper[j, 0] - upper[j - 1, 0])  # linear interpolation along the lip
        share = (y - y_nose) / (y_edge - y_nose)
        soft[row] = 0.0
        soft[row, j - 1], soft[row, j] = share * (1.0 - f), share * f
    return FaceRig(
        canvas=canvas,
        points=points,
        triangles=tri,
        n_moving=len(moving),
        lip_index=lip_index,
        centre=centre,
        width=width,
        seam=seam,
        roi=roi,
        soft=soft,
        other=other,
        jaw_weight=jaw_weight,
        crop_centre=crop_centre,
        moving_triangles=np.flatnonzero((tri < len(moving)).any(axis=1)),
        grid=(xx_grid, yy_grid),
    )


def _check_params(params: np.ndarray) -> np.ndarray:
    p = np.asarray(params, dtype=np.float64)
    if p.shape != (len(PARAM_NAMES),) or not np.all(np.isfinite(p)):
        raise InputShapeError(f"mouth parameters must be {len(PARAM_NAMES)} finite numbers, got {p!r}")
    return p


def mesh_targets(rig: FaceRig, params: np.ndarray) -> np.ndarray:
    """Where each mesh vertex goes for mouth parameters ``params`` (5,), :data:`PARAM_NAMES` order.

    Each parameter moves what its action unit measures and little else (the AU definitions of
    :mod:`avlips.features.action_units`): the jaw opens the inner lips at the centre, the stretch and rounding change
    the corner-to-corner width, the upper-lip raise lifts the upper lip toward the (fixed) nose, and the corner
    parameter moves the corners relative to the lips' centre line, which they otherwise follow.
    """
    jaw, stretch, rnd, raise_, corner = _check_params(params)
    W = rig.width
    pts = rig.points
    d = np.zeros_like(pts)
    li = rig.lip_index
    cx = float(rig.centre[0])
    drop = jaw * _JAW_DROP * W
    lift = raise_ * _RAISE * W
    gap = pts[li["lower_inner"], 1] - pts[li["upper_inner"], 1]  # the photo's parted lips
    gap_c = float(gap[5])
    # The corners ride on the inner lips' centre line (half the jaw drop, half the inner edge's lift), plus their own
    # motion.
    corner_dy = 0.5 * drop - 0.5 * _INNER_LIFT * lift + corner * (_CORNER if corner > 0 else _CORNER_RISE) * W
    for name in ("upper_outer", "lower_outer", "upper_inner", "lower_inner"):
        idx = li[name][1:-1]
        u = (pts[idx, 0] - cx) / (0.5 * W)  # -1 at the left corner, +1 at the right
        ends = np.abs(u) ** _CORNER_POWER
        inner = name.endswith("inner")
        upper = name.startswith("upper")
        dx = np.zeros_like(u)
        if upper:
            # The outer edge lifts fully, the inner edge by _INNER_LIFT (the lip everts): the inner gap, AU1's measure,
            # opens less than the lip rises.
            dy = -lift * (1.0 - 0.5 * u**2) * (_INNER_LIFT if inner else 1.0)
        else:
            dy = drop * (1.0 - _DROP_FALLOFF * u**2)
        # Toward the corners the lips follow the corners' own motion.
        dy = dy * (1.0 - ends) + corner_dy * ends
        # Closing the photo's parted lips: both inner contours meet at the seam, the lower lip comes up.
        if inner:
            dy += rig.seam[1:-1] - pts[idx, 1] + (-0.15 if upper else 0.15)
        elif not upper:
            dy -= 0.5 * gap[1:-1]
        # Stretch widens and thins; rounding narrows, thickens and (inner contour) rounds the opening.
        dx += (stretch * _STRETCH - rnd * _ROUND * (1.6 if inner else 1.0)) * W * u
        if not inner:
            rel = pts[idx, 1] - rig.seam[1:-1]  # signed distance from the seam, across the lip
            dy += (-0.15 * stretch + 0.3 * rnd) * rel
        d[idx, 0] = dx
        d[idx, 1] = dy
    for side, sign in ((0, -1.0), (-1, 1.0)):
        outer = li["upper_outer"][side]
        inner = li["upper_inner"][side]
        d[outer] = (sign * (stretch * _STRETCH - rnd * _ROUND) * W, corner_dy)
        d[inner] = (sign * (stretch * _STRETCH - 1.6 * rnd * _ROUND) * W, corner_dy)
    # Everything else: the nearby lip motion without its jaw part, plus the jaw's own drop; the nose stays put.
    outer_idx = np.concatenate([li["upper_outer"], li["lower_outer"]])
    jaw_part = np.zeros_like(d)
    jaw_part[:, 1] = (drop - 0.5 * gap_c) * rig.jaw_weight
    lip_wo_jaw = d[outer_idx] - jaw_part[outer_idx]
    d[rig.other] = rig.soft @ lip_wo_jaw + jaw_part[rig.other]
    d[rig.n_moving :] = 0.0
    return pts + d


def _affines(src: np.ndarray, dst: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(K, 2, 3) affine maps from each destination triangle back to its source triangle."""
    a0, a1, a2 = (dst[tri[:, i]] for i in range(3))
    b0, b1, b2 = (src[tri[:, i]] for i in range(3))
    u, v = a1 - a0, a2 - a0  # destination edges
    det = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    # Degenerate (collapsed) triangles cover no pixels; any finite map will do.
    inv_det = np.where(np.abs(det) > 1e-9, 1.0 / np.where(det == 0, 1.0, det), 0.0)
    p, q = b1 - b0, b2 - b0  # source edges
    # L = [p q] @ inv([u v]), inv([u v]) = [[v1, -v0], [-u1, u0]] / det
    L = np.empty((tri.shape[0], 2, 2))
    L[:, :, 0] = (p * v[:, 1:2] - q * u[:, 1:2]) * inv_det[:, None]
    L[:, :, 1] = (q * u[:, 0:1] - p * v[:, 0:1]) * inv_det[:, None]
    degenerate = inv_det == 0
    L[degenerate] = np.eye(2)
    offset = b0 - np.einsum("kij,kj->ki", L, a0)
    offset[degenerate] = 0.0
    return np.concatenate([L, offset[:, :, None]], axis=2)


def _warp_roi(rig: FaceRig, targets: np.ndarray, canvas: np.ndarray) -> None:
    """Warp the mesh region of ``canvas`` (in place) from the rest mesh to ``targets``, piecewise-affinely.

    Triangles whose corners all move less than 0.05 px are left as they are (the identity), and only the bounding box
    of the others is remapped.
    """
    moved = np.abs(targets - rig.points).max(axis=1) > 0.05
    tri_ids = rig.moving_triangles[moved[rig.triangles[rig.moving_triangles]].any(axis=1)]
    if tri_ids.size == 0:
        return
    corners = targets[rig.triangles[tri_ids]].reshape(-1, 2)  # the pixels that change lie in these triangles
    rx0, ry0, rx1, ry1 = rig.roi
    x0 = max(rx0, int(np.floor(corners[:, 0].min())) - 1)
    y0 = max(ry0, int(np.floor(corners[:, 1].min())) - 1)
    x1 = min(rx1, int(np.ceil(corners[:, 0].max())) + 2)
    y1 = min(ry1, int(np.ceil(corners[:, 1].max())) + 2)
    n_tri = rig.triangles.shape[0]
    ids = np.full((y1 - y0, x1 - x0), n_tri, dtype=np.int32)  # n_tri: no moving triangle here, the identity
    shift = 4  # sub-pixel vertex positions, 1/16 px
    local = np.round((targets - [x0, y0]) * (1 << shift)).astype(np.int32)
    for k in tri_ids:
        cv2.fillConvexPoly(ids, local[rig.triangles[k]], int(k), lineType=cv2.LINE_8, shift=shift)
    M = np.zeros((n_tri + 1, 2, 3), np.float32)
    M[:, 0, 0] = M[:, 1, 1] = 1.0  # the identity, for the triangles that do not move
    M[tri_ids] = _affines(rig.points, targets, rig.triangles[tri_ids])
    Mi = M.reshape(n_tri + 1, 6)[ids]  # (h, w, 6)
    xx = rig.grid[0][y0 - ry0 : y1 - ry0, x0 - rx0 : x1 - rx0]
    yy = rig.grid[1][y0 - ry0 : y1 - ry0, x0 - rx0 : x1 - rx0]
    map_x = Mi[..., 0] * xx + Mi[..., 1] * yy + Mi[..., 2]
    map_y = Mi[..., 3] * xx + Mi[..., 4] * yy + Mi[..., 5]
    canvas[y0:y1, x0:x1] = cv2.remap(rig.canvas, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _paint_mouth(rig: FaceRig, targets: np.ndarray, params: np.ndarray, canvas: np.ndarray) -> None:
    """Paint the opening between the inner lips: dark interior, tongue, upper and lower teeth (in place)."""
    jaw, _, _, _, _ = params
    li = rig.lip_index
    upper = targets[li["upper_inner"]]
    lower = targets[li["lower_inner"]]
    opening = np.concatenate([upper, lower[::-1][1:-1]])
    W = rig.width
    pad = 4
    bx0 = int(np.floor(opening[:, 0].min())) - pad
    by0 = int(np.floor(opening[:, 1].min())) - pad
    bx1 = int(np.ceil(opening[:, 0].max())) + pad
    by1 = int(np.ceil(opening[:, 1].max())) + pad
    h, w = by1 - by0, bx1 - bx0
    shift = 4
    scale = 1 << shift

    def poly(p: np.ndarray) -> np.ndarray:
        return np.round((p - [bx0, by0]) * scale).astype(np.int32)

    cx = float(targets[li["upper_outer"][5], 0])
    seam_y = float(rig.seam[5])
    mouth_w = float(upper[-1, 0] - upper[0, 0])
    interior = np.empty((h, w, 3), np.uint8)
    yy = np.arange(h, dtype=np.float64)[:, None] + by0
    depth = np.clip((yy - upper[:, 1].min()) / max(lower[:, 1].max() - upper[:, 1].min(), 1.0), 0.0, 1.0)
    shade = 0.55 + 0.45 * np.sin(np.pi * depth)  # darker in the middle of the opening
    interior[:] = (np.array([62.0, 22.0, 28.0]) * (1.1 - 0.5 * shade)[..., None]).astype(np.uint8)
    # Tongue: low in the mouth, showing once the jaw is well open.
    tongue_y = float(lower[5, 1]) - 0.08 * W
    cv2.ellipse(
        interior,
        (int(round((cx - bx0) * scale)), int(round((tongue_y - by0) * scale))),
        (int(0.3 * mouth_w * scale), int((0.05 + 0.08 * jaw) * W * scale)),
        0.0,
        0.0,
        360.0,
        _TONGUE,
        -1,
        cv2.LINE_AA,
        shift,
    )
    # Upper teeth hang from the skull: from above the upper lip down to just below the seam; curved at the sides.
    half = 0.36 * W
    xs = np.linspace(cx - half, cx + half, 13)
    uu = (xs - cx) / half
    edge = seam_y + _TEETH_SHOW * W - 0.05 * W * uu**2
    top = np.full_like(xs, float(upper[:, 1].min()) - 4.0)
    upper_teeth = np.concatenate([np.stack([xs, top], 1), np.stack([xs, edge], 1)[::-1]])
    cv2.fillPoly(interior, [poly(upper_teeth)], _UPPER_TEETH, cv2.LINE_AA, shift)
    # Lower teeth ride with the jaw, their edge a little above the lower lip.
    lhalf = 0.3 * W
    xs = np.linspace(cx - lhalf, cx + lhalf, 13)
    uu = (xs - cx) / lhalf
    ledge = seam_y + 0.02 * W + jaw * _JAW_DROP * W * 0.78 + 0.04 * W * uu**2
    bottom = np.full_like(xs, float(lower[:, 1].max()) + 4.0)
    lower_teeth = np.concatenate([np.stack([xs, ledge], 1), np.stack([xs, bottom], 1)[::-1]])
    cv2.fillPoly(interior, [poly(lower_teeth)], _LOWER_TEETH, cv2.LINE_AA, shift)
    # The gaps between the teeth: faint lines, the two front teeth widest.
    for k in (-2, -1, 0, 1, 2):
        x = cx + np.sign(k) * (abs(k) * 0.11 - (0.015 if abs(k) > 1 else 0.0)) * W if k else cx
        spans = ((top[0], seam_y + _TEETH_SHOW * W, (172, 162, 150)), (ledge[6], bottom[0], (160, 150, 140)))
        for y_a, y_b, colour in spans:
            a, b = poly(np.array([x, y_a])), poly(np.array([x, y_b]))
            cv2.line(interior, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), colour, 1, cv2.LINE_AA, shift)
    # Teeth darken toward the corners of the mouth (they turn away from the light) and in the lips' shadow.
    xpix = np.arange(w, dtype=np.float64) + bx0
    xcol = (xpix - cx) / (0.5 * mouth_w + 1e-6)
    side = np.clip(1.0 - 0.55 * xcol**2, 0.35, 1.0)[None, :]
    below_upper = np.maximum(yy - np.interp(xpix, upper[:, 0], upper[:, 1])[None, :], 0.0)
    above_lower = np.maximum(np.interp(xpix, lower[:, 0], lower[:, 1])[None, :] - yy, 0.0)
    lip_shadow = (1.0 - 0.5 * np.exp(-below_upper / (0.045 * W))) * (1.0 - 0.3 * np.exp(-above_lower / (0.03 * W)))
    interior = (interior * (side * lip_shadow)[..., None]).astype(np.uint8)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [poly(opening)], 255, cv2.LINE_AA, shift)
    # A sliver of an opening (closing lips) shows as shadow, not yet as teeth.
    visible = float(np.clip((lower[:, 1] - upper[:, 1]).max() / 2.5, 0.0, 1.0))
    alpha = visible * cv2.GaussianBlur(mask, (3, 3), 0.6).astype(np.float32)[..., None] / 255.0
    region = canvas[by0:by1, bx0:bx1].astype(np.float32)
    # The line where the lips meet (or part): a soft dark red shadow along the inner contours.
    line = np.zeros((h, w), np.uint8)
    for contour in (upper, lower):
        cv2.polylines(line, [poly(contour)], False, 255, 1, cv2.LINE_AA, shift)
    shadow = 0.55 * cv2.GaussianBlur(line, (3, 3), 0.7).astype(np.float32)[..., None] / 255.0
    region = region * (1 - shadow) + np.array([96.0, 42.0, 46.0], np.float32) * shadow
    canvas[by0:by1, bx0:bx1] = np.round(region * (1 - alpha) + interior.astype(np.float32) * alpha).astype(np.uint8)


def render_frame(params: np.ndarray, pose: np.ndarray | None = None, *, rig: FaceRig | None = None) -> np.ndarray:
    """One RGB frame of the synthetic face.

    Parameters
    ----------
    params : numpy.ndarray
        ``(5,)`` mouth parameters in :data:`avlips.synth.articulation.PARAM_NAMES` order.
    pose : numpy.ndarray, optional
        ``(3,)`` head motion: in-plane rotation in degrees, and horizontal and vertical shift in frame pixels.
    rig : FaceRig, optional
        The face to animate (default: :func:`face_rig`).

    Returns
    -------
    numpy.ndarray
        uint8 ``(288, 360, 3)`` RGB (:data:`FRAME_SIZE`).
    """
    rig = face_rig() if rig is None else rig
    p = _check_params(params)
    angle, dx, dy = (0.0, 0.0, 0.0) if pose is None else (float(v) for v in np.asarray(pose, dtype=np.float64))
    targets = mesh_targets(rig, p)
    canvas = rig.canvas.copy()
    _warp_roi(rig, targets, canvas)
    _paint_mouth(rig, targets, p, canvas)
    w, h = FRAME_SIZE
    cxy = (float(rig.crop_centre[0]), float(rig.crop_centre[1]))
    m = cv2.getRotationMatrix2D(cxy, angle, 1.0)
    m[:, 2] += np.array([w / 2.0 - 0.5 + dx, h / 2.0 - 0.5 + dy]) - np.array(cxy)
    return cv2.warpAffine(canvas, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
