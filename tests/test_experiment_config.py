"""Experiment TOML: dataclass structure, errors naming the key and the file, round trip of the resolved config."""

import tomllib

import pytest

from bslam.errors import ConfigError
from bslam.experiment import experiment_to_dict, load_experiment
from bslam.experiment.config import ExperimentConfig, to_toml


def _write(tmp_path, text, name="exp.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_defaults_and_values(tmp_path):
    p = _write(tmp_path, """
name = "t1"
seed = 7
[camera]
width = 160
height = 120
[gnss]
sigma_h_m = 2.5
period_frames = 5
[fusion]
cases = ["case1", "vo-velocity"]
sweep_case = "case4"
monte_carlo_runs = 3
params = {sigma_gps_m = 2.5}
""")
    cfg = load_experiment(p)
    assert isinstance(cfg, ExperimentConfig)
    assert cfg.seed == 7 and cfg.camera.width == 160 and cfg.camera.camera().width == 160
    assert cfg.gnss.model == {"sigma_h_m": 2.5, "period_frames": 5}
    assert cfg.trajectory.frames == 250 and cfg.scene.name == "city_loop"  # defaults
    assert cfg.run_dir.as_posix() == "runs/t1"
    assert cfg.resolve_input("traj.tum") == tmp_path / "traj.tum"  # inputs relative to the TOML file


@pytest.mark.parametrize("text, where", [
    ("nmae = 'x'", "unknown key 'nmae' (did you mean 'name'?)"),
    ("[camera]\nwidht = 100", "unknown key 'camera.widht' (did you mean 'width'?)"),
    ("[camera]\nwidth = 'wide'", "camera.width: must be an integer"),
    ("[camera]\nwidth = 4", "camera.width: must be between 8 and 16384"),
    ("[render]\nspp = 0", "render.spp: must be in [1, 65536]"),
    ("[trajectory]\nsource = 'spiral'", "trajectory.source: must be"),
    ("[trajectory]\nsource = 'file'", "trajectory.file: is required"),
    ("[vo]\nbackend = 'file'", "vo.file: is required"),
    ("[logging]\nplots = 'yes'", "logging.plots: must be true or false"),
    ("[evaluation]\nvo_align = 'affine'", "evaluation.vo_align: must be one of"),
    ("[gnss]\nsigma_hm = 1.0", "[gnss]: GnssConfig: unknown key(s) ['sigma_hm']"),
    ("[gnss]\nsigma_h_m = -1.0", "[gnss]: GnssConfig.sigma_h_m must be a finite number >= 0"),
    ("[fusion]\ncases = ['case9']", "unknown fusion case 'case9'"),
    ("[fusion]\nsweep_case = 'gps'\ncases = ['vo-velocity']", "sweep_case 'gps' is not among the cases"),
    ("[fusion]\nparams = {sigma_gsp_m = 1.0}", "paper_kf: unknown parameter(s) ['sigma_gsp_m']"),
    ("[fusion]\nmonte_carlo_runs = -1", "fusion.monte_carlo_runs: must be >= 0"),
    ("[[fusion.custom]]\nname = 'mine'\nvo = 'teleport'", "custom[0] ('mine')"),
    ("scene = 3", "scene: must be a table"),
    ("[render]\nmax_depth = 9", "render.max_depth: must be in [1, 8]"),
    ("name = 'a' \n name = 'b'", "not valid TOML"),
])
def test_errors_name_key_and_file(tmp_path, text, where):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        load_experiment(p)
    msg = str(ei.value)
    assert str(p) in msg, msg
    assert where in msg, msg


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_experiment(tmp_path / "nope.toml")


def test_resolved_config_round_trip(tmp_path):
    p = _write(tmp_path, """
name = "rt"
description = "quotes \\" and unicode µ"
[trajectory]
source = "loop"
params = {waypoints_xy = [[0, 0], [10, 0], [10, 10]], corner_radius_m = 2.0}
[gnss]
sigma_h_m = 0.5
outages = [[1.0, 2.0]]
[[fusion.custom]]
name = "mine"
vo = "velocity"
gps_period_frames = 10
params = {sigma_vo = 2.0}
""")
    cfg = load_experiment(p)
    d = experiment_to_dict(cfg)
    text = to_toml(d, header="resolved")
    d2 = tomllib.loads(text)
    assert d2 == d
    assert d["fusion"]["custom"][0]["params"] == {"sigma_vo": 2.0}


def test_shipped_experiments_load():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    files = sorted((root / "experiments").glob("*.toml"))
    assert len(files) >= 3
    for f in files:
        cfg = load_experiment(f)
        assert cfg.name == f.stem
    # the packaged demo is the same experiment as experiments/demo.toml
    assert (root / "bslam" / "experiment" / "demo.toml").read_text() == (root / "experiments" / "demo.toml").read_text()
    from bslam.experiment.cases import resolve_cases

    rc = load_experiment(root / "experiments" / "receiver_errors.toml")
    cases = {c.name: c for c in resolve_cases(rc.fusion)}
    assert cases["gps"].initialized and not cases["vo-velocity-gps10"].initialized
    assert cases["vo-velocity-gps10"].gps_period_frames == 10


def test_render_denoise_settings_reach_the_renderer_and_bad_ones_are_named(tmp_path):
    """``[render] denoise_settings`` (issue 29: upstream DSO's fast frames) becomes the renderer's DenoiseSettings;
    an unknown key, a value out of range or settings without ``denoise = true`` fail naming the key and the file."""
    from bslam.experiment.steps.render import render_kwargs
    from bslam.render.denoise import UPSTREAM_DSO_DENOISE, DenoiseSettings

    p = _write(tmp_path, """
[render]
spp = 4
denoise = true
denoise_settings = {lowpass_sigma_px = 0.0, noise_spp = 64}
""")
    cfg = load_experiment(p)
    kw = render_kwargs(cfg, None, lambda: (None, None))
    assert isinstance(kw["denoise"], DenoiseSettings) and kw["denoise"] == UPSTREAM_DSO_DENOISE
    plain = load_experiment(_write(tmp_path, "[render]\ndenoise = true\n", "plain.toml"))
    assert render_kwargs(plain, None, lambda: (None, None))["denoise"] is True
    for body, what in (("denoise = true\ndenoise_settings = {noise_sp = 64}", "unknown key"),
                       ("denoise = true\ndenoise_settings = {noise_spp = -1}", "noise_spp must be"),
                       ("denoise_settings = {noise_spp = 64}", "only used with denoise = true")):
        q = _write(tmp_path, f"[render]\n{body}\n", "bad.toml")
        with pytest.raises(ConfigError) as e:
            load_experiment(q)
        assert "render.denoise_settings" in str(e.value) and what in str(e.value) and "bad.toml" in str(e.value)
    # the [render] bake table goes through the same check
    for body, what in (("bake = {spp = 32}", 'only used with lighting = "baked"'),
                       ('lighting = "baked"\nbake = {levels = 3}', "unknown key")):
        with pytest.raises(ConfigError) as e:
            load_experiment(_write(tmp_path, f"[render]\n{body}\n", "bad.toml"))
        assert "render.bake" in str(e.value) and what in str(e.value), str(e.value)
