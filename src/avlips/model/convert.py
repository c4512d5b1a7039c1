"""Conversion: input streams of an utterance to a lips trajectory (section IV.A of the paper).

One trained :class:`~avlips.model.gmm.JointGMM` serves all three modes; they differ only in which input streams
the posteriors ``P(m | X_t)`` condition on (marginalising a joint GMM is exact):

- ``"speech"``: ``mfcc``; ``"au"``: ``au``; ``"speech+au"``: both (with the model's or the given stream weights).

Generation
----------
``sequence="map"`` (the paper): the MAP component of each frame ``m_t = argmax_m P(m | X_t)`` (Eq. 4), its
conditional mean ``E_t`` and covariance ``D_t`` of ``Y = [y | delta y]`` (Eq. 8-9; Eq. 10 for diagonal covariance:
``E = mu_Y``, ``D = Sigma_YY``), then ``y_hat = (W^T D^-1 W)^-1 W^T D^-1 E`` (Eq. 5) by :func:`~avlips.model.mlpg.mlpg`
(or :func:`~avlips.model.mlpg.mlpg_full` for full covariance).

``sequence="soft"``: the posterior-weighted approximation of Toda, Black & Tokuda (2007), i.e. the first step of
their EM with ``P(m | X_t)`` in place of ``P(m | X, Y)``. Per frame the Gaussians of all components are combined
with weights ``gamma_tm = P(m | X_t)`` in the natural (precision) parameters::

    P_t = sum_m gamma_tm D_m^-1,      P_t E_t = sum_m gamma_tm D_m^-1 E_tm

(elementwise for diagonal covariance, as matrices for full), and Eq. 5 is solved with mean ``E_t`` and covariance
``P_t^-1``. This is exactly the maximiser of ``sum_t sum_m gamma_tm log N(W y; E_tm, D_m)``.

Global variance
---------------
``gv="postfilter"`` scales each static dimension's trajectory about its utterance mean so that its variance over
the utterance equals the training global variance ``v_d`` (the mean over training utterances of the per-utterance
variance of the true trajectory, :func:`~avlips.model.gv.global_variance`)::

    y_td <- mean_d + sqrt(v_d / var_t(y_hat_d)) (y_hat_td - mean_d)

``gv="mlpg"`` replaces Eq. 5 by Toda & Tokuda's GV-based MLPG, which maximises the trajectory likelihood and the
likelihood of its global variance together (:mod:`avlips.model.gv`). Both serve the neural converter too
(:func:`convert_targets`).

Missing AUs
-----------
``au_missing`` (``(T,)`` bool) marks frames without AUs (face lost). For them the posteriors (and, for full
covariance, the conditional) use speech alone; in ``"au"`` mode without speech given, they fall back to the mixture
weights (no input at all). AU values at those frames are ignored (they may be NaN); when AU statics are given, the
lost frames are set to 0 (the normalised mean) before the dynamic features are taken, so the deltas of their
neighbours stay finite.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from avlips.errors import InputShapeError, ModelFormatError
from avlips.model.experts import LinearExperts, mode_offsets
from avlips.model.gv import GV_METHODS, GlobalVariance, apply_gv, generate, global_variance
from avlips.model.inputs import windows_with_edges
from avlips.model.mlpg import mlpg_full
from avlips.model.shape import side_by_side
from avlips.modes import MODE_STREAMS, Mode, check_mode
from avlips.streams import JointLayout

if TYPE_CHECKING:
    from avlips.model.io import LipsModel
    from avlips.model.shape import ShapeTarget

SEQUENCES = ("map", "soft")
TARGET = "lips"

__all__ = [
    "neural_converter",
    "GV_METHODS",
    "Converter",
    "Mode",
    "apply_gv",
    "convert_statics",
    "global_variance",
    "check_gv",
    "gv_choice",
    "stream_frames",
]


def stream_frames(layout: JointLayout, name: str, x: np.ndarray, *, what: str = "", edges: str = "zero") -> np.ndarray:
    """One stream with its dynamic features, ``(T, spec.dim)``.

    ``x`` may hold the statics only (``(T, static_dim)``: the layout's windows are applied with the edge rule
    ``edges``, see :mod:`avlips.model.inputs`) or already the full ``[static | delta | ...]`` block (``(T, dim)``).
    """
    spec = layout.spec(name)
    x = np.asarray(x, dtype=np.float64)
    label = what or f"stream {name!r}"
    if x.ndim == 2 and x.shape[1] == spec.dim:
        return x
    if x.ndim == 2 and x.shape[1] == spec.static_dim:
        return windows_with_edges(x, spec.windows, edges)
    raise InputShapeError(
        f"{label} must be (T, {spec.static_dim}) statics or (T, {spec.dim}) with dynamics, got {x.shape}"
    )


def gv_choice(model: Any, gv: bool | str | np.ndarray | None) -> GlobalVariance | None:
    """The GV correction that ``gv`` names, from ``model``'s training GV (a LipsModel's ``gv`` and ``gv_variance``).

    ``None``: the model's default (``LipsModel.gv_default``, ``"off"`` unless chosen at training); ``False`` or
    ``"off"``: none; ``True`` or ``"postfilter"``: the post-filter; ``"mlpg"``: GV-based MLPG; a ``(Dy,)`` array:
    the post-filter aiming at that variance.
    """
    if gv is None:
        gv = getattr(model, "gv_default", "off")
    if isinstance(gv, bool | np.bool_):
        gv = "postfilter" if gv else "off"
    if not isinstance(gv, str):
        return GlobalVariance("postfilter", np.asarray(gv, dtype=np.float64))
    if gv not in GV_METHODS:
        raise InputShapeError(f"unknown GV choice {gv!r}; use one of {GV_METHODS}")
    if gv == "off":
        return None
    mean = getattr(model, "gv", None)
    if mean is None:
        mean = getattr(getattr(model, "gmm", model), "gv_", None)
    if mean is None:
        raise ModelFormatError(f"the model keeps no training global variance for the GV correction {gv!r}")
    return GlobalVariance(gv, mean, getattr(model, "gv_variance", None))


def _refuse_mlpg_unless_diagonal(chosen: GlobalVariance | None, gmm: Any) -> None:
    """GV-based MLPG separates the dimensions, which a full-covariance GMM's conditional couples."""
    if chosen is not None and chosen.method == "mlpg" and getattr(gmm, "covariance_type", "diag") != "diag":
        raise InputShapeError(
            "GV-based MLPG needs a diagonal-covariance GMM: use --gv postfilter, or --converter neural"
        )


