"""Studies: study files and their validation, the shared stage store, executors (local, Ray), chunked renders."""

import copy
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bslam.errors import BslamError, ConfigError
from bslam.experiment import experiment_from_dict, run
from bslam.experiment.cases import resolve_cases
from bslam.experiment.runner import plan_stages
from bslam.study import load_study, run_study, study_from_dict
from bslam.study.executors import Executor, LocalExecutor, Task

SYN = {  # no render: synthetic VO from the ground truth
    "trajectory": {"source": "straight", "frames": 25, "fps": 25.0, "params": {"speed_mps": 2.0}},
    "vo": {"backend": "synthetic", "settings": {"scale": 0.5, "noise_pos_m": 0.01}},
    "gnss": {"sigma_h_m": 1.0, "sigma_v_m": 1.0},
    "fusion": {"cases": ["gps", "vo-velocity"], "monte_carlo_runs": 0},
    "logging": {"plots": False, "rerun": False},
}

TINY_RENDER = {  # 32x24 px, 4 spp, 6 frames of a shipped world
    "scene": {"name": "city_straight"},
    "trajectory": {"frames": 6},
    "camera": {"width": 32, "height": 24},
    "render": {"spp": 4, "max_depth": 2},
    "vo": {"backend": "builtin"},
    "fusion": {"cases": ["gps", "vo-velocity"], "monte_carlo_runs": 0},
    "logging": {"plots": False, "rerun": False},
}


def _study(tmp_path, base=SYN, **over):
    d = {"name": "t", "output": str(tmp_path / "study"), "base": copy.deepcopy(base),
         "axes": {"gnss": {"sigma_h_m": [0.5, 2.0]}}}
    d.update(over)
    return d


# ----------------------------------------------------------------------------- the study file

def test_axes_expand_as_product_or_zip_times_seeds(tmp_path):
    st = study_from_dict(_study(tmp_path, seeds=[3, 4], axes={"gnss.sigma_h_m": [0.5, 2.0],
                                                              "fusion": {"monte_carlo_runs": [0, 1, 2]}}))
    assert len(st.variants) == 2 * 3 * 2
    v = st.variants[-1]
    assert v.run_id == "v005_s4" and v.seed == 4 and v.config.seed == 4
    assert v.data["gnss"]["sigma_h_m"] == 2.0 and v.data["fusion"]["monte_carlo_runs"] == 2
    z = study_from_dict(_study(tmp_path, combine="zip", axes={"gnss.sigma_h_m": [0.5, 2.0],
                                                              "gnss.sigma_v_m": [1.0, 3.0]}))
    assert [(v.data["gnss"]["sigma_h_m"], v.data["gnss"]["sigma_v_m"]) for v in z.variants] == [(0.5, 1.0), (2.0, 3.0)]
    lab = study_from_dict(_study(tmp_path, axes={"gnss.model": {"values": [{"sigma_h_m": 1.0}, {"sigma_h_m": 3.0}],
                                                                "labels": ["good", "poor"]}}))
    assert [v.labels["gnss.model"] for v in lab.variants] == ["good", "poor"]


def test_axis_values_can_depend_on_an_environment_variable(tmp_path, monkeypatch):
    ax = {"gnss.sigma_h_m": {"values": [1.0, 2.0], "only_if_env": ["", "BSLAM_TEST_STUDY_ENV"]}}
    monkeypatch.delenv("BSLAM_TEST_STUDY_ENV", raising=False)
    assert [v.data["gnss"]["sigma_h_m"] for v in study_from_dict(_study(tmp_path, axes=ax)).variants] == [1.0]
    monkeypatch.setenv("BSLAM_TEST_STUDY_ENV", "1")
    assert [v.data["gnss"]["sigma_h_m"] for v in study_from_dict(_study(tmp_path, axes=ax)).variants] == [1.0, 2.0]


