"""The aware EKF's state model and its process and measurement models, as pure functions.

The scale- and alignment-aware EKF fuses monocular VO in its own frame with GNSS in the world.
This module holds its state layout (:class:`AwareLayout`), settings (:class:`AwareEKFConfig`) and every
model as a plain function of arrays with its equations beside the lines that compute them; the filter
object and the loop over frames are :mod:`bslam.fusion.aware_filter`, the registered fusion method
``"aware_ekf"`` is :mod:`bslam.fusion.aware_ekf`.

The paper's linear filter needs the VO already in world axes at world scale. This filter instead
estimates the VO-to-world similarity online, from GNSS alone.

State (see :class:`AwareLayout`)::

    x = [p (3), u (3), lam, phi (1 or 3), t (3, only for VO position updates)]

* ``p`` — camera position in the world [m] (Z up),
* ``u`` — camera velocity **in the VO frame, in VO units per second**, so the VO velocity
  measurement is linear and never biases the scale (a state holding the world velocity makes the
  VO measurement the bilinear product ``s R^T v``, whose EKF linearisation drags the scale
  estimate away from the truth before any GNSS fix has seen it),
* ``lam = log s`` — log of the VO scale ``s`` in **VO units per metre** (the convention of
  :mod:`bslam.fusion.synthetic`: a VO with ``s = 0.5`` reports half-size motion),
* ``phi`` — rotation correction of the VO frame: ``R_world_vo = Exp(phi) R0`` with ``R0`` a known
  prior orientation of the VO frame (for DSO: the first camera's orientation, CV axes, so "up" is
  the VO frame's -y). ``rotation="yaw"`` estimates only the heading, ``phi = (0, 0, psi)``;
  ``rotation="full"`` all three components,
* ``t`` — world position of the VO origin [m] (needed only when VO *positions* are fused),
* ``kap`` — drift rate of ``lam`` per metre travelled (``scale_rate=True``, default):
  ``lam' = lam + kap |v| dt``.

The world velocity is ``v = R u / s``. Process model (:func:`process_model`): constant velocity,
``p' = p + dt R u / s``, ``u' = u``, with white world acceleration of PSD ``q = sigma_acc^2``, and
random walks on ``lam``, ``phi``, ``t`` whose variance grows with time and with the distance
travelled (VO scale drifts per metre): ``var(w_lam) = sigma_lam_t^2 dt + sigma_lam_m^2 |v| dt``.

Measurements:

* VO velocity, finite difference of VO positions [VO units/s]: ``z = u + n`` (linear), applied at
  the *middle* of the frame interval (the filter predicts half a step, updates, then predicts the
  other half), where a finite difference is exact for constant acceleration.
* VO position [VO units]: ``z = s R^T (p - t)``, with ``dz/dp = s R^T``, ``dz/dt = -s R^T``,
  ``dz/dlam = z``, ``dz/dphi = s R^T [p - t]x J_l(phi) E`` (iterated EKF update).
* GNSS position in the world: ``z = p[axes]`` (linear), ``axes`` = xy (as in the paper) or xyz.

The scale and rotation are seen only through the GNSS: the process Jacobian couples them into the
position (``dp'/dlam = -dt v``, ``dp'/dphi = -dt [v]x J_l E``).

The VO noise is specified in metres (position) or metres per second (velocity) and converted to
VO units with the current scale estimate: ``R_vo = s^2 sigma^2 I``.

``J_l`` is the left Jacobian of SO(3): ``Exp(phi + d) = Exp(J_l(phi) d) Exp(phi)`` to first order.

Observability: on a straight path at constant velocity the rotation about the direction of travel
(roll of the VO frame, estimated only with ``rotation="full"``) cannot be seen, whatever the GNSS;
heading and scale are seen through the GNSS displacement but only to ``sigma_gnss / distance``. The
reported covariances (``scale_std``, ``rot_std_deg``) show when they become well determined — after
the first turn, typically.

Everything is vectorised over a leading batch axis ``B`` (independent Monte Carlo runs on the same
time grid): states ``x (B,n)``, covariances ``P (B,n,n)``, Jacobians ``(B,m,n)``. Units: metres, seconds,
radians, VO units (the VO's own length unit) where marked.
"""


