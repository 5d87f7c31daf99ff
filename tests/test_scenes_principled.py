"""``bslam_principled``, Blender 4's Principled BSDF (issue 31): checked against known truth.

Energy: with a white base the coat's albedo plus the diffuse base's share is 1 at every angle and roughness (Cycles'
layering conserves energy), and a white metal with the multiple-scattering factor also reflects everything. The
albedo tables against a brute-force quadrature over the hemisphere; sampling against the pdf (Mitsuba's chi-square
test); the lobes selectable by ``BSDFContext`` type masks, so baked lighting applies.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bslam.scenes import principled as P


def _brute_albedo(mu: float, r: float, eta, n: int = 600) -> float:
    """``int f cos dwo`` of single-scattering GGX (height-correlated Smith) by a midpoint rule over (theta, phi)."""
    a = max(r * r, P.ALPHA_MIN)
    th = (np.arange(n) + 0.5) / n * (math.pi / 2)
    ph = (np.arange(2 * n) + 0.5) / (2 * n) * (2 * math.pi)
    T, F = np.meshgrid(th, ph, indexing="ij")
    wo = np.stack([np.sin(T) * np.cos(F), np.sin(T) * np.sin(F), np.cos(T)], -1)
    wi = np.array([math.sqrt(1 - mu * mu), 0.0, mu])
    h = wo + wi
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    c2 = h[..., 2] ** 2
    D = a * a / (math.pi * (c2 * (a * a - 1) + 1) ** 2)
    G2 = 1.0 / (1.0 + P.ggx_lambda(mu, a) + P.ggx_lambda(wo[..., 2], a))
    Fr = 1.0 if eta is None else P.fresnel_dielectric(h @ wi, eta)
    dw = np.sin(T) * (math.pi / 2 / n) * (2 * math.pi / (2 * n))
    return float((Fr * D * G2 / (4 * mu) * dw).sum())


def test_fresnel_and_eta_of_blenders_defaults():
    assert P.eta_from_specular(0.5) == pytest.approx(1.5)  # Blender's IOR 1.5 at Specular IOR Level 0.5
    assert P.fresnel_dielectric(1.0, 1.5) == pytest.approx(0.04)
    assert P.fresnel_dielectric(0.0, 1.5) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="outside"):
        P.eta_from_specular(0.0)


@pytest.mark.parametrize("i, j", [(0, 16), (8, 31), (16, 16), (31, 31), (20, 4)])
@pytest.mark.parametrize("eta", [None, 1.5])
def test_albedo_tables_match_a_brute_force_quadrature(i, j, eta):
    t = P.albedo_table(eta)
    mu, r = (i + 0.5) / P.N_TABLE, (j + 0.5) / P.N_TABLE
    assert t[i, j] == pytest.approx(_brute_albedo(mu, r, eta), abs=2e-3, rel=5e-3)


def _bsdf(mi, **kw):
    P.register()
    d = {"type": P.PLUGIN, "base_color": {"type": "rgb", "value": kw.pop("base", [1.0, 1.0, 1.0])}}
    d.update(kw)
    return mi.load_dict(d)


def _si(mi, dr, mu, n):
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(math.sqrt(1 - mu * mu), 0.0, mu)
    si.sh_frame = mi.Frame3f(mi.Vector3f(0.0, 0.0, 1.0))
    return si


@pytest.mark.parametrize("kw", [dict(roughness=0.5), dict(roughness=0.2, metallic=0.5), dict(roughness=0.03),
                                dict(roughness=0.9, metallic=1.0), dict(roughness=0.7, specular=1.0)])
def test_white_furnace_reflects_everything(mi, kw):
    import drjit as dr

    b = _bsdf(mi, **kw)
    n = 100_000
    rng = np.random.default_rng(7)
    for mu in (1.0, 0.6, 0.2, 0.05):
        si = _si(mi, dr, mu, n)
        _, w = b.sample(mi.BSDFContext(), si, mi.Float(rng.random(n)), mi.Point2f(rng.random(n), rng.random(n)))
        albedo = float(np.mean(np.asarray(w)[0]))
        assert albedo == pytest.approx(1.0, abs=0.02), (kw, mu, albedo)


def test_diffuse_base_gets_what_the_coat_does_not_reflect_towards_the_viewer(mi):
    """``f_d cos / cos_o = (1 - A_d(mu_i)) base / pi`` (the layering weight): at normal incidence the smooth coat
    reflects F0 = 0.04, so the base gets 0.96; Mitsuba's principled (Disney) at grazing view is brighter."""
    import drjit as dr

    b = _bsdf(mi, base=[0.5, 0.5, 0.5], roughness=0.0)
    ctx_d = mi.BSDFContext(mi.TransportMode.Radiance, mi.BSDFFlags.Diffuse)
    si = _si(mi, dr, 1.0, 1)
    f = float(np.asarray(b.eval(ctx_d, si, mi.Vector3f(0.0, 0.0, 1.0)))[0, 0])
    assert f == pytest.approx(0.5 * 0.96 / math.pi, rel=0.01)
    # directional albedo with a grey base: ours is A_d + (1 - A_d) base; Disney's adds more, most at grazing angles
    ours = _bsdf(mi, base=[0.5, 0.5, 0.5], roughness=0.5)
    disney = mi.load_dict({"type": "principled", "base_color": {"type": "rgb", "value": [0.5, 0.5, 0.5]},
                           "roughness": 0.5})
    n = 200_000
    rng = np.random.default_rng(1)
    alb = {}
    for mu in (1.0, 0.15):
        si = _si(mi, dr, mu, n)
        alb[mu] = [float(np.mean(np.asarray(b.sample(mi.BSDFContext(), si, mi.Float(rng.random(n)),
                                                     mi.Point2f(rng.random(n), rng.random(n)))[1])[0]))
                   for b in (ours, disney)]
    e, ed = P.albedo_table(None)[-1, 15:17].mean(), P.albedo_table(1.5)[-1, 15:17].mean()  # mu ~ 1, r ~ 0.5
    e_avg = P.average_albedo(P.albedo_table(None))[15:17].mean()
    a_d = ed * (1.0 + P.ms_fresnel(P.fresnel_average(1.5), e_avg) * (1.0 - e) / e)
    assert alb[1.0][0] == pytest.approx(a_d + 0.5 * (1.0 - a_d), abs=0.005)
    assert alb[1.0][1] > 1.03 * alb[1.0][0] and alb[0.15][1] > 1.1 * alb[0.15][0], alb


