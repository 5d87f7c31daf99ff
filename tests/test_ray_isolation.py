"""The Ray instance a study starts is its own (session folder, token, ports), dies with the study, and joining a
dead cluster address fails in seconds; the watcher that kills what a killed process's children started."""

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bslam.children import reap_on_exit
from bslam.errors import BslamError
from bslam.study.executors import Executor
from bslam.study.ray_local import RAY_DIR_PREFIX, remove_stale_ray_dirs

ROOT = Path(__file__).resolve().parents[1]
RAY_DEFAULT_PORTS = {6379, 8265, 10001}  # GCS, dashboard, Ray Client of a default `ray start --head`


def _env(**extra) -> dict:
    """This process's environment without Ray's variables (a stranger's shell), with this tree importable."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_", "BSLAM_RAY"))}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(extra)
    return env


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def _tree(root: int) -> set[int]:
    """``root``'s descendants (not itself)."""
    pids, grew = {root}, True
    while grew:
        grew = False
        for p in Path("/proc").iterdir():
            if p.name.isdigit() and int(p.name) not in pids:
                try:
                    pp = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
                except OSError:
                    continue
                if pp in pids:
                    pids.add(int(p.name))
                    grew = True
    return pids - {root}


# ----------------------------------------------------------------------------- the watcher (no Ray needed)

@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc (Linux)")
def test_the_watcher_kills_what_carries_the_entry_when_its_process_is_killed(tmp_path):
    """A parent starts a watcher and three sleepers in sessions of their own (one with the entry, one writing to a
    file in the folder, one with neither), then is killed with SIGKILL: the two marked ones die, the other lives,
    the folder goes."""
    folder = tmp_path / "session"
    folder.mkdir()
    code = f"""
import os, subprocess, sys, time
from bslam.children import reap_on_exit
reap_on_exit({str(folder)!r}, "BSLAM_TEST_REAP=x1")
log = open({str(folder / "log.txt")!r}, "w")
a = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], env={{**os.environ, "BSLAM_TEST_REAP": "x1"}},
                     start_new_session=True)
b = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], env={{**os.environ, "BSLAM_TEST_REAP": "x2"}},
                     start_new_session=True)
c = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], stdout=log, start_new_session=True)
print(a.pid, b.pid, c.pid, flush=True)
time.sleep(120)
"""
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=_env())
    a, b, c = (int(x) for x in p.stdout.readline().split())
    try:
        assert _alive(a) and _alive(b) and _alive(c)
        p.kill()
        p.wait()
        t0 = time.monotonic()
        while (_alive(a) or _alive(c) or folder.exists()) and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        assert not _alive(a), "the process with the entry outlived its killed parent"
        assert not _alive(c), "the process with a file in the folder outlived its killed parent"
        assert _alive(b), "the watcher killed a process without either mark"
        assert not folder.exists()
    finally:
        for q in (a, b, c):
            if _alive(q):
                os.kill(q, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc (Linux)")
def test_the_watcher_done_kills_the_marked_processes_but_not_its_own_process(tmp_path, monkeypatch):
    folder = tmp_path / "f"
    folder.mkdir()
    r = reap_on_exit(str(folder), "BSLAM_TEST_REAP=y")
    q = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], env={**os.environ, "BSLAM_TEST_REAP": "y"})
    try:
        r.done()
        assert q.wait(timeout=10) == -signal.SIGKILL
        assert not folder.exists()
    finally:
        if q.poll() is None:
            q.kill()


