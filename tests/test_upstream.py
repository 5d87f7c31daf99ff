"""Upstream DSO adapter: result parsing, command line, and process handling with a stand-in ``dso_dataset``.

The stand-in is a small Python script written by the test. Like the real binary it takes
``key=value`` flags, reads ``times.txt`` from the parent of ``files=`` and writes ``result.txt`` into
its CWD; it also checks what upstream DSO is known to need (no trailing slash on ``files=``, as many
``times.txt`` lines as images, 8-bit grey PNGs of camera.txt's input size, LF-only pinhole ``camera.txt``,
mode 0 only with ``gamma=`` and ``vignette=``), and fails loudly otherwise; an output size whose image
pyramid has fewer than 3 levels kills it with SIGSEGV, as it does the real binary (1226x370). ``FAKE_DSO_MODE`` picks a failure.
"""

import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.cli import main as cli_main
from bslam.datasets import tum_mono as tm
from bslam.datasets.bslam_layout import Sequence, write_sequence_header
from bslam.datasets.images import write_frame_png
from bslam.datasets.tum_mono import write_dso_dataset
from bslam.dso import FrameStatus, load_vo_result, place_in_world, run_vo
from bslam.dso import upstream as up
from bslam.errors import ExternalToolError, FileFormatError, InputError, VOError
from bslam.fsutil import atomic_write_text
from bslam.trajectory import Trajectory, loop

S = FrameStatus
DATA = Path(__file__).parent / "data" / "dso_results"

STAND_IN = r'''#!{python}
import json, os, signal, sys, time, zipfile
from pathlib import Path

def fail(msg):
    print("stand-in: " + msg, file=sys.stderr)
    sys.exit(65)

flags = {{}}
for a in sys.argv[1:]:
    if "=" not in a:
        fail(f"argument {{a!r}} is not key=value")
    k, v = a.split("=", 1)
    flags[k] = v
for k in ("files", "calib", "preset", "mode", "nogui", "quiet", "nolog"):
    if k not in flags:
        fail(f"missing {{k}}=")
if flags["nogui"] != "1" or flags["quiet"] != "1" or flags["nolog"] != "1":
    fail("nogui/quiet/nolog must be 1")
files = flags["files"]
if files.endswith("/"):
    fail("files= ends with a slash: times.txt would not be found")
times = Path(files).parent / "times.txt"
if not times.exists():
    fail(f"no times.txt in the parent of files= ({{times}})")
rows = [ln.split() for ln in times.read_text().splitlines() if ln.strip()]
if files.endswith(".zip"):
    with zipfile.ZipFile(files) as z:
        names = sorted(z.namelist())
        heads = [z.read(n)[:26] for n in names]
else:
    names = sorted(os.listdir(files))
    heads = [open(os.path.join(files, n), "rb").read(26) for n in names]
if len(rows) != len(names):
    fail(f"times.txt has {{len(rows)}} lines for {{len(names)}} images")
if [r[0] for r in rows] != [n[:-4] for n in names]:
    fail("times.txt ids differ from the image names")
for n, h in zip(names, heads):
    if h[:8] != b"\x89PNG\r\n\x1a\n" or h[24] != 8 or h[25] != 0:
        fail(f"{{n}} is not an 8-bit grey PNG")
cam = Path(flags["calib"]).read_bytes()
if b"\r" in cam:
    fail("CRLF in camera.txt")
cl = cam.decode().split("\n")
if len(cl) != 5 or not cl[0].startswith("Pinhole ") or cl[2] != "none":
    fail("camera.txt is not the 4-line pinhole form")
w_in, h_in = (int(v) for v in cl[1].split())
w_out, h_out = (int(v) for v in cl[3].split())
if (w_in, h_in) != (w_out, h_out):
    fail("rectification 'none' needs the input and output sizes to match")
for n, h in zip(names, heads):
    if (int.from_bytes(h[16:20], "big"), int.from_bytes(h[20:24], "big")) != (w_in, h_in):
        fail(f"{{n}}: wrong image size (camera.txt says {{w_in}}x{{h_in}})")
# DSO's pyramid (setGlobalCalib): halve while both sides are even and > 5000 px, at most 6 levels
lv, w, h = 1, w_out, h_out
while w % 2 == 0 and h % 2 == 0 and w * h > 5000 and lv < 6:
    w, h, lv = w // 2, h // 2, lv + 1
if lv < 3:
    print("I need higher resolution. I will probably segfault.")
    sys.stdout.flush()
    os.kill(os.getpid(), signal.SIGSEGV)
if lv > 5:
    fail("assertion failed: coarsestLvl < 5")
if flags["mode"] == "0":
    for k in ("gamma", "vignette"):
        if not Path(flags.get(k, "/nonexistent")).exists():
            fail(f"mode=0 without {{k}}=")
    if len(Path(flags["gamma"]).read_text().split("\n")[0].split()) < 256:
        fail("pcalib.txt needs 256 values on line 1")
elif "gamma" in flags or "vignette" in flags:
    fail("gamma=/vignette= given without mode=0")
Path("args.json").write_text(json.dumps({{"argv": sys.argv, "cwd": os.getcwd(), "camera": cl, "levels": lv}}))
with open(os.environ.get("FAKE_DSO_CALLS", "calls.txt"), "a") as f:
    f.write("call\n")
print(f"stand-in DSO: {{len(names)}} images, mode {{flags['mode']}}, preset {{flags['preset']}}")
mode = os.environ.get("FAKE_DSO_MODE", "ok")
if mode == "crash":
    print("stand-in: initialising", file=sys.stderr)
    print("stand-in: assertion failed: boom", file=sys.stderr)
    sys.exit(3)
if mode == "segv":
    os.kill(os.getpid(), signal.SIGSEGV)
if mode == "sleep":
    Path("pid").write_text(str(os.getpid()))
    time.sleep(120)
if mode == "nooutput":
    sys.exit(0)
if mode == "empty":
    open("result.txt", "w").close()
    sys.exit(0)
if mode == "garbage":
    Path("result.txt").write_text("0.0 1 2 3\n")
    sys.exit(0)
if mode == "resets":  # what dso_dataset prints when its first map fails its residual test, twice
    for _ in range(2):
        print("I THINK INITIALIZATINO FAILED! Resetting.")
        print("RESETTING!")
# ok: report the poses given in FAKE_DSO_POSES ("frame tx ty tz qx qy qz qw"), at the times read from times.txt
out = []
for ln in Path(os.environ["FAKE_DSO_POSES"]).read_text().splitlines():
    p = ln.split()
    out.append(f"{{float(rows[int(p[0])][1]):.15g}} " + " ".join(p[1:]))
Path("result.txt").write_text("\n".join(out) + "\n")
'''


