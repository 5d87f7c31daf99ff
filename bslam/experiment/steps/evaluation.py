"""The evaluation stage (``metrics.json``, ``summary.txt``, ``plots/``) and the logging stage (``run.rrd``):
both read the run folder's files through the run context (:mod:`bslam.experiment.evaluate`)."""

from __future__ import annotations

from pathlib import Path

from bslam.experiment.steps.common import jsonable

__all__ = ["run_evaluation", "run_logging"]


def run_evaluation(ctx) -> dict:
    from bslam.experiment.evaluate import evaluate_run
    from bslam.fsutil import atomic_write_json, atomic_write_text

    metrics, table, plots = evaluate_run(ctx)
    atomic_write_json(ctx.p["metrics"], jsonable(metrics))
    atomic_write_text(ctx.p["summary"], table + "\n")
    return {"plots": [str(Path(p).relative_to(ctx.dir)) for p in plots]}


def run_logging(ctx) -> dict:
    from bslam.experiment.evaluate import write_run_recording

    write_run_recording(ctx)
    return {"size_bytes": ctx.p["rrd"].stat().st_size}
