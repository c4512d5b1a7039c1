"""Training a lips model from extracted features: eigenlips, the joint GMM (ML, EM), then MCTE (section IV).

Pipeline of :func:`train_model`:

1. The eigenlips basis (PCA, :class:`~avlips.features.eigenlips.Eigenlips`) is fitted on mouth crops of the
   training utterances (frames with a valid face; at most ``eigenlips_max_samples`` of them, drawn at random).
2. Every utterance's streams are put on the MFCC clock (:func:`avlips.corpus.aligned_streams`: AUs and eigenlips
   interpolated to 200 fps, trimmed to the span of the video).
3. The statics of each input stream (``mfcc``, ``au``) are normalised with the mean and standard deviation of the
   training frames (kept in the model, so conversion does exactly the same); the lips coefficients are not
   normalised (MLPG generates them in the eigenlips' own units).
4. Dynamic features are taken per utterance (:func:`avlips.streams.apply_windows`, the paper's Δ and ΔΔ), then frames
   without a valid face are dropped and all frames are stacked into the joint ``[mfcc | au | lips]`` vectors.
5. :class:`~avlips.model.gmm.JointGMM` is fitted by EM (ML), then refined by MCTE (Eq. 11-15,
   :func:`avlips.model.mcte.train_mcte`) unless ``criterion="ml"``.

:func:`model_input_streams` is step 3-4 for one utterance at conversion time; conversion, evaluation and MCTE all go
through it, so inputs are prepared one way only.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from avlips.corpus import AlignedStreams, UtteranceFeatures, aligned_streams
from avlips.errors import InputShapeError, MediaError, TrainingError
from avlips.features.config import FeatureConfig
from avlips.features.eigenlips import Eigenlips
from avlips.model.convert import global_variance
from avlips.model.gmm import JointGMM
from avlips.model.io import TARGET_STREAM, LipsModel, TrainingInfo
from avlips.progress import progress
from avlips.streams import INPUT_STREAMS, JointLayout, apply_windows, default_streams

CRITERIA = ("ml", "mcte")

#: Input standard deviations below this are treated as 1 (a constant stream carries no information to scale).
MIN_STD = 1e-8


@dataclass
class PreparedUtterance:
    """One training utterance ready for the GMM and MCTE.

    Attributes
    ----------
    id
        The utterance id.
    inputs
        ``{input stream: (T, dim)}``: normalised statics with their dynamic features.
    lips
        ``(T, K)`` eigenlips statics (the trajectory ``y`` of Eq. 11).
    lips_dynamic
        ``(T, K * n_windows)``: the lips with their dynamic features (``Y = W y``).
    valid
        ``(T,)`` bool: frames where the face was tracked (the GMM is trained on these only).
    """

    id: str
    inputs: dict[str, np.ndarray]
    lips: np.ndarray
    lips_dynamic: np.ndarray
    valid: np.ndarray

    def joint_frames(self, layout: JointLayout) -> np.ndarray:
        """The valid joint frames ``(n_valid, D)`` in layout order."""
        return layout.stack({**self.inputs, TARGET_STREAM: self.lips_dynamic})[self.valid]


def model_input_streams(model: LipsModel, statics: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The model's input streams from the statics of one utterance: normalised, with dynamic features.

    Parameters
    ----------
    model
        A trained model (its layout and normalisation statistics are used).
    statics
        ``{stream: (T, static_dim)}`` on the MFCC clock for some or all of the model's input streams (a stream that is
        absent, e.g. ``au`` without a video, is left out of the result; other keys such as ``lips`` are ignored).

    Returns
    -------
    dict
        ``{stream: (T, static_dim * n_windows)}`` in the layout's ``[static | Δ | ΔΔ]`` order.

    Raises
    ------
    InputShapeError
        A stream has the wrong width, holds NaN or inf, or the streams have different lengths.
    """
    out: dict[str, np.ndarray] = {}
    lengths = set()
    for name in model.input_streams:
        if name not in statics:
            continue
        spec = model.layout.spec(name)
        x = np.asarray(statics[name], dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != spec.static_dim:
            raise InputShapeError(f"input stream {name!r} must be (T, {spec.static_dim}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise InputShapeError(f"input stream {name!r} holds NaN or infinite values")
        lengths.add(x.shape[0])
        out[name] = apply_windows(model.normalize(name, x), spec.windows)
    if len(lengths) > 1:
        raise InputShapeError(f"input streams have different lengths {sorted(lengths)}")
    return out


def utterance_streams(utt: UtteranceFeatures, model: LipsModel) -> AlignedStreams:
    """The statics of one utterance on the MFCC clock with the model's eigenlips (``mfcc``, ``au``, ``lips``)."""
    return aligned_streams(utt, model.eigenlips)


def prepare_utterance(utt: UtteranceFeatures, model: LipsModel) -> PreparedUtterance:
    """An utterance as training, MCTE and evaluation see it: normalised inputs with deltas, lips, valid mask."""
    aligned = utterance_streams(utt, model)
    return _prepare(utt.id, aligned, model.layout, model.normalization)


def _prepare(
    uid: str,
    aligned: AlignedStreams,
    layout: JointLayout,
    normalization: Mapping[str, tuple[np.ndarray, np.ndarray]],
) -> PreparedUtterance:
    inputs = {}
    for spec in layout.streams:
        if spec.name == TARGET_STREAM:
            continue
        mean, std = normalization[spec.name]
        inputs[spec.name] = apply_windows((aligned[spec.name] - mean) / std, spec.windows)
    lips = np.asarray(aligned[TARGET_STREAM], dtype=np.float64)
    lips_dyn = apply_windows(lips, layout.spec(TARGET_STREAM).windows)
    return PreparedUtterance(uid, inputs, lips, lips_dyn, np.asarray(aligned.face_valid, dtype=bool))


def _check_features(features: Sequence[UtteranceFeatures]) -> FeatureConfig:
    if len(features) == 0:
        raise TrainingError("no training utterances")
    config = features[0].config
    for utt in features[1:]:
        if utt.config != config:
            raise TrainingError(
                f"{utt.source or utt.id}: made with other feature settings than {features[0].source or features[0].id}"
            )
    return config


def _eigenlips_crops(features: Sequence[UtteranceFeatures], max_samples: int, rng: np.random.Generator) -> np.ndarray:
    """At most ``max_samples`` mouth crops of valid-face frames, drawn at random over all utterances."""
    index = [(i, j) for i, utt in enumerate(features) for j in np.flatnonzero(np.asarray(utt.face_valid))]
    if not index:
        raise TrainingError("no frame of the training utterances has a tracked face; cannot fit the eigenlips")
    pick = np.sort(rng.choice(len(index), size=min(max_samples, len(index)), replace=False))
    return np.stack([features[index[k][0]].mouth[index[k][1]] for k in pick])


def _reference_face(features: Sequence[UtteranceFeatures]) -> np.ndarray | None:
    """The first frame of the first training video that can be read (the default avatar), or None."""
    from avlips.media import iter_video

    for utt in features[:3]:
        if not utt.source:
            continue
        frames = iter_video(utt.source)
        try:
            _, frame = next(frames)
            return np.ascontiguousarray(frame, dtype=np.uint8)
        except (MediaError, OSError, StopIteration):
            continue
        finally:
            close = getattr(frames, "close", None)  # a generator: close the container now, not at collection
            if close is not None:
                close()
    return None


def _normalization(aligned: Sequence[AlignedStreams], names: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Mean and std of each input stream's statics over the valid training frames."""
    out = {}
    for name in names:
        frames = np.concatenate([a[name][a.face_valid] for a in aligned])
        mean = frames.mean(axis=0)
        std = frames.std(axis=0)
        out[name] = (mean, np.where(std > MIN_STD, std, 1.0))
    return out


def train_model(
    features: Sequence[UtteranceFeatures],
    *,
    mixtures: int = 32,
    criterion: str = "mcte",
    covariance_type: str = "diag",
    stream_weights: Mapping[str, float] | None = None,
    input_streams: Sequence[str] = INPUT_STREAMS,
    random_state: int = 0,
    jobs: int = 1,
    quiet: bool = False,
    max_iter: int = 100,
    tol: float = 1e-4,
    reg_covar: float = 1e-3,
    eigenlips_max_samples: int = 6000,
    mcte_options: Mapping[str, Any] | None = None,
    heldout: Sequence[UtteranceFeatures] = (),
    reference_face: bool = True,
    on_em: Callable[[int, float], None] | None = None,
    on_mcte: Callable[[int, float], None] | None = None,
) -> LipsModel:
    """Train a lips model on extracted features (see the module docstring for the steps).

    Parameters
    ----------
    features
        Training utterances (one feature configuration).
    mixtures
        GMM components.
    criterion
        ``"mcte"`` (ML, then minimum converted trajectory error, the paper's best) or ``"ml"``.
    covariance_type
        ``"diag"`` (the paper's, Eq. 10) or ``"full"`` (Eq. 8-9).
    stream_weights
        ``{stream: weight}`` of the GMM's log-likelihood in training and, by default, at conversion.
    input_streams
        Input streams of the model (``("mfcc", "au")`` by default; ``("mfcc",)`` for a speech-only model).
    random_state
        Seed of everything random (eigenlips subsample and SVD, k-means, MCTE order).
    jobs
        Threads for the preparation of utterances and the BLAS of EM and MCTE.
    quiet
        No progress bars.
    max_iter, tol, reg_covar
        EM settings (:class:`~avlips.model.gmm.JointGMM`).
    eigenlips_max_samples
        Mouth crops the PCA is fitted on, at most.
    mcte_options
        Keyword arguments for :func:`avlips.model.mcte.train_mcte` (``epochs``, ``learning_rate``, ``patience``...).
    heldout
        Utterances for MCTE's early stopping (never used for anything else).
    reference_face
        Keep the first frame of the first training video in the model (the default avatar of animation).
    on_em, on_mcte
        Called after each EM iteration with ``(iteration, mean log-likelihood)`` and after each MCTE epoch with
        ``(epoch, loss of Eq. 12)`` (epoch 0: the loss of the ML model).

    Returns
    -------
    LipsModel

    Raises
    ------
    TrainingError
        No utterances, mixed feature settings, no valid frames, fewer frames than mixtures, an unknown criterion.
    """
    if criterion not in CRITERIA:
        raise TrainingError(f"unknown training criterion {criterion!r}; use one of {CRITERIA}")
    if jobs < 1:
        raise TrainingError(f"jobs must be at least 1, got {jobs}")
    unknown = [s for s in input_streams if s not in INPUT_STREAMS]
    if unknown or not input_streams:
        raise TrainingError(f"input streams must be a non-empty subset of {INPUT_STREAMS}, got {tuple(input_streams)}")
    if criterion == "mcte" and covariance_type != "diag":
        raise TrainingError("MCTE refines diagonal-covariance GMMs only (the paper's case); use criterion='ml'")
    config = _check_features(features)
    rng = np.random.default_rng(random_state)
    specs = {s.name: s for s in default_streams(n_mfcc=config.n_mfcc, n_lips=config.n_lips_components)}
    layout = JointLayout(tuple(specs[n] for n in (*INPUT_STREAMS, TARGET_STREAM) if n in (*input_streams, "lips")))
    for name, w in (stream_weights or {}).items():
        if name not in layout.names or not (np.isfinite(w) and w >= 0):
            raise TrainingError(f"bad stream weight {name}={w!r}: streams are {layout.names}, weights finite and >= 0")
    from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]

    seconds: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        seconds[stage] = round(now - clock, 3)
        clock = now

    with threadpool_limits(limits=jobs):
        eigen = Eigenlips(config.n_lips_components, random_state=random_state)
        eigen.fit(_eigenlips_crops(features, eigenlips_max_samples, rng))
        lap("eigenlips")

        def align(utt: UtteranceFeatures) -> AlignedStreams:
            return aligned_streams(utt, eigen)

        with ThreadPoolExecutor(max_workers=jobs) as pool:
            aligned = list(
                progress(pool.map(align, features), total=len(features), desc="aligning", quiet=quiet, unit="utt")
            )
        names = [n for n in layout.names if n != TARGET_STREAM]
        if not any(a.face_valid.any() for a in aligned):
            raise TrainingError("no frame of the training utterances has a tracked face")
        normalization = _normalization(aligned, names)
        prepared = [_prepare(u.id, a, layout, normalization) for u, a in zip(features, aligned, strict=True)]
        frames = np.concatenate([p.joint_frames(layout) for p in prepared])
        lap("prepare")

        gmm = JointGMM(
            mixtures,
            layout=layout,
            covariance_type=covariance_type,
            stream_weights=stream_weights,
            reg_covar=reg_covar,
            max_iter=max_iter,
            tol=tol,
            random_state=random_state,
            n_jobs=jobs,
        )
        bar = progress(range(max_iter), desc="EM", quiet=quiet, unit="it")

        def em_step(it: int, ll: float) -> None:
            next(bar, None)
            if on_em is not None:
                on_em(it, ll)

        try:
            gmm.fit(frames, callback=em_step)
        except (TrainingError, InputShapeError) as exc:
            raise TrainingError(
                f"training the GMM on {len(frames)} frames of {len(features)} utterances: {exc}"
            ) from exc
        finally:
            close = getattr(bar, "close", None)
            if close is not None:
                close()
        lap("em")

        eigen_arrays = eigen.to_arrays()
        model = LipsModel(
            feature_config=config,
            layout=layout,
            normalization=normalization,
            eigenlips_arrays=eigen_arrays,
            gmm=gmm,
            stream_weights={k: float(v) for k, v in (stream_weights or {}).items()},
            training=TrainingInfo(
                criterion=criterion,
                mixtures=mixtures,
                ml_log_likelihood=list(gmm.log_likelihood_history_),
                n_utterances=len(features),
                n_frames=int(frames.shape[0]),
                settings={
                    "covariance_type": covariance_type,
                    "random_state": random_state,
                    "max_iter": max_iter,
                    "tol": tol,
                    "reg_covar": reg_covar,
                    "stream_weights": dict(stream_weights or {}),
                    "eigenlips_samples": int(
                        min(eigenlips_max_samples, sum(int(np.sum(u.face_valid)) for u in features))
                    ),
                    "eigenlips_explained_variance_ratio": float(np.sum(eigen_arrays["explained_variance_ratio"])),
                    "em_iterations": int(gmm.n_iter_),
                    "em_converged": bool(gmm.converged_),
                    "seconds": seconds,
                },
            ),
        )
        del frames
        if criterion == "mcte":
            held = [prepare_utterance(u, model) for u in heldout]
            _run_mcte(model, prepared, held, dict(mcte_options or {}), random_state, quiet, on_mcte)
            lap("mcte")
    if reference_face:
        model.reference_face = _reference_face(features)
    # Global variance of the true lips trajectories (Toda et al. 2007), for the optional GV correction.
    lips = [p.lips for p in prepared if len(p.lips) >= 2]
    if lips:
        model.gv = global_variance(lips)
    model.validate("trained model")
    return model


def _run_mcte(
    model: LipsModel,
    train: list[PreparedUtterance],
    held: list[PreparedUtterance],
    options: dict[str, Any],
    random_state: int,
    quiet: bool,
    on_mcte: Callable[[int, float], None] | None,
) -> None:
    """MCTE refinement of the lips means and precisions (Eq. 11-15); keeps the refined GMM and the loss histories."""
    from avlips.model.mcte import train_mcte

    result = train_mcte(
        model.gmm,
        train,
        heldout=held or None,
        stream_weights=model.stream_weights or None,
        random_state=random_state,
        callback=on_mcte,
        quiet=quiet,
        **options,
    )
    model.gmm = result.gmm
    model.training.mcte_loss = [float(v) for v in result.loss_history]
    model.training.mcte_heldout_loss = [float(v) for v in result.heldout_loss_history]
    settings = {k: v for k, v in options.items() if isinstance(v, int | float | str | bool)}
    model.training.settings["mcte"] = {**settings, "best_epoch": int(result.best_epoch)}
