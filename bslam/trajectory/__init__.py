"""Trajectories: the :class:`Trajectory` type, generators and file formats."""

from bslam.trajectory.core import Trajectory, validate_times
from bslam.trajectory.generators import DEFAULT_FPS, RoundedPath, camera_rotation, loop, path, straight
from bslam.trajectory.io import (
    BlenderCamera,
    format_tum,
    read_blender_camera_json,
    read_trajectory,
    read_tum,
    trajectory_format,
    write_tum,
)

__all__ = [
    "Trajectory",
    "validate_times",
    "DEFAULT_FPS",
    "RoundedPath",
    "camera_rotation",
    "loop",
    "path",
    "straight",
    "BlenderCamera",
    "format_tum",
    "read_blender_camera_json",
    "read_trajectory",
    "read_tum",
    "trajectory_format",
    "write_tum",
]
