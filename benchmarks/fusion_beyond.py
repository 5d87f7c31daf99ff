"""Fusion beyond the paper: ``python benchmarks/fusion_beyond.py [--laps 2 --periods 10,50 --full]``.

One table: method x scenario x GPS period -> position RMSE per axis over all frames [m], the VO
scale error at the last frame [%], the heading error of the VO frame at the last frame [deg] and the
CPU time per frame [us] (``time.process_time`` of this process around each run, so another
process's load disturbs it less than wall time; one frame = predict + that frame's updates).

Data (all made here, fixed seeds): synthetic VO from ground truth with scale 0.5 VO units per metre,
a heading error of 8 deg, scale drift 2e-4 per metre and 3 mm white position noise
(:func:`bslam.fusion.synthetic_vo`); GNSS with sigma 1 m per axis (:func:`bslam.gnss.simulate_gnss`),
the filters using x, y only (as the paper). Scenarios:

* ``loop``: the rounded 40 m x 25 m rectangle (``bslam.trajectory.loop``) at 1.67 m/s, ``--laps`` laps,
* ``straight``: 150 m straight at 1.67 m/s (heading and scale seen only through speed and direction),
* ``loop+mp``: the loop with multipath outliers (15 % of fixes, 10 sigma),
* ``loop+restart``: the loop with two VO restarts (at 1/3 and 2/3 of the run, 10 frames lost before each):
  every segment in its own frame (its first camera) and scale (x1, x1.6, x0.7); the filters see the
  segments (placed causally); the scale error is against the last segment's scale. (Code without
  segment support sees one VO frame with jumps.) The pose graph has one heading and scale per segment.

Methods: the paper's KF case (4) (VO velocity rotated by the first camera, not scaled) forward and
RTS-smoothed, the aware EKF (yaw; gated with a 99.9 % chi-square gate where outliers are on) forward
and smoothed, CTRV-UKF and CA-EKF with the scale/heading-aware state, the particle filter (VO
odometry motion, 500 particles, outlier mixture where outliers are on) and the batch pose graph.
``--full`` adds the sliding-window pose graph (slow).

After the table, the observability of the VO frame on the loop (aware EKF): heading std before and
after the first turn (yaw mode) and the std of the rotation about the direction of travel (full
rotation, GNSS x, y, z), which keeps its prior on the straight.

:func:`beyond_rows` returns the rows, so ``benchmarks/fusion.py`` (or a user) can call it.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np


def _scenario(name: str, laps: float, period: int, seed: int = 0):
    from bslam.fusion import FusionInputs, synthetic_vo
    from bslam.gnss.simulate import GnssConfig, simulate_gnss
    from bslam.trajectory import loop, straight

    if name.startswith("loop"):
        gt = loop([[0, 0], [40, 0], [40, 25], [0, 25]], speed_mps=1.6667, corner_radius_m=5.0, laps=laps)
    elif name == "straight":
        gt = straight(length_m=150.0, speed_mps=1.6667)
    else:
        raise ValueError(name)
    T_vo, truth = synthetic_vo(gt, scale=0.5, yaw_deg=8.0, scale_drift_per_m=2e-4, noise_pos_m=0.003,
                               rng=np.random.default_rng(seed))
    mp = 0.15 if name.endswith("+mp") else 0.0
    fixes = simulate_gnss(gt, GnssConfig(period_frames=period, sigma_h_m=1.0, sigma_v_m=1.0, multipath_prob=mp),
                          rng=np.random.default_rng(100 + seed))
    if name.endswith("+restart"):
        T_vo, seg, truth = _restarts(T_vo, truth)
        try:
            return gt, truth, FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T_vo, vo_segment=seg, gt=gt)
        except TypeError:  # code from before VO segments: one VO frame with jumps
            return gt, truth, FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T_vo, gt=gt)
    return gt, truth, FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T_vo, gt=gt)


def _restarts(T_vo, truth, factors=(1.0, 1.6, 0.7), lost: int = 10):
    """Cut the VO into three segments, each restarted in its first camera's frame at a new scale."""
    from bslam import geometry as geo

    n = len(T_vo)
    T = np.array(T_vo)
    seg = np.zeros(n, dtype=np.int64)
    cuts = [0, n // 3, 2 * n // 3, n]
    for j in range(3):
        a, b = cuts[j] + (lost if j else 0), cuts[j + 1]
        if j:
            T[cuts[j]:a] = np.nan
            seg[cuts[j]:a] = -1
            Tj = geo.invert(T_vo[a]) @ T_vo[a:b]
            Tj[:, :3, 3] *= factors[j]
            T[a:b] = Tj
        seg[a:b] = j
    truth = dict(truth, scale=np.asarray(truth["scale"]) * factors[-1])  # the last segment's scale
    return T, seg, truth


def _methods(outliers: bool, full: bool):
    from bslam.fusion import FusionCase
    from bslam.fusion.cases import paper_case

    gate = {"gate": "reject"} if outliers else {}
    aw = {"aware": True, "sigma_vo": 0.1, **gate}
    out = [
        ("paper KF case 4", lambda p: paper_case("vo-velocity", gps_period_frames=p)),
        ("paper KF case 4 + RTS", lambda p: paper_case("vo-velocity", gps_period_frames=p, method="paper_kf_rts")),
        ("aware EKF" + (" gated" if outliers else ""),
         lambda p: FusionCase("aware", method="aware_ekf", gps="xy", vo="velocity", gps_period_frames=p,
                              params={"sigma_vo": 0.1, **gate})),
        ("aware EKF + RTS", lambda p: FusionCase("aware", method="aware_ekf_rts", gps="xy", vo="velocity",
                                                 gps_period_frames=p, params={"sigma_vo": 0.1, **gate})),
        ("CTRV UKF (aware)", lambda p: FusionCase("ctrv", method="ctrv_ukf", gps="xy", vo="velocity",
                                                  gps_period_frames=p, params=aw)),
        ("CA EKF (aware)", lambda p: FusionCase("ca", method="ca_ekf", gps="xy", vo="velocity",
                                                gps_period_frames=p, params=aw)),
        ("particle (500)", lambda p: FusionCase("pf", method="particle", gps="xy", vo="velocity", gps_period_frames=p,
                                                params={"sigma_vo": 0.1, "n_particles": 500, "seed": 0,
                                                        "outlier_prob": 0.1 if outliers else 0.0})),
        ("pose graph (batch)", lambda p: FusionCase("pg", method="posegraph", gps="xy", vo="velocity",
                                                    gps_period_frames=p,
                                                    params={"loss": "soft_l1"} if outliers else {})),
    ]
    if full:
        out.append(("pose graph (window 30 s)",
                    lambda p: FusionCase("pgw", method="posegraph_window", gps="xy", vo="velocity",
                                         gps_period_frames=p, params={"window_s": 30.0})))
    return out


def beyond_rows(laps: float = 2.0, periods=(10, 50), scenarios=("loop", "straight", "loop+mp", "loop+restart"),
                full: bool = False,
                methods: list[str] | None = None, verbose: bool = True) -> list[dict]:
    """Run every method on every scenario and GPS period; returns one dict per row (see module doc)."""
    from bslam.fusion import run_case

    rows = []
    for sc in scenarios:
        for period in periods:
            gt, truth, inp = _scenario(sc, laps, int(period))
            for label, make in _methods(sc.endswith("+mp"), full):
                if methods and not any(m in label for m in methods):
                    continue
                c0 = time.process_time()
                case = make(int(period))
                res = run_case(case, inp)
                cpu = time.process_time() - c0
                r = res.rmse(gt)
                row = {"scenario": sc, "gps_period": int(period), "method": label, "rmse_x": r[0], "rmse_y": r[1],
                       "rmse_z": r[2], "rmse_xy": float(math.hypot(r[0], r[1])),
                       "scale_err_pct": None, "yaw_err_deg": None, "us_per_frame": 1e6 * cpu / len(gt)}
                if "scale_final" in res.extras:
                    row["scale_err_pct"] = 100.0 * (res.extras["scale_final"] / truth["scale"][-1] - 1.0)
                    # the yaw state corrects the filter's initial VO orientation: the first pose (orientation0
                    # "first_pose") or, by default, a level camera with the heading of the first VO+GNSS fit
                    o0 = res.meta.get("orientation0") or {}
                    off = 0.0
                    if isinstance(o0, dict) and o0.get("orientation0") == "gnss":
                        R = gt.T_world_cam[0][:3, :3]
                        off = o0["heading_deg"] - math.degrees(math.atan2(R[1, 2], R[0, 2]))
                    row["yaw_err_deg"] = (res.extras["yaw_final_deg"] + off - 8.0 + 180.0) % 360.0 - 180.0
                rows.append(row)
                if verbose:
                    print(f"  {sc:9s} P={period:3d} {label:26s} rmse_xy {row['rmse_xy']:.3f} m  "
                          f"{row['us_per_frame']:.0f} us/frame", flush=True)
    return rows


def observability_report(laps: float = 1.0) -> str:
    """Heading std before/after the first turn (yaw mode) and roll-about-travel std (full rotation)."""
    from bslam.fusion import FusionCase
    from bslam.fusion.aware_filter import run_aware_ekf
    from bslam.fusion.aware_model import AwareEKFConfig
    from bslam.fusion.inputs import fusion_arrays

    gt, truth, inp = _scenario("loop", laps, 50)
    head = np.unwrap(np.arctan2(np.gradient(gt.positions[:, 1]), np.gradient(gt.positions[:, 0])))
    k0 = int(np.argmax(np.abs(head - head[0]) > math.radians(1.0)))
    k1 = int(np.argmax(np.abs(head - head[0]) > math.radians(89.0)))
    k2 = int(np.argmax(np.abs(head - head[0]) > math.radians(91.0)))
    lines = [f"Observability on the loop (GPS every 50 frames): first turn frames {k0}..{k1}, second turn starts at {k2}"]
    for rot, axes in (("yaw", "xy"), ("full", "xyz")):
        a = fusion_arrays(inp, FusionCase("a", gps=axes, vo="velocity", gps_period_frames=50))
        cfg = AwareEKFConfig(rotation=rot, gnss_axes=axes, sigma_vo=0.1, sigma_rot0_deg=5.0)
        res = run_aware_ekf(a["t_s"], a["vo_pos"], a["gnss_pos"], a["gnss_cov"], R0=a["R0"], config=cfg)
        sz = res.rot_std_about_deg([0.0, 0.0, 1.0])
        ls = 100 * res.log_scale_std
        line = (f"  {rot:4s}: heading std {sz[0]:.2f} (prior) -> {sz[k0 - 1]:.2f} before turn -> {sz[k1]:.2f} after "
                f"-> {sz[-1]:.2f} deg at the end; scale std {ls[k0 - 1]:.2f}% -> {ls[k1]:.2f}% -> {ls[-1]:.2f}%")
        if rot == "full":
            sx = res.rot_std_about_deg([1.0, 0.0, 0.0])
            line += (f"\n        rotation about the first straight's direction (x): {sx[k0 - 1]:.2f} deg before the "
                     f"turn (prior 5.00), {sx[k2 - 1]:.2f} deg after the next straight, {sx[-1]:.2f} deg at the end")
        lines.append(line)
    return "\n".join(lines)


def main(argv=None) -> int:
    from bslam.eval.table import format_table

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--laps", type=float, default=2.0)
    ap.add_argument("--periods", default="10,50", help="GPS periods in frames, comma separated")
    ap.add_argument("--scenarios", default="loop,straight,loop+mp,loop+restart")
    ap.add_argument("--methods", default="", help="only methods whose label contains one of these (comma separated)")
    ap.add_argument("--full", action="store_true", help="add the sliding-window pose graph (slow)")
    a = ap.parse_args(argv)
    t0 = time.time()
    rows = beyond_rows(a.laps, [int(p) for p in a.periods.split(",")], a.scenarios.split(","), a.full,
                       [m for m in a.methods.split(",") if m] or None)
    cols = [("scenario", "scenario"), ("gps_period", "GPS period [frames]"), ("method", "method"),
            ("rmse_x", "RMSE x [m]"), ("rmse_y", "RMSE y [m]"), ("rmse_z", "RMSE z [m]"),
            ("scale_err_pct", "scale err [%]"), ("yaw_err_deg", "yaw err [deg]"), ("us_per_frame", "CPU [us/frame]")]
    print(format_table(rows, cols, digits=3,
                       title="Fusion beyond the paper (synthetic VO: scale 0.5, yaw 8 deg, drift 2e-4/m; GPS sigma 1 m, x,y)"))
    print()
    print(observability_report(min(a.laps, 1.0)))
    print(f"\n(total wall time {time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
