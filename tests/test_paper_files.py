"""The authors' per-frame files: reader, ``bslam paper reproduce`` and the paper conventions (issue 16).

The tests write small files in the authors' format themselves: a Kalman filter run by an independent
numpy implementation of the authors' loop (below, not bslam's filter), written with 6 decimals under
file names in the authors' pattern. No file of the authors is used.
"""

import json
import math

import numpy as np
import pytest

from bslam.cli import main
from bslam.errors import BslamError, ConfigError, FileFormatError
from bslam.fusion import FusionCase, FusionInputs, run_case
from bslam.fusion.paper_files import (
    first_rows_norm_rmse,
    parse_paper_file_name,
    read_paper_file,
    reproduce_paper_file,
    reproduce_paper_files,
)
from bslam.geometry import make_pose
from bslam.trajectory import Trajectory, read_tum, write_tum

FPS = 25.0
SIG = "[1.0, 1.0]_[5.0, 5.0, 5.0]_0.02_0.4_0.2_0.2"


# ----------------------------------------------------------------------------- an independent reference

def authors_loop(gps_xy, dso, x0, period, dso_as, *, use_gps=True, joseph=False, sg=1.0, sd=5.0, sx0=0.02,
                 sv0=0.4, sv=0.2, fps=FPS):
    """The authors' filter as described: start at x0 (velocity 0), no update on row 0; per later row predict,
    GPS x, y at rows k % period == 0, then DSO position or velocity (rows' difference * fps);
    P = (I-KH) P (I-KH)^T (+ K R K^T with ``joseph``). State (x, vx, y, vy, z, vz)."""
    T = 1.0 / fps
    F = np.kron(np.eye(3), [[1.0, T], [0.0, 1.0]])
    d1, d2 = sv * T, sv * T**2 / 2
    Q = np.kron(np.eye(3), [[sv * T**3 / 3 + d1, d2], [d2, d1]])
    x = np.array([x0[0], 0.0, x0[1], 0.0, x0[2], 0.0])
    P = np.diag([sx0**2, sv0**2] * 3)
    out = [x[[0, 2, 4]].copy()]

    def update(x, P, z, rows, sigma):
        H = np.zeros((len(rows), 6))
        H[np.arange(len(rows)), rows] = 1.0
        R = sigma**2 * np.eye(len(rows))
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        x = x + K @ (z - H @ x)
        A = np.eye(6) - K @ H
        P = A @ P @ A.T + (K @ R @ K.T if joseph else 0.0)
        return x, P

    for k in range(1, len(dso)):
        x, P = F @ x, F @ P @ F.T + Q
        if use_gps and k % period == 0:
            x, P = update(x, P, gps_xy[k], [0, 2], sg)
        if dso_as == "position":
            x, P = update(x, P, dso[k], [0, 2, 4], sd)
        elif dso_as == "velocity":
            x, P = update(x, P, (dso[k] - dso[k - 1]) * fps, [1, 3, 5], sd)
        out.append(x[[0, 2, 4]].copy())
    return np.array(out)


