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

    # the baseline the table's deltas and the breaking points start from: a level (label or value) per axis
    # (default: every axis' first level); or baseline = "v000", a variant of the grid
    baseline = {"effects.timing.line_delay_us" = 0}
    [breaking]                          # the breaking point per axis (the other axes at the baseline)
    tracked_pct_min = 95.0              # tracking below this [%] (mean over seeds) breaks (default 95)
    ate_max_m = 0.25                    # ATE above this [m] breaks (default: no ATE criterion)
    ate_metric = "vo_ate_rmse_m"        # which ATE: the oracle-aligned one or "vo_gnss_ate_rmse_m"
    refine_steps = 2                    # bisection steps between the last good and first bad level (numeric
                                        # one-key axes; each adds one variant per seed and step; default 0)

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
from bslam.study.levels import numeric_axis

__all__ = ["METRICS", "BREAKING", "Axis", "StudyConfig", "Variant", "add_refined_variant", "load_study", "numeric_axis",
           "refine_step", "study_from_dict"]

#: Columns a study can tabulate (``metrics``): name -> description. Per fusion case: the case-keyed ones.
METRICS = {
    "vo_tracked_pct": "VO frames tracked [%]",
    "vo_restarts": "VO restarts (segments - 1)",
    "vo_ate_rmse_m": "VO ATE RMSE [m] (each segment aligned on its own)",
    "vo_rpe_rmse_m": "VO RPE RMSE [m] (per evaluation.rpe_delta_frames, over segments)",
    "vo_gnss_ate_rmse_m": "VO placed by GNSS alone, causally (each pose by the Sim(3) of its segment to the fixes "
                          "received so far; no ground truth): ATE RMSE [m], unaligned",
    "vo_gnss_placed_pct": "frames the GNSS placement could place (3 fixes of the segment received) [%]",
    "render_s": "render stage wall time [s]",
    "vo_s": "VO stage wall time [s]",
    "rmse_xy_m": "fused RMSE xy [m] (per fusion case)",
    "rmse_3d_m": "fused RMSE 3-D [m] (per fusion case)",
    "mc_rmse_xy_m": "Monte Carlo RMSE xy [m] (per fusion case)",
    "nees_xy": "mean NEES xy, 1 run (per fusion case; 2 = consistent)",
    "fused_ate_m": "fused ATE RMSE [m] (per fusion case; evaluation.fused_align, by default none: absolute)",
    "gain_over_gnss": "GNSS-only ATE / this case's ATE, per run (per fusion case; > 1: the case beats GNSS alone)",
    "consistent_pct": "runs whose Monte Carlo NEES verdict is consistent [%] (per fusion case; empty where a run's "
                      "VO is one track, rendered or a file: see 'Consistency over seeds')",
}
CASE_METRICS = ("rmse_xy_m", "rmse_3d_m", "mc_rmse_xy_m", "nees_xy", "fused_ate_m", "gain_over_gnss",
                "consistent_pct")

_KEYS = {"name", "output", "base", "set", "seeds", "combine", "metrics", "render_chunk_frames", "axes", "resources",
         "baseline", "breaking"}
