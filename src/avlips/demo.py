"""The built-in demo: the whole method on a synthetic talking head, with no data of one's own and no network.

Steps of :func:`run_demo` (each prints what it did; long steps show a progress bar on a terminal):

1. **Corpus**: :func:`avlips.synth.corpus.write_synth_corpus` speaks GRID-like sentences with espeak-ng and animates a
   real face photo to them, keeping the true mouth parameters beside each clip (``corpus/``).
2. **Features**: :func:`avlips.corpus.extract_corpus` computes MFCCs, tracks the face, estimates the four lip AUs and
   crops the mouth (``features/``); the AUs are compared with the generator's ground truth
   (:func:`avlips.synth.validate.au_agreement`).
3. **Training**: all but the last ``heldout`` utterances train two models, ML (EM) and MCTE
   (:func:`avlips.training.train_model`), written as ``model-ml.npz`` and ``model-mcte.npz``.
4. **Conversion**: the held-out utterances are converted in the paper's three modes (speech, AU, speech+AU) by both
   models; the MSE of the lips PCA trajectory (the paper's Eq. 16) and its normalised form are printed beside the
   mean-trajectory baseline (``results.json``).
5. **Rendering**: the first held-out utterance is rendered with the MCTE model by
   :func:`avlips.animate.animate`: speech+AU into its own video, side by side with the original
   (``heldout-speech+au.mp4``), and speech only on the model's still face (``heldout-speech.mp4``), both with their
   audio.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from avlips.errors import AvlipsError, TrainingError
from avlips.fileio import writable_folder, write_json
from avlips.modes import MODES
from avlips.progress import progress

if TYPE_CHECKING:
    from avlips.corpus import UtteranceFeatures
    from avlips.model.io import LipsModel

CRITERIA = ("ml", "mcte")


@dataclass
class DemoResult:
    """What the demo measured and wrote.

    Attributes
    ----------
    output : Path
        The demo's folder.
    errors : dict
        ``{criterion: {mode: {"mse": ..., "nmse": ..., "corr": ...}}}`` on the held-out utterances, plus
        ``{"baseline": {"mse": ..., "nmse": ...}}`` (the training mean at every frame).
    au_correlations : dict
        ``{AU label: r}``: extracted AUs against the generator's true mouth parameters.
    files : dict
        ``{what: path}`` of the files written.
    timings : dict
        Seconds per step.
    """

    output: Path
    errors: dict[str, Any] = field(default_factory=dict)
    au_correlations: dict[str, float] = field(default_factory=dict)
    files: dict[str, Path] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "output": str(self.output),
            "errors": self.errors,
            "au_correlations": self.au_correlations,
            "files": {k: str(v) for k, v in self.files.items()},
            "timings": self.timings,
        }


def _say(quiet: bool, text: str) -> None:
    if not quiet:
        print(text, flush=True)


def _score(model: LipsModel, utts: Sequence[UtteranceFeatures], mode: str) -> dict[str, float]:
    from avlips.evaluation.metrics import pool, score_utterance
    from avlips.model.convert import Converter
    from avlips.training import prepare_utterance

    converter = Converter(model, mode)
    scores = []
    for utt in utts:
        prep = prepare_utterance(utt, model)
        lips = converter.convert(prep.inputs, au_missing=~prep.valid)
        scores.append(score_utterance(utt.id, lips[prep.valid], prep.lips[prep.valid]))
    m = pool(scores)
    return {"mse": m.mse, "nmse": m.nmse, "corr": m.corr}


def _baseline(
    model: LipsModel, train: Sequence[UtteranceFeatures], test: Sequence[UtteranceFeatures]
) -> dict[str, float]:
    from avlips.evaluation.metrics import pool, score_utterance
    from avlips.training import prepare_utterance

    prepared = [prepare_utterance(u, model) for u in train]
    mean = np.concatenate([p.lips[p.valid] for p in prepared]).mean(axis=0)
    scores = []
    for utt in test:
        prep = prepare_utterance(utt, model)
        n = int(prep.valid.sum())
        scores.append(score_utterance(utt.id, np.tile(mean, (n, 1)), prep.lips[prep.valid]))
    m = pool(scores)
    return {"mse": m.mse, "nmse": m.nmse}


def run_demo(
    output: str | os.PathLike[str],
    *,
    seed: int = 0,
    quiet: bool = False,
    n_utterances: int = 22,
    heldout: int = 2,
    mixtures: int = 16,
    render: bool = True,
) -> DemoResult:
    """Run the demo, writing its files under ``output``; see the module docstring for the steps.

    Parameters
    ----------
    output : path
        Folder for everything the demo writes (created if needed; its ``corpus/`` and ``features/`` are reused, so a
        second run is faster).
    seed : int
        Seed of the synthetic corpus and of training.
    quiet : bool
        Print nothing and show no progress bars.
    n_utterances, heldout : int
        Utterances generated, and how many of them (the last ones) are held out of training for testing.
    mixtures : int
        GMM components of both models.
    render : bool
        Render the held-out utterance as video (step 5).

    Returns
    -------
    DemoResult
    """
    from avlips.corpus import Recording, extract_corpus, load_features_dir
    from avlips.synth.corpus import write_synth_corpus
    from avlips.synth.validate import AU_LABELS, au_agreement
    from avlips.training import TrainSettings, train_model

    if heldout < 1 or n_utterances < heldout + 2:
        raise TrainingError(f"the demo needs at least {heldout + 2} utterances for {heldout} held out")
    if not (isinstance(seed, int) and 0 <= seed < 2**32):
        raise AvlipsError(f"--seed must be an integer from 0 to {2**32 - 1}, got {seed!r}")
    out = writable_folder(output, what="the demo's folder")
    result = DemoResult(out)
    started = time.perf_counter()

    def step(name: str, since: float) -> float:
        now = time.perf_counter()
        result.timings[name] = round(now - since, 2)
        return now

    _say(quiet, f"avlips demo: everything goes to {out}/")
    _say(
        quiet,
        f"[1/5] synthetic corpus: {n_utterances} GRID-like sentences spoken by espeak-ng, a face photo "
        "animated to them",
    )
    corpus = write_synth_corpus(out / "corpus", n_utterances=n_utterances, seed=seed, quiet=quiet)
    _say(quiet, "      " + corpus.report())
    t = step("corpus", started)

    _say(quiet, "[2/5] features: MFCC, face tracking, lip AUs and mouth crops of every clip")
    recordings = [Recording(uid, video) for uid, video in zip(corpus.ids, corpus.videos, strict=True)]
    summary = extract_corpus(corpus.directory, out / "features", quiet=quiet, recordings=recordings)
    if not summary.ok:
        raise TrainingError("feature extraction failed:\n" + summary.report())
    by_id = {f.id: f for f in load_features_dir(out / "features")}
    features = [by_id[uid] for uid in corpus.ids]
    agreement = au_agreement(features, corpus.directory)
    result.au_correlations = {label: float(r) for label, r in zip(AU_LABELS, agreement.correlations, strict=True)}
    _say(quiet, "      " + summary.report().splitlines()[-1])
    _say(quiet, "      " + agreement.report().replace("\n", "\n      "))
    t = step("features", t)

    train, test = features[:-heldout], features[-heldout:]
    _say(quiet, f"[3/5] training on {len(train)} utterances ({mixtures} mixtures): ML (EM), then MCTE")
    models: dict[str, LipsModel] = {}
    for criterion in progress(CRITERIA, total=len(CRITERIA), desc="training", quiet=quiet, unit="model"):
        settings = TrainSettings(mixtures=mixtures, criterion=criterion, random_state=seed, converter="gmm")
        model = train_model(train, settings, quiet=quiet)
        path = out / f"model-{criterion}.npz"
        model.save(path)
        models[criterion] = model
        result.files[f"model {criterion}"] = path
        _say(quiet, f"      {criterion}: {path} ({model.training.n_frames} frames)")
    t = step("training", t)

    _say(quiet, f"[4/5] converting {len(test)} held-out utterances in the three modes")
    result.errors["baseline"] = _baseline(models["mcte"], train, test)
    jobs = [(c, m) for c in CRITERIA for m in MODES]
    for criterion, mode in progress(jobs, total=len(jobs), desc="converting", quiet=quiet, unit="run"):
        result.errors.setdefault(criterion, {})[mode] = _score(models[criterion], test, mode)
    _say(quiet, _error_table(result.errors))
    t = step("conversion", t)

    if render:
        from avlips.animate import animate

        first = test[0]
        video = corpus.directory / f"{first.id}.mp4"
        sentence = corpus.sentences[-heldout]
        _say(quiet, f"[5/5] rendering held-out utterance {first.id} ({sentence!r}) with the MCTE model")
        both = animate(
            models["mcte"],
            audio=video,
            video=video,
            mode="speech+au",
            output=out / "heldout-speech+au.mp4",
            review=True,
            quiet=quiet,
        )
        speech = animate(models["mcte"], audio=video, mode="speech", output=out / "heldout-speech.mp4", quiet=quiet)
        result.files["speech+au video (original | converted)"] = both.output
        result.files["speech-only video"] = speech.output
        for note in both.notes + speech.notes:
            _say(quiet, f"      note: {note}")
        t = step("rendering", t)
    result.timings["total"] = round(time.perf_counter() - started, 2)
    result.files["results"] = out / "results.json"
    write_json(out / "results.json", result.to_dict(), allow_nan=True)
    _say(quiet, f"done in {result.timings['total']:.0f} s. Files:")
    result.files["corpus"] = corpus.directory
    result.files["features"] = out / "features"
    for what, path in result.files.items():
        _say(quiet, f"  {what:40s} {path}")
    if not quiet:
        sys.stdout.flush()
    return result


def _error_table(errors: dict[str, Any]) -> str:
    base = errors["baseline"]
    lines = [
        "      lips PCA trajectory error on held-out speech (MSE, Eq. 16; NMSE = MSE / variance of the truth)",
        f"      {'model':6s} {'mode':10s} {'MSE':>12s} {'NMSE':>7s} {'corr':>6s}",
        f"      {'mean':6s} {'baseline':10s} {base['mse']:12.4g} {base['nmse']:7.3f} {'':>6s}",
    ]
    for criterion in CRITERIA:
        for mode in MODES:
            e = errors[criterion][mode]
            lines.append(f"      {criterion:6s} {mode:10s} {e['mse']:12.4g} {e['nmse']:7.3f} {e['corr']:6.3f}")
    return "\n".join(lines)
