"""Pose-graph (batch least-squares) fusion of VO relative motions, GNSS positions and the VO scale.

The reference the recursive filters are judged against: every measurement of a window (or the whole
run) is used for every state, solved with :func:`scipy.optimize.least_squares`.

Variables (nodes ``j`` at frames ``f_j``: every ``node_stride``-th VO frame plus every frame with a
GNSS fix)::

    p_j   (3)  world position [m]
    lam_j (1)  log VO scale at the node [log(VO units / m)]
    psi   (1)  heading correction of the VO frame, R_world_vo = Rz(psi) R0   (one per window and VO segment)

VO segments (a VO restart: a new frame and scale): each segment has its own heading ``psi_s`` and
its own log-scale chain with the prior at its first node; no odometry edge and no scale walk joins
two segments, only a weak position link ``(p_first - p_last_prev) / sigma_p0``: the GNSS places
every segment.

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

Start and convergence. The solver starts from the scale and heading the fixes imply (per VO segment:
the VO chord between its first fix and the fix farthest from it over the GNSS chord,
:func:`_data_start`), not from the priors: a monocular VO's unit is arbitrary (the built-in VO's is
~18 m), and started at ``scale0 = 1`` the trust-region solve crawled along the scale for hundreds of
evaluations. A solve that still stops at ``max_nfev`` is counted (``PoseGraphResult.unconverged``,
``extras['unconverged_solves']``) and named in the case's ``meta['warnings']``, which the fusion stage
logs: its result is not the optimum.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from bslam.errors import ConfigError, FusionError
from bslam.fusion.base import FusionCase, FusionInputs, FusionResult, check_method_params, register_method
from bslam.fusion.inputs import check_single_run_arrays, fusion_arrays, widen_heading_prior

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
    max_nfev: int = 200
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
    #: solves that stopped at ``max_nfev`` before the least-squares solver converged (their result is not
    #: the optimum: reported as a warning of the fusion case)
    unconverged: int = 0


def _rz(psi):
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _chol_whiteners(covs):
    """``W`` with ``W^T W = C^-1`` per covariance ``(K,m,m)``: ``W = L^-1`` for ``C = L L^T``."""
    L = np.linalg.cholesky(covs)
    return np.linalg.inv(L)


def _solve_nodes(frames, q, g, gc_w, axes, cfg: PoseGraphConfig, x_init, prior=None, node_seg=None):
    """Solve one window with nodes at ``frames``; returns (p (J,3), lam (J,), psi (S,), cost, scipy result).

    ``node_seg (J,)``: the VO segment of each node as 0..S-1 in time order (None: one segment). Each
    segment has its own heading ``psi_s`` (variables ``4J + s``) and a log-scale prior at its first
    node; consecutive nodes of one segment are joined by a VO relative motion and a scale walk,
    consecutive nodes across a boundary only by a weak position link ``(p_{j+1} - p_j) / sigma_p0``
    (no odometry across a VO restart). The noise of each relative motion (it depends on the node
    distance) is evaluated at the initial guess and held fixed during the solve, so the analytic
    sparse Jacobian below is exact.
    """
    from scipy.optimize import least_squares
    from scipy.sparse import csr_matrix

    J = len(frames)
    seg = np.zeros(J, dtype=np.int64) if node_seg is None else np.asarray(node_seg, dtype=np.int64)
    S = int(seg.max()) + 1 if J else 1
    same = seg[1:] == seg[:-1]  # consecutive node pairs inside one segment
    e = np.flatnonzero(same)  # odometry edges (node e -> e+1)
    bnd = np.flatnonzero(~same)  # boundary pairs
    firsts = np.concatenate([[0], bnd + 1])  # first node of each segment
    dq = np.diff(q[frames], axis=0)[e]  # VO displacement between nodes (world-rotated VO axes)
    has_g = np.all(np.isfinite(g[frames]), axis=1)
    gi = np.nonzero(has_g)[0]
    m = len(axes)
    nv = 4 * J + S  # p (3J), lam (J), psi (S)
    W = gc_w[frames[gi]]  # (G,m,m) whiteners
    Sel = np.eye(3)[axes]  # (m,3)
    lam_i = x_init[3 * J: 4 * J]
    dist0 = np.linalg.norm(dq, axis=1) / np.exp(lam_i[e])
    sig = np.sqrt(2 * cfg.sigma_vo_m**2 + cfg.sigma_vo_rel**2 * dist0)  # fixed during the solve
    cs = cfg.sigma_lam_m * np.sqrt(dist0) + 1e-9
    spsi0 = math.radians(cfg.sigma_psi0_deg)
    p_anchor = x_init[0:3].copy()  # weak prior on the first node fixes the gauge of unobserved axes
    E = len(e)

    def unpack(v):
        return v[: 3 * J].reshape(J, 3), v[3 * J: 4 * J], v[4 * J: 4 * J + S]

    def rz_e(psi):  # Rz(psi) of each edge's segment (E,3,3)
        ps = psi[seg[e]]
        c, sn = np.cos(ps), np.sin(ps)
        R = np.zeros((E, 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -sn, sn, c, 1.0
        return R

    def steps(lam, psi):
        return np.einsum("eij,ej->ei", rz_e(psi), dq) / np.exp(lam[e])[:, None]  # Rz(psi_s) R0 dq / s

    def fun(v):
        p, lam, psi = unpack(v)
        r_vo = ((p[e + 1] - p[e]) - steps(lam, psi)) / sig[:, None]
        r_g = np.einsum("kij,kj->ki", W, p[gi][:, axes] - g[frames[gi]][:, axes])
        r_s = (lam[e + 1] - lam[e]) / cs
        r_b = (p[bnd + 1] - p[bnd]) / cfg.sigma_p0
        pri = list((lam[firsts] - math.log(cfg.scale0)) / cfg.sigma_lam0)
        pri += list((psi - math.radians(cfg.psi0_deg)) / spsi0)
        pri += list((p[0] - p_anchor) / cfg.sigma_p0)
        if prior is not None:
            pp, pl, ppsi, sp, sl, spsi = prior
            pri += list((p[0] - pp) / sp) + [(lam[0] - pl) / sl, (psi[0] - ppsi) / spsi]
        return np.concatenate([r_vo.ravel(), r_g.ravel(), r_s, r_b.ravel(), np.array(pri)])

    def jac(v):
        p, lam, psi = unpack(v)
        st = steps(lam, psi)
        rows, cols, vals = [], [], []
        j = np.arange(E)
        for a in range(3):  # VO residual rows 3j+a
            r = 3 * j + a
            rows += [r, r, r, r]
            cols += [3 * (e + 1) + a, 3 * e + a, 3 * J + e, 4 * J + seg[e]]
            dpsi = np.array([st[:, 1], -st[:, 0], np.zeros(E)])[a]  # -(e_z x step)_a
            vals += [1.0 / sig, -1.0 / sig, st[:, a] / sig, dpsi / sig]  # d step / d lam = -step
        base = 3 * E
        for c in range(m):  # GNSS rows: W Sel
            for a in range(3):
                coef = W[:, c, :] @ Sel[:, a]
                rows.append(base + m * np.arange(len(gi)) + c)
                cols.append(3 * gi + a)
                vals.append(coef)
        base += m * len(gi)
        rows += [base + j, base + j]
        cols += [3 * J + e + 1, 3 * J + e]
        vals += [1.0 / cs, -1.0 / cs]
        base += E
        nb = np.arange(len(bnd))
        for a in range(3):  # boundary links
            rows += [base + 3 * nb + a, base + 3 * nb + a]
            cols += [3 * (bnd + 1) + a, 3 * bnd + a]
            vals += [np.full(len(bnd), 1.0 / cfg.sigma_p0), np.full(len(bnd), -1.0 / cfg.sigma_p0)]
        base += 3 * len(bnd)
        rows += [base + np.arange(S), base + S + np.arange(S), base + 2 * S + np.arange(3)]
        cols += [3 * J + firsts, 4 * J + np.arange(S), np.arange(3)]
        vals += [np.full(S, 1.0 / cfg.sigma_lam0), np.full(S, 1.0 / spsi0), np.full(3, 1.0 / cfg.sigma_p0)]
        base += 2 * S + 3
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
    return p, lam, np.array(psi), float(sol.cost), sol


def _node_frames(vo_ok, has_fix, stride, lo, hi, segment=None):
    """Node frames in ``[lo, hi)``: every ``stride``-th VO frame of each segment (counted from the window
    start), its GNSS frames and its first and last VO frames (so every segment's VO is closed)."""
    idx = np.arange(lo, hi)
    sel = idx[(vo_ok[idx] & ((idx - lo) % stride == 0)) | (vo_ok[idx] & has_fix[idx])]
    ends = []
    if segment is not None:
        sg = np.asarray(segment)[idx]
        ok = vo_ok[idx] & (sg >= 0)
        f = idx[ok]
        if len(f):
            ch = np.flatnonzero(sg[ok][1:] != sg[ok][:-1])
            ends = list(f[ch]) + list(f[ch + 1])  # last of one segment, first of the next
    if (len(sel) == 0 or sel[-1] != hi - 1) and vo_ok[hi - 1]:
        ends.append(hi - 1)
    return np.unique(np.concatenate([sel, np.asarray(ends, dtype=np.int64)])).astype(np.int64)


def _node_segments(frames, segment):
    """``(J,)`` 0..S-1 segment index of each node in time order (all 0 without ``segment``)."""
    if segment is None:
        return np.zeros(len(frames), dtype=np.int64)
    sg = np.asarray(segment)[frames]
    return np.concatenate([[0], np.cumsum(sg[1:] != sg[:-1])]).astype(np.int64)


INIT_MIN_CHORD_M = 5.0  #: the initial scale/heading come from two fixes at least this far apart [m]


def _data_start(f, q, g) -> tuple[float | None, float | None]:
    """Log-scale and heading correction [rad] of one segment's nodes ``f`` from its GNSS fixes: the VO
    chord between the first fix and the fix farthest from it over the GNSS chord (``s = |dq| / |dg|``,
    ``psi = atan2(dg) - atan2(dq)`` in x-y). ``(None, None)`` with fewer than two fixes or a GNSS chord
    under :data:`INIT_MIN_CHORD_M` (the prior then starts the solve). An initial guess only: the solve
    is started there, the priors are unchanged."""
    fix = np.nonzero(np.all(np.isfinite(g[f]), axis=1) & np.all(np.isfinite(q[f]), axis=1))[0]
    if len(fix) < 2:
        return None, None
    g0 = g[f[fix[0]]]
    d = np.linalg.norm(g[f[fix]] - g0, axis=1)
    k = int(np.argmax(d))
    if d[k] < INIT_MIN_CHORD_M:
        return None, None
    dg = g[f[fix[k]]] - g0
    dq = q[f[fix[k]]] - q[f[fix[0]]]
    nq = float(np.linalg.norm(dq))
    if not nq > 0:
        return None, None
    psi = math.atan2(dg[1], dg[0]) - math.atan2(dq[1], dq[0])
    if np.hypot(dq[0], dq[1]) < 0.5 * nq or np.hypot(dg[0], dg[1]) < 0.5 * d[k]:
        psi = None  # mostly vertical: no heading from it
    else:
        psi = math.atan2(math.sin(psi), math.cos(psi))
    return math.log(nq / d[k]), psi


def _init_vector(frames, q, g, cfg, p_start=None, lam_start=None, psi_start=None, node_seg=None):
    """Initial guess: per segment, the scale and heading its fixes imply (:func:`_data_start`; else the
    priors ``scale0``, ``psi0_deg``), or the given starts (a sliding window's previous solution)."""
    J = len(frames)
    seg = np.zeros(J, dtype=np.int64) if node_seg is None else np.asarray(node_seg)
    S = int(seg.max()) + 1 if J else 1
    lam0 = math.log(cfg.scale0)
    lam_first = lam0 if lam_start is None else lam_start
    psi0 = math.radians(cfg.psi0_deg)
    psi = np.full(S, psi0)
    given = np.zeros(S, dtype=bool)
    if psi_start is not None:  # a scalar (the first segment) or one per segment (NaN: not given)
        ps = np.atleast_1d(np.asarray(psi_start, dtype=np.float64))[:S]
        psi[: len(ps)] = np.where(np.isfinite(ps), ps, psi0)
        given[: len(ps)] = np.isfinite(ps)
    lam = np.full(J, lam0)
    p = np.zeros((J, 3))
    prev_end = None
    for sgi in range(S):
        nodes = np.flatnonzero(seg == sgi)
        f = frames[nodes]
        lam_d, psi_d = _data_start(f, q, g)
        ls = lam_first if sgi == 0 and lam_start is not None else (lam_d if lam_d is not None else lam0)
        if psi_d is not None and not given[sgi]:
            psi[sgi] = psi_d
        lam[nodes] = ls
        ps = p_start if sgi == 0 else None
        if ps is None:
            fix = np.nonzero(np.all(np.isfinite(g[f]), axis=1))[0]
            ps = g[f[fix[0]]] if len(fix) else (prev_end if prev_end is not None else np.zeros(3))
            ps = np.nan_to_num(ps)
        p[nodes] = ps + (q[f] - q[f[0]]) @ _rz(psi[sgi]).T / math.exp(ls)
        prev_end = p[nodes[-1]]
    return np.concatenate([p.ravel(), lam, psi])


def _fill_frames(N, frames, p, lam, psi, q, vo_ok, node_seg=None):
    """Per-frame positions, log-scales and headings ``(N,3), (N,), (N,)``: VO increments from the previous
    node, closed linearly onto the next, inside a segment; across a VO restart (no VO between the two
    nodes) the position is interpolated linearly and scale/heading held."""
    pos = np.full((N, 3), np.nan)
    lam_f = np.full(N, np.nan)
    psi_f = np.full(N, np.nan)
    psi = np.atleast_1d(np.asarray(psi, dtype=np.float64))
    seg = np.zeros(len(frames), dtype=np.int64) if node_seg is None else np.asarray(node_seg)
    for a in range(len(frames)):
        i = frames[a]
        pos[i] = p[a]
        lam_f[i] = lam[a]
        psi_f[i] = psi[seg[a]]
        if a + 1 < len(frames):
            j = frames[a + 1]
            ks = np.arange(i + 1, j)
            if len(ks):
                u = (ks - i) / (j - i)
                if seg[a + 1] == seg[a]:
                    Rz = _rz(psi[seg[a]])
                    s = math.exp(lam[a])
                    pred = p[a] + (q[ks] - q[i]) @ Rz.T / s
                    pred_j = p[a] + (q[j] - q[i]) @ Rz.T / s
                    pos[ks] = pred + u[:, None] * (p[a + 1] - pred_j)
                    lam_f[ks] = lam[a] + u * (lam[a + 1] - lam[a])
                    gap = ~np.all(np.isfinite(pos[ks]), axis=1)  # frames without a VO pose: linear
                    pos[ks[gap]] = p[a] + u[gap, None] * (p[a + 1] - p[a])
                else:
                    pos[ks] = p[a] + u[:, None] * (p[a + 1] - p[a])
                    lam_f[ks] = lam[a]
                psi_f[ks] = psi[seg[a]]
    # frames outside the node span: hold the nearest node
    valid = np.isfinite(pos[:, 0])
    if valid.any():
        first, last = np.argmax(valid), N - 1 - np.argmax(valid[::-1])
        for arr in (pos, lam_f, psi_f):
            arr[:first] = arr[first]
            arr[last + 1:] = arr[last]
    return pos, lam_f, psi_f


def _prep(t_s, vo_pos, gnss_pos, gnss_cov, R0, cfg, segment=None):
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
    if segment is not None:
        if np.shape(segment) != (N,):
            raise FusionError(f"pose graph: segment must have shape ({N},), got {np.shape(segment)}")
        segment = np.asarray(segment, dtype=np.int64)
        vo_ok &= segment >= 0
    if vo_ok.sum() < 2:
        raise FusionError("pose graph: fewer than two frames with a VO pose")
    return t, q, g, cw, axes, has_fix, vo_ok, segment


def solve_pose_graph(t_s, vo_pos, gnss_pos, gnss_cov, R0=None, config: PoseGraphConfig | None = None,
                     segment=None) -> PoseGraphResult:
    """Batch solution over the whole run (the reference). Arrays as in :func:`bslam.fusion.aware_filter.run_aware_ekf`.

    ``segment (N,)``: VO tracking segment per frame (None: one); each segment gets its own heading and
    scale chain, no odometry edge joins two segments (see :func:`_solve_nodes`).
    """
    cfg = PoseGraphConfig() if config is None else config
    t, q, g, cw, axes, has_fix, vo_ok, segment = _prep(t_s, vo_pos, gnss_pos, gnss_cov, R0, cfg, segment)
    N = len(t)
    t0 = time.perf_counter()
    frames = _node_frames(vo_ok, has_fix, int(cfg.node_stride), 0, N, segment)
    ns = _node_segments(frames, segment)
    x0 = _init_vector(frames, q, g, cfg, node_seg=ns)
    p, lam, psi, cost, sol = _solve_nodes(frames, q, g, cw, axes, cfg, x0, node_seg=ns)
    pos, lam_f, psi_f = _fill_frames(N, frames, p, lam, psi, q, vo_ok, ns)
    return PoseGraphResult(t, pos, np.exp(lam_f), np.degrees(psi_f), cost, 1, time.perf_counter() - t0, cfg,
                           int(sol.status == 0))


def sliding_window_pose_graph(t_s, vo_pos, gnss_pos, gnss_cov, R0=None, config: PoseGraphConfig | None = None,
                              window_s: float = 30.0, segment=None) -> PoseGraphResult:
    """Causal fixed-lag estimate: a window of ``window_s`` seconds solved at every GNSS fix.

    The frames since the previous fix take the newest window's solution (so every output uses only
    measurements up to its own fix time, plus the VO up to the frame itself for the frames after the
    last fix, which are dead-reckoned with the window's scale and heading). The first node of each
    window gets a prior from the previous window (position ``sigma`` 0.5 m, log-scale 0.05, heading 2 deg)
    — an approximate marginalisation. ``segment``: as in :func:`solve_pose_graph` (a window spanning a
    VO restart has one heading per segment, each seeded from the previous window where it was seen).
    """
    cfg = PoseGraphConfig() if config is None else config
    if not (window_s > 0 and math.isfinite(window_s)):
        raise ConfigError(f"window_s must be positive, got {window_s!r}")
    t, q, g, cw, axes, has_fix, vo_ok, segment = _prep(t_s, vo_pos, gnss_pos, gnss_cov, R0, cfg, segment)
    N = len(t)
    t0 = time.perf_counter()
    pos = np.full((N, 3), np.nan)
    lam_out = np.full(N, np.nan)
    psi_out = np.full(N, np.nan)
    fix_frames = np.nonzero(has_fix)[0]
    prev = None  # (frame->position map from the last solution)
    last_done = -1
    n_solves = 0
    unconverged = 0
    cost = 0.0
    targets = list(fix_frames) + ([N - 1] if (len(fix_frames) == 0 or fix_frames[-1] != N - 1) else [])
    for kf in targets:
        lo = int(np.searchsorted(t, t[kf] - window_s, side="left"))
        frames = _node_frames(vo_ok, has_fix, int(cfg.node_stride), lo, kf + 1, segment)
        if len(frames) < 2:
            continue
        ns = _node_segments(frames, segment)
        prior = None
        if prev is None:
            x0 = _init_vector(frames, q, g, cfg, node_seg=ns)
        else:
            ppos, plam, ppsi = prev
            f0 = frames[0]
            p_start = ppos[f0] if np.isfinite(ppos[f0, 0]) else None
            psi_start = np.array([ppsi[frames[np.flatnonzero(ns == k)[0]]] for k in range(int(ns.max()) + 1)])
            x0 = _init_vector(frames, q, g, cfg, p_start, plam[f0] if np.isfinite(plam[f0]) else None, psi_start,
                              node_seg=ns)
            if p_start is not None:
                prior = (p_start, plam[f0], ppsi[f0], 0.5, 0.05, math.radians(2.0))
        p, lam, psi, c, sol = _solve_nodes(frames, q, g, cw, axes, cfg, x0, prior, node_seg=ns)
        n_solves += 1
        unconverged += int(sol.status == 0)  # scipy: 0 = max_nfev reached
        cost = c
        wpos, wlam, wpsi = _fill_frames(N, frames, p, lam, psi, q, vo_ok, ns)
        sel = np.arange(last_done + 1, kf + 1)
        pos[sel] = wpos[sel]
        lam_out[sel] = wlam[sel]
        psi_out[sel] = wpsi[sel]
        last_done = kf
        ppos = np.full((N, 3), np.nan)
        ppos[frames[0]:] = wpos[frames[0]:]
        plam = np.full(N, np.nan)
        plam[frames[0]:] = wlam[frames[0]:]
        pps = np.full(N, np.nan)
        pps[frames[0]:] = wpsi[frames[0]:]
        prev = (np.where(np.isfinite(ppos), ppos, pos), np.where(np.isfinite(plam), plam, lam_out),
                np.where(np.isfinite(pps), pps, psi_out))
    if last_done < N - 1:  # dead-reckon the tail with the last window's scale and heading (within its segment)
        i = last_done
        s = math.exp(lam_out[i])
        ks = np.arange(i + 1, N)
        ok = vo_ok[ks] if segment is None else vo_ok[ks] & (segment[ks] == segment[i])
        ok = np.cumprod(ok).astype(bool)  # up to the segment's end; held after it
        pos[ks] = pos[i]
        pos[ks[ok]] = pos[i] + (q[ks[ok]] - q[i]) @ _rz(psi_out[i]).T / s
        if (~ok).any() and ok.any():
            pos[ks[~ok]] = pos[ks[ok][-1]]
        lam_out[ks] = lam_out[i]
        psi_out[ks] = psi_out[i]
    return PoseGraphResult(t, pos, np.exp(lam_out), np.degrees(psi_out), cost, n_solves, time.perf_counter() - t0, cfg,
                           unconverged)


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
        a = fusion_arrays(inputs, self.case)
        cfg = widen_heading_prior(self.config, a["orientation0"], "sigma_psi0_deg")
        cov = a["gnss_cov"] if self.sigma_gps is None else float(self.sigma_gps)
        if self.window:
            r = sliding_window_pose_graph(a["t_s"], a["vo_pos"], a["gnss_pos"], cov, a["R0"], cfg,
                                          self.window_s, segment=a["segment"])
        else:
            r = solve_pose_graph(a["t_s"], a["vo_pos"], a["gnss_pos"], cov, a["R0"], cfg, segment=a["segment"])
        N = len(r.t_s)
        state = np.column_stack([r.positions, np.log(r.scale), np.radians(r.yaw_deg)])
        cov_unknown = np.full((N, 5, 5), np.nan)
        return FusionResult(
            t_s=r.t_s, state=state, covariance=cov_unknown, state_names=("x", "y", "z", "log_scale", "yaw"),
            positions_world=r.positions, position_covariance=cov_unknown[:, :3, :3],
            method="posegraph_window" if self.window else "posegraph", case=self.case.name,
            extras={"scale": r.scale, "yaw_deg": r.yaw_deg, "scale_final": float(r.scale[-1]),
                    "yaw_final_deg": float(r.yaw_deg[-1]), "n_solves": r.n_solves, "time_s": r.time_s,
                    "time_per_step_s": r.time_s / N, "unconverged_solves": r.unconverged},
            meta={"config": repr(cfg), "window_s": self.window_s if self.window else None,
                  "orientation0": a["orientation0"],
                  "warnings": [f"the pose graph's least-squares solver stopped at max_nfev = {cfg.max_nfev} before "
                               f"converging in {r.unconverged} of {r.n_solves} solve(s): its result is not the "
                               "optimum (raise max_nfev)"] if r.unconverged else []},
        )


register_method("posegraph", PoseGraphMethod)
register_method("posegraph_window", lambda case: PoseGraphMethod(case, window=True))
