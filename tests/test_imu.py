"""IMU simulator: kinematics, dead reckoning, error model, CSV, Allan deviation, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.errors import ConfigError, FileFormatError, InputError
from bslam.imu import (
    ADIS16448,
    IDEAL_IMU,
    ImuConfig,
    allan_deviation,
    fit_noise_figures,
    integrate_imu,
    read_imu_csv,
    simulate_imu,
    trajectory_kinematics,
    write_imu_csv,
)
from bslam.imu.model import DEFAULT_T_CAM_IMU, apply_errors_arrays
from bslam.imu.motion import body_kinematics, spline_kinematics
from bslam.imu.simulate import imu_kinematics
from bslam.trajectory import Trajectory, loop, straight, write_tum
from bslam.trajectory.generators import camera_rotation, path_motion

LOOP_WP = [[0.0, 0.0], [20.0, 0.0], [20.0, 15.0], [0.0, 15.0]]


def wavy(duration_s=10.0, fps=25.0) -> Trajectory:
    """A C-infinity trajectory: curving, climbing, pitching and rolling (sampled, no analytic spec)."""
    t = np.arange(int(round(duration_s * fps)) + 1) / fps
    p = np.column_stack([8 * np.sin(0.3 * t), 5 * np.sin(0.45 * t) + 1.5 * t, 1.5 + 0.3 * np.sin(0.9 * t)])
    psi = 0.8 * np.sin(0.25 * t) + 0.3 * t
    R = camera_rotation(psi, 0.1 * np.sin(0.7 * t)) @ geo.rotation_about_axis([0, 0, 1], 0.05 * np.sin(1.1 * t))
    return Trajectory(t, geo.make_pose(R, p), name="wavy")


def _dead_reckon(traj, imu, cfg=IDEAL_IMU):
    """Strapdown from the IMU body's state at the first sample (in the margin before the first frame) through
    all samples; errors against the IMU body's own poses ``T_world_cam @ T_cam_imu`` at the frames."""
    k0 = imu_kinematics(traj, imu.t_s[:1], cfg)
    out = integrate_imu(imu, k0.R_world_body[0], k0.p_world[0], k0.v_world[0])
    t_imu = traj.t_s + cfg.time_offset_s  # the frame's instant on the IMU's clock
    idx = np.searchsorted(imu.t_s, t_imu - 1e-9)
    assert np.allclose(imu.t_s[idx], t_imu, atol=1e-9, rtol=0)  # every frame time is a sample time
    T_wi = traj.T_world_cam @ cfg.T_cam_imu_matrix
    dp = np.linalg.norm(out["p_world"][idx] - T_wi[:, :3, 3], axis=1)
    dr = geo.rotation_angle_deg(np.swapaxes(out["R_world_body"][idx], 1, 2) @ T_wi[:, :3, :3])
    return dp, dr


def test_noise_free_imu_integrates_back_to_the_trajectory():
    traj = wavy(10.0)
    imu = simulate_imu(traj, IDEAL_IMU, rng=np.random.default_rng(0))
    # 1 s of margin on both sides of the 10 s of frames
    assert imu.meta["kinematics"] == "spline" and len(imu) == 2401 and imu.rate_hz == pytest.approx(200.0)
    assert imu.t_s[0] == pytest.approx(-1.0) and imu.t_s[-1] == pytest.approx(11.0)
    dp, dr = _dead_reckon(traj, imu)
    assert traj.path_length_m() > 15.0
    assert dp.max() < 1e-3  # < 1 mm over 12 s at 200 Hz (the lever arm's terms included)
    assert dr.max() < 1e-3  # degrees
    # a time offset: the sample stamped s measured the motion at s - offset
    cfg = IDEAL_IMU.replace(time_offset_s=0.015)
    shifted = simulate_imu(traj, cfg, rng=np.random.default_rng(0))
    np.testing.assert_allclose(shifted.t_s, imu.t_s)  # same stamps on the IMU's clock
    i = np.searchsorted(imu.t_s, 5.0 - 1e-9)
    np.testing.assert_allclose(shifted.gyro_radps[i + 3], imu.gyro_radps[i], atol=1e-12)  # 3 samples = 15 ms later
    dp, dr = _dead_reckon(traj, shifted, cfg)
    assert dp.max() < 1e-3 and dr.max() < 1e-3
    # the lever arm matters: the same samples against the camera's own poses are centimetres off
    at_cam = IDEAL_IMU.replace(T_cam_imu=tuple(np.eye(4).ravel()))
    with pytest.raises(AssertionError):
        dp, _ = _dead_reckon(traj, imu, at_cam)
        assert dp.max() < 1e-3


