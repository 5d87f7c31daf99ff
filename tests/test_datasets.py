"""Dataset readers (bslam.datasets): every exported layout reads back, VO on it is the VO on the original;
lens undistortion against independently computed truth; ground truth conventions; layout errors."""

from __future__ import annotations

import math
import zipfile

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.cli import main as cli_main
from bslam.datasets import detect_layout, open_sequence
from bslam.datasets.bslam_layout import Sequence, frame_name, write_sequence_header
from bslam.datasets.common import DEFAULT_T0_NS
from bslam.datasets.euroc import write_euroc
from bslam.datasets.images import write_frame_png
from bslam.datasets.kitti import KITTI_T_WORLD_CAM0, write_kitti
from bslam.datasets.lens import FovLens, undistort_maps
from bslam.datasets.registry import export_sequence
from bslam.datasets.tum_mono import parse_dso_camera_txt, write_tum_mono
from bslam.dso.builtin import run_builtin
from bslam.dso.builtin import synthetic as S
from bslam.errors import ConfigError, FileFormatError, InputError
from bslam.fsutil import atomic_write_text
from bslam.trajectory import Trajectory, read_tum, write_tum

VO = {"n_points": 300, "candidates_per_kf": 300}


def _poses(n):
    return np.array([geo.make_pose(geo.rotation_from_rotvec([0.0, 0.06 * np.sin(k / 15.0), 0.0]),
                                   [0.3 * np.sin(k / 20.0), 0.0, 0.1 * k]) for k in range(n)])


@pytest.fixture(scope="module")
def world():
    return S.street_world(np.random.default_rng(7))


@pytest.fixture(scope="module")
def rendered(world, tmp_path_factory):
    """A small ray-cast sequence (128x96, 12 frames) with exposure times, pcalib.txt and vignette.png."""
    root = tmp_path_factory.mktemp("datasets") / "seq"
    # intrinsics that 9 significant digits (camera.txt, sensor.yaml) carry exactly, so the VO can be bit-identical
    cam = Camera(128, 96, 91.25, 91.5, 63.75, 48.25)
    n = 12
    T = _poses(n)
    gain = 1.0 + 0.1 * np.sin(np.arange(n))
    imgs = S.render_sequence_arrays(cam, T, world, gain=gain, noise_sigma=1.0, rng=np.random.default_rng(11))
    write_sequence_header(root, cam, Trajectory(np.arange(n) / 25.0, T, name="gt"), {"test": True},
                          exposure_ms=10.0 * gain)
    for k in range(n):
        write_frame_png(root / "frames" / f"{frame_name(k)}.png", imgs[k])
    atomic_write_text(root / "pcalib.txt", " ".join(f"{v:.6f}" for v in np.arange(256.0)) + "\n")
    v = np.linspace(0.9, 1.0, 128)[None, :] * np.ones((96, 1))
    write_frame_png(root / "vignette.png", np.round(v * 65535).astype(np.uint16))
    seq = Sequence.open(root)
    return seq, run_builtin(seq, **VO), run_builtin(seq, use_photometric=False, **VO)


def _same_vo(a, b):
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_array_equal(a.is_keyframe, b.is_keyframe)
    np.testing.assert_array_equal(a.t_s, b.t_s)
    np.testing.assert_array_equal(a.T_vo_cam, b.T_vo_cam)


@pytest.mark.parametrize("fmt, options", [("tum-mono", {}), ("tum-mono", {"images": "zip"}), ("euroc", {"t0_ns": 0}),
                                          ("kitti", {"name": "07"})])
