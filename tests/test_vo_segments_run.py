"""VO segments through ``bslam run``: per-segment metrics, restarts, and the ``oracle`` label.

The fast test feeds a three-segment VO result (different frames and scales) as a file; the slow one
renders a street, blacks out ten frames in the middle (exposure 0.001 ms) so the built-in VO loses
track and restarts, and checks the per-segment metrics against the run folder's files.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.cli import main as cli_main
from bslam.experiment.config import experiment_to_dict, to_toml


def _sim3_ate(p_vo, p_gt):
    S = geo.umeyama(p_vo, p_gt, with_scale=True)
    return float(np.sqrt(np.mean(np.sum((S.apply_points(p_vo) - p_gt) ** 2, axis=1)))), S.scale


def _check_per_segment(rd, m):
    from bslam.dso.io import load_vo_result
    from bslam.trajectory import read_tum

    vo = load_vo_result(rd / "vo.tum")
    gt = read_tum(rd / "ground_truth.tum")
    segs = sorted(set(vo.segment[vo.has_pose].tolist()))
    v = m["vo"]
    assert v["segments"] == len(segs) and v["restarts"] == len(segs) - 1
    assert v["frames_covered"] == int(vo.has_pose.sum())
    assert v["tracked_fraction"] == pytest.approx(vo.tracked_fraction)
    assert [p["segment"] for p in v["per_segment"]] == segs
    for p in v["per_segment"]:
        f = np.flatnonzero(vo.has_pose & (vo.segment == p["segment"]))
        assert (p["first_frame"], p["last_frame"], p["frames"]) == (f[0], f[-1], len(f))
        ate, scale = _sim3_ate(vo.T_vo_cam[f, :3, 3], gt.positions[f])  # each segment aligned on its own
        assert p["ate"]["trans_m"]["rmse"] == pytest.approx(ate, rel=1e-6, abs=1e-9)
        assert p["ate"]["alignment"]["scale"] == pytest.approx(scale, rel=1e-6)
    return vo, gt


def test_three_segment_vo_file_through_bslam_run(tmp_path):
    from bslam.dso.interface import FrameStatus, VOResult
    from bslam.dso.io import save_vo_result
    from bslam.experiment import experiment_from_dict
    from bslam.trajectory import loop

    gt = loop([[0, 0], [15, 0], [15, 10], [0, 10]], speed_mps=4.0, corner_radius_m=3.0, n_frames=200)
    n = len(gt)
    T = np.full((n, 4, 4), np.nan)
    seg = np.full(n, -1)
    status = np.full(n, FrameStatus.LOST, dtype=np.int8)
    rng = np.random.default_rng(0)
    for j, (a, b, s) in enumerate([(0, 70, 0.5), (76, 140, 2.0), (140, 200, 1.3)]):
        Tj = geo.invert(gt.T_world_cam[a]) @ gt.T_world_cam[a:b]
        Tj[:, :3, 3] = s * Tj[:, :3, 3] + 0.002 * rng.standard_normal((b - a, 3))
        T[a:b], seg[a:b], status[a:b] = Tj, j, FrameStatus.TRACKED
    save_vo_result(VOResult(gt.t_s, T, status, np.zeros(n, dtype=bool), segment=seg, backend="test"),
                   tmp_path / "vo_in.tum")
    d = {"name": "segments", "seed": 1, "output": str(tmp_path / "run"),
         "trajectory": {"source": "loop", "fps": 25.0, "frames": 200,
                        "params": {"waypoints_xy": [[0, 0], [15, 0], [15, 10], [0, 10]], "speed_mps": 4.0,
                                   "corner_radius_m": 3.0}},
         "vo": {"backend": "file", "file": str(tmp_path / "vo_in.tum")},
         "gnss": {"sigma_h_m": 0.8, "sigma_v_m": 1.0, "period_frames": 5},
         "fusion": {"cases": ["vo-position", "vo-velocity"], "sweep_periods": [], "monte_carlo_runs": 2,
                    "custom": [{"name": "aware", "method": "aware_ekf", "gps": "xy", "vo": "velocity"}],
                    "vo_placement": "oracle"},
         "logging": {"plots": False, "rerun": True, "ellipsoid_every": 50, "image_every": 50}}
    toml = tmp_path / "exp.toml"
    toml.write_text(to_toml(experiment_to_dict(experiment_from_dict(d))))
    assert cli_main(["run", str(toml), "--quiet"]) == 0
    rd = tmp_path / "run"
    m = json.loads((rd / "metrics.json").read_text())
    _check_per_segment(rd, m)
    assert max(p["ate"]["trans_m"]["rmse"] for p in m["vo"]["per_segment"]) < 0.01
    # segments placed at ground truth: the VO cases say so everywhere
    for c in ("vo-position", "vo-velocity", "aware"):
        assert m["cases"][c]["oracle"] == ["VO segments after a restart placed at ground truth"]
        assert np.isfinite(m["cases"][c]["rmse_xy_m"])
    summary = (rd / "summary.txt").read_text()
    assert "aware [oracle]" in summary and "VO per segment" in summary
    from bslam.viz import recording_contents

    ents = recording_contents(rd / "run.rrd")["entities"]
    assert any(e.startswith("world/fused/aware_oracle") for e in ents)
    # a VO read from a file is one track: its Monte Carlo (GNSS redrawn only) is conditional on it, no verdict
    assert m["cases"]["aware"]["consistent"] is None
    assert m["cases"]["aware"]["consistency"]["test"] == "conditional"
    assert m["cases"]["aware"]["nees_xy"]["verdict"] is None  # single run: no verdict


@pytest.mark.slow
@pytest.mark.mitsuba
def test_rendered_street_blacked_out_in_the_middle_restarts_the_vo(tmp_path):
    from bslam.experiment.demo import demo_config

    cfg = demo_config(tmp_path / "run", frames=70, monte_carlo_runs=0, width=320, height=240, spp=4)
    d = experiment_to_dict(cfg)
    d["scene"]["name"] = "city_straight"
    d["trajectory"].update(params={}, start_frame=0)  # the world's own path and speed (the demo drives faster)
    d["render"].update(max_depth=2, denoise=False)
    # frames 30-39 nearly unexposed (black); the VO, given the exposure times, must lose track there
    d["effects"]["photometric"] = {"exposure_mode": "schedule", "schedule_hold_frames": 10,
                                   "exposure_schedule_ms": [10.0, 10.0, 10.0, 0.001, 10.0, 10.0, 10.0]}
    d["vo"]["settings"] = {"preset": "default", "n_points": 800, "candidates_per_kf": 900}
    d["fusion"].update(cases=["vo-position", "vo-velocity"], sweep_periods=[],
                       custom=[{"name": "aware", "method": "aware_ekf", "gps": "xy", "vo": "velocity"}])
    d["logging"].update(image_every=10)
    toml = tmp_path / "exp.toml"
    toml.write_text(to_toml(d))
    assert cli_main(["run", str(toml), "--quiet"]) == 0
    rd = tmp_path / "run"
    m = json.loads((rd / "metrics.json").read_text())
    vo, gt = _check_per_segment(rd, m)
    assert m["vo"]["restarts"] >= 1
    assert not vo.has_pose[31:40].any()  # no pose on the black frames
    for p in m["vo"]["per_segment"]:
        if p["frames"] >= 10:
            assert p["ate"]["trans_m"]["rmse"] < 0.05
    for c in m["cases"].values():
        assert np.isfinite(c["rmse_xy_m"]) and not c["oracle"]
