"""VO segments: a VO that restarts in a new frame and scale is placed per segment, once, for every filter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.dso.interface import FrameStatus, VOResult, place_segments
from bslam.errors import FusionError
from bslam.fusion import FusionCase, FusionInputs, run_case
from bslam.fusion.cases import paper_case
from bslam.gnss.simulate import GnssConfig, simulate_gnss
from bslam.trajectory import Trajectory, loop

# three segments (frames [start, stop)), each in its own VO frame (its first camera) and scale [VO units/m]
SEGMENTS = [(0, 110, 0.5), (116, 230, 2.0), (230, 330, 1.3)]  # a gap of 6 lost frames, then an immediate restart


def _scene():
    gt = loop([[0, 0], [15, 0], [15, 10], [0, 10]], speed_mps=4.0, corner_radius_m=3.0, n_frames=330, pitch_deg=-4.0)
    n = len(gt)
    T = np.full((n, 4, 4), np.nan)
    seg = np.full(n, -1)
    for j, (a, b, s) in enumerate(SEGMENTS):
        T0inv = geo.invert(gt.T_world_cam[a])
        Tj = T0inv @ gt.T_world_cam[a:b]  # the segment's VO frame = its first camera's frame
        Tj[:, :3, 3] *= s
        T[a:b] = Tj
        seg[a:b] = j
    rng = np.random.default_rng(3)
    ok = seg >= 0
    T[ok, :3, 3] += 0.002 * rng.standard_normal((ok.sum(), 3))
    fixes = simulate_gnss(gt, GnssConfig(sigma_h_m=0.8, sigma_v_m=1.2, period_frames=5), rng=np.random.default_rng(4))
    return gt, fixes, T, seg


@pytest.fixture(scope="module")
def scene():
    return _scene()


def _rotated_into_world(gt, T):
    """The same VO poses with each segment's frame turned into world axes (origin and VO units kept)."""
    out = T.copy()
    for a, b, _s in SEGMENTS:
        R = gt.T_world_cam[a][:3, :3]
        out[a:b] = geo.make_pose(R @ T[a:b, :3, :3], T[a:b, :3, 3] @ R.T)
    return out


CASES = [
    paper_case("vo-position", gps_period_frames=5),
    paper_case("vo-velocity", gps_period_frames=5),
    paper_case("vo-velocity", gps_period_frames=5, lever_arm_cam=[0.0, -1.2, 0.3]),
    FusionCase("aware", method="aware_ekf", gps="xy", vo="velocity", params={"sigma_gps_m": 0.8}),
    FusionCase("aware-pos", method="aware_ekf", gps="xy", vo="position", params={"sigma_gps_m": 0.8}),
    FusionCase("aware-rts", method="aware_ekf_rts", gps="xy", vo="velocity", params={"sigma_gps_m": 0.8}),
    FusionCase("ctrv", method="ctrv_ukf", gps="xy", vo="velocity", params={"aware": True, "sigma_gps_m": 0.8}),
    FusionCase("ca", method="ca_ekf", gps="xy", vo="velocity", params={"aware": True, "sigma_gps_m": 0.8}),
    FusionCase("pf", method="particle", gps="xy", vo="velocity", params={"n_particles": 300, "sigma_gps_m": 0.8}),
    FusionCase("pg", method="posegraph", gps="xy", vo="velocity", gps_period_frames=10, params={"sigma_gps_m": 0.8}),
]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_each_filter_equals_the_filter_on_the_correct_placement(scene, case):
    gt, fixes, T, seg = scene
    if case.method != "paper_kf":  # the placement is the thing tested: the first segment's known (first_pose)
        case = case.replace(params={**case.params, "orientation0": "first_pose"})
    a = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T, vo_segment=seg, gt=gt, vo_placement="oracle")
    # the correct placement given another way: VO frames in world axes, placed by a translation only
    Tb = _rotated_into_world(gt, T)
    b = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=Tb, vo_segment=seg, gt=gt,
                     T_world_vo={j: geo.make_pose(None, gt.positions[a]) for j, (a, _b, _s) in enumerate(SEGMENTS)})
    ra, rb = run_case(case, a), run_case(case, b)
    assert np.all(np.isfinite(ra.positions_world)) and np.all(np.isfinite(rb.positions_world))
    np.testing.assert_allclose(ra.rmse(gt), rb.rmse(gt), rtol=1e-9, atol=1e-9)


