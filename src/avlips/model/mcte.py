"""Minimum converted trajectory error (MCTE) training by probabilistic descent (section IV.B, Eq. 11-15).

For each training utterance the MAP mixture sequence ``m_t = argmax_m P(m | X_t)`` is computed once from the inputs
and held fixed, as the paper says; the converted trajectory is then a function of the lips parameters alone,
``y_hat = (W^T P W)^-1 W^T P E`` (Eq. 5, ``E_t = mu_{m_t}`` and ``P_t = Sigma_{m_t}^-1`` of the lips block for
diagonal covariance, Eq. 10), and the loss of an utterance is ``D(y, y_hat) = ||y - y_hat||^2`` (Eq. 11).

Gradients (Eq. 13-15), through one adjoint solve: with ``A = W^T P W``, ``g = dD/dy_hat = -2 (y - y_hat)`` and
``lambda = A^-1 g`` (the same banded Cholesky factor as the forward pass),

    dD/dE_t = P_t (W lambda)_t                              (Eq. 14, all frames and dimensions at once)
    dD/dP_t = (W lambda)_t * (E_t - (W y_hat)_t)            (Eq. 15, elementwise)

and the gradient of a mixture's parameter is the sum over the frames that use it (scatter-add). Precisions are
optimised as log-precisions ``theta = log(1 / sigma^2)`` (``dD/dtheta = P dD/dP``), so they stay positive. Features
MLPG ignores (the dynamic features of the edge frames, see :func:`avlips.model.mlpg.edge_mask`) get no gradient.

Updates (Eq. 13), one utterance at a time in shuffled order, with ``eps_n = eps_0 / (1 + n / N_0)`` (``n`` counts
updates, ``N_0`` defaults to the number of utterances, so the step halves after the first epoch):

    mu    <- mu    - clip(eps_n / T_n * dD/dmu, -sigma, +sigma)
    theta <- theta - clip(eps_n' / (T_n s^2) * dD/dtheta, -0.5, +0.5)

The step is taken on the per-frame loss ``D / T_n`` so its size does not depend on the utterance length, and the
log-precision step is divided by ``s^2`` (the mean variance of the static lips over the training frames) so the
same ``eps`` serves any feature scale (``dD/dmu`` has the units of ``y``, ``dD/dtheta`` those of ``y^2``). The clips
are a trust region that keeps the descent stable with large steps: a mean moves by at most one standard deviation
``sigma`` of its Gaussian per update, a log-precision by at most 0.5, and a log-precision stays within ``+-10`` of
its ML value. With ``valid`` frames given, ``D`` sums over those frames only.

Only the lips (target) means and variances of a diagonal-covariance GMM are updated (the paper's case); full
covariance is not supported (it raises :class:`~avlips.errors.TrainingError`).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from avlips.errors import InputShapeError, TrainingError
from avlips.model.convert import TARGET, Converter
from avlips.model.experts import LinearExperts
from avlips.model.mlpg import edge_mask, mlpg_precision
from avlips.modes import mode_of_streams
from avlips.progress import progress
from avlips.streams import Window, apply_checked_windows, check_windows

__all__ = ["MCTEResult", "train_mcte", "trajectory_loss", "mixture_gradients"]

EpochCallback = Callable[[int, float], None]

_MAX_THETA_STEP = 0.5
_MAX_THETA_DRIFT = 10.0


@dataclass
class MCTEResult:
    """What :func:`train_mcte` returns.

    Attributes
    ----------
    gmm
        A copy of the input GMM with the refined lips means and variances (those of the best epoch).
    loss_history
        Eq. 12, ``(1/N) sum_i D(y^i, y_hat^i)``, on the training utterances: before training (ML), then after each
        epoch.
    heldout_loss_history
        The same on the held-out utterances (empty without them).
    best_epoch
        The epoch whose parameters were kept (0: the ML parameters).
    """

    gmm: Any
    loss_history: list[float] = field(default_factory=list)
    heldout_loss_history: list[float] = field(default_factory=list)
    best_epoch: int = 0
    #: The mode's linear experts with their weights refined beside the means (None without experts).
    experts: Any = None


@dataclass
class _Utt:
    seq: np.ndarray  # (T,) MAP components, fixed
    y: np.ndarray  # (T, Dy) true statics (0 where not valid)
    used: np.ndarray  # (T, n_win * Dy) float: 1 where MLPG uses the feature
    valid: np.ndarray | None = None  # (T, 1) float: 1 where the truth counts in the loss (None: everywhere)
    gather: Any = None  # (M, T) sparse 0/1: row m sums the frames of mixture m (the scatter-add of the gradients)
    offset: np.ndarray | None = None  # (T, n_win * Dy): the fixed offsets of the means (frames without AUs)
    x: np.ndarray | None = None  # (T, Dx): the mode's input frames, for its linear experts (refined)
    own: np.ndarray | None = None  # (T,) bool: the frames the mode's experts serve (the others: offset)


def _forward(
    mu: np.ndarray,
    theta: np.ndarray,
    u: _Utt,
    windows: Sequence[tuple[int, int, np.ndarray]],
    experts: LinearExperts | None = None,
) -> tuple[float, np.ndarray, Any, np.ndarray, np.ndarray, np.ndarray]:
    E = mu[u.seq]
    if u.offset is not None:
        E += u.offset
    if experts is not None and u.x is not None and u.own is not None:
        E[u.own] += experts.offsets(u.x[u.own], u.seq[u.own])
    P = np.exp(theta)[u.seq]  # exp of the M mixtures, then gathered: cheaper than exp of every frame
    y_hat, factor = mlpg_precision(E, P, windows)
    r = u.y - y_hat
    if u.valid is not None:
        r *= u.valid
    return float(np.sum(r * r)), r, factor, E, P, y_hat


def _frame_gradients(
    r: np.ndarray, factor: Any, E: np.ndarray, P: np.ndarray, y_hat: np.ndarray, used: np.ndarray, windows: Any
) -> tuple[np.ndarray, np.ndarray]:
    """``dD/dE`` and ``dD/dtheta`` per frame (Eq. 14-15 through the adjoint ``lambda = A^-1 (-2 r)``).

    ``windows`` are checked (:func:`~avlips.streams.check_windows`): this runs once per utterance and update.
    """
    lam = factor.solve(-2.0 * r)
    # P * (W lambda * used) and that times (E - W y_hat), window-major (T, n_win * Dy), the products in place on
    # the two windowed arrays (the same operations on the same numbers as with temporaries)
    g_E = apply_checked_windows(lam, windows)
    g_E *= used
    g_E *= P
    g_theta = apply_checked_windows(y_hat, windows)
    np.subtract(E, g_theta, out=g_theta)
    g_theta *= g_E
    return g_E, g_theta


def trajectory_loss(
    means: np.ndarray, log_precisions: np.ndarray, sequence: np.ndarray, y: np.ndarray, windows: Sequence[Window]
) -> float:
    """``D(y, y_hat)`` of Eq. 11 for one utterance, ``y_hat`` from Eq. 5 with the mixture sequence held fixed.

    Parameters
    ----------
    means, log_precisions : (M, n_win * Dy) arrays
        The mixtures' lips means and log inverse variances (static and dynamic, window-major).
    sequence : (T,) int array
        The (MAP) component of each frame.
    y : (T, Dy) array
        The true static trajectory.
    windows
        The lips windows.
    """
    wins = check_windows(windows, what="lips windows")
    mu, theta, seq, y = _check_arrays(means, log_precisions, sequence, y, wins)
    u = _Utt(seq, y, _used(len(y), wins, y.shape[1]))
    return _forward(mu, theta, u, wins)[0]


def _check_arrays(
    means: np.ndarray, log_precisions: np.ndarray, sequence: np.ndarray, y: np.ndarray, windows: Sequence[Window]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The arguments of :func:`trajectory_loss` as arrays, or :class:`InputShapeError` (a negative or too large
    component would otherwise index another mixture silently)."""
    mu = np.asarray(means, np.float64)
    theta = np.asarray(log_precisions, np.float64)
    seq = np.asarray(sequence)
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 2 or y.shape[0] == 0:
        raise InputShapeError(f"the true trajectory must be (T, Dy) with T >= 1, got {y.shape}")
    width = y.shape[1] * len(windows)
    if mu.ndim != 2 or mu.shape[1] != width or theta.shape != mu.shape:
        raise InputShapeError(
            f"means and log-precisions must both be (M, {width}) for {y.shape[1]} dimensions and {len(windows)} "
            f"windows, got {mu.shape} and {theta.shape}"
        )
    if seq.shape != (y.shape[0],) or not np.issubdtype(seq.dtype, np.integer):
        raise InputShapeError(f"the mixture sequence must be ({y.shape[0]},) integers, got {seq.shape} {seq.dtype}")
    if seq.min() < 0 or seq.max() >= mu.shape[0]:
        raise InputShapeError(
            f"the mixture sequence must index the {mu.shape[0]} mixtures, got {seq.min()}..{seq.max()}"
        )
    for name, a in (("means", mu), ("log-precisions", theta), ("true trajectory", y)):
        if not np.all(np.isfinite(a)):
            raise InputShapeError(f"the {name} hold NaN or infinite values")
    return mu, theta, seq, y


