"""Auto exposure: convergence to the target, rate limit, limits and gain use, closed loop in the pipeline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bslam.camera import Camera
from bslam.effects.agc import agc_step, linearise_mean, split_exposure_gain
from bslam.effects.photometric import PhotometricSettings, SensorPipeline, inverse_response
from bslam.errors import InputError

CAM = Camera.from_fov(64, 48, 70.0)


def _textured(level, seed=0):
    """Constant-mean scene with texture (values level * [0.5, 1.5])."""
    r = np.random.default_rng(seed).random((48, 64, 1)).astype(np.float32)
    return np.repeat(level * (0.5 + r), 3, axis=2)


def _run(pipe, scenes):
    rows = []
    for k, L in enumerate(scenes):
        t, g = pipe.next_exposure(k)
        _, st = pipe.process(L, t, g)
        rows.append((t, g, st["mean_brightness"], st["saturated_fraction"]))
    return np.array(rows)


def test_agc_step_rate_limit_deadband_black():
    assert agc_step(10.0, 0.1, 0.2, loop_gain=1.0, rate_limit=0.5) == pytest.approx(15.0)  # limited
    assert agc_step(10.0, 0.1, 0.11, loop_gain=1.0, rate_limit=0.5) == pytest.approx(11.0)  # dead-beat
    assert agc_step(10.0, 0.4, 0.1, loop_gain=1.0, rate_limit=0.5) == pytest.approx(10.0 / 1.5)
    assert agc_step(10.0, 0.2, 0.1, loop_gain=0.5, rate_limit=1.0) == pytest.approx(10.0 * 0.5**0.5)
    assert agc_step(10.0, 0.0, 0.1, rate_limit=0.2) == pytest.approx(12.0)  # black frame: open up
    assert agc_step(10.0, 0.101, 0.1, deadband=0.02) == 10.0
    with pytest.raises(InputError):
        agc_step(0.0, 0.1, 0.1)
    with pytest.raises(InputError):
        agc_step(1.0, float("nan"), 0.1)


def test_split_prefers_exposure_then_gain():
    assert split_exposure_gain(8.0, 0.1, 20.0, 1.0, 16.0) == (8.0, 1.0)
    assert split_exposure_gain(60.0, 0.1, 20.0, 1.0, 16.0) == (20.0, 3.0)
    assert split_exposure_gain(1e4, 0.1, 20.0, 1.0, 16.0) == (20.0, 16.0)  # both at max
    assert split_exposure_gain(0.01, 0.1, 20.0, 1.0, 16.0) == (0.1, 1.0)  # both at min


def test_linearise_mean_inverts_response():
    s = PhotometricSettings(response="gamma", gamma=2.2)
    g = inverse_response(s)
    assert linearise_mean(128.0, g) == pytest.approx((128 / 255) ** 2.2, rel=1e-12)
    assert linearise_mean(127.5, g) == pytest.approx(0.5 * ((127 / 255) ** 2.2 + (128 / 255) ** 2.2))


@pytest.mark.parametrize("metering", ["image", "linear"])
def test_converges_to_target_then_tracks_10x_brightening_within_rate_limit(metering):
    r = 0.12
    s = PhotometricSettings(exposure_mode="agc", agc_target=100.0, agc_rate_limit=r, agc_loop_gain=0.7,
                            agc_metering=metering, exposure_ms=2.0, exposure_max_ms=40.0)
    pipe = SensorPipeline(s, CAM, np.random.default_rng(0))
    flat = np.full((48, 64, 3), 0.3, np.float32)
    scenes = [flat] * 60 + [flat * 10.0] * 80  # sudden 10x brighter (turning into the sun)
    rows = _run(pipe, scenes)
    total = rows[:, 0] * rows[:, 1]
    factors = total[1:] / total[:-1]
    assert np.all(factors <= 1 + r + 1e-12) and np.all(factors >= 1 / (1 + r) - 1e-12)  # never faster
    # converged before the step: uniform scene -> the 8-bit mean is within one level of the target
    assert abs(rows[59, 2] - 100.0) <= 1.0
    # the step: the brightness jumps, then the controller brings it back down...
    assert rows[60, 2] > 200
    assert abs(rows[-1, 2] - 100.0) <= 1.0
    # ... needing at least log(10)/log(1+r) frames (rate limit), and the final total is 1/10 of before
    n_needed = math.log(10) / math.log(1 + r)
    settle = np.flatnonzero(np.abs(rows[60:, 2] - 100.0) <= 1.0)[0]
    assert settle >= math.floor(n_needed)
    assert total[-1] == pytest.approx(total[59] / 10.0, rel=0.02)


def test_textured_scene_converges_to_target_mean_with_noise():
    s = PhotometricSettings(exposure_mode="agc", agc_target=120.0, shot_noise=True, read_noise_dn=1.0,
                            agc_deadband=0.01)
    pipe = SensorPipeline(s, CAM, np.random.default_rng(1))
    rows = _run(pipe, [_textured(0.05, seed=k) for k in range(80)])
    assert np.all(np.abs(rows[-20:, 2] - 120.0) < 3.0)


def test_shade_uses_gain_when_exposure_is_at_maximum():
    s = PhotometricSettings(exposure_mode="agc", agc_target=110.0, exposure_max_ms=20.0, gain_max=8.0,
                            agc_rate_limit=0.3)
    pipe = SensorPipeline(s, CAM, np.random.default_rng(0))
    dark = np.full((48, 64, 3), 0.01, np.float32)  # needs t*g ~ 157 ms: exposure 20 ms, gain ~7.9
    rows = _run(pipe, [dark] * 60)
    t, g = rows[-1, 0], rows[-1, 1]
    assert t == 20.0 and 1.0 < g <= 8.0
    # gain only rises once exposure has saturated
    assert np.all(rows[rows[:, 1] > 1.0, 0] == 20.0)
    assert abs(rows[-1, 2] - 110.0) <= 1.0
    # far too dark: both limits reached, brightness below target, no wind-up
    pipe2 = SensorPipeline(s, CAM, np.random.default_rng(0))
    rows2 = _run(pipe2, [dark * 0.01] * 40 + [dark] * 40)
    assert rows2[39, 0] == 20.0 and rows2[39, 1] == 8.0
    assert abs(rows2[-1, 2] - 110.0) <= 1.0  # recovers as soon as the scene allows


def test_bright_saturated_scene_reduces_exposure():
    s = PhotometricSettings(exposure_mode="agc", agc_target=100.0, agc_rate_limit=0.2)
    pipe = SensorPipeline(s, CAM, np.random.default_rng(0))
    sun = np.full((48, 64, 3), 50.0, np.float32)  # fully saturated at 10 ms
    rows = _run(pipe, [sun] * 60)
    assert rows[0, 3] == 1.0
    assert np.all(np.diff(rows[:25, 0]) < 0)  # exposure keeps falling while saturated
    assert abs(rows[-1, 2] - 100.0) <= 1.0


def test_agc_requires_frames_in_order():
    pipe = SensorPipeline(PhotometricSettings(exposure_mode="agc"), CAM, np.random.default_rng(0))
    assert pipe.next_exposure(0) == pipe.next_exposure(0)  # idempotent before processing
    with pytest.raises(InputError, match="frame 0"):
        pipe.next_exposure(3)


def test_centre_weighted_metering_exposes_for_the_centre():
    cam = Camera.from_fov(80, 60, 70.0)
    L = np.full((60, 80, 3), 2.0, np.float32)  # bright surroundings (e.g. sky)
    L[20:40, 25:55] = 0.05  # dark subject in the centre
    res = {}
    for c in (0.0, 1.0):
        s = PhotometricSettings(exposure_mode="agc", agc_target=110.0, agc_center_weight=c, agc_rate_limit=0.3,
                                exposure_max_ms=100.0)
        pipe = SensorPipeline(s, cam, np.random.default_rng(0))
        for k in range(80):
            t, g = pipe.next_exposure(k)
            img, st = pipe.process(L, t, g)
        res[c] = (t * g, img)
    assert res[1.0][0] > 1.3 * res[0.0][0]  # centre weighting opens up for the dark subject
    # at equilibrium the centre-weighted mean (computed here independently) is the target
    u = np.arange(80) + 0.5 - 40.0
    v = np.arange(60) + 0.5 - 30.0
    w = np.exp(-(u[None] ** 2 + v[:, None] ** 2) / (0.25 * (80**2 + 60**2)) / (2 * 0.09))
    img = res[1.0][1].astype(np.float64)
    assert abs((img * w).sum() / w.sum() - 110.0) < 1.5
    assert abs(res[0.0][1].mean() - 110.0) < 1.5
