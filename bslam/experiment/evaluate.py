"""The evaluation and logging stages of a run: metrics.json, the summary table, plots and run.rrd."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.eval import ate, chi2_summary, format_table, monte_carlo_rmse, nees, rpe
from bslam.experiment.cases import resolve_cases
from bslam.experiment.fusion_io import load_fusion_arrays
from bslam.trajectory import Trajectory

__all__ = ["evaluate_run", "write_run_recording", "summary_tables"]


def _vo_parts(r):
    """(VO trajectory in the VO frame for frames with a pose, Sim(3) alignment VO->world, has_pose)."""
    vo = r.vo()
    gt = r.gt()
    has = vo.has_pose
    if has.sum() < 3:
        return None, None, has
    traj = Trajectory(vo.t_s[has], vo.T_vo_cam[has], name="vo")
    from bslam.eval import fit_alignment

    S = fit_alignment(traj.positions, gt.positions[has], "sim3")
    return traj, S, has


def _vo_metrics(r) -> dict:
    ec = r.cfg.evaluation
    vo = r.vo()
    gt = r.gt()
    traj, _S, has = _vo_parts(r)
    out = {"backend": vo.backend, "n_frames": int(len(vo.t_s)), "frames_with_pose": int(has.sum()),
           "tracked_fraction": vo.tracked_fraction,
           "timings": {k: v for k, v in vo.timings.items() if isinstance(v, (int, float))}}
    if traj is None:
        out["note"] = "fewer than 3 VO poses: no trajectory metrics"
        return out
    from bslam.dso.interface import vo_to_world

    placed = Trajectory(traj.t_s, vo_to_world(traj.T_world_cam, gt.T_world_cam[0]), name="vo_world")
    a = ate(gt, placed, align=ec.vo_align)
    out["ate"] = a.as_dict()
    out["ate_placed_unscaled"] = ate(gt, placed, align="none").as_dict()
    try:
        out["rpe_m"] = rpe(gt, placed, delta=ec.rpe_delta_m, unit="m", scale="sim3").as_dict()
    except Exception as e:  # too short a path for the distance
        out["rpe_m"] = {"note": str(e)}
    try:
        out["rpe_frames"] = rpe(gt, placed, delta=ec.rpe_delta_frames, unit="frames", scale="sim3").as_dict()
    except Exception as e:
        out["rpe_frames"] = {"note": str(e)}
    return out


def _case_metrics(r, name: str, arrs: dict, fusion_metrics: dict, mc_err, mc_nees=None) -> dict:
    ec = r.cfg.evaluation
    gt = r.gt()
    pos = arrs["positions"]
    cov = arrs["position_cov"]
    err = pos - gt.positions
    rm = np.sqrt(np.mean(err * err, axis=0))  # RMSE per axis over all frames
    fused = Trajectory(arrs["t_s"], geo.make_pose(None, pos), name=name)  # positions only
    a = ate(gt, fused, align=ec.fused_align)
    out = {"filter": fusion_metrics, "rmse_m": dict(zip("xyz", map(float, rm))),
           "rmse_xy_m": float(np.hypot(rm[0], rm[1])), "rmse_3d_m": float(np.sqrt(np.sum(rm * rm))),
           "final_error_xy_m": float(np.hypot(err[-1, 0], err[-1, 1])),
           "ate_m": {"align": a.align, **a.trans.as_dict()}}
    ok = np.all(np.isfinite(cov), axis=(1, 2))
    nees_xy = nees(err[ok, :2], cov[ok][:, :2, :2])
    nees_xyz = nees(err[ok], cov[ok])
    out["nees_xy"] = chi2_summary(nees_xy, dof=2).as_dict()
    out["nees_xyz"] = chi2_summary(nees_xyz, dof=3).as_dict()
    out["nis"] = {}
    for sensor, u in arrs["updates"].items():
        acc = u["accepted"].astype(bool)
        if acc.any():
            out["nis"][sensor] = {"n_updates": int(len(acc)), **chi2_summary(u["nis"][acc], dof=int(u["dim"])).as_dict()}
    if mc_err is not None:
        curve = monte_carlo_rmse(mc_err)  # (N,3)
        tot = np.sqrt(np.mean(mc_err * mc_err, axis=(0, 1)))
        out["monte_carlo"] = {"runs": int(mc_err.shape[0]), "rmse_m": dict(zip("xyz", map(float, tot))),
                              "rmse_xy_m": float(np.hypot(tot[0], tot[1])),
                              "final_rmse_m": dict(zip("xyz", map(float, curve[-1])))}
        if mc_nees is not None:
            out["monte_carlo"]["nees_xyz"] = chi2_summary(mc_nees, dof=3).as_dict()
    return out


def summary_tables(metrics: dict) -> str:
    """The run's summary table(s) as text: one row per fusion case, then the GPS period sweep."""
    rows = []
    for name, m in metrics["cases"].items():
        nx = m["nees_xy"]
        mc = m.get("monte_carlo", {})
        rows.append({"case": name, "desc": m.get("description", ""), "rx": m["rmse_m"]["x"], "ry": m["rmse_m"]["y"],
                     "rz": m["rmse_m"]["z"], "rxy": m["rmse_xy_m"],
                     "mc": mc.get("rmse_xy_m"), "fin": m["final_error_xy_m"],
                     "nees": nx["mean"], "ok": nx["inside"]})
    runs = metrics.get("monte_carlo_runs", 0)
    cols = [("case", "case"), ("desc", "measurements"), ("rx", "RMSE x [m]"), ("ry", "RMSE y [m]"),
            ("rz", "RMSE z [m]"), ("rxy", "RMSE xy [m]")]
    if runs:
        cols.append(("mc", f"MC({runs}) RMSE xy [m]"))
    cols += [("fin", "final err xy [m]"), ("nees", "NEES xy (2)"), ("ok", "in 95%")]
    title = f"run {metrics.get('name', '')}: {metrics.get('n_frames', '?')} frames"
    vo = metrics.get("vo", {})
    if "ate" in vo:
        title += (f"; VO ({vo['backend']}): {100 * vo['tracked_fraction']:.0f}% tracked, ATE "
                  f"({vo['ate']['align']}) RMSE {vo['ate']['trans_m']['rmse']:.3f} m")
    elif vo:
        title += f"; VO ({vo.get('backend')}): {vo.get('note', '')}"
    parts = [format_table(rows, cols, title=title)]
    if metrics.get("sweep"):
        srows = []
        for s in metrics["sweep"]:
            src = s.get("mc_rmse_m") or s["rmse_m"]
            srows.append({"p": s["period_frames"], "ps": s["period_s"], "x": src["x"], "y": src["y"], "z": src["z"]})
        label = f"MC({runs}) " if runs else ""
        parts.append(format_table(srows, [("p", "GPS period [frames]"), ("ps", "[s]"), ("x", f"{label}RMSE x [m]"),
                                          ("y", f"{label}RMSE y [m]"), ("z", f"{label}RMSE z [m]")],
                                  title=f"GPS period sweep ({metrics.get('sweep_case', '')})"))
    return "\n\n".join(parts)


