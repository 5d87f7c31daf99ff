"""bslam against Blender's Cycles on a scene exported by the mitsuba-blender add-on (issue 31).

Needs a Python with the ``bpy`` wheel and the add-on (``BSLAM_BPY_PYTHON``, ``BSLAM_MITSUBA_BLENDER``; see
``benchmarks/blender_cycles.py``): skipped without them. The scene (``benchmarks/blender_scene.py``): a sun lamp
(2 deg Angle), a Principled plane (roughness 0.2, metallic 0.5), a box with an image texture, a sky colour.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _bc():
    spec = importlib.util.spec_from_file_location("blender_cycles", ROOT / "benchmarks" / "blender_cycles.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


bc = _bc()
OK, WHY = bc.available()


@pytest.mark.slow
@pytest.mark.skipif(not OK, reason=WHY)
def test_addon_export_renders_as_cycles(tmp_path, mi):
    """With the add-on's errors corrected bslam's frame is Cycles' (MAD <= 3/255, the sun highlight's half-max
    area within 20 %); as written (roughness squared twice) it is not."""
    d = tmp_path / "scene"
    bc.make_scene(d, (160, 120), samples=128, max_bounces=1)
    cy = bc.cycles_frames(d)
    a_cy = bc.highlight_area(cy["linear"])
    fixed = bc.bslam_frames(d, spp=256, max_depth=3)
    m, a = bc.mad(fixed["rgb8"], cy["rgb8"]), bc.highlight_area(fixed["linear"])
    print(f"corrected: MAD {m:.2f}, highlight {a} px, Cycles {a_cy} px")
    assert m <= 3.0
    assert abs(a / a_cy - 1.0) <= 0.2
    raw = bc.bslam_frames(d, spp=64, max_depth=3, addon_fixes=False)
    m_raw, a_raw = bc.mad(raw["rgb8"], cy["rgb8"]), bc.highlight_area(raw["linear"])
    print(f"as written: MAD {m_raw:.2f}, highlight {a_raw} px")
    assert m_raw > 3 * m and a_raw < 0.5 * a_cy
