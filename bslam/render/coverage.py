"""Texture coverage: how much of a view gives a direct VO a usable intensity gradient.

A pixel is *useful* when its grey-level gradient magnitude (central differences on the average of
two renders with different seeds) exceeds both an absolute threshold and the noise floor, measured
as the 95th percentile of the same gradient taken on half the difference of the two renders (which
has the same noise variance as their mean but no signal). Coverage is reported per pixel and per
block (the fraction of ``block`` x ``block`` tiles holding at least ``min_frac`` useful pixels), with
sky pixels (no surface hit) counted separately.

Grey levels: linear radiance is scaled so the median non-sky pixel is 0.18 ("middle grey") and
encoded with the sRGB curve to 0..255, roughly what an auto-exposed camera delivers.
"""

from __future__ import annotations

import numpy as np

from bslam import geometry as geo

__all__ = ["grey_levels", "gradient_magnitude", "gradient_coverage", "render_coverage", "albedo_coverage"]


def grey_levels(rgb_linear: np.ndarray, scale: float) -> np.ndarray:
    """``(H,W)`` grey levels 0..255: Rec. 709 luminance times ``scale`` through the sRGB curve."""
    y = np.tensordot(np.asarray(rgb_linear, dtype=np.float64)[..., :3], [0.2126, 0.7152, 0.0722], axes=([-1], [0]))
    y = np.clip(y * scale, 0.0, 1.0)
    from bslam.effects.photometric import srgb_encode

    return 255.0 * srgb_encode(y)


def gradient_magnitude(g: np.ndarray) -> np.ndarray:
    """``|grad g|`` from central differences ``(g[i+1] - g[i-1]) / 2`` (zero on the border)."""
    gx = np.zeros_like(g)
    gy = np.zeros_like(g)
    gx[:, 1:-1] = 0.5 * (g[:, 2:] - g[:, :-2])
    gy[1:-1, :] = 0.5 * (g[2:, :] - g[:-2, :])
    return np.hypot(gx, gy)


def gradient_coverage(img_a, img_b, sky_mask=None, *, abs_thr: float = 3.0, block: int = 16,
                      min_frac: float = 0.05) -> dict:
    """Coverage figures for two renders ``(H,W,3)`` of the same view with different seeds.

    Returns a dict: ``pixel_coverage`` (useful / non-sky pixels), ``block_coverage`` (blocks with at
    least ``min_frac`` useful pixels / blocks that are mostly non-sky), ``sky_fraction``,
    ``threshold`` (grey levels per pixel actually used) and ``noise_grey`` (per-pixel noise std of
    the mean image, grey levels).
    """
    a = np.asarray(img_a, dtype=np.float64)
    b = np.asarray(img_b, dtype=np.float64)
    H, W = a.shape[:2]
    sky = np.zeros((H, W), bool) if sky_mask is None else np.asarray(sky_mask, bool)
    mean = 0.5 * (a + b)
    lum = np.tensordot(mean[..., :3], [0.2126, 0.7152, 0.0722], axes=([-1], [0]))
    med = float(np.median(lum[~sky])) if (~sky).any() else 1.0
    scale = 0.18 / max(med, 1e-6)
    return _coverage_stats(a, b, sky, scale, abs_thr=abs_thr, block=block, min_frac=min_frac)


