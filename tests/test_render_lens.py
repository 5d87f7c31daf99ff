"""Lens models rendered per ray: emissive marker centres against OpenCV's projection, corners included."""

from __future__ import annotations

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from tests.test_render import centroids, marker_scene_dict

pytestmark = pytest.mark.mitsuba

T_WORLD_CAM = geo.look_at_cv([0.0, 0.0, 1.5], [0.0, 10.0, 1.5])
RADTAN = Camera(96, 72, 70.0, 71.0, 47.3, 36.9, "radtan", (-0.28, 0.09, 0.001, -0.0008, -0.012))
FISHEYE = Camera(96, 72, 40.0, 40.0, 48.2, 35.7, "equidistant", (0.02, -0.01, 0.003, -0.0005))  # corners 85 deg
FISHEYE_WIDE = Camera(96, 72, 26.0, 26.0, 48.0, 36.0, "equidistant", (0.01, -0.002, 0.0, 0.0))  # > 180 deg


def _render_markers(cam, uv_targets, dist=3.0, radius_px=1.2, spp=64):
    from bslam.backend import mitsuba
    from bslam.render import Renderer

    mi = mitsuba()
    P_cam = dist * cam.ray_directions(uv_targets)
    scene = mi.load_dict(marker_scene_dict(geo.transform_points(T_WORLD_CAM, P_cam), radius=dist * radius_px / cam.fx))
    img = Renderer(scene, cam, spp=spp).render(T_WORLD_CAM, seed=1)
    return centroids(img), P_cam


def _grid(cam, margin=3.5):
    us, vs = np.linspace(margin, cam.width - margin, 5), np.linspace(margin, cam.height - margin, 4)
    return np.array([[u, v] for u in us for v in vs])  # the four corners among them


def _max_error(found, expected):
    assert len(found) == len(expected), f"found {len(found)} markers, expected {len(expected)}"
    return float(np.linalg.norm(found[:, None] - expected[None], axis=-1).min(axis=0).max())


def test_radtan_markers_match_cv2_project_points():
    import cv2

    found, P = _render_markers(RADTAN, _grid(RADTAN))
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), RADTAN.K(), RADTAN.opencv_distortion())
    err = _max_error(found, ref[:, 0] + 0.5)  # OpenCV: pixel (0,0) centre at 0
    assert err < 0.3, f"radtan marker off by {err:.3f} px"


def test_fisheye_markers_match_cv2_fisheye_project_points():
    import cv2

    found, P = _render_markers(FISHEYE, _grid(FISHEYE))
    ref, _ = cv2.fisheye.projectPoints(P[:, None], np.zeros(3), np.zeros(3), FISHEYE.K(), FISHEYE.opencv_distortion())
    err = _max_error(found, ref[:, 0] + 0.5)
    assert err < 0.3, f"fisheye marker off by {err:.3f} px"


def test_fisheye_beyond_180_deg_and_time_sampled_kernel():
    """Markers more than 90 deg off-axis (behind the image plane) land where the lens model puts them, with
    rolling shutter's per-row table too (a static pose: the same image)."""
    from bslam.backend import mitsuba
    from bslam.render import Renderer

    cam = FISHEYE_WIDE
    assert cam.fov_x_deg > 180.0
    uv = _grid(cam, margin=4.0)
    found, P = _render_markers(cam, uv)
    assert (P[:, 2] < 0).sum() >= 4
    assert _max_error(found, cam.project(P)) < 0.3
    mi = mitsuba()
    scene = mi.load_dict(marker_scene_dict(geo.transform_points(T_WORLD_CAM, P), radius=3.0 * 1.2 / cam.fx))
    img = Renderer(scene, cam, spp=64).render_knots(np.broadcast_to(T_WORLD_CAM, (cam.height, 3, 4, 4)), seed=2,
                                                    motion_blur=True, time_samples=4)
    assert _max_error(centroids(img), cam.project(P)) < 0.3
