"""Study reports (issue 32): interaction plots with seed bands, baseline and deltas, breaking points and their
refinement, the VO placed by GNSS and the gain over GNSS only, provenance and the README block."""

import json
import subprocess
from pathlib import Path

import pytest
from test_study import _study

from bslam.errors import BslamError, ConfigError
from bslam.study import study_from_dict

A, B = "gnss.sigma_h_m", "vo.settings.noise_pos_m"


def _two_axes(tmp_path, seeds=(1, 2, 3), **over):
    return study_from_dict(_study(tmp_path, seeds=list(seeds), axes={A: [0.5, 1.0, 2.0], B: [0.01, 0.05]}, **over))


def _write_run(rd: Path, tracked, ate, ate_gnss, gps_ate, vo_ate):
    rd.mkdir(parents=True)
    (rd / "metrics.json").write_text(json.dumps({
        "vo": {"tracked_fraction": tracked, "restarts": 0, "ate": {"trans_m": {"rmse": ate}},
               "ate_gnss_placed": {"trans_m": {"rmse": ate_gnss}, "placed_fraction": 0.9}},
        "cases": {"gps": {"vo": "none", "gps": "xy", "method": "paper_kf", "rmse_xy_m": gps_ate,
                          "ate_m": {"rmse": gps_ate}},
                  "vo-velocity": {"vo": "velocity", "gps": "xy", "method": "paper_kf", "rmse_xy_m": vo_ate,
                                  "ate_m": {"rmse": vo_ate}}}}))


def _fake(st, out: Path):
    """Only the two axes together break the VO: A >= 2 with B = 0.05 tracks 50 %; seed 3's ATE is an outlier."""
    for v in st.variants:
        a, b = v.values[A], v.values[B]
        broke = a >= 2.0 and b == 0.05
        ate = 1.0 if v.seed == 3 else 0.01
        _write_run(out / "runs" / v.run_id, 0.5 if broke else 1.0, ate, 0.2 * a, 1.0 * a, 0.5 * a)


@pytest.mark.parametrize("over, words", [
    ({"breaking": {"tracked_pct_min": 120}}, ["s.toml", "breaking.tracked_pct_min"]),
    ({"breaking": {"ate_max_m": -1.0}}, ["s.toml", "breaking.ate_max_m"]),
    ({"breaking": {"refine_steps": 1.5}}, ["s.toml", "breaking.refine_steps"]),
    ({"breaking": {"ate_metric": "rmse_xy_m"}}, ["s.toml", "breaking.ate_metric"]),
    ({"breaking": {"refine": 2}}, ["s.toml", "breaking", "refine"]),
    ({"baseline": {A: 3.0}}, ["s.toml", f"baseline.{A}", "0.5"]),
    ({"baseline": {"gnss.sigma_v_m": 1.0}}, ["s.toml", "baseline", "sigma_v_m"]),
    ({"baseline": "v009"}, ["s.toml", "baseline", "v009"]),
])
def test_bad_baseline_or_breaking_names_the_file_and_field(tmp_path, over, words):
    from bslam.experiment.config import to_toml
    from bslam.study import load_study

    p = tmp_path / "s.toml"
    p.write_text(to_toml(_study(tmp_path, axes={A: [0.5, 1.0, 2.0], B: [0.01, 0.05]}, **over)))
    with pytest.raises(ConfigError) as e:
        load_study(p)
    for w in words:
        assert w in str(e.value), str(e.value)


def test_baseline_by_label_value_or_variant():
    assert study_from_dict(_study(Path("/tmp/x"), axes={A: [0.5, 1.0], B: [0.01, 0.05]})).baseline == {A: 0, B: 0}
    st = study_from_dict(_study(Path("/tmp/x"), axes={A: [0.5, 1.0], B: [0.01, 0.05]}, baseline={B: "0.05"}))
    assert st.baseline == {A: 0, B: 1}
    st = study_from_dict(_study(Path("/tmp/x"), axes={A: [0.5, 1.0], B: [0.01, 0.05]}, baseline="v002"))
    assert st.baseline == {A: 1, B: 0}


