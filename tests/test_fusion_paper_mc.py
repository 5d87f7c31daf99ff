"""Monte Carlo: the batched numpy KF equals filterpy, and NEES / NIS are chi-square consistent."""

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.fusion import FusionInputs, chi2_mean_bounds, run_case
from bslam.fusion.batch_kf import batch_kf
from bslam.fusion.cases import paper_case
from bslam.fusion.montecarlo import gnss_run_seeds, monte_carlo
from bslam.fusion.paper_kf import Measurement, process_noise, selection_matrix, transition_matrix
from bslam.gnss import GnssConfig, GnssFixes, simulate_gnss
from bslam.trajectory import Trajectory, loop


def _model_truth(rng, n_runs, n, T, Q, P0):
    """States drawn from the filter's own model: x0 ~ N(0, P0), x_k = F x_{k-1} + w, w ~ N(0, Q)."""
    F = transition_matrix(T)
    LQ = np.linalg.cholesky(Q)
    x = rng.standard_normal((n_runs, 6)) @ np.linalg.cholesky(P0).T
    out = np.zeros((n_runs, n, 6))
    out[:, 0] = x
    for k in range(1, n):
        x = x @ F.T + rng.standard_normal((n_runs, 6)) @ LQ.T
        out[:, k] = x
    return out


@pytest.mark.parametrize("q_form", ["paper", "textbook"])
def test_nees_nis_inside_chi2_bounds_when_model_matches(q_form):
    rng = np.random.default_rng(2024)
    M, N, T, sv = 200, 400, 0.04, 0.2
    Q = process_noise(T, sv, q_form)
    P0 = np.diag([0.02**2, 0.4**2] * 3)
    truth = _model_truth(rng, M, N, T, Q, P0)
    Hg, Hv = selection_matrix([0, 2, 4]), selection_matrix([1, 3, 5])
    sg, svo = 1.0, 0.3
    zg = truth @ Hg.T + sg * rng.standard_normal((M, N, 3))
    zv = truth @ Hv.T + svo * rng.standard_normal((M, N, 3))
    zg[:, 1::3] = np.nan  # GPS missing on some frames: the schedule is shared by all runs
    meas = [Measurement("gps", Hg, zg, np.broadcast_to(sg**2 * np.eye(3), (N, 3, 3))),
            Measurement("vo_velocity", Hv, zv, np.broadcast_to(svo**2 * np.eye(3), (N, 3, 3)))]
    out = batch_kf(transition_matrix(T), Q, np.zeros(6), P0, meas, N)
    e = out.x - truth
    ne = np.einsum("bki,kij,bkj->bk", e, np.linalg.inv(out.P), e)  # (M,N), 6 dof
    lo, hi = chi2_mean_bounds(6, M)
    per_frame = ne.mean(axis=0)
    assert np.mean((per_frame > lo) & (per_frame < hi)) >= 0.9
    assert lo < ne.mean() < hi
    for sensor, dof in (("gps", 3), ("vo_velocity", 3)):
        nis = out.updates[sensor][3]  # (M,K)
        lo, hi = chi2_mean_bounds(dof, M)
        per_update = nis.mean(axis=0)
        assert np.mean((per_update > lo) & (per_update < hi)) >= 0.9
        assert lo < nis.mean() < hi
    # the paper's update (K R K^T dropped) is over-confident on the same data
    bad = batch_kf(transition_matrix(T), Q, np.zeros(6), P0, meas, N, update="paper")
    eb = bad.x - truth
    ne_bad = np.einsum("bki,kij,bkj->bk", eb, np.linalg.inv(bad.P), eb)
    assert ne_bad.mean() > chi2_mean_bounds(6, M)[1]


@pytest.fixture(scope="module")
def mc_scene():
    gt = loop([[0, 0], [15, 0], [15, 10], [0, 10]], corner_radius_m=2.0, n_frames=300)
    return gt, FusionInputs(t_s=gt.t_s, gt=gt)


