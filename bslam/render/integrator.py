"""``bslam_path``: a path tracer that samples every sun-like (delta) light at every vertex.

Why: Mitsuba's ``path`` integrator picks *one* emitter per vertex for next-event estimation. In a street
lit by a sun (a ``directional`` emitter, or a disc inside an ``envmap``) and a sky, a pixel in the sun
then receives the sun in only some of its samples, and at 4 samples per pixel that binomial noise is
the dominant noise of the frame. Here every *delta* emitter (``directional``, ``point``, ``spot``) gets
its own shadow ray at every vertex (zero variance: its direction is fixed), and the *smooth* emitters
(``envmap``, ``constant``, area lights) share one multiple-importance-sampled estimate:

* delta lights: ``L += beta f(wo, d_k) E_k V(d_k)`` for every delta emitter ``k``;
* smooth lights, one emitter ``j`` chosen uniformly out of ``n_s``:
  ``L += beta f(wo, d) L_j(d) V(d) w_e / (p_j(d) / n_s)`` with the power heuristic
  ``w_e = p_e^2 / (p_e^2 + p_b^2)``, ``p_e = p_j(d) / n_s``, ``p_b`` the BSDF's pdf of ``d``;
* the BSDF-sampled continuation ``beta *= f cos / p_b`` collects the emission it hits with the
  complementary weight ``p_b^2 / (p_b^2 + p_e^2)`` (weight 1 at the camera vertex and after a delta lobe).

It is unbiased for any scene (the estimator sums every light's contribution once). ``max_depth`` counts
path segments as Mitsuba does: 1 = emitters seen directly, 2 = direct lighting, 3 = one indirect bounce.
The last segment only needs to know whether it escapes to the sky, so it is a shadow-ray test when the
scene has no area lights.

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

A diffuse or glossy lobe has ``p_b << 1 / Omega`` (``1 / Omega`` is ~1000 for a 1 deg disc), so ``w_l ~ 1``:
the delta sun, noise-free, exactly what Mitsuba's ``path`` computes. A near-specular lobe, narrower than the
disc, has ``p_b >> 1 / Omega``: its reflection is the disc's image (a pinpoint highlight of a delta sun would
alias), and a delta lobe sees only the disc. The shadow ray evaluates the lobe at the disc's centre, so for a
lobe about as wide as the disc the sum approximates the integral over the disc (to the lobe's variation
across 1 deg).

Texture filtering: at the camera vertex the hit's texture-coordinate partials are computed from the ray
differentials, scaled so that each sample's lookup covers ``texture_footprint_px`` pixels (default 1;
0 = no partials, i.e. unfiltered lookups); :mod:`bslam.render.mipmap` textures use them.

Baked lighting (``lighting = "baked"``, :mod:`bslam.render.bake`): the scene's meshes carry the smooth irradiance
``E_s / pi`` (everything but the delta lights' direct part) per vertex. At a camera vertex whose BSDF has no glossy
or delta lobe the integrator adds ``albedo * E_s / pi`` (the attribute interpolated at the hit) to the delta lights'
shadow-ray terms and stops there; glossy lanes go on as full paths. A scene without any glossy BSDF traces no
further vertex at all (decided at trace time). The added term has no sampling noise and is part of the ``delta``
AOV, so the denoiser leaves it alone.

Registered as the Mitsuba plugin ``bslam_path`` by :func:`register`; the JIT variants trace ``sample``
once and reuse the kernel (the loop over path vertices is unrolled at trace time). Scalar variants are
not supported (they would call Python per sample); the renderer falls back to Mitsuba's ``path`` there.
"""

from __future__ import annotations

import math

__all__ = ["PLUGIN", "AOV_NAMES", "N_AOV_CHANNELS", "register", "integrator_dict", "MAX_DEPTH_LIMIT",
           "SUN_RADIUS_DEG"]

PLUGIN = "bslam_path"
#: AOV channel names (after RGB) when ``aovs`` is on, in this order
AOV_NAMES = ["albedo.R", "albedo.G", "albedo.B", "nn.X", "nn.Y", "nn.Z", "depth.T", "delta.R", "delta.G", "delta.B"]
N_AOV_CHANNELS = len(AOV_NAMES)
#: the vertex loop is unrolled at trace time, so its length is bounded
MAX_DEPTH_LIMIT = 8
#: apparent radius of a directional emitter's disc seen by camera rays (the real sun: 0.27 deg; the
#: shipped worlds' earlier sky map had a 1 deg disc)
SUN_RADIUS_DEG = 1.0

