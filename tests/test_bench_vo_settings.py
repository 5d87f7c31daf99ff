"""benchmarks/vo.py's render-settings table (issue 21): which lanes and settings ``--settings-sequence`` takes."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def vo():
    spec = importlib.util.spec_from_file_location("bench_vo", ROOT / "benchmarks" / "vo.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_lanes_are_issue_21s_sequences(vo):
    assert vo.RENDER_SETTINGS_LANES == {"right": (5.0, -2.0), "centre": (5.0, 0.0)}
    assert set(vo._render_settings()) == {"16spp", "4spp+dn-nolp", "4spp+dn"}


def test_settings_sequence_lane_prefix(vo):
    got = vo._parse_settings_sequences(["16spp=/a", "centre:4spp+dn=/b=c", "right:4spp+dn-nolp=/d"])
    assert got == {("right", "16spp"): "/a", ("centre", "4spp+dn"): "/b=c", ("right", "4spp+dn-nolp"): "/d"}


@pytest.mark.parametrize("bad", ["left:16spp=/a", "centre:8spp=/a", "16spp"])
def test_settings_sequence_rejects_unknown(vo, bad):
    with pytest.raises(SystemExit, match="settings-sequence"):
        vo._parse_settings_sequences([bad])
