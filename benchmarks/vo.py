"""Built-in DSO accuracy and speed on the shipped worlds: ``python benchmarks/vo.py``.

For each world (default: all shipped worlds) the first ``--frames`` frames of its default
trajectory are rendered once (ideal images, ``--width x --height``, ``--spp``, ``--max-depth``) into
``--cache-dir`` (reused by later runs), then the built-in DSO runs with each ``--presets`` entry.
One table is printed, one row per world and preset:

* ``frames``, ``tracked %`` (frames with status TRACKED), ``segments`` (restarts + 1);
* ``ATE m`` / ``ATE %``: RMSE of the camera positions over all frames with a pose after a Sim(3)
  alignment (:func:`bslam.geometry.umeyama`) to the ground truth, absolute and in % of the
  ground-truth path length of those frames (each segment aligned on its own if there were restarts);
* ``scale drift %``: ``s_last / s_first - 1`` where ``s_*`` are the Sim(3) scales fitted on the
  first and the last third of the tracked frames;
* ``fps`` (frames / wall-clock processing time, image decoding excluded), ``fpsCPU`` (frames /
  process CPU time - what an idle core gives on a shared machine), ``ms/frame`` (tracked
  non-keyframes, wall clock), ``ms/KF``;
* targets (issue 7): tracked >= 95 %, ATE <= 0.5 % of the length; default >= 5 fps, fast >= 15 fps
  at 640x480 on 2 cores.

With ``BSLAM_DSO_BIN`` set and the ``upstream`` backend available, upstream DSO runs on the same
sequences (preset 0 for ``default``, 2 for ``fast``) and its rows are printed under ours.
``--sequence DIR`` (repeatable) benchmarks existing sequence folders instead of rendering.
``--quick``: one short sequence (the first world, 80 frames at 320x240) for a check in about a minute.

Render settings (issues 21, 29), with ``BSLAM_DSO_BIN`` set (skipped with ``--quick`` or ``--no-render-settings``;
``--settings-only``: just this table): a second table runs both backends (built-in default preset, upstream preset 0,
mode 1, ``--rs-upstream-runs`` times per cell, default 2) on issue 29's sequences (``--rs-sequences``, default all):
``city_straight``'s right lane (``straight --start 5 -2 --length 20 --speed 5``: 101 poses) and centre lane
(``--start 5 0``), city_loop's right turn at 5 and 10 m/s (``city_loop_right_turn``, ``..._10mps``), its other path,
downtown_loop and venice_loop (the paths of :data:`LOOPS`), 640x480, max depth 2, at most ``--rs-frames`` frames each,
rendered once per setting into ``--cache-dir``. Settings (``--rs-settings``, the reference first; default ``16spp,fast``):
``16spp`` (no denoising), ``4spp+dn-nolp`` (the guided filter alone), ``4spp+dn`` (``--denoise``, with its optical
low-pass), ``4spp+dn+g6`` (plus the grain ``--grain-grey 6``), ``4spp+dn+n32`` / ``4spp+dn+n64`` (``--denoise
--noise-spp 32`` / ``64``: the low-pass, then matched sampling noise) and ``fast`` (``--denoise --lowpass 0
--noise-spp 64``, :data:`bslam.render.denoise.UPSTREAM_DSO_DENOISE`: the setting for upstream DSO, issue 29);
``fast-n<M>`` is fast with the sampling noise of ``M`` samples (cached under its own tag). ``--rs-seeds 0,1,2``
renders every setting with each render seed (cached under ``_s<seed>``; seed 0 keeps the old folder names) and the
verdict pools their runs: one frame draw decides DSO's chain of resets (issue 29), so one seed tells little.
``--settings-sequence [SEQUENCE:]SETTING=DIR`` uses an existing render instead (no sequence: the right lane).
Columns: ``init`` (built-in: ``yes`` when it tracks a frame, ``resets`` = segments - 1; upstream: ``yes`` without any
reset, else the number of DSO's resets), ``tracked %`` (upstream: frames with a reported pose - it reports
marginalised keyframes only), ``wrong map`` (upstream: ``WRONG`` when a map DSO kept was judged wrong by the first-map
check against the ground truth, :func:`bslam.dso.first_map.check_first_map` - its poses are DOUBTFUL and left out of
the ATE; ``n/j`` not judged), ``ATE m`` / ``ATE %`` after Sim(3). Under the table, per sequence: the worse upstream run
on the last setting against the worse on the first (target, issue 29: within 2x) and how many runs on the last
setting kept a wrong map (target: none), and beside it the wrong-map rates of both settings with their exact 95 %
intervals (:func:`bslam.eval.metrics.binomial_interval`; upstream DSO is multi-threaded and its maps vary from run to
run, so raise ``--rs-upstream-runs`` to measure a row's rates: the verdict stays "no wrong map on the last setting").

Real data (issue 27): ``--real PATH`` (repeatable) or ``BSLAM_VO_REAL=PATH1:PATH2`` (``os.pathsep``-separated)
names real sequences in any layout ``bslam vo`` reads (KITTI odometry ``sequences/<name>/`` with
``poses/<name>.txt``, EuRoC ``mav0/``, TUM-mono, bslam's own) with ground truth; keep the data outside the
repository (KITTI is CC BY-NC-SA 3.0). Per sequence, the built-in VO (preset ``default``) and, with
``BSLAM_DSO_BIN`` set, upstream DSO (preset 0, mode 1) on the same frames: ``frames``, ``tracked %``
(upstream: frames it reports, i.e. its marginalised keyframes), ``doubt`` (frames with status DOUBTFUL, where
the VO has that status; ``-`` otherwise), ``restarts`` (built-in: segments - 1; upstream: its "INITIALIZATINO
FAILED" resets), ``ATE m`` / ``ATE %`` (RMSE over every frame with a pose, DOUBTFUL ones left out, after a Sim(3) alignment
per segment, in % of the ground-truth path length of those frames), ``max err m`` (the largest position error of a
TRACKED frame after that alignment), ``fps`` (frames / wall-clock seconds of the VO run). Where upstream
reported poses, a third row ``builtin@upKF`` gives the built-in VO's figures on just the frames upstream
reported. Targets (issue 27, driving): ATE <= upstream's on the same frames (<= 0.4 % where unknown), no
TRACKED frame more than 2 m off, fps >= upstream's. Without real paths the section is skipped with a note.
``--real-only`` skips the synthetic tables.

Turning loops (issue 27 item 4): ``--loops all`` (or names from :data:`LOOPS`) renders issue 27's loop paths through
``city_loop``, ``downtown_loop`` and ``venice_loop`` at 5 m/s as fast frames (4 spp, depth 2, ``--denoise``) into
``--cache-dir`` and prints the same table as the real data for them (``--loops-only``: just that). Target: the
built-in VO's ATE within 2x of upstream DSO's where upstream initialises (its wrong first maps are DOUBTFUL).

The demo over render seeds (issue 27 item 4): ``--demo-seeds demo,1,2,3,4`` renders the demo's experiment (what
``bslam demo`` runs: ``bslam/experiment/demo.toml``, 300 frames at 424x320) once per render seed (``demo`` or ``-1``:
the demo's own) into ``--cache-dir/demo_render_seed<S>`` (its trajectory and render stages; they resume and are reused while their
inputs are unchanged), prints the same table for them, then per backend the ATE over the seeds and its spread
(max/min). Target: the built-in VO's spread <= 1.3, judged only when every seed gave it a figure
(``--demo-only``: just that).

A run that fails (a backend error, an empty upstream result, a render that fails) does not end the
benchmark: its row says ``FAILED`` with the error, the other runs go on, the table is printed, and the
exit status is 1. Scratch folders (upstream's exported dataset and log per run) live in one temporary
folder that is removed at the end, also after a failure or an interrupt (``--keep-scratch`` keeps it
and prints its path). The rendered sequences in ``--cache-dir`` are a cache, kept on purpose.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _metrics(res, gt_T, mask=None) -> dict:
    """:func:`bslam.dso.accuracy.vo_accuracy` (the figures of every table here)."""
    from bslam.dso.accuracy import vo_accuracy

    return vo_accuracy(res, gt_T, mask)


def _failed_row(world: str, backend: str, err: BaseException) -> dict:
    """A table row for a run that raised ``err`` (no metrics; the error is printed with the table)."""
    msg = " ".join(str(err).split()) or type(err).__name__
    nan = float("nan")
    return {"world": world, "backend": backend, "frames": 0, "tracked": nan, "segments": 0, "kfs": 0,
            "ate_m": nan, "ate_pct": nan, "drift_pct": nan, "fps": nan, "fps_cpu": nan, "ms_frame": nan,
            "ms_kf": nan, "error": f"{type(err).__name__}: {msg}"}


def _render(world: str, args) -> Path:
    from bslam.render.sequence import render_scene

    d = Path(args.cache_dir) / f"{world}_{args.width}x{args.height}_{args.frames}_spp{args.spp}_d{args.max_depth}"
    print(f"[vo bench] rendering {world} -> {d} (resumes if interrupted)", file=sys.stderr, flush=True)
    render_scene(world, d, frames=args.frames, spp=args.spp, width=args.width, height=args.height,
                 max_depth=args.max_depth, progress=False)
    return d


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", default=None, help="comma-separated world names (default: all shipped)")
    ap.add_argument("--sequence", action="append", default=[], help="existing sequence folder(s) instead")
    ap.add_argument("--frames", type=int, default=None, help="frames per world (default 250; --quick 80)")
    ap.add_argument("--width", type=int, default=None, help="default 640 (--quick 320)")
    ap.add_argument("--height", type=int, default=None, help="default 480 (--quick 240)")
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--max-depth", type=int, default=2, help="path depth of the render (2 = direct light)")
    ap.add_argument("--presets", default="default,fast")
    ap.add_argument("--quick", action="store_true", help="one short sequence: first world, 80 frames, 320x240")
    ap.add_argument("--keep-scratch", action="store_true", help="keep the scratch folder (upstream datasets, logs)")
    ap.add_argument("--no-render-settings", action="store_true",
                    help="skip the render-settings table (issue 21; runs only with BSLAM_DSO_BIN set)")
    ap.add_argument("--settings-sequence", action="append", default=[], metavar="[SEQUENCE:]SETTING=DIR",
                    help="render-settings table: use this existing render of SEQUENCE (default: the right lane) "
                         "for SETTING")
    ap.add_argument("--settings-only", action="store_true",
                    help="only the render-settings table (needs BSLAM_DSO_BIN)")
    ap.add_argument("--rs-sequences", default="all", metavar="all|NAME[,NAME]",
                    help="render-settings table: its sequences (right, centre and the LOOPS names, "
                         "city_loop_right_turn_10mps)")
    ap.add_argument("--rs-settings", default=",".join(DEFAULT_RS_SETTINGS), metavar="NAME[,NAME]",
                    help="render-settings table: its settings, the reference first (16spp, 4spp+dn-nolp, 4spp+dn, "
                         "4spp+dn+g6 (grain), 4spp+dn+n32, 4spp+dn+n64, fast = 4 spp, guided filter without the "
                         "low-pass, the sampling noise of 64 samples, fast-n<M> = fast with the noise of M "
                         "samples, edge16+g4.4 = 4 spp, guided filter without the low-pass, 16 more samples and no "
                         "filter at the 10 %% strongest edges, grain 4.4 (experimental), edge64+g4.4 the same with 64); "
                         "default %(default)s")
    ap.add_argument("--rs-frames", type=int, default=None,
                    help="render-settings table: at most this many frames per sequence (default: all)")
    ap.add_argument("--rs-seeds", default="0", metavar="SEED[,SEED]",
                    help="render-settings table: render seeds per setting (default 0; the verdict pools the runs of "
                         "every seed: the frame draw moves DSO's resets and wrong maps more than a setting does)")
    ap.add_argument("--rs-upstream-runs", type=int, default=2,
                    help="upstream DSO runs per cell (default 2; more to measure a row's wrong-map rates)")
    ap.add_argument("--cache-dir", default=os.environ.get("BSLAM_VO_BENCH_DIR", "/tmp/bslam_vo_bench"))
    ap.add_argument("--real", action="append", default=[], metavar="PATH",
                    help="real sequence with ground truth (KITTI/EuRoC/TUM-mono/bslam layout; repeatable; also "
                         "$BSLAM_VO_REAL, os.pathsep-separated)")
    ap.add_argument("--real-only", action="store_true", help="only the real-data table (no rendering)")
    ap.add_argument("--loops", default=None, metavar="all|NAME[,NAME]",
                    help="issue 27's turning loops (LOOPS: " + ", ".join(x[0] for x in LOOPS) + "), rendered as fast "
                         "frames at --width x --height into --cache-dir, both backends (--quick: at most --frames "
                         "frames each)")
    ap.add_argument("--loops-only", action="store_true", help="only the --loops table")
    ap.add_argument("--demo-seeds", default=None, metavar="SEED[,SEED]",
                    help="the demo (bslam demo's experiment) rendered once per render seed ('demo' or -1: the demo's "
                         "own, derived from its experiment seed) into --cache-dir, both backends on each, and each "
                         "backend's ATE spread over the seeds (max/min; issue 27 asks <= 1.3 of the built-in VO), e.g. "
                         "demo,1,2,3,4")
    ap.add_argument("--demo-only", action="store_true", help="only the --demo-seeds table")
    ap.add_argument("--fps-rounds", type=int, default=1, metavar="N",
                    help="the tables with ground truth (--real, --loops, --demo-seeds): run both backends N times per "
                         "sequence, alternated (built-in, upstream, built-in, ...), and print each one's frames/s of "
                         "every round and their ratio (one run says little on a busy machine; default 1)")
    args = ap.parse_args(argv)
    if args.fps_rounds < 1:
        raise SystemExit(f"--fps-rounds must be >= 1, got {args.fps_rounds}")
    args.real = list(args.real) + [p for p in os.environ.get("BSLAM_VO_REAL", "").split(os.pathsep) if p]
    for k, full, quick in (("frames", 250, 80), ("width", 640, 320), ("height", 480, 240)):
        if getattr(args, k) is None:
            setattr(args, k, quick if args.quick else full)
    _rs_seeds(args.rs_seeds)  # a bad seed list stops here, before any table runs
    if args.demo_seeds is not None:
        _demo_seeds(args.demo_seeds)
    elif args.demo_only:
        raise SystemExit("--demo-only: give the render seeds with --demo-seeds SEED[,SEED]")

    scratch = Path(tempfile.mkdtemp(prefix="bslam_vo_bench_scratch_"))
    try:
        return _run(args, scratch)
    finally:
        if args.keep_scratch:
            print(f"scratch folder kept: {scratch}", file=sys.stderr)
        else:
            shutil.rmtree(scratch, ignore_errors=True)


def _run(args, scratch: Path) -> int:
    if args.settings_only:
        from bslam.dso.interface import backend_names, get_backend

        if not (os.environ.get("BSLAM_DSO_BIN") and "upstream" in backend_names()):
            raise SystemExit("--settings-only: the render-settings table needs upstream DSO (set BSLAM_DSO_BIN)")
        failed = _render_settings_table(args, scratch, get_backend("upstream"))
        if failed:
            print(f"{len(failed)} run(s) FAILED (rows above); exit status 1")
        return 1 if failed else 0
    only = args.real_only or args.loops_only or args.demo_only
    rc = 0 if only else _run_synthetic(args, scratch)
    failed = [] if (args.loops_only or args.demo_only) else _real_table(args, scratch)
    if args.loops and not args.demo_only:
        failed += _loops_table(args, scratch)
    if args.demo_seeds is not None:
        failed += _demo_seeds_table(args, scratch)
    if failed:
        print(f"{len(failed)} run(s) with ground truth FAILED (rows above); exit status 1")
    return 1 if rc or failed else 0


def _upstream_resets(res, work: Path) -> int:
    """How often upstream DSO threw its map away ("INITIALIZATINO FAILED" in its log); -1 without a log."""
    log = Path(res.meta.get("log") or work / "dso.log")
    return log.read_text(errors="replace").count("INITIALIZATINO FAILED") if log.exists() else -1


#: issue 27's turning loops: ``(name, world, waypoints_xy, corner_radius_m, frames)`` at 5 m/s (``bslam trajectory
#: loop --speed 5 --waypoints W --corner-radius R --frames N``), rendered with ``--spp 4 --max-depth 2 --denoise``
LOOPS = (
    ("city_loop_right_turn", "city_loop", [[20, -2], [38, -2], [38, -34], [2, -34], [2, -2]], 6.0, 200),
    ("city_loop_other_path", "city_loop", [[-2, -10], [-2, -34], [-38, -34], [-38, -2], [-2, -2]], 6.0, 160),
    ("downtown_loop", "downtown_loop", [[85, -3.5], [106.5, -3.5], [106.5, -46.5], [58.5, -46.5], [58.5, -3.5]],
     9.0, 160),
    ("venice_loop", "venice_loop", [[-20, 28], [0, 28], [0, 0], [-34, 0], [-34, 28]], 3.5, 160),
)


def _render_loop(name: str, args) -> Path:
    """One of :data:`LOOPS` rendered (fast frames: 4 spp, depth 2, ``--denoise``) into ``--cache-dir``."""
    from bslam.render.sequence import render_scene
    from bslam.trajectory import loop

    _, world, wp, radius, n = next(x for x in LOOPS if x[0] == name)
    n = min(n, args.frames) if args.quick else n
    d = Path(args.cache_dir) / f"loop_{name}_{args.width}x{args.height}_{n}_fast"
    print(f"[vo bench] rendering loop {name} -> {d} (resumes if interrupted)", file=sys.stderr, flush=True)
    tr = loop(wp, speed_mps=5.0, corner_radius_m=radius, n_frames=n)
    render_scene(world, d, trajectory=tr, spp=4, width=args.width, height=args.height, max_depth=2, denoise=True,
                 progress=False)
    return d


def _real_table(args, scratch: Path) -> list:
    """The real-data table (issue 27); prints it (or why it is skipped) and returns the failed rows."""
    if not args.real:
        print("real-data section skipped: no sequence given (--real PATH or BSLAM_VO_REAL=PATH[:PATH...]; e.g. a "
              "KITTI odometry clip sequences/<name>/ with poses/<name>.txt, kept outside the repository)")
        return []
    return _gt_table(args.real, "real data (issue 27)", scratch, args.keep_scratch, rounds=getattr(args, "fps_rounds", 1))


def _loops_table(args, scratch: Path) -> list:
    """``--loops``: issue 27's turning loops (:data:`LOOPS`), both backends; returns the failed rows."""
    names = [x[0] for x in LOOPS] if args.loops == "all" else args.loops.split(",")
    unknown = [n for n in names if n not in {x[0] for x in LOOPS}]
    if unknown:
        raise SystemExit(f"--loops: unknown loop(s) {unknown}; known: {[x[0] for x in LOOPS]} or 'all'")
    paths, failed = [], []
    for n in names:
        try:
            paths.append(str(_render_loop(n, args)))
        except Exception as e:  # one loop that does not render must not end the benchmark
            print(f"[vo bench] loop {n}: render failed: {e}", file=sys.stderr, flush=True)
            failed.append(_failed_row(n, "render", e))
    return _gt_table(paths, "turning loops (issue 27; fast frames)", scratch, args.keep_scratch, failed,
                     rounds=getattr(args, "fps_rounds", 1))


