"""Round trip of every dataset format against the known truth: written by its writer, read back, compared.

Each test writes a small sequence whose times, poses, camera and pixels are known, reads the written files back
(with bslam's reader where bslam reads the format: bslam, tum-mono, euroc, kitti; with the ROS libraries' own
readers for rosbag2 / mcap and a YAML parser for Kalibr's files) and checks that the same times, poses, camera and
pixels come back, to the precision the format prints (``%.9f``: 5e-10). A reader and a writer that agree on a
wrong convention (a pixel-centre shift, a transposed or inverted pose, a flipped axis) move a value by far more
than these tolerances, so each test fails for it.
"""

from __future__ import annotations

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.datasets import detect_layout, export_sequence, open_sequence
from bslam.datasets.bslam_layout import CAM1_DIR, RIG_FILE, Sequence, write_rig, write_sequence_header
from bslam.datasets.images import read_png, write_frame_png
from bslam.datasets.kitti import KITTI_T_WORLD_CAM0
from bslam.datasets.lens import rectified_camera
from bslam.datasets.tum_mono import read_pcalib
from bslam.fsutil import atomic_write_text
from bslam.imu import ImuConfig, simulate_imu, write_imu_csv
from bslam.trajectory import Trajectory

N = 6
W, H = 48, 32
#: intrinsics that 9 significant digits (camera.txt) and 13 (calib.txt) carry exactly
PINHOLE = Camera(W, H, 40.25, 41.5, 24.25, 15.75)
RADTAN = Camera(W, H, 40.25, 41.5, 24.25, 15.75, "radtan", (-0.125, 0.03125, 0.001, -0.002, 0.0))
T_S = 2.000123457 + 0.04 * np.arange(N)  # nine decimals: a writer printing fewer is caught
EXPOSURE_MS = np.array([10.0, 12.5, 8.0, 20.0, 9.25, 11.0])
#: camera 1 of the stereo rig in camera 0's frame: 12 cm right, turned 2 degrees about y
T01 = geo.make_pose(geo.rotation_from_rotvec([0.0, np.deg2rad(2.0), 0.0]), [0.12, 0.0, 0.0])


def _poses(first=None) -> np.ndarray:
    """Six camera poses turning about all three axes while moving; ``first``: move them so pose 0 is ``first``."""
    T = np.array([geo.make_pose(geo.rotation_from_rotvec([0.3 + 0.05 * k, -0.2 + 0.04 * k, 1.1 - 0.03 * k]),
                                [1.0 + 0.5 * k, -2.0 + 0.1 * k * k, 1.5 + 0.02 * k]) for k in range(N)])
    return T if first is None else first @ geo.invert(T[0]) @ T


def _frames(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (N, H, W), dtype=np.uint8)


def make_run(tmp_path, cam=PINHOLE, T=None, photometric=True, stereo=False, imu=False) -> Sequence:
    """A run folder ``run/`` with a bslam sequence ``run/sequence`` (and ``run/imu/imu.csv`` with ``imu``)."""
    root = tmp_path / "run" / "sequence"
    T = _poses() if T is None else T
    write_sequence_header(root, cam, Trajectory(T_S, T, name="gt"), {"test": "round trip"}, exposure_ms=EXPOSURE_MS)
    for k, img in enumerate(_frames(1)):
        write_frame_png(root / "frames" / f"{k:06d}.png", img)
    if photometric:
        g = 255.0 * (np.arange(256) / 255.0) ** 2.2
        atomic_write_text(root / "pcalib.txt", " ".join(f"{v:.6f}" for v in g) + "\n")
        write_frame_png(root / "vignette.png", (np.linspace(0.6, 1.0, W * H).reshape(H, W) * 65535).astype(np.uint16))
    if stereo:
        write_rig(root / RIG_FILE, T01)
        write_sequence_header(root / CAM1_DIR, cam, Trajectory(T_S, T @ T01, name="gt1"), {}, exposure_ms=EXPOSURE_MS)
        for k, img in enumerate(_frames(2)):
            write_frame_png(root / CAM1_DIR / "frames" / f"{k:06d}.png", img)
    if imu:
        cfg = ImuConfig(rate_hz=100.0, margin_s=0.0, time_offset_s=0.0025)
        write_imu_csv(tmp_path / "run" / "imu" / "imu.csv",
                      simulate_imu(Trajectory(T_S, T), cfg, rng=np.random.default_rng(3)))
    return Sequence.open(root)


