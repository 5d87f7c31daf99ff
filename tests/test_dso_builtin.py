"""Built-in DSO: known-truth tests on ray-cast textured planes (no renderer needed)."""

from __future__ import annotations

import numpy as np
import pytest

from bslam.camera import Camera
from bslam.dso.builtin import DSO, DSOSettings, Photometric, run_builtin
from bslam.dso.builtin import synthetic as S
from bslam.dso.builtin.frames import Frame, Intrinsics, build_pyramid, select_points
from bslam.dso.builtin.photometric import read_inverse_response, read_vignette_image
from bslam.dso.builtin.se3 import exp_se3, inv, log_se3
from bslam.dso.builtin.tracker import make_track_ref, track
from bslam.dso.builtin.window import Points, Window
from bslam.dso.interface import FrameStatus, get_backend
from bslam.errors import ConfigError, FileFormatError
from bslam.geometry import make_pose, rotation_angle_deg, rotation_from_rotvec, umeyama


@pytest.fixture(scope="module")
def world():
    return S.street_world(np.random.default_rng(7))


def _cam(w=160, h=120):
    return Camera.from_fov(w, h, 70.0)


def _ref_from_depth(cam, img, z, levels=4, n=600):
    """A tracking reference with the TRUE inverse depth of well-textured pixels."""
    intr = Intrinsics.from_camera(cam)
    f = Frame(0, 0.0, 1.0, build_pyramid(img.astype(np.float32), levels))
    uv = select_points(f.pyr, n, 7.0, 0.75)
    zz = z[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
    return make_track_ref(f, uv[:, 0].copy(), uv[:, 1].copy(), 1.0 / zz, intr, 50.0), intr


def _angle_between(a, b):
    c = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def test_se3_exp_log_roundtrip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        xi = rng.normal(size=6) * [0.5, 0.5, 0.5, 0.8, 0.8, 0.8]
        np.testing.assert_allclose(log_se3(exp_se3(xi)), xi, atol=1e-9)


@pytest.mark.parametrize("kind", ["plane", "box"])
def test_tracking_recovers_known_motion(world, kind):
    """Frame-to-keyframe alignment of ray-cast images under a known motion (exact geometry)."""
    cam = _cam()
    if kind == "plane":  # one tilted textured plane: the exact homography case
        planes, texs = world
        w = ([S.Plane((0.0, 0.3, 1.0), 6.0, (1.0, 0.0, 0.0), (0.0, 1.0, -0.3), 1)], texs)
    else:  # the inside of a textured box (street canyon): walls, ground, end wall
        w = world
    T0 = np.eye(4)
    R1 = rotation_from_rotvec(np.radians([0.8, -1.5, 0.5]))
    T1 = make_pose(R1, [0.08, -0.03, 0.25])  # camera-to-world of the new frame
    img0, z0 = S.render(cam, T0, w, depth=True)
    img1 = S.render(cam, T1, w)
    ref, intr = _ref_from_depth(cam, img0, z0)
    s = DSOSettings()
    tr = track(ref, build_pyramid(img1.astype(np.float32), 4), np.eye(4), 0.0, 0.0, s)
    assert tr.ok
    T_true = inv(T1) @ T0  # ref camera -> new camera
    dR = tr.T_new_ref[:3, :3] @ T_true[:3, :3].T
    assert rotation_angle_deg(dR) < 0.1
    assert _angle_between(tr.T_new_ref[:3, 3], T_true[:3, 3]) < 1.0
    assert abs(np.linalg.norm(tr.T_new_ref[:3, 3]) / np.linalg.norm(T_true[:3, 3]) - 1) < 0.03  # true depths
    assert tr.rmse < 8.0  # grey levels; the 8-pixel patches deform slightly under this motion


def test_tracking_recovers_affine_brightness(world):
    cam = _cam()
    T1 = make_pose(rotation_from_rotvec(np.radians([0.0, 1.0, 0.0])), [0.02, 0.0, 0.2])
    import cv2

    # a smooth (optically blurred) image: on aliased high-frequency texture, bilinear interpolation
    # in the new frame lowers its contrast against the pixel-exact reference values, which biases A
    img0, z0 = S.render(cam, np.eye(4), world, depth=True)
    img0 = cv2.GaussianBlur(img0, (0, 0), 1.6)
    img1 = 0.8 * cv2.GaussianBlur(S.render(cam, T1, world), (0, 0), 1.6) + 15.0  # I_new = A I_ref + B
    ref, _ = _ref_from_depth(cam, img0, z0)
    tr = track(ref, build_pyramid(img1.astype(np.float32), 4), np.eye(4), 0.0, 0.0, DSOSettings())
    assert tr.ok
    assert abs(np.exp(tr.alpha) - 0.8) < 0.005
    assert abs(tr.beta - 15.0) < 0.5
    T_true = inv(T1)
    assert rotation_angle_deg(tr.T_new_ref[:3, :3] @ T_true[:3, :3].T) < 0.1


def test_window_optimisation_reduces_energy_and_recovers_depths(world):
    """Windowed photometric BA from perturbed depths / poses converges to the truth (up to scale)."""
    cam = _cam()
    intr = Intrinsics.from_camera(cam)
    s = DSOSettings(n_points=300)
    win = Window(intr, s, (cam.height, cam.width))
    poses = [make_pose(rotation_from_rotvec([0.0, 0.01 * k, 0.0]), [0.04 * k, 0.0, 0.3 * k]) for k in range(4)]
    rng = np.random.default_rng(3)
    depth0 = None
    for k, T in enumerate(poses):
        img, z = S.render(cam, T, world, depth=True)
        f = Frame(k, 0.04 * k, 1.0, build_pyramid(img.astype(np.float32), 3))
        f.T_cw = inv(T)
        if k > 0:  # perturb all but the first (gauge) keyframe
            f.T_cw = exp_se3(rng.normal(size=6) * [0.01, 0.01, 0.01, 0.002, 0.002, 0.002]) @ f.T_cw
        win.add_keyframe(f, fix=(k == 0))
        if k == 0:
            depth0 = z
            uv = select_points(f.pyr, 300, 7.0, 0.75)
            win.add_candidates(f, uv)
    c = win.cand
    z_true = depth0[np.round(c.v).astype(int), np.round(c.u).astype(int)]
    rho_true = 1.0 / z_true
    rho_init = rho_true * np.exp(rng.normal(0.0, 0.15, len(rho_true)))
    win.points = Points(c.host, c.u, c.v, rho_init, c.vals, c.w, np.ones((len(c.u), 4), bool))
    err0 = np.median(np.abs(rho_init / rho_true - 1))
    n_seen = int(np.isfinite(win._accumulate(win.points, False)[-1]).any(axis=1).sum())
    e0 = win.energy()
    win.optimize(10)
    e1 = win.energy()
    assert e1 < 0.5 * e0
    # depths: compare after removing the (gauge-free) global scale
    assert len(win.points) > 0.9 * n_seen  # few observed points dropped as outliers
    idx = np.array([np.nonzero((c.u == u) & (c.v == v))[0][0] for u, v in zip(win.points.u, win.points.v)])
    ratio = win.points.rho / rho_true[idx]
    rel = np.abs(ratio / np.median(ratio) - 1)
    assert np.median(rel) < 0.2 * err0
    assert np.median(rel) < 0.02
    # poses: camera centres match the truth after a similarity alignment
    est = np.array([inv(f.T_cw)[:3, 3] for f in win.frames])
    tru = np.array([T[:3, 3] for T in poses])
    sim = umeyama(est, tru, with_scale=True)
    assert np.max(np.linalg.norm(sim.apply_points(est) - tru, axis=1)) < 0.01


def test_initialisation_slow_forward_motion_correct_depth(world):
    """5 cm/frame forward motion: the bootstrap waits for parallax, then gets depths right (not inverted)."""
    cam = _cam(320, 240)
    T = np.array([make_pose(rotation_from_rotvec([0.0, 0.004 * np.sin(k / 9.0), 0.0]), [0.0, 0.0, 0.05 * k])
                  for k in range(30)])
    rng = np.random.default_rng(5)
    dso = DSO(cam, DSOSettings(n_points=600, candidates_per_kf=600))
    statuses = []
    for k in range(len(T)):  # render lazily: stop as soon as it has initialised
        img = S.render_sequence_arrays(cam, T[k:k + 1], world, noise_sigma=1.0, rng=rng)[0]
        out = dso.track(img, k / 25.0)
        statuses.append(out.status)
        if out.status == FrameStatus.TRACKED:
            break
    k_init = len(statuses) - 1
    assert statuses[0] == FrameStatus.NOT_INITIALISED
    assert statuses[-1] == FrameStatus.TRACKED, "did not initialise within 30 frames"
    assert all(s_ == FrameStatus.NOT_INITIALISED for s_ in statuses[:-1])
    win = dso.window
    f0 = win.frames[0]
    assert f0.index == 0
    _, z0 = S.render(cam, T[0], world, depth=True)
    pts = win.points.subset(win.points.host == f0.kf_id)
    z_true = z0[np.round(pts.v).astype(int), np.round(pts.u).astype(int)]
    z_est = 1.0 / pts.rho
    scale = np.median(z_true / z_est)
    rel = np.abs(scale * z_est / z_true - 1)
    assert np.median(rel) < 0.1
    assert np.corrcoef(np.log(z_est), np.log(z_true))[0, 1] > 0.9  # an inverted map correlates negatively
    # the camera moved forward (+z of the first camera), with the right length after scaling
    c_k = inv(win.frames[1].T_cw)[:3, 3] * scale
    assert _angle_between(c_k, T[k_init][:3, 3]) < 5.0
    assert abs(np.linalg.norm(c_k) / np.linalg.norm(T[k_init][:3, 3]) - 1) < 0.15


def _ate(res, T_gt):
    m = res.has_pose
    p, g = res.T_vo_cam[m, :3, 3], T_gt[m, :3, 3]
    sim = umeyama(p, g, with_scale=True)
    e = np.linalg.norm(sim.apply_points(p) - g, axis=1)
    L = np.sum(np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1))
    return float(np.sqrt(np.mean(e**2))), L


