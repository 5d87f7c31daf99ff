"""The paper's five fusion test cases as named presets, runners and tables.

=====================  ===================================================================
name                   what (the paper's section 5)
=====================  ===================================================================
``gps``                (1) GPS position only
``vo-position``        (2) GPS + raw VO position (placed by the first camera, not scaled)
``vo-aligned``         (3) GPS + VO position aligned to ground truth (Umeyama similarity)
``vo-velocity``        (4) GPS position + VO velocity (finite differences, rotated, not scaled)
``gps-period-sweep``   (5) GPS period swept from 1 frame (1/25 s) to 50 frames (2 s): RMSE per
                       axis vs period (:func:`gps_period_sweep`), on case (4) by default
=====================  ===================================================================

All use the paper's defaults (:data:`bslam.fusion.paper_kf.PAPER_DEFAULTS`): x0 = 0 (``initialized``
starts from ground truth), sigma_GPS 1 m on x, y; sigma_DSO 5; sigma_x0 0.02 m; sigma_v0 0.4 m/s;
sv 0.2; GPS every frame.

RMSE here is always over **all frames** of a run (``sqrt(mean_k e_k^2)`` per axis), and for Monte
Carlo over all runs and frames. (The paper's published scalar RMSEs index frame 0 of its RMSE
array, so they are not run RMSEs and are not comparable with these numbers.) With ``gps="xy"``
the height is unobserved: from x0 = 0 its error stays at the camera height, as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bslam.errors import ConfigError, InputError
from bslam.fusion.base import FusionCase, FusionInputs, FusionResult, run_case

__all__ = [
    "PAPER_CASES",
    "CASE_NAMES",
    "SWEEP_PERIODS_FRAMES",
    "paper_case",
    "run_paper_cases",
    "SweepRow",
    "gps_period_sweep",
    "format_table",
    "rmse_table",
    "sweep_table",
    "vo_poses_at_frames",
    "fuse_files",
]

PAPER_CASES: dict[str, FusionCase] = {
    "gps": FusionCase("gps", vo="none", description="(1) GPS position only"),
    "vo-position": FusionCase("vo-position", vo="position", description="(2) GPS + raw VO position"),
    "vo-aligned": FusionCase("vo-aligned", vo="aligned", description="(3) GPS + aligned VO position"),
    "vo-velocity": FusionCase("vo-velocity", vo="velocity", description="(4) GPS position + VO velocity"),
}
#: Case names accepted by :func:`paper_case` (the sweep is :func:`gps_period_sweep`).
CASE_NAMES = tuple(PAPER_CASES) + ("gps-period-sweep",)
#: The GPS periods of case (5) [frames]: 1 frame (1/25 s) to 50 frames (2 s).
SWEEP_PERIODS_FRAMES = (1, 2, 5, 10, 25, 50)


def paper_case(name: str, *, gps_period_frames: int | None = None, initialized: bool = False,
               method: str = "paper_kf", gps: str | None = None, **params) -> FusionCase:
    """The preset ``name`` with optional changes; ``params`` are merged into the method parameters.

    The case name gets ``"@<N>f"`` appended when the GPS period differs from 1 and ``"+init"``
    when initialized, so results stay distinguishable.
    """
    if name not in PAPER_CASES:
        raise ConfigError(f"unknown paper case {name!r}; known: {list(PAPER_CASES)} (and gps-period-sweep)")
    c = PAPER_CASES[name]
    changes: dict = {"method": method, "initialized": bool(initialized)}
    label = name
    if gps_period_frames is not None:
        changes["gps_period_frames"] = int(gps_period_frames)
        if int(gps_period_frames) != 1:
            label += f"@{int(gps_period_frames)}f"
    if gps is not None:
        changes["gps"] = gps
    if initialized:
        label += "+init"
    changes["name"] = label
    if params:
        changes["params"] = params
    return c.replace(**changes)


def run_paper_cases(inputs: FusionInputs, names=tuple(PAPER_CASES), **case_kwargs) -> dict[str, FusionResult]:
    """Run the named presets (default the four single-run cases) on ``inputs``: ``{name: result}``."""
    return {n: run_case(paper_case(n, **case_kwargs), inputs) for n in names}


@dataclass(frozen=True)
class SweepRow:
    """One row of the GPS period sweep: RMSE per axis [m] over all frames (and runs)."""

    base: str
    period_frames: int
    period_s: float
    rmse_x: float
    rmse_y: float
    rmse_z: float
    n_runs: int

    @property
    def rmse_xy(self) -> float:
        return float(np.hypot(self.rmse_x, self.rmse_y))


def gps_period_sweep(inputs: FusionInputs, periods=SWEEP_PERIODS_FRAMES, base: str = "vo-velocity", *,
                     gnss_config=None, n_runs: int = 0, seed: int = 0, **case_kwargs) -> list[SweepRow]:
    """Case (5): RMSE per axis vs GPS period.

    With ``n_runs = 0`` each period is one filter run on ``inputs.gnss`` (decimated to every N-th
    frame). With ``n_runs > 0`` each period is a Monte Carlo of ``n_runs`` runs with fixes simulated
    by ``gnss_config`` (the same seeds for every period), and the RMSE is over all runs and frames.
    """
    from bslam.fusion.montecarlo import monte_carlo

    rows = []
    for per in periods:
        case = paper_case(base, gps_period_frames=int(per), **case_kwargs)
        if n_runs:
            if gnss_config is None:
                raise ConfigError("gps_period_sweep: gnss_config is required with n_runs > 0")
            r = monte_carlo(inputs, case, gnss_config, n_runs=n_runs, seed=seed).rmse_overall
        else:
            r = run_case(case, inputs).rmse(inputs)
        rows.append(SweepRow(base, int(per), float(per) / inputs.fps, float(r[0]), float(r[1]), float(r[2]),
                             int(n_runs) or 1))
    return rows


def format_table(header, rows) -> str:
    """A plain-text table (columns padded; numbers as given)."""
    cells = [[str(h) for h in header]] + [[str(c) for c in r] for r in rows]
    w = [max(len(r[j]) for r in cells) for j in range(len(header))]
    lines = ["  ".join(c.rjust(w[j]) if j else c.ljust(w[j]) for j, c in enumerate(r)) for r in cells]
    lines.insert(1, "  ".join("-" * x for x in w))
    return "\n".join(lines)


def rmse_table(results: dict[str, FusionResult], inputs: FusionInputs) -> str:
    """RMSE per axis over all frames, error at the last frame, for a dict of results."""
    rows = []
    for name, res in results.items():
        m = res.metrics(inputs)
        r = m["rmse_m"]
        fe = m["final_error_m"]
        rows.append([name, f"{r['x']:.3f}", f"{r['y']:.3f}", f"{r['z']:.3f}", f"{m['rmse_xy_m']:.3f}",
                     f"{np.hypot(fe['x'], fe['y']):.3f}"])
    return format_table(["case", "rmse_x_m", "rmse_y_m", "rmse_z_m", "rmse_xy_m", "final_err_xy_m"], rows)


def sweep_table(rows: list[SweepRow]) -> str:
    return format_table(
        ["base", "period_frames", "period_s", "rmse_x_m", "rmse_y_m", "rmse_z_m", "rmse_xy_m", "runs"],
        [[r.base, r.period_frames, f"{r.period_s:.2f}", f"{r.rmse_x:.3f}", f"{r.rmse_y:.3f}", f"{r.rmse_z:.3f}",
          f"{r.rmse_xy:.3f}", r.n_runs] for r in rows],
    )


# ----------------------------------------------------------------------------- files (CLI back end)

def _nees_axes(case: FusionCase) -> str:
    """Axes whose position the case observes (z is unobserved with GPS x, y and no VO position)."""
    return "xy" if case.gps in ("xy", "none") and case.vo in ("none", "velocity") else "xyz"


def vo_poses_at_frames(vo_traj, t_frames, tol_s: float | None = None) -> np.ndarray:
    """VO poses ``(N,4,4)`` at the frame times: each VO pose goes to the frame within ``tol_s``
    (default a quarter frame period); frames without a VO pose are NaN."""
    from bslam.errors import TimestampError

    t_frames = np.asarray(t_frames, dtype=np.float64)
    n = len(t_frames)
    if tol_s is None:
        tol_s = 0.25 * float(np.median(np.diff(t_frames))) if n > 1 else 1e-3
    out = np.full((n, 4, 4), np.nan)
    t_vo = vo_traj.t_s
    j = np.searchsorted(t_frames, t_vo)
    lo, hi = np.clip(j - 1, 0, n - 1), np.clip(j, 0, n - 1)
    k = np.where(np.abs(t_frames[lo] - t_vo) <= np.abs(t_frames[hi] - t_vo), lo, hi)  # nearest frame
    ok = np.abs(t_frames[k] - t_vo) <= tol_s
    if not ok.any():
        raise TimestampError(f"VO poses: none of the {len(vo_traj)} VO times matches a frame time (tolerance {tol_s} s)")
    out[k[ok]] = vo_traj.T_world_cam[ok]
    return out


def vo_result_at_frames(vo_path, t_frames, frames_path=None, tol_s: float | None = None):
    """A VO result file's poses and segments on the frames: ``(T_vo_cam (N,4,4), segment (N,), info)``.

    ``vo_path``: a result of ``bslam vo`` (``vo.tum`` with its sidecars ``vo_frames.csv`` and
    ``vo_meta.json``, read automatically: status and tracking segments), a TUM file with its frames
    CSV given as ``frames_path``, or a bare TUM file (every pose TRACKED, one segment). Each VO frame
    goes to the frame within ``tol_s`` (default a quarter frame period); frames without one get NaN
    poses and segment -1. ``info``: ``{"vo_frames": path or None, "vo_segments": count}``.
    """
    from bslam.dso.io import load_vo_result, sidecar_paths
    from bslam.trajectory import Trajectory

    res = load_vo_result(vo_path, frame_t_s=None, frames_path=frames_path)
    side = sidecar_paths(vo_path)
    frames_src = frames_path if frames_path is not None else (side["frames"] if side["meta"].exists() else None)
    hp = res.has_pose
    traj = Trajectory(res.t_s[hp], res.T_vo_cam[hp]) if hp.any() else None
    if traj is None:
        raise InputError(f"{vo_path}: the VO result has no pose")
    T = vo_poses_at_frames(traj, t_frames, tol_s)
    seg = np.full(len(T), -1, dtype=np.int64)
    t_frames = np.asarray(t_frames, dtype=np.float64)
    k = np.clip(np.searchsorted(t_frames, traj.t_s), 0, len(t_frames) - 1)
    k0 = np.clip(k - 1, 0, len(t_frames) - 1)
    k = np.where(np.abs(t_frames[k0] - traj.t_s) <= np.abs(t_frames[k] - traj.t_s), k0, k)  # as vo_poses_at_frames
    ok = np.all(np.isfinite(T[k]), axis=(1, 2))
    seg[k[ok]] = res.segment[hp][ok]
    return T, seg, {"vo_frames": None if frames_src is None else str(frames_src),
                    "vo_segments": int(len(np.unique(seg[seg >= 0])))}


def fuse_files(gt_path, gnss_path, out_dir, *, case: str = "gps", vo_path=None, gps_period_frames: int = 1,
               initialized: bool = False, method: str = "paper_kf", gps: str = "xy", params=None,
               gnss_epoch=None, gnss_origin=None, sweep_periods=SWEEP_PERIODS_FRAMES, vo_frames_path=None,
               vo_placement: str = "causal") -> dict:
    """Fuse files and write the results into ``out_dir``; returns the metrics dict.

    Frames = the ground-truth poses (TUM). ``gnss_path`` None = GPS off (needs ``gps="none"``).
    GNSS from bslam CSV or NMEA (its ENU frame must be the
    ground truth's world: NMEA positions are converted at ``gnss_origin``, default bslam's
    :data:`~bslam.gnss.fixes.DEFAULT_ORIGIN`, the one ``bslam gnss`` uses; NMEA times are relative
    to ``gnss_epoch``, default bslam's writer epoch).
    VO from a TUM file in the VO frame (poses matched to frames by time), with its tracking segments
    when it is a ``bslam vo`` result (sidecar ``vo_frames.csv``) or ``vo_frames_path`` is given
    (:func:`vo_result_at_frames`); the segments are placed by :class:`FusionInputs` (``vo_placement``).

    Writes ``estimate.tum`` (positions; orientation is not estimated and written as identity),
    ``estimate.csv`` (state, position covariance, velocity variances, error vs ground truth,
    position NEES), ``innovations.csv`` (every update: innovation, S diagonal, NIS) and
    ``metrics.json``. The case ``gps-period-sweep`` writes ``sweep.csv`` and ``metrics.json``.
    """
    from bslam.fsutil import atomic_write_json, atomic_write_text, check_output_dir
    from bslam.geometry import make_pose
    from bslam.gnss.fixes import DEFAULT_ORIGIN
    from bslam.gnss.io import DEFAULT_EPOCH, describe_origin
    from bslam.gnss.pipeline import read_gnss_file
    from bslam.trajectory import Trajectory, read_trajectory, write_tum

    out_dir = check_output_dir(out_dir, "fusion output folder")  # before any work
    gt = read_trajectory(gt_path)  # TUM or Blender camera JSON
    if gnss_path is None and gps != "none":
        raise InputError(f"fuse: GNSS fixes are needed for gps={gps!r} (give a GNSS file, or gps='none': GPS off)")
    fixes = None if gnss_path is None else read_gnss_file(gnss_path, epoch=gnss_epoch or DEFAULT_EPOCH,
                                                          origin=gnss_origin, nmea_origin=DEFAULT_ORIGIN)
    T_vo = seg = None
    vo_info = {}
    if vo_path is not None:
        T_vo, seg, vo_info = vo_result_at_frames(vo_path, gt.t_s, vo_frames_path)
    elif vo_frames_path is not None:
        raise InputError(f"fuse: a VO frames file ({vo_frames_path}) needs its VO poses (vo_path)")
    inputs = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T_vo, gt=gt, vo_segment=seg, vo_placement=vo_placement,
                          meta={"gt": str(gt_path), "gnss": str(gnss_path) if gnss_path is not None else None,
                                "vo": str(vo_path) if vo_path else None, **vo_info,
                                "gnss_origin": describe_origin(fixes) if fixes is not None else None})
    params = dict(params or {})
    if case == "gps-period-sweep":
        base = "vo-velocity" if vo_path is not None else "gps"
        rows = gps_period_sweep(inputs, sweep_periods, base=base, initialized=initialized, method=method, gps=gps,
                                **params)
        lines = ["base,period_frames,period_s,rmse_x_m,rmse_y_m,rmse_z_m,rmse_xy_m"]
        lines += [f"{r.base},{r.period_frames},{r.period_s:.6f},{r.rmse_x:.6f},{r.rmse_y:.6f},{r.rmse_z:.6f},"
                  f"{r.rmse_xy:.6f}" for r in rows]
        atomic_write_text(out_dir / "sweep.csv", "\n".join(lines) + "\n")
        metrics = {"case": case, "base": base, "sweep": [dict(r.__dict__, rmse_xy=r.rmse_xy) for r in rows],
                   "inputs": inputs.meta}
        atomic_write_json(out_dir / "metrics.json", metrics)
        print(sweep_table(rows))
        return metrics
    fc = paper_case(case, gps_period_frames=gps_period_frames, initialized=initialized, method=method, gps=gps,
                    **params)
    res = run_case(fc, inputs)
    axes = _nees_axes(fc)
    metrics = res.metrics(inputs, axes=axes)
    metrics["inputs"] = inputs.meta
    metrics["case_config"] = fc.to_dict()
    metrics["oracle"] = list(res.meta.get("oracle", []))
    if inputs.has_vo:
        metrics["vo_restarts"] = int(inputs.n_vo_restarts)
        metrics["vo_placement"] = inputs.vo_placement
    metrics.update({k: v for k, v in res.extras.items() if k == "alignment"})
    n = len(res)
    est = Trajectory(res.t_s, make_pose(np.broadcast_to(np.eye(3), (n, 3, 3)), res.positions_world),
                     name=f"fusion_{fc.name}")
    write_tum(out_dir / "estimate.tum", est)
    err = res.position_errors(inputs)
    sel = ["xyz".index(a) for a in axes]
    from bslam.fusion.base import nees

    ne = nees(err[:, sel], res.position_covariance[:, sel][:, :, sel])
    C = res.position_covariance
    V = res.velocity_covariance
    head = ("t_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz,var_vx,var_vy,var_vz,"
            f"err_x_m,err_y_m,err_z_m,nees_{axes}")
    rows = [head]
    for k in range(n):
        vals = [res.t_s[k], *res.positions_world[k], *res.velocities_world[k], C[k, 0, 0], C[k, 0, 1], C[k, 0, 2],
                C[k, 1, 1], C[k, 1, 2], C[k, 2, 2], V[k, 0, 0], V[k, 1, 1], V[k, 2, 2], *err[k], ne[k]]
        rows.append(",".join(f"{v:.9g}" for v in vals))
    atomic_write_text(out_dir / "estimate.csv", "\n".join(rows) + "\n")
    rows = ["sensor,frame,t_s,nu_0,nu_1,nu_2,S_00,S_11,S_22,nis"]
    for s, log in res.updates.items():
        for j in range(len(log)):
            nu = list(log.innovation[j]) + [float("nan")] * (3 - log.dim)
            Sd = list(np.diag(log.S[j])) + [float("nan")] * (3 - log.dim)
            rows.append(f"{s},{log.frame[j]},{log.t_s[j]:.9g}," + ",".join(f"{v:.9g}" for v in nu + Sd)
                        + f",{log.nis[j]:.9g}")
    atomic_write_text(out_dir / "innovations.csv", "\n".join(rows) + "\n")
    atomic_write_json(out_dir / "metrics.json", metrics)
    return metrics
