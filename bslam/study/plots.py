"""A study's plots: effects and their interactions, never averaged over other axes.

Every point is one variant (the mean over its seeds); nothing is averaged over the other axes' values. A
band is the seeds' min-max of that variant (so it stays inside the data: never below 0 m, never outside
0-100 %), drawn only with two or more seeds; the legend says which (``1 seed: no band`` otherwise).

* ``plots/<metric>__<axis>.png``: the metric against the axis, the other axes at the baseline; one line per
  level of the *next* axis (the interaction of the two), or, for a per-case metric, one line per fusion case.
* ``plots/facets__<column>.png`` (two or more axes): the column against the first axis, one line per level of
  the second, one panel per combination of the other axes' levels.
* ``plots/heatmap__<column>.png`` (two or more axes, ``combine = "product"``): the seeds' mean of the column
  over the first two axes' grid levels, the other axes at the baseline, each cell written out.
* ``plots/ate_compared__<axis>.png``: what fusion wins back, like against like (all absolute, nothing aligned to
  the truth after the fact): the VO placed by GNSS alone (causal), every fused case, and, dashed, the VO's
  oracle-aligned ATE that no user has; the other axes at the baseline.
* ``plots/overview.png``: every metric but the stage times (rows) against every axis (columns), as the
  ``<metric>__<axis>`` plots draw them.

``plots/`` is the study's own: a PNG there that this report did not make (an earlier report's) is removed.
"""

from __future__ import annotations

import io
import itertools
from pathlib import Path

import numpy as np

from bslam.fsutil import atomic_write_bytes
from bslam.study.levels import axis_levels

__all__ = ["study_plots"]

#: axis labels: what the metric is, and its unit
_SHORT = {"vo_tracked_pct": "VO tracked [%]", "vo_restarts": "VO restarts", "vo_ate_rmse_m": "VO ATE, oracle Sim(3) [m]",
          "vo_rpe_rmse_m": "VO RPE [m]", "vo_gnss_ate_rmse_m": "VO placed by GNSS, causal: ATE [m]",
          "vo_gnss_placed_pct": "VO placed by GNSS [%]", "render_s": "render [s]", "vo_s": "VO [s]",
          "rmse_xy_m": "fused RMSE xy [m]", "rmse_3d_m": "fused RMSE 3-D [m]", "mc_rmse_xy_m": "Monte Carlo RMSE xy [m]",
          "nees_xy": "NEES xy, 1 run", "fused_ate_m": "fused ATE [m]", "gain_over_gnss": "gain: GNSS-only ATE / ATE", "consistent_pct": "consistent [%]"}

#: metrics the overview leaves out (stage times say nothing about the effects)
_OVERVIEW_SKIP = ("render_s", "vo_s")


def _save(fig, p: Path, dpi: int) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write_bytes(p, buf.getvalue())


def _point(study, per_run: dict, col: str, want: dict):
    """``(mean, min, max, n)`` over the seeds of the variant with axis labels ``want`` (None where none)."""
    vals = [per_run[v.run_id].get(col) for v in study.variants if all(v.labels[k] == x for k, x in want.items())]
    vals = [x for x in vals if x is not None]
    if not vals:
        return None
    return float(np.mean(vals)), float(np.min(vals)), float(np.max(vals)), len(vals)


class _Axes:
    """The study's levels per axis (grid and refined) and where they sit on an x axis."""

    def __init__(self, study):
        self.levels = {a.key: axis_levels(study, a) for a in study.axes}
        self.base = {a.key: a.labels[study.baseline.get(a.key, 0)] for a in study.axes}

    def x(self, key: str):
        lv = self.levels[key]
        numeric = all(x is not None for _lab, x in lv)
        return [x if numeric else float(j) for j, (_lab, x) in enumerate(lv)], numeric


