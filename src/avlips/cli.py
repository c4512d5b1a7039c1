"""The ``avlips`` command: parses arguments, calls the Python API, prints. It holds no logic of its own.

Each subcommand has a ``_add_<name>`` function that declares its arguments and a ``_run_<name>`` function that calls
the API. Errors of :mod:`avlips.errors` and operating-system errors (a file that cannot be read or written) become
one line on stderr and exit status 1; 2 is a usage error (a bad argument: argparse's message).

Every command takes ``-q`` (errors only: no progress, notes, summaries or warnings) and ``--progress`` (``auto``:
a bar on a terminal, else a plain line every 10 % or 5 s; ``json``: one JSON object per line on stderr, ending with
``{"type": "done"}`` or ``{"type": "failure", "reason": ...}``; ``none``); see :mod:`avlips.progress`.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import warnings
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TypeVar

from avlips import __version__
from avlips.errors import AvlipsError, OptionsError
from avlips.formats import LIVE_FORMATS, OUTPUT_FORMATS, check_extended_shapes
from avlips.model.gv import GV_METHODS
from avlips.modes import MODES

Handler = Callable[[argparse.Namespace], int]

#: The converter ``avlips train`` gives a model unless told otherwise (the winner of the open protocol, README).
DEFAULT_CONVERTER = "neural"


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "-q", "--quiet", action="store_true", help="print errors only: no progress, notes, warnings or summaries"
    )
    p.add_argument(
        "--progress",
        choices=("auto", "json", "none"),
        default="auto",
        help="progress on stderr: auto (a bar on a terminal, else a line every 10%% or 5 s), json (one "
        "JSON object per line, for programs: progress, log, done or failure), none (default: auto)",
    )


def _avatar_options(p: argparse.ArgumentParser) -> None:
    """The avatar formats' options of ``animate`` and ``live``."""
    p.add_argument(
        "--extended-shapes",
        metavar="SHAPES",
        type=_extended_shapes,
        help="rhubarb formats: the extended mouth shapes to use, as Rhubarb's option (default: GHX)",
    )
    p.add_argument(
        "--rig",
        metavar="HEAD",
        help="--format gltf: a .glb/.gltf head with ARKit-named morph targets; OUT is that head with the animation",
    )


T = TypeVar("T")

#: Seeds numpy and scikit-learn accept (``random_state`` is a 32-bit unsigned integer there).
SEED_MAX = 2**32 - 1


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"must be an integer from 0 to {SEED_MAX}, got {text!r}")
    return value


def _fps(text: str) -> float:
    from avlips.export import MAX_FPS, MIN_FPS, check_fps

    try:
        return check_fps(float(text))
    except (ValueError, AvlipsError):
        raise argparse.ArgumentTypeError(
            f"must be a frame rate from {MIN_FPS:g} to {MAX_FPS:g}, got {text!r}"
        ) from None


def _milliseconds(name: str) -> Callable[[str], float]:
    """An argparse type for the live setting ``name``: a finite number of ms in ``streaming.live.LIMITS_MS``."""

    def parse(text: str) -> float:
        from avlips.streaming.live import setting_error

        try:
            value = float(text)
        except ValueError:
            value = math.nan
        problem = setting_error(name, value)
        if problem is not None:
            raise argparse.ArgumentTypeError(f"{problem}, got {text!r}")
        return value

    parse.__name__ = "milliseconds"  # what argparse names in "invalid milliseconds value"
    return parse


def _say(args: argparse.Namespace, text: str) -> None:
    """A progress message on stderr (not with -q): it does not break a progress bar, and is a log event in json."""
    if not args.quiet:
        from avlips.progress import message

        message(text)


def _line(text: str, *, stderr: bool, level: str = "info") -> None:
    """A command's own line of text: on stdout, or on stderr where stdout carries the output or the line is a
    warning; on stderr it is a log event with ``--progress json``, as every stderr line then is."""
    from avlips import progress

    if stderr and progress.style() == "json":
        for part in text.splitlines():
            progress.emit("log", level=level, message=part)
    else:
        print(text, file=sys.stderr if stderr else sys.stdout, flush=True)


