"""Cache keys from the stage table (issue 28): every input whose change changes a result changes its key.

Each test here fails on the code before the stage table (checked): keys then missed textures, sidecars,
response files, code, variants, array contents, frame bytes and ground truth.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import bslam
from bslam.experiment import experiment_from_dict, run
from bslam.experiment.runner import plan_stages

ROOT = Path(__file__).resolve().parents[1]

SYN = {  # no render: synthetic VO from the ground truth
    "name": "keys",
    "trajectory": {"source": "straight", "frames": 25, "fps": 25.0, "params": {"speed_mps": 2.0}},
    "vo": {"backend": "synthetic", "settings": {"scale": 0.5, "noise_pos_m": 0.01}},
    "gnss": {"sigma_h_m": 1.0, "sigma_v_m": 1.0},
    "fusion": {"cases": ["gps", "vo-velocity"], "monte_carlo_runs": 0, "sweep_periods": []},
    "logging": {"plots": False, "rerun": False},
}


def _changed(a: dict, b: dict) -> set:
    return {s for s in a if a[s] != b[s]}


# ----------------------------------------------------------------------------- lossless values

def test_two_long_arrays_differing_in_one_entry_get_different_keys(tmp_path):
    from bslam.digest import canonical, digest

    a = np.zeros(2000)
    b = a.copy()
    b[1000] = 1e-9
    assert str(a) == str(b)  # what json.dumps(default=str) hashed
    assert digest(a) != digest(b)
    assert digest(np.zeros(3, np.float32)) != digest(np.zeros(3, np.float64))
    assert digest(0.1) != digest(float(np.nextafter(0.1, 1.0))) and digest(1) != digest(1.0) != digest(True)
    with pytest.raises(TypeError, match="cannot hash"):
        canonical({"x": object()})
    # through a stage key: an array set on a config from Python
    c1, c2 = experiment_from_dict(SYN), experiment_from_dict(SYN)
    c1.fusion.params = {"weights": a}
    c2.fusion.params = {"weights": b}
    assert _changed(plan_stages(c1), plan_stages(c2)) == {"fusion", "evaluation"}


# ----------------------------------------------------------------------------- code

@pytest.fixture
def pkg_copy(tmp_path, monkeypatch):
    """A copy of the bslam sources that the code fingerprints read (the real tree stays untouched)."""
    import bslam.digest as dg

    dst = tmp_path / "src" / "bslam"
    shutil.copytree(Path(bslam.__file__).parent, dst, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(dg, "_PKG_ROOT", dst)
    return dst


def _touch_code(path: Path) -> None:
    path.write_text(path.read_text() + "\n# edited\n")


def test_editing_a_module_reruns_exactly_its_stage_and_dependants(tmp_path, pkg_copy):
    cfg = dict(SYN, output=str(tmp_path / "run"))
    r1 = run(cfg, verbose=False, progress=False)
    assert set(r1.stages.values()) == {"ran", "skipped"}
    _touch_code(pkg_copy / "gnss" / "simulate.py")
    r2 = run(cfg, verbose=False, progress=False)
    ran = {s for s, v in r2.stages.items() if v == "ran"}
    assert ran == {"gnss", "fusion", "evaluation"}, r2.stages
    assert r2.stages["trajectory"] == "reused" and r2.stages["vo"] == "reused"
    # the old outputs of gnss were moved aside, not deleted
    old = list((tmp_path / "run" / "superseded" / "gnss").glob("*/gnss/fixes.csv"))
    assert len(old) == 1


def test_code_of_each_stage_enters_only_its_key(pkg_copy):
    base = experiment_from_dict({**SYN, "vo": {"backend": "builtin"}, "scene": {"name": "city_straight"},
                                 "imu": {"enabled": True}})
    h0 = plan_stages(base)
    _touch_code(pkg_copy / "render" / "integrator.py")
    h1 = plan_stages(base)
    assert _changed(h0, h1) == {"render", "vo", "fusion", "evaluation"}  # logging is off, imu reads no frames
    _touch_code(pkg_copy / "dso" / "builtin" / "tracker.py")
    h2 = plan_stages(base)
    assert _changed(h1, h2) == {"vo", "fusion", "evaluation"}
    _touch_code(pkg_copy / "imu" / "simulate.py")
    h3 = plan_stages(base)
    assert _changed(h2, h3) == {"imu"}
    _touch_code(pkg_copy / "experiment" / "runner.py")  # the glue of every stage
    h4 = plan_stages(base)
    assert _changed(h3, h4) == {s for s in h4 if h4[s] != "none"}


@pytest.mark.parametrize("method_module", ["posegraph", "particle", "nonlinear", "paper_kf"])
def test_every_fusion_methods_code_enters_the_fusion_key(pkg_copy, method_module):
    # the method registry imports its modules by name (importlib), which the import scan does not follow: an
    # edit of the pose graph left the fusion key unchanged, and a study served the old pose-graph results
    base = experiment_from_dict(SYN)
    h0 = plan_stages(base)
    _touch_code(pkg_copy / "fusion" / f"{method_module}.py")
    h1 = plan_stages(base)
    assert _changed(h0, h1) == {"fusion", "evaluation"}


def test_the_stage_table_and_the_renderer_list_the_same_backends():
    from bslam.experiment.stage_table import STAGE_TABLE
    from bslam.render.sequence import RENDER_BACKENDS

    assert STAGE_TABLE["render"].backends == RENDER_BACKENDS and STAGE_TABLE["render"].variant


# ----------------------------------------------------------------------------- scene files

_XML = """<scene version="3.0.0">
  <default name="spp" value="4"/>
  <integrator type="path"><integer name="max_depth" value="2"/></integrator>
  <shape type="rectangle">
    <bsdf type="diffuse"><texture type="bitmap" name="reflectance"><string name="filename" value="tex/wall.png"/>
    </texture></bsdf>
  </shape>
  <emitter type="constant"/>
