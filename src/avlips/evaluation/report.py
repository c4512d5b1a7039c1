"""From fold outcomes to figures: averaging over folds, relative improvements, ``report.json`` and ``report.md``."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from avlips.evaluation.avatar_metrics import AVATAR_KEYS
from avlips.evaluation.metrics import Metrics, average_folds, pool, relative_improvement
from avlips.evaluation.protocol import CLEAN, EvalSettings, FoldOutcome
from avlips.fileio import atomic_path

#: Table 1 of the paper: MSE by (mode, criterion, protocol).
PAPER_TABLE1: dict[tuple[str, str, str], float] = {
    ("speech", "ml", "closed"): 8.93e5,
    ("speech", "mcte", "closed"): 5.21e5,
    ("speech", "ml", "open"): 9.36e5,
    ("speech", "mcte", "open"): 7.62e5,
    ("au", "ml", "closed"): 6.03e5,
    ("au", "mcte", "closed"): 4.47e5,
    ("au", "ml", "open"): 7.23e5,
    ("au", "mcte", "open"): 6.45e5,
    ("speech+au", "ml", "closed"): 6.95e5,
    ("speech+au", "mcte", "closed"): 4.47e5,
    ("speech+au", "ml", "open"): 7.08e5,
    ("speech+au", "mcte", "open"): 5.96e5,
}
MODE_LABELS = {"speech": "Speech", "au": "AUs", "speech+au": "AUs + Speech", "none": "(no input)"}

MSE_NOTE = (
    "MSE is Eq. 16 with the squared norm: (1/T) sum_t ||yhat_t - y_t||^2, summed over the 20 PCA dimensions and "
    "averaged over frames (pooled over a fold's test utterances), in the PCA units of the fold's eigenlips basis "
    "(mouth crops in 0-255 pixel values); open-set figures are the unweighted mean over folds. The paper prints "
    "||.|| but its figures (1e5-1e6) only fit a squared norm. nmse divides the same squared error by the total "
    "variance of the true trajectory about its mean over the same frames; corr is Pearson's r per utterance and PCA "
    "dimension, averaged."
)


#: ``report.json``'s ``format`` and ``version`` (reports from before version 1 have neither; they read as version 1).
REPORT_FORMAT = "avlips-evaluation"
REPORT_VERSION = 1


def _fold_metrics(outcomes: Sequence[FoldOutcome]) -> dict[tuple[Any, ...], list[Metrics]]:
    groups: dict[tuple[Any, ...], list[Metrics]] = {}
    for o in outcomes:
        for (mode, crit, n_comp, cond), scores in o.scores.items():
            groups.setdefault((o.protocol, mode, crit, n_comp, cond), []).append(pool(scores))
    return groups


def _entry(key: tuple[Any, ...], per_fold: list[Metrics]) -> dict[str, Any]:
    protocol, mode, crit, n_comp, cond = key
    avg = average_folds(per_fold).to_dict()
    mses = np.array([m.mse for m in per_fold])
    return {
        "protocol": protocol,
        "mode": mode,
        "criterion": crit,
        "mixtures": n_comp,
        **cond.to_dict(),
        **avg,
        "mse_fold_std": float(mses.std()) if len(mses) > 1 else 0.0,
        "mse_folds": [float(x) for x in mses],
        "n_folds": len(per_fold),
    }


def summarise(
    outcomes: Sequence[FoldOutcome],
    settings: EvalSettings,
    *,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Average the folds into the report's figures (every one of them ends up in ``report.json``).

    Returns
    -------
    dict
        ``results`` (clean condition; GMM criteria and baselines ``mean`` and ``ridge``), ``robustness`` (noise and
        face loss, open protocol), ``improvements`` (speech+au over speech, MCTE over ML, with the paper's), ``folds``
        (ids tested, ids that fed each fitted piece, and any leak found), ``settings`` and ``extra``.
    """
    groups = _fold_metrics(outcomes)
    results: list[dict[str, Any]] = []
    robustness: list[dict[str, Any]] = []
    for key in sorted(groups, key=_sort_key):
        entry = _entry(key, groups[key])
        (results if key[4] == CLEAN else robustness).append(entry)

    def mse(protocol: str, mode: str, crit: str, n_comp: int | None) -> float:
        for e in results:
            if (e["protocol"], e["mode"], e["criterion"], e["mixtures"]) == (protocol, mode, crit, n_comp):
                return float(e["mse"]) if e["mse"] is not None else float("nan")
        return float("nan")

    improvements = []
    for protocol in settings.protocols:
        for n_comp in settings.mixtures:
            for crit in (*settings.criteria, *SYSTEMS):
                nc = None if crit in SYSTEMS else n_comp
                if crit in SYSTEMS and n_comp != settings.mixtures[0]:
                    continue
                if "speech" in settings.modes and "speech+au" in settings.modes:
                    ours = relative_improvement(mse(protocol, "speech", crit, nc), mse(protocol, "speech+au", crit, nc))
                    paper = _paper_gain(("speech", crit, protocol), ("speech+au", crit, protocol))
                    improvements.append(_gain("speech+au over speech", protocol, crit, "speech+au", nc, ours, paper))
            if "ml" in settings.criteria and "mcte" in settings.criteria:
                for mode in settings.modes:
                    ours = relative_improvement(mse(protocol, mode, "ml", n_comp), mse(protocol, mode, "mcte", n_comp))
                    paper = _paper_gain((mode, "ml", protocol), (mode, "mcte", protocol))
                    improvements.append(_gain("mcte over ml", protocol, "mcte", mode, n_comp, ours, paper))

    folds = []
    for o in outcomes:
        leaked = o.record.leaked(o.fold.test_ids) if o.protocol == "open" else {}
        folds.append(
            {
                "protocol": o.protocol,
                "index": o.fold.index,
                "test_ids": list(o.fold.test_ids),
                "n_train": len(o.fold.train_ids),
                "fitted_on": o.record.to_dict(),
                "leaked": leaked,
                "seconds": round(o.seconds, 3),
                "timings": o.timings,
                "training": o.training,
            }
        )
    avatar = _avatar_results(outcomes)
    trajectory = next((o.trajectory for o in outcomes if o.protocol == "open" and o.trajectory), None)
    if trajectory is None:
        trajectory = next((o.trajectory for o in outcomes if o.trajectory), None)
    return {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "mse_definition": MSE_NOTE,
        "settings": settings.to_dict(),
        "results": results,
        "robustness": robustness,
        "improvements": improvements,
        "paper_table1": [{"mode": m, "criterion": c, "protocol": p, "mse": v} for (m, c, p), v in PAPER_TABLE1.items()],
        "folds": folds,
        "avatar": avatar,
        "trajectory": trajectory,
        **dict(extra or {}),
    }


