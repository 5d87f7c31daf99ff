"""Renderer geometry against known truth: emissive markers vs. the pinhole projection, Y-up (Blender add-on)
scenes, no recompilation per frame, deterministic pixels."""

from __future__ import annotations

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.errors import InputError, SceneError

pytestmark = pytest.mark.mitsuba

MARKERS = np.array([
    [0.0, 8.0, 1.5], [1.6, 10.0, 2.4], [-2.0, 7.0, 0.7], [0.6, 12.0, 0.3], [-1.2, 9.0, 2.9], [2.5, 8.5, 0.9],
])
RADIUS = 0.04


@pytest.fixture(scope="module")
def mi():
    from bslam.backend import mitsuba

    return mitsuba()


def marker_scene_dict(points, radius=RADIUS):
    d = {"type": "scene"}
    for i, p in enumerate(points):
        d[f"m{i}"] = {"type": "sphere", "center": [float(v) for v in p], "radius": radius,
                      "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}}
    return d


def centroids(img, thresh=1e-3):
    """Intensity-weighted centroids (continuous pixel coords) of the bright blobs, sorted by u."""
    import cv2

    g = img[..., 0] if img.ndim == 3 else img
    n, lab = cv2.connectedComponents((g > thresh).astype(np.uint8), connectivity=8)
    out = []
    for k in range(1, n):
        ys, xs = np.nonzero(lab == k)
        w = g[ys, xs]
        out.append([((xs + 0.5) * w).sum() / w.sum(), ((ys + 0.5) * w).sum() / w.sum()])
    return np.array(out).reshape(-1, 2)


def match_error(found, expected):
    """Max distance from each expected point to its nearest detection (also checks the counts match)."""
    assert len(found) == len(expected), f"found {len(found)} blobs, expected {len(expected)}"
    d = np.linalg.norm(found[:, None, :] - expected[None, :, :], axis=-1)
    return float(d.min(axis=0).max())


def visible(cam, T, pts, margin=3.0):
    uv = cam.project(geo.transform_points(geo.invert(T), pts))
    z = geo.transform_points(geo.invert(T), pts)[:, 2]
    ok = (z > 0) & (uv[:, 0] > margin) & (uv[:, 0] < cam.width - margin) & (uv[:, 1] > margin) & (
        uv[:, 1] < cam.height - margin)
    return uv[ok], ok


CAMERAS = [
    Camera(160, 120, 110.0, 110.0, 80.0, 60.0),              # centred principal point
    Camera(160, 120, 130.0, 130.0, 71.3, 66.8),              # offset principal point
    Camera(128, 96, 90.0, 90.0, 70.9, 41.2),                 # other size, offset the other way
]
POSES = [
    geo.look_at_cv([0.0, 0.0, 1.5], [0.0, 10.0, 1.5]),
    geo.look_at_cv([0.4, 1.0, 1.2], [0.2, 9.0, 1.8]),
    geo.look_at_cv([-0.5, 0.5, 2.0], [0.5, 10.0, 1.0]),
]


@pytest.mark.parametrize("ci", range(len(CAMERAS)))
def test_markers_land_on_pinhole_projection(mi, ci):
    from bslam.render import Renderer

    cam = CAMERAS[ci]
    scene = mi.load_dict(marker_scene_dict(MARKERS))
    r = Renderer(scene, cam, spp=64, sampler="ldsampler")
    for T in POSES:
        uv, ok = visible(cam, T, MARKERS)
        assert ok.sum() >= 4
        img = r.render(T, seed=3)
        # markers out of view must be absent (blob count), the ones in view within 0.3 px of Camera.project
        err = match_error(centroids(img), uv)
        assert err < 0.3, f"camera {ci}: marker centroid off by {err:.3f} px"


def test_time_sampled_kernel_matches_projection_for_static_pose(mi):
    """The one-kernel time-sampled path (pose table) must project exactly like a plain render."""
    from bslam.render import Renderer

    cam = CAMERAS[1]
    scene = mi.load_dict(marker_scene_dict(MARKERS))
    r = Renderer(scene, cam, spp=64)
    T = POSES[1]
    uv, _ = visible(cam, T, MARKERS)
    for M in (1, 3):
        img = r.render_knots(np.broadcast_to(T, (cam.height, M, 4, 4)), seed=5, motion_blur=(M > 1),
                             time_samples=4)
        assert match_error(centroids(img), uv) < 0.3


def _euler_xml(T):
    """Mitsuba XML transform written like the add-on: rotations about x, y, z (degrees) then translate."""
    from scipy.spatial.transform import Rotation

    ax, ay, az = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)  # R = Rz Ry Rx (extrinsic)
    t = T[:3, 3]
    return (f'<rotate x="1" angle="{ax:.6f}"/><rotate y="1" angle="{ay:.6f}"/><rotate z="1" angle="{az:.6f}"/>'
            f'<translate value="{t[0]:.6f} {t[1]:.6f} {t[2]:.6f}"/>')


