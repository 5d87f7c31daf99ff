"""DOUBTFUL: VO poses that contradict the VO's own neighbouring poses are reported, not used (issue 27)."""

from __future__ import annotations

import numpy as np
import pytest

from bslam.dso.interface import FrameStatus, VOResult, complete_by_interpolation, flag_doubtful_poses
from bslam.dso.io import load_vo_result, save_vo_result
from bslam.geometry import make_pose, rotation_from_rotvec


def _circle(n=120, fps=25.0, speed=5.0, radius=6.0, noise=0.0, rng=None):
    """Camera poses on a circle (a car in a tight turn), optional position noise [m]."""
    t = np.arange(n) / fps
    ang = speed * t / radius
    p = np.stack([radius * np.sin(ang), np.zeros(n), radius * (1 - np.cos(ang))], axis=1)
    if noise:
        p = p + rng.normal(0.0, noise, p.shape)
    T = np.stack([make_pose(rotation_from_rotvec([0.0, a, 0.0]), x) for a, x in zip(ang, p, strict=True)])
    return t, T


def _result(t, T, segment=None):
    n = len(t)
    return VOResult(t, T, np.zeros(n, np.int8), np.zeros(n, bool), segment=segment, backend="test")


def test_smooth_noisy_motion_is_never_doubtful():
    # VO noise of 10 % of the 0.2 m step, through a 6 m radius turn at 5 m/s
    t, T = _circle(noise=0.02, rng=np.random.default_rng(1))
    res = flag_doubtful_poses(_result(t, T))
    assert not res.doubtful.any(), res.meta["doubtful"]


@pytest.mark.parametrize("frames", [[40], [60, 61], [90, 91, 92]])
def test_frames_a_step_off_are_doubtful(frames):
    t, T = _circle(noise=0.01, rng=np.random.default_rng(2))
    T2 = T.copy()
    T2[frames, :3, 3] += np.array([0.25, -0.1, 0.15])  # ~1.5 steps of 0.2 m: a keyframe that slid
    res = flag_doubtful_poses(_result(t, T2))
    assert np.flatnonzero(res.doubtful).tolist() == frames
    assert res.meta["doubtful"]["frames"] == frames
    np.testing.assert_array_equal(T, _circle(noise=0.01, rng=np.random.default_rng(2))[1])  # input untouched
    assert not res.has_pose[frames].any()  # not used: fusion and metrics take has_pose
    assert len(res.trajectory()) == len(t) - len(frames)
    assert res.counts()["DOUBTFUL"] == len(frames) and "doubtful" in res.summary()


def test_a_stop_and_a_restart_are_not_doubtful():
    # a car brakes to a stop in 1 s, waits 1 s (VO jitter 0.1 mm), drives off; restart: a second segment
    fps, n = 25.0, 150
    t = np.arange(n) / fps
    v = np.interp(t, [0, 1, 2, 3, 4, 6], [5, 5, 0, 0, 5, 5])
    s_m = np.r_[0.0, np.cumsum(0.5 * (v[1:] + v[:-1]) / fps)]
    p = np.stack([s_m, np.zeros(n), 0.02 * s_m**1.5], axis=1) + np.random.default_rng(3).normal(0, 1e-4, (n, 3))
    seg = np.r_[np.zeros(100, int), np.ones(50, int)]
    p[100:] += 50.0  # another segment: its own frame, far away
    T = np.stack([make_pose(np.eye(3), x) for x in p])
    res = flag_doubtful_poses(_result(t, T, seg))
    assert not res.doubtful.any(), res.meta["doubtful"]


def test_doubtful_status_survives_saving_and_is_not_interpolated(tmp_path):
    t, T = _circle(n=60)
    T = T.copy()
    T[30, :3, 3] += 0.5
    res = flag_doubtful_poses(_result(t, T))
    assert res.status[30] == FrameStatus.DOUBTFUL
    assert complete_by_interpolation(res).status[30] == FrameStatus.DOUBTFUL
    save_vo_result(res, tmp_path / "vo.tum")
    csv = (tmp_path / "vo_frames.csv").read_text().splitlines()
    assert csv[31].split(",")[2] == "DOUBTFUL"
    back = load_vo_result(tmp_path / "vo.tum")
    assert back.status[30] == FrameStatus.DOUBTFUL and not back.has_pose[30]
    assert back.meta["doubtful"]["frames"] == [30]
    np.testing.assert_allclose(back.T_vo_cam[30], T[30], atol=1e-12)  # kept for inspection, not in vo.tum
    assert len((tmp_path / "vo.tum").read_text().splitlines()) == 1 + 59


def test_factor_zero_disables_the_check():
    t, T = _circle(n=60)
    T = T.copy()
    T[30, :3, 3] += 0.5
    assert not flag_doubtful_poses(_result(t, T), factor=0).doubtful.any()
