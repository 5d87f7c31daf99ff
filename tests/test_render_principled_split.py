"""Baked lighting on Mitsuba's ``principled`` (issue 31 item 2): its diffuse part evaluated by our own model
(:func:`bslam.render.lobes.principled_diffuse`), so its lanes take the bake instead of the whole path."""

from __future__ import annotations

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera

BASE = [0.6, 0.3, 0.1]


def _dirs(rng, n):
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("twosided", [True, False])
def test_diffuse_part_is_principled_without_its_specular(mi, twosided):
    """At ``specular = 0`` (eta 1: no Fresnel reflection) and no metal or coat, principled is its diffuse, retro-
    reflection and sheen lobes alone: ours equals Mitsuba's eval to float precision, front and back; with the
    specular, metal and coat lobes the rest ``f - f_d`` is never negative."""
    import drjit as dr

    from bslam.render import lobes as bi

    rng = np.random.default_rng(0)
    n = 4000
    wi, wo = _dirs(rng, n), _dirs(rng, n)
    back = rng.random(n) < 0.3
    wi[back, 2] *= -1
    wo[back, 2] *= -1
    wo[rng.random(n) < 0.1, 2] *= -1  # some transmission-side directions: no diffuse there
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(*(wi[:, k] for k in range(3)))
    si.sh_frame = mi.Frame3f(mi.Vector3f(0.0, 0.0, 1.0))
    si.n = mi.Normal3f(0.0, 0.0, 1.0)
    W = mi.Vector3f(*(wo[:, k] for k in range(3)))
    cases = [({"metallic": 0.0, "roughness": 0.3, "specular": 0.0}, True),
             ({"metallic": 0.0, "roughness": 0.9, "specular": 0.0, "sheen": 0.6, "sheen_tint": 0.4}, True),
             ({"metallic": 0.5, "roughness": 0.2, "specular": 0.5}, False),
             ({"metallic": 0.2, "roughness": 0.5, "specular": 0.5, "sheen": 0.3, "clearcoat": 0.5,
               "clearcoat_gloss": 0.7}, False)]
    for params, exact in cases:
        d = {"type": "principled", "base_color": {"type": "rgb", "value": BASE}, "sheen_tint": 0.0, **params}
        b = mi.load_dict({"type": "twosided", "bsdf": d} if twosided else d)
        splits = bi.principled_splits(mi, [b])
        assert len(splits) == 1 and splits[0][1]["twosided"] == twosided
        ptr = mi.BSDFPtr(b)
        pr = bi.principled_params(mi, dr, ptr, splits, mi.Bool(True))
        fd = np.array(bi.principled_diffuse(mi, dr, si, ptr, W, pr, mi.Bool(True)))
        f = np.array(b.eval(mi.BSDFContext(), si, W))
        if exact:
            assert np.abs(f - fd).max() < 1e-5 * max(f.max(), 1.0), params
            assert fd.max() > 0.05
        else:
            assert (f - fd).min() > -1e-5 * f.max(), params
            assert (f - fd).max() > 0.1  # the glossy part is there


def test_principled_splits_only_what_it_can_evaluate(mi):
    from bslam.render import lobes as bi

    ok = mi.load_dict({"type": "principled", "roughness": 0.4, "base_color": {"type": "checkerboard"}})
    glass = mi.load_dict({"type": "principled", "roughness": 0.4, "spec_trans": 0.5})
    flat = mi.load_dict({"type": "principled", "roughness": 0.4, "flatness": 0.3})
    rough_tex = mi.load_dict({"type": "principled", "roughness": {"type": "checkerboard"}})
    plastic = mi.load_dict({"type": "roughplastic"})
    got = [b for b, _ in bi.principled_splits(mi, [ok, glass, flat, rough_tex, plastic])]
    assert len(got) == 1 and got[0] is ok


def test_principled_as_the_addon_writes_it_is_split(mi):
    """The add-on writes ``sheen_tint`` (and ``spec_tint``) as an RGB colour, white, beside ``sheen = 0``: such a
    BSDF is split (before, the colour made every exported principled BSDF unsplit, so baked lighting traced their
    whole path: no bake on a Blender export). A grey tint with sheen is read as its value; a coloured one with sheen
    keeps the BSDF unsplit."""
    from bslam.render import lobes as bi

    def pr(**kw):
        return mi.load_dict({"type": "twosided", "bsdf": {"type": "principled", "roughness": 0.5, **kw}})

    white = {"type": "rgb", "value": [1.0, 1.0, 1.0]}
    addon = pr(sheen=0.0, sheen_tint=white, spec_tint={"type": "rgb", "value": [0.0, 0.0, 0.0]})
    grey = pr(sheen=0.4, sheen_tint={"type": "rgb", "value": [0.5, 0.5, 0.5]})
    tinted = pr(sheen=0.4, sheen_tint={"type": "rgb", "value": [0.9, 0.2, 0.1]})
    tinted_off = pr(sheen=0.0, sheen_tint={"type": "rgb", "value": [0.9, 0.2, 0.1]})
    got = {id(b): v for b, v in bi.principled_splits(mi, [addon, grey, tinted, tinted_off])}
    assert set(got) == {id(addon), id(grey), id(tinted_off)}
    assert got[id(addon)]["sheen"] == 0.0 and got[id(grey)]["sheen_tint"] == 0.5
    assert got[id(tinted_off)]["sheen_tint"] == 0.0


