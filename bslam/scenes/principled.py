"""``bslam_principled``: Blender 4+'s Principled BSDF for opaque surfaces (Cycles' model), a Mitsuba plugin.

Why: the mitsuba-blender add-on exports Blender's Principled BSDF as Mitsuba's ``principled``, which is Disney's
model (Burley 2012/2015): a diffuse lobe with retro-reflection at grazing angles, added beside the specular lobe
without giving up the energy the specular lobe reflects. Blender 4's Principled BSDF (Cycles) instead layers a
dielectric specular coat over a Lambertian base: the diffuse lobe gets what the coat does not reflect towards the
viewer. On a street seen along the road (grazing angles everywhere) Mitsuba's model made the add-on's export 10.8 %
brighter than Cycles. :func:`bslam.scenes.addon.addon_fixes` swaps the add-on's opaque ``principled`` BSDFs for this
plugin (the XML file is unchanged).

Model (for Blender's Principled with Coat, Sheen, Transmission and Anisotropic at 0), with ``alpha = r^2`` the GGX
width of Blender's Roughness ``r``, ``wi`` the direction towards the viewer, ``h`` the half vector, ``mu_i = cos wi``::

    f(wi, wo) cos_o = (1 - metallic) [f_s(F_d) + (1 - A_d(mu_i)) base cos_o / pi] + metallic f_s(F_m)
    f_s(F) = F(wi . h) D(h) G2(wi, wo) / (4 mu_i) * (1 + k(F_avg) (1 - E(mu_i)) / E(mu_i))
    A_d(mu_i) = E_d(mu_i) (1 + k(F_d,avg) (1 - E(mu_i)) / E(mu_i))

* ``D``: GGX (Trowbridge-Reitz) of ``alpha``; ``G2``: Smith's height-correlated masking-shadowing
  ``1 / (1 + L(wi) + L(wo))``, ``L(w) = (sqrt(1 + alpha^2 tan^2 w) - 1) / 2``.
* ``F_d``: the exact unpolarised dielectric Fresnel term of ``eta = (1 + sqrt(F0)) / (1 - sqrt(F0))``,
  ``F0 = 0.08 specular`` (Blender's IOR 1.5, whose F0 0.04 its Specular IOR Level ``l`` scales by ``2 l``; the add-on
  writes ``l`` as Mitsuba's ``specular``). ``F_m``: Blender's F82-tint metal (:func:`fresnel_f82`, the Adobe Standard
  Material's Fresnel: Schlick's ``F0 + (1 - F0)(1 - c)^5`` with ``F0 = base``, less ``a c (1 - c)^6`` with ``a`` such
  that ``F(1/7)`` (about 82 deg) is the Specular Tint times Schlick's there; a white tint gives Schlick's). Checked
  against Cycles' albedo of a metal with base 0.9 and tint (0.6, 0.3, 0.2): within 0.5 % per channel at 80 / 35 /
  10 deg, Roughness 0.3 and 0.9 (at 10 deg, r 0.3: red 0.631, blue 0.346 in Cycles).
* Specular Tint on the coat (:func:`tinted_dielectric`): ``F_d`` rescaled to ``tint F0`` at normal incidence, 1 at
  grazing; the base's weight ``1 - A_d`` stays the untinted coat's (so a tinted coat over a white base reflects less
  than 1). Both checked against Cycles' albedo (tint (0.3, 0.6, 1), Specular IOR Level 1): the coat over a black
  base within 0.1 % per channel at 80 / 35 / 10 deg, r 0.3 and 0.9 (Fresnel of a per-channel IOR instead: red 17 %
  low at 35 deg); over a white base red 0.944 / 0.947 / 0.960 in Cycles (1 - A_d + A_t: 0.945 / 0.947 / 0.961).
* ``E(mu)``: the directional albedo of GGX with ``F = 1``; the factor ``1 + k (1 - E) / E`` puts back the energy
  that single-scattering GGX loses (multiple scattering between microfacets; Blender's default "Multiscatter GGX"),
  with ``k`` (:func:`ms_fresnel`) the energy that escapes after the first bounce per unit of light the first bounce
  kept in the surface, relative to the first bounce's Fresnel: each further bounce reflects ``F_avg`` and leaves with
  the hemisphere-averaged albedo ``E_avg = 2 int E(mu) mu dmu``, so ``k = F_avg E_avg / (1 - F_avg (1 - E_avg))``
  (the series of Kulla & Conty 2017's ``F_ms``, over its first ``F_avg``), ``F_avg = 2 int F(mu) mu dmu``
  (Schlick's: ``F0 + (1 - F0) / 21``). ``k = 1`` for ``F = 1`` (white furnace: everything reflected). Checked
  against Cycles' directional albedo (a metal under a white sky, no sun): base 0.5 at Roughness 0.9 reflects
  0.314 / 0.345 / 0.423 at 80 / 35 / 10 deg elevation, this model 0.312 / 0.343 / 0.421, where ``k = F_avg`` gave
  0.363 / 0.386 / 0.447 (a rough grey metal 9.5 % too bright); the coat alone (black base, Specular IOR Level 1,
  Roughness 0.9) 0.0379 / 0.0505 / 0.0879 in Cycles, 0.0379 / 0.0505 / 0.0879 here, 0.0408 / 0.0533 / 0.0900 with
  ``k = F_avg``. The same ``k`` enters ``A_d``, so the base still gets exactly what the coat does not reflect. ``E_d(mu)``: the directional albedo of GGX with
  ``F_d``; ``A_d`` is the coat's albedo towards the viewer, so ``1 - A_d`` is what the diffuse base receives (Cycles'
  layering weight: it depends on the viewing direction only).
* ``E`` and ``E_d`` are tabulated over ``mu`` and ``r`` (:func:`albedo_table`: visible-normal quadrature, 32 x 32
  cells, computed once per ``F0`` in numpy) and looked up bilinearly.

Sampling: the glossy lobe by GGX visible normals (Heitz 2018, ``mi.MicrofacetDistribution``), the diffuse lobe by a
cosine-weighted direction, picked in proportion to their albedos towards the viewer; ``BSDFContext`` type masks
select either lobe (component 0 diffuse, 1 glossy), so baked lighting (:mod:`bslam.render.integrator`) applies:
the bake through the diffuse lobe, ``(1 - metallic)(1 - A_d(mu_i)) base`` times the irradiance.

Parameters (those the add-on writes): ``base_color`` (texture or colour, default 0.8), ``roughness`` (texture or
float: Blender's Roughness itself, not squared; default 0.5), ``metallic`` (float, default 0), ``specular`` (float,
default 0.5), ``spec_tint`` (Blender 4's Specular Tint colour, default white; a number: Blender 3's tint fraction,
0 only); the add-on's other principled parameters only at values that switch their lobes off (:data:`NEUTRAL`).
Front side only (the add-on wraps it in ``twosided``). JIT variants only: on a scalar variant Mitsuba
would call Python per sample (the loader then keeps Mitsuba's ``principled``, with a note).
"""

