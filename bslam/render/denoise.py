"""Feature-guided denoising of path-traced frames (optional; off by default).

Monte Carlo noise in street scenes is mostly *lighting* noise (sky light in the shade), while texture
detail - what a direct VO tracks - lives in the surface albedo. So the frame is demodulated, filtered
and remodulated:

0. Edge refinement (``edge_spp = K > 0``, off by default; issue 29): the first pass is filtered (steps 1-4), the
   ``edge_share`` of its pixels with the strongest gradients (:func:`edge_pixels`) are rendered again with ``K`` more
   samples of an independent seed (:func:`edge_seed`), and those pixels take the plain mean of all their samples
   instead of the filtered value. These are the geometric and sun-shadow edges, whose coverage noise the filter
   cannot remove (step 4) and where a direct VO picks its points: on downtown_loop the filtered 4-spp frames' error
   there was 6.6 grey levels RMS against 16 spp's 5.0, with six times as many pixels more than 30 off
   (``benchmarks/frame_noise.py``).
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

5. Matched sampling noise (``noise_spp = M > 0``, off by default; issue 29): after the low-pass, every pixel gets
   Gaussian noise with the variance an ``M``-sample render of it would have, estimated from the frame's own ``n``
   samples: ``L'' = L' + sqrt(s^2 / M) z`` (the same ``z ~ N(0, 1)`` in R, G and B: grey noise), with
   ``s^2 = n / (n - 1) max(m2 - Y^2, 0)`` the unbiased sample variance of the pixel's luminance (``Y`` the Rec. 709
   luminance of the raw pixel mean, ``m2`` the pixel mean of the samples' squared luminance: ``bslam_path``'s
   ``second_moment`` AOV). So the noise lies where a render with more samples still has it - on geometric and
   sun-shadow edges (coverage) and in the sky-lit shade - and not on sunlit flat surfaces, as a camera's or a
   16-spp frame's noise does; ``z`` comes from the frame's render seed (:func:`matched_noise`). ``s^2 / M`` is the
   variance of ``M`` independent samples; a stratified sampler (``ldsampler``) gives an ``M``-sample render less
   noise than that. Why: upstream DSO's reset test is an absolute residual threshold (9 grey levels at its fourth
   keyframe) set for a camera's noise; on denoised 4-spp frames its wrong first maps stay below it (README,
   "Rendering").

Deterministic (numpy + a numba kernel; every pixel is computed independently). The filter is biased by design (it trades noise for a slight loss of
lighting detail below the kernel scale, not of texture detail); :func:`denoise_frame` returns the frame only.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from bslam.errors import ConfigError, InputError

__all__ = ["DenoiseSettings", "denoise_frame", "optical_lowpass", "matched_noise", "noise_rng", "edge_pixels",
           "edge_seed", "AOV_SPEC",
           "N_AOV_CHANNELS", "UPSTREAM_DSO_DENOISE"]

#: Mitsuba ``aov`` integrator channels requested for denoising (after RGB: albedo, shading normal, depth).
AOV_SPEC = "a:albedo,n:sh_normal,d:depth"
N_AOV_CHANNELS = 7

_B3 = (np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0).astype(np.float32)

try:
    from bslam.backend import numba_module, parallel_kernel

    _numba = numba_module()  # bslam's threading-layer order (bslam.backend)

    # every fast-math flag but "reassoc": with it a freshly compiled kernel and the same kernel loaded from numba's
    # cache round differently (1 ulp), so the first process after a clone rendered other bytes than later ones
    # (22 of the demo's 300 frames by one grey level at a pixel); without it they agree and run as fast
    _numba_njit = parallel_kernel(cache=True, fastmath={"nnan", "ninf", "nsz", "arcp", "contract", "afn"})
    _prange = _numba.prange
except ImportError:  # pragma: no cover - numba is a dependency; plain Python fallback is slow but correct
    def _numba_njit(f):
        return f

    _prange = range


@dataclass(frozen=True)
class DenoiseSettings:
    """Parameters of the guided a-trous filter (see the module docstring); ``n_levels = 0``: no guided filter,
    only the optical low-pass (for frames without lighting noise, e.g. baked lighting). ``noise_spp``: 0 (default)
    or the sample count ``M`` whose sampling noise is added back after the filter (step 5 of the module docstring;
    needs ``bslam_path`` with path lighting). ``edge_spp``: 0 (default) or ``K`` more samples, unfiltered, for the
    ``edge_share`` of the pixels with the strongest gradients (step 0; ``bslam_path``, path lighting; not with
    ``noise_spp``)."""

    n_levels: int = 4
    sigma_n: float = 0.3
    sigma_z: float = 0.05
    sigma_c: float = 0.6
    albedo_min: float = 0.02
    sigma_delta_c: float = 100.0
    lowpass_sigma_px: float = 0.5
    noise_spp: int = 0
    edge_spp: int = 0
    edge_share: float = 0.1

    def __post_init__(self):
        e = self.edge_spp
        if isinstance(e, bool) or not isinstance(e, (int, np.integer)) or not 0 <= e <= 4096:
            raise ConfigError(f"DenoiseSettings.edge_spp must be an integer in [0, 4096] (0: off; K: K more samples "
                              f"for the strongest edges, step 0 of bslam.render.denoise), got {e!r}")
        object.__setattr__(self, "edge_spp", int(e))
        q = self.edge_share
        if isinstance(q, bool) or not isinstance(q, (int, float)) or not np.isfinite(q) or not 0 < q <= 1:
            raise ConfigError(f"DenoiseSettings.edge_share must be a number in (0, 1] (the share of the frame's "
                              f"pixels that get edge_spp more samples), got {q!r}")
        if e and self.noise_spp:
            raise ConfigError("DenoiseSettings: edge_spp and noise_spp cannot be combined (the matched noise assumes "
                              "the same sample count in every pixel)")
        m = self.noise_spp
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 0 <= m <= 4096:
            raise ConfigError(f"DenoiseSettings.noise_spp must be an integer in [0, 4096] (0: off; M: add the "
                              f"sampling noise of an M-sample render), got {m!r}")
        object.__setattr__(self, "noise_spp", int(m))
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
        if d["noise_spp"] == 0:  # without matched noise: the same settings (and hashes) as before it existed
            del d["noise_spp"]
        if d["edge_spp"] == 0:  # without edge refinement: the same settings (and hashes) as before it existed
            del d["edge_spp"], d["edge_share"]
        return d


#: the denoiser of the fast frames for upstream DSO (``bslam render --spp 4 --max-depth 2 --denoise --lowpass 0
#: --noise-spp 64``, issue 29): the guided filter without the optical low-pass, then the sampling noise of 64
#: independent samples - about what ldsampler's 16-spp frames carry (on city_loop the noise of 16 independent samples
#: measured 3.1x the variance of 16-spp frames from seed to seed). With it upstream DSO resets and initialises as on
#: 16-spp frames of the same poses (city_loop's right turn 1 reset, the centre lane 2, city_straight's right lane 4)
#: and tracks within 2x of them on issue 29's sequences (README, "Rendering"); with the low-pass kept (``noise_spp``
#: 32 or 64) or white grain instead it did not on every sequence. The built-in VO does not want the noise.
UPSTREAM_DSO_DENOISE = DenoiseSettings(lowpass_sigma_px=0.0, noise_spp=64)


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


def noise_rng(seed: int) -> np.random.Generator:
    """The generator of :func:`matched_noise` for the frame rendered with seed ``seed`` (its own stream: the render's
    samples are unchanged by it)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x6E6F6973])))


