"""Compiled (numba) inner loops of the built-in direct sparse odometry.

Conventions used by every kernel
--------------------------------
* Images are float32 arrays ``(H, W, 3)`` holding ``[I, dI/du, dI/dv]`` per pixel ("image3").
* Pixel coordinates are *index* coordinates: pixel ``(i, j)`` (column, row) has its centre at
  ``(i, j)`` (the camera's continuous coordinates minus 0.5). Intrinsics passed to kernels use the
  same convention.
* A point is its host pixel ``(u, v)`` and inverse depth ``rho`` [1/VO unit]. Its 3D position in
  the host frame is ``X_h = ray(u, v) / rho`` with ``ray = ((u-cx)/fx, (v-cy)/fy, 1)``.
* Relative poses ``T_th = (R, t)`` map host-camera points into the target camera. Since
  ``X_t = R X_h + t = (R ray + t rho) / rho``, the projection only needs ``q = R ray + t rho``.
* Pose increments are left-multiplicative twists ``xi = (v, w)`` (translation first):
  ``T <- exp(xi) T``.
* Brightness model (paper, eq. 4): ``r = I_t[p'] - b_t - A (I_h[p] - b_h)`` with
  ``A = (t_t e^{a_t}) / (t_h e^{a_h})`` (``t`` = exposure times).
* Huber norm with threshold ``k``: ``||r||_k = r^2`` if ``|r| <= k`` else ``2k|r| - k^2``; its
  IRLS weight is ``min(1, k/|r|)``.

All loops are sequential (deterministic summation order).
"""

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


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def track_accumulate(img3, u, v, rho, ref_vals, ref_w, pattern, R, t, fx, fy, cx, cy, A, B, huber, cutoff):
    """Gauss-Newton system of the frame-to-keyframe alignment on one pyramid level.

    Residual per pattern pixel ``k`` of point ``i`` (reference frame = newest keyframe):
    ``r = I_new(pi(R ray_k + t rho_i)) - A ref_vals[i,k] - B`` with unknowns
    ``(xi (6), alpha = log A, beta = B)``:
    ``dr/dxi = [gu, gv] . d(u,v)/dxi``, ``dr/dalpha = -A ref``, ``dr/dbeta = -1``.

    Points whose mean Huber energy per pattern pixel exceeds ``cutoff^2`` are outliers: they add
    ``cutoff^2`` per pixel to the energy and nothing to the system.

    Returns ``H (8,8)``, ``g (8)``, energy, n_inlier_points, n_outlier_points, n_visible_points.
    """
    n = u.shape[0]
    p = pattern.shape[0]
    h, w = img3.shape[0], img3.shape[1]
    H = np.zeros((8, 8))
    g = np.zeros(8)
    E = 0.0
    n_in = 0
    n_out = 0
    n_vis = 0
    J = np.zeros((p, 8))
    rr = np.zeros(p)
    ww = np.zeros(p)
    for i in range(n):
        ok = True
        e_pt = 0.0
        for k in range(p):
            ru = (u[i] + pattern[k, 0] - cx) / fx
            rv = (v[i] + pattern[k, 1] - cy) / fy
            qx = R[0, 0] * ru + R[0, 1] * rv + R[0, 2] + t[0] * rho[i]
            qy = R[1, 0] * ru + R[1, 1] * rv + R[1, 2] + t[1] * rho[i]
            qz = R[2, 0] * ru + R[2, 1] * rv + R[2, 2] + t[2] * rho[i]
            if qz <= 1e-6:
                ok = False
                break
            x = qx / qz
            y = qy / qz
            un = fx * x + cx
            vn = fy * y + cy
            if not inside(un, vn, w, h, 1.0):
                ok = False
                break
            iv, gu, gv = sample3(img3, un, vn)
            r = iv - A * ref_vals[i, k] - B
            rp = rho[i] / qz  # inverse depth in the new frame
            gx = gu * fx
            gy = gv * fy
            J[k, 0] = gx * rp
            J[k, 1] = gy * rp
            J[k, 2] = -rp * (gx * x + gy * y)
            J[k, 3] = -gx * x * y - gy * (1.0 + y * y)
            J[k, 4] = gx * (1.0 + x * x) + gy * x * y
            J[k, 5] = -gx * y + gy * x
            J[k, 6] = -A * ref_vals[i, k]
            J[k, 7] = -1.0
            rr[k] = r
            ww[k] = ref_w[i, k] * huber_weight(r, huber)
            e_pt += ref_w[i, k] * huber_energy(r, huber)
        if not ok:
            continue
        n_vis += 1
        if e_pt > cutoff * cutoff * p:
            n_out += 1
            E += cutoff * cutoff * p
            continue
        n_in += 1
        E += e_pt
        for k in range(p):
            wk = ww[k]
            for a in range(8):
                ja = J[k, a] * wk
                g[a] += ja * rr[k]
                for b in range(a, 8):
                    H[a, b] += ja * J[k, b]
    for a in range(8):
        for b in range(a):
            H[a, b] = H[b, a]
    return H, g, E, n_in, n_out, n_vis


