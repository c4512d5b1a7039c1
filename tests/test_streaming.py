"""Streaming conversion: each incremental piece equals its offline counterpart, and the whole converter tends to
the offline conversion as its look-ahead grows, whatever the chunking, in bounded memory."""

from __future__ import annotations

import dataclasses
import json
import tracemalloc
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from avlips.errors import InputShapeError, ModelFormatError
from avlips.features.audio import mfcc
from avlips.features.config import FeatureConfig
from avlips.media import Audio
from avlips.model.convert import Converter
from avlips.model.gmm import JointGMM
from avlips.model.inputs import Preparation, model_input_streams
from avlips.model.mlpg import mlpg
from avlips.streaming import (
    AuClock,
    MfccParams,
    StreamingConverter,
    StreamingFaceAU,
    StreamingMFCC,
    StreamingWindows,
    WindowedMLPG,
    mlpg_windows,
)
from avlips.streams import (
    STATIC_DELTA,
    STATIC_DELTA_DELTA2,
    JointLayout,
    apply_windows,
    default_streams,
    on_screen,
    resample_to_times,
)

CONFIG = FeatureConfig()
RATE = CONFIG.sample_rate


def _speech_like(seconds: float, seed: int = 0) -> np.ndarray:
    """Noise bursts with pauses (one of digital silence), float32 like decoded audio."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    env = np.abs(np.sin(np.arange(n) * 2 * np.pi * 3.1 / RATE)) ** 3
    x = rng.standard_normal(n) * 0.2 * env
    x[n // 3 : n // 3 + 2000] = 0.0
    return x.astype(np.float32)


def _chunks(n: int, sizes: list[int]) -> list[slice]:
    out, i, k = [], 0, 0
    while i < n:
        step = sizes[k % len(sizes)]
        out.append(slice(i, i + step))
        i += step
        k += 1
    return out


# --------------------------------------------------------------------------------------------------- MFCC


@pytest.mark.parametrize("sizes", [[1, 3, 7], [160], [441, 1000], [10**6]])
def test_incremental_mfcc_equals_offline_frame_for_frame(sizes: list[int]) -> None:
    x = _speech_like(1.3)
    ref = mfcc(Audio(x, RATE), CONFIG)
    s = StreamingMFCC(MfccParams.from_config(CONFIG))
    parts = [s.push(x[sl]) for sl in _chunks(x.size, sizes)]
    parts.append(s.flush())
    out = np.concatenate(parts)
    assert out.shape == ref.shape == (1 + x.size // CONFIG.hop_length, CONFIG.n_mfcc)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9 * np.abs(ref).max())


def test_incremental_mfcc_follows_other_settings_and_rejects_another_window() -> None:
    config = FeatureConfig(sample_rate=22050, window_ms=25.0, hop_ms=10.0, n_mels=26, fmin=60.0, fmax=7600.0)
    x = _speech_like(0.7)
    ref = mfcc(Audio(x, config.sample_rate), config)
    s = StreamingMFCC(MfccParams.from_config(config))
    out = np.concatenate([s.push(x[:1234]), s.push(x[1234:]), s.flush()])
    assert out.shape == ref.shape
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9 * np.abs(ref).max())
    with pytest.raises(InputShapeError, match="Hann"):
        StreamingMFCC(dataclasses.replace(MfccParams.from_config(config), window="hamming"))


def test_incremental_mfcc_emits_a_frame_as_soon_as_its_window_is_in() -> None:
    s = StreamingMFCC(MfccParams.from_config(CONFIG))
    half = s.lookahead_samples  # 160 samples = 10 ms at 16 kHz
    assert half == CONFIG.win_length // 2
    assert s.push(np.zeros(half - 1, dtype=np.float32)).shape[0] == 0
    assert s.push(np.zeros(1, dtype=np.float32)).shape[0] == 1  # frame 0 needs samples [-160, 160)
    assert s.push(np.zeros(CONFIG.hop_length, dtype=np.float32)).shape[0] == 1


def test_incremental_mfcc_rejects_bad_chunks() -> None:
    s = StreamingMFCC(MfccParams.from_config(CONFIG))
    with pytest.raises(InputShapeError):
        s.push(np.zeros((10, 2)))
    with pytest.raises(InputShapeError):
        s.push(np.array([0.0, np.nan]))
    s.flush()
    with pytest.raises(InputShapeError):
        s.push(np.zeros(3))


# ------------------------------------------------------------------------------------------------- deltas


@pytest.mark.parametrize("windows", [STATIC_DELTA, STATIC_DELTA_DELTA2])
@pytest.mark.parametrize("sizes", [[1], [2, 5], [50]])
def test_streaming_windows_equal_apply_windows(windows: Any, sizes: list[int]) -> None:
    x = np.random.default_rng(1).standard_normal((37, 5))
    w = StreamingWindows(windows, 5)
    parts = [w.push(x[sl]) for sl in _chunks(x.shape[0], sizes)]
    parts.append(w.flush())
    np.testing.assert_allclose(np.concatenate(parts), apply_windows(x, windows), rtol=0, atol=1e-13)


# --------------------------------------------------------------------------------------------------- MLPG


@pytest.mark.parametrize("windows", [STATIC_DELTA, STATIC_DELTA_DELTA2])
def test_one_window_over_the_stream_is_the_offline_mlpg(windows: Any) -> None:
    rng = np.random.default_rng(2)
    T, D = 41, 3
    mean = rng.standard_normal((T, D * len(windows)))
    var = rng.uniform(0.05, 2.0, mean.shape)
    ref = mlpg(mean, var, windows)
    np.testing.assert_allclose(mlpg_windows(mean[None], var[None], windows)[0], ref, rtol=0, atol=1e-12)
    # padding around the real frames changes nothing
    pm, pv = np.zeros((1, T + 9, mean.shape[1])), np.ones((1, T + 9, mean.shape[1]))
    pm[0, 4 : 4 + T], pv[0, 4 : 4 + T] = mean, var
    out = mlpg_windows(pm, pv, windows, lo=np.array([4]), hi=np.array([4 + T]))[0]
    np.testing.assert_allclose(out[4 : 4 + T], ref, rtol=0, atol=1e-12)
    assert np.all(out[:4] == 0) and np.all(out[4 + T :] == 0)


def test_windowed_mlpg_tends_to_the_offline_solution_as_the_window_grows() -> None:
    rng = np.random.default_rng(3)
    M, T, D = 6, 400, 4
    means = rng.standard_normal((M, 2 * D))
    var = np.concatenate([rng.uniform(0.5, 1.0, (M, D)), rng.uniform(0.002, 0.01, (M, D))], axis=1)
    mix = rng.integers(0, M, T)
    ref = mlpg(means[mix], var[mix], STATIC_DELTA)
    solver = WindowedMLPG(STATIC_DELTA, means, var)
    t = np.arange(150, 250)
    errors = []
    for half in (1, 4, 16, 64, 150):
        L = 2 * half + 1
        y = solver.solve(mix, t - half, L, np.zeros(t.size, int), np.full(t.size, L), half)
        errors.append(float(np.sqrt(np.mean((y - ref[t]) ** 2))))
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors
    assert errors[-1] < 1e-4 * np.sqrt(np.mean(ref**2)) < errors[0]


# ----------------------------------------------------------------------------------------------- the AUs


def _face(rng: np.random.Generator) -> np.ndarray:
    """A face-like cloud of 468 landmarks (pixels), with the points the lip measures use where a face has them."""
    from avlips.features import action_units as au

    pts = np.column_stack([rng.uniform(100, 260, 468), rng.uniform(60, 260, 468), rng.uniform(-20, 20, 468)])
    pts[au.SUBNASALE] = (180, 190, 0)
    pts[au.UPPER_LIP_OUTER] = (180, 205, 0)
    pts[au.UPPER_LIP_INNER] = (180, 210, 0)
    pts[au.LOWER_LIP_INNER] = (180, 212, 0)
    pts[au.MOUTH_CORNER_RIGHT] = (155, 212, 0)
    pts[au.MOUTH_CORNER_LEFT] = (205, 212, 0)
    return pts


def _talking(n: int, seed: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks of a face moving its head and opening its jaw, with short and long runs without a face."""
    from avlips.features import action_units as au

    rng = np.random.default_rng(seed)
    base = _face(rng)
    pts = np.repeat(base[None], n, axis=0)
    k = np.arange(n)
    pts[:, au.LOWER_LIP_INNER, 1] += 8 * np.abs(np.sin(k / 3.0))
    pts[:, au.MOUTH_CORNER_LEFT, 0] += 3 * np.sin(k / 5.0)
    ang = 0.05 * np.sin(k / 7.0)
    c, s = np.cos(ang), np.sin(ang)
    centre = base.mean(axis=0)
    x, y = pts[..., 0] - centre[0], pts[..., 1] - centre[1]
    pts[..., 0] = centre[0] + c[:, None] * x - s[:, None] * y + 2 * np.sin(k / 4.0)[:, None]
    pts[..., 1] = centre[1] + s[:, None] * x + c[:, None] * y
    pts += rng.normal(0, 0.05, pts.shape)
    for a, b in ((3, 4), (20, 23), (30, 37), (n - 2, n)):  # a lost first-frames run, short gaps, a long one, the end
        pts[a:b] = np.nan
    times = 0.013 + k * 0.04
    return pts, times


