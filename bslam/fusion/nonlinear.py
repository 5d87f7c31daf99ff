"""Nonlinear motion models for turning vehicles, as EKF and UKF (filterpy, Merwe sigma points).

Models (world frame, Z up, SI units):

**CTRV** — constant turn rate and velocity, state ``[px, py, pz, v, psi, omega, vz]`` (horizontal
speed ``v`` [m/s] along heading ``psi`` [rad], turn rate ``omega`` [rad/s], vertical velocity)::

    px' = px + v/omega (sin(psi + omega dt) - sin psi)       (omega -> 0:  px + v cos(psi) dt)
    py' = py + v/omega (cos psi - cos(psi + omega dt))       (omega -> 0:  py + v sin(psi) dt)
    psi' = psi + omega dt,   v' = v,  omega' = omega,  pz' = pz + vz dt,  vz' = vz

  Process noise: white longitudinal acceleration ``sigma_a``, yaw acceleration ``sigma_yawacc``,
  vertical acceleration ``sigma_az`` entering through ``G`` (``Q = G diag(sigma^2) G^T / dt`` per unit
  time, i.e. piecewise-constant accelerations over the step)::

      d[px, py] = dt^2/2 (cos psi, sin psi) a,  d v = dt a,  d psi = dt^2/2 alpha,  d omega = dt alpha,
      d pz = dt^2/2 a_z,  d vz = dt a_z

**CA** — constant acceleration, state ``[p (3), v (3), a (3)]``, white jerk of PSD ``sigma_jerk^2``
(continuous-time ``Q`` per axis ``q [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2], [dt^3/6, dt^2/2, dt]]``).

Optionally (``aware=True``) the state is augmented with the VO log-scale ``lam`` (VO units per
metre) and a heading offset ``dpsi`` of the VO frame, both random walks, as in
:mod:`bslam.fusion.aware_ekf`.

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
(:mod:`bslam.fusion.aware_ekf`); the UKF with the sigma points' statistical linearisation
(:func:`statistical_linearisation`), which leaves its gain and posterior as they were in exact
arithmetic and keeps ``P`` positive where ``P - K S K^T`` cancels.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from bslam.errors import ConfigError, FusionError
from bslam.fusion.aware_ekf import check_single_run_arrays
from bslam.fusion.base import (
    FusionCase,
    FusionInputs,
    FusionResult,
    UpdateRecorder,
    check_method_params,
    kf_update,
    register_method,
)
from bslam.fusion.robust import GatePolicy, gate_decision

__all__ = [
    "MotionModel",
    "CTRVModel",
    "CAModel",
    "make_model",
    "NonlinearConfig",
    "NonlinearResult",
    "run_nonlinear",
    "numerical_jacobian",
    "statistical_linearisation",
    "wrap_angle",
    "NonlinearMethod",
]


def wrap_angle(a):
    """Angles wrapped to ``(-pi, pi]``."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=np.float64), 2.0 * np.pi)


def numerical_jacobian(fun, x, eps: float = 1e-6, angle_rows=()) -> np.ndarray:
    """Central-difference Jacobian ``d fun / d x`` ``(m, n)`` at ``x (n,)`` (step ``eps max(1, |x_i|)``).

    ``angle_rows``: outputs that are angles wrapped inside ``fun``; their differences are wrapped to
    ``(-pi, pi]`` (else a step across +-pi differences ``-pi - pi`` and gives an entry ``~ -pi / h``).
    """
    x = np.asarray(x, dtype=np.float64)
    n = x.size
    h = eps * np.maximum(1.0, np.abs(x))
    X = np.repeat(x[None], 2 * n, axis=0)
    X[np.arange(n), np.arange(n)] += h
    X[n + np.arange(n), np.arange(n)] -= h
    Y = fun(X)  # batched evaluation: (2n, m)
    D = Y[:n] - Y[n:]
    rows = list(angle_rows)
    if rows:
        D[:, rows] = wrap_angle(D[:, rows])
    return (D / (2.0 * h[:, None])).T


