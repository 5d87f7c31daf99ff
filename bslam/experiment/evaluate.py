"""The evaluation and logging stages of a run: metrics.json, the summary table, plots and run.rrd."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.eval import ate, chi2_summary, format_table, monte_carlo_rmse, nees, rpe
from bslam.experiment.cases import resolve_cases, swept_bases
from bslam.experiment.fusion_io import load_fusion_arrays
from bslam.trajectory import Trajectory

__all__ = ["evaluate_run", "write_run_recording", "summary_tables", "sweep_comparison", "case_block", "observed_axes",
           "BLOCKS", "heading_change_deg", "consistency_scope"]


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
           "tracked_fraction": vo.tracked_fraction, "doubtful": int(vo.doubtful.sum()),
           "segments": len(segs), "restarts": max(len(segs) - 1, 0),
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
    g = _vo_gnss_placed(r, vo, gt)
    if g is not None:
        out["ate_gnss_placed"] = g
    return out


def _vo_gnss_placed(r, vo, gt) -> dict | None:
    """The VO as a user with GNSS would have it (:func:`bslam.eval.gnss_placement.place_vo_by_gnss`: each pose
    placed by the Sim(3) fit of its segment's positions to the fixes received so far) against the ground truth,
    unaligned; None without a GNSS file."""
    from bslam.eval import error_stats
    from bslam.eval.gnss_placement import place_vo_by_gnss

    if not Path(r.p["gnss_csv"]).is_file():
        return None
    fx = r.fixes()
    placed, _used = place_vo_by_gnss(vo.t_s, vo.T_vo_cam, vo.has_pose, vo.segment, fx.t_s, fx.enu, fx.t_valid_s)
    ok = np.isfinite(placed[:, 0, 3])
    out = {"align": "none", "placement": "causal: Sim(3) of each VO segment to the GNSS fixes received up to each "
                                         "frame (no ground truth, no later fix)",
           "min_fixes": 3, "frames_placed": int(ok.sum()), "placed_fraction": float(np.mean(ok)) if len(ok) else 0.0}
    if ok.any():
        e = np.linalg.norm(placed[ok, :3, 3] - gt.positions[ok], axis=1)
        out["trans_m"] = error_stats(e).as_dict()
    return out


def observed_axes(case) -> str:
    """The position axes a case observes, on which its consistency is judged: ``"xy"`` with GPS x y (or none) and
    no VO position (z is then unobserved: its error stays whatever it started with), else ``"xyz"``."""
    return "xy" if case.gps in ("xy", "none") and case.vo in ("none", "velocity") else "xyz"


#: The summary's blocks of cases (see :func:`case_block`), in display order, with their titles.
BLOCKS = {
    "paper": "the paper's cases, as published: x0 = 0 (sigma 0.02 m), GPS x y; VO placed by the first camera pose",
    "real": "as a real system would run: started from the first GNSS fix with its covariance (GPS axes as listed)",
    "other": "other cases (ground-truth or fixed start)",
}


def case_block(case) -> str:
    """Which summary block a case belongs to: ``"paper"`` (the paper's KF from its x0 = 0 start), ``"real"``
    (started from the first GNSS fix: the paper's KF with ``start="gnss"``, or a filter whose initial position
    is the first fix, as the aware EKF's is by default) or ``"other"`` (ground-truth or fixed start)."""
    p = dict(case.params)
    if case.initialized:
        return "other"
    if case.method.startswith("paper_kf"):
        if p.get("start") == "gnss":
            return "real"
        return "other" if p.get("x0_m") is not None else "paper"
    return "other" if p.get("p0") is not None else "real"


def consistency_scope(case, redrawn) -> dict:
    """What a case's Monte Carlo consistency result may claim, given the error sources the runs ``redrawn``.

    ``{"redrawn": [...], "fixed": [...], "test": "unconditional" | "conditional"}``: unconditional when every
    error source the case models was redrawn (:func:`bslam.fusion.montecarlo.fixed_sources`); then the per-frame
    chi-square test is valid and gives a verdict. Conditional (e.g. a rendered VO: one track, GNSS redrawn
    only): the runs share that track's errors, the bounds do not apply, and there is no verdict.
    """
    from bslam.fusion.montecarlo import VERDICT_CONDITIONAL, fixed_sources

    fixed = list(fixed_sources(case, redrawn)) if case is not None else []
    return {"redrawn": list(redrawn), "fixed": fixed, "test": VERDICT_CONDITIONAL if fixed else "unconditional"}


def _conditional(summary: dict) -> dict:
    """A chi-square summary of runs that held an error source fixed: its verdict and bound fractions removed."""
    out = {k: v for k, v in summary.items() if k not in ("verdict", "direction", "frac_frames_inside", "lower",
                                                          "upper", "frac_frames_below", "frac_frames_above", "inside")}
    out["verdict_basis"] = ("none: conditional on one VO track (only the GNSS noise was redrawn), so the chi-square "
                            "bounds do not apply")
    return out


def _case_metrics(r, name: str, arrs: dict, fusion_metrics: dict, mc_err, mc_nees=None, mc_nees_xy=None,
                  case=None, redrawn=("gnss",)) -> dict:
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
            if mc_nees_xy is not None:  # each run with its own covariance
                out["monte_carlo"]["nees_xy"] = chi2_summary(mc_nees_xy, dof=2).as_dict()
            else:
                ok = np.all(np.isfinite(cov), axis=(1, 2))
                if ok.any():
                    Pk = np.broadcast_to(cov[ok][:, :2, :2], (mc_err.shape[0],) + cov[ok][:, :2, :2].shape)
                    out["monte_carlo"]["nees_xy"] = chi2_summary(nees(mc_err[:, ok, :2], Pk), dof=2).as_dict()
    # the consistency verdict on the observed axes: Monte Carlo average NEES per frame vs its chi-square
    # bounds (None: no MC runs, or runs that held a modelled error source fixed: conditional, no verdict)
    axes = observed_axes(case) if case is not None else "xy"
    mcx = out.get("monte_carlo", {}).get(f"nees_{axes}")
    scope = consistency_scope(case, redrawn)
    if mcx and scope["fixed"]:
        for k in ("nees_xy", "nees_xyz"):
            if k in out["monte_carlo"]:
                out["monte_carlo"][k] = _conditional(out["monte_carlo"][k])
        out["consistency"] = {"axes": axes, "verdict": None, **scope, "conditional_mc_mean_nees": mcx["mean"],
                              "dof": len(axes)}
        out["consistent"] = None
        return out
    out["consistency"] = {"axes": axes, "verdict": mcx["verdict"] if mcx else None,
                          "frac_frames_inside": mcx["frac_frames_inside"] if mcx else None,
                          "direction": mcx.get("direction") if mcx else None,
                          "mc_mean_nees": mcx["mean"] if mcx else None, "dof": len(axes), **scope}
    out["consistent"] = mcx["verdict"] if mcx else None
    return out


def case_label(name: str, m: dict) -> str:
    """A case's name as shown in tables, plot titles and the recording: ``<name> [oracle]`` when it used
    ground truth beyond the first pose (see README, conventions)."""
    return f"{name} [oracle]" if m.get("oracle") else name


def _xy(row: dict) -> float:
    src = row.get("mc_rmse_m") or row["rmse_m"]
    return float(np.hypot(src["x"], src["y"]))


def sweep_comparison(metrics: dict) -> dict | None:
    """The GPS period sweep, case by case: horizontal RMSE per period and base, and where VO fusion wins.

    The reference is the first swept case without VO (GNSS only); per period, the best swept case with VO
    and its gain ``reference RMSE xy / best RMSE xy`` (> 1: VO fusion wins), and the same among the causal
    filters (``best_causal``, ``gain_causal``: no smoother, ``*_rts``). None without a sweep.
    """
    sw = metrics.get("sweep") or []
    if not sw:
        return None
    cases = metrics.get("cases", {})
    bases = metrics.get("sweep_bases") or [metrics.get("sweep_case")]
    periods = sorted({s["period_frames"] for s in sw})
    table = {b: {s["period_frames"]: _xy(s) for s in sw if s.get("base", metrics.get("sweep_case")) == b}
             for b in bases}
    ref = next((b for b in bases if cases.get(b, {}).get("vo") == "none"), None)
    with_vo = [b for b in bases if cases.get(b, {}).get("vo") not in (None, "none")]
    rows = []
    fps = metrics["n_frames"] / metrics["duration_s"] if metrics.get("duration_s") else None
    for p in periods:
        row = {"period_frames": p, "period_s": next(s["period_s"] for s in sw if s["period_frames"] == p),
               "rmse_xy_m": {b: table[b].get(p) for b in bases}}
        if ref is not None and with_vo:
            best = min(with_vo, key=lambda b: table[b].get(p, np.inf))
            row.update(reference=ref, best=best, gain=table[ref][p] / table[best][p])
            causal = [b for b in with_vo if not str(cases[b].get("method", "")).endswith("_rts")]
            if causal and causal != with_vo:
                bc = min(causal, key=lambda b: table[b].get(p, np.inf))
                row.update(best_causal=bc, gain_causal=table[ref][p] / table[bc][p])
        rows.append(row)
    return {"bases": bases, "reference": ref, "monte_carlo_runs": metrics.get("monte_carlo_runs", 0),
            "fps": fps, "rows": rows}


def _frames(n: int) -> str:
    return f"{n} frame" + ("" if n == 1 else "s")


def _consistency_cell(m: dict) -> str:
    c = m.get("consistency") or {}
    if c.get("test") == "conditional" and c.get("conditional_mc_mean_nees") is not None:
        return f"no test: 1 VO track (NEES/{c['dof']} {c['conditional_mc_mean_nees'] / c['dof']:.2f})"
    if c.get("verdict") is None:
        return "-"
    why = f", {c['direction']}" if not c["verdict"] and c.get("direction") else ""
    return f"{'pass' if c['verdict'] else 'FAIL'} ({100 * c['frac_frames_inside']:.0f}%, {c['axes']}{why})"


def summary_tables(metrics: dict) -> str:
    """The run's summary table(s) as text: the fusion cases block by block (the paper's cases as published,
    as a real system would run, others; :func:`case_block`), then the GPS period sweep."""
    runs = metrics.get("monte_carlo_runs", 0)
    cols = [("case", "case"), ("desc", "measurements"), ("rx", "RMSE x [m]"), ("ry", "RMSE y [m]"),
            ("rz", "RMSE z [m]"), ("rxy", "RMSE xy [m]")]
    if runs:
        cols.append(("mc", f"MC({runs}) RMSE xy [m]"))
    cols += [("fin", "final err xy [m]"), ("nees", "NEES xy (2, 1 run)")]
    if runs:
        cols.append(("ok", "consistent (MC NEES)"))
    title = f"run {metrics.get('name', '')}: {metrics.get('n_frames', '?')} frames"
    if metrics.get("path_length_m"):
        title += f", {metrics['path_length_m']:.0f} m"
    if metrics.get("heading_change_deg") is not None:
        title += f" turning {metrics['heading_change_deg']:.0f} deg"
    vo = metrics.get("vo", {})
    if "ate" in vo:
        dbt = f"{vo['doubtful']} doubtful (not used), " if vo.get("doubtful") else ""
        title += (f"; VO ({vo['backend']}): {100 * vo['tracked_fraction']:.0f}% tracked, {dbt}"
                  f"{vo.get('restarts', 0)} restart(s), ATE ({vo['ate']['align']}) RMSE "
                  f"{vo['ate']['trans_m']['rmse']:.3f} m")
    elif vo:
        title += f"; VO ({vo.get('backend')}): {vo.get('note', '')}"
    parts = [title]
    for block, btitle in BLOCKS.items():
        rows = []
        for name, m in metrics["cases"].items():
            if m.get("block", "paper") != block:
                continue
            nx = m["nees_xy"]
            mc = m.get("monte_carlo", {})
            rows.append({"case": case_label(name, m), "desc": m.get("description", ""), "rx": m["rmse_m"]["x"],
                         "ry": m["rmse_m"]["y"], "rz": m["rmse_m"]["z"], "rxy": m["rmse_xy_m"],
                         "mc": mc.get("rmse_xy_m"), "fin": m["final_error_xy_m"],
                         "nees": nx["mean"], "ok": _consistency_cell(m)})
        if rows:
            if block == "paper" and metrics.get("start_offset_m") is not None:
                btitle += f" (x0 = 0 is the world origin, {metrics['start_offset_m']:.1f} m from the first camera)"
            parts.append(format_table(rows, cols, title=btitle))
    if runs:
        redrawn = metrics.get("monte_carlo_redrawn") or ["gnss"]
        what = " and the VO's errors" if "vo" in redrawn else ""
        parts.append(f"consistent (MC NEES): each of the {runs} Monte Carlo runs redraws the GNSS noise{what}; a case "
                     "whose modelled errors were all redrawn gets the test: pass when the average NEES over the runs "
                     "lies in its 95% chi-square bounds on >= 90% of the frames (share of frames inside; axes "
                     "judged: those the case observes); a FAIL says which way: conservative (the covariance is "
                     "wider than the errors: more frames under the bounds) or overconfident (more over them)")
        if any((m.get("consistency") or {}).get("test") == "conditional" for m in metrics["cases"].values()):
            parts.append("no test: 1 VO track: the case uses the one VO track of this run (rendered or read from a "
                         "file: not redrawn), so its runs share that track's errors and the chi-square bounds do not "
                         "apply; the number "
                         "is the runs' average NEES per dof given that track, not a consistency verdict (a verdict "
                         "over full-pipeline seeds needs a study)")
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
    sc = sweep_comparison(metrics)
    if sc is not None:
        label = f"MC({runs}) " if runs else ""
        srows, scols = [], [("p", "GPS period [frames]"), ("ps", "[s]")]
        scols += [(f"b{i}", b) for i, b in enumerate(sc["bases"])]
        if sc["reference"] and any("gain_causal" in row for row in sc["rows"]):
            scols += [("bestc", "best causal with VO"), ("gainc", "gain")]
        if sc["reference"] and any("gain" in row for row in sc["rows"]):
            scols += [("best", "best with VO"), ("gain", f"gain vs {sc['reference']}")]
        for row in sc["rows"]:
            d = {"p": row["period_frames"], "ps": row["period_s"]}
            d.update({f"b{i}": row["rmse_xy_m"][b] for i, b in enumerate(sc["bases"])})
            if "gain" in row:
                d["best"], d["gain"] = row["best"], f"x{row['gain']:.2f}"
            if "gain_causal" in row:
                d["bestc"], d["gainc"] = row["best_causal"], f"x{row['gain_causal']:.2f}"
            srows.append(d)
        parts.append(format_table(srows, scols, title=f"GPS period sweep: {label}RMSE xy [m] per case"))
        if sc["reference"] and "gain" in sc["rows"][0]:
            for key, best, what in (("gain_causal", "best_causal", "online (causal filters): "),
                                    ("gain", "best", "offline (smoother included): ")):
                if key not in sc["rows"][0]:
                    continue
                wins = [row for row in sc["rows"] if row[key] > 1.0]
                if not wins:
                    parts.append(f"{what}VO fusion does not beat {sc['reference']} at any GPS period of the sweep")
                    continue
                lo, hi = min(wins, key=lambda row: row[key]), max(wins, key=lambda row: row[key])
                where = ("at every GPS period of the sweep" if len(wins) == len(sc["rows"]) else
                         "at GPS periods " + ", ".join(_frames(row["period_frames"]) for row in wins))
                parts.append(f"{what}VO fusion beats {sc['reference']} {where}: RMSE xy x{lo[key]:.2f} "
                             f"({lo[best]}, {_frames(lo['period_frames'])}) to x{hi[key]:.2f} lower "
                             f"({hi[best]}, {_frames(hi['period_frames'])} = {hi['period_s']:g} s)")
        if sc["reference"]:
            ref = sc["reference"]
            per_case = []
            for b in sc["bases"]:
                if b == ref or metrics["cases"].get(b, {}).get("vo") in (None, "none"):
                    continue
                g = [row["rmse_xy_m"][ref] / row["rmse_xy_m"][b] for row in sc["rows"]]
                per_case.append(f"{b} x{min(g):.2f}..x{max(g):.2f}")
            if per_case:
                parts.append(f"gain over {ref} (RMSE xy ratio, > 1: VO fusion wins) per case across the sweep: "
                             + ", ".join(per_case))
    return "\n\n".join(parts)


def heading_change_deg(traj) -> float:
    """Total heading change of a trajectory [deg]: the summed absolute turns of the camera's forward axis
    (CV z) projected on the ground plane."""
    f = traj.rotations[:, :, 2]
    yaw = np.unwrap(np.arctan2(f[:, 1], f[:, 0]))
    return float(np.degrees(np.sum(np.abs(np.diff(yaw))))) if len(yaw) > 1 else 0.0


def evaluate_run(r):
    """Compute ``metrics``, the summary table and the plots of a run (``r``: the runner's state)."""
    gt = r.gt()
    fdir = r.p["fusion"]
    fsum = json.loads((fdir / "summary.json").read_text())
    mc_path = fdir / "monte_carlo.npz"
    mc = dict(np.load(mc_path)) if mc_path.is_file() else {}
    cases = resolve_cases(r.cfg.fusion)
    metrics = {"name": r.cfg.name, "n_frames": len(gt), "duration_s": gt.duration_s,
               "path_length_m": gt.path_length_m(), "heading_change_deg": heading_change_deg(gt),
               "start_offset_m": float(np.linalg.norm(gt.positions[0])),
               "vo": _vo_metrics(r), "cases": {},
               "monte_carlo_runs": fsum["monte_carlo"]["runs"],
               "monte_carlo_redrawn": fsum["monte_carlo"].get("redrawn", ["gnss"]) if fsum["monte_carlo"]["runs"]
               else [],
               "sweep": fsum["sweep"],
               "sweep_case": r.cfg.fusion.sweep_case if fsum["sweep"] else None,
               "sweep_bases": swept_bases(r.cfg.fusion) if fsum["sweep"] else [],
               "gnss": {"n_fixes": len(r.fixes())}}
    arrays = {}
    for c in cases:
        arrs = load_fusion_arrays(fdir / c.name)
        arrays[c.name] = arrs
        m = _case_metrics(r, c.name, arrs, fsum["cases"][c.name]["metrics"], mc.get(f"{c.name}__errors"),
                          mc.get(f"{c.name}__nees"), mc.get(f"{c.name}__nees_xy"), case=c,
                          redrawn=metrics["monte_carlo_redrawn"])
        m["description"] = c.description or f"gps={c.gps}, vo={c.vo}"
        m["method"] = c.method
        m["block"] = case_block(c)
        m["gps"], m["vo"] = c.gps, c.vo
        m["oracle"] = list(fsum["cases"][c.name].get("oracle", []))
        metrics["cases"][c.name] = m
    metrics["sweep_comparison"] = sweep_comparison(metrics)
    table = summary_tables(metrics)
    plots = []
    if r.cfg.logging.plots:
        plots = _plots(r, cases, arrays, mc, metrics)
    return metrics, table, plots


def _plots(r, cases, arrays, mc, metrics):
    from bslam.eval.plots import plot_fusion_case, plot_period_sweep, plot_sweep_comparison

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
    sc = metrics.get("sweep_comparison")
    if sc is not None and len(sc["bases"]) > 1:
        per = [row["period_frames"] for row in sc["rows"]]
        lines = {case_label(b, metrics["cases"][b]) + f" ({_short(metrics['cases'][b])})":
                 [row["rmse_xy_m"][b] for row in sc["rows"]] for b in sc["bases"]}
        ref = sc["reference"]
        ref_label = next((k for k in lines if ref is not None and k.startswith(case_label(ref, metrics["cases"][ref]))),
                         None)
        runs = metrics["monte_carlo_runs"]
        out.append(plot_sweep_comparison(
            r.p["plots"] / "gps_period_sweep_comparison.png", per, lines, reference=ref_label, fps=gt.fps,
            gains=[row.get("gain") for row in sc["rows"]],
            title=f"{r.cfg.name}: horizontal RMSE vs GPS period ("
                  + (f"{runs} Monte Carlo runs)" if runs else "single run)")))
    if metrics.get("sweep"):
        sw = [s for s in metrics["sweep"] if s.get("base", metrics["sweep_case"]) == metrics["sweep_case"]]
        per = [s["period_frames"] for s in sw]
        key = "mc_rmse_m" if "mc_rmse_m" in sw[0] else "rmse_m"
        rm = np.array([[s[key][ax] for ax in "xyz"] for s in sw])
        out.append(plot_period_sweep(r.p["plots"] / "gps_period_sweep.png", per, rm, fps=gt.fps,
                                     title=f"{r.cfg.name}: RMSE per axis vs GPS period ({metrics['sweep_case']}"
                                           + (f", {metrics['monte_carlo_runs']} Monte Carlo runs)"
                                              if key == "mc_rmse_m" else ", single run)")))
    return out


def _short(m: dict) -> str:
    """A case's filter and start in a few words (plot legends)."""
    start = {"paper": "x0 = 0", "real": "first-fix start", "other": "other start"}[m.get("block", "paper")]
    return f"{m.get('method', '')}, {start}"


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
    from bslam.eval import chi2_frame_bounds
    from bslam.gnss.geodesy import enu_to_geodetic
    from bslam.viz import FusedTrack, write_recording

    lc = r.cfg.logging
    gt = r.gt()
    fixes = r.fixes()
    cases = resolve_cases(r.cfg.fusion)
    fsum = json.loads((r.p["fusion"] / "summary.json").read_text())
    oracle = {n: c.get("oracle") for n, c in fsum["cases"].items()}
    metrics = json.loads(r.p["metrics"].read_text()) if r.p["metrics"].is_file() else {"cases": {}}
    mc_path = r.p["fusion"] / "monte_carlo.npz"
    mc = dict(np.load(mc_path)) if mc_path.is_file() else {}
    runs = int(fsum.get("monte_carlo", {}).get("runs", 0))
    tracks, bands = [], {}
    for c in cases:
        a = load_fusion_arrays(r.p["fusion"] / c.name)
        err = a["positions"] - gt.positions
        axes = observed_axes(c)
        sel = ["xyz".index(ax) for ax in axes]
        d = len(sel)
        # NEES / dof on the observed axes: the Monte Carlo average per frame (what the consistency test
        # judges) when there are runs, else this run's
        key = f"{c.name}__nees" if axes == "xyz" else f"{c.name}__nees_xy"
        cm = metrics["cases"].get(c.name, {})
        conditional = (cm.get("consistency") or {}).get("test") == "conditional"
        if key in mc:
            ne, lo, hi, count = chi2_frame_bounds(mc[key], d)  # each frame over its finite runs
            ne = ne / d
            what = f"MC({runs}) NEES/{d}" + (" given 1 VO track, no test" if conditional else "")
            if not conditional:  # the bounds apply only where every modelled error was redrawn
                bands.setdefault((d, count.tobytes()), (c.name, lo / d, hi / d))
        else:
            ok = np.all(np.isfinite(a["position_cov"]), axis=(1, 2))
            ne = np.full(len(err), np.nan)
            ne[ok] = nees(err[ok][:, sel], a["position_cov"][ok][:, sel][:, :, sel]) / d
            what = f"NEES/{d}"
        verdict = cm.get("consistent")
        tag = "" if verdict is None else (" pass" if verdict else " FAIL")
        name = f"{c.name}_oracle" if oracle.get(c.name) else c.name  # entity path says so
        tracks.append(FusedTrack(name, a["t_s"], a["positions"], a["position_cov"], err, ne,
                                 nees_label=f"{name} {what} ({axes}){tag}"))
    # the per-frame 95% bounds of the Monte Carlo average NEES / dof (a mean of each frame's finite runs'
    # chi-square(d) values), one band per dof, or per case where the cases' counts of finite runs differ
    per_dof = {}
    for d, _cnt in bands:
        per_dof[d] = per_dof.get(d, 0) + 1
    bounds = {(f"bounds_{d}dof" if per_dof[d] == 1 else f"bounds_{d}dof_{name}"): (lo, hi)
              for (d, _cnt), (name, lo, hi) in sorted(bands.items(), key=lambda kv: kv[0][0])}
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
    camera = frames = img_pts = None
    if r.render_enabled and r.p["sequence"].is_dir():
        seq = r.sequence()
        camera, frames = seq.camera, seq.frame_paths()
        img_pts = vo_image_points(r.vo(), camera)
    summary = r.p["summary"].read_text() if r.p["summary"].is_file() else None
    lat, lon, _h = enu_to_geodetic(fixes.enu, fixes.origin) if len(fixes) else (None, None, None)
    glat, glon, _gh = enu_to_geodetic(gt.positions, fixes.origin)
    return write_recording(
        r.p["rrd"], ground_truth=gt, camera=camera, frame_paths=frames, image_every=lc.image_every,
        image_max_width=lc.image_max_width, gnss_t_s=fixes.t_s, gnss_enu=fixes.enu,
        gnss_latlon=np.c_[lat, lon] if lat is not None else None, gt_latlon=np.c_[glat, glon],
        vo=vo_world, vo_points_world=pts, tracks=tracks, k_sigma=lc.k_sigma, ellipsoid_every=lc.ellipsoid_every,
        recording_id=f"bslam-{r.cfg.name}-{r.hashes.get('fusion', '')[:16]}", recording_name=r.cfg.name,
        application_id="bslam", imu=r.imu(), vo_image_points=img_pts, nees_bounds=bounds or None,
        nees_range=(0.0, 5.0), summary_text=summary, errors_range=(-3.0, 3.0),
        nees_name=("NEES / dof (Monte Carlo average; 95% bounds grey; clipped at 5)" if bounds
                   else "NEES / dof (clipped at 5)"))


def vo_image_points(vo, camera) -> list:
    """Per frame, the VO's tracked points in that frame's image ``(M,2)`` [px] (None where the VO has no pose).

    The points are those of the latest ``window`` keyframes with points at or before the frame in its tracking
    segment (the keyframes it was tracked against), moved into the frame by the VO's own pose estimate and
    projected with the camera; points behind the camera or outside the image are left out.
    """
    window = 3
    n = len(vo.t_s)
    out: list = [None] * n
    pv = {int(k): np.asarray(v, dtype=np.float64).reshape(-1, 3) for k, v in (vo.points_vo or {}).items()}
    pv = {k: v for k, v in pv.items() if len(v) and 0 <= k < n}
    if not pv:
        return out
    kfs = np.array(sorted(pv))
    has = vo.has_pose
    for k in range(n):
        if not has[k]:
            continue
        j = np.searchsorted(kfs, k, side="right")
        use = [int(f) for f in kfs[:j] if int(vo.segment[f]) == int(vo.segment[k])][-window:]
        if not use:
            continue
        P = np.concatenate([pv[f] for f in use])
        T = np.linalg.inv(vo.T_vo_cam[k])
        pc = P @ T[:3, :3].T + T[:3, 3]
        front = pc[:, 2] > 1e-6
        uv = camera.project(pc[front])
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
        out[k] = uv[inside]
    return out