def test_face_au_stage_gives_the_offline_aus_and_validity() -> None:
    from avlips.features.action_units import action_units, neutral_shape
    from avlips.features.face import track_from_landmarks

    pts, times = _talking(50)
    track = track_from_landmarks(pts, times=times, max_gap=CONFIG.max_gap)
    ref = action_units(track, neutral_shape(track, CONFIG.neutral_frames))
    stage = StreamingFaceAU(neutral_frames=CONFIG.neutral_frames, max_gap=CONFIG.max_gap)
    got: list[tuple[float, np.ndarray | None]] = []
    for p, t in zip(pts, times, strict=True):
        got += stage.push_landmarks(None if np.isnan(p).any() else p, t)
        assert len(got) <= np.searchsorted(times, t, side="right")  # never ahead of the video
    got += stage.end()
    assert [t for t, _ in got] == list(times)
    valid = np.array([a is not None for _, a in got])
    np.testing.assert_array_equal(valid, track.valid)
    out = np.array([a if a is not None else np.zeros(4) for _, a in got])
    np.testing.assert_allclose(out[valid], ref[valid], rtol=0, atol=1e-10)


def test_landmarks_that_span_no_face_are_no_face() -> None:
    """A tracker's placeholder (all zeros, one point repeated, a line) cannot be aligned: it counts as a frame
    without a face, as NaN does, rather than failing the session in the SVD of the alignment."""
    pts, times = _talking(30)
    kinds = [np.zeros((468, 3)), np.full((468, 3), 7.0), np.stack([np.arange(468.0)] * 3, axis=1)]
    flat = {k: kinds[k % 3] for k in range(12, 12 + CONFIG.max_gap + 2)}  # a run too long to interpolate over
    stage = StreamingFaceAU(neutral_frames=CONFIG.neutral_frames, max_gap=CONFIG.max_gap)
    got: list[tuple[float, np.ndarray | None]] = []
    for k, (p, t) in enumerate(zip(pts, times, strict=True)):
        got += stage.push_landmarks(flat.get(k, p), t)
    got += stage.end()
    assert [t for t, _ in got] == list(times)
    assert all(got[k][1] is None for k in flat) and not np.isnan(pts[list(flat)]).any()  # real faces replaced
    assert sum(a is not None for _, a in got) > len(times) // 2  # the others still give AUs


def test_face_au_stage_without_enough_faces_gives_no_aus() -> None:
    pts, times = _talking(12)
    pts[2:] = np.nan  # the face is seen twice, then never again: no neutral shape can be made
    stage = StreamingFaceAU()
    got: list[tuple[float, np.ndarray | None]] = []
    for p, t in zip(pts, times, strict=True):
        got += stage.push_landmarks(None if np.isnan(p).any() else p, t)
    assert got == []  # held back while the canonical face could still be made
    got += stage.end()
    assert [t for t, _ in got] == list(times) and all(a is None for _, a in got)


