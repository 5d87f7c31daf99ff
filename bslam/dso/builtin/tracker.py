"""Coarse-to-fine direct frame-to-keyframe tracking (paper sec. 3.1 "frame tracking").

The newest keyframe is the reference: all active points of the window are projected into it,
giving a sparse inverse-depth map. A new frame is aligned to it by minimising the Huber
photometric error of the 8-pixel patterns over ``SE(3) x (a, b)``, level by level from the
coarsest pyramid level, with Levenberg-Marquardt. Alternative motion hypotheses (zero, double,
half motion and small rotations) are tried when the constant-motion result is poor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels as K
from .frames import Frame, Intrinsics, level_coords
from .se3 import exp_se3, normalize

__all__ = ["TrackRef", "TrackResult", "make_track_ref", "track", "brightness_relative"]


def brightness_relative(t_h, a_h, b_h, t_t, a_t, b_t):
    """``A = t_t e^{a_t} / (t_h e^{a_h})`` and ``B = b_t - A b_h`` so that ``I_t ≈ A I_h + B``."""
    A = (t_t / t_h) * np.exp(a_t - a_h)
    return A, b_t - A * b_h


@dataclass
class TrackRef:
    """Sparse inverse-depth map in the reference keyframe, prepared per pyramid level."""

    frame: Frame
    u0: np.ndarray  # (N,) level-0 index coordinates
    v0: np.ndarray
    rho: np.ndarray  # (N,) inverse depth in the reference frame
    levels: list  # per level: (u_l, v_l, rho, vals (N,P), w (N,P))
    intr: list  # Intrinsics per level

    @property
    def n(self) -> int:
        return len(self.u0)


def make_track_ref(frame: Frame, u0, v0, rho, intr0: Intrinsics, grad_c: float) -> TrackRef:
    """Prepare a :class:`TrackRef` from points ``(u0, v0, rho)`` already in ``frame``'s coordinates."""
    levels = []
    intr = []
    for lvl, img3 in enumerate(frame.pyr):
        ul, vl = level_coords(u0, v0, lvl)
        vals, g2 = K.sample_pattern(img3, ul, vl, K.PATTERN)
        ok = np.all(np.isfinite(vals), axis=1)
        if lvl > 0:
            # coarse levels: at most one point per 2x2-pixel cell of that level (the first in order)
            cell = (np.floor(vl / 2.0) * 100000 + np.floor(ul / 2.0)).astype(np.int64)
            first = np.zeros(len(ul), bool)
            _, fi = np.unique(np.where(ok, cell, -1 - np.arange(len(ul))), return_index=True)
            first[fi] = True
            ok &= first
        w = grad_c**2 / (grad_c**2 + g2[ok])
        levels.append((np.ascontiguousarray(ul[ok]), np.ascontiguousarray(vl[ok]),
                       np.ascontiguousarray(rho[ok]), np.ascontiguousarray(vals[ok]), np.ascontiguousarray(w)))
        intr.append(intr0.level(lvl, img3.shape))
    return TrackRef(frame, u0, v0, rho, levels, intr)


@dataclass
class TrackResult:
    T_new_ref: np.ndarray  # (4,4) reference-camera -> new-camera
    alpha: float  # log A of the relative brightness
    beta: float  # B of the relative brightness
    rmse: float  # final level-0 RMSE [grey levels] over inlier points
    inlier_fraction: float
    n_visible: int
    ok: bool
    hypothesis: int
    per_level_rmse: list


def _solve(H, g, lam):
    d = np.diag(H).copy()
    Hd = H + np.diag(lam * d + 1e-9)
    try:
        return -np.linalg.solve(Hd, g)
    except np.linalg.LinAlgError:
        return np.zeros_like(g)


