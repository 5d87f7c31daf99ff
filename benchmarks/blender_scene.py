"""A small Blender test scene, exported with the mitsuba-blender add-on and rendered by Cycles (issue 31).

Run with a Python that has ``bpy`` (the Blender 5 wheel; not bslam's venv)::

    BPY_PYTHON scripts... benchmarks/blender_scene.py --out DIR [--addon DIR] [--size W H] [--samples N]
        [--max-bounces B] [--view-transform Standard] [--street SPEC.json] [--seed S] [--plane JSON]

The scene (Blender's Z-up world, metres): an 8 m x 8 m ground plane with a Principled BSDF (grey base colour,
roughness 0.2, metallic 0.5), a 1 m box with a Principled BSDF whose base colour is a checker image texture, a sun
lamp (strength 3, angle 2 deg) whose mirror reflection lies on the plane in view, a constant sky-blue world,
a 50 mm camera. Writes into ``DIR``:

* ``scene.blend``;
* ``scene.xml`` (+ ``meshes/``, ``textures/``) through the add-on's exporter (``--addon``: the folder that holds
  the add-on package ``mitsuba_blender``; it needs mitsuba 3.5.0 in this Python), skipped without ``--addon``;
* ``camera.json`` from ``scripts/blender_export_camera.py`` (camera, sun, view transform);
* ``cycles.png`` (8-bit, the scene's view transform) and ``cycles_linear.npy`` (float32 ``(H, W, 3)`` scene-linear
  radiance, the same render before the view transform), ``cycles.json`` (settings and CPU seconds of the render).

With ``--street SPEC.json`` it builds a bslam world instead, as a Blender user would import it (its PLY meshes with
Blender's default Principled BSDF and their textures, a sun lamp, a constant sky; :func:`build_street`): the
"exported street" the speed comparison against Cycles runs on (``benchmarks/blender_cycles.py``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the scene, as numbers the bslam-side comparison also reads
PLANE_ROUGHNESS = 0.2
PLANE_METALLIC = 0.5
PLANE_COLOR = (0.5, 0.5, 0.5)
SUN_STRENGTH = 3.0
SUN_ANGLE_DEG = 2.0
SKY = (0.25, 0.35, 0.55)


def _principled(bpy, name, color=None, roughness=0.5, metallic=0.0, image=None, specular_ior_level=None,
                roughness_image=None, inputs=None):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes = mat.node_tree.nodes
    bsdf = nodes.get("Principled BSDF")
    bsdf.inputs["Roughness"].default_value = roughness
    bsdf.inputs["Metallic"].default_value = metallic
    if specular_ior_level is not None:
        bsdf.inputs["Specular IOR Level"].default_value = specular_ior_level
    for k, v in (inputs or {}).items():  # any other socket by its name (a colour as RGB)
        bsdf.inputs[k].default_value = (*v, 1.0) if isinstance(v, (list, tuple)) else v
    if color is not None:
        bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    if image is not None:
        tex = nodes.new("ShaderNodeTexImage")
        tex.image = image
        mat.node_tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    if roughness_image is not None:
        tex = nodes.new("ShaderNodeTexImage")
        tex.image = roughness_image
        tex.image.colorspace_settings.name = "Non-Color"
        mat.node_tree.links.new(tex.outputs["Color"], bsdf.inputs["Roughness"])
    return mat


def _roughness_stripes(bpy, path: Path, values, n: int = 64):
    """A Non-Color image of vertical stripes (one per value, along the image's x = the plane's x): a roughness
    texture."""
    img = bpy.data.images.new("roughness_stripes", n, n)
    px = []
    for _j in range(n):
        for i in range(n):
            v = float(values[i * len(values) // n])
            px += [v, v, v, 1.0]
    img.pixels = px
    img.filepath_raw = str(path)
    img.file_format = "PNG"
    img.save()
    return img


def _checker(bpy, path: Path, n: int = 64, squares: int = 4):
    img = bpy.data.images.new("checker", n, n)
    px = []
    for j in range(n):
        for i in range(n):
            on = ((i * squares // n) + (j * squares // n)) % 2 == 0
            c = (0.8, 0.35, 0.1) if on else (0.15, 0.3, 0.7)
            px += [*c, 1.0]
    img.pixels = px
    img.filepath_raw = str(path)
    img.file_format = "PNG"
    img.save()
    return img


def build(bpy, out: Path, size=(160, 120), samples: int = 256, max_bounces: int = 1, view_transform="Standard",
          plane: dict | None = None):
    """Build the scene in a fresh file (module docstring) and set Cycles up; returns the scene. ``plane``
    (``--plane``) replaces the plane's material and the camera: keys ``base_color`` (linear RGB), ``roughness``,
    ``metallic``, ``specular_ior_level``, ``roughness_stripes`` (a list of roughness values: a Non-Color image
    texture of stripes along x linked to Roughness), ``inputs`` (other Principled sockets by name: ``{"IOR": 1.45}``), ``camera`` (``location``, ``target``,
    ``lens_mm``), ``box`` (False: no box), ``sky`` (the world colour),
    ``sun_strength``."""
    from mathutils import Vector

    plane_spec = dict(plane or {})
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    bpy.ops.mesh.primitive_plane_add(size=8.0, location=(0.0, 0.0, 0.0))
    plane = bpy.context.object
    plane.name = "Plane"
    stripes = plane_spec.get("roughness_stripes")
    plane.data.materials.append(_principled(
        bpy, "PlaneMat", tuple(plane_spec.get("base_color", PLANE_COLOR)),
        float(plane_spec.get("roughness", PLANE_ROUGHNESS)), float(plane_spec.get("metallic", PLANE_METALLIC)),
        specular_ior_level=plane_spec.get("specular_ior_level"),
        roughness_image=_roughness_stripes(bpy, out / "roughness.png", stripes) if stripes else None,
        inputs=plane_spec.get("inputs")))
    if plane_spec.get("box", True):
        bpy.ops.mesh.primitive_cube_add(size=1.0, location=(-0.9, 0.8, 0.5))
        box = bpy.context.object
        box.name = "Box"
        box.rotation_euler = (0.0, 0.0, math.radians(25.0))
        img = _checker(bpy, out / "checker.png")
        box.data.materials.append(_principled(bpy, "BoxMat", roughness=0.5, image=img))
    # the sun: behind the scene, so its mirror reflection lies on the plane between the camera and the box
    bpy.ops.object.light_add(type="SUN", location=(0.0, 0.0, 5.0))
    sun = bpy.context.object
    sun.name = "Sun"
    sun.data.energy = float(plane_spec.get("sun_strength", SUN_STRENGTH))
    sun.data.angle = math.radians(SUN_ANGLE_DEG)
    towards = Vector((0.1, 1.0, 0.4)).normalized()  # towards the sun; a sun lamp shines along its local -Z
    sun.rotation_euler = towards.to_track_quat("Z", "Y").to_euler()
    cam_spec = plane_spec.get("camera", {})
    bpy.ops.object.camera_add(location=tuple(cam_spec.get("location", (0.3, -5.0, 1.6))))
    cam = bpy.context.object
    cam.name = "Camera"
    direction = Vector(tuple(cam_spec.get("target", (0.0, 0.8, 0.2)))) - cam.location
    cam.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()
    cam.data.lens = float(cam_spec.get("lens_mm", 35.0))
    scene.camera = cam
    world = bpy.data.worlds.new("World")
    world.use_nodes = True
    bg = world.node_tree.nodes.get("Background")
    bg.inputs["Color"].default_value = (*plane_spec.get("sky", SKY), 1.0)
    bg.inputs["Strength"].default_value = 1.0
    scene.world = world
    _cycles_settings(bpy, scene, size, samples, max_bounces, view_transform)
    return scene


def _cycles_settings(bpy, scene, size, samples: int, max_bounces: int, view_transform: str) -> None:
    """Cycles on the CPU, no denoiser, no adaptive sampling, no clamping; every bounce kind ``max_bounces``."""
    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x, r.resolution_y = int(size[0]), int(size[1])
    r.resolution_percentage = 100
    r.film_transparent = False
    c = scene.cycles
    c.device = "CPU"
    c.samples = int(samples)
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.max_bounces = int(max_bounces)
    c.diffuse_bounces = c.glossy_bounces = c.transmission_bounces = int(max_bounces)
    c.transparent_max_bounces = 8
    c.volume_bounces = 0
    c.caustics_reflective = c.caustics_refractive = True
    c.blur_glossy = 0.0
    c.sample_clamp_direct = c.sample_clamp_indirect = 0.0
    c.seed = 1
    scene.view_settings.view_transform = view_transform
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0


def build_street(bpy, spec: dict, size=(320, 240), samples: int = 16, max_bounces: int = 4,
                 view_transform="Standard"):
    """A bslam world as a Blender user would bring it in (``--street SPEC.json``, written by the bslam side:
    ``benchmarks/render.py --only blender``): every mesh of ``spec["meshes"]`` (``ply``, ``texture``) imported
    from its PLY with its ``u``/``v`` as the UV map (``v`` flipped: Blender's image origin is the bottom row) and
    Blender's default Principled BSDF with the texture as base colour; a sun lamp (``spec["sun"]``: ``towards``,
    ``strength`` [W/m^2], ``color``, ``angle_deg``), a constant sky colour (``spec["sky"]``) and a camera
    (``spec["camera"]``: ``location``, ``R_world_cam_blender`` 3x3 row-major, ``fov_x_deg``)."""
    from mathutils import Matrix, Vector

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    for m in spec["meshes"]:
        bpy.ops.wm.ply_import(filepath=str(m["ply"]))
        obj = bpy.context.selected_objects[0]
        me = obj.data
        n = len(me.vertices)
        u, v = [0.0] * n, [0.0] * n
        me.attributes["u"].data.foreach_get("value", u)
        me.attributes["v"].data.foreach_get("value", v)
        vi = [0] * len(me.loops)
        me.loops.foreach_get("vertex_index", vi)
        uv = me.uv_layers.new(name="UVMap")
        flat = []
        for k in vi:
            flat += [u[k], 1.0 - v[k]]
        uv.data.foreach_set("uv", flat)
        me.attributes.remove(me.attributes["u"])
        me.attributes.remove(me.attributes["v"])
        img = bpy.data.images.load(str(m["texture"]))
        me.materials.append(_principled(bpy, Path(m["ply"]).stem, image=img))
    sun_spec = spec["sun"]
    bpy.ops.object.light_add(type="SUN", location=(0.0, 0.0, 50.0))
    sun = bpy.context.object
    sun.name = "Sun"
    sun.data.energy = float(sun_spec["strength"])
    sun.data.color = tuple(sun_spec["color"])
    sun.data.angle = math.radians(float(sun_spec["angle_deg"]))
    sun.rotation_euler = Vector(sun_spec["towards"]).normalized().to_track_quat("Z", "Y").to_euler()
    cs = spec["camera"]
    bpy.ops.object.camera_add(location=tuple(cs["location"]))
    cam = bpy.context.object
    cam.name = "Camera"
    cam.rotation_euler = Matrix(cs["R_world_cam_blender"]).to_euler()
    cam.data.sensor_fit = "HORIZONTAL"
    cam.data.angle_x = math.radians(float(cs["fov_x_deg"]))
    cam.data.clip_start, cam.data.clip_end = 0.05, 2000.0
    scene.camera = cam
    world = bpy.data.worlds.new("World")
    world.use_nodes = True
    bg = world.node_tree.nodes.get("Background")
    bg.inputs["Color"].default_value = (*spec["sky"], 1.0)
    bg.inputs["Strength"].default_value = 1.0
    scene.world = world
    _cycles_settings(bpy, scene, size, samples, max_bounces, view_transform)
    return scene


def export_addon(bpy, addon: Path, xml: Path) -> None:
    """Write ``xml`` with the add-on's own exporter (as File > Export > Mitsuba does, default options)."""
    from bpy_extras.io_utils import axis_conversion

    sys.path.insert(0, str(addon))
    import mitsuba

    mitsuba.set_variant("scalar_rgb")
    from mitsuba_blender.io.exporter import SceneConverter

    conv = SceneConverter()
    conv.export_ctx.axis_mat = axis_conversion(to_forward="-Z", to_up="Y").to_4x4()
    conv.set_path(str(xml))
    dg = bpy.context.evaluated_depsgraph_get()
    conv.scene_to_dict(dg, bpy.context.window_manager)
    conv.dict_to_xml()


