"""Scale- and alignment-aware EKF: Jacobians, recovery of a known VO similarity, NEES, observability."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_aware_model import _num_jac

from bslam import geometry as geo
from bslam.errors import ConfigError, InputError
from bslam.eval.metrics import chi2_summary, nees
from bslam.fusion import FusionCase, FusionInputs, run_case
from bslam.fusion.aware_filter import run_aware_ekf
from bslam.fusion.aware_model import (
    AwareEKFConfig,
    AwareLayout,
    left_jacobian_so3,
    process_model,
    vo_position_model,
)
from bslam.fusion.cases import paper_case
from bslam.fusion.synthetic import synthetic_vo
from bslam.gnss.simulate import GnssConfig, simulate_gnss
from bslam.trajectory import loop


@pytest.mark.parametrize("rotation", ["yaw", "full"])
def test_process_and_position_jacobians_match_finite_differences(rotation):
    rng = np.random.default_rng(0)
    cfg = AwareEKFConfig(rotation=rotation, vo_measurement="position")
    lay = cfg.layout
    R0 = geo.rotation_about_axis([1.0, 0.2, 0.0], 0.7)
    x = rng.normal(size=lay.n)
    x[lay.lam] = -0.5
    x[lay.kap] = 0.01
    _, F, _ = process_model(x[None], 0.04, lay, cfg, R0)
    Fn = _num_jac(lambda v: process_model(v[None], 0.04, lay, cfg, R0)[0][0], x)
    np.testing.assert_allclose(F[0], Fn, atol=1e-8)
    _, H = vo_position_model(x[None], lay, R0)
    Hn = _num_jac(lambda v: vo_position_model(v[None], lay, R0)[0][0], x)
    np.testing.assert_allclose(H[0], Hn, atol=1e-8)


def test_left_jacobian_first_order_property():
    phi = np.array([0.3, -0.5, 0.9])
    d = 1e-6 * np.array([1.0, 2.0, -1.5])
    lhs = geo.rotation_from_rotvec(phi + d)
    rhs = geo.rotation_from_rotvec(left_jacobian_so3(phi) @ d) @ geo.rotation_from_rotvec(phi)
    assert np.abs(lhs - rhs).max() < 1e-11


def test_layout_indices():
    lay = AwareLayout("full", translation=True, scale_rate=True)
    assert (lay.rot, lay.t, lay.kap, lay.n) == (slice(7, 10), slice(10, 13), 13, 14)


def _scenario(seed, laps=2.0, multipath=0.0):
    gt = loop([[0, 0], [40, 0], [40, 25], [0, 25]], speed_mps=1.6667, corner_radius_m=5.0, laps=laps)
    T_vo, truth = synthetic_vo(gt, scale=0.5, yaw_deg=8.0, scale_drift_per_m=2e-4, noise_pos_m=0.003,
                               rng=np.random.default_rng(seed))
    fixes = simulate_gnss(gt, GnssConfig(period_frames=50, sigma_h_m=1.0, sigma_v_m=1.0, multipath_prob=multipath),
                          rng=np.random.default_rng(100 + seed))
    return gt, truth, FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T_vo, gt=gt)


def test_recovers_scale_and_yaw_and_beats_paper_velocity_case():
    """Scale 0.5, yaw 8 deg, scale drift 2e-4/m, GPS every 50 frames (sigma 1 m), two laps."""
    gt, truth, inp = _scenario(0)
    # the yaw checked is the correction of a known initial orientation (the first pose): orientation0 explicit
    aware = run_case(FusionCase("aware", method="aware_ekf", gps="xy", vo="velocity", gps_period_frames=50,
                                params={"sigma_vo": 0.1, "orientation0": "first_pose"}), inp)
    paper = run_case(paper_case("vo-velocity", gps_period_frames=50), inp)
    n = len(gt)
    late = slice(n // 2, None)  # second lap: the path has turned four times
    scale_err = aware.extras["scale"] / truth["scale"] - 1.0
    yaw_err = aware.extras["yaw_deg"] - 8.0
    print(f"scale err rms {100 * np.sqrt(np.mean(scale_err[late] ** 2)):.2f}%  final {100 * scale_err[-1]:.2f}%  "
          f"yaw err rms {np.sqrt(np.mean(yaw_err[late] ** 2)):.2f} deg  final {yaw_err[-1]:.2f} deg  "
          f"rmse aware {aware.rmse(gt).round(3)} paper case 4 {paper.rmse(gt).round(3)}")
    assert np.sqrt(np.mean(scale_err[late] ** 2)) < 0.02
    assert abs(scale_err[-1]) < 0.02
    assert np.sqrt(np.mean(yaw_err[late] ** 2)) < 1.0
    assert abs(yaw_err[-1]) < 1.0
    ra, rp = aware.rmse(gt), paper.rmse(gt)
    assert ra[0] < rp[0] and ra[1] < rp[1]
    # the reported 1-sigma of the scale is honest: final error within 3 sigma
    assert abs(math.log(aware.extras["scale"][-1] / truth["scale"][-1])) < 3 * aware.extras["scale_std_rel"][-1]


@pytest.mark.slow
def test_recovers_scale_and_yaw_over_seeds():
    for seed in range(1, 5):
        gt, truth, inp = _scenario(seed)
        # the yaw checked is the correction of a known initial orientation (the first pose): orientation0 explicit
        r = run_case(FusionCase("aware", method="aware_ekf", gps="xy", vo="velocity", gps_period_frames=50,
                                params={"sigma_vo": 0.1, "orientation0": "first_pose"}), inp)
        late = slice(len(gt) // 2, None)
        se = r.extras["scale"] / truth["scale"] - 1.0
        ye = r.extras["yaw_deg"] - 8.0
        print(seed, np.sqrt(np.mean(se[late] ** 2)), np.sqrt(np.mean(ye[late] ** 2)))
        assert np.sqrt(np.mean(se[late] ** 2)) < 0.02 and abs(se[-1]) < 0.02
        assert np.sqrt(np.mean(ye[late] ** 2)) < 1.0 and abs(ye[-1]) < 1.0


def test_observability_roll_about_travel_direction_needs_a_turn():
    """Full rotation: on the first straight (along +x) the rotation about x keeps its prior std; after the turn it drops."""
    gt, truth, inp = _scenario(0, laps=0.75)
    head = np.unwrap(np.arctan2(np.gradient(gt.positions[:, 1]), np.gradient(gt.positions[:, 0])))
    turn_start = int(np.argmax(np.abs(head - head[0]) > math.radians(1.0)))
    second_turn = int(np.argmax(np.abs(head - head[0]) > math.radians(91.0)))
    from bslam.fusion.inputs import fusion_arrays

    a = fusion_arrays(inp, FusionCase("a", gps="xyz", vo="velocity", gps_period_frames=50))
    res = run_aware_ekf(a["t_s"], a["vo_pos"], a["gnss_pos"], a["gnss_cov"], R0=a["R0"],
                        config=AwareEKFConfig(rotation="full", sigma_vo=0.1, sigma_rot0_deg=5.0))
    sx = res.rot_std_about_deg([1.0, 0.0, 0.0])
    sz = res.rot_std_about_deg([0.0, 0.0, 1.0])
    print(f"std about travel axis x: before turn {sx[turn_start - 1]:.2f} deg, after next straight "
          f"{sx[second_turn - 1]:.2f} deg; about z (yaw): {sz[turn_start - 1]:.2f} -> {sz[second_turn - 1]:.2f} deg")
    assert sx[turn_start - 1] > 0.95 * 5.0  # unobservable: still the prior
    assert sz[turn_start - 1] < 0.5 * 5.0  # heading is seen on the straight already
    assert sx[second_turn - 1] < 0.6 * sx[turn_start - 1]


def _simulate_model(cfg, R0, B, N, period, rng):
    """Truth and measurements drawn from the filter's own model (half steps, midpoint VO velocity)."""
    lay = cfg.layout
    n = lay.n
    dt = 0.04
    P0 = np.zeros(n)
    P0[0:3] = cfg.sigma_p0**2
    P0[3:6] = (cfg.scale0 * cfg.sigma_v0) ** 2
    P0[lay.lam] = cfg.sigma_lam0**2
    P0[lay.rot] = math.radians(cfg.sigma_rot0_deg) ** 2
    P0[lay.kap] = cfg.sigma_kappa0**2
    x = np.zeros((B, n))
    x[:, 0:3] = cfg.p0
    x[:, lay.lam] = math.log(cfg.scale0)
    from bslam.fusion.aware_model import vo_rotation as _rotation

    R, _ = _rotation(x, lay, R0)
    x[:, 3:6] = cfg.scale0 * np.einsum("bji,j->bi", R, np.asarray(cfg.v0))
    x = x + rng.normal(size=(B, n)) * np.sqrt(P0)
    X = np.zeros((B, N, n))
    X[:, 0] = x
    vel = np.zeros((B, N, 3))

    def step(x):
        xn, _, Q = process_model(x, dt / 2, lay, cfg, R0)
        return xn + np.einsum("bij,bj->bi", np.linalg.cholesky(Q + 1e-30 * np.eye(n)), rng.normal(size=(B, n)))

    for k in range(1, N):
        xm = step(x)
        vel[:, k] = xm[:, 3:6] + np.exp(xm[:, lay.lam])[:, None] * cfg.sigma_vo * rng.normal(size=(B, 3))
        x = step(xm)
        X[:, k] = x
    gi = np.arange(0, N, period)
    G = np.full((B, N, 3), np.nan)
    G[:, gi] = X[:, gi, 0:3] + rng.normal(size=(B, len(gi), 3))
    vo = np.zeros((B, N, 3))
    vo[:, 1:] = np.cumsum(vel[:, 1:] * dt, axis=1)
    return np.arange(N) * dt, X, vo, G