def test_dead_reckoning_detects_a_wrong_imu():
    traj = wavy(10.0)
    imu = simulate_imu(traj, IDEAL_IMU.replace(gravity_mps2=9.7), rng=np.random.default_rng(0))
    dp, _ = _dead_reckon(traj, imu.__class__(imu.t_s, imu.gyro_radps, imu.accel_mps2,
                                             meta={"gravity_mps2": 9.80665}))  # (12 s with the margins)
    assert dp.max() > 1.0  # 0.1 m/s^2 over 10 s: ~5 m


def test_analytic_generator_motion_matches_finite_differences():
    traj = loop(LOOP_WP, corner_radius_m=4.0, n_frames=251)
    spec = traj.meta["motion"]
    t = np.linspace(0.3, 9.7, 40)
    h = 1e-4
    m0, mp, mm = path_motion(spec, t), path_motion(spec, t + h), path_motion(spec, t - h)
    # away from the curvature jumps, central differences of the analytic position / velocity / rotation agree
    smooth = np.abs(np.linalg.norm(mp["a_world"], axis=1) - np.linalg.norm(mm["a_world"], axis=1)) < 1e-9
    assert smooth.sum() > 30 and (np.linalg.norm(m0["a_world"][smooth], axis=1) > 0.5).sum() > 5
    v_fd = (mp["p_world"] - mm["p_world"]) / (2 * h)
    a_fd = (mp["v_world"] - mm["v_world"]) / (2 * h)
    np.testing.assert_allclose(m0["v_world"][smooth], v_fd[smooth], atol=1e-6)
    np.testing.assert_allclose(m0["a_world"][smooth], a_fd[smooth], atol=1e-5)
    w_fd = geo.rotvec_from_rotation(mp["R_world_cam"] @ np.swapaxes(mm["R_world_cam"], 1, 2)) / (2 * h)
    np.testing.assert_allclose(m0["omega_world"][smooth], w_fd[smooth], atol=1e-6)
    assert np.abs(m0["a_world"]).max() > 0.5  # centripetal acceleration on the arcs (v^2 / r = 0.69)
    # the analytic path is what the poses are
    np.testing.assert_allclose(path_motion(spec, traj.t_s)["p_world"], traj.positions, atol=1e-9)


def test_generated_trajectories_use_analytic_kinematics_and_edited_ones_the_spline():
    traj = loop(LOOP_WP, corner_radius_m=4.0, n_frames=100)
    assert trajectory_kinematics(traj, traj.t_s).method == "analytic"
    moved = traj.transformed(geo.make_pose(np.eye(3), [1.0, 0.0, 0.0]))  # keeps meta, poses differ
    assert trajectory_kinematics(moved, moved.t_s).method == "spline"
    with pytest.raises(InputError, match="does not reproduce"):
        trajectory_kinematics(moved, moved.t_s, method="analytic")
    with pytest.raises(InputError, match="outside"):
        trajectory_kinematics(traj, [traj.t_s[-1] + 1.0])
    # the analytic IMU at the camera dead-reckons a constant-speed rounded loop too; its curvature jumps cost mm
    lp = loop(LOOP_WP, corner_radius_m=4.0, n_frames=251)
    at_cam = IDEAL_IMU.replace(T_cam_imu=tuple(np.eye(4).ravel()))
    imu = simulate_imu(lp, at_cam, rng=np.random.default_rng(0))
    assert imu.meta["kinematics"] == "analytic"
    dp, _ = _dead_reckon(lp, imu, at_cam)
    assert dp.max() < 0.01
    # with a lever arm the turn-rate steps would make the IMU's velocity jump (here 25 cm of drift over 12 s):
    # auto takes the spline through the poses, analytic refuses
    imu = simulate_imu(lp, IDEAL_IMU, rng=np.random.default_rng(0))
    assert imu.meta["kinematics"] == "spline"
    dp, _ = _dead_reckon(lp, imu)
    assert dp.max() < 0.01
    with pytest.raises(InputError, match="lever arm"):
        simulate_imu(lp, IDEAL_IMU, rng=np.random.default_rng(0), method="analytic")


