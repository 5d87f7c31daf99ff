"""IMU CSV files (``write_imu_csv`` / ``read_imu_csv``).

Layout: comment lines start with ``#`` (the first names the frame and units; ``# key=value`` lines
carry ``rate_hz`` and ``gravity_mps2``), then a header row and one row per sample::

    t_s,gyro_x_radps,gyro_y_radps,gyro_z_radps,accel_x_mps2,accel_y_mps2,accel_z_mps2[,bias columns]

A ``# gyro_noise_density=x,y,z gyro_random_walk=... accel_noise_density=... accel_random_walk=...`` line
records the simulated unit's noise figures (read into ``meta['config']``). The optional true-bias columns (simulation only) are ``gyro_bias_{x,y,z}_radps`` and
``accel_bias_{x,y,z}_mps2``. Body frame = camera frame (CV axes), see :mod:`bslam.imu.data`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bslam.errors import FileFormatError
from bslam.fsutil import atomic_write_text
from bslam.imu.data import GRAVITY_MPS2, ImuData

__all__ = ["IMU_COLUMNS", "BIAS_COLUMNS", "write_imu_csv", "read_imu_csv"]

IMU_COLUMNS = ("t_s", "gyro_x_radps", "gyro_y_radps", "gyro_z_radps", "accel_x_mps2", "accel_y_mps2", "accel_z_mps2")
BIAS_COLUMNS = ("gyro_bias_x_radps", "gyro_bias_y_radps", "gyro_bias_z_radps",
                "accel_bias_x_mps2", "accel_bias_y_mps2", "accel_bias_z_mps2")
_NOISE_KEYS = ("gyro_noise_density", "gyro_random_walk", "accel_noise_density", "accel_random_walk")
_HEAD = ("# bslam imu csv v1: body = camera frame (x right, y down, z forward); gyro = angular rate [rad/s], "
         "accel = specific force incl. gravity [m/s^2]")


def write_imu_csv(path, imu: ImuData, biases: bool = True) -> Path:
    """Write ``imu`` (atomic); ``biases``: add the true-bias columns when the data has them."""
    with_b = biases and imu.gyro_bias_radps is not None and imu.accel_bias_mps2 is not None
    cols = IMU_COLUMNS + (BIAS_COLUMNS if with_b else ())
    parts = [imu.t_s[:, None], imu.gyro_radps, imu.accel_mps2]
    if with_b:
        parts += [imu.gyro_bias_radps, imu.accel_bias_mps2]
    data = np.hstack(parts)
    lines = [_HEAD, f"# rate_hz={imu.rate_hz:.9g} gravity_mps2={imu.gravity_mps2:.9g}"]
    cfg = imu.meta.get("config") or {}
    if all(k in cfg for k in _NOISE_KEYS):  # the simulated unit's densities (x,y,z), for consumers' covariances
        lines.append("# " + " ".join(f"{k}=" + ",".join(f"{float(v):.9g}" for v in np.broadcast_to(cfg[k], (3,)))
                                     for k in _NOISE_KEYS))
    lines.append(",".join(cols))
    lines += [f"{r[0]:.9f}," + ",".join(f"{v:.12g}" for v in r[1:]) for r in data]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_imu_csv(path) -> ImuData:
    """Read an IMU CSV written by :func:`write_imu_csv` (errors name the file and line)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise FileFormatError(f"cannot read: {e.strerror}", path) from e
    meta: dict = {}
    header = None
    rows = []
    for ln, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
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
    meta.setdefault("gravity_mps2", GRAVITY_MPS2)
    meta["source"] = str(path)
    return ImuData(t, take(IMU_COLUMNS[1:4]), take(IMU_COLUMNS[4:7]),
                   take(BIAS_COLUMNS[:3]) if has_b else None, take(BIAS_COLUMNS[3:]) if has_b else None, meta)
