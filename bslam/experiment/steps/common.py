"""Small helpers the stage modules share: seeds of the random streams, calling a function with user settings,
JSON-safe values, the export paths. Imports nothing heavy (it is part of every stage's code)."""

from __future__ import annotations

import inspect
from pathlib import Path

import numpy as np

from bslam.errors import ConfigError

__all__ = ["STREAM_GNSS", "STREAM_MC", "STREAM_VO", "STREAM_IMU", "derived_seed", "section_seed", "call_with",
           "jsonable", "export_output", "response_file", "vo_stage_record"]

#: names of an experiment's random streams (:mod:`bslam.seeding`)
STREAM_GNSS, STREAM_MC, STREAM_VO, STREAM_IMU = "gnss", "montecarlo", "vo", "imu0"


def derived_seed(seed: int, stream: str) -> int:
    """A 32-bit seed derived from the master seed and the stream's name (:mod:`bslam.seeding`)."""
    from bslam.seeding import stream_seed

    return stream_seed(seed, stream)


def section_seed(master: int, own: int, stream: str) -> int:
    """A section's seed: its own when set (>= 0), else derived from the master seed and ``stream``."""
    return own if own >= 0 else derived_seed(master, stream)


def call_with(fn, kwargs: dict, where: str, *args, **fixed):
    """Call ``fn(*args, **fixed, **kwargs)``; a keyword ``fn`` does not take raises ConfigError naming ``where``."""
    sig = inspect.signature(fn)
    accepts_var = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in sig.parameters.values())
    if not accepts_var:
        unknown = sorted(set(kwargs) - set(sig.parameters))
        if unknown:
            raise ConfigError(f"{where}: unknown setting(s) {unknown} for {fn.__module__}.{fn.__name__}; "
                              f"accepted: {sorted(k for k in sig.parameters if k not in fixed)}")
        fixed = {k: v for k, v in fixed.items() if k in sig.parameters}
    return fn(*args, **fixed, **kwargs)


def jsonable(o):
    """``o`` with numpy values as Python ones, paths as strings and non-finite floats as None."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not np.isfinite(o):
        return None
    if isinstance(o, Path):
        return str(o)
    return o


def export_output(fmt: str) -> str:
    """The run-folder path (relative) an export format writes."""
    return {"rosbag2": "export/rosbag2", "mcap": "export/sequence.mcap"}.get(fmt, f"export/{fmt}")


def response_file(cfg) -> Path | None:
    """``effects.photometric.response_file`` resolved against the config file's folder (not the CWD), or None."""
    rf = (cfg.effects.photometric or {}).get("response_file")
    if not rf:
        return None
    return cfg.resolve_input(str(rf))


def vo_stage_record(res) -> dict:
    """What the VO stage's manifest records of a VO result."""
    return {"backend": res.backend, "tracked_fraction": res.tracked_fraction,
            "timings": {k: v for k, v in res.timings.items() if isinstance(v, (int, float))}}
