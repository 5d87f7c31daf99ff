"""IMU simulation: ideal gyroscope and accelerometer from a trajectory's kinematics, plus errors.

Timing: samples at ``t_0 + k / rate_hz`` for ``k = 0, 1, ...`` up to the last frame time, on the
frames' clock (``t_0`` = the first frame). With a rate that is a multiple of the frame rate every
frame time is a sample time. The renderer's rolling-shutter row times and exposure sub-poses are
taken from the same trajectory, so the IMU describes exactly the motion the frames show.

Ideal values (body = camera frame; see :mod:`bslam.imu.data`)::

    gyro  = omega_body
    accel = R_world_body^T (a_world - g_world),   g_world = (0, 0, -g)
"""

from __future__ import annotations

import math

import numpy as np

from bslam.errors import InputError
from bslam.imu.data import ImuData
from bslam.imu.model import ImuConfig, apply_errors_arrays
from bslam.imu.motion import Kinematics, trajectory_kinematics
from bslam.limits import check_limit
from bslam.trajectory import Trajectory

__all__ = ["imu_times", "ideal_imu", "simulate_imu"]


def imu_times(t_start_s: float, t_end_s: float, rate_hz: float) -> np.ndarray:
    """Sample times ``t_start_s + k / rate_hz`` in ``[t_start_s, t_end_s]`` (``(M,)`` [s])."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise InputError(f"rate_hz must be positive, got {rate_hz!r}")
    if not (math.isfinite(t_start_s) and math.isfinite(t_end_s)):
        raise InputError(f"IMU: sample span [{t_start_s}, {t_end_s}] s is not finite")
    n_f = math.floor((t_end_s - t_start_s) * rate_hz + 1e-9) + 1  # never past t_end_s by more than 1e-9 s
    check_limit("imu_samples", n_f, f"IMU at {rate_hz:g} Hz over {t_end_s - t_start_s:.6g} s (the trajectory's "
                                    f"first to last pose) would be")
    n = int(n_f)
    if n < 2:
        raise InputError(f"IMU: [{t_start_s}, {t_end_s}] s is shorter than one sample period at {rate_hz} Hz")
    return t_start_s + np.arange(n) / rate_hz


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
    traj : ground truth (camera = IMU body)
    config : :class:`ImuConfig`; ``config.ideal()`` for noise-free samples
    rng : every random draw comes from it (see :mod:`bslam.imu.model` for the order)
    method : kinematics source, "auto" | "analytic" | "spline" (:func:`bslam.imu.motion.trajectory_kinematics`)
    """
    if not isinstance(rng, np.random.Generator):
        raise InputError("simulate_imu: rng must be a numpy.random.Generator")
    cfg = ImuConfig() if config is None else config
    t = imu_times(float(traj.t_s[0]), float(traj.t_s[-1]), cfg.rate_hz)
    kin = trajectory_kinematics(traj, t, method)
    w, f = ideal_imu(kin, cfg.gravity_mps2)
    e = apply_errors_arrays(w, f, cfg, rng)
    meta = {"rate_hz": cfg.rate_hz, "gravity_mps2": cfg.gravity_mps2, "kinematics": kin.method,
            "config": cfg.to_dict(), "gyro_matrix": e["gyro_matrix"].tolist(),
            "accel_matrix": e["accel_matrix"].tolist(), "trajectory": traj.name}
    return ImuData(t, e["gyro"], e["accel"], e["gyro_bias"], e["accel_bias"], meta)
