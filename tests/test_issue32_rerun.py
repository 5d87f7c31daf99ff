"""Issue 32 item 5: ``force`` reruns a stage from scratch (the built-in VO and the render included), and a
study's wall times are kept out of ``study.csv`` (``timings.csv``), so two runs' tables compare byte-wise.

Before the fix a forced VO stage found its own ``vo.tum`` of the same settings and ``run_vo`` loaded it back
(0.006 s, logged "ran"); a forced render kept every finished frame; ``study.csv`` held ``render_s``/``vo_s``.
Each test here fails on that code (checked).
"""

import copy
import csv

import pytest
from test_study import TINY_RENDER

from bslam.experiment import experiment_from_dict, run
from bslam.study import run_study

TINY = {"name": "force", **TINY_RENDER}  # 32x24 px, 4 spp, 6 frames of a shipped world, the built-in VO


def _stamp(p):
    st = p.stat()
    return st.st_ino, st.st_mtime_ns


@pytest.mark.slow
def test_force_vo_and_render_rerun_them_instead_of_resuming_their_own_outputs(tmp_path):
    cfg = experiment_from_dict({**copy.deepcopy(TINY), "output": str(tmp_path / "run")})
    r1 = run(cfg, verbose=False, progress=False)
    rd = r1.run_dir
    vo0, frame0 = _stamp(rd / "vo.tum"), _stamp(rd / "sequence" / "frames" / "000000.png")
    r2 = run(cfg, verbose=False, progress=False, force=("vo",))
    assert r2.stages["vo"] == "ran" and r2.stages["render"] == "reused"
    assert _stamp(rd / "vo.tum") != vo0  # written again by the VO, not loaded back
    assert "resumed_from" not in (rd / "vo_meta.json").read_text()
    assert list((rd / "superseded" / "vo").glob("*/vo.tum"))  # the last result moved aside, not deleted
    assert r2.metrics["vo"] == r1.metrics["vo"]  # the same VO on the same frames
    r3 = run(cfg, verbose=False, progress=False, force=("render",))
    assert r3.stages["render"] == "ran" and r3.stages["vo"] == "reused"
    assert _stamp(rd / "sequence" / "frames" / "000000.png") != frame0  # rendered again, not kept


@pytest.mark.slow
def test_study_force_vo_reruns_the_builtin_vo_of_every_variant(tmp_path):
    d = {"name": "f", "output": str(tmp_path / "study"), "base": copy.deepcopy(TINY),
         "axes": {"camera.width": [32, 40]}, "metrics": ["vo_tracked_pct", "vo_ate_rmse_m"]}
    first = run_study(d, workers=1, verbose=False)
    runs = first.out_dir / "runs"
    before = {v: _stamp(runs / v / "vo.tum") for v in ("v000_s0", "v001_s0")}
    forced = run_study(d, workers=1, verbose=False, force=("vo",))
    vo_tasks = [t for t in forced.tasks.values() if t["kind"] == "vo"]
    assert len(vo_tasks) == 2 and all(t["result"]["stages"]["vo"] == "ran" for t in vo_tasks)
    for v, st in before.items():
        assert _stamp(runs / v / "vo.tum") != st, v  # each variant's VO ran again
        assert "resumed_from" not in (runs / v / "vo_meta.json").read_text()
    assert forced.csv.read_text() == first.csv.read_text()


SYN = {  # no render: synthetic VO from the ground truth, a Monte Carlo of 3 runs
    "trajectory": {"source": "straight", "frames": 25, "fps": 25.0, "params": {"speed_mps": 2.0}},
    "vo": {"backend": "synthetic", "settings": {"scale": 0.5, "noise_pos_m": 0.01}},
    "gnss": {"sigma_h_m": 1.0, "sigma_v_m": 1.0},
    "fusion": {"cases": ["gps", "vo-velocity"], "monte_carlo_runs": 3},
    "logging": {"plots": False, "rerun": False},
}


def test_two_runs_of_a_study_give_byte_identical_study_csv_and_the_wall_times_apart(tmp_path):
    def study(out):
        return {"name": "t", "output": str(out), "base": copy.deepcopy(SYN), "seeds": [0, 1],
                "axes": {"gnss.sigma_h_m": [0.5, 2.0]}}  # every metric (the default), wall times included

    a = run_study(study(tmp_path / "a"), workers=1, verbose=False)
    b = run_study(study(tmp_path / "b"), workers=1, verbose=False)
    assert a.csv.read_bytes() == b.csv.read_bytes()
    head = next(csv.reader(open(a.csv)))
    assert "vo_ate_rmse_m_mean" in head and "rmse_xy_m[gps]_mean" in head
    assert not any(c.startswith(("vo_s", "render_s")) for c in head)
    rows = list(csv.DictReader(open(a.timings_csv)))
    assert a.timings_csv == tmp_path / "a" / "timings.csv" and len(rows) == 2
    assert {"variant", "gnss.sigma_h_m", "seeds", "vo_s_mean", "vo_s_std", "render_s_mean"} <= set(rows[0])
    assert float(rows[0]["vo_s_mean"]) >= 0.0 and rows[0]["render_s_mean"] == ""  # no render in these runs
