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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bslam.errors import InputError
from bslam.trajectory import Trajectory

__all__ = ["Kinematics", "trajectory_kinematics", "spline_kinematics", "analytic_kinematics", "KINEMATICS_METHODS"]

KINEMATICS_METHODS = ("auto", "analytic", "spline")
_MATCH_TOL_M = 1e-6
_MATCH_TOL_RAD = 1e-6


@dataclass(frozen=True, eq=False)
class Kinematics:
    """Body (= camera) motion at ``t_s (M,)``.

    ``p_world (M,3)`` [m], ``v_world (M,3)`` [m/s], ``a_world (M,3)`` [m/s^2] (of the camera centre),
    ``R_world_body (M,3,3)``, ``omega_body (M,3)`` [rad/s] (angular velocity in the body frame),
    ``method``: "analytic" or "spline".
    """

    t_s: np.ndarray
    p_world: np.ndarray
    v_world: np.ndarray
    a_world: np.ndarray
    R_world_body: np.ndarray
    omega_body: np.ndarray
    method: str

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
    return Kinematics(t, ps(t), ps(t, 1), ps(t, 2), R, np.asarray(omega_body, dtype=np.float64), "spline")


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
    return Kinematics(t, m["p_world"], m["v_world"], m["a_world"], R, omega_body, "analytic")


def trajectory_kinematics(traj: Trajectory, t_s, method: str = "auto") -> Kinematics:
    """Kinematics at ``t_s``: ``"analytic"``, ``"spline"``, or ``"auto"`` (analytic when the trajectory
    has a matching ``meta['motion']``, else the spline)."""
    if method not in KINEMATICS_METHODS:
        raise InputError(f"kinematics method must be one of {', '.join(KINEMATICS_METHODS)}, got {method!r}")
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
