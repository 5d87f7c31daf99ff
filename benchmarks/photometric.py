"""Cost of each photometric effect per 640x480 frame: ``python benchmarks/photometric.py``.

Prints one table: median milliseconds per frame of :meth:`SensorPipeline.process` with one effect
switched on at a time (and all together), and the ratio to the ideal pipeline, all measured in
this one run. The glare row uses a frame with a sun disc in view. Target: glare < 30 ms.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from bslam.camera import Camera
from bslam.effects.glare import GlareSettings, apply_glare
from bslam.effects.photometric import PhotometricSettings, SensorPipeline


def _scene(w: int, h: int, sun: bool) -> np.ndarray:
    rng = np.random.default_rng(0)
    L = (0.05 + rng.random((h, w, 3)) * 0.8).astype(np.float32)
    if sun:
        uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        L[(uu - 0.7 * w) ** 2 + (vv - 0.25 * h) ** 2 <= (0.01 * w) ** 2] = 2e4
    return L


def _time(fn, repeat: int) -> float:
    fn()  # warm-up (imports, allocations)
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(ts)


def run_benchmark(width: int = 640, height: int = 480, repeat: int = 15) -> list[tuple[str, float]]:
    """Median ms per frame for each configuration; returns ``[(name, ms), ...]`` (first row: ideal)."""
    cam = Camera.from_fov(width, height, 70.0)
    plain, sunny = _scene(width, height, False), _scene(width, height, True)
    configs = [
        ("ideal (sRGB, gray)", PhotometricSettings(), plain, True),
        ("ideal RGB output", PhotometricSettings(), plain, False),
        ("gamma response", PhotometricSettings(response="gamma", gamma=2.2), plain, True),
        ("vignette", PhotometricSettings(vignette_coeffs=(-0.3, 0.02)), plain, True),
        ("shot noise (Poisson)", PhotometricSettings(shot_noise=True), plain, True),
        ("shot noise (Gaussian)", PhotometricSettings(shot_noise=True, noise_model="gaussian"), plain, True),
        ("read noise", PhotometricSettings(read_noise_dn=1.0), plain, True),
        ("AGC", PhotometricSettings(exposure_mode="agc"), plain, True),
        ("glare (sun in view)", PhotometricSettings(glare=GlareSettings(enabled=True)), sunny, True),
        ("all (AGC+vig+Gauss noise+glare)", PhotometricSettings(
            exposure_mode="agc", vignette_coeffs=(-0.3,), shot_noise=True, noise_model="gaussian",
            read_noise_dn=1.0, glare=GlareSettings(enabled=True)), sunny, True),
    ]
    rows = []
    for name, s, L, gray in configs:
        pipe = SensorPipeline(s, cam, np.random.default_rng(0))
        k = [0]

        def step(pipe=pipe, L=L, gray=gray, k=k):
            t, g = pipe.next_exposure(k[0])
            pipe.process(L, t, g, gray=gray)
            k[0] += 1

        rows.append((name, _time(step, repeat)))
    gs = GlareSettings(enabled=True)
    rows.append(("apply_glare alone (RGB)", _time(lambda: apply_glare(sunny, gs), repeat)))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--repeat", type=int, default=15)
    a = ap.parse_args(argv)
    rows = run_benchmark(a.width, a.height, a.repeat)
    base = rows[0][1]
    print(f"photometric pipeline, {a.width}x{a.height}, median of {a.repeat} frames")
    print(f"{'effect':36s} {'ms/frame':>9s} {'x ideal':>8s}")
    for name, ms in rows:
        print(f"{name:36s} {ms:9.2f} {ms / base:8.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
