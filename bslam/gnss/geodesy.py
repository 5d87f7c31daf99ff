"""WGS84 geodesy: geodetic (lat, lon, h) <-> ECEF <-> local ENU, vectorised numpy.

Angles in degrees at the interface, heights are ellipsoidal [m]. ENU = East, North, Up of the
tangent plane at a :class:`~bslam.gnss.fixes.GeodeticOrigin` (bslam's world frame).
"""

from __future__ import annotations

import numpy as np

from bslam.errors import InputError
from bslam.gnss.fixes import GeodeticOrigin

__all__ = [
    "WGS84_A",
    "WGS84_F",
    "WGS84_B",
    "WGS84_E2",
    "geodetic_to_ecef",
    "ecef_to_geodetic",
    "R_enu_from_ecef",
    "ecef_to_enu",
    "enu_to_ecef",
    "geodetic_to_enu",
    "enu_to_geodetic",
]

WGS84_A = 6378137.0  #: semi-major axis [m]
WGS84_F = 1.0 / 298.257223563  #: flattening
WGS84_B = WGS84_A * (1.0 - WGS84_F)  #: semi-minor axis [m]
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  #: first eccentricity squared


def _origin(origin) -> GeodeticOrigin:
    if isinstance(origin, GeodeticOrigin):
        return origin
    try:
        return GeodeticOrigin(*origin)
    except TypeError:
        raise InputError(f"origin must be a GeodeticOrigin or (lat_deg, lon_deg, alt_m), got {origin!r}") from None


def geodetic_to_ecef(lat_deg, lon_deg, h_m) -> np.ndarray:
    """ECEF ``(...,3)`` [m] of geodetic coordinates (broadcast).

    ``N = a / sqrt(1 - e² sin²φ)``; ``x = (N + h) cosφ cosλ``, ``y = (N + h) cosφ sinλ``,
    ``z = (N (1 - e²) + h) sinφ``.
    """
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    h = np.asarray(h_m, dtype=np.float64)
    sl, cl = np.sin(lat), np.cos(lat)
    N = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    x = (N + h) * cl * np.cos(lon)
    y = (N + h) * cl * np.sin(lon)
    z = (N * (1.0 - WGS84_E2) + h) * sl
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def ecef_to_geodetic(xyz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Geodetic ``(lat_deg, lon_deg, h_m)`` of ECEF points ``(...,3)``.

    Fixed-point iteration on latitude, ``φ = atan2(z + e² N sinφ, p)`` with ``p = sqrt(x² + y²)``,
    started from Bowring's parametric guess; converges to < 1e-12 rad in a few steps for any point
    outside a small region around the Earth's centre. Height from
    ``h = p cosφ + z sinφ - a sqrt(1 - e² sin²φ)`` (well conditioned at the poles too).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.shape[-1] != 3:
        raise InputError(f"ecef_to_geodetic: expected (...,3) points, got {xyz.shape}")
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    # Bowring's initial guess via the parametric latitude
    ep2 = WGS84_E2 / (1.0 - WGS84_E2)
    beta = np.arctan2(z * WGS84_A, p * WGS84_B)
    lat = np.arctan2(z + ep2 * WGS84_B * np.sin(beta) ** 3, p - WGS84_E2 * WGS84_A * np.cos(beta) ** 3)
    for _ in range(5):
        sl = np.sin(lat)
        N = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
        lat = np.arctan2(z + WGS84_E2 * N * sl, p)
    sl, cl = np.sin(lat), np.cos(lat)
    h = p * cl + z * sl - WGS84_A * np.sqrt(1.0 - WGS84_E2 * sl * sl)
    return np.degrees(lat), np.degrees(lon), h


def R_enu_from_ecef(lat_deg: float, lon_deg: float) -> np.ndarray:
    """Rotation ``(3,3)`` taking ECEF vectors to ENU at (lat, lon): rows are the E, N, U unit vectors."""
    la, lo = np.radians(lat_deg), np.radians(lon_deg)
    sla, cla, slo, clo = np.sin(la), np.cos(la), np.sin(lo), np.cos(lo)
    return np.array([
        [-slo, clo, 0.0],
        [-sla * clo, -sla * slo, cla],
        [cla * clo, cla * slo, sla],
    ])


def ecef_to_enu(xyz, origin) -> np.ndarray:
    """ENU ``(...,3)`` [m]: ``R_enu_ecef (xyz - xyz_origin)``."""
    o = _origin(origin)
    x0 = geodetic_to_ecef(o.lat_deg, o.lon_deg, o.alt_m)
    R = R_enu_from_ecef(o.lat_deg, o.lon_deg)
    return (np.asarray(xyz, dtype=np.float64) - x0) @ R.T


def enu_to_ecef(enu, origin) -> np.ndarray:
    """ECEF ``(...,3)`` [m]: ``xyz_origin + R_enu_ecef^T enu``."""
    o = _origin(origin)
    x0 = geodetic_to_ecef(o.lat_deg, o.lon_deg, o.alt_m)
    R = R_enu_from_ecef(o.lat_deg, o.lon_deg)
    return np.asarray(enu, dtype=np.float64) @ R + x0


def geodetic_to_enu(lat_deg, lon_deg, h_m, origin) -> np.ndarray:
    """ENU ``(...,3)`` [m] of geodetic coordinates relative to ``origin``."""
    return ecef_to_enu(geodetic_to_ecef(lat_deg, lon_deg, h_m), origin)


def enu_to_geodetic(enu, origin) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Geodetic ``(lat_deg, lon_deg, h_m)`` of ENU points ``(...,3)`` relative to ``origin``."""
    return ecef_to_geodetic(enu_to_ecef(enu, origin))
