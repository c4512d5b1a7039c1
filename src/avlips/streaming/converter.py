"""The streaming converter: speech (and AUs) in as they arrive, lips PCA frames out with a fixed look-ahead.

Per MFCC frame (200 a second) it does what the offline conversion does for a whole utterance:

1. MFCC statics, incrementally (:class:`~avlips.streaming.mfcc.StreamingMFCC`, the offline numbers);
2. normalised with the model's statistics, then Δ and ΔΔ (:class:`~avlips.streaming.windows.StreamingWindows`,
   zero before the first frame as offline);
3. with AUs: the AUs of the video frames known so far on the MFCC clock (:class:`~avlips.streaming.au.AuClock`),
   normalised, with their Δ and ΔΔ; a frame whose AUs are missing (no face, or not known yet) uses speech alone;
4. the MAP mixture of the frame (Eq. 4) from the streams of the mode, and its lips mean and variance (Eq. 10);
5. MLPG (Eq. 5) over the window ``[t - past, t + lookahead]`` (:func:`~avlips.streaming.mlpg.mlpg_windows`): frame
   ``t`` of that solution is output.

Frame ``t`` (centred at ``t / 200`` s) is output as soon as frame ``t + lookahead`` has its features, i.e. once the
audio up to ``t / 200 + lookahead + 5 ms (the Δ window) + 10 ms (half an analysis window)`` is in: that is the
algorithmic latency (:attr:`StreamingConverter.algorithmic_latency`). Memory and time per frame depend on the window,
never on the length of the stream.

The neural converter (``converter="neural"``, :class:`~avlips.model.neural.NeuralConverter`) replaces steps 2-4:
the normalised input statics (MFCC; with AUs, those of step 3 without their dynamics, frames without a face at 0,
the normalised mean) are stacked at the network's frame offsets (the frame index clamped into the stream: edges
repeated, as offline), the mode's network predicts each frame's lips ``[static | delta | ...]`` means (the speech
network where the frame has no AUs), and step 5 solves MLPG on those means with the network's variances. The network
reads ``lookahead_frames`` input frames ahead (its input window's right half, e.g. 300 ms), so frame ``t`` is output
once the audio up to ``t / 200 + lookahead + that reach + 10 ms`` is in. A frame's prediction is kept once its inputs
are settled (speech: as soon as it is made; with AUs: once the AUs of its whole input window are), and until then
with the number of AU frames it was made from, so each frame is predicted a bounded number of times.

The lip shape: where the model has the lip-shape target (:mod:`avlips.model.shape`) and ``shape`` is not False,
each frame's lip-shape PCA coefficients come out beside its lips (:meth:`StreamingConverter.pull_all`): the GMM's
shape stream on the same MAP mixtures, or the neural converter's lip-shape head on the same forward pass, solved in
the same MLPG window (the two targets side by side in one solve: the windows are the same, the dimensions apart).

Determinism: the output depends on the inputs only, never on how they are chunked. Audio may come in chunks of any
size. The AUs used for frame ``t`` are those of the video frames whose time is at most the frame's deadline (the
time of the last audio sample it needs, less ``video_delay_ms``), so frame ``t`` waits until the video has reached
that time (a frame at or after it, by ``video_fps``) or :meth:`~StreamingConverter.end_video` was called.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from avlips.blas import blas_controller, one_blas_thread
from avlips.errors import InputShapeError, ModelFormatError
from avlips.model.convert import check_plausible, neural_converter
from avlips.model.experts import mode_offsets
from avlips.model.inputs import LEGACY_PREPARATION
from avlips.model.io import CONVERTERS
from avlips.model.shape import side_by_side
from avlips.modes import FALLBACK_STREAM, check_mode, check_model_mode, mode_streams, uses_au
from avlips.streaming.au import AuClock, StreamingFaceAU
from avlips.streaming.mfcc import MfccParams, StreamingMFCC
from avlips.streaming.mlpg import WindowedMLPG
from avlips.streaming.rows import Rows
from avlips.streaming.windows import StreamingWindows, WindowSums

#: Rows per call of the network (:meth:`StreamingConverter._predict`): a fixed shape, so the same rounding.
_BLOCK = 8
#: Status of a frame whose prediction can no longer change.
_SETTLED = -2


def gv_stream_note(model: Any) -> str | None:
    """What ``live`` and ``serve`` say of a model whose default GV correction (``avlips train --gv``) they cannot
    apply: the GV is a whole utterance's variance, which a stream never has, so streaming generates by plain MLPG."""
    gv = getattr(model, "gv_default", "off")
    if gv == "off":
        return None
    return f"the model's GV correction ({gv}) needs the whole utterance; streaming converts without it (animate has it)"


class StreamFrames(NamedTuple):
    """Frames out of a :class:`StreamingConverter`: times ``(k,)`` s, lips PCA ``(k, K)``, the AUs that drove them
    ``(k, 4)`` and their valid mask ``(k,)`` (None in speech mode), lip-shape PCA ``(k, k_shape)`` (None without
    the target)."""

    times: np.ndarray
    lips: np.ndarray
    au: np.ndarray | None
    valid: np.ndarray | None
    shape: np.ndarray | None