def test_monte_carlo_equals_per_run_filterpy(mc_scene):
    gt, inputs = mc_scene
    cfg = GnssConfig(sigma_h_m=1.0, sigma_v_m=2.0, gm_sigma_h_m=0.3, gm_tau_s=3.0)
    case = paper_case("gps", gps="xyz", gps_period_frames=3, initialized=True)
    mc = monte_carlo(inputs, case, cfg, n_runs=4, seed=7, keep_states=True)
    errs = []
    for r, g in enumerate(gnss_run_seeds(7, 4)):
        res = run_case(case, inputs.replace(gnss=simulate_gnss(gt, cfg, rng=g)))
        np.testing.assert_allclose(mc.states[r], res.state, rtol=0, atol=1e-10)
        np.testing.assert_allclose(mc.covariance, res.covariance, rtol=0, atol=1e-10)
        np.testing.assert_allclose(mc.nis["gps"][r], res.updates["gps"].nis, rtol=0, atol=1e-9)
        errs.append(res.position_errors(gt))
    errs = np.array(errs)
    np.testing.assert_allclose(mc.rmse_per_frame, np.sqrt(np.mean(errs**2, axis=0)), atol=1e-10)
    np.testing.assert_allclose(mc.rmse_overall, np.sqrt(np.mean(errs.reshape(-1, 3) ** 2, axis=0)), atol=1e-10)
    s = mc.summary()
    assert s["n_runs"] == 4 and set(s["rmse_m"]) == {"x", "y", "z"}


def test_batch_with_per_run_R_equals_filterpy(mc_scene):
    gt, inputs = mc_scene
    base = simulate_gnss(gt, GnssConfig(sigma_h_m=1.0, sigma_v_m=1.0), rng=np.random.default_rng(3))
    runs = []
    for scale in (0.5, 2.0):
        fx = GnssFixes(t_s=base.t_s, enu=base.enu, cov=base.cov * scale**2 * np.linspace(0.5, 2, len(base))[:, None, None],
                       origin=base.origin)
        runs.append(fx)
    case = paper_case("gps", gps_r="reported", sv=0.5)
    res = [run_case(case, inputs.replace(gnss=fx)) for fx in runs]
    H = selection_matrix([0, 2])
    z = np.stack([fx.enu[:, :2] for fx in runs])
    R = np.stack([fx.cov[:, :2, :2] for fx in runs])
    T = 1 / inputs.fps
    out = batch_kf(transition_matrix(T), process_noise(T, 0.5), np.zeros(6), np.diag([0.02**2, 0.4**2] * 3),
                   [Measurement("gps", H, z, R)], len(gt))
    assert out.P.ndim == 4
    for b in range(2):
        np.testing.assert_allclose(out.x[b], res[b].state, rtol=0, atol=1e-10)
        np.testing.assert_allclose(out.P[b], res[b].covariance, rtol=0, atol=1e-10)


def test_monte_carlo_position_nees_consistent_on_constant_velocity_truth():
    """Straight constant-velocity truth, GPS xyz noise as modelled, Q ~ 0: the position NEES is chi2(3)."""
    n = 500
    t = np.arange(n) / 25.0
    p = np.column_stack([2.0 * t, -1.0 * t, np.full(n, 1.5)])
    gt = Trajectory(t, geo.make_pose(np.eye(3), p))
    inputs = FusionInputs(t_s=t, gt=gt)
    cfg = GnssConfig(sigma_h_m=1.0, sigma_v_m=1.0)
    # a vague prior (recursive least squares) and near-zero process noise: the estimate is the exact LS fit
    case = paper_case("gps", gps="xyz", initialized=True, sv=1e-12, process_noise="textbook",
                      sigma_x0_m=1e3, sigma_v0_mps=1e3)
    M = 100
    mc = monte_carlo(inputs, case, cfg, n_runs=M, seed=1)
    lo, hi = chi2_mean_bounds(3, M)
    per_frame = mc.nees_position[:, 1:].mean(axis=0)
    assert np.mean((per_frame > lo) & (per_frame < hi)) >= 0.9
    lo_n, hi_n = chi2_mean_bounds(3, M)
    assert lo_n < mc.nis["gps"].mean() < hi_n