@njit(cache=True)
def flow_metrics(u, v, rho, R, t, fx, fy, cx, cy):
    """Mean squared optical flow [px^2] of points under ``(R, t)`` and under ``(I, t)`` alone.

    Used for keyframe selection (paper, sec. 3.3 "keyframe creation"): the full flow ``f`` and the
    rotation-compensated flow ``f_t``.
    """
    n = u.shape[0]
    sf = 0.0
    st = 0.0
    m = 0
    for i in range(n):
        ru = (u[i] - cx) / fx
        rv = (v[i] - cy) / fy
        qx = R[0, 0] * ru + R[0, 1] * rv + R[0, 2] + t[0] * rho[i]
        qy = R[1, 0] * ru + R[1, 1] * rv + R[1, 2] + t[1] * rho[i]
        qz = R[2, 0] * ru + R[2, 1] * rv + R[2, 2] + t[2] * rho[i]
        tz = 1.0 + t[2] * rho[i]
        if qz <= 1e-6 or tz <= 1e-6:
            continue
        du = fx * qx / qz + cx - u[i]
        dv = fy * qy / qz + cy - v[i]
        sf += du * du + dv * dv
        du = fx * (ru + t[0] * rho[i]) / tz + cx - u[i]
        dv = fy * (rv + t[1] * rho[i]) / tz + cy - v[i]
        st += du * du + dv * dv
        m += 1
    if m == 0:
        return 0.0, 0.0, 0
    return sf / m, st / m, m


