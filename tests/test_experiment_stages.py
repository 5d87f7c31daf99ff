"""Stage caching: unchanged experiments redo nothing, a fusion change redoes fusion onward, interrupted runs resume."""

import json

import numpy as np
import pytest

import bslam
from bslam.errors import ConfigError
from bslam.experiment import experiment_from_dict, run

BASE = {
    "name": "cache",
    "seed": 3,
    "trajectory": {"source": "straight", "frames": 60, "fps": 25.0, "params": {"speed_mps": 2.0}},
    "vo": {"backend": "synthetic", "settings": {"scale": 0.5, "noise_pos_m": 0.01}},
    "gnss": {"sigma_h_m": 1.0, "sigma_v_m": 1.0},
    "fusion": {"cases": ["gps", "vo-velocity"], "sweep_case": "vo-velocity", "sweep_periods": [1, 10],
               "monte_carlo_runs": 3},
    "logging": {"plots": False, "rerun": True, "ellipsoid_every": 10},
}


def _cfg(tmp_path, **changes):
    d = json.loads(json.dumps(BASE))
    for k, v in changes.items():
        d[k] = {**d.get(k, {}), **v} if isinstance(v, dict) else v
    d["output"] = str(tmp_path / "run")
    return experiment_from_dict(d)


def _mtimes(run_dir):
    return {p.relative_to(run_dir).as_posix(): p.stat().st_mtime_ns for p in run_dir.rglob("*")
            if p.is_file() and "stages" not in p.parts and p.name not in ("run.log", "config.toml", "config.json",
                                                                         "versions.json", ".bslam_run.lock")}


def test_rerun_redoes_nothing_and_fusion_change_redoes_fusion_onward(tmp_path):
    r1 = run(_cfg(tmp_path), verbose=False, progress=False)
    assert r1.stages == {"trajectory": "ran", "render": "skipped", "vo": "ran", "gnss": "ran", "fusion": "ran",
                         "evaluation": "ran", "logging": "ran"}
    rd = r1.run_dir
    for f in ("ground_truth.tum", "vo.tum", "gnss/fixes.csv", "gnss/fixes.nmea", "fusion/gps.tum", "fusion/gps.csv",
              "fusion/vo-velocity.tum", "fusion/gps_period_sweep.csv", "metrics.json", "summary.txt", "run.rrd",
              "config.toml", "versions.json"):
        assert (rd / f).is_file(), f
    before = _mtimes(rd)
    r2 = run(_cfg(tmp_path), verbose=False, progress=False)
    assert set(r2.stages.values()) <= {"reused", "skipped"}
    assert _mtimes(rd) == before  # nothing rewritten
    assert r2.metrics == r1.metrics and r2.summary == r1.summary

    # change only a fusion parameter: fusion, evaluation and logging run again, nothing before them
    r3 = run(_cfg(tmp_path, fusion={"params": {"sigma_gps_m": 3.0}}), verbose=False, progress=False)
    assert r3.stages == {"trajectory": "reused", "render": "skipped", "vo": "reused", "gnss": "reused",
                         "fusion": "ran", "evaluation": "ran", "logging": "ran"}
    after = _mtimes(rd)
    for f in ("ground_truth.tum", "vo.tum", "gnss/fixes.csv"):
        assert after[f] == before[f], f
    assert after["fusion/gps.csv"] != before["fusion/gps.csv"]
    assert r3.metrics["cases"]["gps"]["rmse_m"] != r1.metrics["cases"]["gps"]["rmse_m"]

    # an evaluation-only change leaves fusion alone
    r4 = run(_cfg(tmp_path, fusion={"params": {"sigma_gps_m": 3.0}}, evaluation={"vo_align": "se3"}),
             verbose=False, progress=False)
    assert r4.stages["fusion"] == "reused" and r4.stages["evaluation"] == "ran"
    assert r4.metrics["vo"]["ate"]["align"] == "se3"