#: ``lighting`` property values: ``path`` (every frame path-traced) or ``baked`` (see the module docstring)
LIGHTING = ("path", "baked")


def integrator_dict(max_depth: int = 3, aovs: bool = False, hide_emitters: bool = False,
                    lighting: str = "path") -> dict:
    """Plugin dict of ``bslam_path`` for ``mi.load_dict``."""
    d = {"type": PLUGIN, "max_depth": int(max_depth), "aovs": bool(aovs), "hide_emitters": bool(hide_emitters)}
    if lighting != "path":  # the path default keeps the dict (and settings hashes) as before the option existed
        d["lighting"] = str(lighting)
    return d


def register() -> None:
    """Register ``bslam_path`` with Mitsuba (idempotent; needs a JIT variant set)."""
    from bslam.backend import register_plugin

    register_plugin("integrator", PLUGIN, _make_class)


def _make_class(mi):
    """The integrator class for the current variant (``mi.SamplingIntegrator`` exists once a variant is set)."""
    import drjit as dr

    class BslamPath(mi.SamplingIntegrator):
        def __init__(self, props):
            super().__init__(props)
            self.max_depth = int(props.get("max_depth", 3))
            if not 1 <= self.max_depth <= MAX_DEPTH_LIMIT:
                raise ValueError(f"{PLUGIN}: max_depth must be in [1, {MAX_DEPTH_LIMIT}], got {self.max_depth}")
            self.want_aovs = bool(props.get("aovs", False))
            self.hide = bool(props.get("hide_emitters", False))
            self.footprint_px = float(props.get("texture_footprint_px", 1.0))
            if not 0.0 <= self.footprint_px <= 16.0:
                raise ValueError(f"{PLUGIN}: texture_footprint_px must be in [0, 16], got {self.footprint_px}")
            r = float(props.get("sun_radius_deg", SUN_RADIUS_DEG))
            if not 0.0 < r < 10.0:
                raise ValueError(f"{PLUGIN}: sun_radius_deg must be in (0, 10), got {r}")
            self.lighting = str(props.get("lighting", "path"))
            if self.lighting not in LIGHTING:
                raise ValueError(f"{PLUGIN}: lighting must be one of {LIGHTING}, got {self.lighting!r}")
            self.cos_disc = math.cos(math.radians(r))
            self.inv_disc_omega = 1.0 / (2.0 * math.pi * (1.0 - self.cos_disc))

        def aov_names(self):
            return list(AOV_NAMES) if self.want_aovs else []

        def to_string(self):
            return f"BslamPath[max_depth={self.max_depth}, aovs={self.want_aovs}, lighting={self.lighting}]"

        def sample(self, scene, sampler, ray_, medium=None, active=True):
            ems = list(scene.emitters())
            delta = [e for e in ems if mi.has_flag(e.flags(), mi.EmitterFlags.Delta)]
            suns = [e for e in delta if mi.has_flag(e.flags(), mi.EmitterFlags.DeltaDirection)]
            p_l = self.inv_disc_omega  # solid-angle density of a uniformly sampled sun disc
            smooth_idx = [i for i, e in enumerate(ems) if not mi.has_flag(e.flags(), mi.EmitterFlags.Delta)]
            n_s = len(smooth_idx)
            has_area = any(not ems[i].is_environment() for i in smooth_idx)
            env = scene.environment()
            if n_s > 1:
                all_ptrs = scene.emitters_dr()
                smooth_map = mi.UInt32(smooth_idx)
            ctx = mi.BSDFContext()
            baked = self.lighting == "baked" and self.max_depth >= 2
            if baked:
                from bslam.render.bake import ATTRIBUTE
                # trace-time: does any surface need the full path at the camera vertex?
                any_glossy = has_glossy(mi, scene)

            ray = mi.Ray3f(ray_)
            active = mi.Bool(active)
            L = mi.Spectrum(0.0)
            beta = mi.Spectrum(1.0)
            prev_si = dr.zeros(mi.SurfaceInteraction3f)
            prev_pdf = mi.Float(1.0)
            prev_delta = mi.Bool(True)   # camera vertex: emission is taken with weight 1
            aov = None
            valid = mi.Bool(False)
            for depth in range(self.max_depth):
                last = depth == self.max_depth - 1
                first = depth == 0
                if last and not has_area and not first:
                    # the last segment only collects sky radiance and the sun disc: an occlusion test is enough
                    if env is not None or suns:
                        esc = active & ~scene.ray_test(ray, active)
                        L += self._disc(mi, dr, suns, ray, esc, beta, prev_pdf, prev_delta, p_l)
                    if env is not None:
                        si_e = dr.zeros(mi.SurfaceInteraction3f)
                        si_e.wi = -ray.d
                        si_e.t = dr.inf
                        ds = dr.zeros(mi.DirectionSample3f)
                        ds.d = ray.d
                        Le = env.eval(si_e, esc)
                        p_e = env.pdf_direction(prev_si, ds, esc) / n_s
                        w = dr.select(prev_delta, 1.0, dr.square(prev_pdf) / (dr.square(prev_pdf) + dr.square(p_e)))
                        L += dr.select(esc, beta * Le * w, 0.0)
                    break
                si = scene.ray_intersect(ray, mi.RayFlags.All, coherent=first, active=active)
                hit = active & si.is_valid()
                if first and self.footprint_px > 0:
                    # texture footprint for mip-mapped textures (bslam_bitmap): mi.render scales the ray
                    # differentials to one sample's share of the pixel (1 / sqrt(spp)); each lookup here
                    # covers footprint_px whole pixels instead, so the pixel is the texture filtered by
                    # box * box (a 2-pixel triangle, as a sensor's optical low-pass gives) with less noise
                    rd = mi.RayDifferential3f(mi.Ray3f(ray_))  # (a RayDifferential3f copy drops the differentials)
                    rd.o_x, rd.o_y, rd.d_x, rd.d_y = ray_.o_x, ray_.o_y, ray_.d_x, ray_.d_y
                    rd.has_differentials = True
                    rd.scale_differential(dr.opaque(mi.Float, self.footprint_px * math.sqrt(sampler.sample_count())))
                    si.compute_uv_partials(rd)
                if first:
                    valid = hit | (env is not None and not self.hide)
                # ---- emission reached by this segment (area light hit, or the sky)
                if n_s > 0 and not (first and self.hide):
                    em = si.emitter(scene, active)  # the sky where the ray escaped; null (-> 0) on plain surfaces
                    Le = em.eval(si, active)
                    if first:
                        w = mi.Float(1.0)
                    else:
                        ds = mi.DirectionSample3f(scene, si, prev_si)
                        p_e = em.pdf_direction(prev_si, ds, active) / n_s
                        w = dr.select(prev_delta, 1.0, dr.square(prev_pdf) / (dr.square(prev_pdf) + dr.square(p_e)))
                    L += dr.select(active, beta * Le * w, 0.0)
                if suns and not (first and self.hide):
                    # a directional sun is a delta light (lit by the shadow rays below); rays see it as a disc of
                    # apparent radius r and radiance E / Omega, Omega = 2 pi (1 - cos r): camera rays with
                    # weight 1, BSDF-sampled rays with the MIS weight against the shadow ray (module docstring)
                    L += self._disc(mi, dr, suns, ray, active & ~si.is_valid(), beta, prev_pdf, prev_delta, p_l)
                bsdf = si.bsdf(ray)
                if first and self.want_aovs:
                    alb = dr.select(hit, bsdf.eval_diffuse_reflectance(si, hit), 0.0)
                    nrm = dr.select(hit, si.sh_frame.n, 0.0)
                    dep = dr.select(hit, si.t, 0.0)
                    aov = [alb, nrm, dep, mi.Spectrum(0.0)]
                if last:
                    break
                active = hit
                if first and baked:
                    # baked smooth lighting on diffuse surfaces: L += A (E_s / pi), E_s / pi interpolated from the
                    # refined mesh's vertices; the delta lights below stay per frame; glossy lanes go on as paths
                    diffuse = hit & _smooth_flags(mi, bsdf.flags())
                    alb = bsdf.eval_diffuse_reflectance(si, diffuse)
                    irr = mi.Color3f(si.shape.eval_attribute_3(ATTRIBUTE, si, diffuse))
                    c = dr.select(diffuse, mi.Spectrum(alb * irr), 0.0)
                    L += c
                    if self.want_aovs:
                        aov[3] += c  # no sampling noise: kept out of the denoiser's filter as the delta part is
                # ---- every delta light: one deterministic shadow ray each
                for e in delta:
                    ds, ew = e.sample_direction(si, sampler.next_2d(active), active)
                    ok = active & (ds.pdf != 0) & ~scene.ray_test(si.spawn_ray_to(ds.p), active)
                    if any(e is s for s in suns):  # the sun: MIS against BSDF-sampled rays hitting its disc
                        f, p_b = bsdf.eval_pdf(ctx, si, si.to_local(ds.d), ok)
                        f = f * (p_l * p_l / (p_l * p_l + dr.square(p_b)))
                    else:
                        f = bsdf.eval(ctx, si, si.to_local(ds.d), ok)
                    c = dr.select(ok, beta * f * ew, 0.0)
                    L += c
                    if first and self.want_aovs:
                        aov[3] += c
                if first and baked:
                    if not any_glossy:
                        break  # every surface is baked: the frame is one camera ray plus the delta lights
                    active &= ~diffuse
                # ---- one MIS sample of the smooth lights (sky, area lights)
                if n_s > 0:
                    u_sel = sampler.next_1d(active)
                    if n_s == 1:
                        emj = ems[smooth_idx[0]]
                        ds, ew = emj.sample_direction(si, sampler.next_2d(active), active)
                    else:
                        j = dr.minimum(mi.UInt32(u_sel * n_s), n_s - 1)
                        emj = dr.gather(mi.EmitterPtr, all_ptrs, dr.gather(mi.UInt32, smooth_map, j, active), active)
                        ds, ew = emj.sample_direction(si, sampler.next_2d(active), active)
                    ok = active & (ds.pdf > 0) & ~scene.ray_test(si.spawn_ray_to(ds.p), active)
                    f, p_b = bsdf.eval_pdf(ctx, si, si.to_local(ds.d), ok)
                    p_e = ds.pdf / n_s
                    w = dr.square(p_e) / (dr.square(p_e) + dr.square(p_b))
                    L += dr.select(ok, beta * f * ew * (w * n_s), 0.0)
                # ---- continue along a BSDF sample
                bs, bw = bsdf.sample(ctx, si, sampler.next_1d(active), sampler.next_2d(active), active)
                beta *= bw
                prev_si = si
                prev_pdf = bs.pdf
                prev_delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
                ray = si.spawn_ray(si.to_world(bs.wo))
                active &= (bs.pdf > 0) & dr.any(bw != 0.0)
            out = []
            if self.want_aovs:  # aov was filled at the camera vertex (depth 0 always intersects)
                alb, nrm, dep, dl = aov
                out = [alb[0], alb[1], alb[2], nrm[0], nrm[1], nrm[2], dep, dl[0], dl[1], dl[2]]
            return L, valid, out

        def _disc(self, mi, dr, suns, ray, esc, beta, p_b, after_delta, p_l):
            """Radiance of the sun discs seen along the escaping rays ``esc``: ``E / Omega`` times ``beta`` and the MIS
            weight ``p_b^2 / (p_l^2 + p_b^2)`` (1 for camera rays and after a delta lobe, ``after_delta``)."""
            w = dr.select(after_delta, 1.0, dr.square(p_b) / (p_l * p_l + dr.square(p_b)))
            out = mi.Spectrum(0.0)
            for e in suns:
                ref = dr.zeros(mi.Interaction3f)
                ref.p = ray.o
                ds, ew = e.sample_direction(ref, mi.Point2f(0.5), esc)
                inside = esc & (dr.dot(ray.d, ds.d) >= self.cos_disc)
                out += dr.select(inside, beta * ew * (self.inv_disc_omega * w), 0.0)
            return out

    return BslamPath


def has_glossy(mi, scene) -> bool:
    """Whether any shape of ``scene`` has a BSDF with a glossy or delta lobe (not covered by baked lighting)."""
    return any(not _smooth_flags(mi, sh.bsdf().flags()) for sh in scene.shapes() if sh.bsdf() is not None)


def _smooth_flags(mi, flags):
    """Whether BSDF ``flags`` have no glossy or delta lobe (a diffuse surface that baked lighting covers)."""
    rough = mi.has_flag(flags, mi.BSDFFlags.Glossy) | mi.has_flag(flags, mi.BSDFFlags.Delta)
    return not rough if isinstance(rough, bool) else ~rough
