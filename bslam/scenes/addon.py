"""XML written by the mitsuba-blender add-on: told apart by what it writes, its known conversion errors corrected.

No Mitsuba needed: everything here reads and edits the XML text (:class:`bslam.scenes.loader.XmlInfo`).

Detection (:func:`detect_addon`) needs both

1. the XML writer the add-on exports through (Mitsuba's ``mitsuba.python.xml.WriteXML``): a ``<scene
   version="2.1.0">`` root and its section comment ``Defaults, these can be set via the command line:
   -Darg=value``; and
2. a mark of the add-on itself: a BSDF whose ``id`` starts with ``mat-`` (the add-on names every material
   ``mat-<Blender material name>``), or a ``principled`` BSDF with exactly the add-on's parameter set
   (:data:`PRINCIPLED_PARAMS` plus ``specular``, or ``eta`` for a transmissive one).

What the add-on gets wrong, and what :func:`addon_fixes` writes instead (each fix touches one attribute, a
``value`` or a plugin ``type``; a value given as a ``$parameter`` or a texture is left as written, with a note):

* ``principled`` ``roughness`` (a number): the add-on squares every Blender socket whose name contains
  "Roughness"; Mitsuba's principled squares ``roughness`` again (GGX ``alpha = roughness^2``, as Blender's
  ``alpha = Roughness^2``), so Blender's 0.2 became alpha 0.0016. Fix: ``roughness -> sqrt(roughness)``. A
  roughness *texture* is written unsquared (right) and kept.
* ``principled`` ``clearcoat_gloss`` (a number): the add-on writes Blender's squared Coat Roughness, i.e. the coat's
  GGX alpha, where Mitsuba expects a gloss in [0, 1] that maps to the clearcoat alpha ``lerp(0.1, 0.001, gloss)``
  (0 = roughest). Fix: ``gloss = clip((0.1 - alpha) / 0.099, 0, 1)`` (Blender's default Coat Roughness 0.03 ->
  gloss 1, where the add-on's 0.0009 meant the roughest coat). Left alone where ``clearcoat`` is 0 (no lobe).
* ``principled`` ``spec_tint`` / ``sheen_tint`` written as a colour (Blender >= 4: the sockets are colours,
  white = untinted): Mitsuba reads a float there (0 = untinted) and takes white as 1, fully tinted towards the base
  colour. Fix: a white colour becomes ``0 0 0`` (read as 0); ``sheen_tint`` is left alone where ``sheen`` is 0.
  Another colour has no Mitsuba equivalent: kept, with a note. A BSDF that becomes ``bslam_principled`` (below)
  keeps its ``spec_tint`` as written: that plugin reads Blender's colour (white = untinted; so a black tint,
  ``0 0 0``, stays black).
* ``principled`` itself, where it is opaque and plain (``metallic`` and ``specular`` numbers; ``spec_trans``,
  ``clearcoat``, ``sheen``, ``anisotropic`` 0; a Specular Tint colour, which tints a metal's edge as Blender's
  F82-tint metal does and the coat's normal incidence): Mitsuba's ``principled`` is Disney's model
  (Burley's diffuse with retro-reflection, beside the specular lobe), Blender 4's Principled a dielectric coat over a
  Lambertian base; on a street seen along the road (grazing angles) the export was 10.8 % brighter than Cycles. Fix:
  ``type="principled" -> "bslam_principled"`` (:mod:`bslam.scenes.principled`; it takes Blender's Roughness, so the
  roughness fix above applies to it too). Others keep Mitsuba's model, with a note, as do scalar variants (the
  plugin is Python, traced on JIT variants only).
* the ``path`` integrator's ``max_depth``: the add-on writes Cycles' Max Bounces, which counts bounces after the
  first hit (0 = direct light only), where Mitsuba counts path segments (2 = direct light). Fix: ``+ 2``.

Checked and left as written: ``anisotropic`` (both use ``aspect = sqrt(1 - 0.9 anisotropic)``, ``alpha_u =
alpha / aspect``, ``alpha_v = alpha aspect``; the Anisotropic Rotation and the tangent are not exported),
``specular`` (Blender 4's Specular IOR Level ``l`` scales F0 of its IOR by ``2 l``; Mitsuba's ``specular`` ``s``
gives F0 ``0.08 s``: equal at Blender's default IOR 1.5, which the add-on does not export for opaque materials),
``sheen`` (Blender 4's sheen is another model, microfiber with its own roughness: a note when ``sheen > 0``).
"""