def test_placement_per_segment_is_what_the_filters_see(scene):
    gt, fixes, T, seg = scene
    a = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T, vo_segment=seg, gt=gt, vo_placement="oracle")
    p = a.vo_positions_world()
    for a0, b0, s in SEGMENTS:  # raw (unscaled) VO placed at each segment's first ground-truth pose
        want = gt.positions[a0] + (gt.positions[a0:b0] - gt.positions[a0]) * s
        np.testing.assert_allclose(p[a0:b0], want, atol=0.02)
    assert np.all(np.isnan(p[110:116]))
    # a velocity is never differenced across a boundary (nor over the gap)
    v = a.vo_velocity_world("skip")
    assert np.all(np.isnan(v[[0, 110, 116, 230]]))
    assert np.all(np.isfinite(v[[1, 109, 117, 229, 231]]))
    res = run_case(paper_case("vo-velocity"), a)
    assert len(res.updates["vo_velocity"]) == 330 - 6 - 3 + 1  # frame 0 (zero velocity) + steps inside segments
    # ignoring the segments (one frame for all, as before) gets the later segments badly wrong
    one = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T, gt=gt)
    ok = seg >= 0

    def rot_err_deg(inp):
        dR = np.swapaxes(inp.vo_rotations_world()[ok], -1, -2) @ gt.T_world_cam[ok][:, :3, :3]
        return np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))

    assert rot_err_deg(a).max() < 1e-4  # arccos round-off
    assert rot_err_deg(one)[seg[ok] > 0].max() > 30.0


def test_causal_placement_uses_no_ground_truth_after_the_first_pose(scene):
    gt, fixes, T, seg = scene
    status = np.where(seg >= 0, FrameStatus.TRACKED, FrameStatus.LOST)
    vo = VOResult(gt.t_s, T, status, np.zeros(len(gt), dtype=bool), segment=seg)
    causal = place_segments(vo, gt)
    oracle = place_segments(vo, gt, placement="oracle")
    assert [s.source for s in causal] == ["ground_truth", "chained", "chained"]
    assert [s.source for s in oracle] == ["ground_truth"] * 3
    # oracle: each segment at its own origin's ground truth
    for s, (a, _b, _sc) in zip(oracle, SEGMENTS):
        np.testing.assert_allclose(s.world_from_vo.R, gt.T_world_cam[a][:3, :3], atol=1e-12)
    # causal: changing the ground truth after the first frame changes nothing
    T2 = gt.T_world_cam.copy()
    T2[1:, :3, 3] += 50.0
    gt2 = Trajectory(gt.t_s, T2)
    causal2 = place_segments(vo, gt2)
    for s1, s2 in zip(causal, causal2):
        np.testing.assert_allclose(s1.world_from_vo.R, s2.world_from_vo.R, atol=1e-12)
        np.testing.assert_allclose(s1.world_from_vo.t, s2.world_from_vo.t, atol=1e-12)
    # chained rotation: the last placed camera of the previous segment
    last = causal[0].world_from_vo.apply_poses(T[109])
    np.testing.assert_allclose(causal[1].world_from_vo.R, last[:3, :3], atol=1e-12)


def test_scale_aware_filter_reopens_scale_at_each_restart(scene):
    gt, fixes, T, seg = scene
    inp = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T, vo_segment=seg, gt=gt)  # causal placement
    res = run_case(FusionCase("aware", method="aware_ekf", gps="xy", vo="velocity", params={"sigma_gps_m": 0.8}), inp)
    lam_std = res.extras["scale_std_rel"]
    for j, (a, b, s) in enumerate(SEGMENTS):
        if j:  # re-opened: the prior std of log-scale (1.0) again, not the old segment's
            assert lam_std[a] > 0.9
        assert abs(res.extras["scale"][b - 1] / s - 1) < 0.1, (j, res.extras["scale"][b - 1], s)
    assert np.all(np.isfinite(res.positions_world))
    assert np.sqrt(np.mean(np.sum(res.position_errors(gt)[:, :2] ** 2, axis=1))) < 1.5


