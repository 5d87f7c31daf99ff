"""Experiments: TOML config (dataclasses), cached stages, the run folder, and :func:`run`.

    import bslam
    result = bslam.run("experiments/demo.toml")
    print(result.summary)
"""

from bslam.experiment.config import ExperimentConfig, experiment_from_dict, experiment_to_dict, load_experiment
from bslam.experiment.runner import RunResult, package_versions, run, run_paths
from bslam.experiment.stages import STAGES

__all__ = ["ExperimentConfig", "RunResult", "STAGES", "experiment_from_dict", "experiment_to_dict",
           "load_experiment", "package_versions", "run", "run_paths"]