def test_nees_inside_chi2_band_when_noise_matches_model():
    """Monte Carlo (100 runs, fixed seed): per-frame run-averaged NEES inside the 95% band on >= 90% of frames."""
    cfg = AwareEKFConfig(sigma_vo=0.1, sigma_acc=0.5, sigma_lam_m=0.002, gnss_axes="xyz", p0=(0.0, 0.0, 0.0),
                         sigma_p0=1.0, v0=(1.5, 0.0, 0.0), sigma_v0=1.0, scale0=0.5, sigma_lam0=0.2, sigma_rot0_deg=5.0)
    R0 = geo.rotation_about_axis([1.0, 0.0, 0.0], 0.3)
    t, X, vo, G = _simulate_model(cfg, R0, 100, 400, 50, np.random.default_rng(1))
    res = run_aware_ekf(t, vo, G, 1.0, R0=R0, config=cfg)
    ne = nees(X - res.x, res.P)[:, 1:]
    s = chi2_summary(ne, cfg.layout.n)
    print(s)
    assert s.frac_frames_inside >= 0.9
    assert abs(s.mean / cfg.layout.n - 1.0) < 0.05
    nis = np.nanmean(res.nis_gnss)
    assert abs(nis / 3.0 - 1.0) < 0.15


def test_gating_rejects_multipath_and_keeps_rmse():
    gt, truth, clean = _scenario(3, laps=1.0)
    _, _, dirty = _scenario(3, laps=1.0, multipath=0.2)
    n_out = int(dirty.gnss.outlier.sum())
    assert n_out >= 4
    base = {"sigma_vo": 0.1}
    r_clean = run_case(FusionCase("c", method="aware_ekf", gps="xy", vo="velocity", gps_period_frames=50,
                                  params={**base, "gate": "reject"}), clean)
    r_gated = run_case(FusionCase("g", method="aware_ekf", gps="xy", vo="velocity", gps_period_frames=50,
                                  params={**base, "gate": "reject"}), dirty)
    r_raw = run_case(FusionCase("u", method="aware_ekf", gps="xy", vo="velocity", gps_period_frames=50,
                                params=base), dirty)
    c, g, u = (float(np.hypot(*r.rmse(gt)[:2])) for r in (r_clean, r_gated, r_raw))
    print(f"outliers {n_out}: rmse_xy clean {c:.3f} gated {g:.3f} ungated {u:.3f}; rejected "
          f"{r_gated.updates['gps'].accepted.size - r_gated.updates['gps'].accepted.sum()}")
    assert g < 1.2 * c
    assert u > 1.3 * c