def _same_frames(back: Sequence, frames: np.ndarray) -> None:
    assert len(back) == len(frames)
    for k in range(len(frames)):
        np.testing.assert_array_equal(back.load_frame(k), frames[k])


def _same_poses(T_back, T, atol=1e-8) -> None:
    np.testing.assert_allclose(np.asarray(T_back), np.asarray(T), rtol=0, atol=atol)


# ----------------------------------------------------------------------------- bslam's own layout

def test_bslam_layout_round_trip(tmp_path):
    seq = make_run(tmp_path, stereo=True)
    back = open_sequence(seq.root)
    assert detect_layout(seq.root) == "bslam"
    assert back.ids == [f"{k:06d}" for k in range(N)]
    np.testing.assert_allclose(back.t_s, T_S, rtol=0, atol=5e-10)  # times.txt: %.9f
    np.testing.assert_allclose(back.exposure_ms, EXPOSURE_MS, rtol=0, atol=5e-7)  # %.6f
    assert back.camera == PINHOLE  # camera.json: exact
    _same_poses(back.ground_truth.T_world_cam, _poses())  # ground_truth.tum: %.9f
    _same_frames(back, _frames(1))
    assert back.pcalib_path == seq.root / "pcalib.txt" and back.vignette_path == seq.root / "vignette.png"
    np.testing.assert_array_equal(back.T_cam0_cam1, T01)  # rig.json: exact
    cam1 = back.camera_sequence(1)
    _same_frames(cam1, _frames(2))
    _same_poses(cam1.ground_truth.T_world_cam, _poses() @ T01)


def test_bslam_layout_through_a_lens_reads_undistorted_or_as_stored(tmp_path):
    seq = make_run(tmp_path, cam=RADTAN)
    stored = open_sequence(seq.root, keep_lens=True)
    assert stored.camera == RADTAN and stored.frames_as_stored
    _same_frames(stored, _frames(1))
    rect = open_sequence(seq.root)
    assert rect.camera == rectified_camera(RADTAN, "crop", W, H) and rect.camera.is_pinhole
    assert rect.meta["dataset"]["lens"] == RADTAN.to_dict()
    assert not np.array_equal(rect.load_frame(0), _frames(1)[0])  # undistorted, not the stored pixels


# ----------------------------------------------------------------------------- TUM-mono / DSO

@pytest.mark.parametrize("images", ["folder", "zip"])
def test_tum_mono_round_trip(tmp_path, images):
    seq = make_run(tmp_path)
    paths = export_sequence(seq, "tum-mono", tmp_path / "tm", images=images)
    assert detect_layout(tmp_path / "tm") == "tum-mono"
    back = open_sequence(tmp_path / "tm")
    np.testing.assert_allclose(back.t_s, T_S, rtol=0, atol=5e-10)
    np.testing.assert_allclose(back.exposure_ms, EXPOSURE_MS, rtol=0, atol=5e-7)
    assert back.camera == PINHOLE  # camera.txt holds cx - 0.5 (DSO's pixel centres); read back + 0.5
    _same_poses(back.ground_truth.T_world_cam, _poses())
    _same_frames(back, _frames(1))
    np.testing.assert_allclose(read_pcalib(back.pcalib_path), 255.0 * (np.arange(256) / 255.0) ** 2.2, rtol=0,
                               atol=5e-7)
    assert back.vignette_path.read_bytes() == (seq.root / "vignette.png").read_bytes()
    assert paths["camera"].read_text().splitlines()[0] == "Pinhole 40.25 41.5 23.75 15.25 0"