from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bslam import geometry as geo
from bslam.errors import ConfigError, InputError
from bslam.fusion.robust import GatePolicy

__all__ = [
    "AwareLayout",
    "AwareEKFConfig",
    "skew",
    "left_jacobian_so3",
    "vo_rotation",
    "world_velocity",
    "velocity_jacobian",
    "process_model",
    "reopen_vo_frame",
    "vo_velocity_model",
    "vo_position_model",
    "vo_noise",
    "gnss_axes",
    "gnss_model",
    "initial_state",
    "state_names",
]


# ----------------------------------------------------------------------------- small math


def skew(u) -> np.ndarray:
    """Cross-product matrices ``[u]x (..., 3, 3)`` with ``[u]x w = u x w``."""
    u = np.asarray(u, dtype=np.float64)
    K = np.zeros(u.shape[:-1] + (3, 3))
    K[..., 0, 1] = -u[..., 2]
    K[..., 0, 2] = u[..., 1]
    K[..., 1, 0] = u[..., 2]
    K[..., 1, 2] = -u[..., 0]
    K[..., 2, 0] = -u[..., 1]
    K[..., 2, 1] = u[..., 0]
    return K


def left_jacobian_so3(phi) -> np.ndarray:
    """Left Jacobian of SO(3), ``J_l = I + (1-cos t)/t^2 K + (t - sin t)/t^3 K^2`` with ``K = [phi]x``."""
    phi = np.asarray(phi, dtype=np.float64)
    th = np.linalg.norm(phi, axis=-1)
    K = skew(phi)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ths - np.sin(ths)) / ths**3)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


_EZ = np.array([[0.0], [0.0], [1.0]])


# ----------------------------------------------------------------------------- layout and config


@dataclass(frozen=True)
class AwareLayout:
    """Index layout of the aware state vector (see module docstring)."""

    rotation: str = "yaw"
    translation: bool = False
    scale_rate: bool = False

    def __post_init__(self):
        if self.rotation not in ("yaw", "full"):
            raise ConfigError(f"rotation must be 'yaw' or 'full', got {self.rotation!r}")

    @property
    def n_rot(self) -> int:
        return 1 if self.rotation == "yaw" else 3

    @property
    def p(self) -> slice:
        return slice(0, 3)

    @property
    def u(self) -> slice:
        """Velocity in the VO frame [VO units/s]."""
        return slice(3, 6)

    @property
    def lam(self) -> int:
        return 6

    @property
    def rot(self) -> slice:
        return slice(7, 7 + self.n_rot)

    @property
    def t(self) -> slice | None:
        return slice(7 + self.n_rot, 10 + self.n_rot) if self.translation else None

    @property
    def kap(self) -> int | None:
        """Index of the log-scale drift rate per metre (``None`` without ``scale_rate``)."""
        return 7 + self.n_rot + (3 if self.translation else 0) if self.scale_rate else None

    @property
    def n(self) -> int:
        return 7 + self.n_rot + (3 if self.translation else 0) + (1 if self.scale_rate else 0)

    def phi3(self, x) -> np.ndarray:
        """Rotation vectors ``(..., 3)`` of the correction ``Exp(phi)``."""
        x = np.asarray(x)
        if self.rotation == "yaw":
            out = np.zeros(x.shape[:-1] + (3,))
            out[..., 2] = x[..., 7]
            return out
        return np.array(x[..., 7:10])

    def embed(self) -> np.ndarray:
        """``E (3, n_rot)`` mapping the rotation states into a rotation vector."""
        return np.eye(3)[:, [2]] if self.rotation == "yaw" else np.eye(3)