def _gt_table(paths, title: str, scratch: Path, keep_scratch: bool = False, failed_before=(), names=None,
              collect: list | None = None, rounds: int = 1) -> list:
    """Both backends on sequence folders with ground truth; prints the table titled ``title`` (with the rows
    ``failed_before``, e.g. renders that failed) and returns the failed rows. ``names``: a row label per path
    (default: the folder's name); ``collect``: a list that receives every row (figures and failures); ``rounds``:
    runs of both backends per sequence, alternated; the table has the first round's figures, :func:`_fps_lines`
    every round's frames/s."""
    from bslam.datasets import open_sequence
    from bslam.dso.builtin import run_builtin
    from bslam.dso.interface import FrameStatus, backend_names, get_backend
    from bslam.errors import VOError

    upstream = get_backend("upstream") if os.environ.get("BSLAM_DSO_BIN") and "upstream" in backend_names() else None
    doubtful = FrameStatus.__members__.get("DOUBTFUL")
    rows, seqs = list(failed_before), []
    fps_rounds = []
    for k, path in enumerate(paths):
        name = names[k] if names is not None else (Path(path).name or str(path))
        try:
            seq = open_sequence(path)
            if seq.ground_truth is None:
                raise ValueError(f"{path}: no ground truth found (the table needs it)")
            seqs.append((name, seq))
        except Exception as e:
            rows.append(_failed_row(name, "open", e))
    if seqs:  # numba kernels compiled (or loaded) once, outside the timings
        try:
            run_builtin(seqs[0][1], preset="fast", max_frames=15)
        except Exception as e:
            print(f"[vo bench] warm-up run failed: {e}", file=sys.stderr, flush=True)
    for name, seq in seqs:
        gt = seq.ground_truth.T_world_cam
        label = f"{name} ({seq.camera.width}x{seq.camera.height})"
        bres = None
        try:
            t0 = time.perf_counter()
            bres = run_builtin(seq, preset="default")
            wall = time.perf_counter() - t0
            m = _metrics(bres, gt)
            n_doubt = int(np.sum(bres.status == doubtful)) if doubtful is not None else None
            rows.append({**m, "world": label, "backend": "builtin/default", "fps": len(seq) / wall,
                         "restarts": max(m["segments"] - 1, 0), "doubtful": n_doubt})
        except Exception as e:
            print(f"[vo bench] {name} builtin failed: {e}", file=sys.stderr, flush=True)
            rows.append(_failed_row(label, "builtin/default", e))
        if upstream is None:
            continue
        work = scratch / f"gt_{len(rows)}_{name}_upstream0"
        try:
            ures = upstream(seq, preset=0, mode=1, work_dir=work, keep_work=True)
            um = _metrics(ures, gt)
            wall = ures.timings.get("dso_wall_s", float("nan"))
            win = ures.meta.get("dso_input_window")
            rows.append({**um, "world": label, "backend": "upstream/0", "fps": len(seq) / wall,
                         "restarts": _upstream_resets(ures, work),
                         "doubtful": int(np.sum(ures.status == doubtful)) if doubtful is not None else None,
                         "note": f"DSO given {win[2]}x{win[3]} at ({win[0]}, {win[1]})" if win else ""})
            if bres is not None and um["posed"] >= 3:
                bm = _metrics(bres, gt, mask=np.isfinite(ures.T_vo_cam[:, 0, 3]))
                rows.append({**bm, "world": label, "backend": "builtin@upKF", "fps": float("nan"),
                             "restarts": max(bm["segments"] - 1, 0), "doubtful": None})
        except Exception as e:
            print(f"[vo bench] {name} upstream failed: {' '.join(str(e).split())[:300]}", file=sys.stderr, flush=True)
            row = _failed_row(label, "upstream/0", e)
            log = work / "dso.log"
            resets = log.read_text(errors="replace").count("INITIALIZATINO FAILED") if log.exists() else 0
            if isinstance(e, VOError) and "result is empty" in str(e):  # DSO ran and reported nothing: a figure
                row["error"] = (f"no pose reported: did not initialise ({resets} 'INITIALIZATINO FAILED' resets "
                                "in its log)")
                row["no_init"] = True
            rows.append(row)
        if not keep_scratch:
            shutil.rmtree(work, ignore_errors=True)
        if rounds > 1:
            fps_rounds.append(_more_rounds(label, seq, rounds, bres, rows, upstream, scratch, run_builtin))
    wl = max([28] + [len(r["world"]) for r in rows])
    hdr = (f"{'sequence':<{wl}} {'backend':<16} {'frames':>6} {'tracked%':>8} {'doubt':>5} {'restarts':>8} "
           f"{'ATE m':>8} {'ATE %':>7} {'max err m':>9} {'fps':>6}")
    print(f"{title}: built-in VO (default preset){' and upstream DSO (preset 0, mode 1)' if upstream else ''}"
          f"{'' if upstream else '; upstream skipped: BSLAM_DSO_BIN not set'}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        if "error" in r:
            print(f"{r['world']:<{wl}} {r['backend']:<16} {'' if r.get('no_init') else 'FAILED: '}{r['error'][:220]}")
            continue
        dv = "-" if r.get("doubtful") is None else str(r["doubtful"])
        print(f"{r['world']:<{wl}} {r['backend']:<16} {r['frames']:>6d} {r['tracked']:>8.1f} {dv:>5} {r['restarts']:>8d} "
              f"{r['ate_m']:>8.4f} {r['ate_pct']:>7.3f} {r['max_err_m']:>9.4f} {r['fps']:>6.1f}"
              f"{'  ' + r['note'] if r.get('note') else ''}")
    for r in rows:
        if "length_m" in r and r["backend"] == "builtin/default":
            print(f"{r['world']}: ground-truth path {r['length_m']:.1f} m over the frames with a built-in pose")
    for line in _fps_lines(fps_rounds):
        print(line)
    if collect is not None:
        collect.extend(rows)
    return [r for r in rows if "error" in r and not r.get("no_init")]


def _more_rounds(label: str, seq, rounds: int, bres, rows: list, upstream, scratch: Path, run_builtin) -> dict:
    """Rounds 2..``rounds`` of both backends on ``seq``, alternated (round 1 is the table's): ``{"world", "builtin":
    [frames/s per round], "upstream": [...], "compared": later built-in runs compared with the first, "same": how
    many of them gave its pose bytes}`` (NaN for a run that failed)."""
    first = {r["backend"]: r.get("fps", float("nan")) for r in rows if r.get("world") == label}
    out = {"world": label, "builtin": [first.get("builtin/default", float("nan"))],
           "upstream": [first.get("upstream/0", float("nan"))] if upstream is not None else [], "compared": 0,
           "same": 0}
    for k in range(1, rounds):
        try:
            t0 = time.perf_counter()
            res = run_builtin(seq, preset="default")
            out["builtin"].append(len(seq) / (time.perf_counter() - t0))
            if bres is not None:
                out["compared"] += 1
                out["same"] += int(res.T_vo_cam.tobytes() == bres.T_vo_cam.tobytes())
        except Exception as e:
            print(f"[vo bench] {label} builtin, round {k + 1}: {e}", file=sys.stderr, flush=True)
            out["builtin"].append(float("nan"))
        if upstream is None:
            continue
        try:
            ures = upstream(seq, preset=0, mode=1, work_dir=scratch / f"fps_round{k}_upstream", keep_work=False)
            out["upstream"].append(len(seq) / ures.timings.get("dso_wall_s", float("nan")))
        except Exception as e:
            print(f"[vo bench] {label} upstream, round {k + 1}: {' '.join(str(e).split())[:200]}", file=sys.stderr,
                  flush=True)
            out["upstream"].append(float("nan"))
    return out


def _fps_lines(fps_rounds: list) -> list:
    """One line per sequence of :func:`_more_rounds`' figures: every round's frames/s of both backends, the
    built-in VO's over upstream's per round (min-max, median) and whether its poses were the same bytes."""
    out = []
    for f in fps_rounds:
        b, u = np.array(f["builtin"]), np.array(f["upstream"])
        line = f"{f['world']}: frames/s over {len(b)} alternated rounds: built-in " + " / ".join(f"{x:.1f}" for x in b)
        if len(u):
            ratio = b / u
            ok = ratio[np.isfinite(ratio)]
            line += ", upstream " + " / ".join(f"{x:.1f}" for x in u)
            if len(ok):
                line += (f"; built-in / upstream x{ok.min():.2f}-{ok.max():.2f} (median x{np.median(ok):.2f}, "
                         f">= 1 in {int(np.sum(ok >= 1))} of {len(ok)})")
        if f["compared"]:
            line += (f"; built-in poses the same bytes as its first run in {f['same']} of {f['compared']} later "
                     f"round(s){'' if f['same'] == f['compared'] else ' (NOT deterministic)'}")
        else:
            line += "; built-in poses not compared (no two built-in runs)"
        out.append(line)
    return out


def _demo_seeds(arg) -> list:
    """``--demo-seeds``: comma-separated render seeds (``demo`` or -1 = the demo's own, which its experiment seed
    derives; at least two, no repeats) -> a list."""
    return _seed_list(arg, "--demo-seeds", own=True, at_least=2)


def _demo_seeds_table(args, scratch: Path) -> list:
    """``--demo-seeds``: the demo's experiment (``bslam/experiment/demo.toml``, what ``bslam demo`` runs) rendered
    once per render seed into ``--cache-dir/demo_render_seed<S>`` (its trajectory and render stages, which resume
    and are reused while their inputs are unchanged), both backends on each render, then each backend's ATE over
    the seeds and its spread (max/min). Returns the failed rows."""
    import copy
    import tomllib

    import bslam.experiment
    from bslam.experiment.runner import run

    seeds = _demo_seeds(args.demo_seeds)
    base = tomllib.loads((Path(bslam.experiment.__file__).parent / "demo.toml").read_text())
    paths, names, failed = [], [], []
    for seed in seeds:
        d = copy.deepcopy(base)
        d.setdefault("render", {})["seed"] = seed
        out = Path(args.cache_dir) / f"demo_render_seed{seed}"
        d["output"] = str(out)
        print(f"[vo bench] the demo with render seed {seed} -> {out} (resumes if interrupted)", file=sys.stderr,
              flush=True)
        try:
            run(d, verbose=False, progress=False, upto="render")
            paths.append(str(out / "sequence"))
            names.append(f"demo seed {seed}")
        except Exception as e:  # one seed that does not render must not end the benchmark
            print(f"[vo bench] demo seed {seed}: render failed: {e}", file=sys.stderr, flush=True)
            failed.append(_failed_row(f"demo seed {seed}", "render", e))
    rows: list = []
    failed = _gt_table(paths, "the demo over render seeds (issue 27)", scratch, args.keep_scratch, failed, names=names,
                       collect=rows, rounds=getattr(args, "fps_rounds", 1))
    for line in _spread_lines(rows, len(seeds)):
        print(line)
    return failed


def _spread_lines(rows, n_seeds: int) -> list:
    """One line per backend of the demo-seeds table: its ATE over the seeds and the spread (max/min), and for the
    built-in VO issue 27's verdict (spread <= 1.3), given only when every seed gave it a figure."""
    out = []
    for backend, what in (("builtin/default", "built-in VO"), ("upstream/0", "upstream DSO (its keyframes)"),
                          ("builtin@upKF", "built-in VO on upstream's keyframes")):
        ate = [r["ate_m"] for r in rows if r.get("backend") == backend and "error" not in r]
        if not ate:
            continue
        line = f"{what}: ATE over {len(ate)} of {n_seeds} render seeds " + " / ".join(f"{1000 * a:.1f}" for a in ate) + " mm"
        if len(ate) >= 2 and min(ate) > 0:
            line += f", mean {1000 * float(np.mean(ate)):.1f} mm, spread (max/min) x{max(ate) / min(ate):.2f}"
        if backend == "builtin/default":
            if len(ate) == n_seeds and min(ate) > 0:
                line += f": issue 27's <= 1.3 {'met' if max(ate) / min(ate) <= 1.3 else 'NOT met'}"
            else:
                line += f": issue 27's <= 1.3 not judged ({n_seeds - len(ate)} seed(s) without a figure)"
        out.append(line)
    return out


def _run_synthetic(args, scratch: Path) -> int:
    from bslam.datasets.bslam_layout import Sequence
    from bslam.dso.builtin import run_builtin
    from bslam.dso.interface import backend_names, get_backend

    rows = []
    if args.sequence:
        seq_dirs = [Path(p) for p in args.sequence]
    else:
        from bslam.scenes import WORLD_NAMES

        worlds = args.worlds.split(",") if args.worlds else list(WORLD_NAMES)
        if args.quick:
            worlds = worlds[:1]
        seq_dirs = []
        for w in worlds:
            try:
                seq_dirs.append(_render(w, args))
            except Exception as e:  # one world that does not render must not end the benchmark
                print(f"[vo bench] {w}: render failed: {e}", file=sys.stderr, flush=True)
                rows.append(_failed_row(w, "render", e))
    presets = args.presets.split(",")
    upstream = None
    if os.environ.get("BSLAM_DSO_BIN") and "upstream" in backend_names():
        upstream = get_backend("upstream")

    # compile (or load) the numba kernels once, outside the timings
    t0 = time.perf_counter()
    from bslam.dso.builtin import kernels  # noqa: F401

    if seq_dirs:
        try:
            run_builtin(Sequence.open(seq_dirs[0]), preset="fast", max_frames=15)
        except Exception as e:  # reported again by the timed runs below
            print(f"[vo bench] warm-up run failed: {e}", file=sys.stderr, flush=True)
    compile_s = time.perf_counter() - t0

    sizes = set()
    for d in seq_dirs:
        try:
            seq = Sequence.open(d)
        except Exception as e:
            rows.append(_failed_row(d.name, "open", e))
            continue
        sizes.add(f"{seq.camera.width}x{seq.camera.height}")
        gt = seq.ground_truth.T_world_cam
        for p in presets:
            try:
                res = run_builtin(seq, preset=p)
                m = _metrics(res, gt)
                tot = res.timings["total_s"]
                cpu = res.timings["cpu_total_s"]
                m.update(world=d.name, backend=f"builtin/{p}", fps=len(seq) / tot if tot > 0 else float("nan"),
                         fps_cpu=len(seq) / cpu if cpu > 0 else float("nan"),
                         ms_frame=res.timings["tracked_frame_ms"], ms_kf=res.timings["keyframe_ms"],
                         kfs=int(res.is_keyframe.sum()))
                rows.append(m)
            except Exception as e:  # record the failure in its row and go on
                print(f"[vo bench] {d.name} builtin/{p} failed: {e}", file=sys.stderr, flush=True)
                rows.append(_failed_row(d.name, f"builtin/{p}", e))
            if upstream is not None:
                up = 0 if p == "default" else 2
                work = scratch / f"{d.name}_upstream{up}"
                try:
                    t1 = time.perf_counter()
                    ures = upstream(seq, preset=up, work_dir=work, keep_work=True)
                    wall = time.perf_counter() - t1
                    um = _metrics(ures, gt)
                    um.update(world=d.name, backend=f"upstream/{up}", fps=len(seq) / wall,
                              fps_cpu=float("nan"),
                              ms_frame=float("nan"), ms_kf=float("nan"), kfs=int(ures.is_keyframe.sum()))
                    rows.append(um)
                except Exception as e:
                    print(f"[vo bench] {d.name} upstream/{up} failed: {e}", file=sys.stderr, flush=True)
                    rows.append(_failed_row(d.name, f"upstream/{up}", e))
                if not args.keep_scratch:
                    shutil.rmtree(work, ignore_errors=True)

    hdr = (f"{'sequence':<34} {'backend':<16} {'frames':>6} {'tracked%':>8} {'segs':>4} {'KFs':>4} "
           f"{'ATE m':>8} {'ATE %':>7} {'drift%':>7} {'fps':>6} {'fpsCPU':>6} {'ms/frm':>7} {'ms/KF':>7}")
    print(f"built-in DSO benchmark (input sizes {', '.join(sorted(sizes)) or 'none'}; numba load/compile "
          f"{compile_s:.1f} s; {os.cpu_count()} CPUs visible)")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        if "error" in r:
            print(f"{r['world']:<34} {r['backend']:<16} FAILED: {r['error'][:200]}")
            continue
        print(f"{r['world']:<34} {r['backend']:<16} {r['frames']:>6d} {r['tracked']:>8.1f} {r['segments']:>4d} "
              f"{r['kfs']:>4d} {r['ate_m']:>8.4f} {r['ate_pct']:>7.3f} {r['drift_pct']:>7.2f} {r['fps']:>6.1f} {r['fps_cpu']:>6.1f} "
              f"{r['ms_frame']:>7.1f} {r['ms_kf']:>7.1f}")
    ours = [r for r in rows if r["backend"].startswith("builtin")]
    failed = [r for r in rows if "error" in r]
    ok_t = bool(ours) and all(r["tracked"] >= 95 for r in ours)
    ok_a = bool(ours) and all(r["ate_pct"] <= 0.5 for r in ours)
    print(f"targets: tracked >= 95% on every sequence: {'met' if ok_t else 'NOT met'}; "
          f"ATE <= 0.5% of length: {'met' if ok_a else 'NOT met'}")
    print(f"load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (fps = wall clock; "
          "fpsCPU = frames per second of process CPU time, i.e. on an idle core)")
    for p, tgt in (("default", 5.0), ("fast", 15.0)):
        for key in ("fps", "fps_cpu"):
            fp = [r[key] for r in ours if r["backend"] == f"builtin/{p}" and "error" not in r]
            if fp:
                print(f"speed {p} ({key}): min {min(fp):.1f} over all sizes (target >= {tgt:g} fps at 640x480 "
                      f"on 2 cores): {'met' if min(fp) >= tgt else 'NOT met'}")
    if upstream is not None and not args.quick and not args.no_render_settings and (args.settings_sequence
                                                                                      or not args.sequence):
        failed = failed + _render_settings_table(args, scratch, upstream)
    if failed:
        print(f"{len(failed)} run(s) FAILED (rows above); exit status 1")
        return 1
    return 0


#: grain of the ``edge16+g4.4`` setting [8-bit grey levels]: 16-spp frames' noise on downtown_loop's flat pixels
#: (4.95 RMS against a 64-spp render, whose own noise is 2.4 of it; ``benchmarks/frame_noise.py``)
EDGE_GRAIN_GREY = 4.4


#: render settings (issues 21, 29): name -> (spp, denoise, grain [8-bit grey levels])
def _render_settings():
    from bslam.effects.photometric import VO_GRADE_GRAIN_GREY
    from bslam.render.denoise import UPSTREAM_DSO_DENOISE, DenoiseSettings

    return {"16spp": (16, False, 0.0), "4spp+dn-nolp": (4, DenoiseSettings(lowpass_sigma_px=0.0), 0.0),
            "4spp+dn": (4, True, 0.0), "4spp+dn+g6": (4, True, VO_GRADE_GRAIN_GREY),
            "4spp+dn+n32": (4, DenoiseSettings(noise_spp=32), 0.0), "4spp+dn+n64": (4, DenoiseSettings(noise_spp=64), 0.0),
            "fast": (4, UPSTREAM_DSO_DENOISE, 0.0),
            "edge16+g4.4": (4, DenoiseSettings(lowpass_sigma_px=0.0, edge_spp=16), EDGE_GRAIN_GREY),
            "edge64+g4.4": (4, DenoiseSettings(lowpass_sigma_px=0.0, edge_spp=64), EDGE_GRAIN_GREY)}


def _render_setting(name: str):
    """The render setting ``name``: one of :func:`_render_settings`, or ``fast-n<M>`` (``M`` in 1..4096): ``fast``
    with the sampling noise of ``M`` samples instead of its own (issue 29: which noise level serves every row; its
    renders are cached under their own ``_n<M>`` tag). ``None`` for any other name."""
    import re
    from dataclasses import replace

    known = _render_settings()
    if name in known:
        return known[name]
    m = re.fullmatch(r"fast-n([1-9][0-9]{0,3})", name)
    if m is None or int(m.group(1)) > 4096:
        return None
    spp, dn, grain = known["fast"]
    return (spp, replace(dn, noise_spp=int(m.group(1))), grain)


#: the render settings the table runs by default (``--rs-settings``)
DEFAULT_RS_SETTINGS = ("16spp", "fast")

#: issue 21's benchmark sequences on city_straight (``straight --start X Y --length 20 --speed 5``): lane -> start
RENDER_SETTINGS_LANES = {"right": (5.0, -2.0), "centre": (5.0, 0.0)}


def _rs_sequences() -> dict:
    """The render-settings table's sequences: name -> ``(world, trajectory builder)`` (issue 29's list: the
    city_straight lanes of issue 21, city_loop's right turn at 5 and 10 m/s and its other path, downtown_loop's and
    venice_loop's loops of :data:`LOOPS`)."""
    from bslam.trajectory import loop, straight

    seqs = {lane: ("city_straight", lambda xy=xy: straight(length_m=20.0, speed_mps=5.0, start_xy=xy))
            for lane, xy in RENDER_SETTINGS_LANES.items()}
    for name, world, wp, radius, n in LOOPS:
        seqs[name] = (world, lambda wp=wp, r=radius, n=n: loop(wp, speed_mps=5.0, corner_radius_m=r, n_frames=n))
        if name == "city_loop_right_turn":
            seqs[name + "_10mps"] = (world, lambda wp=wp, r=radius, n=n: loop(wp, speed_mps=10.0, corner_radius_m=r,
                                                                              n_frames=n))
    return seqs


def _parse_settings_sequences(items) -> dict:
    """``[SEQUENCE:]SETTING=DIR`` entries -> ``{(sequence, setting): DIR}`` (no sequence: the right lane)."""
    given = {}
    seqs = _rs_sequence_names()
    for a in items:
        if "=" not in a:
            raise SystemExit(f"--settings-sequence {a!r}: expected [SEQUENCE:]SETTING=DIR")
        key, d = a.split("=", 1)
        lane, _, name = key.rpartition(":")
        lane = lane or "right"
        if lane not in seqs or _render_setting(name) is None:
            raise SystemExit(f"--settings-sequence {a!r}: unknown sequence or setting; sequences {seqs}, "
                             f"settings {list(_render_settings())} or fast-n<M>")
        given[(lane, name)] = d
    return given


def _seed_list(arg, option: str, *, own: bool = False, at_least: int = 1) -> list:
    """``option``'s comma-separated render seeds (integers 0..2**31-1, no repeats; with ``own`` also ``demo`` or -1,
    the experiment's own seed; at least ``at_least`` of them) -> a list; SystemExit naming the bad entry otherwise."""
    out = []
    for x in str(arg).split(","):
        x = x.strip()
        x = "-1" if own and x == "demo" else x
        if not (x.isdigit() or (own and x == "-1")) or int(x) > 2**31 - 1:
            kind = "-1 or an integer 0.." if own else "an integer 0.."
            raise SystemExit(f"{option}: {x!r} is not a render seed ({kind}{2**31 - 1}); got {arg!r}")
        if int(x) in out:
            raise SystemExit(f"{option}: seed {x} given twice in {arg!r}")
        out.append(int(x))
    if len(out) < at_least:
        raise SystemExit(f"{option}: a spread needs at least {at_least} render seeds; got {arg!r}")
    return out


def _rs_seeds(arg) -> list:
    """``--rs-seeds``: comma-separated render seeds (integers >= 0, no repeats) -> a list."""
    return _seed_list(arg, "--rs-seeds")


def _rs_render_dir(cache_dir, sequence: str, n: int, setting: str, seed: int = 0) -> Path:
    """The cache folder of ``n`` frames of ``sequence`` rendered with ``setting`` (640x480, depth 2): tagged by spp,
    the low-pass width (``dnNone``: no denoising), the grain (``_g<grey>``), the matched noise (``_n<M>``), the edge
    refinement (``_e<K>x<share>``) and a render seed other than 0 (``_s<seed>``)."""
    from bslam.render.denoise import DenoiseSettings

    spp, dn, grain = _render_setting(setting)
    lp = (DenoiseSettings() if dn is True else dn).lowpass_sigma_px if dn else None
    tag = f"_g{grain:g}" if grain else ""
    if dn and dn is not True and dn.noise_spp:
        tag += f"_n{dn.noise_spp}"
    if dn and dn is not True and dn.edge_spp:
        tag += f"_e{dn.edge_spp}x{dn.edge_share:g}"
    if seed:
        tag += f"_s{int(seed)}"
    return Path(cache_dir) / f"rs_{sequence}_640x480_{n}_spp{spp}_d2_dn{lp}{tag}"


def _rs_sequence_names() -> list:
    return list(RENDER_SETTINGS_LANES) + [n for x in LOOPS for n in
                                          ((x[0], x[0] + "_10mps") if x[0] == "city_loop_right_turn" else (x[0],))]


def _names(arg, known, what: str, accept=None) -> list:
    """``arg`` (``all``/None or comma-separated names) -> the names; each must be in ``known`` or pass ``accept``."""
    names = list(known) if arg in (None, "all") else arg.split(",")
    bad = [n for n in names if n not in known and not (accept and accept(n))]
    if bad:
        extra = " (or fast-n<M>)" if accept else ""
        raise SystemExit(f"--rs-{what}: unknown {bad}; known: {list(known)}{extra} or 'all'")
    return names


def _upstream_verdict(ures) -> dict:
    """An upstream run's figures for the table: DSO's resets, the frames it reported, and whether its kept map is
    wrong (:func:`bslam.dso.first_map.check_first_map` judged a segment ``wrong`` against the ground truth: its poses
    are DOUBTFUL, left out of the ATE) - a wrong map DSO itself did not reset."""
    fm = (ures.meta.get("first_map") or {}).get("segments", [])
    ev = ures.meta.get("dso_events") or {}
    return {"resets": int(ev.get("resets", -1)), "wrong_map": any(r.get("verdict") == "wrong" for r in fm),
            "judged": any(r.get("verdict") in ("wrong", "right") for r in fm)}


def rs_summary(rows, settings) -> list:
    """Per sequence, the target of issue 29: upstream DSO's ATE on the last setting (fast) within 2x of the first
    (16 spp), run by run the worse of each, and no wrong map kept on it; beside the verdict, both settings' wrong-map
    rates with their 95 % intervals (:func:`_wrong_rates`). ``rows``: the table's rows (dicts with ``sequence``,
    ``setting``, ``backend``, ``ate_m``, ``wrong_map``, or ``error``). Returns one line per sequence."""
    ref, fast = settings[0], settings[-1]
    out = []
    for sq in dict.fromkeys(r["sequence"] for r in rows):
        a, b = ([r for r in rows if r["sequence"] == sq and r["setting"] == st and r["backend"].startswith("upstream")]
                for st in (fast, ref))
        if not a or not b or any("error" in r and not r.get("no_init") for r in a + b):
            out.append(f"{sq}: not compared (a run failed or is missing)")
            continue
        wrong = sum(bool(r.get("wrong_map")) for r in a)
        fa = max(r.get("ate_m", float("nan")) for r in a)
        fb = max(r.get("ate_m", float("nan")) for r in b)
        nan_a = any(not np.isfinite(r.get("ate_m", float("nan"))) for r in a)
        nan_b = any(not np.isfinite(r.get("ate_m", float("nan"))) for r in b)
        if nan_a or nan_b:
            ratio_txt = (f"worst ATE not comparable ({fast}: {'no vouched pose in a run' if nan_a else f'{fa:.4f} m'}, "
                         f"{ref}: {'no vouched pose in a run' if nan_b else f'{fb:.4f} m'})")
            ok = False
        else:
            r = fa / fb if fb > 0 else float("inf")
            ok = r <= 2.0
            ratio_txt = f"worst ATE {fa:.4f} m vs {fb:.4f} m = {r:.2f}x (target <= 2x)"
        ok = ok and wrong == 0
        out.append(f"{sq}: {fast} vs {ref}: {ratio_txt}; wrong map kept in {wrong}/{len(a)} {fast} runs"
                   f"{_wrong_rates(a, b, fast, ref)}: {'met' if ok else 'NOT met'}")
    return out


def _wrong_rates(a, b, fast: str, ref: str) -> str:
    """The wrong-map rates of both settings with their 95 % intervals (:func:`bslam.eval.metrics.binomial_interval`:
    upstream DSO is multi-threaded, a run's map is random, so a count of a few runs is no rate): ``a`` the fast runs,
    ``b`` the reference runs. Information beside the verdict, which stays "no wrong map on fast"."""
    from bslam.eval.metrics import binomial_interval

    def rate(rows):
        k = sum(bool(r.get("wrong_map")) for r in rows)
        lo, hi = binomial_interval(k, len(rows))
        return k, len(rows), lo, hi

    (_, _, la, ha), (kb, nb, lb, hb) = rate(a), rate(b)
    overlap = "overlap" if la <= hb and lb <= ha else "do not overlap"
    return (f" (95 % interval {100 * la:.0f}-{100 * ha:.0f} %), in {kb}/{nb} {ref} runs ({100 * lb:.0f}-{100 * hb:.0f} "
            f"%; the intervals {overlap})")


def _render_settings_table(args, scratch: Path, upstream) -> list:
    """Both backends on issue 29's sequences per render setting (upstream ``--rs-upstream-runs`` times per cell);
    prints the table and the per-sequence verdict, returns the failed rows."""
    from bslam.datasets.bslam_layout import Sequence
    from bslam.dso.builtin import run_builtin
    from bslam.effects.photometric import PhotometricSettings
    from bslam.render.sequence import render_scene
    from bslam.trajectory import read_trajectory, write_tum

    given = _parse_settings_sequences(args.settings_sequence)
    seq_names = _names(getattr(args, "rs_sequences", None), _rs_sequence_names(), "sequences")
    set_names = _names(getattr(args, "rs_settings", None) or ",".join(DEFAULT_RS_SETTINGS), list(_render_settings()),
                       "settings", accept=lambda n: _render_setting(n) is not None)
    runs = int(getattr(args, "rs_upstream_runs", 2))
    seeds = _rs_seeds(getattr(args, "rs_seeds", "0"))
    n_max = getattr(args, "rs_frames", None)
    builders = _rs_sequences()
    rows, lengths = [], {}
    for sq in seq_names:
        world, build = builders[sq]
        # through a TUM file, as `bslam trajectory ... --out F.tum` + `bslam render --trajectory F.tum` do
        write_tum(scratch / f"rs_{sq}.tum", build())
        traj = read_trajectory(scratch / f"rs_{sq}.tum")
        n = len(traj) if n_max is None else min(len(traj), int(n_max))
        lengths[sq] = n
        for name, seed in ((nm, sd) for nm in set_names for sd in seeds):
            spp, dn, grain = _render_setting(name)
            mine = seed == 0 and (sq, name) in given  # --settings-sequence gives seed 0's frames
            d = Path(given[(sq, name)] if mine else _rs_render_dir(args.cache_dir, sq, n, name, seed))
            label = {"setting": name, "sequence": sq, "seed": seed}
            try:
                if not mine:
                    print(f"[vo bench] rendering {sq} {name} seed {seed} -> {d} (resumes if interrupted)",
                          file=sys.stderr, flush=True)
                    render_scene(world, d, trajectory=traj, frames=n, spp=spp, width=640, height=480, max_depth=2,
                                 denoise=dn, photometric=PhotometricSettings(grain_grey=grain) if grain else None,
                                 progress=False, seed=seed)
                seq = Sequence.open(d)
            except Exception as e:
                rows.append({**label, "backend": "render", "error": f"{type(e).__name__}: {e}"})
                continue
            gt = seq.ground_truth.T_world_cam
            try:
                res = run_builtin(seq, preset="default")
                m = _metrics(res, gt)
                rows.append({**label, "backend": "builtin/default", **m,
                             "init": "yes" if res.tracked.any() else "no", "resets": max(m["segments"] - 1, 0),
                             "wrong_map": None})
            except Exception as e:
                rows.append({**label, "backend": "builtin/default", "error": f"{type(e).__name__}: {e}"})
            for k in range(runs):
                work = scratch / f"rs_{sq}_{name}_s{seed}_upstream0_{k}"
                backend = f"upstream/0 #{k + 1}"
                try:
                    ures = upstream(seq, preset=0, mode=1, work_dir=work, keep_work=True)
                    v = _upstream_verdict(ures)
                    m = _metrics(ures, gt)
                    init = "?" if v["resets"] < 0 else ("yes" if v["resets"] == 0 and ures.has_pose.any() else "no")
                    rows.append({**label, "backend": backend, **m, **v, "init": init})
                except Exception as e:
                    row = {**label, "backend": backend, "error": f"{type(e).__name__}: {e}"}
                    if "result is empty" in str(e):  # DSO ran and reported nothing: a figure, not a failure
                        row.update(no_init=True, error="no pose reported: did not initialise")
                    rows.append(row)
                if not args.keep_scratch:
                    shutil.rmtree(work, ignore_errors=True)
    hdr = (f"{'sequence':<27} {'setting':<12} {'seed':>4} {'backend':<16} {'init':>4} {'resets':>6} {'tracked%':>8} "
           f"{'wrong map':>9} {'ATE m':>8} {'ATE %':>7}")
    print(f"render settings (issues 21, 29): 640x480, max depth 2, frames per sequence "
          f"{', '.join(f'{k} {v}' for k, v in lengths.items())}; render seed(s) {seeds}; upstream preset 0, mode 1, "
          f"{runs} run(s) per cell and seed (the verdict pools the seeds); "
          f"'wrong map' = a map DSO kept that the first-map check (against the ground truth) judged wrong: its "
          f"poses are DOUBTFUL and left out of the ATE")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        if "error" in r:
            print(f"{r['sequence']:<27} {r['setting']:<12} {r.get('seed', 0):>4} {r['backend']:<16} "
                  f"{'' if r.get('no_init') else 'FAILED: '}{' '.join(r['error'].split())[:200]}")
            continue
        wm = "-" if r.get("wrong_map") is None else ("WRONG" if r["wrong_map"] else
                                                     ("no" if r.get("judged") else "n/j"))
        print(f"{r['sequence']:<27} {r['setting']:<12} {r.get('seed', 0):>4} {r['backend']:<16} {r['init']:>4} "
              f"{r['resets']:>6d} "
              f"{r['tracked']:>8.1f} {wm:>9} {r['ate_m']:>8.4f} {r['ate_pct']:>7.3f}")
    if len(set_names) >= 2:
        for line in rs_summary(rows, set_names):
            print(line)
    return [r for r in rows if "error" in r and not r.get("no_init")]


if __name__ == "__main__":
    sys.exit(main())
