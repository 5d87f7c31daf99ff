"""Trajectory files: TUM (``t tx ty tz qx qy qz qw``, camera-to-world) and Blender camera exports.

The Blender export is the JSON written by ``scripts/blender_export_camera.py`` (run inside
Blender), with per-frame ``matrix_world`` (row-major 4x4, Blender camera axes: looks down -Z,
+Y up), the scene's fps and frame range, lens and sensor size::

    {"format": "bslam-blender-camera", "version": 1, "fps": 25.0, "frame_start": 1,
     "lens_mm": 50.0, "sensor_width_mm": 36.0, "sensor_height_mm": 24.0, "sensor_fit": "AUTO",
     "resolution_x": 640, "resolution_y": 480, "shift_x": 0.0, "shift_y": 0.0,
     "frames": [{"frame": 1, "matrix_world": [[...], [...], [...], [...]]}, ...]}

:func:`read_trajectory` reads either, told apart by content (a JSON object vs. lines of numbers): it is the
one reader every command that takes a trajectory file uses.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.errors import FileFormatError, InputError, PoseError, TimestampError
from bslam.fsutil import atomic_write_text
from bslam.trajectory.core import Trajectory

__all__ = ["read_tum", "write_tum", "format_tum", "read_blender_camera_json", "BlenderCamera", "read_trajectory",
           "trajectory_format"]


def format_tum(traj: Trajectory, precision: int = 9) -> str:
    """TUM text for a trajectory: one line ``t tx ty tz qx qy qz qw`` per pose."""
    t_xyz, q = geo.translation_quat_xyzw_from_poses(traj.T_world_cam)
    lines = []
    fmt = f"{{:.{precision}f}}"
    for i in range(len(traj)):
        vals = [traj.t_s[i], *t_xyz[i], *q[i]]
        lines.append(" ".join(fmt.format(v) for v in vals))
    return "\n".join(lines) + "\n"


def write_tum(path, traj: Trajectory, precision: int = 9) -> Path:
    """Write ``traj`` as a TUM file atomically (``#`` header comment, then one pose per line)."""
    header = "# timestamp tx ty tz qx qy qz qw (camera-to-world, CV camera axes)\n"
    return atomic_write_text(path, header + format_tum(traj, precision))


def read_tum(path, name: str | None = None) -> Trajectory:
    """Read a TUM trajectory file.

    Lines starting with ``#`` and blank lines are skipped; values may be separated by spaces,
    tabs or commas. Raises :class:`FileFormatError` naming the file and line for malformed lines,
    non-finite values or zero quaternions, and for unsorted timestamps.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise FileFormatError(f"cannot read TUM file: {e.strerror}", path) from e
    ts, ps, qs = [], [], []
    lines_no = []
    for ln, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise FileFormatError(
                f"expected 8 values 't tx ty tz qx qy qz qw', got {len(parts)}", path, ln
            )
        try:
            vals = [float(v) for v in parts]
        except ValueError as e:
            raise FileFormatError(f"not a number: {e}", path, ln) from None
        if not all(math.isfinite(v) for v in vals):
            raise FileFormatError("non-finite value (nan/inf)", path, ln)
        q = vals[4:]
        if math.sqrt(sum(v * v for v in q)) < 1e-9:
            raise FileFormatError("zero quaternion", path, ln)
        ts.append(vals[0])
        ps.append(vals[1:4])
        qs.append(q)
        lines_no.append(ln)
    if not ts:
        raise FileFormatError("no poses in file", path)
    t = np.array(ts)
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0)) + 1
        raise FileFormatError(
            f"timestamps must be strictly increasing: {float(t[i])!r} after {float(t[i - 1])!r}", path, lines_no[i]
        )
    T = geo.poses_from_translation_quat_xyzw(np.array(ps), np.array(qs))
    return Trajectory(t, T, name=name if name is not None else path.stem)


class BlenderCamera:
    """Camera intrinsics from a Blender export: lens, sensor and render resolution.

    ``fx_px`` follows Blender's sensor fit: with ``AUTO`` the larger image dimension spans the
    sensor width; ``HORIZONTAL`` uses the width, ``VERTICAL`` the sensor height over the image height.
    """

    def __init__(self, d: dict, path=None):
        def get(key, default=None):
            if key in d:
                return d[key]
            if default is None:
                raise FileFormatError(f"missing field {key!r}", path)
            return default

        self.lens_mm = float(get("lens_mm", 50.0))
        self.sensor_width_mm = float(get("sensor_width_mm", 36.0))
        self.sensor_height_mm = float(get("sensor_height_mm", 24.0))
        self.sensor_fit = str(get("sensor_fit", "AUTO")).upper()
        self.width = int(get("resolution_x", 640))
        self.height = int(get("resolution_y", 480))
        self.shift_x = float(get("shift_x", 0.0))
        self.shift_y = float(get("shift_y", 0.0))
        if self.sensor_fit not in ("AUTO", "HORIZONTAL", "VERTICAL"):
            raise FileFormatError(f"sensor_fit must be AUTO/HORIZONTAL/VERTICAL, got {self.sensor_fit!r}", path)
        #: the first sun lamp (version 2 exports): ``towards_world`` (3,) unit vector (our Z-up world is Blender's),
        #: ``strength`` [W/m^2], ``color``, ``angle_deg`` (apparent diameter); None when absent
        self.sun = _blender_sun(d.get("sun"), path)
        #: the scene's colour management (``view_transform``, ``look``, ``exposure``, ``gamma``); None when absent
        self.view = _blender_view(d.get("view"), path)

    @property
    def fx_px(self) -> float:
        if self.sensor_fit == "VERTICAL":
            return self.lens_mm / self.sensor_height_mm * self.height
        if self.sensor_fit == "HORIZONTAL" or self.width >= self.height:
            return self.lens_mm / self.sensor_width_mm * self.width
        return self.lens_mm / self.sensor_width_mm * self.height

    @property
    def cx_px(self) -> float:
        """Principal point x in continuous pixel coordinates (pixel centres at i + 0.5)."""
        return self.width / 2.0 - self.shift_x * max(self.width, self.height)

    @property
    def cy_px(self) -> float:
        return self.height / 2.0 + self.shift_y * max(self.width, self.height)

    def camera(self) -> Camera:
        """The pinhole :class:`~bslam.camera.Camera` of this export (square pixels, lens shift as principal point)."""
        return Camera(self.width, self.height, self.fx_px, self.fx_px, self.cx_px, self.cy_px)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("lens_mm", "sensor_width_mm", "sensor_height_mm", "sensor_fit",
                                              "width", "height", "shift_x", "shift_y")}


def _blender_sun(d, path):
    if d is None:
        return None
    if not isinstance(d, dict):
        raise FileFormatError(f"field 'sun' must be an object or null, got {type(d).__name__}", path)
    try:
        v = np.array(d["towards_world"], dtype=np.float64).reshape(3)
        angle = float(d.get("angle_deg", 0.0))
        strength = float(d.get("strength", 0.0))
    except (KeyError, TypeError, ValueError) as e:
        raise FileFormatError(f"field 'sun': needs 'towards_world' (3 numbers), numeric 'angle_deg' and 'strength' "
                              f"({e})", path) from None
    n = float(np.linalg.norm(v))
    if not np.all(np.isfinite(v)) or n < 1e-9:
        raise FileFormatError(f"sun.towards_world must be a finite non-zero vector, got {d['towards_world']!r}", path)
    if not (math.isfinite(angle) and 0.0 <= angle <= 180.0):
        raise FileFormatError(f"sun.angle_deg must be in [0, 180], got {angle!r}", path)
    if not (math.isfinite(strength) and strength >= 0):
        raise FileFormatError(f"sun.strength must be >= 0, got {strength!r}", path)
    return {"name": str(d.get("name", "")), "towards_world": (v / n).tolist(), "strength": strength,
            "color": [float(c) for c in d.get("color", [1.0, 1.0, 1.0])], "angle_deg": angle}


def _blender_view(d, path):
    if d is None:
        return None
    if not isinstance(d, dict) or "view_transform" not in d:
        raise FileFormatError("field 'view' must be an object with 'view_transform'", path)
    try:
        return {"view_transform": str(d["view_transform"]), "look": str(d.get("look", "None")),
                "exposure": float(d.get("exposure", 0.0)), "gamma": float(d.get("gamma", 1.0)),
                "display_device": str(d.get("display_device", "sRGB"))}
    except (TypeError, ValueError) as e:
        raise FileFormatError(f"field 'view': exposure and gamma must be numbers ({e})", path) from None


def read_blender_camera_json(path) -> tuple[Trajectory, BlenderCamera]:
    """Read a Blender camera animation export into a CV-convention :class:`Trajectory`.

    Time of frame ``f`` is ``(f - frame_start) / fps``. Scale in ``matrix_world`` (a scaled camera
    object) is removed; shear raises :class:`FileFormatError`.
    """
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except OSError as e:
        raise FileFormatError(f"cannot read: {e.strerror}", path) from e
    except json.JSONDecodeError as e:
        raise FileFormatError(f"invalid JSON: {e.msg}", path, e.lineno) from None
    if not isinstance(d, dict) or d.get("format") != "bslam-blender-camera":
        raise FileFormatError("not a bslam Blender camera export (field 'format' != 'bslam-blender-camera')", path)
    fps = d.get("fps")
    if not isinstance(fps, (int, float)) or not fps > 0:
        raise FileFormatError(f"field 'fps' must be a positive number, got {fps!r}", path)
    frames = d.get("frames")
    if not isinstance(frames, list) or not frames:
        raise FileFormatError("field 'frames' must be a non-empty list", path)
    start = d.get("frame_start", frames[0].get("frame", 0) if isinstance(frames[0], dict) else 0)
    t, Ms = [], []
    for i, fr in enumerate(frames):
        try:
            f = float(fr["frame"])
            M = np.array(fr["matrix_world"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise FileFormatError(f"frames[{i}]: needs 'frame' and a 4x4 'matrix_world' ({e})", path) from None
        if M.shape != (4, 4):
            raise FileFormatError(f"frames[{i}].matrix_world: expected 4x4, got {M.shape}", path)
        if not np.all(np.isfinite(M)):
            raise FileFormatError(f"frames[{i}].matrix_world: non-finite values", path)
        scale = np.linalg.norm(M[:3, :3], axis=0)
        if np.any(scale < 1e-12):
            raise FileFormatError(f"frames[{i}].matrix_world: zero scale", path)
        M = M.copy()
        M[:3, :3] /= scale
        if not geo.is_rotation(M[:3, :3], 1e-5):
            raise FileFormatError(f"frames[{i}].matrix_world: sheared or mirrored rotation", path)
        # re-orthonormalise to float64 precision
        U, _, Vt = np.linalg.svd(M[:3, :3])
        M[:3, :3] = U @ Vt
        t.append((f - float(start)) / float(fps))
        Ms.append(M)
    T_cv = geo.cv_from_blender(np.array(Ms))
    try:
        traj = Trajectory(np.array(t), T_cv, name=path.stem, meta={"source": str(path), "fps": float(fps)})
    except (TimestampError, PoseError, InputError) as e:
        raise FileFormatError(str(e), path) from None
    return traj, BlenderCamera(d, path)


def trajectory_format(path) -> str:
    """``'blender'`` for a JSON document (its first non-blank character is ``{``), else ``'tum'``.

    Detected by content, not by the file name. A missing or unreadable file raises :class:`FileFormatError`.
    """
    path = Path(path)
    try:
        with path.open("r", encoding="utf-8", errors="replace") as f:
            head = f.read(4096)
    except OSError as e:
        raise FileFormatError(f"cannot read trajectory file: {e.strerror}", path) from e
    return "blender" if head.lstrip().startswith("{") else "tum"


def read_trajectory(path, name: str | None = None) -> Trajectory:
    """Read a trajectory file of either format: TUM or the Blender camera JSON of ``scripts/blender_export_camera.py``.

    The format is detected by content (:func:`trajectory_format`). A Blender export's intrinsics are kept in
    ``trajectory.meta['blender_camera']`` (:meth:`BlenderCamera.to_dict`) and ``trajectory.meta['camera']``
    (its :class:`~bslam.camera.Camera`), its sun lamp and colour management (version 2 exports) in
    ``meta['blender_sun']`` and ``meta['blender_view']`` (:attr:`BlenderCamera.sun`, :attr:`BlenderCamera.view`).
    """
    path = Path(path)
    if trajectory_format(path) == "blender":
        traj, cam = read_blender_camera_json(path)
        meta = dict(traj.meta, format="blender", blender_camera=cam.to_dict(), camera=cam.camera())
        if cam.sun is not None:
            meta["blender_sun"] = cam.sun
        if cam.view is not None:
            meta["blender_view"] = cam.view
        return Trajectory(traj.t_s, traj.T_world_cam, name=name if name is not None else traj.name, meta=meta)
    return read_tum(path, name=name)
