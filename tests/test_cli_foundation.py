import numpy as np

from bslam.cli import main
from bslam.trajectory import read_tum


def test_trajectory_cli_straight_and_loop(tmp_path, capsys):
    out = tmp_path / "s.tum"
    assert main(["trajectory", "straight", "--length", "10", "--speed", "2", "--out", str(out)]) == 0
    tr = read_tum(out)
    assert len(tr) == 126 and abs(tr.path_length_m() - 10.0) < 1e-6
    out2 = tmp_path / "l.tum"
    assert main(["trajectory", "loop", "--waypoints", "[[0,0],[20,0],[20,20],[0,20]]", "--locked",
                 "--out", str(out2)]) == 0
    tr2 = read_tum(out2)
    np.testing.assert_allclose(tr2.rotations, np.broadcast_to(tr2.rotations[0], tr2.rotations.shape), atol=1e-9)


def test_cli_error_names_argument(tmp_path, capsys):
    rc = main(["trajectory", "loop", "--waypoints", "[[0,0],", "--out", str(tmp_path / "x.tum")])
    assert rc == 2
    assert "--waypoints" in capsys.readouterr().err
