"""Tiny end-to-end run: render a few low-resolution frames, built-in VO, GNSS, fusion, evaluation, run.rrd.

Checks the run folder's files, the metrics against ground truth recomputed from the files, and reads
run.rrd back (RrdReader) for the expected entities and timelines.
"""

import json

import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.mitsuba]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from bslam.experiment.demo import demo

    out = tmp_path_factory.mktemp("demo") / "run"
    return demo(out, frames=40, monte_carlo_runs=3, width=160, height=120, spp=4, verbose=False, progress=False)


def test_tiny_demo_files_metrics_and_recording(tiny_run):
    from bslam.datasets.bslam_layout import Sequence
    from bslam.dso.io import load_vo_result
    from bslam.gnss.io import read_gnss_csv
    from bslam.trajectory import read_tum
    from bslam.viz import recording_contents

    r = tiny_run
    rd = r.run_dir
    assert r.stages["render"] == "ran" and r.stages["vo"] == "ran"
    seq = Sequence.open(rd / "sequence")
    assert len(seq) == 40 and seq.camera.width == 160
    assert (rd / "sequence" / "camera.txt").is_file()
    gt = read_tum(rd / "ground_truth.tum")
    assert len(gt) == 40
    np.testing.assert_allclose(gt.t_s, seq.t_s)
    vo = load_vo_result(rd / "vo.tum")
    assert len(vo.t_s) == 40 and vo.backend == "builtin"
    fx = read_gnss_csv(rd / "gnss" / "fixes.csv")
    assert len(fx) == 40
    assert (rd / "gnss" / "fixes.nmea").read_text().startswith("$GPGGA")
    m = json.loads((rd / "metrics.json").read_text())
    paper = {"gps", "vo-position", "vo-aligned", "vo-velocity"}
    real = {"gnss-only", "kf+vo-velocity", "aware-ekf", "aware-ekf-rts"}
    assert set(m["cases"]) == paper | real
    assert {n for n, c in m["cases"].items() if c["block"] == "paper"} == paper
    assert {n for n, c in m["cases"].items() if c["block"] == "real"} == real
    # the real-system start: the paper's KF starts at the first fix (its covariance), not at x0 = 0
    fx0 = read_gnss_csv(rd / "gnss" / "fixes.csv").enu[0]
    for case in ("gnss-only", "kf+vo-velocity"):
        np.testing.assert_allclose(read_tum(rd / "fusion" / f"{case}.tum").positions[0], fx0, atol=1e-6)
    # ... the paper's as published at x0 = 0 (sigma 0.02 m: the first fix, 68 m away, hardly moves it)
    assert np.linalg.norm(read_tum(rd / "fusion" / "gps.tum").positions[0, :2]) < 0.1 < np.linalg.norm(fx0[:2])
    for case in m["cases"]:
        est = read_tum(rd / "fusion" / f"{case}.tum")
        err = est.positions - gt.positions
        rm = np.sqrt(np.mean(err**2, axis=0))
        np.testing.assert_allclose([m["cases"][case]["rmse_m"][a] for a in "xyz"], rm, rtol=1e-6, atol=1e-9)
        assert (rd / "plots" / f"{case}.png").is_file()
        assert (rd / "fusion" / f"{case}.csv").is_file()
    assert (rd / "plots" / "gps_period_sweep.png").is_file()
    assert (rd / "plots" / "gps_period_sweep_comparison.png").is_file()
    bases = ["vo-velocity", "gnss-only", "kf+vo-velocity", "aware-ekf", "aware-ekf-rts"]
    assert m["sweep_bases"] == bases
    for b in bases:
        assert [s["period_frames"] for s in m["sweep"] if s["base"] == b] == [1, 2, 5, 10, 25, 50]
    sc = m["sweep_comparison"]
    assert sc["reference"] == "gnss-only"
    for row in sc["rows"]:  # the gain is the GNSS-only RMSE xy over the best VO-fused one
        best = min(row["rmse_xy_m"][b] for b in bases if b != "gnss-only")
        assert row["gain"] == pytest.approx(row["rmse_xy_m"]["gnss-only"] / best)
    # consistency: a verdict from the Monte Carlo runs on the axes each case observes, only for the cases whose
    # modelled errors were all redrawn (GNSS only); the rendered VO is one track: its cases are conditional
    assert m["cases"]["vo-velocity"]["consistency"]["axes"] == "xy"
    assert m["cases"]["aware-ekf"]["consistency"]["axes"] == "xyz"
    assert m["monte_carlo_redrawn"] == ["gnss"]
    for c in m["cases"].values():
        if c["vo"] == "none":
            assert isinstance(c["consistent"], bool) and c["consistency"]["test"] == "unconditional"
        else:
            assert c["consistent"] is None and c["consistency"]["test"] == "conditional"
    assert "no test: 1 VO track" in r.summary
    assert (rd / "config.toml").is_file() and json.loads((rd / "versions.json").read_text())["mitsuba"]
    # the VO, where it tracked, follows the ground truth up to a similarity
    if "ate" in m["vo"]:
        assert m["vo"]["ate"]["trans_m"]["rmse"] < 0.5 * max(gt.path_length_m(), 1e-6)
    c = recording_contents(rd / "run.rrd")
    ents = c["entities"]
    for e in ("world/ground_truth", "world/gnss/fixes", "map/gnss", "map/ground_truth",
              "world/fused/vo-velocity/path"):
        assert e in ents, e
    for e in ("world/camera", "world/camera/image", "errors/gps/x", "nees/gps", "world/fused/gps/uncertainty",
              "world/camera/image/vo_points", "nees/bounds_2dof/lower", "nees/bounds_3dof/upper", "top/camera"):
        assert ents[e] == ["frame", "time"], e
    assert "summary" in ents and "top/ground_truth" in ents
    assert c["rows"]["world/camera/image"] >= 40
    assert sorted(v["kind"] for v in c["views"]) == ["2D", "2D", "3D", "Map", "TextDocument", "TimeSeries",
                                                     "TimeSeries"]
    assert "RMSE" in r.summary and "GPS period sweep" in r.summary
    assert "the paper's cases, as published" in r.summary and "as a real system would run" in r.summary
    assert "gain over gnss-only" in r.summary
    assert ("pass (" in r.summary) or ("FAIL (" in r.summary)
