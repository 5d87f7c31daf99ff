"""Study executors: one render-bound study, and their overhead per long task.

``python benchmarks/study.py [--frames 32 --size 320x240 --chunk 8] [--only study|overhead] [--task-s 30 --tasks 4]``

The study: 2 renders (rolling shutter off / on) x 2 GNSS sigmas (4 variants sharing the renders), synthetic VO
(the frames are rendered, ``render.options.force``, but the VO costs nothing), frame chunks of ``--chunk``
frames. Each row runs it from an empty study folder.

What is compared (a worker is one core, as a Ray task of ``num_cpus = 1`` is; the renderer's thread pool takes
the worker's ``threads``):

* ``bare loop``: the same tasks called one after the other in this process on one thread (no executor, no
  pool): the work itself;
* ``local x1``: the process pool, 1 worker of 1 thread - the bare loop plus the pool's costs;
* ``local x2``: 2 workers of 1 thread each - the speed-up target is against ``local x1``;
* ``local x1 2 thr``: 1 worker using both cores (2 threads): how well one process uses 2 cores (Python parts of
  a task - scene set-up, denoiser, PNG writing, fusion - run on one core);
* ``ray x2``: the Ray instance a study starts itself (``--executor ray`` without ``--address``: 2 CPUs, loopback
  only, its own session folder and token), when Ray is installed;
* ``rerun (local x2)``: the study again on the finished folder (every stage from the store).

An untimed bare loop first compiles the kernels into Dr.Jit's disk cache (``~/.drjit``), so that no row pays
for compiling them. Columns: wall time of the whole study [s]; of its tasks alone [s] (``StudyResult.tasks_wall_s``: without the
planning, tables, plots and recording, which the bare loop does not do); CPU time of this process and its
pool workers [s] (not Ray's: its processes are not this process's children); speed-up of the task time against
``local x1``; per-task overhead ``(tasks wall - bare loop) / tasks`` [s] (local x1); Ray's task time against
``local x2``'s (same cores, same workers); the cache: stages run / reused and frames rendered. The load average
is printed before and after, and the capacity: the CPU time 2 busy processes get together over what 1 gets
(2.00 on 2 free cores; on a shared machine less, and no 2-worker speed-up can exceed it): compare the rows of
one run, and the CPU times.
Targets: local x2 >= 1.7 x local x1 with 2 free cores; Ray's overhead <= 10 % of the local pool's time.

The overhead table (``--only overhead`` for it alone): ``--tasks`` tasks of ``--task-s`` seconds each (default 4 of
30 s) on 2 workers, on the local pool and on the study's own Ray instance, as 2 chains (each task after the one
before it in its chain, as a study's stages wait for each other), so no task waits in a queue for a worker and
a task's wall time is its executor's doing. A task sleeps (``--busy``: spins on the CPU instead): on a machine
shared with other users a sleeping task's own time does not depend on their load, so what is measured is the
executor. Per task: its own time (measured inside it), its wall time from submission to its result in the study
process, and the overhead = wall - own time [s]; per executor: its start and stop [s] (Ray: ``ray.init`` of a new
instance and its shutdown; the pool: spawning its processes and joining them) and the whole run's wall against
the chains' own time. No warm-up: the first task on each worker pays that worker's start (process, imports), as
a study's first task would without one. Targets (issue 32): Ray's overhead per task <= the pool's + 0.5 s; Ray's
start + stop <= 5 s.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path


def _study(out: Path, frames: int, w: int, h: int, chunk: int) -> dict:
    return {
        "name": "bench", "output": str(out), "render_chunk_frames": chunk,
        "metrics": ["render_s", "rmse_xy_m"],
        "base": {
            "scene": {"name": "city_straight"},
            "trajectory": {"frames": frames},
            "camera": {"width": w, "height": h},
            "render": {"spp": 4, "max_depth": 2, "options": {"force": True}},
            "vo": {"backend": "synthetic", "settings": {"scale": 0.5, "noise_pos_m": 0.01}},
            "fusion": {"cases": ["gps"], "sweep_case": "gps", "monte_carlo_runs": 0},
            "logging": {"plots": False, "rerun": False},
        },
        "axes": {"effects.timing.line_delay_us": [0, 30], "gnss.sigma_h_m": [0.5, 2.0]},
    }


def _bare(d: dict) -> tuple[float, int]:
    """The study's tasks, run by a plain loop in this process (same functions, same order)."""
    from bslam.experiment.runner import plan_stages
    from bslam.experiment.stages import StageStore
    from bslam.study.config import study_from_dict
    from bslam.study.runner import _absolute, plan_tasks

    before = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"  # one thread, as one worker of one core (the tasks apply it)
    t0 = time.perf_counter()
    st = _absolute(study_from_dict(d))
    store = StageStore(st.out_dir / "store")
    hashes = {v.run_id: plan_stages(v.config) for v in st.variants}
    n = 0
    for rnd in (1, 2):
        for t in plan_tasks(st, store, hashes, rnd):
            t.fn(*t.args, **t.kwargs)
            n += 1
    if before is None:
        del os.environ["OMP_NUM_THREADS"]
    else:
        os.environ["OMP_NUM_THREADS"] = before
    return time.perf_counter() - t0, n


