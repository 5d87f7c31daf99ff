"""A study's tables: ``study.md`` (baseline row, deltas, breaking points) and the README block (pure text).

* :func:`breaking_points` - per axis, the other axes at the baseline: the smallest level at which the VO's
  tracking (mean over seeds) falls below ``breaking.tracked_pct_min`` or its ATE exceeds ``breaking.ate_max_m``.
* :func:`format_markdown` - the table: the baseline row first, then every variant with each cell's change
  from the baseline; the seeds' min-max where there are several.
* :func:`readme_block`, :func:`replace_block` - the README's block between ``<!-- bslam-study:NAME -->`` and
  ``<!-- /bslam-study:NAME -->`` (``bslam study report``, :func:`bslam.study.results.report`).
"""

from __future__ import annotations

from bslam.errors import BslamError
from bslam.study.levels import axis_levels

__all__ = ["breaking_points", "format_markdown", "format_breaking", "readme_block", "replace_block"]


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _delta(v: float) -> str:
    return ("+" if v >= 0 else "-") + _fmt(abs(v))


def baseline_row(study, rows: list[dict]) -> dict | None:
    """The row of the baseline variant (``study.baseline``), or None when it has none (no axes: the one row)."""
    want = {a.key: a.labels[study.baseline.get(a.key, 0)] for a in study.axes}
    return next((r for r in rows if all(r[k] == lab for k, lab in want.items())), None)


def _broken(row: dict, crit: dict) -> tuple[bool | None, str]:
    """Whether a row breaks the criteria (None: no result) and why, in words."""
    tr = row.get("vo_tracked_pct_mean")
    ate = row.get(f"{crit['ate_metric']}_mean")
    if tr is None and ate is None:
        return None, "no result"
    why = []
    if tr is not None and tr < crit["tracked_pct_min"]:
        why.append(f"tracked {_fmt(tr)} % < {_fmt(crit['tracked_pct_min'])} %")
    if crit["ate_max_m"] is not None and ate is not None and ate > crit["ate_max_m"]:
        why.append(f"{crit['ate_metric']} {_fmt(ate)} m > {_fmt(crit['ate_max_m'])} m")
    if why:
        return True, "; ".join(why)
    return False, f"tracked {_fmt(tr)} %" + ("" if ate is None else f", {crit['ate_metric']} {_fmt(ate)} m")


def breaking_points(study, rows: list[dict]) -> list[dict]:
    """Per axis with the other axes at the baseline (with ``combine = "zip"``: along the zipped levels), the
    levels in order and the first that breaks.

    Returns one dict per axis: ``axis``, ``levels`` ([(label, broken or None, why)]), ``last_good`` and
    ``breaks_at`` (labels, None where there is none), ``bracket`` ((good value, bad value) of a numeric axis
    where the breaking point lies between two levels: what a refinement bisects).
    """
    crit = study.breaking
    base = {a.key: a.labels[study.baseline.get(a.key, 0)] for a in study.axes}
    out = []
    for a in study.axes:
        levels = []
        for lab, x in axis_levels(study, a):
            # with combine = "zip" the axes move together: a level is the one variant that has it
            want = {a.key: lab} if study.combine == "zip" else {**base, a.key: lab}
            row = next((r for r in rows if all(r[k] == w for k, w in want.items())), None)
            if row is None:
                continue
            b, why = _broken(row, crit)
            levels.append((lab, x, b, why))
        good, bad, bracket = None, None, None
        for j, (lab, x, b, _why) in enumerate(levels):
            if b:
                bad = lab
                prev = [(pl, px) for pl, px, pb, _ in levels[:j] if pb is False]
                if prev and x is not None and prev[-1][1] is not None:
                    bracket = (prev[-1][1], x)
                break
            if b is False:
                good = lab
        out.append({"axis": a.key, "levels": [(lab, b, why) for lab, _x, b, why in levels], "last_good": good,
                    "breaks_at": bad, "bracket": bracket})
    return out


def format_breaking(study, points: list[dict]) -> str:
    """The breaking points as a Markdown section ('' without axes)."""
    if not points:
        return ""
    c = study.breaking
    rule = f"tracking (mean over seeds) below {_fmt(c['tracked_pct_min'])} %"
    if c["ate_max_m"] is not None:
        rule += f" or {c['ate_metric']} above {_fmt(c['ate_max_m'])} m"
    lines = ["", "## Breaking points", "",
             f"Per axis, the other axes at the baseline; a level breaks the VO at {rule} (the study file's "
             "`[breaking]`)" + (f"; refined by bisection, {c['refine_steps']} step(s)" if c["refine_steps"] else "")
             + ".", "", "| axis | breaks at | last good level | levels (tried in order) |", "|---|---|---|---|"]
    for p in points:
        tried = "; ".join(f"{lab}: {'BREAKS, ' if b else ''}{why}" for lab, b, why in p["levels"])
        at = p["breaks_at"] if p["breaks_at"] is not None else "none (no level tried breaks)"
        lines.append(f"| {p['axis']} | {at} | {p['last_good'] if p['last_good'] is not None else '-'} | {tried} |")
    return "\n".join(lines) + "\n"


