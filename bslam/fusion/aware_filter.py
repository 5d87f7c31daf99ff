"""The aware EKF as a filter object and its loop over a sequence (models: :mod:`bslam.fusion.aware_model`).

filterpy's shape: :class:`AwareEKF` holds the state ``x (B,n)`` and covariance ``P (B,n,n)`` of ``B``
independent runs and has :meth:`~AwareEKF.predict`, :meth:`~AwareEKF.update_vo`,
:meth:`~AwareEKF.update_gnss` and :meth:`~AwareEKF.reopen`; each is a thin call of a pure step function
(:func:`ekf_predict`, :func:`vo_update`, :func:`gnss_update`, :func:`~bslam.fusion.aware_model.reopen_vo_frame`)
that returns new arrays. :func:`run_aware_ekf` runs it over a whole sequence:

* frame 0: no prediction; the GNSS fix, unless the run started from it;
* frame ``k > 0``, velocity mode: predict half a frame interval, the VO velocity update (a finite
  difference is exact at the middle of the interval for constant acceleration), predict the other
  half; position mode: predict the whole interval;
* at the first frame of a VO segment after the first: re-open the VO-frame states;
* then the GNSS update (first, as in the paper), with gating; then, in position mode, the VO position
  update (iterated EKF).

Units and shapes as in :mod:`bslam.fusion.aware_model`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from bslam import geometry as geo
from bslam.errors import FusionError, InputError
from bslam.fusion.aware_model import (
    AwareEKFConfig,
    AwareLayout,
    gnss_axes,
    gnss_model,
    initial_state,
    process_model,
    reopen_vo_frame,
    vo_noise,
    vo_position_model,
    vo_velocity_model,
    world_velocity,
)
from bslam.fusion.base import kf_update
from bslam.fusion.inputs import check_filter_arrays, segment_starts, vo_velocity_from_positions
from bslam.fusion.robust import GatePolicy, gate_decision

__all__ = ["AwareEKFResult", "UpdateInfo", "ekf_predict", "vo_update", "gnss_update", "AwareEKF", "run_aware_ekf"]


# ----------------------------------------------------------------------------- result


@dataclass(frozen=True, eq=False)
class AwareEKFResult:
    """Output of :func:`run_aware_ekf`. Arrays have a leading batch axis ``B`` when the input had one.

    Attributes
    ----------
    t_s : (N,) times [s]
    x : ([B,] N, n) filtered state after all updates of each frame
    P : ([B,] N, n, n) its covariance
    layout : the :class:`AwareLayout`
    nis_gnss, nis_vo : ([B,] N) normalised innovation squared of the frame's GNSS / VO update (NaN: none)
    gnss_used, gnss_rejected : ([B,] N) bool, GNSS fix applied / rejected by the gate
    innovations : ``{"gps": (nu ([B,]N,m), S ([B,]N,m,m)), "vo": (nu, S, accepted ([B,]N))}``, NaN
        where there was no update
    steps : records for the RTS smoother (``None`` unless ``keep_steps``): dict with ``F ([B,] S,n,n)``,
        ``x_pred, x_filt (B,S,n)``, ``P_pred, P_filt (B,S,n,n)``, ``frame (S,)`` (frame index whose
        final state a step produces; -1 for a step that ends before a frame's last state: the half step
        before a VO velocity update, the step before a VO re-open)
    R0 : (3,3) prior VO orientation
    time_per_step_s : wall time per frame and run [s]
    config : the :class:`AwareEKFConfig`
    """

    t_s: np.ndarray
    x: np.ndarray
    P: np.ndarray
    layout: AwareLayout
    nis_gnss: np.ndarray
    nis_vo: np.ndarray
    gnss_used: np.ndarray
    gnss_rejected: np.ndarray
    R0: np.ndarray
    config: AwareEKFConfig
    time_per_step_s: float = float("nan")
    innovations: dict = field(default_factory=dict)
    steps: dict | None = None
    batched: bool = False
    meta: dict = field(default_factory=dict)

    @property
    def positions(self) -> np.ndarray:
        """([B,] N, 3) world positions [m]."""
        return self.x[..., 0:3]

    @property
    def velocities(self) -> np.ndarray:
        """([B,] N, 3) world velocities ``R u / s`` [m/s]."""
        sh = self.x.shape
        v = world_velocity(self.x.reshape(-1, sh[-1]), self.layout, self.R0)
        return v.reshape(sh[:-1] + (3,))

    @property
    def position_cov(self) -> np.ndarray:
        return self.P[..., 0:3, 0:3]

    @property
    def scale(self) -> np.ndarray:
        """([B,] N) VO scale estimate [VO units per metre]."""
        return np.exp(self.x[..., self.layout.lam])

    @property
    def log_scale_std(self) -> np.ndarray:
        """([B,] N) std of ``log s`` (= relative std of the scale)."""
        return np.sqrt(self.P[..., self.layout.lam, self.layout.lam])

    @property
    def rotvec_deg(self) -> np.ndarray:
        """([B,] N, 3) rotation correction ``phi`` [deg] (yaw mode: ``(0, 0, psi)``)."""
        return np.degrees(self.layout.phi3(self.x))

    @property
    def yaw_deg(self) -> np.ndarray:
        """([B,] N) heading correction of the VO frame [deg] (the z component of ``phi``)."""
        return self.rotvec_deg[..., 2]

    @property
    def rot_std_deg(self) -> np.ndarray:
        """([B,] N, n_rot) std of the rotation states [deg]."""
        r = self.layout.rot
        return np.degrees(np.sqrt(np.diagonal(self.P[..., r, r], axis1=-2, axis2=-1)))

    @property
    def yaw_std_deg(self) -> np.ndarray:
        return self.rot_std_deg[..., -1]

    def R_world_vo(self) -> np.ndarray:
        """([B,] N, 3, 3) estimated VO frame orientation ``Exp(phi) R0``."""
        return geo.rotation_from_rotvec(self.layout.phi3(self.x)) @ self.R0

    def rot_std_about_deg(self, axis_world) -> np.ndarray:
        """([B,] N) std [deg] of the rotation correction about unit world axes ``(..., 3)`` (full mode)."""
        a = np.asarray(axis_world, dtype=np.float64)
        a = a / np.linalg.norm(a, axis=-1, keepdims=True)
        r = self.layout.rot
        E = self.layout.embed()
        C = E @ self.P[..., r, r] @ E.T
        return np.degrees(np.sqrt(np.einsum("...i,...ij,...j->...", a, C, a)))



# ----------------------------------------------------------------------------- filter steps (pure)


class UpdateInfo(NamedTuple):
    """What one measurement update of ``B`` runs saw (NaN / False for runs without the measurement).

    ``nis (B,)`` the squared Mahalanobis distance ``y^T S^-1 y`` of the innovation before gating;
    ``innovation (B,m)`` ``y = z - h(x)``; ``S (B,m,m)`` ``H P H^T + R``; ``accepted (B,)`` applied;
    ``rejected (B,)`` refused by the gate.
    """

    nis: np.ndarray
    innovation: np.ndarray
    S: np.ndarray
    accepted: np.ndarray
    rejected: np.ndarray


def ekf_predict(x, P, dt: float, layout: AwareLayout, cfg: AwareEKFConfig, R0):
    """EKF prediction over ``dt`` [s]: ``(F (B,n,n), x' (B,n), P' (B,n,n))``.

    ``x' = f(x)`` and ``F = df/dx``, ``Q`` from :func:`~bslam.fusion.aware_model.process_model`;
    ``P' = F P F^T + Q``, symmetrised (``(P' + P'^T) / 2``).
    """
    xn, F, Q = process_model(x, dt, layout, cfg, R0)
    P = F @ P @ np.swapaxes(F, -1, -2) + Q  # P' = F P F^T + Q
    return F, xn, 0.5 * (P + np.swapaxes(P, -1, -2))


def vo_update(x, P, z, ok, layout: AwareLayout, cfg: AwareEKFConfig, R0):
    """The VO update (iterated EKF) of runs ``ok (B,)`` with measurements ``z (B,3)``: ``(x', P', UpdateInfo)``.

    The model is :func:`~bslam.fusion.aware_model.vo_velocity_model` (``cfg.vo_measurement="velocity"``,
    linear: one pass) or :func:`~bslam.fusion.aware_model.vo_position_model` (``cfg.iterations``
    Gauss-Newton passes), the noise :func:`~bslam.fusion.aware_model.vo_noise` at the prior. Pass ``i``
    linearises at ``x_i`` (``x_0`` the prior ``x``) with the prior covariance::

        y_i = z - h(x_i) - H_i (x - x_i),   x_{i+1} = x + K_i y_i   (Joseph-form kf_update)

    The gate (``cfg.gate_vo``, 3 dof) judges the first pass's innovation ``y_0``, ``S_0 = H_0 P H_0^T + R``
    (reported in the :class:`UpdateInfo`); ``"inflate"`` scales ``R`` for every pass.
    """
    vel_mode = cfg.vo_measurement == "velocity"
    model = vo_velocity_model if vel_mode else vo_position_model
    policy = cfg.gate_vo or GatePolicy(mode="none")
    Rm = vo_noise(x, layout, cfg)
    zz = np.where(ok[:, None], z, 0.0)
    xi = x
    active = ok
    first = None
    for it in range(int(cfg.iterations)):
        h, H = model(xi, layout, R0)
        y = zz - h - np.einsum("bij,bj->bi", H, x - xi)  # iterated EKF: linearise at xi
        if it == 0:
            S = H @ P @ np.swapaxes(H, -1, -2) + Rm  # S = H P H^T + R
            d2 = np.einsum("bi,bi->b", y, np.linalg.solve(S, y[..., None])[..., 0])
            acc, rs = gate_decision(d2, 3, policy)
            active = ok & acc
            Rm = Rm * rs[:, None, None]
            first = UpdateInfo(np.where(ok, d2, np.nan), np.where(ok[:, None], y, np.nan),
                               np.where(ok[:, None, None], S, np.nan), active, ok & ~acc)
        xn, Pn, _ = kf_update(x, P, y, H, Rm, active)
        xi = xn
        if layout.t is None and vel_mode:
            break  # the velocity model is linear: one pass is exact
    return xn, Pn, first


def gnss_update(x, P, fix, fix_cov, ok, layout: AwareLayout, cfg: AwareEKFConfig, n_rejected):
    """The GNSS update of runs ``ok (B,)`` with fixes ``fix (B,3)`` [m], covariances ``fix_cov (B,3,3)`` [m^2].

    Returns ``(x', P', n_rejected', UpdateInfo)``. The measured axes are ``cfg.gnss_axes``
    (:func:`~bslam.fusion.aware_model.gnss_model`, linear): ``y = z - p[axes]``, ``S = P[axes, axes] + R``.
    The gate (``cfg.gate``, ``m`` dof) refuses a fix with ``y^T S^-1 y`` above its threshold unless the run
    has refused ``max_consecutive_rejects`` in a row (``n_rejected (B,)``, counted here); such a forced fix
    first widens the position variance by ``y^2`` on the measured axes, so that it is adopted
    (re-acquisition after a lock-out). ``"inflate"`` scales ``R`` by ``d2 / threshold`` above the gate.
    """
    axes = gnss_axes(cfg)
    m = len(axes)
    policy = cfg.gate or GatePolicy(mode="none")
    B, n = x.shape
    z = np.where(ok[:, None], fix[:, axes], 0.0)
    Rm = fix_cov[:, axes][:, :, axes]
    h, H = gnss_model(x, layout, axes)
    y = z - h
    S = P[:, axes][:, :, axes] + Rm  # S = H P H^T + R with H selecting p[axes]
    d2 = np.einsum("bi,bi->b", y, np.linalg.solve(S, y[..., None])[..., 0])
    acc, rs = gate_decision(d2, m, policy, n_rejected)
    active = ok & acc
    forced = active & (d2 > policy.threshold(m))
    if forced.any():  # re-acquisition after a lock-out: widen the position so the fix is adopted
        P = P.copy()
        infl = np.zeros((B, n))
        infl[:, axes] = y**2
        P[:, np.arange(3), np.arange(3)] += np.where(forced[:, None], infl[:, 0:3], 0.0)
    x, P, _ = kf_update(x, P, y, H, Rm * rs[:, None, None], active)
    info = UpdateInfo(np.where(ok, d2, np.nan), np.where(ok[:, None], y, np.nan), np.where(ok[:, None, None], S, np.nan),
                      active, ok & ~acc)
    n_rejected = np.where(ok & ~acc, n_rejected + 1, np.where(active, 0, n_rejected))
    return x, P, n_rejected, info


# ----------------------------------------------------------------------------- the filter object


class AwareEKF:
    """The aware EKF of ``B`` runs: ``x (B,n)``, ``P (B,n,n)``, and the last transition ``F``, ``x_prior``, ``P_prior``.

    ``F`` is the Jacobian of the last :meth:`predict` or :meth:`reopen` (identity before either) and
    ``x_prior``/``P_prior`` the moments it produced (the initial ones before either); the RTS smoother
    reads them (:func:`run_aware_ekf` with ``keep_steps``). ``n_rejected (B,)`` counts each run's GNSS fixes
    refused in a row. Every method replaces the arrays (none is modified in place).
    """

    def __init__(self, x, P, config: AwareEKFConfig, R0):
        self.config = config
        self.layout = config.layout
        self.R0 = R0
        self.x = x
        self.P = P
        B, n = x.shape
        self.F = np.broadcast_to(np.eye(n), (B, n, n)).copy()
        self.x_prior = x.copy()
        self.P_prior = P.copy()
        self.n_rejected = np.zeros(B, dtype=np.int64)

    def predict(self, dt: float) -> None:
        """Propagate over ``dt`` [s] (:func:`ekf_predict`)."""
        self.F, self.x_prior, self.P_prior = ekf_predict(self.x, self.P, dt, self.layout, self.config, self.R0)
        self.x, self.P = self.x_prior, self.P_prior

    def reopen(self) -> None:
        """Re-open the VO-frame states at a VO restart (:func:`~bslam.fusion.aware_model.reopen_vo_frame`)."""
        self.F, self.x_prior, self.P_prior = reopen_vo_frame(self.x, self.P, self.layout, self.config, self.R0)
        self.x, self.P = self.x_prior, self.P_prior

    def update_vo(self, z, ok) -> UpdateInfo:
        """VO update of runs ``ok (B,)`` with ``z (B,3)`` [VO units or VO units/s] (:func:`vo_update`)."""
        self.x, self.P, info = vo_update(self.x, self.P, z, ok, self.layout, self.config, self.R0)
        return info

    def update_gnss(self, fix, fix_cov, ok) -> UpdateInfo:
        """GNSS update of runs ``ok (B,)`` with ``fix (B,3)`` [m], ``fix_cov (B,3,3)`` [m^2] (:func:`gnss_update`)."""
        self.x, self.P, self.n_rejected, info = gnss_update(self.x, self.P, fix, fix_cov, ok, self.layout,
                                                            self.config, self.n_rejected)
        return info


# ----------------------------------------------------------------------------- the loop


class _UpdateLogs:
    """Per-frame records of the GNSS and VO updates of ``B`` runs over ``N`` frames (NaN / False: none)."""

    def __init__(self, B: int, N: int, m_gnss: int):
        self.nis_g = np.full((B, N), np.nan)
        self.nis_v = np.full((B, N), np.nan)
        self.innov_g = np.full((B, N, m_gnss), np.nan)
        self.S_g = np.full((B, N, m_gnss, m_gnss), np.nan)
        self.innov_v = np.full((B, N, 3), np.nan)
        self.S_v = np.full((B, N, 3, 3), np.nan)
        self.acc_v = np.zeros((B, N), dtype=bool)
        self.used = np.zeros((B, N), dtype=bool)
        self.rejected = np.zeros((B, N), dtype=bool)

    def gnss(self, k: int, info: UpdateInfo) -> None:
        self.nis_g[:, k], self.innov_g[:, k], self.S_g[:, k] = info.nis, info.innovation, info.S
        self.used[:, k] = info.accepted
        self.rejected[:, k] = info.rejected

    def vo(self, k: int, info: UpdateInfo) -> None:
        self.nis_v[:, k], self.innov_v[:, k], self.S_v[:, k], self.acc_v[:, k] = info[:4]


class _Steps:
    """The filter's steps for the RTS smoother: after each step, its ``F``, prior and posterior moments."""

    def __init__(self):
        self.rows = {"F": [], "x_pred": [], "P_pred": [], "x_filt": [], "P_filt": [], "frame": []}

    def add(self, kf: AwareEKF, frame: int) -> None:
        """Record ``kf``'s last transition and its state now, as the step producing ``frame`` (-1: a half step)."""
        r = self.rows
        r["F"].append(kf.F)
        r["x_pred"].append(kf.x_prior)
        r["P_pred"].append(kf.P_prior)
        r["x_filt"].append(kf.x.copy())
        r["P_filt"].append(kf.P.copy())
        r["frame"].append(frame)

    def finish(self, batched: bool) -> dict:
        steps = {k: (np.array(v) if k == "frame" else np.stack(v, axis=1)) for k, v in self.rows.items()}
        if not batched:
            steps = {k: (v if k == "frame" else v[0]) for k, v in steps.items()}
        return steps


def run_aware_ekf(
    t_s,
    vo_pos,
    gnss_pos,
    gnss_cov,
    R0=None,
    config: AwareEKFConfig | None = None,
    keep_steps: bool = False,
    segment=None,
    scale0=None,
) -> AwareEKFResult:
    """Run the scale- and alignment-aware EKF over a whole sequence (the order of steps: module docstring).

    Parameters
    ----------
    t_s : (N,) frame times [s], strictly increasing
    vo_pos : (N,3) or (B,N,3) VO positions in the VO frame [VO units]; NaN rows where VO has no pose
    gnss_pos : (N,3) or (B,N,3) GNSS fix per frame in the world [m]; NaN rows where there is no fix
    gnss_cov : scalar std [m], (N,3,3) or (B,N,3,3) reported fix covariance [m^2]
    R0 : (3,3) prior orientation of the VO frame in the world, ``R_world_vo`` (for DSO-like VO: the
        first camera's rotation); default identity
    config : :class:`~bslam.fusion.aware_model.AwareEKFConfig`
    keep_steps : keep per-step predictions for :func:`bslam.fusion.smoother.smooth_aware_ekf`
    segment : (N,) VO tracking segment per frame (None: one); VO velocities are never differenced
        across a boundary and the VO-frame states are re-opened (:func:`~bslam.fusion.aware_model.reopen_vo_frame`)
        at the first frame of each segment after the first
    scale0 : ``(scale0 (B,), sigma_lam0 (B,))`` per-run initial VO scale and log-scale std, replacing the
        config's (Monte Carlo runs whose initial scale was fitted to each run's fixes); None: the config's

    Returns
    -------
    :class:`AwareEKFResult`
    """
    cfg = AwareEKFConfig() if config is None else config
    lay = cfg.layout
    t, vo, g, gc, has_fix, batched = check_filter_arrays(t_s, vo_pos, gnss_pos, gnss_cov)
    R0 = np.eye(3) if R0 is None else np.asarray(R0, dtype=np.float64)
    if R0.shape != (3, 3) or not geo.is_rotation(R0):
        raise InputError(f"R0: expected a (3,3) rotation matrix, got shape {R0.shape}")
    B, N = vo.shape[:2]
    n = lay.n
    axes = gnss_axes(cfg)
    vel_mode = cfg.vo_measurement == "velocity"
    if segment is not None and np.shape(segment) != (len(t),):
        raise InputError(f"segment: expected ({len(t)},), got {np.shape(segment)}")
    if vel_mode:
        vo_meas, vo_ok = vo_velocity_from_positions(t, vo, segment)
    else:
        vo_meas = vo
        vo_ok = np.all(np.isfinite(vo), axis=-1)
    starts = segment_starts(segment) if segment is not None else np.zeros(len(t), dtype=bool)

    x, P, from_fix = initial_state(lay, cfg, R0, g[:, 0], gc[:, 0], axes, scale0)
    kf = AwareEKF(x, P, cfg, R0)
    out_x = np.empty((B, N, n))
    out_P = np.empty((B, N, n, n))
    logs = _UpdateLogs(B, N, len(axes))
    steps = _Steps() if keep_steps else None

    t0 = time.perf_counter()
    for k in range(N):
        if k > 0:
            dt = t[k] - t[k - 1]
            if vel_mode and vo_ok[:, k].any():
                kf.predict(0.5 * dt)
                logs.vo(k, kf.update_vo(vo_meas[:, k], vo_ok[:, k]))
                if steps is not None:
                    steps.add(kf, -1)
                kf.predict(0.5 * dt)
            else:
                kf.predict(dt)
            if starts[k]:  # VO restart: new VO frame and scale
                if steps is not None:
                    steps.add(kf, -1)
                kf.reopen()
        # GNSS update (first, as in the paper), with gating
        okg = has_fix[:, k] & ~from_fix if k == 0 else has_fix[:, k]  # the start fix is in x0 already
        if okg.any():
            logs.gnss(k, kf.update_gnss(g[:, k], gc[:, k], okg))
        if not vel_mode and vo_ok[:, k].any():
            logs.vo(k, kf.update_vo(vo_meas[:, k], vo_ok[:, k]))
        if steps is not None:
            steps.add(kf, k)
        if not np.all(np.isfinite(kf.x)):
            raise FusionError(f"aware EKF diverged at frame {k} (t = {t[k]:.3f} s): state is not finite")
        out_x[:, k] = kf.x
        out_P[:, k] = kf.P
    elapsed = time.perf_counter() - t0

    def sq(a):
        return a if batched else a[0]

    return AwareEKFResult(
        t_s=t, x=sq(out_x), P=sq(out_P), layout=lay, nis_gnss=sq(logs.nis_g), nis_vo=sq(logs.nis_v),
        gnss_used=sq(logs.used), gnss_rejected=sq(logs.rejected), R0=R0, config=cfg,
        innovations={"gps": (sq(logs.innov_g), sq(logs.S_g)), "vo": (sq(logs.innov_v), sq(logs.S_v), sq(logs.acc_v))},
        time_per_step_s=elapsed / (N * B), steps=None if steps is None else steps.finish(batched), batched=batched,
    )
