"""Synthetic visual odometry made from ground truth by a known similarity, scale drift and noise.

Until a renderer + VO run is at hand (and to test fusion against exact truth), VO poses are made
from a ground-truth :class:`~bslam.trajectory.Trajectory` the way a monocular VO distorts it:

1. **VO frame.** A rigid frame ``T_world_vo`` (camera-to-world convention, CV axes)::

       T_world_vo = T_yaw @ T_world_cam0 @ T_offset

   ``T_world_cam0`` is the first ground-truth pose (a real DSO run starts its frame at the first
   camera, so by default the VO frame *is* the first camera frame), ``T_offset`` (4,4) a rigid
   offset of the VO frame in that camera frame (default identity), and ``T_yaw`` a rotation by
   ``yaw_deg`` about the world vertical (+Z) through the first camera centre ``c0``:
   ``T_yaw = [[Rz(yaw), c0 - Rz(yaw) c0], [0, 1]]``. A fuser that places VO with
   ``T_world_cam0`` (as the paper does) then sees a heading error of ``yaw_deg``.

2. **Scale and its drift.** The VO scale (VO units per metre) at path length ``l`` [m] is
   ``s(l) = scale * exp(scale_drift_per_m * l + W(l))`` (so ``scale_drift_per_m = 0.01`` grows the scale
   by about 1 % per metre travelled); ``W`` is a random walk of the log-scale over the distance travelled,
   ``W_k = W_{k-1} + N(0, walk_log_scale_per_sqrt_m^2 d_k)`` (``W_0 = 0``; the aware EKF's ``sigma_lam_m``
   model), zero by default. Noise-free VO positions are integrated from ground-truth increments, each scaled
   at its midpoint (the log-scale half-way between frames ``k-1`` and ``k``)::

       p_vo[0]  = s(0) R_vo_world (p_w[0] - t_world_vo)
       p_vo[k]  = p_vo[k-1] + s(l_k - d_k / 2) Q_k R_vo_world (p_w[k] - p_w[k-1]),   d_k = |p_w[k] - p_w[k-1]|

   with ``R_vo_world = R_world_vo^T``. Without drift this is exactly
   ``p_vo = scale R_vo_world (p_w - t_world_vo)``, i.e. ``p_w = R_world_vo p_vo / scale + t_world_vo``.

3. **Rotation drift** (optional): ``Q_k = Q_{k-1} exp(w_k)``, ``w_k ~ N(0, walk_rot_deg^2 I)``
   per frame (``Q_0 = I``) rotates both later increments and orientations:
   ``R_vo_cam[k] = Q_k R_vo_world R_world_cam[k]``.

4. **Noise.** Position random walk: each increment gets ``s * N(0, walk_pos_m^2 I)`` added
   (metres, per axis, per frame; accumulates like VO drift). White position noise
   ``s(l_k) * N(0, noise_pos_m^2 I)`` is added to each frame's position (not accumulated). White
   rotation noise: ``R_vo_cam[k] <- R_vo_cam[k] exp(v_k)``, ``v_k ~ N(0, noise_rot_deg^2 I)`` (rotation
   vector components in degrees, in the camera frame).

5. **Missing frames.** Frames flagged in ``invalid_frames`` get NaN poses (like a VO that is not
   initialised or lost); ``truth["valid"]`` says which frames have a pose.

All random draws come from the given ``rng`` in a fixed order (walk_pos, walk_rot, noise_pos,
noise_rot, each ``(N,3)``; then walk_log_scale ``(N,)``; each drawn only when its sigma is > 0), so the same
seed gives the same bytes (and settings without the log-scale walk the bytes they gave before it existed).
"""

from __future__ import annotations

import math

import numpy as np

from bslam import geometry as geo
from bslam.errors import InputError
from bslam.trajectory import Trajectory

__all__ = ["synthetic_vo", "synthetic_vo_result", "T_world_vo_for"]


def T_world_vo_for(gt: Trajectory, yaw_deg: float = 0.0, T_offset=None) -> np.ndarray:
    """The VO frame in the world, ``T_world_vo = T_yaw @ T_world_cam0 @ T_offset`` (see module doc)."""
    T0 = np.array(gt.T_world_cam[0])
    Toff = np.eye(4) if T_offset is None else geo.validate_poses(T_offset, "T_offset")[0]
    c0 = T0[:3, 3]
    Rz = geo.rotation_about_axis([0.0, 0.0, 1.0], math.radians(float(yaw_deg)))
    T_yaw = geo.make_pose(Rz, c0 - Rz @ c0)
    return T_yaw @ T0 @ Toff


