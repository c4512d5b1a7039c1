"""The serve protocol's messages (parsing refuses what breaks it, encoding round-trips) and the low-latency
resampler (fixed delay, chunking-independent, close to soxr's)."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest

from avlips.serve.protocol import (
    CLOSE_CODES,
    FORMAT_INT16,
    HEADER_BYTES,
    KIND_AUDIO,
    PROTOCOL_VERSION,
    AudioChunk,
    Control,
    FrameLatency,
    Hello,
    Landmarks,
    Limits,
    ProtocolError,
    VideoFrame,
    audio_message,
    basis_message,
    decode_basis,
    frames_message,
    hello_message,
    jpeg_size,
    landmarks_message,
    parse_binary,
    parse_text,
    video_message,
)
from avlips.serve.resample import StreamResampler


def _jpeg(width: int = 64, height: int = 48) -> bytes:
    import cv2

    img = np.random.default_rng(0).integers(0, 255, (height, width, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return bytes(buf)


def _code(text_or_bytes: str | bytes, limits: Limits | None = None) -> str:
    limits = limits or Limits()
    with pytest.raises(ProtocolError) as info:
        if isinstance(text_or_bytes, str):
            parse_text(text_or_bytes, limits)
        else:
            parse_binary(text_or_bytes, limits)
    assert str(info.value)  # every refusal says why
    assert info.value.close_code == CLOSE_CODES[info.value.code]
    return info.value.code


def test_hello_defaults_and_fields() -> None:
    h = parse_text(hello_message(48000))
    assert h == Hello(version=PROTOCOL_VERSION, sample_rate=48000)
    h = parse_text(hello_message(44100, mode="speech+au", video_fps=30, frame_rate=50, assets=False, client="x"))
    assert isinstance(h, Hello)
    assert (h.mode, h.video_fps, h.frame_rate, h.assets, h.client) == ("speech+au", 30.0, 50, False, "x")


@pytest.mark.parametrize(
    ("text", "code"),
    [
        ("not json", "bad_message"),
        ("[1, 2]", "bad_message"),
        ('{"type": "dance"}', "bad_message"),
        ('{"no": "type"}', "bad_message"),
        (json.dumps({"type": "hello", "version": 99, "sample_rate": 16000}), "unsupported_version"),
        (json.dumps({"type": "hello", "sample_rate": 16000}), "unsupported_version"),
        (json.dumps({"type": "hello", "version": 1}), "bad_message"),
        (json.dumps({"type": "hello", "version": 1, "sample_rate": 1e9}), "bad_message"),
        (json.dumps({"type": "hello", "version": 1, "sample_rate": 16000.5}), "bad_message"),
        (json.dumps({"type": "hello", "version": 1, "sample_rate": True}), "bad_message"),
        (json.dumps({"type": "hello", "version": 1, "sample_rate": 16000, "mode": "telepathy"}), "bad_message"),
        (json.dumps({"type": "hello", "version": 1, "sample_rate": 16000, "frame_rate": 33}), "bad_message"),
        (json.dumps({"type": "hello", "version": 1, "sample_rate": 16000, "video_fps": 0}), "bad_message"),
        (json.dumps({"type": "hello", "version": 1, "sample_rate": 16000, "path": "/etc/passwd"}), "bad_message"),
        ('{"type": "end", "now": true}', "bad_message"),
        ('{"type": "ping", "id": {"deep": [1]}}', "bad_message"),
        ('{"type": "ping", "id": NaN}', "bad_message"),  # Python's json reads them; no pong could carry them
        ('{"type": "ping", "id": 1e999}', "bad_message"),
        ("[" * 100_000, "too_large"),
        ("[" * 5000 + "]" * 5000, "bad_message"),  # nested beyond the JSON parser's recursion limit
    ],
)
def test_malformed_text_messages_are_refused_with_a_code(text: str, code: str) -> None:
    assert _code(text) == code


def test_controls() -> None:
    assert parse_text('{"type": "end"}') == Control("end")
    assert parse_text('{"type": "end_video"}') == Control("end_video")
    assert parse_text('{"type": "ping", "id": 7}') == Control("ping", 7)


def test_audio_round_trip_float32_and_int16() -> None:
    x = np.sin(np.arange(480) / 7.0).astype(np.float32) * 0.5
    m = parse_binary(audio_message(x, seq=3, capture_ms=123.5))
    assert isinstance(m, AudioChunk) and m.seq == 3 and m.capture_ms == 123.5
    np.testing.assert_array_equal(m.samples, x)
    m = parse_binary(audio_message(x, seq=4, int16=True))
    assert isinstance(m, AudioChunk) and math.isnan(m.capture_ms)
    np.testing.assert_allclose(m.samples, x, atol=1 / 32768)
    assert parse_binary(audio_message(np.zeros(0), seq=0)).samples.size == 0  # type: ignore[union-attr]


def test_malformed_binary_messages_are_refused() -> None:
    good = audio_message(np.zeros(16), seq=0)
    assert _code(b"") == "bad_message"
    assert _code(good[:10]) == "bad_message"
    assert _code(good + b"\x00") == "bad_message"  # not a whole number of float32 samples
    assert _code(bytes([9]) + good[1:]) == "unsupported"  # unknown kind
    assert _code(bytes([KIND_AUDIO, 7]) + good[2:]) == "unsupported"  # unknown sample format
    nan = audio_message(np.array([0.0, np.nan], dtype=np.float32), seq=0)
    assert _code(nan) == "bad_message"
    assert _code(struct.pack("<BBHId", KIND_AUDIO, FORMAT_INT16, 0, 0, 0.0) + b"\x01") == "bad_message"
    big = audio_message(np.zeros(200_000), seq=0)
    assert _code(big) == "too_large"
    assert _code(audio_message(np.zeros(16), seq=0, capture_ms=math.inf)) == "bad_message"


def test_video_messages_read_the_jpeg_header_before_decoding() -> None:
    jpeg = _jpeg(64, 48)
    assert jpeg_size(jpeg) == (64, 48)
    m = parse_binary(video_message(jpeg, seq=1, t=0.04))
    assert isinstance(m, VideoFrame) and (m.width, m.height, m.t) == (64, 48, 0.04)
    assert _code(video_message(b"not a jpeg", seq=1, t=0.0)) == "bad_message"
    assert _code(video_message(jpeg[:20], seq=1, t=0.0)) == "bad_message"
    assert _code(video_message(jpeg, seq=1, t=-1.0)) == "bad_message"
    assert _code(video_message(jpeg, seq=1, t=math.nan)) == "bad_message"
    # a small file declaring a huge image (a decompression bomb) is refused from its header
    i = next(i for i in range(2, len(jpeg) - 1) if jpeg[i] == 0xFF and jpeg[i + 1] in (0xC0, 0xC2))
    bomb = bytearray(jpeg)
    bomb[i + 5 : i + 9] = struct.pack(">HH", 60000, 60000)
    assert jpeg_size(bytes(bomb)) == (60000, 60000)
    assert _code(video_message(bytes(bomb), seq=1, t=0.0)) == "too_large"
    bomb[i + 5 : i + 9] = struct.pack(">HH", 16, 40000)  # few pixels, but a side the face tracker cannot take
    assert _code(video_message(bytes(bomb), seq=1, t=0.0)) == "too_large"
    assert _code(video_message(jpeg, seq=1, t=0.0), Limits(max_video_bytes=100)) == "too_large"


def test_landmarks_messages() -> None:
    pts = np.random.default_rng(1).uniform(0, 300, (468, 3))
    m = parse_binary(landmarks_message(pts, seq=2, t=0.5))
    assert isinstance(m, Landmarks) and m.points is not None
    np.testing.assert_allclose(m.points, pts, rtol=1e-6)
    none = parse_binary(landmarks_message(None, seq=3, t=0.54))
    assert isinstance(none, Landmarks) and none.points is None
    assert _code(landmarks_message(pts[:100], seq=2, t=0.5)) == "bad_message"
    bad = pts.copy()
    bad[3, 1] = np.inf
    assert _code(landmarks_message(bad, seq=2, t=0.5)) == "bad_message"


def test_header_size_is_what_the_page_writes() -> None:
    assert HEADER_BYTES == 16  # protocol.js writes the same 16 bytes


def test_basis_round_trip() -> None:
    rng = np.random.default_rng(2)
    mean, comp = rng.uniform(0, 255, 48 * 80 * 3), rng.standard_normal((20, 48 * 80 * 3))
    data = basis_message(mean, comp, (48, 80, 3))
    m, c, crop = decode_basis(data)
    assert crop == (48, 80, 3)
    np.testing.assert_allclose(m, mean, rtol=1e-6)
    np.testing.assert_allclose(c, comp, rtol=1e-6, atol=1e-6)
    head_len = struct.unpack_from("<I", data, 4)[0]
    assert (8 + head_len) % 4 == 0  # float32 views need 4-byte aligned offsets


def test_frames_message_fields_and_optional_place() -> None:
    lat = FrameLatency(65.0, 1.5, 0.8, 12, 0.5, 1234.5)
    t = np.array([0.1, 0.105])
    lips = np.ones((2, 20))
    msg = json.loads(frames_message(1, t, lips, lat))
    assert msg["type"] == "frames" and msg["times"] == [0.1, 0.105] and len(msg["lips"][0]) == 20
    assert msg["au"] is None and "arkit" not in msg and "visemes" not in msg
    assert msg["latency"]["algorithmic_ms"] == 65.0 and msg["latency"]["capture_ms"] == 1234.5
    msg = json.loads(frames_message(2, t, lips, lat, extra={"arkit": np.zeros((2, 52)), "visemes": ["A", "B"]}))
    assert len(msg["arkit"][1]) == 52 and msg["visemes"] == ["A", "B"]
    with pytest.raises(ValueError, match="not a frames field"):
        frames_message(3, t, lips, lat, extra={"mfcc": np.zeros((2, 13))})


# ------------------------------------------------------------------------------------------------- resampler


@pytest.mark.parametrize("rate", [48000, 44100, 22050, 8000])
def test_resampler_fixed_delay_and_chunking(rate: int) -> None:
    fs = 16000
    n = rate  # 1 s
    tone = 440.0 if rate < 16000 else 1000.0
    x = np.sin(2 * np.pi * tone * np.arange(n) / rate).astype(np.float32)
    r = StreamResampler(rate, fs)
    a = np.concatenate([r(x[i : i + rate // 100]) for i in range(0, n, rate // 100)] + [r(np.zeros(0), last=True)])
    r2 = StreamResampler(rate, fs)
    b = np.concatenate([r2(x[i : i + 37]) for i in range(0, n, 37)] + [r2(np.zeros(0), last=True)])
    np.testing.assert_array_equal(a, b)  # the chunking changes nothing
    # output k is the tone at k / fs, on the input's clock (away from the edges), and there are a file's number
    k = np.arange(a.size)
    assert a.size == int(np.ceil(n * fs / rate))
    want = np.sin(2 * np.pi * tone * k / fs)
    mid = slice(200, fs - 200)
    assert np.abs(a[mid] - want[mid]).max() < 2e-3
    # every output sample is out as soon as its input is: lag below the delay and one output period after each chunk
    r3, n_in, n_out = StreamResampler(rate, fs), 0, 0
    for i in range(0, n, 160):
        n_in += x[i : i + 160].size
        n_out += r3(x[i : i + 160]).size
        assert n_in / rate - n_out / fs < r3.delay_s + 1.0 / fs + 1e-12
    assert r.delay_s <= 0.0031


def test_resampler_refuses_aliasing() -> None:
    rate = 48000
    n = rate
    x = np.sin(2 * np.pi * 12000 * np.arange(n) / rate)  # above 8 kHz: must not fold into the band
    r = StreamResampler(rate, 16000)
    y = np.concatenate([r(x[i : i + 480]) for i in range(0, n, 480)])
    assert np.sqrt(np.mean(y[500:-500] ** 2)) < 1e-3


def test_same_rate_passes_through() -> None:
    x = np.random.default_rng(0).standard_normal(1000).astype(np.float32)
    r = StreamResampler(16000, 16000)
    np.testing.assert_array_equal(np.concatenate([r(x[:300]), r(x[300:])]), x)


@pytest.mark.realdata
def test_resampled_speech_has_the_mfcc_of_soxr(s1_videos: list) -> None:
    """GRID speech at 48 kHz through the streaming resampler gives the MFCC of the project's soxr resampling to
    about 1 % (README: 0.9 %), in 10 ms chunks."""
    from avlips.features.audio import mfcc
    from avlips.features.config import FeatureConfig
    from avlips.media import Audio, read_audio, resample_audio

    cfg = FeatureConfig()
    x = np.asarray(read_audio(s1_videos[0], sample_rate=48000).samples)
    ref = mfcc(Audio(resample_audio(x, 48000, 16000), 16000), cfg)
    r = StreamResampler(48000, 16000)
    y = np.concatenate([r(x[i : i + 480]) for i in range(0, x.size, 480)] + [r(np.zeros(0), last=True)])
    got = mfcc(Audio(y.astype(np.float32), 16000), cfg)
    n = min(len(got), len(ref))
    d = got[:n, 1:] - ref[:n, 1:]
    assert np.sqrt(np.mean(d**2)) / np.sqrt(np.mean(ref[:n, 1:] ** 2)) < 0.015
