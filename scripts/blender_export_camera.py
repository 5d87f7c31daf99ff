"""Export a Blender camera animation for bslam (run inside Blender; standard library only).

Usage::

    blender FILE.blend --background --python scripts/blender_export_camera.py -- --out camera.json \
        [--camera NAME] [--frame-start N] [--frame-end N] [--step K]

Writes the JSON that ``bslam.trajectory.read_blender_camera_json`` reads: per-frame ``matrix_world``
(row-major 4x4, world = Blender's Z-up frame, camera axes Blender's: looks down -Z, +Y up), the
scene's frame rate (``fps / fps_base``), the first exported frame, lens and sensor size and fit,
the effective render resolution (``resolution_x/y * resolution_percentage / 100``) and lens shift.
Each frame also records its ``lens_mm`` (an animated focal length is reported, the top-level value
is the first frame's).

Also (version 2): ``suns``, every sun lamp that renders (``name``, ``towards_world``: the unit vector towards the
sun in Blender's world, its ``strength`` [W/m^2] and ``color``, its ``angle_deg``: the sun's apparent diameter,
which the mitsuba-blender add-on does not export), with ``sun`` the first of them (or null), and ``view``: the
colour management bslam's 8-bit frames are compared with (``view_transform``, ``look``, ``exposure``, ``gamma``,
``display_device``). The file is written with the user's umask (as any file Blender writes).

The camera poses are evaluated per frame through the dependency graph (parents, constraints and
drivers included). The mitsuba-blender add-on exports only the current frame's camera; this script
supplies the whole animation. The pure helpers below (no ``bpy``) are importable for testing.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile

FORMAT = "bslam-blender-camera"
VERSION = 2


# ----------------------------------------------------------------------------- pure helpers (no bpy)

def effective_fps(fps: float, fps_base: float) -> float:
    """Blender's frame rate: ``fps / fps_base`` (e.g. 30000/1001 for 29.97)."""
    if not fps_base > 0 or not fps > 0:
        raise ValueError(f"invalid frame rate fps={fps!r} fps_base={fps_base!r}")
    return float(fps) / float(fps_base)


