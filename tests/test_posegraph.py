"""Pose graph: exact recovery on noise-free data, analytic Jacobian, batch reference beats the forward filter."""

from __future__ import annotations

import math

import numpy as np

from bslam.fusion import FusionCase, FusionInputs, run_case
from bslam.fusion.posegraph import PoseGraphConfig, sliding_window_pose_graph, solve_pose_graph
from bslam.fusion.synthetic import synthetic_vo
from bslam.gnss.simulate import GnssConfig, simulate_gnss
from bslam.trajectory import loop


def _loop():
    return loop([[0, 0], [30, 0], [30, 20], [0, 20]], speed_mps=1.6667, corner_radius_m=4.0, laps=0.6)


def test_noise_free_recovers_similarity_exactly():
    gt = loop([[0, 0], [30, 0], [30, 20], [0, 20]], speed_mps=1.6667, corner_radius_m=4.0, laps=0.35)
    T_vo, truth = synthetic_vo(gt, scale=0.5, yaw_deg=8.0)
    n = len(gt)
    g = np.full((n, 3), np.nan)
    g[::25] = gt.positions[::25]
    r = solve_pose_graph(gt.t_s, T_vo[:, :3, 3], g, 0.01, R0=gt.rotations[0],
                         config=PoseGraphConfig(sigma_psi0_deg=30.0, sigma_lam0=1.0))
    # the weak priors (scale 1, heading 0) bias the optimum by a hair against 1 cm fixes
    assert abs(r.scale[-1] - 0.5) < 1e-5
    assert abs(r.yaw_deg[-1] - 8.0) < 1e-3
    assert np.abs(r.positions - gt.positions).max() < 1e-4


def test_analytic_jacobian_matches_finite_differences():
    import scipy.optimize as so

    import bslam.fusion.posegraph as pg

    rng = np.random.default_rng(0)
    N = 40
    q = np.cumsum(rng.normal(size=(N, 3)), axis=0)
    g = np.full((N, 3), np.nan)
    g[::7] = 2 * q[::7] + rng.normal(size=(6, 3))
    cw = np.broadcast_to(np.eye(2), (N, 2, 2)).copy()
    cfg = PoseGraphConfig(max_nfev=1, dense_max_vars=0)
    frames = np.arange(0, N, 3)
    x0 = pg._init_vector(frames, q, g, cfg) + 0.1 * rng.normal(size=4 * len(frames) + 1)
    cap = {}

    def fake(fun, x, jac, **kw):
        cap["f"], cap["j"] = fun, jac
        return so.OptimizeResult(x=x, cost=0.0)

    orig = so.least_squares
    so.least_squares = fake
    try:
        pg._solve_nodes(frames, q, g, cw, [0, 1], cfg, x0, prior=(np.zeros(3), 0.1, 0.2, 0.5, 0.05, 0.03))
    finally:
        so.least_squares = orig
    Ja = cap["j"](x0).toarray()
    eps = 1e-6
    Jn = np.array([(cap["f"](x0 + eps * e) - cap["f"](x0 - eps * e)) / (2 * eps) for e in np.eye(len(x0))]).T
    assert np.abs(Ja - Jn).max() < 1e-6


