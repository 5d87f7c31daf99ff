"""The denoiser's optical low-pass (issue 21): what it computes, and that it removes edge coverage noise."""

import numpy as np
import pytest

from bslam.errors import ConfigError
from bslam.render.denoise import DenoiseSettings, denoise_frame, optical_lowpass


def _flat_guides(h, w):
    A = np.full((h, w, 3), 0.5, np.float32)
    N = np.zeros((h, w, 3), np.float32)
    N[..., 2] = 1.0
    Z = np.ones((h, w), np.float32)
    return A, N, Z


def _gauss_reference(img, sigma):
    """Separable Gaussian written out: kernel radius 4 sigma, normalised, edges replicated."""
    r = int(4.0 * sigma + 0.5)
    x = np.arange(-r, r + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    k /= k.sum()
    p = np.pad(img.astype(np.float64), ((r, r), (r, r), (0, 0)), mode="edge")
    rows = sum(k[i] * p[i:i + img.shape[0]] for i in range(2 * r + 1))
    return sum(k[i] * rows[:, i:i + img.shape[1]] for i in range(2 * r + 1))


def test_lowpass_is_a_gaussian_of_the_guided_result_and_off_at_zero():
    rng = np.random.default_rng(3)
    h, w = 20, 28
    A, N, Z = _flat_guides(h, w)
    D = rng.random((h, w, 3)).astype(np.float32)
    off = DenoiseSettings(lowpass_sigma_px=0.0)
    # no noisy part: the delta part comes back bit for bit without the low-pass ...
    assert np.array_equal(denoise_frame(D, A, N, Z, off, delta=D), D)
    # ... and as the written-out Gaussian of it with the low-pass
    on = denoise_frame(D, A, N, Z, DenoiseSettings(lowpass_sigma_px=0.7), delta=D)
    np.testing.assert_allclose(on, _gauss_reference(D, 0.7), atol=2e-6)
    # with a noisy part too: low-pass(guided result), also without a delta channel
    L = D + 0.3 * rng.random((h, w, 3)).astype(np.float32)
    for delta in (D, None):
        g = denoise_frame(L, A, N, Z, off, delta=delta)
        np.testing.assert_allclose(denoise_frame(L, A, N, Z, DenoiseSettings(lowpass_sigma_px=0.5), delta=delta),
                                   _gauss_reference(g, 0.5), atol=2e-6)
    assert optical_lowpass(D, 0.0).dtype == np.float32


def test_lowpass_removes_edge_coverage_noise():
    """A sunlit/shadow step edge at a random sub-pixel position per row, seen with 4 stratified samples per pixel
    (2x2 jittered): the pixel's coverage is noisy. Against the exact coverage under the same low-pass, the error
    drops as for independent pixel noise (by the kernel's ``sqrt(sum k^2)``, 0.64 for 0.5 px), while a straight
    edge's 10-90 % rise stays within 2 px."""
    rng = np.random.default_rng(7)
    h, w, n = 64, 32, 2
    edge = 12.3 + 8.0 * rng.random(h)  # edge column per row (continuous pixel coordinates)
    cols = np.arange(w)
    exact = np.clip(edge[:, None] - cols[None, :], 0.0, 1.0)  # lit fraction of each pixel (lit left of the edge)
    jit = (np.arange(n)[None, None, :] + rng.random((h, w, n * n)).reshape(h, w, n, n)[..., 0]) / n
    xs = cols[None, :, None] + jit  # sample x positions, stratified in x
    noisy = (xs < edge[:, None, None]).mean(axis=2)
    E, Nz = exact[..., None].astype(np.float32), noisy[..., None].astype(np.float32)
    err0 = np.sqrt(np.mean((Nz - E) ** 2))
    err1 = np.sqrt(np.mean((optical_lowpass(Nz, 0.5) - optical_lowpass(E, 0.5)) ** 2))
    x = np.arange(-2, 3)
    k = np.exp(-0.5 * (x / 0.5) ** 2)
    k /= k.sum()
    factor = np.sum(k ** 2)  # sqrt(sum of the 2-D kernel's squared weights) = sum of the 1-D ones'
    assert factor == pytest.approx(0.64, abs=0.01)
    assert err1 < 1.1 * factor * err0, (err0, err1)
    # the edge stays sharp: a straight edge's 10-90 % rise grows by < 1.5 px
    step = np.zeros((4, w, 1), np.float32)
    step[:, : w // 2] = 1.0
    prof = optical_lowpass(step, 0.5)[0, :, 0]
    assert np.sum((prof > 0.1) & (prof < 0.9)) <= 2


@pytest.mark.parametrize("bad", [-0.1, float("nan"), 4.0, True, "0.5"])
def test_lowpass_setting_checked(bad):
    with pytest.raises(ConfigError, match="lowpass_sigma_px"):
        DenoiseSettings(lowpass_sigma_px=bad)


@pytest.mark.slow
def test_fresh_compile_and_cached_kernel_give_the_same_bytes(tmp_path):
    """The guided filter's numba kernel, compiled in a fresh cache and then loaded from it by a second process,
    gives byte-identical output: the first run after a clone renders the same frames as later runs."""
    import subprocess
    import sys

    script = tmp_path / "dn.py"
    script.write_text(
        "import sys, numpy as np\n"
        "from bslam.render.denoise import denoise_frame\n"
        "rng = np.random.default_rng(3)\n"
        "L = rng.random((48, 64, 3), dtype=np.float32)\n"
        "A = rng.random((48, 64, 3), dtype=np.float32) * 0.8 + 0.1\n"
        "N = rng.normal(size=(48, 64, 3)).astype(np.float32)\n"
        "N /= np.linalg.norm(N, axis=2, keepdims=True)\n"
        "Z = rng.random((48, 64), dtype=np.float32) + 1.0\n"
        "np.save(sys.argv[1], denoise_frame(L, A, N, Z))\n")
    env = {**__import__("os").environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba_cache")}
    for name in ("fresh.npy", "cached.npy"):
        subprocess.run([sys.executable, str(script), str(tmp_path / name)], check=True, env=env)
    fresh, cached = np.load(tmp_path / "fresh.npy"), np.load(tmp_path / "cached.npy")
    assert any((tmp_path / "numba_cache").rglob("*.nbc"))  # the second process did load a cached kernel
    assert fresh.tobytes() == cached.tobytes()


def test_serial_compilation_gives_the_parallel_kernels_bytes(monkeypatch):
    """The guided filter's rows run on numba's threads; its serial compilation (what a process forked after
    OpenMP's pool started runs: bslam.backend.parallel_kernel) gives the same bytes."""
    import bslam.render.denoise as dn

    rng = np.random.default_rng(5)
    L = rng.random((40, 56, 3), dtype=np.float32)
    A = rng.random((40, 56, 3), dtype=np.float32) * 0.8 + 0.1
    N = rng.normal(size=(40, 56, 3)).astype(np.float32)
    N /= np.linalg.norm(N, axis=2, keepdims=True)
    Z = rng.random((40, 56), dtype=np.float32) + 1.0
    par = denoise_frame(L, A, N, Z)
    monkeypatch.setattr(dn, "_atrous_level", dn._atrous_level.serial)
    ser = denoise_frame(L, A, N, Z)
    assert np.abs(par - L).max() > 1e-3  # the filter did something
    assert par.tobytes() == ser.tobytes()
