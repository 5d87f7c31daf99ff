"""render_sequence: layout, determinism (same PNG bytes), resume after interruption, settings mismatch."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.datasets.bslam_layout import Sequence
from bslam.effects.timing import SensorTiming, read_rolling_shutter_csv
from bslam.errors import ConfigError, RenderError
from bslam.trajectory import Trajectory

pytestmark = pytest.mark.mitsuba

CAM = Camera.from_fov(64, 48, 70.0, cx=31.0, cy=25.5)


@pytest.fixture(scope="module")
def scene():
    from bslam.backend import mitsuba

    mi = mitsuba()
    return mi.load_dict({
        "type": "scene", "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.6}},
        "wall": {"type": "rectangle",
                 "to_world": mi.ScalarTransform4f().translate([0, 6, 1.5]).rotate([1, 0, 0], 90).scale([8, 4, 1]),
                 "bsdf": {"type": "twosided", "b": {"type": "diffuse", "reflectance": {
                     "type": "checkerboard", "to_uv": mi.ScalarTransform4f().scale(10)}}}},
    })


def traj(n=5, fps=25.0):
    ts = np.arange(n) / fps
    T = np.stack([geo.make_pose(geo.look_at_cv([0, 0, 1.5], [0, 10, 1.5])[:3, :3] @
                                geo.rotation_about_axis([0, 1, 0], 0.0),
                                [0.5 * t, 0.3 * t, 1.5]) for t in ts])
    return Trajectory(ts, T, name="test")


def frame_bytes(seq_dir):
    return [p.read_bytes() for p in sorted((seq_dir / "frames").glob("*.png"))]


def test_layout_and_records(scene, tmp_path):
    from bslam.render import render_sequence

    tr = traj()
    seq = render_sequence(scene, tr, CAM, tmp_path / "s", spp=4, seed=1, progress=False)
    assert isinstance(seq, Sequence) and len(seq) == 5
    img = seq.load_frame(0)
    assert img.shape == (48, 64) and img.dtype == np.uint8 and 20 < img.mean() < 235 and img.std() > 10
    np.testing.assert_allclose(seq.ground_truth.T_world_cam, tr.T_world_cam, atol=1e-8)
    np.testing.assert_allclose(seq.exposure_ms, 10.0)
    assert seq.camera == CAM
    meta = json.loads((tmp_path / "s" / "meta.json").read_text())
    assert meta["status"] == "complete" and meta["settings"]["renderer"]["spp"] == 4
    rs = read_rolling_shutter_csv(tmp_path / "s" / "rolling_shutter.csv")
    np.testing.assert_allclose(rs["T_middle"], tr.T_world_cam, atol=1e-8)  # global shutter: all rows at t_k
    assert (tmp_path / "s" / "sensor_timing.json").exists()
    assert not (tmp_path / "s" / "pcalib.txt").exists()  # ideal photometric model: no calibration needed
    rgb = render_sequence(scene, tr, CAM, tmp_path / "rgb", spp=4, seed=1, gray=False, progress=False, frames=2)
    assert rgb.load_frame(1, gray=False).shape == (48, 64, 3) and len(rgb) == 2


def test_same_seed_same_bytes_other_seed_differs(scene, tmp_path):
    from bslam.render import render_sequence

    tm = SensorTiming(line_delay_us=100.0, motion_blur=True, time_samples=4)
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        render_sequence(scene, traj(3), CAM, tmp_path / name, spp=4, seed=seed, timing=tm, progress=False)
    a, b, c = (frame_bytes(tmp_path / x) for x in "abc")
    assert a == b
    assert a != c


class _Interrupting:
    """Wraps a Renderer; raises KeyboardInterrupt when asked for the frame after ``stop_after`` frames."""

    def __init__(self, renderer, stop_after):
        self.r = renderer
        self.stop_after = stop_after
        self.calls = 0

    def __getattr__(self, k):
        return getattr(self.r, k)

    def render_timed(self, *a, **kw):
        if self.calls >= self.stop_after:
            raise KeyboardInterrupt
        self.calls += 1
        return self.r.render_timed(*a, **kw)


@pytest.mark.parametrize("photometric", [None, {"exposure_mode": "agc", "agc_target": 90.0, "shot_noise": True}])
def test_resume_after_interruption_keeps_frames_and_bytes(scene, tmp_path, photometric):
    from bslam.render import Renderer, render_sequence

    tr = traj(6)
    ref = render_sequence(scene, tr, CAM, tmp_path / "ref", spp=4, seed=2, photometric=photometric, progress=False)
    if photometric:  # the AGC must actually move, so that resuming has state to restore
        assert np.ptp(ref.exposure_ms) > 0.5
    # times.txt carries the photometric exposure t * g of each frame (DSO has no separate gain)
    recs = [json.loads(p.read_text()) for p in sorted((ref.root / ".bslam_render").glob("*.json"))]
    np.testing.assert_allclose(ref.exposure_ms, [r["exposure_ms"] * r["gain"] for r in recs], rtol=1e-6)
    r = Renderer(scene, CAM, spp=4, seed=2)
    with pytest.raises(KeyboardInterrupt):
        render_sequence(scene, tr, CAM, tmp_path / "run", spp=4, seed=2, photometric=photometric, progress=False,
                        renderer=_Interrupting(r, 3))
    done = sorted((tmp_path / "run" / "frames").glob("*.png"))
    assert len(done) == 3
    with pytest.raises(Exception, match="missing"):
        Sequence.open(tmp_path / "run")
    stamps = {p.name: p.stat().st_mtime_ns for p in done}
    counting = _Interrupting(r, 99)
    render_sequence(scene, tr, CAM, tmp_path / "run", spp=4, seed=2, photometric=photometric, progress=False,
                    renderer=counting)
    assert counting.calls == 3                          # only the missing frames were rendered
    assert {p.name: p.stat().st_mtime_ns for p in done} == stamps   # existing frames untouched
    assert frame_bytes(tmp_path / "run") == frame_bytes(ref.root)   # identical to one uninterrupted run
    np.testing.assert_allclose(Sequence.open(tmp_path / "run").exposure_ms, ref.exposure_ms)


def test_times_txt_carries_exposure_times_gain(scene, tmp_path):
    from bslam.render import render_sequence

    # exposure pinned at its maximum, so the AGC must raise the gain to chase a bright target
    phot = {"exposure_mode": "agc", "agc_target": 250.0, "exposure_max_ms": 10.0}
    seq = render_sequence(scene, traj(4), CAM, tmp_path / "g", spp=1, seed=0, photometric=phot, progress=False)
    recs = [json.loads(p.read_text()) for p in sorted((seq.root / ".bslam_render").glob("*.json"))]
    gains = np.array([r["gain"] for r in recs])
    assert gains.max() > 1.01
    np.testing.assert_allclose(seq.exposure_ms, [r["exposure_ms"] * r["gain"] for r in recs], rtol=1e-6)
    timing = json.loads((seq.root / "sensor_timing.json").read_text())
    assert "exposure_ms" in json.dumps(timing)


def test_corrupt_frame_is_rerendered_and_settings_mismatch_raises(scene, tmp_path):
    from bslam.render import Renderer, render_sequence

    tr = traj(3)
    out = tmp_path / "s"
    render_sequence(scene, tr, CAM, out, spp=4, seed=5, progress=False)
    good = frame_bytes(out)
    (out / "frames" / "000001.png").write_bytes(good[1][:50])  # truncated PNG
    counting = _Interrupting(Renderer(scene, CAM, spp=4, seed=5), 99)
    render_sequence(scene, tr, CAM, out, spp=4, seed=5, progress=False, renderer=counting)
    assert counting.calls == 1 and frame_bytes(out) == good
    with pytest.raises(RenderError, match="spp"):
        render_sequence(scene, tr, CAM, out, spp=1, seed=5, progress=False)
    seq = render_sequence(scene, tr, CAM, out, spp=1, seed=5, progress=False, overwrite=True)
    assert json.loads((out / "meta.json").read_text())["settings"]["renderer"]["spp"] == 1 and len(seq) == 3
    with pytest.raises(ConfigError, match="exposure"):
        render_sequence(scene, tr, CAM, tmp_path / "x", timing=SensorTiming(exposure_ms=3.0), progress=False)


def test_a_folder_of_frames_without_meta_json_is_refused_and_one_with_it_continued(scene, tmp_path):
    from bslam.render import render_sequence

    tr = traj(2)
    foreign = tmp_path / "foreign"
    (foreign / "frames").mkdir(parents=True)
    (foreign / "times.txt").write_text("000000 0.0\n")
    with pytest.raises(RenderError, match="without bslam's meta.json"):
        render_sequence(scene, tr, CAM, foreign, spp=4, progress=False)
    # a header another chunk of the same render has begun (meta.json first, then frames/): continued
    ref = tmp_path / "ref"
    render_sequence(scene, tr, CAM, ref, spp=4, progress=False)
    begun = tmp_path / "begun"
    (begun / "frames").mkdir(parents=True)
    meta = json.loads((ref / "meta.json").read_text())
    (begun / "meta.json").write_text(json.dumps({**meta, "status": "incomplete"}))
    render_sequence(scene, tr, CAM, begun, spp=4, progress=False, frame_range=(1, 2))
    render_sequence(scene, tr, CAM, begun, spp=4, progress=False)
    assert frame_bytes(begun) == frame_bytes(ref)


def test_cli_render_xml_with_tum_and_effects(tmp_path):
    from bslam.cli import main
    from bslam.trajectory import write_tum

    xml = tmp_path / "wall.xml"
    xml.write_text("""<scene version="3.0.0">
