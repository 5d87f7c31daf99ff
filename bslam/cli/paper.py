"""``bslam paper reproduce FILE_OR_DIR --out DIR``: rerun the paper's KF on the authors' published files."""

from __future__ import annotations

from bslam.cli._args import positive_float

_SHOWN = [("label", "file"), ("max_diff_m", "max_diff_m"), ("rmse_x_m", "rmse_x"), ("rmse_y_m", "rmse_y"),
          ("rmse_z_m", "rmse_z"), ("stored_x", "stored_x"), ("stored_y", "stored_y"), ("stored_z", "stored_z"),
          ("joseph_rmse_x_m", "joseph_x"), ("joseph_rmse_y_m", "joseph_y"), ("joseph_rmse_z_m", "joseph_z")]


def register(sub) -> None:
    p = sub.add_parser("paper", help="the paper's published results: reproduce them from the authors' files")
    psub = p.add_subparsers(dest="paper_command", metavar="ACTION", required=True)
    r = psub.add_parser(
        "reproduce",
        help="run bslam's paper KF on the authors' per-frame files and compare with their stored estimates",
        description="Reads the authors' per-frame evaluation files (GSORF/Visual-GPS-SLAM, "
                    "02_Utilities/FusionLinearKalmanFilter/*.txt) as they are, runs bslam's paper KF with the "
                    "paper's conventions and its published covariance update, and writes per file the estimate "
                    "(TUM), max |bslam - stored| [m], the RMSE per axis over all frames, the authors' stored "
                    "value, the same with the Joseph update, and the paper's plot; plus paper_table.csv/.md. "
                    "Exit status 1 if any file differs from its stored estimate by more than 1e-5 m.")
    r.add_argument("path", metavar="FILE_OR_DIR", help="one authors' .txt file or a folder of them")
    r.add_argument("--out", required=True, metavar="DIR", help="output folder")
    r.add_argument("--fps", type=positive_float, default=None, help="frame rate of the files (default 25)")
    r.add_argument("--no-plots", action="store_true", help="skip the per-file figures")
    r.set_defaults(func=_reproduce)


def _reproduce(args) -> int:
    from bslam.eval.table import format_table
    from bslam.fusion.paper_files import PAPER_FPS, PAPER_TOLERANCE_M, reproduce_paper_files

    rows = reproduce_paper_files(args.path, args.out, fps=args.fps or PAPER_FPS, plots=not args.no_plots,
                                 echo=print)
    print()
    print(format_table(rows, _SHOWN, digits=3))
    bad = [r for r in rows if not r["ok"]]
    print(f"\n{len(rows)} file(s); {len(bad)} differ from the stored estimate by more than {PAPER_TOLERANCE_M:g} m; "
          f"wrote {args.out}/paper_table.csv and paper_table.md")
    return 1 if bad else 0
