"""Baked smooth lighting (bslam.render.bake, Renderer(lighting='baked')): mesh refinement, the bake of an
analytic scene, baked frames against path-traced ones, the cache, time-sampled rendering, config errors."""

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.errors import ConfigError
from bslam.render.camera import Camera

SKY = [0.3, 0.4, 0.6]
ALBEDO = [0.6, 0.5, 0.4]
SUN_D = np.array([0.3, -0.4, -0.866]) / np.linalg.norm([0.3, -0.4, -0.866])


# ------------------------------------------------------------------ refinement (numpy only)
def _grid_quad(n=1, size=10.0):
    V = np.array([[0, 0, 0], [size, 0, 0], [size, size * 0.3, 0], [0, size * 0.3, 0]], dtype=float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    N = np.tile([0.0, 0.0, 1.0], (4, 1))
    UV = V[:, :2] / size
    return V, N, UV, F


def test_subdivide_bounds_edges_keeps_area_and_has_no_cracks():
    from bslam.render.bake import _edges, subdivide

    V, N, UV, F = _grid_quad()
    V2, N2, UV2, F2 = subdivide(V, N, UV, F, 0.7)
    _, length = _edges(V2, F2)
    assert length.max() <= 0.7
    area = 0.5 * np.linalg.norm(np.cross(V2[F2[:, 1]] - V2[F2[:, 0]], V2[F2[:, 2]] - V2[F2[:, 0]]), axis=1)
    assert area.sum() == pytest.approx(10.0 * 3.0, rel=1e-12)
    # winding kept: every face normal still +z
    n = np.cross(V2[F2[:, 1]] - V2[F2[:, 0]], V2[F2[:, 2]] - V2[F2[:, 0]])
    assert np.all(n[:, 2] > 0)
    # crack-free: every interior edge is shared by exactly two faces, boundary edges by one and lie on the
    # original boundary (no T-junctions: a vertex in the middle of another face's edge would leave an edge once)
    e = np.sort(np.concatenate([F2[:, [0, 1]], F2[:, [1, 2]], F2[:, [2, 0]]]), axis=1)
    uniq, cnt = np.unique(e, axis=0, return_counts=True)
    assert set(cnt) <= {1, 2}
    b = uniq[cnt == 1]
    on_boundary = lambda p: (np.isclose(p[:, 0], 0) | np.isclose(p[:, 0], 10) | np.isclose(p[:, 1], 0)  # noqa: E731
                             | np.isclose(p[:, 1], 3))
    assert on_boundary(V2[b[:, 0]]).all() and on_boundary(V2[b[:, 1]]).all()
    # attributes interpolated: UVs stay the metric position / size, normals unit +z
    assert np.allclose(UV2, V2[:, :2] / 10.0)
    assert np.allclose(N2, [0, 0, 1])


def test_bake_settings_reject_bad_values():
    from bslam.render.bake import BakeSettings

    with pytest.raises(ConfigError, match="spacing_m"):
        BakeSettings(spacing_m=0.0)
    with pytest.raises(ConfigError, match="min_spacing_m"):
        BakeSettings(spacing_m=1.0, min_spacing_m=2.0)
    with pytest.raises(ConfigError, match="spp"):
        BakeSettings(spp=0)


# ------------------------------------------------------------------ scenes of Python-built meshes
def _mesh(mi, name, V, F, bsdf, N=None, UV=None):
    props = mi.Properties()
    props["bsdf"] = bsdf
    m = mi.Mesh(name, len(V), len(F), props, N is not None, UV is not None)
    p = mi.traverse(m)
    p["vertex_positions"] = mi.Float(np.asarray(V, dtype=np.float32).ravel())
    p["faces"] = mi.UInt32(np.asarray(F, dtype=np.uint32).ravel())
    if N is not None:
        p["vertex_normals"] = mi.Float(np.asarray(N, dtype=np.float32).ravel())
    if UV is not None:
        p["vertex_texcoords"] = mi.Float(np.asarray(UV, dtype=np.float32).ravel())
    p.update()
    return m


def _diffuse(mi, rgb):
    return mi.load_dict({"type": "twosided", "bsdf": {"type": "diffuse",
                                                      "reflectance": {"type": "rgb", "value": list(rgb)}}})


def _plane_scene(mi, sun=False, box=False):
    V = np.array([[-6, -6, 0], [6, -6, 0], [6, 6, 0], [-6, 6, 0]], dtype=float)
    d = {"type": "scene", "sky": {"type": "constant", "radiance": {"type": "rgb", "value": SKY}},
         "floor": _mesh(mi, "floor", V, [[0, 1, 2], [0, 2, 3]], _diffuse(mi, ALBEDO), N=np.tile([0, 0, 1.0], (4, 1)),
                        UV=V[:, :2] / 12 + 0.5)}
    if box:
        d["box"] = {"type": "cube", "to_world": mi.ScalarTransform4f().translate([0.5, 0.5, 0.6]).scale(0.6),
                    "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.3, 0.7, 0.5]}}}
    if sun:
        d["sun"] = {"type": "directional", "direction": SUN_D.tolist(), "irradiance": {"type": "rgb", "value": 3.0}}
    return mi.load_dict(d)


def test_plane_under_constant_sky_irradiance_is_pi_L(mi, tmp_path):
    """Nothing but the sky above an infinite-looking plane: E = pi L_sky, so E / pi = L_sky, at any depth."""
    from bslam.render.bake import ATTRIBUTE, BakeSettings, baked_scene

    for depth in (2, 3):
        sc, info = baked_scene(_plane_scene(mi), depth, BakeSettings(spacing_m=4.0, spp=64, max_rounds=0),
                               cache=tmp_path)
        assert not info["cache_hit"]
        m = sc.shapes()[0]
        E = np.array(mi.traverse(m)[ATTRIBUTE]).reshape(-1, 3)
        assert len(E) == info["n_vertices"] > 4  # refined: 12 m edges at 4 m spacing
        assert np.allclose(E, SKY, rtol=0.02), E


def test_baked_frame_matches_path_traced_and_sun_stays_exact(mi, tmp_path, monkeypatch):
    """Plane + box under sun and sky, depth 3: baked and path-traced image means agree to 3 %, blocks to a few %;
    the sun-lit floor's sun part is the exact delta-light term in both."""
    monkeypatch.setenv("BSLAM_BAKE_CACHE", str(tmp_path))
    from bslam.render import Renderer
    from bslam.render.bake import BakeSettings

    scene = _plane_scene(mi, sun=True, box=True)
    cam = Camera.from_fov(48, 36, 60.0)
    T = geo.look_at_cv([0.0, -5.0, 3.0], [0.3, 0.3, 0.3])
    ref = Renderer(scene, cam, spp=256, max_depth=3).render(T, seed=3)
    rb = Renderer(scene, cam, spp=16, max_depth=3, lighting="baked",
                  bake=BakeSettings(spacing_m=0.5, min_spacing_m=0.1, spp=256))
    img = rb.render(T, seed=1)
    assert abs(img.mean() - ref.mean()) / ref.mean() < 0.03

    def blocks(x):
        return x.reshape(6, 6, 8, 6, 3).mean(axis=(1, 3))
    assert np.abs(blocks(img) - blocks(ref)).max() < 0.06 * blocks(ref).max()
    # baked frames have no lighting noise: two seeds differ only at edges (floor interior window)
    img2 = rb.render(T, seed=2)
    win = (slice(30, 36), slice(2, 14))
    assert np.std(img[win] - img2[win]) < 1e-3 * img[win].mean()
    assert rb.settings()["lighting"] == "baked" and rb.settings()["bake"]["key"] == rb.bake_info["key"]
    assert "lighting" not in Renderer(scene, cam, spp=4).settings()  # path settings (and hashes) unchanged


def test_cache_hit_and_key_changes_with_lighting_and_depth(mi, tmp_path):
    from bslam.render.bake import BakeSettings, baked_scene

    s = BakeSettings(spacing_m=4.0, spp=8, max_rounds=0)
    _, a = baked_scene(_plane_scene(mi, sun=True), 3, s, cache=tmp_path)
    _, b = baked_scene(_plane_scene(mi, sun=True), 3, s, cache=tmp_path)
    assert not a["cache_hit"] and b["cache_hit"] and a["key"] == b["key"] and b["bake_s"] == 0
    # a cached bake lands on the right shapes (Mitsuba may list a scene's shapes in another order per load)
    orig = _plane_scene(mi, sun=True, box=True)
    baked_scene(orig, 3, s, cache=tmp_path)
    again = _plane_scene(mi, sun=True, box=True)
    sc, info = baked_scene(again, 3, s, cache=tmp_path)
    assert info["cache_hit"]
    by_id = {str(x.id()): x for x in again.shapes()}
    for x in sc.shapes():
        o = by_id[str(x.id())]
        assert str(x.bsdf()) == str(o.bsdf())
        assert np.allclose([list(x.bbox().min), list(x.bbox().max)], [list(o.bbox().min), list(o.bbox().max)])
    _, c = baked_scene(_plane_scene(mi, sun=True), 2, s, cache=tmp_path)
    _, d = baked_scene(_plane_scene(mi, sun=False), 3, s, cache=tmp_path)
    assert len({a["key"], c["key"], d["key"]}) == 3


def test_time_sampled_frames_work_with_baked_lighting(mi, tmp_path, monkeypatch):
    """Rolling shutter + motion blur (the per-ray pose-table kernel) on a baked scene: a camera that stands
    still gives the plain baked frame (to the anti-aliasing noise)."""
    monkeypatch.setenv("BSLAM_BAKE_CACHE", str(tmp_path))
    from bslam.render import Renderer
    from bslam.render.bake import BakeSettings

    scene = _plane_scene(mi, sun=True, box=True)
    cam = Camera.from_fov(48, 36, 60.0)
    T = geo.look_at_cv([0.0, -5.0, 3.0], [0.3, 0.3, 0.3])
    r = Renderer(scene, cam, spp=16, max_depth=3, lighting="baked", bake=BakeSettings(spacing_m=1.0, spp=32))
    plain = r.render(T, seed=1)
    knots = np.broadcast_to(T, (36, 3, 4, 4))
    timed = r.render_knots(knots, seed=1, motion_blur=True, time_samples=4)
    assert abs(timed.mean() - plain.mean()) / plain.mean() < 0.01
    assert np.abs(timed - plain).mean() < 0.02 * plain.mean()


def test_bad_lighting_value_raises_config_error(mi):
    from bslam.render import Renderer

    with pytest.raises(ConfigError, match="lighting"):
        Renderer(_plane_scene(mi), Camera.from_fov(16, 12, 60.0), spp=4, lighting="bakd")
    with pytest.raises(ConfigError, match="lighting='baked'"):
        Renderer(_plane_scene(mi), Camera.from_fov(16, 12, 60.0), spp=4, lighting="baked",
                 integrator={"type": "path"})


@pytest.mark.parametrize("text,where", [
    ("[render]\nlighting = 'bakd'", "render.lighting: must be one of ['path', 'baked']"),
    ("[render]\nlighting = 'baked'\nbake = {spacing = 1.0}", "render.bake: unknown key(s) ['spacing']"),
    ("[render]\nlighting = 'baked'\nbake = {spp = 0}", "render.bake: BakeSettings.spp"),
])
def test_experiment_config_names_the_key(tmp_path, text, where):
    from bslam.experiment.config import load_experiment

    p = tmp_path / "e.toml"
    p.write_text(text + "\n")
    with pytest.raises(ConfigError) as ei:
        load_experiment(p)
    assert str(p) in str(ei.value) and where in str(ei.value), str(ei.value)


@pytest.mark.slow
def test_shipped_world_baked_mean_matches_path(mi, tmp_path, monkeypatch):
    """A small city_straight frame at depth 3: the baked frame's mean within 3 % of a path-traced one."""
    monkeypatch.setenv("BSLAM_BAKE_CACHE", str(tmp_path))
    from bslam.render import Renderer, camera_for_scene
    from bslam.render.bake import BakeSettings
    from bslam.scenes import list_scenes, load_scene

    if not {d["name"]: d["built"] for d in list_scenes()}.get("city_straight"):
        pytest.skip("city_straight not built")
    h = load_scene("city_straight")
    cam = camera_for_scene(h, 80, 60)
    tr = h.default_trajectory(25.0)
    T = tr.T_world_cam[len(tr) // 2]
    ref = Renderer(h, cam, spp=256, max_depth=3).render(T, seed=1)
    rb = Renderer(h, cam, spp=16, max_depth=3, lighting="baked",
                  bake=BakeSettings(spacing_m=8.0, min_spacing_m=2.0, max_rounds=1, spp=32))
    img = rb.render(T, seed=1)
    assert abs(img.mean() - ref.mean()) / ref.mean() < 0.03, (img.mean(), ref.mean())


def test_denoise_on_baked_scenes_is_the_lowpass_alone(mi, tmp_path, monkeypatch):
    """No lighting noise in baked frames: denoise=True keeps only the 0.5 px low-pass (no AOV channels), with
    or without a glossy surface in the scene."""
    monkeypatch.setenv("BSLAM_BAKE_CACHE", str(tmp_path))
    from bslam.render import Renderer
    from bslam.render.bake import BakeSettings
    from bslam.render.denoise import optical_lowpass

    cam = Camera.from_fov(48, 36, 60.0)
    T = geo.look_at_cv([0.0, -5.0, 3.0], [0.3, 0.3, 0.3])
    s = BakeSettings(spacing_m=2.0, spp=16, max_rounds=0)
    for scene in (_plane_scene(mi, sun=True, box=True), _glossy_scene(mi, 0.1)):
        r = Renderer(scene, cam, spp=4, max_depth=3, lighting="baked", bake=s, denoise=True)
        assert r.lowpass_only and r.denoise.n_levels == 0 and not r.own_aovs
        raw = Renderer(scene, cam, spp=4, max_depth=3, lighting="baked", bake=s).render(T, seed=5)
        assert np.allclose(r.render(T, seed=5), optical_lowpass(raw, 0.5), atol=1e-6)


def _glossy_scene(mi, alpha, sun=True, box=True, sky=SKY, bsdf=None):
    """A rough-plastic floor (diffuse substrate + GGX coating of roughness ``alpha``; or the plugin dict ``bsdf``)
    under a constant sky, with the sun and a diffuse box beside the camera's view of the floor."""
    V = np.array([[-6, -6, 0], [6, -6, 0], [6, 6, 0], [-6, 6, 0]], dtype=float)
    d = {"type": "scene", "sky": {"type": "constant", "radiance": {"type": "rgb", "value": list(sky)}},
         "floor": _mesh(mi, "floor", V, [[0, 1, 2], [0, 2, 3]],
                        mi.load_dict(bsdf or {"type": "roughplastic", "alpha": float(alpha),
                                              "diffuse_reflectance": {"type": "rgb", "value": ALBEDO}}),
                        N=np.tile([0, 0, 1.0], (4, 1)))}
    if sun:
        d["sun"] = {"type": "directional", "direction": SUN_D.tolist(), "irradiance": {"type": "rgb", "value": 3.0}}
    if box:
        d["box"] = {"type": "cube", "to_world": mi.ScalarTransform4f().translate([0.5, 0.5, 0.6]).scale(0.6),
                    "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.3, 0.7, 0.5]}}}
    return mi.load_dict(d)


def test_glossy_surface_bakes_its_irradiance_not_its_reflection(mi, tmp_path):
    """A rough-plastic floor under nothing but the sky: its bake is the irradiance E / pi = L_sky, as a diffuse
    floor's is (the bake's white Lambertian stand-in), not its view-dependent coating reflection."""
    from bslam.render.bake import ATTRIBUTE, BakeSettings, baked_scene

    for alpha in (0.03, 0.3):
        sc, _ = baked_scene(_glossy_scene(mi, alpha, sun=False, box=False), 3,
                            BakeSettings(spacing_m=4.0, spp=64, max_rounds=0), cache=tmp_path)
        E = np.array(mi.traverse(sc.shapes()[0])[ATTRIBUTE]).reshape(-1, 3)
        assert np.allclose(E, SKY, rtol=0.02), (alpha, E)


PRINCIPLED = {"type": "principled", "base_color": {"type": "rgb", "value": ALBEDO}, "roughness": 0.3,
              "specular": 0.6}


@pytest.mark.parametrize("alpha,depth,bsdf", [(0.2, 3, None), (0.03, 3, None), (0.2, 2, None), (0, 3, PRINCIPLED)])
def test_baked_glossy_floor_matches_path_traced(mi, tmp_path, monkeypatch, alpha, depth, bsdf):
    """The rough-plastic floor beside a box under sun and sky: the baked frame (bake through the diffuse lobes,
    one sampled reflection segment) against the path-traced one at many spp: image and floor means to 3 %,
    8x8-pixel blocks (the box's reflection included) to 6 % of the brightest; at depth 2 the reflection shows only
    the sky, as the path's does; a near-specular floor (alpha 0.03) takes no light sample of the sky. At 4 spp the
    baked floor is less noisy than the path-traced one. A principled
    floor (its eval ignores lobe masks: all its lobes take the light sample and the segment) as well."""
    monkeypatch.setenv("BSLAM_BAKE_CACHE", str(tmp_path))
    from bslam.render import Renderer
    from bslam.render.bake import BakeSettings
    from bslam.render.lobes import has_unselectable_lobes, lobes_all_narrow

    scene = _glossy_scene(mi, alpha, bsdf=bsdf)
    assert has_unselectable_lobes(mi, scene) == (bsdf is not None)
    # alpha 0.03: no light sample of the sky at the floor, the reflection segment alone (weight 1)
    assert lobes_all_narrow(mi, scene) == (alpha == 0.03)
    cam = Camera.from_fov(48, 36, 60.0)
    T = geo.look_at_cv([0.0, -5.0, 3.0], [0.3, 0.3, 0.3])
    bake = BakeSettings(spacing_m=0.5, min_spacing_m=0.1, spp=256)
    ref = Renderer(scene, cam, spp=1024, max_depth=depth).render(T, seed=3)
    img = Renderer(scene, cam, spp=256, max_depth=depth, lighting="baked", bake=bake).render(T, seed=4)
    assert abs(img.mean() - ref.mean()) / ref.mean() < 0.03, (img.mean(), ref.mean())
    floor = (slice(28, 36), slice(0, 48))  # the floor in front of the box
    assert abs(img[floor].mean() - ref[floor].mean()) / ref[floor].mean() < 0.03

    def blocks(x):
        return x.reshape(6, 6, 8, 6, 3).mean(axis=(1, 3))
    assert np.abs(blocks(img) - blocks(ref)).max() < 0.06 * blocks(ref).max()
    # noise at 4 spp: two seeds, baked against path, on the floor
    win = (slice(30, 36), slice(2, 14))

    def noise(**kw):
        r = Renderer(scene, cam, spp=4, max_depth=depth, **kw)
        return float(np.std(r.render(T, seed=1)[win] - r.render(T, seed=2)[win]))
    assert noise(lighting="baked", bake=bake) < noise()




def test_baked_shadow_rays_test_the_unrefined_scene_and_give_the_same_frame(mi, tmp_path, monkeypatch):
    """Baked lighting traces shadow rays in the scene as loaded (the bake splits triangles without moving them):
    the frame equals one whose shadow rays test the refined scene (same seed, to float rounding); an empty visibility scene
    (no shadows at all) changes it, so the setting is what the kernel reads."""
    monkeypatch.setenv("BSLAM_BAKE_CACHE", str(tmp_path))
    from bslam.render import Renderer
    from bslam.render.bake import BakeSettings

    scene = _glossy_scene(mi, 0.2)
    cam = Camera.from_fov(48, 36, 60.0)
    T = geo.look_at_cv([0.0, -5.0, 3.0], [0.3, 0.3, 0.3])
    r = Renderer(scene, cam, spp=4, max_depth=3, lighting="baked",
                 bake=BakeSettings(spacing_m=0.5, min_spacing_m=0.1, spp=16))
    vis = r.integrator.tracer.visibility
    assert vis is scene

    def faces(sc):
        return sum(int(s.face_count()) for s in sc.shapes() if isinstance(s, mi.Mesh))
    assert faces(vis) < faces(r.scene)
    img = r.render(T, seed=5)
    r.integrator.use_visibility_scene(None)  # the refined scene itself
    assert np.allclose(r.render(T, seed=5), img, rtol=1e-5, atol=1e-6)
    r.integrator.use_visibility_scene(mi.load_dict({"type": "scene"}))
    assert np.abs(r.render(T, seed=5) - img).max() > 0.05


def test_reflected_surface_takes_the_delta_lights_through_its_lambertian_diffuse_part(mi):
    """At a reflected surface baked lighting evaluates the diffuse lobes once, at the normal, and takes each delta
    light as ``f_d(n) cos``: for a Lambertian lobe (``diffuse``; ``bslam_principled``'s base) that equals the
    delta-light sum of the diffuse lobes evaluated at the light (both sides of a two-sided surface, shadowed
    lanes included); the glossy part of such a surface is left out (``roughplastic``: the diffuse part alone)."""
    import drjit as dr

    from bslam.render import integrator as integ
    from bslam.render.lobes import contexts, normal_dir
    from bslam.scenes.principled import PLUGIN, register

    register()
    integ.register()
    tracer = mi.load_dict({"type": integ.PLUGIN, "max_depth": 3, "lighting": "baked"}).tracer
    _, ctx_d, _ = contexts(mi)
    for bsdf in ({"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.2, 0.5, 0.7]}},
                 {"type": PLUGIN, "base_color": {"type": "rgb", "value": [0.6, 0.3, 0.2]}, "roughness": 0.4},
                 {"type": "roughplastic", "alpha": 0.2}):
        floor = _mesh(mi, "floor2", [[-6, -6, 0], [6, -6, 0], [6, 6, 0], [-6, 6, 0]], [[0, 1, 2], [0, 2, 3]],
                      mi.load_dict({"type": "twosided", "bsdf": bsdf}))
        scene = mi.load_dict({"type": "scene", "floor": floor, "box": {"type": "cube", "to_world":
                              mi.ScalarTransform4f().translate([0.5, 0.5, 0.6]).scale(0.6)},
                              "sun": {"type": "directional", "direction": SUN_D.tolist(),
                                      "irradiance": {"type": "rgb", "value": 3.0}}})
        rng = np.random.default_rng(0)
        n = 400
        xy = rng.uniform(-3, 3, size=(n, 2))
        side = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)  # rays from above and from below the floor
        o = np.c_[xy, 2.0 * side].astype(np.float32)
        d = np.tile([0.1, 0.05, 0.0], (n, 1)) + np.c_[np.zeros((n, 2)), -side]
        ray = mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*(d / np.linalg.norm(d, axis=1)[:, None]).astype(np.float32).T))
        si = scene.ray_intersect(ray)
        hit = si.is_valid()
        b = si.bsdf(ray)
        lt = integ._Lights(mi, scene)

        f_n = b.eval(ctx_d, si, normal_dir(mi, dr, si), hit)
        samplers = [mi.load_dict({"type": "independent"}) for _ in range(2)]
        for sm in samplers:
            sm.seed(0, n)
        new = np.array(tracer._delta_lights_diffuse(mi, dr, scene, lt, si, f_n, samplers[0], hit))
        old = np.array(tracer._delta_lights(mi, dr, scene, lt, si, b, samplers[1], hit, ctx_d, mi.Spectrum(1.0),
                                            disc_mis=False))
        lit = (old.sum(axis=0) > 0).sum()
        assert 0.2 * n < lit < 0.95 * n, lit  # some lanes lit from each side, some in the box's shadow
        if bsdf["type"] == "roughplastic":  # not Lambertian (its substrate's Fresnel factors): close, not equal
            assert np.allclose(new, old, rtol=0.25, atol=1e-3)
        else:
            assert np.allclose(new, old, rtol=1e-4, atol=1e-6)
