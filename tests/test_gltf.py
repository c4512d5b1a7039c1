"""ARKit curves onto a glTF head: a test head made here with pygltflib, animated, written and read back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pygltflib  # type: ignore[import-untyped]
import pytest

from avlips.blendshapes import ARKIT_MOUTH_NAMES
from avlips.errors import InputShapeError, MediaError
from avlips.gltf import apply_blendshape_animation

TARGETS = ["jawOpen", "eyeBlinkLeft", "mouthSmileLeft", "mouthPucker"]  # eyeBlinkLeft has no curve


def make_head(path: Path, target_names: list[str] | None = TARGETS, default_weights: list[float] | None = None) -> None:
    """A triangle mesh with one morph target per name (each moving one vertex), in a node, as .glb or .gltf."""
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32)
    n = len(target_names or ["a", "b"])
    deltas = [np.eye(3, dtype=np.float32)[[k % 3]].repeat(3, axis=0) * 0.1 for k in range(n)]
    blob = positions.tobytes() + b"".join(d.tobytes() for d in deltas)
    views = [pygltflib.BufferView(buffer=0, byteOffset=36 * k, byteLength=36) for k in range(n + 1)]
    accessors = [pygltflib.Accessor(bufferView=k, componentType=5126, count=3, type="VEC3", min=[0, 0, 0],
                                    max=[1, 1, 1]) for k in range(n + 1)]  # fmt: skip
    primitive = pygltflib.Primitive(attributes=pygltflib.Attributes(POSITION=0),
                                    targets=[{"POSITION": k + 1} for k in range(n)])  # fmt: skip
    mesh = pygltflib.Mesh(primitives=[primitive], weights=default_weights or [0.0] * n,
                          extras={"targetNames": target_names} if target_names else {})  # fmt: skip
    gltf = pygltflib.GLTF2(scene=0, scenes=[pygltflib.Scene(nodes=[0, 1])],
                           nodes=[pygltflib.Node(name="Head", mesh=0), pygltflib.Node(name="Light")],
                           meshes=[mesh], accessors=accessors, bufferViews=views,
                           buffers=[pygltflib.Buffer(byteLength=len(blob))])  # fmt: skip
    gltf.set_binary_blob(blob)
    if path.suffix == ".gltf":
        gltf.convert_buffers(pygltflib.BufferFormat.DATAURI)
    gltf.save(str(path))


def read_accessor(gltf: pygltflib.GLTF2, index: int) -> np.ndarray:
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    data = gltf.get_data_from_buffer_uri(gltf.buffers[view.buffer].uri)
    start = view.byteOffset + (acc.byteOffset or 0)
    return np.frombuffer(data[start : start + 4 * acc.count], dtype=np.float32)


def curves(n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) / 25
    w = np.zeros((n, len(ARKIT_MOUTH_NAMES)))
    w[:, ARKIT_MOUTH_NAMES.index("jawOpen")] = 0.5 + 0.5 * np.sin(2 * np.pi * t)
    w[:, ARKIT_MOUTH_NAMES.index("mouthSmileLeft")] = np.linspace(0, 1, n)
    w[:, ARKIT_MOUTH_NAMES.index("mouthPucker")] = (t > 0.8).astype(float)
    return w, t


@pytest.mark.parametrize(("head_ext", "out_ext"), [(".glb", ".glb"), (".gltf", ".gltf"), (".glb", ".gltf"),
                                                   (".gltf", ".glb")])  # fmt: skip
def test_the_morph_weights_of_the_written_animation_follow_the_curves(
    tmp_path: Path, head_ext: str, out_ext: str
) -> None:
    head, out = tmp_path / f"head{head_ext}", tmp_path / "out" / f"animated{out_ext}"
    make_head(head, default_weights=[0.0, 0.25, 0.0, 0.0])
    w, t = curves()
    report = apply_blendshape_animation(head, w, t, ARKIT_MOUTH_NAMES, out)
    assert report.matched == ("jawOpen", "mouthPucker", "mouthSmileLeft")
    assert set(report.missing) == set(ARKIT_MOUTH_NAMES) - set(report.matched)
    assert report.nodes == ("Head",) and report.n_frames == len(t)

    back = pygltflib.GLTF2.load(str(out))
    assert [m.extras["targetNames"] for m in back.meshes] == [TARGETS]  # the head itself is unchanged
    np.testing.assert_array_equal(read_accessor(back, 0)[:3], [0, 0, 0])
    (anim,) = back.animations
    (channel,) = anim.channels
    assert channel.target.node == 0 and channel.target.path == "weights"
    sampler = anim.samplers[channel.sampler]
    assert sampler.interpolation == "LINEAR"
    times = read_accessor(back, sampler.input)
    np.testing.assert_allclose(times, t, rtol=1e-6)
    assert back.accessors[sampler.input].min == pytest.approx([0.0]) and back.accessors[sampler.input].max == \
        pytest.approx([t[-1]])  # fmt: skip
    morph = read_accessor(back, sampler.output).reshape(len(t), len(TARGETS))
    for j, name in enumerate(TARGETS):
        expected = w[:, ARKIT_MOUTH_NAMES.index(name)] if name in ARKIT_MOUTH_NAMES else np.full(len(t), 0.25)
        np.testing.assert_allclose(morph[:, j], expected, atol=1e-6, err_msg=name)
    assert list(tmp_path.glob("**/*.bin")) == []  # nothing refers outside the written file


def test_targets_spelt_as_other_rigs_spell_the_arkit_names_are_driven(tmp_path: Path) -> None:
    spellings = ["JawOpen", "eyeBlink_L", "mouthSmile_L", "mouth_pucker"]  # Unreal's capitals, ARKit's raw _L
    make_head(tmp_path / "head.glb", spellings)
    w, t = curves()
    report = apply_blendshape_animation(tmp_path / "head.glb", w, t, ARKIT_MOUTH_NAMES, tmp_path / "out.glb")
    assert report.matched == ("jawOpen", "mouthPucker", "mouthSmileLeft")
    back = pygltflib.GLTF2.load(str(tmp_path / "out.glb"))
    sampler = back.animations[0].samplers[0]
    morph = read_accessor(back, sampler.output).reshape(len(t), len(spellings))
    for j, name in zip((0, 2, 3), ("jawOpen", "mouthSmileLeft", "mouthPucker"), strict=True):
        np.testing.assert_allclose(morph[:, j], w[:, ARKIT_MOUTH_NAMES.index(name)], atol=1e-6, err_msg=name)
    np.testing.assert_array_equal(morph[:, 1], 0.0)  # eyeBlinkLeft: no curve


@pytest.mark.parametrize("ext", [".glb", ".gltf"])
def test_animating_an_animated_head_again_replaces_its_animation(tmp_path: Path, ext: str) -> None:
    """A head avlips animated before: the new animation takes the old one's place (three.js's findByName finds the
    new one), and the head's other animations stay."""
    make_head(tmp_path / f"head{ext}")
    w, t = curves()
    first = apply_blendshape_animation(tmp_path / f"head{ext}", w, t, ARKIT_MOUTH_NAMES, tmp_path / f"a1{ext}")
    assert first.replaced == 0
    gltf = pygltflib.GLTF2.load(str(tmp_path / f"a1{ext}"))
    gltf.animations.insert(0, pygltflib.Animation(name="wave"))  # one of the rig's own
    gltf.save(str(tmp_path / f"a1{ext}"))
    again = apply_blendshape_animation(tmp_path / f"a1{ext}", 1.0 - w, t, ARKIT_MOUTH_NAMES, tmp_path / f"a2{ext}")
    assert again.replaced == 1
    back = pygltflib.GLTF2.load(str(tmp_path / f"a2{ext}"))
    assert [a.name for a in back.animations] == ["wave", "avlips"]
    sampler = back.animations[1].samplers[0]
    morph = read_accessor(back, sampler.output).reshape(len(t), len(TARGETS))
    np.testing.assert_allclose(morph[:, 0], 1.0 - w[:, ARKIT_MOUTH_NAMES.index("jawOpen")], atol=1e-6)