def write_authors_file(path, frame0, gt, gps_xy, dso, kf):
    """Write the authors' format: summary line, then rows of 6-decimal numbers (20 columns: frame, gt, gps,
    dso, kf, gps-gt xy, dso-gt xyz, kf-gt xyz). The summary's last 4 numbers (a quantity bslam does not
    read) are written as 0."""
    n = len(gt)
    e_gps, e_dso, e_kf = gps_xy - gt[:, :2], dso - gt, kf - gt
    g = [np.linalg.norm(e_gps[j]) / math.sqrt(n) for j in range(2)]
    s_dso = list(first_rows_norm_rmse(e_dso))
    s_kf = list(first_rows_norm_rmse(e_kf))
    summary = g + [math.hypot(*g)] + s_dso + [float(np.linalg.norm(s_dso))] + s_kf + [float(np.linalg.norm(s_kf))]
    summary += [0.0] * 4
    rows = np.c_[np.arange(frame0, frame0 + n), gt, gps_xy, dso, kf, e_gps, e_dso, e_kf]
    lines = [" ".join(f"{v:.6f}" for v in summary)]
    lines += [f"{int(r[0])} " + " ".join(f"{v:.6f}" for v in r[1:]) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return np.array(summary)


def scene(n=110, seed=0):
    """Ground truth on a loop (z constant, not 0), noisy GPS, a drifting world-placed DSO and a raw one."""
    rng = np.random.default_rng(seed)
    a = np.linspace(0.0, 1.6 * np.pi, n)
    gt = np.c_[30.0 + 12.0 * np.cos(a), -8.0 + 9.0 * np.sin(a), np.full(n, -1.7)]
    gps = gt[:, :2] + rng.normal(0.0, 1.0, (n, 2))
    drift = np.cumsum(rng.normal(0.0, 0.02, (n, 3)), axis=0)
    dso_world = gt + drift
    dso_raw = 0.1 * (gt - gt[0]) + 0.01 * drift
    return gt, gps, dso_world, dso_raw


# name, frame0, kind of DSO columns, reference-loop arguments
CASES = {
    "gps": ("Blender_GPS_Test Loop 1m Only GPS Updates, every 10th frame, initialized_{x0}_{y0}_{z0}_10_" + SIG,
            "world", dict(period=10, dso_as="none")),
    "dso": ("Blender_DSO_Test Loop 1m Only DSO updates_0.0_0.0_0.0_1_" + SIG, "world",
            dict(period=1, dso_as="position", use_gps=False)),
    "velocity": ("Blender_GPS+DSO_Test Loop 1m GPS Velocity raw_0.0_0.0_0.0_1_" + SIG, "raw",
                 dict(period=1, dso_as="velocity")),
    "lcv": ("Blender_GPS+DSO_Linear Constant Velocity 1m GPS Position Manually scaled_0.0_0.0_0.0_10_" + SIG,
            "world", dict(period=10, dso_as="position")),
}


@pytest.fixture(scope="module")
def authors_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("authors")
    gt, gps, dso_w, dso_r = scene()
    made = {}
    for key, (pattern, dso_kind, kw) in CASES.items():
        x0 = gt[0] if "initialized" in pattern else np.zeros(3)
        name = pattern.format(x0=f"{x0[0]:.5g}", y0=f"{x0[1]:.5g}", z0=f"{x0[2]:.5g}") + ".txt"
        x0 = np.array([float(f"{v:.5g}") for v in x0])
        dso = dso_w if dso_kind == "world" else dso_r
        kf = authors_loop(gps, dso, x0, **kw)
        kf_j = authors_loop(gps, dso, x0, joseph=True, **kw)
        summary = write_authors_file(d / name, 8, gt, gps, dso, kf)
        made[key] = dict(name=name, kf=kf, kf_joseph=kf_j, summary=summary)
    return d, gt, made


def _rmse(e):
    return np.sqrt(np.mean(e * e, axis=0))


# ----------------------------------------------------------------------------- names and reader

def test_file_names_give_case_and_parameters(authors_dir):
    d, gt, made = authors_dir
    n = parse_paper_file_name(d / made["gps"]["name"])
    assert (n.kind, n.vo_mode, n.uses_gps, n.gps_period_frames) == ("GPS", "none", True, 10)
    np.testing.assert_allclose(n.x0_m, gt[0], atol=1e-3)
    assert n.words == "Test Loop 1m Only GPS Updates, every 10th frame, initialized"
    assert (n.sigma_gps_m, n.sigma_dso, n.sigma_x0_m, n.sigma_v0_mps, n.sv, n.extra) == (
        (1.0, 1.0), (5.0, 5.0, 5.0), 0.02, 0.4, 0.2, (0.2,))
    assert parse_paper_file_name(made["dso"]["name"]).vo_mode == "position"
    assert not parse_paper_file_name(made["dso"]["name"]).uses_gps
    assert parse_paper_file_name(made["velocity"]["name"]).vo_mode == "velocity"
    # the scene "Linear Constant Velocity" is not the velocity mode
    assert parse_paper_file_name(made["lcv"]["name"]).vo_mode == "position"
    assert parse_paper_file_name("Blender_GPS+DSO_Venice Loop 1m GPS Position raw_-992.412_362.021_0.0_50_"
                                 + SIG + ".txt").x0_m == (-992.412, 362.021, 0.0)


@pytest.mark.parametrize("name, field", [
    ("Blender_IMU_Test_0.0_0.0_0.0_1_" + SIG + ".txt", "prefix"),
    ("Blender_GPS_Test_0.0_0.0_1_" + SIG + ".txt", "parameters"),
    ("Blender_GPS_Test_0.0_0.0_0.0_1_[1.0, x]_[5.0, 5.0, 5.0]_0.02_0.4_0.2_0.2.txt", "sigma gps"),
    ("Blender_GPS_Test_0.0_0.0_0.0_1_[1.0, 2.0]_[5.0, 5.0, 5.0]_0.02_0.4_0.2_0.2.txt", "differ"),
    ("Blender_GPS_Test_0.0_0.0_0.0_1_[1.0, 1.0]_[5.0, 5.0, 5.0]_0.0_0.4_0.2_0.2.txt", "sigma x0"),
])
def test_bad_file_names_name_file_and_field(name, field):
    with pytest.raises(FileFormatError, match=field) as ei:
        parse_paper_file_name(name)
    assert name in str(ei.value)


def test_reader_reads_columns_and_refuses_bad_lines(authors_dir, tmp_path):
    d, gt, made = authors_dir
    src = d / made["velocity"]["name"]
    pf = read_paper_file(src)
    assert len(pf) == len(gt) and pf.frame[0] == 8 and np.all(np.diff(pf.frame) == 1)
    np.testing.assert_allclose(pf.gt_xyz, gt, atol=5e-7)
    np.testing.assert_allclose(pf.kf_xyz, made["velocity"]["kf"], atol=5e-7)
    np.testing.assert_allclose(pf.stored_rmse, made["velocity"]["summary"][7:10], atol=5e-7)
    lines = src.read_text().splitlines()

    def broken(i, new, name=made["velocity"]["name"]):
        bad = tmp_path / name
        ls = list(lines)
        ls[i] = new
        bad.write_text("\n".join(ls) + "\n")
        return bad

    cases = [
        (4, lines[4] + " 1.0", ":5: .*columns"),  # one number too many
        (6, lines[6].replace(lines[6].split()[3], "abc", 1), ":7: column 3.*not a number"),
        (0, " ".join(lines[0].split()[:14]), ":1: .*15 numbers"),
        (3, "99 " + lines[3].split(" ", 1)[1], ":4: column 0 \\(frame\\)"),
        (5, lines[5].replace(lines[5].split()[2], "nan", 1), ":6: .*not finite"),
    ]
    for i, new, pattern in cases:
        with pytest.raises(FileFormatError, match=pattern) as ei:
            read_paper_file(broken(i, new))
        assert made["velocity"]["name"] in str(ei.value)


# ----------------------------------------------------------------------------- reproduction

def test_reproduce_matches_the_stored_run_and_reports_correct_rmse(authors_dir):
    d, gt, made = authors_dir
    for key, m in made.items():
        rep = reproduce_paper_file(read_paper_file(d / m["name"]))
        assert rep.ok and rep.max_diff_m < 1e-5, key
        np.testing.assert_allclose(rep.rmse_paper_m, _rmse(m["kf"] - gt), atol=1e-5)
        np.testing.assert_allclose(rep.rmse_joseph_m, _rmse(m["kf_joseph"] - gt), atol=1e-5)
        np.testing.assert_allclose(rep.joseph.positions_world, m["kf_joseph"], atol=1e-5)
        np.testing.assert_allclose(rep.stored_rmse, m["summary"][7:10], atol=1e-6)
        assert rep.stored_is_first_rows
        # the estimate at the first row is x0: no update there
        np.testing.assert_allclose(rep.paper.positions_world[0], read_paper_file(d / m["name"]).name.x0_m)
    # the stored value is not the run's RMSE, and the Joseph update changes the estimate
    rep = reproduce_paper_file(read_paper_file(d / made["velocity"]["name"]))
    assert np.max(np.abs(rep.stored_rmse - rep.rmse_paper_m)) > 0.1
    assert np.max(np.abs(rep.paper.positions_world - rep.joseph.positions_world)) > 1e-3


def test_cli_reproduce_writes_table_plots_and_exit_status(authors_dir, tmp_path, capsys):
    d, gt, made = authors_dir
    out = tmp_path / "out"
    assert main(["paper", "reproduce", str(d), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "4 file(s); 0 differ" in text
    import csv

    rows = list(csv.DictReader((out / "paper_table.csv").open()))
    assert len(rows) == 4
    by_file = {r["file"]: r for r in rows}
    for m in made.values():
        r = by_file[m["name"]]
        assert r["ok"] == "1" and float(r["max_diff_m"]) < 1e-5
        rm = _rmse(m["kf"] - gt)
        assert [float(r[f"rmse_{a}_m"]) for a in "xyz"] == pytest.approx(rm, abs=1e-5)
        assert [float(r[f"stored_{a}"]) for a in "xyz"] == pytest.approx(m["summary"][7:10], abs=1e-6)
        rj = _rmse(m["kf_joseph"] - gt)
        assert [float(r[f"joseph_rmse_{a}_m"]) for a in "xyz"] == pytest.approx(rj, abs=1e-5)
    assert by_file[made["velocity"]["name"]]["vo"] == "velocity" and by_file[made["lcv"]["name"]]["vo"] == "position"
    md = (out / "paper_table.md").read_text().splitlines()
    assert md[0].startswith("| case | kind | dso_as |") and len(md) == 2 + 4
    folders = sorted(p for p in out.iterdir() if p.is_dir())
    assert len(folders) == 4
    for f in folders:
        summ = json.loads((f / "summary.json").read_text())
        m = next(v for v in made.values() if v["name"] == summ["file"])
        est = read_tum(f / "estimate_paper.tum")
        np.testing.assert_allclose(est.positions, m["kf"], atol=1e-5)
        np.testing.assert_allclose(est.t_s, np.arange(8, 8 + len(gt)) / FPS)
        assert (f / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # unchanged files are not run again
    assert main(["paper", "reproduce", str(d), "--out", str(out), "--no-plots"]) == 0
    assert capsys.readouterr().out.count("(done before)") == 4
    # one stored estimate off by 1 mm: that file differs, exit status 1
    bad_dir = tmp_path / "bad"
    bad_dir.mkdir()
    name = made["lcv"]["name"]
    lines = (d / name).read_text().splitlines()
    parts = lines[30].split()
    parts[9] = f"{float(parts[9]) + 1e-3:.6f}"
    lines[30] = " ".join(parts)
    (bad_dir / name).write_text("\n".join(lines) + "\n")
    assert main(["paper", "reproduce", str(bad_dir / name), "--out", str(tmp_path / "out_bad"), "--no-plots"]) == 1
    row = next(csv.DictReader((tmp_path / "out_bad" / "paper_table.csv").open()))
    assert row["ok"] == "0" and float(row["max_diff_m"]) == pytest.approx(1e-3, abs=2e-6)
    assert "1 differ" in capsys.readouterr().out
    # a file that does not fit: exit status 2, the message names it
    (bad_dir / "notes.txt").write_text("hello\n")
    assert main(["paper", "reproduce", str(bad_dir), "--out", str(tmp_path / "out_bad2")]) == 2
    assert "notes.txt" in capsys.readouterr().err


# ----------------------------------------------------------------------------- the conventions elsewhere

def _poses(p, R=None):
    return make_pose(np.broadcast_to(np.eye(3) if R is None else R, (len(p), 3, 3)), p)


def test_paper_conventions_in_the_paper_kf(authors_dir):
    _, gt, _ = authors_dir
    _, gps, dso_w, _ = scene()
    t = np.arange(len(gt)) / FPS
    from scipy.spatial.transform import Rotation

    R0 = Rotation.from_euler("z", 40, degrees=True).as_matrix()
    inputs = FusionInputs(t_s=t, T_vo_cam=_poses(dso_w), gt=Trajectory(t, _poses(gt, R0)))
    x0 = (1.0, -2.0, 0.5)
    case = FusionCase("p", gps="none", vo="position", params={"conventions": "paper", "x0_m": x0, "update": "paper"})
    res = run_case(case, inputs)
    np.testing.assert_allclose(res.positions_world, authors_loop(None, dso_w, x0, 1, "position", use_gps=False),
                               atol=1e-9)
    assert res.updates["vo_position"].frame[0] == 1
    np.testing.assert_allclose(res.velocities_world[0], 0.0)
    # bslam's conventions: update at frame 0 and VO placed by the first ground-truth camera
    res_b = run_case(case.replace(params={"conventions": "bslam"}), inputs)
    assert res_b.updates["vo_position"].frame[0] == 0
    placed = dso_w @ R0.T + gt[0]
    res_bw = run_case(case.replace(params={"vo_frame": "first-camera", "update_at_first_frame": False}), inputs)
    ref = authors_loop(None, placed, x0, 1, "position", use_gps=False)
    np.testing.assert_allclose(res_bw.positions_world, ref, atol=1e-9)
    assert not np.allclose(res_bw.positions_world, res.positions_world, atol=1e-3)
    # the batch KF (Monte Carlo engine) follows the same conventions
    res_np = run_case(case.replace(method="paper_kf_numpy"), inputs)
    np.testing.assert_allclose(res_np.positions_world, res.positions_world, atol=1e-9)
    with pytest.raises(ConfigError, match="x0_m"):
        run_case(case.replace(initialized=True), inputs)
    with pytest.raises(ConfigError, match="conventions"):
        run_case(case.replace(params={"conventions": "authors"}), inputs)
    with pytest.raises(ConfigError, match="x0_m"):
        run_case(case.replace(params={"x0_m": [1.0, 2.0]}), inputs)


def test_fuse_cli_paper_conventions_reproduce_the_authors_loop(authors_dir, tmp_path, capsys):
    _, gt, _ = authors_dir
    _, gps, dso_w, dso_r = scene()
    t = np.arange(len(gt)) / FPS
    write_tum(tmp_path / "gt.tum", Trajectory(t, _poses(gt)))
    write_tum(tmp_path / "vo.tum", Trajectory(t, _poses(dso_r)))
    out = tmp_path / "fused"
    args = ["fuse", "--gt", str(tmp_path / "gt.tum"), "--vo", str(tmp_path / "vo.tum"), "--case", "vo-velocity",
            "--no-gps", "--conventions", "paper", "--x0", "1", "2", "3", "--sigma-x0", "0.05", "--sigma-v0", "0.3",
            "--vo-frame", "world", "--vo-velocity-first", "skip", "--update", "paper", "--out", str(out)]
    assert main(args) == 0
    est = read_tum(out / "estimate.tum")
    ref = authors_loop(None, dso_r, (1, 2, 3), 1, "velocity", use_gps=False, sx0=0.05, sv0=0.3)
    np.testing.assert_allclose(est.positions, ref, atol=1e-8)
    m = json.loads((out / "metrics.json").read_text())
    assert m["case_config"]["gps"] == "none" and m["case_config"]["params"]["conventions"] == "paper"
    capsys.readouterr()
    assert main(args[:5] + ["--case", "gps", "--out", str(out)]) == 2
    assert "--no-gps" in capsys.readouterr().err


def test_experiment_fusion_params_take_the_paper_conventions():
    from bslam.experiment.cases import resolve_cases
    from bslam.experiment.config import FusionConfig

    cases = resolve_cases(FusionConfig(cases=["gps", "vo-velocity"], sweep_periods=[],
                                       params={"conventions": "paper", "x0_m": [1.0, 2.0, 0.0]}))
    _, gps, _, dso_r = scene(n=40)
    t = np.arange(40) / FPS
    from bslam.gnss.fixes import GnssFixes

    inputs = FusionInputs(t_s=t, gnss=GnssFixes(t_s=t, enu=np.c_[gps, np.zeros(40)], cov=np.tile(np.eye(3), (40, 1, 1))),
                          T_vo_cam=_poses(dso_r), gt=Trajectory(t, _poses(np.c_[gps, np.zeros(40)])))
    for c in cases:
        res = run_case(c, inputs)
        np.testing.assert_allclose(res.positions_world[0], [1.0, 2.0, 0.0])
        assert all(log.frame[0] >= 1 for log in res.updates.values())


def test_a_stray_file_among_good_ones_stops_before_anything_is_written(authors_dir, tmp_path):
    d, _, made = authors_dir
    folder = tmp_path / "files"
    folder.mkdir()
    for key in ("gps", "dso"):
        (folder / made[key]["name"]).write_bytes((d / made[key]["name"]).read_bytes())
    (folder / "zz_notes.txt").write_text("my notes, not an authors' file\n")  # sorted after the good ones
    with pytest.raises(BslamError, match="zz_notes"):
        reproduce_paper_files(folder, tmp_path / "out", plots=False)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