def test_end_to_end_short_sequence_via_backend(world, tmp_path):
    """Whole pipeline through the VO interface on a written sequence folder; deterministic."""
    from bslam.datasets.bslam_layout import Sequence, frame_name, write_sequence_header
    from bslam.datasets.images import write_frame_png
    from bslam.trajectory import Trajectory

    cam = _cam(256, 192)
    n = 36
    T = np.array([make_pose(rotation_from_rotvec([0.0, 0.06 * np.sin(k / 15.0), 0.0]),
                            [0.3 * np.sin(k / 20.0), 0.0, 0.08 * k]) for k in range(n)])
    imgs = S.render_sequence_arrays(cam, T, world, noise_sigma=1.0, rng=np.random.default_rng(11))
    traj = Trajectory(np.arange(n) / 25.0, T, name="gt")
    write_sequence_header(tmp_path, cam, traj, {"scene": "synthetic"})
    for k in range(n):
        write_frame_png(tmp_path / "frames" / f"{frame_name(k)}.png", imgs[k])
    seq = Sequence.open(tmp_path)
    runner = get_backend("builtin")
    assert runner is run_builtin
    res = runner(seq, preset="default", n_points=600, candidates_per_kf=600)
    assert res.backend == "builtin"
    assert res.tracked_fraction > 0.9
    assert res.is_keyframe.sum() >= 3
    assert set(res.points_vo) <= set(np.nonzero(res.is_keyframe)[0].tolist())
    ate, L = _ate(res, T)
    assert ate < 0.005 * L, f"ATE {ate:.4f} m on {L:.2f} m"
    for key in ("total_s", "per_frame_ms", "tracked_frame_ms", "keyframe_ms"):
        assert key in res.timings
    # deterministic: the same input gives the same bytes (shorter runs, compared with each other)
    r1 = runner(seq, preset="default", n_points=600, candidates_per_kf=600, max_frames=20)
    r2 = runner(seq, preset="default", n_points=600, candidates_per_kf=600, max_frames=20)
    assert r1.tracked.sum() >= 10
    np.testing.assert_array_equal(r1.status, r2.status)
    np.testing.assert_array_equal(r1.T_vo_cam, r2.T_vo_cam)


