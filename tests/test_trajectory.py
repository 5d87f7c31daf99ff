import json
import math

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.errors import FileFormatError, InputError, PoseError, TimestampError
from bslam.trajectory import (
    RoundedPath,
    Trajectory,
    loop,
    read_blender_camera_json,
    read_tum,
    straight,
    write_tum,
)

SQUARE = [[0, 0], [40, 0], [40, 30], [0, 30]]


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    n = 30
    R = geo.rotation_from_quat_xyzw(rng.normal(size=(n, 4)))
    T = geo.make_pose(R, rng.normal(scale=50, size=(n, 3)))
    t = np.cumsum(rng.uniform(0.01, 0.1, n)) + 1e6  # large absolute times, like Unix stamps
    tr = Trajectory(t, T)
    p = write_tum(tmp_path / "a.tum", tr, precision=9)
    back = read_tum(p)
    np.testing.assert_allclose(back.t_s, t, atol=1e-9, rtol=0)
    np.testing.assert_allclose(back.T_world_cam, T, atol=1e-9)


def test_tum_double_cover(tmp_path):
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q /= np.linalg.norm(q)
    lines = [f"0.0 1 2 3 {' '.join(map(str, q))}", f"1.0 1 2 3 {' '.join(map(str, -q))}"]
    (tmp_path / "q.tum").write_text("\n".join(lines) + "\n")
    tr = read_tum(tmp_path / "q.tum")
    np.testing.assert_allclose(tr.T_world_cam[0], tr.T_world_cam[1], atol=1e-15)


@pytest.mark.parametrize(
    "content, match",
    [
        ("0 1 2 3 0 0 0 1\n1 1 2 3 0 0 0\n", r"b.tum:2: expected 8 values"),
        ("0 1 2 3 0 0 0 1\n1 1 x 3 0 0 0 1\n", r"b.tum:2: not a number"),
        ("0 1 2 3 0 0 0 1\n1 nan 2 3 0 0 0 1\n", r"b.tum:2: non-finite"),
        ("0 1 2 3 0 0 0 0\n", r"b.tum:1: zero quaternion"),
        ("# only a comment\n", r"no poses"),
        ("1 1 2 3 0 0 0 1\n0.5 1 2 3 0 0 0 1\n", r"b.tum:2: timestamps must be strictly increasing"),
    ],
)
def test_tum_malformed(tmp_path, content, match):
    (tmp_path / "b.tum").write_text(content)
    with pytest.raises(FileFormatError, match=match):
        read_tum(tmp_path / "b.tum")


def test_tum_missing_file(tmp_path):
    with pytest.raises(FileFormatError, match="nope.tum"):
        read_tum(tmp_path / "nope.tum")


def test_trajectory_validation():
    T = np.repeat(np.eye(4)[None], 3, axis=0)
    with pytest.raises(TimestampError, match=r"t\[2\]"):
        Trajectory([0.0, 1.0, 0.5], T)
    with pytest.raises(TimestampError, match="not finite"):
        Trajectory([0.0, np.nan, 2.0], T)
    bad = T.copy()
    bad[1, :3, :3] *= 1.5
    with pytest.raises(PoseError, match="pose 1"):
        Trajectory([0.0, 1.0, 2.0], bad)
    with pytest.raises(InputError, match="2 times but 3 poses"):
        Trajectory([0.0, 1.0], T)
    with pytest.raises(InputError, match="shape"):
        Trajectory([0.0, 1.0, 2.0], np.zeros((3, 3, 3)))


def test_trajectory_immutable_and_slicing():
    tr = straight(length_m=10, speed_mps=2.0, fps=10)
    with pytest.raises(ValueError):
        tr.t_s[0] = 5
    sub = tr[2:5]
    assert len(sub) == 3 and sub.t_s[0] == tr.t_s[2]
    assert len(tr[-1]) == 1 and tr[-1].t_s[0] == tr.t_s[-1]
    np.testing.assert_allclose(tr.at(tr.t_s[3]), tr.T_world_cam[3], atol=1e-12)


def test_straight_constant_speed():
    tr = straight(length_m=20.0, speed_mps=1.6667, fps=25, heading_deg=30, height_m=1.4)
    step = np.linalg.norm(np.diff(tr.positions, axis=0), axis=1)
    np.testing.assert_allclose(step, 1.6667 / 25, atol=1e-6)
    assert np.all(np.abs(tr.positions[:, 2] - 1.4) < 1e-12)
    fwd = tr.T_world_cam[:, :3, 2]
    np.testing.assert_allclose(fwd, np.broadcast_to([math.cos(math.radians(30)), math.sin(math.radians(30)), 0], fwd.shape), atol=1e-12)
    np.testing.assert_allclose(tr.speeds(), 1.6667, atol=1e-6)
    assert tr.path_length_m() == pytest.approx(20.0, abs=1.6667 / 25)


