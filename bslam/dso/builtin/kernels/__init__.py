"""Compiled (numba) inner loops of the built-in direct sparse odometry.

Conventions used by every kernel
--------------------------------
* Images are float32 arrays ``(H, W, 3)`` holding ``[I, dI/du, dI/dv]`` per pixel ("image3").
* Pixel coordinates are *index* coordinates: pixel ``(i, j)`` (column, row) has its centre at
  ``(i, j)`` (the camera's continuous coordinates minus 0.5). Intrinsics passed to kernels use the
  same convention.
* A point is its host pixel ``(u, v)`` and inverse depth ``rho`` [1/VO unit]. Its 3D position in
  the host frame is ``X_h = ray(u, v) / rho`` with ``ray = ((u-cx)/fx, (v-cy)/fy, 1)``.
* Relative poses ``T_th = (R, t)`` map host-camera points into the target camera. Since
  ``X_t = R X_h + t = (R ray + t rho) / rho``, the projection only needs ``q = R ray + t rho``.
* Pose increments are left-multiplicative twists ``xi = (v, w)`` (translation first):
  ``T <- exp(xi) T``.
* Brightness model (paper, eq. 4): ``r = I_t[p'] - b_t - A (I_h[p] - b_h)`` with
  ``A = (t_t e^{a_t}) / (t_h e^{a_h})`` (``t`` = exposure times).
* Huber norm with threshold ``k``: ``||r||_k = r^2`` if ``|r| <= k`` else ``2k|r| - k^2``; its
  IRLS weight is ``min(1, k/|r|)``.

Every sum runs in a fixed order, so the results do not depend on the number of threads: the kernels that run on
several threads (:func:`trace_points` per point; :func:`ba_accumulate` per point, then per owner of a set of
entries of the frame sums, each adding the blocks in their sequential order) give the bits of a sequential loop.
:func:`use_threads` sets how many they use.

Modules: :mod:`~bslam.dso.builtin.kernels.basics` (sampling, Huber, pyramid, pixel selection),
:mod:`~bslam.dso.builtin.kernels.track` (tracking), :mod:`~bslam.dso.builtin.kernels.ba` (windowed bundle
adjustment), :mod:`~bslam.dso.builtin.kernels.points` (immature points' depth search and refinement); every kernel
is importable from here.
"""

from __future__ import annotations

from .ba import ba_accumulate, schur_points
from .basics import (
    BORDER,
    PATTERN,
    downsample2,
    huber_energy,
    huber_weight,
    inside,
    make_image3,
    sample1,
    sample3,
    sample_pattern,
    select_pixels,
)
from .points import refine_points, trace_points
from .track import flow_metrics, track_accumulate


def use_threads() -> int:
    """Set the number of threads of the parallel kernels for the calling thread and return it: a study worker's
    share of the cores (``OMP_NUM_THREADS``), else numba's whole pool, 1 on numba's ``workqueue`` layer
    (:func:`bslam.backend.numba_threads`, which also picks the threading layer)."""
    from bslam.backend import numba_threads

    return numba_threads()[0]


__all__ = ["PATTERN", "BORDER", "sample3", "sample1", "inside", "huber_weight", "huber_energy", "make_image3",
           "downsample2", "select_pixels", "sample_pattern", "track_accumulate", "flow_metrics", "ba_accumulate",
           "schur_points", "trace_points", "refine_points", "use_threads"]