def _line(ax, xs, pts, label, bands: bool):
    ok = [j for j, p in enumerate(pts) if p is not None]
    if not ok:
        return False
    x = np.array([xs[j] for j in ok])
    m = np.array([pts[j][0] for j in ok])
    (ln,) = ax.plot(x, m, marker="o", label=label)
    if bands:
        lo = np.array([pts[j][1] for j in ok])
        hi = np.array([pts[j][2] for j in ok])
        if np.any(hi > lo):
            ax.fill_between(x, lo, hi, alpha=0.2, color=ln.get_color(), linewidth=0)
    return True


def _band_note(study) -> str:
    n = len(study.seeds)
    return f"band: min-max over {n} seeds" if n > 1 else "1 seed: no band"


def _panel(ax, study, per_run, lv: _Axes, a, lines, fixed: dict, ylabel: str) -> bool:
    """Metric against axis ``a`` (the other axes at ``fixed``); ``lines``: [(label, {axis: label} or {}, col)]."""
    xs, numeric = lv.x(a.key)
    drawn = False
    for label, extra, col in lines:
        pts = [_point(study, per_run, col, {**fixed, **extra, a.key: lab}) for lab, _x in lv.levels[a.key]]
        drawn |= _line(ax, xs, pts, label, bands=len(study.seeds) > 1)
    if not numeric:
        ax.set_xticks(xs, [lab for lab, _x in lv.levels[a.key]], rotation=20)
    ax.set_xlabel(a.key)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    return drawn


def _lines_for(study, lv: _Axes, m: str, cols: list[str], a):
    """What one panel of metric ``m`` against axis ``a`` draws: one line per case (per-case metric) or per level
    of the next axis; and the levels the other axes are fixed at (the baseline)."""
    case_cols = [c for c in cols if c.startswith(f"{m}[")]
    others = [b for b in study.axes if b.key != a.key]
    if case_cols:
        lines = [(c[len(m) + 1:-1], {}, c) for c in case_cols]
        partner = None
    elif m in cols:
        partner = others[(0 if not others else [b.key for b in study.axes].index(a.key) % len(others))] if others else None
        # the partner's grid levels (a refined level exists only with the other axes at the baseline)
        lines = ([(f"{partner.key} = {lab}", {partner.key: lab}, m) for lab in partner.labels]
                 if partner else [(m, {}, m)])
    else:
        return [], {}, None
    if study.combine == "zip":  # the axes move together: each level is one variant, nothing to hold fixed
        return ([(lab, {}, c) for lab, _e, c in lines] if case_cols else [(m, {}, m)]), {}, None
    fixed = {b.key: lv.base[b.key] for b in others if partner is None or b.key != partner.key}
    return lines, fixed, partner


def _legend(ax, study, title: str | None = None):
    from matplotlib.patches import Patch

    h, lab = ax.get_legend_handles_labels()
    h.append(Patch(alpha=0.2 if len(study.seeds) > 1 else 0.0, label=_band_note(study)))
    ax.legend(handles=h, fontsize=6, title=title, title_fontsize=6)