<emitter type="constant"><rgb name="radiance" value="0.6"/></emitter>
<shape type="rectangle"><transform name="to_world"><scale x="8" y="4"/><rotate x="1" angle="90"/>
<translate x="0" y="6" z="1.5"/></transform>
<bsdf type="twosided"><bsdf type="diffuse"><texture type="checkerboard" name="reflectance">
<transform name="to_uv"><scale value="10"/></transform></texture></bsdf></bsdf></shape>
</scene>
""")
    write_tum(tmp_path / "t.tum", traj(4))
    out = tmp_path / "seq"
    rc = main(["render", str(xml), "--trajectory", str(tmp_path / "t.tum"), "--frames", "3", "--width", "48",
               "--height", "36", "--fov", "60", "--spp", "4", "--out", str(out), "--no-progress", "--up-axis", "z",
               "--rolling-shutter-line-delay-us", "80", "--motion-blur", "--time-samples", "4", "--exposure-ms", "5",
               "--agc", "--shot-noise"])
    assert rc == 0
    seq = Sequence.open(out)
    assert len(seq) == 3 and seq.camera.width == 48
    meta = json.loads((out / "meta.json").read_text())
    s = meta["settings"]
    assert s["timing"]["line_delay_us"] == 80.0 and s["timing"]["motion_blur"] is True
    assert s["photometric"]["exposure_mode"] == "agc" and s["photometric"]["shot_noise"] is True
    assert s["timing"]["exposure_ms"] == 5.0 and seq.exposure_ms[0] == 5.0
    assert (out / "pcalib.txt").exists()
    rs = read_rolling_shutter_csv(out / "rolling_shutter.csv")
    np.testing.assert_allclose(rs["t_last"] - rs["t_first"], 35 * 80e-6, atol=1e-9)
    assert main(["render", str(xml), "--trajectory", str(tmp_path / "t.tum"), "--frames", "3", "--width", "48",
                 "--height", "36", "--spp", "1", "--out", str(out), "--no-progress"]) == 2  # settings mismatch


def test_a_failed_frame_write_is_raised_and_the_run_resumes(scene, tmp_path, monkeypatch):
    """Frames are written on a writer thread while the next one renders: a write that fails (here frame 2's)
    is raised by render_sequence, the frames before it are complete (PNG and record), and rerunning renders
    what is missing to the bytes of an uninterrupted run."""
    import bslam.render.sequence as rs
    from bslam.render import render_sequence

    tr = traj(6)
    ref = render_sequence(scene, tr, CAM, tmp_path / "ref", spp=4, seed=2, progress=False)
    real = rs._write_frame

    def failing(png_path, png, record_path, record):
        if record["frame"] == 2:
            raise OSError("disk full (test)")
        real(png_path, png, record_path, record)

    monkeypatch.setattr(rs, "_write_frame", failing)
    with pytest.raises(OSError, match="disk full"):
        render_sequence(scene, tr, CAM, tmp_path / "run", spp=4, seed=2, progress=False)
    run = tmp_path / "run"
    assert sorted(p.name for p in (run / "frames").glob("*.png"))[:2] == ["000000.png", "000001.png"]
    assert not (run / "frames" / "000002.png").exists()
    assert sorted(p.name for p in (run / ".bslam_render").glob("0*.json"))[:2] == ["000000.json", "000001.json"]
    monkeypatch.setattr(rs, "_write_frame", real)
    render_sequence(scene, tr, CAM, run, spp=4, seed=2, progress=False)
    assert frame_bytes(run) == frame_bytes(ref.root)
