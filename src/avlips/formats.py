"""The output formats of ``animate --format`` (and of ``live``), in one place the CLI can read without heavy imports.

``video`` renders the mouth into a face (.mp4); ``pca`` is the eigenlips trajectory (:mod:`avlips.export`); the
avatar formats are measured on the converted lip shape (:mod:`avlips.avatar`): ``arkit`` blendshape weights,
``visemes`` (Oculus's 15), Rhubarb Lip Sync's mouth cues as ``rhubarb-json`` or ``rhubarb-tsv``, and ``gltf``: a
user's glTF head (``--rig``) with an animation of its ARKit-named morph targets.
"""

from __future__ import annotations

AVATAR_FORMATS = ("arkit", "visemes", "rhubarb-json", "rhubarb-tsv", "gltf")
#: The formats that cannot go to standard output.
BINARY_FORMATS = ("video", "gltf")
OUTPUT_FORMATS = ("video", "pca", *AVATAR_FORMATS)
#: The file extensions each format writes.
FORMAT_EXTENSIONS: dict[str, tuple[str, ...]] = {
    "video": (".mp4",), "pca": (".csv", ".tsv", ".json", ".npz"), "arkit": (".csv", ".json"),
    "visemes": (".csv", ".json"), "rhubarb-json": (".json",), "rhubarb-tsv": (".tsv", ".txt"),
    "gltf": (".glb", ".gltf"),
}  # fmt: skip
#: The output name of standard output.
STDOUT = "-"
#: The renderers of ``video``: eigenlips reconstruction, or trajectory-guided selection of real mouth crops.
RENDERERS: tuple[str, ...] = ("pca", "samples")