def test_au_clock_is_the_offline_resampling_of_the_frames_known() -> None:
    rng = np.random.default_rng(5)
    vt = 0.013 + np.arange(30) * 0.04
    au = rng.standard_normal((30, 4))
    valid = rng.random(30) > 0.25
    clock = AuClock()
    for t, a, v in zip(vt, au, valid, strict=True):
        clock.push(t, a if v else None)
    times = np.arange(300) / 200.0
    raw = np.where(valid[:, None], au, 0.0)  # action_units gives 0 where there is no face
    values, ok = clock.values(times)
    np.testing.assert_allclose(values, resample_to_times(raw, vt, times), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(ok, np.interp(times, vt, (~valid).astype(float)) == 0.0)
    # from the first 10 frames only: held after the last of them
    values10, _ = clock.values(times, 10)
    np.testing.assert_allclose(values10, resample_to_times(raw[:10], vt[:10], times), rtol=0, atol=1e-15)
    with pytest.raises(InputShapeError):
        clock.push(vt[-1], au[0])


# ---------------------------------------------------------------------------------------- the converter


def standin_gmm(layout: JointLayout, rng: np.random.Generator, *, mixtures: int = 8, n: int = 2000) -> JointGMM:
    """A diagonal joint GMM fitted on frames where lips (20 statics and their Δ), MFCC and AUs share a latent."""
    z = rng.standard_normal((n, 3))
    dm, da = layout.spec("mfcc").dim, layout.spec("au").dim
    blocks = {
        "mfcc": np.tanh(z @ rng.standard_normal((3, dm))) + 0.3 * rng.standard_normal((n, dm)),
        "au": z @ rng.standard_normal((3, da)) + 0.3 * rng.standard_normal((n, da)),
        "lips": np.concatenate([z @ rng.standard_normal((3, 20)), 0.05 * rng.standard_normal((n, 20))], axis=1),
    }
    return JointGMM(mixtures, layout=layout, max_iter=10, random_state=0).fit(layout.stack(blocks))


@pytest.fixture(scope="module")
def standin_model() -> SimpleNamespace:
    """A LipsModel stand-in: a diagonal joint GMM fitted on frames where lips, MFCC and AUs are related."""
    layout = JointLayout(default_streams())
    gmm = standin_gmm(layout, np.random.default_rng(6))
    normalization = {"mfcc": (np.full(13, -20.0), np.full(13, 40.0)), "au": (np.zeros(4), np.full(4, 0.5))}

    def normalize(stream: str, x: np.ndarray) -> np.ndarray:
        mean, std = normalization[stream]
        return (np.asarray(x, dtype=np.float64) - mean) / std

    return SimpleNamespace(
        feature_config=CONFIG,
        layout=layout,
        gmm=gmm,
        stream_weights={},
        normalization=normalization,
        normalize=normalize,
        preparation=Preparation(),
    )


def _offline_statics(model: Any, x: np.ndarray, au: Any = None) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """The raw input statics of the audio (and the AU frames) that _stream plays, on the MFCC clock, as animate puts
    them there, with the frames that have no AUs."""
    cep = mfcc(Audio(x, RATE), CONFIG)
    statics = {"mfcc": cep}
    missing = None
    if au is not None:
        vt, values, valid = au
        times = np.arange(cep.shape[0]) / CONFIG.frame_rate
        kind = model.preparation.interpolation
        statics["au"] = resample_to_times(np.where(valid[:, None], values, 0.0), vt, times, kind=kind, valid=valid)
        # no face beyond the video's frames on screen (its frame period: the converter's default 25 fps)
        missing = (np.interp(times, vt, (~valid).astype(float)) > 0) | ~on_screen(times, vt, 0.04)
    return statics, missing


def _offline(model: Any, x: np.ndarray, mode: str = "speech", au: Any = None) -> np.ndarray:
    """The offline conversion of animate.convert_lips: MFCC, AUs on its clock, model_input_streams, Converter."""
    statics, missing = _offline_statics(model, x, au)
    return Converter(model, mode=mode).convert(model_input_streams(model, statics, au_missing=missing), missing)


def _stream(conv: StreamingConverter, x: np.ndarray, sizes: list[int], au: Any = None) -> np.ndarray:
    """Play audio (and AU frames, each when the audio reaches its time) through ``conv``; all frames out."""
    ys, ts, k = [], [], 0
    for sl in _chunks(x.size, sizes):
        conv.push_audio(x[sl])
        if au is not None:
            vt, values, valid = au
            while k < vt.size and vt[k] <= min(sl.stop, x.size) / RATE:
                conv.push_au(values[k] if valid[k] else None, vt[k])
                k += 1
        t, y = conv.pull()
        ts.append(t)
        ys.append(y)
    conv.flush()
    t, y = conv.pull()
    times = np.concatenate([*ts, t])
    np.testing.assert_allclose(times, np.arange(times.size) / CONFIG.frame_rate)
    return np.concatenate([*ys, y])


def _aus(seconds: float, seed: int = 7) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    vt = np.arange(0.0, seconds, 0.04)
    values = np.cumsum(rng.normal(0, 0.2, (vt.size, 4)), axis=0)
    valid = np.ones(vt.size, dtype=bool)
    valid[10:14] = False  # face lost for 160 ms
    valid[30:31] = False
    return vt, values, valid


@pytest.fixture(scope="module")
def context_model(standin_model: SimpleNamespace) -> SimpleNamespace:
    """The stand-in with a speech context: MFCC frames at -40..+40 ms stacked and projected onto 6 dimensions."""
    from avlips.model.context import SpeechContext
    from avlips.streams import STATIC_WINDOW, StreamSpec

    rng = np.random.default_rng(8)
    ctx = SpeechContext((-8, 0, 8), rng.standard_normal((13 * 3, 6)) / 6)
    streams = (StreamSpec("mfcc", 6, (STATIC_WINDOW,)), *standin_model.layout.streams[1:])
    layout = JointLayout(streams)
    gmm = standin_gmm(layout, rng)
    return SimpleNamespace(**{**vars(standin_model), "layout": layout, "gmm": gmm, "context": {"mfcc": ctx}})


@pytest.mark.parametrize("mode", ["speech", "speech+au"])
def test_streaming_with_a_speech_context_equals_offline_and_waits_for_it(
    context_model: SimpleNamespace, mode: str
) -> None:
    x = _speech_like(1.5)
    au = _aus(1.5) if mode != "speech" else None
    conv = StreamingConverter(context_model, mode, lookahead_ms=2000, past_ms=2000)
    out = _stream(conv, x, [160, 37], au)
    np.testing.assert_allclose(out, _offline(context_model, x, mode, au), rtol=0, atol=1e-9)
    # the context's 40 ms of future come on top of the look-ahead
    plain = StreamingConverter(_without_context(context_model), "speech", lookahead_ms=50)
    assert StreamingConverter(context_model, "speech", lookahead_ms=50).algorithmic_latency == pytest.approx(
        plain.algorithmic_latency + 0.040
    )


def _without_context(model: SimpleNamespace) -> SimpleNamespace:
    return SimpleNamespace(**{k: v for k, v in vars(model).items() if k != "context"})


def test_streaming_equals_offline_with_a_look_ahead_over_the_whole_stream(standin_model: SimpleNamespace) -> None:
    x = _speech_like(1.5)
    conv = StreamingConverter(standin_model, "speech", lookahead_ms=2000, past_ms=2000)
    np.testing.assert_allclose(_stream(conv, x, [160]), _offline(standin_model, x), rtol=0, atol=1e-9)


@pytest.mark.parametrize("mode", ["au", "speech+au"])
def test_streaming_with_aus_equals_offline_with_a_long_look_ahead(standin_model: SimpleNamespace, mode: str) -> None:
    x = _speech_like(1.5)
    au = _aus(1.5)
    conv = StreamingConverter(standin_model, mode, lookahead_ms=2000, past_ms=2000)
    np.testing.assert_allclose(_stream(conv, x, [160], au), _offline(standin_model, x, mode, au), rtol=0, atol=1e-9)


@pytest.fixture(scope="module")
def experts_model(standin_model: SimpleNamespace) -> SimpleNamespace:
    """The stand-in with linear experts in every mode (avlips.model.experts), small random weights."""
    from avlips.model.experts import LinearExperts

    rng = np.random.default_rng(12)
    experts = {
        mode: LinearExperts(0.05 * rng.standard_normal((8, dx, 40)), 0.1 * rng.standard_normal((8, 40)))
        for mode, dx in (("speech", 39), ("au", 12), ("speech+au", 51))
    }
    return SimpleNamespace(**{**vars(standin_model), "experts": experts})


@pytest.mark.parametrize("mode", ["speech", "au", "speech+au"])
def test_streaming_with_linear_experts_equals_offline(
    experts_model: SimpleNamespace, standin_model: SimpleNamespace, mode: str
) -> None:
    x = _speech_like(1.5)
    au = _aus(1.5) if mode != "speech" else None  # with face losses: speech's experts serve those frames
    out = _stream(StreamingConverter(experts_model, mode, lookahead_ms=2000, past_ms=2000), x, [160, 37], au)
    np.testing.assert_allclose(out, _offline(experts_model, x, mode, au), rtol=0, atol=1e-9)
    assert np.abs(out - _offline(standin_model, x, mode, au)).max() > 1e-3  # the experts move the trajectory


@pytest.mark.parametrize("mode", ["speech", "speech+au"])
def test_streaming_with_linear_experts_at_a_short_look_ahead_does_not_depend_on_the_chunks(
    experts_model: SimpleNamespace, mode: str
) -> None:
    x = _speech_like(1.2)
    au = _aus(1.2) if mode != "speech" else None  # offsets kept per frame only once its mixture is settled
    results = [
        _stream(StreamingConverter(experts_model, mode, lookahead_ms=30, past_ms=100), x, sizes, au)
        for sizes in ([160], [37, 1000, 5], [x.size])
    ]
    for r in results[1:]:
        np.testing.assert_allclose(r, results[0], rtol=0, atol=1e-10)


@pytest.mark.parametrize("mode", ["speech", "speech+au"])
def test_chunk_size_does_not_change_the_result(standin_model: SimpleNamespace, mode: str) -> None:
    x = _speech_like(1.2)
    au = _aus(1.2) if mode != "speech" else None
    results = [
        _stream(StreamingConverter(standin_model, mode, lookahead_ms=30, past_ms=100), x, sizes, au)
        for sizes in ([160], [37, 1000, 5], [x.size])
    ]
    for other in results[1:]:
        np.testing.assert_allclose(other, results[0], rtol=0, atol=1e-10)


def test_older_aus_by_a_video_delay_are_still_deterministic_and_exact_at_a_long_look_ahead(
    standin_model: SimpleNamespace,
) -> None:
    x = _speech_like(1.2)
    au = _aus(1.2)
    ref = _offline(standin_model, x, "speech+au", au)
    long = StreamingConverter(standin_model, "speech+au", lookahead_ms=2000, past_ms=2000, video_delay_ms=40)
    np.testing.assert_allclose(_stream(long, x, [160], au), ref, rtol=0, atol=1e-9)
    short = [
        _stream(StreamingConverter(standin_model, "speech+au", lookahead_ms=30, video_delay_ms=40), x, sizes, au)
        for sizes in ([160], [37, 1000, 5])
    ]
    np.testing.assert_allclose(short[1], short[0], rtol=0, atol=1e-10)
    undelayed = _stream(StreamingConverter(standin_model, "speech+au", lookahead_ms=30), x, [160], au)
    assert np.abs(undelayed - short[0]).max() > 1e-6  # the delay does change which AUs are used


def test_a_video_delay_longer_than_the_look_ahead_holds_the_latest_aus(standin_model: SimpleNamespace) -> None:
    """Frames past the video frames known by their deadline hold the latest AUs while the video goes on (the delay
    asks for older AUs, not for none); only after the video has ended are frames beyond it without a face."""
    x = _speech_like(1.2)
    vt, values, valid = _aus(1.2)
    counts = {}
    for delay in (0.0, 40.0, 120.0):
        conv = StreamingConverter(standin_model, "speech+au", lookahead_ms=0, video_delay_ms=delay)
        k = 0
        flags = []
        for sl in _chunks(x.size, [160]):
            conv.push_audio(x[sl])
            while k < vt.size and vt[k] <= min(sl.stop, x.size) / RATE:
                conv.push_au(values[k] if valid[k] else None, vt[k])
                k += 1
            flags.append(conv.pull_all()[3])
        conv.flush()
        flags.append(conv.pull_all()[3])
        counts[delay] = int(np.concatenate(flags).sum())
    assert counts[40.0] >= counts[0.0] - 10 and counts[120.0] >= counts[0.0] - 30, counts


def test_frames_come_out_at_the_look_ahead_and_no_later(standin_model: SimpleNamespace) -> None:
    conv = StreamingConverter(standin_model, "speech", lookahead_ms=50)
    # frame t needs the audio up to t/200 s + 50 ms + 5 ms (delta) + 10 ms (half a window)
    assert conv.algorithmic_latency == pytest.approx(0.065)
    x = _speech_like(0.5)
    n_in = int(round((0.2 + conv.algorithmic_latency) * RATE))
    conv.push_audio(x[: n_in - 1])
    t, _ = conv.pull()
    assert t.size == 40  # frames 0..39 (up to 0.195 s)
    conv.push_audio(x[n_in - 1 : n_in])
    t, _ = conv.pull()
    assert t.tolist() == [0.2]


def test_aus_wait_for_the_video_to_reach_a_frames_deadline(standin_model: SimpleNamespace) -> None:
    conv = StreamingConverter(standin_model, "speech+au", lookahead_ms=0, video_fps=25)
    conv.push_audio(_speech_like(0.5))
    assert conv.pull()[0].size == 0  # the video has not started: nothing can be decided
    conv.push_au(np.zeros(4), 0.0)
    n = conv.pull()[0].size
    assert 0 < n <= 8  # frames whose deadline is before the next video frame (40 ms)
    conv.end_video()
    assert conv.pull()[0].size > 0


def test_converter_refuses_bad_settings(standin_model: SimpleNamespace) -> None:
    with pytest.raises(InputShapeError):
        StreamingConverter(standin_model, "lips")
    with pytest.raises(InputShapeError):
        StreamingConverter(standin_model, "speech", lookahead_ms=-5)
    full = SimpleNamespace(**{**vars(standin_model), "gmm": SimpleNamespace(covariance_type="full")})
    with pytest.raises(ModelFormatError):
        StreamingConverter(full, "speech")
    conv = StreamingConverter(standin_model, "speech")
    conv.flush()
    with pytest.raises(InputShapeError):
        conv.push_audio(np.zeros(10))


# ------------------------------------------------------------------------------------------- real GRID clips


@pytest.fixture(scope="module")
def grid_model(s1_videos: list[Path]) -> Any:
    """A tiny real model (ML, 8 mixtures) trained on three s1 clips."""
    from avlips.corpus import extract_recording
    from avlips.training import TrainSettings, train_model

    feats = [extract_recording(p, config=CONFIG) for p in s1_videos[:3]]
    return train_model(feats, TrainSettings(mixtures=8, criterion="ml", max_iter=15, converter="gmm"), quiet=True)


@pytest.fixture(scope="module")
def grid_clip(s1_videos: list[Path]) -> Path:
    return s1_videos[10]  # not among the training clips


@pytest.fixture(scope="module")
def grid_inputs(grid_clip: Path) -> Any:
    from avlips.animate import prepare_inputs

    return prepare_inputs(grid_clip, CONFIG, video=grid_clip)


def _grid_audio(clip: Path) -> np.ndarray:
    from avlips.media import read_audio

    return np.asarray(read_audio(clip, sample_rate=RATE).samples)


@pytest.mark.realdata
def test_grid_speech_streaming_equals_offline_animate_conversion(grid_model: Any, grid_clip: Path) -> None:
    from avlips.animate import convert_lips, prepare_inputs

    ref = convert_lips(grid_model, prepare_inputs(grid_clip, CONFIG), "speech")
    x = _grid_audio(grid_clip)
    out = _stream(StreamingConverter(grid_model, "speech", lookahead_ms=3000, past_ms=3000), x, [160])
    assert out.shape == ref.shape
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9 * np.abs(ref).max())
    # at the default look-ahead, the chunking of real speech changes nothing
    a = _stream(StreamingConverter(grid_model, "speech"), x, [160])
    np.testing.assert_allclose(
        _stream(StreamingConverter(grid_model, "speech"), x, [37, 2000, 1]), a, rtol=0, atol=1e-10
    )
    # and it tends to the offline conversion as the look-ahead grows (past 500 ms)
    rms = [
        float(
            np.sqrt(
                np.mean(
                    (_stream(StreamingConverter(grid_model, "speech", lookahead_ms=la, past_ms=1000), x, [800]) - ref)
                    ** 2
                )
            )
        )
        for la in (0, 50, 200, 800)
    ]
    assert all(b < a for a, b in zip(rms, rms[1:], strict=False)), rms
    assert rms[-1] < 0.02 * np.sqrt(np.mean(ref**2))


