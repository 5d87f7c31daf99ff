"""Monte Carlo evaluation of the paper's KF, vectorised across runs by a batched numpy Kalman filter.

For the linear KF, ``P`` and ``K`` do not depend on the measured values: when all runs share the
update schedule and ``R`` (independent GNSS noise draws of one receiver configuration), the
covariance recursion is done **once** and only the states ``x (B,6)`` are propagated for all runs
at each step. When ``R`` differs between runs, ``P`` is carried per run ``(B,6,6)``. Either way the
equations are those of :mod:`bslam.fusion.paper_kf`, and a batch of one equals the filterpy run.

The paper's "RMSE position error" curve is :attr:`MonteCarloResult.rmse_per_frame`:
``sqrt(mean_runs e[r, k, axis]^2)`` per frame; :attr:`MonteCarloResult.rmse_overall` is the RMSE
over all runs and all frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from bslam.errors import FusionError, InputError
from bslam.fusion.base import FusionCase, FusionInputs, FusionResult, UpdateLog, nees, rmse_per_axis
from bslam.fusion.paper_kf import (
    POS_IDX,
    Measurement,
    build_measurements,
    gnss_start_fix,
    initial_state,
    lever_arm_offsets,
    placed_inputs,
    process_noise,
    resolve_params,
    result_from_arrays,
    transition_matrix,
)

__all__ = ["BatchKFOutput", "batch_kf", "batch_kf_reanchored", "run_paper_kf_numpy", "MonteCarloResult", "monte_carlo",
           "monte_carlo_case", "gnss_run_seeds", "vo_run_seeds", "draw_vo", "redrawn_sources", "fixed_sources",
           "VERDICT_CONDITIONAL"]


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


def _setup(inputs: FusionInputs, case: FusionCase):
    p = resolve_params(case.params)
    meas, info = build_measurements(inputs, case, p)
    x0, P0 = initial_state(inputs, case, p)
    T = 1.0 / inputs.fps if inputs.n_frames > 1 else 0.0
    return p, meas, info, x0, P0, transition_matrix(T), process_noise(T, p["sv"], p["process_noise"])


def run_paper_kf_numpy(inputs: FusionInputs, case: FusionCase) -> FusionResult:
    """The paper's KF with :func:`batch_kf` (batch of one); same result as :func:`~bslam.fusion.paper_kf.run_paper_kf`."""
    p, meas, info, x0, P0, F, Q = _setup(inputs, case)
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


# ----------------------------------------------------------------------------- Monte Carlo

def gnss_run_seeds(seed: int, n_runs: int) -> list[np.random.Generator]:
    """Independent generators for ``n_runs`` runs (``SeedSequence(seed).spawn``)."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(int(n_runs))]


def vo_run_seeds(seed: int, n_runs: int) -> list[np.random.Generator]:
    """Generators of the VO redraws of ``n_runs`` runs, independent of :func:`gnss_run_seeds` for the same seed
    (``SeedSequence([seed, 1]).spawn``)."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence([int(seed), 1]).spawn(int(n_runs))]


#: What a Monte Carlo verdict is called when some error source the case models was held fixed (one VO track):
#: the chi-square bounds assume every modelled error is redrawn, so such a result is no consistency test.
VERDICT_CONDITIONAL = "conditional"


def redrawn_sources(vo_redraw) -> tuple[str, ...]:
    """The error sources a Monte Carlo redraws per run: ``("gnss",)`` or ``("gnss", "vo")``."""
    return ("gnss", "vo") if vo_redraw is not None else ("gnss",)


def fixed_sources(case: FusionCase, redrawn) -> tuple[str, ...]:
    """The error sources ``case`` models but the Monte Carlo held fixed (empty: the verdict is unconditional).

    A case models the GNSS noise when it uses GPS and the VO's errors when it uses VO. The runs' average NEES
    per frame is chi-square(``runs dof``) / ``runs`` only when every modelled source was redrawn; with one
    VO track for all runs the errors share that track's error and the bounds do not apply.
    """
    used = (["gnss"] if case.gps != "none" else []) + (["vo"] if case.vo != "none" else [])
    return tuple(u for u in used if u not in set(redrawn))


