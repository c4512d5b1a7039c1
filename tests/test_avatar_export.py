"""Rhubarb JSON/TSV exactly as Rhubarb writes them; ARKit and Oculus weights files; paths and streams."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from avlips.avatar_export import (
    ARKIT_FORMAT,
    OCULUS_FORMAT,
    read_rhubarb_json,
    read_rhubarb_tsv,
    read_weights,
    write_rhubarb_json,
    write_rhubarb_tsv,
    write_weights,
)
from avlips.blendshapes import ARKIT_MOUTH_NAMES
from avlips.errors import FeatureError, InputShapeError
from avlips.visemes import OCULUS_VISEMES, MouthCue

# Rhubarb 1.14's README example ("Hi"), its JSON and TSV outputs verbatim (the JSON's soundFile aside)
HI = [MouthCue(0.0, 0.05, "X"), MouthCue(0.05, 0.27, "D"), MouthCue(0.27, 0.31, "C"), MouthCue(0.31, 0.43, "B"),
      MouthCue(0.43, 0.47, "X")]  # fmt: skip
HI_JSON = """{
  "metadata": {
    "soundFile": "/recordings/hi.wav",
    "duration": 0.47
  },
  "mouthCues": [
    { "start": 0.00, "end": 0.05, "value": "X" },
    { "start": 0.05, "end": 0.27, "value": "D" },
    { "start": 0.27, "end": 0.31, "value": "C" },
    { "start": 0.31, "end": 0.43, "value": "B" },
    { "start": 0.43, "end": 0.47, "value": "X" }
  ]
}
"""
HI_TSV = "0.00\tX\n0.05\tD\n0.27\tC\n0.31\tB\n0.43\tX\n0.47\tX\n"


def test_rhubarb_json_is_byte_for_byte_rhubarbs(tmp_path: Path) -> None:
    out = tmp_path / "hi.json"
    write_rhubarb_json(out, HI, sound_file="/recordings/hi.wav", duration=0.4789)
    assert out.read_text() == HI_JSON
    obj = json.loads(out.read_text())
    assert set(obj) == {"metadata", "mouthCues"} and set(obj["metadata"]) == {"soundFile", "duration"}
    assert all(set(c) == {"start", "end", "value"} for c in obj["mouthCues"])
    assert {c["value"] for c in obj["mouthCues"]} <= set("ABCDEFGHX")
    assert read_rhubarb_json(out) == (HI, "/recordings/hi.wav", 0.47)


def test_rhubarb_json_sound_file_is_absolute_and_escaped_as_rhubarb_escapes(tmp_path: Path) -> None:
    buf = io.StringIO()
    write_rhubarb_json(buf, HI, sound_file=tmp_path / 'a "quoted"\tnäme.wav')
    line = buf.getvalue().splitlines()[2]
    assert line.startswith('    "soundFile": "/') and '\\"quoted\\"\\tn\\u00e4me.wav",' in line
    assert json.loads(buf.getvalue())["metadata"]["soundFile"] == str(tmp_path / 'a "quoted"\tnäme.wav')
    empty = io.StringIO()
    write_rhubarb_json(empty, [MouthCue(0.0, 0.0, "X")])  # Rhubarb's file for an empty recording
    assert json.loads(empty.getvalue()) == {"metadata": {"soundFile": "", "duration": 0.0},
                                            "mouthCues": [{"start": 0.0, "end": 0.0, "value": "X"}]}  # fmt: skip


def test_rhubarb_tsv_is_rhubarbs(tmp_path: Path) -> None:
    out = tmp_path / "hi.tsv"
    write_rhubarb_tsv(out, HI)
    assert out.read_text() == HI_TSV
    assert read_rhubarb_tsv(out) == HI
    buf = io.StringIO()
    write_rhubarb_tsv(buf, [MouthCue(0.0, 0.2, "A"), MouthCue(0.2, 0.3, "C")], extended_shapes="")
    assert buf.getvalue() == "0.00\tA\n0.20\tC\n0.30\tA\n"  # without X the closing shape is A
    empty = io.StringIO()
    write_rhubarb_tsv(empty, [MouthCue(0.0, 0.0, "X")])
    assert empty.getvalue() == "0.00\tX\n"


def test_bad_cues_are_refused_and_nothing_is_written(tmp_path: Path) -> None:
    out = tmp_path / "cues.json"
    for bad in ([], [MouthCue(0.0, 0.1, "Q")], [MouthCue(0.2, 0.1, "A")], [MouthCue(0.0, 0.3, "A"),
                                                                           MouthCue(0.2, 0.4, "B")]):  # fmt: skip
        with pytest.raises(InputShapeError):
            write_rhubarb_json(out, bad)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("fmt", "names"), [(ARKIT_FORMAT, ARKIT_MOUTH_NAMES), (OCULUS_FORMAT, OCULUS_VISEMES)])
@pytest.mark.parametrize("ext", [".json", ".csv"])
def test_weights_round_trip_exactly(tmp_path: Path, fmt: str, names: tuple[str, ...], ext: str) -> None:
    rng = np.random.default_rng(0)
    w = rng.random((30, len(names)))
    t = np.arange(30) / 25
    out = tmp_path / f"w{ext}"
    write_weights(out, w, t, 25.0, format=fmt, meta={"model": "s1.npz"})
    back = read_weights(out, format=fmt)
    assert back.format == fmt and back.names == names and back.fps == 25.0  # (CSV: from its rounded times)
    np.testing.assert_array_equal(back.weights, w)
    np.testing.assert_array_equal(back.times, t)
    if ext == ".json":
        obj = json.loads(out.read_text())
        assert (obj["format"], obj["version"], obj["meta"]) == (fmt, 1, {"model": "s1.npz"})
        assert obj["frames"][3] == {"frame": 3, "time": t[3], "weights": w[3].tolist()}
    else:
        assert out.read_text().splitlines()[0] == ",".join(("frame", "time", *names))


def test_weights_go_to_a_stream_and_bad_weights_are_refused(tmp_path: Path) -> None:
    w = np.full((4, len(ARKIT_MOUTH_NAMES)), 0.5)
    t = np.arange(4) / 25
    buf = io.StringIO()
    write_weights(buf, w, t, 25.0, file_format="csv")
    assert buf.getvalue().splitlines()[1].startswith("0,0.0,0.5,0.5")
    with pytest.raises(InputShapeError, match="file_format"):
        write_weights(io.StringIO(), w, t, 25.0)
    for bad_w in (w * 3, -w, w[:, :3], np.full_like(w, np.nan)):
        with pytest.raises(InputShapeError):
            write_weights(tmp_path / "w.json", bad_w, t, 25.0)
    with pytest.raises(InputShapeError, match=".json or .csv"):
        write_weights(tmp_path / "w.txt", w, t, 25.0)
    assert list(tmp_path.iterdir()) == []
    foreign = tmp_path / "other.json"
    foreign.write_text('{"format": "something", "version": 1}')
    with pytest.raises(FeatureError, match="other.json"):
        read_weights(foreign)
