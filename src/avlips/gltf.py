"""ARKit curves onto a glTF head: an animation whose weights channels drive the mesh's morph targets.

A glTF 2.0 head (``.glb`` or ``.gltf``; what Blender, Ready Player Me, Avaturn and most ARKit-ready avatars export)
carries its blendshapes as morph targets, named in ``mesh.extras.targetNames`` (the convention of Blender's
exporter and three.js's loader; ``primitive.extras.targetNames`` is read as well). :func:`apply_blendshape_animation`
adds one animation with one ``weights`` channel per node whose mesh has a target named like a curve: the sampler's
input is the frame times (seconds), its output the weights of all the mesh's targets per frame (LINEAR
interpolation); targets without a curve keep the mesh's default weight. The head's own nodes, meshes, materials and
animations are left as they are, but for an animation of the same name (a head avlips animated before): that one
is replaced, so that a loader's ``findByName(animations, "avlips")`` finds the new one (its keyframe data stays in
the buffer, unused).

The written file holds every buffer itself: a ``.glb`` the head's buffer and the animation in its binary chunk, a
``.gltf`` all of them as base64 data URIs (images with a relative ``uri`` still refer to their files: write beside
the head, or write a ``.glb``).
"""

from __future__ import annotations

import base64
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avlips.errors import InputShapeError, MediaError
from avlips.fileio import atomic_path, not_a_file

_FLOAT = 5126  # glTF componentType FLOAT
_DATA_URI = "data:application/octet-stream;base64,"


@dataclass(frozen=True)
class GltfAnimationReport:
    """What :func:`apply_blendshape_animation` did.

    Attributes
    ----------
    matched
        The curve names that drive at least one morph target, in the curves' order.
    missing
        The curve names no morph target of the head is named after (a note for the user).
    nodes
        The names (or ``node <index>``) of the nodes animated.
    n_frames
        Keyframes per channel.
    replaced
        Animations of the same name the head had, replaced by this one.
    """

    matched: tuple[str, ...]
    missing: tuple[str, ...]
    nodes: tuple[str, ...]
    n_frames: int
    replaced: int = 0


def spelling_key(name: str) -> str:
    """A blendshape name as rigs spell it differently, made one: case, ``_``/``-``/``.``/spaces and the
    ``_L``/``_R`` of ARKit's own raw values (``mouthSmile_L``) or Unreal's capitals (``MouthSmileLeft``) aside, so
    that they all match ``mouthSmileLeft``."""
    key = name.strip()
    for short, full in (("_L", "Left"), ("_R", "Right"), (".L", "Left"), (".R", "Right")):
        if key.endswith(short) or key.endswith(short.lower()):
            key = key[: -len(short)] + full
            break
    return "".join(ch for ch in key if ch not in "_-. ").lower()


def _target_names(mesh: object) -> list[str] | None:
    for holder in (mesh, *getattr(mesh, "primitives", [])):
        extras = getattr(holder, "extras", None)
        if isinstance(extras, dict) and isinstance(extras.get("targetNames"), list):
            return [str(n) for n in extras["targetNames"]]
    return None


def _n_targets(mesh: object) -> int:
    return max((len(p.targets or []) for p in getattr(mesh, "primitives", [])), default=0)


