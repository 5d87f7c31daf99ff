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
    """Per-segment views of the VO for metrics, plots and the recording.

    Returns ``(segments, aligned (N,4,4), placed (N,4,4), has_pose (N,), sims)``: the VO's tracking segments
    placed causally (:func:`bslam.dso.interface.place_segments`, raw scale), every frame's pose with
    each segment Sim(3)-aligned to the ground truth on its own (NaN where no pose or a segment has
    fewer than 3 poses), the causally placed poses (NaN where no pose) and ``{segment: Sim(3) alignment}``.
    """
    from bslam.dso.interface import place_segments
    from bslam.eval import fit_alignment

    vo = r.vo()
    gt = r.gt()
    has = vo.has_pose
    n = len(vo.t_s)
    aligned = np.full((n, 4, 4), np.nan)
    placed = np.full((n, 4, 4), np.nan)
    sims = {}
    if not has.any():
        return [], aligned, placed, has, sims
    segs = place_segments(vo, gt, origin_pose="identity")
    for sg in segs:
        f = sg.frames
        placed[f] = sg.world_from_vo.apply_poses(vo.T_vo_cam[f])
        if len(f) >= 3:
            S = fit_alignment(vo.T_vo_cam[f, :3, 3], gt.positions[f], "sim3")
            aligned[f] = S.apply_poses(vo.T_vo_cam[f])
            sims[int(sg.id)] = S
    return segs, aligned, placed, has, sims


def _segment_metrics(ec, gt, traj) -> dict:
    a = ate(gt, traj, align=ec.vo_align)
    out = {"ate": a.as_dict()}
    try:
        out["rpe_m"] = rpe(gt, traj, delta=ec.rpe_delta_m, unit="m", scale="sim3").as_dict()
    except Exception as e:  # too short a path for the distance
        out["rpe_m"] = {"note": str(e)}
    try:
        out["rpe_frames"] = rpe(gt, traj, delta=ec.rpe_delta_frames, unit="frames", scale="sim3").as_dict()
    except Exception as e:
        out["rpe_frames"] = {"note": str(e)}
    return out, a


def _vo_metrics(r) -> dict:
    """The VO's metrics: per tracking segment (each aligned on its own) and overall.

    Overall: frames covered by a pose, restarts, the share of frames tracked, and the ATE over all
    covered frames with every segment aligned on its own (``evaluation.vo_align``); ``ate_placed_unscaled``
    is the ATE of the causally placed VO (first segment at the first pose, later ones chained, raw scale).
    """
    from bslam.eval import error_stats

    ec = r.cfg.evaluation
    vo = r.vo()
    gt = r.gt()
    segs, _aligned, placed, has, _sims = _vo_parts(r)
    out = {"backend": vo.backend, "n_frames": int(len(vo.t_s)), "frames_with_pose": int(has.sum()),
           "frames_covered": int(has.sum()), "covered_fraction": float(np.mean(has)) if len(has) else 0.0,
           "tracked_fraction": vo.tracked_fraction, "segments": len(segs), "restarts": max(len(segs) - 1, 0),
           "timings": {k: v for k, v in vo.timings.items() if isinstance(v, (int, float))}}
    if has.sum() < 3:
        out["note"] = "fewer than 3 VO poses: no trajectory metrics"
        return out
    per, errs, rots = [], [], []
    for sg in segs:
        f = sg.frames
        row = {"segment": sg.id, "first_frame": sg.first_frame, "last_frame": sg.last_frame, "frames": int(len(f)),
               "placement": sg.source}
        if len(f) < 3:
            row["note"] = "fewer than 3 poses: no metrics"
        else:
            m, a = _segment_metrics(ec, gt, Trajectory(vo.t_s[f], vo.T_vo_cam[f], name=f"vo_segment_{sg.id}"))
            row.update(m)
            errs.append(a.trans_error)
            rots.append(a.rot_error_deg)
        per.append(row)
    out["per_segment"] = per
    if len(errs) == 1:  # one segment: its ATE (with its alignment) is the VO's
        out["ate"] = {**next(p["ate"] for p in per if "ate" in p), "aligned": "each segment on its own"}
        out["rpe_m"], out["rpe_frames"] = (next(p[k] for p in per if "ate" in p) for k in ("rpe_m", "rpe_frames"))
    elif errs:
        e, rr = np.concatenate(errs), np.concatenate(rots)
        out["ate"] = {"align": ec.vo_align, "aligned": "each segment on its own", "n": int(len(e)), "trans_m": error_stats(e).as_dict(),
                      "rot_deg": error_stats(rr).as_dict()}
    ok = np.isfinite(placed[:, 0, 0])
    out["ate_placed_unscaled"] = ate(gt, Trajectory(vo.t_s[ok], placed[ok], name="vo_placed"), align="none").as_dict()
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
            ok = np.all(np.isfinite(cov), axis=(1, 2))
            if mc_err is not None and ok.any():
                Pk = np.broadcast_to(cov[ok][:, :2, :2], (mc_err.shape[0],) + cov[ok][:, :2, :2].shape)
                out["monte_carlo"]["nees_xy"] = chi2_summary(nees(mc_err[:, ok, :2], Pk), dof=2).as_dict()
    # the consistency verdict: Monte Carlo average NEES per frame vs its chi-square bounds (None: no MC runs)
    mcx = out.get("monte_carlo", {}).get("nees_xy")
    out["consistent"] = mcx["verdict"] if mcx else None
    return out