def _play_clip(model: Any, clip: Path) -> np.ndarray:
    """A GRID clip through speech+au streaming, the face tracked frame by frame as it plays, at a long look-ahead."""
    from avlips.media import read_audio, read_video

    sound = read_audio(clip, sample_rate=RATE)
    video = read_video(clip)
    vt = video.times - sound.start
    conv = StreamingConverter(model, "speech+au", lookahead_ms=3000, past_ms=3000, video_fps=video.fps)
    x, ys, k = np.asarray(sound.samples), [], 0
    for i in range(0, x.size, 640):
        conv.push_audio(x[i : i + 640])
        while k < vt.size and vt[k] <= (i + 640) / RATE:
            conv.push_video_frame(video.frames[k], vt[k])
            k += 1
        ys.append(conv.pull()[1])
    conv.flush()
    ys.append(conv.pull()[1])
    conv.close()
    return np.concatenate(ys)


@pytest.mark.realdata
def test_grid_video_streaming_equals_offline_animate_conversion(
    grid_model: Any, grid_clip: Path, grid_inputs: Any
) -> None:
    """Face tracked frame by frame as the video plays; at a long look-ahead, the offline speech+au conversion."""
    from avlips.animate import convert_lips

    ref = convert_lips(grid_model, grid_inputs, "speech+au")
    out = _play_clip(grid_model, grid_clip)
    assert out.shape == ref.shape
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-6 * np.abs(ref).max())


