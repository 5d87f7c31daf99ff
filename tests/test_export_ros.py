"""ROS 2 exports (rosbag2 via rosbags, MCAP via mcap), read back with the libraries' readers field by field."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap")

from bslam import geometry as geo  # noqa: E402
from bslam.camera import Camera  # noqa: E402
from bslam.dso.export_ros import ros_messages, typestore, write_mcap, write_rosbag2  # noqa: E402
from bslam.gnss import GnssConfig, simulate_gnss, write_gnss_csv  # noqa: E402
from bslam.gnss.geodesy import enu_to_geodetic  # noqa: E402
from bslam.imu import ImuConfig, simulate_imu, write_imu_csv  # noqa: E402
from bslam.sequence import CAM1_DIR, RIG_FILE, Sequence, write_frame_png, write_rig, write_sequence_header  # noqa: E402
from bslam.trajectory import Trajectory, loop  # noqa: E402

W, H = 32, 24


def make_run(tmp_path, stereo=True, n=6):
    """A run folder: sequence/ (cam0 + optional cam1 with a rig), imu/imu.csv, gnss/fixes.csv."""
    run = tmp_path / "run"
    gt = loop([[0, 0], [20, 0], [20, 10], [0, 10]], n_frames=n)
    cam = Camera(W, H, 30.0, 31.0, 16.5, 11.5, "radtan", (0.1, -0.05, 0.001, 0.002, 0.0))
    seq_dir = run / "sequence"
    write_sequence_header(seq_dir, cam, gt, {})
    rng = np.random.default_rng(0)
    for k in range(n):
        write_frame_png(seq_dir / "frames" / f"{k:06d}.png", rng.integers(0, 255, (H, W), dtype=np.uint8))
    T01 = geo.make_pose(np.eye(3), [0.12, 0.0, 0.0])
    if stereo:
        write_rig(seq_dir / RIG_FILE, T01)
        gt1 = Trajectory(gt.t_s, gt.T_world_cam @ T01)
        write_sequence_header(seq_dir / CAM1_DIR, cam, gt1, {})
        for k in range(n):
            write_frame_png(seq_dir / CAM1_DIR / "frames" / f"{k:06d}.png", np.full((H, W), k, np.uint8))
    imu = simulate_imu(gt, ImuConfig(), rng=np.random.default_rng(1))
    write_imu_csv(run / "imu" / "imu.csv", imu)
    fixes = simulate_gnss(gt, GnssConfig(period_frames=2), rng=np.random.default_rng(2))
    write_gnss_csv(run / "gnss" / "fixes.csv", fixes)
    return seq_dir, gt, cam, imu, fixes, T01


def _read_rosbag2(path):
    from rosbags.rosbag2 import Reader

    ts = typestore()
    out = []
    with Reader(path) as r:
        for conn, t, raw in r.messages():
            out.append((conn.topic, conn.msgtype, t, ts.deserialize_cdr(raw, conn.msgtype)))
    return out


def _read_mcap(path):
    from mcap.reader import make_reader

    ts = typestore()
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            out.append((channel.topic, schema.name, message.log_time, ts.deserialize_cdr(message.data, schema.name)))
    return out


@pytest.mark.parametrize("fmt", ["rosbag2", "mcap"])
def test_ros_export_field_by_field(tmp_path, fmt):
    seq_dir, gt, cam, imu, fixes, T01 = make_run(tmp_path)
    t0_ns = 1_700_000_000_000_000_000
    if fmt == "rosbag2":
        res = write_rosbag2(seq_dir, tmp_path / "bag", t0_ns=t0_ns)
        msgs = _read_rosbag2(res["rosbag2"])
    else:
        res = write_mcap(seq_dir, tmp_path / "out.mcap", t0_ns=t0_ns)
        msgs = _read_mcap(res["mcap"])
    by = {}
    for topic, mtype, t, m in msgs:
        by.setdefault(topic, []).append((mtype, t, m))
    assert set(by) == {"/cam0/image_raw", "/cam0/camera_info", "/cam1/image_raw", "/cam1/camera_info", "/imu0",
                       "/gnss/fix", "/ground_truth/pose", "/tf", "/tf_static"}
    n = len(gt)
    ns = t0_ns + np.round(gt.t_s * 1e9).astype(np.int64)
    seq = Sequence.open(seq_dir)
    # images: exact pixels, stamps, encoding
    for cam_name, s in (("cam0", seq), ("cam1", seq.camera_sequence(1))):
        imgs = by[f"/{cam_name}/image_raw"]
        assert len(imgs) == n
        for k, (mtype, t, m) in enumerate(imgs):
            assert mtype == "sensor_msgs/msg/Image" and t == ns[k]
            assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == ns[k] and m.header.frame_id == cam_name
            assert (m.width, m.height, m.encoding, m.step) == (W, H, "mono8", W)
            np.testing.assert_array_equal(np.asarray(m.data).reshape(H, W), s.load_frame(k))
    info0 = by["/cam0/camera_info"][0][2]
    np.testing.assert_allclose(np.asarray(info0.k).reshape(3, 3), cam.K())
    assert info0.distortion_model == "plumb_bob"
    np.testing.assert_allclose(info0.d, cam.distortion)
    info1 = by["/cam1/camera_info"][0][2]
    P1 = np.asarray(info1.p).reshape(3, 4)
    assert P1[0, 3] == pytest.approx(-cam.fx * 0.12)  # ROS stereo: Tx = -fx * baseline
    # IMU: every sample, values and covariances
    im = by["/imu0"]
    assert len(im) == len(imu)
    ins = t0_ns + np.round(imu.t_s * 1e9).astype(np.int64)
    g = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for _, _, m in im])
    a = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for _, _, m in im])
    np.testing.assert_allclose(g, imu.gyro_radps, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(a, imu.accel_mps2, rtol=1e-10)
    np.testing.assert_array_equal([t for _, t, _ in im], ins)
    m0 = im[0][2]
    assert m0.orientation_covariance[0] == -1.0 and m0.header.frame_id == "imu0"
    assert m0.angular_velocity_covariance[0] == pytest.approx(1.6968e-4**2 * 200.0)
    # GNSS: geodetic fix and the full covariance
    fx = by["/gnss/fix"]
    assert len(fx) == len(fixes)
    lat, lon, h = enu_to_geodetic(fixes.enu, fixes.origin)
    for k, (_, t, m) in enumerate(fx):
        assert t == t0_ns + round(fixes.t_s[k] * 1e9)
        assert (m.latitude, m.longitude) == pytest.approx((lat[k], lon[k]), abs=1e-9)
        assert m.altitude == pytest.approx(h[k], abs=1e-4)
        np.testing.assert_allclose(np.asarray(m.position_covariance).reshape(3, 3), fixes.cov[k], rtol=1e-8)
        assert m.position_covariance_type == 3 and m.status.status == 0
    # ground truth pose and TF
    for k, ((_, _, p), (_, _, tf)) in enumerate(zip(by["/ground_truth/pose"], by["/tf"])):
        q = [p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w]
        T = geo.poses_from_translation_quat_xyzw([p.pose.position.x, p.pose.position.y, p.pose.position.z], q)
        np.testing.assert_allclose(T.reshape(4, 4), gt.T_world_cam[k], atol=1e-8)
        (tr,) = tf.transforms
        assert (tr.header.frame_id, tr.child_frame_id) == ("world", "cam0")
        assert tr.transform.translation.x == pytest.approx(gt.positions[k, 0])
    (_, _, st), = by["/tf_static"]
    kids = {tr.child_frame_id: tr for tr in st.transforms}
    assert kids["cam1"].transform.translation.x == pytest.approx(0.12) and kids["imu0"].transform.rotation.w == 1.0
    # time order
    ts_all = [t for _, _, t, _ in msgs]
    assert ts_all == sorted(ts_all)


def test_ros_export_mono_without_sidecars(tmp_path):
    seq_dir, gt, *_ = make_run(tmp_path, stereo=False, n=4)
    topics = {m[0] for m in ros_messages(seq_dir, imu=False, gnss=False)}
    assert topics == {"/cam0/image_raw", "/cam0/camera_info", "/ground_truth/pose", "/tf", "/tf_static"}


def test_cli_export_rosbag2_and_mcap(tmp_path, capsys):
    from bslam.cli import main

    seq_dir, gt, _cam, imu, fixes, _ = make_run(tmp_path, stereo=False, n=4)
    assert main(["export", str(seq_dir), "--format", "rosbag2", "--out", str(tmp_path / "x")]) == 0
    msgs = _read_rosbag2(tmp_path / "x" / "rosbag2")
    counts = {}
    for topic, *_ in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    assert counts["/imu0"] == len(imu) and counts["/gnss/fix"] == len(fixes) and counts["/cam0/image_raw"] == 4
    assert main(["export", str(seq_dir), "--format", "mcap", "--out", str(tmp_path / "y"),
                 "--imu", str(tmp_path / "run" / "imu" / "imu.csv")]) == 0
    assert len(_read_mcap(tmp_path / "y" / "sequence.mcap")) == len(msgs)