@dataclass(frozen=True)
class AwareEKFConfig:
    """Settings of the aware EKF (units in brackets).

    Parameters
    ----------
    rotation : ``"yaw"`` (heading only, the first camera's orientation otherwise known) or ``"full"``
    vo_measurement : ``"velocity"`` (finite differences of VO positions; robust to scale drift; the
        recommended mode) or ``"position"`` (adds the translation ``t`` to the state; meant for VO without
        scale drift: a drifting scale moves every earlier VO position, which the model ``s R^T (p - t)``
        with independent random walks on ``lam`` and ``t`` does not represent, so it degrades badly then)
    gnss_axes : ``"xy"`` (as in the paper) or ``"xyz"``
    sigma_acc : white-noise acceleration PSD square root [m/s^2/sqrt(Hz)]
    sigma_vo : VO measurement noise per axis: [m/s] for velocity, [m] for position (converted to VO
        units with the scale estimate)
    sigma_vo_rel : extra VO velocity noise proportional to the speed [fraction], combined in quadrature
    sigma_lam_t, sigma_lam_m : log-scale random walk per sqrt(second) and per sqrt(metre travelled)
    sigma_rot_t : rotation random walk [rad/sqrt(s)]
    sigma_trans_t, sigma_trans_m : translation random walk [m/sqrt(s)], [m/sqrt(m)] (position mode:
        absorbs VO position drift)
    scale_rate : add the log-scale drift rate per metre ``kap`` to the state, ``lam' = lam + kap |v| dt``
        (a monocular VO's scale drifts steadily; a plain random walk lags behind such a ramp)
    sigma_kappa_m, sigma_kappa0 : random walk of ``kap`` [1/m per sqrt(m)] and its prior std [1/m]
    p0, sigma_p0 : initial position [m] and its std [m]; ``p0 = None``: a run with a fix at frame 0 starts
        at that fix with its reported covariance (``sigma_p0`` on the axes it does not measure) and does not
        use it again as an update; a run without one starts at zeros with ``sigma_p0``
    v0, sigma_v0 : initial velocity [m/s] and std [m/s]
    scale0, sigma_lam0 : initial VO scale [VO units/m] and std of its logarithm
    rot0_deg, sigma_rot0_deg : initial rotation correction (yaw: a scalar, full: a rotation vector)
        [deg] and its std [deg]
    sigma_t0 : std of the initial VO-origin translation [m] (position mode; mean = initial position)
    gate : :class:`~bslam.fusion.robust.GatePolicy` for GNSS updates (``None``: no gating)
    gate_vo : gating policy for VO updates (``None``: none)
    iterations : Gauss-Newton iterations of the (iterated) EKF update for VO measurements (1 = EKF)
    """

    rotation: str = "yaw"
    vo_measurement: str = "velocity"
    gnss_axes: str = "xyz"
    sigma_acc: float = 0.5
    sigma_vo: float = 0.1
    sigma_vo_rel: float = 0.0
    sigma_lam_t: float = 0.0
    sigma_lam_m: float = 0.001
    sigma_rot_t: float = 1e-4
    sigma_trans_t: float = 0.0
    sigma_trans_m: float = 0.01
    scale_rate: bool = True
    sigma_kappa_m: float = 1e-5
    sigma_kappa0: float = 1e-3
    p0: tuple | None = None
    sigma_p0: float = 3.0
    v0: tuple = (0.0, 0.0, 0.0)
    sigma_v0: float = 3.0
    scale0: float = 1.0
    sigma_lam0: float = 1.0
    rot0_deg: float | tuple = 0.0
    sigma_rot0_deg: float = 10.0
    sigma_t0: float = 3.0
    gate: GatePolicy | None = None
    gate_vo: GatePolicy | None = None
    iterations: int = 3

    def __post_init__(self):
        if self.vo_measurement not in ("velocity", "position"):
            raise ConfigError(f"vo_measurement must be 'velocity' or 'position', got {self.vo_measurement!r}")
        if self.gnss_axes not in ("xy", "xyz"):
            raise ConfigError(f"gnss_axes must be 'xy' or 'xyz', got {self.gnss_axes!r}")
        AwareLayout(self.rotation)
        for k in ("sigma_acc", "sigma_vo", "sigma_vo_rel", "sigma_lam_t", "sigma_lam_m", "sigma_rot_t",
                  "sigma_kappa_m", "sigma_kappa0",
                  "sigma_trans_t", "sigma_trans_m", "sigma_p0", "sigma_v0", "sigma_lam0", "sigma_rot0_deg",
                  "sigma_t0"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"AwareEKFConfig.{k} must be finite and >= 0, got {v!r}")
        for k in ("sigma_vo", "sigma_p0", "sigma_v0", "sigma_lam0", "sigma_rot0_deg"):
            if getattr(self, k) <= 0:
                raise ConfigError(f"AwareEKFConfig.{k} must be > 0")
        if not (self.scale0 > 0 and math.isfinite(self.scale0)):
            raise ConfigError(f"AwareEKFConfig.scale0 must be positive, got {self.scale0!r}")
        if int(self.iterations) < 1:
            raise ConfigError(f"AwareEKFConfig.iterations must be >= 1, got {self.iterations!r}")

    @property
    def layout(self) -> AwareLayout:
        return AwareLayout(self.rotation, self.vo_measurement == "position", self.scale_rate)