@njit(cache=True)
def ba_accumulate(imgs, slot, host, u, v, rho, hvals, hw, res_on, pattern,
                  Rth, tth, Ath, Ad, bh_abs, fx, fy, cx, cy, huber, nfr, want_jac):
    """Photometric bundle-adjustment system over a window of ``nfr`` keyframes (paper, sec. 2.3).

    For each active point ``i`` (host keyframe ``h = host[i]``) and each other keyframe ``t`` with
    ``res_on[i, t]``, the 8 pattern residuals ``r = I_t[p'] - b_t - A_th (hvals[i,k] - b_h)`` are
    linearised in the absolute keyframe parameters ``x_f = (xi_f (6), a_f, b_f)`` and the point's
    inverse depth. With ``T_th <- exp(xi_t) T_th exp(-xi_h)``:
    ``dr/dxi_t = J_xi`` and ``dr/dxi_h = -J_xi Ad(T_th)``; ``dr/da_t = -A (I_h - b_h)``,
    ``dr/da_h = +A (I_h - b_h)``, ``dr/db_t = -1``, ``dr/db_h = A``;
    ``dr/drho = [gu,gv] . d(u,v)/drho`` with ``du/drho = fx (t_x - x t_z) / q_z``.

    Returns
    -------
    H (8F,8F), g (8F) : frame block of the normal equations (sum of w J^T J, w J^T r)
    Hpp (N,), bp (N,), Hpf (N, 8F) : point blocks (for the Schur complement over inverse depths)
    E : total Huber energy; e_res (N,F): energy per point/target (NaN where out of bounds)
    """
    n = u.shape[0]
    p = pattern.shape[0]
    nf8 = 8 * nfr
    H = np.zeros((nf8, nf8))
    g = np.zeros(nf8)
    Hpp = np.zeros(n)
    bp = np.zeros(n)
    Hpf = np.zeros((n, nf8)) if want_jac else np.zeros((1, nf8))
    e_res = np.full((n, nfr), np.nan)
    E = 0.0
    hgt = imgs.shape[1]
    wid = imgs.shape[2]
    Jr = np.zeros((p, 16))
    Jd = np.zeros(p)
    rr = np.zeros(p)
    ww = np.zeros(p)
    for i in range(n):
        hh = host[i]
        for tt in range(nfr):
            if tt == hh or not res_on[i, tt]:
                continue
            img = imgs[slot[tt]]
            A = Ath[hh, tt]
            bh = bh_abs[hh]
            ok = True
            e_pt = 0.0
            for k in range(p):
                ru = (u[i] + pattern[k, 0] - cx) / fx
                rv = (v[i] + pattern[k, 1] - cy) / fy
                R = Rth[hh, tt]
                tv = tth[hh, tt]
                qx = R[0, 0] * ru + R[0, 1] * rv + R[0, 2] + tv[0] * rho[i]
                qy = R[1, 0] * ru + R[1, 1] * rv + R[1, 2] + tv[1] * rho[i]
                qz = R[2, 0] * ru + R[2, 1] * rv + R[2, 2] + tv[2] * rho[i]
                if qz <= 1e-6:
                    ok = False
                    break
                x = qx / qz
                y = qy / qz
                un = fx * x + cx
                vn = fy * y + cy
                if not inside(un, vn, wid, hgt, 1.0):
                    ok = False
                    break
                it, gu, gv = sample3(img, un, vn)
                ihb = hvals[i, k] - bh
                r = it - bh_abs[tt] - A * ihb
                rr[k] = r
                wk = hw[i, k] * huber_weight(r, huber)
                ww[k] = wk
                e_pt += hw[i, k] * huber_energy(r, huber)
                if want_jac:
                    rp = rho[i] / qz
                    gx = gu * fx
                    gy = gv * fy
                    j0 = gx * rp
                    j1 = gy * rp
                    j2 = -rp * (gx * x + gy * y)
                    j3 = -gx * x * y - gy * (1.0 + y * y)
                    j4 = gx * (1.0 + x * x) + gy * x * y
                    j5 = -gx * y + gy * x
                    # target block
                    Jr[k, 8] = j0
                    Jr[k, 9] = j1
                    Jr[k, 10] = j2
                    Jr[k, 11] = j3
                    Jr[k, 12] = j4
                    Jr[k, 13] = j5
                    Jr[k, 14] = -A * ihb
                    Jr[k, 15] = -1.0
                    # host block: -J_xi Ad(T_th)
                    adm = Ad[hh, tt]
                    for c in range(6):
                        Jr[k, c] = -(j0 * adm[0, c] + j1 * adm[1, c] + j2 * adm[2, c]
                                     + j3 * adm[3, c] + j4 * adm[4, c] + j5 * adm[5, c])
                    Jr[k, 6] = A * ihb
                    Jr[k, 7] = A
                    Jd[k] = (gx * (tv[0] - x * tv[2]) + gy * (tv[1] - y * tv[2])) / qz
            if not ok:
                continue
            e_res[i, tt] = e_pt
            E += e_pt
            if not want_jac:
                continue
            oh = 8 * hh
            ot = 8 * tt
            for k in range(p):
                wk = ww[k]
                jd = Jd[k]
                Hpp[i] += wk * jd * jd
                bp[i] += wk * jd * rr[k]
                for a in range(16):
                    ja = Jr[k, a] * wk
                    ia = oh + a if a < 8 else ot + a - 8
                    g[ia] += ja * rr[k]
                    Hpf[i, ia] += ja * jd
                    for b in range(a, 16):
                        ib = oh + b if b < 8 else ot + b - 8
                        H[ia, ib] += ja * Jr[k, b]
    if want_jac:
        # the accumulation above filled (ia, ib) with a <= b only; blocks (h,t) with h > t landed
        # below the diagonal. Symmetrise: H = U + U^T - diag(U).
        Hs = H + H.T
        for a in range(nf8):
            Hs[a, a] = H[a, a]
        H = Hs
    return H, g, Hpp, bp, Hpf, E, e_res


