"""Sensor timing: exposure, rolling-shutter readout and the instant a frame's ground-truth pose refers to.

Pure numpy; no renderer. The time-sampled renderer (:mod:`bslam.effects.timesampled`) and the
sequence writer use these functions, and users evaluating rolling-shutter-aware methods can call them
on the files a render writes (``sensor_timing.json``, ``rolling_shutter.csv``).

Definitions (``H`` image rows, row ``j = 0`` at the top, ``e`` exposure time [s], ``d`` line delay [s])
-------------------------------------------------------------------------------------------------------
* **Frame timestamp** ``t_k`` (``times.txt``, ``ground_truth.tum``): the instant at which the image's
  *centre line* (continuous row coordinate ``v = H/2``) is in the middle of its exposure. The ground-truth
  pose of frame ``k`` is the trajectory's pose at ``t_k``. For a global shutter (``d = 0``) it is the middle
  of the exposure of every row; for an odd ``H`` it is exactly the middle row's mid-exposure, for an even
  ``H`` it lies half a line delay between rows ``H/2 - 1`` and ``H/2``.
* **Readout index** ``r(j)``: ``j`` for top-to-bottom readout, ``H - 1 - j`` for bottom-to-top.
* **Row mid-exposure time**: ``t_mid(j) = t_k + (r(j) + 0.5 - H/2) d``.
* **Row exposure window**: ``[t_mid(j) - e/2, t_mid(j) + e/2]``; its end is when the row is read out.
* The frame's total capture spans ``[t_mid(first) - e/2, t_mid(last) + e/2]``, i.e. ``(H - 1) d + e``.

The mid-exposure row times do not depend on the exposure, so they (and the row poses) are known before
rendering, even when an auto-exposure controller chooses ``e`` frame by frame.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from bslam import geometry as geo
from bslam.errors import ConfigError, InputError
from bslam.fsutil import atomic_write_json, atomic_write_text

__all__ = [
    "READOUT_DIRECTIONS",
    "SensorTiming",
    "readout_index",
    "row_mid_times",
    "row_exposure_windows",
    "row_knot_times",
    "frame_row_times",
    "rolling_shutter_records",
    "write_rolling_shutter_csv",
    "read_rolling_shutter_csv",
    "write_sensor_timing_json",
    "TIMING_DEFINITION",
]

READOUT_DIRECTIONS = ("top_to_bottom", "bottom_to_top")

TIMING_DEFINITION = (
    "t_k (times.txt, ground_truth.tum) is the instant at which the image centre line (continuous row "
    "coordinate v = H/2) is at mid-exposure. Row j (0 = top) has readout index r = j (top_to_bottom) or "
    "H-1-j (bottom_to_top); its mid-exposure time is t_k + (r + 0.5 - H/2) * line_delay_s and it integrates "
    "light over [mid - exposure_s/2, mid + exposure_s/2]. Global shutter: line_delay_s = 0."
)


@dataclass(frozen=True)
class SensorTiming:
    """Sensor timing settings (all effects off by default: a global, instantaneous shutter).

    Parameters
    ----------
    exposure_ms : exposure time ``e`` [ms]; sets the motion-blur window. An auto-exposure pipeline may
        override it per frame.
    line_delay_us : readout time per row ``d`` [us]; 0 = global shutter. The full readout of ``H`` rows
        takes ``(H - 1) d``.
    readout : ``"top_to_bottom"`` (row 0 first) or ``"bottom_to_top"``.
    motion_blur : integrate each row over its exposure window (else each row is rendered at its
        mid-exposure instant).
    time_samples : number of time strata ``K`` of the exposure window; sample ``s`` of a pixel gets stratum
        ``s mod K`` plus a uniform offset inside it. ``K`` should divide spp.
    """

    exposure_ms: float = 10.0
    line_delay_us: float = 0.0
    readout: str = "top_to_bottom"
    motion_blur: bool = False
    time_samples: int = 8

    def __post_init__(self):
        for k in ("exposure_ms", "line_delay_us"):
            v = getattr(self, k)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"SensorTiming.{k} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, k, float(v))
        if self.readout not in READOUT_DIRECTIONS:
            raise ConfigError(f"SensorTiming.readout must be one of {READOUT_DIRECTIONS}, got {self.readout!r}")
        if not isinstance(self.time_samples, (int, np.integer)) or self.time_samples < 1:
            raise ConfigError(f"SensorTiming.time_samples must be an integer >= 1, got {self.time_samples!r}")
        object.__setattr__(self, "time_samples", int(self.time_samples))
        object.__setattr__(self, "motion_blur", bool(self.motion_blur))

    @property
    def exposure_s(self) -> float:
        return self.exposure_ms * 1e-3

    @property
    def line_delay_s(self) -> float:
        return self.line_delay_us * 1e-6

    @property
    def rolling_shutter(self) -> bool:
        return self.line_delay_us > 0

    @property
    def is_instantaneous(self) -> bool:
        """True when a frame is one pose (global shutter, no motion blur): a plain render suffices."""
        return not self.rolling_shutter and not (self.motion_blur and self.exposure_ms > 0)

    def readout_time_s(self, height: int) -> float:
        """Time from the first row's to the last row's mid-exposure: ``(H - 1) d`` [s]."""
        return (int(height) - 1) * self.line_delay_s

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SensorTiming:
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"SensorTiming: unknown keys {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)


def _check_height(height) -> int:
    if not isinstance(height, (int, np.integer)) or height < 1:
        raise InputError(f"height must be a positive integer, got {height!r}")
    return int(height)


def readout_index(height: int, readout: str = "top_to_bottom") -> np.ndarray:
    """Readout order ``r(j)`` of each image row ``j`` ``(H,)``: ``j`` or ``H - 1 - j``."""
    h = _check_height(height)
    j = np.arange(h)
    if readout == "top_to_bottom":
        return j
    if readout == "bottom_to_top":
        return h - 1 - j
    raise ConfigError(f"readout must be one of {READOUT_DIRECTIONS}, got {readout!r}")


def row_mid_times(t_frame_s, timing: SensorTiming, height: int) -> np.ndarray:
    """Mid-exposure time of every row: ``t_mid(j) = t_k + (r(j) + 0.5 - H/2) d``.

    Parameters
    ----------
    t_frame_s : scalar or (N,) frame timestamps [s]
    timing : the sensor timing
    height : image rows ``H``

    Returns
    -------
    (H,) or (N,H) times [s].
    """
    h = _check_height(height)
    t = np.asarray(t_frame_s, dtype=np.float64)
    r = readout_index(h, timing.readout).astype(np.float64)
    off = (r + 0.5 - h / 2.0) * timing.line_delay_s  # (r + 0.5 - H/2) d
    return t[..., None] + off


def row_exposure_windows(t_frame_s, timing: SensorTiming, height: int, exposure_ms=None) -> tuple[np.ndarray, np.ndarray]:
    """Start and end of every row's exposure ``(…,H)`` [s]: ``t_mid(j) -/+ e/2``.

    ``exposure_ms`` (scalar or per frame ``(N,)``) overrides ``timing.exposure_ms``.
    """
    mid = row_mid_times(t_frame_s, timing, height)
    e = timing.exposure_s if exposure_ms is None else np.asarray(exposure_ms, dtype=np.float64) * 1e-3
    e = np.asarray(e)[..., None] if np.ndim(e) else e
    return mid - 0.5 * e, mid + 0.5 * e


def row_knot_times(t_frame_s: float, timing: SensorTiming, height: int, n_knots: int,
                   exposure_ms: float | None = None) -> np.ndarray:
    """Times of the pose knots of each row used by the time-sampled renderer ``(H, n_knots)`` [s].

    With motion blur the knots split the row's exposure window evenly,
    ``t_start(j) + e m / (n_knots - 1)`` for ``m = 0 .. n_knots - 1``; without motion blur every knot is
    the row's mid-exposure instant (the row is rendered at one pose).
    """
    if np.ndim(t_frame_s) != 0:
        raise InputError("row_knot_times: t_frame_s must be a scalar (one frame)")
    if n_knots < 1:
        raise InputError(f"row_knot_times: n_knots must be >= 1, got {n_knots}")
    mid = row_mid_times(float(t_frame_s), timing, height)
    e = timing.exposure_s if exposure_ms is None else float(exposure_ms) * 1e-3
    if not timing.motion_blur or e == 0.0 or n_knots == 1:
        return np.repeat(mid[:, None], n_knots, axis=1)
    frac = np.linspace(0.0, 1.0, n_knots)
    return (mid - 0.5 * e)[:, None] + e * frac[None, :]


def frame_row_times(t_frame_s, timing: SensorTiming, height: int) -> dict:
    """Mid-exposure times of the first-read, middle and last-read rows of each frame.

    Returns
    -------
    dict with ``(N,)`` arrays ``t_first``, ``t_middle``, ``t_last`` [s] (rows read first / the row
    ``floor(H/2)`` / read last) and ``(N,)`` int arrays ``row_first``, ``row_middle``, ``row_last``.
    """
    h = _check_height(height)
    t = np.atleast_1d(np.asarray(t_frame_s, dtype=np.float64))
    mids = row_mid_times(t, timing, h)
    r = readout_index(h, timing.readout)
    j_first, j_last = int(np.argmin(r)), int(np.argmax(r))
    j_mid = h // 2
    n = len(t)
    return {
        "row_first": np.full(n, j_first), "t_first": mids[:, j_first],
        "row_middle": np.full(n, j_mid), "t_middle": mids[:, j_mid],
        "row_last": np.full(n, j_last), "t_last": mids[:, j_last],
    }


def rolling_shutter_records(trajectory, timing: SensorTiming, height: int, frame_times_s=None) -> dict:
    """Per-frame row times and the poses of the first-read, middle and last-read rows.

    Parameters
    ----------
    trajectory : :class:`bslam.trajectory.Trajectory` (continuous-time truth; poses are interpolated and,
        at the ends, extrapolated at constant velocity)
    timing : sensor timing
    height : image rows
    frame_times_s : (N,) frame timestamps; default ``trajectory.t_s``

    Returns
    -------
    dict: everything of :func:`frame_row_times` plus ``T_first``, ``T_middle``, ``T_last`` ``(N,4,4)``
    (``T_world_cam`` at those rows' mid-exposure times).
    """
    t = trajectory.t_s if frame_times_s is None else np.asarray(frame_times_s, dtype=np.float64)
    rec = frame_row_times(t, timing, height)
    for key in ("first", "middle", "last"):
        rec[f"T_{key}"] = trajectory.at(rec[f"t_{key}"], extrapolate=True)
    rec["t_frame"] = np.array(t, dtype=np.float64)
    return rec


_CSV_HEADER = ("id t_frame row_first t_first tx_first ty_first tz_first qx_first qy_first qz_first qw_first "
               "row_middle t_middle tx_middle ty_middle tz_middle qx_middle qy_middle qz_middle qw_middle "
               "row_last t_last tx_last ty_last tz_last qx_last qy_last qz_last qw_last")


def write_rolling_shutter_csv(path, records: dict, ids=None):
    """Write ``rolling_shutter.csv`` (space separated, ``#`` header): per frame the first/middle/last row
    indices, their mid-exposure times [s] and ``T_world_cam`` (TUM ``tx ty tz qx qy qz qw``, CV axes)."""
    n = len(records["t_frame"])
    ids = [f"{i:06d}" for i in range(n)] if ids is None else list(ids)
    lines = ["# " + _CSV_HEADER, "# " + TIMING_DEFINITION]
    parts = {}
    for key in ("first", "middle", "last"):
        tq, q = geo.translation_quat_xyzw_from_poses(records[f"T_{key}"])
        parts[key] = (tq, q)
    for k in range(n):
        row = [ids[k], f"{records['t_frame'][k]:.9f}"]
        for key in ("first", "middle", "last"):
            tq, q = parts[key]
            row.append(str(int(records[f"row_{key}"][k])))
            row.append(f"{records[f't_{key}'][k]:.9f}")
            row += [f"{v:.9f}" for v in tq[k]] + [f"{v:.9f}" for v in q[k]]
        lines.append(" ".join(row))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_rolling_shutter_csv(path) -> dict:
    """Read :func:`write_rolling_shutter_csv` output back into the same dict form (``ids`` added)."""
    from pathlib import Path

    from bslam.errors import FileFormatError

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise FileFormatError(f"cannot read: {e.strerror}", path) from e
    ids, rows = [], []
    for ln, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        f = s.split()
        if len(f) != 2 + 3 * 9:
            raise FileFormatError(f"expected {2 + 27} fields, got {len(f)}", path, ln)
        try:
            rows.append([float(x) for x in f[1:]])
        except ValueError:
            raise FileFormatError("not a number", path, ln) from None
        ids.append(f[0])
    a = np.array(rows, dtype=np.float64).reshape(-1, 28)
    out = {"ids": ids, "t_frame": a[:, 0]}
    for i, key in enumerate(("first", "middle", "last")):
        b = a[:, 1 + 9 * i: 1 + 9 * (i + 1)]
        out[f"row_{key}"] = b[:, 0].astype(int)
        out[f"t_{key}"] = b[:, 1]
        out[f"T_{key}"] = geo.poses_from_translation_quat_xyzw(b[:, 2:5], b[:, 5:9])
    return out


def write_sensor_timing_json(path, timing: SensorTiming, height: int, exposure_ms=None):
    """Write ``sensor_timing.json``: the settings, the definition of ``t_k`` and the row-time formula.

    ``exposure_ms`` (N,) records the per-frame exposure actually used, when known.
    """
    r = readout_index(height, timing.readout)
    d = {
        "settings": timing.to_dict(),
        "height": int(height),
        "line_delay_s": timing.line_delay_s,
        "readout_time_s": timing.readout_time_s(height),
        "definition": TIMING_DEFINITION,
        "row_mid_offset_s": {"formula": "(r + 0.5 - H/2) * line_delay_s",
                             "first_row": int(np.argmin(r)), "last_row": int(np.argmax(r)),
                             "first": float((0.5 - height / 2.0) * timing.line_delay_s),
                             "last": float((height - 0.5 - height / 2.0) * timing.line_delay_s)},
    }
    if exposure_ms is not None:
        d["exposure_ms"] = [float(x) for x in np.asarray(exposure_ms, dtype=np.float64)]
    return atomic_write_json(path, d)
