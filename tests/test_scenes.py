"""Scenes layer: generator determinism, shipped worlds load, bad inputs, sun placement, Blender export helpers."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.errors import SceneError
from bslam.scenes import SHIPPED_DIR, WORLD_NAMES, Sun, build_scenes, list_scenes, load_scene, sun_ahead
from bslam.scenes import meshes as M
from bslam.scenes.build import texture_image

REPO = Path(__file__).resolve().parents[1]


def _files(root: Path, name: str) -> dict:
    out = {p.relative_to(root).as_posix(): p.read_bytes() for p in (root / name).rglob("*") if p.is_file()}
    return out


def test_generator_is_deterministic_and_matches_shipped(tmp_path):
    from bslam.scenes.build import _rng
    from bslam.scenes.build import texture_png_bytes as png_bytes
    from bslam.scenes.worlds import build_world

    a = build_scenes(tmp_path / "a", names=["city_straight"], seed=0)
    fa = _files(tmp_path / "a", "city_straight")
    assert len(fa) >= 6 and a["city_straight"].is_file()
    # the repository's shipped files (built earlier, in another process) are byte-identical
    assert _files(SHIPPED_DIR, "city_straight") == fa
    for tex in (tmp_path / "a" / "_textures").iterdir():
        assert (SHIPPED_DIR / "_textures" / tex.name).read_bytes() == tex.read_bytes(), tex.name
    # again in this process: same bytes; another seed: different layout and textures
    w0 = build_world("city_straight", _rng(0, "world:city_straight")).meshes()["facade_city"]
    assert M.ply_bytes(w0, comment="bslam city_straight facade_city") == fa["city_straight/meshes/facade_city.ply"]
    w1 = build_world("city_straight", _rng(1, "world:city_straight")).meshes()["facade_city"]
    assert M.ply_bytes(w1) != M.ply_bytes(w0)
    assert png_bytes(texture_image("paint", 0)) == (tmp_path / "a" / "_textures" / "paint.png").read_bytes()
    assert png_bytes(texture_image("paint", 1)) != png_bytes(texture_image("paint", 0))


def test_textures_are_periodic_and_multiscale():
    img = texture_image("asphalt")
    g = img.mean(axis=2)
    # periodic: the wrap-around step is like an interior step (no seam)
    seam = np.abs(g[:, 0] - g[:, -1]).mean()
    inner = np.abs(np.diff(g, axis=1)).mean()
    assert seam < 2.0 * inner
    # contrast at several scales: std of block means at 4, 16 and 64 texels (6 cm .. 1 m)
    for b in (4, 16, 64):
        h = g.shape[0] // b * b
        blocks = g[:h, :h].reshape(h // b, b, h // b, b).mean(axis=(1, 3))
        assert blocks.std() > 0.01, b


def test_ply_round_trip_with_trimesh(tmp_path):
    import trimesh

    m = M.box((0, 0, 0), (2, 3, 4), tile_m=(1.0, 1.0))
    p = tmp_path / "b.ply"
    p.write_bytes(M.ply_bytes(m))
    t = trimesh.load(p, process=False)
    assert np.allclose(np.asarray(t.vertices), m.vertices, atol=1e-6)
    assert np.array_equal(np.asarray(t.faces), m.faces)
    # outward normals: face normal dotted with (face centre - box centre) > 0
    c = m.vertices[m.faces].mean(axis=1) - np.array([1.0, 1.5, 2.0])
    n = np.cross(m.vertices[m.faces[:, 1]] - m.vertices[m.faces[:, 0]], m.vertices[m.faces[:, 2]] - m.vertices[m.faces[:, 0]])
    assert np.all(np.sum(n * c, axis=1) > 0)


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_shipped_world_loads_plain_and_via_load_scene(name):
    from bslam.backend import mitsuba

    mi = mitsuba()
    xml = SHIPPED_DIR / name / f"{name}.xml"
    sc = mi.load_file(str(xml))  # plain Mitsuba, defaults only
    assert len(sc.shapes()) >= 5 and len(sc.emitters()) == 2  # sky envmap + directional sun
    h = load_scene(name, params={"spp": 4})
    assert h.up_axis == "z" and np.array_equal(h.T_scene_world, np.eye(4))
    assert h.name == name and h.xml_path == xml
    tr = h.default_trajectory()
    assert len(tr) >= 300
    assert np.allclose(tr.positions[:, 2], 1.5)
    step = np.linalg.norm(np.diff(tr.positions, axis=0), axis=1)
    assert np.allclose(step, 1.6667 / 25.0, rtol=1e-3)
    # the XML's sensor is the trajectory's first pose
    assert np.allclose(h.xml_T_world_cam, tr.T_world_cam[0], atol=1e-6)
    assert h.xml_camera.width == 640 and h.xml_camera.height == 480
    bb = h.bounds_world()
    assert np.all(tr.positions[:, :2] > bb[0, :2]) and np.all(tr.positions[:, :2] < bb[1, :2])
    assert np.allclose(np.linalg.norm(h.sun_direction_world), 1.0) and h.sun_direction_world[2] > 0
    info = h.info()
    assert info["n_shapes"] == len(h.scene.shapes()) and info["trajectory"]["frames_25fps"] == len(tr)


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_default_trajectory_stays_in_the_street(name):
    """Rays from every 10th pose: ground 1.5 m below, >= 0.8 m free space around, open sky or roofs above."""
    from bslam.backend import mitsuba

    mi = mitsuba()
    h = load_scene(name)
    tr = h.default_trajectory()
    P = tr.positions[::10]
    dirs = [(math.cos(a), math.sin(a), 0.0) for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)]
    dirs.append((0.0, 0.0, -1.0))
    o = np.repeat(P, len(dirs), axis=0)
    d = np.tile(np.array(dirs), (len(P), 1))
    rays = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    si = h.scene.ray_intersect(rays)
    t = np.where(np.array(si.is_valid()), np.array(si.t), np.inf).reshape(len(P), len(dirs))
    assert np.all(t[:, :-1] > 0.8), f"{name}: camera within {t[:, :-1].min():.2f} m of geometry"
    assert np.allclose(t[:, -1], 1.5, atol=0.01), f"{name}: ground not 1.5 m below the camera"


def test_sun_parameters_and_contre_jour():
    h = load_scene("city_straight", sun=(30.0, 20.0))
    assert h.params["sun_azimuth"] == "30" and h.sun == Sun(30.0, 20.0)
    e = math.radians(20)
    assert np.allclose(h.sun_direction_world, [math.cos(e) * math.cos(math.radians(30)),
                                               math.cos(e) * math.sin(math.radians(30)), math.sin(e)])
    tr = h.default_trajectory()
    s = sun_ahead(tr, 0, elevation_deg=8.0)
    assert s.elevation_deg == 8.0
    assert abs(((s.azimuth_deg - 0.0) + 180) % 360 - 180) < 1e-9  # city_straight drives along +X
    h2 = load_scene("city_straight", sun=s)
    fwd = tr.T_world_cam[0, :3, 2]
    assert math.degrees(math.acos(np.dot(h2.sun_direction_world, fwd))) == pytest.approx(8.0, abs=1e-6)
    with pytest.raises(Exception, match="elevation"):
        Sun(0.0, 95.0)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


_GOOD = """<scene version="3.0.0">
  <default name="spp" value="4"/>
  <default name="depth" value="3"/>
  <integrator type="path"><integer name="max_depth" value="$depth"/></integrator>
  <bsdf type="diffuse" id="m"><texture type="bitmap" name="reflectance"><string name="filename" value="{tex}"/></texture></bsdf>
  <shape type="ply"><string name="filename" value="{ply}"/><ref id="m"/></shape>
  <emitter type="constant"/>
