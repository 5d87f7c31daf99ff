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
    from bslam.dso.io import load_vo_result
    from bslam.gnss.io import read_gnss_csv
    from bslam.sequence import Sequence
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
    assert set(m["cases"]) == {"gps", "vo-position", "vo-aligned", "vo-velocity"}
    for case in m["cases"]:
        est = read_tum(rd / "fusion" / f"{case}.tum")
        err = est.positions - gt.positions
        rm = np.sqrt(np.mean(err**2, axis=0))
        np.testing.assert_allclose([m["cases"][case]["rmse_m"][a] for a in "xyz"], rm, rtol=1e-6, atol=1e-9)
        assert (rd / "plots" / f"{case}.png").is_file()
        assert (rd / "fusion" / f"{case}.csv").is_file()
    assert (rd / "plots" / "gps_period_sweep.png").is_file()
    assert [s["period_frames"] for s in m["sweep"]] == [1, 2, 5, 10, 25, 50]
    assert (rd / "config.toml").is_file() and json.loads((rd / "versions.json").read_text())["mitsuba"]
    # the VO, where it tracked, follows the ground truth up to a similarity
    if "ate" in m["vo"]:
        assert m["vo"]["ate"]["trans_m"]["rmse"] < 0.5 * max(gt.path_length_m(), 1e-6)
    c = recording_contents(rd / "run.rrd")
    ents = c["entities"]
    for e in ("world/ground_truth", "world/gnss/fixes", "map/gnss", "map/ground_truth",
              "world/fused/vo-velocity/path"):
        assert e in ents, e
    for e in ("world/camera", "world/camera/image", "errors/gps/x", "nees/gps", "world/fused/gps/uncertainty"):
        assert ents[e] == ["frame", "time"], e
    assert c["rows"]["world/camera/image"] >= 40
    assert sorted(v["kind"] for v in c["views"]) == ["2D", "3D", "Map", "TimeSeries", "TimeSeries"]
    assert "RMSE" in r.summary and "GPS period sweep" in r.summary
