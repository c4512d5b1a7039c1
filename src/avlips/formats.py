"""The output formats of ``animate --format`` and ``live --format``, in one place the CLI can read without heavy
imports.

``video`` renders the mouth into a face (.mp4); ``pca`` is the eigenlips trajectory (:mod:`avlips.export`); the
avatar formats are measured on the converted lip shape (:mod:`avlips.avatar`): ``arkit`` blendshape weights,
``visemes`` (Oculus's 15), Rhubarb Lip Sync's mouth cues as ``rhubarb-json`` or ``rhubarb-tsv``, and ``gltf``: a
user's glTF head (``--rig``) with an animation of its ARKit-named morph targets.
"""

from __future__ import annotations

import os

from avlips.errors import OptionsError

AVATAR_FORMATS = ("arkit", "visemes", "rhubarb-json", "rhubarb-tsv", "gltf")
#: The avatar formats of Rhubarb Lip Sync's mouth cues (``--extended-shapes``; decided at ``visemes.CUE_RATE``).
RHUBARB_FORMATS = ("rhubarb-json", "rhubarb-tsv")
#: The formats that cannot go to standard output.
BINARY_FORMATS = ("video", "gltf")
OUTPUT_FORMATS = ("video", "pca", *AVATAR_FORMATS)
#: ``live --format``: JSON lines written as the frames are made, or a data format of ``animate`` written once the
#: stream has ended (live renders no video).
LIVE_FORMATS = ("jsonl", *OUTPUT_FORMATS[1:])
#: The file extensions each format writes.
FORMAT_EXTENSIONS: dict[str, tuple[str, ...]] = {
    "video": (".mp4",), "pca": (".csv", ".tsv", ".json", ".npz"), "arkit": (".csv", ".json"),
    "visemes": (".csv", ".json"), "rhubarb-json": (".json",), "rhubarb-tsv": (".tsv", ".txt"),
    "gltf": (".glb", ".gltf"),
}  # fmt: skip
#: The output name of standard output.
STDOUT = "-"
#: Rhubarb's extended mouth shapes (``--extended-shapes``, Rhubarb's ``--extendedShapes``).
EXTENDED_SHAPES: tuple[str, ...] = ("G", "H", "X")


def check_extended_shapes(extended_shapes: str) -> str:
    """``extended_shapes`` as Rhubarb's ``--extendedShapes`` takes it (any of G, H, X, each once); else an error
    (here, with the formats, so that the command line checks it as it parses, without numpy)."""
    from avlips.errors import InputShapeError

    if (
        not isinstance(extended_shapes, str)
        or any(ch not in EXTENDED_SHAPES for ch in extended_shapes)
        or len(set(extended_shapes)) != len(extended_shapes)
    ):
        raise InputShapeError(
            f"extended shapes must be some of G, H, X, each once (Rhubarb's --extendedShapes), got {extended_shapes!r}"
        )
    return extended_shapes


#: The renderers of ``video``: eigenlips reconstruction, or trajectory-guided selection of real mouth crops.
RENDERERS: tuple[str, ...] = ("pca", "samples")


def check_format_options(
    fmt: str | None, rig: str | os.PathLike[str] | None, extended_shapes: str | None = None
) -> None:
    """The options that belong to one format: ``--format gltf`` animates a head, ``--rig``, and nothing else takes
    one; ``--extended-shapes`` is the Rhubarb formats'. OptionsError for a mismatch (an option that would be
    ignored)."""
    if (fmt == "gltf") != (rig is not None):
        raise OptionsError(
            "--format gltf needs --rig HEAD (a .glb or .gltf head with ARKit-named morph targets)"
            if rig is None
            else "--rig is the head of --format gltf"
        )
    if extended_shapes is not None and fmt not in RHUBARB_FORMATS:
        raise OptionsError("--extended-shapes is Rhubarb's option: it goes with --format rhubarb-json or rhubarb-tsv")
