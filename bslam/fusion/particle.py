"""Particle filter for VO + GNSS fusion: systematic resampling, effective sample size, robust likelihood.

Two motion models:

``"vo"`` (default, odometry-driven, the classic choice for a PF)
    state ``[p (3), lam, dpsi]`` per particle; the VO displacement of each frame drives the
    particles, ``p' = p + Rz(dpsi) R0 (p_vo[k] - p_vo[k-1]) / s + w``, ``s = exp(lam)`` (VO units per
    metre), with ``w ~ N(0, (sigma_vo^2 dt^2 + sigma_acc^2 dt) I)`` (VO noise plus a position diffusion
    that keeps the cloud wide enough for the GNSS to pull it); ``lam`` and ``dpsi`` are random walks
    (per metre travelled and per second). Frames without VO fall back to the last displacement rate.
``"ctrv"`` / ``"ca"``
    the models of :mod:`bslam.fusion.nonlinear` (optionally scale-aware); VO velocities weight the
    particles like GNSS does. Process noise is sampled with the covariance evaluated at the particle
    mean (an approximation for CTRV, whose noise depends on the heading).

GNSS likelihood per fix ``z`` with covariance ``R``: a Gaussian, or a Gaussian-plus-outlier mixture
``(1 - eps) N(z; p, R) + eps N(z; p, kappa^2 R)`` (``outlier_prob = eps``, ``outlier_scale = kappa``)
which keeps multipath fixes from collapsing the particle cloud (heavy tails, multimodal posteriors).

Resampling: systematic (one uniform draw, ``u_i = (U + i) / M``) when the effective sample size
``ESS = 1 / sum w_i^2`` falls below ``resample_threshold * M``; after resampling the static parameters
``lam, dpsi`` are roughened by ``roughen`` times their spread (else they would collapse onto a few values).

Outputs per frame: weighted mean and covariance of the particles, ESS, whether it resampled.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from bslam.errors import ConfigError, FusionError, InputError
from bslam.fusion.base import (
    FusionCase,
    FusionInputs,
    FusionResult,
    UpdateRecorder,
    check_method_params,
    register_method,
)
from bslam.fusion.inputs import check_single_run_arrays, velocity_model_inputs

__all__ = [
    "systematic_resample",
    "effective_sample_size",
    "normalize_log_weights",
    "weighted_mean_cov",
    "ParticleConfig",
    "ParticleResult",
    "run_particle_filter",
    "ParticleMethod",
]


def systematic_resample(weights, rng: np.random.Generator) -> np.ndarray:
    """Indices ``(M,)`` of a systematic resample of normalised ``weights (M,)``.

    One uniform ``U ~ U[0, 1)``; particle ``j`` is picked for every ``u_i = (U + i) / M`` with
    ``c_{j-1} <= u_i < c_j`` (``c`` the cumulative weights), so particle ``j`` is copied
    ``floor(M w_j)`` or ``ceil(M w_j)`` times (low variance, unbiased).
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or len(w) == 0 or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise InputError("systematic_resample: weights must be a non-empty 1-D array of finite values >= 0")
    tot = w.sum()
    if not tot > 0:
        raise InputError("systematic_resample: weights sum to zero")
    M = len(w)
    c = np.cumsum(w / tot)
    c[-1] = 1.0  # guard against round-off
    u = (rng.random() + np.arange(M)) / M
    return np.searchsorted(c, u, side="right")


def effective_sample_size(weights) -> float:
    """``ESS = 1 / sum w_i^2`` of normalised weights (``M`` for uniform weights, 1 for a single particle)."""
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    return float(1.0 / np.sum(w * w))


def normalize_log_weights(logw) -> np.ndarray:
    """Normalised weights from log-weights (max subtracted first, so no underflow)."""
    lw = np.asarray(logw, dtype=np.float64)
    if not np.any(np.isfinite(lw)):
        raise FusionError("particle filter: all particle weights are zero (every likelihood underflowed)")
    w = np.exp(lw - np.max(lw[np.isfinite(lw)]))
    return w / w.sum()


