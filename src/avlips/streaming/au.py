"""Lip action units from a live camera: per-frame face tracking, then AUs on the MFCC clock as video arrives.

Two stages, each the offline computation applied to what has arrived so far:

:class:`StreamingFaceAU`
    Video frames in, one AU vector (or "no face") per video frame out, in order. Offline
    (:func:`avlips.features.face.track_faces`, :func:`avlips.features.action_units.action_units`) the canonical face
    is the Procrustes mean of the first ``canonical_frames`` detected frames, the neutral shape the mean
    pose-normalised shape of the first ``neutral_frames`` valid frames, and runs of at most ``max_gap`` frames without
    a face are interpolated. So a frame's AUs are known once the canonical and neutral shapes are (a warm-up of
    ``canonical_frames`` detected frames, 0.4 s at 25 fps) and, in a gap, once the face is back or the gap is longer
    than ``max_gap``; until then the frame is held back, and the converter treats it as "no AU yet".
:class:`AuClock`
    Video-rate AUs in, their values on the MFCC clock out: the offline :func:`avlips.corpus.aligned_streams` (linear
    interpolation, held at the ends, ``face_valid`` false wherever a frame without a face contributes) applied to
    the video frames known at the time of asking.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from avlips.errors import InputShapeError
from avlips.streams import on_screen, resample_to_times

N_AU = 4


def _flat(points: np.ndarray) -> bool:
    """Whether landmarks span no face: their image coordinates all equal or on one line (a tracker's placeholder;
    the face's alignment cannot be solved from them)."""
    xy = np.asarray(points, dtype=np.float64).reshape(-1, 3)[:, :2]
    s = np.linalg.svd(xy - xy.mean(axis=0), compute_uv=False)
    return not (s.size == 2 and s[0] > 1e-9 and s[1] > 1e-6 * s[0])


class AuClock:
    """Video-rate AU frames, put on the MFCC clock the way :func:`avlips.corpus.aligned_streams` does.

    Frames are pushed in time order with :meth:`push` (``None`` for a frame without a face), each with the time at
    which it became known. :meth:`values` gives the AUs and the valid mask at any MFCC times from the frames known by
    a given time; :meth:`settled_time` says up to when those values can no longer change. Memory: the frames since
    :meth:`forget` was last called.
    """

    def __init__(self, interpolation: str = "linear", period: float | None = None) -> None:
        if interpolation not in ("linear", "cubic"):
            raise InputShapeError(f"unknown interpolation {interpolation!r}; use 'linear' or 'cubic'")
        if period is not None and not (np.isfinite(period) and period > 0):
            raise InputShapeError(f"the video's frame period must be positive, got {period!r}")
        self.interpolation = interpolation
        #: The video's frame period: no time is valid before the video's first frame, nor, once the video has ended,
        #: a period after its last (:func:`avlips.streams.on_screen`); None: held valid beyond the ends.
        self.period = period
        # a value depends on the frames around it and, for the cubic's tangents, on one more on either side
        self._reach = 2 if interpolation == "cubic" else 1
        self._t = np.zeros(256)
        self._cols = np.zeros((N_AU + 1, 256))  # the AUs, then 1.0 where the frame has no face, per frame
        self._known = np.zeros(256)
        self._n = 0
        self.ended = False

    def __len__(self) -> int:
        return self._n

    @property
    def last_time(self) -> float:
        """Time of the latest frame pushed (-inf before any)."""
        return float(self._t[self._n - 1]) if self._n else -np.inf

    def push(self, t: float, au: np.ndarray | None, known_at: float | None = None) -> None:
        """Add the AUs of the video frame at ``t`` seconds (MFCC clock), or None where it has no face.

        ``known_at`` is when it became known (``t`` by default): :meth:`values` can leave out frames known later.
        """
        t = float(t)
        if self.ended:
            raise InputShapeError("AU frames pushed after the end of the video")
        if not np.isfinite(t) or (self._n and t <= self._t[self._n - 1]):
            raise InputShapeError(f"AU frame times must increase strictly: {t} after {self.last_time}")
        a = np.zeros(N_AU)
        if au is not None:
            a = np.asarray(au, dtype=np.float64).reshape(-1)
            if a.shape != (N_AU,) or not np.all(np.isfinite(a)):
                raise InputShapeError(f"an AU frame must be {N_AU} finite values, got {np.asarray(au).shape}")
        if self._n == self._t.shape[0]:
            size = 2 * self._n
            self._t = np.resize(self._t, size)
            self._known = np.resize(self._known, size)
            cols = np.zeros((N_AU + 1, size))
            cols[:, : self._n] = self._cols
            self._cols = cols
        k = self._n
        self._t[k] = t
        self._cols[:N_AU, k] = a
        self._cols[N_AU, k] = 0.0 if au is not None else 1.0
        self._known[k] = t if known_at is None else float(known_at)
        self._n += 1

    def end(self) -> None:
        """No more frames will come."""
        self.ended = True

    def n_known(self, by: float) -> int:
        """How many frames were known by time ``by`` (known times never decrease)."""
        return int(np.searchsorted(self._known[: self._n], by, side="right"))

    def settled_time(self, n: int | None = None) -> float:
        """Values at MFCC times up to this one are final, from the first ``n`` frames (all by default).

        A linear value and its mask depend only on the two frames around it, so everything up to the latest frame is
        settled; a cubic value also on the tangent at the next frame, which needs the one after it, so everything up
        to the frame before the latest (everything, once the video has ended and all its frames are counted).
        """
        n = self._n if n is None else n
        if self.ended and n == self._n:
            return np.inf
        k = n - self._reach
        return float(self._t[k]) if k >= 0 else -np.inf

    def values(self, times: np.ndarray, n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """AUs ``(k, 4)`` and valid mask ``(k,)`` at MFCC ``times`` from the first ``n`` frames (all by default).

        The offline resampling (:func:`avlips.streams.resample_to_times` with this clock's interpolant): between
        the frames around each time, held before the first and after the last; a time is valid where both frames
        around it have a face (after the last known frame: if that frame has one) and, with :attr:`period`, not
        before the video's first frame nor, once the video has ended, after its last frame's period. A frame without
        a face counts with AUs 0 (the neutral face, as :func:`avlips.features.action_units.action_units` gives it);
        the cubic's tangents leave such frames out, as offline. With no frame known, AUs are 0 and nothing is valid.
        """
        times = np.asarray(times, dtype=np.float64)
        n = self._n if n is None else n
        k = times.shape[0]
        if n == 0:
            return np.zeros((k, N_AU)), np.zeros(k, dtype=bool)
        vt = self._t[:n]
        lost = self._cols[N_AU, :n]
        out = resample_to_times(self._cols[:N_AU, :n].T, vt, times, kind=self.interpolation, valid=lost == 0.0)
        valid = np.interp(times, vt, lost) == 0.0
        if self.period is not None:
            # before the video's first frame, and once it has ended after its last: no face. While it goes on, a
            # time past the frames known so far holds the latest (a video delay asks for exactly that).
            last = self._t[self._n - 1] if self.ended else np.inf
            valid &= on_screen(times, np.array([vt[0], last]), self.period)
        return out, valid

    def forget(self, before: float) -> int:
        """Drop the frames no value at MFCC times ``>= before`` depends on (all but the last one or, cubic, two).

        Returns how many were dropped.
        """
        i = int(np.searchsorted(self._t[: self._n], before, side="right")) - self._reach
        if i <= 0:
            return 0
        m = self._n - i
        self._t[:m] = self._t[i : self._n].copy()
        self._known[:m] = self._known[i : self._n].copy()
        self._cols[:, :m] = self._cols[:, i : self._n].copy()
        self._n = m
        return i


class StreamingFaceAU:
    """Face tracking and lip AUs one video frame at a time, equal to the offline features after the warm-up.

    Parameters
    ----------
    neutral_frames, max_gap
        As in :class:`avlips.features.config.FeatureConfig`.
    canonical_frames
        Detected frames whose Procrustes mean is the canonical face (as :func:`avlips.features.face.track_faces`).
    tracker
        Anything with ``process(rgb) -> (N, 3) | None`` (a :class:`avlips.features.face.FaceTracker`); made on
        first use when None, and closed by :meth:`close`.

    Notes
    -----
    :meth:`push` returns the ``(time, au | None)`` of every video frame whose AUs became known, in order.
    """

    def __init__(
        self,
        *,
        neutral_frames: int = 5,
        max_gap: int = 3,
        canonical_frames: int = 10,
        tracker: Any | None = None,
        tracker_factory: Callable[[], Any] | None = None,
    ) -> None:
        self.neutral_frames = int(neutral_frames)
        self.max_gap = int(max_gap)
        self.canonical_frames = int(canonical_frames)
        self._tracker = tracker
        self._own_tracker = tracker is None
        self._factory = tracker_factory
        self._times: list[float] = []  # frames not yet emitted
        self._points: list[np.ndarray | None] = []
        self._last_detected: tuple[float, np.ndarray] | None = None  # for interpolating a gap
        self._canonical: np.ndarray | None = None
        self._neutral_measures: np.ndarray | None = None
        self._warm: list[tuple[float, np.ndarray | None]] = []  # frames of the warm-up, all kept
        self._long_gap = False  # inside a run of frames without a face longer than max_gap
        self.seconds_tracking = 0.0
        self.n_frames = 0  # video frames seen, and those in which the tracker found the face
        self.n_detected = 0

    def close(self) -> None:
        """Close the tracker if this object made it."""
        if self._own_tracker and self._tracker is not None:
            self._tracker.close()
            self._tracker = None

    def _track(self, rgb: np.ndarray) -> np.ndarray | None:
        import time

        if self._tracker is None:
            if self._factory is not None:
                self._tracker = self._factory()
            else:
                from avlips.features.face import FaceTracker

                self._tracker = FaceTracker()
        t0 = time.perf_counter()
        pts = self._tracker.process(rgb)
        self.seconds_tracking += time.perf_counter() - t0
        return None if pts is None else np.asarray(pts, dtype=np.float64)

    def push(self, rgb: np.ndarray, t: float) -> list[tuple[float, np.ndarray | None]]:
        """Track one RGB frame taken at ``t`` seconds; return the frames whose AUs are now known."""
        return self.push_landmarks(self._track(rgb), t)

    def push_landmarks(self, points: np.ndarray | None, t: float) -> list[tuple[float, np.ndarray | None]]:
        """As :meth:`push`, from landmarks already tracked (``None``, any NaN, or points that span no face: all
        equal or on one line, for no face)."""
        if points is not None and (not np.all(np.isfinite(points)) or _flat(points)):
            points = None
        self.n_frames += 1
        self.n_detected += points is not None
        if self._canonical is None:
            self._warm.append((float(t), points))
            n_detected = sum(p is not None for _, p in self._warm)
            if n_detected < self.canonical_frames:
                return []
            return self._start()
        self._times.append(float(t))
        self._points.append(points)
        return self._drain(final=False)

    def end(self) -> list[tuple[float, np.ndarray | None]]:
        """The video has ended: settle every frame held back."""
        if self._canonical is None:
            return self._start(final=True) if any(p is not None for _, p in self._warm) else self._no_face()
        return self._drain(final=True)

    def _no_face(self) -> list[tuple[float, np.ndarray | None]]:
        out: list[tuple[float, np.ndarray | None]] = [(t, None) for t, _ in self._warm]
        self._warm = []
        return out

    def _start(self, *, final: bool = False) -> list[tuple[float, np.ndarray | None]]:
        """The warm-up is complete: fix the canonical face and the neutral shape, then emit the frames so far."""
        from avlips.features.face import canonical_face, track_from_landmarks

        times = np.array([t for t, _ in self._warm])
        n = next(p for _, p in self._warm if p is not None).shape[0]
        pts = np.stack([p if p is not None else np.full((n, 3), np.nan) for _, p in self._warm])
        detected = np.all(np.isfinite(pts), axis=(1, 2))
        self._canonical = canonical_face(pts[np.flatnonzero(detected)[: self.canonical_frames]])
        # the offline track of the warm-up frames gives their gap filling and the neutral shape
        track = track_from_landmarks(pts, times=times, max_gap=self.max_gap, canonical=self._canonical)
        valid_idx = np.flatnonzero(track.valid)[: self.neutral_frames]
        if len(valid_idx) < self.neutral_frames:  # the video ended first: too few faces for a neutral shape
            self._canonical = None
            return self._no_face()
        from avlips.features.action_units import lip_measures

        shapes = track.normalized_landmarks()[valid_idx]
        self._neutral_measures = lip_measures(shapes.mean(axis=0))
        self._times = [float(t) for t in times]
        self._points = [p for _, p in self._warm]
        self._warm = []
        return self._drain(final=final)

    def _au_of(self, points: np.ndarray) -> np.ndarray:
        from avlips.features.action_units import AU_RANGES, FULL_CHANGE, lip_measures
        from avlips.features.face import STABLE_LANDMARKS, similarity_fit

        assert self._canonical is not None and self._neutral_measures is not None
        stable = list(STABLE_LANDMARKS)
        s, R, tr = similarity_fit(self._canonical[stable], points[None, stable])
        norm = ((points - tr[0]) @ R[0]) / s[0]
        au = (lip_measures(norm) - self._neutral_measures) / FULL_CHANGE
        low = np.array([r[0] for r in AU_RANGES])
        high = np.array([r[1] for r in AU_RANGES])
        return np.asarray(np.clip(au, low, high))

    def _drain(self, *, final: bool) -> list[tuple[float, np.ndarray | None]]:
        """Emit the leading frames whose status is settled (detected, or in a gap that is closed or too long)."""
        out: list[tuple[float, np.ndarray | None]] = []
        while self._times:
            p0 = self._points[0]
            if p0 is not None:
                out.append((self._times[0], self._au_of(p0)))
                self._last_detected = (self._times[0], p0)
                self._long_gap = False
                del self._times[0], self._points[0]
                continue
            # a gap starts here: how long is it?
            run = 0
            while run < len(self._points) and self._points[run] is None:
                run += 1
            closed = run < len(self._points)
            if run > self.max_gap or self._long_gap:  # too long: no face in these frames, whatever comes next
                for _ in range(run):
                    out.append((self._times[0], None))
                    del self._times[0], self._points[0]
                self._long_gap = True
                continue
            if not closed and not final:
                break  # a short gap so far: wait for the face to come back or the gap to grow
            before = self._last_detected
            after: tuple[float, np.ndarray] | None = None
            if closed:
                p_after = self._points[run]
                assert p_after is not None
                after = (self._times[run], p_after)
            for k in range(run):
                tk = self._times[0]
                pk: np.ndarray | None = None
                if before is None and after is not None:
                    pk = after[1]
                elif after is None and before is not None:
                    pk = before[1]
                elif before is not None and after is not None:
                    span = after[0] - before[0]
                    w = (tk - before[0]) / span if span > 0 else (k + 1) / (run + 1)
                    pk = (1 - w) * before[1] + w * after[1]
                out.append((tk, None if pk is None else self._au_of(pk)))
                del self._times[0], self._points[0]
        return out
