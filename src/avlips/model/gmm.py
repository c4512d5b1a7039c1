"""The joint-density Gaussian mixture over the streams ``[mfcc | au | lips]`` (section IV.A of the paper).

One :class:`JointGMM` is trained by EM on joint frames stacked from many utterances (Eq. 1). Conversion needs the
posteriors ``P(m | X_t)`` from any subset of the input streams (speech, AUs or both: the three modes of the paper come
from one model, because a Gaussian's marginal is exact) and the conditional of ``Y`` given ``X`` (Eq. 8-9, or Eq. 10
for diagonal covariance).

Stream weights
--------------
The per-component log-likelihood is ``sum_s w_s log N_s(x_s; mu_ms, Sigma_ms)`` over the streams of the layout, in
training (the E-step) and in the posteriors, as the paper weights its streams ("AU owns all the stream weights").
With weights the objective is no longer a normalised density, but EM still never lowers it: the M-step of each
stream's parameters is the ordinary weighted ML estimate, whatever ``w_s``. A stream of weight 0 still has its
parameters estimated (the lips stream must be, for conversion), it just does not move the posteriors.

For ``covariance_type="diag"`` the weighted sum is exact per dimension. For ``"full"``, streams are blocks: when
the streams involved all have the same weight ``w`` the log-likelihood is ``w log N(x; mu, Sigma)`` with the full
(cross-stream) covariance, so the default (all weights 1) is the ordinary joint density and its marginals; when the
weights differ, ``N_s`` is the marginal Gaussian of stream ``s``'s block and the cross-stream covariances enter only
the conditional (Eq. 8-9), not the posteriors.

Numerics
--------
Frames are processed in chunks (bounded memory), shifted by the training mean (less cancellation), and the diagonal
log-density is one BLAS product per chunk: ``[x**2 | x] @ [-P/2 | mu P].T + c`` with ``P`` the (weighted) precisions.
The same ``[x**2 | x]`` block gives the M-step statistics ``resp.T @ [x**2 | x]`` in the same pass, so one EM
iteration reads the data once; when a block's posteriors are peaked (at most 1/8 of them above ``RESP_SKIP`` =
1e-12, the usual case after a few iterations) the M-step sums skip the negligible ones in a compiled loop instead of
the dense product. Posteriors use log-sum-exp. Variances are floored at ``reg_covar`` times the data's
variance in that dimension (a constant dimension gets ``reg_covar`` times the mean variance), so no component
collapses and constant inputs never give NaN. The floor is a constraint, not a bias: diagonal variances are
``max(var, floor)`` and full covariances the constrained ML estimate ``Sigma >= diag(floor)``, so EM stays monotone
(for full covariance with unequal stream weights, exactly so while the floor does not bind).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from scipy.linalg import lapack

from avlips.errors import InputShapeError, ModelFormatError, TrainingError
from avlips.streams import JointLayout

_LOG_2PI = float(np.log(2.0 * np.pi))
_EPS = 10.0 * np.finfo(np.float64).eps
COVARIANCE_TYPES = ("diag", "full")

Callback = Callable[[int, float], None]
# Per weighted block: its columns, its weight, and per component (whitening matrix inv(L).T, log-determinant).
_Factors = list[tuple[np.ndarray, float, list[tuple[np.ndarray, float]]]]


def _as_frames(X: np.ndarray, dim: int, what: str) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != dim:
        raise InputShapeError(f"{what} must be (T, {dim}), got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        bad = int(X.size - np.count_nonzero(np.isfinite(X)))
        raise InputShapeError(f"{what} holds {bad} NaN or infinite values")
    return X


def _logsumexp_rows(L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In place: turn log-probabilities ``L`` (n, M) into posteriors; return them and the row log-sum-exp."""
    mx = L.max(axis=1, keepdims=True)
    L -= mx
    np.exp(L, out=L)
    s = L.sum(axis=1, keepdims=True)
    L /= s
    return L, (np.log(s) + mx)[:, 0]


#: Posteriors at or below this are left out of the M-step sums when a block's posteriors are sparse (their share of
#: any sufficient statistic is below ``M * RESP_SKIP`` per frame, far under the rounding of the sums of a corpus).
RESP_SKIP = 1e-12
#: A block's M-step uses the sparse kernel when at most this fraction of its posteriors exceed RESP_SKIP.
_SPARSE_FRACTION = 0.125


