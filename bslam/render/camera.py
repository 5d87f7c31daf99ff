"""Camera intrinsics for rendering: the one :class:`bslam.camera.Camera` type plus Mitsuba sensor dicts.

A Mitsuba ``perspective`` sensor is built from a :class:`Camera` with ``fov`` along x (so
``f = W / 2 / tan(fov / 2)``), the principal-point offsets ``ppx = (W/2 - cx) / W``,
``ppy = (H/2 - cy) / H`` (a positive offset moves the principal point left/up), an ``hdrfilm`` in linear
RGB with a *box* reconstruction filter (every sample counts for its own pixel only, so rows and bands of
an image stitch exactly and time-sampled frames equal plain ones), and the chosen sampler.
Mitsuba's perspective sensor has square pixels: ``fx`` must equal ``fy``.
"""

from __future__ import annotations

import numpy as np

from bslam.camera import Camera
from bslam.errors import ConfigError, InputError

__all__ = ["Camera", "SAMPLERS", "sensor_dict", "to_mitsuba_transform", "camera_for_scene", "clip_for_scene",
           "DEFAULT_NEAR_CLIP", "DEFAULT_FAR_CLIP", "sampler_spp"]

#: clip distances [scene units] when a scene's XML has no sensor (Mitsuba's own defaults)
DEFAULT_NEAR_CLIP = 0.01
DEFAULT_FAR_CLIP = 1.0e4

#: Samplers the renderer accepts (Mitsuba plugin names).
SAMPLERS = ("ldsampler", "independent", "stratified", "multijitter", "orthogonal")


_SPP_CACHE: dict = {}


def sampler_spp(sampler: str, spp: int, warn: bool = True) -> int:
    """Samples per pixel ``sampler`` really takes for a request of ``spp`` (``ldsampler``: the next power of 4, at least 4,
    ``stratified``: the next square, ``multijitter``: the next count of its jitter grid (a product
    of two near factors: 5 -> 6, 7 -> 8, 10 -> 12), ``orthogonal``: a prime's square).

    Asked from Mitsuba once per ``(sampler, spp)`` with its log silenced; when the count differs, one Python
    warning names both (once per process and value, however many frames use it). Pass the returned count to
    Mitsuba so that it never rounds, and never warns, per frame.
    """
    import warnings

    from bslam.backend import mitsuba

    if sampler not in SAMPLERS:
        raise ConfigError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    if isinstance(spp, bool) or not isinstance(spp, (int, np.integer)) or spp < 1:
        raise ConfigError(f"spp must be a positive integer, got {spp!r}")
    key = (sampler, int(spp))
    if key not in _SPP_CACHE:
        mi = mitsuba()
        logger = mi.logger()
        level = logger.log_level()
        logger.set_log_level(mi.LogLevel.Error)
        try:
            n = int(mi.load_dict({"type": sampler, "sample_count": int(spp)}).sample_count())
        finally:
            logger.set_log_level(level)
        _SPP_CACHE[key] = n
        if warn and n != int(spp):
            warnings.warn(f"{sampler} takes {n} samples per pixel, not {int(spp)} (it rounds the count); "
                          f"pass spp={n} to render exactly what is asked", stacklevel=2)
    return _SPP_CACHE[key]


def to_mitsuba_transform(T):
    """``mi.ScalarTransform4f`` from a float ``(4,4)`` matrix (rows = matrix rows)."""
    from bslam.backend import mitsuba

    mi = mitsuba()
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"to_mitsuba_transform: expected a finite (4,4) matrix, got shape {T.shape}")
    return mi.ScalarTransform4f(mi.ScalarMatrix4f(T.tolist()))