@pytest.mark.parametrize("over, words", [
    ({"axes": {"render": {"spps": [1, 2]}}}, ["s.toml", "render.spps", "v000"]),
    ({"axes": {"trajectory.frames": [10, -1]}}, ["s.toml", "trajectory.frames", "v001"]),
    ({"axes": {"effects.timing.line_delay_usx": [0, 20]}}, ["s.toml", "line_delay_usx"]),
    ({"bogus": 1}, ["s.toml", "bogus"]),
    ({"metrics": ["ate"]}, ["s.toml", "metrics", "ate"]),
    ({"combine": "zip", "axes": {"gnss.sigma_h_m": [1.0, 2.0], "gnss.sigma_v_m": [1.0]}}, ["s.toml", "zip"]),
    ({"axes": {"seed": [1, 2]}}, ["s.toml", "axes.seed"]),
])
def test_bad_study_names_the_key_and_the_file_before_any_work(tmp_path, over, words):
    from bslam.experiment.config import to_toml

    d = _study(tmp_path, **over)
    p = tmp_path / "s.toml"
    p.write_text(to_toml(d))
    with pytest.raises(ConfigError) as e:
        load_study(p)
    for w in words:
        assert w in str(e.value), str(e.value)
    assert not (tmp_path / "study").exists()  # nothing was written


def test_base_experiment_by_path_resolves_against_the_study_file(tmp_path):
    from bslam.experiment.config import to_toml

    (tmp_path / "exp").mkdir()
    (tmp_path / "exp" / "base.toml").write_text(to_toml(SYN))
    (tmp_path / "s.toml").write_text('base = "exp/base.toml"\n[axes]\n"gnss.sigma_h_m" = [1.0, 2.0]\n')
    st = load_study(tmp_path / "s.toml")
    assert len(st.variants) == 2 and Path(st.base_dir) == tmp_path / "exp"
    with pytest.raises(ConfigError, match="base"):
        study_from_dict({"base": "nope.toml"}, file=str(tmp_path / "s.toml"), base_dir=str(tmp_path))


def test_shipped_studies_load_and_the_receiver_study_renders_once():
    repo = Path(__file__).resolve().parents[1] / "experiments" / "studies"
    cam = load_study(repo / "camera_effects.toml")
    # 3 line delays x 3 exposures x 2 gain modes x 2 suns = 36 renders x 3 seeds (x 2 VOs with upstream DSO)
    assert len(cam.variants) == 36 * 3 * (2 if os.environ.get("BSLAM_DSO_BIN") else 1) and {a.key for a in cam.axes} >= {"effects.timing.line_delay_us", "scene.sun"}
    assert len({plan_stages(v.config)["render"] for v in cam.variants}) == 36 * 3  # the VOs share each render
    assert {v.data["gnss"]["period_frames"] for v in cam.variants} == {25}  # GPS every 25 frames
    quick = load_study(repo / "camera_effects_quick.toml")  # the README's reduced run: 16 renders, same axes
    assert len({plan_stages(v.config)["render"] for v in quick.variants}) == len(quick.variants) == 16
    assert {a.key for a in quick.axes} == {a.key for a in cam.axes} - {"vo.backend"}
    assert {v.data["gnss"]["period_frames"] for v in quick.variants} == {25}
    rec = load_study(repo / "gnss_receivers.toml")
    hashes = [plan_stages(v.config) for v in rec.variants]
    assert len({h["render"] for h in hashes}) == 1 and len({h["vo"] for h in hashes}) == 1
    assert len({h["gnss"] for h in hashes}) == len(rec.variants)
    methods = {c.method for c in resolve_cases(rec.variants[0].config.fusion)}
    assert methods >= {"paper_kf", "aware_ekf", "aware_ekf_rts", "posegraph"}


# ----------------------------------------------------------------------------- the stage store

