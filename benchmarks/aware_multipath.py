"""The aware EKF on the gnss_receivers study's receivers, without rendering:
``python benchmarks/aware_multipath.py [--seeds 0-11 --frames 500 --models multipath --trace 0]``.

The drive is city_straight's (100 m street along +x from (5, -2), 1.5 m high, 1.67 m/s, 25 fps); the VO is
:func:`bslam.fusion.synthetic_vo` from the ground truth at 0.055 VO units per metre (the built-in VO's scale on
that street) with a 3 deg heading error, 0.1 %/m scale drift, 2 mm white position noise and a 2 mm/frame position
random walk (VO seed = the seed); the fixes are :func:`bslam.gnss.simulate_gnss` every ``--period`` frames at
sigma_h ``--sigma`` m, sigma_v 1.5 m (GNSS seed = 1000 + the seed), with the study's error models: ``white``,
``gauss-markov`` (1.5 m, 20 s), ``multipath`` (5 % of fixes, 8 sigma), ``outage`` (8-12 s).

Cases as the study's ``[set]`` runs them: GNSS x y z alone (paper KF, started at the first fix, sv 2),
the aware EKF (VO velocity, scale0 and heading from the first VO+GNSS fit, VO gate) and the same with a GNSS
gate. Per seed: the RMSE xy [m] of each, the first fit's heading [deg] (truth: 3) and scale [VO units/m] and
the outliers it left out, and the aware EKF's scale at frames 0, 100, 200, 400 and the last.
``--trace SEED`` prints that seed's aware EKF frame by frame (scale, its std, the heading, the GNSS
innovation and NIS) at the outliers and every 25th frame.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from bslam.fusion import FusionCase, FusionInputs, run_case
from bslam.fusion.synthetic import synthetic_vo
from bslam.gnss.simulate import GnssConfig, simulate_gnss
from bslam.trajectory import straight

MODELS = {
    "white": {},
    "gauss-markov": {"gm_sigma_h_m": 1.5, "gm_tau_s": 20.0},
    "multipath": {"multipath_prob": 0.05, "multipath_scale": 8.0},
    "outage": {"outages": ((8.0, 12.0),)},
}
CASES = {
    "gnss": FusionCase("gnss", method="paper_kf", gps="xyz", vo="none", params={"start": "gnss", "sv": 2.0}),
    "aware": FusionCase("aware", method="aware_ekf", gps="xyz", vo="velocity",
                        params={"scale0": "gnss", "gate_vo": "reject"}),
    "gated": FusionCase("gated", method="aware_ekf", gps="xyz", vo="velocity",
                        params={"scale0": "gnss", "gate_vo": "reject", "gate": "reject"}),
}


def scenario(seed: int, frames: int, period: int, sigma: float, model: str):
    """``(gt, truth, FusionInputs)`` of one seed (see the module docstring)."""
    gt = straight(n_frames=frames, speed_mps=1.6667, fps=25.0, start_xy=(5.0, -2.0), height_m=1.5)
    T_vo, truth = synthetic_vo(gt, scale=0.055, yaw_deg=3.0, scale_drift_per_m=1e-3, noise_pos_m=0.002,
                               walk_pos_m=0.002, rng=np.random.default_rng(seed))
    cfg = GnssConfig(period_frames=period, sigma_h_m=sigma, sigma_v_m=1.5, **MODELS[model])
    fixes = simulate_gnss(gt, cfg, rng=np.random.default_rng(1000 + seed))
    return gt, truth, FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T_vo, gt=gt)


def rmse_xy(result, gt) -> float:
    return float(np.sqrt(np.mean(np.sum(result.position_errors(gt)[:, :2] ** 2, axis=1))))


def trace(seed: int, args) -> None:
    from bslam.fusion.aware_ekf import AwareEKFMethod
    from bslam.fusion.aware_filter import run_aware_ekf

    gt, truth, inp = scenario(seed, args.frames, args.period, args.sigma, args.models[0])
    method = AwareEKFMethod(CASES["aware"])
    a, cfg, cov = method.prepare(inp)
    print(f"seed {seed}: first fit {a['orientation0']}")
    res = run_aware_ekf(a["t_s"], a["vo_pos"], a["gnss_pos"], cov, R0=a["R0"], config=cfg)
    nu, _ = res.innovations["gps"]
    out = np.zeros(len(gt), dtype=bool)
    out[inp.gnss.frame[inp.gnss.outlier]] = True
    err = np.linalg.norm(res.positions[:, :2] - gt.positions[:, :2], axis=1)
    v = res.velocities
    for k in range(len(gt)):
        if k % 25 == 0 or out[k]:
            print(f"{k:4d} {'OUT' if out[k] else '   '} s={res.scale[k]:.4f} sd_log_s={res.log_scale_std[k]:.3f} "
                  f"yaw={res.yaw_deg[k]:+7.1f} sd_yaw={res.yaw_std_deg[k]:5.1f} vx={v[k, 0]:+.2f} "
                  f"nu_xy=({nu[k, 0]:+6.2f},{nu[k, 1]:+6.2f}) nis={res.nis_gnss[k]:7.1f} "
                  f"sd_x={math.sqrt(res.P[k, 0, 0]):.2f} err_xy={err[k]:.2f} (true s {truth['scale'][k]:.4f})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-11", help="seeds: a-b or a,b,c")
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--period", type=int, default=1, help="GNSS period [frames]")
    ap.add_argument("--sigma", type=float, default=2.0, help="GNSS sigma_h [m]")
    ap.add_argument("--models", default="multipath", help=f"comma-separated of {sorted(MODELS)}")
    ap.add_argument("--trace", type=int, default=None, help="print this seed's aware EKF frame by frame")
    args = ap.parse_args(argv)
    args.models = args.models.split(",")
    if args.trace is not None:
        trace(args.trace, args)
        return 0
    if "-" in args.seeds:
        a, b = (int(v) for v in args.seeds.split("-"))
        seeds = list(range(a, b + 1))
    else:
        seeds = [int(v) for v in args.seeds.split(",")]
    for model in args.models:
        print(f"# {model}: period {args.period} frames, sigma_h {args.sigma} m, {args.frames} frames")
        print("seed  gnss   aware  gated | fit heading  scale  left out | aware scale 0 / 100 / 200 / 400 / last")
        tot = {k: [] for k in CASES}
        for seed in seeds:
            gt, truth, inp = scenario(seed, args.frames, args.period, args.sigma, model)
            res = {k: run_case(c, inp) for k, c in CASES.items()}
            r = {k: rmse_xy(v, gt) for k, v in res.items()}
            for k in r:
                tot[k].append(r[k])
            o = res["aware"].meta["orientation0"]
            s = res["aware"].extras["scale"]
            ks = [k for k in (0, 100, 200, 400) if k < len(s)] + [len(s) - 1]
            print(f"{seed:4d} {r['gnss']:6.3f} {r['aware']:6.3f} {r['gated']:6.3f} | {o['heading_deg']:+8.1f} "
                  f"{o['vo_units_per_m'] or float('nan'):7.4f} {o.get('n_outliers', '-'):>4} of "
                  f"{o['n_fixes']:<4} | " + " / ".join(f"{s[k]:.4f}" for k in ks)
                  + f"  (truth {truth['scale'][-1]:.4f})")
        print("mean " + " ".join(f"{np.mean(v):6.3f}" for v in tot.values()) + "   (gnss aware gated)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
