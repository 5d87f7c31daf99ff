"""GNSS: the :class:`GnssFixes` type, receiver simulation, WGS84 geodesy (geodetic / ECEF / ENU), file formats.

World = local ENU (x East, y North, z Up) [m] at a :class:`GeodeticOrigin`.
"""

from bslam.gnss.fixes import DEFAULT_ORIGIN, GeodeticOrigin, GnssFixes
from bslam.gnss.geodesy import (
    ecef_to_enu,
    ecef_to_geodetic,
    enu_to_ecef,
    enu_to_geodetic,
    geodetic_to_ecef,
    geodetic_to_enu,
)
from bslam.gnss.io import (
    DEFAULT_EPOCH,
    format_nmea,
    nmea_checksum,
    nmea_sentences,
    read_gnss_csv,
    read_nmea,
    write_gnss_csv,
    write_gpx,
    write_nmea,
)
from bslam.gnss.simulate import PAPER_GNSS, GnssConfig, gauss_markov, simulate_gnss

__all__ = [
    "DEFAULT_ORIGIN",
    "GeodeticOrigin",
    "GnssFixes",
    "ecef_to_enu",
    "ecef_to_geodetic",
    "enu_to_ecef",
    "enu_to_geodetic",
    "geodetic_to_ecef",
    "geodetic_to_enu",
    "DEFAULT_EPOCH",
    "format_nmea",
    "nmea_checksum",
    "nmea_sentences",
    "read_gnss_csv",
    "read_nmea",
    "write_gnss_csv",
    "write_gpx",
    "write_nmea",
    "PAPER_GNSS",
    "GnssConfig",
    "gauss_markov",
    "simulate_gnss",
]