def test_case_adapter_and_errors():
    gt, truth, inp = _scenario(0, laps=0.25)
    r = run_case(FusionCase("a", method="aware_ekf", gps="xyz", vo="position", gps_period_frames=10,
                            params={"sigma_vo": 0.01}), inp)
    assert r.positions_world.shape == (len(gt), 3)
    assert set(r.updates) == {"gps", "vo_position"}
    assert r.velocities_world.shape == (len(gt), 3) and np.all(np.isfinite(r.velocity_covariance))
    with pytest.raises(ConfigError):
        run_case(FusionCase("a", method="aware_ekf", vo="velocity", params={"no_such_key": 1}), inp)
    with pytest.raises(ConfigError):
        AwareEKFConfig(rotation="pitch")
    with pytest.raises(InputError):
        run_aware_ekf(np.array([0.0, 0.0, 1.0]), np.zeros((3, 3)), np.zeros((3, 3)), 1.0)
    with pytest.raises(InputError):
        run_aware_ekf(np.arange(3.0), np.zeros((4, 3)), np.zeros((3, 3)), 1.0)


def test_vo_gate_reacquires_after_a_lock_out():
    """A confidently wrong velocity (prior 0.1 m/s std, 45 deg off) on a 15 m-radius circle at 5 m/s with exact VO:
    a hard VO gate that never forces refuses every VO measurement (the filter dead-reckons, 4.8 m off); with
    re-acquisition after 10 refusals in a row it adopts the VO and stays within the GNSS noise."""
    from bslam.fusion.aware_ekf import VO_MAX_REJECTS, config_from_params
    from bslam.fusion.robust import GatePolicy, chi2_threshold

    rng = np.random.default_rng(0)
    fps, N, r, v = 25.0, 300, 15.0, 5.0
    t = np.arange(N) / fps
    truth = np.stack([r * np.sin(v / r * t), r * (1 - np.cos(v / r * t)), np.zeros(N)], 1)
    vo = truth + 0.002 * rng.normal(size=(N, 3))
    G = np.full((N, 3), np.nan)
    gi = np.arange(0, N, 25)
    G[gi] = truth[gi] + rng.normal(size=(len(gi), 3))
    out = {}
    for K in (0, VO_MAX_REJECTS):
        cfg = AwareEKFConfig(gnss_axes="xyz", vo_measurement="velocity", p0=(0.0, 0.0, 0.0), v0=(3.5, -3.5, 0.0),
                             sigma_v0=0.1, scale0=1.0, gate_vo=GatePolicy("reject", 0.9999, K))
        res = run_aware_ekf(t, vo, G, 1.0, config=cfg)
        e = np.linalg.norm(res.x[:, :2] - truth[:, :2], axis=1)
        out[K] = (e[-100:].max(), np.mean(res.nis_vo[50:] <= chi2_threshold(3, 0.9999)))
    assert out[0][0] > 3.0 and out[0][1] == 0.0  # locked out: no VO measurement passes after frame 50
    assert out[VO_MAX_REJECTS][0] < 1.5 and out[VO_MAX_REJECTS][1] > 0.95
    # the case parameter: default re-acquisition, 0 = never force
    assert config_from_params({"gate_vo": "reject"})[0].gate_vo.max_consecutive_rejects == VO_MAX_REJECTS
    assert config_from_params({"gate_vo": "reject", "gate_vo_max_rejects": 0})[0].gate_vo.max_consecutive_rejects == 0


