"""Run an experiment: trajectory -> render -> VO -> GNSS -> fusion -> evaluation -> logging.

Every stage reads and writes plain files in the run folder (layout: the README, "The run folder") and is
keyed by a hash of its inputs (:mod:`bslam.experiment.stages`): a stage whose inputs did not change
is reused, so re-running fusion variants after a long render takes seconds, and an interrupted run
resumes where it stopped.

This module is the driver only: what each stage reads, writes and runs is declared in
:mod:`bslam.experiment.stage_table`; the work is in :mod:`bslam.experiment.steps` (one module per stage);
the run folder's readers in :mod:`bslam.experiment.context`.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from bslam.errors import BslamError, ConfigError
from bslam.experiment.config import (
    ExperimentConfig,
    experiment_from_dict,
    experiment_to_dict,
    load_experiment,
    to_toml,
)
from bslam.experiment.context import RunContext, run_paths
from bslam.experiment.stage_table import STAGE_TABLE, plan_keys, stage_key
from bslam.experiment.stages import STAGES, StageBook, StageStore
from bslam.experiment.steps.common import response_file
from bslam.experiment.steps.imu import check_imu_size
from bslam.experiment.steps.render import make_renderer, render_kwargs, run_render
from bslam.fsutil import atomic_write_json, atomic_write_text

__all__ = ["RunResult", "run", "run_paths", "package_versions", "plan_stages", "render_frames"]


@dataclass
class RunResult:
    """What :func:`run` returns.

    Attributes
    ----------
    run_dir : the run folder
    stages : {stage: "ran" | "reused" | "skipped"}
    metrics : the content of ``metrics.json``
    summary : the summary table (text)
    plots : PNG paths; rrd : the Rerun recording (or None)
    wall_s : wall time of this call [s]
    """

    run_dir: Path
    stages: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    summary: str = ""
    plots: list = field(default_factory=list)
    rrd: Path | None = None
    wall_s: float = 0.0


def package_versions() -> dict:
    """Versions of Python, bslam and the packages a run depends on."""
    from importlib import metadata

    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in ("bslam", "numpy", "scipy", "mitsuba", "drjit", "rerun-sdk", "matplotlib", "filterpy",
                 "opencv-python-headless", "numba", "trimesh", "tqdm"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _as_config(experiment) -> ExperimentConfig:
    if isinstance(experiment, ExperimentConfig):
        return experiment
    if isinstance(experiment, dict):
        return experiment_from_dict(experiment)
    if isinstance(experiment, (str, os.PathLike)):
        return load_experiment(experiment)
    raise ConfigError(f"run: expected an ExperimentConfig, a dict or a TOML path, got {type(experiment).__name__}")


# ----------------------------------------------------------------------------- the driver

class _Run(RunContext):
    """A run folder being run: the :class:`~bslam.experiment.context.RunContext` its stages read, and the stage
    driver (reuse from the folder or the store, or run the stage's function and record it)."""

    def __init__(self, cfg: ExperimentConfig, run_dir: Path, verbose: bool, progress: bool, force: tuple,
                 store: StageStore | None = None):
        super().__init__(cfg, run_dir, verbose, progress)
        self.store = store  # a stage store shared with other run folders (a study), or None
        self.book = StageBook(run_dir)
        self.force = set(force)
        self.status: dict[str, str] = {}

    def run_stage(self, name: str) -> None:
        """Run (or reuse) one stage as its :data:`~bslam.experiment.stage_table.STAGE_TABLE` entry declares: its key
        from the table's inputs alone, its outputs, the function that does the work."""
        spec = STAGE_TABLE[name]
        skip = spec.skip(self.cfg)
        if skip is not None:
            status, msg = skip
            self.hashes[name] = "none"
            if status is not None:
                self.status[name] = status
            if msg:
                self.log(msg)
            return
        h, inputs = stage_key(spec, self.cfg, self.hashes)
        fn = spec.run(self.cfg)
        self.stage(name, h, inputs, spec.outputs(self.cfg), lambda: fn(self), spec.clear(self.cfg))

    def stage(self, name: str, h: str, inputs: dict, outputs: list[str], fn, clear: list[str] | None = None) -> None:
        self.hashes[name] = h
        forced = name in self.force
        if not forced and self.book.is_done(name, h):
            self.status[name] = "reused"
            self.log(f"{name}: inputs unchanged ({h[:12]}), reusing outputs")
            return
        if self.store is not None and not forced and self.store.fetch(name, h, self.dir):
            self.status[name] = "reused"
            self.log(f"{name}: inputs unchanged ({h[:12]}), reusing the stage store's outputs")
            return
        self.log(f"{name}: running ({h[:12]})" + (" (forced)" if forced else ""))
        clear = clear if clear is not None else outputs
        # forced: the outputs of the same inputs are moved aside too, so that a stage that resumes (the render's
        # frames, a VO result of the same settings) starts clean instead of reading them back
        moved = self.book.begin(name, h, clear, fresh=forced)
        if moved is not None:
            what = "the outputs of the forced stage's last run" if forced else "the outputs of other inputs"
            self.log(f"{name}: {what} were moved to {moved.relative_to(self.dir)}")
        if self.store is not None:
            self.store.prepare(name, h, self.dir, outputs)
        t0 = time.perf_counter()
        extra = fn() or {}
        wall = time.perf_counter() - t0
        self.book.finish(name, h, inputs, outputs, wall, extra)
        if self.store is not None:
            self.store.publish(name, h, self.dir, outputs, clear, self.book.manifest(name))
        self.status[name] = "ran"
        self.log(f"{name}: done in {wall:.1f} s")

    def check_sizes(self) -> None:
        """Sizes that need the trajectory (known after its stage, before the render): the IMU's sample count."""
        if self.cfg.imu.enabled:
            check_imu_size(self.cfg.imu, self.gt(), self.where)

    def _render_kwargs(self) -> dict:
        """The keyword arguments of ``render_sequence`` for this experiment's render stage."""
        return render_kwargs(self.cfg, response_file(self.cfg), self.clip)

    def renderer(self):
        """A :class:`~bslam.render.renderer.Renderer` built as ``render_sequence`` builds it for this render."""
        return make_renderer(self)


def plan_stages(experiment) -> dict:
    """``{stage: hash}`` of an experiment's stages, computed from the stage table alone
    (:mod:`bslam.experiment.stage_table`; nothing runs or is written); ``"none"`` for a stage that is skipped
    (no render for the synthetic VO, no IMU)."""
    return plan_keys(_as_config(experiment))


def render_frames(experiment, store, frame_range, *, progress: bool = False, warm: dict | None = None) -> dict:
    """Render frames ``[start, stop)`` of an experiment's render stage into its stage-store entry.

    The entry's ``sequence/`` resumes frame by frame (:func:`bslam.render.render_sequence`, ``frame_range``):
    chunks of one render can run at once as separate tasks, and the run whose render stage later finds the
    entry renders what is missing and finishes it. Needs the trajectory stage's entry in the store.

    ``warm``: a dict the caller keeps between calls (a study worker's): the loaded scene and the renderer of
    the last render are kept in it, so the next chunk of the same render neither reloads the scene nor
    rebuilds the renderer (the frames are the same: one serial render uses one renderer for all frames too).
    Another render replaces them.
    """
    from bslam.trajectory import read_tum

    cfg = _as_config(experiment)
    store = store if isinstance(store, StageStore) else StageStore(store)
    hashes = plan_stages(cfg)
    gt_path = store.entry("trajectory", hashes["trajectory"]) / "ground_truth.tum"
    if not store.has("trajectory", hashes["trajectory"]):
        raise BslamError(f"render_frames: the trajectory stage is not in the store yet ({gt_path})")
    seq_dir = store.entry("render", hashes["render"]) / "sequence"
    seq_dir.mkdir(parents=True, exist_ok=True)
    r = _Run(cfg, cfg.run_dir, False, progress, (), store=store)
    r.cache["gt"] = read_tum(gt_path, name="ground_truth")
    r.p["sequence"] = seq_dir
    from bslam.render.sequence import STATE_DIR
    from bslam.sequence import frame_name

    def n_done():
        return sum((seq_dir / STATE_DIR / f"{frame_name(k)}.json").is_file() for k in range(*frame_range))

    before = n_done()
    t0 = time.perf_counter()
    renderer, reused = None, False
    if before == frame_range[1] - frame_range[0]:  # all there (a resumed study): nothing to load
        return {"render": hashes["render"], "frames": list(frame_range), "wall_s": time.perf_counter() - t0,
                "rendered": 0, "warm": False}
    if warm is not None:
        if warm.get("render") == hashes["render"]:
            r.cache["scene"], renderer, reused = warm["scene"], warm["renderer"], True
        else:
            warm.clear()
            renderer = r.renderer()
            warm.update(render=hashes["render"], scene=r.scene(), renderer=renderer)
    run_render(r, frame_range=frame_range, renderer=renderer)
    return {"render": hashes["render"], "frames": list(frame_range), "wall_s": time.perf_counter() - t0,
            "rendered": n_done() - before, "warm": reused}


def run(experiment, *, run_dir=None, verbose: bool = True, progress: bool = True, force=(),
        take_over: bool = False, store=None, upto: str | None = None) -> RunResult:
    """Run an experiment (an :class:`ExperimentConfig`, a TOML path or a dict) into its run folder.

    Parameters
    ----------
    run_dir : override the config's ``output``
    verbose : print one line per stage (the same lines go to ``run.log``)
    progress : show progress bars (render, VO, Monte Carlo)
    force : stage names to redo even when their inputs did not change
    take_over : run into a folder claimed by another experiment, or a non-empty non-run folder
        (:mod:`bslam.experiment.runfolder`; ``bslam run --force``)
    store : a stage-store folder (or :class:`~bslam.experiment.stages.StageStore`) shared with other run
        folders: stages found there are not run again, stages run here are added to it (a study's variants)
    upto : stop after this stage (its outputs are written; ``metrics``/``summary`` stay empty before evaluation)

    Returns
    -------
    :class:`RunResult` (stages run/reused, metrics, summary table, plot and recording paths).

    The whole experiment is checked when it is loaded, before the folder is touched; then the folder is
    checked, locked and claimed (:func:`~bslam.experiment.runfolder.claim_run_folder`): another
    experiment's folder, a foreign non-empty folder or one another run is using raises
    :class:`~bslam.errors.RunFolderError`; an ``OSError`` while running becomes
    :class:`~bslam.errors.OutputError` naming the file.
    """
    from bslam.experiment.runfolder import claim_run_folder
    from bslam.fsutil import os_errors

    t0 = time.perf_counter()
    cfg = _as_config(experiment)
    bad = sorted(set(force) - set(STAGES))
    if bad:
        raise ConfigError(f"force: unknown stage(s) {bad}; stages: {', '.join(STAGES)}")
    if upto is not None and upto not in STAGES:
        raise ConfigError(f"upto: unknown stage {upto!r}; stages: {', '.join(STAGES)}")
    if store is not None and not isinstance(store, StageStore):
        store = StageStore(store)
    rd = Path(run_dir) if run_dir is not None else cfg.run_dir
    with claim_run_folder(rd, cfg.name, take_over=take_over) as lock, os_errors(rd, "cannot read or write"):
        return _run_claimed(cfg, rd, verbose, progress, force, t0, lock.previous_owner, store, upto)


def _run_claimed(cfg, rd: Path, verbose: bool, progress: bool, force, t0: float, previous_owner, store=None,
                 upto=None) -> RunResult:
    r = _Run(cfg, rd, verbose, progress, tuple(force), store=store)
    p = r.p
    d = experiment_to_dict(cfg)
    atomic_write_text(p["config"], to_toml(d, header=f"resolved experiment config (from {cfg.source_file or 'Python'})"))
    atomic_write_json(p["config_json"], d)
    atomic_write_json(p["versions"], package_versions())
    r.log(f"experiment {cfg.name!r} -> {rd}")
    if previous_owner is not None:
        r.log(f"run folder taken over from {previous_owner} (--force)")
    for name in STAGES:  # each stage as the stage table declares it, in order
        r.run_stage(name)
        if name == "trajectory":
            r.check_sizes()  # before the render: a size that needs the trajectory's duration
        if name == upto:
            break
    if upto is not None and STAGES.index(upto) < STAGES.index("evaluation"):
        return RunResult(rd, dict(r.status), wall_s=time.perf_counter() - t0)
    metrics = json.loads(p["metrics"].read_text())
    summary = p["summary"].read_text().rstrip("\n")
    man = r.book.manifest("evaluation") or {}
    plots = [rd / q for q in man.get("plots", [])]
    res = RunResult(rd, dict(r.status), metrics, summary, plots, p["rrd"] if p["rrd"].exists() and
                    r.status.get("logging") != "skipped" else None, time.perf_counter() - t0)
    r.log(f"finished in {res.wall_s:.1f} s; stages: " + ", ".join(f"{k}={v}" for k, v in res.stages.items()))
    return res