def _spin(seconds: float, q) -> None:
    t0, c0 = time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        pass
    q.put(time.process_time() - c0)


def _capacity(seconds: float = 2.0) -> float:
    """CPU time 2 busy processes get together, over what 1 gets (2.0 on 2 free cores): the most any 2-worker
    speed-up can be here and now (other users' processes, the scheduler's per-session groups)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    got = []
    for n in (1, 2):
        q = ctx.Queue()
        ps = [ctx.Process(target=_spin, args=(seconds, q)) for _ in range(n)]
        for p in ps:
            p.start()
        for p in ps:
            p.join()
        got.append(sum(q.get() for _ in range(n)))
    return got[1] / max(got[0], 1e-9)


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the pool's workers, once the pool is closed)."""
    import resource

    return sum(getattr(resource.getrusage(w), f) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
               for f in ("ru_utime", "ru_stime"))


def _long_task(seconds: float, busy: bool) -> float:
    """One long task: sleeps (or spins) ``seconds``; returns its own time [s], measured inside it."""
    t0 = time.perf_counter()
    if busy:
        while time.perf_counter() - t0 < seconds:
            pass
    else:
        time.sleep(seconds)
    return time.perf_counter() - t0


def _overhead(name: str, n_tasks: int, task_s: float, busy: bool) -> dict:
    """Start an executor of 2 workers, run ``n_tasks`` long tasks as 2 chains, stop it; times in seconds."""
    from bslam.study.executors import Task, make_executor

    ex = make_executor(name, workers=2, **({"threads": 1} if name == "local" else {}))
    tasks = [Task(f"t{i}", _long_task, (task_s, busy), deps=(f"t{i - 2}",) if i >= 2 else (), kind="long")
             for i in range(n_tasks)]
    t0 = time.perf_counter()
    ex.start()
    t1 = time.perf_counter()
    try:
        recs = ex.run(tasks)
        t2 = time.perf_counter()
    finally:
        ex.close()
    t3 = time.perf_counter()
    per = [(k, r.result, r.wall_s, r.wall_s - r.result) for k, r in recs.items()]
    chain = sum(r.result for k, r in recs.items() if int(k[1:]) % 2 == 0)  # the first chain's own time
    return {"name": name, "start": t1 - t0, "stop": t3 - t2, "run": t2 - t1, "chain": chain, "tasks": per}


def overhead_table(n_tasks: int = 4, task_s: float = 30.0, busy: bool = False, with_ray: bool = True) -> list[dict]:
    """The executors' overhead per long task (local pool, then Ray if asked); prints the table, returns the rows."""
    if n_tasks < 2 or task_s <= 0:
        raise SystemExit("--tasks must be >= 2 and --task-s > 0")
    load0 = os.getloadavg()
    rows = [_overhead("local", n_tasks, task_s, busy)]
    if with_ray:
        rows.append(_overhead("ray", n_tasks, task_s, busy))
    print(f"\nexecutor overhead: {n_tasks} tasks of {task_s:g} s ({'spinning on a CPU' if busy else 'sleeping'}) on "
          f"2 workers, 2 chains; load average before {load0[0]:.1f}, after {os.getloadavg()[0]:.1f}")
    print(f"{'executor':<9} {'task':<5} {'own [s]':>8} {'wall [s]':>9} {'overhead [s]':>13}")
    for r in rows:
        for k, own, wall, ov in r["tasks"]:
            print(f"{r['name']:<9} {k:<5} {own:8.3f} {wall:9.3f} {ov:13.3f}")
    print(f"{'executor':<9} {'overhead/task mean [s]':>23} {'max [s]':>8} {'run wall - chain [s]':>21} "
          f"{'start [s]':>10} {'stop [s]':>9} {'start+stop [s]':>15}")
    for r in rows:
        ovs = [t[3] for t in r["tasks"]]
        r["mean"], r["max"] = sum(ovs) / len(ovs), max(ovs)
        print(f"{r['name']:<9} {r['mean']:23.3f} {r['max']:8.3f} {r['run'] - r['chain']:21.3f} {r['start']:10.2f} "
              f"{r['stop']:9.2f} {r['start'] + r['stop']:15.2f}")
    if with_ray:
        lo, ra = rows
        d, ss = ra["mean"] - lo["mean"], ra["start"] + ra["stop"]
        print(f"targets: ray overhead/task <= local + 0.5 s: {d:+.3f} s ({'met' if d <= 0.5 else 'NOT met'}); "
              f"ray start + stop <= 5 s: {ss:.2f} s ({'met' if ss <= 5.0 else 'NOT met'})")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--size", default="320x240", help="WxH pixels")
    ap.add_argument("--chunk", type=int, default=8, help="frames per render task")
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--only", choices=("study", "overhead"), default=None,
                    help="only the render-bound study, or only the executors' overhead on long tasks")
    ap.add_argument("--tasks", type=int, default=4, help="long tasks of the overhead table (2 chains)")
    ap.add_argument("--task-s", type=float, default=30.0, help="seconds each long task takes")
    ap.add_argument("--busy", action="store_true", help="long tasks spin on a CPU instead of sleeping")
    a = ap.parse_args(argv)
    w, h = (int(x) for x in a.size.lower().split("x"))
    try:
        import ray  # noqa: F401

        have_ray = not a.no_ray
    except ImportError:
        have_ray = False
    if a.only != "overhead":
        _study_table(a, w, h, have_ray)
    if a.only != "study":
        overhead_table(a.tasks, a.task_s, a.busy, with_ray=have_ray)
    return 0