def draw_vo(vo_redraw, inputs: FusionInputs, n_runs: int, seed: int) -> list[np.ndarray] | None:
    """``n_runs`` VO draws ``T_vo_cam (N,4,4)`` from ``vo_redraw(rng)`` (generators :func:`vo_run_seeds`), each
    with the frames that have a pose in ``inputs`` (the runs share one update schedule); None without a redraw."""
    if vo_redraw is None:
        return None
    if not inputs.has_vo:
        raise InputError("monte_carlo: a VO redraw was given but the inputs have no VO")
    out = []
    for g in vo_run_seeds(seed, n_runs):
        T = np.asarray(vo_redraw(g), dtype=np.float64)
        if T.shape != inputs.T_vo_cam.shape:
            raise InputError(f"monte_carlo: a VO redraw has shape {T.shape}, the inputs' VO {inputs.T_vo_cam.shape}")
        if not np.array_equal(np.all(np.isfinite(T), axis=(1, 2)), inputs.vo_valid):
            raise FusionError("monte_carlo: a VO redraw has poses on other frames than the inputs' VO")
        out.append(T)
    return out


def _run_inputs(inputs: FusionInputs, fixes, vos, r: int) -> FusionInputs:
    """Run ``r``'s inputs: its GNSS fixes and, when redrawn, its VO."""
    return inputs.replace(gnss=fixes[r]) if vos is None else inputs.replace(gnss=fixes[r], T_vo_cam=vos[r])


@dataclass(eq=False)
class MonteCarloResult:
    """``M`` runs of one case with independent GNSS noise (and VO errors, when ``redrawn`` says so).

    Attributes
    ----------
    t_s : (N,) frame times; case : the case name; n_runs : M
    errors : (M,N,3) position error per run and frame [m]
    rmse_per_frame : (N,3) ``sqrt(mean_runs e^2)`` per frame (the paper's curve) [m]
    rmse_per_run : (M,3) RMSE over all frames of each run [m]
    rmse_overall : (3,) RMSE over all runs and frames [m]
    nees_position : (M,N) position NEES (3 dof, or the ``nees_axes`` given)
    nees_state : (M,N) full-state NEES (6 dof) when truth states were given, else None
    nis : {sensor: (M,K)} NIS per update; ``nis_dof`` {sensor: m}
    covariance : (N,6,6) shared covariance (or (M,N,6,6))
    """

    t_s: np.ndarray
    case: str
    n_runs: int
    errors: np.ndarray
    nees_position: np.ndarray
    nees_state: np.ndarray | None
    nis: dict
    nis_dof: dict
    covariance: np.ndarray
    nees_axes: str = "xyz"
    states: np.ndarray | None = None
    redrawn: tuple = ("gnss",)  #: error sources redrawn per run (:func:`redrawn_sources`)

    @property
    def rmse_per_frame(self) -> np.ndarray:
        return np.sqrt(np.mean(self.errors**2, axis=0))

    @property
    def rmse_per_run(self) -> np.ndarray:
        return np.sqrt(np.mean(self.errors**2, axis=1))

    @property
    def rmse_overall(self) -> np.ndarray:
        return rmse_per_axis(self.errors.reshape(-1, 3))

    def summary(self) -> dict:
        r = self.rmse_overall
        out = {
            "case": self.case, "n_runs": self.n_runs, "n_frames": len(self.t_s),
            "rmse_m": {"x": float(r[0]), "y": float(r[1]), "z": float(r[2])},
            "nees_position_mean": float(np.mean(self.nees_position)),
            "nis_mean": {k: float(np.mean(v)) for k, v in self.nis.items() if v.size},
            "redrawn": list(self.redrawn),
        }
        if self.nees_state is not None:
            out["nees_state_mean"] = float(np.mean(self.nees_state))
        return out