@njit(cache=True)
def schur_points(H, g, Hpp, bp, Hpf, lam_p):
    """Reduced frame system ``H - sum_i Hpf_i^T Hpf_i / Hpp_i``, ``g - sum_i Hpf_i^T bp_i / Hpp_i``.

    The Schur complement over the (block-diagonal) inverse depths of **all** points whose
    residuals were accumulated into ``H, g``; ``Hpp`` is damped by ``(1 + lam_p)``. A point with
    ``Hpp <= 1e-12`` (depth unobservable) cannot be eliminated and is skipped, so its frame terms stay
    in ``H`` as if its depth were known: a caller that builds a prior must accumulate ``H, g`` over
    the points it keeps only (see ``Window.marginalize_points``).
    """
    n = Hpp.shape[0]
    m = H.shape[0]
    Hs = H.copy()
    gs = g.copy()
    idx = np.empty(m, dtype=np.int64)
    for i in range(n):
        if Hpp[i] <= 1e-12:
            continue
        inv = 1.0 / (Hpp[i] * (1.0 + lam_p))
        nz = 0
        for a in range(m):
            if Hpf[i, a] != 0.0:
                idx[nz] = a
                nz += 1
        for ia in range(nz):
            a = idx[ia]
            fa = Hpf[i, a] * inv
            gs[a] -= fa * bp[i]
            for ib in range(nz):
                b = idx[ib]
                Hs[a, b] -= fa * Hpf[i, b]
    return Hs, gs


