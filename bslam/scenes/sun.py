"""Sun position: azimuth/elevation <-> direction, and putting the sun in front of the camera (contre-jour).

Convention (our Z-up world): azimuth ``a`` is measured from +X towards +Y (the same as trajectory
headings), elevation ``e`` above the horizon; the unit vector pointing *towards* the sun is
``d = (cos e cos a, cos e sin a, sin e)``.

The shipped worlds' XML rotate their sky map with ``$sun_azimuth`` / ``$sun_elevation`` (degrees):
``to_world = Rz(a) R_{-y}(e) Rz(-90)``, which takes the map's pole (local +Y, where the sun disc is)
to ``d``: ``Rz(-90) (0,1,0) = (1,0,0)``, ``R_{-y}(e) (1,0,0) = (cos e, 0, sin e)``, then ``Rz(a)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bslam.errors import InputError

__all__ = ["Sun", "sun_direction", "sun_from_direction", "sun_ahead", "as_sun"]


@dataclass(frozen=True)
class Sun:
    """Sun placement: ``azimuth_deg`` from +X towards +Y, ``elevation_deg`` above the horizon."""

    azimuth_deg: float
    elevation_deg: float

    def __post_init__(self):
        for k in ("azimuth_deg", "elevation_deg"):
            v = getattr(self, k)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise InputError(f"Sun.{k} must be a finite number, got {v!r}")
        if not -90.0 <= self.elevation_deg <= 90.0:
            raise InputError(f"Sun.elevation_deg must be in [-90, 90], got {self.elevation_deg}")
        object.__setattr__(self, "azimuth_deg", float(self.azimuth_deg))
        object.__setattr__(self, "elevation_deg", float(self.elevation_deg))

    @property
    def direction_world(self) -> np.ndarray:
        """(3,) unit vector towards the sun in our Z-up world."""
        return sun_direction(self.azimuth_deg, self.elevation_deg)

    def params(self) -> dict:
        """The XML parameters of the shipped worlds (degrees, as strings Mitsuba substitutes)."""
        return {"sun_azimuth": f"{self.azimuth_deg:.9g}", "sun_elevation": f"{self.elevation_deg:.9g}"}


def sun_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector towards the sun: ``(cos e cos a, cos e sin a, sin e)``."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def sun_from_direction(d) -> Sun:
    """Inverse of :func:`sun_direction` for any non-zero ``d (3,)`` (normalised first)."""
    d = np.asarray(d, dtype=np.float64)
    n = np.linalg.norm(d)
    if d.shape != (3,) or not np.isfinite(n) or n < 1e-12:
        raise InputError(f"sun direction must be a finite non-zero 3-vector, got {d!r}")
    d = d / n
    return Sun(math.degrees(math.atan2(d[1], d[0])), math.degrees(math.asin(np.clip(d[2], -1.0, 1.0))))


def sun_ahead(trajectory, frame_index: int = 0, elevation_deg: float = 10.0, azimuth_offset_deg: float = 0.0) -> Sun:
    """Sun straight ahead of the camera at ``frame_index`` (contre-jour), ``elevation_deg`` above the horizon.

    The azimuth is the camera's viewing direction (its CV +z axis) projected on the ground plane,
    plus ``azimuth_offset_deg``. With a vertical field of view of ``2 v`` the disc is inside the
    image when ``elevation - pitch < v``.
    """
    T = trajectory.T_world_cam
    n = len(T)
    if not -n <= frame_index < n:
        raise InputError(f"sun_ahead: frame_index {frame_index} out of range for {n} poses")
    z = T[frame_index, :3, 2]
    if math.hypot(z[0], z[1]) < 1e-9:
        raise InputError("sun_ahead: the camera looks straight up or down; no horizontal heading")
    return Sun(math.degrees(math.atan2(z[1], z[0])) + azimuth_offset_deg, elevation_deg)


def as_sun(sun) -> Sun | None:
    """Accept ``None``, a :class:`Sun`, a ``(azimuth_deg, elevation_deg)`` pair or a dict with those keys."""
    if sun is None or isinstance(sun, Sun):
        return sun
    if isinstance(sun, dict):
        unknown = set(sun) - {"azimuth_deg", "elevation_deg"}
        if unknown or len(sun) != 2:
            raise InputError(f"sun: expected keys azimuth_deg and elevation_deg, got {sorted(sun)}")
        return Sun(sun["azimuth_deg"], sun["elevation_deg"])
    try:
        a, e = sun
    except (TypeError, ValueError):
        raise InputError(f"sun: expected Sun, (azimuth_deg, elevation_deg) or a dict, got {sun!r}") from None
    return Sun(a, e)
