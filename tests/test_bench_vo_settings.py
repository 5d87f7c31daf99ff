"""benchmarks/vo.py's render-settings table (issue 21): which lanes and settings ``--settings-sequence`` takes."""

from pathlib import Path

import numpy as np
import pytest

from tests._scripts import load_script

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def vo():
    return load_script("benchmarks/vo.py", "bench_vo")


def test_lanes_are_issue_21s_sequences(vo):
    assert vo.RENDER_SETTINGS_LANES == {"right": (5.0, -2.0), "centre": (5.0, 0.0)}
    assert set(vo._render_settings()) == {"16spp", "4spp+dn-nolp", "4spp+dn", "4spp+dn+g6", "4spp+dn+n32",
                                          "4spp+dn+n64", "fast", "edge16+g4.4",
                                          "edge64+g4.4"}


def test_fast_setting_is_4spp_guided_filter_with_matched_noise(vo):
    """Issue 29: the table's ``fast`` setting is 4 spp + the guided filter without the low-pass + the sampling noise
    of 64 samples (white grain left wrong maps or missed 2x of 16 spp), compared against 16 spp."""
    from bslam.effects.photometric import VO_GRADE_GRAIN_GREY
    from bslam.render.denoise import UPSTREAM_DSO_DENOISE, DenoiseSettings

    assert UPSTREAM_DSO_DENOISE == DenoiseSettings(lowpass_sigma_px=0.0, noise_spp=64)
    assert vo._render_settings()["fast"] == (4, UPSTREAM_DSO_DENOISE, 0.0)
    assert vo._render_settings()["4spp+dn+g6"] == (4, True, VO_GRADE_GRAIN_GREY) and VO_GRADE_GRAIN_GREY > 0
    assert vo._render_settings()["16spp"] == (16, False, 0.0) and vo._render_settings()["4spp+dn"][2] == 0.0
    assert vo.DEFAULT_RS_SETTINGS == ("16spp", "fast")


def test_rs_sequences_are_issue_29s(vo):
    """The render-settings table's sequences: both city_straight lanes, city_loop's right turn at 5 and 10 m/s, its
    other path, downtown_loop and venice_loop (issue 29's list), each at its speed."""
    import numpy as np

    names = vo._rs_sequence_names()
    assert names == ["right", "centre", "city_loop_right_turn", "city_loop_right_turn_10mps", "city_loop_other_path",
                     "downtown_loop", "venice_loop"]
    seqs = vo._rs_sequences()
    assert list(seqs) == names
    for name, (world, build) in seqs.items():
        tr = build()
        step = np.linalg.norm(np.diff(tr.T_world_cam[:, :3, 3], axis=0), axis=1)
        speed = 10.0 if name.endswith("_10mps") else 5.0
        assert np.allclose(step, speed / 25.0, rtol=0.05), name
        assert world == ("city_straight" if name in ("right", "centre") else next(x[1] for x in vo.LOOPS
                                                                                  if name.startswith(x[0])))
    right = seqs["right"][1]().T_world_cam[0, :3, 3]
    assert np.allclose(right[:2], [5.0, -2.0]) and len(seqs["right"][1]()) == 101
    with pytest.raises(SystemExit, match="unknown"):
        vo._names("right,nowhere", names, "sequences")


def _row(seq, setting, backend, ate, wrong=False, **kw):
    return {"sequence": seq, "setting": setting, "backend": backend, "ate_m": ate, "wrong_map": wrong, **kw}


