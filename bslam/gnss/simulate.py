"""Simulated GNSS receiver: fixes of the antenna position from a ground-truth trajectory.

Timing
------
Fixes are produced every ``period_frames`` frames (frames ``phase_frames, phase_frames + N, ...``),
or, if ``rate_hz`` is given, at ``t_0 + phase_s + j / rate_hz`` (ground truth interpolated). The
position refers to that time ``t_valid``; the fix is *stamped* ``t_s = t_valid + latency_s`` (what a
logger records), so a latency is an unmodelled delay for a filter that uses the stamp.

Antenna
-------
``lever_arm_cam`` is the antenna position in the camera frame (CV axes, metres); the true antenna
position is ``p_ant = R_world_cam p_lever + t_world_cam`` and fixes measure it.

Errors (world ENU, metres), each switchable, summed::

    e_k = w_k + b + g_k + r_k + o_k
    w_k ~ N(0, diag(σh², σh², σv²))                       white noise         (sigma_h_m, sigma_v_m)
    b   = bias_enu_m                                      constant bias
    g_k = φ_k g_{k-1} + N(0, σg² (1 - φ_k²)),  φ_k = exp(-Δt_k / τ),  g_0 ~ N(0, σg²)
                                                          Gauss-Markov         (gm_sigma_h_m, gm_sigma_v_m, gm_tau_s)
    r_k = r_{k-1} + N(0, q Δt_k),  r_0 = 0,  q = σrw²     random walk          (rw_sigma_h_m, rw_sigma_v_m) [m/sqrt(s)]
    o_k = m_k N(0, κ² diag(σh², σh², σv²)),  m_k ~ Bernoulli(p)
                                                          multipath outliers   (multipath_prob p, multipath_scale κ)

with ``Δt_k`` the time since the previous fix (the processes run through outages). Fixes whose
``t_valid`` lies in an outage window ``[start, end)`` are then removed.

Reported covariance
-------------------
Each fix carries ``diag(ρh², ρh², ρv²)``; by default ``ρ² = σ² + σg²`` per axis (the white and
Gauss-Markov parts a receiver would know about), or ``reported_sigma_h_m / reported_sigma_v_m``
when given (the report may then differ from the true error on purpose).

Random draws (from the given ``rng``, always all of them for the enabled parts, in this order):
white ``(M,3)``, Gauss-Markov ``(M,3)`` standard normals, random walk ``(M,3)``, multipath uniform
``(M,)`` then normal ``(M,3)``. Same seed, same fixes.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from bslam.errors import ConfigError, InputError
from bslam.gnss.fixes import DEFAULT_ORIGIN, GeodeticOrigin, GnssFixes
from bslam.limits import check_limit
from bslam.trajectory import Trajectory

__all__ = ["GnssConfig", "simulate_gnss", "gauss_markov", "PAPER_GNSS"]


@dataclass(frozen=True)
class GnssConfig:
    """Settings of :func:`simulate_gnss` (see the module docstring for the error model). Units: m, s."""

    period_frames: int = 1
    phase_frames: int = 0
    rate_hz: float | None = None
    phase_s: float = 0.0
    latency_s: float = 0.0
    lever_arm_cam: tuple = (0.0, 0.0, 0.0)
    sigma_h_m: float = 1.0
    sigma_v_m: float = 2.0
    bias_enu_m: tuple = (0.0, 0.0, 0.0)
    gm_sigma_h_m: float = 0.0
    gm_sigma_v_m: float = 0.0
    gm_tau_s: float = 30.0
    rw_sigma_h_m: float = 0.0
    rw_sigma_v_m: float = 0.0
    multipath_prob: float = 0.0
    multipath_scale: float = 10.0
    outages: tuple = ()
    reported_sigma_h_m: float | None = None
    reported_sigma_v_m: float | None = None
    origin: GeodeticOrigin = DEFAULT_ORIGIN
    num_sats: int = 10
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        def nonneg(name):
            v = getattr(self, name)
            if v is None:
                return
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"GnssConfig.{name} must be a finite number >= 0, got {v!r}")

        for k in ("latency_s", "sigma_h_m", "sigma_v_m", "gm_sigma_h_m", "gm_sigma_v_m", "rw_sigma_h_m",
                  "rw_sigma_v_m", "multipath_scale", "reported_sigma_h_m", "reported_sigma_v_m", "phase_s"):
            nonneg(k)
        if int(self.period_frames) < 1:
            raise ConfigError(f"GnssConfig.period_frames must be >= 1, got {self.period_frames}")
        if self.rate_hz is not None and not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ConfigError(f"GnssConfig.rate_hz must be positive, got {self.rate_hz!r}")
        if not (self.gm_tau_s > 0 and math.isfinite(self.gm_tau_s)):
            raise ConfigError(f"GnssConfig.gm_tau_s must be positive, got {self.gm_tau_s!r}")
        if not 0.0 <= self.multipath_prob <= 1.0:
            raise ConfigError(f"GnssConfig.multipath_prob must be in [0, 1], got {self.multipath_prob!r}")
        for k in ("lever_arm_cam", "bias_enu_m"):
            v = np.asarray(getattr(self, k), dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ConfigError(f"GnssConfig.{k} must be 3 finite numbers, got {getattr(self, k)!r}")
            object.__setattr__(self, k, tuple(float(x) for x in v))
        outs = []
        for i, w in enumerate(self.outages):
            try:
                a, b = (float(x) for x in w)
            except (TypeError, ValueError):
                raise ConfigError(f"GnssConfig.outages[{i}] must be (start_s, end_s), got {w!r}") from None
            if not (b > a):
                raise ConfigError(f"GnssConfig.outages[{i}]: end {b} must be after start {a}")
            outs.append((a, b))
        object.__setattr__(self, "outages", tuple(outs))
        if not isinstance(self.origin, GeodeticOrigin):
            object.__setattr__(self, "origin", GeodeticOrigin(*self.origin))
        object.__setattr__(self, "period_frames", int(self.period_frames))
        object.__setattr__(self, "phase_frames", int(self.phase_frames))

    def replace(self, **changes) -> GnssConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["origin"] = self.origin.as_dict()
        return d

    @classmethod
    def from_dict(cls, d) -> GnssConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"GnssConfig: unknown key(s) {unknown}; known: {sorted(names)}")
        d = dict(d)
        if isinstance(d.get("origin"), dict):
            d["origin"] = GeodeticOrigin(**d["origin"])
        return cls(**d)

    @property
    def reported_sigmas(self) -> np.ndarray:
        """``(ρh, ρh, ρv)`` [m] reported with every fix."""
        rh = math.hypot(self.sigma_h_m, self.gm_sigma_h_m) if self.reported_sigma_h_m is None else self.reported_sigma_h_m
        rv = math.hypot(self.sigma_v_m, self.gm_sigma_v_m) if self.reported_sigma_v_m is None else self.reported_sigma_v_m
        return np.array([rh, rh, rv])


#: The paper's GNSS: every frame, σx = σy = 1 m (x, y only are used by its filter; σv here 1 m too).
PAPER_GNSS = GnssConfig(period_frames=1, sigma_h_m=1.0, sigma_v_m=1.0)


def gauss_markov(t_s, sigma, tau_s: float, z) -> np.ndarray:
    """First-order Gauss-Markov process sampled at times ``t_s (M,)`` from standard normals ``z (M,d)``.

    ``g_0 = σ z_0``; ``g_k = φ_k g_{k-1} + σ sqrt(1 - φ_k²) z_k`` with ``φ_k = exp(-(t_k - t_{k-1}) / τ)``;
    stationary with variance ``σ²`` and autocorrelation ``exp(-|Δt| / τ)``. ``sigma`` broadcasts over d.
    """
    t = np.asarray(t_s, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), z.shape[1:])
    g = np.empty_like(z)
    if len(t) == 0:
        return g
    phi = np.exp(-np.diff(t) / tau_s)
    q = np.sqrt(1.0 - phi * phi)
    g[0] = sig * z[0]
    for k in range(1, len(t)):
        g[k] = phi[k - 1] * g[k - 1] + sig * q[k - 1] * z[k]
    return g


def simulate_gnss(gt: Trajectory, config: GnssConfig | None = None, *, rng: np.random.Generator) -> GnssFixes:
    """Simulate fixes of the antenna on ``gt`` with ``config`` (defaults: every frame, σh 1 m, σv 2 m).

    Returns a :class:`~bslam.gnss.GnssFixes` in the world ENU frame with ``true_error``, ``outlier``
    and ``frame`` (index of the ground-truth frame of each fix, -1 when ``rate_hz`` puts it between
    frames) filled in; ``meta["config"]`` holds the settings.
    """
    if not isinstance(gt, Trajectory):
        raise InputError(f"simulate_gnss: gt must be a Trajectory, got {type(gt).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise InputError("simulate_gnss: rng must be a numpy.random.Generator")
    c = GnssConfig() if config is None else config
    n = len(gt)
    if c.rate_hz is None:
        frames = np.arange(c.phase_frames, n, c.period_frames, dtype=np.int64)
        t_valid = gt.t_s[frames]
        T = gt.T_world_cam[frames]
    else:
        t0, t1 = gt.t_s[0] + c.phase_s, gt.t_s[-1]
        m_f = math.floor((t1 - t0) * c.rate_hz + 1e-9) + 1 if t1 >= t0 else 0
        check_limit("gnss_fixes", m_f, f"GNSS at {c.rate_hz:g} Hz over {t1 - t0:.6g} s would be")
        m = int(m_f)
        t_valid = t0 + np.arange(m) / c.rate_hz
        T = gt.at(t_valid) if m else np.zeros((0, 4, 4))
        kk = np.searchsorted(gt.t_s, t_valid)
        kk = np.clip(kk, 0, n - 1)
        frames = np.where(np.abs(gt.t_s[kk] - t_valid) < 1e-9, kk, -1)
    m = len(t_valid)
    lever = np.asarray(c.lever_arm_cam)
    p_ant = np.einsum("mij,j->mi", T[:, :3, :3], lever) + T[:, :3, 3] if m else np.zeros((0, 3))

    sig_w = np.array([c.sigma_h_m, c.sigma_h_m, c.sigma_v_m])
    sig_g = np.array([c.gm_sigma_h_m, c.gm_sigma_h_m, c.gm_sigma_v_m])
    sig_r = np.array([c.rw_sigma_h_m, c.rw_sigma_h_m, c.rw_sigma_v_m])
    err = np.zeros((m, 3)) + np.asarray(c.bias_enu_m)
    if np.any(sig_w > 0):
        err += sig_w * rng.standard_normal((m, 3))
    if np.any(sig_g > 0):
        err += gauss_markov(t_valid, sig_g, c.gm_tau_s, rng.standard_normal((m, 3)))
    if np.any(sig_r > 0):
        dt = np.diff(t_valid, prepend=t_valid[0] if m else 0.0)
        steps = sig_r * np.sqrt(dt)[:, None] * rng.standard_normal((m, 3))
        err += np.cumsum(steps, axis=0)
    outlier = np.zeros(m, dtype=bool)
    if c.multipath_prob > 0:
        outlier = rng.random(m) < c.multipath_prob
        err += outlier[:, None] * (c.multipath_scale * sig_w) * rng.standard_normal((m, 3))

    keep = np.ones(m, dtype=bool)
    for a, b in c.outages:
        keep &= ~((t_valid >= a) & (t_valid < b))
    rep = c.reported_sigmas
    cov = np.broadcast_to(np.diag(rep**2), (m, 3, 3)).copy()
    fixes = GnssFixes(
        t_s=t_valid + c.latency_s, enu=p_ant + err, cov=cov, t_valid_s=t_valid, frame=frames,
        true_error=err, outlier=outlier, num_sats=np.full(m, c.num_sats), origin=c.origin,
        meta={"source": "simulate_gnss", "config": c.to_dict(), "ground_truth": gt.name},
    )
    return fixes if keep.all() else fixes.select(keep)
