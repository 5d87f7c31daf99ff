"""Kalibr calibration files written next to the EuRoC, KITTI and ROS 2 exports: camchain and IMU yaml.

Kalibr ``camchain.yaml`` (one block per camera; with an IMU it is Kalibr's ``camchain-imucam.yaml``)::

    cam0:
      camera_model: pinhole
      intrinsics: [fu, fv, pu, pv]            pixels, pixel (0,0) centre at 0 (OpenCV)
      distortion_model: radtan | equidistant  (a pinhole lens: radtan with zeros)
      distortion_coeffs: [k1, k2, p1, p2] | [k1, k2, k3, k4]
      resolution: [W, H]
      rostopic: /cam0/image_raw               the topics of the ROS 2 export (bslam.datasets.ros)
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

The EuRoC IMU files (``mav0/imu0/``) that use these figures are written by :mod:`bslam.datasets.euroc`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.datasets.bslam_layout import Sequence, camera1_sequence
from bslam.errors import InputError
from bslam.fsutil import atomic_write_text

__all__ = ["NOISE_FIGURES", "yaml_float", "yaml_list", "lens_yaml_fields", "kalibr_camchain_yaml", "imu_noise_figure",
           "kalibr_imu_yaml", "load_imu", "imu_mounting", "write_kalibr_files"]

#: Kalibr's noise figure names -> bslam's ImuConfig names
NOISE_FIGURES = (("accelerometer_noise_density", "accel_noise_density"),
                 ("accelerometer_random_walk", "accel_random_walk"),
                 ("gyroscope_noise_density", "gyro_noise_density"), ("gyroscope_random_walk", "gyro_random_walk"))


def yaml_float(x) -> str:
    """A YAML float literal: ``1.0``, ``-0.25``, ``1.0e-05`` (a dot and a signed exponent; no "-0")."""
    r = repr(float(x) + 0.0)
    mant, e, exp = r.partition("e")
    if "." not in mant and mant not in ("inf", "-inf", "nan"):
        mant += ".0"
    if e and exp[0] not in "+-":
        exp = "+" + exp
    return mant + (("e" + exp) if e else "")


def yaml_list(vals) -> str:
    """A YAML flow list of floats: ``[1.0, 2.5e-05]``."""
    return "[" + ", ".join(yaml_float(v) for v in vals) + "]"


def _matrix_rows(T, indent: str) -> str:
    return "".join(f"{indent}- {yaml_list(row)}\n" for row in np.asarray(T, dtype=np.float64))


def lens_yaml_fields(camera: Camera) -> tuple[str, list[float]]:
    """Kalibr ``(distortion_model, distortion_coeffs)`` of the camera's lens: ``radtan [k1, k2, p1, p2]`` (a pinhole:
    zeros) or ``equidistant [k1, k2, k3, k4]``. Kalibr's (and EuRoC's) radial-tangential model has no ``k3``: a
    radtan lens with ``k3 != 0`` raises :class:`InputError`."""
    if camera.model == "equidistant":
        return "equidistant", [float(c) for c in camera.distortion]
    if camera.model == "radtan":
        if camera.distortion[4] != 0.0:
            raise InputError(f"EuRoC/Kalibr radial-tangential has no k3 (got k3 = {camera.distortion[4]})")
        return "radtan", [float(c) for c in camera.distortion[:4]]
    return "radtan", [0.0, 0.0, 0.0, 0.0]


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
        out.append(f"  intrinsics: {yaml_list([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])}\n")
        out.append(f"  distortion_model: {model}\n")
        out.append(f"  distortion_coeffs: {yaml_list(coeffs)}\n")
        out.append(f"  resolution: [{cam.width}, {cam.height}]\n")
        out.append(f"  rostopic: /cam{i}/image_raw\n")
        out.append(f"  cam_overlaps: [{', '.join(str(j) for j in range(len(cameras)) if j != i)}]\n")
        if T_cam0_imu is not None:
            out.append("  T_cam_imu:\n" + _matrix_rows(T_cam_cam0[i] @ np.asarray(T_cam0_imu, dtype=np.float64), "  "))
            out.append(f"  timeshift_cam_imu: {yaml_float(timeshift_cam_imu)}\n")
        if i == 1:
            out.append("  T_cn_cnm1:\n" + _matrix_rows(T_cam_cam0[1], "  "))
    return "".join(out)


def imu_noise_figure(imu, key: str) -> float:
    """One of the simulated unit's noise figures (``imu.meta['config'][key]``): the largest of its three axes."""
    cfg = imu.meta.get("config") or {}
    if key not in cfg:
        raise InputError(f"the IMU data has no {key} (not simulated by bslam, or a CSV without its noise line)")
    return float(np.max(np.broadcast_to(np.asarray(cfg[key], dtype=np.float64), (3,))))


def kalibr_imu_yaml(imu) -> str:
    """Kalibr ``imu.yaml`` from the simulated unit's figures (``imu.meta['config']``)."""
    lines = [f"{k}: {yaml_float(imu_noise_figure(imu, ours))}" for k, ours in NOISE_FIGURES]
    lines += ["rostopic: /imu0", f"update_rate: {yaml_float(imu.rate_hz)}"]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- the IMU an export writes

def load_imu(seq: Sequence, imu):
    """``imu`` as :class:`~bslam.imu.ImuData`: given, read from a CSV path, or (``None``) the run folder's
    ``imu/imu.csv`` next to the sequence when present; ``False``: ``None``."""
    if imu is None and (Path(seq.root).parent / "imu" / "imu.csv").is_file():
        imu = Path(seq.root).parent / "imu" / "imu.csv"  # the run folder's (run/sequence, run/imu)
    if imu is None or imu is False:
        return None
    if not hasattr(imu, "gyro_radps"):
        # the CSV reader alone: the VO stage's code key follows the dataset modules, and must not take in the
        # IMU simulator (bslam.imu's __init__ imports it)
        from bslam.imu.io import read_imu_csv

        imu = read_imu_csv(imu)
    return imu


def imu_mounting(imu) -> np.ndarray | None:
    """``T_cam0_imu`` of the IMU data (``None`` without IMU); data that does not say where the IMU is raises."""
    if imu is None:
        return None
    T = imu.T_cam_imu
    if T is None:
        where = imu.meta.get("source", "the IMU data")
        raise InputError(f"{where}: says nothing of where the IMU is mounted (T_cam_imu; bslam writes it to the CSV's "
                         "sidecar imu.json): the export's calibration files would be wrong")
    return T


def write_kalibr_files(seq: Sequence, out: Path, imu) -> dict[str, Path]:
    """Kalibr ``camchain.yaml`` (and ``imu.yaml`` with an IMU) at ``out``; ``imu`` as :func:`load_imu` takes it."""
    T01 = seq.T_cam0_cam1
    cams = [seq.camera] + ([camera1_sequence(seq).camera] if T01 is not None else [])
    imu = load_imu(seq, imu)
    T_c0_imu = imu_mounting(imu)
    shift = 0.0 if imu is None else imu.time_offset_s
    paths = {"camchain_yaml": atomic_write_text(out / "camchain.yaml",
                                                kalibr_camchain_yaml(cams, T01, T_c0_imu, shift))}
    if imu is not None:
        paths["imu_yaml"] = atomic_write_text(out / "imu.yaml", kalibr_imu_yaml(imu))
    return paths
