"""The VO as a user would have it: each pose placed in the world by the GNSS fixes received so far.

A monocular VO's track lives in its own frame and scale. Its usual ATE (:func:`bslam.eval.ate` with
``align="sim3"``) aligns the whole track to the ground truth after the fact: an oracle no user has. A user
with GNSS has, at time ``t``, the fixes received up to ``t``; the best they can do with the VO alone is the
similarity that fits the VO positions to those fixes, applied to the VO pose at ``t``.
:func:`place_vo_by_gnss` does exactly that, per VO tracking segment (a restart starts a new frame and scale,
so a segment is placed by the fixes received while it tracks), without ground truth and without any fix
received after ``t``.

Causality, precisely: fix ``j`` (received at ``t_s[j]``, position valid at ``t_valid_s[j]``) is paired with
the VO position at ``t_valid_s[j]``, linearly interpolated between the segment's poses around that time; so
it can be used from the first frame at or after both its receive time and the VO pose after
``t_valid_s[j]``. A frame's placement uses only fixes usable at its time.
"""

from __future__ import annotations

import numpy as np

from bslam.errors import InputError
from bslam.eval.metrics import fit_alignment

__all__ = ["place_vo_by_gnss", "PLACEMENT_ALIGNS"]

#: Similarity families the placement may fit (as :func:`bslam.eval.fit_alignment`); a monocular VO needs scale.
PLACEMENT_ALIGNS = ("sim3", "posyaw-scale")


def place_vo_by_gnss(t_s, T_vo_cam, has_pose, segment, fix_t_s, fix_enu, fix_t_valid_s=None, *,
                     align: str = "sim3", min_fixes: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Place every VO pose causally by the GNSS fixes received up to its time (no ground truth).

    Parameters
    ----------
    t_s : (N,) frame times [s], increasing
    T_vo_cam : (N,4,4) VO poses in the VO's frame (any scale; rows without a pose are ignored)
    has_pose : (N,) bool, frames with a VO pose
    segment : (N,) int, the VO tracking segment of each frame (a restart starts a new one)
    fix_t_s : (M,) receive time of each fix [s]
    fix_enu : (M,3) fix positions in the world (local ENU) [m]
    fix_t_valid_s : (M,) time each fix's position refers to [s] (default: ``fix_t_s``)
    align : ``"sim3"`` (7 DoF) or ``"posyaw-scale"`` (scale, yaw, translation: gravity assumed known)
    min_fixes : fixes a segment needs before its poses are placed (>= 3)

    Returns
    -------
    placed : (N,4,4) world poses; NaN where no pose or fewer than ``min_fixes`` fixes of its segment were usable
    n_fixes : (N,) int, the number of fixes the placement of each frame used (0 where not placed)
    """
    if align not in PLACEMENT_ALIGNS:
        raise InputError(f"place_vo_by_gnss: align must be one of {PLACEMENT_ALIGNS}, got {align!r}")
    if isinstance(min_fixes, bool) or not isinstance(min_fixes, (int, np.integer)) or min_fixes < 3:
        raise InputError(f"place_vo_by_gnss: min_fixes must be an integer >= 3, got {min_fixes!r}")
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    T = np.asarray(T_vo_cam, dtype=np.float64)
    has = np.asarray(has_pose, dtype=bool).reshape(-1)
    seg = np.asarray(segment).reshape(-1)
    n = len(t)
    if T.shape != (n, 4, 4) or has.shape != (n,) or seg.shape != (n,):
        raise InputError(f"place_vo_by_gnss: t_s ({n},), T_vo_cam (N,4,4), has_pose (N,) and segment (N,) must "
                         f"agree, got {T.shape}, {has.shape}, {seg.shape}")
    ft = np.asarray(fix_t_s, dtype=np.float64).reshape(-1)
    fp = np.asarray(fix_enu, dtype=np.float64)
    fv = ft if fix_t_valid_s is None else np.asarray(fix_t_valid_s, dtype=np.float64).reshape(-1)
    if fp.shape != (len(ft), 3) or fv.shape != ft.shape:
        raise InputError(f"place_vo_by_gnss: fix_t_s ({len(ft)},), fix_enu (M,3) and fix_t_valid_s (M,) must agree, "
                         f"got {fp.shape}, {fv.shape}")
    if n > 1 and np.any(np.diff(t) <= 0):
        raise InputError("place_vo_by_gnss: t_s must be strictly increasing")
    placed = np.full((n, 4, 4), np.nan)
    used = np.zeros(n, dtype=np.int64)
    ok_fix = np.all(np.isfinite(fp), axis=1) & np.isfinite(ft) & np.isfinite(fv)
    for s in np.unique(seg[has]):
        f = np.flatnonzero(has & (seg == s))
        tf, pf = t[f], T[f, :3, 3]
        inside = ok_fix & (fv >= tf[0]) & (fv <= tf[-1])
        if inside.sum() < min_fixes:
            continue
        j = np.flatnonzero(inside)
        # the VO position at each fix's valid time, between the segment's poses around it
        vo_at = np.stack([np.interp(fv[j], tf, pf[:, a]) for a in range(3)], axis=1)
        after = np.searchsorted(tf, fv[j], side="left")  # the segment's first pose at or after t_valid
        usable = np.maximum(ft[j], tf[np.minimum(after, len(tf) - 1)])
        order = np.argsort(usable, kind="stable")
        j, vo_at, usable = j[order], vo_at[order], usable[order]
        # how many fixes each frame of the segment may use; refit only where that count grows
        k_of = np.searchsorted(usable, tf, side="right")
        last_k, sim = -1, None
        for i, k in zip(f, k_of):
            if k < min_fixes:
                continue
            if k != last_k:
                try:
                    sim = fit_alignment(vo_at[:k], fp[j[:k]], align)
                except InputError:  # the VO stood still over these fixes: no scale to fit yet
                    sim = None
                last_k = k
            if sim is None:
                continue
            placed[i] = sim.apply_poses(T[i][None])[0]
            used[i] = k
    return placed, used
