"""The paper's KF: equal to an independent plain-numpy KF, its options, alignment, and the paper's findings."""

import math

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.errors import ConfigError, FusionError
from bslam.fusion import FusionCase, FusionInputs, method_names, run_case, synthetic_vo
from bslam.fusion.cases import CASE_NAMES, PAPER_CASES, gps_period_sweep, paper_case, run_paper_cases
from bslam.fusion.paper_kf import process_noise
from bslam.gnss import GnssConfig, simulate_gnss
from bslam.trajectory import loop, straight

# ----------------------------------------------------------------------------- an independent reference KF


def reference_kf(gt, fixes, T_vo, case, *, sv=0.2, sig_gps=1.0, sig_vo=5.0, sx0=0.02, sv0=0.4,
                 q_form="paper", update="joseph", gps_xyz=False, align_frames=None):
    """Plain numpy, written from the paper's equations only (no bslam fusion code)."""
    n = len(gt)
    fps = (n - 1) / (gt.t_s[-1] - gt.t_s[0])
    T = 1 / fps
    F = np.kron(np.eye(3), np.array([[1, T], [0, 1]]))
    d1, d2 = sv * T, sv * T * T / 2
    d3 = sv * T**3 / 3 + (d1 if q_form == "paper" else 0.0)
    Q = np.kron(np.eye(3), np.array([[d3, d2], [d2, d1]]))
    x = np.zeros(6)
    if case.initialized:
        v0 = (gt.positions[1] - gt.positions[0]) / (gt.t_s[1] - gt.t_s[0])  # one-sided difference at frame 0
        x = np.array([gt.positions[0, 0], v0[0], gt.positions[0, 1], v0[1], gt.positions[0, 2], v0[2]])
    P = np.diag([sx0**2, sv0**2] * 3)
    # GPS at frame k where k % period == 0 and a fix exists (simulated fixes are stamped at frame times)
    fix_at = {int(np.argmin(np.abs(gt.t_s - t))): i for i, t in enumerate(fixes.t_s)}
    gdim = 3 if gps_xyz else 2
    Hg = np.zeros((gdim, 6))
    for r in range(gdim):
        Hg[r, 2 * r] = 1
    R0 = gt.T_world_cam[0, :3, :3]
    t0 = gt.T_world_cam[0, :3, 3]
    p_vo = T_vo[:, :3, 3]
    if case.vo == "position":
        zvo, Hv = p_vo @ R0.T + t0, np.eye(6)[[0, 2, 4]]
    elif case.vo == "aligned":
        k = n if align_frames is None else align_frames
        s = geo.umeyama(p_vo[:k], gt.positions[:k])
        zvo, Hv = s.scale * p_vo @ s.R.T + s.t, np.eye(6)[[0, 2, 4]]
    elif case.vo == "velocity":
        zvo = np.zeros((n, 3))
        zvo[1:] = np.diff(p_vo, axis=0) * fps @ R0.T
        Hv = np.eye(6)[[1, 3, 5]]
    xs, Ps = [], []

    def upd(x, P, z, H, R):
        y = z - H @ x
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        A = np.eye(6) - K @ H
        P = A @ P @ A.T + (K @ R @ K.T if update == "joseph" else 0)
        return x + K @ y, P

    for k in range(n):
        if k > 0:
            x = F @ x
            P = F @ P @ F.T + Q
        if k % case.gps_period_frames == 0 and k in fix_at:
            x, P = upd(x, P, fixes.enu[fix_at[k]][:gdim], Hg, sig_gps**2 * np.eye(gdim))
        if case.vo != "none":
            x, P = upd(x, P, zvo[k], Hv, sig_vo**2 * np.eye(3))
        xs.append(x)
        Ps.append(P)
    return np.array(xs), np.array(Ps)


@pytest.fixture(scope="module")
def scene():
    gt = loop([[0, 0], [15, 0], [15, 10], [0, 10]], corner_radius_m=2.0, n_frames=400, pitch_deg=-3.0)
    fixes = simulate_gnss(gt, GnssConfig(sigma_h_m=1.0, sigma_v_m=1.5), rng=np.random.default_rng(11))
    T_vo, truth = synthetic_vo(gt, scale=0.5, scale_drift_per_m=0.004, noise_pos_m=0.02, noise_rot_deg=0.2,
                               rng=np.random.default_rng(12))
    return gt, fixes, T_vo, FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T_vo, gt=gt)


