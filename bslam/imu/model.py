"""IMU settings and error model (:class:`ImuConfig`), with a common MEMS unit's figures as defaults.

Error model (per axis, each part optional; ``dt = 1 / rate_hz``)::

    gyro_k  = (I + S_g + M_g) w_k + b_g,k + n_g,k         w_k: true body angular rate [rad/s]
    accel_k = (I + S_a + M_a) f_k + b_a,k + n_a,k         f_k: true specific force [m/s^2]
    n_k     ~ N(0, sigma_n^2 / dt)                        white noise, density sigma_n [unit/sqrt(Hz)]
    b_k     = b_fixed + b_turn_on + sum_{j<=k} N(0, sigma_b^2 dt)
                                                          bias random walk, density sigma_b [unit/s/sqrt(Hz)]
    b_turn_on ~ N(0, bias_sigma^2)                        constant (turn-on) bias, one draw per run
    S = diag(s),  s ~ N(0, scale_sigma^2)                 scale-factor errors (fraction)
    M: off-diagonal entries ~ N(0, misalignment_sigma_rad^2), zero diagonal
                                                          axis misalignment / non-orthogonality (small angles)

``sigma_n`` and ``sigma_b`` are the continuous-time densities of Kalibr's IMU noise model
(``gyroscope_noise_density``, ``gyroscope_random_walk``, ``accelerometer_noise_density``,
``accelerometer_random_walk``); the discrete white-noise std is ``sigma_n * sqrt(rate_hz)`` and the
bias step std ``sigma_b / sqrt(rate_hz)``. Defaults: the ADIS16448 figures of the EuRoC MAV
dataset's ``imu0/sensor.yaml`` (gyro 1.6968e-4 rad/s/sqrt(Hz), 1.9393e-5 rad/s^2/sqrt(Hz); accel
2.0e-3 m/s^2/sqrt(Hz), 3.0e-3 m/s^3/sqrt(Hz)); constant bias, scale and misalignment default to 0.

Mounting and clock (:attr:`ImuConfig.T_cam_imu`, :attr:`ImuConfig.time_offset_s`): the IMU is a body of its own,
rigidly attached to camera 0 at ``T_cam_imu`` (IMU -> camera, Kalibr's convention). The default is a realistic
mounting: IMU axes x forward, y left, z up (a vehicle's FLU), turned off the camera's axes by a small mounting
error (rotation vector (0.6, -0.9, 1.2) deg about the IMU axes), its origin ``(0.08, 0.05, -0.20)`` m in the camera
frame (8 cm right of, 5 cm below and 20 cm behind the camera). ``time_offset_s`` is Kalibr's ``timeshift_cam_imu``:
``t_imu = t_cam + time_offset_s`` (the IMU sample stamped ``s`` measured the motion the camera saw at ``s -
time_offset_s``). ``margin_s``: samples start this long before the first frame and end this long after the last.

Random draws (from the given Generator, always all of them, in this order): turn-on biases gyro
(3,), accel (3,); scale factors gyro (3,), accel (3,); misalignments gyro (6,), accel (6,) (row-major
off-diagonal); white noise gyro (M,3), accel (M,3); bias steps gyro (M,3), accel (M,3). Same seed,
same samples.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from bslam.errors import ConfigError
from bslam.imu.data import GRAVITY_MPS2

__all__ = ["ImuConfig", "ADIS16448", "IDEAL_IMU", "DEFAULT_T_CAM_IMU", "draw_calibration", "apply_errors_arrays"]

_PER_AXIS = ("gyro_noise_density", "gyro_random_walk", "accel_noise_density", "accel_random_walk",
             "gyro_bias_sigma", "accel_bias_sigma", "gyro_scale_sigma", "accel_scale_sigma",
             "gyro_misalignment_sigma_rad", "accel_misalignment_sigma_rad")


def _default_T_cam_imu() -> tuple:
    from bslam import geometry as geo

    R_flu = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # columns: IMU x fwd, y left, z up
    R = R_flu @ geo.rotation_from_rotvec(np.radians([0.6, -0.9, 1.2]))  # a small mounting error
    T = geo.make_pose(R, [0.08, 0.05, -0.20])
    return tuple(float(x) for x in T.ravel())


#: The default IMU mounting ``T_cam_imu`` (16 numbers, row-major; see the module docstring).
DEFAULT_T_CAM_IMU = _default_T_cam_imu()


def _rigid16(v, name: str) -> tuple:
    from bslam import geometry as geo

    arr = np.asarray(v, dtype=np.float64) if not isinstance(v, str) else np.zeros(0)
    if arr.size != 16 or not np.all(np.isfinite(arr)):
        raise ConfigError(f"ImuConfig.{name} must be 16 finite numbers (a 4x4 rigid transform, row-major), got {v!r}")
    T = arr.reshape(4, 4)
    if not (np.allclose(T[3], [0, 0, 0, 1], atol=1e-9) and geo.is_rotation(T[:3, :3], 1e-6)):
        raise ConfigError(f"ImuConfig.{name} must be a rigid transform (orthonormal rotation with det +1, last row "
                          f"0 0 0 1), got {v!r}")
    return tuple(float(x) for x in T.ravel())


def _axes(v, name: str) -> tuple:
    arr = np.broadcast_to(np.asarray(v, dtype=np.float64), (3,)) if np.ndim(v) == 0 else np.asarray(v, float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"ImuConfig.{name} must be a finite number or 3 finite numbers (x, y, z), got {v!r}")
    return tuple(float(x) for x in arr)


@dataclass(frozen=True)
class ImuConfig:
    """Settings of :func:`bslam.imu.simulate_imu` (see the module docstring for the error model).

    Per-axis figures take one number (all axes) or three (x, y, z of the IMU body frame).

    Attributes
    ----------
    rate_hz : sample rate [Hz]; samples at ``t_0 + k / rate_hz`` on the frames' clock (``t_0`` = first frame)
    gravity_mps2 : gravity magnitude [m/s^2]; ``g_world = (0, 0, -gravity_mps2)``
    gyro_noise_density : [rad/s/sqrt(Hz)]; gyro_random_walk : [rad/s^2/sqrt(Hz)]
    accel_noise_density : [m/s^2/sqrt(Hz)]; accel_random_walk : [m/s^3/sqrt(Hz)]
    gyro_bias_radps, accel_bias_mps2 : fixed constant biases [rad/s], [m/s^2]
    gyro_bias_sigma, accel_bias_sigma : std of the random turn-on bias [rad/s], [m/s^2]
    gyro_scale_sigma, accel_scale_sigma : std of the scale-factor error [fraction]
    gyro_misalignment_sigma_rad, accel_misalignment_sigma_rad : std of the axis misalignment [rad]
    T_cam_imu : 16 numbers, row-major 4x4: the IMU's pose in camera 0's frame (IMU -> camera) [m]
    time_offset_s : Kalibr's ``timeshift_cam_imu`` [s]: ``t_imu = t_cam + time_offset_s``
    margin_s : IMU samples this long before the first and after the last frame [s] (>= 0)
    """

    rate_hz: float = 200.0
    gravity_mps2: float = GRAVITY_MPS2
    gyro_noise_density: tuple = 1.6968e-4
    gyro_random_walk: tuple = 1.9393e-5
    accel_noise_density: tuple = 2.0e-3
    accel_random_walk: tuple = 3.0e-3
    gyro_bias_radps: tuple = (0.0, 0.0, 0.0)
    accel_bias_mps2: tuple = (0.0, 0.0, 0.0)
    gyro_bias_sigma: tuple = 0.0
    accel_bias_sigma: tuple = 0.0
    gyro_scale_sigma: tuple = 0.0
    accel_scale_sigma: tuple = 0.0
    gyro_misalignment_sigma_rad: tuple = 0.0
    accel_misalignment_sigma_rad: tuple = 0.0
    T_cam_imu: tuple = DEFAULT_T_CAM_IMU
    time_offset_s: float = 0.0
    margin_s: float = 1.0
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if not (isinstance(self.rate_hz, (int, float)) and math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ConfigError(f"ImuConfig.rate_hz must be a positive number, got {self.rate_hz!r}")
        if not (isinstance(self.gravity_mps2, (int, float)) and math.isfinite(self.gravity_mps2)
                and self.gravity_mps2 >= 0):
            raise ConfigError(f"ImuConfig.gravity_mps2 must be a finite number >= 0, got {self.gravity_mps2!r}")
        for k in ("time_offset_s", "margin_s"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"ImuConfig.{k} must be a finite number [s], got {v!r}")
        if self.margin_s < 0:
            raise ConfigError(f"ImuConfig.margin_s must be >= 0, got {self.margin_s!r}")
        object.__setattr__(self, "time_offset_s", float(self.time_offset_s))
        object.__setattr__(self, "margin_s", float(self.margin_s))
        object.__setattr__(self, "T_cam_imu", _rigid16(self.T_cam_imu, "T_cam_imu"))
        object.__setattr__(self, "rate_hz", float(self.rate_hz))
        object.__setattr__(self, "gravity_mps2", float(self.gravity_mps2))
        for k in _PER_AXIS:
            v = _axes(getattr(self, k), k)
            if min(v) < 0:
                raise ConfigError(f"ImuConfig.{k} must be >= 0, got {getattr(self, k)!r}")
            object.__setattr__(self, k, v)
        for k in ("gyro_bias_radps", "accel_bias_mps2"):
            object.__setattr__(self, k, _axes(getattr(self, k), k))

    def replace(self, **changes) -> ImuConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d) -> ImuConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"ImuConfig: unknown key(s) {unknown}; known: {sorted(names)}")
        return cls(**dict(d))

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def T_cam_imu_matrix(self) -> np.ndarray:
        """``T_cam_imu`` as a (4,4) array (IMU -> camera 0)."""
        return np.array(self.T_cam_imu, dtype=np.float64).reshape(4, 4)

    def ideal(self) -> ImuConfig:
        """The same rate, gravity, mounting and clock without any error."""
        zero = (0.0, 0.0, 0.0)
        return self.replace(**{k: zero for k in _PER_AXIS}, gyro_bias_radps=zero, accel_bias_mps2=zero)


#: EuRoC MAV's ADIS16448 figures (the defaults).
ADIS16448 = ImuConfig()
#: No errors at all (noise-free gyro and accelerometer) at 200 Hz.
IDEAL_IMU = ImuConfig().ideal()


def _misalignment(v6: np.ndarray) -> np.ndarray:
    M = np.zeros((3, 3))
    M[~np.eye(3, dtype=bool)] = v6
    return M


def draw_calibration(config: ImuConfig, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One run's constant errors: turn-on biases (3,), sensor matrices ``I + S + M`` (3,3), gyro and accel."""
    z = rng.standard_normal(30)
    c = config
    return {
        "gyro_bias0": np.asarray(c.gyro_bias_radps) + z[0:3] * np.asarray(c.gyro_bias_sigma),
        "accel_bias0": np.asarray(c.accel_bias_mps2) + z[3:6] * np.asarray(c.accel_bias_sigma),
        "gyro_matrix": np.eye(3) + np.diag(z[6:9] * np.asarray(c.gyro_scale_sigma))
        + _misalignment(z[12:18] * np.repeat(np.asarray(c.gyro_misalignment_sigma_rad), 2)),
        "accel_matrix": np.eye(3) + np.diag(z[9:12] * np.asarray(c.accel_scale_sigma))
        + _misalignment(z[18:24] * np.repeat(np.asarray(c.accel_misalignment_sigma_rad), 2)),
    }


