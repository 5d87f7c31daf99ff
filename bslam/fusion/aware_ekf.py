"""Scale- and alignment-aware EKF: fuses monocular VO in its own frame with GNSS in the world.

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

Everything is vectorised over a leading batch axis (independent Monte Carlo runs on the same time
grid). Pure functions first; :class:`AwareEKF` is a thin class.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from bslam import geometry as geo
from bslam.errors import ConfigError, FusionError, InputError
from bslam.fusion.base import check_method_params, kf_update, register_method
from bslam.fusion.robust import GatePolicy, gate_decision

__all__ = [
    "AwareLayout",
    "AwareEKFConfig",
    "AwareEKFResult",
    "AwareEKF",
    "run_aware_ekf",
    "vo_velocity_from_positions",
    "skew",
    "left_jacobian_so3",
    "process_model",
    "world_velocity",
    "vo_velocity_model",
    "vo_position_model",
    "velocity_jacobian",
    "state_names",
    "config_from_params",
    "initial_scale_prior",
    "fusion_arrays",
    "to_fusion_result",
    "AwareEKFMethod",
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
    R, _ = _rotation(x, layout, R0)
    return np.exp(-x[:, layout.lam])[:, None] * np.einsum("bij,bj->bi", R, x[:, layout.u])


def process_model(x, dt: float, layout: AwareLayout, cfg: AwareEKFConfig, R0):
    """Propagate states ``x (B,n)`` over ``dt`` [s]: returns ``x' (B,n)``, Jacobian ``F (B,n,n)``, ``Q (B,n,n)``.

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
    R, J = _rotation(x, layout, R0)
    w = np.einsum("bij,bj->bi", R, x[:, layout.u]) / s[:, None]  # world velocity
    xn = x.copy()
    xn[:, 0:3] = x[:, 0:3] + dt * w  # p' = p + dt R u / s
    F = np.broadcast_to(np.eye(n), (B, n, n)).copy()
    F[:, 0:3, layout.u] = dt * R / s[:, None, None]
    F[:, 0:3, layout.lam] = -dt * w
    F[:, 0:3, layout.rot] = -dt * skew(w) @ J
    q = cfg.sigma_acc**2
    Q = np.zeros((B, n, n))
    i3 = np.arange(3)
    Q[:, i3, i3] = q * dt**3 / 3.0
    Qpu = (q * dt**2 / 2.0) * s[:, None, None] * R  # q dt^2/2 M^T with M^T = s R
    Q[:, 0:3, layout.u] = Qpu
    Q[:, layout.u, 0:3] = np.swapaxes(Qpu, -1, -2)
    Q[:, i3 + 3, i3 + 3] = (q * dt * s**2)[:, None]
    speed = np.linalg.norm(w, axis=1)
    dist = speed * dt
    Q[:, layout.lam, layout.lam] = cfg.sigma_lam_t**2 * dt + cfg.sigma_lam_m**2 * dist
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


def _rotation(x, layout: AwareLayout, R0) -> tuple[np.ndarray, np.ndarray]:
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


def vo_velocity_model(x, layout: AwareLayout, R0):
    """Predicted VO velocity ``z (B,3) = u`` [VO units/s] (linear) and Jacobian ``H (B,3,n)``."""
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
    R, J = _rotation(x, layout, R0)
    sRt = s[:, None, None] * np.swapaxes(R, -1, -2)
    z = np.einsum("bij,bj->bi", sRt, d)
    H = np.zeros((x.shape[0], 3, layout.n))
    H[:, :, 0:3] = sRt
    H[:, :, layout.t] = -sRt
    H[:, :, layout.lam] = z
    H[:, :, layout.rot] = sRt @ skew(d) @ J
    return z, H


def vo_velocity_from_positions(t_s, p_vo, segment=None) -> tuple[np.ndarray, np.ndarray]:
    """VO velocities by finite differences, ``v_k = (p_k - p_{k-1}) / (t_k - t_{k-1})``.

    Parameters
    ----------
    t_s : (N,) times [s]
    p_vo : (..., N, 3) VO positions, NaN where the VO has no pose
    segment : (N,) VO segment per frame (None: one segment); no velocity across a segment boundary

    Returns
    -------
    v : (..., N, 3) [VO units/s], NaN at frame 0, where either frame is missing or at a boundary
    valid : (..., N) bool
    """
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(p_vo, dtype=np.float64)
    v = np.full(p.shape, np.nan)
    v[..., 1:, :] = np.diff(p, axis=-2) / np.diff(t)[:, None]
    if segment is not None:
        from bslam.fusion.inputs import same_segment_step

        v[..., ~same_segment_step(segment), :] = np.nan
    valid = np.all(np.isfinite(v), axis=-1)
    return v, valid


