"""Scenes rendered: a Blender-style (Y-up) XML gives the pose and view our conventions predict; texture coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.render.coverage import albedo_coverage, render_coverage
from bslam.scenes import WORLD_NAMES, load_scene
from bslam.scenes import meshes as M

MARKER = np.array([1.2, 4.0, 1.1])  # our Z-up world [m]


def _euler_xyz_deg(R):
    """Angles (a, b, c) with ``R = Rz(c) Ry(b) Rx(a)`` (Mitsuba applies the listed rotations in order)."""
    b = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    a = math.atan2(R[2, 1], R[2, 2])
    c = math.atan2(R[1, 0], R[0, 0])
    return math.degrees(a), math.degrees(b), math.degrees(c)


def _blender_style_scene(tmp_path, T_world_cam, fov_x_deg, shift=(0.0, 0.0)):
    """An XML as the mitsuba-blender add-on writes it: Y-up vertices baked into PLY, sensor
    ``to_world = A * M_blender * RotY(180)`` as Euler rotations + translate (6 decimals)."""
    import trimesh

    A = geo.T_YUP_FROM_ZUP
    (tmp_path / "meshes").mkdir()
    ground = M.quad((-20, -20, 0), (40, 0, 0), (0, 40, 0))
    ico = trimesh.creation.icosphere(subdivisions=3, radius=0.12)
    marker = M.from_trimesh(trimesh.Trimesh(np.asarray(ico.vertices) + MARKER, ico.faces), 1.0)
    for name, m in (("Plane", ground), ("Marker", marker)):
        yup = M.Mesh(geo.transform_points(A, m.vertices), m.normals @ A[:3, :3].T, m.uv, m.faces)
        (tmp_path / "meshes" / f"{name}.ply").write_bytes(M.ply_bytes(yup))
    M_blender = geo.blender_from_cv(T_world_cam)
    to_world = A @ M_blender @ np.diag([-1.0, 1.0, -1.0, 1.0])
    a, b, c = _euler_xyz_deg(to_world[:3, :3])
    t = to_world[:3, 3]
    xml = f"""<?xml version="1.0" encoding="utf-8"?>
<scene version="3.0.0">
	<default name="spp" value="4096"/>
	<default name="resx" value="1920"/>
	<default name="resy" value="1080"/>
	<integrator type="path" id="elm__0" name="elm__0">
		<integer name="max_depth" value="12"/>
	</integrator>
	<sensor type="perspective" id="elm__2" name="elm__2">
		<string name="fov_axis" value="x"/>
		<float name="fov" value="{fov_x_deg:.6f}"/>
		<float name="principal_point_offset_x" value="{shift[0]:.6f}"/>
		<float name="principal_point_offset_y" value="{shift[1]:.6f}"/>
		<float name="near_clip" value="0.100000"/>
		<float name="far_clip" value="100.000000"/>
		<transform name="to_world">
			<rotate x="1" angle="{a:.6f}"/>
			<rotate y="1" angle="{b:.6f}"/>
			<rotate z="1" angle="{c:.6f}"/>
			<translate value="{t[0]:.6f} {t[1]:.6f} {t[2]:.6f}"/>
		</transform>
		<sampler type="independent" name="sampler">
			<integer name="sample_count" value="$spp"/>
		</sampler>
		<film type="hdrfilm" name="film">
			<integer name="width" value="$resx"/>
			<integer name="height" value="$resy"/>
		</film>
	</sensor>
	<bsdf type="twosided" id="mat-Ground" name="mat-Ground">
		<bsdf type="principled" name="bsdf">
			<rgb value="0.050000 0.050000 0.050000" name="base_color"/>
			<float name="roughness" value="0.500000"/>
		</bsdf>
	</bsdf>
	<emitter type="directional" id="elm__5" name="elm__5">
		<vector name="direction" x="0.300000" y="-0.800000" z="0.200000"/>
		<rgb value="0.010000 0.010000 0.010000" name="irradiance"/>
	</emitter>
	<shape type="ply" id="elm__7" name="elm__7">
		<string name="filename" value="meshes/Plane.ply"/>
		<boolean name="face_normals" value="true"/>
		<ref id="mat-Ground" name="bsdf"/>
	</shape>
	<shape type="ply" id="elm__8" name="elm__8">
		<string name="filename" value="meshes/Marker.ply"/>
		<emitter type="area"><rgb value="20 20 20" name="radiance"/></emitter>
	</shape>
