"""The evaluation protocols of Section V.A: closed set ("training" performance) and leave-K-out ("testing").

Each fold is self-contained: everything fitted in it (the eigenlips basis, the normalisation statistics, the joint
GMM, MCTE, the baselines, the babble noise) comes from that fold's training utterances only, and the fold's
:class:`~avlips.evaluation.folds.FitRecord` says so, piece by piece. The lips targets of the test utterances are their
mouth crops projected on the fold's own basis.

A fold trains one model per number of mixtures and serves every mode from it (the paper: "in each mode, training and
testing are the same, but different signals are used as input in the conversion"). MCTE starts from the fold's ML
model. Folds run in worker processes with ``jobs > 1``; each worker reads the features folder once.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from avlips.errors import AvlipsError, FeatureError
from avlips.evaluation.baselines import MeanBaseline, RidgeBaseline
from avlips.evaluation.folds import FitRecord, Fold, closed_fold, leave_k_out_folds
from avlips.evaluation.metrics import UtteranceScore, score_utterance
from avlips.evaluation.robustness import (
    LOST_SHARES,
    NOISE_KINDS,
    SNRS_DB,
    babble_noise,
    burst_mask,
    frames_from_video_mask,
    mix_at_snr,
    white_noise,
)
from avlips.modes import MODE_STREAMS, MODES
from avlips.progress import progress
from avlips.timing import Laps

CRITERIA: tuple[str, ...] = ("ml", "mcte")
PROTOCOLS: tuple[str, ...] = ("closed", "open")
BASELINES: tuple[str, ...] = ("mean", "ridge")

Streams = dict[str, np.ndarray]
Log = Callable[[str], None]


class Engine(Protocol):
    """What a fold needs from the feature and model code; :class:`avlips.evaluation.engine.GMMEngine` is the real one.

    The fold's record of what fed each fit comes from the engine's own account (:meth:`fitted_ids`) and from the
    ``id`` of each stream it passes on, never from the fold's list, so a leak would show.
    """

    def fitted_ids(self, model: Any, piece: str = "ml") -> list[str]:
        """The utterance ids that fed ``model``'s ``piece`` (``"ml"``: basis, normalisation, GMM; ``"mcte"``)."""
        ...

    def fit_neural(self, model: Any, train: Sequence[Streams], *, modes: Sequence[str], random_state: int) -> Any:
        """A copy of the fitted ``model`` with a neural converter trained on the training streams, converting."""
        ...

    def fit(self, train: Sequence[Any], *, n_components: int, random_state: int) -> Any:
        """Fit the eigenlips basis, the normalisation and the joint GMM (ML) on the training utterances."""
        ...

    def refine(self, model: Any, train: Sequence[Streams], *, mode: str, random_state: int) -> Any:
        """MCTE training of a copy of the ML ``model`` on the training utterances' streams (from :meth:`streams`),
        with the MAP mixture sequences of ``mode``'s inputs held fixed; returns the copy."""
        ...

    def streams(self, model: Any, utt: Any) -> Streams:
        """Statics ``mfcc``, ``au``, ``lips`` (crops on the model's basis) on the MFCC clock, with ``au_valid (T,)``,
        ``times (T,)`` (seconds), ``first_frame`` (index of the first kept MFCC frame, a 0-d array) and ``id`` (the
        utterance id, a 0-d string array)."""
        ...

    def convert(self, model: Any, streams: Streams, mode: str, au_missing: np.ndarray | None) -> np.ndarray:
        """Converted lips statics ``(T, n_lips)`` in PCA units; ``au_missing`` marks frames without AUs."""
        ...

    def audio(self, utt: Any) -> np.ndarray:
        """The samples of ``utt``'s audio at the feature sample rate, as its MFCCs were computed from."""
        ...

    def mfcc(self, utt: Any, samples: np.ndarray) -> np.ndarray:
        """MFCC statics of ``utt``'s audio with its samples replaced by ``samples`` (all MFCC frames)."""
        ...

    def training_info(self, model: Any) -> dict[str, Any]:
        """Whatever training reports about ``model`` (log-likelihoods, MCTE losses), JSON-ready."""
        ...