def study_plots(study, out_dir, cols: list[str], per_run: dict) -> list[Path]:
    """Write the study's plots (see the module doc) from ``per_run`` ({run id: {column: value}},
    :func:`bslam.study.results.run_metrics`); returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    lv = _Axes(study)
    paths, grid = [], {}
    for a in study.axes:
        for m in study.metrics:
            lines, fixed, partner = _lines_for(study, lv, m, cols, a)
            if not lines:
                continue
            fig, ax = plt.subplots(figsize=(6, 4))
            if not _panel(ax, study, per_run, lv, a, lines, fixed, _SHORT.get(m, m)):
                plt.close(fig)
                continue
            grid[(m, a.key)] = (lines, fixed)
            at = ", ".join(f"{k} = {x}" for k, x in fixed.items())
            ax.set_title(f"{study.name}: {m} vs {a.key}" + (f"\n(at {at})" if at else ""), fontsize=9)
            _legend(ax, study)
            fig.tight_layout()
            paths.append(_save(fig, out_dir / "plots" / f"{m}__{a.key.replace('.', '_')}.png", 100))
            plt.close(fig)
    if len(study.axes) >= 2 and study.combine != "zip":
        paths += _facets(plt, study, per_run, lv, cols, out_dir)
        paths += _heatmaps(plt, study, per_run, lv, cols, out_dir)
    paths += _compared(plt, study, per_run, lv, out_dir)
    rows = [m for m in study.metrics if m not in _OVERVIEW_SKIP and any((m, a.key) in grid for a in study.axes)]
    if rows and study.axes:
        n_r, n_c = len(rows), len(study.axes)
        fig, axs = plt.subplots(n_r, n_c, figsize=(3.2 * n_c, 2.3 * n_r), squeeze=False, sharey="row")
        for i, m in enumerate(rows):
            for j, a in enumerate(study.axes):
                ax = axs[i][j]
                if (m, a.key) not in grid:
                    ax.set_visible(False)
                    continue
                lines, fixed = grid[(m, a.key)]
                _panel(ax, study, per_run, lv, a, lines, fixed, m if j == 0 else "")
                if len(lines) > 1 or j == n_c - 1:
                    _legend(ax, study)
                if i < n_r - 1:
                    ax.set_xlabel("")
        fig.suptitle(f"study {study.name}: the other axes at the baseline; lines: the next axis' levels (fused metrics: "
                     f"the cases); {_band_note(study)}", fontsize=8)
        fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / (2.3 * n_r)))
        paths.append(_save(fig, out_dir / "plots" / "overview.png", 70))
        plt.close(fig)
    made = {Path(p).name for p in paths}
    for old in (out_dir / "plots").glob("*.png") if (out_dir / "plots").is_dir() else ():
        if old.name not in made:  # a plot of an earlier report (a metric or axis gone): not this study's now
            old.unlink()
    return paths


def _compared(plt, study, per_run, lv: _Axes, out_dir: Path) -> list[Path]:
    """``plots/ate_compared__<axis>.png`` (see the module doc)."""
    cases = []
    for r in per_run.values():
        for k in r:
            if k.startswith("fused_ate_m[") and k[12:-1] not in cases:
                cases.append(k[12:-1])
    lines = ([("VO placed by GNSS alone (causal)", {}, "vo_gnss_ate_rmse_m")]
             + [(f"fused: {c}", {}, f"fused_ate_m[{c}]") for c in cases])
    out = []
    for a in study.axes:
        fixed = {} if study.combine == "zip" else {b.key: lv.base[b.key] for b in study.axes if b.key != a.key}
        fig, ax = plt.subplots(figsize=(6, 4))
        drawn = _panel(ax, study, per_run, lv, a, lines, fixed, "ATE RMSE [m], absolute")
        xs, _numeric = lv.x(a.key)
        pts = [_point(study, per_run, "vo_ate_rmse_m", {**fixed, a.key: lab}) for lab, _x in lv.levels[a.key]]
        ok = [j for j, p in enumerate(pts) if p is not None]
        if ok:
            ax.plot([xs[j] for j in ok], [pts[j][0] for j in ok], "k--", marker=".",
                    label="VO, oracle Sim(3) to the truth (no user has it)")
        if not (drawn or ok):
            plt.close(fig)
            continue
        at = ", ".join(f"{k} = {x}" for k, x in fixed.items())
        ax.set_title(f"{study.name}: what GNSS fusion wins back, vs {a.key}" + (f"\n(at {at})" if at else ""), fontsize=9)
        _legend(ax, study)
        fig.tight_layout()
        out.append(_save(fig, out_dir / "plots" / f"ate_compared__{a.key.replace('.', '_')}.png", 100))
        plt.close(fig)
    return out


def _heatmaps(plt, study, per_run, lv: _Axes, cols: list[str], out_dir: Path) -> list[Path]:
    """``plots/heatmap__<column>.png`` (see the module doc)."""
    a, b = study.axes[0], study.axes[1]
    fixed = {c.key: lv.base[c.key] for c in study.axes[2:]}
    out = []
    for col in cols:
        m = col.split("[", 1)[0]
        if m in _OVERVIEW_SKIP:
            continue
        Z = np.full((len(b.labels), len(a.labels)), np.nan)
        for i, lb in enumerate(b.labels):
            for j, la in enumerate(a.labels):
                p = _point(study, per_run, col, {**fixed, a.key: la, b.key: lb})
                if p is not None:
                    Z[i, j] = p[0]
        if not np.isfinite(Z).any():
            continue
        fig, ax = plt.subplots(figsize=(1.2 * len(a.labels) + 3, 0.6 * len(b.labels) + 2))
        im = ax.imshow(Z, aspect="auto", cmap="viridis", origin="lower")
        lo, hi = np.nanmin(Z), np.nanmax(Z)
        for i in range(Z.shape[0]):
            for j in range(Z.shape[1]):
                if np.isfinite(Z[i, j]):  # dark text on the light (high) end of viridis
                    light = hi > lo and (Z[i, j] - lo) / (hi - lo) > 0.6
                    ax.text(j, i, f"{Z[i, j]:.3g}", ha="center", va="center", fontsize=7, color="k" if light else "w")
        ax.set_xticks(range(len(a.labels)), a.labels, rotation=20)
        ax.set_yticks(range(len(b.labels)), b.labels)
        ax.set_xlabel(a.key)
        ax.set_ylabel(b.key)
        fig.colorbar(im, ax=ax, label=_SHORT.get(m, m))
        at = ", ".join(f"{k} = {x}" for k, x in fixed.items())
        n = len(study.seeds)
        ax.set_title(f"{study.name}: {col}, mean over {n} seed{'s' if n > 1 else ''}" + (f"\n(at {at})" if at else ""),
                     fontsize=9)
        fig.tight_layout()
        safe = col.replace(".", "_").replace("[", "__").replace("]", "")
        out.append(_save(fig, out_dir / "plots" / f"heatmap__{safe}.png", 80))
        plt.close(fig)
    return out


def _facets(plt, study, per_run, lv: _Axes, cols: list[str], out_dir: Path) -> list[Path]:
    """``plots/facets__<column>.png``: the column against axis 1, one line per level of axis 2, a panel per
    combination of the other axes' levels."""

    a, b, rest = study.axes[0], study.axes[1], study.axes[2:]
    combos = list(itertools.product(*(c.labels for c in rest))) or [()]
    out = []
    for col in cols:
        m = col.split("[", 1)[0]
        if m in _OVERVIEW_SKIP:
            continue
        n = len(combos)
        n_c = min(n, 4)
        n_r = -(-n // n_c)
        fig, axs = plt.subplots(n_r, n_c, figsize=(3.6 * n_c, 2.8 * n_r), squeeze=False, sharey=True)
        drawn = False
        lines = [(f"{b.key} = {lab}", {b.key: lab}, col) for lab in b.labels]
        for k, combo in enumerate(combos):
            ax = axs[k // n_c][k % n_c]
            fixed = dict(zip([c.key for c in rest], combo))
            drawn |= _panel(ax, study, per_run, lv, a, lines, fixed, _SHORT.get(m, m) if k % n_c == 0 else "")
            if fixed:
                ax.set_title(", ".join(f"{x} = {y}" for x, y in fixed.items()), fontsize=8)
            if k == 0:
                _legend(ax, study)
        for k in range(n, n_r * n_c):
            axs[k // n_c][k % n_c].set_visible(False)
        if drawn:
            fig.suptitle(f"study {study.name}: {col}", fontsize=10)
            fig.tight_layout()
            safe = col.replace(".", "_").replace("[", "__").replace("]", "")
            out.append(_save(fig, out_dir / "plots" / f"facets__{safe}.png", 80))
        plt.close(fig)
    return out