@pytest.mark.realdata
def test_grid_face_lost_falls_back_to_speech_without_a_jump(grid_model: Any, grid_inputs: Any, grid_clip: Path) -> None:
    import dataclasses

    from avlips.animate import convert_lips

    utt = grid_inputs.utterance
    valid = utt.face_valid.copy()
    valid[25:40] = False  # the face is lost for 0.6 s mid-sentence
    lost = dataclasses.replace(utt, face_valid=valid, au=np.where(valid[:, None], utt.au, 0.0))
    ref_lost = convert_lips(grid_model, dataclasses.replace(grid_inputs, utterance=lost), "speech+au")
    au = (utt.video_times, utt.au, valid)
    x = _grid_audio(grid_clip)
    # a long look-ahead gives the offline conversion with the same frames lost: speech alone there
    long = _stream(StreamingConverter(grid_model, "speech+au", lookahead_ms=3000, past_ms=3000), x, [160], au)
    np.testing.assert_allclose(long, ref_lost, rtol=0, atol=1e-9 * np.abs(ref_lost).max())
    # at the default look-ahead the hand-overs are smooth: no step there is larger than the trajectory's largest
    # step elsewhere, and they are smaller than switching between the two offline trajectories would make
    y = _stream(StreamingConverter(grid_model, "speech+au"), x, [160], au)
    step = np.linalg.norm(np.diff(y, axis=0), axis=1)
    speech = convert_lips(grid_model, grid_inputs, "speech")
    both = convert_lips(grid_model, grid_inputs, "speech+au")
    edges = [int(round(utt.video_times[k] * CONFIG.frame_rate)) for k in (25, 40)]
    away = np.ones(step.size, dtype=bool)
    for t in edges:
        away[t - 8 : t + 8] = False
    for k, t in zip((25, 40), edges, strict=True):
        near = slice(t - 8, t + 8)
        switched = np.where((np.arange(y.shape[0]) < t)[:, None] == (k == 25), both, speech)
        hard = np.linalg.norm(np.diff(switched, axis=0), axis=1)[near].max()
        assert step[near].max() <= step[away].max()
        assert step[near].max() < hard


@pytest.mark.realdata
def test_memory_stays_flat_over_a_long_stream(grid_model: Any, s1_videos: list[Path]) -> None:
    """tracemalloc's peak over 10 s and over 100 s of concatenated GRID speech: the same."""
    x = np.concatenate([_grid_audio(p) for p in s1_videos[:4]])

    def peak(seconds: float) -> tuple[int, int]:
        conv = StreamingConverter(grid_model, "speech")
        n, i, frames = int(seconds * RATE), 0, 0
        tracemalloc.start()
        while i < n:
            piece = x[i % x.size : i % x.size + min(8000, n - i)]
            conv.push_audio(piece)
            i += piece.size
            frames += conv.pull()[0].size
        conv.flush()
        frames += conv.pull()[0].size
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top, frames

    peak(2.0)  # warm: first calls allocate caches once
    short, n_short = peak(10.0)
    long, n_long = peak(100.0)
    assert (n_short, n_long) == (1 + 10 * 200, 1 + 100 * 200)
    assert long <= 1.05 * short + 64 * 1024, (short, long)


