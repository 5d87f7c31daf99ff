"""Issue 15: output folders and run folders, file modes, output checks, inputs that used to be taken silently.

Each test makes its own small data. Read-only locations: a chmod-0555 folder for ordinary users; as
root (which ignores permission bits) a path under /sys, where nobody can create files.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from bslam.camera import Camera
from bslam.cli import main as cli_main
from bslam.datasets.bslam_layout import Sequence, write_sequence_header
from bslam.datasets.images import write_frame_png
from bslam.errors import ConfigError, FileFormatError, OutputError, RenderError, RunFolderError
from bslam.experiment import experiment_from_dict, load_experiment, run
from bslam.experiment.runfolder import LOCK_NAME, MARKER_NAME, claim_run_folder, folder_owner
from bslam.fsutil import atomic_output, atomic_write_bytes, atomic_write_text, check_output_dir, check_output_file
from bslam.trajectory import Trajectory, straight, write_tum

REPO = Path(__file__).resolve().parents[1]

# a small experiment that runs in about a second (no render, no Monte Carlo, no plots, no recording)
SMALL = {
    "seed": 1,
    "trajectory": {"source": "straight", "frames": 20, "fps": 10.0, "params": {"speed_mps": 2.0}},
    "vo": {"backend": "synthetic", "settings": {"scale": 0.5}},
    "fusion": {"cases": ["gps"], "sweep_periods": [], "monte_carlo_runs": 0},
    "logging": {"plots": False, "rerun": False},
}


def small(name: str, out, **changes) -> dict:
    d = json.loads(json.dumps(SMALL))
    d.update(changes)
    d["name"] = name
    d["output"] = str(out)
    return d


def write_toml(path: Path, d: dict) -> Path:
    from bslam.experiment.config import to_toml

    path.write_text(to_toml(d))
    return path


@pytest.fixture
def readonly_dir(tmp_path):
    """A folder nobody (including this user) can create files in."""
    if os.geteuid() == 0:
        p = Path("/sys/bslam_readonly_test")
        try:
            p.mkdir()
        except OSError:
            yield p  # cannot be created: what the tests need
            return
        p.rmdir()
        pytest.skip("running as root and /sys is writable here")
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    yield d
    d.chmod(0o755)


def tiny_sequence(root: Path, n: int = 4) -> Sequence:
    cam = Camera(32, 24, 24.0, 24.0, 16.0, 12.0)
    gt = straight(n_frames=n, fps=10.0, speed_mps=1.0)
    write_sequence_header(root, cam, gt, {"test": "reliability"})
    rng = np.random.default_rng(3)
    for k in range(n):
        write_frame_png(root / "frames" / f"{k:06d}.png", rng.integers(0, 256, (24, 32), dtype=np.uint8))
    return Sequence.open(root)


# ----------------------------------------------------------------------------- item 4: file modes

@pytest.mark.parametrize("umask, expect", [(0o022, 0o644), (0o077, 0o600)])
def test_written_files_get_the_mode_plain_open_gives(tmp_path, umask, expect):
    old = os.umask(umask)
    try:
        with open(tmp_path / "plain.txt", "w") as f:
            f.write("x")
        plain = (tmp_path / "plain.txt").stat().st_mode & 0o777
        assert plain == expect
        a = atomic_write_text(tmp_path / "a.txt", "hello\n")
        assert a.stat().st_mode & 0o777 == expect
        with atomic_output(tmp_path / "b.bin") as tmp:
            tmp.write_bytes(b"123")
        assert (tmp_path / "b.bin").stat().st_mode & 0o777 == expect
        # the other writers that used mkstemp: the tum-mono zip export and the Rerun recording
        from bslam.datasets.tum_mono import write_dso_dataset

        seq = tiny_sequence(tmp_path / "seq")
        ds = write_dso_dataset(seq, tmp_path / "ds", images="zip")
        assert ds.images.suffix == ".zip" and ds.images.stat().st_mode & 0o777 == expect
        for p in (tmp_path / "ds").rglob("*"):
            if p.is_file():
                assert p.stat().st_mode & 0o777 == expect, p
        from bslam.viz import write_recording

        rrd = write_recording(tmp_path / "r.rrd", ground_truth=seq.ground_truth)
        assert rrd.stat().st_mode & 0o777 == expect
        # an existing file keeps its own mode, as with open(path, "w")
        (tmp_path / "own.txt").write_text("old")
        (tmp_path / "own.txt").chmod(0o640)
        atomic_write_text(tmp_path / "own.txt", "new")
        assert (tmp_path / "own.txt").stat().st_mode & 0o777 == 0o640
        assert (tmp_path / "own.txt").read_text() == "new"
    finally:
        os.umask(old)


# ----------------------------------------------------------------------------- item 3: output locations

def test_output_checks_name_the_path(tmp_path, readonly_dir, monkeypatch):
    f = tmp_path / "afile"
    f.write_text("x")
    with pytest.raises(OutputError, match=r"afile: is an existing file, not a folder"):
        check_output_dir(f)
    with pytest.raises(OutputError, match=r"afile is a file, not a folder"):
        check_output_dir(f / "sub" / "dir")
    with pytest.raises(OutputError, match=r"afile is a file, not a folder"):
        check_output_file(f / "x.tum")
    with pytest.raises(OutputError, match=r"is an existing folder, not a file"):
        check_output_file(tmp_path)
    with pytest.raises(OutputError, match=str(readonly_dir)):
        check_output_dir(readonly_dir / "out")
    with pytest.raises(OutputError, match=str(readonly_dir)):
        check_output_file(readonly_dir / "x.csv")
    assert check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # a check creates nothing

    class Full:
        f_bavail, f_frsize = 3, 4096

    monkeypatch.setattr(os, "statvfs", lambda p: Full())
    with pytest.raises(OutputError, match="full"):
        check_output_dir(tmp_path / "out")


def test_disk_full_while_writing_is_an_output_error(tmp_path, monkeypatch):
    def no_space(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", no_space)
    with pytest.raises(OutputError, match=r"x\.json: no space left"):
        atomic_write_bytes(tmp_path / "x.json", b"{}")
    assert list(tmp_path.iterdir()) == []  # no temporary file left behind


def _cli(argv, capsys):
    rc = cli_main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.parametrize("where", ["file", "readonly"])
def test_every_command_refuses_a_bad_output_location_before_working(tmp_path, capsys, monkeypatch, readonly_dir,
                                                                    where):
    if where == "file":
        f = tmp_path / "afile"  # an existing file where a folder (or a file's folder) should be
        f.write_text("x")
    else:
        f = readonly_dir / "afile"  # inside a folder nobody can write
    gt = write_tum(tmp_path / "gt.tum", straight(n_frames=10, fps=10.0, speed_mps=1.0))
    seq = tiny_sequence(tmp_path / "seq")
    calls = []
    from bslam.dso import interface

    real = interface.get_backend

    def spy(name):
        runner = real(name)

        def wrapped(*a, **k):
            calls.append(name)
            return runner(*a, **k)

        return wrapped

    monkeypatch.setattr(interface, "get_backend", spy)
    monkeypatch.setattr("bslam.dso.run.get_backend", spy)
    cases = {
        "render": ["render", "city_loop", "--frames", "1", "--out", str(f)],
        "gnss": ["gnss", str(gt), "--out", str(f / "fixes.csv")],
        "fuse": ["fuse", "--gt", str(gt), "--gnss", str(gt), "--case", "gps", "--out", str(f)],
        "vo": ["vo", str(seq.root), "--out", str(f / "vo.tum")],
        "export": ["export", str(seq.root), "--format", "kitti", "--out", str(f / "k")],
        "run": ["run", str(write_toml(tmp_path / "e.toml", small("e", f)))],
    }
    if where == "readonly":
        cases["render"][-1] = str(f / "seq")
        cases["fuse"][-1] = str(f / "fused")
    for name, argv in cases.items():
        t0 = time.perf_counter()
        rc, out, err = _cli(argv, capsys)
        assert rc == 2, (name, out, err)
        assert "afile" in err and "Traceback" not in err, (name, err)
        assert time.perf_counter() - t0 < 5.0, name  # no scene loaded, nothing rendered or run
    assert calls == []  # the VO never started


# ----------------------------------------------------------------------------- item 2: run folders

def test_run_folder_marker_refuses_other_experiments_and_foreign_folders(tmp_path, capsys):
    rd = tmp_path / "run"
    r = run(experiment_from_dict(small("alpha", rd)), verbose=False, progress=False)
    assert folder_owner(rd) == ("alpha", "run") and json.loads((rd / MARKER_NAME).read_text())["experiment"] == "alpha"
    metrics_before = (rd / "metrics.json").read_bytes()
    r2 = run(experiment_from_dict(small("alpha", rd)), verbose=False, progress=False)  # the same one resumes
    assert set(r2.stages.values()) <= {"reused", "skipped"} and r.metrics == r2.metrics
    with pytest.raises(RunFolderError, match=r"belongs to experiment 'alpha', not 'beta'.*--force"):
        run(experiment_from_dict(small("beta", rd, seed=2)), verbose=False, progress=False)
    assert (rd / "metrics.json").read_bytes() == metrics_before  # nothing replaced
    # a non-empty folder that is not a run folder
    other = tmp_path / "photos"
    other.mkdir()
    (other / "holiday.jpg").write_bytes(b"jpeg")
    with pytest.raises(RunFolderError, match=r"not empty and not a bslam run folder \(holds holiday\.jpg\)"):
        run(experiment_from_dict(small("beta", other)), verbose=False, progress=False)
    assert sorted(p.name for p in other.iterdir()) == ["holiday.jpg"]  # not even a lock file
    # --force takes the folder over (CLI); the new experiment's results replace the old ones
    toml = write_toml(tmp_path / "beta.toml", small("beta", rd, seed=2))
    rc, out, err = _cli(["run", str(toml), "--quiet", "--no-progress"], capsys)
    assert rc == 2 and "belongs to experiment 'alpha'" in err
    rc, out, err = _cli(["run", str(toml), "--quiet", "--no-progress", "--force"], capsys)
    assert rc == 0, err
    marker = json.loads((rd / MARKER_NAME).read_text())
    assert marker["experiment"] == "beta" and marker["taken_over_from"] == "alpha"
    assert (rd / "metrics.json").read_bytes() != metrics_before
    assert "taken over from alpha" in (rd / "run.log").read_text()
    # a folder of an older bslam without a marker (config.json + stages/) is recognised by its name
    legacy = tmp_path / "legacy"
    run(experiment_from_dict(small("gamma", legacy)), verbose=False, progress=False)
    (legacy / MARKER_NAME).unlink()
    assert folder_owner(legacy) == ("gamma", "legacy-run")
    with pytest.raises(RunFolderError, match="belongs to experiment 'gamma'"):
        run(experiment_from_dict(small("delta", legacy)), verbose=False, progress=False)
    run(experiment_from_dict(small("gamma", legacy)), verbose=False, progress=False)
    assert folder_owner(legacy) == ("gamma", "run")


HOLDER = textwrap.dedent("""
    import sys, time
    from bslam.experiment.runfolder import claim_run_folder
    lock = claim_run_folder(sys.argv[1], "alpha")
    print("locked", flush=True)
    time.sleep(60)