#: stage wall times: not results (they vary from run to run); a table of their own in study.md, none in a README
TIME_COLUMNS = ("render_s", "vo_s")


def _result_cols(cols: list[str]) -> list[str]:
    return [c for c in cols if c not in TIME_COLUMNS]


def _times_table(study, rows: list[dict], cols: list[str]) -> list[str]:
    tc = [c for c in cols if c in TIME_COLUMNS and any(r.get(f"{c}_mean") is not None for r in rows)]
    if not tc:
        return []
    lines = ["", "## Stage wall times [s] (mean over seeds; they vary between runs: not results)", "",
             "| variant | " + " | ".join(tc) + " |", "|" + "---|" * (len(tc) + 1)]
    for r in rows:
        lines.append(f"| {r['variant']} | " + " | ".join(_fmt(r[f'{c}_mean']) for c in tc) + " |")
    return lines


def _table(study, rows: list[dict], cols: list[str]) -> list[str]:
    """The Markdown table lines: baseline first, then the other rows with each cell's change from it."""
    cols = _result_cols(cols)
    base = baseline_row(study, rows)
    head = ["variant"] + [a.key for a in study.axes] + ["seeds"] + list(cols)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    ordered = ([base] if base is not None else []) + [r for r in rows if r is not base]
    for r in ordered:
        name = r["variant"] + (" (baseline)" if r is base else "")
        cells = [name] + [str(r[a.key]) for a in study.axes] + [str(r["seeds"])]
        for c in cols:
            m = r[f"{c}_mean"]
            if m is None:
                cells.append("")
                continue
            cell = _fmt(m)
            if (r.get(f"{c}_n") or 0) > 1:
                cell += f" [{_fmt(r[f'{c}_min'])}, {_fmt(r[f'{c}_max'])}]"
            if base is not None and r is not base and base.get(f"{c}_mean") is not None:
                cell += f" ({_delta(m - base[f'{c}_mean'])})"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _commit_line(prov: dict | None) -> str:
    if not prov:
        return "commit not recorded"
    if not prov.get("commit"):
        return f"run by bslam {prov.get('bslam_version', '?')} outside a git checkout: commit unknown"
    return f"run at commit {prov['commit'][:12]}" + (" with uncommitted changes" if prov.get("dirty") else "")


def format_markdown(study, rows: list[dict], cols: list[str], prov: dict | None = None,
                    columns_doc: dict | None = None) -> str:
    """``study.md``: the table (baseline row, deltas, seeds' min-max), the breaking points, and the legend of the
    study's metrics (``columns_doc``: {metric: description}, :data:`bslam.study.METRICS`)."""
    base = baseline_row(study, rows)
    n_seeds = len(study.seeds)
    lines = [f"# study {study.name}", "",
             f"{len(rows)} variant(s) x {n_seeds} seed(s) ({', '.join(map(str, study.seeds))}); "
             f"{_commit_line(prov)}. Cells: the mean over seeds"
             + (", [min, max] over the seeds" if n_seeds > 1 else " (1 seed: no spread)")
             + (f", (change from the baseline {base['variant']})" if base is not None else "") + ".", ""]
    lines += _table(study, rows, cols)
    lines += _times_table(study, rows, cols)
    if columns_doc:
        lines += ["", "Columns: " + "; ".join(f"{k}: {v}" for k, v in columns_doc.items() if k in study.metrics)]
    return "\n".join(lines) + "\n" + format_breaking(study, breaking_points(study, rows))


def readme_block(study, rows: list[dict], cols: list[str], prov: dict | None, study_dir: str,
                 plot: str | None) -> str:
    """The README's block (between the markers, markers excluded): what made it, the table, the plot."""
    lines = [f"Generated by `bslam study report {study_dir} --readme` from the study folder ("
             f"{_commit_line(prov)}; {len(rows)} variant(s) x {len(study.seeds)} seed(s)); do not edit by hand.",
             ""]
    lines += _table(study, rows, cols)
    if plot:
        lines += ["", f"![{study.name}: the metrics against each axis, one line per level of the next axis]({plot})"]
    return "\n".join(lines) + "\n" + format_breaking(study, breaking_points(study, rows))


def _markers(name: str) -> tuple[str, str]:
    return f"<!-- bslam-study:{name} -->", f"<!-- /bslam-study:{name} -->"


def replace_block(text: str, name: str, block: str, where: str) -> str:
    """``text`` with what lies between the study's two marker lines replaced by ``block``."""
    start, end = _markers(name)
    if text.count(start) != 1 or text.count(end) != 1 or text.index(start) > text.index(end):
        raise BslamError(f"{where}: needs exactly one block for study {name!r}: a line {start} and, below it, a line "
                         f"{end} (found {text.count(start)} and {text.count(end)})")
    i = text.index(start) + len(start)
    j = text.index(end)
    return text[:i] + "\n" + block + text[j:]