def test_breaking_point_per_axis_at_the_baseline_and_the_bracket(tmp_path):
    from bslam.study.results import aggregate
    from bslam.study.tables import breaking_points

    st = _two_axes(tmp_path)
    _fake(st, tmp_path / "study")
    rows, _ = aggregate(st, tmp_path / "study")
    pa, pb = breaking_points(st, rows)
    assert pa["axis"] == A and pa["breaks_at"] is None and pa["last_good"] == "2"  # B at its baseline 0.01
    assert pb["breaks_at"] is None
    st2 = _two_axes(tmp_path, baseline={B: 0.05})
    rows, _ = aggregate(st2, tmp_path / "study")
    pa, pb = breaking_points(st2, rows)
    assert pa["breaks_at"] == "2" and pa["last_good"] == "1" and pa["bracket"] == (1.0, 2.0)
    assert "tracked 50 % < 95 %" in dict((lab, why) for lab, _b, why in pa["levels"])["2"]
    # an ATE threshold on the GNSS-placed VO: 0.2 * A > 0.15 m from A = 1
    st3 = _two_axes(tmp_path, breaking={"ate_max_m": 0.15, "ate_metric": "vo_gnss_ate_rmse_m"})
    rows, _ = aggregate(st3, tmp_path / "study")
    pa, _pb = breaking_points(st3, rows)
    assert pa["breaks_at"] == "1" and pa["bracket"] == (0.5, 1.0)


def test_table_has_the_baseline_row_first_deltas_seed_ranges_and_the_gain_over_gnss(tmp_path):
    from bslam.study.results import aggregate, format_markdown, run_metrics

    st = _two_axes(tmp_path, baseline={A: 1.0}, metrics=["vo_tracked_pct", "vo_ate_rmse_m", "vo_gnss_ate_rmse_m",
                                                         "gain_over_gnss"])
    _fake(st, tmp_path / "study")
    m = run_metrics(tmp_path / "study" / "runs" / "v004_s1")
    assert m["gain_over_gnss[gps]"] == 1.0 and m["gain_over_gnss[vo-velocity]"] == pytest.approx(2.0)
    assert m["vo_gnss_ate_rmse_m"] == pytest.approx(0.4) and m["vo_gnss_placed_pct"] == pytest.approx(90.0)
    rows, cols = aggregate(st, tmp_path / "study")
    md = format_markdown(st, rows, cols, {"commit": "0123456789abcdef0123", "dirty": False})
    table = [ln for ln in md.splitlines() if ln.startswith("| v0")]
    assert table[0].startswith("| v002 (baseline) | 1 | 0.01 | 3 | 100 [100, 100] | 0.34 [0.01, 1] | 0.2 [0.2, 0.2] |")
    v5 = next(ln for ln in table if ln.startswith("| v005 "))  # A = 2, B = 0.05: tracking halves
    assert "| 50 [50, 50] (-50) |" in v5 and "| 0.4 [0.4, 0.4] (+0.2) |" in v5
    assert "run at commit 0123456789ab." in md and "## Breaking points" in md


def _capture(monkeypatch):
    import bslam.study.plots as P

    figs = {}

    def save(fig, p, dpi):
        figs[Path(p).name] = [(ax.get_legend() and [t.get_text() for t in ax.get_legend().get_texts()],
                               [(ln.get_label(), list(ln.get_xdata()), list(ln.get_ydata())) for ln in ax.get_lines()],
                               [c.get_paths()[0].vertices[:, 1] for c in ax.collections if c.get_paths()])
                              for ax in fig.axes if ax.get_visible()]
        figs[Path(p).name + ":images"] = [im.get_array().filled(float("nan")) for ax in fig.axes for im in ax.images]
        return Path(p)

    monkeypatch.setattr(P, "_save", save)
    return figs


def test_plots_show_the_interaction_and_bands_only_from_seeds(tmp_path, monkeypatch):
    import numpy as np

    from bslam.study.results import _plots, aggregate

    st = _two_axes(tmp_path)
    _fake(st, tmp_path / "study")
    _rows, cols = aggregate(st, tmp_path / "study")
    figs = _capture(monkeypatch)
    _plots(st, tmp_path / "study", cols)
    [(legend, lines, bands)] = figs["vo_tracked_pct__gnss_sigma_h_m.png"]
    # one line per level of the other axis, not the mean over it (which would read 75 % at A = 2)
    assert {lab: y for lab, _x, y in lines} == {f"{B} = 0.01": [100.0, 100.0, 100.0], f"{B} = 0.05": [100.0, 100.0, 50.0]}
    assert "band: min-max over 3 seeds" in legend
    [(legend, lines, bands)] = figs["vo_ate_rmse_m__gnss_sigma_h_m.png"]
    assert bands and all(np.all(b >= 0.01 - 1e-12) and np.all(b <= 1.0 + 1e-12) for b in bands)  # the seeds' min-max
    [(legend, lines, _b)] = figs["gain_over_gnss__gnss_sigma_h_m.png"]
    assert {lab: y for lab, _x, y in lines} == {"gps": [1.0] * 3, "vo-velocity": [2.0] * 3}
    assert "overview.png" in figs and "facets__vo_tracked_pct.png" in figs
    [Z] = figs["heatmap__vo_tracked_pct.png:images"]  # rows: B's levels, columns: A's
    assert Z.tolist() == [[100.0, 100.0, 100.0], [100.0, 100.0, 50.0]]
    [(legend, lines, _b)] = figs["ate_compared__gnss_sigma_h_m.png"]  # like against like: all absolute
    got = {lab: y for lab, _x, y in lines}
    assert got["VO placed by GNSS alone (causal)"] == pytest.approx([0.1, 0.2, 0.4])
    assert got["fused: gps"] == [0.5, 1.0, 2.0] and got["fused: vo-velocity"] == [0.25, 0.5, 1.0]
    assert got["VO, oracle Sim(3) to the truth (no user has it)"] == pytest.approx([0.34] * 3)
    # one seed: no band, and the legend says so
    one = _two_axes(tmp_path, seeds=(1,))
    figs.clear()
    _plots(one, tmp_path / "study", cols)
    [(legend, _lines, bands)] = figs["vo_ate_rmse_m__gnss_sigma_h_m.png"]
    assert "1 seed: no band" in legend and not bands


