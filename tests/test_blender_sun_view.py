"""The Blender camera export's sun lamp and colour management (issue 31 items 4 and 6): exported by the script,
read back, the sun's Angle used for its disc, a view transform bslam does not reproduce named; the file is written
with the user's umask."""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import os
from pathlib import Path

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.errors import FileFormatError

REPO = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("blender_export_camera", REPO / "scripts" / "blender_export_camera.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _doc(mod, T_world_cam, sun_towards=(0.3, 0.8, 0.5), angle_deg=4.0, view="AgX", size=(48, 32), lens=50.0):
    frames = [(1, geo.blender_from_cv(T_world_cam).tolist(), lens)]
    cam = {"lens_mm": lens, "sensor_width_mm": 36.0, "sensor_height_mm": 24.0, "sensor_fit": "AUTO",
           "resolution_x": size[0], "resolution_y": size[1], "shift_x": 0.0, "shift_y": 0.0}
    z = np.asarray(sun_towards, float) / np.linalg.norm(sun_towards)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    M = np.eye(4)
    M[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)  # a lamp whose local +Z points towards the sun
    M[:3, 3] = [1.0, 2.0, 5.0]
    sun = mod.sun_description("Sun", M.tolist(), 3.0, (1.0, 0.9, 0.8), math.radians(angle_deg))
    v = mod.view_description(view, "None", 0.0, 1.0, "sRGB")
    return mod.make_export(cam, frames, fps=25.0, frame_start=1, suns=[sun], view=v)


def test_script_exports_sun_and_view_and_reader_keeps_them(tmp_path):
    from bslam.trajectory import read_trajectory

    mod = _script()
    doc = _doc(mod, geo.look_at_cv(np.array([0.0, -5.0, 1.5]), np.zeros(3)))
    assert doc["version"] == 2 and doc["sun"] is doc["suns"][0]
    assert np.allclose(doc["sun"]["towards_world"], np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5]))
    assert doc["sun"]["angle_deg"] == pytest.approx(4.0)
    p = tmp_path / "camera.json"
    mod.write_json_atomic(str(p), doc)
    tr = read_trajectory(p)
    assert tr.meta["blender_sun"]["angle_deg"] == pytest.approx(4.0)
    assert tr.meta["blender_sun"]["strength"] == 3.0
    assert tr.meta["blender_view"]["view_transform"] == "AgX"
    # a version 1 export (no sun, no view) still reads
    d1 = dict(doc, version=1)
    del d1["sun"], d1["suns"], d1["view"]
    p.write_text(json.dumps(d1))
    assert "blender_sun" not in read_trajectory(p).meta
    bad = dict(doc, sun=dict(doc["sun"], angle_deg=-1.0))
    p.write_text(json.dumps(bad))
    with pytest.raises(FileFormatError, match="angle_deg"):
        read_trajectory(p)
    with pytest.raises(ValueError, match="angle"):
        mod.sun_description("S", np.eye(4).tolist(), 1.0, (1, 1, 1), -0.1)


def test_camera_json_gets_the_users_umask(tmp_path):
    """mkstemp alone writes 0600: a file the user's other tools (a web server, a colleague) cannot read."""
    mod = _script()
    old = os.umask(0o022)
    try:
        mod.write_json_atomic(str(tmp_path / "a.json"), {"x": 1})
        os.umask(0o077)
        mod.write_json_atomic(str(tmp_path / "b.json"), {"x": 1})
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "b.json").stat().st_mode & 0o777 == 0o600


def test_view_notes_and_sun_radius():
    from bslam.render.sequence import sun_radius_for_angle, view_notes

    assert view_notes({"view_transform": "Standard", "look": "None", "exposure": 0.0, "gamma": 1.0}) == []
    notes = view_notes({"view_transform": "AgX", "look": "None", "exposure": 1.0, "gamma": 1.0})
    assert len(notes) == 2 and "'AgX'" in notes[0] and "+1 EV" in notes[1]
    assert sun_radius_for_angle(0.526) == pytest.approx(0.263)
    assert sun_radius_for_angle(0.0) == pytest.approx(0.005)  # a point sun: the smallest disc


def test_render_scene_uses_the_exported_sun_angle_and_names_the_view(tmp_path, mi, caplog):
    """The sun seen by the camera is a disc of the lamp's Angle: its area scales with the angle squared."""
    from bslam.render import render_scene
    from tests.test_scenes_addon import addon_xml

    xml = addon_xml(tmp_path / "scene")  # its directional sun comes from (0, 0.5, -1) in the Y-up file
    towards_world = np.array([0.0, 1.0, 0.5]) / np.linalg.norm([0.0, 1.0, 0.5])  # the same sun, our Z-up world
    eye = np.array([0.0, 0.0, 1.0])
    T = geo.look_at_cv(eye, eye + towards_world)
    mod = _script()
    areas = {}
    for angle in (3.0, 6.0):
        cj = tmp_path / f"camera_{angle}.json"
        mod.write_json_atomic(str(cj), _doc(mod, T, sun_towards=towards_world, angle_deg=angle, size=(64, 64),
                                                lens=100.0))
        with caplog.at_level(logging.WARNING, logger="bslam.render"):
            seq = render_scene(xml, tmp_path / f"seq_{angle}", trajectory=str(cj), spp=4, max_depth=2, width=64,
                               height=64, fov_x_deg=20.0,
                               progress=False, gray=True, photometric={"sensitivity_per_ms": 0.001})
        meta = json.loads((Path(seq.root) / "meta.json").read_text())
        assert meta["settings"]["renderer"]["integrator"]["sun_radius_deg"] == pytest.approx(angle / 2)
        img = seq.load_frame(0)
        areas[angle] = int((np.asarray(img) >= 250).sum())
    assert any("'AgX'" in r.getMessage() for r in caplog.records)
    print("sun disc areas", areas)
    assert 3.0 < areas[6.0] / max(areas[3.0], 1) < 5.0, areas  # (6 / 3)^2 = 4


def test_a_disc_sun_blurs_its_highlight_and_keeps_its_energy(tmp_path, mi):
    """With a sun angle (``sun_radius_deg``) the shadow rays sample the sun's disc: the principled plane's sun
    highlight spreads (lower peak, larger half-max area), the image's mean stays (the same irradiance)."""
    from bslam.render import Renderer, camera_for_scene
    from bslam.scenes import load_scene
    from tests.test_scenes_addon import addon_xml

    h = load_scene(addon_xml(tmp_path))
    out = {}
    for r in (None, 4.0):
        ren = Renderer(h, camera_for_scene(h), spp=64, max_depth=2, sun_radius_deg=r)
        assert ren.integrator_desc.get("sun_disc", False) == (r is not None)
        y = np.asarray(ren.render(h.xml_T_world_cam, seed=1), dtype=np.float64).mean(axis=2)
        out[r] = (y.max(), int((y > 0.5 * y.max()).sum()), y.mean())
    (p0, a0, m0), (p1, a1, m1) = out[None], out[4.0]
    print("peak, half-max area, mean: delta sun", out[None], "4 deg disc", out[4.0])
    assert p1 < 0.7 * p0 and a1 > 1.5 * a0, out
    assert abs(m1 - m0) < 0.03 * m0, out