def effective_resolution(resolution_x: int, resolution_y: int, percentage: int = 100) -> tuple[int, int]:
    """Rendered image size: Blender scales the resolution by ``percentage / 100`` (rounded down)."""
    w = int(resolution_x * percentage // 100)
    h = int(resolution_y * percentage // 100)
    if w <= 0 or h <= 0:
        raise ValueError(f"invalid render resolution {resolution_x}x{resolution_y} at {percentage}%")
    return w, h


def frame_list(frame_start: int, frame_end: int, step: int = 1) -> list[int]:
    """Frames ``frame_start..frame_end`` inclusive, every ``step``."""
    if step < 1:
        raise ValueError(f"--step must be >= 1, got {step}")
    if frame_end < frame_start:
        raise ValueError(f"frame_end {frame_end} < frame_start {frame_start}")
    return list(range(int(frame_start), int(frame_end) + 1, int(step)))


def matrix_rows(M) -> list[list[float]]:
    """A 4x4 (``mathutils.Matrix`` or nested sequence, indexed ``M[row][col]``) as row-major lists."""
    rows = [[float(M[i][j]) for j in range(4)] for i in range(4)]
    for r in rows:
        for v in r:
            if not math.isfinite(v):
                raise ValueError(f"matrix_world has a non-finite entry: {rows}")
    return rows


def sun_description(name: str, matrix_world, strength: float, color, angle_rad: float) -> dict:
    """A sun lamp for the export: Blender's sun shines along its local -Z, so ``towards_world`` (the direction
    towards the sun) is the normalised third column of ``matrix_world``."""
    rows = matrix_rows(matrix_world)
    z = [rows[i][2] for i in range(3)]
    n = math.sqrt(sum(v * v for v in z))
    if not n > 0:
        raise ValueError(f"sun lamp {name!r}: degenerate matrix_world")
    if not (math.isfinite(strength) and strength >= 0):
        raise ValueError(f"sun lamp {name!r}: strength must be >= 0, got {strength!r}")
    if not (math.isfinite(angle_rad) and 0 <= angle_rad <= math.pi):
        raise ValueError(f"sun lamp {name!r}: angle must be in [0, pi] rad, got {angle_rad!r}")
    return {"name": str(name), "towards_world": [v / n for v in z], "strength": float(strength),
            "color": [float(c) for c in list(color)[:3]], "angle_deg": math.degrees(float(angle_rad))}


def view_description(view_transform: str, look: str, exposure: float, gamma: float, display_device: str) -> dict:
    """The scene's colour management (Render Properties > Color Management)."""
    return {"view_transform": str(view_transform), "look": str(look), "exposure": float(exposure),
            "gamma": float(gamma), "display_device": str(display_device)}


def make_export(camera: dict, frames: list, fps: float, frame_start: int, suns=None, view=None) -> dict:
    """The export document.

    Parameters
    ----------
    camera : dict with ``lens_mm, sensor_width_mm, sensor_height_mm, sensor_fit, resolution_x,
        resolution_y, shift_x, shift_y`` (and optional ``name``, ``pixel_aspect``)
    frames : list of ``(frame, matrix_world, lens_mm)``
    fps : frames per second; frame ``f`` is at time ``(f - frame_start) / fps``
    suns : list of :func:`sun_description` dicts (``sun`` is the first, or None); view : :func:`view_description`
    """
    if not frames:
        raise ValueError("no frames to export")
    keys = ("lens_mm", "sensor_width_mm", "sensor_height_mm", "sensor_fit", "resolution_x", "resolution_y",
            "shift_x", "shift_y")
    missing = [k for k in keys if k not in camera]
    if missing:
        raise ValueError(f"camera description lacks {missing}")
    doc = {"format": FORMAT, "version": VERSION, "fps": float(fps), "frame_start": int(frame_start)}
    for k in keys:
        v = camera[k]
        doc[k] = str(v) if k == "sensor_fit" else (int(v) if k.startswith("resolution") else float(v))
    for k in ("name", "pixel_aspect", "blend_file"):
        if k in camera:
            doc[k] = camera[k]
    doc["frames"] = [{"frame": int(f), "matrix_world": matrix_rows(M), "lens_mm": float(lens)}
                     for f, M, lens in frames]
    if suns is not None:
        doc["suns"] = list(suns)
        doc["sun"] = doc["suns"][0] if doc["suns"] else None
    if view is not None:
        doc["view"] = dict(view)
    return doc


def write_json_atomic(path: str, doc: dict) -> None:
    """Write ``doc`` as JSON to ``path`` via a temporary file in the same folder and ``os.replace``; the file gets
    the mode a plain ``open(path, 'w')`` would (0666 less the umask; ``mkstemp`` alone makes it 0600)."""
    folder = os.path.dirname(os.path.abspath(path)) or "."
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp_", suffix=".json", dir=folder)
    try:
        mask = os.umask(0)
        os.umask(mask)
        os.fchmod(fd, 0o666 & ~mask)
        with os.fdopen(fd, "w") as fh:
            json.dump(doc, fh, indent=1)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def parse_args(argv: list[str]) -> argparse.Namespace:
    """Arguments after Blender's ``--`` separator."""
    if "--" in argv:
        argv = argv[argv.index("--") + 1:]
    else:
        argv = []
    p = argparse.ArgumentParser(prog="blender_export_camera.py",
                                description="export the scene camera's animation as bslam JSON")
    p.add_argument("--out", required=True, help="output JSON file")
    p.add_argument("--camera", default=None, help="camera object name (default: the scene camera)")
    p.add_argument("--frame-start", type=int, default=None, help="first frame (default: scene.frame_start)")
    p.add_argument("--frame-end", type=int, default=None, help="last frame (default: scene.frame_end)")
    p.add_argument("--step", type=int, default=None, help="frame step (default: scene.frame_step)")
    return p.parse_args(argv)


# ----------------------------------------------------------------------------- Blender side

def export(args) -> dict:  # pragma: no cover - needs bpy
    import bpy

    scene = bpy.context.scene
    if args.camera:
        cam = bpy.data.objects.get(args.camera)
        if cam is None:
            raise SystemExit(f"blender_export_camera: no object named {args.camera!r}")
    else:
        cam = scene.camera
        if cam is None:
            raise SystemExit("blender_export_camera: the scene has no active camera (use --camera NAME)")
    if cam.type != "CAMERA":
        raise SystemExit(f"blender_export_camera: object {cam.name!r} is a {cam.type}, not a CAMERA")
    if cam.data.type != "PERSP":
        raise SystemExit(f"blender_export_camera: camera {cam.name!r} is {cam.data.type}; only PERSP is supported")
    r = scene.render
    if abs(r.pixel_aspect_x - r.pixel_aspect_y) > 1e-9:
        print(f"blender_export_camera: warning: non-square pixels ({r.pixel_aspect_x}:{r.pixel_aspect_y}) are "
              "not represented in the export", file=sys.stderr)
    w, h = effective_resolution(r.resolution_x, r.resolution_y, r.resolution_percentage)
    fps = effective_fps(r.fps, r.fps_base)
    f0 = scene.frame_start if args.frame_start is None else args.frame_start
    f1 = scene.frame_end if args.frame_end is None else args.frame_end
    step = scene.frame_step if args.step is None else args.step
    frames = []
    current = scene.frame_current
    try:
        for f in frame_list(f0, f1, step):
            scene.frame_set(f)
            dg = bpy.context.evaluated_depsgraph_get()
            ev = cam.evaluated_get(dg)
            frames.append((f, [list(row) for row in ev.matrix_world], ev.data.lens))
    finally:
        scene.frame_set(current)
    lenses = {round(x[2], 9) for x in frames}
    if len(lenses) > 1:
        print(f"blender_export_camera: warning: the focal length is animated ({min(lenses)}..{max(lenses)} mm); "
              "per-frame values are in frames[i].lens_mm", file=sys.stderr)
    d = cam.data
    camera = {
        "name": cam.name,
        "blend_file": bpy.data.filepath,
        "lens_mm": frames[0][2],
        "sensor_width_mm": d.sensor_width,
        "sensor_height_mm": d.sensor_height,
        "sensor_fit": d.sensor_fit,
        "resolution_x": w,
        "resolution_y": h,
        "shift_x": d.shift_x,
        "shift_y": d.shift_y,
        "pixel_aspect": [r.pixel_aspect_x, r.pixel_aspect_y],
    }
    suns = []
    for ob in scene.objects:
        if ob.type == "LIGHT" and ob.data.type == "SUN" and not ob.hide_render:
            ev = ob.evaluated_get(bpy.context.evaluated_depsgraph_get())
            suns.append(sun_description(ob.name, [list(row) for row in ev.matrix_world], ob.data.energy,
                                        ob.data.color, ob.data.angle))
    vs = scene.view_settings
    view = view_description(vs.view_transform, vs.look, vs.exposure, vs.gamma, scene.display_settings.display_device)
    doc = make_export(camera, frames, fps, f0, suns=suns, view=view)
    write_json_atomic(args.out, doc)
    print(f"blender_export_camera: wrote {len(frames)} frames of {cam.name!r} at {fps:.6g} fps to {args.out}")
    return doc


if __name__ == "__main__":  # pragma: no cover
    export(parse_args(sys.argv))
