"""bslam_bitmap (bslam.scenes.mipmap): pyramid and atlas, equality with Mitsuba's bitmap up close, the
pixel-footprint average far away, and the loader's swap of bitmap textures."""

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.effects.photometric import srgb_decode
from bslam.render.camera import Camera
from bslam.scenes import mipmap as mm
from bslam.scenes.build import texture_png_bytes


def test_pyramid_sizes_and_means():
    rng = np.random.default_rng(0)
    img = rng.random((64, 32, 3))
    lv = mm.build_pyramid(img)
    assert [x.shape[:2] for x in lv] == [(64, 32), (32, 16), (16, 8), (8, 4), (4, 2), (2, 1), (1, 1)]
    for x in lv:
        assert np.allclose(x.mean(axis=(0, 1)), img.mean(axis=(0, 1)))
    odd = mm.build_pyramid(rng.random((5, 3, 1)))
    assert odd[-1].shape == (1, 1, 1) and [x.shape[:2] for x in odd] == [(5, 3), (2, 1), (1, 1)]


def test_atlas_holds_every_level_with_its_wrap_border():
    rng = np.random.default_rng(1)
    lv = mm.build_pyramid(rng.random((16, 8, 3)))
    for wrap in ("repeat", "clamp"):
        atlas, table = mm.pack_atlas(lv, wrap)
        for x, (x0, y0, w, h) in zip(lv, table):
            x0, y0, w, h = int(x0), int(y0), int(w), int(h)
            assert (h, w) == x.shape[:2]
            assert np.allclose(atlas[y0:y0 + h, x0:x0 + w], x, atol=1e-6)
            left = atlas[y0:y0 + h, x0 - 1]
            assert np.allclose(left, x[:, -1] if wrap == "repeat" else x[:, 0], atol=1e-6)


def test_read_image_linear_formats(tmp_path):
    import cv2

    g = np.full((4, 4), 128, np.uint8)
    cv2.imwrite(str(tmp_path / "g.png"), g)
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[..., 2] = 255  # red in OpenCV's BGRA
    cv2.imwrite(str(tmp_path / "c.png"), rgba)
    g16 = np.full((4, 4), 65535, np.uint16)
    cv2.imwrite(str(tmp_path / "w.png"), g16)
    a = mm.read_image_linear(tmp_path / "g.png")
    assert a.shape == (4, 4, 3) and np.allclose(a, srgb_decode(np.array(128 / 255)))
    assert np.allclose(mm.read_image_linear(tmp_path / "g.png", raw=True), 128 / 255)
    assert np.allclose(mm.read_image_linear(tmp_path / "c.png")[0, 0], [1, 0, 0])
    assert np.allclose(mm.read_image_linear(tmp_path / "w.png"), 1.0)


@pytest.fixture(scope="module")
def mi():
    from bslam.backend import mitsuba

    m = mitsuba()
    if not m.variant().startswith(("llvm_", "cuda_")):
        pytest.skip("bslam_bitmap needs a JIT variant")
    return m


def _checker_scene(tmp_path, n=256, cells=64):
    """A 10 m x 10 m wall (y = 0 plane facing -y) with a fine black/white checkerboard."""
    img = ((np.add.outer(np.arange(n) * cells // n, np.arange(n) * cells // n) % 2) * 1.0)[..., None].repeat(3, 2)
    img[: n // 2, : n // 2, 0] *= 0.5  # an asymmetric quadrant: catches flipped axes
    (tmp_path / "chk.png").write_bytes(texture_png_bytes(img))
    xml = tmp_path / "wall.xml"
    xml.write_text("""<scene version="3.0.0"><emitter type="constant"/>
      <shape type="rectangle"><transform name="to_world"><scale x="5" y="5"/><rotate x="1" angle="90"/></transform>
      <bsdf type="diffuse"><texture type="bitmap" name="reflectance"><string name="filename" value="chk.png"/>
      </texture></bsdf></shape></scene>""")
    return xml


def _render(mi, h, dist, spp, seed, W=40, fov=20.0):
    """The primary hit's albedo (the texture as the camera sees it, no lighting noise)."""
    from bslam.render.integrator import integrator_dict, register

    register()
    cam = Camera.from_fov(W, W, fov)
    T = geo.look_at_cv([0.0, -dist, 0.0], [0.0, 0.0, 0.0], up=(0.0, 0.0, 1.0))
    sensor = mi.load_dict({
        "type": "perspective", "to_world": mi.ScalarTransform4f(geo.mitsuba_from_cv(T)), **cam.mitsuba_params(),
        "sampler": {"type": "independent", "sample_count": spp},
        "film": {"type": "hdrfilm", "width": W, "height": W, "rfilter": {"type": "box"}}})
    integ = mi.load_dict(integrator_dict(1, aovs=True))
    return np.array(mi.render(h.scene, sensor=sensor, integrator=integ, spp=spp, seed=seed))[..., 3:6]


def test_loader_swaps_bitmap_and_matches_it_up_close(mi, tmp_path):
    from bslam.scenes import load_scene

    xml = _checker_scene(tmp_path)
    hm = load_scene(xml)
    hb = load_scene(xml, texture_filter="bitmap")
    assert hm.texture_filter == "mipmap" and hb.texture_filter == "bitmap"
    assert "BslamBitmap" in str(hm.scene.shapes()[0].bsdf())
    # up close a texel covers many pixels: level 0, the same bilinear lookup as Mitsuba's bitmap
    a = _render(mi, hm, 0.6, 16, 3)
    b = _render(mi, hb, 0.6, 16, 3)
    assert np.abs(a - b).max() < 2e-3 * max(b.max(), 1e-6) + 1e-4


def test_far_away_gives_the_footprint_average_without_noise(mi, tmp_path):
    from bslam.scenes import load_scene

    xml = _checker_scene(tmp_path)
    hm = load_scene(xml)
    hb = load_scene(xml, texture_filter="bitmap")
    # 40 px over 20 deg at 25 m: the wall fills the view, a pixel sees 0.22 m = 1.4 checker cells
    m1, m2 = (_render(mi, hm, 25.0, 4, s) for s in (1, 2))
    b1, b2 = (_render(mi, hb, 25.0, 4, s) for s in (1, 2))
    noise_m = np.std(m1 - m2)
    noise_b = np.std(b1 - b2)
    assert noise_b > 3 * noise_m, (noise_m, noise_b)  # measured: 0.26 vs 0.056
    # and the mean is the texture's (same expectation as the unfiltered lookups)
    assert m1.mean() == pytest.approx(b1.mean(), rel=0.02)


def test_loader_keeps_bitmap_for_options_it_lacks(mi, tmp_path):
    from bslam.scenes import load_scene

    xml = _checker_scene(tmp_path)
    text = xml.read_text().replace('value="chk.png"/>', 'value="chk.png"/><transform name="to_uv"><scale x="2"/></transform>')
    x2 = tmp_path / "wall_uv.xml"
    x2.write_text(text)
    assert load_scene(x2).texture_filter == "bitmap"
    with pytest.raises(Exception, match="texture_filter"):
        load_scene(xml, texture_filter="trilinear")
