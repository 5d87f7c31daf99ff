"""The immutable :class:`Trajectory` type: timestamps and camera-to-world poses."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bslam import geometry as geo
from bslam.errors import InputError, TimestampError

__all__ = ["Trajectory", "validate_times"]


def validate_times(t_s, name: str = "t_s") -> np.ndarray:
    """Return a float64 copy of ``t_s`` after checking it is 1-D, finite and strictly increasing."""
    t = np.array(t_s, dtype=np.float64, copy=True)
    if t.ndim != 1:
        raise TimestampError(f"{name}: expected a 1-D array of times, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        i = int(np.argmin(np.isfinite(t)))
        raise TimestampError(f"{name}: time {i} is not finite ({float(t[i])!r})")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        raise TimestampError(
            f"{name}: times must be strictly increasing; t[{i + 1}] = {float(t[i + 1])!r} <= t[{i}] = {float(t[i])!r}"
        )
    return t


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Camera trajectory: times ``t_s (N,)`` [s] and poses ``T_world_cam (N,4,4)`` (CV camera axes).

    Immutable: arrays are copied on construction and marked read-only. Every method returns new
    arrays or a new :class:`Trajectory`.
    """

    t_s: np.ndarray
    T_world_cam: np.ndarray
    name: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        t = validate_times(self.t_s, "Trajectory.t_s")
        T = geo.validate_poses(self.T_world_cam, "Trajectory.T_world_cam")
        if len(t) != len(T):
            raise InputError(f"Trajectory: {len(t)} times but {len(T)} poses")
        if len(t) == 0:
            raise InputError("Trajectory: needs at least one pose")
        t.setflags(write=False)
        T.setflags(write=False)
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "T_world_cam", T)
        object.__setattr__(self, "meta", dict(self.meta))

    # --- basic properties
    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def positions(self) -> np.ndarray:
        """Camera centres in the world ``(N,3)`` [m]."""
        return np.array(self.T_world_cam[:, :3, 3])

    @property
    def rotations(self) -> np.ndarray:
        """Rotations ``R_world_cam (N,3,3)``."""
        return np.array(self.T_world_cam[:, :3, :3])

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    @property
    def fps(self) -> float:
        """Mean frame rate [1/s] (``nan`` for a single pose)."""
        if len(self) < 2:
            return float("nan")
        return float((len(self) - 1) / self.duration_s)

    def path_length_m(self) -> float:
        """Sum of distances between consecutive camera centres [m]."""
        return float(np.sum(np.linalg.norm(np.diff(self.positions, axis=0), axis=1)))

    def velocities(self) -> np.ndarray:
        """World-frame camera velocity ``(N,3)`` [m/s] by central differences (one-sided at the ends)."""
        p = self.positions
        if len(self) < 2:
            return np.zeros_like(p)
        return np.gradient(p, self.t_s, axis=0)

    def speeds(self) -> np.ndarray:
        """Speed ``(N,)`` [m/s]."""
        return np.linalg.norm(self.velocities(), axis=1)

    def quat_xyzw(self) -> np.ndarray:
        """Orientations as ``(N,4)`` quaternions, ``xyzw``."""
        return geo.quat_xyzw_from_rotation(self.T_world_cam[:, :3, :3])

    # --- queries
    def at(self, t_query_s, extrapolate: bool = False) -> np.ndarray:
        """Interpolated poses at ``t_query_s`` (linear position, slerp rotation): ``(M,4,4)`` or ``(4,4)``."""
        return geo.interpolate_poses(self.t_s, self.T_world_cam, t_query_s, extrapolate=extrapolate)

    def resample(self, t_query_s, name: str | None = None) -> Trajectory:
        """A new trajectory at the given times (interpolated)."""
        tq = validate_times(np.atleast_1d(t_query_s), "t_query_s")
        return Trajectory(tq, self.at(tq), name=self.name if name is None else name, meta=self.meta)

    def __getitem__(self, idx) -> Trajectory:
        """Slice or index array; always returns a :class:`Trajectory`."""
        if isinstance(idx, (int, np.integer)):
            idx = slice(int(idx), int(idx) + 1 if int(idx) != -1 else None)
        return Trajectory(self.t_s[idx], self.T_world_cam[idx], name=self.name, meta=self.meta)

    def transformed(self, T_new_world) -> Trajectory:
        """Express the trajectory in another world frame: ``T_new_cam = T_new_world @ T_world_cam``."""
        T_new_world = geo.validate_poses(T_new_world, "T_new_world")[0]
        return Trajectory(self.t_s, T_new_world @ self.T_world_cam, name=self.name, meta=self.meta)

    def with_times(self, t_s) -> Trajectory:
        return Trajectory(t_s, self.T_world_cam, name=self.name, meta=self.meta)

    def __repr__(self) -> str:
        return (
            f"Trajectory(name={self.name!r}, n={len(self)}, duration={self.duration_s:.3f} s, "
            f"length={self.path_length_m():.3f} m)"
        )
