"""Studies: many experiments (axes over experiment keys x seeds) over one shared stage store.

    import bslam
    res = bslam.study("experiments/studies/camera_effects.toml")        # local process pool
    res = bslam.study("study.toml", executor="ray", address="auto")     # a running Ray cluster
    print(res.table)

See :mod:`bslam.study.config` (the study file), :mod:`bslam.study.runner` (planning and the study folder),
:mod:`bslam.study.executors` (local and Ray) and :mod:`bslam.study.results` (tables, plots, recording).
"""

from bslam.study.config import METRICS, StudyConfig, load_study, study_from_dict
from bslam.study.refine import run_refined
from bslam.study.report import report
from bslam.study.runner import StudyResult, run_study

__all__ = ["METRICS", "StudyConfig", "StudyResult", "load_study", "report", "run_refined", "run_study", "study_from_dict"]


class _CallableModule(__import__("types").ModuleType):
    """``bslam.study(...)`` runs a study even after ``import bslam.study`` replaced the function of that name."""

    def __call__(self, study, **kwargs):
        return run_refined(study, **kwargs)  # run_study, then the refinement rounds the study asks for


__import__("sys").modules[__name__].__class__ = _CallableModule