from __future__ import annotations

import math
import re
import xml.parsers.expat
from dataclasses import dataclass

__all__ = ["detect_addon", "addon_fixes", "apply_fixes", "AddonFix", "PRINCIPLED_PARAMS", "WRITER_COMMENT",
           "BLENDER_PRINCIPLED"]

#: the section comment Mitsuba's XML writer (which the add-on exports through) puts first
WRITER_COMMENT = "Defaults, these can be set via the command line: -Darg=value"
#: the parameters the add-on writes on every principled BSDF (plus ``specular``, or ``eta`` when transmissive)
PRINCIPLED_PARAMS = frozenset({"base_color", "spec_tint", "spec_trans", "metallic", "anisotropic", "roughness",
                               "sheen", "sheen_tint", "clearcoat", "clearcoat_gloss"})
#: the plugin an opaque add-on principled BSDF becomes (:mod:`bslam.scenes.principled`)
BLENDER_PRINCIPLED = "bslam_principled"
_VERSION = re.compile(r"<scene\b[^>]*\bversion\s*=\s*([\"'])2\.1\.0\1")


@dataclass(frozen=True)
class AddonFix:
    """One correction: the element it changes (document order index), the attribute, old and new text, why."""

    index: int
    where: str
    param: str
    old: str
    new: str
    why: str
    line: int | None = None
    #: the attribute replaced: ``value`` (a parameter's), or ``type`` (a plugin swapped for another)
    attr: str = "value"

    def message(self) -> str:
        at = f" (line {self.line})" if self.line else ""
        return f"{self.where}{at}: {self.param} {self.old} -> {self.new}: {self.why}"


def _principled_children(bsdf):
    return {c.get("name"): c for c in bsdf if c.get("name")}


def _is_addon_principled(bsdf) -> bool:
    names = set(_principled_children(bsdf))
    rest = names - PRINCIPLED_PARAMS
    return PRINCIPLED_PARAMS <= names and rest in ({"specular"}, {"eta"})


def detect_addon(info) -> dict | None:
    """The add-on's marks found in an :class:`~bslam.scenes.loader.XmlInfo` (module docstring), or None.

    Returns ``{"writer": [...], "addon": [...]}``: short descriptions of the marks of Mitsuba's XML writer and of
    the add-on; None unless both kinds are present.
    """
    writer = []
    if _VERSION.search(info.text):
        writer.append('<scene version="2.1.0">')
    if WRITER_COMMENT in info.text:
        writer.append(f"comment '{WRITER_COMMENT}'")
    addon = []
    mats = sorted({b.get("id") for b in info.root.iter("bsdf") if (b.get("id") or "").startswith("mat-")})
    if mats:
        addon.append(f"material ids {mats[:3]}{' ...' if len(mats) > 3 else ''}")
    n_pr = sum(1 for b in info.root.iter("bsdf") if b.get("type") == "principled" and _is_addon_principled(b))
    if n_pr:
        addon.append(f"{n_pr} principled BSDF(s) with the add-on's parameter set")
    if len(writer) < 2 or not addon:
        return None
    return {"writer": writer, "addon": addon}


def _element_lines(text: str) -> list[int]:
    """1-based line of each element's start tag, in document order (the order of ``ElementTree.iter``)."""
    lines = []
    p = xml.parsers.expat.ParserCreate()
    p.StartElementHandler = lambda name, attrs: lines.append(p.CurrentLineNumber)
    p.Parse(text.encode("utf-8"), True)
    return lines


def _number(info, el, params):
    """The float value of ``<float value=...>`` (after ``$`` substitution), or None when it is not a number."""
    raw = el.get("value")
    if el.tag != "float" or raw is None:
        return None
    try:
        return float(info.substitute(raw, params))
    except ValueError:
        return None


