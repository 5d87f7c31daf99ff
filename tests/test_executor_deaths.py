"""Executors when a worker dies (issue 28): only the task that died is tried again, with true try counts.

Both tests fail on the code before (checked): the local pool broke as a whole, so the innocent task running
beside the dying one was counted as a try too and then blamed; on Ray ``tries`` read 1.
"""

import os
import time
from pathlib import Path

import pytest

from bslam.errors import BslamError
from bslam.study.executors import LocalExecutor, RayExecutor, Task


def _slow(x, seconds):
    time.sleep(seconds)
    return x


def _die(marker=None, times=1):
    """Kill this worker process on the first ``times`` tries (counted in ``marker``), then return "ok"."""
    n = int(Path(marker).read_text()) if Path(marker).exists() else 0
    if n < times:
        Path(marker).write_text(str(n + 1))
        time.sleep(0.3)  # the innocent task is running on the other worker by now
        os._exit(9)
    return "ok"


def test_a_dead_local_worker_loses_only_its_own_task(tmp_path):
    ex = LocalExecutor(workers=2, max_retries=3, threads=1)
    tasks = [Task("innocent-a", _slow, (1, 2.0)), Task("killer", _die, (str(tmp_path / "m"), 2)),
             Task("after", _slow, (3, 0.0), deps=("innocent-a", "killer"))]
    try:
        rec = ex.run(tasks)
    finally:
        ex.close()
    assert rec["innocent-a"].result == 1 and rec["innocent-a"].tries == 1
    assert rec["killer"].result == "ok" and rec["killer"].tries == 3
    assert rec["after"].tries == 1


def test_the_error_names_the_task_whose_worker_died_with_its_true_tries(tmp_path):
    ex = LocalExecutor(workers=2, max_retries=2, threads=1)
    tasks = [Task("innocent-a", _slow, (1, 4.0)), Task("bad", _die, (str(tmp_path / "m"), 99))]
    try:
        with pytest.raises(BslamError, match=r"task 'bad': its worker died 3 times \(max_retries = 2\)"):
            ex.run(tasks)
    finally:
        ex.close()
    assert int((tmp_path / "m").read_text()) == 3


def test_ray_counts_every_try_of_a_task_whose_worker_died(tmp_path):
    pytest.importorskip("ray")

    def die_once(marker):  # a closure: Ray ships it by value (this test module is not importable in its workers)
        if not os.path.exists(marker):
            Path(marker).write_text("1")
            os._exit(9)
        return "ok"

    ex = RayExecutor(workers=1, max_retries=2)
    try:
        rec = ex.run([Task("killer", die_once, (str(tmp_path / "m"),))])
    finally:
        ex.close()
    assert rec["killer"].result == "ok" and rec["killer"].tries == 2


def _fail(msg):
    raise ValueError(msg)


def test_a_task_error_comes_back_with_its_task_and_traceback():
    ex = LocalExecutor(workers=1, threads=1)
    try:
        with pytest.raises(ValueError, match="boom") as ei:
            ex.run([Task("fails", _fail, ("boom",))])
    finally:
        ex.close()
    notes = "\n".join(getattr(ei.value, "__notes__", []))
    assert "task 'fails'" in notes and "_fail" in notes  # the worker's traceback
