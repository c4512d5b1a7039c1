"""Scoring a trained model on new recordings of its speaker: ``avlips score`` and ``avlips train --heldout K``.

The evaluation (:mod:`avlips.evaluation.run`) trains on folds of a corpus; scoring takes one model as a user has it and
measures it on recordings it never saw, the way the evaluation's open protocol does: each utterance's truth is its
mouth crops projected on the model's own eigenlips basis, on the MFCC clock (:func:`avlips.model.inputs.
utterance_streams`), and each mode converts it through :func:`avlips.model.convert.convert_statics`, frames without
a face falling back on speech. Figures: the paper's MSE (Eq. 16, squared norm), NMSE, correlation and the
articulation ratio (:mod:`avlips.evaluation.metrics`). The ``results`` list of ``report.json`` has the shape of
``avlips evaluate``'s (``protocol`` is ``"score"``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from avlips.corpus import UtteranceFeatures
from avlips.errors import AvlipsError, naming_model
from avlips.evaluation.avatar_metrics import score_avatar, summarize
from avlips.evaluation.metrics import Metrics, pool, score_utterance
from avlips.fileio import atomic_path, check_output, write_json
from avlips.model.convert import check_gv, convert_targets, neural_converter
from avlips.model.inputs import utterance_streams
from avlips.model.io import CONVERTERS, LipsModel
from avlips.modes import MODES, check_mode, check_model_mode, mode_streams, uses_au

FORMAT = "avlips-score"
VERSION = 1


def model_modes(model: LipsModel) -> tuple[str, ...]:
    """The modes a model's input streams allow."""
    return tuple(m for m in MODES if set(mode_streams(m)) <= set(model.input_streams))


def scored_converters(model: LipsModel, converters: Sequence[str] | None = None) -> tuple[str, ...]:
    """The converters to score: those asked for, or every converter the model holds, its default first."""
    held = [model.converter] + [c for c in CONVERTERS if c != model.converter]
    return tuple(converters or [c for c in held if c == "gmm" or model.neural is not None])


def score_notes(model: LipsModel, utterances: Sequence[UtteranceFeatures]) -> list[str]:
    """What makes a score misleading: utterances the model was trained on (their scores are optimistic), and a face
    unlike the model's speaker's (the model is speaker dependent; the mouths of the first 20 utterances are measured,
    as ``animate`` measures a video's)."""
    from avlips.animate import OTHER_SPEAKER_RESIDUAL, eigenlips_residual, model_eigenlips

    some = utterances[:20]
    residual = eigenlips_residual(
        model_eigenlips(model),
        np.concatenate([u.mouth for u in some]),
        np.concatenate([np.asarray(u.face_valid, dtype=bool) for u in some]),
    )
    if residual > OTHER_SPEAKER_RESIDUAL:  # (another speaker's ids say nothing: GRID's speakers share sentences)
        return [
            f"the mouths in these recordings are unlike the model's speaker's (eigenlips residual {residual:.1f} grey "
            "levels): the model is speaker dependent, so these scores are of another person's speech"
        ]
    trained = set(model.training.settings.get("utterance_ids") or ())
    seen = [u.id for u in utterances if u.id in trained]
    if seen:
        return [
            f"{len(seen)} of the {len(utterances)} utterances {'was' if len(seen) == 1 else 'were'} trained on "
            f"(e.g. {seen[0]}): {'its score is' if len(seen) == 1 else 'their scores are'} "
            "optimistic; score recordings the model never saw (train --heldout K keeps some out)"
        ]
    return []


def score_model(
    model: LipsModel,
    utterances: Sequence[UtteranceFeatures],
    *,
    modes: Sequence[str] | None = None,
    converters: Sequence[str] | None = None,
    gv: str | None = None,
) -> list[dict[str, Any]]:
    """Score ``model`` on ``utterances`` in each mode and with each converter it holds.

    Parameters
    ----------
    model
        A trained model.
    utterances
        Feature files of recordings of the model's speaker (from ``avlips extract``), not trained on.
    modes
        Modes to score (default: every mode the model's inputs allow).
    converters
        ``"gmm"`` and/or ``"neural"`` (default: every converter the model holds, its default first).
    gv
        The GV correction of every conversion (``"off"``, ``"postfilter"``, ``"mlpg"``; :mod:`avlips.model.gv`);
        None: the model's default (``LipsModel.gv_default``).

    Returns
    -------
    list of dict
        One entry per (mode, converter): ``protocol`` "score", ``mode``, ``criterion`` (the model's training
        criterion for the GMM, "neural" for the neural converter), ``converter``, ``mse``, ``nmse``, ``corr``,
        ``articulation``, ``n_frames``, ``n_utterances``, ``per_utterance`` (id, mse, articulation).
    """
    if not utterances:
        raise AvlipsError("no utterances to score")
    modes = tuple(modes or model_modes(model))
    converters = scored_converters(model, converters)
    for c in converters:
        if c not in CONVERTERS or (c == "neural" and model.neural is None):
            have = "gmm and neural" if model.neural is not None else "gmm"
            raise AvlipsError(f"the model holds no {c!r} converter; it has {have}")
    streams = [(u.id, utterance_streams(u, model)) for u in utterances]
    with_shape = model.shape is not None and model.shape.calibration is not None
    with_shape = with_shape and all(u.lip_shape is not None for u in utterances)
    out = []
    for mode in modes:
        for conv in converters:
            scores = []
            avatar = []
            for utt, (uid, a) in zip(utterances, streams, strict=True):
                statics = {n: a[n] for n in model.input_streams if n in a}
                missing = ~np.asarray(a.face_valid, dtype=bool) if uses_au(mode) else None
                pred = convert_targets(
                    model, statics, mode, au_missing=missing, converter=conv, shape=with_shape, gv=gv
                )
                scores.append(score_utterance(uid, pred["lips"], a["lips"]))
                if with_shape:
                    # the trajectory starts at the aligned streams' first frame: put it back on the audio's clock
                    coefs = np.concatenate([np.repeat(pred["shape"][:1], a.first_frame, axis=0), pred["shape"]])
                    avatar.append(score_avatar(model, utt, coefs))
            m: Metrics = pool(scores)
            out.append(
                {
                    "protocol": "score",
                    "mode": mode,
                    "criterion": "neural" if conv == "neural" else model.training.criterion,
                    "converter": conv,
                    "mixtures": model.training.mixtures if conv == "gmm" else None,
                    "condition": "clean",
                    "gv": model.gv_default if gv is None else gv,
                    **m.to_dict(),
                    "avatar": summarize(avatar, model) if avatar else None,
                    "per_utterance": [
                        {
                            "id": s.id,
                            "mse": s.mse,
                            "articulation": None if not np.isfinite(s.articulation) else s.articulation,
                        }
                        for s in scores
                    ],
                }
            )
    return out


