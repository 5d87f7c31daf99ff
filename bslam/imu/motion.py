"""Body kinematics (pose, velocity, acceleration, angular rate) of a trajectory at any times.

Two sources, both smooth where the IMU needs derivatives:

* analytic: trajectories made by :func:`bslam.trajectory.generators.path` (and ``loop``,
  ``straight``) carry ``meta['motion']``; :func:`bslam.trajectory.generators.path_motion` gives
  exact velocity, acceleration and angular rate. It is used only when it reproduces the
  trajectory's own poses (a transformed or edited trajectory falls back to the spline).
* spline: any other trajectory (a TUM or Blender file) is fitted with a cubic spline through the
  positions (scipy ``CubicSpline``, not-a-knot ends, C2) and a rotation spline through the
  orientations (scipy ``RotationSpline``: continuous angular rate and acceleration). Both pass
  exactly through the poses, so the IMU describes the motion the renderer saw between frames.

Outside the trajectory's time span (the IMU's margin before the first and after the last frame,
``extrapolate=True``) the motion continues from the nearest end with that end's world acceleration and
body angular rate held constant: ``p = p_e + v_e dt + a_e dt^2 / 2``, ``R = R_e exp(dt [omega_e]x)``
(angular acceleration 0). Inside the span nothing changes.

:func:`body_kinematics` moves the kinematics to a body rigidly attached to the camera (the IMU at
``T_cam_imu``), with the lever arm's tangential and centripetal terms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bslam.errors import InputError
from bslam.trajectory import Trajectory

__all__ = ["Kinematics", "trajectory_kinematics", "spline_kinematics", "analytic_kinematics", "body_kinematics",
           "KINEMATICS_METHODS"]

KINEMATICS_METHODS = ("auto", "analytic", "spline")
_MATCH_TOL_M = 1e-6
_MATCH_TOL_RAD = 1e-6


@dataclass(frozen=True, eq=False)
class Kinematics:
    """Motion of a rigid body (the camera, or the IMU via :func:`body_kinematics`) at ``t_s (M,)``.

    ``p_world (M,3)`` [m], ``v_world (M,3)`` [m/s], ``a_world (M,3)`` [m/s^2] (of the body's origin),
    ``R_world_body (M,3,3)``, ``omega_body (M,3)`` [rad/s] (angular velocity in the body frame),
    ``method``: "analytic" or "spline"; ``alpha_body (M,3)`` [rad/s^2] (angular acceleration in the body frame,
    the time derivative of ``omega_body``).
    """

    t_s: np.ndarray
    p_world: np.ndarray
    v_world: np.ndarray
    a_world: np.ndarray
    R_world_body: np.ndarray
    omega_body: np.ndarray
    method: str
    alpha_body: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_s)


def _query(traj: Trajectory, t_s) -> np.ndarray:
    t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    lo, hi = traj.t_s[0], traj.t_s[-1]
    if len(t) and (t.min() < lo - 1e-9 or t.max() > hi + 1e-9):
        raise InputError(f"kinematics: query times [{t.min():.6f}, {t.max():.6f}] s outside the trajectory's "
                         f"[{lo:.6f}, {hi:.6f}] s")
    return np.clip(t, lo, hi)


def spline_kinematics(traj: Trajectory, t_s) -> Kinematics:
    """Kinematics of the splines through the trajectory's poses (needs >= 4 poses)."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, RotationSpline

    if len(traj) < 4:
        raise InputError(f"kinematics: a spline through the poses needs at least 4 poses, got {len(traj)}")
    t = _query(traj, t_s)
    ps = CubicSpline(traj.t_s, traj.positions, axis=0, bc_type="not-a-knot")
    rs = RotationSpline(traj.t_s, Rotation.from_matrix(traj.rotations))
    R = rs(t).as_matrix()
    omega_body = rs(t, 1)  # scipy's rotation-spline rate is in the rotating (body) frame
    alpha_body = rs(t, 2)  # its derivative (body frame too: d/dt R^T w_world = R^T alpha_world)
    return Kinematics(t, ps(t), ps(t, 1), ps(t, 2), R, np.asarray(omega_body, dtype=np.float64), "spline",
                      np.asarray(alpha_body, dtype=np.float64).reshape(len(t), 3))


def analytic_kinematics(traj: Trajectory, t_s) -> Kinematics:
    """Exact kinematics of a generated trajectory (``meta['motion']``); :class:`InputError` if it has none
    or if the analytic motion does not reproduce the trajectory's poses."""
    from bslam.trajectory.generators import path_motion

    spec = traj.meta.get("motion")
    if not isinstance(spec, dict):
        raise InputError(f"kinematics: trajectory {traj.name!r} has no analytic motion (meta['motion'])")
    own = path_motion(spec, traj.t_s)
    dp = np.max(np.linalg.norm(own["p_world"] - traj.positions, axis=1))
    dR = np.max(np.abs(own["R_world_cam"] - traj.rotations))
    if dp > _MATCH_TOL_M or dR > _MATCH_TOL_RAD:
        raise InputError(f"kinematics: meta['motion'] of {traj.name!r} does not reproduce its poses "
                         f"(max {dp:.3g} m, {dR:.3g} in R): the trajectory was edited after generation")
    t = _query(traj, t_s)
    m = path_motion(spec, t)
    R = m["R_world_cam"]
    omega_body = np.einsum("nji,nj->ni", R, m["omega_world"])
    alpha_body = np.einsum("nji,nj->ni", R, m["alpha_world"])  # d/dt (R^T w) = R^T alpha - w_b x w_b = R^T alpha
    return Kinematics(t, m["p_world"], m["v_world"], m["a_world"], R, omega_body, "analytic", alpha_body)


def trajectory_kinematics(traj: Trajectory, t_s, method: str = "auto", extrapolate: bool = False) -> Kinematics:
    """Kinematics at ``t_s``: ``"analytic"``, ``"spline"``, or ``"auto"`` (analytic when the trajectory
    has a matching ``meta['motion']``, else the spline). ``extrapolate``: times outside the trajectory
    continue its end motion (module docstring) instead of raising :class:`InputError`."""
    if method not in KINEMATICS_METHODS:
        raise InputError(f"kinematics method must be one of {', '.join(KINEMATICS_METHODS)}, got {method!r}")
    if extrapolate:
        return _extrapolated(traj, t_s, method)
    return _inside(traj, t_s, method)


def _extrapolated(traj: Trajectory, t_s, method: str) -> Kinematics:
    from bslam import geometry as geo

    t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    lo, hi = float(traj.t_s[0]), float(traj.t_s[-1])
    kin = _inside(traj, np.clip(t, lo, hi), method)
    p, v, a = np.array(kin.p_world), np.array(kin.v_world), np.array(kin.a_world)
    R, w = np.array(kin.R_world_body), np.array(kin.omega_body)
    alpha = np.zeros_like(w) if kin.alpha_body is None else np.array(kin.alpha_body)
    out = (t < lo) | (t > hi)
    if np.any(out):
        dt = np.where(t < lo, t - lo, t - hi)[out][:, None]
        p[out] = p[out] + v[out] * dt + 0.5 * a[out] * dt * dt
        v[out] = v[out] + a[out] * dt
        R[out] = R[out] @ geo.rotation_from_rotvec(w[out] * dt)
        alpha[out] = 0.0
    return Kinematics(t, p, v, a, R, w, kin.method, alpha)


def body_kinematics(kin: Kinematics, T_cam_body) -> Kinematics:
    """Kinematics of a body rigidly attached to the moving one at ``T_cam_body`` (body -> camera; e.g. the IMU).

    With ``r = t(T_cam_body)`` (lever arm, camera frame), ``R_cb = R(T_cam_body)``, camera rate ``w`` and
    angular acceleration ``alpha`` (camera frame)::

        p_b = p + R r        v_b = v + R (w x r)        a_b = a + R (alpha x r + w x (w x r))
        R_world_b = R R_cb   w_b = R_cb^T w             alpha_b = R_cb^T alpha

    ``kin.alpha_body`` must be known (both kinematics sources give it).
    """
    T = np.asarray(T_cam_body, dtype=np.float64)
    if T.shape != (4, 4):
        raise InputError(f"body_kinematics: T_cam_body must be (4,4), got {T.shape}")
    if kin.alpha_body is None:
        raise InputError("body_kinematics: the kinematics carry no angular acceleration")
    R_cb, r = T[:3, :3], T[:3, 3]
    R = kin.R_world_body
    w, al = kin.omega_body, kin.alpha_body
    wr = np.cross(w, r)
    lever_v = np.einsum("nij,nj->ni", R, wr)
    lever_a = np.einsum("nij,nj->ni", R, np.cross(al, r) + np.cross(w, wr))
    return Kinematics(np.array(kin.t_s), kin.p_world + R @ r, kin.v_world + lever_v, kin.a_world + lever_a,
                      R @ R_cb, w @ R_cb, kin.method, al @ R_cb)


def _inside(traj: Trajectory, t_s, method: str) -> Kinematics:
    if method == "spline":
        return spline_kinematics(traj, t_s)
    if method == "analytic":
        return analytic_kinematics(traj, t_s)
    if isinstance(traj.meta.get("motion"), dict):
        try:
            return analytic_kinematics(traj, t_s)
        except InputError:
            pass
    return spline_kinematics(traj, t_s)