def monte_carlo(inputs: FusionInputs, case: FusionCase, gnss_config, *, n_runs: int = 100, seed: int = 0,
                truth_state=None, nees_axes: str = "xyz", keep_states: bool = False,
                engine: str = "numba", vo_redraw=None) -> MonteCarloResult:
    """Run ``case`` ``n_runs`` times with GNSS fixes simulated by ``gnss_config`` with independent seeds.

    ``inputs`` supplies frame times, ground truth (required) and VO (its ``gnss`` is replaced). The VO is
    held fixed across runs unless ``vo_redraw`` is given: a function ``rng -> T_vo_cam (N,4,4)`` (e.g. a
    synthetic VO, :func:`bslam.fusion.synthetic.synthetic_vo`) called once per run with its own generator
    (:func:`vo_run_seeds`); only then does a case with VO have every modelled error redrawn
    (:func:`fixed_sources`). ``truth_state (N,6)`` (``[x vx y vy z vz]``) enables the full-state NEES;
    errors are against ``truth_state`` positions when given, else the ground-truth positions.
    ``engine`` is passed to :func:`batch_kf`.
    """
    from bslam.gnss.simulate import simulate_gnss

    if inputs.gt is None:
        raise FusionError("monte_carlo: inputs need ground truth (gt)")
    if int(n_runs) < 1:
        raise InputError(f"monte_carlo: n_runs must be >= 1, got {n_runs}")
    gens = gnss_run_seeds(seed, n_runs)
    gt = inputs.gt
    if len(gt) != inputs.n_frames:
        gt = gt.resample(inputs.t_s)
    fixes = [simulate_gnss(gt, gnss_config, rng=g) for g in gens]
    vos = draw_vo(vo_redraw, inputs, n_runs, seed) if case.vo != "none" else None
    inp0 = _run_inputs(inputs, fixes, vos, 0)
    p, meas, info, x0, P0, F, Q = _setup(inp0, case)
    if vos is not None:  # the VO stream (last) per run; R, schedule and re-anchored segments are shared
        v = meas[-1]
        zs = [v.z] + [build_measurements(_run_inputs(inputs, fixes, vos, r), case, p)[0][-1].z
                      for r in range(1, n_runs)]
        z = np.stack(zs)
        if np.any(np.isfinite(z).all(axis=-1) != np.isfinite(v.z).all(axis=-1)):
            raise FusionError("monte_carlo: the VO redraws give different VO update schedules")
        meas[-1] = Measurement(v.sensor, v.H, z, v.R, v.reanchor)
    if case.gps != "none":
        rows = [0, 1] if case.gps == "xy" else [0, 1, 2]
        idx = inp0.gps_update_index(case.gps_period_frames, case.gps_phase_frames)
        have = (idx >= 0) & ((np.arange(inputs.n_frames) > 0) | (p["update_at_first_frame"] and p["start"] != "gnss"))
        off = lever_arm_offsets(placed_inputs(inp0, p), p)[have]
        z = np.full((n_runs, inputs.n_frames, len(rows)), np.nan)
        for r, fx in enumerate(fixes):
            if len(fx) != len(fixes[0]) or not np.array_equal(fx.t_s, fixes[0].t_s):
                raise FusionError("monte_carlo: GNSS fix times differ between runs")
            off_r = off if vos is None or p.get("lever_arm_cam") is None else \
                lever_arm_offsets(placed_inputs(_run_inputs(inputs, fixes, vos, r), p), p)[have]  # its own VO
            z[r, have] = (fx.enu[idx[have]] - off_r)[:, rows]
        g = meas[0]
        R = g.R
        if p["gps_r"] == "reported":
            covs = np.stack([fx.cov for fx in fixes])
            if not np.allclose(covs, covs[0], rtol=0, atol=0):
                R = np.broadcast_to(R, (n_runs,) + R.shape).copy()
                for r in range(n_runs):
                    R[r, have] = covs[r][idx[have]][:, rows][:, :, rows]
        meas[0] = Measurement(g.sensor, g.H, z, R)
    if p["start"] == "gnss":  # each run starts from its own first fix (same reported covariance in every run)
        i0 = gnss_start_fix(inp0, case)
        if vos is None or p.get("lever_arm_cam") is None:
            off0 = lever_arm_offsets(placed_inputs(inp0, p), p)[0]
        else:  # each draw's first VO orientation
            off0 = np.stack([lever_arm_offsets(placed_inputs(_run_inputs(inputs, fixes, vos, r), p), p)[0]
                             for r in range(n_runs)])
        covs0 = np.stack([fx.cov[i0] for fx in fixes])
        if not np.allclose(covs0, covs0[0], rtol=0, atol=0):
            raise FusionError("monte_carlo: start='gnss' needs the same reported covariance of the first fix in "
                              "every run (the runs share one covariance recursion)")
        x0 = np.broadcast_to(x0, (n_runs, len(x0))).copy()
        x0[:, list(POS_IDX)] = np.stack([fx.enu[i0] for fx in fixes]) - off0
    out = batch_kf_reanchored(F, Q, x0, P0, meas, inputs.n_frames, update=p["update"],
                              predict_at_first_frame=p["predict_at_first_frame"], engine=engine)
    pi = list(POS_IDX)
    if truth_state is not None:
        ts = np.asarray(truth_state, dtype=np.float64)
        if ts.shape != (inputs.n_frames, 6):
            raise InputError(f"monte_carlo: truth_state must be ({inputs.n_frames},6), got {ts.shape}")
        truth_pos = ts[:, pi]
    else:
        ts = None
        truth_pos = gt.positions
    err = out.x[:, :, pi] - truth_pos
    P = out.P
    Pp = P[..., pi, :][..., pi]
    sel = ["xyz".index(a) for a in nees_axes]
    ne_pos = nees(err[..., sel], Pp[..., sel, :][..., sel])
    ne_state = nees(out.x - ts, P) if ts is not None else None
    nis = {s: u[3] for s, u in out.updates.items()}
    dof = {s: (u[1].shape[-1] if u[1] is not None else 0) for s, u in out.updates.items()}
    return MonteCarloResult(t_s=np.array(inputs.t_s), case=case.name, n_runs=int(n_runs), errors=err,
                            nees_position=ne_pos, nees_state=ne_state, nis=nis, nis_dof=dof, covariance=P,
                            nees_axes=nees_axes, states=out.x if keep_states else None,
                            redrawn=redrawn_sources(vos))


