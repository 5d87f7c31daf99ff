"""The first-map check (:mod:`bslam.dso.first_map`): a VO scale that moves against the true motion."""
import numpy as np
import pytest

from bslam.dso import FrameStatus
from bslam.dso.first_map import FIRST_MAP_FACTOR, check_first_map, local_scales
from bslam.dso.interface import VOResult
from bslam.errors import InputError
from bslam.trajectory import Trajectory

S = FrameStatus


def _truth(n=150, fps=25.0):
    """A camera driving 5 m/s and turning 90 deg over 6 s (a right turn from a street into another)."""
    t = np.arange(n) / fps
    yaw = np.clip(t - 1.0, 0.0, 2.0) / 2.0 * (np.pi / 2)
    v = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros(n)]) * 5.0
    p = np.vstack([[0.0, 0.0, 1.5], [0.0, 0.0, 1.5] + np.cumsum(v[1:] / fps, axis=0)])
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, :3, 3] = p
    return Trajectory(t, T, name="gt")


def _vo(gt, scale_of_t, rng, noise=0.0, status=None):
    """VO poses: the true steps at a time-varying scale, plus white position noise [VO units]."""
    p = gt.T_world_cam[:, :3, 3]
    s = scale_of_t(gt.t_s)
    q = np.vstack([np.zeros(3), np.cumsum(np.diff(p, axis=0) * s[1:, None], axis=0)])
    q = q + noise * rng.standard_normal(q.shape)
    T = gt.T_world_cam.copy()
    T[:, :3, 3] = q
    st = np.zeros(len(gt.t_s), np.int8) if status is None else status
    T[st != S.TRACKED] = np.nan
    return VOResult(gt.t_s, T, st, np.zeros(len(gt.t_s), bool), backend="test")


def test_local_scales_of_a_track_at_one_scale():
    gt = _truth()
    p = gt.T_world_cam[:, :3, 3]
    s, b = local_scales(0.04 * (p - p[0]), p)
    np.testing.assert_allclose(s, 0.04, rtol=1e-12)
    assert len(s) == 4 and b[0, 0] == 0 and b[-1, 1] == len(p) - 1
    with pytest.raises(InputError, match="equal"):
        local_scales(p[:, :2], p)


def test_a_right_map_with_noise_and_drift_passes():
    rng = np.random.default_rng(4)
    gt = _truth()
    # 5 % scale drift over 6 s and 1 cm-equivalent noise: a right map
    r = check_first_map(_vo(gt, lambda t: 0.05 * (1 + 0.05 * t / 6), rng, noise=0.05 * 0.01), gt)
    seg = r.meta["first_map"]["segments"][0]
    assert seg["verdict"] == "right" and seg["ratio"] < 1.06 and r.tracked.all()


@pytest.mark.parametrize("shrink,wrong", [(1.05, False), (1.3, True), (4.3, True)])
def test_a_scale_that_moves_in_the_first_seconds_is_a_wrong_map(shrink, wrong):
    gt = _truth()
    r = check_first_map(_vo(gt, lambda t: 0.11 * shrink ** (-np.minimum(t, 3.2) / 3.2), np.random.default_rng(0)), gt)
    seg = r.meta["first_map"]["segments"][0]
    assert (seg["verdict"] == "wrong") == wrong
    assert seg["ratio"] > 1.0
    if wrong:
        assert (r.status == S.DOUBTFUL).all() and not r.has_pose.any()
        assert "VO units/m" in r.meta["notes"][-1]
    else:
        assert r.tracked.all()


def _two_segments(gt):
    """A VO over ``gt`` (300 frames) lost at frame 100: segment 0 with a steady scale, segment 1 whose scale falls
    x3 in its first 3 s (a wrong first map)."""
    st = np.zeros(300, np.int8)
    st[100] = S.LOST
    seg = np.where(np.arange(300) < 100, 0, 1)
    seg[100] = -1
    r0 = _vo(gt, lambda t: np.where(t < 4.0, 0.05, 0.2 * 3.0 ** (-np.minimum(t - 4.0, 3.0) / 3.0)),
             np.random.default_rng(1), status=st)
    return VOResult(r0.t_s, r0.T_vo_cam, r0.status, r0.is_keyframe, segment=seg, backend="test")


def test_only_the_segment_with_the_wrong_map_is_doubtful():
    gt = _truth(300)
    r = check_first_map(_two_segments(gt), gt)
    verdicts = [s["verdict"] for s in r.meta["first_map"]["segments"]]
    assert verdicts == ["right", "wrong"]
    assert r.tracked[:100].all() and (r.status[101:] == S.DOUBTFUL).all()


def test_no_truth_or_no_motion_is_not_judged():
    gt = _truth()
    vo = _vo(gt, lambda t: 0.05 + 0 * t, np.random.default_rng(2))
    r = check_first_map(vo, None)
    assert "no ground truth" in r.meta["first_map"]["note"] and r.tracked.all()
    still = Trajectory(gt.t_s, np.repeat(np.eye(4)[None], len(gt.t_s), axis=0), name="still")
    r = check_first_map(vo, still)
    assert r.meta["first_map"]["segments"][0]["verdict"].startswith("not judged") and r.tracked.all()
    assert check_first_map(vo, gt, factor=0) is vo
    for bad in (dict(factor=0.9), dict(factor=float("nan")), dict(window_s=0)):
        with pytest.raises(InputError):
            check_first_map(vo, gt, **bad)
    assert FIRST_MAP_FACTOR > 1


def test_a_vo_left_out_by_the_check_makes_its_fusion_results_oracle():
    # the check reads the ground truth: fusion over a VO it pruned is no achievable number, and says so
    from bslam.dso.first_map import oracle_uses
    from bslam.fusion import FusionCase, FusionInputs, run_case
    from bslam.gnss.simulate import GnssConfig, simulate_gnss

    gt = _truth(300)
    r = check_first_map(_two_segments(gt), gt)
    used = oracle_uses(r)
    assert len(used) == 1 and "[1]" in used[0] and "ground truth" in used[0]
    assert oracle_uses(check_first_map(_vo(gt, lambda t: 0.05 + 0 * t, np.random.default_rng(2)), gt)) == []
    fx = simulate_gnss(gt, GnssConfig(period_frames=25, sigma_h_m=1.0, sigma_v_m=1.0), rng=np.random.default_rng(3))
    inp = FusionInputs(t_s=gt.t_s, gnss=fx, T_vo_cam=r.T_vo_cam, vo_valid=r.has_pose, vo_segment=r.segment, gt=gt,
                       vo_oracle=tuple(used))
    with_vo = run_case(FusionCase("v", method="paper_kf", gps="xy", vo="velocity"), inp)
    gnss_only = run_case(FusionCase("g", method="paper_kf", gps="xy", vo="none"), inp)
    assert used[0] in with_vo.meta["oracle"] and used[0] not in gnss_only.meta["oracle"]