def check_gv(
    model: Any,
    gv: bool | str | np.ndarray | None,
    source: str | None = None,
    converters: Sequence[str | None] = (None,),
) -> None:
    """Refuse, before any work, a GV choice the model cannot serve: :func:`gv_choice`'s errors naming ``source``.

    Also GV-based MLPG by a full-covariance GMM, where one of ``converters`` (None: the model's default) is the GMM.
    """
    try:
        chosen = gv_choice(model, gv)
        gmm = getattr(model, "gmm", None)
        if gmm is not None and any((c or getattr(model, "converter", "gmm")) == "gmm" for c in converters):
            _refuse_mlpg_unless_diagonal(chosen, gmm)
    except (InputShapeError, ModelFormatError) as exc:
        if source:
            raise type(exc)(f"{source}: {exc}") from exc
        raise


class Converter:
    """Converts the input streams of one utterance into the lips trajectory (Eq. 4-5, or soft generation).

    Parameters
    ----------
    model
        A fitted :class:`~avlips.model.gmm.JointGMM`, or a :class:`~avlips.model.io.LipsModel` (its ``gmm``; its
        ``stream_weights`` are the default weights; its ``gv``, when it has one, serves ``gv=True``).
    mode
        ``"speech"`` (mfcc), ``"au"`` or ``"speech+au"``: which input streams the posteriors condition on.
    sequence
        ``"map"`` (Eq. 4, the paper) or ``"soft"`` (posterior-weighted, Toda et al. 2007; see the module docstring).
    gv
        ``"off"`` (or ``False``); ``"postfilter"`` (or ``True``) to scale to the model's training global variance
        (``model.gv``), or a ``(Dy,)`` array of it; ``"mlpg"``: GV-based MLPG (diagonal covariance; the model's
        ``gv`` and ``gv_variance``). See :func:`gv_choice` and the module docstring.
    stream_weights
        Overrides the model's stream weights in the posteriors (``{stream: weight}``).
    target
        The output stream (``"lips"``).
    experts
        ``{mode: LinearExperts}`` (:mod:`avlips.model.experts`): the lips mean of each frame's mixture moved by the
        mode's regression on its inputs (frames without AUs: speech's). By default a LipsModel's ``experts``;
        none for a bare GMM (the paper's Eq. 10).
    """

    def __init__(
        self,
        model: Any,
        mode: str = "speech",
        sequence: str = "map",
        gv: bool | str | np.ndarray | None = False,
        *,
        stream_weights: Mapping[str, float] | None = None,
        target: str = TARGET,
        experts: Mapping[str, LinearExperts] | None = None,
    ) -> None:
        check_mode(mode)
        # A LipsModel converts each mode with that mode's own MCTE-refined lips parameters, where it has them.
        gmm = model.gmm_for(mode) if hasattr(model, "gmm_for") else getattr(model, "gmm", model)
        if not hasattr(gmm, "predict_proba") or not isinstance(getattr(gmm, "layout", None), JointLayout):
            raise ModelFormatError(f"a JointGMM (or a LipsModel holding one) is needed, got {type(model).__name__}")
        if sequence not in SEQUENCES:
            raise InputShapeError(f"unknown sequence {sequence!r}; use one of {SEQUENCES}")
        layout: JointLayout = gmm.layout
        missing = [s for s in (*MODE_STREAMS[mode], target) if s not in layout.names]
        if missing:
            raise ModelFormatError(
                f"the model has no {', '.join(missing)} stream, so it cannot convert in mode {mode!r}"
            )
        if getattr(gmm, "means_", None) is None:
            raise ModelFormatError("the GMM is not fitted")
        self.gmm = gmm
        self.layout = layout
        self.mode = mode
        self.sequence = sequence
        self.target = target
        self.streams: tuple[str, ...] = tuple(n for n in layout.names if n in MODE_STREAMS[mode])
        # statics given to convert() get the dynamic features by the model's own edge rule (zero for a bare GMM)
        self.edges: str = getattr(getattr(model, "preparation", None), "edges", "zero")
        if stream_weights is None:
            stream_weights = getattr(model, "stream_weights", None) or None
        self.stream_weights = dict(stream_weights) if stream_weights else None
        spec = layout.spec(target)
        self.windows = spec.windows
        self.ycols = layout.indices((target,))
        self.gv = gv_choice(model, gv)
        if self.gv is not None and self.gv.mean.shape != (spec.static_dim,):
            raise InputShapeError(f"global variance must be ({spec.static_dim},) finite, got {self.gv.mean.shape}")
        _refuse_mlpg_unless_diagonal(self.gv, gmm)
        if experts is None:
            experts = getattr(model, "experts", None) or {}
        if experts and (gmm.covariance_type != "diag" or target != TARGET):
            raise ModelFormatError("linear experts need a diagonal-covariance GMM and the lips target")
        self.experts: LinearExperts | None = experts.get(mode)
        self.fallback_experts: LinearExperts | None = experts.get("speech")

    # ------------------------------------------------------------------------------------------------ inputs
    def _inputs(
        self, inputs: Mapping[str, np.ndarray], au_missing: np.ndarray | None
    ) -> tuple[dict[str, np.ndarray], np.ndarray | None, int]:
        frames: dict[str, np.ndarray] = {}
        for name in self.layout.names:
            if name == self.target or name not in inputs:
                continue
            if name not in self.streams and not (name == "mfcc" and au_missing is not None):
                continue
            x = np.asarray(inputs[name], dtype=np.float64)
            if (
                name == "au"
                and au_missing is not None
                and x.ndim == 2
                and x.shape[1] == self.layout.spec("au").static_dim
            ):
                # lost frames hold no AUs: fill them with 0 (the normalised mean) before the deltas are taken
                lost = np.asarray(au_missing, dtype=bool)
                if lost.shape == (x.shape[0],):
                    x = np.where(lost[:, None], 0.0, x)
            frames[name] = stream_frames(self.layout, name, x, edges=self.edges)
        absent = [s for s in self.streams if s not in frames]
        if absent:
            raise InputShapeError(f"mode {self.mode!r} needs the input stream(s) {absent}; got {sorted(inputs)}")
        lengths = {a.shape[0] for a in frames.values()}
        if len(lengths) != 1:
            raise InputShapeError(f"input streams have different lengths {sorted(lengths)}")
        T = lengths.pop()
        if T == 0:
            raise InputShapeError("the utterance is empty (0 frames)")
        mask: np.ndarray | None = None
        if au_missing is not None:
            mask = np.asarray(au_missing, dtype=bool)
            if mask.shape != (T,):
                raise InputShapeError(f"au_missing must be ({T},) bool, got {mask.shape}")
            if "au" not in self.streams or not mask.any():
                mask = None
        for name, a in frames.items():
            ok = np.isfinite(a)
            if name == "au" and mask is not None:
                ok[mask] = True
            if not ok.all():
                raise InputShapeError(f"input stream {name!r} holds {int(ok.size - ok.sum())} NaN or infinite values")
        if mask is not None:
            frames["au"] = np.where(mask[:, None], 0.0, frames["au"])
        return frames, mask, T

    def _fallback_streams(self, frames: Mapping[str, np.ndarray]) -> tuple[str, ...]:
        return tuple(s for s in self.streams if s != "au") or (("mfcc",) if "mfcc" in frames else ())

    @staticmethod
    def _stack(frames: Mapping[str, np.ndarray], streams: Sequence[str], rows: np.ndarray | slice) -> np.ndarray:
        return np.concatenate([frames[s][rows] for s in streams], axis=1)

    # ---------------------------------------------------------------------------------------------- posteriors
    def posteriors(self, inputs: Mapping[str, np.ndarray], au_missing: np.ndarray | None = None) -> np.ndarray:
        """``P(m | X_t)`` of every frame, ``(T, M)``, from the mode's input streams (speech only where AUs miss).

        Parameters
        ----------
        inputs
            ``{stream: (T, static_dim) or (T, dim)}``; the mode's streams (and ``mfcc`` for the AU fallback).
        au_missing
            Optional ``(T,)`` bool: frames without AUs.
        """
        frames, mask, _T = self._inputs(inputs, au_missing)
        return self._posteriors(frames, mask)

    def _posteriors(self, frames: Mapping[str, np.ndarray], mask: np.ndarray | None) -> np.ndarray:
        gmm = self.gmm
        post = np.asarray(
            gmm.predict_proba(self._stack(frames, self.streams, slice(None)), self.streams, self.stream_weights)
        )
        if mask is not None:
            fb = self._fallback_streams(frames)
            if fb:
                post[mask] = gmm.predict_proba(self._stack(frames, fb, mask), fb, self.stream_weights)
            else:
                post[mask] = gmm.weights_
        return post

    def mixture_sequence(self, inputs: Mapping[str, np.ndarray], au_missing: np.ndarray | None = None) -> np.ndarray:
        """The MAP component of each frame, ``argmax_m P(m | X_t)`` (Eq. 4), ``(T,)`` int."""
        return np.argmax(self.posteriors(inputs, au_missing), axis=1)

    def mixture_sequences(
        self, utterances: Sequence[tuple[Mapping[str, np.ndarray], np.ndarray | None]]
    ) -> list[np.ndarray]:
        """:meth:`mixture_sequence` of many ``(inputs, au_missing)`` utterances, with one posterior computation.

        The dynamic features are taken per utterance; the frames are then scored together (the posteriors are per
        frame), which saves the per-call cost of many short utterances.
        """
        return self._sequences([self._inputs(inputs, au_missing) for inputs, au_missing in utterances])

    def _sequences(
        self, prepared: Sequence[tuple[Mapping[str, np.ndarray], np.ndarray | None, int]]
    ) -> list[np.ndarray]:
        """:meth:`mixture_sequences` of utterances whose inputs :meth:`_inputs` has prepared."""
        if not prepared:
            return []
        keys = {tuple(sorted(frames)) for frames, _, _ in prepared}
        if len(keys) != 1:  # utterances with different optional streams: one at a time
            return [np.argmax(self._posteriors(f, m), axis=1) for f, m, _ in prepared]
        frames = {k: np.concatenate([f[k] for f, _, _ in prepared]) for k in keys.pop()}
        masks = [m if m is not None else np.zeros(T, dtype=bool) for _, m, T in prepared]
        mask = np.concatenate(masks)
        seq = np.argmax(self._posteriors(frames, mask if mask.any() else None), axis=1)
        return np.split(seq, np.cumsum([T for _, _, T in prepared])[:-1])

    # --------------------------------------------------------------------------------------------- conditional
    def _conditional(self, frames: Mapping[str, np.ndarray], mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """``E`` and ``D`` of ``Y`` given ``X`` (Eq. 8-10) per component.

        Diagonal (Eq. 10): ``E = mu_Y (M, Dy)`` and ``D = Sigma_YY (M, Dy)``, the same for every frame. Full
        (Eq. 8-9): ``E (T, M, Dy)`` and ``D (2, M, Dy, Dy)``: ``D[0]`` for frames with AUs, ``D[1]`` for the
        frames of ``mask`` (conditioned on speech only, or the marginal when there is no input left).
        """
        gmm = self.gmm
        if gmm.covariance_type == "diag":
            return gmm.means_[:, self.ycols], gmm.covariances_[:, self.ycols]
        E, D = gmm.conditional(self._stack(frames, self.streams, slice(None)), self.streams, self.target)
        D_fb = D
        if mask is not None:
            fb = self._fallback_streams(frames)
            if fb:
                E_fb, D_fb = gmm.conditional(self._stack(frames, fb, mask), fb, self.target)
                E[mask] = E_fb
            else:
                E[mask] = gmm.means_[:, self.ycols]
                D_fb = gmm.covariances_[np.ix_(np.arange(gmm.n_components), self.ycols, self.ycols)]
        return E, np.stack([D, D_fb])

    # ---------------------------------------------------------------------------------------------- conversion
    def convert(self, inputs: Mapping[str, np.ndarray], au_missing: np.ndarray | None = None) -> np.ndarray:
        """The lips trajectory ``(T, Dy)`` (statics) of one utterance.

        Parameters
        ----------
        inputs
            ``{stream: array}`` for the mode's input streams, on one clock, normalised as in training: statics
            ``(T, static_dim)`` (the layout's windows are applied here) or with dynamic features ``(T, dim)``.
            For the AU fallback (``au_missing``) give ``mfcc`` too.
        au_missing
            Optional ``(T,)`` bool: frames without AUs; their posteriors use speech only.

        Returns
        -------
        (T, Dy) array
            MAP: Eq. 4 then Eq. 5; soft: see the module docstring; then the GV post-filter if enabled.
        """
        return self.convert_targets(inputs, au_missing)["lips"]

    def convert_targets(
        self, inputs: Mapping[str, np.ndarray], au_missing: np.ndarray | None = None, shape: ShapeTarget | None = None
    ) -> dict[str, np.ndarray]:
        """:meth:`convert`, and with ``shape`` the lip-shape trajectory from the same posteriors.

        Returns ``{"lips": (T, Dy)}`` and, with ``shape``, ``"shape": (T, k)`` (its PCA coefficients; the same
        mixture sequence or soft posteriors, MLPG on the shape stream's means and variances,
        :meth:`avlips.model.shape.ShapeTarget.generate`; no GV post-filter).
        """
        frames, mask, T = self._inputs(inputs, au_missing)
        post = self._posteriors(frames, mask)
        diag = self.gmm.covariance_type == "diag"
        if shape is not None and diag and len(shape.windows) == len(self.windows):
            # one MLPG solve for both targets: the same windows, the dimensions side by side (one call's overhead)
            k = len(self.ycols) // len(self.windows)
            y = self._generate(frames, mask, post, T, with_shape=shape)  # the GV correction on the lips alone
            return {"lips": np.ascontiguousarray(y[:, :k]), "shape": np.ascontiguousarray(y[:, k:])}
        out = {"lips": self._generate(frames, mask, post, T)}
        if shape is not None:
            out["shape"] = shape.generate(post, self.sequence)
        return out

    def _generate(
        self,
        frames: Mapping[str, np.ndarray],
        mask: np.ndarray | None,
        post: np.ndarray,
        T: int,
        with_shape: ShapeTarget | None = None,
    ) -> np.ndarray:
        E, D = self._conditional(frames, mask)
        diag = self.gmm.covariance_type == "diag"
        offsets = None
        if self.experts is not None:  # (T, Dy) for the MAP sequence, (T, M, Dy) for the soft one
            seq = None if self.sequence == "soft" else np.argmax(post, axis=1)
            offsets = self.expert_offsets(frames, mask, seq)
            if with_shape is not None:  # the shape's experts' offsets beside the lips' (zero without them)
                flat = offsets.reshape(-1, offsets.shape[-1])
                own = with_shape.experts.get(self.mode)
                if own is not None:
                    shape_off = self.expert_offsets(frames, mask, seq, (own, with_shape.experts.get("speech")))
                    shape_flat = shape_off.reshape(flat.shape[0], -1)
                else:
                    shape_flat = np.zeros((flat.shape[0], with_shape.means.shape[1]))
                offsets = side_by_side(flat, shape_flat, len(self.windows)).reshape(*offsets.shape[:-1], -1)
        if with_shape is not None:  # diagonal: the shape stream's tables beside the lips' (the GV: lips only)
            n_win = len(self.windows)
            E, D = side_by_side(E, with_shape.means, n_win), side_by_side(D, with_shape.variances, n_win)
        t = np.arange(T)
        if self.sequence == "map":
            m = np.argmax(post, axis=1)
            if diag:
                y = generate(E[m] if offsets is None else E[m] + offsets, D[m], self.windows, self.gv)
            else:
                Dt = D[0][m]
                if mask is not None:
                    Dt[mask] = D[1][m[mask]]
                y = self._postfilter(mlpg_full(E[t, m], Dt, self.windows))
        elif diag:
            prec = post @ (1.0 / D)  # (T, Dy): sum_m gamma_tm D_m^-1
            pe = post @ (E / D) if offsets is None else np.einsum("tm,tmk->tk", post, (E[None] + offsets) / D[None])
            y = generate(pe / prec, 1.0 / prec, self.windows, self.gv)
        else:
            inv = np.linalg.inv(D)  # (2, M, Dy, Dy)
            groups = [np.ones(T, dtype=bool)] if mask is None else [~mask, mask]
            prec_t = np.empty((T, E.shape[2], E.shape[2]))
            pe = np.empty((T, E.shape[2]))
            for g, rows in enumerate(groups):
                prec_t[rows] = (post[rows] @ inv[g].reshape(inv.shape[1], -1)).reshape(-1, E.shape[2], E.shape[2])
                pe[rows] = np.einsum("tm,tma->ta", post[rows], np.einsum("mab,tmb->tma", inv[g], E[rows]))
            cov_t = np.linalg.inv(prec_t)
            cov_t = 0.5 * (cov_t + cov_t.transpose(0, 2, 1))
            y = self._postfilter(mlpg_full(np.einsum("tab,tb->ta", cov_t, pe), cov_t, self.windows))
        return y

    def expert_offsets(
        self,
        frames: Mapping[str, np.ndarray],
        mask: np.ndarray | None,
        sequence: np.ndarray | None,
        experts: tuple[LinearExperts, LinearExperts | None] | None = None,
    ) -> np.ndarray:
        """The linear experts' offsets of the lips means: ``(T, Dy)`` for a mixture ``sequence``, ``(T, M, Dy)``
        for every mixture (``sequence`` None). Frames of ``mask`` (no AUs) read speech's experts, or none.
        ``experts``: another target's ``(mode's, speech's)`` experts (the lip shape's), by the same rule."""
        own, speech = experts if experts is not None else (self.experts, self.fallback_experts)
        assert own is not None
        if mask is None or not mask.any():
            return mode_offsets(own, None, self._stack(frames, self.streams, slice(None)), sequence)
        fb = self._fallback_streams(frames)
        fallback = speech if fb == ("mfcc",) else None  # speech's experts read speech's frames
        return mode_offsets(
            own,
            fallback,
            self._stack(frames, self.streams, ~mask),
            sequence,
            mask,
            self._stack(frames, fb, mask) if fallback is not None else None,
        )

    def _postfilter(self, y: np.ndarray) -> np.ndarray:
        # full covariance: the post-filter only (the constructor refuses GV-based MLPG there)
        return self.gv.postfilter(y) if self.gv is not None else y


def neural_converter(model: Any) -> Any:
    """The model's neural converter, or the one error (every command's) where it holds none."""
    net = getattr(model, "neural", None)
    if net is None:
        raise ModelFormatError("the model holds no neural converter; train it with --converter neural, or use gmm")
    return net


def convert_statics(
    model: LipsModel,
    statics: Mapping[str, np.ndarray],
    mode: str,
    *,
    au_missing: np.ndarray | None = None,
    converter: str | None = None,
    sequence: str = "map",
    gv: bool | str | np.ndarray | None = None,
) -> np.ndarray:
    """The one conversion of an utterance by a :class:`~avlips.model.io.LipsModel`, whichever converter serves it.

    :func:`convert_targets` without the lip shape: the lips PCA trajectory ``(T, K)`` at the feature rate.
    """
    out = convert_targets(
        model, statics, mode, au_missing=au_missing, converter=converter, sequence=sequence, gv=gv, shape=False
    )
    return out["lips"]


def convert_targets(
    model: LipsModel,
    statics: Mapping[str, np.ndarray],
    mode: str,
    *,
    au_missing: np.ndarray | None = None,
    converter: str | None = None,
    sequence: str = "map",
    gv: bool | str | np.ndarray | None = None,
    shape: bool = True,
) -> dict[str, np.ndarray]:
    """Every target of one utterance converted by a :class:`~avlips.model.io.LipsModel`, whichever converter serves.

    Parameters
    ----------
    model
        A trained model.
    statics
        ``{stream: (T, static_dim)}`` raw input statics on the MFCC clock (``mfcc``, and ``au`` for the AU modes).
    mode
        ``"speech"``, ``"au"`` or ``"speech+au"``.
    au_missing
        ``(T,)`` bool: frames without AUs (they use speech alone, :mod:`avlips.modes`).
    converter
        ``"gmm"`` (the paper's: MAP mixture sequence and MLPG) or ``"neural"``; the model's default when None.
    sequence
        The GMM's mixture sequence (:class:`Converter`); the neural converter has none, so it must stay ``"map"``.
    gv
        The GV correction of the lips (:func:`gv_choice`): ``"off"``, ``"postfilter"`` or ``"mlpg"``, for either
        converter (the neural converter's MLPG takes it as the GMM's does); None: the model's default.
    shape
        Convert the lip shape too, where the model has the target (:mod:`avlips.model.shape`).

    Returns
    -------
    dict
        ``"lips"``: the lips PCA trajectory ``(T, K)`` at the feature rate; ``"shape"`` (with ``shape`` and a model
        that has the target): the lip-shape PCA trajectory ``(T, k)``, :meth:`ShapeTarget.shapes` gives the
        landmarks.
    """
    from avlips.model.inputs import model_input_streams, normalized_statics

    which = converter or getattr(model, "converter", "gmm")
    if which == "neural":
        net = neural_converter(model)
        if sequence != "map":
            raise InputShapeError("the neural converter has no mixture sequence to choose")
        norm = normalized_statics(model.normalization, statics, au_missing=au_missing)
        out = net.convert_targets(
            norm, mode, au_missing, shape=shape and model.shape is not None, gv=gv_choice(model, gv)
        )
    elif which == "gmm":
        prepared = model_input_streams(model, statics, au_missing=au_missing)
        target = model.shape if shape else None
        out = Converter(model, mode, sequence, gv).convert_targets(prepared, au_missing, target)
    else:
        raise InputShapeError(f"unknown converter {which!r}; use 'gmm' or 'neural'")
    check_plausible(model, out["lips"], out.get("shape"))
    return out


#: How far (in outer eye-corner distances) a lip-shape landmark can be from its neutral place in any real face.
MAX_LANDMARK_SHIFT = 2.0


def check_plausible(model: Any, lips: np.ndarray, shape: np.ndarray | None = None) -> None:
    """Refuse converted trajectories that no face can give: ModelFormatError.

    No mouth crop differs from the eigenlips' mean by more than 255 grey levels in any value, so no coefficient of
    the orthonormal basis exceeds ``255 * sqrt(values)`` (about 27 000 for an 80 x 48 colour crop; real mouths stay
    below 2 000); no lip-shape landmark moves :data:`MAX_LANDMARK_SHIFT` eye-corner distances. Beyond that the model
    file is damaged or crafted (arrays scaled by 1e12 convert to 1e14 and would otherwise be written as they are).
    """
    checks = []
    eigenlips = getattr(model, "eigenlips_arrays", None)  # (stand-ins of a model in tests may have no basis)
    if eigenlips is not None:
        checks.append(("lips coefficients", lips, 255.0 * np.sqrt(np.shape(eigenlips["components"])[1])))
    if shape is not None and getattr(model, "shape", None) is not None:
        n_coords = int(np.shape(model.shape.basis.components_)[1])
        checks.append(("lip-shape coefficients", shape, MAX_LANDMARK_SHIFT * np.sqrt(n_coords)))
    for what, values, bound in checks:
        top = float(np.max(np.abs(values))) if np.size(values) else 0.0
        if not top <= bound:  # NaN too
            raise ModelFormatError(
                f"the model converts to {what} of {top:.3g}, beyond what any face gives (at most {bound:.3g}): "
                "its file is damaged or was not written by avlips"
            )
