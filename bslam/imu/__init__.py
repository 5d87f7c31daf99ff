"""IMU: the :class:`ImuData` type, a gyroscope + accelerometer simulator from a trajectory's kinematics,
a MEMS error model, CSV files, strapdown integration and Allan-deviation analysis.

The IMU is a body of its own at ``T_cam_imu`` (IMU -> camera 0) with a time offset; see :mod:`bslam.imu.data`.
"""

from bslam.imu.allan import allan_deviation, fit_noise_figures, log_taus
from bslam.imu.data import GRAVITY_MPS2, ImuData
from bslam.imu.integrate import integrate_imu
from bslam.imu.io import read_imu_csv, write_imu_csv
from bslam.imu.model import ADIS16448, IDEAL_IMU, ImuConfig
from bslam.imu.motion import Kinematics, trajectory_kinematics
from bslam.imu.simulate import ideal_imu, imu_times, simulate_imu

__all__ = [
    "allan_deviation",
    "fit_noise_figures",
    "log_taus",
    "GRAVITY_MPS2",
    "ImuData",
    "integrate_imu",
    "read_imu_csv",
    "write_imu_csv",
    "ADIS16448",
    "IDEAL_IMU",
    "ImuConfig",
    "Kinematics",
    "trajectory_kinematics",
    "ideal_imu",
    "imu_times",
    "simulate_imu",
]
