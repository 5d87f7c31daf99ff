"""Plots: the figures are written, have the expected size and show each series in its colour."""

import numpy as np
import pytest

from bslam.datasets.images import read_png
from bslam.errors import InputError
from bslam.eval.plots import COLORS, plot_fusion_case, plot_period_sweep


def _has_colour(img, rgb, tol=12, min_px=30):
    d = np.abs(img.astype(int) - np.array(rgb)[None, None]).max(axis=2)
    return int((d <= tol).sum()) >= min_px


def test_fusion_case_figure(tmp_path):
    n = 120
    s = np.linspace(0, 2 * np.pi, n)
    gt = np.stack([20 * np.cos(s), 10 * np.sin(s), np.zeros(n)], 1)
    rng = np.random.default_rng(0)
    gnss = gt[::5] + rng.normal(0, 1.0, (len(gt[::5]), 3))
    vo = 0.5 * gt
    fused = gt + np.stack([0.3 * np.sin(3 * s), 0.2 * np.cos(s), 0.1 + 0 * s], 1)
    err = fused - gt
    p = plot_fusion_case(tmp_path / "plots" / "case1.png", gt_xyz=gt, fused_xyz=fused, errors_xyz=err,
                         gnss_xyz=gnss, vo_xyz=vo, title="case 1: GPS only")
    img = read_png(p, gray=False)
    assert img.shape[0] > 700 and img.shape[1] > 600
    for key in ("fused", "vo", "ground_truth", "x", "y", "z"):
        assert _has_colour(img, COLORS[key]), key
    with pytest.raises(InputError):
        plot_fusion_case(tmp_path / "bad.png", gt_xyz=gt, fused_xyz=fused, errors_xyz=err[:, :2])


def test_period_sweep_figure(tmp_path):
    per = np.array([1, 2, 5, 10, 25, 50])
    r = np.stack([0.2 * np.sqrt(per), 0.25 * np.sqrt(per), np.full(len(per), np.nan)], 1)
    p = plot_period_sweep(tmp_path / "sweep.png", per, r, fps=25.0)
    img = read_png(p, gray=False)
    assert _has_colour(img, COLORS["x"]) and _has_colour(img, COLORS["y"])
    assert not _has_colour(img, COLORS["z"])  # z not estimated -> not drawn
