"""The levels of a study's axes (grid and refined), in order: a leaf module the tables and plots share."""

from __future__ import annotations

__all__ = ["numeric_axis", "axis_levels"]


def numeric_axis(a) -> bool:
    """Whether an axis (:class:`~bslam.study.config.Axis`) is one key with numbers for values (it can be refined
    between levels and drawn at its values)."""
    return not a.keys and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in a.values)


def axis_levels(study, a) -> list[tuple[str, float | None]]:
    """``[(label, numeric value or None)]`` of axis ``a`` over the study's variants (grid and refined), in order:
    by value for a numeric axis, the study file's order otherwise."""
    seen = {}
    for v in study.variants:
        seen.setdefault(v.labels[a.key], v.values[a.key])
    if numeric_axis(a):
        return sorted(((lab, float(x)) for lab, x in seen.items()), key=lambda t: t[1])
    order = {lab: j for j, lab in enumerate(a.labels)}
    return sorted(((lab, None) for lab in seen), key=lambda t: order.get(t[0], len(order)))
