"""One report over seeds from evaluations run one seed at a time (``avlips evaluate --merge``).

``avlips evaluate --seeds 0,1,2`` runs every seed in one process; on a shared machine the seeds are often run apart
(``--seed 0``, ``--seed 1``, ...), each into its own report folder. :func:`merge_reports` reads their
``report.json`` files, checks that they are the same evaluation but for the seed (the protocol settings, the engine,
the features and their number), and writes a report whose figures are the first seed's and whose ``seeds`` section
is the mean and spread over all of them (:func:`avlips.evaluation.report.summarise_seeds`), as ``--seeds`` writes it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from avlips.errors import AvlipsError
from avlips.evaluation.report import render_markdown, summarise_seeds, write_text
from avlips.fileio import check_output, writable_folder, write_json

#: A report.json larger than this is no report of ours (a 3-mode open protocol's is about 1 MB).
MAX_REPORT_BYTES = 256 * 1024 * 1024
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
    if size > MAX_REPORT_BYTES:
        raise AvlipsError(f"{path}: {size} bytes is too large for a report.json (at most {MAX_REPORT_BYTES})")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise AvlipsError(f"{path}: not a readable report.json ({exc})") from exc
    if not (
        isinstance(doc, dict)
        and isinstance(doc.get("settings"), dict)
        and isinstance(doc.get("results"), list)
        and isinstance(doc.get("info"), dict)
        and isinstance(doc["settings"].get("seed"), int)
    ):
        raise AvlipsError(f"{path}: not an `avlips evaluate` report (settings, seed, results and info expected)")
    doc["_path"] = str(path)
    return doc


def merge_reports(folders: Sequence[str | os.PathLike[str]], report_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Write ``report_dir``/report.json and report.md over the seeds of ``folders``' reports; the merged summary.

    Raises
    ------
    AvlipsError
        Fewer than two reports, a report that is unreadable or not an evaluation, two of the same seed, reports
        of different evaluations (naming the first setting that differs), or a report folder among the inputs.
    """
    if len(folders) < 2:
        raise AvlipsError(f"--merge needs the reports of two seeds or more, got {len(folders)}")
    out = writable_folder(report_dir, what="the report folder", create=False)
    reports = [read_report(f) for f in folders]
    for name in ("report.json", "report.md"):
        check_output(out / name, what="report file", inputs={f"report {r['_path']}": r["_path"] for r in reports})
    first = reports[0]
    seen: dict[int, str] = {}
    for r in reports:
        seed = r["settings"]["seed"]
        if seed in seen:
            raise AvlipsError(f"{r['_path']}: seed {seed} again (also {seen[seed]}); merge one report per seed")
        seen[seed] = r["_path"]
        for key in sorted(set(first["settings"]) | set(r["settings"])):
            if key != "seed" and first["settings"].get(key) != r["settings"].get(key):
                raise AvlipsError(
                    f"{r['_path']}: another evaluation than {first['_path']} (settings.{key}: "
                    f"{r['settings'].get(key)!r:.80} against {first['settings'].get(key)!r:.80})"
                )
        for key in SAME_INFO:
            if first["info"].get(key) != r["info"].get(key):
                raise AvlipsError(f"{r['_path']}: another evaluation than {first['_path']} (info.{key} differs)")
    seeds = [r["settings"]["seed"] for r in reports]
    summary = {k: v for k, v in first.items() if k != "_path"}
    summary["seeds"] = summarise_seeds(reports, seeds)
    summary["info"] = {
        **first["info"],
        "merged_from": [r["_path"] for r in reports],
        "seconds_per_seed": [r["info"].get("seconds") for r in reports],
    }
    write_json(out / "report.json", summary)
    write_text(out / "report.md", render_markdown(summary, figures=[]))
    return summary
