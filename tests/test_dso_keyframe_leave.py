"""The built-in VO's keyframes leave the window with the pose the window last fitted them at.

Issue 27: a keyframe pushed out of the window was still free in the optimisation that added the new
keyframe, although its points were out of view of that keyframe; it slid along its weakest direction
and that slide became its reported pose (1.7 m on the demo route, 21-26 m on a KITTI clip). On the
synthetic turn below the old order reported keyframes 1.8 m off (ATE 0.47 m); now 0.06 m.
"""

from __future__ import annotations

import numpy as np
import pytest

from bslam.camera import Camera
from bslam.dso.builtin import DSO, DSOSettings
from bslam.dso.builtin import synthetic as S
from bslam.dso.builtin import window as W
from bslam.eval import ate
from bslam.geometry import make_pose, rotation_from_rotvec
from bslam.trajectory import Trajectory


def _turn(n=65, turn_from=25, turn_frames=25, rate_deg=3.0, step_m=0.12):
    """Poses of a camera that drives 25 frames straight, then turns right by 75 deg while driving on."""
    T, yaw, p = [], 0.0, np.zeros(3)
    for k in range(n):
        if turn_from < k < turn_from + turn_frames:
            yaw += np.deg2rad(rate_deg)
        R = rotation_from_rotvec([0.0, yaw, 0.0])
        T.append(make_pose(R, p.copy()))
        p = p + R @ np.array([0.0, 0.0, step_m])
    return np.array(T)


@pytest.fixture(scope="module")
def turn_run():
    world = S.street_world(np.random.default_rng(3), half_width=10.0, far=80.0)
    cam = Camera.from_fov(160, 120, 70.0)
    T = _turn()
    fits = {}  # keyframe index -> (newest keyframe of the last optimisation it was in, its T_cw after it)
    history = []  # per window optimisation: {keyframe index: T_cw after it}
    left = {}  # keyframe index -> the frame whose keyframe pushed it out
    orig_opt, orig_marg = W.Window.optimize, W.Window.marginalize_frame
    dso = None

    def optimize(self, iters):
        out = orig_opt(self, iters)
        for f in self.frames:
            fits[f.index] = (self.frames[-1].index, f.T_cw.copy())
        history.append({f.index: f.T_cw.copy() for f in self.frames})
        return out

    def marginalize_frame(self, idx):
        left[self.frames[idx].index] = len(dso.records) - 1
        return orig_marg(self, idx)

    mp = pytest.MonkeyPatch()
    mp.setattr(W.Window, "optimize", optimize)
    mp.setattr(W.Window, "marginalize_frame", marginalize_frame)
    try:
        dso = DSO(cam, DSOSettings.preset("default", n_points=400, candidates_per_kf=400))
        rng = np.random.default_rng(5)
        for k in range(len(T)):
            dso.track(S.render_sequence_arrays(cam, T[k:k + 1], world, noise_sigma=1.0, rng=rng)[0], 0.04 * k)
    finally:
        mp.undo()
    return dso, dso.result(), T, fits, left, history


def test_a_leaving_keyframe_is_not_moved_by_the_step_that_pushes_it_out(turn_run):
    dso, res, _, fits, left, history = turn_run
    assert len(left) >= 5
    moved = sorted(k for k, trigger in left.items() if fits[k][0] == trigger)
    assert moved == [], f"keyframes optimised with the keyframe that pushed them out of the window: {moved}"
    kfs = np.nonzero(res.is_keyframe)[0].tolist()
    for k in left:  # each reports the pose of the last fit that held it and the keyframe made after it
        assert res.is_keyframe[k]
        nxt = kfs[kfs.index(k) + 1]
        both = [h for h in history if k in h and nxt in h]
        np.testing.assert_array_equal(dso.final_T_cw(k), both[-1][k] if both else fits[k][1])


def test_turn_has_no_gross_frame_error(turn_run):
    _, res, T, _, _, _ = turn_run
    assert res.tracked_fraction == 1.0 and res.counts()["segments"] == 1
    a = ate(Trajectory(0.04 * np.arange(len(T)), T), res.trajectory(), align="sim3")
    # the camera moves 0.12 m per frame; the old order reported keyframes 1.8 m off (ATE 0.47 m)
    assert a.trans_error.max() < 0.2, a.trans_error.max()
    assert a.trans.rmse < 0.08, a.trans.rmse


def test_turn_accuracy_and_heading(turn_run):
    """Issue 27: through the 75 deg turn the window keeps no keyframe whose points have mostly left, and a keyframe
    that outlives the next one reports their common fit. Before: ATE 27 mm, max 57 mm, heading off by 0.43 deg at
    the end (keyframes kept with 1-30 of their 57-177 points); now 8.5 mm, 23 mm, 0.14 deg."""
    from scipy.spatial.transform import Rotation

    _, res, T, _, _, _ = turn_run
    a = ate(Trajectory(0.04 * np.arange(len(T)), T), res.trajectory(), align="sim3")
    assert a.trans.rmse < 0.015, a.trans.rmse
    assert a.trans_error.max() < 0.04, a.trans_error.max()
    V = res.T_vo_cam
    k0, k1 = np.nonzero(np.isfinite(V[:, 0, 0]))[0][[0, -1]]
    R_err = (V[k0, :3, :3].T @ V[k1, :3, :3]) @ (T[k0, :3, :3].T @ T[k1, :3, :3]).T
    assert np.degrees(Rotation.from_matrix(R_err).magnitude()) < 0.25


