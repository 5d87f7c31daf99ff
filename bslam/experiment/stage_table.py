"""The one table of every stage's inputs; stage keys are computed from it alone.

Each stage of an experiment is a :class:`StageSpec`: what it reads and what it writes. Its key
(:func:`stage_key`) is the SHA-256 of exactly these inputs, and nothing else builds one: the runner
(:mod:`bslam.experiment.runner`), :func:`bslam.experiment.runner.plan_stages` and the study planner
(:mod:`bslam.study.runner`, through ``plan_stages``) all read this table.

======================  ========================================================================================
input                   what enters the key
======================  ========================================================================================
``config``              the stage's config keys (whole sections as dataclass dicts, lossless: floats exactly)
``reads``               the keys of the stages whose outputs it reads (so a change flows to its dependants)
``files``               SHA-256 of every file whose contents matter: the scene XML and every mesh/texture it
                        references (and their ``<include>`` files), the world's sidecar ``<stem>.json``,
                        ``effects.photometric.response_file`` (resolved against the config file's folder),
                        trajectory / VO / GNSS input files, a dataset's frames, calibration and ground truth
``code``                :func:`bslam.digest.code_fingerprint` of the stage's modules and every bslam module they
                        import, plus the bytes of the runner and config modules (the glue of every stage)
``backends``            installed versions of the packages the stage's numbers depend on (and, for the render,
                        the Mitsuba variant: llvm and cuda frames are not the same bytes)
======================  ========================================================================================

The runner's glue (``runner.py``, ``config.py``) is part of every stage's code: a change there reruns every stage.
Stage modules are listed per stage, so a change to, say, ``bslam/gnss/simulate.py`` reruns ``gnss`` and what
reads it, not the render.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from bslam.digest import code_fingerprint, digest, file_digest, files_digest, mitsuba_variant, package_versions_of
from bslam.errors import ConfigError, SceneError
from bslam.experiment.steps import evaluation as _evaluation
from bslam.experiment.steps import export as _export
from bslam.experiment.steps import fusion as _fusion
from bslam.experiment.steps import gnss as _gnss
from bslam.experiment.steps import imu as _imu
from bslam.experiment.steps import render as _render
from bslam.experiment.steps import trajectory as _trajectory
from bslam.experiment.steps import vo as _vo
from bslam.experiment.steps import vo_synthetic as _vo_synthetic
from bslam.experiment.steps.common import STREAM_GNSS, STREAM_IMU, export_output, response_file, section_seed

__all__ = ["StageSpec", "STAGE_TABLE", "stage_key", "plan_keys", "scene_files", "response_file", "GLUE"]

#: modules of the runner itself, part of every stage's code (hashed as files, not followed: they import every stage)
GLUE = ("bslam/experiment/runner.py", "bslam/experiment/config.py", "bslam/experiment/stage_table.py",
        "bslam/experiment/stages.py", "bslam/experiment/context.py")


def _nothing(cfg) -> dict:
    return {}


def _none(cfg):
    return None


@dataclass(frozen=True)
class StageSpec:
    """One stage: its inputs (what its key is made of), its outputs and the function that does it.

    Attributes
    ----------
    name : stage name (:data:`bslam.experiment.stages.STAGES`)
    reads : stages whose outputs (keys) it reads
    config : ``cfg -> dict`` of the config values it uses
    files : ``cfg -> {label: digest or {name: digest}}`` of the files whose contents matter
    code : ``cfg -> tuple`` of bslam module names it runs (followed through their imports)
    backends : package names whose installed versions enter the key
    variant : whether the Mitsuba variant enters the key
    outputs : ``cfg -> list`` of run-folder paths that must exist when it is done
    clear : ``cfg -> list`` of run-folder paths it owns (moved aside when its inputs change), None = outputs
    run : ``cfg -> function``: the function that does the work, ``f(ctx) -> dict`` (the manifest's extra
        record) with ``ctx`` a :class:`~bslam.experiment.context.RunContext` (:mod:`bslam.experiment.steps`)
    skip : ``cfg -> None`` (runs) or ``(status, message)``: the stage does not run (key "none"); status None
        = it is left out silently (as a run without ``[imu]`` or ``[export]``)
    check : ``cfg -> None``, raises ConfigError when the config cannot run this stage
    study : how a study's planner (:func:`bslam.study.runner.plan_tasks`) runs it ahead of the variants, once per
        distinct key: ``"chunks"`` (frame chunks that run at once, then finished by its dependants' task),
        ``"task"`` (one task of its own, after the chunks and tasks of the stages it reads), None (inside each
        variant's task, reused from the store where another variant ran it)
    """

    name: str
    reads: tuple = ()
    config: Callable = _nothing
    files: Callable = _nothing
    code: Callable = lambda cfg: ()  # noqa: E731
    backends: tuple = ("numpy",)
    variant: bool = False
    outputs: Callable = lambda cfg: []  # noqa: E731
    clear: Callable = _none
    run: Callable = lambda cfg: None  # noqa: E731
    skip: Callable = _none
    check: Callable = _none
    study: str | None = None
    extra: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- file helpers

def _where(cfg) -> str:
    return cfg.source_file or "experiment"


def _input_digest(cfg, p: str, key: str) -> dict:
    path = cfg.resolve_input(p)
    if not path.is_file():
        raise ConfigError(f"{_where(cfg)}: {key}: file not found: {path}")
    return {"path": p, "sha256": file_digest(path)}


def _scene_xml(cfg) -> Path:
    from bslam.scenes.loader import resolve_source

    name = cfg.scene.name
    src = str(cfg.resolve_input(name)) if name.endswith(".xml") else name
    return resolve_source(src)[0]


def scene_files(cfg, *, sidecar_only: bool = False) -> list[Path]:
    """The files the scene of ``cfg`` is made of: its XML, every file it references (``filename`` values after
    ``$`` substitution with ``[scene].params``; ``<include>`` files followed), and its sidecar ``<stem>.json``
    when there is one. ``sidecar_only``: the sidecar alone (what a world's default trajectory is read from).
    No Mitsuba needed; a referenced file that does not exist raises SceneError naming the XML."""
    from bslam.scenes.loader import parse_scene_xml

    xml = _scene_xml(cfg)
    sidecar = xml.with_suffix(".json")
    if sidecar_only:
        return [sidecar] if sidecar.is_file() else []
    out, seen, todo = [], set(), [xml]
    params = dict(cfg.scene.params or {})
    while todo:
        x = todo.pop()
        if x in seen:
            continue
        seen.add(x)
        out.append(x)
        if x.suffix.lower() != ".xml":
            continue
        info = parse_scene_xml(x)
        for _raw, p, what in info.referenced_files(params):
            rp = Path(p).resolve()
            if not rp.is_file():
                raise SceneError(f"{x}: {what} references {rp}, which does not exist")
            if rp not in seen:
                if what == "<include>":
                    todo.append(rp)
                else:
                    seen.add(rp)
                    out.append(rp)
    if sidecar.is_file():
        out.append(sidecar.resolve())
    return out


def _dataset_digest(cfg) -> dict:
    from bslam.datasets import open_sequence
    from bslam.dso.run import sequence_fingerprint

    seq = open_sequence(cfg.resolve_input(cfg.vo.sequence))
    return {"path": cfg.vo.sequence, "fingerprint": sequence_fingerprint(seq)}


# ----------------------------------------------------------------------------- per stage

def _asdict(x) -> dict:
    return dataclasses.asdict(x)


def _render_enabled(cfg) -> bool:
    if cfg.vo.sequence:
        return False
    return cfg.vo.backend not in ("synthetic", "file") or bool(cfg.render.options.get("force", False))


# trajectory
def _traj_config(cfg):
    if cfg.vo.sequence:
        return {"vo_sequence": cfg.vo.sequence}
    d = {"trajectory": _asdict(cfg.trajectory)}
    if cfg.trajectory.source == "default":
        d["scene"] = {"name": cfg.scene.name}  # the world whose default trajectory it is
    return d


def _traj_files(cfg):
    if cfg.vo.sequence:
        return {"dataset": _dataset_digest(cfg)}
    tc = cfg.trajectory
    if tc.source == "file":
        return {"trajectory.file": _input_digest(cfg, tc.file, "trajectory.file")}
    if tc.source == "default":
        return {"scene sidecar": files_digest(scene_files(cfg, sidecar_only=True), root=_scene_xml(cfg).parent)}
    return {}


def _traj_code(cfg):
    if cfg.vo.sequence:
        return ("bslam.datasets", "bslam.trajectory", _trajectory.__name__)
    return ("bslam.trajectory", "bslam.scenes.build", _trajectory.__name__)


# render
def _render_config(cfg):
    rc = cfg.render
    return {"scene": _asdict(cfg.scene), "camera": _asdict(cfg.camera), "render": _asdict(rc),
            "effects": _asdict(cfg.effects), "seed": rc.seed if rc.seed >= 0 else cfg.seed}


def _render_files(cfg):
    xml = _scene_xml(cfg)
    out = {"scene": files_digest(scene_files(cfg), root=xml.parent)}
    rf = response_file(cfg)
    if rf is not None:
        if not rf.is_file():
            raise ConfigError(f"{_where(cfg)}: effects.photometric.response_file: file not found: {rf}")
        out["effects.photometric.response_file"] = file_digest(rf)
    return out


def _render_code(cfg):
    from bslam.render.sequence import RENDER_CODE

    return (*RENDER_CODE, _render.__name__)


def _render_backends() -> tuple:
    from bslam.render.sequence import RENDER_BACKENDS

    return RENDER_BACKENDS


def _render_skip(cfg):
    if _render_enabled(cfg):
        return None
    return ("skipped", f"render: skipped (the VO reads {cfg.vo.sequence})" if cfg.vo.sequence
            else f"render: skipped (VO backend {cfg.vo.backend!r} needs no frames)")


# vo
def _vo_config(cfg):
    d = {"vo": _asdict(cfg.vo)}
    if cfg.vo.backend == "synthetic":
        d["seed"] = cfg.seed
    return d


def _vo_files(cfg):
    vc = cfg.vo
    out = {}
    if vc.backend == "file":
        out["vo.file"] = _input_digest(cfg, vc.file, "vo.file")
    if vc.sequence:
        out["dataset"] = _dataset_digest(cfg)
    if vc.backend == "upstream":  # the dso_dataset binary's bytes: another build gives another trajectory
        from bslam.dso.upstream import find_dso_binary

        try:
            out["dso_bin"] = file_digest(find_dso_binary((vc.settings or {}).get("dso_bin")))
        except Exception:  # noqa: BLE001 - not installed here: the stage reports it when it runs
            out["dso_bin"] = None
    return out


def _fusion_code(cfg) -> tuple:
    """The fusion stage's modules, with every built-in method's module: the registry imports them by name
    (:data:`bslam.fusion.base.BUILTIN_METHOD_MODULES`, ``importlib``), which the import scan does not follow, so
    without them an edit of the pose graph, the particle filter or the nonlinear filters left the key unchanged."""
    from bslam.fusion.base import BUILTIN_METHOD_MODULES

    return ("bslam.fusion", "bslam.fusion.montecarlo", "bslam.fusion.inputs", "bslam.experiment.fusion_io",
            "bslam.experiment.cases", "bslam.gnss.simulate", "bslam.dso.io", _fusion.__name__,
            *BUILTIN_METHOD_MODULES)


def _vo_code(cfg):
    b = cfg.vo.backend
    from bslam.dso.run import VO_CODE

    if b == "file":
        return (*VO_CODE, _vo.__name__)
    if b == "synthetic":
        return (*VO_CODE, "bslam.fusion.synthetic", _vo_synthetic.__name__)
    base = (*VO_CODE, _vo.__name__)
    if b in ("builtin", "upstream"):
        return (*base, f"bslam.dso.{b}")
    from bslam.dso.interface import get_backend

    mod = inspect.getmodule(get_backend(b))
    name = getattr(mod, "__name__", "")
    return base + ((name,) if name.startswith("bslam.") else ())


def _vo_foreign_code(cfg) -> dict:
    """Source bytes of a VO backend registered from outside bslam (its module file)."""
    b = cfg.vo.backend
    if b in ("file", "synthetic", "builtin", "upstream"):
        return {}
    from bslam.dso.interface import get_backend

    mod = inspect.getmodule(get_backend(b))
    name = getattr(mod, "__name__", "")
    if name.startswith("bslam."):
        return {}
    src = inspect.getsourcefile(mod) if mod is not None else None
    return {"backend module": {"module": name, "sha256": file_digest(src) if src else None}}


# gnss, imu
def _gnss_config(cfg):
    return {"gnss": _asdict(cfg.gnss), "seed": section_seed(cfg.seed, cfg.gnss.seed, STREAM_GNSS)}


def _gnss_files(cfg):
    return {"gnss.file": _input_digest(cfg, cfg.gnss.file, "gnss.file")} if cfg.gnss.file else {}


def _imu_config(cfg):
    return {"imu": _asdict(cfg.imu), "seed": section_seed(cfg.seed, cfg.imu.seed, STREAM_IMU),
            "source": _asdict(cfg.trajectory)}  # a generated trajectory's analytic motion


# export
def _export_outputs(cfg):
    return [export_output(f) for f in cfg.export.formats]


def _vo_run(cfg):
    b = cfg.vo.backend
    return _vo.run_vo_file if b == "file" else _vo_synthetic.run_vo_synthetic if b == "synthetic" else \
        _vo.run_vo_backend


def _export_check(cfg):
    if cfg.export.formats and not _render_enabled(cfg):
        raise ConfigError(f"{_where(cfg)}: [export] needs rendered frames, but vo.backend = {cfg.vo.backend!r} "
                          "renders none (set render.options.force = true)")


STAGE_TABLE: dict[str, StageSpec] = {s.name: s for s in (
    StageSpec(
        "trajectory", config=_traj_config, files=_traj_files, code=_traj_code,
        outputs=lambda cfg: ["ground_truth.tum"],
        run=lambda cfg: _trajectory.run_dataset_trajectory if cfg.vo.sequence else _trajectory.run_trajectory),
    StageSpec(
        "render", reads=("trajectory",), config=_render_config, files=_render_files, code=_render_code,
        backends=("numpy", "mitsuba", "drjit", "numba", "pillow", "opencv-python-headless"), variant=True,
        outputs=lambda cfg: ["sequence/times.txt", "sequence/camera.json", "sequence/frames"],
        clear=lambda cfg: ["sequence"], run=lambda cfg: _render.run_render, skip=_render_skip, study="chunks"),
    StageSpec(
        "vo", reads=("render", "trajectory"), config=_vo_config,
        files=lambda cfg: {**_vo_files(cfg), **_vo_foreign_code(cfg)}, code=_vo_code,
        backends=("numpy", "scipy", "numba", "opencv-python-headless"),
        outputs=lambda cfg: ["vo.tum"],
        clear=lambda cfg: ["vo.tum", "vo_frames.csv", "vo_meta.json", "vo_points.npz", "vo_work"],
        run=_vo_run, study="task"),
    StageSpec(
        "gnss", reads=("trajectory",), config=_gnss_config, files=_gnss_files,
        code=lambda cfg: ("bslam.gnss.simulate", "bslam.gnss.io", _gnss.__name__),
        outputs=lambda cfg: ["gnss/fixes.csv", "gnss/fixes.nmea", "gnss/fixes.gpx"],
        clear=lambda cfg: ["gnss"], run=lambda cfg: _gnss.run_gnss),
    StageSpec(
        "imu", reads=("trajectory",), config=_imu_config, code=lambda cfg: ("bslam.imu", "bslam.trajectory", _imu.__name__),
        backends=("numpy", "scipy"), outputs=lambda cfg: ["imu/imu.csv", "imu/imu.json"], clear=lambda cfg: ["imu"],
        run=lambda cfg: _imu.run_imu, skip=lambda cfg: None if cfg.imu.enabled else (None, None)),
    StageSpec(
        "export", reads=("render", "gnss", "imu"), config=lambda cfg: {"export": _asdict(cfg.export)},
        code=lambda cfg: ("bslam.datasets.registry", _export.__name__), outputs=_export_outputs,
        clear=lambda cfg: ["export"], run=lambda cfg: _export.run_export, skip=lambda cfg: None if cfg.export.formats else (None, None),
        check=_export_check),
    StageSpec(
        "fusion", reads=("trajectory", "vo", "gnss"),
        config=lambda cfg: {"fusion": _asdict(cfg.fusion), "gnss_model": _asdict(cfg.gnss), "seed": cfg.seed},
        code=_fusion_code,
        backends=("numpy", "scipy", "numba", "filterpy"), outputs=lambda cfg: ["fusion/summary.json"],
        clear=lambda cfg: ["fusion"], run=lambda cfg: _fusion.run_fusion),
    StageSpec(
        "evaluation", reads=("fusion", "vo", "gnss", "trajectory"),
        # the run's name is written into metrics.json and the plots' titles
        config=lambda cfg: {"name": cfg.name, "evaluation": _asdict(cfg.evaluation), "plots": cfg.logging.plots},
        code=lambda cfg: ("bslam.experiment.evaluate", "bslam.eval", _evaluation.__name__),
        backends=("numpy", "scipy", "matplotlib"), outputs=lambda cfg: ["metrics.json", "summary.txt"],
        clear=lambda cfg: ["metrics.json", "summary.txt", "plots"], run=lambda cfg: _evaluation.run_evaluation),
    StageSpec(
        "logging", reads=("trajectory", "render", "vo", "gnss", "imu", "fusion", "evaluation"),
        # the run's name is the recording's name and part of its id
        config=lambda cfg: {"name": cfg.name, "logging": _asdict(cfg.logging), "camera": _asdict(cfg.camera)},
        code=lambda cfg: ("bslam.experiment.evaluate", "bslam.viz", _evaluation.__name__),
        backends=("numpy", "rerun-sdk"), outputs=lambda cfg: ["run.rrd"], run=lambda cfg: _evaluation.run_logging,
        skip=lambda cfg: None if cfg.logging.rerun else
        ("skipped", "logging: Rerun recording disabled (logging.rerun = false)")),
)}


def _glue_digest() -> dict:
    from bslam import digest as _dg

    return {p: file_digest(_dg._PKG_ROOT.parent / p) for p in GLUE}


def stage_inputs(spec: StageSpec, cfg, hashes: dict) -> dict:
    """The inputs of ``spec`` for ``cfg`` (the dict its key is the digest of); ``hashes``: keys of earlier stages."""
    spec.check(cfg)
    inputs = {
        "config": spec.config(cfg),
        "reads": {s: hashes.get(s, "none") for s in spec.reads},
        "files": spec.files(cfg),
        "code": {"modules": code_fingerprint(spec.code(cfg)), "glue": _glue_digest()},
        "backends": package_versions_of(spec.backends),
    }
    if spec.variant:
        inputs["backends"]["mitsuba_variant"] = mitsuba_variant()
    return inputs


def stage_key(spec: StageSpec, cfg, hashes: dict) -> tuple[str, dict]:
    """``(key, inputs)`` of one stage: the SHA-256 of its name and :func:`stage_inputs`."""
    inputs = stage_inputs(spec, cfg, hashes)
    return digest({"stage": spec.name, "inputs": inputs}), inputs


def plan_keys(cfg) -> dict[str, str]:
    """``{stage: key}`` of every stage in order (``"none"`` for a stage that does not run), from the table alone."""
    from bslam.experiment.stages import STAGES

    hashes: dict[str, str] = {}
    for name in STAGES:
        spec = STAGE_TABLE[name]
        if spec.skip(cfg) is not None:
            hashes[name] = "none"
            continue
        hashes[name] = stage_key(spec, cfg, hashes)[0]
    return hashes