def test_tum_mono_round_trip_of_a_lens(tmp_path):
    seq = make_run(tmp_path, cam=RADTAN, photometric=False)
    export_sequence(seq, "tum-mono", tmp_path / "tm")
    stored = open_sequence(tmp_path / "tm", keep_lens=True)
    assert stored.camera == RADTAN  # RadTan line with crop, read back as the same lens
    _same_frames(stored, _frames(1))
    rect, rect_bslam = open_sequence(tmp_path / "tm"), open_sequence(seq.root)
    assert rect.camera == rect_bslam.camera  # both readers undistort onto the same pinhole camera...
    for k in range(N):
        np.testing.assert_array_equal(rect.load_frame(k), rect_bslam.load_frame(k))  # ... with the same pixels


@pytest.mark.parametrize("size, window", [((1226, 370), (5, 1, 1216, 368)), ((640, 480), (0, 0, 640, 480))])
def test_tum_mono_camera_txt_names_the_window_upstream_dso_takes(tmp_path, size, window):
    """KITTI's 1226x370 crashes upstream DSO (its pyramid); the export keeps every pixel and asks DSO, in lines 3-4,
    for the window ``dso_output_crop`` picks: the pinhole camera of that window (DSO crops at whole pixels), and
    reading the export back gives that camera and exactly those pixels. A size DSO takes stays ``none``."""
    from bslam.datasets.tum_mono import dso_camera_txt, parse_dso_camera_txt

    Wk, Hk = size
    cam = Camera(Wk, Hk, 707.0912, 707.0912, 601.8873, 183.1104)
    root = tmp_path / "run" / "sequence"
    write_sequence_header(root, cam, Trajectory(T_S[:2], _poses()[:2], name="gt"), {})
    frames = np.random.default_rng(5).integers(0, 256, (2, Hk, Wk), dtype=np.uint8)
    for k, img in enumerate(frames):
        write_frame_png(root / "frames" / f"{k:06d}.png", img)
    paths = export_sequence(Sequence.open(root), "tum-mono", tmp_path / "tm")
    lines = paths["camera"].read_text().splitlines()
    x0, y0, w, h = window
    assert lines[1] == f"{Wk} {Hk}" and lines[3] == f"{w} {h}"
    assert lines[2] == ("none" if window == (0, 0, Wk, Hk) else lines[2])
    lens, out = parse_dso_camera_txt(paths["camera"])
    assert lens == cam
    want = cam.cropped(x0, y0, w, h)
    np.testing.assert_allclose([out.width, out.height, out.fx, out.fy, out.cx, out.cy],
                               [want.width, want.height, want.fx, want.fy, want.cx, want.cy], rtol=0, atol=1e-6)
    back = open_sequence(tmp_path / "tm")
    for k in range(2):
        np.testing.assert_array_equal(back.load_frame(k), frames[k][y0:y0 + h, x0:x0 + w])
    # a lens: DSO rectifies ("crop") onto the window's size
    rt = Camera(Wk, Hk, 707.0912, 707.0912, 601.8873, 183.1104, "radtan", (-0.1, 0.01, 0.0, 0.0, 0.0))
    assert dso_camera_txt(rt).splitlines()[2:] == ["crop", f"{w} {h}"]


# ----------------------------------------------------------------------------- EuRoC

