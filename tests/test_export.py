"""Dataset writers: golden files for every written format (DSO/TUM-mono, EuRoC, KITTI) and image export."""

import zipfile
from pathlib import Path

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.cli import main as cli_main
from bslam.datasets.bslam_layout import Sequence, write_sequence_header
from bslam.datasets.euroc import euroc_stamps_ns, write_euroc
from bslam.datasets.images import png_is_gray8, read_png, write_frame_png
from bslam.datasets.kitti import kitti_pose_lines, write_kitti
from bslam.datasets.registry import EXPORT_FORMATS, export_sequence
from bslam.datasets.tum_mono import check_vignette, dso_camera_txt, read_pcalib, write_dso_dataset, write_tum_mono
from bslam.errors import FileFormatError, InputError
from bslam.fsutil import atomic_write_text
from bslam.trajectory import Trajectory, read_tum

GOLDEN = Path(__file__).parent / "data" / "vo_golden"

RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
RX90 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def golden_sequence(root: Path, rgb: bool = False, photometric: bool = False, exposure: bool = True) -> Sequence:
    """4 frames, 8x6, fx=10 fy=12 cx=4 cy=3; hand-chosen poses (the golden files follow from these)."""
    cam = Camera(8, 6, 10.0, 12.0, 4.0, 3.0)
    t = np.array([0.0, 0.04, 0.08, 0.12])
    T = geo.make_pose(np.stack([np.eye(3), RZ90, RX90, np.eye(3)]),
                      np.array([[1.0, 2.0, 3.0], [1.1, 2.0, 3.0], [1.2, 2.0, 3.0], [1.3, 2.0, 3.5]]))
    gt = Trajectory(t, T, name="gt")
    write_sequence_header(root, cam, gt, {"test": True}, exposure_ms=[10.0, 12.5, 8.0, 20.0] if exposure else None)
    rng = np.random.default_rng(7)
    for k in range(4):
        shape = (6, 8, 3) if rgb else (6, 8)
        write_frame_png(root / "frames" / f"{k:06d}.png", rng.integers(0, 256, shape, dtype=np.uint8))
    if photometric:
        g = 255.0 * (np.arange(256) / 255.0) ** 2.2
        # CRLF and a second line: the writer must normalise to one LF line
        atomic_write_text(root / "pcalib.txt", " ".join(f"{v:.6f}" for v in g) + "\r\nignored second line\r\n")
        v = (np.linspace(0.6, 1.0, 48).reshape(6, 8) * 65535).astype(np.uint16)
        write_frame_png(root / "vignette.png", v)
    return Sequence.open(root)


def test_dso_camera_and_times_golden(tmp_path):
    seq = golden_sequence(tmp_path / "seq")
    ds = write_dso_dataset(seq, tmp_path / "out")
    assert ds.camera.read_bytes() == (GOLDEN / "dso_camera.txt").read_bytes()
    assert b"\r" not in ds.camera.read_bytes()
    assert ds.times.read_bytes() == (GOLDEN / "dso_times.txt").read_bytes()
    assert ds.files_arg == str(tmp_path / "out" / "images") and not ds.files_arg.endswith("/")
    assert (Path(ds.files_arg).parent / "times.txt").exists()  # DSO reads times.txt from files='s parent
    assert not ds.photometric and ds.pcalib is None
    # without exposures: two columns
    seq2 = golden_sequence(tmp_path / "seq2", exposure=False)
    ds2 = write_dso_dataset(seq2, tmp_path / "out2")
    rows = [ln.split() for ln in ds2.times.read_text().splitlines()]
    assert rows == [["000000", "0.000000000"], ["000001", "0.040000000"], ["000002", "0.080000000"],
                    ["000003", "0.120000000"]]


def test_dso_images_are_the_frames_in_8bit_grey(tmp_path):
    seq = golden_sequence(tmp_path / "seq", rgb=True)
    ds = write_dso_dataset(seq, tmp_path / "out")
    names = sorted(p.name for p in ds.images.iterdir())
    assert names == [f"{k:06d}.png" for k in range(4)]
    import cv2

    for k in range(4):
        got = read_png(ds.images / names[k])
        want = cv2.cvtColor(seq.load_frame(k, gray=False), cv2.COLOR_RGB2GRAY)
        assert got.dtype == np.uint8 and got.ndim == 2
        np.testing.assert_array_equal(got, want)
        assert png_is_gray8(ds.images / names[k])
    # grey sources are copied byte for byte
    seq_g = golden_sequence(tmp_path / "seqg")
    dsg = write_dso_dataset(seq_g, tmp_path / "outg")
    assert (dsg.images / "000002.png").read_bytes() == seq_g.frame_path(2).read_bytes()
    # zip variant: the same members, and the folder is not used
    dz = write_dso_dataset(seq, tmp_path / "outz", images="zip")
    with zipfile.ZipFile(dz.images) as z:
        assert sorted(z.namelist()) == names
        assert z.read("000001.png") == (ds.images / "000001.png").read_bytes()
    assert dz.files_arg.endswith("images.zip")