def _albedo(mi, dr, b, mu, n=400_000, seed=5):
    rng = np.random.default_rng(seed)
    si = _si(mi, dr, mu, n)
    _, w = b.sample(mi.BSDFContext(), si, mi.Float(rng.random(n)), mi.Point2f(rng.random(n), rng.random(n)))
    return float(np.mean(np.asarray(w)[0]))


#: Cycles' directional albedo (Blender 5.0.1, Multiscatter GGX): a Principled plane under a white sky (strength 1, no
#: sun, Max Bounces 1), a 300 mm camera at 80 / 35 / 10 deg elevation, 32x24 px at 1024 samples, the mean of the
#: centre 8x8 px (``benchmarks/blender_scene.py --plane``: ``sky`` [1, 1, 1], ``sun_strength`` 0, ``box`` false)
CYCLES_ALBEDO = [
    (dict(base=[0.5] * 3, roughness=0.9, metallic=1.0), (0.3139, 0.3445, 0.4225)),
    (dict(base=[0.2] * 3, roughness=0.9, metallic=1.0), (0.1002, 0.1181, 0.1705)),
    (dict(base=[0.5] * 3, roughness=0.6, metallic=1.0), (0.4532, 0.4485, 0.4955)),
    (dict(base=[0.0] * 3, roughness=0.9, specular=1.0), (0.0379, 0.0505, 0.0879)),
    (dict(base=[0.0] * 3, roughness=0.9), (0.0186, 0.0274, 0.0567)),
]