# ----------------------------------------------------------------------------- models (pure)


def world_velocity(x, layout: AwareLayout, R0) -> np.ndarray:
    """World velocities ``v = R u / s`` ``(B,3)`` [m/s] of states ``x (B,n)``."""
    x = np.atleast_2d(x)
    R, _ = vo_rotation(x, layout, R0)
    return np.exp(-x[:, layout.lam])[:, None] * np.einsum("bij,bj->bi", R, x[:, layout.u])


def process_model(x, dt: float, layout: AwareLayout, cfg: AwareEKFConfig, R0):
    """Propagate states ``x (B,n)`` over ``dt`` [s]: returns ``x' (B,n)``, Jacobian ``F (B,n,n)``, ``Q (B,n,n)``.

    ``R0`` (3,3) is the prior VO orientation (``R = Exp(phi) R0``, :func:`vo_rotation`).

    ``p' = p + dt R u / s`` (world position from the VO-frame velocity), everything else constant
    (random walks). Jacobians, with ``w = R u / s``::

        dp'/du = dt R / s,   dp'/dlam = -dt w,   dp'/dphi = -dt [w]x J_l(phi) E

    Process noise: white world acceleration of PSD ``q = sigma_acc^2`` in the ``(p, v)`` blocks
    ``q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``, mapped to ``u = M v``, ``M = s R^T``:
    ``Q_pu = q dt^2/2 M^T``, ``Q_uu = q dt M M^T = q dt s^2 I``; log-scale, rotation and
    translation random walks grow with time and with the distance ``|w| dt`` travelled.
    """
    x = np.atleast_2d(x)
    B, n = x.shape
    s = np.exp(x[:, layout.lam])
    R, J = vo_rotation(x, layout, R0)
    w = np.einsum("bij,bj->bi", R, x[:, layout.u]) / s[:, None]  # world velocity
    xn = x.copy()
    xn[:, 0:3] = x[:, 0:3] + dt * w  # p' = p + dt R u / s
    F = np.broadcast_to(np.eye(n), (B, n, n)).copy()
    F[:, 0:3, layout.u] = dt * R / s[:, None, None]  # dp'/du = dt R / s
    F[:, 0:3, layout.lam] = -dt * w  # dp'/dlam = -dt w
    F[:, 0:3, layout.rot] = -dt * skew(w) @ J  # dp'/dphi = -dt [w]x J_l E
    q = cfg.sigma_acc**2
    Q = np.zeros((B, n, n))
    i3 = np.arange(3)
    Q[:, i3, i3] = q * dt**3 / 3.0  # Q_pp = q dt^3/3 I
    Qpu = (q * dt**2 / 2.0) * s[:, None, None] * R  # q dt^2/2 M^T with M^T = s R
    Q[:, 0:3, layout.u] = Qpu
    Q[:, layout.u, 0:3] = np.swapaxes(Qpu, -1, -2)
    Q[:, i3 + 3, i3 + 3] = (q * dt * s**2)[:, None]  # Q_uu = q dt s^2 I
    speed = np.linalg.norm(w, axis=1)
    dist = speed * dt
    Q[:, layout.lam, layout.lam] = cfg.sigma_lam_t**2 * dt + cfg.sigma_lam_m**2 * dist  # var(w_lam)
    if layout.kap is not None:
        # lam' = lam + kap |w| dt:  dlam'/dkap = |w| dt,  dlam'/dlam = 1 - kap |w| dt,
        # dlam'/du = kap dt w^T R / (s |w|)   (dlam'/dphi = 0: w^T [w]x = 0)
        kap = x[:, layout.kap]
        xn[:, layout.lam] = x[:, layout.lam] + kap * dist
        F[:, layout.lam, layout.kap] = dist
        F[:, layout.lam, layout.lam] = 1.0 - kap * dist
        wh = w / np.maximum(speed, 1e-12)[:, None]
        F[:, layout.lam, layout.u] = (kap * dt)[:, None] * np.einsum("bi,bij->bj", wh, R) / s[:, None]
        Q[:, layout.kap, layout.kap] = cfg.sigma_kappa_m**2 * dist
    r = np.arange(layout.rot.start, layout.rot.stop)
    Q[:, r, r] = cfg.sigma_rot_t**2 * dt
    if layout.t is not None:
        it = np.arange(layout.t.start, layout.t.stop)
        Q[:, it, it] = (cfg.sigma_trans_t**2 * dt + cfg.sigma_trans_m**2 * dist)[:, None]
    return xn, F, Q