def test_stale_session_folders_of_dead_processes_are_removed_and_no_others(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # its pid: a process that no longer runs
    for name, owner in (("a", dead.pid), ("b", os.getpid()), ("c", None)):
        d = tmp_path / f"{RAY_DIR_PREFIX}{name}"
        d.mkdir()
        if owner is not None:
            (d / "bslam-owner").write_text(f"{owner}\n")
    (tmp_path / "other").mkdir()
    gone = remove_stale_ray_dirs(str(tmp_path))
    assert gone == [str(tmp_path / f"{RAY_DIR_PREFIX}a")]
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{RAY_DIR_PREFIX}b", f"{RAY_DIR_PREFIX}c", "other"]


# ----------------------------------------------------------------------------- the study prints what its executor does

class _Says(Executor):
    """In-process executor whose start and stop say something, as a Ray executor's do."""

    name = "says"

    def __init__(self):
        super().__init__(workers=1)
        self.results = {}

    def _start(self):
        self._say("says: started in 0.01 s")

    def _submit(self, task):
        h = object()
        self.results[h] = task.fn(*task.args, **task.kwargs)
        return h

    def _wait(self, handles):
        return [(h, self.results.pop(h)) for h in handles], []

    def close(self):
        self._say("says: stopped in 0.02 s")


def test_a_study_prints_what_its_executor_says_when_verbose(tmp_path, capsys):
    from bslam.study import run_study

    d = {"name": "t", "output": str(tmp_path / "study"), "axes": {"gnss": {"sigma_h_m": [1.0]}},
         "base": {"trajectory": {"source": "straight", "frames": 10, "fps": 25.0},
                  "vo": {"backend": "synthetic", "settings": {"scale": 0.5, "noise_pos_m": 0.01}},
                  "fusion": {"cases": ["gps"], "sweep_case": "gps", "monte_carlo_runs": 0}, "logging": {"plots": False, "rerun": False}}}
    run_study(d, executor=_Says(), verbose=True)
    out = capsys.readouterr().out
    assert re.search(r"\] says: started in 0\.01 s", out) and re.search(r"\] says: stopped in 0\.02 s", out), out
    run_study({**d, "output": str(tmp_path / "quiet")}, executor=_Says(), verbose=False)
    assert "says:" not in capsys.readouterr().out


# ----------------------------------------------------------------------------- Ray

STRANGER = r"""
import faulthandler, json, sys, time
faulthandler.dump_traceback_later(float(sys.argv[2]), exit=True)  # never hangs the test
import ray
t0 = time.monotonic()
try:
    ray.init(address=sys.argv[1], configure_logging=False, log_to_driver=False)
    out = {"joined": ray.get_runtime_context().gcs_address}
except Exception as e:
    out = {"refused": type(e).__name__, "msg": str(e)[:200]}
out["s"] = time.monotonic() - t0
print(json.dumps(out), flush=True)
"""


def _stranger(address: str, timeout_s: float = 60.0) -> dict:
    """Another user's ``ray.init(address=...)`` on this machine, from a plain environment (no token, no bslam).

    It gets ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` so that its Ray connects to 127.0.0.1 as written (without it,
    Ray replaces 127.0.0.1 by this machine's network address, where a loopback-only instance does not listen,
    and waits there for minutes: it does not join either, but nothing would be shown)."""
    p = subprocess.run([sys.executable, "-c", STRANGER, address, str(timeout_s)], capture_output=True, text=True,
                       timeout=timeout_s + 60, cwd=str(Path.home()),
                       env=_env(RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0"))
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {"timed_out": True, "stderr": p.stderr[-500:]}


def test_another_process_does_not_join_the_ray_instance_a_study_started(tmp_path):  # ~15-25 s: default
    pytest.importorskip("ray")
    import ray

    from bslam.limits import limit
    from bslam.study.executors import RayExecutor, Task

    token_before = os.environ.get("RAY_AUTH_TOKEN")
    said = []
    ex = RayExecutor(workers=1)
    ex.log = said.append
    try:
        ex.start()
        gcs = ray.get_runtime_context().gcs_address
        session = ray._private.worker.global_worker.node.get_session_dir_path()
        # its own session folder (not Ray's machine-wide /tmp/ray), only this user's
        assert ex.session_dir and Path(ex.session_dir).name.startswith(RAY_DIR_PREFIX)
        assert Path(ex.session_dir) in Path(session).parents
        assert (os.stat(ex.session_dir).st_mode & 0o077) == 0
        # a stranger who knows its address, and one who asks for "auto", do not join it
        direct = _stranger(gcs)
        assert direct.get("refused") == "AuthenticationError", direct
        auto = _stranger("auto")
        assert auto.get("joined") != gcs, auto  # refused, or (another user's instance running) joined that one
        jobs = [j for j in ray._private.state.jobs()]
        assert len(jobs) == 1, jobs  # only this process ever connected as a driver
        # no autoscaler monitor (a fixed one-machine instance: it only slowed the start and the stop), and Ray's
        # own start_monitor is back in place for anyone else's ray.init
        node = ray._private.worker._global_node
        assert "raylet" in node.all_processes and "monitor" not in node.all_processes, sorted(node.all_processes)
        assert ray._private.node.Node.start_monitor.__name__ == "start_monitor"
        # and it still works
        rec = ex.run([Task("a", limit, ("frames",))])
        assert rec["a"].result == limit("frames")
        if shutil.which("ss"):  # its own ports: none of Ray's fixed defaults
            mine = _tree(os.getpid())
            lines = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True).stdout.splitlines()
            ours = [ln for ln in lines if any(f"pid={q}," in ln for q in mine)]
            assert ours, lines
            ports = {int(ln.split()[3].rsplit(":", 1)[1]) for ln in ours}
            assert not ports & RAY_DEFAULT_PORTS, ours
            assert str(gcs.rsplit(":", 1)[1]) in {str(p) for p in ports}
        folder = ex.session_dir
    finally:
        ex.close()
    assert not ray.is_initialized() and not os.path.exists(folder)
    assert os.environ.get("RAY_AUTH_TOKEN") == token_before  # its token is gone from this process
    assert re.fullmatch(r"ray: started a local instance \(1 CPU\(s\), 127\.0\.0\.1 only, session folder "
                        + re.escape(folder) + r"\) in \d+\.\d\d s", said[0]), said
    assert re.fullmatch(r"ray: stopped the local instance in \d+\.\d\d s \(start \+ stop \d+\.\d\d s\)", said[1]), said
    assert ex.start_s > 0 and ex.stop_s > 0


KILLED_STUDY = r"""
import json, os, time
from bslam.limits import limit
from bslam.study.executors import RayExecutor, Task
ex = RayExecutor(workers=1)
ex.run([Task("a", limit, ("frames",))])  # a worker process too
print(json.dumps({"dir": ex.session_dir}), flush=True)
time.sleep(300)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal and /proc are Linux")
def test_a_killed_study_leaves_no_ray_process_and_no_session_folder():  # ~10-20 s: default
    pytest.importorskip("ray")
    p = subprocess.Popen([sys.executable, "-c", KILLED_STUDY], stdout=subprocess.PIPE, text=True, env=_env())
    try:
        line = p.stdout.readline()
        assert line, "the study process did not start Ray"
        folder = json.loads(line)["dir"]
        ray_pids = _tree(p.pid)
        names = {q: Path(f"/proc/{q}/comm").read_text().strip() for q in ray_pids if _alive(q)}
        assert {"gcs_server", "raylet"} <= set(names.values()), names
        assert any(n.startswith("ray::") for n in names.values()), names  # agents, the worker
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        t0 = time.monotonic()
        while (any(_alive(q) for q in ray_pids) or os.path.exists(folder)) and time.monotonic() - t0 < 10:
            time.sleep(0.1)
        left = {q: names.get(q) for q in ray_pids if _alive(q)}
        assert not left, f"outlived the killed study by 10 s: {left}"
        assert not os.path.exists(folder)
    finally:
        if p.poll() is None:
            p.kill()
        for q in _tree(p.pid) if p.poll() is None else ():
            os.kill(q, signal.SIGKILL)


DEAD_ADDRESS = r"""
import json, sys, time
from bslam.study.executors import RayExecutor
out = []
for addr in sys.argv[1:]:
    t0 = time.monotonic()
    try:
        RayExecutor(address=addr, connect_tries=3, connect_timeout_s=5).start()
        out.append({"addr": addr, "ok": True})
    except Exception as e:
        out.append({"addr": addr, "err": type(e).__name__, "msg": str(e), "s": time.monotonic() - t0})
print(json.dumps(out), flush=True)
"""


def test_joining_a_dead_ray_address_fails_in_seconds_and_names_it():  # ~5-10 s: default
    """Ray's own ray.init retried a dead address for about 12 minutes (36 s per attempt)."""
    pytest.importorskip("ray")
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    addrs = [f"127.0.0.1:{port}", f"ray://127.0.0.1:{port}", "not-an-address"]
    p = subprocess.run([sys.executable, "-c", DEAD_ADDRESS, *addrs], capture_output=True, text=True, timeout=120,
                       env=_env())
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    for r in res[:2]:
        assert r["err"] == "BslamError", r
        assert f"--address {r['addr']}" in r["msg"] and "nothing answered in 3 tries" in r["msg"], r
        assert r["s"] < 15, r
    assert res[2]["err"] == "BslamError" and "not a Ray address" in res[2]["msg"], res[2]


def test_wait_for_ray_address_returns_when_something_listens():
    pytest.importorskip("ray")
    from bslam.study.ray_local import wait_for_ray_address

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        assert wait_for_ray_address(f"ray://127.0.0.1:{port}", tries=1, timeout_s=2) == ("127.0.0.1", port)
    with pytest.raises(BslamError, match=r"--address ray://127\.0\.0\.1:\d+: nothing answered in 1 try"):
        wait_for_ray_address(f"ray://127.0.0.1:{port}", tries=1, timeout_s=1)
