"""Nonlinear motion models for turning vehicles, as EKF and UKF (filterpy, Merwe sigma points).

Models: CTRV (constant turn rate and velocity) and CA (constant acceleration), optionally augmented with the VO
log-scale and a heading offset of the VO frame; their states, equations and process noise are documented beside
their code in :mod:`bslam.fusion.motion_models`.

Measurements:

* GNSS position ``z = p[axes]``,
* VO velocity rotated into the world by the prior VO orientation ``R0``: ``z = R0 v_vo`` [VO units/s];
  model ``h(x) = s Rz(dpsi)^T v(x)`` with ``s = exp(lam)`` (aware) or ``s = vo_scale`` (given) and
  ``dpsi = 0``. It is applied at the middle of the frame interval (predict half a step, update,
  predict the other half), where a finite difference of positions is exact for constant acceleration.

The EKF uses central-difference Jacobians of ``f`` and ``h`` (step ``1e-6`` relative; differences of
wrapped headings are wrapped, so a step across +-pi stays a small step); the UKF is
filterpy's :class:`~filterpy.kalman.UnscentedKalmanFilter` with
:class:`~filterpy.kalman.MerweScaledSigmaPoints` (headings averaged on the circle, residuals wrapped
to ``(-pi, pi]``). filterpy's UKF draws sigma points in ``predict`` only; before every update this
module redraws them from the current ``(x, P)`` so sequential updates stay correct.

Both update the covariance in the Joseph form ``(I-KH) P (I-KH)^T + K R K^T`` of the linear filter
(:func:`bslam.fusion.base.kf_update`); the UKF with the sigma points' statistical linearisation
(:func:`statistical_linearisation`), which leaves its gain and posterior as they were in exact
arithmetic and keeps ``P`` positive where ``P - K S K^T`` cancels.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from bslam.errors import ConfigError, FusionError
from bslam.fusion.base import (
    FusionCase,
    FusionInputs,
    FusionResult,
    UpdateRecorder,
    check_method_params,
    kf_update,
    register_method,
)
from bslam.fusion.inputs import check_single_run_arrays, velocity_model_inputs
from bslam.fusion.motion_models import (
    CTRVModel,
    MotionModel,
    make_model,
    numerical_jacobian,
    statistical_linearisation,
    wrap_angle,
)
from bslam.fusion.robust import GatePolicy, gate_decision

__all__ = [
    "NonlinearConfig",
    "NonlinearResult",
    "run_nonlinear",
    "NonlinearMethod",
]


# ----------------------------------------------------------------------------- filter runs


@dataclass(frozen=True)
class NonlinearConfig:
    """Settings of :func:`run_nonlinear`.

    Parameters
    ----------
    model : ``"ctrv"`` or ``"ca"``; ``model_params`` its noise settings (see the model classes)
    filter : ``"ukf"`` or ``"ekf"``
    aware : estimate VO log-scale and heading offset (else ``vo_scale`` is taken as known)
    vo_scale : known VO scale [VO units/m] when not aware
    gnss_axes : ``"xy"`` or ``"xyz"``
    sigma_vo : VO velocity noise [m/s] (converted to VO units by the scale)
    p0 / v0 : initial position / world velocity (``None``: first GNSS fix / zeros), ``sigma_p0``, ``sigma_v0``;
        started from the frame-0 fix, the position takes that fix's covariance and the fix is not used again
    sigma_psi0_deg, sigma_omega0 : CTRV heading [deg] and turn-rate [rad/s] prior stds
    init_from_vo : with ``v0`` all zero, start the velocity from the first VO velocity (divided by the
        prior scale) and the heading std at ``sigma_dpsi0_deg + 5`` deg
    scale0, sigma_lam0, sigma_dpsi0_deg : aware priors
    alpha, beta, kappa : Merwe sigma-point parameters
    use_filterpy_class : run filterpy's ``UnscentedKalmanFilter.predict`` (a Python loop over sigma
        points) instead of the vectorised transform with the same Merwe points and weights (equal
        to round-off; slower)
    gate : GNSS :class:`~bslam.fusion.robust.GatePolicy` or None
    """

    model: str = "ctrv"
    model_params: tuple = ()
    filter: str = "ukf"
    aware: bool = False
    vo_scale: float = 1.0
    gnss_axes: str = "xyz"
    sigma_vo: float = 0.1
    p0: tuple | None = None
    sigma_p0: float = 3.0
    v0: tuple = (0.0, 0.0, 0.0)
    sigma_v0: float = 3.0
    sigma_psi0_deg: float = 180.0
    init_from_vo: bool = True
    sigma_omega0: float = 0.5
    scale0: float = 1.0
    sigma_lam0: float = 1.0
    sigma_dpsi0_deg: float = 10.0
    alpha: float = 0.5
    beta: float = 2.0
    kappa: float = 0.0
    gate: GatePolicy | None = None
    use_filterpy_class: bool = False

    def __post_init__(self):
        if self.filter not in ("ukf", "ekf"):
            raise ConfigError(f"NonlinearConfig.filter must be 'ukf' or 'ekf', got {self.filter!r}")
        if self.gnss_axes not in ("xy", "xyz"):
            raise ConfigError(f"NonlinearConfig.gnss_axes must be 'xy' or 'xyz', got {self.gnss_axes!r}")
        make_model(self.model, self.aware, **dict(self.model_params))
        for k in ("vo_scale", "sigma_vo", "sigma_p0", "sigma_v0", "scale0", "sigma_lam0", "alpha"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"NonlinearConfig.{k} must be positive, got {v!r}")

    def make_model(self) -> MotionModel:
        return make_model(self.model, self.aware, **dict(self.model_params))


@dataclass(frozen=True, eq=False)
class NonlinearResult:
    """Per-frame output of :func:`run_nonlinear`: ``x (N,n)``, ``P (N,n,n)``, world ``positions``/``velocities``."""

    t_s: np.ndarray
    x: np.ndarray
    P: np.ndarray
    names: tuple
    positions: np.ndarray
    position_cov: np.ndarray
    velocities: np.ndarray
    nis_gnss: np.ndarray
    nis_vo: np.ndarray
    gnss_rejected: np.ndarray
    innovations: dict
    config: NonlinearConfig
    time_per_step_s: float


def _circ_mean_fn(angle_idx):
    def mean(sigmas, Wm):
        x = np.dot(Wm, sigmas)
        for i in angle_idx:
            x[i] = math.atan2(np.dot(Wm, np.sin(sigmas[:, i])), np.dot(Wm, np.cos(sigmas[:, i])))
        return x

    return mean


def _residual_fn(angle_idx):
    def res(a, b):
        d = np.subtract(a, b)
        for i in angle_idx:
            d[i] = wrap_angle(d[i])
        return d

    return res




def run_nonlinear(t_s, vo_pos, gnss_pos, gnss_cov, R0=None, config: NonlinearConfig | None = None,
                  segment=None) -> NonlinearResult:
    """Run a CTRV / CA filter (UKF or EKF) on GNSS positions and VO velocities.

    Parameters
    ----------
    t_s : (N,) times [s]; vo_pos : (N,3) VO positions [VO units], NaN where missing (all NaN: no VO)
    gnss_pos : (N,3) fixes [m], NaN rows where none; gnss_cov : scalar std [m] or (N,3,3) [m^2]
    R0 : (3,3) prior VO orientation in the world (VO velocities are rotated by it); default identity
    config : :class:`NonlinearConfig`
    segment : (N,) VO tracking segment per frame (None: one); no VO velocity across a boundary, and
        the aware states re-open at each restart (:meth:`MotionModel.reopen`)
    """
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    cfg = NonlinearConfig() if config is None else config
    t, vo, g, gc = check_single_run_arrays(t_s, vo_pos, gnss_pos, gnss_cov)
    R0 = np.eye(3) if R0 is None else np.asarray(R0, dtype=np.float64)
    model = cfg.make_model()
    n = model.n
    N = len(t)
    axes = (0, 1) if cfg.gnss_axes == "xy" else (0, 1, 2)
    v_vo = np.full((N, 3), np.nan)
    v_vo[1:] = (vo[1:] - vo[:-1]) / np.diff(t)[:, None] @ R0.T  # R0 (finite difference) [VO units/s]
    starts = np.zeros(N, dtype=bool)
    if segment is not None:
        from bslam.fusion.inputs import same_segment_step, segment_starts

        v_vo[~same_segment_step(segment)] = np.nan
        starts = segment_starts(segment)
    vo_ok = np.all(np.isfinite(v_vo), axis=1)
    has_fix = np.all(np.isfinite(g), axis=1)
    policy = cfg.gate or GatePolicy(mode="none")

    # initial state
    from_fix = cfg.p0 is None and bool(has_fix[0])  # start at the frame-0 fix (not used again as an update)
    p0 = np.asarray(cfg.p0, dtype=np.float64) if cfg.p0 is not None else (g[0] if has_fix[0] else np.zeros(3))
    x = np.zeros(n)
    n0 = len(model.names)
    v_init = np.asarray(cfg.v0, dtype=np.float64)
    sig_psi = cfg.sigma_psi0_deg
    if cfg.init_from_vo and not np.any(v_init) and vo_ok[1]:
        v_init = v_vo[1] / (cfg.scale0 if cfg.aware else cfg.vo_scale)  # first VO velocity, prior scale
        sig_psi = min(sig_psi, cfg.sigma_dpsi0_deg + 5.0)
    x[:n0] = model.initial_from(p0, v_init, cfg.scale0 if cfg.aware else 1.0)
    if isinstance(model, CTRVModel):
        P0 = np.diag([cfg.sigma_p0**2] * 3 + [cfg.sigma_v0**2, math.radians(sig_psi) ** 2,
                                                cfg.sigma_omega0**2, cfg.sigma_v0**2])
    else:
        P0 = np.diag([cfg.sigma_p0**2] * 3 + [cfg.sigma_v0**2] * 3 + [1.0] * 3)
    P = np.zeros((n, n))
    P[:n0, :n0] = P0
    if from_fix:  # the fix's reported covariance on the axes it measures (sigma_p0 on the others)
        P[np.ix_(axes, axes)] = gc[0][np.ix_(axes, axes)]
    if model.aware:
        x[model.i_lam] = math.log(cfg.scale0)
        x[model.i_dpsi] = 0.0
        P[model.i_lam, model.i_lam] = cfg.sigma_lam0**2
        P[model.i_dpsi, model.i_dpsi] = math.radians(cfg.sigma_dpsi0_deg) ** 2

    def scale_of(xx):
        return math.exp(xx[model.i_lam]) if model.aware else cfg.vo_scale

    def fx(xx, dt):
        return model.f_all(xx, dt)[0]

    use_ukf = cfg.filter == "ukf"
    if use_ukf:
        kappa = cfg.kappa
        pts = MerweScaledSigmaPoints(n, alpha=cfg.alpha, beta=cfg.beta, kappa=kappa)
        ukf = UnscentedKalmanFilter(dim_x=n, dim_z=3, dt=float(t[1] - t[0]), hx=lambda s: s[:3], fx=fx, points=pts,
                                    x_mean_fn=_circ_mean_fn(model.all_angles), residual_x=_residual_fn(model.all_angles))
        ukf.x = x.copy()
        ukf.P = P.copy()
        mean_fn = _circ_mean_fn(model.all_angles)

    def predict(x, P, dt):
        Q = model.Q(x, dt)
        if use_ukf and cfg.use_filterpy_class:
            ukf.x, ukf.P = x, P
            ukf.Q = Q
            ukf.predict(dt=dt)
            return ukf.x.copy(), 0.5 * (ukf.P + ukf.P.T)
        if use_ukf:  # the same unscented transform, all sigma points at once
            sig = model.f_all(pts.sigma_points(x, P), dt)
            xm = mean_fn(sig, pts.Wm)
            d = sig - xm
            for i in model.all_angles:
                d[:, i] = wrap_angle(d[:, i])
            Pn = (pts.Wc[:, None] * d).T @ d + Q
            return xm, 0.5 * (Pn + Pn.T)
        F = numerical_jacobian(lambda X: model.f_all(X, dt), x, angle_rows=model.all_angles)
        xn = model.f_all(x, dt)[0]
        return xn, F @ P @ F.T + Q

    def update(x, P, z, Rm, hfun, dof, gated):
        if use_ukf:
            sig = pts.sigma_points(x, P)  # redraw from (x, P): filterpy only draws them in predict
            sig_h = np.atleast_2d(hfun(sig))
            zp = pts.Wm @ sig_h
            dz = sig_h - zp
            S = (pts.Wc[:, None] * dz).T @ dz + Rm
            dx = sig - x
            for i in model.all_angles:
                dx[:, i] = wrap_angle(dx[:, i])
            H, omega = statistical_linearisation(dx, dz, pts.Wc, P)
            R_eff = Rm + omega  # H P H^T + R_eff = the sigma points' S (exact algebra)
        else:
            zp = hfun(x[None])[0]
            H = numerical_jacobian(hfun, x)
            S = H @ P @ H.T + Rm
            R_eff = Rm
        y = z - zp
        d2 = float(y @ np.linalg.solve(S, y))
        acc, rs = gate_decision(np.array(d2), dof, policy if gated else GatePolicy(mode="none"))
        if not bool(acc):
            return x, P, d2, y, S, False
        if float(rs) != 1.0:
            S = S + (float(rs) - 1.0) * Rm
            R_eff = R_eff + (float(rs) - 1.0) * Rm
        # Joseph form, the linear filter's update: (I-KH) P (I-KH)^T + K R K^T stays positive where the
        # short form P - K S K^T cancels (a precise fix against a wide prior)
        xn, Pn, _ = kf_update(x[None], P[None], y[None], H[None], R_eff[None], np.ones(1, dtype=bool))
        xn = xn[0]
        for i in model.all_angles:
            xn[i] = wrap_angle(xn[i])
        return xn, Pn[0], d2, y, S, True

    out_x = np.empty((N, n))
    out_P = np.empty((N, n, n))
    nis_g = np.full(N, np.nan)
    nis_v = np.full(N, np.nan)
    rej = np.zeros(N, dtype=bool)
    inn = {"gps": [], "vo_velocity": []}
    t0 = time.perf_counter()
    for k in range(N):
        if k > 0:
            dt = t[k] - t[k - 1]
            if vo_ok[k]:
                x, P = predict(x, P, 0.5 * dt)
                s = scale_of(x)
                Rm = (s * cfg.sigma_vo) ** 2 * np.eye(3)
                x, P, d2, y, S, _ = update(x, P, v_vo[k], Rm, lambda X: model.h_vo(X, cfg.vo_scale), 3, False)
                nis_v[k] = d2
                inn["vo_velocity"].append((k, y, S, True))
                x, P = predict(x, P, 0.5 * dt)
            else:
                x, P = predict(x, P, dt)
            if starts[k]:  # VO restart: new VO frame and scale
                x, P = model.reopen(x, P, cfg.scale0, cfg.sigma_lam0, math.radians(cfg.sigma_dpsi0_deg), cfg.sigma_v0)
        if has_fix[k] and not (k == 0 and from_fix):
            Rm = gc[k][np.ix_(axes, axes)]
            x, P, d2, y, S, ok = update(x, P, g[k, list(axes)], Rm, lambda X: model.h_gnss(X, axes), len(axes), True)
            nis_g[k] = d2
            rej[k] = not ok
            inn["gps"].append((k, y, S, ok))
        if not np.all(np.isfinite(x)):
            raise FusionError(f"{cfg.model}/{cfg.filter} diverged at frame {k} (t = {t[k]:.3f} s)")
        out_x[k] = x
        out_P[k] = P
    elapsed = time.perf_counter() - t0
    pos = out_x[:, :3]
    vel = model.velocity(out_x)
    return NonlinearResult(t, out_x, out_P, model.all_names, pos, out_P[:, :3, :3], vel, nis_g, nis_v, rej, inn, cfg,
                           elapsed / N)


# ----------------------------------------------------------------------------- fusion-case adapter

_NL_KEYS = {"model", "filter", "aware", "vo_scale", "sigma_vo", "sigma_p0", "sigma_v0", "sigma_psi0_deg",
            "sigma_omega0", "init_from_vo", "scale0", "sigma_lam0", "sigma_dpsi0_deg", "alpha", "beta", "kappa", "model_params", "use_filterpy_class",
            "sigma_gps_m", "gate", "gate_prob", "orientation0", "orientation0_min_dist_m"}


class NonlinearMethod:
    """Registered methods ``"ctrv_ukf"``, ``"ctrv_ekf"``, ``"ca_ukf"``, ``"ca_ekf"`` (and ``"nonlinear"``).

    ``case.vo``: ``"velocity"`` or ``"none"``; ``case.gps``: ``"xy"``/``"xyz"``. ``case.params``: the
    :class:`NonlinearConfig` fields (``model_params`` a dict), ``sigma_gps_m`` (None: reported
    covariance), ``gate`` / ``gate_prob``.
    """

    def __init__(self, case: FusionCase, model: str | None = None, filt: str | None = None):
        p = check_method_params("nonlinear", case.params, _NL_KEYS, gps=case.gps, gps_allowed=("xy", "xyz"),
                                vo=case.vo, vo_allowed=("velocity", "none"))
        gate = p.pop("gate", "none")
        for k in ("orientation0", "orientation0_min_dist_m"):  # read by fusion_arrays from case.params
            p.pop(k, None)
        gate_prob = float(p.pop("gate_prob", 0.999))
        self.sigma_gps = p.pop("sigma_gps_m", None)
        if model is not None:
            p["model"] = model
        if filt is not None:
            p["filter"] = filt
        p["model_params"] = tuple(sorted(dict(p.get("model_params", {})).items()))
        self.config = NonlinearConfig(gnss_axes=case.gps, gate=None if gate == "none" else GatePolicy(gate, gate_prob),
                                      **p)
        self.case = case

    def run(self, inputs: FusionInputs) -> FusionResult:
        a, vo, cfg, cov = velocity_model_inputs(inputs, self.case, self.config, self.sigma_gps)
        r = run_nonlinear(a["t_s"], vo, a["gnss_pos"], cov, R0=a["R0"], config=cfg, segment=a["segment"])
        rec = UpdateRecorder()
        for sensor, rows in r.innovations.items():
            for k, y, S, ok in rows:
                rec.add(sensor, k, float(r.t_s[k]), y, S, accepted=ok)
        name = f"{cfg.model}_{cfg.filter}"
        extras = {"time_per_step_s": r.time_per_step_s, "gps_rejected": int(r.gnss_rejected.sum())}
        model = cfg.make_model()
        if model.aware:
            extras["scale"] = np.exp(r.x[:, model.i_lam])
            extras["yaw_deg"] = np.degrees(r.x[:, model.i_dpsi])
            extras["scale_final"] = float(extras["scale"][-1])
            extras["yaw_final_deg"] = float(extras["yaw_deg"][-1])
        return FusionResult(
            t_s=r.t_s, state=r.x, covariance=r.P, state_names=r.names, positions_world=r.positions,
            position_covariance=r.position_cov, velocities_world=r.velocities, updates=rec.finish(),
            method=name, case=self.case.name, extras=extras,
            meta={"config": repr(cfg), "orientation0": a["orientation0"]},
        )


def _factory(model, filt):
    def make(case):
        return NonlinearMethod(case, model, filt)

    return make


register_method("nonlinear", NonlinearMethod)
for _m in ("ctrv", "ca"):
    for _f in ("ukf", "ekf"):
        register_method(f"{_m}_{_f}", _factory(_m, _f))
