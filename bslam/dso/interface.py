"""The visual-odometry interface: what every VO backend returns (:class:`VOResult`) and the registry.

VO frame: the first camera's frame (CV axes: x right, y down, z forward), in the VO's own
(unknown) scale. ``T_vo_cam[k]`` is camera-to-VO for frame ``k``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from bslam import geometry as geo
from bslam.errors import InputError, VOError
from bslam.trajectory import Trajectory

__all__ = ["FrameStatus", "VOResult", "register_backend", "backend_names", "get_backend", "vo_to_world"]


class FrameStatus(IntEnum):
    """Per-frame VO status."""

    TRACKED = 0  #: pose estimated by the VO
    NOT_INITIALISED = 1  #: VO still bootstrapping; no pose
    LOST = 2  #: tracking failed at this frame; no pose (a restart may follow)
    INTERPOLATED = 3  #: pose filled in by interpolation between estimated poses (not a VO output)


@dataclass(eq=False)
class VOResult:
    """Per-frame VO output.

    Attributes
    ----------
    t_s : (N,) frame timestamps [s] (all frames of the input sequence)
    T_vo_cam : (N,4,4) camera-to-VO poses; NaN where ``status`` is NOT_INITIALISED or LOST
    status : (N,) :class:`FrameStatus` codes (int8)
    is_keyframe : (N,) bool
    points_vo : optional mapping keyframe index -> (M,3) points in the VO frame (VO scale)
    segment : (N,) int, tracking segment id (increments after each restart; -1 for no pose)
    timings : dict of named timings [s] (e.g. ``total_s``, ``per_frame_ms``)
    backend : backend name; ``meta`` free-form details (settings, notes)
    """

    t_s: np.ndarray
    T_vo_cam: np.ndarray
    status: np.ndarray
    is_keyframe: np.ndarray
    points_vo: dict[int, np.ndarray] = field(default_factory=dict)
    segment: np.ndarray | None = None
    timings: dict = field(default_factory=dict)
    backend: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.t_s = np.asarray(self.t_s, dtype=np.float64)
        n = len(self.t_s)
        self.T_vo_cam = np.asarray(self.T_vo_cam, dtype=np.float64)
        self.status = np.asarray(self.status, dtype=np.int8)
        self.is_keyframe = np.asarray(self.is_keyframe, dtype=bool)
        if self.T_vo_cam.shape != (n, 4, 4) or self.status.shape != (n,) or self.is_keyframe.shape != (n,):
            raise InputError(
                f"VOResult: shapes disagree: t_s {self.t_s.shape}, T_vo_cam {self.T_vo_cam.shape}, "
                f"status {self.status.shape}, is_keyframe {self.is_keyframe.shape}"
            )
        if self.segment is None:
            self.segment = np.where(self.has_pose, 0, -1)
        self.segment = np.asarray(self.segment, dtype=np.int64)
        hp = self.has_pose
        if hp.any():
            geo.validate_poses(self.T_vo_cam[hp], "VOResult.T_vo_cam")

    @property
    def has_pose(self) -> np.ndarray:
        """Frames with a pose (TRACKED or INTERPOLATED)."""
        return (self.status == FrameStatus.TRACKED) | (self.status == FrameStatus.INTERPOLATED)

    @property
    def tracked(self) -> np.ndarray:
        return self.status == FrameStatus.TRACKED

    @property
    def tracked_fraction(self) -> float:
        return float(np.mean(self.tracked)) if len(self.t_s) else 0.0

    def trajectory(self, include_interpolated: bool = True, segment: int | None = None) -> Trajectory:
        """The frames with poses as a :class:`Trajectory` (VO frame, VO scale)."""
        m = self.has_pose if include_interpolated else self.tracked
        if segment is not None:
            m = m & (self.segment == segment)
        if not m.any():
            raise VOError(f"VO result ({self.backend}) has no poses")
        return Trajectory(self.t_s[m], self.T_vo_cam[m], name=f"vo_{self.backend}")


def vo_to_world(T_vo_cam, T_world_cam0, scale: float = 1.0) -> np.ndarray:
    """Place VO poses in the world with the first ground-truth pose; scale stays as given.

    The VO frame is the first camera's frame, so ``T_world_vo = T_world_cam0`` (CV axes, "up" is
    -y of the VO frame). Positions are ``R_w0 (s p_vo) + t_w0``, rotations ``R_w0 R_vo``.
    """
    T = np.asarray(T_vo_cam, dtype=np.float64).copy()
    T[..., :3, 3] *= scale
    return np.matmul(np.asarray(T_world_cam0, dtype=np.float64), T)


_BACKENDS: dict[str, Callable] = {}


def register_backend(name: str, runner: Callable) -> None:
    """Register ``runner(sequence, **settings) -> VOResult`` under ``name``."""
    _BACKENDS[name] = runner


def backend_names() -> list[str]:
    _load_builtin_backends()
    return sorted(_BACKENDS)


def get_backend(name: str) -> Callable:
    _load_builtin_backends()
    if name not in _BACKENDS:
        raise InputError(f"unknown VO backend {name!r}; available: {', '.join(sorted(_BACKENDS)) or 'none'}")
    return _BACKENDS[name]


def _load_builtin_backends() -> None:
    """Import the backends shipped with bslam (each registers itself on import)."""
    import importlib

    for mod in ("bslam.dso.builtin", "bslam.dso.upstream"):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name != mod:
                raise