def test_store_variants_differing_in_fusion_reuse_trajectory_vo_and_gnss(tmp_path):
    store = tmp_path / "store"
    a = experiment_from_dict({**SYN, "name": "a", "output": str(tmp_path / "a")})
    b = experiment_from_dict({**SYN, "name": "b", "output": str(tmp_path / "b"),
                              "fusion": {"cases": ["gps"], "sweep_case": "gps", "monte_carlo_runs": 0}})
    ra = run(a, store=store, verbose=False, progress=False)
    rb = run(b, store=store, verbose=False, progress=False)
    assert ra.stages["vo"] == "ran" and ra.stages["fusion"] == "ran"
    assert rb.stages["trajectory"] == rb.stages["vo"] == rb.stages["gnss"] == "reused"
    assert rb.stages["fusion"] == "ran"
    assert (tmp_path / "b" / "vo.tum").read_bytes() == (tmp_path / "a" / "vo.tum").read_bytes()
    assert (tmp_path / "b" / "gnss").is_symlink() and (tmp_path / "b" / "gnss" / "fixes.csv").is_file()
    ha, hb = plan_stages(a), plan_stages(b)
    assert ha["vo"] == hb["vo"] and ha["fusion"] != hb["fusion"]
    # an unfinished entry (no manifest: interrupted before the stage finished) is not used
    (store / "fusion" / hb["fusion"] / "manifest.json").unlink()
    shutil.rmtree(tmp_path / "b")
    rb2 = run(b, store=store, verbose=False, progress=False)
    assert rb2.stages["fusion"] == "ran" and rb2.stages["vo"] == "reused"
    assert rb2.metrics["cases"]["gps"]["rmse_xy_m"] == rb.metrics["cases"]["gps"]["rmse_xy_m"]


# ----------------------------------------------------------------------------- executors

def _square(x, marker=None):
    if marker is not None and not os.path.exists(marker):  # die on the first try: the executor runs it again
        Path(marker).write_text("died once")
        os._exit(9)
    return x * x


def _omp_threads():
    return os.environ.get("OMP_NUM_THREADS")


def _add(*xs):
    return sum(xs)