class _MapScorer:
    """``argmax_m log w_m + sum_s w_s log N_s(x_s)`` (Eq. 4) for one set of input streams of a diagonal GMM.

    :meth:`avlips.model.gmm.JointGMM.weighted_log_prob` with its coefficients computed once
    (:meth:`~avlips.model.gmm.JointGMM.diag_log_prob_coefficients`): one small product per batch of frames.
    """

    def __init__(self, gmm: Any, streams: tuple[str, ...], stream_weights: Mapping[str, float] | None) -> None:
        self.A_sq, self.A_lin, self.const = gmm.diag_log_prob_coefficients(streams, stream_weights)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if x.shape[0] == 0:
            return np.zeros(0, dtype=np.int64)
        L = (x * x) @ self.A_sq + x @ self.A_lin + self.const
        return np.argmax(L, axis=1)


class _Frames:
    """A growing per-frame array that forgets its oldest frames: frames ``[base, base + n)``, amortised O(1)."""

    def __init__(self, width: int, dtype: Any = np.float64, fill: float = 0.0) -> None:
        self.width = width
        self._a = np.full((1024, width), fill, dtype=dtype)
        self._fill = fill
        self.base = 0
        self.n = 0

    @property
    def end(self) -> int:
        return self.base + self.n

    def append(self, rows: np.ndarray) -> None:
        k = rows.shape[0]
        if self.n + k > self._a.shape[0]:
            bigger = np.full((max(2 * self._a.shape[0], self.n + k), self._a.shape[1]), self._fill, dtype=self._a.dtype)
            bigger[: self.n] = self._a[: self.n]
            self._a = bigger
        self._a[self.n : self.n + k] = rows
        self.n += k

    def get(self, start: int, stop: int) -> np.ndarray:
        return self._a[start - self.base : stop - self.base]

    def set(self, start: int, stop: int, rows: np.ndarray) -> None:
        self._a[start - self.base : stop - self.base] = rows

    def truncate(self, stop: int) -> None:
        self.n = max(0, stop - self.base)

    def forget(self, before: int) -> None:
        drop = before - self.base
        if drop <= 0:
            return
        drop = min(drop, self.n)
        self._a[: self.n - drop] = self._a[drop : self.n].copy()
        self.n -= drop
        self.base += drop


