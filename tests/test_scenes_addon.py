"""XML written by the mitsuba-blender add-on (issue 31): told apart, its conversion errors corrected at load.

The fixture is written here in the add-on's form (Mitsuba 3.5's XML writer: ``<scene version="2.1.0">``, its section
comments, ``mat-`` material ids, every principled parameter the add-on writes, Cycles' Max Bounces as ``max_depth``).
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from bslam.scenes import addon
from bslam.scenes import meshes as M
from bslam.scenes.loader import parse_scene_xml

PRINCIPLED = """\t<bsdf type="twosided" id="mat-{name}" name="mat-{name}">
\t\t<bsdf type="principled" name="bsdf">
\t\t\t<rgb value="0.500000 0.500000 0.500000" name="base_color"/>
\t\t\t<rgb value="1.000000 1.000000 1.000000" name="spec_tint"/>
\t\t\t<float name="spec_trans" value="0.000000"/>
\t\t\t<float name="metallic" value="{metallic}"/>
\t\t\t<float name="anisotropic" value="0.000000"/>
{roughness}
\t\t\t<float name="sheen" value="0.000000"/>
\t\t\t<rgb value="1.000000 1.000000 1.000000" name="sheen_tint"/>
\t\t\t<float name="clearcoat" value="{clearcoat}"/>
\t\t\t<float name="clearcoat_gloss" value="0.000900"/>
\t\t\t<float name="specular" value="0.500000"/>
\t\t</bsdf>
\t</bsdf>
"""


def addon_xml(folder, *, writer=True, roughness="0.040000", clearcoat="0.000000", max_bounces=1, mat_ids=True):
    """An add-on style XML (a principled plane, roughness written squared, a sun lamp) in ``folder``."""
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    q = M.quad((-4, 0, -4), (0, 0, 8), (8, 0, 0))  # a Y-up ground plane, normal +y
    (folder / "meshes" / "Plane.ply").write_bytes(M.ply_bytes(q))
    rough = (f'\t\t\t<float name="roughness" value="{roughness}"/>' if not roughness.startswith("tex:") else
             f'\t\t\t<texture type="bitmap" name="roughness"><string name="filename" value="{roughness[4:]}"/>'
             '</texture>')
    head = ('<scene version="2.1.0">\n\n<!-- Defaults, these can be set via the command line: -Darg=value -->\n\n'
            if writer else '<scene version="3.0.0">\n\n')
    mat = PRINCIPLED.format(name="PlaneMat", metallic="0.500000", roughness=rough, clearcoat=clearcoat)
    if not mat_ids:
        mat = mat.replace('id="mat-PlaneMat" name="mat-PlaneMat"', 'id="ground" name="ground"')
    xml = (head + '\t<default name="spp" value="4096"/>\n'
           '<!-- Camera and Rendering Parameters -->\n'
           f'\t<integrator type="path" id="elm__0" name="elm__0">\n\t\t<integer name="max_depth" value="{max_bounces}"/>\n'
           '\t</integrator>\n'
           '\t<sensor type="perspective" id="elm__4" name="elm__4">\n'
           '\t\t<float name="fov" value="50.000000"/>\n'
           '\t\t<transform name="to_world"><lookat origin="0, 1.2, 4" target="0, 0, 0" up="0, 1, 0"/></transform>\n'
           '\t\t<film type="hdrfilm" name="film"><integer name="width" value="64"/><integer name="height" '
           'value="48"/></film>\n\t</sensor>\n'
           '<!-- Materials -->\n' + mat +
           '<!-- Emitters -->\n'
           '\t<emitter type="constant" id="elm__1" name="elm__1"><rgb value="0.2 0.25 0.35" name="radiance"/></emitter>\n'
           '\t<emitter type="directional" id="elm__2" name="elm__2"><rgb value="3.0 3.0 3.0" name="irradiance"/>\n'
           '\t\t<vector name="direction" x="0" y="-0.5" z="1"/></emitter>\n'
           '<!-- Shapes -->\n'
           f'\t<shape type="ply" id="elm__3" name="elm__3"><string name="filename" value="meshes/Plane.ply"/>\n'
           f'\t\t<ref id="{"mat-PlaneMat" if mat_ids else "ground"}" name="bsdf"/></shape>\n'
           '</scene>\n')
    p = folder / "scene.xml"
    p.write_text(xml)
    return p


def test_detects_the_addon_only_with_both_kinds_of_marks(tmp_path):
    a = tmp_path / "a"
    marks = addon.detect_addon(parse_scene_xml(addon_xml(a)))
    assert marks is not None and len(marks["writer"]) == 2 and len(marks["addon"]) == 2
    # Mitsuba's XML writer alone (someone's own dict_to_xml) is not the add-on ...
    b = tmp_path / "b"
    p = addon_xml(b, mat_ids=False)
    p.write_text(p.read_text().replace('<float name="sheen" value="0.000000"/>', ""))
    assert addon.detect_addon(parse_scene_xml(p)) is None
    # ... and neither is a hand-written file with mat- ids (bslam's own Blender-style test XMLs)
    c = tmp_path / "c"
    assert addon.detect_addon(parse_scene_xml(addon_xml(c, writer=False))) is None
    assert addon.addon_fixes(parse_scene_xml(c / "scene.xml")) == ([], [])
    # the principled parameter set alone is a mark of the add-on
    d = tmp_path / "d"
    assert addon.detect_addon(parse_scene_xml(addon_xml(d, mat_ids=False))) is not None


def test_fixes_roughness_tints_coat_and_depth_keeping_line_numbers(tmp_path):
    p = addon_xml(tmp_path, clearcoat="0.500000", max_bounces=1)
    info = parse_scene_xml(p)
    fixes, notes = addon.addon_fixes(info)
    by = {f.param: f for f in fixes}
    assert set(by) == {"roughness", "spec_tint", "clearcoat_gloss", "max_depth"}, fixes
    assert float(by["roughness"].new) == pytest.approx(0.2)  # Blender's 0.2, written 0.04
    assert float(by["clearcoat_gloss"].new) == 1.0  # Coat Roughness 0.03: alpha 0.0009, the glossiest Mitsuba allows
    assert by["spec_tint"].new == "0 0 0"
    assert by["max_depth"].new == "3"  # Cycles 1 bounce: camera ray, one bounce, light = 3 segments
    # a coat is not in bslam_principled's model: the BSDF stays Mitsuba's principled, and a note says so
    assert len(notes) == 1 and "kept as Mitsuba's principled (clearcoat is not 0)" in notes[0], notes
    text = addon.apply_fixes(info.text, fixes)
    lines, fixed_lines = info.text.splitlines(), text.splitlines()
    assert len(lines) == len(fixed_lines)
    changed = [i + 1 for i, (a, b) in enumerate(zip(lines, fixed_lines)) if a != b]
    assert sorted(changed) == sorted(f.line for f in fixes)
    assert '<float name="roughness" value="0.2"/>' in text and '<integer name="max_depth" value="3"/>' in text
    # sheen 0 and clearcoat 0: their tint and gloss change nothing and are left alone
    info0 = parse_scene_xml(addon_xml(tmp_path / "b"))
    fixes0, notes0 = addon.addon_fixes(info0)
    # (spec_tint: bslam_principled reads Blender's white as untinted itself, so it stays as written)
    assert {f.param for f in fixes0} == {"roughness", "max_depth", "type"} and notes0 == []
    swap = next(f for f in fixes0 if f.param == "type")
    assert (swap.attr, swap.old, swap.new) == ("type", "principled", "bslam_principled")
    text0 = addon.apply_fixes(info0.text, fixes0)
    assert '<bsdf type="bslam_principled" name="bsdf">' in text0 and '<bsdf type="twosided"' in text0
    assert len(text0.splitlines()) == len(info0.text.splitlines())
    # a scalar variant keeps Mitsuba's principled (the Python plugin would run per sample), with a note
    fixes_s, notes_s = addon.addon_fixes(info0, blender_principled=False)
    assert "type" not in {f.param for f in fixes_s} and "scalar variant" in notes_s[0]


@pytest.mark.parametrize("change, why", [('name="metallic" value="0.500000"', "metallic"),
                                         ('name="sheen" value="0.000000"', "sheen"),
                                         ('name="spec_trans" value="0.000000"', "spec_trans"),
                                         ('name="anisotropic" value="0.000000"', "anisotropic")])
def test_lobes_outside_blender_principled_keep_mitsubas(tmp_path, change, why):
    p = addon_xml(tmp_path)
    name = change.split('"')[1]
    p.write_text(p.read_text().replace(change, f'name="{name}" value="{"$m" if why == "metallic" else "0.3"}"'))
    fixes, notes = addon.addon_fixes(parse_scene_xml(p), params={"m": "0.5"})
    assert "type" in {f.param for f in fixes} if why == "metallic" else "type" not in {f.param for f in fixes}
    if why != "metallic":  # a $parameter metallic is a number once substituted: swapped
        assert any(f"({why} is not 0)" in n for n in notes), notes


@pytest.mark.parametrize("metallic, tint, swapped", [("1.000000", "0.600000 0.300000 0.200000", True),
                                                     ("1.000000", "0.000000 0.000000 0.000000", True),
                                                     ("0.500000", "0.600000 0.300000 0.200000", True),
                                                     ("0.000000", "0.000000 0.000000 0.000000", True)])
def test_specular_tint_swaps_and_is_passed_as_blenders_colour(tmp_path, metallic, tint, swapped, mi):
    """A Specular Tint colour becomes bslam_principled's tint (a metal's F82 edge, the coat's normal incidence),
    written as Blender's colour (no white -> 0 rewrite). A black tint (``0 0 0``) reaches the plugin as black, not
    as Mitsuba's untinted 0."""
    p = addon_xml(tmp_path)
    p.write_text(p.read_text().replace('name="metallic" value="0.500000"', f'name="metallic" value="{metallic}"')
                 .replace('<rgb value="1.000000 1.000000 1.000000" name="spec_tint"/>',
                          f'<rgb value="{tint}" name="spec_tint"/>'))
    info = parse_scene_xml(p)
    fixes, notes = addon.addon_fixes(info)
    params = {f.param for f in fixes}
    assert ("type" in params) == swapped and "spec_tint" not in params, fixes
    if swapped:
        from bslam.scenes import principled as P

        P.register()
        text = addon.apply_fixes(info.text, fixes)
        (tmp_path / "fixed.xml").write_text(text)
        scene = mi.load_file(str(tmp_path / "fixed.xml"))
        desc = str(scene.shapes()[0].bsdf())
        want = tuple(float(x) for x in tint.split())
        assert f"spec_tint={want}" in desc, desc