""")


def test_second_run_into_a_folder_in_use_stops_at_once_naming_the_pid(tmp_path):
    rd = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(rd)], stdout=subprocess.PIPE, text=True,
                              cwd=REPO)
    try:
        assert holder.stdout.readline().strip() == "locked"
        t0 = time.perf_counter()
        with pytest.raises(RunFolderError, match=rf"in use by another bslam run \(PID {holder.pid}\b"):
            run(experiment_from_dict(small("alpha", rd)), verbose=False, progress=False)
        assert time.perf_counter() - t0 < 2.0
        assert not (rd / "run.log").exists()  # the second run did nothing
    finally:
        holder.kill()  # kill -9: the lock goes with the process
        holder.wait()
    assert (rd / LOCK_NAME).exists()
    r = run(experiment_from_dict(small("alpha", rd)), verbose=False, progress=False)
    assert r.stages["fusion"] == "ran"
    assert (rd / LOCK_NAME).read_text() == ""  # released: no PID left in it
    # in one process too (a second claim while the first is held)
    with claim_run_folder(rd, "alpha"):
        with pytest.raises(RunFolderError, match=rf"PID {os.getpid()}\b"):
            claim_run_folder(rd, "alpha")


# ----------------------------------------------------------------------------- item 9: experiment checked at load

def test_whole_experiment_is_checked_at_load_before_the_run_folder(tmp_path, capsys):
    out = tmp_path / "never"
    bad = {
        "scene.name": small("x", out, scene={"name": "city_lop"},
                            trajectory={"source": "default", "frames": 5}),
        "vo.settings": small("x", out, vo={"backend": "synthetic", "settings": {"scael": 0.5}}),
        "effects.timing": small("x", out, effects={"timing": {"line_delay": 30.0}}),
        "vo.backend": small("x", out, vo={"backend": "orb_slam"}),
        "trajectory.params": small("x", out, trajectory={"source": "straight", "params": {"sped_mps": 2.0}}),
    }
    for key, d in bad.items():
        toml = write_toml(tmp_path / f"{key}.toml", d)
        with pytest.raises(ConfigError, match=rf"{toml.name}: {key}: "):
            load_experiment(toml)
        rc, _, err = _cli(["run", str(toml)], capsys)
        assert rc == 2 and f"{key}:" in err
        assert not out.exists(), key
    with pytest.raises(ConfigError, match=r"scene\.name: unknown world 'city_lop' \(did you mean 'city_loop'\?\)"):
        load_experiment(tmp_path / "scene.name.toml")
    with pytest.raises(ConfigError, match=r"vo\.settings: unknown setting\(s\) \['scael'\].*did you mean 'scale'"):
        load_experiment(tmp_path / "vo.settings.toml")
    d = small("x", out, vo={"backend": "builtin", "settings": {"preset": "fast", "no_such_knob": 1}},
              scene={"name": "city_loop"})
    with pytest.raises(ConfigError, match=r"vo\.settings: .*no_such_knob"):
        experiment_from_dict(d, file="b.toml")
    d = small("x", out, scene={"name": "missing.xml"}, vo={"backend": "builtin"})
    with pytest.raises(ConfigError, match=r"scene\.name: file not found: .*missing\.xml"):
        experiment_from_dict(d, file="c.toml", base_dir=str(tmp_path))
    # a good one still loads; a scene only matters when it is used (synthetic VO, generated trajectory)
    experiment_from_dict(small("ok", out, scene={"name": "not_used"}))
    experiment_from_dict(small("ok", out, effects={"timing": {"line_delay_us": 30.0, "motion_blur": True}}))


# ----------------------------------------------------------------------------- item 5: GNSS CSV without origin

def test_latlon_csv_without_origin_uses_the_documented_origin_and_fuse_prints_it(tmp_path, capsys):
    from bslam.gnss import GnssConfig, simulate_gnss
    from bslam.gnss.fixes import DEFAULT_ORIGIN
    from bslam.gnss.geodesy import enu_to_geodetic
    from bslam.gnss.io import read_gnss_csv

    gt = straight(n_frames=30, fps=10.0, speed_mps=2.0)
    gt_path = write_tum(tmp_path / "gt.tum", gt)
    fixes = simulate_gnss(gt, GnssConfig(sigma_h_m=1.5, sigma_v_m=1.5), rng=np.random.default_rng(4))
    assert fixes.origin == DEFAULT_ORIGIN
    lat, lon, alt = enu_to_geodetic(fixes.enu, fixes.origin)
    rows = ["t_s,lat_deg,lon_deg,alt_m"] + [f"{t:.3f},{a:.10f},{b:.10f},{c:.4f}" for t, a, b, c in
                                             zip(fixes.t_s, lat, lon, alt)]
    csv = tmp_path / "receiver.csv"
    csv.write_text("\n".join(rows) + "\n")
    back = read_gnss_csv(csv)
    assert back.origin == DEFAULT_ORIGIN and back.meta["origin_source"] == "default"
    np.testing.assert_allclose(back.enu, fixes.enu, atol=2e-3)  # the first fix's noise is no shift of the world
    assert np.linalg.norm(fixes.enu[0] - gt.positions[0]) > 0.5  # (which taking the first fix would have been)
    rc = cli_main(["fuse", "--gt", str(gt_path), "--gnss", str(csv), "--case", "gps", "--out", str(tmp_path / "f")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "GNSS ENU origin: lat 52.40640000 lon 16.92520000 alt 100.000 m (bslam's default origin" in out
    m = json.loads((tmp_path / "f" / "metrics.json").read_text())
    assert m["rmse_m"]["x"] < 1.5 and m["rmse_m"]["y"] < 1.5  # fixes and truth in one frame
    rc = cli_main(["fuse", "--gt", str(gt_path), "--gnss", str(csv), "--case", "gps", "--out", str(tmp_path / "g"),
                   "--origin", "52.4", "16.9", "90"])
    assert rc == 0 and "GNSS ENU origin: lat 52.40000000 lon 16.90000000 alt 90.000 m (given)" in capsys.readouterr().out
    assert "bslam's default origin" in subprocess.run([sys.executable, "-m", "bslam", "fuse", "--help"],
                                                      capture_output=True, text=True, cwd=REPO).stdout


# ----------------------------------------------------------------------------- item 6: export checks frames

def test_export_refuses_a_truncated_frame_like_vo(tmp_path, capsys):
    seq = tiny_sequence(tmp_path / "seq")
    p = seq.frame_path(2)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    for fmt in ("tum-mono", "euroc", "kitti"):
        rc = cli_main(["export", str(seq.root), "--format", fmt, "--out", str(tmp_path / fmt)])
        err = capsys.readouterr().err
        assert rc == 2 and "000002.png" in err and "corrupt" in err, (fmt, err)
    rc = cli_main(["vo", str(seq.root), "--out", str(tmp_path / "vo.tum")])
    assert rc == 2 and "000002.png" in capsys.readouterr().err  # the same check as bslam vo
    # a frame of the wrong size is refused too
    write_frame_png(p, np.zeros((10, 10), np.uint8))
    with pytest.raises(FileFormatError, match=r"000002\.png.*10x10, camera\.json says 32x24"):
        from bslam.datasets.registry import export_sequence

        export_sequence(seq.root, "kitti", tmp_path / "k2")


# ----------------------------------------------------------------------------- item 7: memory estimate

def test_render_memory_estimate_and_refusal(tmp_path):
    from bslam.render.memory import check_render_memory, effective_spp, estimate_render_bytes, machine_memory_bytes

    mb = 1e6
    # against the peaks measured with city_loop (bslam.render.memory's table): the model is at or above them,
    # and within a factor of 1.5
    for (w, h, spp, timed), peak in {(640, 480, 16, False): 428 * mb, (2560, 1920, 4, False): 686 * mb,
                                     (640, 480, 16, True): 515 * mb, (2560, 1920, 4, True): 925 * mb}.items():
        est = estimate_render_bytes(w, h, spp, "independent", timed=timed)
        assert peak <= est <= 1.5 * peak, (w, h, spp, timed, est)
    assert effective_spp("ldsampler", 5) == 16 and effective_spp("ldsampler", 16) == 16
    assert effective_spp("stratified", 10) == 16 and effective_spp("independent", 7) == 7
    # every sampler's count as Mitsuba itself takes it (multijitter 3 stays 3, 5 -> 6; orthogonal 5 -> 9)
    from bslam.render.camera import SAMPLERS, sampler_spp

    for sampler in SAMPLERS:
        for n in range(1, 41):
            assert effective_spp(sampler, n) == sampler_spp(sampler, n, warn=False), (sampler, n)
    mem = machine_memory_bytes()
    assert mem is not None and mem > 1 << 28
    with pytest.raises(RenderError, match=r"100000x75000 px.*needs about \d+\.\d GiB.*more than this machine's"):
        check_render_memory(100000, 75000, 16)
    assert check_render_memory(64, 48, 4) < mem
    # render_sequence refuses before loading the scene (the name would need Mitsuba and seconds to load)
    from bslam.render import render_sequence

    cam = Camera.from_fov(100000, 75000, 70.0)
    t0 = time.perf_counter()
    with pytest.raises(RenderError, match="needs about"):
        render_sequence("city_loop", straight(n_frames=2, fps=10.0, speed_mps=1.0), cam, tmp_path / "s",
                        progress=False)
    assert time.perf_counter() - t0 < 2.0 and not (tmp_path / "s").exists()


# ----------------------------------------------------------------------------- item 8: stale temporaries

def _tiny_scene():
    from bslam.backend import mitsuba

    mi = mitsuba()
    return mi.load_dict({
        "type": "scene", "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.6}},
        "wall": {"type": "rectangle",
                 "to_world": mi.ScalarTransform4f().translate([0, 6, 1.5]).rotate([1, 0, 0], 90).scale([8, 4, 1]),
                 "bsdf": {"type": "twosided", "b": {"type": "diffuse", "reflectance": {
                     "type": "checkerboard", "to_uv": mi.ScalarTransform4f().scale(10)}}}},
    })


def _tiny_trajectory(n=3):
    from bslam import geometry as geo

    ts = np.arange(n) / 25.0
    R = geo.look_at_cv([0, 0, 1.5], [0, 10, 1.5])[:3, :3]
    return Trajectory(ts, np.stack([geo.make_pose(R, [0.5 * t, 0.3 * t, 1.5]) for t in ts]), name="tiny")


@pytest.mark.mitsuba
def test_resume_removes_stale_temporaries_of_a_killed_render(tmp_path):
    from bslam.render import render_sequence
    from bslam.render.sequence import STATE_DIR

    cam = Camera.from_fov(64, 48, 70.0)
    scene = _tiny_scene()
    out = tmp_path / "s"
    render_sequence(scene, _tiny_trajectory(), cam, out, spp=4, seed=2, progress=False)
    frames = {p.name: p.read_bytes() for p in (out / "frames").glob("*.png")}
    # what kill -9 during atomic writes leaves: never-renamed temporaries, and a frame not yet recorded
    (out / STATE_DIR / ".000002.json.k9x1.tmp").write_text('{"half": ')
    (out / "frames" / ".000002.png.k9x2.tmp").write_bytes(b"\x89PNG half")
    (out / STATE_DIR / "000002.json").unlink()
    seq = render_sequence(scene, _tiny_trajectory(), cam, out, spp=4, seed=2, progress=False)
    assert sorted(p.name for p in (out / STATE_DIR).iterdir()) == ["000000.json", "000001.json", "000002.json"]
    assert sorted(p.name for p in (out / "frames").iterdir()) == sorted(frames)
    assert {p.name: p.read_bytes() for p in (out / "frames").glob("*.png")} == frames  # same bytes after resume
    assert json.loads((out / "meta.json").read_text())["rendered_this_run"] == 1 and len(seq) == 3


# ----------------------------------------------------------------------------- item 10: concurrent renders

RENDER_SCRIPT = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import numpy as np
    sys.path.insert(0, sys.argv[3])
    from test_reliability import _tiny_scene, _tiny_trajectory
    from bslam.camera import Camera
    from bslam.render import Renderer, render_sequence
    from bslam.effects.timing import SensorTiming

    out = Path(sys.argv[1])
    start_at = float(sys.argv[2])
    cam = Camera.from_fov(64, 48, 70.0)
    scene = _tiny_scene()
    while time.time() < start_at:  # both processes compile and render at the same moment
        time.sleep(0.01)
    tr = _tiny_trajectory(4)
    render_sequence(scene, tr, cam, out / "plain", spp=4, seed=5, progress=False)
    render_sequence(scene, tr, cam, out / "rs", spp=4, seed=5, progress=False,
                    timing=SensorTiming(line_delay_us=200.0, motion_blur=True, time_samples=2))
    r = Renderer(scene, cam, spp=4, sampler="independent")
    rad = np.stack([r.render(tr.T_world_cam[k], seed=11 + k) for k in range(len(tr))])
    np.save(out / "radiance.npy", rad.astype(np.float32))
""")


