"""The fusion stage: every fusion case on the VO and the fixes, the GPS-period sweep and the Monte Carlo runs
(``fusion/``)."""

from __future__ import annotations

import numpy as np

from bslam.errors import BslamError
from bslam.experiment.steps.common import STREAM_MC, derived_seed, jsonable

__all__ = ["fusion_inputs", "fuse", "run_fusion"]


def fusion_inputs(gt, vo, fixes, vo_placement: str, vo_path, run_dir):
    """The :class:`~bslam.fusion.FusionInputs` of one run: the VO result ``vo`` on the ground-truth frames ``gt``
    (its frame times must be those of ``gt``; ``vo_path`` names it in the error) and the fixes."""
    from bslam.dso.first_map import oracle_uses
    from bslam.fusion import FusionInputs

    if len(vo.t_s) != len(gt) or not np.allclose(vo.t_s, gt.t_s, atol=1e-6):
        raise BslamError(f"VO result has {len(vo.t_s)} frames at other times than the {len(gt)} ground-truth "
                         f"frames ({vo_path})")
    return FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=vo.T_vo_cam, vo_valid=vo.has_pose, vo_segment=vo.segment,
                        vo_placement=vo_placement, gt=gt, meta={"run_dir": str(run_dir)},
                        vo_oracle=tuple(oracle_uses(vo)))


def _sweep_csv(rows: list, monte_carlo: bool) -> str:
    lines = ["case,period_frames,period_s,rmse_x_m,rmse_y_m,rmse_z_m"
             + (",mc_rmse_x_m,mc_rmse_y_m,mc_rmse_z_m" if monte_carlo else "")]
    for row in rows:
        vals = [row["base"], row["period_frames"], f"{row['period_s']:.6g}"] + [f"{row['rmse_m'][a]:.6f}"
                                                                                for a in "xyz"]
        if monte_carlo:
            vals += [f"{row['mc_rmse_m'][a]:.6f}" for a in "xyz"]
        lines.append(",".join(map(str, vals)))
    return "\n".join(lines) + "\n"