def _register():
    from bslam.fusion.base import register_method

    register_method("paper_kf_numpy", PaperKFNumpy)


_register()


def monte_carlo_case(inputs: FusionInputs, case: FusionCase, gnss_config, *, n_runs: int, seed: int = 0,
                     vo_redraw=None):
    """Position errors ``(M,N,3)`` [m] and position covariances ``(M,N,3,3)`` of ``n_runs`` GNSS noise draws
    of any registered method, the same draws (:func:`gnss_run_seeds`) for every case.

    ``vo_redraw`` (``rng -> T_vo_cam (N,4,4)``): each run gets its own VO as well (the same draws,
    :func:`vo_run_seeds`, for every case that uses VO); without it every run uses the inputs' one VO track and the
    result is conditional on it (:func:`fixed_sources`).

    The paper's KF runs as one batch (:func:`monte_carlo`); the aware EKF and its RTS smoother run as one
    batch of the vectorised filter where every draw gets the same filter settings (the initial orientation
    is fitted to each draw's fixes); other methods run once per draw.
    """
    from bslam.fusion.base import run_case
    from bslam.gnss.simulate import simulate_gnss

    if inputs.gt is None:
        raise FusionError("monte_carlo_case: inputs need ground truth (gt)")
    gt = inputs.gt if len(inputs.gt) == inputs.n_frames else inputs.gt.resample(inputs.t_s)
    if case.method in ("paper_kf", "paper_kf_numpy"):  # (re-anchors causally placed VO segments too)
        mc = monte_carlo(inputs, case, gnss_config, n_runs=n_runs, seed=seed, vo_redraw=vo_redraw)
        pi = list(POS_IDX)
        P = mc.covariance[..., pi, :][..., pi]
        return mc.errors, np.broadcast_to(P, mc.errors.shape[:2] + (3, 3))
    fixes = [simulate_gnss(gt, gnss_config, rng=g) for g in gnss_run_seeds(seed, n_runs)]
    vos = draw_vo(vo_redraw, inputs, n_runs, seed) if case.vo != "none" else None
    runs = [_run_inputs(inputs, fixes, vos, r) for r in range(n_runs)]
    if case.method in ("aware_ekf", "aware_ekf_rts"):
        out = _aware_batch(runs, case, gt)
        if out is not None:
            return out
    errs, covs = [], []
    for inp in runs:
        res = run_case(case, inp)
        errs.append(res.position_errors(gt))
        covs.append(res.position_covariance)
    return np.stack(errs), np.stack(covs)


def _aware_batch(runs, case, gt):
    """The aware EKF (RTS) over all draws (``runs``: each draw's inputs) in one vectorised run, or None where the
    draws' settings differ."""
    from dataclasses import replace

    from bslam.fusion.aware_ekf import AwareEKFMethod, run_aware_ekf

    method = AwareEKFMethod(case)
    arrs, cfgs = [], []
    for inp in runs:  # each draw prepared as a single run of the method is
        a, cfg, _ = method.prepare(inp)
        arrs.append(a)
        cfgs.append(cfg)
    scale0 = (np.array([c.scale0 for c in cfgs]), np.array([c.sigma_lam0 for c in cfgs]))  # may differ per draw
    same = [replace(c, scale0=1.0, sigma_lam0=1.0) for c in cfgs]
    if any(c != same[0] for c in same[1:]):
        return None
    cov = np.stack([a["gnss_cov"] for a in arrs]) if method.sigma_gps is None else method.sigma_gps
    smooth = case.method == "aware_ekf_rts"
    res = run_aware_ekf(arrs[0]["t_s"], np.stack([a["vo_pos"] for a in arrs]), np.stack([a["gnss_pos"] for a in arrs]),
                        cov, R0=arrs[0]["R0"], config=cfgs[0], keep_steps=smooth, segment=arrs[0]["segment"],
                        scale0=scale0)
    if smooth:
        from bslam.fusion.smoother import smooth_aware_ekf

        res = smooth_aware_ekf(res)
    return res.positions - gt.positions[None], np.asarray(res.position_cov)
