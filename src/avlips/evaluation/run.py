"""Evaluation on extracted features: the paper's Table 1 (closed and leave-K-out), baselines, noise and face loss.

:func:`evaluate` is what ``avlips evaluate FEATURES_DIR -o REPORT_DIR`` runs: it loads and checks the features,
runs the folds of the protocols asked for (:mod:`avlips.evaluation.protocol`), averages them
(:mod:`avlips.evaluation.report`) and writes into ``REPORT_DIR``

- ``report.json``: every figure, the settings, the software version and the seed; ``results`` is a list of objects
  with the keys ``protocol``, ``mode``, ``criterion`` (``ml``, ``mcte``, and the baselines ``mean`` and ``ridge``),
  ``mse``, ``nmse``, ``corr`` (and ``mixtures``, ``condition``, per-fold values); ``robustness`` the same for the
  noise and face-loss conditions; ``folds`` which utterances each fold tested and which fed each fitted piece;
- ``report.md``: a table shaped like Table 1, our relative improvements beside the paper's, the rest as tables;
- ``fig6_au_histograms.png`` (AU distributions of the corpus' speaker and another), ``fig7_trajectories.png``
  (four AUs and the first PCA coefficient of an utterance, true and converted) and ``robustness.png``.

The files replace the folder's as one set (:func:`avlips.fileio.replaced_together`): an interrupted run leaves
the last report whole.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import re
import sys
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from avlips import __version__
from avlips.errors import AvlipsError, FeatureError
from avlips.evaluation.folds import FitRecord, Fold, closed_fold, leave_k_out_folds
from avlips.evaluation.metrics import Metrics, UtteranceScore, pool, relative_improvement, score_utterance
from avlips.evaluation.protocol import (
    CRITERIA,
    MODES,
    PROTOCOLS,
    Engine,
    EvalSettings,
    FoldOutcome,
    Log,
    run_fold,
    run_folds,
)
from avlips.evaluation.report import PAPER_TABLE1, render_markdown, summarise, summarise_seeds, write_text
from avlips.fileio import check_output, replaced_together, writable_folder, write_json

__all__ = [
    "CRITERIA",
    "MODES",
    "PAPER_TABLE1",
    "PROTOCOLS",
    "EvalSettings",
    "FitRecord",
    "Fold",
    "FoldOutcome",
    "Metrics",
    "UtteranceScore",
    "check_features",
    "check_report_dir",
    "closed_fold",
    "evaluate",
    "leave_k_out_folds",
    "other_speaker_aus",
    "pool",
    "relative_improvement",
    "run_fold",
    "run_folds",
    "score_utterance",
]

REPORT_FILES = ("report.json", "report.md", "fig6_au_histograms.png", "fig7_trajectories.png", "robustness.png")


def check_features(utterances: Sequence[Any], settings: EvalSettings, *, where: str) -> None:
    """Refuse a features folder the protocols cannot run on, with a message saying what is wrong.

    Raises
    ------
    FeatureError
        No utterances, an utterance without MFCC or AU frames or mouth crops, no tracked face at all, mixed feature
        settings, or too few utterances for leave-``holdout``-out.
    """
    if not utterances:
        raise FeatureError(f"{where}: no utterances; run `avlips extract CORPUS_DIR -o {where}` first")
    from avlips.corpus import common_config

    common_config(utterances)
    for u in utterances:
        name = u.source or u.id
        for stream in ("mfcc", "au", "mouth"):
            arr = getattr(u, stream, None)
            if arr is None or np.size(arr) == 0:
                raise FeatureError(f"{name}: the {stream} stream is missing or empty; extract it again")
        if not np.any(u.face_valid):
            raise FeatureError(f"{name}: no frame with a tracked face; leave it out or extract it again")
    if "open" in settings.protocols and len(utterances) <= settings.holdout:
        raise FeatureError(
            f"{where}: {len(utterances)} utterances are too few for leave-{settings.holdout}-out (nothing would be "
            "left to train on); use a smaller --holdout or --protocol closed"
        )


_LABELLED = re.compile(r"^(s\d+)_")


def _find_other_video(utterances: Sequence[Any]) -> Path | None:
    """A clip of another GRID speaker: ``others/video`` beside the corpus' speaker folder (labelled speakers first)."""
    for u in utterances[:1]:
        if not u.source:
            continue
        src = Path(u.source)
        for up in src.parents:
            cand = up / "others" / "video"
            if cand.is_dir():
                vids = sorted(cand.glob("*.mpg"))
                labelled = [v for v in vids if _LABELLED.match(v.name)]
                return (labelled or vids)[0] if vids else None
    return None


