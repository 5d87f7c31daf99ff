"""The IMU stage: accelerometer and gyroscope samples simulated along the ground truth (``imu/``)."""

from __future__ import annotations

import numpy as np

from bslam.errors import ConfigError
from bslam.experiment.steps.common import STREAM_IMU, call_with, section_seed

__all__ = ["imu_model", "imu_seed", "imu_trajectory", "check_imu_size", "run_imu"]


def imu_model(ic, where: str):
    """The :class:`~bslam.imu.ImuConfig` of an ``[imu]`` section."""
    from bslam.imu import ImuConfig

    try:
        return ImuConfig.from_dict(dict(ic.model))
    except (ConfigError, TypeError) as e:
        raise ConfigError(f"{where}: [imu]: {e}") from None


def imu_seed(cfg) -> int:
    """The IMU seed: ``imu.seed`` when set, else derived from the master seed."""
    return section_seed(cfg.seed, cfg.imu.seed, STREAM_IMU)


def imu_trajectory(gt, tc):
    """``gt``, with the generator's analytic motion attached when ``[trajectory]`` (``tc``) generated it."""
    from bslam.trajectory import Trajectory, loop, straight

    if tc.source not in ("straight", "loop"):
        return gt
    if tc.source == "straight":
        made = call_with(straight, {"n_frames": tc.frames or None, "fps": tc.fps, **tc.params}, "trajectory.params")
    else:
        made = call_with(loop, {"fps": tc.fps, **tc.params}, "trajectory.params")
    return Trajectory(gt.t_s, gt.T_world_cam, name=gt.name, meta={"motion": made.meta.get("motion")})


def check_imu_size(ic, gt, where: str) -> None:
    """Refuse an IMU sample count over the limit (known after the trajectory stage, before the render)."""
    from bslam.limits import check_limit

    cfg = imu_model(ic, where)
    span = float(gt.t_s[-1] - gt.t_s[0]) + 2.0 * float(cfg.margin_s)
    check_limit("imu_samples", span * float(cfg.rate_hz) + 1,
                f"{where}: [imu] rate_hz = {cfg.rate_hz:g} over the trajectory's "
                f"{span:.6g} s (margins included) would be", ConfigError)


def run_imu(ctx) -> dict:
    """Write ``imu/imu.csv`` (and its ``imu.json``)."""
    from bslam.imu import simulate_imu, write_imu_csv

    ic = ctx.cfg.imu
    model = imu_model(ic, ctx.where)
    imu = simulate_imu(imu_trajectory(ctx.gt(), ctx.cfg.trajectory), model, rng=np.random.default_rng(imu_seed(ctx.cfg)),
                       method=ic.kinematics)
    write_imu_csv(ctx.p["imu_csv"], imu)
    return {"n_samples": len(imu), "rate_hz": model.rate_hz, "kinematics": imu.meta["kinematics"]}
