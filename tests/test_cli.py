from __future__ import annotations

import argparse
import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from avlips import __version__
from avlips.cli import SEED_MAX, build_parser, main
from avlips.errors import AvlipsError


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


# ------------------------------------------------------------------------------ bad numbers: argparse, one line


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "feats", "-o", "m.npz", "--seed", "-1"],
        ["evaluate", "feats", "-o", "rep", "--seed", "-1"],
        ["synth-corpus", "-o", "syn", "--seed", "-1"],
        ["demo", "--seed", "-1"],
        ["demo", "--seed", str(2**32)],
        ["animate", "m.npz", "--audio", "a.wav", "-o", "o.mp4", "--fps", "inf"],
        ["animate", "m.npz", "--audio", "a.wav", "-o", "o.mp4", "--fps", "1e9"],
        ["animate", "m.npz", "--audio", "a.wav", "-o", "o.mp4", "--fps", "nan"],
        ["animate", "m.npz", "--audio", "a.wav", "-o", "o.mp4", "--fps", "0"],
        ["live", "m.npz", "--audio", "a.wav", "-o", "o.csv", "--lookahead-ms", "1e9"],
        ["live", "m.npz", "--audio", "a.wav", "-o", "o.csv", "--past-ms", "1e9"],
        ["live", "m.npz", "--audio", "a.wav", "-o", "o.csv", "--past-ms", "-5"],
        ["live", "m.npz", "--audio", "a.wav", "-o", "o.csv", "--chunk-ms", "0"],
        ["live", "m.npz", "--audio", "a.wav", "-o", "o.csv", "--video-delay-ms", "inf"],
    ],
)
def test_out_of_range_numbers_are_usage_errors_of_one_line(
    argv: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith(f"avlips {argv[0]}: error: argument")
    assert not list(tmp_path.iterdir()), "nothing is written"


def test_the_documented_ranges_are_the_ones_checked(capsys: pytest.CaptureFixture[str]) -> None:
    from avlips.export import MAX_FPS, MIN_FPS
    from avlips.streaming.live import LIMITS_MS

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {
        (cmd, opt): action.help
        for cmd, p in sub.choices.items()
        for action in p._actions
        for opt in action.option_strings
    }
    assert f"{MIN_FPS:g} to {MAX_FPS:g}" in str(helps[("animate", "--fps")])
    for name, (low, high) in LIMITS_MS.items():
        text = str(helps[("live", "--" + name.replace("_", "-"))])
        assert f"{low:g} to {high:g}" in text or f"above {low:g} and at most {high:g}" in text, name
    assert "2**32-1" in str(helps[("train", "--seed")]) and SEED_MAX == 2**32 - 1


def test_the_api_refuses_the_same_numbers_with_its_own_error(tmp_path: Path) -> None:
    from avlips.animate import animate
    from avlips.demo import run_demo
    from avlips.streaming.live import run_live

    for fps in (float("inf"), 1e9, float("nan")):
        with pytest.raises(AvlipsError, match="frame rate"):
            animate(tmp_path / "m.npz", audio=tmp_path / "a.wav", output=tmp_path / "o.csv", fps=fps)
    for key in ("lookahead_ms", "past_ms", "video_delay_ms"):
        with pytest.raises(AvlipsError, match=f"--{key.replace('_', '-')} must be"):
            run_live(tmp_path / "m.npz", tmp_path / "a.wav", **{key: 1e9})  # type: ignore[arg-type]
    with pytest.raises(AvlipsError, match="seed"):
        run_demo(tmp_path / "demo", seed=-1)
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------------- outputs: refused before any work is done


@pytest.fixture
def junk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A folder with a 'model' and 'media' that are never read: outputs are checked before the inputs are opened."""
    monkeypatch.chdir(tmp_path)
    for name in ("model.npz", "speech.wav", "face.mp4", "portrait.png"):
        (tmp_path / name).write_bytes(b"precious " + name.encode())
    (tmp_path / "link.npz").symlink_to("model.npz")
    os.link(tmp_path / "speech.wav", tmp_path / "hardlink.mp4")
    (tmp_path / "feats").mkdir()
    (tmp_path / "feats" / "a.npz").write_bytes(b"precious feature file")
    (tmp_path / "afile").write_text("a file, not a folder")
    return tmp_path


def _contents(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["animate", "model.npz", "--audio", "speech.wav", "-o", "model.npz"], "would overwrite the model"),
        (["animate", "model.npz", "--audio", "speech.wav", "-o", "./link.npz"], "would overwrite the model"),
        (["animate", "link.npz", "--audio", "speech.wav", "-o", "feats/../model.npz"], "would overwrite the model"),
        (
            ["animate", "model.npz", "--audio", "face.mp4", "--video", "face.mp4", "-o", "face.mp4"],
            "would overwrite the audio",
        ),
        (["animate", "model.npz", "--audio", "speech.wav", "-o", "hardlink.mp4"], "would overwrite the audio"),
        (
            ["animate", "model.npz", "--audio", "speech.wav", "--avatar", "portrait.png", "-o", "portrait.png"],
            "unknown trajectory format '.png'; use one of .csv, .tsv, .json, .npz, or .mp4",
        ),
        (["live", "model.npz", "--audio", "speech.wav", "-o", "model.npz"], "would overwrite the model"),
        (["live", "model.npz", "--audio", "speech.wav", "-o", "afile/x.csv"], "afile/x.csv: cannot create its folder"),
        (["train", "feats", "-o", "feats/a.npz"], "may not go into the features folder"),
        (["train", "feats", "-o", "feats/sub/model.npz"], "may not go into the features folder"),
        (["train", "feats", "-o", "afile/model.npz"], "afile/model.npz: cannot create its folder"),
        (["train", "feats", "-o", "feats"], "feats: is a folder"),
        (["evaluate", "feats", "-o", "afile/rep"], "afile/rep: cannot create the report folder"),
        (["evaluate", "feats", "-o", "rep", "--other", "missing.mpg"], "missing.mpg: no such file or folder"),
    ],
)
def test_an_output_that_is_an_input_or_cannot_be_written_is_refused_first(
    junk: Path, argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    before = _contents(junk)
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("avlips: error: ") and message in err[0], err
    assert _contents(junk) == before, "nothing is overwritten or written"
    assert sorted(p.name for p in junk.iterdir()) == sorted(
        ["model.npz", "speech.wav", "face.mp4", "portrait.png", "link.npz", "hardlink.mp4", "feats", "afile"]
    ), "no folder is made"


def test_a_report_file_taken_by_a_folder_is_refused_before_the_folds(
    junk: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (junk / "rep" / "report.md").mkdir(parents=True)
    assert main(["evaluate", "no-such-features", "-o", "rep"]) == 1  # the features are not even looked at
    assert "rep/report.md: is a folder" in capsys.readouterr().err


# -------------------------------------------------------------------------------------- quiet and JSON progress


def test_json_progress_ends_with_a_failure_event_and_nothing_else(
    junk: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["animate", "model.npz", "--audio", "speech.wav", "-o", "model.npz", "--progress", "json"]) == 1
    events = [json.loads(line) for line in capsys.readouterr().err.splitlines()]
    assert events[0] == {"type": "start", "command": "animate", "version": __version__}
    assert events[-1]["type"] == "failure" and "would overwrite the model" in events[-1]["reason"]
    assert len(events) == 2
    assert "AVLIPS_PROGRESS" not in os.environ, "the style does not outlive the command"


def test_quiet_errors_are_still_printed(junk: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["live", "model.npz", "--audio", "speech.wav", "-o", "model.npz", "-q"]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith("avlips: error: ")


# ------------------------------------------------- the commands on a small generated corpus, stderr not a terminal


def _avlips(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "avlips.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Three generated clips, their features and a small model, made by the commands themselves."""
    root = tmp_path_factory.mktemp("cli-synth")
    assert main(["synth-corpus", "-o", str(root / "corpus"), "--utterances", "3", "-q"]) == 0
    extract = _avlips("extract", str(root / "corpus"), "-o", str(root / "feats"))
    assert extract.returncode == 0, extract.stderr
    model = root / "model.npz"
    assert (
        main(
            [
                "train",
                str(root / "feats"),
                "-o",
                str(model),
                "--mixtures",
                "2",
                "--criterion",
                "ml",
                "--max-iter",
                "5",
                "-q",
            ]
        )
        == 0
    )
    (root / "extract.err").write_text(extract.stderr)
    return {
        "root": root,
        "model": model,
        "clip": sorted((root / "corpus").glob("*.mp4"))[0],
        "extract_err": root / "extract.err",
    }


@pytest.mark.slow
def test_no_native_log_line_reaches_stderr_of_extract(synthetic: dict[str, Path]) -> None:
    err = synthetic["extract_err"].read_text()
    assert "TensorFlow Lite" not in err and "inference_feedback_manager" not in err and "absl" not in err, err


@pytest.mark.slow
def test_quiet_prints_nothing_and_json_progress_is_json_only(synthetic: dict[str, Path], tmp_path: Path) -> None:
    model, clip = synthetic["model"], synthetic["clip"]
    quiet = _avlips(
        "animate", str(model), "--audio", str(clip), "--video", str(clip), "-o", str(tmp_path / "q.mp4"), "-q"
    )
    assert quiet.returncode == 0 and quiet.stdout == "" and quiet.stderr == "", quiet.stderr
    run = _avlips(
        "animate",
        str(model),
        "--audio",
        str(clip),
        "--video",
        str(clip),
        "-o",
        str(tmp_path / "j.mp4"),
        "--progress",
        "json",
    )
    assert run.returncode == 0, run.stderr
    events = [json.loads(line) for line in run.stderr.splitlines()]  # every line is one JSON object
    assert events[0]["type"] == "start" and events[-1] == {"type": "done"}
    render = [e for e in events if e["type"] == "progress" and e["stage"] == "render"]
    assert render[0]["done"] == 0 and render[-1]["done"] == render[-1]["total"] > 0
    train = _avlips(
        "train",
        str(synthetic["root"] / "feats"),
        "-o",
        str(tmp_path / "m.npz"),
        "--mixtures",
        "2",
        "--criterion",
        "ml",
        "--max-iter",
        "3",
        "--progress",
        "json",
    )
    events = [json.loads(line) for line in train.stderr.splitlines()]
    assert any(e["type"] == "log" and e["message"].startswith("EM iteration 3") for e in events)
    assert any(e["type"] == "progress" and e["stage"] == "EM" for e in events) and events[-1] == {"type": "done"}
    # where stdout carries the output (-o -), the commands' summaries go to stderr: JSON there too
    for command, first_words in (("animate", "wrote standard output"), ("live", "streamed ")):
        run = _avlips(command, str(model), "--audio", str(clip), "-o", "-", "--format", "pca", "--progress", "json")
        assert run.returncode == 0 and run.stdout.startswith("frame,time,pca_0"), run.stderr
        events = [json.loads(line) for line in run.stderr.splitlines()]  # every line is one JSON object
        logs = [e["message"] for e in events if e["type"] == "log"]
        assert any(m.startswith(first_words) for m in logs), logs  # the summary, as log events
        assert events[-1] == {"type": "done"}, command


@pytest.mark.slow
def test_8_khz_speech_is_noted_by_animate_and_live(synthetic: dict[str, Path], tmp_path: Path) -> None:
    from avlips.media import Audio, read_audio, resample_audio, write_audio

    sound = read_audio(synthetic["clip"])
    low = tmp_path / "phone.wav"
    write_audio(low, Audio(resample_audio(sound.samples, sound.sample_rate, 8000), 8000))
    for argv in (
        ["animate", str(synthetic["model"]), "--audio", str(low), "-o", str(tmp_path / "a.csv")],
        ["live", str(synthetic["model"]), "--audio", str(low), "-o", str(tmp_path / "l.csv")],
    ):
        run = _avlips(*argv)
        assert run.returncode == 0, run.stderr
        assert "avlips: note: " in run.stderr and "8000 Hz" in run.stderr and "16000 Hz" in run.stderr, run.stderr
        assert _avlips(*argv, "-q").stderr == "", "a note is no error: -q hides it"


def test_a_data_output_imports_no_renderer_numba_or_progress_bar(synthetic: dict[str, Path], tmp_path: Path) -> None:
    # start-up (issue 14): `animate -o out.csv` pays for what it uses only (benchmarks/startup.py times it)
    code = (
        "import sys; from avlips.cli import main; status = main(sys.argv[1:]);"
        "print(sorted(m for m in ('numba', 'cv2', 'tqdm', 'scipy.fft', 'scipy.ndimage', 'scipy.sparse', 'mediapipe',"
        " 'sklearn', 'avlips.render', 'avlips.model.kernels') if m in sys.modules)); sys.exit(status)"
    )
    out = tmp_path / "a.csv"
    args = ["animate", str(synthetic["model"]), "--audio", str(synthetic["clip"]), "-o", str(out), "-q"]
    done = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]" and out.stat().st_size > 0