def test_rs_summary_judges_2x_and_wrong_maps(vo):
    """Per sequence: the worse fast run within 2x of the worse 16-spp run and no wrong map kept on fast; a run whose
    only map was wrong (no vouched pose: ATE NaN) is not compared as a number."""
    nan = float("nan")
    rows = [_row("a", "16spp", "upstream/0 #1", 0.004), _row("a", "16spp", "upstream/0 #2", 0.005),
            _row("a", "fast", "upstream/0 #1", 0.006), _row("a", "fast", "upstream/0 #2", 0.009),
            _row("a", "fast", "builtin/default", 9.0, wrong=None),
            _row("b", "16spp", "upstream/0 #1", 0.004), _row("b", "16spp", "upstream/0 #2", 0.004),
            _row("b", "fast", "upstream/0 #1", 0.011), _row("b", "fast", "upstream/0 #2", 0.002),
            _row("c", "16spp", "upstream/0 #1", 0.004), _row("c", "16spp", "upstream/0 #2", 0.004),
            _row("c", "fast", "upstream/0 #1", nan, wrong=True), _row("c", "fast", "upstream/0 #2", 0.004),
            _row("d", "16spp", "upstream/0 #1", 0.004), _row("d", "fast", "upstream/0 #1", 0.003, wrong=True),
            _row("e", "16spp", "upstream/0 #1", 0.004), _row("e", "fast", "upstream/0 #1", 0.003, error="boom")]
    out = vo.rs_summary(rows, ["16spp", "fast"])
    assert len(out) == 5
    assert out[0].startswith("a: fast vs 16spp: worst ATE 0.0090 m vs 0.0050 m = 1.80x") and out[0].endswith(": met")
    assert "2.75x" in out[1] and out[1].endswith("NOT met")
    assert "not comparable" in out[2] and "wrong map kept in 1/2 fast runs" in out[2] and out[2].endswith("NOT met")
    assert "wrong map kept in 1/1" in out[3] and out[3].endswith("NOT met")
    assert out[4] == "e: not compared (a run failed or is missing)"


def test_rs_summary_gives_both_settings_wrong_map_rates(vo):
    """Issue 29, city_loop's other path over 160 frames: 16 spp kept a wrong map in 7 of 12 upstream runs, fast in 12
    of 12. The line gives both rates with their exact 95 % intervals (a count of 2 runs is no rate); the verdict is
    unchanged: any wrong map on fast is NOT met, none is met."""
    nan = float("nan")

    def runs(seq, setting, n_wrong, n, ate=0.001):
        return [_row(seq, setting, f"upstream/0 #{k + 1}", nan if k < n_wrong else ate, wrong=k < n_wrong)
                for k in range(n)]

    rows = (runs("p", "16spp", 7, 12) + runs("p", "fast", 12, 12) + runs("q", "16spp", 0, 12)
            + runs("q", "fast", 12, 12) + runs("r", "16spp", 0, 2) + runs("r", "fast", 0, 2, ate=0.0015))
    out = vo.rs_summary(rows, ["16spp", "fast"])
    assert ("wrong map kept in 12/12 fast runs (95 % interval 74-100 %), in 7/12 16spp runs (28-85 %; the intervals "
            "overlap): NOT met") in out[0]
    assert "in 0/12 16spp runs (0-26 %; the intervals do not overlap): NOT met" in out[1]
    assert out[2] == ("r: fast vs 16spp: worst ATE 0.0015 m vs 0.0010 m = 1.50x (target <= 2x); wrong map kept in 0/2 "
                      "fast runs (95 % interval 0-84 %), in 0/2 16spp runs (0-84 %; the intervals overlap): met")


def test_upstream_verdict_reads_resets_and_first_map(vo):
    import numpy as np

    from bslam.dso.interface import VOResult

    def res(segments, resets):
        return VOResult(np.zeros(2), np.tile(np.eye(4), (2, 1, 1)), np.zeros(2, np.int8), np.zeros(2, bool),
                        meta={"first_map": {"segments": segments}, "dso_events": {"resets": resets}})

    v = vo._upstream_verdict(res([{"verdict": "right"}, {"verdict": "wrong"}], 2))
    assert v == {"resets": 2, "wrong_map": True, "judged": True}
    v = vo._upstream_verdict(res([{"verdict": "not judged (too little true motion in the window)"}], 0))
    assert v == {"resets": 0, "wrong_map": False, "judged": False}