def test_export_round_trip_gives_the_same_builtin_vo(rendered, tmp_path, fmt, options):
    seq, vo_photo, vo_plain = rendered
    export_sequence(seq, fmt, tmp_path / "out", **options)
    back = open_sequence(tmp_path / "out")
    assert detect_layout(tmp_path / "out") == fmt
    assert back.camera.width == seq.camera.width and back.camera.height == seq.camera.height
    assert back.camera == seq.camera
    np.testing.assert_allclose(back.t_s, seq.t_s, rtol=0, atol=1e-9)
    for k in (0, len(seq) - 1):
        np.testing.assert_array_equal(back.load_frame(k), seq.load_frame(k))
    gt, gt0 = back.ground_truth.T_world_cam, seq.ground_truth.T_world_cam
    if fmt == "kitti":  # KITTI poses are relative to the first camera, levelled into the Z-up world when read
        gt0 = KITTI_T_WORLD_CAM0 @ geo.invert(gt0[0]) @ gt0
    np.testing.assert_allclose(gt, gt0, atol=1e-8)
    if fmt == "tum-mono":  # keeps exposure times, pcalib.txt and vignette.png
        np.testing.assert_allclose(back.exposure_ms, seq.exposure_ms, rtol=1e-6)
        res = run_builtin(back, **VO)
        assert res.meta["photometric"] == {"pcalib": True, "vignette": True, "exposure": True}
        _same_vo(res, vo_photo)
    else:  # EuRoC and KITTI have no exposure times or photometric calibration
        assert back.exposure_ms is None and back.pcalib_path is None
        _same_vo(run_builtin(back, **VO), vo_plain)
    assert vo_plain.tracked_fraction > 0.9


def test_euroc_names_are_the_stamps_at_a_realistic_epoch(rendered, tmp_path):
    seq = rendered[0]
    write_euroc(seq, tmp_path / "e")  # default t0_ns: 2025-01-01T00:00:00Z
    data = tmp_path / "e" / "mav0" / "cam0" / "data"
    names = sorted(p.name for p in data.iterdir())
    rows = (tmp_path / "e" / "mav0" / "cam0" / "data.csv").read_text().splitlines()[1:]
    stamps = [int(r.split(",")[0]) for r in rows]
    assert [r.split(",")[1] for r in rows] == names  # sorted by name == listed in time order (one width)
    assert names == [f"{x}.png" for x in stamps]  # what EuRoC loaders build from the stamp
    assert stamps == [DEFAULT_T0_NS + round(t * 1e9) for t in seq.t_s]
    back = open_sequence(tmp_path / "e")
    np.testing.assert_allclose(back.t_s - back.t_s[0], seq.t_s, rtol=0, atol=1e-6)  # float seconds at 1.7e9 s


def test_bslam_vo_reads_an_exported_tum_mono_folder(rendered, tmp_path, capsys):
    """The issue's report: `bslam vo` on `bslam export --format tum-mono` output."""
    seq = rendered[0]
    assert cli_main(["export", str(seq.root), "--format", "tum-mono", "--out", str(tmp_path / "tm")]) == 0
    assert cli_main(["vo", str(tmp_path / "tm"), "--out", str(tmp_path / "vo.tum"), "--set", "max_frames=8"]) == 0
    assert len(read_tum(tmp_path / "vo.tum")) >= 2


def test_unknown_layout_lists_what_was_looked_for(tmp_path):
    (tmp_path / "times.txt").write_text("0 0.0\n")
    with pytest.raises(FileFormatError) as e:
        open_sequence(tmp_path)
    msg = str(e.value)
    for want in ("camera.json", "camera.txt", "images/", "mav0/cam0/data.csv", "image_0/", "calib.txt", "times.txt"):
        assert want in msg
    assert str(tmp_path) in msg
    with pytest.raises(FileFormatError, match="does not exist"):
        open_sequence(tmp_path / "nope")
    with pytest.raises(InputError, match="unknown sequence layout"):
        open_sequence(tmp_path, layout="rosbag")