def vo_rotation(x, layout: AwareLayout, R0) -> tuple[np.ndarray, np.ndarray]:
    """Orientation of the VO frame ``R_world_vo = Exp(phi) R0`` ``(B,3,3)`` and ``J = J_l(phi) E`` ``(B,3,n_rot)``.

    ``J`` maps a change of the rotation states to the rotation vector of the left perturbation:
    ``Exp(phi + E d) R0 = Exp(J d) Exp(phi) R0`` to first order. Yaw mode: ``Exp(psi e_z) = Rz(psi)`` and
    ``J_l(psi e_z) e_z = e_z``, so ``J = e_z (3,1)`` for every run.
    """
    if layout.rotation == "yaw":  # Exp(psi e_z) = Rz(psi); J_l(psi e_z) e_z = e_z
        c, sn = np.cos(x[:, 7]), np.sin(x[:, 7])
        Rz = np.zeros((x.shape[0], 3, 3))
        Rz[:, 0, 0] = c
        Rz[:, 0, 1] = -sn
        Rz[:, 1, 0] = sn
        Rz[:, 1, 1] = c
        Rz[:, 2, 2] = 1.0
        return Rz @ R0, _EZ
    phi = layout.phi3(x)
    R = geo.rotation_from_rotvec(phi) @ R0  # R_world_vo = Exp(phi) R0
    J = left_jacobian_so3(phi) @ layout.embed()  # d phi3 / d rot-states, through J_l
    return R, J


def velocity_jacobian(x, layout: AwareLayout, R0) -> np.ndarray:
    """``dv/dx (B,3,n)`` of the world velocity ``v = R u / s`` [m/s]: ``[R/s | -v | -[v]x J_l E]``."""
    x = np.atleast_2d(x)
    s = np.exp(x[:, layout.lam])
    R, J = vo_rotation(x, layout, R0)
    v = np.einsum("bij,bj->bi", R, x[:, layout.u]) / s[:, None]
    Jv = np.zeros((x.shape[0], 3, layout.n))
    Jv[:, :, layout.u] = R / s[:, None, None]  # dv/du = R / s
    Jv[:, :, layout.lam] = -v  # dv/dlam = -v  (s = exp(lam))
    Jv[:, :, layout.rot] = -skew(v) @ J  # dv/dphi = -[v]x J_l E
    return Jv


