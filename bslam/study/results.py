"""A study's results: ``study.csv`` and ``study.md`` (one row per variant), plots, and ``study.rrd``.

``study.csv`` holds the result columns only; the wall times (:data:`TIMING_COLUMNS`) go to ``timings.csv``
(same rows), so two runs of a study give byte-identical ``study.csv`` files.

Each run's numbers are read from its ``metrics.json`` (:mod:`bslam.experiment.evaluate`) and stage manifests,
defensively (a key an older or newer evaluation lacks is an empty cell); seeds are aggregated as mean, sample
standard deviation (``std`` empty with one seed), min and max. Per-case metrics become one column per fusion case.
The Markdown (baseline row, deltas, breaking points) is :mod:`bslam.study.tables`', the plots
:mod:`bslam.study.plots`'.
"""

from __future__ import annotations

import csv
import io
import json
import math
import subprocess
from pathlib import Path

import numpy as np

from bslam.errors import BslamError
from bslam.fsutil import atomic_write_bytes, atomic_write_json, atomic_write_text
from bslam.study import tables
from bslam.study.config import CASE_METRICS, METRICS, add_refined_variant, study_from_dict
from bslam.study.plots import study_plots

PROVENANCE = "provenance.json"  #: in the study folder, written when the study runs (:func:`write_provenance`)

__all__ = ["run_metrics", "aggregate", "write_results", "format_markdown", "redrawn_over_seeds", "seeds_consistency",
           "format_seeds_consistency", "TIMING_COLUMNS", "provenance", "write_provenance", "load_study_folder", "report"]

#: columns that are wall times (they differ between two runs of the same study): ``timings.csv``, not ``study.csv``
TIMING_COLUMNS = tables.TIME_COLUMNS


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _num(v):
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)) and math.isfinite(v):
        return float(v)
    return None


def _rpe(vo: dict):
    """VO RPE RMSE [m] per ``rpe_delta_frames``: the run's own when present, else pooled over segments."""
    own = _get(vo, "rpe_frames", "trans_m", "rmse")
    if _num(own) is not None:
        return float(own)
    num = den = 0.0
    for sg in vo.get("per_segment") or []:
        r = _get(sg, "rpe_frames", "trans_m", "rmse")
        n = _get(sg, "rpe_frames", "n_pairs")
        if _num(r) is not None and _num(n):
            num += n * r * r
            den += n
    return math.sqrt(num / den) if den else None


def _render_seconds(run_dir: Path):
    """Seconds spent rendering the run's frames (sum of the per-frame records; chunked or not)."""
    state = run_dir / "sequence" / ".bslam_render"
    if not state.is_dir():
        return None
    tot, n = 0.0, 0
    for p in state.glob("*.json"):
        try:
            tot += float(json.loads(p.read_text()).get("render_s", 0.0))
            n += 1
        except (OSError, ValueError, TypeError):
            continue
    return tot if n else None


def run_metrics(run_dir) -> dict:
    """``{column: value}`` of one run folder: VO metrics, stage times and per-case ``metric[case]``."""
    run_dir = Path(run_dir)
    try:
        m = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return {}
    vo = m.get("vo") or {}
    out = {}
    tf = _num(vo.get("tracked_fraction"))
    out["vo_tracked_pct"] = None if tf is None else 100.0 * tf
    restarts = vo.get("restarts")
    if restarts is None and vo.get("segments") is not None:
        restarts = max(int(vo["segments"]) - 1, 0)
    out["vo_restarts"] = _num(restarts)
    out["vo_ate_rmse_m"] = _num(_get(vo, "ate", "trans_m", "rmse"))
    out["vo_rpe_rmse_m"] = _rpe(vo)
    g = vo.get("ate_gnss_placed") or {}
    out["vo_gnss_ate_rmse_m"] = _num(_get(g, "trans_m", "rmse"))
    pf = _num(g.get("placed_fraction"))
    out["vo_gnss_placed_pct"] = None if pf is None else 100.0 * pf
    out["render_s"] = _render_seconds(run_dir)
    try:
        out["vo_s"] = _num(json.loads((run_dir / "stages" / "vo.json").read_text()).get("wall_s"))
    except (OSError, ValueError):
        out["vo_s"] = None
    cases = m.get("cases") or {}
    ref = gnss_only_case(cases)
    ref_ate = _num(_get(cases.get(ref), "ate_m", "rmse")) if ref else None
    for case, c in cases.items():
        ate_c = _num(_get(c, "ate_m", "rmse"))
        out[f"fused_ate_m[{case}]"] = ate_c
        out[f"gain_over_gnss[{case}]"] = ref_ate / ate_c if ref_ate is not None and ate_c else None
        out[f"rmse_xy_m[{case}]"] = _num(c.get("rmse_xy_m"))
        out[f"rmse_3d_m[{case}]"] = _num(c.get("rmse_3d_m"))
        out[f"mc_rmse_xy_m[{case}]"] = _num(_get(c, "monte_carlo", "rmse_xy_m"))
        out[f"nees_xy[{case}]"] = _num(_get(c, "nees_xy", "mean"))
        verdict = c.get("consistent")
        out[f"consistent_pct[{case}]"] = None if verdict is None else 100.0 * float(bool(verdict))
    return out


