"""Check a whole experiment when it is loaded, before any run folder is made or any stage runs.

:func:`check_experiment` covers what the per-section ``validate`` methods of
:mod:`bslam.experiment.config` cannot see on their own: names and settings that belong to other
packages (shipped worlds, VO backends and their settings, sensor timing, generator and renderer
keyword arguments) and the scene XML. Other input files (a trajectory, VO result or GNSS log) may be
written by another run after this one is configured; they are checked when their stage starts. Every error is a
:class:`~bslam.errors.ConfigError` naming the TOML file and the key, e.g.
``exp.toml: scene.name: unknown world 'city_lop' ...``.
"""

from __future__ import annotations

import inspect

from bslam.errors import BslamError, ConfigError

__all__ = ["check_experiment", "uses_scene", "renders_frames"]

#: VO backends that need no rendered frames
NO_FRAME_BACKENDS = ("synthetic", "file")


def renders_frames(cfg) -> bool:
    """Whether the experiment renders frames (a VO backend that reads images, or render.options.force)."""
    return cfg.vo.backend not in NO_FRAME_BACKENDS or bool(cfg.render.options.get("force", False))


def uses_scene(cfg) -> bool:
    """Whether the experiment loads its scene (to render, or for the scene's default trajectory)."""
    return renders_frames(cfg) or cfg.trajectory.source == "default"


def _keywords(fn, skip=()) -> tuple[set[str], bool]:
    """Keyword parameters of ``fn`` (minus ``skip``), and whether it also takes ``**kwargs``."""
    names, var_kw = set(), False
    for name, p in inspect.signature(fn).parameters.items():
        if p.kind is inspect.Parameter.VAR_KEYWORD:
            var_kw = True
        elif p.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD) and name not in skip:
            names.add(name)
    return names, var_kw


def _check_keys(given: dict, accepted: set[str], key: str, what: str, fail) -> None:
    unknown = sorted(set(given) - accepted)
    if unknown:
        import difflib

        hints = [m for u in unknown for m in difflib.get_close_matches(u, sorted(accepted), n=1)]
        hint = f" (did you mean {hints[0]!r}?)" if hints else ""
        fail(key, f"unknown setting(s) {unknown} for {what}{hint}; accepted: {', '.join(sorted(accepted)) or 'none'}")


def _check_input(cfg, key: str, value: str, fail) -> None:
    path = cfg.resolve_input(value)
    if not path.is_file():
        fail(key, f"file not found: {path}" + (f" (relative paths are relative to {cfg.base_dir})"
                                                if cfg.base_dir and not path.is_absolute() else ""))


def _check_scene(cfg, fail) -> None:
    name = cfg.scene.name
    if name.lower().endswith(".xml"):
        _check_input(cfg, "scene.name", name, fail)
        return
    from bslam.scenes.build import WORLD_NAMES

    if name not in WORLD_NAMES:
        import difflib

        close = difflib.get_close_matches(name, list(WORLD_NAMES), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        fail("scene.name", f"unknown world {name!r}{hint}; shipped worlds: {', '.join(WORLD_NAMES)} "
                           "(bslam scenes list), or a Mitsuba XML file (*.xml)")


def _check_vo(cfg, fail) -> None:
    vc = cfg.vo
    settings = dict(vc.settings)
    if vc.backend == "file":
        if settings:
            fail("vo.settings", f"backend 'file' takes no settings, got {sorted(settings)}")
        return
    if vc.backend == "synthetic":
        from bslam.fusion.synthetic import synthetic_vo

        names, _ = _keywords(synthetic_vo, skip=("gt", "rng"))  # rng: derived from the experiment seed
        _check_keys(settings, names, "vo.settings", "the synthetic VO (bslam.fusion.synthetic.synthetic_vo)", fail)
        return
    from bslam.dso.interface import backend_names, get_backend
    from bslam.dso.run import backend_settings

    if vc.backend not in backend_names():
        fail("vo.backend", f"unknown VO backend {vc.backend!r}; available: {', '.join(backend_names())}, "
                           "or 'synthetic', 'file'")
    runner = get_backend(vc.backend)
    names, var_kw = backend_settings(runner)
    if not var_kw:
        _check_keys(settings, names, "vo.settings", f"VO backend {vc.backend!r}", fail)
    if vc.backend == "builtin":
        from bslam.dso.builtin.settings import DSOSettings

        explicit = {k for k in names if k != "preset"}
        overrides = {k: v for k, v in settings.items() if k not in explicit and k != "preset"}
        preset = settings.get("preset", "default")
        try:
            if not isinstance(preset, str):
                raise ConfigError(f"preset must be a preset name, got {preset!r}")
            DSOSettings.preset(preset, **overrides)
        except (BslamError, TypeError, ValueError) as e:
            fail("vo.settings", str(e))


def _check_timing(cfg, fail) -> None:
    if not cfg.effects.timing:
        return
    from bslam.effects.timing import SensorTiming

    try:
        SensorTiming.from_dict(dict(cfg.effects.timing))
    except (BslamError, TypeError, ValueError) as e:
        fail("effects.timing", str(e))


def _check_trajectory(cfg, fail) -> None:
    tc = cfg.trajectory
    if tc.source in ("straight", "loop"):
        from bslam.trajectory import loop, straight

        fn = straight if tc.source == "straight" else loop
        names, var_kw = _keywords(fn)
        if not var_kw:
            _check_keys(tc.params, names, "trajectory.params", f"the {tc.source!r} generator", fail)


def _check_render(cfg, fail) -> None:
    opts = {k: v for k, v in cfg.render.options.items() if k != "force"}
    if not opts or not renders_frames(cfg):
        return
    from bslam.render import render_sequence

    set_by_runner = ("scene", "trajectory", "camera", "out_dir", "progress", "spp", "seed", "sampler", "max_depth",
                     "gray", "denoise", "photometric", "timing")
    names, var_kw = _keywords(render_sequence, skip=set_by_runner)
    if not var_kw:
        _check_keys(opts, names, "render.options", "render_sequence (spp, seed, ... have their own [render] keys)",
                    fail)


def check_experiment(cfg, file: str) -> None:
    """Check everything a run of ``cfg`` will need that can be checked without running it.

    Raises :class:`~bslam.errors.ConfigError` ``"FILE: KEY: message"`` for an unknown world or a
    missing scene XML (``scene.name``), an unknown VO backend or backend setting (``vo.backend``, ``vo.settings``), bad sensor
    timing (``effects.timing``), unknown generator or renderer keywords (``trajectory.params``,
    ``render.options``).
    """
    def fail(key, msg):
        raise ConfigError(f"{file}: {key}: {msg}")

    if uses_scene(cfg):
        _check_scene(cfg, fail)
    _check_trajectory(cfg, fail)
    _check_timing(cfg, fail)
    _check_render(cfg, fail)
    _check_vo(cfg, fail)
