"""bslam against Blender's Cycles on a scene exported by the mitsuba-blender add-on (issue 31).

Needs a Python with the ``bpy`` wheel and the add-on (``BSLAM_BPY_PYTHON``, ``BSLAM_MITSUBA_BLENDER``; see
``benchmarks/blender_cycles.py``): skipped without them. The scene (``benchmarks/blender_scene.py``): a sun lamp
(2 deg Angle), a Principled plane (roughness 0.2, metallic 0.5), a box with an image texture, a sky colour; and
(:data:`PLANE_CASES`) the plane alone with other Principled settings.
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


def test_street_spec_places_a_shipped_world_for_blender(tmp_path):
    """The exported street's Blender side (no bpy needed): every textured mesh of the world, its sun's direction and
    irradiance, and the camera of the world's middle pose with Blender's axes (looks down its -Z)."""
    import json

    import numpy as np

    from bslam.scenes import load_scene

    spec = bc.street_spec("city_straight", 320, 240, tmp_path / "street.json")
    assert json.loads((tmp_path / "street.json").read_text()) == spec
    assert len(spec["meshes"]) == 7
    for m in spec["meshes"]:
        assert Path(m["ply"]).is_file() and Path(m["texture"]).is_file()
        assert Path(m["ply"]).stem == Path(m["texture"]).stem
    h = load_scene("city_straight")
    assert np.allclose(spec["sun"]["towards"], h.sun.direction_world)
    assert spec["sun"]["strength"] == 4.0 and np.allclose(spec["sun"]["color"], [1.0, 0.96, 0.9])
    tr = h.default_trajectory(25.0)
    T = tr.T_world_cam[len(tr) // 2]
    R = np.array(spec["camera"]["R_world_cam_blender"])
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(-R[:, 2], T[:3, 2]) and np.allclose(-R[:, 1], T[:3, 1])  # -Z forward, +Y up = -y_cv
    assert np.allclose(spec["camera"]["location"], T[:3, 3])
    assert abs(spec["camera"]["fov_x_deg"] - 70.0) < 1e-9


def test_srgb8_is_blenders_standard_view_transform():
    import numpy as np

    x = np.array([[[0.0, 0.0031308, 0.5]], [[1.0, 2.0, -1.0]]])
    y = bc.srgb8(x)
    assert np.allclose(y[0, 0], [0.0, 255 * 12.92 * 0.0031308, 255 * (1.055 * 0.5 ** (1 / 2.4) - 0.055)])
    assert np.allclose(y[1, 0], [255.0, 255.0, 0.0])
    assert bc.rmse8(x, x) == 0.0


#: Principled plane cases against Cycles (issue 31, the sun scene without the box; ``blender_scene.build``'s
#: ``plane``): (name, plane, MAD bound [grey levels], mean-ratio bound on the plane half). Measured at 160x120,
#: Cycles 128 samples, bslam 256 spp, MAD 0.3-0.5 and means within 1.2 % over 36 cases; a rough metal (Roughness
#: 0.9) was MAD 4.0 and 9.5 % too bright before the multiple-scattering factor's k (bslam.scenes.principled); a metal
#: with a Specular Tint colour (kept as Mitsuba's principled before the F82 tint) MAD 7.7 and 31 % too bright, a
#: tinted dielectric MAD 2.5.
PLANE_CASES = [
    ("metal_r0.9", {"metallic": 1.0, "roughness": 0.9, "box": False}, 1.5, 0.025),
    ("half_metal_r0.9", {"metallic": 0.5, "roughness": 0.9, "box": False}, 1.5, 0.025),
    ("dielectric_r0.05_level1", {"metallic": 0.0, "roughness": 0.05, "specular_ior_level": 1.0, "box": False},
     1.5, 0.025),
    ("gold_r0.3", {"metallic": 1.0, "roughness": 0.3, "base_color": [1.0, 0.766, 0.336], "box": False}, 1.5, 0.025),
    ("roughness_texture_metal", {"metallic": 1.0, "roughness_stripes": [0.1, 0.4, 0.7, 1.0], "box": False},
     1.5, 0.025),
    ("tinted_metal_grazing", {"metallic": 1.0, "roughness": 0.3, "base_color": [0.9, 0.9, 0.9], "box": False,
                              "inputs": {"Specular Tint": [0.6, 0.3, 0.2]},
                              "camera": {"location": [0.3, -5.0, 0.12], "target": [0.0, 3.0, 0.0]}}, 1.5, 0.025),
    ("tinted_half_metal_level1", {"metallic": 0.5, "roughness": 0.4, "specular_ior_level": 1.0,
                                  "base_color": [0.8, 0.5, 0.3], "box": False,
                                  "inputs": {"Specular Tint": [0.3, 0.6, 1.0]}}, 1.5, 0.025),
    ("grazing_r0.6", {"metallic": 0.5, "roughness": 0.6, "box": False,
                      "camera": {"location": [0.3, -5.0, 0.12], "target": [0.0, 3.0, 0.0]}}, 1.5, 0.025),
]


@pytest.mark.slow
@pytest.mark.skipif(not OK, reason=WHY)
@pytest.mark.parametrize("name, plane, mad_max, mean_tol", PLANE_CASES, ids=[c[0] for c in PLANE_CASES])
def test_principled_plane_renders_as_cycles(tmp_path, mi, name, plane, mad_max, mean_tol):
    """Blender's Principled beyond its default material (metallic, roughness, Specular IOR Level, a tinted metal, a
    roughness texture, a grazing view): bslam's frame within ``mad_max`` grey levels of Cycles', its plane's mean
    within ``mean_tol``, the sun highlight's half-max area within 10 %."""
    import numpy as np

    d = tmp_path / name
    bc.make_scene(d, (160, 120), samples=128, max_bounces=1, plane=plane)
    cy = bc.cycles_frames(d)
    ours = bc.bslam_frames(d, spp=256, max_depth=3)
    lum = np.array([0.2126, 0.7152, 0.0722])
    h = cy["linear"].shape[0] // 2
    ratio = float((ours["linear"][h:, :, :3] @ lum).mean() / (cy["linear"][h:, :, :3] @ lum).mean())
    m = bc.mad(ours["rgb8"], cy["rgb8"])
    a, a_cy = bc.highlight_area(ours["linear"]), bc.highlight_area(cy["linear"])
    print(f"{name}: MAD {m:.2f}, plane mean ratio {ratio:.4f}, highlight {a} px, Cycles {a_cy} px")
    assert m <= mad_max
    assert abs(ratio - 1.0) <= mean_tol
    assert abs(a / a_cy - 1.0) <= 0.1