def test_local_executor_orders_by_dependencies_and_retries_a_dead_worker(tmp_path):
    ex = LocalExecutor(workers=2, max_retries=2)
    tasks = [Task("a", _square, (3,)), Task("b", _square, (4,), {"marker": str(tmp_path / "m")}),
             Task("c", _add, (1, 2), deps=("a", "b"))]
    try:
        rec = ex.run(tasks)
    finally:
        ex.close()
    assert rec["a"].result == 9 and rec["b"].result == 16 and rec["c"].result == 3
    assert rec["b"].tries == 2
    assert ex.threads == max(1, (os.cpu_count() or 1) // 2)
    ex = LocalExecutor(workers=1, threads=1)
    assert ex.threads == 1
    assert ex.run([Task("t", _omp_threads)])["t"].result == "1"  # the worker's share, as its tasks see it
    with pytest.raises(BslamError, match="threads"):
        LocalExecutor(workers=1, threads=0)
    with pytest.raises(BslamError, match="cycle"):
        ex.run([Task("x", _add, deps=("y",)), Task("y", _add, deps=("x",))])
    ex.close()


class _InProcess(Executor):
    """A backend in this process: a submitted task runs when it is waited for, first submitted first."""

    name = "in-process"

    def __init__(self, room=None):
        super().__init__(workers=1)
        self.room, self.queue, self.order, self.most = room, [], [], 0

    def _start(self):
        pass

    def _room(self):
        return self.room

    def _submit(self, task):
        self.queue.append(task)
        self.order.append(task.key)
        self.most = max(self.most, len(self.queue))
        return task.key

    def _wait(self, handles):
        t = self.queue.pop(0)
        return [(t.key, t.fn(*t.args))], []

    def close(self):
        pass


def test_tasks_start_in_the_order_they_got_ready_and_no_more_at_once_than_the_room():
    # as a study plans them: render a's chunks, a's VO, render b's chunks, b's VO
    tasks = ([Task(f"a{i}", _add, (i,)) for i in range(3)] + [Task("vo a", _add, deps=("a0", "a1", "a2"))]
             + [Task(f"b{i}", _add, (i,)) for i in range(3)] + [Task("vo b", _add, deps=("b0", "b1", "b2"))])
    ex = _InProcess(room=2)
    rec = ex.run(tasks)
    # a's VO got ready after every chunk of b did: it starts after them (a pool's queue runs them so too)
    assert ex.order == ["a0", "a1", "a2", "b0", "b1", "b2", "vo a", "vo b"] and ex.most == 2
    assert rec["b2"].result == 2 and rec["vo b"].tries == 1
    ex = _InProcess()  # no room limit (the local pool): every ready task at once
    ex.run(tasks)
    assert ex.order == ["a0", "a1", "a2", "b0", "b1", "b2", "vo a", "vo b"] and ex.most == 6


def test_ray_starts_tasks_of_different_kinds_in_the_order_given_and_warms_its_worker(tmp_path):  # ~7 s: default
    pytest.importorskip("ray")
    import ray

    from bslam.study.executors import RayExecutor, start_local_ray

    marks = tmp_path / "warm"
    marks.mkdir()

    def warm():
        (marks / f"{os.getpid()}_{time.time()}").touch()

    def started(key):
        t0 = time.time()
        time.sleep(0.2)
        return os.getpid(), t0

    start_local_ray(1)
    try:
        ex = RayExecutor(workers=1, warmup=warm)
        # two kinds (their memory differs): given all at once, Ray ran them as x0 x1 y0 y1 y2 x2
        tasks = [Task(f"{k}{i}", started, (f"{k}{i}",), memory_mb=m) for i in range(3) for k, m in (("x", 100), ("y", 120))]
        rec = ex.run(tasks)
    finally:
        ray.shutdown()
    assert sorted(rec, key=lambda k: rec[k].result[1]) == [t.key for t in tasks]
    warmed = [p.name.split("_") for p in marks.iterdir()]
    assert len(warmed) == 1  # one warm-up per CPU of the cluster, before the tasks, in the process that ran them
    assert {r.result[0] for r in rec.values()} == {int(warmed[0][0])}
    assert float(warmed[0][1]) < min(r.result[1] for r in rec.values())


# ----------------------------------------------------------------------------- results

def _fake_metrics(rd: Path, tracked, ate, rmse_gps, verdict, segments=None):
    rd.mkdir(parents=True)
    vo = {"tracked_fraction": tracked, "ate": {"trans_m": {"rmse": ate}}}
    if segments is not None:  # an older metrics.json: no restarts key, per-segment RPE only
        vo["segments"] = len(segments)
        vo["per_segment"] = [{"rpe_frames": {"n_pairs": n, "trans_m": {"rmse": r}}} for n, r in segments]
    else:
        vo["restarts"] = 1
    (rd / "metrics.json").write_text(json.dumps({"vo": vo, "cases": {"gps": {
        "rmse_xy_m": rmse_gps, "nees_xy": {"mean": 2.0}, "consistent": verdict}}}))
    (rd / "stages").mkdir()
    (rd / "stages" / "vo.json").write_text(json.dumps({"wall_s": 1.5}))


def test_tables_aggregate_seeds_as_mean_and_sample_spread_and_read_old_keys(tmp_path):
    from bslam.study.results import aggregate, format_markdown, run_metrics

    st = study_from_dict(_study(tmp_path, seeds=[1, 2], metrics=["vo_tracked_pct", "vo_restarts", "vo_ate_rmse_m",
                                                                 "vo_rpe_rmse_m", "rmse_xy_m", "consistent_pct",
                                                                 "vo_s", "render_s"]))
    runs = tmp_path / "study" / "runs"
    _fake_metrics(runs / "v000_s1", 0.5, 1.0, 2.0, True, segments=[(10, 3.0), (30, 1.0)])
    _fake_metrics(runs / "v000_s2", 1.0, 3.0, 4.0, False)
    _fake_metrics(runs / "v001_s1", 0.8, 2.0, 1.0, True)  # v001_s2 has no metrics (failed or not run)
    m = run_metrics(runs / "v000_s1")
    assert m["vo_restarts"] == 1 and m["vo_rpe_rmse_m"] == pytest.approx(((10 * 9 + 30 * 1) / 40) ** 0.5)
    rows, cols = aggregate(st, tmp_path / "study")
    assert cols == ["vo_tracked_pct", "vo_restarts", "vo_ate_rmse_m", "vo_rpe_rmse_m", "rmse_xy_m[gps]",
                    "consistent_pct[gps]", "vo_s", "render_s"]
    r0, r1 = rows
    assert r0["gnss.sigma_h_m"] == "0.5" and r0["seeds"] == 2
    assert r0["vo_tracked_pct_mean"] == pytest.approx(75.0) and r0["vo_tracked_pct_std"] == pytest.approx(25 * 2 ** 0.5)
    assert r0["vo_ate_rmse_m_mean"] == pytest.approx(2.0) and r0["consistent_pct[gps]_mean"] == pytest.approx(50.0)
    assert r0["render_s_mean"] is None  # no render in these runs
    assert r1["vo_tracked_pct_mean"] == pytest.approx(80.0) and r1["vo_tracked_pct_std"] is None  # one seed left
    md = format_markdown(st, rows, cols)
    assert "| v000 (baseline) | 0.5 | 2 | 75 [50, 100] |" in md
    assert "| v001 | 2 | 2 | 80 (+5) |" in md  # one seed left: no range; the change from the baseline
    from bslam.study.results import _plots

    paths = _plots(st, tmp_path / "study", cols)
    names = {p.name for p in paths}
    assert "vo_ate_rmse_m__gnss_sigma_h_m.png" in names and "rmse_xy_m__gnss_sigma_h_m.png" in names
    assert "overview.png" in names and not any(n.startswith("render_s") for n in names)  # no render data
    from PIL import Image

    w, h = Image.open(tmp_path / "study" / "plots" / "overview.png").size
    assert h > w  # one row per metric with data (tracked, restarts, ATE, RPE, RMSE, consistent) by one axis


def test_study_recording_has_one_entity_per_variant_run(tmp_path):
    import numpy as np

    from bslam.viz import recording_contents
    from bslam.viz.study import StudyTrack, write_study_recording

    gt = np.c_[np.linspace(0, 10, 20), np.zeros(20), np.zeros(20)]
    vo = gt + 0.1
    vo[8] = np.nan  # a restart breaks the VO line
    tracks = [StudyTrack(f"v00{i}_s0", f"delay={i}", "g", vo, np.full(20, 0.1), {"gps": (gt + i, np.full(20, i))})
              for i in range(2)]
    p = write_study_recording(tmp_path / "s.rrd", {"g": gt}, tracks)
    ents = recording_contents(p)["entities"]
    for i in range(2):
        assert f"world/variants/v00{i}_s0/vo" in ents and f"world/variants/v00{i}_s0/fused/gps" in ents
        assert f"errors/v00{i}_s0/gps" in ents and "frame" in ents[f"errors/v00{i}_s0/gps"]
    with pytest.raises(BslamError):
        write_study_recording(tmp_path / "t.rrd", {"g": gt}, [tracks[0], tracks[0]])


# ----------------------------------------------------------------------------- whole studies (slow)

def _table_without_times(csv_path):
    import csv

    rows = list(csv.DictReader(open(csv_path)))
    return [{k: v for k, v in r.items() if not k.startswith(("render_s", "vo_s"))} for r in rows]


def _frames(seq_dir):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((seq_dir / "frames").glob("*.png"))}


