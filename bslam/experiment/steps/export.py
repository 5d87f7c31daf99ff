"""The export stage: the rendered sequence (with IMU and GNSS) in other datasets' layouts (``export/``)."""

from __future__ import annotations

from pathlib import Path

from bslam.experiment.steps.common import export_output

__all__ = ["export_formats", "run_export"]


def export_formats(ec, sequence_dir, export_dir, imu, fixes, log=None) -> dict:
    """Export ``sequence_dir`` in each format of an ``[export]`` section (``ec``) below ``export_dir``.

    ``imu``: the IMU samples, or False without ``[imu]``; ``fixes``: ``() -> fixes`` (read only for the bag
    formats); ``log``: ``str -> None`` told each format's folder. Returns ``{format: topics or path}``.
    """
    from bslam.dso.export import export_sequence

    export_dir = Path(export_dir)
    extra = {}
    for f in ec.formats:
        opts = {}
        if f in ("rosbag2", "mcap"):
            opts = {"t0_ns": ec.t0_ns, "imu": imu, "gnss": fixes(), "depth": ec.depth}
        elif f in ("euroc", "kitti"):
            opts = {"imu": imu}
            if f == "euroc":
                opts["t0_ns"] = ec.t0_ns
        out = export_dir if f in ("rosbag2", "mcap") else export_dir / f
        paths = export_sequence(sequence_dir, f, out, **opts)
        extra[f] = sorted(paths.get("topics", [])) if "topics" in paths else export_output(f)
        if log is not None:
            log(f)
    return extra


def run_export(ctx) -> dict:
    def told(f):
        ctx.log(f"export: {f} -> {ctx.dir / export_output(f)}")

    imu = ctx.imu() if ctx.cfg.imu.enabled else False
    return {"exports": export_formats(ctx.cfg.export, ctx.p["sequence"], ctx.p["export"], imu, ctx.fixes, told)}