def other_speaker_aus(other: str | os.PathLike[str] | None, utterances: Sequence[Any]) -> tuple[str, np.ndarray] | None:
    """The AUs (valid frames) of another speaker for Fig. 6, with a label; ``None`` when there is none to be found.

    Parameters
    ----------
    other
        A feature file (``.npz``), a features folder, or a video to extract (with a same-named ``.wav`` beside it
        as its audio, if there is one); ``None`` looks for GRID's ``others/video`` next to the corpus.
    utterances
        The evaluated corpus (to find ``others/`` and to extract with the same feature settings).
    """
    from avlips.corpus import UtteranceFeatures, extract_recording, load_features_dir

    path = Path(other) if other is not None else _find_other_video(utterances)
    if path is None:
        return None
    if not path.exists():
        raise FeatureError(f"{path}: no such file or folder (--other)")
    if path.is_dir():
        feats = load_features_dir(path)
    elif path.suffix == ".npz":
        feats = [UtteranceFeatures.load(path)]
    else:
        wav = path.with_suffix(".wav")
        feats = [extract_recording(path, audio_path=wav if wav.is_file() else None, config=utterances[0].config)]
    au = np.concatenate([np.asarray(u.au)[np.asarray(u.face_valid)] for u in feats])
    m = _LABELLED.match(path.name)
    label = m.group(1) if m else path.stem
    return f"{label} ({len(feats)} utterance{'s' if len(feats) != 1 else ''})", au


def _speaker_label(utterances: Sequence[Any]) -> str:
    src = Path(utterances[0].source) if utterances[0].source else None
    name = src.parent.parent.name if src is not None and src.parent.name == "video" else "corpus speaker"
    return f"{name} ({len(utterances)} utterances)"


def evaluate(
    features_dir: str | os.PathLike[str],
    report_dir: str | os.PathLike[str],
    *,
    settings: EvalSettings | None = None,
    engine: Engine | None = None,
    jobs: int = 1,
    other: str | os.PathLike[str] | None = None,
    figures: bool = True,
    quiet: bool = False,
    log: Log | None = None,
    seeds: Sequence[int] | None = None,
) -> dict[str, Any]:
    """Run the evaluation of extracted features and write the report (see the module docstring).

    Parameters
    ----------
    features_dir
        A folder written by ``avlips extract`` (one feature configuration).
    report_dir
        Where the report files go (created).
    settings
        Protocols, modes, criteria, mixtures, seed, robustness conditions (:class:`EvalSettings`).
    engine
        Fits and converts; :class:`avlips.evaluation.engine.GMMEngine` by default.
    jobs
        Folds run in this many processes.
    other
        Another speaker for Fig. 6 (see :func:`other_speaker_aus`).
    figures
        Draw the figures.
    quiet
        No progress bars.
    log
        Called with one line per finished fold and per step.
    seeds
        Run the whole evaluation once per seed (folds, initialisation, MCTE order, neural draws); ``results`` and
        the figures are the first seed's, ``seeds`` in the report the mean and spread over all of them. Default:
        ``settings.seed`` alone.

    Returns
    -------
    dict
        What ``report.json`` holds.

    Raises
    ------
    FeatureError
        An empty folder, mixed feature settings, missing streams, too few utterances.
    """
    from avlips.corpus import load_features_dir

    settings = settings or EvalSettings()
    if jobs < 1:
        raise AvlipsError(f"--jobs must be at least 1, got {jobs}")
    runs = list(dict.fromkeys(seeds)) if seeds else [settings.seed]
    for seed in runs:
        if not (isinstance(seed, int) and 0 <= seed < 2**32):
            raise AvlipsError(f"--seed must be an integer from 0 to {2**32 - 1}, got {seed!r}")
    # Everything that can be refused cheaply is, before the folds (minutes to hours): --other, the report's files.
    if other is not None and not Path(other).exists():
        raise FeatureError(f"{other}: no such file or folder (--other)")
    check_report_dir(report_dir, other=other)
    if engine is None:
        from avlips.evaluation.engine import GMMEngine

        engine = GMMEngine()
    t0 = time.perf_counter()
    where = os.fspath(features_dir)
    utterances = load_features_dir(features_dir)
    check_features(utterances, settings, where=where)
    by_id = {u.id: u for u in utterances}
    per_seed = []
    for seed in runs:
        if log is not None and len(runs) > 1:
            log(f"seed {seed}")
        run = dataclasses.replace(settings, seed=seed)
        outcomes = run_folds(by_id, run, engine, jobs=jobs, features_dir=features_dir, quiet=quiet, log=log)
        per_seed.append((run, outcomes))
    settings, outcomes = per_seed[0]
    seconds = time.perf_counter() - t0
    describe = getattr(engine, "describe", None)
    info = {
        "features_dir": where,
        "n_utterances": len(utterances),
        "seconds": round(seconds, 1),
        "jobs": jobs,
        "version": __version__,
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "platform": platform.platform(),
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "engine": describe() if callable(describe) else type(engine).__name__,
        "feature_config": utterances[0].config.to_dict(),
    }
    summary = summarise(outcomes, settings, extra={"info": info, "notes": []})
    if len(per_seed) > 1:
        summary["seeds"] = summarise_seeds([summarise(o, s) for s, o in per_seed], runs)
    # one set: an interrupted run leaves the last report whole, never its json beside another run's figures
    with replaced_together(report_dir, REPORT_FILES) as out:
        write_json(out / "report.json", summary)  # the figures first, so that a failing figure loses nothing
        drawn: list[str] = []
        if figures:
            drawn = _figures(out, summary, utterances, other, log)
            write_json(out / "report.json", summary)  # with the figures' notes
        write_text(out / "report.md", render_markdown(summary, figures=drawn))
    return summary