def mixture_gradients(
    means: np.ndarray, log_precisions: np.ndarray, sequence: np.ndarray, y: np.ndarray, windows: Sequence[Window]
) -> tuple[float, np.ndarray, np.ndarray]:
    """``D(y, y_hat)`` and its analytic gradients w.r.t. every mixture's lips means and log-precisions (Eq. 14-15).

    Same arguments as :func:`trajectory_loss`. Returns ``(loss, dD/dmeans (M, n_win * Dy),
    dD/dlog_precisions (M, n_win * Dy))``; mixtures not in ``sequence`` get zero.
    """
    wins = check_windows(windows, what="lips windows")
    mu, theta, seq, y = _check_arrays(means, log_precisions, sequence, y, wins)
    u = _Utt(seq, y, _used(len(y), wins, y.shape[1]))
    loss, r, factor, E, P, y_hat = _forward(mu, theta, u, wins)
    g_E, g_theta = _frame_gradients(r, factor, E, P, y_hat, u.used, wins)
    S = _gather_matrix(u.seq, mu.shape[0])
    return loss, S @ g_E, S @ g_theta


def _gather_matrix(seq: np.ndarray, M: int) -> sp.csr_matrix:
    """``(M, T)`` 0/1 matrix with ``S @ g`` the sum of the frame rows of ``g`` over each mixture's frames."""
    T = seq.shape[0]
    return sp.csr_matrix((np.ones(T), (seq, np.arange(T))), shape=(M, T))