def test_paper_kf_vo_position_reanchors_causal_segments(scene):
    gt, fixes, T, seg = scene
    causal = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T, vo_segment=seg, gt=gt)
    case = paper_case("vo-position", gps_period_frames=5)
    res = run_case(case, causal)
    assert res.extras["vo_reanchored_segments"] == 2
    assert len(res.updates["vo_position"]) == 330 - 6 - 2  # no update at the two anchor frames
    assert np.all(np.isfinite(res.positions_world))
    # the batch KF re-anchors the same way (one batch run per re-anchored segment)
    for vo in ("vo-position", "vo-aligned"):
        a = run_case(paper_case(vo, gps_period_frames=5), causal)
        b = run_case(paper_case(vo, gps_period_frames=5, method="paper_kf_numpy"), causal)
        np.testing.assert_allclose(b.positions_world, a.positions_world, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.position_covariance, a.position_covariance, rtol=0, atol=1e-9)
        assert b.extras["vo_reanchored_segments"] == 2
        assert {k: len(u) for k, u in b.updates.items()} == {k: len(u) for k, u in a.updates.items()}


def test_batch_monte_carlo_reanchors_causal_segments_as_the_per_run_filter(scene):
    from bslam.fusion import nees
    from bslam.fusion.montecarlo import gnss_run_seeds, monte_carlo

    gt, fixes, T, seg = scene
    causal = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T, vo_segment=seg, gt=gt)
    cfg = GnssConfig(sigma_h_m=0.8, sigma_v_m=1.2, period_frames=5)
    case = paper_case("vo-position", gps_period_frames=5)
    mc = monte_carlo(causal, case, cfg, n_runs=4, seed=7)
    for r, g in enumerate(gnss_run_seeds(7, 4)):
        res = run_case(case, causal.replace(gnss=simulate_gnss(gt, cfg, rng=g)))
        e = res.position_errors(gt)
        np.testing.assert_allclose(mc.errors[r], e, rtol=0, atol=1e-9)
        np.testing.assert_allclose(mc.nees_position[r], nees(e, res.position_covariance), rtol=1e-9, atol=1e-9)
    assert np.all(np.isfinite(mc.errors))


def test_pose_graph_has_one_heading_and_scale_per_segment(scene):
    gt, fixes, T, seg = scene
    inp = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T, vo_segment=seg, gt=gt)  # causal placement
    assert math.isfinite(inp.n_vo_restarts) and inp.n_vo_restarts == 2
    pg = FusionCase("pg", method="posegraph", gps="xy", vo="velocity", gps_period_frames=10, params={"sigma_gps_m": 0.8})
    res = run_case(pg, inp)
    assert np.all(np.isfinite(res.positions_world))
    for a, b, s in SEGMENTS:  # each segment's own scale, recovered
        assert abs(np.median(res.extras["scale"][a:b]) / s - 1) < 0.15, (a, np.median(res.extras["scale"][a:b]), s)
    yaw = res.extras["yaw_deg"]  # one heading per segment: constant inside, free to differ across
    for a, b, _s in SEGMENTS:
        assert np.ptp(yaw[a:b]) < 1e-9
    rms = np.sqrt(np.mean(np.sum(res.position_errors(gt)[:, :2] ** 2, axis=1)))
    # ignoring the restarts (one VO frame and scale for all) is far worse
    one = run_case(pg, FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T, gt=gt))
    rms_one = np.sqrt(np.mean(np.sum(one.position_errors(gt)[:, :2] ** 2, axis=1)))
    print(f"pose graph rmse_xy {rms:.3f} m with segments, {rms_one:.3f} m without")
    assert rms < 0.8 and rms_one > 4 * rms  # (GNSS sigma 0.8 m every 10 frames)
    # the causal sliding window too (GNSS every 25 frames, to keep it quick)
    win = run_case(FusionCase("pgw", method="posegraph_window", gps="xy", vo="velocity", gps_period_frames=25,
                              params={"sigma_gps_m": 0.8, "window_s": 6.0}), inp)
    assert np.all(np.isfinite(win.positions_world))
    rms_w = np.sqrt(np.mean(np.sum(win.position_errors(gt)[:, :2] ** 2, axis=1)))
    print(f"sliding window rmse_xy {rms_w:.3f} m")
    assert rms_w < 2.0