def _avatar_results(outcomes: Sequence[FoldOutcome]) -> list[dict[str, Any]]:
    """Per protocol, mode and converter: each fold's avatar scores pooled as ``avlips score`` pools them
    (:func:`avlips.evaluation.avatar_metrics.summarize`), then their mean and spread over the folds."""
    from avlips.evaluation.avatar_metrics import AvatarScore, summarize

    groups: dict[tuple[str, str, str], dict[int, list[AvatarScore]]] = {}
    for o in outcomes:
        for row in o.avatar:
            score = AvatarScore(**{k: v for k, v in row.items() if k not in ("mode", "converter")})
            folds = groups.setdefault((o.protocol, row["mode"], row["converter"]), {})
            folds.setdefault(o.fold.index, []).append(score)
    out = []
    for (protocol, mode, conv), by_fold in sorted(groups.items()):
        pooled = [summarize(scores) for _, scores in sorted(by_fold.items())]
        entry: dict[str, Any] = {
            "protocol": protocol, "mode": mode, "converter": conv, "n_utterances": sum(map(len, by_fold.values())),
        }  # fmt: skip
        for key in AVATAR_KEYS:
            per_fold = [p[key] for p in pooled if p[key] is not None]
            entry[key] = float(np.mean(per_fold)) if per_fold else None
            entry[f"{key}_fold_std"] = float(np.std(per_fold)) if len(per_fold) > 1 else None
        out.append(entry)
    return out


