"""Pixel-level kernels of the built-in VO: bilinear sampling, the Huber norm, the image pyramid, pixel selection
and pattern sampling (conventions: :mod:`bslam.dso.builtin.kernels`)."""

from __future__ import annotations

import numpy as np
from numba import njit

#: The 8-pixel residual pattern of the paper (Fig. 4), offsets (du, dv) in pixels.
PATTERN = np.array(
    [[0, -2], [-1, -1], [1, -1], [-2, 0], [0, 0], [2, 0], [-1, 1], [0, 2]], dtype=np.float64
)

# margin [px] kept from the image border for a pattern pixel centre (bilinear + gradient support)
BORDER = 2.0


@njit(cache=True, nogil=True)
def sample3(img, u, v):
    """Bilinear sample of ``img (H,W,3)`` at index coordinates ``(u, v)`` -> (I, gu, gv).

    ``I(u,v) = sum_ij w_ij I_ij`` with ``w = (1-du)(1-dv), du(1-dv), (1-du)dv, du dv``.
    The caller guarantees ``0 <= u < W-1`` and ``0 <= v < H-1``.
    """
    iu = int(u)
    iv = int(v)
    du = u - iu
    dv = v - iv
    w00 = (1.0 - du) * (1.0 - dv)
    w10 = du * (1.0 - dv)
    w01 = (1.0 - du) * dv
    w11 = du * dv
    i0 = w00 * img[iv, iu, 0] + w10 * img[iv, iu + 1, 0] + w01 * img[iv + 1, iu, 0] + w11 * img[iv + 1, iu + 1, 0]
    i1 = w00 * img[iv, iu, 1] + w10 * img[iv, iu + 1, 1] + w01 * img[iv + 1, iu, 1] + w11 * img[iv + 1, iu + 1, 1]
    i2 = w00 * img[iv, iu, 2] + w10 * img[iv, iu + 1, 2] + w01 * img[iv + 1, iu, 2] + w11 * img[iv + 1, iu + 1, 2]
    return i0, i1, i2


@njit(cache=True, nogil=True)
def sample1(img, u, v):
    """Bilinear sample of channel 0 (intensity) only."""
    iu = int(u)
    iv = int(v)
    du = u - iu
    dv = v - iv
    return ((1.0 - du) * (1.0 - dv) * img[iv, iu, 0] + du * (1.0 - dv) * img[iv, iu + 1, 0]
            + (1.0 - du) * dv * img[iv + 1, iu, 0] + du * dv * img[iv + 1, iu + 1, 0])


@njit(cache=True, nogil=True)
def inside(u, v, w, h, margin):
    return u >= margin and v >= margin and u < w - 1.0 - margin and v < h - 1.0 - margin


@njit(cache=True, nogil=True)
def huber_weight(r, k):
    a = abs(r)
    return 1.0 if a <= k else k / a


@njit(cache=True, nogil=True)
def huber_energy(r, k):
    a = abs(r)
    return r * r if a <= k else 2.0 * k * a - k * k


@njit(cache=True, nogil=True)
def make_image3(img):
    """``[I, dI/du, dI/dv]`` with central differences (one-sided zero at the border)."""
    h, w = img.shape
    out = np.zeros((h, w, 3), dtype=np.float32)
    for y in range(h):
        for x in range(w):
            out[y, x, 0] = img[y, x]
            if 0 < x < w - 1:
                out[y, x, 1] = 0.5 * (img[y, x + 1] - img[y, x - 1])
            if 0 < y < h - 1:
                out[y, x, 2] = 0.5 * (img[y + 1, x] - img[y - 1, x])
    return out


@njit(cache=True, nogil=True)
def downsample2(img):
    """2x2 box average: ``I_{l+1}(i,j) = mean(I_l(2i..2i+1, 2j..2j+1))`` (odd edge dropped)."""
    h, w = img.shape
    h2 = h // 2
    w2 = w // 2
    out = np.empty((h2, w2), dtype=np.float32)
    for y in range(h2):
        for x in range(w2):
            out[y, x] = 0.25 * (img[2 * y, 2 * x] + img[2 * y, 2 * x + 1] + img[2 * y + 1, 2 * x]
                                + img[2 * y + 1, 2 * x + 1])
    return out


