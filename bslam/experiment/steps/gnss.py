"""The GNSS stage: fixes simulated from the ground truth, or read from a receiver's log (``gnss/``)."""

from __future__ import annotations

import numpy as np

from bslam.errors import ConfigError
from bslam.experiment.steps.common import STREAM_GNSS, section_seed

__all__ = ["gnss_model", "gnss_seed", "gnss_fixes", "run_gnss"]


def gnss_model(gc, where: str):
    """The :class:`~bslam.gnss.simulate.GnssConfig` of a ``[gnss]`` section."""
    from bslam.gnss.simulate import GnssConfig

    try:
        return GnssConfig.from_dict(dict(gc.model))
    except (ConfigError, TypeError) as e:
        raise ConfigError(f"{where}: [gnss]: {e}") from None


def gnss_seed(cfg) -> int:
    """The GNSS seed: ``gnss.seed`` when set, else derived from the master seed."""
    return section_seed(cfg.seed, cfg.gnss.seed, STREAM_GNSS)


def gnss_fixes(gc, gt, seed: int, resolve, where: str):
    """The fixes of a ``[gnss]`` section: read from ``gnss.file`` (CSV or NMEA, resolved by ``resolve``), else
    simulated along ``gt`` with a generator seeded by ``seed``."""
    if gc.file:
        from bslam.gnss.io import read_gnss_csv, read_nmea

        src = resolve(gc.file)
        return read_gnss_csv(src) if src.suffix.lower() == ".csv" else read_nmea(src)
    from bslam.gnss.simulate import simulate_gnss

    return simulate_gnss(gt, gnss_model(gc, where), rng=np.random.default_rng(seed))


def run_gnss(ctx) -> dict:
    """Write ``gnss/fixes.csv``, ``.nmea`` and ``.gpx``."""
    from bslam.gnss.io import write_gnss_csv, write_gpx, write_nmea

    cfg = ctx.cfg
    fixes = gnss_fixes(cfg.gnss, ctx.gt(), gnss_seed(cfg), cfg.resolve_input, ctx.where)
    write_gnss_csv(ctx.p["gnss_csv"], fixes)
    write_nmea(ctx.p["gnss_nmea"], fixes)
    write_gpx(ctx.p["gnss_gpx"], fixes)
    return {"n_fixes": len(fixes)}
