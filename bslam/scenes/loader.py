"""Load a world (shipped name or any Mitsuba 3 XML) once, with its up-axis, own camera and sun.

Frames
------
Our world is Z-up (Blender's). A scene file may use another frame: ``T_scene_world`` maps our
world into it (``p_scene = T_scene_world p_world``), so a CV camera pose ``T_world_cam`` becomes the
Mitsuba sensor ``to_world = T_scene_world @ mitsuba_from_cv(T_world_cam)``. The mitsuba-blender
add-on writes a Y-up scene, Blender ``(x, y, z)`` -> ``(x, z, -y)``: ``T_scene_world = T_YUP_FROM_ZUP``.

Up-axis rule (``load_scene(up_axis=None)``), first match wins:

1. the ``up_axis`` argument (``'z'`` or ``'y'``);
2. a shipped world, or an XML whose comments carry ``bslam:up_axis=z|y`` (our generator writes it),
   or whose sidecar ``<stem>.json`` (``format: bslam-world``) has ``up_axis``;
3. an XML with a sensor: the sensor's image-up vector (column 1 of its ``to_world``) - ``'y'`` when its
   y component is at least as large in magnitude as its z component (a camera held upright in a
   Y-up file, as the add-on writes), else ``'z'``;
4. otherwise ``'z'``.

Errors: malformed XML, a referenced file (``filename`` attributes, resolved against the XML's folder
after ``$`` parameter substitution) that does not exist, a parameter the XML does not use, or any error Mitsuba
raises while loading (unknown plugin, bad value) become :class:`bslam.errors.SceneError` naming the
XML file and the missing path or element.
"""

from __future__ import annotations

import json
import logging
import math
import re
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.errors import BslamError, InputError, SceneError
from bslam.scenes.build import FORMAT, SHIPPED_DIR, WORLD_NAMES, world_trajectory
from bslam.scenes.sun import Sun, as_sun

__all__ = ["SceneHandle", "load_scene", "list_scenes", "resolve_source", "parse_scene_xml", "XmlInfo",
           "TEXTURE_FILTERS", "sun_placement", "xml_render_request"]

_UP_TAG = re.compile(r"bslam:up_axis=([yz])")
_log = logging.getLogger("bslam.scenes")


def resolve_source(source) -> tuple[Path, bool]:
    """``(xml_path, is_shipped)`` for a shipped world name or an XML path; unknown names raise SceneError."""
    if isinstance(source, str) and source in WORLD_NAMES:
        p = SHIPPED_DIR / source / f"{source}.xml"
        if not p.is_file():
            raise SceneError(f"shipped world {source!r} is not built at {p}; run `bslam scenes build`")
        return p, True
    p = Path(source)
    if p.suffix.lower() != ".xml" and not p.exists():
        raise SceneError(f"unknown scene {str(source)!r}: not a shipped world ({', '.join(WORLD_NAMES)}) "
                         "and not an existing XML file")
    if not p.is_file():
        raise SceneError(f"scene file not found: {p}")
    p = p.resolve()
    shipped = p.parent.name == p.stem and p.stem in WORLD_NAMES and p.parent.parent == SHIPPED_DIR.resolve()
    return p, shipped


