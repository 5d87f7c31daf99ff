"""bslam against Blender's Cycles on the Blender test scene of ``benchmarks/blender_scene.py`` (issue 31).

Needs a Python with the ``bpy`` wheel (Blender 5.0.1; Python 3.11) and, to export the scene, the mitsuba-blender
add-on package (``mitsuba_blender``) with ``mitsuba==3.5.0`` in that same Python: bslam's own venv has neither
(the add-on refuses Mitsuba 3.9). Found as

* ``BSLAM_BPY_PYTHON``: that Python (default: this interpreter if it imports ``bpy``);
* ``BSLAM_MITSUBA_BLENDER``: the folder that holds the ``mitsuba_blender`` package (a checkout of the add-on's
  repository has it as ``mitsuba-blender/``: copy or link it under that name).

Without them :func:`available` says why and the comparisons are skipped. The figures:

* ``mad``: mean absolute difference of the 8-bit RGB frames (bslam's ``bslam render --rgb``, Cycles through
  Blender's Standard view transform), [grey levels];
* ``highlight_area``: the sun highlight's half-maximum area on the lower half of the image (the ground plane),
  linear luminance (Cycles' EXR, bslam's radiance): pixels above ``bg + (peak - bg) / 2``, ``bg`` the median,
  ``peak`` the maximum of a 3x3 mean [px].
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENE_SCRIPT = ROOT / "benchmarks" / "blender_scene.py"


def bpy_python() -> str | None:
    """A Python that imports ``bpy``: ``$BSLAM_BPY_PYTHON`` or this interpreter, else None."""
    p = os.environ.get("BSLAM_BPY_PYTHON")
    if p:
        return p if Path(p).exists() else None
    try:
        import importlib.util

        return sys.executable if importlib.util.find_spec("bpy") is not None else None
    except (ImportError, ValueError):
        return None


def addon_dir() -> str | None:
    """``$BSLAM_MITSUBA_BLENDER`` when it holds the add-on package ``mitsuba_blender``, else None."""
    p = os.environ.get("BSLAM_MITSUBA_BLENDER")
    return p if p and (Path(p) / "mitsuba_blender" / "__init__.py").is_file() else None


def available() -> tuple[bool, str]:
    """``(ok, why not)``: whether the Cycles comparison can run here."""
    if bpy_python() is None:
        return False, ("no Python with bpy: pip install bpy==5.0.1 mitsuba==3.5.0 into a Python 3.11 venv (not "
                       "bslam's) and set BSLAM_BPY_PYTHON to its python")
    if addon_dir() is None:
        return False, ("no mitsuba-blender add-on: set BSLAM_MITSUBA_BLENDER to a folder holding its package as "
                       "mitsuba_blender/")
    return True, ""


def make_scene(out, size=(160, 120), samples: int = 256, max_bounces: int = 1, export: bool = True,
               timeout_s: float = 900, street: str | None = None, seed: int = 1, plane: dict | None = None) -> dict:
    """Build the scene in Blender (the test scene, or with ``street`` the JSON of :func:`street_spec`), export it
    with the add-on (``export``), render it with Cycles (sampling ``seed``); ``plane``: the test scene's plane
    material and camera (``blender_scene.build``); returns the Cycles record of
    ``cycles.json`` (CPU seconds of the render included)."""
    py = bpy_python()
    cmd = [py, str(SCENE_SCRIPT), "--out", str(out), "--size", str(size[0]), str(size[1]), "--samples", str(samples),
           "--max-bounces", str(max_bounces), "--seed", str(int(seed))]
    if export:
        cmd += ["--addon", addon_dir()]
    if street:
        cmd += ["--street", str(street)]
    if plane:
        cmd += ["--plane", json.dumps(plane)]
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
    if res.returncode != 0:
        raise RuntimeError(f"blender_scene.py failed ({res.returncode}): {res.stderr[-2000:]}")
    return json.loads((Path(out) / "cycles.json").read_text())


def _lum(x):
    return np.asarray(x, dtype=np.float64)[..., :3] @ np.array([0.2126, 0.7152, 0.0722])


def highlight_area(linear) -> int:
    """Half-maximum area [px] of the brightest spot of the image's lower half (linear RGB ``(H, W, 3)``)."""
    from scipy.ndimage import uniform_filter

    y = _lum(linear)
    lo = y[y.shape[0] // 2:]
    peak = float(uniform_filter(lo, 3).max())
    bg = float(np.median(lo))
    return int((lo > bg + 0.5 * (peak - bg)).sum())


def mad(a, b) -> float:
    """Mean absolute difference of two 8-bit images [grey levels]."""
    return float(np.mean(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def bslam_frames(scene_dir, spp: int = 256, max_depth: int = 3, addon_fixes: bool = True, seed: int = 1) -> dict:
    """bslam's frame of the exported scene through its camera export: ``rgb8`` (what ``bslam render --rgb
    --trajectory camera.json`` writes) and ``linear`` radiance, with ``cpu_s`` of the 8-bit render."""
    import tempfile

    from PIL import Image

    from bslam.render import Renderer, camera_for_scene, render_scene
    from bslam.render.sequence import sun_radius_for_angle
    from bslam.scenes import load_scene
    from bslam.trajectory import read_trajectory

    d = Path(scene_dir)
    tr = read_trajectory(d / "camera.json")
    with tempfile.TemporaryDirectory() as tmp:
        c0 = time.process_time()
        seq = render_scene(d / "scene.xml", Path(tmp) / "seq", trajectory=tr, spp=spp, max_depth=max_depth,
                           gray=False, progress=False, seed=seed, addon_fixes=addon_fixes)
        cpu = time.process_time() - c0
        rgb8 = np.asarray(Image.open(seq.frame_path(0)).convert("RGB"))
    h = load_scene(d / "scene.xml", addon_fixes=addon_fixes)
    r = Renderer(h, camera_for_scene(h), spp=spp, max_depth=max_depth,
                 sun_radius_deg=sun_radius_for_angle(tr.meta["blender_sun"]["angle_deg"]))
    return {"rgb8": rgb8, "linear": r.render(tr.T_world_cam[0], seed=seed), "cpu_s": cpu}


def cycles_frames(scene_dir) -> dict:
    from PIL import Image

    d = Path(scene_dir)
    return {"rgb8": np.asarray(Image.open(d / "cycles.png").convert("RGB")),
            "linear": np.load(d / "cycles_linear.npy")}


#: the street's sky in Blender (a constant world colour, linear RGB) and its sun lamp's Angle (Blender's default)
STREET_SKY = (0.25, 0.35, 0.55)
STREET_SUN_ANGLE_DEG = 0.526


def street_spec(world: str, width: int, height: int, out) -> dict:
    """The JSON ``benchmarks/blender_scene.py --street`` builds a shipped bslam world from, written to ``out``: its
    PLY meshes and each one's texture (from the world's XML: shape -> material -> bitmap), its sun (direction and
    irradiance; Blender's default Angle), a constant sky and the middle pose of its default trajectory as the
    camera (Blender's camera axes: ``R_world_cam_cv @ diag(1, -1, -1)``); returns the spec."""
    import xml.etree.ElementTree as ET

    from bslam.render import camera_for_scene
    from bslam.scenes import SHIPPED_DIR, load_scene

    h = load_scene(world)
    cam = camera_for_scene(h, width, height)
    xml = Path(SHIPPED_DIR) / world / f"{world}.xml"
    root = ET.parse(xml).getroot()
    tex = {}
    for b in root.iter("bsdf"):
        if b.get("id"):
            f = b.find(".//texture/string[@name='filename']")
            if f is not None:
                tex[b.get("id")] = str((xml.parent / f.get("value")).resolve())
    meshes = []
    for sh in root.iter("shape"):
        f, ref = sh.find("string[@name='filename']"), sh.find("ref")
        if sh.get("type") == "ply" and f is not None and ref is not None and ref.get("id") in tex:
            meshes.append({"ply": str((xml.parent / f.get("value")).resolve()), "texture": tex[ref.get("id")]})
    if not meshes:
        raise RuntimeError(f"{xml}: no textured PLY shape found for the Blender street")
    irr = None
    for e in root.iter("emitter"):
        if e.get("type") == "directional":
            v = e.find("rgb[@name='irradiance']")
            irr = [float(x) for x in v.get("value").replace(",", " ").split()]
    if irr is None or h.sun is None:
        raise RuntimeError(f"{xml}: no directional sun for the Blender street")
    tr = h.default_trajectory(25.0)
    T = tr.T_world_cam[len(tr) // 2]
    R_bl = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    spec = {"world": world, "meshes": meshes, "sky": list(STREET_SKY),
            "sun": {"towards": h.sun.direction_world.tolist(), "strength": max(irr),
                    "color": [c / max(irr) for c in irr], "angle_deg": STREET_SUN_ANGLE_DEG},
            "camera": {"location": T[:3, 3].tolist(), "R_world_cam_blender": R_bl.tolist(),
                       "fov_x_deg": math.degrees(2.0 * math.atan(cam.width / 2.0 / cam.fx))},
            "size": [int(width), int(height)]}
    Path(out).write_text(json.dumps(spec, indent=1) + "\n")
    return spec


def srgb8(linear) -> np.ndarray:
    """Linear RGB ``(H, W, 3)`` -> 8-bit sRGB (Blender's Standard view transform), as float64 grey levels."""
    x = np.clip(np.asarray(linear, np.float64)[..., :3], 0.0, 1.0)
    return 255.0 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def rmse8(a, b) -> float:
    """RMSE of two linear RGB images after :func:`srgb8` [grey levels]."""
    return float(np.sqrt(np.mean((srgb8(a) - srgb8(b)) ** 2)))
