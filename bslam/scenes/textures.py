"""Procedural, tileable textures for the shipped worlds (numpy + OpenCV), deterministic given ``rng``.

Every texture is periodic in both directions (Mitsuba wraps UVs with ``repeat``), authored in sRGB
display values in ``[0, 1]`` and stored as 8-bit PNG (Mitsuba's ``bitmap`` treats 8-bit images as
sRGB and linearises them). Sizes are metric: each generator takes the tile size in metres and a
texel size, so detail has a known physical scale. Structure is multi-scale so a direct VO finds
gradients at 1-10 m: joints and bricks (5-30 cm), windows and paint (0.5-2 m), stains and wear
(0.5-5 m); per-texel noise is band-limited (>= 2 texels) so 640x480 views do not alias into noise.

Band-limited noise: white noise filtered in the Fourier domain with ``|F(f)| ∝ f^-beta`` for
``1/hi_px <= f <= 1/lo_px`` (smooth roll-off), which is exactly periodic over the tile.
"""

from __future__ import annotations

import numpy as np

from bslam.errors import InputError

__all__ = [
    "band_noise",
    "to_u8",
    "png_bytes",
    "facade_atlas",
    "shopfronts",
    "asphalt",
    "pavers",
    "stone",
    "paint",
    "water",
    "rubble",
    "roof",
    "sky_envmap",
    "hdr_bytes",
]


def band_noise(rng: np.random.Generator, h: int, w: int, lo_px: float, hi_px: float, beta: float = 1.0) -> np.ndarray:
    """Periodic noise ``(h,w)`` float32 with zero mean, unit std, wavelengths between ``lo_px`` and ``hi_px``.

    Spectrum: ``A(f) = f^-beta * s(f)`` where ``s`` rises smoothly from 0 at ``f = 1/hi_px / 2`` to 1
    and falls back to 0 at ``f = 2/lo_px`` (``f`` in cycles per pixel).
    """
    if not (0 < lo_px <= hi_px):
        raise InputError(f"band_noise: need 0 < lo_px <= hi_px, got {lo_px}, {hi_px}")
    white = rng.standard_normal((h, w))
    F = np.fft.rfft2(white)
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    lo_f, hi_f = 1.0 / hi_px, 1.0 / lo_px
    x_lo = np.clip(np.log2(f / lo_f) + 1.0, 0.0, 1.0)  # 0 at lo_f/2 -> 1 at lo_f
    x_hi = np.clip(1.0 - np.log2(f / hi_f), 0.0, 1.0)  # 1 at hi_f -> 0 at 2 hi_f
    s = (0.5 - 0.5 * np.cos(np.pi * x_lo)) * (0.5 - 0.5 * np.cos(np.pi * x_hi))
    A = f ** (-beta) * s
    A[0, 0] = 0.0
    n = np.fft.irfft2(F * A, s=(h, w))
    sd = n.std()
    return ((n - n.mean()) / (sd if sd > 0 else 1.0)).astype(np.float32)


def to_u8(img: np.ndarray) -> np.ndarray:
    """Clip to [0, 1] and round to uint8."""
    return np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)


def png_bytes(img: np.ndarray) -> bytes:
    """PNG bytes of an ``(h,w,3)`` RGB (float in [0,1] or uint8) image, maximum compression."""
    import cv2

    u8 = img if img.dtype == np.uint8 else to_u8(img)
    bgr = u8[..., ::-1] if u8.ndim == 3 else u8
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(bgr), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:  # pragma: no cover - OpenCV always encodes a valid array
        raise InputError("png_bytes: OpenCV could not encode the image")
    return buf.tobytes()


def hdr_bytes(img: np.ndarray) -> bytes:
    """Radiance RGBE (``.hdr``) bytes of a float ``(h,w,3)`` RGB image (linear radiance)."""
    import cv2

    ok, buf = cv2.imencode(".hdr", np.ascontiguousarray(img[..., ::-1].astype(np.float32)))
    if not ok:  # pragma: no cover
        raise InputError("hdr_bytes: OpenCV could not encode the image")
    return buf.tobytes()


