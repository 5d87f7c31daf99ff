"""Matched sampling noise after the denoiser (``DenoiseSettings.noise_spp``, issue 29): the noise an M-sample render
would have, estimated from the frame's own samples."""

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.errors import ConfigError, InputError
from bslam.render.camera import Camera
from bslam.render.denoise import DenoiseSettings, matched_noise, noise_rng


def test_matched_noise_has_the_variance_of_m_samples():
    """Pixels whose n samples are known: the added noise's variance is the unbiased sample variance / M; a pixel
    whose samples agree gets none; the same z in R, G and B; reproducible from the seed."""
    rng = np.random.default_rng(5)
    h, w, n, M = 60, 80, 4, 16
    samples = rng.normal(0.5, 0.2, size=(h, w, n)).astype(np.float64)
    samples[:10] = 0.3  # noise-free rows (sunlit flat ground)
    L = np.repeat(samples.mean(axis=2)[..., None], 3, axis=2).astype(np.float32)  # grey: luminance = value
    m2 = (samples ** 2).mean(axis=2).astype(np.float32)
    out = matched_noise(L, L, m2, n, M, noise_rng(11))
    d = out - L
    assert np.array_equal(d[..., 0], d[..., 1]) and np.array_equal(d[..., 0], d[..., 2])
    assert np.abs(d[:10]).max() < 1e-6
    s2 = samples[10:].var(axis=2, ddof=1)
    assert np.mean(d[10:, :, 0] ** 2) == pytest.approx(np.mean(s2) / M, rel=0.05)
    assert np.array_equal(out, matched_noise(L, L, m2, n, M, noise_rng(11)))
    assert not np.array_equal(out, matched_noise(L, L, m2, n, M, noise_rng(12)))
    with pytest.raises(InputError, match="n_spp >= 2"):
        matched_noise(L, L, m2, 1, M, noise_rng(0))
    with pytest.raises(InputError, match="shapes"):
        matched_noise(L, L, m2[:5], n, M, noise_rng(0))


@pytest.mark.parametrize("bad", [-1, 1.5, True, "16", 5000])
def test_noise_spp_checked(bad):
    with pytest.raises(ConfigError, match="noise_spp"):
        DenoiseSettings(noise_spp=bad)


def test_noise_spp_off_keeps_the_settings_dict():
    assert "noise_spp" not in DenoiseSettings().to_dict()
    assert DenoiseSettings(noise_spp=32).to_dict()["noise_spp"] == 32


def test_renderer_adds_the_noise_of_an_m_sample_render(mi):
    """Through bslam_path's second-moment AOV (independent sampler): 4-spp denoised frames with ``noise_spp=16``
    carry, on top of the same seed's denoised frame, noise of the variance that 16-spp frames show from seed to
    seed (within 25 %), and none where the pixels have no sampling noise."""
    from bslam.render import Renderer
    from tests.test_render_integrator import _scene

    scene = _scene(mi)
    cam = Camera.from_fov(96, 72, 60.0)
    T = geo.look_at_cv([0.0, -5.0, 3.0], [0.3, 0.3, 0.3])
    kw = dict(spp=4, max_depth=2, sampler="independent")
    den = Renderer(scene, cam, denoise=True, **kw)
    noisy = Renderer(scene, cam, denoise=DenoiseSettings(noise_spp=16), **kw)
    assert noisy.integrator_desc.get("second_moment") is True and "second_moment" not in den.integrator_desc
    ref = Renderer(scene, cam, spp=16, max_depth=2, sampler="independent")
    lum = np.array([0.2126, 0.7152, 0.0722])
    added, seed_sq, still = [], [], []
    for s in range(4):
        a = noisy.render(T, seed=s) - den.render(T, seed=s)
        assert np.allclose(a[..., 0], a[..., 1], atol=1e-6) and np.allclose(a[..., 0], a[..., 2], atol=1e-6)  # grey
        added.append(a[..., 0])
        d = (ref.render(T, seed=10 + 2 * s) - ref.render(T, seed=11 + 2 * s)) @ lum
        seed_sq.append(d ** 2 / 2)  # per pixel: twice a 16-spp frame's variance, halved
        still.append(d == 0)
    added, seed_sq = np.stack(added), np.stack(seed_sq)
    ratio = np.mean(added ** 2) / np.mean(seed_sq)
    assert 0.75 < ratio < 1.25, ratio
    sky = np.all(still, axis=0)  # the sky seen directly: no sampling noise in any frame
    assert sky.sum() > 50 and np.abs(added[:, sky]).max() < 1e-6
    with pytest.raises(ConfigError, match="noise_spp"):
        Renderer(scene, cam, spp=4, max_depth=2, denoise=DenoiseSettings(noise_spp=16, n_levels=0))


def test_cli_noise_spp_and_lowpass_need_denoise():
    from types import SimpleNamespace

    from bslam.cli.render import _denoise_from_args

    def ns(**kw):
        return SimpleNamespace(**{"denoise": True, "noise_spp": None, "lowpass": None, "edge_spp": None,
                                  "edge_share": None, **kw})

    assert _denoise_from_args(ns()) is True
    assert _denoise_from_args(ns(noise_spp=32)) == DenoiseSettings(noise_spp=32)
    assert _denoise_from_args(ns(noise_spp=64, lowpass=0.0)) == DenoiseSettings(noise_spp=64, lowpass_sigma_px=0.0)
    with pytest.raises(ConfigError, match="--noise-spp needs --denoise"):
        _denoise_from_args(ns(denoise=False, noise_spp=32))
    with pytest.raises(ConfigError, match="--lowpass needs --denoise"):
        _denoise_from_args(ns(denoise=False, lowpass=0.0))
    assert _denoise_from_args(ns(edge_spp=16, lowpass=0.0)) == DenoiseSettings(edge_spp=16, lowpass_sigma_px=0.0)
    with pytest.raises(ConfigError, match="--edge-spp needs --denoise"):
        _denoise_from_args(ns(denoise=False, edge_spp=16))
    with pytest.raises(ConfigError, match="cannot be combined"):
        _denoise_from_args(ns(edge_spp=16, noise_spp=64))
    # --edge-share: the refined share, with --edge-spp only, in (0, 1]
    assert _denoise_from_args(ns(edge_spp=16, edge_share=0.2)) == DenoiseSettings(edge_spp=16, edge_share=0.2)
    with pytest.raises(ConfigError, match="--edge-share needs --edge-spp"):
        _denoise_from_args(ns(edge_share=0.2))
    for bad in (0.0, 1.5, float("nan"), -0.1):
        with pytest.raises(ConfigError, match="--edge-share must be"):
            _denoise_from_args(ns(edge_spp=16, edge_share=bad))
