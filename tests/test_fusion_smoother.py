"""RTS smoother: equal to filterpy's on a linear KF; smoothed RMSE below the forward filter's on every case."""

from __future__ import annotations

import numpy as np
import pytest

from bslam.errors import FusionError, InputError
from bslam.fusion import FusionCase, FusionInputs, run_case
from bslam.fusion.aware_filter import run_aware_ekf
from bslam.fusion.smoother import rts_smooth, rts_smooth_linear, smooth_aware_ekf
from bslam.fusion.synthetic import synthetic_vo
from bslam.gnss.simulate import GnssConfig, simulate_gnss
from bslam.trajectory import loop, straight


def test_rts_linear_equals_filterpy():
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(0)
    dt = 0.1
    F = np.array([[1, dt], [0, 1.0]])
    Q = 0.01 * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F, kf.Q, kf.H, kf.R = F, Q, np.array([[1.0, 0.0]]), np.array([[0.5]])
    kf.x = np.zeros((2, 1))
    kf.P = np.eye(2)
    xs, Ps = [], []
    for k in range(60):
        if k > 0:
            kf.predict()
        kf.update(np.array([[np.sin(0.1 * k) + rng.normal(0, 0.7)]]))
        xs.append(kf.x[:, 0].copy())
        Ps.append(kf.P.copy())
    xs, Ps = np.array(xs), np.array(Ps)
    x_ref, P_ref, _, _ = kf.rts_smoother(xs[:, :, None], Ps, Fs=[F] * 60, Qs=[Q] * 60)
    x_s, P_s = rts_smooth_linear(xs, Ps, F, Q)
    np.testing.assert_allclose(x_s, x_ref[:, :, 0], atol=1e-10)
    np.testing.assert_allclose(P_s, P_ref, atol=1e-10)


def test_rts_shape_errors():
    with pytest.raises(InputError):
        rts_smooth(np.eye(2), np.zeros((3, 2)), np.zeros((3, 2, 2)), np.zeros((4, 2)), np.zeros((3, 2, 2)))
    with pytest.raises(FusionError):
        smooth_aware_ekf(run_aware_ekf(np.arange(3.0), np.zeros((3, 3)), np.zeros((3, 3)), 1.0))


def _inputs(kind, multipath=0.0, seed=0):
    if kind == "loop":
        gt = loop([[0, 0], [30, 0], [30, 20], [0, 20]], speed_mps=1.6667, corner_radius_m=4.0, laps=0.5)
    else:
        gt = straight(length_m=40.0, speed_mps=1.6667)
    T_vo, _ = synthetic_vo(gt, scale=0.5, yaw_deg=8.0, scale_drift_per_m=2e-4, noise_pos_m=0.003,
                           rng=np.random.default_rng(seed))
    fx = simulate_gnss(gt, GnssConfig(period_frames=10, sigma_h_m=1.0, sigma_v_m=1.0, multipath_prob=multipath),
                       rng=np.random.default_rng(50 + seed))
    return gt, FusionInputs(t_s=gt.t_s, gnss=fx, T_vo_cam=T_vo, gt=gt)


CASES = [
    ("paper_kf", "paper_kf_rts", dict(gps="xy", vo="none")),
    ("paper_kf", "paper_kf_rts", dict(gps="xy", vo="velocity")),
    ("aware_ekf", "aware_ekf_rts", dict(gps="xy", vo="velocity", params={"sigma_vo": 0.1})),
    ("aware_ekf", "aware_ekf_rts", dict(gps="xyz", vo="velocity", params={"sigma_vo": 0.1, "rotation": "full",
                                                                          "sigma_rot0_deg": 5.0})),
    ("aware_ekf", "aware_ekf_rts", dict(gps="xy", vo="velocity", params={"sigma_vo": 0.1, "gate": "reject"})),
]


@pytest.mark.parametrize("kind,multipath", [("loop", 0.0), pytest.param("straight", 0.0, marks=pytest.mark.slow),
                                            pytest.param("loop", 0.1, marks=pytest.mark.slow)])
def test_smoother_rmse_below_forward_on_every_case(kind, multipath):
    gt, inp = _inputs(kind, multipath)
    for fwd, smo, kw in CASES:
        if multipath and "gate" not in kw.get("params", {}) and fwd == "aware_ekf":
            continue
        c = FusionCase("c", method=fwd, gps_period_frames=10, **kw)
        rf = run_case(c, inp)
        rs = run_case(c.replace(method=smo), inp)
        ef = float(np.sqrt(np.sum(rf.rmse(gt)[:2] ** 2)))
        es = float(np.sqrt(np.sum(rs.rmse(gt)[:2] ** 2)))
        print(f"{kind} mp={multipath} {fwd} {kw.get('vo')} {kw.get('params', {})}: forward {ef:.3f} smoothed {es:.3f}")
        assert es < ef
        # smoothed covariance never larger than the filtered one
        assert np.all(np.trace(rs.position_covariance, axis1=1, axis2=2)
                      <= np.trace(rf.position_covariance, axis1=1, axis2=2) + 1e-9)
