"""One connection's conversion: PCM (any rate) and camera frames in, ``frames`` messages out.

A :class:`Session` owns one :class:`~avlips.streaming.StreamingConverter` (and, in the AU modes, the face tracker it
makes), a streaming resampler to the model's rate and the connection's counters. It is driven from one worker thread
per connection (:mod:`avlips.serve.server`), so its methods are plain synchronous calls; it never touches the
network or a file. :class:`ServeAssets` is what every connection shares: the model, the eigenlips basis and the
avatar, prepared once when the server starts.
"""

from __future__ import annotations

import math
import os
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from avlips.errors import AvlipsError, InputShapeError
from avlips.modes import check_model_mode, uses_au
from avlips.serve.protocol import (
    KIND_AVATAR,
    OPTIONAL_FIELDS,
    AudioChunk,
    FrameLatency,
    Hello,
    Landmarks,
    Limits,
    ProtocolError,
    ServerInfo,
    VideoFrame,
    asset_message,
    basis_message,
    frames_message,
    json_message,
)
from avlips.serve.resample import StreamResampler
from avlips.streaming.converter import StreamingConverter

#: A camera that sends nothing for this long (audio time) while the lips wait for it is taken as stopped
#: (``end_video``): the lips follow speech alone from then on, instead of stalling.
VIDEO_TIMEOUT_S = 1.0
#: Seconds of audio between two ``stats`` messages.
STATS_EVERY_S = 1.0
#: The most algorithmic latency (ms from speech) the server's default converter may have: the model's default
#: converter serves when within it, else the GMM (a neural converter with the default +-300 ms input window reads 360
#: ms ahead; one trained with ``--neural-lookahead-ms 20``, 80 ms, serves). Issue 14's budget end to end is 120 ms.
LIVE_LATENCY_MS = 120.0


@dataclass(frozen=True)
class ServeSettings:
    """The server's conversion settings (the client chooses none of them: they decide its CPU and latency).

    Attributes
    ----------
    converter
        ``"gmm"`` or ``"neural"``; None: the model's default, unless its algorithmic latency exceeds
        :data:`LIVE_LATENCY_MS` and the model has the GMM, which then serves (:func:`avlips.serve.server.serve`).
    lookahead_ms, past_ms
        The streaming MLPG window (:class:`~avlips.streaming.StreamingConverter`).
    video_delay_ms
        AUs this much older than a frame's deadline, so a lips frame does not wait for a camera frame to arrive and
        be tracked (a browser camera's frames come with jitter): one period at 25 fps by default.
    limits
        What a connection may send (:class:`~avlips.serve.protocol.Limits`).
    """

    converter: str | None = None
    lookahead_ms: float = 50.0
    past_ms: float = 250.0
    video_delay_ms: float = 40.0
    limits: Limits = field(default_factory=Limits)


@dataclass
class ServeAssets:
    """What all connections share: the model and the messages sent at connect, made once."""

    model: Any
    basis: bytes
    avatar: bytes
    n_components: int
    fields: list[str]

    @classmethod
    def from_model(cls, model: Any, *, avatar: str | os.PathLike[str] | None = None) -> ServeAssets:
        """The eigenlips basis and the avatar of ``model`` (its reference face, else ``avatar`` or the built-in
        portrait), with the portrait's mouth placement tracked once.

        Raises
        ------
        ModelFormatError
            A model without an eigenlips basis.
        FaceNotFoundError, MediaError
            An avatar without a face, or one that cannot be read.
        """
        from avlips.animate import default_portrait, load_portrait, model_eigenlips, portrait_transform
        from avlips.render import RenderSettings, invert_affine, ring_mask

        eig = model_eigenlips(model)  # checked: a fitted basis of the model's crop size
        assert eig.crop_shape_ is not None and eig.components_ is not None and eig.mean_ is not None
        h, w, c = (int(v) for v in eig.crop_shape_)
        crop = (h, w, c)
        n_components = int(eig.components_.shape[0])
        basis = basis_message(eig.mean_, eig.components_, crop)
        if avatar is not None:
            portrait, source = load_portrait(avatar), str(avatar)
        elif getattr(model, "reference_face", None) is not None:
            portrait, source = np.ascontiguousarray(model.reference_face, dtype=np.uint8), "the model's face"
        else:
            portrait, source = default_portrait(), "the default portrait"
        to_crop = portrait_transform(portrait, model.feature_config, source=source)
        settings = RenderSettings()
        colour = _colour_gain(portrait, to_crop, np.asarray(eig.mean_).reshape(crop), settings, ring_mask)
        header = {
            "width": int(portrait.shape[1]),
            "height": int(portrait.shape[0]),
            "format": "png",
            "source": source,
            "crop_to_frame": invert_affine(to_crop).tolist(),
            "mask": {"inner": settings.mask_inner, "outer": settings.mask_outer},
            "colour": colour,
        }
        avatar_bytes = asset_message(KIND_AVATAR, header, _png(portrait))
        # the optional per-frame fields this model fills (see Session._optional_fields)
        target = getattr(model, "shape", None)
        fields = list(OPTIONAL_FIELDS) if target is not None and target.calibration is not None else []
        return cls(model=model, basis=basis, avatar=avatar_bytes, n_components=n_components, fields=fields)


