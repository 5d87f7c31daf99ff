"""IMU CSV files (``write_imu_csv`` / ``read_imu_csv``) and their JSON sidecar.

``imu.csv``: one header row, then one row per sample (``numpy.genfromtxt(path, delimiter=",", names=True)``
reads it as it is)::

    t_s,gyro_x_radps,gyro_y_radps,gyro_z_radps,accel_x_mps2,accel_y_mps2,accel_z_mps2[,bias columns]

``t_s`` are the IMU clock's stamps [s]; the optional true-bias columns (simulation only) are
``gyro_bias_{x,y,z}_radps`` and ``accel_bias_{x,y,z}_mps2``. Axes: the IMU body frame, see :mod:`bslam.imu.data`.

``imu.json`` (the CSV's name with ``.json``): ``format``, ``frame``, ``rate_hz``, ``gravity_mps2``, ``T_cam_imu``
(16 numbers row-major, IMU -> camera 0), ``time_offset_s`` (Kalibr's ``timeshift_cam_imu``), the unit's noise
figures (``gyro_noise_density`` ... per axis), ``config`` (the simulator's settings), and ``n_samples`` /
``t_first_s`` / ``t_last_s`` so a sidecar of another CSV is refused. Without a sidecar the CSV still reads, but
the data says nothing of where the IMU is (``ImuData.T_cam_imu`` is ``None``). bslam's first format (``#``
comment lines before the header; the IMU was the camera) still reads, with ``T_cam_imu`` the identity.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bslam.errors import FileFormatError
from bslam.fsutil import atomic_write_json, atomic_write_text
from bslam.imu.data import GRAVITY_MPS2, ImuData

__all__ = ["IMU_COLUMNS", "BIAS_COLUMNS", "IMU_FORMAT", "imu_sidecar_path", "write_imu_csv", "read_imu_csv"]

IMU_COLUMNS = ("t_s", "gyro_x_radps", "gyro_y_radps", "gyro_z_radps", "accel_x_mps2", "accel_y_mps2", "accel_z_mps2")
BIAS_COLUMNS = ("gyro_bias_x_radps", "gyro_bias_y_radps", "gyro_bias_z_radps",
                "accel_bias_x_mps2", "accel_bias_y_mps2", "accel_bias_z_mps2")
IMU_FORMAT = "bslam imu v2"
_NOISE_KEYS = ("gyro_noise_density", "gyro_random_walk", "accel_noise_density", "accel_random_walk")
_FRAME = ("IMU body frame at T_cam_imu (IMU -> camera 0); gyro = angular rate [rad/s], accel = specific force incl. "
          "gravity [m/s^2]; t_s on the IMU clock, t_imu = t_cam + time_offset_s")


def imu_sidecar_path(csv_path) -> Path:
    """The JSON sidecar of an IMU CSV (same name, ``.json``)."""
    return Path(csv_path).with_suffix(".json")


def write_imu_csv(path, imu: ImuData, biases: bool = True) -> Path:
    """Write ``imu`` as a CSV and its sidecar (both atomic; the sidecar last); ``biases``: add the
    true-bias columns when the data has them."""
    with_b = biases and imu.gyro_bias_radps is not None and imu.accel_bias_mps2 is not None
    cols = IMU_COLUMNS + (BIAS_COLUMNS if with_b else ())
    parts = [imu.t_s[:, None], imu.gyro_radps, imu.accel_mps2]
    if with_b:
        parts += [imu.gyro_bias_radps, imu.accel_bias_mps2]
    data = np.hstack(parts)
    lines = [",".join(cols)]
    lines += [f"{r[0]:.9f}," + ",".join(f"{v:.12g}" for v in r[1:]) for r in data]
    out = atomic_write_text(path, "\n".join(lines) + "\n")
    side = {"format": IMU_FORMAT, "frame": _FRAME, "rate_hz": imu.rate_hz, "gravity_mps2": imu.gravity_mps2,
            "T_cam_imu": None if imu.T_cam_imu is None else [float(x) for x in imu.T_cam_imu.ravel()],
            "time_offset_s": imu.time_offset_s, "n_samples": len(imu), "t_first_s": float(imu.t_s[0]),
            "t_last_s": float(imu.t_s[-1]), "columns": list(cols)}
    cfg = imu.meta.get("config") or {}
    for k in _NOISE_KEYS:
        if k in cfg:
            side[k] = [float(v) for v in np.broadcast_to(np.asarray(cfg[k], dtype=np.float64), (3,))]
    if cfg:
        side["config"] = cfg
    for k in ("kinematics", "trajectory", "frames_s"):
        if k in imu.meta:
            side[k] = imu.meta[k]
    atomic_write_json(imu_sidecar_path(path), side)
    return out


def _read_sidecar(path: Path, n: int, t0: float, t1: float) -> dict:
    side_p = imu_sidecar_path(path)
    if not side_p.is_file():
        return {}
    try:
        side = json.loads(side_p.read_text())
    except (OSError, ValueError) as e:
        raise FileFormatError(f"cannot read the IMU sidecar: {e}", side_p) from None
    if not isinstance(side, dict) or side.get("format") != IMU_FORMAT:
        raise FileFormatError(f"not a bslam IMU sidecar (format must be {IMU_FORMAT!r})", side_p)
    if (side.get("n_samples") != n or abs(float(side.get("t_first_s", np.nan)) - t0) > 1e-6
            or abs(float(side.get("t_last_s", np.nan)) - t1) > 1e-6):
        raise FileFormatError(f"describes another CSV ({side.get('n_samples')} samples from {side.get('t_first_s')} s "
                              f"to {side.get('t_last_s')} s; {path.name} has {n} from {t0} s to {t1} s)", side_p)
    meta: dict = {}
    for k in ("rate_hz", "gravity_mps2", "time_offset_s"):
        if k in side:
            try:
                meta[k] = float(side[k])
            except (TypeError, ValueError):
                raise FileFormatError(f"{k} must be a number, got {side[k]!r}", side_p) from None
    T = side.get("T_cam_imu")
    if T is not None:
        from bslam import geometry as geo

        arr = np.asarray(T, dtype=np.float64) if isinstance(T, list) else np.zeros(0)
        if arr.size != 16 or not np.all(np.isfinite(arr)) or not geo.is_rotation(arr.reshape(4, 4)[:3, :3], 1e-6):
            raise FileFormatError("T_cam_imu must be 16 numbers of a rigid transform (row-major)", side_p)
        meta["T_cam_imu"] = [float(x) for x in arr]
    cfg = dict(side.get("config") or {})
    for k in _NOISE_KEYS:
        if k in side:
            cfg[k] = side[k]
    if cfg:
        meta["config"] = cfg
    for k in ("kinematics", "trajectory", "frames_s"):
        if k in side:
            meta[k] = side[k]
    meta["sidecar"] = str(side_p)
    return meta


def read_imu_csv(path) -> ImuData:
    """Read an IMU CSV written by :func:`write_imu_csv` (with its sidecar when present; errors name the file
    and line)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise FileFormatError(f"cannot read: {e.strerror}", path) from e
    meta: dict = {}
    header = None
    rows = []
    legacy = False
    for ln, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            legacy = legacy or line.startswith("# bslam imu csv v1")
            for tok in line[1:].split():
                k, eq, v = tok.partition("=")
                try:
                    if eq and k in ("rate_hz", "gravity_mps2"):
                        meta[k] = float(v)
                    elif eq and k in _NOISE_KEYS:
                        meta.setdefault("config", {})[k] = [float(x) for x in v.split(",")]
                except ValueError:
                    raise FileFormatError(f"bad {k} value {v!r}", path, ln) from None
            continue
        if header is None:
            header = [c.strip() for c in line.split(",")]
            missing = [c for c in IMU_COLUMNS if c not in header]
            if missing:
                raise FileFormatError(f"header lacks column(s) {missing}", path, ln)
            continue
        vals = line.split(",")
        if len(vals) != len(header):
            raise FileFormatError(f"expected {len(header)} fields, got {len(vals)}", path, ln)
        try:
            rows.append([float(v) for v in vals])
        except ValueError:
            raise FileFormatError(f"not a number in {line!r}", path, ln) from None
    if header is None or not rows:
        raise FileFormatError("no IMU samples", path)
    a = np.array(rows)
    col = {c: i for i, c in enumerate(header)}

    def take(names):
        return a[:, [col[c] for c in names]]

    t = a[:, col["t_s"]]
    if not np.all(np.isfinite(a)):
        raise FileFormatError("values must be finite", path)
    if np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0))
        raise FileFormatError(f"t_s must increase strictly (sample {i + 1})", path)
    has_b = all(c in col for c in BIAS_COLUMNS)
    if legacy:  # bslam's first format: the IMU was the camera
        meta["T_cam_imu"] = [float(x) for x in np.eye(4).ravel()]
    meta.update(_read_sidecar(path, len(t), float(t[0]), float(t[-1])))
    meta.setdefault("gravity_mps2", GRAVITY_MPS2)
    meta["source"] = str(path)
    return ImuData(t, take(IMU_COLUMNS[1:4]), take(IMU_COLUMNS[4:7]),
                   take(BIAS_COLUMNS[:3]) if has_b else None, take(BIAS_COLUMNS[3:]) if has_b else None, meta)