def _rot0_states(cfg: AwareEKFConfig, layout: AwareLayout):
    """The prior rotation states [rad] from ``cfg.rot0_deg``: ``(n_rot,)``, or a scalar given for every component
    (a yaw-only value in full mode becomes ``(0, 0, psi)``)."""
    rot0 = np.radians(np.atleast_1d(np.asarray(cfg.rot0_deg, dtype=np.float64)))
    if rot0.size not in (1, layout.n_rot):
        raise ConfigError(f"rot0_deg: expected {layout.n_rot} value(s) for rotation={cfg.rotation!r}, got {rot0.size}")
    return rot0 if rot0.size == layout.n_rot else (rot0[0] if layout.n_rot == 1 else np.array([0, 0, rot0[0]]))


def reopen_vo_frame(x, P, layout: AwareLayout, cfg: AwareEKFConfig, R0):
    """Re-open the VO-frame states at a VO restart (new frame, new scale): ``(F (B,n,n), x' (B,n), P' (B,n,n))``.

    The position (and everything not tied to the VO frame) is kept; ``lam``, the rotation states and
    ``kap`` restart from their priors (``scale0``, ``rot0_deg``, 0) with the prior covariances; the
    velocity ``u`` is re-expressed from the current world velocity with the prior scale and rotation,
    ``u = s0 R(rot0)^T v``, with the prior std ``s0 sigma_v0``; the VO origin ``t`` (position mode)
    restarts at the current position with ``sigma_t0``. The old scale is not carried over.
    ``P' = F P F^T + Q`` with ``F`` the Jacobian of the map (zero rows for the re-opened states, ``dt'/dp = I``)
    and ``Q = diag`` of the prior variances of the re-opened states. ``P'`` is symmetrised.
    """
    x = np.atleast_2d(x)
    B, n = x.shape
    v = world_velocity(x, layout, R0)
    xn = x.copy()
    F = np.broadcast_to(np.eye(n), (B, n, n)).copy()
    q = np.zeros(n)
    vo_rows = list(range(3, 6)) + [layout.lam] + list(range(layout.rot.start, layout.rot.stop))
    if layout.kap is not None:
        vo_rows.append(layout.kap)
    if layout.t is not None:
        vo_rows += list(range(layout.t.start, layout.t.stop))
    F[:, vo_rows, :] = 0.0
    xn[:, layout.lam] = math.log(cfg.scale0)
    q[layout.lam] = cfg.sigma_lam0**2
    xn[:, layout.rot] = _rot0_states(cfg, layout)
    q[layout.rot] = math.radians(cfg.sigma_rot0_deg) ** 2
    if layout.kap is not None:
        xn[:, layout.kap] = 0.0
        q[layout.kap] = cfg.sigma_kappa0**2
    if layout.t is not None:
        xn[:, layout.t] = x[:, 0:3]
        F[:, layout.t, 0:3] = np.eye(3)
        q[layout.t] = cfg.sigma_t0**2
    R_new, _ = vo_rotation(xn, layout, R0)
    xn[:, layout.u] = cfg.scale0 * np.einsum("bji,bj->bi", R_new, v)  # u = s0 R^T v
    q[layout.u] = (cfg.scale0 * cfg.sigma_v0) ** 2
    Pn = F @ P @ np.swapaxes(F, -1, -2) + np.diag(q)  # P' = F P F^T + Q
    return F, xn, 0.5 * (Pn + np.swapaxes(Pn, -1, -2))


# ----------------------------------------------------------------------------- measurement models (pure)


def vo_velocity_model(x, layout: AwareLayout, R0):
    """Predicted VO velocity ``z (B,3) = u`` [VO units/s] (linear) and Jacobian ``H (B,3,n)`` (``dz/du = I``)."""
    x = np.atleast_2d(x)
    H = np.zeros((x.shape[0], 3, layout.n))
    H[:, :, layout.u] = np.eye(3)
    return np.array(x[:, layout.u]), H


