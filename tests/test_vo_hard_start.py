"""The built-in VO on hard starts (issue 27 item 5): a right turn from a standstill initialises within 10 frames;
a camera that only turns says exactly why it cannot; a standstill before the start is not DOUBTFUL.

Before: the bootstrap waited until nearly every corner lay within 50 baselines and the median corner's parallax
reached 0.6 deg. Starting from rest the baseline is tiny for many frames (0.2 m after 10 frames at 2.5 m/s^2) while
the far corners dominate the median: it initialised at frame 14 here, at frame 21 on a rendered city_loop start
(0.88 m), and never within 70 frames after a 40-frame standstill.
"""

from __future__ import annotations

import numpy as np
import pytest

from bslam.camera import Camera
from bslam.dso.builtin import DSO, DSOSettings
from bslam.dso.builtin import synthetic as S
from bslam.dso.builtin.bootstrap import Bootstrap, rotation_only
from bslam.dso.interface import FrameStatus, VOResult, flag_doubtful_poses
from bslam.geometry import make_pose, rotation_from_rotvec, umeyama

FPS = 25.0


def _standstill_turn(n, acc=3.0, radius=6.0, n_static=0):
    """Poses of a car that starts from rest (``n_static`` frames still) and accelerates at ``acc`` [m/s^2] through a
    right turn of ``radius`` [m] (CV world: x right, y down, z forward at the start)."""
    tau = np.maximum(np.arange(n) / FPS - n_static / FPS, 0.0)
    th = 0.5 * acc * tau**2 / radius
    return np.stack([make_pose(rotation_from_rotvec([0.0, a, 0.0]), [radius * (1 - np.cos(a)), 0.0,
                                                                      radius * np.sin(a)]) for a in th])


@pytest.fixture(scope="module")
def cam():
    return Camera.from_fov(320, 240, 70.0)


@pytest.fixture(scope="module")
def world():
    return S.street_world(np.random.default_rng(3))


def _run(cam, imgs):
    dso = DSO(cam, DSOSettings.preset("default"))
    outs = [dso.track(img, k / FPS) for k, img in enumerate(imgs)]
    return dso, outs