def _sort_key(key: tuple[Any, ...]) -> tuple[Any, ...]:
    protocol, mode, crit, n_comp, cond = key

    def rank(x: Any, order: Sequence[Any]) -> int:
        return list(order).index(x) if x in order else len(order)

    return (
        rank(protocol, ("closed", "open")),
        rank(mode, ("speech", "au", "speech+au", "none")),
        rank(crit, ("ml", "mcte", "neural", "ridge", "mean")),
        n_comp or 0,
        rank(cond.kind, ("clean", "noise", "face_lost")),
        rank(cond.noise, ("white", "babble")),
        -(cond.snr_db or 0.0),
        cond.lost_share or 0.0,
    )


def _paper_gain(base: tuple[str, str, str], new: tuple[str, str, str]) -> float | None:
    if base in PAPER_TABLE1 and new in PAPER_TABLE1:
        return relative_improvement(PAPER_TABLE1[base], PAPER_TABLE1[new])
    return None


def _gain(
    what: str, protocol: str, crit: str, mode: str, n_comp: int | None, ours: float, paper: float | None
) -> dict[str, Any]:
    return {
        "what": what,
        "protocol": protocol,
        "criterion": crit,
        "mode": mode,
        "mixtures": n_comp,
        "ours": None if not np.isfinite(ours) else float(ours),
        "paper": paper,
    }


# ------------------------------------------------------------------------------------------------------ writing


def write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def _fmt(x: float | None, kind: str = "mse") -> str:
    if x is None or not np.isfinite(x):
        return "—"
    if kind == "mse":
        return f"{x:.3g}"
    if kind == "pct":
        return f"{100 * x:+.1f}%"
    return f"{x:.3f}"


#: Systems fitted once per fold beside the GMM criteria, reported with ``mixtures`` None.
SYSTEMS = ("neural", "ridge")


def _ratio_table(
    results: Sequence[Mapping[str, Any]],
    protocols: Sequence[str],
    modes: Sequence[str],
    criteria: Sequence[str],
    n_comp: int,
) -> list[str]:
    """MSE over ridge's on the same folds and inputs: the strongest simple baseline, per mode."""
    fitted = {e["criterion"] for e in results}
    systems = [(c, n_comp) for c in criteria] + [(c, None) for c in SYSTEMS if c != "ridge" and c in fitted]
    lines = ["MSE over ridge's (same folds, same inputs; below 1 beats it):", ""]
    lines += [
        "| Mode | " + " | ".join(f"{c} {p}" for p in protocols for c, _ in systems) + " |",
        "|" + " --- |" * (len(systems) * len(protocols) + 1),
    ]
    for mode in modes:
        row = [MODE_LABELS[mode]]
        for p in protocols:
            ridge = _find(results, protocol=p, mode=mode, criterion="ridge")
            for c, n in systems:
                e = _find(results, protocol=p, mode=mode, criterion=c, mixtures=n)
                ok = e and ridge and e["mse"] is not None and ridge["mse"]
                row.append(_fmt(e["mse"] / ridge["mse"], "r") if ok and e and ridge else "—")
        lines.append("| " + " | ".join(row) + " |")
    return [*lines, ""]


