"""Feature-guided denoising of path-traced frames (optional; off by default).

Monte Carlo noise in street scenes is mostly *lighting* noise (sky light in the shade), while texture
detail - what a direct VO tracks - lives in the surface albedo. So the frame is demodulated, filtered
and remodulated:

1. ``E = L / max(A, a_min)``: irradiance-like signal from radiance ``L`` and the albedo ``A`` of the
   primary hit (both averaged over the same pixel samples; pixels without a surface, e.g. the sky, keep ``L``).
2. ``E`` is smoothed by an edge-avoiding a-trous wavelet filter: ``n_levels`` passes of the 5x5 B3-spline
   kernel ``h = [1, 4, 6, 4, 1] / 16`` with holes of ``2^i`` pixels; each tap ``q`` of pixel ``p`` is weighted
   ``h(dx) h(dy) w_n w_z w_c`` with
   ``w_n = exp(-|n_p - n_q|^2 / sigma_n^2)`` (shading normals),
   ``w_z = exp(-(z_p - z_q)^2 / (sigma_z z_p)^2)`` (relative depth),
   ``w_c = exp(-(log Y_p - log Y_q)^2 / (sigma_c 2^-i)^2)`` (log luminance of ``E``: keeps sun/shadow edges);
   the result is ``sum w E_q / sum w``.
3. ``L' = A * E_filtered`` on surface pixels.
4. Optical low-pass: ``L'`` (sun part included) is convolved with a Gaussian of ``lowpass_sigma_px`` pixels
   (0 = off). Why: at 4 spp the strongest noise sits on geometric edges and sun-shadow edges, where a pixel's
   few samples split between two surfaces (coverage noise of the box pixel filter). The guided filter cannot
   remove it - it stops at normal/depth edges and keeps the sun part as it is - and these edges are exactly
   where a direct VO such as upstream DSO picks its points. Measured on ``city_straight`` (640x480, max depth 2,
   against 256 spp): RMS error on DSO-like points 9.1 grey levels with the guided filter alone (16 spp, no
   filter: 5.9) although the whole-frame RMSE is lower (3.3 vs 4.3); DSO's initialiser rejects frames whose
   photometric RMSE exceeds 9-13 grey levels (two frames' noise add), so it reset and diverged. With the default
   0.5 px the error on those points is 5.2 grey levels against a reference under the same low-pass, and upstream
   DSO initialises at once and tracks that sequence as well as at 16 spp (``python benchmarks/vo.py``, render
   settings table). The price: image gradients about 14 % lower than a sharp render's, as behind a real
   camera's optical low-pass. (The centre lane of that street is not a frame problem: there DSO's initialiser
   converges to a wrong map - its translation tilted 35-55 deg off the true forward motion, traded against a
   growing pitch/yaw - from any start before about frame 28, on every setting tried (16 spp, 16 spp + this
   low-pass, 64 spp, 4 spp + denoise); whether DSO keeps it depends only on whether the photometric RMSE at its
   fourth keyframe lands above its reset threshold of 9 grey levels, which the noisier 16-spp frames happen to
   reach. At 8 m/s instead of 5 m/s it initialises right on these frames. See the README, "Rendering".)

Deterministic (numpy + a numba kernel; every pixel is computed independently). The filter is biased by design (it trades noise for a slight loss of
lighting detail below the kernel scale, not of texture detail); :func:`denoise_frame` returns the frame only.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from bslam.errors import ConfigError, InputError

__all__ = ["DenoiseSettings", "denoise_frame", "optical_lowpass", "AOV_SPEC", "N_AOV_CHANNELS"]

#: Mitsuba ``aov`` integrator channels requested for denoising (after RGB: albedo, shading normal, depth).
AOV_SPEC = "a:albedo,n:sh_normal,d:depth"
N_AOV_CHANNELS = 7

_B3 = (np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0).astype(np.float32)

try:
    import numba as _numba

    # every fast-math flag but "reassoc": with it a freshly compiled kernel and the same kernel loaded from numba's
    # cache round differently (1 ulp), so the first process after a clone rendered other bytes than later ones
    # (22 of the demo's 300 frames by one grey level at a pixel); without it they agree and run as fast
    _numba_njit = _numba.njit(cache=True, parallel=True, fastmath={"nnan", "ninf", "nsz", "arcp", "contract", "afn"})
    _prange = _numba.prange
except ImportError:  # pragma: no cover - numba is a dependency; plain Python fallback is slow but correct
    def _numba_njit(f):
        return f

    _prange = range


@dataclass(frozen=True)
class DenoiseSettings:
    """Parameters of the guided a-trous filter (see the module docstring); ``n_levels = 0``: no guided filter,
    only the optical low-pass (for frames without lighting noise, e.g. baked lighting)."""

    n_levels: int = 4
    sigma_n: float = 0.3
    sigma_z: float = 0.05
    sigma_c: float = 0.6
    albedo_min: float = 0.02
    sigma_delta_c: float = 100.0
    lowpass_sigma_px: float = 0.5

    def __post_init__(self):
        if not isinstance(self.n_levels, (int, np.integer)) or not 0 <= self.n_levels <= 6:
            raise ConfigError(f"DenoiseSettings.n_levels must be an integer in [0, 6] (0: the optical low-pass "
                              f"alone), got {self.n_levels!r}")
        lp = self.lowpass_sigma_px
        if isinstance(lp, bool) or not isinstance(lp, (int, float)) or not np.isfinite(lp) or not 0 <= lp <= 3:
            raise ConfigError(f"DenoiseSettings.lowpass_sigma_px must be a number in [0, 3] (pixels), got {lp!r}")
        for k in ("sigma_n", "sigma_z", "sigma_c", "albedo_min", "sigma_delta_c"):
            v = getattr(self, k)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise ConfigError(f"DenoiseSettings.{k} must be a finite number > 0, got {v!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["lowpass_sigma_px"] == 0:  # without the low-pass: the same settings (and hashes) as before it existed
            del d["lowpass_sigma_px"]
        return d


@_numba_njit
def _atrous_level(E, logY, N, Z, surface, step, inv_n, inv_z, inv_c, out):  # pragma: no cover - numba
    H, W = Z.shape
    for y in _prange(H):
        for x in range(W):
            if not surface[y, x]:
                out[y, x, 0] = E[y, x, 0]
                out[y, x, 1] = E[y, x, 1]
                out[y, x, 2] = E[y, x, 2]
                continue
            zp = Z[y, x]
            a0 = np.float32(0.0)
            a1 = np.float32(0.0)
            a2 = np.float32(0.0)
            ws = np.float32(0.0)
            for iy in range(5):
                qy = min(max(y + (iy - 2) * step, 0), H - 1)
                for ix in range(5):
                    qx = min(max(x + (ix - 2) * step, 0), W - 1)
                    if not surface[qy, qx]:
                        continue
                    dn = ((N[y, x, 0] - N[qy, qx, 0]) ** 2 + (N[y, x, 1] - N[qy, qx, 1]) ** 2
                          + (N[y, x, 2] - N[qy, qx, 2]) ** 2)
                    dz = ((zp - Z[qy, qx]) / zp) ** 2
                    dc = (logY[y, x] - logY[qy, qx]) ** 2
                    w = _B3[iy] * _B3[ix] * np.exp(-(dn * inv_n + dz * inv_z + dc * inv_c))  # h w_n w_z w_c
                    a0 += w * E[qy, qx, 0]
                    a1 += w * E[qy, qx, 1]
                    a2 += w * E[qy, qx, 2]
                    ws += w
            out[y, x, 0] = a0 / ws
            out[y, x, 1] = a1 / ws
            out[y, x, 2] = a2 / ws


def _log_luminance(E):
    return np.log(np.maximum(E @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32), 1e-4)).astype(np.float32)


def denoise_frame(L, albedo, normal, depth, settings: DenoiseSettings | None = None, delta=None) -> np.ndarray:
    """Denoise one frame.

    Parameters
    ----------
    L : (H, W, 3) linear radiance
    albedo : (H, W, 3) primary-hit albedo (0 where no surface)
    normal : (H, W, 3) primary-hit shading normal (world, unit; 0 where no surface)
    depth : (H, W) primary-hit distance [scene units] (0 where no surface)
    settings : filter parameters
    delta : (H, W, 3) or None: the part of ``L`` without sampling noise (delta lights at the camera vertex,
        the ``delta`` AOV of :mod:`bslam.render.integrator`); it is kept as it is and only ``L - delta`` is
        filtered (``sigma_delta_c`` replaces ``sigma_c``: sun/shadow edges are then in ``delta``)

    Returns
    -------
    (H, W, 3) float32 radiance.
    """
    s = settings or DenoiseSettings()
    if delta is not None:
        D = np.ascontiguousarray(delta, dtype=np.float32)
        if D.shape != np.shape(L):
            raise InputError(f"denoise_frame: delta shape {D.shape} differs from L {np.shape(L)}")
        rest = np.asarray(L, dtype=np.float32) - D
        inner = replace(s, sigma_c=s.sigma_delta_c, lowpass_sigma_px=0.0)
        return optical_lowpass(D + denoise_frame(rest, albedo, normal, depth, inner), s.lowpass_sigma_px)
    L = np.ascontiguousarray(L, dtype=np.float32)
    A = np.ascontiguousarray(albedo, dtype=np.float32)
    N = np.ascontiguousarray(normal, dtype=np.float32)
    Z = np.ascontiguousarray(depth, dtype=np.float32)
    if L.ndim != 3 or L.shape[2] != 3 or A.shape != L.shape or N.shape != L.shape or Z.shape != L.shape[:2]:
        raise InputError(f"denoise_frame: shapes L {L.shape}, albedo {A.shape}, normal {N.shape}, depth {Z.shape}")
    surface = (Z > 0) & (A.max(axis=2) > 0)
    Ad = np.maximum(A, np.float32(s.albedo_min))
    E = np.ascontiguousarray(np.where(surface[..., None], L / Ad, L), dtype=np.float32)  # E = L / max(A, a_min)
    out = np.empty_like(E)
    for level in range(s.n_levels):
        inv_c = 1.0 / (s.sigma_c * 2.0 ** -level) ** 2
        _atrous_level(E, _log_luminance(E), N, Z, surface, 2 ** level, np.float32(1.0 / s.sigma_n ** 2),
                      np.float32(1.0 / s.sigma_z ** 2), np.float32(inv_c), out)
        E, out = out, E
    return optical_lowpass(np.where(surface[..., None], Ad * E, L), s.lowpass_sigma_px)  # L' = max(A, a_min) E


def optical_lowpass(img, sigma_px: float) -> np.ndarray:
    """Gaussian low-pass of an ``(H, W, C)`` frame over rows and columns (``sigma_px`` pixels, edges replicated);
    ``sigma_px = 0`` returns the frame unchanged (as float32)."""
    out = np.asarray(img, dtype=np.float32)
    if sigma_px <= 0:
        return out
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(out, sigma=(float(sigma_px), float(sigma_px), 0.0), mode="nearest", truncate=4.0)
