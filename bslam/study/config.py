"""The study file: a base experiment, axes over experiment keys, repetitions over seeds, metrics to tabulate.

A study is a TOML file::

    name = "camera_effects"
    output = "studies/camera_effects"   # study folder; relative paths: to the current directory
    base = "../demo.toml"               # the base experiment: a path (relative to this file) or a [base] table
    [set]                               # optional: keys set in every variant (merged into the base)
    fusion.monte_carlo_runs = 20
    seeds = [0, 1, 2]                   # repetitions: the experiment's master seed (default: the base's seed)
    combine = "product"                 # "product" of the axes, or "zip" (all axes the same length)
    metrics = ["vo_tracked_pct", "vo_ate_rmse_m", "rmse_xy_m"]   # columns (default: all, see METRICS)
    render_chunk_frames = 50            # frames per render task (0: one task per render)

    [axes]                              # any experiment key, dotted; each a list of values
    effects.timing.line_delay_us = [0, 20, 40, 60]
    "fusion.cases" = [["gps"], ["vo-velocity"]]
    # an axis whose values are tables can name them: {values = [...], labels = [...]}
    "gnss.model" = {values = [{sigma_h_m = 1.0}, {sigma_h_m = 3.0}], labels = ["good", "poor"]}
    # a value used only when an environment variable is set ("" = always): upstream DSO with BSLAM_DSO_BIN
    "vo.backend" = {values = ["builtin", "upstream"], only_if_env = ["", "BSLAM_DSO_BIN"]}
    # several keys that move together (one axis named "exposure"): one list of values per step
    exposure = {keys = ["effects.timing.exposure_ms", "effects.photometric.exposure_ms"], values = [[2, 2], [8, 8]]}

    [resources]                         # what each task declares to the executor (Ray) and its retries
    cpus = 1.0
    memory_mb = 0                       # 0: renders declare the renderer's estimate, other tasks 512 MiB
    max_retries = 3

Every variant (axis values x seed) is built and validated with the experiment loader
(:func:`bslam.experiment.config.experiment_from_dict`) before any work starts: a bad key or value of a
variant raises :class:`~bslam.errors.ConfigError` naming the study file, the variant and the key.
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from bslam.errors import ConfigError
from bslam.experiment.config import ExperimentConfig, experiment_from_dict, read_toml
from bslam.limits import check_limit

__all__ = ["METRICS", "Axis", "StudyConfig", "Variant", "load_study", "study_from_dict"]

#: Columns a study can tabulate (``metrics``): name -> description. Per fusion case: the case-keyed ones.
METRICS = {
    "vo_tracked_pct": "VO frames tracked [%]",
    "vo_restarts": "VO restarts (segments - 1)",
    "vo_ate_rmse_m": "VO ATE RMSE [m] (each segment aligned on its own)",
    "vo_rpe_rmse_m": "VO RPE RMSE [m] (per evaluation.rpe_delta_frames, over segments)",
    "render_s": "render stage wall time [s]",
    "vo_s": "VO stage wall time [s]",
    "rmse_xy_m": "fused RMSE xy [m] (per fusion case)",
    "rmse_3d_m": "fused RMSE 3-D [m] (per fusion case)",
    "mc_rmse_xy_m": "Monte Carlo RMSE xy [m] (per fusion case)",
    "nees_xy": "mean NEES xy, 1 run (per fusion case; 2 = consistent)",
    "consistent_pct": "runs whose Monte Carlo NEES verdict is consistent [%] (per fusion case; empty where a run's "
                      "VO is one track, rendered or a file: see 'Consistency over seeds')",
}
CASE_METRICS = ("rmse_xy_m", "rmse_3d_m", "mc_rmse_xy_m", "nees_xy", "consistent_pct")

_KEYS = {"name", "output", "base", "set", "seeds", "combine", "metrics", "render_chunk_frames", "axes", "resources"}
_RESOURCES = {"cpus": 1.0, "memory_mb": 0, "max_retries": 3}


@dataclass
class Axis:
    """One axis: an experiment key (dotted) and its values (with display labels)."""

    key: str
    values: list
    labels: list[str]
    keys: list[str] = field(default_factory=list)  #: experiment keys set together (default: [key])

    def settings(self, j: int) -> dict:
        """``{experiment key: value}`` of step ``j``."""
        if not self.keys:
            return {self.key: self.values[j]}
        return dict(zip(self.keys, self.values[j]))


@dataclass
class Variant:
    """One run of the study: axis values x one seed, as a validated experiment."""

    index: int  #: variant number (over axis values; the same for every seed)
    run_id: str  #: ``v003_s1``: the run folder's name
    values: dict  #: {axis key: value}
    labels: dict  #: {axis key: label}
    seed: int
    data: dict  #: the experiment as a TOML-shaped dict
    config: ExperimentConfig


@dataclass
class StudyConfig:
    """A parsed study file (see the module docstring)."""

    name: str
    output: str
    base: dict
    base_dir: str
    axes: list[Axis]
    seeds: list[int]
    combine: str = "product"
    metrics: list[str] = field(default_factory=lambda: list(METRICS))
    render_chunk_frames: int = 50
    resources: dict = field(default_factory=lambda: dict(_RESOURCES))
    source_file: str = "<dict>"
    variants: list[Variant] = field(default_factory=list)

    @property
    def out_dir(self) -> Path:
        return Path(self.output)


def _label(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "+".join(_label(x) for x in v)
    if isinstance(v, dict):
        return ",".join(f"{k}={_label(x)}" for k, x in v.items())
    return str(v)


def _axes(tab, file: str) -> list[Axis]:
    out: list[Axis] = []

    def walk(d, prefix):
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict) and isinstance(v.get("values"), list):
                extra = sorted(set(v) - {"values", "labels", "keys", "only_if_env"})
                if extra:
                    raise ConfigError(f"{file}: axes.{key}: unknown key(s) {extra} (an axis table has values, "
                                      "labels, keys, only_if_env)")
                keys = v.get("keys", [])
                if keys and (not isinstance(keys, list) or not all(isinstance(k, str) and k for k in keys)
                             or not all(isinstance(x, list) and len(x) == len(keys) for x in v["values"])):
                    raise ConfigError(f"{file}: axes.{key}: with keys = [...] every value must be a list of "
                                      f"{len(keys) if isinstance(keys, list) else '?'} (one per key)")
                labels = v.get("labels")
                if labels is None:
                    labels = [_label(x) for x in v["values"]]
                if not isinstance(labels, list) or len(labels) != len(v["values"]):
                    raise ConfigError(f"{file}: axes.{key}.labels: must be a list of {len(v['values'])} names")
                env = v.get("only_if_env")
                if env is not None:
                    if not isinstance(env, list) or len(env) != len(v["values"]) or not all(isinstance(e, str) for e in env):
                        raise ConfigError(f"{file}: axes.{key}.only_if_env: must be a list of {len(v['values'])} "
                                          "environment variable names ('' = always)")
                    keep = [j for j, e in enumerate(env) if not e or os.environ.get(e)]
                    v = {"values": [v["values"][j] for j in keep]}
                    labels = [labels[j] for j in keep]
                out.append(Axis(key, list(v["values"]), [str(x) for x in labels], list(keys)))
            elif isinstance(v, dict):
                walk(v, key + ".")
            elif isinstance(v, list):
                out.append(Axis(key, list(v), [_label(x) for x in v]))
            else:
                raise ConfigError(f"{file}: axes.{key}: must be a list of values, got {v!r}")

    walk(tab, "")
    for a in out:
        if not a.values:
            raise ConfigError(f"{file}: axes.{a.key}: has no values")
        if {a.key, *a.keys} & {"seed", "name", "output"}:
            raise ConfigError(f"{file}: axes.{a.key}: not an axis (seeds are repetitions: use 'seeds'; the study "
                              "names and places the runs)")
    return out


def _set_key(d: dict, key: str, value, file: str) -> None:
    parts = key.split(".")
    cur = d
    for i, p in enumerate(parts[:-1]):
        nxt = cur.get(p)
        if nxt is None:
            nxt = cur[p] = {}
        if not isinstance(nxt, dict):
            raise ConfigError(f"{file}: axes.{key}: {'.'.join(parts[:i + 1])} is not a table in the base experiment")
        cur = nxt
    cur[parts[-1]] = copy.deepcopy(value)


def _merge(d: dict, over: dict, file: str, prefix: str = "") -> None:
    """Merge ``over`` (nested tables, dotted keys allowed) into ``d`` in place (``[set]``)."""
    for k, v in over.items():
        if "." in k:
            _set_key(d, k, v, file)  # a quoted dotted key: a path below this table
        elif isinstance(v, dict) and isinstance(d.get(k), dict):
            _merge(d[k], v, file, f"{prefix}{k}.")
        else:
            d[k] = copy.deepcopy(v)


def _combos(axes: list[Axis], combine: str, file: str) -> list[tuple[int, ...]]:
    if not axes:
        return [()]
    if combine == "zip":
        n = {len(a.values) for a in axes}
        if len(n) != 1:
            raise ConfigError(f"{file}: combine = 'zip' needs axes of one length, got "
                              + ", ".join(f"{a.key}: {len(a.values)}" for a in axes))
        return [tuple([i] * len(axes)) for i in range(n.pop())]
    return list(itertools.product(*(range(len(a.values)) for a in axes)))


def study_from_dict(data: dict, file: str = "<dict>", base_dir: str = ".") -> StudyConfig:
    """Build a :class:`StudyConfig` from a TOML-shaped dict and validate every variant (nothing runs)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{file}: a study must be a table")
    unknown = sorted(set(data) - _KEYS)
    if unknown:
        raise ConfigError(f"{file}: unknown key(s) {unknown}; a study has {sorted(_KEYS)}")
    base = data.get("base")
    exp_dir = Path(base_dir)
    exp_file = file
    if isinstance(base, str):
        p = (Path(base_dir) / base) if not Path(base).is_absolute() else Path(base)
        if not p.exists():
            raise ConfigError(f"{file}: base: experiment file not found: {p}")
        base = read_toml(p)
        exp_dir, exp_file = p.parent, str(p)
    elif not isinstance(base, dict):
        raise ConfigError(f"{file}: base: must be an experiment file path or an inline table, got {base!r}")
    over = data.get("set", {})
    if not isinstance(over, dict):
        raise ConfigError(f"{file}: set: must be a table of experiment keys, got {over!r}")
    if {"seed", "name", "output"} & set(over):
        raise ConfigError(f"{file}: set: seed, name and output are the study's (use 'seeds')")
    base = copy.deepcopy(base)
    _merge(base, over, file)
    name = data.get("name", Path(file).stem if file != "<dict>" else "study")
    if (not isinstance(name, str) or not name.strip() or name in (".", "..") or any(c in name for c in "/\\\0")):
        raise ConfigError(f"{file}: name: must be a non-empty name without '/', '\\', and not '.' or '..' (the "
                          f"default output is studies/<name>), got {name!r}")
    output = data.get("output", f"studies/{name}")
    if not isinstance(output, str) or not output:
        raise ConfigError(f"{file}: output: must be a folder path, got {output!r}")
    combine = data.get("combine", "product")
    if combine not in ("product", "zip"):
        raise ConfigError(f"{file}: combine: must be 'product' or 'zip', got {combine!r}")
    seeds = data.get("seeds", [int(base.get("seed", 0))])
    if (not isinstance(seeds, list) or not seeds or len(set(seeds)) != len(seeds)
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)):
        raise ConfigError(f"{file}: seeds: must be a list of distinct integers >= 0, got {seeds!r}")
    metrics = data.get("metrics", list(METRICS))
    if not isinstance(metrics, list) or not metrics:
        raise ConfigError(f"{file}: metrics: must be a non-empty list, got {metrics!r}")
    bad = [m for m in metrics if m not in METRICS]
    if bad:
        raise ConfigError(f"{file}: metrics: unknown {bad}; known: {list(METRICS)}")
    chunk = data.get("render_chunk_frames", 50)
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 0:
        raise ConfigError(f"{file}: render_chunk_frames: must be an integer >= 0, got {chunk!r}")
    res = data.get("resources", {})
    if not isinstance(res, dict) or set(res) - set(_RESOURCES):
        raise ConfigError(f"{file}: resources: unknown key(s) {sorted(set(res) - set(_RESOURCES))}; "
                          f"known: {sorted(_RESOURCES)}")
    res = {**_RESOURCES, **res}
    if not (isinstance(res["cpus"], (int, float)) and res["cpus"] > 0 and math.isfinite(res["cpus"])):
        raise ConfigError(f"{file}: resources.cpus: must be > 0, got {res['cpus']!r}")
    for k in ("memory_mb", "max_retries"):
        if isinstance(res[k], bool) or not isinstance(res[k], int) or res[k] < 0:
            raise ConfigError(f"{file}: resources.{k}: must be an integer >= 0, got {res[k]!r}")
    axes = _axes(data.get("axes", {}), file)
    keys = [k for a in axes for k in (a.keys or [a.key])]
    if len(set(keys)) != len(keys):
        raise ConfigError(f"{file}: axes: a key given twice in {keys}")
    n_variants = (len(axes[0].values) if combine == "zip" and axes else math.prod(len(a.values) for a in axes))
    check_limit("study_runs", n_variants * len(seeds),
                f"{file}: axes ({' x '.join(str(len(a.values)) for a in axes) or 'none'}"
                f"{', zip' if combine == 'zip' else ''}) x {len(seeds)} seed(s) would make", ConfigError)
    st = StudyConfig(name=name, output=output, base=base, base_dir=str(exp_dir), axes=axes, seeds=list(seeds),
                     combine=combine, metrics=list(metrics), render_chunk_frames=chunk, resources=res,
                     source_file=file)
    out_dir = Path(output)
    for i, combo in enumerate(_combos(axes, combine, file)):
        values = {a.key: a.values[j] for a, j in zip(axes, combo)}
        labels = {a.key: a.labels[j] for a, j in zip(axes, combo)}
        settings = {k: x for a, j in zip(axes, combo) for k, x in a.settings(j).items()}
        desc = ", ".join(f"{k} = {json.dumps(v, default=str)}" for k, v in settings.items()) or "the base experiment"
        where = f"{file} (variant v{i:03d}: {desc}; base {exp_file})"
        for seed in seeds:
            d = copy.deepcopy(base)
            for k, v in settings.items():
                _set_key(d, k, v, file)
            d["seed"] = seed
            run_id = f"v{i:03d}_s{seed}"
            d["name"] = f"{name}-{run_id}"
            d["output"] = str(out_dir / "runs" / run_id)
            cfg = experiment_from_dict(d, file=where, base_dir=str(exp_dir))
            st.variants.append(Variant(i, run_id, values, labels, seed, d, cfg))
    return st


def load_study(path) -> StudyConfig:
    """Read and validate a study TOML file (every variant is checked; errors name the file and the key)."""
    path = Path(path)
    return study_from_dict(read_toml(path, "study"), file=str(path), base_dir=str(path.parent))