def test_settings_presets_and_errors():
    d = DSOSettings.preset("default")
    f = DSOSettings.preset("fast")
    assert d.n_points == 2000 and d.work_width == 0
    assert f.n_points == 800 and (f.work_width, f.work_height) == (424, 320)
    with pytest.raises(ConfigError, match="unknown DSO setting"):
        d.replace(n_pointz=5)
    with pytest.raises(ConfigError, match="unknown DSO preset"):
        DSOSettings.preset("turbo")
    with pytest.raises(ConfigError):
        d.replace(window_size=1)


def test_photometric_files(tmp_path):
    import cv2

    g = 255.0 * (np.arange(256) / 255.0) ** 2.2
    (tmp_path / "pcalib.txt").write_text(" ".join(f"{x:.6f}" for x in g) + "\n")
    v = np.fromfunction(lambda y, x: 1.0 - 0.3 * (((x - 80) / 80) ** 2 + ((y - 60) / 80) ** 2), (120, 160))
    cv2.imwrite(str(tmp_path / "vignette.png"), np.round(v / v.max() * 65535).astype(np.uint16))
    lut = read_inverse_response(tmp_path / "pcalib.txt")
    assert lut.shape == (256,) and lut[0] == 0 and abs(lut[-1] - 255) < 1e-9
    vig = read_vignette_image(tmp_path / "vignette.png", (120, 160))
    assert abs(vig.max() - 1) < 1e-12
    # an image produced by the forward model is mapped back to (irradiance x exposure)
    rng = np.random.default_rng(0)
    B = rng.uniform(20, 200, (120, 160))
    I = np.round(255.0 * ((B * vig) / 255.0) ** (1 / 2.2)).astype(np.uint8)
    ph = Photometric(lut, vig)
    rec = ph.apply(I)
    assert np.median(np.abs(rec / B - 1)) < 0.02
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(FileFormatError, match="256"):
        read_inverse_response(tmp_path / "bad.txt")