@njit(cache=True, nogil=True)
def select_pixels(img3, block_thresh, cell, lvl_img3_1, lvl_img3_2, thr_factor, margin):
    """Gradient-based pixel selection over a grid of ``cell x cell`` cells (paper, sec. 3.2).

    In each cell, the pixel with the largest squared gradient ``|∇I|^2`` above the local
    threshold ``block_thresh[y//32, x//32]`` (region-adaptive) is taken. If none passes, the
    cell is searched on pyramid level 1 and then 2 (cells of the same size in level-0 pixels)
    with the threshold multiplied by ``thr_factor`` per level, so that weak but existing
    structure is still represented. Returns ``(M, 3)`` rows ``(u, v, level_found)`` in level-0
    index coordinates.
    """
    h, w = img3.shape[0], img3.shape[1]
    ncx = (w + cell - 1) // cell
    ncy = (h + cell - 1) // cell
    out = np.zeros((ncx * ncy, 3), dtype=np.float64)
    n = 0
    for cy in range(ncy):
        for cx in range(ncx):
            best = -1.0
            bu = -1
            bv = -1
            for y in range(cy * cell, min(h, (cy + 1) * cell)):
                if y < margin or y >= h - margin:
                    continue
                for x in range(cx * cell, min(w, (cx + 1) * cell)):
                    if x < margin or x >= w - margin:
                        continue
                    g2 = img3[y, x, 1] * img3[y, x, 1] + img3[y, x, 2] * img3[y, x, 2]
                    th = block_thresh[y // 32, x // 32]
                    if g2 > th and g2 > best:
                        best = g2
                        bu = x
                        bv = y
            if bu >= 0:
                out[n, 0] = bu
                out[n, 1] = bv
                out[n, 2] = 0
                n += 1
                continue
            # coarser levels: one candidate per cell, lower threshold
            for lvl in range(1, 3):
                im = lvl_img3_1 if lvl == 1 else lvl_img3_2
                s = 1 << lvl
                hl, wl = im.shape[0], im.shape[1]
                fac = thr_factor ** lvl
                best = -1.0
                for y in range((cy * cell) // s, min(hl, ((cy + 1) * cell) // s)):
                    for x in range((cx * cell) // s, min(wl, ((cx + 1) * cell) // s)):
                        u0 = (x + 0.5) * s - 0.5
                        v0 = (y + 0.5) * s - 0.5
                        if u0 < margin or v0 < margin or u0 >= w - margin or v0 >= h - margin:
                            continue
                        g2 = im[y, x, 1] * im[y, x, 1] + im[y, x, 2] * im[y, x, 2]
                        th = block_thresh[min(int(v0) // 32, block_thresh.shape[0] - 1),
                                          min(int(u0) // 32, block_thresh.shape[1] - 1)] * fac
                        if g2 > th and g2 > best:
                            best = g2
                            bu = x
                            bv = y
                if bu >= 0:
                    # place at the strongest level-0 gradient inside the coarse pixel
                    best0 = -1.0
                    pu = 0
                    pv = 0
                    for y in range(bv * s, bv * s + s):
                        for x in range(bu * s, bu * s + s):
                            if x < margin or y < margin or x >= w - margin or y >= h - margin:
                                continue
                            g2 = img3[y, x, 1] * img3[y, x, 1] + img3[y, x, 2] * img3[y, x, 2]
                            if g2 > best0:
                                best0 = g2
                                pu = x
                                pv = y
                    if best0 >= 0:
                        out[n, 0] = pu
                        out[n, 1] = pv
                        out[n, 2] = lvl
                        n += 1
                    break
    return out[:n]


@njit(cache=True, nogil=True)
def sample_pattern(img3, u, v, pattern):
    """Pattern intensities ``(N,P)`` and squared gradients ``(N,P)`` of points ``u, v`` in ``img3``.

    Points whose pattern leaves the image get NaN.
    """
    n = u.shape[0]
    p = pattern.shape[0]
    h, w = img3.shape[0], img3.shape[1]
    vals = np.empty((n, p), dtype=np.float64)
    g2 = np.empty((n, p), dtype=np.float64)
    for i in range(n):
        for k in range(p):
            uu = u[i] + pattern[k, 0]
            vv = v[i] + pattern[k, 1]
            if inside(uu, vv, w, h, 0.0):
                a, gu, gv = sample3(img3, uu, vv)
                vals[i, k] = a
                g2[i, k] = gu * gu + gv * gv
            else:
                vals[i, k] = np.nan
                g2[i, k] = np.nan
    return vals, g2