class StreamingConverter:
    """Speech (and lip AUs) to a lips PCA trajectory, frame by frame, with a fixed look-ahead.

    Parameters
    ----------
    model
        A :class:`avlips.model.io.LipsModel` (anything with ``feature_config``, ``layout``, ``gmm``,
        ``normalize(stream, statics)`` and ``stream_weights``), with a diagonal-covariance GMM (the paper's, Eq. 10);
        for the neural converter, with ``neural`` (a fitted :class:`~avlips.model.neural.NeuralConverter`) instead
        of ``gmm`` and ``stream_weights``.
    mode
        ``"speech"``, ``"au"`` or ``"speech+au"``: the input streams of the posteriors. With AUs, frames that have
        none use speech alone. Audio is always needed: it is the clock.
    lookahead_ms
        Future context of the MLPG window (rounded to whole 5 ms frames).
    past_ms
        Past context of the MLPG window. Both large: the offline conversion.
    video_fps
        Frame rate of the video (or AU) frames; it tells when no frame can arrive before a given time.
    video_delay_ms
        Frame ``t`` uses the video frames taken up to its deadline minus this. 0: the freshest AUs, but a lips frame
        may wait for a camera frame to be tracked; one video period (40 ms at 25 fps): the camera frame has that long
        to be tracked, so no lips frame waits for tracking, and the AUs are that much older.
    tracker
        A face tracker for :meth:`push_video_frame` (``process(rgb) -> landmarks | None``); a
        :class:`~avlips.features.face.FaceTracker` is made on first use when None.
    stream_weights
        Stream weights of the posteriors; the model's by default (GMM only).
    converter
        ``"gmm"`` (the paper's joint GMM: MAP mixtures, MLPG) or ``"neural"`` (the network's means, MLPG); the
        model's default (``model.converter``, ``"gmm"`` where it has none) when None. The neural converter's input
        window adds its right half to the latency (:attr:`algorithmic_latency`); a network trained without MLPG
        (``NeuralSettings.mlpg`` false) outputs its predicted statics, so it has no MLPG window (look-ahead and past
        are 0).
    shape
        Convert the lip shape too (:meth:`pull_all`): None (default) where the model has the target, True to require
        it, False never.
    keep_energy
        Keep every MFCC frame's c0 (:attr:`energy`, 8 bytes a frame), on which Rhubarb's pauses are found
        (:mod:`avlips.pauses`): ``live`` writes the Rhubarb formats from it once the stream has ended.

    Examples
    --------
    >>> conv = StreamingConverter(model, "speech", lookahead_ms=50)  # doctest: +SKIP
    >>> for chunk in chunks:  # doctest: +SKIP
    ...     conv.push_audio(chunk)
    ...     times, lips = conv.pull()
    >>> conv.flush(); times, lips = conv.pull()  # doctest: +SKIP
    """

    def __init__(
        self,
        model: Any,
        mode: str = "speech",
        *,
        lookahead_ms: float = 50.0,
        past_ms: float = 250.0,
        video_fps: float = 25.0,
        video_delay_ms: float = 0.0,
        tracker: Any | None = None,
        stream_weights: Mapping[str, float] | None = None,
        converter: str | None = None,
        shape: bool | None = None,
        keep_energy: bool = False,
    ) -> None:
        check_mode(mode)
        if not (lookahead_ms >= 0 and past_ms >= 0 and np.isfinite(lookahead_ms) and np.isfinite(past_ms)):
            raise InputShapeError(f"look-ahead and past must be >= 0 ms, got {lookahead_ms} and {past_ms}")
        if not (video_fps > 0 and np.isfinite(video_fps)):
            raise InputShapeError(f"video_fps must be positive, got {video_fps}")
        if not (video_delay_ms >= 0 and np.isfinite(video_delay_ms)):
            raise InputShapeError(f"video_delay_ms must be >= 0, got {video_delay_ms}")
        which = getattr(model, "converter", "gmm") if converter is None else converter
        if which not in CONVERTERS:
            raise InputShapeError(f"unknown converter {which!r}; use one of {', '.join(CONVERTERS)}")
        self.converter = which
        self.model = model
        self.mode = mode
        self.config = model.feature_config
        self.layout = model.layout
        self.rate = float(self.config.frame_rate)
        self.lookahead = int(round(lookahead_ms * self.rate / 1000.0))
        self.past = int(round(past_ms * self.rate / 1000.0))
        self.video_period = 1.0 / float(video_fps)
        self.video_delay = float(video_delay_ms) / 1000.0
        self.use_au = uses_au(mode)
        check_model_mode(self.layout.names, mode)
        preparation = getattr(model, "preparation", LEGACY_PREPARATION)
        self._edges = preparation.edges
        self._lips_spec = self.layout.spec("lips")
        target = getattr(model, "shape", None)
        if shape and target is None:
            raise ModelFormatError("the model has no lip-shape target; extract the features again and retrain")
        self.shape_target = target if shape is not False else None
        self._n_shape = self.shape_target.n_components if self.shape_target is not None else 0
        self._mfcc = StreamingMFCC(MfccParams.from_config(self.config))
        self._energy = Rows() if keep_energy else None  # one array, not one per chunk
        self._sr = float(self.config.sample_rate)
        self._hop = int(self.config.hop_length)
        if which == "gmm":
            self._init_gmm(model, mode, stream_weights)
        else:
            self._init_neural(model, mode)
        self._n_feat = 0  # frames whose inputs are known (GMM: with their dynamics; neural: the MFCC statics)
        self._next_out = 0
        self._n_total: int | None = None  # known at flush
        self._flushed = False
        self._out_t: list[np.ndarray] = []
        self._out_y: list[np.ndarray] = []
        self._out_au: list[np.ndarray] = []
        self._out_valid: list[np.ndarray] = []
        self._out_shape: list[np.ndarray] = []
        # AUs
        self._clock = AuClock(preparation.interpolation, period=self.video_period)
        self._face: StreamingFaceAU | None = None
        self._tracker = tracker
        self._video_last = -np.inf  # time of the latest video/AU frame pushed
        self._video_ended = not self.use_au
        self._au_dropped = 0  # AU frames the clock has forgotten
        self.frames_out = 0

    def _init_gmm(self, model: Any, mode: str, stream_weights: Mapping[str, float] | None) -> None:
        """The joint GMM's stages: MAP mixtures from the inputs with their dynamics, MLPG on the mixtures' tables."""
        # the mode's own MCTE-refined lips parameters, where the model has them (as the offline Converter)
        gmm = model.gmm_for(mode) if hasattr(model, "gmm_for") else model.gmm
        if getattr(gmm, "covariance_type", "diag") != "diag":
            raise ModelFormatError(
                "streaming conversion needs a diagonal-covariance model (the paper's Eq. 10); this one is "
                f"{gmm.covariance_type!r}"
            )
        self.stream_weights = dict(model.stream_weights if stream_weights is None else stream_weights)
        self._mfcc_spec = self.layout.spec("mfcc")
        lips_cols = self.layout.indices(("lips",))
        means, variances = np.asarray(gmm.means_)[:, lips_cols], np.asarray(gmm.covariances_)[:, lips_cols]
        if self.shape_target is not None:  # the shape stream solved beside the lips, on the same mixtures
            n_win = len(self._lips_spec.windows)
            means = side_by_side(means, self.shape_target.means, n_win)
            variances = side_by_side(variances, self.shape_target.variances, n_win)
        self._mlpg = WindowedMLPG(self._lips_spec.windows, means, variances)
        # linear experts (avlips.model.experts): each frame's mean moved by its mixture's regression on the inputs
        experts = getattr(model, "experts", None) or {}
        self._experts = experts.get(mode)
        self._speech_experts = experts.get("speech")
        # the lip shape's experts, fitted with the lips' (none in models from before them: zero offsets)
        shape_experts = getattr(self.shape_target, "experts", None) or {}
        self._shape_experts = shape_experts.get(mode) if self._experts is not None else None
        self._speech_shape_experts = shape_experts.get("speech")
        # their offsets per frame ([lips | shape]), kept once the frame's mixture is settled (its inputs are final)
        width = self._experts.bias.shape[1] if self._experts is not None else 1
        self._lips_off_width = width
        if self._shape_experts is not None:
            width += self._shape_experts.bias.shape[1]
        self._off = _Frames(width)
        self._off_ok = _Frames(1, dtype=np.int64, fill=0)
        self._streams_full: tuple[str, ...] = mode_streams(mode)
        self._score_speech = _MapScorer(gmm, (FALLBACK_STREAM,), self.stream_weights or None)
        self._score_full = (
            _MapScorer(gmm, self._streams_full, self.stream_weights or None) if self.use_au else self._score_speech
        )
        self._au_spec = self.layout.spec("au") if self.use_au else None
        self._au_reach = max(max(w[0], w[1]) for w in self._au_spec.windows) if self._au_spec else 0
        self._au_sums = WindowSums(self._au_spec.windows) if self._au_spec else None

        self._mwin = StreamingWindows(self._mfcc_spec.windows, self._mfcc_spec.static_dim, edges=self._edges)
        # a speech context stacks the MFCC frames around each frame before its projection: more look-ahead
        self._context = getattr(model, "context", {}).get("mfcc")
        self._mctx = (
            StreamingWindows(self._context.windows(), self._context.input_dim, edges="replicate")
            if self._context is not None
            else None
        )
        self._delta_right = self._mwin.right + (self._mctx.right if self._mctx is not None else 0)
        self._right = self._delta_right  # input frames after a frame's own that its features need
        self._lag = 0  # frames _n_feat counts already include them
        # per-frame stores: normalised MFCC with dynamics, and the MAP mixture of each frame (-1 while it may
        # still change)
        self._xm = _Frames(self._mfcc_spec.dim)
        self._mix = _Frames(1, dtype=np.int64, fill=-1)
        self._prov = _Frames(2, dtype=np.int64, fill=-1)  # AU modes: (mixture, AU frames known) not yet settled

    def _init_neural(self, model: Any, mode: str) -> None:
        """The neural converter's stages: the network's means of each frame from its stacked input statics, MLPG
        on those means with the network's variances (:class:`avlips.model.neural.NeuralConverter`)."""
        net = neural_converter(model)
        fitted = tuple(net.modes)
        if mode not in fitted:
            raise ModelFormatError(f"the neural converter has no {mode!r} network (it has {list(fitted)})")
        if self.use_au and "speech" not in fitted:
            raise ModelFormatError(
                f"streaming in mode {mode!r} falls back on speech where the AUs are missing (the first 0.4 s at "
                "least, while the face is fixed), but the neural converter has no 'speech' network"
            )
        self.stream_weights = {}
        self._net = net
        self._offsets = np.asarray(net.offsets, dtype=np.int64)
        self._net_left = max(0, -int(self._offsets.min()))
        self._right = max(0, int(self._offsets.max()))  # the network reads this many frames ahead
        self._lag = self._right  # _n_feat counts the MFCC statics, without them
        self._use_mlpg = bool(net.settings.mlpg)
        if not self._use_mlpg:  # the network's statics are the output: no MLPG window
            self.lookahead = self.past = 0
        windows = net.windows
        n_win = len(windows)
        n_lips = int(net.n_outputs) // n_win
        # the lip-shape head's outputs sit beside the lips' in every window block: one MLPG solve for both
        self._n_out = (n_lips + self._n_shape) * n_win

        def variances(m: str) -> np.ndarray:
            return np.asarray(net.variances(m, shape=bool(self._n_shape)), dtype=np.float64)

        # MLPG's precisions per frame: row 0 the mode's network, row 1 the speech network (frames without AUs)
        var_mode = variances(mode)
        var_speech = variances("speech") if "speech" in fitted else var_mode
        self._prec_of = 1.0 / np.stack([var_mode, var_speech])
        self._mlpg = WindowedMLPG.for_frames(windows, n_lips + self._n_shape)
        # per-frame stores: normalised MFCC statics; each frame's predicted means and (network, status): status
        # _SETTLED, or the number of AU frames known when a provisional prediction was made, or -1 (none yet)
        self._xs = _Frames(int(self.config.n_mfcc))
        self._mean = _Frames(self._n_out)
        self._state = _Frames(2, dtype=np.int64, fill=-1)
        self._au_reach = self._net_left  # AU frames before a frame that its prediction reads (for _forget)
        blas_controller()  # now, not while the first frames wait

    # ------------------------------------------------------------------------------------------------ properties
    @property
    def algorithmic_latency(self) -> float:
        """Seconds from a frame's centre to the last audio sample its output needs: look-ahead, the inputs' right
        reach (GMM: Δ and a speech context; neural: the network's input window) and half an analysis window."""
        return ((self.lookahead + self._right) * self._hop + self._mfcc.lookahead_samples) / self._sr

    @property
    def window_frames(self) -> int:
        """Length of the MLPG window in frames (past + 1 + look-ahead)."""
        return self.past + 1 + self.lookahead

    # ---------------------------------------------------------------------------------------------------- input
    def push_audio(self, samples: np.ndarray) -> None:
        """Add mono samples at the model's sample rate (any chunk size, even 0)."""
        self._check_open()
        cep = self._mfcc.push(samples)
        self._add_mfcc(cep)
        self._advance()

    def push_au(self, au: np.ndarray | None, t: float) -> None:
        """Add the 4 lip AUs of the video frame at ``t`` seconds (audio clock), or None where it has no face."""
        self._check_open()
        if not self.use_au:
            return
        self._add_au_frames([(float(t), None if au is None else np.asarray(au, dtype=np.float64))], float(t))
        self._advance()

    def push_video_frame(self, rgb: np.ndarray, t: float) -> None:
        """Track the face in an RGB frame taken at ``t`` seconds (audio clock) and add its AUs when known."""
        self._check_open()
        if not self.use_au:
            return
        face = self._face_stage()
        self._add_au_frames(face.push(rgb, float(t)), float(t))
        self._advance()

    def push_landmarks(self, points: np.ndarray | None, t: float) -> None:
        """As :meth:`push_video_frame`, from face landmarks tracked elsewhere (None for no face)."""
        self._check_open()
        if not self.use_au:
            return
        face = self._face_stage()
        self._add_au_frames(face.push_landmarks(points, float(t)), float(t))
        self._advance()

    def end_video(self) -> None:
        """No more video frames will come (the camera stopped, or there is none): frames stop waiting for them."""
        if self._video_ended:
            return
        if self._face is not None:
            self._add_au_frames(self._face.end(), self._video_last + self.video_period)
        self._clock.end()
        self._video_ended = True
        if not self._flushed:
            self._advance()

    def flush(self) -> None:
        """The audio has ended: pad it as the offline analysis does and output every remaining frame."""
        if self._flushed:
            return
        self.end_video()
        cep = self._mfcc.flush()
        self._add_mfcc(cep, final=True)
        n = self._n_feat
        self._n_total = n
        if self.converter == "gmm":  # the end changes the last frames' deltas
            self._prov.get(self._prov.base, self._prov.end)[:, 1] = -1
        self._flushed = True
        self._advance()

    def pull(self) -> tuple[np.ndarray, np.ndarray]:
        """The frames output since the last call: times ``(k,)`` in seconds and lips PCA coefficients ``(k, K)``."""
        t, y, _, _ = self.pull_frames()
        return t, y

    def pull_frames(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """As :meth:`pull`, with the AUs ``(k, 4)`` that drove each frame and their valid mask ``(k,)`` (None in
        speech mode): the AUs of the frame's own time as known at its deadline."""
        return self.pull_all()[:4]

    def pull_all(self) -> StreamFrames:
        """As :meth:`pull_frames`, with the lip-shape PCA coefficients of each frame (None without the target)."""
        shape = None
        if self._n_shape:
            shape = np.concatenate(self._out_shape) if self._out_shape else np.zeros((0, self._n_shape))
        self._out_shape = []
        k = self._lips_spec.static_dim
        t = np.concatenate(self._out_t) if self._out_t else np.zeros(0)
        y = np.concatenate(self._out_y) if self._out_y else np.zeros((0, k))
        au = valid = None
        if self.use_au:
            au = np.concatenate(self._out_au) if self._out_au else np.zeros((0, 4))
            valid = np.concatenate(self._out_valid) if self._out_valid else np.zeros(0, dtype=bool)
        self._out_t, self._out_y, self._out_au, self._out_valid = [], [], [], []
        return StreamFrames(t, y, au, valid, shape)

    @property
    def energy(self) -> np.ndarray:
        """``(n,)``: c0 of every MFCC frame so far (the offline analysis's numbers), with ``keep_energy``."""
        if self._energy is None:
            raise InputShapeError("the converter keeps no energy: make it with keep_energy=True")
        return self._energy.copy()

    def close(self) -> None:
        """Release the face tracker, if this converter made one."""
        if self._face is not None:
            self._face.close()

    def __enter__(self) -> StreamingConverter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------------------------------------- internals
    def _check_open(self) -> None:
        if self._flushed:
            raise InputShapeError("the stream was flushed; make a new StreamingConverter")

    def _face_stage(self) -> StreamingFaceAU:
        if self._face is None:
            cfg = self.config
            self._face = StreamingFaceAU(neutral_frames=cfg.neutral_frames, max_gap=cfg.max_gap, tracker=self._tracker)
        return self._face

    def _add_au_frames(self, frames: list[tuple[float, np.ndarray | None]], pushed_time: float) -> None:
        if self._video_ended:
            raise InputShapeError("video frames pushed after end_video()")
        if pushed_time <= self._video_last:
            raise InputShapeError(f"video frame times must increase: {pushed_time} after {self._video_last}")
        self._video_last = pushed_time
        for t, au in frames:
            self._clock.push(t, au, known_at=pushed_time)

    def _add_mfcc(self, cep: np.ndarray, *, final: bool = False) -> None:
        if self._energy is not None:
            self._energy.append(cep[:, 0])
        stat = self.model.normalize("mfcc", cep)
        if self.converter == "neural":  # the network stacks the statics itself
            n = stat.shape[0]
            self._xs.append(stat)
            self._mean.append(np.zeros((n, self._n_out)))
            self._state.append(np.full((n, 2), -1, dtype=np.int64))
            self._n_feat += n
            return
        if self._mctx is not None and self._context is not None:
            stacked = self._mctx.push(stat)
            if final:
                stacked = np.concatenate([stacked, self._mctx.flush()])
            stat = stacked @ self._context.projection
        dyn = self._mwin.push(stat)
        if final:
            dyn = np.concatenate([dyn, self._mwin.flush()])
        self._xm.append(dyn)
        if self._experts is not None:
            self._off.append(np.zeros((dyn.shape[0], self._off.width)))
            self._off_ok.append(np.zeros((dyn.shape[0], 1), dtype=np.int64))
        self._mix.append(np.full((dyn.shape[0], 1), -1, dtype=np.int64))
        self._prov.append(np.full((dyn.shape[0], 2), -1, dtype=np.int64))
        self._n_feat += dyn.shape[0]

    def _deadline(self, t: int) -> float:
        """Time of the last audio sample frame ``t``'s output needs (the video must have reached it too)."""
        return ((t + self.lookahead + self._right) * self._hop + self._mfcc.lookahead_samples) / self._sr

    def _advance(self) -> None:
        """Output every frame whose inputs are complete."""
        if self._n_total is not None:
            stop = self._n_total
        else:
            stop = self._n_feat - self.lookahead - self._lag  # frame t needs features up to t + lookahead
        if stop <= self._next_out:
            return
        if not self.use_au:
            self._emit(self._next_out, stop, np.inf)
            return
        # frames wait for the video to reach their deadline; group them by what is known of the video then
        t = self._next_out
        while t < stop:
            tau = self._deadline(t) - self.video_delay
            if not self._video_ended and self._video_last + self.video_period <= tau + 1e-9:
                break  # a video frame at or before the deadline may still come
            known = self._clock.n_known(tau)
            t_end = t + 1
            while t_end < stop:
                tau_end = self._deadline(t_end) - self.video_delay
                if self._clock.n_known(tau_end) != known:
                    break
                if not self._video_ended and self._video_last + self.video_period <= tau_end + 1e-9:
                    break
                t_end += 1
            self._emit(t, t_end, tau)
            t = t_end

    def _mixtures(self, start: int, stop: int, tau: float) -> np.ndarray:
        """MAP mixture of frames ``[start, stop)`` from what is known at ``tau``; settled ones are cached."""
        mix = self._mix.get(start, stop)[:, 0].copy()
        todo = np.flatnonzero(mix < 0)
        if todo.size == 0:
            return mix
        xm = self._xm.get(start, stop)[todo]
        if not self.use_au:
            mix[todo] = self._score_speech(xm)
            self._mix.set(start, stop, mix[:, None])
            return mix
        # frames not settled yet, computed before from the same video frames, are still what they were
        n_known = self._clock.n_known(tau)
        prov = self._prov.get(start, stop)
        again = prov[todo, 1] == n_known
        if again.any():
            mix[todo[again]] = prov[todo[again], 0]
            todo = todo[~again]
            if todo.size == 0:
                return mix
            xm = xm[~again]
        frames = start + todo
        au_dyn, valid, settled = self._au_features(frames, tau)
        out = np.empty(todo.size, dtype=np.int64)
        if valid.any():
            x_av = np.concatenate([xm[valid], au_dyn[valid]], axis=1) if self.mode == "speech+au" else au_dyn[valid]
            out[valid] = self._score_full(x_av)
        if (~valid).any():  # no AUs: speech alone (in AU mode too; the audio is always there)
            out[~valid] = self._score_speech(xm[~valid])
        mix[todo] = out
        cached = self._mix.get(start, stop)
        cached[todo[settled], 0] = out[settled]
        prov[todo, 0] = out
        prov[todo, 1] = n_known
        return mix

    def _expert_offsets(self, start: int, stop: int, tau: float, mix: np.ndarray) -> np.ndarray:
        """The linear experts' offsets of frames ``[start, stop)`` on their mixtures ``mix`` (the offline
        Converter's: frames without AUs read speech's experts), window-major beside the lip shape's (or zeros)."""
        assert self._experts is not None
        off = self._off.get(start, stop).copy()
        todo = np.flatnonzero(self._off_ok.get(start, stop)[:, 0] == 0)
        if todo.size:
            xm, m = self._xm.get(start, stop)[todo], mix[todo]
            pairs = [(self._experts, self._speech_experts)]
            if self._shape_experts is not None:
                pairs.append((self._shape_experts, self._speech_shape_experts))
            if not self.use_au:
                parts = [mode_offsets(own, None, xm, m) for own, _ in pairs]
            else:  # the offline rule: speech's experts where a frame has no AUs
                au_dyn, valid, _ = self._au_features(start + todo, tau)
                x = np.concatenate([xm[valid], au_dyn[valid]], axis=1) if self.mode == "speech+au" else au_dyn[valid]
                parts = [mode_offsets(own, speech, x, m, ~valid, xm[~valid]) for own, speech in pairs]
            off[todo] = np.concatenate(parts, axis=1)
            keep = todo[self._mix.get(start, stop)[todo, 0] >= 0]  # a settled mixture: its inputs are final
            self._off.get(start, stop)[keep] = off[keep]
            self._off_ok.get(start, stop)[keep] = 1
        if self._n_shape:
            n_win = len(self._lips_spec.windows)
            lips, shape = off[:, : self._lips_off_width], off[:, self._lips_off_width :]
            if shape.shape[1] == 0:
                shape = np.zeros((len(off), self._n_shape * n_win))
            off = side_by_side(lips, shape, n_win)
        return off

    def _au_features(self, frames: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normalised AUs with dynamics of ``frames`` (sorted), their valid masks and whether they are settled."""
        assert self._au_sums is not None
        r = self._au_reach
        lo, hi = int(frames[0]) - r, int(frames[-1]) + r + 1
        idx = np.arange(lo, hi)
        n_known = self._clock.n_known(tau)
        end = self._n_total if self._n_total is not None else np.inf
        outside = (idx < 0) | (idx >= end)
        # beyond the stream's edges: the edge frame repeated, or zero (the model's rule, as offline)
        at = np.clip(idx, 0, end - 1) if self._edges == "replicate" else idx
        au, valid = self._clock.values(at / self.rate, n_known)
        stat = self.model.normalize("au", au)
        # frames without a face read as the normalised mean, as the offline preparation blanks them
        # (avlips.model.inputs): they carry nothing into their neighbours' deltas; their own posteriors use speech
        stat[~valid] = 0.0
        if self._edges == "zero":
            stat[outside] = 0.0
        dyn = self._au_sums(stat)
        sel = frames - lo
        settled_t = self._clock.settled_time(n_known)
        settled = (frames + r) / self.rate <= settled_t + 1e-9
        if self._n_total is not None:
            settled[:] = True
        return dyn[sel], valid[sel], settled

    def _emit(self, start: int, stop: int, tau: float) -> None:
        """Solve the MLPG windows of output frames ``[start, stop)`` and queue their frames."""
        P, F = self.past, self.lookahead
        L = P + 1 + F
        end = self._n_total if self._n_total is not None else self._n_feat
        lo_f, hi_f = max(0, start - P), min(end, stop + F)  # the frames the windows touch
        t = np.arange(start, stop)
        starts = t - P - lo_f  # window position 0 of output t, as an index into mix (negative: before the stream)
        lo = np.maximum(0, -starts)
        hi = np.minimum(L, hi_f - lo_f - starts)
        # positions outside [lo, hi) (before the stream's start, after its end) are padding the kernel never reads
        if self.converter == "neural":
            mean, net = self._predictions(lo_f, hi_f, tau)
            if self._use_mlpg:
                prec = self._prec_of[net]
                y = self._mlpg.solve_frames(prec, prec * mean, starts, L, lo, hi, P)
            else:
                y = mean[t - lo_f, : self._lips_spec.static_dim + self._n_shape].copy()
        else:
            mix = self._mixtures(lo_f, hi_f, tau).astype(np.int64, copy=False)
            if self._experts is None:
                y = self._mlpg.solve_unchecked(mix, starts, L, lo, hi, P)
            else:  # per-frame means: the mixture's plus its expert's offset, as offline
                prec = self._mlpg.prec[mix]
                prec_mean = self._mlpg.prec_mean[mix] + prec * self._expert_offsets(lo_f, hi_f, tau, mix)
                y = self._mlpg.solve_frames(prec, prec_mean, starts, L, lo, hi, P)
        k = self._lips_spec.static_dim
        check_plausible(self.model, y[:, :k], y[:, k:] if self._n_shape else None)  # a damaged model, named
        self._out_t.append(t / self.rate)
        self._out_y.append(y[:, :k])
        if self._n_shape:
            self._out_shape.append(y[:, k:])
        if self.use_au:
            au, valid = self._clock.values(t / self.rate, self._clock.n_known(tau))
            self._out_au.append(au)
            self._out_valid.append(valid)
        self._next_out = stop
        self.frames_out = stop
        self._forget()

    # ---------------------------------------------------------------------------------- the neural converter
    def _predictions(self, start: int, stop: int, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """The network's means ``(n, n_outputs)`` of frames ``[start, stop)`` from what is known at ``tau``, and
        which network made each (0: the mode's, 1: speech, where the frame has no AUs); settled ones are cached.

        A speech frame's prediction is settled once it is made (its inputs up to ``t + reach`` are in before it is
        needed). With AUs it is settled once the AUs of its whole input window are (:meth:`AuClock.settled_time`);
        until then it is kept with the number of AU frames it was made from, and remade when more are known.
        """
        mean = self._mean.get(start, stop)
        state = self._state.get(start, stop)
        if not self.use_au:
            todo = np.flatnonzero(state[:, 1] != _SETTLED)
            if todo.size:
                frames = start + todo
                lo, hi = self._input_span(frames)
                x = self._xs.get(lo, hi).astype(np.float32)
                mean[todo] = self._predict(self._stack(x, frames, lo), "speech")
                state[todo, 0] = 0
                state[todo, 1] = _SETTLED
            return mean, state[:, 0]
        n_known = self._clock.n_known(tau)
        key = n_known + self._au_dropped  # AU frames known, counted from the stream's start (forget drops some)
        todo = np.flatnonzero((state[:, 1] != _SETTLED) & (state[:, 1] != key))
        if todo.size:
            frames = start + todo
            lo, hi = self._input_span(frames)
            au, valid = self._clock.values(np.arange(lo, hi) / self.rate, n_known)
            au_stat = self.model.normalize("au", au)
            # frames without a face read as the normalised mean, as the offline preparation blanks them
            au_stat[~valid] = 0.0
            xm = self._xs.get(lo, hi)
            # the network's column order: the mode's streams side by side within each offset (mfcc, then au)
            x_mode = (np.concatenate([xm, au_stat], axis=1) if self.mode == "speech+au" else au_stat).astype(np.float32)
            own = valid[frames - lo]
            net = np.where(own, 0, 1)
            if own.any():
                mean[todo[own]] = self._predict(self._stack(x_mode, frames[own], lo), self.mode)
            if (~own).any():  # no AUs: the speech network (in AU mode too; the audio is always there)
                x_speech = xm.astype(np.float32)
                mean[todo[~own]] = self._predict(self._stack(x_speech, frames[~own], lo), "speech")
            last = np.minimum(frames + self._right, self._end() - 1)
            settled = last / self.rate <= self._clock.settled_time(n_known) + 1e-9
            state[todo, 0] = net
            state[todo, 1] = np.where(settled, _SETTLED, key)
        return mean, state[:, 0]

    def _end(self) -> int:
        """One past the last frame whose statics exist: the stream's length once flushed."""
        return self._n_total if self._n_total is not None else self._n_feat

    def _input_span(self, frames: np.ndarray) -> tuple[int, int]:
        """The frames ``[lo, hi)`` the input windows of ``frames`` (sorted) read, edges clamped into the stream."""
        end = self._end()
        lo = max(0, int(frames[0]) - self._net_left)
        hi = min(end, int(frames[-1]) + self._right + 1)
        return lo, hi

    def _stack(self, x: np.ndarray, frames: np.ndarray, lo: int) -> np.ndarray:
        """The network's input rows of ``frames``: ``x`` (frames ``lo, lo + 1, ...``) at each offset, the frame
        index clamped into ``[0, T - 1]`` (edges replicated, as :func:`~avlips.model.context.stack_context`)."""
        idx = np.clip(frames[:, None] + self._offsets[None, :], 0, self._end() - 1) - lo
        return x[idx].reshape(frames.size, -1)

    def _predict(self, rows: np.ndarray, mode: str) -> np.ndarray:
        """:meth:`NeuralConverter.predict_frames` in blocks of :data:`_BLOCK` rows (the last padded), one BLAS thread.

        A float32 product's rounding depends on the shape it is computed in (BLAS picks its kernels by shape), so
        every row goes through the same shape wherever it falls: the output does not depend on the chunking.
        """
        n = rows.shape[0]
        pad = (-n) % _BLOCK
        if pad:
            rows = np.concatenate([rows, np.repeat(rows[-1:], pad, axis=0)])
        out = np.empty((n + pad, self._n_out))
        with one_blas_thread():
            for b in range(0, n + pad, _BLOCK):
                # with the lip shape, its head's outputs beside the lips' (one MLPG solve), from one forward pass
                out[b : b + _BLOCK] = self._net.predict_frames(rows[b : b + _BLOCK], mode, shape=bool(self._n_shape))
        return out[:n]

    def _forget(self) -> None:
        """Drop per-frame state no later output can use (bounded memory)."""
        keep_from = max(0, self._next_out - self.past - 2)
        if self.converter == "neural":
            if keep_from - self._mean.base < 512:  # in blocks, so the copies stay cheap
                return
            self._mean.forget(keep_from)
            self._state.forget(keep_from)
            self._xs.forget(keep_from - self._net_left)  # the inputs of frames not settled yet
        else:
            if keep_from - self._xm.base < 512:
                return
            for store in (self._xm, self._mix, self._prov, self._off, self._off_ok):
                store.forget(keep_from)
        if self.use_au:
            before = (keep_from - self._au_reach - 1) / self.rate
            self._au_dropped += self._clock.forget(before)