def statistical_linearisation(dx, dz, Wc, P) -> tuple[np.ndarray, np.ndarray]:
    """The linear model ``z ~ H x + e`` that sigma points ``dx (L,n)`` (about the mean, angles wrapped)
    and their measurement deviations ``dz (L,m)`` (about the predicted measurement) imply.

    ``H = Pxz^T P^-1`` (``Pxz = sum_i Wc_i dx_i dz_i^T``) and ``Omega = sum_i Wc_i r_i r_i^T`` with
    ``r_i = dz_i - H dx_i`` (the part of ``h`` no linear map explains; zero for a linear ``h``), made
    positive semi-definite. ``H P H^T + Omega`` is the sigma points' ``Pzz``, so a Kalman update with
    ``(H, R + Omega)`` has the UKF's gain and posterior, and can be written in the Joseph form.
    Returns ``H (m,n)``, ``Omega (m,m)``.
    """
    Pxz = (Wc[:, None] * dx).T @ dz
    H = np.linalg.solve(P, Pxz).T
    r = dz - dx @ H.T
    om = (Wc[:, None] * r).T @ r
    w, V = np.linalg.eigh(0.5 * (om + om.T))
    return H, (V * np.maximum(w, 0.0)) @ V.T


# ----------------------------------------------------------------------------- models


def _rz(a) -> np.ndarray:
    """Rotations about +Z ``(M,3,3)`` by angles ``a (M,)``."""
    a = np.atleast_1d(a)
    c, sn = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0] = c
    R[..., 0, 1] = -sn
    R[..., 1, 0] = sn
    R[..., 1, 1] = c
    R[..., 2, 2] = 1.0
    return R


class MotionModel:
    """Base class of the motion models; all methods are batched over rows of ``X (M, n)``.

    In ``aware`` mode the state gets ``[lam, dpsi]`` appended and the model's velocity-like states
    are kept **in VO units, in the VO's (yaw-offset) axes**, so the VO velocity measurement does not
    depend on the scale (the scale is seen only through the GNSS, as in :mod:`bslam.fusion.aware_ekf`):
    world velocity ``v = Rz(dpsi) u / s``.
    """

    names: tuple = ()
    angle_idx: tuple = ()
    pos_idx = (0, 1, 2)

    def __init__(self, aware: bool = False, sigma_lam_m: float = 0.003, sigma_dpsi_t: float = 1e-4):
        self.aware = bool(aware)
        self.sigma_lam_m = float(sigma_lam_m)
        self.sigma_dpsi_t = float(sigma_dpsi_t)
        base = len(self.names)
        self.i_lam = base if self.aware else None
        self.i_dpsi = base + 1 if self.aware else None
        self.all_names = self.names + (("log_scale", "dpsi") if self.aware else ())
        self.all_angles = self.angle_idx + ((self.i_dpsi,) if self.aware else ())

    @property
    def n(self) -> int:
        return len(self.all_names)

    def _s_dpsi(self, X):
        if not self.aware:
            return np.ones(len(X)), np.zeros(len(X))
        return np.exp(X[:, self.i_lam]), X[:, self.i_dpsi]

    def f_all(self, X, dt):
        """Transition ``(M, n)`` of states ``X (M, n)`` over ``dt``; ``lam``, ``dpsi`` are random walks."""
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        s, dpsi = self._s_dpsi(X)
        out = X.copy()
        out[:, : len(self.names)] = self._f(X[:, : len(self.names)], dt, s, dpsi)
        return out

    def velocity(self, X):
        """World velocities ``(M, 3)`` [m/s]."""
        X = np.atleast_2d(X)
        s, dpsi = self._s_dpsi(X)
        return self._velocity(X, s, dpsi)

    def h_gnss(self, X, axes):
        return np.atleast_2d(X)[:, list(axes)]

    def h_vo(self, X, vo_scale: float = 1.0):
        """VO velocity in world-rotated VO axes [VO units/s] ``(M, 3)``: ``s Rz(dpsi)^T v``."""
        X = np.atleast_2d(X)
        if not self.aware:
            return vo_scale * self._velocity(X, np.ones(len(X)), np.zeros(len(X)))
        return self._vo_aware(X)

    def Q(self, x, dt) -> np.ndarray:
        """Process noise ``(n, n)`` over ``dt`` at state ``x``: world-unit core noise mapped by ``T``."""
        n0 = len(self.names)
        Q = np.zeros((self.n, self.n))
        Qc = self._q_core(x, dt)
        if self.aware:
            s, dpsi = self._s_dpsi(np.atleast_2d(x))
            T = self._to_aware(float(s[0]), float(dpsi[0]))
            Qc = T @ Qc @ T.T
            speed = float(np.linalg.norm(self.velocity(x[None])[0]))
            Q[self.i_lam, self.i_lam] = self.sigma_lam_m**2 * speed * dt
            Q[self.i_dpsi, self.i_dpsi] = self.sigma_dpsi_t**2 * dt
        Q[:n0, :n0] = Qc
        return Q

    #: core states in VO units / VO axes in aware mode (re-expressed at a VO restart)
    vo_like: tuple = ()

    def reopen(self, x, P, scale0: float, sigma_lam0: float, sigma_dpsi0_rad: float, sigma_v0: float):
        """Re-open the VO-frame states at a VO restart (aware mode): ``(x', P')``.

        ``lam``, ``dpsi`` restart at their priors (``log scale0``, 0); the VO-unit core states are
        re-expressed in the new scale and axes (``_reexpress``) and get the prior variance
        ``(scale0 sigma_v0)^2`` added; ``P' = F P F^T + Q`` with ``F`` the map's Jacobian.
        """
        if not self.aware:
            return x, P
        n0 = len(self.names)

        def g(X):
            X = np.atleast_2d(X)
            out = X.copy()
            s, dpsi = self._s_dpsi(X)
            out[:, :n0] = self._reexpress(X[:, :n0], s, dpsi, scale0)
            out[:, self.i_lam] = math.log(scale0)
            out[:, self.i_dpsi] = 0.0
            return out

        F = numerical_jacobian(g, x)
        xn = g(x)[0]
        q = np.zeros(self.n)
        q[self.i_lam] = sigma_lam0**2
        q[self.i_dpsi] = sigma_dpsi0_rad**2
        q[list(self.vo_like)] = (scale0 * sigma_v0) ** 2
        Pn = F @ P @ F.T + np.diag(q)
        return xn, 0.5 * (Pn + Pn.T)