def test_settings_sequence_lane_prefix(vo):
    got = vo._parse_settings_sequences(["16spp=/a", "centre:4spp+dn=/b=c", "right:4spp+dn-nolp=/d",
                                        "city_loop_right_turn_10mps:fast=/e"])
    assert got == {("right", "16spp"): "/a", ("centre", "4spp+dn"): "/b=c", ("right", "4spp+dn-nolp"): "/d",
                   ("city_loop_right_turn_10mps", "fast"): "/e"}


@pytest.mark.parametrize("bad", ["left:16spp=/a", "centre:8spp=/a", "16spp"])
def test_settings_sequence_rejects_unknown(vo, bad):
    with pytest.raises(SystemExit, match="settings-sequence"):
        vo._parse_settings_sequences([bad])


def test_fast_noise_level_settings(vo, tmp_path):
    """Issue 29: ``fast-n<M>`` is fast with the sampling noise of M samples (which level serves every row), its
    renders cached under their own tag; the named settings keep the cache folders they had."""
    from dataclasses import replace

    from bslam.render.denoise import UPSTREAM_DSO_DENOISE

    assert vo._render_setting("fast-n48") == (4, replace(UPSTREAM_DSO_DENOISE, noise_spp=48), 0.0)
    assert vo._render_setting("fast-n48")[1].lowpass_sigma_px == 0.0
    assert vo._render_setting("fast-n64") == vo._render_setting("fast") == vo._render_settings()["fast"]
    for bad in ("fast-n0", "fast-n048", "fast-n5000", "fast-n", "fast-nx", "fast-n48x", "16spp-n48"):
        assert vo._render_setting(bad) is None, bad
    assert vo._render_setting("4spp+dn") == vo._render_settings()["4spp+dn"]
    d = {s: vo._rs_render_dir(tmp_path, "downtown_loop", 80, s).name
         for s in ("16spp", "fast", "fast-n48", "fast-n56", "4spp+dn+g6", "4spp+dn+n32", "4spp+dn-nolp",
                   "edge16+g4.4")}
    assert d == {"16spp": "rs_downtown_loop_640x480_80_spp16_d2_dnNone",
                 "fast": "rs_downtown_loop_640x480_80_spp4_d2_dn0.0_n64",
                 "fast-n48": "rs_downtown_loop_640x480_80_spp4_d2_dn0.0_n48",
                 "fast-n56": "rs_downtown_loop_640x480_80_spp4_d2_dn0.0_n56",
                 "4spp+dn+g6": "rs_downtown_loop_640x480_80_spp4_d2_dn0.5_g6",
                 "4spp+dn+n32": "rs_downtown_loop_640x480_80_spp4_d2_dn0.5_n32",
                 "4spp+dn-nolp": "rs_downtown_loop_640x480_80_spp4_d2_dn0.0",
                 "edge16+g4.4": "rs_downtown_loop_640x480_80_spp4_d2_dn0.0_g4.4_e16x0.1"}
    assert vo._rs_render_dir(tmp_path, "right", 101, "fast-n48").parent == tmp_path
    known = list(vo._render_settings())
    accept = lambda n: vo._render_setting(n) is not None  # noqa: E731
    assert vo._names("16spp,fast-n48,fast", known, "settings", accept=accept) == ["16spp", "fast-n48", "fast"]
    with pytest.raises(SystemExit, match="fast-n0"):
        vo._names("16spp,fast-n0", known, "settings", accept=accept)
    with pytest.raises(SystemExit, match="unknown"):
        vo._names("fast-n48", known, "settings")  # without accept: only the named settings
    assert vo._parse_settings_sequences(["downtown_loop:fast-n56=/x"]) == {("downtown_loop", "fast-n56"): "/x"}
    with pytest.raises(SystemExit, match="settings-sequence"):
        vo._parse_settings_sequences(["downtown_loop:fast-n0=/x"])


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