def synthetic_vo(
    gt: Trajectory,
    *,
    scale: float = 0.5,
    yaw_deg: float = 0.0,
    T_offset=None,
    scale_drift_per_m: float = 0.0,
    noise_pos_m: float = 0.0,
    noise_rot_deg: float = 0.0,
    walk_pos_m: float = 0.0,
    walk_rot_deg: float = 0.0,
    walk_log_scale_per_sqrt_m: float = 0.0,
    invalid_frames=None,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, dict]:
    """VO poses ``T_vo_cam (N,4,4)`` made from ground truth (see the module docstring for the model).

    Parameters
    ----------
    gt : ground-truth trajectory (N poses)
    scale : VO scale at the start, VO units per metre (> 0); a VO with ``scale=0.5`` reports half-size motion
    yaw_deg : heading error of the VO frame about world +Z through the first camera [deg]
    T_offset : (4,4) rigid offset of the VO frame in the first camera frame (default identity)
    scale_drift_per_m : relative scale growth rate per metre of path, ``s(l) = scale exp(rate l)`` [1/m]
    noise_pos_m : white position noise std per axis [m] (converted to VO units by the local scale)
    noise_rot_deg : white rotation noise std per rotation-vector axis [deg]
    walk_pos_m : random-walk std per axis per frame added to the position increments [m]
    walk_rot_deg : random-walk std per axis per frame of a rotation drift ``Q_k`` [deg]
    walk_log_scale_per_sqrt_m : random walk of the log-scale per square root of the distance travelled
        [1/sqrt(m)] (the aware EKF's ``sigma_lam_m``)
    invalid_frames : optional (N,) bool mask or index array of frames without a VO pose (NaN)
    rng : numpy Generator; required when any noise/walk sigma is > 0

    Returns
    -------
    T_vo_cam : (N,4,4) camera-to-VO poses in VO units; NaN rows for invalid frames
    truth : dict with
        ``T_world_vo`` (4,4), ``scale`` (N,) local scale at each frame [VO units/m],
        ``scale0`` float, ``path_length_m`` (N,) cumulative path length, ``valid`` (N,) bool,
        ``T_vo_cam_clean`` (N,4,4) before white noise (drift and walks included),
        ``Q`` (N,3,3) rotation drift, ``params`` dict of the arguments.
    """
    if not isinstance(gt, Trajectory):
        raise InputError(f"synthetic_vo: gt must be a Trajectory, got {type(gt).__name__}")
    if not (scale > 0 and math.isfinite(scale)):
        raise InputError(f"synthetic_vo: scale must be positive and finite, got {scale!r}")
    sig = {"noise_pos_m": noise_pos_m, "noise_rot_deg": noise_rot_deg, "walk_pos_m": walk_pos_m,
           "walk_rot_deg": walk_rot_deg, "walk_log_scale_per_sqrt_m": walk_log_scale_per_sqrt_m}
    for k, v in sig.items():
        if not (v >= 0 and math.isfinite(v)):
            raise InputError(f"synthetic_vo: {k} must be >= 0 and finite, got {v!r}")
    if not math.isfinite(scale_drift_per_m) or not math.isfinite(yaw_deg):
        raise InputError("synthetic_vo: scale_drift_per_m and yaw_deg must be finite")
    if any(v > 0 for v in sig.values()) and rng is None:
        raise InputError("synthetic_vo: rng (numpy.random.Generator) is required when a noise sigma is > 0")
    n = len(gt)
    p_w = gt.positions
    R_wc = gt.rotations
    T_wv = T_world_vo_for(gt, yaw_deg, T_offset)
    R_vw = T_wv[:3, :3].T
    t_wv = T_wv[:3, 3]

    d = np.zeros(n)
    inc_w = np.zeros((n, 3))
    if n > 1:
        inc_w[1:] = np.diff(p_w, axis=0)
        d[1:] = np.linalg.norm(inc_w[1:], axis=1)
    ell = np.cumsum(d)  # l_k, path length at frame k

    walk_p = rng.normal(0.0, walk_pos_m, (n, 3)) if walk_pos_m > 0 else np.zeros((n, 3))
    walk_r = rng.normal(0.0, math.radians(walk_rot_deg), (n, 3)) if walk_rot_deg > 0 else None
    noise_p = rng.normal(0.0, noise_pos_m, (n, 3)) if noise_pos_m > 0 else None
    noise_r = rng.normal(0.0, math.radians(noise_rot_deg), (n, 3)) if noise_rot_deg > 0 else None
    W = np.zeros(n)  # log-scale random walk over distance, W_0 = 0
    if walk_log_scale_per_sqrt_m > 0:
        w = rng.standard_normal(n) * walk_log_scale_per_sqrt_m * np.sqrt(d)
        w[0] = 0.0
        W = np.cumsum(w)
    W_mid = W.copy()
    W_mid[1:] = 0.5 * (W[1:] + W[:-1])
    s_frame = scale * np.exp(scale_drift_per_m * ell + W)  # s(l_k)
    s_mid = scale * np.exp(scale_drift_per_m * (ell - 0.5 * d) + W_mid)  # s(l_k - d_k/2)

    # rotation drift Q_k = Q_{k-1} exp(w_k), Q_0 = I
    Q = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    if walk_r is not None:
        dQ = geo.rotation_from_rotvec(walk_r)
        for k in range(1, n):
            Q[k] = Q[k - 1] @ dQ[k]

    inc_vo = s_mid[:, None] * np.einsum("nij,jk,nk->ni", Q, R_vw, inc_w + walk_p)
    inc_vo[0] = s_frame[0] * (R_vw @ (p_w[0] - t_wv))
    p_vo = np.cumsum(inc_vo, axis=0)
    R_vc = Q @ (R_vw @ R_wc)
    T_clean = geo.make_pose(R_vc, p_vo)

    p_noisy = p_vo if noise_p is None else p_vo + s_frame[:, None] * noise_p
    R_noisy = R_vc if noise_r is None else R_vc @ geo.rotation_from_rotvec(noise_r)
    T_vo = geo.make_pose(R_noisy, p_noisy)

    valid = np.ones(n, dtype=bool)
    if invalid_frames is not None:
        inv = np.asarray(invalid_frames)
        if inv.dtype == bool:
            if inv.shape != (n,):
                raise InputError(f"synthetic_vo: invalid_frames mask must have shape ({n},), got {inv.shape}")
            valid &= ~inv
        else:
            idx = inv.astype(np.int64).ravel()
            if idx.size and (idx.min() < -n or idx.max() >= n):
                raise InputError(f"synthetic_vo: invalid_frames index out of range for {n} frames")
            valid[idx] = False
        T_vo[~valid] = np.nan

    truth = {
        "T_world_vo": T_wv,
        "scale": s_frame,
        "scale0": float(scale),
        "path_length_m": ell,
        "valid": valid,
        "T_vo_cam_clean": T_clean,
        "Q": Q,
        "params": {
            "scale": float(scale), "yaw_deg": float(yaw_deg), "scale_drift_per_m": float(scale_drift_per_m),
            "T_offset": (np.eye(4) if T_offset is None else np.asarray(T_offset, dtype=float)).tolist(), **sig,
        },
    }
    return T_vo, truth


def synthetic_vo_result(gt: Trajectory, **kwargs):
    """:func:`synthetic_vo` wrapped as a :class:`bslam.dso.interface.VOResult` (backend ``"synthetic"``).

    Returns ``(VOResult, truth)``; frames without a pose get status NOT_INITIALISED before the
    first valid frame and LOST after it.
    """
    from bslam.dso.interface import FrameStatus, VOResult

    T_vo, truth = synthetic_vo(gt, **kwargs)
    valid = truth["valid"]
    status = np.full(len(gt), int(FrameStatus.TRACKED), dtype=np.int8)
    first = int(np.argmax(valid)) if valid.any() else len(gt)
    status[:first] = FrameStatus.NOT_INITIALISED
    status[first:][~valid[first:]] = FrameStatus.LOST
    res = VOResult(
        t_s=gt.t_s, T_vo_cam=T_vo, status=status, is_keyframe=np.zeros(len(gt), dtype=bool),
        backend="synthetic", meta={"synthetic": truth["params"]},
    )
    return res, truth
