"""``bslam vo SEQ_DIR --backend NAME --out vo.tum``: run a VO backend on a sequence folder.

SEQ_DIR may be in any layout :mod:`bslam.datasets` reads (:data:`bslam.datasets.registry.LAYOUTS`: bslam's own,
TUM-mono / DSO, EuRoC MAV, KITTI odometry; detected, ``--layout`` names it).
"""

from __future__ import annotations

import json

from bslam.cli._args import positive_float
from bslam.datasets.registry import LAYOUTS
from bslam.errors import InputError


def register(sub) -> None:
    p = sub.add_parser("vo", help="run visual odometry (builtin, upstream DSO, ...) on a sequence folder")
    p.add_argument("seq_dir", metavar="SEQ_DIR", nargs="?",
                   help="sequence folder: " + "; ".join(f"{lay.title} ({lay.wants})" for lay in LAYOUTS))
    p.add_argument("--layout", help=f"the folder's layout: {', '.join(lay.name for lay in LAYOUTS)} (default: detected)")
    p.add_argument("--backend", default="builtin", help="VO backend name (default builtin; see --list-backends)")
    p.add_argument("--out", help="result TUM file; sidecars <stem>_frames.csv, <stem>_meta.json next to it")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="backend setting (VALUE parsed as JSON when it is, else a string); repeatable")
    p.add_argument("--dso-bin", help="upstream: path of dso_dataset (else $BSLAM_DSO_BIN, else PATH)")
    p.add_argument("--preset", type=int, help="upstream: DSO preset 0..3")
    p.add_argument("--mode", type=int, help="upstream: DSO mode (default 0 with photometric calibration, else 1)")
    p.add_argument("--timeout", type=positive_float, help="upstream: time limit [s]")
    p.add_argument("--interpolate", action="store_true",
                   help="upstream: fill frames between reported keyframes (flagged INTERPOLATED)")
    p.add_argument("--force", action="store_true", help="run again even if --out holds a result of the same run")
    p.add_argument("--list-backends", action="store_true", help="print the available backends and exit")
    p.set_defaults(func=_run)


def parse_settings(pairs: list[str]) -> dict:
    """``['a=1', 'b=x']`` -> ``{'a': 1, 'b': 'x'}`` (JSON values where they parse)."""
    out = {}
    for s in pairs:
        if "=" not in s:
            raise InputError(f"--set {s!r}: expected KEY=VALUE")
        k, v = s.split("=", 1)
        k = k.strip()
        if not k.isidentifier():
            raise InputError(f"--set {s!r}: key must be a name")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def _run(args) -> int:
    from bslam.dso import backend_names, run_vo

    if args.list_backends:
        print("\n".join(backend_names()))
        return 0
    if not args.seq_dir or not args.out:
        raise InputError("bslam vo: give SEQ_DIR and --out FILE.tum")
    settings = parse_settings(args.set)
    for flag, key in (("dso_bin", "dso_bin"), ("preset", "preset"), ("mode", "mode"), ("timeout", "timeout_s")):
        v = getattr(args, flag)
        if v is not None:
            settings[key] = v
    if args.interpolate:
        settings["interpolate"] = True
    from bslam.datasets import describe_sequence, open_sequence

    seq = open_sequence(args.seq_dir, layout=args.layout)
    print(describe_sequence(seq))
    res = run_vo(seq, backend=args.backend, settings=settings, out=args.out, resume=not args.force)
    print(res.summary())
    gt = seq.ground_truth
    if gt is not None and len(gt) == len(res.t_s) and res.tracked.any():
        from bslam.dso.accuracy import describe_accuracy, vo_accuracy

        print(describe_accuracy(vo_accuracy(res, gt.T_world_cam)))
    for note in res.meta.get("notes", []):
        print(f"note: {note}")
    local = res.meta.get("doubtful", {}).get("frames") or []
    if local:
        print(f"note: {len(local)} frame(s) DOUBTFUL (their pose contradicts the neighbouring poses; "
              f"not in {args.out}, listed in its _frames.csv): {local}")
    wrong_map = [r for r in res.meta.get("first_map", {}).get("segments", []) if r.get("verdict") == "wrong"]
    if "resumed_from" in res.meta:
        print(f"nothing to do: the result of the same run found in {args.out} (same backend, settings and "
              "frames); --force runs again")
    else:
        print(f"wrote {args.out}")
    if not res.tracked.any():
        import sys

        why = res.meta.get("init_failure") or ("its first map is wrong (the scale moved against the true motion; "
                                               "see the note above), so no pose is reported as tracked"
                                               if wrong_map else "the backend reported no pose")
        print(f"warning: no frame tracked: {why}", file=sys.stderr)
        return 1
    return 0