@pytest.mark.mitsuba
@pytest.mark.slow
def test_concurrent_renders_sharing_the_kernel_cache_are_bit_identical(tmp_path):
    """Two processes render the same frames at the same time with one (new) drjit kernel cache, then a third
    alone: PNG bytes and float32 radiance bytes must all agree."""
    script = tmp_path / "render_job.py"
    script.write_text(RENDER_SCRIPT)
    env = dict(os.environ, DRJIT_CACHE_DIR=str(tmp_path / "drjit_cache"))

    def job(name, start_at):
        (tmp_path / name).mkdir()
        return subprocess.Popen([sys.executable, str(script), str(tmp_path / name), str(start_at),
                                 str(Path(__file__).parent)], cwd=REPO, env=env, stderr=subprocess.PIPE, text=True)

    start_at = time.time() + 8.0
    procs = [job("a", start_at), job("b", start_at)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    solo = job("c", 0.0)
    _, err = solo.communicate(timeout=300)
    assert solo.returncode == 0, err
    assert any((tmp_path / "drjit_cache").rglob("*")), "the kernel cache was not used"

    def content(name):
        d = tmp_path / name
        return ({p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("frames/*.png"))},
                (d / "radiance.npy").read_bytes())

    a, b, c = content("a"), content("b"), content("c")
    assert len(a[0]) == 8
    assert a == b == c