def test_initial_orientation_from_vo_and_gnss_needs_no_ground_truth():
    from bslam.fusion import synthetic_vo
    from bslam.fusion.inputs import R_WORLD_CAM_LEVEL, initial_vo_orientation

    gt = loop([[0, 0], [40, 0], [40, 25], [0, 25]], speed_mps=5.0, corner_radius_m=5.0, laps=1.0)  # level camera
    T_vo, truth = synthetic_vo(gt, scale=0.5, yaw_deg=8.0, noise_pos_m=0.003, rng=np.random.default_rng(0))
    fixes = simulate_gnss(gt, GnssConfig(sigma_h_m=1.0, sigma_v_m=1.0, period_frames=2), rng=np.random.default_rng(1))
    blind = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T_vo)  # no ground truth, no T_world_cam0
    R0, info = initial_vo_orientation(blind)
    Rt = truth["T_world_vo"][:3, :3]
    heading = lambda R: math.degrees(math.atan2(R[1, 2], R[0, 2]))  # noqa: E731  (camera z axis)
    assert abs(heading(R0) - heading(Rt)) < 3.0  # ~50 fixes of sigma 1 m over 20 m: ~1.4 deg expected
    np.testing.assert_allclose(R0[:, 1], R_WORLD_CAM_LEVEL[:, 1], atol=1e-12)  # level: camera y is down
    case = FusionCase("aware", method="aware_ekf", gps="xy", vo="velocity", params={"orientation0": "gnss"})
    res = run_case(case, blind)
    err = res.positions_world[:, :2] - gt.positions[:, :2]
    assert np.sqrt(np.mean(np.sum(err**2, axis=1))) < 0.8
    assert res.meta["oracle"] == [] and res.meta["orientation0"]["heading_source"] == "vo+gnss"
    default = run_case(FusionCase("aware", method="aware_ekf", gps="xy", vo="velocity"), blind)  # the default
    np.testing.assert_allclose(default.positions_world, res.positions_world, atol=1e-12)
    with pytest.raises(FusionError, match="T_world_cam0"):
        run_case(FusionCase("aware", method="aware_ekf", gps="xy", vo="velocity",
                            params={"orientation0": "first_pose"}), blind)


def _short_segments_scene(segments):
    gt = loop([[0, 0], [15, 0], [15, 10], [0, 10]], speed_mps=4.0, corner_radius_m=3.0, n_frames=330, pitch_deg=-4.0)
    T = np.full((len(gt), 4, 4), np.nan)
    seg = np.full(len(gt), -1)
    for j, (a, b, s) in enumerate(segments):
        Tj = geo.invert(gt.T_world_cam[a]) @ gt.T_world_cam[a:b]
        Tj[:, :3, 3] *= s
        T[a:b], seg[a:b] = Tj, j
    fixes = simulate_gnss(gt, GnssConfig(sigma_h_m=0.8, sigma_v_m=1.2, period_frames=5), rng=np.random.default_rng(4))
    return gt, FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T, vo_segment=seg, gt=gt)


VO_FRAME_CASES = [c for c in CASES if c.method != "paper_kf"]
#: one of each VO-frame filter family (aware EKF velocity/position, nonlinear EKF, particle, pose graph), to keep
#: tests quick
QUICK_CASES = [c for c in VO_FRAME_CASES if c.name in ("aware", "aware-pos", "ca", "pf", "pg")]


def test_initial_orientation_defaults_to_no_ground_truth_and_first_pose_is_labelled_oracle(scene):
    gt, fixes, T, seg = scene
    inp = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T, vo_segment=seg, gt=gt)
    for case in QUICK_CASES:
        d = run_case(case, inp)
        o = run_case(case.replace(params={"orientation0": "first_pose"}), inp)
        assert d.meta["orientation0"]["orientation0"] == "gnss" and d.meta["oracle"] == [], case.name
        assert any("orientation0='first_pose'" in u for u in o.meta["oracle"]), case.name
        assert np.all(np.isfinite(d.positions_world)), case.name
        rms = np.sqrt(np.mean(np.sum(d.position_errors(gt)[:, :2] ** 2, axis=1)))
        assert rms < 1.5, (case.name, rms)


@pytest.mark.parametrize("segments", [
    [(0, 4, 0.5), (6, 200, 2.0), (200, 330, 1.3)],  # a first segment of 4 frames (0.5 m): no VO+GNSS fit
    [(0, 40, 0.5), (40, 200, 2.0), (200, 330, 1.3)],  # 40 frames (5.5 m, < 20 m): the short fit, wider prior
    [(0, 200, 0.5), (201, 206, 2.0), (206, 330, 1.3)],  # a restart segment of 5 frames in the middle
], ids=["first-4-frames", "first-5m", "middle-5-frames"])
def test_short_segments_break_no_vo_frame_filter(segments):
    gt, inp = _short_segments_scene(segments)
    for case in QUICK_CASES[:4] if segments[1][1] - segments[1][0] < 10 else QUICK_CASES:  # (pose graph: slow there)
        r = run_case(case, inp)
        assert np.all(np.isfinite(r.positions_world)), case.name
        assert r.meta["orientation0"]["orientation0"] == "gnss" and r.meta["oracle"] == [], case.name
        rms = np.sqrt(np.mean(np.sum(r.position_errors(gt)[:, :2] ** 2, axis=1)))
        print(case.name, r.meta["orientation0"].get("heading_source"), round(float(rms), 3))
        assert rms < 1.5, (case.name, rms)