@pytest.mark.parametrize("t0_ns", [0, None])
def test_euroc_round_trip(tmp_path, t0_ns):
    seq = make_run(tmp_path)
    export_sequence(seq, "euroc", tmp_path / "e", imu=False, **({} if t0_ns is None else {"t0_ns": t0_ns}))
    assert detect_layout(tmp_path / "e") == "euroc"
    back = open_sequence(tmp_path / "e")
    from bslam.datasets.common import DEFAULT_T0_NS

    t0 = DEFAULT_T0_NS if t0_ns is None else t0_ns
    ns = t0 + np.round(T_S * 1e9).astype(np.int64)
    assert back.ids == [str(x) for x in ns]  # the stamps are the names
    np.testing.assert_allclose(back.t_s, ns / 1e9, rtol=0, atol=0)
    np.testing.assert_allclose(back.t_s - t0 / 1e9, T_S, rtol=0, atol=1e-6 if t0 else 1e-12)
    assert back.camera == PINHOLE  # sensor.yaml: cu = cx - 0.5, YAML floats (exact)
    _same_poses(back.ground_truth.T_world_cam, _poses(), atol=5e-9)  # data.csv: %.9f
    assert back.exposure_ms is None  # EuRoC has no exposure column
    _same_frames(back, _frames(1))


def test_euroc_round_trip_with_the_imu_as_body(tmp_path):
    """With an IMU the body is the IMU: ``T_BS = T_imu_cam`` and the ground truth is the IMU's pose; the reader's
    ``T_world_body @ T_BS`` must give the camera's poses back."""
    seq = make_run(tmp_path, imu=True, stereo=True)
    export_sequence(seq, "euroc", tmp_path / "e", t0_ns=0)
    from bslam.datasets.euroc import parse_euroc_sensor_yaml
    from bslam.imu import read_imu_csv

    imu = read_imu_csv(tmp_path / "run" / "imu" / "imu.csv")
    T_c0_imu = imu.T_cam_imu
    assert not np.allclose(T_c0_imu, np.eye(4))  # a real mounting, or the test would not see a mix-up
    y0 = parse_euroc_sensor_yaml(tmp_path / "e" / "mav0" / "cam0" / "sensor.yaml")
    y1 = parse_euroc_sensor_yaml(tmp_path / "e" / "mav0" / "cam1" / "sensor.yaml")
    _same_poses(y0["T_BS"], geo.invert(T_c0_imu), atol=1e-15)
    _same_poses(y1["T_BS"], geo.invert(T_c0_imu) @ T01, atol=1e-15)
    back = open_sequence(tmp_path / "e")
    _same_poses(back.ground_truth.T_world_cam, _poses(), atol=5e-9)
    rows = np.loadtxt(tmp_path / "e" / "mav0" / "imu0" / "data.csv", delimiter=",", comments="#", dtype=np.float64)
    stamps = np.loadtxt(tmp_path / "e" / "mav0" / "imu0" / "data.csv", delimiter=",", comments="#", usecols=0,
                        dtype=np.int64)
    np.testing.assert_array_equal(stamps, np.round(imu.t_s * 1e9).astype(np.int64))
    np.testing.assert_array_equal(rows[:, 1:4], imu.gyro_radps)  # YAML floats: exact
    np.testing.assert_array_equal(rows[:, 4:7], imu.accel_mps2)


# ----------------------------------------------------------------------------- KITTI

def test_kitti_round_trip_keeps_the_relative_motion_in_the_levelled_world(tmp_path):
    seq = make_run(tmp_path)
    export_sequence(seq, "kitti", tmp_path / "k", name="05", imu=False)
    assert detect_layout(tmp_path / "k") == "kitti"
    back = open_sequence(tmp_path / "k")
    np.testing.assert_allclose(back.t_s, T_S, rtol=1e-9, atol=0)  # times.txt: %.9e
    assert back.camera == PINHOLE  # P0: cx - 0.5, %.12e
    _same_frames(back, _frames(1))
    T, T_back = _poses(), back.ground_truth.T_world_cam
    _same_poses(T_back[0], KITTI_T_WORLD_CAM0)  # the first camera: at the origin, levelled
    _same_poses(geo.invert(T_back[0]) @ T_back, geo.invert(T[0]) @ T)  # the same motion relative to it