def test_roughness_texture_and_parameters_are_kept(tmp_path):
    from PIL import Image

    (tmp_path / "textures").mkdir()
    Image.fromarray(np.full((4, 4), 128, np.uint8)).save(tmp_path / "textures" / "r.png")
    fixes, _ = addon.addon_fixes(parse_scene_xml(addon_xml(tmp_path, roughness="tex:textures/r.png")))
    assert "roughness" not in {f.param for f in fixes}  # a texture is written unsquared: right as it is
    fixes, notes = addon.addon_fixes(parse_scene_xml(addon_xml(tmp_path / "b", roughness="$r")))
    assert "roughness" not in {f.param for f in fixes} and any("roughness" in n for n in notes)


def _principled_roughness(mi, handle):
    """Blender's Roughness of the scene's (first) principled BSDF: Mitsuba's (traversed) or bslam_principled's."""
    for sh in handle.scene.shapes():
        for k, v in mi.traverse(sh.bsdf()).items():
            if k.endswith("roughness.value"):
                return float(np.array(v).ravel()[0])
        desc = str(sh.bsdf())
        if "BlenderPrincipled[" in desc:
            return float(desc.split("roughness=")[1].split("]")[0])
    raise AssertionError("no principled roughness found")


def test_load_corrects_and_logs_each_fix_and_the_switch_keeps_the_xml(tmp_path, caplog):
    import mitsuba as mi

    from bslam.scenes import load_scene

    p = addon_xml(tmp_path)
    with caplog.at_level(logging.WARNING, logger="bslam.scenes"):
        h = load_scene(p)
    assert h.addon["applied"] and len(h.addon["fixes"]) == 3
    assert _principled_roughness(mi, h) == pytest.approx(0.2, abs=1e-6)
    assert "BlenderPrincipled[" in str(h.scene.shapes()[0].bsdf())
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("roughness 0.040000 -> 0.2" in m for m in msgs) == 1
    assert sum("max_depth 1 -> 3" in m for m in msgs) == 1
    assert any("written by the mitsuba-blender add-on" in m for m in msgs)
    assert p.read_text().count('value="0.040000"') == 1  # the file itself is never changed
    assert h.info()["mitsuba_blender_addon"]["applied"] and len(h.info()["mitsuba_blender_addon"]["fixes"]) == 3
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="bslam.scenes"):
        raw = load_scene(p, addon_fixes=False)
    assert not raw.addon["applied"]
    assert _principled_roughness(mi, raw) == pytest.approx(0.04, abs=1e-6)
    assert any("NOT correcting" in r.getMessage() for r in caplog.records)
    # a file that is not the add-on's loads as before: no addon record
    q = addon_xml(tmp_path / "plain", writer=False)
    assert load_scene(q).addon is None