class CTRVModel(MotionModel):
    """Constant turn rate and velocity (see module docstring).

    Aware mode: ``v`` and ``vz`` are in VO units per second (world speed ``v / s``); the heading
    ``psi`` stays the world heading, so the VO sees the heading ``psi - dpsi``.
    """

    names = ("px", "py", "pz", "v", "psi", "omega", "vz")
    angle_idx = (4,)
    vo_like = (3, 6)

    def _reexpress(self, X, s, dpsi, s_new):
        out = X.copy()
        out[:, 3] *= s_new / s  # speed and vertical velocity in the new VO units; psi is the world heading
        out[:, 6] *= s_new / s
        return out

    def __init__(self, sigma_a: float = 0.5, sigma_yawacc: float = 0.5, sigma_az: float = 0.2, **kw):
        super().__init__(**kw)
        self.sigma_a, self.sigma_yawacc, self.sigma_az = float(sigma_a), float(sigma_yawacc), float(sigma_az)

    def _f(self, X, dt, s, dpsi):
        px, py, pz, v, psi, om, vz = X.T
        vw, vzw = v / s, vz / s
        small = np.abs(om) < 1e-6
        oms = np.where(small, 1.0, om)
        psi2 = psi + om * dt
        dx = np.where(small, vw * np.cos(psi) * dt, vw / oms * (np.sin(psi2) - np.sin(psi)))
        dy = np.where(small, vw * np.sin(psi) * dt, vw / oms * (np.cos(psi) - np.cos(psi2)))
        return np.stack([px + dx, py + dy, pz + vzw * dt, v, wrap_angle(psi2), om, vz], axis=1)

    def _velocity(self, X, s, dpsi):
        return np.stack([X[:, 3] * np.cos(X[:, 4]), X[:, 3] * np.sin(X[:, 4]), X[:, 6]], axis=1) / s[:, None]

    def _vo_aware(self, X):
        h = X[:, 4] - X[:, self.i_dpsi]
        return np.stack([X[:, 3] * np.cos(h), X[:, 3] * np.sin(h), X[:, 6]], axis=1)

    def _to_aware(self, s, dpsi):
        return np.diag([1.0, 1.0, 1.0, s, 1.0, 1.0, s])

    def _q_core(self, x, dt):
        psi = x[4]
        G = np.zeros((7, 3))
        G[0, 0] = 0.5 * dt**2 * math.cos(psi)
        G[1, 0] = 0.5 * dt**2 * math.sin(psi)
        G[3, 0] = dt
        G[4, 1] = 0.5 * dt**2
        G[5, 1] = dt
        G[2, 2] = 0.5 * dt**2
        G[6, 2] = dt
        # piecewise-constant accelerations over dt with variance sigma^2 / dt (PSD sigma^2)
        W = np.diag([self.sigma_a**2, self.sigma_yawacc**2, self.sigma_az**2]) / dt
        return G @ W @ G.T

    def initial_from(self, p, v, s: float = 1.0):
        """Core state from a position and a world velocity (``s``: VO scale, aware mode)."""
        v = np.asarray(v, dtype=np.float64)
        return np.array([p[0], p[1], p[2], s * math.hypot(v[0], v[1]), math.atan2(v[1], v[0]), 0.0, s * v[2]])