def test_ideal_imu_values_at_rest_and_on_a_straight_line():
    tr = straight(n_frames=50, speed_mps=2.0, heading_deg=30.0, pitch_deg=0.0)
    at_cam = IDEAL_IMU.replace(T_cam_imu=tuple(np.eye(4).ravel()))
    imu = simulate_imu(tr, at_cam, rng=np.random.default_rng(0))
    # an IMU at the level camera (y down): specific force is +g along -y (up), no rotation, constant speed
    np.testing.assert_allclose(imu.accel_mps2, np.tile([0.0, -9.80665, 0.0], (len(imu), 1)), atol=1e-9)
    np.testing.assert_allclose(imu.gyro_radps, 0.0, atol=1e-12)
    # the default mounting: IMU axes forward-left-up, a degree off: +g on (nearly) its z axis
    R_ci = np.array(DEFAULT_T_CAM_IMU).reshape(4, 4)[:3, :3]
    mounted = simulate_imu(tr, IDEAL_IMU, rng=np.random.default_rng(0))
    np.testing.assert_allclose(mounted.accel_mps2, np.tile(R_ci.T @ [0.0, -9.80665, 0.0], (len(imu), 1)), atol=1e-9)
    assert 9.79 < mounted.accel_mps2[0, 2] < 9.80665 and 0.02 < np.abs(mounted.accel_mps2[0, :2]).max() < 0.3
    # a circle's analytic turn rate: v / r about world up = camera -y
    traj = loop([[0, 0], [10, 0], [10, 10], [0, 10]], corner_radius_m=3.0, n_frames=200, speed_mps=1.5)
    kin = trajectory_kinematics(traj, traj.t_s)
    w_up = -kin.omega_body[:, 1]
    assert set(np.round(w_up, 9)) <= {0.0, 0.5}


def test_error_model_is_seeded_and_applies_bias_scale_misalignment():
    traj = wavy(4.0)
    cfg = ADIS16448.replace(gyro_bias_sigma=0.01, accel_bias_sigma=0.05, gyro_scale_sigma=0.01,
                            accel_scale_sigma=0.01, gyro_misalignment_sigma_rad=1e-3,
                            accel_misalignment_sigma_rad=1e-3)
    a = simulate_imu(traj, cfg, rng=np.random.default_rng(5))
    b = simulate_imu(traj, cfg, rng=np.random.default_rng(5))
    c = simulate_imu(traj, cfg, rng=np.random.default_rng(6))
    np.testing.assert_array_equal(a.gyro_radps, b.gyro_radps)
    assert not np.allclose(a.gyro_radps, c.gyro_radps)
    ideal = simulate_imu(traj, IDEAL_IMU, rng=np.random.default_rng(5))
    # without white noise and random walk the samples are exactly M w + b0
    det = cfg.replace(gyro_noise_density=0.0, gyro_random_walk=0.0, accel_noise_density=0.0, accel_random_walk=0.0)
    d = simulate_imu(traj, det, rng=np.random.default_rng(5))
    Mg, Ma = np.array(d.meta["gyro_matrix"]), np.array(d.meta["accel_matrix"])
    assert np.abs(Mg - np.eye(3)).max() > 1e-4 and not np.allclose(Mg, Mg.T)
    np.testing.assert_allclose(d.gyro_radps, ideal.gyro_radps @ Mg.T + d.gyro_bias_radps[0], atol=1e-12)
    np.testing.assert_allclose(d.accel_mps2, ideal.accel_mps2 @ Ma.T + d.accel_bias_mps2[0], atol=1e-12)
    np.testing.assert_array_equal(d.gyro_bias_radps, np.broadcast_to(d.gyro_bias_radps[0], (len(d), 3)))  # constant without a walk
    with pytest.raises(ConfigError, match="gyro_noise_density"):
        ImuConfig(gyro_noise_density=-1.0)
    with pytest.raises(ConfigError, match="unknown"):
        ImuConfig.from_dict({"gyro_nosie_density": 1.0})


def test_imu_csv_round_trip_and_errors(tmp_path):
    imu = simulate_imu(wavy(2.0), ADIS16448, rng=np.random.default_rng(1))
    p = write_imu_csv(tmp_path / "imu.csv", imu)
    back = read_imu_csv(p)
    np.testing.assert_allclose(back.t_s, imu.t_s, atol=1e-9)
    np.testing.assert_allclose(back.gyro_radps, imu.gyro_radps, rtol=1e-11, atol=1e-15)
    np.testing.assert_allclose(back.accel_mps2, imu.accel_mps2, rtol=1e-11)
    np.testing.assert_allclose(back.accel_bias_mps2, imu.accel_bias_mps2, rtol=1e-11)
    assert back.rate_hz == pytest.approx(200.0) and back.gravity_mps2 == pytest.approx(9.80665)
    # the configured rate, not the float noise of the stamps' intervals (Kalibr's update_rate read 99.99999999999991)
    assert imu.rate_hz == 200.0 and back.rate_hz == 200.0
    assert 1.0 / np.median(np.diff(imu.t_s)) != 200.0
    lines = p.read_text().splitlines()
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines[:5] + [lines[5].replace(",", ",x", 1)] + lines[6:]) + "\n")
    with pytest.raises(FileFormatError, match=r"bad\.csv:6: not a number"):
        read_imu_csv(bad)


