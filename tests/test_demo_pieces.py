"""The pieces the demo is made of, without rendering: the world's default path at another speed, the swept
cases beside the paper's case 5, the summary blocks and the sweep comparison (gain of VO fusion)."""

import numpy as np
import pytest

from bslam.errors import ConfigError, InputError
from bslam.experiment import load_experiment
from bslam.experiment.evaluate import case_block, heading_change_deg, summary_tables, sweep_comparison
from bslam.fusion import FusionCase


def test_default_trajectory_speed_change_and_unknown_key():
    pytest.importorskip("mitsuba")
    from bslam.scenes import load_scene

    h = load_scene("city_loop")
    slow, fast = h.default_trajectory(), h.default_trajectory(speed_mps=5.0)
    v = np.linalg.norm(np.diff(fast.positions, axis=0), axis=1) * fast.fps
    np.testing.assert_allclose(v, 5.0, rtol=1e-3)
    assert len(fast) < len(slow) / 2.5  # the same loop, 3x faster
    assert heading_change_deg(fast) == pytest.approx(360.0, abs=1.0)  # one counter-clockwise loop
    with pytest.raises(InputError, match=r"unknown setting\(s\) \['speed'\]"):
        h.default_trajectory(speed=5.0)


def test_sweep_compare_must_name_a_case(tmp_path):
    p = tmp_path / "e.toml"
    p.write_text("[fusion]\ncases = ['gps', 'vo-velocity']\nsweep_compare = ['gps', 'nope']\n")
    with pytest.raises(ConfigError, match=r"sweep_compare\[1\] 'nope' is not among the cases"):
        load_experiment(p)


def test_case_blocks():
    assert case_block(FusionCase("a")) == "paper"
    assert case_block(FusionCase("a", params={"start": "gnss"})) == "real"
    assert case_block(FusionCase("a", initialized=True)) == "other"
    assert case_block(FusionCase("a", params={"x0_m": [1, 2, 3]})) == "other"
    assert case_block(FusionCase("a", method="aware_ekf", vo="velocity")) == "real"
    assert case_block(FusionCase("a", method="aware_ekf", vo="velocity", params={"p0": [0, 0, 0]})) == "other"


def _row(base, p, x, y):
    return {"case": f"{base}@{p}f", "base": base, "period_frames": p, "period_s": p / 25,
            "rmse_m": {"x": x, "y": y, "z": 0.0}, "mc_rmse_m": {"x": x, "y": y, "z": 0.0}}


def test_sweep_comparison_gain_and_summary_blocks():
    cases = {
        "gps": {"vo": "none", "method": "paper_kf", "block": "paper"},
        "gnss-only": {"vo": "none", "method": "paper_kf", "block": "real"},
        "ekf": {"vo": "velocity", "method": "aware_ekf", "block": "real"},
        "rts": {"vo": "velocity", "method": "aware_ekf_rts", "block": "real"},
    }
    for name, c in cases.items():
        c.update(rmse_m={"x": 1.0, "y": 1.0, "z": 0.0}, rmse_xy_m=1.4, final_error_xy_m=1.0,
                 nees_xy={"mean": 2.0}, description=name, monte_carlo={"rmse_xy_m": 1.4},
                 consistency={"axes": "xy", "verdict": name != "gps", "frac_frames_inside": 0.95 if name != "gps" else 0.1},
                 consistent=name != "gps")
    sweep = [_row("gnss-only", 1, 3.0, 4.0), _row("gnss-only", 50, 6.0, 8.0),  # 5, 10
             _row("ekf", 1, 6.0, 8.0), _row("ekf", 50, 3.0, 4.0),              # 10, 5
             _row("rts", 1, 0.6, 0.8), _row("rts", 50, 0.3, 0.4)]              # 1, 0.5
    m = {"name": "t", "n_frames": 100, "duration_s": 4.0, "cases": cases, "sweep": sweep, "monte_carlo_runs": 10,
         "sweep_case": "gnss-only", "sweep_bases": ["gnss-only", "ekf", "rts"], "vo": {}}
    sc = sweep_comparison(m)
    assert sc["reference"] == "gnss-only"
    r1, r50 = sc["rows"]
    assert r1["best"] == "rts" and r1["gain"] == pytest.approx(5.0)
    assert r50["gain"] == pytest.approx(20.0)
    assert r1["best_causal"] == "ekf" and r1["gain_causal"] == pytest.approx(0.5)  # loses at 1 frame
    assert r50["gain_causal"] == pytest.approx(2.0)
    text = summary_tables(m)
    paper_at, real_at = text.index("the paper's cases, as published"), text.index("as a real system would run")
    assert paper_at < text.index("FAIL (10%, xy)") < real_at < text.index("pass (95%, xy)")
    assert "online (causal filters): VO fusion beats gnss-only at GPS periods 50 frames: RMSE xy x2.00" in text
    assert "offline (smoother included): VO fusion beats gnss-only at every GPS period of the sweep" in text
    assert "ekf x0.50..x2.00, rts x5.00..x20.00" in text
