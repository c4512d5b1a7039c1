"""Progress styles (bar, plain periodic lines, JSON events), messages beside them, and the filter of native logs."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator

import numpy as np
import pytest

from avlips import progress as prog


@pytest.fixture(autouse=True)
def _style(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each test starts in the default style, and what set_style puts in the environment is undone after it."""
    monkeypatch.setenv(prog.ENV, "auto")
    monkeypatch.delenv(prog.ENV)


def test_plain_lines_every_tenth_when_stderr_is_no_terminal(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(prog, "PLAIN_DELAY", 0.0)
    assert list(prog.progress(range(100), desc="EM", unit="it")) == list(range(100))
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(",")[0] for line in lines] == [f"EM {k}/100 it ({k}%)" for k in range(10, 101, 10)]
    assert all(line.endswith(" s") and "\r" not in line for line in lines)


def test_plain_lines_every_few_seconds_without_a_total_and_where_a_loop_stops(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(prog, "PLAIN_DELAY", 0.0)
    monkeypatch.setattr(prog, "PLAIN_SECONDS", 0.05)

    def slow() -> Iterator[int]:
        for i in range(4):
            time.sleep(0.06)
            yield i

    list(prog.progress(slow(), desc="extract", unit="utt"))
    assert [line.split(",")[0] for line in capsys.readouterr().err.splitlines()] == [
        f"extract {k} utt" for k in (1, 2, 3, 4)
    ]
    for i in prog.progress(range(100), desc="EM", unit="it"):  # EM that converges after 37 iterations
        if i == 37:
            break
    assert capsys.readouterr().err.splitlines()[-1].startswith("EM 37/100 it (37%)")


def test_a_quick_loop_prints_no_plain_lines(capsys: pytest.CaptureFixture[str]) -> None:
    list(prog.progress(range(1000), desc="fast"))
    assert capsys.readouterr().err == ""


def test_json_events_are_one_object_per_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(prog, "JSON_MIN_SECONDS", 0.0)
    prog.set_style("json")
    assert os.environ[prog.ENV] == "json", "worker processes inherit the style"
    list(prog.progress(range(200), desc="render", unit="frame"))
    prog.message("EM iteration 3: mean log-likelihood -1.5")
    prog.emit("failure", reason="x.mp4: no face")
    events = [json.loads(line) for line in capsys.readouterr().err.splitlines()]
    steps = [e for e in events if e["type"] == "progress"]
    assert steps[0] == {
        "type": "progress",
        "stage": "render",
        "done": 0,
        "total": 200,
        "unit": "frame",
        "elapsed": steps[0]["elapsed"],
    }
    assert [e["done"] for e in steps] == [0, *range(2, 201, 2)], "one per percent"
    assert events[-2] == {"type": "log", "level": "info", "message": "EM iteration 3: mean log-likelihood -1.5"}
    assert events[-1] == {"type": "failure", "reason": "x.mp4: no face"}
    with pytest.raises(ValueError, match="unknown progress style"):
        prog.set_style("fancy")


def test_quiet_and_none_show_nothing(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(prog, "PLAIN_DELAY", 0.0)
    for style in ("auto", "json"):
        prog.set_style(style)
        list(prog.progress(range(50), desc="EM", quiet=True))
    prog.set_style("none")
    list(prog.progress(range(50), desc="EM"))
    prog.message("hidden")
    prog.emit("done")
    assert capsys.readouterr().err == ""


def test_messages_go_to_stderr_in_the_auto_style(capsys: pytest.CaptureFixture[str]) -> None:
    prog.message("EM iteration 1: mean log-likelihood -2")
    prog.emit("done")  # events are for the json style only
    assert capsys.readouterr().err == "EM iteration 1: mean log-likelihood -2\n"


NATIVE_NOISE = [
    b"INFO: Created TensorFlow Lite XNNPACK delegate for CPU.\n",
    b"WARNING: All log messages before absl::InitializeLog() is called are written to STDERR\n",
    b"W0000 00:00:1797322110.386930    4791 inference_feedback_manager.cc:114] Feedback manager requires a model "
    b"with a single signature inference. Disabling support for feedback tensors.\n",
    b"I0000 00:00:1797322110.386930    4791 gl_context.cc:357] GL version: 2.1\n",
]


def test_native_log_lines_are_dropped_and_everything_else_kept_in_order(capfd: pytest.CaptureFixture[str]) -> None:
    filt = prog.NativeLogFilter()
    filt.acquire()
    filt.acquire()  # holds nest
    assert filt.active
    os.write(2, b"before\n")
    for line in NATIVE_NOISE:
        os.write(2, line)
    os.write(2, b"INFO: Created TensorFlow Lite")  # TFLite writes its line in pieces
    time.sleep(0.01)
    os.write(2, b" XNNPACK delegate for CPU.")
    os.write(2, b"\n")
    os.write(2, b"E0000 00:00:1.0  1 graph.cc:1] a real error\n")
    os.write(2, b"\rEM  40%|####      |")  # a bar's update: no newline, shown at once
    filt.release()
    assert filt.active, "still held once"
    os.write(2, b"\n")
    filt.release()
    assert not filt.active
    os.write(2, b"after\n")
    assert capfd.readouterr().err == (
        "before\nE0000 00:00:1.0  1 graph.cc:1] a real error\n\rEM  40%|####      |\nafter\n"
    )


def test_a_face_tracker_says_nothing_on_stderr(capfd: pytest.CaptureFixture[str]) -> None:
    """MediaPipe's TFLite and absl lines (at creation, after a reset, at close) never reach stderr."""
    from skimage.data import astronaut

    from avlips.features.face import FaceTracker

    face = np.ascontiguousarray(astronaut()[:300, 100:400])
    capfd.readouterr()
    with FaceTracker() as tracker:
        assert tracker.process(face) is not None
        tracker.reset()
        tracker.process(face)
        os.write(2, b"kept\n")
    err = capfd.readouterr().err
    assert "kept\n" in err
    assert "TensorFlow Lite" not in err and "inference_feedback_manager" not in err and "absl" not in err, err
    assert not prog.NATIVE_LOGS.active


def test_python_writes_to_stderr_stay_in_order_with_stdout_while_the_filter_is_held() -> None:
    """sys.stderr bypasses the filter's pipe (only native writes take it): a bar never lands after the summary."""
    import subprocess
    import sys

    code = (
        "import os, sys\n"
        "from avlips.progress import NATIVE_LOGS\n"
        "NATIVE_LOGS.acquire()\n"
        "for i in range(50):\n"
        "    print(f'out {i}', flush=True)\n"
        "    sys.stderr.write(f'err {i}\\n')\n"
        "    os.write(2, b'W0000 00:00:1797322110.386930    4791 x.cc:1] native noise\\n')\n"
        "NATIVE_LOGS.release()\n"
        "print('end', flush=True)\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=60
    )
    expected = [line for i in range(50) for line in (f"out {i}", f"err {i}")] + ["end"]
    assert run.stdout.splitlines() == expected
