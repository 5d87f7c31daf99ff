"""Quick look at a world: render one view of its default trajectory to an 8-bit PNG (auto exposure)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bslam.errors import InputError
from bslam.fsutil import atomic_write_bytes

__all__ = ["preview"]


#: preview samples per pixel: a count the low-discrepancy sampler keeps (a power of 4)
PREVIEW_SPP = 64


def preview(source, out_png, *, frame: int = 0, width: int | None = 320, height: int | None = None,
            spp: int = PREVIEW_SPP, yaw_deg: float = 0.0, sun=None, up_axis=None, trajectory=None) -> Path:
    """Render frame ``frame`` of ``trajectory`` to ``out_png`` and return the path.

    ``trajectory``: default the world's own, else the XML's camera (still). Intrinsics are the XML sensor's
    (every one it carries, :func:`bslam.render.camera.camera_for_scene`) scaled to ``width x height``
    (``height`` None keeps the aspect ratio), else 70 deg horizontal field of view. ``spp`` is rounded as the
    ``ldsampler`` does (to a power of 4, with one warning). Exposure: linear radiance is scaled so the median
    pixel is 0.18, then sRGB-encoded. ``yaw_deg`` turns the camera about the world's vertical axis
    (positive = left). Not a data-set renderer (see ``bslam render``): for looking at worlds only.
    """
    import cv2

    from bslam import geometry as geo
    from bslam.backend import mitsuba
    from bslam.render.camera import camera_for_scene, clip_for_scene, sampler_spp, sensor_dict
    from bslam.scenes.loader import load_scene

    if (width is not None and width < 1) or (height is not None and height < 1) or spp < 1:
        raise InputError(f"preview: width, height and spp must be >= 1, got {width}, {height}, {spp}")
    mi = mitsuba()
    h = load_scene(source, sun=sun, up_axis=up_axis)
    if trajectory is not None:
        tr = trajectory
    else:
        tr = h.default_trajectory() if h.has_default_trajectory else h.still_trajectory(1)
    if not -len(tr) <= frame < len(tr):
        raise InputError(f"preview: frame {frame} out of range (trajectory has {len(tr)} poses)")
    T = np.array(tr.T_world_cam[frame])
    T[:3, :3] = geo.rotation_about_axis([0.0, 0.0, 1.0], np.radians(yaw_deg)) @ T[:3, :3]
    cam = camera_for_scene(h, width, height, fallback=getattr(tr, "meta", {}).get("camera"))
    near, far = clip_for_scene(h)
    spp = sampler_spp("ldsampler", int(spp))
    from bslam.render.memory import check_render_memory

    check_render_memory(cam.width, cam.height, spp)  # before the render: a 100000 px wide preview is refused
    sensor = mi.load_dict(sensor_dict(cam, spp=spp, sampler="ldsampler", to_world=h.sensor_to_world(T)[0],
                                      near_clip=near, far_clip=far))
    from bslam.render.renderer import default_integrator_dict

    integ = mi.load_dict(default_integrator_dict(3))  # as frames are rendered (bslam_path: sun disc, clean sun)
    img = np.array(mi.render(h.scene, sensor=sensor, integrator=integ, spp=int(spp)))[..., :3]
    med = float(np.median(img.mean(axis=2)))
    x = np.clip(img * (0.18 / max(med, 1e-6)), 0.0, 1.0)
    from bslam.effects.photometric import srgb_encode

    srgb = srgb_encode(x)
    u8 = np.round(srgb * 255.0).astype(np.uint8)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(u8[..., ::-1]))
    if not ok:  # pragma: no cover
        raise InputError("preview: OpenCV could not encode the image")
    return atomic_write_bytes(Path(out_png), buf.tobytes())
