"""Read image sequences in every layout bslam writes: its own, TUM-mono (DSO), EuRoC MAV, KITTI odometry.

:func:`open_sequence` finds the layout of a folder (:func:`detect_layout`) and returns a
:class:`~bslam.sequence.Sequence`: frames, times ``t_s`` [s], optional photometric exposure
``exposure_ms``, the pinhole :class:`~bslam.camera.Camera` of the frames it returns and, when the
dataset has it, the ground truth ``T_world_cam`` (CV camera axes) at the frame times. Layouts::

    bslam     SEQ/frames/, SEQ/times.txt, SEQ/camera.json           (bslam.sequence's layout)
    tum-mono  SEQ/images/ or SEQ/images.zip, SEQ/times.txt, SEQ/camera.txt,
              optional pcalib.txt, vignette.png, ground_truth.tum or groundtruth.txt (TUM)
    euroc     SEQ/mav0/cam0/data.csv + data/, SEQ/mav0/cam0/sensor.yaml,
              optional SEQ/mav0/state_groundtruth_estimate0/data.csv   (SEQ may also be mav0/)
    kitti     SEQ/image_0/, SEQ/times.txt, SEQ/calib.txt, optional ../../poses/<name>.txt
              (SEQ is sequences/<name>/, or the dataset root holding exactly one sequence)

Conventions converted here, once:

* Pixel centres. bslam's :class:`~bslam.camera.Camera` has pixel (0,0)'s centre at (0.5, 0.5).
  DSO's absolute values, EuRoC's ``intrinsics`` and KITTI's ``P0`` put it at (0,0):
  ``cx = value + 0.5`` (:func:`camera_from_cv`). DSO's relative values (``cx < 1 and cy < 1``)
  are fractions of the image size in bslam's own convention: ``cx = value * W``.
* Lens models. DSO ``camera.txt`` line 1 ``Pinhole fx fy cx cy 0``, ``RadTan fx fy cx cy k1 k2 p1 p2``
  (OpenCV's radial-tangential), ``FOV fx fy cx cy omega`` (Devernay-Faugeras: distorted radius
  ``r_d = atan(2 r tan(omega/2)) / omega``; five bare numbers are FOV too, as in DSO),
  ``EquiDistant``/``KannalaBrandt fx fy cx cy k1 k2 k3 k4`` (OpenCV's fisheye). EuRoC:
  ``radial-tangential`` or ``equidistant``. Frames of a distorted camera are undistorted (OpenCV
  remap, bilinear; pixels that fall outside the image are 0) onto the pinhole camera DSO's lines 3-4
  ask for: ``none`` (the lens' pinhole part at the output size), ``crop`` (the largest view with
  only valid pixels), ``full`` (the whole image), or ``fx fy cx cy 0`` relative to the output size.
  EuRoC frames and bslam's own frames rendered through a lens (``camera.json`` ``model``) are
  undistorted with ``crop`` at their size (what the ``camera.txt`` bslam writes for a lens says).
  All-zero coefficients are a pinhole camera. Lens formulas: :mod:`bslam.camera` (radtan,
  equidistant) and :class:`FovLens` (FOV, which :class:`~bslam.camera.Camera` has no model for).
* Photometric calibration (tum-mono, bslam): ``pcalib.txt`` and ``vignette.png`` are used when present;
  the vignette is moved onto the undistorted grid with the frames' map (:meth:`DatasetSequence.rectify`).
* Time. EuRoC nanosecond stamps -> ``t_ns / 1e9`` s; KITTI and TUM are seconds already.
* Ground truth (``T_world_cam``, camera-to-world). TUM files (``ground_truth.tum``, ``groundtruth.txt``) are
  camera-to-world already and are read as given: their world is the file's own (bslam's exports write bslam's
  Z-up world; a foreign file's world is whatever its source used, not levelled or checked here). EuRoC gives the
  body's pose in its ground-truth frame (``p_RS_R``, ``q_RS`` w-first), kept as given (bslam takes its z as up
  and does not check it), ``T_world_cam = T_world_body @ T_BS`` with ``T_BS`` of ``cam0/sensor.yaml``. KITTI
  poses are camera 0 in the first camera's frame (y down, z forward); they are levelled into bslam's Z-up world
  once, here: ``T_world_cam = KITTI_T_WORLD_CAM0 @ T_cam0_cam`` (first camera at the origin looking along +X,
  its up along +Z; level as far as KITTI's camera is mounted level). A ground truth sampled at other times than
  the frames is interpolated (linear position, slerp) at the frame times that lie between two samples at most
  :data:`MAX_GT_GAP_S` apart; ``Sequence.ground_truth`` then holds only those frames.
"""

from __future__ import annotations

import dataclasses
import math
import re
import zipfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.errors import FileFormatError, InputError
from bslam.sequence import FRAMES_DIR, Sequence, decode_image, read_png, read_times
from bslam.trajectory import Trajectory, read_tum

