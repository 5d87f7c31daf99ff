"""benchmarks/rs_cost.py: every size and name is checked before a scene loads."""


import pytest

from tests._scripts import load_script


@pytest.fixture(scope="module")
def rc():
    return load_script("benchmarks/rs_cost.py", "bench_rs_cost")


@pytest.mark.parametrize("argv, msg", [(["--rounds", "0"], "--rounds and --frames must be >= 1"),
                                       (["--frames", "-2"], "--rounds and --frames must be >= 1"),
                                       (["nowhere"], "unknown sequence 'nowhere'"),
                                       (["--settings", "16spp,32spp"], "unknown setting(s) ['32spp']"),
                                       (["--settings", ","], "unknown setting(s) []")])
def test_bad_arguments_are_refused_first(rc, argv, msg, capsys, monkeypatch):
    import bslam.scenes

    monkeypatch.setattr(bslam.scenes, "load_scene", lambda *a, **k: pytest.fail("loaded a scene"))
    with pytest.raises(SystemExit):
        rc.main(argv)
    assert msg in capsys.readouterr().err