def gnss_only_case(cases: dict) -> str | None:
    """The first fusion case (of a run's ``metrics.json``) that uses GNSS and nothing else (no VO, no IMU): the
    reference of ``gain_over_gnss``; None without one."""
    for name, c in cases.items():
        if (isinstance(c, dict) and c.get("vo") == "none" and c.get("gps") not in (None, "none")
                and "imu" not in str(c.get("method", ""))):
            return name
    return None


def variant_name(v) -> str:
    """A variant's name in tables: its run folder's name without the seed (``v003``)."""
    return v.run_id.rsplit("_s", 1)[0]


def _columns(metrics: list[str], per_run: list[dict]) -> list[str]:
    cases = []
    for r in per_run:
        for k in r:
            if "[" in k:
                c = k[k.index("[") + 1:-1]
                if c not in cases:
                    cases.append(c)
    cols = []
    for m in metrics:
        if m in CASE_METRICS:
            cols += [f"{m}[{c}]" for c in cases]
        else:
            cols.append(m)
    return cols


def aggregate(study, out_dir) -> tuple[list[dict], list[str]]:
    """One row per variant: ``variant``, the axis labels, ``seeds``, ``<col>_mean``/``<col>_std``; and the columns."""
    out_dir = Path(out_dir)
    per_run = {v.run_id: run_metrics(out_dir / "runs" / v.run_id) for v in study.variants}
    cols = _columns(study.metrics, list(per_run.values()))
    rows = []
    for idx in sorted({v.index for v in study.variants}):
        vs = [v for v in study.variants if v.index == idx]
        row = {"variant": variant_name(vs[0]), **{a.key: vs[0].labels[a.key] for a in study.axes}, "seeds": len(vs)}
        for c in cols:
            vals = [per_run[v.run_id].get(c) for v in vs]
            vals = [x for x in vals if x is not None]
            row[f"{c}_mean"] = float(np.mean(vals)) if vals else None
            row[f"{c}_std"] = float(np.std(vals, ddof=1)) if len(vals) > 1 else None
            row[f"{c}_min"] = float(np.min(vals)) if vals else None
            row[f"{c}_max"] = float(np.max(vals)) if vals else None
            row[f"{c}_n"] = len(vals)
        rows.append(row)
    return rows, cols


def format_markdown(study, rows: list[dict], cols: list[str], prov: dict | None = None) -> str:
    """``study.md`` (:func:`bslam.study.tables.format_markdown` with the metrics' descriptions)."""
    return tables.format_markdown(study, rows, cols, prov, METRICS)


def _plots(study, out_dir, cols: list[str]) -> list[Path]:
    """The study's plots (:func:`bslam.study.plots.study_plots`) from its run folders."""
    out_dir = Path(out_dir)
    per_run = {v.run_id: run_metrics(out_dir / "runs" / v.run_id) for v in study.variants}
    return study_plots(study, out_dir, cols, per_run)


def _csv(study, rows, cols) -> str:
    buf = io.StringIO()
    fields = (["variant"] + [a.key for a in study.axes] + ["seeds"]
              + [f"{c}_{s}" for c in cols for s in ("mean", "std", "min", "max")])
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else (repr(r[k]) if isinstance(r[k], float) else r[k])) for k in fields})
    return buf.getvalue()