@dataclass(frozen=True)
class EvalSettings:
    """Every setting of an evaluation run (all of it goes into ``report.json``).

    Parameters
    ----------
    protocols
        ``"closed"``, ``"open"`` or both.
    holdout
        K of leave-K-out.
    modes, criteria
        Conversion modes and training criteria to evaluate.
    mixtures
        Numbers of mixture components; each is trained and reported (a sweep). The first is the headline figure of
        the Table 1 and the robustness test: fixed before seeing any result, never chosen on test utterances.
    seed
        Seeds the folds, EM initialisation, MCTE order and the noise; results are deterministic for a seed.
    robustness
        Run the noise and face-loss conditions on the open protocol.
    snrs_db, noise_kinds, lost_shares
        The robustness conditions.
    babble_talkers, babble_sources
        Voices overlapping in babble, and how many of the fold's training utterances are read to draw them from.
    mean_burst
        Mean length in video frames of a burst of face loss.
    neural
        Also train and score the neural converter (:mod:`avlips.model.neural`) on every fold, on the headline
        model's basis and normalisation, beside the GMM and the baselines.
    ridge_context, ridge_stride, ridge_alpha
        The ridge baseline's window (feature frames) and penalty.
    trajectory_id
        Utterance whose trajectories are kept for Fig. 7 (default: the first id).
    """

    protocols: tuple[str, ...] = PROTOCOLS
    holdout: int = 20
    modes: tuple[str, ...] = MODES
    criteria: tuple[str, ...] = CRITERIA
    mixtures: tuple[int, ...] = (32,)
    seed: int = 0
    robustness: bool = True
    snrs_db: tuple[float, ...] = SNRS_DB
    noise_kinds: tuple[str, ...] = NOISE_KINDS
    lost_shares: tuple[float, ...] = LOST_SHARES
    babble_talkers: int = 6
    babble_sources: int = 12
    mean_burst: float = 8.0
    neural: bool = True
    ridge_context: int = 40
    ridge_stride: int = 8
    ridge_alpha: float = 1.0
    trajectory_id: str | None = None

    def __post_init__(self) -> None:
        _check_choice("protocol", self.protocols, PROTOCOLS)
        _check_choice("mode", self.modes, MODES)
        _check_choice("criterion", self.criteria, CRITERIA)
        _check_choice("noise", self.noise_kinds, NOISE_KINDS)
        if "mcte" in self.criteria and "ml" not in self.criteria:
            # MCTE starts from the ML model, which is then trained anyway; report it too
            object.__setattr__(self, "criteria", ("ml", *self.criteria))
        if not self.mixtures or any(int(m) < 1 for m in self.mixtures):
            raise AvlipsError(f"--mixtures must be positive integers, got {self.mixtures}")
        if len(set(self.mixtures)) != len(self.mixtures):
            raise AvlipsError(f"--mixtures repeat: {self.mixtures}")
        if self.holdout < 1:
            raise AvlipsError(f"--holdout must be at least 1, got {self.holdout}")
        if any(not 0 < s < 1 for s in self.lost_shares):
            raise AvlipsError(f"shares of lost face frames must lie in (0, 1), got {self.lost_shares}")

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def _check_choice(what: str, given: Sequence[str], allowed: Sequence[str]) -> None:
    if not given:
        raise AvlipsError(f"no {what} given; choose from {', '.join(allowed)}")
    bad = [g for g in given if g not in allowed]
    if bad:
        raise AvlipsError(f"unknown {what} {', '.join(map(repr, bad))}; choose from {', '.join(allowed)}")
    if len(set(given)) != len(given):
        raise AvlipsError(f"{what}s repeat: {', '.join(given)}")


@dataclass(frozen=True)
class Condition:
    """A test condition: clean, additive noise at an SNR, or a share of face frames lost."""

    kind: str  # "clean", "noise" or "face_lost"
    noise: str | None = None
    snr_db: float | None = None
    lost_share: float | None = None

    @property
    def name(self) -> str:
        if self.kind == "noise":
            return f"{self.noise} {self.snr_db:g} dB"
        if self.kind == "face_lost":
            return f"face lost {100 * (self.lost_share or 0):g}%"
        return "clean"

    def to_dict(self) -> dict[str, Any]:
        return {"condition": self.name, **{k: v for k, v in dataclasses.asdict(self).items() if v is not None}}