from __future__ import annotations

import functools
import math

import numpy as np

__all__ = ["PLUGIN", "PARAMS", "N_TABLE", "register", "fresnel_dielectric", "ggx_lambda", "albedo_table",
           "fresnel_average", "eta_from_specular", "average_albedo", "ms_fresnel", "fresnel_f82", "f82_average",
           "tinted_dielectric"]

PLUGIN = "bslam_principled"
#: the parameters the plugin reads
PARAMS = ("base_color", "roughness", "metallic", "specular", "spec_tint")
#: the add-on's other principled parameters, accepted at the value that switches their lobe off (0);
#: ``sheen_tint`` and ``clearcoat_gloss`` shape lobes that are then off, so any value is accepted
NEUTRAL = ("spec_trans", "clearcoat", "sheen", "anisotropic")
IGNORED = ("sheen_tint", "clearcoat_gloss")
#: cells per axis of the albedo tables (``mu`` and Blender's roughness ``r``, cell centres ``(i + 0.5) / N``)
N_TABLE = 32
#: the smallest GGX alpha used (``r = 0``: a near-mirror; keeps the distribution finite)
ALPHA_MIN = 1.0e-4


def eta_from_specular(specular: float) -> float:
    """The relative IOR whose normal-incidence Fresnel is ``F0 = 0.08 specular`` (Blender's default IOR 1.5 at
    Specular IOR Level 0.5). Raises ValueError outside ``0 < F0 < 1``."""
    f0 = 0.08 * float(specular)
    if not 0.0 < f0 < 1.0:
        raise ValueError(f"specular {specular!r} gives F0 = {f0:.4g}, outside (0, 1)")
    s = math.sqrt(f0)
    return (1.0 + s) / (1.0 - s)