@pytest.mark.parametrize("kw, cycles", CYCLES_ALBEDO)
def test_directional_albedo_is_cycles_multiscatter_ggx(mi, kw, cycles):
    """The multiple-scattering factor's ``k`` (:func:`P.ms_fresnel`) against Cycles' measured albedo, within 1.5 %:
    with ``k = F_avg`` (the old factor) a rough grey metal was 12-16 % too bright at 35-80 deg, the rough coat 4-8 %."""
    import drjit as dr

    b = _bsdf(mi, **kw)
    for el, want in zip((80.0, 35.0, 10.0), cycles):
        got = _albedo(mi, dr, b, math.sin(math.radians(el)))
        assert got == pytest.approx(want, rel=0.015), (kw, el, got, want)


#: Cycles' directional albedo (as CYCLES_ALBEDO) of a metal with base 0.9 and Specular Tint (0.6, 0.3, 0.2), RGB
CYCLES_ALBEDO_F82 = [
    (0.3, ((0.8987, 0.8984, 0.8982), (0.8720, 0.8510, 0.8440), (0.6310, 0.4171, 0.3462))),
    (0.9, ((0.7659, 0.7355, 0.7259), (0.7789, 0.7476, 0.7376), (0.7986, 0.7558, 0.7419))),
]


@pytest.mark.parametrize("r, cycles", CYCLES_ALBEDO_F82)
def test_tinted_metal_is_cycles_f82_tint(mi, r, cycles):
    """Blender's Specular Tint on a metal tints its edge (F82-tint): per channel within 1 % of Cycles' albedo (the
    grazing 10 deg view shows the tint: red 0.63, blue 0.35 at Roughness 0.3)."""
    import drjit as dr

    b = _bsdf(mi, base=[0.9] * 3, roughness=r, metallic=1.0, spec_tint=mi.ScalarColor3f(0.6, 0.3, 0.2))
    rng = np.random.default_rng(11)
    n = 400_000
    for el, want in zip((80.0, 35.0, 10.0), cycles):
        mu = math.sin(math.radians(el))
        si = _si(mi, dr, mu, n)
        _, w = b.sample(mi.BSDFContext(), si, mi.Float(rng.random(n)), mi.Point2f(rng.random(n), rng.random(n)))
        got = np.asarray(w).mean(axis=-1)
        assert got == pytest.approx(np.array(want), rel=0.01), (r, el, got, want)


#: Cycles' albedo (as CYCLES_ALBEDO) of a dielectric with Specular IOR Level 1, Specular Tint (0.3, 0.6, 1), RGB
CYCLES_ALBEDO_TINTED_COAT = [
    ([0.0] * 3, 0.3, ((0.02399, 0.04778, 0.07952), (0.05875, 0.08148, 0.11181), (0.26660, 0.28312, 0.30526))),
    ([0.0] * 3, 0.9, ((0.01157, 0.02263, 0.03794), (0.01984, 0.03280, 0.05055), (0.04769, 0.06483, 0.08794))),
    ([1.0] * 3, 0.3, ((0.94427, 0.96805, 0.99976), (0.94660, 0.96933, 0.99966), (0.96022, 0.97675, 0.99890))),
]


@pytest.mark.parametrize("base, r, cycles", CYCLES_ALBEDO_TINTED_COAT)
def test_tinted_coat_is_cycles(mi, base, r, cycles):
    """The coat's Specular Tint: its normal incidence tinted, grazing white; the base weighted by the untinted
    coat's 1 - A_d (a white base under a tinted coat reflects less than 1). Per channel within 1 % of Cycles."""
    import drjit as dr

    b = _bsdf(mi, base=base, roughness=r, specular=1.0, spec_tint=mi.ScalarColor3f(0.3, 0.6, 1.0))
    rng = np.random.default_rng(13)
    n = 400_000
    for el, want in zip((80.0, 35.0, 10.0), cycles):
        si = _si(mi, dr, math.sin(math.radians(el)), n)
        _, w = b.sample(mi.BSDFContext(), si, mi.Float(rng.random(n)), mi.Point2f(rng.random(n), rng.random(n)))
        got = np.asarray(w).mean(axis=-1)
        assert got == pytest.approx(np.array(want), rel=0.01), (base, r, el, got, want)


