"""monte_carlo_case: every method's Monte Carlo draws; the batched aware EKF (and RTS) equal their per-draw runs."""

import numpy as np
import pytest

from bslam.fusion import FusionCase, FusionInputs, run_case
from bslam.fusion.montecarlo import gnss_run_seeds, monte_carlo_case
from bslam.fusion.synthetic import synthetic_vo_result
from bslam.gnss import GnssConfig, simulate_gnss
from bslam.trajectory import loop


@pytest.fixture(scope="module")
def turn_inputs():
    gt = loop([[0, 0], [40, 0], [40, 30], [0, 30]], corner_radius_m=6.0, speed_mps=5.0, n_frames=200)
    vo, _ = synthetic_vo_result(gt, rng=np.random.default_rng(0))
    return gt, FusionInputs(t_s=gt.t_s, T_vo_cam=vo.T_vo_cam, vo_valid=vo.has_pose, vo_segment=vo.segment, gt=gt)


@pytest.mark.parametrize("method", ["aware_ekf", "aware_ekf_rts", "paper_kf", "paper_kf_rts"])
def test_monte_carlo_case_equals_per_draw_runs(turn_inputs, method, monkeypatch):
    import bslam.fusion.base as base

    gt, inputs = turn_inputs
    cfg = GnssConfig(sigma_h_m=1.0, sigma_v_m=1.0)
    params = {"start": "gnss"} if method.startswith("paper_kf") else {"scale0": "gnss"}
    case = FusionCase("c", method=method, gps="xyz", vo="velocity", gps_period_frames=10, params=params)
    if method.startswith("aware"):  # one vectorised batch (per-draw initial scales), no per-draw runs
        with monkeypatch.context() as m:
            m.setattr(base, "run_case", lambda *a: pytest.fail("ran per draw"))
            err, cov = monte_carlo_case(inputs, case, cfg, n_runs=3, seed=11)
    else:
        err, cov = monte_carlo_case(inputs, case, cfg, n_runs=3, seed=11)
    assert err.shape == (3, len(gt), 3) and cov.shape == (3, len(gt), 3, 3)
    for r, g in enumerate(gnss_run_seeds(11, 3)):
        res = run_case(case, inputs.replace(gnss=simulate_gnss(gt, cfg, rng=g)))
        np.testing.assert_allclose(err[r], res.position_errors(gt), rtol=0, atol=1e-8)
        np.testing.assert_allclose(cov[r], res.position_covariance, rtol=0, atol=1e-8)


def test_scale0_gnss_starts_the_aware_ekf_at_the_fitted_vo_scale(turn_inputs):
    """The synthetic VO reports 0.5 VO units per metre: scale0='gnss' takes the first VO+GNSS fit's scale
    (within its stated std) as the prior; the default prior starts at 1."""
    gt, inputs = turn_inputs
    fx = simulate_gnss(gt, GnssConfig(sigma_h_m=1.0, sigma_v_m=1.0), rng=np.random.default_rng(4))
    inp = inputs.replace(gnss=fx)
    res = run_case(FusionCase("a", method="aware_ekf", gps="xyz", vo="velocity", params={"scale0": "gnss"}), inp)
    o = res.meta["orientation0"]
    assert o["heading_source"] == "vo+gnss"
    assert abs(np.log(o["vo_units_per_m"] / 0.5)) < 2 * o["sigma_log_scale"]
    assert res.meta["config"]["scale0"] == pytest.approx(o["vo_units_per_m"])
    assert res.meta["config"]["sigma_lam0"] == pytest.approx(o["sigma_log_scale"])
    dflt = run_case(FusionCase("b", method="aware_ekf", gps="xyz", vo="velocity"), inp)
    assert dflt.meta["config"]["scale0"] == 1.0
