"""Trajectory-guided sample selection: which real mouth image of the library to show at each frame.

The converted lips PCA trajectory (the output of MLPG, Eq. 5) guides the choice of real training mouth crops
(:class:`avlips.samples.SampleLibrary`), as in the photo-real talking heads of Wang, Qian, Soong et al. (2010). The
sequence minimises, by Viterbi over a lattice of candidates,

``sum_t target(t, s_t) + sum_t concat(s_{t-1}, s_t)``

- **target cost**: the squared distance in PCA space between the sample's eigenlips coefficients and the trajectory
  at frame ``t``, over the library's total variance (so the weights below do not depend on the basis' scale); the
  PCA basis is orthonormal, so this is the pixel distance of the two reconstructions;
- **concatenation cost**: 0 when ``s_t`` is the frame that follows ``s_{t-1}`` in its recording (real motion, no
  seam); otherwise a fixed ``join_cost`` plus ``continuity`` times the visual distance between the frame that would
  have followed ``s_{t-1}`` and ``s_t`` (a jump to a similar image is cheap).

The lattice at frame ``t`` holds the ``candidates`` samples nearest the trajectory there and, so that runs of
consecutive frames survive however long they last, the ``beam`` next frames of the best paths into frame ``t - 1``
(ranked by their path cost plus their target cost). Each step is a few ``(C, C)`` array operations
(``C = candidates + beam``), so a minute of 25 fps video is selected in tens of milliseconds; the nearest samples are
found in a k-d tree.

:func:`select_samples` decodes a whole utterance; :class:`StreamingSelector` the same lattice with a bounded
look-ahead (fixed-lag Viterbi: frame ``t`` is decided once frame ``t + lookahead`` has arrived, from the best path
into it), equal to :func:`select_samples` when the look-ahead reaches the end.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from avlips.errors import InputShapeError
from avlips.samples import SampleLibrary


@dataclass(frozen=True)
class SelectionSettings:
    """The costs and the lattice of sample selection (see the module docstring).

    Parameters
    ----------
    candidates
        Samples nearest the trajectory considered at each frame.
    beam
        Next frames of the best paths kept as further candidates (0: nearest samples only).
    join_cost
        Cost of showing a sample that is not the next frame of the previous one, in units of the target cost
        (the squared PCA distance over the library's total variance).
    continuity
        Weight of the visual distance across such a jump.
    gain
        The targets' deviations from their mean are scaled by this before selection (1: as converted). A
        trajectory converted from speech alone moves less than the truth (its articulation, ``avlips score``), so
        its mouths open less; a gain above 1 selects the wider real mouths it stands for.
    """

    candidates: int = 12
    beam: int = 12
    join_cost: float = 0.05
    continuity: float = 1.0
    gain: float = 1.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.gain) and 0.5 <= self.gain <= 2.0):
            raise InputShapeError(f"gain must be from 0.5 to 2, got {self.gain!r}")
        if not (isinstance(self.candidates, int) and 1 <= self.candidates <= 1024):
            raise InputShapeError(f"candidates must be an integer from 1 to 1024, got {self.candidates!r}")
        if not (isinstance(self.beam, int) and 0 <= self.beam <= 1024):
            raise InputShapeError(f"beam must be an integer from 0 to 1024, got {self.beam!r}")
        for name in ("join_cost", "continuity"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise InputShapeError(f"{name} must be finite and >= 0, got {v!r}")


@dataclass
class Selection:
    """A selected sample sequence.

    Attributes
    ----------
    index
        ``(T,)`` sample index per frame.
    joins
        ``(T,)`` bool: frame ``t`` is not the next frame of frame ``t - 1``'s sample (False at frame 0).
    cost
        The sequence's total cost.
    """

    index: np.ndarray
    joins: np.ndarray
    cost: float


class Lattice:
    """The costs over one library, and one Viterbi step at a time (what offline and streaming selection share)."""

    def __init__(self, library: SampleLibrary, settings: SelectionSettings | None = None) -> None:
        self.settings = settings or SelectionSettings()
        self.coefs = np.ascontiguousarray(library.coefs, dtype=np.float32)
        n = self.coefs.shape[0]
        if n == 0:
            raise InputShapeError("the sample library is empty")
        self.succ = library.neighbour(np.arange(n), 1)
        # where a jump away from sample i is measured from: the frame that would have followed it, else itself
        self.after = np.where(self.succ >= 0, self.succ, np.arange(n))
        variance = float(np.sum(np.var(self.coefs.astype(np.float64), axis=0)))
        self.scale = variance if variance > 0 else 1.0
        self.k = min(self.settings.candidates, n)
        # exact nearest samples by a k-d tree: 0.1 ms a frame at 25,000 samples, against 0.6-0.9 ms for one BLAS
        # product and a partial sort per block of frames
        self.tree = cKDTree(self.coefs.astype(np.float64))

    def _check(self, targets: np.ndarray) -> np.ndarray:
        y = np.asarray(targets, dtype=np.float64)
        if y.ndim != 2 or y.shape[1] != self.coefs.shape[1]:
            raise InputShapeError(f"targets must be (T, {self.coefs.shape[1]}) PCA coefficients, got {y.shape}")
        if not np.all(np.isfinite(y)):
            raise InputShapeError("the targets of sample selection must be finite")
        return y

    def nearest(self, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ``candidates`` samples nearest each target frame and their target costs, ``(T, k)`` each."""
        y = self._check(targets)
        dist, idx = self.tree.query(y, k=self.k)
        dist, idx = np.asarray(dist).reshape(len(y), self.k), np.asarray(idx, dtype=np.int64).reshape(len(y), self.k)
        return idx, dist**2 / self.scale

    def target_cost(self, index: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Target cost of samples ``index`` at one target frame ``(K,)``."""
        diff = self.coefs[index].astype(np.float64) - target[None, :]
        return np.sum(diff * diff, axis=1) / self.scale

    def concat_cost(self, prev: np.ndarray, cand: np.ndarray) -> np.ndarray:
        """``(P, C)`` concatenation costs from samples ``prev`` to samples ``cand``."""
        s = self.settings
        a = self.coefs[self.after[prev]].astype(np.float64)
        b = self.coefs[cand].astype(np.float64)
        visual = np.maximum(np.sum(a * a, axis=1)[:, None] + np.sum(b * b, axis=1)[None, :] - 2.0 * a @ b.T, 0.0)
        cost = s.join_cost + s.continuity * visual / self.scale
        cost[self.succ[prev][:, None] == cand[None, :]] = 0.0
        return cost

    def step(
        self,
        prev: np.ndarray,
        delta: np.ndarray,
        near: np.ndarray,
        near_cost: np.ndarray,
        target: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One Viterbi step: the candidates of the next frame, their best path costs and back pointers into ``prev``."""
        cand, tc = near, near_cost
        if self.settings.beam > 0:
            nxt = self.succ[prev]
            ok = np.flatnonzero(nxt >= 0)
            if ok.size:
                tc_next = self.target_cost(nxt[ok], target)
                order = np.argsort(delta[ok] + tc_next, kind="stable")[: self.settings.beam]
                cand = np.concatenate([near, nxt[ok][order]])
                tc = np.concatenate([near_cost, tc_next[order]])
        total = delta[:, None] + self.concat_cost(prev, cand)
        back = np.argmin(total, axis=0)
        new = total[back, np.arange(cand.size)] + tc
        return cand, new, back


def _backtrack(cands: Sequence[np.ndarray], backs: Sequence[np.ndarray | None], last: int) -> list[int]:
    """Sample indices of the path ending at position ``last`` of the final candidates."""
    out = []
    pos = last
    for cand, back in zip(reversed(cands), reversed(backs), strict=True):
        out.append(int(cand[pos]))
        if back is not None:
            pos = int(back[pos])
    return out[::-1]


def _selection(lattice: Lattice, index: np.ndarray, targets: np.ndarray) -> Selection:
    """The :class:`Selection` of a path, with its joins and total cost recomputed from the costs."""
    joins = np.zeros(index.shape[0], dtype=bool)
    cost = 0.0
    if index.size:
        y = lattice._check(targets)
        diff = lattice.coefs[index].astype(np.float64) - y
        cost = float(np.sum(diff * diff) / lattice.scale)
        joins[1:] = lattice.succ[index[:-1]] != index[1:]
        for t in np.flatnonzero(joins):
            cost += float(lattice.concat_cost(index[t - 1 : t], index[t : t + 1])[0, 0])
    return Selection(index=index, joins=joins, cost=cost)


def select_samples(library: SampleLibrary, targets: np.ndarray, settings: SelectionSettings | None = None) -> Selection:
    """The sample sequence of least total cost along a PCA trajectory (Viterbi over the candidate lattice).

    Parameters
    ----------
    library
        The samples (:class:`avlips.samples.SampleLibrary`), in the basis of ``targets``.
    targets
        ``(T, K)`` eigenlips coefficients per output frame at the library's frame rate (the converted trajectory,
        resampled).
    settings
        Costs and lattice size.

    Returns
    -------
    Selection
    """
    lattice = Lattice(library, settings)
    y = lattice._check(targets)
    if y.shape[0] == 0:
        return Selection(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool), 0.0)
    if lattice.settings.gain != 1.0:
        mean = y.mean(axis=0)
        y = mean + lattice.settings.gain * (y - mean)
    near, near_cost = lattice.nearest(y)
    cands: list[np.ndarray] = [near[0]]
    backs: list[np.ndarray | None] = [None]
    delta = near_cost[0]
    for t in range(1, y.shape[0]):
        cand, delta, back = lattice.step(cands[-1], delta, near[t], near_cost[t], y[t])
        delta = delta - delta.min()  # only the differences matter; keeps the numbers small
        cands.append(cand)
        backs.append(back)
    index = np.asarray(_backtrack(cands, backs, int(np.argmin(delta))), dtype=np.int64)
    return _selection(lattice, index, y)


class StreamingSelector:
    """Sample selection frame by frame with a bounded look-ahead (fixed-lag Viterbi).

    Frame ``t`` is decided when frame ``t + lookahead`` has been pushed: the best path into the newest frame is
    traced back and its sample at ``t`` shown. The forward pass is the one :func:`select_samples` runs, so with a
    look-ahead reaching the end (and :meth:`flush`) the result is the same; with a short one a decided frame may not
    lie on the path of the frame before it, which then counts as one more join. A ``gain`` scales the targets
    about ``center`` or, without one, about the mean of those pushed so far (offline: the whole utterance's).

    Parameters
    ----------
    library
        The samples.
    settings
        Costs and lattice size.
    lookahead
        Frames of look-ahead (0: each frame decided as it arrives).
    center
        ``(K,)``: what ``gain`` scales the targets about, when known beforehand (an offline trajectory's mean:
        then the selection equals :func:`select_samples`'s with a look-ahead reaching the end); None: the mean of
        the targets pushed so far.
    batch
        Frames decided at a time: once ``lookahead + batch`` wait, the oldest ``batch`` are decided from one trace
        back (each with at least ``lookahead`` frames of look-ahead), so an offline caller with a long look-ahead
        pays one trace back per ``batch`` frames instead of one per frame.
    """

    def __init__(
        self,
        library: SampleLibrary,
        settings: SelectionSettings | None = None,
        *,
        lookahead: int = 6,
        center: np.ndarray | None = None,
        batch: int = 1,
    ) -> None:
        if not (isinstance(lookahead, int) and lookahead >= 0):
            raise InputShapeError(f"the look-ahead must be an integer >= 0 frames, got {lookahead!r}")
        if not (isinstance(batch, int) and batch >= 1):
            raise InputShapeError(f"the batch must be an integer >= 1 frames, got {batch!r}")
        self.batch = batch
        self.lattice = Lattice(library, settings)
        self.lookahead = lookahead
        self._cands: deque[np.ndarray] = deque()
        self._backs: deque[np.ndarray | None] = deque()
        self._delta: np.ndarray | None = None
        self._last: np.ndarray | None = None
        self._sum: np.ndarray | float = 0.0
        self._count = 0
        self._center = None if center is None else np.asarray(center, dtype=np.float64)
        self.decided: list[int] = []

    def push(self, targets: np.ndarray) -> np.ndarray:
        """Add ``(n, K)`` target frames; returns the sample indices of the frames decided by them, in order."""
        y = self.lattice._check(targets)
        out: list[int] = []
        if y.shape[0] == 0:
            return np.zeros(0, dtype=np.int64)
        gain = self.lattice.settings.gain
        if gain != 1.0 and self._center is not None:
            y = self._center + gain * (y - self._center)
        elif gain != 1.0:  # about the mean of the targets so far (the whole utterance's is not known yet)
            sums = self._sum + np.cumsum(y, axis=0)
            counts = self._count + np.arange(1, y.shape[0] + 1)
            self._sum, self._count = sums[-1], int(counts[-1])
            mean = sums / counts[:, None]
            y = mean + gain * (y - mean)
        near, near_cost = self.lattice.nearest(y)
        for t in range(y.shape[0]):
            if self._delta is None or self._last is None:
                cand, delta, back = near[t], near_cost[t], None
            else:
                cand, delta, back = self.lattice.step(self._last, self._delta, near[t], near_cost[t], y[t])
                delta = delta - delta.min()
            self._cands.append(cand)
            self._backs.append(back)
            self._last, self._delta = cand, delta
            if len(self._cands) >= self.lookahead + self.batch:
                # the oldest undecided frames: on the best path into the newest one
                out.extend(_backtrack(self._cands, self._backs, int(np.argmin(delta)))[: self.batch])
                for _ in range(self.batch):
                    self._cands.popleft()
                    self._backs.popleft()
        self.decided.extend(out)
        return np.asarray(out, dtype=np.int64)

    def flush(self) -> np.ndarray:
        """Decide every frame still waiting for its look-ahead (the end of the input)."""
        if not self._cands or self._delta is None:
            return np.zeros(0, dtype=np.int64)
        path = _backtrack(self._cands, self._backs, int(np.argmin(self._delta)))
        self._cands.clear()
        self._backs.clear()
        self.decided.extend(path)
        return np.asarray(path, dtype=np.int64)


__all__ = ["Lattice", "Selection", "SelectionSettings", "StreamingSelector", "select_samples"]
