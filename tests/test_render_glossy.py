"""bslam_path on glossy and specular surfaces (issue 14): the sun and the sky reflected correctly.

Known truth: Mitsuba's own ``path`` integrator at high spp for a glossy lobe under a directional sun (it samples
the delta sun, which is exact there); for a mirror, the disc's radiance ``E / Omega`` times the conductor's
Fresnel reflectance, where the reflected camera ray points into the disc.
"""

import json
import math
import re

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.render.camera import Camera

SUN_TRAVEL = np.array([0.0, -1.0, -0.35])  # contre-jour: the light comes from ahead, down onto the plane
SUN_TRAVEL = SUN_TRAVEL / np.linalg.norm(SUN_TRAVEL)
E_SUN = 4.0




def _scene(mi, bsdf, sky=0.2):
    return mi.load_dict({
        "type": "scene",
        "plane": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale([40.0, 40.0, 1.0]), "bsdf": bsdf},
        "box": {"type": "cube", "to_world": mi.ScalarTransform4f().translate([1.0, 6.0, 0.5]).scale(0.5),
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.6, 0.3, 0.2]}}},
        "sun": {"type": "directional", "direction": SUN_TRAVEL.tolist(), "irradiance": {"type": "rgb", "value": E_SUN}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": sky}},
    })


def _sensor(mi, W=48, H=32, fov=50.0, look=(0.0, 10.0, 0.0)):
    # camera looking along the sun's travel direction mirrored in the plane: the specular reflection of the
    # sun lies near the image centre
    cam = Camera.from_fov(W, H, fov)
    T = geo.look_at_cv([0.0, -1.0, 1.5], list(look), up=[0.0, 0.0, 1.0])
    return cam, T, mi.load_dict({
        "type": "perspective", "to_world": mi.ScalarTransform4f(geo.mitsuba_from_cv(T)), **cam.mitsuba_params(),
        "sampler": {"type": "independent", "sample_count": 16},
        "film": {"type": "hdrfilm", "width": W, "height": H, "rfilter": {"type": "box"}}})


def _render(mi, scene, sensor, integ, spp, seed=0):
    return np.array(mi.render(scene, sensor=sensor, integrator=mi.load_dict(integ), spp=spp, seed=seed))