def test_sigterm_stops_a_command_as_ctrl_c_does(tmp_path: Path) -> None:
    """SIGTERM (a service manager's stop, `kill`) unwinds as Ctrl-C: the command says so, exits 143, and leaves no
    temporary file behind."""
    import signal
    import time

    out = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "avlips.cli", "demo", "-o", str(out), "--progress", "json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    assert proc.stderr is not None
    started = time.monotonic()
    for line in proc.stderr:  # until the demo is at work (its first progress event after the start)
        if '"type": "progress"' in line or time.monotonic() - started > 120:
            break
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert '"type": "failure", "reason": "terminated"' in err
    assert not list(tmp_path.glob("**/*.tmp")), list(tmp_path.glob("**/*"))


def test_a_command_that_went_on_after_a_swallowed_stop_does_not_pass_for_finished(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The signal landed where a library swallowed its exception (numba compiling) and the command carried on: it
    still ends as stopped (143 / 130), not with status 0."""
    import signal

    import avlips.cli as cli

    for signame, status, word in (("SIGTERM", 143, "terminated"), ("SIGINT", 130, "interrupted")):

        def carried_on(args: argparse.Namespace, signame: str = signame) -> int:
            try:
                signal.raise_signal(getattr(signal, signame))
            except KeyboardInterrupt:
                pass
            return 0

        monkeypatch.setattr(cli, "_run_score", carried_on)
        assert cli.main(["score", str(tmp_path / "m.npz"), str(tmp_path), "-o", str(tmp_path / "r")]) == status
        assert capsys.readouterr().err.strip() == f"avlips: {word}"


def test_an_interrupted_extract_ends_with_one_failure_event(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """With --progress json the stream ends with exactly one done or failure event, the extract's own stop too."""
    import avlips.corpus as corpus
    from avlips.cli import main

    def stopped(*args: object, **kwargs: object) -> None:
        summary = corpus.ExtractSummary([], tmp_path / "out" / "manifest.json", 1.0, 1, {}, {}, [], True, 3)
        raise corpus.ExtractInterrupted(summary, terminated=True)

    monkeypatch.setattr(corpus, "extract_corpus", stopped)
    assert main(["extract", str(tmp_path), "-o", str(tmp_path / "out"), "--progress", "json"]) == 143
    events = [json.loads(line) for line in capsys.readouterr().err.splitlines()]
    finals = [e for e in events if e["type"] in ("done", "failure")]
    assert finals == [{"type": "failure", "reason": "terminated"}] and events[-1] == finals[0], events
    assert any(e["type"] == "log" and "run the same command to go on" in e["message"] for e in events)
