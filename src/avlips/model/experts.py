"""Linear experts of the diagonal joint GMM: each mixture's lips mean moved along its own regression on the inputs.

With diagonal covariance (the paper's Eq. 10) the lips mean of a mixture does not depend on the input: conversion
by the MAP mixture sequence picks one of ``M`` fixed lips vectors per frame, a vector quantiser that MLPG then
smooths. Within a mixture the inputs still say much about the lips (on GRID s1's open protocol a ridge line per
mixture takes the ML GMM's error from speech from 1.10 to 0.94 of a ridge regression's, README "Results on GRID
s1"), so each mixture ``m`` of a mode gets a
linear regression of the lips ``[static | delta | ...]`` on that mode's input frames ``x_t`` (with their dynamics,
as the GMM reads them), fitted on the training frames of its MAP sequence:

    E_t = mu_{m_t} + A_{m_t} x_t + d_{m_t}

``mu`` stays the GMM's lips mean (what MCTE refines, Eq. 13-15 unchanged: ``dE_t / dmu_m = I``), ``A x + d`` a fixed
offset per frame, and the lips variances become the residual variances about it. It is the conditional mean of a
full-covariance GMM (Eq. 8) with the cross-covariance estimated on the MAP frames (by ridge regression), at the cost
of a diagonal one: the mixture sequence, MLPG and MCTE are the paper's.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from avlips.errors import InputShapeError, ModelFormatError, TrainingError

__all__ = ["LinearExperts", "fit_experts", "mode_offsets", "EXPERTS_RIDGE"]

#: Ridge penalty per training frame of a mixture, on the normalised inputs (unit variance): a light shrinkage.
EXPERTS_RIDGE = 1e-2


@dataclass(frozen=True)
class LinearExperts:
    """Per mixture, a linear map from one mode's input frames to an offset of its lips mean.

    Attributes
    ----------
    weight
        ``(M, Dx, Dy)`` float64: ``A_m``, input frame (the mode's streams with their dynamics, layout order) to the
        lips ``[static | delta | ...]`` (window-major).
    bias
        ``(M, Dy)`` float64: ``d_m``.
    """

    weight: np.ndarray
    bias: np.ndarray

    def __post_init__(self) -> None:
        w, b = np.asarray(self.weight), np.asarray(self.bias)
        if w.ndim != 3 or b.shape != (w.shape[0], w.shape[2]):
            raise InputShapeError(f"linear experts must be (M, Dx, Dy) and (M, Dy), got {w.shape} and {b.shape}")

    @property
    def input_dim(self) -> int:
        return int(self.weight.shape[1])

    def offsets(self, x: np.ndarray, sequence: np.ndarray) -> np.ndarray:
        """``A_m x_t + d_m`` of each frame's mixture ``m = sequence[t]``, ``(T, Dy)``."""
        seq = np.asarray(sequence, dtype=np.int64)
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.input_dim or seq.shape != (x.shape[0],):
            raise InputShapeError(
                f"expert inputs must be (T, {self.input_dim}) with one mixture per frame, got {x.shape}, {seq.shape}"
            )
        # one product per mixture used, (T_m, Dx) @ (Dx, Dy), on the frames sorted by mixture: contiguous slices
        # instead of a mask over every frame per mixture
        order = np.argsort(seq, kind="stable")
        ordered = seq[order]
        xs = x[order]
        sorted_out = self.bias[ordered]
        cuts = (np.flatnonzero(np.diff(ordered)) + 1).tolist()
        for lo, hi in zip([0, *cuts], [*cuts, len(seq)], strict=True):
            if hi > lo:  # (no frames: no slice)
                sorted_out[lo:hi] += xs[lo:hi] @ self.weight[ordered[lo]]
        out = np.empty_like(sorted_out)
        out[order] = sorted_out
        return out

    def all_offsets(self, x: np.ndarray) -> np.ndarray:
        """``A_m x_t + d_m`` for every frame and mixture, ``(T, M, Dy)`` (the soft mixture sequence's means)."""
        x = np.asarray(x, dtype=np.float64)
        return np.einsum("td,mdk->tmk", x, self.weight) + self.bias[None]

    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}.weight": self.weight, f"{prefix}.bias": self.bias}

    @classmethod
    def from_arrays(
        cls, arrays: Mapping[str, np.ndarray], prefix: str, shape: tuple[int, int, int], source: str
    ) -> LinearExperts:
        """The experts stored under ``prefix``, checked against the ``(M, Dx, Dy)`` the model's layout implies."""
        parts = []
        for key, want in (("weight", shape), ("bias", (shape[0], shape[2]))):
            name = f"{prefix}.{key}"
            if name not in arrays:
                raise ModelFormatError(f"{source}: array {name} is missing")
            a = np.asarray(arrays[name])
            if a.dtype != np.float64 or a.shape != want:
                raise ModelFormatError(f"{source}: array {name} must be float64 {want}, got {a.dtype} {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ModelFormatError(f"{source}: array {name} holds NaN or infinite values")
            parts.append(a.copy())
        return cls(parts[0], parts[1])


def mode_offsets(
    experts: LinearExperts,
    fallback: LinearExperts | None,
    x: np.ndarray,
    sequence: np.ndarray | None,
    lost: np.ndarray | None = None,
    x_lost: np.ndarray | None = None,
) -> np.ndarray:
    """A mode's offsets, the one rule of offline and streaming conversion: the mode's ``experts`` on the frames
    with their inputs (``x``: those frames' rows), speech's (``fallback``, on ``x_lost``) on the ``lost`` frames (no
    AUs, as their posteriors are speech's), none there without a fallback.

    ``sequence``: each frame's mixture ``(T,)``, giving ``(T, Dy)``; None: every mixture, ``(T, M, Dy)``.
    """

    def part(ex: LinearExperts, rows: np.ndarray, where: np.ndarray | slice) -> np.ndarray:
        return ex.offsets(rows, sequence[where]) if sequence is not None else ex.all_offsets(rows)

    if lost is None or not lost.any():
        return part(experts, x, slice(None))
    T, (M, _, Dy) = lost.shape[0], experts.weight.shape
    out = np.zeros((T, Dy) if sequence is not None else (T, M, Dy))
    if not lost.all():
        out[~lost] = part(experts, x, ~lost)
    if fallback is not None and x_lost is not None:
        out[lost] = part(fallback, x_lost, lost)
    return out


def fit_experts(
    x: Sequence[np.ndarray],
    y: Sequence[np.ndarray],
    sequences: Sequence[np.ndarray],
    means: np.ndarray,
    variances: np.ndarray,
    *,
    valid: Sequence[np.ndarray] | None = None,
    ridge: float = EXPERTS_RIDGE,
    variance_floor: float = 1e-6,
) -> tuple[LinearExperts, np.ndarray]:
    """Fit each mixture's regression on the frames of its MAP sequence, and its residual variances.

    Parameters
    ----------
    x, y, sequences
        Per training utterance: the mode's input frames ``(T, Dx)``, the lips with their dynamics ``(T, Dy)``
        and the MAP mixture of each frame ``(T,)``.
    means, variances
        The GMM's lips means and variances ``(M, Dy)``: a mixture with too few frames to fit (fewer than ``2 Dx``)
        keeps them, with no offset.
    valid
        Per utterance ``(T,)`` bool, the frames to fit on (a face tracked); all by default.
    ridge
        Penalty per frame on the weights (:data:`EXPERTS_RIDGE`).
    variance_floor
        Smallest residual variance, relative to each dimension's variance over the training frames.

    Returns
    -------
    (LinearExperts, (M, Dy) residual variances)
    """
    means = np.asarray(means, dtype=np.float64)
    variances = np.asarray(variances, dtype=np.float64)
    M, Dy = means.shape
    if not (len(x) == len(y) == len(sequences)) or not x:
        raise TrainingError("linear experts need the same number (>= 1) of inputs, lips and mixture sequences")
    keep = [np.ones(len(s), dtype=bool) for s in sequences] if valid is None else [np.asarray(v, bool) for v in valid]
    X = np.concatenate([np.asarray(a, dtype=np.float64)[k] for a, k in zip(x, keep, strict=True)])
    Y = np.concatenate([np.asarray(a, dtype=np.float64)[k] for a, k in zip(y, keep, strict=True)])
    S = np.concatenate([np.asarray(s, dtype=np.int64)[k] for s, k in zip(sequences, keep, strict=True)])
    if X.shape[0] != Y.shape[0] or Y.shape[1] != Dy or X.ndim != 2:
        raise TrainingError(f"linear experts: inputs {X.shape} and lips {Y.shape} do not match ({Dy} lips columns)")
    Dx = X.shape[1]
    # the floor's scale from every 10th frame: a pass over all of them costs more than the fits (memory-bound)
    floor = variance_floor * np.maximum(Y[::10].var(axis=0), 1e-12) if len(Y) > 10 else np.full(Dy, variance_floor)
    weight = np.zeros((M, Dx, Dy))
    bias = np.zeros((M, Dy))
    resid = variances.copy()
    order = np.argsort(S, kind="stable")  # each mixture's frames one slice, not a mask over all frames per mixture
    X, Y = X[order], Y[order]
    bounds = np.searchsorted(S[order], np.arange(M + 1))
    for m in range(M):
        n = int(bounds[m + 1] - bounds[m])
        if n < 2 * Dx:
            continue
        xm, ym = X[bounds[m] : bounds[m + 1]], Y[bounds[m] : bounds[m + 1]]
        x_bar, y_bar = xm.mean(axis=0), ym.mean(axis=0)
        xc, yc = xm - x_bar, ym - y_bar
        a = np.linalg.solve(xc.T @ xc + ridge * n * np.eye(Dx), xc.T @ yc)
        weight[m] = a
        bias[m] = y_bar - x_bar @ a - means[m]  # E = mu + A x + d passes through the frames' own mean
        r = yc - xc @ a
        resid[m] = np.maximum(np.mean(r * r, axis=0), floor)
    return LinearExperts(weight, bias), resid