def _study_table(a, w: int, h: int, have_ray: bool) -> None:
    from bslam.study import run_study
    from bslam.study.executors import RayExecutor

    root = Path(tempfile.mkdtemp(prefix="bslam_bench_study_"))
    rows = []  # (name, wall, result, tasks wall, cpu)
    load0 = os.getloadavg()
    cap0 = _capacity()
    try:
        _bare(_study(root / "warm-up", a.frames, w, h, a.chunk))  # untimed: compiles the kernels into Dr.Jit's
        # disk cache, so no row pays for compiling (a second study on a machine would not either)
        d = _study(root / "bare", a.frames, w, h, a.chunk)
        c0 = _cpu()
        wall, n_tasks = _bare(d)
        rows.append(("bare loop", wall, None, wall, _cpu() - c0))
        for name, kw in (("local x1", {"workers": 1, "threads": 1}), ("local x2", {"workers": 2, "threads": 1}),
                         ("local x1 2 thr", {"workers": 1, "threads": 2})):
            d = _study(root / name.replace(" ", "_"), a.frames, w, h, a.chunk)
            c0, t0 = _cpu(), time.perf_counter()
            res = run_study(d, verbose=False, **kw)
            rows.append((name, time.perf_counter() - t0, res, res.tasks_wall_s, _cpu() - c0))
        if have_ray:  # the instance a study starts itself (started and stopped inside run_study's wall)
            d = _study(root / "ray", a.frames, w, h, a.chunk)
            ex = RayExecutor(workers=2)
            t0 = time.perf_counter()
            res = run_study(d, executor=ex, verbose=False)
            rows.append(("ray x2", time.perf_counter() - t0, res, res.tasks_wall_s, None))
            ray_ss = (ex.start_s, ex.stop_s)
        d = _study(root / "local_x2", a.frames, w, h, a.chunk)
        c0, t0 = _cpu(), time.perf_counter()
        res = run_study(d, workers=2, threads=1, verbose=False)
        rows.append(("rerun (local x2)", time.perf_counter() - t0, res, res.tasks_wall_s, _cpu() - c0))
    finally:
        shutil.rmtree(root, ignore_errors=True)

    bare = rows[0][1]
    one = next(r[3] for r in rows if r[0] == "local x1")
    two = next(r[3] for r in rows if r[0] == "local x2")
    print(f"study: 4 variants (2 renders x {a.frames} frames at {w}x{h}, chunks of {a.chunk}), {n_tasks} tasks; "
          f"machine: {os.cpu_count()} CPUs; load average before {load0[0]:.1f}, after {os.getloadavg()[0]:.1f}")
    print(f"{'run':<18} {'wall [s]':>9} {'tasks [s]':>10} {'CPU [s]':>8} {'speed-up':>9} {'overhead/task [s]':>18} "
          f"{'vs local':>9} {'stages ran/reused':>18} {'frames rendered':>16}")
    for name, wall, res, tasks, cpu in rows:
        sp = f"{one / tasks:.2f}x" if name.startswith(("local", "ray")) else ""
        ov = f"{(tasks - bare) / n_tasks:.2f}" if name == "local x1" else ""
        vs = f"{tasks / two:.2f}" if name == "ray x2" else ""
        cache = f"{res.cache['stages_ran']}/{res.cache['stages_reused']}" if res is not None else ""
        fr = str(res.cache["frames_rendered"]) if res is not None else ""
        cp = f"{cpu:.1f}" if cpu is not None else ""
        print(f"{name:<18} {wall:9.1f} {tasks:10.1f} {cp:>8} {sp:>9} {ov:>18} {vs:>9} {cache:>18} {fr:>16}")
    print(f"capacity: 2 busy processes got {cap0:.2f}x the CPU of 1 before the rows, {_capacity():.2f}x after "
          "(2.00 = 2 free cores; the local x2 speed-up cannot exceed it)")
    if have_ray:
        print(f"ray x2: its instance started in {ray_ss[0]:.2f} s, stopped in {ray_ss[1]:.2f} s (in its wall, not in "
              "its tasks)")
    print("targets: local x2 >= 1.7x local x1 (2 free cores); ray x2 tasks <= 1.10 x local x2")


if __name__ == "__main__":
    raise SystemExit(main())
