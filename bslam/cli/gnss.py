"""``bslam gnss GT.tum --out gnss.csv [...]``: simulate GNSS fixes along a ground-truth trajectory."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("gnss", help="simulate GNSS fixes from a ground-truth trajectory (CSV, NMEA, GPX)")
    p.add_argument("gt", metavar="GT.tum", help="ground-truth trajectory (TUM, or a Blender camera JSON export)")
    p.add_argument("--out", required=True, help="output CSV (t, e, n, u, covariance, lat/lon/alt)")
    p.add_argument("--nmea", default=None, metavar="FILE", help="also write NMEA 0183 (GGA + GST + RMC)")
    p.add_argument("--gpx", default=None, metavar="FILE", help="also write GPX 1.1")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same fixes)")
    g = p.add_argument_group("timing")
    g.add_argument("--period-frames", type=int, default=1, help="a fix every N frames (default 1)")
    g.add_argument("--phase-frames", type=int, default=0, help="first fix at this frame")
    g.add_argument("--rate-hz", type=float, default=None, help="fix rate [Hz] instead of --period-frames")
    g.add_argument("--latency", type=float, default=0.0, help="fix latency [s] (stamp = time of validity + latency)")
    g.add_argument("--lever-arm", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "Z"),
                   help="antenna position in the camera frame (CV axes) [m]")
    e = p.add_argument_group("errors [m]")
    e.add_argument("--sigma-h", type=float, default=1.0, help="white noise std, east and north (default 1.0)")
    e.add_argument("--sigma-v", type=float, default=2.0, help="white noise std, up (default 2.0)")
    e.add_argument("--bias", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("E", "N", "U"))
    e.add_argument("--gm-sigma-h", type=float, default=0.0, help="Gauss-Markov std, horizontal")
    e.add_argument("--gm-sigma-v", type=float, default=0.0, help="Gauss-Markov std, vertical")
    e.add_argument("--gm-tau", type=float, default=30.0, help="Gauss-Markov correlation time [s]")
    e.add_argument("--rw-sigma-h", type=float, default=0.0, help="random walk, horizontal [m/sqrt(s)]")
    e.add_argument("--rw-sigma-v", type=float, default=0.0, help="random walk, vertical [m/sqrt(s)]")
    e.add_argument("--multipath-prob", type=float, default=0.0, help="probability of a multipath outlier")
    e.add_argument("--multipath-scale", type=float, default=10.0, help="outlier std as a multiple of the white std")
    e.add_argument("--outage", type=float, nargs=2, action="append", default=[], metavar=("START", "END"),
                   help="no fixes in [START, END) seconds (repeatable)")
    e.add_argument("--reported-sigma-h", type=float, default=None, help="sigma the receiver reports, horizontal")
    e.add_argument("--reported-sigma-v", type=float, default=None, help="sigma the receiver reports, vertical")
    p.add_argument("--origin", type=float, nargs=3, default=None, metavar=("LAT", "LON", "ALT"),
                   help="geodetic origin of the world ENU frame (WGS84 deg, deg, m)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from bslam.gnss import GeodeticOrigin, GnssConfig
    from bslam.gnss.fixes import DEFAULT_ORIGIN
    from bslam.gnss.pipeline import simulate_gnss_files

    cfg = GnssConfig(
        period_frames=args.period_frames, phase_frames=args.phase_frames, rate_hz=args.rate_hz,
        latency_s=args.latency, lever_arm_cam=tuple(args.lever_arm), sigma_h_m=args.sigma_h,
        sigma_v_m=args.sigma_v, bias_enu_m=tuple(args.bias), gm_sigma_h_m=args.gm_sigma_h,
        gm_sigma_v_m=args.gm_sigma_v, gm_tau_s=args.gm_tau, rw_sigma_h_m=args.rw_sigma_h,
        rw_sigma_v_m=args.rw_sigma_v, multipath_prob=args.multipath_prob, multipath_scale=args.multipath_scale,
        outages=tuple(tuple(w) for w in args.outage), reported_sigma_h_m=args.reported_sigma_h,
        reported_sigma_v_m=args.reported_sigma_v,
        origin=GeodeticOrigin(*args.origin) if args.origin else DEFAULT_ORIGIN,
    )
    fixes = simulate_gnss_files(args.gt, args.out, cfg, seed=args.seed, nmea=args.nmea, gpx=args.gpx)
    extra = "".join(f", {k} {v}" for k, v in (("nmea", args.nmea), ("gpx", args.gpx)) if v)
    print(f"wrote {args.out}: {len(fixes)} fixes, {int(fixes.outlier.sum())} multipath outliers{extra}")
    return 0
