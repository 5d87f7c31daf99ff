"""CTRV / constant-acceleration models as EKF and UKF: model math, filterpy equivalence, NEES, turning paths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bslam.errors import ConfigError
from bslam.eval.metrics import chi2_summary, nees
from bslam.fusion import FusionCase, FusionInputs, run_case
from bslam.fusion.base import chi2_mean_bounds
from bslam.fusion.motion_models import CAModel, CTRVModel, numerical_jacobian, wrap_angle
from bslam.fusion.nonlinear import NonlinearConfig, run_nonlinear
from bslam.fusion.synthetic import synthetic_vo
from bslam.gnss.simulate import GnssConfig, simulate_gnss
from bslam.trajectory import loop


def test_ctrv_circle_and_straight_limit():
    m = CTRVModel()
    x = np.array([[0.0, 0.0, 0.0, 2.0, 0.0, 0.5, 0.0]])
    T = 2 * math.pi / 0.5
    out = m.f_all(x, T)
    np.testing.assert_allclose(out[0, :3], 0.0, atol=1e-12)  # a full circle returns to the start
    a = m.f_all(np.array([[0, 0, 0, 2.0, 0.3, 1e-9, 0.0]]), 1.0)
    b = m.f_all(np.array([[0, 0, 0, 2.0, 0.3, 1e-5, 0.0]]), 1.0)
    assert np.abs(a[0, :2] - b[0, :2]).max() < 1e-4  # omega -> 0 limit is continuous
    np.testing.assert_allclose(a[0, :2], [2 * math.cos(0.3), 2 * math.sin(0.3)], atol=1e-8)
    assert abs(wrap_angle(3 * math.pi) - math.pi) < 1e-12


def test_ca_model_exact_kinematics_and_aware_velocity():
    m = CAModel(aware=True)
    x = np.zeros((1, m.n))
    x[0, 3:6] = [1.0, 0.0, 0.0]  # u in VO units
    x[0, 6:9] = [0.0, 0.2, 0.0]
    x[0, m.i_lam] = math.log(0.5)
    x[0, m.i_dpsi] = math.radians(90.0)
    v = m.velocity(x)[0]
    np.testing.assert_allclose(v, [0.0, 2.0, 0.0], atol=1e-12)  # Rz(90) u / 0.5
    np.testing.assert_allclose(m.h_vo(x)[0], x[0, 3:6])  # VO sees u directly


def _sim_ctrv(B, N, period, rng, cfg, psi0=0.0, sigma_gnss=1.0):
    model = cfg.make_model()
    dt = 0.04
    X = np.zeros((B, N, model.n))
    x = np.zeros((B, model.n))
    x[:, 3] = 3.0
    x[:, 4] = psi0
    x += rng.normal(size=(B, model.n)) * np.array([1, 1, 1, 0.3, 0.1, 0.2, 0.3])  # the filter's prior
    X[:, 0] = x
    vel = np.full((B, N, 3), np.nan)
    for k in range(1, N):
        for half in (0, 1):
            nx = np.empty_like(x)
            for b in range(B):
                Q = model.Q(x[b], dt / 2)
                L = np.linalg.cholesky(Q + 1e-15 * np.eye(model.n))
                nx[b] = model.f_all(x[b], dt / 2)[0] + L @ rng.normal(size=model.n)
            x = nx
            if half == 0:
                vel[:, k] = model.h_vo(x, cfg.vo_scale) + cfg.vo_scale * cfg.sigma_vo * rng.normal(size=(B, 3))
        X[:, k] = x
    G = np.full((B, N, 3), np.nan)
    gi = np.arange(0, N, period)
    G[:, gi] = X[:, gi, :3] + sigma_gnss * rng.normal(size=(B, len(gi), 3))
    vo = np.zeros((B, N, 3))
    vo[:, 1:] = np.cumsum(vel[:, 1:] * dt, axis=1)
    return np.arange(N) * dt, X, vo, G


@pytest.mark.parametrize("filt", ["ukf", pytest.param("ekf", marks=pytest.mark.slow)])
def test_ctrv_nees_inside_chi2_band_when_noise_matches_model(filt):
    """Monte Carlo on CTRV data drawn from the filter's own model (30 runs, fixed seed)."""
    cfg = NonlinearConfig(model="ctrv", filter=filt, sigma_vo=0.2, p0=(0.0, 0.0, 0.0), sigma_p0=1.0,
                          v0=(3.0, 0.0, 0.0), sigma_v0=0.3, sigma_psi0_deg=math.degrees(0.1), sigma_omega0=0.2,
                          init_from_vo=False)
    B, N = 30, 120
    t, X, vo, G = _sim_ctrv(B, N, 10, np.random.default_rng(3), cfg)
    ne = np.empty((B, N))
    for b in range(B):
        r = run_nonlinear(t, vo[b], G[b], 1.0, config=cfg)
        e = X[b] - r.x
        e[:, 4] = wrap_angle(e[:, 4])
        ne[b] = nees(e, r.P)
    s = chi2_summary(ne[:, 1:], 7)
    print(filt, s)
    assert s.frac_frames_inside >= 0.85
    assert abs(s.mean / 7 - 1.0) < 0.1


