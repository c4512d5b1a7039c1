"""Figures of the evaluation report (matplotlib, Agg backend, no pyplot state): Fig. 6, Fig. 7 and robustness.

Each function draws onto a fresh :class:`matplotlib.figure.Figure` and writes a PNG atomically.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from avlips.errors import InputShapeError
from avlips.fileio import atomic_path

#: Labels of the four lip AUs (the paper's Fig. 5 names and numbers).
AU_LABELS = ("AU0 upper lip raiser", "AU1 jaw lowerer", "AU2 lip stretcher", "AU4 lip corner depressor")
MODE_COLOURS = {"speech": "tab:blue", "au": "tab:orange", "speech+au": "tab:green"}


def _save(fig: Figure, path: str | os.PathLike[str]) -> None:
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)


def au_histograms(
    path: str | os.PathLike[str],
    speakers: Mapping[str, np.ndarray],
    *,
    bins: int | None = None,
    title: str = "Distribution of the four lip AUs per speaker (cf. the paper's Fig. 6)",
) -> None:
    """Fig. 6: normalised histograms of each lip AU, one curve per speaker.

    Parameters
    ----------
    path
        PNG to write.
    speakers
        Speaker label to ``(N, 4)`` AU frames (all frames of all its utterances).
    bins
        Histogram bins over the range the speakers share (default: about twice the square root of the smallest
        speaker's frame count, between 12 and 40).
    title
        Figure title.
    """
    if not speakers:
        raise InputShapeError("no speakers to plot")
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in speakers.items()}
    for k, v in arrays.items():
        if v.ndim != 2 or v.shape[1] != 4 or v.shape[0] == 0:
            raise InputShapeError(f"AUs of {k!r} must be (N, 4) with N > 0, got {v.shape}")
    if bins is None:
        bins = int(np.clip(2 * np.sqrt(min(len(v) for v in arrays.values())), 12, 40))
    fig = Figure(figsize=(10, 6.5), layout="constrained")
    axes = fig.subplots(2, 2)
    for d, ax in enumerate(axes.ravel()):
        lo = min(float(np.percentile(v[:, d], 0.5)) for v in arrays.values())
        hi = max(float(np.percentile(v[:, d], 99.5)) for v in arrays.values())
        if hi <= lo:
            hi = lo + 1e-6
        edges = np.linspace(lo, hi, bins + 1)
        for k, v in arrays.items():
            hist, _ = np.histogram(np.clip(v[:, d], lo, hi), bins=edges)
            ax.step(edges[:-1], hist / max(1, hist.sum()), where="post", label=f"{k} ({len(v)} frames)")
        ax.set_title(AU_LABELS[d], fontsize=10)
        ax.set_xlabel("AU value")
        ax.set_ylabel("share of frames")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title, fontsize=11)
    _save(fig, path)


def trajectories(
    path: str | os.PathLike[str],
    trajectory: Mapping[str, Any],
    *,
    frame_rate: float,
    converted: Sequence[str] | None = None,
) -> None:
    """Fig. 7: the four AUs and the first PCA coefficient of an utterance, true and converted.

    Parameters
    ----------
    path
        PNG to write.
    trajectory
        ``{"id", "au": (T, 4), "lips0": (T,), "converted_lips0": {"mode/criterion": (T,)}}`` as the evaluation
        keeps it.
    frame_rate
        Frames per second of the trajectory (the MFCC clock).
    converted
        Which ``mode/criterion`` curves to draw (default: all).
    """
    au = np.asarray(trajectory["au"], dtype=np.float64)
    lips0 = np.asarray(trajectory["lips0"], dtype=np.float64)
    if au.ndim != 2 or au.shape[1] != 4 or lips0.shape != (au.shape[0],):
        raise InputShapeError(f"trajectory AUs {au.shape} and PCA {lips0.shape} do not match")
    t = np.arange(len(lips0)) / frame_rate
    conv = dict(trajectory.get("converted_lips0", {}))
    keys = list(converted) if converted is not None else list(conv)
    fig = Figure(figsize=(10, 9), layout="constrained")
    axes = fig.subplots(5, 1, sharex=True)
    for d in range(4):
        axes[d].plot(t, au[:, d], color="black", lw=1.2)
        axes[d].set_ylabel(AU_LABELS[d].split(" ", 1)[0])
        axes[d].set_title(AU_LABELS[d], fontsize=9, loc="left")
        axes[d].grid(alpha=0.3)
    ax = axes[4]
    ax.plot(t, lips0, color="black", lw=2.0, label="true (crops on the fold's basis)")
    for k in keys:
        mode, _, crit = k.partition("/")
        ax.plot(
            t,
            np.asarray(conv[k], dtype=np.float64),
            color=MODE_COLOURS.get(mode, None),
            ls="-" if crit == "mcte" else "--",
            lw=1.0,
            label=f"converted, {mode} {crit.upper()}",
        )
    ax.set_ylabel("PCA 1")
    ax.set_xlabel("time (s)")
    ax.set_title("first eigenlips coefficient", fontsize=9, loc="left")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.suptitle(f"AUs and first PCA coefficient of {trajectory.get('id', '?')} (cf. the paper's Fig. 7)", fontsize=11)
    _save(fig, path)


def robustness(
    path: str | os.PathLike[str],
    entries: Sequence[Mapping[str, Any]],
    clean: Sequence[Mapping[str, Any]],
    *,
    criterion: str = "ml",
) -> None:
    """Open-set MSE per mode under noise (against SNR, white and babble) and under face loss (against the share lost).

    Parameters
    ----------
    path
        PNG to write.
    entries
        The report's ``robustness`` entries (keys ``mode``, ``criterion``, ``kind``, ``noise``, ``snr_db``,
        ``lost_share``, ``mse``).
    clean
        The report's open-protocol clean ``results``, drawn as the reference (infinite SNR, nothing lost).
    criterion
        Which criterion's curves are solid; ``ridge`` is always drawn dotted for comparison.
    """
    fig = Figure(figsize=(12, 4.2), layout="constrained")
    ax_w, ax_b, ax_f = fig.subplots(1, 3, sharey=True)
    modes = list(dict.fromkeys(e["mode"] for e in entries))
    if not modes:
        raise InputShapeError("no robustness results to plot")
    clean_mse = {(e["mode"], e["criterion"]): e["mse"] for e in clean}
    snr_inf = 30.0  # where "clean" is drawn on the SNR axis
    for crit, ls in ((criterion, "-"), ("ridge", ":")):
        for mode in modes:
            colour = MODE_COLOURS.get(mode)
            ref = clean_mse.get((mode, crit))
            for ax, noise in ((ax_w, "white"), (ax_b, "babble")):
                pts = sorted(
                    (e["snr_db"], e["mse"])
                    for e in entries
                    if e["mode"] == mode and e["criterion"] == crit and e.get("noise") == noise and e["mse"] is not None
                )
                if ref is not None:
                    pts = [*pts, (snr_inf, ref)]
                if pts:
                    x, y = zip(*sorted(pts), strict=True)
                    ax.plot(x, y, ls=ls, marker="o", ms=3, color=colour, label=f"{mode} {crit}")
            pts = sorted(
                (e["lost_share"], e["mse"])
                for e in entries
                if e["mode"] == mode
                and e["criterion"] == crit
                and e.get("kind") == "face_lost"
                and e["mse"] is not None
            )
            if ref is not None:
                pts = [(0.0, ref), *pts]
            if pts:
                x, y = zip(*pts, strict=True)
                ax_f.plot(100 * np.array(x), y, ls=ls, marker="o", ms=3, color=colour, label=f"{mode} {crit}")
    for ax, noise in ((ax_w, "white"), (ax_b, "babble")):
        ax.set_title(f"{noise} noise", fontsize=10)
        ax.set_xlabel("SNR (dB); leftmost point (30): clean")
        ax.invert_xaxis()
        ax.grid(alpha=0.3)
    ax_w.set_ylabel("open-set MSE (PCA units)")
    ax_f.set_title("face tracking lost (bursts)", fontsize=10)
    ax_f.set_xlabel("share of test frames lost (%)")
    ax_f.grid(alpha=0.3)
    ax_f.legend(fontsize=7)
    fig.suptitle(f"Robustness: solid {criterion.upper()} GMM, dotted ridge baseline", fontsize=11)
    _save(fig, path)
