"""Hostile and careless use of studies, exports, IMU and the viewer (issue 30): no lost files, no hangs, no
orphans, no silently wrong data, no tracebacks. One section per class of fault."""

import copy
import json
import os
import subprocess
import sys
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
    (tmp_path / "study" / ".bslam_study.json").unlink()  # a study folder made before the marker existed
    with pytest.raises(RunFolderError, match="belongs to study 't', not 'other'"):  # its study.json names it
        run_study(_study(tmp_path, name="other"), executor=InProcess(), verbose=False)
    assert run_study(_study(tmp_path), executor=InProcess(), verbose=False).cache["stages_ran"] == 0
    assert json.loads((tmp_path / "study" / ".bslam_study.json").read_text())["study"] == "t"  # claimed again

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


def test_force_destroys_nothing_when_the_replacing_work_fails_or_is_killed(tmp_path):
    from bslam.experiment.runner import plan_stages
    from bslam.experiment.stages import StageStore
    from bslam.study.config import study_from_dict
    from bslam.study.runner import _absolute, _force

    d = _study(tmp_path)
    first = run_study(d, executor=InProcess(), verbose=False)
    out = tmp_path / "study"
    store = StageStore(out / "store")
    before = _snapshot(out)
    for ex in (InProcess(fail_start=True), InProcess(fail_kind="variant")):  # cannot start; fails midway
        with pytest.raises(BslamError, match="test"):
            run_study(d, executor=ex, verbose=False, force=("fusion", "gnss"))
        for v in study_from_dict(d).variants:
            hs = plan_stages(v.config)
            assert store.has("fusion", hs["fusion"]) and store.has("gnss", hs["gnss"])
        assert not (out / "store" / ".replaced").exists()
        assert _snapshot(out) == before  # every file as it was: store, run folders, study.csv

    st = _absolute(study_from_dict(d))
    _force(st, store, {v.run_id: plan_stages(v.config) for v in st.variants}, ("fusion",))  # killed right here
    assert (out / "store" / ".replaced" / "fusion").is_dir()
    res = run_study(d, executor=InProcess(), verbose=False)
    assert res.cache["stages_ran"] == 0  # the old entries came back at the start: nothing lost, nothing redone
    assert res.csv.read_text() == first.csv.read_text()

    again = run_study(d, executor=InProcess(), verbose=False, force=("fusion",))  # and a force that works
    assert again.cache["stages_ran"] == 2 and not (out / "store" / ".replaced").exists()


# ============================================================================= orphans