</scene>
"""


@pytest.fixture()
def assets(tmp_path):
    from bslam.scenes.textures import png_bytes

    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "q.ply").write_bytes(M.ply_bytes(M.quad((0, 0, 0), (1, 0, 0), (0, 1, 0))))
    (tmp_path / "t.png").write_bytes(png_bytes(np.full((4, 4, 3), 0.5)))
    return tmp_path


def test_bad_inputs_raise_scene_error_naming_file_and_path(assets):
    ok = _write(assets / "ok.xml", _GOOD.format(tex="t.png", ply="meshes/q.ply"))
    h = load_scene(ok, params={"depth": 2})
    assert h.up_axis == "z" and h.xml_camera is None and h.xml_T_world_cam is None
    with pytest.raises(SceneError, match="no default trajectory"):
        h.default_trajectory()
    # undeclared parameter
    with pytest.raises(SceneError, match=r"\['resx', 'spp'\] are not used"):
        load_scene(ok, params={"resx": 64, "spp": 2})  # spp is declared but never used: Mitsuba rejects it
    assert load_scene(ok, params={"resx": 64}, ignore_unknown_params=True).params == {}
    # missing texture / mesh: message names the XML and the missing path
    bad = _write(assets / "notex.xml", _GOOD.format(tex="textures/nope.png", ply="meshes/q.ply"))
    with pytest.raises(SceneError) as e:
        load_scene(bad)
    assert str(bad) in str(e.value) and "textures/nope.png" in str(e.value) and "bitmap" in str(e.value)
    bad = _write(assets / "noply.xml", _GOOD.format(tex="t.png", ply="meshes/missing.ply"))
    with pytest.raises(SceneError) as e:
        load_scene(bad)
    assert str(bad) in str(e.value) and "meshes/missing.ply" in str(e.value) and ":6:" in str(e.value)
    # malformed XML: file and line
    bad = _write(assets / "broken.xml", "<scene version='3.0.0'>\n  <shape type='ply'>\n</scene>\n")
    with pytest.raises(SceneError, match=r"broken\.xml:3: malformed XML"):
        load_scene(bad)
    # unknown plugin: Mitsuba's error re-raised with the file
    bad = _write(assets / "plugin.xml", _GOOD.format(tex="t.png", ply="meshes/q.ply").replace(
        'type="constant"', 'type="no_such_emitter_plugin"'))
    with pytest.raises(SceneError) as e:
        load_scene(bad)
    assert str(bad) in str(e.value) and "no_such_emitter_plugin" in str(e.value)
    # not a scene / unknown world / wrong root
    with pytest.raises(SceneError, match="unknown scene"):
        load_scene("no_such_world")
    with pytest.raises(SceneError, match="not found"):
        load_scene(assets / "absent.xml")
    bad = _write(assets / "root.xml", "<bsdf type='diffuse'/>")
    with pytest.raises(SceneError, match="expected <scene>"):
        load_scene(bad)
    with pytest.raises(SceneError, match="sun_azimuth"):
        load_scene(ok, sun=(0.0, 10.0))


def test_list_scenes_and_cli(capsys):
    rows = list_scenes()
    assert [r["name"] for r in rows] == list(WORLD_NAMES)
    for r in rows:
        assert r["built"] and r["trajectory"]["frames_25fps"] >= 300 and 0 < r["size_bytes"] < 6e6
    total = sum(f.stat().st_size for f in SHIPPED_DIR.rglob("*") if f.is_file())
    assert total < 8e6, f"shipped worlds take {total / 1e6:.1f} MB"
    from bslam.cli import main

    assert main(["scenes", "list"]) == 0
    out = capsys.readouterr().out
    assert "venice_loop" in out and "frames@25" in out
    assert main(["scenes", "info", "venice_loop"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["up_axis"] == "z" and info["trajectory"]["frames_25fps"] >= 300
    assert len(info["xml_T_world_cam"]) == 4 and info["sun_direction_world"][2] > 0


def _load_script():
    spec = importlib.util.spec_from_file_location("blender_export_camera", REPO / "scripts" / "blender_export_camera.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_blender_export_script_round_trips_through_the_reader(tmp_path):
    from bslam.trajectory import read_blender_camera_json, straight

    mod = _load_script()
    assert mod.effective_fps(30000, 1001) == pytest.approx(29.97002997)
    assert mod.effective_resolution(1920, 1080, 50) == (960, 540)
    assert mod.frame_list(1, 9, 4) == [1, 5, 9]
    args = mod.parse_args(["blender", "-b", "--python", "x.py", "--", "--out", "c.json", "--step", "2"])
    assert args.out == "c.json" and args.step == 2
    tr = straight(n_frames=5, heading_deg=30.0, pitch_deg=5.0, start_xy=(1.0, 2.0))
    frames = [(10 + 2 * i, geo.blender_from_cv(T).tolist(), 35.0) for i, T in enumerate(tr.T_world_cam)]
    cam = {"lens_mm": 35.0, "sensor_width_mm": 36.0, "sensor_height_mm": 24.0, "sensor_fit": "AUTO",
           "resolution_x": 640, "resolution_y": 480, "shift_x": 0.0, "shift_y": 0.0}
    doc = mod.make_export(cam, frames, fps=mod.effective_fps(50, 1), frame_start=10)
    out = tmp_path / "cam.json"
    mod.write_json_atomic(str(out), doc)
    assert json.loads(out.read_text())["frames"][1]["frame"] == 12
    got, bc = read_blender_camera_json(out)
    assert np.allclose(got.T_world_cam, tr.T_world_cam, atol=1e-9)
    assert np.allclose(got.t_s, [0.0, 0.04, 0.08, 0.12, 0.16])
    assert bc.fx_px == pytest.approx(35.0 / 36.0 * 640)
    with pytest.raises(ValueError, match="non-finite"):
        mod.matrix_rows([[float("nan")] * 4] * 4)


@pytest.mark.parametrize("origin, up, target, tag, expect", [
    ("0,0,1.5", "0,0,1", "0,10,1.5", "", "z"),      # Z-up file, upright camera
    ("0,1.5,0", "0,1,0", "0,1.5,-10", "", "y"),     # Y-up file (add-on style), upright camera
    ("0,1.5,0", "0,1,0", "0,1.5,-10", "<!-- bslam:up_axis=z -->", "z"),  # an explicit tag wins over the sensor
])
def test_up_axis_rule(tmp_path, origin, up, target, tag, expect):
    xml = tmp_path / "s.xml"
    xml.write_text(f"""<scene version="3.0.0">{tag}
      <sensor type="perspective"><float name="fov" value="60"/>
        <transform name="to_world"><lookat origin="{origin}" target="{target}" up="{up}"/></transform>
        <film type="hdrfilm"><integer name="width" value="64"/><integer name="height" value="48"/></film>
      </sensor></scene>""")
    h = load_scene(xml)
    assert h.up_axis == expect
    assert load_scene(xml, up_axis="y" if expect == "z" else "z").up_axis != expect  # explicit argument wins
    if not tag:  # with the right up-axis the level camera is level and 1.5 m high in our world
        assert abs(h.xml_T_world_cam[2, 2]) < 1e-6 and h.xml_T_world_cam[2, 3] == pytest.approx(1.5)


def test_params_pass_through_to_the_xml_sensor():
    h = load_scene("city_loop", params={"resx": 320, "resy": 240, "spp": 2})
    assert (h.xml_camera.width, h.xml_camera.height) == (320, 240)
    assert h.xml_camera.fx == pytest.approx(160.0 / math.tan(math.radians(35.0)), rel=1e-5)
    assert h.info()["params"] == {"resx": "320", "resy": "240", "spp": "2"}


def test_cli_build_writes_the_same_world(tmp_path, capsys):
    from bslam.cli import main

    assert main(["scenes", "build", "--out", str(tmp_path), "--names", "venice_loop"]) == 0
    assert "venice_loop" in capsys.readouterr().out
    assert _files(tmp_path, "venice_loop") == _files(SHIPPED_DIR, "venice_loop")
    assert main(["scenes", "build", "--out", str(tmp_path), "--names", "atlantis"]) == 2
    assert "unknown world" in capsys.readouterr().err