class XmlInfo:
    """What a pre-parse of a Mitsuba XML found (no Mitsuba needed)."""

    def __init__(self, path: Path, text: str, root: ET.Element):
        self.path = path
        self.text = text
        self.root = root
        #: declared ``<default name value>`` parameters (name -> string)
        self.defaults = {d.get("name"): d.get("value") for d in root.iter("default") if d.get("name")}
        #: names used as ``$name`` anywhere in the file (only these may be passed to Mitsuba)
        self.referenced = set(re.findall(r"\$([A-Za-z_][A-Za-z0-9_]*)", text))
        self.has_sensor = any(c.tag == "sensor" for c in root)
        m = _UP_TAG.search(text)
        self.up_tag = m.group(1) if m else None

    def line_of(self, needle: str) -> int | None:
        i = self.text.find(needle)
        return None if i < 0 else self.text.count("\n", 0, i) + 1

    def substitute(self, value: str, params: dict) -> str:
        """Textual ``$name`` substitution (longest names first), as Mitsuba does."""
        vals = dict(self.defaults)
        vals.update({k: str(v) for k, v in params.items()})
        for k in sorted(vals, key=len, reverse=True):
            value = value.replace("$" + k, str(vals[k]))
        return value

    def referenced_files(self, params: dict) -> list[tuple[str, Path, str]]:
        """``(raw value, resolved path, element description)`` for every ``filename`` attribute."""
        out = []
        parents = {c: p for p in self.root.iter() for c in p}
        for el in self.root.iter():
            if el.get("name") == "filename" and el.get("value") is not None:
                raw = el.get("value")
                owner = parents.get(el)
                what = f"<{owner.tag} type=\"{owner.get('type')}\">" if owner is not None else "<scene>"
                out.append((raw, self._resolve(self.substitute(raw, params)), what))
            elif el.tag == "include" and el.get("filename"):
                raw = el.get("filename")
                out.append((raw, self._resolve(self.substitute(raw, params)), "<include>"))
        return out

    def _resolve(self, value: str) -> Path:
        p = Path(value)
        return p if p.is_absolute() else (self.path.parent / p)


