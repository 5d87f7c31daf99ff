"""``bslam trajectory straight|loop ... --out FILE.tum``: write generated ground-truth trajectories."""

from __future__ import annotations

import json

from bslam.cli._args import positive_float, positive_int
from bslam.errors import InputError


def register(sub) -> None:
    p = sub.add_parser("trajectory", help="generate a camera trajectory and write it as TUM")
    kinds = p.add_subparsers(dest="kind", metavar="KIND", required=True)

    def common(q):
        q.add_argument("--speed", type=positive_float, default=1.6667, help="speed [m/s] (default 1.6667 = 6.7 cm/frame at 25 fps)")
        q.add_argument("--fps", type=positive_float, default=25.0, help="frame rate [1/s] (default 25)")
        q.add_argument("--height", type=float, default=1.5, help="camera height [m]")
        q.add_argument("--pitch", type=float, default=0.0, help="camera pitch [deg], positive up")
        q.add_argument("--out", required=True, help="output TUM file")

    s = kinds.add_parser("straight", help="straight line at constant velocity")
    s.add_argument("--length", type=float, default=None, help="length [m]")
    s.add_argument("--frames", type=positive_int, default=None, help="number of frames (instead of --length)")
    s.add_argument("--heading", type=float, default=0.0, help="direction of travel [deg] from +X")
    s.add_argument("--start", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"))
    s.add_argument("--camera-yaw", type=float, default=0.0, help="camera yaw relative to travel [deg]")
    common(s)
    s.set_defaults(func=_straight)

    lp = kinds.add_parser("loop", help="closed loop through waypoints with rounded corners")
    lp.add_argument("--waypoints", required=True,
                    help="JSON list of [x, y] corners, e.g. '[[0,0],[40,0],[40,30],[0,30]]'")
    lp.add_argument("--corner-radius", type=float, default=3.0, help="corner radius [m]")
    lp.add_argument("--laps", type=float, default=1.0)
    lp.add_argument("--frames", type=positive_int, default=None)
    lp.add_argument("--locked", action="store_true", help="keep the camera heading fixed (no rotation)")
    lp.add_argument("--locked-heading", type=float, default=None, help="heading [deg] when --locked")
    common(lp)
    lp.set_defaults(func=_loop)


def _write(traj, out) -> int:
    from bslam.trajectory import write_tum

    write_tum(out, traj)
    print(f"wrote {out}: {len(traj)} poses, {traj.duration_s:.3f} s, {traj.path_length_m():.3f} m")
    return 0


def _straight(args) -> int:
    from bslam.trajectory import straight

    if args.length is None and args.frames is None:
        raise InputError("bslam trajectory straight: give --length or --frames")
    tr = straight(length_m=args.length, n_frames=args.frames, speed_mps=args.speed, fps=args.fps,
                  start_xy=args.start, heading_deg=args.heading, height_m=args.height, pitch_deg=args.pitch,
                  camera_yaw_deg=args.camera_yaw)
    return _write(tr, args.out)


def _loop(args) -> int:
    from bslam.trajectory import loop

    try:
        wp = json.loads(args.waypoints)
    except json.JSONDecodeError as e:
        raise InputError(f"--waypoints: not valid JSON ({e.msg})") from None
    tr = loop(wp, speed_mps=args.speed, corner_radius_m=args.corner_radius, fps=args.fps, laps=args.laps,
              n_frames=args.frames, height_m=args.height, pitch_deg=args.pitch,
              orientation="locked" if args.locked else "follow", locked_heading_deg=args.locked_heading)
    return _write(tr, args.out)
