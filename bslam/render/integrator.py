"""``bslam_path``: a path tracer that samples every sun-like (delta) light at every vertex.

Why: Mitsuba's ``path`` integrator picks *one* emitter per vertex for next-event estimation, so in a street lit
by a sun and a sky a sunlit pixel gets the sun in only some of its samples: at 4 spp that binomial noise dominates.
Here every *delta* emitter (``directional``, ``point``, ``spot``) gets its own shadow ray at every vertex (zero
variance), and the *smooth* emitters (``envmap``, ``constant``, area lights) share one MIS estimate:

* delta lights: ``L += beta f(wo, d_k) E_k V(d_k)`` for every delta emitter ``k``;
* smooth lights, one emitter ``j`` chosen uniformly out of ``n_s`` (a ``constant`` sky alone: at the camera vertex):
  ``L += beta f(wo, d) L_j(d) V(d) w_e / (p_j(d) / n_s)`` with the power heuristic
  ``w_e = p_e^2 / (p_e^2 + p_b^2)``, ``p_e = p_j(d) / n_s``, ``p_b`` the BSDF's pdf of ``d``;
* the BSDF-sampled continuation ``beta *= f cos / p_b`` collects the emission it hits with the
  complementary weight ``p_b^2 / (p_b^2 + p_e^2)`` (1 at the camera vertex, after a delta lobe or no light sample).

It is unbiased for any scene (the estimator sums every light's contribution once). ``max_depth`` counts path
segments as Mitsuba does (1 = emitters seen directly, 2 = direct light, 3 = one indirect bounce); the last segment
is a shadow-ray test for the sky when the scene has no area lights.

Deep paths (``max_depth >= RR_MIN_DEPTH``, 4): from segment :data:`RR_FROM_SEGMENT` (2) on, Russian roulette
continues a path with probability ``q = min(sqrt(max beta), 1)`` (its throughput divided by ``q``), and the paths
still alive there are traced on a compacted wavefront (:class:`bslam.render.compact.Deep`): a vectorised kernel
otherwise pays every segment for every lane (figures: the README's From Blender section).

With ``aovs = true`` the integrator also returns the channels the denoiser of :mod:`bslam.render.denoise`
needs, from the camera vertex: ``albedo`` (diffuse reflectance, RGB), shading normal ``nn`` (world, XYZ),
``depth`` (distance) and ``delta`` (RGB, the part of the radiance that delta lights deliver directly at
the camera vertex, which has no sampling noise and is kept out of the filter).

A ``directional`` emitter has no extent, so camera rays would never see the sun; they see a disc of
``sun_radius_deg`` (default :data:`SUN_RADIUS_DEG`) with radiance ``E / Omega`` around its direction
(contre-jour frames, glare).

Glossy and specular surfaces (windows, car paint, wet asphalt) reflect that disc too. Its light reaches a
vertex by two estimators, combined with the power heuristic as if the disc were sampled uniformly
(``p_l = 1 / Omega``):

* the shadow ray towards the sun's centre (the delta sun): ``beta f(d_sun) E w_l``,
  ``w_l = p_l^2 / (p_l^2 + p_b(d_sun)^2)``;
* a BSDF-sampled ray that escapes inside the disc: ``beta (E / Omega) w_b``,
  ``w_b = p_b^2 / (p_l^2 + p_b^2)`` (1 after a delta lobe, e.g. a mirror or clear glass).

A diffuse or glossy lobe has ``p_b << 1 / Omega`` (~1000 for a 1 deg disc), so ``w_l ~ 1``: the delta sun,
noise-free, as Mitsuba's ``path`` computes it. A near-specular lobe, narrower than the disc, has ``p_b >> 1 /
Omega``: its reflection is the disc's image (a delta sun's pinpoint highlight would alias); a delta lobe sees only
the disc. For a lobe about as wide as the disc the sum approximates the integral over the disc.

With ``sun_disc = true`` (set by :func:`integrator_dict` when a ``sun_radius_deg`` is given, e.g. a Blender sun
lamp's Angle) the shadow ray's direction is drawn uniformly in the disc instead (density ``1 / Omega = p_l``,
weight ``E``): the estimator those MIS weights assume, unbiased for a disc sun: soft shadows and highlights as wide
as Cycles' (half-max area 432 px, Cycles 432), with sampling noise in penumbrae and highlights.

Texture filtering: at the camera vertex the hit's texture-coordinate partials are computed from the ray
differentials, scaled so that each sample's lookup covers ``texture_footprint_px`` pixels (default 1;
0 = no partials, i.e. unfiltered lookups); :mod:`bslam.scenes.mipmap` textures use them.

Baked lighting (``lighting = "baked"``, :mod:`bslam.render.bake`): the scene's meshes carry the smooth irradiance
``E_s / pi`` (everything but the delta lights' direct part) per vertex. A camera vertex then takes, with no sampling
noise, the bake through its diffuse lobes, ``f_d(wi, n) pi (E_s / pi)`` (``A E_s / pi`` for a Lambertian BSDF; a
coating's substrate at normal incidence), plus the delta lights' shadow-ray terms; this is the ``delta`` AOV, which a
denoiser leaves alone. A surface with glossy or delta lobes (wet asphalt, paint, glass) adds, with those lobes only (a
``BSDFContext`` type mask), one MIS sample of the smooth lights and one BSDF-sampled segment that ends at what it
reflects: the sky and the sun's disc (the weights above, with the glossy lobes' pdf), or a surface's baked radiance
plus its delta lights (at ``max_depth >= 3``; that surface is seen through its diffuse lobes, as a Lambertian
``f_d(wo) = f_d(n) cos``: its own reflections of the sky and of the sun are left out, as is a second segment through
glass); shadow rays test the unrefined scene (the same surfaces in far fewer triangles). Mitsuba's ``principled``
ignores the type masks in ``eval`` and ``sample``; its diffuse part ``f_d`` (Burley's diffuse, retro-reflection and
sheen) is evaluated by :func:`bslam.render.lobes.principled_diffuse` (for uniform metallic, roughness and sheen; found
per lane by BSDF pointer), so it takes the bake through ``f_d`` and, for ``f - f_d``, one segment sampled from its GGX
lobe (weight ``(f - f_d) / p``). Any other BSDF whose ``eval`` ignores the masks takes the light sample and the
segment with all its lobes instead of the bake. The reflected surface's texture is looked up with the lobe's footprint
(a ray cone ``1 / sqrt(pi p)`` wide for a sample of density ``p``). The sun's glossy highlight at the camera vertex is
kept out of the ``delta`` AOV (its lobe can be narrower than the shadows' detail). A scene without glossy BSDFs traces
no second segment.

For the bake itself (``bake_white = true``) a white Lambertian stands in for the camera vertex's BSDF, so that the
radiance minus the ``delta`` AOV estimates ``E_s / pi`` on any surface, glossy ones included.

Registered as the Mitsuba plugin ``bslam_path`` by :func:`register`; the JIT variants trace ``sample`` (the loop
over path vertices unrolled). Scalar variants would call Python per sample: the renderer uses Mitsuba's ``path``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bslam.render.compact import Deep
from bslam.render.lobes import (
    baked_plan,
    contexts,
    lobes_all_narrow,
    lobes_selectable,
    normal_dir,
    principled_diffuse,
    principled_glossy_pdf,
    principled_glossy_sample,
    principled_params,
    smooth_flags,
)
from bslam.render.path_settings import (
    AOV_NAMES,
    LIGHTING,
    MAX_DEPTH_LIMIT,
    N_AOV_CHANNELS,
    PLUGIN,
    SECOND_MOMENT_NAME,
    SUN_RADIUS_DEG,
    PathSettings,
    integrator_dict,
)

__all__ = ["PLUGIN", "AOV_NAMES", "N_AOV_CHANNELS", "SECOND_MOMENT_NAME", "register", "integrator_dict", "MAX_DEPTH_LIMIT",
           "SUN_RADIUS_DEG", "LIGHTING", "ATTRIBUTE", "PathSettings", "RR_FROM_SEGMENT", "RR_MIN_DEPTH"]

#: ``lighting = "path"`` at ``max_depth >= RR_MIN_DEPTH``: the first path segment (0 = the camera ray) that Russian
#: roulette may end, and from which the paths still alive are traced on a compacted wavefront (:class:`bslam.render.compact.Deep`);
#: below ``RR_MIN_DEPTH`` (bslam's default depth 3, whose last segment is a cheap test for the sky) every segment is
#: traced for every lane, as before roulette existed
RR_FROM_SEGMENT = 2
RR_MIN_DEPTH = 4
#: the per-vertex attribute of the meshes :mod:`bslam.render.bake` refines and bakes: smooth irradiance / pi (RGB)
ATTRIBUTE = "vertex_bslam_irr"


def register() -> None:
    """Register ``bslam_path`` with Mitsuba (idempotent; needs a JIT variant set)."""
    from bslam.backend import register_plugin

    register_plugin("integrator", PLUGIN, _make_class)


def _make_class(mi):
    """The Mitsuba plugin class for the current variant (``mi.SamplingIntegrator`` exists once a variant is set):
    its properties are read into :class:`PathSettings`, its ``sample`` is :meth:`_Tracer.sample`."""

    class BslamPath(mi.SamplingIntegrator):
        def __init__(self, props):
            super().__init__(props)
            self.settings = PathSettings.from_props(props)
            self.tracer = _Tracer(mi, self.settings)

        def aov_names(self):
            if not self.settings.aovs:
                return []
            return list(AOV_NAMES) + ([SECOND_MOMENT_NAME] if self.settings.second_moment else [])

        def to_string(self):
            return self.settings.describe()

        def use_visibility_scene(self, scene):
            """Test shadow rays against ``scene`` (same surfaces as the rendered one: the renderer passes a bake's
            unrefined scene; None: the rendered scene)."""
            self.tracer.visibility = scene

        def sample(self, scene, sampler, ray_, medium=None, active=True):
            L, valid, aovs = self.tracer.sample(scene, sampler, ray_, active)
            if self.settings.second_moment:  # Y^2 of this sample: its pixel mean is the luminance's second moment
                y = 0.2126 * L[0] + 0.7152 * L[1] + 0.0722 * L[2]
                aovs = list(aovs) + [y * y]
            return L, valid, aovs

    return BslamPath


class _Tracer:
    """The estimators of ``bslam_path`` (module docstring) for one :class:`PathSettings`: :meth:`sample` traces a
    wavefront of rays; ``mi`` and ``dr`` are the current variant's Mitsuba and Dr.Jit."""

    def __init__(self, mi, settings: PathSettings):
        import drjit as dr

        self.mi, self.dr = mi, dr
        self.max_depth = settings.max_depth
        self.want_aovs = settings.aovs
        self.hide = settings.hide_emitters
        self.footprint_px = settings.texture_footprint_px
        self.lighting = settings.lighting
        self.cos_disc = settings.cos_disc
        self.sun_disc = settings.sun_disc
        self.inv_disc_omega = settings.inv_disc_omega
        # the scene shadow rays test (:meth:`BslamPath.use_visibility_scene`): a bake's unrefined scene, the same
        # surfaces in fewer triangles (exported street: 9770 against 1.84 M); None = the scene being rendered
        self.visibility = None
        # the bake's estimator (bslam.render.bake): a white Lambertian stands in for the camera vertex's BSDF, so
        # the radiance minus its delta part is the smooth irradiance / pi of any surface (glossy ones too)
        self._white = None
        if settings.bake_white:
            self._white = mi.load_dict({"type": "twosided", "bsdf": {
                "type": "diffuse", "reflectance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}})

    def sample(self, scene, sampler, ray_, active=True):
        """``(L, valid, aovs)`` of the rays ``ray_`` (``mi.SamplingIntegrator.sample``, with no medium)."""
        mi, dr = self.mi, self.dr
        lt = _Lights(mi, scene)
        if self.lighting == "baked" and self.max_depth >= 2:
            return self._sample_baked(mi, dr, scene, lt, sampler, ray_, active)
        return self._sample_path(mi, dr, scene, lt, sampler, ray_, active)

    def _sample_path(self, mi, dr, scene, lt, sampler, ray_, active):
        """``lighting = "path"``: every vertex takes the delta lights by shadow rays and one MIS sample of the smooth
        lights, then continues along a BSDF sample (module docstring)."""
        ctx = mi.BSDFContext()
        ray = mi.Ray3f(ray_)
        active = mi.Bool(active)
        L = mi.Spectrum(0.0)
        beta = mi.Spectrum(1.0)
        prev_si = dr.zeros(mi.SurfaceInteraction3f)
        prev_pdf = mi.Float(1.0)
        prev_delta = mi.Bool(True)   # camera vertex: emission is taken with weight 1
        prev_nee = True  # whether the previous vertex took a smooth-light sample (the MIS weight of what follows)
        delta0 = mi.Spectrum(0.0)  # the delta lights' part at the camera vertex (none at max_depth 1)
        valid = mi.Bool(False)
        aovs, deep = None, None
        si0 = bsdf0 = hit0 = None  # the camera vertex (set at depth 0)
        for depth in range(self.max_depth):
            last = depth == self.max_depth - 1
            first = depth == 0
            if depth == RR_FROM_SEGMENT and self.max_depth >= RR_MIN_DEPTH:
                # the segments Russian roulette thins run on the surviving lanes alone (bslam.render.compact)
                aovs = self._aovs(mi, dr, si0, bsdf0, hit0, delta0) if self.want_aovs else []
                deep = Deep(mi, dr, sampler, L, valid, aovs, ray, active, beta, prev_si, prev_pdf, prev_delta)
                if deep.n == 0:
                    break
                sampler, L, ray, active, beta, prev_si, prev_pdf, prev_delta = deep.state
            if last and not lt.has_area and not first:
                # the last segment only collects sky radiance and the sun disc: an occlusion test is enough
                L = self._escaped(mi, dr, scene, lt, L, ray, active, beta, prev_si, prev_pdf, prev_delta, prev_nee)
                break
            si = scene.ray_intersect(ray, mi.RayFlags.All, coherent=first, active=active)
            hit = active & si.is_valid()
            if first:
                self._uv_partials(mi, dr, si, ray_, sampler)
                valid = hit | (lt.env is not None and not self.hide)
            if not (first and self.hide):
                # area lights and the sky reached by this segment; a directional sun is a delta light (lit by
                # the shadow rays below) that rays see as a disc of apparent radius r and radiance E / Omega,
                # Omega = 2 pi (1 - cos r): camera rays with weight 1, BSDF-sampled rays with the MIS weight
                # against the shadow ray (module docstring)
                L = self._seen(mi, dr, scene, lt, L, si, ray, active, beta, prev_si, prev_pdf, prev_delta, first,
                               prev_nee)
            bsdf = self._white if (first and self._white is not None) else si.bsdf(ray)
            if first:
                # the camera vertex, for the AOVs (a copy of the mask: ``active`` aliases ``hit`` and is and-ed
                # in place below)
                si0, bsdf0, hit0 = si, bsdf, mi.Bool(hit)
            if last:
                break
            active = hit
            # ---- every delta light: one deterministic shadow ray each
            c = self._delta_lights(mi, dr, scene, lt, si, bsdf, sampler, active, ctx, beta)
            L += c
            if first:
                delta0 = c
            # ---- one MIS sample of the smooth lights (sky, area lights); past the camera vertex none of a uniform
            # sky (_Lights.uniform_sky: a constant emitter, infinite and not spatially varying): the BSDF's own sample
            # beats its uniform-sphere one at a diffuse or glossy vertex (exported street: 1.3x the efficiency)
            nee = first or not lt.uniform_sky
            if nee:
                L += self._smooth_sample(mi, dr, scene, lt, si, bsdf, sampler, active, ctx, beta)
            # ---- continue along a BSDF sample
            bs, bw = bsdf.sample(ctx, si, sampler.next_1d(active), sampler.next_2d(active), active)
            beta *= bw
            prev_si = si
            prev_pdf = bs.pdf
            prev_delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
            prev_nee = nee
            ray = si.spawn_ray(si.to_world(bs.wo))
            active &= (bs.pdf > 0) & dr.any(bw != 0.0)
            if depth + 1 >= RR_FROM_SEGMENT and self.max_depth >= RR_MIN_DEPTH:
                # Russian roulette before the segment depth + 1: it is traced with probability
                # q = min(sqrt(max beta), 1) and then carries beta / q (unbiased: E = q * (beta / q)); the sqrt
                # keeps paths of dim throughput a little longer than q = max beta would
                q = dr.minimum(dr.sqrt(dr.max(beta)), 1.0)
                go = active & (sampler.next_1d(active) < q)
                beta = dr.select(go, beta / dr.maximum(q, 1e-8), 0.0)
                active = go
        if deep is not None:
            return deep.merge(L), valid, aovs
        # (depth 0 always intersects: si0 exists)
        return L, valid, (self._aovs(mi, dr, si0, bsdf0, hit0, delta0) if self.want_aovs else [])

    def _aovs(self, mi, dr, si, bsdf, hit, delta):
        """The denoiser's channels (:data:`AOV_NAMES`) at the camera vertex: albedo, shading normal, distance and
        the noise-free part ``delta``."""
        alb = dr.select(hit, bsdf.eval_diffuse_reflectance(si, hit), 0.0)
        nrm = dr.select(hit, si.sh_frame.n, 0.0)
        dep = dr.select(hit, si.t, 0.0)
        return [alb[0], alb[1], alb[2], nrm[0], nrm[1], nrm[2], dep, delta[0], delta[1], delta[2]]

    def _sample_baked(self, mi, dr, scene, lt, sampler, ray_, active):
        """``lighting = "baked"`` (module docstring): the camera vertex takes the bake through its diffuse lobes
        and the delta lights by shadow rays; its glossy and delta lobes take one MIS sample of the smooth lights
        and trace one BSDF-sampled segment to what they reflect: the sky, the sun's disc, or a surface's baked
        radiance plus its delta lights. A BSDF whose lobes cannot be selected apart (``principled``) takes the
        light sample and the segment with all its lobes instead of the bake. Steps: :func:`~bslam.render.lobes.baked_plan` (trace
        time), the camera vertex, :meth:`_baked_lanes`, :meth:`_baked_direct`, :meth:`_baked_reflections`."""
        plan = baked_plan(mi, scene)
        one = mi.Spectrum(1.0)
        ray = mi.Ray3f(ray_)
        active = mi.Bool(active)
        si = scene.ray_intersect(ray, mi.RayFlags.All, coherent=True, active=active)
        hit = active & si.is_valid()
        self._uv_partials(mi, dr, si, ray_, sampler)
        valid = hit | (lt.env is not None and not self.hide)
        L = mi.Spectrum(0.0)
        if not self.hide:  # emitters and the sun's disc seen directly (weight 1)
            L = self._seen(mi, dr, scene, lt, L, si, ray, active, one, None, None, None, True)
        bsdf = si.bsdf(ray)
        lanes = self._baked_lanes(mi, dr, si, bsdf, hit, plan)
        c, L = self._baked_direct(mi, dr, scene, lt, L, si, bsdf, sampler, lanes, plan)
        L += c
        if plan.any_glossy:
            L = self._baked_reflections(mi, dr, scene, lt, L, si, bsdf, sampler, lanes, plan)
        return L, valid, (self._aovs(mi, dr, si, bsdf, hit, c) if self.want_aovs else [])

    def _baked_lanes(self, mi, dr, si, bsdf, hit, plan):
        """The camera vertex's lanes by how baked lighting treats their BSDF (:class:`_BakedLanes`)."""
        splits = plan.splits
        g = hit & ~smooth_flags(mi, bsdf.flags()) if plan.any_glossy else None
        pr = principled_params(mi, dr, bsdf, splits, g) if splits else None
        spl = g & pr["ok"] if splits else None  # split principled lanes: baked like the selectable ones
        if splits:  # the base colour (a texture lookup) once for the four evaluations of f_d below
            pr["base"] = mi.Color3f(bsdf.eval_diffuse_reflectance(si, spl))
        rest = g & ~spl if splits else g
        mixed = rest & ~lobes_selectable(mi, dr, si, bsdf, rest) if plan.any_mixed else None
        sel_g = (rest & ~mixed if plan.any_mixed else rest) if plan.n_sel else None
        sel = hit
        if plan.any_mixed:
            sel = sel & ~mixed
        if splits:
            sel = sel & ~spl
        return _BakedLanes(sel=sel, sel_g=sel_g, spl=spl, pr=pr, mixed=mixed)

    def _baked_direct(self, mi, dr, scene, lt, L, si, bsdf, sampler, lanes, plan):
        """The camera vertex's noise-free part ``c``: the bake through the diffuse lobes and every delta light's
        shadow ray; the sun's glossy term (weighted against the glossy segment that reaches its disc) is kept
        apart, added to ``L``. Returns ``(c, L)``."""
        ctx, ctx_d, ctx_g = contexts(mi)
        one = mi.Spectrum(1.0)
        sel, spl, pr, mixed = lanes.sel, lanes.spl, lanes.pr, lanes.mixed
        splits, n_sel = plan.splits, plan.n_sel
        c = self._baked_radiance(mi, dr, si, bsdf, sel, ctx_d, ATTRIBUTE)
        if splits:
            c += self._pr_baked(mi, dr, si, bsdf, spl, pr, ATTRIBUTE)
        if splits and not n_sel:
            # one shadow ray per delta light for the diffuse and the split principled lanes together (the diffuse
            # lanes' whole value is their diffuse part)
            c_d, c_g = self._delta_lights(mi, dr, scene, lt, si, bsdf, sampler, sel | spl, ctx, one, pr=pr)
            c += c_d
            L += c_g
        else:
            if n_sel:
                c_d, c_g = self._delta_lights(mi, dr, scene, lt, si, bsdf, sampler, sel, ctx, one, (ctx_d, ctx_g))
                c += c_d
                L += c_g
            else:
                c += self._delta_lights(mi, dr, scene, lt, si, bsdf, sampler, sel, ctx, one)
            if splits:
                c_d, c_g = self._delta_lights(mi, dr, scene, lt, si, bsdf, sampler, spl, ctx, one, pr=pr)
                c += c_d
                L += c_g
        if plan.any_mixed:
            L += self._delta_lights(mi, dr, scene, lt, si, bsdf, sampler, mixed, ctx, one)
        return c, L

    def _baked_reflections(self, mi, dr, scene, lt, L, si, bsdf, sampler, lanes, plan):
        """The camera vertex's glossy and delta lobes (:meth:`_reflection`, once per kind of lane); returns ``L``
        plus them."""
        ctx, _, ctx_g = contexts(mi)
        # near-specular lobes only (wet road, issue 20), or any under a constant sky alone (a uniform light sample):
        # BSDF sampling alone finds the sky they reflect; the sky's light sample cost a third of the frame
        nee = not lobes_all_narrow(mi, scene) and not lt.uniform_sky
        any_mixed, splits = plan.any_mixed, plan.splits
        if plan.n_sel:
            L = self._reflection(mi, dr, scene, lt, L, si, bsdf, sampler, lanes.sel_g, ctx_g, ATTRIBUTE, any_mixed,
                                 nee, splits=splits)
        if any_mixed:
            L = self._reflection(mi, dr, scene, lt, L, si, bsdf, sampler, lanes.mixed, ctx, ATTRIBUTE, any_mixed,
                                 True, splits=splits)
        if splits:
            # the glossy part f - f_d, its segment drawn from its GGX lobe; a smooth sky reflected in that lobe is
            # found by the segment alone (weight 1): its light sample, a shadow ray and two BSDF evaluations, cost
            # a quarter of the frame for no less noise (exported street, 4 spp: 0.46 -> 0.35 CPU-s, RMSE 4.59 ->
            # 4.57; the principled street's sky map 0.55 -> 0.38 s, 4.72 -> 4.76); area lights keep it
            L = self._reflection(mi, dr, scene, lt, L, si, bsdf, sampler, lanes.spl, ctx, ATTRIBUTE, any_mixed,
                                 lt.has_area, pr=lanes.pr, splits=splits)
        return L

    def _pr_baked(self, mi, dr, si, bsdf, m, pr, attribute):
        """The bake through a split principled BSDF's diffuse part: ``f_d(wi, n) pi (E_s / pi)``."""
        f = principled_diffuse(mi, dr, si, bsdf, normal_dir(mi, dr, si), pr, m)
        irr = mi.Color3f(si.shape.eval_attribute_3(attribute, si, m))
        return dr.select(m, f * (math.pi * irr), 0.0)

    def _reflection(self, mi, dr, scene, lt, L, si, bsdf, sampler, g, ctx_l, attribute, any_mixed, nee, pr=None,
                    splits=()):
        """The lobes of ``ctx_l`` at the camera vertex (lanes ``g``): one MIS sample of the smooth lights (``nee``;
        else the segment alone finds them, weight 1) and one BSDF-sampled segment to the sky, the sun's disc,
        or the reflected surface's baked radiance plus its delta lights (``max_depth >= 3``); returns ``L`` plus
        them. With ``pr`` (a split principled BSDF, :func:`principled_params`) the glossy part ``f - f_d``: sampled from
        its GGX lobe (:func:`~bslam.render.lobes.principled_glossy_sample`; the BSDF's own ``sample`` ignores type
        masks and mostly picks the diffuse lobe) with the weight ``(f - f_d) / p``; the light sample and the sun's
        shadow ray weigh against that density."""
        ctx, ctx_d, _ = contexts(mi)
        one = mi.Spectrum(1.0)
        if nee:
            L += self._smooth_sample(mi, dr, scene, lt, si, bsdf, sampler, g, ctx_l, one, pr=pr)
        if pr is None:
            bs, beta = bsdf.sample(ctx_l, si, sampler.next_1d(g), sampler.next_2d(g), g)
            wo, pdf = bs.wo, bs.pdf
            after_delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
        else:  # the glossy part f - f_d, sampled from its GGX lobe (principled_glossy_sample)
            wo, pdf = principled_glossy_sample(mi, dr, si, pr, sampler.next_2d(g))
            ok = g & (pdf > 0)
            f = bsdf.eval(ctx_l, si, wo, ok) - principled_diffuse(mi, dr, si, bsdf, wo, pr, ok)
            beta = dr.select(ok, f / dr.maximum(pdf, 1e-30), 0.0)
            after_delta = mi.Bool(False)
        g = g & (pdf > 0) & dr.any(beta != 0.0)
        ray2 = si.spawn_ray(si.to_world(wo))
        if self.max_depth < 3:  # depth 2: a reflection shows only the sky and the sun's disc
            return self._escaped(mi, dr, scene, lt, L, ray2, g, beta, si, pdf, after_delta, nee)
        si2 = scene.ray_intersect(ray2, mi.RayFlags.All, coherent=False, active=g)
        hit2 = g & si2.is_valid()
        if self.footprint_px > 0:
            self._lobe_partials(mi, dr, si2, ray2, pdf, after_delta)
        L = self._seen(mi, dr, scene, lt, L, si2, ray2, g, beta, si, pdf, after_delta, False, nee)
        bsdf2 = si2.bsdf(ray2)
        m2 = hit2
        if splits:  # a reflected split principled surface: its diffuse part under the bake
            pr2 = principled_params(mi, dr, bsdf2, splits, m2)
            c2 = self._pr_baked(mi, dr, si2, bsdf2, pr2["ok"], pr2, attribute)
            m2 = m2 & ~pr2["ok"]
            c2 += self._baked_radiance(mi, dr, si2, bsdf2, m2, ctx_d, attribute)
        elif not any_mixed:
            # every reflected surface through its diffuse lobes alone, a Lambertian f_d(wo) = f_d(n) cos (exact for
            # diffuse and bslam_principled; a coating's substrate at normal incidence, as the bake is): one BSDF
            # evaluation for the bake and the delta lights (exported street, 3 spp: 0.31 -> 0.28 CPU-s, RMSE against
            # the 256-spp path frame 4.68 -> 4.56: the sun's glint on the reflected surface was noise)
            f_n = bsdf2.eval(ctx_d, si2, normal_dir(mi, dr, si2), hit2)
            irr = mi.Color3f(si2.shape.eval_attribute_3(attribute, si2, hit2))
            c2 = dr.select(hit2, f_n * (math.pi * irr), 0.0)
            return L + beta * (c2 + self._delta_lights_diffuse(mi, dr, scene, lt, si2, f_n, sampler, hit2))
        else:
            c2 = self._baked_radiance(mi, dr, si2, bsdf2, hit2, ctx_d, attribute)
        if any_mixed:  # another BSDF whose lobes cannot be selected apart: its albedo under the bake
            m2 = m2 & ~lobes_selectable(mi, dr, si2, bsdf2, m2)
            irr = mi.Color3f(si2.shape.eval_attribute_3(attribute, si2, m2))
            c2 = dr.select(m2, bsdf2.eval_diffuse_reflectance(si2, m2) * irr, c2)
        c2 += self._delta_lights(mi, dr, scene, lt, si2, bsdf2, sampler, hit2, ctx, one, disc_mis=False)
        return L + beta * c2

    def _delta_lights_diffuse(self, mi, dr, scene, lt, si, f_n, sampler, active):
        """Every delta light through a Lambertian lobe whose value at the normal is ``f_n``: ``f_n max(cos_k, 0)
        E_k V(d_k)`` summed over ``k`` (``cos_k`` on the side ``si.wi`` comes from)."""
        side = normal_dir(mi, dr, si).z
        out = mi.Spectrum(0.0)
        for e in lt.delta:
            wo, ok, ew = self._delta_ray(mi, dr, scene, lt, e, si, sampler, active)
            cos = wo.z * side
            out += dr.select(ok & (cos > 0.0), f_n * cos * ew, 0.0)
        return out

    # ------------------------------------------------------------------ estimators shared by both lightings
    def _uv_partials(self, mi, dr, si, ray_, sampler):
        """Texture footprint of the camera vertex for mip-mapped textures (``bslam_bitmap``)."""
        if self.footprint_px <= 0:
            return
        # mi.render scales the ray differentials to one sample's share of the pixel (1 / sqrt(spp)); each
        # lookup here covers footprint_px whole pixels instead, so the pixel is the texture filtered by
        # box * box (a 2-pixel triangle, as a sensor's optical low-pass gives) with less noise
        rd = mi.RayDifferential3f(mi.Ray3f(ray_))  # (a RayDifferential3f copy drops the differentials)
        rd.o_x, rd.o_y, rd.d_x, rd.d_y = ray_.o_x, ray_.o_y, ray_.d_x, ray_.d_y
        rd.has_differentials = True
        rd.scale_differential(dr.opaque(mi.Float, self.footprint_px * math.sqrt(sampler.sample_count())))
        si.compute_uv_partials(rd)

    def _lobe_partials(self, mi, dr, si, ray, pdf, after_delta):
        """Texture footprint of a glossy lobe's hit: a ray cone as wide as the lobe, ``1 / sqrt(pi p)`` [rad]
        for a sample of solid-angle density ``p`` (a cone of half-angle ``theta`` spans ``pi theta^2``; none
        after a delta lobe), so a sample reads the texture averaged over the lobe's width: the reflection's
        mean is unchanged, its texture noise at few samples lower."""
        w = dr.select(after_delta, 0.0, dr.minimum(dr.rsqrt(math.pi * dr.maximum(pdf, 1e-4)), 0.5))
        fr = mi.Frame3f(ray.d)
        rd = mi.RayDifferential3f(ray)
        rd.o_x, rd.o_y = ray.o, ray.o
        rd.d_x, rd.d_y = dr.normalize(ray.d + w * fr.s), dr.normalize(ray.d + w * fr.t)
        rd.has_differentials = True
        si.compute_uv_partials(rd)

    def _mis_emission(self, mi, dr, lt, em, si, prev_si, prev_pdf, prev_delta, active):
        """Power-heuristic weight of emission reached by a BSDF sample (density ``prev_pdf`` at ``prev_si``)
        against the light sample of the same emitter: ``p_b^2 / (p_b^2 + p_e^2)``, 1 after a delta lobe."""
        ds = mi.DirectionSample3f(lt.scene, si, prev_si)
        p_e = em.pdf_direction(prev_si, ds, active) / lt.n_s
        return dr.select(prev_delta, 1.0, dr.square(prev_pdf) / (dr.square(prev_pdf) + dr.square(p_e)))

    def _seen(self, mi, dr, scene, lt, L, si, ray, active, beta, prev_si, prev_pdf, prev_delta, first, nee=True):
        """What a segment sees where it ends: an area light's or the sky's emission (weight 1 for camera rays
        and where no light sample was taken, ``nee`` false; else the MIS weight against light sampling) and,
        where it escapes, the sun's disc; returns ``L`` plus them."""
        if lt.n_s > 0:
            em = si.emitter(scene, active)  # the sky where the ray escaped; null (-> 0) on plain surfaces
            w = mi.Float(1.0) if first or not nee else self._mis_emission(mi, dr, lt, em, si, prev_si, prev_pdf, prev_delta,
                                                              active)
            L += dr.select(active, beta * em.eval(si, active) * w, 0.0)
        if lt.suns:
            L += self._disc(mi, dr, lt.suns, ray, active & ~si.is_valid(), beta,
                              mi.Float(1.0) if first else prev_pdf, mi.Bool(True) if first else prev_delta)
        return L

    def _escaped(self, mi, dr, scene, lt, L, ray, active, beta, prev_si, prev_pdf, prev_delta, nee=True):
        """A last segment that only needs the sky and the sun's disc where it escapes (an occlusion test); returns
        ``L`` plus them."""
        if lt.env is None and not lt.suns:
            return L
        esc = active & ~self._vis(scene).ray_test(ray, active)
        L += self._disc(mi, dr, lt.suns, ray, esc, beta, prev_pdf, prev_delta)
        if lt.env is not None:
            si_e = dr.zeros(mi.SurfaceInteraction3f)
            si_e.wi = -ray.d
            si_e.t = dr.inf
            ds = dr.zeros(mi.DirectionSample3f)
            ds.d = ray.d
            p_e = lt.env.pdf_direction(prev_si, ds, esc) / lt.n_s
            w = dr.select(prev_delta | (not nee), 1.0, dr.square(prev_pdf) / (dr.square(prev_pdf) + dr.square(p_e)))
            L += dr.select(esc, beta * lt.env.eval(si_e, esc) * w, 0.0)
        return L

    def _delta_lights(self, mi, dr, scene, lt, si, bsdf, sampler, active, ctx, beta, split=None, disc_mis=True,
                      pr=None):
        """Every delta light by one deterministic shadow ray: ``beta f(wo, d_k) E_k V(d_k)`` summed over ``k``. The
        sun's term takes the weight ``p_l^2 / (p_l^2 + p_b^2)`` against BSDF samples that reach its disc
        (``disc_mis``; no such sample follows where it is off). With ``split = (ctx_d, ctx_g)`` (baked lighting,
        which samples only the glossy lobes) the sum is returned in two parts, the diffuse lobes' and the
        glossy lobes' (only those weighted): a glossy lobe narrower than the pixel's shadow detail aliases,
        so the sharp sun highlight is kept apart from the noise-free part. With ``pr`` (a split principled BSDF) the
        two parts are ``f_d`` (:func:`~bslam.render.lobes.principled_diffuse`) and ``f - f_d``, the latter weighted
        with the whole BSDF's pdf (it is what the glossy segment samples)."""
        p_l = self.inv_disc_omega
        out = mi.Spectrum(0.0)
        out_g = mi.Spectrum(0.0)
        for e in lt.delta:
            wo, ok, ew = self._delta_ray(mi, dr, scene, lt, e, si, sampler, active)
            if pr is not None:  # (lanes other than pr["ok"]: diffuse BSDFs, all of f is their diffuse part)
                f = bsdf.eval(ctx, si, wo, ok)
                f_d = dr.select(pr["ok"], principled_diffuse(mi, dr, si, bsdf, wo, pr, ok & pr["ok"]), f)
                w = 1.0
                if any(e is s for s in lt.suns):  # against the glossy segment's density reaching the disc
                    w = p_l * p_l / (p_l * p_l + dr.square(principled_glossy_pdf(mi, dr, si, pr, wo)))
                out_g += dr.select(ok, beta * (f - f_d) * w * ew, 0.0)
                out += dr.select(ok, beta * f_d * ew, 0.0)
                continue
            if not (disc_mis and any(e is s for s in lt.suns)):
                f = bsdf.eval(ctx, si, wo, ok)
            elif split is None:
                f, p_b = bsdf.eval_pdf(ctx, si, wo, ok)
                f = f * (p_l * p_l / (p_l * p_l + dr.square(p_b)))
            else:
                f_g, p_g = bsdf.eval_pdf(split[1], si, wo, ok)
                out_g += dr.select(ok, beta * f_g * (p_l * p_l / (p_l * p_l + dr.square(p_g))) * ew, 0.0)
                f = bsdf.eval(split[0], si, wo, ok)
            out += dr.select(ok, beta * f * ew, 0.0)
        return out if (split is None and pr is None) else (out, out_g)

    def _delta_ray(self, mi, dr, scene, lt, e, si, sampler, active):
        """The delta light ``e`` at ``si``: ``(wo, ok, ew)``, its direction (local frame), whether its shadow ray is
        unoccluded, and its weight (irradiance at normal incidence)."""
        if self.sun_disc and any(e is s for s in lt.suns):
            # a disc sun: a direction uniform in the disc (density 1 / Omega = p_l, radiance E / Omega: the
            # weight is E), the estimator the MIS weights of _delta_lights already assume
            ds, ew = e.sample_direction(si, mi.Point2f(0.5), active)
            d = mi.Frame3f(ds.d).to_world(mi.warp.square_to_uniform_cone(sampler.next_2d(active), self.cos_disc))
            ok = active & (ds.pdf != 0) & ~self._vis(scene).ray_test(si.spawn_ray(d), active)
            return si.to_local(d), ok, ew
        ds, ew = e.sample_direction(si, sampler.next_2d(active), active)
        sun = any(e is s for s in lt.suns)  # a direction: its whole ray (_Lights.infinite)
        shadow = si.spawn_ray(ds.d) if sun else si.spawn_ray_to(ds.p)
        ok = active & (ds.pdf != 0) & ~self._vis(scene).ray_test(shadow, active)
        return si.to_local(ds.d), ok, ew

    def _vis(self, scene):
        """The scene shadow rays test (``visibility``, else ``scene``)."""
        return scene if self.visibility is None else self.visibility

    def _smooth_sample(self, mi, dr, scene, lt, si, bsdf, sampler, active, ctx, beta, pr=None):
        """One multiple-importance-sampled sample of the smooth lights (sky, area lights): an emitter ``j`` out
        of ``n_s``, ``beta f(wo, d) L_j(d) V(d) w_e / (p_j(d) / n_s)``, ``w_e = p_e^2 / (p_e^2 + p_b^2)``
        (``pr``: a split principled BSDF's glossy part, ``f - f_d``)."""
        if lt.n_s == 0:
            return mi.Spectrum(0.0)
        u_sel = sampler.next_1d(active)
        if lt.n_s == 1:
            emj = lt.ems[lt.smooth_idx[0]]
        else:
            j = dr.minimum(mi.UInt32(u_sel * lt.n_s), lt.n_s - 1)
            emj = dr.gather(mi.EmitterPtr, lt.all_ptrs, dr.gather(mi.UInt32, lt.smooth_map, j, active), active)
        ds, ew = emj.sample_direction(si, sampler.next_2d(active), active)
        if lt.n_s == 1:  # an environment: the whole direction (_Lights.infinite); an area light: up to its point
            shadow = si.spawn_ray(ds.d) if lt.infinite[0] else si.spawn_ray_to(ds.p)
        else:
            shadow = dr.select(mi.has_flag(emj.flags(), mi.EmitterFlags.Infinite), si.spawn_ray(ds.d),
                               si.spawn_ray_to(ds.p))
        ok = active & (ds.pdf > 0) & ~self._vis(scene).ray_test(shadow, active)
        if pr is None:
            f, p_b = bsdf.eval_pdf(ctx, si, si.to_local(ds.d), ok)
        else:  # the glossy part, weighed against its GGX segment's density
            wo = si.to_local(ds.d)
            f = bsdf.eval(ctx, si, wo, ok) - principled_diffuse(mi, dr, si, bsdf, wo, pr, ok)
            p_b = principled_glossy_pdf(mi, dr, si, pr, wo)
        p_e = ds.pdf / lt.n_s
        w = dr.square(p_e) / (dr.square(p_e) + dr.square(p_b))
        return dr.select(ok, beta * f * ew * (w * lt.n_s), 0.0)

    def _baked_radiance(self, mi, dr, si, bsdf, m, ctx_d, attribute):
        """The bake through the diffuse lobes: ``f_d(wi, n) pi (E_s / pi)``, ``E_s / pi`` interpolated from the
        refined mesh's vertices (for a Lambertian BSDF ``A E_s / pi``; a coating's substrate brings its own
        Fresnel and internal-scattering factors, taken at normal incidence)."""
        f = bsdf.eval(ctx_d, si, normal_dir(mi, dr, si), m)
        irr = mi.Color3f(si.shape.eval_attribute_3(attribute, si, m))
        return dr.select(m, f * (math.pi * irr), 0.0)

    def _disc(self, mi, dr, suns, ray, esc, beta, p_b, after_delta):
        """Radiance of the sun discs seen along the escaping rays ``esc``: ``E / Omega`` times ``beta`` and the MIS
        weight ``p_b^2 / (p_l^2 + p_b^2)`` (1 for camera rays and after a delta lobe, ``after_delta``)."""
        p_l = self.inv_disc_omega
        w = dr.select(after_delta, 1.0, dr.square(p_b) / (p_l * p_l + dr.square(p_b)))
        out = mi.Spectrum(0.0)
        for e in suns:
            ref = dr.zeros(mi.Interaction3f)
            ref.p = ray.o
            ds, ew = e.sample_direction(ref, mi.Point2f(0.5), esc)
            inside = esc & (dr.dot(ray.d, ds.d) >= self.cos_disc)
            out += dr.select(inside, beta * ew * (self.inv_disc_omega * w), 0.0)
        return out


class _Lights:
    """A scene's emitters as the integrator uses them (read at trace time). ``uniform_sky``: the smooth lights are
    ``constant`` emitters alone (Blender's plain world colour), whose light sample is uniform on the sphere."""

    def __init__(self, mi, scene):
        self.scene = scene
        self.ems = list(scene.emitters())
        self.delta = [e for e in self.ems if mi.has_flag(e.flags(), mi.EmitterFlags.Delta)]
        self.suns = [e for e in self.delta if mi.has_flag(e.flags(), mi.EmitterFlags.DeltaDirection)]
        self.smooth_idx = [i for i, e in enumerate(self.ems) if not mi.has_flag(e.flags(), mi.EmitterFlags.Delta)]
        self.n_s = len(self.smooth_idx)
        self.has_area = any(not self.ems[i].is_environment() for i in self.smooth_idx)
        self.env = scene.environment()
        # an infinitely distant emitter's shadow ray tests its whole direction, not the way to ds.p: Mitsuba 3.9.1
        # places ds.p 2 |p - c| or 2 r from p with its scene bounding sphere (c, r), which is invalid or covers one
        # shape only in scenes of rectangles and spheres (its path tracer then sees the sky through walls)
        self.infinite = [self.ems[i].is_environment() for i in self.smooth_idx]
        self.uniform_sky = self.n_s > 0 and all(
            mi.has_flag(self.ems[i].flags(), mi.EmitterFlags.Infinite)
            and not mi.has_flag(self.ems[i].flags(), mi.EmitterFlags.SpatiallyVarying) for i in self.smooth_idx)
        if self.n_s > 1:
            self.all_ptrs = scene.emitters_dr()
            self.smooth_map = mi.UInt32(self.smooth_idx)


@dataclass(frozen=True)
class _BakedLanes:
    """Lane masks of the camera vertex under baked lighting (``None`` where the plan has no such lanes): ``sel``
    takes the bake through the diffuse lobes (type masks select them, or no glossy lobe), ``sel_g`` its glossy lobes
    apart, ``spl`` split principled BSDFs (``pr``: their :func:`~bslam.render.lobes.principled_params`), ``mixed``
    BSDFs traced with all their lobes."""

    sel: object
    sel_g: object
    spl: object
    pr: dict | None
    mixed: object
