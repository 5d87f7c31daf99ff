"""Is a VO's first map wrong? Its scale against the true motion in the first seconds of each segment.

A monocular VO's scale is arbitrary, but on a right map it is constant to a few per cent over a few
seconds (scale drift is slow). A wrong first map - depths that fit the first frames but not the
scene - shows as a scale that the later optimisation keeps pulling towards the scene's: upstream DSO
on denoised 4-spp frames of city_loop's right turn (issue 29) starts with 0.112 VO units per metre and
ends at 0.026 3.2 s later, with no reset and a 2.15 m ATE; on the same poses' 16-spp frames it resets
and tracks at millimetres. No residual of the VO's own says so; the true motion does.

:func:`check_first_map` measures the *local scale* (VO displacement over true displacement) of
consecutive stretches of the first ``window_s`` seconds of each tracking segment and marks every pose
of a segment whose local scales differ by more than ``factor`` (max over min) as DOUBTFUL (not used:
fusion sees no VO there, ``vo.tum`` leaves them out), recording why in ``meta['first_map']``. It needs
the true motion (the sequence's ground truth); without it the check says it was not made.
"""

from __future__ import annotations

import numpy as np

from bslam.dso.interface import FrameStatus, VOResult
from bslam.errors import InputError
from bslam.trajectory import Trajectory

__all__ = ["FIRST_MAP_FACTOR", "FIRST_MAP_WINDOW_S", "local_scales", "check_first_map", "oracle_uses"]

#: local scales of the first seconds further apart than this (max/min): a wrong map. Measured on upstream DSO
#: in the camera_effects study (108 runs, 110 frames, 320x240): the 99 runs with ATE <= 32 mm had ratios
#: <= 1.03, the 9 with ATE 0.35-0.88 m had 1.19-2.00; the built-in VO's 108 runs stayed <= 1.10.
FIRST_MAP_FACTOR = 1.15
FIRST_MAP_WINDOW_S = 5.0  #: the first seconds of a segment that are judged [s]
_STRETCHES = 4  # the window is cut into this many stretches of equal true path length
_MIN_CHORD_M = 0.05  # a stretch whose true displacement is shorter says nothing about scale [m]


def _true_positions(ground_truth: Trajectory, t_s: np.ndarray) -> np.ndarray:
    """(N,3) true camera positions at ``t_s`` (linear in time; NaN outside the ground truth's span)."""
    gt_t = np.asarray(ground_truth.t_s, dtype=np.float64)
    gt_p = np.asarray(ground_truth.T_world_cam, dtype=np.float64)[:, :3, 3]
    p = np.column_stack([np.interp(t_s, gt_t, gt_p[:, i]) for i in range(3)])
    p[(t_s < gt_t[0] - 1e-9) | (t_s > gt_t[-1] + 1e-9)] = np.nan
    return p


def local_scales(p_vo: np.ndarray, p_true: np.ndarray, stretches: int = _STRETCHES,
                 min_chord_m: float = _MIN_CHORD_M) -> tuple[np.ndarray, np.ndarray]:
    """Local scale of consecutive stretches of a track: ``|p_vo[j] - p_vo[i]| / |p_true[j] - p_true[i]|``.

    Parameters
    ----------
    p_vo : (M,3) VO positions [VO units]; p_true : (M,3) true positions of the same frames [m]
    stretches : the track is cut into this many stretches of equal true path length (at poses)
    min_chord_m : stretches whose true displacement is shorter are left out (no scale information) [m]

    Returns
    -------
    ``(scales, bounds)``: (S,) VO units per metre of the stretches kept, and (S,2) their first and
    last index into the track.
    """
    p_vo = np.asarray(p_vo, dtype=np.float64)
    p_true = np.asarray(p_true, dtype=np.float64)
    if p_vo.shape != p_true.shape or p_vo.ndim != 2 or p_vo.shape[1] != 3:
        raise InputError(f"local_scales: positions of shape {p_vo.shape} and {p_true.shape}, need equal (M,3)")
    if len(p_vo) < 2:
        return np.zeros(0), np.zeros((0, 2), dtype=np.int64)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p_true, axis=0), axis=1))]
    cuts = np.searchsorted(arc, np.linspace(0.0, arc[-1], stretches + 1))
    cuts[-1] = len(arc) - 1
    scales, bounds = [], []
    for i, j in zip(cuts[:-1], cuts[1:]):
        if j <= i:
            continue
        chord = float(np.linalg.norm(p_true[j] - p_true[i]))
        if chord < min_chord_m:
            continue
        scales.append(float(np.linalg.norm(p_vo[j] - p_vo[i])) / chord)
        bounds.append((int(i), int(j)))
    return np.array(scales), np.array(bounds, dtype=np.int64).reshape(-1, 2)