CLEAN = Condition("clean")

# key of a list of utterance scores: (mode, criterion, n_components or None for baselines, condition)
ScoreKey = tuple[str, str, int | None, Condition]


@dataclass
class FoldOutcome:
    """Everything one fold produced."""

    protocol: str
    fold: Fold
    record: FitRecord
    scores: dict[ScoreKey, list[UtteranceScore]] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)
    trajectory: dict[str, Any] | None = None
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    #: Per test utterance, mode and converter: its avatar scores (``mode``, ``converter`` and the fields of
    #: :class:`avlips.evaluation.avatar_metrics.AvatarScore`), where the engine scores them.
    avatar: list[dict[str, Any]] = field(default_factory=list)

    def add(self, key: ScoreKey, score: UtteranceScore) -> None:
        self.scores.setdefault(key, []).append(score)


def make_folds(ids: Sequence[str], settings: EvalSettings) -> list[tuple[str, Fold]]:
    """The folds of every protocol asked for, as ``(protocol, fold)``; the closed fold (the largest) first."""
    out: list[tuple[str, Fold]] = []
    if "closed" in settings.protocols:
        out.append(("closed", closed_fold(ids)))
    if "open" in settings.protocols:
        out.extend(("open", f) for f in leave_k_out_folds(ids, settings.holdout, seed=settings.seed))
    return out


def _rng(settings: EvalSettings, protocol: str, fold: Fold, *tags: int) -> np.random.Generator:
    """A generator fixed by the seed, the fold and the purpose: the same whatever process or order runs the fold."""
    return np.random.default_rng([settings.seed, PROTOCOLS.index(protocol), fold.index, *tags])


def _missing_on_clock(streams: Streams, extra: np.ndarray | None = None) -> np.ndarray | None:
    """Frames without AUs: where tracking really failed (``au_valid`` False), or ``extra`` says so."""
    valid = streams.get("au_valid")
    missing = None if valid is None else ~np.asarray(valid, dtype=bool)
    if extra is not None:
        missing = extra if missing is None else (missing | extra)
    return None if missing is None or not np.any(missing) else missing


