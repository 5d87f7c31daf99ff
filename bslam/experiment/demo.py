"""``bslam demo``: the default experiment (``bslam/experiment/demo.toml``, also ``experiments/demo.toml``).

Two corners of ``city_loop`` at 5 m/s, rendered and tracked by the built-in VO; the paper's cases 1-4 as
published (its x0 = 0 start) and, as a real system would run them (from the first GNSS fix), GNSS only, the
paper's filter with VO velocity and the aware EKF with its RTS smoother; the GPS period sweep of them all with
the gain of VO fusion over GNSS only; Monte Carlo consistency as pass/fail for the cases without VO (the
rendered VO is one track: the cases using it show their NEES given that track, no verdict); plots and a Rerun
recording.
"""

from __future__ import annotations

import os
import resource
import time
from pathlib import Path

from bslam.errors import InputError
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
        if int(frames) < 1:  # in an experiment file 0 means "the whole trajectory"; the demo takes a count
            raise InputError(f"demo: frames must be >= 1, got {frames} (the default is 300 = 12 s)")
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
    t = getattr(res, "timing", None) or {}
    if t:
        lines.append(f"wall time: {res.wall_s:.1f} s; CPU time: {t['cpu_s']:.1f} s (this process and its children, "
                     f"{os.cpu_count()} cores); load average (1 min) at start {t['load_start']:.2f}, "
                     f"at end {t['load_end']:.2f}")
    else:
        lines.append(f"wall time: {res.wall_s:.1f} s")
    return "\n".join(lines)


def _cpu_s() -> float:
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def demo(out=None, *, frames: int | None = None, monte_carlo_runs: int | None = None, width: int | None = None,
         height: int | None = None, spp: int | None = None, verbose: bool = True, progress: bool = True,
         force=()) -> RunResult:
    """Run the demo experiment (render, built-in VO, the paper's cases 1-4 as published and as a real system
    would run, the aware EKF and its smoother, the GPS period sweep). ``res.timing``: CPU time [s] and the
    1-minute load average at the start and the end."""
    t0, c0, l0 = time.perf_counter(), _cpu_s(), os.getloadavg()[0]
    cfg = demo_config(out, frames, monte_carlo_runs, width, height, spp)
    res = run(cfg, verbose=verbose, progress=progress, force=force)
    res.wall_s = time.perf_counter() - t0
    res.timing = {"cpu_s": _cpu_s() - c0, "load_start": l0, "load_end": os.getloadavg()[0]}
    return res
