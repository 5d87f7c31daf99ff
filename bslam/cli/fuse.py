"""``bslam fuse --gt GT.tum --gnss gnss.csv [--vo vo.tum] --case ... --out DIR``: the paper's KF fusion cases."""

from __future__ import annotations

import datetime as _dt

from bslam.errors import InputError

_CASES = ("gps", "vo-position", "vo-aligned", "vo-velocity", "gps-period-sweep")


def register(sub) -> None:
    p = sub.add_parser("fuse", help="fuse GNSS (+ VO) with the paper's Kalman filter; writes estimate + metrics")
    p.add_argument("--gt", required=True, metavar="GT.tum",
                   help="ground truth, TUM or a Blender camera JSON export (defines the frames)")
    p.add_argument("--gnss", default=None, metavar="FILE",
                   help="GNSS fixes: bslam CSV or NMEA 0183 (required unless --no-gps)")
    p.add_argument("--vo", default=None, metavar="vo.tum",
                   help="VO poses (TUM, VO frame); a 'bslam vo' result's vo_frames.csv/vo_meta.json beside it are "
                        "read automatically (status, tracking segments)")
    p.add_argument("--vo-frames", default=None, metavar="vo_frames.csv",
                   help="the VO's frames file (frame,t_s,status,is_keyframe,segment, as 'bslam vo' writes) for a "
                        "--vo TUM file without its sidecars: each tracking segment is placed on its own")
    p.add_argument("--vo-placement", choices=("causal", "oracle"), default="causal",
                   help="VO segments after a restart: chained from the previous one and re-anchored/re-opened "
                        "by the filter (default), or at their ground-truth first poses (oracle)")
    p.add_argument("--case", required=True, choices=_CASES, help="the paper's test case")
    p.add_argument("--gps-period-frames", type=int, default=1, help="use a GPS fix every N frames (default 1)")
    p.add_argument("--initialized", action="store_true", help="start from the ground-truth state instead of 0")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--method", default="paper_kf", help="registered fusion method (default paper_kf)")
    p.add_argument("--gps-axes", choices=("xy", "xyz"), default="xy", help="GPS measures x, y (paper) or x, y, z")
    p.add_argument("--sigma-gps", type=float, default=None, help="GPS sigma [m] (paper 1.0)")
    p.add_argument("--sigma-vo", type=float, default=None, help="VO sigma (paper 5.0)")
    p.add_argument("--sv", type=float, default=None, help="process noise sv (paper 0.2)")
    p.add_argument("--process-noise", choices=("paper", "textbook"), default=None)
    p.add_argument("--update", choices=("joseph", "paper", "standard"), default=None,
                   help="covariance update (default joseph; 'paper' drops K R K^T like the published code)")
    p.add_argument("--gps-r", choices=("sigma", "reported"), default=None,
                   help="GPS R from --sigma-gps or from each fix's reported covariance")
    p.add_argument("--align-frames", type=int, default=None, help="vo-aligned: fit on the first K frames only")
    p.add_argument("--lever-arm", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="antenna position in the camera frame [m]: GPS fixes are corrected to the camera")
    p.add_argument("--lever-arm-orientation", choices=("vo", "oracle", "gt"), default=None,
                   help="camera orientation used for --lever-arm: the VO's placed in the world (default) or the "
                        "ground truth of every frame ('oracle'; 'gt' is the old name)")
    p.add_argument("--gnss-epoch", default=None,
                   help="NMEA: UTC time (ISO 8601) of t = 0 (default bslam's writer epoch 2019-02-25T12:00:00Z)")
    p.add_argument("--origin", type=float, nargs=3, default=None, metavar=("LAT", "LON", "ALT"),
                   help="ENU origin of the world (WGS84); default: a bslam CSV's origin line, else bslam's "
                        "default origin (lat 52.4064 lon 16.9252 alt 100 m, the one 'bslam gnss' uses) - also "
                        "for NMEA logs and lat/lon-only CSVs; the origin used is printed")
    p.add_argument("--periods", default=None, help="gps-period-sweep: comma-separated periods in frames")
    p.add_argument("--no-gps", action="store_true", help="GPS off: no GNSS updates (VO only; --gnss not needed)")
    p.add_argument("--conventions", choices=("bslam", "paper"), default=None,
                   help="paper: no update at the first frame, VO taken as world-placed, start from --x0 (default 0) "
                        "with zero velocity, as the paper's published code (default bslam)")
    p.add_argument("--x0", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="start position [m] with zero velocity (default 0; excludes --initialized)")
    p.add_argument("--sigma-x0", type=float, default=None, help="initial position sigma [m] (paper 0.02)")
    p.add_argument("--sigma-v0", type=float, default=None, help="initial velocity sigma [m/s] (paper 0.4)")
    p.add_argument("--vo-frame", choices=("first-camera", "world"), default=None,
                   help="VO placement: placed with the first ground-truth camera pose (bslam default), or already "
                        "in world axes and scale (the paper's files; default with --conventions paper)")
    p.add_argument("--vo-velocity-first", choices=("zero", "skip"), default=None,
                   help="VO velocity at the first frame: 0 (paper, default) or no update")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from bslam.fusion.cases import SWEEP_PERIODS_FRAMES, fuse_files
    from bslam.gnss import GeodeticOrigin

    params = {k: v for k, v in (("sigma_gps_m", args.sigma_gps), ("sigma_vo", args.sigma_vo), ("sv", args.sv),
                                ("process_noise", args.process_noise), ("update", args.update),
                                ("gps_r", args.gps_r), ("align_frames", args.align_frames),
                                ("lever_arm_cam", tuple(args.lever_arm) if args.lever_arm else None),
                                ("lever_arm_orientation", args.lever_arm_orientation),
                                ("conventions", args.conventions), ("x0_m", tuple(args.x0) if args.x0 else None),
                                ("sigma_x0_m", args.sigma_x0), ("sigma_v0_mps", args.sigma_v0),
                                ("vo_frame", args.vo_frame), ("vo_velocity_first", args.vo_velocity_first))
              if v is not None}
    if args.gnss is None and not args.no_gps:
        raise InputError("--gnss is required (or --no-gps to run without GPS updates)")
    if args.no_gps and args.case == "gps-period-sweep":
        raise InputError("--case gps-period-sweep needs GPS (drop --no-gps)")
    epoch = None
    if args.gnss_epoch:
        try:
            epoch = _dt.datetime.fromisoformat(args.gnss_epoch.replace("Z", "+00:00"))
        except ValueError:
            raise InputError(f"--gnss-epoch: not an ISO 8601 time: {args.gnss_epoch!r}") from None
        if epoch.tzinfo is None:
            epoch = epoch.replace(tzinfo=_dt.UTC)
    periods = SWEEP_PERIODS_FRAMES
    if args.periods:
        try:
            periods = tuple(int(x) for x in args.periods.split(","))
        except ValueError:
            raise InputError(f"--periods: expected comma-separated integers, got {args.periods!r}") from None
    if args.vo is None and args.case in ("vo-position", "vo-aligned", "vo-velocity"):
        raise InputError(f"--case {args.case} needs --vo")
    m = fuse_files(args.gt, None if args.no_gps else args.gnss, args.out, case=args.case, vo_path=args.vo,
                   gps_period_frames=args.gps_period_frames, initialized=args.initialized, method=args.method,
                   gps="none" if args.no_gps else args.gps_axes, params=params, gnss_epoch=epoch, sweep_periods=periods,
                   gnss_origin=GeodeticOrigin(*args.origin) if args.origin else None, vo_frames_path=args.vo_frames,
                   vo_placement=args.vo_placement)
    print(f"GNSS ENU origin: {m['inputs'].get('gnss_origin', '?')}")
    if args.case != "gps-period-sweep":
        r = m["rmse_m"]
        print(f"{m['case']}: RMSE x {r['x']:.3f} m, y {r['y']:.3f} m, z {r['z']:.3f} m over {m['n_frames']} frames; "
              f"mean NEES ({m['nees_position']['axes']}) {m['nees_position']['mean']:.2f}; wrote {args.out}")
    return 0