def render_coverage(handle, T_world_cam, *, width: int = 128, height: int = 96, fov_x_deg: float | None = None,
                    spp: int = 16, sampler: str = "ldsampler", **kwargs) -> dict:
    """Render one view twice (seeds 0 and 1) with a fresh perspective sensor and return :func:`gradient_coverage`.

    ``handle`` is a :class:`~bslam.scenes.SceneHandle`; ``T_world_cam`` a CV pose in our world.
    """
    from bslam.backend import mitsuba

    mi = mitsuba()
    fov = fov_x_deg if fov_x_deg is not None else (handle.xml_camera.fov_x_deg if handle.xml_camera else 70.0)
    to_world = handle.T_scene_world @ geo.mitsuba_from_cv(T_world_cam)
    sensor = mi.load_dict({
        "type": "perspective", "fov": float(fov), "fov_axis": "x", "to_world": mi.ScalarTransform4f(to_world),
        "near_clip": 0.05, "far_clip": 5000.0,
        "sampler": {"type": sampler, "sample_count": spp},
        "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"}},
    })
    from bslam.render.renderer import default_integrator_dict

    integ = mi.load_dict(default_integrator_dict(3))  # the renderer's default path tracer
    a = np.array(mi.render(handle.scene, sensor=sensor, integrator=integ, spp=spp, seed=0))
    b = np.array(mi.render(handle.scene, sensor=sensor, integrator=integ, spp=spp, seed=1))
    # sky: primary rays through pixel centres that hit nothing
    T = np.asarray(to_world)
    f = width / 2.0 / np.tan(np.radians(fov) / 2.0)
    jj, ii = np.mgrid[0:height, 0:width]
    d_cam = np.stack([(ii + 0.5 - width / 2.0) / f, (jj + 0.5 - height / 2.0) / f, np.ones_like(ii, float)], -1)
    d_cv = d_cam.reshape(-1, 3)
    T_cv = geo.cv_from_mitsuba(T)
    d = d_cv @ T_cv[:3, :3].T
    o = np.broadcast_to(T_cv[:3, 3], d.shape)
    rays = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    sky = ~np.array(handle.scene.ray_intersect(rays).is_valid()).reshape(height, width)
    out = gradient_coverage(a, b, sky, **kwargs)
    out["image_mean"] = float(a.mean())
    return out


def albedo_coverage(handle, T_world_cam, *, width: int = 128, height: int = 96, fov_x_deg: float | None = None,
                    spp: int = 8, **kwargs) -> dict:
    """Coverage of the *texture* alone: :func:`gradient_coverage` on the surface albedo (``aov`` integrator).

    Lighting noise is absent (only anti-aliasing varies between the two seeds), so this measures
    what the world's textures offer; sky pixels have albedo 0 and are masked. Grey levels are the
    sRGB-encoded albedo luminance (scale 1).
    """
    from bslam.backend import mitsuba

    mi = mitsuba()
    fov = fov_x_deg if fov_x_deg is not None else (handle.xml_camera.fov_x_deg if handle.xml_camera else 70.0)
    to_world = handle.T_scene_world @ geo.mitsuba_from_cv(T_world_cam)
    sensor = mi.load_dict({
        "type": "perspective", "fov": float(fov), "fov_axis": "x", "to_world": mi.ScalarTransform4f(to_world),
        "near_clip": 0.05, "far_clip": 5000.0,
        "sampler": {"type": "ldsampler", "sample_count": spp},
        "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"}},
    })
    integ = mi.load_dict({"type": "aov", "aovs": "a:albedo,d:depth"})
    a = np.array(mi.render(handle.scene, sensor=sensor, integrator=integ, spp=spp, seed=0))
    b = np.array(mi.render(handle.scene, sensor=sensor, integrator=integ, spp=spp, seed=1))
    sky = a[..., 3] <= 0.0  # depth 0: no hit
    return _coverage_stats(a[..., :3], b[..., :3], sky, 1.0, **kwargs)


def _coverage_stats(a, b, sky, scale: float, *, abs_thr: float = 3.0, block: int = 16,
                    min_frac: float = 0.05) -> dict:
    """Coverage figures of two same-view renders at grey-level ``scale`` (see :func:`gradient_coverage`)."""
    H, W = a.shape[:2]
    ga, gb = grey_levels(a, scale), grey_levels(b, scale)
    gm, gd = 0.5 * (ga + gb), 0.5 * (ga - gb)
    grad, grad_noise = gradient_magnitude(gm), gradient_magnitude(gd)
    inner = np.zeros((H, W), bool)
    inner[1:-1, 1:-1] = True
    valid = inner & ~sky
    thr = max(abs_thr, float(np.percentile(grad_noise[valid], 95)) if valid.any() else 0.0)
    useful = (grad > thr) & valid
    nb_y, nb_x = H // block, W // block
    u = useful[: nb_y * block, : nb_x * block].reshape(nb_y, block, nb_x, block).mean(axis=(1, 3))
    s = sky[: nb_y * block, : nb_x * block].reshape(nb_y, block, nb_x, block).mean(axis=(1, 3))
    ground = s < 0.5
    return {
        "pixel_coverage": float(useful.sum() / max(valid.sum(), 1)),
        "block_coverage": float((u[ground] >= min_frac).mean()) if ground.any() else 0.0,
        "sky_fraction": float(sky.mean()),
        "threshold": thr,
        "noise_grey": float(gd[valid].std()),
    }
