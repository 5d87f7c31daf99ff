"""The :class:`GnssFixes` type: a time series of position fixes in the local ENU world frame.

World frame = local East-North-Up tangent plane at a geodetic origin (WGS84): world x = East,
y = North, z = Up, metres. This is the same right-handed Z-up frame as bslam's world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bslam.errors import InputError
from bslam.trajectory import validate_times

__all__ = ["GnssFixes", "GeodeticOrigin", "DEFAULT_ORIGIN"]


@dataclass(frozen=True)
class GeodeticOrigin:
    """Origin of the local ENU frame: WGS84 latitude, longitude [deg] and ellipsoidal height [m]."""

    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = 0.0

    def __post_init__(self):
        for k in ("lat_deg", "lon_deg", "alt_m"):
            v = float(getattr(self, k))
            if not np.isfinite(v):
                raise InputError(f"GeodeticOrigin.{k} must be finite, got {v!r}")
            object.__setattr__(self, k, v)
        if not -90.0 <= self.lat_deg <= 90.0:
            raise InputError(f"GeodeticOrigin.lat_deg must be in [-90, 90], got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 360.0:
            raise InputError(f"GeodeticOrigin.lon_deg must be in [-180, 360], got {self.lon_deg}")

    def as_dict(self) -> dict:
        return {"lat_deg": self.lat_deg, "lon_deg": self.lon_deg, "alt_m": self.alt_m}


#: Default origin (Poznan, Poland - an arbitrary mid-latitude place) used when none is given.
DEFAULT_ORIGIN = GeodeticOrigin(52.4064, 16.9252, 100.0)


@dataclass(frozen=True, eq=False)
class GnssFixes:
    """Position fixes ``(M,)`` in the local ENU world frame.

    Attributes
    ----------
    t_s : (M,) time stamp of each fix [s], strictly increasing: when the fix is *available*
        (a logger's receive time). With a latency ``L`` the position is that of time ``t_s - L``.
    enu : (M,3) antenna position East, North, Up [m]
    cov : (M,3,3) covariance the receiver reports for the fix [m^2] (may differ from the true error)
    t_valid_s : (M,) time the position refers to (``t_s - latency``); defaults to ``t_s``
    frame : optional (M,) int, index of the frame each fix was simulated at (-1 when not at a frame)
    true_error : optional (M,3) true error ``enu - truth`` [m] (simulation only)
    outlier : optional (M,) bool, multipath outliers (simulation only)
    quality : (M,) int NMEA fix quality (1 = GPS fix; default all 1)
    num_sats : (M,) int satellites used (default 10)
    origin : the :class:`GeodeticOrigin` of the ENU frame
    meta : free-form (simulation settings, source file)
    """

    t_s: np.ndarray
    enu: np.ndarray
    cov: np.ndarray
    t_valid_s: np.ndarray | None = None
    frame: np.ndarray | None = None
    true_error: np.ndarray | None = None
    outlier: np.ndarray | None = None
    quality: np.ndarray | None = None
    num_sats: np.ndarray | None = None
    origin: GeodeticOrigin = DEFAULT_ORIGIN
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        t = np.asarray(self.t_s, dtype=np.float64).reshape(-1)
        if len(t):
            t = validate_times(t, "GnssFixes.t_s")
        m = len(t)
        enu = np.array(self.enu, dtype=np.float64).reshape(m, 3) if m else np.zeros((0, 3))
        if not np.all(np.isfinite(enu)):
            i = int(np.argmin(np.all(np.isfinite(enu), axis=1)))
            raise InputError(f"GnssFixes.enu: fix {i} is not finite")
        cov = np.array(self.cov, dtype=np.float64)
        if cov.shape != (m, 3, 3):
            raise InputError(f"GnssFixes.cov must have shape ({m},3,3), got {cov.shape}")
        if not np.all(np.isfinite(cov)):
            raise InputError("GnssFixes.cov must be finite")
        tv = t.copy() if self.t_valid_s is None else np.asarray(self.t_valid_s, dtype=np.float64).reshape(-1)
        if tv.shape != (m,):
            raise InputError(f"GnssFixes.t_valid_s must have shape ({m},), got {tv.shape}")

        def opt(name, dtype, cols=None, default=None):
            v = getattr(self, name)
            if v is None:
                return None if default is None else np.full(m, default, dtype=dtype)
            a = np.asarray(v, dtype=dtype)
            want = (m,) if cols is None else (m, cols)
            if a.shape != want:
                raise InputError(f"GnssFixes.{name} must have shape {want}, got {a.shape}")
            return a.copy()

        vals = {
            "t_s": t, "enu": enu, "cov": cov, "t_valid_s": tv,
            "frame": opt("frame", np.int64),
            "true_error": opt("true_error", np.float64, 3),
            "outlier": opt("outlier", bool),
            "quality": opt("quality", np.int64, default=1),
            "num_sats": opt("num_sats", np.int64, default=10),
        }
        for k, v in vals.items():
            if v is not None:
                v.setflags(write=False)
            object.__setattr__(self, k, v)
        if not isinstance(self.origin, GeodeticOrigin):
            object.__setattr__(self, "origin", GeodeticOrigin(*self.origin))
        object.__setattr__(self, "meta", dict(self.meta))

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def sigma(self) -> np.ndarray:
        """Reported standard deviations ``(M,3)`` [m] (square roots of the covariance diagonals)."""
        return np.sqrt(np.clip(np.diagonal(self.cov, axis1=1, axis2=2), 0.0, None))

    def select(self, mask) -> GnssFixes:
        """A new :class:`GnssFixes` with the fixes where ``mask`` (bool (M,) or index array) holds."""
        idx = np.arange(len(self))[np.asarray(mask)]

        def take(a):
            return None if a is None else a[idx]

        return GnssFixes(
            t_s=self.t_s[idx], enu=self.enu[idx], cov=self.cov[idx], t_valid_s=self.t_valid_s[idx],
            frame=take(self.frame), true_error=take(self.true_error), outlier=take(self.outlier),
            quality=take(self.quality), num_sats=take(self.num_sats), origin=self.origin, meta=self.meta,
        )

    def __repr__(self) -> str:
        span = f"{self.t_s[0]:.3f}..{self.t_s[-1]:.3f} s" if len(self) else "empty"
        return f"GnssFixes(n={len(self)}, {span}, origin={self.origin.as_dict()})"
