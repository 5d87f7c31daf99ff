"""``bslam export SEQ_DIR --format euroc|tum-mono|kitti|rosbag2|mcap --out DIR``: a sequence in other systems' layouts."""

from __future__ import annotations

FORMATS = ("euroc", "tum-mono", "kitti", "rosbag2", "mcap")  # = bslam.dso.export.EXPORT_FORMATS (kept literal: fast --help)


def register(sub) -> None:
    p = sub.add_parser("export", help="write a sequence in the EuRoC, TUM monoVO or KITTI odometry layout, or as a ROS 2 bag / MCAP")
    p.add_argument("seq_dir", metavar="SEQ_DIR", help="sequence folder")
    p.add_argument("--format", required=True, choices=FORMATS, dest="fmt")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--zip", action="store_true", help="tum-mono: images.zip instead of images/")
    p.add_argument("--no-photometric", action="store_true", help="tum-mono: leave out pcalib.txt / vignette.png")
    p.add_argument("--t0-ns", type=int, default=None,
                   help="euroc, rosbag2, mcap: nanoseconds added to every stamp (default 2025-01-01T00:00:00Z, "
                        "bslam.dso.export.DEFAULT_T0_NS)")
    p.add_argument("--kitti-name", default="00", help="kitti: sequence name (default 00)")
    p.add_argument("--imu", default=None, metavar="CSV",
                   help="euroc, kitti, rosbag2, mcap: IMU CSV (default: the run folder's imu/imu.csv when present)")
    p.add_argument("--gnss", default=None, metavar="CSV",
                   help="rosbag2/mcap: GNSS CSV (default: the run folder's gnss/fixes.csv when present)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from bslam.dso.export import export_sequence
    from bslam.errors import InputError

    opts = {}
    t0 = {} if args.t0_ns is None else {"t0_ns": args.t0_ns}  # None: the library's default epoch
    if args.fmt == "tum-mono":
        opts["images"] = "zip" if args.zip else "folder"
        if args.no_photometric:
            opts["photometric"] = False
    elif args.fmt == "euroc":
        opts.update(**t0, imu=args.imu)
    elif args.fmt == "kitti":
        opts.update(name=args.kitti_name, imu=args.imu)
    elif args.fmt in ("rosbag2", "mcap"):
        opts.update(**t0, imu=args.imu, gnss=args.gnss)
    given = {"--imu": args.imu, "--gnss": args.gnss, "--zip": args.zip or None, "--no-photometric":
             args.no_photometric or None, "--t0-ns": args.t0_ns or None,
             "--kitti-name": None if args.kitti_name == "00" else args.kitti_name}
    takes = {"euroc": {"--imu", "--t0-ns"}, "kitti": {"--imu", "--kitti-name"}, "tum-mono": {"--zip", "--no-photometric"},
             "rosbag2": {"--imu", "--gnss", "--t0-ns"}, "mcap": {"--imu", "--gnss", "--t0-ns"}}[args.fmt]
    ignored = sorted(k for k, v in given.items() if v is not None and k not in takes)
    if ignored:  # an option the format does not use is refused, not silently dropped
        raise InputError(f"--format {args.fmt} does not use {', '.join(ignored)} (it takes "
                         f"{', '.join(sorted(takes))})")
    paths = export_sequence(args.seq_dir, args.fmt, args.out, **opts)
    for k, v in paths.items():
        print(f"{k}: {v}")
    return 0
