"""Rauch-Tung-Striebel smoothing over a whole run (offline evaluation).

For a forward filter with (linearised) transitions ``x_{k+1} = F_{k+1} x_k + w``, predicted
moments ``x_{k+1|k}, P_{k+1|k}`` and filtered moments ``x_{k|k}, P_{k|k}``, the RTS backward pass is

    C_k     = P_{k|k} F_{k+1}^T P_{k+1|k}^-1
    x_{k|N} = x_{k|k} + C_k (x_{k+1|N} - x_{k+1|k})
    P_{k|N} = P_{k|k} + C_k (P_{k+1|N} - P_{k+1|k}) C_k^T

(exact for the linear KF; the extended RTS smoother for the EKF, with the Jacobians recorded by the
forward pass). Smoothing uses every measurement of the run for every frame, so its RMSE is below the
forward filter's wherever the later measurements carry information about earlier states.

* :func:`rts_smooth` — the pure backward pass on arrays (batched over leading axes).
* :func:`rts_smooth_linear` — for a linear KF given only its filtered output, ``F`` and ``Q``.
* :func:`smooth_paper_kf` — a :class:`~bslam.fusion.base.FusionResult` of the paper's KF, smoothed.
* :func:`smooth_aware_ekf` — an :class:`~bslam.fusion.aware_filter.AwareEKFResult` run with
  ``keep_steps=True``, smoothed (scale and alignment too).

Registered methods ``"paper_kf_rts"`` and ``"aware_ekf_rts"`` run the forward filter and smooth it. The
smoother depends on the filters (:mod:`bslam.fusion.paper_kf`, :mod:`bslam.fusion.aware_ekf`), never the reverse.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bslam.errors import FusionError, InputError
from bslam.fusion.aware_ekf import AwareEKFMethod
from bslam.fusion.base import FusionCase, FusionInputs, FusionResult, register_method
from bslam.fusion.paper_kf import POS_IDX, VEL_IDX, PaperKF, process_noise, transition_matrix

__all__ = [
    "rts_smooth",
    "rts_smooth_linear",
    "smooth_paper_kf",
    "smooth_aware_ekf",
    "PaperKFRTS",
    "AwareEKFRTS",
]


def rts_smooth(F, x_pred, P_pred, x_filt, P_filt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RTS backward pass.

    Parameters
    ----------
    F : (..., S, n, n) or (S, n, n) transition (Jacobian) *into* step ``k`` (``F[0]`` unused)
    x_pred, P_pred : (..., S, n), (..., S, n, n) predicted moments at each step
    x_filt, P_filt : (..., S, n), (..., S, n, n) filtered moments at each step

    Returns
    -------
    x_s : (..., S, n) smoothed means; P_s : (..., S, n, n) smoothed covariances;
    C : (..., S, n, n) smoother gains (last one zero)
    """
    x_pred = np.asarray(x_pred, dtype=np.float64)
    x_filt = np.asarray(x_filt, dtype=np.float64)
    P_pred = np.asarray(P_pred, dtype=np.float64)
    P_filt = np.asarray(P_filt, dtype=np.float64)
    F = np.asarray(F, dtype=np.float64)
    if x_filt.shape != x_pred.shape or P_filt.shape != P_pred.shape or P_filt.shape != x_filt.shape + x_filt.shape[-1:]:
        raise InputError(
            f"rts_smooth: shapes disagree: x_pred {x_pred.shape}, x_filt {x_filt.shape}, P_pred {P_pred.shape}, "
            f"P_filt {P_filt.shape}"
        )
    S = x_filt.shape[-2]
    F = np.broadcast_to(F, P_filt.shape)
    if not (np.all(np.isfinite(x_filt)) and np.all(np.isfinite(P_filt))):
        raise FusionError("rts_smooth: the forward pass has non-finite states or covariances")
    xs = x_filt.copy()
    Ps = P_filt.copy()
    C = np.zeros_like(P_filt)
    for k in range(S - 2, -1, -1):
        Fk = F[..., k + 1, :, :]
        PFt = P_filt[..., k, :, :] @ np.swapaxes(Fk, -1, -2)
        # C = P_f F^T P_p^-1 = (P_p^-1 F P_f)^T, P_p symmetric
        Ck = np.swapaxes(np.linalg.solve(P_pred[..., k + 1, :, :], np.swapaxes(PFt, -1, -2)), -1, -2)
        xs[..., k, :] = x_filt[..., k, :] + np.einsum("...ij,...j->...i", Ck, xs[..., k + 1, :] - x_pred[..., k + 1, :])
        Pk = P_filt[..., k, :, :] + Ck @ (Ps[..., k + 1, :, :] - P_pred[..., k + 1, :, :]) @ np.swapaxes(Ck, -1, -2)
        Ps[..., k, :, :] = 0.5 * (Pk + np.swapaxes(Pk, -1, -2))
        C[..., k, :, :] = Ck
    return xs, Ps, C


