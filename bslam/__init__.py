"""bslam: simulate, run and evaluate the fusion of monocular visual odometry with GNSS.

Light at import: heavy modules (mitsuba, rerun) load only when the stage that needs them runs.
"""

from bslam._version import __version__
from bslam.camera import Camera
from bslam.errors import BslamError
from bslam.trajectory import Trajectory, read_tum, write_tum

__all__ = ["__version__", "BslamError", "Camera", "Trajectory", "read_tum", "write_tum", "run", "study"]


def run(experiment, **kwargs):
    """Run an experiment (TOML path, dict or :class:`bslam.experiment.ExperimentConfig`); see :func:`bslam.experiment.run`."""
    from bslam.experiment import run as _run

    return _run(experiment, **kwargs)


def study(study, **kwargs):
    """Run a study (TOML path, dict or :class:`bslam.study.StudyConfig`); see :func:`bslam.study.run_study`."""
    from bslam.study import run_study

    return run_study(study, **kwargs)
