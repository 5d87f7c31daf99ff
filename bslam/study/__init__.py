"""Studies: many experiments (axes over experiment keys x seeds) over one shared stage store.

    import bslam
    res = bslam.study("experiments/studies/camera_effects.toml")        # local process pool
    res = bslam.study("study.toml", executor="ray", address="auto")     # a running Ray cluster
    print(res.table)

See :mod:`bslam.study.config` (the study file), :mod:`bslam.study.runner` (planning and the study folder),
:mod:`bslam.study.executors` (local and Ray) and :mod:`bslam.study.results` (tables, plots, recording).
"""

from bslam.study.config import METRICS, StudyConfig, load_study, refine_step, study_from_dict
from bslam.study.results import report
from bslam.study.runner import StudyResult, _as_study, run_study

__all__ = ["METRICS", "StudyConfig", "StudyResult", "load_study", "report", "run_refined", "run_study", "study_from_dict"]


def run_refined(study, **kwargs) -> StudyResult:
    """:func:`run_study`, then up to ``breaking.refine_steps`` rounds of bisection between each numeric axis'
    last good and first bad level (:func:`bslam.study.config.refine_step`; each round runs only its new
    variants, the rest comes from the store). Returns the last round's result (grid and refined variants); the
    added levels are recorded in ``provenance.json`` so ``bslam study report`` rebuilds the same table."""
    st = _as_study(study)
    res = run_study(st, **kwargs)
    for _ in range(st.breaking["refine_steps"]):
        if not refine_step(st, res.rows):
            break
        res = run_study(st, **kwargs)
    return res


class _CallableModule(__import__("types").ModuleType):
    """``bslam.study(...)`` runs a study even after ``import bslam.study`` replaced the function of that name."""

    def __call__(self, study, **kwargs):
        return run_refined(study, **kwargs)  # run_study, then the refinement rounds the study asks for


__import__("sys").modules[__name__].__class__ = _CallableModule
