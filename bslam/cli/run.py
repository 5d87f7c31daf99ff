"""``bslam run EXPERIMENT.toml``: run an experiment's stages into its run folder (cached, resumable)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("run", help="run an experiment (TOML): render -> VO -> GNSS -> fusion -> evaluation -> logging",
                       description="Run an experiment. Stages whose inputs did not change are reused; an "
                                   "interrupted run resumes when the same command is run again.")
    p.add_argument("experiment", help="experiment TOML file (see experiments/*.toml)")
    p.add_argument("--out", default=None, help="run folder (default: the experiment's 'output')")
    p.add_argument("--force", nargs="*", default=None, metavar="STAGE",
                   help="take the run folder over even if another experiment claimed it or it is a non-empty "
                        "folder that is not a run folder (its files that this run writes are replaced); with "
                        "stage names, also redo these stages even if their inputs did not change "
                        "(trajectory render vo gnss fusion evaluation logging)")
    p.add_argument("--quiet", action="store_true", help="no per-stage lines")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from bslam.experiment import run
    from bslam.experiment.demo import format_report

    res = run(args.experiment, run_dir=args.out, verbose=not args.quiet, progress=not args.no_progress,
              force=tuple(args.force or ()), take_over=args.force is not None)
    print()
    print(format_report(res))
    return 0
