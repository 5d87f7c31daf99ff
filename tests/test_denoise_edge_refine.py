"""Edge refinement before the denoiser (``DenoiseSettings.edge_spp``, issue 29): the noisiest pixels of a first pass
get more samples of an independent seed."""

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.effects.photometric import luminance
from bslam.errors import ConfigError, InputError
from bslam.render.camera import Camera
from bslam.render.denoise import DenoiseSettings, edge_pixels, edge_seed


def test_edge_pixels_take_the_strongest_encoded_gradients():
    """The share of pixels with the largest Sobel gradient of Y^(1/2.4): a dark step ranks above a bright step of the
    same linear height (the display encoding's slope), flat pixels never; a global gain changes nothing."""
    h, w = 20, 40
    Y = np.full((h, w), 0.5)
    Y[:, 10:] = 0.52  # bright step of 0.02 at column 10: 0.012 after the encoding
    Y[:, 20:] = 0.02  # a large step down at 20: 0.57
    Y[:, 32:] = 0.04  # a dark step of 0.02 at column 32: 0.066
    cols = lambda sel: set(np.unique(sel % w).tolist())  # noqa: E731
    assert cols(edge_pixels(Y, 2 / w)) == {19, 20}
    sel4 = edge_pixels(Y, 4 / w)
    assert cols(sel4) == {19, 20, 31, 32} and len(sel4) == 4 * h  # the dark step before the bright one
    assert cols(edge_pixels(Y, 6 / w)) == {9, 10, 19, 20, 31, 32}
    assert np.array_equal(sel4, np.sort(sel4)) and sel4.dtype == np.int64
    assert np.array_equal(edge_pixels(Y * 7.0, 4 / w), sel4)  # exposure: the same choice
    assert len(edge_pixels(Y, 1.0)) == h * w
    with pytest.raises(InputError, match="share"):
        edge_pixels(Y, 0.0)
    with pytest.raises(InputError, match="shape"):
        edge_pixels(np.zeros((4, 4, 3)), 0.1)


def test_edge_seed_is_another_stream():
    assert edge_seed(0) != 0 and edge_seed(0) != edge_seed(1) and edge_seed(5) == edge_seed(5)


@pytest.mark.parametrize("kw, match", [({"edge_spp": -1}, "edge_spp"), ({"edge_spp": 2.0}, "edge_spp"),
                                       ({"edge_spp": 16, "edge_share": 0.0}, "edge_share"),
                                       ({"edge_spp": 16, "edge_share": 1.5}, "edge_share"),
                                       ({"edge_spp": 16, "noise_spp": 64}, "cannot be combined")])
def test_edge_settings_checked(kw, match):
    with pytest.raises(ConfigError, match=match):
        DenoiseSettings(**kw)


def test_edge_refinement_off_keeps_the_settings_dict():
    d = DenoiseSettings().to_dict()
    assert "edge_spp" not in d and "edge_share" not in d
    assert DenoiseSettings(edge_spp=16).to_dict()["edge_spp"] == 16
    assert DenoiseSettings(edge_spp=16, edge_share=0.2).to_dict()["edge_share"] == 0.2


def test_renderer_refines_the_strongest_edges(mi):
    """4 spp + 16 more at the strongest-gradient 10 % of the filtered frame: those pixels are the plain mean of their
    20 samples (error against a 256-spp reference about 4/20 of a raw 4-spp frame's there, independent sampler; the
    bounds 0.1-0.35 hold the chi-square spread of ~700 pixels x 3 frames), every other pixel is the filtered frame's
    bytes; the same seed renders the same bytes."""
    from bslam.render import Renderer
    from tests.test_render_integrator import _scene

    scene = _scene(mi)
    cam = Camera.from_fov(96, 72, 60.0)
    T = geo.look_at_cv([0.0, -5.0, 3.0], [0.3, 0.3, 0.3])
    kw = dict(spp=4, max_depth=2, sampler="independent")
    plain = Renderer(scene, cam, denoise=DenoiseSettings(lowpass_sigma_px=0.0), **kw)
    edge = Renderer(scene, cam, denoise=DenoiseSettings(lowpass_sigma_px=0.0, edge_spp=16), **kw)
    raw4 = Renderer(scene, cam, **kw)
    assert edge.settings()["denoise"]["edge_spp"] == 16 and "edge_spp" not in plain.settings()["denoise"]
    ref = Renderer(scene, cam, spp=256, max_depth=2, sampler="independent").render(T, seed=99)
    lum = np.array([0.2126, 0.7152, 0.0722])
    e_raw, e_edge = [], []
    for s in range(3):
        a, b = plain.render(T, seed=s), edge.render(T, seed=s)
        assert np.array_equal(b, edge.render(T, seed=s))
        changed = np.any(a != b, axis=2)
        sel = np.zeros(a.shape[:2], bool).ravel()
        sel[edge_pixels(luminance(a), 0.1)] = True
        sel = sel.reshape(a.shape[:2])
        # only the chosen pixels change, and most of them (a chosen sky pixel keeps its noise-free value)
        assert not (changed & ~sel).any() and changed.sum() > 0.8 * sel.sum()
        e_edge.append(((b - ref) @ lum)[sel])
        e_raw.append(((raw4.render(T, seed=50 + s) - ref) @ lum)[sel])
    ratio = np.mean(np.concatenate(e_edge) ** 2) / np.mean(np.concatenate(e_raw) ** 2)
    assert 0.1 < ratio < 0.35, ratio
    with pytest.raises(ConfigError, match="edge_spp"):
        Renderer(scene, cam, spp=4, max_depth=2, denoise=DenoiseSettings(edge_spp=16, n_levels=0))