def write_stand_in(path: Path) -> Path:
    path.write_text(STAND_IN.format(python=sys.executable))
    path.chmod(0o755)
    return path


def make_sequence(root: Path, n=14, photometric=False, exposure=True, size=(160, 128)) -> Sequence:
    """A small bslam sequence of random frames; 160x128 is about the smallest size upstream DSO takes (3 levels)."""
    W, H = size
    gt = loop([[0, 0], [6, 0], [6, 4], [0, 4]], speed_mps=2.0, corner_radius_m=1.5, fps=10.0, height_m=1.5)
    gt = gt[10 : 10 + n]
    gt = Trajectory(gt.t_s - gt.t_s[0] + 1.0, gt.T_world_cam, name="gt")
    ex = list(np.linspace(5.0, 9.0, n)) if exposure else None
    write_sequence_header(root, Camera(W, H, 120.0, 120.0, W / 2, H / 2), gt, {"test": "upstream"}, exposure_ms=ex)
    rng = np.random.default_rng(1)
    for k in range(n):
        write_frame_png(root / "frames" / f"{k:06d}.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    if photometric:
        atomic_write_text(root / "pcalib.txt", " ".join(f"{v:.3f}" for v in np.arange(256) * 1.0) + "\n")
        write_frame_png(root / "vignette.png", np.full((H, W), 200, np.uint8))
    return Sequence.open(root)


def vo_poses_from_truth(seq, frames, scale):
    """What DSO would report: poses relative to the first reported frame's camera, positions scaled."""
    T = seq.ground_truth.T_world_cam
    rel = geo.invert(T[frames[0]]) @ T[frames]
    rel[:, :3, 3] *= scale
    return rel


def write_pose_file(path, frames, T):
    t, q = geo.translation_quat_xyzw_from_poses(T)
    lines = [f"{f} " + " ".join(f"{v:.15g}" for v in [*t[i], *q[i]]) for i, f in enumerate(frames)]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def seq(tmp_path):
    return make_sequence(tmp_path / "seq")


@pytest.fixture
def fake(tmp_path, monkeypatch):
    """The stand-in executable on disk (what it reports is set by ``use_truth``)."""
    exe = write_stand_in(tmp_path / "dso_stand_in.py")
    monkeypatch.setenv("FAKE_DSO_CALLS", str(tmp_path / "calls.txt"))
    monkeypatch.delenv(up.DSO_BIN_ENV, raising=False)
    return exe


def use_truth(monkeypatch, seq, tmp_path, frames=(3, 5, 6, 8, 10), scale=0.3):
    T = vo_poses_from_truth(seq, list(frames), scale)
    monkeypatch.setenv("FAKE_DSO_POSES", str(write_pose_file(tmp_path / "poses.txt", list(frames), T)))
    return T


def calls(tmp_path) -> int:
    p = tmp_path / "calls.txt"
    return len(p.read_text().splitlines()) if p.exists() else 0


# ----------------------------------------------------------------------------- result parsing

def test_parse_result_all_frames():
    t, T = up.parse_dso_result(DATA / "result_all_frames.txt")
    np.testing.assert_allclose(t, [0.0, 0.04, 0.08, 0.12, 0.16])
    np.testing.assert_allclose(T[:, :3, 3], np.outer(np.arange(5), [0.01, 0.002, 0.1]), atol=1e-12)
    for k in range(5):  # rotation about the camera y axis by k degrees
        R_want = geo.rotation_about_axis([0.0, 1.0, 0.0], math.radians(k))
        np.testing.assert_allclose(T[k, :3, :3], R_want, atol=1e-12)


def test_parse_result_keyframes_only_maps_to_frames(tmp_path):
    t, T = up.parse_dso_result(DATA / "result_keyframes_only.txt")
    from bslam.dso import result_from_poses

    frame_t = np.arange(6) * 0.04
    r = result_from_poses(frame_t, t, T, keyframes=True, backend="upstream")
    assert list(r.status) == [S.NOT_INITIALISED, S.TRACKED, S.LOST, S.TRACKED, S.LOST, S.LOST]
    assert list(np.flatnonzero(r.is_keyframe)) == [1, 3]
    np.testing.assert_allclose(r.T_vo_cam[3, :3, 3], [0.03, 0.006, 0.3])


def test_parse_result_empty_and_malformed(tmp_path):
    with pytest.raises(VOError, match="empty - it never initialised"):
        up.parse_dso_result(DATA / "result_empty.txt")
    (tmp_path / "comments.txt").write_text("# nothing\n\n")
    with pytest.raises(VOError, match="empty"):
        up.parse_dso_result(tmp_path / "comments.txt")
    with pytest.raises(FileFormatError, match=r"result_malformed.txt:2: expected 8 values"):
        up.parse_dso_result(DATA / "result_malformed.txt")
    with pytest.raises(FileFormatError, match=r"result_nan.txt:2: non-finite"):
        up.parse_dso_result(DATA / "result_nan.txt")
    with pytest.raises(VOError, match="wrote no result file"):
        up.parse_dso_result(tmp_path / "missing.txt")


# ----------------------------------------------------------------------------- command line, binary lookup

def test_dso_command_flags(seq, tmp_path):
    ds = write_dso_dataset(seq, tmp_path / "ds")
    cmd = up.dso_command("/x/dso_dataset", ds, preset=2, extra={"speed": 0, "sampleoutput": True})
    assert cmd[0] == "/x/dso_dataset"
    assert cmd[1:] == [f"files={tmp_path / 'ds' / 'images'}", f"calib={tmp_path / 'ds' / 'camera.txt'}",
                       "preset=2", "mode=1", "nogui=1", "quiet=1", "nolog=1", "speed=0", "sampleoutput=1"]
    with pytest.raises(InputError, match="mode=0"):
        up.dso_command("x", ds, mode=0)
    with pytest.raises(InputError, match="preset"):
        up.dso_command("x", ds, preset=5)
    with pytest.raises(InputError, match="set by bslam"):
        up.dso_command("x", ds, extra={"files": "/elsewhere"})
    with pytest.raises(InputError, match="without spaces"):
        up.dso_command("x", ds, extra={"speed": "1 2"})
    seq_p = make_sequence(tmp_path / "seq_p", photometric=True)
    dsp = write_dso_dataset(seq_p, tmp_path / "dsp")
    cmd = up.dso_command("x", dsp)
    assert f"gamma={tmp_path / 'dsp' / 'pcalib.txt'}" in cmd and f"vignette={tmp_path / 'dsp' / 'vignette.png'}" in cmd
    assert "mode=0" in cmd
    assert "mode=1" in up.dso_command("x", dsp, mode=1) and not any(a.startswith("gamma=") for a in
                                                                     up.dso_command("x", dsp, mode=1))


def test_find_binary(tmp_path, monkeypatch, fake):
    monkeypatch.setenv("PATH", str(tmp_path / "empty_path"))
    with pytest.raises(ExternalToolError, match="BSLAM_DSO_BIN") as e:
        up.find_dso_binary()
    assert "not found" in str(e.value) and "PATH" in str(e.value)
    monkeypatch.setenv(up.DSO_BIN_ENV, str(tmp_path / "nope"))
    with pytest.raises(ExternalToolError, match=r"\$BSLAM_DSO_BIN = .*nope.*no such file"):
        up.find_dso_binary()
    monkeypatch.setenv(up.DSO_BIN_ENV, str(fake))
    assert up.find_dso_binary() == fake.resolve()
    other = write_stand_in(tmp_path / "other.py")
    assert up.find_dso_binary(other) == other.resolve()  # the setting wins over the environment
    monkeypatch.delenv(up.DSO_BIN_ENV)
    bindir = tmp_path / "bin"
    bindir.mkdir()
    write_stand_in(bindir / "dso_dataset")
    monkeypatch.setenv("PATH", str(bindir))
    assert up.find_dso_binary() == (bindir / "dso_dataset").resolve()
    assert up.find_dso_binary(bindir) == (bindir / "dso_dataset").resolve()  # a build folder
    plain = tmp_path / "plain"
    plain.write_text("x")
    with pytest.raises(ExternalToolError, match="not executable"):
        up.find_dso_binary(plain)


# ----------------------------------------------------------------------------- the adapter end to end (stand-in)

def test_run_upstream_maps_keyframes_and_aligns_to_truth(seq, tmp_path, monkeypatch, fake):
    T_rep = use_truth(monkeypatch, seq, tmp_path)
    work = tmp_path / "work"
    r = up.run_upstream(seq, dso_bin=fake, work_dir=work)
    assert list(np.flatnonzero(r.tracked)) == [3, 5, 6, 8, 10]
    assert list(np.flatnonzero(r.is_keyframe)) == [3, 5, 6, 8, 10]
    assert list(r.status[:3]) == [S.NOT_INITIALISED] * 3
    assert list(r.status[[4, 7, 9, 11, 12, 13]]) == [S.LOST] * 6
    np.testing.assert_allclose(r.T_vo_cam[r.tracked], T_rep, atol=1e-12)
    assert r.meta["origin_frame"] == 3 and r.meta["mode"] == 1 and r.meta["keyframes_reported"] == 5
    assert "marginalised keyframes" in r.meta["notes"][0]
    for k in ("export_s", "dso_wall_s", "parse_s", "total_s", "per_frame_ms"):
        assert r.timings[k] >= 0
    # the VO frame placed at the origin frame's ground truth with the true scale gives the ground truth back
    w = place_in_world(r, seq.ground_truth, scale=1 / 0.3)
    np.testing.assert_allclose(w.T_world_cam, seq.ground_truth.T_world_cam[r.tracked], atol=1e-9)
    # and a Sim(3) fit recovers the unknown scale
    sim = geo.umeyama(r.T_vo_cam[r.tracked, :3, 3], seq.ground_truth.positions[r.tracked])
    assert sim.scale == pytest.approx(1 / 0.3, rel=1e-9)
    # how it was run: CWD = work/run, files= without slash, the log captured the output
    args = json.loads((work / "run" / "args.json").read_text())
    assert Path(args["cwd"]).resolve() == (work / "run").resolve()
    assert f"files={work / 'dataset' / 'images'}" in args["argv"]
    assert {"mode=1", "preset=0", "nogui=1", "quiet=1", "nolog=1"} <= set(args["argv"])
    log = (work / "dso.log").read_text()
    assert "stand-in DSO: 14 images, mode 1, preset 0" in log and "# command:" in log
    assert r.meta["log"] == str(work / "dso.log")
    assert r.meta["dso_paths_link"] is None  # no space in the path: DSO was given it as it is


def test_run_upstream_photometric_zip_and_interpolation(tmp_path, monkeypatch, fake):
    seq = make_sequence(tmp_path / "seqp", photometric=True)
    use_truth(monkeypatch, seq, tmp_path, frames=(2, 4, 7, 9), scale=2.0)
    r = up.run_upstream(seq, dso_bin=fake, work_dir=tmp_path / "w", images="zip", interpolate=True, preset=2)
    args = json.loads((tmp_path / "w" / "run" / "args.json").read_text())["argv"]
    assert "mode=0" in args and "preset=2" in args and any(a.endswith("images.zip") for a in args)
    assert r.meta["photometric"] and r.meta["mode"] == 0
    assert list(np.flatnonzero(r.status == S.INTERPOLATED)) == [3, 5, 6, 8]
    assert list(np.flatnonzero(r.tracked)) == [2, 4, 7, 9] and r.status[10] == S.LOST
    # interpolated poses lie on the (smooth) true path: within the chord error of 0.2 m steps on a 1.5 m turn
    w = place_in_world(r, seq.ground_truth, scale=0.5)
    gt = seq.ground_truth.T_world_cam[r.has_pose]
    err = np.linalg.norm(w.positions - gt[:, :3, 3], axis=1)
    assert err[np.isin(np.flatnonzero(r.has_pose), [2, 4, 7, 9])].max() < 1e-9
    assert 0 < err.max() < 0.05


def test_temp_work_dir_removed_after_success_kept_after_failure(seq, tmp_path, monkeypatch, fake):
    use_truth(monkeypatch, seq, tmp_path)
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    r = up.run_upstream(seq, dso_bin=fake)
    assert list((tmp_path / "tmp").iterdir()) == [] and r.meta["work_dir"] is None
    assert "stand-in DSO" in r.meta["log_tail"]
    monkeypatch.setenv("FAKE_DSO_MODE", "crash")
    with pytest.raises(ExternalToolError, match="scratch folder kept"):
        up.run_upstream(seq, dso_bin=fake)
    kept = list((tmp_path / "tmp").iterdir())
    assert len(kept) == 1 and (kept[0] / "dso.log").exists()


def test_crash_reports_exit_code_and_stderr(seq, tmp_path, monkeypatch, fake):
    monkeypatch.setenv("FAKE_DSO_MODE", "crash")
    with pytest.raises(ExternalToolError) as e:
        up.run_upstream(seq, dso_bin=fake, work_dir=tmp_path / "w")
    msg = str(e.value)
    assert "exit code 3" in msg and "assertion failed: boom" in msg and "stand-in: initialising" in msg
    assert str(tmp_path / "w" / "dso.log") in msg
    assert "assertion failed: boom" in (tmp_path / "w" / "dso.log").read_text()
    monkeypatch.setenv("FAKE_DSO_MODE", "segv")
    with pytest.raises(ExternalToolError, match="killed by signal SIGSEGV"):
        up.run_upstream(seq, dso_bin=fake, work_dir=tmp_path / "w")


def test_timeout_stops_the_process(seq, tmp_path, monkeypatch, fake):
    monkeypatch.setenv("FAKE_DSO_MODE", "sleep")
    t0 = time.monotonic()
    with pytest.raises(ExternalToolError, match="timed out after 1.5 s"):
        up.run_upstream(seq, dso_bin=fake, work_dir=tmp_path / "w", timeout_s=1.5)
    assert time.monotonic() - t0 < 20
    pid = int((tmp_path / "w" / "run" / "pid").read_text())
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # gone (and reaped)
    assert "TIMED OUT" in (tmp_path / "w" / "dso.log").read_text()


def test_no_output_empty_and_malformed_results(seq, tmp_path, monkeypatch, fake):
    # a result.txt from an earlier run must not be read as this run's output
    (tmp_path / "w" / "run").mkdir(parents=True)
    (tmp_path / "w" / "run" / "result.txt").write_text((DATA / "result_all_frames.txt").read_text())
    monkeypatch.setenv("FAKE_DSO_MODE", "nooutput")
    with pytest.raises(VOError, match="wrote no result file"):
        up.run_upstream(seq, dso_bin=fake, work_dir=tmp_path / "w")
    monkeypatch.setenv("FAKE_DSO_MODE", "empty")
    with pytest.raises(VOError, match="empty - it never initialised.*full log"):
        up.run_upstream(seq, dso_bin=fake, work_dir=tmp_path / "w")
    monkeypatch.setenv("FAKE_DSO_MODE", "garbage")
    with pytest.raises(VOError, match="malformed result.*result.txt:1: expected 8 values"):
        up.run_upstream(seq, dso_bin=fake, work_dir=tmp_path / "w")


def test_poses_from_another_sequence_are_refused(seq, tmp_path, monkeypatch, fake):
    use_truth(monkeypatch, seq, tmp_path)
    other = tmp_path / "poses2.txt"
    other.write_text("3 0 0 0 0 0 0 1\n")
    monkeypatch.setenv("FAKE_DSO_POSES", str(other))
    r = up.run_upstream(seq, dso_bin=fake, work_dir=tmp_path / "w")
    assert list(np.flatnonzero(r.tracked)) == [3]
    # shift the frame times: DSO's times no longer match the sequence's
    from bslam.dso import result_from_poses

    with pytest.raises(VOError, match="matches no frame"):
        result_from_poses(seq.t_s + 0.05, seq.t_s[[3]], np.eye(4)[None])


def test_missing_binary_error_names_the_ways_to_fix_it(seq, tmp_path, monkeypatch):
    monkeypatch.delenv(up.DSO_BIN_ENV, raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(ExternalToolError) as e:
        run_vo(seq, backend="upstream")
    msg = str(e.value)
    assert "BSLAM_DSO_BIN" in msg and "dso_bin" in msg and "--dso-bin" in msg and "PATH" in msg


def test_run_vo_and_cli_with_upstream_backend(seq, tmp_path, monkeypatch, fake, capsys):
    use_truth(monkeypatch, seq, tmp_path)
    out = tmp_path / "res" / "vo.tum"
    rc = cli_main(["vo", str(seq.root), "--backend", "upstream", "--dso-bin", str(fake), "--out", str(out),
                   "--interpolate", "--timeout", "60"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "upstream: 14 frames, 5 tracked, 3 interpolated, 3 not initialised, 3 lost, 5 keyframes" in printed
    assert "note: upstream DSO writes only marginalised keyframes" in printed
    assert (tmp_path / "res" / "vo_work" / "dso.log").exists()  # the run's scratch folder next to --out
    back = load_vo_result(out)
    assert list(np.flatnonzero(back.status == S.INTERPOLATED)) == [4, 7, 9]
    assert list(np.flatnonzero(back.tracked)) == [3, 5, 6, 8, 10]
    assert back.meta["origin_frame"] == 3 and back.backend == "upstream"
    n_calls = calls(tmp_path)
    rc = cli_main(["vo", str(seq.root), "--backend", "upstream", "--dso-bin", str(fake), "--out", str(out),
                   "--interpolate", "--timeout", "60"])
    assert rc == 0 and calls(tmp_path) == n_calls  # resumed from the saved result
    assert "same run found" in capsys.readouterr().out
    # a crash through the CLI: exit status 2 and the reason on stderr
    monkeypatch.setenv("FAKE_DSO_MODE", "crash")
    rc = cli_main(["vo", str(seq.root), "--backend", "upstream", "--dso-bin", str(fake), "--out", str(out), "--force"])
    assert rc == 2 and "exit code 3" in capsys.readouterr().err


def test_relative_out_gives_dso_absolute_paths_that_exist(seq, tmp_path, monkeypatch, fake, capsys):
    """``bslam vo --out runs/x/vo.tum`` (relative, as ``bslam run``'s default run folder): DSO runs in its own
    working folder, so every path it is given must be absolute (a relative one would point nowhere there)."""
    use_truth(monkeypatch, seq, tmp_path)
    monkeypatch.chdir(tmp_path)
    rc = cli_main(["vo", "seq", "--backend", "upstream", "--dso-bin", str(fake), "--out", "runs/x/vo.tum",
                   "--timeout", "60"])
    assert rc == 0, capsys.readouterr().err
    seen = json.loads((tmp_path / "runs" / "x" / "vo_work" / "run" / "args.json").read_text())
    assert Path(seen["cwd"]) == tmp_path / "runs" / "x" / "vo_work" / "run"
    paths = dict(a.split("=", 1) for a in seen["argv"][1:] if a.split("=", 1)[0] in ("files", "calib"))
    assert set(paths) == {"files", "calib"}
    for key, value in paths.items():
        assert Path(value).is_absolute(), (key, value)
        assert (Path(seen["cwd"]) / value).exists(), (key, value)  # as DSO resolves it, from its CWD
    assert Path(paths["calib"]) == tmp_path / "runs" / "x" / "vo_work" / "dataset" / "camera.txt"
    assert int(load_vo_result(tmp_path / "runs" / "x" / "vo.tum").tracked.sum()) == 5


# ----------------------------------------------------------------------------- the image size DSO's pyramid takes

@pytest.mark.parametrize("w,h,levels", [(640, 480, 4), (1226, 370, 2), (1216, 368, 5), (1241, 376, 1),
                                        (752, 480, 5), (1280, 1024, 6), (160, 128, 3), (32, 24, 1)])
def test_dso_pyramid_levels_follow_dsos_rule(w, h, levels):
    # halve while both sides are even and the level has > 5000 px, at most 6 levels (DSO's setGlobalCalib)
    assert up.dso_pyramid_levels(w, h) == levels


def test_output_crop_for_any_size():
    # KITTI's 1226x370 crashed DSO (2 levels); 1216x368 is the window a user verified by hand (5 levels)
    assert up.dso_output_crop(1226, 370) == (5, 1, 1216, 368)
    assert up.dso_output_crop(1241, 376) == (4, 4, 1232, 368)
    for ok in ((640, 480), (752, 480), (424, 320), (160, 128)):  # already taken as they are: left whole
        assert up.dso_output_crop(*ok) == (0, 0, *ok)
    assert up.dso_output_crop(1280, 1024)[2:] == (1264, 1024)  # 6 levels would pass the tracker's 5
    rng = np.random.default_rng(3)
    sizes = [tuple(int(v) for v in s) for s in rng.integers(160, 2200, size=(400, 2))]
    sizes += [(w, h) for w in range(160, 200) for h in range(160, 171)]
    for W, H in sizes:
        x0, y0, w, h = up.dso_output_crop(W, H)
        assert tm.DSO_MIN_LEVELS <= up.dso_pyramid_levels(w, h) <= tm.DSO_MAX_LEVELS, (W, H, w, h)
        assert 0 <= W - w < 32 and 0 <= H - h < 32 and (x0, y0) == ((W - w) // 2, (H - h) // 2), (W, H)
        if tm.DSO_MIN_LEVELS <= up.dso_pyramid_levels(W, H) <= tm.DSO_MAX_LEVELS:
            assert up.dso_pyramid_levels(w, h) >= up.dso_pyramid_levels(W, H)  # never fewer levels than given
    for tiny in ((32, 24), (140, 140), (100, 180)):
        with pytest.raises(InputError, match="too small for upstream DSO"):
            up.dso_output_crop(*tiny)


def test_dso_dataset_crop_keeps_the_pixels_and_moves_the_principal_point(tmp_path):
    seq = make_sequence(tmp_path / "s", n=3, photometric=True, size=(170, 134))
    crop = up.dso_output_crop(170, 134)
    assert crop == (1, 1, 168, 132)
    ds = write_dso_dataset(seq, tmp_path / "d", crop=crop)
    from bslam.datasets.images import read_png

    for k in range(3):
        full = read_png(seq.frame_path(k), gray=True)
        assert np.array_equal(read_png(ds.images / f"{ds.names[k]}.png"), full[1:133, 1:169])
    lines = ds.camera.read_text().split("\n")
    fx, fy, cx, cy = (float(v) for v in lines[0].split()[1:5])
    assert (fx, fy) == (120.0, 120.0)
    assert cx == pytest.approx(85.0 - 1 - 0.5) and cy == pytest.approx(67.0 - 1 - 0.5)  # DSO: pixel centre at 0
    assert lines[1] == lines[3] == "168 132" and lines[2] == "none"
    assert read_png(ds.vignette).shape == (132, 168) and ds.crop == crop
    # the same folder exported again without the crop: every frame rewritten, none of the cropped ones reused
    ds2 = write_dso_dataset(seq, tmp_path / "d")
    assert read_png(ds2.images / f"{ds2.names[0]}.png").shape == (134, 170) and ds2.crop is None
    assert ds2.camera.read_text().split("\n")[1] == "170 134"
    with pytest.raises(InputError, match="does not lie inside"):
        write_dso_dataset(seq, tmp_path / "d3", crop=(4, 0, 168, 132))
    assert not (tmp_path / "d3").exists()


def test_run_upstream_hands_dso_a_size_its_pyramid_takes(tmp_path, monkeypatch, fake):
    # 170x134 halves once (85 is odd): 2 levels, the real binary (and the stand-in) die with SIGSEGV
    seq = make_sequence(tmp_path / "s", size=(170, 134))
    T = use_truth(monkeypatch, seq, tmp_path)
    r = up.run_upstream(seq, dso_bin=fake, work_dir=tmp_path / "w")
    seen = json.loads((tmp_path / "w" / "run" / "args.json").read_text())
    assert seen["camera"][1] == "168 132" and seen["levels"] == 3
    assert r.meta["dso_input_window"] == [1, 1, 168, 132] and r.meta["dso_pyramid_levels"] == 3
    assert list(np.flatnonzero(r.tracked)) == [3, 5, 6, 8, 10]
    np.testing.assert_allclose(r.T_vo_cam[[3, 5, 6, 8, 10]], T, atol=1e-9)  # a crop is the same camera
    with pytest.raises(InputError, match="too small"):
        up.run_upstream(make_sequence(tmp_path / "tiny", n=3, size=(64, 48)), dso_bin=fake, work_dir=tmp_path / "w2")
    assert not (tmp_path / "w2").exists()


def test_cli_upstream_on_the_kitti_layout(tmp_path, monkeypatch, fake, capsys):
    from bslam.datasets.kitti import write_kitti

    seq = make_sequence(tmp_path / "s", size=(250, 170))  # KITTI-like: an odd half-width
    write_kitti(seq, tmp_path / "kitti", name="06")
    use_truth(monkeypatch, seq, tmp_path)
    out = tmp_path / "res" / "vo.tum"
    rc = cli_main(["vo", str(tmp_path / "kitti"), "--backend", "upstream", "--dso-bin", str(fake), "--out", str(out),
                   "--timeout", "60"])
    assert rc == 0, capsys.readouterr().err
    back = load_vo_result(out)
    assert list(np.flatnonzero(back.tracked)) == [3, 5, 6, 8, 10] and back.meta["dso_input_window"] == [1, 1, 248, 168]
    # the folder itself, as bslam's own readers take it
    r = up.run_upstream(tmp_path / "kitti" / "sequences" / "06", dso_bin=fake, work_dir=tmp_path / "w")
    assert list(np.flatnonzero(r.tracked)) == [3, 5, 6, 8, 10]


# ----------------------------------------------------------------------------- resets and wrong first maps

def test_dso_resets_are_counted_and_named(seq, tmp_path, monkeypatch, fake):
    use_truth(monkeypatch, seq, tmp_path)
    r = up.run_upstream(seq, dso_bin=fake, work_dir=tmp_path / "w")
    assert r.meta["dso_events"] == {"resets": 0, "init_failed": 0, "lost": 0}
    monkeypatch.setenv("FAKE_DSO_MODE", "resets")
    r = up.run_upstream(seq, dso_bin=fake, work_dir=tmp_path / "w2")
    assert r.meta["dso_events"] == {"resets": 2, "init_failed": 2, "lost": 0}
    assert any("DSO reset 2 time(s)" in n and "last attempt" in n for n in r.meta["notes"])


def _wrong_map_sequence(tmp_path, monkeypatch, shrink):
    """A 60-frame sequence whose reported keyframes have a scale that falls by ``shrink`` over the first 2 s."""
    seq = make_sequence(tmp_path / "seq60", n=60)
    frames = list(range(2, 60, 2))
    T = seq.ground_truth.T_world_cam[frames]
    T_rel = np.linalg.inv(T[0]) @ T
    t = seq.t_s[frames] - seq.t_s[frames[0]]
    s = 0.3 * np.where(t < 2.0, shrink ** (-t / 2.0), 1.0 / shrink)  # VO units per metre along the track
    pos = T_rel[:, :3, 3]
    step = np.diff(pos, axis=0) * s[1:, None]  # each step at the scale of its time
    T_rel[:, :3, 3] = np.vstack([pos[:1], pos[:1] + np.cumsum(step, axis=0)])
    monkeypatch.setenv("FAKE_DSO_POSES", str(write_pose_file(tmp_path / "poses60.txt", frames, T_rel)))
    return seq, frames


def test_a_first_map_whose_scale_collapses_is_reported_not_tracked(tmp_path, monkeypatch, fake, capsys):
    # the case: DSO's scale went from 0.112 to 0.026 VO units/m in 3.2 s, with no reset
    seq, frames = _wrong_map_sequence(tmp_path, monkeypatch, shrink=3.0)
    r = up.run_upstream(seq, dso_bin=fake, work_dir=tmp_path / "w")
    fm = r.meta["first_map"]["segments"][0]
    assert fm["verdict"] == "wrong" and fm["ratio"] > 1.5 and fm["frames_doubtful"] == len(frames)
    assert not r.tracked.any() and list(np.flatnonzero(r.doubtful)) == frames
    assert any(n.startswith("wrong first map in segment 0") for n in r.meta["notes"])
    # the CLI says so and exits non-zero; the poses are kept for inspection, not in the TUM file
    out = tmp_path / "vo.tum"
    rc = cli_main(["vo", str(seq.root), "--backend", "upstream", "--dso-bin", str(fake), "--out", str(out)])
    text = capsys.readouterr()
    assert rc == 1 and "note: wrong first map" in text.out and "its first map is wrong" in text.err
    back = load_vo_result(out)
    assert list(np.flatnonzero(back.doubtful)) == frames and not back.has_pose.any()
    # the same track at one scale (a right map) is tracked; factor 0 turns the check off
    seq2, _ = _wrong_map_sequence(tmp_path / "right", monkeypatch, shrink=1.0)
    r2 = up.run_upstream(seq2, dso_bin=fake, work_dir=tmp_path / "w2")
    assert r2.meta["first_map"]["segments"][0]["verdict"] == "right" and r2.tracked.sum() == len(frames)
    assert r2.meta["first_map"]["segments"][0]["ratio"] == pytest.approx(1.0, abs=1e-6)
    seq3, _ = _wrong_map_sequence(tmp_path / "off", monkeypatch, shrink=3.0)
    r3 = up.run_upstream(seq3, dso_bin=fake, work_dir=tmp_path / "w3", first_map_factor=0)
    assert r3.tracked.sum() == len(frames) and "first_map" not in r3.meta


def test_a_scratch_folder_with_spaces_reaches_dso_through_a_link(seq, tmp_path, monkeypatch, fake):
    """dso_dataset reads files= and calib= with sscanf's %s, which stops at the first space (a folder "gt_1_demo seed
    -1" made it read a cut path and crash with SIGSEGV): run_upstream gives it the dataset through a link without
    spaces, and removes the link (only the link) afterwards; dso_command refuses such a path outright."""
    T_rep = use_truth(monkeypatch, seq, tmp_path)
    work = tmp_path / "my runs" / "demo seed 1"
    r = up.run_upstream(seq, dso_bin=fake, work_dir=work)
    np.testing.assert_allclose(r.T_vo_cam[r.tracked], T_rep, atol=1e-12)
    args = json.loads((work / "run" / "args.json").read_text())
    paths = dict(a.split("=", 1) for a in args["argv"][1:] if a.split("=", 1)[0] in ("files", "calib"))
    assert set(paths) == {"files", "calib"} and not any(c.isspace() for v in paths.values() for c in v)
    link = Path(paths["calib"]).parent.parent
    assert link.name == "work" and not link.exists() and not link.parent.exists()  # link and its folder removed
    assert r.meta["dso_paths_link"] == {"link": str(link), "to": str(work.absolute())}
    assert (work / "dataset" / "camera.txt").is_file() and (work / "dataset" / "images").is_dir()  # the data stays
    ds = up.write_dso_dataset(seq, tmp_path / "a b" / "dataset")
    with pytest.raises(InputError, match="stops at the first space"):
        up.dso_command(fake, ds)
