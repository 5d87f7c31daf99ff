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

__all__ = ["Camera", "SAMPLERS", "sensor_dict", "to_mitsuba_transform"]

#: Samplers the renderer accepts (Mitsuba plugin names).
SAMPLERS = ("ldsampler", "independent", "stratified", "multijitter", "orthogonal")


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
