"""Trace-time questions about a scene's BSDFs, and the diffuse part of Mitsuba's ``principled``.

:mod:`bslam.render.integrator`'s baked lighting treats a surface by its lobes: a diffuse one takes the bake, a glossy
or delta one also a reflection segment, and a BSDF whose ``eval`` ignores ``BSDFContext`` type masks (Mitsuba's
``principled``) either has its diffuse part evaluated here (:func:`principled_diffuse`, for uniform parameters:
:func:`principled_splits`) or is traced with all its lobes. The functions here answer those questions once per
trace (Python over the scene's BSDFs: :func:`glossy_bsdfs`, :func:`unselectable`, :func:`lobes_all_narrow`) or per
lane (Dr.Jit expressions: :func:`lobes_selectable`, :func:`principled_params`, :func:`principled_diffuse`). ``mi``
and ``dr`` are the Mitsuba and Dr.Jit modules of the current (JIT) variant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["contexts", "normal_dir", "probe", "glossy_bsdfs", "has_glossy", "lobes_selectable", "NARROW_LOBE_PDF",
           "lobes_all_narrow", "has_unselectable_lobes", "PR_KEYS", "unselectable", "principled_splits",
           "principled_params", "schlick_weight", "principled_diffuse", "principled_glossy_sample",
           "principled_glossy_pdf", "smooth_flags", "BakedPlan", "baked_plan"]


def contexts(mi):
    """BSDF contexts of baked lighting: all lobes, the diffuse lobes only, the glossy and delta lobes only."""
    return (mi.BSDFContext(), mi.BSDFContext(mi.TransportMode.Radiance, mi.BSDFFlags.Diffuse),
            mi.BSDFContext(mi.TransportMode.Radiance, mi.BSDFFlags.Glossy | mi.BSDFFlags.Delta))


def normal_dir(mi, dr, si):
    """The shading normal as a local direction on the side ``si.wi`` comes from (a two-sided BSDF's back face)."""
    return mi.Vector3f(0.0, 0.0, dr.select(si.wi.z < 0, -1.0, 1.0))


def probe(mi, dr, wi):
    """A surface interaction of ``len(wi)`` lanes with local directions ``wi``, z-up frame, uv (0.5, 0.5): for
    trace-time questions about a BSDF."""
    x, y, z = (list(c) for c in zip(*wi))
    si = dr.zeros(mi.SurfaceInteraction3f, len(x))
    si.wi = dr.normalize(mi.Vector3f(x, y, z))
    si.sh_frame = mi.Frame3f(mi.Vector3f(0.0, 0.0, 1.0))
    si.n = mi.Normal3f(0.0, 0.0, 1.0)
    si.uv = mi.Point2f(0.5, 0.5)
    return si


def glossy_bsdfs(mi, scene) -> list:
    """The distinct BSDFs of ``scene``'s shapes that have a glossy or delta lobe."""
    out = {}
    for sh in scene.shapes():
        b = sh.bsdf()
        if b is not None and not smooth_flags(mi, b.flags()):
            out.setdefault(id(b), b)
    return list(out.values())


def has_glossy(mi, scene) -> bool:
    """Whether any shape of ``scene`` has a BSDF with a glossy or delta lobe (baked lighting then traces their
    reflection segment)."""
    return bool(glossy_bsdfs(mi, scene))


def lobes_selectable(mi, dr, si, bsdf, m):
    """Per lane: whether the BSDF evaluates its diffuse and its glossy/delta lobes apart (``eval`` under the two
    type masks sums to the whole at the normal direction); ``principled`` ignores the masks in ``eval``."""
    ctx, ctx_d, ctx_g = contexts(mi)
    wo = normal_dir(mi, dr, si)
    f = bsdf.eval(ctx, si, wo, m)
    err = dr.abs(bsdf.eval(ctx_d, si, wo, m) + bsdf.eval(ctx_g, si, wo, m) - f)
    e = dr.maximum(dr.maximum(err[0], err[1]), err[2])
    return e <= 1e-6 + 1e-3 * dr.maximum(dr.maximum(f[0], f[1]), f[2])


#: a glossy lobe whose pdf at the mirror direction (normal incidence) is at least this [1/sr] is near-specular
#: (GGX alpha <~ 0.06): baked lighting samples only the BSDF for the smooth light it reflects
NARROW_LOBE_PDF = 20.0


def lobes_all_narrow(mi, scene) -> bool:
    """Whether every glossy BSDF of ``scene`` is near-specular (:data:`NARROW_LOBE_PDF`, probed at normal
    incidence; delta lobes count as narrow); False for a scene without glossy BSDFs."""
    import drjit as dr

    bsdfs = glossy_bsdfs(mi, scene)
    si = probe(mi, dr, [(0.0, 0.0, 1.0)])
    ctx_g = contexts(mi)[2]
    return bool(bsdfs) and all(float(b.pdf(ctx_g, si, mi.Vector3f(0.0, 0.0, 1.0))[0]) >= NARROW_LOBE_PDF
                               for b in bsdfs if mi.has_flag(b.flags(), mi.BSDFFlags.Glossy))


def has_unselectable_lobes(mi, scene) -> bool:
    """Whether a glossy BSDF of ``scene`` ignores ``BSDFContext`` type masks in ``eval`` (probed at a few
    directions; baked lighting then traces its lanes with all lobes)."""
    return bool(unselectable(mi, glossy_bsdfs(mi, scene)))


#: the principled parameters :func:`principled_diffuse` reads (uniform values only; a texture leaves the BSDF unsplit)
PR_KEYS = ("metallic", "roughness", "spec_trans", "sheen", "sheen_tint", "flatness")


def unselectable(mi, bsdfs) -> list:
    """Those of ``bsdfs`` whose ``eval`` ignores ``BSDFContext`` type masks (probed at a few directions)."""
    import drjit as dr

    si = probe(mi, dr, [(0.0, 0.0, 1.0), (0.3, 0.1, 0.9), (-0.5, 0.4, 0.6), (0.7, -0.2, 0.3)])
    return [b for b in bsdfs if not bool(dr.all(lobes_selectable(mi, dr, si, b, mi.Bool(True))))]


def principled_splits(mi, bsdfs) -> list:
    """``[(bsdf, params)]`` for those of ``bsdfs`` (or of a scene's glossy BSDFs) that are Mitsuba's ``principled``
    (or a ``twosided`` one) with uniform ``metallic``, ``roughness``, ``sheen``, ``sheen_tint`` (any ``base_color``),
    no transmission and no flatness: their diffuse part is evaluated by :func:`principled_diffuse`, so baked lighting
    applies to them (read at trace time; ``params``: floats and ``twosided``)."""
    if isinstance(bsdfs, mi.Scene):
        bsdfs = glossy_bsdfs(mi, bsdfs)
    out = []
    for b in bsdfs:
        desc = str(b)
        two = desc.startswith("TwoSided")
        if "Principled BSDF" not in desc or desc.count("Principled BSDF") != (2 if two else 1):
            continue
        p = mi.traverse(b)
        pre = "brdf_0." if two else ""
        vals = {}
        for k in PR_KEYS:
            key = f"{pre}{k}.value"
            if key not in p:
                break
            vals[k] = _uniform_value(p[key])
            if vals[k] is None and k == "sheen_tint" and vals.get("sheen") == 0.0:
                vals[k] = 0.0  # no sheen: its tint (the add-on writes a colour, white) does not matter
            if vals[k] is None:
                break
        else:
            if two and any(k.startswith("brdf_1.") for k in p.keys()):
                continue  # a twosided with another BSDF on its back
            if vals["spec_trans"] == 0.0 and vals["flatness"] == 0.0:
                out.append((b, dict(vals, twosided=two)))
    return out


def _uniform_value(v):
    """A traversed parameter's one uniform value: a scalar, or a grey colour's (all channels equal); else None."""
    try:
        a = np.array(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.size == 1 or (a.size == 3 and np.all(a == a[0])):
        return float(a[0])
    return None


def principled_params(mi, dr, bsdf, splits, m):
    """Per lane (``m``): the parameters of the split principled BSDF the lane's ``bsdf`` pointer is (``ok``), else
    ``ok`` false."""
    ok = mi.Bool(False)
    out = {k: mi.Float(0.0) for k in PR_KEYS}
    two = mi.Bool(False)
    for b, vals in splits:
        is_b = m & (bsdf == mi.BSDFPtr(b))
        ok |= is_b
        for k in PR_KEYS:
            out[k] = dr.select(is_b, vals[k], out[k])
        two = dr.select(is_b, bool(vals["twosided"]), two)
    out["ok"] = ok
    out["twosided"] = two
    return out


def schlick_weight(dr, c):
    x = dr.clip(1.0 - c, 0.0, 1.0)
    return dr.square(dr.square(x)) * x


def principled_diffuse(mi, dr, si, bsdf, wo, pr, m):
    """The diffuse part of Mitsuba's ``principled`` (times the cosine, as ``eval``): Burley's diffuse with retro-
    reflection and the sheen lobe, from its documented model (Burley 2012/2015, as Mitsuba's ``principled``)::

        f_d = (1 - metallic) (1 - spec_trans) |cos_o| base / pi (f_diff + f_retro)
              + sheen (1 - metallic) F_D c_sheen |cos_o|
        f_diff = (1 - F_i / 2)(1 - F_o / 2),  f_retro = R_r (F_o + F_i + F_o F_i (R_r - 1)),  R_r = 2 roughness cos_d^2

    ``F_x = (1 - |cos_x|)^5`` (Schlick weights), ``cos_d`` the cosine between the half vector and ``wo``, ``F_D`` its
    Schlick weight, ``c_sheen = lerp(1, base / lum(base), sheen_tint)``. Zero unless ``wi`` and ``wo`` are on one
    side (the front one unless the BSDF is ``twosided``). ``eval - f_d`` is the specular and clearcoat part."""
    wi = si.wi
    ci, co = wi.z, wo.z
    ok = m & (ci * co > 0) & (pr["twosided"] | (ci > 0))
    aci, aco = dr.abs(ci), dr.abs(co)
    wh = dr.normalize(wi + wo)
    cos_d = dr.dot(wh, wo)
    fi, fo = schlick_weight(dr, aci), schlick_weight(dr, aco)
    f_diff = (1.0 - 0.5 * fi) * (1.0 - 0.5 * fo)
    rr = 2.0 * pr["roughness"] * dr.square(cos_d)
    f_retro = rr * (fo + fi + fo * fi * (rr - 1.0))
    base = pr["base"] if "base" in pr else mi.Color3f(bsdf.eval_diffuse_reflectance(si, ok))
    brdf = (1.0 - pr["metallic"]) * (1.0 - pr["spec_trans"])
    val = base * (brdf * aco * (1.0 / math.pi) * (f_diff + f_retro))
    lum = 0.212671 * base[0] + 0.715160 * base[1] + 0.072169 * base[2]
    tint = dr.select(lum > 0.0, base / dr.maximum(lum, 1e-30), mi.Color3f(1.0))
    c_sheen = dr.lerp(mi.Color3f(1.0), tint, pr["sheen_tint"])
    val += c_sheen * (pr["sheen"] * (1.0 - pr["metallic"]) * schlick_weight(dr, dr.abs(cos_d)) * aco)
    return dr.select(ok, mi.Spectrum(val), 0.0)


def _glossy_frame(mi, dr, si, pr):
    """``(wi, side, distr)``: the incident direction mirrored to the upper hemisphere (a ``twosided`` BSDF seen from
    behind), its side (+-1) and the GGX distribution (visible normals) of ``alpha = max(roughness^2, 1e-3)``."""
    side = dr.select(si.wi.z < 0.0, -1.0, 1.0)
    wi = mi.Vector3f(si.wi.x, si.wi.y, dr.abs(si.wi.z))
    alpha = dr.maximum(dr.square(pr["roughness"]), 1e-3)
    return wi, side, mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True)


def principled_glossy_sample(mi, dr, si, pr, u2):
    """A direction for the glossy part ``f - f_d`` of a split principled BSDF (:func:`principled_diffuse`): the
    mirror of ``wi`` about a GGX visible normal of ``alpha = roughness^2`` (the specular lobe's width in Mitsuba's
    model; Heitz 2018's visible-normal sampling, ``mi.MicrofacetDistribution``), with its solid-angle density
    ``p(wo) = D_wi(m) / (4 |wo . m|)``. Sampling the whole BSDF instead (its ``sample`` ignores type masks) spends
    most samples on the diffuse lobe: for Blender's default Principled (roughness 0.5, specular 0.5) the variance of
    ``(f - f_d) / p`` under constant light is 2.7-5x this one's (0-85 deg incidence). ``wo`` is on ``wi``'s side;
    returns ``(wo, pdf)`` (local frame; pdf 0 where the mirror leaves the hemisphere)."""
    wi, side, distr = _glossy_frame(mi, dr, si, pr)
    m, _ = distr.sample(wi, u2)
    wo = 2.0 * dr.dot(wi, m) * m - wi  # mirror of wi about m
    pdf = dr.select(wo.z > 0.0, distr.pdf(wi, m) / dr.maximum(4.0 * dr.abs(dr.dot(wo, m)), 1e-30), 0.0)
    return mi.Vector3f(wo.x, wo.y, wo.z * side), pdf


def principled_glossy_pdf(mi, dr, si, pr, wo):
    """The density of :func:`principled_glossy_sample` at ``wo`` (local frame; 0 on the other side of ``wi``)."""
    wi, side, distr = _glossy_frame(mi, dr, si, pr)
    w = mi.Vector3f(wo.x, wo.y, wo.z * side)
    m = dr.normalize(wi + w)
    pdf = distr.pdf(wi, m) / dr.maximum(4.0 * dr.abs(dr.dot(w, m)), 1e-30)
    return dr.select(w.z > 0.0, pdf, 0.0)


def smooth_flags(mi, flags):
    """Whether BSDF ``flags`` have no glossy or delta lobe (a diffuse surface that baked lighting covers)."""
    rough = mi.has_flag(flags, mi.BSDFFlags.Glossy) | mi.has_flag(flags, mi.BSDFFlags.Delta)
    return not rough if isinstance(rough, bool) else ~rough


@dataclass(frozen=True)
class BakedPlan:
    """Trace-time facts about a scene's glossy BSDFs for baked lighting (a diffuse world traces no second segment).

    ``any_glossy``: some shape has a glossy or delta lobe; ``splits``: the principled BSDFs whose diffuse part
    :func:`~bslam.render.lobes.principled_diffuse` evaluates (:func:`~bslam.render.lobes.principled_splits`);
    ``n_sel``: glossy BSDFs whose lobes the type masks select; ``any_mixed``: the rest (all their lobes traced, no
    bake)."""

    any_glossy: bool
    splits: list
    n_sel: int
    any_mixed: bool


def baked_plan(mi, scene) -> BakedPlan:
    """:class:`BakedPlan` of ``scene`` (Python over its BSDFs, at trace time)."""
    glossy = glossy_bsdfs(mi, scene)
    unsel = unselectable(mi, glossy)
    splits = principled_splits(mi, unsel)
    return BakedPlan(any_glossy=bool(glossy), splits=splits, n_sel=len(glossy) - len(unsel),
                      any_mixed=len(unsel) > len(splits))