def _error_figures(x, rate_hz):
    tau, ad = allan_deviation(x, rate_hz)
    return fit_noise_figures(tau, ad, len(x) / rate_hz)


def test_allan_deviation_recovers_noise_figures_static_and_moving():
    # Static: ADIS16448 figures, 8 h at 5 Hz. The gyro random walk crosses the white noise at
    # tau = sqrt(3) N / K = 15 s; 8 h holds 1900 such spans. Over 40 seeds the fitted K had a relative
    # std of 3 % (gyro) / 0.8 % (accel), worst of 120 gyro draws 8.5 %; N within 1.3 %.
    rate, dur = 5.0, 8 * 3600.0
    m = int(rate * dur)
    cfg = ADIS16448.replace(rate_hz=rate)
    e = apply_errors_arrays(np.zeros((m, 3)), np.tile([0.0, -9.80665, 0.0], (m, 1)), cfg, np.random.default_rng(11))
    nw, k = _error_figures(np.hstack([e["gyro"], e["accel"]]), rate)
    truth_n = np.r_[cfg.gyro_noise_density, cfg.accel_noise_density]
    truth_k = np.r_[cfg.gyro_random_walk, cfg.accel_random_walk]
    np.testing.assert_allclose(nw, truth_n, rtol=0.10)
    np.testing.assert_allclose(k, truth_k, rtol=0.10)
    # Moving: 50 Hz along a loop for 40 min with a noisier unit (crossover 0.5-0.6 s, 4000 spans; over 40
    # seeds K's std was 1.6-2.7 %, worst of 240 draws 9.4 %); the analysis takes the samples minus the
    # noise-free IMU of the same motion
    unit = ImuConfig(rate_hz=50.0, gyro_noise_density=1e-3, gyro_random_walk=3.5e-3, accel_noise_density=1e-2,
                     accel_random_walk=3e-2, T_cam_imu=tuple(np.eye(4).ravel()))  # at the camera: analytic
    traj = loop(LOOP_WP, corner_radius_m=4.0, fps=10.0, laps=64.0)
    assert traj.duration_s > 2400
    meas = simulate_imu(traj, unit, rng=np.random.default_rng(12))
    ideal = simulate_imu(traj, unit.ideal(), rng=np.random.default_rng(12))
    assert np.abs(ideal.gyro_radps).max() > 0.3 and meas.meta["kinematics"] == "analytic"
    x = np.hstack([meas.gyro_radps - ideal.gyro_radps, meas.accel_mps2 - ideal.accel_mps2])
    nw, k = _error_figures(x, 50.0)
    np.testing.assert_allclose(nw, np.r_[unit.gyro_noise_density, unit.accel_noise_density], rtol=0.10)
    np.testing.assert_allclose(k, np.r_[unit.gyro_random_walk, unit.accel_random_walk], rtol=0.10)


def test_allan_deviation_of_white_noise_has_the_textbook_slope():
    x = np.random.default_rng(3).standard_normal(200_000) * 0.1 * np.sqrt(100.0)  # density 0.1 at 100 Hz
    tau, ad = allan_deviation(x, 100.0, taus_s=[0.01, 0.1, 1.0])
    np.testing.assert_allclose(ad, 0.1 / np.sqrt(tau), rtol=0.05)
    with pytest.raises(InputError):
        allan_deviation(x[:2], 100.0)