@pytest.mark.slow
def test_tiny_render_study_chunks_are_serial_bytes_and_rerun_redoes_nothing(tmp_path):
    d = _study(tmp_path, base=TINY_RENDER, render_chunk_frames=2,
               axes={"effects.timing.line_delay_us": [0, 30], "gnss.sigma_h_m": [0.5, 2.0]})
    res = run_study(d, workers=2, verbose=False)
    kinds = [t["kind"] for t in res.tasks.values()]
    assert kinds.count("render chunk") == 2 * 3 and kinds.count("vo") == 2 and kinds.count("variant") == 4
    assert res.cache["frames_rendered"] == 12
    assert len(res.rows) == 4 and (res.out_dir / "study.md").is_file() and res.rrd.is_file()
    # the variants that differ only in GNSS share one render and one VO
    runs = res.out_dir / "runs"
    assert (runs / "v000_s0" / "sequence").resolve() == (runs / "v001_s0" / "sequence").resolve()
    assert (runs / "v000_s0" / "sequence").resolve() != (runs / "v002_s0" / "sequence").resolve()
    # frames of the chunked render == those of one serial run without the store
    cfg = json.loads((runs / "v002_s0" / "config.json").read_text())
    cfg["output"] = str(tmp_path / "serial")
    run(experiment_from_dict(cfg), verbose=False, progress=False)
    assert _frames(tmp_path / "serial" / "sequence") == _frames(runs / "v002_s0" / "sequence")
    again = run_study(d, workers=2, verbose=False)
    assert again.cache["stages_ran"] == 0 and again.cache["frames_rendered"] == 0
    assert _table_without_times(again.csv) == _table_without_times(res.csv)