def run_fold(
    utterances: Mapping[str, Any],
    protocol: str,
    fold: Fold,
    settings: EvalSettings,
    engine: Engine,
) -> FoldOutcome:
    """Train on the fold's training utterances and score its test utterances in every mode, criterion and condition.

    Parameters
    ----------
    utterances
        Every utterance by id (the fold picks its own).
    protocol
        ``"closed"`` or ``"open"``; robustness conditions run only in the open protocol.
    fold
        Which ids to train on and which to test.
    settings
        The run's settings.
    engine
        Fits and converts (see :class:`Engine`).

    Returns
    -------
    FoldOutcome
    """
    t0 = time.perf_counter()
    record = FitRecord()
    out = FoldOutcome(protocol, fold, record)
    train_utts, test_utts = fold.split(utterances)

    # models[criterion][mode]: ML serves every mode; MCTE is trained per mode, since the MAP mixture sequence it holds
    # fixed (Eq. 4) comes from that mode's inputs
    headline: dict[str, dict[str, Any]] = {}
    headline_streams: dict[str, Streams] = {}
    train_streams: list[Streams] = []
    laps = Laps(out.timings)
    for k, n_comp in enumerate(settings.mixtures):
        ml = engine.fit(train_utts, n_components=n_comp, random_state=settings.seed)
        for piece in ("eigenlips", "normalisation", "gmm"):
            record.add(piece, engine.fitted_ids(ml))
        laps.lap("ml")
        models: dict[str, dict[str, Any]] = {"ml": {mode: ml for mode in settings.modes}}
        train_streams = [engine.streams(ml, u) for u in train_utts]
        laps.lap("streams")
        if "mcte" in settings.criteria:
            models["mcte"] = {
                mode: engine.refine(ml, train_streams, mode=mode, random_state=settings.seed) for mode in settings.modes
            }
            for m in models["mcte"].values():
                record.add("mcte", engine.fitted_ids(m, "mcte"))
            laps.lap("mcte")
        out.training[str(n_comp)] = {
            "ml": engine.training_info(ml),
            **{f"mcte/{mode}": engine.training_info(m) for mode, m in models.get("mcte", {}).items()},
        }
        # the truth: the test crops projected on this model's own basis
        test_streams = {i: engine.streams(ml, u) for i, u in zip(fold.test_ids, test_utts, strict=True)}
        for crit, per_mode in models.items():
            for mode, model in per_mode.items():
                for i, s in test_streams.items():
                    pred = engine.convert(model, s, mode, _missing_on_clock(s) if mode != "speech" else None)
                    out.add((mode, crit, n_comp, CLEAN), score_utterance(i, pred, s["lips"]))
        if k == 0:
            headline, headline_streams = models, test_streams
            headline_train, headline_ml = train_streams, ml
        laps.lap("convert")

    # baselines on the same folds and features (the headline model's basis)
    train_streams = headline_train
    truth = {i: s["lips"] for i, s in headline_streams.items()}
    mean = MeanBaseline().fit(train_streams)
    record.add("mean", [str(s["id"]) for s in train_streams])
    ridge_modes = tuple(dict.fromkeys([*settings.modes, "speech"]))  # the AU modes fall back to speech
    ridge = RidgeBaseline(
        ridge_modes, context=settings.ridge_context, stride=settings.ridge_stride, alpha=settings.ridge_alpha
    ).fit(train_streams)
    record.add("ridge", [str(s["id"]) for s in train_streams])
    laps.lap("baselines")
    # the neural converter, on the headline model's basis and normalisation (the same inputs as every system)
    neural = None
    if settings.neural:
        neural = engine.fit_neural(headline_ml, train_streams, modes=ridge_modes, random_state=settings.seed)
        record.add("neural", engine.fitted_ids(neural, "neural"))
        out.training["neural"] = engine.training_info(neural)
        laps.lap("neural")
    del train_streams, headline_train
    for i, s in headline_streams.items():
        out.add(("none", "mean", None, CLEAN), score_utterance(i, mean.predict(len(truth[i])), truth[i]))
        for mode in settings.modes:
            missing = _missing_on_clock(s) if mode != "speech" else None
            pred = ridge.predict(s, mode, missing)
            out.add((mode, "ridge", None, CLEAN), score_utterance(i, pred, truth[i]))
            if neural is not None:
                out.add(
                    (mode, "neural", None, CLEAN),
                    score_utterance(i, engine.convert(neural, s, mode, missing), truth[i]),
                )

    # the avatar outputs (ARKit weights, Rhubarb cues) against each test utterance's own video, where the engine and
    # the model have the lip shape: the default converter and the GMM with its headline criterion
    avatar = getattr(engine, "avatar", None)
    if avatar is not None:
        crit = "mcte" if "mcte" in headline else "ml"
        for i, s in headline_streams.items():
            for mode in settings.modes:
                missing = _missing_on_clock(s) if mode != "speech" else None
                for name, model in (("neural", neural), ("gmm", headline[crit][mode])):
                    score = avatar(model, utterances[i], s, mode, missing) if model is not None else None
                    if score is not None:
                        out.avatar.append({"mode": mode, "converter": name, **dataclasses.asdict(score)})
        laps.lap("avatar")

    wanted = settings.trajectory_id or min(utterances)
    if wanted in headline_streams:
        out.trajectory = _trajectory(wanted, headline_streams[wanted], headline, engine)
    laps.lap("trajectory")

    if protocol == "open" and settings.robustness:
        _robustness(out, headline, ridge, train_utts, test_utts, headline_streams, truth, settings, engine)
        laps.lap("robustness")
    out.seconds = time.perf_counter() - t0
    return out