def rts_smooth_linear(x_filt, P_filt, F, Q) -> tuple[np.ndarray, np.ndarray]:
    """RTS smoothing of a linear KF from its filtered output alone.

    The predictions are rebuilt as ``x_{k+1|k} = F x_{k|k}``, ``P_{k+1|k} = F P_{k|k} F^T + Q``
    (exact for a filter that predicts with ``F, Q`` between every pair of frames).

    Parameters
    ----------
    x_filt : (..., N, n); P_filt : (..., N, n, n); F, Q : (n, n) or (N, n, n) (entry ``k`` maps
        frame ``k-1`` to ``k``)

    Returns
    -------
    x_s (..., N, n), P_s (..., N, n, n)
    """
    x_filt = np.asarray(x_filt, dtype=np.float64)
    P_filt = np.asarray(P_filt, dtype=np.float64)
    N, n = x_filt.shape[-2:]
    F = np.broadcast_to(np.asarray(F, dtype=np.float64), (N, n, n))
    Q = np.broadcast_to(np.asarray(Q, dtype=np.float64), (N, n, n))
    x_pred = x_filt.copy()
    P_pred = P_filt.copy()
    x_pred[..., 1:, :] = np.einsum("kij,...kj->...ki", F[1:], x_filt[..., :-1, :])  # F x_{k-1|k-1}
    P_pred[..., 1:, :, :] = F[1:] @ P_filt[..., :-1, :, :] @ np.swapaxes(F[1:], -1, -2) + Q[1:]
    xs, Ps, _ = rts_smooth(F, x_pred, P_pred, x_filt, P_filt)
    return xs, Ps


def smooth_paper_kf(result: FusionResult) -> FusionResult:
    """RTS-smoothed copy of a ``paper_kf`` :class:`FusionResult` (same frames, method ``paper_kf_rts``).

    Uses the forward run's ``meta["params"]`` (``sv``, ``process_noise``) and ``meta["fps"]`` to rebuild
    ``F`` and ``Q``. Updates (innovations) are those of the forward pass.
    """
    try:
        p = result.meta["params"]
        fps = float(result.meta["fps"])
    except KeyError as e:
        raise FusionError(f"smooth_paper_kf: result.meta lacks {e} (not a paper_kf result?)") from None
    T = 1.0 / fps
    xs, Ps = rts_smooth_linear(result.state, result.covariance, transition_matrix(T),
                               process_noise(T, p["sv"], p["process_noise"]))
    pi, vi = list(POS_IDX), list(VEL_IDX)
    return dataclasses.replace(
        result, state=xs, covariance=Ps, positions_world=xs[:, pi], position_covariance=Ps[:, pi][:, :, pi],
        velocities_world=xs[:, vi], velocity_covariance=Ps[:, vi][:, :, vi], method="paper_kf_rts",
        extras=dict(result.extras), meta={**result.meta, "smoother": "rts"},
    )


def smooth_aware_ekf(result):
    """RTS-smoothed copy of an :class:`~bslam.fusion.aware_filter.AwareEKFResult` (run with ``keep_steps=True``).

    The backward pass runs over every filter step (half steps included) and keeps one state per frame.
    """
    st = result.steps
    if st is None:
        raise FusionError("smooth_aware_ekf: run the aware EKF with keep_steps=True")
    xs, Ps, _ = rts_smooth(st["F"], st["x_pred"], st["P_pred"], st["x_filt"], st["P_filt"])
    sel = np.nonzero(st["frame"] >= 0)[0]
    if len(sel) != len(result.t_s):
        raise FusionError(f"smooth_aware_ekf: {len(sel)} frame steps recorded for {len(result.t_s)} frames")
    return dataclasses.replace(result, x=xs[..., sel, :], P=Ps[..., sel, :, :], meta={**result.meta, "smoother": "rts"})


class PaperKFRTS:
    """Registered method ``"paper_kf_rts"``: the paper's KF (same params) followed by RTS smoothing."""

    def __init__(self, case: FusionCase):
        self._fwd = PaperKF(case)

    def run(self, inputs: FusionInputs) -> FusionResult:
        return smooth_paper_kf(self._fwd.run(inputs))

    def oracle_uses(self) -> list[str]:
        """The forward filter's use of ground truth (:meth:`bslam.fusion.paper_kf.PaperKF.oracle_uses`)."""
        return self._fwd.oracle_uses()


class AwareEKFRTS:
    """Registered method ``"aware_ekf_rts"``: the aware EKF (same params as ``"aware_ekf"``) + RTS."""

    def __init__(self, case: FusionCase):
        self._fwd = AwareEKFMethod(case)

    def run(self, inputs: FusionInputs) -> FusionResult:
        res, arrays = self._fwd.forward(inputs, keep_steps=True)
        return self._fwd.finish(inputs, smooth_aware_ekf(res), arrays, "aware_ekf_rts")


register_method("paper_kf_rts", PaperKFRTS)
register_method("aware_ekf_rts", AwareEKFRTS)