__all__ = [
    "LAYOUTS",
    "MAX_GT_GAP_S",
    "KITTI_T_WORLD_CAM0",
    "FovLens",
    "lens_is_pinhole",
    "rectified_camera",
    "DatasetSequence",
    "camera_from_cv",
    "parse_dso_camera_txt",
    "parse_euroc_sensor_yaml",
    "undistort_maps",
    "detect_layout",
    "open_sequence",
    "describe_sequence",
]

MAX_GT_GAP_S = 0.1

#: KITTI's first camera (CV axes: x right, y down, z forward; the car's forward camera) in bslam's Z-up world:
#: its forward axis becomes world +X, its left (-x) world +Y, its up (-y) world +Z, its centre the origin. KITTI
#: poses (camera 0 in the first camera's frame) are read as ``KITTI_T_WORLD_CAM0 @ T_cam0_cam``.
KITTI_T_WORLD_CAM0 = np.array([[0.0, 0.0, 1.0, 0.0],
                               [-1.0, 0.0, 0.0, 0.0],
                               [0.0, -1.0, 0.0, 0.0],
                               [0.0, 0.0, 0.0, 1.0]])
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")
LENS_MODELS = ("pinhole", "radtan", "fov", "equidistant")
_N_COEFFS = {"pinhole": 0, "radtan": 4, "fov": 1, "equidistant": 4}


def camera_from_cv(width: int, height: int, fx: float, fy: float, cx_cv: float, cy_cv: float) -> Camera:
    """bslam :class:`Camera` from intrinsics whose pixel (0,0) centre is at (0,0) (OpenCV, DSO, EuRoC, KITTI)."""
    return Camera(int(width), int(height), float(fx), float(fy), float(cx_cv) + 0.5, float(cy_cv) + 0.5)


# ----------------------------------------------------------------------------- lens models

@dataclass(frozen=True)
class FovLens:
    """DSO's FOV (Devernay-Faugeras, "ATAN") lens, which :class:`bslam.camera.Camera` has no model for.

    ``camera`` is the pinhole part (bslam pixel convention), ``omega`` [rad] the field-of-view parameter:
    a direction at normalised radius ``r`` lands at distorted radius ``r_d = atan(2 r tan(omega/2)) / omega``.
    """

    camera: Camera
    omega: float

    def __post_init__(self):
        if not (math.isfinite(self.omega) and 0.0 < self.omega < math.pi):
            raise InputError(f"FOV lens: omega must be in (0, pi) rad, got {self.omega!r}")

    @property
    def width(self) -> int:
        return self.camera.width

    @property
    def height(self) -> int:
        return self.camera.height

    def project(self, p_cam) -> np.ndarray:
        """Continuous pixel coordinates ``(N,2)`` of camera-frame points ``(N,3)`` in front of the camera."""
        p = np.asarray(p_cam, dtype=np.float64).reshape(-1, 3)
        a, b = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        r = np.hypot(a, b)
        t = 2.0 * math.tan(self.omega / 2.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(r > 1e-12, np.arctan(r * t) / (self.omega * np.where(r > 1e-12, r, 1.0)), t / self.omega)
        c = self.camera
        return np.c_[c.fx * a * s + c.cx, c.fy * b * s + c.cy]

    def undistort(self, uv) -> np.ndarray:
        """Normalised undistorted ``(N,2)`` of continuous pixels ``(N,2)``; NaN beyond 90 deg off the axis."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        c = self.camera
        xd = np.c_[(uv[:, 0] - c.cx) / c.fx, (uv[:, 1] - c.cy) / c.fy]
        rd = np.linalg.norm(xd, axis=1)
        t = 2.0 * math.tan(self.omega / 2.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(rd > 1e-12, np.tan(rd * self.omega) / (t * np.where(rd > 1e-12, rd, 1.0)), self.omega / t)
        s = np.where(rd * self.omega < math.pi / 2 - 1e-6, s, np.nan)
        return xd * s[:, None]

    def to_dict(self) -> dict:
        return {**self.camera.to_dict(), "model": "fov", "omega": self.omega}


def lens_is_pinhole(lens) -> bool:
    """No distortion: a pinhole :class:`Camera`, or one whose coefficients are all zero."""
    return isinstance(lens, Camera) and (lens.is_pinhole or not any(lens.distortion))


def _pinhole_part(lens) -> Camera:
    return lens.camera if isinstance(lens, FovLens) else lens.pinhole()


def _undistort_normalized(lens, uv) -> np.ndarray:
    """Normalised undistorted coordinates ``(N,2)`` of continuous stored-image pixels ``(N,2)`` (NaN: none)."""
    if isinstance(lens, FovLens):
        return lens.undistort(uv)
    d = lens.ray_directions(np.asarray(uv, dtype=np.float64).reshape(-1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(d[:, 2:3] > 1e-9, d[:, :2] / d[:, 2:3], np.nan)


def undistort_maps(lens, out: Camera) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps (float32 ``(H_out, W_out)``, stored-image pixels, OpenCV convention) onto ``out``.

    ``lens`` is the stored images' camera (:class:`Camera` with any lens model, or :class:`FovLens`);
    output pixel ``(i, j)`` of the pinhole ``out`` samples the stored image at ``(map_x[j, i], map_y[j, i])``:
    the lens' projection of the ray through that output pixel's centre.
    """
    u, v = np.meshgrid(np.arange(out.width) + 0.5, np.arange(out.height) + 0.5)
    rays = out.unproject(np.stack([u.ravel(), v.ravel()], axis=-1))
    uv = lens.project(rays).reshape(out.height, out.width, 2) - 0.5  # continuous -> OpenCV pixel centres
    return uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32)


