"""Automatic gain control (auto exposure): a rate-limited multiplicative controller.

The controlled quantity is the *total exposure* ``T = t * g`` (exposure time [ms] times analog
gain [1]); the image signal is proportional to it (see :mod:`bslam.effects.photometric`). After
each frame the controller meters the frame's brightness ``m`` and sets the next frame's total

    T_{k+1} = T_k * clip( (lin(target) / lin(m)) ** loop_gain,  1/(1+r),  1+r )

where ``lin`` maps the metered value to the *linear* signal (the inverse camera response applied
to a mean 8-bit value, or the identity when metering the linear signal), so the loop is linear in
``T`` whatever the response curve; ``r`` is the rate limit (maximum relative change of ``t*g`` per
frame: the factor is within ``[1/(1+r), 1+r]``), and ``loop_gain`` in (0, 1] damps the step
(1 = dead-beat on a scene without saturation). Errors smaller than ``deadband`` (relative, in the
linear domain) are ignored, so quantisation noise does not make the exposure hunt.

``T`` is split into exposure and gain preferring exposure (less noise): ``t = clip(T / g_min,
t_min, t_max)``, then ``g = clip(T / t, g_min, g_max)``: gain rises above ``g_min`` only when the
exposure is at its maximum. The controller continues from the total actually applied, so it does
not wind up against the limits.
"""

from __future__ import annotations

import math

import numpy as np

from bslam.errors import InputError

__all__ = ["agc_step", "split_exposure_gain", "linearise_mean"]


def linearise_mean(mean_u8: float, inverse_response_255: np.ndarray) -> float:
    """Linear signal in [0, 1] of a mean 8-bit value: ``G^{-1}(m) / 255`` interpolated between levels.

    ``inverse_response_255`` is the (256,) inverse response ``G^{-1}(k)`` on DSO's 0..255 scale.
    """
    g = np.asarray(inverse_response_255, dtype=np.float64)
    if g.shape != (256,):
        raise InputError(f"inverse_response_255 must have shape (256,), got {g.shape}")
    return float(np.interp(float(mean_u8), np.arange(256.0), g)) / 255.0


def agc_step(total: float, measured_lin: float, target_lin: float, loop_gain: float = 0.6,
             rate_limit: float = 0.15, deadband: float = 0.0) -> float:
    """Next total exposure ``T_{k+1}`` [ms x gain] from this frame's metered linear brightness.

    Parameters
    ----------
    total : float
        ``T_k = t_k g_k`` used for the metered frame (> 0).
    measured_lin, target_lin : float
        Metered and target brightness, both in the linear domain ([0, 1] of full scale).
    loop_gain : float
        Exponent in (0, 1] of the correction ratio.
    rate_limit : float
        ``r > 0``: the factor ``T_{k+1}/T_k`` is clipped to ``[1/(1+r), 1+r]``.
    deadband : float
        Relative linear error below which ``T`` is kept.

    Returns
    -------
    float
        ``T_{k+1}`` before the exposure/gain limits (see :func:`split_exposure_gain`).
    """
    if not (math.isfinite(total) and total > 0):
        raise InputError(f"total exposure must be finite and > 0, got {total}")
    if not (target_lin > 0):
        raise InputError(f"target brightness must be > 0 in the linear domain, got {target_lin}")
    if not (0 < loop_gain <= 1) or not (rate_limit > 0) or deadband < 0:
        raise InputError(f"need 0 < loop_gain <= 1, rate_limit > 0, deadband >= 0; got {loop_gain}, "
                         f"{rate_limit}, {deadband}")
    if not math.isfinite(measured_lin):
        raise InputError(f"measured brightness must be finite, got {measured_lin}")
    if measured_lin <= 0:
        factor = 1.0 + rate_limit  # black frame: open up as fast as allowed
    else:
        ratio = target_lin / measured_lin
        if abs(ratio - 1.0) <= deadband:
            return float(total)
        factor = ratio ** loop_gain
    factor = min(max(factor, 1.0 / (1.0 + rate_limit)), 1.0 + rate_limit)  # rate limit
    return float(total * factor)


def split_exposure_gain(total: float, exposure_min_ms: float, exposure_max_ms: float, gain_min: float,
                        gain_max: float) -> tuple[float, float]:
    """Split ``T = t g`` into exposure [ms] and gain, preferring exposure; both clipped to their limits.

    ``t = clip(T / g_min, t_min, t_max)``, ``g = clip(T / t, g_min, g_max)``. The product equals
    ``T`` unless ``T`` is outside ``[t_min g_min, t_max g_max]``.
    """
    if not (0 < exposure_min_ms <= exposure_max_ms) or not (0 < gain_min <= gain_max):
        raise InputError(f"invalid limits: exposure [{exposure_min_ms}, {exposure_max_ms}] ms, "
                         f"gain [{gain_min}, {gain_max}]")
    t = min(max(total / gain_min, exposure_min_ms), exposure_max_ms)
    g = min(max(total / t, gain_min), gain_max)
    return float(t), float(g)