@pytest.mark.slow
def test_a_worker_renders_the_next_chunk_of_a_render_without_reloading_its_scene(tmp_path, monkeypatch):
    import bslam.scenes
    from bslam.experiment.runner import render_frames
    from bslam.experiment.stages import StageStore
    from bslam.study.runner import _absolute, plan_tasks

    d = _study(tmp_path, base={**TINY_RENDER, "trajectory": {"frames": 4}}, render_chunk_frames=2,
               axes={"effects.timing.line_delay_us": [0, 30]})
    st = _absolute(study_from_dict(d))
    store = StageStore(st.out_dir / "store")
    hashes = {v.run_id: plan_stages(v.config) for v in st.variants}
    for t in plan_tasks(st, store, hashes, 1):
        t.fn(*t.args, **t.kwargs)
    loads = []
    real = bslam.scenes.load_scene
    monkeypatch.setattr(bslam.scenes, "load_scene", lambda *a, **k: loads.append(a) or real(*a, **k))
    warm = {}
    v0, v1 = st.variants
    out = [render_frames(v0.config, store, (0, 2), warm=warm), render_frames(v0.config, store, (2, 4), warm=warm)]
    assert [o["warm"] for o in out] == [False, True] and len(loads) == 1 and out[1]["rendered"] == 2
    first = warm["renderer"]
    out.append(render_frames(v1.config, store, (0, 2), warm=warm))  # another render replaces the warm one
    assert out[-1]["warm"] is False and len(loads) == 2 and warm["renderer"] is not first
    assert warm["render"] == hashes[v1.run_id]["render"]
    # the two chunks rendered with one renderer == one serial render of the experiment
    cfg = dict(v0.data, output=str(tmp_path / "serial"))
    run(experiment_from_dict(cfg), verbose=False, progress=False)
    entry = store.entry("render", hashes[v0.run_id]["render"]) / "sequence"
    assert _frames(entry) == _frames(tmp_path / "serial" / "sequence") and len(_frames(entry)) == 4