@njit(cache=True)
def trace_points(img3, u, v, rho_min, rho_max, hvals, hgrad, pattern, R, t, A, B, fx, fy, cx, cy,
                 max_search_px, huber, energy_th, min_quality_gap):
    """Epipolar search of candidate (immature) points in a new frame (depth filter, paper sec. 3.3).

    For each candidate with inverse-depth interval ``[rho_min, rho_max]`` (``rho_max = inf``
    when unknown) the epipolar segment in the new frame is scanned in 1-pixel steps; the step
    with the lowest pattern SSD (Huber) is refined by 1-D Gauss-Newton along the line and the
    interval is shrunk to the positions ``best +- err`` where the error bound
    ``err = 0.2 + 0.2 (g.d_perp)^2/(g.d)^2 + c / |g.d|`` grows when the image gradient ``g`` is
    orthogonal to the epipolar direction ``d`` (paper: "the geometric error depends on the
    gradient direction").

    Returns
    -------
    new_min, new_max : updated intervals (unchanged where the search was not possible)
    status : 0 good, 1 out of bounds, 2 skipped (line too short: nothing to learn),
             3 outlier (no acceptable match), 4 bad conditioning
    quality : second-best / best energy (>= 1; large = unambiguous)
    interval_px : length [px] of the uncertainty interval in the new frame
    """
    n = u.shape[0]
    p = pattern.shape[0]
    hgt, wid = img3.shape[0], img3.shape[1]
    new_min = rho_min.copy()
    new_max = rho_max.copy()
    status = np.zeros(n, dtype=np.int8)
    quality = np.zeros(n)
    interval_px = np.full(n, np.inf)
    energies = np.zeros(512)
    for i in range(n):
        ru = (u[i] - cx) / fx
        rv = (v[i] - cy) / fy
        px = R[0, 0] * ru + R[0, 1] * rv + R[0, 2]
        py = R[1, 0] * ru + R[1, 1] * rv + R[1, 2]
        pz = R[2, 0] * ru + R[2, 1] * rv + R[2, 2]
        # first end: rho_min
        qz = pz + t[2] * rho_min[i]
        if qz <= 1e-6:
            status[i] = 1
            continue
        u1 = fx * (px + t[0] * rho_min[i]) / qz + cx
        v1 = fy * (py + t[1] * rho_min[i]) / qz + cy
        if np.isfinite(rho_max[i]):
            qz2 = pz + t[2] * rho_max[i]
            if qz2 <= 1e-6:
                # the near end lies behind the camera: clip to a point in front
                rmx = (1e-3 - pz) / t[2] if t[2] < 0 else rho_max[i]
                qz2 = pz + t[2] * rmx
                if qz2 <= 1e-6:
                    status[i] = 1
                    continue
            else:
                rmx = rho_max[i]
            u2 = fx * (px + t[0] * rmx) / qz2 + cx
            v2 = fy * (py + t[1] * rmx) / qz2 + cy
        else:
            # unknown near bound: direction from a slightly larger inverse depth, fixed length
            rr_ = rho_min[i] + 0.01 * max(rho_min[i], 1e-3) + 1e-3
            qz2 = pz + t[2] * rr_
            if qz2 <= 1e-6:
                status[i] = 1
                continue
            u2 = fx * (px + t[0] * rr_) / qz2 + cx
            v2 = fy * (py + t[1] * rr_) / qz2 + cy
            dd = np.sqrt((u2 - u1) ** 2 + (v2 - v1) ** 2)
            if dd < 1e-9:
                status[i] = 4
                continue
            u2 = u1 + (u2 - u1) / dd * max_search_px
            v2 = v1 + (v2 - v1) / dd * max_search_px
        length = np.sqrt((u2 - u1) ** 2 + (v2 - v1) ** 2)
        if length < 1e-9:
            status[i] = 2
            continue
        du = (u2 - u1) / length
        dv = (v2 - v1) / length
        # conditioning from the host gradient (approximately rotated into the new frame)
        gdot = hgrad[i, 0] * du + hgrad[i, 1] * dv
        gperp = -hgrad[i, 0] * dv + hgrad[i, 1] * du
        a2 = gdot * gdot
        b2 = gperp * gperp
        if a2 < 1e-6:
            status[i] = 4
            continue
        err_px = 0.2 + 0.2 * b2 / a2 + 2.0 / np.sqrt(a2)
        if length < 1.5 * err_px and np.isfinite(rho_max[i]):
            status[i] = 2
            interval_px[i] = length
            continue
        # widen the segment by the error bound on both ends, clip to the image
        su = u1 - du * err_px
        sv = v1 - dv * err_px
        steps = int(length + 2.0 * err_px) + 1
        if steps > 511:
            steps = 511
        best_e = 1e30
        best_k = -1
        for s in range(steps + 1):
            uu = su + du * s
            vv = sv + dv * s
            e = 0.0
            bad = False
            for k in range(p):
                us = uu + pattern[k, 0]
                vs = vv + pattern[k, 1]
                if not inside(us, vs, wid, hgt, 1.0):
                    bad = True
                    break
                r = sample1(img3, us, vs) - A * hvals[i, k] - B
                e += huber_energy(r, huber)
            if bad:
                e = 1e30
            energies[s] = e
            if e < best_e:
                best_e = e
                best_k = s
        if best_k < 0 or best_e >= 1e29:
            status[i] = 1
            continue
        second = 1e30
        for s in range(steps + 1):
            if abs(s - best_k) > 2 and energies[s] < second:
                second = energies[s]
        quality[i] = second / max(best_e, 1e-9)
        # 1-D Gauss-Newton along the line
        lam = float(best_k)
        for _it in range(3):
            Hs = 0.0
            bs = 0.0
            ok = True
            for k in range(p):
                us = su + du * lam + pattern[k, 0]
                vs = sv + dv * lam + pattern[k, 1]
                if not inside(us, vs, wid, hgt, 1.0):
                    ok = False
                    break
                iv, gu, gv = sample3(img3, us, vs)
                r = iv - A * hvals[i, k] - B
                jj = gu * du + gv * dv
                wk = huber_weight(r, huber)
                Hs += wk * jj * jj
                bs += wk * jj * r
            if not ok or Hs < 1e-9:
                break
            step = -bs / Hs
            if step > 0.5:
                step = 0.5
            if step < -0.5:
                step = -0.5
            lam += step
            if abs(step) < 1e-3:
                break
        if best_e > energy_th * p:
            status[i] = 3
            continue
        if quality[i] < min_quality_gap:
            # ambiguous: keep the interval, report
            status[i] = 4
            continue
        # convert the pixel interval back to inverse depths
        bu = su + du * lam
        bv = sv + dv * lam
        interval_px[i] = 2.0 * err_px
        ok2 = True
        rhos = np.zeros(2)
        for e_i in range(2):
            sgn = -1.0 if e_i == 0 else 1.0
            uu = bu + sgn * du * err_px
            vv = bv + sgn * dv * err_px
            xn = (uu - cx) / fx
            yn = (vv - cy) / fy
            # x_n = (px + tx rho) / (pz + tz rho)  ->  rho = (px - x_n pz) / (x_n tz - tx)
            if abs(du) > abs(dv):
                den = xn * t[2] - t[0]
                num = px - xn * pz
            else:
                den = yn * t[2] - t[1]
                num = py - yn * pz
            if abs(den) < 1e-12:
                ok2 = False
                break
            rhos[e_i] = num / den
        if not ok2:
            status[i] = 4
            continue
        lo = min(rhos[0], rhos[1])
        hi = max(rhos[0], rhos[1])
        if hi <= 0:
            status[i] = 3
            continue
        new_min[i] = max(lo, 1e-6)
        new_max[i] = hi
        status[i] = 0
    return new_min, new_max, status, quality, interval_px


