"""Nonlinear motion models for turning vehicles (CTRV, CA), batched, with an optional VO-frame augmentation.

The filters that run them (EKF, UKF) are :mod:`bslam.fusion.nonlinear`; the particle filter
(:mod:`bslam.fusion.particle`) uses them too.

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
"""

from __future__ import annotations

import math

import numpy as np

from bslam.errors import ConfigError

__all__ = ["MotionModel", "CTRVModel", "CAModel", "make_model", "numerical_jacobian", "statistical_linearisation",
           "wrap_angle"]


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
    depend on the scale (the scale is seen only through the GNSS, as in :mod:`bslam.fusion.aware_model`):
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
