"""Evaluation: trajectory metrics (ATE, RPE, per-axis errors, RMSE curves, NEES/NIS), tables and plots.

Pure numpy/scipy; plots (``bslam.eval.plots``) use matplotlib with the Agg backend and load lazily.
"""

from bslam.eval.metrics import (
    ALIGN_MODES,
    ATEResult,
    ChiSquareSummary,
    ErrorStats,
    RPEResult,
    associate,
    ate,
    binomial_interval,
    chi2_frame_bounds,
    chi2_mean_bounds,
    chi2_summary,
    cumulative_rmse,
    error_stats,
    fit_alignment,
    matched_poses,
    monte_carlo_rmse,
    nees,
    per_axis_errors,
    rmse_per_axis,
    rpe,
)
from bslam.eval.table import format_table

__all__ = [
    "ALIGN_MODES",
    "ATEResult",
    "ChiSquareSummary",
    "ErrorStats",
    "RPEResult",
    "associate",
    "ate",
    "binomial_interval",
    "chi2_frame_bounds",
    "chi2_mean_bounds",
    "chi2_summary",
    "cumulative_rmse",
    "error_stats",
    "fit_alignment",
    "format_table",
    "matched_poses",
    "monte_carlo_rmse",
    "nees",
    "per_axis_errors",
    "rmse_per_axis",
    "rpe",
]