def test_tracking_failure_is_detected_and_restarts(world):
    """A frame from elsewhere (a different textured world) is LOST, not a garbage pose; the VO restarts."""
    cam = _cam(256, 192)
    T = np.array([make_pose(rotation_from_rotvec([0.0, 0.06 * np.sin(k / 15.0), 0.0]),
                            [0.3 * np.sin(k / 20.0), 0.0, 0.08 * k]) for k in range(40)])
    rng = np.random.default_rng(2)
    other = S.street_world(np.random.default_rng(99))
    dso = DSO(cam, DSOSettings(n_points=500, candidates_per_kf=500))
    outs = []
    k_bad = None
    for k in range(len(T)):
        if k_bad is None and sum(o.status == FrameStatus.TRACKED for o in outs) >= 4:
            k_bad = k
        src = other if k == k_bad else world
        img = S.render_sequence_arrays(cam, T[k:k + 1], src, noise_sigma=1.0, rng=rng)[0]
        outs.append(dso.track(img, k / 25.0))
        if k_bad is not None and k > k_bad + 1:
            break
    assert k_bad is not None, "never tracked"
    assert outs[k_bad].status == FrameStatus.LOST
    assert np.all(np.isnan(outs[k_bad].T_vo_cam))
    assert outs[k_bad + 1].status == FrameStatus.NOT_INITIALISED  # clean restart: bootstrapping again
    res = dso.result()
    assert res.status[k_bad] == FrameStatus.LOST and not res.has_pose[k_bad]