def vo_position_model(x, layout: AwareLayout, R0):
    """Predicted VO position ``z (B,3) = s R^T (p - t)`` [VO units] and Jacobian ``H (B,3,n)``.

    ``dz/dp = s R^T``, ``dz/dt = -s R^T``, ``dz/dlam = z``, ``dz/dphi = s R^T [p - t]x J_l(phi) E``.
    """
    x = np.atleast_2d(x)
    if layout.t is None:
        raise ConfigError("vo_position_model needs a layout with translation")
    d = x[:, 0:3] - x[:, layout.t]
    s = np.exp(x[:, layout.lam])
    R, J = vo_rotation(x, layout, R0)
    sRt = s[:, None, None] * np.swapaxes(R, -1, -2)
    z = np.einsum("bij,bj->bi", sRt, d)  # z = s R^T (p - t)
    H = np.zeros((x.shape[0], 3, layout.n))
    H[:, :, 0:3] = sRt  # dz/dp = s R^T
    H[:, :, layout.t] = -sRt  # dz/dt = -s R^T
    H[:, :, layout.lam] = z  # dz/dlam = z
    H[:, :, layout.rot] = sRt @ skew(d) @ J  # dz/dphi = s R^T [p - t]x J_l E
    return z, H


def vo_noise(x, layout: AwareLayout, cfg: AwareEKFConfig) -> np.ndarray:
    """VO measurement noise in VO units, ``R_vo = s^2 sigma^2 I`` ``(B,3,3)``, at states ``x (B,n)``.

    ``sigma = sigma_vo`` [m] (position mode) or [m/s] (velocity mode); in velocity mode with
    ``sigma_vo_rel > 0`` the speed-proportional part is added in quadrature,
    ``sigma^2 = sigma_vo^2 + (sigma_vo_rel |u| / s)^2`` (``|u| / s`` = the speed [m/s]).
    """
    s2 = np.exp(2.0 * x[:, layout.lam])
    if cfg.vo_measurement == "velocity" and cfg.sigma_vo_rel > 0:
        speed = np.linalg.norm(x[:, layout.u], axis=1) / np.sqrt(s2)
        sig2 = cfg.sigma_vo**2 + (cfg.sigma_vo_rel * speed) ** 2
    else:
        sig2 = np.full(x.shape[0], cfg.sigma_vo**2)
    return (s2 * sig2)[:, None, None] * np.eye(3)  # metres -> VO units: R = s^2 sigma^2 I


def gnss_axes(cfg: AwareEKFConfig) -> list[int]:
    """The world axes a GNSS fix measures: ``[0, 1]`` (``gnss_axes="xy"``) or ``[0, 1, 2]``."""
    return [0, 1] if cfg.gnss_axes == "xy" else [0, 1, 2]


def gnss_model(x, layout: AwareLayout, axes) -> tuple[np.ndarray, np.ndarray]:
    """Predicted GNSS fix ``z (B,m) = p[axes]`` [m] (linear) and its Jacobian ``H (B,m,n)`` (rows of ``I``)."""
    x = np.atleast_2d(x)
    m = len(axes)
    H = np.zeros((m, layout.n))
    H[np.arange(m), axes] = 1.0  # z_gnss = p[axes]
    return x[:, axes], np.broadcast_to(H, (x.shape[0], m, layout.n))


# ----------------------------------------------------------------------------- initial state