def test_readme_block_is_made_by_one_command_from_a_refined_tiny_study(tmp_path):
    """A tiny real study (synthetic VO, no render) with one refinement round: the commit that ran it is recorded;
    `bslam study report DIR --readme` writes the block between the markers and nothing else, regenerates it
    byte for byte, and a changed result changes it (it cannot go stale)."""
    from bslam.cli import main
    from bslam.study import run_refined

    d = _study(tmp_path, seeds=[1], axes={A: [0.5, 8.0]},
               breaking={"ate_metric": "vo_gnss_ate_rmse_m", "ate_max_m": 1.0, "refine_steps": 1},
               metrics=["vo_tracked_pct", "vo_ate_rmse_m", "vo_gnss_ate_rmse_m", "rmse_xy_m", "gain_over_gnss", "vo_s"])
    res = run_refined(d, workers=1, verbose=False)
    out = res.out_dir
    assert [r[A] for r in res.rows] == ["0.5", "8", "4.25"]  # the refinement bisected between 0.5 and 8
    gnss = [r["vo_gnss_ate_rmse_m_mean"] for r in res.rows]
    assert gnss[0] < 1.0 < gnss[2] < gnss[1]
    prov = json.loads((out / "provenance.json").read_text())
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parents[1], capture_output=True,
                          text=True).stdout.strip()
    assert prov["commit"] == (head or None) and prov["refined"] == [{A: 4.25}]
    readme = tmp_path / "README.md"
    before, after = "# A project\n\nintro\n\n<!-- bslam-study:t -->\n", "<!-- /bslam-study:t -->\n\nthe end\n"
    readme.write_text(before + "an old table\n" + after)
    assert main(["study", "report", str(out), "--readme", str(readme)]) == 0
    first = readme.read_text()
    assert first.startswith(before) and first.endswith(after) and "an old table" not in first
    block = first[len(before):-len(after)]
    assert f"commit {head[:12]}" in block and "| v002 | 4.25 | 1 |" in block and "vo_s" not in block
    assert "![t: " in block and (tmp_path / "docs" / "t.png").is_file()
    md = (out / "study.md").read_text()
    assert main(["study", "report", str(out), "--readme", str(readme)]) == 0
    assert readme.read_text() == first and (out / "study.md").read_text() == md  # regenerated identically
    m = json.loads((out / "runs" / "v001_s1" / "metrics.json").read_text())
    m["vo"]["tracked_fraction"] = 0.5
    (out / "runs" / "v001_s1" / "metrics.json").write_text(json.dumps(m))
    assert main(["study", "report", str(out), "--readme", str(readme)]) == 0
    assert readme.read_text() != first and "| v001 | 8 | 1 | 50 (-50) |" in readme.read_text()
    readme.write_text("no markers\n")
    with pytest.raises(BslamError, match="README.md.*bslam-study:t"):
        from bslam.study import report

        report(out, readme=readme)
    assert readme.read_text() == "no markers\n"


def test_report_of_a_folder_without_provenance_says_so(tmp_path):
    from bslam.study import report

    with pytest.raises(BslamError, match="provenance.json"):
        report(tmp_path)


def test_a_refinement_level_is_one_variant_per_seed_at_the_baseline(tmp_path):
    from bslam.study.config import add_refined_variant, refine_step
    from bslam.study.results import aggregate

    st = _two_axes(tmp_path, seeds=(1, 2), baseline={B: 0.05})
    _fake(st, tmp_path / "study")
    rows, _ = aggregate(st, tmp_path / "study")
    new = refine_step(st, rows)
    assert [(v.run_id, v.values, v.data["gnss"]["sigma_h_m"], v.data["vo"]["settings"]["noise_pos_m"]) for v in new] == [
        ("v006_s1", {A: 1.5, B: 0.05}, 1.5, 0.05), ("v006_s2", {A: 1.5, B: 0.05}, 1.5, 0.05)]
    assert add_refined_variant(st, A, 1.5) == []  # there already
    with pytest.raises(ConfigError, match="numeric"):
        st2 = study_from_dict(_study(tmp_path, axes={"m": {"keys": [A, "gnss.sigma_v_m"], "values": [[1.0, 1.0]]}}))
        add_refined_variant(st2, "m", [2.0, 2.0])


