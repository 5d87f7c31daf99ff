import numpy as np
import pytest

from bslam import geometry as geo
from bslam.errors import InputError, PoseError


def random_poses(rng, n):
    q = rng.normal(size=(n, 4))
    R = geo.rotation_from_quat_xyzw(q)
    t = rng.normal(scale=10, size=(n, 3))
    return geo.make_pose(R, t)


def test_compose_invert_identity():
    rng = np.random.default_rng(0)
    T = random_poses(rng, 50)
    I = geo.compose(T, geo.invert(T))
    np.testing.assert_allclose(I, np.broadcast_to(np.eye(4), I.shape), atol=1e-12)
    np.testing.assert_allclose(geo.invert(geo.invert(T)), T, atol=1e-12)


def test_inputs_not_mutated():
    rng = np.random.default_rng(1)
    T = random_poses(rng, 3)
    T0 = T.copy()
    geo.invert(T)
    geo.mitsuba_from_cv(T)
    geo.validate_poses(T)
    geo.interpolate_poses([0.0, 1.0, 2.0], T, [0.5])
    np.testing.assert_array_equal(T, T0)


def test_quaternion_round_trip_and_double_cover():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = geo.rotation_from_quat_xyzw(q)
    R_neg = geo.rotation_from_quat_xyzw(-q)
    np.testing.assert_allclose(R, R_neg, atol=1e-14)
    q2 = geo.quat_xyzw_from_rotation(R)
    assert np.all(q2[:, 3] >= 0)
    # same rotation up to sign
    same = np.minimum(np.abs(q2 - q).max(axis=1), np.abs(q2 + q).max(axis=1))
    assert same.max() < 1e-12
    assert geo.is_rotation(R).all()


def test_quaternion_near_180_degrees():
    for axis in np.eye(3):
        R = geo.rotation_about_axis(axis, np.pi - 1e-9)
        q = geo.quat_xyzw_from_rotation(R)
        np.testing.assert_allclose(geo.rotation_from_quat_xyzw(q), R, atol=1e-12)


