"""The VO stage of ``vo.backend = "synthetic"``: a VO track drawn from the ground truth (no frames), and the
redraws of it that the fusion's Monte Carlo runs use."""

from __future__ import annotations

import numpy as np

from bslam.experiment.steps.common import STREAM_VO, call_with, derived_seed, vo_stage_record

__all__ = ["synthetic_vo_track", "synthetic_redraw", "run_vo_synthetic"]


def synthetic_vo_track(settings: dict, gt, seed: int):
    """The synthetic VO result of ``gt`` with ``[vo.settings]`` (:func:`bslam.fusion.synthetic.synthetic_vo_result`),
    drawn with the VO stream of the master ``seed``."""
    from bslam.fusion.synthetic import synthetic_vo_result

    rng = np.random.default_rng(derived_seed(seed, STREAM_VO))
    res, _truth = call_with(synthetic_vo_result, {**dict(settings), "rng": rng}, "vo.settings", gt)
    return res


def synthetic_redraw(settings: dict, gt):
    """A function ``rng -> T_vo_cam (N,4,4)`` drawing the synthetic VO of ``gt`` afresh (same settings, another
    generator)."""
    from bslam.fusion.synthetic import synthetic_vo

    settings = dict(settings)
    return lambda rng: call_with(synthetic_vo, {**settings, "rng": rng}, "vo.settings", gt)[0]


def run_vo_synthetic(ctx) -> dict:
    from bslam.dso.io import save_vo_result

    res = synthetic_vo_track(ctx.cfg.vo.settings, ctx.gt(), ctx.cfg.seed)
    save_vo_result(res, ctx.p["vo"])
    return vo_stage_record(res)