@pytest.mark.parametrize("method", ["paper_kf", "paper_kf_numpy"])
@pytest.mark.parametrize("name", list(PAPER_CASES))
@pytest.mark.parametrize("variant", ["default", "period7+init", "paper-update+textbook-q", "xyz"])
def test_equals_independent_numpy_kf(scene, method, name, variant):
    gt, fixes, T_vo, inputs = scene
    kw, ref_kw = {}, {}
    if variant == "period7+init":
        kw = dict(gps_period_frames=7, initialized=True)
    elif variant == "paper-update+textbook-q":
        kw = dict(update="paper", process_noise="textbook")
        ref_kw = dict(update="paper", q_form="textbook")
    elif variant == "xyz":
        kw = dict(gps="xyz", align_frames=200)
        ref_kw = dict(gps_xyz=True, align_frames=200 if name == "vo-aligned" else None)
    if name == "vo-aligned" and "align_frames" not in kw:  # default: causal fit on the first 2 s
        ref_kw["align_frames"] = int(np.sum(gt.t_s <= gt.t_s[0] + 2.0 + 1e-9))
    case = paper_case(name, method=method, **kw)
    res = run_case(case, inputs)
    xs, Ps = reference_kf(gt, fixes, T_vo, case, **ref_kw)
    np.testing.assert_allclose(res.state, xs, rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.covariance, Ps, rtol=0, atol=1e-10)
    assert res.case == case.name and res.method == method
    # per-update records: GPS first, then VO; NIS = nu^T S^-1 nu
    g = res.updates["gps"]
    assert len(g) == len(range(0, len(gt), case.gps_period_frames))
    np.testing.assert_allclose(g.nis, np.einsum("ki,kij,kj->k", g.innovation, np.linalg.inv(g.S), g.innovation))


def test_paper_process_noise_exactly_as_printed():
    T, sv = 0.04, 0.2
    Q = process_noise(T, sv, "paper")
    assert Q[0, 0] == pytest.approx(sv * T**3 / 3 + sv * T, rel=1e-15)
    assert Q[0, 1] == pytest.approx(sv * T**2 / 2, rel=1e-15) and Q[1, 1] == pytest.approx(sv * T, rel=1e-15)
    Qt = process_noise(T, sv, "textbook")
    assert Qt[0, 0] == pytest.approx(sv * T**3 / 3, rel=1e-15)
    # interleaved order [x vx y vy z vz]: no cross-axis terms
    assert Q[0, 2] == 0 and Q[1, 3] == 0 and Q[4, 5] == Q[0, 1]


def test_joseph_vs_paper_update_shows_the_omission(scene):
    *_, inputs = scene
    a = run_case(paper_case("gps"), inputs)
    b = run_case(paper_case("gps", update="paper"), inputs)
    # same gains sequence only at the first update; afterwards the paper's P is smaller (over-confident)
    assert np.all(np.trace(b.position_covariance[5:, :2, :2], axis1=1, axis2=2)
                  < np.trace(a.position_covariance[5:, :2, :2], axis1=1, axis2=2))
    # the steady-state Joseph variance matches the discrete Riccati fixed point (P is consistent)
    assert a.position_covariance[-1, 0, 0] == pytest.approx(a.position_covariance[-2, 0, 0], rel=1e-6)


