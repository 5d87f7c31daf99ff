"""Placing the VO's tracking segments and the GNSS fixes on the frames, once, for every filter.

Pure functions on arrays; :class:`bslam.fusion.base.FusionInputs` calls them and every filter reads
the results from there. The VO-frame filters (aware EKF, nonlinear EKF/UKF, particle filter, pose graph)
take plain arrays made here too (:func:`fusion_arrays`, checked by :func:`check_filter_arrays`).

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

import math
from dataclasses import replace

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
    "ORIENTATION0",
    "R_WORLD_CAM_LEVEL",
    "FIT_OUTLIER_PROB",
    "FIT_PREFIX_GROWTH",
    "FIT_EXACT_PREFIXES",
    "robust_vo_gnss_fit",
    "initial_vo_orientation",
    "with_initial_orientation",
    "check_filter_arrays",
    "check_single_run_arrays",
    "vo_velocity_from_positions",
    "fusion_arrays",
    "widen_heading_prior",
    "velocity_model_inputs",
]

#: How the VO-frame filters get the first VO segment's orientation in the world: ``"gnss"`` (the
#: default; no ground truth at all: a level camera, heading from the first VO+GNSS alignment, see
#: :func:`initial_vo_orientation`) or ``"first_pose"`` (the first ground-truth pose; labelled ``oracle``)
ORIENTATION0 = ("first_pose", "gnss")

#: ``R_world_cam`` of a level CV camera (x right, y down, z forward) looking along world +x
R_WORLD_CAM_LEVEL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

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


#: gate of the first VO+GNSS fit (:func:`robust_vo_gnss_fit`): a white fix's horizontal error is inside it with this
#: probability (``sigma_h sqrt(-2 ln(1 - p))``: 3.72 sigma_h, chi-square with 2 degrees of freedom)
FIT_OUTLIER_PROB = 0.999

#: growth of the prefixes the first VO+GNSS fit tries (:func:`initial_vo_orientation`), as a fraction of their fixes,
#: after the first :data:`FIT_EXACT_PREFIXES`, which grow by one fix
FIT_PREFIX_GROWTH = 0.02
FIT_EXACT_PREFIXES = 64


def robust_vo_gnss_fit(src, dst, gate_m: float, max_iter: int = 20):
    """Position + yaw + scale fit ``dst ≈ s R src + t`` (:func:`bslam.geometry.umeyama`, ``yaw_only``) without the
    points off it: ``(Similarity, keep (M,) bool)``, or None where fewer than 3 points stay or the fit is degenerate.

    Parameters
    ----------
    src : (M,3) level-rotated VO positions [VO units]; dst : (M,3) their GNSS fixes [m]
    gate_m : a point whose horizontal residual ``|(dst - s R src - t)_xy|`` exceeds it is left out [m]
    max_iter : fits at most (the kept set is refitted until it no longer changes)

    Starts from every point and refits on the points inside the gate until the set is stable; a point left out
    comes back when a later fit puts it inside. The returned fit is the one over the returned ``keep``.
    """
    from bslam import geometry as geo
    from bslam.errors import InputError

    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    keep = np.ones(len(src), dtype=bool)
    for it in range(int(max_iter)):
        if keep.sum() < 3:
            return None
        try:
            sim = geo.umeyama(src[keep], dst[keep], with_scale=True, yaw_only=True)
        except InputError:  # the kept VO positions coincide (no motion) or the scale is not positive
            return None
        r = np.linalg.norm((dst - sim.apply_points(src))[:, :2], axis=1)
        new = r <= gate_m
        if np.array_equal(new, keep):
            break
        if it == int(max_iter) - 1:
            break  # no stable set: the last fit, with the points it was fitted on
        keep = new
    return sim, keep


def initial_vo_orientation(inputs, min_dist_m: float = 20.0) -> tuple[np.ndarray, dict]:
    """Orientation ``R_world_vo (3,3)`` of the first VO segment's frame from VO and GNSS alone (no ground truth).

    The VO frame is its first camera's frame; the camera is taken as level (its tilt is what a mounting
    calibration gives; the scale/rotation-aware filters refine the rest). The heading, in this order of
    preference (``info["heading_source"]``):

    * ``"vo+gnss"``: the first VO+GNSS alignment, a position + yaw + scale fit (Umeyama) of the
      level-rotated VO positions to the fixes of the segment's first frames, until the fixes the fit keeps
      span ``min_dist_m`` metres (horizontal); ``info["sigma_heading_deg"]`` is None (the filters' own prior
      std of the heading applies); the fit's scale is ``info["vo_units_per_m"]``, with the std of its log
      ``info["sigma_log_scale"] = max(0.05, 3 sigma_h / span)`` (None for the sources below without a fit),
    * ``"vo+gnss (short)"``: the first segment's kept fixes never span ``min_dist_m`` (a VO that loses track
      early) but span at least 3 fix sigmas: the same fit over all of its frames, with a prior heading
      std ``degrees(atan(3 sigma_h / span))`` (at least 10 deg),
    * ``"gnss motion"``: the heading of the first GNSS motion over ``min_dist_m`` (from the first VO
      frame on, whatever the VO does), the camera looking along the direction of travel (a forward
      vehicle camera), prior std 30 deg,
    * ``"none"``: the GNSS never moves 3 fix sigmas: heading along world +x with prior std 180 deg
      (the heading is unobservable then; the filters run on GNSS until it is).

    The fit is robust (:func:`robust_vo_gnss_fit`): a fix farther from the fitted VO track than the
    :data:`FIT_OUTLIER_PROB` gate of a white fix's horizontal error (``sigma_h sqrt(-2 ln(1 - p))``, 3.7 sigma)
    is left out and the fit repeated, and the span is that of the fixes kept (``info["n_outliers"]`` of the
    stretch's ``info["n_fixes"]`` left out); the prefixes tried grow by one fix (the first
    :data:`FIT_EXACT_PREFIXES`), then by :data:`FIT_PREFIX_GROWTH` of their fixes.
    ``info["first_fix_outlier"]`` says whether the fix of the stretch's first frame (``info["frames"][0]``) was
    left out, ``info["first_fit_enu"]`` is the fitted VO track's position there [m] (False and None without a fit).
    A multipath fix tens of metres off no longer ends the stretch, nor pulls the heading and scale: with fixes
    every frame at 2 m and 5 % outliers of 8 times that (the gnss_receivers study, seeds 2-4), one outlier used
    to reach the 20 m after 0.07-2.4 m driven, and the fit over that gave the filters headings 12-175 deg off
    (stated to 10 deg) and scales 0.002-1.3 times the truth (stated to 0.19-0.3 in log-scale).

    Each looks ahead over at most that first stretch of GNSS and VO (a real system starts its filter
    there). Raises :class:`~bslam.errors.FusionError` only without VO poses or GNSS fixes.
    """
    from bslam.errors import FusionError

    if not (inputs.has_vo and inputs.vo_valid.any()) or inputs.gnss is None or len(inputs.gnss) == 0:
        raise FusionError("initial VO orientation: needs VO poses and GNSS fixes (or orientation0='first_pose')")
    seg = np.asarray(inputs.vo_segment)
    k_first = int(np.flatnonzero(seg >= 0)[0])
    frames0 = np.flatnonzero(seg == seg[k_first])  # the first segment in time
    gidx = inputs.gnss_frame_index()
    have = np.flatnonzero(gidx >= 0)
    if len(have) == 0:
        raise FusionError("initial VO orientation: no GNSS fix falls on the frames (or orientation0='first_pose')")
    cov = inputs.gnss.cov[gidx[have]]
    sigma_h = float(np.median(np.sqrt(np.maximum(0.5 * (cov[:, 0, 0] + cov[:, 1, 1]), 1e-12))))
    min_span = 3.0 * sigma_h

    scale = {}
    first = {}  # the fit at the stretch's first frame: its fix left out? the fitted position there
    n_out = [0]
    gate = sigma_h * math.sqrt(-2.0 * math.log(1.0 - FIT_OUTLIER_PROB))  # horizontal residual gate [m]
    src_all = inputs.vo_positions() @ R_WORLD_CAM_LEVEL.T
    enu = inputs.gnss.enu

    def fit(use):
        """The robust fit over frames ``use``: ``(R_world_vo0, inlier span [m])``, or None below 3 inliers."""
        got = robust_vo_gnss_fit(src_all[use], enu[gidx[use]], gate)
        if got is None:
            return None
        sim, keep = got
        g = enu[gidx[use[keep]], :2]
        sp = float(np.max(np.linalg.norm(g - g[0], axis=1)))
        if sim.scale > 0 and sp > 0:  # the same fit's scale: metres per VO unit
            scale.update(vo_units_per_m=1.0 / float(sim.scale), sigma_log_scale=max(0.05, 3.0 * sigma_h / sp))
        n_out[0] = int(np.sum(~keep))
        first.update(first_fix_outlier=not bool(keep[0]),
                     first_fit_enu=[float(v) for v in sim.apply_points(src_all[use[0]])])
        return sim.R @ R_WORLD_CAM_LEVEL, sp

    f = frames0[gidx[frames0] >= 0]
    sigma = None
    got = None
    if len(f) >= 3:
        # a fit's kept fixes span at most the box around all fixes so far: prefixes are fitted from the first whose
        # box reaches the distance on, each one FIT_PREFIX_GROWTH longer than the last (at least one fix): the stretch
        # ends at most that fraction of its fixes after the first prefix whose kept fixes span the distance, and a
        # long segment that never spans it costs O(log N) fits, not N
        g2 = enu[gidx[f], :2]
        box = np.hypot(*(np.maximum.accumulate(g2, axis=0) - np.minimum.accumulate(g2, axis=0)).T)
        cand = np.flatnonzero(box >= min_dist_m)
        j = j0 = max(int(cand[0]), 2) if len(cand) else len(f)
        while j < len(f):
            res = fit(f[: j + 1])
            if res is not None and res[1] >= min_dist_m:
                use, got, source = f[: j + 1], res, "vo+gnss"
                break
            # one fix at a time for the first FIT_EXACT_PREFIXES (where a clean stretch reaches the distance: the
            # same stretch as a plain fit's), then geometric
            j += 1 if j - j0 < FIT_EXACT_PREFIXES else max(1, int(FIT_PREFIX_GROWTH * (j + 1)))
        if got is None:
            res = fit(f)
            if res is not None and res[1] >= min_span:
                use, got, source = f, res, "vo+gnss (short)"
                sigma = max(10.0, float(np.degrees(np.arctan2(3.0 * sigma_h, res[1]))))
    if got is not None:
        R0 = got[0]
    else:  # the first segment is too short for a fit: the first GNSS motion from its first frame on
        g_after = have[have >= k_first]
        if len(g_after) == 0:
            g_after = have
        e = inputs.gnss.enu[gidx[g_after], :2]
        d = np.linalg.norm(e - e[0], axis=1)
        far = np.flatnonzero(d >= min_dist_m)
        j = int(far[0]) if len(far) else int(np.argmax(d))
        if d[j] >= min_span:
            yaw = float(np.arctan2(*(e[j] - e[0])[::-1]))
            source, sigma = "gnss motion", 30.0
        else:
            yaw, source, sigma = 0.0, "none", 180.0
        use = g_after[: j + 1]
        c, sn = np.cos(yaw), np.sin(yaw)
        R0 = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]]) @ R_WORLD_CAM_LEVEL
    if got is None:
        scale.clear()
        first.clear()
        n_out[0] = 0
    return R0, {"frames": [int(use[0]), int(use[-1])], "n_fixes": int(len(use)), "n_outliers": n_out[0],
                "first_fix_outlier": first.get("first_fix_outlier", False), "first_fit_enu": first.get("first_fit_enu"),
                "heading_deg": float(np.degrees(np.arctan2(R0[1, 2], R0[0, 2]))), "heading_source": source,
                "sigma_heading_deg": sigma, "vo_units_per_m": scale.get("vo_units_per_m"),
                "sigma_log_scale": scale.get("sigma_log_scale")}


def with_initial_orientation(inputs, mode: str = "gnss", min_dist_m: float = 20.0):
    """``inputs`` whose first VO segment is placed with :func:`initial_vo_orientation` (``mode="gnss"``)
    or unchanged (``"first_pose"``: the first ground-truth pose); returns ``(inputs, info)``."""
    from bslam import geometry as geo
    from bslam.errors import ConfigError

    if mode not in ORIENTATION0:
        raise ConfigError(f"orientation0 must be one of {ORIENTATION0}, got {mode!r}")
    if mode == "first_pose":
        return inputs, {"orientation0": "first_pose"}
    R0, info = initial_vo_orientation(inputs, min_dist_m)
    # position: the first fix used (the filters take their position from the GNSS; this only fixes the gauge)
    p0 = inputs.gnss.enu[inputs.gnss_frame_index()[info["frames"][0]]]
    info["orientation0"] = "gnss"
    return inputs.replace(T_world_cam0=geo.make_pose(R0, p0)), info


# ----------------------------------------------------------------------------- arrays for the VO-frame filters


def check_filter_arrays(t_s, vo_pos, gnss_pos, gnss_cov):
    """Check and broadcast the array inputs of the VO-frame filters (:func:`bslam.fusion.aware_filter.run_aware_ekf`).

    Parameters
    ----------
    t_s : (N,) frame times [s], N >= 2, finite, strictly increasing
    vo_pos : (N,3) or (B,N,3) VO positions [VO units], NaN rows: no pose
    gnss_pos : (N,3) or (B,N,3) GNSS fixes [m], NaN rows: no fix
    gnss_cov : scalar std [m], (N,3,3) or (B,N,3,3) fix covariances [m^2]

    Returns
    -------
    t (N,), vo (B,N,3), g (B,N,3), c (B,N,3,3) (float64, broadcast views), has_fix (B,N) bool, batched (bool:
    a batch axis was given). Raises :class:`~bslam.errors.InputError` naming the argument at fault.
    """
    from bslam.errors import InputError

    t = np.asarray(t_s, dtype=np.float64)
    if t.ndim != 1 or len(t) < 2:
        raise InputError(f"t_s: expected (N,) with N >= 2, got shape {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError("t_s: times must be finite and strictly increasing")
    n = len(t)
    vo = np.asarray(vo_pos, dtype=np.float64)
    batched = vo.ndim == 3
    vo = vo if batched else vo[None]
    if vo.shape[1:] != (n, 3):
        raise InputError(f"vo_pos: expected (N,3) or (B,N,3) with N={n}, got {np.shape(vo_pos)}")
    g = np.asarray(gnss_pos, dtype=np.float64)
    g = g if g.ndim == 3 else g[None]
    if g.shape[1:] != (n, 3):
        raise InputError(f"gnss_pos: expected (N,3) or (B,N,3) with N={n} (NaN rows: no fix), got {np.shape(gnss_pos)}")
    B = max(vo.shape[0], g.shape[0])
    if vo.shape[0] not in (1, B) or g.shape[0] not in (1, B):
        raise InputError(f"vo_pos and gnss_pos batch sizes differ: {vo.shape[0]} vs {g.shape[0]}")
    vo = np.broadcast_to(vo, (B, n, 3))
    g = np.broadcast_to(g, (B, n, 3))
    c = np.asarray(gnss_cov, dtype=np.float64)
    if c.ndim == 0:
        c = np.broadcast_to(np.eye(3) * float(c) ** 2, (B, n, 3, 3))  # a scalar is a std [m]
    elif c.shape in ((n, 3, 3), (B, n, 3, 3)):
        c = np.broadcast_to(c, (B, n, 3, 3))
    else:
        raise InputError(f"gnss_cov: expected a scalar std, (N,3,3) or (B,N,3,3), got {c.shape}")
    has_fix = np.all(np.isfinite(g), axis=-1)
    if not np.all(np.isfinite(c[has_fix])):
        raise InputError("gnss_cov: covariance of a fix is not finite")
    return t, vo, g, c, has_fix, batched or np.asarray(gnss_pos).ndim == 3


def check_single_run_arrays(t_s, vo_pos, gnss_pos, gnss_cov):
    """The input checks of :func:`check_filter_arrays` for filters that take one run (no batch axis).

    Returns float64 copies ``(t (N,), vo (N,3), gnss (N,3), gnss_cov (N,3,3))``; a scalar
    ``gnss_cov`` is a std [m]. Raises :class:`~bslam.errors.InputError` naming the argument at fault.
    """
    from bslam.errors import InputError

    t, vo, g, c, _, batched = check_filter_arrays(t_s, vo_pos, gnss_pos, gnss_cov)
    if batched or c.ndim != 4 or c.shape[0] != 1:
        raise InputError("vo_pos / gnss_pos / gnss_cov: this filter takes one run, not a (B,N,...) batch")
    return t, np.array(vo[0]), np.array(g[0]), np.array(c[0])


def vo_velocity_from_positions(t_s, p_vo, segment=None) -> tuple[np.ndarray, np.ndarray]:
    """VO velocities by finite differences, ``v_k = (p_k - p_{k-1}) / (t_k - t_{k-1})``.

    Parameters
    ----------
    t_s : (N,) times [s]
    p_vo : (..., N, 3) VO positions, NaN where the VO has no pose
    segment : (N,) VO segment per frame (None: one segment); no velocity across a segment boundary

    Returns
    -------
    v : (..., N, 3) [VO units/s], NaN at frame 0, where either frame is missing or at a boundary
    valid : (..., N) bool
    """
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(p_vo, dtype=np.float64)
    v = np.full(p.shape, np.nan)
    v[..., 1:, :] = np.diff(p, axis=-2) / np.diff(t)[:, None]  # v_k = (p_k - p_{k-1}) / (t_k - t_{k-1})
    if segment is not None:
        v[..., ~same_segment_step(segment), :] = np.nan
    valid = np.all(np.isfinite(v), axis=-1)
    return v, valid


def fusion_arrays(inputs, case) -> dict:
    """Plain arrays for the VO-frame filters (:func:`bslam.fusion.aware_filter.run_aware_ekf`, ...) from :class:`~bslam.fusion.base.FusionInputs` and a case.

    The first VO segment's orientation in the world (the prior ``R0`` of the rotation states) comes
    from ``case.params["orientation0"]``: ``"gnss"`` (default; no ground truth: a level camera with the
    heading of the first VO+GNSS alignment over ``orientation0_min_dist_m`` (20) metres, or, where the
    first segment is shorter, a wider heading prior, :func:`bslam.fusion.inputs.initial_vo_orientation`)
    or ``"first_pose"`` (the first ground-truth pose, as the paper places its VO; results are labelled
    ``oracle``). ``"orientation0"`` of the result says which, with the heading source and its prior std
    (``sigma_heading_deg``; None: the filter's own), applied with :func:`widen_heading_prior`.
    """
    from bslam.errors import FusionError

    if not inputs.has_vo:
        raise FusionError(f"case {case.name!r}: the aware EKF needs VO poses")
    if inputs.gnss is None:
        raise FusionError(f"case {case.name!r}: the aware EKF needs GNSS fixes")
    info = {"orientation0": "none (no VO pose)"}
    if inputs.vo_valid.any() and not (case.vo == "none" and case.params.get("orientation0") is None):
        inputs, info = with_initial_orientation(inputs, case.params.get("orientation0", "gnss"),
                                                float(case.params.get("orientation0_min_dist_m", 20.0)))
    if inputs.T_world_cam0 is None:
        raise FusionError(f"case {case.name!r}: T_world_cam0 (or gt) is needed for the prior VO orientation R0 "
                          "(or orientation0='gnss')")
    n = inputs.n_frames
    idx = inputs.gps_update_index(case.gps_period_frames, case.gps_phase_frames)
    g = np.full((n, 3), np.nan)
    c = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    have = idx >= 0
    g[have] = inputs.gnss.enu[idx[have]]
    c[have] = inputs.gnss.cov[idx[have]]
    # VO positions in world axes per segment (R_j p_vo): the filters' R0 is then the identity and their
    # rotation states correct each segment's placement; segments tell them where the VO restarted
    segs = inputs.vo_segments
    return {"t_s": np.array(inputs.t_s), "vo_pos": inputs.vo_positions_rotated(), "gnss_pos": g, "gnss_cov": c,
            "R0": np.eye(3), "segment": np.array(inputs.vo_segment),
            "R_world_vo_prior": np.array(segs[-1].world_from_vo.R) if segs else np.eye(3),
            "R_world_vo0": np.array(segs[0].world_from_vo.R) if segs else np.eye(3), "orientation0": info}


def widen_heading_prior(config, orientation0: dict, field_name: str):
    """``config`` with its heading prior std ``field_name`` [deg] raised to ``orientation0["sigma_heading_deg"]``
    (the std of a heading taken from a short VO+GNSS fit or the GNSS motion; see
    :func:`bslam.fusion.inputs.initial_vo_orientation`), unchanged when that is None or smaller."""
    sig = (orientation0 or {}).get("sigma_heading_deg")
    if sig is None or getattr(config, field_name) >= sig:
        return config
    return replace(config, **{field_name: float(sig)})


def velocity_model_inputs(inputs, case, config, sigma_gps=None):
    """Shared set-up of the VO-velocity-driven filters (nonlinear EKF/UKF, particle filter).

    Returns ``(arrays, vo_pos, config, gnss_cov)``: the :func:`fusion_arrays`, VO positions (all NaN
    when ``case.vo == "none"``), ``config`` started from ground truth when ``case.initialized``
    (fields ``p0``, ``v0``; ``sigma_dpsi0_deg`` widened by :func:`widen_heading_prior`), and the GNSS covariance
    (reported, or ``sigma_gps`` [m] when given).
    """
    a = fusion_arrays(inputs, case)
    config = widen_heading_prior(config, a["orientation0"], "sigma_dpsi0_deg")
    vo = a["vo_pos"] if case.vo == "velocity" else np.full_like(a["vo_pos"], np.nan)
    if case.initialized:
        config = replace(config, p0=tuple(inputs.gt_positions[0]), v0=tuple(inputs.gt_velocities[0]))
    cov = a["gnss_cov"] if sigma_gps is None else float(sigma_gps)
    return a, vo, config, cov