def sensor_dict(camera: Camera, *, spp: int = 16, sampler: str = "ldsampler", to_world=None,
                near_clip: float = 0.01, far_clip: float = 1.0e4, sampler_seed: int = 0) -> dict:
    """Mitsuba ``perspective`` sensor dict for ``camera``.

    Parameters
    ----------
    camera : intrinsics (``fx == fy``)
    spp : samples per pixel of the sensor's sampler (``mi.render(spp=...)`` may override it)
    sampler : Mitsuba sampler plugin name, one of :data:`SAMPLERS`
    to_world : (4,4) sensor-to-scene matrix in Mitsuba sensor axes; default identity
    near_clip, far_clip : clip distances [scene units]
    sampler_seed : the sampler's default seed (``mi.render(seed=...)`` overrides it)
    """
    if not isinstance(camera, Camera):
        raise InputError(f"sensor_dict: camera must be a bslam Camera, got {type(camera).__name__}")
    if sampler not in SAMPLERS:
        raise ConfigError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    if not isinstance(spp, (int, np.integer)) or spp < 1:
        raise ConfigError(f"spp must be a positive integer, got {spp!r}")
    if not (0 < near_clip < far_clip):
        raise ConfigError(f"need 0 < near_clip < far_clip, got {near_clip}, {far_clip}")
    p = camera.mitsuba_params()  # raises InputError unless fx == fy
    d = {
        "type": "perspective",
        "fov": float(p["fov"]),
        "fov_axis": "x",
        "principal_point_offset_x": float(p["principal_point_offset_x"]),
        "principal_point_offset_y": float(p["principal_point_offset_y"]),
        "near_clip": float(near_clip),
        "far_clip": float(far_clip),
        "film": {
            "type": "hdrfilm",
            "width": camera.width,
            "height": camera.height,
            "pixel_format": "rgb",
            "component_format": "float32",
            "rfilter": {"type": "box"},
        },
        "sampler": {"type": sampler, "sample_count": int(spp), "seed": int(sampler_seed)},
    }
    if to_world is not None:
        d["to_world"] = to_mitsuba_transform(to_world)
    return d


def camera_for_scene(handle, width: int | None = None, height: int | None = None, fov_x_deg: float | None = None,
                     cx: float | None = None, cy: float | None = None, fallback: Camera | None = None) -> Camera:
    """Intrinsics for a scene: explicit values win, then the XML sensor's, then ``fallback``, then 640x480 at
    a 70 deg horizontal field of view.

    The XML sensor's camera (``handle.xml_camera``) carries every intrinsic of the sensor: ``fov`` along its
    ``fov_axis``, the principal-point offsets, the film size and crop window. Without explicit values it is
    used as is, so a frame equals what Mitsuba renders with the XML's own sensor. A new size keeps the
    principal point's relative position and the field of view along the sensor's ``fov_axis`` (``x``, ``y``,
    ``diagonal``, ``smaller``, ``larger``; for the same aspect ratio they all agree); giving only ``width`` or
    ``height`` keeps the aspect ratio. ``fov_x_deg`` sets the horizontal field of view, ``cx, cy`` the
    principal point [px, continuous coordinates].
    """
    base = getattr(handle, "xml_camera", None)
    axis = ((getattr(handle, "xml_sensor", None) or {}).get("fov_axis", "x")) if base is not None else "x"
    if base is None:
        base = fallback if fallback is not None else Camera.from_fov(640, 480, 70.0)
    if not isinstance(base, Camera):
        raise InputError(f"camera_for_scene: fallback must be a Camera, got {type(base).__name__}")
    W, H = base.width, base.height
    if width is None and height is None:
        w, h = W, H
    elif height is None:
        w, h = int(width), int(round(width * H / W))
    elif width is None:
        w, h = int(round(height * W / H)), int(height)
    else:
        w, h = int(width), int(height)
    if w < 1 or h < 1:
        raise InputError(f"camera_for_scene: image size must be positive, got {w}x{h}")
    sx, sy = w / W, h / H
    if fov_x_deg is not None:
        if not 0 < fov_x_deg < 180:
            raise InputError(f"camera_for_scene: fov_x_deg must be in (0, 180), got {fov_x_deg}")
        f = w / 2.0 / np.tan(np.radians(fov_x_deg) / 2.0)
    elif axis == "y" or (axis == "smaller" and H < W) or (axis == "larger" and H > W):
        f = base.fy * sy
    elif axis == "diagonal":
        f = base.fx * float(np.hypot(w, h) / np.hypot(W, H))
    else:
        f = base.fx * sx
    return Camera(w, h, float(f), float(f), base.cx * sx if cx is None else float(cx),
                  base.cy * sy if cy is None else float(cy))


def clip_for_scene(handle) -> tuple[float, float]:
    """``(near_clip, far_clip)`` [scene units] of the scene's XML sensor, else the defaults."""
    xs = getattr(handle, "xml_sensor", None) or {}
    return float(xs.get("near_clip", DEFAULT_NEAR_CLIP)), float(xs.get("far_clip", DEFAULT_FAR_CLIP))
