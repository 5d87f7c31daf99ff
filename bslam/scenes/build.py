"""Deterministic generator of the shipped worlds: textures (PNG/HDR), meshes (binary PLY), XML and metadata.

Layout of a build folder (``scenes/`` in the repository)::

    _textures/<texture>.png, sky.hdr      shared by all worlds (texture atlases)
    <name>/<name>.xml                     Mitsuba 3 scene, loads with plain ``mi.load_file``
    <name>/<name>.json                    bslam metadata (default trajectory, sun, bounds)
    <name>/meshes/<material>.ply          one binary PLY per material

Every random choice comes from ``numpy.random.default_rng([seed, crc32(item name)])``, so the same
seed gives the same bytes, and building a subset of worlds writes the same files as a full build.
Files are written atomically and only when their bytes change.

The XML declares ``$spp``, ``$resx``, ``$resy``, ``$max_depth``, ``$sun_azimuth`` and
``$sun_elevation`` with defaults; the sky is an ``envmap`` (a circumsolar glow at the map's pole) and
the sun a ``directional`` emitter, both rotated to the sun direction (see :mod:`bslam.scenes.sun`);
a delta sun lets :mod:`bslam.render.integrator` light every sample with it. It includes a ``perspective`` sensor at
the default trajectory's first pose (box reconstruction filter).
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.errors import InputError
from bslam.fsutil import atomic_write_bytes
from bslam.scenes import meshes as M
from bslam.scenes import textures as tex
from bslam.scenes.worlds import GLOSSY, TEXTURES, WORLDS, WorldSpec, build_world

__all__ = ["SHIPPED_DIR", "WORLD_NAMES", "build_scenes", "world_trajectory", "texture_image", "texture_png_bytes"]

#: The repository's (or installed package's) shipped worlds folder.
SHIPPED_DIR = Path(__file__).resolve().parents[2] / "scenes"
if not (SHIPPED_DIR / "city_straight").is_dir():  # installed wheel: force-included as bslam/_shipped_scenes
    _alt = Path(__file__).resolve().parents[1] / "_shipped_scenes"
    if _alt.is_dir():
        SHIPPED_DIR = _alt

WORLD_NAMES = tuple(WORLDS)
FORMAT = "bslam-world"
SKY_FILE = "sky.hdr"


def _rng(seed: int, item: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(item.encode("utf-8"))])


def texture_image(name: str, seed: int = 0) -> np.ndarray:
    """Float sRGB image of the shared texture ``name`` (a key of :data:`bslam.scenes.worlds.TEXTURES`)."""
    rng = _rng(seed, "texture:" + name)
    if name == "facade_city":
        return tex.facade_atlas(rng, ["brick_red", "plaster_ochre", "concrete_grey", "brick_yellow"])
    if name == "facade_venice":
        return tex.facade_atlas(rng, ["stucco_pink", "stucco_terracotta", "stucco_cream"], arched=True)
    if name == "facade_damaged":
        return tex.facade_atlas(rng, ["damaged_concrete", "damaged_brick", "concrete_grey"], damage=0.6)
    if name == "shopfronts":
        return tex.shopfronts(rng)
    if name == "shopfronts_damaged":
        return tex.shopfronts(rng, damage=0.6)
    if name == "asphalt":
        return tex.asphalt(rng)
    if name == "pavers":
        return tex.pavers(rng)
    if name == "stone":
        return tex.stone(rng)
    if name == "quay":
        return tex.stone(rng, base=(0.74, 0.72, 0.66), algae=True)
    if name == "paint":
        return tex.paint(rng)
    if name == "water":
        return tex.water(rng)
    if name == "rubble":
        return tex.rubble(rng)
    if name == "roof":
        return tex.roof(rng)
    raise InputError(f"unknown texture {name!r}; known: {sorted(TEXTURES)}")


def texture_png_bytes(img: np.ndarray) -> bytes:
    """PNG bytes for Mitsuba of a texture authored with row 0 at the top of the tile (largest v).

    Mitsuba's ``bitmap`` maps ``v = 0`` to the image's first row, so rows are stored flipped:
    ``v = 0`` is then the tile's bottom (``z = 0`` on walls, see :func:`bslam.scenes.meshes.box`).
    """
    return tex.png_bytes(np.ascontiguousarray(np.asarray(img)[::-1]))


def world_trajectory(spec: dict, fps: float = 25.0, name: str = "default"):
    """The :class:`bslam.trajectory.Trajectory` of a world's ``trajectory`` metadata entry."""
    from bslam.trajectory import loop, straight

    kind = spec.get("kind")
    if kind == "straight":
        return straight(length_m=spec["length_m"], speed_mps=spec["speed_mps"], fps=fps,
                        start_xy=spec["start_xy"], heading_deg=spec["heading_deg"], height_m=spec["height_m"],
                        name=name)
    if kind == "loop":
        return loop(spec["waypoints_xy"], speed_mps=spec["speed_mps"], corner_radius_m=spec["corner_radius_m"],
                    fps=fps, height_m=spec["height_m"], name=name)
    raise InputError(f"unknown trajectory kind {kind!r} (expected 'straight' or 'loop')")