@pytest.mark.parametrize("theta_deg", [0.0, 45.0, 80.0])
def test_glossy_part_sampled_from_its_ggx_lobe(mi, theta_deg):
    """The glossy part's sampling (:func:`principled_glossy_sample`): its pdf is a density (integrates to <= 1 over
    the hemisphere, ~1 where the mirror rarely leaves it) equal to :func:`principled_glossy_pdf` at the sampled
    direction; ``(f - f_d) / p`` estimates the same glossy albedo as sampling the whole BSDF (to 3 %), with at least
    2x lower variance (Blender's default Principled, roughness 0.5, specular 0.5); from behind a twosided BSDF the
    directions stay on the viewer's side."""
    import drjit as dr

    from bslam.render import lobes as bi

    n = 100_000
    rng = np.random.default_rng(1)
    b = mi.load_dict({"type": "twosided", "bsdf": {"type": "principled", "roughness": 0.5, "specular": 0.5,
                                                    "base_color": {"type": "rgb", "value": BASE}}})
    splits = bi.principled_splits(mi, [b])
    ptr = mi.BSDFPtr(b)
    pr = bi.principled_params(mi, dr, ptr, splits, mi.Bool(True))
    th = np.radians(theta_deg)
    for side in (1.0, -1.0):
        si = dr.zeros(mi.SurfaceInteraction3f, n)
        si.wi = mi.Vector3f(float(np.sin(th)), 0.0, float(side * np.cos(th)))
        si.sh_frame = mi.Frame3f(mi.Vector3f(0.0, 0.0, 1.0))
        si.n = mi.Normal3f(0.0, 0.0, 1.0)
        u2 = mi.Point2f(rng.random(n), rng.random(n))
        wo, pdf = bi.principled_glossy_sample(mi, dr, si, pr, u2)
        ok = np.array(pdf) > 0
        assert ok.mean() > 0.8
        assert np.all(np.sign(np.array(wo.z))[ok] == side)
        assert np.allclose(np.array(bi.principled_glossy_pdf(mi, dr, si, pr, wo))[ok], np.array(pdf)[ok],
                           rtol=1e-3)
        # the density over the hemisphere (uniform directions on the viewer's side)
        v = _dirs(rng, n)
        v[:, 2] *= side
        pu = np.array(bi.principled_glossy_pdf(mi, dr, si, pr, mi.Vector3f(*(v[:, k] for k in range(3)))))
        integral = pu.mean() * 2.0 * np.pi
        assert 0.8 < integral <= 1.02, integral
        ctx = mi.BSDFContext()
        fg = b.eval(ctx, si, wo) - bi.principled_diffuse(mi, dr, si, ptr, wo, pr, mi.Bool(True))
        g = np.where(ok, np.array(fg[0]) / np.maximum(np.array(pdf), 1e-30), 0.0)
        bs, w = b.sample(ctx, si, mi.Float(rng.random(n)), mi.Point2f(rng.random(n), rng.random(n)))
        fd = bi.principled_diffuse(mi, dr, si, ptr, bs.wo, pr, mi.Bool(True))
        h = np.where(np.array(bs.pdf) > 0, np.array((w - fd / dr.maximum(bs.pdf, 1e-30))[0]), 0.0)
        assert abs(g.mean() - h.mean()) < 0.03 * h.mean(), (g.mean(), h.mean())
        assert g.var() < 0.5 * h.var(), (g.var(), h.var())


def _floor_scene(mi, bsdf):
    from tests.test_render_bake import _glossy_scene

    return _glossy_scene(mi, 0, bsdf=bsdf)


def test_principled_floor_takes_the_bake(mi, tmp_path, monkeypatch):
    """Blender's default material (Principled, roughness 0.5, metallic 0, as the add-on exports it; and a metallic
    0.5 one for the means): the baked frame agrees with the path-traced one (means to 3 %) and, at 4 spp, is far less
    noisy on the floor: its diffuse part is the bake (before, principled lanes took the whole path: 0.0202 vs path's
    0.0196 on the metallic one, as noisy as path tracing; the default one is 5x less noisy now)."""
    monkeypatch.setenv("BSLAM_BAKE_CACHE", str(tmp_path))
    from bslam.render import Renderer
    from bslam.render.bake import BakeSettings

    cam = Camera.from_fov(48, 36, 60.0)
    T = geo.look_at_cv([0.0, -5.0, 3.0], [0.3, 0.3, 0.3])
    bake = BakeSettings(spacing_m=0.5, min_spacing_m=0.1, spp=256)
    floor = (slice(28, 36), slice(0, 48))
    for metallic in (0.5, 0.0):
        bsdf = {"type": "twosided", "bsdf": {"type": "principled", "base_color": {"type": "rgb", "value": BASE},
                                              "roughness": 0.5, "metallic": metallic}}
        scene = _floor_scene(mi, bsdf)
        ref = Renderer(scene, cam, spp=1024, max_depth=3).render(T, seed=3)
        img = Renderer(scene, cam, spp=256, max_depth=3, lighting="baked", bake=bake).render(T, seed=4)
        assert abs(img.mean() - ref.mean()) / ref.mean() < 0.03, (metallic, img.mean(), ref.mean())
        assert abs(img[floor].mean() - ref[floor].mean()) / ref[floor].mean() < 0.03, metallic
    win = (slice(30, 36), slice(2, 14))

    def noise(**kw):
        r = Renderer(scene, cam, spp=4, max_depth=3, **kw)
        return float(np.std(r.render(T, seed=1)[win] - r.render(T, seed=2)[win]))
    nb, npath = noise(lighting="baked", bake=bake), noise()
    print(f"floor noise at 4 spp: baked {nb:.4f}, path {npath:.4f}")
    assert nb < 0.4 * npath, (nb, npath)