def test_render_seeds_option_renders_every_setting_per_seed(vo, tmp_path, monkeypatch, capsys):
    """``--rs-seeds``: each setting rendered with each seed into its own cache folder (seed 0 keeps the old names),
    the seed passed to the renderer; bad seed lists refused before any work."""
    import argparse

    import bslam.render.sequence as rs

    assert vo._rs_seeds("0") == [0] and vo._rs_seeds("0, 3,1") == [0, 3, 1]
    for bad in ("", "-1", "1.5", "a", "0,0", str(2**31)):
        with pytest.raises(SystemExit, match="rs-seeds"):
            vo._rs_seeds(bad)
    assert vo._rs_render_dir(tmp_path, "venice_loop", 80, "fast", 0).name == "rs_venice_loop_640x480_80_spp4_d2_dn0.0_n64"
    assert vo._rs_render_dir(tmp_path, "venice_loop", 80, "fast", 2).name == \
        "rs_venice_loop_640x480_80_spp4_d2_dn0.0_n64_s2"
    calls = []

    def fake_render(world, d, **kw):
        calls.append((Path(d).name, kw["seed"], kw["frames"]))
        raise RuntimeError("not rendered in this test")

    monkeypatch.setattr(rs, "render_scene", fake_render)
    args = argparse.Namespace(settings_sequence=[], rs_sequences="venice_loop", rs_settings="16spp,fast",
                              rs_upstream_runs=1, rs_seeds="0,2", rs_frames=3, cache_dir=str(tmp_path),
                              keep_scratch=False)
    failed = vo._render_settings_table(args, tmp_path, upstream=None)
    assert calls == [("rs_venice_loop_640x480_3_spp16_d2_dnNone", 0, 3), ("rs_venice_loop_640x480_3_spp16_d2_dnNone_s2", 2, 3),
                     ("rs_venice_loop_640x480_3_spp4_d2_dn0.0_n64", 0, 3),
                     ("rs_venice_loop_640x480_3_spp4_d2_dn0.0_n64_s2", 2, 3)]
    assert [(r["setting"], r["seed"], r["backend"]) for r in failed] == [
        ("16spp", 0, "render"), ("16spp", 2, "render"), ("fast", 0, "render"), ("fast", 2, "render")]
    out = capsys.readouterr().out
    assert "render seed(s) [0, 2]" in out and "venice_loop: not compared" in out
    with pytest.raises(SystemExit, match="rs-seeds"):
        vo.main(["--settings-only", "--rs-seeds", "1,x"])


@pytest.mark.parametrize("bad", ["1", "1,1", "0,x", "-2,1", "1,,2", "demo,-1", str(2**31) + ",1"])
def test_demo_seeds_rejects_bad_lists(vo, bad):
    with pytest.raises(SystemExit, match="--demo-seeds"):
        vo._demo_seeds(bad)