</scene>
"""
    p = tmp_path / "blender_export.xml"
    p.write_text(xml)
    return p


def _centroid(img, frac=0.3):
    lum = img[..., :3].mean(axis=2)
    m = lum > frac * lum.max()
    ys, xs = np.nonzero(m)
    w = lum[m]
    return np.array([(xs * w).sum() / w.sum() + 0.5, (ys * w).sum() / w.sum() + 0.5])


@pytest.mark.parametrize("ppx", [0.0, 0.08])
def test_blender_style_xml_pose_and_view(tmp_path, ppx):
    from bslam.backend import mitsuba

    mi = mitsuba()
    T = geo.look_at_cv([-1.5, -3.0, 1.6], MARKER + np.array([1.0, 0.0, 0.5]))
    xml = _blender_style_scene(tmp_path, T, 50.0, shift=(ppx, 0.0))
    h = load_scene(xml)
    assert h.up_axis == "y"  # inferred from the sensor's upright image-up in a Y-up file
    assert np.allclose(h.T_scene_world, geo.T_YUP_FROM_ZUP)
    assert np.allclose(h.xml_T_world_cam, T, atol=2e-6)
    cam = h.xml_camera
    assert (cam.width, cam.height) == (1920, 1080)
    assert cam.fx == pytest.approx(960.0 / math.tan(math.radians(25.0)), rel=1e-6)
    assert cam.cx == pytest.approx(960.0 - ppx * 1920, abs=1e-3)  # float32 in Mitsuba
    # directional light in the file, expressed in our world: towards the sun = -direction, Y-up -> Z-up
    d = np.array([0.3, -0.8, 0.2]) / np.linalg.norm([0.3, -0.8, 0.2])
    assert np.allclose(h.sun_direction_world, geo.T_YUP_FROM_ZUP[:3, :3].T @ -d)
    # the marker lands where the pinhole projection says, with our sensor built from our pose ...
    small = Camera(192, 108, cam.fx / 10, cam.fy / 10, cam.cx / 10, cam.cy / 10)
    uv = small.project(geo.transform_points(geo.invert(T), MARKER))
    sensor = mi.load_dict({
        "type": "perspective", "to_world": mi.ScalarTransform4f(h.T_scene_world @ geo.mitsuba_from_cv(T)),
        **small.mitsuba_params(), "sampler": {"type": "independent", "sample_count": 16},
        "film": {"type": "hdrfilm", "width": 192, "height": 108, "rfilter": {"type": "box"}}})
    img = np.array(mi.render(h.scene, sensor=sensor, spp=16))
    assert np.linalg.norm(_centroid(img) - uv) < 0.3
    # ... and with the XML's own sensor (parameters passed through)
    h2 = load_scene(xml, params={"resx": 192, "resy": 108, "spp": 16})
    img2 = np.array(mi.render(h2.scene, spp=16))
    assert img2.shape[:2] == (108, 192)
    assert np.linalg.norm(_centroid(img2) - uv) < 0.3
    # the Blender camera export of the same camera gives the same pose in our world
    import importlib.util
    from pathlib import Path

    from bslam.trajectory import read_blender_camera_json

    spec = importlib.util.spec_from_file_location(
        "bec", Path(__file__).resolve().parents[1] / "scripts" / "blender_export_camera.py")
    bec = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bec)
    doc = bec.make_export({"lens_mm": 36.0 / 2 / math.tan(math.radians(25.0)), "sensor_width_mm": 36.0,
                           "sensor_height_mm": 24.0, "sensor_fit": "AUTO", "resolution_x": 1920, "resolution_y": 1080,
                           "shift_x": ppx, "shift_y": 0.0},  # both move the principal point left
                          [(1, geo.blender_from_cv(T).tolist(), 50.0)], fps=25.0, frame_start=1)
    bec.write_json_atomic(str(tmp_path / "cam.json"), doc)
    traj, bcam = read_blender_camera_json(tmp_path / "cam.json")
    assert np.allclose(traj.T_world_cam[0], h.xml_T_world_cam, atol=2e-6)
    assert bcam.fx_px == pytest.approx(cam.fx, rel=1e-6) and bcam.cx_px == pytest.approx(cam.cx, abs=1e-3)
    # a wrong up-axis guess would put the marker elsewhere (the test can fail)
    hz = load_scene(xml, up_axis="z")
    assert not np.allclose(hz.xml_T_world_cam, T, atol=1e-3)


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_texture_coverage_along_default_trajectory(name):
    """Albedo (texture) gradients: every 16x16 block of a 128x96 view has texture; sky is a small part."""
    h = load_scene(name)
    tr = h.default_trajectory()
    for frac in (0.1, 0.45, 0.8):
        c = albedo_coverage(h, tr.T_world_cam[int(frac * (len(tr) - 1))])
        assert c["block_coverage"] >= 0.9, (name, frac, c)
        assert c["pixel_coverage"] >= 0.5, (name, frac, c)
        assert c["sky_fraction"] <= 0.3, (name, frac, c)


@pytest.mark.slow
@pytest.mark.parametrize("name", WORLD_NAMES)
def test_lit_gradient_coverage_slow(name):
    """Lit renders (16 spp, ldsampler): gradients above the noise floor in most blocks."""
    h = load_scene(name)
    tr = h.default_trajectory()
    for frac in np.linspace(0.05, 0.95, 5):
        c = render_coverage(h, tr.T_world_cam[int(frac * (len(tr) - 1))], width=160, height=120, spp=16)
        assert c["block_coverage"] >= 0.6, (name, frac, c)
        assert c["sky_fraction"] <= 0.3, (name, frac, c)


def test_sun_disc_visible_ahead_contre_jour():
    """sun_ahead puts the (very bright) disc in front of the camera, where the pinhole projection says."""
    from bslam.backend import mitsuba
    from bslam.scenes import sun_ahead

    mi = mitsuba()
    base = load_scene("city_straight")
    tr = base.default_trajectory()
    T = tr.T_world_cam[0]
    h = load_scene("city_straight", sun=sun_ahead(tr, 0, elevation_deg=14.0, azimuth_offset_deg=2.0))
    cam = Camera.from_fov(160, 120, 70.0)
    uv = cam.project(geo.transform_points(geo.invert(T), T[:3, 3] + 1e4 * h.sun_direction_world))
    assert 10 < uv[0] < 150 and 10 < uv[1] < 110
    sensor = mi.load_dict({
        "type": "perspective", "to_world": mi.ScalarTransform4f(h.sensor_to_world(T)[0]), **cam.mitsuba_params(),
        "sampler": {"type": "independent", "sample_count": 4},
        "film": {"type": "hdrfilm", "width": 160, "height": 120, "rfilter": {"type": "box"}}})
    from bslam.render.renderer import default_integrator_dict

    integ = mi.load_dict(default_integrator_dict(3))  # bslam_path: the directional sun seen as a 1 deg disc
    img = np.array(mi.render(h.scene, sensor=sensor, integrator=integ, spp=4))
    lum = img.mean(axis=2)
    assert lum.max() > 500.0  # the disc's radiance (~4000) vs a sky of ~0.5
    assert np.linalg.norm(_centroid(img, frac=0.2) - uv) < 0.5
    # with the default sun (behind/side) nothing in view is that bright
    img0 = np.array(mi.render(base.scene, sensor=sensor, integrator=integ, spp=4))
    assert img0.mean(axis=2).max() < 50.0


def test_texture_orientation_on_walls(tmp_path):
    """A wall texture authored top-up (row 0 = top) appears top-up on a wall built by meshes.box."""
    from bslam.backend import mitsuba
    from bslam.scenes.build import texture_png_bytes

    mi = mitsuba()
    img = np.zeros((64, 64, 3))
    img[:32] = 1.0  # authored: upper half white
    (tmp_path / "t.png").write_bytes(texture_png_bytes(img))
    wall = M.box((-2.0, 5.0, 0.0), (2.0, 6.0, 4.0), tile_m=(4.0, 4.0), sides=("y-",))
    (tmp_path / "w.ply").write_bytes(M.ply_bytes(wall))
    xml = tmp_path / "s.xml"
    xml.write_text("""<scene version="3.0.0"><emitter type="constant"/><integrator type="direct"/>
      <shape type="ply"><string name="filename" value="w.ply"/>
      <bsdf type="diffuse"><texture type="bitmap" name="reflectance"><string name="filename" value="t.png"/>
      </texture></bsdf></shape></scene>""")
    h = load_scene(xml)
    cam = Camera.from_fov(32, 32, 30.0)
    T = geo.look_at_cv([0.0, 0.0, 2.0], [0.0, 5.0, 2.0])
    sensor = mi.load_dict({
        "type": "perspective", "to_world": mi.ScalarTransform4f(h.sensor_to_world(T)[0]), **cam.mitsuba_params(),
        "sampler": {"type": "independent", "sample_count": 4},
        "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}}})
    out = np.array(mi.render(h.scene, sensor=sensor, spp=4)).mean(axis=2)
    assert out[:12].mean() > 0.5 and out[-12:].mean() < 0.05
    # and u runs left to right as seen from the front (the wall's outward side)
    img2 = np.zeros((64, 64, 3))
    img2[:, 32:] = 1.0
    (tmp_path / "t.png").write_bytes(texture_png_bytes(img2))
    out2 = np.array(mi.render(load_scene(xml).scene, sensor=sensor, spp=4)).mean(axis=2)
    assert out2[:, -10:].mean() > 0.5 and out2[:, :10].mean() < 0.05


def test_preview_cli_writes_png(tmp_path, capsys):
    import cv2

    from bslam.cli import main

    out = tmp_path / "v.png"
    assert main(["scenes", "preview", "city_loop", "--out", str(out), "--width", "40", "--height", "30",
                 "--spp", "4", "--frame", "100", "--yaw", "30"]) == 0
    img = cv2.imread(str(out))
    assert img.shape == (30, 40, 3) and 40 < img.mean() < 220 and img.std() > 10
    assert main(["scenes", "preview", "city_loop", "--out", str(out), "--frame", "99999"]) == 2
    assert "out of range" in capsys.readouterr().err