def parse_scene_xml(path) -> XmlInfo:
    """Read and pre-parse a Mitsuba XML; malformed XML or a root other than ``<scene>`` raise SceneError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise SceneError(f"{path}: cannot read scene file ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise SceneError(f"{path}: not a UTF-8 text file ({e.reason})") from None
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        line, col = e.position
        raise SceneError(f"{path}:{line}: malformed XML (line {line}, column {col}): {e}") from None
    if root.tag != "scene":
        raise SceneError(f"{path}: root element is <{root.tag}>, expected <scene>")
    return XmlInfo(path, text, root)


def _np44(T) -> np.ndarray:
    a = np.array(T.matrix if hasattr(T, "matrix") else T, dtype=np.float64)
    return a.reshape(4, 4) if a.size == 16 else a[..., 0].reshape(4, 4)


def _scalar(x) -> float:
    return float(np.array(x, dtype=np.float64).reshape(-1)[0])


class SceneHandle:
    """A loaded scene: the ``mi.Scene`` plus our frame conventions, the XML's own camera and the sun.

    Attributes
    ----------
    scene : mitsuba.Scene, loaded once (renderers pass their own sensor/integrator to ``mi.render``)
    name : str; xml_path : pathlib.Path; shipped : bool
    up_axis : ``'z'`` or ``'y'``; T_scene_world : (4,4) float64, our Z-up world -> scene frame
    xml_camera : :class:`bslam.camera.Camera` of the image the XML's sensor renders (or None): every intrinsic it
        carries - ``fov`` along its ``fov_axis``, ``principal_point_offset_x/y``, the film size and crop window
        (a crop renders ``crop_width x crop_height`` pixels; the principal point moves by ``-crop_offset``)
    xml_sensor : dict of the XML sensor's raw settings (``film_size``, ``crop_size``, ``crop_offset``, ``fov_axis``,
        ``x_fov_deg``, ``principal_point_offset``, ``near_clip``, ``far_clip``), or None
    xml_T_world_cam : (4,4) CV camera pose in our world from the XML's sensor (or None)
    sun : :class:`bslam.scenes.sun.Sun` placed by ``sun=`` (or the shipped worlds' ``$sun_*`` defaults), or None
    sun_direction_world : (3,) unit vector towards the sun in our world, or None: from ``$sun_*`` parameters, else
        from the first ``directional`` emitter (written with ``direction`` or with ``to_world``, as the
        mitsuba-blender add-on writes a sun lamp)
    params : dict of the parameters passed to Mitsuba; declared : dict of the XML's defaults
    load_time_s : float, wall time of ``mi.load_file``
    addon : None, or (an XML the mitsuba-blender add-on wrote, :mod:`bslam.scenes.addon`) a dict: ``marks`` (what
        told it apart), ``fixes`` (:class:`~bslam.scenes.addon.AddonFix` list, each logged on one line),
        ``applied`` (False with ``addon_fixes=False``: the XML loaded as written), ``notes`` (what was kept as written)
    """

    def __init__(self, source, *, up_axis=None, params=None, sun=None, ignore_unknown_params: bool = False,
                 texture_filter=None, addon_fixes: bool = True):
        from bslam.backend import is_jit_variant, mitsuba

        self.xml_path, self.shipped = resolve_source(source)
        info = parse_scene_xml(self.xml_path)
        self._info = info
        self.name = self.xml_path.stem
        self.declared = dict(info.defaults)
        params = dict(params or {})
        unknown = sorted(k for k in params if k not in info.referenced)
        if unknown:
            if not ignore_unknown_params:
                raise SceneError(
                    f"{self.xml_path}: parameter(s) {unknown} are not used by the XML "
                    f"(it uses: {sorted(info.referenced) or 'none'}); Mitsuba would reject them")
            params = {k: v for k, v in params.items() if k in info.referenced}
        self._meta = self._read_meta()
        sun = as_sun(sun)
        has_sun_params = {"sun_azimuth", "sun_elevation"} <= (info.referenced & set(info.defaults))
        has_directional = any(em.get("type") == "directional" for em in info.root.iter("emitter"))
        if sun is not None:
            if not has_sun_params and not has_directional:
                raise SceneError(f"{self.xml_path}: sun= needs an XML declaring $sun_azimuth and $sun_elevation "
                                 "(the shipped worlds do) or a directional emitter (a Blender sun lamp)")
            if has_sun_params:
                params.update(sun.params())
        if has_sun_params:
            try:
                self.sun = Sun(float(info.substitute("$sun_azimuth", params)),
                               float(info.substitute("$sun_elevation", params)))
            except (ValueError, BslamError) as e:
                raise SceneError(f"{self.xml_path}: sun parameters are not numbers ({e})") from None
        else:
            self.sun = None
        self.params = params
        # pre-check files so the error names the XML and the missing path
        for raw, p, what in info.referenced_files(params):
            if not p.is_file():
                line = info.line_of(raw)
                where = f"{self.xml_path}:{line}" if line else f"{self.xml_path}"
                raise SceneError(f"{where}: missing file {raw!r} (resolved to {p}) referenced by {what}")
        mi = mitsuba()
        text = self._addon_text(info, params, addon_fixes, is_jit_variant(mi.variant()))
        self.texture_filter = _choose_texture_filter(texture_filter, mi.variant())
        mip_text = _mipmapped_xml(info, text) if self.texture_filter == "mipmap" else None
        if self.texture_filter == "mipmap" and mip_text is None:
            self.texture_filter = "bitmap"  # nothing to filter, or a bitmap option bslam_bitmap lacks
        t0 = time.perf_counter()
        try:
            str_params = {k: str(v) for k, v in params.items()}
            if mip_text is not None:
                from bslam.scenes import mipmap

                mipmap.register()
                self.scene = _load_string_at(mi, mip_text, self.xml_path.parent, str_params)
            elif text != info.text:
                self.scene = _load_string_at(mi, text, self.xml_path.parent, str_params)
            else:
                self.scene = mi.load_file(str(self.xml_path), **str_params)
        except Exception as e:  # Mitsuba raises RuntimeError/ValueError with its own text
            msg = str(e).strip().splitlines()
            detail = " | ".join(s.strip() for s in msg if s.strip())[:2000]
            raise SceneError(f"{self.xml_path}: Mitsuba could not load the scene: {detail}") from None
        self.load_time_s = time.perf_counter() - t0
        self._sensor_to_world = None
        self.xml_camera = None
        self.xml_sensor = None
        if info.has_sensor and len(self.scene.sensors()) > 0:
            self._read_sensor(self.scene.sensors()[0])
        self.up_axis = self._choose_up(up_axis, info)
        self.T_scene_world = np.eye(4) if self.up_axis == "z" else geo.T_YUP_FROM_ZUP.copy()
        self.xml_T_world_cam = None
        if self._sensor_to_world is not None:
            self.xml_T_world_cam = geo.validate_poses(
                geo.invert(self.T_scene_world) @ geo.cv_from_mitsuba(self._sensor_to_world), "xml sensor")[0]
        if self.sun is not None:
            # $sun_* rotate about the scene's own z axis: the direction is in scene axes
            self.sun_direction_world = self.T_scene_world[:3, :3].T @ self.sun.direction_world
        else:
            if sun is not None:  # no $sun_* parameters: turn the (first) directional emitter, our world's sun
                ems = self.directional_emitters()
                if not ems:
                    raise SceneError(f"{self.xml_path}: sun= found no directional emitter in the loaded scene")
                _aim_directional(ems[0], self.T_scene_world[:3, :3] @ sun.direction_world)
                self.sun = sun
            self.sun_direction_world = self._directional_sun()

    # ------------------------------------------------------------------ helpers
    def _addon_text(self, info: XmlInfo, params: dict, apply: bool, jit: bool) -> str:
        """The XML text to load: with the add-on's conversion errors corrected (one log line each) when the file
        is an add-on export and ``apply`` (registers :mod:`bslam.scenes.principled` where a fix needs it; ``jit``:
        the variant runs Python plugins traced); sets ``self.addon``."""
        from bslam.scenes import addon

        self.addon = None
        marks = addon.detect_addon(info)
        if marks is None:
            return info.text
        fixes, notes = addon.addon_fixes(info, params, blender_principled=jit)
        if apply and any(f.new == addon.BLENDER_PRINCIPLED for f in fixes):
            from bslam.scenes import principled

            principled.register()
        self.addon = {"marks": marks, "fixes": fixes, "notes": notes, "applied": bool(apply and fixes)}
        how = ("correcting" if apply else "NOT correcting (addon_fixes=False / --as-written)")
        _log.warning("%s: written by the mitsuba-blender add-on (%s); %s %d conversion error(s)", self.xml_path,
                     "; ".join(marks["addon"]), how, len(fixes))
        for f in fixes:
            _log.warning("%s: %s%s", self.xml_path, "" if apply else "kept: ", f.message())
        for n in notes:
            _log.warning("%s: %s", self.xml_path, n)
        return addon.apply_fixes(info.text, fixes) if apply else info.text

    def _read_meta(self) -> dict | None:
        p = self.xml_path.with_suffix(".json")
        if not p.is_file():
            return None
        try:
            d = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        return d if isinstance(d, dict) and d.get("format") == FORMAT else None

    def _read_sensor(self, sensor) -> None:
        import mitsuba as mi

        p = mi.traverse(sensor)
        if "to_world" not in p:
            return
        T = _np44(p["to_world"])
        R = T[:3, :3]
        s = np.linalg.norm(R, axis=0)
        if np.any(s < 1e-12):
            raise SceneError(f"{self.xml_path}: sensor to_world is degenerate")
        U, _, Vt = np.linalg.svd(R / s)
        if np.linalg.det(U @ Vt) < 0:
            raise SceneError(f"{self.xml_path}: sensor to_world is mirrored (det < 0); the image would be flipped")
        T = T.copy()
        T[:3, :3] = U @ Vt
        self._sensor_to_world = T
        if "x_fov" in p:
            # Mitsuba's x_fov already converts fov along fov_axis (y, diagonal, smaller, larger) to x
            film = sensor.film()
            W, H = (int(v) for v in film.size())
            cw, ch = (int(v) for v in film.crop_size())
            ox, oy = (int(v) for v in film.crop_offset())
            fov = _scalar(p["x_fov"])
            f = W / 2.0 / math.tan(math.radians(fov) / 2.0)
            ppx = _scalar(p["principal_point_offset_x"]) if "principal_point_offset_x" in p else 0.0
            ppy = _scalar(p["principal_point_offset_y"]) if "principal_point_offset_y" in p else 0.0
            # principal point of the full film (cx = W/2 - ppx W), then in the crop window's pixel coordinates
            self.xml_camera = Camera(cw, ch, f, f, W / 2.0 - ppx * W - ox, H / 2.0 - ppy * H - oy)
            self.xml_sensor = {
                "film_size": [W, H], "crop_size": [cw, ch], "crop_offset": [ox, oy],
                "fov_axis": self._xml_fov_axis(), "x_fov_deg": fov, "principal_point_offset": [ppx, ppy],
                "near_clip": _scalar(p["near_clip"]) if "near_clip" in p else 0.01,
                "far_clip": _scalar(p["far_clip"]) if "far_clip" in p else 1.0e4,
            }

    def _xml_fov_axis(self) -> str:
        """``fov_axis`` of the XML's first sensor (Mitsuba's default ``'x'``)."""
        for s in self._info.root.iter("sensor"):
            for c in s:
                if c.get("name") == "fov_axis" and c.get("value") is not None:
                    return self._info.substitute(c.get("value"), self.params).strip().lower()
            break
        return "x"

    def _choose_up(self, up_axis, info: XmlInfo) -> str:
        if up_axis is not None:
            if up_axis not in ("z", "y"):
                raise InputError(f"up_axis must be 'z' or 'y', got {up_axis!r}")
            return up_axis
        if self.shipped:
            return "z"
        if info.up_tag:
            return info.up_tag
        if self._meta and self._meta.get("up_axis") in ("z", "y"):
            return self._meta["up_axis"]
        if self._sensor_to_world is not None:
            up = self._sensor_to_world[:3, 1]
            return "y" if abs(up[1]) >= abs(up[2]) else "z"
        return "z"

    def directional_emitters(self) -> list:
        """The scene's ``directional`` emitters (Mitsuba objects), in load order."""
        return [e for e in self.scene.emitters() if _is_directional(e)]

    def _directional_sun(self):
        """Towards-the-sun direction (our world) of the first ``directional`` emitter, or None.

        Asked from the loaded emitter, so both ways of writing it work: a ``direction`` vector, or a
        ``to_world`` transform (light travels along its local +Z), as the mitsuba-blender add-on writes a sun lamp.
        """
        ems = self.directional_emitters()
        if not ems:
            return None
        d = _towards_light(ems[0])
        n = np.linalg.norm(d)
        if not np.isfinite(n) or n < 1e-12:
            return None
        return self.T_scene_world[:3, :3].T @ (d / n)

    # ------------------------------------------------------------------ API
    @property
    def has_default_trajectory(self) -> bool:
        return bool(self._meta and "trajectory" in self._meta)

    def default_trajectory(self, fps: float = 25.0, **changes):
        """The world's default camera :class:`~bslam.trajectory.Trajectory` (our world frame, CV poses).

        ``changes`` replace entries of the world's trajectory spec (e.g. ``speed_mps``); a key the spec
        does not have raises :class:`~bslam.errors.InputError` naming the keys it has.
        """
        if not self.has_default_trajectory:
            raise SceneError(f"{self.xml_path}: no default trajectory (only shipped worlds, or XMLs with a "
                             f"'{FORMAT}' sidecar {self.xml_path.with_suffix('.json').name}, have one); "
                             "pass a trajectory (TUM file or Blender camera export; `bslam render --trajectory FILE`)")
        spec = dict(self._meta["trajectory"])
        unknown = sorted(set(changes) - (set(spec) - {"kind"}))
        if unknown:
            raise InputError(f"{self.name}: default trajectory: unknown setting(s) {unknown}; "
                             f"it has {sorted(set(spec) - {'kind'})}")
        spec.update(changes)
        return world_trajectory(spec, fps=fps, name=f"{self.name}_default")

    def still_trajectory(self, frames: int = 1, fps: float = 25.0):
        """The XML sensor's camera held still: ``frames`` poses ``xml_T_world_cam`` at ``t = k / fps``."""
        from bslam.trajectory import Trajectory

        if self.xml_T_world_cam is None:
            raise SceneError(f"{self.xml_path}: no trajectory: the XML has no sensor and no default trajectory; "
                             "pass a trajectory (TUM file or Blender camera export; `bslam render --trajectory FILE`)")
        if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
            raise InputError(f"still_trajectory: frames must be a positive integer, got {frames!r}")
        if not (fps > 0 and math.isfinite(fps)):
            raise InputError(f"still_trajectory: fps must be positive, got {fps!r}")
        T = np.broadcast_to(self.xml_T_world_cam, (int(frames), 4, 4))
        return Trajectory(np.arange(int(frames)) / float(fps), T, name=f"{self.name}_camera",
                          meta={"source": str(self.xml_path), "still": True})

    def sensor_to_world(self, T_world_cam) -> np.ndarray:
        """Mitsuba sensor ``to_world`` (scene frame) for CV poses in our world: ``T_scene_world @ T @ diag(-1,-1,1,1)``."""
        return self.T_scene_world @ geo.mitsuba_from_cv(geo.validate_poses(T_world_cam, "T_world_cam"))

    def bounds_world(self) -> np.ndarray:
        """``(2,3)`` axis-aligned bounds of the scene in our world frame [m]."""
        bb = self.scene.bbox()
        lo = np.array([_scalar(v) for v in bb.min])
        hi = np.array([_scalar(v) for v in bb.max])
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        cw = geo.transform_points(geo.invert(self.T_scene_world), corners)
        return np.stack([cw.min(axis=0), cw.max(axis=0)])

    def files(self) -> list[Path]:
        """The XML and every file it references (resolved, existing)."""
        seen, out = set(), [self.xml_path]
        for _, p, _ in self._info.referenced_files(self.params):
            rp = p.resolve()
            if rp not in seen:
                seen.add(rp)
                out.append(rp)
        return out

    def info(self) -> dict:
        """Summary: name, path, up-axis, bounds, shapes/emitters, file sizes, parameters, trajectory length."""
        files = self.files()
        d = {
            "name": self.name,
            "xml_path": str(self.xml_path),
            "shipped": self.shipped,
            "up_axis": self.up_axis,
            "bounds_world_m": self.bounds_world().round(4).tolist(),
            "n_shapes": len(self.scene.shapes()),
            "n_emitters": len(self.scene.emitters()),
            "n_files": len(files),
            "size_bytes": int(sum(p.stat().st_size for p in files)),
            "load_time_s": round(self.load_time_s, 4),
            "declared_params": dict(self.declared),
            "params": {k: str(v) for k, v in self.params.items()},
            "sun": None if self.sun is None else {"azimuth_deg": self.sun.azimuth_deg,
                                                  "elevation_deg": self.sun.elevation_deg},
            "xml_camera": None if self.xml_camera is None else self.xml_camera.to_dict(),
            "texture_filter": self.texture_filter,
            "mitsuba_blender_addon": None if self.addon is None else {
                "applied": self.addon["applied"], "fixes": [f.message() for f in self.addon["fixes"]],
                "notes": list(self.addon["notes"])},
        }
        if self.has_default_trajectory:
            tr = self.default_trajectory()
            d["trajectory"] = {"frames_25fps": len(tr), "duration_s": round(tr.duration_s, 3),
                               "length_m": round(tr.path_length_m(), 3)}
        return d

    def __repr__(self) -> str:
        return f"SceneHandle({self.name!r}, up_axis={self.up_axis!r}, xml={str(self.xml_path)!r})"