def _note(args: argparse.Namespace, text: str) -> None:
    """A note for the user on stderr (not with -q)."""
    if not args.quiet:
        from avlips.progress import emit, message, style

        if style() == "json":
            emit("log", level="note", message=text)
        else:
            message(f"avlips: note: {text}")


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the built-in demo on generated data (no data of your own needed)")
    p.add_argument("-o", "--output", default="demo-out", help="folder for the demo's files (default: demo-out)")
    p.add_argument("--seed", type=_seed, default=0, help="random seed, 0 to 2**32-1 (default: 0)")
    _common(p)
    p.set_defaults(handler=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from avlips.demo import run_demo

    run_demo(args.output, seed=args.seed, quiet=args.quiet)
    return 0


def _int_in(lo: int, hi: int | None, what: str) -> Callable[[str], int]:
    """An argparse type: an integer in ``[lo, hi]`` (no upper bound when ``hi`` is None), else "must be WHAT"."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = lo - 1
        if value < lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    return parse


_positive_int = _int_in(1, None, "a positive integer")
_non_negative_int = _int_in(0, None, "an integer >= 0")
_crf = _int_in(0, 51, "an integer from 0 to 51")
_port = _int_in(0, 65535, "a port number from 0 (any free port) to 65535")


def _add_extract(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "extract",
        help="extract MFCC, AU and mouth-crop features of every recording of a folder into cached feature files",
    )
    p.add_argument("corpus_dir", metavar="CORPUS_DIR", help="folder searched recursively for videos (+ .wav/.flac)")
    p.add_argument("-o", "--output", required=True, metavar="FEATURES_DIR", help="folder for the feature files")
    p.add_argument(
        "-j", "--jobs", type=_positive_int, default=1, help="worker processes (default: 1; at most one per core)"
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="fail a recording whose video has damaged frames (by default they are left out, with a warning)",
    )

    def mouth_scale(text: str) -> int | str:
        if text == "auto":
            return "auto"
        return _int_in(1, 4, "auto or an integer from 1 to 4")(text)

    p.add_argument(
        "--mouth-scale",
        type=mouth_scale,
        default="auto",
        metavar="auto|1|2|3|4",
        help="also cut each mouth at K times the 80x48 crop for the samples renderer (HD video: sharper rendered "
        "mouths); auto (default): K = the video's frame pixels per crop pixel, rounded, 2 to 4, when at least "
        "1.25 (GRID's 360x288 video: 0.76, none); 1: none",
    )
    _common(p)
    p.set_defaults(handler=_run_extract)


def _run_extract(args: argparse.Namespace) -> int:
    from avlips.corpus import ExtractInterrupted, ExtractSummary, extract_corpus

    def show(summary: ExtractSummary) -> None:
        # failures always; warnings (damaged frames left out) and notes unless quiet; then the counts
        *lines, counts = summary.report().splitlines()
        for line in lines:
            if line.startswith("failed:") or not args.quiet:
                level = "note" if line.startswith("note:") else "warning"
                _line(f"avlips: {line}", stderr=True, level=level)
        if not args.quiet or not summary.ok:
            _line(counts, stderr=not summary.ok, level="warning")

    try:
        summary = extract_corpus(
            args.corpus_dir, args.output, jobs=args.jobs, quiet=args.quiet, strict=args.strict,
            mouth_scale=args.mouth_scale,
        )  # fmt: skip
    except ExtractInterrupted as stop:
        show(stop.summary)
        why = "terminated" if stop.terminated else "interrupted"
        # (a log line: the command's one final event, the failure, comes from main)
        _line(f"avlips: {why}; the manifest lists the recordings done: run the same command to go on", stderr=True,
              level="warning")  # fmt: skip
        return 143 if stop.terminated else 130
    show(summary)
    return 0 if summary.ok else 1


def _add_animate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "animate",
        help="animate lips from speech (and a face video's lip AUs) with a trained model",
        description="Render the model's lips for SPEECH into a face video or a portrait (OUT .mp4), or write the "
        "trajectory per frame (OUT .csv, .tsv, .json; .npz for everything).",
    )
    p.add_argument("model", help="trained model file (from avlips train)")
    p.add_argument("--audio", required=True, metavar="SPEECH", help="driving speech: any file with an audio track")
    p.add_argument(
        "--video",
        metavar="FACE_VIDEO",
        help="the speaker's face video: its AUs drive the conversion "
        "(speech+au by default) and its frames are the target",
    )
    p.add_argument(
        "--avatar",
        metavar="PORTRAIT",
        help="without --video: a portrait image to animate (default: the "
        "model's face of its speaker, else a built-in portrait)",
    )
    p.add_argument("--mode", choices=MODES, help="input streams (default: speech+au with --video, speech without)")
    p.add_argument(
        "--converter",
        choices=("neural", "gmm"),
        help="the converter: neural or gmm (the paper's joint GMM); default: the model's",
    )
    p.add_argument(
        "--sequence",
        choices=("map", "soft"),
        default="map",
        help="the GMM's mixture sequence: map (Eq. 4, the paper's) or soft (posterior-weighted)",
    )
    _gv_option(p)
    p.add_argument("--side-by-side", action="store_true", help="video: original | converted, for review")
    p.add_argument(
        "--renderer",
        choices=("samples", "pca"),
        help="video: samples (real mouth crops of the model's speaker, selected along the trajectory) or pca (the "
        "eigenlips reconstruction); default: samples when the model holds its sample library, else pca",
    )
    p.add_argument("--crf", type=_crf, help="video: H.264 quality, 0 (lossless) to 51 (default: 18)")
    p.add_argument("--fps", type=_fps, help="output frame rate, 1 to 240 (default: the video's, else 25)")
    p.add_argument(
        "--format",
        choices=OUTPUT_FORMATS,
        help="what to write: video (.mp4), pca (the eigenlips trajectory: .csv .tsv .json .npz), arkit (ARKit "
        "blendshape weights: .csv .json), visemes (Oculus's 15: .csv .json), rhubarb-json, rhubarb-tsv (Rhubarb "
        "Lip Sync's mouth cues), gltf (--rig's head animated: .glb .gltf); default: by OUT's extension (.mp4 "
        "video, else pca)",
    )
    _avatar_options(p)
    p.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="OUT",
        help="output file (never one of the inputs), or - for standard output with --format (text formats)",
    )
    _common(p)
    p.set_defaults(handler=_run_animate)


def _run_animate(args: argparse.Namespace) -> int:
    from avlips.animate import animate

    result = _stop_quietly_on_a_closed_pipe(
        args,
        lambda: animate(
            args.model,
            audio=args.audio,
            output=args.output,
            video=args.video,
            avatar=args.avatar,
            mode=args.mode,
            fps=args.fps,
            review=args.side_by_side,
            quiet=args.quiet,
            converter=args.converter,
            sequence=args.sequence,
            gv=args.gv,
            renderer=args.renderer,
            crf=args.crf,
            format=args.format,
            extended_shapes=args.extended_shapes,
            rig=args.rig,
        ),
    )
    if result is None:
        return 0
    for note in result.notes:
        _note(args, note)
    if not args.quiet:
        from avlips.animate import output_format
        from avlips.formats import RHUBARB_FORMATS

        where = "standard output" if args.output == "-" else result.output
        if output_format(args.output, args.format) in RHUBARB_FORMATS:  # cues have no frame rate of their own
            what = f"mouth cues over {result.n_frames / result.fps:.2f} s"
        else:
            what = f"{result.n_frames} frames at {result.fps:g} fps"
        _line(
            f"wrote {where}: {what}, mode {result.mode}"
            + ("" if result.target in (None, "none") else f", rendered into {result.target}"),
            stderr=args.output == "-",
        )
    return 0


def _stop_quietly_on_a_closed_pipe(args: argparse.Namespace, run: Callable[[], T]) -> T | None:
    """``run()``; None where it wrote to standard output (``-o -``) and the program reading it stopped (``| head``):
    the command stops too, quietly, as Unix filters do (anything else a broken pipe means is raised)."""
    try:
        return run()
    except BrokenPipeError:
        if args.output != "-":
            raise
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return None


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="fit the eigenlips, the neural converter (the default) and the joint GMM (ML, then MCTE) on extracted "
        "features; write one model file",
    )
    p.add_argument("features_dir", metavar="FEATURES_DIR", help="folder of feature files from `avlips extract`")
    p.add_argument(
        "-o", "--output", required=True, metavar="MODEL", help="model file to write (any name: me.avlips, me.npz)"
    )
    p.add_argument("--mixtures", type=_positive_int, default=32, help="GMM components (default: 32)")
    p.add_argument("--criterion", choices=("ml", "mcte"), default="mcte", help="training criterion (default: mcte)")
    p.add_argument("--covariance", choices=("diag", "full"), default="diag", help="GMM covariance (default: diag)")
    p.add_argument("--max-iter", type=_positive_int, default=100, help="EM iterations at most (default: 100)")
    p.add_argument(
        "--mcte-epochs", type=_positive_int, default=10, help="MCTE epochs, with --criterion mcte (default: 10)"
    )
    p.add_argument("--seed", type=_seed, default=0, help="random seed, 0 to 2**32-1 (default: 0)")
    p.add_argument(
        "--weight",
        action="append",
        default=[],
        type=_stream_weight,
        metavar="STREAM=W",
        help="stream weight of the GMM likelihood, e.g. mfcc=0 (the paper's AU mode); repeatable (default: all 1)",
    )
    p.add_argument(
        "--converter",
        choices=("gmm", "neural"),
        help="the model's converter: neural (a network on +-300 ms of speech, the GMM kept beside it) or "
        f"gmm (the paper's joint GMM only) (default: {DEFAULT_CONVERTER}; gmm with --recipe paper)",
    )
    _recipe_option(p)
    _experts_option(p)
    p.add_argument(
        "--context-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="the GMM's speech context: MFCC frames within +-MS, projected (0 to 250; default 0: off)",
    )
    p.add_argument(
        "--neural-lookahead-ms",
        type=float,
        metavar="MS",
        help="the neural converter's input window reaches MS ahead instead of its +-300 ms (0 to 300): streaming "
        "waits that long, so 20 gives a low-latency live or serve stream (default: 300)",
    )
    p.add_argument(
        "--shape-components",
        type=_non_negative_int,
        default=8,
        metavar="K",
        help="PCA components of the lip-shape target (ARKit weights, visemes); 0: none (default: 8)",
    )
    p.add_argument(
        "--samples-max-frames",
        type=_non_negative_int,
        metavar="N",
        help="mouth crops kept for the samples renderer, at most (0: no library; default: 36000, 24 min of video)",
    )
    p.add_argument(
        "--heldout",
        type=_positive_int,
        metavar="K",
        help="hold out K utterances (drawn with --seed), train on the rest and print their scores",
    )
    _gv_option(p, "off", applies="the model keeps it as its default, and --heldout scores with it")
    p.add_argument("-j", "--jobs", type=_positive_int, default=1, help="threads (default: 1)")
    _common(p)
    p.set_defaults(handler=_run_train)


def _gv_option(
    p: argparse.ArgumentParser,
    default: str = "the model's, off unless trained with --gv",
    applies: str = "video and pca outputs",
) -> None:
    """``--gv [off|postfilter|mlpg]`` (animate, score, train: :mod:`avlips.model.gv`); ``applies``: what it changes."""
    p.add_argument(
        "--gv",
        nargs="?",
        const="postfilter",
        choices=GV_METHODS,
        help=f"the global-variance correction of the eigenlips trajectory ({applies}; livelier mouths, more error), "
        "either converter: off, postfilter (scaled to the training GV; --gv alone) or mlpg (Toda & Tokuda's "
        f"GV-based MLPG, diagonal covariance); default: {default}",
    )


def _experts_option(p: argparse.ArgumentParser) -> None:
    """``--gmm-experts/--no-gmm-experts`` (train and evaluate: :attr:`avlips.training.TrainSettings.gmm_experts`)."""
    p.add_argument(
        "--gmm-experts",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="the GMM's linear experts: each mixture's lips mean moved by its own regression on the inputs, "
        "diagonal covariance only (default: on; off with --recipe paper, the paper's Eq. 10, whose Table 1 it "
        "compares with)",
    )


def _chosen_experts(args: argparse.Namespace) -> dict[str, bool]:
    return {} if args.gmm_experts is None else {"gmm_experts": bool(args.gmm_experts)}


def _recipe_option(p: argparse.ArgumentParser) -> None:
    """``--recipe default|paper`` (train and evaluate: :meth:`avlips.training.TrainSettings.paper`)."""
    p.add_argument(
        "--recipe",
        choices=("default", "paper"),
        default="default",
        help="paper: the paper's own configuration (linear interpolation, zero edges, lips static + delta, "
        "the GMM only); default: the measured improvements (README, Evaluation)",
    )


def _stream_weight(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        weight = float(value)
    except ValueError:
        weight = -1.0
    if not sep or not name or not weight >= 0:
        raise argparse.ArgumentTypeError(f"expected STREAM=WEIGHT with a weight >= 0, got {text!r}")
    return name, weight


def _run_train(args: argparse.Namespace) -> int:
    from avlips.corpus import UtteranceFeatures, load_features_dir
    from avlips.fileio import check_output
    from avlips.training import MCTESettings, TrainSettings, train_model

    def say(text: str) -> None:
        _say(args, text)  # EM and MCTE lines above the progress bar, not through it

    # Before the work: a model file that cannot be written, or one in the features folder (read as a feature file).
    check_output(args.output, what="model file", outside={"features folder": args.features_dir})
    features = load_features_dir(args.features_dir)
    chosen = dict(
        mixtures=args.mixtures,
        criterion=args.criterion,
        covariance_type=args.covariance,
        max_iter=args.max_iter,
        random_state=args.seed,
        stream_weights=dict(args.weight),
        mcte=MCTESettings(epochs=args.mcte_epochs),
        context_ms=args.context_ms,
        shape_components=args.shape_components,
        samples_max_frames=args.samples_max_frames,
        **_chosen_experts(args),
    )
    if args.neural_lookahead_ms is not None:
        import dataclasses

        from avlips.model.neural import NeuralSettings

        ms, default = args.neural_lookahead_ms, NeuralSettings()
        rate = features[0].config.frame_rate  # the window is counted in feature frames
        reach_ms = default.context * 1000.0 / rate
        if not 0 <= ms <= reach_ms:
            raise AvlipsError(f"--neural-lookahead-ms must be 0 to {reach_ms:g} (the window's reach), got {ms:g}")
        chosen["neural"] = dataclasses.replace(default, lookahead=int(round(ms * rate / 1000.0)))
    if args.gmm_experts and args.covariance == "full":  # a full-covariance GMM has conditional means of its own
        raise AvlipsError("--gmm-experts needs a diagonal-covariance GMM; use --covariance diag, or leave it out")
    if args.gv == "mlpg" and args.covariance == "full":  # the model's GMM could not convert by its own default
        raise AvlipsError("--gv mlpg needs a diagonal-covariance GMM; use --gv postfilter, or --covariance diag")
    if args.recipe == "paper":
        if args.converter == "neural":
            raise AvlipsError("--recipe paper is the paper's joint GMM: it takes no --converter neural")
        settings = TrainSettings.paper(**chosen)
    else:
        settings = TrainSettings(converter=args.converter or DEFAULT_CONVERTER, **chosen)
    heldout: list[UtteranceFeatures] = []
    if args.heldout:
        import numpy as np

        if args.heldout >= len(features):
            raise AvlipsError(f"--heldout {args.heldout} leaves nothing to train on ({len(features)} utterances)")
        if len(features) - args.heldout < 2:  # the network's early stopping holds one of them out in turn
            raise AvlipsError(
                f"--heldout {args.heldout} leaves 1 of the {len(features)} utterances to train on; training needs 2 "
                "or more"
            )
        pick = set(np.random.default_rng(args.seed).choice(len(features), args.heldout, replace=False).tolist())
        heldout = [u for i, u in enumerate(features) if i in pick]
        features = [u for i, u in enumerate(features) if i not in pick]
        say(f"holding out {len(heldout)} utterances: {', '.join(u.id for u in heldout)}")
    say(
        f"training on {len(features)} utterances ({args.mixtures} mixtures, {args.criterion}, "
        f"converter {settings.converter})"
    )

    def mcte_epoch(mode: str, epoch: int, loss: float) -> None:
        say(f"MCTE {mode} epoch {epoch}{' (ML)' if epoch == 0 else ''}: trajectory loss {loss:.6g}")

    model = train_model(
        features,
        settings,
        jobs=args.jobs,
        quiet=args.quiet,
        on_em=lambda it, ll: say(f"EM iteration {it}: mean log-likelihood {ll:.4f}"),
        on_mcte=mcte_epoch,
    )
    model.gv_default = args.gv or "off"
    if model.reference_face is None:
        sources = ", ".join(repr(u.source) for u in features[:3])
        _note(
            args,
            f"none of the first training videos could be read ({sources}; feature files keep the path they were "
            "extracted from), so the model keeps no face of its speaker: `animate` without --video or --avatar will "
            "animate a built-in portrait",
        )
    if heldout:  # kept in the model, so that they can be scored again (`avlips score`) and never trained on by mistake
        model.training.settings["heldout_ids"] = [u.id for u in heldout]
    model.save(args.output)
    info = model.training
    say(f"wrote {args.output}: {info.mixtures} mixtures, {info.n_frames} frames of {info.n_utterances} utterances")
    if heldout:
        from avlips.evaluation.score import score_model

        for e in score_model(model, heldout):
            _print_score(e)
    return 0


def _print_score(e: dict[str, Any]) -> None:
    nmse = "—" if e["nmse"] is None else f"{e['nmse']:.3f}"
    art = "—" if e["articulation"] is None else f"{e['articulation']:.2f}"
    gv = "" if e.get("gv", "off") == "off" else f", GV {e['gv']}"
    print(
        f"{e['mode']:9s} {e['converter']:6s} mse {e['mse']:.4g} nmse {nmse} articulation {art} "
        f"({e['n_utterances']} utterances{gv})"
    )


def _add_score(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "score",
        help="score a trained model on new recordings of its speaker (MSE, NMSE, correlation, articulation per mode)",
    )
    p.add_argument("model", help="trained model file (from avlips train)")
    p.add_argument("features_dir", metavar="FEATURES_DIR", help="feature files of recordings the model did not see")
    p.add_argument("-o", "--output", required=True, metavar="REPORT_DIR", help="folder for report.json and report.md")
    p.add_argument("--modes", type=_modes, help="modes, comma-separated (default: every mode the model allows)")
    p.add_argument(
        "--converter",
        choices=("gmm", "neural"),
        action="append",
        help="converter to score; repeatable (default: every converter the model holds)",
    )
    _gv_option(p, applies="the scored eigenlips trajectories")
    _common(p)
    p.set_defaults(handler=_run_score)


def _run_score(args: argparse.Namespace) -> int:
    from avlips.evaluation.score import score

    report = score(
        args.model,
        args.features_dir,
        args.output,
        modes=args.modes,
        converters=args.converter,
        gv=args.gv,
        log=lambda text: _say(args, text),
    )
    for note in report["notes"]:
        _note(args, note)
    if not args.quiet:
        for e in report["results"]:
            _print_score(e)
        print(f"wrote {args.output}/report.md and report.json")
    return 0


def _add_synth_corpus(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth-corpus",
        help="generate a synthetic talking-head corpus (espeak-ng speech, a warped face photo, true mouth parameters)",
    )
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="folder for the clips and their parameters")
    p.add_argument("--utterances", type=_positive_int, default=20, help="number of clips (default: 20)")
    p.add_argument(
        "--seed",
        type=_seed,
        default=0,
        help="random seed, 0 to 2**32-1; the same seed gives the same clips (default: 0)",
    )
    p.add_argument("-j", "--jobs", type=_positive_int, default=1, help="worker processes (default: 1)")
    _common(p)
    p.set_defaults(handler=_run_synth_corpus)


def _run_synth_corpus(args: argparse.Namespace) -> int:
    from avlips.synth.corpus import write_synth_corpus

    corpus = write_synth_corpus(
        args.output, n_utterances=args.utterances, seed=args.seed, jobs=args.jobs, quiet=args.quiet
    )
    if not args.quiet:
        print(corpus.report())
    return 0


def _csv(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def _modes(text: str) -> tuple[str, ...]:
    """Comma-separated conversion modes, checked as they are parsed (a usage error, exit status 2)."""
    modes = _csv(text)
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise argparse.ArgumentTypeError(f"unknown mode {bad[0] if bad else text!r}; use some of {', '.join(MODES)}")
    if len(set(modes)) != len(modes):
        raise argparse.ArgumentTypeError(f"modes repeat in {text!r}; name each once")
    return modes


def _extended_shapes(text: str) -> str:
    from avlips.errors import InputShapeError

    try:
        return check_extended_shapes(text)
    except InputShapeError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _csv_ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(t) for t in _csv(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from exc


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="the paper's Table 1 on extracted features (closed set, leave-K-out), baselines, noise and face loss",
        description="Train and convert fold by fold, and write REPORT_DIR/report.md, report.json and the figures.",
    )
    p.add_argument(
        "features_dir", metavar="FEATURES_DIR", nargs="?", help="folder of feature files from `avlips extract`"
    )
    p.add_argument("-o", "--output", required=True, metavar="REPORT_DIR", help="folder for the report")
    p.add_argument(
        "--merge",
        nargs="+",
        metavar="SEED_REPORT",
        help="instead of evaluating, merge the report folders of one evaluation run seed by seed (--seed S) into "
        "one report over the seeds, as --seeds writes it (no FEATURES_DIR)",
    )
    p.add_argument(
        "--protocol",
        choices=("closed", "open", "both"),
        default="both",
        help="closed: train and convert all; open: leave-K-out cross-validation (default: both)",
    )
    p.add_argument("--holdout", type=_positive_int, default=20, help="K of leave-K-out (default: 20)")
    p.add_argument(
        "--modes", type=_modes, default=MODES, help="conversion modes, comma-separated (default: speech,au,speech+au)"
    )
    p.add_argument("--criteria", type=_csv, default=("ml", "mcte"), help="training criteria (default: ml,mcte)")
    p.add_argument(
        "--mixtures",
        type=_csv_ints,
        default=(32,),
        help="GMM components; several (e.g. 8,16,32) are each trained and reported, the first is the "
        "headline and the robustness model (default: 32)",
    )
    p.add_argument("--max-iter", type=_positive_int, default=100, help="EM iterations at most (default: 100)")
    p.add_argument("--mcte-epochs", type=_positive_int, default=10, help="MCTE epochs (default: 10)")
    p.add_argument("--no-robustness", action="store_true", help="skip the noise and face-loss conditions")
    p.add_argument(
        "--other",
        metavar="FEATURES_OR_VIDEO",
        help="another speaker for Fig. 6: a feature file or folder, or a video (default: GRID others/)",
    )
    p.add_argument("-j", "--jobs", type=_positive_int, default=1, help="folds run in parallel processes (default: 1)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of folds, EM, MCTE and noise, 0 to 2**32-1 (default: 0)")
    p.add_argument(
        "--seeds",
        type=_csv_ints,
        metavar="S1,S2,...",
        help="run everything once per seed and report the mean and spread (e.g. 0,1,2; overrides --seed)",
    )
    p.add_argument("--no-neural", action="store_true", help="leave out the neural converter")
    _recipe_option(p)
    _experts_option(p)
    # what --merge cannot take: every option of an evaluation (the merged reports say how they were run)
    evaluation_options = {
        a.dest: (a.option_strings[-1], a.default)
        for a in p._actions
        if a.option_strings and a.dest not in ("help", "output", "merge")
    }
    _common(p)
    p.set_defaults(handler=_run_evaluate, evaluation_options=evaluation_options, evaluate_parser=p)


def _run_evaluate(args: argparse.Namespace) -> int:
    from avlips.evaluation.engine import GMMEngine
    from avlips.evaluation.run import EvalSettings, evaluate
    from avlips.training import MCTESettings, TrainSettings

    if args.merge:
        return _merge_reports(args)
    if args.features_dir is None:
        raise AvlipsError("evaluate needs FEATURES_DIR (or --merge with seed reports)")
    settings = EvalSettings(
        protocols=("closed", "open") if args.protocol == "both" else (args.protocol,),
        holdout=args.holdout,
        modes=args.modes,
        criteria=args.criteria,
        mixtures=args.mixtures,
        seed=args.seed,
        robustness=not args.no_robustness,
        neural=not args.no_neural,
    )
    chosen = dict(max_iter=args.max_iter, mcte=MCTESettings(epochs=args.mcte_epochs), **_chosen_experts(args))
    engine = GMMEngine(TrainSettings.paper(**chosen) if args.recipe == "paper" else TrainSettings(**chosen))

    def say(text: str) -> None:
        _say(args, text)

    summary = evaluate(
        args.features_dir,
        args.output,
        settings=settings,
        engine=engine,
        jobs=args.jobs,
        other=args.other,
        quiet=args.quiet,
        log=say,
        seeds=args.seeds,
    )
    if not args.quiet:
        for e in summary["results"]:
            if e["mixtures"] in (None, settings.mixtures[0]):
                nmse = "—" if e["nmse"] is None else f"{e['nmse']:.3f}"
                print(f"{e['protocol']:6s} {e['mode']:9s} {e['criterion']:6s} mse {e['mse']:.4g} nmse {nmse}")
        print(f"wrote {args.output}/report.md and report.json in {summary['info']['seconds']:.0f} s")
    return 0


def _options_named(parser: argparse.ArgumentParser, tokens: Sequence[str], dests: Iterable[str]) -> set[str]:
    """Which of ``dests`` the command line ``tokens`` names, even at its default value (``--seed 0``).

    argparse gives an option left out its default, so the parsed values cannot tell; a parse into a namespace that
    already holds a marker for each leaves the marker wherever the option was not named.
    """
    unset = object()
    names = set(dests)
    namespace = argparse.Namespace(**dict.fromkeys(names, unset))
    parser.parse_known_args(list(tokens), namespace=namespace)
    return {d for d in names if getattr(namespace, d) is not unset}


def _merge_reports(args: argparse.Namespace) -> int:
    from avlips.evaluation.merge import merge_reports

    if args.features_dir is not None:
        raise AvlipsError(f"--merge reads seed reports, not features: leave out {args.features_dir!r}")
    named = _options_named(args.evaluate_parser, args.command_line[1:], args.evaluation_options)
    given = [flag for dest, (flag, _) in args.evaluation_options.items() if dest in named]
    if given:
        raise AvlipsError(
            f"--merge reads finished seed reports, which say how they were run: leave out {', '.join(given)}"
        )
    summary = merge_reports(args.merge, args.output)
    if not args.quiet:
        seeds = summary["seeds"]
        for e in seeds["results"]:
            if e["criterion"] != "mean" and e["ratio_to_ridge_mean"] is not None:
                print(
                    f"{e['protocol']:6s} {e['mode']:9s} {e['criterion']:6s} mse {e['mse_mean']:.4g} ± "
                    f"{e['mse_std']:.2g} over ridge {e['ratio_to_ridge_mean']:.3f} ± {e['ratio_to_ridge_std']:.3f}"
                )
        print(f"wrote {args.output}/report.md and report.json over seeds {', '.join(map(str, seeds['seeds']))}")
    return 0


def _add_live(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "live",
        help="stream speech (and a face video) through the real-time converter and report its latency",
        description="Play SPEECH (and FACE_VIDEO) through the streaming converter, in real time (--realtime) or as "
        "fast as possible, write the lips trajectory (OUT .csv, .tsv, .json or .npz) and print latency figures. "
        "A capture device ('default', 'device:N'; 'camera:N') needs sounddevice and a microphone (OpenCV and a "
        "camera).",
    )
    p.add_argument("model", help="trained model file (from avlips train)")
    p.add_argument(
        "--audio",
        required=True,
        metavar="FILE_OR_DEVICE",
        help="driving speech: a file with an audio track, or a capture device",
    )
    p.add_argument(
        "--video",
        metavar="FILE_OR_DEVICE",
        help="the speaker's face video (its lip AUs join the speech: speech+au by default)",
    )
    p.add_argument("--mode", choices=MODES, help="input streams (default: speech+au with --video, speech without)")
    p.add_argument(
        "--lookahead-ms",
        type=_milliseconds("lookahead_ms"),
        default=50.0,
        help="MLPG look-ahead in ms, 0 to 5000 (default: 50)",
    )
    p.add_argument(
        "--past-ms",
        type=_milliseconds("past_ms"),
        default=250.0,
        help="MLPG past context in ms, 0 to 5000 (default: 250)",
    )
    p.add_argument(
        "--chunk-ms",
        type=_milliseconds("chunk_ms"),
        default=10.0,
        help="audio chunk length in ms, above 0 and at most 1000 (default: 10)",
    )
    p.add_argument(
        "--video-delay-ms",
        type=_milliseconds("video_delay_ms"),
        default=0.0,
        help="use AUs this much older than a frame's deadline, so no frame waits for face tracking "
        "(0 to 1000, e.g. 40; default: 0)",
    )
    p.add_argument(
        "--converter",
        choices=("gmm", "neural"),
        help="the joint GMM or the neural converter (default: the model's); the neural one's input "
        "window adds its right half to the latency",
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="play at the pace of the speech (default: as fast as possible, with simulated arrival times)",
    )
    p.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="OUT",
        help="trajectory file: .csv, .tsv, .json or .npz (or .jsonl); an avatar format's file with --format; '-': "
        "standard output, JSON lines each frame as it is made unless --format says otherwise (the summary and notes "
        "then go to stderr)",
    )
    p.add_argument(
        "--format",
        choices=LIVE_FORMATS,
        help="jsonl: OUT as JSON lines while the frames are made; pca, arkit, visemes, rhubarb-json, rhubarb-tsv, "
        "gltf: animate's formats, written from the streamed frames when the stream ends (default: by OUT's "
        "extension, .jsonl included; jsonl with -o -)",
    )
    p.add_argument(
        "--fps",
        type=_fps,
        help="avatar formats: output frame rate, 1 to 240 (default: the video's, else 25)",
    )
    _avatar_options(p)
    _common(p)
    p.set_defaults(handler=_run_live)


def _run_live(args: argparse.Namespace) -> int:
    from avlips.streaming.live import run_live

    report = _stop_quietly_on_a_closed_pipe(
        args,
        lambda: run_live(
            args.model,
            args.audio,
            video=args.video,
            mode=args.mode,
            lookahead_ms=args.lookahead_ms,
            past_ms=args.past_ms,
            chunk_ms=args.chunk_ms,
            realtime=args.realtime,
            output=args.output,
            video_delay_ms=args.video_delay_ms,
            converter=args.converter,
            format=args.format,
            fps=args.fps,
            extended_shapes=args.extended_shapes,
            rig=args.rig,
            on_note=lambda text: _note(args, text),  # before the frames: that they will come late, for one
        ),
    )
    if report is None:
        return 0
    for note in report.notes:
        _note(args, note)
    if not args.quiet:
        to_stderr = args.output == "-"  # stdout carries the frames
        _line(report.summary(), stderr=to_stderr)
        if report.output is not None:
            _line(f"wrote {report.output}", stderr=to_stderr)
    return 0


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="serve a live avatar in the browser: microphone (and camera) in, lips out in real time",
        description="Serve a web page and a WebSocket (protocol: avlips.serve.protocol): the page streams the "
        "microphone (and camera) to the server, which converts each connection with its own streaming converter "
        "and streams the lips back, drawn on the avatar. Listens on 127.0.0.1 unless told otherwise; stop with "
        "Ctrl-C.",
    )
    p.add_argument("model", help="trained model file (from avlips train)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1, this machine only)")
    p.add_argument("--port", type=_port, default=8750, help="port (default: 8750; 0: any free port)")
    p.add_argument(
        "--public", action="store_true", help="allow a --host other than a loopback address (other machines connect)"
    )
    p.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="another page origin (scheme://host:port) allowed to connect; repeatable (default: the server's own)",
    )
    p.add_argument(
        "--converter",
        choices=("gmm", "neural"),
        help="the joint GMM or the neural converter (default: the model's, unless its latency from speech is over "
        "120 ms and the model holds the GMM: then the GMM, with a note); the neural one's input window adds its "
        "right half to the latency",
    )
    p.add_argument(
        "--lookahead-ms",
        type=_milliseconds("lookahead_ms"),
        default=50.0,
        help="MLPG look-ahead in ms, 0 to 5000 (default: 50)",
    )
    p.add_argument(
        "--past-ms", type=_milliseconds("past_ms"), default=250.0, help="MLPG past context in ms (default: 250)"
    )
    p.add_argument(
        "--video-delay-ms",
        type=_milliseconds("video_delay_ms"),
        default=40.0,
        help="use camera AUs this much older than a frame's deadline, so no frame waits for a camera frame "
        "(default: 40)",
    )
    p.add_argument("--avatar", metavar="IMAGE", help="portrait to draw the mouth on (default: the model's face)")
    p.add_argument(
        "--max-connections",
        type=_positive_int,
        help="concurrent connections (default: 3, serve.protocol.Limits; each takes about a quarter of a core)",
    )
    _common(p)
    p.set_defaults(handler=_run_serve)


def _run_serve(args: argparse.Namespace) -> int:
    from avlips.signals import Terminated, forget_stop

    try:
        signal_name = _serve_until_stopped(args)
    except KeyboardInterrupt as exc:  # before the loop's own handlers were in place (imports, loading the model)
        signal_name = "SIGTERM" if isinstance(exc, Terminated) else "SIGINT"
    forget_stop()  # for a server either signal is its normal end, not a command cut short
    if not args.quiet:
        # exit status 0, as service managers expect of SIGTERM
        _line(f"stopped ({signal_name or 'the server ended'})", stderr=True)
    return 0


def _serve_until_stopped(args: argparse.Namespace) -> str | None:
    """``serve`` with the command's settings; the name of the signal that stopped it."""
    from avlips.serve.protocol import Limits
    from avlips.serve.server import serve
    from avlips.serve.session import ServeSettings

    settings = ServeSettings(
        converter=args.converter,
        lookahead_ms=args.lookahead_ms,
        past_ms=args.past_ms,
        video_delay_ms=args.video_delay_ms,
        limits=Limits() if args.max_connections is None else Limits(max_connections=args.max_connections),
    )

    def ready(url: str, info: dict[str, Any]) -> None:
        from avlips import progress

        # the URL is the command's output, not a message: said even with -q (with --port 0 nothing else tells it)
        print(
            f"serving {url} (converter {info['converter']}, algorithmic latency "
            f"{info['algorithmic_latency_ms']:g} ms from speech); Ctrl-C stops",
            flush=True,
        )
        progress.emit("serving", url=url, converter=info["converter"],
                      algorithmic_latency_ms=info["algorithmic_latency_ms"])  # fmt: skip
        if info.get("note"):
            _note(args, info["note"])

    return serve(
        args.model,
        host=args.host,
        port=args.port,
        settings=settings,
        avatar=args.avatar,
        allow_origins=args.allow_origin,
        public=args.public,
        on_ready=ready,
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="avlips",
        description="Photo-realistic lip animation from speech and lip action units (Wang & Soong 2012).",
    )
    parser.add_argument("--version", action="version", version=f"avlips {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # pipeline order: what a new user runs first comes first in --help
    for add in (
        _add_demo,
        _add_extract,
        _add_train,
        _add_score,
        _add_animate,
        _add_live,
        _add_serve,
        _add_evaluate,
        _add_synth_corpus,
    ):
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    # mediapipe 0.10.14 calls a protobuf API that protobuf 4.25 deprecates: a warning no user can act on
    warnings.filterwarnings("ignore", message=r".*GetPrototype\(\) is deprecated", category=UserWarning)
    # OpenCV logs on its own (a failed camera or image open, per backend) what avlips then says once, as an error;
    # the level is read when cv2 is first imported, which the commands do later.
    os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")
    parser = build_parser()
    tokens = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(tokens)
    args.command_line = tokens  # the words as given (evaluate --merge: which options were named)
    handler: Handler | None = getattr(args, "handler", None)
    if handler is None:
        parser.print_help(sys.stderr)
        return 2
    from avlips import progress
    from avlips.signals import Terminated, check_not_stopped, sigterm_stops

    before = os.environ.get(progress.ENV)
    log_lines = progress.LogLines(logging.ERROR if args.quiet else logging.WARNING)  # (-q: errors only)
    progress.set_style(args.progress)  # in the environment: worker processes follow it
    try:
        progress.emit("start", command=args.command, version=__version__)
        # Native libraries' log lines (mediapipe's, wherever it is used: the tracker, the synthetic face's rig) are
        # dropped for the whole command; everything else on stderr passes. (Inside the try: a Ctrl-C this early is
        # an interrupted command too, not a traceback.)
        progress.NATIVE_LOGS.acquire()
        for name in progress.LOGGERS:  # warnings of the server and its HTTP layer as the command's own lines
            logging.getLogger(name).addHandler(log_lines)
        with warnings.catch_warnings():
            if args.quiet:
                warnings.simplefilter("ignore")  # errors only
            else:
                warnings.showwarning = _show_warning
            with sigterm_stops():  # as Ctrl-C: nothing half-written, and it says so
                try:
                    status = handler(args)
                except Exception:
                    check_not_stopped()  # a stop whose exception a library swallowed, and then failed on
                    raise
                if status == 0:
                    check_not_stopped()  # ... or went on from: the command must not pass for finished
        if status == 0:
            progress.emit("done")
        else:
            why = {130: "interrupted", 143: "terminated"}.get(status, f"exit status {status}")
            progress.emit("failure", reason=why)
        return status
    except OptionsError as exc:  # options that do not go together: a usage error, as argparse's (exit status 2)
        return _fail(f"{exc}", status=2)
    except AvlipsError as exc:
        return _fail(f"{exc}")
    except OSError as exc:
        # A file the API could not read or write (an output under a file, a full disk, no permission): one line
        # naming it, as for avlips' own errors, not a traceback.
        names = [str(n) for n in (exc.filename, exc.filename2) if n is not None]
        where = f"{' -> '.join(names)}: " if names else ""
        return _fail(f"{where}{exc.strerror or exc}")
    except KeyboardInterrupt as exc:
        why = "terminated" if isinstance(exc, Terminated) else "interrupted"
        if progress.style() == "json":
            progress.emit("failure", reason=why)
        else:
            print(f"avlips: {why}", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130
    finally:
        for name in progress.LOGGERS:
            logging.getLogger(name).removeHandler(log_lines)
        progress.NATIVE_LOGS.release()
        if before is None:
            os.environ.pop(progress.ENV, None)
        else:
            os.environ[progress.ENV] = before


def _fail(reason: str, *, status: int = 1) -> int:
    """Say why the command failed: one line on stderr (a failure event with --progress json); exit ``status``."""
    from avlips import progress

    if progress.style() == "json":
        progress.emit("failure", reason=reason)
    else:
        print(f"avlips: error: {reason}", file=sys.stderr)
    return status


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: object = None,
    line: str | None = None,
) -> None:
    """A Python warning as one line that does not break a progress bar (a log event with --progress json)."""
    from avlips import progress

    text = f"{category.__name__}: {message}"
    if progress.style() == "json":
        progress.emit("log", level="warning", message=text)
    else:
        progress.message(f"avlips: warning: {text}")


if __name__ == "__main__":
    sys.exit(main())
