"""Calibration files other systems read next to an export: Kalibr camchain / IMU yaml, EuRoC ``imu0/``.

Kalibr ``camchain.yaml`` (one block per camera; with an IMU it is Kalibr's ``camchain-imucam.yaml``)::

    cam0:
      camera_model: pinhole
      intrinsics: [fu, fv, pu, pv]            pixels, pixel (0,0) centre at 0 (OpenCV)
      distortion_model: radtan | equidistant  (a pinhole lens: radtan with zeros)
      distortion_coeffs: [k1, k2, p1, p2] | [k1, k2, k3, k4]
      resolution: [W, H]
      rostopic: /cam0/image_raw               the topics of the ROS 2 export (bslam.dso.export_ros)
      cam_overlaps: [1]                       the other cameras sharing its view (stereo)
      T_cam_imu: 4x4                          with an IMU: IMU -> this camera (the IMU's own mounting)
      timeshift_cam_imu: s                    with an IMU: t_imu = t_cam + shift
    cam1:
      ...
      T_cn_cnm1: 4x4                          cam0 -> cam1 (= inv(T_cam0_cam1))

Every number is written as a YAML float (``1.0``, ``1.0e-05``), as OpenCV's FileStorage and PyYAML read floats.

Kalibr ``imu.yaml``: ``accelerometer_noise_density``, ``accelerometer_random_walk``,
``gyroscope_noise_density``, ``gyroscope_random_walk`` (Kalibr takes one number per sensor: the largest
of the three axes), ``rostopic: /imu0``, ``update_rate``.

EuRoC ``mav0/imu0/data.csv``: ``#timestamp [ns],w_RS_S_x [rad s^-1],...,a_RS_S_z [m s^-2]`` (the IMU clock's stamps)
and ``sensor.yaml`` with ``T_BS`` = identity (EuRoC's body frame is the IMU), the rate and the four noise figures.
"""

from __future__ import annotations

import numpy as np

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.errors import InputError

__all__ = ["EUROC_IMU_HEADER", "yaml_float", "kalibr_camchain_yaml", "kalibr_imu_yaml", "euroc_imu_csv", "euroc_imu_sensor_yaml",
           "lens_yaml_fields"]

EUROC_IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
_NOISE = (("accelerometer_noise_density", "accel_noise_density"), ("accelerometer_random_walk", "accel_random_walk"),
          ("gyroscope_noise_density", "gyro_noise_density"), ("gyroscope_random_walk", "gyro_random_walk"))


def _num(x) -> str:
    """A YAML float literal: ``1.0``, ``-0.25``, ``1.0e-05`` (a dot and a signed exponent; no "-0")."""
    r = repr(float(x) + 0.0)
    mant, e, exp = r.partition("e")
    if "." not in mant and mant not in ("inf", "-inf", "nan"):
        mant += ".0"
    if e and exp[0] not in "+-":
        exp = "+" + exp
    return mant + (("e" + exp) if e else "")


yaml_float = _num


def _list(vals) -> str:
    return "[" + ", ".join(_num(v) for v in vals) + "]"


def _matrix_rows(T, indent: str) -> str:
    return "".join(f"{indent}- {_list(row)}\n" for row in np.asarray(T, dtype=np.float64))


def lens_yaml_fields(camera: Camera) -> tuple[str, list[float]]:
    """Kalibr ``(distortion_model, coefficients)``: EuRoC's (:func:`bslam.dso.export.euroc_distortion`) with
    Kalibr's name ``radtan`` for radial-tangential."""
    from bslam.dso.export import euroc_distortion

    model, coeffs = euroc_distortion(camera)
    return ("radtan" if model == "radial-tangential" else model), [float(c) for c in coeffs]


