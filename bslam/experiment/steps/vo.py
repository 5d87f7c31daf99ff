"""The VO stage of a VO that reads frames (``builtin``, ``upstream``, a registered backend) or a result file."""

from __future__ import annotations

from bslam.experiment.steps.common import vo_stage_record

__all__ = ["vo_from_file", "run_vo_file", "run_vo_backend"]


def vo_from_file(path, gt_t_s, out):
    """A bslam VO result (with sidecars) or a bare TUM file at ``path``, matched to the ground-truth frame times
    ``gt_t_s`` (N,) [s], saved to ``out``."""
    from bslam.dso.io import load_vo_result, save_vo_result

    res = load_vo_result(path, frame_t_s=gt_t_s)
    save_vo_result(res, out)
    return res


def run_vo_file(ctx) -> dict:
    """``vo.backend = "file"``: the result in ``vo.file``."""
    return vo_stage_record(vo_from_file(ctx.cfg.resolve_input(ctx.cfg.vo.file), ctx.gt().t_s, ctx.p["vo"]))


def run_vo_backend(ctx) -> dict:
    """A VO backend on the frames (:func:`bslam.dso.run.run_vo`); a ``vo.tum`` of the same backend, settings, code
    and frames (an interrupted stage) is loaded, not run again (a forced stage finds none: the runner moved it
    aside)."""
    from bslam.dso.run import run_vo

    vc = ctx.cfg.vo
    res = run_vo(ctx.sequence(), backend=vc.backend, settings=dict(vc.settings), out=ctx.p["vo"], resume=True)
    return vo_stage_record(res)
