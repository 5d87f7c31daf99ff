"""Trajectory error metrics: time association, alignment, ATE, RPE, per-axis errors, RMSE curves, NEES/NIS.

Our own implementation (not evo). Conventions as in :mod:`bslam.geometry`: poses are camera-to-world
``(N,4,4)`` float64, positions in metres, times in seconds.

Alignment modes (``align=``), all fitted on positions with :func:`bslam.geometry.umeyama`:

* ``"none"``   -- compare as given;
* ``"se3"``    -- rotation + translation (6 DoF);
* ``"sim3"``   -- rotation + translation + scale (7 DoF; for monocular VO);
* ``"posyaw"`` -- translation + rotation about world Z only (4 DoF; gravity known, e.g. GNSS/INS);
* ``"posyaw-scale"`` -- ``posyaw`` plus scale (5 DoF).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bslam import geometry as geo
from bslam.errors import InputError, TimestampError
from bslam.trajectory import Trajectory

__all__ = [
    "ALIGN_MODES",
    "associate",
    "matched_poses",
    "fit_alignment",
    "ErrorStats",
    "error_stats",
    "ATEResult",
    "ate",
    "RPEResult",
    "rpe",
    "per_axis_errors",
    "rmse_per_axis",
    "cumulative_rmse",
    "monte_carlo_rmse",
    "ChiSquareSummary",
    "chi2_mean_bounds",
    "chi2_frame_bounds",
    "chi2_summary",
    "binomial_interval",
    "nees",
]

ALIGN_MODES = ("none", "se3", "sim3", "posyaw", "posyaw-scale")


# ----------------------------------------------------------------------------- time association

def associate(t_ref, t_est, max_dt_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one nearest-time matching of two sorted time stamp lists.

    For each estimate time the nearest reference time is taken; pairs farther apart than
    ``max_dt_s`` are dropped, and when several estimates claim the same reference stamp only the
    closest is kept.

    Parameters
    ----------
    t_ref : (N,) strictly increasing reference times [s]
    t_est : (M,) strictly increasing estimate times [s]
    max_dt_s : largest accepted ``|t_ref[i] - t_est[j]|`` [s]

    Returns
    -------
    (i_ref (K,), i_est (K,)) index arrays, both increasing.
    """
    t_ref = _times(t_ref, "t_ref")
    t_est = _times(t_est, "t_est")
    if max_dt_s < 0 or not np.isfinite(max_dt_s):
        raise InputError(f"associate: max_dt_s must be finite and >= 0, got {max_dt_s!r}")
    k = np.searchsorted(t_ref, t_est)
    lo = np.clip(k - 1, 0, len(t_ref) - 1)
    hi = np.clip(k, 0, len(t_ref) - 1)
    pick = np.where(np.abs(t_ref[lo] - t_est) <= np.abs(t_ref[hi] - t_est), lo, hi)
    dt = np.abs(t_ref[pick] - t_est)
    ok = dt <= max_dt_s + 1e-12
    j = np.nonzero(ok)[0]
    i = pick[ok]
    d = dt[ok]
    # keep, per reference index, the closest estimate
    order = np.lexsort((d, i))
    i_sorted = i[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = i_sorted[1:] != i_sorted[:-1]
    keep = np.sort(order[first])
    return i[keep], j[keep]


def matched_poses(ref: Trajectory, est: Trajectory, interpolate: bool = True,
                  max_dt_s: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference and estimate poses at common times.

    With ``interpolate=True`` the reference is interpolated (linear position, slerp rotation) at
    every estimate time inside the reference's time span; otherwise stamps are matched with
    :func:`associate` within ``max_dt_s``.

    Returns
    -------
    (t_s (K,), T_ref (K,4,4), T_est (K,4,4))
    """
    if interpolate:
        inside = (est.t_s >= ref.t_s[0] - 1e-9) & (est.t_s <= ref.t_s[-1] + 1e-9)
        if not inside.any():
            raise TimestampError(
                f"no estimate time inside the reference span [{ref.t_s[0]}, {ref.t_s[-1]}] s "
                f"(estimate spans [{est.t_s[0]}, {est.t_s[-1]}] s)")
        t = est.t_s[inside]
        return t, ref.at(t), np.array(est.T_world_cam[inside])
    i, j = associate(ref.t_s, est.t_s, max_dt_s)
    if len(i) == 0:
        raise TimestampError(f"no estimate time within {max_dt_s} s of a reference time")
    return np.array(est.t_s[j]), np.array(ref.T_world_cam[i]), np.array(est.T_world_cam[j])


def _times(t, name):
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or len(t) == 0:
        raise TimestampError(f"{name}: expected a non-empty 1-D array of times, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise TimestampError(f"{name}: times must be finite")
    if np.any(np.diff(t) <= 0):
        raise TimestampError(f"{name}: times must be strictly increasing")
    return t


# ----------------------------------------------------------------------------- alignment

def fit_alignment(p_est, p_ref, align: str = "se3", n_first: int | None = None) -> geo.Similarity:
    """Similarity ``p_ref ≈ s R p_est + t`` for an alignment mode (see module docstring).

    Parameters
    ----------
    p_est, p_ref : (N,3) corresponding positions [m]
    align : one of :data:`ALIGN_MODES`
    n_first : fit on the first ``n_first`` pairs only (``None``: all)
    """
    if align not in ALIGN_MODES:
        raise InputError(f"align: unknown alignment {align!r}; choose one of {', '.join(ALIGN_MODES)}")
    p_est = np.asarray(p_est, dtype=np.float64)
    p_ref = np.asarray(p_ref, dtype=np.float64)
    if align == "none":
        return geo.Similarity(1.0, np.eye(3), np.zeros(3))
    if n_first is not None:
        if n_first < 2:
            raise InputError(f"align n_first must be >= 2, got {n_first}")
        p_est, p_ref = p_est[:n_first], p_ref[:n_first]
    yaw_only = align.startswith("posyaw")
    with_scale = align in ("sim3", "posyaw-scale")
    return geo.umeyama(p_est, p_ref, with_scale=with_scale, yaw_only=yaw_only)


# ----------------------------------------------------------------------------- statistics

@dataclass(frozen=True)
class ErrorStats:
    """Summary statistics of non-negative errors ``e_k`` (same unit as the errors)."""

    rmse: float  #: sqrt(mean(e^2))
    mean: float
    median: float
    std: float
    min: float
    max: float
    n: int

    def as_dict(self) -> dict:
        return {"rmse": self.rmse, "mean": self.mean, "median": self.median, "std": self.std,
                "min": self.min, "max": self.max, "n": self.n}


def error_stats(e) -> ErrorStats:
    """:class:`ErrorStats` of a 1-D error array (NaNs are ignored; all-NaN gives NaN stats)."""
    e = np.asarray(e, dtype=np.float64).ravel()
    e = e[np.isfinite(e)]
    if len(e) == 0:
        nan = float("nan")
        return ErrorStats(nan, nan, nan, nan, nan, nan, 0)
    return ErrorStats(
        rmse=float(np.sqrt(np.mean(e * e))),  # RMSE = sqrt(1/N sum e_k^2)
        mean=float(np.mean(e)), median=float(np.median(e)), std=float(np.std(e)),
        min=float(np.min(e)), max=float(np.max(e)), n=int(len(e)))


def per_axis_errors(p_est, p_ref) -> np.ndarray:
    """Signed per-axis position error ``p_est - p_ref`` ``(N,3)`` [m]."""
    p_est = np.asarray(p_est, dtype=np.float64)
    p_ref = np.asarray(p_ref, dtype=np.float64)
    if p_est.shape != p_ref.shape or p_est.shape[-1] != 3:
        raise InputError(f"per_axis_errors: shapes differ or are not (...,3): {p_est.shape} vs {p_ref.shape}")
    return p_est - p_ref


def rmse_per_axis(err, axis: int = 0) -> np.ndarray:
    """RMSE of signed errors along ``axis``: ``sqrt(mean(err^2))`` (NaNs ignored), e.g. ``(N,3) -> (3,)``."""
    err = np.asarray(err, dtype=np.float64)
    return np.sqrt(np.nanmean(err * err, axis=axis))


def cumulative_rmse(err) -> np.ndarray:
    """Running RMSE over frames: ``r_k = sqrt(1/(k+1) sum_{i<=k} err_i^2)`` for ``(N,...)`` errors."""
    err = np.asarray(err, dtype=np.float64)
    n = np.arange(1, len(err) + 1).reshape((-1,) + (1,) * (err.ndim - 1))
    return np.sqrt(np.cumsum(err * err, axis=0) / n)


def monte_carlo_rmse(err_runs) -> np.ndarray:
    """Per-frame RMSE across Monte Carlo runs: ``(M,N,3) -> (N,3)``, ``sqrt(1/M sum_m err_mk^2)``.

    This is the paper's "RMSE position error" curve.
    """
    err_runs = np.asarray(err_runs, dtype=np.float64)
    if err_runs.ndim < 2:
        raise InputError(f"monte_carlo_rmse: expected (M,N,...) errors, got shape {err_runs.shape}")
    return np.sqrt(np.nanmean(err_runs * err_runs, axis=0))


# ----------------------------------------------------------------------------- ATE

@dataclass(frozen=True, eq=False)
class ATEResult:
    """Absolute trajectory error after alignment.

    Attributes
    ----------
    t_s : (K,) times of the compared poses [s]
    errors_xyz : (K,3) signed per-axis position error, aligned estimate minus reference [m]
    trans_error : (K,) position error norm [m]
    rot_error_deg : (K,) rotation error angle of ``R_ref^T R_est_aligned`` [deg]
    trans : :class:`ErrorStats` of ``trans_error`` [m]
    rot : :class:`ErrorStats` of ``rot_error_deg`` [deg]
    rmse_xyz : (3,) per-axis RMSE [m]
    alignment : the fitted :class:`~bslam.geometry.Similarity` (estimate -> reference)
    align : the alignment mode
    """

    t_s: np.ndarray
    errors_xyz: np.ndarray
    trans_error: np.ndarray
    rot_error_deg: np.ndarray
    trans: ErrorStats
    rot: ErrorStats
    rmse_xyz: np.ndarray
    alignment: geo.Similarity
    align: str
    T_est_aligned: np.ndarray = field(repr=False)

    def as_dict(self) -> dict:
        a = self.alignment
        return {
            "align": self.align, "n": int(len(self.t_s)),
            "trans_m": self.trans.as_dict(), "rot_deg": self.rot.as_dict(),
            "rmse_xyz_m": [float(v) for v in self.rmse_xyz],
            "alignment": {"scale": a.scale, "R": a.R.tolist(), "t": a.t.tolist()},
        }


def ate(ref: Trajectory, est: Trajectory, align: str = "se3", n_align: int | None = None,
        interpolate: bool = True, max_dt_s: float = 0.01) -> ATEResult:
    """Absolute trajectory error of ``est`` against ``ref``.

    Poses are matched in time (:func:`matched_poses`), the estimate is aligned to the reference
    (:func:`fit_alignment`, on the first ``n_align`` matched pairs or all), then per pose
    ``e_k = s R p_est_k + t - p_ref_k`` and the rotation error ``angle(R_ref_k^T R R_est_k)``.
    """
    t, T_ref, T_est = matched_poses(ref, est, interpolate=interpolate, max_dt_s=max_dt_s)
    S = fit_alignment(T_est[:, :3, 3], T_ref[:, :3, 3], align, n_first=n_align)
    T_al = S.apply_poses(T_est)
    err = per_axis_errors(T_al[:, :3, 3], T_ref[:, :3, 3])
    en = np.linalg.norm(err, axis=1)
    R_err = np.einsum("nji,njk->nik", T_ref[:, :3, :3], T_al[:, :3, :3])  # R_ref^T R_est
    rot = geo.rotation_angle_deg(R_err)
    return ATEResult(t, err, en, rot, error_stats(en), error_stats(rot), rmse_per_axis(err), S, align, T_al)


# ----------------------------------------------------------------------------- RPE

@dataclass(frozen=True, eq=False)
class RPEResult:
    """Relative pose error over pairs ``(i, j)`` separated by ``delta`` frames or metres.

    Attributes
    ----------
    pairs : (K,2) index pairs into the matched poses
    t_s : (K,) time of the first pose of each pair [s]
    trans_error : (K,) translation norm of ``E = (T_ref_i^-1 T_ref_j)^-1 (T_est_i^-1 T_est_j)`` [m]
    rot_error_deg : (K,) rotation angle of ``E`` [deg]
    trans_error_pct : (K,) translation error per travelled distance [%] (``unit='m'`` only, else NaN)
    """

    pairs: np.ndarray
    t_s: np.ndarray
    trans_error: np.ndarray
    rot_error_deg: np.ndarray
    trans_error_pct: np.ndarray
    trans: ErrorStats
    rot: ErrorStats
    delta: float
    unit: str
    scale: float

    def as_dict(self) -> dict:
        d = {"delta": self.delta, "unit": self.unit, "n_pairs": int(len(self.pairs)), "scale": self.scale,
             "trans_m": self.trans.as_dict(), "rot_deg": self.rot.as_dict()}
        if self.unit == "m":
            d["trans_pct"] = error_stats(self.trans_error_pct).as_dict()
        return d


def rpe(ref: Trajectory, est: Trajectory, delta: float = 1, unit: str = "frames", scale: float | str = 1.0,
        interpolate: bool = True, max_dt_s: float = 0.01) -> RPEResult:
    """Relative pose error (drift over a fixed distance or number of frames).

    Parameters
    ----------
    delta : separation of the pose pairs: a number of matched poses (``unit='frames'``, integer
        >= 1) or a travelled distance along the reference (``unit='m'``; the second pose is the
        first whose reference path length from the first reaches ``delta``).
    scale : factor applied to the estimate's translations before comparing (``1``), or ``"sim3"``
        to take it from a Sim(3) fit of the positions (monocular VO has no metric scale).

    Notes
    -----
    ``E_ij = (T_ref_i^{-1} T_ref_j)^{-1} (T_est_i^{-1} T_est_j)``; a rigid alignment of the
    estimate cancels out of ``E``, only its scale matters.
    """
    if unit not in ("frames", "m"):
        raise InputError(f"rpe: unit must be 'frames' or 'm', got {unit!r}")
    if not np.isfinite(delta) or delta <= 0:
        raise InputError(f"rpe: delta must be > 0, got {delta!r}")
    t, T_ref, T_est = matched_poses(ref, est, interpolate=interpolate, max_dt_s=max_dt_s)
    if scale == "sim3":
        s = fit_alignment(T_est[:, :3, 3], T_ref[:, :3, 3], "sim3").scale
    elif isinstance(scale, str):
        raise InputError(f"rpe: scale must be a number or 'sim3', got {scale!r}")
    else:
        s = float(scale)
    T_est = np.array(T_est)
    T_est[:, :3, 3] *= s
    n = len(t)
    if unit == "frames":
        d = int(delta)
        if d != delta:
            raise InputError(f"rpe: delta in frames must be an integer, got {delta!r}")
        i = np.arange(0, max(n - d, 0))
        j = i + d
    else:
        steps = np.linalg.norm(np.diff(T_ref[:, :3, 3], axis=0), axis=1)
        s_cum = np.concatenate([[0.0], np.cumsum(steps)])
        j_all = np.searchsorted(s_cum, s_cum + delta - 1e-12, side="left")
        i = np.nonzero(j_all < n)[0]
        j = j_all[i]
    pairs = np.stack([i, j], axis=1).astype(np.int64)
    if len(pairs) == 0:
        raise InputError(f"rpe: no pose pair separated by {delta} {unit} among {n} matched poses")
    rel_ref = geo.invert(T_ref[i]) @ T_ref[j]
    rel_est = geo.invert(T_est[i]) @ T_est[j]
    E = geo.invert(rel_ref) @ rel_est
    te = np.linalg.norm(E[:, :3, 3], axis=1)
    re = geo.rotation_angle_deg(E[:, :3, :3])
    if unit == "m":
        dist = s_cum[j] - s_cum[i]
        pct = 100.0 * te / np.where(dist > 0, dist, np.nan)
    else:
        pct = np.full(len(te), np.nan)
    return RPEResult(pairs, t[i], te, re, pct, error_stats(te), error_stats(re), float(delta), unit, s)


# ----------------------------------------------------------------------------- NEES / NIS

def nees(err, P) -> np.ndarray:
    """Normalised (estimation or innovation) error squared per sample: ``e^T P^-1 e``.

    Parameters
    ----------
    err : (..., n) errors (estimate minus truth, or innovations)
    P : (..., n, n) their covariances

    Returns
    -------
    (...) values; a consistent filter gives chi-square(n) distributed values.
    """
    err = np.asarray(err, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    if P.shape != err.shape + err.shape[-1:]:
        raise InputError(f"nees: covariance shape {P.shape} does not match error shape {err.shape}")
    x = np.linalg.solve(P, err[..., None])[..., 0]  # P^-1 e
    return np.einsum("...i,...i->...", err, x)


@dataclass(frozen=True)
class ChiSquareSummary:
    """Average NEES/NIS against its two-sided chi-square confidence bounds.

    The consistency ``verdict`` is the standard Monte Carlo test: for ``n_runs`` independent runs and
    ``dof`` degrees of freedom the per-frame average over runs times ``n_runs`` is
    chi-square(``n_runs*dof``) for a consistent filter; the verdict is True when at least
    ``confidence - 0.05`` of the frames lie within those per-frame bounds (``frac_frames_inside``),
    and None (no verdict) for a single run: consecutive frames of one run are autocorrelated, so their
    mean is no chi-square(``N*dof``) / ``N`` variable.

    ``mean`` (all samples), ``lower``/``upper`` (bounds of a mean of ``N`` independent samples) and
    ``inside`` (the mean within them) are kept as information only.
    """

    mean: float
    lower: float
    upper: float
    inside: bool
    dof: int
    n_samples: int
    frac_frames_inside: float  #: fraction of frames whose run-average lies in the per-frame bounds
    confidence: float
    n_runs: int = 1
    verdict: bool | None = None  #: Monte Carlo per-frame test (None: single run, no verdict)
    frac_frames_below: float = float("nan")  #: run-average under the lower bound: covariance too wide (conservative)
    frac_frames_above: float = float("nan")  #: run-average over the upper bound: covariance too small (overconfident)

    @property
    def direction(self) -> str | None:
        """Which way a failed test fails: ``"conservative"`` (more frames under the lower bound: the covariance is
        larger than the errors), ``"overconfident"`` (more over the upper bound), None when it passes or has no
        verdict."""
        if self.verdict is None or self.verdict:
            return None
        return "conservative" if self.frac_frames_below > self.frac_frames_above else "overconfident"

    def as_dict(self) -> dict:
        return {"mean": self.mean, "lower": self.lower, "upper": self.upper, "inside": self.inside,
                "dof": self.dof, "n_samples": self.n_samples, "frac_frames_inside": self.frac_frames_inside,
                "confidence": self.confidence, "n_runs": self.n_runs, "verdict": self.verdict,
                "frac_frames_below": self.frac_frames_below, "frac_frames_above": self.frac_frames_above,
                "direction": self.direction,
                "verdict_basis": ("Monte Carlo average per frame vs chi-square bounds" if self.n_runs > 1
                                  else "none (single run: mean is information only)")}


def chi2_mean_bounds(dof: int, n_samples, alpha: float = 0.05):
    """Two-sided ``1-alpha`` interval of the mean of ``n_samples`` independent chi-square(``dof``) values.

    ``n * mean ~ chi2(n dof)``, so the bounds are ``chi2.ppf(alpha/2, n dof) / n`` and
    ``chi2.ppf(1 - alpha/2, n dof) / n``. The one bounds function of bslam: the Monte Carlo verdict
    (:func:`chi2_summary`) and the bands drawn beside NEES series both use it.

    Parameters
    ----------
    dof : degrees of freedom of one value
    n_samples : int, or an int array (e.g. each frame's count of finite runs); entries < 1 give NaN bounds
    alpha : 1 - confidence

    Returns
    -------
    (lower, upper) : floats for an int ``n_samples``, else arrays of its shape
    """
    from scipy.stats import chi2

    n = np.asarray(n_samples)
    if not np.issubdtype(n.dtype, np.integer):
        if not np.all(n == np.round(n)):
            raise InputError(f"chi2_mean_bounds: n_samples must be whole numbers, got {n_samples!r}")
        n = n.astype(np.int64)
    if int(dof) < 1:
        raise InputError(f"chi2_mean_bounds: dof must be >= 1, got {dof!r}")
    if not 0 < alpha < 1:
        raise InputError(f"chi2_mean_bounds: alpha must be in (0, 1), got {alpha!r}")
    ok = n >= 1
    k = np.where(ok, n, 1) * int(dof)
    lo = np.where(ok, chi2.ppf(alpha / 2, k) / np.where(ok, n, 1), np.nan)
    hi = np.where(ok, chi2.ppf(1 - alpha / 2, k) / np.where(ok, n, 1), np.nan)
    if n.ndim == 0:
        return float(lo), float(hi)
    return lo, hi


def binomial_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) two-sided interval of a rate seen ``k`` times in ``n`` independent tries.

    ``lower = Beta.ppf(a/2; k, n-k+1)`` (0 for ``k = 0``), ``upper = Beta.ppf(1-a/2; k+1, n-k)`` (1 for
    ``k = n``), ``a = 1 - confidence``: it covers the true rate in at least ``confidence`` of repeats for every
    rate (conservative). Used where a run's outcome is random (upstream DSO is multi-threaded): 12 of 12 runs
    give 0.74-1.00, 7 of 12 give 0.28-0.85.

    Parameters
    ----------
    k : successes (whole number, 0 <= k <= n); n : tries (>= 1); confidence : in (0, 1)

    Returns
    -------
    ``(lower, upper)``: rates in [0, 1]
    """
    from scipy.stats import beta

    if not (isinstance(n, (int, np.integer)) and isinstance(k, (int, np.integer))) or n < 1 or not 0 <= k <= n:
        raise InputError(f"binomial_interval: need whole numbers 0 <= k <= n, n >= 1; got k={k!r}, n={n!r}")
    if not 0 < confidence < 1:
        raise InputError(f"binomial_interval: confidence must be in (0, 1), got {confidence!r}")
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def chi2_frame_bounds(values, dof: int, confidence: float = 0.95):
    """Per-frame Monte Carlo average of ``values (M,N)`` and its chi-square bounds from each frame's own count.

    A frame's average is over its finite runs only, so its bounds are those of a mean of that many
    values (:func:`chi2_mean_bounds`); a frame where no run is finite gets NaN everywhere.

    Returns
    -------
    mean (N,), lower (N,), upper (N,), count (N,) int: finite runs per frame
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[None]
    if v.ndim != 2:
        raise InputError(f"chi2_frame_bounds: expected (N,) or (M,N) values, got shape {v.shape}")
    finite = np.isfinite(v)
    count = finite.sum(axis=0)
    total = np.where(finite, v, 0.0).sum(axis=0)
    mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    lo, hi = chi2_mean_bounds(dof, count, 1.0 - confidence)
    return mean, lo, hi, count


def chi2_summary(values, dof: int, confidence: float = 0.95) -> ChiSquareSummary:
    """Summarise NEES/NIS values ``(N,)`` (one run) or ``(M,N)`` (M Monte Carlo runs) of ``dof`` dimensions."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[None]
    if v.ndim != 2:
        raise InputError(f"chi2_summary: expected (N,) or (M,N) values, got shape {v.shape}")
    if not (0 < confidence < 1):
        raise InputError(f"chi2_summary: confidence must be in (0, 1), got {confidence!r}")
    finite = np.isfinite(v)
    n = int(finite.sum())
    if n == 0:
        nan = float("nan")
        return ChiSquareSummary(nan, nan, nan, False, int(dof), 0, nan, confidence, int(v.shape[0]), None)
    mean = float(np.mean(v[finite]))
    lo, hi = chi2_mean_bounds(dof, n, 1.0 - confidence)
    m = v.shape[0]
    # each frame judged against the bounds of its own number of finite runs
    per_frame, flo, fhi, _count = chi2_frame_bounds(v, dof, confidence)
    ok = np.isfinite(per_frame)
    flo, fhi = flo[ok], fhi[ok]
    nan = float("nan")
    frac = float(np.mean((per_frame[ok] >= flo) & (per_frame[ok] <= fhi))) if ok.any() else nan
    below = float(np.mean(per_frame[ok] < flo)) if ok.any() else nan
    above = float(np.mean(per_frame[ok] > fhi)) if ok.any() else nan
    verdict = bool(frac >= confidence - 0.05) if m > 1 and ok.any() else None
    return ChiSquareSummary(mean, lo, hi, bool(lo <= mean <= hi), int(dof), n, frac, confidence, int(m), verdict,
                            below, above)
