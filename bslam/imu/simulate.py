"""IMU simulation: ideal gyroscope and accelerometer from a trajectory's kinematics, plus errors.

Timing: the IMU's stamps are ``s_k = t_0 - n / rate_hz + k / rate_hz`` from ``n = ceil(margin_s * rate_hz)``
samples before the first frame time ``t_0`` to ``margin_s`` after the last one, on the IMU's clock. The
sample stamped ``s_k`` measures the motion at the frames' time ``s_k - time_offset_s`` (Kalibr's
``t_imu = t_cam + timeshift_cam_imu``). With a rate that is a multiple of the frame rate and no time offset,
every frame time is a sample time. Before the first and after the last pose the motion is extrapolated
(:mod:`bslam.imu.motion`). The renderer's rolling-shutter row times and exposure sub-poses are taken from
the same trajectory, so the IMU describes exactly the motion the frames show.

Ideal values, in the IMU body frame at ``T_world_imu = T_world_cam @ T_cam_imu`` (see :mod:`bslam.imu.data`;
the IMU's own velocity and acceleration include the lever arm, :func:`bslam.imu.motion.body_kinematics`)::

    gyro  = omega_imu
    accel = R_world_imu^T (a_imu_world - g_world),   g_world = (0, 0, -g)
"""

from __future__ import annotations

import math

import numpy as np

from bslam.errors import InputError
from bslam.imu.data import ImuData
from bslam.imu.model import ImuConfig, apply_errors_arrays
from bslam.imu.motion import Kinematics, body_kinematics, trajectory_kinematics
from bslam.limits import check_limit
from bslam.trajectory import Trajectory

__all__ = ["imu_times", "imu_stamps", "imu_kinematics", "ideal_imu", "simulate_imu"]


def imu_times(t_start_s: float, t_end_s: float, rate_hz: float) -> np.ndarray:
    """Sample times ``t_start_s + k / rate_hz`` in ``[t_start_s, t_end_s]`` (``(M,)`` [s])."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise InputError(f"rate_hz must be positive, got {rate_hz!r}")
    if not (math.isfinite(t_start_s) and math.isfinite(t_end_s)):
        raise InputError(f"IMU: sample span [{t_start_s}, {t_end_s}] s is not finite")
    n_f = math.floor((t_end_s - t_start_s) * rate_hz + 1e-9) + 1  # never past t_end_s by more than 1e-9 s
    check_limit("imu_samples", n_f, f"IMU at {rate_hz:g} Hz over {t_end_s - t_start_s:.6g} s (the trajectory's "
                                    f"first to last pose, with the IMU's margins) would be")
    n = int(n_f)
    if n < 2:
        raise InputError(f"IMU: [{t_start_s}, {t_end_s}] s is shorter than one sample period at {rate_hz} Hz")
    return t_start_s + np.arange(n) / rate_hz


def imu_stamps(t_first_s: float, t_last_s: float, config: ImuConfig) -> np.ndarray:
    """The IMU clock's sample stamps ``(M,)`` [s] for frames from ``t_first_s`` to ``t_last_s`` (module docstring)."""
    n_pre = int(math.ceil(config.margin_s * config.rate_hz - 1e-9))
    start = t_first_s - n_pre / config.rate_hz
    return imu_times(start, t_last_s + config.margin_s, config.rate_hz)


def _turn_rate_jumps(traj: Trajectory) -> bool:
    """True if the trajectory's analytic motion turns with steps in its rate (a rounded path's line-arc joints)."""
    spec = traj.meta.get("motion")
    if not isinstance(spec, dict) or spec.get("generator") != "path" or spec.get("orientation") != "follow":
        return False
    from bslam.trajectory.generators import RoundedPath

    rp = RoundedPath(spec["waypoints_xy"], spec["corner_radius_m"], spec["closed"])
    return rp.n_arcs > 0


