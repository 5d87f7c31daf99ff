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
    left = {}  # keyframe index -> the frame whose keyframe pushed it out
    orig_opt, orig_marg = W.Window.optimize, W.Window.marginalize_frame
    dso = None

    def optimize(self, iters):
        out = orig_opt(self, iters)
        for f in self.frames:
            fits[f.index] = (self.frames[-1].index, f.T_cw.copy())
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
    return dso, dso.result(), T, fits, left


def test_a_leaving_keyframe_is_not_moved_by_the_step_that_pushes_it_out(turn_run):
    dso, res, _, fits, left = turn_run
    assert len(left) >= 5
    moved = sorted(k for k, trigger in left.items() if fits[k][0] == trigger)
    assert moved == [], f"keyframes optimised with the keyframe that pushed them out of the window: {moved}"
    for k in left:  # each reports the pose of its last fit
        np.testing.assert_array_equal(dso.final_T_cw(k), fits[k][1])
        assert res.is_keyframe[k]


def test_turn_has_no_gross_frame_error(turn_run):
    _, res, T, _, _ = turn_run
    assert res.tracked_fraction == 1.0 and res.counts()["segments"] == 1
    a = ate(Trajectory(0.04 * np.arange(len(T)), T), res.trajectory(), align="sim3")
    # the camera moves 0.12 m per frame; the old order reported keyframes 1.8 m off (ATE 0.47 m)
    assert a.trans_error.max() < 0.2, a.trans_error.max()
    assert a.trans.rmse < 0.08, a.trans.rmse
