"""Windowed bundle-adjustment kernels: the photometric residuals' Gauss-Newton blocks over the active window and
the Schur complement of the point (inverse-depth) blocks (conventions: :mod:`bslam.dso.builtin.kernels`)."""

from __future__ import annotations

import numpy as np

from bslam.backend import numba_module, parallel_kernel

from .basics import huber_energy, huber_weight, inside, sample1, sample3

_nb = numba_module()  # bslam's threading-layer order (bslam.backend), before a parallel kernel starts numba's pool
njit, prange = _nb.njit, _nb.prange

@njit(cache=True, nogil=True)
def host_map(adm, A, v, out):
    """``out = M^T v`` with ``M = diag(-Ad, -1, -A)`` (8x8): a residual's host row is its target row times ``M``
    (see :func:`ba_accumulate`), so this maps a target-parameter vector (a Jacobian sum, a column or row of
    ``S``) to the host keyframe's parameters. ``adm`` (6,6) the pair's adjoint, ``A`` its affine gain."""
    for c in range(6):
        out[c] = -(adm[0, c] * v[0] + adm[1, c] * v[1] + adm[2, c] * v[2] + adm[3, c] * v[3]
                   + adm[4, c] * v[4] + adm[5, c] * v[5])
    out[6] = -v[6]
    out[7] = -A * v[7]


