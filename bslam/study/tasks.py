"""The functions a study's executor runs (module level, so they pickle): stages of one variant, frame chunks.

Each takes plain data (the experiment as a TOML-shaped dict, its file name and folder, the store folder), so
it runs the same in a local worker process and on a Ray node that shares the study folder.
"""

from __future__ import annotations

import os
import time

__all__ = ["stage_task", "render_task", "warm_worker"]

#: This process's warm render: the scene and renderer of the last render chunk it ran
#: (:func:`bslam.experiment.runner.render_frames`, ``warm``). A pool worker, or a Ray worker process that
#: Ray reuses for the next task, renders the next chunk of the same render without reloading the scene.
_WARM: dict = {}


def _threads() -> None:
    """Let the renderer's thread pool use this worker's share of the cores (``OMP_NUM_THREADS``: set by the
    local executor, and by Ray to a task's ``num_cpus``); without it, every worker would use all cores."""
    n = os.environ.get("OMP_NUM_THREADS", "")
    if n.isdigit() and int(n) > 0:
        from bslam.backend import set_thread_count

        set_thread_count(int(n))


def warm_worker() -> None:
    """What a local worker does when it starts, before its first task: its share of the cores, the imports
    every task needs and the renderer's backend (Mitsuba variant, LLVM), so that no task pays for them."""
    _threads()
    import bslam.experiment.evaluate  # noqa: F401 - fusion, GNSS and evaluation (a variant's stages)
    import bslam.experiment.runner  # noqa: F401
    import bslam.fusion  # noqa: F401
    import bslam.render.sequence  # noqa: F401
    from bslam.backend import mitsuba

    mitsuba()


def _config(data: dict, file: str, base_dir: str):
    from bslam.experiment.config import experiment_from_dict

    return experiment_from_dict(data, file=file, base_dir=base_dir)


def _check_keys(cfg, expect: dict | None, upto: str | None = None) -> None:
    """Raise when this worker computes other stage keys than the study's planner did (``expect``): its bslam code,
    its backends (Mitsuba variant, versions) or its input files differ from the planner's, and its results would
    sit under keys the study does not know, beside results of the other code."""
    if not expect:
        return
    from bslam.errors import BslamError
    from bslam.experiment.runner import plan_stages
    from bslam.experiment.stages import STAGES

    got = plan_stages(cfg)
    names = STAGES if upto is None else STAGES[: STAGES.index(upto) + 1]
    bad = [s for s in names if s in expect and got.get(s) != expect[s]]
    if bad:
        from bslam.digest import mitsuba_variant

        raise BslamError(f"{cfg.source_file}: this worker (pid {os.getpid()}, Mitsuba variant {mitsuba_variant()}) "
                         f"computes other keys than the study's planner for stage(s) {', '.join(bad)}: its bslam "
                         "code, its packages or Mitsuba variant, or the input files it sees differ from the "
                         "planner's machine (run every node with the same bslam, packages and files, and one variant: set "
                         "BSLAM_VARIANT on every node)")


def stage_task(data: dict, file: str, base_dir: str, store: str, upto: str | None = None,
               expect: dict | None = None) -> dict:
    """Run a variant's stages (up to ``upto``, all by default) in its run folder with the shared store.

    ``expect``: the planner's ``{stage: key}`` of this variant; a worker that computes other keys raises."""
    from bslam.experiment.runner import run

    _threads()
    t0 = time.perf_counter()
    cfg = _config(data, file, base_dir)
    _check_keys(cfg, expect, upto)
    res = run(cfg, store=store, upto=upto, verbose=False, progress=False)
    return {"stages": dict(res.stages), "wall_s": time.perf_counter() - t0, "pid": os.getpid()}


def render_task(data: dict, file: str, base_dir: str, store: str, start: int, stop: int,
                expect: dict | None = None) -> dict:
    """Render frames ``[start, stop)`` of a variant's render into the store (resumes per frame); ``expect`` as
    in :func:`stage_task`."""
    from bslam.experiment.runner import render_frames

    _threads()
    cfg = _config(data, file, base_dir)
    _check_keys(cfg, expect, "render")
    out = render_frames(cfg, store, (start, stop), warm=_WARM)
    out["pid"] = os.getpid()
    return out
