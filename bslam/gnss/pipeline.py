"""File-level GNSS helpers used by the CLI (and callable directly): simulate to files, read any fix file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bslam.errors import FileFormatError
from bslam.gnss.fixes import GeodeticOrigin, GnssFixes
from bslam.gnss.io import read_gnss_csv, read_nmea, write_gnss_csv, write_gpx, write_nmea
from bslam.gnss.simulate import GnssConfig, simulate_gnss

__all__ = ["simulate_gnss_files", "read_gnss_file"]


def simulate_gnss_files(gt_path, out_csv, config: GnssConfig | None = None, *, seed: int = 0,
                        nmea=None, gpx=None) -> GnssFixes:
    """Read a ground-truth trajectory (TUM or Blender camera JSON), simulate fixes with ``config`` and
    ``numpy.random.default_rng(seed)``,
    write them as bslam CSV (and NMEA / GPX when paths are given). Returns the fixes."""
    from bslam.fsutil import check_output_file
    from bslam.trajectory import read_trajectory

    for path, what in ((out_csv, "GNSS CSV"), (nmea, "NMEA file"), (gpx, "GPX file")):
        if path:
            check_output_file(path, what)  # before any work
    gt = read_trajectory(gt_path)
    fixes = simulate_gnss(gt, config, rng=np.random.default_rng(int(seed)))
    write_gnss_csv(out_csv, fixes)
    if nmea:
        write_nmea(nmea, fixes)
    if gpx:
        write_gpx(gpx, fixes)
    return fixes


def read_gnss_file(path, origin: GeodeticOrigin | None = None, epoch=None,
                   nmea_origin: GeodeticOrigin | None = None) -> GnssFixes:
    """Read fixes from a bslam/any CSV or an NMEA 0183 log (detected by a first sentence starting with ``$``).

    ``origin`` sets the ENU origin (default: the CSV's own; for NMEA ``nmea_origin``, else the first
    fix). For NMEA,
    ``epoch`` (a timezone-aware UTC datetime) is the time of ``t_s = 0``; default the first fix.
    """
    path = Path(path)
    if not path.is_file():
        raise FileFormatError("file not found", path)
    with path.open("r", encoding="utf-8", errors="replace") as f:
        first = ""
        for line in f:
            if line.strip():
                first = line.strip()
                break
    if first.startswith("$"):
        fixes = read_nmea(path, origin=origin or nmea_origin, epoch=epoch)
        if origin is None and nmea_origin is not None:
            fixes.meta["origin_source"] = "default"  # the caller's default, not one the user gave
        return fixes
    return read_gnss_csv(path, origin=origin)
