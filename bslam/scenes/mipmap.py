"""``bslam_bitmap``: a trilinear mip-mapped image texture (Mitsuba's ``bitmap`` has no texture filtering).

Why: a pixel of a real camera integrates the texture over its footprint. Mitsuba 3's ``bitmap`` returns the
(bilinear) texel at each sample's hit point, so a facade whose bricks and stains are finer than a pixel
is averaged only over the few samples of that pixel, and at 4 samples per pixel that *texture* noise of
distant walls is a large part of the frame's noise. Here the image is pre-filtered into a mip pyramid
(2x2 box averages of the linear values) and each lookup blends the two levels around

    lod = log2(footprint in texels) + lod_bias,

with the footprint from the hit's texture-coordinate partials (``si.duv_dx``, ``si.duv_dy``, which the
:mod:`bslam.render.integrator` computes at the camera vertex from the ray differentials), or, where there
are none (later path vertices, other integrators), from a ray cone: ``t * cone_angle / sqrt(|cos|)``
metres, over ``|dp/du|`` metres per unit of ``u``. The footprint is the geometric mean of the two axes'
extents (sharper than the max along oblique streets) and never below one texel's level 0.

Storage: every level, with a one-texel border that implements the wrap mode, is packed into one atlas
(``mi.Texture2f``, bilinear), so a lookup is two hardware-style texture fetches.

Parameters (a subset of ``bitmap``): ``filename`` (8/16-bit PNG/JPEG/BMP/TIFF, grey or RGB(A), read with
OpenCV), ``raw`` (default false: sRGB-decoded like ``bitmap``), ``wrap_mode`` (``repeat`` (default),
``clamp``, ``mirror``), ``filter_type`` (accepted; lookups are always trilinear), ``lod_bias`` (float,
default 0), ``cone_angle`` (radians per pixel of the fallback ray cone, default 2e-3).
:func:`bslam.scenes.loader.load_scene` swaps ``bitmap`` for ``bslam_bitmap`` (``texture_filter='mipmap'``),
so the XML files stay plain Mitsuba.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["PLUGIN", "SUPPORTED_PROPS", "SUPPORTED_SUFFIXES", "register", "build_pyramid", "pack_atlas",
           "read_image_linear"]

PLUGIN = "bslam_bitmap"
#: ``bitmap`` properties this plugin understands (others keep the stock ``bitmap``)
SUPPORTED_PROPS = {"filename", "raw", "wrap_mode", "filter_type"}
SUPPORTED_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
WRAP_MODES = ("repeat", "clamp", "mirror")

def read_image_linear(path, raw: bool = False) -> np.ndarray:
    """``(H, W, 3)`` float64 linear values of an 8/16-bit image (grey is replicated; alpha is dropped)."""
    from bslam.effects.photometric import srgb_decode
    from bslam.errors import BslamError, SceneError
    from bslam.sequence import read_png

    try:
        img = read_png(path, gray=False)  # OpenCV reads every format listed in SUPPORTED_SUFFIXES
    except BslamError as e:
        raise SceneError(f"{path}: cannot read the texture image ({e})") from None
    if img.dtype not in (np.uint8, np.uint16):
        raise SceneError(f"{path}: unsupported texture pixel type {img.dtype} (8/16-bit images only)")
    x = img.astype(np.float64) / float(np.iinfo(img.dtype).max)
    if x.ndim == 2:
        x = np.repeat(x[..., None], 3, axis=2)
    return x if raw else srgb_decode(x)


def build_pyramid(img: np.ndarray) -> list:
    """Mip levels of ``img (H, W, C)``: level ``l+1`` is the 2x2 box average of level ``l`` (odd sizes: the
    last row/column is averaged with its neighbour), down to 1x1."""
    levels = [np.asarray(img, dtype=np.float64)]
    while max(levels[-1].shape[:2]) > 1:
        a = levels[-1]
        if a.shape[0] > 1:
            if a.shape[0] % 2:
                a = np.concatenate([a[:-2], 0.5 * (a[-2:-1] + a[-1:])], axis=0)
            a = 0.5 * (a[0::2] + a[1::2])
        if a.shape[1] > 1:
            if a.shape[1] % 2:
                a = np.concatenate([a[:, :-2], 0.5 * (a[:, -2:-1] + a[:, -1:])], axis=1)
            a = 0.5 * (a[:, 0::2] + a[:, 1::2])
        levels.append(a)
    return levels


def _bordered(a: np.ndarray, wrap: str) -> np.ndarray:
    mode = "wrap" if wrap == "repeat" else "edge"
    return np.pad(a, ((1, 1), (1, 1), (0, 0)), mode=mode)


def pack_atlas(levels: list, wrap: str = "repeat"):
    """Pack bordered levels: level 0 at the left, the others in a column to its right.

    Returns ``(atlas (AH, AW, C) float32, table (n_levels, 4) float64)`` with rows
    ``(x0, y0, w, h)``: the level's inner texels start at atlas texel ``(x0, y0)``.
    """
    h0, w0 = levels[0].shape[:2]
    C = levels[0].shape[2]
    col_x = w0 + 2
    col_w = max((lv.shape[1] + 2 for lv in levels[1:]), default=0)
    col_h = sum(lv.shape[0] + 2 for lv in levels[1:])
    AH, AW = max(h0 + 2, col_h), col_x + col_w
    atlas = np.zeros((AH, AW, C), dtype=np.float32)
    table = np.zeros((len(levels), 4))
    atlas[: h0 + 2, : w0 + 2] = _bordered(levels[0], wrap)
    table[0] = (1, 1, w0, h0)
    y = 0
    for i, lv in enumerate(levels[1:], start=1):
        h, w = lv.shape[:2]
        atlas[y: y + h + 2, col_x: col_x + w + 2] = _bordered(lv, wrap)
        table[i] = (col_x + 1, y + 1, w, h)
        y += h + 2
    return atlas, table


def register() -> None:
    """Register ``bslam_bitmap`` with Mitsuba (idempotent; JIT variants only)."""
    from bslam.backend import register_plugin

    register_plugin("texture", PLUGIN, _make_class)


def _make_class(mi):
    """The texture class for the current variant (``mi.Texture`` exists once a variant is set)."""
    import drjit as dr

    class BslamBitmap(mi.Texture):
        def __init__(self, props):
            super().__init__(props)
            name = str(props["filename"])
            resolved = mi.file_resolver().resolve(name)
            path = Path(str(resolved))
            self.path = path
            raw = bool(props.get("raw", False))
            wrap = str(props.get("wrap_mode", "repeat"))
            if wrap not in WRAP_MODES:
                raise ValueError(f"{PLUGIN} {name}: wrap_mode must be one of {WRAP_MODES}, got {wrap!r}")
            props.get("filter_type", "bilinear")  # accepted for compatibility; lookups are trilinear
            self.wrap = wrap
            self.lod_bias = float(props.get("lod_bias", 0.0))
            self.cone_angle = float(props.get("cone_angle", 2.0e-3))
            img = read_image_linear(path, raw=raw)
            levels = build_pyramid(img)
            atlas, table = pack_atlas(levels, wrap)
            self.h0, self.w0 = img.shape[:2]
            self.n_levels = len(levels)
            self.atlas_size = (atlas.shape[1], atlas.shape[0])
            self.tex = mi.Texture2f(mi.TensorXf(atlas), use_accel=False, filter_mode=dr.FilterMode.Linear,
                                    wrap_mode=dr.WrapMode.Clamp)
            inv_w, inv_h = 1.0 / atlas.shape[1], 1.0 / atlas.shape[0]
            # per level: atlas-normalised origin and size of the inner texels
            self.t_x0 = mi.Float(table[:, 0] * inv_w)
            self.t_y0 = mi.Float(table[:, 1] * inv_h)
            self.t_w = mi.Float(table[:, 2] * inv_w)
            self.t_h = mi.Float(table[:, 3] * inv_h)
            self.mean_rgb = img.reshape(-1, 3).mean(axis=0)

        # ---- lookups
        def _wrap_uv(self, uv):
            if self.wrap == "repeat":
                return uv - dr.floor(uv)
            if self.wrap == "clamp":
                return dr.clip(uv, 0.0, 1.0)
            m = uv - 2.0 * dr.floor(0.5 * uv)  # mirror: period 2, reflected in [1, 2)
            return dr.select(m > 1.0, 2.0 - m, m)

        def _level_lookup(self, lvl, uv, active):
            x0 = dr.gather(mi.Float, self.t_x0, lvl, active)
            y0 = dr.gather(mi.Float, self.t_y0, lvl, active)
            w = dr.gather(mi.Float, self.t_w, lvl, active)
            h = dr.gather(mi.Float, self.t_h, lvl, active)
            pos = mi.Point2f(x0 + uv.x * w, y0 + uv.y * h)
            c = self.tex.eval(pos, active)
            return mi.Color3f(c[0], c[1], c[2])

        def _lod(self, si):
            # footprint from uv partials (camera vertex), else a ray cone
            fx = mi.Vector2f(si.duv_dx.x * self.w0, si.duv_dx.y * self.h0)
            fy = mi.Vector2f(si.duv_dy.x * self.w0, si.duv_dy.y * self.h0)
            lx, ly = dr.norm(fx), dr.norm(fy)
            has = (lx > 0) | (ly > 0)
            fp_d = dr.sqrt(dr.maximum(lx, 1e-12) * dr.maximum(ly, 1e-12))
            cos = dr.maximum(dr.abs(si.wi.z), 1e-3)
            width = si.t * self.cone_angle  # metres across at the hit, normal to the ray
            tu = self.w0 / dr.maximum(dr.norm(si.dp_du), 1e-12)  # texels per metre along u
            tv = self.h0 / dr.maximum(dr.norm(si.dp_dv), 1e-12)
            fp_c = width * dr.sqrt(tu * tv) * dr.rsqrt(cos)
            fp = dr.select(has, fp_d, fp_c)
            return dr.clip(dr.log2(dr.maximum(fp, 1e-12)) + self.lod_bias, 0.0, self.n_levels - 1.0)

        def _eval_rgb(self, si, active):
            uv = self._wrap_uv(mi.Point2f(si.uv))
            if self.n_levels == 1:
                return self._level_lookup(mi.UInt32(0), uv, active)
            lod = self._lod(si)
            l0 = dr.floor(lod)
            a = lod - l0
            i0 = mi.UInt32(l0)
            i1 = dr.minimum(i0 + 1, self.n_levels - 1)
            return dr.lerp(self._level_lookup(i0, uv, active), self._level_lookup(i1, uv, active), a)

        def eval(self, si, active=True):
            return mi.UnpolarizedSpectrum(self._eval_rgb(si, active))

        def eval_3(self, si, active=True):
            return mi.Color3f(self._eval_rgb(si, active))

        def eval_1(self, si, active=True):
            return mi.luminance(self._eval_rgb(si, active))

        def mean(self):
            r, g, b = self.mean_rgb
            return float(0.2126 * r + 0.7152 * g + 0.0722 * b)

        def is_spatially_varying(self):
            return True

        def resolution(self):
            return mi.ScalarVector2i(self.w0, self.h0)

        def traverse(self, cb):
            pass

        def parameters_changed(self, keys):
            pass

        def to_string(self):
            return f"BslamBitmap[{self.path.name}, {self.w0}x{self.h0}, {self.n_levels} levels, {self.wrap}]"

    return BslamBitmap


def lod_of_footprint(footprint_texels: float, n_levels: int, lod_bias: float = 0.0) -> float:
    """The level a footprint of ``footprint_texels`` (level-0 texels across) reads (for tests and docs)."""
    return float(min(max(math.log2(max(footprint_texels, 1e-12)) + lod_bias, 0.0), n_levels - 1.0))
