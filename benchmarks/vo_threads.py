"""The built-in VO on one thread and on numba's pool, against upstream DSO: ``python benchmarks/vo_threads.py SEQ...``.

Each round runs, per sequence folder (a render, or a TUM-mono, EuRoC or KITTI folder with ground truth) and in
this order, the built-in VO (default preset) in a fresh process with ``OMP_NUM_THREADS=1`` and with the whole pool
(``--threads``), then upstream DSO (preset 0, mode 1) where ``BSLAM_DSO_BIN`` is set, so the three share the
machine's state; ``--rounds`` passes. Per run it prints frames/s (wall clock, as ``benchmarks/vo.py`` times
``run_builtin``: numba's kernels loaded by a 15-frame warm-up first), frames per CPU-second of the process, ATE
(Sim(3), mm; the built-in VO's over all its frames, upstream's over the frames it reports, its marginalised
keyframes, so the two are not on the same frames), the load average, and whether the poses on N threads are the same bytes as on one thread (they must be:
the kernels sum in a fixed order, :mod:`bslam.dso.builtin.kernels`). Exit status 1 when they differ or a run fails.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

_CHILD = r"""
import json, os, sys, time
import numpy as np
from bslam.backend import numba_threads
from bslam.datasets import open_sequence
from bslam.dso.accuracy import vo_accuracy
from bslam.dso.builtin import run_builtin
seq = open_sequence(sys.argv[1])
run_builtin(seq, preset="fast", max_frames=15)
t0, c0 = time.perf_counter(), time.process_time()
res = run_builtin(seq, preset="default")
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
np.save(sys.argv[2], res.T_vo_cam)
n, layer = numba_threads()
gt = seq.ground_truth.T_world_cam if seq.ground_truth is not None else None
ate = vo_accuracy(res, gt)["ate_m"] if gt is not None else float("nan")
print(json.dumps({"fps": len(seq) / wall, "fps_cpu": len(seq) / cpu, "ate_m": ate, "threads": n, "layer": layer,
                  "load": os.getloadavg()[0]}))
"""

_UPSTREAM = r"""
import json, os, sys
from bslam.datasets import open_sequence
from bslam.dso.accuracy import vo_accuracy
from bslam.dso.interface import get_backend
seq = open_sequence(sys.argv[1])
try:
    res = get_backend("upstream")(seq, preset=0, mode=1, work_dir=sys.argv[2])
except Exception as e:
    print(json.dumps({"error": " ".join(str(e).split())[:120], "load": os.getloadavg()[0]}))
    raise SystemExit(0)
gt = seq.ground_truth.T_world_cam if seq.ground_truth is not None else None
wall = res.timings.get("dso_wall_s", float("nan"))
print(json.dumps({"fps": len(seq) / wall, "ate_m": vo_accuracy(res, gt)["ate_m"] if gt is not None else float("nan"),
                  "load": os.getloadavg()[0]}))
"""


def _run(code: str, args: list, env: dict) -> dict:
    p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env)
    if p.returncode != 0:
        return {"error": (p.stderr.strip().splitlines() or ["no output"])[-1][:160]}
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequences", nargs="+", help="sequence folders with ground truth")
    ap.add_argument("--rounds", type=int, default=1, help="alternated passes (default 1)")
    ap.add_argument("--threads", type=int, default=None, help="threads of the parallel run (default: numba's pool)")
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error(f"--rounds must be >= 1, got {args.rounds}")
    if args.threads is not None and args.threads < 1:
        ap.error(f"--threads must be >= 1, got {args.threads}")
    for s in args.sequences:
        if not Path(s).is_dir():
            ap.error(f"{s}: not a folder")
    base = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    envs = {"1": {**base, "OMP_NUM_THREADS": "1"},
            "N": {**base, **({"OMP_NUM_THREADS": str(args.threads)} if args.threads else {})}}
    upstream = bool(os.environ.get("BSLAM_DSO_BIN"))
    print(f"{'round':>5} {'sequence':<44} {'fps 1 thr':>9} {'fps N thr':>15} {'upstream':>9} {'N/1':>5} {'N/up':>5} "
          f"{'CPU-fps 1/N':>11} {'ATE mm 1 / up':>15} {'load':>9} {'same bytes':>10}")
    bad = 0
    with tempfile.TemporaryDirectory(prefix="bslam_vo_threads_") as tmp:
        for r in range(1, args.rounds + 1):
            for s in args.sequences:
                out = {k: _run(_CHILD, [s, f"{tmp}/{k}.npy"], e) for k, e in envs.items()}
                up = _run(_UPSTREAM, [s, f"{tmp}/up_{r}_{Path(s).name}"], base) if upstream else {"error": "not set"}
                p = Path(s).resolve()  # a KITTI folder is sequences/NN: name it by the dataset folder too
                name = (f"{p.parents[1].name}/{p.name}" if p.name.isdigit() and len(p.parents) > 1 else p.name)[-44:]
                if "error" in out["1"] or "error" in out["N"]:
                    print(f"{r:>5} {name:<44} FAILED: {out['1'].get('error') or out['N'].get('error')}")
                    bad += 1
                    continue
                same = np.load(f"{tmp}/1.npy").tobytes() == np.load(f"{tmp}/N.npy").tobytes()
                bad += not same
                o1, on = out["1"], out["N"]
                ufps = up.get("fps", float("nan"))
                print(f"{r:>5} {name:<44} {o1['fps']:>9.1f} {on['fps']:>6.1f} ({on['threads']} {on['layer'][:4]}) "
                      f"{ufps:>9.1f} {on['fps'] / o1['fps']:>5.2f} {on['fps'] / ufps:>5.2f} "
                      f"{o1['fps_cpu']:>5.1f}/{on['fps_cpu']:<5.1f} {1e3 * o1['ate_m']:>7.2f} / "
                      f"{1e3 * up.get('ate_m', float('nan')):<5.2f} {o1['load']:>4.1f}-{up.get('load', on['load']):<4.1f} "
                      f"{'yes' if same else 'DIFFER':>10}" + (f"  upstream: {up['error']}" if "error" in up else ""))
    if bad:
        print(f"{bad} run(s) failed or differed between thread counts; exit status 1")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
