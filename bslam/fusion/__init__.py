"""Fusion of VO and GNSS: the common interface (:mod:`bslam.fusion.base`), synthetic VO, and filters.

Filters register themselves with :func:`register_method` and are run with :func:`run_case`;
:func:`method_names` lists them (importing the built-in methods' modules,
:data:`bslam.fusion.base.BUILTIN_METHOD_MODULES`, once). The package imports only the interface and the
synthetic VO; the filters import the interface, never this package.
"""

from bslam.fusion.base import (
    GPS_MODES,
    VO_MODES,
    Fuser,
    FusionCase,
    FusionInputs,
    FusionResult,
    UpdateLog,
    UpdateRecorder,
    chi2_mean_bounds,
    get_method,
    method_names,
    nees,
    register_method,
    rmse_per_axis,
    run_case,
)
from bslam.fusion.synthetic import T_world_vo_for, synthetic_vo, synthetic_vo_result

__all__ = [
    "GPS_MODES",
    "VO_MODES",
    "Fuser",
    "FusionCase",
    "FusionInputs",
    "FusionResult",
    "UpdateLog",
    "UpdateRecorder",
    "chi2_mean_bounds",
    "get_method",
    "method_names",
    "nees",
    "register_method",
    "rmse_per_axis",
    "run_case",
    "T_world_vo_for",
    "synthetic_vo",
    "synthetic_vo_result",
]