def reopen_vo_frame(x, P, layout: AwareLayout, cfg: AwareEKFConfig, R0):
    """Re-open the VO-frame states at a VO restart (new frame, new scale): ``(F, x', P')``.

    The position (and everything not tied to the VO frame) is kept; ``lam``, the rotation states and
    ``kap`` restart from their priors (``scale0``, ``rot0_deg``, 0) with the prior covariances; the
    velocity ``u`` is re-expressed from the current world velocity with the prior scale and rotation,
    ``u = s0 R(rot0)^T v``, with the prior std ``s0 sigma_v0``; the VO origin ``t`` (position mode)
    restarts at the current position with ``sigma_t0``. The old scale is not carried over.
    ``P' = F P F^T + Q`` with ``F`` the Jacobian of the map (zero rows for the re-opened states).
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
    rot0 = np.radians(np.atleast_1d(np.asarray(cfg.rot0_deg, dtype=np.float64)))
    xn[:, layout.rot] = rot0 if rot0.size == layout.n_rot else (
        rot0[0] if layout.n_rot == 1 else np.array([0, 0, rot0[0]]))
    q[layout.rot] = math.radians(cfg.sigma_rot0_deg) ** 2
    if layout.kap is not None:
        xn[:, layout.kap] = 0.0
        q[layout.kap] = cfg.sigma_kappa0**2
    if layout.t is not None:
        xn[:, layout.t] = x[:, 0:3]
        F[:, layout.t, 0:3] = np.eye(3)
        q[layout.t] = cfg.sigma_t0**2
    R_new, _ = _rotation(xn, layout, R0)
    xn[:, layout.u] = cfg.scale0 * np.einsum("bji,bj->bi", R_new, v)  # u = s0 R^T v
    q[layout.u] = (cfg.scale0 * cfg.sigma_v0) ** 2
    Pn = F @ P @ np.swapaxes(F, -1, -2) + np.diag(q)
    return F, xn, 0.5 * (Pn + np.swapaxes(Pn, -1, -2))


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
        final state a step produces, -1 for a half step)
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


# ----------------------------------------------------------------------------- the filter


def _check_inputs(t_s, vo_pos, gnss_pos, gnss_cov):
    t = np.asarray(t_s, dtype=np.float64)
    if t.ndim != 1 or len(t) < 2:
        raise InputError(f"t_s: expected (N,) with N >= 2, got shape {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError("t_s: times must be finite and strictly increasing")
    n = len(t)
    vo = np.asarray(vo_pos, dtype=np.float64)
    batched = vo.ndim == 3
    vo = vo if batched else vo[None]
    if vo.shape[1:] != (n, 3):
        raise InputError(f"vo_pos: expected (N,3) or (B,N,3) with N={n}, got {np.shape(vo_pos)}")
    g = np.asarray(gnss_pos, dtype=np.float64)
    g = g if g.ndim == 3 else g[None]
    if g.shape[1:] != (n, 3):
        raise InputError(f"gnss_pos: expected (N,3) or (B,N,3) with N={n} (NaN rows: no fix), got {np.shape(gnss_pos)}")
    B = max(vo.shape[0], g.shape[0])
    if vo.shape[0] not in (1, B) or g.shape[0] not in (1, B):
        raise InputError(f"vo_pos and gnss_pos batch sizes differ: {vo.shape[0]} vs {g.shape[0]}")
    vo = np.broadcast_to(vo, (B, n, 3))
    g = np.broadcast_to(g, (B, n, 3))
    c = np.asarray(gnss_cov, dtype=np.float64)
    if c.ndim == 0:
        c = np.broadcast_to(np.eye(3) * float(c) ** 2, (B, n, 3, 3))  # a scalar is a std [m]
    elif c.shape in ((n, 3, 3), (B, n, 3, 3)):
        c = np.broadcast_to(c, (B, n, 3, 3))
    else:
        raise InputError(f"gnss_cov: expected a scalar std, (N,3,3) or (B,N,3,3), got {c.shape}")
    has_fix = np.all(np.isfinite(g), axis=-1)
    if not np.all(np.isfinite(c[has_fix])):
        raise InputError("gnss_cov: covariance of a fix is not finite")
    return t, vo, g, c, has_fix, batched or np.asarray(gnss_pos).ndim == 3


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
    """Run the scale- and alignment-aware EKF over a whole sequence.

    Parameters
    ----------
    t_s : (N,) frame times [s], strictly increasing
    vo_pos : (N,3) or (B,N,3) VO positions in the VO frame [VO units]; NaN rows where VO has no pose
    gnss_pos : (N,3) or (B,N,3) GNSS fix per frame in the world [m]; NaN rows where there is no fix
    gnss_cov : scalar std [m], (N,3,3) or (B,N,3,3) reported fix covariance [m^2]
    R0 : (3,3) prior orientation of the VO frame in the world, ``R_world_vo`` (for DSO-like VO: the
        first camera's rotation); default identity
    config : :class:`AwareEKFConfig`
    keep_steps : keep per-step predictions for :func:`bslam.fusion.smoother.rts_smooth_aware`
    segment : (N,) VO tracking segment per frame (None: one); VO velocities are never differenced
        across a boundary and the VO-frame states are re-opened (:func:`reopen_vo_frame`) at the first
        frame of each segment after the first
    scale0 : ``(scale0 (B,), sigma_lam0 (B,))`` per-run initial VO scale and log-scale std, replacing the
        config's (Monte Carlo runs whose initial scale was fitted to each run's fixes); None: the config's

    Returns
    -------
    :class:`AwareEKFResult`
    """
    cfg = AwareEKFConfig() if config is None else config
    lay = cfg.layout
    t, vo, g, gc, has_fix, batched = _check_inputs(t_s, vo_pos, gnss_pos, gnss_cov)
    R0 = np.eye(3) if R0 is None else np.asarray(R0, dtype=np.float64)
    if R0.shape != (3, 3) or not geo.is_rotation(R0):
        raise InputError(f"R0: expected a (3,3) rotation matrix, got shape {R0.shape}")
    B, N = vo.shape[:2]
    n = lay.n
    axes = [0, 1] if cfg.gnss_axes == "xy" else [0, 1, 2]
    m_g = len(axes)
    Hg = np.zeros((m_g, n))
    Hg[np.arange(m_g), axes] = 1.0  # z_gnss = p[axes]
    gpolicy = cfg.gate or GatePolicy(mode="none")
    vpolicy = cfg.gate_vo or GatePolicy(mode="none")
    vel_mode = cfg.vo_measurement == "velocity"
    if segment is not None and np.shape(segment) != (len(t),):
        raise InputError(f"segment: expected ({len(t)},), got {np.shape(segment)}")
    if vel_mode:
        vo_meas, vo_ok = vo_velocity_from_positions(t, vo, segment)
    else:
        vo_meas = vo
        vo_ok = np.all(np.isfinite(vo), axis=-1)
    if segment is not None:
        from bslam.fusion.inputs import segment_starts

        starts = segment_starts(segment)
    else:
        starts = np.zeros(len(t), dtype=bool)

    # --- initial state
    x = np.zeros((B, n))
    P0 = np.zeros(n)
    from_fix = np.zeros(B, dtype=bool)  # runs started from their frame-0 fix (not used again as an update)
    if cfg.p0 is not None:
        x[:, 0:3] = np.asarray(cfg.p0, dtype=np.float64)
    else:
        from_fix = has_fix[:, 0].copy()
        x[:, 0:3] = np.where(from_fix[:, None], g[:, 0], 0.0)  # first fix if the run starts with one
    P0[0:3] = cfg.sigma_p0**2
    x[:, lay.lam] = math.log(cfg.scale0)
    P0[lay.lam] = cfg.sigma_lam0**2
    s0 = np.full(B, float(cfg.scale0))
    if scale0 is not None:
        s0, sl0 = (np.broadcast_to(np.asarray(v, dtype=np.float64), (B,)).copy() for v in scale0)
        if not (np.all(s0 > 0) and np.all(np.isfinite(s0)) and np.all(sl0 >= 0)):
            raise InputError("scale0: per-run scales must be positive and finite, their log stds >= 0")
        x[:, lay.lam] = np.log(s0)
    rot0 = np.radians(np.atleast_1d(np.asarray(cfg.rot0_deg, dtype=np.float64)))
    if rot0.size not in (1, lay.n_rot):
        raise ConfigError(f"rot0_deg: expected {lay.n_rot} value(s) for rotation={cfg.rotation!r}, got {rot0.size}")
    x[:, lay.rot] = rot0 if rot0.size == lay.n_rot else (rot0[0] if lay.n_rot == 1 else np.array([0, 0, rot0[0]]))
    P0[lay.rot] = math.radians(cfg.sigma_rot0_deg) ** 2
    if lay.t is not None:
        x[:, lay.t] = x[:, 0:3]
        P0[lay.t] = cfg.sigma_t0**2
    if lay.kap is not None:
        P0[lay.kap] = cfg.sigma_kappa0**2
    R_init, _ = _rotation(x, lay, R0)
    x[:, lay.u] = s0[:, None] * np.einsum("bji,j->bi", R_init, np.asarray(cfg.v0, dtype=np.float64))  # u = s R^T v
    P0[lay.u] = (cfg.scale0 * cfg.sigma_v0) ** 2
    P = np.broadcast_to(np.diag(P0), (B, n, n)).copy()
    if from_fix.any():  # x0 = the fix: its reported covariance on the measured axes (sigma_p0 on the others)
        ia = np.asarray(axes)
        blk = gc[:, 0][:, ia][:, :, ia]
        P[:, ia[:, None], ia] = np.where(from_fix[:, None, None], blk, P[:, ia[:, None], ia])
    if scale0 is not None:
        P[:, lay.lam, lay.lam] = sl0**2
        for i in range(lay.u.start, lay.u.stop):
            P[:, i, i] = (s0 * cfg.sigma_v0) ** 2

    out_x = np.empty((B, N, n))
    out_P = np.empty((B, N, n, n))
    nis_g = np.full((B, N), np.nan)
    nis_v = np.full((B, N), np.nan)
    innov_g = np.full((B, N, m_g), np.nan)
    S_g = np.full((B, N, m_g, m_g), np.nan)
    innov_v = np.full((B, N, 3), np.nan)
    S_v = np.full((B, N, 3, 3), np.nan)
    acc_v = np.zeros((B, N), dtype=bool)
    used = np.zeros((B, N), dtype=bool)
    rejected = np.zeros((B, N), dtype=bool)
    n_rej = np.zeros(B, dtype=np.int64)
    steps = {"F": [], "x_pred": [], "P_pred": [], "x_filt": [], "P_filt": [], "frame": []} if keep_steps else None

    def predict(x, P, dt):
        xn, F, Q = process_model(x, dt, lay, cfg, R0)
        P = F @ P @ np.swapaxes(F, -1, -2) + Q  # P' = F P F^T + Q
        return F, xn, 0.5 * (P + np.swapaxes(P, -1, -2))

    def record(F, xp, Pp, xf, Pf, frame):
        if steps is not None:
            steps["F"].append(F)
            steps["x_pred"].append(xp)
            steps["P_pred"].append(Pp)
            steps["x_filt"].append(xf.copy())
            steps["P_filt"].append(Pf.copy())
            steps["frame"].append(frame)

    def vo_update(x, P, z, ok, model):
        s2 = np.exp(2.0 * x[:, lay.lam])
        if vel_mode and cfg.sigma_vo_rel > 0:
            speed = np.linalg.norm(x[:, lay.u], axis=1) / np.sqrt(s2)
            sig2 = cfg.sigma_vo**2 + (cfg.sigma_vo_rel * speed) ** 2
        else:
            sig2 = np.full(B, cfg.sigma_vo**2)
        Rm = (s2 * sig2)[:, None, None] * np.eye(3)  # metres -> VO units: R = s^2 sigma^2 I
        zz = np.where(ok[:, None], z, 0.0)
        xi = x
        active = ok
        first = None
        for it in range(int(cfg.iterations)):
            h, H = model(xi, lay, R0)
            y = zz - h - np.einsum("bij,bj->bi", H, x - xi)  # iterated EKF: linearise at xi
            if it == 0:
                S = H @ P @ np.swapaxes(H, -1, -2) + Rm
                d2 = np.einsum("bi,bi->b", y, np.linalg.solve(S, y[..., None])[..., 0])
                acc, rs = gate_decision(d2, 3, vpolicy)
                active = ok & acc
                Rm = Rm * rs[:, None, None]
                first = (np.where(ok, d2, np.nan), np.where(ok[:, None], y, np.nan),
                         np.where(ok[:, None, None], S, np.nan), active)
            xn, Pn, _ = kf_update(x, P, y, H, Rm, active)
            xi = xn
            if lay.t is None and vel_mode:
                break  # the velocity model is linear: one pass is exact
        return xn, Pn, first

    def store_vo(k, first):
        nis_v[:, k], innov_v[:, k], S_v[:, k], acc_v[:, k] = first

    t0 = time.perf_counter()
    for k in range(N):
        if k > 0:
            dt = t[k] - t[k - 1]
            if vel_mode:
                okv = vo_ok[:, k]
                if okv.any():
                    F, xp, Pp = predict(x, P, 0.5 * dt)
                    x, P, first = vo_update(xp, Pp, vo_meas[:, k], okv, vo_velocity_model)
                    store_vo(k, first)
                    record(F, xp, Pp, x, P, -1)
                    F, xp, Pp = predict(x, P, 0.5 * dt)
                else:
                    F, xp, Pp = predict(x, P, dt)
            else:
                F, xp, Pp = predict(x, P, dt)
            x, P = xp, Pp
            if starts[k]:  # VO restart: new VO frame and scale
                record(F, xp, Pp, x, P, -1)
                F, xp, Pp = reopen_vo_frame(x, P, lay, cfg, R0)
                x, P = xp, Pp
        else:
            F, xp, Pp = np.broadcast_to(np.eye(n), (B, n, n)).copy(), x.copy(), P.copy()
        # GNSS update (first, as in the paper), with gating
        okg = has_fix[:, k] & ~from_fix if k == 0 else has_fix[:, k]  # the start fix is in x0 already
        if okg.any():
            z = np.where(okg[:, None], g[:, k][:, axes], 0.0)
            Rm = gc[:, k][:, axes][:, :, axes]
            y = z - x[:, axes]
            HgB = np.broadcast_to(Hg, (B, m_g, n))
            S = P[:, axes][:, :, axes] + Rm
            d2 = np.einsum("bi,bi->b", y, np.linalg.solve(S, y[..., None])[..., 0])
            acc, rs = gate_decision(d2, m_g, gpolicy, n_rej)
            active = okg & acc
            forced = active & (d2 > gpolicy.threshold(m_g))
            if forced.any():  # re-acquisition after a lock-out: widen the position so the fix is adopted
                P = P.copy()
                infl = np.zeros((B, n))
                infl[:, axes] = y**2
                P[:, np.arange(3), np.arange(3)] += np.where(forced[:, None], infl[:, 0:3], 0.0)
            x, P, nis = kf_update(x, P, y, HgB, Rm * rs[:, None, None], active)
            nis_g[:, k] = np.where(okg, d2, np.nan)
            innov_g[:, k] = np.where(okg[:, None], y, np.nan)
            S_g[:, k] = np.where(okg[:, None, None], S, np.nan)
            used[:, k] = active
            rejected[:, k] = okg & ~acc
            n_rej = np.where(okg & ~acc, n_rej + 1, np.where(active, 0, n_rej))
        if not vel_mode:
            okv = vo_ok[:, k]
            if okv.any():
                x, P, first = vo_update(x, P, vo_meas[:, k], okv, vo_position_model)
                store_vo(k, first)
        record(F, xp, Pp, x, P, k)
        if not np.all(np.isfinite(x)):
            raise FusionError(f"aware EKF diverged at frame {k} (t = {t[k]:.3f} s): state is not finite")
        out_x[:, k] = x
        out_P[:, k] = P
    elapsed = time.perf_counter() - t0

    if steps is not None:
        steps = {
            "F": np.stack(steps["F"], axis=1),
            "x_pred": np.stack(steps["x_pred"], axis=1),
            "P_pred": np.stack(steps["P_pred"], axis=1),
            "x_filt": np.stack(steps["x_filt"], axis=1),
            "P_filt": np.stack(steps["P_filt"], axis=1),
            "frame": np.array(steps["frame"]),
        }
        if not batched:
            steps = {k: (v if k == "frame" else v[0]) for k, v in steps.items()}

    def sq(a):
        return a if batched else a[0]

    return AwareEKFResult(
        t_s=t, x=sq(out_x), P=sq(out_P), layout=lay, nis_gnss=sq(nis_g), nis_vo=sq(nis_v),
        gnss_used=sq(used), gnss_rejected=sq(rejected), R0=R0, config=cfg,
        innovations={"gps": (sq(innov_g), sq(S_g)), "vo": (sq(innov_v), sq(S_v), sq(acc_v))},
        time_per_step_s=elapsed / (N * B), steps=steps, batched=batched,
    )


class AwareEKF:
    """Thin object wrapper: ``AwareEKF(config, R0).run(t_s, vo_pos, gnss_pos, gnss_cov)``."""

    def __init__(self, config: AwareEKFConfig | None = None, R0=None, **overrides):
        cfg = AwareEKFConfig() if config is None else config
        self.config = replace(cfg, **overrides) if overrides else cfg
        self.R0 = R0

    def run(self, t_s, vo_pos, gnss_pos, gnss_cov, keep_steps: bool = False) -> AwareEKFResult:
        return run_aware_ekf(t_s, vo_pos, gnss_pos, gnss_cov, R0=self.R0, config=self.config, keep_steps=keep_steps)


# ----------------------------------------------------------------------------- fusion-case adapter

def velocity_jacobian(x, layout: AwareLayout, R0) -> np.ndarray:
    """``dv/dx (B,3,n)`` of the world velocity ``v = R u / s``: ``[R/s | -v | -[v]x J_l E]``."""
    x = np.atleast_2d(x)
    s = np.exp(x[:, layout.lam])
    R, J = _rotation(x, layout, R0)
    v = np.einsum("bij,bj->bi", R, x[:, layout.u]) / s[:, None]
    Jv = np.zeros((x.shape[0], 3, layout.n))
    Jv[:, :, layout.u] = R / s[:, None, None]
    Jv[:, :, layout.lam] = -v
    Jv[:, :, layout.rot] = -skew(v) @ J
    return Jv


def state_names(layout: AwareLayout) -> tuple:
    names = ["x", "y", "z", "u_x", "u_y", "u_z", "log_scale"]
    names += ["yaw"] if layout.rotation == "yaw" else ["phi_x", "phi_y", "phi_z"]
    if layout.t is not None:
        names += ["t_x", "t_y", "t_z"]
    if layout.kap is not None:
        names += ["log_scale_rate_per_m"]
    return tuple(names)


_CONFIG_KEYS = {f.name for f in dataclasses.fields(AwareEKFConfig)} - {"gnss_axes", "vo_measurement", "gate", "gate_vo"}
#: keys of every VO-frame filter (read by :func:`fusion_arrays`): see :func:`bslam.fusion.inputs.with_initial_orientation`
ORIENTATION_KEYS = {"orientation0", "orientation0_min_dist_m"}
_EXTRA_KEYS = {"sigma_gps_m", "gate", "gate_prob", "gate_max_rejects", "gate_vo", "gate_vo_prob"} | ORIENTATION_KEYS


def config_from_params(params, gps: str = "xyz", vo: str = "velocity") -> tuple[AwareEKFConfig, float | None]:
    """:class:`AwareEKFConfig` from a case's ``params`` dict; returns ``(config, sigma_gps_m or None)``.

    Keys: every :class:`AwareEKFConfig` field except ``gnss_axes``/``vo_measurement`` (taken from the
    case's ``gps`` and ``vo``), plus ``sigma_gps_m`` (None: the fixes' reported covariance), ``gate``
    (``"none"``/``"reject"``/``"inflate"``), ``gate_prob``, ``gate_max_rejects``, ``gate_vo``, ``gate_vo_prob``,
    ``orientation0`` / ``orientation0_min_dist_m`` (read by :func:`fusion_arrays`). ``scale0 = "gnss"``: the
    initial VO scale from the first VO+GNSS fit (:func:`initial_scale_prior`).
    """
    params = check_method_params("aware_ekf", params, _CONFIG_KEYS | _EXTRA_KEYS, gps=gps,
                                 gps_allowed=("xy", "xyz"), vo=vo, vo_allowed=("velocity", "position"))
    kw = {k: v for k, v in params.items() if k in _CONFIG_KEYS}
    if kw.get("scale0") == "gnss":  # set per run from the first VO+GNSS fit (initial_scale_prior)
        del kw["scale0"]
    for k in ("p0", "v0", "rot0_deg"):
        if isinstance(kw.get(k), list):
            kw[k] = tuple(kw[k])
    gate = params.get("gate", "none")
    if gate != "none":
        kw["gate"] = GatePolicy(gate, float(params.get("gate_prob", 0.999)), int(params.get("gate_max_rejects", 5)))
    gate_vo = params.get("gate_vo", "none")
    if gate_vo != "none":
        kw["gate_vo"] = GatePolicy(gate_vo, float(params.get("gate_vo_prob", 0.9999)), 0)
    sg = params.get("sigma_gps_m")
    return AwareEKFConfig(gnss_axes=gps, vo_measurement=vo, **kw), (None if sg is None else float(sg))


def fusion_arrays(inputs, case) -> dict:
    """Plain arrays for :func:`run_aware_ekf` from :class:`~bslam.fusion.base.FusionInputs` and a case.

    The first VO segment's orientation in the world (the prior ``R0`` of the rotation states) comes
    from ``case.params["orientation0"]``: ``"gnss"`` (default; no ground truth: a level camera with the
    heading of the first VO+GNSS alignment over ``orientation0_min_dist_m`` (20) metres, or, where the
    first segment is shorter, a wider heading prior, :func:`bslam.fusion.inputs.initial_vo_orientation`)
    or ``"first_pose"`` (the first ground-truth pose, as the paper places its VO; results are labelled
    ``oracle``). ``"orientation0"`` of the result says which, with the heading source and its prior std
    (``sigma_heading_deg``; None: the filter's own), applied with :func:`widen_heading_prior`.
    """
    from bslam.fusion.inputs import with_initial_orientation

    if not inputs.has_vo:
        raise FusionError(f"case {case.name!r}: the aware EKF needs VO poses")
    if inputs.gnss is None:
        raise FusionError(f"case {case.name!r}: the aware EKF needs GNSS fixes")
    info = {"orientation0": "none (no VO pose)"}
    if inputs.vo_valid.any() and not (case.vo == "none" and case.params.get("orientation0") is None):
        inputs, info = with_initial_orientation(inputs, case.params.get("orientation0", "gnss"),
                                                float(case.params.get("orientation0_min_dist_m", 20.0)))
    if inputs.T_world_cam0 is None:
        raise FusionError(f"case {case.name!r}: T_world_cam0 (or gt) is needed for the prior VO orientation R0 "
                          "(or orientation0='gnss')")
    n = inputs.n_frames
    idx = inputs.gps_update_index(case.gps_period_frames, case.gps_phase_frames)
    g = np.full((n, 3), np.nan)
    c = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    have = idx >= 0
    g[have] = inputs.gnss.enu[idx[have]]
    c[have] = inputs.gnss.cov[idx[have]]
    # VO positions in world axes per segment (R_j p_vo): the filters' R0 is then the identity and their
    # rotation states correct each segment's placement; segments tell them where the VO restarted
    segs = inputs.vo_segments
    return {"t_s": np.array(inputs.t_s), "vo_pos": inputs.vo_positions_rotated(), "gnss_pos": g, "gnss_cov": c,
            "R0": np.eye(3), "segment": np.array(inputs.vo_segment),
            "R_world_vo_prior": np.array(segs[-1].world_from_vo.R) if segs else np.eye(3),
            "R_world_vo0": np.array(segs[0].world_from_vo.R) if segs else np.eye(3), "orientation0": info}


def widen_heading_prior(config, orientation0: dict, field_name: str):
    """``config`` with its heading prior std ``field_name`` [deg] raised to ``orientation0["sigma_heading_deg"]``
    (the std of a heading taken from a short VO+GNSS fit or the GNSS motion; see
    :func:`bslam.fusion.inputs.initial_vo_orientation`), unchanged when that is None or smaller."""
    sig = (orientation0 or {}).get("sigma_heading_deg")
    if sig is None or getattr(config, field_name) >= sig:
        return config
    return replace(config, **{field_name: float(sig)})


def initial_scale_prior(config, orientation0: dict, params):
    """``config`` with ``scale0`` and ``sigma_lam0`` from the first VO+GNSS fit (``orientation0["vo_units_per_m"]``
    and ``["sigma_log_scale"]``, :func:`bslam.fusion.inputs.initial_vo_orientation`) when ``params["scale0"]`` is
    ``"gnss"`` and the fit has a scale; else unchanged (the default scale prior, 1 with log-std ``sigma_lam0``)."""
    o = orientation0 or {}
    if (params or {}).get("scale0") != "gnss" or not o.get("vo_units_per_m"):
        return config
    return replace(config, scale0=float(o["vo_units_per_m"]), sigma_lam0=float(o["sigma_log_scale"]))


def velocity_model_inputs(inputs, case, config, sigma_gps=None):
    """Shared set-up of the VO-velocity-driven filters (nonlinear EKF/UKF, particle filter).

    Returns ``(arrays, vo_pos, config, gnss_cov)``: the :func:`fusion_arrays`, VO positions (all NaN
    when ``case.vo == "none"``), ``config`` started from ground truth when ``case.initialized``
    (fields ``p0``, ``v0``; ``sigma_dpsi0_deg`` widened by :func:`widen_heading_prior`), and the GNSS covariance (reported, or ``sigma_gps`` [m] when given).
    """
    from dataclasses import replace

    a = fusion_arrays(inputs, case)
    config = widen_heading_prior(config, a["orientation0"], "sigma_dpsi0_deg")
    vo = a["vo_pos"] if case.vo == "velocity" else np.full_like(a["vo_pos"], np.nan)
    if case.initialized:
        config = replace(config, p0=tuple(inputs.gt_positions[0]), v0=tuple(inputs.gt_velocities[0]))
    cov = a["gnss_cov"] if sigma_gps is None else float(sigma_gps)
    return a, vo, config, cov


def check_single_run_arrays(t_s, vo_pos, gnss_pos, gnss_cov):
    """The input checks of :func:`run_aware_ekf` for filters that take one run (no batch axis).

    Returns float64 copies ``(t (N,), vo (N,3), gnss (N,3), gnss_cov (N,3,3))``; a scalar
    ``gnss_cov`` is a std [m]. Raises :class:`InputError` naming the argument at fault.
    """
    t, vo, g, c, _, batched = _check_inputs(t_s, vo_pos, gnss_pos, gnss_cov)
    if batched or c.ndim != 4 or c.shape[0] != 1:
        raise InputError("vo_pos / gnss_pos / gnss_cov: this filter takes one run, not a (B,N,...) batch")
    return t, np.array(vo[0]), np.array(g[0]), np.array(c[0])


def to_fusion_result(res: AwareEKFResult, method: str = "aware_ekf", case_name: str = "", extras=None):
    """Wrap a single-run :class:`AwareEKFResult` as a :class:`~bslam.fusion.base.FusionResult`.

    ``extras``: ``scale`` (N,) [VO units/m], ``scale_std_rel`` (N,) (std of log-scale), ``yaw_deg`` (N,),
    ``rot_std_deg`` (N, n_rot), ``R_world_vo`` (3,3) final, ``scale_final``, ``yaw_final_deg`` (floats).
    """
    from bslam.fusion.base import FusionResult, UpdateRecorder

    if res.batched:
        raise FusionError("to_fusion_result: needs a single (unbatched) run")
    lay = res.layout
    Jv = velocity_jacobian(res.x, lay, res.R0)
    vcov = Jv @ res.P @ np.swapaxes(Jv, -1, -2)
    rec = UpdateRecorder()
    nu_g, S_g = res.innovations["gps"]
    for k in np.nonzero(np.isfinite(res.nis_gnss))[0]:
        rec.add("gps", int(k), float(res.t_s[k]), nu_g[k], S_g[k], accepted=bool(res.gnss_used[k]),
                nis=float(res.nis_gnss[k]))
    nu_v, S_v, acc_v = res.innovations["vo"]
    name = "vo_velocity" if res.config.vo_measurement == "velocity" else "vo_position"
    for k in np.nonzero(np.isfinite(res.nis_vo))[0]:
        rec.add(name, int(k), float(res.t_s[k]), nu_v[k], S_v[k], accepted=bool(acc_v[k]), nis=float(res.nis_vo[k]))
    ex = {
        "scale": res.scale, "scale_std_rel": res.log_scale_std, "yaw_deg": res.yaw_deg,
        "rot_std_deg": res.rot_std_deg, "R_world_vo": res.R_world_vo()[-1],
        "scale_final": float(res.scale[-1]), "yaw_final_deg": float(res.yaw_deg[-1]),
        "time_per_step_s": float(res.time_per_step_s),
        "gps_rejected": int(np.sum(res.gnss_rejected)),
    }
    ex.update(extras or {})
    return FusionResult(
        t_s=np.array(res.t_s), state=np.array(res.x), covariance=np.array(res.P), state_names=state_names(lay),
        positions_world=np.array(res.positions), position_covariance=np.array(res.position_cov),
        velocities_world=res.velocities, velocity_covariance=vcov, updates=rec.finish(), method=method,
        case=case_name, extras=ex, meta={"config": _jsonable_config(res.config), **res.meta},
    )


def _jsonable_config(cfg: AwareEKFConfig) -> dict:
    d = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        d[f.name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
    return d


class AwareEKFMethod:
    """Registered method ``"aware_ekf"`` (case ``vo`` = ``"velocity"`` or ``"position"``, ``gps`` = xy/xyz).

    ``case.params`` see :func:`config_from_params`. ``case.initialized`` starts position and velocity
    from ground truth. The GNSS noise is the fixes' reported covariance unless ``sigma_gps_m`` is given.
    """

    def __init__(self, case):
        self.case = case
        self.config, self.sigma_gps = config_from_params(case.params, case.gps, case.vo)

    def prepare(self, inputs) -> tuple[dict, AwareEKFConfig, object]:
        """What :func:`run_aware_ekf` gets for ``inputs``: the arrays (:func:`fusion_arrays`), this run's config
        (heading and scale priors from the first VO+GNSS fit, the ground-truth start when ``initialized``) and
        the GNSS noise (the fixes' covariance, or ``sigma_gps_m``)."""
        a = fusion_arrays(inputs, self.case)
        cfg = widen_heading_prior(self.config, a["orientation0"], "sigma_rot0_deg")
        cfg = initial_scale_prior(cfg, a["orientation0"], self.case.params)
        if self.case.initialized:
            if inputs.gt is None:
                raise FusionError(f"case {self.case.name!r} is 'initialized' but no ground truth was given")
            cfg = replace(cfg, p0=tuple(inputs.gt_positions[0]), v0=tuple(inputs.gt_velocities[0]))
        return a, cfg, (a["gnss_cov"] if self.sigma_gps is None else self.sigma_gps)

    def run(self, inputs, smooth: bool = False):
        a, cfg, cov = self.prepare(inputs)
        res = run_aware_ekf(a["t_s"], a["vo_pos"], a["gnss_pos"], cov, R0=a["R0"], config=cfg, keep_steps=smooth,
                            segment=a["segment"])
        method = "aware_ekf"
        if smooth:
            from bslam.fusion.smoother import smooth_aware_ekf

            res = smooth_aware_ekf(res)
            method = "aware_ekf_rts"
        out = to_fusion_result(res, method, self.case.name)
        out.extras["R_world_vo"] = out.extras["R_world_vo"] @ a["R_world_vo_prior"]  # last segment's VO frame
        out.extras["vo_restarts"] = int(inputs.n_vo_restarts)
        out.meta["orientation0"] = a["orientation0"]
        return out


register_method("aware_ekf", AwareEKFMethod)