def test_umeyama_recovers_known_similarity_noise_free():
    gt = loop([[0, 0], [10, 0], [10, 8], [0, 8]], corner_radius_m=2.0, pitch_deg=-5.0)  # a planar loop
    Toff = geo.make_pose(geo.rotation_about_axis([0.3, -1, 0.2], 0.7), [1.0, 2.0, -0.5])
    T_vo, truth = synthetic_vo(gt, scale=0.37, yaw_deg=12.0, T_offset=Toff)
    inputs = FusionInputs(t_s=gt.t_s, T_vo_cam=T_vo, gt=gt)
    res = run_case(paper_case("vo-aligned", gps="none", align_window_s="all"), inputs)  # oracle: all frames
    al = res.extras["alignment"]
    T_wv = truth["T_world_vo"]
    assert abs(al["scale"] - 1 / 0.37) < 1e-9
    np.testing.assert_allclose(np.array(al["R"]), T_wv[:3, :3], atol=1e-9)
    np.testing.assert_allclose(np.array(al["t"]), T_wv[:3, 3], atol=1e-9)
    # first K frames only
    res_k = run_case(paper_case("vo-aligned", gps="none", align_frames=200), inputs)  # 200 frames span two sides
    assert abs(res_k.extras["alignment"]["scale"] - 1 / 0.37) < 1e-9


def test_vo_velocity_is_rotated_not_scaled():
    from bslam.fusion.paper_kf import vo_velocity_world

    gt = straight(n_frames=50, speed_mps=2.0, heading_deg=30.0)
    T_vo, _ = synthetic_vo(gt, scale=0.5)
    v = vo_velocity_world(FusionInputs(t_s=gt.t_s, T_vo_cam=T_vo, gt=gt))
    want = 0.5 * 2.0 * np.array([math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0])
    np.testing.assert_allclose(v[1:], np.broadcast_to(want, (49, 3)), atol=1e-9)
    np.testing.assert_allclose(v[0], 0.0)


def test_rmse_over_all_frames_and_metrics(scene):
    *_, inputs = scene
    res = run_case(paper_case("gps"), inputs)
    e = res.positions_world - inputs.gt_positions
    np.testing.assert_allclose(res.rmse(inputs), np.sqrt(np.mean(e**2, axis=0)))
    m = res.metrics(inputs, axes="xy")
    assert m["rmse_m"]["x"] == pytest.approx(np.sqrt(np.mean(e[:, 0] ** 2)))
    assert m["nis"]["gps"]["n_updates"] == len(inputs.t_s) and m["nis"]["gps"]["dof"] == 2


def test_errors_and_registry(scene):
    gt, fixes, T_vo, inputs = scene
    assert {"paper_kf", "paper_kf_numpy"} <= set(method_names())
    assert "gps-period-sweep" in CASE_NAMES
    with pytest.raises(ConfigError):
        run_case(paper_case("gps", sigma_gpss=1.0), inputs)
    with pytest.raises(ConfigError):
        run_case(FusionCase("x", method="no-such-filter"), inputs)
    with pytest.raises(ConfigError):
        paper_case("nope")
    with pytest.raises(FusionError):
        run_case(paper_case("vo-velocity"), FusionInputs(t_s=gt.t_s, gnss=fixes, gt=gt))
    with pytest.raises(FusionError):
        run_case(paper_case("gps"), FusionInputs(t_s=gt.t_s, gt=gt))
    # VO frames without a pose make no VO update
    T2 = T_vo.copy()
    T2[100:120] = np.nan
    res = run_case(paper_case("vo-velocity"), inputs.replace(T_vo_cam=T2, vo_valid=None))
    fr = res.updates["vo_velocity"].frame
    assert not np.any((fr >= 100) & (fr <= 120)) and len(fr) == len(gt) - 21


# ----------------------------------------------------------------------------- the paper's findings


def _findings_inputs(gt, seed=5):
    fixes = simulate_gnss(gt, GnssConfig(sigma_h_m=1.0, sigma_v_m=1.0), rng=np.random.default_rng(seed))
    T_vo, _ = synthetic_vo(gt, scale=0.5, scale_drift_per_m=0.005, noise_pos_m=0.02, noise_rot_deg=0.1,
                           rng=np.random.default_rng(seed + 1))
    return FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T_vo, gt=gt)


def _quarters(res, inputs):
    e = np.hypot(*res.position_errors(inputs)[:, :2].T)
    q = len(e) // 4
    return np.array([np.sqrt(np.mean(e[i * q:(i + 1) * q] ** 2)) for i in range(4)])


