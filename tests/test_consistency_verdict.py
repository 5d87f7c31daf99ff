"""The Monte Carlo consistency verdict is valid for what was redrawn.

The chi-square bounds of the runs' average NEES per frame assume that every error the filter models is drawn
afresh in every run. A synthetic VO is redrawn per run (its own generators); a rendered VO is one track, and a
Monte Carlo over GNSS noise alone is conditional on it: it gets no pass/FAIL.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.eval import chi2_summary, nees
from bslam.fusion import FusionCase, FusionInputs, synthetic_vo
from bslam.fusion.montecarlo import fixed_sources, monte_carlo_case, redrawn_sources
from bslam.gnss import GnssConfig
from bslam.trajectory import Trajectory

#: camera looking along world +x, level (CV axes: x right = -y world, y down = -z world, z forward = +x world)
_R_FWD_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _straight(n=1000, fps=25.0, speed=2.0):
    t = np.arange(n) / fps
    p = np.column_stack([speed * t, np.zeros(n), np.full(n, 1.5)])
    return Trajectory(t, geo.make_pose(np.broadcast_to(_R_FWD_X, (n, 3, 3)), p))


def test_consistent_fusion_passes_with_the_vo_redrawn_and_a_frozen_vo_does_not():
    """GNSS x y z (1 m) + VO velocity whose per-frame increments carry white noise (0.02 m, i.e. 0.5 m/s at
    25 fps) that the filter models exactly: with the VO redrawn per run ~95% of the frames lie inside the
    bounds; with one VO track for all 50 runs (what was done for every VO before) under half."""
    gt = _straight()
    walk = 0.02
    vo_kw = dict(scale=1.0, walk_pos_m=walk)
    case = FusionCase("kf", method="paper_kf", gps="xyz", vo="velocity", initialized=True,
                      params={"sv": 3.0, "process_noise": "textbook", "sigma_x0_m": 1e3, "sigma_v0_mps": 1e3,
                              "sigma_vo_velocity": walk * 25.0, "vo_velocity_first": "skip"})
    cfg = GnssConfig(sigma_h_m=1.0, sigma_v_m=1.0)
    redraw = lambda rng: synthetic_vo(gt, rng=rng, **vo_kw)[0]  # noqa: E731
    T_vo, _ = synthetic_vo(gt, rng=np.random.default_rng(1), **vo_kw)
    inputs = FusionInputs(t_s=gt.t_s, T_vo_cam=T_vo, gt=gt)
    fr = {}
    for label, vr in (("redrawn", redraw), ("frozen", None)):
        err, cov = monte_carlo_case(inputs, case, cfg, n_runs=50, seed=11, vo_redraw=vr)
        s = chi2_summary(nees(err, cov)[:, 1:], dof=3)
        fr[label] = s
    assert 0.9 <= fr["redrawn"].frac_frames_inside <= 1.0 and fr["redrawn"].verdict is True
    assert fr["frozen"].frac_frames_inside < 0.6
    assert fixed_sources(case, redrawn_sources(redraw)) == ()
    assert fixed_sources(case, redrawn_sources(None)) == ("vo",)
    assert fixed_sources(case.replace(vo="none"), redrawn_sources(None)) == ()


def _experiment(tmp_path, name, vo, rerun=False):
    from bslam.experiment import experiment_from_dict

    return experiment_from_dict({
        "name": name, "seed": 4, "output": str(tmp_path / name),
        "trajectory": {"source": "straight", "frames": 120, "fps": 25.0, "params": {"speed_mps": 4.0}},
        "vo": vo, "gnss": {"sigma_h_m": 1.0, "sigma_v_m": 1.0},
        "fusion": {"cases": ["gps", "vo-velocity"], "sweep_periods": [], "monte_carlo_runs": 8,
                   "custom": [{"name": "aware", "method": "aware_ekf", "gps": "xyz", "vo": "velocity"}]},
        "logging": {"plots": False, "rerun": rerun, "ellipsoid_every": 40}})


def test_a_frozen_vo_gets_no_pass_or_fail_and_a_redrawn_one_does(tmp_path):
    """A synthetic VO is redrawn per Monte Carlo run: every case gets the verdict. The same VO given as a file
    is one track: the cases using it are labelled conditional (no verdict, no pass/FAIL in the summary or the
    recording's NEES names), the GNSS-only case keeps its verdict."""
    from bslam.experiment import run

    syn = run(_experiment(tmp_path, "syn", {"backend": "synthetic",
                                            "settings": {"scale": 0.5, "walk_pos_m": 0.004}}, rerun=True),
              verbose=False, progress=False)
    ms = json.loads((syn.run_dir / "metrics.json").read_text())
    assert ms["monte_carlo_redrawn"] == ["gnss", "vo"]
    for c in ("gps", "vo-velocity", "aware"):
        assert ms["cases"][c]["consistency"]["test"] == "unconditional"
        assert isinstance(ms["cases"][c]["consistent"], bool)

    frozen = run(_experiment(tmp_path, "file", {"backend": "file", "file": str(syn.run_dir / "vo.tum")}),
                 verbose=False, progress=False)
    mf = json.loads((frozen.run_dir / "metrics.json").read_text())
    assert mf["monte_carlo_redrawn"] == ["gnss"]
    assert isinstance(mf["cases"]["gps"]["consistent"], bool)
    for c in ("vo-velocity", "aware"):
        con = mf["cases"][c]["consistency"]
        assert mf["cases"][c]["consistent"] is None and con["verdict"] is None
        assert con["test"] == "conditional" and con["fixed"] == ["vo"]
        assert not {"verdict", "lower", "upper", "frac_frames_inside"} & set(mf["cases"][c]["monte_carlo"]["nees_xyz"])
        assert np.isfinite(con["conditional_mc_mean_nees"])
    rows = {line.split()[0]: line for line in frozen.summary.splitlines() if line.split()}
    for c in ("vo-velocity", "aware"):
        assert "no test: 1 VO track" in rows[c] and "pass" not in rows[c] and "FAIL" not in rows[c]
    assert ("pass (" in rows["gps"]) or ("FAIL (" in rows["gps"])
    assert "the chi-square bounds do not apply" in frozen.summary


def test_aware_ekf_passes_where_its_model_is_right(tmp_path):
    """experiments/synthetic_consistency.toml (its aware EKF case): a synthetic VO with the aware EKF's error model
    at its default noise figures (white VO velocity noise 0.1 m/s, log-scale random walk 0.001/sqrt(m), unknown
    scale and heading), redrawn per Monte Carlo run: the aware EKF's NEES lies inside the bounds on 95% of the
    1000 frames (with one VO track for all runs, as before, the same filter read FAIL: 73%, conservative)."""
    from pathlib import Path

    from bslam.experiment import experiment_from_dict, run
    from bslam.experiment.config import experiment_to_dict, load_experiment

    toml = Path(__file__).resolve().parents[1] / "experiments" / "synthetic_consistency.toml"
    d = experiment_to_dict(load_experiment(toml))
    d["output"] = str(tmp_path / "run")
    d["fusion"]["custom"] = [c for c in d["fusion"]["custom"] if c["name"] == "aware-ekf"]
    d["logging"]["plots"] = False
    res = run(experiment_from_dict(d, file=str(toml), base_dir=str(toml.parent)), verbose=False, progress=False)
    m = json.loads((res.run_dir / "metrics.json").read_text())
    assert m["monte_carlo_redrawn"] == ["gnss", "vo"] and m["monte_carlo_runs"] == 50
    c = m["cases"]["aware-ekf"]["consistency"]
    assert c["test"] == "unconditional" and c["verdict"] is True and c["frac_frames_inside"] >= 0.9
    assert 2.5 < c["mc_mean_nees"] < 3.5


def test_a_study_judges_consistency_over_its_seeds(tmp_path):
    """A study's seeds are full-pipeline draws: with the synthetic VO and the GNSS both following the seed, each
    case gets the test over the seeds' single runs; a source the seeds share (a fixed GNSS or render seed, a VO
    file) leaves the cases that model it without one."""
    from bslam.experiment import experiment_from_dict
    from bslam.study import run_study, study_from_dict
    from bslam.study.results import _single_run_nees, format_seeds_consistency, redrawn_over_seeds, seeds_consistency

    base = {"trajectory": {"source": "loop", "frames": 150, "fps": 25.0,
                           "params": {"waypoints_xy": [[0, 0], [40, 0], [40, 30], [0, 30]], "speed_mps": 5.0,
                                      "corner_radius_m": 6.0}},
            "vo": {"backend": "synthetic", "settings": {"scale": 0.5, "yaw_deg": 5.0, "walk_pos_m": 0.004}},
            "gnss": {"sigma_h_m": 1.0, "sigma_v_m": 1.0},
            "fusion": {"cases": ["gps"], "sweep_periods": [], "monte_carlo_runs": 0,
                       "custom": [{"name": "aware", "method": "aware_ekf", "gps": "xyz", "vo": "velocity",
                                   "params": {"scale0": "gnss"}}]},
            "logging": {"plots": False, "rerun": False}}
    seeds = [0, 1, 2]
    st = study_from_dict({"name": "seeds", "output": str(tmp_path / "study"), "base": base, "seeds": seeds,
                          "axes": {"gnss.sigma_h_m": [1.0]}})
    res = run_study(st, workers=1, threads=1, verbose=False)
    assert "## Consistency over seeds" in res.table
    rows = {r["case"]: r for r in seeds_consistency(st, tmp_path / "study")}
    for case, axes in (("gps", "xy"), ("aware", "xyz")):
        r = rows[case]
        assert r["redrawn"] == ["gnss", "vo"] and r["test"] == "unconditional" and r["seeds"] == 3
        # the seeds' single runs' per-frame NEES against the bounds of 3 values
        draws = np.stack([_single_run_nees(tmp_path / "study" / "runs" / f"v000_s{s}", case, axes)[1]
                          for s in seeds])
        sm = chi2_summary(draws, dof=len(axes))
        assert r["frac_frames_inside"] == sm.frac_frames_inside and r["verdict"] == sm.verdict
    # what the seeds redraw follows the settings
    def cfg(**over):
        d = json.loads(json.dumps(base))
        for k, v in over.items():
            d[k] = {**d[k], **v}
        return experiment_from_dict(d)

    assert redrawn_over_seeds(cfg()) == ("gnss", "vo")
    assert redrawn_over_seeds(cfg(gnss={"seed": 7})) == ("vo",)
    assert redrawn_over_seeds(cfg(vo={"backend": "file", "file": "vo.tum", "settings": {}})) == ("gnss",)
    cond = {"variant": "v001", "case": "aware", "seeds": 3, "axes": "xyz", "redrawn": ["vo"], "fixed": ["gnss"],
            "test": "conditional", "mean_nees_per_dof": 1.2}
    row = format_seeds_consistency([cond]).splitlines()[-1]
    assert "no test: gnss the same in every seed" in row and "pass" not in row and "FAIL" not in row


@pytest.mark.parametrize("vo", ["velocity", "position", "aligned"])
def test_batched_monte_carlo_with_the_vo_redrawn_equals_per_run_filters(vo):
    """Each batched run uses its own VO draw (and, with a lever arm, that VO's orientation): the paper KF's batch
    and the aware EKF's batch equal per-run filters on that run's GNSS and VO."""
    from bslam.fusion import run_case
    from bslam.fusion.montecarlo import gnss_run_seeds, vo_run_seeds
    from bslam.gnss import simulate_gnss
    from bslam.trajectory import loop

    gt = loop([[0, 0], [40, 0], [40, 30], [0, 30]], corner_radius_m=6.0, speed_mps=5.0, n_frames=150)
    kw = dict(scale=0.5, yaw_deg=3.0, walk_pos_m=0.004, noise_rot_deg=0.2)
    redraw = lambda rng: synthetic_vo(gt, rng=rng, **kw)[0]  # noqa: E731
    inputs = FusionInputs(t_s=gt.t_s, T_vo_cam=redraw(np.random.default_rng(0)), gt=gt)
    cfg = GnssConfig(sigma_h_m=1.0, sigma_v_m=1.0)
    cases = [FusionCase("kf", method="paper_kf", gps="xyz", vo=vo,
                         params={"start": "gnss", "lever_arm_cam": [0.3, -1.2, 0.5]})]
    if vo == "velocity":
        cases.append(FusionCase("aw", method="aware_ekf", gps="xyz", vo="velocity", params={"scale0": "gnss"}))
    for case in cases:
        err, cov = monte_carlo_case(inputs, case, cfg, n_runs=3, seed=5, vo_redraw=redraw)
        for r, (g, h) in enumerate(zip(gnss_run_seeds(5, 3), vo_run_seeds(5, 3))):
            res = run_case(case, inputs.replace(gnss=simulate_gnss(gt, cfg, rng=g), T_vo_cam=redraw(h)))
            np.testing.assert_allclose(err[r], res.position_errors(gt), rtol=0, atol=1e-8)
            np.testing.assert_allclose(cov[r], res.position_covariance, rtol=0, atol=1e-8)
        assert not np.allclose(err[0], err[1])
