"""ROS 2 exports (rosbag2 via rosbags, MCAP via mcap), read back with the libraries' readers field by field."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap")

from bslam import geometry as geo  # noqa: E402
from bslam.camera import Camera  # noqa: E402
from bslam.datasets.bslam_layout import CAM1_DIR, RIG_FILE, Sequence, write_array, write_rig, write_sequence_header
from bslam.datasets.images import write_frame_png
from bslam.datasets.ros import ros_messages, typestore, write_mcap, write_rosbag2  # noqa: E402
from bslam.gnss import GnssConfig, simulate_gnss, write_gnss_csv  # noqa: E402
from bslam.gnss.geodesy import enu_to_geodetic  # noqa: E402
from bslam.imu import ImuConfig, simulate_imu, write_imu_csv  # noqa: E402
from bslam.trajectory import Trajectory, loop  # noqa: E402

W, H = 32, 24


def make_run(tmp_path, stereo=True, n=6, lens=True):
    """A run folder: sequence/ (cam0 + optional cam1 with a rig), imu/imu.csv, gnss/fixes.csv."""
    run = tmp_path / "run"
    gt = loop([[0, 0], [20, 0], [20, 10], [0, 10]], n_frames=n)
    cam = Camera(W, H, 30.0, 31.0, 16.5, 11.5, *(("radtan", (0.1, -0.05, 0.001, 0.002, 0.0)) if lens else ()))
    seq_dir = run / "sequence"
    write_sequence_header(seq_dir, cam, gt, {})
    rng = np.random.default_rng(0)
    for k in range(n):
        write_frame_png(seq_dir / "frames" / f"{k:06d}.png", rng.integers(0, 255, (H, W), dtype=np.uint8))
        rng_m = rng.uniform(1.0, 30.0, (H, W)).astype(np.float32)
        rng_m[:3] = 0.0  # sky
        write_array(seq_dir / "depth" / f"{k:06d}.npy", rng_m)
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
        old_umask = os.umask(0o022)
        try:
            res = write_mcap(seq_dir, tmp_path / "out.mcap", t0_ns=t0_ns)
        finally:
            os.umask(old_umask)
        assert stat.S_IMODE(os.stat(res["mcap"]).st_mode) == 0o644  # the mode a plain open() gives
        msgs = _read_mcap(res["mcap"])
    by = {}
    for topic, mtype, t, m in msgs:
        by.setdefault(topic, []).append((mtype, t, m))
    assert set(by) == {"/cam0/image_raw", "/cam0/camera_info", "/cam0/depth", "/cam1/image_raw", "/cam1/camera_info",
                       "/imu0", "/gnss/fix", "/ground_truth/pose", "/tf", "/tf_static"}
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
    # depth: REP 118 z-depth in metres, +Inf where there is no surface
    for k, (_, t, m) in enumerate(by["/cam0/depth"]):
        assert t == ns[k] and (m.encoding, m.step, m.is_bigendian) == ("32FC1", W * 4, 0)
        z = np.frombuffer(np.asarray(m.data, dtype=np.uint8).tobytes(), "<f4").reshape(H, W)
        zr = seq.load_depth(k, z=True)
        assert np.all(np.isinf(z[:3])) and np.all(zr[:3] == 0)
        np.testing.assert_array_equal(z[3:], zr[3:])
        r = seq.load_depth(k)[3:]
        assert np.all(z[3:] <= r) and (z[3:] < r).mean() > 0.9  # z-depth, not the stored range (off-axis rays)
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
    assert kids["cam1"].transform.translation.x == pytest.approx(0.12)
    # the IMU's own mounting (not the identity), and a frame for the GNSS fixes (the camera's position)
    for child, T_ref in (("imu0", imu.T_cam_imu), ("gnss", np.eye(4))):
        tr = kids[child].transform
        assert kids[child].header.frame_id == "cam0"
        T = geo.poses_from_translation_quat_xyzw([tr.translation.x, tr.translation.y, tr.translation.z],
                                                 [tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w])
        np.testing.assert_allclose(T.reshape(4, 4), T_ref, atol=1e-12)
    assert np.linalg.norm(imu.T_cam_imu[:3, 3]) > 0.1
    # the tf_static message comes before every message that needs it (the IMU's margin starts 1 s early)
    assert by["/tf_static"][0][1] <= min(t for _, _, t, _ in msgs)
    # time order
    ts_all = [t for _, _, t, _ in msgs]
    assert ts_all == sorted(ts_all)


def test_ros_export_mono_without_sidecars(tmp_path):
    seq_dir, gt, *_ = make_run(tmp_path, stereo=False, n=4)
    topics = {m[0] for m in ros_messages(seq_dir, imu=False, gnss=False)}
    assert topics == {"/cam0/image_raw", "/cam0/camera_info", "/cam0/depth", "/ground_truth/pose", "/tf"}


def test_ros_export_depth_conventions_and_default_epoch(tmp_path):
    from bslam.datasets.common import DEFAULT_T0_NS

    seq_dir, gt, *_ = make_run(tmp_path, stereo=False, n=4)
    seq = Sequence.open(seq_dir)
    msgs = list(ros_messages(seq_dir, imu=False, gnss=False, depth="both"))
    by = {}
    for topic, _, t, m in msgs:
        by.setdefault(topic, []).append((t, m))
    assert len(by["/cam0/depth"]) == len(by["/cam0/range"]) == 4
    for k in range(3):
        for topic, ref in (("/cam0/depth", seq.load_depth(k, z=True)), ("/cam0/range", seq.load_depth(k))):
            m = by[topic][k][1]
            d = np.frombuffer(np.asarray(m.data, dtype=np.uint8).tobytes(), "<f4").reshape(H, W)
            np.testing.assert_array_equal(d[3:], ref[3:])
            assert np.all(np.isinf(d[:3]))
    assert {m[0] for m in ros_messages(seq_dir, imu=False, gnss=False, depth="none")} == {
        "/cam0/image_raw", "/cam0/camera_info", "/ground_truth/pose", "/tf"}
    # stamps start at a realistic epoch by default (tf2 takes a zero stamp for "latest")
    assert by["/cam0/image_raw"][0][0] == DEFAULT_T0_NS + round(gt.t_s[0] * 1e9) and DEFAULT_T0_NS > 10**18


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
    for d in ("x", "y"):  # Kalibr yaml next to the bag, topics as in the bag
        assert "rostopic: /cam0/image_raw" in (tmp_path / d / "camchain.yaml").read_text()
        assert "rostopic: /imu0" in (tmp_path / d / "imu.yaml").read_text()


def _yaml(path):
    from ruamel.yaml import YAML

    return YAML(typ="safe").load(path.read_text())


def test_euroc_export_has_imu0_cam1_and_kalibr_yaml(tmp_path):
    from bslam.datasets.euroc import parse_euroc_sensor_yaml
    from bslam.datasets.registry import export_sequence

    seq_dir, gt, cam, imu, _fixes, T01 = make_run(tmp_path)
    out = tmp_path / "euroc"
    export_sequence(seq_dir, "euroc", out, t0_ns=10**9)
    mav0 = out / "mav0"
    names0 = sorted(p.name for p in (mav0 / "cam0" / "data").iterdir())
    names1 = sorted(p.name for p in (mav0 / "cam1" / "data").iterdir())
    assert names0 == names1 and len(names1) == len(gt)
    # cam1 is exported as cam0 is: frames as stored, the lens in sensor.yaml
    from bslam.datasets.images import read_png

    seq0, seq1 = Sequence.open(seq_dir), Sequence.open(seq_dir / CAM1_DIR)
    np.testing.assert_array_equal(read_png(mav0 / "cam1" / "data" / names1[3]), seq1.load_frame(3))
    # EuRoC's names are the stamps themselves (loaders build "<stamp>.png" from data.csv)
    stamps = [int(r.split(",")[0]) for r in (mav0 / "cam0" / "data.csv").read_text().splitlines()[1:]]
    assert names0 == sorted(f"{x}.png" for x in stamps)
    y0 = parse_euroc_sensor_yaml(mav0 / "cam0" / "sensor.yaml")
    y1 = parse_euroc_sensor_yaml(mav0 / "cam1" / "sensor.yaml")
    T_ci = imu.T_cam_imu  # EuRoC's body frame is the IMU: T_BS = T_imu_cam
    np.testing.assert_allclose(y1["T_BS"], geo.invert(T_ci) @ T01, atol=1e-12)
    np.testing.assert_allclose(y0["T_BS"], geo.invert(T_ci), atol=1e-12)
    assert all(isinstance(v, float) for v in _yaml(mav0 / "cam0" / "sensor.yaml")["T_BS"]["data"])
    assert y1["intrinsics"] == pytest.approx([seq1.camera.fx, seq1.camera.fy, *seq1.camera.K()[:2, 2]])
    assert y1["distortion_model"] == "radial-tangential"
    assert y1["distortion_coefficients"] == pytest.approx(list(cam.distortion[:4]))
    rows = (mav0 / "imu0" / "data.csv").read_text().splitlines()
    assert rows[0].startswith("#timestamp [ns],w_RS_S_x") and len(rows) == len(imu) + 1
    a = np.array([[float(v) for v in r.split(",")] for r in rows[1:]])
    np.testing.assert_array_equal(a[:, 0].astype(np.int64), 10**9 + np.round(imu.t_s * 1e9).astype(np.int64))
    np.testing.assert_allclose(a[:, 1:4], imu.gyro_radps, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(a[:, 4:7], imu.accel_mps2, rtol=1e-11)
    # ground truth: the body's (the IMU's) pose, and the IMU's true biases at the frame times (200 of the margin
    # samples before the first frame, then every 8th)
    gt_rows = (mav0 / "state_groundtruth_estimate0" / "data.csv").read_text().splitlines()[1:]
    g = np.array([[float(v) for v in r.split(",")] for r in gt_rows])
    T_wi = gt.T_world_cam @ T_ci
    np.testing.assert_allclose(g[:, 1:4], T_wi[:, :3, 3], atol=1e-8)
    q_wxyz = geo.translation_quat_xyzw_from_poses(T_wi)[1][:, [3, 0, 1, 2]]
    np.testing.assert_allclose(np.abs(np.sum(g[:, 4:8] * q_wxyz, axis=1)), 1.0, atol=1e-8)
    np.testing.assert_allclose(g[:, 11:14], imu.gyro_bias_radps[200::8][: len(gt)], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(g[:, 14:17], imu.accel_bias_mps2[200::8][: len(gt)], rtol=1e-9, atol=1e-15)
    yi = _yaml(mav0 / "imu0" / "sensor.yaml")
    assert yi["sensor_type"] == "imu" and yi["rate_hz"] == pytest.approx(200.0)
    assert yi["gyroscope_noise_density"] == pytest.approx(1.6968e-4)
    assert yi["accelerometer_random_walk"] == pytest.approx(3.0e-3)
    # Kalibr camchain: intrinsics, lens, chain extrinsic, IMU extrinsics (IMU body = cam0)
    cc = _yaml(out / "camchain.yaml")
    K = seq0.camera.K()
    assert cc["cam0"]["intrinsics"] == pytest.approx([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    assert cc["cam0"]["resolution"] == [seq0.camera.width, seq0.camera.height]
    assert cc["cam0"]["distortion_model"] == "radtan" and cc["cam1"]["rostopic"] == "/cam1/image_raw"
    assert cc["cam1"]["distortion_coeffs"] == pytest.approx(list(cam.distortion[:4]))  # frames as stored
    np.testing.assert_allclose(cc["cam0"]["T_cam_imu"], T_ci, atol=1e-12)
    np.testing.assert_allclose(cc["cam1"]["T_cn_cnm1"], geo.invert(T01), atol=1e-12)
    np.testing.assert_allclose(cc["cam1"]["T_cam_imu"], geo.invert(T01) @ T_ci, atol=1e-12)
    assert cc["cam0"]["cam_overlaps"] == [1] and cc["cam1"]["cam_overlaps"] == [0]
    assert cc["cam0"]["timeshift_cam_imu"] == 0.0 and isinstance(cc["cam1"]["timeshift_cam_imu"], float)
    assert all(isinstance(v, float) for row in cc["cam0"]["T_cam_imu"] for v in row)  # 1.0, not 1
    assert all(isinstance(v, float) for v in cc["cam0"]["intrinsics"])
    ki = _yaml(out / "imu.yaml")
    assert ki["rostopic"] == "/imu0" and ki["update_rate"] == pytest.approx(200.0)
    assert ki["gyroscope_random_walk"] == pytest.approx(1.9393e-5)


def test_kitti_export_has_image_1_and_p1(tmp_path):
    from bslam.datasets.registry import export_sequence

    seq_dir, gt, cam, *_ = make_run(tmp_path, lens=False)
    out = tmp_path / "kitti"
    export_sequence(seq_dir, "kitti", out, name="07")
    sdir = out / "sequences" / "07"
    assert len(list((sdir / "image_1").iterdir())) == len(gt)
    P = {ln.split(":")[0]: np.array(ln.split(":")[1].split(), float).reshape(3, 4)
         for ln in (sdir / "calib.txt").read_text().splitlines() if ln.startswith("P")}
    np.testing.assert_allclose(P["P0"], np.hstack([cam.K(), np.zeros((3, 1))]))
    # KITTI's convention: P1 = K [I | (-B, 0, 0)]; a point at depth z has disparity fx B / z
    assert P["P1"][0, 3] == pytest.approx(-cam.fx * 0.12)
    X = np.array([0.4, -0.2, 5.0, 1.0])
    u0 = (P["P0"] @ X)[:2] / (P["P0"] @ X)[2]
    u1 = (P["P1"] @ X)[:2] / (P["P1"] @ X)[2]
    assert u0[0] - u1[0] == pytest.approx(cam.fx * 0.12 / 5.0) and u0[1] == pytest.approx(u1[1])
    assert (out / "camchain.yaml").exists() and (out / "imu.yaml").exists()
