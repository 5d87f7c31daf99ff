"""Paper-style figures (matplotlib, Agg backend, PNG).

* :func:`plot_fusion_case` -- the paper's standard figure for one fusion case: top, the x-y
  trajectory (ground truth, GNSS fixes, VO, fused); bottom, the per-axis position error (or the
  Monte Carlo RMSE) over frames.
* :func:`plot_period_sweep` -- RMSE per axis against the GPS update period.
* :func:`plot_sweep_comparison` -- horizontal RMSE against the GPS period, one line per case (GNSS only
  and the VO-fused filters), with the gain of the best VO line over the GNSS-only one.

Functions take plain arrays (no fusion types), write the PNG atomically and return its path.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from bslam.errors import InputError
from bslam.fsutil import atomic_write_bytes

__all__ = ["plot_fusion_case", "plot_period_sweep", "plot_sweep_comparison", "COLORS"]

#: Colours shared with the Rerun recording (RGB 0-255) so figures and viewer agree.
COLORS = {
    "ground_truth": (40, 40, 40),
    "gnss": (230, 159, 0),
    "vo": (0, 114, 178),
    "fused": (213, 50, 50),
    "x": (213, 94, 0),
    "y": (0, 158, 115),
    "z": (86, 180, 233),
}
_AXES = ("x", "y", "z")


def _c(name):
    return tuple(v / 255.0 for v in COLORS[name])


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi)
    _pyplot().close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def _xy(a, name):
    if a is None:
        return None
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] < 2:
        raise InputError(f"plot: {name} must be (N,2) or (N,3) positions, got shape {a.shape}")
    return a[:, :2]


def plot_fusion_case(path, *, gt_xyz, fused_xyz, errors_xyz, frames=None, gnss_xyz=None, vo_xyz=None,
                     title: str = "", error_kind: str = "error", fused_label: str = "fused",
                     vo_label: str = "VO", band_xyz=None, dpi: int = 110) -> Path:
    """Write the paper's figure for one fusion case.

    Parameters
    ----------
    path : output PNG
    gt_xyz : (N,3) ground-truth positions [m] (world, x east / y north)
    fused_xyz : (N,3) fused positions [m]
    errors_xyz : (N,3) signed per-axis error fused - truth [m] (``error_kind='error'``) or the
        Monte Carlo RMSE per axis over frames [m] (``error_kind='rmse'``)
    frames : (N,) frame numbers for the error axis (default ``0..N-1``)
    gnss_xyz : (K,3) GNSS fixes [m], optional
    vo_xyz : (N,3) VO positions placed in the world [m], optional
    band_xyz : (N,3) optional 1-sigma filter standard deviation per axis, drawn as +-band
    """
    if error_kind not in ("error", "rmse"):
        raise InputError(f"plot_fusion_case: error_kind must be 'error' or 'rmse', got {error_kind!r}")
    gt = _xy(gt_xyz, "gt_xyz")
    fu = _xy(fused_xyz, "fused_xyz")
    err = np.asarray(errors_xyz, dtype=np.float64)
    if err.ndim != 2 or err.shape[1] != 3:
        raise InputError(f"plot_fusion_case: errors_xyz must be (N,3), got shape {err.shape}")
    fr = np.arange(len(err)) if frames is None else np.asarray(frames)
    plt = _pyplot()
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(7.5, 8.5), dpi=dpi, gridspec_kw={"height_ratios": [3, 2]})
    g = _xy(gnss_xyz, "gnss_xyz")
    if g is not None and len(g):
        ax0.scatter(g[:, 0], g[:, 1], s=7, color=_c("gnss"), alpha=0.6, label="GNSS fixes", zorder=1)
    v = _xy(vo_xyz, "vo_xyz")
    if v is not None and len(v):
        ax0.plot(v[:, 0], v[:, 1], color=_c("vo"), lw=1.3, label=vo_label, zorder=2)
    ax0.plot(gt[:, 0], gt[:, 1], color=_c("ground_truth"), lw=2.0, ls="--", label="ground truth", zorder=3)
    ax0.plot(fu[:, 0], fu[:, 1], color=_c("fused"), lw=1.6, label=fused_label, zorder=4)
    ax0.plot(gt[0, 0], gt[0, 1], "o", color=_c("ground_truth"), ms=6, zorder=5)
    ax0.set_xlabel("x [m]")
    ax0.set_ylabel("y [m]")
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.grid(True, alpha=0.3)
    ax0.legend(loc="best", fontsize=8)
    ax0.set_title(title or "trajectory (top view)")
    for k, a in enumerate(_AXES):
        ax1.plot(fr, err[:, k], color=_c(a), lw=1.2, label=a)
        if band_xyz is not None:
            b = np.asarray(band_xyz, dtype=np.float64)[:, k]
            ax1.fill_between(fr, -b if error_kind == "error" else 0 * b, b, color=_c(a), alpha=0.12, lw=0)
    if error_kind == "error":
        ax1.axhline(0.0, color="k", lw=0.6)
        ax1.set_ylabel("position error [m]")
        rms = np.sqrt(np.nanmean(err * err, axis=0))
        ax1.set_title("per-axis position error (fused - truth); RMSE x/y/z = "
                      + " / ".join(f"{r:.3f}" for r in rms) + " m", fontsize=9)
    else:
        ax1.set_ylabel("RMSE position error [m]")
        ax1.set_title("Monte Carlo RMSE per axis over frames", fontsize=9)
        ax1.set_ylim(bottom=0)
    ax1.set_xlabel("frame")
    ax1.grid(True, alpha=0.3)
    ax1.legend(loc="upper right", fontsize=8, ncol=3)
    fig.tight_layout()
    return _save(fig, path)


def plot_period_sweep(path, periods_frames, rmse_xyz, fps: float | None = None, title: str = "",
                      dpi: int = 110) -> Path:
    """RMSE per axis [m] against the GPS update period (frames, and seconds when ``fps`` is given).

    Parameters
    ----------
    periods_frames : (P,) GPS periods [frames]
    rmse_xyz : (P,3) RMSE per axis over the run [m] (NaN where an axis is not estimated)
    """
    per = np.asarray(periods_frames, dtype=np.float64)
    r = np.asarray(rmse_xyz, dtype=np.float64)
    if r.shape != (len(per), 3):
        raise InputError(f"plot_period_sweep: rmse_xyz must be ({len(per)},3), got {r.shape}")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=dpi)
    for k, a in enumerate(_AXES):
        if np.all(np.isnan(r[:, k])):
            continue
        ax.plot(per, r[:, k], "o-", color=_c(a), lw=1.4, ms=4, label=a)
    ax.set_xlabel("GPS period [frames]")
    ax.set_ylabel("RMSE [m]")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if fps:
        sec = ax.secondary_xaxis("top", functions=(lambda f: f / fps, lambda s: s * fps))
        sec.set_xlabel("GPS period [s]")
    ax.set_title(title or "RMSE per axis vs GPS period", fontsize=10, pad=30 if fps else 6)
    fig.tight_layout()
    return _save(fig, path)


def plot_sweep_comparison(path, periods_frames, lines: dict, reference: str | None = None, fps: float | None = None,
                          gains=None, title: str = "", dpi: int = 100) -> Path:
    """Horizontal RMSE [m] against the GPS period, one line per case (log axes).

    Parameters
    ----------
    periods_frames : (P,) GPS periods [frames]
    lines : ``{label: (P,) RMSE [m]}`` in legend order; ``reference`` (a label) is drawn dashed in grey
        (GNSS only)
    gains : (P,) ``reference RMSE / best VO-fused RMSE`` per period (None entries skipped), written along the
        bottom: where it exceeds 1 VO fusion wins, shaded
    """
    per = np.asarray(periods_frames, dtype=np.float64)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=dpi)
    cycle = [(0, 114, 178), (213, 94, 0), (0, 158, 115), (204, 121, 167), (86, 180, 233), (148, 103, 189)]
    k = 0
    for label, vals in lines.items():
        v = np.asarray(vals, dtype=np.float64)
        if v.shape != per.shape:
            raise InputError(f"plot_sweep_comparison: line {label!r} has {v.shape} values for {per.shape} periods")
        if label == reference:
            ax.plot(per, v, "s--", color="0.35", lw=1.8, ms=5, label=label, zorder=3)
        else:
            ax.plot(per, v, "o-", color=tuple(c / 255.0 for c in cycle[k % len(cycle)]), lw=1.4, ms=4, label=label)
            k += 1
    allv = np.concatenate([np.asarray(v, dtype=np.float64) for v in lines.values()]) if lines else np.ones(1)
    allv = allv[np.isfinite(allv) & (allv > 0)]
    if len(allv):  # room below the lowest line for the gains
        ax.set_ylim(allv.min() / 2.5, allv.max() * 1.5)
    if gains is not None and reference in lines:
        for p, g in zip(per, gains):  # along the bottom edge, clear of the lines
            if g is None or not np.isfinite(g):
                continue
            ax.annotate(f"x{g:.1f}", (p, 0.03), xycoords=("data", "axes fraction"), ha="center", fontsize=8,
                        color="tab:green" if g > 1 else "tab:red", fontweight="bold")
        win = [p for p, g in zip(per, gains) if g is not None and g > 1]
        if win:
            ax.axvspan(min(win) / 1.15, max(per) * 1.15, color="tab:green", alpha=0.07, lw=0,
                       label="VO fusion wins: xN = GNSS-only / best VO-fused RMSE")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(per)
    ax.set_xticklabels([f"{int(p)}" for p in per])
    ax.set_xlabel("GPS period [frames]")
    ax.set_ylabel("RMSE xy [m]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    if fps:
        sec = ax.secondary_xaxis("top", functions=(lambda f: f / fps, lambda s: s * fps))
        sec.set_xticks(per / fps)
        sec.set_xticklabels([f"{p / fps:g}" for p in per])
        sec.set_xlabel("GPS period [s]")
    ax.set_title(title or "RMSE xy vs GPS period", fontsize=10, pad=30 if fps else 6)
    fig.tight_layout()
    return _save(fig, path)
