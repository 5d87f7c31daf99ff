"""``bslam fuse``: runs a case from files and writes estimate (TUM, CSV), innovations and metrics."""

import json

import numpy as np
import pytest

from bslam.cli import main
from bslam.fusion import FusionInputs, run_case, synthetic_vo
from bslam.fusion.cases import paper_case
from bslam.gnss import GnssConfig, read_gnss_csv, simulate_gnss, write_gnss_csv
from bslam.trajectory import Trajectory, loop, read_tum, write_tum


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuse")
    gt = loop([[0, 0], [15, 0], [15, 10], [0, 10]], corner_radius_m=2.0, n_frames=300)
    write_tum(d / "gt.tum", gt)
    write_gnss_csv(d / "gnss.csv", simulate_gnss(gt, GnssConfig(), rng=np.random.default_rng(0)))
    T, _ = synthetic_vo(gt, scale=0.5, noise_pos_m=0.01, rng=np.random.default_rng(1))
    keep = np.ones(len(gt), dtype=bool)
    keep[40:60] = False  # VO lost for a while: those frames have no pose in the file
    write_tum(d / "vo.tum", Trajectory(gt.t_s[keep], T[keep]))
    return d, gt, T, keep


@pytest.mark.parametrize("case", ["gps", "vo-position", "vo-aligned", "vo-velocity"])
def test_fuse_cli_matches_api(files, case):
    d, gt, T, keep = files
    out = d / f"out_{case}"
    assert main(["fuse", "--gt", str(d / "gt.tum"), "--gnss", str(d / "gnss.csv"), "--vo", str(d / "vo.tum"),
                 "--case", case, "--gps-period-frames", "5", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    T2 = T.copy()
    T2[~keep] = np.nan
    inputs = FusionInputs(t_s=gt.t_s, gnss=read_gnss_csv(d / "gnss.csv"), T_vo_cam=T2, gt=gt)
    res = run_case(paper_case(case, gps_period_frames=5), inputs)
    r = res.rmse(gt)
    assert m["rmse_m"]["x"] == pytest.approx(r[0], rel=1e-9) and m["rmse_m"]["z"] == pytest.approx(r[2], rel=1e-9)
    est = read_tum(out / "estimate.tum")
    np.testing.assert_allclose(est.positions, res.positions_world, atol=1e-8)
    rows = np.loadtxt(out / "estimate.csv", delimiter=",", skiprows=1)
    assert rows.shape == (len(gt), 20)
    np.testing.assert_allclose(rows[:, 16:19], res.position_errors(gt), atol=1e-6)
    lines = (out / "innovations.csv").read_text().splitlines()
    assert len(lines) - 1 == sum(len(u) for u in res.updates.values())


def test_fuse_cli_sweep_and_errors(files, capsys):
    d, *_ = files
    out = d / "sweep"
    assert main(["fuse", "--gt", str(d / "gt.tum"), "--gnss", str(d / "gnss.csv"), "--vo", str(d / "vo.tum"),
                 "--case", "gps-period-sweep", "--periods", "1,10,50", "--out", str(out)]) == 0
    rows = (out / "sweep.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[1].startswith("vo-velocity,1,")
    assert main(["fuse", "--gt", str(d / "gt.tum"), "--gnss", str(d / "gnss.csv"), "--case", "vo-velocity",
                 "--out", str(out)]) == 2
    assert "needs --vo" in capsys.readouterr().err
    assert main(["fuse", "--gt", str(d / "missing.tum"), "--gnss", str(d / "gnss.csv"), "--case", "gps",
                 "--out", str(out)]) == 2