def test_loop_closes_constant_speed_radius_and_tangent_heading():
    r = 5.0
    tr = loop(SQUARE, speed_mps=2.0, corner_radius_m=r, fps=25)
    p = tr.positions[:, :2]
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    # chords on arcs are slightly shorter than the arc: 2 r sin(s / 2r)
    s = 2.0 / 25
    assert np.all(step <= s + 1e-9)
    assert np.all(step >= 2 * r * math.sin(s / (2 * r)) - 1e-6)
    # closes: next step after the last frame returns to the start
    rp = RoundedPath(SQUARE, r, closed=True)
    assert rp.length_m == pytest.approx(2 * (40 + 30) - 4 * (2 * r - math.pi * r / 2), abs=1e-9)
    gap = np.linalg.norm(p[0] - p[-1])
    assert gap <= s + 1e-9
    # corner radius: points near the first corner (40, 0) lie on a circle of radius r around (35, 5)
    near = np.linalg.norm(p - [40, 0], axis=1) < r * 0.9
    d = np.linalg.norm(p[near] - [40 - r, r], axis=1)
    np.testing.assert_allclose(d, r, atol=1e-9)
    # heading tangent to the path, smooth
    fwd = tr.T_world_cam[:, :2, 2]
    tang = np.gradient(p, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    cos = np.sum(fwd * tang, axis=1)
    assert cos[1:-1].min() > 0.999
    dpsi = np.degrees(np.arccos(np.clip(np.sum(fwd[1:] * fwd[:-1], axis=1), -1, 1)))
    assert dpsi.max() < np.degrees(s / r) + 1e-6  # no jumps: at most the arc's per-frame turn


def test_loop_locked_orientation():
    tr = loop(SQUARE, speed_mps=2.0, corner_radius_m=3, fps=25, orientation="locked", locked_heading_deg=90)
    R = tr.rotations
    np.testing.assert_allclose(R, np.broadcast_to(R[0], R.shape), atol=1e-15)
    np.testing.assert_allclose(R[0][:, 2], [0, 1, 0], atol=1e-12)


def test_pitch_and_camera_axes():
    tr = straight(n_frames=2, speed_mps=1, pitch_deg=10)
    R = tr.rotations[0]
    assert R[2, 2] == pytest.approx(math.sin(math.radians(10)))  # looks up
    assert R[:, 1] @ [0, 0, 1] < 0  # image down is world down-ish
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_generator_bad_arguments():
    with pytest.raises(InputError, match="too large"):
        loop(SQUARE, corner_radius_m=50)
    with pytest.raises(InputError, match="speed_mps"):
        loop(SQUARE, speed_mps=-1)
    with pytest.raises(InputError, match="orientation"):
        loop(SQUARE, orientation="spin")
    with pytest.raises(InputError, match="waypoints"):
        loop([[0, 0], [1, 1]])
    with pytest.raises(InputError, match="exactly one"):
        straight(length_m=1, n_frames=3)


def test_blender_camera_json(tmp_path):
    # camera at (1, 2, 3) looking along +Y (Blender: rotation X = 90 deg)
    Rx = geo.rotation_about_axis([1, 0, 0], math.radians(90))
    frames = []
    for f in range(1, 6):
        M = geo.make_pose(Rx, [1.0, 2.0 + 0.1 * f, 3.0]) @ np.diag([2.0, 2.0, 2.0, 1.0])  # scaled object
        frames.append({"frame": f, "matrix_world": M.tolist()})
    d = {"format": "bslam-blender-camera", "version": 1, "fps": 25, "frame_start": 1, "lens_mm": 36,
         "sensor_width_mm": 36, "sensor_height_mm": 24, "sensor_fit": "AUTO", "resolution_x": 640,
         "resolution_y": 480, "frames": frames}
    p = tmp_path / "cam.json"
    p.write_text(json.dumps(d))
    tr, cam = read_blender_camera_json(p)
    np.testing.assert_allclose(tr.t_s, np.arange(5) / 25)
    np.testing.assert_allclose(tr.T_world_cam[:, :3, 2], np.broadcast_to([0, 1, 0], (5, 3)), atol=1e-12)  # forward
    np.testing.assert_allclose(tr.T_world_cam[:, :3, 1], np.broadcast_to([0, 0, -1], (5, 3)), atol=1e-12)  # down
    assert cam.fx_px == pytest.approx(640.0)
    bad = dict(d, fps=0)
    p.write_text(json.dumps(bad))
    with pytest.raises(FileFormatError, match="fps"):
        read_blender_camera_json(p)
    p.write_text("{not json")
    with pytest.raises(FileFormatError, match="cam.json:1: invalid JSON"):
        read_blender_camera_json(p)
