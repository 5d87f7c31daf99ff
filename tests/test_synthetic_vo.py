"""Synthetic VO: the documented similarity, drift and noise model, checked against ground truth."""

import math

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.dso.interface import FrameStatus, vo_to_world
from bslam.errors import InputError
from bslam.fusion import synthetic_vo, synthetic_vo_result
from bslam.trajectory import loop


@pytest.fixture(scope="module")
def gt():
    return loop([[0, 0], [40, 0], [40, 30], [0, 30]], n_frames=600, pitch_deg=-5.0)


def test_noise_free_is_exact_similarity(gt):
    T, truth = synthetic_vo(gt, scale=0.5)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-12)  # VO frame = first camera frame
    W = vo_to_world(T, gt.T_world_cam[0], scale=1 / 0.5)
    np.testing.assert_allclose(W, gt.T_world_cam, atol=1e-10)
    np.testing.assert_allclose(truth["scale"], 0.5)


def test_yaw_and_offset_recovered_by_umeyama(gt):
    Toff = geo.make_pose(geo.rotation_about_axis([1, 2, 3], 0.3), [0.5, -1.0, 2.0])
    T, truth = synthetic_vo(gt, scale=0.25, yaw_deg=7.0, T_offset=Toff)
    sim = geo.umeyama(T[:, :3, 3], gt.positions)
    assert sim.scale == pytest.approx(1 / 0.25, rel=1e-10)
    np.testing.assert_allclose(sim.R, truth["T_world_vo"][:3, :3], atol=1e-10)
    # the heading error relative to the first camera frame is the yaw about world Z
    R_err = sim.R @ Toff[:3, :3].T @ gt.T_world_cam[0, :3, :3].T  # R_world_vo = Rz R_w0 R_off
    np.testing.assert_allclose(R_err, geo.rotation_about_axis([0, 0, 1], math.radians(7.0)), atol=1e-10)


def test_scale_drift_follows_exponential_law(gt):
    rate = 0.01
    T, truth = synthetic_vo(gt, scale=0.5, scale_drift_per_m=rate)
    d_vo = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    d_w = np.linalg.norm(np.diff(gt.positions, axis=0), axis=1)
    ell = np.concatenate([[0], np.cumsum(d_w)])
    mid = 0.5 * (ell[1:] + ell[:-1])
    np.testing.assert_allclose(d_vo / d_w, 0.5 * np.exp(rate * mid), rtol=1e-10)
    np.testing.assert_allclose(truth["scale"], 0.5 * np.exp(rate * ell), rtol=1e-12)


def test_noise_statistics_and_determinism(gt):
    kw = dict(scale=0.5, noise_pos_m=0.05, noise_rot_deg=0.5)
    T1, tr = synthetic_vo(gt, rng=np.random.default_rng(3), **kw)
    T2, _ = synthetic_vo(gt, rng=np.random.default_rng(3), **kw)
    assert T1.tobytes() == T2.tobytes()
    err_m = (T1[:, :3, 3] - tr["T_vo_cam_clean"][:, :3, 3]) / 0.5
    n = err_m.size
    # sample variance of n N(0, s^2) values: (n-1) var / s^2 ~ chi2(n-1); 99.9 % bounds
    from scipy.stats import chi2

    v = np.var(err_m, ddof=0) * n / 0.05**2
    assert chi2.ppf(0.0005, n) < v < chi2.ppf(0.9995, n)
    ang = geo.rotation_angle_deg(np.einsum("nji,njk->nik", tr["T_vo_cam_clean"][:, :3, :3], T1[:, :3, :3]))
    # |v| of a 3-D Gaussian with sigma 0.5 deg: E|v|^2 = 3 sigma^2
    assert np.mean(ang**2) == pytest.approx(3 * 0.25, rel=0.15)


def test_invalid_frames_and_result(gt):
    res, truth = synthetic_vo_result(gt, scale=0.5, invalid_frames=[0, 1, 100])
    assert res.status[0] == FrameStatus.NOT_INITIALISED and res.status[100] == FrameStatus.LOST
    assert np.isnan(res.T_vo_cam[100]).all() and truth["valid"].sum() == len(gt) - 3
    with pytest.raises(InputError):
        synthetic_vo(gt, noise_pos_m=0.1)  # no rng
    with pytest.raises(InputError):
        synthetic_vo(gt, scale=-1.0)


def test_log_scale_random_walk_over_distance(gt):
    """walk_log_scale_per_sqrt_m: log s_k - log s_0 is a random walk with variance sigma^2 * path length, the
    increments keep the local scale; without it the draws (and bytes) are those of before it existed."""
    sig = 0.02
    L = None
    ends = []
    for seed in range(300):
        T, truth = synthetic_vo(gt, scale=0.5, walk_log_scale_per_sqrt_m=sig, rng=np.random.default_rng(seed))
        ends.append(math.log(truth["scale"][-1] / 0.5))
        L = truth["path_length_m"][-1]
    assert np.var(ends) == pytest.approx(sig**2 * L, rel=0.2)
    assert abs(np.mean(ends)) < 3 * sig * math.sqrt(L / 300)
    # the VO increments are the ground truth's at the local (midpoint) scale
    d_vo = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    d_gt = np.linalg.norm(np.diff(gt.positions, axis=0), axis=1)
    s_mid = np.sqrt(truth["scale"][1:] * truth["scale"][:-1])
    np.testing.assert_allclose(d_vo / d_gt, s_mid, rtol=1e-9)
    a, _ = synthetic_vo(gt, scale=0.5, noise_pos_m=0.01, rng=np.random.default_rng(3))
    b, _ = synthetic_vo(gt, scale=0.5, noise_pos_m=0.01, walk_log_scale_per_sqrt_m=0.0, rng=np.random.default_rng(3))
    assert a.tobytes() == b.tobytes()