def _straight_multipath(seed, n=500):
    """The gnss_receivers study's worst cell without rendering: city_straight's drive (100 m street, 1.67 m/s, 25 fps),
    a VO at 0.055 units/m (the built-in VO's there) with 3 deg heading error and 0.1 %/m scale drift, fixes every
    frame at sigma_h 2 m, sigma_v 1.5 m with multipath outliers (5 %, 8 sigma)."""
    from bslam.trajectory import straight

    gt = straight(n_frames=n, speed_mps=1.6667, fps=25.0, start_xy=(5.0, -2.0), height_m=1.5)
    T_vo, truth = synthetic_vo(gt, scale=0.055, yaw_deg=3.0, scale_drift_per_m=1e-3, noise_pos_m=0.002,
                               walk_pos_m=0.002, rng=np.random.default_rng(seed))
    fixes = simulate_gnss(gt, GnssConfig(period_frames=1, sigma_h_m=2.0, sigma_v_m=1.5, multipath_prob=0.05,
                                         multipath_scale=8.0), rng=np.random.default_rng(1000 + seed))
    return gt, truth, FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T_vo, gt=gt)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scale_holds_with_multipath_fixes_every_frame(seed):
    """Fixes every frame with multipath: a single outlier (16 m std) used to end the first VO+GNSS fit's 20 m stretch
    after 1-2 m of travel, and the fit over it started the filter 140-175 deg off in heading (stated to 10 deg) at
    0.01-0.5x the scale; the filter then drove the scale up to stop the backwards VO motion (s -> 0.6 units/m,
    11x the truth, on seed 0). Old code: aware EKF 6.70 / 4.77 / 3.10 m RMSE xy against GNSS alone 2.21 / 2.68 /
    2.28 m (seeds 0 / 1 / 2); the robust fit: 0.62 / 1.01 / 0.68 m."""
    gt, truth, inp = _straight_multipath(seed)
    gnss = run_case(FusionCase("g", method="paper_kf", gps="xyz", vo="none", params={"start": "gnss", "sv": 2.0}), inp)
    aware = run_case(FusionCase("a", method="aware_ekf", gps="xyz", vo="velocity",
                                params={"scale0": "gnss", "gate_vo": "reject"}), inp)
    o = aware.meta["orientation0"]
    rm = {k: float(np.sqrt(np.mean(np.sum(r.position_errors(gt)[:, :2] ** 2, axis=1)))) for k, r in
          (("gnss", gnss), ("aware", aware))}
    s = aware.extras["scale"]
    Rt = truth["T_world_vo"][:3, :3]
    head_t = math.degrees(math.atan2(Rt[1, 2], Rt[0, 2]))
    print(f"seed {seed}: {o}; rmse_xy gnss {rm['gnss']:.3f} aware {rm['aware']:.3f}; scale {s[0]:.4f} -> "
          f"{s[400]:.4f} (frame 400) -> {s[-1]:.4f}, truth {truth['scale'][-1]:.4f}")
    assert rm["aware"] < 0.6 * rm["gnss"]
    assert np.all(np.abs(np.log(s[100:] / truth["scale"][100:])) < 0.4)  # no runaway (old: up to 2.4)
    assert abs(o["heading_deg"] - head_t) < 5.0
    assert abs(math.log(o["vo_units_per_m"] / 0.055)) < o["sigma_log_scale"]
    assert o["n_outliers"] >= 1 and o["n_fixes"] >= 150  # the stretch is the 20 m driven, outliers left out