def _border_bounds(lens, n: int = 200) -> dict[str, np.ndarray]:
    """Undistorted normalised coordinates of points on the stored image's four edges."""
    W, H = lens.width, lens.height
    xs, ys = np.linspace(0.0, W, n), np.linspace(0.0, H, n)
    e = {
        "left": np.c_[np.zeros(n), ys], "right": np.c_[np.full(n, float(W)), ys],
        "top": np.c_[xs, np.zeros(n)], "bottom": np.c_[xs, np.full(n, float(H))],
    }
    return {k: _undistort_normalized(lens, p) for k, p in e.items()}


def rectified_camera(lens, mode: str, width: int, height: int, source="camera") -> Camera:
    """Pinhole camera of the undistorted frames: ``mode`` ``'none'``, ``'crop'`` or ``'full'`` (see module doc)."""
    if mode == "none":
        c = _pinhole_part(lens)
        sx, sy = width / c.width, height / c.height
        return Camera(width, height, c.fx * sx, c.fy * sy, c.cx * sx, c.cy * sy)
    try:
        b = _border_bounds(lens)
    except InputError as e:  # a lens model that cannot be inverted inside the image
        raise FileFormatError(str(e), source) from None
    if mode == "crop":  # the largest axis-aligned view inside the image (only valid pixels)
        # edge points beyond 90 deg off the axis (NaN) lie infinitely far out: they bound nothing
        with np.errstate(invalid="ignore"):
            x0, x1 = np.nanmax(b["left"][:, 0]), np.nanmin(b["right"][:, 0])
            y0, y1 = np.nanmax(b["top"][:, 1]), np.nanmin(b["bottom"][:, 1])
    elif mode == "full":
        if any(not np.all(np.isfinite(v)) for v in b.values()):
            raise FileFormatError("'full': the lens maps part of the image edge beyond 90 degrees; use 'crop', "
                                  "'none' or an explicit output pinhole", source)
        x0, x1 = min(v[:, 0].min() for v in b.values()), max(v[:, 0].max() for v in b.values())
        y0, y1 = min(v[:, 1].min() for v in b.values()), max(v[:, 1].max() for v in b.values())
    else:
        raise FileFormatError(f"output calibration must be 'none', 'crop', 'full' or 'fx fy cx cy 0', got {mode!r}",
                              source)
    if not (x1 > x0 and y1 > y0):
        raise FileFormatError(f"'{mode}': no valid image region after undistortion", source)
    fx, fy = width / (x1 - x0), height / (y1 - y0)
    return Camera(width, height, fx, fy, -x0 * fx, -y0 * fy)


# ----------------------------------------------------------------------------- DSO camera.txt

_DSO_NAMES = {"pinhole": ("pinhole", 5), "radtan": ("radtan", 8), "fov": ("fov", 5), "equidistant": ("equidistant", 8),
              "kannalabrandt": ("equidistant", 8)}


def _floats(text: str, path, line: int, what: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split()]
    except ValueError:
        raise FileFormatError(f"{what}: not a number in {text.strip()!r}", path, line) from None
    if not all(math.isfinite(v) for v in vals):
        raise FileFormatError(f"{what}: values must be finite", path, line)
    return vals


def _size(text: str, path, line: int) -> tuple[int, int]:
    parts = text.split()
    if len(parts) != 2 or not all(p.isdigit() and int(p) > 0 for p in parts):
        raise FileFormatError(f"expected the image size 'W H' (positive integers), got {text.strip()!r}", path, line)
    return int(parts[0]), int(parts[1])


