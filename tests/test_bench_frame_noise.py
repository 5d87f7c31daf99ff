"""benchmarks/frame_noise.py: frames' error against a reference, by the reference's gradient regions (issue 29)."""


import numpy as np
import pytest

from tests._scripts import load_script


@pytest.fixture(scope="module")
def fn():
    return load_script("benchmarks/frame_noise.py", "bench_frame_noise")


def _reference(rng, h=120, w=160):
    """A smooth ramp with a textured square: flat, mid and edge pixels."""
    yy, xx = np.mgrid[0:h, 0:w]
    ref = 60.0 + 0.3 * xx + 0.2 * yy
    ref[30:90, 40:120] += 60.0 + 20.0 * rng.random((60, 80))
    return ref


def test_regions_split_the_frame_by_gradient(fn):
    ref = _reference(np.random.default_rng(0))
    m = fn.gradient_regions(ref)
    assert sum(v.sum() for v in m.values()) == ref.size and not (m["flat"] & m["edge"]).any()
    assert m["edge"].mean() == pytest.approx(0.10, abs=0.01) and m["flat"].mean() == pytest.approx(0.60, abs=0.01)
    assert m["edge"][30:90, 40:120].mean() > 0.2 and not m["edge"][:20, :30].any()  # edges on the texture only


def test_gaussian_noise_is_recovered_in_every_region(fn):
    """Frames = reference + N(0, 5^2): RMS 5 in each region (chi-square bounds over ~95k pixels per frame set), and
    a heavier-tailed noise of the same RMS has many more pixels beyond 30 / 40 grey levels."""
    rng = np.random.default_rng(1)
    refs = [_reference(rng) for _ in range(4)]
    gauss = [r + rng.normal(0.0, 5.0, r.shape) for r in refs]
    t = fn.noise_table(refs, gauss)
    for k in fn.REGIONS:
        assert t[k][0] == pytest.approx(5.0, rel=0.03)
        assert t[k][1] < 1e-4  # P(|z| > 6) = 2e-9
    assert t["all"][1][20.0] == pytest.approx(6.3e-5, abs=1.5e-4)  # P(|z| > 4)
    # a scale mixture (10 % of the pixels at sigma 16, the rest at 3.5; RMS 6.1): P(|e| > 40) = 0.1 P(|z| > 2.5)
    # = 1.2e-3 per pixel, against 1e-15 for the Gaussian
    mix = [r + rng.normal(0.0, 5.0, r.shape) * np.where(rng.random(r.shape) < 0.1, 3.2, 0.7) for r in refs]
    tm = fn.noise_table(refs, mix)
    assert tm["all"][0] == pytest.approx(5.0 * np.sqrt(0.1 * 3.2 ** 2 + 0.9 * 0.7 ** 2), rel=0.03)
    assert tm["all"][1][40.0] > 100 * max(t["all"][1][40.0], 1e-6)
    for k in fn.REGIONS:
        assert tm[k][1] > 0.002


def test_mismatched_inputs_are_refused(fn):
    r = np.zeros((10, 12))
    with pytest.raises(ValueError, match="2 reference frames and 1 frames"):
        fn.noise_table([r, r], [r])
    with pytest.raises(ValueError, match="shape"):
        fn.noise_table([r], [np.zeros((10, 11))])


def test_cli_prints_one_row_per_setting(fn, tmp_path, capsys):
    import cv2

    rng = np.random.default_rng(2)
    for name in ("ref", "a", "b"):
        (tmp_path / name / "frames").mkdir(parents=True)
    for k in range(4):
        ref = _reference(rng)
        for name, sigma in (("ref", 0.0), ("a", 3.0), ("b", 8.0)):
            img = np.clip(np.rint(ref + rng.normal(0.0, sigma, ref.shape) if sigma else ref), 0, 255)
            cv2.imwrite(str(tmp_path / name / "frames" / f"{k:06d}.png"), img.astype(np.uint8))
    assert fn.main([str(tmp_path / "ref"), f"a={tmp_path / 'a'}", f"b={tmp_path / 'b'}", "--frames", "4",
                    "--step", "1"]) == 0
    rows = {ln.split()[0]: [float(x) for x in ln.split()[1:]] for ln in capsys.readouterr().out.splitlines()[3:]}
    assert rows["a"][0] == pytest.approx(3.0, rel=0.1) and rows["b"][0] == pytest.approx(8.0, rel=0.1)
    (tmp_path / "a" / "frames" / "000003.png").unlink()
    with pytest.raises(SystemExit):
        fn.main([str(tmp_path / "ref"), f"a={tmp_path / 'a'}", "--frames", "4", "--step", "1"])
    assert "lacks 1 of the compared frames (first 000003.png)" in capsys.readouterr().err
