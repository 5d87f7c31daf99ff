"""Monte Carlo evaluation of fusion cases: independent GNSS (and VO) draws, errors, NEES and NIS per run.

The paper's KF runs all draws as one batch of the vectorised filter (:mod:`bslam.fusion.batch_kf`), the
aware EKF (and its RTS smoother) as one batch of :func:`~bslam.fusion.aware_filter.run_aware_ekf`, any
other method once per draw (:func:`monte_carlo_case`).

The paper's "RMSE position error" curve is :attr:`MonteCarloResult.rmse_per_frame`:
``sqrt(mean_runs e[r, k, axis]^2)`` per frame; :attr:`MonteCarloResult.rmse_overall` is the RMSE
over all runs and all frames.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from bslam.errors import FusionError, InputError
from bslam.fusion.aware_ekf import AwareEKFMethod
from bslam.fusion.aware_filter import run_aware_ekf
from bslam.fusion.base import FusionCase, FusionInputs, nees, rmse_per_axis
from bslam.fusion.batch_kf import batch_kf_reanchored, paper_kf_setup
from bslam.fusion.paper_kf import (
    POS_IDX,
    Measurement,
    build_measurements,
    gnss_start_fix,
    lever_arm_offsets,
    placed_inputs,
)
from bslam.fusion.smoother import smooth_aware_ekf

__all__ = ["MonteCarloResult", "monte_carlo", "monte_carlo_case", "gnss_run_seeds", "vo_run_seeds", "draw_vo",
           "redrawn_sources", "fixed_sources", "VERDICT_CONDITIONAL"]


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
    ``engine`` is passed to :func:`~bslam.fusion.batch_kf.batch_kf`.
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
    p, meas, info, x0, P0, F, Q = paper_kf_setup(inp0, case)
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
    from bslam.fusion.base import run_case  # looked up per call (tests replace it to count per-draw runs)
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
        res = smooth_aware_ekf(res)
    return res.positions - gt.positions[None], np.asarray(res.position_cov)
