"""``bslam demo``: the default experiment on a shipped world, ending with the summary table and file paths."""

from __future__ import annotations

from bslam.cli._args import non_negative_int, positive_int


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the demo experiment (two city corners, built-in VO, the paper's cases and "
                                    "bslam's answer, GPS sweep)",
                       description="Render 12 s (two corners) of a shipped city world, run the built-in VO, simulate "
                                   "GNSS, fuse with the paper's cases 1-4 as published (x0 = 0) and as a real system "
                                   "would run (from the first GNSS fix), with the aware EKF and its RTS smoother, "
                                   "sweep the GPS period, check consistency against Monte Carlo bounds, and write "
                                   "plots and a Rerun recording. The experiment is bslam/experiment/demo.toml.")
    p.add_argument("--out", default=None, help="run folder (default: runs/demo)")
    p.add_argument("--frames", type=positive_int, default=None, help="number of frames (default 300 = 12 s)")
    p.add_argument("--monte-carlo-runs", type=non_negative_int, default=None, help="Monte Carlo runs per case (default 50)")
    p.add_argument("--width", type=positive_int, default=None, help="image width [px] (default 424)")
    p.add_argument("--height", type=positive_int, default=None, help="image height [px] (default 320)")
    p.add_argument("--spp", type=positive_int, default=None, help="samples per pixel (default 4, denoised)")
    p.add_argument("--force", nargs="+", default=(), metavar="STAGE", help="redo these stages")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_demo)


def _demo(args) -> int:
    from bslam.experiment.demo import demo, format_report

    res = demo(args.out, frames=args.frames, monte_carlo_runs=args.monte_carlo_runs, width=args.width,
               height=args.height, spp=args.spp, verbose=not args.quiet, force=tuple(args.force))
    print()
    print(format_report(res))
    return 0