def test_kernel_renders_a_pixel_subset_as_the_full_frame(mi):
    """render_pose_table with ``pixels``: the listed pixels' means with the same seed's samples of those pixels are
    statistically those of the full frame (same expected value; independent sampler), and bad lists are refused."""
    from bslam.effects.timesampled import render_pose_table
    from bslam.render import Renderer
    from tests.test_render_integrator import _scene

    scene = _scene(mi)
    cam = Camera.from_fov(48, 36, 60.0)
    T = geo.look_at_cv([0.0, -5.0, 3.0], [0.3, 0.3, 0.3])
    r = Renderer(scene, cam, spp=64, max_depth=2, sampler="independent")
    q, t = r._pose_table(np.broadcast_to(T, (36, 1, 4, 4)))
    full = render_pose_table(scene, r.helper_sensor, r.integrator, q, t, spp=64, seed=3, motion_blur=False)
    sel = np.array([0, 5, 100, 48 * 20 + 7, 48 * 36 - 1])
    sub = render_pose_table(scene, r.helper_sensor, r.integrator, q, t, spp=64, seed=4, motion_blur=False,
                            pixels=sel)
    assert sub.shape == (5, full.shape[2])
    flat = full.reshape(-1, full.shape[2])
    assert np.allclose(sub[:, :3], flat[sel, :3], rtol=0.25, atol=0.02)
    for bad in (np.array([], dtype=np.int64), np.array([48 * 36]), np.array([-1]), np.array([0.5])):
        with pytest.raises(InputError, match="pixels"):
            render_pose_table(scene, r.helper_sensor, r.integrator, q, t, spp=4, seed=0, motion_blur=False,
                              pixels=bad)


def test_time_sampled_frames_refine_their_edges_too(mi):
    """The rolling-shutter kernel path (render_knots, two knots per row): the same refinement, only the chosen
    pixels change against the same frame without it."""
    from bslam.render import Renderer
    from tests.test_render_integrator import _scene

    scene = _scene(mi)
    cam = Camera.from_fov(64, 48, 60.0)
    T0 = geo.look_at_cv([0.0, -5.0, 3.0], [0.3, 0.3, 0.3])
    T1 = T0.copy()
    T1[0, 3] += 0.05
    knots = np.stack([np.broadcast_to(T0, (48, 4, 4)), np.broadcast_to(T1, (48, 4, 4))], axis=1)
    kw = dict(spp=4, max_depth=2, sampler="independent")
    plain = Renderer(scene, cam, denoise=DenoiseSettings(lowpass_sigma_px=0.0), **kw)
    edge = Renderer(scene, cam, denoise=DenoiseSettings(lowpass_sigma_px=0.0, edge_spp=16, edge_share=0.2), **kw)
    a = plain.render_knots(knots, seed=3, motion_blur=True, time_samples=2)
    b = edge.render_knots(knots, seed=3, motion_blur=True, time_samples=2)
    sel = np.zeros(64 * 48, bool)
    sel[edge_pixels(luminance(a), 0.2)] = True
    changed = np.any(a != b, axis=2).ravel()
    assert not (changed & ~sel).any() and changed.sum() > 0.5 * sel.sum()