def evaluate_run(r):
    """Compute ``metrics``, the summary table and the plots of a run (``r``: the runner's state)."""
    gt = r.gt()
    fdir = r.p["fusion"]
    fsum = json.loads((fdir / "summary.json").read_text())
    mc_path = fdir / "monte_carlo.npz"
    mc = dict(np.load(mc_path)) if mc_path.is_file() else {}
    cases = resolve_cases(r.cfg.fusion)
    metrics = {"name": r.cfg.name, "n_frames": len(gt), "duration_s": gt.duration_s,
               "path_length_m": gt.path_length_m(), "vo": _vo_metrics(r), "cases": {},
               "monte_carlo_runs": fsum["monte_carlo"]["runs"], "sweep": fsum["sweep"],
               "sweep_case": r.cfg.fusion.sweep_case if fsum["sweep"] else None,
               "gnss": {"n_fixes": len(r.fixes())}}
    arrays = {}
    for c in cases:
        arrs = load_fusion_arrays(fdir / c.name)
        arrays[c.name] = arrs
        m = _case_metrics(r, c.name, arrs, fsum["cases"][c.name]["metrics"], mc.get(f"{c.name}__errors"),
                          mc.get(f"{c.name}__nees"))
        m["description"] = c.description or f"gps={c.gps}, vo={c.vo}"
        m["method"] = c.method
        metrics["cases"][c.name] = m
    table = summary_tables(metrics)
    plots = []
    if r.cfg.logging.plots:
        plots = _plots(r, cases, arrays, mc, metrics)
    return metrics, table, plots