@njit(cache=True)
def refine_points(imgs, slot, host, u, v, rho, hvals, hw, pattern, Rth, tth, Ath, bh_abs,
                  fx, fy, cx, cy, huber, nfr, iters):
    """Gauss-Newton on the inverse depth of each point alone, frames fixed (point activation).

    Returns refined ``rho``, the mean energy per pattern pixel and the number of targets seen.
    """
    n = u.shape[0]
    p = pattern.shape[0]
    hgt = imgs.shape[1]
    wid = imgs.shape[2]
    out = rho.copy()
    emean = np.full(n, np.inf)
    nobs = np.zeros(n, dtype=np.int64)
    for i in range(n):
        hh = host[i]
        lam = 1e-2
        r_i = out[i]
        prev = r_i
        last_e = 1e30
        acc_h = 0.0
        acc_b = 0.0
        for it in range(iters + 1):
            Hs = 0.0
            bs = 0.0
            e = 0.0
            cnt = 0
            for tt in range(nfr):
                if tt == hh:
                    continue
                img = imgs[slot[tt]]
                A = Ath[hh, tt]
                R = Rth[hh, tt]
                tv = tth[hh, tt]
                ok = True
                eh = 0.0
                hh_ = 0.0
                bb_ = 0.0
                for k in range(p):
                    ru = (u[i] + pattern[k, 0] - cx) / fx
                    rv = (v[i] + pattern[k, 1] - cy) / fy
                    qx = R[0, 0] * ru + R[0, 1] * rv + R[0, 2] + tv[0] * r_i
                    qy = R[1, 0] * ru + R[1, 1] * rv + R[1, 2] + tv[1] * r_i
                    qz = R[2, 0] * ru + R[2, 1] * rv + R[2, 2] + tv[2] * r_i
                    if qz <= 1e-6:
                        ok = False
                        break
                    x = qx / qz
                    y = qy / qz
                    un = fx * x + cx
                    vn = fy * y + cy
                    if not inside(un, vn, wid, hgt, 1.0):
                        ok = False
                        break
                    iv, gu, gv = sample3(img, un, vn)
                    r = iv - bh_abs[tt] - A * (hvals[i, k] - bh_abs[hh])
                    jd = (gu * fx * (tv[0] - x * tv[2]) + gv * fy * (tv[1] - y * tv[2])) / qz
                    wk = hw[i, k] * huber_weight(r, huber)
                    eh += hw[i, k] * huber_energy(r, huber)
                    hh_ += wk * jd * jd
                    bb_ += wk * jd * r
                if not ok:
                    continue
                e += eh
                Hs += hh_
                bs += bb_
                cnt += 1
            if cnt == 0:
                break
            if it > 0 and e > last_e:
                # reject the last step, damp more (keep the system of the accepted point)
                r_i = prev
                lam *= 10.0
            else:
                last_e = e
                emean[i] = e / (cnt * p)
                nobs[i] = cnt
                out[i] = r_i
                acc_h = Hs
                acc_b = bs
                lam *= 0.5
            if it == iters or acc_h <= 1e-12:
                break
            prev = out[i]
            step = -acc_b / (acc_h * (1.0 + lam))
            r_i = out[i] + step
            if r_i <= 1e-6:
                r_i = 0.5 * out[i]
    return out, emean, nobs
