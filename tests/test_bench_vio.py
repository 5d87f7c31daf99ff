"""benchmarks/vio.py (ORB-SLAM3 on a bslam dataset): what bslam prepares for it, read by independent code."""


import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.imu import ImuConfig
from tests._scripts import load_script


@pytest.fixture(scope="module")
def vio():
    return load_script("benchmarks/vio.py", "bench_vio")


def test_settings_are_read_by_opencv_as_reals_and_matrices(vio, tmp_path):
    cv2 = pytest.importorskip("cv2")
    cam = Camera(320, 240, 228.5, 228.5, 160.0, 120.0)
    T01 = geo.make_pose(np.eye(3), [0.3, 0.0, 0.0])
    unit = ImuConfig()
    text = vio.orbslam3_settings(cam, cam, T01, unit.T_cam_imu_matrix, unit.to_dict(), 200.0, 25.0)
    p = tmp_path / "s.yaml"
    p.write_text(text)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    assert fs.getNode("Camera1.fx").isReal() and fs.getNode("Camera1.fx").real() == pytest.approx(228.5)
    assert fs.getNode("Camera1.cx").real() == pytest.approx(159.5)  # OpenCV's pixel centres
    assert fs.getNode("IMU.Frequency").isReal() and fs.getNode("IMU.NoiseGyro").real() == pytest.approx(1.6968e-4)
    np.testing.assert_allclose(fs.getNode("Stereo.T_c1_c2").mat(), T01, atol=1e-7)
    np.testing.assert_allclose(fs.getNode("IMU.T_b_c1").mat(), geo.invert(unit.T_cam_imu_matrix), atol=1e-6)
    fs.release()


def test_vocabulary_is_dbow2_text(vio):
    rng = np.random.default_rng(0)
    docs = [rng.integers(0, 256, (300, 32), dtype=np.uint8) for _ in range(6)]
    text = vio.train_vocabulary(docs, k=5, L=3)
    lines = text.split("\n")
    assert lines[0] == "5 3 0 0" and not text.endswith("\n")
    n_words = 0
    for nid, ln in enumerate(lines[1:], start=1):
        v = ln.split()
        assert len(v) == 35
        parent, leaf, desc, w = int(v[0]), int(v[1]), [int(x) for x in v[2:34]], float(v[34])
        assert 0 <= parent < nid and leaf in (0, 1) and all(0 <= b <= 255 for b in desc) and np.isfinite(w)
        n_words += leaf
        assert (w > 0) <= bool(leaf)  # only words carry a weight
    assert 50 < n_words <= 5**3


def test_skipped_with_a_note_without_orbslam3(vio, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("BSLAM_ORBSLAM3_PYTHON", raising=False)
    assert vio.main([str(tmp_path)]) == 0
    assert "skipped: no ORB-SLAM3" in capsys.readouterr().out