def test_corrected_roughness_widens_the_sun_highlight(tmp_path, mi):
    """The plane's sun highlight at roughness 0.2 (alpha 0.04) covers many more pixels than at alpha 0.0016."""
    from bslam.render import Renderer, camera_for_scene
    from bslam.scenes import load_scene

    p = addon_xml(tmp_path)
    areas = []
    for fixes in (True, False):
        h = load_scene(p, addon_fixes=fixes)
        r = Renderer(h, camera_for_scene(h), spp=16, max_depth=2)
        y = np.asarray(r.render(h.xml_T_world_cam, seed=1), dtype=np.float64)[..., :3].mean(axis=2)
        areas.append(int((y > 0.5 * y.max()).sum()))
    print("half-max areas fixed/as written", areas)
    assert areas[0] > 3 * max(areas[1], 1), areas
    assert math.isfinite(areas[0])


def test_render_notes_say_when_depth_or_colour_differ_from_the_xml(tmp_path):
    from bslam.cli.render import render_notes
    from bslam.scenes.loader import xml_render_request

    p = addon_xml(tmp_path, max_bounces=12)  # Blender's default Max Bounces
    req = xml_render_request(p)
    assert (req["max_depth"], req["max_depth_written"], req["pixel_format"], req["addon"]) == (14, 12, "rgb", True)
    assert xml_render_request(p, addon_fixes=False)["max_depth"] == 12
    notes = render_notes(p, 3, False, rgb=False)
    assert len(notes) == 2
    assert "path depth 3" in notes[0] and "max_depth 14" in notes[0] and "Max Bounces" in notes[0]
    assert "bslam's default" in notes[0] and "at most 8" in notes[0]
    assert "grey" in notes[1] and "RGB" in notes[1]
    notes = render_notes(p, 5, True, rgb=True)
    assert len(notes) == 1 and "as --max-depth asks" in notes[0]
    q = addon_xml(tmp_path / "b", max_bounces=1)
    assert render_notes(q, 3, False, rgb=True) == []  # 1 bounce = depth 3, RGB asked: nothing to say
    assert len(render_notes(q, 3, False, rgb=True, addon_fixes=False)) == 1  # as written it asks depth 1
    assert render_notes("city_straight", 3, False, rgb=False) == []  # a shipped world asks nothing


def test_cli_render_prints_the_notes(tmp_path, capsys):
    from bslam.cli import main

    p = addon_xml(tmp_path, max_bounces=12)
    assert main(["render", str(p), "--spp", "4", "--no-progress", "--out", str(tmp_path / "seq")]) == 0
    out = capsys.readouterr().out
    assert "note: rendering path depth 3" in out and "note: rendering 8-bit grey" in out