def test_kitti_round_trip_of_a_level_start_gives_the_poses_back(tmp_path):
    """A car whose camera starts at the origin looking along world +X, level (its down axis world -Z): KITTI's
    frame (the first camera's) levelled back into bslam's world is bslam's world, so every pose comes back."""
    first = geo.make_pose(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.0, 0.0, 0.0])
    T = _poses(first)
    seq = make_run(tmp_path, T=T)
    export_sequence(seq, "kitti", tmp_path / "k", imu=False)
    back = open_sequence(tmp_path / "k")
    _same_poses(back.ground_truth.T_world_cam, T)


def test_kitti_stereo_projection_holds_the_rig(tmp_path):
    seq = make_run(tmp_path, stereo=True)
    export_sequence(seq, "kitti", tmp_path / "k", imu=False)
    lines = dict(ln.split(":", 1) for ln in (tmp_path / "k" / "sequences" / "00" / "calib.txt").read_text().splitlines())
    P0, P1 = (np.array(lines[k].split(), dtype=np.float64).reshape(3, 4) for k in ("P0", "P1"))
    K = PINHOLE.K()
    np.testing.assert_allclose(P0, np.hstack([K, np.zeros((3, 1))]), rtol=0, atol=1e-12)
    Rt = np.linalg.solve(K, P1)  # P1 = K [R | t] of T_cam1_cam0
    _same_poses(Rt, geo.invert(T01)[:3], atol=1e-12)
    back = Sequence.open(tmp_path / "run" / "sequence")  # (image_1 holds camera 1's frames)
    for k in range(N):
        np.testing.assert_array_equal(read_png(tmp_path / "k" / "sequences" / "00" / "image_1" / f"{k:06d}.png"),
                                      back.camera_sequence(1).load_frame(k))


# ----------------------------------------------------------------------------- ROS 2 (rosbag2, MCAP)

def _ros_messages(fmt: str, out) -> list:
    """``(topic, t_ns, message)`` of an export, read with the ROS libraries (bslam writes these, reads none)."""
    from bslam.datasets.ros import typestore

    ts = typestore()
    msgs = []
    if fmt == "rosbag2":
        from rosbags.rosbag2 import Reader

        with Reader(out / "rosbag2") as r:
            for conn, t, raw in r.messages():
                msgs.append((conn.topic, t, ts.deserialize_cdr(raw, conn.msgtype)))
    else:
        from mcap.reader import make_reader

        with open(out / "sequence.mcap", "rb") as f:
            for schema, channel, m in make_reader(f).iter_messages():
                msgs.append((channel.topic, m.log_time, ts.deserialize_cdr(m.data, schema.name)))
    return msgs