def _literal(el):
    """The value of ``<float value=...>`` written as a plain number (no ``$parameter``), or None."""
    raw = el.get("value")
    if el.tag != "float" or raw is None or "$" in raw:
        return None
    try:
        return float(raw)
    except ValueError:
        return None


def _floats(info, el, params) -> list:
    """The numbers of an element's ``value`` (after ``$`` substitution; commas or spaces apart), or ``[]``."""
    try:
        return [float(x) for x in info.substitute(el.get("value", ""), params).replace(",", " ").split()]
    except ValueError:
        return []


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def addon_fixes(info, params=None, blender_principled: bool = True) -> tuple[list[AddonFix], list[str]]:
    """The corrections an add-on XML needs (module docstring) and notes on what is kept as written.

    Returns ``(fixes, notes)``; both empty when :func:`detect_addon` finds no add-on XML. ``params``: the ``$``
    parameters the XML is loaded with (a ``$``-valued number is left alone either way). ``blender_principled``:
    swap opaque principled BSDFs for ``bslam_principled`` (False on scalar variants, where that Python plugin
    would run per sample: a note says so).
    """
    if detect_addon(info) is None:
        return [], []
    params = dict(params or {})
    index = {id(el): k for k, el in enumerate(info.root.iter())}
    lines = _element_lines(info.text)
    parents = {c: p for p in info.root.iter() for c in p}
    fixes: list[AddonFix] = []
    notes: list[str] = []

    def fix(el, where, new, why, old=None, attr="value", param=None):
        k = index[id(el)]
        fixes.append(AddonFix(k, where, param or el.get("name"), old if old is not None else el.get(attr), new, why,
                              lines[k] if k < len(lines) else None, attr))

    for b in info.root.iter("bsdf"):
        if b.get("type") != "principled" or not _is_addon_principled(b):
            continue
        owner = parents.get(b)
        mid = b.get("id") or (owner.get("id") if owner is not None else None) or "?"
        where = f'principled "{mid}"'
        ch = _principled_children(b)
        why_not = _blender_principled_blocker(info, ch, params)
        swapped = why_not is None and blender_principled
        if swapped:
            fix(b, where, BLENDER_PRINCIPLED, "Mitsuba's principled is Disney's model (Burley's diffuse with "
                "retro-reflection, beside the specular lobe); Blender 4's Principled layers a dielectric coat over a "
                "Lambertian base (bslam.scenes.principled)", attr="type", param="type")
        else:
            notes.append(f"{where}: kept as Mitsuba's principled ("
                         f"{why_not or 'a scalar variant: bslam_principled runs on JIT variants only'}): its diffuse "
                         "is Disney's, brighter than Blender's at grazing angles")
        el = ch["roughness"]
        v = _literal(el)
        if v is not None:
            if v > 0:
                fix(el, where, _fmt(math.sqrt(v)), "the add-on squared Blender's Roughness and Mitsuba squares it "
                    "again; un-squared")
        elif el.tag == "float":
            notes.append(f"{where}: roughness {el.get('value')!r} is a parameter: kept as written")
        el = ch["clearcoat_gloss"]
        v = _literal(el)
        cc = _number(info, ch["clearcoat"], params)
        if cc == 0:
            pass  # no clearcoat lobe: its gloss changes nothing
        elif v is not None:
            g = min(1.0, max(0.0, (0.1 - v) / 0.099))
            if abs(g - v) > 1e-9:
                fix(el, where, _fmt(g), "the add-on wrote Blender's squared Coat Roughness (an alpha) where Mitsuba "
                    "takes a gloss (alpha = lerp(0.1, 0.001, gloss))")
        elif cc is None or cc > 0:
            notes.append(f"{where}: clearcoat_gloss is a texture or parameter: kept as written (it holds Blender's "
                         "Coat Roughness, not a gloss)")
        sheen = _number(info, ch["sheen"], params)
        for name in ("spec_tint", "sheen_tint"):
            el = ch[name]
            if el.tag != "rgb" or (name == "sheen_tint" and sheen == 0):  # (no sheen lobe: its tint changes nothing)
                continue
            if name == "spec_tint" and swapped:  # bslam_principled reads Blender's colour itself
                continue
            rgb = _floats(info, el, params)
            if len(rgb) == 3 and all(abs(x - 1.0) < 1e-6 for x in rgb):
                fix(el, where, "0 0 0", f"Blender's white {name.replace('_', ' ')} colour means untinted; Mitsuba "
                    "reads the colour as a tint fraction (white = 1, fully tinted)")
            elif len(rgb) == 3 and any(x != 0 for x in rgb):
                notes.append(f"{where}: {name} colour {el.get('value')} has no Mitsuba equivalent (a tint fraction "
                             "towards the base colour): kept as written")
        if sheen is None or sheen > 0:
            notes.append(f"{where}: sheen {ch['sheen'].get('value', 'texture')} kept as written (Blender 4's sheen "
                         "is another model)")
        v = _number(info, ch["anisotropic"], params)
        if v is None or v > 0:
            notes.append(f"{where}: anisotropic kept as written (the same parametrisation; Blender's Anisotropic "
                         "Rotation and tangent are not exported)")
    for integ in info.root.iter("integrator"):
        if integ.get("type") != "path":
            continue
        for c in integ:
            if c.get("name") == "max_depth" and c.tag == "integer":
                raw = c.get("value", "")
                try:
                    d = int(info.substitute(raw, params))
                except ValueError:
                    continue
                if raw.strip().startswith("$") or d < 0:
                    continue
                fix(c, f'integrator "{integ.get("id") or "path"}"', str(d + 2),
                    "the add-on wrote Cycles' Max Bounces (0 = direct light), Mitsuba counts path segments "
                    "(2 = direct light)")
    return fixes, notes