def test_demo_seeds_table_renders_each_seed_and_judges_the_spread(vo, tmp_path, monkeypatch, capsys):
    """Each render seed runs the demo's experiment up to its render stage in its own cache folder; the spread line
    judges issue 27's <= 1.3 only when every seed gave the built-in VO a figure."""
    import argparse

    calls = []
    monkeypatch.setattr("bslam.experiment.runner.run",
                        lambda d, **kw: calls.append((d["render"]["seed"], d["output"], kw.get("upto"), d["name"])))

    def fake_table(paths, title, scratch, keep, failed, names=None, collect=None, rounds=1):
        ate = {"demo seed -1": 0.010, "demo seed 1": 0.012, "demo seed 2": 0.014}
        collect.extend({"world": n, "backend": "builtin/default", "ate_m": ate[n]} for n in names)
        collect.extend({"world": n, "backend": "upstream/0", "ate_m": 0.011} for n in names)
        return list(failed)

    monkeypatch.setattr(vo, "_gt_table", fake_table)
    assert vo._demo_seeds("demo,1,2") == vo._demo_seeds("-1,1,2") == [-1, 1, 2]
    args = argparse.Namespace(demo_seeds="demo,1,2", cache_dir=str(tmp_path), keep_scratch=False)
    assert vo._demo_seeds_table(args, tmp_path / "scratch") == []
    assert [c[0] for c in calls] == [-1, 1, 2] and {c[2] for c in calls} == {"render"} and {c[3] for c in calls} == {"demo"}
    assert calls[0][1] == str(tmp_path / "demo_render_seed-1")
    out = capsys.readouterr().out
    assert "built-in VO: ATE over 3 of 3 render seeds 10.0 / 12.0 / 14.0 mm, mean 12.0 mm, spread (max/min) x1.40" in out
    assert "issue 27's <= 1.3 NOT met" in out and "upstream DSO (its keyframes): ATE over 3 of 3" in out

    lines = vo._spread_lines([{"backend": "builtin/default", "ate_m": 0.010}, {"backend": "builtin/default", "ate_m": 0.012},
                              {"backend": "builtin/default", "error": "x"}], 3)
    assert lines == ["built-in VO: ATE over 2 of 3 render seeds 10.0 / 12.0 mm, mean 11.0 mm, spread (max/min) x1.20: "
                     "issue 27's <= 1.3 not judged (1 seed(s) without a figure)"]
    assert vo._spread_lines([{"backend": "builtin/default", "ate_m": 0.010}, {"backend": "builtin/default", "ate_m": 0.0125}],
                            2)[0].endswith("x1.25: issue 27's <= 1.3 met")


def test_demo_only_needs_the_seeds(vo):
    with pytest.raises(SystemExit, match="--demo-only: give the render seeds"):
        vo.main(["--demo-only"])


def test_fps_rounds_alternate_the_backends_and_compare_the_pose_bytes(vo, tmp_path):
    """--fps-rounds N: rounds 2..N run the built-in VO, then upstream DSO, per round; the line gives every round's
    frames/s, their ratio and how many later built-in runs gave the first run's pose bytes."""
    from types import SimpleNamespace

    order = []
    poses = iter([np.zeros((4, 4, 4)), np.ones((4, 4, 4))])  # round 2 the same bytes as round 1, round 3 not

    def run_builtin(seq, preset):
        order.append("builtin")
        return SimpleNamespace(T_vo_cam=next(poses))

    def upstream(seq, preset, mode, work_dir, keep_work):
        order.append("upstream")
        return SimpleNamespace(timings={"dso_wall_s": 2.0})

    rows = [{"world": "w", "backend": "builtin/default", "fps": 10.0}, {"world": "w", "backend": "upstream/0",
                                                                         "fps": 8.0}]
    f = vo._more_rounds("w", [0] * 20, 3, SimpleNamespace(T_vo_cam=np.zeros((4, 4, 4))), rows, upstream, tmp_path,
                        run_builtin)
    assert order == ["builtin", "upstream", "builtin", "upstream"]
    assert f["builtin"][0] == 10.0 and len(f["builtin"]) == 3 and f["upstream"] == [8.0, 10.0, 10.0]
    assert (f["compared"], f["same"]) == (2, 1)
    line = vo._fps_lines([{**f, "builtin": [10.0, 12.0, 9.0]}])[0]
    assert "built-in 10.0 / 12.0 / 9.0, upstream 8.0 / 10.0 / 10.0" in line
    assert "x0.90-1.25 (median x1.20, >= 1 in 2 of 3)" in line and "1 of 2 later round(s) (NOT deterministic)" in line
    assert "not compared" in vo._fps_lines([{"world": "w", "builtin": [1.0], "upstream": [], "compared": 0,
                                              "same": 0}])[0]


def test_fps_rounds_must_be_positive(vo):
    with pytest.raises(SystemExit, match="--fps-rounds must be >= 1"):
        vo.main(["--fps-rounds", "0"])