def fresnel_dielectric(cos_i, eta: float, xp=np):
    """Unpolarised Fresnel reflectance of a dielectric interface (relative IOR ``eta > 1``, light from outside) for
    ``cos_i`` in [0, 1]: ``F = 1/2 ((g - c)/(g + c))^2 (1 + ((c (g + c) - 1) / (c (g - c) + 1))^2)``,
    ``g = sqrt(eta^2 - 1 + c^2)``. ``xp``: ``numpy`` (arrays, float64) or ``drjit`` (the plugin's lanes)."""
    c = xp.clip(np.asarray(cos_i, dtype=np.float64) if xp is np else cos_i, 0.0, 1.0)
    g = xp.sqrt(xp.maximum(eta * eta - 1.0 + c * c, 0.0))
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


def fresnel_average(eta: float, n: int = 4096) -> float:
    """``F_avg = 2 int_0^1 F(mu) mu dmu`` of :func:`fresnel_dielectric` (midpoint rule)."""
    mu = (np.arange(n) + 0.5) / n
    return float(2.0 * np.mean(fresnel_dielectric(mu, eta) * mu))


def ggx_lambda(z, alpha, xp=np, eps: float = 1e-300):
    """Smith's ``L`` for GGX of width ``alpha`` at direction cosine ``z``: ``(sqrt(1 + alpha^2 tan^2) - 1) / 2``
    (``z^2`` floored at ``eps``). ``xp``: ``numpy`` (float64) or ``drjit`` (the plugin's lanes, with an ``eps``
    float32 can hold)."""
    z = np.asarray(z, dtype=np.float64) if xp is np else z
    t2 = xp.maximum(1.0 - z * z, 0.0) / xp.maximum(z * z, eps)
    return 0.5 * (xp.sqrt(1.0 + alpha * alpha * t2) - 1.0)


def _vndf_reflect(mu: float, alpha: float, u1, u2):
    """Directions ``wo`` (x, y, z arrays) reflected about GGX visible normals sampled for ``wi = (sqrt(1 - mu^2), 0,
    mu)`` from uniform ``u1, u2`` (Heitz 2018: the hemisphere of the stretched configuration), and ``wi . m``."""
    wi = np.array([math.sqrt(max(1.0 - mu * mu, 0.0)), 0.0, mu])
    vh = np.array([alpha * wi[0], alpha * wi[1], wi[2]])
    vh /= np.linalg.norm(vh)
    # t1 = normalize(z x vh): vh lies in the xz plane, so that is +y (any tangent at normal incidence)
    t1 = np.array([0.0, 1.0, 0.0]) if vh[0] > 1e-12 else np.array([1.0, 0.0, 0.0])
    t2 = np.cross(vh, t1)
    r = np.sqrt(u1)
    phi = 2.0 * math.pi * u2
    p1, p2 = r * np.cos(phi), r * np.sin(phi)
    s = 0.5 * (1.0 + vh[2])
    p2 = (1.0 - s) * np.sqrt(np.maximum(1.0 - p1 * p1, 0.0)) + s * p2
    p3 = np.sqrt(np.maximum(1.0 - p1 * p1 - p2 * p2, 0.0))
    nh = p1[:, None] * t1 + p2[:, None] * t2 + p3[:, None] * vh
    m = np.stack([alpha * nh[:, 0], alpha * nh[:, 1], np.maximum(nh[:, 2], 1e-12)], axis=1)
    m /= np.linalg.norm(m, axis=1, keepdims=True)
    c = m @ wi
    wo = 2.0 * c[:, None] * m - wi
    return wo, c


