"""Visual odometry: the VO interface, the built-in direct sparse odometry and the upstream DSO adapter."""

from bslam.dso.interface import FrameStatus, VOResult, backend_names, get_backend, register_backend, vo_to_world

__all__ = ["FrameStatus", "VOResult", "backend_names", "get_backend", "register_backend", "vo_to_world"]