def test_a_right_turn_from_a_standstill_initialises_within_10_frames(cam, world):
    """3 m/s^2 from rest through a 6 m right turn: 0.24 m and 2.3 deg by frame 10 (old code: frame 14)."""
    P = _standstill_turn(14)
    imgs = S.render_sequence_arrays(cam, P, world, noise_sigma=1.0, rng=np.random.default_rng(1))
    dso, outs = _run(cam, imgs)
    first = next(k for k, o in enumerate(outs) if o.status == FrameStatus.TRACKED)
    assert first <= 10, dso.init_why
    # the frames before are backfilled, and every pose is right: ATE after Sim(3) under 1 % of the 0.34 m path
    res = dso.result()
    assert res.tracked.all(), res.summary()
    p = res.T_vo_cam[:, :3, 3]
    sim = umeyama(p, P[:, :3, 3], with_scale=True)
    err = np.linalg.norm(sim.apply_points(p) - P[:, :3, 3], axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.01 * np.linalg.norm(P[-1, :3, 3]), err
    assert "no parallax" not in dso.init_why


def test_a_camera_that_only_turns_says_why_it_cannot_initialise(cam, world):
    """A camera turning on the spot (1 deg per frame) has no parallax: no depth, so no first map; the VO says so
    with the rotation it measured (old code: 'cheirality: only 0 of 0 inliers ...')."""
    n = 12
    P = np.stack([make_pose(rotation_from_rotvec([0.0, np.radians(k), 0.0]), [0.0, 0.0, 0.0]) for k in range(n)])
    imgs = S.render_sequence_arrays(cam, P, world, noise_sigma=1.0, rng=np.random.default_rng(1))
    dso, outs = _run(cam, imgs)
    assert all(o.status == FrameStatus.NOT_INITIALISED for o in outs)
    why = dso.result().meta["init_failure"]
    assert why.startswith("no parallax: a pure rotation of ") and "so no depth can be triangulated" in why
    assert abs(float(why.split("rotation of ")[1].split(" deg")[0]) - (n - 1)) < 0.1, why


def _corners(rng, n, z_lo, z_hi, K, W, H, v_lo=10.0):
    u, v = rng.uniform(10, W - 10, n), rng.uniform(v_lo, H - 10, n)
    z = np.exp(rng.uniform(np.log(z_lo), np.log(z_hi), n))
    return np.c_[(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z]


def _tracks(seed, K, W=320, H=240, step_m=0.2, yaw_deg=2.0, noise_px=0.2):
    """Corner tracks of a slow start: 120 road corners 2-8 m ahead in the image's lowest third, 400 corners 20-200 m
    away anywhere."""
    rng = np.random.default_rng(seed)
    X = np.vstack([_corners(rng, 120, 2.0, 8.0, K, W, H, v_lo=2 * H / 3), _corners(rng, 400, 20.0, 200.0, K, W, H)])
    R = rotation_from_rotvec([0.0, np.radians(yaw_deg), 0.0]).T  # cam0 -> cam1 of a camera turning right
    t = -R @ np.array([0.0, 0.0, step_m])
    q = X @ R.T + t
    a = X[:, :2] / X[:, 2:3] @ np.diag([K[0, 0], K[1, 1]]) + K[:2, 2]
    b = q[:, :2] / q[:, 2:3] @ np.diag([K[0, 0], K[1, 1]]) + K[:2, 2]
    return a + rng.normal(0, noise_px, a.shape), b + rng.normal(0, noise_px, b.shape), R, t


def test_the_road_corners_decide_from_init_wide_after_frames_on():
    """A 0.2 m baseline: the median corner (far) sees ~0.1 deg, the road's corners over 1 deg; the near-corner test
    initialises from frame ``init_wide_after_frames`` on, with the true motion, and is off with ``init_wide_corners=0``
    (the median test alone, the old rule, refuses it)."""
    K = np.array([[228.5, 0.0, 160.0], [0.0, 228.5, 120.0], [0.0, 0.0, 1.0]])
    s = DSOSettings()
    for seed in range(3):
        a, b, R, t = _tracks(seed, K)
        boot = Bootstrap(K, s)
        assert boot._two_view(a, b, frames=s.init_wide_after_frames - 1) is None
        assert "too little parallax" in boot.why and f"from init_wide_after_frames = {s.init_wide_after_frames}" \
            in boot.why and "waiting for a longer baseline" in boot.why
        assert Bootstrap(K, s.replace(init_wide_corners=0))._two_view(a, b, frames=20) is None
        res = boot._two_view(a, b, frames=s.init_wide_after_frames)
        assert res is not None, boot.why
        t_est = res.T_k0[:3, 3] / np.linalg.norm(res.T_k0[:3, 3])
        assert np.degrees(np.arccos(np.clip(t_est @ (t / np.linalg.norm(t)), -1, 1))) < 5.0
        dR = res.T_k0[:3, :3] @ R.T
        assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.1
        assert np.all(res.rho0 > 0) and res.parallax_deg < s.init_min_parallax_deg


def test_rotation_only_recovers_a_pure_rotation_and_leaves_the_parallax():
    K = np.array([[228.5, 0.0, 160.0], [0.0, 228.5, 120.0], [0.0, 0.0, 1.0]])
    a, b, R, _ = _tracks(5, K, step_m=0.0, yaw_deg=4.0, noise_px=0.0)
    R_est, res = rotation_only(K, a, b)
    np.testing.assert_allclose(R_est, R, atol=1e-9)
    assert res.max() < 1e-6
    a, b, _, _ = _tracks(5, K, step_m=0.3, yaw_deg=4.0, noise_px=0.0)
    assert np.quantile(rotation_only(K, a, b)[1], 0.9) > 1.0  # the road corners' parallax


@pytest.mark.parametrize("jitter_m, n", [(1e-3, 70), (1e-5, 70), (1e-5, 56)])
def test_a_standstill_before_the_start_is_not_doubtful(jitter_m, n):
    """40 still frames (VO jitter 1 mm, as on a rendered city_loop start, or 0.01 mm), then a start at 2.5 m/s^2
    (30 frames, or 16: a bootstrap that restarted during a long standstill).
    The still frames' steps are as small as their jitter, so only the segment's own jitter tells noise from a gross
    error (the old floor flagged still frames at 1 mm); at the start the fit bends from still to moving frames, which
    the moving side's steps measure (the median over both sides flagged the start at 0.01 mm, then every still frame
    as the flagged ones' neighbours reached across the start). A still frame 2 cm off is still flagged."""
    P = _standstill_turn(n, acc=2.5, n_static=40)
    p = P[:, :3, 3] + np.random.default_rng(4).normal(0.0, jitter_m, (n, 3))
    T = np.stack([make_pose(P[k, :3, :3], p[k]) for k in range(n)])
    res = VOResult(np.arange(n) / FPS, T, np.zeros(n, np.int8), np.zeros(n, bool), backend="test")
    assert not flag_doubtful_poses(res).doubtful.any(), flag_doubtful_poses(res).meta["doubtful"]
    T[20, :3, 3] += [0.02, 0.0, 0.0]
    bad = flag_doubtful_poses(VOResult(res.t_s, T, res.status, res.is_keyframe, backend="test"))
    assert np.flatnonzero(bad.doubtful).tolist() == [20]


def test_a_standstill_longer_than_a_bootstrap_attempt_keeps_its_poses(cam, world):
    """70 still frames, then a start at 3 m/s^2: the bootstrap gives up after ``init_max_frames`` (60) still frames
    and starts again; once the map exists the frames of the attempt given up are tracked against its first keyframe
    too (before: the first 61 frames stayed NOT_INITIALISED), and every pose is right (ATE after Sim(3) under 1 % of the
    path; the still frames where the start is)."""
    n_static, n = 70, 86
    P = _standstill_turn(n, n_static=n_static)
    small = Camera.from_fov(192, 144, 70.0)
    imgs = S.render_sequence_arrays(small, P, world, noise_sigma=1.0, rng=np.random.default_rng(6))
    dso, outs = _run(small, imgs)
    res = dso.result()
    assert res.tracked.all(), (np.flatnonzero(~res.tracked).tolist(), dso.init_why)
    assert dso.s.init_max_frames < n_static
    p = res.T_vo_cam[:, :3, 3]
    sim = umeyama(p, P[:, :3, 3], with_scale=True)
    err = np.linalg.norm(sim.apply_points(p) - P[:, :3, 3], axis=1)
    L = np.linalg.norm(P[-1, :3, 3] - P[0, :3, 3])
    assert np.sqrt(np.mean(err**2)) < 0.01 * L, (np.sqrt(np.mean(err**2)), L)
    assert err[:n_static].max() < 0.01 * L