def test_robust_vo_gnss_fit_leaves_out_outliers():
    """A straight 20 m of fixes at 1 m with two 30-40 m outliers: the plain fit is pulled off, the robust fit keeps the
    rest and finds the scale and heading; fewer than 3 points or a VO that does not move: None."""
    from bslam.fusion.inputs import robust_vo_gnss_fit

    rng = np.random.default_rng(3)
    n = 60
    p = np.stack([np.linspace(0, 20, n), np.zeros(n), np.zeros(n)], 1)
    th = math.radians(30.0)
    Rz = np.array([[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]])
    src = 0.05 * p @ Rz  # VO: 0.05 units/m, rotated -30 deg
    dst = p + rng.normal(size=(n, 3))
    dst[[5, 50]] += [[-25.0, 20.0, 0.0], [30.0, -25.0, 0.0]]
    plain = geo.umeyama(src, dst, with_scale=True, yaw_only=True)  # 0.040 units/m, 23.0 deg
    sim, keep = robust_vo_gnss_fit(src, dst, 3.72)  # 0.047 units/m, 30.2 deg
    assert not keep[5] and not keep[50] and keep.sum() >= n - 5

    def yaw(R):
        return math.degrees(math.atan2(R[1, 0], R[0, 0]))

    assert abs(math.log(0.05 * sim.scale)) < 0.08 and abs(math.log(0.05 * plain.scale)) > 0.15
    assert abs(yaw(sim.R) - 30.0) < 1.0 and abs(yaw(plain.R) - 30.0) > 5.0
    assert robust_vo_gnss_fit(src[:2], dst[:2], 3.72) is None
    assert robust_vo_gnss_fit(np.zeros((5, 3)), dst[:5], 3.72) is None