def _fmt(x: float) -> str:
    return f"{x:.9g}"


def _xml(w: WorldSpec, materials: list[str], T_world_cam: np.ndarray) -> str:
    to_world = geo.mitsuba_from_cv(T_world_cam)
    mat = " ".join(_fmt(v) for v in to_world.reshape(-1))
    az, el = w.sun
    sun_irr = " ".join(_fmt(tex.SUN_IRRADIANCE * c) for c in tex.SUN_RGB)
    lines = [
        '<?xml version="1.0" encoding="utf-8"?>',
        f"<!-- bslam world '{w.name}': {w.description} -->",
        "<!-- Generated by bslam.scenes.build_scenes (`bslam scenes build`); do not edit. bslam:up_axis=z -->",
        '<scene version="3.0.0">',
        '    <default name="spp" value="16"/>',
        '    <default name="resx" value="640"/>',
        '    <default name="resy" value="480"/>',
        '    <default name="max_depth" value="3"/>',
        f'    <default name="sun_azimuth" value="{_fmt(az)}"/>',
        f'    <default name="sun_elevation" value="{_fmt(el)}"/>',
        "",
        '    <integrator type="path">',
        '        <integer name="max_depth" value="$max_depth"/>',
        "    </integrator>",
        "",
        "    <!-- first pose of the default trajectory (CV pose @ diag(-1,-1,1,1)) -->",
        '    <sensor type="perspective">',
        f'        <float name="fov" value="{_fmt(w.fov_x_deg)}"/>',
        '        <string name="fov_axis" value="x"/>',
        '        <float name="near_clip" value="0.05"/>',
        '        <float name="far_clip" value="2000"/>',
        f'        <transform name="to_world"><matrix value="{mat}"/></transform>',
        '        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>',
        '        <film type="hdrfilm">',
        '            <integer name="width" value="$resx"/>',
        '            <integer name="height" value="$resy"/>',
        '            <rfilter type="box"/>',
        "        </film>",
        "    </sensor>",
        "",
        "    <!-- sky (circumsolar glow at the map's pole) and the sun, both rotated to (azimuth, elevation) -->",
        '    <emitter type="envmap">',
        f'        <string name="filename" value="../_textures/{SKY_FILE}"/>',
        '        <transform name="to_world">',
        '            <rotate z="1" angle="-90"/>',
        '            <rotate y="-1" angle="$sun_elevation"/>',
        '            <rotate z="1" angle="$sun_azimuth"/>',
        "        </transform>",
        "    </emitter>",
        "    <!-- sun: light travels along to_world * (0,0,1) = -(direction towards the sun) -->",
        '    <emitter type="directional">',
        f'        <rgb name="irradiance" value="{sun_irr}"/>',
        '        <transform name="to_world">',
        '            <rotate x="1" angle="90"/>',
        '            <rotate z="1" angle="-90"/>',
        '            <rotate y="-1" angle="$sun_elevation"/>',
        '            <rotate z="1" angle="$sun_azimuth"/>',
        "        </transform>",
        "    </emitter>",
        "",
    ]
    for m in materials:
        if m in GLOSSY:  # a dielectric coating over the texture (rough plastic): glossy sun and sky reflections
            texture, p = GLOSSY[m]
            lines += [
                f'    <bsdf type="twosided" id="mat_{m}">',
                '        <bsdf type="roughplastic">',
                '            <string name="distribution" value="ggx"/>',
                f'            <float name="alpha" value="{_fmt(p["alpha"])}"/>',
                f'            <float name="int_ior" value="{_fmt(p["int_ior"])}"/>',
                f'            <boolean name="nonlinear" value="{str(bool(p["nonlinear"])).lower()}"/>',
                '            <texture type="bitmap" name="diffuse_reflectance">',
                f'                <string name="filename" value="../_textures/{texture}.png"/>',
                "            </texture>",
                "        </bsdf>",
                "    </bsdf>",
            ]
            continue
        lines += [
            f'    <bsdf type="twosided" id="mat_{m}">',
            '        <bsdf type="diffuse">',
            '            <texture type="bitmap" name="reflectance">',
            f'                <string name="filename" value="../_textures/{m}.png"/>',
            "            </texture>",
            "        </bsdf>",
            "    </bsdf>",
        ]
    lines.append("")
    for m in materials:
        lines += [
            f'    <shape type="ply" id="{m}">',
            f'        <string name="filename" value="meshes/{m}.ply"/>',
            f'        <ref id="mat_{m}"/>',
            "    </shape>",
        ]
    lines.append("</scene>")
    return "\n".join(lines) + "\n"