@pytest.mark.parametrize("update", ["joseph", "paper", "standard"])
def test_numba_and_numpy_engines_agree(mc_scene, update):
    gt, inputs = mc_scene
    case = paper_case("gps", gps_period_frames=4, update=update)
    cfg = GnssConfig(sigma_h_m=1.0, sigma_v_m=1.0)
    a = monte_carlo(inputs, case, cfg, n_runs=20, seed=3, keep_states=True, engine="numba")
    b = monte_carlo(inputs, case, cfg, n_runs=20, seed=3, keep_states=True, engine="numpy")
    np.testing.assert_allclose(a.states, b.states, rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.nis["gps"], b.nis["gps"], rtol=0, atol=1e-9)


def test_start_gnss_monte_carlo_equals_per_run_filterpy(mc_scene):
    """start='gnss': each run starts at its own frame-0 fix with the fix's covariance, and that fix is not
    used again; the batch Monte Carlo equals filterpy run by run."""
    gt, inputs = mc_scene
    cfg = GnssConfig(sigma_h_m=1.0, sigma_v_m=2.0)
    case = paper_case("gps", gps="xy", start="gnss")
    mc = monte_carlo(inputs, case, cfg, n_runs=3, seed=5, keep_states=True)
    for r, g in enumerate(gnss_run_seeds(5, 3)):
        fx = simulate_gnss(gt, cfg, rng=g)
        res = run_case(case, inputs.replace(gnss=fx))
        np.testing.assert_allclose(res.state[0, [0, 2, 4]], fx.enu[0], rtol=0, atol=1e-12)  # no update at frame 0
        np.testing.assert_allclose(res.position_covariance[0], fx.cov[0], rtol=0, atol=1e-12)
        assert 0 not in set(res.updates["gps"].frame.tolist())
        np.testing.assert_allclose(mc.states[r], res.state, rtol=0, atol=1e-10)
        np.testing.assert_allclose(mc.covariance, res.covariance, rtol=0, atol=1e-10)


def test_start_gnss_is_consistent_where_the_paper_start_is_not():
    """Constant-velocity truth 1.5 m above the origin, GPS x y z as modelled: started from the first fix with
    its covariance the position NEES is chi2(3) from frame 0 on; the paper's x0 = 0 (sigma 0.02 m) is not."""
    n = 200
    t = np.arange(n) / 25.0
    p = np.column_stack([5.0 + 2.0 * t, -3.0 - 1.0 * t, np.full(n, 1.5)])
    gt = Trajectory(t, geo.make_pose(np.eye(3), p))
    inputs = FusionInputs(t_s=t, gt=gt)
    cfg = GnssConfig(sigma_h_m=1.0, sigma_v_m=1.0)
    M = 200
    lo, hi = chi2_mean_bounds(3, M)
    kw = dict(gps="xyz", sv=1e-12, process_noise="textbook", sigma_v0_mps=10.0)
    real = monte_carlo(inputs, paper_case("gps", start="gnss", **kw), cfg, n_runs=M, seed=2)
    per_frame = real.nees_position.mean(axis=0)
    assert lo < per_frame[0] < hi
    assert np.mean((per_frame > lo) & (per_frame < hi)) >= 0.9
    paper = monte_carlo(inputs, paper_case("gps", **kw), cfg, n_runs=M, seed=2)
    assert paper.nees_position.mean(axis=0)[0] > 100 * hi


def test_start_gnss_needs_a_fix_at_the_first_frame_and_excludes_x0(mc_scene):
    from bslam.errors import ConfigError, FusionError

    gt, inputs = mc_scene
    fx = simulate_gnss(gt, GnssConfig(sigma_h_m=1.0, sigma_v_m=1.0), rng=np.random.default_rng(0))
    late = GnssFixes(t_s=fx.t_s[5:], enu=fx.enu[5:], cov=fx.cov[5:], origin=fx.origin)
    with pytest.raises(FusionError, match="start='gnss' needs a GNSS fix at the first frame"):
        run_case(paper_case("gps", start="gnss"), inputs.replace(gnss=late))
    with pytest.raises(ConfigError, match="excludes x0_m and initialized"):
        run_case(paper_case("gps", start="gnss", initialized=True), inputs.replace(gnss=fx))
    with pytest.raises(ConfigError, match="start must be one of"):
        run_case(paper_case("gps", start="first-fix"), inputs.replace(gnss=fx))
