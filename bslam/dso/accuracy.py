"""How accurate a VO result is against ground truth: the figures ``bslam vo`` prints and ``benchmarks/vo.py``
tabulates (one definition)."""

from __future__ import annotations

import numpy as np

__all__ = ["vo_accuracy", "describe_accuracy"]


def vo_accuracy(res, gt_T, mask=None) -> dict:
    """Tracking and accuracy figures of a VO result ``res`` (:class:`~bslam.dso.VOResult`) against ground truth
    ``gt_T`` (N,4,4) ``T_world_cam`` at its frames; ``mask`` (N,) bool restricts them to those frames (``frames``
    and ``tracked`` then count the mask's frames: e.g. upstream DSO's keyframes).

    Every frame with a pose the VO vouches for counts (TRACKED and INTERPOLATED; not DOUBTFUL). Each tracking
    segment is Sim(3)-aligned on its own (Umeyama). Returns ``frames``, ``tracked`` [%], ``segments``, ``posed``
    (frames counted), ``ate_m`` (RMSE of the aligned positions [m]), ``length_m`` (the ground truth's path over
    those frames), ``ate_pct`` (ATE over that length [%]), ``max_err_m`` (the largest error of a TRACKED frame
    [m]) and ``drift_pct`` (the Sim(3) scale of the largest segment's last third over its first third, minus 1
    [%]; NaN under 30 frames); NaN figures where fewer than 3 frames count."""
    from bslam.dso.interface import FrameStatus
    from bslam.geometry import umeyama

    m = np.isfinite(res.T_vo_cam[:, :3, 3]).all(axis=1)  # every frame with a pose the VO vouches for:
    doubtful = FrameStatus.__members__.get("DOUBTFUL")  # (a VO with that status says not to use those)
    if doubtful is not None:
        m = m & (res.status != doubtful)
    sel = np.ones(len(res.t_s), bool) if mask is None else np.asarray(mask, bool)
    m = m & sel
    # frames and tracked share are those of the frames asked for (all, or the mask's)
    out = {"frames": int(sel.sum()), "tracked": 100.0 * float(np.mean(res.tracked[sel])) if sel.any() else float("nan"),
           "segments": 0,
           "ate_m": float("nan"), "ate_pct": float("nan"), "drift_pct": float("nan"), "max_err_m": float("nan"),
           "posed": int(m.sum())}
    if m.sum() < 3:
        return out
    segs = sorted(set(res.segment[m].tolist()))
    out["segments"] = len(segs)
    err2, tracked = [], []
    for sg in segs:
        ms = m & (res.segment == sg)
        if ms.sum() < 3:
            continue
        p, g = res.T_vo_cam[ms, :3, 3], gt_T[ms, :3, 3]
        sim = umeyama(p, g, with_scale=True)
        err2.append(np.sum((sim.apply_points(p) - g) ** 2, axis=1))
        tracked.append(res.tracked[ms])
    if not err2:
        return out
    e = np.concatenate(err2)
    et = e[np.concatenate(tracked)]
    gp = gt_T[m, :3, 3]
    length = float(np.sum(np.linalg.norm(np.diff(gp, axis=0), axis=1)))
    out["ate_m"] = float(np.sqrt(np.mean(e)))
    out["ate_pct"] = 100.0 * out["ate_m"] / max(length, 1e-9)
    out["length_m"] = length
    out["max_err_m"] = float(np.sqrt(et.max())) if len(et) else float("nan")
    # scale drift within the largest segment
    sg = max(segs, key=lambda s_: int(np.sum(m & (res.segment == s_))))
    idx = np.nonzero(m & (res.segment == sg))[0]
    if len(idx) >= 30:
        k = len(idx) // 3
        s0 = umeyama(res.T_vo_cam[idx[:k], :3, 3], gt_T[idx[:k], :3, 3]).scale
        s1 = umeyama(res.T_vo_cam[idx[-k:], :3, 3], gt_T[idx[-k:], :3, 3]).scale
        out["drift_pct"] = 100.0 * (s1 / s0 - 1.0)
    return out


def describe_accuracy(m: dict) -> str:
    """One line of :func:`vo_accuracy`'s figures (what ``bslam vo`` prints for a folder with ground truth)."""
    if not np.isfinite(m["ate_m"]):
        return f"accuracy: fewer than 3 frames with a pose to compare with the ground truth ({m['posed']})"
    return (f"accuracy against the folder's ground truth (each segment Sim(3)-aligned, DOUBTFUL frames left out): "
            f"ATE RMSE {m['ate_m']:.4f} m = {m['ate_pct']:.3f} % of its {m['length_m']:.1f} m path, max "
            f"{m['max_err_m']:.4f} m over {m['posed']} frames, {m['segments']} segment(s)")