def test_batch_reference_beats_forward_filter():
    gt = _loop()
    T_vo, truth = synthetic_vo(gt, scale=0.5, yaw_deg=8.0, scale_drift_per_m=2e-4, noise_pos_m=0.003,
                               rng=np.random.default_rng(0))
    fx = simulate_gnss(gt, GnssConfig(period_frames=25, sigma_h_m=1.0, sigma_v_m=1.0), rng=np.random.default_rng(4))
    inp = FusionInputs(t_s=gt.t_s, gnss=fx, T_vo_cam=T_vo, gt=gt)
    kw = dict(gps="xy", vo="velocity", gps_period_frames=25)
    # the yaw checked is the correction of a known initial orientation (the first pose): orientation0 explicit
    o0 = {"orientation0": "first_pose"}
    ekf = run_case(FusionCase("e", method="aware_ekf", params={"sigma_vo": 0.1, **o0}, **kw), inp)
    pg = run_case(FusionCase("p", method="posegraph", params=o0, **kw), inp)
    win = run_case(FusionCase("w", method="posegraph_window", params={"window_s": 20.0, **o0}, **kw), inp)
    e_ekf, e_pg, e_win = (float(np.hypot(*r.rmse(gt)[:2])) for r in (ekf, pg, win))
    print(f"rmse_xy forward EKF {e_ekf:.3f}, batch pose graph {e_pg:.3f}, sliding window {e_win:.3f}; "
          f"scale {pg.extras['scale_final']:.4f} (true {truth['scale'][-1]:.4f}), yaw {pg.extras['yaw_final_deg']:.2f}")
    assert e_pg < e_ekf
    assert abs(pg.extras["scale_final"] / truth["scale"][-1] - 1) < 0.03
    assert abs(pg.extras["yaw_final_deg"] - 8.0) < 2.5  # 60 m of path, one and a half turns
    assert np.all(np.isfinite(win.positions_world)) and e_win < 3.0
    assert math.isfinite(pg.extras["time_s"])


def test_sliding_window_noise_free_matches_truth():
    gt = _loop()
    T_vo, _ = synthetic_vo(gt, scale=0.5, yaw_deg=8.0)
    n = len(gt)
    g = np.full((n, 3), np.nan)
    g[::50] = gt.positions[::50]
    r = sliding_window_pose_graph(gt.t_s, T_vo[:, :3, 3], g, 0.01, R0=gt.rotations[0], window_s=15.0)
    assert r.n_solves >= 5
    assert np.abs(r.positions - gt.positions).max() < 1e-3


def _slow_straight(scale=0.055, period=5, sigma=0.5, seed=2):
    """The gnss_receivers study's street: 500 frames straight at 1.67 m/s, a VO at 0.055 VO units/m, a fix every
    ``period`` frames."""
    from bslam.trajectory import straight

    gt = straight(start_xy=(0.0, 0.0), speed_mps=1.6667, n_frames=500, height_m=1.5)
    T_vo, _ = synthetic_vo(gt, scale=scale, yaw_deg=3.0, noise_pos_m=0.0005, rng=np.random.default_rng(seed))
    fx = simulate_gnss(gt, GnssConfig(period_frames=period, sigma_h_m=sigma, sigma_v_m=sigma),
                       rng=np.random.default_rng(seed))
    return gt, FusionInputs(t_s=gt.t_s, gnss=fx, T_vo_cam=T_vo, gt=gt)


def test_a_scale_far_from_the_prior_converges_from_the_fixes_start():
    # before: the solve started at the prior (scale 1, 18x too large) and stopped at max_nfev = 100, 7.25 m off
    # along the street (the study's v008 at 7.2 m RMSE x), with nothing saying so
    gt, inp = _slow_straight()
    r = run_case(FusionCase("p", method="posegraph", gps="xy", vo="velocity", gps_period_frames=5), inp)
    err = r.positions_world[:, :2] - gt.positions[:, :2]
    assert float(np.sqrt(np.mean(err ** 2))) < 0.2
    assert abs(r.extras["scale_final"] / 0.055 - 1) < 0.02
    assert r.extras["unconverged_solves"] == 0 and r.meta["warnings"] == []


def test_a_solve_stopped_before_converging_is_reported():
    gt, inp = _slow_straight()
    case = FusionCase("p", method="posegraph", gps="xy", vo="velocity", gps_period_frames=5, params={"max_nfev": 2})
    r = run_case(case, inp)
    assert r.extras["unconverged_solves"] == 1
    assert "stopped at max_nfev = 2 before converging in 1 of 1 solve(s)" in r.meta["warnings"][0]
    w = run_case(FusionCase("w", method="posegraph_window", gps="xy", vo="velocity", gps_period_frames=25,
                            params={"max_nfev": 1, "window_s": 10.0}), inp)
    assert w.extras["unconverged_solves"] >= 1 and w.meta["warnings"]
