"""The output checks of :mod:`avlips.fileio` (made before any work) and its atomic JSON writes."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from avlips.errors import FeatureError, MediaError
from avlips.fileio import check_output, find_duplicates, replaced_together, writable_folder, write_json


def test_an_output_that_is_an_input_is_refused_under_any_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = tmp_path / "model.npz"
    model.write_bytes(b"the model")
    (tmp_path / "link.npz").symlink_to(model)
    os.link(model, tmp_path / "hard.npz")
    (tmp_path / "sub").mkdir()
    monkeypatch.chdir(tmp_path)
    for name in ("model.npz", str(model), "./sub/../model.npz", "link.npz", "hard.npz"):
        with pytest.raises(MediaError, match=rf"{re.escape(name)}: the output would overwrite the model .model.npz."):
            check_output(name, inputs={"model": "model.npz"})
    assert model.read_bytes() == b"the model"
    # another name is fine; what is no file (None, an array, a capture device's name) is no input to protect
    assert check_output(
        "out.npz", inputs={"model": "model.npz", "avatar": np.zeros(3), "audio": "default", "video": None}
    ) == Path("out.npz")


def test_an_output_that_cannot_be_written_is_refused_naming_it(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("not a folder")
    with pytest.raises(MediaError, match=r"afile/m\.npz: cannot create its folder .*afile"):
        check_output(tmp_path / "afile" / "m.npz")
    with pytest.raises(MediaError, match=r"is a folder; give a file name for the model file"):
        check_output(tmp_path, what="model file")
    with pytest.raises(FeatureError, match="afile/rep: cannot create the report folder"):
        writable_folder(tmp_path / "afile" / "rep", what="the report folder", error=FeatureError)
    with pytest.raises(MediaError, match=r"afile/deep/m\.npz: cannot create its folder .*afile' is a file"):
        check_output(tmp_path / "afile" / "deep" / "m.npz")
    # a missing folder that can be made is fine, and nothing is written (the atomic write makes it)
    assert check_output(tmp_path / "new" / "deep" / "m.npz") == tmp_path / "new" / "deep" / "m.npz"
    assert not (tmp_path / "new").exists()
    assert writable_folder(tmp_path / "made" / "here") == tmp_path / "made" / "here"
    assert (tmp_path / "made" / "here").is_dir()
    assert [p.name for p in (tmp_path / "made" / "here").iterdir()] == []  # the probe file is gone


def test_a_folder_no_file_can_be_made_in_is_refused_before_any_work(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # root passes os.access on any folder, read-only mounts and /sys included: the check makes a file instead
    if Path("/sys").is_dir():
        with pytest.raises(MediaError, match=r"/sys/m\.npz: its folder '/sys' is not writable"):
            check_output("/sys/m.npz")
    import tempfile

    def refuse(*args: object, **kwargs: object) -> None:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    with pytest.raises(MediaError, match=r"out\.csv: its folder .* is not writable \(Permission denied\)"):
        check_output(tmp_path / "out.csv")
    with pytest.raises(MediaError, match=r"cannot create its folder .* is not writable: Permission denied"):
        check_output(tmp_path / "new" / "out.csv")


def test_an_output_inside_a_folder_that_is_read_whole_is_refused(tmp_path: Path) -> None:
    feats = tmp_path / "feats"
    feats.mkdir()
    with pytest.raises(MediaError, match=r"may not go into the features folder"):
        check_output(feats / "sub" / ".." / "model.npz", outside={"features folder": feats})
    check_output(tmp_path / "model.npz", outside={"features folder": feats})


def test_write_json_is_atomic_and_refuses_nan_before_writing(tmp_path: Path) -> None:
    path = tmp_path / "r.json"
    write_json(path, {"a": [1, 2.5, None]})
    assert json.loads(path.read_text()) == {"a": [1, 2.5, None]} and path.read_text().endswith("\n")
    with pytest.raises(ValueError):
        write_json(path, {"a": float("nan")})
    assert json.loads(path.read_text()) == {"a": [1, 2.5, None]}, "the old file is kept whole"
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"], "no temporary file is left"
    write_json(path, {"a": float("nan")}, allow_nan=True, indent=None)
    assert path.read_text() == '{"a": NaN}\n'


def test_find_duplicates() -> None:
    assert find_duplicates(["a", "b", "a", "c", "b", "a"]) == ["a", "b"]
    assert find_duplicates([]) == [] and find_duplicates(("x", "y")) == []


def test_a_report_set_is_replaced_together_or_not_at_all(tmp_path: Path) -> None:
    names = ("report.json", "report.md", "fig.png")
    out = tmp_path / "report"
    out.mkdir()
    for name in names:
        (out / name).write_text("old")
    (out / "mine.txt").write_text("not a report file")

    def contents() -> dict[str, str]:
        return {p.name: p.read_text() for p in out.iterdir()}

    with pytest.raises(KeyboardInterrupt):  # interrupted half-way: the last report stays whole
        with replaced_together(out, names) as stage:
            (stage / "report.json").write_text("new")
            raise KeyboardInterrupt
    assert contents() == {**dict.fromkeys(names, "old"), "mine.txt": "not a report file"}
    with replaced_together(out, names) as stage:  # no figure this time: the old one goes with its report
        (stage / "report.json").write_text("new")
        (stage / "report.md").write_text("new")
    assert contents() == {"report.json": "new", "report.md": "new", "mine.txt": "not a report file"}
    with pytest.raises(ValueError, match="figure"):  # a failing figure loses nothing written before it
        with replaced_together(out, names) as stage:
            (stage / "report.json").write_text("newer")
            raise ValueError("figure")
    assert contents() == {"report.json": "newer", "mine.txt": "not a report file"}


def test_signals_wait_for_the_set_and_a_killed_runs_staging_folder_goes(tmp_path: Path) -> None:
    import os
    import signal

    from avlips.fileio import _host_tag
    from avlips.signals import signals_held

    reached = []
    with pytest.raises(KeyboardInterrupt):
        with signals_held():
            os.kill(os.getpid(), signal.SIGINT)  # delivered now, taken when the block ends
            reached.append("the end of the block")
    assert reached == ["the end of the block"]
    out = tmp_path / "report"
    dead = out / f".set.999999999-{_host_tag()}.abc123.tmp"  # a staging folder of a run killed by kill -9
    dead.mkdir(parents=True)
    (dead / "report.json").write_text("staged, never moved in")
    with replaced_together(out, ("report.json",)) as stage:
        (stage / "report.json").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGINT"])
def test_a_stop_whose_exception_was_swallowed_still_keeps_the_old_output(tmp_path: Path, signame: str) -> None:
    """A signal that lands where its exception is swallowed (a ctypes callback while numba compiles: train went on
    and replaced the model): the next atomic write is refused, and the old file stays."""
    import signal

    from avlips.fileio import atomic_path
    from avlips.signals import Terminated, sigterm_stops

    target = tmp_path / "model.npz"
    target.write_text("the old model")
    raised = Terminated if signame == "SIGTERM" else KeyboardInterrupt
    with pytest.raises(raised), sigterm_stops():
        try:
            signal.raise_signal(getattr(signal, signame))
        except KeyboardInterrupt:
            pass  # swallowed by a library
        with atomic_path(target) as tmp:
            tmp.write_text("a model trained on")
    assert target.read_text() == "the old model" and sorted(p.name for p in tmp_path.iterdir()) == ["model.npz"]
    with atomic_path(target) as tmp:  # outside the block an old stop holds nothing back
        tmp.write_text("new")
    assert target.read_text() == "new"


def test_a_full_disk_is_said_of_the_output(tmp_path: Path) -> None:
    """ENOSPC from a write into the temporary file (or with no file named) names the output the user asked for."""
    import errno

    from avlips.fileio import atomic_path

    target = tmp_path / "out.csv"
    with pytest.raises(OSError) as info, atomic_path(target) as tmp:
        tmp.write_text("a first block")
        raise OSError(errno.ENOSPC, "No space left on device")
    assert info.value.filename == str(target) and not target.exists()
    assert list(tmp_path.iterdir()) == []
    # an error that is not the output's (no file named, not a full disk) is left as it is
    with pytest.raises(OSError) as other, atomic_path(target) as tmp:
        raise BrokenPipeError(errno.EPIPE, "Broken pipe")
    assert other.value.filename is None
    # the rename onto a folder: said once, of the output
    (tmp_path / "dir.csv").mkdir()
    (tmp_path / "dir.csv" / "x").write_text("")
    with pytest.raises(OSError) as rename, atomic_path(tmp_path / "dir.csv") as tmp:
        tmp.write_text("rows")
    assert rename.value.filename == str(tmp_path / "dir.csv") and rename.value.filename2 is None


def test_what_is_no_file_to_read_is_said_as_what_it_is(tmp_path: Path) -> None:
    from avlips.errors import MediaError
    from avlips.fileio import not_a_file
    from avlips.media import read_audio

    (tmp_path / "a.wav").write_bytes(b"RIFF")
    os.mkfifo(tmp_path / "pipe.wav")
    assert not_a_file(tmp_path / "a.wav") is None
    assert not_a_file(tmp_path / "none.wav") == "no such file"
    assert not_a_file(tmp_path) == "a folder, not a file"
    for special in (tmp_path / "pipe.wav", Path("/dev/null")):
        assert not_a_file(special) == "not a regular file (a device, a pipe or a socket)"
    with pytest.raises(MediaError, match=r"^/dev/zero: not a regular file"):
        read_audio("/dev/zero")
    with pytest.raises(MediaError, match=rf"^{re.escape(str(tmp_path))}: a folder, not a file"):
        read_audio(tmp_path)