</scene>
"""


def _world(tmp_path) -> Path:
    from PIL import Image

    d = tmp_path / "world"
    (d / "tex").mkdir(parents=True)
    (d / "w.xml").write_text(_XML)
    Image.fromarray(np.full((4, 4, 3), 100, np.uint8)).save(d / "tex" / "wall.png")
    (d / "w.json").write_text(json.dumps({"format": "bslam-world", "up_axis": "z", "trajectory": {
        "kind": "straight", "start_xy": [0.0, 0.0], "heading_deg": 0.0, "length_m": 5.0, "height_m": 1.5,
        "speed_mps": 2.0}}))
    pcalib = " ".join(f"{255.0 * (i / 255) ** 1.1:.6f}" for i in range(256))
    (d / "pcalib.txt").write_text(pcalib + "\n")
    (d / "exp.toml").write_text(
        'name = "w"\n[scene]\nname = "w.xml"\n[trajectory]\nsource = "default"\nframes = 5\n'
        '[camera]\nwidth = 16\nheight = 12\n[vo]\nbackend = "builtin"\n'
        '[effects.photometric]\nresponse_file = "pcalib.txt"\n'
        '[fusion]\ncases = ["gps"]\nmonte_carlo_runs = 0\nsweep_periods = []\n[logging]\nplots = false\nrerun = false\n')
    return d


def test_texture_sidecar_and_response_file_contents_enter_exactly_their_stages(tmp_path, monkeypatch):
    from PIL import Image

    from bslam.experiment import load_experiment

    d = _world(tmp_path)
    monkeypatch.chdir(tmp_path)  # not the config's folder: response_file must not resolve against the CWD
    cfg = load_experiment(d / "exp.toml")
    h0 = plan_stages(cfg)
    Image.fromarray(np.full((4, 4, 3), 101, np.uint8)).save(d / "tex" / "wall.png")  # one grey level
    h1 = plan_stages(cfg)
    assert _changed(h0, h1) == {"render", "vo", "fusion", "evaluation"}
    meta = json.loads((d / "w.json").read_text())
    meta["trajectory"]["speed_mps"] = 2.5
    (d / "w.json").write_text(json.dumps(meta))
    h2 = plan_stages(cfg)
    assert _changed(h1, h2) == {"trajectory", "render", "vo", "gnss", "fusion", "evaluation"}
    lines = (d / "pcalib.txt").read_text().split()
    lines[128] = f"{float(lines[128]) + 0.5:.6f}"
    (d / "pcalib.txt").write_text(" ".join(lines) + "\n")
    h3 = plan_stages(cfg)
    assert _changed(h2, h3) == {"render", "vo", "fusion", "evaluation"}

    from bslam.experiment.runner import _Run

    r = _Run(cfg, tmp_path / "run", False, False, ())
    assert Path(r._render_kwargs()["photometric"]["response_file"]) == d / "pcalib.txt"


def test_keys_do_not_change_when_the_project_moves_with_textures_beside_the_world(tmp_path):
    """A world whose texture lives beside its XML's folder (as the shipped worlds share ``scenes/_textures``): a copy
    of the project elsewhere plans the same keys (the texture is named relative to the XML: ``../``), and
    editing the texture still changes the render key."""
    import shutil

    from PIL import Image

    from bslam.experiment import load_experiment

    d = _world(tmp_path / "a")
    shared = d.parent / "_textures"
    shared.mkdir()
    shutil.move(d / "tex" / "wall.png", shared / "wall.png")
    (d / "w.xml").write_text(_XML.replace('value="tex/wall.png"', 'value="../_textures/wall.png"'))
    shutil.copytree(tmp_path / "a", tmp_path / "b" / "moved")
    ha = plan_stages(load_experiment(d / "exp.toml"))
    hb = plan_stages(load_experiment(tmp_path / "b" / "moved" / "world" / "exp.toml"))
    assert ha == hb
    Image.fromarray(np.full((4, 4, 3), 101, np.uint8)).save(shared / "wall.png")
    assert _changed(ha, plan_stages(load_experiment(d / "exp.toml"))) == {"render", "vo", "fusion", "evaluation"}


# ----------------------------------------------------------------------------- datasets

def _tiny_sequence(root: Path) -> None:
    from PIL import Image

    from bslam.camera import Camera
    from bslam.datasets.bslam_layout import FRAMES_DIR, frame_name, write_sequence_header
    from bslam.trajectory import straight

    gt = straight(n_frames=3, fps=10.0)
    write_sequence_header(root, Camera.from_fov(16, 12, 60.0), gt, {"status": "complete"})
    (root / FRAMES_DIR).mkdir(exist_ok=True)
    for k in range(3):
        Image.fromarray(np.full((12, 16), 50 + k, np.uint8)).save(root / FRAMES_DIR / f"{frame_name(k)}.png")


def test_sequence_fingerprint_reads_frame_bytes_and_the_ground_truth(tmp_path):
    from PIL import Image

    from bslam.datasets.bslam_layout import FRAMES_DIR, Sequence, frame_name
    from bslam.dso.run import sequence_fingerprint

    root = tmp_path / "seq"
    _tiny_sequence(root)
    f0 = sequence_fingerprint(Sequence.open(root))
    png = root / FRAMES_DIR / f"{frame_name(1)}.png"
    st = png.stat()
    Image.fromarray(np.full((12, 16), 60, np.uint8)).save(png)  # same size, same time stamp, other pixels
    os.utime(png, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert png.stat().st_size == st.st_size
    f1 = sequence_fingerprint(Sequence.open(root))
    assert f1 != f0
    gt = (root / "ground_truth.tum").read_text().splitlines()
    row = gt[-1].split()
    row[1] = f"{float(row[1]) + 0.001:.6f}"
    gt[-1] = " ".join(row)
    (root / "ground_truth.tum").write_text("\n".join(gt) + "\n")
    assert sequence_fingerprint(Sequence.open(root)) != f1


def test_evaluation_and_logging_keys_hold_the_run_name():
    a = plan_stages(experiment_from_dict({**SYN, "logging": {"plots": False, "rerun": True}}))
    b = plan_stages(experiment_from_dict({**SYN, "name": "other", "logging": {"plots": False, "rerun": True}}))
    assert _changed(a, b) == {"evaluation", "logging"}


# ----------------------------------------------------------------------------- bake

_BAKE_SCRIPT = r"""
import json, sys
from pathlib import Path
import numpy as np
from PIL import Image
from bslam.backend import mitsuba
from bslam.render import bake
from bslam.render.bake import BakeSettings, bake_key
mi = mitsuba()
tex = Path(sys.argv[1])
def scene():
    return mi.load_dict({"type": "scene", "s": {"type": "cube", "bsdf": {"type": "diffuse",
        "reflectance": {"type": "bitmap", "filename": str(tex)}}}, "e": {"type": "constant"}})