def test_raw_vo_position_fusion_drifts_away():
    gt = straight(n_frames=2000, speed_mps=1.6667)  # 133 m
    inputs = _findings_inputs(gt)
    gps = _quarters(run_case(paper_case("gps", method="paper_kf_numpy", gps_period_frames=25), inputs), inputs)
    raw = _quarters(run_case(paper_case("vo-position", method="paper_kf_numpy", gps_period_frames=25), inputs), inputs)
    assert np.all(np.diff(raw) > 0)  # the error grows along the path
    assert raw[-1] > 3 * raw[0] and raw[-1] > 5 * gps[-1]
    assert gps[-1] < 1.5  # GPS alone stays bounded


def test_vo_velocity_with_gps_every_50_frames_converges():
    gt = loop([[0, 0], [40, 0], [40, 30], [0, 30]], n_frames=2500)
    inputs = _findings_inputs(gt)
    vel = run_case(paper_case("vo-velocity", method="paper_kf_numpy", gps_period_frames=50), inputs)
    q = _quarters(vel, inputs)
    assert q[-1] < 0.75 * q[0] and q[-1] < 2.0  # converges from the x0 = 0 start and stays bounded
    gps_only = run_case(paper_case("gps", method="paper_kf_numpy", gps_period_frames=50), inputs)
    assert np.hypot(*vel.rmse(inputs)[:2]) < np.hypot(*gps_only.rmse(inputs)[:2])


def test_gps_period_sweep_error_grows_with_period():
    gt = loop([[0, 0], [40, 0], [40, 30], [0, 30]], n_frames=2500)
    inputs = _findings_inputs(gt)
    rows = gps_period_sweep(inputs, method="paper_kf_numpy")
    assert [r.period_frames for r in rows] == [1, 2, 5, 10, 25, 50]
    xy = np.array([r.rmse_xy for r in rows])
    assert np.all(np.diff(xy) > 0)
    assert rows[-1].period_s == pytest.approx(2.0)


def test_run_paper_cases_names(scene):
    *_, inputs = scene
    results = run_paper_cases(inputs, method="paper_kf_numpy", initialized=True)
    assert set(results) == set(PAPER_CASES)
    assert all(r.case.endswith("+init") for r in results.values())


@pytest.mark.parametrize("orientation", ["gt", "vo"])
def test_lever_arm_compensation(orientation):
    gt = straight(n_frames=600, speed_mps=1.5, heading_deg=40.0)
    lever = (0.2, -0.6, 0.1)  # antenna above and right of the camera (CV axes)
    fx = simulate_gnss(gt, GnssConfig(sigma_h_m=0.0, sigma_v_m=0.0, lever_arm_cam=lever), rng=np.random.default_rng(0))
    T_vo, _ = synthetic_vo(gt, scale=0.5)
    inputs = FusionInputs(t_s=gt.t_s, gnss=fx, T_vo_cam=T_vo, gt=gt)
    plain = run_case(paper_case("gps", gps="xyz", initialized=True), inputs)
    comp = run_case(paper_case("gps", gps="xyz", initialized=True, lever_arm_cam=lever,
                               lever_arm_orientation=orientation), inputs)
    off = gt.T_world_cam[0, :3, :3] @ np.array(lever)
    np.testing.assert_allclose(plain.position_errors(gt)[-1], off, atol=1e-3)  # estimates the antenna
    assert np.abs(comp.position_errors(gt)[-100:]).max() < 1e-3  # estimates the camera


def test_state_nees_matches_manual(scene):
    *_, inputs = scene
    res = run_case(paper_case("vo-velocity", initialized=True), inputs)
    truth = np.zeros_like(res.state)
    truth[:, [0, 2, 4]] = inputs.gt_positions
    truth[:, [1, 3, 5]] = inputs.gt_velocities
    e = res.state - truth
    want = np.array([ek @ np.linalg.solve(Pk, ek) for ek, Pk in zip(e, res.covariance)])
    np.testing.assert_allclose(res.nees_state(truth), want, rtol=1e-9)
    np.testing.assert_allclose(res.nees_position(inputs),
                               [ek[[0, 2, 4]] @ np.linalg.solve(Pk[np.ix_([0, 2, 4], [0, 2, 4])], ek[[0, 2, 4]])
                                for ek, Pk in zip(e, res.covariance)], rtol=1e-9)
