"""The lip-shape target of a model: the mouth's 3-D geometry, converted beside the eigenlips.

What a 3-D rig applies (:mod:`avlips.blendshapes` measures ARKit weights on it) is the lip shape of
:mod:`avlips.features.lip_shape`, compressed by its PCA (:class:`~avlips.features.lip_shape.LipShapeBasis`). A model
converts it with the same machinery as the eigenlips, and from the same evidence:

GMM converter
    The joint GMM extended by the shape stream: with the ML model's components fixed, each component's shape mean
    and diagonal variance (statics and their dynamic features, the lips' windows) are the responsibility-weighted
    moments of the training frames, the responsibilities being the final E-step's over the joint frames
    ``[mfcc | au | lips]`` (the M-step of the shape stream; the other streams' parameters are untouched, so the
    eigenlips conversion is exactly what it was). Conversion takes the mode's posteriors from the
    :class:`~avlips.model.convert.Converter` (the same MAP mixture sequence as the lips, or the soft posteriors) and
    runs MLPG on the shape's means and variances (Eq. 4-5 with Eq. 10). MCTE refines the lips only.
Neural converter
    A linear output head on the last hidden layer of each mode's network, fitted by ridge regression on the training
    frames after the network (so the lips' network is unchanged), predicting the shape's statics and dynamic features;
    held-out residuals give MLPG's variances (:mod:`avlips.model.neural`).

The arrays are stored in the model file under ``shape.`` (:meth:`ShapeTarget.to_arrays`) and validated on load.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from avlips.blendshapes import BlendshapeCalibration
from avlips.errors import InputShapeError, ModelFormatError, TrainingError
from avlips.features.lip_shape import LipShapeBasis
from avlips.model.experts import LinearExperts
from avlips.model.mlpg import mlpg
from avlips.streams import Window, apply_windows, check_windows

SHAPE_STREAM = "shape"

#: Variance floor relative to the data's variance in each dimension (as the GMM's ``reg_covar``).
_REG = 1e-3


def side_by_side(a: np.ndarray, b: np.ndarray, n_windows: int) -> np.ndarray:
    """Two window-major tables ``(n, Da * W)`` and ``(n, Db * W)`` as one ``(n, (Da + Db) * W)``, window-major: the
    lips and the shape solved in one MLPG call (the same windows, the dimensions apart)."""
    n = a.shape[0]
    return np.concatenate([a.reshape(n, n_windows, -1), b.reshape(n, n_windows, -1)], axis=2).reshape(n, -1)


#: Largest pause level a model file may hold: c0 of +-100 dB mean mel levels on the most mel bands settings allow.
MAX_PAUSE_LEVEL = 1e4


@dataclass
class ShapeTarget:
    """The lip-shape basis and the GMM components' shape statistics.

    Attributes
    ----------
    basis
        The PCA of the lip-shape displacements and the speaker's neutral shape.
    windows
        The shape stream's windows (the lips' own).
    means, variances : (M, k * n_windows)
        Per GMM component: the shape's ``[static | delta | ...]`` mean and diagonal variance.
    calibration
        The speaker's ARKit calibration (:class:`avlips.blendshapes.BlendshapeCalibration`), fitted on the training
        frames' shapes as the basis reconstructs them (what conversion predicts), on the speaker's neutral.
    experts
        ``{mode: LinearExperts}`` (:mod:`avlips.model.experts`): each mixture's shape mean moved by a regression on
        the mode's inputs, fitted with the lips' experts on the same MAP sequence (empty without them: the mixture
        means alone, as in models from before them).
    pause_level
        The speaker's pause level (:mod:`avlips.pauses`: the MFCC ``c0`` below which a frame is quiet), fitted on the
        training audio: a recording that shows no two levels of its own is split there, and Rhubarb's idle shape X
        is given to the pauses found. None in models from before it, or where the training audio showed no pauses:
        X is then read off the lip geometry (:mod:`avlips.visemes`).
    speech_level
        The median ``c0`` of the training audio's frames above the pause level (:func:`avlips.pauses.speech_level`):
        the loudness the converters learnt; ``animate`` notes a recording far from it. None in models from before it.
    """

    basis: LipShapeBasis
    windows: tuple[Window, ...]
    means: np.ndarray
    variances: np.ndarray
    calibration: BlendshapeCalibration | None = None
    pause_level: float | None = None
    experts: dict[str, LinearExperts] = field(default_factory=dict)
    speech_level: float | None = None

    @property
    def n_components(self) -> int:
        """Static dimension ``k`` of the shape stream (the PCA's components)."""
        return int(self.basis.n_components)

    @classmethod
    def fit(
        cls,
        basis: LipShapeBasis,
        windows: Sequence[Window],
        shape_statics: Sequence[np.ndarray],
        frames: Sequence[np.ndarray],
        responsibilities: Sequence[np.ndarray],
    ) -> ShapeTarget:
        """The shape stream's M-step with fixed responsibilities.

        Parameters
        ----------
        basis, windows
            The fitted basis and the windows (the lips').
        shape_statics
            Per utterance ``(T, k)``: the PCA coefficients of its shapes on the MFCC clock.
        frames
            Per utterance ``(T,)`` bool: the frames EM was trained on.
        responsibilities
            Per utterance ``(n, M)``: the E-step posteriors of those frames (``n`` = their count).
        """
        windows = check_windows(windows, what="shape windows")
        stats = None
        count = None
        total, total_sq, n_all = 0.0, 0.0, 0
        for y, keep, resp in zip(shape_statics, frames, responsibilities, strict=True):
            dyn = apply_windows(np.asarray(y, dtype=np.float64), windows)[np.asarray(keep, dtype=bool)]
            if len(dyn) != len(resp):
                raise TrainingError(f"shape target: {len(dyn)} frames but {len(resp)} posteriors")
            if stats is None:
                stats = [np.zeros((resp.shape[1], dyn.shape[1])), np.zeros((resp.shape[1], dyn.shape[1]))]
                count = np.zeros(resp.shape[1])
            assert count is not None
            stats[0] += resp.T @ dyn
            stats[1] += resp.T @ (dyn * dyn)
            count += resp.sum(axis=0)
            total = total + dyn.sum(axis=0)
            total_sq = total_sq + (dyn * dyn).sum(axis=0)
            n_all += len(dyn)
        if stats is None or count is None or n_all == 0:
            raise TrainingError("shape target: no training frames")
        safe = np.maximum(count, 1e-10)[:, None]
        means = stats[0] / safe
        var = stats[1] / safe - means**2
        data_var = np.maximum(np.asarray(total_sq) / n_all - (np.asarray(total) / n_all) ** 2, 0.0)
        floor = _REG * np.where(data_var > 0, data_var, max(float(data_var.mean()), 1e-12))
        # a component with (almost) no frames gets the data's moments: it is never the MAP of a training frame
        empty = count < 1e-6
        means[empty] = np.asarray(total) / n_all
        var[empty] = data_var
        return cls(basis, windows, means, np.maximum(var, floor))

    def generate(self, posteriors: np.ndarray, sequence: str = "map") -> np.ndarray:
        """The shape's PCA trajectory ``(T, k)`` from the mode's posteriors ``(T, M)``.

        ``"map"``: MLPG on the MAP component's means and variances (Eq. 4-5); ``"soft"``: on the
        posterior-weighted precision and mean, as the lips' soft generation.
        """
        post = np.asarray(posteriors, dtype=np.float64)
        if post.ndim != 2 or post.shape[1] != len(self.means):
            raise InputShapeError(f"posteriors must be (T, {len(self.means)}), got {post.shape}")
        if sequence == "map":
            m = np.argmax(post, axis=1)
            return mlpg(self.means[m], self.variances[m], self.windows)
        if sequence != "soft":
            raise InputShapeError(f"unknown sequence {sequence!r}; use 'map' or 'soft'")
        prec = post @ (1.0 / self.variances)
        return mlpg((post @ (self.means / self.variances)) / prec, 1.0 / prec, self.windows)

    def shapes(self, coefs: np.ndarray) -> np.ndarray:
        """Lip shapes ``(T, K, 3)`` on the speaker's neutral from PCA coefficients ``(T, k)``."""
        return self.basis.shapes(coefs)

    # ----------------------------------------------------------------------------------------- model file
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for the model file (keys without the ``shape.`` prefix the model adds)."""
        out = {f"basis.{k}": v for k, v in self.basis.to_arrays().items()}
        out["means"] = np.asarray(self.means, dtype=np.float64)
        out["variances"] = np.asarray(self.variances, dtype=np.float64)
        if self.calibration is not None:
            out.update({f"calibration.{k}": v for k, v in self.calibration.to_arrays().items()})
        for name in ("pause_level", "speech_level"):
            if getattr(self, name) is not None:
                out[name] = np.array(getattr(self, name), dtype=np.float64)
        for mode, experts in self.experts.items():
            out.update(experts.to_arrays(f"experts.{mode}"))
        return out

    @classmethod
    def from_arrays(
        cls,
        arrays: Mapping[str, np.ndarray],
        *,
        windows: Sequence[Window],
        n_mixtures: int,
        source: str,
        expert_inputs: Mapping[str, int] | None = None,
    ) -> ShapeTarget:
        """Rebuild from :meth:`to_arrays` output, checking shapes against the basis, windows and mixtures, and the
        experts' against ``expert_inputs`` (``{mode: input width}`` of the modes whose lips have experts).

        Raises
        ------
        ModelFormatError
            Naming ``source``: a missing array, a wrong shape or dtype, non-finite values, variances not positive.
        """
        basis = LipShapeBasis.from_arrays(
            {k[len("basis.") :]: v for k, v in arrays.items() if k.startswith("basis.")}, source=source
        )
        try:
            windows = check_windows(windows, what="shape windows")
        except InputShapeError as exc:
            raise ModelFormatError(f"{source}: {exc}") from exc
        shape = (n_mixtures, basis.n_components * len(windows))
        for name in ("means", "variances"):
            a = np.asarray(arrays.get(name, np.empty(0)))
            if a.dtype != np.float64 or a.shape != shape or not np.all(np.isfinite(a)):
                raise ModelFormatError(f"{source}: shape target {name} must be finite float64 {shape}, got {a.shape}")
        if not np.all(np.asarray(arrays["variances"]) > 0):
            raise ModelFormatError(f"{source}: shape target variances must be positive")
        prefixes = ("basis.", "calibration.", "experts.")
        unknown = sorted(
            k
            for k in arrays
            if k not in ("means", "variances", "pause_level", "speech_level") and not k.startswith(prefixes)
        )
        if unknown:
            raise ModelFormatError(f"{source}: unknown shape target arrays {unknown[:5]}")
        cal = {k[len("calibration.") :]: v for k, v in arrays.items() if k.startswith("calibration.")}
        calibration = BlendshapeCalibration.from_arrays(cal, source) if cal else None
        levels: dict[str, float | None] = {}
        for name in ("pause_level", "speech_level"):
            levels[name] = None
            if name in arrays:
                p = np.asarray(arrays[name])
                if p.dtype != np.float64 or p.shape != () or not np.isfinite(p) or abs(float(p)) > MAX_PAUSE_LEVEL:
                    raise ModelFormatError(
                        f"{source}: shape target {name} must be one finite float64 within +-{MAX_PAUSE_LEVEL:g} "
                        f"(an MFCC c0), got {p.dtype} {p.shape} {p!r:.40}"
                    )
                levels[name] = float(p)
        experts = {}
        inputs = dict(expert_inputs or {})
        named = {f"shape.{k}": v for k, v in arrays.items() if k.startswith("experts.")}  # as the file names them
        for mode in sorted({k.split(".")[1] for k in arrays if k.startswith("experts.") and k.count(".") == 2}):
            if mode not in inputs:
                raise ModelFormatError(f"{source}: lip-shape experts of mode {mode!r}, whose lips have none")
            want = (n_mixtures, inputs[mode], shape[1])
            experts[mode] = LinearExperts.from_arrays(named, f"shape.experts.{mode}", want, source)
        malformed = [
            k
            for k in arrays
            if k.startswith("experts.") and (k.count(".") != 2 or k.rsplit(".", 1)[1] not in ("weight", "bias"))
        ]
        if malformed:
            raise ModelFormatError(f"{source}: unknown shape target arrays {sorted(malformed)[:5]}")
        return cls(
            basis, windows, np.array(arrays["means"]), np.array(arrays["variances"]), calibration,
            levels["pause_level"], experts, levels["speech_level"],
        )  # fmt: skip

    def fit_calibration(self, shapes: Sequence[np.ndarray], neutrals: Sequence[np.ndarray]) -> None:
        """Fit :attr:`calibration` on training recordings' shapes ``(T_i, K, 3)`` (valid frames) and neutrals."""
        recon = [self.basis.shapes(self.basis.transform(s, n)) for s, n in zip(shapes, neutrals, strict=True)]
        assert self.basis.neutral_ is not None
        self.calibration = BlendshapeCalibration.fit(recon, self.basis.neutral_)