def test_a_sequence_header_starts_with_meta_json(tmp_path, monkeypatch):
    """Chunks of one render start at once in several workers: the first file of the header must say whose
    folder it is (a folder with times.txt or frames/ but no meta.json is refused as foreign)."""
    import numpy as np

    import bslam.datasets.bslam_layout as S
    from bslam.camera import Camera
    from bslam.trajectory import Trajectory

    seen = []
    real = S.write_times

    def spy(path, *a, **k):
        seen.append(sorted(p.name for p in Path(path).parent.iterdir()))
        return real(path, *a, **k)

    monkeypatch.setattr(S, "write_times", spy)
    T = np.repeat(np.eye(4)[None], 3, axis=0)
    S.write_sequence_header(tmp_path / "seq", Camera(16, 12, 12.0, 12.0, 8.0, 6.0), Trajectory(np.arange(3) / 25.0, T),
                            {"test": True})
    assert seen == [["frames", "meta.json"]]
    assert json.loads((tmp_path / "seq" / "meta.json").read_text()) == {"test": True}


def _descendants(pid):
    """``[(pid, cmdline)]`` of every process below ``pid``."""
    procs = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                ppid = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
                cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            procs[int(p.name)] = (ppid, cmd)
    out, front = [], [pid]
    while front:
        q = front.pop()
        for c, (pp, cmd) in procs.items():
            if pp == q:
                out.append((c, cmd))
                front.append(c)
    return out


#: frames of the one-chunk render a worker is killed in: enough that the chunk is still rendering when the first
#: frame's record appears (frames are written on a thread while the next renders; 4 tiny frames could all be done)
KILL_FRAMES = 24


def _kill_worker_mid_render(tmp_path, executor, is_worker):
    """Run a one-chunk study; kill the worker that renders once its first frame is written; compare frames."""
    d = _study(tmp_path, base={**TINY_RENDER, "trajectory": {"frames": KILL_FRAMES}}, render_chunk_frames=KILL_FRAMES,
               axes={})
    state = tmp_path / "study" / "store" / "render"
    killed = []

    def killer():
        t_end = time.time() + 600
        while time.time() < t_end and not killed:
            if list(state.glob("*/sequence/.bslam_render/*.json")):
                for pid, cmd in _descendants(os.getpid()):
                    if is_worker(cmd):
                        os.kill(pid, signal.SIGKILL)
                        killed.append(pid)
                return
            time.sleep(0.05)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    res = run_study(d, executor=executor, workers=1, verbose=False)
    th.join(5)
    assert killed, "no worker was killed"
    seq = res.out_dir / "runs" / "v000_s0" / "sequence"
    cfg = json.loads((res.out_dir / "runs" / "v000_s0" / "config.json").read_text())
    cfg["output"] = str(tmp_path / "serial")
    run(experiment_from_dict(cfg), verbose=False, progress=False)
    assert _frames(tmp_path / "serial" / "sequence") == _frames(seq) and len(_frames(seq)) == KILL_FRAMES
    return res


@pytest.mark.slow
def test_killing_a_worker_during_a_render_task_still_gives_the_serial_frames(tmp_path):
    res = _kill_worker_mid_render(tmp_path, "local", lambda cmd: "spawn_main" in cmd)
    chunk = [t for t in res.tasks.values() if t["kind"] == "render chunk"]
    assert len(chunk) == 1 and chunk[0]["tries"] == 2  # the pool broke; the chunk ran again on a new one


@pytest.mark.slow
def test_killing_a_ray_worker_during_a_render_task_still_gives_the_serial_frames(tmp_path):
    pytest.importorskip("ray")
    res = _kill_worker_mid_render(tmp_path, "ray", lambda cmd: cmd.startswith("ray::render_task"))
    assert [t for t in res.tasks.values() if t["kind"] == "render chunk"][0]["result"]["rendered"] < KILL_FRAMES  # resumed


def test_study_on_a_local_ray_instance_gives_the_local_table(tmp_path):  # ~15-35 s: in the default run (CI)
    pytest.importorskip("ray")
    d = _study(tmp_path, seeds=[1, 2])
    local = run_study(d, workers=2, verbose=False)
    d2 = {**d, "output": str(tmp_path / "ray")}
    on_ray = run_study(d2, executor="ray", workers=2, verbose=False)
    assert _table_without_times(on_ray.csv) == _table_without_times(local.csv)
    assert len(on_ray.rows) == 2