def _trajectory(
    utt_id: str, streams: Streams, models: Mapping[str, Mapping[str, Any]], engine: Engine
) -> dict[str, Any]:
    """The utterance's AUs, true first PCA coefficient and converted ones (every mode and criterion): Fig. 7."""
    conv = {
        f"{mode}/{crit}": engine.convert(m, streams, mode, _missing_on_clock(streams) if mode != "speech" else None)[
            :, 0
        ].tolist()
        for crit, per_mode in models.items()
        for mode, m in per_mode.items()
    }
    return {
        "id": utt_id,
        "au": np.asarray(streams["au"]).tolist(),
        "lips0": np.asarray(streams["lips"])[:, 0].tolist(),
        "converted_lips0": conv,
    }


def _robustness(
    out: FoldOutcome,
    models: Mapping[str, Mapping[str, Any]],
    ridge: RidgeBaseline,
    train_utts: Sequence[Any],
    test_utts: Sequence[Any],
    test_streams: Mapping[str, Streams],
    truth: Mapping[str, np.ndarray],
    settings: EvalSettings,
    engine: Engine,
) -> None:
    """Noisy speech and lost faces on the fold's test utterances; the models are the fold's headline ones."""
    n_comp = settings.mixtures[0]
    fold = out.fold
    noisy_modes = [m for m in settings.modes if "mfcc" in MODE_STREAMS[m]]
    face_modes = [m for m in settings.modes if "au" in MODE_STREAMS[m]]

    def score_all(
        cond: Condition, utt_id: str, streams: Streams, modes: Sequence[str], lost: np.ndarray | None
    ) -> None:
        missing = _missing_on_clock(streams, lost)
        for mode in modes:
            m_missing = missing if mode != "speech" else None
            for crit, per_mode in models.items():
                pred = engine.convert(per_mode[mode], streams, mode, m_missing)
                out.add((mode, crit, n_comp, cond), score_utterance(utt_id, pred, truth[utt_id]))
            out.add(
                (mode, "ridge", None, cond),
                score_utterance(utt_id, ridge.predict(streams, mode, m_missing), truth[utt_id]),
            )

    def copy_clean(cond: Condition, modes: Sequence[str]) -> None:
        # a condition that does not touch a mode's inputs leaves its results as they are (AU mode and noise, ...)
        for mode in modes:
            for crit in (*models, "ridge"):
                key_n = None if crit == "ridge" else n_comp
                out.scores[(mode, crit, key_n, cond)] = list(out.scores[(mode, crit, key_n, CLEAN)])

    if settings.noise_kinds and settings.snrs_db and noisy_modes:
        babble_src: list[np.ndarray] = []
        if "babble" in settings.noise_kinds:
            rng = _rng(settings, out.protocol, fold, 1)
            pick = rng.choice(len(train_utts), size=min(settings.babble_sources, len(train_utts)), replace=False)
            chosen = [train_utts[int(j)] for j in sorted(pick)]
            babble_src = [engine.audio(u) for u in chosen]
            out.record.add("babble", [u.id for u in chosen])
        for j, (utt_id, utt) in enumerate(zip(fold.test_ids, test_utts, strict=True)):
            clean = engine.audio(utt)
            for kind_index, kind in enumerate(settings.noise_kinds):
                rng = _rng(settings, out.protocol, fold, 2, kind_index, j)
                noise = (
                    white_noise(len(clean), rng)
                    if kind == "white"
                    else babble_noise(len(clean), babble_src, rng, talkers=settings.babble_talkers)
                )
                for snr in settings.snrs_db:
                    cond = Condition("noise", noise=kind, snr_db=float(snr))
                    mfcc = engine.mfcc(utt, mix_at_snr(clean, noise, snr))
                    streams = dict(test_streams[utt_id])
                    T = streams["lips"].shape[0]
                    first = int(streams["first_frame"])
                    if mfcc.shape[0] < first + T:
                        raise FeatureError(f"{utt.source}: noisy audio gives {mfcc.shape[0]} MFCC frames, not {T}")
                    streams["mfcc"] = mfcc[first : first + T]
                    score_all(cond, utt_id, streams, noisy_modes, None)
        for kind in settings.noise_kinds:
            for snr in settings.snrs_db:
                copy_clean(
                    Condition("noise", noise=kind, snr_db=float(snr)),
                    [m for m in settings.modes if m not in noisy_modes],
                )

    if settings.lost_shares and face_modes:
        for j, (utt_id, utt) in enumerate(zip(fold.test_ids, test_utts, strict=True)):
            streams = test_streams[utt_id]
            for share_index, share in enumerate(settings.lost_shares):
                rng = _rng(settings, out.protocol, fold, 3, share_index, j)
                video_lost = burst_mask(len(utt.video_times), share, rng, mean_burst=settings.mean_burst)
                lost = frames_from_video_mask(video_lost, utt.video_times, streams["times"])
                score_all(Condition("face_lost", lost_share=float(share)), utt_id, streams, face_modes, lost)
        for share in settings.lost_shares:
            copy_clean(
                Condition("face_lost", lost_share=float(share)), [m for m in settings.modes if m not in face_modes]
            )