def test_cli_imu(tmp_path, capsys):
    from bslam.cli import main

    gt = write_tum(tmp_path / "gt.tum", wavy(2.0))
    assert main(["imu", str(gt), "--out", str(tmp_path / "imu.csv"), "--seed", "3", "--rate", "100"]) == 0
    assert "401 samples at 100 Hz" in capsys.readouterr().out  # 2 s of frames and 1 s of margin on each side
    imu = read_imu_csv(tmp_path / "imu.csv")
    from bslam.seeding import stream_rng

    ref = simulate_imu(wavy(2.0), ImuConfig(rate_hz=100.0), rng=stream_rng(3, "imu0"))
    np.testing.assert_allclose(imu.gyro_radps, ref.gyro_radps, atol=1e-6)  # TUM keeps 9 digits
    # the IMU's noise is its own stream: not the draws of default_rng(seed) that `bslam gnss --seed 3` takes
    plain = simulate_imu(wavy(2.0), ImuConfig(rate_hz=100.0), rng=np.random.default_rng(3))
    ideal = simulate_imu(wavy(2.0), IDEAL_IMU.replace(rate_hz=100.0), rng=np.random.default_rng(0))
    n1, n2 = (imu.accel_mps2 - ideal.accel_mps2).ravel(), (plain.accel_mps2 - ideal.accel_mps2).ravel()
    assert abs(np.corrcoef(n1 - n1.mean(), n2 - n2.mean())[0, 1]) < 0.2
    assert main(["imu", str(tmp_path / "missing.tum"), "--out", str(tmp_path / "x.csv")]) == 2


def test_imu_in_the_rerun_recording(tmp_path):
    rr = pytest.importorskip("rerun")
    from bslam.viz import recording_contents, write_recording

    gt = loop(LOOP_WP, corner_radius_m=4.0, n_frames=20)
    imu = simulate_imu(gt, ImuConfig(rate_hz=100.0), rng=np.random.default_rng(0))
    rr.set_strict_mode(True)
    try:
        p = write_recording(tmp_path / "run.rrd", ground_truth=gt, imu=imu)
    finally:
        rr.set_strict_mode(False)
    c = recording_contents(p)
    for e in ("imu/gyro/x", "imu/gyro/z", "imu/accel/y"):
        assert c["entities"][e] == ["frame", "time"], e
        assert c["rows"][e] == len(imu) + 1  # series style (static) + one row per sample
    origins = sorted(v["origin"] for v in c["views"] if v["kind"] == "TimeSeries")
    assert "imu/accel" in origins and "imu/gyro" in origins


def test_experiment_imu_stage(tmp_path):
    from bslam.experiment import run

    exp = {"name": "imu", "output": str(tmp_path / "run"), "seed": 4,
           "trajectory": {"source": "loop", "frames": 60, "params": {"waypoints_xy": LOOP_WP, "corner_radius_m": 4.0}},
           "vo": {"backend": "synthetic"}, "fusion": {"cases": ["gps"], "sweep_periods": [], "monte_carlo_runs": 0},
           "imu": {"enabled": True, "rate_hz": 100.0, "accel_bias_sigma": 0.1},
           "logging": {"rerun": False, "plots": False}}
    r = run(exp, verbose=False, progress=False)
    assert r.stages["imu"] == "ran"
    imu = read_imu_csv(tmp_path / "run" / "imu" / "imu.csv")
    gt = loop(LOOP_WP, corner_radius_m=4.0, n_frames=60)
    # 1 s of margin on each side of the 2.36 s of frames
    assert len(imu) == 437 and imu.t_s[0] == gt.t_s[0] - 1.0 and imu.t_s[-1] == pytest.approx(gt.t_s[-1] + 1.0)
    man = json.loads((tmp_path / "run" / "stages" / "imu.json").read_text())
    assert man["kinematics"] == "spline" and man["n_samples"] == 437  # a rounded loop + a lever arm: the spline
    np.testing.assert_allclose(imu.T_cam_imu.ravel(), DEFAULT_T_CAM_IMU)  # the sidecar says where the IMU is
    # the run's samples are the simulator's with the stage's seed: noise-free they are the ideal IMU,
    # with noise close to it (biased by the 0.1 m/s^2 turn-on accelerometer bias)
    ideal = simulate_imu(gt, IDEAL_IMU.replace(rate_hz=100.0), rng=np.random.default_rng(0))
    d = imu.accel_mps2 - ideal.accel_mps2
    assert 0.01 < np.abs(d.mean(axis=0)).max() < 0.5 and np.abs(imu.gyro_radps - ideal.gyro_radps).max() < 0.05
    r2 = run(exp, verbose=False, progress=False)
    assert r2.stages["imu"] == "reused"


