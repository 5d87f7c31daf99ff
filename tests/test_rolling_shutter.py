"""Rolling shutter and motion blur against analytic truth (one-kernel time-sampled rendering)."""

from __future__ import annotations

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.effects.timing import SensorTiming, row_mid_times
from bslam.trajectory import Trajectory

pytestmark = pytest.mark.mitsuba

D = 5.0  # distance of the fronto-parallel edge plane [m]


@pytest.fixture(scope="module")
def edge_scene():
    """An emitter (radiance 1) filling world x < 0 on the plane y = D; black elsewhere: a vertical edge at x = 0."""
    from bslam.backend import mitsuba

    mi = mitsuba()
    T = mi.ScalarTransform4f().translate([-50.0, D, 0.0]).rotate([1, 0, 0], 90).scale([50.0, 50.0, 1.0])
    return mi.load_dict({"type": "scene", "edge": {
        "type": "rectangle", "to_world": T,  # normal -y: faces the camera
        "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}}})


def _R0():
    return geo.look_at_cv([0.0, 0.0, 0.0], [0.0, 1.0, 0.0])[:3, :3]  # looking along +y, x right


def yaw_trajectory(w, span=0.2, n=41):
    ts = np.linspace(-span, span, n)
    T = np.stack([geo.make_pose(geo.rotation_about_axis([0, 0, 1], w * t) @ _R0(), [0.0, 0.0, 0.0]) for t in ts])
    return Trajectory(ts, T, name="yaw")


def slide_trajectory(v, span=0.2, n=41):
    ts = np.linspace(-span, span, n)
    T = np.stack([geo.make_pose(_R0(), [v * t, 0.0, 0.0]) for t in ts])
    return Trajectory(ts, T, name="slide")


def edge_u_per_row(img):
    """Edge position per row: the emitter fills u < edge, radiance 1, so the row sum is the edge's u [px]."""
    return img[..., 0].sum(axis=1)


def test_edge_scene_sanity(edge_scene):
    from bslam.render import Renderer

    cam = Camera(160, 120, 100.0, 100.0, 80.0, 60.0)
    img = Renderer(edge_scene, cam, spp=16).render(geo.make_pose(_R0(), [0, 0, 0]), seed=0)
    np.testing.assert_allclose(edge_u_per_row(img), cam.cx, atol=0.05)


@pytest.mark.parametrize("readout", ["top_to_bottom", "bottom_to_top"])
def test_rolling_shutter_slant_under_yaw(edge_scene, readout):
    from bslam.render import Renderer

    cam = Camera(160, 120, 100.0, 100.0, 80.0, 60.0)
    w = 2.0            # yaw rate [rad/s], turning left: the scene moves right in the image
    d_us = 200.0       # line delay [us]
    tm = SensorTiming(line_delay_us=d_us, exposure_ms=0.0, readout=readout)
    r = Renderer(edge_scene, cam, spp=16)
    img = r.render_timed(yaw_trajectory(w), 0.0, tm, seed=1)
    u = edge_u_per_row(img)
    rows = np.arange(cam.height) + 0.5
    slope, icpt = np.polyfit(rows, u, 1)
    pred = w * d_us * 1e-6 * cam.fx * (1 if readout == "top_to_bottom" else -1)  # w t fx px per row
    assert abs(slope - pred) * cam.height < 0.3, (slope, pred)
    # exact curve u(j) = cx + fx tan(w (t_mid(j) - t_k)); t_k = 0 is the image centre line
    u_exact = cam.cx + cam.fx * np.tan(w * row_mid_times(0.0, tm, cam.height))
    assert np.abs(np.polyval([slope, icpt], rows) - u_exact).max() < 0.3
    assert abs(np.polyval([slope, icpt], cam.height / 2) - cam.cx) < 0.1   # ground-truth pose at the centre line


def test_global_shutter_yaw_does_not_slant(edge_scene):
    from bslam.render import Renderer

    cam = Camera(160, 120, 100.0, 100.0, 80.0, 60.0)
    tm = SensorTiming(line_delay_us=0.0, exposure_ms=0.0)
    img = Renderer(edge_scene, cam, spp=16).render_timed(yaw_trajectory(2.0), 0.05, tm, seed=1)
    u = edge_u_per_row(img)
    assert np.ptp(u) < 0.3
    assert np.mean(u) == pytest.approx(cam.cx + cam.fx * np.tan(2.0 * 0.05), abs=0.1)


def edge_spread_length(img, u0, half):
    """Blur length from the variance of the edge's line spread: var = (L^2 + 2) / 12 (box blur L, pixel
    footprint and finite differencing of a box pixel filter add 2/12)."""
    prof = img[..., 0].mean(axis=0)
    lsf = -np.diff(prof)                 # line spread function between pixel centres i+0.5 and i+1.5
    x = np.arange(len(lsf)) + 1.0
    sel = np.abs(x - u0) < half
    p = lsf[sel] / lsf[sel].sum()
    m = (p * x[sel]).sum()
    var = (p * (x[sel] - m) ** 2).sum()
    return float(np.sqrt(max(12.0 * var - 2.0, 0.0))), float(m)


@pytest.mark.parametrize("L_px", [6.0, 16.0])
def test_motion_blur_edge_spread_fronto_parallel(edge_scene, L_px):
    from bslam.render import Renderer

    cam = Camera(160, 120, 100.0, 100.0, 80.0, 60.0)
    e_ms = 20.0
    v = L_px * D / (cam.fx * e_ms * 1e-3)       # L = fx v e / D
    tm = SensorTiming(exposure_ms=e_ms, motion_blur=True, time_samples=8)
    r = Renderer(edge_scene, cam, spp=64)
    img = r.render_timed(slide_trajectory(v), 0.0, tm, seed=2)
    L, centre = edge_spread_length(img, cam.cx, L_px)
    assert L == pytest.approx(L_px, rel=0.10), L
    assert centre == pytest.approx(cam.cx, abs=0.3)   # blur centred on the mid-exposure pose
    # without motion blur the same motion leaves a sharp edge
    sharp, _ = edge_spread_length(r.render_timed(slide_trajectory(v), 0.0, SensorTiming(exposure_ms=e_ms), seed=2),
                                  cam.cx, L_px)
    assert sharp < 1.5


def test_rolling_shutter_and_motion_blur_together(edge_scene):
    """Both effects at once: the blurred edge's centre slants like the rolling shutter alone."""
    from bslam.render import Renderer

    cam = Camera(160, 120, 100.0, 100.0, 80.0, 60.0)
    w, d_us = 2.0, 200.0
    tm = SensorTiming(line_delay_us=d_us, exposure_ms=20.0, motion_blur=True, time_samples=8)
    img = Renderer(edge_scene, cam, spp=64).render_timed(yaw_trajectory(w), 0.0, tm, seed=3)
    u = edge_u_per_row(img)   # the row sum is the time-averaged edge position
    rows = np.arange(cam.height) + 0.5
    slope, _ = np.polyfit(rows, u, 1)
    assert abs(slope - w * d_us * 1e-6 * cam.fx) * cam.height < 0.3
    # blur length fx * w * e at the image centre
    L, _ = edge_spread_length(img[50:70], cam.cx, 6.0)
    assert L == pytest.approx(cam.fx * w * 20e-3, rel=0.15)


def test_fewer_samples_than_time_strata_still_cover_the_exposure(edge_scene):
    """spp 4 with K = 8 strata: the blur must still span the whole exposure (K falls back to a divisor of spp)."""
    from bslam.render import Renderer

    cam = Camera(160, 120, 100.0, 100.0, 80.0, 60.0)
    L_px, e_ms = 12.0, 20.0
    v = L_px * D / (cam.fx * e_ms * 1e-3)
    tm = SensorTiming(exposure_ms=e_ms, motion_blur=True, time_samples=8)
    img = Renderer(edge_scene, cam, spp=4).render_timed(slide_trajectory(v), 0.0, tm, seed=4)
    L, centre = edge_spread_length(img, cam.cx, L_px)
    assert L == pytest.approx(L_px, rel=0.10) and centre == pytest.approx(cam.cx, abs=0.3)
