"""``bslam gnss``: the CLI writes the files the Python API would, deterministically."""

import numpy as np

from bslam.cli import main
from bslam.gnss import read_gnss_csv, read_nmea
from bslam.gnss.io import DEFAULT_EPOCH
from bslam.trajectory import straight, write_tum


def test_gnss_cli(tmp_path, capsys):
    gt = straight(n_frames=250, speed_mps=2.0)
    write_tum(tmp_path / "gt.tum", gt)
    args = [str(tmp_path / "gt.tum"), "--sigma-h", "0.5", "--sigma-v", "1.0", "--period-frames", "5", "--seed", "3",
            "--outage", "2", "3", "--multipath-prob", "0.1", "--lever-arm", "0", "-0.5", "0"]
    assert main(["gnss", *args, "--out", str(tmp_path / "a.csv"), "--nmea", str(tmp_path / "a.nmea"),
                 "--gpx", str(tmp_path / "a.gpx")]) == 0
    assert "fixes" in capsys.readouterr().out
    assert main(["gnss", *args, "--out", str(tmp_path / "b.csv")]) == 0
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    fx = read_gnss_csv(tmp_path / "a.csv")
    assert len(fx) == 50 - 5  # every 5th of 250 frames, minus the 1 s outage (5 fixes)
    assert np.all(np.diff(fx.t_s) > 0) and fx.cov[0, 0, 0] == 0.25
    nm = read_nmea(tmp_path / "a.nmea", origin=fx.origin, epoch=DEFAULT_EPOCH)
    np.testing.assert_allclose(nm.enu, fx.enu, atol=2e-3)
    assert (tmp_path / "a.gpx").read_text().count("<trkpt") == len(fx)
    # a bad argument is a clear error, exit code 2
    assert main(["gnss", str(tmp_path / "gt.tum"), "--out", str(tmp_path / "c.csv"), "--sigma-h", "-1"]) == 2
    assert "sigma_h_m" in capsys.readouterr().err
