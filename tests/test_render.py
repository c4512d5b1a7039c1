from __future__ import annotations

from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from avlips.errors import FaceNotFoundError, InputShapeError
from avlips.media import read_audio, read_video, write_video
from avlips.render import (
    ColourMatch,
    RenderSettings,
    RenderTarget,
    avatar_target,
    feathered_mask,
    invert_affine,
    paste_mouth,
    render_frames,
    resample_trajectory,
    ring_mask,
    side_by_side,
    smooth_transforms,
)
from avlips.streams import frame_times

H, W = 48, 80  # FeatureConfig's default mouth crop


def similarity(cx: float, cy: float, scale: float = 1.0, angle: float = 0.0, w: int = W, h: int = H) -> np.ndarray:
    """Frame-to-crop similarity putting frame point (cx, cy) at the crop's centre (a stand-in for mouth_transforms)."""
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    a = np.array([[c, s], [-s, c]])
    t = np.array([w / 2, h / 2]) - a @ np.array([cx, cy])
    return np.hstack([a, t[:, None]])


def warped_mask(transform: np.ndarray, shape: tuple[int, int], settings: RenderSettings) -> np.ndarray:
    mask = feathered_mask(H, W, inner=settings.mask_inner, outer=settings.mask_outer)
    return cv2.warpAffine(mask, transform, (shape[1], shape[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)


class PCAStandIn:
    """Eigenlips stand-in (sklearn PCA on flattened crops) with the interface of features.eigenlips.Eigenlips."""

    def __init__(self, crops: np.ndarray, n_components: int = 20) -> None:
        from sklearn.decomposition import PCA

        self.shape = crops.shape[1:]
        self.pca = PCA(n_components, random_state=0).fit(crops.reshape(len(crops), -1).astype(np.float64))

    def transform(self, crops: np.ndarray) -> np.ndarray:
        return np.asarray(self.pca.transform(crops.reshape(len(crops), -1).astype(np.float64)))

    def inverse_transform(self, coefs: np.ndarray) -> np.ndarray:
        return np.clip(self.pca.inverse_transform(coefs).reshape(-1, *self.shape), 0, 255)


# ------------------------------------------------------------------------------------------------- unit tests


def test_feathered_mask_is_one_inside_zero_at_the_border_and_monotone() -> None:
    m = feathered_mask(H, W, inner=0.5, outer=0.9)
    assert m.dtype == np.float32 and m.shape == (H, W)
    assert m[H // 2, W // 2] == 1.0
    assert np.all(m[0] == 0) and np.all(m[-1] == 0) and np.all(m[:, 0] == 0) and np.all(m[:, -1] == 0)
    row = m[H // 2, W // 2 :]
    assert np.all(np.diff(row) <= 0) and 0 < row[int(0.7 * W / 2)] < 1
    with pytest.raises(InputShapeError):
        feathered_mask(H, W, inner=0.9, outer=0.5)


@settings(max_examples=30, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(0.3, 3.0), st.floats(-1.0, 1.0))
def test_invert_affine_is_the_inverse(tx: float, ty: float, scale: float, angle: float) -> None:
    m = similarity(tx, ty, scale, angle)
    inv = invert_affine(m)
    pts = np.array([[3.0, 4.0, 1.0], [-10.0, 20.0, 1.0]])
    back = (np.hstack([pts @ m.T, np.ones((2, 1))])) @ inv.T
    np.testing.assert_allclose(back, pts[:, :2], atol=1e-9)


def test_smooth_transforms_fills_gaps_and_reduces_jitter() -> None:
    rng = np.random.default_rng(0)
    n = 100
    truth = np.stack([similarity(150 + 0.2 * i, 200, 1.1) for i in range(n)])
    noisy = np.stack([similarity(150 + 0.2 * i + rng.normal(0, 1.0), 200 + rng.normal(0, 1.0), 1.1) for i in range(n)])
    valid = np.ones(n, dtype=bool)
    valid[40:45] = False
    noisy[40:45] = np.nan
    smooth = smooth_transforms(noisy, sigma_frames=2.0, valid=valid)
    assert np.all(np.isfinite(smooth))

    def centres(ms: np.ndarray) -> np.ndarray:
        return np.einsum("tij,j->ti", invert_affine(ms), np.array([W / 2, H / 2, 1.0]))

    err_noisy = np.abs(centres(noisy[valid]) - centres(truth[valid])).mean()
    err_smooth = np.abs(centres(smooth) - centres(truth)).mean()
    assert err_smooth < 0.6 * err_noisy
    np.testing.assert_allclose(smooth_transforms(truth, sigma_frames=0.0), truth, atol=1e-9)
    with pytest.raises(FaceNotFoundError):
        smooth_transforms(noisy, sigma_frames=1.0, valid=np.zeros(n, dtype=bool))


def test_paste_mouth_changes_only_the_mouth_place() -> None:
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    mouth = np.full((H, W, 3), 200.0, dtype=np.float32)
    m = similarity(90.3, 70.7, 1.3, 0.2)
    s = RenderSettings()
    out = paste_mouth(frame, mouth, m, feathered_mask(H, W, inner=s.mask_inner, outer=s.mask_outer))
    alpha = warped_mask(m, frame.shape[:2], s)
    assert np.array_equal(out[alpha == 0], frame[alpha == 0])
    inside = alpha > 0.999
    assert inside.sum() > 500 and np.all(out[inside] == 200)
    # A mouth half outside the frame is clipped, not an error.
    edge = paste_mouth(frame, mouth, similarity(2.0, 3.0), feathered_mask(H, W))
    assert edge.shape == frame.shape and not np.array_equal(edge, frame)
    with pytest.raises(InputShapeError):
        paste_mouth(frame, mouth[:10], m, feathered_mask(H, W))


def test_colour_match_removes_a_colour_cast() -> None:
    rng = np.random.default_rng(2)
    target = np.clip(rng.normal(150, 20, (H, W, 3)), 0, 255).astype(np.uint8)
    cast = np.clip(target.astype(np.float32) * np.array([0.8, 1.0, 1.15], np.float32) + 10, 0, 255)
    match = ColourMatch(ring_mask(H, W), alpha=1.0)
    match.update(cast, target)
    fixed = match.apply(cast)
    assert np.abs(fixed - target).mean() < 0.3 * np.abs(cast - target).mean()
    # Smoothing: a single outlier frame moves the correction only part of the way.
    slow = ColourMatch(ring_mask(H, W), alpha=0.2)
    slow.update(target.astype(np.float32), target)
    before = slow.offset.copy() if slow.offset is not None else None
    slow.update(cast, target)
    assert before is not None and slow.offset is not None and match.offset is not None
    np.testing.assert_allclose(slow.offset - before, 0.2 * (match.offset - before), rtol=1e-4, atol=1e-4)


def test_side_by_side_and_avatar_target() -> None:
    a = np.zeros((10, 12, 3), np.uint8)
    assert side_by_side(a, a + 1).shape == (10, 24, 3)
    with pytest.raises(InputShapeError):
        side_by_side(a, a[:5])
    t = avatar_target(a, similarity(6, 5), duration=1.01, fps=25.0)
    assert t.n_frames == 26 and t.still and len(list(t.frames)) == 26
    with pytest.raises(InputShapeError):
        avatar_target(a, similarity(6, 5), duration=0.0, fps=25.0)


def test_side_by_side_labels_are_white_text_on_an_outline_of_their_own_glyphs() -> None:
    grey = np.full((288, 360, 3), 120, np.uint8)
    out = side_by_side(grey, grey, ("original", "avlips: speech+au, neural, samples"))
    assert np.array_equal(out[60:], np.concatenate([grey, grey], axis=1)[60:])  # nothing drawn below the labels
    for panel in (out[:60, :360], out[:60, 360:]):
        white = np.argwhere(panel[..., 0] > 200)
        dark = np.argwhere(panel[..., 0] < 60)
        assert len(white) > 50 and len(dark) > 50
        # the outline hugs the text: no dark pixel more than 2 px beyond the white ones (OpenCV 5 had set a thicker
        # outline's glyphs apart, half a label's width off the text)
        assert dark[:, 1].max() <= white[:, 1].max() + 2 and dark[:, 1].min() >= white[:, 1].min() - 2


def test_resample_trajectory_follows_the_clock() -> None:
    traj = np.arange(40.0)[:, None] * np.array([[1.0, -2.0]])  # linear in time at 200 fps
    out = resample_trajectory(traj, 200.0, np.array([0.0, 0.04, 0.1]))
    np.testing.assert_allclose(out[:, 0], [0.0, 8.0, 20.0])
    np.testing.assert_allclose(resample_trajectory(traj, 200.0, np.array([0.04]), start=0.02)[:, 0], [4.0])
    with pytest.raises(InputShapeError, match="NaN"):
        resample_trajectory(np.full((3, 2), np.nan), 200.0, np.array([0.0]))


def test_render_frames_keeps_the_target_outside_the_mouth_and_review_is_side_by_side() -> None:
    rng = np.random.default_rng(3)
    crops = rng.integers(0, 256, (30, H, W, 3)).astype(np.uint8)
    eig = PCAStandIn(crops, n_components=5)
    frames = rng.integers(0, 256, (8, 100, 140, 3), dtype=np.uint8)
    target = RenderTarget(
        frames=frames,
        times=frame_times(8, 25.0),
        fps=25.0,
        transforms=np.stack([similarity(70, 60)] * 8),
        valid=np.array([True] * 7 + [False]),
    )
    traj = rng.standard_normal((64, 5)) * 100
    out = list(render_frames(eig, traj, 200.0, target, review=True))
    assert len(out) == 8 and out[0].shape == (100, 280, 3)
    assert np.array_equal(out[0][:, :140], frames[0])
    assert np.array_equal(out[7][:, 140:], frames[7]), "a frame without a face is passed through"
    alpha = warped_mask(similarity(70, 60), (100, 140), RenderSettings())
    assert np.array_equal(out[3][:, 140:][alpha == 0], frames[3][alpha == 0])
    assert not np.array_equal(out[3][:, 140:], frames[3])


# ------------------------------------------------------------------------------------------------- real data


def _true_trajectory_render(
    s1_videos: list[Path],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Render the true PCA trajectory of an s1 clip back into its own video; eigenlips fitted on other s1 clips."""
    rng = np.random.default_rng(0)
    fit = [read_video(p).frames for p in s1_videos[1:5]]
    base = similarity(157, 212, 0.9)  # where s1's mouth sits in GRID's 360x288 frames
    crops = np.concatenate([[cv2.warpAffine(f, base, (W, H)) for f in frames] for frames in fit])
    eig = PCAStandIn(crops, n_components=20)
    video = read_video(s1_videos[0])
    n = video.n_frames
    # Per-frame transforms with landmark-like jitter, as a tracker would give.
    transforms = np.stack(
        [similarity(157 + rng.normal(0, 0.5), 212 + rng.normal(0, 0.5), 0.9, rng.normal(0, 0.01)) for _ in range(n)]
    )
    own_crops = np.stack([cv2.warpAffine(f, m, (W, H)) for f, m in zip(video.frames, transforms, strict=True)])
    coefs = eig.transform(own_crops)
    t200 = frame_times(int(round(video.duration * 200)), 200.0)
    traj = resample_trajectory(coefs, 25.0, t200)  # the true trajectory on the feature clock
    target = RenderTarget(frames=video.frames, times=video.times, fps=video.fps, transforms=transforms)
    out = np.stack(list(render_frames(eig, traj, 200.0, target)))
    reconstructed = np.clip(np.rint(eig.inverse_transform(coefs)), 0, 255).astype(np.uint8)
    return video.frames, out, transforms, own_crops, reconstructed


@pytest.mark.realdata
def test_true_trajectory_reproduces_the_mouth_and_leaves_the_rest(s1_videos: list[Path]) -> None:
    frames, out, transforms, own_crops, reconstructed = _true_trajectory_render(s1_videos)
    assert out.shape == frames.shape
    s = RenderSettings()
    smoothed = smooth_transforms(transforms, sigma_frames=s.transform_sigma_s * 25.0)
    for i in range(0, len(frames), 7):
        alpha = warped_mask(smoothed[i], frames.shape[1:3], s)
        assert np.array_equal(out[i][alpha == 0], frames[i][alpha == 0]), f"frame {i} changed outside the mask"
    rendered_crops = np.stack([cv2.warpAffine(f, m, (W, H)) for f, m in zip(out, transforms, strict=True)])
    psnr = peak_signal_noise_ratio(own_crops, rendered_crops)
    ssim = float(
        np.mean([structural_similarity(a, b, channel_axis=2) for a, b in zip(own_crops, rendered_crops, strict=True)])
    )
    limit = peak_signal_noise_ratio(own_crops, reconstructed)  # what 20 eigenlips can do, before compositing
    print(f"mouth region vs original: PSNR {psnr:.2f} dB, SSIM {ssim:.3f} (eigenlips alone: PSNR {limit:.2f} dB)")
    assert psnr > 30.0 and ssim > 0.88
    assert psnr > limit - 1.5, "compositing (warps, colour match, smoothing) lost more than the eigenlips basis"


@pytest.mark.realdata
def test_rendered_mp4_has_duration_rate_and_audio(s1_videos: list[Path], tmp_path: Path) -> None:
    video = read_video(s1_videos[0])
    audio = read_audio(s1_videos[0])
    rng = np.random.default_rng(4)
    eig = PCAStandIn(rng.integers(0, 256, (25, H, W, 3)).astype(np.uint8), n_components=4)
    target = RenderTarget(
        frames=video.frames,
        times=video.times,
        fps=video.fps,
        transforms=np.stack([similarity(157, 212, 0.9)] * video.n_frames),
    )
    frames = render_frames(eig, np.zeros((600, 4)), 200.0, target, review=True)
    path = tmp_path / "out.mp4"
    write_video(path, frames, video.fps, audio=audio)
    with av.open(str(path)) as c:
        assert len(c.streams.audio) == 1 and c.streams.audio[0].codec_context.name == "aac"
        vs = c.streams.video[0]
        assert float(vs.average_rate) == pytest.approx(25.0)
        assert vs.width == 720 and vs.height == 288
        n = sum(1 for _ in c.decode(video=0))
    assert n == video.n_frames
    back = read_audio(path)
    assert back.duration == pytest.approx(audio.duration, abs=0.05)
    # the sound muxed is the driving sound (AAC: up to the encoder's delay and loss)
    mid = audio.samples.size // 2  # speech, not the silence before it
    ref = audio.samples[mid : mid + 4000]
    found = np.correlate(back.samples[mid - 4000 : mid + 8000], ref, mode="valid")
    lag = int(np.argmax(found)) - 4000
    assert abs(lag) <= 3000
    assert np.corrcoef(back.samples[mid + lag : mid + lag + 4000], ref)[0, 1] > 0.9


def test_a_still_target_with_a_constant_trajectory_gives_identical_frames() -> None:
    """Nothing flickers: with the head still and the mouth not moving, every frame is the same."""
    rng = np.random.default_rng(6)
    eig = PCAStandIn(rng.integers(0, 256, (20, H, W, 3)).astype(np.uint8), n_components=3)
    portrait = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    target = avatar_target(portrait, similarity(80, 70, 1.1, 0.1), duration=0.5, fps=25.0)
    frames = np.stack(list(render_frames(eig, np.tile([[30.0, -20.0, 5.0]], (100, 1)), 200.0, target)))
    assert frames.shape == (13, 120, 160, 3)
    assert not np.array_equal(frames[0], portrait)
    assert all(np.array_equal(f, frames[0]) for f in frames[1:])


def test_colour_smoothing_steadies_a_flickering_target() -> None:
    rng = np.random.default_rng(7)
    mouth = np.clip(rng.normal(140, 25, (H, W, 3)), 0, 255).astype(np.float32)
    ring = ring_mask(H, W)

    def offsets(alpha: float) -> np.ndarray:
        match = ColourMatch(ring, alpha=alpha)
        out = []
        for _ in range(40):
            target = np.clip(mouth + rng.normal(0, 6), 0, 255).astype(np.uint8)  # per-frame brightness flicker
            match.update(mouth, target)
            assert match.offset is not None
            out.append(match.offset.copy())
        return np.array(out)

    assert offsets(0.15)[10:, 0].std() < 0.6 * offsets(1.0)[10:, 0].std()
