"""Strapdown integration of IMU samples (dead reckoning), used to check the simulator and by users.

Between samples ``k`` and ``k+1`` (step ``h``) the angular rate and specific force are taken as
linear in time. Orientation: ``R_{k+1} = R_k exp(h (w_k + w_{k+1}) / 2 + h^2 / 12 w_k x w_{k+1})``
(second-order Magnus expansion); the half-step orientation uses the same expansion over ``h/2``.
Velocity and position use Simpson's rule on the world acceleration ``a = R f + g`` at the
start, middle and end of the step::

    v_{k+1} = v_k + h / 6 (a_0 + 4 a_m + a_1)
    p_{k+1} = p_k + h v_k + h^2 / 6 (a_0 + 2 a_m)
"""

from __future__ import annotations

import numpy as np

from bslam import geometry as geo
from bslam.errors import InputError
from bslam.imu.data import ImuData

__all__ = ["integrate_imu"]


def integrate_imu(imu: ImuData, R0_world_body, p0_world, v0_world, gravity_mps2: float | None = None,
                  gyro_bias_radps=None, accel_bias_mps2=None) -> dict[str, np.ndarray]:
    """Dead-reckon from an initial state through all samples of ``imu``.

    Parameters
    ----------
    imu : samples (body frame)
    R0_world_body : (3,3) orientation at ``imu.t_s[0]``; p0_world, v0_world : (3,) [m], [m/s]
    gravity_mps2 : default ``imu.gravity_mps2`` (its ``meta['gravity_mps2']``, else standard gravity)
    gyro_bias_radps, accel_bias_mps2 : optional (3,) or (M,3) biases subtracted from the samples

    Returns
    -------
    ``{"t_s" (M,), "R_world_body" (M,3,3), "p_world" (M,3), "v_world" (M,3)}``
    """
    g = imu.gravity_mps2 if gravity_mps2 is None else float(gravity_mps2)
    R = np.array(R0_world_body, dtype=np.float64)
    if R.shape != (3, 3) or not geo.is_rotation(R):
        raise InputError("integrate_imu: R0_world_body must be a (3,3) rotation")
    p = np.array(p0_world, dtype=np.float64).reshape(3)
    v = np.array(v0_world, dtype=np.float64).reshape(3)
    w = np.array(imu.gyro_radps)
    f = np.array(imu.accel_mps2)
    if gyro_bias_radps is not None:
        w = w - np.asarray(gyro_bias_radps, dtype=np.float64)
    if accel_bias_mps2 is not None:
        f = f - np.asarray(accel_bias_mps2, dtype=np.float64)
    gw = np.array([0.0, 0.0, -g])
    t = imu.t_s
    m = len(t)
    h = np.diff(t)
    w_mid = 0.5 * (w[:-1] + w[1:])
    f_mid = 0.5 * (f[:-1] + f[1:])
    # rotation increments over the full and the first half step (vectorised), composed sequentially below
    cross = np.cross(w[:-1], w[1:])
    d_full = geo.rotation_from_rotvec(h[:, None] * w_mid + (h * h / 12.0)[:, None] * cross)
    w_q = 0.75 * w[:-1] + 0.25 * w[1:]  # mean rate over the first half step
    cross_half = np.cross(w[:-1], w_mid)
    d_half = geo.rotation_from_rotvec((0.5 * h)[:, None] * w_q + ((0.5 * h) ** 2 / 12.0)[:, None] * cross_half)
    Rs = np.empty((m, 3, 3))
    ps = np.empty((m, 3))
    vs = np.empty((m, 3))
    Rs[0], ps[0], vs[0] = R, p, v
    for k in range(m - 1):
        Rm = R @ d_half[k]
        R1 = R @ d_full[k]
        a0 = R @ f[k] + gw
        am = Rm @ f_mid[k] + gw
        a1 = R1 @ f[k + 1] + gw
        hk = h[k]
        p = p + hk * v + hk * hk / 6.0 * (a0 + 2.0 * am)
        v = v + hk / 6.0 * (a0 + 4.0 * am + a1)
        R = R1
        Rs[k + 1], ps[k + 1], vs[k + 1] = R, p, v
    return {"t_s": np.array(t), "R_world_body": Rs, "p_world": ps, "v_world": vs}