def test_tum_mono_counts_and_camera_txt_errors(rendered, tmp_path):
    write_tum_mono(rendered[0], tmp_path / "tm")
    (tmp_path / "tm" / "images" / "000003.png").unlink()
    with pytest.raises(FileFormatError, match="11 images but 12 frames"):
        open_sequence(tmp_path / "tm")
    (tmp_path / "c.txt").write_text("Fisheye 1 2 3 4\n8 6\n")
    with pytest.raises(FileFormatError, match=r"c\.txt:1: unknown camera model 'Fisheye'"):
        parse_dso_camera_txt(tmp_path / "c.txt")
    (tmp_path / "c.txt").write_text("RadTan 10 10 4 3 0.1\n8 6\n")
    with pytest.raises(FileFormatError, match="needs 8 values"):
        parse_dso_camera_txt(tmp_path / "c.txt")
    (tmp_path / "c.txt").write_text("Pinhole 10 10 4 3 0\n8\n")
    with pytest.raises(FileFormatError, match=r"c\.txt:2: expected the image size"):
        parse_dso_camera_txt(tmp_path / "c.txt")


def test_dso_pixel_conventions_absolute_and_relative(tmp_path):
    p = tmp_path / "camera.txt"
    p.write_text("Pinhole 100 110 63.5 47.5 0\n128 96\nnone\n128 96\n")
    lens, out = parse_dso_camera_txt(p)
    assert out == Camera(128, 96, 100.0, 110.0, 64.0, 48.0) and lens == out  # absolute: centre of (0,0) at 0
    p.write_text("Pinhole 0.78125 1.1458333333333333 0.5 0.5 0\n128 96\nnone\n128 96\n")
    lens, out = parse_dso_camera_txt(p)  # relative: fractions of the size, continuous convention
    assert out.cx == 64.0 and out.cy == 48.0 and out.fx == pytest.approx(100.0) and out.fy == pytest.approx(110.0)
    p.write_text("Pinhole 100 110 63.5 47.5 0\n128 96\nnone\n64 48\n")
    assert parse_dso_camera_txt(p)[1] == Camera(64, 48, 50.0, 55.0, 32.0, 24.0)  # resized


def test_tum_monovo_camera_txt_fov_crop(tmp_path):
    """The form TUM monoVO ships: five bare numbers (FOV model, relative), crop to 640x480."""
    p = tmp_path / "camera.txt"
    p.write_text("0.349153000000000 0.436593000000000 0.493140000000000 0.499021000000000 0.933271000000000\n"
                 "1280 1024\ncrop\n640 480\n")
    lens, out = parse_dso_camera_txt(p)
    assert isinstance(lens, FovLens) and lens.omega == pytest.approx(0.933271)
    assert lens.camera.fx == pytest.approx(0.349153 * 1280) and lens.camera.cx == pytest.approx(0.49314 * 1280)
    assert (out.width, out.height) == (640, 480)
    mx, my = undistort_maps(lens, out)
    # crop: every output pixel samples inside the stored image, and the view touches its edges
    assert mx.min() >= -0.5 - 1e-3 and mx.max() <= 1280 - 0.5 + 1e-3 and my.min() >= -0.5 - 1e-3
    assert my.max() <= 1024 - 0.5 + 1e-3
    assert min(mx.min() + 0.5, 1279.5 - mx.max(), my.min() + 0.5, 1023.5 - my.max()) < 2.0
    # the FOV model itself: a ray at angle theta off the axis lands at radius atan(2 tan(theta) tan(w/2)) / w
    th = math.radians(30.0)
    uv = lens.project(np.array([[math.tan(th), 0.0, 1.0]]))[0]
    r_d = math.atan(2 * math.tan(th) * math.tan(lens.omega / 2)) / lens.omega
    assert uv[0] == pytest.approx(lens.camera.cx + lens.camera.fx * r_d) and uv[1] == pytest.approx(lens.camera.cy)
    np.testing.assert_allclose(lens.undistort(uv[None]), [[math.tan(th), 0.0]], atol=1e-12)


def _pattern(xy, f):
    """A smooth test image as a function of normalised image coordinates (period ~12 px at focal ``f``)."""
    w = 2 * np.pi * f / 12.0
    return 128.0 + 60.0 * np.sin(w * xy[..., 0]) * np.cos(0.8 * w * xy[..., 1] + 0.3)


