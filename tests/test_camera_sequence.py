import numpy as np
import pytest

from bslam.camera import Camera
from bslam.datasets.bslam_layout import Sequence, read_times, write_sequence_header, write_times
from bslam.datasets.images import write_frame_png
from bslam.errors import FileFormatError, InputError
from bslam.trajectory import straight


def test_camera_projection_round_trip_and_exports():
    cam = Camera.from_fov(640, 480, 90.0)
    assert cam.fx == pytest.approx(320.0)
    p = cam.unproject([[100.5, 200.25]], depth=7.0)
    np.testing.assert_allclose(cam.project(p), [[100.5, 200.25]])
    K = cam.K()
    assert K[0, 2] == pytest.approx(319.5) and K[1, 2] == pytest.approx(239.5)
    lines = cam.dso_camera_txt().split("\n")
    assert lines[0] == "Pinhole 320 320 319.5 239.5 0"
    assert lines[1:4] == ["640 480", "none", "640 480"]
    assert "\r" not in cam.dso_camera_txt()
    off = Camera(640, 480, 500.0, 500.0, 300.0, 250.0).mitsuba_params()
    assert off["principal_point_offset_x"] == pytest.approx(20 / 640)
    assert off["principal_point_offset_y"] == pytest.approx(-10 / 480)


def test_camera_bad_values():
    with pytest.raises(InputError, match="width"):
        Camera(0, 10, 1.0, 1.0, 0.0, 0.0)
    with pytest.raises(InputError, match="fx"):
        Camera(10, 10, float("nan"), 1.0, 0.0, 0.0)
    with pytest.raises(InputError, match="square pixels"):
        Camera(10, 10, 5.0, 6.0, 5.0, 5.0).mitsuba_params()
    with pytest.raises(InputError, match="unknown"):
        Camera.from_dict({"width": 1, "height": 1, "fx": 1, "fy": 1, "cx": 0, "cy": 0, "k1": 0})


def test_times_round_trip(tmp_path):
    t = np.arange(5) / 25.0
    ex = np.array([10.0, 11.5, 12.0, 9.0, 8.25])
    write_times(tmp_path / "times.txt", t, ex)
    ids, t2, ex2 = read_times(tmp_path / "times.txt")
    assert ids[0] == "000000" and len(ids) == 5
    np.testing.assert_allclose(t2, t, atol=1e-9)
    np.testing.assert_allclose(ex2, ex, atol=1e-6)
    (tmp_path / "bad.txt").write_text("000000 0.0\n000001 zz\n")
    with pytest.raises(FileFormatError, match="bad.txt:2"):
        read_times(tmp_path / "bad.txt")


def test_sequence_layout_and_incomplete_detection(tmp_path):
    cam = Camera.from_fov(32, 24, 60.0)
    gt = straight(n_frames=3, speed_mps=1.0)
    write_sequence_header(tmp_path, cam, gt, {"scene": "test"})
    with pytest.raises(FileFormatError, match="3 of 3 frames missing"):
        Sequence.open(tmp_path)
    rng = np.random.default_rng(0)
    for k in range(3):
        write_frame_png(tmp_path / "frames" / f"{k:06d}.png", rng.integers(0, 255, (24, 32), dtype=np.uint8))
    seq = Sequence.open(tmp_path)
    assert len(seq) == 3 and seq.camera == cam and seq.meta == {"scene": "test"}
    assert seq.load_frame(1).shape == (24, 32)
    np.testing.assert_allclose(seq.ground_truth.T_world_cam, gt.T_world_cam, atol=1e-9)
    # deterministic PNG bytes
    img = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    a = write_frame_png(tmp_path / "a.png", img).read_bytes()
    b = write_frame_png(tmp_path / "b.png", img).read_bytes()
    assert a == b