img = np.full((4, 4, 3), 90, np.uint8)
img[:, 2:] = 110
Image.fromarray(img).save(tex)
k1 = bake_key(scene(), 3, BakeSettings())
Image.fromarray(img[:, ::-1].copy()).save(tex)  # the same pixels mirrored: same size, mean and description
k2 = bake_key(scene(), 3, BakeSettings())
ctx = bake.bake_context()
bake.bake_context = lambda: {**ctx, "variant": "cuda_ad_rgb"}  # everything else equal
k3 = bake_key(scene(), 3, BakeSettings())
print(json.dumps({"variant": mi.variant(), "k1": k1, "k2": k2, "k_other_variant": k3}))
"""


def test_bake_key_differs_across_variants_and_reads_a_raw_scenes_textures(tmp_path):
    out = {}
    for v in ("scalar_rgb", "llvm_ad_rgb"):
        env = {**os.environ, "BSLAM_VARIANT": v, "PYTHONPATH": str(ROOT)}
        p = subprocess.run([sys.executable, "-c", _BAKE_SCRIPT, str(tmp_path / f"t_{v}.png")], env=env,
                           capture_output=True, text=True, timeout=300)
        if p.returncode != 0 and v == "llvm_ad_rgb" and "libLLVM" in p.stderr:
            pytest.skip("no libLLVM >= 16 here")
        assert p.returncode == 0, p.stderr[-2000:]
        out[v] = json.loads(p.stdout.strip().splitlines()[-1])
        assert out[v]["variant"] == v
        assert out[v]["k1"] != out[v]["k2"]  # a raw mi.Scene (no files): its texture's pixels are in the key
        assert out[v]["k2"] != out[v]["k_other_variant"]  # llvm and cuda bakes are separate entries
    assert out["scalar_rgb"]["k2"] != out["llvm_ad_rgb"]["k2"]


# ----------------------------------------------------------------------------- VO resume

def test_run_vo_does_not_resume_a_result_of_other_backend_code(tmp_path, monkeypatch):
    from bslam.datasets.bslam_layout import Sequence
    from bslam.dso import interface
    from bslam.dso.run import run_vo

    root = tmp_path / "seq"
    _tiny_sequence(root)
    mod = tmp_path / "myvo_mod.py"
    mod.write_text("from bslam.dso.interface import VOResult\nimport numpy as np\nCALLS = []\n"
                   "def myvo(seq):\n    CALLS.append(1)\n    n = len(seq)\n"
                   "    return VOResult(t_s=seq.t_s, T_vo_cam=np.tile(np.eye(4), (n, 1, 1)), "
                   "status=np.zeros(n, np.int8), is_keyframe=np.zeros(n, bool))\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import myvo_mod

    monkeypatch.setitem(interface._BACKENDS, "myvo", myvo_mod.myvo)
    out = tmp_path / "vo.tum"
    run_vo(Sequence.open(root), backend="myvo", out=out)
    run_vo(Sequence.open(root), backend="myvo", out=out)
    assert len(myvo_mod.CALLS) == 1  # resumed
    mod.write_text(mod.read_text() + "# a changed backend\n")
    run_vo(Sequence.open(root), backend="myvo", out=out)
    assert len(myvo_mod.CALLS) == 2


# ----------------------------------------------------------------------------- render folders

def test_a_render_folder_refuses_to_resume_after_a_texture_or_code_change(tmp_path, monkeypatch):
    from PIL import Image

    import bslam.render.sequence as rs
    from bslam.camera import Camera
    from bslam.errors import RenderError
    from bslam.render import render_sequence
    from bslam.scenes import load_scene

    d = _world(tmp_path)
    cam = Camera.from_fov(8, 6, 60.0)

    def render():
        sc = load_scene(d / "w.xml")
        render_sequence(sc, sc.default_trajectory()[:1], cam, tmp_path / "seq", spp=4, max_depth=2, progress=False)

    render()
    render()  # same inputs: resumes (nothing to do)
    Image.fromarray(np.full((4, 4, 3), 101, np.uint8)).save(d / "tex" / "wall.png")
    with pytest.raises(RenderError, match=r"other settings \(differ: .*scene\.files_sha256"):
        render()
    Image.fromarray(np.full((4, 4, 3), 100, np.uint8)).save(d / "tex" / "wall.png")
    render()  # the texture's old bytes: the folder's settings again
    info = rs._code_info()
    monkeypatch.setattr(rs, "_code_info", lambda: {**info, "code": "0" * 64})  # as after an edit of the renderer
    with pytest.raises(RenderError, match=r"other settings \(differ: code"):
        render()


def test_a_study_worker_that_computes_other_keys_than_the_planner_refuses(tmp_path):
    from bslam.errors import BslamError
    from bslam.study.tasks import stage_task

    data = {**SYN, "output": str(tmp_path / "run")}
    cfg = experiment_from_dict(data)
    expect = plan_stages(cfg)
    out = stage_task(data, "t.toml (v000)", str(tmp_path), str(tmp_path / "store"), "gnss", expect=expect)
    assert out["stages"]["gnss"] == "ran"
    other = {**expect, "vo": "0" * 64}  # as planned by other code (another node's bslam, another variant)
    with pytest.raises(BslamError, match=r"other keys than the study's planner for stage\(s\) vo"):
        stage_task(data, "t.toml (v000)", str(tmp_path), str(tmp_path / "store"), None, expect=other)