def _recording(study, out_dir: Path) -> Path | None:
    """``study.rrd``: every run's VO and fused tracks over the ground truth, one entity per run."""
    from bslam.experiment.evaluate import _vo_parts
    from bslam.experiment.fusion_io import load_fusion_arrays
    from bslam.experiment.runner import _Run
    from bslam.viz.study import StudyTrack, write_study_recording

    gts, tracks = {}, []
    for v in study.variants:
        rd = out_dir / "runs" / v.run_id
        if not (rd / "metrics.json").is_file():
            continue
        r = _Run(v.config, rd, False, False, ())
        gt = r.gt()
        key = (rd / "stages" / "trajectory.json")
        try:
            gkey = json.loads(key.read_text())["hash"][:12]
        except (OSError, ValueError, KeyError):
            gkey = v.run_id
        gts.setdefault(gkey, gt.positions)
        _segs, aligned, _placed, _has, _sims = _vo_parts(r)
        vo_pos = aligned[:, :3, 3]
        vo_err = np.linalg.norm(vo_pos - gt.positions, axis=1)
        fused = {}
        for case in (json.loads((rd / "metrics.json").read_text()).get("cases") or {}):
            try:
                arr = load_fusion_arrays(rd / "fusion" / case)
            except OSError:
                continue
            err = arr["positions"] - gt.positions
            fused[case] = (arr["positions"], np.hypot(err[:, 0], err[:, 1]))
        label = ", ".join(f"{k}={lab}" for k, lab in v.labels.items()) + f", seed {v.seed}"
        tracks.append(StudyTrack(v.run_id, label, gkey, vo_pos, vo_err, fused))
    if not tracks:
        return None
    return write_study_recording(out_dir / "study.rrd", gts, tracks, recording_name=f"study {study.name}")


def redrawn_over_seeds(cfg) -> tuple[str, ...]:
    """The error sources that differ between the seeds of a variant (full-pipeline draws): ``"gnss"`` unless a
    receiver file or a fixed GNSS seed is given; ``"vo"`` for a synthetic VO, or for a VO run on frames rendered
    with the experiment's seed (not a fixed render seed, a dataset sequence or a VO file)."""
    out = []
    if not cfg.gnss.file and cfg.gnss.seed < 0:
        out.append("gnss")
    vc = cfg.vo
    if vc.backend == "synthetic" or (vc.backend != "file" and not vc.sequence and cfg.render.seed < 0):
        out.append("vo")
    return tuple(out)


def _single_run_nees(run_dir: Path, case: str, axes: str):
    """``(t_s (N,), nees (N,))``: the frame times and the per-frame NEES of one run's fused case on ``axes`` (NaN
    where its covariance is not finite), or None where the run's files are missing."""
    from bslam.errors import BslamError
    from bslam.eval import nees
    from bslam.experiment.fusion_io import load_fusion_arrays
    from bslam.trajectory import read_tum

    try:
        gt = read_tum(run_dir / "ground_truth.tum")
        a = load_fusion_arrays(run_dir / "fusion" / case)
    except (OSError, ValueError, KeyError, BslamError):  # a failed or unfinished run: it has no draw to give
        return None
    sel = ["xyz".index(x) for x in axes]
    err = (a["positions"] - gt.positions)[:, sel]
    P = a["position_cov"][:, sel][:, :, sel]
    ok = np.all(np.isfinite(P), axis=(1, 2)) & np.all(np.isfinite(err), axis=1)
    out = np.full(len(err), np.nan)
    if ok.any():
        out[ok] = nees(err[ok], P[ok])
    return np.asarray(gt.t_s), out


