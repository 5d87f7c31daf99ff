"""Camera intrinsics and lens models, and their export forms (DSO ``camera.txt``, OpenCV ``K``, Mitsuba).

Pixel coordinates are *continuous*: pixel ``(i, j)`` (column, row) covers ``[i, i+1) x [j, j+1)``
and has its centre at ``(i + 0.5, j + 0.5)``. ``cx, cy`` are in these coordinates, so a centred
principal point is ``(W/2, H/2)``. OpenCV and upstream DSO put pixel (0,0)'s centre at (0,0): their
principal point is ``(cx - 0.5, cy - 0.5)``.

Lens models (``Camera.model``; coefficients in ``Camera.distortion``, OpenCV's definitions and order):

* ``"pinhole"`` (no coefficients): ``u = fx x/z + cx``, ``v = fy y/z + cy`` for a camera-frame point
  ``(x, y, z)`` (CV axes).
* ``"radtan"`` (OpenCV ``k1 k2 p1 p2 k3``, as ``cv2.projectPoints``): with ``a = x/z``, ``b = y/z``,
  ``r^2 = a^2 + b^2``, ``c = 1 + k1 r^2 + k2 r^4 + k3 r^6``:
  ``a' = a c + 2 p1 a b + p2 (r^2 + 2 a^2)``, ``b' = b c + p1 (r^2 + 2 b^2) + 2 p2 a b``;
  ``u = fx a' + cx``, ``v = fy b' + cy``.
* ``"equidistant"`` (Kannala-Brandt / OpenCV fisheye ``k1 k2 k3 k4``, as ``cv2.fisheye.projectPoints``):
  ``theta = atan2(sqrt(x^2 + y^2), z)`` (the angle to the optical axis, up to 180 deg: points behind the
  image plane project too), ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``,
  ``u = fx theta_d x / sqrt(x^2 + y^2) + cx`` (same for ``v`` with ``fy``, ``y``, ``cy``).

The inverse (pixel -> ray direction, :meth:`Camera.ray_directions`) is solved by Newton's method per
pixel (radial-tangential: on the 2-D map; equidistant: on ``theta``), checked to reproject within
1e-9 normalised units and to lie on the lens' monotonic branch; :meth:`Camera.ray_table` tabulates it at
the pixel corners for the renderer's per-ray camera kernel.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from bslam.errors import InputError

__all__ = ["Camera", "LENS_MODELS"]

#: lens model -> its distortion coefficient names (OpenCV order)
LENS_MODELS = {"pinhole": (), "radtan": ("k1", "k2", "p1", "p2", "k3"), "equidistant": ("k1", "k2", "k3", "k4")}


@dataclass(frozen=True)
class Camera:
    """Intrinsics: image size [px], ``fx, fy, cx, cy`` [px] (continuous coordinates) and a lens model.

    ``model`` is one of :data:`LENS_MODELS` (default ``"pinhole"``); ``distortion`` its coefficients in
    OpenCV's order (``radtan``: ``k1 k2 p1 p2 k3``, four values mean ``k3 = 0``; ``equidistant``:
    ``k1 k2 k3 k4``). See the module docstring for the projection formulas.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "pinhole"
    distortion: tuple = ()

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
        if self.model not in LENS_MODELS:
            raise InputError(f"Camera.model must be one of {sorted(LENS_MODELS)}, got {self.model!r}")
        try:
            coeffs = tuple(float(c) for c in (self.distortion if self.distortion is not None else ()))
        except (TypeError, ValueError):
            raise InputError(f"Camera.distortion must be a list of numbers, got {self.distortion!r}") from None
        names = LENS_MODELS[self.model]
        if self.model == "radtan" and len(coeffs) == 4:
            coeffs = coeffs + (0.0,)
        if len(coeffs) != len(names):
            raise InputError(f"Camera.distortion: model {self.model!r} takes {len(names)} coefficients "
                             f"({' '.join(names) or 'none'}), got {len(coeffs)}")
        if not all(math.isfinite(c) for c in coeffs):
            raise InputError(f"Camera.distortion must be finite, got {coeffs}")
        object.__setattr__(self, "distortion", coeffs)

    @classmethod
    def from_fov(cls, width: int, height: int, fov_x_deg: float, cx: float | None = None,
                 cy: float | None = None) -> Camera:
        """Square pixels with horizontal field of view ``fov_x_deg``: ``f = W / 2 / tan(fov/2)``."""
        if not 0 < fov_x_deg < 180:
            raise InputError(f"fov_x_deg must be in (0, 180), got {fov_x_deg}")
        f = width / 2.0 / math.tan(math.radians(fov_x_deg) / 2.0)
        return cls(width, height, f, f, width / 2.0 if cx is None else cx, height / 2.0 if cy is None else cy)

    @property
    def is_pinhole(self) -> bool:
        """No lens distortion (``model == "pinhole"``)."""
        return self.model == "pinhole"

    def pinhole(self) -> Camera:
        """The same ``fx, fy, cx, cy`` without distortion."""
        return Camera(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    def _fov_deg(self, axis: int) -> float:
        if self.is_pinhole:
            n, f = (self.width, self.fx) if axis == 0 else (self.height, self.fy)
            return math.degrees(2.0 * math.atan(n / 2.0 / f))
        # the off-axis angles of the rays through the middles of the two opposite image edges, added (the
        # principal point's ray is the optical axis z; the sum may exceed 180 deg)
        if axis == 0:
            uv = np.array([[0.0, self.cy], [float(self.width), self.cy]])
        else:
            uv = np.array([[self.cx, 0.0], [self.cx, float(self.height)]])
        d = self.ray_directions(uv)
        return math.degrees(float(np.sum(np.arccos(np.clip(d[:, 2], -1.0, 1.0)))))

    @property
    def fov_x_deg(self) -> float:
        """Horizontal field of view [deg] (edge to edge through the principal point's row)."""
        return self._fov_deg(0)

    @property
    def fov_y_deg(self) -> float:
        """Vertical field of view [deg] (edge to edge through the principal point's column)."""
        return self._fov_deg(1)

    def K(self) -> np.ndarray:
        """OpenCV camera matrix (pixel (0,0) centre at (0,0)): principal point ``(cx-0.5, cy-0.5)``."""
        return np.array([[self.fx, 0.0, self.cx - 0.5], [0.0, self.fy, self.cy - 0.5], [0.0, 0.0, 1.0]])

    def project(self, p_cam) -> np.ndarray:
        """Continuous pixel coordinates ``(…,2)`` of camera-frame points ``(…,3)`` (CV axes), lens included."""
        p = np.asarray(p_cam, dtype=np.float64)
        if self.model == "equidistant":
            a, b = _equidistant_distort(self.distortion, p[..., 0], p[..., 1], p[..., 2])
        else:
            z = p[..., 2]
            a, b = p[..., 0] / z, p[..., 1] / z
            if self.model == "radtan":
                a, b = _radtan_distort(self.distortion, a, b)
        return np.stack([self.fx * a + self.cx, self.fy * b + self.cy], axis=-1)

    def ray_directions(self, uv) -> np.ndarray:
        """Unit ray directions ``(…,3)`` (camera frame, CV axes) of continuous pixel coordinates ``uv (…,2)``.

        The inverse of :meth:`project` (``project(ray_directions(uv)) == uv``). Raises :class:`InputError`
        where the lens model cannot be inverted (a distortion that folds over within these pixels).
        """
        uv = np.asarray(uv, dtype=np.float64)
        a = (uv[..., 0] - self.cx) / self.fx
        b = (uv[..., 1] - self.cy) / self.fy
        if self.model == "equidistant":
            return _equidistant_rays(self.distortion, a, b)
        if self.model == "radtan":
            a, b = _radtan_undistort(self.distortion, a, b)
        d = np.stack([a, b, np.ones_like(a)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def unproject(self, uv, depth=1.0) -> np.ndarray:
        """Camera-frame points at ``depth`` (z) for continuous pixel coordinates ``uv (…,2)`` (lens included;
        only rays in front of the image plane have a z-depth)."""
        uv = np.asarray(uv, dtype=np.float64)
        d = np.asarray(depth, dtype=np.float64)
        if self.is_pinhole:
            x = (uv[..., 0] - self.cx) / self.fx
            y = (uv[..., 1] - self.cy) / self.fy
            return np.stack([x * d, y * d, np.ones_like(x) * d], axis=-1)
        r = self.ray_directions(uv)
        return r / r[..., 2:3] * d[..., None] if d.ndim else r / r[..., 2:3] * d

    def ray_table(self) -> np.ndarray:
        """``(H+1, W+1, 3)`` unit ray directions (CV axes) at the pixel *corners* ``(i, j)``, ``i = 0..W``,
        ``j = 0..H`` (the renderer's kernel interpolates them bilinearly inside each pixel)."""
        u, v = np.meshgrid(np.arange(self.width + 1, dtype=np.float64), np.arange(self.height + 1, dtype=np.float64))
        return self.ray_directions(np.stack([u, v], axis=-1))

    def pixel_rays(self) -> np.ndarray:
        """``(H, W, 3)`` unit ray directions (CV axes) through the pixel centres."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        return self.ray_directions(np.stack([u, v], axis=-1))

    def opencv_distortion(self) -> np.ndarray:
        """Distortion vector for OpenCV: ``(k1, k2, p1, p2, k3)`` (``cv2.projectPoints``) for ``radtan``,
        ``(k1, k2, k3, k4)`` (``cv2.fisheye``) for ``equidistant``, empty for ``pinhole``."""
        return np.array(self.distortion, dtype=np.float64)

    def scaled(self, factor: float) -> Camera:
        """Intrinsics of the image resized by ``factor`` (sizes rounded; pixel-centre aware; the distortion
        coefficients act on normalised coordinates and stay the same)."""
        w = max(1, int(round(self.width * factor)))
        h = max(1, int(round(self.height * factor)))
        sx, sy = w / self.width, h / self.height
        return Camera(w, h, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, self.model, self.distortion)

    def cropped(self, x0: int, y0: int, width: int, height: int) -> Camera:
        """Intrinsics of the pixel window ``[x0, x0+width) x [y0, y0+height)`` of this camera's image.

        The same camera (rays, lens coefficients): only the principal point moves, to
        ``(cx - x0, cy - y0)``. The window must lie inside the image (:class:`InputError` otherwise).
        """
        vals = (x0, y0, width, height)
        if not all(isinstance(v, (int, np.integer)) for v in vals):
            raise InputError(f"crop window must be whole pixels, got x0={x0!r} y0={y0!r} {width!r}x{height!r}")
        if x0 < 0 or y0 < 0 or width <= 0 or height <= 0 or x0 + width > self.width or y0 + height > self.height:
            raise InputError(f"crop window x0={x0} y0={y0} {width}x{height} does not lie inside the "
                             f"{self.width}x{self.height} image")
        return Camera(int(width), int(height), self.fx, self.fy, self.cx - int(x0), self.cy - int(y0), self.model,
                      self.distortion)

    def dso_camera_txt(self) -> str:
        """Upstream DSO ``camera.txt`` (absolute pixels, LF line endings).

        ``pinhole``: ``Pinhole fx fy cx cy 0`` and ``none`` (no rectification); ``radtan``:
        ``RadTan fx fy cx cy k1 k2 p1 p2`` and ``equidistant``: ``EquiDistant fx fy cx cy k1 k2 k3 k4``, both
        with ``crop`` (DSO rectifies to the largest undistorted pinhole image) at the input size. DSO's RadTan
        has no ``k3``: a ``radtan`` camera with ``k3 != 0`` raises :class:`InputError`.
        """
        K = self.K()
        head = f"{self.fx:.9g} {self.fy:.9g} {K[0, 2]:.9g} {K[1, 2]:.9g}"
        if self.model == "pinhole":
            line1, line3 = f"Pinhole {head} 0", "none"
        elif self.model == "radtan":
            if self.distortion[4] != 0.0:
                raise InputError(f"DSO's RadTan model has no k3 (got k3 = {self.distortion[4]}); camera.txt "
                                 "cannot describe this lens")
            line1, line3 = "RadTan " + head + "".join(f" {c:.9g}" for c in self.distortion[:4]), "crop"
        else:
            line1, line3 = "EquiDistant " + head + "".join(f" {c:.9g}" for c in self.distortion), "crop"
        return f"{line1}\n{self.width} {self.height}\n{line3}\n{self.width} {self.height}\n"

    def mitsuba_params(self) -> dict:
        """Mitsuba ``perspective`` parameters: ``fov`` (x axis) and principal-point offsets.

        Mitsuba: ``cx = W/2 - ppx W``, ``cy = H/2 - ppy H`` (positive offsets move it left/up).
        Mitsuba's perspective sensor has square pixels, so ``fx`` must equal ``fy``; it has no lens
        distortion (the renderer's per-ray kernel applies :attr:`model`).
        """
        if not self.is_pinhole:
            raise InputError(f"Mitsuba's perspective sensor has no lens model {self.model!r}; use pinhole()")
        if abs(self.fx - self.fy) > 1e-6 * self.fx:
            raise InputError(f"Mitsuba needs square pixels (fx == fy), got fx={self.fx}, fy={self.fy}")
        return {
            "fov": self.fov_x_deg,
            "fov_axis": "x",
            "principal_point_offset_x": (self.width / 2.0 - self.cx) / self.width,
            "principal_point_offset_y": (self.height / 2.0 - self.cy) / self.height,
        }

    def to_dict(self) -> dict:
        """``{width, height, fx, fy, cx, cy}`` plus ``model`` and ``distortion`` (a list) unless pinhole
        (a pinhole ``camera.json`` keeps its original six fields)."""
        d = asdict(self)
        if self.is_pinhole:
            del d["model"], d["distortion"]
        else:
            d["distortion"] = list(self.distortion)
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "camera") -> Camera:
        keys = {"width", "height", "fx", "fy", "cx", "cy"}
        optional = {"model", "distortion"}
        if not isinstance(d, dict):
            raise InputError(f"{source}: expected a JSON object of camera fields, got {type(d).__name__}")
        unknown = set(d) - keys - optional
        missing = keys - set(d)
        if unknown or missing:
            raise InputError(f"{source}: camera fields unknown {sorted(unknown)} / missing {sorted(missing)}")
        try:
            return cls(**{k: d[k] for k in keys | (optional & set(d))})
        except InputError as e:
            raise InputError(f"{source}: {e}") from None


# ----------------------------------------------------------------------------- lens models (pure numpy)

def _radtan_distort(c, a, b):
    """OpenCV radial-tangential distortion of normalised coordinates ``(a, b)`` -> ``(a', b')``."""
    k1, k2, p1, p2, k3 = c
    r2 = a * a + b * b
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (a * rad + 2.0 * p1 * a * b + p2 * (r2 + 2.0 * a * a),
            b * rad + p1 * (r2 + 2.0 * b * b) + 2.0 * p2 * a * b)


def _radtan_undistort(c, ad, bd, iters: int = 30):
    """Invert :func:`_radtan_distort` by Newton's method on the 2-D map (vectorised)."""
    k1, k2, p1, p2, k3 = c
    ad = np.asarray(ad, dtype=np.float64)
    bd = np.asarray(bd, dtype=np.float64)
    a, b = ad.copy(), bd.copy()
    for _ in range(iters):
        r2 = a * a + b * b
        rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d rad / d r^2
        fa, fb = _radtan_distort(c, a, b)
        ea, eb = fa - ad, fb - bd
        jaa = rad + 2.0 * a * a * drad + 2.0 * p1 * b + 6.0 * p2 * a
        jab = 2.0 * a * b * drad + 2.0 * p1 * a + 2.0 * p2 * b  # = jba
        jbb = rad + 2.0 * b * b * drad + 6.0 * p1 * b + 2.0 * p2 * a
        det = jaa * jbb - jab * jab
        with np.errstate(divide="ignore", invalid="ignore"):
            a = a - (jbb * ea - jab * eb) / det
            b = b - (jaa * eb - jab * ea) / det
    fa, fb = _radtan_distort(c, a, b)
    r2 = a * a + b * b
    # on the lens' monotonic branch: the radial map r -> r (1 + k1 r^2 + k2 r^4 + k3 r^6) still increases
    slope = 1.0 + r2 * (3.0 * k1 + r2 * (5.0 * k2 + 7.0 * k3 * r2))
    bad = ~(np.isfinite(a) & np.isfinite(b)) | (np.hypot(fa - ad, fb - bd) > 1e-9) | (slope <= 0)
    if np.any(bad):
        raise InputError(f"radtan distortion {list(c)} cannot be inverted at {int(bad.sum())} of {bad.size} "
                         "image points (the lens model folds over inside the image)")
    r_max = float(np.sqrt(r2.max())) if r2.size else 0.0
    rs = np.linspace(0.0, r_max, 256) ** 2
    if np.any(1.0 + rs * (3.0 * k1 + rs * (5.0 * k2 + 7.0 * k3 * rs)) <= 0):
        raise InputError(f"radtan distortion {list(c)} is not monotonic inside the image (radius {r_max:.3g})")
    return a, b


def _theta_d(c, th):
    k1, k2, k3, k4 = c
    t2 = th * th
    return th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def _equidistant_distort(c, x, y, z):
    """Equidistant (Kannala-Brandt) projection of directions ``(x, y, z)`` to normalised ``(a', b')``."""
    r = np.hypot(x, y)
    th = np.arctan2(r, z)
    td = _theta_d(c, th)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(r > 0, td / np.where(r > 0, r, 1.0), 0.0)
    return x * s, y * s


def _equidistant_rays(c, ad, bd, iters: int = 40):
    """Unit directions of normalised distorted coordinates: solve ``theta_d(theta) = |(a', b')|`` (Newton)."""
    k1, k2, k3, k4 = c
    td = np.hypot(ad, bd)
    th = np.minimum(td, math.pi)
    for _ in range(iters):
        t2 = th * th
        f = _theta_d(c, th) - td
        df = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + 9.0 * k4 * t2)))
        with np.errstate(divide="ignore", invalid="ignore"):
            th = np.clip(th - f / df, 0.0, math.pi)
    t2 = th * th
    df = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + 9.0 * k4 * t2)))
    bad = ~np.isfinite(th) | (np.abs(_theta_d(c, th) - td) > 1e-9) | (df <= 0)
    if np.any(bad):
        raise InputError(f"equidistant distortion {list(c)} cannot be inverted at {int(bad.sum())} of {bad.size} "
                         "image points (theta_d(theta) must increase up to the image corners, theta <= 180 deg)")
    ths = np.linspace(0.0, float(th.max()) if th.size else 0.0, 256)
    t2 = ths * ths
    if np.any(1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + 9.0 * k4 * t2))) <= 0):
        raise InputError(f"equidistant distortion {list(c)} is not monotonic inside the image")
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(td > 0, np.sin(th) / np.where(td > 0, td, 1.0), 0.0)
    return np.stack([ad * s, bd * s, np.cos(th)], axis=-1)
