"""Evaluation metrics against hand-computed values on constructed trajectories."""

import math

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.errors import InputError, TimestampError
from bslam.eval import (
    associate,
    ate,
    chi2_summary,
    cumulative_rmse,
    error_stats,
    format_table,
    monte_carlo_rmse,
    nees,
    rmse_per_axis,
    rpe,
)
from bslam.trajectory import Trajectory


def _traj(p, R=None, t=None, name=""):
    p = np.asarray(p, dtype=float)
    n = len(p)
    R = np.repeat(np.eye(3)[None], n, 0) if R is None else R
    t = np.arange(n) * 0.04 if t is None else t
    return Trajectory(t, geo.make_pose(R, p), name=name)


def _curve(n=60, seed=0):
    """A non-planar wiggly path with varying orientation (so every alignment is well posed)."""
    s = np.linspace(0, 2 * np.pi, n)
    p = np.stack([10 * np.cos(s), 6 * np.sin(s), 1.5 + 0.8 * np.sin(3 * s)], axis=1)
    R = geo.rotation_about_axis([0, 0, 1], s) @ geo.rotation_about_axis([1, 0, 0], 0.1 * np.sin(2 * s))
    return _traj(p, R)


def test_ate_none_constant_offset_hand_values():
    ref = _curve()
    est = Trajectory(ref.t_s, geo.make_pose(ref.rotations, ref.positions + [1.0, 2.0, 2.0]))
    r = ate(ref, est, align="none")
    np.testing.assert_allclose(r.trans_error, 3.0, atol=1e-12)
    assert r.trans.rmse == pytest.approx(3.0)
    np.testing.assert_allclose(r.rmse_xyz, [1.0, 2.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(r.rot_error_deg, 0.0, atol=1e-6)
    # a translation-only offset is removed by SE(3) alignment
    r2 = ate(ref, est, align="se3")
    assert r2.trans.rmse < 1e-9
    np.testing.assert_allclose(r2.alignment.t, [-1.0, -2.0, -2.0], atol=1e-9)


def test_ate_hand_computed_statistics():
    ref = _traj(np.stack([np.arange(5.0), np.zeros(5), np.zeros(5)], 1))
    dy = np.array([0.0, 1.0, 0.0, -1.0, 2.0])
    est = _traj(np.stack([np.arange(5.0), dy, np.zeros(5)], 1))
    r = ate(ref, est, align="none")
    assert r.trans.rmse == pytest.approx(np.sqrt(6 / 5))
    assert r.trans.mean == pytest.approx(0.8)
    assert r.trans.median == pytest.approx(1.0)
    assert r.trans.max == pytest.approx(2.0)
    assert r.trans.min == pytest.approx(0.0)
    np.testing.assert_allclose(r.errors_xyz[:, 1], dy)
    np.testing.assert_allclose(r.rmse_xyz, [0.0, np.sqrt(6 / 5), 0.0], atol=1e-12)


def test_ate_se3_and_sim3_recover_known_transforms():
    ref = _curve()
    R = geo.rotation_about_axis([0.3, -0.5, 0.8], 0.7)
    t = np.array([5.0, -3.0, 2.0])
    s = 0.5
    S_true = geo.Similarity(s, R, t)  # est = S_true(ref)
    est = Trajectory(ref.t_s, S_true.apply_poses(ref.T_world_cam))
    # sim3 removes everything; the fitted alignment is the inverse similarity
    r = ate(ref, est, align="sim3")
    assert r.trans.rmse < 1e-9
    assert r.rot.max < 1e-5
    assert r.alignment.scale == pytest.approx(1 / s, rel=1e-12)
    np.testing.assert_allclose(r.alignment.R, R.T, atol=1e-12)
    np.testing.assert_allclose(r.alignment.t, -(1 / s) * R.T @ t, atol=1e-9)
    # SE(3) cannot undo the scale: residual is (1-s)/... > 0, and none leaves the full error
    assert ate(ref, est, align="se3").trans.rmse > 1.0
    rig = Trajectory(ref.t_s, geo.Similarity(1.0, R, t).apply_poses(ref.T_world_cam))
    assert ate(ref, rig, align="se3").trans.rmse < 1e-9
    assert ate(ref, rig, align="none").trans.rmse > 1.0


def test_ate_posyaw_removes_yaw_but_not_roll():
    ref = _curve()
    yaw = geo.Similarity(1.0, geo.rotation_about_axis([0, 0, 1], 0.9), [3.0, 4.0, -1.0])
    est = Trajectory(ref.t_s, yaw.apply_poses(ref.T_world_cam))
    r = ate(ref, est, align="posyaw")
    assert r.trans.rmse < 1e-9
    assert np.degrees(np.arctan2(r.alignment.R[1, 0], r.alignment.R[0, 0])) == pytest.approx(-np.degrees(0.9))
    roll = geo.Similarity(1.0, geo.rotation_about_axis([1, 0, 0], 0.3), [0.0, 0.0, 0.0])
    est2 = Trajectory(ref.t_s, roll.apply_poses(ref.T_world_cam))
    assert ate(ref, est2, align="posyaw").trans.rmse > 0.1
    assert ate(ref, est2, align="se3").trans.rmse < 1e-9
    # posyaw-scale also removes a scale
    ys = geo.Similarity(2.0, yaw.R, yaw.t)
    est3 = Trajectory(ref.t_s, ys.apply_poses(ref.T_world_cam))
    assert ate(ref, est3, align="posyaw-scale").trans.rmse < 1e-9


def test_ate_alignment_on_first_frames_only():
    ref = _curve(n=80)
    p = ref.positions.copy()
    p[40:] += [0.0, 0.0, 5.0]  # the second half jumps up 5 m
    est = Trajectory(ref.t_s, geo.make_pose(ref.rotations, p))
    r = ate(ref, est, align="se3", n_align=40)
    np.testing.assert_allclose(r.trans_error[:40], 0.0, atol=1e-9)
    np.testing.assert_allclose(r.trans_error[40:], 5.0, atol=1e-9)


def test_ate_interpolates_reference_at_estimate_times():
    ref = _traj([[0.0, 0, 0], [2.0, 0, 0], [4.0, 0, 0]], t=np.array([0.0, 1.0, 2.0]))
    est = _traj([[1.0, 0.5, 0], [3.0, 0, 0], [9.0, 0, 0]], t=np.array([0.5, 1.5, 2.5]))
    r = ate(ref, est, align="none")
    # the estimate at 2.5 s is outside the reference and is dropped; the others interpolate
    np.testing.assert_allclose(r.t_s, [0.5, 1.5])
    np.testing.assert_allclose(r.trans_error, [0.5, 0.0], atol=1e-12)
    # without interpolation, association within 10 ms finds no pair
    with pytest.raises(TimestampError):
        ate(ref, est, align="none", interpolate=False)


def test_associate_nearest_one_to_one():
    i, j = associate([0.0, 1.0, 2.0, 3.0], [0.004, 1.5, 2.001, 2.002], max_dt_s=0.01)
    np.testing.assert_array_equal(i, [0, 2])
    np.testing.assert_array_equal(j, [0, 2])
    with pytest.raises(TimestampError):
        associate([0.0, 2.0, 1.0], [0.0])


def test_rpe_frames_scale_and_rotation():
    n = 20
    ref = _traj(np.stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)], 1))
    est = _traj(np.stack([2.0 * np.arange(n), np.zeros(n), np.zeros(n)], 1))
    r = rpe(ref, est, delta=1, unit="frames")
    assert len(r.pairs) == n - 1
    np.testing.assert_allclose(r.trans_error, 1.0, atol=1e-12)  # 2 m step vs 1 m step
    r3 = rpe(ref, est, delta=3, unit="frames")
    np.testing.assert_allclose(r3.trans_error, 3.0, atol=1e-12)
    rs = rpe(ref, est, delta=1, unit="frames", scale="sim3")
    assert rs.scale == pytest.approx(0.5)
    assert rs.trans.max < 1e-9
    # an extra yaw of 2 degrees per frame: rotation error 2 deg per 1-frame pair
    yaw = geo.rotation_about_axis([0, 0, 1], np.radians(2.0) * np.arange(n))
    est_r = _traj(ref.positions, R=yaw)
    rr_ = rpe(ref, est_r, delta=1)
    np.testing.assert_allclose(rr_.rot_error_deg, 2.0, atol=1e-9)
    np.testing.assert_allclose(rpe(ref, est_r, delta=5).rot_error_deg, 10.0, atol=1e-9)