@parallel_kernel(cache=True)
def ba_accumulate(imgs, slot, host, u, v, rho, hvals, hw, res_on, pattern,
                  Rth, tth, Ath, Ad, bh_abs, fx, fy, cx, cy, huber, nfr, want_jac, Rth0, tth0):
    """Photometric bundle-adjustment system over a window of ``nfr`` keyframes (paper, sec. 2.3).

    For each active point ``i`` (host keyframe ``h = host[i]``) and each other keyframe ``t`` with
    ``res_on[i, t]``, the 8 pattern residuals ``r = I_t[p'] - b_t - A_th (hvals[i,k] - b_h)`` are
    linearised in the absolute keyframe parameters ``x_f = (xi_f (6), a_f, b_f)`` and the point's
    inverse depth. With ``T_th <- exp(xi_t) T_th exp(-xi_h)``:
    ``dr/dxi_t = J_xi`` and ``dr/dxi_h = -J_xi Ad(T_th)``; ``dr/da_t = -A (I_h - b_h)``,
    ``dr/da_h = +A (I_h - b_h)``, ``dr/db_t = -1``, ``dr/db_h = A``;
    ``dr/drho = [gu,gv] . d(u,v)/drho`` with ``du/drho = fx (t_x - x t_z) / q_z``.

    So a residual's host row is its target row times one matrix per keyframe pair,
    ``J_h = J_t M_th`` with ``M_th = diag(-Ad(T_th), -1, -A_th)`` (8x8), and the system is summed in the
    target parameters alone, per pair: ``S_th = sum w J_t^T J_t``, ``s_th = sum w J_t^T r`` over the pair's
    residuals, then ``H_tt += S``, ``H_ht += M^T S``, ``H_hh += M^T S M``, ``g_t += s``, ``g_h += M^T s``
    (and per point ``Hpf_h = M^T Hpf_t``), a quarter of the products of summing all 16 parameters per pixel.

    The residual and the image gradient ``[gu, gv]`` are evaluated at the current relative poses
    ``Rth, tth``; the geometric factors ``d(u,v)/d(xi, rho)`` at the linearisation poses
    ``Rth0, tth0`` (with ``Ad`` their adjoints): first-estimate Jacobians (paper sec. 2.3) when those
    are the keyframes' first estimates, plain Gauss-Newton when they are ``Rth, tth`` themselves.
    Evaluated at one pose per keyframe for every residual, the system keeps the gauge (pose and
    scale) unobservable: its null space is the same in every optimisation and in the prior.

    ``imgs`` (slots, H, W, 3) holds the keyframes' images (:mod:`..kernels` "image3"); without ``want_jac`` only
    the intensities are read, so (slots, H, W, 1) does (the window passes its intensity copy: a third of the memory
    to read, the same values).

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
    hgt = imgs.shape[1]
    wid = imgs.shape[2]
    # the residual blocks (point i, target tt) in the order of a loop over the points, then the targets:
    # point i's blocks are off[i] .. off[i+1]-1
    off = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        c = 0
        for tt in range(nfr):
            if tt != host[i] and res_on[i, tt]:
                c += 1
        off[i + 1] = off[i] + c
    nb = off[n]
    blk_t = np.empty(nb, dtype=np.int64)
    for i in range(n):
        c = off[i]
        for tt in range(nfr):
            if tt != host[i] and res_on[i, tt]:
                blk_t[c] = tt
                c += 1
    blk_ok = np.zeros(nb, dtype=np.bool_)
    blk_e = np.zeros(nb)
    nbj = nb if want_jac else 1
    JR = np.empty((nbj, 8, p))  # each block's target Jacobian rows (xi_t, a_t, b_t), parameter-major: JR[b, a, k]
    RR = np.empty((nbj, p))  # its residuals, weights and inverse-depth derivatives per pattern pixel
    WW = np.empty((nbj, p))
    JD = np.empty((nbj, p))
    # 1) residuals and Jacobians, a point per iteration on any thread: nothing here sums across points (a
    # point's Hpp, bp, Hpf add its own blocks in target order), so every value has the bits of a loop in order
    for i in prange(n):
        hh = host[i]
        rus = np.empty(p)  # the point's pattern rays, the same for every target
        rvs = np.empty(p)
        for k in range(p):
            rus[k] = (u[i] + pattern[k, 0] - cx) / fx
            rvs[k] = (v[i] + pattern[k, 1] - cy) / fy
        hf = np.zeros(8)  # the point's host entries of Hpf, M^T of each block's target entries, in target order
        ft = np.empty(8)  # a block's target entries of Hpf
        fh = np.empty(8)  # ... mapped to the host's parameters
        for bi in range(off[i], off[i + 1]):
            tt = blk_t[bi]
            jb = bi if want_jac else 0
            img = imgs[slot[tt]]
            A = Ath[hh, tt]
            bh = bh_abs[hh]
            bt = bh_abs[tt]
            # the block's poses as scalars, read once per block (not per pattern pixel)
            R = Rth[hh, tt]
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = (R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2],
                                                           R[2, 0], R[2, 1], R[2, 2])
            tv = tth[hh, tt]
            t0, t1, t2 = tv[0], tv[1], tv[2]
            R0 = Rth0[hh, tt]
            s00, s01, s02, s10, s11, s12, s20, s21, s22 = (R0[0, 0], R0[0, 1], R0[0, 2], R0[1, 0], R0[1, 1],
                                                           R0[1, 2], R0[2, 0], R0[2, 1], R0[2, 2])
            tv0 = tth0[hh, tt]
            u0, u1, u2 = tv0[0], tv0[1], tv0[2]
            rho_i = rho[i]
            ok = True
            e_pt = 0.0
            for k in range(p):
                ru = rus[k]
                rv = rvs[k]
                qx = r00 * ru + r01 * rv + r02 + t0 * rho_i
                qy = r10 * ru + r11 * rv + r12 + t1 * rho_i
                qz = r20 * ru + r21 * rv + r22 + t2 * rho_i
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
                ihb = hvals[i, k] - bh
                if not want_jac:  # the energy alone: the intensity, not its gradient (the same bits as sample3's)
                    r = sample1(img, un, vn) - bt - A * ihb
                    e_pt += hw[i, k] * huber_energy(r, huber)
                    continue
                it, gu, gv = sample3(img, un, vn)
                r = it - bt - A * ihb
                e_pt += hw[i, k] * huber_energy(r, huber)
                RR[jb, k] = r
                WW[jb, k] = hw[i, k] * huber_weight(r, huber)
                # geometric factors at the linearisation poses
                qz0 = s20 * ru + s21 * rv + s22 + u2 * rho_i
                if qz0 <= 1e-6:
                    ok = False
                    break
                x = (s00 * ru + s01 * rv + s02 + u0 * rho_i) / qz0
                y = (s10 * ru + s11 * rv + s12 + u1 * rho_i) / qz0
                rp = rho_i / qz0
                gx = gu * fx
                gy = gv * fy
                JR[jb, 0, k] = gx * rp
                JR[jb, 1, k] = gy * rp
                JR[jb, 2, k] = -rp * (gx * x + gy * y)
                JR[jb, 3, k] = -gx * x * y - gy * (1.0 + y * y)
                JR[jb, 4, k] = gx * (1.0 + x * x) + gy * x * y
                JR[jb, 5, k] = -gx * y + gy * x
                JR[jb, 6, k] = -A * ihb
                JR[jb, 7, k] = -1.0
                JD[jb, k] = (gx * (u0 - x * u2) + gy * (u1 - y * u2)) / qz0
            if not ok:
                continue
            blk_ok[bi] = True
            blk_e[bi] = e_pt
            e_res[i, tt] = e_pt
            if not want_jac:
                continue
            # Every sum below adds this block's pattern pixels k = 0..p-1 in order (a total held in a register)
            hpp = Hpp[i]
            bpi = bp[i]
            for k in range(p):
                wk = WW[jb, k]
                jd = JD[jb, k]
                hpp += wk * jd * jd
                bpi += wk * jd * RR[jb, k]
            Hpp[i] = hpp
            bp[i] = bpi
            # the target entries of Hpf (one block per point and target), then the host ones, M^T of them
            for a in range(8):
                fa = 0.0
                for k in range(p):
                    fa += JR[jb, a, k] * WW[jb, k] * JD[jb, k]
                ft[a] = fa
                Hpf[i, 8 * tt + a] = fa
            host_map(Ad[hh, tt], A, ft, fh)
            for a in range(8):
                hf[a] += fh[a]
        if want_jac:
            for a in range(8):
                Hpf[i, 8 * hh + a] = hf[a]  # (zeros where no block of the point was in view)
    # the total energy: the blocks in order
    E = 0.0
    for bi in range(nb):
        if blk_ok[bi]:
            E += blk_e[bi]
    if want_jac:
        # 2) per keyframe pair (h, t), S = sum w J_t^T J_t (upper triangle) and s = sum w J_t^T r over its blocks in
        # block order: each pair has one owner thread, so the totals are the bits of one loop over the blocks
        npair = nfr * nfr
        pstart = np.zeros(npair + 1, dtype=np.int64)
        for i in range(n):
            for bi in range(off[i], off[i + 1]):
                if blk_ok[bi]:
                    pstart[host[i] * nfr + blk_t[bi] + 1] += 1
        for q in range(npair):
            pstart[q + 1] += pstart[q]
        pblk = np.empty(pstart[npair], dtype=np.int64)
        fill = pstart[:npair].copy()
        for i in range(n):
            for bi in range(off[i], off[i + 1]):
                if blk_ok[bi]:
                    q = host[i] * nfr + blk_t[bi]
                    pblk[fill[q]] = bi
                    fill[q] += 1
        S = np.zeros((npair, 8, 8))
        s8 = np.zeros((npair, 8))
        for q in prange(npair):
            jw = np.empty(p)  # one Jacobian row times the pattern pixels' weights
            for m in range(pstart[q], pstart[q + 1]):
                bi = pblk[m]
                for a in range(8):
                    for k in range(p):
                        jw[k] = JR[bi, a, k] * WW[bi, k]
                    ga = s8[q, a]
                    for k in range(p):
                        ga += jw[k] * RR[bi, k]
                    s8[q, a] = ga
                    for b in range(a, 8):
                        sab = S[q, a, b]
                        for k in range(p):
                            sab += jw[k] * JR[bi, b, k]
                        S[q, a, b] = sab
        # 3) the pairs into the frame system, in pair order (a few 8x8 products per pair)
        MS = np.empty((8, 8))
        col = np.empty(8)
        row = np.empty(8)
        for hh in range(nfr):
            for tt in range(nfr):
                q = hh * nfr + tt
                if hh == tt or pstart[q + 1] == pstart[q]:
                    continue
                Sq = S[q]
                for a in range(8):
                    for b in range(a + 1, 8):
                        Sq[b, a] = Sq[a, b]
                A = Ath[hh, tt]
                adm = Ad[hh, tt]
                bh8 = 8 * hh
                bt8 = 8 * tt
                # M^T S: the columns of S mapped to the host's parameters
                for b in range(8):
                    host_map(adm, A, Sq[:, b], col)
                    for c in range(8):
                        MS[c, b] = col[c]
                for a in range(8):
                    g[bt8 + a] += s8[q, a]
                    for b in range(8):
                        H[bt8 + a, bt8 + b] += Sq[a, b]
                        H[bh8 + a, bt8 + b] += MS[a, b]
                        H[bt8 + b, bh8 + a] += MS[a, b]
                host_map(adm, A, s8[q], col)
                for c in range(8):
                    g[bh8 + c] += col[c]
                # M^T S M (row a of M^T S times M is M^T of that row), its upper triangle taken and mirrored (H stays
                # exactly symmetric)
                for a in range(8):
                    host_map(adm, A, MS[a], row)
                    for c in range(a, 8):
                        H[bh8 + a, bh8 + c] += row[c]
                        if c != a:
                            H[bh8 + c, bh8 + a] += row[c]
    return H, g, Hpp, bp, Hpf, E, e_res


@njit(cache=True)
def schur_points(H, g, Hpp, bp, Hpf, lam_p):
    """Reduced frame system ``H - sum_i Hpf_i^T Hpf_i / Hpp_i``, ``g - sum_i Hpf_i^T bp_i / Hpp_i``.

    The Schur complement over the (block-diagonal) inverse depths of **all** points whose
    residuals were accumulated into ``H, g``; ``Hpp`` is damped by ``(1 + lam_p)``. A point with
    ``Hpp <= 1e-12`` (depth unobservable) cannot be eliminated and is skipped, so its frame terms stay
    in ``H`` as if its depth were known: a caller that builds a prior must accumulate ``H, g`` over
    the points it keeps only (see ``Window.marginalize_points``).

    The upper triangle is summed (a point's nonzero terms gathered, then ``(Hpf_ia / Hpp_i') Hpf_ib`` for
    ``a <= b``, point after point) and mirrored: the result is exactly symmetric, at half the products.
    """
    n = Hpp.shape[0]
    m = H.shape[0]
    Hs = H.copy()
    gs = g.copy()
    idx = np.empty(m, dtype=np.int64)
    val = np.empty(m)  # the point's nonzero frame terms, gathered (the same values as Hpf[i, idx])
    for i in range(n):
        if Hpp[i] <= 1e-12:
            continue
        inv = 1.0 / (Hpp[i] * (1.0 + lam_p))
        nz = 0
        for a in range(m):
            if Hpf[i, a] != 0.0:
                idx[nz] = a
                val[nz] = Hpf[i, a]
                nz += 1
        bpi = bp[i]
        for ia in range(nz):
            a = idx[ia]
            fa = val[ia] * inv
            gs[a] -= fa * bpi
            for ib in range(ia, nz):
                Hs[a, idx[ib]] -= fa * val[ib]
    for a in range(m):
        for b in range(a + 1, m):
            Hs[b, a] = Hs[a, b]
    return Hs, gs