RAY_PROBE = r"""
import json, os, subprocess
from pathlib import Path
from bslam.study.executors import start_local_ray
import ray
start_local_ray(1)
@ray.remote
def f(x):
    return os.getpid()
ray.get([f.remote(i) for i in range(2)])
pids, grew = {os.getpid()}, True
while grew:  # this process and every process it started (GCS, raylet, workers, agents)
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
lines = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True).stdout.splitlines()
print(json.dumps([ln for ln in lines if any(f"pid={q}," in ln for q in pids)]))
ray.shutdown()
"""


@pytest.mark.skipif(shutil.which("ss") is None, reason="needs ss (iproute2)")
def test_a_ray_head_started_by_bslam_listens_on_loopback_only():  # ~10 s: in the default run (CI)
    pytest.importorskip("ray")
    proc = subprocess.run([sys.executable, "-c", RAY_PROBE], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    ours = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(ours) >= 3, ours  # GCS, raylet, workers ... all seen
    for ln in ours:
        host = ln.split()[3].rsplit(":", 1)[0].strip("[]")
        assert host in ("127.0.0.1", "::ffff:127.0.0.1", "::1"), ln


@pytest.mark.slow
def test_force_redoes_one_stage_once_per_variant_and_nothing_else(tmp_path):
    d = _study(tmp_path, seeds=[1])
    first = run_study(d, workers=2, verbose=False)
    forced = run_study(d, workers=2, verbose=False, force=("fusion",))
    assert forced.cache["stages_ran"] == 2  # fusion of each of the 2 variants; the rest from the store
    assert _table_without_times(forced.csv) == _table_without_times(first.csv)
    with pytest.raises(ConfigError, match="rendr"):
        run_study(d, force=("rendr",), verbose=False)


@pytest.mark.slow
def test_an_interrupted_study_resumes_where_it_stopped(tmp_path):
    from bslam.experiment.config import to_toml

    d = _study(tmp_path, base=TINY_RENDER, render_chunk_frames=1, axes={})
    (tmp_path / "s.toml").write_text(to_toml(d))
    state = tmp_path / "study" / "store" / "render"
    proc = subprocess.Popen([sys.executable, "-m", "bslam", "study", str(tmp_path / "s.toml"), "--workers", "1",
                             "--quiet"], start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t_end = time.time() + 600
        while time.time() < t_end and len(list(state.glob("*/sequence/.bslam_render/*.json"))) < 2:
            assert proc.poll() is None, "the study ended before it was interrupted"
            time.sleep(0.1)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the study and its workers (its own session): as by a power cut
        proc.wait()
    done_before = len(list(state.glob("*/sequence/.bslam_render/*.json")))
    assert 2 <= done_before < 6
    res = run_study(d, workers=1, verbose=False)
    assert res.cache["frames_rendered"] == 6 - done_before  # the finished frames are kept
    cfg = json.loads((res.out_dir / "runs" / "v000_s0" / "config.json").read_text())
    cfg["output"] = str(tmp_path / "serial")
    run(experiment_from_dict(cfg), verbose=False, progress=False)
    assert _frames(tmp_path / "serial" / "sequence") == _frames(res.out_dir / "runs" / "v000_s0" / "sequence")


def test_cli_study_reports_a_bad_variant_and_exits_2(tmp_path, capsys):
    from bslam.cli import main
    from bslam.experiment.config import to_toml

    p = tmp_path / "bad.toml"
    p.write_text(to_toml(_study(tmp_path, axes={"gnss.sigma_h_m": [1.0, -1.0]})))
    assert main(["study", str(p), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "v001" in err and "sigma_h_m" in err, err
    assert not (tmp_path / "study").exists()