def _distorted_view(lens):
    """The pattern seen through ``lens``: each stored pixel shows the pattern along the pixel's ray, the ray
    from the lens' *inverse* (``ray_directions`` / ``undistort``), independent of the reader's forward maps."""
    u, v = np.meshgrid(np.arange(lens.width) + 0.5, np.arange(lens.height) + 0.5)
    uv = np.stack([u.ravel(), v.ravel()], -1)
    if isinstance(lens, FovLens):
        xy = lens.undistort(uv)
    else:
        d = lens.ray_directions(uv)
        xy = d[:, :2] / d[:, 2:]
    f = lens.camera.fx if isinstance(lens, FovLens) else lens.fx
    return np.clip(np.round(_pattern(xy, f)), 0, 255).astype(np.uint8).reshape(u.shape), f


def _write_dataset(root, fmt, lens, imgs, cam_txt=None):
    n = len(imgs)
    t = np.arange(n) / 20.0
    if fmt == "tum-mono":
        for k in range(n):
            write_frame_png(root / "images" / f"{k:05d}.png", imgs[k])
        atomic_write_text(root / "times.txt", "".join(f"{k:05d} {t[k]:.6f}\n" for k in range(n)))
        atomic_write_text(root / "camera.txt", cam_txt)
    else:  # euroc with a fisheye sensor.yaml and a rotated camera on the body (T_BS)
        cam0 = root / "mav0" / "cam0"
        ns = [1403636579763555584 + int(round(x * 1e9)) for x in t]
        for k in range(n):
            write_frame_png(cam0 / "data" / f"{ns[k]}.png", imgs[k])
        atomic_write_text(cam0 / "data.csv", "#timestamp [ns],filename\n" + "".join(f"{x},{x}.png\n" for x in ns))
        K = lens.K()
        atomic_write_text(cam0 / "sensor.yaml", (
            "sensor_type: camera\ncomment: test\nT_BS:\n  cols: 4\n  rows: 4\n"
            "  data: [0.0, -1.0, 0.0, 0.1,\n         1.0, 0.0, 0.0, 0.0,\n         0.0, 0.0, 1.0, 0.0,\n"
            "         0.0, 0.0, 0.0, 1.0]\nrate_hz: 20\n"
            f"resolution: [{lens.width}, {lens.height}]\ncamera_model: pinhole\n"
            f"intrinsics: [{lens.fx}, {lens.fy}, {float(K[0, 2])}, {float(K[1, 2])}] #fu, fv, cu, cv\n"
            f"distortion_model: equidistant\ndistortion_coefficients: {list(lens.distortion)!r}\n"))
    return t


@pytest.mark.parametrize("kind", ["radtan", "fov", "equidistant"])
def test_undistorted_frames_match_the_pinhole_view(tmp_path, kind):
    """Frames through a lens, read back undistorted, show what the reader's pinhole camera sees."""
    if kind == "radtan":
        lens = Camera(96, 72, 70.0, 71.0, 48.25, 36.25, "radtan", (-0.28, 0.08, 0.001, -0.0008))
        cam_txt = "RadTan 70 71 47.75 35.75 -0.28 0.08 0.001 -0.0008\n96 72\ncrop\n96 72\n"  # absolute: cx - 0.5
        fmt = "tum-mono"
    elif kind == "fov":
        lens = FovLens(Camera(96, 72, 0.55 * 96, 0.7 * 72, 0.49 * 96, 0.51 * 72), 0.9)
        cam_txt = "0.55 0.7 0.49 0.51 0.9\n96 72\ncrop\n80 60\n"  # TUM monoVO's form, relative values
        fmt = "tum-mono"
    else:
        lens = Camera(96, 72, 50.0, 50.0, 48.0, 36.0, "equidistant", (0.05, -0.01, 0.002, 0.0))
        cam_txt, fmt = None, "euroc"
    img, f = _distorted_view(lens)
    _write_dataset(tmp_path, fmt, lens, [img, img], cam_txt)
    seq = open_sequence(tmp_path)
    assert seq.stored_size == (96, 72) and not seq.frames_as_stored
    got = seq.load_frame(0).astype(np.float64)
    c = seq.camera
    assert got.shape == (c.height, c.width) and c.is_pinhole
    u, v = np.meshgrid(np.arange(c.width) + 0.5, np.arange(c.height) + 0.5)

    def view(cx, cy):
        return _pattern(np.stack([(u - cx) / c.fx, (v - cy) / c.fy], -1), f)

    err = np.abs(got - view(c.cx, c.cy)).mean()  # what is left: bilinear interpolation of the pattern
    err_half_px = np.abs(got - view(c.cx + 0.5, c.cy + 0.5)).mean()  # e.g. a wrong pixel-centre convention
    assert err < 3.0 and err_half_px > 4 * err, (err, err_half_px)
    for dx, dy in ((0.15, 0), (-0.15, 0), (0, 0.15), (0, -0.15)):  # no sub-pixel offset either
        assert np.abs(got - view(c.cx + dx, c.cy + dy)).mean() > err
    assert (got > 0).all()  # crop: no output pixel from outside the stored image (those are 0)


