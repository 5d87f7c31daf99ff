"""How much memory a render needs, and refusing one that cannot fit before any work starts.

:func:`estimate_render_bytes` is a model fitted to peak resident memory measured with the shipped
``city_loop`` world on the LLVM variant (one process, ``bslam render``-style, one frame):

======================  ==========  =================  ==========
image                   spp         timing             peak RSS
======================  ==========  =================  ==========
160x120                 4           global shutter     415 MB
640x480                 4 / 16      global shutter     434 / 428 MB
1280x960                4           global shutter     485 MB
2560x1920               4           global shutter     686 MB
640x480                 16          RS + blur, 4 taps  515 MB
2560x1920               4           RS + blur, 4 taps  925 MB
======================  ==========  =================  ==========

A plain frame's kernel keeps no per-sample arrays (the cost does not grow with spp): about 54 bytes per
pixel (film, the float64 photometric pipeline, PNG encoding) on top of ~420 MB of runtime and scene.
A time-sampled frame (rolling shutter, motion blur) evaluates radiance per (pixel, sample) before the
box sum: 12-18 bytes per sample more. The model rounds these up (64 B/px, 16 B/sample, 512 MiB base);
the denoiser adds its feature channels. It is an estimate for refusing absurd sizes (``--width 100000``)
at once, not a promise that a size just below the limit renders.
"""

from __future__ import annotations

import math
import os

from bslam.errors import RenderError

__all__ = ["BASE_BYTES", "PER_PIXEL_BYTES", "PER_SAMPLE_BYTES_TIMED", "estimate_render_bytes",
           "machine_memory_bytes", "check_render_memory", "effective_spp"]

BASE_BYTES = 512 << 20  #: Mitsuba/LLVM runtime and a shipped world (measured ~420 MB before the first frame)
PER_PIXEL_BYTES = 64  #: film, float64 photometric pipeline, PNG encoding (measured ~54 B/px)
PER_SAMPLE_BYTES_TIMED = 16  #: time-sampled frames: radiance per (pixel, sample) before the box sum (12-18 B)
DENOISE_PER_PIXEL_BYTES = 8 * 3 * 10  #: feature-guided denoiser: ~10 float64 RGB-sized buffers

_GIB = float(1 << 30)


def _is_prime(p: int) -> bool:
    return p > 1 and all(p % d for d in range(2, math.isqrt(p) + 1))


def effective_spp(sampler: str, spp: int) -> int:
    """Samples per pixel a Mitsuba sampler really takes, without asking Mitsuba (the rules of Mitsuba 3.9, checked
    against :func:`bslam.render.camera.sampler_spp` in the tests): ``ldsampler`` the next power of 4 (at least 4),
    ``stratified`` the next square, ``multijitter`` ``m ceil(spp / m)`` with ``m = isqrt(spp)`` (5 -> 6, 7 -> 8,
    10 -> 12), ``orthogonal`` the square of the next prime >= ``sqrt(spp)`` (1 -> 4, 5 -> 9, 10 -> 25)."""
    spp = max(1, int(spp))
    if sampler == "ldsampler":
        return 4 ** max(1, math.ceil(math.log(spp, 4) - 1e-12))
    r = math.isqrt(spp)
    if sampler == "stratified":
        return spp if r * r == spp else (r + 1) ** 2
    if sampler == "multijitter":
        return r * -(-spp // r)
    if sampler == "orthogonal":
        p = r if r * r == spp else r + 1
        while not _is_prime(p):
            p += 1
        return p * p
    return spp


def estimate_render_bytes(width: int, height: int, spp: int, sampler: str = "ldsampler", timed: bool = False,
                          denoise: bool = False) -> int:
    """Estimated peak memory [bytes] of rendering ``width x height`` frames (see the module doc)."""
    px = int(width) * int(height)
    est = BASE_BYTES + PER_PIXEL_BYTES * px
    if timed:
        est += PER_SAMPLE_BYTES_TIMED * px * effective_spp(sampler, spp)
    if denoise:
        est += DENOISE_PER_PIXEL_BYTES * px
    return int(est)


def machine_memory_bytes() -> int | None:
    """Physical memory of the machine [bytes], or the cgroup (container) limit when that is lower."""
    total = None
    try:
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        pass
    for p in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(p, encoding="ascii") as f:
                v = f.read().strip()
        except OSError:
            continue
        if v.isdigit() and int(v) < (1 << 60):
            total = int(v) if total is None else min(total, int(v))
    return total


def check_render_memory(width: int, height: int, spp: int, sampler: str = "ldsampler", timed: bool = False,
                        denoise: bool = False, available: int | None = None) -> int:
    """Raise :class:`RenderError` when the estimated memory exceeds the machine's; returns the estimate.

    ``available`` overrides :func:`machine_memory_bytes` (tests). Unknown machine memory: no check.
    """
    est = estimate_render_bytes(width, height, spp, sampler, timed, denoise)
    mem = machine_memory_bytes() if available is None else int(available)
    if mem is not None and est > mem:
        parts = [f"{width}x{height} px", f"{effective_spp(sampler, spp)} spp ({sampler})"]
        if timed:
            parts.append("time-sampled (rolling shutter / motion blur)")
        if denoise:
            parts.append("denoised")
        raise RenderError(f"a render of {', '.join(parts)} needs about {est / _GIB:.1f} GiB of memory "
                          f"(estimate: bslam.render.memory), more than this machine's {mem / _GIB:.1f} GiB; "
                          "use a smaller image, fewer samples or no time sampling")
    return est
