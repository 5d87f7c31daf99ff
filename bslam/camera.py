"""Pinhole camera intrinsics and their export forms (DSO ``camera.txt``, OpenCV ``K``, Mitsuba).

Pixel coordinates are *continuous*: pixel ``(i, j)`` (column, row) covers ``[i, i+1) x [j, j+1)``
and has its centre at ``(i + 0.5, j + 0.5)``. ``cx, cy`` are in these coordinates, so a centred
principal point is ``(W/2, H/2)``. OpenCV and upstream DSO put pixel (0,0)'s centre at (0,0): their
principal point is ``(cx - 0.5, cy - 0.5)``.

Projection of a camera-frame point ``(x, y, z)`` (CV axes): ``u = fx x/z + cx``, ``v = fy y/z + cy``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from bslam.errors import InputError

__all__ = ["Camera"]


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics: image size [px] and ``fx, fy, cx, cy`` [px] (continuous coordinates)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        for k in ("width", "height"):
            v = getattr(self, k)
            if not isinstance(v, (int, np.integer)) or v <= 0:
                raise InputError(f"Camera.{k} must be a positive integer, got {v!r}")
        for k in ("fx", "fy", "cx", "cy"):
            v = getattr(self, k)
            if not isinstance(v, (int, float, np.floating)) or not math.isfinite(v):
                raise InputError(f"Camera.{k} must be a finite number, got {v!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise InputError(f"Camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for k in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, k, float(getattr(self, k)))

    @classmethod
    def from_fov(cls, width: int, height: int, fov_x_deg: float, cx: float | None = None,
                 cy: float | None = None) -> Camera:
        """Square pixels with horizontal field of view ``fov_x_deg``: ``f = W / 2 / tan(fov/2)``."""
        if not 0 < fov_x_deg < 180:
            raise InputError(f"fov_x_deg must be in (0, 180), got {fov_x_deg}")
        f = width / 2.0 / math.tan(math.radians(fov_x_deg) / 2.0)
        return cls(width, height, f, f, width / 2.0 if cx is None else cx, height / 2.0 if cy is None else cy)

    @property
    def fov_x_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width / 2.0 / self.fx))

    @property
    def fov_y_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.height / 2.0 / self.fy))

    def K(self) -> np.ndarray:
        """OpenCV camera matrix (pixel (0,0) centre at (0,0)): principal point ``(cx-0.5, cy-0.5)``."""
        return np.array([[self.fx, 0.0, self.cx - 0.5], [0.0, self.fy, self.cy - 0.5], [0.0, 0.0, 1.0]])

    def project(self, p_cam) -> np.ndarray:
        """Continuous pixel coordinates ``(…,2)`` of camera-frame points ``(…,3)`` (CV axes)."""
        p = np.asarray(p_cam, dtype=np.float64)
        z = p[..., 2]
        return np.stack([self.fx * p[..., 0] / z + self.cx, self.fy * p[..., 1] / z + self.cy], axis=-1)

    def unproject(self, uv, depth=1.0) -> np.ndarray:
        """Camera-frame points at ``depth`` (z) for continuous pixel coordinates ``uv (…,2)``."""
        uv = np.asarray(uv, dtype=np.float64)
        d = np.asarray(depth, dtype=np.float64)
        x = (uv[..., 0] - self.cx) / self.fx
        y = (uv[..., 1] - self.cy) / self.fy
        return np.stack([x * d, y * d, np.ones_like(x) * d], axis=-1)

    def scaled(self, factor: float) -> Camera:
        """Intrinsics of the image resized by ``factor`` (sizes rounded; pixel-centre aware)."""
        w = max(1, int(round(self.width * factor)))
        h = max(1, int(round(self.height * factor)))
        sx, sy = w / self.width, h / self.height
        return Camera(w, h, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)

    def dso_camera_txt(self) -> str:
        """Upstream DSO ``camera.txt`` (pinhole, absolute pixels, no crop, LF line endings)."""
        K = self.K()
        return (
            f"Pinhole {self.fx:.9g} {self.fy:.9g} {K[0, 2]:.9g} {K[1, 2]:.9g} 0\n"
            f"{self.width} {self.height}\n"
            "none\n"
            f"{self.width} {self.height}\n"
        )

    def mitsuba_params(self) -> dict:
        """Mitsuba ``perspective`` parameters: ``fov`` (x axis) and principal-point offsets.

        Mitsuba: ``cx = W/2 - ppx W``, ``cy = H/2 - ppy H`` (positive offsets move it left/up).
        Mitsuba's perspective sensor has square pixels, so ``fx`` must equal ``fy``.
        """
        if abs(self.fx - self.fy) > 1e-6 * self.fx:
            raise InputError(f"Mitsuba needs square pixels (fx == fy), got fx={self.fx}, fy={self.fy}")
        return {
            "fov": self.fov_x_deg,
            "fov_axis": "x",
            "principal_point_offset_x": (self.width / 2.0 - self.cx) / self.width,
            "principal_point_offset_y": (self.height / 2.0 - self.cy) / self.height,
        }

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "camera") -> Camera:
        keys = {"width", "height", "fx", "fy", "cx", "cy"}
        unknown = set(d) - keys
        missing = keys - set(d)
        if unknown or missing:
            raise InputError(f"{source}: camera fields unknown {sorted(unknown)} / missing {sorted(missing)}")
        return cls(**{k: d[k] for k in keys})