def test_stale_images_removed_and_foreign_entries_rejected(tmp_path):
    seq = golden_sequence(tmp_path / "seq")
    out = tmp_path / "out"
    (out / "images").mkdir(parents=True)
    (out / "images" / "000099.png").write_bytes(b"old")
    (out / "images" / ".000001.png.abc.tmp").write_bytes(b"half")
    ds = write_dso_dataset(seq, out)
    assert sorted(p.name for p in ds.images.iterdir()) == [f"{k:06d}.png" for k in range(4)]
    (out / "images" / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="notes.txt"):
        write_dso_dataset(seq, out)


def test_pcalib_and_vignette(tmp_path):
    seq = golden_sequence(tmp_path / "seq", photometric=True)
    ds = write_dso_dataset(seq, tmp_path / "out")
    assert ds.photometric
    text = ds.pcalib.read_text()
    assert text.count("\n") == 1 and text.endswith("\n") and "\r" not in text
    vals = np.array([float(v) for v in text.split()])
    assert len(vals) == 256
    np.testing.assert_allclose(vals, np.round(255.0 * (np.arange(256) / 255.0) ** 2.2, 6), atol=1e-9)
    assert ds.vignette.read_bytes() == seq.vignette_path.read_bytes()
    # photometric=False leaves them out (and removes stale copies)
    ds2 = write_dso_dataset(seq, tmp_path / "out", photometric=False)
    assert ds2.pcalib is None and not (tmp_path / "out" / "pcalib.txt").exists()
    # requested but missing
    seq_np = golden_sequence(tmp_path / "seq_np")
    with pytest.raises(InputError, match="pcalib.txt and vignette.png missing"):
        write_dso_dataset(seq_np, tmp_path / "o3", photometric=True)


def test_pcalib_validation(tmp_path):
    p = tmp_path / "pcalib.txt"
    p.write_text(" ".join(str(v) for v in range(255)) + "\n")
    with pytest.raises(FileFormatError, match="at least 256 values"):
        read_pcalib(p)
    p.write_text(" ".join(str(v) for v in [0, 2, 1] + list(range(3, 256))) + "\n")
    with pytest.raises(FileFormatError, match="increasing"):
        read_pcalib(p)
    p.write_text("a " * 256)
    with pytest.raises(FileFormatError, match=r"pcalib.txt:1"):
        read_pcalib(p)
    v = tmp_path / "v.png"
    write_frame_png(v, np.zeros((5, 8), np.uint8))
    with pytest.raises(FileFormatError, match="8x5, camera is 8x6"):
        check_vignette(v, Camera(8, 6, 10.0, 10.0, 4.0, 3.0))


def test_dso_camera_txt_refuses_corner_principal_point():
    with pytest.raises(InputError, match="relative"):
        dso_camera_txt(Camera(8, 6, 10.0, 10.0, 1.2, 1.4))


def test_tum_mono_layout(tmp_path):
    seq = golden_sequence(tmp_path / "seq", photometric=True)
    paths = write_tum_mono(seq, tmp_path / "out")
    assert set(paths) == {"images", "times", "camera", "pcalib", "vignette", "ground_truth"}
    gt = read_tum(paths["ground_truth"])
    np.testing.assert_allclose(gt.T_world_cam, seq.ground_truth.T_world_cam, atol=1e-9)
    assert paths["camera"].read_bytes() == (GOLDEN / "dso_camera.txt").read_bytes()


def test_euroc_golden(tmp_path):
    seq = golden_sequence(tmp_path / "seq")
    paths = write_euroc(seq, tmp_path / "out", t0_ns=1_000_000_000)
    mav = tmp_path / "out" / "mav0"
    assert paths["cam_csv"] == mav / "cam0" / "data.csv"
    assert paths["cam_csv"].read_text() == (GOLDEN / "euroc_cam0_data.csv").read_text()
    assert paths["sensor_yaml"].read_text() == (GOLDEN / "euroc_cam0_sensor.yaml").read_text()
    gt_csv = mav / "state_groundtruth_estimate0" / "data.csv"
    assert gt_csv.read_text() == (GOLDEN / "euroc_groundtruth.csv").read_text()
    imgs = sorted(p.name for p in (mav / "cam0" / "data").iterdir())
    assert imgs == ["1000000000.png", "1040000000.png", "1080000000.png", "1120000000.png"]
    assert (mav / "cam0" / "data" / "1080000000.png").read_bytes() == seq.frame_path(2).read_bytes()