def weighted_mean_cov(X, w, angle_idx=()) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean ``(n,)`` and covariance ``(n,n)`` of particles ``X (M,n)`` (angles averaged on the circle)."""
    X = np.asarray(X, dtype=np.float64)
    m = w @ X
    D = X - m
    for i in angle_idx:
        m[i] = math.atan2(w @ np.sin(X[:, i]), w @ np.cos(X[:, i]))
        D[:, i] = np.pi - np.mod(np.pi - (X[:, i] - m[i]), 2 * np.pi)
    return m, (w[:, None] * D).T @ D


def _log_gauss(r, Rinv, logdet):
    d = r.shape[-1]
    return -0.5 * (np.einsum("mi,ij,mj->m", r, Rinv, r) + logdet + d * math.log(2 * math.pi))


def _log_lik(r, R, eps, kappa):
    """Log-likelihood of residuals ``r (M,d)`` under N(0,R), or the outlier mixture when ``eps > 0``."""
    Rinv = np.linalg.inv(R)
    logdet = float(np.linalg.slogdet(R)[1])
    l1 = _log_gauss(r, Rinv, logdet)
    if eps <= 0:
        return l1
    d = r.shape[-1]
    l2 = _log_gauss(r, Rinv / kappa**2, logdet + 2 * d * math.log(kappa))
    return np.logaddexp(math.log1p(-eps) + l1, math.log(eps) + l2)


@dataclass(frozen=True)
class ParticleConfig:
    """Settings of :func:`run_particle_filter` (units: m, s, rad unless named).

    Parameters
    ----------
    n_particles : number of particles ``M``
    motion : ``"vo"`` (odometry-driven), ``"ctrv"`` or ``"ca"``
    model_params : noise settings of the ctrv/ca model (dict items as a tuple)
    aware : estimate VO log-scale and heading offset (``"vo"`` motion always does)
    vo_scale : known VO scale [VO units/m] when not aware
    gnss_axes : ``"xy"`` or ``"xyz"``
    sigma_vo : VO velocity noise [m/s]; sigma_acc : position diffusion [m/sqrt(s)] ("vo" motion)
    sigma_lam_m : log-scale random walk per sqrt(metre); sigma_dpsi_t : heading-offset walk [rad/sqrt(s)]
    p0, sigma_p0 : initial position (``None``: first fix, drawn with its covariance and not weighted by it again) and std [m]; v0, sigma_v0 : ctrv/ca initial velocity
    scale0, sigma_lam0, sigma_dpsi0_deg : priors of the scale and heading offset
    outlier_prob, outlier_scale : GNSS outlier mixture (``0``: plain Gaussian)
    resample_threshold : resample when ESS < threshold * M; roughen : jitter of lam/dpsi after resampling
    """

    n_particles: int = 1000
    motion: str = "vo"
    model_params: tuple = ()
    aware: bool = True
    vo_scale: float = 1.0
    gnss_axes: str = "xyz"
    sigma_vo: float = 0.1
    sigma_acc: float = 0.2
    sigma_lam_m: float = 0.003
    sigma_dpsi_t: float = 1e-4
    p0: tuple | None = None
    sigma_p0: float = 3.0
    v0: tuple = (0.0, 0.0, 0.0)
    sigma_v0: float = 1.0
    scale0: float = 1.0
    sigma_lam0: float = 1.0
    sigma_dpsi0_deg: float = 10.0
    outlier_prob: float = 0.0
    outlier_scale: float = 10.0
    resample_threshold: float = 0.5
    roughen: float = 0.1

    def __post_init__(self):
        if int(self.n_particles) < 2:
            raise ConfigError(f"ParticleConfig.n_particles must be >= 2, got {self.n_particles}")
        if self.motion not in ("vo", "ctrv", "ca"):
            raise ConfigError(f"ParticleConfig.motion must be 'vo', 'ctrv' or 'ca', got {self.motion!r}")
        if self.gnss_axes not in ("xy", "xyz"):
            raise ConfigError(f"ParticleConfig.gnss_axes must be 'xy' or 'xyz', got {self.gnss_axes!r}")
        if not 0.0 <= self.outlier_prob < 1.0:
            raise ConfigError(f"ParticleConfig.outlier_prob must be in [0, 1), got {self.outlier_prob!r}")
        if not 0.0 < self.resample_threshold <= 1.0:
            raise ConfigError(f"ParticleConfig.resample_threshold must be in (0, 1], got {self.resample_threshold!r}")
        for k in ("sigma_vo", "sigma_p0", "scale0", "sigma_lam0", "outlier_scale", "vo_scale"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"ParticleConfig.{k} must be positive, got {v!r}")


@dataclass(frozen=True, eq=False)
class ParticleResult:
    """Per-frame weighted mean ``x (N,n)``, covariance ``P (N,n,n)``, ``ess (N,)``, ``resampled (N,)``."""

    t_s: np.ndarray
    x: np.ndarray
    P: np.ndarray
    names: tuple
    positions: np.ndarray
    position_cov: np.ndarray
    ess: np.ndarray
    resampled: np.ndarray  #: (N,) bool; gnss_residuals: [(frame, innovation vs the predicted cloud, its S)]
    scale: np.ndarray | None
    yaw_deg: np.ndarray | None
    gnss_residuals: list
    config: ParticleConfig
    time_per_step_s: float


def _rz_apply(dpsi, v):
    c, s = np.cos(dpsi), np.sin(dpsi)
    out = np.array(v, dtype=np.float64, copy=True)
    out[:, 0] = c * v[:, 0] - s * v[:, 1]
    out[:, 1] = s * v[:, 0] + c * v[:, 1]
    return out


def run_particle_filter(t_s, vo_pos, gnss_pos, gnss_cov, R0=None, config: ParticleConfig | None = None, *,
                        rng: np.random.Generator, segment=None) -> ParticleResult:
    """Run the particle filter (see the module docstring).

    Parameters
    ----------
    t_s : (N,) times [s]; vo_pos : (N,3) VO positions [VO units] (NaN: missing)
    gnss_pos : (N,3) fixes [m] (NaN rows: none); gnss_cov : scalar std [m] or (N,3,3)
    R0 : (3,3) prior VO orientation in the world; config : :class:`ParticleConfig`
    rng : numpy Generator (all draws; same seed, same result)
    segment : (N,) VO tracking segment per frame (None: one); no VO displacement across a boundary; at
        each restart ``lam`` and ``dpsi`` are drawn again from their priors (VO-unit motion states are
        re-expressed at the prior scale)
    """
    from bslam.fusion.motion_models import make_model, wrap_angle

    cfg = ParticleConfig() if config is None else config
    if not isinstance(rng, np.random.Generator):
        raise InputError("run_particle_filter: rng must be a numpy.random.Generator")
    t, vo, g, gc = check_single_run_arrays(t_s, vo_pos, gnss_pos, gnss_cov)
    N = len(t)
    R0 = np.eye(3) if R0 is None else np.asarray(R0, dtype=np.float64)
    M = int(cfg.n_particles)
    axes = [0, 1] if cfg.gnss_axes == "xy" else [0, 1, 2]
    has_fix = np.all(np.isfinite(g), axis=1)
    dvo = np.full((N, 3), np.nan)
    dvo[1:] = (vo[1:] - vo[:-1]) @ R0.T  # VO displacement in world-rotated VO axes [VO units]
    starts = np.zeros(N, dtype=bool)
    if segment is not None:
        from bslam.fusion.inputs import same_segment_step, segment_starts

        dvo[~same_segment_step(segment)] = np.nan
        starts = segment_starts(segment)
    vo_ok = np.all(np.isfinite(dvo), axis=1)
    p0 = np.asarray(cfg.p0, dtype=np.float64) if cfg.p0 is not None else (g[0] if has_fix[0] else np.zeros(3))
    from_fix = cfg.p0 is None and bool(has_fix[0])  # start at the frame-0 fix (not weighted by it again)
    L0 = cfg.sigma_p0 * np.eye(3)  # initial position spread: sigma_p0, or the fix's covariance on its axes
    if from_fix:
        C0 = cfg.sigma_p0**2 * np.eye(3)
        C0[np.ix_(axes, axes)] = gc[0][np.ix_(axes, axes)]
        L0 = np.linalg.cholesky(C0)

    if cfg.motion == "vo":
        names = ("x", "y", "z", "log_scale", "dpsi")
        i_lam, i_dpsi = 3, 4
        angles = (4,)
        X = np.empty((M, 5))
        X[:, 0:3] = p0 + rng.standard_normal((M, 3)) @ L0.T
        model = None
    else:
        model = make_model(cfg.motion, cfg.aware, sigma_lam_m=cfg.sigma_lam_m, sigma_dpsi_t=cfg.sigma_dpsi_t,
                           **dict(cfg.model_params))
        names = model.all_names
        i_lam, i_dpsi = model.i_lam, model.i_dpsi
        angles = model.all_angles
        n0 = len(model.names)
        v0 = np.asarray(cfg.v0, dtype=np.float64)
        X = np.zeros((M, model.n))
        s0 = cfg.scale0 if cfg.aware else 1.0
        for j in range(M):  # small M-loop only at start
            pj = p0 + L0 @ rng.standard_normal(3)
            vj = v0 + cfg.sigma_v0 * rng.standard_normal(3)
            X[j, :n0] = model.initial_from(pj, vj, s0)
    if i_lam is not None:
        X[:, i_lam] = math.log(cfg.scale0) + cfg.sigma_lam0 * rng.standard_normal(M)
        X[:, i_dpsi] = math.radians(cfg.sigma_dpsi0_deg) * rng.standard_normal(M)
    logw = np.full(M, -math.log(M))
    n = X.shape[1]

    out_x = np.empty((N, n))
    out_P = np.empty((N, n, n))
    ess = np.empty(N)
    resampled = np.zeros(N, dtype=bool)
    residuals = []
    last_rate = np.zeros(3)
    carry_world = None  # per-particle world rate carried over a VO restart [m/s]
    t0 = time.perf_counter()
    for k in range(N):
        if k > 0 and starts[k] and i_lam is not None:  # VO restart: new VO frame and scale
            s_old, dpsi_old = np.exp(X[:, i_lam]), X[:, i_dpsi].copy()
            if cfg.motion == "vo":
                carry_world = _rz_apply(dpsi_old, np.broadcast_to(last_rate, (M, 3))) / s_old[:, None]
            X[:, i_lam] = math.log(cfg.scale0) + cfg.sigma_lam0 * rng.standard_normal(M)
            X[:, i_dpsi] = math.radians(cfg.sigma_dpsi0_deg) * rng.standard_normal(M)
            if model is not None:
                X[:, :n0] = model._reexpress(X[:, :n0], s_old, dpsi_old, np.exp(X[:, i_lam]))
        if k > 0:
            dt = t[k] - t[k - 1]
            if cfg.motion == "vo":
                d = dvo[k] if vo_ok[k] else last_rate * dt
                if vo_ok[k]:
                    last_rate = dvo[k] / dt
                    carry_world = None
                s = np.exp(X[:, i_lam])
                step = _rz_apply(X[:, i_dpsi], np.broadcast_to(d, (M, 3))) / s[:, None]
                if carry_world is not None:
                    step = carry_world * dt
                sd = math.sqrt((cfg.sigma_vo * dt) ** 2 + cfg.sigma_acc**2 * dt)  # VO noise + position diffusion
                X[:, 0:3] += step + sd * rng.standard_normal((M, 3))
                dist = np.linalg.norm(step, axis=1)
                X[:, i_lam] += cfg.sigma_lam_m * np.sqrt(dist) * rng.standard_normal(M)
                X[:, i_dpsi] += cfg.sigma_dpsi_t * math.sqrt(dt) * rng.standard_normal(M)
            else:
                m_now = np.average(X, axis=0, weights=np.exp(logw - logw.max()))
                Q = model.Q(m_now, dt)
                L = np.linalg.cholesky(Q + 1e-18 * np.eye(n))
                X = model.f_all(X, dt) + rng.standard_normal((M, n)) @ L.T
                for i in angles:
                    X[:, i] = wrap_angle(X[:, i])
                if vo_ok[k]:
                    s_vo = np.exp(X[:, i_lam]) if cfg.aware else np.full(M, cfg.vo_scale)
                    r = dvo[k] / dt - model.h_vo(X, cfg.vo_scale)
                    # per-particle noise s^2 sigma^2 I (VO units); isotropic, so the log-likelihood is closed form
                    var = (s_vo * cfg.sigma_vo) ** 2
                    logw += -0.5 * (np.sum(r * r, axis=1) / var + 3 * np.log(2 * math.pi * var))
        if has_fix[k] and not (k == 0 and from_fix):
            R = gc[k][np.ix_(axes, axes)]
            mp, Cp = weighted_mean_cov(X[:, axes], normalize_log_weights(logw))
            residuals.append((k, g[k, axes] - mp, Cp + R))  # innovation against the predicted cloud
            r = g[k, axes] - X[:, axes]
            logw += _log_lik(r, R, cfg.outlier_prob, cfg.outlier_scale)
        w = normalize_log_weights(logw)
        logw = np.log(np.maximum(w, 1e-300))
        ess[k] = effective_sample_size(w)
        out_x[k], out_P[k] = weighted_mean_cov(X, w, angles)
        if ess[k] < cfg.resample_threshold * M:
            idx = systematic_resample(w, rng)
            X = X[idx]
            if i_lam is not None and cfg.roughen > 0:
                for i in (i_lam, i_dpsi):
                    X[:, i] += cfg.roughen * math.sqrt(max(out_P[k, i, i], 0.0)) * rng.standard_normal(M)
            logw = np.full(M, -math.log(M))
            resampled[k] = True
    elapsed = time.perf_counter() - t0
    scale = np.exp(out_x[:, i_lam]) if i_lam is not None else None
    yaw = np.degrees(out_x[:, i_dpsi]) if i_dpsi is not None else None
    return ParticleResult(t, out_x, out_P, names, out_x[:, :3], out_P[:, :3, :3], ess, resampled, scale, yaw,
                          residuals, cfg, elapsed / N)


_PF_KEYS = {f for f in ParticleConfig.__dataclass_fields__} - {"gnss_axes"} | {"sigma_gps_m", "seed", "orientation0",
                                                                               "orientation0_min_dist_m"}


class ParticleMethod:
    """Registered method ``"particle"``. ``case.params``: :class:`ParticleConfig` fields, ``seed`` (default 0),
    ``sigma_gps_m`` (None: reported covariance). ``case.vo``: ``"velocity"`` (VO used) or ``"none"``."""

    def __init__(self, case: FusionCase):
        p = check_method_params("particle", case.params, _PF_KEYS, gps=case.gps, gps_allowed=("xy", "xyz"),
                                vo=case.vo, vo_allowed=("velocity", "none"))
        self.seed = int(p.pop("seed", 0))
        for k in ("orientation0", "orientation0_min_dist_m"):  # read by fusion_arrays from case.params
            p.pop(k, None)
        self.sigma_gps = p.pop("sigma_gps_m", None)
        if "model_params" in p:
            p["model_params"] = tuple(sorted(dict(p["model_params"]).items()))
        self.config = ParticleConfig(gnss_axes=case.gps, **p)
        self.case = case

    def run(self, inputs: FusionInputs) -> FusionResult:
        a, vo, cfg, cov = velocity_model_inputs(inputs, self.case, self.config, self.sigma_gps)
        r = run_particle_filter(a["t_s"], vo, a["gnss_pos"], cov, R0=a["R0"], config=cfg,
                                rng=np.random.default_rng(self.seed), segment=a["segment"])
        rec = UpdateRecorder()
        for k, y, S in r.gnss_residuals:
            rec.add("gps", k, float(r.t_s[k]), y, S)
        extras = {"ess": r.ess, "resampled": r.resampled, "time_per_step_s": r.time_per_step_s}
        if r.scale is not None:
            extras.update(scale=r.scale, yaw_deg=r.yaw_deg, scale_final=float(r.scale[-1]),
                          yaw_final_deg=float(r.yaw_deg[-1]))
        return FusionResult(
            t_s=r.t_s, state=r.x, covariance=r.P, state_names=r.names, positions_world=r.positions,
            position_covariance=r.position_cov, updates=rec.finish(), method="particle", case=self.case.name,
            extras=extras, meta={"config": repr(cfg), "seed": self.seed, "orientation0": a["orientation0"]},
        )


register_method("particle", ParticleMethod)