#: ``[breaking]`` defaults (see the module docstring)
BREAKING = {"tracked_pct_min": 95.0, "ate_max_m": None, "ate_metric": "vo_ate_rmse_m", "refine_steps": 0}
_ATE_METRICS = ("vo_ate_rmse_m", "vo_gnss_ate_rmse_m")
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
    baseline: dict = field(default_factory=dict)  #: {axis key: level index} of the baseline variant
    breaking: dict = field(default_factory=lambda: dict(BREAKING))
    definition: dict = field(default_factory=dict)  #: the study as a dict that rebuilds it (base merged, set applied)
    refined: list = field(default_factory=list)  #: [{axis key: value}] of the variants a refinement added
    exp_file: str = ""  #: the base experiment's file (or the study file for an inline base)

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
    st.definition = {**{k: copy.deepcopy(v) for k, v in data.items() if k != "set"}, "base": copy.deepcopy(base)}
    if "axes" in data:  # the axes as resolved here (only_if_env applied): a rebuild does not depend on the environment
        st.definition["axes"] = {a.key: {"values": copy.deepcopy(a.values), "labels": list(a.labels),
                                         **({"keys": list(a.keys)} if a.keys else {})} for a in axes}
    try:  # the study folder records it (provenance.json, for bslam study report): say so now, not after the runs
        json.dumps(st.definition)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{file}: the study (with its base) must be plain values to be recorded in the study "
                          f"folder: {e} (a TOML date or time?)") from None
    st.exp_file = exp_file
    combos = _combos(axes, combine, file)
    st.baseline = _baseline(data.get("baseline"), axes, combos, file)
    st.breaking = _breaking(data.get("breaking", {}), file)
    if st.breaking["refine_steps"] and combine == "zip":
        raise ConfigError(f"{file}: breaking.refine_steps: a refinement varies one axis with the others at the "
                          "baseline, which combine = 'zip' has no variants for; use combine = 'product'")
    for i, combo in enumerate(combos):
        _add_variants(st, i, {a.key: a.values[j] for a, j in zip(axes, combo)},
                      {a.key: a.labels[j] for a, j in zip(axes, combo)},
                      {k: x for a, j in zip(axes, combo) for k, x in a.settings(j).items()})
    return st


def _add_variants(st: StudyConfig, i: int, values: dict, labels: dict, settings: dict) -> list[Variant]:
    """Append variant ``i`` (one per seed) with these axis values/labels and experiment ``settings``."""
    file, exp_dir = st.source_file, st.base_dir
    desc = ", ".join(f"{k} = {json.dumps(v, default=str)}" for k, v in settings.items()) or "the base experiment"
    where = f"{file} (variant v{i:03d}: {desc}; base {st.exp_file or file})"
    out = []
    for seed in st.seeds:
        d = copy.deepcopy(st.base)
        for k, v in settings.items():
            _set_key(d, k, v, file)
        d["seed"] = seed
        run_id = f"v{i:03d}_s{seed}"
        d["name"] = f"{st.name}-{run_id}"
        d["output"] = str(Path(st.output) / "runs" / run_id)
        cfg = experiment_from_dict(d, file=where, base_dir=str(exp_dir))
        out.append(Variant(i, run_id, values, labels, seed, d, cfg))
    st.variants.extend(out)
    return out


def add_refined_variant(st: StudyConfig, key: str, value) -> list[Variant]:
    """Add a variant (one per seed) with axis ``key`` at ``value`` (between its grid levels) and the other axes at
    the baseline; returns the new variants (none when it is there already)."""
    a = next(x for x in st.axes if x.key == key)
    if not numeric_axis(a):
        raise ConfigError(f"{st.source_file}: axes.{key}: only a one-key numeric axis can be refined")
    for v in st.variants:
        if v.values[key] == value and all(v.labels[b.key] == b.labels[st.baseline[b.key]] for b in st.axes
                                          if b.key != key):
            return []
    values = {b.key: (value if b.key == key else b.values[st.baseline[b.key]]) for b in st.axes}
    labels = {b.key: (_label(value) if b.key == key else b.labels[st.baseline[b.key]]) for b in st.axes}
    settings = {k: x for b in st.axes if b.key != key for k, x in b.settings(st.baseline[b.key]).items()}
    settings[key] = value
    st.refined.append({key: value})
    return _add_variants(st, max(v.index for v in st.variants) + 1, values, labels, settings)


def refine_step(st: StudyConfig, rows: list[dict]) -> list[Variant]:
    """One bisection round (``breaking.refine_steps``): per one-key numeric axis whose breaking point lies between
    two levels (:func:`bslam.study.tables.breaking_points`, the other axes at the baseline), add the level halfway
    between the last good and the first bad one (integer axes: the integer halfway, none when none lies between);
    returns the new variants (one per seed and level)."""
    from bslam.study.tables import breaking_points

    new = []
    for p in breaking_points(st, rows):
        a = next(x for x in st.axes if x.key == p["axis"])
        if p["bracket"] is None or not numeric_axis(a):
            continue
        lo, hi = p["bracket"]
        if all(isinstance(v, int) for v in a.values):
            mid = (int(lo) + int(hi)) // 2
            if mid in (int(lo), int(hi)):
                continue
        else:
            mid = (float(lo) + float(hi)) / 2.0
        new += add_refined_variant(st, a.key, mid)
    return new