def check_report_dir(report_dir: str | os.PathLike[str], *, other: str | os.PathLike[str] | None = None) -> Path:
    """Refuse a report folder whose files cannot be written, before any work (nothing is written or made).

    Raises
    ------
    MediaError
        The folder cannot be made or written, a report file's name is taken by a folder, or ``other`` (the
        ``--other`` speaker) is one of the report's files.
    """
    out = writable_folder(report_dir, what="the report folder", create=False)
    for name in REPORT_FILES:
        check_output(out / name, what="report file", inputs={"--other speaker": other})
    return out


def _figures(
    out: Path, summary: dict[str, Any], utterances: Sequence[Any], other: str | os.PathLike[str] | None, log: Log | None
) -> list[str]:
    from avlips.evaluation import plots

    drawn = []
    speakers = {
        _speaker_label(utterances): np.concatenate([np.asarray(u.au)[np.asarray(u.face_valid)] for u in utterances])
    }
    try:
        found = other_speaker_aus(other, utterances)
    except AvlipsError as exc:
        if other is not None:
            raise  # asked for by name: say what is wrong with it
        summary["notes"].append(f"Fig. 6: the other speaker found could not be read ({exc}).")
        found = None
    if found is None:
        summary["notes"].append("Fig. 6: no other speaker found (give --other); it shows the corpus' speaker only.")
    else:
        speakers[found[0]] = found[1]
        summary["info"]["other_speaker"] = found[0]
    plots.au_histograms(out / "fig6_au_histograms.png", speakers)
    drawn.append("fig6_au_histograms.png")
    if summary.get("trajectory"):
        plots.trajectories(
            out / "fig7_trajectories.png", summary["trajectory"], frame_rate=utterances[0].config.frame_rate
        )
        drawn.append("fig7_trajectories.png")
    if summary["robustness"]:
        n0 = summary["settings"]["mixtures"][0]
        clean = [e for e in summary["results"] if e["protocol"] == "open" and e["mixtures"] in (None, n0)]
        crit = "mcte" if "mcte" in summary["settings"]["criteria"] else "ml"
        plots.robustness(out / "robustness.png", summary["robustness"], clean, criterion=crit)
        drawn.append("robustness.png")
    if log is not None:
        log(f"figures: {', '.join(drawn)}")
    return drawn
