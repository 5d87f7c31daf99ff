"""Allan deviation of inertial sensor data and the noise figures read from it.

For a rate signal ``x_k`` sampled at ``f = 1 / dt`` with integral ``theta_j = dt * sum_{k<j} x_k``, the
overlapping Allan variance at cluster time ``tau = m dt`` is::

    sigma^2(tau) = 1 / (2 tau^2 (N - 2m + 1)) * sum_j (theta_{j+2m} - 2 theta_{j+m} + theta_j)^2

(``N`` samples, ``N + 1`` integral points, ``j = 0 .. N - 2m``). White noise of density ``N_w``
[unit/sqrt(Hz)] gives ``sigma^2 = N_w^2 / tau`` (slope -1/2 in log-log, ``sigma(1 s) = N_w``); a
random walk of the rate with density ``K`` [unit/s/sqrt(Hz)] gives ``sigma^2 = K^2 tau / 3`` (slope
+1/2, ``sigma(3 s) = K``). :func:`fit_noise_figures` fits both terms jointly (non-negative weighted
least squares on ``sigma^2``, relative residuals, each cluster time weighted by its number of
independent clusters ``T / tau``), which also works where the two lines overlap.
"""

from __future__ import annotations

import numpy as np

from bslam.errors import InputError

__all__ = ["allan_deviation", "log_taus", "fit_noise_figures"]


def log_taus(n_samples: int, rate_hz: float, per_decade: int = 8, max_fraction: float = 0.1) -> np.ndarray:
    """Log-spaced cluster times [s] from one sample to ``max_fraction`` of the record, on whole samples."""
    m_max = max(1, int(n_samples * max_fraction))
    m = np.unique(np.round(np.logspace(0, np.log10(m_max), max(2, int(np.log10(m_max) * per_decade) + 1))))
    return m.astype(np.int64) / float(rate_hz)


def allan_deviation(x, rate_hz: float, taus_s=None) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping Allan deviation of rate samples.

    Parameters
    ----------
    x : (N,) or (N, D) samples at ``rate_hz`` (e.g. gyro [rad/s] or accel [m/s^2] per axis)
    taus_s : cluster times [s] (rounded to whole samples); default :func:`log_taus`

    Returns
    -------
    ``(tau_s (K,), adev (K,) or (K, D))`` in the unit of ``x``.
    """
    a = np.asarray(x, dtype=np.float64)
    one = a.ndim == 1
    a = a[:, None] if one else a
    if a.ndim != 2 or len(a) < 3:
        raise InputError(f"allan_deviation: expected (N,) or (N,D) samples with N >= 3, got {np.shape(x)}")
    n = len(a)
    dt = 1.0 / float(rate_hz)
    taus = log_taus(n, rate_hz) if taus_s is None else np.asarray(taus_s, dtype=np.float64)
    m = np.unique(np.round(taus * rate_hz).astype(np.int64))
    m = m[(m >= 1) & (2 * m <= n)]
    if len(m) == 0:
        raise InputError("allan_deviation: no cluster time fits the record (need 2 tau <= duration)")
    theta = np.vstack([np.zeros((1, a.shape[1])), np.cumsum(a, axis=0) * dt])
    out = np.empty((len(m), a.shape[1]))
    for i, mi in enumerate(m):
        d = theta[2 * mi:] - 2.0 * theta[mi:-mi] + theta[: n + 1 - 2 * mi]
        tau = mi * dt
        out[i] = np.sqrt(np.einsum("ij,ij->j", d, d) / (len(d) * 2.0 * tau * tau))
    tau = m * dt
    return tau, (out[:, 0] if one else out)


def fit_noise_figures(tau_s, adev, duration_s: float, tau_min_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """White-noise density and rate random walk ``(N_w, K)`` from an Allan deviation curve.

    Parameters
    ----------
    tau_s : (K,) cluster times [s]; adev : (K,) or (K, D) Allan deviation
    duration_s : record length [s] (for the weights ``duration_s / tau``)
    tau_min_s : ignore shorter cluster times (default: all)

    Returns
    -------
    ``N_w`` [unit/sqrt(Hz)] and ``K`` [unit/s/sqrt(Hz)], shape ``()`` or ``(D,)``.
    """
    tau = np.asarray(tau_s, dtype=np.float64)
    s = np.asarray(adev, dtype=np.float64)
    one = s.ndim == 1
    s = s[:, None] if one else s
    keep = np.ones(len(tau), bool) if tau_min_s is None else tau >= tau_min_s
    tau, s = tau[keep], s[keep]
    if len(tau) < 2:
        raise InputError("fit_noise_figures: need at least 2 cluster times")
    w = np.sqrt(np.maximum(duration_s / tau - 1.0, 1.0))
    nw, kk = np.empty(s.shape[1]), np.empty(s.shape[1])
    for d in range(s.shape[1]):
        v = s[:, d] ** 2
        A = np.column_stack([1.0 / tau, tau / 3.0]) * (w / v)[:, None]
        coef = np.linalg.lstsq(A, w, rcond=None)[0]
        if np.any(coef < 0):  # one term absent: the better of the two single-term fits (non-negative LS)
            single = [np.array([max(float(A[:, j] @ w) / float(A[:, j] @ A[:, j]), 0.0) if j == i else 0.0
                                for j in range(2)]) for i in range(2)]
            coef = min(single, key=lambda c: float(np.sum((A @ c - w) ** 2)))
        nw[d], kk[d] = np.sqrt(coef)
    return (nw[0], kk[0]) if one else (nw, kk)