def _used(T: int, windows: Sequence[tuple[int, int, np.ndarray]], Dy: int) -> np.ndarray:
    return np.repeat(edge_mask(T, windows), Dy, axis=1).astype(np.float64)


def _parts(utt: Any) -> tuple[Mapping[str, np.ndarray], Any, Any]:
    """``(inputs, lips, valid)`` of an utterance given as a mapping or as an object with those attributes."""
    if isinstance(utt, Mapping):
        return utt, utt.get(TARGET), utt.get("valid")
    inputs = getattr(utt, "inputs", None)
    if not isinstance(inputs, Mapping):
        raise InputShapeError(f"an utterance must be a mapping of streams or have .inputs and .lips, got {type(utt)}")
    return inputs, getattr(utt, TARGET, None), getattr(utt, "valid", None)


def _prepare(
    conv: Converter, utterances: Sequence[Any], what: str, windows: Any, Dy: int, refine_experts: bool = False
) -> list[_Utt]:
    truths: list[tuple[np.ndarray, np.ndarray | None]] = []
    queries: list[tuple[Mapping[str, np.ndarray], np.ndarray | None]] = []
    for i, utt in enumerate(utterances):
        inputs, lips, valid = _parts(utt)
        if lips is None:
            raise InputShapeError(f"{what} utterance {i} has no {TARGET!r} stream (the true trajectory)")
        y = np.asarray(lips, dtype=np.float64)
        if y.ndim == 2 and y.shape[1] == Dy * len(windows):
            y = y[:, :Dy]  # given with its dynamic features: the statics are the first block
        if y.ndim != 2 or y.shape[1] != Dy or y.shape[0] == 0:
            raise InputShapeError(
                f"{what} utterance {i}: {TARGET!r} must be a non-empty (T, {Dy}) array, got {y.shape}"
            )
        T = y.shape[0]
        mask = None
        if valid is not None:
            mask = np.asarray(valid, dtype=bool)
            if mask.shape != (T,):
                raise InputShapeError(f"{what} utterance {i}: valid must be ({T},) bool, got {mask.shape}")
            y = np.where(mask[:, None], y, 0.0)
        if not np.all(np.isfinite(y)):
            raise InputShapeError(f"{what} utterance {i}: {TARGET!r} holds NaN or infinite values")
        try:  # check each utterance's inputs here, so that an error names it
            lengths = {np.shape(inputs[s])[0] for s in conv.streams if s in inputs}
        except (IndexError, TypeError) as exc:
            raise InputShapeError(f"{what} utterance {i}: malformed input streams ({exc})") from exc
        if lengths and lengths != {T}:
            raise InputShapeError(f"{what} utterance {i}: inputs have {sorted(lengths)} frames, {TARGET!r} {T}")
        truths.append((y, mask))
        queries.append((inputs, None if mask is None else ~mask))
    try:
        prepared = [conv._inputs(*q) for q in queries]  # once: the sequences and the experts' offsets read them
        seqs = conv._sequences(prepared)
    except InputShapeError as exc:
        raise InputShapeError(f"{what} utterances: {exc}") from exc
    out = []
    for seq, (y, mask), (frames, lost, _) in zip(seqs, truths, prepared, strict=True):
        weight = None if mask is None or mask.all() else mask[:, None].astype(np.float64)
        offset = x = own = None
        if conv.experts is not None:  # fixed per frame, as the sequence is (computed once)
            offset = conv.expert_offsets(frames, lost, seq)
            if refine_experts:  # the mode's own experts change: their part is recomputed per update
                x = conv._stack(frames, conv.streams, slice(None))
                own = np.ones(len(seq), dtype=bool) if lost is None else ~lost
                offset[own] = 0.0
        gather = _gather_matrix(seq, conv.gmm.n_components)
        out.append(_Utt(seq, y, _used(y.shape[0], windows, Dy), weight, gather, offset, x, own))
    return out


