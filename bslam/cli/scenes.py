"""``bslam scenes list|build|info``: the shipped worlds and any Mitsuba XML."""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("scenes", help="list, (re)build or inspect worlds")
    cmds = p.add_subparsers(dest="scenes_cmd", metavar="CMD", required=True)

    ls = cmds.add_parser("list", help="shipped worlds: sizes on disk, default trajectory length and frames")
    ls.add_argument("--dir", default=None, help="scenes folder (default: the shipped one)")
    ls.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ls.set_defaults(func=_list)

    b = cmds.add_parser("build", help="regenerate worlds (deterministic: same seed, same bytes)")
    b.add_argument("--out", default=None, help="output folder (default: the shipped scenes/ folder)")
    b.add_argument("--names", nargs="+", default=None, help="worlds to build (default: all)")
    b.add_argument("--seed", type=int, default=0, help="layout and texture seed (default 0)")
    b.set_defaults(func=_build)

    i = cmds.add_parser("info", help="load a world or XML and print what bslam sees (up-axis, camera, bounds)")
    i.add_argument("scene", help="shipped world name or path to a Mitsuba XML")
    i.add_argument("--up-axis", choices=("z", "y"), default=None, help="override the up-axis rule")
    i.set_defaults(func=_info)

    v = cmds.add_parser("preview", help="render one auto-exposed view of a world's trajectory to a PNG")
    v.add_argument("scene", help="shipped world name or path to a Mitsuba XML")
    v.add_argument("--out", required=True, help="output PNG")
    v.add_argument("--frame", type=int, default=0, help="trajectory frame (default 0)")
    v.add_argument("--trajectory", default=None, help="TUM file or Blender camera JSON export (default: the world's "
                                                      "own trajectory, else the XML's camera)")
    v.add_argument("--width", type=int, default=320, help="image width [px] (default 320)")
    v.add_argument("--height", type=int, default=None, help="image height [px] (default: the XML camera's aspect)")
    v.add_argument("--spp", type=int, default=64,
                   help="samples per pixel (default 64; the ldsampler takes powers of 4 and rounds others up)")
    v.add_argument("--yaw", type=float, default=0.0, help="turn the camera left by this many degrees")
    v.add_argument("--sun", type=float, nargs=2, default=None, metavar=("AZ", "EL"), help="sun azimuth, elevation [deg]")
    v.add_argument("--up-axis", choices=("z", "y"), default=None)
    v.set_defaults(func=_preview)


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB"


def _list(args) -> int:
    from bslam.scenes import list_scenes

    rows = list_scenes(args.dir)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'name':<15} {'built':<6} {'world':>9} {'+textures':>10} {'triangles':>10} {'trajectory':>10} "
          f"{'length':>9} {'frames@25':>9} {'duration':>9}")
    for r in rows:
        if "trajectory" not in r:
            print(f"{r['name']:<15} {'no':<6}  (run `bslam scenes build`)")
            continue
        t = r["trajectory"]
        print(f"{r['name']:<15} {'yes' if r['built'] else 'no':<6} {_mb(r['size_bytes_world']):>9} "
              f"{_mb(r['size_bytes_textures']):>10} {r['n_triangles']:>10} {t['kind']:>10} "
              f"{t['length_m']:>7.1f} m {t['frames_25fps']:>9} {t['duration_s']:>7.1f} s")
    return 0


def _build(args) -> int:
    from bslam.scenes import build_scenes

    out = build_scenes(args.out, names=args.names, seed=args.seed)
    for name, path in out.items():
        print(f"{name}: {path}")
    return 0


def _info(args) -> int:
    from bslam.scenes import load_scene

    h = load_scene(args.scene, up_axis=args.up_axis)
    d = h.info()
    if h.xml_T_world_cam is not None:
        d["xml_T_world_cam"] = h.xml_T_world_cam.round(6).tolist()
    if h.sun_direction_world is not None:
        d["sun_direction_world"] = [round(float(v), 6) for v in h.sun_direction_world]
    print(json.dumps(d, indent=2))
    return 0


def _preview(args) -> int:
    from bslam.render.preview import preview

    tr = None
    if args.trajectory:
        from bslam.trajectory import read_trajectory

        tr = read_trajectory(args.trajectory)
    out = preview(args.scene, args.out, frame=args.frame, width=args.width, height=args.height, spp=args.spp,
                  yaw_deg=args.yaw, sun=tuple(args.sun) if args.sun else None, up_axis=args.up_axis, trajectory=tr)
    print(f"wrote {out}")
    return 0