def seeds_consistency(study, out_dir) -> list[dict]:
    """The consistency test over a variant's seeds: each seed's run is one full-pipeline draw (render, VO and
    GNSS, see :func:`redrawn_over_seeds`), so the seeds' average NEES per frame of its single fused run is judged
    against the chi-square bounds of the seeds' count (:func:`bslam.eval.chi2_summary`), on the axes each case
    observes. One row per variant and case with at least two seeds: ``test`` ``"unconditional"`` (a verdict) or
    ``"conditional"`` (a source the case models did not differ between seeds: no verdict)."""
    from types import SimpleNamespace

    from bslam.eval import chi2_summary
    from bslam.fusion.montecarlo import fixed_sources

    out_dir = Path(out_dir)
    rows = []
    for idx in sorted({v.index for v in study.variants}):
        vs = [v for v in study.variants if v.index == idx]
        if len(vs) < 2:
            continue
        metrics = {}
        for v in vs:
            try:
                metrics[v.run_id] = json.loads((out_dir / "runs" / v.run_id / "metrics.json").read_text())
            except (OSError, ValueError):
                continue
        if len(metrics) < 2:
            continue
        redrawn = redrawn_over_seeds(vs[0].config)
        first = next(iter(metrics.values()))
        for case, cm in (first.get("cases") or {}).items():
            axes = (cm.get("consistency") or {}).get("axes") or "xy"
            fc = SimpleNamespace(gps=cm.get("gps", "xy"), vo=cm.get("vo", "none"))
            fixed = list(fixed_sources(fc, redrawn))
            draws, times = [], None
            for v in vs:
                if v.run_id not in metrics:
                    continue
                got = _single_run_nees(out_dir / "runs" / v.run_id, case, axes)
                if got is None:
                    continue
                t, ne = got
                if times is None:
                    times = t
                elif len(t) != len(times) or not np.allclose(t, times, atol=1e-6):
                    draws = []
                    break
                draws.append(ne)
            row = {"variant": variant_name(vs[0]), **{k: vs[0].labels[k] for k in vs[0].labels}, "case": case,
                   "seeds": len(draws), "axes": axes, "redrawn": list(redrawn), "fixed": fixed,
                   "test": "conditional" if fixed else "unconditional"}
            if len(draws) >= 2:
                sm = chi2_summary(np.stack(draws), dof=len(axes))
                row["mean_nees_per_dof"] = sm.mean / len(axes)
                if not fixed:
                    row.update(verdict=sm.verdict, frac_frames_inside=sm.frac_frames_inside, direction=sm.direction)
            rows.append(row)
    return rows