def test_bslam_fuse_reads_the_vo_segments_from_files(scene, tmp_path, capsys):
    """``bslam fuse`` with a three-segment ``bslam vo`` result: the sidecar vo_frames.csv (read beside the TUM
    file, or given with --vo-frames) makes it place each segment, as FusionInputs with the segments does."""
    import json
    import shutil

    from bslam.cli import main
    from bslam.dso.io import save_vo_result
    from bslam.gnss import read_gnss_csv, write_gnss_csv
    from bslam.trajectory import write_tum

    gt, fixes, T, seg = scene
    write_tum(tmp_path / "gt.tum", gt)
    write_gnss_csv(tmp_path / "gnss.csv", fixes)
    status = np.where(seg >= 0, FrameStatus.TRACKED, FrameStatus.LOST).astype(np.int8)
    save_vo_result(VOResult(gt.t_s, T, status, np.zeros(len(gt), dtype=bool), segment=seg, backend="test"),
                   tmp_path / "vo.tum")
    (tmp_path / "bare").mkdir()
    shutil.copy(tmp_path / "vo.tum", tmp_path / "bare" / "vo.tum")  # the poses alone: no sidecars
    fx = read_gnss_csv(tmp_path / "gnss.csv")
    want = {}
    for pl in ("causal", "oracle"):
        inp = FusionInputs(t_s=gt.t_s, gnss=fx, T_vo_cam=T, vo_segment=seg, gt=gt, vo_placement=pl)
        want[pl] = run_case(paper_case("vo-velocity", gps_period_frames=5), inp).rmse(gt)
    base = ["fuse", "--gt", str(tmp_path / "gt.tum"), "--gnss", str(tmp_path / "gnss.csv"), "--case", "vo-velocity",
            "--gps-period-frames", "5"]
    runs = {"auto": ["--vo", str(tmp_path / "vo.tum")],
            "given": ["--vo", str(tmp_path / "bare" / "vo.tum"), "--vo-frames", str(tmp_path / "vo_frames.csv")],
            "oracle": ["--vo", str(tmp_path / "vo.tum"), "--vo-placement", "oracle"],
            "bare": ["--vo", str(tmp_path / "bare" / "vo.tum")]}
    m = {}
    for name, extra in runs.items():
        assert main(base + extra + ["--out", str(tmp_path / name)]) == 0, name
        m[name] = json.loads((tmp_path / name / "metrics.json").read_text())
    for name, pl in (("auto", "causal"), ("given", "causal"), ("oracle", "oracle")):
        got = [m[name]["rmse_m"][a] for a in "xyz"]
        np.testing.assert_allclose(got, want[pl], rtol=1e-6)  # the files keep 9 significant digits
        assert m[name]["vo_restarts"] == 2 and m[name]["inputs"]["vo_segments"] == 3
    assert m["oracle"]["oracle"] == ["VO segments after a restart placed at ground truth"] and m["auto"]["oracle"] == []
    # without the frames file the restarts are invisible: one frame for all segments, a much worse result
    one = run_case(paper_case("vo-velocity", gps_period_frames=5), FusionInputs(t_s=gt.t_s, gnss=fx, T_vo_cam=T, gt=gt))
    np.testing.assert_allclose([m["bare"]["rmse_m"][a] for a in "xyz"], one.rmse(gt), rtol=1e-6)
    assert m["bare"]["vo_restarts"] == 0
    assert m["bare"]["rmse_m"]["x"] + m["bare"]["rmse_m"]["y"] > 1.15 * (want["causal"][0] + want["causal"][1])
    assert main(base[:5] + ["--case", "gps", "--vo-frames", str(tmp_path / "vo_frames.csv"),
                            "--out", str(tmp_path / "x")]) == 2
    assert "needs its VO poses" in capsys.readouterr().err
