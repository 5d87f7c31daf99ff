"""A study's report: ``study.md`` (baseline row, deltas, breaking points), provenance, and the README block.

* :func:`breaking_points` - per axis, the other axes at the baseline: the smallest level at which the VO's
  tracking (mean over seeds) falls below ``breaking.tracked_pct_min`` or its ATE exceeds ``breaking.ate_max_m``.
* :func:`format_markdown` - the table: the baseline row first, then every variant with each cell's change
  from the baseline; the seeds' min-max where there are several.
* :func:`provenance` - what the study records at run time (``provenance.json``): the git commit of the bslam
  code that ran it (``git rev-parse HEAD`` where bslam's package lives; ``dirty`` with uncommitted changes),
  bslam's version, and the study as a dict that rebuilds it (for ``bslam study report``).
* :func:`report` - ``bslam study report STUDY_DIR [--readme README.md]``: rebuild the tables and plots from the
  study folder, and rewrite the README's block between ``<!-- bslam-study:NAME -->`` and
  ``<!-- /bslam-study:NAME -->`` (nothing outside it), naming the commit the study ran at.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from bslam.errors import BslamError
from bslam.fsutil import atomic_write_bytes, atomic_write_json, atomic_write_text

__all__ = ["breaking_points", "format_markdown", "format_breaking", "provenance", "report", "readme_block",
           "PROVENANCE"]

PROVENANCE = "provenance.json"  #: in the study folder, written when the study runs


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


def _levels(study, a) -> list[tuple[str, float | None]]:
    """``[(label, numeric value or None)]`` of axis ``a`` over the study's variants (grid and refined), in order:
    by value for a numeric axis, the study file's order otherwise."""
    from bslam.study.config import numeric_axis

    seen = {}
    for v in study.variants:
        seen.setdefault(v.labels[a.key], v.values[a.key])
    if numeric_axis(a):
        return sorted(((lab, float(x)) for lab, x in seen.items()), key=lambda t: t[1])
    order = {lab: j for j, lab in enumerate(a.labels)}
    return sorted(((lab, None) for lab in seen), key=lambda t: order.get(t[0], len(order)))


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
        for lab, x in _levels(study, a):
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


def format_markdown(study, rows: list[dict], cols: list[str], prov: dict | None = None) -> str:
    """``study.md``: the table (baseline row, deltas, seeds' min-max), the breaking points, the column legend."""
    from bslam.study.config import METRICS

    base = baseline_row(study, rows)
    n_seeds = len(study.seeds)
    lines = [f"# study {study.name}", "",
             f"{len(rows)} variant(s) x {n_seeds} seed(s) ({', '.join(map(str, study.seeds))}); "
             f"{_commit_line(prov)}. Cells: the mean over seeds"
             + (", [min, max] over the seeds" if n_seeds > 1 else " (1 seed: no spread)")
             + (f", (change from the baseline {base['variant']})" if base is not None else "") + ".", ""]
    lines += _table(study, rows, cols)
    lines += _times_table(study, rows, cols)
    lines += ["", "Columns: " + "; ".join(f"{k}: {v}" for k, v in METRICS.items() if k in study.metrics)]
    return "\n".join(lines) + "\n" + format_breaking(study, breaking_points(study, rows))


# ----------------------------------------------------------------------------- provenance

def _git(args, cwd: Path) -> str | None:
    try:
        p = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return p.stdout.strip() if p.returncode == 0 else None


def provenance(study) -> dict:
    """What ran the study (taken at run time): the commit of the bslam checkout whose code ran (None when bslam is
    not in a git checkout), whether it had uncommitted changes, bslam's version; and the study's definition."""
    import bslam

    root = Path(bslam.__file__).resolve().parent.parent
    commit = _git(["rev-parse", "HEAD"], root)
    dirty = None
    if commit:
        st = _git(["status", "--porcelain", "--untracked-files=no", "--", "bslam"], root)
        dirty = bool(st) if st is not None else None
    return {"commit": commit, "dirty": dirty, "bslam_version": bslam.__version__, "source": study.source_file,
            "base_dir": study.base_dir, "definition": study.definition, "refined": list(study.refined)}


def load_study_folder(study_dir):
    """``(study, provenance)`` of a study folder: the study rebuilt from its ``provenance.json`` (the output set
    to ``study_dir``, refined variants added again)."""
    from bslam.study.config import add_refined_variant, study_from_dict

    study_dir = Path(study_dir)
    p = study_dir / PROVENANCE
    try:
        prov = json.loads(p.read_text())
    except FileNotFoundError:
        raise BslamError(f"{study_dir}: no {PROVENANCE}: not a study folder, or one run before bslam recorded "
                         "what ran it (run the study again: the store keeps its stages, only those whose code changed run again)") from None
    except (OSError, ValueError) as e:
        raise BslamError(f"{p}: unreadable ({e})") from None
    if not isinstance(prov, dict) or not isinstance(prov.get("definition"), dict):
        raise BslamError(f"{p}: definition: missing or not a table")
    d = {**prov["definition"], "output": str(study_dir)}
    st = study_from_dict(d, file=str(prov.get("source") or p), base_dir=str(prov.get("base_dir") or study_dir))
    for r in prov.get("refined") or []:
        for k, v in r.items():
            add_refined_variant(st, k, v)
    return st, prov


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


def report(study_dir, readme=None, plot_to=None) -> dict:
    """Rebuild a study folder's tables and plots from its runs (``bslam study report``); with ``readme``, rewrite
    its block for this study (see the module doc) and copy ``plots/overview.png`` to ``plot_to`` (default:
    ``docs/<study name>.png`` beside the README), linked from the block.

    Returns ``{"md", "csv", "plots", "readme"}`` (paths; readme None without one)."""
    from bslam.study.results import _csv, _plots, aggregate, format_seeds_consistency, seeds_consistency

    study_dir = Path(study_dir)
    st, prov = load_study_folder(study_dir)
    rows, cols = aggregate(st, study_dir)
    md = format_markdown(st, rows, cols, prov) + format_seeds_consistency(seeds_consistency(st, study_dir))
    out = {"md": atomic_write_text(study_dir / "study.md", md),
           "csv": atomic_write_text(study_dir / "study.csv", _csv(st, rows, cols)),
           "plots": _plots(st, study_dir, cols), "readme": None}
    if readme is not None:
        readme = Path(readme)
        try:
            text = readme.read_text()
        except OSError as e:
            raise BslamError(f"{readme}: cannot read the README ({e})") from None
        plot_rel = None
        over = study_dir / "plots" / "overview.png"
        if over.is_file():
            dst = Path(plot_to) if plot_to else readme.parent / "docs" / f"{st.name}.png"
            atomic_write_bytes(dst, over.read_bytes())
            try:
                plot_rel = dst.resolve().relative_to(readme.parent.resolve()).as_posix()
            except ValueError:
                plot_rel = str(dst.resolve())
        try:
            shown = study_dir.resolve().relative_to(readme.parent.resolve()).as_posix()
        except ValueError:
            shown = str(study_dir)
        new = replace_block(text, st.name, readme_block(st, rows, cols, prov, shown, plot_rel), str(readme))
        if new != text:
            atomic_write_text(readme, new)
        out["readme"] = readme
    return out


def write_provenance(study, out_dir) -> dict:
    """Record what runs the study now (:func:`provenance`) in ``out_dir/provenance.json``; returns it."""
    prov = provenance(study)  # plain values: study_from_dict checked the definition
    atomic_write_json(Path(out_dir) / PROVENANCE, prov)
    return prov
