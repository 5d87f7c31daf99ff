"""``bslam export SEQ_DIR --format FORMAT --out DIR``: a sequence in other systems' layouts (the formats of
:data:`bslam.datasets.registry.EXPORT_FORMATS`)."""

from __future__ import annotations

from bslam.datasets.registry import EXPORT_FORMATS, FORMATS, get_format

#: export option -> the flag that sets it (the options a format takes: its registry entry)
_FLAGS = {"images": "--zip", "photometric": "--no-photometric", "t0_ns": "--t0-ns", "name": "--kitti-name",
          "imu": "--imu", "gnss": "--gnss"}


def _takers(option: str) -> str:
    """The export formats that take ``option``, for the help texts."""
    return ", ".join(f for f in EXPORT_FORMATS if option in get_format(f).options)


def register(sub) -> None:
    titles = [f.title for f in FORMATS if f.writes]
    p = sub.add_parser("export", help=f"write a sequence as {', '.join(titles[:-1])} or {titles[-1]}")
    p.add_argument("seq_dir", metavar="SEQ_DIR", help="sequence folder (any layout bslam reads)")
    p.add_argument("--format", required=True, choices=EXPORT_FORMATS, dest="fmt")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--zip", action="store_true", help=f"{_takers('images')}: images.zip instead of images/")
    p.add_argument("--no-photometric", action="store_true",
                   help=f"{_takers('photometric')}: leave out pcalib.txt / vignette.png")
    p.add_argument("--t0-ns", type=int, default=None,
                   help=f"{_takers('t0_ns')}: nanoseconds added to every stamp (default 2025-01-01T00:00:00Z, "
                        "bslam.datasets.common.DEFAULT_T0_NS)")
    p.add_argument("--kitti-name", default="00", help=f"{_takers('name')}: sequence name (default 00)")
    p.add_argument("--imu", default=None, metavar="CSV",
                   help=f"{_takers('imu')}: IMU CSV (default: the run folder's imu/imu.csv when present)")
    p.add_argument("--gnss", default=None, metavar="CSV",
                   help=f"{_takers('gnss')}: GNSS CSV (default: the run folder's gnss/fixes.csv when present)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from bslam.datasets.registry import export_sequence
    from bslam.errors import InputError

    form = get_format(args.fmt)
    values = {"images": "zip" if args.zip else "folder", "photometric": False if args.no_photometric else None,
              "t0_ns": args.t0_ns, "name": args.kitti_name, "imu": args.imu, "gnss": args.gnss}
    # None: the library's default (the default epoch, photometric files when present); imu / gnss None: the run
    # folder's files, which is the writers' default too, so they are passed as they are
    opts = {k: v for k, v in values.items() if k in form.options and (v is not None or k in ("imu", "gnss"))}
    given = {"--imu": args.imu, "--gnss": args.gnss, "--zip": args.zip or None, "--no-photometric":
             args.no_photometric or None, "--t0-ns": args.t0_ns or None,
             "--kitti-name": None if args.kitti_name == "00" else args.kitti_name}
    takes = {_FLAGS[o] for o in form.options if o in _FLAGS}
    ignored = sorted(k for k, v in given.items() if v is not None and k not in takes)
    if ignored:  # an option the format does not use is refused, not silently dropped
        raise InputError(f"--format {args.fmt} does not use {', '.join(ignored)} (it takes "
                         f"{', '.join(sorted(takes))})")
    paths = export_sequence(args.seq_dir, args.fmt, args.out, **opts)
    for k, v in paths.items():
        print(f"{k}: {v}")
    return 0