def case_label(name: str, m: dict) -> str:
    """A case's name as shown in tables, plot titles and the recording: ``<name> [oracle]`` when it used
    ground truth beyond the first pose (see README, conventions)."""
    return f"{name} [oracle]" if m.get("oracle") else name


def summary_tables(metrics: dict) -> str:
    """The run's summary table(s) as text: one row per fusion case, then the GPS period sweep."""
    rows = []
    for name, m in metrics["cases"].items():
        nx = m["nees_xy"]
        mc = m.get("monte_carlo", {})
        ok = m.get("consistent")
        rows.append({"case": case_label(name, m), "desc": m.get("description", ""), "rx": m["rmse_m"]["x"],
                     "ry": m["rmse_m"]["y"], "rz": m["rmse_m"]["z"], "rxy": m["rmse_xy_m"],
                     "mc": mc.get("rmse_xy_m"), "fin": m["final_error_xy_m"],
                     "nees": nx["mean"], "ok": "-" if ok is None else ok})
    runs = metrics.get("monte_carlo_runs", 0)
    cols = [("case", "case"), ("desc", "measurements"), ("rx", "RMSE x [m]"), ("ry", "RMSE y [m]"),
            ("rz", "RMSE z [m]"), ("rxy", "RMSE xy [m]")]
    if runs:
        cols.append(("mc", f"MC({runs}) RMSE xy [m]"))
    cols += [("fin", "final err xy [m]"), ("nees", "NEES xy (2, 1 run)"), ("ok", "consistent (MC, 95%)")]
    title = f"run {metrics.get('name', '')}: {metrics.get('n_frames', '?')} frames"
    vo = metrics.get("vo", {})
    if "ate" in vo:
        title += (f"; VO ({vo['backend']}): {100 * vo['tracked_fraction']:.0f}% tracked, "
                  f"{vo.get('restarts', 0)} restart(s), ATE ({vo['ate']['align']}) RMSE "
                  f"{vo['ate']['trans_m']['rmse']:.3f} m")
    elif vo:
        title += f"; VO ({vo.get('backend')}): {vo.get('note', '')}"
    parts = [format_table(rows, cols, title=title)]
    if any(m.get("oracle") for m in metrics["cases"].values()):
        parts.append("[oracle]: used ground truth beyond the first pose (" + "; ".join(
            f"{n}: {', '.join(m['oracle'])}" for n, m in metrics["cases"].items() if m.get("oracle"))
            + ") - not an achievable number")
    if len(vo.get("per_segment", [])) > 1:
        srows = [{"seg": sg["segment"], "fr": f"{sg['first_frame']}-{sg['last_frame']}", "n": sg["frames"],
                  "pl": sg["placement"], "ate": sg.get("ate", {}).get("trans_m", {}).get("rmse"),
                  "rpe": sg.get("rpe_frames", {}).get("trans_m", {}).get("rmse")} for sg in vo["per_segment"]]
        parts.append(format_table(srows, [("seg", "VO segment"), ("fr", "frames"), ("n", "poses"), ("pl", "placement"),
                                          ("ate", "ATE RMSE [m]"), ("rpe", "RPE/frame RMSE [m]")],
                                  title=f"VO per segment (each aligned on its own, {vo['ate']['align']})"))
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
        m["oracle"] = list(fsum["cases"][c.name].get("oracle", []))
        metrics["cases"][c.name] = m
    table = summary_tables(metrics)
    plots = []
    if r.cfg.logging.plots:
        plots = _plots(r, cases, arrays, mc, metrics)
    return metrics, table, plots