def write_blender_style_xml(path, points_world, T_world_cam, cam: Camera):
    """A Y-up scene as the mitsuba-blender add-on writes it: geometry in (x, z, -y), sensor
    ``to_world = A * M_blender * RotY(180)``, fov along x, $spp/$resx/$resy defaults, no rfilter."""
    A = geo.T_YUP_FROM_ZUP
    M_blender = geo.blender_from_cv(T_world_cam)
    rot_y_180 = np.diag([-1.0, 1.0, -1.0, 1.0])
    to_world = A @ M_blender @ rot_y_180
    spheres = []
    for i, p in enumerate(points_world):
        q = (A @ np.append(p, 1.0))[:3]
        spheres.append(
            f'<shape type="sphere" id="m{i}"><point name="center" x="{q[0]:.6f}" y="{q[1]:.6f}" z="{q[2]:.6f}"/>'
            f'<float name="radius" value="{RADIUS}"/><emitter type="area"><rgb name="radiance" value="1"/>'
            f"</emitter></shape>")
    xml = f"""<scene version="3.0.0">
<default name="spp" value="16"/><default name="resx" value="{cam.width}"/><default name="resy" value="{cam.height}"/>
<integrator type="path"><integer name="max_depth" value="3"/></integrator>
<sensor type="perspective" id="Camera">
  <string name="fov_axis" value="x"/><float name="fov" value="{cam.fov_x_deg:.9f}"/>
  <float name="near_clip" value="0.1"/><float name="far_clip" value="100"/>
  <transform name="to_world">{_euler_xml(to_world)}</transform>
  <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
  <film type="hdrfilm"><integer name="width" value="$resx"/><integer name="height" value="$resy"/></film>
</sensor>
{''.join(spheres)}
</scene>
"""
    path.write_text(xml)
    return path


class _Handle:
    """Duck-typed scene handle (what ``bslam.scenes.load_scene`` returns)."""

    def __init__(self, scene, T):
        self.scene = scene
        self.T_scene_world = T
        self.name = "test"


