"""benchmarks/vo.py's render-settings table (issue 21): which lanes and settings ``--settings-sequence`` takes."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def vo():
    spec = importlib.util.spec_from_file_location("bench_vo", ROOT / "benchmarks" / "vo.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_lanes_are_issue_21s_sequences(vo):
    assert vo.RENDER_SETTINGS_LANES == {"right": (5.0, -2.0), "centre": (5.0, 0.0)}
    assert set(vo._render_settings()) == {"16spp", "4spp+dn-nolp", "4spp+dn"}


def test_settings_sequence_lane_prefix(vo):
    got = vo._parse_settings_sequences(["16spp=/a", "centre:4spp+dn=/b=c", "right:4spp+dn-nolp=/d"])
    assert got == {("right", "16spp"): "/a", ("centre", "4spp+dn"): "/b=c", ("right", "4spp+dn-nolp"): "/d"}


@pytest.mark.parametrize("bad", ["left:16spp=/a", "centre:8spp=/a", "16spp"])
def test_settings_sequence_rejects_unknown(vo, bad):
    with pytest.raises(SystemExit, match="settings-sequence"):
        vo._parse_settings_sequences([bad])


# ----------------------------------------------------------------------------- the real-data table (issue 27)

def _vo_result(gt_T, scale=0.5, bad=None, shift=1.0, no_pose=()):
    """A VO result that is the ground truth relative to frame 0, scaled; frame ``bad`` moved by ``shift`` VO units."""
    import numpy as np

    from bslam import geometry as geo
    from bslam.dso.interface import FrameStatus, VOResult

    T = geo.invert(gt_T[0]) @ gt_T
    T[:, :3, 3] *= scale
    if bad is not None:
        T[bad, 1, 3] += shift
    status = np.full(len(T), FrameStatus.TRACKED, dtype=np.int8)
    for k in no_pose:
        T[k] = np.nan
        status[k] = FrameStatus.NOT_INITIALISED
    return VOResult(np.arange(len(T)) * 0.1, T, status, np.zeros(len(T), bool))


def test_metrics_give_the_largest_error_of_a_tracked_frame(vo):
    import numpy as np

    gt = np.tile(np.eye(4), (20, 1, 1))
    gt[:, 0, 3] = np.arange(20.0)  # 1 m per frame along x
    res = _vo_result(gt, bad=7, shift=1.0, no_pose=(0, 1))  # frame 7: 1 VO unit = 2 m off
    m = vo._metrics(res, gt)
    assert m["posed"] == 18 and m["length_m"] == 17.0
    assert 1.5 < m["max_err_m"] < 2.0 and m["max_err_m"] > 3 * m["ate_m"]
    assert m["ate_pct"] == 100.0 * m["ate_m"] / 17.0
    clean = vo._metrics(res, gt, mask=np.arange(20) != 7)  # the same frames without the bad one
    assert clean["posed"] == 17 and clean["ate_m"] < 1e-9 and clean["max_err_m"] < 1e-9


def test_real_section_skipped_without_a_path(vo, tmp_path, capsys):
    import argparse

    assert vo._real_table(argparse.Namespace(real=[], keep_scratch=False), tmp_path) == []
    assert "real-data section skipped: no sequence given" in capsys.readouterr().out


def test_real_section_on_a_kitti_folder(vo, tmp_path, monkeypatch, capsys):
    import argparse
    import sys

    sys.path.insert(0, str(ROOT / "tests"))
    from test_upstream import make_sequence

    from bslam.datasets.kitti import write_kitti

    write_kitti(make_sequence(tmp_path / "s", n=14), tmp_path / "kitti", name="06")
    monkeypatch.delenv("BSLAM_DSO_BIN", raising=False)
    monkeypatch.setattr("bslam.dso.builtin.run_builtin",
                        lambda seq, preset="default", max_frames=None: _vo_result(seq.ground_truth.T_world_cam))
    args = argparse.Namespace(real=[str(tmp_path / "kitti"), str(tmp_path / "missing")], keep_scratch=False)
    failed = vo._real_table(args, tmp_path / "scratch")
    out = capsys.readouterr().out
    assert "upstream skipped: BSLAM_DSO_BIN not set" in out
    row = next(ln for ln in out.splitlines() if "builtin/default" in ln).split()
    assert row[:2] == ["kitti", "(160x128)"] and row[3:8] == ["14", "100.0", "0", "0", "0.0000"]  # doubt: 0 DOUBTFUL frames
    assert [r["world"] for r in failed] == ["missing"] and "FAILED" in out


def test_loops_are_issue_27s_paths_inside_their_worlds(vo):
    """``--loops``: issue 27's four loop paths at 5 m/s, each a closed drive through its world's bounds, the issue's
    frame counts; an unknown name is refused with the known ones."""
    import json

    import numpy as np

    from bslam.scenes import SHIPPED_DIR
    from bslam.trajectory import loop

    assert [x[0] for x in vo.LOOPS] == ["city_loop_right_turn", "city_loop_other_path", "downtown_loop",
                                        "venice_loop"]
    for name, world, wp, radius, n in vo.LOOPS:
        tr = loop(wp, speed_mps=5.0, corner_radius_m=radius, n_frames=n)
        assert len(tr) == n == (200 if name == "city_loop_right_turn" else 160)
        p = tr.T_world_cam[:, :3, 3]
        lo, hi = (np.array(b) for b in json.loads((SHIPPED_DIR / world / f"{world}.json").read_text())["bounds_m"])
        assert (p[:, :2] >= lo[:2]).all() and (p[:, :2] <= hi[:2]).all(), name
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        assert np.allclose(step, 5.0 / 25.0, rtol=0.05), name
    args = type("A", (), {"loops": "nowhere", "quick": False})()
    with pytest.raises(SystemExit, match="unknown loop"):
        vo._loops_table(args, Path("/tmp"))