@pytest.mark.parametrize("bsdf, spp", [
    ({"type": "principled", "base_color": {"type": "rgb", "value": [0.3, 0.3, 0.35]}, "roughness": 0.3}, 1024),
    pytest.param({"type": "roughplastic", "alpha": 0.2, "diffuse_reflectance": {"type": "rgb", "value": 0.1}}, 4096,
                 marks=pytest.mark.slow),
    pytest.param({"type": "roughconductor", "alpha": 0.15}, 4096, marks=pytest.mark.slow),
    pytest.param({"type": "principled", "base_color": {"type": "rgb", "value": 0.05}, "roughness": 0.15,
                  "specular": 0.5}, 4096, marks=pytest.mark.slow),
], ids=["principled", "roughplastic", "roughconductor", "wet-asphalt"])
def test_glossy_plane_under_sun_matches_mitsuba_path(mi, bsdf, spp):
    """The sun's glossy highlight (ahead of the camera) and the sky's reflection: Mitsuba's path at high spp."""
    from bslam.render.integrator import integrator_dict

    scene = _scene(mi, bsdf)
    _, _, sensor = _sensor(mi, look=(0.0, 10.0, -1.5))
    ref = _render(mi, scene, sensor, {"type": "path", "max_depth": 3, "hide_emitters": True}, spp)
    ours = _render(mi, scene, sensor, integrator_dict(3, hide_emitters=True), spp // 4, seed=1)
    rel = abs(ours.mean() - ref.mean()) / ref.mean()
    assert rel < 0.02, rel
    # block means agree too (the highlight is in the right place)
    def blocks(x):
        return x.reshape(4, 8, 6, 8, 3).mean(axis=(1, 3))
    assert np.abs(blocks(ours) - blocks(ref)).max() < 0.05 * blocks(ref).max()


def test_mirror_reflects_the_sun_disc_and_the_sky(mi):
    from bslam.render.integrator import SUN_RADIUS_DEG, integrator_dict

    scene = _scene(mi, {"type": "conductor", "material": "none"})  # a perfect mirror: reflectance 1
    cam, T, sensor = _sensor(mi, W=64, H=48, fov=30.0, look=(0.0, 10.0, -2.5))
    ours = _render(mi, scene, sensor, integrator_dict(3), 64)
    ref = _render(mi, scene, sensor, {"type": "path", "max_depth": 3}, 64)
    # where the camera ray, mirrored in the plane (z = 0), points into the disc, the pixel is the disc
    uv = np.stack(np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5), axis=-1)
    d_cam = cam.unproject(uv)
    d = d_cam @ T[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    refl = d * np.array([1.0, 1.0, -1.0])
    ang = np.degrees(np.arccos(np.clip(refl @ -SUN_TRAVEL, -1.0, 1.0)))
    px_deg = 30.0 / cam.width  # a pixel's size [deg]: whole pixels inside / outside the disc
    in_disc = (ang < SUN_RADIUS_DEG - 0.75 * px_deg) & (d[..., 2] < 0)
    off_disc = (ang > SUN_RADIUS_DEG + 0.75 * px_deg) | (d[..., 2] >= 0)
    cos_disc = math.cos(math.radians(SUN_RADIUS_DEG))
    assert in_disc.sum() >= 4  # the reflection of the sun covers a few pixels
    omega = 2 * math.pi * (1 - cos_disc)
    np.testing.assert_allclose(ours[in_disc].mean(axis=0), E_SUN / omega, rtol=0.02)
    assert ref[in_disc].max() < 1.0  # Mitsuba's path shows no sun there (a delta light seen by a mirror)
    # everywhere else the mirror shows the sky (and the box) exactly as Mitsuba's path does
    np.testing.assert_allclose(ours[off_disc].mean(axis=0), ref[off_disc].mean(axis=0), rtol=0.01)


def test_near_specular_highlight_converges_to_the_disc(mi):
    """A lobe narrower than the disc reflects the disc's image (radiance at most ~E / Omega), not the pinpoint of a
    delta sun, and the MIS switch-over neither loses nor doubles energy: the image sum is the mirror's."""
    from bslam.render.integrator import SUN_RADIUS_DEG, integrator_dict

    _, _, sensor = _sensor(mi, W=64, H=48, fov=30.0, look=(0.0, 10.0, -2.5))
    mirror = _render(mi, _scene(mi, {"type": "conductor", "material": "none"}, 0.0), sensor, integrator_dict(2), 64)
    near = _scene(mi, {"type": "roughconductor", "material": "none", "alpha": 0.003}, 0.0)
    rough = _render(mi, near, sensor, integrator_dict(2), 256, seed=3)
    assert rough.sum() == pytest.approx(mirror.sum(), rel=0.05)  # sky is black: sun highlight + the lit box
    disc_radiance = E_SUN / (2 * math.pi * (1 - math.cos(math.radians(SUN_RADIUS_DEG))))
    assert rough.max() < 1.2 * disc_radiance
    delta_sun = _render(mi, near, sensor, {"type": "path", "max_depth": 2}, 64, seed=3)
    assert delta_sun.max() > 3 * disc_radiance  # what a delta sun gives: a pinpoint highlight


def test_shipped_world_has_a_wet_road():
    """downtown_loop carries glossy puddles (a water-coated rough plastic over the asphalt texture) in the lane the
    default trajectory drives, so contre-jour glare off the road is part of what the worlds simulate."""
    import xml.etree.ElementTree as ET

    from bslam.scenes import SHIPPED_DIR
    from bslam.scenes.build import world_trajectory
    from bslam.scenes.worlds import GLOSSY

    root = ET.parse(SHIPPED_DIR / "downtown_loop" / "downtown_loop.xml").getroot()
    mats = {b.get("id"): b for b in root.iter("bsdf") if b.get("id")}
    inner = mats["mat_asphalt_wet"].find("bsdf")
    assert inner.get("type") == "roughplastic"
    assert {c.get("name"): c.get("value") for c in inner if c.tag == "float"}["int_ior"] == "1.333"
    assert inner.find("texture").find("string").get("value") == "../_textures/asphalt.png"
    ply = (SHIPPED_DIR / "downtown_loop" / "meshes" / "asphalt_wet.ply").read_bytes()
    head, body = ply.split(b"end_header\n", 1)
    n = int(re.search(rb"element vertex (\d+)", head).group(1))
    assert b"property float x" in head and b"binary_little_endian" in head
    verts = np.frombuffer(body[: n * 32], dtype="<f4").reshape(n, 8)[:, :3]
    assert set(GLOSSY) == {"asphalt_wet"} and verts[:, 2].min() > 0.004  # above the road and its paint
    meta = json.loads((SHIPPED_DIR / "downtown_loop" / "downtown_loop.json").read_text())
    xy = world_trajectory(meta["trajectory"]).T_world_cam[:, :2, 3]
    d = np.linalg.norm(xy[:, None, :] - verts[None, :, :2], axis=-1).min()
    assert d < 1.0  # the camera drives over them


@pytest.mark.slow
def test_shipped_wet_road_reflects_the_sun_contre_jour():
    from bslam.render import Renderer, camera_for_scene
    from bslam.scenes import load_scene
    from bslam.scenes.sun import sun_ahead

    tr = load_scene("downtown_loop").default_trajectory(25.0)
    k = 262  # ~7 m before the big puddle
    h = load_scene("downtown_loop", sun=sun_ahead(tr, k, elevation_deg=20.0))
    cam = camera_for_scene(h, 80, 60)
    img = Renderer(h, cam, spp=16).render(tr.T_world_cam[k], seed=1)
    lum = img.mean(axis=2)
    # the sun's mirror image in the (horizontal) road: where the highlight must be
    d = h.sun_direction_world * np.array([1.0, 1.0, -1.0])
    u, v = cam.project(tr.T_world_cam[k][:3, :3].T @ d)
    lower = lum[cam.height // 2 + 4:]
    j, i = np.unravel_index(np.argmax(lower), lower.shape)
    assert lower.max() > 50 * np.median(lower)  # a highlight off the wet road ...
    assert np.hypot(i + 0.5 - u, j + cam.height // 2 + 4 + 0.5 - v) < 4.0  # ... at the sun's mirror image


def _fresnel_dielectric(cos_i, eta):
    """Unpolarised Fresnel reflectance of a smooth dielectric (relative ior ``eta``)."""
    sin_t2 = (1.0 - cos_i ** 2) / eta ** 2
    cos_t = np.sqrt(1.0 - sin_t2)
    rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    return 0.5 * (rs ** 2 + rp ** 2)


def test_glass_pane_reflects_the_sun_disc(mi):
    """A thin glass pane (window) reflects the disc with its Fresnel reflectance 2R / (1 + R) (both faces)."""
    from bslam.render.integrator import SUN_RADIUS_DEG, integrator_dict

    scene = _scene(mi, {"type": "thindielectric", "int_ior": 1.5}, sky=0.0)
    cam, T, sensor = _sensor(mi, W=64, H=48, fov=30.0, look=(0.0, 10.0, -2.5))
    ours = _render(mi, scene, sensor, integrator_dict(3), 64)
    uv = np.stack(np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5), axis=-1)
    d = cam.unproject(uv) @ T[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip((d * np.array([1.0, 1.0, -1.0])) @ -SUN_TRAVEL, -1.0, 1.0)))
    in_disc = (ang < SUN_RADIUS_DEG - 0.75 * 30.0 / cam.width) & (d[..., 2] < 0)
    assert in_disc.sum() >= 4
    R = _fresnel_dielectric(np.abs(d[..., 2][in_disc]), 1.5)
    omega = 2 * math.pi * (1 - math.cos(math.radians(SUN_RADIUS_DEG)))
    np.testing.assert_allclose(ours[in_disc].mean(), (E_SUN / omega * 2 * R / (1 + R)).mean(), rtol=0.03)
