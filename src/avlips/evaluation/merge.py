"""One report over seeds from evaluations run one seed at a time (``avlips evaluate --merge``).

``avlips evaluate --seeds 0,1,2`` runs every seed in one process; on a shared machine the seeds are often run apart
(``--seed 0``, ``--seed 1``, ...), each into its own report folder. :func:`merge_reports` reads their
``report.json`` files, checks that they are the same evaluation but for the seed (the protocol settings, the engine,
the features and their number), and writes a report whose figures are the first seed's and whose ``seeds`` section
is the mean and spread over all of them (:func:`avlips.evaluation.report.summarise_seeds`), as ``--seeds`` writes it.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from avlips.errors import AvlipsError
from avlips.evaluation.report import REPORT_FORMAT, REPORT_VERSION, render_markdown, summarise_seeds, write_text
from avlips.fileio import check_output, writable_folder, write_json

#: A report.json larger than this is no report of ours (a 3-mode open protocol's is about 1.2 MB).
MAX_REPORT_BYTES = 32 * 1024 * 1024
#: What must agree between the merged reports (``info`` keys beside the whole ``settings`` but its seed).
SAME_INFO = ("engine", "n_utterances", "feature_config")


def read_report(folder: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``report.json`` of a report folder (or the file itself), checked to be an ``avlips evaluate`` report."""
    path = Path(folder)
    if path.is_dir():
        path = path / "report.json"
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise AvlipsError(f"{path}: no report here ({exc.strerror or exc})") from exc
    if not path.is_file():
        raise AvlipsError(f"{path}: not a regular file")
    if size > MAX_REPORT_BYTES:
        raise AvlipsError(f"{path}: {size} bytes is too large for a report.json (at most {MAX_REPORT_BYTES})")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise AvlipsError(f"{path}: not a readable report.json ({exc})") from exc
    if isinstance(doc, dict) and doc.get("format", REPORT_FORMAT) != REPORT_FORMAT:
        raise AvlipsError(f"{path}: a {doc.get('format')!r:.40} file, not an `avlips evaluate` report")
    version = doc.get("version", REPORT_VERSION) if isinstance(doc, dict) else REPORT_VERSION
    if type(version) is not int or version != REPORT_VERSION:  # (True == 1 and 1.0 == 1 in Python)
        raise AvlipsError(
            f"{path}: report format version {doc.get('version')!r:.20}; this avlips reads version {REPORT_VERSION} "
            "(run the evaluation again with this version)"
        )
    if not (
        isinstance(doc, dict)
        and isinstance(doc.get("settings"), dict)
        and isinstance(doc.get("results"), list)
        and isinstance(doc.get("info"), dict)
        and type(doc["settings"].get("seed")) is int
    ):
        raise AvlipsError(f"{path}: not an `avlips evaluate` report (settings, seed, results and info expected)")
    for e in doc["results"]:
        if not (
            isinstance(e, dict)
            and all(isinstance(e.get(k), str) for k in ("protocol", "mode", "criterion"))
            and (e.get("mixtures") is None or type(e.get("mixtures")) is int)
            and (e.get("mse") is None or (isinstance(e.get("mse"), (int, float)) and math.isfinite(e["mse"])))
            and "mse" in e
        ):
            raise AvlipsError(f"{path}: a malformed result {e!r:.120}")
    keys = [_key(e) for e in doc["results"]]
    twice = sorted({k for k in keys if keys.count(k) > 1}, key=str)
    if twice:
        raise AvlipsError(f"{path}: the result {'/'.join(map(str, twice[0][:3]))} twice (a damaged report?)")
    avatar = doc.get("avatar") or []
    if not isinstance(avatar, list) or not all(
        isinstance(a, dict) and all(isinstance(a.get(k), str) for k in ("protocol", "mode", "converter"))
        for a in avatar
    ):
        raise AvlipsError(f"{path}: malformed avatar scores")
    if doc.get("seeds") is not None:
        raise AvlipsError(f"{path}: already a report over seeds {doc['seeds'].get('seeds')!r:.60}; merge seed reports")
    doc["_path"] = str(path.absolute())
    return doc


def _key(result: dict[str, Any]) -> tuple[Any, ...]:
    return result["protocol"], result["mode"], result["criterion"], result.get("mixtures")


def _without_mse(report: dict[str, Any]) -> set[tuple[Any, ...]]:
    """The result rows without a figure (``mse`` null): the same in every seed's report of one evaluation."""
    return {_key(e) for e in report["results"] if e.get("mse") is None}