def _png(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise AvlipsError("could not encode the avatar as PNG")
    return bytes(buf)


def _colour_gain(
    portrait: np.ndarray, to_crop: np.ndarray, mean_mouth: np.ndarray, settings: Any, ring_mask: Any
) -> dict[str, list[float]]:
    """Per-channel RGB gain and offset taking the mean mouth's skin ring to the avatar's (a still target: once).

    The offline renderer matches Lab statistics per frame (:class:`avlips.render.ColourMatch`); the page applies
    this linear RGB match to every mouth, which is what a still target with one speaker's mouths needs.
    """
    import cv2

    h, w = mean_mouth.shape[:2]
    target = cv2.warpAffine(portrait, to_crop, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    ring = ring_mask(h, w, inner=settings.ring_inner, outer=settings.ring_outer)
    src, dst = mean_mouth[ring].astype(np.float64), target[ring].astype(np.float64)
    gain = np.clip(dst.std(0) / np.maximum(src.std(0), 1e-6), 1 / settings.max_gain, settings.max_gain)
    offset = dst.mean(0) - gain * src.mean(0)
    return {"gain": gain.round(4).tolist(), "offset": offset.round(3).tolist()}


class Session:
    """One connection: its converter, resampler, counters and the messages it answers with.

    Parameters
    ----------
    assets
        The shared model and assets.
    settings
        The server's conversion settings.
    hello
        The client's hello (its sample rate, mode, camera rate, frame rate).

    Raises
    ------
    ProtocolError
        ``model``: the model cannot serve the mode asked.
    """

    def __init__(self, assets: ServeAssets, settings: ServeSettings, hello: Hello) -> None:
        model = assets.model
        try:
            check_model_mode(model.layout.names, hello.mode)
        except AvlipsError as exc:
            raise ProtocolError("model", f"the model cannot serve this session: {exc}") from None
        self._tracker: Any = None
        if uses_au(hello.mode):  # one tracker per connection (a tracker follows one face over time)
            from avlips.features.face import FaceTracker

            self._tracker = FaceTracker()
        try:
            self.converter = StreamingConverter(
                model, hello.mode, lookahead_ms=settings.lookahead_ms, past_ms=settings.past_ms,
                video_fps=hello.video_fps, video_delay_ms=settings.video_delay_ms if uses_au(hello.mode) else 0.0,
                tracker=self._tracker, converter=settings.converter,
            )  # fmt: skip
        except AvlipsError as exc:
            if self._tracker is not None:
                self._tracker.close()
            raise ProtocolError("model", f"the model cannot serve this session: {exc}") from None
        self.id = uuid.uuid4().hex[:12]
        self.hello = hello
        self.limits = settings.limits
        self.rate = int(model.feature_config.sample_rate)
        self.frame_rate = hello.frame_rate
        self._every = int(round(float(model.feature_config.frame_rate) / hello.frame_rate))
        self._resample = StreamResampler(hello.sample_rate, self.rate) if hello.sample_rate != self.rate else None
        self.info = ServerInfo(
            session=self.id, mode=hello.mode, converter=self.converter.converter, sample_rate=self.rate,
            frame_rate=self.frame_rate, n_components=assets.n_components,
            algorithmic_latency_ms=round(self.converter.algorithmic_latency * 1000.0, 3),
            lookahead_ms=self.converter.lookahead * 1000.0 / self.converter.rate,
            resampler_ms=round(self._resampler_delay_ms(), 3), limits=self.limits.to_dict(), fields=assets.fields,
        )  # fmt: skip
        self._target = model.shape if assets.fields and self.converter.shape_target is not None else None
        if self._target is not None:
            from avlips.blendshapes import ARKIT_MOUTH_NAMES
            from avlips.visemes import OCULUS_VISEMES

            self.info.arkit_names, self.info.viseme_names = list(ARKIT_MOUTH_NAMES), list(OCULUS_VISEMES)
        else:
            self.info.fields = []
        self.audio_in = 0  # samples at the client's rate
        self.audio_out = 0  # samples at the model's rate pushed into the converter
        self.frames_sent = 0
        self._seq = 0
        self._video_last = -math.inf
        self._video_ended = not uses_au(hello.mode)  # no more frames are taken (tracking side)
        self._converter_video_ended = self._video_ended  # the converter was told (conversion side)
        self._cpu_tracking = 0.0
        self._cpu = 0.0
        self._stats_at = STATS_EVERY_S
        self._stats_cpu = 0.0
        self._stats_wall = time.perf_counter()
        self._closed = False
        self.queued_s = 0.0  # audio received and not yet converted (kept by the server's connection)
        self.video_dropped = 0  # camera frames dropped while the tracker was busy (kept by the server)

    def _resampler_delay_ms(self) -> float:
        """The resampler's fixed delay (0 when the client sends at the model's rate)."""
        return 0.0 if self._resample is None else self._resample.delay_s * 1000.0

    # ----------------------------------------------------------------------------------------------- input
    def warm_up(self) -> None:
        """Compile and load what the first frames would wait for (``live``'s warm-up: the MFCC filters, the MLPG
        kernel; in the AU modes the face tracker's graph), in the connection's thread, before ``ready``."""
        from avlips.streaming.live import warm_up

        if self._tracker is not None:
            blank = np.zeros((64, 64, 3), dtype=np.uint8)
            warm_up(self.converter.model, self.hello.mode, self._tracker, blank, converter=self.converter.converter)
        else:
            warm_up(self.converter.model, "speech", converter=self.converter.converter)

    @property
    def audio_seconds(self) -> float:
        """Seconds of audio received."""
        return self.audio_in / self.hello.sample_rate

    def audio(self, chunk: AudioChunk, received: float) -> list[str]:
        """Convert an audio chunk; the ``frames`` (and ``stats``, ``note``) messages it releases."""
        c0 = time.thread_time()
        out: list[str] = []
        x = chunk.samples
        self.audio_in += x.size
        y = self._resample(x) if self._resample is not None else x
        self.audio_out += y.size
        waited = self.audio_out / self.rate - max(self._video_last, 0.0)
        if not self._converter_video_ended and waited > VIDEO_TIMEOUT_S:
            self.end_video()
            out.append(json_message("note", message=f"no camera frame for {VIDEO_TIMEOUT_S:g} s: the lips follow "
                                    "speech alone from here"))  # fmt: skip
        self._push(lambda: self.converter.push_audio(y))
        frames = self._frames(chunk.seq, chunk.capture_ms, received)
        if frames:
            out.insert(0, frames)
        self._cpu += time.thread_time() - c0
        if self.audio_seconds >= self._stats_at:
            out.append(self.stats())
            self._stats_at += STATS_EVERY_S
        return out

    def track(self, frame: VideoFrame) -> Landmarks | None:
        """Decode a camera frame (JPEG) and track the face in it: its landmarks, for :meth:`landmarks` (None after
        ``end_video``). The server runs this in a thread of its own, so tracking never holds up the audio."""
        import cv2

        if self._video_ended:
            return None  # after end_video (or the camera timeout): frames are ignored, not an error
        self._check_video_time(frame.t)
        self._video_last = frame.t
        c0 = time.thread_time()
        bgr = cv2.imdecode(np.frombuffer(frame.jpeg, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ProtocolError("bad_message", f"video {frame.seq}: the JPEG cannot be decoded")
        if bgr.shape[1] != frame.width or bgr.shape[0] != frame.height:
            raise ProtocolError("bad_message", f"video {frame.seq}: the JPEG's header and image disagree")
        assert self._tracker is not None
        points = self._tracker.process(np.ascontiguousarray(bgr[:, :, ::-1]))
        self._cpu_tracking += time.thread_time() - c0
        return Landmarks(seq=frame.seq, t=frame.t, points=None if points is None else np.asarray(points, float))

    def video(self, frame: VideoFrame, received: float) -> list[str]:
        """Track the face in a camera frame and add its AUs (:meth:`track`, then :meth:`landmarks`)."""
        marks = self.track(frame)
        return [] if marks is None else self.landmarks(marks, received, checked=True)

    def landmarks(self, marks: Landmarks | None, received: float, *, checked: bool = False) -> list[str]:
        """Add a frame of face landmarks (tracked by the client, or by :meth:`track`: ``checked``)."""
        if marks is None or self._converter_video_ended:
            return []
        if not checked:
            if self._video_ended:
                return []
            self._check_video_time(marks.t)
            self._video_last = marks.t
        self._push(lambda: self.converter.push_landmarks(marks.points, marks.t))
        msg = self._frames(marks.seq, math.nan, received)
        return [msg] if msg else []

    def end_video(self) -> list[str]:
        """No more camera frames."""
        self._video_ended = True
        if not self._converter_video_ended:
            self._converter_video_ended = True
            self._push(self.converter.end_video)
        return []

    def end(self, received: float) -> list[str]:
        """The audio has ended: the last frames, the final stats, then ``end``."""
        if self._resample is not None:
            y = self._resample(np.zeros(0, np.float32), last=True)
            self._push(lambda: self.converter.push_audio(y))
        self._push(self.converter.flush)
        out = [m for m in (self._frames(-1, math.nan, received),) if m]
        out.append(self.stats())
        out.append(json_message("end", frames=self.frames_sent))
        return out

    def stats(self) -> str:
        """A ``stats`` message: the connection's CPU time and share of a core since the last one."""
        now = time.perf_counter()
        cpu = self._cpu + self._cpu_tracking
        share = (cpu - self._stats_cpu) / max(now - self._stats_wall, 1e-6)
        self._stats_cpu, self._stats_wall = cpu, now
        return json_message(
            "stats", audio_s=round(self.audio_seconds, 3), frames=self.frames_sent, cpu_s=round(cpu, 4),
            tracking_cpu_s=round(self._cpu_tracking, 4), video_dropped=self.video_dropped,
            cpu_share=round(share, 4), queue_s=round(max(self.queued_s, 0.0), 4),
        )  # fmt: skip

    def close(self) -> None:
        """Release the converter and the face tracker."""
        if not self._closed:
            self._closed = True
            self.converter.close()
            if self._tracker is not None:
                self._tracker.close()

    # ------------------------------------------------------------------------------------------- internals
    def _check_video_time(self, t: float) -> None:
        if t <= self._video_last:
            raise ProtocolError("bad_message", f"video frame times must increase: {t} after {self._video_last}")
        ahead = t - self.audio_out / self.rate
        if ahead > self.limits.max_audio_ahead_s:
            raise ProtocolError("bad_message", f"video frame at {t:.3f} s is {ahead:.2f} s ahead of the audio received")

    def _push(self, call: Any) -> None:
        try:
            call()
        except InputShapeError as exc:
            raise ProtocolError("bad_message", str(exc)) from None

    def _frames(self, seq: int, capture_ms: float, received: float) -> str | None:
        """The frames the converter has output since the last call, as one message (None when there are none)."""
        t, y, au, _, shape = self.converter.pull_all()
        if t.size and self._every > 1:
            keep = np.rint(t * self.converter.rate).astype(np.int64) % self._every == 0
            t, y = t[keep], y[keep]
            au = au[keep] if au is not None else None
            shape = shape[keep] if shape is not None else None
        if not t.size:
            return None
        latency = FrameLatency(
            algorithmic_ms=self.info.algorithmic_latency_ms, resampler_ms=self.info.resampler_ms,
            processing_ms=(time.perf_counter() - received) * 1000.0, input_seq=seq,
            input_end=round(self.audio_seconds, 6), capture_ms=capture_ms if math.isfinite(capture_ms) else None,
        )  # fmt: skip
        self.frames_sent += int(t.size)
        self._seq += 1
        return frames_message(self._seq, t, y, latency, au=au, extra=self._optional_fields(shape))

    def _optional_fields(self, shape: np.ndarray | None) -> dict[str, Any]:
        """The optional per-frame fields (:data:`~avlips.serve.protocol.OPTIONAL_FIELDS`) of frames with the
        lip-shape coefficients ``shape`` (k, n_shape), where the model has the target and its calibration: ARKit
        weights, viseme weights and the AUs of the shape (:func:`avlips.avatar.frame_fields`); else none."""
        if self._target is None or shape is None:
            return {}
        from avlips.avatar import frame_fields

        return frame_fields(self._target, shape)
