"""Pose-graph (batch least-squares) fusion of VO relative motions, GNSS positions and the VO scale.

The reference the recursive filters are judged against: every measurement of a window (or the whole
run) is used for every state, solved with :func:`scipy.optimize.least_squares`.

Variables (nodes ``j`` at frames ``f_j``: every ``node_stride``-th VO frame plus every frame with a
GNSS fix)::

    p_j   (3)  world position [m]
    lam_j (1)  log VO scale at the node [log(VO units / m)]
    psi   (1)  heading correction of the VO frame, R_world_vo = Rz(psi) R0   (one per window)

Residuals (whitened; ``q`` = VO positions, ``d_j = |q_{j+1} - q_j| / s_j`` the node distance, evaluated
at the initial guess of each solve and then held fixed)::

    VO relative motion:  [(p_{j+1} - p_j) - Rz(psi) R0 (q_{j+1} - q_j) / s_j] / sigma_rel_j,
                         sigma_rel_j^2 = 2 sigma_vo_m^2 + sigma_vo_rel^2 d_j   (white noise + drift per metre)
    GNSS:                (p_j[axes] - z_j) whitened by the fix covariance (Cholesky)
    scale walk:          (lam_{j+1} - lam_j) / (sigma_lam_m sqrt(d_j) + 1e-9)
    priors:              (lam_0 - log scale0) / sigma_lam0,  (psi - psi0) / sigma_psi0,
                         (p_0 - p_0,init) / sigma_p0  (weak; fixes z when GNSS gives only x, y)

A robust ``loss`` (scipy's ``"soft_l1"``, ``"huber"``, ``"cauchy"``; ``f_scale`` in sigmas) down-weights
GNSS outliers. Frames between nodes are placed by the VO increments from the previous node with a
linear correction that closes onto the next node.

:func:`solve_pose_graph` solves one batch (the whole run = the batch reference);
:func:`sliding_window_pose_graph` solves a window of ``window_s`` seconds ending at every GNSS fix
and keeps the newest part (a causal, fixed-lag estimate), seeding each window with the previous
solution and a prior on its first node.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from bslam.errors import ConfigError, FusionError
from bslam.fusion.aware_ekf import check_single_run_arrays
from bslam.fusion.base import FusionCase, FusionInputs, FusionResult, check_method_params, register_method

__all__ = ["PoseGraphConfig", "PoseGraphResult", "solve_pose_graph", "sliding_window_pose_graph", "PoseGraphMethod"]


@dataclass(frozen=True)
class PoseGraphConfig:
    """Settings (m, s, rad unless named); see the module docstring for the residuals.

    ``node_stride`` frames between nodes (GNSS frames are always nodes); ``dense_max_vars``: up to
    this many variables the trust-region steps are solved exactly (dense), above it with LSMR.
    """

    node_stride: int = 25
    gnss_axes: str = "xyz"
    sigma_vo_m: float = 0.005
    sigma_vo_rel: float = 0.01
    sigma_lam_m: float = 0.003
    scale0: float = 1.0
    sigma_lam0: float = 1.0
    psi0_deg: float = 0.0
    sigma_psi0_deg: float = 30.0
    sigma_p0: float = 10.0
    loss: str = "linear"
    f_scale: float = 3.0
    max_nfev: int = 100
    dense_max_vars: int = 1500

    def __post_init__(self):
        if int(self.node_stride) < 1:
            raise ConfigError(f"PoseGraphConfig.node_stride must be >= 1, got {self.node_stride}")
        if self.gnss_axes not in ("xy", "xyz"):
            raise ConfigError(f"PoseGraphConfig.gnss_axes must be 'xy' or 'xyz', got {self.gnss_axes!r}")
        if self.loss not in ("linear", "soft_l1", "huber", "cauchy", "arctan"):
            raise ConfigError(f"PoseGraphConfig.loss: unknown loss {self.loss!r}")
        for k in ("sigma_vo_m", "sigma_lam_m", "sigma_p0", "scale0", "sigma_lam0", "sigma_psi0_deg", "f_scale"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"PoseGraphConfig.{k} must be positive, got {v!r}")


@dataclass(frozen=True, eq=False)
class PoseGraphResult:
    """Per-frame positions ``(N,3)``, scale ``(N,)`` [VO units/m], heading correction ``yaw_deg (N,)``."""

    t_s: np.ndarray
    positions: np.ndarray
    scale: np.ndarray
    yaw_deg: np.ndarray
    cost: float
    n_solves: int
    time_s: float
    config: PoseGraphConfig


def _rz(psi):
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _chol_whiteners(covs):
    """``W`` with ``W^T W = C^-1`` per covariance ``(K,m,m)``: ``W = L^-1`` for ``C = L L^T``."""
    L = np.linalg.cholesky(covs)
    return np.linalg.inv(L)


def _solve_nodes(frames, q, g, gc_w, axes, cfg: PoseGraphConfig, x_init, prior=None):
    """Solve one window with nodes at ``frames``; returns (p (J,3), lam (J,), psi, cost, scipy result).

    The noise of each relative motion (it depends on the node distance) is evaluated at the initial
    guess and held fixed during the solve, so the analytic sparse Jacobian below is exact.
    """
    from scipy.optimize import least_squares
    from scipy.sparse import csr_matrix

    J = len(frames)
    dq = np.diff(q[frames], axis=0)  # VO displacement between nodes (world-rotated VO axes)
    has_g = np.all(np.isfinite(g[frames]), axis=1)
    gi = np.nonzero(has_g)[0]
    m = len(axes)
    nv = 4 * J + 1  # p (3J), lam (J), psi
    W = gc_w[frames[gi]]  # (G,m,m) whiteners
    Sel = np.eye(3)[axes]  # (m,3)
    lam_i = x_init[3 * J: 4 * J]
    dist0 = np.linalg.norm(dq, axis=1) / np.exp(lam_i[:-1])
    sig = np.sqrt(2 * cfg.sigma_vo_m**2 + cfg.sigma_vo_rel**2 * dist0)  # fixed during the solve
    cs = cfg.sigma_lam_m * np.sqrt(dist0) + 1e-9
    spsi0 = math.radians(cfg.sigma_psi0_deg)
    p_anchor = x_init[0:3].copy()  # weak prior on the first node fixes the gauge of unobserved axes

    def unpack(v):
        return v[: 3 * J].reshape(J, 3), v[3 * J: 4 * J], v[4 * J]

    def steps(lam, psi):
        return (dq @ _rz(psi).T) / np.exp(lam[:-1])[:, None]  # Rz(psi) R0 dq / s

    def fun(v):
        p, lam, psi = unpack(v)
        r_vo = ((p[1:] - p[:-1]) - steps(lam, psi)) / sig[:, None]
        r_g = np.einsum("kij,kj->ki", W, p[gi][:, axes] - g[frames[gi]][:, axes])
        r_s = (lam[1:] - lam[:-1]) / cs
        pri = [(lam[0] - math.log(cfg.scale0)) / cfg.sigma_lam0, (psi - math.radians(cfg.psi0_deg)) / spsi0]
        pri += list((p[0] - p_anchor) / cfg.sigma_p0)
        if prior is not None:
            pp, pl, ppsi, sp, sl, spsi = prior
            pri += list((p[0] - pp) / sp) + [(lam[0] - pl) / sl, (psi - ppsi) / spsi]
        return np.concatenate([r_vo.ravel(), r_g.ravel(), r_s, np.array(pri)])

    def jac(v):
        p, lam, psi = unpack(v)
        st = steps(lam, psi)
        rows, cols, vals = [], [], []
        j = np.arange(J - 1)
        for a in range(3):  # VO residual rows 3j+a
            r = 3 * j + a
            rows += [r, r, r, r]
            cols += [3 * (j + 1) + a, 3 * j + a, 3 * J + j, np.full(J - 1, 4 * J)]
            dpsi = np.array([st[:, 1], -st[:, 0], np.zeros(J - 1)])[a]  # -(e_z x step)_a
            vals += [1.0 / sig, -1.0 / sig, st[:, a] / sig, dpsi / sig]  # d step / d lam = -step
        base = 3 * (J - 1)
        for c in range(m):  # GNSS rows: W Sel
            for a in range(3):
                coef = W[:, c, :] @ Sel[:, a]
                rows.append(base + m * np.arange(len(gi)) + c)
                cols.append(3 * gi + a)
                vals.append(coef)
        base += m * len(gi)
        rows += [base + j, base + j]
        cols += [3 * J + j + 1, 3 * J + j]
        vals += [1.0 / cs, -1.0 / cs]
        base += J - 1
        rows += [np.array([base]), np.array([base + 1]), base + 2 + np.arange(3)]
        cols += [np.array([3 * J]), np.array([4 * J]), np.arange(3)]
        vals += [np.array([1.0 / cfg.sigma_lam0]), np.array([1.0 / spsi0]), np.full(3, 1.0 / cfg.sigma_p0)]
        base += 5
        if prior is not None:
            _, _, _, sp, sl, spsi = prior
            rows += [np.array([base, base + 1, base + 2, base + 3, base + 4])]
            cols += [np.array([0, 1, 2, 3 * J, 4 * J])]
            vals += [np.array([1 / sp, 1 / sp, 1 / sp, 1 / sl, 1 / spsi])]
            base += 5
        rr = np.concatenate([np.atleast_1d(x) for x in rows])
        cc = np.concatenate([np.atleast_1d(np.broadcast_to(x, np.shape(y))) for x, y in zip(cols, rows)])
        vv = np.concatenate([np.atleast_1d(np.broadcast_to(x, np.shape(y))) for x, y in zip(vals, rows)])
        return csr_matrix((vv, (rr, cc)), shape=(base, nv))

    dense = nv <= cfg.dense_max_vars
    if dense:  # exact trust-region steps: a few iterations, robust to the chain's poor conditioning
        jac_fn = lambda v: jac(v).toarray()  # noqa: E731
        kw = {"tr_solver": "exact"}
    else:
        jac_fn = jac
        kw = {"tr_solver": "lsmr", "tr_options": {"atol": 1e-12, "btol": 1e-12}}
    sol = least_squares(fun, x_init, jac=jac_fn, method="trf", loss=cfg.loss, f_scale=cfg.f_scale, x_scale="jac",
                        max_nfev=cfg.max_nfev, **kw)
    p, lam, psi = unpack(sol.x)
    return p, lam, float(psi), float(sol.cost), sol


def _node_frames(vo_ok, has_fix, stride, lo, hi):
    idx = np.arange(lo, hi)
    sel = idx[(vo_ok[idx] & ((idx - lo) % stride == 0)) | (vo_ok[idx] & has_fix[idx])]
    if len(sel) == 0 or sel[-1] != hi - 1:
        if vo_ok[hi - 1]:
            sel = np.append(sel, hi - 1)
    return np.unique(sel)


def _init_vector(frames, q, g, cfg, p_start=None, lam_start=None, psi_start=None):
    J = len(frames)
    lam0 = math.log(cfg.scale0) if lam_start is None else lam_start
    psi0 = math.radians(cfg.psi0_deg) if psi_start is None else psi_start
    s0 = math.exp(lam0)
    if p_start is None:
        fix = np.nonzero(np.all(np.isfinite(g[frames]), axis=1))[0]
        p_start = g[frames[fix[0]]] if len(fix) else np.zeros(3)
        p_start = np.nan_to_num(p_start)
    p = p_start + (q[frames] - q[frames[0]]) @ _rz(psi0).T / s0
    return np.concatenate([p.ravel(), np.full(J, lam0), [psi0]])


def _fill_frames(N, frames, p, lam, psi, q, vo_ok):
    """Per-frame positions/log-scales: VO increments from the previous node, closed linearly onto the next."""
    pos = np.full((N, 3), np.nan)
    lam_f = np.full(N, np.nan)
    Rz = _rz(psi)
    for a in range(len(frames)):
        i = frames[a]
        pos[i] = p[a]
        lam_f[i] = lam[a]
        if a + 1 < len(frames):
            j = frames[a + 1]
            ks = np.arange(i + 1, j)
            if len(ks):
                s = math.exp(lam[a])
                pred = p[a] + (q[ks] - q[i]) @ Rz.T / s
                pred_j = p[a] + (q[j] - q[i]) @ Rz.T / s
                u = (ks - i) / (j - i)
                pos[ks] = pred + u[:, None] * (p[a + 1] - pred_j)
                lam_f[ks] = lam[a] + u * (lam[a + 1] - lam[a])
    # frames outside the node span: hold the nearest node
    valid = np.isfinite(pos[:, 0])
    if valid.any():
        first, last = np.argmax(valid), N - 1 - np.argmax(valid[::-1])
        pos[:first] = pos[first]
        lam_f[:first] = lam_f[first]
        pos[last + 1:] = pos[last]
        lam_f[last + 1:] = lam_f[last]
    return pos, lam_f


def _prep(t_s, vo_pos, gnss_pos, gnss_cov, R0, cfg):
    t, vo, g, c = check_single_run_arrays(t_s, vo_pos, gnss_pos, gnss_cov)
    N = len(t)
    R0 = np.eye(3) if R0 is None else np.asarray(R0, dtype=np.float64)
    q = vo @ R0.T  # VO positions in world-rotated VO axes
    axes = [0, 1] if cfg.gnss_axes == "xy" else [0, 1, 2]
    has_fix = np.all(np.isfinite(g), axis=1)
    cw = np.broadcast_to(np.eye(len(axes)), (N, len(axes), len(axes))).copy()
    if has_fix.any():
        cw[has_fix] = _chol_whiteners(c[has_fix][:, axes][:, :, axes])
    vo_ok = np.all(np.isfinite(vo), axis=1)
    if vo_ok.sum() < 2:
        raise FusionError("pose graph: fewer than two frames with a VO pose")
    return t, q, g, cw, axes, has_fix, vo_ok


def solve_pose_graph(t_s, vo_pos, gnss_pos, gnss_cov, R0=None, config: PoseGraphConfig | None = None
                     ) -> PoseGraphResult:
    """Batch solution over the whole run (the reference). Arrays as in :func:`bslam.fusion.aware_ekf.run_aware_ekf`."""
    cfg = PoseGraphConfig() if config is None else config
    t, q, g, cw, axes, has_fix, vo_ok = _prep(t_s, vo_pos, gnss_pos, gnss_cov, R0, cfg)
    N = len(t)
    t0 = time.perf_counter()
    frames = _node_frames(vo_ok, has_fix, int(cfg.node_stride), 0, N)
    x0 = _init_vector(frames, q, g, cfg)
    p, lam, psi, cost, _ = _solve_nodes(frames, q, g, cw, axes, cfg, x0)
    pos, lam_f = _fill_frames(N, frames, p, lam, psi, q, vo_ok)
    return PoseGraphResult(t, pos, np.exp(lam_f), np.full(N, math.degrees(psi)), cost, 1, time.perf_counter() - t0, cfg)


def sliding_window_pose_graph(t_s, vo_pos, gnss_pos, gnss_cov, R0=None, config: PoseGraphConfig | None = None,
                              window_s: float = 30.0) -> PoseGraphResult:
    """Causal fixed-lag estimate: a window of ``window_s`` seconds solved at every GNSS fix.

    The frames since the previous fix take the newest window's solution (so every output uses only
    measurements up to its own fix time, plus the VO up to the frame itself for the frames after the
    last fix, which are dead-reckoned with the window's scale and heading). The first node of each
    window gets a prior from the previous window (position ``sigma`` 0.5 m, log-scale 0.05, heading 2 deg)
    — an approximate marginalisation.
    """
    cfg = PoseGraphConfig() if config is None else config
    if not (window_s > 0 and math.isfinite(window_s)):
        raise ConfigError(f"window_s must be positive, got {window_s!r}")
    t, q, g, cw, axes, has_fix, vo_ok = _prep(t_s, vo_pos, gnss_pos, gnss_cov, R0, cfg)
    N = len(t)
    t0 = time.perf_counter()
    pos = np.full((N, 3), np.nan)
    lam_out = np.full(N, np.nan)
    psi_out = np.full(N, np.nan)
    fix_frames = np.nonzero(has_fix)[0]
    prev = None  # (frame->position map from the last solution)
    last_done = -1
    n_solves = 0
    cost = 0.0
    targets = list(fix_frames) + ([N - 1] if (len(fix_frames) == 0 or fix_frames[-1] != N - 1) else [])
    for kf in targets:
        lo = int(np.searchsorted(t, t[kf] - window_s, side="left"))
        frames = _node_frames(vo_ok, has_fix, int(cfg.node_stride), lo, kf + 1)
        if len(frames) < 2:
            continue
        prior = None
        if prev is None:
            x0 = _init_vector(frames, q, g, cfg)
        else:
            ppos, plam, ppsi = prev
            f0 = frames[0]
            p_start = ppos[f0] if np.isfinite(ppos[f0, 0]) else None
            x0 = _init_vector(frames, q, g, cfg, p_start, plam[f0] if np.isfinite(plam[f0]) else None, ppsi)
            if p_start is not None:
                prior = (p_start, plam[f0], ppsi, 0.5, 0.05, math.radians(2.0))
        p, lam, psi, c, _ = _solve_nodes(frames, q, g, cw, axes, cfg, x0, prior)
        n_solves += 1
        cost = c
        wpos, wlam = _fill_frames(N, frames, p, lam, psi, q, vo_ok)
        sel = np.arange(last_done + 1, kf + 1)
        pos[sel] = wpos[sel]
        lam_out[sel] = wlam[sel]
        psi_out[sel] = psi
        last_done = kf
        ppos = np.full((N, 3), np.nan)
        ppos[frames[0]:] = wpos[frames[0]:]
        plam = np.full(N, np.nan)
        plam[frames[0]:] = wlam[frames[0]:]
        prev = (np.where(np.isfinite(ppos), ppos, pos), np.where(np.isfinite(plam), plam, lam_out), psi)
    if last_done < N - 1:  # dead-reckon the tail with the last window's scale and heading
        i = last_done
        s = math.exp(lam_out[i])
        ks = np.arange(i + 1, N)
        pos[ks] = pos[i] + (q[ks] - q[i]) @ _rz(psi_out[i]).T / s
        lam_out[ks] = lam_out[i]
        psi_out[ks] = psi_out[i]
    return PoseGraphResult(t, pos, np.exp(lam_out), np.degrees(psi_out), cost, n_solves, time.perf_counter() - t0, cfg)


_PG_KEYS = set(PoseGraphConfig.__dataclass_fields__) - {"gnss_axes"} | {"window_s", "sigma_gps_m", "orientation0",
                                                                         "orientation0_min_dist_m"}


class PoseGraphMethod:
    """Registered methods ``"posegraph"`` (whole-run batch) and ``"posegraph_window"`` (sliding window).

    ``case.params``: :class:`PoseGraphConfig` fields, ``window_s`` (sliding window only),
    ``sigma_gps_m`` (None: reported covariance). Covariances are not computed (NaN in the result).
    """

    def __init__(self, case: FusionCase, window: bool = False):
        p = check_method_params("posegraph", case.params, _PG_KEYS, gps=case.gps, gps_allowed=("xy", "xyz"),
                                vo=case.vo, vo_allowed=("velocity", "position"))  # relative motions
        self.window_s = float(p.pop("window_s", 30.0))
        for k in ("orientation0", "orientation0_min_dist_m"):  # read by fusion_arrays from case.params
            p.pop(k, None)
        self.sigma_gps = p.pop("sigma_gps_m", None)
        self.config = PoseGraphConfig(gnss_axes=case.gps, **p)
        self.window = window
        self.case = case

    def run(self, inputs: FusionInputs) -> FusionResult:
        from bslam.fusion.aware_ekf import fusion_arrays, widen_heading_prior

        if inputs.has_vo and inputs.n_vo_restarts:
            raise FusionError(f"case {self.case.name!r}: the pose graph has one heading correction per window and "
                              f"does not handle VO restarts yet ({inputs.n_vo_restarts} in this input); use a filter "
                              "(aware_ekf, nonlinear, particle, paper_kf)")
        a = fusion_arrays(inputs, self.case)
        cfg = widen_heading_prior(self.config, a["orientation0"], "sigma_psi0_deg")
        cov = a["gnss_cov"] if self.sigma_gps is None else float(self.sigma_gps)
        if self.window:
            r = sliding_window_pose_graph(a["t_s"], a["vo_pos"], a["gnss_pos"], cov, a["R0"], cfg,
                                          self.window_s)
        else:
            r = solve_pose_graph(a["t_s"], a["vo_pos"], a["gnss_pos"], cov, a["R0"], cfg)
        N = len(r.t_s)
        state = np.column_stack([r.positions, np.log(r.scale), np.radians(r.yaw_deg)])
        cov_unknown = np.full((N, 5, 5), np.nan)
        return FusionResult(
            t_s=r.t_s, state=state, covariance=cov_unknown, state_names=("x", "y", "z", "log_scale", "yaw"),
            positions_world=r.positions, position_covariance=cov_unknown[:, :3, :3],
            method="posegraph_window" if self.window else "posegraph", case=self.case.name,
            extras={"scale": r.scale, "yaw_deg": r.yaw_deg, "scale_final": float(r.scale[-1]),
                    "yaw_final_deg": float(r.yaw_deg[-1]), "n_solves": r.n_solves, "time_s": r.time_s,
                    "time_per_step_s": r.time_s / N},
            meta={"config": repr(cfg), "window_s": self.window_s if self.window else None,
                  "orientation0": a["orientation0"]},
        )


register_method("posegraph", PoseGraphMethod)
register_method("posegraph_window", lambda case: PoseGraphMethod(case, window=True))