# ------------------------------------------------------------------------------------------------ running the folds

_WORKER: dict[str, Any] = {}


def _init_worker(features_dir: str, engine: Engine, parent_pid: int) -> None:
    """Each worker process reads the features folder once and uses one BLAS thread (the folds are the parallelism),
    and ends with the evaluation (``kill -9`` included)."""
    from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]

    from avlips.corpus import load_features_dir
    from avlips.signals import die_with_parent

    die_with_parent(parent_pid)

    _WORKER["limits"] = threadpool_limits(1)
    _WORKER["utterances"] = {u.id: u for u in load_features_dir(features_dir)}
    _WORKER["engine"] = engine


def _run_in_worker(protocol: str, fold: Fold, settings: EvalSettings) -> FoldOutcome:
    return run_fold(_WORKER["utterances"], protocol, fold, settings, _WORKER["engine"])


def run_folds(
    utterances: Mapping[str, Any],
    settings: EvalSettings,
    engine: Engine,
    *,
    jobs: int = 1,
    features_dir: str | os.PathLike[str] | None = None,
    quiet: bool = False,
    log: Log | None = None,
) -> list[FoldOutcome]:
    """Run every fold of every protocol asked for, in ``jobs`` processes, with a progress bar over folds.

    With ``jobs > 1`` the workers read the features again from ``features_dir`` (so the utterances need not be sent
    to them); ``log`` gets one line per finished fold.
    """
    folds = make_folds(sorted(utterances), settings)
    outcomes: list[FoldOutcome] = []

    def done(o: FoldOutcome) -> None:
        outcomes.append(o)
        if log is not None:
            log(
                f"{o.protocol} fold {o.fold.index + 1}: {len(o.fold.train_ids)} train, {len(o.fold.test_ids)} test, "
                f"{o.seconds:.1f} s"
            )

    if jobs <= 1 or len(folds) == 1:
        for protocol, fold in progress(folds, total=len(folds), desc="folds", quiet=quiet, unit="fold"):
            done(run_fold(utterances, protocol, fold, settings, engine))
    else:
        if features_dir is None:
            raise AvlipsError("parallel folds need the features folder to read in each worker")
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # no fork of a process holding BLAS or tqdm threads
        pool = ProcessPoolExecutor(
            max_workers=min(jobs, len(folds)),
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(os.fspath(features_dir), engine, os.getpid()),
        )
        try:
            futures = [pool.submit(_run_in_worker, p, f, settings) for p, f in folds]
            for fut in progress(as_completed(futures), total=len(futures), desc="folds", quiet=quiet, unit="fold"):
                done(fut.result())
        except BaseException:
            # Ctrl-C, SIGTERM, a failed fold: the workers' folds are of no use now; end them rather than wait for
            # them (a killed evaluation's workers had gone on for an hour, each on a core)
            workers = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for worker in workers:
                worker.terminate()
            raise
        pool.shutdown()
    order = {(p, f.index): k for k, (p, f) in enumerate(folds)}
    outcomes.sort(key=lambda o: order[(o.protocol, o.fold.index)])
    return outcomes
