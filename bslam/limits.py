"""Limits on the sizes a user can type, checked before any work starts.

A size typed on the command line or in a TOML file (frames of a trajectory, IMU samples, the runs of a study)
sets how long bslam works and how much memory it takes. Each such size is checked here against a named
limit before the work starts, so a slip (``--rate 1e9``, an axis product of a million variants, a trajectory
with a gap of days) stops at once with a message naming the size, the limit and how to lift it, instead of
running for hours or being killed for memory.

======================  =============  ====================================================================
limit                   default        what it bounds (and what one unit costs)
======================  =============  ====================================================================
``frames``              1,000,000      frames of one trajectory (11 h at 25 fps; ~1 KiB of poses and
                                       bookkeeping each, plus a rendered frame each)
``imu_samples``         20,000,000     samples of one simulated IMU (28 h at 200 Hz; measured peak
                                       490-590 B each while simulated from a TUM file's spline, so
                                       ~10-12 GB at the limit, and the CSV's lines on top)
``gnss_fixes``          20,000,000     fixes of one simulated GNSS receiver (``rate_hz``; as IMU samples)
``study_runs``          10,000         runs of one study (variants x seeds; each is validated, planned
                                       and given a run folder before anything runs: ~3 ms each)
======================  =============  ====================================================================

Each limit is lifted (or lowered) with the environment variable ``BSLAM_MAX_<NAME>`` (``BSLAM_MAX_FRAMES=5000000
bslam ...``); :func:`limit` reads it at every check.
"""

from __future__ import annotations

import os

from bslam.errors import InputError

__all__ = ["LIMITS", "limit", "check_limit"]

#: name -> (default, what is counted)
LIMITS = {
    "frames": (1_000_000, "frames of a trajectory"),
    "imu_samples": (20_000_000, "IMU samples"),
    "gnss_fixes": (20_000_000, "GNSS fixes"),
    "study_runs": (10_000, "runs of a study (variants x seeds)"),
    # one frame is traced as one wavefront of width x height x spp lanes, each holding a path's state (a few
    # hundred bytes): 2^26 lanes (1920x1080 at 32 spp) is several GB
    "samples_per_frame": (2**26, "samples of one frame (width x height x spp, traced as one wavefront)"),
}


def _env(name: str) -> str:
    return f"BSLAM_MAX_{name.upper()}"


def limit(name: str) -> int:
    """The limit ``name`` (a key of :data:`LIMITS`): ``BSLAM_MAX_<NAME>`` when set, else the default.

    A variable that is not a positive integer raises :class:`~bslam.errors.InputError` naming it."""
    default, _ = LIMITS[name]
    raw = os.environ.get(_env(name), "").strip().replace("_", "")
    if not raw:
        return default
    try:
        v = int(float(raw))  # "5000000", "5e6", "5_000_000"
    except (ValueError, OverflowError):
        v = 0
    if v < 1:
        raise InputError(f"{_env(name)}={os.environ[_env(name)]!r}: must be a positive integer (a limit on "
                         f"{LIMITS[name][1]})")
    return v


def check_limit(name: str, n, what: str, error=InputError) -> int:
    """Raise ``error`` when the count ``n`` exceeds the limit ``name``; returns ``int(n)``.

    ``what`` says where the count comes from (``"bslam imu: 1e+09 Hz over 10 s"``); the message adds the count,
    the limit and the variable that lifts it.
    """
    lim = limit(name)
    if n > lim:
        shown = f"{int(n):,}" if n < 1e15 else f"{float(n):.3g}"
        raise error(f"{what}: {shown} {LIMITS[name][1]}, more than the limit of {lim:,} (bslam.limits; "
                    f"set {_env(name)} to lift it if you mean it)")
    return int(n)