def test_imu_body_kinematics_match_finite_differences_of_its_own_pose():
    """The IMU's velocity, acceleration, rate and angular acceleration (lever arm included) against central
    differences of its own pose ``T_world_cam(t) @ T_cam_imu`` (the camera's spline poses, no lever-arm formula)."""
    traj = wavy(6.0)
    T_ci = np.array(DEFAULT_T_CAM_IMU).reshape(4, 4)
    t = np.linspace(0.5, 5.5, 25)
    h = 1e-3

    def pose(tt):
        k = spline_kinematics(traj, tt)
        return geo.make_pose(k.R_world_body, k.p_world) @ T_ci

    P0, Pp, Pm = pose(t), pose(t + h), pose(t - h)
    kin = imu_kinematics(traj, t, IDEAL_IMU, method="spline")
    np.testing.assert_allclose(kin.p_world, P0[:, :3, 3], atol=1e-12)
    np.testing.assert_allclose(kin.R_world_body, P0[:, :3, :3], atol=1e-12)
    v_fd = (Pp[:, :3, 3] - Pm[:, :3, 3]) / (2 * h)
    a_fd = (Pp[:, :3, 3] - 2 * P0[:, :3, 3] + Pm[:, :3, 3]) / h**2
    w_fd = geo.rotvec_from_rotation(np.swapaxes(Pm[:, :3, :3], 1, 2) @ Pp[:, :3, :3]) / (2 * h)  # body frame
    np.testing.assert_allclose(kin.v_world, v_fd, atol=1e-6)
    np.testing.assert_allclose(kin.a_world, a_fd, atol=2e-5)
    np.testing.assert_allclose(kin.omega_body, w_fd, atol=1e-6)
    k_p = imu_kinematics(traj, t + h, IDEAL_IMU, method="spline")
    k_m = imu_kinematics(traj, t - h, IDEAL_IMU, method="spline")
    np.testing.assert_allclose(kin.alpha_body, (k_p.omega_body - k_m.omega_body) / (2 * h), atol=1e-5)
    # the lever arm's terms are large enough to matter: the camera's acceleration is not the IMU's
    cam = spline_kinematics(traj, t)
    lever = np.linalg.norm(kin.a_world - cam.a_world, axis=1)
    assert lever.max() > 0.02 and np.abs(a_fd - cam.a_world).max() > 0.02
    # an analytic path (at the camera no lever arm; here a locked heading, so no turn-rate steps either)
    lp = loop(LOOP_WP, corner_radius_m=4.0, n_frames=251, orientation="locked")
    ka = imu_kinematics(lp, t, IDEAL_IMU)
    assert ka.method == "analytic"
    body = body_kinematics(trajectory_kinematics(lp, t), T_ci)
    np.testing.assert_allclose(ka.a_world, body.a_world, atol=1e-12)


def test_imu_margin_extrapolates_the_end_motion_smoothly():
    traj = wavy(3.0)
    imu = simulate_imu(traj, IDEAL_IMU.replace(margin_s=0.5), rng=np.random.default_rng(0))
    assert imu.t_s[0] == pytest.approx(-0.5) and imu.t_s[-1] == pytest.approx(3.5) and len(imu) == 801
    # no step in rate or specific force where the extrapolation takes over (first/last frame)
    for t_edge in (0.0, 3.0):
        i = int(np.argmin(np.abs(imu.t_s - t_edge)))
        dw = np.abs(np.diff(imu.gyro_radps[i - 2:i + 3], axis=0)).max()
        df = np.abs(np.diff(imu.accel_mps2[i - 2:i + 3], axis=0)).max()
        assert dw < 2e-3 and df < 2e-2
    with pytest.raises(ConfigError, match="margin_s"):
        ImuConfig(margin_s=-1.0)
    with pytest.raises(ConfigError, match="rigid"):
        ImuConfig(T_cam_imu=tuple((2 * np.eye(4)).ravel()))


def test_imu_csv_has_one_header_line_and_a_sidecar(tmp_path):
    imu = simulate_imu(wavy(1.0), ADIS16448.replace(time_offset_s=0.004), rng=np.random.default_rng(1))
    p = write_imu_csv(tmp_path / "imu.csv", imu)
    # an independent reader: numpy's genfromtxt takes the one header line as the column names
    a = np.genfromtxt(p, delimiter=",", names=True)
    assert a.dtype.names[:7] == ("t_s", "gyro_x_radps", "gyro_y_radps", "gyro_z_radps", "accel_x_mps2",
                                 "accel_y_mps2", "accel_z_mps2")
    assert len(a) == len(imu) and not np.isnan(a["t_s"]).any()
    np.testing.assert_allclose(a["accel_z_mps2"], imu.accel_mps2[:, 2], rtol=1e-11)
    side = json.loads((tmp_path / "imu.json").read_text())
    assert side["time_offset_s"] == 0.004 and side["gyro_noise_density"] == [1.6968e-4] * 3
    back = read_imu_csv(p)
    np.testing.assert_allclose(back.T_cam_imu.ravel(), DEFAULT_T_CAM_IMU)
    assert back.time_offset_s == 0.004 and back.meta["config"]["accel_random_walk"] == [3.0e-3] * 3
    # a sidecar of another CSV is refused; without a sidecar the CSV reads but places the IMU nowhere
    other = tmp_path / "other.csv"
    other.write_text("\n".join(p.read_text().splitlines()[:-5]) + "\n")
    (tmp_path / "other.json").write_text((tmp_path / "imu.json").read_text())
    with pytest.raises(FileFormatError, match="another CSV"):
        read_imu_csv(other)
    (tmp_path / "other.json").unlink()
    assert read_imu_csv(other).T_cam_imu is None
    # bslam's first format (# lines before the header; the IMU was the camera) still reads
    old = tmp_path / "old.csv"
    old.write_text("# bslam imu csv v1: body = camera frame\n# rate_hz=200 gravity_mps2=9.80665\n"
                   + p.read_text())
    np.testing.assert_array_equal(read_imu_csv(old).T_cam_imu, np.eye(4))