def test_ekf_jacobian_across_the_heading_wrap():
    """F at heading pi - 1e-7 (the step crosses +-pi inside f): d psi'/d psi = 1, no 1e6 entries."""
    m = CTRVModel()
    dt = 0.04
    f = lambda X: m.f_all(X, dt)  # noqa: E731
    x_wrap = np.array([1.0, 2.0, 0.0, 3.0, math.pi - 1e-7, 0.1, 0.0])
    x_near = x_wrap.copy()
    x_near[4] = math.pi - 0.01  # the same motion 0.01 rad away from the wrap
    F = numerical_jacobian(f, x_wrap, angle_rows=m.all_angles)
    F_near = numerical_jacobian(f, x_near, angle_rows=m.all_angles)
    assert abs(F[4, 4] - 1.0) < 1e-6 and abs(F[4, 5] - dt) < 1e-6
    np.testing.assert_allclose(F, F_near, atol=0.01 * 3.0 * dt + 1e-6)


def _sim_ctrv_gnss_only(B, N, dt, rng, cfg, x0, sigma0, sigma_gnss):
    """Truth drawn from the filter's own CTRV model (full steps, as the filter predicts without VO)
    from ``x0 + N(0, diag(sigma0^2))``; a GNSS fix ``N(p, sigma_gnss^2 I)`` every frame."""
    model = cfg.make_model()
    X = np.zeros((B, N, model.n))
    x = np.asarray(x0, dtype=np.float64) + rng.normal(size=(B, model.n)) * np.asarray(sigma0)
    X[:, 0] = x
    for k in range(1, N):
        for b in range(B):
            L = np.linalg.cholesky(model.Q(x[b], dt) + 1e-15 * np.eye(model.n))
            x[b] = model.f_all(x[b], dt)[0] + L @ rng.normal(size=model.n)
        X[:, k] = x
    G = X[:, :, :3] + sigma_gnss * rng.normal(size=(B, N, 3))
    return np.arange(N) * dt, X, G


@pytest.mark.parametrize("filt", ["ekf", "ukf"])
def test_ctrv_driving_due_west_across_pi_nees_inside_monte_carlo_bounds(filt):
    """A vehicle heading due west (psi = pi, started from a velocity along -x, so the filter's heading
    is exactly pi) with heading noise that carries it across +-pi: the Monte Carlo mean NEES per frame
    stays in its 95 % chi-square bounds (a numerical F differenced across the wrap made it explode)."""
    sig_psi = 0.05
    cfg = NonlinearConfig(model="ctrv", filter=filt, p0=(0.0, 0.0, 0.0), sigma_p0=0.5, v0=(-10.0, 0.0, 0.0),
                          sigma_v0=0.5, sigma_psi0_deg=math.degrees(sig_psi), sigma_omega0=0.05,
                          model_params=(("sigma_a", 0.5), ("sigma_yawacc", 0.2)), init_from_vo=False)
    B, N = 24, 80
    x0 = [0.0, 0.0, 0.0, 10.0, math.pi, 0.0, 0.0]
    t, X, G = _sim_ctrv_gnss_only(B, N, 0.1, np.random.default_rng(11), cfg, x0,
                                  [0.5, 0.5, 0.5, 0.5, sig_psi, 0.05, 0.5], 0.3)
    assert np.sum(np.abs(np.diff(X[:, :, 4], axis=1)) > math.pi) >= 10  # the truth does cross the wrap
    ne = np.empty((B, N))
    for b in range(B):
        r = run_nonlinear(t, np.full((N, 3), np.nan), G[b], 0.3, config=cfg)
        e = X[b] - r.x
        e[:, 4] = wrap_angle(e[:, 4])
        ne[b] = nees(e, r.P)
    lo, hi = chi2_mean_bounds(7, B)
    per_frame = ne.mean(axis=0)
    inside = np.mean((per_frame >= lo) & (per_frame <= hi))
    print(filt, inside, per_frame.min(), per_frame.max(), (lo, hi))
    assert inside >= 0.85
    assert np.all(per_frame < 2.0 * hi)  # no frame far outside