def summarise_seeds(summaries: Sequence[Mapping[str, Any]], seeds: Sequence[int]) -> dict[str, Any]:
    """Mean and spread over seeds of every clean result, and of its ratio to ridge's on the same seed; and of the
    avatar scores (``avatar``: each seed's fold means, :func:`_avatar_results`).

    Each seed is a whole evaluation (its own folds, initialisation, MCTE order and neural draws); the spread is the
    standard deviation over seeds (``ddof=0``).
    """
    keyed: dict[tuple[Any, ...], list[tuple[float, float | None, float | None]]] = {}
    for summary in summaries:
        results = summary["results"]
        for e in results:
            if e["mse"] is None:
                continue
            ridge = _find(results, protocol=e["protocol"], mode=e["mode"], criterion="ridge")
            ratio = e["mse"] / ridge["mse"] if ridge and ridge["mse"] else None
            key = (e["protocol"], e["mode"], e["criterion"], e["mixtures"])
            keyed.setdefault(key, []).append((float(e["mse"]), ratio, e.get("articulation")))
    out = []
    for (protocol, mode, crit, n), vals in keyed.items():
        mses = np.array([v[0] for v in vals])
        ratios = np.array([v[1] for v in vals if v[1] is not None])
        arts = np.array([v[2] for v in vals if v[2] is not None])
        out.append(
            {
                "protocol": protocol,
                "mode": mode,
                "criterion": crit,
                "mixtures": n,
                "n_seeds": len(vals),
                "mse_mean": float(mses.mean()),
                "mse_std": float(mses.std()),
                "mse_seeds": mses.tolist(),
                "ratio_to_ridge_mean": float(ratios.mean()) if ratios.size else None,
                "ratio_to_ridge_std": float(ratios.std()) if ratios.size else None,
                "articulation_mean": float(arts.mean()) if arts.size else None,
            }
        )
    return {"seeds": list(seeds), "results": out, "avatar": _avatar_over_seeds(summaries)}


