"""The paper's KF vectorised across runs: a batched numpy/numba Kalman filter (registered ``"paper_kf_numpy"``).

For the linear KF, ``P`` and ``K`` do not depend on the measured values: when all runs share the
update schedule and ``R`` (independent GNSS noise draws of one receiver configuration), the
covariance recursion is done **once** and only the states ``x (B,6)`` are propagated for all runs
at each step. When ``R`` differs between runs, ``P`` is carried per run ``(B,6,6)``. Either way the
equations are those of :mod:`bslam.fusion.paper_kf`, and a batch of one equals the filterpy run.
The Monte Carlo evaluation that drives it is :mod:`bslam.fusion.montecarlo`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from bslam.errors import FusionError, InputError
from bslam.fusion.base import FusionCase, FusionInputs, FusionResult, UpdateLog, nees, register_method
from bslam.fusion.paper_kf import (
    Measurement,
    build_measurements,
    initial_state,
    oracle_uses,
    process_noise,
    resolve_params,
    result_from_arrays,
    transition_matrix,
)

__all__ = ["BatchKFOutput", "batch_kf", "batch_kf_reanchored", "paper_kf_setup", "run_paper_kf_numpy", "PaperKFNumpy"]



@dataclass(eq=False)
class BatchKFOutput:
    """States ``x (B,N,n)``, covariances ``P (N,n,n)`` (shared) or ``(B,N,n,n)``, and per-sensor updates.

    ``updates[sensor] = (frames (K,), innovation (B,K,m), S (K,m,m) or (B,K,m,m), nis (B,K))``.
    """

    x: np.ndarray
    P: np.ndarray
    updates: dict = field(default_factory=dict)

    @property
    def shared_covariance(self) -> bool:
        return self.P.ndim == 3


def batch_kf(F, Q, x0, P0, measurements: list[Measurement], n_frames: int, *, update: str = "joseph",
             predict_at_first_frame: bool = False, keep_innovations: bool = True,
             engine: str = "numba") -> BatchKFOutput:
    """Linear KF over ``n_frames`` frames for a batch of ``B`` runs sharing the update schedule.

    Parameters
    ----------
    F, Q : (n,n) transition and process noise
    x0 : (n,) or (B,n) initial states; P0 : (n,n)
    measurements : streams in update order; ``z`` is ``(N,m)`` (same for all runs) or ``(B,N,m)``,
        NaN rows where absent (the NaN pattern must be the same in every run); ``R`` is ``(N,m,m)``
        (shared) or ``(B,N,m,m)``
    update : ``"joseph"`` ``(I-KH)P(I-KH)^T + KRK^T``, ``"paper"`` ``(I-KH)P(I-KH)^T``, ``"standard"`` ``(I-KH)P``
    engine : ``"numba"`` (shared-``R`` batches in compiled loops, compiled once and cached on disk)
        or ``"numpy"``; both evaluate the same equations (results agree to rounding, ~1e-15)

    Per frame: predict (``x <- F x``, ``P <- F P F^T + Q``; skipped at frame 0 unless
    ``predict_at_first_frame``), then for each stream with a measurement: ``y = z - H x``,
    ``S = H P H^T + R``, ``K = P H^T S^-1``, ``x <- x + K y``, then the ``P`` update.
    """
    F = np.asarray(F, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    nx = F.shape[0]
    x = np.atleast_2d(np.asarray(x0, dtype=np.float64)).copy()
    B = max([x.shape[0]] + [m.z.shape[0] for m in measurements if m.z.ndim == 3]
            + [m.R.shape[0] for m in measurements if m.R.ndim == 4])
    if x.shape[0] not in (1, B):
        raise InputError(f"batch_kf: x0 has {x.shape[0]} rows, batch is {B}")
    x = np.broadcast_to(x, (B, nx)).copy()
    per_run_P = any(m.R.ndim == 4 for m in measurements)
    P = np.broadcast_to(np.asarray(P0, dtype=np.float64), ((B if per_run_P else 1), nx, nx)).copy()
    if update not in ("joseph", "paper", "standard"):
        raise InputError(f"batch_kf: update must be joseph/paper/standard, got {update!r}")
    if engine not in ("numba", "numpy"):
        raise InputError(f"batch_kf: engine must be 'numba' or 'numpy', got {engine!r}")
    streams = []
    for m in measurements:
        z = m.z
        fin = np.all(np.isfinite(z), axis=-1)
        mask = fin if z.ndim == 2 else fin[0]
        if z.ndim == 3 and np.any(fin != mask):
            raise FusionError(f"batch_kf: stream {m.sensor!r}: runs have different update schedules")
        if len(mask) != n_frames:
            raise InputError(f"batch_kf: stream {m.sensor!r} has {len(mask)} frames, expected {n_frames}")
        frames = np.nonzero(mask)[0]
        mdim = m.H.shape[0]
        K_ = len(frames)
        log = {
            "frames": frames,
            "nu": np.zeros((B, K_, mdim)) if keep_innovations else None,
            "S": np.zeros(((B if per_run_P else 1), K_, mdim, mdim)) if keep_innovations else None,
        }
        streams.append((m, mask, log, {f: j for j, f in enumerate(frames)}))
    xs = np.zeros((B, n_frames, nx))
    I = np.eye(nx)
    FT = F.T
    if not per_run_P and engine == "numba" and streams:
        # Shared covariance, compiled: the covariance pass once, then the states of all runs
        Ps = _shared_numba(F, Q, P[0], x, streams, n_frames, update, predict_at_first_frame, xs, keep_innovations)
    elif not per_run_P:
        # Shared covariance: P, S and K do not depend on the measured values, so the covariance
        # recursion runs once on (n,n) arrays, then the states of all runs are propagated with the
        # stored gains.
        P = P[0]
        Ps = np.zeros((n_frames, nx, nx))
        gains = []  # per frame: list of (stream, H^T, K^T, update index, log)
        for k in range(n_frames):
            if k > 0 or predict_at_first_frame:
                P = F @ P @ FT + Q  # P <- F P F^T + Q
            ops = []
            for m, mask, log, pos in streams:
                if not mask[k]:
                    continue
                H = m.H
                Rk = m.R[k]
                PHT = P @ H.T
                S = H @ PHT + Rk  # S = H P H^T + R
                K = PHT @ np.linalg.inv(S)  # K = P H^T S^-1
                I_KH = I - K @ H
                if update == "joseph":
                    P = I_KH @ P @ I_KH.T + K @ Rk @ K.T  # (I-KH) P (I-KH)^T + K R K^T
                elif update == "paper":
                    P = I_KH @ P @ I_KH.T  # (I-KH) P (I-KH)^T
                else:
                    P = I_KH @ P  # (I-KH) P
                j = pos[k]
                if keep_innovations:
                    log["S"][0, j] = S
                ops.append((m, H.T, K.T, j, log))
            gains.append(ops)
            Ps[k] = P
        for k in range(n_frames):
            if k > 0 or predict_at_first_frame:
                x = x @ FT  # x <- F x
            for m, HT, KT, j, log in gains[k]:
                zk = m.z[k] if m.z.ndim == 2 else m.z[:, k]
                y = zk - x @ HT  # y = z - H x
                x = x + y @ KT  # x <- x + K y
                if keep_innovations:
                    log["nu"][:, j] = y
            xs[:, k] = x
    else:
        Ps = np.zeros((B, n_frames, nx, nx))
        for k in range(n_frames):
            if k > 0 or predict_at_first_frame:
                x = x @ FT  # x <- F x
                P = F @ P @ FT + Q  # P <- F P F^T + Q
            for m, mask, log, pos in streams:
                if not mask[k]:
                    continue
                H = m.H
                zk = m.z[k] if m.z.ndim == 2 else m.z[:, k]
                Rk = m.R[k] if m.R.ndim == 3 else m.R[:, k]
                y = zk - x @ H.T  # y = z - H x
                PHT = P @ H.T
                S = H @ PHT + Rk  # S = H P H^T + R
                K = PHT @ np.linalg.inv(S)  # K = P H^T S^-1
                x = x + np.einsum("bij,bj->bi", K, y)  # x <- x + K y
                I_KH = I - K @ H
                KT = np.swapaxes(K, -1, -2)
                if update == "joseph":
                    P = I_KH @ P @ np.swapaxes(I_KH, -1, -2) + K @ Rk @ KT
                elif update == "paper":
                    P = I_KH @ P @ np.swapaxes(I_KH, -1, -2)
                else:
                    P = I_KH @ P
                if keep_innovations:
                    j = pos[k]
                    log["nu"][:, j] = y
                    log["S"][:, j] = S
            xs[:, k] = x
            Ps[:, k] = P
    updates = {}
    for m, _mask, log, _pos in streams:
        if not keep_innovations:
            updates[m.sensor] = (log["frames"], None, None, None)
            continue
        nu, S = log["nu"], log["S"]
        nis = nees(nu, S)  # nu^T S^-1 nu per run and update (S broadcast over runs when shared)
        updates[m.sensor] = (log["frames"], nu, S[0] if not per_run_P else S, nis)
    return BatchKFOutput(xs, Ps, updates)


# ----------------------------------------------------------------------------- compiled shared-covariance path

@njit(cache=True)
def _mm(A, B):  # pragma: no cover - compiled; small dense product in plain loops (fast to compile)
    n, k = A.shape
    m = B.shape[1]
    C = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for t in range(k):
                acc += A[i, t] * B[t, j]
            C[i, j] = acc
    return C


@njit(cache=True)
def _inv_small(S):  # pragma: no cover - compiled; Gauss-Jordan with partial pivoting
    m = S.shape[0]
    A = S.copy()
    X = np.eye(m)
    for c in range(m):
        p = c
        for r in range(c + 1, m):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if p != c:
            for j in range(m):
                A[c, j], A[p, j] = A[p, j], A[c, j]
                X[c, j], X[p, j] = X[p, j], X[c, j]
        d = A[c, c]
        for j in range(m):
            A[c, j] /= d
            X[c, j] /= d
        for r in range(m):
            if r != c:
                f = A[r, c]
                for j in range(m):
                    A[r, j] -= f * A[c, j]
                    X[r, j] -= f * X[c, j]
    return X


@njit(cache=True)
def _cov_pass(F, Q, P0, H, mdim, R, mask, update_code, predict_first):  # pragma: no cover - compiled
    """Shared covariance recursion; H (s,3,n) padded, R (s,N,3,3), mask (s,N). Returns P, K, S per frame."""
    ns, N = mask.shape
    nx = F.shape[0]
    P = P0.copy()
    FT = F.T.copy()
    Ps = np.empty((N, nx, nx))
    K_all = np.zeros((ns, N, nx, 3))
    S_all = np.zeros((ns, N, 3, 3))
    I = np.eye(nx)
    for k in range(N):
        if k > 0 or predict_first:
            P = _mm(_mm(F, P), FT) + Q  # P <- F P F^T + Q
        for s in range(ns):
            if not mask[s, k]:
                continue
            m = mdim[s]
            Hs = H[s, :m, :].copy()
            Rk = R[s, k, :m, :m].copy()
            PHT = _mm(P, Hs.T.copy())
            S = _mm(Hs, PHT) + Rk  # S = H P H^T + R
            K = _mm(PHT, _inv_small(S))  # K = P H^T S^-1
            A = I - _mm(K, Hs)
            if update_code == 0:
                P = _mm(_mm(A, P), A.T.copy()) + _mm(_mm(K, Rk), K.T.copy())  # (I-KH)P(I-KH)^T + KRK^T
            elif update_code == 1:
                P = _mm(_mm(A, P), A.T.copy())  # (I-KH)P(I-KH)^T
            else:
                P = _mm(A, P)  # (I-KH)P
            K_all[s, k, :, :m] = K
            S_all[s, k, :m, :m] = S
        Ps[k] = P
    return Ps, K_all, S_all


@njit(cache=True)
def _state_pass(F, x0, H, mdim, z, per_run, K_all, mask, predict_first, xs, nu):  # pragma: no cover
    """States of all runs with the stored gains. z (s,B or 1,N,3), nu (s,B,N,3) (filled at updates)."""
    B, nx = x0.shape
    ns, N = mask.shape
    x = x0.copy()
    xn = np.empty(nx)
    y = np.empty(3)
    for b in range(B):
        for k in range(N):
            if k > 0 or predict_first:
                for i in range(nx):  # x <- F x
                    acc = 0.0
                    for j in range(nx):
                        acc += F[i, j] * x[b, j]
                    xn[i] = acc
                for i in range(nx):
                    x[b, i] = xn[i]
            for s in range(ns):
                if not mask[s, k]:
                    continue
                m = mdim[s]
                zb = b if per_run[s] else 0
                for r in range(m):  # y = z - H x
                    acc = 0.0
                    for j in range(nx):
                        acc += H[s, r, j] * x[b, j]
                    y[r] = z[s, zb, k, r] - acc
                    nu[s, b, k, r] = y[r]
                for i in range(nx):  # x <- x + K y
                    acc = 0.0
                    for r in range(m):
                        acc += K_all[s, k, i, r] * y[r]
                    x[b, i] += acc
            for i in range(nx):
                xs[b, k, i] = x[b, i]


_UPDATE_CODE = {"joseph": 0, "paper": 1, "standard": 2}


def _shared_numba(F, Q, P0, x, streams, n_frames, update, predict_first, xs, keep_innovations):
    """Pack the streams, run the compiled covariance and state passes; fills ``xs`` and the logs."""
    ns = len(streams)
    nx = F.shape[0]
    B = x.shape[0]
    mdim = np.array([st[0].H.shape[0] for st in streams], dtype=np.int64)
    if mdim.max() > 3:
        raise InputError("batch_kf: the compiled engine supports measurements of up to 3 dimensions")
    H = np.zeros((ns, 3, nx))
    R = np.zeros((ns, n_frames, 3, 3))
    mask = np.zeros((ns, n_frames), dtype=np.bool_)
    per_run = np.array([st[0].z.ndim == 3 for st in streams], dtype=np.bool_)
    z = np.zeros((ns, B if per_run.any() else 1, n_frames, 3))
    for s, (m, msk, _log, _pos) in enumerate(streams):
        d = mdim[s]
        H[s, :d] = m.H
        R[s, :, :d, :d] = m.R
        mask[s] = msk
        zz = m.z if m.z.ndim == 3 else m.z[None]
        z[s, : zz.shape[0], :, :d] = np.where(np.isfinite(zz), zz, 0.0)
    F = np.ascontiguousarray(F)
    Ps, K_all, S_all = _cov_pass(F, np.ascontiguousarray(Q), np.ascontiguousarray(P0), H, mdim, R, mask,
                                 _UPDATE_CODE[update], bool(predict_first))
    nu = np.zeros((ns, B, n_frames, 3))
    _state_pass(F, np.ascontiguousarray(x), H, mdim, z, per_run, K_all, mask, bool(predict_first), xs, nu)
    if keep_innovations:
        for s, (_m, _msk, log, _pos) in enumerate(streams):
            fr = log["frames"]
            log["nu"][:] = nu[s][:, fr, : mdim[s]]
            log["S"][0] = S_all[s, fr, : mdim[s], : mdim[s]]
    return Ps


def batch_kf_reanchored(F, Q, x0, P0, measurements: list[Measurement], n_frames: int, **kw) -> BatchKFOutput:
    """:func:`batch_kf` with the re-anchoring of causally placed VO segments (``Measurement.reanchor``).

    As :func:`~bslam.fusion.paper_kf.run_paper_kf` does: at a re-anchored segment's first frame ``k``
    the stream has no update and the segment's ``z`` is offset per run by ``H x_k - z_k``, ``x_k`` the
    state after the frame's other updates. The covariances (and gains) do not depend on the offsets,
    and the states up to frame ``k`` not on the offsets applied from ``k`` on: so the batch is run once
    per re-anchored segment, in time order, each run giving the ``x_k`` of the next offset, and a last
    time with all offsets (``1 + restarts`` batch runs, every Monte Carlo run at once). A stream after
    the re-anchored one may not update at ``k`` (the paper KF's VO stream comes last).
    """
    anchors = sorted(((si, np.asarray(f, dtype=np.int64)) for si, m in enumerate(measurements) for f in m.reanchor),
                     key=lambda a: int(a[1][0]))
    if not anchors:
        return batch_kf(F, Q, x0, P0, measurements, n_frames, **kw)
    cur = [Measurement(m.sensor, m.H, np.array(m.z, dtype=np.float64), m.R) for m in measurements]
    z_at = {}
    for si, f in anchors:
        k = int(f[0])
        for later in cur[si + 1:]:
            if np.any(np.isfinite(later.z[..., k, :])):
                raise FusionError(f"batch_kf_reanchored: stream {later.sensor!r} updates at the re-anchor frame {k} "
                                  f"after {cur[si].sensor!r}")
        z_at[k] = np.array(cur[si].z[..., k, :])
        cur[si].z[..., k, :] = np.nan  # no update at the anchor frame
    for si, f in anchors:
        k = int(f[0])
        out = batch_kf(F, Q, x0, P0, cur, n_frames, **kw)
        m = cur[si]
        shift = out.x[:, k] @ m.H.T - z_at[k]  # (B, m): H x_k - z_k per run
        z = m.z if m.z.ndim == 3 else np.broadcast_to(m.z, (len(shift),) + m.z.shape)
        z = np.array(z)
        z[:, f[1:]] += shift[:, None, :]
        cur[si] = Measurement(m.sensor, m.H, z, m.R)
    return batch_kf(F, Q, x0, P0, cur, n_frames, **kw)


def paper_kf_setup(inputs: FusionInputs, case: FusionCase):
    """The paper KF's pieces for ``case`` on ``inputs``: ``(params, measurements, info, x0, P0, F, Q)``
    (:func:`~bslam.fusion.paper_kf.resolve_params`, :func:`~bslam.fusion.paper_kf.build_measurements`,
    :func:`~bslam.fusion.paper_kf.initial_state`, ``F``/``Q`` at the frame period)."""
    p = resolve_params(case.params)
    meas, info = build_measurements(inputs, case, p)
    x0, P0 = initial_state(inputs, case, p)
    T = 1.0 / inputs.fps if inputs.n_frames > 1 else 0.0
    return p, meas, info, x0, P0, transition_matrix(T), process_noise(T, p["sv"], p["process_noise"])


def run_paper_kf_numpy(inputs: FusionInputs, case: FusionCase) -> FusionResult:
    """The paper's KF with :func:`batch_kf` (batch of one); same result as :func:`~bslam.fusion.paper_kf.run_paper_kf`."""
    p, meas, info, x0, P0, F, Q = paper_kf_setup(inputs, case)
    out = batch_kf_reanchored(F, Q, x0, P0, meas, inputs.n_frames, update=p["update"],
                              predict_at_first_frame=p["predict_at_first_frame"])
    updates = {}
    for s, (frames, nu, S, nis) in out.updates.items():
        updates[s] = UpdateLog(s, frames, inputs.t_s[frames], nu[0], S, nis[0], np.ones(len(frames), dtype=bool))
    return result_from_arrays(inputs, case, "paper_kf_numpy", out.x[0], out.P, updates, info, p)


class PaperKFNumpy:
    """Registered method ``"paper_kf_numpy"``: the paper's KF on :func:`batch_kf` (fast, same numbers)."""

    def __init__(self, case: FusionCase):
        resolve_params(case.params)
        self.case = case

    def run(self, inputs: FusionInputs) -> FusionResult:
        return run_paper_kf_numpy(inputs, self.case)

    def oracle_uses(self) -> list[str]:
        """What of the ground truth beyond the first pose this case uses (:func:`~bslam.fusion.paper_kf.oracle_uses`)."""
        return oracle_uses(self.case, resolve_params(self.case.params))


register_method("paper_kf_numpy", PaperKFNumpy)
