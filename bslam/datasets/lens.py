"""Lens models the dataset readers meet and the undistortion of their frames onto a pinhole camera.

Pixel centres: bslam's :class:`~bslam.camera.Camera` has pixel (0,0)'s centre at (0.5, 0.5); OpenCV, DSO's
absolute values, EuRoC's ``intrinsics`` and KITTI's ``P0`` put it at (0,0): ``cx = value + 0.5``
(:func:`camera_from_cv`).

Lens models: :class:`~bslam.camera.Camera` has radtan and equidistant (OpenCV's radial-tangential and fisheye);
:class:`FovLens` is DSO's FOV (Devernay-Faugeras: distorted radius ``r_d = atan(2 r tan(omega/2)) / omega``),
which ``Camera`` has no model for. All-zero coefficients are a pinhole camera (:func:`lens_is_pinhole`).

Undistortion: :func:`undistort_maps` gives OpenCV ``remap`` maps (bilinear; pixels that fall outside the image
are 0) from the stored images onto a pinhole camera; :func:`rectified_camera` picks that camera the way DSO's
``camera.txt`` lines 3-4 ask for it: ``none`` (the lens' pinhole part at the output size), ``crop`` (the
largest view with only valid pixels) or ``full`` (the whole image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bslam.camera import Camera
from bslam.errors import FileFormatError, InputError

__all__ = ["camera_from_cv", "FovLens", "lens_is_pinhole", "pinhole_part", "undistort_maps", "rectified_camera"]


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


def pinhole_part(lens) -> Camera:
    """The lens' pinhole part: its intrinsics without distortion (bslam pixel convention)."""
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
        c = pinhole_part(lens)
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