def format_seeds_consistency(rows: list[dict]) -> str:
    """The seeds' consistency rows as a Markdown section ('' without rows)."""
    if not rows:
        return ""
    lines = ["", "## Consistency over seeds (full-pipeline draws)", "",
             "Each seed's run is one draw of what differs between seeds (redrawn); the seeds' average NEES per "
             "frame of the single fused run against its 95% chi-square bounds, pass when >= 90% of the frames lie "
             "inside. A case that models a source the seeds share (fixed) gets no test.", "",
             "| variant | case | seeds | axes | redrawn | consistent (seeds NEES) | mean NEES/dof |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["test"] == "conditional":
            cell = f"no test: {', '.join(r['fixed'])} the same in every seed"
        elif r.get("verdict") is None:
            cell = "-"
        else:
            why = f", {r['direction']}" if not r["verdict"] and r.get("direction") else ""
            cell = f"{'pass' if r['verdict'] else 'FAIL'} ({100 * r['frac_frames_inside']:.0f}%{why})"
        m = r.get("mean_nees_per_dof")
        lines.append(f"| {r['variant']} | {r['case']} | {r['seeds']} | {r['axes']} | {', '.join(r['redrawn']) or '-'} "
                     f"| {cell} | {'' if m is None else f'{m:.3g}'} |")
    return "\n".join(lines) + "\n"


def write_results(res) -> None:
    """Fill a :class:`~bslam.study.runner.StudyResult`: rows, tables, plots, recording and cache counts."""
    st, out = res.study, res.out_dir
    prov = write_provenance(st, out)  # the commit of the code that ran it, and the study that rebuilds the report
    rows, cols = aggregate(st, out)
    res.rows = rows
    res.table = format_markdown(st, rows, cols, prov) + format_seeds_consistency(seeds_consistency(st, out))
    res.md = atomic_write_text(out / "study.md", res.table)
    res.csv = atomic_write_text(out / "study.csv", _csv(st, rows, [c for c in cols if c not in TIMING_COLUMNS]))
    res.timings_csv = atomic_write_text(out / "timings.csv", _csv(st, rows, [c for c in cols if c in TIMING_COLUMNS]))
    res.plots = _plots(st, out, cols)
    res.rrd = _recording(st, out)
    ran = reused = rendered = 0
    for t in res.tasks.values():
        r = t.get("result") or {}
        for s in (r.get("stages") or {}).values():
            ran += s == "ran"
            reused += s == "reused"
        rendered += int(r.get("rendered", 0) or 0)
    res.cache = {"stages_ran": ran, "stages_reused": reused, "frames_rendered": rendered}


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
    from bslam._version import __version__

    root = Path(__file__).resolve().parents[2]  # the checkout holding bslam/ (this file: bslam/study/results.py)
    commit = _git(["rev-parse", "HEAD"], root)
    dirty = None
    if commit:
        st = _git(["status", "--porcelain", "--untracked-files=no", "--", "bslam"], root)
        dirty = bool(st) if st is not None else None
    return {"commit": commit, "dirty": dirty, "bslam_version": __version__, "source": study.source_file,
            "base_dir": study.base_dir, "definition": study.definition, "refined": list(study.refined)}


def load_study_folder(study_dir):
    """``(study, provenance)`` of a study folder: the study rebuilt from its ``provenance.json`` (the output set
    to ``study_dir``, refined variants added again)."""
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
    _check_variants_match_runs(st, study_dir)
    return st, prov


def _check_variants_match_runs(st, study_dir: Path) -> None:
    """Refuse a rebuilt study whose variants are not the ones that ran: each run id's axis values must equal those
    ``study.json`` recorded when it ran (a table labelled with other levels than its rows' would be silently wrong).
    """
    p = Path(study_dir) / "study.json"
    try:
        ran = json.loads(p.read_text())
    except FileNotFoundError:
        raise BslamError(f"{study_dir}: no study.json (the runs a study records when it runs): cannot check which "
                         "levels each run folder holds; run the study again") from None
    except (OSError, ValueError) as e:
        raise BslamError(f"{p}: unreadable ({e})") from None
    recorded = {r.get("run_id"): r.get("values") for r in ran.get("runs", []) if isinstance(r, dict)}

    def canon(v):
        return json.dumps(json.loads(json.dumps(v, default=str)), sort_keys=True)

    for v in st.variants:
        if v.run_id in recorded and canon(recorded[v.run_id]) != canon(v.values):
            raise BslamError(f"{p}: runs: {v.run_id} ran with {canon(recorded[v.run_id])}, but the study rebuilt from "
                             f"{PROVENANCE} gives it {canon(v.values)}: the report would label its row with other "
                             "levels; run the study again")




def report(study_dir, readme=None, plot_to=None) -> dict:
    """Rebuild a study folder's tables and plots from its runs (``bslam study report``); with ``readme``, rewrite
    its block for this study (see the module doc) and copy ``plots/overview.png`` to ``plot_to`` (default:
    ``docs/<study name>.png`` beside the README), linked from the block.

    Returns ``{"md", "csv", "timings_csv", "plots", "readme"}`` (paths; readme None without one)."""
    study_dir = Path(study_dir)
    st, prov = load_study_folder(study_dir)
    rows, cols = aggregate(st, study_dir)
    md = format_markdown(st, rows, cols, prov) + format_seeds_consistency(seeds_consistency(st, study_dir))
    out = {"md": atomic_write_text(study_dir / "study.md", md),
           "csv": atomic_write_text(study_dir / "study.csv", _csv(st, rows, [c for c in cols if c not in TIMING_COLUMNS])),
           "timings_csv": atomic_write_text(study_dir / "timings.csv",
                                            _csv(st, rows, [c for c in cols if c in TIMING_COLUMNS])),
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
        new = tables.replace_block(text, st.name, tables.readme_block(st, rows, cols, prov, shown, plot_rel),
                                     str(readme))
        if new != text:
            atomic_write_text(readme, new)
        out["readme"] = readme
    return out




def write_provenance(study, out_dir) -> dict:
    """Record what runs the study now (:func:`provenance`) in ``out_dir/provenance.json``; returns it."""
    prov = provenance(study)  # plain values: study_from_dict checked the definition
    # the definition's key order is its meaning (the axes' order numbers the variants): not sorted
    atomic_write_json(Path(out_dir) / PROVENANCE, prov, sort_keys=False)
    return prov