def imu_kinematics(traj: Trajectory, stamps_s, config: ImuConfig, method: str = "auto") -> Kinematics:
    """Kinematics of the IMU body (at ``config.T_cam_imu``) for the samples stamped ``stamps_s`` on its clock.

    A rounded path's analytic motion turns at a rate that steps where a line meets an arc (the path is C1: its
    curvature jumps): at a lever arm that is an instant jump of the IMU's velocity (``Δw x r``) that no
    accelerometer sample holds. With a lever arm, ``"auto"`` therefore takes the spline through the frame poses
    (C2: the step becomes a ramp over about two frame intervals, with the spline's small ringing around it; the
    spline passes through every frame pose) and ``"analytic"`` raises :class:`InputError`.
    """
    lever = float(np.linalg.norm(config.T_cam_imu_matrix[:3, 3]))
    if method in ("auto", "analytic") and lever > 0 and _turn_rate_jumps(traj):
        if method == "analytic":
            raise InputError(f"IMU kinematics: {traj.name!r} turns at a rate that steps at its corners (a rounded "
                             f"path); with the IMU's {lever:.3f} m lever arm its analytic velocity would jump there. "
                             "Use kinematics 'spline' (or 'auto'), or put the IMU at the camera (no lever arm)")
        return body_kinematics(_spline_with_vibration(traj, stamps_s, config), config.T_cam_imu_matrix)
    t_cam = np.asarray(stamps_s, dtype=np.float64) - config.time_offset_s
    kin = trajectory_kinematics(traj, t_cam, method, extrapolate=True)
    return body_kinematics(kin, config.T_cam_imu_matrix)


def _spline_with_vibration(traj: Trajectory, stamps_s, config: ImuConfig) -> Kinematics:
    """The spline through the poses for the slow motion; a generated vibration (too fast for a spline through
    the frames, a pure vertical translation) is taken out of the poses first and added back analytically."""
    from bslam import geometry as geo
    from bslam.trajectory.generators import vibration_motion

    t_cam = np.asarray(stamps_s, dtype=np.float64) - config.time_offset_s
    spec = traj.meta["motion"]
    z_f = vibration_motion(spec, traj.t_s)[0]
    if not np.any(z_f):
        return trajectory_kinematics(traj, t_cam, "spline", extrapolate=True)
    p = traj.positions.copy()
    p[:, 2] -= z_f
    base = Trajectory(traj.t_s, geo.make_pose(traj.rotations, p), name=traj.name)
    kin = trajectory_kinematics(base, t_cam, "spline", extrapolate=True)
    z, dz, ddz = vibration_motion(spec, t_cam)
    up = np.array([0.0, 0.0, 1.0])
    return Kinematics(kin.t_s, kin.p_world + z[:, None] * up, kin.v_world + dz[:, None] * up,
                      kin.a_world + ddz[:, None] * up, kin.R_world_body, kin.omega_body, "spline", kin.alpha_body)


def ideal_imu(kin: Kinematics, gravity_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free ``(gyro (M,3) [rad/s], accel (M,3) [m/s^2])`` in the body frame."""
    g_world = np.array([0.0, 0.0, -float(gravity_mps2)])
    f_world = kin.a_world - g_world
    accel = np.einsum("nji,nj->ni", kin.R_world_body, f_world)
    return np.array(kin.omega_body), accel


def simulate_imu(traj: Trajectory, config: ImuConfig | None = None, *, rng: np.random.Generator,
                 method: str = "auto") -> ImuData:
    """IMU samples along ``traj`` with the error model of ``config`` (default: ADIS16448 figures).

    Parameters
    ----------
    traj : ground truth of camera 0 (``T_world_cam``); the IMU sits at ``config.T_cam_imu``
    config : :class:`ImuConfig`; ``config.ideal()`` for noise-free samples (same mounting and clock)
    rng : every random draw comes from it (see :mod:`bslam.imu.model` for the order)
    method : kinematics source, "auto" | "analytic" | "spline" (:func:`bslam.imu.motion.trajectory_kinematics`)
    """
    if not isinstance(rng, np.random.Generator):
        raise InputError("simulate_imu: rng must be a numpy.random.Generator")
    cfg = ImuConfig() if config is None else config
    t = imu_stamps(float(traj.t_s[0]), float(traj.t_s[-1]), cfg)
    kin = imu_kinematics(traj, t, cfg, method)
    w, f = ideal_imu(kin, cfg.gravity_mps2)
    e = apply_errors_arrays(w, f, cfg, rng)
    meta = {"rate_hz": cfg.rate_hz, "gravity_mps2": cfg.gravity_mps2, "kinematics": kin.method,
            "config": cfg.to_dict(), "gyro_matrix": e["gyro_matrix"].tolist(),
            "accel_matrix": e["accel_matrix"].tolist(), "trajectory": traj.name,
            "T_cam_imu": list(cfg.T_cam_imu), "time_offset_s": cfg.time_offset_s,
            "frames_s": [float(traj.t_s[0]), float(traj.t_s[-1])]}
    return ImuData(t, e["gyro"], e["accel"], e["gyro_bias"], e["accel_bias"], meta)