def render_score_markdown(report: Mapping[str, Any]) -> str:
    """``report.md`` of a score: one table of every mode and converter."""
    info = report["info"]
    lines = [
        "# avlips score",
        "",
        f"Model `{info['model']}` on {info['n_utterances']} utterances of `{info['features_dir']}` "
        f"(avlips {info['version']}, {info['seconds']:.1f} s); GV correction of the lips: {info.get('gv', 'off')}.",
        "",
        *[f"**Note.** {n}\n" for n in report.get("notes", [])],
        "| mode | converter | criterion | mse | nmse | corr | articulation |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for e in report["results"]:

        def f(x: Any, spec: str) -> str:
            return "—" if x is None else format(x, spec)

        lines.append(
            f"| {e['mode']} | {e['converter']} | {e['criterion']} | {f(e['mse'], '.4g')} | {f(e['nmse'], '.3f')} | "
            f"{f(e['corr'], '.3f')} | {f(e['articulation'], '.2f')} |"
        )
    avatar = [e for e in report["results"] if e.get("avatar")]
    if avatar:
        lines += [
            "",
            "Avatar outputs against the true video (`avlips.evaluation.avatar_metrics`): correlation of the predicted "
            "and measured ARKit `jawOpen` per utterance, the mean over the mouth names that move, the share of "
            "frames with the same Rhubarb cue (pauses, X in both, included, and the speech frames alone).",
            "",
            "| mode | converter | jawOpen corr | mouth-set corr | Rhubarb agreement | Rhubarb, speech frames |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for e in avatar:
            a = e["avatar"]
            lines.append(
                f"| {e['mode']} | {e['converter']} | {f(a['jaw_open_corr'], '.3f')} | "
                f"{f(a['mouth_set_corr'], '.3f')} | {f(a['rhubarb_agreement'], '.3f')} | "
                f"{f(a.get('rhubarb_speech_agreement'), '.3f')} |"
            )
    lines += [
        "",
        "MSE: Eq. 16 with a squared norm, in the model's eigenlips units, pooled over frames; "
        "articulation: converted over true standard deviation of the first 3 PCA coefficients.",
        "",
    ]
    return "\n".join(lines)


def score(
    model: str | os.PathLike[str] | LipsModel,
    features_dir: str | os.PathLike[str],
    output: str | os.PathLike[str],
    *,
    modes: Sequence[str] | None = None,
    converters: Sequence[str] | None = None,
    gv: str | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """``avlips score``: score a model file on a folder of feature files, write ``report.json`` and ``report.md``.

    Outputs are checked before any work (a folder that cannot be written, or that is an input, is refused).
    """
    from avlips import __version__
    from avlips.corpus import load_features_dir

    t0 = time.perf_counter()
    out = Path(output)
    inputs = {} if isinstance(model, LipsModel) else {"model": model}
    for name in ("report.json", "report.md"):
        check_output(out / name, what="score report", inputs=inputs, outside={"features folder": features_dir})
    lips_model = model if isinstance(model, LipsModel) else LipsModel.load(model)
    # a GV choice the model cannot serve, before the features load
    source = None if isinstance(model, LipsModel) else str(model)
    check_gv(lips_model, gv, source, converters=scored_converters(lips_model, converters))
    with naming_model(source):  # modes and converters the model cannot serve: before the features load too
        for mode in modes or ():
            check_model_mode(lips_model.layout.names, check_mode(mode))
        for name, chosen in (("modes", modes), ("converters", converters)):
            if chosen is not None and len(set(chosen)) != len(chosen):
                raise AvlipsError(f"{name} repeat: {', '.join(chosen)}")
        for converter in converters or ():
            if converter == "neural":
                neural_converter(lips_model)
            elif converter != "gmm":
                raise AvlipsError(f"unknown converter {converter!r}; use gmm or neural")
    utterances = load_features_dir(features_dir)
    if log:
        log(f"scoring on {len(utterances)} utterances")
    with naming_model(source):
        results = score_model(lips_model, utterances, modes=modes, converters=converters, gv=gv)
    notes = score_notes(lips_model, utterances)
    report = {
        "format": FORMAT,
        "version": VERSION,
        "info": {
            "model": str(model) if not isinstance(model, LipsModel) else "(in memory)",
            "features_dir": str(features_dir),
            "n_utterances": len(utterances),
            "gv": lips_model.gv_default if gv is None else gv,
            "utterance_ids": [u.id for u in utterances],
            "version": __version__,
            "seconds": round(time.perf_counter() - t0, 3),
        },
        "results": results,
        "notes": notes,
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "report.json", report)
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text(render_score_markdown(report), encoding="utf-8")
    return report
