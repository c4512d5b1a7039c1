from __future__ import annotations

import errno
import subprocess
import sys

import pytest

from avlips import __version__
from avlips.cli import main


def test_version_and_help() -> None:
    out = subprocess.run([sys.executable, "-m", "avlips.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and __version__ in out.stdout
    out = subprocess.run([sys.executable, "-m", "avlips.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "demo" in out.stdout


def test_no_command_is_a_usage_error() -> None:
    assert main([]) == 2


def test_an_os_error_is_one_line_naming_the_file(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A write the API did not foresee (e.g. a model saved under a file) ends in one line, not a traceback."""
    import avlips.demo

    def fail(*args: object, **kwargs: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device", "out/model.npz")

    monkeypatch.setattr(avlips.demo, "run_demo", fail)
    assert main(["demo", "-o", "out", "-q"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["avlips: error: out/model.npz: No space left on device"]


def test_help_lists_the_commands_in_the_order_a_new_user_runs_them(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    lines = [line.split()[0] for line in out.splitlines() if line.startswith("    ") and line.split()]
    pipeline = [c for c in lines if c in ("extract", "train", "animate", "live")]
    assert pipeline == ["extract", "train", "animate", "live"]