def test_blender_style_yup_xml_renders_our_view(mi, tmp_path):
    from bslam.render import Renderer

    cam = Camera.from_fov(160, 120, 70.0)
    T = geo.look_at_cv([0.3, 0.5, 1.4], [0.0, 10.0, 1.7])
    xml = write_blender_style_xml(tmp_path / "scene.xml", MARKERS, T, cam)
    scene = mi.load_file(str(xml), spp=64)
    uv, _ = visible(cam, T, MARKERS)
    assert len(uv) >= 4
    # (a) the XML's own sensor (add-on convention) sees the markers where our pose convention predicts
    own = np.array(mi.render(scene, seed=1, spp=64))
    assert match_error(centroids(own), uv) < 0.3
    # (b) our renderer, through T_scene_world = T_YUP_FROM_ZUP, renders the same view from our pose
    r = Renderer(_Handle(scene, geo.T_YUP_FROM_ZUP), cam, spp=64)
    img = r.render(T, seed=1)
    assert match_error(centroids(img), uv) < 0.3
    knots = r.render_knots(np.broadcast_to(T, (cam.height, 2, 4, 4)), seed=1, motion_blur=True, time_samples=4)
    assert match_error(centroids(knots), uv) < 0.3
    # (c) ignoring the up-axis (identity T_scene_world) must NOT give that view
    r_wrong = Renderer(scene, cam, spp=4)
    assert len(centroids(r_wrong.render(T, seed=1))) != len(uv) or \
        match_error(centroids(r_wrong.render(T, seed=1)), uv) > 5


def test_no_recompile_between_frames(mi):
    import drjit as dr

    from bslam.render import Renderer

    cam = Camera.from_fov(64, 48, 60.0)
    scene = mi.load_dict(marker_scene_dict(MARKERS))
    r = Renderer(scene, cam, spp=4)
    r.render(POSES[0], seed=0)  # compiles (or loads from the kernel cache)
    r.render_knots(np.broadcast_to(POSES[0], (48, 9, 4, 4)), seed=0, motion_blur=True, time_samples=8)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()  # clear
        for k, T in enumerate(POSES):
            r.render(T, seed=10 + k)
            knots = geo.interpolate_poses([0.0, 1.0], np.stack([T, POSES[0]]), np.linspace(0, 0.1 * (k + 1), 48 * 9))
            r.render_knots(knots.reshape(48, 9, 4, 4), seed=20 + k, motion_blur=True, time_samples=8)
        hist = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    jit = [h for h in hist if h.get("type") == dr.KernelType.JIT]
    assert jit, "no kernels recorded"
    compiled = [h for h in jit if not h.get("cache_hit") and not h.get("cache_disk")]
    assert not compiled, f"{len(compiled)} kernels compiled for new poses/seeds"