def check_first_map(result: VOResult, ground_truth: Trajectory | None, factor: float = FIRST_MAP_FACTOR,
                    window_s: float = FIRST_MAP_WINDOW_S) -> VOResult:
    """Mark the poses of every tracking segment whose first map is wrong as DOUBTFUL.

    Per segment, the poses of its first ``window_s`` seconds are cut into stretches of equal true path
    length (:func:`local_scales`); with ``s_j`` their local scales [VO units/m], the first map is wrong when

        ``max_j s_j / min_j s_j > factor``

    (a right map keeps one scale to a few per cent over seconds; a wrong one is corrected, and its scale
    moves, as the scene comes into view). Every pose of that segment (TRACKED or INTERPOLATED) becomes
    DOUBTFUL. A segment with fewer than two stretches of >= 5 cm true displacement, or no ground truth
    at all, is not judged, and ``meta['first_map']`` says so.

    Parameters
    ----------
    result : the VO result (poses in its VO frame)
    ground_truth : true camera poses (any times; interpolated to the frames), or ``None``
    factor : bound on max/min of the local scales (> 1); 0 turns the check off
    window_s : seconds from a segment's first pose that are judged [s]

    Returns
    -------
    A new :class:`VOResult`; ``meta['first_map']`` holds, per segment, the local scales, their ratio
    and the verdict (``wrong``, ``right`` or ``not judged``).
    """
    if factor == 0:
        return result
    if not (factor > 1.0 and np.isfinite(factor)):
        raise InputError(f"check_first_map: factor must be > 1 (0: no check), got {factor!r}")
    if not (window_s > 0 and np.isfinite(window_s)):
        raise InputError(f"check_first_map: window_s must be > 0 s, got {window_s!r}")
    meta = dict(result.meta)
    check = {"check": f"local scale (VO over true displacement) of {_STRETCHES} stretches of the first "
                      f"{window_s:g} s of each segment differs by more than x{factor:g}",
             "factor": float(factor), "window_s": float(window_s), "segments": []}
    if ground_truth is None or len(ground_truth.t_s) < 2:
        check["note"] = "not checked: the sequence has no ground truth"
        meta["first_map"] = check
        return VOResult(result.t_s, result.T_vo_cam, result.status, result.is_keyframe, dict(result.points_vo),
                        result.segment, dict(result.timings), result.backend, meta)
    status = result.status.copy()
    p_true_all = _true_positions(ground_truth, result.t_s)
    for seg in np.unique(result.segment[result.has_pose]):
        idx = np.flatnonzero(result.has_pose & (result.segment == seg))
        idx = idx[result.t_s[idx] <= result.t_s[idx[0]] + window_s]
        idx = idx[np.isfinite(p_true_all[idx]).all(axis=1)]
        row = {"segment": int(seg), "first_frame": int(idx[0]) if len(idx) else None}
        scales, bounds = local_scales(result.T_vo_cam[idx, :3, 3], p_true_all[idx])
        if len(scales) < 2 or not np.all(scales > 0):
            row["verdict"] = "not judged (too little true motion in the window)"
        else:
            ratio = float(scales.max() / scales.min())
            row.update({"local_scales": [round(float(s), 6) for s in scales],
                        "stretches": [[int(idx[i]), int(idx[j])] for i, j in bounds], "ratio": round(ratio, 4)})
            row["verdict"] = "wrong" if ratio > factor else "right"
            if ratio > factor:
                whole = result.has_pose & (result.segment == seg)
                row["frames_doubtful"] = int(whole.sum())
                status[whole] = FrameStatus.DOUBTFUL
        check["segments"].append(row)
    wrong = [r for r in check["segments"] if r["verdict"] == "wrong"]
    if wrong:
        notes = list(meta.get("notes", []))
        for r in wrong:
            notes.append(f"wrong first map in segment {r['segment']} (from frame {r['first_frame']}): its scale "
                         f"moved x{r['ratio']:.2f} within {window_s:g} s ({r['local_scales'][0]:.4g} -> "
                         f"{r['local_scales'][-1]:.4g} VO units/m); its {r['frames_doubtful']} poses are DOUBTFUL")
        meta["notes"] = notes
    meta["first_map"] = check
    return VOResult(result.t_s, result.T_vo_cam, status, result.is_keyframe, dict(result.points_vo),
                    result.segment, dict(result.timings), result.backend, meta)


def oracle_uses(result: VOResult) -> list[str]:
    """What ground truth ``result`` used to choose its frames: the segments :func:`check_first_map` left out.

    A segment judged right is kept as the VO gave it (the check changed nothing there); one judged wrong is
    left out because of the ground truth, which a real system does not have, so every fusion result using
    this VO is labelled oracle (:attr:`bslam.fusion.FusionInputs.vo_oracle`).
    """
    wrong = [r["segment"] for r in (result.meta.get("first_map") or {}).get("segments", [])
             if r.get("verdict") == "wrong"]
    if not wrong:
        return []
    return [f"VO segment(s) {wrong} left out as a wrong first map, judged against the ground truth (first-map check)"]