def test_f82_tint_fresnel(mi):
    """White tint: Schlick's; at cos = 1/7 the tint times Schlick's; F_avg its integral (unclipped tints)."""
    c = np.linspace(0.0, 1.0, 11)
    assert np.allclose(P.fresnel_f82(c, 0.7, 1.0), 0.7 + 0.3 * (1 - c) ** 5)
    s = 0.7 + 0.3 * (6 / 7) ** 5
    assert P.fresnel_f82(1 / 7, 0.7, 0.4) == pytest.approx(0.4 * s)
    mu = (np.arange(20000) + 0.5) / 20000
    assert P.f82_average(0.7, 0.4) == pytest.approx(2 * np.mean(P.fresnel_f82(mu, 0.7, 0.4) * mu), abs=1e-6)
    with pytest.raises(Exception, match="number spec_tint must be 0"):
        _bsdf(mi, metallic=0.5, spec_tint=0.5)


def test_ms_fresnel_is_the_escape_series():
    """``k = F_avg E_avg / (1 - F_avg (1 - E_avg))``: 1 for a white Fresnel (everything the first bounce kept comes
    out), the sum of the bounce series otherwise; ``E_avg`` of the F = 1 table is 1 at r -> 0 and falls with r."""
    assert P.ms_fresnel(1.0, 0.4) == pytest.approx(1.0)
    f, e = 0.5, 0.6
    series = sum(f * e * (f * (1 - e)) ** j for j in range(200))
    assert P.ms_fresnel(f, e) == pytest.approx(series)
    ea = P.average_albedo(P.albedo_table(None))
    assert ea[0] == pytest.approx(1.0, abs=1e-3) and np.all(np.diff(ea) < 0) and 0.4 < ea[-1] < 0.6


@pytest.mark.parametrize("kw, mu", [(dict(roughness=0.5), 0.8), (dict(roughness=0.3, metallic=0.5), 0.4),
                                    (dict(roughness=0.6, metallic=1.0), 0.95)])
def test_sampling_matches_the_pdf_chi_square(mi, kw, mu):
    from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain

    P.register()
    d = {"type": P.PLUGIN, "base_color": {"type": "rgb", "value": [0.6, 0.5, 0.4]}}
    d.update(kw)
    sample, pdf = BSDFAdapter(P.PLUGIN, d, wi=[math.sqrt(1 - mu * mu), 0.0, mu])
    chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf, sample_dim=3,
                         sample_count=1_000_000, res=101, ires=8)
    assert chi2.run(), chi2.messages


def test_lobes_are_selectable_so_baked_lighting_applies(mi):
    import drjit as dr

    from bslam.render.lobes import contexts, lobes_selectable, probe

    b = _bsdf(mi, base=[0.4, 0.3, 0.2], roughness=0.5, metallic=0.3)
    si = probe(mi, dr, [(0.0, 0.0, 1.0), (0.3, 0.1, 0.9), (-0.5, 0.4, 0.6), (0.7, -0.2, 0.3)])
    assert bool(dr.all(lobes_selectable(mi, dr, si, b, mi.Bool(True))))
    # sampling with one lobe's mask draws only that lobe
    _, _, ctx_g = contexts(mi)
    n = 1000
    si = _si(mi, dr, 0.7, n)
    rng = np.random.default_rng(3)
    bs, _ = b.sample(ctx_g, si, mi.Float(rng.random(n)), mi.Point2f(rng.random(n), rng.random(n)))
    assert np.all(np.asarray(bs.sampled_component) == 1)


def test_bad_parameters_are_refused(mi):
    P.register()
    with pytest.raises(Exception, match="roughness must be in"):
        mi.load_dict({"type": P.PLUGIN, "roughness": 1.5})
    with pytest.raises(Exception, match="clearcoat must be 0"):
        mi.load_dict({"type": P.PLUGIN, "clearcoat": 0.5})
    with pytest.raises(Exception, match="unknown parameter"):
        mi.load_dict({"type": P.PLUGIN, "flatness": 0.5})