def render_cycles(bpy, out: Path) -> dict:
    """Render the scene with Cycles into ``cycles.png`` (view transform applied) and ``cycles_linear.npy``."""
    import numpy as np

    scene = bpy.context.scene
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    exr = out / "cycles_linear.exr"
    scene.render.filepath = str(exr)
    t0, c0 = time.perf_counter(), time.process_time()
    bpy.ops.render.render(write_still=True)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    img = bpy.data.images.load(str(exr))
    W, H = img.size
    px = np.array(img.pixels[:], dtype=np.float32).reshape(H, W, 4)[::-1, :, :3]
    np.save(out / "cycles_linear.npy", np.ascontiguousarray(px))
    # the same render through the view transform, 8-bit
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_depth = "8"
    scene.render.image_settings.color_mode = "RGB"
    res = bpy.data.images["Render Result"]
    res.save_render(str(out / "cycles.png"), scene=scene)
    exr.unlink()
    c = scene.cycles
    return {"samples": c.samples, "max_bounces": c.max_bounces, "size": [W, H], "wall_s": round(wall, 3),
            "cpu_s": round(cpu, 3), "view_transform": scene.view_settings.view_transform,
            "threads": scene.render.threads}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--addon", help="folder holding the mitsuba_blender add-on package (needs mitsuba 3.5.0)")
    p.add_argument("--size", type=int, nargs=2, default=(160, 120))
    p.add_argument("--samples", type=int, default=256)
    p.add_argument("--max-bounces", type=int, default=1, help="Cycles max bounces (bslam depth = bounces + 2)")
    p.add_argument("--view-transform", default="Standard")
    p.add_argument("--no-render", action="store_true")
    p.add_argument("--street", help="JSON of a bslam world to build instead of the test scene (build_street)")
    p.add_argument("--seed", type=int, default=1, help="Cycles' sampling seed")
    p.add_argument("--plane", help="JSON of the plane's material and the camera for the test scene (build)")
    a = p.parse_args(argv)
    import bpy

    out = Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    if a.street:
        build_street(bpy, json.loads(Path(a.street).read_text()), tuple(a.size), a.samples, a.max_bounces,
                     a.view_transform)
    else:
        build(bpy, out, tuple(a.size), a.samples, a.max_bounces, a.view_transform,
              json.loads(a.plane) if a.plane else None)
    bpy.context.scene.cycles.seed = int(a.seed)
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "scene.blend"))
    if a.addon:
        export_addon(bpy, Path(a.addon), out / "scene.xml")
    sys.path.insert(0, str(ROOT / "scripts"))
    import blender_export_camera as bec

    bec.export(bec.parse_args(["--", "--out", str(out / "camera.json"), "--frame-start", "1", "--frame-end", "1"]))
    info = {"scene": ({"street": a.street} if a.street else
                      {"plane_roughness": PLANE_ROUGHNESS, "plane_metallic": PLANE_METALLIC,
                       "sun_strength": SUN_STRENGTH, "sun_angle_deg": SUN_ANGLE_DEG,
                       **({"plane": json.loads(a.plane)} if a.plane else {})})}
    if not a.no_render:
        info["cycles"] = render_cycles(bpy, out)
    (out / "cycles.json").write_text(json.dumps(info, indent=1) + "\n")
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONDONTWRITEBYTECODE", "1")
    sys.exit(main())
