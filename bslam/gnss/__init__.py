"""GNSS: the :class:`GnssFixes` type, receiver simulation, geodesy (WGS84 / ECEF / ENU) and file formats."""

from bslam.gnss.fixes import DEFAULT_ORIGIN, GeodeticOrigin, GnssFixes

__all__ = ["DEFAULT_ORIGIN", "GeodeticOrigin", "GnssFixes"]
