"""Glare: bloom energy and fall-off around a bright spot, ghost placement, no-op without bright pixels."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from bslam.camera import Camera
from bslam.effects.glare import GlareSettings, _gaussian, apply_glare, bloom
from bslam.effects.photometric import PhotometricSettings, SensorPipeline
from bslam.errors import ConfigError

H, W = 240, 320


def _spot(u, v, radius=3.0, level=1e4, base=0.2):
    L = np.full((H, W, 3), base, np.float32)
    uu, vv = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    L[(uu - u) ** 2 + (vv - v) ** 2 <= radius**2] = level
    return L


def _ring_means(img, u, v, radii):
    uu, vv = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.hypot(uu - u, vv - v)
    return np.array([img[(d >= a) & (d < b)].mean() for a, b in zip(radii[:-1], radii[1:])])


def test_nothing_happens_without_bright_pixels():
    L = np.random.default_rng(0).random((H, W, 3)).astype(np.float32) * 5.0  # all below threshold 10
    out, info = apply_glare(L, GlareSettings(enabled=True))
    assert np.array_equal(out, L) and out is not L
    assert info["bright_pixels"] == 0 and info["bright_energy"] == 0.0


def test_bloom_adds_energy_around_spot_and_falls_off():
    s = GlareSettings(enabled=True, ghost_strength=0.0)
    u, v = 160.0, 120.0
    L = _spot(u, v)
    out, info = apply_glare(L, s)
    added = (out - L)[..., 1]
    assert added.min() >= 0
    rings = _ring_means(added, u, v, [6, 10, 20, 40, 80, 110])
    assert np.all(np.diff(rings) < 0) and rings[-1] > 0  # monotone fall-off, long tail
    # energy: strength * sum(B) spread (minus what leaves the 320x240 image for the widest Gaussian)
    B = np.maximum(L[..., 1] - s.threshold, 0).sum()
    assert info["bright_energy"] == pytest.approx(3 * B, rel=1e-6)
    assert added.sum() == pytest.approx(s.strength * B, rel=0.08)
    assert added.sum() <= s.strength * B * (1 + 1e-5)


def test_bloom_energy_conserved_with_small_psf():
    s = GlareSettings(enabled=True, sigmas_px=(2.0, 6.0), weights=(1.0, 1.0), ghost_strength=0.0)
    L = _spot(160, 120)
    out, _ = apply_glare(L, s)
    B = np.maximum(L - s.threshold, 0).sum()
    assert (out - L).sum() == pytest.approx(s.strength * B, rel=1e-3)


@pytest.mark.parametrize("sigma", [8.0, 24.0, 60.0])
def test_pyramid_gaussian_matches_direct_blur(sigma):
    img = np.zeros((H, W), np.float32)
    img[100:104, 150:153] = 1000.0
    direct = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_CONSTANT)
    fast = _gaussian(img, sigma)
    assert np.abs(fast - direct).max() < 0.06 * direct.max()  # block phase of the downsampled pyramid
    assert fast.sum() == pytest.approx(direct.sum(), rel=0.02)


def test_ghosts_lie_on_the_line_through_the_centre():
    s = GlareSettings(enabled=True, strength=0.0, ghost_positions=(-0.8,), ghost_radii_px=(10.0,),
                      ghost_strength=0.01)
    su, sv = 260.0, 60.0
    L = _spot(su, sv, base=0.0)
    out, info = apply_glare(L, s)
    assert info["source_uv"] == pytest.approx((su, sv), abs=0.01)  # centroid of the bright spot
    ghost = (out - L)[..., 1]
    ghost[L[..., 1] > 0] = 0
    vs, us = np.nonzero(ghost)
    w = ghost[vs, us]
    c = np.array([W / 2, H / 2])
    expect = c - 0.8 * (np.array([su, sv]) - c)
    got = np.array([(us + 0.5) @ w / w.sum(), (vs + 0.5) @ w / w.sum()])
    np.testing.assert_allclose(got, expect, atol=0.05)
    # disc energy = ghost_strength * bright energy per channel, tinted
    e = info["bright_energy"] / 3
    scale = W / 640.0
    r = 10.0 * scale
    assert ghost.sum() == pytest.approx(0.01 * e * s.ghost_tint[1], rel=0.05)
    # support: radius r plus half the soft rim (0.3 r)
    assert np.count_nonzero(ghost) == pytest.approx(math.pi * (1.15 * r) ** 2, rel=0.15)
    # an explicit sun_pixel moves the ghosts
    out2, info2 = apply_glare(L, s, sun_pixel=(100.0, 200.0))
    assert info2["source_uv"] == (100.0, 200.0)
    assert not np.array_equal(out2, out)


def test_glare_is_deterministic_and_gray_works():
    s = GlareSettings(enabled=True)
    L = _spot(40, 30)
    a, _ = apply_glare(L, s)
    b, _ = apply_glare(L, s)
    assert a.tobytes() == b.tobytes()
    g, _ = apply_glare(L[..., 1], s)
    assert g.shape == (H, W)
    # gray input, no ghosts: exactly L + strength * (P * B)
    s0 = GlareSettings(enabled=True, ghost_strength=0.0)
    g0, _ = apply_glare(L[..., 1], s0)
    B = np.maximum(L[..., 1] - s0.threshold, 0)
    np.testing.assert_allclose(g0, L[..., 1] + s0.strength * bloom(B, s0), rtol=1e-6)
    # the gray bloom equals the green channel of the RGB bloom (same PSF per channel)
    rgb0, _ = apply_glare(L, s0)
    np.testing.assert_allclose(rgb0[..., 1], g0, rtol=1e-5, atol=1e-6)
    assert not np.allclose(g, g0)  # ghosts added something


def test_pipeline_with_glare_brightens_around_sun():
    cam = Camera.from_fov(W, H, 70.0)
    L = _spot(200, 80, radius=4.0, level=2e4, base=0.05)
    plain = SensorPipeline(PhotometricSettings(), cam, np.random.default_rng(0))
    glare = SensorPipeline(PhotometricSettings(glare=GlareSettings(enabled=True)), cam, np.random.default_rng(0))
    a, _ = plain.process(L, 10.0, 1.0, sun_pixel=(200, 80))
    b, st = glare.process(L, 10.0, 1.0, sun_pixel=(200, 80))
    assert st["glare_bright_pixels"] > 0
    ring_a = _ring_means(a.astype(float), 200, 80, [8, 20, 40])
    ring_b = _ring_means(b.astype(float), 200, 80, [8, 20, 40])
    assert np.all(ring_b > ring_a + 5)  # clearly visible halo
    dark = np.full((H, W, 3), 0.05, np.float32)
    assert np.array_equal(glare.process(dark, 10.0, 1.0)[0], plain.process(dark, 10.0, 1.0)[0])


def test_glare_settings_validation():
    with pytest.raises(ConfigError, match="unknown"):
        GlareSettings.from_dict({"bogus": 1}, source="cfg.toml")
    with pytest.raises(ConfigError):
        GlareSettings(sigmas_px=(1.0, 2.0), weights=(1.0,))
    with pytest.raises(ConfigError):
        GlareSettings(strength=-1.0)
    with pytest.raises(ConfigError):
        GlareSettings(ghost_tint=(1.0, 1.0))
    s = GlareSettings(enabled=True, sigmas_px=[1, 2], weights=[1, 1])
    assert GlareSettings.from_dict(s.to_dict()) == s


def test_cropped_bloom_equals_full_image_convolution():
    s = GlareSettings(enabled=True, sigmas_px=(3.0, 7.0), weights=(2.0, 1.0), ghost_strength=0.0)
    B = np.zeros((H, W, 3), np.float32)
    B[5:9, 300:316] = (100.0, 50.0, 10.0)  # near the top-right border
    B[150:152, 40:42] = 30.0
    scale = W / 640.0
    full = sum(wt / 3.0 * cv2.GaussianBlur(B, (0, 0), sigmaX=sg * scale, sigmaY=sg * scale,
                                          borderType=cv2.BORDER_CONSTANT) for sg, wt in zip(s.sigmas_px, s.weights))
    np.testing.assert_allclose(bloom(B, s), full, atol=1e-4 * full.max())


def test_sun_pixel_from_direction():
    from bslam.effects.glare import sun_pixel_from_direction
    from bslam.geometry import look_at_cv

    cam = Camera(320, 240, 200.0, 200.0, 150.0, 130.0)
    T = look_at_cv([0, 0, 1.5], [10, 0, 1.5])  # looking along +X, Z up
    assert sun_pixel_from_direction(cam, T, [1, 0, 0]) == pytest.approx((150.0, 130.0))
    # 10 deg elevation: above the principal point by fy tan(10 deg); 20 deg to the left (+Y)
    u, v = sun_pixel_from_direction(cam, T, [1, 0, math.tan(math.radians(10))])
    assert (u, v) == pytest.approx((150.0, 130.0 - 200.0 * math.tan(math.radians(10))))
    u, _ = sun_pixel_from_direction(cam, T, [1, math.tan(math.radians(20)), 0])
    assert u == pytest.approx(150.0 - 200.0 * math.tan(math.radians(20)))
    assert sun_pixel_from_direction(cam, T, [-1, 0, 0.2]) is None  # behind
