"""Placing the VO's tracking segments and the GNSS fixes on the frames, once, for every filter.

Pure functions on arrays; :class:`bslam.fusion.base.FusionInputs` calls them and every filter reads
the results from there.

VO segments
-----------
A monocular VO that loses track restarts in a new frame (the camera at its new origin frame) with a
new, unknown scale. The segments are placed in the world by
:func:`bslam.dso.interface.place_segments` (the one place that does it); here each frame gets its
segment's placement ``p_world = s R p_vo + t``:

* ``segment (N,)``: the segment id of each frame, -1 where the VO has no pose,
* VO velocities are finite differences of consecutive frames **of the same segment** only
  (:func:`same_segment_step`); a boundary never makes a velocity,
* :func:`segment_starts` marks the first pose of every segment after the first, where the
  scale/yaw-aware filters re-open their VO-frame states.

GNSS on the frames
------------------
A fix belongs to the first frame with ``t_s[k] >= t_fix - 1e-6 s`` (the latest of several wins);
fixes more than ``1e-6 s`` before the first frame or after the last frame are dropped
(:func:`gnss_frame_index` counts them), never moved onto frame 0 or frame N-1.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "FIX_TIME_TOL_S",
    "segment_index",
    "segment_starts",
    "same_segment_step",
    "segment_frame_arrays",
    "vo_positions_world",
    "vo_positions_rotated",
    "vo_velocity_world",
    "gnss_frame_index",
    "check_fusion_inputs",
]

#: tolerance when matching a fix time to a frame time [s]
FIX_TIME_TOL_S = 1e-6


def segment_index(valid, segment=None) -> np.ndarray:
    """``(N,)`` int segment id per frame, -1 where ``valid`` is False (``segment`` None: one segment 0)."""
    valid = np.asarray(valid, dtype=bool)
    if segment is None:
        return np.where(valid, 0, -1).astype(np.int64)
    seg = np.asarray(segment, dtype=np.int64)
    return np.where(valid & (seg >= 0), seg, -1)


def same_segment_step(segment) -> np.ndarray:
    """``(N,)`` bool: frame ``k`` and ``k-1`` both have a pose of the same segment (False at frame 0)."""
    seg = np.asarray(segment, dtype=np.int64)
    out = np.zeros(len(seg), dtype=bool)
    out[1:] = (seg[1:] >= 0) & (seg[1:] == seg[:-1])
    return out


def segment_starts(segment) -> np.ndarray:
    """``(N,)`` bool: the first frame with a pose of each segment after the first one (a VO restart)."""
    seg = np.asarray(segment, dtype=np.int64)
    have = np.flatnonzero(seg >= 0)
    out = np.zeros(len(seg), dtype=bool)
    if len(have) > 1:
        change = seg[have[1:]] != seg[have[:-1]]
        out[have[1:][change]] = True
    return out


def segment_frame_arrays(segments, n: int):
    """Per-frame placement of the segments: ``(index (N,) int, scale (N,), R (N,3,3), t (N,3))``.

    ``segments``: :class:`bslam.dso.interface.VOSegment` list; frames outside every segment get index
    -1 and NaN placements.
    """
    idx = np.full(n, -1, dtype=np.int64)
    s = np.full(n, np.nan)
    R = np.full((n, 3, 3), np.nan)
    t = np.full((n, 3), np.nan)
    for seg in segments:
        f = seg.frames
        sim = seg.world_from_vo
        idx[f] = seg.id
        s[f] = sim.scale
        R[f] = sim.R
        t[f] = sim.t
    return idx, s, R, t


def vo_positions_world(p_vo, segments, scale: float = 1.0) -> np.ndarray:
    """VO positions placed in the world per segment, ``s R (scale p_vo) + t`` ``(N,3)``; NaN outside segments."""
    p = np.asarray(p_vo, dtype=np.float64)
    _, s, R, t = segment_frame_arrays(segments, len(p))
    return s[:, None] * np.einsum("nij,nj->ni", R, scale * p) + t


def vo_positions_rotated(p_vo, segments) -> np.ndarray:
    """VO positions in world axes per segment, ``R p_vo`` ``(N,3)`` [VO units] (no translation, no scale).

    What the scale/yaw-aware filters consume: within a segment the differences are the VO motion in
    world axes (up to the heading correction they estimate); across segments the values are unrelated.
    """
    p = np.asarray(p_vo, dtype=np.float64)
    _, _, R, _ = segment_frame_arrays(segments, len(p))
    return np.einsum("nij,nj->ni", R, p)


def vo_velocity_world(p_vo, segments, fps: float, first: str = "zero") -> np.ndarray:
    """VO velocity ``(N,3)`` [VO units/s] in world axes: ``R (p_vo[k] - p_vo[k-1]) fps`` within a segment.

    NaN where frame ``k`` or ``k-1`` has no pose or they belong to different segments. ``first="zero"``
    gives velocity 0 at frame 0 when the VO has a pose there (the paper's start; never where it has none),
    ``"skip"`` leaves it NaN.
    """
    p = np.asarray(p_vo, dtype=np.float64)
    n = len(p)
    idx, _, R, _ = segment_frame_arrays(segments, n)
    v = np.full((n, 3), np.nan)
    ok = same_segment_step(idx)
    d = np.zeros((n, 3))
    d[1:] = (p[1:] - p[:-1]) * fps
    v[ok] = np.einsum("nij,nj->ni", R[ok], d[ok])
    if first == "zero" and n and idx[0] >= 0:
        v[0] = 0.0
    return v


def gnss_frame_index(t_s, fix_t_s, tol_s: float = FIX_TIME_TOL_S) -> tuple[np.ndarray, dict]:
    """``(N,)`` int index of the fix used at each frame (-1: none) and the counts of dropped fixes.

    A fix belongs to the first frame with ``t_s[k] >= t_fix - tol_s``; several fixes on one frame: the
    latest wins (``"superseded"`` counts the others). Fixes before ``t_s[0] - tol_s`` (``"before"``)
    or after ``t_s[-1] + tol_s`` (``"after"``) are dropped.
    """
    t = np.asarray(t_s, dtype=np.float64)
    tf = np.asarray(fix_t_s, dtype=np.float64)
    n = len(t)
    out = np.full(n, -1, dtype=np.int64)
    counts = {"before": 0, "after": 0, "superseded": 0, "used": 0}
    if len(tf) == 0 or n == 0:
        return out, counts
    before = tf < t[0] - tol_s
    after = tf > t[-1] + tol_s
    k = np.searchsorted(t, tf - tol_s, side="left")
    ok = ~before & ~after & (k < n)
    out[k[ok]] = np.flatnonzero(ok)  # later fixes overwrite earlier ones
    counts["before"] = int(before.sum())
    counts["after"] = int(after.sum())
    counts["used"] = int(np.sum(out >= 0))
    counts["superseded"] = int(ok.sum()) - counts["used"]
    return out, counts


def check_fusion_inputs(inputs, cases, *, vo_min_coverage: float = 0.5, max_gnss_sigmas: float = 10.0,
                        min_gnss_offset_m: float = 2.0, gnss_source: str = "GNSS fixes",
                        vo_source: str = "VO result") -> list[str]:
    """Checks of the inputs of a set of fusion cases; returns warning lines, raises for what cannot work.

    * GNSS fixes outside the frame span are dropped (a warning gives the counts),
    * a case that uses GNSS but gets no GNSS update at all: :class:`~bslam.errors.InputError` naming
      ``gnss_source`` and both time spans,
    * VO with a pose on less than ``vo_min_coverage`` of the frames, for cases that use VO: a warning
      naming ``vo_source``,
    * GNSS whose median horizontal distance to the ground truth exceeds ``max_gnss_sigmas`` times its
      median reported horizontal sigma and ``min_gnss_offset_m`` (room for an antenna lever arm; a wrong
      file or origin): :class:`~bslam.errors.InputError`.
    """
    from bslam.errors import InputError

    warnings = []
    g = inputs.gnss
    uses_gps = [c for c in cases if c.gps != "none"]
    uses_vo = [c for c in cases if c.vo != "none"]
    if g is not None and len(g):
        d = inputs.gnss_dropped
        if d["before"] or d["after"]:
            warnings.append(f"{gnss_source}: {d['before']} fix(es) before the first frame and {d['after']} after the "
                            f"last frame dropped (frames {inputs.t_s[0]:.3f}..{inputs.t_s[-1]:.3f} s)")
    for c in uses_gps:
        if g is None or not np.any(inputs.gps_update_index(c.gps_period_frames, c.gps_phase_frames) >= 0):
            span = f"fixes {g.t_s[0]:.3f}..{g.t_s[-1]:.3f} s" if g is not None and len(g) else "no fixes"
            raise InputError(f"{gnss_source}: case {c.name!r} gets no GNSS update at all ({span}; frames "
                             f"{inputs.t_s[0]:.3f}..{inputs.t_s[-1]:.3f} s, GPS every {c.gps_period_frames} frame(s))")
    if uses_vo and inputs.has_vo:
        cov = float(np.mean(inputs.vo_valid))
        if cov < vo_min_coverage:
            warnings.append(f"{vo_source}: the VO has a pose on only {100 * cov:.0f}% of the frames (below "
                            f"{100 * vo_min_coverage:.0f}%; cases {', '.join(c.name for c in uses_vo)})")
    if g is not None and len(g) and inputs.gt is not None:
        idx = inputs.gnss_frame_index()
        have = idx >= 0
        if have.any():
            dist = np.linalg.norm(g.enu[idx[have], :2] - inputs.gt_positions[have, :2], axis=1)
            sig = np.sqrt(np.maximum(0.5 * (g.cov[idx[have], 0, 0] + g.cov[idx[have], 1, 1]), 1e-12))
            med, msig = float(np.median(dist)), float(np.median(sig))
            if med > max(max_gnss_sigmas * msig, min_gnss_offset_m):
                raise InputError(f"{gnss_source}: the fixes lie a median {med:.3g} m from the ground truth, more than "
                                 f"{max_gnss_sigmas:g} times their median sigma {msig:.3g} m - a wrong file or origin?")
    return warnings
