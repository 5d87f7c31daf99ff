"""Paper-style figures (matplotlib, Agg backend, PNG).

* :func:`plot_fusion_case` -- the paper's standard figure for one fusion case: top, the x-y
  trajectory (ground truth, GNSS fixes, VO, fused); bottom, the per-axis position error (or the
  Monte Carlo RMSE) over frames.
* :func:`plot_period_sweep` -- RMSE per axis against the GPS update period.

Functions take plain arrays (no fusion types), write the PNG atomically and return its path.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from bslam.errors import InputError
from bslam.fsutil import atomic_write_bytes

__all__ = ["plot_fusion_case", "plot_period_sweep", "COLORS"]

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
