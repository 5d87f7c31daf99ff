"""``bslam demo``: the default experiment (``bslam/experiment/demo.toml``, also ``experiments/demo.toml``)."""

from __future__ import annotations

import time
from pathlib import Path

from bslam.experiment.config import experiment_from_dict, experiment_to_dict, load_experiment
from bslam.experiment.runner import RunResult, run

__all__ = ["DEMO_TOML", "demo_config", "demo", "format_report"]

#: The demo experiment shipped with the package.
DEMO_TOML = Path(__file__).with_name("demo.toml")


def demo_config(out=None, frames: int | None = None, monte_carlo_runs: int | None = None, width: int | None = None,
                height: int | None = None, spp: int | None = None):
    """The demo :class:`~bslam.experiment.ExperimentConfig`, with optional overrides."""
    cfg = load_experiment(DEMO_TOML)
    d = experiment_to_dict(cfg)
    if out is not None:
        d["output"] = str(out)
    if frames is not None:
        d["trajectory"]["frames"] = int(frames)
    if monte_carlo_runs is not None:
        d["fusion"]["monte_carlo_runs"] = int(monte_carlo_runs)
    if width is not None:
        d["camera"]["width"] = int(width)
    if height is not None:
        d["camera"]["height"] = int(height)
    if spp is not None:
        d["render"]["spp"] = int(spp)
    return experiment_from_dict(d, file=str(DEMO_TOML), base_dir=str(DEMO_TOML.parent))


def format_report(res: RunResult) -> str:
    """The closing report: summary table, plot and recording paths, how to view, wall time."""
    lines = [res.summary, "", f"run folder: {res.run_dir}"]
    if res.plots:
        lines.append("plots:")
        lines += [f"  {p}" for p in res.plots]
    if res.rrd is not None:
        lines.append(f"Rerun recording: {res.rrd}")
        lines.append(f"  view it: bslam view {res.run_dir}   (or in a browser: bslam view {res.run_dir} --web)")
    lines.append("stages: " + ", ".join(f"{k} {v}" for k, v in res.stages.items()))
    lines.append(f"wall time: {res.wall_s:.1f} s")
    return "\n".join(lines)


def demo(out=None, *, frames: int | None = None, monte_carlo_runs: int | None = None, width: int | None = None,
         height: int | None = None, spp: int | None = None, verbose: bool = True, progress: bool = True,
         force=()) -> RunResult:
    """Run the demo experiment (render, built-in VO, the paper's cases 1-4 and the GPS period sweep)."""
    t0 = time.perf_counter()
    cfg = demo_config(out, frames, monte_carlo_runs, width, height, spp)
    res = run(cfg, verbose=verbose, progress=progress, force=force)
    res.wall_s = time.perf_counter() - t0
    return res
