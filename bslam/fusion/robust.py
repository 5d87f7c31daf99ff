"""Robust measurement updates: chi-square innovation gating and outlier rejection.

A Kalman update with innovation ``y = z - h(x)`` and innovation covariance ``S = H P H^T + R``
has, when the filter is consistent, a squared Mahalanobis distance

    d2 = y^T S^-1 y ~ chi-square(m),        m = dim(z)

so a measurement with ``d2`` above the ``p`` quantile of chi-square(m) is an outlier with
probability ``p`` (e.g. a GNSS multipath fix). :class:`GatePolicy` says what to do with it:

``"none"``
    accept every measurement (the ungated filter),
``"reject"``
    skip measurements with ``d2 > threshold`` (hard gate),
``"inflate"``
    keep them but inflate their noise, ``R <- R * d2 / threshold``, so that the inflated distance
    sits on the gate (a Huber-like soft gate that never discards information completely).

After ``max_consecutive_rejects`` rejections in a row the next measurement is accepted
whatever its distance (re-acquisition: a filter that drifted away during an outage, or started from
an outlier, must not lock itself out of all later fixes; the aware EKF then also widens its position
covariance by the squared innovation so the re-acquired fix is adopted).

All functions are pure and vectorised over leading batch axes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bslam.errors import ConfigError, InputError

__all__ = [
    "GatePolicy",
    "chi2_threshold",
    "mahalanobis2",
    "gate_decision",
    "reject_speed_outliers",
]

_MODES = ("none", "reject", "inflate")


def chi2_threshold(dof: int, prob: float) -> float:
    """The ``prob`` quantile of chi-square(``dof``): gate threshold for ``d2``."""
    from scipy.stats import chi2

    if int(dof) < 1:
        raise InputError(f"chi2_threshold: dof must be >= 1, got {dof!r}")
    if not (0.0 < prob < 1.0):
        raise InputError(f"chi2_threshold: prob must be in (0, 1), got {prob!r}")
    return float(chi2.ppf(prob, int(dof)))


@dataclass(frozen=True)
class GatePolicy:
    """How a filter treats innovations with large Mahalanobis distance.

    Parameters
    ----------
    mode : ``"none"``, ``"reject"`` or ``"inflate"`` (see module docstring)
    prob : gate probability; threshold = chi-square(m) quantile at ``prob``
    max_consecutive_rejects : accept the next measurement after this many rejections in a row
        (``0`` = never force)
    """

    mode: str = "reject"
    prob: float = 0.999
    max_consecutive_rejects: int = 5

    def __post_init__(self):
        if self.mode not in _MODES:
            raise ConfigError(f"GatePolicy.mode must be one of {_MODES}, got {self.mode!r}")
        if not (0.0 < self.prob < 1.0):
            raise ConfigError(f"GatePolicy.prob must be in (0, 1), got {self.prob!r}")
        if int(self.max_consecutive_rejects) < 0:
            raise ConfigError(f"GatePolicy.max_consecutive_rejects must be >= 0, got {self.max_consecutive_rejects!r}")

    def threshold(self, dof: int) -> float:
        return math.inf if self.mode == "none" else chi2_threshold(dof, self.prob)


def mahalanobis2(y, S) -> np.ndarray:
    """Squared Mahalanobis distance ``d2 = y^T S^-1 y`` for ``y (..., m)``, ``S (..., m, m)``."""
    y = np.asarray(y, dtype=np.float64)
    S = np.asarray(S, dtype=np.float64)
    if S.shape != y.shape + y.shape[-1:]:
        raise InputError(f"mahalanobis2: S shape {S.shape} does not match y shape {y.shape}")
    return np.einsum("...i,...i->...", y, np.linalg.solve(S, y[..., None])[..., 0])


def gate_decision(d2, dof: int, policy: GatePolicy, n_rejected_in_row=None):
    """Decide per measurement whether (and how strongly) to use it.

    Parameters
    ----------
    d2 : (...) squared Mahalanobis distances of the innovations
    dof : measurement dimension m
    policy : the :class:`GatePolicy`
    n_rejected_in_row : (...) int, rejections in a row so far (for forced re-acquisition); default 0

    Returns
    -------
    accept : (...) bool, whether the measurement is used
    r_scale : (...) float >= 1, factor on ``R`` (``d2 / threshold`` above the gate for ``"inflate"``,
        else 1)
    """
    d2 = np.asarray(d2, dtype=np.float64)
    thr = policy.threshold(dof)
    r_scale = np.ones_like(d2)
    if policy.mode == "none":
        return np.ones(d2.shape, dtype=bool), r_scale
    if policy.mode == "inflate":
        r_scale = np.where(d2 > thr, d2 / thr, 1.0)  # R <- R d2/thr puts the inflated distance near the gate
        return np.ones(d2.shape, dtype=bool), r_scale
    accept = d2 <= thr
    if policy.max_consecutive_rejects > 0 and n_rejected_in_row is not None:
        accept = accept | (np.asarray(n_rejected_in_row) >= policy.max_consecutive_rejects)
    return accept, r_scale


def reject_speed_outliers(t_s, pos, max_speed_mps: float, sigma_m=None) -> np.ndarray:
    """Flag fixes that imply an impossible speed from the last accepted fix (pre-filter, no state).

    A fix ``k`` is rejected when ``|p_k - p_last| > max_speed * (t_k - t_last) + 3 sqrt(2) sigma``
    where ``p_last`` is the last accepted fix. Causal, so it can run online.

    Parameters
    ----------
    t_s : (M,) fix times [s], increasing
    pos : (M,3) or (M,2) fix positions [m]
    max_speed_mps : largest plausible speed [m/s]
    sigma_m : optional (M,) or scalar horizontal std of the fixes [m] (tolerance for noise)

    Returns
    -------
    (M,) bool, True where the fix is kept
    """
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(pos, dtype=np.float64)
    if p.ndim != 2 or len(p) != len(t):
        raise InputError(f"reject_speed_outliers: pos must be (M,2|3) matching t_s ({len(t)}), got {p.shape}")
    sig = np.zeros(len(t)) if sigma_m is None else np.broadcast_to(np.asarray(sigma_m, dtype=np.float64), t.shape)
    keep = np.zeros(len(t), dtype=bool)
    last = -1
    for k in range(len(t)):
        if last < 0:
            keep[k] = True
            last = k
            continue
        tol = max_speed_mps * (t[k] - t[last]) + 3.0 * math.sqrt(2.0) * max(sig[k], sig[last])
        if np.linalg.norm(p[k] - p[last]) <= tol:
            keep[k] = True
            last = k
    return keep