EXCITED = dict(speed_variation=0.5, speed_period_s=7.0, pitch_amplitude_deg=2.0, pitch_period_s=3.1,
               roll_amplitude_deg=2.5, roll_period_s=4.3, heave_amplitude_m=0.05, heave_period_s=2.3,
               vibration_mps2=0.6, vibration_hz=9.0)


def test_excited_path_motion_matches_finite_differences():
    """Speed changes, pitch, roll and heave: the analytic velocity, acceleration, rate and angular acceleration
    against central differences of the analytic pose (away from the rounded corners' curvature jumps)."""
    traj = loop(LOOP_WP, corner_radius_m=4.0, n_frames=251, speed_mps=3.0, **EXCITED)
    spec = traj.meta["motion"]
    t = np.linspace(0.3, 9.7, 60)
    h = 1e-4
    m0, mp, mm = path_motion(spec, t), path_motion(spec, t + h), path_motion(spec, t - h)
    kp = np.abs(np.linalg.norm(mp["a_world"][:, :2] - mm["a_world"][:, :2], axis=1))
    smooth = kp < 1e-2  # no line/arc joint within +-h
    assert smooth.sum() > 50
    np.testing.assert_allclose(m0["v_world"][smooth], ((mp["p_world"] - mm["p_world"]) / (2 * h))[smooth], atol=1e-6)
    np.testing.assert_allclose(m0["a_world"][smooth], ((mp["v_world"] - mm["v_world"]) / (2 * h))[smooth], atol=1e-5)
    w_fd = geo.rotvec_from_rotation(mp["R_world_cam"] @ np.swapaxes(mm["R_world_cam"], 1, 2)) / (2 * h)
    np.testing.assert_allclose(m0["omega_world"][smooth], w_fd[smooth], atol=1e-6)
    al_fd = (mp["omega_world"] - mm["omega_world"]) / (2 * h)
    np.testing.assert_allclose(m0["alpha_world"][smooth], al_fd[smooth], atol=1e-5)
    # really excited: speed 1.5-4.5 m/s, tangential acceleration, pitch and roll rates about the camera's x and z
    speed = np.linalg.norm(m0["v_world"][:, :2], axis=1)
    assert speed.min() < 2.0 and speed.max() > 4.0
    wb = np.einsum("nji,nj->ni", m0["R_world_cam"], m0["omega_world"])
    assert np.abs(wb[:, 0]).max() > 0.05 and np.abs(wb[:, 2]).max() > 0.05
    np.testing.assert_allclose(path_motion(spec, traj.t_s)["p_world"], traj.positions, atol=1e-9)
    # on a path without corners (no curvature jumps, which the sampled IMU cannot hold exactly) the IMU dead-reckons
    # the excited motion: at the camera (analytic kinematics) and with the default lever arm
    from bslam.trajectory.generators import path

    line = path([[0.0, 0.0], [80.0, 30.0]], speed_mps=3.0, n_frames=251, **EXCITED)
    for cfg in (IDEAL_IMU.replace(T_cam_imu=tuple(np.eye(4).ravel())), IDEAL_IMU):
        imu = simulate_imu(line, cfg, rng=np.random.default_rng(0))
        assert imu.meta["kinematics"] == "analytic"
        dp, dr = _dead_reckon(line, imu, cfg)
        assert dp.max() < 1e-3 and dr.max() < 1e-3
    with pytest.raises(InputError, match="n_frames"):
        loop(LOOP_WP, speed_variation=0.3)
    with pytest.raises(InputError, match="speed_variation"):
        loop(LOOP_WP, n_frames=10, speed_variation=1.0)