@functools.lru_cache(maxsize=16)
def albedo_table(eta: float | None, n: int = N_TABLE, samples: int = 48) -> np.ndarray:
    """``(n, n)`` float64 directional albedo ``E(mu, r)`` of single-scattering GGX (``alpha = max(r^2,``
    :data:`ALPHA_MIN` ``)``), rows ``mu = (i + 0.5) / n``, columns ``r = (j + 0.5) / n``: with ``F = 1`` for ``eta``
    None, else the dielectric Fresnel of ``eta``. Quadrature over visible normals (``samples^2`` stratified midpoints):
    ``E = mean[F(wi . m) G2 / G1(wi)]`` over reflections that stay above the surface."""
    g = (np.arange(samples) + 0.5) / samples
    u1, u2 = (a.reshape(-1) for a in np.meshgrid(g, g, indexing="ij"))
    out = np.zeros((n, n))
    for i in range(n):
        mu = (i + 0.5) / n
        for j in range(n):
            r = (j + 0.5) / n
            alpha = max(r * r, ALPHA_MIN)
            wo, c = _vndf_reflect(mu, alpha, u1, u2)
            up = wo[:, 2] > 0.0
            li = ggx_lambda(mu, alpha)
            lo = ggx_lambda(np.where(up, wo[:, 2], 1.0), alpha)
            w = (1.0 + li) / (1.0 + li + lo)  # G2 / G1(wi)
            f = 1.0 if eta is None else fresnel_dielectric(c, eta)
            out[i, j] = float(np.mean(np.where(up, f * w, 0.0)))
    return out


def average_albedo(table: np.ndarray) -> np.ndarray:
    """``(n,)`` hemisphere-averaged albedo ``E_avg(r) = 2 int_0^1 E(mu, r) mu dmu`` of an :func:`albedo_table`
    ``(n, n)`` (midpoint rule over its rows), per column ``r``."""
    t = np.asarray(table, dtype=np.float64)
    mu = (np.arange(t.shape[0]) + 0.5) / t.shape[0]
    return 2.0 * (t * mu[:, None]).mean(axis=0)


def ms_fresnel(f_avg, e_avg):
    """The multiple-scattering factor's ``k = F_avg E_avg / (1 - F_avg (1 - E_avg))`` (module docstring): the energy
    that leaves the surface after the first bounce, per unit of energy the first bounce kept in it, relative to the
    first bounce's Fresnel. Works on numpy arrays and Dr.Jit values alike."""
    return f_avg * e_avg / (1.0 - f_avg * (1.0 - e_avg))


#: the F82-tint model's reference cosine (``cos 81.8 deg``), where the metal's Fresnel is the tint times Schlick's
MU_F82 = 1.0 / 7.0


def _f82_a(f0, tint):
    s = f0 + (1.0 - f0) * (1.0 - MU_F82) ** 5
    return s * (1.0 - tint) / (MU_F82 * (1.0 - MU_F82) ** 6)


def tinted_dielectric(f, f0: float, tint):
    """Blender's Specular Tint on the dielectric coat: its Fresnel ``f`` (of normal-incidence value ``f0``) rescaled
    so that normal incidence gives ``tint f0`` and grazing stays 1: ``tint f0 + (1 - tint f0) (f - f0) / (1 - f0)``.
    Linear in ``f``, so it maps ``F_avg`` too. Numpy or Dr.Jit values."""
    return tint * f0 + (1.0 - tint * f0) * (f - f0) / (1.0 - f0)


def fresnel_f82(cos_i, f0, tint, xp=np):
    """Blender 4's metal Fresnel, the F82-tint model (Adobe Standard Material; module docstring): ``F0 + (1 - F0)
    (1 - c)^5 - a c (1 - c)^6``, ``a = S(1/7) (1 - tint) / (1/7 (6/7)^6)`` with ``S`` Schlick's, clipped at 0.
    ``xp``: ``numpy`` (``cos_i`` broadcast against ``f0`` and ``tint``) or ``drjit`` (the plugin's lanes)."""
    c = cos_i
    s5 = xp.square(xp.square(1.0 - c)) * (1.0 - c)
    return xp.maximum(f0 + (1.0 - f0) * s5 - _f82_a(f0, tint) * c * s5 * (1.0 - c), 0.0)


