"""``bslam study STUDY.toml``: run a study (variants x seeds) on a local process pool or a Ray cluster."""

from __future__ import annotations

from bslam.cli._args import positive_int


def register(sub) -> None:
    from bslam.experiment.stages import STAGES

    p = sub.add_parser("study", help="run a study: an experiment swept over axes and seeds, tabulated and plotted",
                       description="Run a study (see experiments/studies/*.toml). Variants share one stage store: "
                                   "a render or VO that several variants need runs once; rerunning redoes nothing; "
                                   "an interrupted study resumes when the same command is run again.")
    p.add_argument("study", help="study TOML file; or 'report' to rebuild a study folder's tables and plots "
                                 "(bslam study report STUDY_DIR [--readme README.md])")
    p.add_argument("folder", nargs="?", default=None, help="with 'report': the study folder")
    p.add_argument("--readme", default=None, help="with 'report': rewrite this file's block between "
                   "<!-- bslam-study:NAME --> and <!-- /bslam-study:NAME --> (nothing else) with the table and plot")
    p.add_argument("--plot-to", default=None, help="with 'report --readme': where the plot goes (default: "
                   "docs/NAME.png beside the README)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local: a process pool on this machine (default); ray: Ray tasks (pip install 'bslam[ray]')")
    p.add_argument("--address", default=None,
                   help="Ray cluster address ('auto', 'ray://host:10001'); without it bslam starts a local Ray "
                        "instance that listens on 127.0.0.1 only")
    p.add_argument("--ray-dashboard", action="store_true",
                   help="start the local Ray instance with its dashboard (on 127.0.0.1; off by default)")
    p.add_argument("--workers", type=positive_int, default=None, help="local processes / CPUs of a local Ray instance "
                                                              "(default: this machine's CPUs)")
    p.add_argument("--threads", type=positive_int, default=None, help="threads of each local process (default: this "
                                                              "machine's CPUs // workers)")
    p.add_argument("--force", nargs="+", default=(), metavar="STAGE", choices=STAGES,
                   help=f"redo these stages once for every variant ({' '.join(STAGES)})")
    p.add_argument("--quiet", action="store_true", help="no per-task lines")
    p.set_defaults(func=_run)


def _report(args) -> int:
    from bslam.errors import BslamError
    from bslam.study import report

    if args.folder is None:
        raise BslamError("study report: give the study folder: bslam study report STUDY_DIR [--readme README.md]")
    out = report(args.folder, readme=args.readme, plot_to=args.plot_to)
    print(out["md"].read_text())
    print(f"tables: {out['csv']}, {out['md']}; plots: {len(out['plots'])}"
          + (f"; README block: {out['readme']}" if out["readme"] else ""))
    return 0


def _run(args) -> int:
    from bslam.errors import BslamError
    from bslam.study import run_refined

    if args.study == "report":
        return _report(args)
    if args.folder is not None or args.readme is not None or args.plot_to is not None:
        raise BslamError("study: a folder, --readme and --plot-to go with 'bslam study report STUDY_DIR'")
    res = run_refined(args.study, executor=args.executor, address=args.address, workers=args.workers,
                    force=tuple(args.force), verbose=not args.quiet, dashboard=args.ray_dashboard,
                    threads=args.threads)
    print()
    print(res.table)
    print(f"tables: {res.csv}, {res.md}; plots: {len(res.plots)} in {res.out_dir / 'plots'}; "
          f"recording: {res.rrd} (bslam view {res.rrd})")
    return 0
