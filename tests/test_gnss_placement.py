"""The VO placed causally by GNSS alone (bslam.eval.gnss_placement): known truth, no future fix."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bslam import geometry as geo
from bslam.errors import InputError
from bslam.eval.gnss_placement import place_vo_by_gnss


def _truth(n=60, fps=10.0):
    """A curving, climbing path (not collinear, not planar) and camera rotations along it."""
    t = np.arange(n) / fps
    p = np.c_[5.0 * np.sin(0.3 * t), 3.0 * t, 0.2 * t ** 1.5]
    R = Rotation.from_euler("zyx", np.c_[0.3 * t, 0.05 * np.sin(t), 0.02 * t]).as_matrix()
    return t, geo.make_pose(R, p)


def _vo_of(T_world, s=0.37, seed=1):
    """The truth seen in a VO frame: T_vo = Sim3^-1 applied to the truth (known s, R, t)."""
    R = Rotation.from_rotvec(np.random.default_rng(seed).normal(size=3)).as_matrix()
    t = np.array([4.0, -2.0, 7.0])
    # world = s R vo + t  ->  vo = R^T (world - t) / s
    return geo.make_pose(R.T @ T_world[:, :3, :3], ((T_world[:, :3, 3] - t) @ R) / s)


def test_noiseless_fixes_recover_the_truth_after_three_fixes():
    t, T = _truth()
    vo = _vo_of(T)
    every = 5
    fix_t = t[::every]
    fixes = T[::every, :3, 3]
    has = np.ones(len(t), bool)
    placed, used = place_vo_by_gnss(t, vo, has, np.zeros(len(t), int), fix_t, fixes)
    first = 2 * every  # the third fix arrives at frame 10
    assert np.all(np.isnan(placed[:first])) and np.all(used[:first] == 0)
    assert np.all(used[first:] >= 3)
    assert np.allclose(placed[first:, :3, 3], T[first:, :3, 3], atol=1e-9)
    assert np.allclose(placed[first:, :3, :3], T[first:, :3, :3], atol=1e-9)
    # yaw-only with scale: the truth's VO frame here is tilted, so only the full Sim(3) recovers it
    py, _ = place_vo_by_gnss(t, vo, has, np.zeros(len(t), int), fix_t, fixes, align="posyaw-scale")
    assert np.nanmax(np.linalg.norm(py[first:, :3, 3] - T[first:, :3, 3], axis=1)) > 0.1


def test_a_later_fix_changes_no_earlier_placed_pose():
    t, T = _truth()
    vo = _vo_of(T)
    rng = np.random.default_rng(0)
    fix_t = t[::5] + 0.03  # received between frames
    valid = fix_t - 0.05  # with 50 ms latency
    fixes = np.stack([np.interp(valid, t, T[:, :3, 3][:, a]) for a in range(3)], axis=1) + rng.normal(0, 0.5, (len(fix_t), 3))
    has = np.ones(len(t), bool)
    seg = np.zeros(len(t), int)
    a, ua = place_vo_by_gnss(t, vo, has, seg, fix_t, fixes, valid)
    j = 6
    moved = fixes.copy()
    moved[j] += [30.0, -20.0, 5.0]
    b, ub = place_vo_by_gnss(t, vo, has, seg, fix_t, moved, valid)
    # fix j is usable from the first frame at or after its receive time (its valid time's next pose is earlier)
    k = int(np.searchsorted(t, fix_t[j], side="left"))
    assert np.array_equal(ua, ub)
    assert np.array_equal(np.isnan(a[:k]), np.isnan(b[:k]))
    assert np.array_equal(a[:k][~np.isnan(a[:k])], b[:k][~np.isnan(b[:k])])
    assert np.isfinite(a[k - 1, 0, 3])  # earlier frames were placed (by the fixes before j) ...
    assert np.linalg.norm(a[k, :3, 3] - b[k, :3, 3]) > 1.0  # ... and from frame k on the moved fix counts


def test_each_segment_is_placed_by_its_own_fixes_and_gaps_stay_unplaced():
    t, T = _truth()
    vo = _vo_of(T)
    vo2 = _vo_of(T, s=2.0, seed=5)  # after a restart: another frame and scale
    has = np.ones(len(t), bool)
    has[28:31] = False
    seg = np.where(np.arange(len(t)) < 30, 0, 1)
    mixed = np.where((seg == 0)[:, None, None], vo, vo2)
    placed, used = place_vo_by_gnss(t, mixed, has, seg, t[::4], T[::4, :3, 3])
    assert np.all(np.isnan(placed[28:31]))
    # segment 1 starts at frame 31: its first fixes are at frames 32, 36, 40 -> placed from frame 40
    assert np.all(np.isnan(placed[31:40])) and used[40] == 3
    ok = np.isfinite(placed[:, 0, 3])
    assert np.allclose(placed[ok, :3, 3], T[ok, :3, 3], atol=1e-8)


def test_bad_arguments_raise():
    t, T = _truth(10)
    with pytest.raises(InputError, match="align"):
        place_vo_by_gnss(t, T, np.ones(10, bool), np.zeros(10, int), t, T[:, :3, 3], align="se3")
    with pytest.raises(InputError, match="min_fixes"):
        place_vo_by_gnss(t, T, np.ones(10, bool), np.zeros(10, int), t, T[:, :3, 3], min_fixes=2)
    with pytest.raises(InputError, match="fix_enu"):
        place_vo_by_gnss(t, T, np.ones(10, bool), np.zeros(10, int), t, T[:5, :3, 3])