def _avatar_over_seeds(summaries: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    keyed: dict[tuple[str, str, str], list[Mapping[str, Any]]] = {}
    for summary in summaries:
        for e in summary.get("avatar") or []:
            keyed.setdefault((e["protocol"], e["mode"], e["converter"]), []).append(e)
    out = []
    for (protocol, mode, conv), entries in keyed.items():
        row: dict[str, Any] = {"protocol": protocol, "mode": mode, "converter": conv, "n_seeds": len(entries)}
        for key in AVATAR_KEYS:
            v = np.array([e[key] for e in entries if e.get(key) is not None], dtype=np.float64)
            row[f"{key}_mean"] = float(v.mean()) if v.size else None
            row[f"{key}_std"] = float(v.std()) if v.size else None
            row[f"{key}_seeds"] = v.tolist()
        out.append(row)
    return out


_AVATAR_HEADER = (
    "| protocol | mode | converter | jawOpen corr | mouth-set corr | every moving name | Rhubarb agreement "
    "| Rhubarb, speech frames |"
)


def _seed_table(seeds: Mapping[str, Any]) -> list[str]:
    lines = [f"## Over {len(seeds['seeds'])} seeds ({', '.join(map(str, seeds['seeds']))}): mean ± std", ""]
    lines += ["| protocol | mode | criterion | mixtures | mse | over ridge | articulation |", "|" + " --- |" * 7]
    for e in seeds["results"]:
        if e["criterion"] == "mean":
            continue
        ratio = (
            f"{e['ratio_to_ridge_mean']:.3f} ± {e['ratio_to_ridge_std']:.3f}"
            if e["ratio_to_ridge_mean"] is not None
            else "—"
        )
        lines.append(
            f"| {e['protocol']} | {e['mode']} | {e['criterion']} | {e['mixtures'] or '—'} | "
            f"{e['mse_mean']:.4g} ± {e['mse_std']:.2g} | {ratio} | {_fmt(e['articulation_mean'], 'r')} |"
        )
    avatar = seeds.get("avatar") or []
    if avatar:
        lines += ["", "Avatar outputs (each seed's mean over its folds), mean ± std over the seeds:", ""]
        lines += [_AVATAR_HEADER, "|" + " --- |" * 8]
        for a in avatar:
            cells = [
                "—" if a[f"{k}_mean"] is None else f"{a[f'{k}_mean']:.3f} ± {a[f'{k}_std']:.3f}" for k in AVATAR_KEYS
            ]
            lines.append(f"| {a['protocol']} | {a['mode']} | {a['converter']} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _find(entries: Sequence[Mapping[str, Any]], **want: Any) -> Mapping[str, Any] | None:
    for e in entries:
        if all(e.get(k) == v for k, v in want.items()):
            return e
    return None


def render_markdown(summary: Mapping[str, Any], *, figures: Sequence[str] = ()) -> str:
    """``report.md``: Table 1 with our figures, the relative improvements beside the paper's, and the rest."""
    s = summary["settings"]
    results = summary["results"]
    protocols = [p for p in ("closed", "open") if p in s["protocols"]]
    modes = s["modes"]
    criteria = s["criteria"]
    n0 = s["mixtures"][0]
    lines = ["# avlips evaluation", ""]
    info = summary.get("info", {})
    if info:
        lines.append(
            f"{info.get('n_utterances', '?')} utterances from `{info.get('features_dir', '?')}`; "
            f"avlips {info.get('version', '?')}; seed {s['seed']}; leave-{s['holdout']}-out for the open set; "
            f"wall time {info.get('seconds', 0.0):.0f} s with {info.get('jobs', 1)} job(s)."
        )
        merged = info.get("merged_from")
        if merged:  # avlips evaluate --merge: the tables are the first seed's, "Over N seeds" all of them
            lines.append(
                f"Merged from {len(merged)} seed reports ({', '.join(map(str, merged))}): the tables are seed "
                f"{s['seed']}'s, the section over seeds all of theirs."
            )
        training = info.get("engine", {}).get("training", {}) if isinstance(info.get("engine"), dict) else {}
        if "gmm_experts" in training:  # the paper's Table 1 is the plain GMM's (Eq. 10)
            lines.append(
                "The GMM with its linear experts (each mixture's lips mean moved by its regression on the inputs; "
                "the paper's GMM: `--no-gmm-experts`)."
                if training["gmm_experts"]
                else "The paper's GMM (Eq. 10: no linear experts)."
            )
        lines.append("")
    lines += [summary["mse_definition"], ""]

    for n_comp in s["mixtures"]:
        lines += [f"## Table 1: MSE of the converted lips trajectory, {n_comp} mixtures", ""]
        systems = [c for c in SYSTEMS if _find(results, criterion=c)]
        cols = [(c, p) for p in protocols for c in criteria] + [(c, p) for p in protocols for c in systems]
        head = "| Mode | " + " | ".join(f"{c.upper() if c in criteria else c} {p}" for c, p in cols) + " |"
        lines += [head, "|" + " --- |" * (len(cols) + 1)]
        for mode in modes:
            row = [MODE_LABELS[mode]]
            for c, p in cols:
                e = _find(results, protocol=p, mode=mode, criterion=c, mixtures=None if c in SYSTEMS else n_comp)
                row.append(_fmt(e["mse"] if e else None))
            lines.append("| " + " | ".join(row) + " |")
        lines += [""] + _ratio_table(results, protocols, modes, criteria, n_comp)
        means = [(p, _find(results, protocol=p, criterion="mean")) for p in protocols]
        lines.append("")
        lines.append(
            "Baseline without input, the training mean trajectory: "
            + ", ".join(f"{p} {_fmt(e['mse'] if e else None)}" for p, e in means)
            + "."
        )
        lines.append("")
        lines += ["Paper, Table 1 (LIPS 2008 corpus, one female speaker; its PCA units differ from ours):", ""]
        pcols = [(c, p) for p in protocols for c in criteria]
        lines += [
            "| Mode | " + " | ".join(f"{c.upper()} {p}" for c, p in pcols) + " |",
            "|" + " --- |" * (len(pcols) + 1),
        ]
        for mode in modes:
            lines.append(
                "| " + " | ".join([MODE_LABELS[mode]] + [_fmt(PAPER_TABLE1.get((mode, c, p))) for c, p in pcols]) + " |"
            )
        lines.append("")

    imps = summary["improvements"]
    if imps:
        lines += ["## Relative improvements (share of the MSE removed), ours and the paper's", ""]
        lines += ["| improvement | protocol | criterion | mode | mixtures | ours | paper |", "|" + " --- |" * 7]
        for g in imps:
            lines.append(
                f"| {g['what']} | {g['protocol']} | {g['criterion']} | {g['mode']} | {g['mixtures'] or '—'} | "
                f"{_fmt(g['ours'], 'pct')} | {_fmt(g['paper'], 'pct')} |"
            )
        lines.append("")

    seeds = summary.get("seeds")
    if seeds:
        lines += _seed_table(seeds)

    lines += ["## Normalised MSE, correlation and articulation", ""]
    lines += [
        "| protocol | mode | criterion | mixtures | mse | nmse | corr | articulation | mse fold std |",
        "|" + " --- |" * 9,
    ]
    for e in results:
        lines.append(
            f"| {e['protocol']} | {e['mode']} | {e['criterion']} | {e['mixtures'] or '—'} | {_fmt(e['mse'])} | "
            f"{_fmt(e['nmse'], 'r')} | {_fmt(e['corr'], 'r')} | {_fmt(e.get('articulation'), 'r')} | "
            f"{_fmt(e['mse_fold_std'])} |"
        )
    lines += [
        "",
        "articulation: the converted over the true standard deviation of the first 3 PCA coefficients per utterance "
        "(1: the mouth moves as much as the truth; a converter that mumbles stays well below).",
        "",
    ]

    avatar = summary.get("avatar") or []
    if avatar:
        lines += ["## Avatar outputs against the true video", ""]
        lines += [_AVATAR_HEADER, "|" + " --- |" * 8]

        def pm(a: Mapping[str, Any], key: str) -> str:
            std = a.get(f"{key}_fold_std")
            return _fmt(a.get(key), "r") + ("" if std is None else f" ± {std:.3f}")

        for a in avatar:
            lines.append(
                f"| {a['protocol']} | {a['mode']} | {a['converter']} | {pm(a, 'jaw_open_corr')} | "
                f"{pm(a, 'mouth_set_corr')} | {pm(a, 'all_names_corr')} | {pm(a, 'rhubarb_agreement')} | "
                f"{pm(a, 'rhubarb_speech_agreement')} |"
            )
        lines += [
            "",
            "Per test utterance, the predicted ARKit weights and Rhubarb cues against those measured on its own video "
            "(avlips.evaluation.avatar_metrics); means over the folds ± their standard deviation.",
            "",
        ]

    rob = summary["robustness"]
    if rob:
        lines += [f"## Robustness (open set, {n0} mixtures): MSE per mode and condition", ""]
        conds = ["clean"] + list(dict.fromkeys(e["condition"] for e in rob))
        cols2 = [(m, c) for m in modes for c in (*criteria, "ridge")]
        lines += ["| condition | " + " | ".join(f"{m} {c}" for m, c in cols2) + " |", "|" + " --- |" * (len(cols2) + 1)]
        pool_ = list(results) + list(rob)
        for cond in conds:
            row = [cond]
            for m, c in cols2:
                e = _find(
                    pool_, protocol="open", mode=m, criterion=c, condition=cond, mixtures=None if c == "ridge" else n0
                )
                row.append(_fmt(e["mse"] if e else None))
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
        lines.append(
            "Noise is added to the test utterances only, at the SNR over the whole utterance, and MFCCs are extracted "
            "again from the noisy audio; babble is the sum of "
            f"{s['babble_talkers']} training utterances of the fold. Face loss marks bursts of video frames "
            f"(mean {s['mean_burst']:g} frames) as untracked; on them every system (GMM, neural, ridge) uses speech "
            "alone, in AU mode too (avlips.modes: the one fallback rule)."
        )
        lines.append("")

    folds = summary["folds"]
    if folds:
        open_folds = [f for f in folds if f["protocol"] == "open"]
        leaks = [f for f in open_folds if f["leaked"]]
        tested = [i for f in open_folds for i in f["test_ids"]]
        lines += ["## Folds", ""]
        if open_folds:
            lines.append(
                f"{len(open_folds)} open folds; {len(tested)} tests of {len(set(tested))} distinct utterances; "
                + (
                    "no test utterance fed any fitted piece of its fold (eigenlips, normalisation, GMM, MCTE, "
                    "baselines, babble)."
                    if not leaks
                    else f"LEAK in folds {[f['index'] for f in leaks]}."
                )
            )
        secs = [f["seconds"] for f in folds]
        lines.append(f"Seconds per fold: mean {np.mean(secs):.1f}, max {np.max(secs):.1f}.")
        lines.append("")
    if figures:
        lines += ["## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in figures] + [""]
    for note in summary.get("notes", []):
        lines.append(f"- {note}")
    return "\n".join(lines).rstrip() + "\n"
