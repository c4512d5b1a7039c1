"""Writing a synthetic talking-head corpus: mp4 clips with speech, and their true mouth parameters beside them.

Utterance ``i`` of a corpus with seed ``s`` depends only on ``(s, i)`` (its random generator is spawned from
``SeedSequence(s)`` at index ``i``), so a corpus of 10 utterances is the first 10 of one of 30 with the same seed.

Files, for each utterance ``<id>`` (e.g. ``syn007_pbaf2n``, the GRID-like initials of its sentence):

``<id>.mp4``
    H.264 video, 360x288 at 25 fps, with the speech as its AAC audio track.
``<id>.mouth.npz``
    The ground truth (:func:`load_mouth_params`): ``params (T, 5)`` (:data:`~avlips.synth.articulation.PARAM_NAMES`),
    ``au_targets (T, 4)`` (what each of the four AUs should follow), ``times (T,)``, ``pose (T, 3)`` (head rotation
    in degrees, shift in pixels), the phoneme timings, and metadata (sentence, seed, column names).
``<id>.mouth.csv``
    The same per-frame values as text: ``time``, the five parameters, the pose.
``<id>.phonemes.tsv``
    ``start``, ``end`` (seconds) and eSpeak ``phoneme`` per line.

and ``synth-corpus.json``, the corpus manifest (seed, utterances, sentences, settings).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from avlips.errors import FeatureError, InputShapeError, MediaError
from avlips.fileio import atomic_path, load_npz, save_npz, writable_folder
from avlips.progress import progress
from avlips.synth.articulation import (
    AU_DRIVERS,
    CORNER,
    PARAM_NAMES,
    au_driving_parameters,
    clip_parameters,
    expression_drift,
    mouth_trajectory,
)
from avlips.synth.face import FRAME_SIZE, FaceRig, face_rig, render_frame
from avlips.synth.speech import PAUSE, Speech, random_sentence, speakable, synthesize

MOUTH_FORMAT = "avlips-synth-mouth"
MOUTH_VERSION = 1
MANIFEST_NAME = "synth-corpus.json"
POSE_NAMES: tuple[str, ...] = ("rotation_deg", "shift_x_px", "shift_y_px")

PathLike = str | os.PathLike[str]


@dataclass(frozen=True)
class SynthSettings:
    """How utterances are generated (all but the seed and the count).

    Attributes
    ----------
    fps : float
        Video frame rate (GRID's 25).
    lead, tail : float
        Seconds of silence, mouth closed, before and after the speech (the feature extractor takes the neutral
        shape from the first frames).
    rate_range : tuple of int
        Speaking rate drawn per utterance, words per minute.
    pitch_range : tuple of int
        espeak-ng base pitch drawn per utterance.
    variability : float
        Scale of speaker variability in the mouth targets (see :func:`~avlips.synth.articulation.mouth_trajectory`).
    head_motion : float
        Scale of the head motion (1: up to about 2 degrees and 3 pixels).
    expression : float
        Largest slow smile or frown added to the lip corners over an utterance
        (:func:`~avlips.synth.articulation.expression_drift`); 0 for none.
    """

    fps: float = 25.0
    lead: float = 0.5
    tail: float = 0.4
    rate_range: tuple[int, int] = (135, 175)
    pitch_range: tuple[int, int] = (40, 60)
    variability: float = 1.0
    head_motion: float = 1.0
    expression: float = 0.6

    def to_dict(self) -> dict[str, Any]:
        return {
            "fps": self.fps,
            "lead": self.lead,
            "tail": self.tail,
            "rate_range": list(self.rate_range),
            "pitch_range": list(self.pitch_range),
            "variability": self.variability,
            "head_motion": self.head_motion,
            "expression": self.expression,
        }


@dataclass(frozen=True)
class SynthUtterance:
    """Everything about one synthetic utterance except its pixels (:func:`render_utterance` draws those).

    Attributes
    ----------
    id, sentence : str
        Utterance id (``syn007_pbaf2n``) and the sentence spoken.
    speech : Speech
        The waveform and phoneme timings, silence padding included.
    times : numpy.ndarray
        ``(T,)`` frame times in seconds, ``k / fps``.
    fps : float
        Frame rate.
    params : numpy.ndarray
        ``(T, 5)`` true mouth parameters per frame, :data:`~avlips.synth.articulation.PARAM_NAMES`.
    pose : numpy.ndarray
        ``(T, 3)`` head motion per frame, :data:`POSE_NAMES`.
    """

    id: str
    sentence: str
    speech: Speech
    times: np.ndarray
    fps: float
    params: np.ndarray
    pose: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.times.shape[0])

    @property
    def au_targets(self) -> np.ndarray:
        """``(T, 4)``: the value each AU of ``AU_NAMES`` should follow (:data:`AU_DRIVERS`)."""
        return au_driving_parameters(self.params)


def make_folder(path: PathLike) -> Path:
    """Create the folder ``path`` (and its parents) if needed; :class:`~avlips.errors.MediaError` if impossible."""
    return writable_folder(path, what="the folder", error=MediaError)


def utterance_rng(seed: int, index: int) -> np.random.Generator:
    """The random generator of utterance ``index`` of the corpus with ``seed`` (independent of the corpus size)."""
    if index < 0:
        raise InputShapeError(f"utterance index must be >= 0, got {index}")
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(index),)))


def utterance_id(index: int, sentence: str) -> str:
    """``syn<index>_<initials>``, GRID-style: ``"place blue at f two now"`` -> ``syn007_pbaf2n``."""
    digits = {"zero": "z", "one": "1", "two": "2", "three": "3", "four": "4", "five": "5", "six": "6"}
    digits |= {"seven": "7", "eight": "8", "nine": "9"}
    initials = "".join(digits.get(w, w[0]) for w in sentence.split())
    return f"syn{index:03d}_{initials}"


def _pad_speech(speech: Speech, lead: float, tail: float) -> Speech:
    sr = speech.sample_rate
    n_lead, n_tail = int(round(lead * sr)), int(round(tail * sr))
    samples = np.concatenate([np.zeros(n_lead, np.float32), speech.samples, np.zeros(n_tail, np.float32)])
    shift = n_lead / sr
    phonemes, starts, ends = list(speech.phonemes), speech.starts + shift, speech.ends + shift
    starts, ends = np.concatenate([[0.0], starts]), np.concatenate([[shift], ends])
    phonemes.insert(0, PAUSE)
    end = samples.shape[0] / sr
    if ends[-1] < end:
        phonemes.append(PAUSE)
        starts, ends = np.append(starts, ends[-1]), np.append(ends, end)
    # Merge neighbouring pauses into one segment.
    keep = [0]
    for k in range(1, len(phonemes)):
        if phonemes[k] == PAUSE and phonemes[keep[-1]] == PAUSE:
            ends[keep[-1]] = ends[k]
        else:
            keep.append(k)
    return Speech(
        text=speech.text,
        samples=samples,
        sample_rate=sr,
        phonemes=tuple(phonemes[k] for k in keep),
        starts=starts[keep],
        ends=ends[keep],
    )


def _head_motion(times: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    """Smooth small head motion: per axis, two slow sinusoids with random frequency and phase."""
    amplitude = np.array([2.0, 3.0, 2.0]) * scale  # degrees, pixels, pixels
    freq = rng.uniform(0.12, 0.6, size=(2, 3))
    phase = rng.uniform(0.0, 2 * np.pi, size=(2, 3))
    weight = rng.uniform(0.3, 0.7, size=(1, 3))
    waves = np.sin(2 * np.pi * freq[None, :, :] * times[:, None, None] + phase[None, :, :])  # (T, 2, 3)
    mixed = weight * waves[:, 0, :] + (1 - weight) * waves[:, 1, :]
    return np.asarray(amplitude * mixed, dtype=np.float64)


def make_utterance(
    index: int, *, seed: int = 0, sentence: str | None = None, settings: SynthSettings | None = None
) -> SynthUtterance:
    """Plan utterance ``index`` of the corpus with ``seed``: sentence, speech, true mouth parameters, head motion.

    Parameters
    ----------
    index, seed : int
        Which utterance of which corpus; together they fix every random choice.
    sentence : str, optional
        Words to speak instead of a random GRID-like sentence (anything espeak-ng can read).
    settings : SynthSettings, optional
        Generation settings (default :class:`SynthSettings`).
    """
    settings = SynthSettings() if settings is None else settings
    rng = utterance_rng(seed, index)
    drawn = random_sentence(rng)  # always drawn, so a given sentence does not shift the other random choices
    words = drawn if sentence is None else sentence
    rate = int(rng.integers(settings.rate_range[0], settings.rate_range[1] + 1))
    pitch = int(rng.integers(settings.pitch_range[0], settings.pitch_range[1] + 1))
    speech = _pad_speech(synthesize(speakable(words), rate=rate, pitch=pitch), settings.lead, settings.tail)
    n_frames = int(np.floor(speech.duration * settings.fps))
    times = np.arange(n_frames, dtype=np.float64) / settings.fps
    params = mouth_trajectory(
        speech.phonemes, speech.starts, speech.ends, times, rng=rng, variability=settings.variability
    )
    if settings.expression > 0:
        params[:, CORNER] += expression_drift(times, rng, amplitude=settings.expression)
        params = clip_parameters(params)
    pose = _head_motion(times, rng, settings.head_motion)
    return SynthUtterance(utterance_id(index, words), words, speech, times, settings.fps, params, pose)


def render_utterance(utt: SynthUtterance, *, rig: FaceRig | None = None) -> Iterator[np.ndarray]:
    """The utterance's RGB frames, uint8 ``(288, 360, 3)`` each, one at a time."""
    rig = face_rig() if rig is None else rig
    for p, q in zip(utt.params, utt.pose, strict=True):
        yield render_frame(p, q, rig=rig)


def save_mouth_params(path: PathLike, utt: SynthUtterance, *, seed: int | None = None) -> None:
    """Write the ground truth of ``utt`` as ``.npz`` (atomic, no pickles) and the same per frame as ``.csv``.

    ``path`` is the ``.npz``; the ``.csv`` goes beside it with that suffix instead.
    """
    p = Path(path)
    meta = {
        "format": MOUTH_FORMAT,
        "version": MOUTH_VERSION,
        "id": utt.id,
        "sentence": utt.sentence,
        "seed": seed,
        "fps": utt.fps,
        "param_names": list(PARAM_NAMES),
        "au_drivers": list(AU_DRIVERS),
        "pose_names": list(POSE_NAMES),
        "phonemes": list(utt.speech.phonemes),
        "sample_rate": utt.speech.sample_rate,
    }
    arrays = {
        "params": utt.params,
        "au_targets": utt.au_targets,
        "times": utt.times,
        "pose": utt.pose,
        "phoneme_starts": utt.speech.starts,
        "phoneme_ends": utt.speech.ends,
    }
    save_npz(p, arrays, meta)
    header = ",".join(("time", *PARAM_NAMES, *POSE_NAMES))
    table = np.column_stack([utt.times, utt.params, utt.pose])
    with atomic_path(p.with_suffix(".csv")) as tmp:
        np.savetxt(tmp, table, delimiter=",", header=header, comments="", fmt="%.6f")


def load_mouth_params(path: PathLike) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a ``.mouth.npz`` ground-truth file: the arrays (``params``, ``au_targets``, ``times``, ...) and metadata.

    Raises
    ------
    FeatureError
        The file is missing, unreadable, not a mouth-parameter file or has inconsistent shapes.
    """
    arrays, meta = load_npz(path, kind=MOUTH_FORMAT, versions=(MOUTH_VERSION,), error=FeatureError)
    need = {"params": len(PARAM_NAMES), "au_targets": 4, "pose": len(POSE_NAMES)}
    if "times" not in arrays or any(k not in arrays for k in need):
        raise FeatureError(f"{path}: mouth-parameter file lacks {sorted({'times', *need} - set(arrays))}")
    n = arrays["times"].shape[0]
    for k, dim in need.items():
        if arrays[k].shape != (n, dim):
            raise FeatureError(f"{path}: {k} has shape {arrays[k].shape}, expected ({n}, {dim})")
    return arrays, meta


def _write_phonemes(path: Path, speech: Speech) -> None:
    lines = ["start\tend\tphoneme"]
    lines += [f"{a:.4f}\t{b:.4f}\t{p}" for p, a, b in zip(speech.phonemes, speech.starts, speech.ends, strict=True)]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_utterance(out_dir: PathLike, utt: SynthUtterance, *, seed: int | None = None) -> Path:
    """Write one utterance's mp4 (with audio), ground truth (.mouth.npz, .mouth.csv) and phonemes (.tsv).

    Returns the video's path.
    """
    from avlips.media import Audio, write_video

    out = make_folder(out_dir)
    video = out / f"{utt.id}.mp4"
    audio = Audio(utt.speech.samples, utt.speech.sample_rate)
    write_video(video, render_utterance(utt), utt.fps, audio=audio)
    save_mouth_params(out / f"{utt.id}.mouth.npz", utt, seed=seed)
    _write_phonemes(out / f"{utt.id}.phonemes.tsv", utt.speech)
    return video


@dataclass(frozen=True)
class SynthCorpus:
    """What :func:`write_synth_corpus` wrote."""

    directory: Path
    ids: tuple[str, ...]
    sentences: tuple[str, ...]
    videos: tuple[Path, ...]
    seed: int
    n_frames: int
    seconds: float  # wall-clock time it took

    def report(self) -> str:
        return (
            f"wrote {len(self.ids)} synthetic utterances ({self.n_frames} frames) to {self.directory} "
            f"in {self.seconds:.1f} s"
        )


def _write_one(out: Path, index: int, seed: int, settings: SynthSettings) -> tuple[str, str, Path, int]:
    utt = make_utterance(index, seed=seed, settings=settings)
    return utt.id, utt.sentence, write_utterance(out, utt, seed=seed), utt.n_frames


def write_synth_corpus(
    out_dir: PathLike,
    *,
    n_utterances: int = 20,
    seed: int = 0,
    settings: SynthSettings | None = None,
    jobs: int = 1,
    quiet: bool = False,
) -> SynthCorpus:
    """Generate a synthetic talking-head corpus of ``n_utterances`` clips into ``out_dir``.

    Deterministic for a seed: utterance ``i`` depends only on ``(seed, i)``. Existing files of the same ids are
    overwritten; other files in ``out_dir`` are left alone.

    Parameters
    ----------
    out_dir : path
        Folder to write into (created if needed).
    n_utterances : int
        How many utterances (at least 1).
    seed : int
        Random seed.
    settings : SynthSettings, optional
        Generation settings.
    jobs : int
        Worker processes (the files do not depend on it).
    quiet : bool
        No progress bar.

    Returns
    -------
    SynthCorpus
        The ids, sentences and video paths written.
    """
    if n_utterances < 1:
        raise InputShapeError(f"n_utterances must be at least 1, got {n_utterances}")
    settings = SynthSettings() if settings is None else settings
    out = make_folder(out_dir)
    started = time.perf_counter()
    written: list[tuple[str, str, Path, int]] = []
    if jobs <= 1 or n_utterances == 1:
        face_rig()  # build the face once, before the progress bar starts
        for i in progress(range(n_utterances), total=n_utterances, desc="synthetic clips", quiet=quiet, unit="clip"):
            written.append(_write_one(out, i, seed, settings))
    else:
        # Utterances are independent, so workers give the same files as one process.
        context = get_context("spawn")  # a clean process: no threads of this one's libraries inherited
        n_workers = min(jobs, n_utterances)
        with ProcessPoolExecutor(n_workers, mp_context=context, initializer=face_rig) as pool:
            futures = [pool.submit(_write_one, out, i, seed, settings) for i in range(n_utterances)]
            for _ in progress(
                as_completed(futures), total=n_utterances, desc="synthetic clips", quiet=quiet, unit="clip"
            ):
                pass
            written = [f.result() for f in futures]
    ids = [w[0] for w in written]
    sentences = [w[1] for w in written]
    videos = [w[2] for w in written]
    n_frames = sum(w[3] for w in written)
    manifest = {
        "format": "avlips-synth-corpus",
        "version": 1,
        "seed": seed,
        "settings": settings.to_dict(),
        "frame_size": list(FRAME_SIZE),
        "param_names": list(PARAM_NAMES),
        "au_drivers": list(AU_DRIVERS),
        "utterances": [{"id": a, "sentence": b} for a, b in zip(ids, sentences, strict=True)],
    }
    with atomic_path(out / MANIFEST_NAME) as tmp:
        tmp.write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    return SynthCorpus(out, tuple(ids), tuple(sentences), tuple(videos), seed, n_frames, time.perf_counter() - started)