def initial_state(layout: AwareLayout, cfg: AwareEKFConfig, R0, fix0, fix0_cov, axes, scale0=None):
    """Initial states and covariances of ``B`` runs: ``(x (B,n), P (B,n,n), from_fix (B,) bool)``.

    Parameters
    ----------
    layout, cfg : the state layout and settings (priors ``p0, sigma_p0, v0, sigma_v0, scale0, sigma_lam0,
        rot0_deg, sigma_rot0_deg, sigma_t0, sigma_kappa0``)
    R0 : (3,3) prior orientation of the VO frame in the world
    fix0 : (B,3) each run's GNSS fix at frame 0 [m], NaN rows where a run has none
    fix0_cov : (B,3,3) its reported covariance [m^2]
    axes : the GNSS axes (:func:`gnss_axes`)
    scale0 : ``(scale0 (B,), sigma_lam0 (B,))`` per-run initial scale [VO units/m] and log-scale std, replacing
        the config's; None: the config's

    Returns
    -------
    ``x0``: ``p = cfg.p0``, or (``p0 = None``) each run's frame-0 fix where it has one (``from_fix``; the fix is
    then in the state and is not used again as an update), zeros otherwise; ``lam = log s0``; rotation states
    from ``rot0_deg``; ``t = p`` (position mode); ``kap = 0``; ``u = s0 R^T v0`` (``R = Exp(rot0) R0``).
    ``P0 = diag(sigma_p0^2 I, (scale0 sigma_v0)^2 I, sigma_lam0^2, sigma_rot0^2, sigma_t0^2 I, sigma_kappa0^2)``,
    with the fix's reported covariance on the measured axes of a run started from its fix, and with
    ``scale0`` given, ``sigma_lam0^2`` and ``(s0 sigma_v0)^2`` of each run.
    """
    fix0 = np.asarray(fix0, dtype=np.float64)
    B = fix0.shape[0]
    n = layout.n
    lay = layout
    x = np.zeros((B, n))
    P0 = np.zeros(n)
    from_fix = np.zeros(B, dtype=bool)  # runs started from their frame-0 fix (not used again as an update)
    if cfg.p0 is not None:
        x[:, 0:3] = np.asarray(cfg.p0, dtype=np.float64)
    else:
        from_fix = np.all(np.isfinite(fix0), axis=-1)
        x[:, 0:3] = np.where(from_fix[:, None], fix0, 0.0)  # first fix if the run starts with one
    P0[0:3] = cfg.sigma_p0**2
    x[:, lay.lam] = math.log(cfg.scale0)
    P0[lay.lam] = cfg.sigma_lam0**2
    s0 = np.full(B, float(cfg.scale0))
    if scale0 is not None:
        s0, sl0 = (np.broadcast_to(np.asarray(v, dtype=np.float64), (B,)).copy() for v in scale0)
        if not (np.all(s0 > 0) and np.all(np.isfinite(s0)) and np.all(sl0 >= 0)):
            raise InputError("scale0: per-run scales must be positive and finite, their log stds >= 0")
        x[:, lay.lam] = np.log(s0)
    x[:, lay.rot] = _rot0_states(cfg, lay)
    P0[lay.rot] = math.radians(cfg.sigma_rot0_deg) ** 2
    if lay.t is not None:
        x[:, lay.t] = x[:, 0:3]
        P0[lay.t] = cfg.sigma_t0**2
    if lay.kap is not None:
        P0[lay.kap] = cfg.sigma_kappa0**2
    R_init, _ = vo_rotation(x, lay, R0)
    x[:, lay.u] = s0[:, None] * np.einsum("bji,j->bi", R_init, np.asarray(cfg.v0, dtype=np.float64))  # u = s R^T v
    P0[lay.u] = (cfg.scale0 * cfg.sigma_v0) ** 2
    P = np.broadcast_to(np.diag(P0), (B, n, n)).copy()
    if from_fix.any():  # x0 = the fix: its reported covariance on the measured axes (sigma_p0 on the others)
        ia = np.asarray(axes)
        blk = np.asarray(fix0_cov)[:, ia][:, :, ia]
        P[:, ia[:, None], ia] = np.where(from_fix[:, None, None], blk, P[:, ia[:, None], ia])
    if scale0 is not None:
        P[:, lay.lam, lay.lam] = sl0**2
        for i in range(lay.u.start, lay.u.stop):
            P[:, i, i] = (s0 * cfg.sigma_v0) ** 2
    return x, P, from_fix


def state_names(layout: AwareLayout) -> tuple:
    """Names of the state entries in ``layout``'s order (``FusionResult.state_names``)."""
    names = ["x", "y", "z", "u_x", "u_y", "u_z", "log_scale"]
    names += ["yaw"] if layout.rotation == "yaw" else ["phi_x", "phi_y", "phi_z"]
    if layout.t is not None:
        names += ["t_x", "t_y", "t_z"]
    if layout.kap is not None:
        names += ["log_scale_rate_per_m"]
    return tuple(names)