def test_shipped_dataset_experiment_excites_the_imu(capsys):
    """experiments/stereo_imu_dataset.toml: >= 15 s, two corners, speed changes, pitch and roll; the numbers the
    README quotes (noise-free IMU at the default mounting, over the frames)."""
    import tomllib
    from pathlib import Path

    from bslam.experiment.config import load_experiment

    exp = Path(__file__).resolve().parents[1] / "experiments" / "stereo_imu_dataset.toml"
    cfg = load_experiment(exp)
    d = tomllib.loads(exp.read_text())
    tc = cfg.trajectory
    assert tc.source == "loop"
    traj = loop(fps=tc.fps, **tc.params)[: tc.frames]
    assert traj.duration_s >= 15.0
    unit = ImuConfig.from_dict(dict(cfg.imu.model)).ideal()
    assert np.linalg.norm(unit.T_cam_imu_matrix[:3, 3]) > 0.1 and d["imu"]["enabled"]
    imu = simulate_imu(loop(fps=tc.fps, **tc.params), unit, rng=np.random.default_rng(0))
    m = (imu.t_s >= traj.t_s[0]) & (imu.t_s <= traj.t_s[-1])
    kin = imu_kinematics(loop(fps=tc.fps, **tc.params), imu.t_s[m], unit)
    speed = np.linalg.norm(kin.v_world, axis=1)
    a_h = kin.a_world[:, :2]
    w = imu.gyro_radps[m]  # IMU axes: x forward (roll), y left (pitch), z up (yaw)
    heading = np.unwrap(np.arctan2(traj.rotations[:, 1, 2], traj.rotations[:, 0, 2]))
    turned = np.degrees(heading[-1] - heading[0])
    rms = np.sqrt(np.mean(w * w, axis=0))
    with capsys.disabled():
        print(f"\nstereo_imu_dataset: {traj.duration_s:.2f} s, {traj.path_length_m():.1f} m, turns {turned:.0f} deg, "
              f"speed {speed.min():.2f}-{speed.max():.2f} m/s, horizontal accel std {a_h.std(axis=0).round(2)} m/s^2, "
              f"vertical {kin.a_world[:, 2].std():.2f}, gyro rms (x, y, z) {rms.round(3)} rad/s")
    assert turned > 170.0
    assert speed.max() / speed.min() > 2.5
    assert a_h.std(axis=0).min() > 0.5 and kin.a_world[:, 2].std() > 0.1  # accelerations in every direction
    assert rms[0] > 0.02 and rms[1] > 0.02 and rms[2] > 0.1  # roll, pitch and yaw rates


def test_vibration_survives_the_spline_a_lever_arm_on_a_rounded_path_takes():
    """A road's 9 Hz vibration is too fast for a spline through 25 fps poses: with a lever arm on a rounded loop
    (the spline case) it is taken out of the poses and added back analytically, and the IMU still dead-reckons."""
    lp = loop(LOOP_WP, corner_radius_m=4.0, n_frames=251, speed_mps=2.0, vibration_mps2=0.6, vibration_hz=9.0)
    calm = loop(LOOP_WP, corner_radius_m=4.0, n_frames=251, speed_mps=2.0)
    assert np.abs(lp.positions[:, 2] - calm.positions[:, 2]).max() == pytest.approx(0.6 / (2 * np.pi * 9) ** 2, rel=0.01)
    a = simulate_imu(lp, IDEAL_IMU, rng=np.random.default_rng(0))
    b = simulate_imu(calm, IDEAL_IMU, rng=np.random.default_rng(0))
    assert a.meta["kinematics"] == "spline"
    R_ci = IDEAL_IMU.T_cam_imu_matrix[:3, :3]
    up_imu = np.einsum("ij,nj->ni", R_ci.T, np.einsum("nji,j->ni", lp.rotations[:1].repeat(len(a), 0), [0, 0, 1.0]))
    d = np.sum((a.accel_mps2 - b.accel_mps2) * up_imu, axis=1)  # along (about) the IMU's up axis
    tau = a.t_s - lp.t_s[0]
    fit = np.linalg.lstsq(np.column_stack([np.sin(2 * np.pi * 9 * tau), np.cos(2 * np.pi * 9 * tau)]), d, rcond=None)[0]
    assert fit[0] == pytest.approx(0.6, rel=0.02) and abs(fit[1]) < 0.02
    dp, dr = _dead_reckon(lp, a)
    assert dp.max() < 0.002 and dr.max() < 0.01