def apply_errors_arrays(gyro_true, accel_true, config: ImuConfig, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Measured samples from true ones: ``{gyro, accel, gyro_bias, accel_bias (M,3), calibration...}``.

    ``gyro_true (M,3)`` [rad/s] and ``accel_true (M,3)`` [m/s^2] at ``config.rate_hz``; the inputs are not changed.
    """
    w = np.asarray(gyro_true, dtype=np.float64)
    f = np.asarray(accel_true, dtype=np.float64)
    m = len(w)
    cal = draw_calibration(config, rng)
    sq = math.sqrt(config.rate_hz)
    n_g = rng.standard_normal((m, 3)) * (np.asarray(config.gyro_noise_density) * sq)
    n_a = rng.standard_normal((m, 3)) * (np.asarray(config.accel_noise_density) * sq)
    step_g = rng.standard_normal((m, 3)) * (np.asarray(config.gyro_random_walk) / sq)
    step_a = rng.standard_normal((m, 3)) * (np.asarray(config.accel_random_walk) / sq)
    step_g[0] = 0.0
    step_a[0] = 0.0
    b_g = cal["gyro_bias0"] + np.cumsum(step_g, axis=0)
    b_a = cal["accel_bias0"] + np.cumsum(step_a, axis=0)
    return {
        "gyro": w @ cal["gyro_matrix"].T + b_g + n_g,
        "accel": f @ cal["accel_matrix"].T + b_a + n_a,
        "gyro_bias": b_g,
        "accel_bias": b_a,
        **cal,
    }
