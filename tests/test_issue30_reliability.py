"""Hostile and careless use of studies, exports, IMU and the viewer (issue 30): no lost files, no hangs, no
orphans, no silently wrong data, no tracebacks. One section per class of fault."""

import copy
import os
from pathlib import Path

import pytest

from bslam.errors import BslamError, ConfigError, RunFolderError
from bslam.study import run_study
from bslam.study.executors import Executor

ROOT = Path(__file__).resolve().parents[1]

SYN = {  # no render: synthetic VO from the ground truth
    "trajectory": {"source": "straight", "frames": 25, "fps": 25.0, "params": {"speed_mps": 2.0}},
    "vo": {"backend": "synthetic", "settings": {"scale": 0.5, "noise_pos_m": 0.01}},
    "gnss": {"sigma_h_m": 1.0, "sigma_v_m": 1.0},
    "fusion": {"cases": ["gps", "vo-velocity"], "monte_carlo_runs": 0},
    "logging": {"plots": False, "rerun": False},
}


def _study(tmp_path, **over):
    d = {"name": "t", "output": str(tmp_path / "study"), "base": copy.deepcopy(SYN),
         "axes": {"gnss": {"sigma_h_m": [0.5, 2.0]}}}
    d.update(over)
    return d


class InProcess(Executor):
    """Runs each task in this process when submitted; ``fail_kind``: the first task of that kind raises instead;
    ``fail_start``: starting raises (as a Ray cluster that cannot be reached)."""

    name = "inprocess"

    def __init__(self, fail_kind=None, fail_start=False):
        super().__init__(1, 0)
        self.fail_kind, self.fail_start = fail_kind, fail_start
        self.warmup = lambda: None
        self.results = {}

    def _start(self):
        if self.fail_start:
            raise BslamError("cannot connect to the cluster (test)")

    def _submit(self, task):
        if task.kind == self.fail_kind:
            raise BslamError(f"task {task.key} failed (test)")
        self.results[task.key] = task.fn(*task.args, **task.kwargs)
        return task.key

    def _wait(self, handles):
        return [(h, self.results.pop(h)) for h in handles], []

    def close(self):
        pass


def _snapshot(folder: Path) -> dict:
    """Every data file (through links into the store) but the logs, the locks and the run folders' manifests
    (a manifest fetched back from the store says so; its hash and outputs are the same)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.suffix not in (".log", ".lock") and p.parent.name != "stages"}


# ============================================================================= lost or overwritten data

def test_study_refuses_a_folder_of_user_files_another_study_and_dot_dot(tmp_path, monkeypatch):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "study.md").write_text("my own notes\n")
    (mine / "study.csv").write_text("a,b\n1,2\n")
    with pytest.raises(RunFolderError, match=r"not a bslam study folder \(holds study.csv, study.md\)"):
        run_study(_study(tmp_path, output=str(mine)), executor=InProcess(), verbose=False)
    assert (mine / "study.md").read_text() == "my own notes\n" and sorted(os.listdir(mine)) == ["study.csv", "study.md"]

    run_study(_study(tmp_path), executor=InProcess(), verbose=False)
    with pytest.raises(RunFolderError, match="belongs to study 't', not 'other'"):
        run_study(_study(tmp_path, name="other"), executor=InProcess(), verbose=False)

    monkeypatch.chdir(tmp_path)
    for bad in ("..", ".", "a\\b"):
        d = _study(tmp_path, name=bad)
        del d["output"]
        with pytest.raises(ConfigError, match="name: must be"):
            run_study(d, executor=InProcess(), verbose=False)

    (tmp_path / "afile").write_text("x")
    with pytest.raises(BslamError, match=r"study folder .*afile: is an existing file, not a folder"):
        run_study(_study(tmp_path, output=str(tmp_path / "afile")), executor=InProcess(), verbose=False)


def test_a_second_study_into_a_folder_in_use_stops_at_once_naming_the_pid(tmp_path):
    from bslam.experiment.runfolder import claim_study_folder

    d = _study(tmp_path)
    with claim_study_folder(tmp_path / "study", "t"):  # as a first `bslam study` holds it while it runs
        before = sorted(os.listdir(tmp_path / "study"))
        with pytest.raises(RunFolderError, match=rf"in use by another bslam study \(PID {os.getpid()}"):
            run_study(d, executor=InProcess(), verbose=False)
        assert sorted(os.listdir(tmp_path / "study")) == before  # nothing rendered, nothing written
    run_study(d, executor=InProcess(), verbose=False)  # released: the study runs


@pytest.mark.parametrize("fail", ["start", "variant"])
def test_force_destroys_nothing_when_the_replacing_work_fails(tmp_path, fail):
    from bslam.experiment.runner import plan_stages
    from bslam.experiment.stages import StageStore
    from bslam.study.config import study_from_dict

    d = _study(tmp_path)
    run_study(d, executor=InProcess(), verbose=False)
    out = tmp_path / "study"
    before = _snapshot(out)
    ex = InProcess(fail_start=fail == "start", fail_kind="variant" if fail == "variant" else None)
    with pytest.raises(BslamError, match="test"):
        run_study(d, executor=ex, verbose=False, force=("fusion", "gnss"))
    store = StageStore(out / "store")
    for v in study_from_dict(d).variants:
        hs = plan_stages(v.config)
        assert store.has("fusion", hs["fusion"]) and store.has("gnss", hs["gnss"])
    assert not (out / "store" / ".replaced").exists()
    assert _snapshot(out) == before  # every file as it was: store, run folders, study.csv
    again = run_study(d, executor=InProcess(), verbose=False, force=("fusion",))
    assert again.cache["stages_ran"] == 2 and not (out / "store" / ".replaced").exists()


def test_force_killed_midway_is_settled_at_the_next_start(tmp_path):
    from bslam.experiment.runner import plan_stages
    from bslam.experiment.stages import StageStore
    from bslam.study.config import study_from_dict
    from bslam.study.runner import _absolute, _force

    d = _study(tmp_path)
    first = run_study(d, executor=InProcess(), verbose=False)
    st = _absolute(study_from_dict(d))
    hashes = {v.run_id: plan_stages(v.config) for v in st.variants}
    store = StageStore(tmp_path / "study" / "store")
    _force(st, store, hashes, ("fusion",))  # as a study killed right after setting the entries aside
    assert (tmp_path / "study" / "store" / ".replaced" / "fusion").is_dir()
    res = run_study(d, executor=InProcess(), verbose=False)
    assert res.cache["stages_ran"] == 0  # the old entries came back: nothing lost, nothing redone
    assert res.csv.read_text() == first.csv.read_text()