def _write_if_changed(path: Path, data: bytes) -> bool:
    if path.exists() and path.read_bytes() == data:
        return False
    atomic_write_bytes(path, data)
    return True


def build_scenes(out_dir=None, names=None, seed: int = 0, verbose: bool = False) -> dict:
    """Generate worlds into ``out_dir`` (default: the shipped ``scenes/`` folder).

    Parameters
    ----------
    out_dir : folder to write into (created); default :data:`SHIPPED_DIR`
    names : world names to build (default all of :data:`WORLD_NAMES`)
    seed : layout and texture seed; the same seed gives byte-identical files

    Returns
    -------
    dict name -> path of the world's XML.
    """
    out = Path(out_dir) if out_dir is not None else SHIPPED_DIR
    names = list(WORLD_NAMES) if names is None else list(names)
    unknown = [n for n in names if n not in WORLDS]
    if unknown:
        raise InputError(f"build_scenes: unknown world(s) {unknown}; known: {list(WORLD_NAMES)}")
    out.mkdir(parents=True, exist_ok=True)
    texdir = out / "_textures"
    texdir.mkdir(exist_ok=True)
    _write_if_changed(texdir / SKY_FILE, tex.hdr_bytes(tex.sky_envmap(sun_irradiance=0.0)))
    done_tex: set[str] = set()
    result = {}
    for name in names:
        w = build_world(name, _rng(seed, "world:" + name))
        meshes = w.meshes()
        for m in meshes:
            t = GLOSSY[m][0] if m in GLOSSY else m  # a glossy material shows another material's texture
            if t not in done_tex:
                _write_if_changed(texdir / f"{t}.png", texture_png_bytes(texture_image(t, seed)))
                done_tex.add(t)
        wdir = out / name
        (wdir / "meshes").mkdir(parents=True, exist_ok=True)
        lo = np.min([mm.bounds()[0] for mm in meshes.values()], axis=0)
        hi = np.max([mm.bounds()[1] for mm in meshes.values()], axis=0)
        for m, mesh in meshes.items():
            _write_if_changed(wdir / "meshes" / f"{m}.ply", M.ply_bytes(mesh, comment=f"bslam {name} {m}"))
        traj = world_trajectory(w.trajectory)
        xml = _xml(w, list(meshes), traj.T_world_cam[0])
        _write_if_changed(wdir / f"{name}.xml", xml.encode("utf-8"))
        meta = {
            "format": FORMAT,
            "version": 1,
            "name": name,
            "description": w.description,
            "seed": int(seed),
            "up_axis": "z",
            "trajectory": w.trajectory,
            "sun": {"azimuth_deg": float(w.sun[0]), "elevation_deg": float(w.sun[1])},
            "fov_x_deg": float(w.fov_x_deg),
            "bounds_m": [[round(float(v), 6) for v in lo], [round(float(v), 6) for v in hi]],
            "n_triangles": {m: int(mesh.n_faces) for m, mesh in meshes.items()},
        }
        _write_if_changed(wdir / f"{name}.json", (json.dumps(meta, indent=2) + "\n").encode("utf-8"))
        result[name] = wdir / f"{name}.xml"
        if verbose:
            print(f"built {name}: {sum(mm.n_faces for mm in meshes.values())} triangles -> {result[name]}")
    return result