def apply_blendshape_animation(
    head_path: str | os.PathLike[str],
    weights: np.ndarray,
    times: np.ndarray,
    names: Sequence[str],
    out_path: str | os.PathLike[str],
    *,
    animation_name: str = "avlips",
) -> GltfAnimationReport:
    """Write ``head_path`` with an animation driving its morph targets by the curves, to ``out_path``.

    Parameters
    ----------
    head_path
        A ``.glb`` or ``.gltf`` head with named morph targets.
    weights : (T, n)
        The curves (ARKit weights in [0, 1]), one column per name.
    times : (T,)
        Keyframe times in seconds, >= 0 and increasing.
    names : (n,)
        The curves' names (:data:`avlips.blendshapes.ARKIT_MOUTH_NAMES`), matched to the target names exactly,
        else by :func:`spelling_key` (``mouthSmile_L``, ``MouthSmileLeft``, ``mouth_smile_left`` all drive
        ``mouthSmileLeft``).
    out_path
        ``.glb`` or ``.gltf``; written atomically.
    animation_name
        The animation's name in the file.

    Returns
    -------
    GltfAnimationReport

    Raises
    ------
    MediaError
        The head cannot be read, has no morph targets, no target names, or no target named like any curve.
    InputShapeError
        The curves, times or names do not fit each other, or are not finite.
    """
    import pygltflib  # type: ignore[import-untyped]  # no stubs

    head, out = Path(head_path), Path(out_path)
    names = tuple(str(n) for n in names)
    w = np.asarray(weights, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != len(names) or t.shape != (len(w),) or len(w) == 0:
        raise InputShapeError(f"curves must be (T >= 1, {len(names)}) with times (T,), got {w.shape} and {t.shape}")
    if len(set(names)) != len(names):
        raise InputShapeError("the curve names must be distinct")
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(t))) or t[0] < 0 or np.any(np.diff(t) <= 0):
        raise InputShapeError("curves and times must be finite, and times >= 0 and increasing")
    if out.suffix.lower() not in (".glb", ".gltf"):
        raise InputShapeError(f"{out}: the animated head must be written as .glb or .gltf")
    if head.suffix.lower() not in (".glb", ".gltf"):
        raise MediaError(f"{head}: a glTF head must be a .glb or .gltf file")
    why = not_a_file(head)
    if why:
        raise MediaError(f"{head}: {why}")
    try:
        gltf = pygltflib.GLTF2.load(str(head))
        if gltf is None:
            raise ValueError("not a glTF 2.0 file")
        datas = [gltf.get_data_from_buffer_uri(b.uri) or b"" for b in gltf.buffers]
    except Exception as exc:  # pygltflib raises whatever its parsing meets; the user needs the file named
        raise MediaError(f"{head}: cannot read it as glTF 2.0 ({type(exc).__name__}: {exc})") from exc

    exact = {n: n for n in names}
    by_spelling = {spelling_key(n): n for n in names}

    def curve_of(target: str) -> str | None:  # a target's curve: spelt exactly as it, else as a rig may spell it
        return exact.get(target) or by_spelling.get(spelling_key(target))

    column = {n: i for i, n in enumerate(names)}
    channels: list[tuple[int, np.ndarray]] = []
    nodes: list[str] = []
    matched: set[str] = set()
    any_targets = any_names = False
    for index, node in enumerate(gltf.nodes):
        if node.mesh is None or not 0 <= node.mesh < len(gltf.meshes):
            continue
        mesh = gltf.meshes[node.mesh]
        n_targets = _n_targets(mesh)
        if n_targets == 0:
            continue
        any_targets = True
        target_names = _target_names(mesh)
        if target_names is None or len(target_names) != n_targets:
            continue
        any_names = True
        curves = [curve_of(n) for n in target_names]
        hits = [c for c in curves if c is not None]
        if not hits:
            continue
        defaults = list(mesh.weights or []) + [0.0] * n_targets
        values = np.empty((len(t), n_targets), dtype=np.float32)
        for j, curve in enumerate(curves):
            values[:, j] = w[:, column[curve]] if curve is not None else defaults[j]
        channels.append((index, values))
        nodes.append(node.name or f"node {index}")
        matched.update(hits)
    if not any_targets:
        raise MediaError(f"{head}: the head has no morph targets (shape keys) for the blendshape curves to drive")
    if not any_names:
        raise MediaError(f"{head}: its morph targets have no names (mesh.extras.targetNames); export the head with "
                         "shape key names (Blender's glTF exporter writes them)")  # fmt: skip
    if not channels:
        raise MediaError(f"{head}: none of its morph targets is named after a curve ({', '.join(names[:4])}, ...); "
                         "are they ARKit-named blendshapes?")  # fmt: skip

    # The animation's data: the times, then one output block per channel, each 4-byte aligned.
    pieces = [t.astype(np.float32).tobytes()] + [v.tobytes() for _, v in channels]
    glb = out.suffix.lower() == ".glb"
    if glb:
        if not gltf.buffers:
            gltf.buffers.append(pygltflib.Buffer(byteLength=0))
            datas = [b""]
        base = datas[0] + b"\0" * (-len(datas[0]) % 4)
        buffer_index = 0
    else:
        base = b""
        buffer_index = len(gltf.buffers)
    blob = bytearray(base)
    first_view = len(gltf.bufferViews)
    for piece in pieces:
        gltf.bufferViews.append(pygltflib.BufferView(buffer=buffer_index, byteOffset=len(blob), byteLength=len(piece)))
        blob += piece + b"\0" * (-len(piece) % 4)
    first_accessor = len(gltf.accessors)
    gltf.accessors.append(pygltflib.Accessor(bufferView=first_view, componentType=_FLOAT, count=len(t),
                                             type="SCALAR", min=[float(np.float32(t[0]))],
                                             max=[float(np.float32(t[-1]))]))  # fmt: skip
    for k, (_, values) in enumerate(channels):
        gltf.accessors.append(
            pygltflib.Accessor(bufferView=first_view + 1 + k, componentType=_FLOAT, count=values.size, type="SCALAR")
        )
    animation = pygltflib.Animation(name=animation_name)
    for k, (node_index, _) in enumerate(channels):
        animation.samplers.append(
            pygltflib.AnimationSampler(input=first_accessor, output=first_accessor + 1 + k, interpolation="LINEAR")
        )
        animation.channels.append(
            pygltflib.AnimationChannel(sampler=k, target=pygltflib.AnimationChannelTarget(node=node_index,
                                                                                          path="weights"))
        )  # fmt: skip
    replaced = sum(1 for a in gltf.animations if a.name == animation_name)
    gltf.animations = [a for a in gltf.animations if a.name != animation_name] + [animation]

    def data_uri(data: bytes) -> str:
        return _DATA_URI + base64.b64encode(data).decode("ascii")

    if glb:
        gltf.buffers[0].uri = None
        gltf.buffers[0].byteLength = len(blob)
        gltf.set_binary_blob(bytes(blob))
        for i in range(1, len(gltf.buffers)):  # any further buffer travels inside the file too
            gltf.buffers[i].uri = data_uri(datas[i])
    else:
        for i, buffer in enumerate(gltf.buffers):
            buffer.uri = data_uri(datas[i])
        gltf.buffers.append(pygltflib.Buffer(byteLength=len(blob), uri=data_uri(bytes(blob))))
        gltf.destroy_binary_blob()
    with atomic_path(out) as tmp:
        if glb:
            if not gltf.save_binary(str(tmp)):
                raise MediaError(f"{out}: pygltflib could not write the .glb")
        else:
            tmp.write_text(gltf.gltf_to_json(), encoding="utf-8")
    return GltfAnimationReport(
        matched=tuple(n for n in names if n in matched),
        missing=tuple(n for n in names if n not in matched),
        nodes=tuple(nodes),
        n_frames=len(t),
        replaced=replaced,
    )