def test_known_quaternion():
    # 90 deg about z: xyzw = (0, 0, sin45, cos45)
    R = geo.rotation_about_axis([0, 0, 1], np.pi / 2)
    np.testing.assert_allclose(geo.quat_xyzw_from_rotation(R), [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-15)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_validate_rejects_bad_poses():
    T = np.eye(4)
    bad = T.copy()
    bad[0, 0] = np.nan
    with pytest.raises(PoseError, match="non-finite"):
        geo.validate_poses(bad, "T_world_cam")
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(PoseError, match="det"):
        geo.validate_poses(mirror, "T_world_cam")
    scaled = np.diag([2.0, 2.0, 2.0, 1.0])
    with pytest.raises(PoseError, match="pose 0"):
        geo.validate_poses(scaled)
    row = np.eye(4)
    row[3, 0] = 1
    with pytest.raises(PoseError, match="last row"):
        geo.validate_poses(row)
    with pytest.raises(InputError, match="shape"):
        geo.validate_poses(np.eye(3), "poses")


def test_mitsuba_conversion_matches_mitsuba_look_at():
    from bslam.backend import mitsuba

    mi = mitsuba()
    rng = np.random.default_rng(3)
    for _ in range(10):
        eye = rng.normal(scale=5, size=3)
        target = eye + rng.normal(size=3)
        up = np.array([0.0, 0.0, 1.0])
        T_cv = geo.look_at_cv(eye, target, up)
        T_mi_expected = np.array(
            mi.ScalarTransform4f().look_at(origin=eye.tolist(), target=target.tolist(), up=up.tolist()).matrix,
            dtype=np.float64,
        )
        T_mi = geo.mitsuba_from_cv(T_cv)
        np.testing.assert_allclose(T_mi, T_mi_expected, atol=1e-5)
        np.testing.assert_allclose(geo.cv_from_mitsuba(T_mi_expected), T_cv, atol=1e-5)
        # semantic check: CV +z is the viewing direction, CV +y points down (against up)
        fwd = (target - eye) / np.linalg.norm(target - eye)
        np.testing.assert_allclose(T_cv[:3, 2], fwd, atol=1e-12)
        assert T_cv[:3, 1] @ up < 0


def test_blender_conversion():
    # A Blender camera looks down its -Z with +Y up; our CV camera looks down +Z with +Y down.
    T_cv = geo.look_at_cv([0, 0, 0], [1, 0, 0])
    T_bl = geo.blender_from_cv(T_cv)
    np.testing.assert_allclose(-T_bl[:3, 2], [1, 0, 0], atol=1e-12)  # -Z_blender = view direction
    np.testing.assert_allclose(T_bl[:3, 1], [0, 0, 1], atol=1e-12)  # +Y_blender = world up
    np.testing.assert_allclose(geo.cv_from_blender(T_bl), T_cv, atol=1e-15)


def test_yup_conversion():
    p = np.array([1.0, 2.0, 3.0, 1.0])
    np.testing.assert_allclose(geo.T_YUP_FROM_ZUP @ p, [1.0, 3.0, -2.0, 1.0])
    assert geo.is_rotation(geo.T_YUP_FROM_ZUP[:3, :3])


def test_interpolation_endpoints_midpoint_and_vectorised():
    R0 = np.eye(3)
    R1 = geo.rotation_about_axis([0, 0, 1], np.radians(90))
    T = geo.make_pose(np.stack([R0, R1]), np.array([[0.0, 0, 0], [2.0, 4, 6]]))
    out = geo.interpolate_poses([0.0, 1.0], T, [0.0, 0.25, 0.5, 1.0])
    np.testing.assert_allclose(out[0], T[0], atol=1e-12)
    np.testing.assert_allclose(out[3], T[1], atol=1e-12)
    np.testing.assert_allclose(out[2, :3, 3], [1.0, 2.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(geo.rotation_angle_deg(out[1, :3, :3]), 22.5, atol=1e-9)
    np.testing.assert_allclose(out[2, :3, :3], geo.rotation_about_axis([0, 0, 1], np.radians(45)), atol=1e-12)
    with pytest.raises(InputError, match="outside"):
        geo.interpolate_poses([0.0, 1.0], T, [1.5])
    ext = geo.interpolate_poses([0.0, 1.0], T, [2.0], extrapolate=True)
    np.testing.assert_allclose(ext[0, :3, 3], [4.0, 8.0, 12.0], atol=1e-12)
    np.testing.assert_allclose(geo.rotation_angle_deg(ext[0, :3, :3]), 180.0, atol=1e-6)


def test_slerp_shortest_arc():
    q0 = np.array([0, 0, 0, 1.0])
    q1 = -geo.quat_xyzw_from_rotation(geo.rotation_about_axis([1, 0, 0], 0.2))
    qm = geo.slerp(q0, q1, 0.5)
    np.testing.assert_allclose(geo.rotation_from_quat_xyzw(qm), geo.rotation_about_axis([1, 0, 0], 0.1), atol=1e-12)


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(4)
    src = rng.normal(scale=20, size=(100, 3))
    R = geo.rotation_from_quat_xyzw(rng.normal(size=4))
    s, t = 0.37, np.array([3.0, -7.0, 11.0])
    dst = s * src @ R.T + t
    sim = geo.umeyama(src, dst)
    assert abs(sim.scale - s) < 1e-9
    np.testing.assert_allclose(sim.R, R, atol=1e-9)
    np.testing.assert_allclose(sim.t, t, atol=1e-9)
    np.testing.assert_allclose(sim.apply_points(src), dst, atol=1e-9)
    se3 = geo.umeyama(src, src @ R.T + t, with_scale=False)
    assert se3.scale == 1.0
    np.testing.assert_allclose(se3.R, R, atol=1e-9)


def test_umeyama_yaw_only():
    rng = np.random.default_rng(5)
    src = rng.normal(scale=5, size=(50, 3))
    R = geo.rotation_about_axis([0, 0, 1], np.radians(33))
    dst = 2.0 * src @ R.T + [1, 2, 3]
    sim = geo.umeyama(src, dst, yaw_only=True)
    np.testing.assert_allclose(sim.R, R, atol=1e-9)
    assert abs(sim.scale - 2.0) < 1e-9
    with pytest.raises(InputError):
        geo.umeyama(np.zeros((5, 3)), np.zeros((5, 3)))
    with pytest.raises(InputError, match="N,3"):
        geo.umeyama(np.zeros((5, 3)), np.zeros((4, 3)))