def test_euroc_stamps_are_exact_integers():
    t = np.arange(3000) / 30.0  # 1/30 s is not a float; stamps must still be exact rounded ns
    ns = euroc_stamps_ns(t, t0_ns=1403636579763555584)
    assert ns[1] - ns[0] == 33333333 and ns[3] - ns[0] == 100000000
    assert ns[2999] == 1403636579763555584 + 99966666667
    with pytest.raises(InputError, match="closer than 1 ns"):
        euroc_stamps_ns([0.0, 1e-10])
    with pytest.raises(InputError, match="t0_ns"):
        euroc_stamps_ns([-1.0, 0.0])


def test_kitti_golden(tmp_path):
    seq = golden_sequence(tmp_path / "seq")
    paths = write_kitti(seq, tmp_path / "out", name="07")
    assert paths["poses"] == tmp_path / "out" / "poses" / "07.txt"
    assert paths["poses"].read_text() == (GOLDEN / "kitti_poses.txt").read_text()
    assert paths["times"].read_text() == (GOLDEN / "kitti_times.txt").read_text()
    assert paths["calib"].read_text() == (GOLDEN / "kitti_calib.txt").read_text()
    assert sorted(p.name for p in paths["images"].iterdir()) == [f"{k:06d}.png" for k in range(4)]
    for line in paths["poses"].read_text().splitlines():
        assert len(line.split()) == 12
    with pytest.raises(InputError, match="plain folder name"):
        write_kitti(seq, tmp_path / "o2", name="../x")


def test_kitti_poses_recover_relative_motion():
    rng = np.random.default_rng(3)
    T = geo.make_pose(geo.rotation_from_rotvec(rng.normal(0, 0.5, (5, 3))), rng.normal(0, 3, (5, 3)))
    rows = np.array([[float(v) for v in ln.split()] for ln in kitti_pose_lines(T).splitlines()])
    rel = np.tile(np.eye(4), (5, 1, 1))
    rel[:, :3, :4] = rows.reshape(5, 3, 4)
    np.testing.assert_allclose(rel[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T[0] @ rel, T, atol=1e-8)  # T_k = T_0 (inv(T_0) T_k)


def test_export_dispatch_and_cli(tmp_path, capsys):
    seq = golden_sequence(tmp_path / "seq")
    with pytest.raises(InputError, match="unknown export format"):
        export_sequence(seq, "bag", tmp_path / "x")
    with pytest.raises(InputError, match="unknown"):
        export_sequence(seq, "kitti", tmp_path / "x", t0_ns=5)
    from bslam.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["export"]
    assert tuple(next(a for a in sub._actions if a.dest == "fmt").choices) == EXPORT_FORMATS  # the registry's list
    assert cli_main(["export", str(tmp_path / "seq"), "--format", "euroc", "--out", str(tmp_path / "e"),
                     "--t0-ns", "1000000000"]) == 0
    assert (tmp_path / "e" / "mav0" / "cam0" / "data.csv").read_text() == (GOLDEN / "euroc_cam0_data.csv").read_text()
    assert cli_main(["export", str(tmp_path / "seq"), "--format", "tum-mono", "--out", str(tmp_path / "m"),
                     "--zip"]) == 0
    assert (tmp_path / "m" / "images.zip").exists() and (tmp_path / "m" / "times.txt").exists()
    assert cli_main(["export", str(tmp_path / "seq"), "--format", "kitti", "--out", str(tmp_path / "k")]) == 0
    assert (tmp_path / "k" / "poses" / "00.txt").read_text() == (GOLDEN / "kitti_poses.txt").read_text()
    assert cli_main(["export", str(tmp_path / "nope"), "--format", "kitti", "--out", str(tmp_path / "k2")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_export_resumes_without_rewriting_images(tmp_path):
    seq = golden_sequence(tmp_path / "seq", rgb=True)
    ds = write_dso_dataset(seq, tmp_path / "out")
    before = {p.name: p.stat().st_mtime_ns for p in ds.images.iterdir()}
    (ds.images / "000002.png").unlink()  # interrupted export
    ds = write_dso_dataset(seq, tmp_path / "out")
    after = {p.name: p.stat().st_mtime_ns for p in ds.images.iterdir()}
    assert set(after) == set(before)
    assert all(after[n] == before[n] for n in before if n != "000002.png")
