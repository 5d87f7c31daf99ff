"""The named steps of render_sequence (bslam.render.sequence, bslam.render.resume) and of the bslam_path integrator
(bslam.render.integrator), each alone: argument checks name the field, the resume decisions, chunk planning,
the integrator's property checks and its trace-time plan of a scene's BSDFs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.effects.timing import SensorTiming
from bslam.errors import ConfigError, InputError, RenderError
from bslam.render.resume import (
    STATE_DIR,
    chunk_range,
    diff_keys,
    folder_action,
    plan_frames,
    prepare_folder,
    state_to_load,
)
from bslam.trajectory import Trajectory

CAM = Camera.from_fov(32, 24, 70.0)


def _traj(n=6):
    ts = np.arange(n) / 25.0
    T = np.stack([geo.make_pose(np.eye(3), [0.1 * t, 0.0, 1.5]) for t in ts])
    return Trajectory(ts, T, name="t")


# ------------------------------------------------------------------ argument checks (no file read or written)

@pytest.mark.parametrize("kw, exc, field", [
    (dict(trajectory="poses.tum"), InputError, "trajectory must be a Trajectory"),
    (dict(camera=(32, 24)), InputError, "camera must be a Camera"),
    (dict(frames=0), InputError, "frames must be a positive integer"),
    (dict(frames=True), InputError, "frames must be a positive integer"),
    (dict(frames=2.0), InputError, "frames must be a positive integer"),
    (dict(frames=7), InputError, "frames=7 but the trajectory has 6 poses"),
    (dict(seed=-1), InputError, "seed must be an integer >= 0"),
    (dict(seed=True), InputError, "seed must be an integer >= 0"),
    (dict(photometric="srgb"), InputError, "photometric must be PhotometricSettings or a dict"),
    (dict(timing={"line_delay_us": 10}), InputError, "timing must be a SensorTiming"),
    (dict(timing=SensorTiming(exposure_ms=5.0)), ConfigError, "timing.exposure_ms = 5.0 but photometric.exposure_ms"),
    (dict(outputs=("depth", "albedo")), ConfigError, "unknown outputs ['albedo']"),
    (dict(T_cam0_cam1=np.eye(3)), InputError, "T_cam0_cam1"),
    (dict(frame_range=(4, 4)), InputError, "frame_range must satisfy 0 <= start < stop <= 6"),
    (dict(frame_range=(0, 7)), InputError, "frame_range must satisfy 0 <= start < stop <= 6"),
    (dict(frames=3, frame_range=(2, 4)), InputError, "frame_range must satisfy 0 <= start < stop <= 3"),
    (dict(frame_range=5), InputError, "frame_range must be (start, stop)"),
])
def test_check_args_names_the_field(kw, exc, field):
    from bslam.render.sequence import _check_args

    args = dict(trajectory=_traj(), camera=CAM)
    args.update(kw)
    with pytest.raises(exc) as e:
        _check_args(args.pop("trajectory"), args.pop("camera"), **args)
    assert field in str(e.value)


def test_check_args_defaults_and_chunk():
    from bslam.effects.photometric import PhotometricSettings
    from bslam.render.sequence import _check_args

    a = _check_args(_traj(), CAM)
    assert (a.n, a.n_total, a.chunk, a.outputs, a.T_cam0_cam1) == (6, 6, None, (), None)
    assert a.photometric == PhotometricSettings() and a.timing == SensorTiming(exposure_ms=a.photometric.exposure_ms)
    b = _check_args(_traj(), CAM, frames=np.int64(4), photometric={"exposure_ms": 5.0},
                    outputs=["flow", "depth", "flow"], T_cam0_cam1=geo.make_pose(np.eye(3), [0.1, 0, 0]), frame_range=(1, 3))
    assert (b.n, b.chunk, b.outputs, b.photometric.exposure_ms, b.timing.exposure_ms) == (4, range(1, 3),
                                                                                          ("depth", "flow"), 5.0, 5.0)
    assert b.T_cam0_cam1.shape == (4, 4)


def test_bad_frame_range_raises_before_any_work(tmp_path):
    """A bad frame_range is found with the other arguments: nothing is loaded (no scene here at all) and the folder
    is not made (before, the header was written first and the check came after)."""
    from bslam.render import render_sequence

    out = tmp_path / "seq"
    with pytest.raises(InputError, match="frame_range"):
        render_sequence(None, _traj(), CAM, out, frame_range=(3, 2), progress=False)
    assert not out.exists()


# ------------------------------------------------------------------ resume decisions

SETTINGS = {"seed": 0, "renderer": {"spp": 4, "sampler": "ldsampler"}, "gray": True}


def _act(**kw):
    args = dict(foreign=False, meta_exists=True, old_meta={"settings_hash": "a", "settings": SETTINGS},
                settings=SETTINGS, shash="a", overwrite=False)
    args.update(kw)
    return folder_action("out", **args)


def test_folder_action():
    assert _act(meta_exists=False, old_meta=None) == "new"
    assert _act() == "resume"
    assert _act(shash="b", overwrite=True) == "replace"
    other = {"seed": 1, "renderer": {"spp": 8, "sampler": "ldsampler"}, "gray": True}
    with pytest.raises(RenderError, match=r"out: rendered with other settings \(differ: renderer.spp, seed\)"):
        _act(shash="b", settings=other)
    with pytest.raises(RenderError, match=r"differ: meta.json"):  # unreadable meta.json
        _act(old_meta=None)
    with pytest.raises(RenderError, match="holds a sequence without bslam's meta.json"):
        _act(foreign=True, meta_exists=False, old_meta=None)


def test_diff_keys():
    assert diff_keys({"a": 1, "b": {"c": [1, 2], "d": 0.1}}, {"a": 1, "b": {"c": [1, 3], "e": 0}}) == \
        ["b.c", "b.d", "b.e"]
    assert diff_keys(1.0, 1.0) == [] and diff_keys(1, 2) == ["(value)"]


def test_prepare_folder(tmp_path):
    from bslam.datasets.bslam_layout import CAM1_DIR, FRAMES_DIR

    out = tmp_path / "seq"
    (out / FRAMES_DIR).mkdir(parents=True)
    (out / "times.txt").write_text("0 0.0 10\n")
    with pytest.raises(RenderError, match="without bslam's meta.json"):
        prepare_folder(out, SETTINGS, "a", overwrite=False)
    (out / "meta.json").write_text(json.dumps({"settings_hash": "a", "settings": SETTINGS}))
    (out / FRAMES_DIR / "000000.png").write_bytes(b"png")
    (out / STATE_DIR).mkdir()
    (out / STATE_DIR / "000000.json").write_text("{}")
    (out / CAM1_DIR).mkdir()
    assert prepare_folder(out, SETTINGS, "a", overwrite=False) == "resume"
    assert (out / FRAMES_DIR / "000000.png").exists()
    with pytest.raises(RenderError, match="rendered with other settings"):
        prepare_folder(out, SETTINGS, "b", overwrite=False)
    assert prepare_folder(out, SETTINGS, "b", overwrite=True) == "replace"
    assert not (out / FRAMES_DIR / "000000.png").exists() and not (out / STATE_DIR / "000000.json").exists()
    assert not (out / CAM1_DIR).exists() and (out / "times.txt").exists()


def test_chunk_range():
    assert chunk_range(None, 5) is None
    assert chunk_range((0, 5), 5) == range(0, 5) and chunk_range([np.int64(2), 3.0], 5) == range(2, 3)
    for bad in ((-1, 2), (2, 2), (3, 6), ("a", 2)):
        with pytest.raises(InputError, match="frame_range"):
            chunk_range(bad, 5)


def test_plan_frames():
    done = [True, False, True, False, False, True]
    assert plan_frames(done, None, agc=False) == [1, 3, 4]
    assert plan_frames(done, None, agc=True) == [1, 3, 4]  # a whole render renders in order
    assert plan_frames(done, range(3, 6), agc=False) == [3, 4]
    assert plan_frames(done, range(2, 4), agc=True) == [3]  # frame 2 done: 3 continues its auto exposure
    assert plan_frames(done, range(0, 2), agc=True) == [1]
    assert plan_frames([True] * 4, range(1, 3), agc=True) == []
    with pytest.raises(RenderError, match="seq: frame 3 is not rendered yet; with exposure_mode = 'agc' a chunk "
                                          "starting at frame 4"):
        plan_frames(done, range(4, 6), agc=True, where="seq")
    assert plan_frames(done, range(4, 6), agc=False) == [4]  # exposures are pure in k: any order


def test_state_to_load():
    assert not state_to_load(0, -1, agc=True, prev_done=False)  # the fresh pipeline is frame 0's
    assert not state_to_load(3, 2, agc=True, prev_done=True)  # it just rendered frame 2
    assert state_to_load(3, -1, agc=False, prev_done=True)  # resumed after frame 2: its recorded state
    assert state_to_load(3, 0, agc=False, prev_done=True)  # a gap of done frames
    assert not state_to_load(3, -1, agc=False, prev_done=False)  # nothing recorded, exposures pure in k
    assert state_to_load(3, -1, agc=True, prev_done=True)


# ------------------------------------------------------------------ the integrator's steps

def test_path_settings_from_props():
    from bslam.render.integrator import SUN_RADIUS_DEG, PathSettings, integrator_dict

    d = PathSettings.from_props({})
    assert d == PathSettings() and d.max_depth == 3 and d.sun_radius_deg == SUN_RADIUS_DEG and d.lighting == "path"
    assert d.describe() == "BslamPath[max_depth=3, aovs=False, lighting=path]"
    assert d.cos_disc == math.cos(math.radians(1.0))
    assert d.inv_disc_omega == 1.0 / (2.0 * math.pi * (1.0 - math.cos(math.radians(1.0))))
    s = PathSettings.from_props(integrator_dict(5, aovs=True, hide_emitters=True, lighting="baked", sun_radius_deg=2.0))
    assert (s.max_depth, s.aovs, s.hide_emitters, s.lighting, s.sun_radius_deg, s.sun_disc, s.bake_white) == \
        (5, True, True, "baked", 2.0, True, False)
    for key, value in (("max_depth", 0), ("max_depth", 9), ("texture_footprint_px", 16.5),
                       ("texture_footprint_px", -1.0), ("sun_radius_deg", 0.0), ("sun_radius_deg", 10.0),
                       ("lighting", "bidir")):
        with pytest.raises(ValueError, match=f"bslam_path: {key} must be"):
            PathSettings.from_props({key: value})


@pytest.mark.mitsuba
def test_baked_plan(mi):
    """The trace-time plan of baked lighting: which glossy BSDFs a scene has and how each is traced."""
    from bslam.render.lobes import baked_plan
    from tests.test_render_bake import _glossy_scene

    principled = {"type": "principled", "base_color": {"type": "rgb", "value": [0.5, 0.4, 0.3]}, "roughness": 0.5}
    cases = [(None, (True, 0, 1, False)),  # rough plastic: its lobes selectable
             (principled, (True, 1, 0, False)),  # uniform principled: split
             (dict(principled, roughness={"type": "checkerboard"}), (True, 0, 0, True)),  # textured: all lobes
             ({"type": "diffuse"}, (False, 0, 0, False))]
    for bsdf, want in cases:
        p = baked_plan(mi, _glossy_scene(mi, 0.3, bsdf=bsdf))
        assert (p.any_glossy, len(p.splits), p.n_sel, p.any_mixed) == want, bsdf