def _track_level(img3, lv, intr, T, alpha, beta, s, iters, cutoff, prior_alpha, alpha0, prior_beta, beta0):
    u, v, rho, vals, w = lv
    if len(u) < 10:
        return T, alpha, beta, np.inf, 0, 0, 0

    def acc(T_, al, be):
        H, g, E, n_in, n_out, n_vis = K.track_accumulate(
            img3, u, v, rho, vals, w, K.PATTERN, T_[:3, :3].copy(), T_[:3, 3].copy(), intr.fx, intr.fy,
            intr.cx, intr.cy, float(np.exp(al)), be, s.huber, cutoff)
        # brightness priors (pull towards the expected relative gain / zero offset)
        H = H.copy()
        g = g.copy()
        H[6, 6] += prior_alpha
        g[6] += prior_alpha * (al - alpha0)
        H[7, 7] += prior_beta
        g[7] += prior_beta * (be - beta0)
        E = E + prior_alpha * (al - alpha0) ** 2 + prior_beta * (be - beta0) ** 2
        return H, g, E, n_in, n_out, n_vis

    H, g, E, n_in, n_out, n_vis = acc(T, alpha, beta)
    lam = 0.01
    n_rej = 0
    for _ in range(iters):
        d = _solve(H, g, lam)
        T2 = exp_se3(d[:6]) @ T
        a2, b2 = alpha + d[6], beta + d[7]
        H2, g2, E2, n_in2, n_out2, n_vis2 = acc(T2, a2, b2)
        # compare energies normalised by the number of visible points (points may leave the image)
        e_old, e_new = E / max(n_vis, 1), E2 / max(n_vis2, 1)
        if n_vis2 > 0 and e_new < e_old:
            T, alpha, beta = T2, a2, b2
            H, g, E, n_in, n_out, n_vis = H2, g2, E2, n_in2, n_out2, n_vis2
            lam = max(lam * 0.5, 1e-4)
            n_rej = 0
            converged = np.abs(d[:6]).max() < 2e-5 and abs(d[6]) < 1e-4 and abs(d[7]) < 1e-2
            if converged or (e_old - e_new) < 1e-3 * e_old:  # (relative energy decrease < 0.1 %)
                break
        else:
            lam *= 4.0
            n_rej += 1
            if n_rej >= 2:
                break
    return normalize(T), alpha, beta, E, n_in, n_out, n_vis


def track(ref: TrackRef, new_pyr, T_init, alpha_init, beta_init, s, alpha0=0.0, prior_alpha=0.0,
          prior_beta=0.0, hypotheses=(), last_rmse=None, beta0=0.0) -> TrackResult:
    """Align ``new_pyr`` to ``ref`` starting from ``T_init`` (ref -> new); see module docstring.

    ``hypotheses`` are further initial poses tried (in order) when the first result's RMSE is
    above ``s.rmse_hypothesis_factor * last_rmse`` (or tracking failed); the lowest RMSE wins.
    """
    nlev = min(len(new_pyr), len(ref.levels))
    # the reference points' contrast [grey levels]: times A, the texture they show in the new frame
    vals0 = ref.levels[0][3]
    contrast = float(np.median(np.std(vals0, axis=1))) if len(vals0) else 0.0
    best = None
    cands = [T_init, *hypotheses]
    for hi, T0 in enumerate(cands):
        T = T0.copy()
        al, be = alpha_init, beta_init
        rms = []
        E = np.inf
        n_in = n_out = n_vis = 0
        for lvl in range(nlev - 1, -1, -1):
            cutoff = s.outlier_energy * (1.5 if lvl > 0 else 1.0)
            T, al, be, E, n_in, n_out, n_vis = _track_level(
                new_pyr[lvl], ref.levels[lvl], ref.intr[lvl], T, al, be, s, s.track_iters, cutoff,
                prior_alpha, alpha0, prior_beta, beta0)
            rms.append(float(np.sqrt(E / max(1, (n_in + n_out) * len(K.PATTERN)))))
            if best is not None and lvl == nlev - 1 and rms[-1] > 2.0 * best.per_level_rmse[0]:
                break  # hopeless hypothesis: stop at the coarsest level
        frac = n_in / max(1, n_vis)
        rmse = rms[-1] if len(rms) == nlev else np.inf
        ok = (np.isfinite(rmse) and rmse < s.track_fail_rmse and frac >= s.track_fail_inlier_fraction
              and n_vis >= max(20, 0.1 * ref.n) and abs(al - alpha0) < s.track_max_brightness_change
              and np.exp(al) * contrast >= s.track_min_contrast)  # a black / flat frame constrains no pose
        res = TrackResult(T, al, be, rmse, frac, n_vis, bool(ok), hi, rms)
        if best is None or (res.ok and (not best.ok or res.rmse < best.rmse)):
            best = res
        if best.ok and (last_rmse is None or best.rmse < s.rmse_hypothesis_factor * last_rmse):
            break
    return best


def motion_hypotheses(T_const, T_last_rel) -> list:
    """Alternative initial poses (ref -> new): zero motion, half / double constant motion and
    small rotations (±0.5° about each axis) around the constant-motion guess."""
    out = []
    M = T_const @ np.linalg.inv(T_last_rel)  # the assumed inter-frame motion
    from .se3 import log_se3

    xi = log_se3(M)
    out.append(T_last_rel.copy())  # zero motion since the last frame
    out.append(exp_se3(2.0 * xi) @ T_last_rel)
    out.append(exp_se3(0.5 * xi) @ T_last_rel)
    r = np.radians(0.5)
    for ax in range(3):
        for sg in (1.0, -1.0):
            d = np.zeros(6)
            d[3 + ax] = sg * r
            out.append(exp_se3(d) @ T_const)
    return out
