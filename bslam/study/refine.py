"""Refining a study's breaking points: bisection between the last good and the first bad level of an axis.

A study whose ``[breaking]`` table sets ``refine_steps = N`` runs its grid, finds each axis' breaking point
(:func:`bslam.study.report.breaking_points`: the other axes at the baseline), and, for every one-key numeric
axis whose breaking point lies between two levels, adds the level halfway between the last good and the first
bad one (one variant per seed, the other axes at the baseline) and runs again: N times, or until no bracket is
left (integer axes stop when no integer lies between). Each round reuses every stage the store has, so it
costs only the new variants. The added levels are recorded in ``provenance.json`` (``refined``), so
``bslam study report`` rebuilds the same table.
"""

from __future__ import annotations

from bslam.study.config import StudyConfig, add_refined_variant, numeric_axis

__all__ = ["refine_step", "run_refined"]


def refine_step(st: StudyConfig, rows: list[dict]) -> list:
    """Add one bisection level per axis with a bracketed breaking point; returns the new variants."""
    from bslam.study.report import breaking_points

    new = []
    for p in breaking_points(st, rows):
        if p["bracket"] is None:
            continue
        a = next(x for x in st.axes if x.key == p["axis"])
        if not numeric_axis(a):
            continue
        lo, hi = p["bracket"]
        if all(isinstance(v, int) for v in a.values):
            mid = int((int(lo) + int(hi)) // 2)
            if mid in (int(lo), int(hi)):
                continue
        else:
            mid = (float(lo) + float(hi)) / 2.0
        new += add_refined_variant(st, a.key, mid)
    return new


def run_refined(study, **kwargs):
    """:func:`bslam.study.run_study`, then up to ``breaking.refine_steps`` refinement rounds (see the module doc);
    returns the last round's :class:`~bslam.study.runner.StudyResult` (all variants, grid and refined)."""
    from bslam.study.runner import _as_study, run_study

    st = _as_study(study)
    res = run_study(st, **kwargs)
    for _ in range(st.breaking["refine_steps"]):
        if not refine_step(st, res.rows):
            break
        res = run_study(st, **kwargs)
    return res
