from __future__ import annotations

import subprocess
import sys

from avlips import __version__
from avlips.cli import main


def test_version_and_help() -> None:
    out = subprocess.run([sys.executable, "-m", "avlips.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and __version__ in out.stdout
    out = subprocess.run([sys.executable, "-m", "avlips.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "demo" in out.stdout


def test_no_command_is_a_usage_error() -> None:
    assert main([]) == 2
