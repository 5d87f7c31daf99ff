"""Run a study: plan the variants' stages, run each distinct stage once through an executor, tabulate.

The study folder::

    OUT/study.json       the plan (runs, axis values, stage hashes) and what each task did
    OUT/store/<stage>/<hash>/   the stage store shared by the variants (bslam.experiment.stages.StageStore)
    OUT/runs/<vNNN_sS>/  one run folder per variant and seed (render and other folders link into the store)
    OUT/study.csv, OUT/study.md, OUT/plots/*.png, OUT/study.rrd   the results (bslam.study.results)
    OUT/timings.csv      the wall-time columns (render_s, vo_s), apart: study.csv is the same bytes on a rerun

Stage hashes come from the inputs alone (:func:`bslam.experiment.runner.plan_stages`), so before anything
runs the planner knows which variants share a render or a VO. The tasks, in two rounds:

1. one ``trajectory`` task per distinct trajectory;
2. per distinct render, frame chunks of ``render_chunk_frames`` (in order with the closed-loop auto exposure,
   at once otherwise); per distinct VO, one task that finishes the render and runs the VO (after the
   chunks); per variant, one task that runs all its stages, reusing from the store what is there.
   Which stages run as chunks or tasks of their own, and what they wait for, is read from the stage table
   (:data:`bslam.experiment.stage_table.STAGE_TABLE`: ``study`` and ``reads``).

Rerunning a study redoes nothing (every stage is found in the store); an interrupted study resumes (the
store's entries are finished or resume, frames per frame).

The folder is claimed and locked as a run folder is (:func:`bslam.experiment.runfolder.claim_study_folder`):
a study runs only into a new or empty folder or one of its own (marker ``.bslam_study.json``), and a second
study into the same folder stops at once naming the PID that holds it.

``force`` (``bslam study --force STAGE``) destroys nothing before the work that replaces it can start: once
the executor is up, the forced entries move to ``store/.replaced/<stage>/<hash>`` (one rename each); when the
study ends - finished, failed or (at the next start) killed - each such entry is dropped if its new entry
finished, and moved back otherwise (the run folders then read the old stage's outputs again).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from bslam.errors import ConfigError
from bslam.experiment.runfolder import claim_study_folder
from bslam.experiment.runner import plan_stages
from bslam.experiment.stages import STAGES, StageBook, StageStore
from bslam.fsutil import atomic_write_json
from bslam.study.config import StudyConfig, load_study, study_from_dict
from bslam.study.executors import Executor, Task, make_executor
from bslam.study.tasks import render_task, stage_task, warm_worker

__all__ = ["StudyResult", "run_study", "plan_tasks"]


@dataclass
class StudyResult:
    """What :func:`run_study` returns.

    Attributes
    ----------
    out_dir : the study folder; study : the parsed study
    rows : one dict per variant (axis values, metrics' mean and spread over seeds)
    table : the Markdown table (``study.md``); csv, md, rrd : their paths; plots : PNG paths
    timings_csv : ``timings.csv``, the wall-time columns (``study.csv`` holds the results only)
    tasks : {task key: {kind, tries, wall_s, result}}
    cache : {"stages_ran": n, "stages_reused": n, "frames_rendered": n}
    wall_s : wall time [s]; tasks_wall_s : of it, the time the executor ran tasks (without planning and results)
    """

    out_dir: Path
    study: StudyConfig
    rows: list = field(default_factory=list)
    table: str = ""
    csv: Path | None = None
    timings_csv: Path | None = None
    md: Path | None = None
    plots: list = field(default_factory=list)
    rrd: Path | None = None
    tasks: dict = field(default_factory=dict)
    cache: dict = field(default_factory=dict)
    wall_s: float = 0.0
    tasks_wall_s: float = 0.0


def _as_study(study) -> StudyConfig:
    if isinstance(study, StudyConfig):
        return study
    if isinstance(study, dict):
        return study_from_dict(study)
    return load_study(study)


def _absolute(st: StudyConfig) -> StudyConfig:
    """Run folders, store and input folders as absolute paths (workers may run elsewhere: Ray)."""
    out = st.out_dir.resolve()
    st.output = str(out)
    st.base_dir = str(Path(st.base_dir).resolve())
    for v in st.variants:
        v.data["output"] = str(out / "runs" / v.run_id)
        v.config.output = v.data["output"]
        v.config.base_dir = st.base_dir
    return st


def _n_frames(store: StageStore, h_traj: str) -> int:
    p = store.entry("trajectory", h_traj) / "ground_truth.tum"
    return sum(1 for ln in p.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#"))


_BASE_MB = 512  # what a task declares by default: a Python process with numpy, scipy and the fusion


def _render_mb(cfg) -> int:
    """MiB a render task declares: the renderer's own estimate (:mod:`bslam.render.memory`)."""
    from bslam.render.memory import estimate_render_bytes

    t = cfg.effects.timing or {}
    timed = float(t.get("line_delay_us", 0) or 0) > 0 or bool(t.get("motion_blur", False))
    est = estimate_render_bytes(cfg.camera.width, cfg.camera.height, cfg.render.spp, cfg.render.sampler, timed=timed,
                                denoise=cfg.render.denoise)
    return int(est / 2**20) + 1


def plan_tasks(st: StudyConfig, store: StageStore, hashes: dict, round: int) -> list[Task]:
    """The tasks of round 1 or 2 (see the module docstring); round 2 needs round 1's trajectories in the store."""
    if round == 1:
        traj, seen = [], set()
        for v in st.variants:
            h = hashes[v.run_id]["trajectory"]
            if h not in seen and not store.has("trajectory", h):
                seen.add(h)
                traj.append(Task(f"trajectory:{h[:12]}", stage_task,
                                 (v.data, f"{st.source_file} ({v.run_id})", st.base_dir, str(store.root), "trajectory"),
                                 {"expect": hashes[v.run_id]},
                                 cpus=st.resources["cpus"], memory_mb=st.resources["memory_mb"] or _BASE_MB,
                                 kind="trajectory"))
        return traj
    res = st.resources
    file = st.source_file
    kw = {"cpus": res["cpus"], "memory_mb": res["memory_mb"] or _BASE_MB}

    def args(v, *rest):
        return (v.data, f"{file} ({v.run_id})", st.base_dir, str(store.root), *rest)

    from bslam.experiment.stage_table import STAGE_TABLE

    chunked = [s for s in STAGES if STAGE_TABLE[s].study == "chunks"]
    tasked = [s for s in STAGES if STAGE_TABLE[s].study == "task"]
    if chunked not in ([], ["render"]):  # frame chunks are the render's (render_frames)
        raise ConfigError(f"plan_tasks: only the render stage runs in frame chunks, the stage table says {chunked}")
    tasks: list[Task] = []
    chunks: dict[str, list[str]] = {}  # render key -> its chunk tasks
    own: dict[tuple, str] = {}  # (stage, key) -> the task that runs it
    for v in st.variants:
        hs = hashes[v.run_id]
        hr = hs.get("render", "none")
        if chunked and hr != "none" and hr not in chunks and not store.has("render", hr):
            n = _n_frames(store, hs["trajectory"])
            size = st.render_chunk_frames or n
            agc = (v.config.effects.photometric or {}).get("exposure_mode") == "agc"
            keys = []
            for a in range(0, n, size):
                key = f"render:{hr[:12]}:{a}"
                tasks.append(Task(key, render_task, args(v, a, min(a + size, n)), {"expect": hs},
                                  deps=tuple(keys[-1:]) if agc else (),
                                  kind="render chunk", cpus=res["cpus"],
                                  memory_mb=res["memory_mb"] or _render_mb(v.config)))
                keys.append(key)
            chunks[hr] = keys
        mine = []
        for name in tasked:  # after the chunks and the tasks of the stages it reads (the stage table's reads)
            h = hs[name]
            if h == "none":
                continue
            if (name, h) not in own:
                reads = STAGE_TABLE[name].reads
                deps = [k for r in reads if r in chunked for k in chunks.get(hs[r], ())]
                deps += [own[(r, hs[r])] for r in reads if (r, hs[r]) in own]
                key = f"{name}:{h[:12]}"
                tasks.append(Task(key, stage_task, args(v, name), {"expect": hs}, deps=tuple(deps), kind=name, **kw))
                own[(name, h)] = key
            mine.append(own[(name, h)])
        tasks.append(Task(f"run:{v.run_id}", stage_task, args(v, None), {"expect": hs}, deps=tuple(mine),
                          kind="variant", **kw))
    return tasks


REPLACED = ".replaced"  #: store/.replaced/<stage>/<hash>: an entry --force replaces, until its new one finished


def _force(st: StudyConfig, store: StageStore, hashes: dict, force) -> None:
    """Set the store entries of the forced stages aside (one rename each, see the module doc) and clear those
    stages in the run folders (manifest removed; outputs that are copies of the entry set aside removed, others
    moved to ``superseded/``), so they run again (once), from scratch: a stage that resumes from its own outputs
    (the VO loads a ``vo.tum`` of the same settings, the renderer keeps finished frames) finds none."""
    from bslam.experiment.stage_table import STAGE_TABLE

    for stage in force:
        spec = STAGE_TABLE[stage]
        for v in st.variants:
            h = hashes[v.run_id][stage]
            aside = None
            if h != "none":
                e, aside = store.entry(stage, h), store.root / REPLACED / stage / h
                if e.is_dir() and not aside.exists():  # an entry set aside before and not settled stays the old one
                    aside.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(e, aside)
                elif e.is_dir():
                    shutil.rmtree(e)
            rd = Path(v.data["output"])
            book = StageBook(rd)
            if h != "none" and rd.is_dir():
                man = book.manifest(stage) or {}
                same = man.get("hash") == h and aside is not None and aside.is_dir()
                clear = spec.clear(v.config)
                book.set_aside(stage, str(man.get("hash") or h), clear if clear is not None else spec.outputs(v.config),
                               copies_of=aside if same else None)
            (rd / "stages" / f"{stage}.json").unlink(missing_ok=True)


def _settle(st: StudyConfig, store: StageStore, hashes: dict) -> list[str]:
    """Drop each set-aside entry whose new entry finished; move back the others (a forced stage that did not
    finish: failed, or killed in an earlier run) and give the run folders their outputs again. Returns the
    entries moved back (``stage/hash``)."""
    root = store.root / REPLACED
    back = []
    if not root.is_dir():
        return back
    for stage_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        for aside in sorted(p for p in stage_dir.iterdir() if p.is_dir()):
            stage, h = stage_dir.name, aside.name
            if store.has(stage, h):
                shutil.rmtree(aside)
                continue
            e = store.entry(stage, h)
            if e.is_dir():
                shutil.rmtree(e)
            e.parent.mkdir(parents=True, exist_ok=True)
            os.replace(aside, e)
            back.append(f"{stage}/{h[:12]}")
            for v in st.variants:  # run folders whose forced stage did not finish read the old outputs again
                if hashes.get(v.run_id, {}).get(stage) == h:
                    rd = Path(v.data["output"])
                    if rd.is_dir() and not StageBook(rd).is_done(stage, h):
                        store.fetch(stage, h, rd)
        if not any(stage_dir.iterdir()):
            stage_dir.rmdir()
    if not any(root.iterdir()):
        root.rmdir()
    return back


def run_study(study, *, executor: str | Executor = "local", address: str | None = None, workers: int | None = None,
              force=(), verbose: bool = True, dashboard: bool = False, threads: int | None = None) -> StudyResult:
    """Run a study (a study TOML path, a dict or a :class:`StudyConfig`) into its folder.

    Parameters
    ----------
    executor : ``"local"`` (a process pool, default), ``"ray"``, or an :class:`~bslam.study.executors.Executor`
        (one without a ``warmup`` gets :func:`bslam.study.tasks.warm_worker`)
    address : Ray cluster address (``"auto"``, ``"ray://host:10001"``); None starts a local loopback instance
    workers : local processes, or the CPUs of a local Ray instance (default: this machine's CPUs)
    threads : threads of each local process (default: this machine's CPUs // workers); Ray tasks use their
        declared ``resources.cpus``
    force : stage names to redo once for every variant even though the store has them
    verbose : one line per finished task
    dashboard : with ``executor="ray"`` and no address: start the local instance with its dashboard (on 127.0.0.1)

    Every variant is validated before anything runs (:func:`bslam.study.load_study`).
    """
    t0 = time.perf_counter()
    st = _absolute(_as_study(study))
    bad = sorted(set(force) - set(STAGES))
    if bad:
        raise ConfigError(f"force: unknown stage(s) {bad}; stages: {', '.join(STAGES)}")
    hashes = {v.run_id: plan_stages(v.config) for v in st.variants}
    check_axes_matter(st, hashes)
    with claim_study_folder(st.out_dir, st.name):
        return _run_claimed(st, t0, executor, address, workers, force, verbose, dashboard, threads, hashes)


def check_axes_matter(st: StudyConfig, hashes: dict) -> None:
    """Refuse an axis that changes no stage's inputs: its variants would be the same runs labelled with values
    none of them used (``scene.name`` over worlds, even unknown ones, on a base whose VO is synthetic and
    whose trajectory is generated: no stage loads the scene). ``hashes``: :func:`plan_stages` per run id."""
    import dataclasses

    from bslam.experiment.stage_table import STAGE_TABLE, stage_key

    def unnamed(v):  # evaluation and logging keys hold the run's name, which every variant has its own of
        h = dict(hashes[v.run_id])
        cfg = dataclasses.replace(v.config, name="")
        for s in ("evaluation", "logging"):
            if h.get(s, "none") != "none":
                h[s] = stage_key(STAGE_TABLE[s], cfg, h)[0]
        return tuple(sorted(h.items()))

    keys = {}
    for i, a in enumerate(st.axes):
        if len(a.values) < 2:
            continue
        groups: dict = {}
        for v in st.variants:  # the runs that differ only in this axis' value (with zip: all axes move together)
            others = () if st.combine == "zip" else tuple(
                json.dumps(v.values[b.key], sort_keys=True, default=str) for j, b in enumerate(st.axes) if j != i)
            if v.run_id not in keys:
                keys[v.run_id] = unnamed(v)
            groups.setdefault((others, v.seed), []).append(keys[v.run_id])
        compared = [g for g in groups.values() if len(g) > 1]
        if compared and all(len(set(g)) == 1 for g in compared):
            base = st.variants[0].config
            raise ConfigError(f"{st.source_file}: axes.{a.key}: changes no stage's inputs (every value gives the same "
                              f"trajectory, render, VO, GNSS, fusion, ...): the base does not use it (vo.backend = "
                              f"{base.vo.backend!r}, trajectory.source = {base.trajectory.source!r}), so its "
                              "variants would be one run labelled with values none of them used; remove the axis or "
                              "make the base use it")


def _run_claimed(st: StudyConfig, t0: float, executor, address, workers, force, verbose, dashboard,
                 threads, hashes) -> StudyResult:
    from bslam.study.results import write_results

    out = st.out_dir
    store = StageStore(out / "store")

    def say(msg):
        if verbose:
            print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)

    back = _settle(st, store, hashes)  # what a study killed during a --force left set aside
    if back:
        say(f"restored {len(back)} store entr{'y' if len(back) == 1 else 'ies'} an interrupted --force had set "
            f"aside: {', '.join(back)}")
    ex = executor if isinstance(executor, Executor) else make_executor(
        executor, workers=workers, address=address, max_retries=st.resources["max_retries"], dashboard=dashboard,
        threads=threads, warmup=warm_worker)
    if ex.warmup is None:  # an executor given without a warm-up of its own gets the study's
        ex.warmup = warm_worker
    if ex.log is None:  # what the executor does itself (a Ray instance started, stopped: seconds) goes to the log
        ex.log = say

    def done(rec):
        r = rec.result or {}
        what = (f"{r.get('rendered', 0)} frame(s) rendered" if rec.kind == "render chunk"
                else ", ".join(f"{k}={v}" for k, v in (r.get("stages") or {}).items() if v != "skipped"))
        say(f"{rec.key}: done in {rec.wall_s:.1f} s ({what})" + (f", try {rec.tries}" if rec.tries > 1 else ""))

    records = {}
    try:
        ex.start()  # the executor is up (a Ray cluster connected, the pool's processes started) before --force
        say(f"study {st.name!r}: {len(st.variants)} run(s) ({len(st.variants) // len(st.seeds)} variant(s) x "
            f"{len(st.seeds)} seed(s)) on {ex.name} with {ex.workers} worker(s)"
            + (f" of {ex.threads} thread(s)" if getattr(ex, "threads", None) else "") + f" -> {out}")
        _force(st, store, hashes, force)
        t_tasks = time.perf_counter()
        for rnd in (1, 2):
            tasks = plan_tasks(st, store, hashes, rnd)
            if tasks:
                records.update(ex.run(tasks, on_done=done))
    finally:
        ex.close()
        back = _settle(st, store, hashes)
        if back:
            say(f"--force: the study stopped before {', '.join(back)} finished again; the old entries are back")
    t_tasks = time.perf_counter() - t_tasks
    tasks = {k: {"kind": r.kind, "tries": r.tries, "wall_s": round(r.wall_s, 3), "result": r.result}
             for k, r in records.items()}
    atomic_write_json(out / "study.json", {
        "name": st.name, "source": st.source_file, "executor": ex.name, "workers": ex.workers,
        "threads": getattr(ex, "threads", None),
        "axes": [{"key": a.key, "values": a.values, "labels": a.labels} for a in st.axes], "seeds": st.seeds,
        "runs": [{"run_id": v.run_id, "variant": v.index, "seed": v.seed, "values": v.values,
                  "hashes": hashes[v.run_id]} for v in st.variants],
        "tasks": tasks})
    res = StudyResult(out, st, tasks=tasks, tasks_wall_s=t_tasks)
    write_results(res)
    res.wall_s = time.perf_counter() - t0
    say(f"study {st.name!r} finished in {res.wall_s:.1f} s: {res.cache}")
    return res
