"""Eigenlips: PCA of the aligned colour mouth crops, the paper's visual feature (its first 20 components).

A crop ``(h, w, 3)`` uint8 is flattened (row-major, channels last) to ``h * w * 3`` values in [0, 255]; the basis is
fitted by scikit-learn's randomized PCA (deterministic for a given ``random_state``) and stored as plain arrays, so
projection, reconstruction and saving need nothing but numpy:

- ``transform``: ``coefs = (crop - mean_) @ components_.T``;
- ``inverse_transform``: ``crop = clip(coefs @ components_ + mean_, 0, 255)``.

Components are orthonormal rows, so the coefficients are in grey levels and ``explained_variance_`` is their
variance over the training crops.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from avlips.errors import InputShapeError, ModelFormatError, TrainingError


class Eigenlips:
    """PCA basis of aligned colour mouth crops.

    Parameters
    ----------
    n_components
        Components kept (the paper's 20).
    random_state
        Seed of the randomized SVD (and of the subsample, if any).
    max_samples
        Fit on at most this many crops, drawn at random without replacement (the memory of the fit is about
        ``8 * n * h * w * 3`` bytes); all of them when None.

    Attributes
    ----------
    mean_ : (h*w*3,) float64
        Mean crop.
    components_ : (K, h*w*3) float64
        Orthonormal principal directions, by decreasing variance.
    explained_variance_ : (K,) float64
        Variance of each coefficient over the training crops.
    explained_variance_ratio_ : (K,) float64
        Share of the total pixel variance each component explains.
    crop_shape_ : (h, w, 3)
        Shape of the crops the basis was fitted on.
    """

    def __init__(self, n_components: int = 20, *, random_state: int | None = 0, max_samples: int | None = None) -> None:
        if n_components < 1:
            raise InputShapeError(f"n_components must be >= 1, got {n_components}")
        if max_samples is not None and max_samples < n_components + 1:
            # fewer crops than that leave PCA nothing to fit (sklearn would fail deep inside fit)
            raise InputShapeError(
                f"max_samples must be at least n_components + 1 = {n_components + 1}, got {max_samples}"
            )
        self.n_components = int(n_components)
        self.random_state = random_state
        self.max_samples = max_samples
        self.mean_: np.ndarray | None = None
        self.components_: np.ndarray | None = None
        self.explained_variance_: np.ndarray | None = None
        self.explained_variance_ratio_: np.ndarray | None = None
        self.crop_shape_: tuple[int, int, int] | None = None

    # -- fitting -------------------------------------------------------------------------------------------------

    def fit(self, crops: np.ndarray) -> Eigenlips:
        """Fit the basis on crops ``(N, h, w, 3)`` uint8 (or float in [0, 255]).

        Raises
        ------
        TrainingError
            Fewer crops than ``n_components + 1``, or more components than pixels.
        """
        from sklearn.decomposition import PCA

        x = self._flatten(crops, fitting=True, dtype=np.float32)
        n, d = x.shape
        if n < self.n_components + 1 or self.n_components > d:
            raise TrainingError(
                f"eigenlips: {self.n_components} components need at least {self.n_components + 1} mouth crops "
                f"and no more components than the {d} values of a crop; got {n} crops"
            )
        rng = np.random.default_rng(self.random_state)
        if self.max_samples is not None and n > self.max_samples:
            x = x[np.sort(rng.choice(n, size=self.max_samples, replace=False))]
        seed = None if self.random_state is None else int(self.random_state)
        # float32 halves the memory of a corpus of crops; the basis is kept in float64. x is this fit's own copy of
        # the crops, so PCA may centre it in place (copy=False: the same arithmetic without a second copy)
        pca = PCA(n_components=self.n_components, svd_solver="randomized", random_state=seed, copy=False)
        pca.fit(x)
        self.mean_ = np.asarray(pca.mean_, dtype=np.float64)
        comps = np.asarray(pca.components_, dtype=np.float64)
        # re-orthonormalise in float64 (float32 SVD leaves ~1e-7 errors) and keep sklearn's deterministic signs
        q, r = np.linalg.qr(comps.T)
        # C order, as from_arrays gives it: a fitted basis and the model file's one project with the same products
        self.components_ = np.ascontiguousarray((q * np.sign(np.diag(r))).T)
        self.explained_variance_ = np.asarray(pca.explained_variance_, dtype=np.float64)
        self.explained_variance_ratio_ = np.asarray(pca.explained_variance_ratio_, dtype=np.float64)
        return self

    # -- projection ----------------------------------------------------------------------------------------------

    def transform(self, crops: np.ndarray) -> np.ndarray:
        """Eigenlips coefficients ``(T, K)`` of crops ``(T, h, w, 3)``."""
        mean, comps = self._basis()
        rows = self._rows(crops)
        if np.issubdtype(rows.dtype, np.integer):
            # pixels (always finite) converted to float64 inside the subtraction: the same numbers as
            # ``rows.astype(float64) - mean`` without a float64 copy of the crops (8 bytes per pixel)
            centred = np.subtract(rows, mean)
        else:
            centred = self._flatten(crops) - mean
        coefs: np.ndarray = centred @ comps.T
        return coefs

    def inverse_transform(self, coefs: np.ndarray) -> np.ndarray:
        """Crops ``(T, h, w, 3)`` float64 in [0, 255] from coefficients ``(T, K)``."""
        mean, comps = self._basis()
        c = np.asarray(coefs, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != comps.shape[0]:
            raise InputShapeError(f"eigenlips coefficients must be (T, {comps.shape[0]}), got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise InputShapeError("eigenlips coefficients hold NaN or inf")
        assert self.crop_shape_ is not None
        images: np.ndarray = np.clip(c @ comps + mean, 0.0, 255.0).reshape((len(c), *self.crop_shape_))
        return images

    # -- arrays (for the model file) -----------------------------------------------------------------------------

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The fitted basis as plain arrays (for :func:`avlips.fileio.save_npz`)."""
        mean, comps = self._basis()
        assert self.crop_shape_ is not None and self.explained_variance_ is not None
        assert self.explained_variance_ratio_ is not None
        return {
            "mean": mean.copy(),
            "components": comps.copy(),
            "explained_variance": self.explained_variance_.copy(),
            "explained_variance_ratio": self.explained_variance_ratio_.copy(),
            "crop_shape": np.array(self.crop_shape_, dtype=np.int64),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], *, source: str = "eigenlips") -> Eigenlips:
        """Rebuild a fitted basis from :meth:`to_arrays` output, checking every shape and value.

        Raises
        ------
        ModelFormatError
            A missing array, inconsistent shapes, non-finite values, or components that are not orthonormal.
        """
        needed = ("mean", "components", "explained_variance", "explained_variance_ratio", "crop_shape")
        missing = [k for k in needed if k not in arrays]
        if missing:
            raise ModelFormatError(f"{source}: eigenlips arrays {missing} are missing")
        try:
            shape = tuple(int(v) for v in np.asarray(arrays["crop_shape"]).ravel())
            mean = np.asarray(arrays["mean"], dtype=np.float64)
            comps = np.asarray(arrays["components"], dtype=np.float64)
            var = np.asarray(arrays["explained_variance"], dtype=np.float64)
            ratio = np.asarray(arrays["explained_variance_ratio"], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ModelFormatError(f"{source}: eigenlips arrays are not numeric: {exc}") from exc
        if len(shape) != 3 or shape[2] != 3 or min(shape) < 1:
            raise ModelFormatError(f"{source}: eigenlips crop_shape must be (h, w, 3), got {shape}")
        d = shape[0] * shape[1] * shape[2]
        if mean.shape != (d,) or comps.ndim != 2 or comps.shape[1] != d or comps.shape[0] < 1:
            raise ModelFormatError(
                f"{source}: eigenlips mean {mean.shape} and components {comps.shape} do not fit crops of {shape}"
            )
        k = comps.shape[0]
        if var.shape != (k,) or ratio.shape != (k,):
            raise ModelFormatError(
                f"{source}: eigenlips variances must have {k} entries, got {var.shape} and {ratio.shape}"
            )
        for name, a in (("mean", mean), ("components", comps), ("explained_variance", var), ("ratio", ratio)):
            if not np.all(np.isfinite(a)):
                raise ModelFormatError(f"{source}: eigenlips {name} holds NaN or inf")
        if not np.allclose(comps @ comps.T, np.eye(k), atol=1e-6):
            raise ModelFormatError(f"{source}: eigenlips components are not orthonormal")
        if np.any(mean < 0.0) or np.any(mean > 255.0):
            raise ModelFormatError(f"{source}: the eigenlips mean must be grey levels in [0, 255] (a mean crop's)")
        obj = cls(n_components=k)
        obj.mean_, obj.components_ = mean, comps
        obj.explained_variance_, obj.explained_variance_ratio_ = var, ratio
        obj.crop_shape_ = (shape[0], shape[1], shape[2])
        return obj

    # -- helpers -------------------------------------------------------------------------------------------------

    def _basis(self) -> tuple[np.ndarray, np.ndarray]:
        if self.mean_ is None or self.components_ is None:
            raise TrainingError("eigenlips basis is not fitted; call fit() or load it first")
        return self.mean_, self.components_

    def _rows(self, crops: np.ndarray, *, fitting: bool = False) -> np.ndarray:
        """The crops ``(N, h, w, 3)`` as ``(N, h*w*3)`` rows of their own dtype, their shape checked (or set)."""
        x = np.asarray(crops)
        if x.ndim != 4 or x.shape[3] != 3:
            raise InputShapeError(f"mouth crops must be (N, h, w, 3), got {x.shape}")
        shape = (int(x.shape[1]), int(x.shape[2]), 3)
        if fitting:
            self.crop_shape_ = shape
        elif shape != self.crop_shape_:
            raise InputShapeError(f"mouth crops are {shape[:2]} but the eigenlips basis is for {self.crop_shape_}")
        return x.reshape(len(x), -1)

    def _flatten(
        self, crops: np.ndarray, *, fitting: bool = False, dtype: type[np.floating] = np.float64
    ) -> np.ndarray:
        """The crops as rows converted to ``dtype`` (always a new array), checked finite unless they are integers."""
        rows = self._rows(crops, fitting=fitting)
        flat = rows.astype(dtype)
        if not np.issubdtype(rows.dtype, np.integer) and not np.all(np.isfinite(flat)):
            raise InputShapeError("mouth crops hold NaN or inf")
        return flat
