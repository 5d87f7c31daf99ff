"""Lens models of bslam.camera against OpenCV (cv2.projectPoints, cv2.fisheye.projectPoints) and their inverse."""

from __future__ import annotations

import numpy as np
import pytest

from bslam.camera import Camera
from bslam.errors import InputError

RADTAN = Camera(96, 72, 80.0, 82.0, 47.3, 36.9, "radtan", (-0.28, 0.09, 0.001, -0.0008, -0.012))
FISHEYE = Camera(96, 72, 30.0, 30.0, 48.0, 36.0, "equidistant", (0.02, -0.01, 0.003, -0.0005))


def _corners(cam):
    u, v = np.meshgrid(np.arange(cam.width + 1.0), np.arange(cam.height + 1.0))
    return np.stack([u, v], axis=-1)


def test_radtan_matches_opencv():
    import cv2

    rng = np.random.default_rng(1)
    P = np.c_[rng.uniform(-1.0, 1.0, (200, 2)), rng.uniform(1.0, 3.0, 200)]
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), RADTAN.K(), RADTAN.opencv_distortion())
    # OpenCV puts pixel (0,0)'s centre at 0: ours are 0.5 larger
    assert np.abs(RADTAN.project(P) - 0.5 - ref[:, 0]).max() < 1e-9


def test_fisheye_matches_opencv_and_reaches_past_90_deg():
    import cv2

    rng = np.random.default_rng(2)
    P = np.c_[rng.uniform(-2.0, 2.0, (200, 2)), rng.uniform(0.05, 3.0, 200)]
    ref, _ = cv2.fisheye.projectPoints(P[:, None, :], np.zeros(3), np.zeros(3), FISHEYE.K(),
                                       FISHEYE.opencv_distortion())
    assert np.abs(FISHEYE.project(P) - 0.5 - ref[:, 0]).max() < 1e-9
    assert FISHEYE.fov_x_deg > 170.0
    d = FISHEYE.ray_table()
    assert np.degrees(np.arccos(d[..., 2].min())) > 90.0  # the corners look backwards


@pytest.mark.parametrize("cam", [RADTAN, FISHEYE, Camera(96, 72, 70.0, 70.0, 48.0, 36.0)])
def test_ray_table_inverts_projection_at_every_corner(cam):
    uv = _corners(cam)
    d = cam.ray_table()
    assert d.shape == (cam.height + 1, cam.width + 1, 3)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0)
    assert np.abs(cam.project(d) - uv).max() < 1e-8
    # points at depth 2 along z reproject too (rays in front of the image plane)
    mid = uv[30:40, 40:50]
    assert np.abs(cam.project(cam.unproject(mid, 2.0)) - mid).max() < 1e-8


def test_camera_json_round_trip_and_errors():
    for cam in (RADTAN, FISHEYE):
        d = cam.to_dict()
        assert d["model"] == cam.model and len(d["distortion"]) == len(cam.distortion)
        assert Camera.from_dict(d) == cam
    assert set(Camera(8, 8, 5.0, 5.0, 4.0, 4.0).to_dict()) == {"width", "height", "fx", "fy", "cx", "cy"}
    assert Camera(8, 8, 5.0, 5.0, 4.0, 4.0, "radtan", (0.1, 0.0, 0.0, 0.0)).distortion[4] == 0.0
    with pytest.raises(InputError, match="takes 4 coefficients"):
        Camera(8, 8, 5.0, 5.0, 4.0, 4.0, "equidistant", (0.1,))
    with pytest.raises(InputError, match="model"):
        Camera(8, 8, 5.0, 5.0, 4.0, 4.0, "fov")
    with pytest.raises(InputError, match="cannot be inverted|not monotonic"):
        Camera(96, 72, 30.0, 30.0, 48.0, 36.0, "radtan", (-0.9, 0.0, 0.0, 0.0, 0.0)).ray_table()


def test_dso_camera_txt_lines():
    lines = FISHEYE.dso_camera_txt().splitlines()
    assert lines[0].split()[0] == "EquiDistant" and len(lines[0].split()) == 9
    assert [float(v) for v in lines[0].split()[3:5]] == [47.5, 35.5] and lines[2] == "crop"
    cam = Camera(96, 72, 80.0, 80.0, 48.0, 36.0, "radtan", (-0.2, 0.05, 0.001, 0.002, 0.0))
    assert cam.dso_camera_txt().splitlines()[0].split()[0] == "RadTan"
    with pytest.raises(InputError, match="k3"):
        RADTAN.dso_camera_txt()


def test_experiment_camera_lens_stereo_and_outputs_keys():
    from bslam.errors import ConfigError
    from bslam.experiment.config import experiment_from_dict

    cfg = experiment_from_dict({"camera": {"width": 96, "height": 72, "fx": 40.0, "model": "equidistant",
                                           "distortion": [0.01, 0.0, 0.0, 0.0], "stereo_baseline_m": 0.12},
                                "render": {"outputs": ["depth", "flow"]}, "vo": {"backend": "synthetic"}})
    cam = cfg.camera.camera()
    assert cam.model == "equidistant" and cam.distortion == (0.01, 0.0, 0.0, 0.0) and cam.fx == 40.0
    assert np.allclose(cfg.camera.rig(), [[1, 0, 0, 0.12], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    assert cfg.render.outputs == ["depth", "flow"]
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.02, 0.0]
    cfg = experiment_from_dict({"camera": {"T_cam0_cam1": T.ravel().tolist()}, "vo": {"backend": "synthetic"}})
    assert np.allclose(cfg.camera.rig(), T) and cfg.camera.camera().is_pinhole
    for bad, key in (({"camera": {"model": "radtan", "distortion": [0.1]}}, "distortion"),
                     ({"camera": {"model": "kb"}}, "model"),
                     ({"camera": {"T_cam0_cam1": [1.0] * 16}}, "T_cam0_cam1"),
                     ({"render": {"outputs": ["albedo"]}}, "outputs")):
        with pytest.raises(ConfigError, match=key):
            experiment_from_dict({**bad, "vo": {"backend": "synthetic"}})


def test_exports_describe_or_refuse_the_lens():
    from bslam.datasets.euroc import euroc_sensor_yaml
    from bslam.datasets.kitti import kitti_calib_txt
    from bslam.dso.builtin.system import DSO

    y = euroc_sensor_yaml(FISHEYE, 25.0)
    assert "distortion_model: equidistant" in y and "[0.02, -0.01, 0.003, -0.0005]" in y
    cam = Camera(96, 72, 80.0, 80.0, 48.0, 36.0, "radtan", (-0.2, 0.05, 0.001, 0.002, 0.0))
    assert "distortion_coefficients: [-0.2, 0.05, 0.001, 0.002]" in euroc_sensor_yaml(cam, 25.0)
    with pytest.raises(InputError, match="k3"):
        euroc_sensor_yaml(RADTAN, 25.0)
    with pytest.raises(InputError, match="pinhole"):
        kitti_calib_txt(FISHEYE)
    with pytest.raises(InputError, match="pinhole"):
        DSO(FISHEYE)