def test_euroc_ground_truth_is_the_camera_pose_at_frame_times(tmp_path):
    """EuRoC gives the body pose at its own rate; the reader returns T_world_cam = T_world_body T_BS at frames."""
    lens = Camera(16, 12, 10.0, 10.0, 8.0, 6.0, "equidistant", (0.0, 0.0, 0.0, 0.0))
    imgs = [np.full((12, 16), 100 + k, np.uint8) for k in range(6)]
    t = _write_dataset(tmp_path, "euroc", lens, imgs)
    T_BS = np.array([[0.0, -1.0, 0.0, 0.1], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    R = geo.rotation_from_rotvec([0.1, -0.2, 0.3])
    # camera moves at constant velocity with a fixed orientation (interpolation is exact); GT at 100 Hz
    # from t = 0.06 s on: frames 0 and 1 (t = 0, 0.05) have none
    tg = np.arange(0.06, 0.3, 0.01)
    T_wc = geo.make_pose(np.repeat(R[None], len(tg), 0), np.c_[1.0 + 2.0 * tg, -0.5 * tg, 0.3 + 0 * tg])
    T_wb = T_wc @ geo.invert(T_BS)
    q = geo.quat_xyzw_from_rotation(T_wb[:, :3, :3])
    t0 = 1403636579763555584
    rows = [f"{t0 + int(round(x * 1e9))}," + ",".join(f"{v:.12f}" for v in [*T_wb[i, :3, 3], q[i, 3], *q[i, :3]])
            + ",0,0,0,0,0,0,0,0,0" for i, x in enumerate(tg)]
    atomic_write_text(tmp_path / "mav0" / "state_groundtruth_estimate0" / "data.csv", "#header\n" + "\n".join(rows))
    seq = open_sequence(tmp_path / "mav0")  # the mav0 folder itself works too
    assert seq.camera == lens.pinhole() and seq.frames_as_stored  # zero coefficients: a pinhole camera
    assert seq.t_s[0] == pytest.approx(t0 / 1e9) and np.diff(seq.t_s) == pytest.approx(0.05, abs=1e-6)
    gt = seq.ground_truth
    np.testing.assert_allclose(gt.t_s, seq.t_s[2:], atol=1e-12)  # frames 2..5 lie inside the GT's span
    tf = t[2:]
    np.testing.assert_allclose(gt.positions, np.c_[1.0 + 2.0 * tf, -0.5 * tf, 0.3 + 0 * tf], atol=1e-9)
    np.testing.assert_allclose(gt.rotations, np.repeat(R[None], 4, 0), atol=1e-9)


def test_kitti_root_or_sequence_folder_and_poses(rendered, tmp_path):
    seq = rendered[0]
    write_kitti(seq, tmp_path / "k", name="03")
    a = open_sequence(tmp_path / "k")
    b = open_sequence(tmp_path / "k" / "sequences" / "03")
    assert a.root == b.root and a.ground_truth is not None and b.ground_truth is not None
    np.testing.assert_allclose(b.ground_truth.T_world_cam[0], KITTI_T_WORLD_CAM0, atol=1e-12)
    write_kitti(seq, tmp_path / "k", name="04")
    with pytest.raises(InputError, match="2 sequences"):
        open_sequence(tmp_path / "k")


def test_tum_groundtruth_at_another_rate_is_interpolated(rendered, tmp_path):
    seq = rendered[0]
    write_tum_mono(seq, tmp_path / "tm")
    (tmp_path / "tm" / "ground_truth.tum").unlink()
    T = np.repeat(np.eye(4)[None], 9, 0)
    T[:, 0, 3] = np.arange(9) * 0.1
    write_tum(tmp_path / "tm" / "groundtruth.txt", Trajectory(0.1 + np.arange(9) * 0.03, T))  # 0.10 ... 0.34 s
    back = open_sequence(tmp_path / "tm")
    inside = (seq.t_s >= 0.1 - 1e-9) & (seq.t_s <= 0.34 + 1e-9)
    np.testing.assert_allclose(back.ground_truth.t_s, seq.t_s[inside])
    np.testing.assert_allclose(back.ground_truth.positions[:, 0], (seq.t_s[inside] - 0.1) / 0.03 * 0.1, atol=1e-9)


def test_zip_members_read_like_files(rendered, tmp_path):
    seq = rendered[0]
    write_tum_mono(seq, tmp_path / "z", images="zip")
    back = open_sequence(tmp_path / "z")
    assert back.frame_path(3) == tmp_path / "z" / "images.zip"
    np.testing.assert_array_equal(back.load_frame(5), seq.load_frame(5))
    with zipfile.ZipFile(tmp_path / "z" / "images.zip", "a") as z:
        z.writestr("zzz.png", b"not a png")
    atomic_write_text(tmp_path / "z" / "times.txt",
                      (tmp_path / "z" / "times.txt").read_text() + "zzz 1.0 10.0\n")
    bad = open_sequence(tmp_path / "z")
    with pytest.raises(FileFormatError, match=r"images\.zip:zzz\.png"):
        bad.load_frame(len(bad) - 1)


def test_distorted_dataset_with_vignette_runs_and_exports_undistorted(tmp_path):
    """A FOV-lens TUM-mono folder with a vignette: the builtin VO gets the vignette on the undistorted grid,
    and `bslam export` of it writes the undistorted frames, their pinhole camera.txt and that vignette."""
    lens = FovLens(Camera(96, 72, 0.55 * 96, 0.7 * 72, 0.49 * 96, 0.51 * 72), 0.9)
    img, _ = _distorted_view(lens)
    _write_dataset(tmp_path / "src", "tum-mono", lens, [img] * 3, "0.55 0.7 0.49 0.51 0.9\n96 72\ncrop\n80 60\n")
    u = np.arange(96)[None, :] * np.ones((72, 1))
    vig = np.round((0.6 + 0.4 * u / 95.0) * 65535).astype(np.uint16)  # stored grid, varies along x
    write_frame_png(tmp_path / "src" / "vignette.png", vig)
    atomic_write_text(tmp_path / "src" / "pcalib.txt", " ".join(str(float(v)) for v in range(256)) + "\n")
    seq = open_sequence(tmp_path / "src")
    res = run_builtin(seq, max_frames=2, **VO)
    assert res.meta["photometric"]["vignette"] and len(res.t_s) == 3
    v_out = seq.rectify(vig.astype(np.float64) / 65535.0)
    assert v_out.shape == (60, 80)
    # on the output grid the vignette follows the stored x each output pixel samples
    mx, _ = undistort_maps(lens, seq.camera)
    np.testing.assert_allclose(v_out[5:-5, 5:-5], (0.6 + 0.4 * mx / 95.0)[5:-5, 5:-5], atol=1e-4)  # remap: 1/32 px weights
    assert cli_main(["export", str(tmp_path / "src"), "--format", "tum-mono", "--out", str(tmp_path / "out")]) == 0
    back = open_sequence(tmp_path / "out")
    assert back.frames_as_stored and back.stored_size == (80, 60)
    for key in ("fx", "fy", "cx", "cy"):  # camera.txt holds 9 significant digits
        assert getattr(back.camera, key) == pytest.approx(getattr(seq.camera, key), rel=1e-8)
    np.testing.assert_array_equal(back.load_frame(1), seq.load_frame(1))
    from bslam.datasets.images import read_png

    np.testing.assert_allclose(read_png(back.vignette_path) / 65535.0, v_out / v_out.max(), atol=1e-5)


def test_experiment_runs_the_vo_on_a_dataset(rendered, tmp_path):
    """`[vo] sequence = ...`: no render; the dataset's ground truth is the trajectory; the VO is the same."""
    from bslam.dso.io import load_vo_result
    from bslam.experiment import experiment_from_dict, run

    seq, _, vo_plain = rendered
    write_euroc(seq, tmp_path / "euroc")
    d = {"name": "ds", "output": str(tmp_path / "run"),
         "vo": {"backend": "builtin", "sequence": str(tmp_path / "euroc"), "settings": VO},
         "fusion": {"cases": ["gps", "vo-velocity"], "sweep_periods": [], "monte_carlo_runs": 0},
         "logging": {"plots": False, "rerun": False}}
    r = run(experiment_from_dict(d), verbose=False, progress=False)
    assert r.stages["render"] == "skipped" and r.stages["vo"] == "ran" and r.stages["trajectory"] == "ran"
    gt = read_tum(tmp_path / "run" / "ground_truth.tum")
    np.testing.assert_allclose(gt.T_world_cam, seq.ground_truth.T_world_cam, atol=1e-8)
    saved = load_vo_result(tmp_path / "run" / "vo.tum")  # vo.tum holds 9 decimals
    np.testing.assert_array_equal(saved.status, vo_plain.status)
    np.testing.assert_allclose(saved.T_vo_cam, vo_plain.T_vo_cam, rtol=0, atol=2e-9)
    assert r.metrics["vo"]["ate"]["trans_m"]["rmse"] < 0.01
    r2 = run(experiment_from_dict(d), verbose=False, progress=False)
    assert r2.stages["vo"] == "reused" and r2.stages["trajectory"] == "reused"
    (tmp_path / "euroc" / "mav0" / "state_groundtruth_estimate0" / "data.csv").unlink()
    d["output"] = str(tmp_path / "run2")
    with pytest.raises(ConfigError, match="has no ground truth"):
        run(experiment_from_dict(d), verbose=False, progress=False)
    with pytest.raises(ConfigError, match="vo.sequence"):
        experiment_from_dict({"vo": {"backend": "synthetic", "sequence": "x"}})


def test_render_through_a_lens_reads_the_same_from_every_export(tmp_path):
    """A bslam sequence rendered through a radtan lens: its own folder, its TUM-mono and its EuRoC export all
    read back as the same undistorted (crop) pinhole frames."""
    lens = Camera(96, 72, 70.0, 71.0, 48.25, 36.25, "radtan", (-0.28, 0.08, 0.001, -0.0008, 0.0))
    img, _ = _distorted_view(lens)
    write_sequence_header(tmp_path / "seq", lens, Trajectory(np.arange(2) / 25.0, _poses(2)), {})
    for k in range(2):
        write_frame_png(tmp_path / "seq" / "frames" / f"{frame_name(k)}.png", img)
    own = open_sequence(tmp_path / "seq")
    assert own.camera.is_pinhole and not own.frames_as_stored and own.camera.fx < lens.fx  # crop zooms in
    frame = own.load_frame(1)
    for fmt in ("tum-mono", "euroc"):
        export_sequence(tmp_path / "seq", fmt, tmp_path / fmt)  # keeps the stored (distorted) frames and the lens
        back = open_sequence(tmp_path / fmt)
        assert back.stored_size == (96, 72) and open_sequence(tmp_path / fmt, keep_lens=True).camera.model == "radtan"
        for key in ("fx", "fy", "cx", "cy"):
            assert getattr(back.camera, key) == pytest.approx(getattr(own.camera, key), rel=1e-7), (fmt, key)
        diff = np.abs(back.load_frame(1).astype(int) - frame)
        assert diff.max() <= 1 and (diff > 0).mean() < 0.01, fmt


def test_camera_txt_full_and_explicit_output_pinhole(tmp_path):
    p = tmp_path / "camera.txt"
    p.write_text("RadTan 70 71 47.75 35.75 -0.28 0.08 0.001 -0.0008\n96 72\nfull\n96 72\n")
    lens, out = parse_dso_camera_txt(p)
    # full: the whole stored image is inside the output view, touching it on each side
    e = np.r_[np.c_[np.zeros(50), np.linspace(0, 72, 50)], np.c_[np.full(50, 96.0), np.linspace(0, 72, 50)],
              np.c_[np.linspace(0, 96, 50), np.zeros(50)], np.c_[np.linspace(0, 96, 50), np.full(50, 72.0)]]
    uv = out.project(lens.ray_directions(e))
    assert uv[:, 0].min() == pytest.approx(0.0, abs=1e-6) and uv[:, 0].max() == pytest.approx(96.0, abs=1e-6)
    assert uv[:, 1].min() == pytest.approx(0.0, abs=1e-6) and uv[:, 1].max() == pytest.approx(72.0, abs=1e-6)
    p.write_text(p.read_text().replace("full", "crop"))
    crop = parse_dso_camera_txt(p)[1]
    assert crop.fx > out.fx  # crop zooms in, full zooms out
    p.write_text("RadTan 70 71 47.75 35.75 -0.28 0.08 0.001 -0.0008\n96 72\n0.4 0.5 0.5 0.5 0\n64 48\n")
    assert parse_dso_camera_txt(p)[1] == Camera(64, 48, 0.4 * 64, 0.5 * 48, 32.0, 24.0)
    p.write_text("0.55 0.7 0.49 0.51 2.5\n96 72\nfull\n96 72\n")  # corners beyond 90 deg: no 'full' view
    with pytest.raises(FileFormatError, match="beyond 90 degrees"):
        parse_dso_camera_txt(p)


def test_experiment_vo_undistorts_rendered_lens_frames_as_bslam_vo_does(rendered, tmp_path):
    """A radtan lens + the built-in VO in an experiment: the runner hands the VO the undistorted sequence
    (it raised "the built-in VO models a pinhole camera" after rendering)."""
    import dataclasses

    from bslam.dso.run import run_vo
    from bslam.experiment.config import experiment_from_dict
    from bslam.experiment.runner import _Run

    seq = rendered[0]
    cfg = experiment_from_dict({"name": "lens", "output": str(tmp_path / "run"), "vo": {"backend": "builtin"}})
    r = _Run(cfg, tmp_path / "run", False, False, ())
    lens = dataclasses.replace(seq.camera, model="radtan", distortion=(-0.05, 0.01, 0.0, 0.0, 0.0))
    root = r.p["sequence"]
    write_sequence_header(root, lens, seq.ground_truth, {"test": True})
    for k in range(len(seq)):
        write_frame_png(root / "frames" / f"{frame_name(k)}.png", seq.load_frame(k))
    opened = r.sequence()
    assert opened.camera.is_pinhole and opened.lens.model == "radtan"
    cli = open_sequence(root)  # what `bslam vo` reads
    assert opened.camera == cli.camera
    np.testing.assert_array_equal(opened.load_frame(3), cli.load_frame(3))
    res = run_vo(opened, backend="builtin", settings=VO, out=tmp_path / "vo.tum")
    assert len(res.t_s) == len(seq)