def _baseline(spec, axes: list[Axis], combos, file: str) -> dict:
    """``{axis key: level index}`` of the baseline (see the module docstring)."""
    if spec is None:
        return {a.key: 0 for a in axes}
    if isinstance(spec, str):
        if not (spec[:1] == "v" and spec[1:].isdigit() and int(spec[1:]) < len(combos)):
            raise ConfigError(f"{file}: baseline: {spec!r} is not a variant of the grid (v000 ... "
                              f"v{len(combos) - 1:03d})")
        return {a.key: j for a, j in zip(axes, combos[int(spec[1:])])}
    if not isinstance(spec, dict):
        raise ConfigError(f"{file}: baseline: must be a variant name (\"v000\") or a table of axis levels, got {spec!r}")
    keys = {a.key for a in axes}
    unknown = sorted(set(spec) - keys)
    if unknown:
        raise ConfigError(f"{file}: baseline: unknown axis/axes {unknown}; the axes are {sorted(keys)}")
    out = {}
    for a in axes:
        if a.key not in spec:
            out[a.key] = 0
            continue
        want = spec[a.key]
        hit = [j for j, (v, lab) in enumerate(zip(a.values, a.labels)) if want == lab or (want == v and type(want) is not bool) or want is v]
        if not hit:
            raise ConfigError(f"{file}: baseline.{a.key}: {want!r} is none of the axis' levels {a.labels}")
        out[a.key] = hit[0]
    if combos and tuple(out[a.key] for a in axes) not in set(combos):
        raise ConfigError(f"{file}: baseline: the levels {spec} are not one variant of the grid (combine = 'zip')")
    return out


def _breaking(spec, file: str) -> dict:
    """The ``[breaking]`` table, validated, over :data:`BREAKING`'s defaults."""
    if not isinstance(spec, dict):
        raise ConfigError(f"{file}: breaking: must be a table, got {spec!r}")
    unknown = sorted(set(spec) - set(BREAKING))
    if unknown:
        raise ConfigError(f"{file}: breaking: unknown key(s) {unknown}; known: {sorted(BREAKING)}")
    out = {**BREAKING, **spec}

    def num(k, v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if not (num("tracked_pct_min", out["tracked_pct_min"]) and 0 <= out["tracked_pct_min"] <= 100):
        raise ConfigError(f"{file}: breaking.tracked_pct_min: must be a number in [0, 100] [%], got "
                          f"{out['tracked_pct_min']!r}")
    if out["ate_max_m"] is not None and not (num("ate_max_m", out["ate_max_m"]) and out["ate_max_m"] > 0):
        raise ConfigError(f"{file}: breaking.ate_max_m: must be a number > 0 [m], got {out['ate_max_m']!r}")
    if out["ate_metric"] not in _ATE_METRICS:
        raise ConfigError(f"{file}: breaking.ate_metric: must be one of {list(_ATE_METRICS)}, got {out['ate_metric']!r}")
    r = out["refine_steps"]
    if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r <= 10:
        raise ConfigError(f"{file}: breaking.refine_steps: must be an integer in [0, 10], got {r!r}")
    out["tracked_pct_min"] = float(out["tracked_pct_min"])
    if out["ate_max_m"] is not None:
        out["ate_max_m"] = float(out["ate_max_m"])
    return out


def load_study(path) -> StudyConfig:
    """Read and validate a study TOML file (every variant is checked; errors name the file and the key)."""
    path = Path(path)
    return study_from_dict(read_toml(path, "study"), file=str(path), base_dir=str(path.parent))
