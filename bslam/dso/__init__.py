"""Visual odometry: the VO interface, the built-in direct sparse odometry and the upstream DSO adapter.

Public entry points: :func:`run_vo` (a backend by name on a sequence), :class:`VOResult` and
:class:`FrameStatus`, :func:`save_vo_result` / :func:`load_vo_result`, :func:`place_in_world`,
(dataset readers and writers: :mod:`bslam.datasets`). Backends register themselves in the registry
(``register_backend``); ``builtin`` and ``upstream`` load on first use.
"""

from bslam.dso.first_map import check_first_map
from bslam.dso.interface import (
    FrameStatus,
    VOResult,
    backend_names,
    complete_by_interpolation,
    flag_doubtful_poses,
    get_backend,
    origin_frame,
    place_in_world,
    place_segments,
    register_backend,
    result_from_poses,
    vo_to_world,
    world_from_vo,
)
from bslam.dso.io import load_vo_result, save_vo_result, sidecar_paths
from bslam.dso.run import run_vo

__all__ = [
    "FrameStatus",
    "VOResult",
    "backend_names",
    "complete_by_interpolation",
    "flag_doubtful_poses",
    "check_first_map",
    "get_backend",
    "origin_frame",
    "place_in_world",
    "place_segments",
    "register_backend",
    "result_from_poses",
    "vo_to_world",
    "world_from_vo",
    "load_vo_result",
    "save_vo_result",
    "sidecar_paths",
    "run_vo",
]