def test_black_frames_with_exposure_times_are_lost_and_the_vo_restarts(world):
    """Frames blacked out by a tiny exposure (0.001 ms, as the exposure times say) carry no texture: LOST.

    With exposure times the photometric model predicts exactly such a black frame (``A ~ 1e-4``), so
    its error is ~0 for any pose; they were reported TRACKED. The VO must lose track and restart after.
    """
    cam = _cam(192, 144)
    T = np.array([make_pose(rotation_from_rotvec([0.0, 0.06 * np.sin(k / 15.0), 0.0]),
                            [0.3 * np.sin(k / 20.0), 0.0, 0.08 * k]) for k in range(40)])
    rng = np.random.default_rng(2)
    dso = DSO(cam, DSOSettings(n_points=400, candidates_per_kf=400))
    outs, k_bad = [], None
    for k in range(len(T)):
        if k_bad is None and sum(o.status == FrameStatus.TRACKED for o in outs) >= 3:
            k_bad = k
        black = k_bad is not None and k_bad <= k < k_bad + 3
        ex = 0.001 if black else 10.0
        img = S.render_sequence_arrays(cam, T[k:k + 1], world, gain=[ex / 10.0], noise_sigma=0.0 if black else 1.0,
                                       rng=rng)[0]
        outs.append(dso.track(img, k / 25.0, exposure_ms=ex))
        if k_bad is not None and k > k_bad + 3 and outs[-1].status == FrameStatus.TRACKED:
            break
    assert k_bad is not None, "never tracked"
    st = [o.status for o in outs]
    assert st[k_bad] == FrameStatus.LOST
    assert all(s_ != FrameStatus.TRACKED for s_ in st[k_bad:k_bad + 3])  # no pose on a black frame
    assert st[-1] == FrameStatus.TRACKED, "did not restart after the black frames"
    res = dso.result()
    assert not res.has_pose[k_bad:k_bad + 3].any()
    assert res.segment[len(outs) - 1] == res.segment[k_bad - 1] + 1  # a new segment after the restart


def test_keyframe_points_sit_beside_the_keyframes_reported_pose(world):
    """A keyframe that outlives the keyframe made after it reports the pose of their last shared fit
    (``final_T_cw``) while the window goes on moving it; its map points are exported from that reported pose, so
    they project back to the pixels the keyframe saw them at (they were placed from its current window pose,
    up to the keyframe's slide away from where it is reported)."""
    cam = _cam(256, 192)
    n = 60
    T = np.array([make_pose(rotation_from_rotvec([0.0, 0.35 * np.sin(k / 12.0), 0.0]),
                            [0.4 * np.sin(k / 15.0), 0.0, 0.09 * k]) for k in range(n)])
    imgs = S.render_sequence_arrays(cam, T, world, noise_sigma=1.0, rng=np.random.default_rng(3))
    dso = DSO(cam, DSOSettings(n_points=600, candidates_per_kf=600))
    for k in range(n):
        dso.track(imgs[k], k / 25.0)
    win = dso.window
    pts = dso.keyframe_points()
    fx, fy, cx, cy = win.intr.args()
    moved = 0
    for f in win.frames:
        T_rep = dso.final_T_cw(f.index)
        moved += int(np.abs(T_rep - f.T_cw).max() > 1e-6)
        m = win.points.host == f.kf_id
        X = pts[f.index] @ T_rep[:3, :3].T + T_rep[:3, 3]
        assert np.all(X[:, 2] > 0)
        np.testing.assert_allclose(fx * X[:, 0] / X[:, 2] + cx, win.points.u[m], atol=1e-6)
        np.testing.assert_allclose(fy * X[:, 1] / X[:, 2] + cy, win.points.v[m], atol=1e-6)
    assert moved >= 1, "no keyframe in the window reports another pose than its current one: the case is not tested"