def test_zip_studies_break_along_the_zipped_levels_and_refuse_refinement(tmp_path):
    from bslam.study.results import aggregate
    from bslam.study.tables import breaking_points

    st = study_from_dict(_study(tmp_path, combine="zip", axes={A: [0.5, 1.0, 2.0], "gnss.sigma_v_m": [1.0, 2.0, 3.0]}))
    for v in st.variants:
        _write_run(tmp_path / "study" / "runs" / v.run_id, 0.5 if v.values[A] >= 1.0 else 1.0, 0.01, 0.1, 1.0, 0.5)
    rows, cols = aggregate(st, tmp_path / "study")
    pa, pv = breaking_points(st, rows)
    assert pa["breaks_at"] == "1" and pa["last_good"] == "0.5" and pv["breaks_at"] == "2"
    from bslam.study.results import _plots

    names = {p.name for p in _plots(st, tmp_path / "study", cols)}
    assert "vo_tracked_pct__gnss_sigma_h_m.png" in names and not any(n.startswith("facets__") for n in names)
    with pytest.raises(ConfigError, match="refine_steps.*zip"):
        study_from_dict(_study(tmp_path, combine="zip", axes={A: [0.5, 1.0]}, breaking={"refine_steps": 1}))


def test_a_study_that_json_cannot_record_is_refused_before_any_run(tmp_path):
    import datetime

    with pytest.raises(ConfigError, match="s.toml.*recorded"):
        study_from_dict(_study(tmp_path, axes={"gnss.notes": [datetime.date(2020, 1, 1)]}), file="s.toml")


def test_report_keeps_the_axis_order_and_refuses_runs_it_would_mislabel(tmp_path):
    """Axes not in alphabetical order (the variants are numbered in the study file's order): the report rebuilt
    from the folder labels every row with the levels its run had (provenance.json keeps the order; it sorted
    the keys before, so the rebuilt product numbered the variants otherwise and v001's row got v002's levels);
    a study.json that disagrees with the rebuilt variants is refused, naming the run."""
    from bslam.study import report, run_study

    d = _study(tmp_path, seeds=[1], axes={B: [0.01, 0.05], A: [0.5, 8.0]}, metrics=["vo_tracked_pct"])
    res = run_study(d, workers=1, verbose=False)
    out = res.out_dir
    ran = {r["variant"]: (r[B], r[A]) for r in res.rows}
    report(out)
    rows = [ln.split("|") for ln in (out / "study.md").read_text().splitlines() if ln.startswith("| v00")]
    header = next(ln for ln in (out / "study.md").read_text().splitlines() if ln.startswith("| variant"))
    cols = [c.strip() for c in header.split("|")]
    got = {r[1].strip().split()[0]: (r[cols.index(B)].strip(), r[cols.index(A)].strip()) for r in rows}
    assert got == ran and got["v001"] == ("0.01", "8")
    sj = json.loads((out / "study.json").read_text())
    sj["runs"][1]["values"], sj["runs"][2]["values"] = sj["runs"][2]["values"], sj["runs"][1]["values"]
    (out / "study.json").write_text(json.dumps(sj))
    with pytest.raises(BslamError, match="study.json: runs: v001_s1 ran with"):
        report(out)


def test_report_rebuilds_an_only_if_env_axis_as_it_ran_whatever_the_environment(tmp_path, monkeypatch):
    """An axis level kept by ``only_if_env`` when the study ran stays in the rebuilt study when the variable is
    unset at report time (the definition records the axes as resolved, not the environment's say)."""
    from bslam.study import report, run_study

    monkeypatch.setenv("BSLAM_TEST_EXTRA_LEVEL", "1")
    d = _study(tmp_path, seeds=[1], axes={A: {"values": [0.5, 2.0, 8.0], "only_if_env": ["", "", "BSLAM_TEST_EXTRA_LEVEL"]}},
               metrics=["vo_tracked_pct"])
    res = run_study(d, workers=1, verbose=False)
    assert len(res.rows) == 3
    monkeypatch.delenv("BSLAM_TEST_EXTRA_LEVEL")
    report(res.out_dir)  # before: the rebuilt study had 2 variants, and the report left v002 out
    md = (res.out_dir / "study.md").read_text()
    assert "| v002 | 8 |" in md