def test_every_keyframe_the_new_one_does_not_see_leaves_before_its_optimisation():
    """Keyframes whose points the new keyframe does not see all leave (not one per new keyframe, and not only once
    the window is full): a keyframe hosting no point stayed on and, once the first keyframe's gauge prior had left,
    slid 1.27 VO units in one step (camera_effects_quick, blur without rolling shutter: ATE 3.8 m)."""
    from bslam.dso.builtin.frames import Intrinsics, select_points
    from bslam.dso.builtin.window import Points, Window

    world = S.street_world(np.random.default_rng(7))
    cam = Camera.from_fov(160, 120, 70.0)
    win = Window(Intrinsics.from_camera(cam), DSOSettings(n_points=300), (cam.height, cam.width))
    frames = _forward_frames(cam, world, 5)  # keyframes 0..3 in the window, frame 4 the new one
    for k, (f, _z) in enumerate(frames[:4]):
        win.add_keyframe(f, fix=(k == 0))
        if k in (0, 3):  # keyframes 0 and 3 host points; 1 and 2 host none
            win.add_candidates(f, select_points(f.pyr, 200, 7.0, 0.75))
    c = win.cand
    rho = np.array([1.0 / frames[int(h)][1][int(round(v)), int(round(u))] for h, u, v in zip(c.host, c.u, c.v)])
    win.points = Points(c.host, c.u, c.v, rho, c.vals, c.w, np.ones((len(c.u), 4), bool))
    assert win.choose_marginalization(frames[4][0]) == [1, 2]


def _forward_frames(cam, world, n):
    """``n`` frames 0.3 m apart along the optical axis of ``world`` with their depth maps: ``[(Frame, z)]``."""
    from bslam.dso.builtin.frames import Frame, build_pyramid
    from bslam.dso.builtin.se3 import inv

    out = []
    for k in range(n):
        T = make_pose(rotation_from_rotvec([0.0, 0.0, 0.0]), [0.0, 0.0, 0.3 * k])
        img, z = S.render(cam, T, world, depth=True)
        f = Frame(k, 0.04 * k, 1.0, build_pyramid(img.astype(np.float32), 3))
        f.T_cw = inv(T)
        out.append((f, z))
    return out


def test_a_keyframe_whose_points_mostly_left_leaves_the_window():
    """Issue 27: a keyframe leaves once the points of it that the new keyframe sees are fewer than
    ``kf_min_points_fraction`` of the points ever activated in it. The old test took the fraction of the points it
    still hosted, which are nearly all visible (the others left the window), so a keyframe stayed as long as it
    hosted one point: on a turning loop (city_loop, 640x480) the first keyframe, with the gauge prior, stayed 89
    keyframe steps with 12-60 points seen across a 50 deg turn and tilted the window by 0.13 deg (ATE 37 mm; 5.5 mm
    when such keyframes leave)."""
    from bslam.dso.builtin.frames import Intrinsics, select_points
    from bslam.dso.builtin.window import Window

    world = S.street_world(np.random.default_rng(7))
    cam = Camera.from_fov(160, 120, 70.0)
    s = DSOSettings(n_points=300)

    def window(keep_fraction):
        win = Window(Intrinsics.from_camera(cam), s, (cam.height, cam.width))
        frames = _forward_frames(cam, world, 4)  # keyframes 0..2 in the window, frame 3 the new one (0.3 m on)
        for k, (f, z) in enumerate(frames[:3]):
            win.add_keyframe(f, fix=(k == 0))
            if k in (0, 1):  # candidates of keyframes 0 and 1 with converged depth intervals around the truth
                uv = select_points(f.pyr, 200, 7.0, 0.75)
                rho = 1.0 / z[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
                win.add_candidates(f, uv, 0.98 * rho, 1.02 * rho)
        win.cand.interval_px[:] = 1.0
        win.cand.status[:] = 0
        assert win.activate() > 100  # the ordinary activation path counts the points per keyframe
        hidx = win.host_index(win.points.host)
        n0 = int((hidx == 0).sum())
        assert n0 > 40 and (hidx == 1).sum() > 40
        # most of keyframe 0's points leave the window (dropped: out of view of a newer keyframe, outliers)
        rng = np.random.default_rng(1)
        gone = (hidx == 0) & (rng.random(len(hidx)) > keep_fraction)
        win.marginalize_points(gone)
        vis = np.isfinite(win.track_points_in(frames[3][0])[0])[win.host_index(win.points.host) == 0]
        assert vis.mean() > 0.8  # the survivors are mostly in view of the new keyframe
        return win, frames[3][0]

    win, new = window(0.1)  # ~10 % of its points left in the window: keyframe 0 leaves
    assert win.choose_marginalization(new) == [0]
    win, new = window(0.5)  # half of them: it stays
    assert win.choose_marginalization(new) == []