def test_rpe_per_metres_pairs_and_percent():
    n = 41
    x = 0.5 * np.arange(n)  # 0.5 m per frame
    ref = _traj(np.stack([x, np.zeros(n), np.zeros(n)], 1))
    est = _traj(np.stack([1.1 * x, np.zeros(n), np.zeros(n)], 1))  # 10 % too long
    r = rpe(ref, est, delta=2.0, unit="m")
    np.testing.assert_array_equal(r.pairs[:, 1] - r.pairs[:, 0], 4)
    assert len(r.pairs) == n - 4
    np.testing.assert_allclose(r.trans_error, 0.2, atol=1e-12)
    np.testing.assert_allclose(r.trans_error_pct, 10.0, atol=1e-9)
    with pytest.raises(InputError, match="no pose pair"):
        rpe(ref, est, delta=100.0, unit="m")
    with pytest.raises(InputError, match="unit"):
        rpe(ref, est, delta=1, unit="seconds")


def test_rmse_curves_hand_values():
    err = np.array([[3.0, 0.0, 4.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(rmse_per_axis(err), [np.sqrt(5), 0.0, np.sqrt(8)])
    np.testing.assert_allclose(cumulative_rmse(err), [[3, 0, 4], [np.sqrt(5), 0, np.sqrt(8)]])
    runs = np.array([[[1.0, 2.0, 0.0]], [[-1.0, 0.0, 0.0]], [[1.0, -2.0, 3.0]]])  # (M=3, N=1, 3)
    np.testing.assert_allclose(monte_carlo_rmse(runs), [[1.0, np.sqrt(8 / 3), np.sqrt(3)]])
    st = error_stats([3.0, 4.0, np.nan])
    assert st.n == 2 and st.rmse == pytest.approx(np.sqrt(12.5))


def test_nees_and_chi2_bounds():
    assert nees([1.0, 0.0], np.diag([4.0, 1.0])) == pytest.approx(0.25)
    assert nees([2.0, 1.0], np.diag([4.0, 1.0])) == pytest.approx(2.0)
    rng = np.random.default_rng(1)
    P = np.array([[2.0, 0.3], [0.3, 0.5]])
    L = np.linalg.cholesky(P)
    e = rng.standard_normal((50, 200, 2)) @ L.T  # 50 runs x 200 frames, consistent errors
    v = nees(e, np.broadcast_to(P, (50, 200, 2, 2)))
    s = chi2_summary(v, dof=2)
    assert s.inside and s.lower < 2.0 < s.upper
    assert s.frac_frames_inside > 0.85
    # an over-confident filter (true errors twice as large) is flagged
    s2 = chi2_summary(nees(2 * e, np.broadcast_to(P, (50, 200, 2, 2))), dof=2)
    assert not s2.inside and s2.mean > s2.upper
    with pytest.raises(InputError):
        nees([1.0, 0.0], np.eye(3))


def test_bad_alignment_name_and_table():
    ref = _curve(10)
    with pytest.raises(InputError, match="unknown alignment"):
        ate(ref, ref, align="affine")
    t = format_table([{"case": "gps", "rmse": 1.23456, "n": 3}, {"case": "vo-velocity", "rmse": float("nan")}],
                     [("case", "case"), ("rmse", "RMSE [m]"), ("n", "n")])
    lines = t.splitlines()
    assert lines[0].split() == ["case", "RMSE", "[m]", "n"]
    assert "1.235" in lines[2] and lines[3].rstrip().endswith("-")


def test_consistency_verdict_is_monte_carlo_per_frame_not_single_run_mean():
    # consistent but strongly autocorrelated errors (AR(1), rho = 0.995, unit marginal variance)
    rng = np.random.default_rng(5)
    M, N, rho = 60, 400, 0.995
    w = rng.standard_normal((M, N, 2))
    e = np.empty_like(w)
    e[:, 0] = w[:, 0]
    for k in range(1, N):
        e[:, k] = rho * e[:, k - 1] + math.sqrt(1 - rho**2) * w[:, k]
    v = nees(e, np.broadcast_to(np.eye(2), (M, N, 2, 2)))
    singles = [chi2_summary(v[r], dof=2) for r in range(M)]
    # the single-run "mean inside" test treats autocorrelated frames as independent: often wrong
    assert np.mean([s.inside for s in singles]) < 0.6
    assert all(s.verdict is None for s in singles)  # no verdict from one run
    s = chi2_summary(v, dof=2)
    assert s.verdict is True and s.n_runs == M
    assert chi2_summary(nees(1.5 * e, np.broadcast_to(np.eye(2), (M, N, 2, 2))), dof=2).verdict is False


def test_chi2_summary_says_which_way_a_failed_test_fails():
    rng = np.random.default_rng(5)
    e = rng.standard_normal((40, 200, 3))
    ok = chi2_summary(np.sum(e**2, axis=-1), dof=3)
    assert ok.verdict and ok.direction is None
    wide = chi2_summary(np.sum((0.5 * e) ** 2, axis=-1), dof=3)  # covariance 4x the errors' -> NEES / 4
    assert wide.verdict is False and wide.direction == "conservative" and wide.frac_frames_below > 0.9
    tight = chi2_summary(np.sum((2.0 * e) ** 2, axis=-1), dof=3)
    assert tight.verdict is False and tight.direction == "overconfident" and tight.frac_frames_above > 0.9
    assert tight.as_dict()["direction"] == "overconfident"


def test_consistency_verdict_bounds_each_frame_by_its_count_of_finite_runs():
    """Exact chi-square(3) data with 25 of 50 runs NaN on every frame (a different half per frame): each frame's
    average is over 25 values, so its bounds are those of 25 values; judged against 50-run bounds it failed."""
    from bslam.eval import chi2_frame_bounds, chi2_mean_bounds

    rng = np.random.default_rng(11)
    M, N, dof = 50, 400, 3
    v = rng.chisquare(dof, (M, N))
    for k in range(N):
        v[rng.permutation(M)[:25], k] = np.nan
    s = chi2_summary(v, dof=dof)
    assert s.n_runs == M and s.verdict is True
    assert 0.92 <= s.frac_frames_inside <= 0.98
    mean, lo, hi, count = chi2_frame_bounds(v, dof)
    assert np.all(count == 25)
    assert np.allclose(lo, chi2_mean_bounds(dof, 25)[0]) and np.allclose(hi, chi2_mean_bounds(dof, 25)[1])
    # mixed counts: a frame with all 50 runs keeps the 50-run bounds, a frame with none has no bounds
    v2 = v.copy()
    v2[:, 0] = rng.chisquare(dof, M)
    v2[:, 1] = np.nan
    mean2, lo2, hi2, count2 = chi2_frame_bounds(v2, dof)
    assert count2[0] == 50 and lo2[0] == pytest.approx(chi2_mean_bounds(dof, 50)[0])
    assert count2[1] == 0 and np.isnan(mean2[1]) and np.isnan(lo2[1])
    assert chi2_summary(v2, dof=dof).verdict is True


def test_binomial_interval_is_clopper_pearson():
    """Exact interval of a rate (issue 29: wrong first maps of upstream DSO over repeated runs): the closed forms at the
    ends (0 of n: upper 1 - (a/2)^(1/n); n of n: lower (a/2)^(1/n)), its coverage, and clear errors for bad counts."""
    from bslam.eval import binomial_interval

    a = 0.05
    assert binomial_interval(0, 12) == (0.0, pytest.approx(1 - (a / 2) ** (1 / 12)))
    assert binomial_interval(12, 12) == (pytest.approx((a / 2) ** (1 / 12)), 1.0)
    lo, hi = binomial_interval(7, 12)
    assert lo == pytest.approx(0.27667, abs=1e-4) and hi == pytest.approx(0.84835, abs=1e-4)
    assert binomial_interval(1, 2, 0.5)[0] < binomial_interval(1, 2, 0.5)[1]
    # coverage: for rates over (0, 1) the interval holds the true rate in >= 95 % of repeats (exact sum)
    from scipy.stats import binom
    n = 10
    ints = [binomial_interval(k, n) for k in range(n + 1)]
    for p in np.linspace(0.01, 0.99, 41):
        cover = sum(binom.pmf(k, n, p) for k, (lo, hi) in enumerate(ints) if lo <= p <= hi)
        assert cover >= 0.95 - 1e-12, p
    for bad in ((3, 2), (-1, 2), (0, 0), (1.5, 3)):
        with pytest.raises(InputError, match="binomial_interval"):
            binomial_interval(*bad)
    with pytest.raises(InputError, match="confidence"):
        binomial_interval(1, 2, 1.0)