class CAModel(MotionModel):
    """Constant acceleration with white jerk (see module docstring).

    Aware mode: velocity and acceleration are in VO units in the yaw-offset VO axes:
    ``v_world = Rz(dpsi) u / s``, ``p' = p + Rz(dpsi) (u dt + a dt^2/2) / s``.
    """

    names = ("x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az")
    angle_idx = ()
    vo_like = (3, 4, 5, 6, 7, 8)

    def _reexpress(self, X, s, dpsi, s_new):
        out = X.copy()  # u' = s_new Rz(0)^T Rz(dpsi) u / s  (velocity and acceleration)
        M = (s_new / s)[:, None, None] * _rz(dpsi)
        out[:, 3:6] = np.einsum("mij,mj->mi", M, X[:, 3:6])
        out[:, 6:9] = np.einsum("mij,mj->mi", M, X[:, 6:9])
        return out

    def __init__(self, sigma_jerk: float = 1.0, **kw):
        super().__init__(**kw)
        self.sigma_jerk = float(sigma_jerk)

    def _f(self, X, dt, s, dpsi):
        p, v, a = X[:, 0:3], X[:, 3:6], X[:, 6:9]
        d = v * dt + 0.5 * a * dt**2
        if self.aware:
            d = np.einsum("mij,mj->mi", _rz(dpsi), d) / s[:, None]
        return np.concatenate([p + d, v + a * dt, a], axis=1)

    def _velocity(self, X, s, dpsi):
        v = X[:, 3:6]
        if self.aware:
            v = np.einsum("mij,mj->mi", _rz(dpsi), v) / s[:, None]
        return v

    def _vo_aware(self, X):
        return np.array(X[:, 3:6])

    def _to_aware(self, s, dpsi):
        T = np.eye(9)
        M = s * _rz(dpsi)[0].T
        T[3:6, 3:6] = M
        T[6:9, 6:9] = M
        return T

    def _q_core(self, x, dt):
        q = self.sigma_jerk**2
        blk = q * np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                            [dt**3 / 6, dt**2 / 2, dt]])
        Q = np.zeros((9, 9))
        for i in range(3):
            idx = [i, i + 3, i + 6]
            Q[np.ix_(idx, idx)] = blk
        return Q

    def initial_from(self, p, v, s: float = 1.0):
        return np.concatenate([p, s * np.asarray(v, dtype=np.float64), np.zeros(3)])


def make_model(name: str, aware: bool = False, **params) -> MotionModel:
    """``"ctrv"`` or ``"ca"`` with its noise parameters (and the aware augmentation's random walks)."""
    if name == "ctrv":
        return CTRVModel(aware=aware, **params)
    if name == "ca":
        return CAModel(aware=aware, **params)
    raise ConfigError(f"unknown motion model {name!r}; known: 'ctrv', 'ca'")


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
        from bslam.fusion.aware_ekf import velocity_model_inputs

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