def _plots(r, cases, arrays, mc, metrics):
    from bslam.dso.interface import vo_to_world
    from bslam.eval.plots import plot_fusion_case, plot_period_sweep

    gt = r.gt()
    vo = r.vo()  # noqa: F841  (loads and validates the VO result)
    fixes = r.fixes()
    traj, S, has = _vo_parts(r)
    vo_raw = vo_aligned = None
    if traj is not None:
        vo_raw = vo_to_world(traj.T_world_cam, gt.T_world_cam[0])[:, :3, 3]
        vo_aligned = S.apply_points(traj.positions)
    out = []
    for c in cases:
        a = arrays[c.name]
        e = mc.get(f"{c.name}__errors")
        raw = c.vo == "position"
        vxyz = vo_raw if raw else vo_aligned
        vlabel = "VO (placed at first pose, raw scale)" if raw else "VO (Sim(3)-aligned to truth)"
        used = _gps_used(r, c, fixes)
        if e is not None:
            errs, kind, title_err = monte_carlo_rmse(e), "rmse", f"Monte Carlo RMSE over {e.shape[0]} runs"
        else:
            errs, kind, title_err = a["positions"] - gt.positions, "error", "single run"
        desc = metrics["cases"][c.name]["description"]
        out.append(plot_fusion_case(
            r.p["plots"] / f"{c.name}.png", gt_xyz=gt.positions, fused_xyz=a["positions"], errors_xyz=errs,
            gnss_xyz=used, vo_xyz=vxyz, vo_label=vlabel, error_kind=kind,
            title=f"{r.cfg.name} - {c.name}: {desc} ({title_err})", fused_label=f"fused ({c.name})"))
    if metrics.get("sweep"):
        sw = metrics["sweep"]
        per = [s["period_frames"] for s in sw]
        key = "mc_rmse_m" if "mc_rmse_m" in sw[0] else "rmse_m"
        rm = np.array([[s[key][ax] for ax in "xyz"] for s in sw])
        out.append(plot_period_sweep(r.p["plots"] / "gps_period_sweep.png", per, rm, fps=gt.fps,
                                     title=f"{r.cfg.name}: RMSE per axis vs GPS period ({metrics['sweep_case']}"
                                           + (f", {metrics['monte_carlo_runs']} Monte Carlo runs)"
                                              if key == "mc_rmse_m" else ", single run)")))
    return out


def _gps_used(r, case, fixes):
    """The fixes a case uses (every ``gps_period_frames``-th frame's fix)."""
    from bslam.fusion import FusionInputs

    if case.gps == "none":
        return None
    inp = FusionInputs(t_s=r.gt().t_s, gnss=fixes)
    idx = inp.gps_update_index(case.gps_period_frames, case.gps_phase_frames)
    idx = idx[idx >= 0]
    return fixes.enu[idx]


def write_run_recording(r) -> Path:
    """Write ``run.rrd`` from the run folder's files (the logging stage)."""
    from bslam.gnss.geodesy import enu_to_geodetic
    from bslam.viz import FusedTrack, write_recording

    lc = r.cfg.logging
    gt = r.gt()
    fixes = r.fixes()
    cases = resolve_cases(r.cfg.fusion)
    tracks = []
    for c in cases:
        a = load_fusion_arrays(r.p["fusion"] / c.name)
        err = a["positions"] - gt.positions
        ok = np.all(np.isfinite(a["position_cov"]), axis=(1, 2))
        ne = np.full(len(err), np.nan)
        ne[ok] = nees(err[ok], a["position_cov"][ok])
        tracks.append(FusedTrack(c.name, a["t_s"], a["positions"], a["position_cov"], err, ne))
    traj, S, has = _vo_parts(r)
    vo_world = pts = None
    if traj is not None:
        vo_world = Trajectory(traj.t_s, S.apply_poses(traj.T_world_cam), name="vo")
        pv = r.vo().points_vo
        if pv:
            pts = S.apply_points(np.concatenate([np.asarray(v, dtype=np.float64).reshape(-1, 3) for v in pv.values()]))
    camera = frames = None
    if r.render_enabled and r.p["sequence"].is_dir():
        seq = r.sequence()
        camera, frames = seq.camera, seq.frame_paths()
    lat, lon, _h = enu_to_geodetic(fixes.enu, fixes.origin) if len(fixes) else (None, None, None)
    glat, glon, _gh = enu_to_geodetic(gt.positions, fixes.origin)
    return write_recording(
        r.p["rrd"], ground_truth=gt, camera=camera, frame_paths=frames, image_every=lc.image_every,
        image_max_width=lc.image_max_width, gnss_t_s=fixes.t_s, gnss_enu=fixes.enu,
        gnss_latlon=np.c_[lat, lon] if lat is not None else None, gt_latlon=np.c_[glat, glon],
        vo=vo_world, vo_points_world=pts, tracks=tracks, k_sigma=lc.k_sigma, ellipsoid_every=lc.ellipsoid_every,
        recording_id=f"bslam-{r.cfg.name}-{r.hashes.get('fusion', '')[:16]}", recording_name=r.cfg.name,
        application_id="bslam", imu=r.imu())
