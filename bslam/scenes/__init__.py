"""Worlds to render: the four shipped procedural worlds and any Mitsuba 3 XML (e.g. mitsuba-blender exports).

Public API::

    h = load_scene("city_straight")            # or a path to an XML file
    h.scene, h.T_scene_world, h.xml_camera, h.xml_T_world_cam, h.default_trajectory(), h.sun_direction_world
    list_scenes(); build_scenes(out_dir=None, names=None, seed=0)
    sun_ahead(trajectory, frame_index, elevation_deg) -> Sun      # contre-jour: load_scene(..., sun=...)

A quick look (renders, so it lives with the renderer): ``bslam.render.preview.preview(name_or_xml, "view.png")``.
"""

from bslam.scenes.build import SHIPPED_DIR, WORLD_NAMES, build_scenes
from bslam.scenes.loader import SceneHandle, list_scenes, load_scene, parse_scene_xml
from bslam.scenes.sun import Sun, sun_ahead, sun_direction, sun_from_direction

__all__ = [
    "SHIPPED_DIR",
    "WORLD_NAMES",
    "SceneHandle",
    "Sun",
    "build_scenes",
    "list_scenes",
    "load_scene",
    "parse_scene_xml",
    "sun_ahead",
    "sun_direction",
    "sun_from_direction",
]