def _is_directional(emitter) -> bool:
    import mitsuba as mi

    return (mi.has_flag(emitter.flags(), mi.EmitterFlags.DeltaDirection)
            and mi.has_flag(emitter.flags(), mi.EmitterFlags.Infinite))


def _towards_light(emitter) -> np.ndarray:
    """(3,) direction towards a directional emitter, scene frame (its sampled direction from the origin)."""
    import drjit as dr
    import mitsuba as mi

    ds, _ = emitter.sample_direction(dr.zeros(mi.Interaction3f), mi.Point2f(0.5, 0.5))
    return np.array([_scalar(v) for v in ds.d], dtype=np.float64)


def _aim_directional(emitter, towards_scene) -> None:
    """Turn a ``directional`` emitter so its light comes from ``towards_scene`` (3,) (scene frame)."""
    import mitsuba as mi

    d = -np.asarray(towards_scene, dtype=np.float64)  # travel direction = the emitter's local +Z
    up = [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [1.0, 0.0, 0.0]
    p = mi.traverse(emitter)
    p["to_world"] = mi.ScalarTransform4f().look_at(origin=[0.0, 0.0, 0.0], target=d.tolist(), up=up)
    p.update()


def sun_placement(source) -> str | None:
    """How a sun placement (``sun=``) can be applied to a world or XML, from the XML text alone (no Mitsuba).

    ``'params'`` when it declares ``$sun_azimuth`` and ``$sun_elevation`` (the shipped worlds), else
    ``'directional'`` when it has a ``directional`` emitter (its direction is replaced), else ``None``.
    """
    info = parse_scene_xml(resolve_source(source)[0])
    if {"sun_azimuth", "sun_elevation"} <= (info.referenced & set(info.defaults)):
        return "params"
    if any(em.get("type") == "directional" for em in info.root.iter("emitter")):
        return "directional"
    return None


def xml_render_request(source, params=None, addon_fixes: bool = True) -> dict:
    """What the XML's own integrator and film ask for, from the XML text alone (no Mitsuba).

    Returns ``{"integrator": type or None, "max_depth": int or None (-1 = unlimited; Mitsuba's default 6 for a
    ``path`` integrator without one; for an add-on XML with ``addon_fixes`` the corrected value, Cycles' Max
    Bounces + 2), "max_depth_written": the value in the file, "pixel_format": the film's (``'rgb'`` by default) or
    None without a film, "addon": whether the add-on wrote it}``; a shipped world gives all None.
    """
    from bslam.scenes import addon

    path, shipped = resolve_source(source)
    out = {"integrator": None, "max_depth": None, "max_depth_written": None, "pixel_format": None, "addon": False}
    if shipped:
        return out
    info = parse_scene_xml(path)
    params = dict(params or {})
    integ = next((c for c in info.root if c.tag == "integrator"), None)
    if integ is not None:
        out["integrator"] = integ.get("type")
        for c in integ:
            if c.get("name") == "max_depth":
                try:
                    out["max_depth_written"] = out["max_depth"] = int(info.substitute(c.get("value", ""), params))
                except ValueError:
                    pass
        if out["max_depth"] is None and out["integrator"] in ("path", "volpath", "volpathmis"):
            out["max_depth"] = 6  # Mitsuba's default
    if addon.detect_addon(info) is not None:
        out["addon"] = True
        if addon_fixes:
            for f in addon.addon_fixes(info, params)[0]:
                if f.param == "max_depth":
                    out["max_depth"] = int(f.new)
    for s in info.root.iter("sensor"):
        for film in s.iter("film"):
            out["pixel_format"] = "rgb"
            for c in film:
                if c.get("name") == "pixel_format":
                    out["pixel_format"] = info.substitute(c.get("value", "rgb"), params).strip().lower()
        break
    return out


TEXTURE_FILTERS = ("mipmap", "bitmap")
_BITMAP_TYPE = re.compile(r"""(<texture\b[^>]*?\btype\s*=\s*)(["'])bitmap\2""")


def _choose_texture_filter(texture_filter, variant: str) -> str:
    from bslam.backend import is_jit_variant

    if texture_filter is None:
        return "mipmap" if is_jit_variant(variant) else "bitmap"
    if texture_filter not in TEXTURE_FILTERS:
        raise InputError(f"texture_filter must be one of {TEXTURE_FILTERS} or None, got {texture_filter!r}")
    if texture_filter == "mipmap" and not is_jit_variant(variant):
        raise InputError(f"texture_filter='mipmap' needs a JIT variant (llvm/cuda), not {variant}")
    return texture_filter


def _mipmapped_xml(info: XmlInfo, text: str | None = None):
    """The XML text (``text``: the file's after other same-line edits; default ``info.text``) with every ``bitmap``
    texture as ``bslam_bitmap`` (same line numbers), or None when there is none, or when one uses an option or
    image format ``bslam_bitmap`` does not support."""
    from bslam.scenes.mipmap import SUPPORTED_PROPS, SUPPORTED_SUFFIXES

    bitmaps = [el for el in info.root.iter("texture") if el.get("type") == "bitmap"]
    if not bitmaps:
        return None
    for el in bitmaps:
        for child in el:
            if child.get("name") not in SUPPORTED_PROPS:
                return None
            if child.get("name") == "filename" and Path(child.get("value", "")).suffix.lower() not in SUPPORTED_SUFFIXES:
                return None
    text, n = _BITMAP_TYPE.subn(r"\1\2bslam_bitmap\2", info.text if text is None else text)
    return text if n == len(bitmaps) else None


def _load_string_at(mi, text: str, folder: Path, params: dict):
    """``mi.load_string`` with relative paths resolved against ``folder`` (as ``mi.load_file`` does)."""
    fr = mi.file_resolver()
    saved = [str(fr[i]) for i in range(len(fr))]
    fr.prepend(str(folder))
    try:
        return mi.load_string(text, **params)
    finally:
        fr.clear()
        for p in saved:
            fr.append(p)


def load_scene(source, *, up_axis=None, params=None, sun=None, ignore_unknown_params: bool = False,
               texture_filter=None, addon_fixes: bool = True) -> SceneHandle:
    """Load a shipped world (by name) or any Mitsuba 3 XML file once.

    Parameters
    ----------
    source : shipped world name (see :func:`list_scenes`) or path to an XML file
    up_axis : ``'z'`` / ``'y'`` or None for the rule in the module docstring
    params : XML ``$`` parameters (e.g. ``{'spp': 4}``); each must be used (``$name``) by the XML,
        as Mitsuba rejects unused ones, unless ``ignore_unknown_params`` (then those are dropped)
    sun : :class:`~bslam.scenes.sun.Sun`, ``(azimuth_deg, elevation_deg)`` or a dict; sets
        ``$sun_azimuth`` / ``$sun_elevation`` when the XML declares them, else turns its first ``directional``
        emitter (a Blender sun lamp) to that direction (see :func:`bslam.scenes.sun.sun_ahead` for contre-jour)
    texture_filter : ``'mipmap'`` (the default on llvm/cuda variants): every ``bitmap`` texture is loaded as
        the trilinear mip-mapped :mod:`bslam.scenes.mipmap` texture (the file is unchanged; a bitmap option
        or image format it lacks keeps Mitsuba's ``bitmap`` for the whole scene); ``'bitmap'``: as written
        (the default on scalar variants)
    addon_fixes : an XML written by the mitsuba-blender add-on (:func:`bslam.scenes.addon.detect_addon`) has its
        known conversion errors corrected at load (Blender's principled roughness squared twice, ...; each named in
        one log line, the file unchanged); False loads it as written (the lines still name what would change)
    """
    return SceneHandle(source, up_axis=up_axis, params=params, sun=sun, ignore_unknown_params=ignore_unknown_params,
                       texture_filter=texture_filter, addon_fixes=addon_fixes)


def _dir_size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else 0


def list_scenes(scenes_dir=None) -> list[dict]:
    """Shipped worlds (no Mitsuba needed): name, description, paths, sizes, default trajectory length."""
    root = Path(scenes_dir) if scenes_dir is not None else SHIPPED_DIR
    out = []
    for name in WORLD_NAMES:
        xml = root / name / f"{name}.xml"
        meta_p = root / name / f"{name}.json"
        d = {"name": name, "xml_path": str(xml), "built": xml.is_file()}
        if meta_p.is_file():
            meta = json.loads(meta_p.read_text())
            d["description"] = meta.get("description", "")
            tr = world_trajectory(meta["trajectory"])
            d["trajectory"] = {"kind": meta["trajectory"]["kind"], "frames_25fps": len(tr),
                               "duration_s": round(tr.duration_s, 3), "length_m": round(tr.path_length_m(), 3)}
            d["n_triangles"] = int(sum(meta.get("n_triangles", {}).values()))
            textures = [root / "_textures" / f"{m}.png" for m in meta.get("n_triangles", {})]
            textures.append(root / "_textures" / "sky.hdr")
            d["size_bytes_world"] = _dir_size(root / name)
            d["size_bytes_textures"] = int(sum(p.stat().st_size for p in textures if p.is_file()))
            d["size_bytes"] = d["size_bytes_world"] + d["size_bytes_textures"]
        out.append(d)
    return out
