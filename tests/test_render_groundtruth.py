"""Dense ground truth (depth, normals, flow) and the stereo rig of render_sequence, against known truth:
analytic plane distances and independent ray casts, a flow warp at the noise level, a disparity warp."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.effects.timing import SensorTiming
from bslam.trajectory import Trajectory

pytestmark = pytest.mark.mitsuba

CAM = Camera(96, 72, 70.0, 70.0, 48.0, 36.0)
T01 = np.array([[1.0, 0, 0, 0.12], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])  # 12 cm baseline, cam1 right
EYE_Z = 1.3
TIMING = SensorTiming(exposure_ms=10.0, line_delay_us=150.0)  # rolling shutter: 10.8 ms readout


def textured_scene(mi, tex=64):
    """A ground plane z = 0, a wall at y = 14 and a box, all with smooth random textures, under a uniform sky."""
    import scipy.ndimage as ndi

    rng = np.random.default_rng(0)

    def bsdf():
        a = ndi.gaussian_filter(rng.random((tex, tex)), 1.5)
        a = (a - a.min()) / (a.max() - a.min()) * 0.8 + 0.1
        bm = mi.Bitmap(np.repeat(a[..., None], 3, -1).astype(np.float32))
        return {"type": "diffuse", "reflectance": {"type": "bitmap", "bitmap": bm, "filter_type": "bilinear",
                                                    "raw": True}}

    T = mi.ScalarTransform4f
    return mi.load_dict({
        "type": "scene",
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
        "ground": {"type": "rectangle", "to_world": T().translate([0, 10, 0]).scale([12, 12, 1]), "bsdf": bsdf()},
        "wall": {"type": "rectangle", "to_world": T().translate([0, 14, 2]).rotate([1, 0, 0], 90).scale([12, 4, 1]),
                 "bsdf": bsdf()},
        "box": {"type": "cube", "to_world": T().translate([0.8, 6.0, 0.6]).scale(0.6), "bsdf": bsdf()},
    })


def forward_trajectory(n=3, step=0.25, yaw_deg=2.0, fps=25.0):
    Ts = []
    for k in range(n):
        yaw = np.radians(yaw_deg * k)
        eye = np.array([0.1 * k, step * k, EYE_Z])
        Ts.append(geo.look_at_cv(eye, eye + 10 * np.array([np.sin(yaw), np.cos(yaw), -0.12])))
    return Trajectory(np.arange(n) / fps, np.array(Ts), name="forward")


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from bslam.backend import mitsuba
    from bslam.render import render_sequence

    mi = mitsuba()
    scene = textured_scene(mi)
    tr = forward_trajectory()
    out = tmp_path_factory.mktemp("gt") / "seq"
    kw = dict(spp=16, max_depth=2, progress=False, outputs=("depth", "normals", "flow"), T_cam0_cam1=T01,
              timing=TIMING)
    seq = render_sequence(scene, tr, CAM, out, **kw)
    return mi, scene, tr, seq, kw


def test_layout_and_resume(rendered):
    from bslam.datasets.bslam_layout import Sequence
    from bslam.render import render_sequence

    mi, scene, tr, seq, kw = rendered
    assert np.allclose(seq.T_cam0_cam1, T01)
    cam1 = seq.camera_sequence(1)
    assert len(cam1) == len(seq) and cam1.camera == CAM
    assert np.allclose(cam1.ground_truth.T_world_cam, seq.ground_truth.T_world_cam @ T01)
    assert (seq.root / "cam1" / "times.txt").read_text() == (seq.root / "times.txt").read_text()
    for s in (seq, cam1):
        assert [s.has_output("flow", k) for k in range(3)] == [True, True, False]  # the last pose has no next
        assert all(s.has_output("depth", k) and s.has_output("normals", k) for k in range(3))
    # resume: nothing to do; a lost output file re-renders its frame only
    again = render_sequence(scene, tr, CAM, seq.root, **kw)
    assert again.meta["rendered_this_run"] == 0
    (seq.root / "cam1" / "depth" / "000001.npy").unlink()
    again = render_sequence(scene, tr, CAM, seq.root, **kw)
    assert again.meta["rendered_this_run"] == 1 and (seq.root / "cam1" / "depth" / "000001.npy").exists()
    assert json.loads((seq.root / "rig.json").read_text())["baseline_m"] == pytest.approx(0.12)
    assert Sequence.open(seq.root / "cam1").camera == CAM


def _row_poses(tr, k, T):
    from bslam.effects.timing import row_mid_times

    return tr.at(row_mid_times(float(tr.t_s[k]), TIMING, CAM.height), extrapolate=True) @ T


def test_depth_and_normals_match_ray_casts(rendered):
    mi, scene, tr, seq, _ = rendered
    rays = CAM.pixel_rays()
    for s, T in ((seq, np.eye(4)), (seq.camera_sequence(1), T01)):
        for k in range(3):
            depth, nrm = s.load_depth(k), s.load_normals(k)
            Tr = _row_poses(tr, k, T)  # each row's pose at its mid-exposure (rolling shutter)
            d_w = np.einsum("hij,hwj->hwi", Tr[:, :3, :3], rays)
            o_w = np.broadcast_to(Tr[:, None, :3, 3], d_w.shape)
            # independent ray casts (Mitsuba rays built from the 4x4 poses)
            ray = mi.Ray3f(mi.Point3f(*(o_w[..., c].ravel().astype(np.float32) for c in range(3))),
                           mi.Vector3f(*(d_w[..., c].ravel().astype(np.float32) for c in range(3))))
            si = scene.ray_intersect(ray)
            t_ref = np.where(np.asarray(si.is_valid()), np.asarray(si.t), 0.0).reshape(depth.shape)
            assert np.abs(depth - t_ref).max() < 1e-3 * max(1.0, t_ref.max())
            # analytic: pixels whose normal is the world's up see the ground z = 0 at range z_eye / -d_z
            up_cam = np.einsum("hji,j->hi", Tr[:, :3, :3], [0.0, 0.0, 1.0])  # R^T e_z per row
            ground = (depth > 0) & (np.einsum("hwi,hi->hw", nrm, up_cam) > 0.9999)
            assert ground.sum() > 500
            expect = o_w[..., 2] / -d_w[..., 2]
            assert np.abs(depth - expect)[ground].max() < 2e-4 * expect[ground].max()
            sky = depth == 0
            assert np.all(nrm[sky] == 0) and np.allclose(np.linalg.norm(nrm[~sky], axis=-1), 1.0, atol=1e-5)
            assert np.all(np.einsum("hwi,hwi->hw", nrm, rays)[~sky] < 0)  # normals face the camera


def _warp(img, flow):
    import cv2

    H, W = img.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    f = np.nan_to_num(flow, nan=-1e4)
    return cv2.remap(img, u + f[..., 0], v + f[..., 1], cv2.INTER_LINEAR)


def _noise_rms(mi, scene, tr, mask):
    """rms difference of two renders of one pose with different seeds (the warp's noise floor)."""
    from bslam.effects.photometric import PhotometricSettings, SensorPipeline
    from bslam.render import Renderer

    r = Renderer(scene, CAM, spp=16, max_depth=2)
    pipe = SensorPipeline(PhotometricSettings(), CAM, np.random.default_rng(0))
    a, b = (pipe.process(r.render(tr.T_world_cam[0], seed=s), 10.0, 1.0, frame=0)[0].astype(np.float32)
            for s in (101, 102))
    return float(np.sqrt(np.mean((a - b)[mask] ** 2)))


def test_flow_warp_leaves_noise_level_error(rendered):
    import cv2

    mi, scene, tr, seq, _ = rendered
    flow, valid = seq.load_flow(0)
    assert np.isnan(flow[seq.load_depth(0) == 0]).all()
    I0, I1 = (seq.load_frame(k).astype(np.float32) for k in (0, 1))
    mask = cv2.erode((valid & (seq.load_depth(0) > 0)).astype(np.uint8), np.ones((3, 3))).astype(bool)
    assert mask.sum() > 0.6 * mask.size
    noise = _noise_rms(mi, scene, tr, mask)
    err = float(np.sqrt(np.mean((_warp(I1, flow) - I0)[mask] ** 2)))
    no_warp = float(np.sqrt(np.mean((I1 - I0)[mask] ** 2)))
    off = float(np.sqrt(np.mean((_warp(I1, 0.5 * flow) - I0)[mask] ** 2)))  # half the flow: clearly worse
    assert err < 1.1 * noise, f"warp error {err:.2f} vs noise {noise:.2f} grey levels"
    assert no_warp > 1.8 * noise and off > 1.3 * err
    # occlusion: the box hides part of the wall; some pixels must be marked not visible in frame 1
    assert (~valid & (seq.load_depth(0) > 0)).sum() > 0


def test_stereo_disparity_warp(rendered):
    """cam1 (same time model) warped into cam0 through cam0's depth and T_cam0_cam1 is at the noise level."""
    import cv2

    mi, scene, tr, seq, _ = rendered
    cam1 = seq.camera_sequence(1)
    depth = seq.load_depth(1)
    P0 = depth[..., None] * CAM.pixel_rays()
    P1 = geo.transform_points(geo.invert(T01), P0.reshape(-1, 3)).reshape(P0.shape)
    with np.errstate(divide="ignore", invalid="ignore"):  # sky pixels (depth 0) give NaN, masked below
        uv1 = CAM.project(P1)
    centres = np.stack(np.meshgrid(np.arange(96) + 0.5, np.arange(72) + 0.5), axis=-1)
    flow = np.where((depth > 0)[..., None], uv1 - centres, np.nan).astype(np.float32)
    inside = (depth > 0) & (uv1[..., 0] > 1) & (uv1[..., 0] < 95)
    mask = cv2.erode(inside.astype(np.uint8), np.ones((3, 3))).astype(bool)
    I0, I1 = seq.load_frame(1).astype(np.float32), cam1.load_frame(1).astype(np.float32)
    noise = _noise_rms(mi, scene, tr, mask)
    err = float(np.sqrt(np.mean((_warp(I1, flow) - I0)[mask] ** 2)))
    assert err < 1.15 * noise, f"stereo warp error {err:.2f} vs noise {noise:.2f}"
    assert np.nanmedian(flow[..., 0]) < -0.5  # cam1 sits to the right: points move left


@pytest.mark.parametrize("cam", [CAM, Camera(96, 72, 30.0, 30.0, 48.0, 36.0, "equidistant", (0.01, -0.002, 0.0, 0.0))],
                         ids=["pinhole", "fisheye"])
def test_global_shutter_geometry_and_flow_by_definition(rendered, cam):
    """frame_geometry / forward_flow with one pose per frame (global shutter), pinhole and a >180 deg fisheye:
    the ground plane's range is analytic and the flow is the projection of range * ray into the next pose."""
    from types import SimpleNamespace

    from bslam.render.groundtruth import forward_flow, frame_geometry

    mi, scene, tr, _, _ = rendered
    gs = SensorTiming(exposure_ms=10.0)
    r = SimpleNamespace(scene=scene, T_scene_world=np.eye(4), camera=cam)
    g = frame_geometry(r, tr, float(tr.t_s[0]), gs)
    rays = cam.pixel_rays()
    T0, T1 = tr.T_world_cam[0], tr.T_world_cam[1]
    d_w = rays @ T0[:3, :3].T
    up = g["normals"] @ (T0[:3, :3].T @ [0.0, 0.0, 1.0])
    ground = (g["range"] > 0) & (up > 0.9999)
    assert ground.sum() > 300
    expect = T0[2, 3] / -d_w[..., 2]
    assert np.abs(g["range"] - expect)[ground].max() < 2e-4 * expect[ground].max()
    flow, visible = forward_flow(r, g, tr, float(tr.t_s[1]), gs)
    hit = g["range"] > 0
    P1 = geo.transform_points(geo.invert(T1) @ T0, (g["range"][..., None] * rays)[hit])
    centres = np.stack(np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5), axis=-1)[hit]
    ok = np.isfinite(flow[hit][:, 0])
    assert ok.mean() > 0.9
    assert np.abs(flow[hit][ok] - (cam.project(P1) - centres)[ok]).max() < 1e-3
    assert visible.sum() > 0.5 * hit.sum()