def _floor_covariances(cov: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """The ML covariance under the constraint ``Sigma >= diag(floor)``: eigenvalues of the whitened matrix clipped at 1.

    In one dimension this is ``max(var, floor)``, the diagonal case's floor; the likelihood of each component is
    maximised subject to the constraint, so EM stays monotone, and every covariance is positive definite.
    """
    root = np.sqrt(floor)
    white = cov / root[None, :, None] / root[None, None, :]
    white = 0.5 * (white + np.swapaxes(white, 1, 2))
    vals, vecs = np.linalg.eigh(white)
    clipped = (vecs * np.maximum(vals, 1.0)[:, None, :]) @ np.swapaxes(vecs, 1, 2)
    out = clipped * root[None, :, None] * root[None, None, :]
    return 0.5 * (out + np.swapaxes(out, 1, 2))


#: The largest magnitude of a GMM mean in the joint space (its square bounds the variances): ten times the largest
#: lips coefficient of 80 x 48 colour crops, 255 * sqrt(11 520).
MAX_GMM_MEAN = 3e5


class JointGMM:
    """Joint-density GMM over the streams of a :class:`~avlips.streams.JointLayout`, trained by EM (Eq. 1).

    The interface follows scikit-learn's ``GaussianMixture`` and adds stream weights, marginal posteriors from any
    subset of streams, and the conditional distribution of the target stream (Eq. 8-10).

    Parameters
    ----------
    n_components
        Number of mixture components ``M``.
    layout
        The streams of the joint frame vector and where each sits.
    covariance_type
        ``"diag"`` (the paper's choice, Eq. 10) or ``"full"`` (Eq. 8-9).
    stream_weights
        ``{stream name: weight >= 0}``; streams not named get 1. See the module docstring.
    reg_covar
        Variance floor relative to the data variance of each dimension (diag: ``max(var, floor)``; full: the
        constrained ML estimate ``Sigma >= diag(floor)``, eigenvalues of the whitened covariance clipped, so every
        covariance stays positive definite and EM monotone).
    max_iter, tol
        EM stops after ``max_iter`` iterations or when the mean log-likelihood per frame changes by less than ``tol``.
    n_init
        Number of k-means initialisations (different seeds); the fit with the highest log-likelihood is kept.
    random_state
        Seed or ``numpy.random.Generator`` for the k-means initialisation.
    weights_init, means_init, precisions_init
        Initial parameters (as scikit-learn's: precisions are inverse variances ``(M, D)`` for diag, inverse
        covariance matrices ``(M, D, D)`` for full). When all three are given EM starts exactly there; when only some
        are, the rest come from the k-means initialisation.
    kmeans_max_frames
        k-means for the initialisation runs on at most this many frames drawn at random (all frames are then assigned
        to their nearest centre); the data are standardised per dimension for it.
    chunk_size
        Frames per block in the E- and M-steps (memory is ``O(chunk_size * (D + M))`` per thread).
    n_jobs
        Threads of the diagonal EM passes (each on whole blocks, with a single-threaded BLAS); None: the CPUs this
        process may use (at most 16). The result does not depend on it.

    Attributes
    ----------
    weights_ : (M,) array
    means_ : (M, D) array
    covariances_ : (M, D) or (M, D, D) array
    log_likelihood_history_ : list of float
        Mean (stream-weighted) log-likelihood per frame of the parameters after each EM iteration.
    converged_ : bool
    n_iter_ : int
    """

    def __init__(
        self,
        n_components: int = 32,
        *,
        layout: JointLayout,
        covariance_type: str = "diag",
        stream_weights: Mapping[str, float] | None = None,
        reg_covar: float = 1e-3,
        max_iter: int = 100,
        tol: float = 1e-4,
        n_init: int = 1,
        random_state: int | np.random.Generator | None = 0,
        weights_init: np.ndarray | None = None,
        means_init: np.ndarray | None = None,
        precisions_init: np.ndarray | None = None,
        kmeans_max_frames: int = 50_000,
        chunk_size: int = 2048,
        n_jobs: int | None = None,
    ) -> None:
        self.n_components = n_components
        self.layout = layout
        self.covariance_type = covariance_type
        self.stream_weights = dict(stream_weights) if stream_weights is not None else None
        self.reg_covar = reg_covar
        self.max_iter = max_iter
        self.tol = tol
        self.n_init = n_init
        self.random_state = random_state
        self.weights_init = weights_init
        self.means_init = means_init
        self.precisions_init = precisions_init
        self.kmeans_max_frames = kmeans_max_frames
        self.chunk_size = chunk_size
        self.n_jobs = n_jobs
        self._pool: ThreadPoolExecutor | None = None
        self.log_likelihood_history_: list[float] = []
        self.converged_ = False
        self.n_iter_ = 0

    # ----------------------------------------------------------------------------------------------- parameters
    def _check_params(self) -> None:
        if not isinstance(self.n_components, int | np.integer) or self.n_components < 1:
            raise ValueError(f"n_components must be a positive integer, got {self.n_components!r}")
        if self.covariance_type not in COVARIANCE_TYPES:
            raise ValueError(f"covariance_type must be one of {COVARIANCE_TYPES}, got {self.covariance_type!r}")
        if not (self.reg_covar > 0 and np.isfinite(self.reg_covar)):
            raise ValueError(f"reg_covar must be positive, got {self.reg_covar!r}")
        if self.max_iter < 1 or self.n_init < 1 or self.chunk_size < 1:
            raise ValueError("max_iter, n_init and chunk_size must be at least 1")
        if self.tol < 0:
            raise ValueError(f"tol must be >= 0, got {self.tol!r}")
        self.stream_weight_vector(self.stream_weights)

    def stream_weight_vector(self, stream_weights: Mapping[str, float] | None = None) -> np.ndarray:
        """Weights of all streams in layout order: ``stream_weights`` over the model's own, unnamed streams at 1."""
        names = self.layout.names
        merged = {n: 1.0 for n in names}
        for source in (self.stream_weights, stream_weights):
            if source is None:
                continue
            for name, w in source.items():
                if name not in merged:
                    raise ValueError(f"stream weight for unknown stream {name!r}; streams are {names}")
                if not (np.isfinite(w) and w >= 0):
                    raise ValueError(f"stream weight of {name!r} must be finite and >= 0, got {w!r}")
                merged[name] = float(w)
        return np.array([merged[n] for n in names])

    def _dim_weights(self, streams: Sequence[str], stream_weights: Mapping[str, float] | None) -> np.ndarray:
        """Per-column weights of the columns of ``streams`` (layout order)."""
        w = self.stream_weight_vector(stream_weights)
        parts = [np.full(s.dim, w[i]) for i, s in enumerate(self.layout.streams) if s.name in streams]
        return np.concatenate(parts)

    def _check_streams(self, streams: Sequence[str]) -> tuple[str, ...]:
        if isinstance(streams, str):
            streams = (streams,)
        unknown = [s for s in streams if s not in self.layout.names]
        if unknown or len(streams) == 0:
            raise InputShapeError(f"streams must be a non-empty subset of {self.layout.names}, got {tuple(streams)}")
        return tuple(n for n in self.layout.names if n in streams)

    def _check_fitted(self) -> None:
        if not hasattr(self, "means_"):
            raise TrainingError("this JointGMM is not fitted yet; call fit() or from_arrays() first")

    def get_params(self) -> dict[str, Any]:
        """The settings as plain JSON-able values (for the model file's metadata)."""
        rs = self.random_state
        return {
            "n_components": int(self.n_components),
            "covariance_type": self.covariance_type,
            "reg_covar": float(self.reg_covar),
            "max_iter": int(self.max_iter),
            "tol": float(self.tol),
            "n_init": int(self.n_init),
            "random_state": int(rs) if isinstance(rs, int | np.integer) else None,
        }

    # ----------------------------------------------------------------------------------------------------- fit
    def fit(self, X: np.ndarray, callback: Callback | None = None) -> JointGMM:
        """Fit by EM on joint frames ``X`` (N, D) stacked from many utterances.

        Parameters
        ----------
        X
            Joint frames in layout order, dynamic features included.
        callback
            Called as ``callback(iteration, mean_log_likelihood)`` after every EM iteration (for progress).

        Raises
        ------
        InputShapeError
            ``X`` has the wrong shape or holds NaN or inf.
        TrainingError
            No frames, or fewer frames than components.
        """
        self._check_params()
        X = np.asarray(X, dtype=np.float64)
        if X.ndim == 2 and X.shape[0] == 0:
            raise TrainingError("no training frames (empty input)")
        X = _as_frames(X, self.layout.dim, "training frames")
        n, d = X.shape
        M = self.n_components
        if n < M:
            raise TrainingError(f"{n} training frames are fewer than the {M} mixture components; use fewer mixtures")
        center = X.mean(axis=0)
        data_var = X.var(axis=0)
        positive = data_var[data_var > 1e-12 * max(1.0, float(data_var.max()))]
        fallback = float(positive.mean()) if positive.size else 1.0
        scale = np.where(data_var > 1e-12 * max(1.0, float(data_var.max())), data_var, fallback)
        self._floor = self.reg_covar * scale
        self._center = center
        self._wd = self._dim_weights(self.layout.names, None)

        rng = np.random.default_rng(self.random_state)
        fixed_init = self.weights_init is not None and self.means_init is not None and self.precisions_init is not None
        best: tuple[float, dict[str, Any]] | None = None
        for _ in range(1 if fixed_init else self.n_init):
            self._initialize(X, scale, rng)
            self._em(X, callback)
            final = self.log_likelihood_history_[-1]
            if best is None or final > best[0]:
                best = (final, self._state())
        assert best is not None
        self._set_state(best[1])
        return self

    def _state(self) -> dict[str, Any]:
        return {
            "weights_": self.weights_.copy(),
            "means_": self.means_.copy(),
            "covariances_": self.covariances_.copy(),
            "log_likelihood_history_": list(self.log_likelihood_history_),
            "converged_": self.converged_,
            "n_iter_": self.n_iter_,
        }

    def _set_state(self, state: dict[str, Any]) -> None:
        for k, v in state.items():
            setattr(self, k, v)

    def _initialize(self, X: np.ndarray, scale: np.ndarray, rng: np.random.Generator) -> None:
        M, d = self.n_components, self.layout.dim
        need_kmeans = self.weights_init is None or self.means_init is None or self.precisions_init is None
        if need_kmeans:
            from sklearn.cluster import KMeans

            std = np.sqrt(scale)
            n = X.shape[0]
            pick = rng.choice(n, size=self.kmeans_max_frames, replace=False) if n > self.kmeans_max_frames else None
            sample = (X[pick] if pick is not None else X) - self._center
            km = KMeans(n_clusters=M, n_init=1, random_state=int(rng.integers(2**31 - 1)))
            km.fit(sample / std)
            self._m_step_from_labels(X, km.predict((X - self._center) / std))
        if self.weights_init is not None:
            w = np.asarray(self.weights_init, dtype=np.float64)
            if w.shape != (M,) or np.any(w < 0) or not np.isclose(w.sum(), 1.0):
                raise ValueError(f"weights_init must be ({M},), non-negative, summing to 1")
            self.weights_ = w.copy()
        if self.means_init is not None:
            self.means_ = _as_frames(self.means_init, d, "means_init").copy()
            if self.means_.shape[0] != M:
                raise ValueError(f"means_init must be ({M}, {d})")
        if self.precisions_init is not None:
            p = np.asarray(self.precisions_init, dtype=np.float64)
            if self.covariance_type == "diag":
                if p.shape != (M, d) or np.any(p <= 0):
                    raise ValueError(f"precisions_init must be ({M}, {d}) and positive for diag")
                self.covariances_ = 1.0 / p
            else:
                if p.shape != (M, d, d):
                    raise ValueError(f"precisions_init must be ({M}, {d}, {d}) for full")
                self.covariances_ = np.asarray(np.linalg.inv(p), dtype=np.float64)

    def _m_step_from_labels(self, X: np.ndarray, labels: np.ndarray) -> None:
        """Parameters from hard assignments (the k-means start): one-hot responsibilities built a chunk at a time
        (not one (N, M) array)."""
        stats = self._new_stats()
        for start in range(0, X.shape[0], self.chunk_size):
            xc = X[start : start + self.chunk_size] - self._center
            resp = np.zeros((xc.shape[0], self.n_components))
            resp[np.arange(xc.shape[0]), labels[start : start + self.chunk_size]] = 1.0
            self._accumulate(stats, xc, resp)
        self._m_step(stats, X.shape[0])

    def _new_stats(self) -> dict[str, np.ndarray]:
        M, d = self.n_components, self.layout.dim
        stats = {"nk": np.zeros(M), "sx": np.zeros((M, d))}
        if self.covariance_type == "diag":
            stats["sxx"] = np.zeros((M, d))
        else:
            stats["sxx"] = np.zeros((M, d, d))
        return stats

    def _accumulate(self, stats: dict[str, np.ndarray], xc: np.ndarray, resp: np.ndarray) -> None:
        stats["nk"] += resp.sum(axis=0)
        stats["sx"] += resp.T @ xc
        if self.covariance_type == "diag":
            stats["sxx"] += resp.T @ (xc * xc)
        else:
            for m in range(self.n_components):
                stats["sxx"][m] += (xc * resp[:, m : m + 1]).T @ xc

    def _m_step(self, stats: dict[str, np.ndarray], n: int) -> None:
        nk = stats["nk"] + _EPS
        mean_c = stats["sx"] / nk[:, None]
        if self.covariance_type == "diag":
            var = stats["sxx"] / nk[:, None] - mean_c**2
            self.covariances_ = np.maximum(var, self._floor)
        else:
            cov = stats["sxx"] / nk[:, None, None] - mean_c[:, :, None] * mean_c[:, None, :]
            self.covariances_ = _floor_covariances(cov, self._floor)
        self.means_ = mean_c + self._center
        self.weights_ = nk / nk.sum()

    def _em(self, X: np.ndarray, callback: Callback | None) -> None:
        n_jobs = self._n_threads(X.shape[0])
        if n_jobs <= 1 or self.covariance_type != "diag":
            self._pool = None
            self._em_loop(X, callback)
            return
        from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]

        # Our threads each take whole chunks with a single-threaded BLAS: no BLAS synchronisation per small product,
        # and the exp/log-sum-exp work runs in parallel too (numpy releases the GIL there).
        with ThreadPoolExecutor(max_workers=n_jobs) as pool, threadpool_limits(limits=1, user_api="blas"):
            self._pool = pool
            try:
                self._em_loop(X, callback)
            finally:
                self._pool = None

    def _n_threads(self, n_frames: int) -> int:
        n_chunks = -(-n_frames // self.chunk_size)
        if self.n_jobs is not None:
            return max(1, min(int(self.n_jobs), n_chunks))
        try:
            cpus = len(os.sched_getaffinity(0))
        except AttributeError:  # pragma: no cover - not Linux
            cpus = os.cpu_count() or 1
        return max(1, min(cpus, n_chunks, 16))

    def _em_loop(self, X: np.ndarray, callback: Callback | None) -> None:
        self.log_likelihood_history_ = []
        self.converged_ = False
        ll, stats = self._pass(X, need_stats=True)
        for it in range(1, self.max_iter + 1):
            self._m_step(stats, X.shape[0])
            # The pass that scores the new parameters also gathers the statistics of the next M-step.
            last = it == self.max_iter
            prev = ll
            ll, stats = self._pass(X, need_stats=not last)
            self.log_likelihood_history_.append(ll)
            self.n_iter_ = it
            if callback is not None:
                callback(it, ll)
            if abs(ll - prev) < self.tol:
                self.converged_ = True
                break

    def _pass(self, X: np.ndarray, *, need_stats: bool) -> tuple[float, dict[str, np.ndarray]]:
        """One read of the data: the mean log-likelihood of the current parameters and, if asked, M-step sums."""
        stats = self._new_stats()
        total = 0.0
        d = self.layout.dim
        if self.covariance_type == "diag":
            from avlips.model.kernels import sparse_moments  # numba: imported by training, not by conversion

            A, const = self._diag_coefficients(self.means_ - self._center, self.covariances_, self._wd)
            local = threading.local()

            def chunk(start: int) -> tuple[float, np.ndarray, np.ndarray]:
                # One block: [x**2 | x] in a per-thread buffer, its log-densities (one GEMM), posteriors, and the
                # M-step sums resp.T @ [x**2 | x] (a second GEMM) while the block is still in cache.
                xb = X[start : start + self.chunk_size]
                z = getattr(local, "z", None)
                if z is None:
                    z = local.z = np.empty((min(self.chunk_size, X.shape[0]), 2 * d))
                zb = z[: xb.shape[0]]
                np.subtract(xb, self._center, out=zb[:, d:])
                np.multiply(zb[:, d:], zb[:, d:], out=zb[:, :d])
                L = zb @ A.T
                L += const
                resp, lse = _logsumexp_rows(L)
                if not need_stats:
                    return float(lse.sum()), np.zeros(0), np.zeros(0)
                if np.count_nonzero(resp > RESP_SKIP) <= _SPARSE_FRACTION * resp.size:
                    # Peaked posteriors (the usual case after a few iterations): only the entries that matter.
                    nk = np.zeros(resp.shape[1])
                    sums = np.zeros((resp.shape[1], zb.shape[1]))
                    sparse_moments(resp, zb, RESP_SKIP, nk, sums)
                    return float(lse.sum()), nk, sums
                return float(lse.sum()), resp.sum(axis=0), resp.T @ zb

            starts = range(0, X.shape[0], self.chunk_size)
            pool = self._pool
            # Results are summed in chunk order, so the threads never change the numbers.
            for ll, nk, s in pool.map(chunk, starts) if pool is not None else map(chunk, starts):
                total += ll
                if need_stats:
                    stats["nk"] += nk
                    stats["sxx"] += s[:, :d]
                    stats["sx"] += s[:, d:]
        else:
            factors = self._full_factors(self.covariances_, self._blocks(self.layout.names, None))
            for start in range(0, X.shape[0], self.chunk_size):
                xc = X[start : start + self.chunk_size] - self._center
                L = self._full_log_prob(xc, self.means_ - self._center, factors)
                resp, lse = _logsumexp_rows(L)
                total += float(lse.sum())
                if need_stats:
                    self._accumulate(stats, xc, resp)
        return total / X.shape[0], stats

    # ------------------------------------------------------------------------------------- log-probabilities
    def _diag_coefficients(self, means: np.ndarray, var: np.ndarray, wd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``A`` (M, 2d) and ``c`` (M,) with ``log w_m + sum_d wd log N(x_d) = [x**2 | x] @ A[m] + c[m]``."""
        P = wd / var
        A = np.concatenate([-0.5 * P, means * P], axis=1)
        const = (
            np.log(self.weights_) - 0.5 * (wd * (_LOG_2PI + np.log(var))).sum(axis=1) - 0.5 * (means**2 * P).sum(axis=1)
        )
        return A, const

    def diag_log_prob_coefficients(
        self, streams: Sequence[str] = ("mfcc",), stream_weights: Mapping[str, float] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The diagonal model's :meth:`weighted_log_prob` as a quadratic form, for callers that score few frames often.

        Returns ``A_sq`` (d, M), ``A_lin`` (d, M) and ``c`` (M,) with
        ``log w_m + sum_s w_s log N_s(x_s) = (x * x) @ A_sq + x @ A_lin + c`` for frames ``x`` (T, d) of ``streams``
        (layout order): Eq. 4's objective without the per-call checks and centring (the streaming converter's
        per-frame MAP mixtures). Raises :class:`~avlips.errors.ModelFormatError` for a full-covariance model.
        """
        self._check_fitted()
        if self.covariance_type != "diag":
            raise ModelFormatError(
                f"quadratic-form coefficients need a diagonal-covariance model, not {self.covariance_type!r}"
            )
        streams = self._check_streams(streams)
        cols = self.layout.indices(streams)
        A, const = self._diag_coefficients(
            self.means_[:, cols], self.covariances_[:, cols], self._dim_weights(streams, stream_weights)
        )
        d = len(cols)
        return np.ascontiguousarray(A[:, :d].T), np.ascontiguousarray(A[:, d:].T), const

    def _blocks(
        self, streams: Sequence[str], stream_weights: Mapping[str, float] | None
    ) -> list[tuple[np.ndarray, float]]:
        """Column groups (in the sub-array of ``streams``) and their weights for the full-covariance density."""
        w = self.stream_weight_vector(stream_weights)
        sel = [(i, s) for i, s in enumerate(self.layout.streams) if s.name in streams]
        ws = [w[i] for i, _ in sel]
        if all(x == ws[0] for x in ws):
            # Equal weights: the true joint (marginal) density of the streams, cross-stream covariance included.
            return [(np.arange(sum(s.dim for _, s in sel)), ws[0])]
        blocks = []
        start = 0
        for (_, spec), wi in zip(sel, ws, strict=True):
            blocks.append((np.arange(start, start + spec.dim), float(wi)))
            start += spec.dim
        return blocks

    def _full_factors(self, covs: np.ndarray, blocks: list[tuple[np.ndarray, float]]) -> _Factors:
        """Whitening matrices ``inv(L).T`` and log-determinants of each block of each component's covariance."""
        factors = []
        for cols, wb in blocks:
            if wb == 0.0:
                continue
            chols = []
            for m in range(self.n_components):
                try:
                    chol = np.linalg.cholesky(covs[m][np.ix_(cols, cols)])
                except np.linalg.LinAlgError as exc:
                    raise TrainingError(f"covariance of component {m} is not positive definite") from exc
                # y = (x - mu) @ inv(L).T has |y|^2 = Mahalanobis distance: one GEMM per block of frames. The
                # triangular inverse by LAPACK directly (scipy's solve_triangular costs ms per call under load).
                inv_l, info = lapack.dtrtri(chol, lower=1)
                if info != 0:
                    raise TrainingError(f"covariance of component {m} is singular")
                whiten = np.tril(inv_l).T
                chols.append((whiten, 2.0 * float(np.log(np.diag(chol)).sum())))
            factors.append((cols, wb, chols))
        return factors

    def _full_log_prob(self, x: np.ndarray, means: np.ndarray, factors: _Factors) -> np.ndarray:
        """``log w_m + sum_b w_b log N(x_b; mu_mb, Sigma_mbb)`` for each frame and component, (n, M)."""
        out = np.tile(np.log(self.weights_), (x.shape[0], 1))
        for cols, wb, chols in factors:
            xb = x[:, cols]
            for m, (whiten, logdet) in enumerate(chols):
                y = (xb - means[m, cols]) @ whiten
                out[:, m] += wb * (-0.5 * np.einsum("ij,ij->i", y, y) - 0.5 * (len(cols) * _LOG_2PI + logdet))
        return out

    def weighted_log_prob(
        self, X_sub: np.ndarray, streams: Sequence[str] = ("mfcc",), stream_weights: Mapping[str, float] | None = None
    ) -> np.ndarray:
        """``log w_m + sum_s w_s log N_s(x_s)`` for each frame and component, from the given streams only.

        Parameters
        ----------
        X_sub
            (T, d) frames holding exactly the columns of ``streams``, in layout order.
        streams
            The input streams observed (any non-empty subset of the layout's streams).
        stream_weights
            Overrides the model's stream weights for this call (streams not named keep the model's).

        Returns
        -------
        (T, M) array
        """
        self._check_fitted()
        streams = self._check_streams(streams)
        cols = self.layout.indices(streams)
        X_sub = _as_frames(X_sub, len(cols), f"frames of streams {streams}")
        means = self.means_[:, cols]
        if self.covariance_type == "diag":
            center = X_sub.mean(axis=0) if X_sub.shape[0] else np.zeros(len(cols))
            A, const = self._diag_coefficients(
                means - center, self.covariances_[:, cols], self._dim_weights(streams, stream_weights)
            )
            out = np.empty((X_sub.shape[0], self.n_components))
            for start in range(0, X_sub.shape[0], self.chunk_size):  # blocks bound the memory of [x**2 | x]
                xc = X_sub[start : start + self.chunk_size] - center
                np.matmul(np.concatenate([xc * xc, xc], axis=1), A.T, out=out[start : start + self.chunk_size])
            out += const
            return out
        covs = self.covariances_[np.ix_(np.arange(self.n_components), cols, cols)]
        return self._full_log_prob(X_sub, means, self._full_factors(covs, self._blocks(streams, stream_weights)))

    def predict_proba(
        self, X_sub: np.ndarray, streams: Sequence[str] = ("mfcc",), stream_weights: Mapping[str, float] | None = None
    ) -> np.ndarray:
        """Posteriors ``P(m | X_t)`` (T, M) from any subset of streams, by marginalising the joint GMM.

        ``X_sub`` holds exactly the columns of ``streams`` in layout order; see :meth:`weighted_log_prob`.
        """
        L = self.weighted_log_prob(X_sub, streams, stream_weights)
        if L.shape[0] == 0:
            return L
        resp, _ = _logsumexp_rows(L)
        return resp

    def predict(
        self, X_sub: np.ndarray, streams: Sequence[str] = ("mfcc",), stream_weights: Mapping[str, float] | None = None
    ) -> np.ndarray:
        """The MAP component of each frame, ``argmax_m P(m | X_t)`` (Eq. 4), (T,) int."""
        return np.argmax(self.weighted_log_prob(X_sub, streams, stream_weights), axis=1)

    def score_samples(self, X: np.ndarray) -> np.ndarray:
        """Stream-weighted log-likelihood of each joint frame (N,) (the EM objective; the log density at weights 1)."""
        self._check_fitted()
        L = self.weighted_log_prob(X, self.layout.names)
        if L.shape[0] == 0:
            return np.zeros(0)
        _, lse = _logsumexp_rows(L)
        return lse

    def score(self, X: np.ndarray) -> float:
        """Mean of :meth:`score_samples` over the frames."""
        s = self.score_samples(X)
        if s.size == 0:
            raise InputShapeError("cannot score an empty set of frames")
        return float(s.mean())

    # ------------------------------------------------------------------------------------------- conditional
    def conditional(
        self, X_sub: np.ndarray, streams: Sequence[str] = ("mfcc",), target: str = "lips"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame, per-component conditional of the target stream given the observed streams.

        Full covariance, Eq. 8-9::

            E_tm = mu_Y + Sigma_YX Sigma_XX^-1 (X_t - mu_X),    D_m = Sigma_YY - Sigma_YX Sigma_XX^-1 Sigma_XY

        Diagonal covariance, Eq. 10: ``E_tm = mu_Y`` and ``D_m = Sigma_YY``.

        Parameters
        ----------
        X_sub
            (T, d) frames of ``streams`` in layout order.
        streams
            Observed streams (must not include ``target``).
        target
            The stream to predict.

        Returns
        -------
        E : (T, M, Dy) array
            Conditional means.
        D : (M, Dy) array (diag) or (M, Dy, Dy) array (full)
            Conditional covariances; they do not depend on ``t``.
        """
        self._check_fitted()
        streams = self._check_streams(streams)
        if target not in self.layout.names:
            raise InputShapeError(f"no target stream {target!r}; streams are {self.layout.names}")
        if target in streams:
            raise InputShapeError(f"the target stream {target!r} cannot also be an observed stream")
        cols = self.layout.indices(streams)
        ycols = self.layout.indices((target,))
        X_sub = _as_frames(X_sub, len(cols), f"frames of streams {streams}")
        T, M = X_sub.shape[0], self.n_components
        mu_y = self.means_[:, ycols]
        if self.covariance_type == "diag":
            return np.broadcast_to(mu_y, (T, M, len(ycols))).copy(), self.covariances_[:, ycols].copy()
        E = np.empty((T, M, len(ycols)))
        D = np.empty((M, len(ycols), len(ycols)))
        for m in range(M):
            c = self.covariances_[m]
            sxx = c[np.ix_(cols, cols)]
            sxy = c[np.ix_(cols, ycols)]
            gain = np.linalg.solve(sxx, sxy)  # Sigma_XX^-1 Sigma_XY, (dx, dy)
            E[:, m, :] = mu_y[m] + (X_sub - self.means_[m, cols]) @ gain
            dm = c[np.ix_(ycols, ycols)] - sxy.T @ gain
            D[m] = 0.5 * (dm + dm.T)
        return E, D

    # ---------------------------------------------------------------------------------------------- arrays
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The fitted parameters as plain arrays: ``weights``, ``means``, ``covariances``, ``stream_weights``
        (in layout order) and ``log_likelihood_history``."""
        self._check_fitted()
        return {
            "weights": self.weights_.copy(),
            "means": self.means_.copy(),
            "covariances": self.covariances_.copy(),
            "stream_weights": self.stream_weight_vector(),
            "log_likelihood_history": np.asarray(self.log_likelihood_history_, dtype=np.float64),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], *, layout: JointLayout, **params: Any) -> JointGMM:
        """Rebuild a fitted model from :meth:`to_arrays` output; ``params`` are constructor settings.

        Raises
        ------
        ModelFormatError
            An array is missing or has the wrong shape or dtype, holds non-finite values, non-positive variances or
            weights that do not sum to 1.
        """
        for key in ("weights", "means", "covariances", "stream_weights"):
            if key not in arrays:
                raise ModelFormatError(f"GMM array {key!r} is missing")
        w = np.asarray(arrays["weights"])
        means = np.asarray(arrays["means"])
        covs = np.asarray(arrays["covariances"])
        sw = np.asarray(arrays["stream_weights"])
        for key, a in (("weights", w), ("means", means), ("covariances", covs), ("stream_weights", sw)):
            if a.dtype != np.float64:
                raise ModelFormatError(f"GMM array {key!r} has dtype {a.dtype}, expected float64")
            if not np.all(np.isfinite(a)):
                raise ModelFormatError(f"GMM array {key!r} holds NaN or infinite values")
        d = layout.dim
        if w.ndim != 1 or w.size == 0:
            raise ModelFormatError(f"GMM weights must be (M,), got {w.shape}")
        M = w.size
        if np.any(w <= 0) or abs(w.sum() - 1.0) > 1e-6:
            raise ModelFormatError("GMM weights must be positive and sum to 1")
        if means.shape != (M, d):
            raise ModelFormatError(f"GMM means must be ({M}, {d}) for this layout, got {means.shape}")
        # the joint space holds z-scored inputs and lips coefficients (at most 255 * sqrt(values), 27 400 for the
        # 80 x 48 crops): nothing trained on them lies beyond these, while a damaged file's arrays may
        if float(np.max(np.abs(means))) > MAX_GMM_MEAN or float(np.max(np.abs(covs))) > MAX_GMM_MEAN**2:
            raise ModelFormatError(
                f"GMM means or covariances beyond any trained on features (|mean| at most {MAX_GMM_MEAN:g}, "
                f"variances at most {MAX_GMM_MEAN**2:g})"
            )
        if covs.shape == (M, d):
            ctype = "diag"
            if np.any(covs <= 0):
                raise ModelFormatError("GMM variances must be positive")
        elif covs.shape == (M, d, d):
            ctype = "full"
            if not np.allclose(covs, np.swapaxes(covs, 1, 2)):
                raise ModelFormatError("GMM covariance matrices must be symmetric")
            try:
                np.linalg.cholesky(covs)
            except np.linalg.LinAlgError as exc:
                raise ModelFormatError("GMM covariance matrices must be positive definite") from exc
        else:
            raise ModelFormatError(f"GMM covariances must be ({M}, {d}) or ({M}, {d}, {d}), got {covs.shape}")
        if sw.shape != (len(layout.streams),) or np.any(sw < 0):
            raise ModelFormatError(f"GMM stream weights must be ({len(layout.streams)},) and >= 0, got {sw.shape}")
        params = dict(params)
        params.pop("n_components", None)
        params.pop("stream_weights", None)
        if params.get("covariance_type", ctype) != ctype:
            raise ModelFormatError(
                f"covariances have the shape of {ctype!r}, settings say {params['covariance_type']!r}"
            )
        params["covariance_type"] = ctype
        model = cls(M, layout=layout, stream_weights=dict(zip(layout.names, map(float, sw), strict=True)), **params)
        model.weights_ = w.copy()
        model.means_ = means.copy()
        model.covariances_ = covs.copy()
        hist = arrays.get("log_likelihood_history")
        model.log_likelihood_history_ = [float(v) for v in np.asarray(hist).ravel()] if hist is not None else []
        model.n_iter_ = len(model.log_likelihood_history_)
        return model