def test_heads_without_usable_morph_targets_are_refused_naming_the_file(tmp_path: Path) -> None:
    w, t = curves()
    unnamed = tmp_path / "unnamed.glb"
    make_head(unnamed, target_names=None)
    with pytest.raises(MediaError, match="unnamed.glb.*no names"):
        apply_blendshape_animation(unnamed, w, t, ARKIT_MOUTH_NAMES, tmp_path / "o.glb")
    foreign = tmp_path / "foreign.glb"
    make_head(foreign, target_names=["Key 1", "Key 2"])
    with pytest.raises(MediaError, match="foreign.glb.*none of its morph targets"):
        apply_blendshape_animation(foreign, w, t, ARKIT_MOUTH_NAMES, tmp_path / "o.glb")
    not_gltf = tmp_path / "junk.glb"
    not_gltf.write_bytes(b"not a glb at all")
    with pytest.raises(MediaError, match="junk.glb"):
        apply_blendshape_animation(not_gltf, w, t, ARKIT_MOUTH_NAMES, tmp_path / "o.glb")
    with pytest.raises(MediaError, match="no such file"):
        apply_blendshape_animation(tmp_path / "missing.glb", w, t, ARKIT_MOUTH_NAMES, tmp_path / "o.glb")
    assert not (tmp_path / "o.glb").exists()


def test_bad_curves_are_refused(tmp_path: Path) -> None:
    head = tmp_path / "head.glb"
    make_head(head)
    w, t = curves()
    with pytest.raises(InputShapeError):
        apply_blendshape_animation(head, w[:, :3], t, ARKIT_MOUTH_NAMES, tmp_path / "o.glb")
    with pytest.raises(InputShapeError):
        apply_blendshape_animation(head, w, t[::-1], ARKIT_MOUTH_NAMES, tmp_path / "o.glb")
    with pytest.raises(InputShapeError):
        apply_blendshape_animation(head, w, t, ARKIT_MOUTH_NAMES, tmp_path / "o.fbx")
