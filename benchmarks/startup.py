"""Start-up of the avlips commands beside ``python -c "import numpy, scipy.linalg"`` on the same machine.

    .venv/bin/python benchmarks/startup.py MODEL [--clip CLIP] [--runs 5]

Each command runs ``--runs`` times in a fresh process (after one untimed warm-up run of each, so that every
command reads warm files and numba's cache); the table gives the median wall time and its ratio to the baseline's
median, measured interleaved with them (baseline, then each command, per round), so that the machine's load moves
both alike. ``serve`` is timed to its "serving" line (model loaded, avatar tracked, listening), then stopped.
The goal of issue 14: ``animate MODEL --audio CLIP -o out.csv`` at most 2x the baseline.

Bytecode: the avlips package's ``.pyc`` files are written first (``compileall``), the state of an install by pip
and of an editable install after its first run. Where ``PYTHONDONTWRITEBYTECODE=1`` is set (this project's machines)
and nothing compiled them, every command compiles avlips's modules from source, about 0.06 s more;
``--no-bytecode`` measures that case (it removes the package's ``__pycache__`` folders and runs every command with
``PYTHONDONTWRITEBYTECODE=1``).
"""

from __future__ import annotations

import argparse
import compileall
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _default_clip() -> Path:
    data = Path(os.environ.get("AVLIPS_DATA", ROOT.parent / "shared" / "data"))
    clips = sorted((data / "grid" / "s1" / "video").glob("*.mpg"))
    if not clips:
        raise SystemExit(f"no GRID clip under {data}; give --clip")
    return clips[0]


def _run(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}): {done.stderr.strip()[-2000:]}")
    return elapsed


def _serve_ready(cmd: list[str]) -> float:
    """Seconds until the server prints its "serving" line; then it is stopped (SIGINT)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        elapsed = time.perf_counter() - t0
        if not line.startswith("serving"):
            raise SystemExit(f"serve did not start: {line!r}")
        return elapsed
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", help="a trained model file")
    p.add_argument("--clip", type=Path, default=None, help="driving speech (default: the first GRID s1 clip)")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--no-bytecode", action="store_true", help="compile avlips from source in every run")
    args = p.parse_args()
    package = Path(__import__("avlips").__file__).parent
    if args.no_bytecode:  # (numpy's and scipy's bytecode, compiled by pip, is read either way)
        os.environ["PYTHONDONTWRITEBYTECODE"] = "1"
        for cache in package.rglob("__pycache__"):
            shutil.rmtree(cache)
    elif not compileall.compile_dir(package, quiet=1):
        raise SystemExit(f"could not compile the bytecode of {package}")
    clip = args.clip or _default_clip()
    avlips = str(BIN / "avlips")
    tmp = Path(tempfile.mkdtemp())
    commands: dict[str, tuple[str, list[str]]] = {
        "baseline": ("run", [sys.executable, "-c", "import numpy, scipy.linalg"]),
        "avlips --version": ("run", [avlips, "--version"]),
        "import avlips.animate": ("run", [sys.executable, "-c", "import avlips.animate"]),
        "animate MODEL --audio CLIP -o out.csv": (
            "run",
            [avlips, "animate", args.model, "--audio", str(clip), "-o", str(tmp / "animate.csv"), "-q"],
        ),  # fmt: skip
        "live MODEL --audio CLIP -o out.csv": (
            "run",
            [avlips, "live", args.model, "--audio", str(clip), "-o", str(tmp / "live.csv"), "-q"],
        ),  # fmt: skip
        "serve MODEL (to listening)": ("serve", [avlips, "serve", args.model, "--port", "0"]),
    }
    times: dict[str, list[float]] = {name: [] for name in commands}
    for kind, cmd in commands.values():  # warm-up: files in the page cache, numba's cache written
        (_serve_ready if kind == "serve" else _run)(cmd)
    for _ in range(args.runs):
        for name, (kind, cmd) in commands.items():
            times[name].append((_serve_ready if kind == "serve" else _run)(cmd))
    load = os.getloadavg()[0]
    base = sorted(times["baseline"])[len(times["baseline"]) // 2]
    code = "compiled from source each run" if args.no_bytecode else "bytecode compiled"
    print(f"start-up, median of {args.runs} runs (load average {load:.1f}; {clip.name}, {Path(args.model).name}; "
          f"avlips {code})")  # fmt: skip
    print(f"{'command':45s} {'median s':>9s} {'min s':>7s} {'x baseline':>11s}")
    for name, ts in times.items():
        med = sorted(ts)[len(ts) // 2]
        print(f"{name:45s} {med:9.3f} {min(ts):7.3f} {med / base:11.2f}")


if __name__ == "__main__":
    main()
