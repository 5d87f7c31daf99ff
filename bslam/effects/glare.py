"""Lens glare: bloom (veiling glare) around very bright pixels and ghost flares, in linear radiance.

Model (applied to the linear radiance ``L`` that reaches the sensor, before vignetting, exposure and
noise, because glare is light scattered inside the lens):

* bright part ``B(x) = max(L(x) - threshold, 0)`` per channel (radiance units of the renderer);
* bloom: ``L'(x) = L(x) + strength * (P * B)(x)`` with the point spread function
  ``P = sum_i w_i G_{sigma_i}`` (normalised Gaussians, ``sum w_i = 1``), so the halo carries
  ``strength * sum(B)`` of energy (less what falls outside the image). The core is not dimmed:
  it is saturated anyway;
* ghosts: for a light source at pixel ``s`` (``sun_pixel`` if the renderer knows the sun's
  projection, else the ``B``-weighted centroid) and the image centre ``c``, ghost ``j`` is a soft
  disc of radius ``r_j`` (soft rim of width ``0.3 r_j``) centred at ``c + a_j (s - c)`` carrying
  ``ghost_strength`` times the per-channel mean of ``sum(B)``, tinted by ``ghost_tint``.

Without pixels above ``threshold`` the radiance is returned unchanged (as a copy). Pixel sizes are
given for a 640 px wide image and scale with the image width. Each Gaussian is evaluated only on
the bounding box of the bright pixels grown by its 4-sigma kernel radius (exact), and large ones on
an area-downsampled crop upsampled bilinearly (within ~5 % of the peak), so a 640x480 RGB frame
with the sun in view takes a few milliseconds.
Pure numpy/OpenCV, deterministic.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from bslam.errors import ConfigError, InputError

__all__ = ["GlareSettings", "apply_glare", "bright_part", "bloom", "sun_pixel_from_direction"]

_REFERENCE_WIDTH = 640.0


@dataclass(frozen=True)
class GlareSettings:
    """Glare parameters (off by default).

    Attributes
    ----------
    enabled : bool
        Apply glare at all.
    threshold : float
        Radiance (renderer units, per channel) above which light produces glare. With the default
        sensor (``sensitivity_per_ms = 0.1``, 10 ms) radiance 1 is white, so 10 means "10x brighter
        than white", e.g. the sun disc.
    strength : float
        Fraction of the above-threshold energy spread into the bloom halo.
    sigmas_px : tuple of float
        Standard deviations [px at 640 px width] of the Gaussians of the bloom PSF.
    weights : tuple of float
        Relative weights of those Gaussians (normalised to sum 1).
    ghost_strength : float
        Fraction of the above-threshold energy in each ghost disc (0 disables ghosts).
    ghost_positions : tuple of float
        ``a_j``: ghost centre ``c + a_j (s - c)`` along the line through the source ``s`` and the
        image centre ``c`` (negative: on the opposite side of the centre).
    ghost_radii_px : tuple of float
        Ghost radii [px at 640 px width], one per position.
    ghost_tint : tuple of float
        RGB multiplier of the ghosts (gray images use its Rec. 709 luminance).
    """

    enabled: bool = False
    threshold: float = 10.0
    strength: float = 0.03
    sigmas_px: tuple = (2.0, 8.0, 32.0)
    weights: tuple = (0.5, 0.3, 0.2)
    ghost_strength: float = 2e-4
    ghost_positions: tuple = (-0.35, -0.7, 0.45, -1.25)
    ghost_radii_px: tuple = (14.0, 30.0, 8.0, 45.0)
    ghost_tint: tuple = (0.85, 1.0, 0.75)

    def __post_init__(self):
        for k in ("sigmas_px", "weights", "ghost_positions", "ghost_radii_px", "ghost_tint"):
            v = getattr(self, k)
            try:
                t = tuple(float(x) for x in (v if isinstance(v, (list, tuple, np.ndarray)) else [v]))
            except (TypeError, ValueError):
                raise ConfigError(f"glare.{k} must be a list of numbers, got {v!r}") from None
            if not all(math.isfinite(x) for x in t):
                raise ConfigError(f"glare.{k} must be finite, got {v!r}")
            object.__setattr__(self, k, t)
        for k in ("threshold", "strength", "ghost_strength"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"glare.{k} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, k, float(v))
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"glare.enabled must be true or false, got {self.enabled!r}")
        if len(self.sigmas_px) == 0 or len(self.sigmas_px) != len(self.weights):
            raise ConfigError("glare.sigmas_px and glare.weights must be non-empty and of equal length, got "
                              f"{len(self.sigmas_px)} and {len(self.weights)}")
        if min(self.sigmas_px) <= 0 or min(self.weights) < 0 or sum(self.weights) <= 0:
            raise ConfigError("glare.sigmas_px must be > 0 and glare.weights >= 0 with a positive sum")
        if len(self.ghost_positions) != len(self.ghost_radii_px):
            raise ConfigError("glare.ghost_positions and glare.ghost_radii_px must have equal length, got "
                              f"{len(self.ghost_positions)} and {len(self.ghost_radii_px)}")
        if self.ghost_radii_px and min(self.ghost_radii_px) <= 0:
            raise ConfigError("glare.ghost_radii_px must be > 0")
        if len(self.ghost_tint) != 3:
            raise ConfigError(f"glare.ghost_tint must have 3 values (RGB), got {len(self.ghost_tint)}")

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict, source: str = "glare") -> GlareSettings:
        """Build from a mapping (e.g. a TOML table); unknown keys raise :class:`ConfigError`."""
        if not isinstance(d, dict):
            raise ConfigError(f"{source}: glare settings must be a table, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"{source}: unknown glare key(s) {unknown}; known: {sorted(known)}")
        try:
            return cls(**d)
        except ConfigError as e:
            raise ConfigError(f"{source}: {e}") from None


def bright_part(radiance: np.ndarray, threshold: float) -> np.ndarray:
    """``B = max(L - threshold, 0)`` as float32, same shape as ``radiance``."""
    return np.maximum(np.asarray(radiance, dtype=np.float32) - np.float32(threshold), np.float32(0.0))


def _gaussian(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur with zero padding (energy leaving the image is lost); pyramid for large sigma."""
    import cv2

    h, w = img.shape[:2]
    f = 1
    while sigma / (f * 2) >= 4.0 and min(h, w) // (f * 2) >= 8:
        f *= 2
    if f == 1:
        return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_CONSTANT)
    hs, ws = -(-h // f), -(-w // f)
    # pad to a multiple of f so INTER_AREA averages exact f x f blocks (mean, hence energy, preserved)
    pad = ((0, hs * f - h), (0, ws * f - w)) + (((0, 0),) if img.ndim == 3 else ())
    small = cv2.resize(np.pad(img, pad), (ws, hs), interpolation=cv2.INTER_AREA)
    s = sigma / f
    # blurring a block average and sampling back bilinearly adds ~ the variance of the block; remove it
    s = math.sqrt(max(s * s - 1.0 / 6.0, 0.25))
    small = cv2.GaussianBlur(small, (0, 0), sigmaX=s, sigmaY=s, borderType=cv2.BORDER_CONSTANT)
    big = cv2.resize(small, (ws * f, hs * f), interpolation=cv2.INTER_LINEAR)
    return big[:h, :w]


def _bright_bbox(img: np.ndarray, level: float):
    """``(r0, r1, c0, c1)`` of the pixels with any channel ``> level`` (half-open), or None."""
    h = img.shape[0]
    rows = np.flatnonzero(img.reshape(h, -1).max(axis=1) > level)  # contiguous reduction: fast
    if rows.size == 0:
        return None
    r0, r1 = int(rows[0]), int(rows[-1]) + 1
    band = img[r0:r1]
    colmax = band.max(axis=(0, 2)) if band.ndim == 3 else band.max(axis=0)
    cols = np.flatnonzero(colmax > level)
    return r0, r1, int(cols[0]), int(cols[-1]) + 1


def _accumulate_bloom(out: np.ndarray, b: np.ndarray, origin: tuple[int, int], settings: GlareSettings,
                      factor: float) -> None:
    """``out += factor * (P * B)`` where ``B`` is zero outside the crop ``b`` at ``origin`` (row, col).

    Each Gaussian is computed on the crop grown by its kernel radius (OpenCV truncates float
    kernels at 4 sigma), so the result equals the full-image convolution at a fraction of the cost.
    """
    h, w = out.shape[:2]
    scale = w / _REFERENCE_WIDTH
    wsum = float(sum(settings.weights))
    r0, c0 = origin
    r1, c1 = r0 + b.shape[0], c0 + b.shape[1]
    for sigma, wgt in zip(settings.sigmas_px, settings.weights):
        if wgt == 0:
            continue
        s = sigma * scale
        pad = int(math.ceil(4.0 * s)) + 2
        y0, y1, x0, x1 = max(0, r0 - pad), min(h, r1 + pad), max(0, c0 - pad), min(w, c1 + pad)
        crop = np.zeros((y1 - y0, x1 - x0) + b.shape[2:], np.float32)
        crop[r0 - y0:r1 - y0, c0 - x0:c1 - x0] = b
        out[y0:y1, x0:x1] += np.float32(factor * wgt / wsum) * _gaussian(crop, s)


def bloom(bright: np.ndarray, settings: GlareSettings) -> np.ndarray:
    """``P * B``: the bright part convolved with the normalised multi-Gaussian PSF (float32, same shape).

    ``sigmas_px`` are scaled by ``bright.shape[1] / 640``; light leaving the image is lost.
    """
    b = np.ascontiguousarray(bright, dtype=np.float32)
    out = np.zeros_like(b)
    box = _bright_bbox(b, 0.0)
    if box is not None:
        r0, r1, c0, c1 = box
        _accumulate_bloom(out, b[r0:r1, c0:c1], (r0, c0), settings, 1.0)
    return out


def _add_ghosts(out: np.ndarray, source_uv, energy: np.ndarray, settings: GlareSettings) -> None:
    """Add soft-edged ghost discs into ``out`` (in place; ``out`` is our own new array)."""
    h, w = out.shape[:2]
    scale = w / _REFERENCE_WIDTH
    c = np.array([w / 2.0, h / 2.0])
    s = np.asarray(source_uv, dtype=np.float64)
    tint = np.asarray(settings.ghost_tint, dtype=np.float64)
    if out.ndim == 2:
        tint = np.array([0.2126 * tint[0] + 0.7152 * tint[1] + 0.0722 * tint[2]])
    for a, r_ref in zip(settings.ghost_positions, settings.ghost_radii_px):
        r = r_ref * scale
        edge = max(1.5 * scale, 0.3 * r)  # soft rim (defocused aperture image)
        p = c + a * (s - c)  # ghost centre on the line through the source and the image centre
        u0, u1 = int(max(0, math.floor(p[0] - r - edge))), int(min(w, math.ceil(p[0] + r + edge)))
        v0, v1 = int(max(0, math.floor(p[1] - r - edge))), int(min(h, math.ceil(p[1] + r + edge)))
        if u0 >= u1 or v0 >= v1:
            continue
        uu = np.arange(u0, u1) + 0.5 - p[0]
        vv = np.arange(v0, v1) + 0.5 - p[1]
        d = np.sqrt(uu[None, :] ** 2 + vv[:, None] ** 2)
        disc = np.clip((r - d) / edge + 0.5, 0.0, 1.0)  # soft edge of width `edge`
        # radiance level so that the full disc carries ghost_strength * energy: level * pi r^2
        level = settings.ghost_strength * energy * tint / (math.pi * r * r)
        if out.ndim == 2:
            out[v0:v1, u0:u1] += (disc * level[0]).astype(np.float32)
        else:
            out[v0:v1, u0:u1, :] += (disc[..., None] * level[None, None, :]).astype(np.float32)


def apply_glare(radiance: np.ndarray, settings: GlareSettings, sun_pixel=None) -> tuple[np.ndarray, dict]:
    """Add bloom and ghost flares from pixels brighter than ``settings.threshold``.

    Parameters
    ----------
    radiance : (H, W) or (H, W, 3) array
        Linear radiance (renderer units); not modified.
    settings : GlareSettings
        ``settings.enabled`` is not checked here (the caller decides); see the module docstring.
    sun_pixel : (u, v) or None
        Continuous pixel coordinates of the light source (e.g. the projected sun direction); ghosts
        are placed along the line from it through the image centre. ``None``: the centroid of the
        bright part.

    Returns
    -------
    out : float32 array, same shape
        ``L + strength * (P * B) + ghosts``.
    info : dict
        ``bright_energy`` (sum of ``B`` over pixels and channels, radiance x px), ``bright_pixels``
        (count), ``source_uv`` (used source position or None).
    """
    L = np.asarray(radiance, dtype=np.float32)
    if L.ndim not in (2, 3) or (L.ndim == 3 and L.shape[2] != 3):
        raise InputError(f"radiance must be (H,W) or (H,W,3), got shape {L.shape}")
    box = _bright_bbox(L, settings.threshold)
    info = {"bright_energy": 0.0, "bright_pixels": 0, "source_uv": None}
    if box is None:
        return L.copy(), info
    r0, r1, c0, c1 = box
    B = bright_part(L[r0:r1, c0:c1], settings.threshold)  # B = 0 outside the bounding box
    mask = B.max(axis=2) > 0 if B.ndim == 3 else B > 0
    info["bright_pixels"] = int(np.count_nonzero(mask))
    out = L.copy()
    if settings.strength > 0:
        _accumulate_bloom(out, B, (r0, c0), settings, settings.strength)  # L' = L + strength (P * B)
    energy_ch = B.reshape(-1, B.shape[2]).sum(axis=0, dtype=np.float64) if B.ndim == 3 else np.array(
        [B.sum(dtype=np.float64)])
    total = float(energy_ch.sum())
    info["bright_energy"] = total
    if settings.ghost_strength > 0 and settings.ghost_positions:
        if sun_pixel is not None:
            src = (float(sun_pixel[0]), float(sun_pixel[1]))
            if not all(math.isfinite(x) for x in src):
                raise InputError(f"sun_pixel must be finite, got {sun_pixel!r}")
        else:
            wmap = B.sum(axis=2) if B.ndim == 3 else B
            vs, us = np.nonzero(mask)
            wts = wmap[vs, us].astype(np.float64)
            src = (float((us + c0 + 0.5) @ wts / wts.sum()), float((vs + r0 + 0.5) @ wts / wts.sum()))
        info["source_uv"] = src
        # ghosts carry the source's energy in gray (mean over channels), tinted
        _add_ghosts(out, src, total / energy_ch.size, settings)
    return out, info


def sun_pixel_from_direction(camera, T_world_cam, sun_direction_world) -> tuple[float, float] | None:
    """Continuous pixel ``(u, v)`` of a light at infinity, or None when it is behind the camera.

    Parameters
    ----------
    camera : bslam.camera.Camera
    T_world_cam : (4, 4) array
        Camera-to-world pose (CV camera axes).
    sun_direction_world : (3,) array
        Direction *towards* the sun in the world frame (any length > 0).

    Returns
    -------
    (u, v) or None
        ``d_cam = R^T d_world``; ``u = fx x/z + cx``, ``v = fy y/z + cy`` for ``z > 0``. The point
        may lie outside the image (ghosts still follow it); None for ``z <= 0``.
    """
    from bslam.geometry import validate_poses

    T = validate_poses(np.asarray(T_world_cam, dtype=np.float64).reshape(1, 4, 4), "T_world_cam")[0]
    d = np.asarray(sun_direction_world, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(d))
    if not math.isfinite(n) or n == 0:
        raise InputError(f"sun_direction_world must be a finite non-zero vector, got {d}")
    x, y, z = T[:3, :3].T @ (d / n)  # d_cam = R^T d_world
    if z <= 1e-9:
        return None
    return (float(camera.fx * x / z + camera.cx), float(camera.fy * y / z + camera.cy))
