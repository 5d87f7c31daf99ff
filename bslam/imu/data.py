"""The :class:`ImuData` type: a time series of gyroscope and accelerometer samples.

Frames and units: the IMU is a body of its own, at ``T_cam_imu`` (IMU -> camera 0, Kalibr's convention;
``meta['T_cam_imu']``, 16 numbers row-major) with Kalibr's time offset ``meta['time_offset_s']``
(``t_imu = t_cam + time_offset_s``); data without them (bslam's first CSV format) had the IMU at the camera
(identity, CV axes). ``t_s`` are the IMU clock's stamps. ``gyro_radps`` is the angular velocity of the body relative to the
world, in the body frame [rad/s]; ``accel_mps2`` is the specific force ``R_world_body^T (a_world - g_world)``
in the body frame [m/s^2] (an IMU at rest, z up, reads ``+g`` on its up axis). World = bslam's
(Z up), gravity ``g_world = (0, 0, -gravity_mps2)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bslam.errors import InputError
from bslam.trajectory import validate_times

__all__ = ["ImuData", "GRAVITY_MPS2"]

#: Standard gravity [m/s^2] (the default magnitude of g_world).
GRAVITY_MPS2 = 9.80665


def _vec3(a, n: int, name: str) -> np.ndarray:
    arr = np.array(a, dtype=np.float64, copy=True)
    if arr.shape != (n, 3):
        raise InputError(f"ImuData.{name}: expected shape ({n}, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"ImuData.{name}: values must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class ImuData:
    """IMU samples ``(M,)``.

    Attributes
    ----------
    t_s : (M,) sample times [s], strictly increasing (the frames' clock)
    gyro_radps : (M,3) measured angular rate, body frame [rad/s]
    accel_mps2 : (M,3) measured specific force, body frame [m/s^2]
    gyro_bias_radps, accel_bias_mps2 : optional (M,3) true total biases (simulation only)
    meta : free-form (rate, gravity, error model, seed)
    """

    t_s: np.ndarray
    gyro_radps: np.ndarray
    accel_mps2: np.ndarray
    gyro_bias_radps: np.ndarray | None = None
    accel_bias_mps2: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        t = validate_times(self.t_s, "ImuData.t_s")
        t.setflags(write=False)
        object.__setattr__(self, "t_s", t)
        n = len(t)
        for name in ("gyro_radps", "accel_mps2"):
            object.__setattr__(self, name, _vec3(getattr(self, name), n, name))
        for name in ("gyro_bias_radps", "accel_bias_mps2"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _vec3(getattr(self, name), n, name))
        object.__setattr__(self, "meta", dict(self.meta))

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def rate_hz(self) -> float:
        """Sample rate [Hz]: the rate the data records it was sampled at (``meta['rate_hz']``, a simulation's
        setting) when the stamps agree with it to 1e-6, else the median of the stamps' intervals (``nan``
        for a single sample). So a 200 Hz IMU reads 200.0, not the 200.00000000000426 that float stamps give."""
        if len(self) < 2:
            return float("nan")
        measured = float(1.0 / np.median(np.diff(self.t_s)))
        said = self.meta.get("rate_hz") if isinstance(self.meta, dict) else None
        if isinstance(said, (int, float)) and said > 0 and abs(measured / float(said) - 1.0) < 1e-6:
            return float(said)
        return measured

    @property
    def T_cam_imu(self) -> np.ndarray | None:
        """(4,4) IMU -> camera 0, or ``None`` when the data does not say where the IMU is."""
        v = self.meta.get("T_cam_imu")
        return None if v is None else np.array(v, dtype=np.float64).reshape(4, 4)

    @property
    def time_offset_s(self) -> float:
        """Kalibr's ``timeshift_cam_imu`` [s] (``t_imu = t_cam + offset``; 0 when not recorded)."""
        return float(self.meta.get("time_offset_s", 0.0))

    @property
    def gravity_mps2(self) -> float:
        return float(self.meta.get("gravity_mps2", GRAVITY_MPS2))

    def slice_time(self, t_start_s: float, t_end_s: float) -> ImuData:
        """Samples with ``t_start_s <= t <= t_end_s``."""
        m = (self.t_s >= t_start_s) & (self.t_s <= t_end_s)
        return ImuData(self.t_s[m], self.gyro_radps[m], self.accel_mps2[m],
                       None if self.gyro_bias_radps is None else self.gyro_bias_radps[m],
                       None if self.accel_bias_mps2 is None else self.accel_bias_mps2[m], self.meta)