def _expert_step(ex: LinearExperts, u: _Utt, g_E: np.ndarray, rate: float, sd: np.ndarray) -> None:
    """One descent step of the experts' weights in place: ``dD/dA_m = sum_t x_t g_E,t`` over the frames of ``m``,
    each weight's step clipped so that a unit input moves the mean by at most ``sd / Dx``."""
    assert u.x is not None and u.own is not None
    seq = u.seq[u.own]
    x, g = u.x[u.own], g_E[u.own]
    dx = x.shape[1]
    for m in np.unique(seq):
        rows = seq == m
        ex.weight[m] -= np.clip(rate * (x[rows].T @ g[rows]), -sd[m] / dx, sd[m] / dx)


def _mean_loss(
    mu: np.ndarray, theta: np.ndarray, utts: Sequence[_Utt], windows: Any, experts: LinearExperts | None = None
) -> float:
    return float(np.mean([_forward(mu, theta, u, windows, experts)[0] for u in utts]))


def train_mcte(
    gmm: Any,
    utterances: Sequence[Any],
    *,
    mode: str | None = None,
    stream_weights: Mapping[str, float] | None = None,
    epochs: int = 10,
    learning_rate: float = 0.1,
    precision_learning_rate: float | None = None,
    decay_updates: int | None = None,
    update: Sequence[str] = ("means", "precisions"),
    heldout: Sequence[Any] | None = None,
    patience: int = 2,
    random_state: int | np.random.Generator | None = 0,
    callback: EpochCallback | None = None,
    quiet: bool = True,
    experts: Mapping[str, Any] | None = None,
) -> MCTEResult:
    """Refine the lips means and precisions of a diagonal joint GMM by MCTE (Eq. 11-15, probabilistic descent).

    Parameters
    ----------
    gmm
        A fitted diagonal :class:`~avlips.model.gmm.JointGMM` (or a ``LipsModel``: its ``gmm``); it is not modified.
    utterances
        Training utterances, each ``{stream: array}`` as :meth:`Converter.convert` takes them (the mode's input
        streams, statics or with dynamics, normalised as in training) plus ``"lips"``: the true statics ``(T, Dy)``
        (or ``(T, n_win * Dy)`` with dynamics) and optionally ``"valid"``: ``(T,)`` bool, the frames whose truth
        counts (a face was tracked; elsewhere the AUs are treated as missing and the frame is left out of the
        loss). An object with attributes ``inputs``, ``lips`` and ``valid`` works too.
    mode, stream_weights
        Which inputs give the MAP sequence (as :class:`~avlips.model.convert.Converter`); by default every input
        stream of the model (``"speech+au"`` for the paper's layout).
    epochs
        Passes over the training utterances (fewer with early stopping).
    learning_rate, precision_learning_rate
        ``eps_0`` for the means and for the log-precisions (default: 3 times ``learning_rate``); see the module
        docstring.
    decay_updates
        ``N_0`` of ``eps_n = eps_0 / (1 + n / N_0)`` (default: the number of training utterances).
    update
        Which parameters to train: ``"means"``, ``"precisions"`` and, with linear experts, ``"experts"`` (their
        weights: ``dD/dA_m = sum_t x_t (dD/dE_t)^T`` over the frames of ``m``, at the means' rate).
    heldout
        Optional held-out utterances (same form): the kept parameters are those of the epoch with the lowest
        held-out loss, and training stops after ``patience`` epochs without improvement. Without them the epoch
        with the lowest training loss is kept.
    random_state
        Seeds the shuffled order of the utterances in each epoch.
    callback
        Called as ``callback(epoch, train_loss)`` (Eq. 12) after each epoch, and once before with the ML loss
        (epoch 0). The held-out losses are in the result.
    quiet
        No progress bar.
    experts
        ``{mode: LinearExperts}`` (:mod:`avlips.model.experts`): each frame's lips mean is its mixture's plus the
        experts' fixed offset (as the converter with the same experts converts); by default a LipsModel's, else none.

    Returns
    -------
    MCTEResult
        The refined copy of the GMM and the losses of Eq. 12 per epoch.

    Raises
    ------
    TrainingError
        No utterances, full covariance, or bad settings.
    InputShapeError
        Malformed utterances.
    """
    model = getattr(gmm, "gmm", gmm)
    if getattr(model, "covariance_type", None) != "diag":
        raise TrainingError("MCTE supports diagonal-covariance GMMs only (the paper's case, Eq. 10)")
    if len(utterances) == 0:
        raise TrainingError("MCTE needs at least one training utterance")
    if epochs < 0 or learning_rate <= 0 or (precision_learning_rate is not None and precision_learning_rate <= 0):
        raise TrainingError("MCTE needs epochs >= 0 and positive learning rates")
    unknown = set(update) - {"means", "precisions", "experts"}
    if unknown or not update:
        raise TrainingError(f"update must name some of 'means', 'precisions', 'experts', got {list(update)}")
    if decay_updates is not None and decay_updates <= 0:
        raise TrainingError("decay_updates must be positive")
    if stream_weights is None:
        stream_weights = getattr(gmm, "stream_weights", None) or None
    if mode is None:  # every input stream the model has
        mode = mode_of_streams(model.layout.names)
        if mode is None:
            raise TrainingError(f"the model has no mfcc or au input stream (streams {model.layout.names})")
    if experts is None:
        experts = getattr(gmm, "experts", None) or {}
    conv = Converter(model, mode=mode, stream_weights=stream_weights, experts=experts)
    windows = check_windows(conv.windows, what="lips windows")
    Dy = model.layout.spec(TARGET).static_dim
    refine = conv.experts is not None and "experts" in update
    train = _prepare(conv, utterances, "training", windows, Dy, refine)
    held = _prepare(conv, heldout, "held-out", windows, Dy, refine) if heldout else []

    ycols = conv.ycols
    mu = np.array(model.means_[:, ycols], dtype=np.float64)
    theta0 = -np.log(np.asarray(model.covariances_[:, ycols], dtype=np.float64))
    theta = theta0.copy()
    all_y = np.concatenate([u.y for u in train])
    s2 = float(np.mean(all_y.var(axis=0))) if all_y.shape[0] > 1 else 0.0
    s2 = s2 if s2 > 0 else 1.0
    eps_mu = learning_rate if "means" in update else 0.0
    eps_theta = (precision_learning_rate or 3.0 * learning_rate) if "precisions" in update else 0.0
    N0 = decay_updates or len(train)
    rng = np.random.default_rng(random_state)

    result = MCTEResult(gmm=None)
    # the experts' weights refined beside the means: a copy (the model's stay as they are); fixed ones are in the
    # utterances' offsets already
    ex = LinearExperts(conv.experts.weight.copy(), conv.experts.bias.copy()) if refine and conv.experts else None
    result.loss_history.append(_mean_loss(mu, theta, train, windows, ex))
    if held:
        result.heldout_loss_history.append(_mean_loss(mu, theta, held, windows, ex))
    if callback is not None:
        callback(0, result.loss_history[0])
    criterion = result.heldout_loss_history if held else result.loss_history
    best = (criterion[0], mu.copy(), theta.copy(), 0, None if ex is None else ex.weight.copy())
    n = 0
    for epoch in progress(range(1, epochs + 1), total=epochs, desc="MCTE", quiet=quiet, unit="epoch"):
        for i in rng.permutation(len(train)):
            u = train[i]
            T = u.y.shape[0]
            _, r, factor, E, P, y_hat = _forward(mu, theta, u, windows, ex)
            g_E, g_theta = _frame_gradients(r, factor, E, P, y_hat, u.used, windows)
            step = 1.0 / (1.0 + n / N0)
            # trust region: no mean moves by more than one standard deviation of its Gaussian per update
            sd = np.exp(-0.5 * theta)
            if ex is not None and u.x is not None and u.own is not None:
                _expert_step(ex, u, g_E, learning_rate * step / T, sd)
            if eps_mu:
                G = u.gather @ g_E
                mu -= np.clip((eps_mu * step / T) * G, -sd, sd)
            if eps_theta:
                G = u.gather @ g_theta
                theta -= np.clip((eps_theta * step / (T * s2)) * G, -_MAX_THETA_STEP, _MAX_THETA_STEP)
                np.clip(theta, theta0 - _MAX_THETA_DRIFT, theta0 + _MAX_THETA_DRIFT, out=theta)
            n += 1
        result.loss_history.append(_mean_loss(mu, theta, train, windows, ex))
        if held:
            result.heldout_loss_history.append(_mean_loss(mu, theta, held, windows, ex))
        if callback is not None:
            callback(epoch, result.loss_history[-1])
        if not np.isfinite(criterion[-1]):
            raise TrainingError(f"MCTE diverged at epoch {epoch} (loss {criterion[-1]}); lower the learning rate")
        if criterion[-1] < best[0]:
            best = (criterion[-1], mu.copy(), theta.copy(), epoch, None if ex is None else ex.weight.copy())
        elif held and epoch - best[3] >= patience:
            break

    out = copy.deepcopy(model)
    out.means_[:, ycols] = best[1]
    out.covariances_[:, ycols] = np.exp(-best[2])
    if ex is not None and best[4] is not None:
        result.experts = LinearExperts(best[4], ex.bias)
    result.gmm = out
    result.best_epoch = best[3]
    return result
