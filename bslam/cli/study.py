"""``bslam study STUDY.toml``: run a study (variants x seeds) on a local process pool or a Ray cluster."""

from __future__ import annotations

from bslam.cli._args import positive_int


def register(sub) -> None:
    from bslam.experiment.stages import STAGES

    p = sub.add_parser("study", help="run a study: an experiment swept over axes and seeds, tabulated and plotted",
                       description="Run a study (see experiments/studies/*.toml). Variants share one stage store: "
                                   "a render or VO that several variants need runs once; rerunning redoes nothing; "
                                   "an interrupted study resumes when the same command is run again.")
    p.add_argument("study", help="study TOML file")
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


def _run(args) -> int:
    from bslam.study import run_study

    res = run_study(args.study, executor=args.executor, address=args.address, workers=args.workers,
                    force=tuple(args.force), verbose=not args.quiet, dashboard=args.ray_dashboard,
                    threads=args.threads)
    print()
    print(res.table)
    print(f"tables: {res.csv}, {res.md}; plots: {len(res.plots)} in {res.out_dir / 'plots'}; "
          f"recording: {res.rrd} (bslam view {res.rrd})")
    return 0
