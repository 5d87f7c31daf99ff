"""World frames of datasets' ground truth: KITTI's first-camera poses are levelled into bslam's Z-up world."""

from __future__ import annotations

import numpy as np

from bslam.datasets import open_sequence
from bslam.datasets.images import write_frame_png
from bslam.datasets.kitti import KITTI_T_WORLD_CAM0
from bslam.gnss import GnssConfig, simulate_gnss
from bslam.imu import ImuConfig, simulate_imu


def _kitti_folder(root, n=60, fps=10.0, speed=8.0, turn_deg=90.0):
    """A KITTI odometry layout of a level car: camera 0 drives forward (its z) at ``speed`` and turns left
    (towards its -x, about its up axis -y) by ``turn_deg`` over the sequence; poses in the first camera's frame."""
    sdir = root / "sequences" / "05"
    (sdir / "image_0").mkdir(parents=True)
    for k in range(n):
        write_frame_png(sdir / "image_0" / f"{k:06d}.png", np.full((6, 8), 100, dtype=np.uint8))
    (sdir / "times.txt").write_text("".join(f"{k / fps:.6e}\n" for k in range(n)))
    (sdir / "calib.txt").write_text("P0: 7.0 0 3.5 0 0 7.0 2.5 0 0 0 1 0\n")
    th = np.radians(turn_deg) * np.arange(n) / (n - 1)
    fwd = np.stack([-np.sin(th), np.zeros(n), np.cos(th)], axis=1)  # left turn: forward swings to -x
    right = np.stack([np.cos(th), np.zeros(n), np.sin(th)], axis=1)
    down = np.tile([0.0, 1.0, 0.0], (n, 1))
    R = np.stack([right, down, fwd], axis=2)  # columns: camera axes in the first camera's frame
    p = np.zeros((n, 3))
    p[1:] = np.cumsum(0.5 * (fwd[1:] + fwd[:-1]) * speed / fps, axis=0)
    (root / "poses").mkdir()
    T = np.concatenate([R, p[:, :, None]], axis=2)  # (n,3,4)
    (root / "poses" / "05.txt").write_text("".join(" ".join(f"{v:.9e}" for v in row.ravel()) + "\n" for row in T))
    return root


def test_kitti_ground_truth_is_levelled_into_the_z_up_world(tmp_path):
    seq = open_sequence(_kitti_folder(tmp_path / "kitti"))
    gt = seq.ground_truth
    np.testing.assert_allclose(gt.T_world_cam[0], KITTI_T_WORLD_CAM0, atol=1e-9)
    R = gt.rotations
    # the car drives on the ground plane: heights constant, forward axes horizontal, up axes (-y) along +Z
    np.testing.assert_allclose(gt.positions[:, 2], 0.0, atol=1e-9)
    np.testing.assert_allclose(R[:, 2, 2], 0.0, atol=1e-9)
    np.testing.assert_allclose(-R[:, :, 1], np.tile([0.0, 0.0, 1.0], (len(gt), 1)), atol=1e-9)
    # it starts along +X and its left turn is a turn about +Z: it ends heading +Y
    np.testing.assert_allclose(R[0, :, 2], [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(R[-1, :, 2], [0.0, 1.0, 0.0], atol=1e-6)
    assert gt.positions[-1, 0] > 10 and gt.positions[-1, 1] > 10

    # a level car's ideal IMU mounted at the camera measures +9.81 m/s^2 up: along the camera's -y, i.e. world +Z
    at_camera = ImuConfig().ideal().replace(T_cam_imu=tuple(np.eye(4).ravel()), margin_s=0.0)
    imu = simulate_imu(gt, at_camera, rng=np.random.default_rng(0))
    Rb = gt.at(imu.t_s)[:, :3, :3]
    f_world = np.einsum("nij,nj->ni", Rb, imu.accel_mps2)
    mid = slice(len(f_world) // 4, 3 * len(f_world) // 4)  # away from the spline's ends
    np.testing.assert_allclose(f_world[mid, 2], 9.81, atol=0.05)
    np.testing.assert_allclose(imu.accel_mps2[mid, 1], -9.81, atol=0.05)

    # GNSS's vertical sigma lands on world z (the car's up), not on its driving direction
    fx = simulate_gnss(gt, GnssConfig(sigma_h_m=0.05, sigma_v_m=3.0), rng=np.random.default_rng(1))
    e = fx.enu - gt.positions[fx.frame]
    assert np.std(e[:, 2]) > 2.0 and np.std(e[:, 0]) < 0.1 and np.std(e[:, 1]) < 0.1
