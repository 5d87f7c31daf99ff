"""DSO photometric calibration files: pcalib.txt, vignette.png and times.txt exposures round-trip."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from bslam.camera import Camera
from bslam.datasets.bslam_layout import read_times, write_times
from bslam.effects.calibration import (
    irradiance_from_image,
    read_pcalib,
    read_photometric_calibration,
    read_vignette,
    write_pcalib,
    write_vignette,
)
from bslam.effects.photometric import PhotometricSettings, SensorPipeline, inverse_response, vignette_map
from bslam.errors import FileFormatError, InputError
from bslam.fsutil import atomic_write_json


def test_pcalib_round_trip_and_format(tmp_path):
    g = inverse_response(PhotometricSettings(response="srgb"))
    p = write_pcalib(tmp_path / "pcalib.txt", g)
    text = p.read_text()
    assert text.endswith("\n") and text.count("\n") == 1 and "\r" not in text
    assert len(text.split()) == 256
    np.testing.assert_allclose(read_pcalib(p), g, rtol=1e-8, atol=1e-12)


def test_pcalib_longer_tables_are_read(tmp_path):
    (tmp_path / "p.txt").write_text(" ".join(str(v) for v in np.linspace(0, 1023, 1024)) + "\nignored line\n")
    assert read_pcalib(tmp_path / "p.txt").shape == (1024,)


@pytest.mark.parametrize("content,match", [
    ("1 2 3\n", "at least 256"),
    (" ".join(["1"] * 256) + "\n", "strictly increasing"),
    (" ".join(str(i) for i in range(255)) + " x\n", "not a number"),
    ("", "empty"),
    (" ".join(str(i) for i in range(255)) + " nan\n", "not finite"),
])
def test_pcalib_malformed(tmp_path, content, match):
    (tmp_path / "p.txt").write_text(content)
    with pytest.raises(FileFormatError, match=match) as ei:
        read_pcalib(tmp_path / "p.txt")
    assert "p.txt" in str(ei.value)


def test_pcalib_missing_and_writer_checks(tmp_path):
    with pytest.raises(FileFormatError, match="nope.txt"):
        read_pcalib(tmp_path / "nope.txt")
    with pytest.raises(FileFormatError):
        write_pcalib(tmp_path / "p.txt", np.arange(100.0))
    with pytest.raises(FileFormatError):
        write_pcalib(tmp_path / "p.txt", np.zeros(256))


def test_vignette_round_trip_16bit_and_8bit(tmp_path):
    cam = Camera.from_fov(80, 60, 70.0)
    V = vignette_map(cam, (-0.4, 0.1))
    p = write_vignette(tmp_path / "vignette.png", V)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (60, 80)
    back = read_vignette(p, (60, 80))
    assert np.max(np.abs(back - V)) <= 0.5 / 65535 + 1e-12
    cv2.imwrite(str(tmp_path / "v8.png"), np.round(V * 255).astype(np.uint8))
    assert np.max(np.abs(read_vignette(tmp_path / "v8.png") - V)) <= 0.5 / 255 + 1e-12
    with pytest.raises(FileFormatError, match="80x60"):
        read_vignette(p, (48, 64))
    with pytest.raises(FileFormatError):
        read_vignette(tmp_path / "missing.png")
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(FileFormatError):
        read_vignette(tmp_path / "bad.png")
    with pytest.raises(InputError):
        write_vignette(tmp_path / "x.png", V * 1.5)


def test_sequence_calibration_round_trip_with_times(tmp_path):
    """pcalib + vignette from the pipeline, exposures through bslam.datasets.bslam_layout.write_times, read back together."""
    cam = Camera.from_fov(64, 48, 70.0)
    s = PhotometricSettings(exposure_mode="jitter", jitter_sigma=0.2, response="gamma", gamma=2.4,
                            vignette_coeffs=(-0.35,))
    pipe = SensorPipeline(s, cam, np.random.default_rng(4))
    exposures = [pipe.next_exposure(k)[0] for k in range(10)]
    t_s = np.arange(10) / 25.0
    write_times(tmp_path / "times.txt", t_s, exposures)
    atomic_write_json(tmp_path / "camera.json", cam.to_dict())
    pipe.write_calibration(tmp_path)
    g, V, ex = read_photometric_calibration(tmp_path)
    np.testing.assert_allclose(g, pipe.inverse_response(), rtol=1e-8)
    assert np.max(np.abs(V - pipe.vignette_map())) <= 0.5 / 65535 + 1e-12
    np.testing.assert_allclose(ex, exposures, atol=5e-7)  # 6 decimals in times.txt
    ids, t_back, _ = read_times(tmp_path / "times.txt")
    np.testing.assert_allclose(t_back, t_s, atol=1e-9)


def test_irradiance_from_image_undoes_the_model():
    """Frames of one scene at different exposures map back to the same irradiance (DSO mode 0)."""
    cam = Camera.from_fov(64, 48, 70.0)
    s = PhotometricSettings(exposure_mode="jitter", response="gamma", gamma=2.2, vignette_coeffs=(-0.3,),
                            jitter_sigma=0.3)
    pipe = SensorPipeline(s, cam, np.random.default_rng(0))
    Y = 0.05 + 0.5 * np.random.default_rng(1).random((48, 64)).astype(np.float32)
    L = np.repeat(Y[..., None], 3, axis=2)
    g, V = pipe.inverse_response(), pipe.vignette_map()
    for k in range(4):
        t, gain = pipe.next_exposure(k)
        img, _ = pipe.process(L, t, gain)
        B = irradiance_from_image(img, g, V, t * gain)
        # B = G^-1(I) / (V t) = 255 s L up to rounding of I: |dx/x| <= gamma * 0.5 / I (+ float slack)
        ok = (img > 5) & (img < 250)
        rel = np.abs(B[ok] / (255 * 0.1 * Y[ok]) - 1)
        assert ok.sum() > 1000 and np.all(rel <= 2.2 * 0.5 / img[ok] * 1.05 + 1e-5)
    with pytest.raises(InputError):
        irradiance_from_image(img.astype(np.float32), g)
    with pytest.raises(InputError):
        irradiance_from_image(img, g, V[:10])


def test_full_sequence_with_agc_round_trips_through_sequence_open(tmp_path):
    """Render loop as the renderer does it: frames, t*g in times.txt, calibration files; read back."""
    from bslam.datasets.bslam_layout import Sequence, write_sequence_header
    from bslam.datasets.images import write_frame_png
    from bslam.trajectory import straight

    cam = Camera.from_fov(64, 48, 70.0)
    s = PhotometricSettings(exposure_mode="agc", vignette_coeffs=(-0.25,), response="gamma", gamma=2.2,
                            exposure_max_ms=12.0, agc_rate_limit=0.5)
    pipe = SensorPipeline(s, cam, np.random.default_rng(0))
    gt = straight(n_frames=6)
    Y = np.random.default_rng(2).random((48, 64)).astype(np.float32) * 0.02  # dark: AGC uses gain
    L = np.repeat(Y[..., None], 3, axis=2)
    imgs, dso_t = [], []
    for k in range(6):
        t, g = pipe.next_exposure(k)
        img, st = pipe.process(L, t, g)
        imgs.append(img)
        dso_t.append(st["dso_exposure_ms"])
    assert st["gain"] > 1.0 and st["exposure_ms"] == 12.0  # exposure at its limit, gain took over
    assert dso_t[-1] > 1.5 * dso_t[0]  # the frames really differ in t*g
    write_sequence_header(tmp_path, cam, gt, {"photometric": pipe.metadata()}, exposure_ms=dso_t)
    for k, img in enumerate(imgs):
        write_frame_png(tmp_path / "frames" / f"{k:06d}.png", img)
    pipe.write_calibration(tmp_path)
    seq = Sequence.open(tmp_path)
    assert seq.pcalib_path is not None and seq.vignette_path is not None
    np.testing.assert_allclose(seq.exposure_ms, dso_t, atol=5e-7)
    g, V, _ = read_photometric_calibration(tmp_path)
    # every frame maps back to the same irradiance despite different t*g
    B = [irradiance_from_image(seq.load_frame(k), g, V, seq.exposure_ms[k]) for k in range(6)]
    ok = (imgs[0] > 30) & (imgs[-1] > 30) & (imgs[0] < 250) & (imgs[-1] < 250)
    assert ok.sum() > 500
    assert np.median(np.abs(B[-1][ok] / B[0][ok] - 1)) < 0.02
