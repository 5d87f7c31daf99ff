"""Rendering: camera intrinsics, the per-pose renderer and the sequence writer.

Public API::

    from bslam.render import Camera, Renderer, render_sequence, sensor_dict
"""

from bslam.render.camera import SAMPLERS, Camera, sensor_dict
from bslam.render.renderer import Renderer, default_integrator_dict, scene_of
from bslam.render.sequence import (
    camera_for_scene,
    frame_seed,
    render_scene,
    render_sequence,
    settings_hash,
    sun_pixel,
)

__all__ = ["Camera", "SAMPLERS", "sensor_dict", "Renderer", "default_integrator_dict", "scene_of", "render_sequence",
           "frame_seed", "settings_hash", "sun_pixel", "render_scene", "camera_for_scene"]