# ----------------------------------------------------------------------------- helpers

def _grid(h: int, w: int, texel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Metric coordinates of texel centres: ``x`` across (columns), ``y`` up (row 0 is the top)."""
    x = (np.arange(w) + 0.5) * texel_m
    y = (h - np.arange(h) - 0.5) * texel_m
    return np.broadcast_to(x[None, :], (h, w)), np.broadcast_to(y[:, None], (h, w))


def _smooth_step(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _rect_mask(x, y, x0, x1, y0, y1, soft):
    """Soft-edged rectangle mask (1 inside, 0 outside, ``soft`` metres transition)."""
    return (_smooth_step(x0 - soft, x0 + soft, x) * (1 - _smooth_step(x1 - soft, x1 + soft, x))
            * _smooth_step(y0 - soft, y0 + soft, y) * (1 - _smooth_step(y1 - soft, y1 + soft, y)))


def _mix(a, b, m):
    m = m[..., None] if m.ndim == 2 else m
    return a * (1.0 - m) + b * m


def _color(c, h, w):
    return np.broadcast_to(np.asarray(c, dtype=np.float32), (h, w, 3)).copy()


def _bricks(rng, x, y, bw, bh, mortar, base, var, mortar_col):
    """Running-bond bricks: per-brick colour jitter ``var`` around ``base``; mortar lines ``mortar`` [m]."""
    row = np.floor(y / bh).astype(np.int64)
    xs = x + (row % 2) * bw * 0.5
    col = np.floor(xs / bw).astype(np.int64)
    fx = xs - col * bw
    fy = y - row * bh
    table = rng.uniform(-1.0, 1.0, size=(4096, 3)).astype(np.float32)
    idx = (row * 7919 + col * 104729) % 4096
    jit = table[idx]
    col_b = np.asarray(base, np.float32) * (1.0 + var * jit[..., :1]) + 0.03 * var * jit
    m = np.maximum(1 - _smooth_step(0, mortar, np.minimum(fx, bw - fx)),
                   1 - _smooth_step(0, mortar, np.minimum(fy, bh - fy)))
    return _mix(col_b, np.asarray(mortar_col, np.float32), m), m


# ----------------------------------------------------------------------------- facades

_STYLES = {
    # name: base colour (sRGB), kind, bay width [m], window size (w, h) [m], sill height [m], frame colour
    "brick_red": ((0.55, 0.27, 0.20), "brick", 2.0, (1.1, 1.5), 0.9, (0.88, 0.86, 0.80)),
    "plaster_ochre": ((0.80, 0.66, 0.45), "plaster", 8.0 / 3.0, (1.2, 1.6), 0.85, (0.35, 0.40, 0.30)),
    "concrete_grey": ((0.62, 0.62, 0.60), "panel", 4.0, (3.2, 1.3), 1.0, (0.25, 0.26, 0.28)),
    "brick_yellow": ((0.76, 0.62, 0.40), "brick", 2.0, (1.0, 1.6), 0.85, (0.95, 0.95, 0.93)),
    "stucco_pink": ((0.83, 0.55, 0.50), "plaster", 2.0, (0.9, 1.7), 0.8, (0.20, 0.38, 0.25)),
    "stucco_terracotta": ((0.72, 0.40, 0.28), "plaster", 8.0 / 3.0, (1.0, 1.8), 0.8, (0.85, 0.83, 0.78)),
    "stucco_cream": ((0.88, 0.80, 0.64), "plaster", 2.0, (0.9, 1.6), 0.8, (0.25, 0.42, 0.30)),
    "damaged_concrete": ((0.55, 0.55, 0.53), "panel", 8.0 / 3.0, (1.8, 1.4), 1.0, (0.20, 0.20, 0.21)),
    "damaged_brick": ((0.50, 0.30, 0.24), "brick", 2.0, (1.1, 1.5), 0.9, (0.40, 0.38, 0.36)),
}


def facade_atlas(rng: np.random.Generator, styles, *, style_width_m: float = 8.0, floor_m: float = 3.0,
                 floors: int = 2, texel_m: float = 0.025, damage: float = 0.0, arched: bool = False) -> np.ndarray:
    """Facade atlas: ``len(styles)`` facade styles side by side, each ``style_width_m`` wide, ``floors`` storeys tall.

    The tile is ``len(styles) * style_width_m`` by ``floors * floor_m`` metres (periodic both ways;
    v = 0 at the bottom of a storey). Each style has a wall finish (bricks, plaster, concrete panels),
    a regular window grid with frames, sills and glass reflections, a cornice line per storey, and
    stains and streaks; ``damage`` in [0, 1] adds broken (black) windows, cracks and soot;
    ``arched`` gives round-topped windows with shutters (Venice).

    Returns
    -------
    (H, W, 3) float32 sRGB image, ``H = floors*floor_m/texel_m``, ``W = len(styles)*style_width_m/texel_m``.
    """
    unknown = [s for s in styles if s not in _STYLES]
    if unknown:
        raise InputError(f"facade_atlas: unknown styles {unknown}; choose from {sorted(_STYLES)}")
    sw = int(round(style_width_m / texel_m))
    H = int(round(floors * floor_m / texel_m))
    parts = []
    for name in styles:
        base, kind, bay, (ww, wh), sill, frame_col = _STYLES[name]
        x, y = _grid(H, sw, texel_m)
        h, w = x.shape
        base = np.asarray(base, np.float32)
        # --- wall finish
        if kind == "brick":
            wall, _ = _bricks(rng, x, y, 0.25, 0.075, 0.012, base, 0.18, (0.72, 0.70, 0.66))
        elif kind == "plaster":
            n1 = band_noise(rng, h, w, 2.0, 40.0, 0.8)
            wall = _color(base, h, w) * (1.0 + 0.06 * n1[..., None])
            # peeling patches exposing brick
            peel = band_noise(rng, h, w, 8.0, 120.0, 1.5)
            pm = _smooth_step(1.3, 1.5, peel)
            brick, _ = _bricks(rng, x, y, 0.25, 0.075, 0.012, (0.58, 0.32, 0.24), 0.2, (0.70, 0.66, 0.60))
            wall = _mix(wall, brick, pm)
        else:  # concrete panels
            n1 = band_noise(rng, h, w, 2.0, 30.0, 0.7)
            wall = _color(base, h, w) * (1.0 + 0.07 * n1[..., None])
            pw, ph = bay / 2.0, floor_m / 2.0
            fx = np.mod(x, pw)
            fy = np.mod(y, ph)
            joint = np.maximum(1 - _smooth_step(0, 0.02, np.minimum(fx, pw - fx)),
                               1 - _smooth_step(0, 0.02, np.minimum(fy, ph - fy)))
            wall = _mix(wall, base * 0.55, joint)
        # --- windows: a grid with bays of width `bay`, one window per bay and storey
        fxw = np.mod(x, bay) - bay / 2.0
        fyw = np.mod(y, floor_m)
        storey = np.floor(y / floor_m).astype(np.int64)
        bay_i = np.floor(x / bay).astype(np.int64)
        win_top = sill + wh
        in_win = _rect_mask(fxw, fyw, -ww / 2, ww / 2, sill, win_top, texel_m * 0.6)
        if arched:
            r = ww / 2.0
            dy = fyw - (win_top - r)
            arch = 1 - _smooth_step(r - texel_m, r + texel_m, np.hypot(fxw, np.maximum(dy, 0.0)))
            in_win = _rect_mask(fxw, fyw, -ww / 2, ww / 2, sill, win_top - r, texel_m * 0.6)
            in_win = np.maximum(in_win, arch * _smooth_step(win_top - r - texel_m, win_top - r, fyw))
        fr = 0.06
        in_glass = _rect_mask(fxw, fyw, -ww / 2 + fr, ww / 2 - fr, sill + fr, win_top - fr, texel_m * 0.5)
        if arched:
            r = ww / 2.0 - fr
            dy = fyw - (win_top - fr - r)
            arch_g = 1 - _smooth_step(r - texel_m, r + texel_m, np.hypot(fxw, np.maximum(dy, 0.0)))
            in_glass = np.minimum(in_win, np.maximum(
                _rect_mask(fxw, fyw, -ww / 2 + fr, ww / 2 - fr, sill + fr, win_top - fr - r, texel_m * 0.5),
                arch_g * _smooth_step(win_top - fr - r - texel_m, win_top - fr - r, fyw)))
        # glass: dark, with a diagonal sky reflection gradient and mullions; per-window variation
        tab = rng.uniform(0.0, 1.0, size=(256, 4)).astype(np.float32)
        wid = (storey * 31 + bay_i * 17) % 256
        wv = tab[wid]
        refl = 0.5 + 0.5 * np.sin((fxw * 1.3 + fyw * 0.8) * 2.5 + wv[..., 0] * 6.0)
        glass = (np.asarray((0.16, 0.20, 0.25), np.float32) + 0.12 * refl[..., None]
                 + 0.05 * wv[..., 1:2])
        # curtains in some windows (lighter, soft folds)
        curtain = (wv[..., 2] > 0.6).astype(np.float32) * _smooth_step(0.0, 0.05, np.abs(fxw) - ww * 0.1)
        folds = 0.5 + 0.5 * np.sin(fxw * 40.0)
        glass = _mix(glass, np.asarray((0.75, 0.70, 0.62), np.float32) * (0.8 + 0.2 * folds[..., None]),
                     curtain * 0.85)
        mull = np.maximum(1 - _smooth_step(0.0, 0.025, np.abs(fxw)),
                          1 - _smooth_step(0.0, 0.025, np.abs(fyw - (sill + wh * 0.62))))
        glass = _mix(glass, np.asarray(frame_col, np.float32), mull)
        if damage > 0:
            broken = (wv[..., 3] < damage * 0.6).astype(np.float32)
            glass = _mix(glass, np.asarray((0.03, 0.03, 0.03), np.float32), broken)
        win = _mix(np.asarray(frame_col, np.float32) * np.ones_like(wall), glass, in_glass)
        if arched:
            # shutters either side of the window
            sh = (_rect_mask(np.abs(fxw), fyw, ww / 2 + 0.02, ww / 2 + 0.02 + ww / 2, sill, win_top - 0.1, texel_m)
                  * (wv[..., 1:2][..., 0] > 0.35))
            slats = 0.75 + 0.25 * (np.mod(fyw, 0.08) > 0.04)
            wall = _mix(wall, np.asarray(frame_col, np.float32) * slats[..., None], sh)
        img = _mix(wall, win, in_win)
        # sills (light stone) and storey cornice
        sill_m = _rect_mask(fxw, fyw, -ww / 2 - 0.08, ww / 2 + 0.08, sill - 0.08, sill, texel_m * 0.5)
        img = _mix(img, np.asarray((0.85, 0.83, 0.78), np.float32), sill_m)
        corn = _rect_mask(x, fyw, -1.0, style_width_m + 1.0, floor_m - 0.18, floor_m - 0.05, texel_m * 0.5)
        img = _mix(img, base * 0.75 + 0.15, corn)
        # stains: low-frequency darkening + vertical streaks under windows
        st = band_noise(rng, h, w, 20.0, 200.0, 1.3)
        streak_n = band_noise(rng, h, 1 * w, 3.0, 12.0, 0.5)
        below = _smooth_step(0.0, 0.3, sill - fyw) * (np.abs(fxw) < ww / 2) * _smooth_step(-1.2, 0.0, fyw - sill + 1.2)
        streak = np.clip(0.5 + 0.5 * streak_n, 0, 1) * below
        dark = 1.0 - 0.10 * np.clip(st, -2, 2) - 0.18 * streak
        if damage > 0:
            soot = _smooth_step(0.5, 2.0, band_noise(rng, h, w, 10.0, 150.0, 1.2)) * damage
            dark = dark * (1.0 - 0.55 * soot)
            crack_n = band_noise(rng, h, w, 3.0, 60.0, 1.0)
            crack = (1 - _smooth_step(0.0, 0.06, np.abs(crack_n))) * _smooth_step(0.3, 1.0, band_noise(rng, h, w, 20, 200, 1.0))
            dark = dark * (1.0 - 0.6 * crack * damage)
        fine = band_noise(rng, h, w, 2.0, 8.0, 0.5)
        img = img * (dark * (1.0 + 0.04 * fine))[..., None]
        parts.append(img)
    return np.concatenate(parts, axis=1).astype(np.float32)


def shopfronts(rng: np.random.Generator, width_m: float = 16.0, height_m: float = 3.0, texel_m: float = 0.025,
               damage: float = 0.0) -> np.ndarray:
    """Ground-floor shop fronts: display windows with goods, doors, sign boards with lettering, frames.

    The tile is ``width_m`` x ``height_m`` (one storey; periodic horizontally), split into shops of
    2-5 m, each with a sign band at the top, a door and display windows whose contents are random
    coloured shapes (0.05-0.5 m). ``damage`` boards up or blackens some shops.
    """
    W = int(round(width_m / texel_m))
    H = int(round(height_m / texel_m))
    x, y = _grid(H, W, texel_m)
    img = _color((0.55, 0.53, 0.50), H, W) * (1.0 + 0.05 * band_noise(rng, H, W, 2.0, 30.0, 0.8))[..., None]
    cuts = [0.0]
    while cuts[-1] < width_m - 2.0:
        cuts.append(min(cuts[-1] + float(rng.uniform(2.0, 5.0)), width_m))
    cuts[-1] = width_m
    goods = band_noise(rng, H, W, 2.0, 20.0, 0.6)
    goods2 = band_noise(rng, H, W, 4.0, 12.0, 0.3)
    for a, b in zip(cuts[:-1], cuts[1:]):
        frame = np.asarray(rng.uniform(0.1, 0.9, size=3), np.float32) * 0.7
        sign = np.asarray(rng.uniform(0.2, 1.0, size=3), np.float32)
        inside = _rect_mask(x, y, a + 0.08, b - 0.08, 0.15, 2.95, texel_m * 0.5)
        img = _mix(img, frame * np.ones_like(img), inside)
        # sign band with "lettering" (short dark strokes)
        sb = _rect_mask(x, y, a + 0.2, b - 0.2, 2.45, 2.85, texel_m * 0.5)
        img = _mix(img, sign * np.ones_like(img), sb)
        nl = int((b - a - 0.8) / 0.16)
        for k in range(max(nl, 0)):
            if rng.uniform() < 0.8:
                lx = a + 0.4 + k * 0.16
                img = _mix(img, sign * 0.2 * np.ones_like(img),
                           _rect_mask(x, y, lx, lx + 0.1, 2.55, 2.55 + float(rng.uniform(0.12, 0.2)), texel_m * 0.4))
        # door and display windows
        door_x = a + float(rng.uniform(0.3, max(0.31, b - a - 1.3)))
        door = _rect_mask(x, y, door_x, door_x + 0.95, 0.15, 2.3, texel_m * 0.5)
        win = _rect_mask(x, y, a + 0.2, b - 0.2, 0.6, 2.3, texel_m * 0.5) * (1.0 - door)
        glass = np.asarray((0.20, 0.23, 0.26), np.float32) + 0.1 * (0.5 + 0.5 * np.sin((x * 1.1 + y * 0.7) * 3.0))[..., None]
        tint = np.asarray(rng.uniform(0.2, 0.9, size=3), np.float32)
        stuff = _smooth_step(0.3, 0.6, goods)[..., None] * (tint * (0.7 + 0.3 * goods2[..., None]))
        content = glass * (1 - _smooth_step(0.3, 0.6, goods)[..., None]) + stuff * 0.9
        if damage > 0 and rng.uniform() < damage:
            if rng.uniform() < 0.5:  # boarded up
                planks = 0.75 + 0.25 * (np.mod(y, 0.2) > 0.1)
                content = np.asarray((0.55, 0.42, 0.28), np.float32) * planks[..., None] * np.ones_like(img)
            else:
                content = np.asarray((0.03, 0.03, 0.03), np.float32) * np.ones_like(img)
        img = _mix(img, content, win)
        img = _mix(img, np.asarray((0.15, 0.14, 0.13), np.float32) * np.ones_like(img), door * 0.9)
        mull = (1 - _smooth_step(0.0, 0.03, np.abs(np.mod(x - a, 1.2) - 0.6))) * win
        img = _mix(img, frame * np.ones_like(img), mull)
    grime = band_noise(rng, H, W, 10.0, 120.0, 1.2)
    return (img * (1.0 - 0.08 * np.clip(grime, -2, 2))[..., None]).astype(np.float32)


# ----------------------------------------------------------------------------- ground

def asphalt(rng: np.random.Generator, size_m: float = 8.0, texel_m: float = 0.016, base=(0.36, 0.36, 0.37),
            patches: bool = True) -> np.ndarray:
    """Asphalt: aggregate speckle (2-8 texels), tar patches and cracks (0.2-3 m), wear (1-8 m)."""
    n = int(round(size_m / texel_m))
    agg = band_noise(rng, n, n, 2.0, 6.0, 0.3)
    grit = band_noise(rng, n, n, 6.0, 16.0, 0.5)
    mid = band_noise(rng, n, n, 10.0, 80.0, 1.0)
    big = band_noise(rng, n, n, 60.0, n, 1.5)
    v = 1.0 + 0.13 * agg + 0.10 * grit + 0.08 * mid + 0.08 * big
    pebble = _smooth_step(1.6, 2.2, band_noise(rng, n, n, 2.0, 4.0, 0.0))
    v = v + 0.25 * pebble
    img = _color(base, n, n) * v[..., None]
    if patches:
        p = _smooth_step(1.0, 1.15, band_noise(rng, n, n, 40.0, 300.0, 2.0))
        img = _mix(img, img * 0.72, p)
        c = band_noise(rng, n, n, 4.0, 100.0, 1.0)
        crack = (1 - _smooth_step(0.0, 0.05, np.abs(c))) * _smooth_step(0.6, 1.2, band_noise(rng, n, n, 50, 400, 1.0))
        img = img * (1.0 - 0.5 * crack)[..., None]
        # a manhole cover near the centre
        x, y = _grid(n, n, texel_m)
        r = np.hypot(x - size_m * 0.3, y - size_m * 0.7)
        disc = 1 - _smooth_step(0.30, 0.32, r)
        ring = (1 - _smooth_step(0.0, 0.02, np.abs(r - 0.31)))
        grid = 0.5 + 0.5 * (np.sign(np.sin(x * 40.0)) * np.sign(np.sin(y * 40.0)))
        img = _mix(img, np.asarray((0.22, 0.21, 0.20), np.float32) * (0.8 + 0.3 * grid[..., None]), disc)
        img = img * (1.0 - 0.5 * ring)[..., None]
    return img.astype(np.float32)


def pavers(rng: np.random.Generator, size_m: float = 6.0, texel_m: float = 0.016, tile=(0.4, 0.4),
           base=(0.66, 0.64, 0.60), var: float = 0.12) -> np.ndarray:
    """Sidewalk pavers: running-bond slabs with dark joints, per-slab tint, stains and gum spots."""
    n = int(round(size_m / texel_m))
    x, y = _grid(n, n, texel_m)
    img, _ = _bricks(rng, x, y, tile[0], tile[1], 0.012, base, var, (0.30, 0.29, 0.28))
    fine = band_noise(rng, n, n, 2.0, 8.0, 0.3)
    st = band_noise(rng, n, n, 30.0, n, 1.5)
    spots = _smooth_step(2.0, 2.4, band_noise(rng, n, n, 2.0, 6.0, 0.0))
    img = img * (1.0 + 0.05 * fine - 0.10 * np.clip(st, -2, 2))[..., None] * (1.0 - 0.4 * spots)[..., None]
    return img.astype(np.float32)


def stone(rng: np.random.Generator, size_m: float = 4.0, texel_m: float = 0.016, base=(0.70, 0.68, 0.64),
          algae: bool = False) -> np.ndarray:
    """Large stone blocks (curbs, plinths, quays); ``algae`` darkens/greens the lower part (Venice waterline).

    With ``algae`` the tile is not periodic vertically in look (the band covers ``y < 0.2 size_m``,
    a ragged edge); map the waterline to ``y`` of about ``0.15 size_m``.
    """
    n = int(round(size_m / texel_m))
    x, y = _grid(n, n, texel_m)
    img, _ = _bricks(rng, x, y, 0.9, 0.45, 0.01, base, 0.08, (0.45, 0.44, 0.42))
    n1 = band_noise(rng, n, n, 2.0, 40.0, 0.9)
    img = img * (1.0 + 0.07 * n1)[..., None]
    if algae:
        band = 1 - _smooth_step(0.2 * size_m, 0.24 * size_m, y + 0.12 * band_noise(rng, n, n, 10, 200, 1.5))
        img = _mix(img, np.asarray((0.20, 0.25, 0.15), np.float32) * (1.0 + 0.2 * n1[..., None]), band * 0.85)
    return img.astype(np.float32)


def paint(rng: np.random.Generator, size_m: float = 2.0, texel_m: float = 0.016) -> np.ndarray:
    """Worn white road paint (for marking quads): white with asphalt showing through."""
    n = int(round(size_m / texel_m))
    wear = _smooth_step(0.8, 1.6, band_noise(rng, n, n, 3.0, 40.0, 0.8))
    fine = band_noise(rng, n, n, 2.0, 6.0, 0.2)
    img = _mix(_color((0.90, 0.90, 0.86), n, n), _color((0.40, 0.40, 0.40), n, n), wear * 0.8)
    return (img * (1.0 + 0.05 * fine)[..., None]).astype(np.float32)


def water(rng: np.random.Generator, size_m: float = 8.0, texel_m: float = 0.03) -> np.ndarray:
    """Murky canal water (diffuse stand-in): green-grey with ripples and floating specks."""
    n = int(round(size_m / texel_m))
    r1 = band_noise(rng, n, n, 3.0, 30.0, 0.8)
    r2 = band_noise(rng, n, n, 30.0, n, 1.2)
    rip = 0.5 + 0.5 * np.tanh(1.5 * r1)
    img = _color((0.20, 0.30, 0.27), n, n) * (0.75 + 0.5 * rip[..., None]) * (1.0 + 0.15 * r2[..., None])
    specks = _smooth_step(2.2, 2.6, band_noise(rng, n, n, 2.0, 5.0, 0.0))
    return _mix(img, _color((0.6, 0.62, 0.55), n, n), specks).astype(np.float32)


def rubble(rng: np.random.Generator, size_m: float = 6.0, texel_m: float = 0.02) -> np.ndarray:
    """Dusty ground / debris: gravel, broken concrete fragments, brick shards, dark dust."""
    n = int(round(size_m / texel_m))
    x, y = _grid(n, n, texel_m)
    g = band_noise(rng, n, n, 2.0, 8.0, 0.3)
    m = band_noise(rng, n, n, 8.0, 60.0, 1.0)
    b = band_noise(rng, n, n, 60.0, n, 1.5)
    img = _color((0.52, 0.49, 0.45), n, n) * (1.0 + 0.15 * g + 0.10 * m + 0.10 * b)[..., None]
    frag = _smooth_step(1.2, 1.4, band_noise(rng, n, n, 6.0, 25.0, 0.5))
    img = _mix(img, _color((0.70, 0.69, 0.66), n, n) * (1.0 + 0.1 * g[..., None]), frag)
    shard = _smooth_step(1.5, 1.7, band_noise(rng, n, n, 4.0, 15.0, 0.5))
    img = _mix(img, _color((0.55, 0.28, 0.20), n, n), shard)
    dust = _smooth_step(0.5, 1.5, band_noise(rng, n, n, 20.0, 200.0, 1.2))
    return (img * (1.0 - 0.35 * dust)[..., None]).astype(np.float32)


def roof(rng: np.random.Generator, size_m: float = 8.0, texel_m: float = 0.04) -> np.ndarray:
    """Roof / generic concrete: grey with tar joints and weathering."""
    n = int(round(size_m / texel_m))
    x, y = _grid(n, n, texel_m)
    img, _ = _bricks(rng, x, y, 2.0, 1.0, 0.03, (0.48, 0.47, 0.46), 0.1, (0.2, 0.2, 0.2))
    w = band_noise(rng, n, n, 4.0, n, 1.2)
    return (img * (1.0 + 0.12 * w)[..., None]).astype(np.float32)


# ----------------------------------------------------------------------------- sky

#: the shipped worlds' sun: irradiance at normal incidence (per channel: times SUN_RGB)
SUN_IRRADIANCE = 4.0
SUN_RGB = (1.0, 0.96, 0.90)


def sky_envmap(width: int = 1024, height: int = 512, *, sky_rgb=(0.42, 0.52, 0.68), sun_radius_deg: float = 1.0,
               sun_irradiance: float = SUN_IRRADIANCE, sun_rgb=SUN_RGB, aureole: float = 1.5,
               aureole_deg: float = 8.0) -> np.ndarray:
    """Lat-long sky with the sun disc at the map's pole (local +Y, row 0), linear radiance ``(h,w,3)`` float32.

    Rotating the emitter (``to_world``) moves the sun anywhere while the rest of the sky stays the
    same (it is symmetric about the pole): a uniform sky of radiance ``sky_rgb``, a circumsolar glow
    ``aureole * sky * exp(-theta / aureole_deg)``, and a disc of angular radius ``sun_radius_deg``
    with radiance ``L = E / Omega``, ``Omega = 2 pi (1 - cos r)``, so it delivers irradiance
    ``sun_irradiance`` at normal incidence (per channel scaled by ``sun_rgb``); ``sun_irradiance = 0`` gives
    the sky alone (no disc), as the shipped worlds use it next to a ``directional`` sun.

    Row ``i`` covers polar angles ``[i, i+1] * 180 / height`` degrees from the pole. The disc's rows
    are weighted by their covered fraction, so its integral is exact to the texel.
    """
    th_edges = np.linspace(0.0, np.pi, height + 1)
    r = np.radians(sun_radius_deg)
    # fraction of each row (a ring between th_edges) inside the disc, by solid angle
    c0, c1 = np.cos(th_edges[:-1]), np.cos(th_edges[1:])
    ring = c0 - c1
    inside = np.clip(c0 - np.maximum(c1, np.cos(r)), 0.0, None) / ring
    if sun_irradiance == 0.0:  # sky only (the shipped worlds' sun is a separate directional emitter)
        inside = np.zeros_like(inside)
    omega = 2.0 * np.pi * (1.0 - np.cos(r))
    L_sun = sun_irradiance / omega
    th_c = 0.5 * (th_edges[:-1] + th_edges[1:])
    glow = aureole * np.exp(-np.degrees(th_c) / aureole_deg)
    sky = np.asarray(sky_rgb, np.float64)[None, :] * (1.0 + glow[:, None])
    rows = sky * (1.0 - inside[:, None]) + inside[:, None] * L_sun * np.asarray(sun_rgb)[None, :]
    return np.broadcast_to(rows[:, None, :], (height, width, 3)).astype(np.float32).copy()