def test_interrupted_run_resumes(tmp_path, monkeypatch):
    import bslam.fusion as fusion

    calls = {"n": 0}
    real = fusion.run_case

    def flaky(case, inputs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # the user pressed Ctrl-C during fusion
        return real(case, inputs)

    monkeypatch.setattr(fusion, "run_case", flaky)
    with pytest.raises(KeyboardInterrupt):
        run(_cfg(tmp_path), verbose=False, progress=False)
    rd = tmp_path / "run"
    assert not (rd / "stages" / "fusion.json").exists()  # fusion not marked done
    monkeypatch.setattr(fusion, "run_case", real)
    r = run(_cfg(tmp_path), verbose=False, progress=False)
    assert r.stages["trajectory"] == "reused" and r.stages["vo"] == "reused" and r.stages["gnss"] == "reused"
    assert r.stages["fusion"] == "ran" and r.stages["evaluation"] == "ran"


def test_metrics_match_ground_truth_and_files(tmp_path):
    r = bslam.run(_cfg(tmp_path))
    m = r.metrics
    from bslam.gnss.io import read_gnss_csv
    from bslam.trajectory import read_tum

    gt = read_tum(r.run_dir / "ground_truth.tum")
    assert len(gt) == 60 and m["n_frames"] == 60
    est = read_tum(r.run_dir / "fusion" / "gps.tum")
    err = est.positions - gt.positions
    np.testing.assert_allclose([m["cases"]["gps"]["rmse_m"][a] for a in "xyz"], np.sqrt(np.mean(err**2, 0)),
                               rtol=1e-6, atol=1e-9)
    # the synthetic VO is the truth at scale 0.5 plus 1 cm noise: Sim(3) ATE is at the noise level
    assert m["vo"]["ate"]["trans_m"]["rmse"] < 0.05
    assert m["vo"]["ate"]["alignment"]["scale"] == pytest.approx(2.0, rel=0.02)
    fx = read_gnss_csv(r.run_dir / "gnss" / "fixes.csv")
    assert len(fx) == 60 and m["gnss"]["n_fixes"] == 60
    # CSV of a case: state + covariance columns
    header = (r.run_dir / "fusion" / "gps.csv").read_text().splitlines()[0].split(",")
    assert header[:5] == ["frame", "t_s", "x_m", "y_m", "z_m"] and "P_x_x" in header and "cov_xx" in header
    assert "gps" in r.summary and "GPS period sweep" in r.summary
    # the recording: expected entities on the frame and time timelines (no images without a render)
    from bslam.viz import recording_contents

    c = recording_contents(r.run_dir / "run.rrd")
    for e in ("world/camera", "errors/gps/x", "errors/vo-velocity/y", "nees/gps", "world/fused/gps/uncertainty"):
        assert c["entities"][e] == ["frame", "time"], e
    for e in ("world/ground_truth", "world/vo/path", "world/fused/gps/path", "map/gnss", "map/ground_truth"):
        assert e in c["entities"], e
    assert "world/camera/image" not in c["entities"]
    # no image view without frames; the top view (no map tiles needed), the map and the summary text
    assert sorted(v["kind"] for v in c["views"]) == ["2D", "3D", "Map", "TextDocument", "TimeSeries", "TimeSeries"]
    with pytest.raises(ConfigError, match="force"):
        run(_cfg(tmp_path), force=("rendering",))


def test_monte_carlo_arrays_are_written_atomically_with_the_plain_mode(tmp_path):
    import os

    old = os.umask(0o022)
    try:
        r = run(_cfg(tmp_path), verbose=False, progress=False)
    finally:
        os.umask(old)
    p = r.run_dir / "fusion" / "monte_carlo.npz"
    assert p.is_file() and (p.stat().st_mode & 0o777) == 0o644
    with np.load(p) as z:
        assert {"gps__errors", "gps__nees", "vo-velocity__errors"} <= set(z.files)
        assert z["gps__errors"].shape[0] == 3  # monte_carlo_runs
    assert not list(p.parent.glob(".monte_carlo.npz.*"))  # no temporary left behind