def matched_noise(img, L_raw, m2, n_spp: int, noise_spp: int, rng: np.random.Generator) -> np.ndarray:
    """Add the sampling noise of a ``noise_spp``-sample render to a filtered frame (step 5 of the module docstring).

    Parameters
    ----------
    img : (H, W, 3) filtered linear radiance
    L_raw : (H, W, 3) the unfiltered pixel means of the same ``n_spp`` samples
    m2 : (H, W) pixel means of the samples' squared Rec. 709 luminance
    n_spp : samples per pixel of ``L_raw`` (>= 2)
    noise_spp : ``M``, the sample count whose noise is added (>= 1)
    rng : generator of the noise (:func:`noise_rng` of the frame's seed)

    Returns
    -------
    (H, W, 3) float32: ``img + sqrt(s^2 / M) z``, ``s^2 = n / (n - 1) max(m2 - Y^2, 0)``, one ``z`` per pixel.
    """
    img = np.asarray(img, dtype=np.float32)
    L_raw = np.asarray(L_raw, dtype=np.float32)
    m2 = np.asarray(m2, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3 or L_raw.shape != img.shape or m2.shape != img.shape[:2]:
        raise InputError(f"matched_noise: shapes img {img.shape}, L_raw {L_raw.shape}, m2 {m2.shape}")
    if int(n_spp) < 2 or int(noise_spp) < 1:
        raise InputError(f"matched_noise: needs n_spp >= 2 and noise_spp >= 1, got {n_spp}, {noise_spp}")
    n = float(n_spp)
    y = L_raw @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
    var = np.maximum(m2 - y * y, np.float32(0.0)) * np.float32(n / (n - 1.0) / float(noise_spp))
    z = rng.standard_normal(m2.shape, dtype=np.float32)
    return img + (np.sqrt(var) * z)[..., None]


#: exponent of the display encoding in which :func:`edge_pixels` measures gradients (sRGB is about gamma 2.4)
EDGE_GAMMA = 1.0 / 2.4


def edge_pixels(Y, share: float) -> np.ndarray:
    """The pixels that get more samples and skip the filter (step 0 of the module docstring): the ``share`` of the
    frame with the strongest gradient of the filtered first pass after a display encoding.

    Parameters
    ----------
    Y : (H, W) linear luminance of the filtered first pass
    share : fraction of the pixels, in (0, 1]

    Returns
    -------
    (P,) int64 flat indices ``y * W + x``, ascending, ``P = max(1, round(share H W))``: the largest Sobel gradient
    magnitudes of ``max(Y, 0)^g`` (``g`` = :data:`EDGE_GAMMA`), so that dark and bright edges compare as in the 8-bit
    frame; a global gain (exposure) scales every gradient alike and changes no choice.
    """
    from scipy.ndimage import sobel

    Y = np.asarray(Y, dtype=np.float64)
    if Y.ndim != 2:
        raise InputError(f"edge_pixels: Y must be (H, W), got shape {Y.shape}")
    if isinstance(share, bool) or not 0 < float(share) <= 1:
        raise InputError(f"edge_pixels: share must be in (0, 1], got {share!r}")
    e = np.maximum(Y, 0.0) ** EDGE_GAMMA
    rank = np.hypot(sobel(e, axis=1, mode="nearest"), sobel(e, axis=0, mode="nearest")).ravel()
    p = max(1, int(round(float(share) * rank.size)))
    if p >= rank.size:
        return np.arange(rank.size, dtype=np.int64)
    top = np.argpartition(-rank, p - 1, kind="introselect")[:p]
    return np.sort(top).astype(np.int64)


def edge_seed(seed: int) -> int:
    """Sampler seed of the refinement pass of the frame rendered with ``seed`` (its samples independent of the first
    pass's)."""
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x65646765]).generate_state(1)[0])


def optical_lowpass(img, sigma_px: float) -> np.ndarray:
    """Gaussian low-pass of an ``(H, W, C)`` frame over rows and columns (``sigma_px`` pixels, edges replicated);
    ``sigma_px = 0`` returns the frame unchanged (as float32)."""
    out = np.asarray(img, dtype=np.float32)
    if sigma_px <= 0:
        return out
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(out, sigma=(float(sigma_px), float(sigma_px), 0.0), mode="nearest", truncate=4.0)