def f82_average(f0, tint):
    """``F_avg = 2 int F mu dmu`` of :func:`fresnel_f82` without its clip: ``F0 + (1 - F0) / 21 - a / 126``
    (``2 int mu^2 (1 - mu)^6 dmu = 2 B(3, 7) = 1/126``)."""
    return f0 + (1.0 - f0) / 21.0 - _f82_a(f0, tint) / 126.0


def register() -> None:
    """Register ``bslam_principled`` with Mitsuba (idempotent; JIT variants only)."""
    from bslam.backend import register_plugin

    register_plugin("bsdf", PLUGIN, _make_class)


def _make_class(mi):
    """The BSDF class for the current variant (``mi.BSDF`` exists once a variant is set)."""
    import drjit as dr

    Diffuse, Glossy = mi.BSDFFlags.DiffuseReflection, mi.BSDFFlags.GlossyReflection

    def table_texture(t):
        return mi.Texture2f(mi.TensorXf(np.ascontiguousarray(t, dtype=np.float32)[..., None]), use_accel=False,
                            filter_mode=dr.FilterMode.Linear, wrap_mode=dr.WrapMode.Clamp)

    def param(props, name, default):
        v = props[name] if name in props else default
        if isinstance(v, mi.Texture):
            return v, None
        if isinstance(v, (int, float)):
            return None, mi.Color3f(float(v))
        return None, mi.Color3f(*[float(x) for x in v])

    class BlenderPrincipled(mi.BSDF):
        def __init__(self, props):
            super().__init__(props)
            self.base_tex, self.base_val = param(props, "base_color", 0.8)
            rough = props["roughness"] if "roughness" in props else 0.5
            self.rough_tex = rough if isinstance(rough, mi.Texture) else None
            self.rough_val = None if self.rough_tex is not None else float(rough)
            self.metallic = float(props["metallic"]) if "metallic" in props else 0.0
            self.specular = float(props["specular"]) if "specular" in props else 0.5
            if self.rough_val is not None and not 0.0 <= self.rough_val <= 1.0:
                raise ValueError(f"{PLUGIN}: roughness must be in [0, 1], got {self.rough_val}")
            if not 0.0 <= self.metallic <= 1.0:
                raise ValueError(f"{PLUGIN}: metallic must be in [0, 1], got {self.metallic}")
            try:
                self.eta = eta_from_specular(self.specular)
            except ValueError as e:
                raise ValueError(f"{PLUGIN}: {e}") from None
            self.f_avg_d = fresnel_average(self.eta)
            self.f0 = 0.08 * self.specular
            self.t_e = table_texture(albedo_table(None))
            self.t_eavg = mi.Texture1f(mi.TensorXf(average_albedo(albedo_table(None)).astype(np.float32)[:, None]),
                                       use_accel=False, filter_mode=dr.FilterMode.Linear,
                                       wrap_mode=dr.WrapMode.Clamp)
            self.t_ed = table_texture(albedo_table(round(self.eta, 6)))
            tint = props["spec_tint"] if "spec_tint" in props else (1.0, 1.0, 1.0)
            if isinstance(tint, (int, float)):
                if float(tint) != 0.0:  # Blender 3's float Specular Tint (0 = untinted)
                    raise ValueError(f"{PLUGIN}: a number spec_tint must be 0 (untinted), got {tint}")
                tint = (1.0, 1.0, 1.0)
            elif isinstance(tint, mi.Object):
                raise ValueError(f"{PLUGIN}: spec_tint must be a colour, not a texture")
            self.tint = tuple(float(x) for x in tint)
            self.tinted = any(abs(x - 1.0) > 1e-6 for x in self.tint)
            for k in props.keys():
                if k in NEUTRAL:
                    v = props[k]
                    vals = [float(v)] if isinstance(v, (int, float)) else (
                        [float(x) for x in v] if not isinstance(v, mi.Object) else None)
                    if vals is None or not all(x == 0.0 for x in vals):
                        raise ValueError(f"{PLUGIN}: {k} must be 0 (its lobe is not modelled), got {v}")
                elif k in IGNORED:
                    props[k]  # read, so that Mitsuba counts it as used
                elif k not in PARAMS:
                    raise ValueError(f"{PLUGIN}: unknown parameter {k!r} (it reads {', '.join(PARAMS)})")
            self.m_components = [Diffuse | mi.BSDFFlags.FrontSide, Glossy | mi.BSDFFlags.FrontSide]
            self.m_flags = self.m_components[0] | self.m_components[1]

        # ------------------------------------------------------------------ per-lane parameters
        def _base(self, si, active):
            if self.base_tex is not None:
                return mi.Color3f(self.base_tex.eval(si, active))
            return mi.Color3f(self.base_val)

        def _r(self, si, active):
            if self.rough_tex is not None:
                return dr.clip(self.rough_tex.eval_1(si, active), 0.0, 1.0)
            return mi.Float(self.rough_val)

        def _lobes(self, si, active):
            """Per lane: base, alpha, the microfacet distribution, the coat's albedo ``A_d(mu_i)`` and the
            multiple-scattering factors' ``((1 - E) / E, E_avg)`` at ``mu_i`` and ``r``."""
            base = self._base(si, active)
            r = self._r(si, active)
            alpha = dr.maximum(dr.square(r), ALPHA_MIN)
            mu = dr.clip(si.wi.z, 0.0, 1.0)
            pos = [mu, r]  # Texture2f coordinates: (x, y) = (column, row) -> columns r, rows mu
            e = dr.maximum(self.t_e.eval(mi.Point2f(pos[1], pos[0]))[0], 1e-4)
            ed = self.t_ed.eval(mi.Point2f(pos[1], pos[0]))[0]
            # (1 - E) / E, and E_avg for the multiple-scattering factor's k (ms_fresnel)
            miss = ((1.0 - e) / e, self.t_eavg.eval(mi.Point1f(r))[0])
            a_d = dr.clip(ed * (1.0 + ms_fresnel(self.f_avg_d, miss[1]) * miss[0]), 0.0, 1.0)
            distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True)
            return base, alpha, distr, a_d, miss

        def _glossy(self, si, wo, base, alpha, distr, miss):
            """``f_s cos_o`` of both specular lobes, mixed by metallic (module docstring)."""
            wi = si.wi
            h = dr.normalize(wi + wo)
            c = dr.clip(dr.dot(wi, h), 0.0, 1.0)
            li, lo = (ggx_lambda(w.z, alpha, dr, 1e-12) for w in (wi, wo))
            dg = distr.eval(h) / ((1.0 + li + lo) * 4.0 * dr.maximum(wi.z, 1e-12))
            f_d = fresnel_dielectric(c, self.eta, dr)
            out = mi.Color3f(0.0)
            m = self.metallic
            if m < 1.0:
                if self.tinted:  # the coat's tint (tinted_dielectric)
                    t = mi.Color3f(*self.tint)
                    f_t = tinted_dielectric(f_d, self.f0, t)
                    k = ms_fresnel(tinted_dielectric(self.f_avg_d, self.f0, t), miss[1])
                    out += (1.0 - m) * f_t * (1.0 + k * miss[0])
                else:
                    out += mi.Color3f((1.0 - m) * f_d * (1.0 + ms_fresnel(self.f_avg_d, miss[1]) * miss[0]))
            if m > 0.0:
                if self.tinted:  # F82 tint
                    t = mi.Color3f(*self.tint)
                    f_m, f_avg_m = fresnel_f82(c, base, t, dr), f82_average(base, t)
                else:  # a white tint: Schlick's
                    f_m = base + (1.0 - base) * (dr.square(dr.square(1.0 - c)) * (1.0 - c))
                    f_avg_m = base + (1.0 - base) * (1.0 / 21.0)
                out += m * f_m * (1.0 + ms_fresnel(f_avg_m, miss[1]) * miss[0])
            return out * dg

        def _enabled(self, ctx):
            return ctx.is_enabled(Diffuse, 0), ctx.is_enabled(Glossy, 1)

        def _p_glossy(self, ctx, base, a_d):
            has_d, has_g = self._enabled(ctx)
            if not has_d:
                return mi.Float(1.0)
            if not has_g:
                return mi.Float(0.0)
            m = self.metallic
            lum = 0.212671 * base[0] + 0.715160 * base[1] + 0.072169 * base[2]
            w_g = (1.0 - m) * a_d + m
            w_d = (1.0 - m) * (1.0 - a_d) * lum
            return dr.select(w_g + w_d > 0.0, w_g / dr.maximum(w_g + w_d, 1e-12), 0.5)

        def _eval(self, ctx, si, wo, active, lobes):
            base, alpha, distr, a_d, miss = lobes
            has_d, has_g = self._enabled(ctx)
            ok = active & (si.wi.z > 0.0) & (wo.z > 0.0)
            out = mi.Color3f(0.0)
            if has_d and self.metallic < 1.0:
                out += base * ((1.0 - self.metallic) * (1.0 - a_d) * wo.z / math.pi)
            if has_g:
                out += self._glossy(si, wo, base, alpha, distr, miss)
            return dr.select(ok, mi.Spectrum(out), 0.0)

        def _pdf(self, ctx, si, wo, active, lobes):
            base, alpha, distr, a_d, _ = lobes
            pg = self._p_glossy(ctx, base, a_d)
            h = dr.normalize(si.wi + wo)
            p_g = distr.pdf(si.wi, h) / dr.maximum(4.0 * dr.abs(dr.dot(wo, h)), 1e-12)
            p_d = mi.warp.square_to_cosine_hemisphere_pdf(wo)
            ok = active & (si.wi.z > 0.0) & (wo.z > 0.0)
            return dr.select(ok, pg * p_g + (1.0 - pg) * p_d, 0.0)

        def eval(self, ctx, si, wo, active=True):
            return self._eval(ctx, si, wo, active, self._lobes(si, active))

        def pdf(self, ctx, si, wo, active=True):
            return self._pdf(ctx, si, wo, active, self._lobes(si, active))

        def eval_pdf(self, ctx, si, wo, active=True):
            lobes = self._lobes(si, active)
            return self._eval(ctx, si, wo, active, lobes), self._pdf(ctx, si, wo, active, lobes)

        def sample(self, ctx, si, sample1, sample2, active=True):
            lobes = self._lobes(si, active)
            base, alpha, distr, a_d, _ = lobes
            has_d, has_g = self._enabled(ctx)
            bs = dr.zeros(mi.BSDFSample3f)
            active = mi.Bool(active) & (si.wi.z > 0.0)
            if not (has_d or has_g):
                return bs, mi.Spectrum(0.0)
            pg = self._p_glossy(ctx, base, a_d)
            glossy = sample1 < pg
            m, _ = distr.sample(si.wi, sample2)
            wo_g = 2.0 * dr.dot(si.wi, m) * m - si.wi
            wo_d = mi.warp.square_to_cosine_hemisphere(sample2)
            bs.wo = dr.select(glossy, wo_g, wo_d)
            bs.eta = 1.0
            bs.sampled_component = dr.select(glossy, mi.UInt32(1), mi.UInt32(0))
            bs.sampled_type = dr.select(glossy, mi.UInt32(+Glossy), mi.UInt32(+Diffuse))
            f = self._eval(ctx, si, bs.wo, active, lobes)
            bs.pdf = self._pdf(ctx, si, bs.wo, active, lobes)
            ok = active & (bs.pdf > 0.0) & (bs.wo.z > 0.0)
            bs.pdf = dr.select(ok, bs.pdf, 0.0)
            return bs, dr.select(ok, f / dr.maximum(bs.pdf, 1e-30), 0.0)

        def eval_diffuse_reflectance(self, si, active=True):
            return mi.Spectrum(self._base(si, active) * (1.0 - self.metallic))

        def traverse(self, cb):
            pass

        def to_string(self):
            base = str(self.base_tex) if self.base_tex is not None else str(self.base_val)
            rough = str(self.rough_tex) if self.rough_tex is not None else self.rough_val
            return (f"BlenderPrincipled[metallic={self.metallic}, specular={self.specular}, spec_tint={self.tint}, "
                    f"base_color={base}, roughness={rough}]")

    return BlenderPrincipled