def test_same_seed_same_pixels_other_seed_other_noise(mi):
    from bslam.render import Renderer

    cam = Camera.from_fov(64, 48, 60.0)
    scene = mi.load_dict({
        "type": "scene", "em": {"type": "constant"},
        "plane": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0, 4]).scale(5),
                  "bsdf": {"type": "twosided", "b": {"type": "diffuse", "reflectance": {
                      "type": "checkerboard", "to_uv": mi.ScalarTransform4f().scale(9)}}}}})
    r = Renderer(scene, cam, spp=4, sampler="independent")
    T = np.eye(4)
    a, b, c = r.render(T, seed=7), r.render(T, seed=7), r.render(T, seed=8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    k1 = r.render_knots(np.broadcast_to(T, (48, 1, 4, 4)), seed=7)
    k2 = r.render_knots(np.broadcast_to(T, (48, 1, 4, 4)), seed=7)
    assert np.array_equal(k1, k2)


def test_bad_inputs_raise_clear_errors(mi):
    from bslam.render import Renderer

    scene = mi.load_dict(marker_scene_dict(MARKERS[:1]))
    with pytest.raises(InputError, match="square pixels"):
        Renderer(scene, Camera(64, 48, 50.0, 60.0, 32.0, 24.0))
    r = Renderer(scene, Camera.from_fov(64, 48, 60.0), spp=1)
    bad = np.eye(4)
    bad[0, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        r.render(bad)
    with pytest.raises(SceneError, match="rigid"):
        Renderer(_Handle(scene, np.diag([2.0, 2.0, 2.0, 1.0])), Camera.from_fov(64, 48, 60.0))
    with pytest.raises(InputError):
        Renderer("not a scene", Camera.from_fov(64, 48, 60.0))


def test_denoise_reduces_noise_keeps_texture_and_mean(mi):
    """Guided denoising: noise (seed-to-seed) drops, texture and mean brightness stay (vs. a high-spp render)."""
    from bslam.render import Renderer

    cam = Camera.from_fov(96, 72, 60.0)
    scene = mi.load_dict({
        "type": "scene", "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
        "wall": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0, 4]).scale(5),
                 "bsdf": {"type": "twosided", "b": {"type": "diffuse", "reflectance": {
                     "type": "checkerboard", "color0": {"type": "rgb", "value": 0.2},
                     "color1": {"type": "rgb", "value": 0.7}, "to_uv": mi.ScalarTransform4f().scale(6)}}}},
        # a floor at right angles: the wall's sky light is partly occluded -> noisy, spatially varying shading
        "floor": {"type": "rectangle",
                  "to_world": mi.ScalarTransform4f().translate([0, 1.2, 4]).rotate([1, 0, 0], 90).scale(5),
                  "bsdf": {"type": "diffuse"}}})
    T = np.eye(4)
    raw = Renderer(scene, cam, spp=4, sampler="independent", max_depth=3)
    den = Renderer(scene, cam, spp=4, sampler="independent", max_depth=3, denoise=True)
    ref = Renderer(scene, cam, spp=256, sampler="ldsampler", max_depth=3).render(T, seed=9)
    from bslam.render.denoise import DenoiseSettings, optical_lowpass

    ref = optical_lowpass(ref, DenoiseSettings().lowpass_sigma_px)  # the same camera low-pass as the denoised frames
    r1, r2 = raw.render(T, seed=1), raw.render(T, seed=2)
    d1, d2 = den.render(T, seed=1), den.render(T, seed=2)
    noise_raw, noise_den = np.std(r1 - r2), np.std(d1 - d2)
    assert noise_den < 0.5 * noise_raw, (noise_raw, noise_den)
    assert abs(d1.mean() / ref.mean() - 1) < 0.03
    err_raw, err_den = np.sqrt(np.mean((r1 - ref) ** 2)), np.sqrt(np.mean((d1 - ref) ** 2))
    assert err_den < 0.7 * err_raw, (err_raw, err_den)
    # the checkerboard survives: the wall's contrast stays within 10% of the reference's
    rows = slice(5, 30)
    assert np.std(d1[rows, :, 0]) == pytest.approx(np.std(ref[rows, :, 0]), rel=0.10)
    assert np.array_equal(d1, den.render(T, seed=1))   # deterministic
    # the time-sampled kernel carries the AOVs too
    k = den.render_knots(np.broadcast_to(T, (72, 3, 4, 4)), seed=1, motion_blur=True, time_samples=2)
    assert k.shape == (72, 96, 3) and np.std(k - d2) < noise_raw


def test_blender_style_xml_through_scene_loader(mi, tmp_path):
    """The same Y-up XML through ``bslam.scenes.load_scene(up_axis='y')``: our pose renders our view, and the
    loader's reading of the XML sensor gives back the pose and intrinsics the XML was written with."""
    from bslam.render import Renderer
    from bslam.scenes import load_scene

    cam = Camera.from_fov(160, 120, 70.0)
    T = geo.look_at_cv([0.3, 0.5, 1.4], [0.0, 10.0, 1.7])
    xml = write_blender_style_xml(tmp_path / "scene.xml", MARKERS, T, cam)
    h = load_scene(xml, up_axis="y")
    np.testing.assert_allclose(h.T_scene_world, geo.T_YUP_FROM_ZUP, atol=1e-12)
    np.testing.assert_allclose(np.reshape(h.xml_T_world_cam, (4, 4)), T, atol=1e-5)
    assert h.xml_camera.fx == pytest.approx(cam.fx, rel=1e-6)
    uv, _ = visible(cam, T, MARKERS)
    img = Renderer(h, cam, spp=64).render(T, seed=2)
    assert match_error(centroids(img), uv) < 0.3