@pytest.mark.parametrize("fmt", ["rosbag2", "mcap"])
def test_ros_round_trip(tmp_path, fmt):
    pytest.importorskip("rosbags")
    pytest.importorskip("mcap")
    seq = make_run(tmp_path, cam=RADTAN, imu=True)
    t0 = 1_700_000_000_000_000_000
    export_sequence(seq, fmt, tmp_path / "r", t0_ns=t0, gnss=False)
    msgs = _ros_messages(fmt, tmp_path / "r")
    ns = t0 + np.round(T_S * 1e9).astype(np.int64)

    def on(topic):
        return [(t, m) for tp, t, m in msgs if tp == topic]

    images = on("/cam0/image_raw")
    assert [t for t, _ in images] == list(ns)
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in images] == list(ns)
    for k, (_, m) in enumerate(images):  # frames as stored (the lens is in CameraInfo)
        assert m.encoding == "mono8" and (m.width, m.height) == (W, H)
        np.testing.assert_array_equal(np.asarray(m.data).reshape(H, W), _frames(1)[k])
    for _, m in on("/cam0/camera_info"):
        np.testing.assert_array_equal(np.asarray(m.k).reshape(3, 3), RADTAN.K())  # float64: exact
        assert m.distortion_model == "plumb_bob"
        np.testing.assert_array_equal(m.d, RADTAN.distortion)
    poses = on("/ground_truth/pose")
    assert [t for t, _ in poses] == list(ns)
    p = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in poses])
    q = np.array([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w]
                  for _, m in poses])
    # float64 in the messages: the sequence's poses (which hold _poses() to ground_truth.tum's %.9f) exactly
    _same_poses(geo.poses_from_translation_quat_xyzw(p, q), seq.ground_truth.T_world_cam, atol=1e-12)
    (_, static), = on("/tf_static")
    (tr,) = [x for x in static.transforms if x.child_frame_id == "imu0"]
    assert tr.header.frame_id == "cam0"
    t, r = tr.transform.translation, tr.transform.rotation
    from bslam.imu import read_imu_csv

    T_ci = geo.poses_from_translation_quat_xyzw(np.array([[t.x, t.y, t.z]]), np.array([[r.x, r.y, r.z, r.w]]))[0]
    _same_poses(T_ci, read_imu_csv(tmp_path / "run" / "imu" / "imu.csv").T_cam_imu, atol=1e-12)


# ----------------------------------------------------------------------------- Kalibr

def test_kalibr_round_trip(tmp_path):
    yaml = pytest.importorskip("yaml")
    seq = make_run(tmp_path, cam=RADTAN, stereo=True, imu=True)
    export_sequence(seq, "euroc", tmp_path / "k")  # camchain.yaml + imu.yaml at OUT/
    from bslam.imu import read_imu_csv

    imu = read_imu_csv(tmp_path / "run" / "imu" / "imu.csv")
    chain = yaml.safe_load((tmp_path / "k" / "camchain.yaml").read_text())
    for name in ("cam0", "cam1"):
        c = chain[name]
        assert c["intrinsics"] == [40.25, 41.5, 23.75, 15.25]  # OpenCV pixel centres: cx - 0.5
        assert c["distortion_model"] == "radtan" and c["distortion_coeffs"] == list(RADTAN.distortion[:4])
        assert c["resolution"] == [W, H] and c["timeshift_cam_imu"] == 0.0025
    _same_poses(np.array(chain["cam0"]["T_cam_imu"]), imu.T_cam_imu, atol=0)
    _same_poses(np.array(chain["cam1"]["T_cn_cnm1"]), geo.invert(T01), atol=1e-15)  # cam0 -> cam1
    _same_poses(np.array(chain["cam1"]["T_cam_imu"]), geo.invert(T01) @ imu.T_cam_imu, atol=1e-15)
    noise = yaml.safe_load((tmp_path / "k" / "imu.yaml").read_text())
    cfg = imu.meta["config"]
    assert noise["gyroscope_noise_density"] == float(np.max(cfg["gyro_noise_density"]))
    assert noise["accelerometer_random_walk"] == float(np.max(cfg["accel_random_walk"]))
    assert noise["update_rate"] == imu.rate_hz and noise["rostopic"] == "/imu0"  # (the rate the samples show)


def test_a_writer_given_a_folder_of_another_layout_says_to_open_it_first(tmp_path):
    """Writers open a folder as bslam's layout (they do not import the registry); export_sequence opens any."""
    from bslam.datasets.euroc import write_euroc
    from bslam.errors import FileFormatError

    seq = make_run(tmp_path)
    export_sequence(seq, "tum-mono", tmp_path / "tm")
    with pytest.raises(FileFormatError, match="open_sequence"):
        write_euroc(tmp_path / "tm", tmp_path / "e1")
    export_sequence(tmp_path / "tm", "euroc", tmp_path / "e2", t0_ns=0, imu=False)  # any layout
    _same_poses(open_sequence(tmp_path / "e2").ground_truth.T_world_cam, _poses(), atol=5e-9)