def _children_of(pid: int) -> list[int]:
    """PIDs whose parent is ``pid`` (from /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _wait_gone(pids, timeout_s=15.0) -> list[int]:
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.2)
    return [p for p in pids if _alive(p)]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_kill_9_of_bslam_view_web_takes_the_rerun_server_with_it(tmp_path):
    import signal
    import socket
    import time

    import rerun as rr

    rrd = tmp_path / "orphan_test.rrd"
    rec = rr.RecordingStream("bslam_test", recording_id="orphan")
    rec.save(str(rrd))
    rec.log("world/p", rr.Points3D([[0.0, 0.0, 0.0]]))
    rec.flush()
    rec.disconnect()
    proc = subprocess.Popen([sys.executable, "-m", "bslam", "view", str(rrd), "--web"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    server = []
    try:
        deadline = time.monotonic() + 60
        port = None
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            if "web viewer port" in line:
                port = int(line.split("web viewer port ")[1].split(",")[0])
            if line.startswith("open: "):
                break
        server = [p for p in _children_of(proc.pid)]
        assert port and server, "the server did not start"
        os.kill(proc.pid, signal.SIGKILL)  # no handler runs: only the kernel can stop the server now
        proc.wait(10)
        left = _wait_gone(server)
        for p in left:
            os.kill(p, signal.SIGKILL)
        assert not left, f"the rerun server outlived bslam view: {left}"
        # and its port is free again (within a few seconds: the kernel tears the dead server's sockets down after
        # the process is gone; a listener that stayed would keep the bind failing)
        free_by = time.monotonic() + 5
        while True:
            with socket.socket() as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    s.bind(("127.0.0.1", port))
                    break
                except OSError:
                    if time.monotonic() > free_by:
                        raise
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_kill_9_of_bslam_study_leaves_no_worker_or_resource_tracker(tmp_path):
    import signal
    import time

    from bslam.experiment.config import to_toml

    (tmp_path / "s.toml").write_text(to_toml(_study(tmp_path)))
    proc = subprocess.Popen([sys.executable, "-m", "bslam", "study", str(tmp_path / "s.toml"), "--workers", "2",
                             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        kids = []
        while time.monotonic() < deadline and proc.poll() is None:
            kids = _children_of(proc.pid)
            if len(kids) >= 3:  # the resource tracker and the two workers
                break
            time.sleep(0.05)
        assert len(kids) >= 3, f"the study's processes did not start (children {kids})"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        left = _wait_gone(kids)
        for p in left:
            os.kill(p, signal.SIGKILL)
        assert not left, f"processes outlived the killed study: {left}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ============================================================================= half exports

def _tiny_sequence(root: Path, n: int = 4):
    import numpy as np

    from bslam.camera import Camera
    from bslam.datasets.bslam_layout import Sequence, write_sequence_header
    from bslam.datasets.images import write_frame_png
    from bslam.trajectory import straight

    write_sequence_header(root, Camera(32, 24, 24.0, 24.0, 16.0, 12.0), straight(n_frames=n, fps=10.0, speed_mps=1.0),
                          {"test": "issue30"})
    rng = np.random.default_rng(3)
    for k in range(n):
        write_frame_png(root / "frames" / f"{k:06d}.png", rng.integers(0, 256, (24, 32), dtype=np.uint8))
    return Sequence.open(root)


@pytest.mark.parametrize("fmt", ["tum-mono", "euroc", "kitti"])
def test_an_export_that_meets_a_corrupt_frame_writes_nothing(tmp_path, capsys, fmt):
    from bslam.cli import main

    seq = _tiny_sequence(tmp_path / "seq", n=6)
    p = seq.frame_path(4)  # the good frames 0..3 come first
    p.write_bytes(p.read_bytes()[:40])
    rc = main(["export", str(seq.root), "--format", fmt, "--out", str(tmp_path / "out")])
    assert rc == 2 and "000004.png" in capsys.readouterr().err
    written = [q for q in (tmp_path / "out").rglob("*") if q.is_file()] if (tmp_path / "out").exists() else []
    assert written == [], f"a half dataset was left: {written}"


@pytest.mark.parametrize("fmt", ["tum-mono", "kitti"])
def test_an_export_into_its_own_sequence_folder_is_refused(tmp_path, capsys, fmt):
    from bslam.cli import main

    seq = _tiny_sequence(tmp_path / "seq")
    before = {p: p.read_bytes() for p in seq.root.rglob("*") if p.is_file()}
    for out in (seq.root, seq.root / "frames"):
        assert main(["export", str(seq.root), "--format", fmt, "--out", str(out)]) == 2
        assert "is the sequence folder" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in seq.root.rglob("*") if p.is_file()} == before  # times.txt, frames untouched


# ============================================================================= hangs and unbounded memory

def test_every_typed_size_is_checked_against_its_limit_before_work(tmp_path, capsys, monkeypatch):
    import time

    from bslam.cli import main
    from bslam.study.config import study_from_dict
    from bslam.trajectory import Trajectory, straight, write_tum

    t0 = time.perf_counter()
    big = {"gnss": {"sigma_h_m": [0.1 * (i + 1) for i in range(1000)], "sigma_v_m": [0.1 * (i + 1) for i in range(1000)]}}
    with pytest.raises(ConfigError, match=r"1,000,000 runs of a study.*limit of 10,000.*BSLAM_MAX_STUDY_RUNS"):
        study_from_dict(_study(tmp_path, axes=big))
    with pytest.raises(ConfigError, match=r"trajectory.frames: 1,000,000,000 .*BSLAM_MAX_FRAMES"):
        study_from_dict(_study(tmp_path, axes={"trajectory.frames": [1e9]}))

    gt = tmp_path / "gt.tum"
    write_tum(gt, straight(n_frames=250, fps=25.0, speed_mps=1.0))  # 10 s
    assert main(["imu", str(gt), "--out", str(tmp_path / "imu.csv"), "--rate", "1e9"]) == 2
    err = capsys.readouterr().err
    assert "IMU at 1e+09 Hz over 11.96 s" in err and "BSLAM_MAX_IMU_SAMPLES" in err, err  # 9.96 s + 2 x 1 s margin
    tr = straight(n_frames=3, fps=1.0, speed_mps=1.0)
    write_tum(gt, Trajectory(tr.t_s + [0.0, 1.0, 1e6], tr.T_world_cam))  # a gap of 10^6 s between two poses
    assert main(["imu", str(gt), "--out", str(tmp_path / "imu.csv")]) == 2
    assert "BSLAM_MAX_IMU_SAMPLES" in capsys.readouterr().err
    assert main(["trajectory", "straight", "--frames", "1000000000", "--out", str(tmp_path / "t.tum")]) == 2
    assert "BSLAM_MAX_FRAMES" in capsys.readouterr().err
    write_tum(gt, straight(n_frames=50, fps=25.0, speed_mps=1.0))
    assert main(["gnss", str(gt), "--out", str(tmp_path / "g.csv"), "--rate-hz", "1e9"]) == 2
    assert "GNSS at 1e+09 Hz" in (err := capsys.readouterr().err) and "BSLAM_MAX_GNSS_FIXES" in err, err
    for length in ("inf", "nan", "1e15"):
        assert main(["trajectory", "straight", "--length", length, "--out", str(tmp_path / "t.tum")]) == 2, length
        err = capsys.readouterr().err
        assert "finite length" in err or "BSLAM_MAX_FRAMES" in err, err
    assert not (tmp_path / "imu.csv").exists() and not (tmp_path / "t.tum").exists()
    assert not (tmp_path / "g.csv").exists()
    assert time.perf_counter() - t0 < 30  # refused at once, not after minutes of work

    monkeypatch.setenv("BSLAM_MAX_FRAMES", "2000")  # the variable lifts (here: lowers) the limit
    assert main(["trajectory", "straight", "--frames", "2001", "--out", str(tmp_path / "t.tum")]) == 2
    assert "limit of 2,000" in capsys.readouterr().err
    assert main(["trajectory", "straight", "--frames", "2000", "--out", str(tmp_path / "t.tum")]) == 0

    for argv in (["demo", "--frames", "0"], ["study", "x.toml", "--workers", "0"], ["paper", "reproduce", "x", "--out",
                 "y", "--fps", "0"], ["view", "x", "--port", "70000"], ["imu", "x", "--out", "y", "--rate", "0"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2, argv
        err = capsys.readouterr().err
        assert "must be" in err or "a TCP port is 1..65535" in err, (argv, err)
    with pytest.raises(BslamError, match="workers must be an integer >= 1"):
        from bslam.study.executors import LocalExecutor

        LocalExecutor(workers=0)


# ============================================================================= wrong data without a warning

def test_export_refuses_an_imu_on_another_clock_with_the_numbers(tmp_path, capsys):
    import numpy as np

    from bslam.cli import main
    from bslam.imu import ImuData, write_imu_csv

    seq = _tiny_sequence(tmp_path / "seq")  # frames at 0 .. 0.3 s
    t = 1000.0 + np.arange(50) / 200.0
    write_imu_csv(tmp_path / "imu.csv", ImuData(t, np.zeros((50, 3)), np.tile([0, 0, 9.81], (50, 1)),
                                                meta={"rate_hz": 200.0, "gravity_mps2": 9.81}))
    for fmt in ("euroc", "mcap"):
        rc = main(["export", str(seq.root), "--format", fmt, "--out", str(tmp_path / fmt), "--imu",
                   str(tmp_path / "imu.csv")])
        err = capsys.readouterr().err
        assert rc == 2 and "t = 1000 .. 1000.25 s" in err and "frames t = 0 .. 0.3 s" in err, (fmt, err)
        assert not (tmp_path / fmt).exists() or not any((tmp_path / fmt).rglob("*.*"))
    # an IMU that covers only some of the frames: written, with a warning that names the numbers
    from bslam.imu import ImuConfig, simulate_imu

    full = simulate_imu(seq.ground_truth, ImuConfig().replace(margin_s=0.0), rng=np.random.default_rng(0))
    k = full.t_s >= 0.15
    write_imu_csv(tmp_path / "imu_part.csv", ImuData(full.t_s[k], full.gyro_radps[k], full.accel_mps2[k],
                                                     meta=dict(full.meta)))
    with pytest.warns(UserWarning, match=r"IMU covers t = 0.15 .. 0.3 s, the frames t = 0 .. 0.3 s: \d+ of \d+ frames"):
        rc = main(["export", str(seq.root), "--format", "mcap", "--out", str(tmp_path / "part"), "--imu",
                   str(tmp_path / "imu_part.csv")])
    assert rc == 0, capsys.readouterr().err


def test_a_study_axis_the_base_does_not_use_is_refused(tmp_path):
    # synthetic VO on a generated trajectory loads no scene: an axis over worlds (one of them unknown) would label
    # one and the same run with two worlds
    d = _study(tmp_path, axes={"scene.name": ["no_such_world", "city_straight"]})
    with pytest.raises(ConfigError, match=r"axes.scene.name: changes no stage's inputs.*vo.backend = 'synthetic'"):
        run_study(d, executor=InProcess(), verbose=False)
    assert not (tmp_path / "study").exists()
    zipped = _study(tmp_path, combine="zip", axes={"scene.name": ["no_such_world", "city_straight"],
                                                   "gnss.sigma_v_m": [1.0, 2.0]})
    run_study(zipped, executor=InProcess(), verbose=False)  # zipped with an axis that is used: runs
    zipped["axes"]["gnss.sigma_v_m"] = [1.0, 1.0]
    zipped["output"] = str(tmp_path / "z2")
    with pytest.raises(ConfigError, match="changes no stage's inputs"):
        run_study(zipped, executor=InProcess(), verbose=False)


# ============================================================================= tracebacks and vague messages

def test_bad_input_gives_one_line_not_a_traceback(tmp_path, capsys, monkeypatch):
    from bslam.cli import main

    seq = _tiny_sequence(tmp_path / "seq")
    # a study or experiment file that is not text
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfename = 1\n")
    for cmd in ("study", "run"):
        assert main([cmd, str(tmp_path / "bin.toml")]) == 2
        assert "bin.toml: not a UTF-8 text file" in capsys.readouterr().err
    # a backend setting it cannot run without
    assert main(["vo", str(seq.root), "--backend", "file", "--out", str(tmp_path / "vo.tum")]) == 2
    assert "needs the setting(s) ['path']" in capsys.readouterr().err
    # a stamp offset beyond what the format holds
    for fmt, hint in (("euroc", "int64"), ("mcap", "int32 seconds")):
        assert main(["export", str(seq.root), "--format", fmt, "--out", str(tmp_path / fmt),
                     "--t0-ns", str(10**19)]) == 2
        err = capsys.readouterr().err
        assert hint in err and "--t0-ns <=" in err, err
    # a port another program holds, in one line
    import socket

    import rerun as rr

    rrd = tmp_path / "r.rrd"
    rec = rr.RecordingStream("bslam_test", recording_id="ports")
    rec.save(str(rrd))
    rec.log("p", rr.Points3D([[0.0, 0.0, 0.0]]))
    rec.flush()
    rec.disconnect()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        assert main(["view", str(rrd), "--web", "--port", str(taken)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"port {taken} on 127.0.0.1 is in use" in err, err
    # a bag whose storage fails while it is written (disk full, ...): sqlite3's error, named, and no half bag
    import sqlite3

    import rosbags.rosbag2

    def broken(self, *a, **k):
        raise sqlite3.OperationalError("database or disk is full")

    monkeypatch.setattr(rosbags.rosbag2.Writer, "write", broken)
    assert main(["export", str(seq.root), "--format", "rosbag2", "--out", str(tmp_path / "bag")]) == 2
    err = capsys.readouterr().err
    assert "cannot write the ROS 2 bag" in err and "disk is full" in err, err
    assert not (tmp_path / "bag" / "rosbag2").exists()
    monkeypatch.undo()
    # any file is not a recording
    (tmp_path / "notes.rrd").write_text("hello")
    assert main(["view", str(tmp_path / "notes.rrd"), "--web"]) == 2
    assert "is not a Rerun recording" in capsys.readouterr().err


def test_bslam_starts_its_own_ray_instance_even_where_ray_would_join_another(monkeypatch):  # ~10 s
    pytest.importorskip("ray")
    from bslam.limits import limit
    from bslam.study.executors import RayExecutor, Task

    # RAY_ADDRESS (or a cluster a `ray start` registered on this machine) makes a plain ray.init() join that
    # cluster, where num_cpus is refused with a ValueError; bslam's own loopback instance must start regardless
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")
    ex = RayExecutor(workers=1)
    try:
        recs = ex.run([Task("a", limit, ("frames",))])  # a function every Ray worker can import
        assert recs["a"].result == limit("frames") and ex._owns
    finally:
        ex.close()


def test_an_experiment_imu_rate_is_checked_before_the_render(tmp_path):
    """[imu] rate_hz needs the trajectory's duration: checked right after the trajectory stage, before any frame."""
    import bslam
    from bslam.experiment.config import experiment_from_dict

    cfg = experiment_from_dict({
        "name": "imu_rate", "output": str(tmp_path / "run"),
        "scene": {"name": "city_straight"},
        "trajectory": {"source": "straight", "frames": 50, "fps": 25.0},
        "camera": {"width": 64, "height": 48},
        "vo": {"backend": "builtin"},
        "imu": {"enabled": True, "rate_hz": 1e9},
    })
    with pytest.raises(ConfigError, match=r"\[imu\] rate_hz = 1e\+09 over the trajectory's .*BSLAM_MAX_IMU_SAMPLES"):
        bslam.run(cfg, verbose=False, progress=False)
    assert not (tmp_path / "run" / "sequence").exists()  # nothing rendered


def test_samples_per_frame_are_checked_before_work(tmp_path, capsys):
    """render --spp 1e8 failed deep in Dr.Jit ("custom op"); now refused at once, in the CLI and in a config."""
    from bslam.cli import main
    from bslam.experiment.config import experiment_from_dict

    assert main(["render", "city_straight", "--frames", "2", "--width", "640", "--height", "480", "--spp",
                 "100000000", "--out", str(tmp_path / "seq")]) == 2
    err = capsys.readouterr().err
    assert "samples of one frame" in err and "BSLAM_MAX_SAMPLES_PER_FRAME" in err, err
    assert not (tmp_path / "seq" / "frames").exists() or not any((tmp_path / "seq" / "frames").iterdir())
    with pytest.raises(ConfigError, match=r"render.spp.*samples per frame.*BSLAM_MAX_SAMPLES_PER_FRAME"):
        experiment_from_dict({"name": "big", "scene": {"name": "city_straight"}, "camera": {"width": 640, "height": 480},
                              "render": {"spp": 65536}})  # within [1, 65536], but 2e10 samples per frame