def kalibr_camchain_yaml(cameras: list[Camera], T_cam0_cam1=None, T_cam0_imu=None,
                         timeshift_cam_imu: float = 0.0) -> str:
    """Kalibr ``camchain.yaml`` for cam0 (and cam1 with the rig's ``T_cam0_cam1``); with an IMU at ``T_cam0_imu``
    (IMU -> cam0) each camera gets ``T_cam_imu`` and ``timeshift_cam_imu``."""
    if len(cameras) not in (1, 2) or (len(cameras) == 2) != (T_cam0_cam1 is not None):
        raise InputError("kalibr_camchain_yaml: one camera, or two with T_cam0_cam1")
    out = []
    T_cam_cam0 = [np.eye(4)]
    if T_cam0_cam1 is not None:
        T_cam_cam0.append(geo.invert(np.asarray(T_cam0_cam1, dtype=np.float64)))
    for i, cam in enumerate(cameras):
        K = cam.K()
        model, coeffs = lens_yaml_fields(cam)
        out.append(f"cam{i}:\n")
        out.append("  camera_model: pinhole\n")
        out.append(f"  intrinsics: {_list([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])}\n")
        out.append(f"  distortion_model: {model}\n")
        out.append(f"  distortion_coeffs: {_list(coeffs)}\n")
        out.append(f"  resolution: [{cam.width}, {cam.height}]\n")
        out.append(f"  rostopic: /cam{i}/image_raw\n")
        out.append(f"  cam_overlaps: [{', '.join(str(j) for j in range(len(cameras)) if j != i)}]\n")
        if T_cam0_imu is not None:
            out.append("  T_cam_imu:\n" + _matrix_rows(T_cam_cam0[i] @ np.asarray(T_cam0_imu, dtype=np.float64), "  "))
            out.append(f"  timeshift_cam_imu: {_num(timeshift_cam_imu)}\n")
        if i == 1:
            out.append("  T_cn_cnm1:\n" + _matrix_rows(T_cam_cam0[1], "  "))
    return "".join(out)


def _figure(imu, key: str) -> float:
    cfg = imu.meta.get("config") or {}
    if key not in cfg:
        raise InputError(f"the IMU data has no {key} (not simulated by bslam, or a CSV without its noise line)")
    return float(np.max(np.broadcast_to(np.asarray(cfg[key], dtype=np.float64), (3,))))


def kalibr_imu_yaml(imu) -> str:
    """Kalibr ``imu.yaml`` from the simulated unit's figures (``imu.meta['config']``)."""
    lines = [f"{k}: {_num(_figure(imu, ours))}" for k, ours in _NOISE]
    lines += ["rostopic: /imu0", f"update_rate: {_num(imu.rate_hz)}"]
    return "\n".join(lines) + "\n"


def euroc_imu_csv(imu, stamps_ns) -> str:
    """EuRoC ``imu0/data.csv`` rows (stamps [ns], gyro [rad/s], accel [m/s^2])."""
    if len(stamps_ns) != len(imu):
        raise InputError(f"{len(stamps_ns)} stamps for {len(imu)} IMU samples")
    rows = [EUROC_IMU_HEADER]
    for k, ns in enumerate(stamps_ns):
        rows.append(f"{int(ns)}," + ",".join(_num(v) for v in (*imu.gyro_radps[k], *imu.accel_mps2[k])))
    return "\n".join(rows) + "\n"


def euroc_imu_sensor_yaml(imu) -> str:
    """EuRoC ``imu0/sensor.yaml``: T_BS = identity (EuRoC's body frame is the IMU), rate and noise figures."""
    I4 = np.eye(4).ravel()
    lines = ["# General sensor definitions.", "sensor_type: imu",
             "comment: bslam simulated IMU (the body frame; the cameras' sensor.yaml T_BS place them on it)", "",
             "# Sensor extrinsics wrt. the body-frame.", "T_BS:", "  cols: 4", "  rows: 4",
             f"  data: {_list(I4)}", "", f"rate_hz: {_num(imu.rate_hz)}", "",
             "# inertial sensor noise model parameters (static)"]
    lines += [f"{k}: {_num(_figure(imu, ours))}" for k, ours in _NOISE]
    return "\n".join(lines) + "\n"