def fuse(fc, inputs, gt, vo, out_dir, *, mc_runs: int, mc_seed: int, gnss_model, vo_redraw, log, progress=False,
         gnss_source: str = "", vo_source: str = "") -> dict:
    """Run the fusion cases of a ``[fusion]`` section (``fc``) on ``inputs`` and write ``out_dir``.

    Parameters
    ----------
    fc : :class:`~bslam.experiment.config.FusionConfig`
    inputs : :func:`fusion_inputs`; gt : the ground truth; vo : the VO result (saved beside each case)
    out_dir : the run's ``fusion/`` folder (one folder per case, ``summary.json``, ``monte_carlo.npz``,
        ``gps_period_sweep.csv``)
    mc_runs : Monte Carlo runs per case (0: none); mc_seed : their seed
    gnss_model : ``() -> GnssConfig`` of the redrawn fixes (called only with runs)
    vo_redraw : ``rng -> T_vo_cam (N,4,4)`` (a synthetic VO drawn afresh per run), or None (one fixed VO track)
    log : ``str -> None``; progress : a progress bar over the Monte Carlo cases
    gnss_source, vo_source : the input files, named in warnings

    Returns
    -------
    What the stage's manifest records (cases, sweep length, runs).
    """
    from bslam.experiment.cases import resolve_cases, sweep_cases
    from bslam.experiment.fusion_io import save_fusion_result
    from bslam.fsutil import atomic_output, atomic_write_json, atomic_write_text
    from bslam.fusion import nees, run_case
    from bslam.fusion.inputs import check_fusion_inputs
    from bslam.fusion.montecarlo import monte_carlo_case, redrawn_sources

    cases = resolve_cases(fc)
    sweeps = sweep_cases(fc, cases)
    summary = {"cases": {}, "sweep": [], "monte_carlo": {"runs": 0}}
    for w in check_fusion_inputs(inputs, list(cases) + list(sweeps), vo_min_coverage=fc.vo_min_coverage,
                                 gnss_source=gnss_source, vo_source=vo_source):
        log(f"fusion: WARNING: {w}")
        summary.setdefault("warnings", []).append(w)
    if inputs.has_vo and inputs.n_vo_restarts:
        how = ("causally (chained; re-anchored or re-opened by the filters)" if inputs.vo_placement == "causal"
               else "at their ground-truth origin poses (oracle)")
        log(f"fusion: the VO restarted {inputs.n_vo_restarts} time(s); later segments placed {how}")
    for case in cases:
        res = run_case(case, inputs)
        save_fusion_result(out_dir / case.name, res, gt, vo, inputs=inputs)
        summary["cases"][case.name] = {"case": case.to_dict(), "metrics": res.metrics(gt),
                                       "oracle": list(res.meta.get("oracle", []))}
        log(f"fusion: {case.name}: RMSE x/y/z = " + " / ".join(f"{v:.3f}" for v in res.rmse(gt)) + " m")
        for w in res.meta.get("warnings") or []:  # a method's own doubts about its result (e.g. no convergence)
            log(f"fusion: WARNING: {case.name}: {w}")
            summary.setdefault("warnings", []).append(f"{case.name}: {w}")
    sweep_single = [run_case(sc, inputs).rmse(gt) for sc in sweeps]
    # Monte Carlo: independent GNSS noise draws (simulated GNSS only) and, with a synthetic VO, independent VO
    # draws; the same draws for every case. A rendered VO is one track: results of cases using it are
    # conditional on it (no consistency verdict, see evaluate)
    M = mc_runs
    mc_sweep = []
    if M > 0:
        gcfg = gnss_model()
        summary["monte_carlo"] = {"runs": M, "seed": mc_seed, "redrawn": list(redrawn_sources(vo_redraw))}
        arrays = {}
        todo = list(cases) + list(sweeps)
        it = todo
        if progress:
            from tqdm import tqdm

            it = tqdm(todo, desc=f"fusion Monte Carlo ({M} runs per case)", unit="case", leave=False)
        for c in it:
            err, pcov = monte_carlo_case(inputs, c, gcfg, n_runs=M, seed=mc_seed, vo_redraw=vo_redraw)
            if c in cases:
                arrays[f"{c.name}__errors"] = err
                arrays[f"{c.name}__nees"] = nees(err, pcov)  # x y z, each run with its own covariance
                arrays[f"{c.name}__nees_xy"] = nees(err[..., :2], pcov[..., :2, :2])
                rm = np.sqrt(np.mean(err * err, axis=(0, 1)))
                summary["monte_carlo"][c.name] = {"rmse_m": dict(zip("xyz", map(float, rm))),
                                                  "rmse_xy_m": float(np.hypot(rm[0], rm[1]))}
            else:
                mc_sweep.append(err)
        with atomic_output(out_dir / "monte_carlo.npz") as tmp, open(tmp, "wb") as f:  # a file object: no ".npz" added
            np.savez_compressed(f, **arrays)
    for j, sc in enumerate(sweeps):
        row = {"case": sc.name, "base": sc.name.rsplit("@", 1)[0], "period_frames": sc.gps_period_frames,
               "period_s": sc.gps_period_frames / inputs.fps,
               "rmse_m": dict(zip("xyz", map(float, sweep_single[j])))}
        if M > 0:
            e = mc_sweep[j]
            rm = np.sqrt(np.mean(e * e, axis=(0, 1)))
            row["mc_rmse_m"] = dict(zip("xyz", map(float, rm)))
        summary["sweep"].append(row)
    if sweeps:
        atomic_write_text(out_dir / "gps_period_sweep.csv", _sweep_csv(summary["sweep"], M > 0))
    atomic_write_json(out_dir / "summary.json", jsonable(summary))
    return {"cases": [c.name for c in cases], "sweep": len(sweeps), "monte_carlo_runs": M}


def run_fusion(ctx) -> dict:
    from bslam.experiment.steps.gnss import gnss_model

    cfg = ctx.cfg
    gt, vo = ctx.gt(), ctx.vo()
    inputs = fusion_inputs(gt, vo, ctx.fixes(), cfg.fusion.vo_placement, ctx.p["vo"], ctx.dir)
    vo_redraw = None  # a rendered VO or a file is one fixed track
    if cfg.vo.backend == "synthetic":
        from bslam.experiment.steps.vo_synthetic import synthetic_redraw

        vo_redraw = synthetic_redraw(cfg.vo.settings, gt)
    return fuse(cfg.fusion, inputs, gt, vo, ctx.p["fusion"],
                mc_runs=cfg.fusion.monte_carlo_runs if not cfg.gnss.file else 0,
                mc_seed=derived_seed(cfg.seed, STREAM_MC), gnss_model=lambda: gnss_model(cfg.gnss, ctx.where),
                vo_redraw=vo_redraw, log=ctx.log, progress=ctx.progress, gnss_source=str(ctx.p["gnss_csv"]),
                vo_source=str(ctx.p["vo"]))