def _plots(r, cases, arrays, mc, metrics):
    from bslam.eval.plots import plot_fusion_case, plot_period_sweep

    gt = r.gt()
    fixes = r.fixes()
    _segs, aligned, placed, has, _sims = _vo_parts(r)
    vo_raw = vo_aligned = None
    if has.sum() >= 3:  # NaN rows (no pose) break the lines between segments
        vo_raw = placed[:, :3, 3]
        vo_aligned = aligned[:, :3, 3]
    out = []
    for c in cases:
        a = arrays[c.name]
        e = mc.get(f"{c.name}__errors")
        raw = c.vo == "position"
        vxyz = vo_raw if raw else vo_aligned
        vlabel = ("VO (placed causally per segment, raw scale)" if raw
                  else "VO (each segment Sim(3)-aligned to truth)")
        used = _gps_used(r, c, fixes)
        if e is not None:
            errs, kind, title_err = monte_carlo_rmse(e), "rmse", f"Monte Carlo RMSE over {e.shape[0]} runs"
        else:
            errs, kind, title_err = a["positions"] - gt.positions, "error", "single run"
        desc = metrics["cases"][c.name]["description"]
        out.append(plot_fusion_case(
            r.p["plots"] / f"{c.name}.png", gt_xyz=gt.positions, fused_xyz=a["positions"], errors_xyz=errs,
            gnss_xyz=used, vo_xyz=vxyz, vo_label=vlabel, error_kind=kind,
            title=f"{r.cfg.name} - {case_label(c.name, metrics['cases'][c.name])}: {desc} ({title_err})",
            fused_label=f"fused ({c.name})"))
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
    fsum = json.loads((r.p["fusion"] / "summary.json").read_text())
    oracle = {n: c.get("oracle") for n, c in fsum["cases"].items()}
    tracks = []
    for c in cases:
        a = load_fusion_arrays(r.p["fusion"] / c.name)
        err = a["positions"] - gt.positions
        ok = np.all(np.isfinite(a["position_cov"]), axis=(1, 2))
        ne = np.full(len(err), np.nan)
        ne[ok] = nees(err[ok], a["position_cov"][ok])
        name = f"{c.name}_oracle" if oracle.get(c.name) else c.name  # entity path says so
        tracks.append(FusedTrack(name, a["t_s"], a["positions"], a["position_cov"], err, ne))
    segs, aligned, _placed, has, sims = _vo_parts(r)
    vo_world = pts = None
    ok = np.isfinite(aligned[:, 0, 0])
    if ok.sum() >= 2:
        vo_world = Trajectory(r.vo().t_s[ok], aligned[ok], name="vo")
        pv = r.vo().points_vo
        if pv:  # each keyframe's points with its own segment's alignment
            vo = r.vo()
            chunks = []
            for k, v in pv.items():
                k = int(k)
                if 0 <= k < len(vo.t_s) and int(vo.segment[k]) in sims:
                    chunks.append(sims[int(vo.segment[k])].apply_points(np.asarray(v, dtype=np.float64).reshape(-1, 3)))
            pts = np.concatenate(chunks) if chunks else None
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
