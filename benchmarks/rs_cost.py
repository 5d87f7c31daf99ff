"""Render cost of ``benchmarks/vo.py``'s render settings on one of its sequences:
``python benchmarks/rs_cost.py [SEQUENCE] [--settings A,B,...] [--rounds K] [--frames F]``.

One renderer per setting (640x480, max depth 2, as the render-settings table renders), each compiled on one frame
first; then ``--rounds`` passes in which the settings take turns, each rendering ``--frames`` poses of the sequence's
trajectory spread over its first 80 frames. Prints per setting the median CPU seconds and wall seconds per frame and
the ratio to the first setting's CPU time, all from this one run (the grain of a setting is applied after the
renderer, to 8-bit frames, and is not timed).
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path


def _vo_module():
    spec = importlib.util.spec_from_file_location("bench_vo", Path(__file__).with_name("vo.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv=None) -> int:
    vo = _vo_module()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", nargs="?", default="downtown_loop", help="a render-settings sequence of "
                    "benchmarks/vo.py (default downtown_loop)")
    ap.add_argument("--settings", default="16spp,fast,4spp+dn-nolp,edge16+g4.4",
                    help="comma-separated settings of benchmarks/vo.py, the reference first (default %(default)s)")
    ap.add_argument("--rounds", type=int, default=3, help="alternated passes (default 3)")
    ap.add_argument("--frames", type=int, default=3, help="frames per setting and pass (default 3)")
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.frames < 1:
        ap.error(f"--rounds and --frames must be >= 1, got {args.rounds}, {args.frames}")
    seqs = vo._rs_sequences()
    if args.sequence not in seqs:
        ap.error(f"unknown sequence {args.sequence!r}; known: {sorted(seqs)}")
    names = [s for s in args.settings.split(",") if s]
    bad = [s for s in names if vo._render_setting(s) is None]
    if bad or not names:
        ap.error(f"unknown setting(s) {bad}; known: {list(vo._render_settings())} or fast-n<M>")

    from bslam.render import Renderer
    from bslam.render.sequence import camera_for_scene, clip_for_scene
    from bslam.scenes import load_scene

    world, build = seqs[args.sequence]
    traj = build()
    handle = load_scene(world)
    cam = camera_for_scene(handle, 640, 480, None, None, None, fallback=traj.meta.get("camera"))
    near, far = clip_for_scene(handle)
    n = min(80, len(traj))
    poses = [traj.T_world_cam[int(k)] for k in
             [round((i + 0.5) * n / args.frames) for i in range(args.frames)]]
    renderers = {}
    for name in names:
        spp, dn, _grain = vo._render_setting(name)
        renderers[name] = Renderer(handle, cam, spp=spp, max_depth=2, denoise=dn, near_clip=near, far_clip=far)
        renderers[name].render(traj.T_world_cam[0], seed=1)  # compilation, not timed
    cpu = {k: [] for k in names}
    wall = {k: [] for k in names}
    for rnd in range(args.rounds):
        for name, r in renderers.items():
            c0, t0 = time.process_time(), time.perf_counter()
            for i, T in enumerate(poses):
                r.render(T, seed=1000 * (rnd + 1) + i)
            cpu[name].append((time.process_time() - c0) / len(poses))
            wall[name].append((time.perf_counter() - t0) / len(poses))
    ref = statistics.median(cpu[names[0]])
    print(f"render cost, {args.sequence}, 640x480, max depth 2, median of {args.rounds} rounds x {args.frames} "
          f"frames (settings alternated)")
    print(f"{'setting':<16} {'CPU-s/frame':>11} {'wall s/frame':>12} {'CPU vs ' + names[0]:>16}")
    for name in names:
        c = statistics.median(cpu[name])
        print(f"{name:<16} {c:11.2f} {statistics.median(wall[name]):12.2f} {'x%.2f' % (c / ref):>16}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
