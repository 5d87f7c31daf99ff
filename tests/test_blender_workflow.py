"""The Blender workflow (issue 14): every intrinsic of an add-on XML's sensor honoured, the XML's own camera
rendered without a trajectory, one reader of trajectory files, the Blender sun lamp, spp rounding warnings.

The XML files are written here the way the mitsuba-blender add-on writes them (Y-up geometry baked into PLY,
sensor ``to_world = A * M_blender * RotY(180)`` as Euler rotations, ``$spp``/``$resx``/``$resy`` defaults, no
``rfilter``, a sun lamp as a ``directional`` emitter with a ``to_world`` transform).
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.scenes import meshes as M

A = geo.T_YUP_FROM_ZUP
EYE = np.array([-1.0, -4.0, 1.5])
TARGET = np.array([0.5, 3.0, 0.2])
BOX = np.array([0.4, 2.0, 0.45])  # a box standing on the ground [m], our Z-up world


def _euler_xyz_deg(R):
    """Angles (a, b, c) with ``R = Rz(c) Ry(b) Rx(a)`` (Mitsuba applies the listed rotations in order)."""
    b = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    return math.degrees(math.atan2(R[2, 1], R[2, 2])), math.degrees(b), math.degrees(math.atan2(R[1, 0], R[0, 0]))


def _rotations(R) -> str:
    a, b, c = _euler_xyz_deg(R)
    return f'<rotate x="1" angle="{a:.6f}"/><rotate y="1" angle="{b:.6f}"/><rotate z="1" angle="{c:.6f}"/>'


def blender_xml(folder, T_world_cam, *, fov_deg=50.0, fov_axis="x", shift=(0.0, 0.0), film=(1920, 1080),
                crop=None, near_clip=0.1, sun_travel_world=(0.3, 0.8, -0.5), sun_form="to_world",
                ground_bsdf=None, spp_default=4096, rfilter=None):
    """Write a Blender-add-on-style XML (and its PLY meshes) into ``folder``; returns its path.

    ``crop``: ``(offset_x, offset_y, width, height)`` of the film (a Blender render border); ``sun_form``:
    ``'to_world'`` (as the add-on writes a sun lamp), ``'direction'`` or None (no sun). ``rfilter``: the film's
    reconstruction filter (the add-on writes none: Mitsuba's gaussian).
    """
    import trimesh

    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    ground = M.quad((-30, -30, 0), (60, 0, 0), (0, 60, 0))
    ground = M.Mesh(ground.vertices, ground.normals, ground.uv * 12.0, ground.faces)  # many checker squares
    box = trimesh.creation.box(extents=(0.6, 0.6, 0.9))
    boxm = M.from_trimesh(trimesh.Trimesh(np.asarray(box.vertices) + BOX, box.faces), 1.0)
    for name, m in (("Plane", ground), ("Box", boxm)):
        yup = M.Mesh(geo.transform_points(A, m.vertices), m.normals @ A[:3, :3].T, m.uv, m.faces)
        (folder / "meshes" / f"{name}.ply").write_bytes(M.ply_bytes(yup))
    to_world = A @ geo.blender_from_cv(T_world_cam) @ np.diag([-1.0, 1.0, -1.0, 1.0])
    t = to_world[:3, 3]
    crop_xml = ""
    if crop is not None:
        crop_xml = "".join(f'<integer name="{k}" value="{v}"/>' for k, v in
                           zip(("crop_offset_x", "crop_offset_y", "crop_width", "crop_height"), crop))
    sun_xml = ""
    if sun_form is not None:
        d_scene = A[:3, :3] @ (np.asarray(sun_travel_world, float) / np.linalg.norm(sun_travel_world))
        if sun_form == "direction":
            inner = f'<vector name="direction" x="{d_scene[0]:.6f}" y="{d_scene[1]:.6f}" z="{d_scene[2]:.6f}"/>'
        else:  # a rotation taking the emitter's local +Z to the travel direction, as Euler angles
            z = d_scene
            x = np.cross([0.0, 1.0, 0.0], z)
            x /= np.linalg.norm(x)
            R = np.stack([x, np.cross(z, x), z], axis=1)
            inner = f'<transform name="to_world">{_rotations(R)}</transform>'
        sun_xml = (f'<emitter type="directional" id="elm__5" name="elm__5">{inner}'
                   '<rgb value="3.0 3.0 3.0" name="irradiance"/></emitter>')
    ground_bsdf = ground_bsdf or ('<bsdf type="diffuse" name="bsdf"><texture type="checkerboard" '
                                  'name="reflectance"><rgb name="color0" value="0.1"/><rgb name="color1" '
                                  'value="0.6"/></texture></bsdf>')
    xml = f"""<?xml version="1.0" encoding="utf-8"?>
<scene version="3.0.0">
	<default name="spp" value="{spp_default}"/>
	<default name="resx" value="{film[0]}"/>
	<default name="resy" value="{film[1]}"/>
	<integrator type="path" id="elm__0" name="elm__0"><integer name="max_depth" value="3"/></integrator>
	<sensor type="perspective" id="elm__2" name="elm__2">
		<string name="fov_axis" value="{fov_axis}"/>
		<float name="fov" value="{fov_deg:.6f}"/>
		<float name="principal_point_offset_x" value="{shift[0]:.6f}"/>
		<float name="principal_point_offset_y" value="{shift[1]:.6f}"/>
		<float name="near_clip" value="{near_clip:.6f}"/>
		<float name="far_clip" value="100.000000"/>
		<transform name="to_world">{_rotations(to_world[:3, :3])}<translate value="{t[0]:.6f} {t[1]:.6f} {t[2]:.6f}"/>
		</transform>
		<sampler type="independent" name="sampler"><integer name="sample_count" value="$spp"/></sampler>
		<film type="hdrfilm" name="film">
			<integer name="width" value="$resx"/>
			<integer name="height" value="$resy"/>{crop_xml}{f'<rfilter type="{rfilter}"/>' if rfilter else ""}
		</film>
	</sensor>
	<bsdf type="twosided" id="mat-Ground" name="mat-Ground">{ground_bsdf}</bsdf>
	<bsdf type="twosided" id="mat-Box" name="mat-Box"><bsdf type="diffuse" name="bsdf">
		<rgb value="0.7 0.3 0.2" name="reflectance"/></bsdf></bsdf>
	<emitter type="constant" id="World" name="World"><rgb value="0.3 0.35 0.45" name="radiance"/></emitter>
	{sun_xml}
	<shape type="ply" id="elm__7" name="elm__7">
		<string name="filename" value="meshes/Plane.ply"/><ref id="mat-Ground" name="bsdf"/>
	</shape>
	<shape type="ply" id="elm__8" name="elm__8">
		<string name="filename" value="meshes/Box.ply"/><ref id="mat-Box" name="bsdf"/>
	</shape>
</scene>
"""
    p = folder / "blender_export.xml"
    p.write_text(xml)
    return p


def _lum(img):
    return np.ascontiguousarray(np.asarray(img, dtype=np.float64)[..., :3].mean(axis=2))


def _shift_px(a, b):
    """Sub-pixel translation between two images (OpenCV phase correlation, Hann window)."""
    import cv2

    a, b = (_lum(x) if x.ndim == 3 else np.asarray(x, np.float64) for x in (a, b))
    win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_64F)
    (dx, dy), _ = cv2.phaseCorrelate(a, b, win)
    return float(np.hypot(dx, dy))


@pytest.fixture(scope="module")
def T_cam():
    return geo.look_at_cv(EYE, TARGET)


# ---------------------------------------------------------------------------------------------- item 1
@pytest.mark.parametrize("fov_axis, crop", [("x", None), ("y", (16, 8, 80, 56))])
def test_shifted_cropped_camera_matches_plain_mitsuba(tmp_path, T_cam, fov_axis, crop):
    """bslam renders what Mitsuba renders with the XML's own sensor: lens shift, fov axis, crop, near clip.

    The XML's film gets a box filter, bslam's own: with Mitsuba's default gaussian (what the add-on leaves) the
    images differ by a blur, which biases the phase correlation by ~0.1 px although the geometry is the same.
    """
    from bslam.backend import mitsuba
    from bslam.render import Renderer, camera_for_scene
    from bslam.render.camera import clip_for_scene
    from bslam.scenes import load_scene

    mi = mitsuba()
    # near_clip 5 m hides the near part of the ground (the sky shows there): a renderer ignoring it differs
    xml = blender_xml(tmp_path, T_cam, fov_deg=40.0, fov_axis=fov_axis, shift=(0.1, -0.05), film=(112, 72),
                      crop=crop, near_clip=5.0, rfilter="box")
    h = load_scene(xml, params={"spp": 256})  # (at 64 spp noise alone biases the phase correlation by ~0.1 px)
    cam = camera_for_scene(h)
    W, H = (crop[2], crop[3]) if crop else (112, 72)
    assert (cam.width, cam.height) == (W, H)
    assert clip_for_scene(h)[0] == pytest.approx(5.0)
    ref = np.array(mi.render(h.scene, spp=256, seed=1))  # plain Mitsuba, the XML's own sensor and integrator
    assert ref.shape[:2] == (H, W)
    near, far = clip_for_scene(h)
    r = Renderer(h, cam, spp=256, sampler="independent", near_clip=near, far_clip=far,
                 integrator={"type": "path", "max_depth": 3})
    ours = r.render(h.xml_T_world_cam, seed=2)
    assert _shift_px(ours, ref) < 0.1
    # same pixels up to noise
    assert abs(ours.mean() - ref.mean()) < 0.02 * ref.mean()
    assert np.abs(_lum(ours) - _lum(ref)).mean() < 0.08 * _lum(ref).mean()
    # the measurement sees a dropped lens shift (the test can fail): ~0.1 W px away
    centred = Renderer(h, type(cam)(W, H, cam.fx, cam.fy, W / 2.0, H / 2.0), spp=64, sampler="independent",
                       near_clip=near, far_clip=far, integrator={"type": "path", "max_depth": 3})
    assert _shift_px(centred.render(h.xml_T_world_cam, seed=2), ref) > 5.0
    # and a dropped near clip shows the ground close to the camera
    unclipped = Renderer(h, cam, spp=64, sampler="independent", integrator={"type": "path", "max_depth": 3})
    rows = np.abs(_lum(unclipped.render(h.xml_T_world_cam, seed=2)) - _lum(ref)).mean(axis=1)
    assert rows[-3:].min() > 0.3 * _lum(ref).mean() and np.abs(_lum(ours) - _lum(ref)).mean(axis=1).max() < 0.1


def test_camera_for_scene_scales_keep_fov_axis_and_principal_point(tmp_path, T_cam):
    from bslam.render import camera_for_scene
    from bslam.scenes import load_scene

    h = load_scene(blender_xml(tmp_path, T_cam, fov_deg=30.0, fov_axis="y", shift=(0.1, -0.05), film=(160, 90),
                               sun_form=None))
    xc = h.xml_camera
    assert xc.fov_y_deg == pytest.approx(30.0, abs=1e-4)
    assert (xc.cx, xc.cy) == (pytest.approx(80 - 16.0, abs=1e-4), pytest.approx(45 + 4.5, abs=1e-4))
    half = camera_for_scene(h, width=80)
    assert (half.width, half.height) == (80, 45) and half.fov_y_deg == pytest.approx(30.0, abs=1e-3)
    assert half.cx == pytest.approx(xc.cx / 2) and half.cy == pytest.approx(xc.cy / 2)
    square = camera_for_scene(h, 64, 64)  # another aspect: the vertical field of view is kept (fov_axis y)
    assert square.fov_y_deg == pytest.approx(30.0, abs=1e-3)
    assert camera_for_scene(h, 64, 64, fov_x_deg=60.0).fov_x_deg == pytest.approx(60.0)


# ---------------------------------------------------------------------------------------------- item 2
def test_render_cli_without_trajectory_renders_the_xml_camera(tmp_path, T_cam, capsys):
    from bslam.camera import Camera
    from bslam.cli import main
    from bslam.scenes import load_scene
    from bslam.sequence import Sequence

    xml = blender_xml(tmp_path, T_cam, shift=(0.1, -0.05), film=(48, 32), near_clip=0.5)
    out = tmp_path / "seq"
    assert main(["render", str(xml), "--out", str(out), "--frames", "2", "--spp", "4", "--no-progress"]) == 0
    seq = Sequence.open(out)
    h = load_scene(xml)
    assert len(seq) == 2 and seq.camera == h.xml_camera
    assert isinstance(seq.camera, Camera) and seq.camera.cx == pytest.approx(24 - 4.8, abs=1e-4)
    np.testing.assert_allclose(seq.ground_truth.T_world_cam, np.broadcast_to(h.xml_T_world_cam, (2, 4, 4)),
                               atol=1e-7)
    np.testing.assert_allclose(seq.ground_truth.t_s, [0.0, 0.04])
    meta = json.loads((out / "meta.json").read_text())
    assert meta["settings"]["renderer"]["near_clip"] == pytest.approx(0.5)
    # no sensor, no default trajectory: a clear error naming the file
    bare = tmp_path / "bare.xml"
    bare.write_text('<scene version="3.0.0"><emitter type="constant"/></scene>')
    capsys.readouterr()
    assert main(["render", str(bare), "--out", str(tmp_path / "b"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(bare) in err and "--trajectory" in err


# ---------------------------------------------------------------------------------------------- item 3
def _blender_json(path, T_world_cam_list, fps=25.0):
    doc = {"format": "bslam-blender-camera", "version": 1, "fps": fps, "frame_start": 1, "lens_mm": 35.0,
           "sensor_width_mm": 36.0, "sensor_height_mm": 24.0, "sensor_fit": "AUTO", "resolution_x": 64,
           "resolution_y": 48, "shift_x": 0.1, "shift_y": 0.0,
           "frames": [{"frame": i + 1, "matrix_world": geo.blender_from_cv(T).tolist(), "lens_mm": 35.0}
                      for i, T in enumerate(T_world_cam_list)]}
    path.write_text(json.dumps(doc))
    return path


def test_one_reader_for_tum_and_blender_json(tmp_path, capsys):
    from bslam.cli import main
    from bslam.trajectory import read_trajectory, straight, trajectory_format, write_tum

    tr = straight(n_frames=30, fps=25.0, speed_mps=3.0)
    js = _blender_json(tmp_path / "camera.txt", tr.T_world_cam)  # told apart by content, not by name
    tum = write_tum(tmp_path / "gt.json", tr)
    assert trajectory_format(js) == "blender" and trajectory_format(tum) == "tum"
    a, b = read_trajectory(js), read_trajectory(tum)
    np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-9)
    np.testing.assert_allclose(a.t_s, b.t_s, atol=1e-9)
    cam = a.meta["camera"]
    assert cam.width == 64 and cam.fx == pytest.approx(35.0 / 36.0 * 64) and cam.cx == pytest.approx(32 - 6.4)
    # gnss and fuse take the Blender export as ground truth
    js2 = _blender_json(tmp_path / "cam.json", tr.T_world_cam)
    assert main(["gnss", str(js2), "--out", str(tmp_path / "fixes.csv"), "--period-frames", "5"]) == 0
    assert "6 fixes" in capsys.readouterr().out
    assert main(["fuse", "--gt", str(js2), "--gnss", str(tmp_path / "fixes.csv"), "--case", "gps",
                 "--out", str(tmp_path / "fuse")]) == 0
    assert "over 30 frames" in capsys.readouterr().out


def test_experiment_trajectory_file_takes_blender_json(tmp_path):
    from bslam.experiment import experiment_from_dict, run
    from bslam.trajectory import read_tum, straight

    tr = straight(n_frames=40, fps=25.0, speed_mps=2.0)
    js = _blender_json(tmp_path / "cam.export", tr.T_world_cam)
    cfg = experiment_from_dict({
        "name": "blender_json", "seed": 1,
        "trajectory": {"source": "file", "file": str(js), "frames": 0},
        "vo": {"backend": "synthetic"}, "fusion": {"cases": ["gps"], "sweep_case": "gps", "sweep_periods": [1], "monte_carlo_runs": 0},
        "logging": {"plots": False, "rerun": False}, "output": str(tmp_path / "run")})
    r = run(cfg, verbose=False, progress=False)
    gt = read_tum(r.run_dir / "ground_truth.tum")
    np.testing.assert_allclose(gt.T_world_cam, tr.T_world_cam, atol=1e-8)


def test_preview_takes_blender_json(tmp_path, T_cam, capsys):
    import cv2

    from bslam.cli import main

    xml = blender_xml(tmp_path, T_cam, film=(64, 40), sun_form=None)
    js = _blender_json(tmp_path / "cam.json", [T_cam, T_cam])
    out = tmp_path / "p.png"
    assert main(["scenes", "preview", str(xml), "--trajectory", str(js), "--frame", "1", "--out", str(out),
                 "--width", "32", "--spp", "4"]) == 0
    assert cv2.imread(str(out)).shape == (20, 32, 3)  # the XML camera's aspect


# ---------------------------------------------------------------------------------------------- item 4
@pytest.mark.parametrize("form", ["to_world", "direction"])
def test_blender_sun_lamp_is_the_sun(tmp_path, T_cam, form):
    from bslam.scenes import load_scene

    travel = np.array([0.3, 0.8, -0.5])
    h = load_scene(blender_xml(tmp_path, T_cam, sun_travel_world=travel, sun_form=form))
    np.testing.assert_allclose(h.sun_direction_world, -travel / np.linalg.norm(travel), atol=1e-5)


def test_sun_flags_on_a_blender_xml(tmp_path, T_cam, capsys):
    from bslam.cli import main
    from bslam.render import sun_pixel
    from bslam.scenes import load_scene
    from bslam.scenes.sun import Sun, sun_ahead

    xml = blender_xml(tmp_path, T_cam, film=(48, 32))
    h = load_scene(xml)
    still = h.still_trajectory(1)
    sun = sun_ahead(still, 0, elevation_deg=5.0)
    h2 = load_scene(xml, sun=sun)  # turns the lamp: the light now comes from ahead of the camera
    np.testing.assert_allclose(h2.sun_direction_world, sun.direction_world, atol=1e-5)
    uv = sun_pixel(h2.xml_camera, h2.xml_T_world_cam, h2.sun_direction_world)
    assert uv is not None and 0 < uv[0] < h2.xml_camera.width  # glare now knows where the sun is
    h3 = load_scene(xml, sun=Sun(90.0, 30.0))
    np.testing.assert_allclose(h3.sun_direction_world, Sun(90.0, 30.0).direction_world, atol=1e-5)
    out = tmp_path / "s"
    assert main(["render", str(xml), "--out", str(out), "--sun-ahead", "5", "--spp", "4", "--no-progress",
                 "--glare"]) == 0
    # errors name the command-line flag
    nosun = blender_xml(tmp_path / "n", T_cam, film=(48, 32), sun_form=None)
    capsys.readouterr()
    assert main(["render", str(nosun), "--out", str(tmp_path / "x"), "--sun-ahead", "5", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--sun-ahead" in err and "sun_ahead_elevation_deg" not in err and "sun=" not in err
    assert main(["render", str(nosun), "--out", str(tmp_path / "x"), "--sun", "10", "20", "--no-progress"]) == 2
    assert "--sun:" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["render", str(xml), "--sun", "10", "20", "--sun-ahead", "5"])
    assert "--sun-ahead: not allowed with argument --sun" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- item 6
def test_spp_rounding_warns_once_per_run_and_preview_default_is_not_rounded(tmp_path, T_cam, monkeypatch,
                                                                            capfd):
    import bslam.render.camera as rc
    from bslam.render import Renderer, camera_for_scene
    from bslam.render.camera import sampler_spp
    from bslam.render.preview import PREVIEW_SPP, preview
    from bslam.scenes import load_scene

    monkeypatch.setattr(rc, "_SPP_CACHE", {})
    assert sampler_spp("ldsampler", PREVIEW_SPP, warn=False) == PREVIEW_SPP
    h = load_scene(blender_xml(tmp_path, T_cam, film=(24, 16), sun_form=None))
    capfd.readouterr()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        preview(h.xml_path, tmp_path / "p.png", width=24)  # the default spp
        assert not [x for x in w if "samples per pixel" in str(x.message)]
        r = Renderer(h, camera_for_scene(h), spp=8)  # ldsampler takes 16
        for k in range(3):
            r.render(h.xml_T_world_cam, seed=k)
        r.render(h.xml_T_world_cam, seed=9, spp=8)
    msgs = [str(x.message) for x in w if "samples per pixel" in str(x.message)]
    assert msgs == ["ldsampler takes 16 samples per pixel, not 8 (it rounds the count); pass spp=16 to render "
                    "exactly what is asked"]
    assert r.settings()["spp_effective"] == 16
    assert "rounding" not in capfd.readouterr().err  # Mitsuba's own per-frame warning never fires


@pytest.mark.slow  # a whole experiment with a render stage (~5-10 s)
def test_experiment_camera_from_scene_renders_the_xml_intrinsics(tmp_path, T_cam):
    from bslam.experiment import experiment_from_dict, run
    from bslam.scenes import load_scene
    from bslam.sequence import Sequence

    xml = blender_xml(tmp_path, T_cam, fov_axis="y", shift=(0.1, -0.05), film=(40, 30), near_clip=0.4,
                      sun_form=None)
    moving = [geo.look_at_cv(EYE + np.array([0.1 * k, 0.0, 0.0]), TARGET) for k in range(12)]
    js = _blender_json(tmp_path / "cam.json", moving)
    cfg = experiment_from_dict({
        "name": "from_scene", "seed": 2, "scene": {"name": str(xml)},
        "trajectory": {"source": "file", "file": str(js), "frames": 0},
        "camera": {"from_scene": True}, "render": {"spp": 4, "options": {"force": True}},
        "vo": {"backend": "synthetic"}, "fusion": {"cases": ["gps"], "sweep_case": "gps", "sweep_periods": [1],
                                                   "monte_carlo_runs": 0},
        "logging": {"plots": False, "rerun": False}, "output": str(tmp_path / "run")})
    r = run(cfg, verbose=False, progress=False)
    seq = Sequence.open(r.run_dir / "sequence")
    h = load_scene(xml)
    assert seq.camera == h.xml_camera and len(seq) == 12  # not [camera]'s 424x320 defaults
    assert seq.meta["settings"]["renderer"]["near_clip"] == pytest.approx(0.4)
