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
from bslam.imu.model import apply_errors_arrays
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


def _dead_reckon(traj, imu):
    v0 = trajectory_kinematics(traj, traj.t_s[:1]).v_world[0]
    out = integrate_imu(imu, traj.rotations[0], traj.positions[0], v0)
    idx = np.searchsorted(imu.t_s, traj.t_s - 1e-9)
    assert np.allclose(imu.t_s[idx], traj.t_s, atol=1e-12, rtol=0)  # every frame time is a sample time
    dp = np.linalg.norm(out["p_world"][idx] - traj.positions, axis=1)
    dr = geo.rotation_angle_deg(np.swapaxes(out["R_world_body"][idx], 1, 2) @ traj.rotations)
    return dp, dr


def test_noise_free_imu_integrates_back_to_the_trajectory():
    traj = wavy(10.0)
    imu = simulate_imu(traj, IDEAL_IMU, rng=np.random.default_rng(0))
    assert imu.meta["kinematics"] == "spline" and len(imu) == 2001 and imu.rate_hz == pytest.approx(200.0)
    dp, dr = _dead_reckon(traj, imu)
    assert traj.path_length_m() > 15.0
    assert dp.max() < 1e-3  # < 1 mm over 10 s at 200 Hz
    assert dr.max() < 1e-3  # degrees


def test_dead_reckoning_detects_a_wrong_imu():
    traj = wavy(10.0)
    imu = simulate_imu(traj, IDEAL_IMU.replace(gravity_mps2=9.7), rng=np.random.default_rng(0))
    dp, _ = _dead_reckon(traj, imu.__class__(imu.t_s, imu.gyro_radps, imu.accel_mps2,
                                             meta={"gravity_mps2": 9.80665}))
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
    # the analytic IMU dead-reckons a constant-speed rounded loop too; its curvature jumps (C1 path) cost mm
    imu = simulate_imu(loop(LOOP_WP, corner_radius_m=4.0, n_frames=251), IDEAL_IMU, rng=np.random.default_rng(0))
    dp, _ = _dead_reckon(loop(LOOP_WP, corner_radius_m=4.0, n_frames=251), imu)
    assert dp.max() < 0.01


def test_ideal_imu_values_at_rest_and_on_a_straight_line():
    tr = straight(n_frames=50, speed_mps=2.0, heading_deg=30.0, pitch_deg=0.0)
    imu = simulate_imu(tr, IDEAL_IMU, rng=np.random.default_rng(0))
    # level camera (y down): specific force is +g along -y (up), no rotation, constant speed
    np.testing.assert_allclose(imu.accel_mps2, np.tile([0.0, -9.80665, 0.0], (len(imu), 1)), atol=1e-9)
    np.testing.assert_allclose(imu.gyro_radps, 0.0, atol=1e-12)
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
                     accel_random_walk=3e-2)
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
    assert "201 samples at 100 Hz" in capsys.readouterr().out
    imu = read_imu_csv(tmp_path / "imu.csv")
    ref = simulate_imu(wavy(2.0), ImuConfig(rate_hz=100.0), rng=np.random.default_rng(3))
    np.testing.assert_allclose(imu.gyro_radps, ref.gyro_radps, atol=1e-6)  # TUM keeps 9 digits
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
    assert len(imu) == 237 and imu.t_s[0] == gt.t_s[0] and imu.t_s[-1] == pytest.approx(gt.t_s[-1])
    man = json.loads((tmp_path / "run" / "stages" / "imu.json").read_text())
    assert man["kinematics"] == "analytic" and man["n_samples"] == 237
    # the run's samples are the simulator's with the stage's seed: noise-free they are the ideal IMU,
    # with noise close to it (biased by the 0.1 m/s^2 turn-on accelerometer bias)
    ideal = simulate_imu(gt, IDEAL_IMU.replace(rate_hz=100.0), rng=np.random.default_rng(0))
    d = imu.accel_mps2 - ideal.accel_mps2
    assert 0.01 < np.abs(d.mean(axis=0)).max() < 0.5 and np.abs(imu.gyro_radps - ideal.gyro_radps).max() < 0.05
    r2 = run(exp, verbose=False, progress=False)
    assert r2.stages["imu"] == "reused"