def _rows(report: dict[str, Any]) -> tuple[set[tuple[Any, ...]], set[tuple[Any, ...]]]:
    """The result rows a report holds, and its avatar rows with their score names: what a merge must find in each."""
    results = {_key(e) for e in report["results"]}
    avatar = {(a["protocol"], a["mode"], a["converter"], *sorted(a)) for a in report.get("avatar") or []}
    return results, avatar


def _test_ids(report: dict[str, Any]) -> list[str]:
    return sorted(i for f in report.get("folds") or [] if isinstance(f, dict) for i in f.get("test_ids") or [])


def merge_reports(folders: Sequence[str | os.PathLike[str]], report_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Write ``report_dir``/report.json and report.md over the seeds of ``folders``' reports; the merged summary.

    Raises
    ------
    AvlipsError
        Fewer than two reports, a report that is unreadable, not an evaluation or already over seeds, two of the
        same seed, reports of different evaluations (a setting, the engine, the features, the result rows, the
        avatar scores or the test utterances differ), a report folder among the inputs, or an output folder that
        holds a seed's own report.
    """
    if len(folders) < 2:
        raise AvlipsError(f"--merge needs the reports of two seeds or more, got {len(folders)}")
    out = writable_folder(report_dir, what="the report folder", create=False)
    reports = [read_report(f) for f in folders]
    for name in ("report.json", "report.md"):
        seed_reports = {f"report of seed {r['settings']['seed']}": r["_path"] for r in reports}
        check_output(out / name, what="report file", inputs=seed_reports)
    if (out / "report.json").exists():
        try:
            merged_before = "merged_from" in json.loads((out / "report.json").read_text(encoding="utf-8"))["info"]
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError):
            merged_before = False
        if not merged_before:  # a seed's own report (and its figures) would be overwritten
            raise AvlipsError(f"{out / 'report.json'}: a report is there already; merge into another folder")
    first = reports[0]
    seen: dict[int, str] = {}
    for r in reports:
        seed = r["settings"]["seed"]
        if seed in seen:
            raise AvlipsError(f"{r['_path']}: seed {seed} again (also {seen[seed]}); merge one report per seed")
        seen[seed] = r["_path"]
        # the settings first: they say what differs (other rows or test utterances follow from them)
        differ = [
            f"settings.{key}: {r['settings'].get(key)!r:.60} against {first['settings'].get(key)!r:.60}"
            for key in sorted(set(first["settings"]) | set(r["settings"]))
            if key != "seed" and first["settings"].get(key) != r["settings"].get(key)
        ] + [f"info.{key} differs" for key in SAME_INFO if first["info"].get(key) != r["info"].get(key)]
        if differ:
            raise AvlipsError(f"{r['_path']}: another evaluation than {first['_path']} ({'; '.join(differ)})")
        if _rows(r) != _rows(first):
            raise AvlipsError(
                f"{r['_path']}: other results or avatar scores than {first['_path']} (another version or evaluation)"
            )
        gaps = _without_mse(r) ^ _without_mse(first)
        if gaps:
            row = "/".join(map(str, sorted(gaps, key=str)[0][:3]))
            raise AvlipsError(
                f"{r['_path']}: the result {row} has a figure in one report and none in the other ({first['_path']}):"
                " a damaged report? (the merge would take its mean over fewer seeds than it names)"
            )
        if _test_ids(r) != _test_ids(first):
            raise AvlipsError(f"{r['_path']}: other test utterances than {first['_path']}")
    seeds = [r["settings"]["seed"] for r in reports]
    summary = {"format": REPORT_FORMAT, "version": REPORT_VERSION, **{k: v for k, v in first.items() if k != "_path"}}
    summary["info"] = {
        **first["info"],
        "merged_from": [r["_path"] for r in reports],
        "seconds_per_seed": [r["info"].get("seconds") for r in reports],
    }
    try:  # everything is made before anything is written
        summary["seeds"] = summarise_seeds(reports, seeds)
        markdown = render_markdown(summary, figures=[])
        json.dumps(summary, allow_nan=False)  # a figure of inf or NaN in a report: refused here, not mid-write
    except (KeyError, TypeError, ValueError, ZeroDivisionError) as exc:
        names = ", ".join(r["_path"] for r in reports)
        raise AvlipsError(f"cannot merge {names}: a report lacks what `avlips evaluate` writes ({exc!r:.80})") from exc
    write_json(out / "report.json", summary)
    write_text(out / "report.md", markdown)
    return summary