@pytest.mark.parametrize("model", ["ctrv", "ca"])
@pytest.mark.parametrize("filt", ["ekf", "ukf"])
def test_update_is_joseph_form_precise_fix_keeps_covariance_positive(model, filt):
    """A fix 1e8 times more precise (in variance: 1e16) than the prior: the short form P - K S K^T
    cancels to 0 or below; the Joseph form gives the exact posterior variance P R / (P + R)."""
    sp, sr = 1e4, 1e-4  # prior std 10 km, fix std 0.1 mm
    cfg = NonlinearConfig(model=model, filter=filt, p0=(5.0, -3.0, 1.0), sigma_p0=sp, v0=(1.0, 0.5, 0.0),
                          init_from_vo=False)
    N = 5
    t = np.arange(N) * 0.1
    g = np.tile([5.0, -3.0, 1.0], (N, 1)) + np.arange(N)[:, None] * [0.1, 0.05, 0.0]
    r = run_nonlinear(t, np.full((N, 3), np.nan), g, sr, config=cfg)
    post = sp**2 * sr**2 / (sp**2 + sr**2)
    np.testing.assert_allclose(np.diag(r.P[0])[:3], post, rtol=1e-3)
    for P in r.P:
        assert np.linalg.eigvalsh(P).min() > -1e-12 * np.abs(P).max()
        assert np.all(np.diag(P)[:3] > 0.5 * sr**2)


def test_vectorised_ukf_equals_filterpy_class():
    cfg = NonlinearConfig(model="ctrv", filter="ukf", sigma_vo=0.2, p0=(0.0, 0.0, 0.0), v0=(3.0, 0.0, 0.0),
                          sigma_psi0_deg=10.0, init_from_vo=False)
    t, X, vo, G = _sim_ctrv(1, 60, 10, np.random.default_rng(5), cfg)
    a = run_nonlinear(t, vo[0], G[0], 1.0, config=cfg)
    b = run_nonlinear(t, vo[0], G[0], 1.0, config=cfg.__class__(**{**cfg.__dict__, "use_filterpy_class": True}))
    np.testing.assert_allclose(a.x, b.x, atol=1e-9)
    np.testing.assert_allclose(a.P, b.P, atol=1e-9)


def test_turning_vehicle_aware_models_recover_scale_and_track():
    gt = loop([[0, 0], [30, 0], [30, 20], [0, 20]], speed_mps=3.0, corner_radius_m=4.0, laps=1.0)
    T_vo, truth = synthetic_vo(gt, scale=0.5, yaw_deg=8.0, noise_pos_m=0.003, rng=np.random.default_rng(0))
    fx = simulate_gnss(gt, GnssConfig(period_frames=25, sigma_h_m=1.0, sigma_v_m=1.0), rng=np.random.default_rng(1))
    inp = FusionInputs(t_s=gt.t_s, gnss=fx, T_vo_cam=T_vo, gt=gt)
    for m in ("ctrv_ukf", "ca_ekf"):  # (ctrv_ekf and ca_ukf behave the same; see benchmarks/fusion_beyond.py)
        # the yaw checked is the correction of a known initial orientation (the first pose): orientation0 explicit
        r = run_case(FusionCase("c", method=m, gps="xy", vo="velocity", gps_period_frames=25,
                                params={"aware": True, "sigma_vo": 0.1, "orientation0": "first_pose"}), inp)
        rm = r.rmse(gt)
        print(m, rm.round(3), r.extras["scale_final"], r.extras["yaw_final_deg"])
        assert rm[0] < 1.0 and rm[1] < 1.0
        assert abs(r.extras["scale_final"] / truth["scale"][-1] - 1) < 0.05
        assert abs(r.extras["yaw_final_deg"] - 8.0) < 2.0
    with pytest.raises(ConfigError):
        run_case(FusionCase("c", method="ctrv_ukf", gps="xy", vo="position"), inp)
    with pytest.raises(ConfigError):
        NonlinearConfig(model="bicycle")
