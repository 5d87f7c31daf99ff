"""Rendering: camera intrinsics, the per-pose renderer and the sequence writer.

Typical use::

    from bslam.scenes import load_scene
    from bslam.render import Renderer, render_sequence, camera_for_scene
    from bslam.effects.timing import SensorTiming

    handle = load_scene("city_straight")
    cam = camera_for_scene(handle, 640, 480)
    traj = handle.default_trajectory(25.0)
    r = Renderer(handle, cam, spp=16)                   # loads nothing new; compiles on the first frame
    rad = r.render(traj.T_world_cam[0], seed=1)         # (480, 640, 3) float32 linear radiance
    rs = r.render_timed(traj, traj.t_s[10], SensorTiming(line_delay_us=30, motion_blur=True))
    seq = render_sequence(handle, traj, cam, "out/seq", spp=16, seed=0, frames=100)

Conventions: poses are ``T_world_cam`` (CV camera axes, our Z-up world); the sensor pose in the scene is
``T_scene_world @ T_world_cam @ diag(-1, -1, 1, 1)``. Frames are linear radiance until the photometric
pipeline (:mod:`bslam.effects.photometric`) turns them into 8-bit images.
"""

from bslam.render.camera import SAMPLERS, Camera, sensor_dict
from bslam.render.denoise import DenoiseSettings, denoise_frame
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
           "frame_seed", "settings_hash", "sun_pixel", "render_scene", "camera_for_scene", "DenoiseSettings",
           "denoise_frame"]
