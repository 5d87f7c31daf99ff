"""Fusion cases of an experiment: the paper's presets by name, custom cases, the GPS period sweep.

Preset names are those of :mod:`bslam.fusion.cases` (the paper's section 5), with the paper's
numbers as aliases:

===============  =======  =====================================
name             alias    measurements
===============  =======  =====================================
``gps``          case1    GPS position only
``vo-position``  case2    GPS + raw VO position
``vo-aligned``   case3    GPS + VO position aligned (Umeyama)
``vo-velocity``  case4    GPS position + VO velocity
===============  =======  =====================================

The paper's case 5 is the GPS period sweep of ``sweep_case`` over ``sweep_periods``; ``sweep_compare``
cases are swept over the same periods beside it (a GNSS-only line shows what VO fusion adds).
"""

from __future__ import annotations

from bslam.errors import ConfigError

__all__ = ["ALIASES", "resolve_cases", "sweep_cases", "swept_bases", "preset_names"]

#: The paper's case numbers -> preset names.
ALIASES = {"case1": "gps", "case2": "vo-position", "case3": "vo-aligned", "case4": "vo-velocity"}


def preset_names() -> list[str]:
    from bslam.fusion.cases import PAPER_CASES

    return list(PAPER_CASES)


def _case(name: str):
    from bslam.fusion.cases import PAPER_CASES, paper_case

    key = ALIASES.get(name, name)
    if key not in PAPER_CASES:
        raise ConfigError(f"unknown fusion case {name!r}; presets: {', '.join(PAPER_CASES)} "
                          f"(aliases {', '.join(ALIASES)}), or define it in a [[fusion.custom]] table")
    return paper_case(key)


def resolve_cases(fusion_cfg) -> list:
    """The :class:`~bslam.fusion.FusionCase` list of a ``[fusion]`` section (presets, then custom).

    ``fusion_cfg.params`` is merged into every case's params.
    """
    from bslam.fusion import FusionCase

    cases = [_case(n) for n in fusion_cfg.cases]
    if fusion_cfg.initialized:
        cases = [c.replace(initialized=True) for c in cases]
    for i, d in enumerate(fusion_cfg.custom):
        if "name" not in d:
            raise ConfigError(f"custom[{i}]: needs a name")
        try:
            cases.append(FusionCase.from_dict(d))
        except (TypeError, ConfigError) as e:
            raise ConfigError(f"custom[{i}] ({d.get('name')!r}): {e}") from None
    from bslam.fusion import VO_MODES

    for i, c in enumerate(cases):
        if c.method in ("paper_kf", "paper_kf_numpy") and c.vo not in VO_MODES:
            where = f"custom[{i - len(fusion_cfg.cases)}] ({c.name!r})" if i >= len(fusion_cfg.cases) else repr(c.name)
            raise ConfigError(f"{where}: vo must be one of {', '.join(VO_MODES)} for method {c.method!r}, "
                              f"got {c.vo!r}")
    names = [c.name for c in cases]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"duplicate case name(s) {dup}")
    for c in cases:
        if any(ch in c.name for ch in "/\\ "):
            raise ConfigError(f"case name {c.name!r} must not contain slashes or spaces")
    if fusion_cfg.params:
        cases = [c.replace(params=dict(fusion_cfg.params)) for c in cases]
    if fusion_cfg.sweep_periods:
        for key, name in [("sweep_case", fusion_cfg.sweep_case)] + [
                (f"sweep_compare[{i}]", n) for i, n in enumerate(fusion_cfg.sweep_compare)]:
            if ALIASES.get(name, name) not in names:
                raise ConfigError(f"{key} {name!r} is not among the cases {names}")
    return cases


def swept_bases(fusion_cfg) -> list[str]:
    """Names of the swept cases: ``sweep_case`` first, then ``sweep_compare`` (aliases resolved, no repeats)."""
    out = []
    for n in [fusion_cfg.sweep_case, *fusion_cfg.sweep_compare]:
        n = ALIASES.get(n, n)
        if n not in out:
            out.append(n)
    return out


def sweep_cases(fusion_cfg, cases) -> list:
    """The swept copies of ``sweep_case`` and each ``sweep_compare`` case, one per period (named
    ``<case>@<N>f``), base by base."""
    if not fusion_cfg.sweep_periods:
        return []
    by_name = {c.name: c for c in cases}
    return [by_name[b].replace(name=f"{b}@{int(p)}f", gps_period_frames=int(p))
            for b in swept_bases(fusion_cfg) for p in fusion_cfg.sweep_periods]