def _blender_principled_blocker(info, ch, params) -> str | None:
    """Why an add-on principled BSDF (its children by name) cannot become ``bslam_principled``, or None: it
    needs a plain number for ``metallic`` and ``specular``, no coat, sheen, transmission or anisotropy, and a
    Specular Tint colour (or Blender 3's number 0)."""
    from bslam.scenes.principled import eta_from_specular

    if "eta" in ch:
        return "transmissive"
    for name, lo, hi in (("metallic", 0.0, 1.0), ("specular", 0.0, 12.5)):
        v = _number(info, ch[name], params) if name in ch else None
        if v is None or not lo <= v <= hi:
            return f"{name} is not a number in [{lo:g}, {hi:g}]"
    try:
        eta_from_specular(_number(info, ch["specular"], params))
    except ValueError as e:
        return str(e)
    for name in ("spec_trans", "clearcoat", "sheen", "anisotropic"):
        if _number(info, ch[name], params) != 0.0:
            return f"{name} is not 0"
    el = ch["spec_tint"]
    tint = _floats(info, el, params)
    if el.tag == "float":  # Blender 3's tint fraction
        return None if tint == [0.0] else "a specular tint"
    if el.tag != "rgb" or len(tint) != 3:
        return "a specular tint that is not a colour"
    return None


_ATTR = {name: re.compile(rf"""(\b{name}\s*=\s*)(["'])(.*?)\2""", re.S) for name in ("value", "type")}


def apply_fixes(text: str, fixes) -> str:
    """``text`` with each fix's element's ``value`` (or ``type``) attribute replaced (line numbers unchanged)."""
    if not fixes:
        return text
    want = {}
    for f in fixes:
        want.setdefault(f.index, []).append(f)
    spans = {}
    data = text.encode("utf-8")
    p = xml.parsers.expat.ParserCreate()
    count = [0]

    def start(name, attrs):
        k = count[0]
        count[0] += 1
        if k in want:
            spans[k] = p.CurrentByteIndex

    p.StartElementHandler = start
    p.Parse(data, True)
    out = bytearray(data)
    for k in sorted(spans, reverse=True):
        s = spans[k]
        e = data.index(b">", s)
        tag = data[s:e].decode("utf-8")
        for f in want[k]:
            tag, n = _ATTR[f.attr].subn(lambda m, f=f: f"{m.group(1)}{m.group(2)}{f.new}{m.group(2)}", tag, count=1)
            if n != 1:  # pragma: no cover - every fixed element has the attribute (addon_fixes reads it)
                raise ValueError(f"element {k} has no {f.attr} attribute")
        out[s:e] = tag.encode("utf-8")
    return out.decode("utf-8")