@pytest.mark.realdata
def test_live_command_writes_the_trajectory_and_prints_latency(
    grid_model: Any, grid_clip: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from avlips.cli import main
    from avlips.export import read_trajectory

    model_path = tmp_path / "model.npz"
    grid_model.save(model_path)
    out = tmp_path / "lips.csv"
    assert main(["live", str(model_path), "--audio", str(grid_clip), "--lookahead-ms", "50", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "algorithmic latency 65.0 ms" in printed and "99th percentile" in printed
    traj = read_trajectory(out)
    x = _grid_audio(grid_clip)
    expected = _stream(StreamingConverter(grid_model, "speech", lookahead_ms=50), x, [160])
    np.testing.assert_array_equal(traj.lips, expected)
    np.testing.assert_allclose(traj.times, np.arange(expected.shape[0]) / CONFIG.frame_rate)
    # what the model cannot do is said with its file's name, before any output
    again = tmp_path / "again.csv"
    assert main(["live", str(model_path), "--audio", str(grid_clip), "--converter", "neural", "-o", str(again)]) == 1
    err = capsys.readouterr().err
    assert f"{model_path}: the model holds no neural converter" in err and not again.exists()


def test_live_command_says_clearly_when_there_is_no_capture_device(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from avlips.cli import main

    model = tmp_path / "m.npz"
    model.write_bytes(b"")
    assert main(["live", str(model), "--audio", "default", "-o", str(tmp_path / "o.csv")]) == 1
    err = capsys.readouterr().err
    assert "default" in err and ("microphone" in err or "capture device" in err)
    assert not (tmp_path / "o.csv").exists()


@pytest.mark.realdata
def test_live_with_a_face_video_follows_the_offline_clock(
    grid_model: Any, grid_clip: Path, grid_inputs: Any, tmp_path: Path
) -> None:
    """run_live decodes the video as it plays, on the driving audio's clock: at a long look-ahead, animate's result."""
    from avlips.animate import convert_lips
    from avlips.export import read_trajectory
    from avlips.streaming.live import run_live

    out = tmp_path / "lips.json"
    report = run_live(grid_model, grid_clip, video=grid_clip, lookahead_ms=3000, past_ms=3000, output=out)
    assert report.mode == "speech+au" and report.tracking_seconds > 0
    assert report.notes == []  # the face is found in every frame of a GRID clip
    traj = read_trajectory(out)
    ref = convert_lips(grid_model, grid_inputs, "speech+au")
    np.testing.assert_allclose(traj.lips, ref, rtol=0, atol=1e-6 * np.abs(ref).max())
    assert traj.au is not None and traj.au.shape == (ref.shape[0], 4)
    # the AUs exported are those of the video on the MFCC clock
    np.testing.assert_allclose(
        traj.au, grid_inputs.au_on_mfcc_clock(grid_model.preparation.interpolation), rtol=0, atol=1e-9
    )


@pytest.mark.realdata
def test_speech_longer_than_the_face_video_streams_on_time_from_speech_alone_beyond_it(
    grid_model: Any, grid_clip: Path, tmp_path: Path
) -> None:
    """The video file ends 2 s before the speech: the frames after it wait for it no more and have no AUs, as
    ``animate`` converts them."""
    from avlips.animate import convert_lips, prepare_inputs
    from avlips.export import read_trajectory
    from avlips.media import Audio, read_audio, write_audio
    from avlips.streaming.live import run_live

    sound = read_audio(grid_clip, sample_rate=16000)
    wav = tmp_path / "longer.wav"
    write_audio(wav, Audio(np.concatenate([sound.samples, sound.samples[:32000]]), 16000))
    report = run_live(grid_model, wav, video=grid_clip, lookahead_ms=50, output=tmp_path / "l.jsonl")
    lines = [json.loads(line) for line in (tmp_path / "l.jsonl").read_text().splitlines()]
    t = np.array([f["t"] for f in lines])
    valid = np.array([f["au_valid"] for f in lines])
    # (the first 0.4 s wait for the face tracker's warm-up at this look-ahead); the last frame (2.96 s) is on
    # screen for 40 ms
    assert valid[(t > 1.0) & (t < 2.9)].all() and not valid[t >= 3.0].any()
    assert report.latencies.max() < 1.0  # none waited for the end of the stream
    assert any("longer.wav (4.98 s)" in n and "(3.00 s) differ in length" in n for n in report.notes), report.notes
    # at a long look-ahead, the offline conversion (which holds no AUs beyond the video either)
    out = tmp_path / "lips.json"
    run_live(grid_model, wav, video=grid_clip, lookahead_ms=5000, past_ms=5000, output=out)
    ref = convert_lips(grid_model, prepare_inputs(wav, grid_model.feature_config, video=grid_clip), "speech+au")
    back = read_trajectory(out)
    np.testing.assert_allclose(back.lips, ref, rtol=0, atol=1e-6 * np.abs(ref).max())
    assert back.au_valid is not None  # the file marks the frames beyond the video, as the JSON lines do
    assert back.au_valid[back.times < 2.9].all() and not back.au_valid[back.times >= 3.0].any()


def test_live_in_real_time_paces_the_stream_by_the_wall_clock(standin_model: SimpleNamespace, tmp_path: Path) -> None:
    import time

    from avlips.media import write_audio
    from avlips.streaming.live import run_live

    wav = tmp_path / "speech.wav"
    write_audio(wav, Audio(_speech_like(0.6), RATE))
    t0 = time.perf_counter()
    report = run_live(standin_model, wav, lookahead_ms=20, realtime=True)
    assert time.perf_counter() - t0 >= 0.6
    assert report.realtime and report.n_frames == 1 + int(0.6 * RATE) // CONFIG.hop_length
    # every frame out no earlier than its algorithmic latency after its time, on the wall clock
    assert report.latencies.min() >= report.algorithmic_latency - 1e-3
    assert "wall clock" in report.summary()


def test_live_says_when_the_video_shows_no_face(grid_model: Any, grid_clip: Path, tmp_path: Path) -> None:
    """A video in which no face is ever found runs on speech alone and says so (it used to succeed silently)."""
    from avlips.media import read_audio, write_video
    from avlips.streaming.live import run_live

    black = tmp_path / "black.mp4"
    write_video(black, np.zeros((50, 96, 128, 3), np.uint8), 25.0, audio=read_audio(grid_clip))
    report = run_live(grid_model, grid_clip, video=black, lookahead_ms=50)
    assert "black.mp4: no face was found in any of its 50 frames" in report.notes[0]
    assert len(report.notes) == 2 and "(2.00 s) differ in length" in report.notes[1]  # 3 s of speech, 2 s of video


# ------------------------------------------------------------------------------------- the neural converter


def _neural_utterances(seed: int = 9) -> list[dict[str, np.ndarray]]:
    """Training utterances where the lips follow the speech 15 ms ahead and the AUs (normalised statics)."""
    rng = np.random.default_rng(seed)
    to_lips_m, to_lips_a = rng.standard_normal((13, 20)), rng.standard_normal((4, 20))
    utts = []
    for _ in range(6):
        T = 300
        z = np.cumsum(rng.standard_normal((T, 3)), axis=0) * 0.2
        m = np.tanh(z @ rng.standard_normal((3, 13))) + 0.3 * rng.standard_normal((T, 13))
        a = z @ rng.standard_normal((3, 4)) + 0.2 * rng.standard_normal((T, 4))
        lips = 0.3 * np.roll(m, -3, axis=0) @ to_lips_m + 0.3 * a @ to_lips_a
        utts.append({"mfcc": m, "au": a, "lips": lips, "valid": np.ones(T, dtype=bool)})
    return utts


def _with_neural(model: SimpleNamespace, settings: Any, modes: tuple[str, ...] = ("speech", "au", "speech+au")) -> Any:
    from avlips.model.neural import NeuralConverter

    net = NeuralConverter(model.layout, settings).fit(_neural_utterances(), modes)
    return SimpleNamespace(**{**vars(model), "neural": net, "converter": "neural"})


@pytest.fixture(scope="module")
def neural_model(standin_model: SimpleNamespace) -> SimpleNamespace:
    """The stand-in with a small fitted neural converter (inputs at -50..+50 ms) as its default converter."""
    from avlips.model.neural import NeuralSettings

    return _with_neural(standin_model, NeuralSettings(context=10, stride=5, hidden=(16,), epochs=2, max_frames=500))


def _offline_neural(model: Any, x: np.ndarray, mode: str = "speech", au: Any = None) -> np.ndarray:
    """The offline neural conversion (convert_statics) of the audio and AU frames that _stream plays."""
    from avlips.model.convert import convert_statics

    statics, missing = _offline_statics(model, x, au)
    return convert_statics(model, statics, mode, au_missing=missing, converter="neural")


@pytest.mark.parametrize("mode", ["speech", "au", "speech+au"])
def test_neural_streaming_equals_offline_with_a_long_look_ahead(neural_model: SimpleNamespace, mode: str) -> None:
    x = _speech_like(1.5)
    au = _aus(1.5) if mode != "speech" else None  # with the face lost twice: speech network there
    conv = StreamingConverter(neural_model, mode, lookahead_ms=2000, past_ms=2000)
    assert conv.converter == "neural"  # the model's default
    ref = _offline_neural(neural_model, x, mode, au)
    out = _stream(conv, x, [160, 37], au)
    assert out.shape == ref.shape
    # to the float32 network's rounding: offline it runs on the whole utterance, streaming on blocks of 8 rows, and some
    # BLAS kernels (OpenBLAS on AMD EPYC) round a product differently by its number of rows
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-6 * np.abs(ref).max())
    # and a short look-ahead is not the offline trajectory (the test can fail)
    short = _stream(StreamingConverter(neural_model, mode, lookahead_ms=0, past_ms=100), x, [160], au)
    assert np.abs(short - ref).max() > 1e-3 * np.abs(ref).max()


@pytest.mark.parametrize("mode", ["speech", "speech+au"])
def test_neural_chunk_size_does_not_change_the_result(neural_model: SimpleNamespace, mode: str) -> None:
    x = _speech_like(1.2)
    au = _aus(1.2) if mode != "speech" else None
    results = [
        _stream(StreamingConverter(neural_model, mode, lookahead_ms=30, past_ms=100), x, sizes, au)
        for sizes in ([160], [37, 1000, 5], [x.size])
    ]
    for other in results[1:]:
        np.testing.assert_allclose(other, results[0], rtol=0, atol=1e-10)


def test_neural_frames_come_out_after_the_network_reach(neural_model: SimpleNamespace) -> None:
    conv = StreamingConverter(neural_model, "speech", lookahead_ms=50)
    # frame t needs the audio up to t/200 s + 50 ms (MLPG) + 50 ms (the network's inputs) + 10 ms (half a window)
    assert neural_model.neural.lookahead_frames == 10
    assert conv.algorithmic_latency == pytest.approx(0.110)
    assert StreamingConverter(neural_model, "speech", converter="gmm").algorithmic_latency == pytest.approx(0.065)
    x = _speech_like(0.5)
    n_in = int(round((0.2 + conv.algorithmic_latency) * RATE))
    conv.push_audio(x[: n_in - 1])
    t, _ = conv.pull()
    assert t.size == 40  # frames 0..39 (up to 0.195 s)
    conv.push_audio(x[n_in - 1 : n_in])
    t, _ = conv.pull()
    assert t.tolist() == [0.2]


def test_converter_choice_keeps_the_gmm_numbers_and_refuses_what_a_model_lacks(
    standin_model: SimpleNamespace, neural_model: SimpleNamespace
) -> None:
    from avlips.model.neural import NeuralSettings

    x = _speech_like(0.8)
    au = _aus(0.8)
    for mode in ("speech", "speech+au"):
        a = au if mode != "speech" else None
        gmm = _stream(StreamingConverter(standin_model, mode, lookahead_ms=30), x, [160], a)
        chosen = _stream(StreamingConverter(neural_model, mode, lookahead_ms=30, converter="gmm"), x, [160], a)
        np.testing.assert_array_equal(chosen, gmm)
        neural = _stream(StreamingConverter(neural_model, mode, lookahead_ms=30), x, [160], a)
        assert np.abs(neural - gmm).max() > 1e-3
    with pytest.raises(ModelFormatError, match="no neural converter"):
        StreamingConverter(standin_model, "speech", converter="neural")
    with pytest.raises(InputShapeError, match="unknown converter"):
        StreamingConverter(neural_model, "speech", converter="ridge")
    speechless = _with_neural(standin_model, NeuralSettings(context=5, stride=5, hidden=(4,), epochs=1,
                                                            max_frames=100), modes=("au",))  # fmt: skip
    with pytest.raises(ModelFormatError, match="no 'speech' network"):
        StreamingConverter(speechless, "au")
    with pytest.raises(ModelFormatError, match="no 'speech\\+au' network"):
        StreamingConverter(speechless, "speech+au")


def test_neural_without_mlpg_streams_the_predicted_statics(standin_model: SimpleNamespace) -> None:
    from avlips.model.neural import NeuralSettings

    model = _with_neural(standin_model, NeuralSettings(context=10, stride=5, hidden=(8,), epochs=1, max_frames=300,
                                                       mlpg=False), modes=("speech",))  # fmt: skip
    x = _speech_like(0.6)
    conv = StreamingConverter(model, "speech", lookahead_ms=50, past_ms=250)
    assert conv.window_frames == 1 and conv.algorithmic_latency == pytest.approx(0.060)
    ref = _offline_neural(model, x)  # to float32 rounding: offline the network runs on all rows, streaming on 8
    np.testing.assert_allclose(_stream(conv, x, [160]), ref, rtol=0, atol=1e-6 * np.abs(ref).max())


class _CountingNet:
    """A neural converter that counts the rows it predicts: all of them, and the distinct ones of each call (the
    padding of a block repeats a row)."""

    def __init__(self, net: Any) -> None:
        self.net, self.rows, self.distinct = net, 0, 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.net, name)

    def predict_frames(self, stacked: np.ndarray, mode: str, **options: Any) -> np.ndarray:
        self.rows += stacked.shape[0]
        self.distinct += np.unique(stacked, axis=0).shape[0]
        return self.net.predict_frames(stacked, mode, **options)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["speech", "speech+au"])
def test_neural_work_and_memory_per_frame_stay_bounded(neural_model: SimpleNamespace, mode: str) -> None:
    """Each frame is predicted a bounded number of times, and tracemalloc's peak does not grow with the stream."""

    def run(seconds: float) -> tuple[int, int, _CountingNet]:
        counting = _CountingNet(neural_model.neural)
        model = SimpleNamespace(**{**vars(neural_model), "neural": counting})
        conv = StreamingConverter(model, mode, lookahead_ms=50, past_ms=250)
        x = _speech_like(seconds, seed=3)
        vt = np.arange(0.0, seconds, 0.04)
        au = np.sin(vt[:, None] * np.arange(1, 5)) * 0.3
        frames, k = 0, 0
        tracemalloc.start()
        for i in range(0, x.size, 160):
            conv.push_audio(x[i : i + 160])
            while mode != "speech" and k < vt.size and vt[k] <= (i + 160) / RATE:
                conv.push_au(au[k] if k % 50 else None, vt[k])  # a frame without a face every 2 s
                k += 1
            frames += conv.pull()[0].size
        conv.flush()
        frames += conv.pull()[0].size
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top, frames, counting

    run(1.0)
    short, n_short, c_short = run(2.0)
    long, n_long, c_long = run(8.0)
    assert (n_short, n_long) == (1 + 2 * 200, 1 + 8 * 200)
    if mode == "speech":  # every frame once, in blocks of 8 rows (2 new frames per 10 ms chunk: 4 rows each)
        assert 0.95 * n_long <= c_long.distinct <= n_long
        assert c_long.rows <= 4 * n_long + 8
    else:  # the frames whose input window reaches past the settled AUs are made again as video frames come
        assert c_long.distinct <= 4 * n_long and c_long.rows <= 8 * n_long
    assert c_long.rows / n_long <= 1.05 * c_short.rows / n_short
    assert long <= 1.05 * short + 64 * 1024, (short, long)


def test_windowed_mlpg_with_per_frame_tables_is_the_component_form() -> None:
    rng = np.random.default_rng(10)
    M, T, D = 5, 60, 3
    means = rng.standard_normal((M, 2 * D))
    var = rng.uniform(0.05, 1.0, (M, 2 * D))
    mix = rng.integers(0, M, T)
    t = np.arange(10, 50)
    L, P = 21, 10
    args = (t - P, L, np.zeros(t.size, np.int64), np.full(t.size, L, np.int64), P)
    ref = WindowedMLPG(STATIC_DELTA, means, var).solve(mix, *args)
    per_frame = WindowedMLPG.for_frames(STATIC_DELTA, D)
    got = per_frame.solve_frames(1.0 / var[mix], means[mix] * (1.0 / var[mix]), *args)
    np.testing.assert_array_equal(got, ref)
    with pytest.raises(InputShapeError):
        per_frame.solve_frames(np.ones((T, D)), np.ones((T, D)), *args)


@pytest.fixture(scope="module")
def grid_neural_model(s1_videos: list[Path]) -> Any:
    """A tiny real model whose default converter is neural (inputs at -100..+100 ms), trained on three s1 clips."""
    from avlips.corpus import extract_recording
    from avlips.model.neural import NeuralSettings
    from avlips.training import TrainSettings, train_model

    feats = [extract_recording(p, config=CONFIG) for p in s1_videos[:3]]
    neural = NeuralSettings(context=20, stride=5, hidden=(32,), epochs=3, max_frames=2000)
    return train_model(
        feats, TrainSettings(mixtures=4, max_iter=10, criterion="ml", converter="neural", neural=neural), quiet=True
    )


@pytest.mark.realdata
def test_grid_neural_streaming_equals_offline_conversion(
    grid_neural_model: Any, grid_clip: Path, grid_inputs: Any
) -> None:
    """Speech, and speech+au with the face tracked frame by frame: at a long look-ahead, convert_statics."""
    from avlips.model.convert import convert_statics

    model = grid_neural_model
    assert model.converter == "neural"
    ref = convert_statics(model, {"mfcc": grid_inputs.mfcc}, "speech", converter="neural")
    x = _grid_audio(grid_clip)
    out = _stream(StreamingConverter(model, "speech", lookahead_ms=3000, past_ms=3000), x, [160])
    assert out.shape == ref.shape
    # to float32 rounding: offline the network runs on the whole clip, streaming on blocks of 8 rows (BLAS may round
    # a product by its shape; on some machines they agree to 1e-9)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-6 * np.abs(ref).max())
    a = _stream(StreamingConverter(model, "speech"), x, [160])
    np.testing.assert_allclose(_stream(StreamingConverter(model, "speech"), x, [37, 2000, 1]), a, rtol=0, atol=1e-10)

    interp = model.preparation.interpolation
    statics = {"mfcc": grid_inputs.mfcc, "au": grid_inputs.au_on_mfcc_clock(interp)}
    missing = grid_inputs.au_missing_on_mfcc_clock(interp)
    ref_av = convert_statics(model, statics, "speech+au", au_missing=missing, converter="neural")
    out_av = _play_clip(model, grid_clip)
    assert out_av.shape == ref_av.shape
    np.testing.assert_allclose(out_av, ref_av, rtol=0, atol=1e-6 * np.abs(ref_av).max())
    assert np.abs(out_av - out).max() > 1e-3 * np.abs(ref).max()  # the AUs do drive it


@pytest.mark.realdata
def test_live_command_streams_with_the_chosen_converter(
    grid_neural_model: Any, grid_clip: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from avlips.cli import main
    from avlips.export import read_trajectory

    model_path = tmp_path / "model.npz"
    grid_neural_model.save(model_path)
    x = _grid_audio(grid_clip)
    # the model's default, neural: 50 ms + the network's 100 ms + 10 ms
    out = tmp_path / "neural.csv"
    assert main(["live", str(model_path), "--audio", str(grid_clip), "--lookahead-ms", "50", "-o", str(out)]) == 0
    assert "algorithmic latency 160.0 ms" in capsys.readouterr().out
    expected = _stream(StreamingConverter(grid_neural_model, "speech", lookahead_ms=50), x, [160])
    np.testing.assert_array_equal(read_trajectory(out).lips, expected)
    # one flag away: the GMM of the same model
    out = tmp_path / "gmm.csv"
    argv = ["live", str(model_path), "--audio", str(grid_clip), "--lookahead-ms", "50", "--converter", "gmm"]
    assert main([*argv, "-o", str(out)]) == 0
    assert "algorithmic latency 65.0 ms" in capsys.readouterr().out
    expected = _stream(StreamingConverter(grid_neural_model, "speech", lookahead_ms=50, converter="gmm"), x, [160])
    np.testing.assert_array_equal(read_trajectory(out).lips, expected)


@pytest.mark.realdata
def test_live_says_the_neural_converters_latency_before_the_frames(
    grid_neural_model: Any, grid_clip: Path, tmp_path: Path
) -> None:
    """A user piping `live -o -` into an engine learns before the first frame that the frames come late."""
    from avlips.streaming.live import run_live

    out = tmp_path / "l.jsonl"
    heard: list[tuple[str, bool]] = []
    report = run_live(grid_neural_model, grid_clip, lookahead_ms=50, output=out,
                      on_note=lambda text: heard.append((text, out.exists())))  # fmt: skip
    latency = [written for text, written in heard if "the neural converter reads 160 ms" in text]
    assert latency == [False], heard  # said once, before the frames' file was opened
    assert "--converter gmm streams at 65 ms" in heard[0][0]
    assert not any("neural converter reads" in n for n in report.notes)  # not said again at the end
    # without the callback the note is in the report, and the GMM streams without one
    assert any("neural converter reads" in n for n in run_live(grid_neural_model, grid_clip, lookahead_ms=50).notes)
    assert not run_live(grid_neural_model, grid_clip, lookahead_ms=50, converter="gmm").notes


@pytest.mark.realdata
def test_json_lines_that_fail_to_write_are_removed_and_said_of_the_file(
    grid_model: Any, grid_clip: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A disk that fills mid-stream: the half-written lines go, and the error names the file."""
    import errno

    import avlips.streaming.live as live
    from avlips.errors import MediaError

    def full_disk(stream: Any) -> Any:
        def write(*args: Any) -> None:
            stream.write('{"t": 0.0, "lips": [1.5, 2.')  # half a line, then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device")

        return write

    monkeypatch.setattr(live, "jsonl_writer", full_disk)
    out = tmp_path / "l.jsonl"
    with pytest.raises(MediaError, match=r"l\.jsonl: No space left on device .*were removed"):
        live.run_live(grid_model, grid_clip, output=out)
    assert not out.exists()


@pytest.mark.realdata
def test_live_notes_a_face_video_longer_than_the_speech(grid_model: Any, grid_clip: Path, tmp_path: Path) -> None:
    """The stream ends with the speech, before the video: its length is the container's, and the note animate
    gives is given (it had been left out: only the frames streamed were counted)."""
    from avlips.media import Audio, read_audio, write_audio
    from avlips.streaming.live import run_live

    sound = read_audio(grid_clip, sample_rate=16000)
    short = tmp_path / "short.wav"
    write_audio(short, Audio(sound.samples[:24000], 16000))
    report = run_live(grid_model, short, video=grid_clip, lookahead_ms=50)
    assert any("short.wav (1.50 s)" in n and "differ in length" in n for n in report.notes), report.notes


def test_live_times_video_frames_as_the_offline_reader_does(monkeypatch: pytest.MonkeyPatch) -> None:
    """Timestamps while they increase; from the first that does not (all 0, or missing) the index at the frame rate
    from the first frame, as media.read_video times a file whose timestamps are all bad (all 0 gave one frame)."""
    import avlips.media
    from avlips.streaming.live import _video_frames

    frame = np.zeros((2, 2, 3), np.uint8)
    for stamps, want in (
        ([1.0, 1.04, 1.08], [0.5, 0.54, 0.58]),
        ([1.0, 1.0, 1.0, 1.0], [0.5, 0.54, 0.58, 0.62]),
        ([None, None, None], [-0.5, -0.46, -0.42]),
        # midway: the earlier timestamps stay (a stream cannot look ahead), then the index; frames behind them drop
        ([1.0, 1.04, 1.12, 1.16, 1.16, 1.20], [0.5, 0.54, 0.62, 0.66, 0.70]),
    ):
        monkeypatch.setattr(avlips.media, "iter_video", lambda path, s=stamps: iter([(t, frame) for t in s]))
        span: list[float] = []
        got = [t for t, _ in _video_frames("v.mp4", 0.5, 25.0, span)]
        np.testing.assert_allclose(got, want, err_msg=str(stamps))
        assert span == pytest.approx([want[0], want[-1]])


def test_live_says_it_streams_without_the_models_gv_correction(grid_model: Any, grid_clip: Path) -> None:
    """A model trained with --gv keeps its correction as the default: live cannot apply it, and says so."""
    import dataclasses

    from avlips.streaming.live import run_live

    report = run_live(dataclasses.replace(grid_model, gv_default="postfilter"), grid_clip, lookahead_ms=50)
    assert any("GV correction (postfilter) needs the whole utterance" in n for n in report.notes)
    assert not any("GV" in n for n in run_live(grid_model, grid_clip, lookahead_ms=50).notes)