def parse_dso_camera_txt(path) -> tuple[Camera | FovLens, Camera]:
    """Read DSO's ``camera.txt`` -> ``(lens of the stored images, pinhole camera of the output frames)``.

    Line 1: model and parameters (absolute pixels with pixel (0,0) centred at 0, or relative when
    ``cx < 1 and cy < 1``); line 2: ``W H`` of the stored images; line 3 (optional, default ``none``):
    ``none`` / ``crop`` / ``full`` / relative ``fx fy cx cy 0``; line 4 (optional): output ``W H``.
    """
    path = Path(path)
    try:
        raw = path.read_bytes().decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise FileFormatError(f"cannot read: {getattr(e, 'strerror', None) or e}", path) from e
    lines = [ln.strip() for ln in raw.splitlines()]
    while lines and not lines[-1]:
        lines.pop()
    if len(lines) < 2:
        raise FileFormatError("needs at least 2 lines: the camera model and the image size 'W H'", path)
    first = lines[0].split()
    if first and not re.fullmatch(r"[-+.\deE]+", first[0]):
        key = first[0].lower()
        if key not in _DSO_NAMES:
            raise FileFormatError(f"unknown camera model {first[0]!r} (Pinhole, RadTan, FOV, EquiDistant, "
                                  "KannalaBrandt)", path, 1)
        model, n = _DSO_NAMES[key]
        vals = _floats(" ".join(first[1:]), path, 1, first[0])
    else:
        model, n = "fov", 5  # DSO: five bare numbers are the FOV (ATAN) model
        vals = _floats(lines[0], path, 1, "camera")
    if len(vals) != n:
        raise FileFormatError(f"model {model!r} needs {n} values 'fx fy cx cy ...', got {len(vals)}", path, 1)
    W, H = _size(lines[1], path, 2)
    fx, fy, cx, cy = vals[:4]
    try:
        if cx < 1 and cy < 1:  # relative: fractions of the size, continuous pixel convention
            cam = Camera(W, H, fx * W, fy * H, cx * W, cy * H)
        else:
            cam = camera_from_cv(W, H, fx, fy, cx, cy)
        coeffs = vals[4:]
        if model == "pinhole" or model == "fov" and coeffs[0] == 0.0:
            lens = cam
        elif model == "fov":
            lens = FovLens(cam, coeffs[0])
        else:
            lens = Camera(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, model, tuple(coeffs))
    except InputError as e:
        raise FileFormatError(str(e), path, 1) from None
    mode = lines[2] if len(lines) > 2 and lines[2] else "none"
    Wo, Ho = _size(lines[3], path, 4) if len(lines) > 3 and lines[3] else (W, H)
    if mode in ("none", "crop", "full"):
        out = rectified_camera(lens, mode, Wo, Ho, path)
    else:
        o = _floats(mode, path, 3, "output calibration")
        if len(o) != 5:
            raise FileFormatError(f"line 3 must be none, crop, full or 'fx fy cx cy 0', got {mode!r}", path, 3)
        try:
            out = Camera(Wo, Ho, o[0] * Wo, o[1] * Ho, o[2] * Wo, o[3] * Ho)
        except InputError as e:
            raise FileFormatError(str(e), path, 3) from None
    return lens, out


# ----------------------------------------------------------------------------- EuRoC sensor.yaml

def _yaml_value(text: str):
    text = text.strip()
    if text.startswith("["):
        inner = text.strip("[]").replace("\n", " ")
        return [float(x) for x in inner.split(",") if x.strip()]
    try:
        return float(text)
    except ValueError:
        return text.strip("'\"")


