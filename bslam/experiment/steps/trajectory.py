"""The trajectory stage: the ground-truth camera poses (``ground_truth.tum``)."""

from __future__ import annotations

from bslam.errors import ConfigError, InputError
from bslam.experiment.steps.common import call_with

__all__ = ["make_trajectory", "dataset_ground_truth", "run_trajectory", "run_dataset_trajectory"]


def make_trajectory(tc, resolve, scene, where: str):
    """The ground truth of a ``[trajectory]`` section.

    Parameters
    ----------
    tc : :class:`~bslam.experiment.config.TrajectoryConfig`
    resolve : ``str -> Path``, an input path resolved against the config file's folder
    scene : ``() -> Scene``, the loaded [scene] (called only for ``source = "default"``)
    where : the config's name, for messages

    Returns
    -------
    :class:`~bslam.trajectory.Trajectory` cut to ``start_frame`` and ``frames``.
    """
    from bslam.trajectory import loop, read_trajectory, straight

    if tc.source == "default":  # params change the world's trajectory spec (e.g. speed_mps)
        try:
            traj = scene().default_trajectory(fps=tc.fps, **tc.params)
        except InputError as e:
            raise ConfigError(f"{where}: trajectory.params: {e}") from None
    elif tc.source == "file":
        traj = read_trajectory(resolve(tc.file))  # TUM or Blender camera JSON, told apart by content
    elif tc.source == "straight":
        traj = call_with(straight, {"n_frames": tc.frames or None, "fps": tc.fps, **tc.params}, "trajectory.params")
    else:
        traj = call_with(loop, {"fps": tc.fps, **tc.params}, "trajectory.params")
    if tc.start_frame:
        if tc.start_frame >= len(traj):
            raise ConfigError(f"trajectory.start_frame = {tc.start_frame} but the trajectory has {len(traj)} poses")
        traj = traj[tc.start_frame:]
    if tc.frames:
        if tc.frames > len(traj):
            raise ConfigError(f"trajectory.frames = {tc.frames} but the trajectory has only {len(traj)} poses "
                              f"(from {tc.source})")
        traj = traj[: tc.frames]
    return traj


def dataset_ground_truth(seq, where: str):
    """The ground truth of a dataset (every frame of it: [trajectory] is not used), or ConfigError when it has
    none for some frame (GNSS simulation, fusion and evaluation need it)."""
    gt = seq.ground_truth
    if gt is None or len(gt) != len(seq):
        have = "no ground truth" if gt is None else f"ground truth for {len(gt)} of its {len(seq)} frames"
        raise ConfigError(f"{where}: {seq.root} has {have}; GNSS simulation, fusion and evaluation need it "
                          "for every frame")
    return gt


def run_trajectory(ctx) -> dict:
    """Write ``ground_truth.tum`` of a generated, file or default trajectory."""
    from bslam.trajectory import write_tum

    traj = make_trajectory(ctx.cfg.trajectory, ctx.cfg.resolve_input, ctx.scene, ctx.where)
    write_tum(ctx.p["ground_truth"], traj)
    return {"n_frames": len(traj), "duration_s": traj.duration_s, "length_m": traj.path_length_m()}


def run_dataset_trajectory(ctx) -> dict:
    """Write ``ground_truth.tum`` of the dataset ``vo.sequence``."""
    from bslam.trajectory import write_tum

    seq = ctx.sequence()
    gt = dataset_ground_truth(seq, f"{ctx.where}: vo.sequence")
    write_tum(ctx.p["ground_truth"], gt)
    return {"n_frames": len(gt), "duration_s": gt.duration_s, "length_m": gt.path_length_m(),
            "source": str(seq.root)}
