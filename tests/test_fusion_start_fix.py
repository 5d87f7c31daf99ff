"""Filters started from the first GNSS fix take that fix's covariance and do not use the fix again.

Using it twice (as the start and as the first update) shrinks the start covariance below what the fix
tells: with sigma_p0 = 3 m and a 0.5 m fix it would be (1/9 + 4)^-1 = 0.243 m^2 instead of 0.25 m^2 per axis.
"""

from __future__ import annotations

import numpy as np
import pytest

from bslam.fusion.aware_filter import run_aware_ekf
from bslam.fusion.aware_model import AwareEKFConfig
from bslam.fusion.nonlinear import NonlinearConfig, run_nonlinear
from bslam.fusion.particle import ParticleConfig, run_particle_filter


def _inputs(n=20, sigma=0.5):
    rng = np.random.default_rng(3)
    t = np.arange(n) * 0.04
    truth = np.stack([2.0 * t, 0.5 * t, np.zeros(n)], axis=1)
    vo = truth * 0.3
    cov = np.diag([sigma**2, (1.5 * sigma) ** 2, (2 * sigma) ** 2])
    cov[0, 1] = cov[1, 0] = 0.3 * sigma * 1.5 * sigma
    g = truth + rng.multivariate_normal(np.zeros(3), cov, size=n)
    return t, vo, g, np.broadcast_to(cov, (n, 3, 3)).copy()


@pytest.mark.parametrize("axes", ["xy", "xyz"])
def test_aware_ekf_starts_with_the_fix_covariance(axes):
    t, vo, g, cov = _inputs()
    r = run_aware_ekf(t, vo, g, cov, config=AwareEKFConfig(gnss_axes=axes, sigma_p0=3.0))
    ia = [0, 1] if axes == "xy" else [0, 1, 2]
    np.testing.assert_allclose(r.x[0, :3][ia], g[0][ia], atol=1e-12)
    np.testing.assert_allclose(r.P[0][np.ix_(ia, ia)], cov[0][np.ix_(ia, ia)], atol=1e-12)
    assert not r.gnss_used[0] and r.gnss_used[1]
    if axes == "xy":
        assert r.P[0][2, 2] == pytest.approx(9.0)


def test_aware_ekf_with_p0_given_still_updates_with_the_first_fix():
    t, vo, g, cov = _inputs()
    r = run_aware_ekf(t, vo, g, cov, config=AwareEKFConfig(p0=(0.0, 0.0, 0.0), sigma_p0=3.0))
    assert r.gnss_used[0]
    assert r.P[0][0, 0] < cov[0][0, 0]


@pytest.mark.parametrize("filt", ["ekf", "ukf"])
def test_nonlinear_filters_start_with_the_fix_covariance(filt):
    t, vo, g, cov = _inputs()
    r = run_nonlinear(t, vo, g, cov, config=NonlinearConfig(filter=filt, gnss_axes="xyz", sigma_p0=3.0))
    np.testing.assert_allclose(r.positions[0], g[0], atol=1e-12)
    np.testing.assert_allclose(r.position_cov[0], cov[0], atol=1e-9)
    assert np.isnan(r.nis_gnss[0]) and np.isfinite(r.nis_gnss[1])


def test_particle_filter_draws_its_start_from_the_fix_covariance():
    t, vo, g, cov = _inputs()
    M = 4000
    r = run_particle_filter(t, vo, g, cov, config=ParticleConfig(n_particles=M, gnss_axes="xyz", sigma_p0=3.0),
                            rng=np.random.default_rng(0))
    # sample mean within 4 standard errors, sample variances within 4 sigma (var of s^2 ~ 2 s^4 / M)
    se = np.sqrt(np.diag(cov[0]) / M)
    assert np.all(np.abs(r.positions[0] - g[0]) < 4 * se)
    v = np.diag(r.position_cov[0])
    assert np.all(np.abs(v - np.diag(cov[0])) < 4 * np.sqrt(2.0 / M) * np.diag(cov[0]))