def parse_euroc_sensor_yaml(path) -> dict:
    """The keys of an EuRoC camera ``sensor.yaml`` that bslam needs (a small reader, no YAML library).

    Returns ``{'resolution': [W, H], 'intrinsics': [fu, fv, cu, cv], 'camera_model',
    'distortion_model', 'distortion_coefficients', 'T_BS' (4,4)}``.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise FileFormatError(f"cannot read: {e.strerror}", path) from e
    text = re.sub(r"#[^\n]*", "", text)
    out: dict = {}
    parent = None
    # a key, then a value that may continue over lines until its closing bracket
    for m in re.finditer(r"^(?P<ind>[ \t]*)(?P<key>[A-Za-z_]\w*):[ \t]*(?P<val>\[[^\]]*\]|[^\n]*)", text, re.M):
        key, val, nested = m["key"], m["val"], bool(m["ind"])
        if not nested:
            parent = key
        try:
            v = _yaml_value(val) if val.strip() else None
        except ValueError:
            raise FileFormatError(f"key {key!r}: cannot read the list {val.strip()!r}", path) from None
        if nested and parent == "T_BS" and key == "data":
            out["T_BS_data"] = v
        elif not nested:
            out[key] = v
    for k in ("resolution", "intrinsics"):
        if not isinstance(out.get(k), list):
            raise FileFormatError(f"key {k!r} missing or not a list", path)
    if len(out["resolution"]) != 2 or len(out["intrinsics"]) != 4:
        raise FileFormatError("expected resolution: [W, H] and intrinsics: [fu, fv, cu, cv]", path)
    T = np.eye(4)
    if out.get("T_BS_data") is not None:
        d = out["T_BS_data"]
        if not isinstance(d, list) or len(d) != 16:
            raise FileFormatError("T_BS: data must hold 16 values (4x4, row-major)", path)
        T = np.array(d, dtype=np.float64).reshape(4, 4)
        try:
            T = geo.validate_poses(T, "T_BS", tol=1e-4)[0]
        except InputError as e:
            raise FileFormatError(str(e), path) from None
    out["T_BS"] = T
    return out


def _euroc_lens(path: Path) -> Camera:
    y = parse_euroc_sensor_yaml(path)
    model = str(y.get("camera_model", "pinhole"))
    if model != "pinhole":
        raise FileFormatError(f"camera_model {model!r} is not supported (pinhole)", path)
    W, H = (int(v) for v in y["resolution"])
    dm = str(y.get("distortion_model", "radial-tangential") or "radial-tangential")
    coeffs = y.get("distortion_coefficients") or []
    names = {"radial-tangential": "radtan", "radtan": "radtan", "equidistant": "equidistant", "none": "pinhole"}
    if dm not in names:
        raise FileFormatError(f"distortion_model {dm!r} is not supported ({', '.join(names)})", path)
    m = names[dm]
    try:
        c = camera_from_cv(W, H, *y["intrinsics"])
        return c if m == "pinhole" else Camera(W, H, c.fx, c.fy, c.cx, c.cy, m, tuple(coeffs))
    except InputError as e:
        raise FileFormatError(str(e), path) from None


# ----------------------------------------------------------------------------- the sequence type

@dataclass
class DatasetSequence(Sequence):
    """A sequence read from a dataset layout (see the module docstring).

    ``image_files[k]`` is frame ``k``'s stored image (a member name when ``archive`` is a zip);
    ``lens`` the stored images' camera (:class:`Camera` with a lens model, or :class:`FovLens`) when
    ``load_frame`` undistorts them onto the pinhole ``camera``.
    """

    layout: str = ""
    image_files: list = field(default_factory=list)
    archive: Path | None = None
    lens: Camera | FovLens | None = None
    pcalib_file: Path | None = None
    vignette_file: Path | None = None

    @cached_property
    def _maps(self):
        return undistort_maps(self.lens, self.camera) if self.lens is not None else None

    @property
    def frames_as_stored(self) -> bool:
        return self.lens is None and self.archive is None

    @property
    def stored_size(self) -> tuple[int, int]:
        c = self.lens if self.lens is not None else self.camera
        return c.width, c.height

    def frame_path(self, k: int) -> Path:
        """The file holding frame ``k`` (the zip for an archive)."""
        return self.archive if self.archive is not None else Path(self.image_files[k])

    def _read_stored(self, k: int, gray) -> np.ndarray:
        if self.archive is None:
            return read_png(self.image_files[k], gray=gray)
        name = self.image_files[k]
        try:
            with zipfile.ZipFile(self.archive) as z:
                data = z.read(name)
        except (OSError, KeyError, zipfile.BadZipFile) as e:
            raise FileFormatError(f"cannot read member {name!r}: {e}", self.archive) from None
        return decode_image(data, gray=gray, source=f"{self.archive}:{name}")

    def rectify(self, image) -> np.ndarray:
        """An image on the stored frames' pixel grid moved onto :attr:`camera`'s grid (bilinear)."""
        import cv2

        img = np.asarray(image)
        if self._maps is None:
            return np.array(img)
        border = cv2.BORDER_REPLICATE if img.dtype.kind == "f" else cv2.BORDER_CONSTANT
        return cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=border, borderValue=0)

    def load_frame(self, k: int, gray: bool = True) -> np.ndarray:
        img = self._read_stored(k, gray)
        W, H = self.stored_size
        if img.shape[:2] != (H, W):
            raise FileFormatError(f"image is {img.shape[1]}x{img.shape[0]}, the calibration says {W}x{H}",
                                  self.frame_path(k) if self.archive is None else f"{self.archive}:{self.image_files[k]}")
        return self.rectify(img) if self.lens is not None else img

    @property
    def pcalib_path(self) -> Path | None:
        return self.pcalib_file

    @property
    def vignette_path(self) -> Path | None:
        return self.vignette_file


# ----------------------------------------------------------------------------- ground truth

def _gt_at_frames(gt: Trajectory, t_s: np.ndarray, source) -> Trajectory | None:
    """Ground truth at the frame times (exact when it is sampled there; see the module docstring)."""
    t = np.asarray(t_s, dtype=np.float64)
    if len(gt) == len(t) and np.max(np.abs(gt.t_s - t)) <= 1e-6:
        return Trajectory(t, gt.T_world_cam, name="ground_truth", meta={"source": str(source)})
    g = gt.t_s
    k = np.searchsorted(g, t)
    ok = np.zeros(len(t), bool)
    for i, (ti, ki) in enumerate(zip(t, k)):
        if (ki < len(g) and abs(g[ki] - ti) <= 1e-6) or (ki > 0 and abs(g[ki - 1] - ti) <= 1e-6):
            ok[i] = True  # a sample at the frame time
        elif 0 < ki < len(g):
            ok[i] = g[ki] - g[ki - 1] <= MAX_GT_GAP_S  # between two samples close enough to interpolate
    if not ok.any():
        return None
    tq = t[ok]
    T = gt.at(np.clip(tq, g[0], g[-1]))
    return Trajectory(tq, T, name="ground_truth",
                      meta={"source": str(source), "interpolated_from_n": len(gt), "frames_covered": int(ok.sum())})


def _tum_gt(root: Path, t_s) -> tuple[Trajectory | None, Path | None]:
    for name in ("ground_truth.tum", "groundtruth.txt"):
        p = root / name
        if p.is_file():
            return _gt_at_frames(read_tum(p, name="ground_truth"), t_s, p), p
    return None, None


def _euroc_gt(mav0: Path, t_s, T_BS: np.ndarray) -> tuple[Trajectory | None, Path | None]:
    p = mav0 / "state_groundtruth_estimate0" / "data.csv"
    if not p.is_file():
        return None, None
    rows, ts = [], []
    for ln, raw in enumerate(p.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split(",")
        if len(parts) < 8:
            raise FileFormatError(f"expected 'timestamp_ns, px, py, pz, qw, qx, qy, qz, ...', got {len(parts)} "
                                  "fields", p, ln)
        try:
            ts.append(int(parts[0]))
            rows.append([float(x) for x in parts[1:8]])
        except ValueError:
            raise FileFormatError(f"not a number in {line[:60]!r}", p, ln) from None
    if not rows:
        raise FileFormatError("no poses listed", p)
    a = np.array(rows)
    ns = np.array(ts, dtype=np.int64)
    if np.any(np.diff(ns) <= 0):
        raise FileFormatError("timestamps must be strictly increasing", p)
    try:
        T_wb = geo.poses_from_translation_quat_xyzw(a[:, :3], a[:, [4, 5, 6, 3]])  # EuRoC is w-first
    except InputError as e:
        raise FileFormatError(str(e), p) from None
    traj = Trajectory(ns / 1e9, T_wb @ T_BS, name="ground_truth")
    return _gt_at_frames(traj, t_s, p), p


def _read_kitti_poses(path: Path) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    Ts = []
    for ln, raw in enumerate(path.read_text().splitlines(), start=1):
        if not raw.strip():
            continue
        v = _floats(raw, path, ln, "pose")
        if len(v) != 12:
            raise FileFormatError(f"expected 12 values (3x4 pose, row-major), got {len(v)}", path, ln)
        T = np.eye(4)
        T[:3, :4] = np.array(v).reshape(3, 4)
        R = T[:3, :3]
        if not geo.is_rotation(R, 1e-3):
            raise FileFormatError("rotation part is not a rotation matrix", path, ln)
        T[:3, :3] = Rotation.from_matrix(R).as_matrix()  # KITTI prints ~7 digits: re-orthonormalise
        Ts.append(T)
    if not Ts:
        raise FileFormatError("no poses listed", path)
    return np.array(Ts)


# ----------------------------------------------------------------------------- layouts

def _image_list(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _stored_size(path) -> tuple[int, int]:
    img = read_png(path, gray=False)
    return img.shape[1], img.shape[0]


def _open_bslam(root: Path) -> Sequence:
    seq = Sequence.open(root)
    if lens_is_pinhole(seq.camera):  # (a lens model with all coefficients zero is a pinhole)
        return seq if seq.camera.is_pinhole else dataclasses.replace(seq, camera=seq.camera.pinhole())
    lens = seq.camera  # rendered through a lens: undistorted like the camera.txt bslam writes for it says (crop)
    out = rectified_camera(lens, "crop", lens.width, lens.height, root / "camera.json")
    meta = {**seq.meta, "dataset": {"layout": "bslam", "lens": lens.to_dict()}}
    return DatasetSequence(root, seq.ids, seq.t_s, out, seq.exposure_ms, seq.ground_truth, meta, layout="bslam",
                           image_files=seq.frame_paths(), lens=lens, pcalib_file=seq.pcalib_path,
                           vignette_file=seq.vignette_path)


def _open_tum_mono(root: Path) -> DatasetSequence:
    ids, t, ex = read_times(root / "times.txt")
    lens, out = parse_dso_camera_txt(root / "camera.txt")
    archive = None
    if (root / "images").is_dir():
        files = _image_list(root / "images")
        where = root / "images"
    else:
        archive = root / "images.zip"
        try:
            with zipfile.ZipFile(archive) as z:
                files = sorted(n for n in z.namelist() if Path(n).suffix.lower() in IMAGE_SUFFIXES)
        except (OSError, zipfile.BadZipFile) as e:
            raise FileFormatError(f"cannot read the zip: {e}", archive) from None
        where = archive
    if len(files) != len(ids):
        raise FileFormatError(f"{len(files)} images but {len(ids)} frames in times.txt (frame k is the k-th "
                              "image in name order, as DSO reads it)", where)
    pcal = root / "pcalib.txt" if (root / "pcalib.txt").is_file() else None
    vig = root / "vignette.png" if (root / "vignette.png").is_file() else None
    gt, gt_path = _tum_gt(root, t)
    needs_rect = not (lens_is_pinhole(lens) and _pinhole_part(lens) == out)
    meta = {"dataset": {"layout": "tum-mono", "lens": lens.to_dict(), "camera_txt": (root / "camera.txt").read_text(),
                        "ground_truth": str(gt_path) if gt_path else None}}
    return DatasetSequence(root, ids, t, out, ex, gt, meta, layout="tum-mono", image_files=files, archive=archive,
                           lens=lens if needs_rect else None, pcalib_file=pcal, vignette_file=vig)


def _euroc_root(path: Path) -> Path | None:
    """The ``mav0`` folder of an EuRoC layout at ``path`` (the dataset folder or mav0 itself)."""
    for m in (path / "mav0", path):
        if (m / "cam0" / "data.csv").is_file():
            return m
    return None


def _open_euroc(root: Path) -> DatasetSequence:
    mav0 = _euroc_root(root)
    cam0 = mav0 / "cam0"
    csv = cam0 / "data.csv"
    ns, names = [], []
    for ln, raw in enumerate(csv.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) != 2:
            raise FileFormatError(f"expected 'timestamp_ns,filename', got {line!r}", csv, ln)
        try:
            ns.append(int(parts[0]))
        except ValueError:
            raise FileFormatError(f"timestamp must be an integer [ns], got {parts[0]!r}", csv, ln) from None
        names.append(parts[1])
    if not ns:
        raise FileFormatError("no frames listed", csv)
    if any(b <= a for a, b in zip(ns, ns[1:])):
        raise FileFormatError("timestamps must be strictly increasing", csv)
    files = [cam0 / "data" / n for n in names]
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise FileFormatError(f"{len(missing)} of {len(files)} images listed in data.csv are missing "
                              f"(first: {missing[0].name})", cam0 / "data")
    lens = _euroc_lens(cam0 / "sensor.yaml")
    T_BS = parse_euroc_sensor_yaml(cam0 / "sensor.yaml")["T_BS"]
    t = np.array(ns, dtype=np.int64) / 1e9  # correctly rounded: stamps of t_s * 1e9 give t_s back
    gt, gt_path = _euroc_gt(mav0, t, T_BS)
    ids = [Path(n).stem for n in names]
    meta = {"dataset": {"layout": "euroc", "lens": lens.to_dict(), "T_BS": T_BS.tolist(),
                        "ground_truth": str(gt_path) if gt_path else None}}
    if lens_is_pinhole(lens):
        cam, lens = lens.pinhole(), None
    else:
        cam = rectified_camera(lens, "crop", lens.width, lens.height, cam0 / "sensor.yaml")
    return DatasetSequence(mav0.parent, ids, t, cam, None, gt, meta, layout="euroc", image_files=files, lens=lens)


def _kitti_dir(path: Path) -> Path | None:
    """The ``sequences/<name>`` folder of a KITTI layout at ``path`` (that folder, or a root with one sequence)."""
    def ok(d: Path) -> bool:
        return (d / "image_0").is_dir() and (d / "times.txt").is_file() and (d / "calib.txt").is_file()

    if ok(path):
        return path
    seqs = path / "sequences"
    if seqs.is_dir():
        cands = sorted(d for d in seqs.iterdir() if d.is_dir() and ok(d))
        if len(cands) > 1:
            raise InputError(f"{path}: KITTI root with {len(cands)} sequences ({', '.join(d.name for d in cands)}); "
                             f"give one of them, e.g. {cands[0]}")
        if cands:
            return cands[0]
    return None


def _open_kitti(root: Path) -> DatasetSequence:
    sdir = _kitti_dir(root)
    times_p = sdir / "times.txt"
    t = []
    for ln, raw in enumerate(times_p.read_text().splitlines(), start=1):
        if raw.strip():
            v = _floats(raw, times_p, ln, "time")
            if len(v) != 1:
                raise FileFormatError(f"expected one time [s] per line, got {len(v)} values", times_p, ln)
            t.append(v[0])
    t = np.array(t)
    if len(t) == 0 or np.any(np.diff(t) <= 0):
        raise FileFormatError("times must be listed and strictly increasing", times_p)
    files = _image_list(sdir / "image_0")
    if len(files) != len(t):
        raise FileFormatError(f"{len(files)} images but {len(t)} times in times.txt", sdir / "image_0")
    calib = sdir / "calib.txt"
    P0 = None
    for ln, raw in enumerate(calib.read_text().splitlines(), start=1):
        if raw.startswith("P0:"):
            v = _floats(raw[3:], calib, ln, "P0")
            if len(v) != 12:
                raise FileFormatError(f"P0 needs 12 values (3x4 projection), got {len(v)}", calib, ln)
            P0 = np.array(v).reshape(3, 4)
    if P0 is None:
        raise FileFormatError("no 'P0:' line (the left grey camera's projection)", calib)
    W, H = _stored_size(files[0])
    try:
        cam = camera_from_cv(W, H, P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2])
    except InputError as e:
        raise FileFormatError(str(e), calib) from None
    gt = None
    poses_p = sdir.parent.parent / "poses" / f"{sdir.name}.txt"
    if poses_p.is_file():
        T = _read_kitti_poses(poses_p)
        if len(T) != len(t):
            raise FileFormatError(f"{len(T)} poses but {len(t)} frames in {times_p}", poses_p)
        # level into bslam's Z-up world once, here: the first camera's up (-y) becomes +Z, forward (z) +X
        gt = Trajectory(t, KITTI_T_WORLD_CAM0 @ T, name="ground_truth",
                        meta={"source": str(poses_p), "world": "KITTI_T_WORLD_CAM0 @ first camera's frame"})
    meta = {"dataset": {"layout": "kitti", "P0": P0.tolist(), "ground_truth": str(poses_p) if gt else None}}
    return DatasetSequence(sdir, [f.stem for f in files], t, cam, None, gt, meta, layout="kitti", image_files=files)


@dataclass(frozen=True)
class _Layout:
    name: str
    wants: str  # what is looked for, for the error message
    match: object  # Path -> bool
    open: object  # Path -> Sequence


LAYOUTS: tuple[_Layout, ...] = (
    _Layout("bslam", f"times.txt + camera.json + {FRAMES_DIR}/",
            lambda p: (p / "times.txt").is_file() and (p / "camera.json").is_file() and (p / FRAMES_DIR).is_dir(),
            _open_bslam),
    _Layout("tum-mono", "times.txt + camera.txt + images/ (or images.zip)",
            lambda p: (p / "times.txt").is_file() and (p / "camera.txt").is_file()
            and ((p / "images").is_dir() or (p / "images.zip").is_file()), _open_tum_mono),
    _Layout("euroc", "mav0/cam0/data.csv (+ data/, sensor.yaml)", lambda p: _euroc_root(p) is not None, _open_euroc),
    _Layout("kitti", "image_0/ + times.txt + calib.txt (or sequences/<name>/ holding them)",
            lambda p: _kitti_dir(p) is not None, _open_kitti),
)


def detect_layout(path) -> str:
    """Name of the layout of the folder ``path`` (first match in :data:`LAYOUTS`); a clear error otherwise."""
    p = Path(path)
    if not p.is_dir():
        raise FileFormatError("sequence folder does not exist", p)
    for lay in LAYOUTS:
        if lay.match(p):
            return lay.name
    found = sorted(e.name + ("/" if e.is_dir() else "") for e in p.iterdir())
    listed = ", ".join(found[:12]) + (", ..." if len(found) > 12 else "") if found else "nothing"
    wants = "; ".join(f"{lay.name}: {lay.wants}" for lay in LAYOUTS)
    raise FileFormatError(f"not a sequence in any layout bslam reads. Looked for {wants}. Found: {listed}", p)


def open_sequence(path, layout: str | None = None, keep_lens: bool = False) -> Sequence:
    """Open a sequence folder in any layout of :data:`LAYOUTS` (``layout=None``: detected).

    The frames come undistorted onto a pinhole camera (module docstring). ``keep_lens=True`` (for
    exports, whose formats carry a lens): frames as stored, ``camera`` with its lens model, wherever
    :class:`~bslam.camera.Camera` has that model (a FOV lens is still undistorted). An open
    :class:`~bslam.sequence.Sequence` is returned unchanged.
    """
    if isinstance(path, Sequence):
        return path
    p = Path(path)
    names = [lay.name for lay in LAYOUTS]
    if layout is None:
        layout = detect_layout(p)
    elif layout not in names:
        raise InputError(f"unknown sequence layout {layout!r}; one of {', '.join(names)}")
    elif not p.is_dir():
        raise FileFormatError("sequence folder does not exist", p)
    lay = LAYOUTS[names.index(layout)]
    if not lay.match(p):
        raise FileFormatError(f"not a {layout} sequence: looked for {lay.wants}", p)
    seq = lay.open(p)
    if keep_lens and isinstance(seq, DatasetSequence) and isinstance(seq.lens, Camera):
        seq = Sequence.open(p) if seq.layout == "bslam" else dataclasses.replace(seq, camera=seq.lens, lens=None)
    return seq


def describe_sequence(seq) -> str:
    """One line about a sequence (layout, frames, camera, lens, ground truth)."""
    seq = open_sequence(seq)
    d = seq.meta.get("dataset", {}) if isinstance(seq.meta, dict) else {}
    lens = "pinhole" if not isinstance(seq, DatasetSequence) or seq.lens is None else d["lens"]["model"]
    gt = "no ground truth" if seq.ground_truth is None else f"ground truth for {len(seq.ground_truth)} frames"
    c = seq.camera
    return (f"{d.get('layout', 'bslam')}: {len(seq)} frames, {c.width}x{c.height} fx={c.fx:.6g} fy={c.fy:.6g}, "
            f"lens {lens}, {gt}")

