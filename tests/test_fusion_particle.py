"""Particle filter: systematic resampling, ESS, outlier-robust GNSS likelihood."""

from __future__ import annotations

import numpy as np
import pytest

from bslam.errors import ConfigError, InputError
from bslam.fusion import FusionCase, FusionInputs, run_case
from bslam.fusion.particle import effective_sample_size, normalize_log_weights, systematic_resample
from bslam.fusion.synthetic import synthetic_vo
from bslam.gnss.simulate import GnssConfig, simulate_gnss
from bslam.trajectory import loop


def test_systematic_resample_counts_are_floor_or_ceil_and_deterministic():
    rng = np.random.default_rng(0)
    w = rng.random(50) ** 3
    w /= w.sum()
    for seed in range(20):
        idx = systematic_resample(w, np.random.default_rng(seed))
        counts = np.bincount(idx, minlength=50)
        assert counts.sum() == 50
        assert np.all(counts >= np.floor(50 * w)) and np.all(counts <= np.ceil(50 * w))
    a = systematic_resample(w, np.random.default_rng(7))
    b = systematic_resample(w, np.random.default_rng(7))
    assert np.array_equal(a, b)
    with pytest.raises(InputError):
        systematic_resample(np.zeros(3), rng)


def test_systematic_resample_is_unbiased():
    w = np.array([0.5, 0.3, 0.15, 0.05])
    rng = np.random.default_rng(1)
    counts = np.mean([np.bincount(systematic_resample(w, rng), minlength=4) for _ in range(4000)], axis=0)
    np.testing.assert_allclose(counts / 4, w, atol=0.01)


def test_ess_and_log_weights():
    assert abs(effective_sample_size(np.ones(100)) - 100) < 1e-9
    assert abs(effective_sample_size(np.r_[1.0, np.zeros(9)]) - 1.0) < 1e-12
    w = normalize_log_weights(np.array([-1000.0, -1001.0]))  # no underflow
    np.testing.assert_allclose(w, [1 / (1 + np.exp(-1)), np.exp(-1) / (1 + np.exp(-1))])


def test_particle_filter_with_outlier_mixture_survives_multipath():
    gt = loop([[0, 0], [30, 0], [30, 20], [0, 20]], speed_mps=1.6667, corner_radius_m=4.0, laps=0.8)
    T_vo, truth = synthetic_vo(gt, scale=0.5, yaw_deg=8.0, noise_pos_m=0.003, rng=np.random.default_rng(0))
    fx = simulate_gnss(gt, GnssConfig(period_frames=25, sigma_h_m=1.0, sigma_v_m=1.0, multipath_prob=0.15),
                       rng=np.random.default_rng(2))
    assert fx.outlier.sum() >= 3
    inp = FusionInputs(t_s=gt.t_s, gnss=fx, T_vo_cam=T_vo, gt=gt)
    base = {"sigma_vo": 0.1, "n_particles": 500, "seed": 1}
    robust = run_case(FusionCase("r", method="particle", gps="xy", vo="velocity", gps_period_frames=25,
                                 params={**base, "outlier_prob": 0.1}), inp)
    plain = run_case(FusionCase("p", method="particle", gps="xy", vo="velocity", gps_period_frames=25,
                                params=base), inp)
    er, ep = (float(np.hypot(*r.rmse(gt)[:2])) for r in (robust, plain))
    print(f"outliers {int(fx.outlier.sum())}: rmse_xy mixture {er:.3f} plain Gaussian {ep:.3f}; "
          f"scale {robust.extras['scale_final']:.4f} (true {truth['scale'][-1]:.4f}), "
          f"min ESS {robust.extras['ess'].min():.0f}, resampled {int(robust.extras['resampled'].sum())}x")
    assert er < 1.5
    assert er < ep
    assert abs(robust.extras["scale_final"] / truth["scale"][-1] - 1) < 0.1
    again = run_case(FusionCase("r", method="particle", gps="xy", vo="velocity", gps_period_frames=25,
                                params={**base, "outlier_prob": 0.1}), inp)
    assert np.array_equal(again.positions_world, robust.positions_world)  # same seed, same result
    with pytest.raises(ConfigError):
        run_case(FusionCase("r", method="particle", gps="xy", vo="velocity", params={"n_particles": 1}), inp)