@pytest.mark.parametrize("seed", [7, 8])
def test_start_is_not_a_multipath_fix_at_frame_0(seed):
    """The same street where the frame-0 fix is a multipath outlier (38 m off on seed 7, 15 m on seed 8): the filter
    used to start there stated to 2 m; ungated the scale took the error up (seed 7: 0.055 -> 0.031 by frame 50),
    gated it refused the next five good fixes. Before: aware 2.58 / 1.16 m, gated 4.22 / 1.69 m RMSE xy (GNSS alone
    3.22 / 2.44 m); now it starts at the first fit's track there: 0.98 / 0.84 m, gated 0.38 / 0.53 m."""
    from bslam.fusion.aware_ekf import AwareEKFMethod

    gt, truth, inp = _straight_multipath(seed)
    assert inp.gnss.outlier[0]
    cases = {"gnss": FusionCase("g", method="paper_kf", gps="xyz", vo="none", params={"start": "gnss", "sv": 2.0}),
             "aware": FusionCase("a", method="aware_ekf", gps="xyz", vo="velocity",
                                 params={"scale0": "gnss", "gate_vo": "reject"}),
             "gated": FusionCase("a", method="aware_ekf", gps="xyz", vo="velocity",
                                 params={"scale0": "gnss", "gate_vo": "reject", "gate": "reject"})}
    res = {k: run_case(c, inp) for k, c in cases.items()}
    rm = {k: float(np.sqrt(np.mean(np.sum(r.position_errors(gt)[:, :2] ** 2, axis=1)))) for k, r in res.items()}
    e0 = float(np.linalg.norm(res["aware"].position_errors(gt)[0, :2]))
    print(f"seed {seed}: rmse_xy {rm}; start error {e0:.2f} m (the fix's {np.linalg.norm(inp.gnss.true_error[0, :2]):.1f})")
    assert rm["aware"] < 0.6 * rm["gnss"] and rm["gated"] < 0.6 * rm["gnss"]
    assert e0 < 2.0
    o = res["aware"].meta["orientation0"]
    assert o["first_fix_outlier"] and o["frames"][0] == 0
    a, cfg, cov = AwareEKFMethod(cases["aware"]).prepare(inp)
    assert np.all(np.isnan(a["gnss_pos"][0])) and cfg.sigma_p0 == pytest.approx(2.0)  # the fix's reported sigma_h
    np.testing.assert_allclose(cfg.p0, o["first_fit_enu"])


def test_start_off_outlier_keeps_a_good_start():
    """A frame-0 fix the fit kept, a given p0, or a fit that starts later: the arrays and config come back as they were."""
    from bslam.fusion.aware_ekf import start_off_outlier

    g = np.zeros((4, 3))
    a = {"gnss_pos": g, "orientation0": {"first_fix_outlier": False, "frames": [0, 3], "first_fit_enu": [1.0, 2.0, 3.0]}}
    cfg = AwareEKFConfig()
    assert start_off_outlier(a, cfg, 2.0) == (a, cfg)
    a["orientation0"]["first_fix_outlier"] = True
    assert start_off_outlier(a, replace_cfg := AwareEKFConfig(p0=(0.0, 0.0, 0.0)), 2.0) == (a, replace_cfg)
    a["orientation0"]["frames"] = [2, 3]
    assert start_off_outlier(a, cfg, 2.0) == (a, cfg)
    a["orientation0"]["frames"] = [0, 3]
    a2, c2 = start_off_outlier(a, cfg, np.broadcast_to(np.diag([4.0, 4.0, 2.25]), (4, 3, 3)))
    assert np.all(np.isnan(a2["gnss_pos"][0])) and np.all(a2["gnss_pos"][1:] == 0) and np.all(g == 0)
    assert c2.p0 == (1.0, 2.0, 3.0) and c2.sigma_p0 == pytest.approx(2.0)
